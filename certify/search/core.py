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
from typing import Any, Callable
from dataclasses import dataclass, replace
from time import perf_counter

import numpy as np
import torch

from certify.search import progress
from certify.certificate.document import Evidence
from certify.bounds.closedloop import ClosedLoop
from certify.bounds.intervals import DTYPE, Interval
from certify.bounds.jets import Jet, NotSmooth, centred
from certify.search.lmi import LocalCertificate
from certify.bounds.quadratic import affine_nodes, ellipsoid_range
from certify.certificate.format import CORE_RULES

EPS = float(np.finfo(np.float64).eps)
#: relative slack on float64 norms and eigenvalues (their rounding is of order n eps)
_SLACK = 1e-9


@dataclass(frozen=True)
class CoreSettings:
    """Effort of the core search: boxes per level, bisection steps, batch size."""

    max_boxes: int = 8192
    batch_size: int = 1024
    max_halvings: int = 8
    #: where one box proves no level within ``max_halvings``, this many halvings below them with one
    #: box per level, the result kept when splitting proves none of the higher levels either (a
    #: 12-state loop whose splitting runs out of time: the Reptile-adapted UAV)
    deep_halvings: int = 16
    refine_steps: int = 5
    #: the ellipsoid's bounding box may use at most this fraction of the distance to the box faces
    box_fraction: float = 0.999
    #: seconds for the whole search of one P (checked between levels and within one); the best
    #: level proven by then is kept
    time_budget: float = 30.0
    #: clip pi's affine nodes to their range over the ellipsoid (:func:`ellipsoid_refinement`)
    refine: bool = True
    #: where the Jacobian's interval fails a box, try its first-order model (continuous time,
    #: :func:`_gamma_continuous_taylor`) before splitting
    taylor: bool = True
    #: narrow every node's value by its mean-value form about a point of the box in E_c
    #: (certify.bounds.jets.centred): the range of a sum of correlated terms, not the sum of their ranges
    centred: bool = True


@dataclass
class CoreCheck:
    """One level c: proven or not, the uniform rate gamma, the boxes used."""

    proven: bool
    gamma: float
    n_boxes: int
    reason: str = ""
    #: the boxes of the proof when recorded (:func:`prove_level`'s ``record``)
    record: dict | None = None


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


def _congruence(Nc: torch.Tensor) -> torch.Tensor:
    """T ~ (-N_c)^(-1/2) per box. Any float matrix is sound here: it only enters a congruence."""
    Nc = torch.nan_to_num(Nc, nan=0.0, posinf=0.0, neginf=0.0)  # (such a box fails in the rate)
    w, U = torch.linalg.eigh(-0.5 * (Nc + Nc.transpose(-1, -2)))
    w = torch.clamp(w, min=1e-12 * w.abs().amax(-1, keepdim=True).clamp(min=1e-300))
    return (U * w.rsqrt().unsqueeze(-2)) @ U.transpose(-1, -2)


def _congruence_rate(T: torch.Tensor, K: torch.Tensor, Z: torch.Tensor, s: torch.Tensor | float = 0.0) -> torch.Tensor:
    """gamma_b from T^T N T <= mu I for every N of the box, where K is the float T^T N_c T and
    Z >= 0 bounds every other term entrywise (the perturbation and all rounding, one triangle of
    it: Z + Z^T is charged) and s >= 0 the norm of any further symmetric term:
    mu = lambda_max(sym K) + ||Z + Z^T||_2 + s. When mu < 0,
    N <= mu T^-T T^-1, so lambda_max(N) <= mu / ||T||_2^2 and gamma_b = -mu / ||T||_2^2."""
    fro = lambda X: torch.linalg.matrix_norm(X, "fro")  # noqa: E731 (a local shorthand)
    finite = torch.isfinite(K).all(-1).all(-1) & torch.isfinite(Z).all(-1).all(-1)
    Ks = torch.nan_to_num(0.5 * (K + K.transpose(-1, -2)), nan=0.0, posinf=0.0, neginf=0.0)
    lam = torch.where(finite, torch.linalg.eigvalsh(Ks)[..., -1], torch.nan)
    mu = lam + _SLACK * fro(Ks) + (_norm2_bound(Z + Z.transpose(-1, -2)) + s) * (1 + _SLACK)
    sig = torch.linalg.matrix_norm(T, 2) * (1 + _SLACK) + _SLACK * fro(T)
    return torch.where(mu < 0, -mu / (sig * sig), -mu)  # (not proven: a rate <= 0)


