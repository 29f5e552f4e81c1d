"""Claims ``inner``, ``faces`` and ``decrease``: the level set S = {x in box : V <= rho}, its faces,
the decrease on {rho0 <= V <= rho}, and (discrete time) E inside S."""

from __future__ import annotations
import numpy as np
from certify.certificate.document import Certificate, Name
from certify.check.claims import shell as cs
from certify.kernels.arith import Iv, Jet, mean_value
from certify.check.loop import Loop, box_centre, decrease_bounds, deployed_error, discrete_decrease_bounds, level_bounds
from certify.check.params import Parameters
from certify.check.report import Report, SLACK
from certify.check.tree import ABOVE, BELOW, PROVEN, leaf_text, check_stored


def pd_margin(M: np.ndarray, err: float = 0.0) -> float:
    """A lower bound of lambda_min(M) minus ``err`` (the rounding of M): > 0 proves M positive definite."""
    Ms = 0.5 * (M + M.T)
    return float(np.linalg.eigvalsh(Ms)[0] - SLACK * (np.linalg.norm(Ms) + 1e-300) - err)


def above_on_hyperplane(S: np.ndarray, d: int, value: float, rho: float) -> float:
    """> 0 proves x^T S x > rho wherever x_d = value (value != 0): S - (rho / value^2) e_d e_d^T
    positive definite (then x^T S x - rho = x^T (that) x > 0 on the hyperplane)."""
    t = rho / (value * value) * (1 + 1e-12)
    M = S.copy()
    M[d, d] -= t
    return pd_margin(M, 4 * 2.0**-53 * (np.linalg.norm(S) + t))


def inflow_face(loop: Loop, V, d: int, value: float, upper: bool, rho: float, lo: np.ndarray, hi: np.ndarray,
                 inflow: bool = True):
    """(judge, embed, keep) of the face x_d = value: on each leaf V > rho or (``inflow``) the flow strictly into the box."""
    keep = [i for i in range(lo.size) if i != d]

    def embed(y: np.ndarray) -> np.ndarray:
        x = np.full((y.shape[0], lo.size), value)
        x[:, keep] = y
        return x

    def judge(Y: Iv, rule: np.ndarray) -> np.ndarray:
        X = Iv(embed(Y.lo), embed(Y.hi))
        v = level_bounds(V, X)
        c = box_centre(X)
        sgn = 1.0 if upper else -1.0
        F = mean_value(loop.f(Jet.seed(X, 1))[d], loop.f(Jet(Iv(c))).v[..., d], X, c) * sgn
        if loop.u_err is not None:
            F = F + deployed_error(loop, X)[:, d]
        return (rule == PROVEN) & ((v.lo > rho) | ((F.hi < 0) & inflow))

    return judge, embed, keep


def _decrease_judge(loop: Loop, rho: float, rho0: float, kappa: float, lo: np.ndarray, hi: np.ndarray):
    def judge(X: Iv, rule: np.ndarray) -> np.ndarray:
        if loop.time == "discrete":  # V(x+) - (1 - kappa) V(x) < 0 and x+ strictly inside the box
            v, g, inside = discrete_decrease_bounds(loop, X, kappa, lo, hi)
            return (((rule == ABOVE) & (v.lo > rho)) | ((rule == BELOW) & (v.hi < rho0))
                    | ((rule == PROVEN) & (g.hi < 0) & inside))
        v, g = decrease_bounds(loop, X, kappa)
        if loop.u_err is not None:  # Vdot of the deployed loop: grad V . (f(x, u_deployed) - f(x, sat(pi(x))))
            grad = loop.V(Jet.seed(X, 1)).g
            g = g + (grad.mag() * deployed_error(loop, X)).sum(-1) * (1 + 1e-12)
        return (((rule == ABOVE) & (v.lo > rho)) | ((rule == BELOW) & (v.hi < rho0))
                | ((rule == PROVEN) & (g.hi < 0)))

    return judge


def inner_judge(loop: Loop, P: np.ndarray, c: float, rho0: float):
    def judge(X: Iv, rule: np.ndarray) -> np.ndarray:
        cc = box_centre(X)
        W = lambda x: (x.linear(P.T) * x).sum()  # noqa: E731 (x^T P x on jets)
        w = mean_value(W(Jet.seed(X, 1)), W(Jet(Iv(cc))).v, X, cc)
        v = level_bounds(loop.V, X)
        return ((rule == BELOW) & (w.hi < c)) | ((rule == PROVEN) & (v.lo > rho0))

    return judge


