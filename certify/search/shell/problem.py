"""The shell problem: the decrease on {rho0 <= V <= rho} in whitened coordinates x = W z (:class:`ShellProblem`)."""

from __future__ import annotations
import math
from dataclasses import dataclass, field
import numpy as np
import scipy.linalg
import torch
from certify.search.bab import BaBResult
from certify.bounds.closedloop import ClosedLoop
from certify.search.decrease import Decrease
from certify.bounds.intervals import DTYPE, Interval, einsum, up
from certify.bounds.jets import Jet, NotSmooth, centred
from certify.bounds.quadratic import QuadraticForm, affine_nodes, quadratic_form
from certify.search.shell.sat import saturation_split
from certify.search.shell.kernels import clip_range, fro_up, imatmul, ipoint, judge_rows, lambda_max_up, scatter_rows, parabola_sup
from certify.certificate.format import SHELL_RULES






@dataclass(frozen=True)
class ShellSettings:
    """Budgets of one shell proof; ``nu`` are the S-procedure multipliers tried, as fractions of
    |max_i m_i| (the slowest decay rate of the quadratic part)."""

    max_boxes: int = 400_000
    time_limit: float = 120.0
    batch_size: int = 2048
    nu: tuple = (0.0, 0.5, 0.9, -0.5)
    contract_rounds: int = 2
    #: boxes narrower than this fraction of sqrt(r1) on every side are not split further
    min_width: float = 1e-6
    seed: int = 0
    #: random float64 states tried per batch in the most suspicious undecided boxes
    attack_boxes: int = 32
    #: when undecided, let the certifier run its branch-and-bound over x-boxes after it
    fallback: bool = True
    #: the saturation split f_cl = f_u + G (sat(v) - v) for pi = clamp(affine) (certify.search.shell.sat)
    split: bool = True
    #: the boxes the plain first-order models leave open bounded again with f's jets centred
    #: (certify.bounds.jets.centred: every node's value narrowed by its mean-value form about a point of the
    #: box), and branched on the centred slack where it is < 0.8 x the plain one; kept only if that
    #: holds on >= 25% of the first 512 such boxes (UAV LQR at 0.012: verified in 11895 boxes, 5.6%
    #: undecided after 150 s without; car LQR: not kept, as without)
    centred: bool = True
    #: decide ``centred`` once by that probe (else centred on every open box): off by default, as the probe
    #: turned it off for the UAV LQR's shells next to the core, [0.0108, 0.0148] and [0.0148, 0.0204]:
    #: 15791 + 71743 boxes so, 1231 + 3271 with the centred bounds kept (before the model (iv) fix)
    centred_probe: bool = False
    #: the cubic curvature bound (certify.search.cubic): the Hessian at 0's cubic bounded once for the ball
    #: |z|^2 <= r1 by an SOS program, and the boxes' second-order model (iv) on the rest (continuous time)
    cubic: bool = True
    #: the largest ratio rho_b / rho_a of one shell of a stack (:func:`prove_stacked`): the decrease on
    #: {rho0 <= V <= rho} proven on geometric shells [rho_a, rho_b], from the inside out; inf: one shell
    #: (UAV LQR on [0.00867, 0.069]: 11087 boxes as one shell, 7066 as six shells of ratio sqrt 2)
    stack: float = 2.0 ** 0.5
    #: the third-order model (v) (:meth:`ShellProblem._third_models`): the Hessian at each box's
    #: centre, kept as a quadratic form, and a third-order remainder over the box (certify.check.claims.shell
    #: replays it). None (auto): on when pi is curved below its saturation (:func:`pi_is_curved`), where
    #: it pays (Reptile UAV's tanh pi, shell [0.00166, 0.00226]: 7301 boxes in 32 s with it, 24813 in 52 s
    #: without; [0.0015, 0.0017]: 1 box, 5885 without), off for an affine pi (UAV LQR, [0.0729, 0.0877]:
    #: the same 9239 boxes, 34 s with it against 14 s)
    third: bool | None = None


@dataclass
class ShellResult(BaBResult):
    """A BaB result with the whitening it stands on. With ``record``, ``z_leaves`` holds every closed
    z-box (lo, hi, rule code of :data:`SHELL_RULES`; the tree boxes of :class:`ZTree`, so they tile
    the root box [-R, R]^n, R = sqrt(r1) (1 + 1e-12)) and, when verified, ``z_tree`` the partition
    as :meth:`ZTree.result` (the proof file, certify.check.claims.shell); ``tree`` (x-boxes) stays None."""

    W: np.ndarray | None = field(default=None, repr=False)
    z_leaves: tuple | None = field(default=None, repr=False)
    z_tree: tuple | None = field(default=None, repr=False)
    delta: float = 0.0
    r0: float = 0.0
    r1: float = 0.0
    #: the cubic curvature bound the model (iv) used (certify.search.cubic.CubicBound), None if none
    cubic: object = field(default=None, repr=False)
    #: a stack's inner shells (:func:`prove_stacked`), innermost first, each verified with its own
    #: partition; this result is the outermost shell, and rho0 the innermost shell's
    parts: list = field(default_factory=list, repr=False)
    #: the inner level of this result's own partition when it is a stack's outermost shell (rho0 being
    #: the innermost part's); None: rho0
    own_rho0: float | None = None

    @property
    def shell_rho0(self) -> float:
        """The inner level of this result's own partition (``own_rho0``, else rho0)."""
        return self.rho0 if self.own_rho0 is None else self.own_rho0


