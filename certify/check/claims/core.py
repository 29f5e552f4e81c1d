"""Claim ``core``: the proven core's boxes re-bounded by the checker's matrix rules, and its faces."""

from __future__ import annotations
import math
import numpy as np
from certify.certificate.document import Name
from certify.check.claims import core_rules as cc
from certify.kernels.arith import Iv, Jet, Kink, centred, mean_value
from certify.check.claims.level import inflow_face, above_on_hyperplane, pd_margin
from certify.check.loop import Loop, box_centre, deployed_error
from certify.check.report import Report, SLACK
from certify.check.tree import check_partition, check_stored
from certify.certificate.format import CORE_RULES


#: the proven core's box rules (details.proof.claims.core.rules)
OUTSIDE, INTERVAL, TAYLOR = (CORE_RULES[k] for k in ("outside", "interval", "taylor"))


CORE_RULE_TEXT = {OUTSIDE: "'outside': x^T P x > c on the box", INTERVAL: "'interval': the matrix condition on the "
                  "Jacobian's enclosure", TAYLOR: "'taylor': the matrix condition on the Jacobian's first-order model"}


# ---- the proven core ---------------------------------------------------------------------------------
def core_bounds(loop: Loop, ell: tuple, c: float, xmax: np.ndarray):
    """(L, U) of pi's first affine node over E_c = {x^T P x <= c}: b -+ max a_i^T x (the support
    function, :func:`certify.check.claims.core_rules.support`), widened for a rounded A by 2 eps |A| xmax
    (|x| <= xmax on E_c); None when pi has no such node."""
    aff = getattr(loop.pi, "affine", None)
    if aff is None:
        return None
    A, b, rounded = aff
    r = cc.support(A, ell, c)
    if rounded:
        r = r + 2 * cc.EPS * (np.abs(A) @ xmax) * (1 + SLACK)
    r = np.nextafter(r + np.abs(b) * 4 * cc.EPS, np.inf)
    return np.nextafter(b - r, -np.inf), np.nextafter(b + r, np.inf)


