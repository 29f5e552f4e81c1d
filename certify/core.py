"""A proven core without the Taylor remainder: Jacobian enclosures over boxes, in P's norm.

For a quadratic form W(x) = x^T P x and the closed loop f (continuous) or the Euler map
F(x) = x + dt f(x) (discrete), with f(0) = f0 (enclosed soundly; 0 for an exact equilibrium):

    f(x) = f0 + Abar(x) x,   Abar(x) = int_0^1 Df(s x) ds

(mean value theorem along the segment [0, x]; for a Lipschitz f with kinks, Df is any element of
Clarke's generalised Jacobian, which the first-order jets enclose too). Cover the ellipsoid
E_c = {W <= c} (convex, contains 0, hence every segment [0, x], x in E_c) by boxes; on each box
the jets enclose Df as A_c +- Delta (entrywise). The matrix conditions

- continuous:  lambda_max(A^T P + P A) <= -gamma,
- discrete:    lambda_max(A_d^T P A_d - P) <= -gamma,  A_d = I + dt A,

define convex sets of A (lambda_max is convex and the first is affine in A; the second is
||(P - gamma I)^-1/2 A_d^T P^1/2|| <= 1 in disguise). A box is proven when every A in its
enclosure satisfies the condition with gamma_b > 0:
lambda_max(N(A)) <= lambda_max(N(A_c)) + ||N(A) - N(A_c)||_2 with the perturbation bounded by
2 || |P| Delta ||_F (continuous) or 2 dt ||P A_dc||_F e + ||P||_F e^2, e = dt ||Delta||_F
(discrete), and every rounding of the float64 products and of the eigensolver covered by stated
margins. Then Abar(x), an average of Df over a segment inside E_c, satisfies the condition with
gamma = min_b gamma_b, so

- continuous: Wdot <= -gamma |x|^2 + 2 ||P|| |f0| |x|,
- discrete:   sqrt(W(x+)) <= q sqrt(W(x)) + dt sqrt(||P||) |f0|,  q = sqrt(1 - gamma / ||P||),

and E_c is invariant and attractive: every trajectory in it converges to 0 (f0 = 0) or ends in
{W <= ultimate_c}, required far inside E_c (<= c / 4). Unlike the LMI step's Taylor bound, the
margin does not shrink towards the origin: only where the Jacobian varies (angles, saturation)
do boxes need splitting, and E_c may be most of the certified region. c is bisected.
"""

from __future__ import annotations

import math
from typing import Any
from dataclasses import dataclass
from time import perf_counter

import numpy as np
import torch

from certify.certificate import Evidence
from certify.closedloop import ClosedLoop
from certify.intervals import DTYPE, Interval
from certify.jets import Jet, NotSmooth
from certify.lmi import LocalCertificate
from certify.quadratic import affine_nodes, ellipsoid_range

EPS = float(np.finfo(np.float64).eps)
#: relative slack on float64 norms and eigenvalues (their rounding is of order n eps)
_SLACK = 1e-9


@dataclass(frozen=True)
class CoreSettings:
    """Effort of the core search: boxes per level, bisection steps, batch size."""

    max_boxes: int = 8192
    batch_size: int = 1024
    max_halvings: int = 8
    refine_steps: int = 5
    #: the ellipsoid's bounding box may use at most this fraction of the distance to the box faces
    box_fraction: float = 0.999
    #: seconds for the whole search of one P (checked between levels and within one); the best
    #: level proven by then is kept
    time_budget: float = 15.0
    #: clip pi's affine nodes to their range over the ellipsoid (:func:`ellipsoid_refinement`)
    refine: bool = True


@dataclass
class CoreCheck:
    """One level c: proven or not, the uniform rate gamma, the boxes used."""

    proven: bool
    gamma: float
    n_boxes: int
    reason: str = ""


def _exact_symmetric(P: np.ndarray) -> np.ndarray:
    """The upper triangle mirrored: exactly symmetric (no rounding)."""
    U = np.triu(P)
    return U + np.triu(P, 1).T


def _norm2_bound(M: torch.Tensor) -> torch.Tensor:
    """An upper bound of the spectral norm of each (nonnegative) matrix: min(||M||_F,
    sqrt(||M||_1 ||M||_inf)) (Hoelder), before the caller's rounding slack."""
    fro = torch.linalg.matrix_norm(M, "fro")
    holder = torch.sqrt(M.sum(-2).amax(-1) * M.sum(-1).amax(-1))
    return torch.minimum(fro, holder)