def counterexamples_outside(loop: Loop, cert: Certificate, rho: float, rho0: float, lo: np.ndarray, hi: np.ndarray,
                             rep: Report) -> bool:
    """Every counterexample the certificate stores for the region's claims lies outside the ring
    {x in box : rho0 <= V(x) <= rho} that verified rho says they hold on (else it contradicts itself)."""
    for k, w in enumerate(cert.counterexamples or []):
        if not isinstance(w, dict) or "Proposition 2" in str(w.get("claim", "")) or w.get("x") is None:
            continue
        try:
            x = np.asarray(w["x"], dtype=np.float64).reshape(1, lo.size)
        except (TypeError, ValueError):
            continue
        if not (np.isfinite(x).all() and ((x >= lo) & (x <= hi)).all()):
            continue
        v = loop.V(Jet(Iv(x))).v
        if v.lo[0] >= rho0 and v.hi[0] <= rho:
            rep.fail(Name.RHO, f"the certificate contradicts itself: its counterexample {k} ({w.get('claim')}) at x = "
                               f"{x[0].tolist()} has V in [{v.lo[0]:.9g}, {v.hi[0]:.9g}], inside the ring rho0 <= V <= rho")
            return False
    return True


def check_faces(loop: Loop, claims: dict, arrays: dict, S, rho: float, par: Parameters, rep: Report) -> bool:
    """The faces at rho (continuous time; discrete time: x+ in the box, in the decrease): on each face
    of the box, V > rho or (region "invariant") the flow strictly into the box."""
    if par.time != "continuous":
        return True
    lo, hi, all_ok = par.lo, par.hi, True
    faces = {(f["dim"], f["value"]): f for f in claims.get("faces", [])}
    unrecorded = {(f["dim"], f["value"]): f for f in claims.get("faces_unrecorded", [])}
    for d in range(lo.size):
        for value, upper in ((float(lo[d]), False), (float(hi[d]), True)):
            f = faces.get((d, value))
            name = f"{Name.RHO} = {rho:.6g}: face x_{d} = {value:.6g}"
            if f is None and S is not None:  # proven in closed form: V > rho on the whole hyperplane
                m = above_on_hyperplane(S, d, value, rho)
                if m > 0:
                    rep.ok(name, f"closed form: V > rho on the hyperplane (lambda_min >= {m:.3g})")
                    continue
                if (d, value) not in unrecorded:
                    rep.fail(name, f"no partition stored and V > rho on the face is not proven in closed form ({m:.3g})")
                    return False
            if f is None and (d, value) in unrecorded:  # proven by a search whose partition is not stored
                rep.unchecked.append(f"{name} (proven by {unrecorded[(d, value)].get('method')}, not recorded)")
                all_ok = False
                continue
            if f is None:
                rep.unchecked.append(f"{name} (no partition stored)")
                all_ok = False
                continue
            if f.get("method") == cs.FACE_SLICE:  # proven on the face's ellipsoid slice (certify.check.claims.shell)
                if par.region == "inside":
                    rep.unchecked.append(f"{name} (region 'inside' needs V > rho on the face; a slice proof proves the inflow)")
                    all_ok = False
                    continue
                if not cs.check_face_slice(rep, name, loop, S, arrays, f, d, value, upper, rho, lo, hi):
                    return False
                continue
            judge, embed, keep = inflow_face(loop, loop.V, d, value, upper, rho, lo, hi, inflow=par.region == "invariant")
            if not check_stored(rep, name, arrays, f["key"], lo[keep], hi[keep], judge, embed):
                return False
    return all_ok


def check_decrease(loop: Loop, claims: dict, arrays: dict, S, rho: float, rho0: float, par: Parameters,
                    rep: Report) -> bool:
    """The decrease on {rho0 <= V <= rho}: Vdot + kappa V < 0 (discrete: V(x+) < (1 - kappa) V(x), x+ in the box)."""
    lo, hi, kappa = par.lo, par.hi, par.kappa
    dec = claims.get("decrease")
    if isinstance(dec, dict) and dec.get("method") == cs.SHELL_RATIO:  # z-boxes (certify.check.claims.shell)
        return cs.check_shell_decrease(rep, f"{Name.RHO} = {rho:.6g}: V decreases on {{rho0 <= V <= rho}} (shell proof)",
                                       loop, S, arrays, dec, rho, rho0, kappa, lo, hi)
    if dec is None:
        rep.unchecked.append(f"{Name.RHO}: the decrease partition is not stored")
        return False
    dlo, dhi = _decrease_domain(rep, arrays, lo, hi, S, rho)
    if dlo is None:
        return False
    return check_stored(rep, f"{Name.RHO} = {rho:.6g}: V decreases on {{rho0 <= V <= rho}}", arrays, "decrease",
                        dlo, dhi, _decrease_judge(loop, rho, rho0, kappa, lo, hi))


#: boxes the checker may bisect to prove E inside {V <= rho} for a V that is not quadratic (discrete time)
CONTAIN_BOXES = 100_000


