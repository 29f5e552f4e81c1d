"""The checker's rules for the z-partitions (:mod:`certify.check`): the shell proof of the decrease
(certify.search.shell, ``shell-ratio``) and the faces proven on their ellipsoid slices (certify.search.faces,
``face-slice``), written again from their arguments in the checker's numpy arithmetic
(:mod:`certify.kernels.arith`); no search code is imported.

The proof file gives the coordinates (the shell: a float matrix W, x = W z; a face x_d = b: a float
point x0 and matrix E, x = x0 + E z) and a bisection tree of z-boxes whose splits carry their cut
(:func:`certify.check.tree_leaves` with ``cuts``): its leaves tile the tree's root box by
construction. Everything else is recomputed here from the checkpoint's V = x^T S_true x (S_true
inside the interval matrix S of :func:`interval_matrix`):

- G = W^T S_true W (face: E^T S_true E), by interval products, and delta >= |G - I|_2 (the
  Frobenius norm of the largest deviations); delta < 1/2 is required, so G is positive definite
  and W has full rank: every state is W z for one z (a face: every state of the hyperplane
  x_d = b is x0 + E z, as row d of E is 0 and x0_d = b exactly).
- The shell {rho0 <= V <= rho} lies in {r0 <= |z|^2 <= r1}, r0 = rho0 / (1 + delta),
  r1 = rho / (1 - delta) (V = z^T G z); the root box must hold the ball |z|^2 <= r1. A face's slice
  {V <= rho} has |z| <= R = (|g| + sqrt(|g|^2 + (1 - delta)(rho - c))) / (1 - delta) with
  V = z^T G z + 2 g.z + c (g = E^T S x0, c = x0^T S x0 enclosed), and the root must hold [-R, R];
  no real R (the discriminant's upper bound below 0): the slice is empty.
- Each leaf is first contracted to the states of the box B (interval propagation through the rows
  of x = W z, up to :data:`ROUNDS` rounds): every z of the leaf with W z in B stays in the
  contracted box, and an empty one holds no state ('outside'). The tree's boxes are larger than the
  search's (which split contracted boxes), but the fixed point of the propagation on a tree box lies
  inside the search's box, so the rounds recover it.
- 'above': (1 - delta) min |z|^2 > rho (face: (1 - delta) min |z|^2 + sum_i min 2 g_i z_i + c > rho);
  'below' (shell): (1 + delta) max |z|^2 < rho0.
- 'proven', the shell (continuous time; the split f_cl(x) = A x + r(x) holds for the checker's own
  float A, the midpoint of its enclosure of Df_cl(0)): Vdot + kappa V = z^T M z + 2 z.p(z) with
  M = W^T (S A + A^T S) W + kappa G and p = W^T S r(W z) (S the interval matrix: no error term);
  discrete time, V(x+) - (1 - kappa) V(x) = z^T M z + 2 z.p + r^T S r with A_d = I + dt A,
  x+ = A_d x + r(x), M = W^T (A_d^T S A_d - S) W + kappa G, p = W^T A_d^T S r, and x+ strictly inside
  B. p over the box by the mean-value form about x_c in X = (W Z) cap B (convex, so the segment
  stays in X): r(x) in r(x_c) + J (W (z - z_c) + (W z_c - x_c)), J = Dr(X) (first-order jets seeded
  in x). M <= diag(m), m_i = sup M_ii + |offdiag M|_F (Weyl). With an S-procedure multiplier nu
  (nu >= 0 with |z|^2 >= r0, nu <= 0 with |z|^2 <= r1):

      sup <= sum_i sup_{z_i in Z_i, p_i in P_i} [(m_i + nu) z_i^2 + 2 z_i p_i] - nu r_nu (+ sup r^T S r),

  each one-dimensional sup in closed form (:func:`parabola_sup`); the box passes when the best nu
  gives < 0.
- 'proven', the shell, with the proof's cubic curvature bound (``decrease.cubic.*``, continuous
  time): its SOS certificate of z^T diag(m) z + c(z) <= z^T diag(d) z on |z| <= s1 is verified for
  the checker's own m and its own Hessian H0 of f_cl at 0 (c(z) = sum_m z_m z^T (K W^T H0 W)_m z;
  :mod:`certify.kernels.cubic`), with s1^2 >= r1; then one more model bounds each box: coefficients d
  instead of m, and p3 = K r3(W z), r3 = r - H0[x, x] / 2, expanded like the second-order model
  (its remainder from H - H0 over the box). Also for the split's f_u when pi's value at 0 is strictly
  inside its limits (f_u = f_cl near 0).
- 'proven', the shell, the third-order model (v) (certify.search.shell's ``third``), tried on the boxes the models
  above leave open: p = K r(x_2) + K D dz + K H2[dz, dz] / 2 + K R3 with H2 the Hessian at the point
  x_2 = W z_2 (order-2 jets there) and |(K R3)_m| <= sum_ijl |(K T)_mijl| h_i h_j h_l / 6, T enclosing
  f's third derivatives in z over X (the checker's order-3 jets, seeded with W; pi's first affine node
  clipped as in (iii)); in 2 z.p, dz^T (sum_m z_2,m G_m) dz (G = K H2) joins the quadratic form and
  |sum_m dz_m dz^T G_m dz| <= sum_m h_m sum_ij |G_mij| h_i h_j goes to the constant. With the cubic bound
  also for r3 (G = K (H2 - H0), coefficients d).
- 'proven', a face (sign s = +1 on the upper face): s f_d < 0 over X = (x0 + E Z) cap B, by the
  natural enclosure intersected with the centred mean-value form in z about c = x0 + E z_c:
  s f_d(c) + s D_z f_d(X') (z - z_c), the jets seeded in z over X' = hull(X, c), each node narrowed by its
  mean-value form about c (the segments [c, x], x in X, lie in X' and in x0 + E Z).
- 'saturation', the shell (continuous time, pi = clamp(A_v x + b_v) read from the checkpoint's
  LinearPolicy, :mod:`certify.check.claims.sat`): the same bound with f_cl = f_u + G d, the models built from
  f_u (no clamp) and K G d (d = sat(v) - v from v's range over the leaf's states with |z|^2 <= r1,
  G = df/du over X and the hull of v's and sat(v)'s ranges) added to p; the split not applying (another
  pi, discrete time), no leaf closes by this rule. Old proof files (codes 0-3 only) are accepted: a stored
  rule table must agree with the checker's on every name it has.
- A stack of shells (certify.search.shell.prove_stacked: ``parts``, each under its own key ``decrease.partK``,
  innermost first, and the outermost under ``decrease`` with its own inner level ``shell_rho0``): each
  shell [a, b] is checked as above from its own W and partition, and the levels must chain (a_1 <= rho0,
  each a <= the previous b, the last b >= rho), so their union holds {rho0 <= V <= rho}.
A leaf its bounds do not close whole is bisected (:func:`certify.check._by_parts`, down to
:data:`DEPTH` levels); its parts may close by its rule or be empty ('proven' parts: any rule;
'saturation' parts: the split, 'above', 'below').
"""

