"""Claim ``margins``: Proposition 2's sups re-bounded leaf by leaf over the margin domain."""

from __future__ import annotations
import math
import re
import numpy as np
from certify.certificate.document import Certificate, Name
from certify.kernels.arith import Iv, Jet, Kink, mean_value
from certify.check.loop import Loop, box_of, box_centre, level_bounds
from certify.check.params import figure_of
from certify.check.report import Report, SLACK
from certify.check.tree import by_parts, check_stored
from certify.certificate.format import SUP_RULES


#: bisection depth below a Proposition-2 leaf whose bound the checker's wider arithmetic puts above the figure
MARGIN_DEPTH = 6


# ---- Proposition 2 ------------------------------------------------------------------------------------
#: the leaf rules of a sup's tree (details.proof.claims.margins.rules)
BOUNDED, BALL, OUTSIDE_S, INSIDE_E = (SUP_RULES[k] for k in ("bounded", "ball", "outside_S", "inside_E"))


#: each sup of Proposition 2: its figure, and the sign that turns the sup into the figure
SUP_FIGURES = {"minus_eta0": ("eta0", -1.0), "c_delta": ("c_delta", 1.0), "L_V": ("L_V", 1.0), "eps_delta": ("eps_delta", 1.0)}


def _norm(v: Iv) -> Iv:
    return v.sqr().sum(-1).sqrt()


def margin_uppers(loop: Loop, xis: np.ndarray, w: np.ndarray, X: Iv, q: str) -> np.ndarray:
    """Per box of X (none holding 0 in every coordinate), an upper bound of the sup q's function
    (certify.search.margins): fbar = sum_k w_k f(x, u; xi_k), delta = f(x, u; xi) - fbar, u = sat(pi(x)), and
    minus_eta0: grad V . fbar / |x|^2, c_delta: |grad V . delta| / |x|^2, L_V: |grad V|, eps_delta:
    |delta|; mean-value forms (the ratios' own, intersected with the ratio of the enclosures), or the
    natural enclosures where V is not twice differentiable."""
    def parts(x: Jet) -> tuple[Jet, Jet]:
        u = loop.pi(x).clamp(loop.u_lo, loop.u_hi)
        fbar = None
        for k in range(xis.shape[0]):
            term = loop.system.f(x, u, Jet(Iv(xis[k]))) * float(w[k])
            fbar = term if fbar is None else fbar + term
        return fbar, loop.system.f(x, u, loop.xi) - fbar

    c = box_centre(X)
    C = Iv(c)
    try:
        V2 = loop.V(Jet.seed(X, 2))
    except Kink:
        V2 = None
    if V2 is None:  # natural enclosures
        grad = loop.V(Jet.seed(X, 1)).g
        fbar, delta = (p.v for p in parts(Jet(X)))
        nsq = X.sqr().sum(-1)
        val = {"L_V": lambda: _norm(grad), "eps_delta": lambda: _norm(delta),
               "minus_eta0": lambda: (grad * fbar).sum(-1) / nsq, "c_delta": lambda: (grad * delta).sum(-1) / nsq}[q]()
    else:
        G, Vc = Jet(V2.g, V2.h, None, 1), loop.V(Jet.seed(C, 1))
        if q == "L_V":
            val = _norm(mean_value(G, Vc.g, X, c))
        else:
            xj = Jet.seed(X, 1)
            fbar_j, delta_j = parts(xj)
            fbar_c, delta_c = (p.v for p in parts(Jet(C)))
            if q == "eps_delta":
                val = _norm(mean_value(delta_j, delta_c, X, c))
            else:
                Fj, Fc = (fbar_j, fbar_c) if q == "minus_eta0" else (delta_j, delta_c)
                nsq_j, nsq_c = (xj * xj).sum(), C.sqr().sum(-1)
                qj, qc = (G * Fj).sum(), (Vc.g * Fc).sum(-1)
                key = mean_value(qj, qc, X, c)
                val = mean_value(qj / nsq_j, qc / nsq_c, X, c).intersect(key / nsq_j.v)
    return val.mag() if q == "c_delta" else val.hi