def ellipsoid_in_level(loop: Loop, P: np.ndarray, c: float, rho: float, lo: np.ndarray, hi: np.ndarray, rep: Report) -> bool:
    """Discrete time: a step from a state of {V <= rho0} lands in the invariant ellipsoid E = {x^T P x <= c}
    (within the box), which must then lie in S: proven that V <= rho on E cap box. Closed form for a
    quadratic V (rho P - c S positive definite), else E's bounding box (proven in closed form) cut
    into boxes each outside E (x^T P x > c) or with V <= rho, by the checker's own bounds."""
    name = f"{Name.RHO} = {rho:.6g}: E = {{x^T P x <= {c:.6g}}} inside S (a step from {{V <= rho0}} stays in S)"
    S = getattr(loop.V, "S", None)
    if S is not None:
        m = pd_margin(rho * P - c * S, 4 * 2.0**-53 * (rho * np.linalg.norm(P) + c * np.linalg.norm(S)))
        if m > 0:
            rep.ok(name, f"closed form: rho P - c S positive definite (lambda_min >= {m:.3g})")
            return True
    n = lo.size
    try:
        diag = np.diag(np.linalg.inv(P))
    except np.linalg.LinAlgError:
        rep.fail(name, "P is singular")
        return False
    xb = None
    for widen in (1e-6, 1e-5, 1e-4, 1e-3):
        t = np.sqrt(c * np.abs(diag)) * (1 + widen)
        if all(above_on_hyperplane(P, i, s * float(t[i]), c) > 0 for i in range(n) for s in (-1.0, 1.0)):
            xb = t
            break
    if xb is None:
        rep.fail(name, "E's bounding box is not proven (P too ill-conditioned)")
        return False
    queue = [Iv(np.maximum(-xb, lo)[None, :], np.minimum(xb, hi)[None, :])]
    W = lambda x: (x.linear(P.T) * x).sum()  # noqa: E731 (x^T P x on jets)
    done = 0
    while queue:
        X = queue.pop()
        cx = box_centre(X)
        outside = mean_value(W(Jet.seed(X, 1)), W(Jet(Iv(cx))).v, X, cx).lo > c
        below = level_bounds(loop.V, X).hi <= rho
        open_ = np.nonzero(~(outside | below))[0]
        done += X.lo.shape[0]
        if open_.size == 0:
            continue
        if done + 2 * open_.size > CONTAIN_BOXES:
            Y = X[open_[:1]]
            rep.fail(name, f"not proven within {CONTAIN_BOXES} boxes ({leaf_text(Y.lo, Y.hi, 0)} open)")
            return False
        Y = X[open_]
        d = np.argmax(Y.hi - Y.lo, axis=-1)
        rows = np.arange(open_.size)
        m = 0.5 * Y.lo[rows, d] + 0.5 * Y.hi[rows, d]
        left_hi, right_lo = Y.hi.copy(), Y.lo.copy()
        left_hi[rows, d] = m
        right_lo[rows, d] = m
        queue.append(Iv(np.concatenate([Y.lo, right_lo]), np.concatenate([left_hi, Y.hi])))
    rep.ok(name, f"{done} boxes of E's bounding box, each outside E or with V <= rho")
    return True


def _decrease_domain(rep: Report, arrays: dict, lo: np.ndarray, hi: np.ndarray, S: np.ndarray | None, rho: float):
    """The box the decrease partition must tile: the region's box, or (a quadratic V in continuous
    time) a smaller box around {V <= rho}, each of whose sides inside the box is proven in closed
    form not to meet {V <= rho}; (None, None) after a failure."""
    if "decrease.root" in arrays:
        dlo, dhi = (np.asarray(b, dtype=np.float64) for b in arrays["decrease.root"])
    elif "decrease.lo" not in arrays or arrays["decrease.lo"].size == 0:
        rep.fail(f"{Name.RHO} = {rho:.6g}: V decreases on {{rho0 <= V <= rho}}", "the proof file lacks its partition")
        return None, None
    else:
        dlo, dhi = arrays["decrease.lo"].min(0), arrays["decrease.hi"].max(0)
    if np.array_equal(dlo, lo) and np.array_equal(dhi, hi):
        return lo, hi
    name = f"{Name.RHO} = {rho:.6g}: {{V <= rho}} inside the decrease proof's box"
    if S is None or np.any(dlo < lo) or np.any(dhi > hi) or not (np.all(dlo < 0) and np.all(dhi > 0)):
        rep.fail(name, "the leaves do not tile the region's box (and V is not a quadratic whose level set a smaller box holds)")
        return None, None
    for d in range(lo.size):
        for side, edge in ((dlo[d], lo[d]), (dhi[d], hi[d])):
            if side != edge and not above_on_hyperplane(S, d, float(side), rho) > 0:
                rep.fail(name, f"{{V <= rho}} may reach x_{d} = {side:.9g}, outside the partition")
                return None, None
    rep.ok(name, "closed form: V > rho on every side of the partition's box inside the region's box")
    return dlo, dhi