from __future__ import annotations

import math

import numpy as np

from certify.certificate.format import FACE_METHOD, FACE_RULES, SHELL_METHOD, SHELL_RULES
from certify.kernels.arith import TINY, Iv, Jet, Kink, centred, dot
from certify.kernels.cubic import margin
from certify.check.claims.sat import SatSplit, parabola_sup
from certify.check.tree import by_parts, replay_tree

#: the methods whose proofs are z-partitions (BaBResult.method of certify.search.shell and certify.search.faces)
SHELL_RATIO, FACE_SLICE = SHELL_METHOD, FACE_METHOD
#: rounds of the contraction to B of each leaf (stops earlier when a round changes nothing)
ROUNDS = 12
#: bisection depth below a leaf the checker's bounds do not close whole
DEPTH = 8
#: the S-procedure multipliers tried, as fractions of the slowest decay rate of z^T M z
NU = (0.0, 0.25, 0.5, 0.75, 0.9, -0.25, -0.5)


# ---- interval linear algebra ---------------------------------------------------------------------------
def interval_matrix(S: np.ndarray) -> Iv:
    """An interval matrix holding S_true = (P + P^T) / 2 for S = fl(0.5 P + 0.5 P^T) (one rounding:
    |S_true - S| <= 2^-53 |S| entrywise, charged twice)."""
    e = np.abs(S) * 2.0**-52 + TINY
    return Iv(S - e, S + e)


def imat(a: Iv, b: Iv) -> Iv:
    """The interval matrix product a @ b over the last two axes (outward rounded)."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def fro_up(m: np.ndarray) -> float:
    """An upper bound of the Frobenius norm of m (outward rounded)."""
    v = np.abs(np.asarray(m, dtype=np.float64)).reshape(-1)
    return float(Iv(v).sqr().sum(-1).sqrt().hi)


def deviation(G: Iv) -> float:
    """delta >= |G - I|_2 for every matrix of the interval matrix G."""
    return fro_up((G - np.eye(G.shape[-1])).mag())



def contract(lo: np.ndarray, hi: np.ndarray, W: np.ndarray, blo: np.ndarray, bhi: np.ndarray,
             rounds: int = ROUNDS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lo, hi, empty): the boxes [lo, hi] of z shrunk to boxes still holding every z with W z in
    [blo, bhi] (row i: W_ij z_j in [blo_i, bhi_i] - sum_{k != j} W_ik z_k, divided by W_ij where
    |W_ij| > 1e-3 max_k |W_ik|); ``empty``: no such z in the box."""
    lo, hi = lo.copy(), hi.copy()
    n = W.shape[1]
    use = np.abs(W) > 1e-3 * np.abs(W).max(-1, keepdims=True)
    empty = np.zeros(lo.shape[0], dtype=bool)
    B = Iv(blo, bhi)
    for _ in range(rounds):
        changed = False
        for j in range(n):
            rows = use[:, j]
            if not rows.any():
                continue
            Wj = W[rows].copy()
            col = Wj[:, j].copy()
            Wj[:, j] = 0.0
            t = (B[rows] - Iv(lo, hi).linear(Wj)) / Iv(col)
            nlo = np.maximum(lo[:, j], t.lo.max(-1))
            nhi = np.minimum(hi[:, j], t.hi.min(-1))
            empty |= nlo > nhi  # (a NaN never empties a box)
            upd = ~empty & (nlo <= nhi) & ((nlo > lo[:, j]) | (nhi < hi[:, j]))
            changed |= bool(upd.any())
            lo[:, j] = np.where(upd, nlo, lo[:, j])
            hi[:, j] = np.where(upd, nhi, hi[:, j])
        if not changed:
            break
    return lo, hi, empty


def _root_error(root: np.ndarray, m: int, R: float, what: str) -> str | None:
    """None when the root box [lo, hi] (2, m) holds [-R, R]^m."""
    if root.shape != (2, m) or not (np.all(root[0] <= -R) and np.all(root[1] >= R)):
        return f"the tree's root box does not hold {what} |z| <= {R:.9g} around {{V <= rho}}"
    return None


def _zmin_sq(lo: np.ndarray, hi: np.ndarray) -> Iv:
    """|z|^2 over each box: [min, max] (outward)."""
    near = np.where(lo > 0, lo, np.where(hi < 0, -hi, 0.0))
    far = np.maximum(np.abs(lo), np.abs(hi))
    return Iv(Iv(near).sqr().sum(-1).lo, Iv(far).sqr().sum(-1).hi)