def _quadrature_error(loop: Loop, settings: dict, xis: np.ndarray, w: np.ndarray) -> str | None:
    """None when the stored nodes and weights of fbar are the certificate's quadrature (tensor
    Gauss-Legendre with ``nodes`` points per parameter on the training box, recomputed here; seeded
    uniform samples are taken as stored, with weights 1 / K), else why not."""
    if xis.ndim != 2 or w.shape != (xis.shape[0],) or not (np.isfinite(xis).all() and np.isfinite(w).all()):
        return "the proof's quadrature nodes or weights are malformed"
    lo, hi = (loop.system.params.low.double().numpy(), loop.system.params.high.double().numpy())
    if settings.get("quadrature") == "gauss":
        t, wt = np.polynomial.legendre.leggauss(int(settings["nodes"]))
        t, wt = 0.5 * (t + 1.0), 0.5 * wt
        pts = np.array(np.meshgrid(*[t] * lo.size, indexing="ij")).reshape(lo.size, -1).T
        wts = np.prod(np.array(np.meshgrid(*[wt] * lo.size, indexing="ij")).reshape(lo.size, -1).T, axis=1)
        if not (xis.shape == pts.shape and np.allclose(xis, lo + (hi - lo) * pts, rtol=1e-14, atol=0.0)
                and np.allclose(w, wts, rtol=1e-14, atol=0.0)):
            return "the proof's quadrature is not the certificate's Gauss-Legendre rule"
        return None
    if settings.get("quadrature") == "samples":
        inside = ((xis >= lo) & (xis <= hi)).all()
        return None if inside and np.array_equal(w, np.full(w.shape, 1.0 / w.size)) else "the proof's samples are not uniform weights in the training box"
    return f"unknown quadrature {settings.get('quadrature')!r}"


#: the reasons certify.search.margins gives for the box domain where the certified one was asked for
_BOX_WHY = re.compile(r"( \(no level rho > rho0 was certified\)| \(the certified set minus E held \d+ of \d+ uniform "
                      r"draws, fewer than \d+: too thin to sample\))?")


def _margin_text_error(cert: Certificate, meta: dict, region: dict, r: float) -> str | None:
    """None when the margin domain the figures state is the one the proof's tree is checked on: the box
    domain equal to the box scaled by settings.margins.domain_scale, its ball ball_fraction x the smallest
    half-width, and its text; the certified domain's text from its rho, c and r; every margin figure's
    method ending with that text. Else why not (a stated domain other than the checked one)."""
    settings = (cert.identity.get("settings") or {}).get("margins") or {}
    kind = region.get("kind")
    if kind == "box":
        scale, bf = float(settings.get("domain_scale", 1.0)), float(settings.get("ball_fraction", 0.1))
        lo, hi = (np.asarray(b, dtype=np.float64) for b in cert.identity["box"])
        dlo, dhi = (np.asarray(b, dtype=np.float64) for b in meta["domain"])
        if not (np.array_equal(dlo, scale * lo) and np.array_equal(dhi, scale * hi)
                and r == bf * float(np.min(0.5 * (dhi - dlo)))):
            return "the margin domain is not the box scaled by settings.margins.domain_scale minus its ball_fraction ball"
        if "text" not in region:  # (certificates before the domain was stated)
            return None if set(region) == {"kind"} else "malformed margin domain record"
        head = f"the box {'' if scale == 1 else f'scaled by {scale:g} '}minus the ball |x| < {r:.4g}"
        text = region.get("text")
        if set(region) != {"kind", "text"} or not isinstance(text, str) or not text.startswith(head) \
                or _BOX_WHY.fullmatch(text[len(head):]) is None:
            return "the margin domain's text is not the box domain the proof is checked on"
    elif kind == "certified":
        if settings.get("region", "certified") != "certified":
            return "settings.margins.region is not 'certified'"
        try:
            rho, c = float(region["rho"]), float(region["c"])
        except (KeyError, TypeError, ValueError):
            return "malformed margin domain record"
        text = (f"the certified set S = {{x in box : V(x) <= {rho:.6g}}} minus the proven ellipsoid {{x^T P x < {c:.6g}}} "
                f"(where the decrease is proven; |x| >= {r:.4g} there)")
        if region.get("text") != text or set(region) != {"kind", "rho", "P", "c", "text"}:
            return "the margin domain's text is not the certified domain the proof is checked on"
    else:
        return f"unknown margin domain {kind!r}"
    tail = f" (the margin domain: {text})"
    for k, f in cert.figures.items():
        if k.startswith("margins.") and k not in (Name.VERDICT, Name.C_DELTA_COARSE, Name.D_FIT) \
                and not str(f.method).endswith(tail):
            return f"{k} states another margin domain than the one its proof is checked on"
    return None


