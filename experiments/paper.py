"""The paper's experiments (../shared/DESIGN.md section 2), one function per cached *unit*.

  pendulum         Table II, the OOD adaptation curves (Reptile / D-learning from scratch /
                   transfer) and the OOD checkpoints that ``pendulum_roa`` certifies
  pendulum_roa     the RoA comparison: certificates of Reptile-adapted, D-learning and LQR on the OOD plant
  pendulum_growth  the certified RoA as it grows with adaptation (one seed)
  pendulum_certified  certified adaptation (train.adapt --certify) vs plain adaptation on the OOD
                   pendulum: certified volume fraction and simulated RoA fraction per step, per seed
  car              mean tracking error at -50% and +50% parameters vs adaptation iterations, LQR beside
  uav              success rate and settle time at 1.5x mass and inertia vs adaptation iterations
                   (1..50), and the mass-shift robustness sweep
  pendulum_sweep   difficulty sweeps of the OOD pendulum (torque limit, mass), every method at k = 0..10,
                   the default level by the LQR rule (``train.difficulty``)
  uav_sweep        difficulty sweeps of the UAV (mass/inertia factor, box of initial states)
  cost             Reptile vs MAML: peak memory and time of one meta-gradient vs K (``train.cost``)

Each ``run_*(unit, cache)`` computes one unit (:class:`Unit`) and returns its
result as JSON-able data, writing its checkpoints and certificates into ``cache``;
``experiments.schedule`` caches and schedules them, ``experiments.run`` runs them and ``reports.paper`` renders them.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from typing import Any

@dataclasses.dataclass(frozen=True)
class Unit:
    """One cached piece of the paper's experiments: a system (or an experiment on it) and a seed."""

    system: str  # pendulum | pendulum_roa | pendulum_growth | pendulum_sweep | car | uav | uav_sweep | cost
    seed: int | None
    quick: bool

    @property
    def name(self) -> str:
        return self.system if self.seed is None else f"{self.system}_s{self.seed}"

SYSTEMS = ("pendulum", "car", "uav")
#: measured seconds per unit at one torch thread on the 2-core project machine (for the ETA)
EXPECTED = {False: {"pendulum": 950, "pendulum_roa": 150, "pendulum_growth": 650, "car": 1300, "uav": 1700, "cost": 90,
                    "pendulum_sweep": 1300, "uav_sweep": 1000, "pendulum_certified": 700},
            True: {"pendulum": 30, "pendulum_roa": 10, "pendulum_growth": 15, "car": 40, "uav": 45, "cost": 30,
                   "pendulum_sweep": 20, "uav_sweep": 30, "pendulum_certified": 40}}
