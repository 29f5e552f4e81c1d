"""The face condition for a quadratic V, proven on the ellipsoid slice of each face.

In continuous time S = {x in B : V(x) <= rho} needs, on each face x_d = b of the box B (b = hi_d:
s = +1, b = lo_d: s = -1), V(x) > rho or s f_d(x) < 0 (certify.search.roa, ``faces_hold``). For
V(x) = x^T S_true x (recognised by :mod:`certify.bounds.quadratic`: float S with |S_true - S|_2 <= err)
only the slice {x : x_d = b, V(x) <= rho} of the face matters, an (n-1)-dimensional ellipsoid.

**Coordinates.** With T = S[k, k] and s_d = S[k, d] (k: the other coordinates), the minimiser of
x^T S x on the hyperplane is y* = -b T^-1 s_d. In float64: y_c ~ y*, T ~ L L^T (Cholesky),
F = L^-T R with R orthogonal, its first column along F^T a_k (a = row d of the Jacobian of f_cl
at 0: f_d's linear part then depends on z_1 alone). States are x = x0 + E z, z in R^(n-1), with
x0 = b e_d + P y_c and E = P F (P: the embedding of the coordinates k), an exact affine bijection
onto the hyperplane for the float x0 and E. Then

    V_true(x0 + E z) = z^T G z + 2 g . z + c,  G = E^T S_true E,  g = E^T S_true x0,  c = x0^T S_true x0,

with |G - I|_2 <= delta (interval products with S, plus err |E|_F^2), g in an interval vector
(+- err |E|_F |x0|) and c in an interval (+- err |x0|^2), all rounded outward.

**Bounds.** On a z-box Z: V_true >= (1 - delta) min_Z |z|^2 + sum_i min(2 g_i Z_i) + c_lo, so Z
holds no state of the slice when that exceeds rho (rule ``above``). The root box is
[-R, R]^(n-1), R = (|g| + sqrt(|g|^2 + (1 - delta)(rho - c_lo))) / (1 - delta) (V <= rho
forces |z| <= R); no real R: the slice is empty. A box whose contraction to B is empty (interval
propagation through the rows of x - x0 = E z, as :meth:`certify.search.shell.ShellProblem.contract`)
holds no state of the face (``outside``). Else X = (x0 + E Z) cap B (x_d = b exactly) and s f_d is
bounded by the natural interval extension intersected with the mean-value form in z about
c = x0 + E z_c, with f's first-order jets seeded in z and centred (certify.bounds.jets.centred: every node's
value narrowed by its own mean-value form about c, so the correlated rotor commands of a quadrotor's
torque get the range of their sum),

    s f_d(x) in s f_d(c) + s D_z f_d(X') (z - z_c),   X' = hull(X, c),

(the segments [c, x], x in X, lie in the box X' and in x0 + E Z, both convex: there the forms
hold); sup < 0 closes the box (``proven``). (UAV LQR at 0.069, face x_9 = 2, boxes of half-width
0.3 R around states of the slice: 6% closed without the centring, all with it.) Undecided
boxes are bisected on the coordinate with the largest |(J E)_j| x width_j, their centres and random
points re-evaluated in float64: a state of the face in B with V <= rho and s f_d >= 0 ends the
search ``falsified`` (a witness, as for :class:`certify.search.roa.InflowOrAbove`). ``verified`` only when
every box closed. With ``record`` the partition is kept as a bisection tree of z-boxes
(:class:`certify.search.shell.ZTree`), which certify.check.claims.shell replays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from time import perf_counter

import numpy as np
import torch

from certify.search import progress
from certify.search.bab import BaBResult
from certify.bounds.closedloop import ClosedLoop
from certify.bounds.intervals import DTYPE, Interval, down, up
from certify.bounds.jets import NotSmooth, centred
from certify.bounds.quadratic import QuadraticForm
from certify.search.shell.kernels import fro_up, imatmul, ipoint
from certify.search.shell.problem import ShellProblem
from certify.search.shell.tree import ZTree, bisect_open, finish
from certify.certificate.format import FACE_METHOD as METHOD, FACE_RULES



@dataclass(frozen=True)
class FaceSettings:
    """Budgets of one face proof."""

    max_boxes: int = 400_000
    time_limit: float = 30.0
    batch_size: int = 2048
    contract_rounds: int = 2
    #: boxes narrower than this fraction of R on every side are not split further
    min_width: float = 1e-7
    seed: int = 0
    #: random float64 states tried per batch in the most suspicious undecided boxes
    attack_boxes: int = 32


@dataclass
class FaceResult(BaBResult):
    """A BaB result of one face with its coordinates x = x0 + E z; with ``record``, ``z_leaves``
    holds every closed z-box (lo, hi, rule code of :data:`FACE_RULES`; the tree boxes of
    :class:`certify.search.shell.ZTree`, which tile [-R, R]^(n-1)) and, when verified, ``z_tree`` the
    partition (:meth:`certify.search.shell.ZTree.result`; None for an empty slice). ``tree`` (x-boxes)
    stays None."""

    x0: np.ndarray | None = field(default=None, repr=False)
    E: np.ndarray | None = field(default=None, repr=False)
    z_leaves: tuple | None = field(default=None, repr=False)
    z_tree: tuple | None = field(default=None, repr=False)
    delta: float = 0.0
    R: float = 0.0


class _Rows:
    """The state box of the coordinates k shifted by x0, seen through x - x0 = E z (what
    :meth:`ShellProblem.contract` reads: ``Wt`` and ``domain``)."""

    def __init__(self, Ek: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
        self.Wt, self.domain = Ek, Interval(lo, hi)


class FaceProblem:
    """The slice coordinates and the bounds of one face x_d = b (module docstring). ValueError when
    T is not positive definite in float64 (then the caller falls back)."""

    def __init__(self, cl: ClosedLoop, Q: QuadraticForm, lo: torch.Tensor, hi: torch.Tensor, d: int, b: float, rho: float):
        n = cl.n_x
        self.cl, self.d, self.b, self.rho, self.n = cl, d, float(b), float(rho), n
        self.sign = 1.0 if self.b == float(hi[d]) else -1.0
        self.lo, self.hi = lo.to(DTYPE), hi.to(DTYPE)
        k = [i for i in range(n) if i != d]
        self.k = k
        S = 0.5 * (Q.S + Q.S.T)
        T = S[np.ix_(k, k)]
        try:
            Lc = np.linalg.cholesky(T)
        except np.linalg.LinAlgError as e:
            raise ValueError(f"the face's quadratic is not positive definite: {e}") from None
        F = np.linalg.solve(Lc.T, np.eye(n - 1))  # L^-T: F^T T F ~ I
        try:
            a = cl.jacobian_at_zero()[0].mid.numpy()[d, k]
        except NotSmooth:
            a = np.zeros(n - 1)
        c1 = F.T @ a
        if np.linalg.norm(c1) > 0:  # rotate: the first coordinate along f_d's linear part
            Rq, _ = np.linalg.qr(np.column_stack([c1, np.eye(n - 1)]))
            F = F @ Rq[:, : n - 1]
        yc = -self.b * np.linalg.solve(T, S[k, d])
        x0 = np.zeros(n)
        x0[d] = self.b
        x0[k] = yc
        E = np.zeros((n, n - 1))
        E[k, :] = F
        self.x0, self.E = x0, E
        self.x0t, self.Et = torch.as_tensor(x0, dtype=DTYPE), torch.as_tensor(E, dtype=DTYPE)
        Si, Ei, xi = ipoint(S), ipoint(E), ipoint(x0)
        Ef, xf = fro_up(self.Et), fro_up(self.x0t)
        G = imatmul(imatmul(ipoint(E.T), Si), Ei) - Interval.point(torch.eye(n - 1, dtype=DTYPE))
        self.delta = float(up(torch.tensor(fro_up(torch.maximum(G.lo.abs(), G.hi.abs())) + Q.err * Ef * Ef * (1 + 1e-12))))
        if not self.delta < 0.5:
            raise ValueError(f"slice whitening too inaccurate (delta = {self.delta:.3g})")
        eg = Q.err * Ef * xf * (1 + 1e-12)
        g = (imatmul(ipoint(E.T), Si) * xi.unsqueeze(-2)).sum(-1)
        self.g = Interval(down(g.lo - eg), up(g.hi + eg))
        c = (xi * (Si * xi.unsqueeze(-2)).sum(-1)).sum(-1)
        ec = Q.err * xf * xf * (1 + 1e-12)
        self.c = Interval(down(c.lo - ec), up(c.hi + ec))
        one = Interval.point(torch.tensor(1.0, dtype=DTYPE)) - self.delta  # 1 - delta, enclosed
        gn = Interval.point(torch.tensor(fro_up(torch.maximum(self.g.lo.abs(), self.g.hi.abs())), dtype=DTYPE))
        disc = gn.square() + one * (self.rho - self.c)  # >= |g|^2 + (1 - delta)(rho - c_true)
        self.empty = bool(disc.hi < 0)
        self.R = math.inf if self.empty else float(((gn + disc.clamp(min=0.0).sqrt()) / one).hi)
        self.one = one
        # rows k of x - x0 = E z, the box shifted by x0 (outward)
        Bk = Interval(self.lo[k], self.hi[k]) - self.x0t[k]
        self.rows = _Rows(self.Et[k], Bk.lo, Bk.hi)

    def embed(self, z: torch.Tensor) -> torch.Tensor:
        """x = x0 + E z in float64 (x_d = b exactly: row d of E is 0)."""
        x = z.to(DTYPE) @ self.Et.T + self.x0t
        x[..., self.d] = self.b
        return x

    def v_lower(self, Z: Interval) -> torch.Tensor:
        """A lower bound of V_true(x0 + E z) over each z-box (module docstring)."""
        zmin = torch.where(Z.lo > 0, Z.lo, torch.where(Z.hi < 0, -Z.hi, torch.zeros_like(Z.lo)))
        q = Interval.point(zmin).square().sum(-1)
        return (self.one * q + (2.0 * self.g * Z).sum(-1) + self.c).lo

    def x_box(self, Z: Interval) -> Interval:
        """(x0 + E Z) cap B, with x_d = b exactly."""
        X = Z.linear(self.Et, self.x0t).intersect(Interval(self.lo, self.hi))
        lo, hi = torch.minimum(X.lo, X.hi), torch.maximum(X.lo, X.hi)
        lo[:, self.d], hi[:, self.d] = self.b, self.b
        return Interval(lo, hi)

    def flow_upper(self, Z: Interval) -> tuple[torch.Tensor, torch.Tensor]:
        """(an upper bound of s f_d over the states of each z-box in B, the split score per z
        coordinate |(J E)_j| width_j). The one place the enclosures of f are made."""
        X = self.x_box(Z)
        F = self.cl.f(X)[..., self.d] * self.sign
        score = (Z.hi - Z.lo).clone()
        try:
            ub, sc = self._mean_value(X, Z)
            F = F.intersect(Interval(torch.full_like(ub, -math.inf), ub))
            score = sc
        except NotSmooth:  # a kink in some box: the mean-value form on the smooth ones
            u = self.cl.pi(X)
            kink = ((u.lo < self.cl.u_low) & (u.hi > self.cl.u_low)) | ((u.lo < self.cl.u_high) & (u.hi > self.cl.u_high))
            smooth = ~kink.any(-1)
            if bool(smooth.any()) and not bool(smooth.all()):
                try:
                    ub, sc = self._mean_value(X[smooth], Z[smooth])
                    hi = F.hi.clone()
                    hi[smooth] = torch.minimum(hi[smooth], ub)
                    F = Interval(F.lo, hi)
                    score[smooth] = sc
                except NotSmooth:
                    pass
        return F.hi, score

    def _mean_value(self, X: Interval, Z: Interval) -> tuple[torch.Tensor, torch.Tensor]:
        """(the upper bound, the split score) of the mean-value form in z with f's jets centred
        (module docstring): seeded in z about c = x0 + E z_c over X' = hull(X, c), every node narrowed
        by its own mean-value form about c (certify.bounds.jets.centred: a sum of rotor commands gets the range
        of the sum), so s f_d <= s f_d(c) + s D_z f_d (Z - z_c)."""
        B = Z.shape[0]
        zc = Z.mid
        C = Interval.point(zc).linear(self.Et, self.x0t)  # c = x0 + E z_c, enclosed
        # the segments [c, x], x in X: in the box X' and in x0 + E Z (both convex), where the forms hold
        Xh = Interval.hull(X, C)
        grad = Interval.point(self.Et.expand(B, *self.Et.shape))
        with centred(Xh, C, 1, grad, Z - zc) as xj:
            fj = self.cl.f(xj)
        JE = fj.grad[:B][..., self.d, :] * self.sign  # d/dz of s f_d (B, n-1)
        Fc = fj.val[B:][..., self.d] * self.sign
        ub = torch.minimum((Fc + (JE * (Z - zc)).sum(-1)).hi, (fj.val[:B][..., self.d] * self.sign).hi)
        score = torch.maximum(JE.lo.abs(), JE.hi.abs()) * (Z.hi - Z.lo)
        return ub, score + 1e-9 * score.amax(-1, keepdim=True) + 1e-300 * (Z.hi - Z.lo)

    def witness(self, z: torch.Tensor) -> tuple[torch.Tensor, float] | None:
        """A state x0 + E z of the face in B with V <= rho and s f_d >= 0 (float64), or None."""
        if z.shape[0] == 0:
            return None
        x = self.embed(z)
        x = x[((x >= self.lo) & (x <= self.hi)).all(-1)]
        if x.shape[0] == 0:
            return None
        with torch.no_grad():
            v = self.cl.V64(x)
            g = torch.minimum(self.rho - v, self.sign * self.cl.f64(x)[..., self.d])
        ok = g >= 0
        if not bool(ok.any()):
            return None
        i = int(torch.where(ok, g, -torch.inf).argmax())
        return x[i].clone(), float(g[i])


def prove_face(cl: ClosedLoop, Q: QuadraticForm, lo: torch.Tensor, hi: torch.Tensor, d: int, b: float, rho: float,
               settings: FaceSettings = FaceSettings(), record: bool = False) -> FaceResult:
    """Prove or refute, on the face x_d = b of the box [lo, hi]: V(x) > rho or s f_d(x) < 0 (module
    docstring). The counterexample of a ``falsified`` result is a full state x (n,). ValueError when
    the slice coordinates do not apply. ``record``: keep the partition (:class:`certify.search.shell.ZTree`)."""
    t0 = perf_counter()
    fp = FaceProblem(cl, Q, lo.reshape(-1), hi.reshape(-1), d, b, rho)
    m = cl.n_x - 1
    gen = torch.Generator().manual_seed(settings.seed)
    n_boxes = 0
    stuck: list[Interval] = []
    R = fp.R if math.isfinite(fp.R) else 1.0
    stack_lo = torch.full((1, m), -R, dtype=DTYPE)
    stack_hi = torch.full((1, m), R, dtype=DTYPE)
    tree = ZTree(stack_lo[0], stack_hi[0], bool(record) and not fp.empty)

    def result(status: str, hit=None, undecided=None) -> FaceResult:
        und = 0.0
        if undecided is not None and undecided.shape[0]:
            und = float(((undecided.hi - undecided.lo) / (2 * fp.R)).prod(-1).sum())
        done = status == "verified" and tree.on
        return FaceResult(status=status, counterexample=None if hit is None else hit[0],
                          counterexample_g=None if hit is None else hit[1], n_boxes=n_boxes, undecided_fraction=und,
                          proven_fraction=1.0 - und if status != "falsified" else 0.0, wall_time=perf_counter() - t0,
                          margin=0.0, method=METHOD, rho=rho, rho0=0.0, undecided=undecided, x0=fp.x0, E=fp.E,
                          z_leaves=tree.leaves() if tree.on else None, z_tree=tree.result() if done else None,
                          delta=fp.delta, R=fp.R)

    if fp.empty:  # no state of the hyperplane has V <= rho
        return result("verified")
    while stack_lo.shape[0] > 0:
        if n_boxes >= settings.max_boxes or perf_counter() - t0 > settings.time_limit:
            break
        nb = progress.take(min(settings.batch_size, stack_lo.shape[0]))  # (the box budget: certify.search.progress)
        if nb == 0:
            break
        olo, ohi = stack_lo[-nb:], stack_hi[-nb:]
        stack_lo, stack_hi = stack_lo[:-nb], stack_hi[:-nb]
        tree.pop(nb)
        n_boxes += nb
        Z, empty = ShellProblem.contract(fp.rows, Interval(olo, ohi), settings.contract_rounds)
        tree.close(empty, FACE_RULES["outside"])
        above = ~empty & (fp.v_lower(Z) > fp.rho)
        tree.close(above, FACE_RULES["above"])
        live = ~(empty | above)
        Z, olo, ohi = Z[live], olo[live], ohi[live]
        tree.keep(live)
        if olo.shape[0] == 0:
            continue
        ub, score = fp.flow_upper(Z)
        proven = ub < 0  # (a NaN never proves)
        tree.close(proven, FACE_RULES["proven"])
        Z, olo, ohi, ub, score = Z[~proven], olo[~proven], ohi[~proven], ub[~proven], score[~proven]
        tree.keep(~proven)
        if olo.shape[0] == 0:
            continue
        zs = [Z.mid]
        kk = min(settings.attack_boxes, olo.shape[0])
        worst = torch.argsort(torch.nan_to_num(ub, nan=math.inf), descending=True)[:kk]
        zs.append(Z.lo[worst] + (Z.hi[worst] - Z.lo[worst]) * torch.rand(kk, m, generator=gen, dtype=DTYPE))
        hit = fp.witness(torch.cat(zs))
        if hit is not None:
            return result("falsified", hit, Interval(torch.cat([stack_lo, olo]), torch.cat([stack_hi, ohi])))
        # split the contracted boxes (they still cover every state of the original box in B)
        stack_lo, stack_hi = bisect_open(Z.lo, Z.hi, score, settings.min_width * fp.R, tree, stuck, stack_lo, stack_hi)
    return finish(result, stack_lo, stack_hi, stuck)
