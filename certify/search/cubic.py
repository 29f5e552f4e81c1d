"""The cubic curvature bound of the shell proof: z^T diag(m) z + c(z) <= z^T diag(d) z on |z| <= s1,
found by an SOS program and verified by :mod:`certify.kernels.cubic` (the claim and the certificate
are stated there).

Why: in the whitened coordinates of certify.search.shell the quadratic part of Vdot is sum_i m_i z_i^2
and the Hessian of f_cl at 0 adds the cubic c(z) = sum_m z_m z^T C_m z. Bounded per box (the
shell's second-order model: |K H| h h), the cubic holds most of the slack of the UAV's open
boxes, while over the whole sphere it costs almost nothing where the decay is slowest (UAV LQR:
sup_{|u| = 1} u^T diag(m) u + s c(u) stays -0.905 for s up to 0.37, against the slowest m, -0.906).
So the cubic is bounded once for the whole ball by giving up part of the concavity (d_i >= m_i), and each box then bounds only what the Hessian at 0 leaves:
r3(x) = r(x) - H0[x, x] / 2 (certify.search.shell, the model (iv)).

The program: maximise the kept concavity, minimise sum_i (d_i - m_i) (``weights`` w: sum_i w_i (d_i -
m_i)), subject to -g(u) - t = b(u)^T G b(u) + lambda(u) (1 - |u|^2) coefficient by
coefficient, G PSD, m <= d (cvxpy with CLARABEL; C's midpoint in the program, its interval in the
verification). The result is returned only when :func:`certify.kernels.cubic.margin` proves it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from certify.kernels.cubic import margin, tables


@dataclass(frozen=True)
class CubicBound:
    """A verified z^T diag(m) z + c(z) <= z^T diag(d) z on |z| <= s1 (module docstring) with its
    certificate (G, lam, t) and the proven margin (> 0) of -g on the unit sphere."""

    d: np.ndarray
    s1: float
    G: np.ndarray
    lam: np.ndarray
    t: float
    proven: float
    seconds: float


def solve(m: np.ndarray, C_lo: np.ndarray, C_hi: np.ndarray, s1: float, t: float | None = None,
          weights: np.ndarray | None = None) -> CubicBound | None:
    """The bound for the ball |z| <= s1 (module docstring), or None when the program fails or its
    solution does not verify (then with the margin t 10 and 100 times larger)."""
    import time
    import warnings

    import cvxpy as cp
    import scipy.sparse as sps

    t0 = time.perf_counter()
    m = np.asarray(m, dtype=np.float64)
    n = m.shape[0]
    tb = tables(n)
    N, K = len(tb["basis"]), tb["n_monos"]
    pair = tb["pair_mono"]
    a_idx, b_idx = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    # cp.vec is column-major: entry (a, b) at a + b N
    AG = sps.csr_matrix((np.ones(N * N), (pair.ravel(), (a_idx + b_idx * N).ravel())), shape=(K, N * N))
    rows_l = np.concatenate([tb["lam_plus"], tb["lam_minus"].ravel()])
    cols_l = np.concatenate([np.arange(N), np.repeat(np.arange(N), n)])
    vals_l = np.concatenate([np.ones(N), -np.ones(N * n)])
    AL = sps.csr_matrix((vals_l, (rows_l, cols_l)), shape=(K, N))
    AD = sps.csr_matrix((np.ones(n), (tb["sq"], np.arange(n))), shape=(K, n))
    Cm = 0.5 * (np.asarray(C_lo) + np.asarray(C_hi))
    csum = np.zeros(K)
    np.add.at(csum, tb["cubic"].ravel(), Cm.ravel())
    scale = float(np.abs(m).min())
    for tt in ([t] if t is not None else [1e-3 * scale, 1e-2 * scale, 1e-1 * scale]):
        rhs = -s1 * csum
        rhs[tb["const"]] -= tt
        rhs[tb["sq"]] -= m  # (d_i - m_i) at u_i^2: AD d on the left
        G = cp.Variable((N, N), PSD=True)
        lam = cp.Variable(N)
        d = cp.Variable(n)
        cons = [AG @ cp.vec(G, order="F") + AL @ lam - AD @ d == rhs, d >= m]
        w = np.ones_like(m) if weights is None else np.asarray(weights, dtype=np.float64)
        prob = cp.Problem(cp.Minimize(cp.sum(cp.multiply(d - m, w))), cons)
        try:
            with warnings.catch_warnings():  # ("solution may be inaccurate": the verification below decides)
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver=cp.CLARABEL)
        except cp.error.SolverError:
            return None
        if prob.status not in ("optimal", "optimal_inaccurate") or d.value is None:
            return None
        dv = np.maximum(np.asarray(d.value, dtype=np.float64), m)
        Gv, lv = np.asarray(G.value, dtype=np.float64), np.asarray(lam.value, dtype=np.float64)
        proven = margin(m, dv, np.asarray(C_lo), np.asarray(C_hi), s1, Gv, lv, tt)
        if proven > 0:
            return CubicBound(d=dv, s1=float(s1), G=Gv, lam=lv, t=float(tt), proven=proven, seconds=time.perf_counter() - t0)
    return None