def _centre_radius(A: Interval) -> tuple[torch.Tensor, torch.Tensor]:
    """A_c and D with A.lo >= A_c - D, A.hi <= A_c + D (rounded outward)."""
    Ac = 0.5 * (A.lo + A.hi)
    return Ac, torch.maximum(A.hi - Ac, Ac - A.lo) * (1 + 4 * EPS) + 1e-300


def _gamma_continuous(A: Interval, P: torch.Tensor) -> torch.Tensor:
    """Per box: gamma_b with lambda_max(A^T P + P A) <= -gamma_b for every A in the enclosure.

    A = A_c + Delta, |Delta| <= D, N(A) = N_c + P Delta + Delta^T P. In the congruence
    T ~ (-N_c)^(-1/2) the perturbation is weighed against N_c's own negativity in each direction
    (Weyl's lambda_max(N_c) + ||P Delta + Delta^T P|| charges all of it to the least negative
    one): T^T N T = T^T N_c T + T^T P Delta T + (.)^T, |T^T P Delta T| <= |T^T P| D |T|."""
    Ac, D = _centre_radius(A)
    T, TtP, U, K, g = _continuous_centre(P, Ac)
    Ta = T.abs()
    Z = ((4 * g) * ((U @ Ac.abs()) @ Ta) + (U @ D) @ Ta) * (1 + 8 * g)
    return _congruence_rate(T, K, Z)


def _continuous_centre(P: torch.Tensor, Ac: torch.Tensor) -> tuple:
    """The continuous-time congruence at the centre A_c: (T, fl(T^T P), U >= |T^T P|, K = the
    float T^T N_c T, g = gamma_n). T^T N_c T = Y + Y^T exactly with Y = T^T P A_c T, formed with
    three roundings (each caller charges 4 g |T^T P| |A_c| |T| for them)."""
    n = P.shape[0]
    g = n * EPS / (1 - n * EPS)
    M = P @ Ac
    T = _congruence(M + M.transpose(-1, -2))
    TtP = T.transpose(-1, -2) @ P
    U = TtP.abs() + g * (T.abs().transpose(-1, -2) @ P.abs())
    Y = (TtP @ Ac) @ T
    return T, TtP, U, Y + Y.transpose(-1, -2), g


def ellipsoid_factor(P: np.ndarray) -> tuple[torch.Tensor, float]:
    """(C, scale): every x with x^T P x <= c is C z with |z|^2 <= scale c (C ~ chol(P^-1) in
    float; scale = 1 / lambda_min(C^T P C), that eigenvalue bounded below with its rounding)."""
    n = P.shape[0]
    C = np.linalg.cholesky(np.linalg.inv(P))
    G = C.T @ P @ C
    g = 2 * n * EPS / (1 - 2 * n * EPS)
    err = 2.1 * g * np.linalg.norm(np.abs(C).T @ np.abs(P) @ np.abs(C), "fro")
    lam = float(np.linalg.eigvalsh(0.5 * (G + G.T))[0]) - _SLACK * np.linalg.norm(G, "fro") - err
    if not lam > 0:
        raise ValueError("P is not positive definite enough for the ellipsoid factor")
    return torch.as_tensor(C, dtype=DTYPE), 1.0 / lam


