"""``certify.certify``: the whole certificate of one closed loop, as a :class:`Certificate`.

Pipeline (each step in its own module): Proposition 2 margins (:mod:`certify.margins`), then the
region of attraction (:mod:`certify.roa`: LMI -> rho0 -> IPOPT upper limit -> bisection with
branch-and-bound -> volumes), then the document (:mod:`certify.certificate`).
"""

from __future__ import annotations

import dataclasses
import datetime
import math
from dataclasses import dataclass
from time import perf_counter
from typing import Any, Callable, Mapping, Sequence

import torch
from torch import nn

import systems
from adaptcert.plumbing import code_version
from certify.certificate import KIND, SCHEMA_VERSION, Certificate
from certify.intervals import DTYPE
from certify.margins import MarginSettings, Margins, proposition2
from certify.roa import CLOSED_FORM, OWN_ELLIPSOID, RoAResult, RoASettings, bab_summary, region_of_attraction


@dataclass(frozen=True)
class CertifySettings:
    """Settings of every step; ``margins=None`` skips Proposition 2."""

    roa: RoASettings = RoASettings()
    margins: MarginSettings | None = MarginSettings()


def _system(system: systems.System | str) -> systems.System:
    return systems.get(system) if isinstance(system, str) else system


def resolve_xi(system: systems.System, xi: Any) -> torch.Tensor:
    """xi from a dict of names (others nominal), a sequence or a tensor; ValueError if unphysical."""
    if xi is None:
        raise ValueError("xi is required (the task whose closed loop is certified)")
    if isinstance(xi, Mapping):
        return system.xi(**{k: float(v) for k, v in xi.items()})
    t = torch.as_tensor(xi, dtype=DTYPE).reshape(-1)
    system.params.check(t)
    return t


def _box(system: systems.System, box: Any) -> tuple[torch.Tensor, torch.Tensor]:
    if box is None:
        return system.box[0].to(DTYPE), system.box[1].to(DTYPE)
    lo, hi = (torch.as_tensor(b, dtype=DTYPE).reshape(-1) for b in box)
    if lo.numel() != system.n_x or hi.numel() != system.n_x or not bool((lo < hi).all()):
        raise ValueError(f"box must be (lo, hi) with {system.n_x} components each and lo < hi")
    return lo, hi


