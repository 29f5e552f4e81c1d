"""Local certificate: an ellipsoid E = {x : x^T P x <= c} proven invariant and attractive.

Work in scaled coordinates z = S^-1 x (S = diag of the box half-widths) so that states of very
different size weigh alike. With the closed loop f_cl(x) = f(x, sat(pi(x)); xi):

- the Jacobian A = d f_cl / dx at 0 is enclosed by first-order interval AD: A in A_mid +- A_rad;
- cvxpy (CLARABEL) solves  minimise t  s.t.  I <= P <= t I  and
  continuous:  A_z^T P + P A_z <= -I,          discrete (Euler):  A_d^T P A_d - P <= -dt I,
  with A_z = S^-1 A_mid S, A_d = I + dt A_z;
- the Taylor remainder r(z) = f_cl,z(z) - A_z z obeys |r(z)| <= a |z| + (M / 2) |z|^2 with
  a = |A_rad|_F (scaled) and M = sqrt(sum_i |H_i|_2^2), |H_i| the entrywise magnitude bounds of
  the Hessians of the components of f_cl,z over the bounding box of E (second-order interval AD,
  on sub-boxes) and |.|_2 its largest eigenvalue (nonnegative, symmetrised);
- continuous: W = z^T P z has  Wdot <= -gamma |z|^2 + 2 |P| |r(z)|,  gamma = -lambda_max(N) with
  N = A_z^T P + P A_z (bounded soundly: eigenvalue error bounds added), so
  Wdot <= -(gamma - 2 |P| (a + M R / 2)) |z|^2 < 0 on E, R = sqrt(c / lambda_min(P));
- discrete: W(z+) - W(z) <= -gamma |z|^2 + 2 dt |A_d^T P| q + dt^2 |P| q^2, q = (a + M R / 2) |z|
  (with the offset below: q |z| + delta in place of q).

x = 0 is an equilibrium only up to what f_cl(0)'s enclosure shows (rounding in sin, cos, or a
float trim input): |f_cl,z(0)| <= delta, a sound bound. With delta > 0, continuous time adds
2 |P| delta |z| to Wdot: Wdot < 0 wherever
|z| > r_delta = 2 |P| delta / kappa (kappa the rate above), so E is invariant and every trajectory
in it ends in E_u = {W <= c_u}, c_u = |P| r_delta^2 (``ultimate_c``, in x coordinates x^T P x),
required far inside E (c_u <= c / 4). For an exact equilibrium c_u = 0.

The largest c found by halving then bisection with these inequalities true, and E inside the box,
is returned as ``verified``; an unstable linearisation, an infeasible LMI or a remainder that no
ellipsoid beats gives ``undecided`` with the reason (never a verified label it did not earn).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from time import perf_counter

import numpy as np
import torch

from certify.certificate.document import Evidence
from certify.bounds.closedloop import ClosedLoop
from certify.bounds.intervals import DTYPE, Interval
from certify.bounds.jets import Jet, NotSmooth

#: relative slack added to float64 eigenvalue and norm computations (their rounding errors are
#: of order n * 2**-52 relative; 1e-9 is a wide margin)
_FP_SLACK = 1e-9


@dataclass(frozen=True)
class LMISettings:
    """Solver and search for the local ellipsoid."""

    solver: str = "CLARABEL"
    #: halvings of c tried before giving up, and bisection steps after the first success
    max_halvings: int = 40
    refine_steps: int = 6
    #: sub-boxes per dimension for the Hessian enclosure (tighter bounds, more work)
    hessian_splits: int = 4
    #: E's bounding box may use at most this fraction of the distance to the box faces
    box_fraction: float = 0.95
    #: per state, a bound on |f_deployed(x) - f_cl(x)| over the box (a controller deployed in float32,
    #: certify.kernels.float32), added to the offset |f_cl(0)|: the same argument covers any bounded perturbation
    f_error: tuple | None = None


@dataclass
class LocalCertificate:
    """Outcome of :func:`local_certificate`; ``P`` is in original x coordinates."""

    status: Evidence  # VERIFIED, or UNDECIDED with the reason
    reason: str
    time: str
    P: np.ndarray | None = None
    c: float = 0.0
    decay: float = 0.0  # rate gamma - (remainder terms) at the accepted c, scaled coordinates
    eigenvalues: list = field(default_factory=list)  # of the closed-loop linearisation
    remainder_M: float | None = None
    #: trajectories in E end in {x^T P x <= ultimate_c} (0: they converge to x = 0 itself)
    ultimate_c: float = 0.0
    #: sound bound on |f_cl(0)| in scaled coordinates (0 for an exact equilibrium)
    offset: float = 0.0
    wall_time: float = 0.0
    #: the proven set is box-clipped, B and E = {x in B : x^T P x <= c}, E reaching past the box
    #: faces, where the flow was proven to point into the box (the proven core only)
    clipped: bool = False
    #: the proven core's boxes, rules and rates (certify.search.core.prove_level's record; None otherwise)
    proof: dict | None = None

    def W(self, x: torch.Tensor) -> torch.Tensor:
        """x^T P x in float64."""
        P = torch.as_tensor(self.P, dtype=DTYPE)
        return ((x.to(DTYPE) @ P) * x.to(DTYPE)).sum(-1)

    def to_dict(self) -> dict:
        return {
            "status": self.status.value, "reason": self.reason, "time": self.time,
            "P": None if self.P is None else np.asarray(self.P).tolist(), "c": self.c, "decay": self.decay,
            "eigenvalues": [[float(np.real(e)), float(np.imag(e))] for e in self.eigenvalues],
            "remainder_M": self.remainder_M, "ultimate_c": self.ultimate_c, "offset": self.offset,
            "wall_time": self.wall_time, "clipped": self.clipped,
        }


def _sym_eig_bounds(M: np.ndarray, scale: float = 0.0) -> tuple[float, float]:
    """(lower bound of lambda_min, upper bound of lambda_max) of the symmetric part of M.

    ``scale`` bounds the magnitude of the products M was computed from (|A| |P|), so that their
    rounding is covered as well as the eigenvalue solver's.
    """
    Ms = 0.5 * (M + M.T)
    ev = np.linalg.eigvalsh(Ms)
    slack = _FP_SLACK * (np.linalg.norm(Ms) + scale + 1e-300)
    return float(ev[0] - slack), float(ev[-1] + slack)


def _solve_lmi(Az: np.ndarray, time: str, dt: float, solver: str) -> tuple[np.ndarray | None, str]:
    import cvxpy as cp

    n = Az.shape[0]
    P = cp.Variable((n, n), symmetric=True)
    t = cp.Variable()
    eye = np.eye(n)
    if time == "continuous":
        N = Az.T @ P + P @ Az
        cons = [P >> eye, P << t * eye, 0.5 * (N + N.T) << -eye]
    else:
        Ad = eye + dt * Az
        N = Ad.T @ P @ Ad - P
        cons = [P >> eye, P << t * eye, 0.5 * (N + N.T) << -dt * eye]
    prob = cp.Problem(cp.Minimize(t), cons)
    try:
        prob.solve(solver=solver)
    except cp.error.SolverError as err:
        return None, f"LMI solver {solver} failed: {err}"
    if prob.status not in ("optimal", "optimal_inaccurate") or P.value is None:
        return None, f"LMI infeasible (solver status {prob.status}): no quadratic Lyapunov function for the linearisation"
    Pv = np.asarray(P.value, dtype=np.float64)
    return 0.5 * (Pv + Pv.T), "ok"


def _hessian_bound(cl: ClosedLoop, zbox: np.ndarray, S: np.ndarray, splits: int) -> float:
    """M = sqrt(sum_i |H^z_i|_F^2) over the box |z_j| <= zbox_j (raises NotSmooth on a kink)."""
    n = len(zbox)
    k = splits if n <= 3 else (2 if n <= 6 else 1)
    edges = [np.linspace(-zb, zb, k + 1) for zb in zbox]
    idx = np.stack(np.meshgrid(*[np.arange(k)] * n, indexing="ij"), -1).reshape(-1, n)
    lo = np.stack([edges[j][idx[:, j]] for j in range(n)], -1) * np.diag(S)
    hi = np.stack([edges[j][idx[:, j] + 1] for j in range(n)], -1) * np.diag(S)
    lo_t, hi_t = torch.as_tensor(lo, dtype=DTYPE), torch.as_tensor(hi, dtype=DTYPE)
    # widen outward by one part in 1e12 so the float product S * z never shrinks the box
    pad = 1e-12 * (hi_t - lo_t).abs() + 1e-300
    F = cl.f(Jet.seed(Interval(lo_t - pad, hi_t + pad), 2))
    H = F.hess  # (B, n_out, n, n) w.r.t. x
    mag = torch.maximum(H.lo.abs(), H.hi.abs()).amax(0).numpy()  # (n, n, n)
    s = np.diag(S)
    Hz = mag * s[None, :, None] * s[None, None, :] / s[:, None, None]  # S H_i S / s_i
    # |r_i(z)| <= (1/2) |z|^T Hz_i |z| <= (1/2) lambda_max(sym Hz_i) |z|^2 (Hz_i >= 0 entrywise, so its
    # spectral norm is its largest eigenvalue; the max with the transpose keeps the bound sound)
    Hs = np.maximum(Hz, np.transpose(Hz, (0, 2, 1)))
    lam = np.linalg.eigvalsh(Hs)[:, -1] + _FP_SLACK * np.sqrt((Hs**2).sum(axis=(1, 2)))
    return float(np.sqrt((lam**2).sum()) * (1.0 + _FP_SLACK))


def local_certificate(cl: ClosedLoop, settings: LMISettings = LMISettings(), P_x: np.ndarray | None = None) -> LocalCertificate:
    """Prove an ellipsoid around x = 0 invariant and attractive (module docstring).

    ``P_x`` (x coordinates) fixes the quadratic form instead of solving the LMI for it, e.g. a
    quadratic V's own matrix: then E = {V <= c} is a certified level of V itself."""
    t0 = perf_counter()
    time, dt = cl.time, cl.dt
    lo, hi = cl.box.lo.numpy(), cl.box.hi.numpy()
    n = cl.n_x

    def fail(reason: str, eig=()) -> LocalCertificate:
        return LocalCertificate(Evidence.UNDECIDED, reason, time, eigenvalues=list(eig), wall_time=perf_counter() - t0)

    if not (np.all(lo < 0) and np.all(hi > 0)):
        return fail("the equilibrium x = 0 is not inside the box")
    try:
        J, f0 = cl.jacobian_at_zero()
    except NotSmooth as err:
        return fail(f"closed loop not differentiable at 0 ({err})")
    A_mid, A_rad = J.mid.numpy(), (0.5 * J.width).numpy()
    s = 0.5 * (hi - lo)
    S, Sinv = np.diag(s), np.diag(1.0 / s)
    f0_abs = torch.maximum(f0.lo.abs(), f0.hi.abs()).numpy()
    exact = bool(((f0.lo == 0) & (f0.hi == 0)).all()) and not settings.f_error
    if settings.f_error:
        f0_abs = f0_abs + np.asarray(settings.f_error, dtype=np.float64) * (1 + _FP_SLACK)
    delta = 0.0 if exact else float(np.linalg.norm(f0_abs / s)) * (1 + _FP_SLACK)
    Az = Sinv @ A_mid @ S
    a_rad = float(np.linalg.norm(Sinv @ A_rad @ S) * (1 + _FP_SLACK))
    eig = np.linalg.eigvals(A_mid if time == "continuous" else np.eye(n) + dt * A_mid)
    unstable = np.max(eig.real) >= 0 if time == "continuous" else np.max(np.abs(eig)) >= 1
    if unstable:
        return fail("the closed-loop linearisation is not stable (eigenvalues " + ", ".join(f"{e:.4g}" for e in eig) + ")", eig)
    if P_x is None:
        P, msg = _solve_lmi(Az, time, dt, settings.solver)
        if P is None:
            return fail(msg, eig)
    else:
        P = S @ (0.5 * (np.asarray(P_x, dtype=np.float64) + np.asarray(P_x, dtype=np.float64).T)) @ S

    p_min, p_max = _sym_eig_bounds(P)
    if p_min <= 0:
        return fail("LMI solution is not positive definite after rounding", eig)
    eye = np.eye(n)
    if time == "continuous":
        gamma = -_sym_eig_bounds(Az.T @ P + P @ Az, 2 * np.linalg.norm(Az) * np.linalg.norm(P))[1]
        adp = ad_norm = 0.0
    else:
        Ad = eye + dt * Az
        gamma = -_sym_eig_bounds(Ad.T @ P @ Ad - P, np.linalg.norm(Ad) ** 2 * np.linalg.norm(P) + np.linalg.norm(P))[1]
        adp = float(np.linalg.norm(Ad.T @ P, 2) * (1 + _FP_SLACK))
        ad_norm = float(np.linalg.norm(Ad, 2) * (1 + _FP_SLACK))
    if gamma <= 0:
        return fail("LMI solution fails the decrease inequality after rounding", eig)
    Pinv_diag = np.diag(np.linalg.inv(P))

    def ultimate(kappa: float, q: float = 0.0) -> float:
        """c_u (module docstring). Continuous: r = 2 |P| delta / kappa, c_u = |P| r^2. Discrete:
        W(z+) - W(z) <= -kappa |z|^2 + b |z| + c0 with b = 2 dt delta (|A_d^T P| + dt |P| q),
        c0 = dt^2 |P| delta^2, negative for |z| > r (the positive root); a step from |z| <= r
        lands in |z+| <= |A_d| r + dt (q r + delta); c_u = |P| max(r, that)^2."""
        if delta == 0:
            return 0.0
        if time == "continuous":
            r = 2.0 * p_max * delta / kappa
            return p_max * r * r * (1 + _FP_SLACK)
        b = 2.0 * dt * delta * (adp + dt * p_max * q)
        c0 = dt * dt * p_max * delta * delta
        r = (b + math.sqrt(b * b + 4.0 * kappa * c0)) / (2.0 * kappa)
        reach = ad_norm * r + dt * (q * r + delta)
        return p_max * max(r, reach) ** 2 * (1 + 1e-6)
    zmax = np.minimum(-lo, hi) / s * settings.box_fraction

    def decay(c: float) -> tuple[float, float | None, float]:
        """The proven decay rate on E_c (<= 0: not proven), M, and q (|r(z)| <= q |z| on E_c)."""
        zbox = np.sqrt(c * Pinv_diag) * (1 + _FP_SLACK)
        if np.any(zbox > zmax):
            return -math.inf, None, 0.0
        try:
            M = _hessian_bound(cl, zbox, S, settings.hessian_splits)
        except NotSmooth:  # a saturation or kink inside E: no Taylor bound there
            return -math.inf, None, 0.0
        R = math.sqrt(c / p_min) * (1 + _FP_SLACK)
        q = a_rad + 0.5 * M * R  # |r(z)| <= q |z| on E
        if time == "continuous":
            kappa = gamma - 2.0 * p_max * q
        else:
            kappa = gamma - 2.0 * dt * adp * q - dt * dt * p_max * q * q
        if delta > 0 and kappa > 0 and ultimate(kappa, q) > 0.25 * c:
            return -math.inf, M, q  # the offset's ball is not far inside E
        return kappa, M, q

    c = float(np.min(zmax**2 / Pinv_diag))
    good, rate, M_good, q_good = None, 0.0, None, 0.0
    for _ in range(settings.max_halvings):
        r, M, q = decay(c)
        if r > 0:
            good, rate, M_good, q_good = c, r, M, q
            break
        c *= 0.5
    if good is None:
        # the P found (x coordinates) stays on the undecided record: the proven core may still use it
        Px = Sinv @ P @ Sinv
        why = (f"x = 0 is not an equilibrium of the closed loop (|f_cl(0)| up to {float(f0_abs.max()):.3g}) and no ellipsoid "
               "holds the offset's ultimate bound" if delta > 0 else
               "the Taylor remainder bound beats the linear decay on every ellipsoid tried")
        return replace(fail(why, eig), P=0.5 * (Px + Px.T))
    hi_c = 2.0 * good if good < float(np.min(zmax**2 / Pinv_diag)) else good
    for _ in range(settings.refine_steps if hi_c > good else 0):
        mid = 0.5 * (good + hi_c)
        r, M, q = decay(mid)
        if r > 0:
            good, rate, M_good, q_good = mid, r, M, q
        else:
            hi_c = mid
    Px = Sinv @ P @ Sinv
    return LocalCertificate(Evidence.VERIFIED, "ok", time, P=0.5 * (Px + Px.T), c=good, decay=rate, eigenvalues=list(eig),
                            remainder_M=M_good, ultimate_c=ultimate(rate, q_good), offset=delta,
                            wall_time=perf_counter() - t0)