def _linear_map_norm(S: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Per box, an upper bound of sup_{|z| <= 1} ||sum_k (C z)_k S_k||_2 for symmetric S_k (B, k, n, n):
    with S'_j = sum_k C_kj S_k, the smaller of ||[vec S'_j]_j||_2 (the Frobenius norm bounds the
    spectral) and ||sum_j S'_j^2||_2^(1/2) (||sum z_j S'_j v|| <= sum |z_j| ||S'_j v|| <= |z| (v^T sum
    S'_j^2 v)^(1/2), Cauchy-Schwarz), the rounding of S' and of the products added."""
    B, k, n, _ = S.shape
    fro = lambda A: torch.linalg.matrix_norm(A, "fro")  # noqa: E731
    Sp = torch.einsum("kj,bkim->bjim", C, S)
    g = (k + 2 * n) * EPS / (1 - (k + 2 * n) * EPS)
    err = g * torch.einsum("kj,bkim->bjim", C.abs(), S.abs())  # |fl(S'_j) - S'_j| entrywise
    err_norm = torch.sqrt((fro(err) ** 2).sum(-1))  # >= sup_{|z| <= 1} ||sum_j z_j E_j||_F
    Smat = Sp.reshape(B, k, n * n).transpose(-1, -2)  # columns vec(S'_j)
    frob = torch.linalg.matrix_norm(Smat, 2) * (1 + _SLACK) + _SLACK * fro(Smat)
    G = torch.einsum("bjim,bjml->bil", Sp, Sp)
    Ga = torch.einsum("bjim,bjml->bil", Sp.abs(), Sp.abs())
    lam = torch.linalg.eigvalsh(0.5 * (G + G.transpose(-1, -2)))[..., -1] + _SLACK * fro(G) + g * fro(Ga)
    cs = torch.sqrt(lam.clamp(min=0.0)) * (1 + _SLACK)
    return torch.minimum(frob, cs) + err_norm * (1 + _SLACK)


def _gamma_continuous_taylor(cl: ClosedLoop, X: Interval, P: torch.Tensor, c: float, refine: dict | None,
                             ell: tuple[torch.Tensor, float], centre: bool = False) -> torch.Tensor:
    """Per box B: gamma_b with lambda_max(A^T P + P A) <= -gamma_b for A = Df(x), every x in B and E_c,
    from a first-order model of the Jacobian instead of its interval.

    With p in B and E_c (the box centre pulled into E_c) and t = x - p, the segment [p, x] lies in
    both (convex), so Df(x) = Df(p) + sum_k t_k H_k(xi), H_k = d Df / d x_k enclosed over B as
    Hc_k +- Hr_k. In the congruence of :func:`_gamma_continuous`, T^T N T = K + sum_k t_k S_k + R
    with S_k = sym(T^T P Hc_k T) kept as signed matrices and R entrywise below |T^T P| (Dp + sum_k
    |t_k| Hr_k) |T| (twice). ||sum_k t_k S_k|| <= min(sum_k h_k ||S_k||, ||S C|| |z| + ||sum_k p_k S_k||),
    x = C z (:func:`ellipsoid_factor`), the second using x in E_c. -inf where no such p is proven
    or f is not twice smooth on B."""
    n, B = P.shape[0], X.shape[0]
    fail = torch.full((B,), -math.inf, dtype=DTYPE)
    p, inside = _pull_in(X, P, c)
    Ip = Interval.point(p)
    try:
        # (B, n_out, n_j, n_k): d (Df)_{oj} / d x_k (with ``centre``: the centred jets about p)
        H = (_centred_f(cl, X, p, 2, refine) if centre else cl.f(Jet.seed(X, 2), refine=refine)).hess
    except NotSmooth:
        return fail
    Jp = cl.f(Jet.seed(Ip, 1), refine=refine).grad
    Ac, Dp = _centre_radius(Jp)
    Hc, Hr = _centre_radius(H)
    h = torch.maximum(X.hi - p, p - X.lo) * (1 + 4 * EPS)  # |t_k| <= h_k
    D = (Dp + torch.einsum("bojk,bk->boj", Hr, h)) * (1 + 2 * n * EPS)
    T, TtP, U, K, g = _continuous_centre(P, Ac)
    Ta = T.abs()
    Yk = torch.einsum("bio,bojk,bjm->bkim", TtP, Hc, T)  # T^T P Hc_k T, (B, k, n, n)
    S = Yk + Yk.transpose(-1, -2)
    Hca = Hc.abs()
    round_S = torch.einsum("bio,bojk,bk,bjm->bim", U, Hca, h, Ta)  # sum_k h_k |T^T P| |Hc_k| |T|
    Z = ((4 * g) * ((U @ Ac.abs()) @ Ta + round_S) + (U @ D) @ Ta) * (1 + 8 * g)
    fro = lambda A: torch.linalg.matrix_norm(A, "fro")  # noqa: E731
    norm2 = lambda A: torch.linalg.matrix_norm(A, 2) * (1 + _SLACK) + _SLACK * fro(A)  # noqa: E731
    s_box = (h * norm2(S)).sum(-1)
    C, scale = ell
    s_ell = _linear_map_norm(S, C) * math.sqrt(c * scale) + norm2(torch.einsum("bk,bkim->bim", p, S))
    extra = torch.minimum(s_box, s_ell) * (1 + 4 * n * EPS)
    out = _congruence_rate(T, K, Z, extra)
    return torch.where(inside & torch.isfinite(out), out, fail)


def _centred_f(cl: ClosedLoop, X: Interval, p: torch.Tensor, order: int, refine: dict | None) -> Jet:
    """f_cl's jet over the boxes X, every node's value narrowed by its mean-value form about the
    point p of each box (:class:`certify.bounds.jets.centred`). With ``refine`` (valid on E_c only) p must
    lie in E_c: the caller discards the boxes where that is not proven."""
    with centred(X, p, order) as xj:
        F = cl.f(xj, refine=refine)
    B = X.shape[0]
    return Jet(F.val[:B], F.grad[:B], None if F.hess is None else F.hess[:B])


def _pull_in(X: Interval, P: torch.Tensor, c: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(p, inside): each box's centre scaled towards 0 onto E_c = {x^T P x <= c} and clipped to the
    box, and whether p in E_c is proven (interval arithmetic)."""
    xc = 0.5 * (X.lo + X.hi)
    w = ((xc @ P) * xc).sum(-1)
    s = torch.where(w > 0, torch.sqrt(c / w.clamp(min=1e-300)) * (1 - 1e-6), torch.ones_like(w)).clamp(max=1.0)
    p = torch.minimum(torch.maximum(xc * s.unsqueeze(-1), X.lo), X.hi)
    Ip = Interval.point(p)
    return p, ((Ip @ P) * Ip).sum(-1).hi <= c