def _pull_in(Y: Iv, P: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """(p, inside): each box's centre scaled onto E_c = {x^T P x <= c} and clipped to the box, and
    whether p in E_c is proven."""
    xc = box_centre(Y)
    w = np.einsum("bi,ij,bj->b", xc, P, xc)
    scale = np.where(w > 0, np.sqrt(c / np.maximum(w, 1e-300)) * (1 - 1e-6), 1.0).clip(max=1.0)
    p = np.clip(xc * scale[:, None], Y.lo, Y.hi)
    Ip = Jet(Iv(p))
    return p, (Ip.linear(P.T) * Ip).sum().v.hi <= c


def _centred_f(loop: Loop, Y: Iv, p: np.ndarray, order: int, bounds) -> Jet:
    """f_cl's jet over the boxes Y with every node narrowed by its mean-value form about p (a point
    of each box in E_c: ``bounds`` hold on E_c only; :class:`certify.kernels.arith.centred`)."""
    B = Y.shape[0]
    with centred(Y, p, order) as xj:
        F = loop.f(xj, bounds)
    return Jet(F.v[:B], F.g[:B], None if F.h is None else F.h[:B], F.order, None if F.t is None else F.t[:B])


def _core_rates(loop: Loop, X: Iv, rule: np.ndarray, P: np.ndarray, c: float, bounds, ell) -> np.ndarray:
    """Per box of X (none 'outside'): the checker's own gamma_b (> 0 proven; NaN or <= 0 not), the
    better of the plain jets and the centred ones (about a point of the box proven in E_c)."""
    J = loop.f(Jet.seed(X, 1), bounds).g
    p_all, in_all = _pull_in(X, P, c)
    Jc = _centred_f(loop, X, p_all, 1, bounds).g.intersect(J)

    def better(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # (b counts only where p is in E_c)
        b = np.where(in_all, b, np.nan)
        return np.where(b > a, b, np.where(np.isnan(a), b, a))

    if loop.time == "discrete":  # (the search's 'taylor' rule is continuous time only)
        rate = better(cc.discrete_rate(J.lo, J.hi, P, loop.dt), cc.discrete_rate(Jc.lo, Jc.hi, P, loop.dt))
        return np.where(rule == INTERVAL, rate, np.nan)
    rate = better(cc.interval_rate(J.lo, J.hi, P), cc.interval_rate(Jc.lo, Jc.hi, P))
    todo = np.nonzero(~(rate > 0) & (rule == TAYLOR))[0]
    if todo.size:
        Y = X[todo]
        p, inside = _pull_in(Y, P, c)
        Jp = loop.f(Jet.seed(Iv(p), 1), bounds).g
        best = np.full(todo.size, -np.inf)
        for cen in (False, True):
            try:
                H = (_centred_f(loop, Y, p, 2, bounds) if cen else loop.f(Jet.seed(Y, 2), bounds)).h
            except Kink:
                continue
            gt = cc.taylor_rate(Jp.lo, Jp.hi, H.lo, H.hi, p, Y.lo, Y.hi, P, c, ell)
            best = np.where(gt > best, gt, best)
        rate[todo] = np.where(inside & (best > 0), best, rate[todo])
    return rate


def check_core(loop: Loop, arrays: dict, meta: dict, c: float, details_P, claimed_ultimate: float | None,
               lo: np.ndarray, hi: np.ndarray, rep: Report) -> bool:
    """The proven core (certify.search.core's argument, re-checked): its boxes tile a box inside the
    region's that holds E_c (closed form), every 'outside' box misses E_c, on every other box the
    checker's own Jacobian enclosure (pi's first affine node clipped to its range over E_c, which
    the search's record ``refine`` says it did too) meets the matrix condition by its own rule; E_c is then invariant, and
    trajectories in it end in {x^T P x <= ultimate}, recomputed from the checker's |f(0)|."""
    claim = f"{Name.CORE_C} = {c:.6g}"
    if not all(f"core.{k}" in arrays for k in ("P", "lo", "hi", "rule")):
        rep.fail(claim, "the proof file lacks the core's P, boxes or rules")
        return False
    P = np.asarray(arrays["core.P"], dtype=np.float64)
    blo, bhi, rule = (np.asarray(arrays[f"core.{k}"]) for k in ("lo", "hi", "rule"))
    n = lo.size
    if P.shape != (n, n) or not np.isfinite(P).all() or not np.array_equal(P, P.T):
        rep.fail(claim, "the core's P is not an exactly symmetric n x n matrix")
        return False
    if details_P is not None and not np.array_equal(np.asarray(details_P, dtype=np.float64), P):
        rep.fail(claim, "the proof's P is not the certificate's (details.core.P)")
        return False
    if not pd_margin(P) > 0:
        rep.fail(claim, "P is not proven positive definite")
        return False
    if meta.get("c") != c:
        rep.fail(claim, f"the proof is of the level {meta.get('c')!r}, not {c!r}")
        return False
    if blo.ndim != 2 or blo.shape[1] != n or rule.shape != (blo.shape[0],) or not np.isin(rule, list(CORE_RULE_TEXT)).all():
        rep.fail(claim, "malformed boxes or rules")
        return False
    if blo.shape[0] == 0 or bhi.shape != blo.shape:
        rep.fail(claim, "the proof stores no boxes for the core")
        return False
    Blo, Bhi = blo.min(0), bhi.max(0)
    if not (np.all(Blo < 0) and np.all(Bhi > 0) and np.all(Blo >= lo) and np.all(Bhi <= hi)):
        rep.fail(claim, "the boxes' box is not inside the region's box around x = 0")
        return False
    clipped = bool(meta.get("clipped"))
    if clipped and loop.time != "continuous":  # (its faces are an inflow condition of the flow, not of a step)
        rep.fail(claim, "a core clipped to the box is proven in continuous time only (a step may jump its faces)")
        return False
    for d in range(n):
        for v, edge in ((float(Blo[d]), float(lo[d])), (float(Bhi[d]), float(hi[d]))):
            if clipped and v == edge:  # K = E_c in the box is clipped by the region's face here (faces below)
                continue
            if not above_on_hyperplane(P, d, v, c) > 0:
                rep.fail(claim, f"E_c is not proven inside the boxes (it may reach x_{d} = {v:.9g})")
                return False
    try:
        ell = cc.ellipsoid_factor(P)
    except (ArithmeticError, np.linalg.LinAlgError):
        rep.fail(claim, "P is not positive definite enough for the ellipsoid factor")
        return False
    # (sound whatever the search did: the matrix condition is only needed at the states of E_c)
    bounds = core_bounds(loop, ell, c, np.maximum(-Blo, Bhi))
    W = lambda x: (x.linear(P.T) * x).sum()  # noqa: E731 (x^T P x on jets)
    rates: list[float] = []

    def judge(X: Iv, r: np.ndarray) -> np.ndarray:
        ok = np.zeros(r.shape, dtype=bool)
        out = r == OUTSIDE
        if out.any():
            Xo = X[out]
            cx = box_centre(Xo)
            ok[out] = mean_value(W(Jet.seed(Xo, 1)), W(Jet(Iv(cx))).v, Xo, cx).lo > c
        if (~out).any():
            rate = _core_rates(loop, X[~out], r[~out], P, c, bounds, ell)
            ok[~out] = rate > 0
            rates.extend(rate[rate > 0].tolist())
        return ok

    if not check_partition(rep, f"{claim}: the matrix condition on its boxes", blo, bhi, rule, Blo, Bhi, judge,
                           rules=CORE_RULE_TEXT, batch=512):
        return False
    gamma, counts = min(rates, default=math.nan), np.bincount(rule.astype(np.int64), minlength=3)
    if not (gamma > 0 and math.isfinite(gamma)):
        rep.fail(claim, "no box meets E_c")
        return False
    try:
        f0 = loop.f(Jet(Iv(np.zeros((1, n))))).v[0].mag()
    except ArithmeticError as err:
        rep.fail(claim, f"the checker cannot enclose f_cl(0) ({err})")
        return False
    if loop.u_err is not None:
        f0 = f0 + deployed_error(loop, Iv(Blo[None, :], Bhi[None, :]))[0]
    delta = 0.0 if not np.any(f0) else float(np.linalg.norm(f0)) * (1 + SLACK)
    p_max = float(np.linalg.eigvalsh(P)[-1] + SLACK * np.linalg.norm(P)) * (1 + SLACK)
    ultimate = 0.0
    if delta > 0 and loop.time == "discrete":  # sqrt W(x+) <= q sqrt W(x) + dt sqrt(||P||) delta, q = sqrt(1 - gamma / ||P||)
        qd = math.sqrt(max(0.0, 1.0 - gamma / p_max * (1 - SLACK))) * (1 + SLACK)
        b = loop.dt * math.sqrt(p_max) * delta * (1 + SLACK)
        ultimate = (b / (1.0 - qd)) ** 2 * (1 + 1e-6) if qd < 1 else math.inf
    elif delta > 0:  # Wdot <= -gamma |x|^2 + 2 ||P|| delta |x| < 0 for |x| > r
        r = 2.0 * p_max * delta / gamma * (1 + SLACK)
        ultimate = p_max * r * r * (1 + SLACK)
        far = ultimate <= 0.25 * c
        if clipped:  # far inside K too: {x^T P x <= 4 ultimate} meets no face of the region's box
            far = far and all(above_on_hyperplane(P, d, v, 4 * ultimate) > 0 for d in range(n) for v in (lo[d], hi[d]))
        if not far:
            rep.fail(claim, f"the offset's ultimate set {ultimate:.3g} is not far inside E_c")
            return False
    if clipped and not check_core_faces(loop, P, c, meta.get("faces"), arrays, lo, hi, rep):
        return False
    rep.ok(claim, f"E_c invariant: its {blo.shape[0]} boxes ({counts[OUTSIDE]} outside E_c, {counts[INTERVAL]} by the "
                  f"Jacobian's interval, {counts[TAYLOR]} by its first-order model{', pi clipped to E_c' if bounds else ''}); "
                  f"rate gamma {gamma:.4g}, ultimate level {ultimate:.3g}")
    if claimed_ultimate is not None:
        if ultimate <= claimed_ultimate * (1 + 1e-6):
            rep.ok(f"{Name.CORE_ULTIMATE} = {claimed_ultimate:.6g}", f"recomputed {ultimate:.6g}")
            rep.rederived[Name.CORE_ULTIMATE] = claimed_ultimate
        else:
            rep.unchecked.append(f"{Name.CORE_ULTIMATE} = {claimed_ultimate:.6g} (the checker's own, wider bounds prove "
                                 f"{ultimate:.6g}: trajectories in E_c end in that set; E_c's invariance does not depend on it)")
    return True


def check_core_faces(loop: Loop, P: np.ndarray, c: float, faces: dict | None, arrays: dict, lo: np.ndarray,
                     hi: np.ndarray, rep: Report) -> bool:
    """K = {x in box : x^T P x <= c} is entered through the box's faces: E_c inside {V <= rho_f}
    (closed form: rho_f P - c S positive definite, S V's matrix) and, on each face x_d = b, E_c
    misses the hyperplane (closed form in P), or V > rho_f there (closed form in S), or the stored
    partition proves V > rho_f or the flow strictly into the box on every leaf."""
    claim = f"{Name.CORE_C} = {c:.6g}: the flow enters K = E_c in the box on its faces"
    S = getattr(loop.V, "S", None)
    if not isinstance(faces, dict) or S is None:
        rep.fail(claim, "a core clipped to the box needs its face proofs and a quadratic V (none stored)")
        return False
    rho_f = float(faces.get("rho_f"))
    m = pd_margin(rho_f * P - c * S, 4 * 2.0**-53 * (rho_f * np.linalg.norm(P) + c * np.linalg.norm(S)))
    if not m > 0:
        rep.fail(claim, f"E_c is not proven inside {{V <= rho_f = {rho_f:.6g}}} (rho_f P - c S: margin {m:.3g})")
        return False
    stored = {(f["dim"], f["value"]): f for f in faces.get("faces", [])}
    n_part = 0
    for d in range(lo.size):
        for value, upper in ((float(lo[d]), False), (float(hi[d]), True)):
            name = f"{claim}: x_{d} = {value:.6g}"
            if above_on_hyperplane(P, d, value, c) > 0 or above_on_hyperplane(S, d, value, rho_f) > 0:
                continue  # closed form: E_c misses the face, or V > rho_f on all of it
            f = stored.get((d, value))
            if f is None:
                rep.fail(name, "no partition stored and neither closed form holds")
                return False
            judge, embed, keep = inflow_face(loop, loop.V, d, value, upper, rho_f, lo, hi)
            if not check_stored(rep, name, arrays, f["key"], lo[keep], hi[keep], judge, embed):
                return False
            n_part += 1
    rep.ok(claim, f"E_c inside {{V <= {rho_f:.6g}}} (lambda_min >= {m:.3g}); {n_part} faces by partitions, the others "
                  "in closed form")
    return True