def _centre(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.clip(0.5 * lo + 0.5 * hi, lo, hi)


# ---- the shell --------------------------------------------------------------------------------------------
class ShellCheck:
    """The shell proof's claim recomputed for the float W (module docstring); ``why`` says what
    failed when the coordinates themselves do not hold (then no leaf can pass)."""

    def __init__(self, loop, S: np.ndarray, W: np.ndarray, rho: float, rho0: float, kappa: float,
                 blo: np.ndarray, bhi: np.ndarray):
        n = blo.size
        self.loop, self.rho, self.rho0, self.kappa, self.blo, self.bhi, self.n = loop, rho, rho0, kappa, blo, bhi, n
        self.why = None if getattr(loop, "u_err", None) is None else "the shell proof covers pi in real arithmetic only"
        if self.why is None and (W.shape != (n, n) or not np.isfinite(W).all()):
            self.why = "the shell's W is not a finite n x n matrix"
            return
        self.W = W
        Si, Wi, WT = interval_matrix(S), Iv(W), Iv(W.T)
        self.S = Si
        G = imat(imat(WT, Si), Wi)
        self.delta = deviation(G)
        if not self.delta < 0.5:
            self.why = f"W^T S W is not proven close to I (delta {self.delta:.3g})"
            return
        d = Iv(self.delta)
        self.r0 = (Iv(rho0) / (1.0 + d)).lo
        self.r1 = float((Iv(rho) / (1.0 - d)).hi)
        F0 = loop.f(Jet.seed(Iv(np.zeros((1, n))), 1)).g
        A = 0.5 * F0.lo[0] + 0.5 * F0.hi[0]  # any float A: r = f_cl - A x with that same A
        self.A = np.nan_to_num(A)
        Ai = Iv(self.A)
        if loop.time == "discrete":
            self.Ad = np.eye(n) + loop.dt * self.A
            Adi = Iv(self.Ad)
            N = imat(imat(Iv(self.Ad.T), Si), Adi) - Si
            self.K = imat(WT, imat(Iv(self.Ad.T), Si))  # W^T A_d^T S
            self.AdW = imat(Adi, Wi)
        else:
            N = imat(Si, Ai) + imat(Iv(self.A.T), Si)
            self.K = imat(WT, Si)  # W^T S
        M = imat(imat(WT, N), Wi) + Iv(kappa) * G
        off = M.mag() * (1.0 - np.eye(n))
        self.m = Iv(np.diagonal(M.hi)) + fro_up(off)
        self.m = self.m.hi
        scale = max(-float(self.m.max()), 1e-3 * float(np.abs(self.m).max()))
        self.nu = [f * scale for f in NU]
        #: the saturation split (rule 'saturation'), re-derived from the checkpoint's pi
        self.split = SatSplit(loop)
        self.split_AW = None if self.split.why is not None else imat(Iv(self.split.A), Wi)  # A_v W
        #: the cubic curvature bound (certify.kernels.cubic, the model (iv)): set by :meth:`use_cubic`
        self.cubic = None

    def use_cubic(self, d: np.ndarray, s1: float, G: np.ndarray, lam: np.ndarray, t: float) -> str | None:
        """Verify the proof's cubic bound z^T diag(m) z + c(z) <= z^T diag(d) z on |z| <= s1 for this
        loop's own m and Hessian at 0 (c(z) = sum_m z_m z^T C_m z, C = K W^T H0 W) and the ball holding
        the shell (s1^2 >= r1); then the leaves may use the model (iv). None when it holds, else why not."""
        if self.loop.time != "continuous":
            return "the cubic bound holds in continuous time only"
        n = self.n
        try:
            F0 = self.loop.f(Jet(Iv(np.zeros((1, n))), Iv(self.W[None]), None, 2))
        except Kink:
            return "f_cl has no second derivative at 0"
        H0 = F0.h[0] if F0.h is not None else Iv(np.zeros((n, n, n)))
        C = (self.K[:, :, None, None] * H0[None]).sum(1)  # C_m = sum_k K_mk H0_k (in z)
        d = np.asarray(d, dtype=np.float64).reshape(-1)
        s1 = float(s1)
        if not (d.shape == (n,) and (Iv(s1) * Iv(s1)).lo >= self.r1):
            return "the cubic bound's ball does not hold the shell"
        if not margin(self.m, d, C.lo, C.hi, s1, G, lam, float(t)) > 0:
            return "the cubic bound's SOS certificate does not verify"
        self.cubic = (d, H0, C, s1)
        return None

    def root_error(self, root: np.ndarray) -> str | None:
        """None when the root box holds the ball |z|^2 <= r1 (so every state of {V <= rho} is W z, z in it)."""
        return _root_error(root, self.n, float(Iv(self.r1).sqrt().hi), "the ball")

    def judge(self, Z: Iv, rule: np.ndarray) -> np.ndarray:
        """Whether each z-box is closed by its rule (module docstring)."""
        lo, hi, empty = contract(Z.lo, Z.hi, self.W, self.blo, self.bhi)
        ok = empty.copy()
        live = ~empty
        q = _zmin_sq(lo, hi)
        d = Iv(self.delta)
        above = ((1.0 - d) * Iv(q.lo)).lo > self.rho
        below = ((1.0 + d) * Iv(q.hi)).hi < self.rho0
        ok |= live & (rule == SHELL_RULES["above"]) & above
        ok |= live & (rule == SHELL_RULES["below"]) & below
        pr = live & (rule == SHELL_RULES["proven"]) & ~ok
        ok |= pr & (above | below)
        pr &= ~ok
        if pr.any():
            ok[pr] = self.decrease_upper(lo[pr], hi[pr]) < 0
        sat = live & (rule == SHELL_RULES["saturation"]) & ~ok
        ok |= sat & (above | below)
        sat &= ~ok
        if sat.any():
            ok[sat] = self.saturation_upper(lo[sat], hi[sat]) < 0
        return ok

    def saturation_upper(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The bound of :meth:`decrease_upper` by the saturation split (:mod:`certify.check.claims.sat`): the
        models of f_u with K G d added to p, d from v's range over the box's states with |z|^2 <= r1;
        +inf on every box where the split does not apply (pi not clamp(affine), discrete time)."""
        if self.split.why is not None:
            return np.full(lo.shape[0], np.inf)
        X = Iv(lo, hi).linear(self.W).intersect(Iv(self.blo, self.bhi))
        X = Iv(np.minimum(X.lo, X.hi), np.maximum(X.lo, X.hi))
        V = self.split.v_range(self.split_AW, lo, hi, self.r1)
        Gd, _ = self.split.correction(X, V)
        q = (self.K[None, :, :] * Gd[:, None, :]).sum(-1)  # K G d, (B, n)
        return self.decrease_upper(lo, hi, loop=self.split.loop_u, q=q)

    def decrease_upper(self, lo: np.ndarray, hi: np.ndarray, only: int | None = None, loop=None,
                       q: Iv | None = None) -> np.ndarray:
        """An upper bound of Vdot + kappa V (discrete: V(x+) - (1 - kappa) V(x), +inf where x+ may
        leave B or touch its faces) over the states of B in the shell in each z-box [lo, hi]
        (``only``: by the model (i), (ii) or (iii) alone, 0, 1 or 2, for tests). ``loop`` (default
        the shell's) supplies f and r = f - A x; ``q`` (B, n), when given, is added to p (the
        saturation split: p = K r_u + K G d)."""
        loop = self.loop if loop is None else loop
        W = self.W
        Z = Iv(lo, hi)
        X = Z.linear(W).intersect(Iv(self.blo, self.bhi))
        none = (X.lo > X.hi).any(-1)  # no state of B: nothing to prove
        X = Iv(np.minimum(X.lo, X.hi), np.maximum(X.lo, X.hi))
        xc, zc = _centre(X.lo, X.hi), _centre(lo, hi)
        C = Iv(xc)
        with centred(X, xc, 1) as xj:  # each node narrowed by its mean-value form about x_c (in X)
            fjc = loop.f(xj)
        B = lo.shape[0]
        fj = Jet(fjc.v[:B], fjc.g[:B], None, 1)
        fc = loop.f(Jet(C)).v
        if loop.time == "discrete":
            J = fj.g * loop.dt + (np.eye(self.n) - self.Ad)
            rc = C + loop.dt * fc - C.linear(self.Ad)
        else:
            J = fj.g - self.A
            rc = fc - C.linear(self.A)
        off = Iv(zc).linear(W) - xc  # W z_c - x_c
        dz = Z - zc
        K = self.K
        KJ = imat(K, J)
        KJW = KJ.linear(W.T)  # (K J) W
        P = (K * rc[:, None, :]).sum(-1) + (KJW * dz[:, None, :]).sum(-1) + (KJ * off[:, None, :]).sum(-1)
        if q is not None:
            P = P + q
        extra = np.zeros(lo.shape[0])
        leaves = np.zeros(lo.shape[0], dtype=bool)
        if loop.time == "discrete":
            r = rc + (J * (dz.linear(W) + off)[:, None, :]).sum(-1)  # r(x), x = W z
            extra = (r * (self.S * r[:, None, :]).sum(-1)).sum(-1).hi
            Xp = (self.AdW * Z[:, None, :]).sum(-1) + r
            leaves = ~((Xp.lo > self.blo).all(-1) & (Xp.hi < self.bhi).all(-1))
        # (i) p in one interval P per box; (ii) p = c0 + L (z - z_c) + [-e, e] with the point matrix
        # L = mid(K J_c W) kept as a quadratic form (J_c the centre of J); (iii) the second-order model
        Jc = J.lo * 0.5 + J.hi * 0.5
        Jr = np.nextafter(np.maximum(J.hi - Jc, Jc - J.lo), np.inf)
        KJc = imat(K, Iv(Jc))
        dx = np.nextafter(np.maximum(X.hi - xc, xc - X.lo), np.inf)
        e = (Iv(K.mag()) * (Iv(Jr) * dx[:, None, :]).sum(-1).hi[:, None, :]).sum(-1).hi
        c0 = (K * rc[:, None, :]).sum(-1) + (KJc * off[:, None, :]).sum(-1)
        if q is not None:
            c0 = c0 + q
        models = [(np.zeros_like(lo), P, np.zeros(lo.shape[0])),
                  _quadratic_model(KJc.linear(W.T), c0, e, zc, lo, hi)]
        models += self._second_order(X, xc, lo, hi, loop, q)
        if only is not None:
            models = models[only:only + 1]
        with np.errstate(invalid="ignore", over="ignore"):  # (the models' 'no bound' entries are inf: NaN -> inf)
            best = self._best(models, lo, hi, extra)
            # the model (v) on the boxes the others leave open (the costly one)
            todo = np.nonzero(~(best < 0) & ~leaves & ~none)[0]
            if only is None and todo.size:
                sub = self._third_order(X[todo], xc[todo], lo[todo], hi[todo], loop, None if q is None else q[todo])
                if sub:
                    best[todo] = np.minimum(best[todo], self._best(sub, lo[todo], hi[todo], extra[todo]))
        best = np.where(leaves, np.inf, best)
        return np.where(none, -np.inf, best)

    def _best(self, models: list, lo: np.ndarray, hi: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """The least bound over the multipliers nu and the models (l, P, const) (module docstring)."""
        best = np.full(lo.shape[0], np.inf)
        for nu in self.nu:
            for l, Pm, const in models:
                a = (Iv(self.m) + l + nu).hi
                phi = parabola_sup(a, lo, hi, Pm.lo, Pm.hi)
                tot = Iv(phi).sum(-1) + const - Iv(nu) * (self.r0 if nu >= 0 else self.r1) + extra
                best = np.minimum(best, np.where(np.isnan(tot.hi), np.inf, tot.hi))
        return best

    def _bounds(self, lo: np.ndarray, hi: np.ndarray, xmag: np.ndarray, loop=None, z2: np.ndarray | None = None):
        """(L, U) per box of pi's first affine node a x + b over x = W z, z in the box ((a W) Z + b,
        interval products; widened by 2 eps |a| |x| + 4 eps |b| where a is rounded); None without one.
        ``z2`` (B, n): the range over the box's states in the ball |z|^2 <= r1 (b -+ |(a W)_row|_2
        sqrt(r1) intersected in) joined with the value at z_2: valid on the segments [z_2, z] to them
        (the node is linear in z)."""
        aff = getattr((self.loop if loop is None else loop).pi, "affine", None)
        if aff is None:
            return None
        a, b, rounded = aff
        aW = imat(Iv(a), Iv(self.W))
        v = (aW[None, :, :] * Iv(lo, hi)[:, None, :]).sum(-1) + b
        if z2 is not None:
            norm = (aW.mag() ** 2).sum(-1) * (1 + 4 * self.n * 2.0**-52)  # >= |(a W)_row|_2^2
            rad = (Iv(np.nextafter(norm, np.inf)).sqrt() * Iv(self.r1).sqrt()).hi
            ball = Iv(b) + Iv(-rad, rad)
            vb = Iv(np.maximum(v.lo, ball.lo[None]), np.minimum(v.hi, ball.hi[None]))
            vc = (aW[None, :, :] * Iv(z2)[:, None, :]).sum(-1) + b
            v = Iv(np.minimum(vb.lo, vc.lo), np.maximum(vb.hi, vc.hi))
        r = np.abs(b) * 4 * 2.0**-52 + TINY
        if rounded:
            r = r + 2 * 2.0**-52 * (xmag @ np.abs(a).T) * (1 + 1e-9)
        return np.nextafter(v.lo - r, -np.inf), np.nextafter(v.hi + r, np.inf)

    def _second_order(self, X: Iv, xc: np.ndarray, lo: np.ndarray, hi: np.ndarray, loop=None, q: Iv | None = None) -> list:
        """The model (iii) about z_2 = W^-1 x_c: r(W z) = r(x_2) + Dr(x_2) W dz + E2, dz = z - z_2, E2_k =
        dz^T (W^T H_k W) dz / 2 with the Hessian of f_cl over X (second-order jets seeded in z, pi's
        first affine node clipped to its range on the segments [z_2, z] to the box's states in the
        ball |z|^2 <= r1 (:meth:`_bounds`), whose states lie in W Z and, x_2 and x being in the
        convex X, in X); [] or a model that proves
        nothing on boxes where it does not apply (z_2 outside the box, x_2 not in X, a kink). ``loop``,
        ``q``: as in :meth:`decrease_upper`."""
        n, B = self.n, lo.shape[0]
        parts = self.taylor_parts(X, xc, lo, hi, loop)
        if not parts:
            return []
        l = np.full((B, n), 1e300)
        Plo, Phi, const = np.full((B, n), -np.inf), np.full((B, n), np.inf), np.full(B, np.inf)
        cubic = self.cubic is not None and (loop is None or loop is self.loop or
                                            (loop is self.split.loop_u and bool(((self.split.b > self.split.lo) & (self.split.b < self.split.hi)).all())))
        if cubic:
            l4, P4lo, P4hi, c4 = l.copy(), Plo.copy(), Phi.copy(), const.copy()
        for k, (L, c0, e, z2, iv) in parts:
            lm, Pm, cm = _quadratic_model(L, c0 if q is None else c0 + q[k], e, z2, lo[k], hi[k])
            l[k], Plo[k], Phi[k], const[k] = lm, Pm.lo, Pm.hi, cm
            if cubic:
                L3, c3, e3 = iv
                lm, Pm, cm = _quadratic_model(L3, c3 if q is None else c3 + q[k], e3, z2, lo[k], hi[k])
                l4[k], P4lo[k], P4hi[k], c4[k] = (Iv(lm) + self._cubic_excess(lo[k], hi[k])).hi, Pm.lo, Pm.hi, cm
        out = [(l, Iv(Plo, Phi), const)]
        if cubic:
            out.append((np.where(np.isfinite(l4), l4, 1e300), Iv(P4lo, P4hi), c4))
        return out

    def _cubic_excess(self, lo: np.ndarray, hi: np.ndarray) -> Iv:
        """Per leaf, (t / s1) (d - m): what the cubic bound adds to the quadratic part on a leaf whose
        states in the shell have |z| <= t (c homogeneous of degree 3: c(z) <= (|z| / s1) z^T diag(d - m) z
        for |z| <= s1, from the bound on the sphere |z| = s1); t <= sqrt(r1) <= s1."""
        d, s1 = self.cubic[0], self.cubic[3]
        zz = Iv(np.maximum(np.abs(lo), np.abs(hi))).sqr().sum(-1)
        t = np.minimum(np.nextafter(np.sqrt(zz.hi), np.inf), s1)
        r = np.nextafter(np.sqrt(self.r1), np.inf)
        fac = Iv(np.minimum(t, r)) / Iv(s1)
        return Iv(np.minimum(fac.hi, 1.0))[:, None] * (Iv(d) - Iv(self.m))[None, :]

    def taylor_parts(self, X: Iv, xc: np.ndarray, lo: np.ndarray, hi: np.ndarray, loop=None, build=None) -> list:
        """[(box indices, (L, c0, e, z_2))]: p(z) in c0 + L (z - z_2) + [-e, e] on those boxes (the
        model (iii) before :func:`_quadratic_model`; the boxes where it applies; ``loop``: f's loop,
        default the shell's; ``build``: the model's parts, default :meth:`_taylor`'s, as
        :meth:`_third_parts` for the model (v))."""
        loop = self.loop if loop is None else loop
        build = self._taylor if build is None else build
        W = self.W
        z2 = np.linalg.solve(W, xc.T).T
        X2 = Iv(z2).linear(W)
        ok = (X2.lo >= X.lo).all(-1) & (X2.hi <= X.hi).all(-1) & (z2 >= lo).all(-1) & (z2 <= hi).all(-1)
        ok &= np.isfinite(z2).all(-1)
        idx = np.nonzero(ok)[0]
        if not idx.size:
            return []
        # pi's node on the segments [z_2, z] to the shell's states (|z|^2 <= r1) of the box
        bounds = self._bounds(lo[idx], hi[idx], X[idx].mag(), loop, z2[idx])
        parts = _smooth_parts(lambda sel: build(X[idx[sel]], X2[idx[sel]], z2[idx[sel]], lo[idx[sel]], hi[idx[sel]],
                                                None if bounds is None else (bounds[0][sel], bounds[1][sel]), loop),
                              idx.size)
        return [(idx[sel], raw) for sel, raw in parts]

    def _taylor(self, X: Iv, X2: Iv, z2: np.ndarray, lo: np.ndarray, hi: np.ndarray, bounds, loop) -> tuple:
        """(L, c0, e, z_2) of the model (iii) on boxes without a kink (Kink otherwise)."""
        W = self.W
        B, n = lo.shape
        g = Iv(np.broadcast_to(W, (B, n, n)))
        # the Hessian in z of f(W z) over X, each node narrowed by its mean-value form about x_2 = W z_2
        # (in X, and in W Z where the bounds hold: the segments [z_2, z] stay there); bounds duplicated
        # for the centre rows (they hold at x_2 too)
        b2 = None if bounds is None else (np.concatenate([bounds[0], bounds[0]]), np.concatenate([bounds[1], bounds[1]]))
        with centred(X, X2, 2, g, Iv(lo, hi) - z2) as xj:
            F2c = loop.f(xj, b2)
        F2 = Jet(F2c.v[:B], F2c.g[:B], F2c.h[:B], 2)
        F1 = loop.f(Jet(X2, g, None, 1), bounds)  # f and its z-derivative at x_2 = W z_2
        if loop.time == "discrete":
            AdW = self.AdW
            H = F2.h * loop.dt
            D = g + F1.g * loop.dt - AdW
            r2 = X2 + F1.v * loop.dt - (AdW[None] * Iv(z2)[:, None, :]).sum(-1)
        else:
            AW = imat(Iv(self.A), Iv(W))
            H = F2.h
            D = F1.g - AW
            r2 = F1.v - (AW[None] * Iv(z2)[:, None, :]).sum(-1)
        K = self.K
        L = imat(K, D)
        h = np.nextafter(np.maximum(hi - z2, z2 - lo), np.inf)
        KH = dot(H.move(1, -1), K).move(-1, 1)  # sum_k K_mk H_k (midpoint-radius: no (B, n, n, n, n) broadcast)
        hh = Iv(h[:, :, None]) * Iv(h[:, None, :])
        e2 = (Iv(KH.mag()) * hh[:, None, :, :]).sum(-1).sum(-1).hi * 0.5
        e2 = np.nextafter(e2, np.inf)
        iv = None
        if self.cubic is not None and loop.time == "continuous":
            # the model (iv): r3 = r - H0[x, x] / 2 about z_2: r3(x_2) + (D - H0 z_2) dz + dz^T (H - H0) dz / 2
            H0 = self.cubic[1]
            H0z2 = (H0[None] * Iv(z2)[:, None, None, :]).sum(-1)  # (B, k, i): sum_j H0_kij z2_j
            r3 = r2 - (H0z2 * Iv(z2)[:, None, :]).sum(-1) * 0.5
            KH3 = KH - self.cubic[2][None]  # K (H - H0) enclosed by K H - C, C = K H0 (the same width)
            e3 = np.nextafter((Iv(KH3.mag()) * hh[:, None, :, :]).sum(-1).sum(-1).hi * 0.5, np.inf)
            iv = (imat(K, D - H0z2), (K * r3[:, None, :]).sum(-1), e3)
        return L, (K * r2[:, None, :]).sum(-1), e2, z2, iv


    def _third_order(self, X: Iv, xc: np.ndarray, lo: np.ndarray, hi: np.ndarray, loop=None, q: Iv | None = None) -> list:
        """The model (v) (certify.search.shell's ``third``) about z_2 = W^-1 x_c: r(W z) = r(x_2) + D dz
        + H2[dz, dz] / 2 + R3 with H2 the Hessian at the point x_2 (order-2 jets there) and the Lagrange
        remainder |(K R3)_m| <= sum_ijl |(K T)_mijl| h_i h_j h_l / 6, T enclosing f's third derivatives
        in z over X (order-3 jets seeded with W, pi's first affine node clipped as in :meth:`taylor_parts`);
        in 2 z.p, dz^T (sum_m z_2,m G_m) dz (G = K H2) joins the quadratic form and sum_m dz_m dz^T G_m dz
        is bounded by sum_m h_m sum_ij |G_mij| h_i h_j. With the cubic bound also for r3 = r - H0[x, x] / 2
        (G = K (H2 - H0), coefficients d). [] where it does not apply."""
        loop = self.loop if loop is None else loop
        n, B = self.n, lo.shape[0]
        parts = self.taylor_parts(X, xc, lo, hi, loop, self._third_parts)
        if not parts:
            return []
        cubic = self.cubic is not None and loop.time == "continuous" and (
            loop is self.loop or (loop is self.split.loop_u and bool(((self.split.b > self.split.lo) & (self.split.b < self.split.hi)).all())))
        out = []
        for which in ((0, 1) if cubic else (0,)):
            l = np.full((B, n), 1e300)
            Plo, Phi, const = np.full((B, n), -np.inf), np.full((B, n), np.inf), np.full(B, np.inf)
            for k, (L, c0, e3, Q, c3, z2k, iv) in parts:
                if which == 1:
                    L, c0, Q, c3 = iv
                qk = None if q is None else q[k]
                lm, Pm, cm = _quadratic_model(L, c0 if qk is None else c0 + qk, e3, z2k, lo[k], hi[k], Q, c3)
                if which == 1:
                    lm = (Iv(lm) + self._cubic_excess(lo[k], hi[k])).hi
                l[k], Plo[k], Phi[k], const[k] = lm, Pm.lo, Pm.hi, cm
            out.append((np.where(np.isfinite(l), l, 1e300), Iv(Plo, Phi), const))
        return out

    def _third_parts(self, X: Iv, X2: Iv, z2: np.ndarray, lo: np.ndarray, hi: np.ndarray, bounds, loop) -> tuple:
        """(L, c0, e3, Q, c3, z_2, cubic part) of the model (v) on boxes without a kink (Kink otherwise)."""
        W, K = self.W, self.K
        B, n = lo.shape
        g = Iv(np.broadcast_to(W, (B, n, n)))
        F1 = loop.f(Jet(X2, g, None, 2), bounds)  # f, its z-gradient and z-Hessian at x_2 = W z_2
        h = np.nextafter(np.maximum(hi - z2, z2 - lo), np.inf)
        e3 = np.zeros((B, n))
        step = max(1, 2**17 // n**3)  # (the third-order tensors are n^3 per node and box)
        for a in range(0, B, step):
            sl = slice(a, min(B, a + step))
            bk = None if bounds is None else (bounds[0][sl], bounds[1][sl])
            T = loop.f(Jet(X[sl], g[sl], None, 3), bk).t  # (b, n, n, n, n): f's third derivatives in z over X
            if T is None:
                continue
            KT = dot(T.move(1, -1), K).move(-1, 1)  # (b, m, i, j, l)
            hs = Iv(h[sl])
            hhh = (hs[:, :, None, None] * hs[:, None, :, None]) * hs[:, None, None, :]
            e3[sl] = ((Iv(KT.mag()) * hhh[:, None]).sum(-1).sum(-1).sum(-1) / Iv(6.0)).hi
        if loop.time == "discrete":
            H2 = F1.h * loop.dt
            D = g + F1.g * loop.dt - self.AdW
            r2 = X2 + F1.v * loop.dt - (self.AdW[None] * Iv(z2)[:, None, :]).sum(-1)
            e3 = (Iv(e3) * Iv(loop.dt)).hi
        else:
            AW = imat(Iv(self.A), Iv(W))
            H2 = F1.h
            D = F1.g - AW
            r2 = F1.v - (AW[None] * Iv(z2)[:, None, :]).sum(-1)
        hh = Iv(h[:, :, None]) * Iv(h[:, None, :])

        def quad(G: Iv) -> tuple[Iv, np.ndarray]:
            Q = (G * Iv(z2)[:, :, None, None]).sum(1)  # sum_m z_2,m G_m
            Q = (Q + Q.move(-1, -2)) * 0.5
            c3 = ((Iv(G.mag()) * hh[:, None]).sum(-1).sum(-1) * Iv(h)).sum(-1).hi
            return Q, c3

        G = dot(H2.move(1, -1), K).move(-1, 1)  # K H2, (B, m, i, j)
        Q, c3 = quad(G)
        L, c0 = imat(K, D), (K * r2[:, None, :]).sum(-1)
        iv = None
        if self.cubic is not None and loop.time == "continuous":
            H0 = self.cubic[1]
            H0z2 = (H0[None] * Iv(z2)[:, None, None, :]).sum(-1)
            r3 = r2 - (H0z2 * Iv(z2)[:, None, :]).sum(-1) * 0.5
            Q3, c33 = quad(G - self.cubic[2][None])
            iv = (imat(K, D - H0z2), (K * r3[:, None, :]).sum(-1), Q3, c33)
        return L, c0, e3, Q, c3, z2, iv


def _smooth_parts(fn, size: int, smallest: int = 8) -> list:
    """[(indices, fn(indices))] over halves of range(size) where ``fn`` raises no Kink (a second
    derivative across a saturation): the whole first, then each half, down to ``smallest``."""
    out, todo = [], [np.arange(size)]
    while todo:
        sel = todo.pop()
        try:
            out.append((sel, fn(sel)))
        except Kink:
            if sel.size > smallest:
                todo += [sel[: sel.size // 2], sel[sel.size // 2:]]
    return out


def _quadratic_model(L: Iv, c0: Iv, e: np.ndarray, ref: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                     quad: Iv | None = None, const3: np.ndarray | None = None) -> tuple:
    """(l, P', const) with 2 z.p <= sum_i [l_i z_i^2 + 2 z_i P'_i] + const over the boxes, for
    p = c0 + L dz + [-e, e], dz = z - ref: L = L_c + [-L_r, L_r] (L_r dz into e), and
    2 z^T L_c dz = 2 gamma.dz + dz^T Ls dz (gamma = L_c^T ref, Ls = L_c + L_c^T), the off-diagonal
    part of Ls by AM-GM: |Ls_ij dz_i dz_j| <= |Ls_ij| (h_j / h_i dz_i^2 + h_i / h_j dz_j^2) / 2, |dz| <= h;
    so l_i = Ls_ii + sum_{j != i} |Ls_ij| h_j / h_i, P'_i = c0_i +- e_i + gamma_i - l_i ref_i and
    const = sum_i l_i ref_i^2 - 2 gamma_i ref_i. ``quad``: a further dz^T quad dz (added to Ls);
    ``const3``: an upper bound added to const (the model (v)'s)."""
    n = lo.shape[-1]
    h = np.nextafter(np.maximum(hi - ref, ref - lo), np.inf)
    Lc = 0.5 * L.lo + 0.5 * L.hi
    Lr = np.nextafter(np.maximum(L.hi - Lc, Lc - L.lo), np.inf)
    e = (Iv(e) + (Iv(Lr) * h[:, None, :]).sum(-1)).hi
    gam = (Iv(np.swapaxes(Lc, -1, -2)) * ref[:, None, :]).sum(-1)
    Ls = Iv(Lc) + Iv(np.swapaxes(Lc, -1, -2))
    if quad is not None:
        Ls = Ls + quad
    off = Ls.mag() * (1.0 - np.eye(n))
    hs = np.where(h > 0, h, 1.0)
    cross = ((Iv(off) * h[:, None, :]).sum(-1) / Iv(hs)).hi
    cross = np.where((h > 0) | (cross == 0), cross, np.inf)
    l = (Iv(np.diagonal(Ls.hi, axis1=-2, axis2=-1)) + cross).hi
    l = np.where(np.isfinite(l), l, 1e300)
    Lz = Iv(l) * ref
    const = (Lz * ref - 2.0 * gam * ref).sum(-1).hi
    if const3 is not None:
        const = (Iv(const) + Iv(const3)).hi
    P = c0 + Iv(-e, e) + gam - Lz
    return l, P, const


# ---- a face's slice ---------------------------------------------------------------------------------------
class FaceCheck:
    """A face x_d = b proven on its slice, recomputed for the float x0, E (module docstring)."""

    def __init__(self, loop, S: np.ndarray, x0: np.ndarray, E: np.ndarray, d: int, b: float, upper: bool, rho: float,
                 blo: np.ndarray, bhi: np.ndarray):
        n = blo.size
        self.loop, self.d, self.b, self.rho, self.blo, self.bhi = loop, d, b, rho, blo, bhi
        self.sign = 1.0 if upper else -1.0
        self.why = None
        x0, E = np.asarray(x0, dtype=np.float64), np.asarray(E, dtype=np.float64)
        if getattr(loop, "u_err", None) is not None:
            self.why = "the slice proof covers pi in real arithmetic only"
            return
        if x0.shape != (n,) or E.shape != (n, n - 1) or not (np.isfinite(x0).all() and np.isfinite(E).all()):
            self.why = "the slice coordinates x0, E are malformed"
            return
        if x0[d] != b or np.any(E[d] != 0.0):
            self.why = f"x = x0 + E z does not lie on the face (x0_{d} != {b!r} or row {d} of E is not 0)"
            return
        self.x0, self.E = x0, E
        Si, Ei, xi = interval_matrix(S), Iv(E), Iv(x0)
        ET_S = imat(Iv(E.T), Si)
        G = imat(ET_S, Ei)
        self.delta = deviation(G)
        if not self.delta < 0.5:
            self.why = f"E^T S E is not proven close to I (delta {self.delta:.3g})"
            return
        self.g = (ET_S * xi[None, :]).sum(-1)
        self.c = (xi * (Si * xi[None, :]).sum(-1)).sum(-1)
        self.one = 1.0 - Iv(self.delta)
        gn = Iv(fro_up(self.g.mag()))
        disc = gn.sqr() + self.one * (rho - self.c)
        self.empty = bool(disc.hi < 0)
        self.R = math.inf if self.empty else float(((gn + Iv(np.maximum(disc.hi, 0.0)).sqrt()) / self.one).hi)
        k = [i for i in range(n) if i != d]
        Bk = Iv(blo[k], bhi[k]) - x0[k]  # rows k of x - x0 = E z
        self.Ek, self.klo, self.khi = E[k], Bk.lo, Bk.hi

    def root_error(self, root: np.ndarray) -> str | None:
        """None when the root box holds the slice {V <= rho} (|z| <= R)."""
        return _root_error(root, self.E.shape[1], self.R, "the slice")

    def judge(self, Z: Iv, rule: np.ndarray) -> np.ndarray:
        lo, hi, empty = contract(Z.lo, Z.hi, self.Ek, self.klo, self.khi)
        ok = empty.copy()
        live = ~empty
        q = _zmin_sq(lo, hi)
        Zc = Iv(lo, hi)
        vlo = (self.one * Iv(q.lo) + (2.0 * self.g * Zc).sum(-1) + self.c).lo
        above = vlo > self.rho
        ok |= live & (rule == FACE_RULES["above"]) & above
        pr = live & (rule == FACE_RULES["proven"]) & ~ok
        ok |= pr & above
        pr &= ~ok
        if pr.any():
            ok[pr] = self.flow_upper(lo[pr], hi[pr]) < 0
        return ok

    def flow_upper(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """An upper bound of s f_d over the states of B in each z-box (module docstring)."""
        Z = Iv(lo, hi)
        X = Z.linear(self.E, self.x0).intersect(Iv(self.blo, self.bhi))
        none = (X.lo > X.hi).any(-1)
        xlo, xhi = np.minimum(X.lo, X.hi), np.maximum(X.lo, X.hi)
        xlo[:, self.d] = xhi[:, self.d] = self.b
        X = Iv(xlo, xhi)
        zc = _centre(lo, hi)
        F = self.loop.f(Jet(X)).v[:, self.d] * self.sign  # the natural enclosure over X
        # the centred form in z about c = x0 + E z_c over X' = hull(X, c) (the segments [c, x] lie in X'
        # and in x0 + E Z): s f_d(c) + s D_z f_d (Z - z_c), each node narrowed about c
        B = lo.shape[0]
        C = Iv(zc).linear(self.E, self.x0)
        Xh = Iv(np.minimum(X.lo, C.lo), np.maximum(X.hi, C.hi))
        with centred(Xh, C, 1, Iv(np.broadcast_to(self.E, (B, *self.E.shape))), Z - zc) as xj:
            fz = self.loop.f(xj)
        JEc = fz.g[:B][:, self.d, :] * self.sign
        mz = (fz.v[B:][:, self.d] * self.sign + (JEc * (Z - zc)).sum(-1)).hi
        ub = np.minimum(F.hi, np.minimum(mz, (fz.v[:B][:, self.d] * self.sign).hi))
        return np.where(none, -np.inf, np.where(np.isnan(ub), np.inf, ub))


# ---- replaying a stored z-partition ------------------------------------------------------------------------
def _family(judge, rules: dict, rule: np.ndarray):
    """The test a part of a leaf closed by ``rule`` must pass: the leaf's own rule, or emptiness
    (which every rule's judge accepts), or, for 'proven' leaves, any rule (a 'saturation' leaf's
    parts close by the split, 'above', 'below' or emptiness: its own rule's judge)."""
    def fn(Y: Iv) -> np.ndarray:
        ok = judge(Y, np.full(Y.lo.shape[0], rule))
        if rule == rules["proven"] and not ok.all():
            for r in rules.values():
                if r != rule and not ok.all():
                    ok[~ok] = judge(Y[~ok], np.full(int((~ok).sum()), r))
        return ok
    return fn


def check_z_partition(rep, claim: str, arrays: dict, key: str, checker, rules: dict, embed, batch: int = 1024,
                      prepare=None) -> bool:
    """The stored z-partition ``key`` (``key.root``, ``key.tree``, ``key.cuts``) replayed against
    ``checker`` (:class:`ShellCheck` or :class:`FaceCheck`): its coordinates, its root, ``prepare()``
    (None or why the proof fails: the shell's cubic bound), then every leaf by its rule, bisected
    where the checker's bounds need it."""

    if checker.why is not None:
        rep.fail(claim, checker.why)
        return False
    if f"{key}.tree" not in arrays or f"{key}.cuts" not in arrays or f"{key}.root" not in arrays:
        rep.fail(claim, "the proof file lacks its z-partition")
        return False
    root = np.asarray(arrays[f"{key}.root"], dtype=np.float64)
    why = checker.root_error(root)
    if why is None and prepare is not None:
        why = prepare()
    if why is not None:
        rep.fail(claim, why)
        return False
    split = [0]

    def judge(X: Iv, rule: np.ndarray) -> np.ndarray:
        ok = checker.judge(X, rule)
        for code in np.unique(rule[~ok]):
            sel = np.nonzero(~ok & (rule == code))[0]
            ok[sel] = by_parts(_family(checker.judge, rules, int(code)), X[sel], DEPTH)
            split[0] += sel.size
        return ok

    count = replay_tree(rep, claim, root, arrays[f"{key}.tree"], judge, embed, {v: f"'{k}'" for k, v in rules.items()},
                        batch, arrays[f"{key}.cuts"], "z-leaf")
    if count is None:
        return False
    rep.ok(claim, f"{count} z-leaves of a bisection tree of the root box (tiling by construction), each closed by its "
                  f"rule ({split[0]} bisected by the checker), delta {checker.delta:.3g}")
    return True


def _rules_error(stored, rules: dict) -> str | None:
    """None when the proof's rule table agrees with the checker's on every name it has (older proofs
    name fewer rules: the shell's before 'saturation')."""
    if stored is not None and any(rules.get(k) != v for k, v in dict(stored).items()):
        return f"the proof's rule codes {dict(stored)} are not the checker's {rules}"
    return None


def check_shell_decrease(rep, claim: str, loop, S: np.ndarray | None, arrays: dict, meta: dict, rho: float, rho0: float,
                         kappa: float, blo: np.ndarray, bhi: np.ndarray) -> bool:
    """The decrease on {x in B : rho0 <= V <= rho} from the shell proof's z-partition (module docstring);
    for a stack of shells (``meta["parts"]``, innermost first, then the outermost ``decrease`` with its
    own inner level ``shell_rho0``), each shell [a, b] from its own partition and the levels chained:
    a_1 <= rho0, a_(k+1) <= b_k, b_last >= rho, so their union holds {rho0 <= V <= rho}."""
    parts = meta.get("parts")
    if not parts:
        return _check_shell(rep, claim, loop, S, arrays, meta, "decrease", rho, rho0, kappa, blo, bhi)
    shells = [(p.get("key"), p, float(p["rho0"]), float(p["rho"])) for p in parts]
    shells.append(("decrease", meta, float(meta.get("shell_rho0", math.nan)), float(meta["rho"])))
    reach = rho0
    for key, _, a, b in shells:
        if not (a <= reach and b > a) or not isinstance(key, str) or not key.startswith("decrease"):
            rep.fail(claim, f"the stack of shells does not chain from rho0 = {rho0:.6g}: a shell [{a:.6g}, {b:.6g}] after {reach:.6g}")
            return False
        reach = b
    if reach < rho:
        rep.fail(claim, f"the stack of shells ends at {reach:.6g} < rho = {rho:.6g}")
        return False
    ok = True
    for key, m, a, b in shells:
        ok &= _check_shell(rep, f"{claim}, shell [{a:.6g}, {b:.6g}]", loop, S, arrays, m, key, b, a, kappa, blo, bhi)
    return ok


def _check_shell(rep, claim: str, loop, S: np.ndarray | None, arrays: dict, meta: dict, key: str, rho: float, rho0: float,
                 kappa: float, blo: np.ndarray, bhi: np.ndarray) -> bool:
    """One shell {rho0 <= V <= rho} from the z-partition stored under ``key``."""
    if S is None:
        rep.fail(claim, "a shell proof needs a quadratic V (the checker knows QuadraticV's matrix)")
        return False
    why = _rules_error(meta.get("rules"), SHELL_RULES)
    if why is not None or f"{key}.W" not in arrays:
        rep.fail(claim, why or "the proof file lacks the shell's W")
        return False
    W = np.asarray(arrays[f"{key}.W"], dtype=np.float64)
    checker = ShellCheck(loop, S, W, rho, rho0, kappa, blo, bhi)
    cub = meta.get("cubic")

    def prepare() -> str | None:  # the cubic curvature bound, verified once the root holds the ball
        if cub is None:
            return None
        if any(f"{key}.cubic.{k}" not in arrays for k in ("d", "G", "lam")):
            return "the proof file lacks the cubic bound's certificate"
        return checker.use_cubic(arrays[f"{key}.cubic.d"], cub["s1"], arrays[f"{key}.cubic.G"], arrays[f"{key}.cubic.lam"], cub["t"])

    return check_z_partition(rep, claim, arrays, key, checker, SHELL_RULES, lambda z: z @ W.T, prepare=prepare)


def check_face_slice(rep, claim: str, loop, S: np.ndarray | None, arrays: dict, meta: dict, d: int, value: float,
                     upper: bool, rho: float, blo: np.ndarray, bhi: np.ndarray) -> bool:
    """A face x_d = value from its slice proof: V > rho or the flow strictly into the box on
    {x in B : x_d = value} (module docstring)."""
    if S is None:
        rep.fail(claim, "a face-slice proof needs a quadratic V (the checker knows QuadraticV's matrix)")
        return False
    key = meta["key"]
    why = _rules_error(meta.get("rules"), FACE_RULES)
    if why is not None or f"{key}.x0" not in arrays or f"{key}.E" not in arrays:
        rep.fail(claim, why or "the proof file lacks the slice coordinates")
        return False
    checker = FaceCheck(loop, S, arrays[f"{key}.x0"], arrays[f"{key}.E"], d, value, upper, rho, blo, bhi)
    if checker.why is None and checker.empty:
        rep.ok(claim, "closed form: the slice {x_d = b, V <= rho} is empty")
        return True
    if meta.get("empty"):
        rep.fail(claim, "the slice is stored as empty, which the checker does not prove")
        return False
    return check_z_partition(rep, claim, arrays, key, checker, FACE_RULES, lambda z: checker.x0 + z @ checker.E.T)