def _jacobian(cl: ClosedLoop, X: Interval, P: torch.Tensor, c: float, refine: dict | None, centre: bool) -> Interval:
    """Df_cl enclosed over each box's states in E_c: with ``centre``, from the centred jets about a
    point of each box proven in E_c (the plain jets on the boxes without one), else the plain jets."""
    if not centre:
        return cl.f(Jet.seed(X, 1), refine=refine).grad
    p, inside = _pull_in(X, P, c)
    if bool(inside.all()):
        return _centred_f(cl, X, p, 1, refine).grad
    A = cl.f(Jet.seed(X, 1), refine=refine).grad  # (the centred jets are inside these: only where p is in E_c)
    if bool(inside.any()):
        Ac = _centred_f(cl, X[inside], p[inside], 1, refine).grad
        lo, hi = A.lo.clone(), A.hi.clone()
        lo[inside], hi[inside] = Ac.lo, Ac.hi
        A = Interval(lo, hi)
    return A


def _gamma_discrete(A: Interval, P: torch.Tensor, dt: float) -> torch.Tensor:
    """Per box: gamma_b with lambda_max(A_d^T P A_d - P) <= -gamma_b, A_d = I + dt A, every A in the enclosure.

    A_d = A_dc + E, |E| <= dt D + (rounding of A_dc), so N = N_c + A_dc^T P E + E^T P A_dc + E^T P E;
    in the congruence T ~ (-N_c)^(-1/2) (as :func:`_gamma_continuous`) the terms are bounded by
    |T^T A_dc^T P| |E| |T| (twice) and (|E| |T|)^T |P| (|E| |T|)."""
    n = P.shape[0]
    eye = torch.eye(n, dtype=DTYPE)
    Ac, D = _centre_radius(A)
    Adc = eye + dt * Ac
    Ed = (dt * D + 2 * EPS * (1 + dt * Ac.abs())) * (1 + 4 * EPS)  # |A_d - A_dc| entrywise
    Pa, Ada = P.abs(), Adc.abs()
    Nc = Adc.transpose(-1, -2) @ (P @ Adc) - P
    Nc = 0.5 * (Nc + Nc.transpose(-1, -2))
    g = (2 * n + 2) * EPS / (1 - (2 * n + 2) * EPS)
    RN = g * (Ada.transpose(-1, -2) @ Pa @ Ada + Pa)  # |fl(N_c) - N_c| entrywise
    T = _congruence(Nc)
    Ta, Tt = T.abs(), T.transpose(-1, -2)
    W = Tt @ (Adc.transpose(-1, -2) @ P)
    U = W.abs() + 2.1 * g * (Ta.transpose(-1, -2) @ Ada.transpose(-1, -2) @ Pa)  # >= |T^T A_dc^T P|
    K = Tt @ Nc @ T
    ET = Ed @ Ta
    Z = (Ta.transpose(-1, -2) @ (RN + 2.1 * g * Nc.abs()) @ Ta + U @ ET + 0.5 * ET.transpose(-1, -2) @ Pa @ ET) * (1 + 4 * g)
    return _congruence_rate(T, K, Z)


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
            return v.with_val(clip(v.val))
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




