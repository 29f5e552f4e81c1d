"""The checker's replay of a reach claim (``details.reach``, :mod:`certify.search.reach`), in its own numpy
arithmetic (:mod:`certify.kernels.arith`); nothing of the search is imported.

For every stored box the reach set is enclosed again, step by step, with first-order zonotopes
{c + G e + d : |e|_inf <= 1, |d| <= r}: a step of a map F with F(x) in F(c) + J (x - c), J the
checker's interval Jacobian over the zonotope's hull H, J = J_m +- J_r, gives
F(Z) in F(c) + J_m G e +- (J_r |G| 1 + |J| r), every operation outward-rounded. In continuous time
F is the flow over h, phi_h(x) in x + h f(x) + (h^2 / 2) Df(Y) f(Y) with Y an a-priori enclosure of
x([0, h]) that the checker proves itself (H + [0, h] f(Y) inside Y); in discrete time it is the
loop's Euler step x + dt f(x). A box passes when the hull, kept inside the state box at every step
(when the claim says so), lies inside the target at some step up to the horizon's.
"""

from __future__ import annotations

import math

import numpy as np

from certify.kernels.arith import Iv, Jet, round_down, round_up


def _radius(X: Iv) -> tuple[np.ndarray, np.ndarray]:
    c = np.clip(0.5 * X.lo + 0.5 * X.hi, X.lo, X.hi)
    return c, round_up(np.maximum(X.hi - c, c - X.lo))


def _hull(c: np.ndarray, G: np.ndarray, r: np.ndarray) -> Iv:
    s = (Iv(np.abs(G)).sum(-1) + Iv(r)).hi
    return Iv(round_down(c - s), round_up(c + s))


def _zstep(c, G, r, J: Iv, Fc: Iv, extra: Iv | None):
    Jm = 0.5 * J.lo + 0.5 * J.hi
    Jr = round_up(np.maximum(J.hi - Jm, Jm - J.lo))
    prod = (Iv(Jm)[..., :, :, None] * Iv(G)[..., None, :, :]).sum(-2)
    G2 = 0.5 * prod.lo + 0.5 * prod.hi
    g_err = round_up(np.maximum(prod.hi - G2, G2 - prod.lo))
    absG1 = Iv(np.abs(G)).sum(-1).hi
    rest = (Iv(Jr) * Iv(absG1)[..., None, :]).sum(-1) + (Iv(J.mag()) * Iv(r)[..., None, :]).sum(-1) + Iv(g_err).sum(-1)
    q = rest.hi
    T = Fc + Iv(-q, q)
    if extra is not None:
        T = T + extra
    c2, r2 = _radius(T)
    return c2, G2, r2


def _picard(loop, H: Iv, h: float) -> tuple[Iv, np.ndarray]:
    hI = Iv(0.0, h)
    ok = np.zeros(H.shape[0], dtype=bool)
    Y = H + hI * loop.f(Jet(H)).v
    for _ in range(6):
        c, rad = _radius(Y)
        rad = round_up(rad * 1.25 + 1e-12 * (1.0 + np.abs(c)))
        cand = Iv(round_down(c - rad), round_up(c + rad))
        Y = Iv(np.where(ok[:, None], Y.lo, cand.lo), np.where(ok[:, None], Y.hi, cand.hi))
        nxt = H + hI * loop.f(Jet(Y)).v
        fits = np.all((nxt.lo >= Y.lo) & (nxt.hi <= Y.hi) & np.isfinite(nxt.lo) & np.isfinite(nxt.hi), axis=-1)
        ok = ok | fits
        if ok.all():
            break
        Y = Iv(np.where(ok[:, None], Y.lo, np.minimum(Y.lo, nxt.lo)), np.where(ok[:, None], Y.hi, np.maximum(Y.hi, nxt.hi)))
    return Y, ok


def _step(loop, c, G, r, h: float, discrete: bool):
    H = _hull(c, G, r)
    n = c.shape[-1]
    eye = Iv(np.eye(n))
    C = Iv(c)
    if discrete:
        J = eye + h * loop.f(Jet.seed(H, 1)).g
        Fc = C + h * loop.f(Jet(C)).v
        c2, G2, r2 = _zstep(c, G, r, J, Fc, None)
        return c2, G2, r2, np.isfinite(r2).all(-1)
    Y, ok = _picard(loop, H, h)
    fY = loop.f(Jet.seed(Y, 1))
    R = (Iv(h) * Iv(h) * 0.5) * (fY.g * fY.v[..., None, :]).sum(-1)
    J = eye + Iv(h) * loop.f(Jet.seed(H, 1)).g
    Fc = C + Iv(h) * loop.f(Jet(C)).v
    c2, G2, r2 = _zstep(c, G, r, J, Fc, R)
    return c2, G2, r2, ok & np.isfinite(r2).all(-1)


