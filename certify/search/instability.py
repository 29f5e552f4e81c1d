"""A proof that the closed loop has an unstable equilibrium next to x = 0 (a sound ``falsified``).

``prove_unstable(cl)`` proves two things about the true closed loop f_cl(x) = f(x, sat(pi(x)); xi)
(continuous time xdot = f_cl(x); discrete time the Euler map x+ = x + dt f_cl(x), whose fixed
points are the zeros of f_cl as well), with interval arithmetic (outward rounding) in every step:

1. **An equilibrium x* in a tiny box X** (0 itself is often an equilibrium only up to rounding, or
   displaced by a float32 trim). J(X) is the first-order jet of f_cl over X: an interval matrix
   holding, row by row, every Clarke generalised gradient of f_cl on X (``certify.bounds.jets``), so for
   x, y in X each row obeys f_i(x) - f_i(y) = g_i . (x - y) with g_i in row i of J(X) (mean value
   theorem; Lebourg's for the Lipschitz kinks of relu and clamp), i.e. f(x) - f(y) = S (x - y)
   with S in J(X).

   *Krawczyk's theorem* (Krawczyk 1969; Moore 1977; Neumaier, Interval Methods for Systems of
   Equations, 1990, Thm 5.1.8). Let x_c in X, Y a real matrix and
   K(X) = x_c - Y f(x_c) + (I - Y J(X)) (X - x_c). If K(X) is inside X, and every matrix
   M in I - Y J(X) has |M|_inf < 1, then f has exactly one zero x* in X.
   Proof: phi(x) = x - Y f(x) = x_c - Y f(x_c) + (I - Y S)(x - x_c) lies in K(X), so the
   continuous phi maps the box X into itself and has a fixed point (Brouwer); |I - Y S|_inf < 1
   makes Y S, hence Y and S, nonsingular, so phi(x*) = x* gives f(x*) = 0, and two zeros x, y give
   S (x - y) = 0, x = y.

2. **x* is unstable.** With a symmetric float matrix P and e = x - x*, W(x) = e^T P e:
   continuous  dW/dt = 2 e^T P f(x) = e^T (S^T P + P S) e,
   discrete    W(x+) - W(x) = e^T (S_d^T P S_d - P) e,  S_d = I + dt S,
   with S in J(X) (the mean-value matrix of f between x* and x). If, for every A in J(X),
   continuous:  A^T P + P A >= q I,        discrete:  (I + dt A)^T P (I + dt A) - P >= q I,
   with q > 0 (proven below over the whole interval matrix), then W grows on X by at least
   q |e|^2 (per unit time, per step).

   *Chetaev's instability theorem* (Khalil, Nonlinear Systems, Thm 4.3; its discrete form by the
   same argument). If W(x* + t v) = t^2 v^T P v > 0 for some v (proven: v^T P v > 0 in interval
   arithmetic, v P's top eigenvector), every trajectory starting in X with W > 0, which includes
   states arbitrarily close to x*, has W(t) >= W(0) exp(q t / p) (discrete: W_k >= W_0 (1 + q / p)^k),
   p >= lambda_max(P), while it stays in X; W is bounded on X, so it leaves X. x* is not Lyapunov
   stable.

   *The linearisation* (where f_cl is differentiable at x*, A* = Df_cl(x*) lies in J(X)). The
   same growth argument applied to the linear flow gives the quantitative half of the inertia
   theorems:
   continuous (Ostrowski-Schneider 1962: A^T P + P A > 0 implies A has no eigenvalue on the
   imaginary axis and as many eigenvalues with positive real part as P has positive eigenvalues):
   A^T P + P A >= q I, q > 0, and v^T P v > 0  =>  max Re lambda(A) >= q / (2 lambda_max(P)) > 0;
   discrete (Stein's inertia theorem, Taussky 1964, Wimmer 1973: A^T P A - P > 0 implies no
   eigenvalue on the unit circle and as many outside it as P has positive eigenvalues):
   A^T P A - P >= q I, q > 0, and v^T P v > 0  =>  rho(A) >= sqrt(1 + q / lambda_max(P)) > 1.
   (|e^{At} v|^2 >= W(t) / p >= e^{q t / p} W(0) / p and |A^k v|^2 >= (1 + q / p)^k W(0) / p, and
   the growth rate of |e^{At}| is max Re lambda(A), that of |A^k|^(1/k) is rho(A).)
   Sign convention: with ``>= q I`` (W increasing), P's *positive* eigenvalues count the unstable
   eigenvalues; A = a > 0 scalar gives 2 a P = q, P > 0.

What is proven, in words: the closed loop has exactly one equilibrium x* in X (within ``distance``
of 0 in every coordinate), and x* is unstable: states arbitrarily close to it leave X, and its
linearisation has an eigenvalue with real part >= ``rate`` (continuous) or modulus >= ``rate``
(discrete). So x = 0 (if x* = 0) is not asymptotically stable, and no certificate whose invariant
sets shrink into X (an invariant ellipsoid around 0 whose trajectories end in an ultimate set
inside X, a Lyapunov level set with V decreasing down to such a set) can hold for this loop.

The matrix conditions are checked soundly: the products are Interval arithmetic over J(X) (so
they hold for every A in it), the symmetric interval result N_c +- N_r has
lambda_min >= lambda_min(N_c) - |N_r|_F (Weyl) - 1e3 n eps |N_c|_F (the backward error of the
symmetric eigensolver on the float matrix N_c, as in ``certify.bounds.quadratic``); lambda_max(P) <= |P|_F.
P solves A_c^T P + P A_c = I (continuous) or A_c,d^T P A_c,d - P = I (discrete) for the centre
A_c of J(X) (scipy), but P is only a candidate: nothing about it is assumed, everything is checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from time import perf_counter

import numpy as np
import scipy.linalg as sla
import torch

from certify.bounds.closedloop import ClosedLoop
from certify.bounds.intervals import DTYPE, Interval, IntervalError
from certify.bounds.jets import Jet, NotSmooth

_EPS = float(np.finfo(float).eps)


@dataclass(frozen=True)
class InstabilitySettings:
    """Box sizes tried (relative to the state box's half-widths, smallest first: the tightest J(X)),
    float64 Newton steps towards x*, and how far from 0 the Newton centre may move (relative)."""

    radii: tuple[float, ...] = (1e-12, 1e-10, 1e-8, 1e-6, 1e-4)
    newton_steps: int = 8
    max_offset: float = 1e-3


@dataclass
class InstabilityProof:
    """Outcome of :func:`prove_unstable` (module docstring); ``proven`` False means nothing is
    claimed (never that the loop is stable)."""

    proven: bool
    reason: str
    time: str
    box: tuple[list, list] | None = None  # X = [lo, hi]: it holds exactly one equilibrium x*
    distance: float | None = None  # max |x| over X: x* is within this of 0 in every coordinate
    eigenvalues: list = field(default_factory=list)  # of A_c (continuous) or I + dt A_c (discrete), float
    P: np.ndarray | None = None
    q: float | None = None  # lambda_min of the Lyapunov (Stein) matrix over J(X) is >= q > 0
    p_max: float | None = None  # >= lambda_max(P)
    direction: list | None = None  # v with v^T P v >= vPv > 0: W > 0 along x* + t v
    vPv: float | None = None
    rate: float | None = None  # proven: max Re lambda(A*) >= rate (continuous), rho(A*_d) >= rate (discrete)
    jacobian_width: float | None = None  # max width of J(X)
    wall_time: float = 0.0

    def to_dict(self) -> dict:
        return {
            "proven": self.proven, "reason": self.reason, "time": self.time,
            "box": None if self.box is None else [list(self.box[0]), list(self.box[1])], "distance": self.distance,
            "eigenvalues": [[float(np.real(e)), float(np.imag(e))] for e in self.eigenvalues],
            "P": None if self.P is None else np.asarray(self.P).tolist(), "q": self.q, "p_max": self.p_max,
            "direction": self.direction, "vPv": self.vPv, "rate": self.rate,
            "jacobian_width": self.jacobian_width, "wall_time": self.wall_time,
        }


# ---- sound helpers -------------------------------------------------------------------------------
def _frobenius_up(R: torch.Tensor) -> float:
    """An upper bound on |R|_F (interval arithmetic on the squares, sum and sqrt)."""
    return float(Interval.point(R).square().sum().sqrt().hi)


def sym_lambda_min_lower(N: Interval) -> float:
    """A lower bound on lambda_min of every symmetric matrix in the interval matrix N.

    N and N^T enclose the same symmetric matrices, so their intersection does; it is C +- R with C
    symmetric; Weyl: lambda_min(C + E) >= lambda_min(C) - |E|_2 >= lambda_min(C) - |R|_F; the float
    eigenvalue of C is off by at most the solver's backward error, 1e3 n eps |C|_F (generous)."""
    N = N.intersect(N.transpose(0, 1))
    C = N.mid
    R = torch.maximum(N.hi - C, C - N.lo)
    Cn = C.numpy()
    lam = float(np.linalg.eigvalsh(0.5 * (Cn + Cn.T)).min())
    back = 1e3 * Cn.shape[0] * _EPS * _frobenius_up(C)
    return lam - back - _frobenius_up(R)


def lyapunov_matrix(J: Interval, P: np.ndarray, time: str, dt: float) -> Interval:
    """Encloses A^T P + P A (continuous) or A_d^T P A_d - P, A_d = I + dt A (discrete), for every
    A in the interval matrix J (P symmetric float: (J^T P)^T = P J)."""
    Pt = torch.as_tensor(P, dtype=DTYPE)
    if time == "continuous":
        T = J.transpose(0, 1).matmul(Pt)
        return T + T.transpose(0, 1)
    Ad = Interval.point(torch.eye(J.shape[0], dtype=DTYPE)) + J * dt
    return Ad.transpose(0, 1).matmul(Pt) @ Ad - Pt


def positive_direction(P: np.ndarray) -> tuple[np.ndarray, float]:
    """P's top eigenvector v and a lower bound on v^T P v (interval arithmetic: > 0 proves that P has
    a positive eigenvalue, whatever the eigensolver's accuracy)."""
    v = np.linalg.eigh(P)[1][:, -1]
    vt = torch.as_tensor(v, dtype=DTYPE)
    Pv = Interval.point(vt.unsqueeze(0)).matmul(torch.as_tensor(P, dtype=DTYPE))[0]
    return v, float((Pv * vt).sum().lo)


# ---- part 1: the equilibrium ---------------------------------------------------------------------
def _jacobian(cl: ClosedLoop, X: Interval) -> Interval:
    """J(X): the first-order jet of f_cl over the box X (n,), an (n, n) interval matrix."""
    return cl.f(Jet.seed(X.unsqueeze(0), 1)).grad[0]


def newton_centre(cl: ClosedLoop, steps: int, limit: np.ndarray) -> np.ndarray:
    """float64 Newton iterates from 0 on f_cl; the one with the smallest scaled |f_cl| that stays
    within ``limit`` of 0 (a candidate centre only: Krawczyk decides)."""
    x = torch.zeros(cl.n_x, dtype=DTYPE)
    best, best_f = x.numpy().copy(), math.inf
    for _ in range(steps + 1):
        with torch.no_grad():
            fx = cl.f64(x.unsqueeze(0))[0]
        size = float((fx.abs() / torch.as_tensor(limit)).max())
        if not math.isfinite(size) or bool((x.abs() > torch.as_tensor(limit)).any()):
            break
        if size < best_f:
            best, best_f = x.numpy().copy(), size
        if size == 0.0:
            break
        A = _jacobian(cl, Interval.point(x)).mid
        try:
            x = x - torch.linalg.solve(A, fx)
        except RuntimeError:
            break
    return best


def krawczyk(cl: ClosedLoop, xc: np.ndarray, r: np.ndarray) -> tuple[Interval, Interval] | str:
    """(X, J(X)) when Krawczyk's test (module docstring, part 1) proves exactly one zero of f_cl in
    X = [xc - r, xc + r]; otherwise the reason it failed."""
    xt = torch.as_tensor(xc, dtype=DTYPE)
    rt = torch.as_tensor(r, dtype=DTYPE)
    X = Interval(xt - rt, xt + rt)
    X = Interval(torch.minimum(X.lo, xt), torch.maximum(X.hi, xt))  # x_c in X despite rounding
    try:
        J = _jacobian(cl, X)
        fc = cl.f(Interval.point(xt.unsqueeze(0)))[0]
        Y = torch.as_tensor(np.linalg.inv(J.mid.numpy()), dtype=DTYPE)
    except (NotSmooth, IntervalError, np.linalg.LinAlgError) as err:
        return f"no Jacobian enclosure or Newton matrix on the box ({err})"
    I = Interval.point(torch.eye(cl.n_x, dtype=DTYPE))
    M = I - J.transpose(0, 1).matmul(Y.T).transpose(0, 1)  # I - Y J(X)
    K = Interval.point(xt) - fc.matmul(Y.T) + (X - xt) @ M.transpose(0, 1)
    mag = torch.maximum(M.lo.abs(), M.hi.abs())
    contraction = float(Interval.point(mag).sum(-1).hi.max())
    if not (bool((K.lo >= X.lo).all() and (K.hi <= X.hi).all()) and contraction < 1.0):
        return f"Krawczyk's test fails on the box (contraction |I - Y J(X)|_inf <= {contraction:.3g})"
    return X, J


# ---- part 2: instability -------------------------------------------------------------------------
def candidate_P(Ac: np.ndarray, time: str, dt: float) -> np.ndarray | None:
    """P with A_c^T P + P A_c = I (continuous) or A_d^T P A_d - P = I, A_d = I + dt A_c (discrete),
    exactly symmetric; None when the equation is singular (eigenvalues summing to 0, or with
    product 1)."""
    try:
        if time == "continuous":
            P = sla.solve_continuous_lyapunov(Ac.T, np.eye(len(Ac)))
        else:
            Ad = np.eye(len(Ac)) + dt * Ac
            P = sla.solve_discrete_lyapunov(Ad.T, -np.eye(len(Ac)))
    except (np.linalg.LinAlgError, ValueError):
        return None
    P = 0.5 * (P + P.T)
    return P if np.all(np.isfinite(P)) else None


def _rate(q: float, p: float, time: str) -> float:
    """The proven bound (module docstring): q / (2 p) or sqrt(1 + q / p), rounded down."""
    r = q / (2.0 * p) if time == "continuous" else math.sqrt(1.0 + q / p)
    return r * (1.0 - 1e-12)


def _unstable_eigs(A: np.ndarray, time: str, dt: float) -> tuple[np.ndarray, bool]:
    """Float eigenvalues of A (continuous) or I + dt A (discrete), and whether any looks unstable."""
    if time == "continuous":
        eig = np.linalg.eigvals(A)
        return eig, bool(np.max(eig.real) > 0)
    eig = np.linalg.eigvals(np.eye(len(A)) + dt * A)
    return eig, bool(np.max(np.abs(eig)) > 1)


def prove_unstable(cl: ClosedLoop, settings: InstabilitySettings = InstabilitySettings()) -> InstabilityProof:
    """Prove an unstable equilibrium of ``cl`` next to 0 (module docstring), or say why not."""
    t0 = perf_counter()
    time, dt = cl.time, cl.dt
    s = (0.5 * (cl.box.hi - cl.box.lo)).numpy()
    centres = [np.zeros(cl.n_x)]
    try:
        xn = newton_centre(cl, settings.newton_steps, settings.max_offset * s)
    except (NotSmooth, IntervalError):
        xn = centres[0]
    if np.any(xn != 0):
        centres.append(xn)
    reason = "no box tried"
    for xc in centres:
        for eps in settings.radii:
            got = krawczyk(cl, xc, eps * s)
            if isinstance(got, str):
                reason = got
                continue
            proof = _instability(got[0], got[1], time, dt)
            proof.wall_time = perf_counter() - t0
            if proof.proven or "looks stable" in proof.reason:
                return proof
            reason = proof.reason
    return InstabilityProof(False, reason, time, wall_time=perf_counter() - t0)


def _instability(X: Interval, J: Interval, time: str, dt: float) -> InstabilityProof:
    """Part 2 on a box X proven to hold exactly one equilibrium, with J = J(X)."""
    Ac = J.mid.numpy()
    box = (X.lo.tolist(), X.hi.tolist())
    dist = float(torch.maximum(X.lo.abs(), X.hi.abs()).max())
    eig, unstable = _unstable_eigs(Ac, time, dt)
    common = dict(time=time, box=box, distance=dist, eigenvalues=list(eig), jacobian_width=float(J.width.max()))
    if not unstable:
        return InstabilityProof(False, "the linearisation looks stable (float eigenvalues of its centre)", **common)
    P = candidate_P(Ac, time, dt)
    if P is None:
        return InstabilityProof(False, "the Lyapunov (Stein) equation for P is singular", **common)
    q = sym_lambda_min_lower(lyapunov_matrix(J, P, time, dt))
    v, vPv = positive_direction(P)
    p_max = _frobenius_up(torch.as_tensor(P, dtype=DTYPE))
    facts = dict(P=P, q=q, p_max=p_max, direction=v.tolist(), vPv=vPv, **common)
    if not q > 0:
        return InstabilityProof(False, f"the Lyapunov inequality is not proven over J(X) (lambda_min >= {q:.3g})", **facts)
    if not vPv > 0:
        return InstabilityProof(False, "P has no proven positive direction", **facts)
    rate = _rate(q, p_max, time)
    what = f"max Re lambda >= {rate:.4g}" if time == "continuous" else f"spectral radius of the Euler map >= {rate:.10g}"
    return InstabilityProof(True, f"exactly one equilibrium in a box within {dist:.3g} of 0, and it is unstable ({what})",
                            rate=rate, **facts)