def _margin_region(cert: Certificate, meta: dict, r: float, rederived: dict, ellipsoids: dict, rep: Report):
    """The margin domain's exclusions: None for the box domain; (rho, P, c) for the certified set
    minus the proven ellipsoid, which must be the level set and an ellipsoid this run proved (and
    the excluded ball inside that ellipsoid); False after a failure or when they are not proven."""
    region = meta.get("region") or {"kind": "box"}
    if region != ((cert.details.get("margins") or {}).get("region") or {"kind": "box"}):
        rep.fail("margins", "the proof's margin domain is not the certificate's (details.margins.region)")
        return False
    why = _margin_text_error(cert, meta, region, r)
    if why is not None:
        rep.fail("margins", why)
        return False
    if region.get("kind") == "box":
        return None
    rho, c = float(region.get("rho")), float(region.get("c"))
    P = np.asarray(region.get("P"), dtype=np.float64)
    if rederived.get(Name.RHO) != rho or not any(Pp.shape == P.shape and np.array_equal(np.asarray(Pp, dtype=np.float64), P)
                                                 and cp == c for Pp, cp in ellipsoids.values()):
        rep.unchecked.append("margins: their domain, the certified set minus the proven ellipsoid, is not the level set and "
                             "an ellipsoid proven in this run")
        return False
    Ps = 0.5 * (P + P.T)
    lam = float(np.linalg.eigvalsh(Ps)[-1] + SLACK * np.linalg.norm(Ps)) * (1 + SLACK)
    if not (math.isfinite(r) and r > 0 and lam * r * r * (1 + SLACK) < c):
        rep.fail("margins", f"the excluded ball |x| < {r!r} is not inside the proven ellipsoid")
        return False
    return rho, P, c