def replay(loop, lo: np.ndarray, hi: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, target_upper, level: float,
           steps: int, h: float, discrete: bool, stay_in_box: bool) -> np.ndarray:
    """For stored boxes [lo, hi] (B, n): whether each one's enclosure enters the target
    (target_upper(H) < level) within ``steps`` steps, inside the state box throughout when
    ``stay_in_box``. Returns a bool per box."""
    c, rad = _radius(Iv(lo, hi))
    G = np.zeros(lo.shape + (lo.shape[-1],))
    idx = np.arange(lo.shape[-1])
    G[..., idx, idx] = rad
    r = np.zeros_like(c)
    passed = np.zeros(lo.shape[0], dtype=bool)
    alive = np.ones(lo.shape[0], dtype=bool)
    for _k in range(steps):
        a = np.nonzero(alive)[0]
        if a.size == 0:
            break
        c2, G2, r2, ok = _step(loop, c[a], G[a], r[a], h, discrete)
        c[a], G[a], r[a] = c2, G2, r2
        H = _hull(c2, G2, r2)
        inside = np.all((H.lo >= box_lo) & (H.hi <= box_hi), axis=-1) & ok
        done = np.zeros(a.size, dtype=bool)
        if inside.any():
            s = np.nonzero(inside)[0]
            done[s] = target_upper(H[s]) < level
        passed[a[done]] = True
        dead = done | ~ok | (~inside if stay_in_box else np.zeros(a.size, dtype=bool))
        alive[a[dead]] = False
    return passed


def check_reach(loop, doc_reach: dict, targets: dict, figures: dict, box_lo: np.ndarray, box_hi: np.ndarray, time: str,
                dt: float, level_upper) -> tuple[bool, str, int | None]:
    """Re-check ``details.reach``: (passed, text, index of the first failing box or None).

    The target must be a set the checker itself proved invariant in the same run (``targets``:
    ``"V"`` the re-derived level rho when rho > rho0, else None; ``"ellipsoids"`` the (P, c) of the
    core's and the LMI's ellipsoids it proved): kind "V" at that level, or kind "ellipsoid" equal
    to one of them. ``level_upper`` bounds V over boxes (the
    checker's level bound). The stored P and c are compared with the proven ones, never trusted."""
    if not isinstance(doc_reach, dict):
        return False, "details.reach is not a record", None
    kind = doc_reach.get("kind")
    try:
        level = float(doc_reach.get("level"))
    except (TypeError, ValueError):
        return False, f"reach target level {doc_reach.get('level')!r} is not a number", None
    if not math.isfinite(level) or level <= 0:
        return False, f"reach target level {level!r} is not a positive level", None
    if kind == "V":
        rho = targets.get("V")
        if rho is None or level != rho:
            return False, f"reach target V <= {level} is not a level set this check proved invariant (rho {rho})", None

        def upper(H: Iv) -> np.ndarray:
            return level_upper(H).hi
    elif kind == "ellipsoid":
        try:
            P = np.asarray(doc_reach.get("P"), dtype=np.float64)
        except (TypeError, ValueError):
            return False, "reach target P is not a matrix", None
        ok = any(P.shape == Pp.shape and np.array_equal(P, Pp) and level == cp for Pp, cp in targets.get("ellipsoids", ()))
        if not ok:
            return False, "reach target ellipsoid is not the core's or the LMI's ellipsoid as this check proved them", None

        def upper(H: Iv) -> np.ndarray:
            Px = H.linear(P)
            return (Px * H).sum(-1).hi
    else:
        return False, f"unknown reach target kind {kind!r}", None
    if doc_reach.get("stay_in_box", True) is not True:
        return False, "reach boxes replayed without staying in the box: this checker proves reach within the box only", None
    lo = np.asarray(doc_reach.get("lo") or [], dtype=np.float64).reshape(-1, box_lo.size)
    hi = np.asarray(doc_reach.get("hi") or [], dtype=np.float64).reshape(-1, box_lo.size)
    if len(lo) != int((figures.get("reach.boxes") or {}).get("value") or 0):
        return False, "reach.boxes does not count the stored boxes", None
    if not np.all((lo >= box_lo) & (hi <= box_hi) & (lo <= hi)):
        return False, "a reach box is not inside the state box", int(np.argmin(np.all((lo >= box_lo) & (hi <= box_hi), -1)))
    discrete = time == "discrete"
    h = dt if discrete else float(doc_reach.get("h") or 0.0)
    steps = int(doc_reach.get("max_steps") or 0)
    if h <= 0 or steps <= 0 or abs(steps * h - float(doc_reach.get("horizon") or 0.0)) > 0.5 * h + 1e-9:
        return False, "reach step or horizon missing or inconsistent", None
    passed = np.zeros(len(lo), dtype=bool)
    for a in range(0, len(lo), 256):
        passed[a:a + 256] = replay(loop, lo[a:a + 256], hi[a:a + 256], box_lo, box_hi, upper, level, steps, h, discrete,
                                   bool(doc_reach.get("stay_in_box", True)))
    if not passed.all():
        i = int(np.argmin(passed))
        return False, f"reach box {i} ({lo[i].tolist()} .. {hi[i].tolist()}) does not enter the target in the checker's replay", i
    return True, f"{len(lo)} reach boxes enter {doc_reach.get('target')} within {doc_reach.get('horizon')} s (replayed)", None