def certify(
    V: nn.Module,
    pi: nn.Module,
    system: systems.System | str,
    xi: Any,
    box: Sequence | None = None,
    u_bounds: Sequence | None = None,
    time: str = "continuous",
    dt: float | None = None,
    D: nn.Module | None = None,
    settings: CertifySettings = CertifySettings(),
    checkpoint: dict | None = None,
    progress: Callable[[str], None] | None = None,
) -> Certificate:
    """Certify the closed loop xdot = f(x, sat(pi(x)); xi) with Lyapunov candidate V.

    ``box`` (lo, hi) defaults to the system's state box, ``u_bounds`` (lo, hi) to its input
    bounds, ``dt`` to its step; ``time`` is "continuous" (Vdot = grad V . f) or "discrete" (the
    Euler step of the training data). V and pi may be any torch modules the tracer supports.
    ``checkpoint`` (path, sha256, method, ...) goes into the identity as given.
    """
    t0 = perf_counter()
    say = progress or (lambda _m: None)
    sysm = _system(system)
    if time not in ("continuous", "discrete"):
        raise ValueError(f"time must be 'continuous' or 'discrete', got {time!r}")
    if u_bounds is not None:
        ulo, uhi = (torch.as_tensor(b, dtype=DTYPE).reshape(-1) for b in u_bounds)
        if ulo.numel() != sysm.n_u or uhi.numel() != sysm.n_u or not bool((ulo <= uhi).all()):
            raise ValueError(f"u_bounds must be (lo, hi) with {sysm.n_u} components each and lo <= hi")
        sysm = dataclasses.replace(sysm, u_low=ulo, u_high=uhi)
    xi_t = resolve_xi(sysm, xi)
    lo, hi = _box(sysm, box)
    dt = float(sysm.dt if dt is None else dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt}")

    margins = None
    if settings.margins is not None:
        say("margins: Proposition 2 (sampling and bound propagation)")
        margins = proposition2(sysm, V, pi, xi_t, (lo, hi), D, time, dt, settings.margins)
    say("roa: region of attraction")
    roa = region_of_attraction(sysm, V, pi, xi_t, time, dt, (lo, hi), settings.roa, say)
    doc = {
        "kind": KIND,
        "schema_version": SCHEMA_VERSION,
        "identity": {
            "system": sysm.name,
            "xi": dict(zip(sysm.params.names, xi_t.tolist())),
            "time": time,
            "dt": dt,
            "box": [lo.tolist(), hi.tolist()],
            "u_bounds": [sysm.u_low.tolist(), sysm.u_high.tolist()],
            "checkpoint": checkpoint,
            "settings": dataclasses.asdict(settings),
            "code_version": code_version(),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "wall_time": None,
        },
        "figures": {**_roa_figures(roa), **(_margin_figures(margins) if margins else {})},
        "derived": {"roa.ratio": {"value": roa.ratio, "of": "roa.rho / roa.rho_upper (the certification gap; 1.0 is the limit)"}},
        "counterexamples": _counterexamples(roa, margins),
        "details": {
            "lmi": roa.local.to_dict(),
            "roa": {"status": roa.status, "reason": roa.reason, "bisection": roa.bisection,
                    "inner": bab_summary(roa.inner), "decrease": bab_summary(roa.decrease),
                    "boundary": None if roa.boundary is None else {"status": roa.boundary.status, "rho": roa.boundary.rho,
                                                                   "n_boxes": roa.boundary.n_boxes, "wall_time": roa.boundary.wall_time},
                    "wall_time": roa.wall_time},
            "margins": None if margins is None else {"mean_dynamics": margins.mean_dynamics, "ball_radius": margins.radius,
                                                     "domain": margins.domain, "time": "continuous (Proposition 2 is stated for Vdot)",
                                                     "wall_time": margins.wall_time},
        },
    }
    doc["identity"]["wall_time"] = perf_counter() - t0
    return Certificate(doc)


def _sampled(frac, method: str, beta: float) -> dict:
    return {"value": frac.value, "evidence": "sampled", "method": method, "n": frac.n, "ci": [frac.low, frac.high],
            "confidence": 1.0 - frac.beta, "beta": beta, "scenario_bound": math.log(1.0 / beta) / frac.n}