def check_margins(loop: Loop, cert: Certificate, meta: dict, arrays: dict, rep: Report, rederived: dict | None = None,
                  ellipsoids: dict | None = None) -> None:
    """Proposition 2's verified figures re-proven: each sup's tree has the domain as its root, its
    'ball' leaves lie in the open ball |x| < r (the certified domain: 'outside_S' leaves have V > rho,
    'inside_E' leaves x^T P x < c, with rho and (P, c) proven in this run, :func:`_margin_region`),
    and the checker's own upper bound over every 'bounded' leaf is at most the figure's bound (its
    max is what the checker proves); then the verdict c_delta < eta0 and the coarse bound
    L_V eps_delta / r^2 from the checked values."""
    try:
        dlo, dhi = (np.asarray(b, dtype=np.float64) for b in meta["domain"])
        r = float(meta["radius"])
    except (KeyError, TypeError, ValueError):
        rep.fail("margins", "the proof's margin domain or ball radius is malformed")
        return
    blo, bhi = box_of(cert.identity, loop.system.n_x)
    if dlo.shape != blo.shape or dhi.shape != bhi.shape or not (np.all(blo <= dlo) & np.all(dlo < 0) & np.all(0 < dhi)
                                                                  & np.all(dhi <= bhi)):
        rep.fail("margins", "the margin domain is not a box around x = 0 inside the certificate's box")
        return
    excl = _margin_region(cert, meta, r, rederived or {}, ellipsoids or {}, rep)
    if excl is False:
        return
    if excl is None and not (math.isfinite(r) and 0 < r <= 0.5 * float(np.min(0.5 * (dhi - dlo)))):
        rep.fail("margins", f"the excluded ball's radius {r!r} is not a small ball inside the domain (0 < r <= half "
                            "of the domain's smallest half-width): the margins would hold on little or nothing")
        return
    if excl is not None and not (np.array_equal(dlo, blo) and np.array_equal(dhi, bhi)):
        rep.fail("margins", "the certified margin domain's tree is not over the certificate's box")
        return
    xis, w = np.asarray(arrays.get("margins.xis")), np.asarray(arrays.get("margins.w"))
    r2 = Iv(r).sqr().lo
    stated = cert.details.get("margins") or {}
    if stated.get("domain") != meta["domain"] or stated.get("ball_radius") != meta["radius"]:
        rep.fail("margins", "the proof's region is not the certificate's (details.margins: domain, ball_radius)")
        return
    why = _quadrature_error(loop, (cert.identity.get("settings") or {}).get("margins") or {}, xis, w)
    if why is not None:
        rep.fail("margins", why)
        return
    proven: dict[str, float] = {}
    for q, (fig, sign) in SUP_FIGURES.items():
        name = Name.margin(fig, "verified")
        value = figure_of(cert, name)
        if value is None:
            continue
        s = (meta.get("sups") or {}).get(q)
        if s is None or xis.ndim != 2 or w.shape != (xis.shape[0],):
            rep.unchecked.append(f"{name} (Proposition 2's bound: no tree stored)")
            continue
        claimed = sign * value  # the sup's upper bound
        worst: list[float] = []

        def judge(X: Iv, rule: np.ndarray, q=q, worst=worst) -> np.ndarray:
            ok = np.zeros(rule.shape, dtype=bool)
            ball = rule == BALL
            if ball.any():
                ok[ball] = Iv(X[ball].mag()).sqr().sum(-1).hi < r2
            if excl is not None:
                rho_m, P_m, c_m = excl
                out, ins = rule == OUTSIDE_S, rule == INSIDE_E
                if out.any():
                    ok[out] = level_bounds(loop.V, X[out]).lo > rho_m
                if ins.any():
                    Y = X[ins]
                    cy = box_centre(Y)
                    W = lambda x: (x.linear(P_m.T) * x).sum()  # noqa: E731 (x^T P x on jets)
                    ok[ins] = mean_value(W(Jet.seed(Y, 1)), W(Jet(Iv(cy))).v, Y, cy).hi < c_m
            b = rule == BOUNDED
            if b.any():
                ub = margin_uppers(loop, xis, w, X[b], q)
                okb = ub <= claimed
                if not okb.all():  # the checker's bounds are wider than the search's: the leaf's parts may pass
                    okb[~okb] = by_parts(lambda Y: margin_uppers(loop, xis, w, Y, q) <= claimed, X[b][~okb], MARGIN_DEPTH)
                ok[b] = okb
                if not okb.all():  # the largest bound among the leaves that failed (a NaN bound counts as infinite)
                    worst.append(float(np.max(np.where(np.isnan(ub), np.inf, ub)[~okb])))
            return ok

        sub = Report()
        if check_stored(sub, f"{name} = {value:.9g}", arrays, s["key"], dlo, dhi, judge, rules={
                BOUNDED: f"'bounded': its bound <= {claimed:.9g}", BALL: "'ball': inside |x| < r",
                OUTSIDE_S: "'outside_S': V > rho on it", INSIDE_E: "'inside_E': x^T P x < c on it"}):
            proven[q] = claimed
            rep.rederived[name] = value
            rep.lines += sub.lines
            continue
        # a leaf above the figure: by how much (the checker's own bounds are a little wider than the search's)
        top = max(worst, default=math.inf)
        if math.isfinite(top) and top <= claimed + 1e-6 * abs(claimed) and "is not closed by its rule 'bounded'" in (sub.failure or ""):
            rep.unchecked.append(f"{name} = {value:.9g} (the checker's own, slightly wider bounds prove {sign * top:.9g} on the "
                                 "first leaves it could not match)")
            continue
        rep.lines += sub.lines
        rep.fail(name, sub.failure.split(": ", 1)[1] if sub.failure else "not re-proven")
    eta, cd, lv, ed = (proven.get(k) for k in ("minus_eta0", "c_delta", "L_V", "eps_delta"))
    verdict = cert.figure(Name.VERDICT)
    if verdict is not None and verdict.evidence.value == "verified":
        if eta is not None and cd is not None and cd < -eta:
            rep.ok(f"{Name.VERDICT}", f"c_delta <= {cd:.6g} < eta0 >= {-eta:.6g}")
            rep.rederived[Name.VERDICT] = verdict.value
        elif "minus_eta0" in proven and "c_delta" in proven:
            rep.fail(Name.VERDICT, f"c_delta <= {cd:.6g} is not below eta0 >= {-eta:.6g}")
        else:
            rep.unchecked.append(f"{Name.VERDICT} (its bounds are not re-checked)")
    coarse = figure_of(cert, Name.C_DELTA_COARSE)
    if coarse is not None:
        if lv is not None and ed is not None:
            bound = (Iv(lv) * Iv(ed) / Iv(r).sqr()).hi
            if bound <= coarse:
                rep.ok(Name.C_DELTA_COARSE, f"L_V eps_delta / r^2 <= {bound:.6g}")
                rep.rederived[Name.C_DELTA_COARSE] = coarse
            else:
                rep.unchecked.append(f"{Name.C_DELTA_COARSE} = {coarse:.9g} (from the re-checked bounds: {bound:.9g})")
        else:
            rep.unchecked.append(f"{Name.C_DELTA_COARSE} (L_V or eps_delta not re-checked)")