UAV_SHIFTS = (0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
UAV_SHIFT_ITERATIONS = 5
COST_K = (1, 2, 5, 10)
PENDULUM_ROA_ITERATIONS = 5
GROWTH_STEPS = (0, 1, 2, 5, 10)
#: certified adaptation (unit pendulum_certified): the reported steps (--quick: the first two)
CERTIFIED_STEPS = (0, 1, 2, 5, 10)


def unit_settings(unit: Unit) -> Any:
    """The settings a unit runs with, as they enter its cache key."""
    from train.settings import to_dict

    if unit.system == "cost":
        return {"K": COST_K}
    if unit.system == "pendulum_roa":
        return {"iterations": PENDULUM_ROA_ITERATIONS}
    if unit.system in SWEEPS:
        return {"sweep": dataclasses.asdict(_sweep_settings(unit)),
                "train": to_dict(_settings(SWEEPS[unit.system], unit.seed, unit.quick))}
    if unit.system == "pendulum_certified":
        return {"steps": _certified_steps(unit), "meta": to_dict(_settings("pendulum", unit.seed, True)),
                "certifier": CERTIFIED_CERTIFIER}
    if unit.system == "pendulum_growth":
        return {"steps": GROWTH_STEPS, "train": to_dict(_settings("pendulum", unit.seed, unit.quick))}
    return to_dict(_settings(unit.system, unit.seed, unit.quick))


def _settings(system: str, seed: int, quick: bool):
    """The training settings of a system and seed (``--quick``: the quick preset)."""
    from train.settings import for_system
    from train.settings import quick as quick_preset

    st = for_system(system, seed=seed)
    return quick_preset(st) if quick else st


def _certify(ckpt, xi, quick: bool, seed: int, path: pathlib.Path) -> dict:
    """The RoA part of a certificate (Proposition 2 is in certify.run's reports, not in this table)."""
    import certify
    from certify.api import CertifySettings
    from certify.search.bab import BaBSettings
    from certify.search.roa import RoASettings

    bab = BaBSettings(time_limit=10.0, batch_size=4096, n_samples=2048, seed=seed)
    roa = RoASettings(bab=bab, time_budget=45.0, seed=seed)
    if quick:
        roa = dataclasses.replace(roa, n_starts=4, max_bisections=5, volume_samples=5000, sim_samples=100, time_budget=15.0)
    cert = certify.certify(ckpt.V, ckpt.pi, ckpt.system, xi, D=ckpt.D, settings=CertifySettings(roa=roa, margins=None),
                           checkpoint={"path": path.name, "sha256": ckpt.meta.get("sha256"), "method": ckpt.meta.get("method"), "seed": seed})
    cert.save(path.with_suffix(".cert.json"))
    return json.loads(cert.to_json())


def run_pendulum(unit: Unit, cache: pathlib.Path) -> dict:
    """Learning part: Table II, OOD curves, and the OOD checkpoints the RoA unit certifies."""
    import systems
    from train import experiments, learn

    sysm = systems.get("pendulum")
    st = _settings("pendulum", unit.seed, unit.quick)
    t0 = time.perf_counter()
    meta = learn.meta_train(st)
    meta_seconds = time.perf_counter() - t0
    t2 = experiments.table2(unit.seed, quick=unit.quick, meta=meta)
    t2["meta_seconds"] = meta_seconds
    ood = experiments.ood(unit.seed, quick=unit.quick, meta=meta)
    xi = sysm.params.ood["ood"]
    k = PENDULUM_ROA_ITERATIONS
    names = dict(zip(sysm.params.names, xi.tolist()))
    ckpts = {
        "reptile": learn.adapt(meta, xi, k, seed=unit.seed),
        "dlearning": learn.dlearning(dataclasses.replace(st, xi=names, iterations=k)),
        "lqr": learn.lqr_checkpoint(dataclasses.replace(st, xi=names)),
    }
    saved = {}
    for method, ck in ckpts.items():
        path = cache / f"{unit.name}_{method}.pt"
        ck.save(path)
        saved[method] = path.name
    return {"table2": t2, "ood": ood, "checkpoints": saved, "roa_iterations": k}


def run_pendulum_roa(unit: Unit, cache: pathlib.Path) -> dict:
    """Certificates (RoA) of the pendulum unit's OOD checkpoints."""
    import systems
    from train.checkpoint import load

    src = json.loads((cache / f"pendulum_s{unit.seed}.json").read_text())["result"]
    xi = systems.get("pendulum").params.ood["ood"]
    roa = {}
    for method, name in src["checkpoints"].items():
        path = cache / name
        ck = load(path)
        roa[method] = {"checkpoint": name, "certificate": _certify(ck, xi, unit.quick, unit.seed, path)}
    return {"roa": roa, "iterations": src["roa_iterations"]}


def run_adaptation(unit: Unit, cache: pathlib.Path) -> dict:
    """Car and UAV: the adaptation curves of every OOD configuration (and the UAV's mass-shift sweep)."""
    import systems
    from train import experiments, learn

    sysm = systems.get(unit.system)
    st = _settings(unit.system, unit.seed, unit.quick)
    t0 = time.perf_counter()
    meta = learn.meta_train(st)
    meta_seconds = time.perf_counter() - t0
    steps = (1, 2) if unit.quick else None
    out: dict[str, Any] = {"meta_seconds": meta_seconds, "configs": {}}
    for key in sysm.params.ood:
        r = experiments.adaptation(unit.system, key, unit.seed, unit.quick, meta=meta, steps=steps)
        r["meta_seconds"] = meta_seconds
        out["configs"][key] = r
    if unit.system == "uav":
        out["shift"] = uav_shift(meta, unit.seed, 1 if unit.quick else UAV_SHIFT_ITERATIONS,
                                 UAV_SHIFTS[2::2] if unit.quick else UAV_SHIFTS)
    return out


def uav_shift(meta, seed: int, iterations: int, shifts) -> dict:
    """Success rate and settle steps vs a common factor on mass and inertia: LQR (nominal design),
    gain-scheduled LQR, the Reptile meta-init (at the task's trim) and after `iterations` adaptations."""
    import systems
    from train import learn, lqr, metrics

    sysm = systems.get("uav")
    x0 = metrics.evaluation_states(sysm)
    rows = []
    for s in shifts:
        xi = sysm.params.nominal * s
        fam, _ = learn.family_of(meta)
        pi0 = fam.module("pi", learn.theta_of(fam, meta)["pi"], sysm.u_eq(xi))
        pi_nom, _ = lqr.controller(sysm, xi)
        sched = lqr.GainScheduledLQR(sysm, m=float(xi[0]))
        adapted = learn.adapt(meta, xi, iterations, seed=seed)
        rows.append({"shift": s,
                     "lqr_nominal": metrics.summary(metrics.evaluate(sysm, pi_nom, xi, x0)),
                     "lqr_scheduled": metrics.summary(metrics.evaluate(sysm, sched, xi, x0)),
                     "reptile_meta_init": metrics.summary(metrics.evaluate(sysm, pi0, xi, x0)),
                     "reptile_adapted": metrics.summary(metrics.evaluate(sysm, adapted.pi, xi, x0))})
    return {"iterations": iterations, "rows": rows}


def run_growth(unit: Unit, cache: pathlib.Path) -> dict:
    """The certified RoA as it grows with adaptation: Reptile meta-init adapted k steps to the OOD
    pendulum, certified after each k (one seed)."""
    import systems
    from train import learn
    from train.checkpoint import load

    sysm = systems.get("pendulum")
    xi = sysm.params.ood["ood"]
    meta = learn.meta_train(_settings("pendulum", unit.seed, unit.quick))
    steps = GROWTH_STEPS[:3] if unit.quick else GROWTH_STEPS
    rows, done, ck = [], 0, meta
    for k in steps:
        ck = learn.adapt(ck, xi, k - done, seed=unit.seed + k) if k > done else learn.adapt(meta, xi, 0, seed=unit.seed)
        done = k
        path = cache / f"{unit.name}_k{k}.pt"
        ck.save(path)
        ck = load(path)
        rows.append({"k": k, "checkpoint": path.name, "certificate": _certify(ck, xi, unit.quick, unit.seed, path)})
    return {"rows": rows}


#: the certifier of the certified-adaptation unit: certify.run --quick --no-margins --no-core
#: --no-time-limits (seed 0), so its figures do not depend on the machine's speed
CERTIFIED_CERTIFIER = {"quick": True, "no_core": True, "no_time_limits": True, "seed": 0}


def _certified_steps(unit: Unit) -> tuple[int, ...]:
    return CERTIFIED_STEPS[:2] if unit.quick else CERTIFIED_STEPS


def run_certified(unit: Unit, cache: pathlib.Path) -> dict:
    """Certified adaptation vs plain adaptation on the OOD pendulum, one seed
    (:func:`train.certified.adaptation_curves`): the certified volume fraction and the simulated RoA
    fraction after each reported step, from a Reptile meta-checkpoint at the --quick preset's sizes
    (``train.run --system pendulum --method reptile --quick --seed S``: every step costs three
    certifications, of networks this size about half a minute each on one core)."""
    import importlib

    import systems
    from train import learn
    from train.certified import adaptation_curves
    from train.checkpoint import load

    adapt_cli = importlib.import_module("train.adapt")  # the module (train.adapt is also the function)
    c = CERTIFIED_CERTIFIER
    certifier = adapt_cli.certifier(adapt_cli.certify_settings(c["seed"], quick=c["quick"], no_core=c["no_core"],
                                                               no_time_limits=c["no_time_limits"]))
    params = systems.get("pendulum").params
    xi = params.ood["ood"]
    steps = list(_certified_steps(unit))
    t0 = time.perf_counter()
    meta = learn.meta_train(_settings("pendulum", unit.seed, True))
    meta_seconds = time.perf_counter() - t0
    path = cache / f"{unit.name}_meta.pt"
    meta.save(path)  # certified from the saved file, as train.adapt would load it
    curves = adaptation_curves(load(path), xi, steps, certifier, unit.seed)
    return {"curves": curves, "steps": steps, "meta_seconds": meta_seconds, "xi": dict(zip(params.names, xi.tolist())),
            "meta_checkpoint": path.name, "certifier": "certify.run --quick --no-margins --no-core --no-time-limits --seed 0"}


#: the sweep units and the plant each sweeps
SWEEPS = {"pendulum_sweep": "pendulum", "uav_sweep": "uav"}
#: training overrides of the sweep units (as train.experiments sweep-* --set takes them)
SWEEP_OVERRIDES = ("dlearning.kernels=fused",)


def _sweep_settings(unit: Unit):
    from train.difficulty import SweepSettings

    # --quick: k = 0, 1, 2 only (the evaluations, not the learning, dominate a quick sweep); the fused
    # kernels (train/fast.py, equal to autograd's up to rounding) as in results/difficulty's protocol runs
    return SweepSettings(system=SWEEPS[unit.system], quick=unit.quick, overrides=SWEEP_OVERRIDES,
                         **({"steps": (0, 1, 2)} if unit.quick else {}))


def run_sweep(unit: Unit, cache: pathlib.Path) -> dict:
    """One seed of a difficulty sweep: the rule (LQR alone, the same in every seed's unit) first, then
    every method at every level (``train.difficulty.sweep_seed``)."""
    from train import difficulty

    s = _sweep_settings(unit)
    rules = difficulty.rules(s)
    seed = difficulty.sweep_seed(unit.seed, s, {k: r["default"] for k, r in rules.items()})
    return {"rules": rules, "seed": seed, "meta_seconds": seed["meta_seconds"]}


def run_cost(unit: Unit, cache: pathlib.Path) -> dict:
    """Reptile vs MAML: peak memory and time of one meta-gradient on the pendulum vs K."""
    from train.cost import compare

    samples = 500 if unit.quick else 2000
    ks = (1, 2) if unit.quick else COST_K
    return {"samples": samples, "rows": [compare(K, "pendulum", samples) for K in ks]}


RUNNERS = {"pendulum": run_pendulum, "pendulum_roa": run_pendulum_roa, "pendulum_growth": run_growth, "car": run_adaptation,
           "uav": run_adaptation, "cost": run_cost, "pendulum_sweep": run_sweep, "uav_sweep": run_sweep,
           "pendulum_certified": run_certified}
#: units that read another unit's outputs, computed after it
NEEDS = {"pendulum_roa": "pendulum"}