def _gamma_continuous(A: Interval, P: torch.Tensor) -> torch.Tensor:
    """Per box: gamma_b with lambda_max(A^T P + P A) <= -gamma_b for every A in the enclosure."""
    n = P.shape[0]
    Ac = 0.5 * (A.lo + A.hi)
    D = torch.maximum(A.hi - Ac, Ac - A.lo) * (1 + 4 * EPS) + 1e-300
    Pa = P.abs()
    M = P @ Ac
    N = M + M.transpose(-1, -2)  # exactly symmetric
    g = n * EPS / (1 - n * EPS)
    round_N = 2.2 * g * (Pa @ Ac.abs())  # forming P A_c (twice) and the sum
    lam = torch.linalg.eigvalsh(N)[..., -1]
    fro = lambda X: torch.linalg.matrix_norm(X, "fro")  # noqa: E731 (a local shorthand)
    eig_err = _SLACK * (fro(N) + fro(round_N)) + fro(round_N)
    pert = 2.0 * _norm2_bound(Pa @ D)
    return -(lam + eig_err + pert * (1 + _SLACK))


def _gamma_discrete(A: Interval, P: torch.Tensor, dt: float) -> torch.Tensor:
    """Per box: gamma_b with lambda_max(A_d^T P A_d - P) <= -gamma_b, A_d = I + dt A, every A in the enclosure."""
    n = P.shape[0]
    eye = torch.eye(n, dtype=DTYPE)
    Ac = 0.5 * (A.lo + A.hi)
    D = torch.maximum(A.hi - Ac, Ac - A.lo) * (1 + 4 * EPS) + 1e-300
    Adc = eye + dt * Ac
    r1 = 2 * EPS * (1 + dt * Ac.abs())  # rounding of I + dt A_c, entrywise
    fro = lambda X: torch.linalg.matrix_norm(X, "fro")  # noqa: E731
    e = (dt * fro(D) + fro(r1)) * (1 + _SLACK)  # ||A_d - A_dc||_2 for every A in the enclosure
    PA = P @ Adc
    N = Adc.transpose(-1, -2) @ PA - P
    N = 0.5 * (N + N.transpose(-1, -2))
    g = (2 * n + 2) * EPS / (1 - (2 * n + 2) * EPS)
    round_N = g * (Adc.abs().transpose(-1, -2) @ P.abs() @ Adc.abs() + P.abs())
    lam = torch.linalg.eigvalsh(N)[..., -1]
    eig_err = _SLACK * (fro(N) + fro(round_N)) + fro(round_N)
    pert = 2.0 * fro(PA) * e + fro(P) * e * e
    return -(lam + eig_err + pert * (1 + _SLACK))


def _refiner(lo: np.ndarray, hi: np.ndarray):
    """v -> v with its value interval clipped to [lo, hi] (never inverted; a box whose value range
    misses [lo, hi] holds no state of the ellipsoid, so any value is sound for it)."""
    L, U = torch.as_tensor(lo, dtype=DTYPE), torch.as_tensor(hi, dtype=DTYPE)

    def clip(iv: Interval) -> Interval:
        shape = iv.lo.shape[1:]
        l, u = L.reshape(shape), U.reshape(shape)
        return Interval(torch.minimum(torch.maximum(iv.lo, l), u), torch.maximum(torch.minimum(iv.hi, u), l))

    def fn(v: Any) -> Any:
        if isinstance(v, Jet):
            return Jet(clip(v.val), v.grad, v.hess)
        return clip(v) if isinstance(v, Interval) else v

    return fn


def ellipsoid_refinement(cl: ClosedLoop, P: np.ndarray, c: float) -> dict:
    """{node of pi: refiner}: every node of pi that is affine in x, clipped to its exact range over
    E_c = {x^T P x <= c} (support function, rounded outward). Sound for the states of E_c, which are
    the only ones the core's mean-value argument evaluates the Jacobian at; it keeps a saturation
    that E_c never reaches from widening the Jacobian enclosure of boxes that stick out of E_c."""
    out = {}
    for name, (A, b) in affine_nodes(cl.pi.gm, cl.n_x).items():
        lo, hi = ellipsoid_range(A, b, P, c)
        out[name] = _refiner(lo, hi)
    return out