def root_half_widths(P: np.ndarray, c: float) -> np.ndarray:
    """Half-widths of the box the core's partition starts from: E_c's bounding box sqrt(c (P^-1)_dd)
    widened 1e-6 relative, and further (x 10 at a time) along each coordinate where x^T P x - c > 0 on
    its faces does not hold by 4e-9 |P|_F (4 x the eigenvalue error certify.check allows when it
    proves it: with 1e-6 alone the margin fell below that for the Reptile-adapted UAV's P, condition
    number 1600, along a flat direction, and the checker rejected the core)."""
    half = np.sqrt(c * np.diag(np.linalg.inv(P)))
    out = half * (1 + 1e-6)
    need = 4e-9 * float(np.linalg.norm(P))
    for d in range(half.size):
        widen = 1e-6
        while widen < 1e-2:
            M = P.copy()
            M[d, d] -= c / (half[d] * (1 + widen)) ** 2
            if float(np.linalg.eigvalsh(0.5 * (M + M.T))[0]) > need:
                break
            widen *= 10
        out[d] = half[d] * (1 + widen)
    return out


def prove_level(cl: ClosedLoop, P: np.ndarray, c: float, settings: CoreSettings = CoreSettings(),
                deadline: float = math.inf, clip: bool = False, record: list | None = None) -> CoreCheck:
    """Branch-and-bound of the matrix condition over boxes covering E_c = {x^T P x <= c} (module
    docstring), or with ``clip`` its part in the loop's box (convex and holding 0 as well, so the
    mean-value argument is unchanged); undecided when the box budget or the ``deadline``
    (perf_counter) runs out. ``record``: a list that receives (lo, hi, rule, rate) per batch of
    closed boxes (rules :data:`CORE_RULES`; rate: gamma_b, 0 for an outside box); a proven level's
    CoreCheck also holds them concatenated (``record``)."""
    Pt = torch.as_tensor(P, dtype=DTYPE)
    half = torch.as_tensor(root_half_widths(P, c), dtype=DTYPE)
    refine = ellipsoid_refinement(cl, P, c) if settings.refine else None
    ell = ellipsoid_factor(P) if settings.taylor else None
    lo0, hi0 = -half.unsqueeze(0), half.unsqueeze(0)
    if clip:
        lo0, hi0 = torch.maximum(lo0, cl.box.lo.reshape(1, -1)), torch.minimum(hi0, cl.box.hi.reshape(1, -1))
    lo_s, hi_s = [lo0], [hi0]
    gamma, n_boxes = math.inf, 0
    while lo_s:
        lo, hi = torch.cat(lo_s), torch.cat(hi_s)
        lo_s, hi_s = [], []
        for s in range(0, lo.shape[0], settings.batch_size):
            X = Interval(lo[s:s + settings.batch_size], hi[s:s + settings.batch_size])
            n_boxes += X.shape[0]
            if n_boxes > settings.max_boxes or perf_counter() > deadline or not progress.room(X.shape[0]):
                return CoreCheck(False, gamma, n_boxes, f"undecided after {n_boxes} boxes")
            progress.take(X.shape[0])  # (the box budget: certify.search.progress)
            W = ((X @ Pt) * X).sum(-1)  # interval enclosure of x^T P x
            meets = ~(W.lo > c)  # boxes wholly outside E_c need nothing
            if record is not None and bool((~meets).any()):
                out = ~meets
                record.append((X.lo[out], X.hi[out], torch.full((int(out.sum()),), CORE_RULES["outside"]),
                               torch.zeros(int(out.sum()), dtype=DTYPE)))
            if not bool(meets.any()):
                continue
            X = Interval(X.lo[meets], X.hi[meets])
            A = _jacobian(cl, X, Pt, c, refine, settings.centred)  # (B, n, n): Df over each box (its states in E_c)
            gb = _gamma_continuous(A, Pt) if cl.time == "continuous" else _gamma_discrete(A, Pt, cl.dt)
            ok = gb > 0  # NaN (an unbounded enclosure) is never ok
            rule = torch.full(ok.shape, CORE_RULES["interval"])
            if settings.taylor and cl.time == "continuous" and bool((~ok).any()):
                idx = (~ok).nonzero().squeeze(-1)
                gt = _gamma_continuous_taylor(cl, Interval(X.lo[idx], X.hi[idx]), Pt, c, refine, ell, settings.centred)
                gb = gb.clone()
                gb[idx] = torch.where(gt > 0, gt, gb[idx])
                rule[idx[gt > 0]] = CORE_RULES["taylor"]
                ok = gb > 0
            if record is not None and bool(ok.any()):
                record.append((X.lo[ok], X.hi[ok], rule[ok], gb[ok]))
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
    proven = gamma > 0 and math.isfinite(gamma)
    rec = None
    if record is not None and proven:
        rec = {"lo": torch.cat([r[0] for r in record]), "hi": torch.cat([r[1] for r in record]),
               "rule": torch.cat([r[2] for r in record]), "rate": torch.cat([r[3] for r in record]),
               "refine": settings.refine, "taylor": settings.taylor and cl.time == "continuous"}
    return CoreCheck(proven, gamma, n_boxes, record=rec)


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
                     eigenvalues: list | None = None, faces: Callable[[float], bool] | None = None) -> LocalCertificate:
    """The largest c found with E_c = {x^T P x <= c} inside the box and proven invariant and
    attractive by :func:`prove_level`: from ``c_start`` (halved until proven), doubled until a level
    fails, then bisected, first with one box per level, then with splitting above the level found
    while the time budget lasts; as a LocalCertificate (status VERIFIED, or UNDECIDED with the reason), so
    the rest of the pipeline uses it like the LMI's ellipsoid.

    ``faces(c)`` (continuous time only) proves that on every face of the box the flow points into
    the box wherever x^T P x <= c; with it, levels past the box are tried: the proven set is then
    K = {x in box : x^T P x <= c} (``clipped``), invariant as the flow enters K through the faces
    and W decreases at its ellipsoidal boundary."""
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

    if faces is not None and cl.time != "continuous":
        raise ValueError("the face condition replaces E_c inside the box only in continuous time")
    c_hi = c_top if faces is None else math.inf

    def check(c: float, cap: int) -> CoreCheck:
        if perf_counter() > deadline:
            return CoreCheck(False, math.nan, 0, f"time budget of {settings.time_budget:g} s spent")
        clip = c > c_top
        r = prove_level(cl, P, c, replace(settings, max_boxes=cap), deadline, clip=clip, record=[])
        if r.proven and delta > 0 and ultimate_level(cl.time, r.gamma, p_max, delta, cl.dt) > 0.25 * min(c, c_top):
            # (far inside the part of E_c in the box, whose largest inscribed ellipsoid level is c_top)
            return CoreCheck(False, r.gamma, r.n_boxes, "the offset's ultimate set is not far inside E_c")
        if r.proven and clip and not faces(c):
            return CoreCheck(False, r.gamma, r.n_boxes, "the flow was not proven to enter the box on its faces")
        return r

    def search(c: float, cap: int, good: tuple | None, bad: float | None, halvings: int = settings.max_halvings) -> tuple:
        """Halve from c until proven (without a good level yet, at most ``halvings`` times), double
        until a level fails, then bisect on log c: (good (c, check) or None, the lowest failed level
        or None, last check)."""
        last = None
        for _ in range(halvings if good is None else 0):
            last = check(c, cap)
            if last.proven:
                good = (c, last)
                break
            bad, c = c, 0.5 * c
        if good is None:
            return None, bad, last
        while (bad is None or bad > 2.0 * good[0]) and good[0] < c_hi:
            c = min(2.0 * good[0], c_top) if good[0] < c_top else 2.0 * good[0]  # the box's level first
            last = check(c, cap)
            if last.proven:
                good = (c, last)
            else:
                bad = c
                break
        for _ in range(settings.refine_steps if bad is not None else 0):
            mid = math.sqrt(good[0] * bad)
            last = check(mid, cap)
            if last.proven:
                good = (mid, last)
            else:
                bad = mid
        return good, bad, last

    # one box first (cheap: a failed level costs one batch), then splitting above the level found
    good, bad, last = search(min(c_start, c_top), 1, None, None)
    if good is None:
        # one box each below the levels tried (cheap), kept for when splitting proves none of them
        deep, _, _ = search(min(c_start, c_top) * 0.5 ** settings.max_halvings, 1, None, None, settings.deep_halvings)
        good, bad, last = search(min(c_start, c_top), settings.max_boxes, None, None)
        good = deep if good is None else good
    elif bad is not None and perf_counter() < deadline:
        good, bad, _ = search(good[0], settings.max_boxes, good, min(4.0 * good[0], c_hi))
    if good is None:
        return undecided(last.reason if last is not None and last.reason else "the matrix condition fails on every level tried")
    c, r = good
    return LocalCertificate(Evidence.VERIFIED, f"core: Jacobian enclosures over {r.n_boxes} boxes", cl.time, P=P, c=c,
                            decay=r.gamma, eigenvalues=eig, remainder_M=None,
                            ultimate_c=ultimate_level(cl.time, r.gamma, p_max, delta, cl.dt), offset=delta,
                            wall_time=perf_counter() - t0, clipped=c > c_top, proof=r.record)