def pi_is_curved(cl: ClosedLoop, n: int = 8, seed: int = 0) -> bool:
    """Whether some input of pi has a nonzero Hessian at some of n states near 0 (uniform in 0.05 x the
    box, float64 autograd, which gives an affine map's exactly): a tanh network, not an affine pi (an LQR
    gain, with or without its clamp). Decides ShellSettings.third's default: only pi's curvature makes
    the model (v) pay (the dynamics' own Hessian is enclosed tightly enough by the models (iii) and (iv))."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = (b.reshape(-1).to(DTYPE) for b in (cl.box.lo, cl.box.hi))
    x = 0.05 * (lo + (hi - lo) * torch.rand(n, lo.numel(), generator=g, dtype=DTYPE))
    u = lambda v: cl.pi64(v.unsqueeze(0)).squeeze(0)  # noqa: E731
    H = torch.stack([torch.func.hessian(u)(v) for v in x])  # (n, n_u, n_x, n_x)
    return bool(torch.isfinite(H).all() and (H != 0).any())


class ShellProblem:
    """The whitening, the split f = A x + r and the bounds of one closed loop (module docstring).

    Raises ValueError when the construction does not apply (V not quadratic or not positive
    definite, a kink at 0, delta >= 1)."""

    def __init__(self, prop: Decrease, Q: QuadraticForm | None = None, split: bool = True, centred: bool = True,
                 probe: bool = False, third: bool = False):
        cl: ClosedLoop = prop.cl
        Q = quadratic_form(cl) if Q is None else Q
        if Q is None:
            raise ValueError("V is not a quadratic form")
        self.prop, self.cl, self.Q, self.time = prop, cl, Q, prop.time
        #: the centred jets on the open boxes (ShellSettings.centred); turned off for good when the probe
        #: (open boxes compared, of which the centred slack is < 0.8 x the plain; None once decided)
        #: finds they do not pay
        self.centred = centred
        #: the third-order model (v): the Hessian at a point of each box and a third-order remainder
        self.third = third
        self._probe: list | None = [0, 0] if centred and probe else None
        self.kappa, self.dt = prop.kappa, prop.dt
        self.domain = Interval(prop.domain.lo.reshape(-1), prop.domain.hi.reshape(-1))
        n = cl.n_x
        S = 0.5 * (Q.S + Q.S.T)
        self.S = S
        try:
            Jz, _ = cl.jacobian_at_zero()
        except NotSmooth as e:
            raise ValueError(f"the closed loop kinks at 0: {e}") from None
        A = Jz.mid.numpy()
        if self.time == "discrete":
            A = np.eye(n) + self.dt * A  # A_d: x+ = A_d x + r_d(x)
            N = A.T @ S @ A - S
        else:
            N = S @ A + A.T @ S
        self.A = A
        try:
            lam, W = scipy.linalg.eigh(0.5 * (N + N.T), S)
        except (np.linalg.LinAlgError, ValueError) as e:
            raise ValueError(f"no whitening: {e}") from None
        self.W = W
        self.Wt = torch.as_tensor(W, dtype=DTYPE)
        Si, Ai, Wi = ipoint(S), ipoint(A), ipoint(W)
        WT = ipoint(W.T)
        # delta >= |W^T S_true W - I|_2
        G = imatmul(imatmul(WT, Si), Wi) - Interval.point(torch.eye(n, dtype=DTYPE))
        Wf = fro_up(self.Wt)
        self.delta = fro_up(torch.maximum(G.lo.abs(), G.hi.abs())) + Q.err * Wf * Wf * (1 + 1e-12)
        if not self.delta < 0.5:
            raise ValueError(f"whitening too inaccurate (delta = {self.delta:.3g})")
        if self.time == "discrete":
            Ni = imatmul(imatmul(ipoint(A.T), Si), Ai) - Si
            self.K = imatmul(imatmul(WT, ipoint(A.T)), Si)  # W^T A_d^T S
            self.AW = imatmul(Ai, Wi)  # x+ = (A_d W) z + r_d
        else:
            Ni = imatmul(Si, Ai) + imatmul(ipoint(A.T), Si)
            self.K = imatmul(WT, Si)  # W^T S
        M = imatmul(imatmul(WT, Ni), Wi)
        off = torch.maximum(M.lo.abs(), M.hi.abs())
        off.fill_diagonal_(0.0)
        m = up(torch.diagonal(M.hi) + fro_up(off))
        if self.kappa:
            m = up(m + self.kappa * (1 + self.delta) * (1 + 1e-12))
        self.m = m
        self.lam = lam
        # pi's nodes that are affine in x, value A x + b (float A, b within eps relative of the
        # exact ones): clipped per box to their range over W Z (the saturation the box never reaches)
        self.affine = self._affine_nodes(cl, Wi)
        self.rate = float(-m.max())  # the slowest proven decay of the quadratic part per unit |z|^2
        # the saturation split (certify.search.shell.sat): f_cl = f_u + G (sat(v) - v) for pi = clamp(affine);
        # f_u's pi (the affine map itself) is refined like pi's nodes
        self.split = saturation_split(cl) if split else None
        self.split_AW = None if self.split is None else imatmul(ipoint(self.split.A.numpy()), Wi)
        self.affine_u = {} if self.split is None else self._affine_nodes(self.split.cl_u, Wi)
        # the cubic curvature bound (certify.search.cubic, the model (iv)): H0 = the Hessian of f_cl at 0 in z,
        # C = K H0 its cubic in 2 z.p; None where f_cl has no second derivative at 0
        self.H0z = self.C0 = None
        self._cubic = self._cubic_d = None
        self._cubic_r = 0.0  # the active shell's radius (use_cubic)
        self._cubics: dict = {}
        # the split's f_u equals f_cl near 0 (so has its Hessian there) when no input is at a limit at 0
        self.cubic_u = self.split is not None and bool(((self.split.b > self.split.lo) & (self.split.b < self.split.hi)).all())
        if self.time == "continuous":
            try:
                F0 = cl.f(Jet(Interval.point(torch.zeros(1, n, dtype=DTYPE)), Interval.point(self.Wt.unsqueeze(0)),
                              Interval.point(torch.zeros(1, n, n, n, dtype=DTYPE))))
                self.H0z = F0.hess[0]
                self.C0 = einsum("mk,kij->mij", self.K, self.H0z)
            except NotSmooth:
                pass

    def use_cubic(self, r1: float | None):
        """Make the model (iv) active for the shells with |z|^2 <= r1 (None: off): a
        :class:`certify.search.cubic.CubicBound` for a ball of radius s1 >= sqrt(r1) (the smallest kept from
        an earlier shell, else solved for sqrt(r1)); None when it does not apply (discrete time, no
        Hessian at 0) or does not verify. A larger ball's bound is as tight here: its program is linear
        in s1 (d - m scales with s1, c being homogeneous), and each box scales d - m by t_B / s1
        (:meth:`_cubic_base`), so solving the outermost shell of a stack first serves them all."""
        self._cubic = self._cubic_d = None
        if r1 is None or self.C0 is None:
            return None
        s1 = math.sqrt(r1) * (1 + 1e-12)
        self._cubic_r = s1  # the shell's radius: every state the claim needs has |z| <= s1
        # a ball whose program failed (None) is not solved again
        fits = [b for b in self._cubics.values() if b is not None and s1 <= b.s1]
        if fits:
            self._cubic = min(fits, key=lambda b: b.s1)
        elif s1 in self._cubics:
            self._cubic = self._cubics[s1]
        else:
            from certify.search.cubic import solve

            self._cubic = self._cubics[s1] = solve(self.m.numpy(), self.C0.lo.numpy(), self.C0.hi.numpy(), s1)
        if self._cubic is not None:
            self._cubic_d = torch.as_tensor(self._cubic.d, dtype=DTYPE)
        return self._cubic

    @classmethod
    def of(cls, prop: Decrease, settings: "ShellSettings", Q: QuadraticForm | None = None) -> "ShellProblem":
        """The problem with the switches of ``settings`` (split, centred and its probe, third)."""
        third = pi_is_curved(prop.cl) if settings.third is None else settings.third
        return cls(prop, Q, split=settings.split, centred=settings.centred, probe=settings.centred_probe, third=third)

    @staticmethod
    def _affine_nodes(cl: ClosedLoop, Wi: Interval) -> dict:
        """{node of cl's pi affine in x: ((A W) enclosed, A, b)} (floats within eps relative of the exact A, b)."""
        out = {}
        for name, (An, bn) in affine_nodes(cl.pi.gm, cl.n_x).items():
            Af = np.vectorize(float, otypes=[np.float64])(An)
            bf = np.vectorize(float, otypes=[np.float64])(bn)
            out[name] = (imatmul(ipoint(Af), Wi), torch.as_tensor(Af, dtype=DTYPE), torch.as_tensor(bf, dtype=DTYPE))
        return out

    # ---- geometry -----------------------------------------------------------------------------
    def radii(self, rho: float, rho0: float) -> tuple[float, float]:
        """(r0, r1): the shell {rho0 <= V <= rho} lies in {r0 <= |z|^2 <= r1}."""
        d = Interval.point(torch.tensor(self.delta, dtype=DTYPE))
        return float((rho0 / (1 + d)).lo), float((rho / (1 - d)).hi)

    def x_box(self, Z: Interval) -> Interval:
        """An enclosure of W Z (states of the z-boxes)."""
        return Z.linear(self.Wt)

    def contract(self, Z: Interval, rounds: int) -> tuple[Interval, torch.Tensor]:
        """Z shrunk to boxes still holding every z of Z with W z in B; and a mask of empty ones.

        Row i of x = W z gives W_ij z_j = x_i - sum_{k != j} W_ik z_k with x_i in B_i; z_j is
        intersected with that interval divided by W_ij (outward rounded; rows with |W_ij| tiny
        relative to the row skipped)."""
        n = Z.shape[-1]
        blo, bhi = self.domain.lo, self.domain.hi
        lo, hi = Z.lo.clone(), Z.hi.clone()
        W = self.Wt
        rowmax = W.abs().amax(-1, keepdim=True)
        empty = torch.zeros(Z.shape[0], dtype=torch.bool)
        for _ in range(rounds):
            for j in range(n):
                Wj = W.clone()
                Wj[:, j] = 0.0
                rest = Interval(lo, hi).linear(Wj)  # (B, n): sum_{k != j} W_ik z_k
                col = W[:, j]
                use = col.abs() > 1e-3 * rowmax.squeeze(-1)
                if not bool(use.any()):
                    continue
                t = (Interval(blo, bhi) - rest)[..., use] / Interval.point(col[use])
                nlo = torch.maximum(lo[:, j], t.lo.amax(-1))
                nhi = torch.minimum(hi[:, j], t.hi.amin(-1))
                gone = nlo > nhi  # no z of the box maps into B: closed, and kept frozen from here
                empty = empty | gone
                ok = ~empty & (nlo <= nhi)  # (a NaN never contracts)
                lo[:, j] = torch.where(ok, nlo, lo[:, j])
                hi[:, j] = torch.where(ok, nhi, hi[:, j])
        return Interval(torch.where(empty.unsqueeze(-1), Z.lo, lo), torch.where(empty.unsqueeze(-1), Z.hi, hi)), empty

    # ---- the bound ------------------------------------------------------------------------------
    def bound(self, Z: Interval, r0: float, r1: float, nu: tuple = ShellSettings().nu) -> tuple[torch.Tensor, torch.Tensor]:
        """(sup bound of Vdot + kappa V (discrete: V(x+) - V(x) + kappa V) over the z-boxes Z
        restricted to B and the shell, or +inf where x+ may leave B; the slack score per
        coordinate (coefficient x width) for branching). The one place the enclosures are made."""
        best, score, _ = self.bound_rules(Z, r0, r1, nu)
        return best, score

    def bound_rules(self, Z: Interval, r0: float, r1: float, nu: tuple = ShellSettings().nu) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`bound` and, per box, the rule of :data:`SHELL_RULES` whose bound is the smaller:
        ``proven`` (f_cl itself) or ``saturation`` (the split f_cl = f_u + G (sat(v) - v) of
        :mod:`certify.search.shell.sat`, valid on the shell's states |z|^2 <= r1 only), the split tried on
        the boxes where v's range over W Z may cross a limit, the plain bound on the others and where
        an input may saturate on the shell and the split proves nothing."""
        B = Z.shape[0]
        plain = torch.full((B,), SHELL_RULES["proven"], dtype=torch.int8)
        if self.split is None:
            best, score = self._bound(Z, r0, r1, nu, self.cl, None)
            return best, score, plain
        # the split only where v's range over W Z may cross a limit (a kink of the plain bound);
        # elsewhere f_cl = f_u on W Z and the plain bound, its clamp refined away, is the same model
        vbox = (self.split_AW * Z.unsqueeze(-2)).sum(-1) + self.split.b
        kink = ((vbox.lo <= self.split.lo) | (vbox.hi >= self.split.hi)).any(-1)
        if not bool(kink.any()):
            best, score = self._bound(Z, r0, r1, nu, self.cl, None)
            return best, score, plain
        best = torch.empty(B, dtype=DTYPE)
        score = torch.empty(B, Z.shape[1], dtype=DTYPE)
        rule = plain.clone()
        if bool((~kink).any()):
            best[~kink], score[~kink] = self._bound(Z[~kink], r0, r1, nu, self.cl, None)
        Zk = Z[kink]
        X = self.x_box(Zk).intersect(self.domain)
        X = Interval(torch.minimum(X.lo, X.hi), torch.maximum(X.lo, X.hi))
        q, d = self.split.correction(X, self.split.v_range(self.split_AW, Zk, r1))
        bk, sk = self._bound(Zk, r0, r1, nu, self.split.cl_u, q)
        sk = sk + self._correction_score(Zk, q, d)
        rk = torch.full((Zk.shape[0],), SHELL_RULES["saturation"], dtype=torch.int8)
        # the plain bound (f_cl itself) too where an input may saturate and the split proves nothing
        sat = ~((d.lo == 0) & (d.hi == 0)).all(-1) & ~(bk < 0)
        if bool(sat.any()):
            b2, s2 = self._bound(Zk[sat], r0, r1, nu, self.cl, None)
            better = b2 < bk[sat]
            idx = torch.where(sat)[0][better]
            bk[idx], sk[idx] = b2[better], s2[better]
            rk[idx] = SHELL_RULES["proven"]
        best[kink], score[kink], rule[kink] = bk, sk, rk
        return best, score, rule

    def _correction_score(self, Z: Interval, q: Interval, d: Interval) -> torch.Tensor:
        """The branching score of the split's correction q = G d (B, n): its slack in the bound,
        2 sum_i |z_i| (|K| rad q)_i, charged to the coordinates z_j in proportion to their share
        |A W|_kj h_j of the range of each saturating input's v_k (d_k's width shrinks only with v_k's
        range). Only the search's choice of the cut; any score is sound."""
        zabs = torch.maximum(Z.lo.abs(), Z.hi.abs())
        Kabs = torch.maximum(self.K.lo.abs(), self.K.hi.abs())
        rq = 0.5 * (q.hi - q.lo)
        slack = 2 * (zabs * (rq @ Kabs.T)).sum(-1)  # (B,)
        h = 0.5 * (Z.hi - Z.lo)
        AWa = torch.maximum(self.split_AW.lo.abs(), self.split_AW.hi.abs())  # (n_u, n)
        on = (d.hi > d.lo).to(DTYPE)  # (B, n_u): the inputs that may saturate
        share = (on.unsqueeze(-1) * AWa * h.unsqueeze(-2)).sum(-2)  # (B, n)
        tot = share.sum(-1, keepdim=True)
        share = torch.where(tot > 0, share / torch.where(tot > 0, tot, torch.ones_like(tot)), torch.zeros_like(share))
        return torch.nan_to_num(slack.unsqueeze(-1) * share, nan=0.0, posinf=1e300)

    def _bound(self, Z: Interval, r0: float, r1: float, nu: tuple, loop: ClosedLoop, q: Interval | None,
               centre: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`bound` with the remainder r = f - A x of ``loop``'s f (f_cl, or f_u of the split)
        and, when given, q >= K G d per box added to p (p = K r_u + K G d: r_cl = r_u + G d).
        ``centre``: f's first-order jets centred (certify.bounds.jets.centred); with ``self.centred`` the
        boxes the plain first-order models leave open are bounded again that way (twice the rows, so
        only where needed), the second-order model then centred too."""
        B, n = Z.shape
        X = self.x_box(Z).intersect(self.domain)
        X = Interval(torch.minimum(X.lo, X.hi), torch.maximum(X.lo, X.hi))  # (empty ones were dropped)
        xc = X.mid
        zc = Z.mid
        if centre:  # each node narrowed by its mean-value form about x_c (certify.bounds.jets.centred)
            with centred(X, xc, 1) as xj:
                fjf = loop.f(xj)
            fj = Jet(fjf.val[:B], fjf.grad[:B])
        else:
            fj = loop.f(Jet.seed(X, 1))
        Ai = ipoint(self.A)
        if self.time == "discrete":
            eye = Interval.point(torch.eye(n, dtype=DTYPE))
            J = eye + self.dt * fj.grad - Ai  # D r_d = I + dt Df - A_d
            C = Interval.point(xc)
            rc = C + self.dt * loop.f(C) - C.linear(self.A)
        else:
            J = fj.grad - Ai
            C = Interval.point(xc)
            rc = loop.f(C) - C.linear(self.A)
        off = Interval.point(zc).linear(self.Wt) - xc  # W z_c - x_c
        dz = Z - zc
        JW = J.matmul(self.Wt)  # (B, n, n)
        # r over the box: r_c + (J W)(z - z_c) + J (W z_c - x_c)
        y = rc + (JW * dz.unsqueeze(-2)).sum(-1) + (J * off.unsqueeze(-2)).sum(-1)
        KJ = imatmul(self.K, J)
        KJW = KJ.matmul(self.Wt)
        # (i) p as one interval P per box (the first-order mean-value form)
        P1 = (self.K * rc.unsqueeze(-2)).sum(-1) + (KJW * dz.unsqueeze(-2)).sum(-1) + (KJ * off.unsqueeze(-2)).sum(-1)
        qK = Interval.point(torch.zeros(B, n, dtype=DTYPE)) if q is None else (self.K * q.unsqueeze(-2)).sum(-1)  # K G d
        P1 = P1 + qK
        # (ii) p = c0 + L dz + E with the fixed matrix L = K J_c W (J_c the centre of J) kept as a
        # quadratic form in z and E bounded by |K| J_r |x - x_c| (J_r the radius of J)
        Jc = J.mid
        Jr = up(torch.maximum(J.hi - Jc, Jc - J.lo))
        KJc = imatmul(self.K, Interval.point(Jc))
        L = KJc.matmul(self.Wt)
        c0 = (self.K * rc.unsqueeze(-2)).sum(-1) + (KJc * off.unsqueeze(-2)).sum(-1)
        dx = up(torch.maximum(X.hi - xc, xc - X.lo))
        v = (Interval.point(Jr) * dx.unsqueeze(-2)).sum(-1).hi
        Kabs = torch.maximum(self.K.lo.abs(), self.K.hi.abs())
        e = (Interval.point(v).unsqueeze(-2) * Kabs).sum(-1).hi
        models = self._linear_models(L, c0 + Interval(-e, e) + qK, zc, Z)
        err = self.Q.err
        xs = torch.maximum(X.lo.abs(), X.hi.abs())
        if self.time == "discrete":
            Xp = self._apply(self.AW, Z) + y
            extra = ((y.unsqueeze(-2) * ipoint(self.S)).sum(-1) * y).sum(-1).hi  # r_d^T S r_d
            xps = torch.maximum(Xp.lo.abs(), Xp.hi.abs())
            extra = up(extra + err * ((xps * xps).sum(-1) + (xs * xs).sum(-1)) * (1 + 1e-12))
            leaves = ~((Xp.lo >= self.domain.lo) & (Xp.hi <= self.domain.hi)).all(-1)
        else:
            fv = fj.val if q is None else fj.val + q  # f_cl = f_u + G d
            fs = torch.maximum(fv.lo.abs(), fv.hi.abs())
            extra = up(2 * err * torch.sqrt((xs * xs).sum(-1)) * torch.sqrt((fs * fs).sum(-1)) * (1 + 1e-12))
            leaves = torch.zeros(B, dtype=torch.bool)
        best = self._best(Z, r0, r1, nu, [(None, P1, None), *models], extra)
        # (iii) the second-order model in z about z_2 = W^-1 x_c: p = K r(W z_2) + K Dr W dz + K E2,
        # E2_k = dz^T (W^T H_k W) dz / 2 with H_k enclosed over X (second-order jets seeded in z);
        # the costly one, so only where the first-order models prove nothing
        todo = ~(best < 0) & ~leaves
        score_c = None
        if bool(todo.any()) and self.centred and not centre:
            bc, score_c = self._bound(Z[todo], r0, r1, nu, loop, None if q is None else q[todo], centre=True)
            gain = bc < best[todo]  # (branch on the centred models' slack only where they bound lower)
            gained = todo.nonzero().squeeze(-1)[gain]
            score_c = score_c[gain]
            best = best.clone()
            best[gained] = bc[gain]
        elif bool(todo.any()):
            sub = self._second_order(X[todo], xc[todo], Z[todo], loop, None if qK is None else qK[todo], r1,
                                     (r0, r1, nu, extra[todo]))
            if sub:
                best[todo] = torch.minimum(best[todo], self._best(Z[todo], r0, r1, nu, sub, extra[todo]))
        best = torch.where(leaves | torch.isnan(best), torch.full_like(best, math.inf), best)
        # slack per coordinate j (coefficient x width): with P fixed, halving Z_j cannot lower the
        # worst child's bound (one child holds the maximiser); the gain is E's and the cross terms'
        # share, 2 sum_i |z_i| (|K| J_r |W|)_ij h_j + sum_i |Ls_ij| h_i h_j
        zabs = torch.maximum(Z.lo.abs(), Z.hi.abs())
        h = 0.5 * (Z.hi - Z.lo)
        KJrW = (Kabs @ Jr) @ self.Wt.abs()
        Lm = L.mid.abs()
        score = h * (2 * (zabs.unsqueeze(-1) * KJrW).sum(-2) + ((Lm + Lm.transpose(-1, -2)) * h.unsqueeze(-1)).sum(-2))
        score = score + 1e-9 * score.amax(-1, keepdim=True) + 1e-300 * h
        if score_c is not None:
            # the open boxes branch on the centred models' slack where centring removes much of the
            # plain one (the plain J then misleads the cut: a quadrotor's thrust, a sum of ranges)
            sp_ = score[gained]
            # (UAV LQR: the centred slack is 0.56-0.65 x the plain one and picks another cut in 70% of
            # the boxes, and following it proves 0.012; car LQR: 0.93-0.98 x, and following it costs boxes)
            much = score_c.sum(-1) < 0.8 * sp_.sum(-1)
            if self._probe is not None:  # decided once, on the first 512 such boxes (the cost: twice the rows)
                self._probe[0] += int(much.shape[0])
                self._probe[1] += int(much.sum())
                if self._probe[0] >= 512:
                    self.centred = self._probe[1] >= 0.25 * self._probe[0]
                    self._probe = None
            score[gained] = torch.where(much.unsqueeze(-1), score_c, sp_)
        return best, score

    def _best(self, Z: Interval, r0: float, r1: float, nu: tuple, models: list, extra: torch.Tensor) -> torch.Tensor:
        """The smallest over the models (l, P, const) (l None: the plain form, coefficients m) and
        the multipliers nu of sum_i sup (m_i + l_i + nu) z_i^2 + 2 z_i p_i + const - nu r_nu + extra,
        rounded up (module docstring)."""
        B, n = Z.shape
        scale = max(self.rate, float(self.m.abs().max()) * 1e-3)
        best = torch.full((B,), math.inf, dtype=DTYPE)
        for frac in nu:
            nuv = frac * scale
            shift = Interval.point(torch.tensor(nuv, dtype=DTYPE)) * (r0 if nuv >= 0 else r1)
            for lc, P, const in models:
                a = up(self.m + nuv).expand(B, n) if lc is None else up(self.m + lc + nuv)
                phi = parabola_sup(a, Z.lo, Z.hi, P.lo, P.hi)
                tot = Interval(phi, phi).sum(-1)
                if const is not None:
                    tot = tot + Interval.point(const)
                best = torch.minimum(best, (tot - shift).hi)
        return up(best + extra)

    def _linear_models(self, L: Interval, P: Interval, zc: torch.Tensor, Z: Interval, base: torch.Tensor | None = None,
                       quad: Interval | None = None, const3: torch.Tensor | None = None) -> list:
        """The per-coordinate forms of z^T M z + 2 z . (L (z - z_c) + p), p in P, over the boxes Z.

        2 z^T L dz = 2 gamma . dz + dz^T Ls dz (gamma = L^T z_c, Ls = L + L^T, dz = z - z_c), and
        dz^T Ls dz <= sum_i l_i dz_i^2 with l_i = Ls_ii + s_i, O <= diag(s) for the off-diagonal part
        O of Ls, by one of: s_i = sum_{j != i} |Ls_ij| h_j / h_i (AM-GM, |dz_j| <= h_j);
        s_i = lambda_max(H O H) / h_i^2 (H = diag(h): the box's shape); s_i = lambda_max(Q O Q) / q_i^2
        with q_i = (-(m_i + Ls_ii))^(-1/2) (each coordinate's own decay); every lambda_max bounded
        by Weyl with the interval's radius and a backward-error margin for eigvalsh. Then coordinate i contributes (m_i + l_i) z_i^2 + 2 z_i (p_i + gamma_i - l_i z_c,i)
        plus the constant l_i z_c,i^2 - 2 gamma_i z_c,i. Returns [(l, P', sum of the constants)].

        ``quad`` (B, n, n), symmetric: a further dz^T quad dz in the form (added to Ls); ``const3`` (B,):
        an upper bound added to each model's constant (the model (v)'s cubic remainder)."""
        n = Z.shape[-1]
        offd = 1 - torch.eye(n, dtype=DTYPE)
        h = up(torch.maximum(Z.hi - zc, zc - Z.lo))  # |z_i - z_c,i| <= h_i
        gam = (L.transpose(-1, -2) * zc.unsqueeze(-2)).sum(-1)
        Ls = L + L.transpose(-1, -2)
        if quad is not None:
            Ls = Ls + quad
        Ofd = torch.maximum(Ls.lo.abs(), Ls.hi.abs()) * offd
        hs = torch.where(h > 0, h, torch.ones_like(h))
        cross = ((Interval.point(Ofd) * h.unsqueeze(-2)).sum(-1) / Interval.point(hs)).hi
        cross = torch.where((h > 0) | (cross == 0), cross, torch.full_like(cross, math.inf))
        Oi = Interval.point(h.unsqueeze(-1)) * Interval(Ls.lo * offd, Ls.hi * offd) * h.unsqueeze(-2)
        lam_o = lambda_max_up(Oi)
        eig = (Interval.point(lam_o.unsqueeze(-1)) / Interval.point(hs * hs)).hi
        eig = torch.where(h > 0, eig, torch.full_like(eig, math.inf))
        dLs = torch.diagonal(Ls.hi, dim1=-2, dim2=-1)
        # or by concavity (a congruence): with q_i = (-(m_i + Ls_ii))^(-1/2) where that is negative,
        # O <= diag(sigma / q_i^2) for sigma >= lambda_max(Q O Q): the cross terms are charged to
        # the coordinates in proportion to their own decay, not equally
        m = self.m if base is None else base
        conc = -(m + dLs)
        q = torch.where(conc > 0, conc, torch.full_like(conc, 1e-3 * float(self.m.abs().max()) + 1e-300)).rsqrt()
        Ci = Interval.point(q.unsqueeze(-1)) * Interval(Ls.lo * offd, Ls.hi * offd) * q.unsqueeze(-2)
        sig = lambda_max_up(Ci)
        congr = (Interval.point(sig.unsqueeze(-1)) / Interval.point(q * q)).hi
        out = []
        for cr in (cross, eig, congr):
            lcoef = up(dLs + cr)
            lcoef = torch.where(torch.isfinite(lcoef), lcoef, torch.full_like(lcoef, 1e300))
            # l_i dz_i^2 = l_i z_i^2 - 2 z_i l_i z_c,i + l_i z_c,i^2: only l is expanded about z_c
            Lz = Interval.point(lcoef) * zc
            const = (Lz * zc - 2.0 * gam * zc).sum(-1).hi
            if const3 is not None:
                const = up(const + const3)
            if base is not None:  # the quadratic part base_i z_i^2 (in z itself, not in dz): l + (base - m)
                lcoef = up(lcoef + up(base - self.m))
            out.append((lcoef, P + gam - Lz, const))
        return out

    def refinement(self, Z: Interval, X: Interval, affine: dict | None = None, ball: float | None = None,
                   centre: torch.Tensor | None = None) -> dict:
        """{node of pi: clip}: each affine node A x + b clipped to its range over x = W z, z in Z
        ((A W) Z + b, interval products, widened by 2^-51 (|A| |x| + |b|) for the rounding of A and
        b). Valid for the states W Z only (so only for expansions whose segments stay in W Z).
        ``affine``: the nodes of another pi (default this loop's; the split's f_u: ``affine_u``).
        ``ball``, ``centre`` (B, n): each row's range over Z cap {|z| <= ball} (intersected with
        b -+ |(A W)_row| ball) joined with its value at the centre z_2 in Z: valid on the segments
        [z_2, z] from the centre to the states of Z in the ball, a node's value there lying between
        its values at the two ends (A W z + b is linear in z)."""
        xs = torch.maximum(X.lo.abs(), X.hi.abs())
        out = {}
        for name, (AW, Af, bf) in (self.affine if affine is None else affine).items():
            v = (AW * Z.unsqueeze(-2)).sum(-1) + bf
            if ball is not None:
                AWa = torch.maximum(AW.lo.abs(), AW.hi.abs())
                n = AWa.shape[-1]
                norm = up(torch.sqrt(up((AWa * AWa).sum(-1) * (1 + 4 * n * 2.0**-52))))  # >= |(A W)_row|_2
                rad = up(norm * ball * (1 + 2.0**-50))
                vb = v.intersect(Interval(-up(rad - bf), up(bf + rad)))
                vc = (AW * Interval.point(centre).unsqueeze(-2)).sum(-1) + bf
                v = Interval(torch.minimum(vb.lo, vc.lo), torch.maximum(vb.hi, vc.hi))
            slack = up((xs @ Af.abs().T + bf.abs()) * 2.0**-51 + 1e-300)
            out[name] = clip_range(Interval(v.lo - slack, v.hi + slack))
        return out

    def _second_order(self, X: Interval, xc: torch.Tensor, Z: Interval, loop: ClosedLoop | None = None,
                      qK: Interval | None = None, r1: float | None = None, judge: tuple | None = None) -> list:
        """:meth:`_linear_models` for the second-order model in z (bound docstring, (iii)); [] where
        it does not apply (a kink in some box: no second derivative). ``loop`` (default the shell's
        closed loop) supplies f; ``qK`` (per box) is added to p as in :meth:`_bound`. ``r1``: the
        shell's |z|^2 <= r1: pi's affine nodes are clipped to their range on the segments [z_2, z]
        from z_2 to the shell's states in Z (:meth:`refinement`'s ball): a tanh pi's curvature over the
        ball, not over the cube around it (the Reptile-adapted UAV's shell [0.0013, 0.0015] in 3431 boxes,
        7867 without). With ``self.third`` also the model (v) (:meth:`_third_models`), only on the boxes
        the others leave open when ``judge`` = (r0, r1, nu, extra) says how :meth:`_bound` scores them."""
        loop = self.cl if loop is None else loop
        B, n = Z.shape
        z2 = torch.linalg.solve(self.Wt, xc.unsqueeze(-1)).squeeze(-1)
        X2 = Interval.point(z2).linear(self.Wt)  # W z_2, enclosed
        # W z_2 in X = (W Z) cap B and z_2 in Z: the segments from W z_2 stay in W Z cap B
        inside = ((X2.lo >= X.lo) & (X2.hi <= X.hi)).all(-1) & ((z2 >= Z.lo) & (z2 <= Z.hi)).all(-1)
        if not bool(inside.any()):
            return []
        if not bool(inside.all()):
            sub = self._second_order(X[inside], xc[inside], Z[inside], loop, None if qK is None else qK[inside], r1,
                                     judge_rows(judge, inside))
            return [tuple(scatter_rows(t, inside, fill) for t, fill in zip(mod, (1e300, math.inf, math.inf))) for mod in sub]
        grad = Interval.point(self.Wt.expand(B, n, n))
        zeros = Interval.point(torch.zeros(B, n, n, n, dtype=DTYPE))
        ball = None if r1 is None else float(up(torch.sqrt(torch.tensor(r1, dtype=DTYPE))))
        affine = None if loop is self.cl else self.affine_u
        refine = self.refinement(Z, X, affine, ball, z2)
        try:
            if self.centred:
                # every node narrowed by its mean-value form about W z_2 (certify.bounds.jets.centred); the
                # refinement (each box's ranges, which hold W z_2 too) duplicated for the centre rows
                ZZ, XX = Interval.cat([Z, Z], 0), Interval.cat([X, X], 0)
                refine2 = self.refinement(ZZ, XX, affine, ball, torch.cat([z2, z2]))
                with centred(X, X2, 2, grad, Z - Interval.point(z2)) as xj:
                    F2f = loop.f(xj, refine=refine2)
                F2 = Jet(F2f.val[:B], F2f.grad[:B], F2f.hess[:B])
            else:
                F2 = loop.f(Jet(X, grad, zeros), refine=refine)  # d/dz, d2/dz2 of f(W z) over W Z cap B
            F1 = loop.f(Jet(X2, grad))  # at W z_2
        except NotSmooth:
            # a kink (the saturation) inside some boxes: the model on the boxes where sat(pi) is smooth
            u = loop.pi(X, refine=refine)
            kink = ((u.lo < self.cl.u_low) & (u.hi > self.cl.u_low)) | ((u.lo < self.cl.u_high) & (u.hi > self.cl.u_high))
            smooth = ~kink.any(-1)
            if bool(smooth.all()) or not bool(smooth.any()):
                return []
            sub = self._second_order(X[smooth], xc[smooth], Z[smooth], loop, None if qK is None else qK[smooth], r1,
                                     judge_rows(judge, smooth))
            return [tuple(scatter_rows(t, smooth, fill) for t, fill in zip(mod, (1e300, math.inf, math.inf))) for mod in sub]
        AW = ipoint(self.A).matmul(self.Wt)
        if self.time == "discrete":
            H = self.dt * F2.hess
            D = grad + self.dt * F1.grad - AW
            r2 = X2 + self.dt * F1.val - X2.linear(self.A)
        else:
            H = F2.hess
            D = F1.grad - AW
            r2 = F1.val - X2.linear(self.A)
        L = imatmul(self.K, D)
        c0 = (self.K * r2.unsqueeze(-2)).sum(-1)
        if qK is not None:
            c0 = c0 + qK
        # K E2: (K E2)_m = dz^T (sum_k K_mk H_k) dz / 2, bounded by sum_ij |.|_ij h_i h_j / 2
        KH = einsum("mk,bkij->bmij", self.K, H)  # (B, n, n, n)
        KHa = torch.maximum(KH.lo.abs(), KH.hi.abs())
        h = up(torch.maximum(Z.hi - z2, z2 - Z.lo))
        hh = Interval.point(h.unsqueeze(-1)) * h.unsqueeze(-2)  # h_i h_j
        e = (0.5 * (Interval.point(KHa) * hh.unsqueeze(-3))).sum((-2, -1)).hi
        e = torch.where(inside.unsqueeze(-1), e, torch.full_like(e, math.inf))
        models = self._linear_models(L, c0 + Interval(-e, e), z2, Z)
        cubic = self._cubic is not None and (loop is self.cl or (self.cubic_u and loop is self.split.cl_u))
        if cubic:
            models += self._cubic_models(KH, D, r2, z2, Z, hh, qK)
        if self.third:
            todo = torch.ones(B, dtype=torch.bool)
            if judge is not None:  # (the costly model: only where the others prove nothing)
                todo = ~(self._best(Z, judge[0], judge[1], judge[2], models, judge[3]) < 0)
            if bool(todo.any()):
                Zt, z2t = Z[todo], z2[todo]
                try:
                    # f's Hessian at W z_2 (a point) and the third-order remainder over the box
                    Ft = loop.f(Jet(X2[todo], grad[todo], zeros[todo]))
                    T = self._third_radius(loop, X[todo], Zt, z2t, affine, ball)
                except NotSmooth:  # (the plain jets may cross a kink the centred ones did not)
                    return models
                H2, T = (self.dt * Ft.hess, up(self.dt * T)) if self.time == "discrete" else (Ft.hess, T)
                G = einsum("mk,bkij->bmij", self.K, H2)  # K H2 at z_2
                KR3 = Interval(-T, T)  # K R3, R3 = r's third-order remainder
                ht = h[todo]
                sub = self._third_models(G, L[todo], c0[todo] + KR3, z2t, Zt, ht)
                if cubic:  # and the model (v) of r3 = r - H0[x, x] / 2: Hessian H2 - H0 at z_2, r's third
                    L3, c3 = self._cubic_linear(D[todo], r2[todo], z2t, None if qK is None else qK[todo])
                    sub += self._third_models(G - self.C0, L3, c3 + KR3, z2t, Zt, ht, self._cubic_base(Zt))
                models += [tuple(scatter_rows(t, todo, fill) for t, fill in zip(mod, (1e300, math.inf, math.inf))) for mod in sub]
        return models

    def _third_radius(self, loop: ClosedLoop, X: Interval, Z: Interval, z2: torch.Tensor, affine: dict | None,
                      ball: float | None) -> torch.Tensor:
        """Per box (B, n), an upper bound on |K R3|: R3 = f^(3)(W xi)[dz, dz, dz] / 6 (the Lagrange
        remainder of f(W z) to second order about z_2, xi on the segment [z_2, z]), so
        |(K R3)_m| <= sum_ijl |(K T)_mijl| h_i h_j h_l / 6 with T >= f's third derivatives in z over
        X (third-order jets seeded with W; pi's affine nodes clipped as for the Hessian). The full
        tensor, not one direction dz: an interval direction W dz forgets how its components move
        together (the Reptile UAV's pi: 100-350 x the sampled third derivatives that way, 2-4.5 x
        with the tensor). In chunks of boxes (the tensor is n^3 per node and box)."""
        B, n = Z.shape
        h = up(torch.maximum(Z.hi - z2, z2 - Z.lo))
        out = []
        chunk = max(16, 2**18 // n**3)
        for s in range(0, B, chunk):
            sl = slice(s, min(B, s + chunk))
            b = sl.stop - sl.start
            refine = self.refinement(Z[sl], X[sl], affine, ball, z2[sl])
            zero = torch.zeros(b, n, n, n, dtype=DTYPE)
            jet = Jet(X[sl], Interval.point(self.Wt.expand(b, n, n)), Interval.point(zero), Interval.point(zero.unsqueeze(-1).expand(b, n, n, n, n)))
            KT = einsum("mk,bkijl->bmijl", self.K, loop.f(jet, refine=refine).third)
            KTa = torch.maximum(KT.lo.abs(), KT.hi.abs())
            hs = h[sl]
            e = torch.einsum("bmijl,bi,bj,bl->bm", KTa, hs, hs, hs)  # (nonnegative terms: relative error <= gamma(n^3 + 3))
            out.append(up(e * ((1.0 + (n**3 + 3) * 2.0**-52) / 6.0) * (1 + 2.0**-50)))
        return torch.cat(out)

    def _third_models(self, G: Interval, L: Interval, c: Interval, z2: torch.Tensor, Z: Interval, h: torch.Tensor,
                      base: torch.Tensor | None = None) -> list:
        """The model (v): p = c + L dz + K H2[dz, dz] / 2 (+ R3's K R3, in c), with H2 the Hessian at
        the point z_2 (so none of the box's width in it) and the third-order remainder
        R3 = r^(3)(W (z_2 + t dz))[dz, dz, dz] / 6 (t in [0, 1]; its bound :meth:`_third_radius`). With G = K H2 (B, n, n, n), 2 z . K H2[dz, dz] / 2 = sum_m z_m dz^T G_m dz
        = dz^T (sum_m z_2,m G_m) dz + sum_m dz_m dz^T G_m dz: the first a quadratic form in dz (kept
        in :meth:`_linear_models`' Ls), the second bounded by sum_m h_m sum_ij |G_mij| h_i h_j."""
        Q = einsum("bm,bmij->bij", Interval.point(z2), G)
        Q = 0.5 * (Q + Q.transpose(-1, -2))  # (the true one is symmetric, and in Q and Q^T)
        Ga = torch.maximum(G.lo.abs(), G.hi.abs())
        hI = Interval.point(h)
        c3 = (hI * (Interval.point(Ga) * (hI.unsqueeze(-1) * h.unsqueeze(-2)).unsqueeze(-3)).sum((-2, -1))).sum(-1).hi
        return self._linear_models(L, c, z2, Z, base=base, quad=Q, const3=c3)

    def _cubic_models(self, KH: Interval, D: Interval, r2: Interval, z2: torch.Tensor, Z: Interval, hh: Interval,
                      qK: Interval | None = None) -> list:
        """The model (iv) (continuous time, |z| <= s1 of the active :class:`certify.search.cubic.CubicBound`):
        Vdot + kappa V <= z^T diag(d) z + 2 z.K r3(W z) with r3(x) = r(x) - H0[x, x] / 2, expanded about
        z_2 like (iii): r3 = r3(x_2) + (D - H0 z_2) dz + dz^T (H - H0) dz / 2 (H0 = the Hessian at 0 in z).
        ``KH`` encloses sum_k K_mk H_k over the box (model (iii)'s), so K (H - H0) is enclosed by KH - C0,
        C0 = K H0 (enclosed once): the same width as a product with H - H0, without a second broadcast."""
        L3, c3 = self._cubic_linear(D, r2, z2, qK)
        KH3 = KH - self.C0
        KHa = torch.maximum(KH3.lo.abs(), KH3.hi.abs())
        e3 = (0.5 * (Interval.point(KHa) * hh.unsqueeze(-3))).sum((-2, -1)).hi
        return self._linear_models(L3, c3 + Interval(-e3, e3), z2, Z, base=self._cubic_base(Z))

    def _cubic_linear(self, D: Interval, r2: Interval, z2: torch.Tensor, qK: Interval | None) -> tuple[Interval, Interval]:
        """(L3, c3) of r3 = r - H0[x, x] / 2 about z_2: L3 = K (D - H0 z_2), c3 = K r3(W z_2) (+ qK)."""
        Z2 = Interval.point(z2)
        H0z2 = einsum("kij,bj->bki", self.H0z, Z2)  # (H0 z_2)_ki
        r3 = r2 - 0.5 * einsum("bki,bi->bk", H0z2, Z2)
        c3 = (self.K * r3.unsqueeze(-2)).sum(-1)
        return imatmul(self.K, D - H0z2), c3 if qK is None else c3 + qK

    def _cubic_base(self, Z: Interval) -> torch.Tensor:
        """Per box, the quadratic coefficients of the model (iv) scaled to the box's radius: c is a
        homogeneous cubic, so from c(w) <= w^T diag(d - m) w on |w| = s1 (the bound's ball),
        c(z) = (|z| / s1)^3 c(s1 z / |z|) <= (|z| / s1) z^T diag(d - m) z for |z| <= s1; with
        t_B >= |z| over the box's states in the shell (t_B <= the shell's radius <= s1):
        base_B = m + (t_B / s1) (d - m), rounded up (d - m >= 0)."""
        n = Z.shape[-1]
        zz = up(torch.maximum(Z.lo * Z.lo, Z.hi * Z.hi)).sum(-1) * (1 + 4 * n * 2.0**-52)  # >= max |z|^2
        t = torch.clamp(up(torch.sqrt(zz)) * (1 + 2.0**-50), max=self._cubic_r)
        fac = torch.clamp(up(t / self._cubic.s1) * (1 + 2.0**-50), max=1.0)
        dm = up(self._cubic_d - self.m)
        return up(self.m + up(fac.unsqueeze(-1) * dm))

    @staticmethod
    def _apply(Mi: Interval, Z: Interval) -> Interval:
        """(Mi Z) per box for an interval matrix Mi (n, n)."""
        return (Mi * Z.unsqueeze(-2)).sum(-1)