def _roa_figures(r: RoAResult) -> dict:
    beta = RoASettings.beta if r.volume is None else r.volume.beta
    figs: dict[str, dict] = {}
    lmi = r.local
    figs["lmi.ellipsoid_c"] = {
        "value": lmi.c if lmi.status == "verified" else None,
        "evidence": "verified" if lmi.status == "verified" else "undecided",
        "method": "cvxpy/CLARABEL LMI on the closed-loop linearisation, Taylor remainder bounded by interval Hessians;"
                  " E = {x^T P x <= c} invariant and attractive (P in details.lmi)",
        **({} if lmi.status == "verified" else {"reason": lmi.reason}),
    }
    if lmi.status == "verified":
        figs["lmi.ultimate_c"] = {
            "value": lmi.ultimate_c, "evidence": "verified",
            "method": "trajectories in E end in {x^T P x <= ultimate_c}: the sound bound delta on |f_cl(0)| (rounding, a float "
                      "trim) enters Wdot as an offset (details.lmi.offset); 0 means convergence to x = 0 itself",
        }
    if r.status == "verified":
        bab = r.decrease
        figs["roa.rho"] = {"value": r.rho, "evidence": "verified",
                           "method": "bisection; each level: V > rho on every box face and V decreasing on {rho0 <= V <= rho}, both by "
                                     "branch-and-bound with sound float64 bounds and zero undecided volume; {V <= rho0} inside the LMI ellipsoid"
                                     " (so every state of the box with V <= rho ends in {x^T P x <= lmi.ultimate_c})",
                           "margin": None if bab is None else bab.margin, "bab_method": None if bab is None else bab.method}
        how = r.inner.method if r.inner is not None else None
        figs["roa.rho0"] = {"value": r.rho0, "evidence": "verified",
                            "method": {CLOSED_FORM: "closed form for the quadratic V = x^T S x: c S - rho0 P positive definite, "
                                                    "checked by eigenvalues with a backward-error margin",
                                       OWN_ELLIPSOID: "the LMI argument run with P = S (the quadratic V's own matrix): {x^T S x "
                                                      "<= rho0} inside that ellipsoid, rho0 within 1e-6 of its c, checked in closed form"}.get(
                                how, "branch-and-bound: V > rho0 wherever x^T P x >= c in the box")}
        figs["roa.volume_fraction"] = _sampled(r.volume, "Monte Carlo fraction of the box with V <= rho (the certified set), Clopper-Pearson interval", beta)
    else:
        ev = "falsified" if r.status == "falsified" else "undecided"
        figs["roa.rho"] = {"value": None, "evidence": ev, "method": r.reason,
                           **({"state": r.witnesses[0].x} if r.witnesses else {})}
        figs["roa.volume_fraction"] = {"value": 0.0, "evidence": ev, "method": f"no certified level: {r.reason}"}
    if r.rho_upper is not None and r.upper_witness is not None:
        w = r.upper_witness
        figs["roa.rho_upper"] = {"value": r.rho_upper, "evidence": "falsified",
                                 "method": "sampling and CasADi/IPOPT multistart: the smallest V(x), V >= rho0, where the claim fails; "
                                           "an upper limit on any certifiable rho",
                                 "claim": w.claim, "state": w.x, "g": w.g}
    if r.rho_sampled is not None:
        n = r.sampled_n
        figs["roa.rho_sampled"] = {
            "value": r.rho_sampled, "evidence": "sampled", "n": n, "beta": beta,
            "scenario_bound": math.log(1 / beta) / n if n else None,
            "method": "the largest level below the upper limit at which V decreased at every uniform sample of {rho0 <= V <= rho} "
                      "(and {V <= rho} stayed inside the box at every IPOPT and sampling start); the scenario bound is the "
                      "violating fraction of that ring at confidence 1 - beta. Not a proof: the verified figure is roa.rho"}
    if r.empirical is not None:
        figs["roa.empirical_fraction"] = _sampled(r.empirical, "fraction of uniform box states whose RK4 closed loop of the true plant stays "
                                                  "in the box and ends within the convergence radius", beta)
    return figs


def _margin_figures(m: Margins) -> dict:
    figs = {}
    for name in ("eta0", "c_delta", "L_V", "eps_delta"):
        for level in ("sampled", "verified"):
            figs[f"margins.{name}.{level}"] = m.figures[name][level]
    figs["margins.verdict"] = m.figures["verdict"]
    figs["margins.c_delta_coarse"] = m.figures["c_delta_coarse"]
    if "D_fit" in m.figures:
        figs["margins.D_fit"] = m.figures["D_fit"]
    return figs


def _counterexamples(r: RoAResult, m: Margins | None) -> list[dict]:
    out = [w.to_dict() for w in r.witnesses]
    if r.upper_witness is not None:
        out.append({**r.upper_witness.to_dict(), "role": "upper limit"})
    if m is not None and m.figures["verdict"]["evidence"] == "falsified":
        st = m.figures["verdict"]["states"]
        out.append({"claim": "c_delta < eta0 (Proposition 2)", "x": st["c_delta"], "role": "state attaining the sampled c_delta"})
        out.append({"claim": "c_delta < eta0 (Proposition 2)", "x": st["eta0"], "role": "state attaining the sampled eta0"})
    return out