def _split_dim(cl: ClosedLoop, X: Interval, P: torch.Tensor, refine: dict | None = None) -> torch.Tensor:
    """The dimension to split per box: the one along which the Jacobian varies most in P's
    weighting (|P| |H_i| w_i from second-order jets), or the widest where f is not twice smooth."""
    w = X.hi - X.lo
    try:
        H = cl.f(Jet.seed(X, 2), refine=refine).hess  # (B, n_out, n, n)
    except NotSmooth:
        return w.argmax(-1)
    mag = torch.maximum(H.lo.abs(), H.hi.abs())  # (B, n_out, n_j, n_i): d (Df)_{o j} / d x_i
    var = mag * w[:, None, None, :]
    score = torch.einsum("pq,bqji->bi", P.abs(), var)
    score = torch.where(torch.isfinite(score), score, torch.full_like(score, math.inf))
    return torch.where((score > 0).any(-1), score.argmax(-1), w.argmax(-1))


def prove_level(cl: ClosedLoop, P: np.ndarray, c: float, settings: CoreSettings = CoreSettings(),
                deadline: float = math.inf) -> CoreCheck:
    """Branch-and-bound of the matrix condition over boxes covering E_c = {x^T P x <= c} (module
    docstring); undecided when the box budget or the ``deadline`` (perf_counter) runs out."""
    Pt = torch.as_tensor(P, dtype=DTYPE)
    half = torch.as_tensor(np.sqrt(c * np.diag(np.linalg.inv(P))) * (1 + 1e-6), dtype=DTYPE)
    refine = ellipsoid_refinement(cl, P, c) if settings.refine else None
    lo_s, hi_s = [-half.unsqueeze(0)], [half.unsqueeze(0)]
    gamma, n_boxes = math.inf, 0
    while lo_s:
        lo, hi = torch.cat(lo_s), torch.cat(hi_s)
        lo_s, hi_s = [], []
        for s in range(0, lo.shape[0], settings.batch_size):
            X = Interval(lo[s:s + settings.batch_size], hi[s:s + settings.batch_size])
            n_boxes += X.shape[0]
            if n_boxes > settings.max_boxes or perf_counter() > deadline:
                return CoreCheck(False, gamma, n_boxes, f"undecided after {n_boxes} boxes")
            W = ((X @ Pt) * X).sum(-1)  # interval enclosure of x^T P x
            meets = ~(W.lo > c)  # boxes wholly outside E_c need nothing
            if not bool(meets.any()):
                continue
            X = Interval(X.lo[meets], X.hi[meets])
            A = cl.f(Jet.seed(X, 1), refine=refine).grad  # (B, n, n): Df enclosed over each box (at its states in E_c)
            gb = _gamma_continuous(A, Pt) if cl.time == "continuous" else _gamma_discrete(A, Pt, cl.dt)
            ok = gb > 0  # NaN (an unbounded enclosure) is never ok
            if bool(ok.any()):
                gamma = min(gamma, float(gb[ok].min()))
            if bool((~ok).any()):
                Y = Interval(X.lo[~ok], X.hi[~ok])
                if bool(((Y.hi - Y.lo) < 1e-9 * (2 * half)).all(-1).any()):
                    return CoreCheck(False, gamma, n_boxes, "the condition fails on an unsplittable box")
                d = _split_dim(cl, Y, Pt, refine).unsqueeze(-1)
                m = 0.5 * (Y.lo.gather(-1, d) + Y.hi.gather(-1, d))
                lo_s += [Y.lo, Y.lo.scatter(-1, d, m)]
                hi_s += [Y.hi.scatter(-1, d, m), Y.hi]
    return CoreCheck(gamma > 0 and math.isfinite(gamma), gamma, n_boxes)


def _offset(cl: ClosedLoop) -> float:
    """A sound upper bound of |f(0)| (0 when the enclosure is exactly 0)."""
    f0 = cl.f(Interval.point(torch.zeros(1, cl.n_x, dtype=DTYPE)))[0]
    if bool(((f0.lo == 0) & (f0.hi == 0)).all()):
        return 0.0
    return float(torch.maximum(f0.lo.abs(), f0.hi.abs()).norm()) * (1 + _SLACK)


def ultimate_level(time: str, gamma: float, p_max: float, delta: float, dt: float) -> float:
    """ultimate_c (module docstring): continuous r = 2 ||P|| delta / gamma, c_u = ||P|| r^2;
    discrete b / (1 - q) with b = dt sqrt(||P||) delta, q = sqrt(1 - gamma / ||P||), squared."""
    if delta == 0:
        return 0.0
    if time == "continuous":
        r = 2.0 * p_max * delta / gamma
        return p_max * r * r * (1 + _SLACK)
    q = math.sqrt(max(0.0, 1.0 - gamma / p_max))
    b = dt * math.sqrt(p_max) * delta
    return (b / (1.0 - q)) ** 2 * (1 + 1e-6)


def core_certificate(cl: ClosedLoop, P: np.ndarray, c_start: float, settings: CoreSettings = CoreSettings(),
                     eigenvalues: list | None = None) -> LocalCertificate:
    """The largest c found with E_c = {x^T P x <= c} inside the box and proven invariant and
    attractive by :func:`prove_level`: from ``c_start`` (halved until proven), doubled until a level
    fails, then bisected; as a LocalCertificate (status VERIFIED, or UNDECIDED with the reason), so
    the rest of the pipeline uses it like the LMI's ellipsoid."""
    t0 = perf_counter()
    P = _exact_symmetric(np.asarray(P, dtype=np.float64))
    eig = list(eigenvalues or [])

    def undecided(why: str) -> LocalCertificate:
        return LocalCertificate(Evidence.UNDECIDED, f"core: {why}", cl.time, eigenvalues=eig, wall_time=perf_counter() - t0)

    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return undecided("P is not positive definite")
    if np.linalg.cond(P) > 1e9:  # the bounding box of E_c is exact only up to cond(P) eps
        return undecided("P is too ill-conditioned")
    lo, hi = cl.box.lo.reshape(-1).numpy(), cl.box.hi.reshape(-1).numpy()
    if not (np.all(lo < 0) and np.all(hi > 0)):
        return undecided("the equilibrium x = 0 is not inside the box")
    p_max = float(np.linalg.eigvalsh(P)[-1]) * (1 + _SLACK)
    zmax = np.minimum(-lo, hi) * settings.box_fraction
    c_top = float(np.min(zmax**2 / np.diag(np.linalg.inv(P)))) / (1 + 1e-5)  # E_c inside the box
    delta = _offset(cl)
    deadline = t0 + settings.time_budget

    def check(c: float) -> CoreCheck:
        if perf_counter() > deadline:
            return CoreCheck(False, math.nan, 0, f"time budget of {settings.time_budget:g} s spent")
        r = prove_level(cl, P, c, settings, deadline)
        if r.proven and delta > 0 and ultimate_level(cl.time, r.gamma, p_max, delta, cl.dt) > 0.25 * c:
            return CoreCheck(False, r.gamma, r.n_boxes, "the offset's ultimate set is not far inside E_c")
        return r

    c = min(c_start, c_top)
    good, last = None, None
    for _ in range(settings.max_halvings):
        last = check(c)
        if last.proven:
            good = (c, last)
            break
        c *= 0.5
    if good is None:
        return undecided(last.reason if last is not None and last.reason else "the matrix condition fails on every level tried")
    bad = None
    while bad is None and good[0] < c_top:
        c = min(2.0 * good[0], c_top)
        r = check(c)
        if r.proven:
            good = (c, r)
        else:
            bad = c
    for _ in range(settings.refine_steps if bad is not None else 0):
        mid = math.sqrt(good[0] * bad)  # bisect on log c
        r = check(mid)
        if r.proven:
            good = (mid, r)
        else:
            bad = mid
    c, r = good
    return LocalCertificate(Evidence.VERIFIED, f"core: Jacobian enclosures over {r.n_boxes} boxes", cl.time, P=P, c=c,
                            decay=r.gamma, eigenvalues=eig, remainder_M=None,
                            ultimate_c=ultimate_level(cl.time, r.gamma, p_max, delta, cl.dt), offset=delta,
                            wall_time=perf_counter() - t0)
