"""python -m reports.paper: rerun the paper's experiments and write one HTML report, ours beside the paper's.

Experiments (../shared/DESIGN.md section 2), one cached *unit* per system and seed:
  pendulum  Table II, OOD adaptation curves (Reptile / D-learning from scratch / transfer), and the
            RoA comparison: certificates of Reptile-adapted, D-learning and LQR on the OOD plant
  car       mean tracking error at -50% and +50% parameters vs adaptation iterations, LQR beside
  uav       success rate and settle time at 1.5x mass and inertia vs adaptation iterations (1..50),
            and the mass-shift robustness sweep
  cost      Reptile vs MAML: peak memory and time of one meta-gradient vs K (1, 2, 5, 10)
The ablation figure (D-learning vs Reptile across the three systems) is drawn from the same data.

Results are cached under OUT/cache, keyed by the unit and its settings, with the hash of every
source file of systems/, train/ and certify/ the unit ran: a rerun recomputes only the units whose
settings or code changed (--force recomputes all). Examples:
  python -m reports.paper --quick --out paper-quick       # a few minutes on 2 cores
  python -m reports.paper --system all --jobs 2 --out paper   # the full run (hours; stated up front)
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import datetime
import hashlib
import json
import math
import multiprocessing
import os
import pathlib
import statistics
import sys
import time
from typing import Any

from adaptcert.plumbing import (UsageError, add_common_arguments, add_jobs_argument, atomic_write, code_version, jobs,
                                make_parser, progress_printer, set_threads)

ROOT = pathlib.Path(__file__).resolve().parent.parent
FINGERPRINT_DIRS = ("systems", "train", "certify")
SYSTEMS = ("pendulum", "car", "uav")
#: measured seconds per unit at one torch thread on the 2-core project machine (for the ETA)
EXPECTED = {False: {"pendulum": 950, "pendulum_roa": 150, "pendulum_growth": 650, "car": 1300, "uav": 1700, "cost": 90},
            True: {"pendulum": 30, "pendulum_roa": 10, "pendulum_growth": 15, "car": 40, "uav": 45, "cost": 30}}
UAV_SHIFTS = (0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
UAV_SHIFT_ITERATIONS = 5
COST_K = (1, 2, 5, 10)
PENDULUM_ROA_ITERATIONS = 5

#: the paper's reported figures (LaTeX source, Table II and the text of section IV)
PAPER = {
    "table2": {"m2": {"x0": (2.0, 2.0), "dlearning": 115, "reptile": 58},
               "L2": {"x0": (-2.0, 2.0), "dlearning": 176, "reptile": 106},
               "b0.8": {"x0": (2.0, -2.0), "dlearning": 119, "reptile": 49}},
    "ood": "Reptile reaches stable performance after 5 adaptation iterations; D-learning cannot match it after 20.",
    "car": "Reptile-D-learning steadily lowers the tracking error; D-learning diverges to meter-level error (figure only, no numbers).",
    "uav": "Reptile within 10 steps reaches what system-specific D-learning reaches at about 50; transfer-and-finetune "
           "stays below after 50; D-learning keeps its performance for the first two rounds, then collapses to 0% success.",
    "cost": "Reptile needs at most 5 GB of GPU memory, MAML above 900 GB (their sizes, GPU).",
}


# ----------------------------------------------------------------------------- units


@dataclasses.dataclass(frozen=True)
class Unit:
    system: str  # pendulum | car | uav | cost
    seed: int | None
    quick: bool

    @property
    def name(self) -> str:
        return self.system if self.seed is None else f"{self.system}_s{self.seed}"


def _file_hash(rel: str) -> str | None:
    try:
        return hashlib.sha256((ROOT / rel).read_bytes()).hexdigest()[:16]
    except OSError:
        return None


def loaded_sources() -> dict[str, str]:
    """{path: hash} of every project module this process has imported (outside reports/): what a
    unit's result depends on, checked again before a cached result is reused."""
    out = {}
    for mod in list(sys.modules.values()):
        f = getattr(mod, "__file__", None)
        if not f:
            continue
        try:
            rel = pathlib.Path(f).resolve().relative_to(ROOT)
        except ValueError:
            continue
        if rel.parts[0] in FINGERPRINT_DIRS:
            out[str(rel)] = _file_hash(str(rel))
    return dict(sorted(out.items()))


def tree_sources(dirs: tuple[str, ...] = FINGERPRINT_DIRS) -> dict[str, str]:
    """{path: hash} of every source file of ``dirs`` (for units whose work runs in subprocesses)."""
    return {str(f.relative_to(ROOT)): _file_hash(str(f.relative_to(ROOT)))
            for d in dirs for f in sorted((ROOT / d).rglob("*.py"))}


def unit_key(unit: Unit) -> str:
    """Hash of the unit and its settings (the code it ran is checked separately, file by file)."""
    from train.settings import to_dict

    if unit.system == "cost":
        settings: Any = {"K": COST_K}
    elif unit.system == "pendulum_roa":
        settings = {"iterations": PENDULUM_ROA_ITERATIONS}
    elif unit.system == "pendulum_growth":
        settings = {"steps": GROWTH_STEPS, "train": to_dict(_settings("pendulum", unit.seed, unit.quick))}
    else:
        settings = to_dict(_settings(unit.system, unit.seed, unit.quick))
    blob = json.dumps({"unit": dataclasses.asdict(unit), "settings": settings}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _settings(system: str, seed: int, quick: bool):
    from train.settings import for_system
    from train.settings import quick as quick_preset

    st = for_system(system, seed=seed)
    return quick_preset(st) if quick else st


def _certify(ckpt, xi, quick: bool, seed: int, path: pathlib.Path) -> dict:
    """The RoA part of a certificate (Proposition 2 is in certify.run's reports, not in this table)."""
    import certify
    from certify.api import CertifySettings
    from certify.bab import BaBSettings
    from certify.roa import RoASettings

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


GROWTH_STEPS = (0, 1, 2, 5, 10)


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


def run_cost(unit: Unit, cache: pathlib.Path) -> dict:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from reptile_vs_maml import measure

    samples = 500 if unit.quick else 2000
    ks = (1, 2) if unit.quick else COST_K
    rows = []
    for K in ks:
        r, m = measure("reptile", K, "pendulum", samples), measure("maml", K, "pendulum", samples)
        rows.append({"K": K, "reptile": r, "maml": m, "memory_ratio": m["peak_mib"] / max(r["peak_mib"], 1e-3),
                     "time_ratio": m["seconds"] / r["seconds"]})
    return {"samples": samples, "rows": rows}


RUNNERS = {"pendulum": run_pendulum, "pendulum_roa": run_pendulum_roa, "pendulum_growth": run_growth, "car": run_adaptation,
           "uav": run_adaptation, "cost": run_cost}
#: units that read another unit's outputs, computed after it
NEEDS = {"pendulum_roa": "pendulum"}


def _work(unit: Unit, cache: str, key: str, upstream: str | None) -> tuple[str, float]:
    """Worker: compute one unit and write its cache entry atomically; returns (name, seconds)."""
    set_threads()  # --threads, passed on by the parent (default 1)
    before = tree_sources((*FINGERPRINT_DIRS, "benchmarks"))  # the code as this process imports it (one fresh process per unit)
    t0 = time.perf_counter()
    result = RUNNERS[unit.system](unit, pathlib.Path(cache))
    seconds = time.perf_counter() - t0
    after = tree_sources((*FINGERPRINT_DIRS, "benchmarks"))
    # the cost unit's subprocesses use systems/ and train/ (and benchmarks/reptile_vs_maml.py)
    used = {**tree_sources(("systems", "train")), "benchmarks/reptile_vs_maml.py": None} if unit.system == "cost" else loaded_sources()
    # a file edited while the unit ran gets no hash, so the entry is never reused
    sources = {f: (before.get(f) if before.get(f) == after.get(f) else None) for f in used}
    entry = {"unit": dataclasses.asdict(unit), "key": key, "upstream": upstream, "sources": sources, "seconds": seconds,
             "result": result, "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
    atomic_write(pathlib.Path(cache) / f"{unit.name}.json",
                 lambda tmp: pathlib.Path(tmp).write_text(json.dumps(entry, indent=1, default=str)))
    return unit.name, seconds


def _upstream(unit: Unit) -> Unit | None:
    return Unit(NEEDS[unit.system], unit.seed, unit.quick) if unit.system in NEEDS else None


def load_entry(cache: pathlib.Path, unit: Unit) -> dict | None:
    """The cached entry if its settings, the code it ran (file by file) and its upstream unit are unchanged."""
    try:
        entry = json.loads((cache / f"{unit.name}.json").read_text())
    except (OSError, ValueError):
        return None
    if entry.get("key") != unit_key(unit):
        return None
    if any(h is None or _file_hash(f) != h for f, h in entry.get("sources", {}).items()):
        return None
    up = _upstream(unit)
    if up is not None:
        up_entry = load_entry(cache, up)
        if up_entry is None or up_entry.get("finished") != entry.get("upstream"):
            return None
    return entry


def run_units(units: list[Unit], cache: pathlib.Path, jobs: int, force: bool, log) -> dict[str, dict]:
    todo = [u for u in units if force or load_entry(cache, u) is None]
    # a unit whose upstream is recomputed is recomputed too
    names = {u.name for u in todo}
    todo += [u for u in units if u not in todo and _upstream(u) is not None and _upstream(u).name in names]
    cached = len(units) - len(todo)
    est = sum(EXPECTED[u.quick][u.system] for u in todo)
    log(f"{len(units)} units: {cached} cached, {len(todo)} to compute; expected about {est / max(1, min(jobs, len(todo) or 1)) / 60:.0f} min "
        f"with {jobs} job(s) ({est / 60:.0f} min of one core)")
    if not todo:
        return {u.name: load_entry(cache, u) for u in units}
    t0 = time.perf_counter()
    left = est
    ctx = multiprocessing.get_context("spawn")
    waiting = [u for u in todo if _upstream(u) is not None and _upstream(u) in todo]
    ready = [u for u in todo if u not in waiting]
    done = 0
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1) as pool:
        def submit(u: Unit):
            up = _upstream(u)
            up_stamp = None if up is None else json.loads((cache / f"{up.name}.json").read_text())["finished"]
            return pool.submit(_work, u, str(cache), unit_key(u), up_stamp)

        futures = {submit(u): u for u in ready}
        while futures:
            fut = next(cf.as_completed(futures))
            u = futures.pop(fut)
            name, seconds = fut.result()
            done += 1
            left -= EXPECTED[u.quick][u.system]
            log(f"[{(time.perf_counter() - t0) / 60:5.1f} min] {name} done in {seconds:.0f} s ({done}/{len(todo)}); "
                f"about {max(left, 0) / max(1, min(jobs, len(todo) - done or 1)) / 60:.0f} min left")
            for w in [w for w in waiting if _upstream(w) == u]:
                waiting.remove(w)
                futures[submit(w)] = w
    return {u.name: load_entry(cache, u) for u in units}


# ----------------------------------------------------------------------------- statistics


def finite(values) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def mean_sd(values) -> tuple[float | None, float | None, int]:
    """(mean, sample sd, number of non-finite / missing values) over the finite ones."""
    vals = list(values)
    f = finite(vals)
    bad = len(vals) - len(f)
    if not f:
        return None, None, bad
    return statistics.mean(f), (statistics.stdev(f) if len(f) > 1 else 0.0), bad


def ms_html(values, digits: int = 3, bad_word: str = "diverged") -> str:
    from reports.html import fmt

    values = list(values)
    m, s, bad = mean_sd(values)
    if m is None:
        return f"{bad_word} ({bad}/{bad})" if bad else "–"
    text = f"{fmt(m, digits)} ± {fmt(s, 2)}" if len(finite(values)) > 1 else fmt(m, digits)
    return text + (f" <span class='small'>({bad} {bad_word})</span>" if bad else "")


def _at(d: dict, k: int):
    return d.get(k, d.get(str(k)))


# ----------------------------------------------------------------------------- report


def _sorted_steps(d: dict) -> list[int]:
    return sorted(int(k) for k in d)


def section_pendulum(entries: list[dict], roa_entries: list[dict], plt, cache: pathlib.Path | None = None) -> str:
    from reports.html import esc, figure_png, num, table

    res = [e["result"] for e in entries]
    seeds = [e["unit"]["seed"] for e in entries]
    out = [(f"<h2>Inverted pendulum</h2><p class='small'>Seeds {esc(seeds)}; mean ± sample standard deviation; "
           "n.c. = runs that never reached |x| ≤ 0.3 in the horizon (counted apart, never averaged in).</p>")]
    import systems

    sysm = systems.get("pendulum")
    x0s = sysm.initial_states.tolist()
    rows = []
    for name, paper in PAPER["table2"].items():
        i = [tuple(x) for x in x0s].index(paper["x0"])
        cells = [esc(name), esc(paper["x0"])]
        for m in ("lqr_nominal", "lqr_true", "dlearning", "reptile"):
            vals = [r["table2"]["rows"][name][m][i] for r in res]
            cells.append(ms_html(vals, bad_word="n.c."))
        dl = mean_sd([r["table2"]["rows"][name]["dlearning"][i] for r in res])[0]
        rp = mean_sd([r["table2"]["rows"][name]["reptile"][i] for r in res])[0]
        cells += [num(paper["dlearning"]), num(paper["reptile"]), num(rp / dl if dl and rp else None, digits=2),
                  num(paper["reptile"] / paper["dlearning"], digits=2)]
        rows.append(cells)
    k = res[0]["table2"]["adapt_iterations"]
    out.append(f"<h3>Table II: convergence steps to |x| ≤ 0.3 after K' = {k} D-learning iterations on the task</h3>")
    out.append(table(["config", "x0", "LQR (nominal)", "LQR (true xi)", "D-learning", "Reptile", "paper D-learning",
                      "paper Reptile", "ours Reptile/D", "paper Reptile/D"], rows, [False, False] + [True] * 8))
    full = []
    for name in res[0]["table2"]["rows"]:
        for i, x0 in enumerate(x0s):
            full.append([esc(name), esc(tuple(x0))] + [ms_html([r["table2"]["rows"][name][m][i] for r in res], bad_word="n.c.")
                                                        for m in ("lqr_nominal", "lqr_true", "dlearning", "reptile_meta_init", "reptile")])
    out.append("<details><summary>Every configuration from every initial state</summary>"
               + table(["config", "x0", "LQR (nominal)", "LQR (true xi)", "D-learning", "Reptile meta-init", "Reptile"], full,
                       [False, False] + [True] * 5) + "</details>")
    # OOD adaptation curves
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    steps = _sorted_steps(res[0]["ood"]["reptile"]["success"])
    rows = []
    for m, label in (("reptile", "Reptile init"), ("dlearning", "D-learning from scratch"), ("transfer", "transfer-and-finetune")):
        ms = [mean_sd([_at(r["ood"][m]["success"], k) for r in res]) for k in steps]
        ax.errorbar(steps, [100 * (a or 0) for a, _, _ in ms], yerr=[100 * (b or 0) for _, b, _ in ms], marker="o", capsize=3, label=label)
        rows.append([esc(label)] + [ms_html([_at(r["ood"][m]["success"], k) for r in res]) for k in steps])
    for m, style in (("lqr_nominal", ":"), ("lqr_true", "--")):
        ax.axhline(100 * statistics.mean(r["ood"][m] for r in res), ls=style, color="gray", label=f"LQR ({m[4:]})")
    ax.set_xscale("symlog", linthresh=1)
    ax.set_xlabel("adaptation iterations")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=8)
    grid = res[0]["ood"]["grid"]
    out.append(f"<h3>OOD plant (m, L, b) = (3, 1, 1): success over a {grid}×{grid} grid of |θ|, |θ̇| ≤ 2</h3>")
    out.append(figure_png(fig, f"Success rate vs adaptation iterations, mean ± sd over {len(res)} seeds. Paper: {PAPER['ood']}", "pendulum-ood"))
    out.append(table(["method"] + [str(k) for k in steps], rows, [False] + [True] * len(steps)))
    # RoA comparison
    if not roa_entries:
        return "\n".join(out)
    res = [e["result"] for e in roa_entries]
    out.append(f"<h3>Region of attraction on the OOD plant (after {res[0]['iterations']} iterations for the learned methods)</h3>")
    rows = []
    for m, label in (("reptile", "Reptile adapted"), ("dlearning", "D-learning"), ("lqr", "LQR (true xi)")):
        certs = [r["roa"][m]["certificate"]["figures"] for r in res]
        rho = [c["roa.rho"]["value"] for c in certs]
        ev = sorted({c["roa.rho"]["evidence"] for c in certs})
        ratio = [c["roa.rho"]["value"] / c["roa.rho_upper"]["value"] if c["roa.rho"]["value"] and c["roa.rho_upper"]["value"] else None for c in certs]
        rows.append([esc(label), ms_html(rho, 4, "none"), esc(", ".join(ev)), ms_html(ratio, 3, "none"),
                     ms_html([c["roa.volume_fraction"]["value"] for c in certs]),
                     ms_html([c["roa.empirical_fraction"]["value"] for c in certs]),
                     ms_html([r["roa"][m]["certificate"]["identity"]["wall_time"] for r in res])])
    out.append(table(["method", "certified rho", "evidence", "rho / upper rho", "certified volume fraction (sampled)",
                      "empirical RoA fraction (sampled)", "certify wall time (s)"], rows, [False, True, False, True, True, True, True]))
    from reports.compare import level_overlay

    if cache is not None:
        methods = ("reptile", "dlearning", "lqr")
        docs = [res[0]["roa"][m]["certificate"] for m in methods]
        out.append(level_overlay(docs, [f"{m} (seed {roa_entries[0]['unit']['seed']})" for m in methods], plt, [cache] * 3))
    out.append("<p class='small'>The paper compares RoA pictures without numbers. Volume fractions are of the state box "
               "[-π, π] × [-8, 8] (Monte Carlo with a Clopper–Pearson interval in each certificate).</p>")
    return "\n".join(out)


def section_adaptation(system: str, entries: list[dict], plt) -> str:
    from reports.html import esc, figure_png, table

    res = [e["result"] for e in entries]
    key = "tracking_error" if system == "car" else "success_rate"
    label_y = "mean tracking error (m)" if system == "car" else "success rate (%)"
    scale = 1.0 if system == "car" else 100.0
    title = "Single-track car" if system == "car" else "Crazyflie UAV"
    out = [(f"<h2>{title}</h2><p class='small'>Seeds {esc([e['unit']['seed'] for e in entries])}; mean ± sample sd; "
           f"64 evaluation states (seed 1234, half the box). Paper: {esc(PAPER[system])}</p>")]
    for cfg in res[0]["configs"]:
        runs = [r["configs"][cfg] for r in res]
        steps = _sorted_steps(runs[0]["reptile"]["figures"])
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        rows = []
        for m, lab in (("reptile", "Reptile init"), ("dlearning", "D-learning from scratch"), ("transfer", "transfer-and-finetune")):
            vals = [[_at(r[m]["figures"], k)[key] for r in runs] for k in steps]
            ms = [mean_sd(v) for v in vals]
            xs = [k for k, (a, _, _) in zip(steps, ms) if a is not None]
            ax.errorbar(xs, [scale * a for a, _, _ in ms if a is not None], yerr=[scale * b for a, b, _ in ms if a is not None],
                        marker="o", capsize=3, label=lab)
            rows.append([esc(lab)] + [ms_html(v) for v in vals])
        for base in ("lqr_nominal", "lqr_true", "lqr_scheduled"):
            if base in runs[0]:
                v = mean_sd([r[base][key] for r in runs])[0]
                if v is not None:
                    ax.axhline(scale * v, ls="--" if base != "lqr_nominal" else ":", color="gray" if base != "lqr_scheduled" else "k", label=base.replace("_", " "))
                rows.append([esc(base.replace("_", " "))] + [ms_html([r[base][key] for r in runs])] * len(steps))
        ax.set_xscale("symlog", linthresh=1)
        ax.set_xlim(-0.5, 1.5 * max(steps))
        ax.set_xlabel("adaptation iterations")
        ax.set_ylabel(label_y)
        if system == "car":
            ax.set_yscale("log")
        else:
            ax.set_ylim(-5, 105)
        ax.legend(fontsize=8)
        out.append(f"<h3>{esc(cfg)}</h3>")
        out.append(figure_png(fig, f"{label_y} vs adaptation iterations ({cfg}); non-finite runs are left out of the mean "
                                   "and counted in the table.", f"{system}-{cfg}"))
        out.append(table(["method"] + [str(k) for k in steps], rows, [False] + [True] * len(steps)))
        if system == "uav":
            srows = []
            fig, ax = plt.subplots(figsize=(6.4, 3.6))
            for m in ("reptile", "dlearning", "transfer"):
                vals = [[_at(r[m]["figures"], k)["mean_settle_steps"] for r in runs] for k in steps]
                srows.append([esc(m)] + [ms_html(v, 3, "none settled") for v in vals])
                pts = [(k, a, b) for k, (a, b, _) in ((k, mean_sd(v)) for k, v in zip(steps, vals)) if a is not None]
                ax.errorbar([p[0] for p in pts], [p[1] for p in pts], yerr=[p[2] for p in pts], marker="o", capsize=3, label=m)
            for base in ("lqr_nominal", "lqr_scheduled"):
                v = mean_sd([r[base]["mean_settle_steps"] for r in runs if base in r])[0]
                if v is not None:
                    ax.axhline(v, ls=":" if base == "lqr_nominal" else "--", color="gray" if base == "lqr_nominal" else "k",
                               label=base.replace("_", " "))
            ax.set_xscale("symlog", linthresh=1)
            ax.set_xlim(-0.5, 1.5 * max(steps))
            ax.set_xlabel("adaptation iterations")
            ax.set_ylabel("mean settle step (0.01 s)")
            ax.legend(fontsize=8)
            out.append(figure_png(fig, f"convergence time of the successful runs vs adaptation iterations ({cfg}); lower is faster.",
                                  f"{system}-{cfg}-settle"))
            out.append("<p>Mean settle step (convergence time, steps of 0.01 s) of the successful runs:</p>"
                       + table(["method"] + [str(k) for k in steps], srows, [False] + [True] * len(steps)))
    if system == "uav" and "shift" in res[0]:
        rows_by = [r["shift"]["rows"] for r in res]
        shifts = [row["shift"] for row in rows_by[0]]
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        trows = []
        for m in ("lqr_nominal", "lqr_scheduled", "reptile_meta_init", "reptile_adapted"):
            vals = [[rb[i][m]["success_rate"] for rb in rows_by] for i in range(len(shifts))]
            ax.plot(shifts, [100 * (mean_sd(v)[0] or 0) for v in vals], marker="o", label=m.replace("_", " "))
            trows.append([esc(m.replace("_", " "))] + [ms_html(v) for v in vals])
        ax.set_xlabel("factor on mass and inertia")
        ax.set_ylabel("success rate (%)")
        ax.axvspan(0.5, 1.5, color="0.93", zorder=0, label="training range")
        ax.legend(fontsize=8)
        it = res[0]["shift"]["iterations"]
        out.append("<h3>Mass-shift robustness</h3>")
        out.append(figure_png(fig, f"Success rate vs the factor on mass and inertia; Reptile adapted = {it} adaptation iterations at that factor.", "uav-shift"))
        out.append(table(["method"] + [f"{s:g}x" for s in shifts], trows, [False] + [True] * len(shifts)))
    return "\n".join(out)


def section_growth(entry: dict, cache: pathlib.Path, plt) -> str:
    from reports.compare import level_overlay
    from reports.html import esc, figure_png, num, table

    rows = entry["result"]["rows"]
    figs = [r["certificate"]["figures"] for r in rows]
    ks = [r["k"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.0, 3.4))
    vol = [f["roa.volume_fraction"]["value"] for f in figs]
    emp = [f["roa.empirical_fraction"]["value"] for f in figs]
    ax.plot(ks, vol, marker="o", label="certified (V ≤ ρ, verified ρ)")
    ax.plot(ks, emp, marker="s", ls="--", label="empirical RoA (simulation)")
    ax.set_xlabel("adaptation iterations on the OOD plant")
    ax.set_ylabel("fraction of the state box")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    trows = [[num(k), num(f["roa.rho"]["value"]), esc(f["roa.rho"]["evidence"]), num(f["roa.volume_fraction"]["value"]),
              num(f["roa.empirical_fraction"]["value"]), num(r["certificate"]["identity"]["wall_time"], digits=3)]
             for k, f, r in zip(ks, figs, rows)]
    out = ["<h3>The certified region of attraction as it grows with adaptation (Reptile, seed "
           f"{entry['unit']['seed']}, OOD pendulum)</h3>",
           figure_png(fig, "Certified and empirical RoA fractions of the state box after k adaptation iterations from the "
                           "meta-initialisation (k = 0: the meta-init at the task's trim). Not a figure of the paper.", "roa-growth"),
           table(["k", "certified ρ", "evidence", "certified volume fraction", "empirical fraction", "certify (s)"], trows,
                 [True, True, False, True, True, True])]
    out.append(level_overlay([r["certificate"] for r in rows], [f"k = {k}" for k in ks], plt, [cache] * len(rows)))
    return "\n".join(out)


def section_ablation(by_system: dict[str, list[dict]], plt) -> str:
    from reports.html import figure_png

    panels = [s for s in SYSTEMS if by_system.get(s)]
    if not panels:
        return ""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, s in zip(axes[0], panels):
        res = [e["result"] for e in by_system[s]]
        for m, lab in (("reptile", "Reptile"), ("dlearning", "D-learning")):
            if s == "pendulum":
                curves = [r["ood"][m]["success"] for r in res]
                ylab, scale = "success rate (%)", 100
                get = lambda c, k: c.get(k, c.get(str(k)))
            else:
                cfg = next(iter(res[0]["configs"]))
                curves = [r["configs"][cfg][m]["figures"] for r in res]
                key = "tracking_error" if s == "car" else "success_rate"
                ylab, scale = ("tracking error (m)", 1) if s == "car" else ("success rate (%)", 100)
                get = lambda c, k, key=key: (c.get(k) or c.get(str(k)))[key]
            steps = _sorted_steps(curves[0])
            ys = [mean_sd([get(c, k) for c in curves])[0] for k in steps]
            ax.plot([k for k, y in zip(steps, ys) if y is not None], [scale * y for y in ys if y is not None], marker="o", label=lab)
        ax.set_xscale("symlog", linthresh=1)
        ax.set_title(s)
        ax.set_xlabel("adaptation iterations")
        ax.set_ylabel(ylab)
        if s == "car":
            ax.set_yscale("log")
        ax.legend(fontsize=8)
    return ("<h2>Ablation: Reptile initialisation vs plain D-learning</h2>"
            + figure_png(fig, "Same networks, same D-learning settings and budget; the only difference is the initialisation "
                              "(Reptile meta-init vs fresh networks). Means over seeds.", "ablation"))


def section_cost(entry: dict) -> str:
    from reports.html import esc, num, table

    res = entry["result"]
    rows = [[num(r["K"]), num(r["reptile"]["peak_mib"]), num(r["maml"]["peak_mib"]), num(r["memory_ratio"], digits=3),
             num(r["reptile"]["seconds"]), num(r["maml"]["seconds"]), num(r["time_ratio"], digits=3)] for r in res["rows"]]
    return ("<h2>Reptile vs MAML: cost of one meta-gradient</h2>"
            f"<p class='small'>Pendulum, {res['samples']} samples per batch, one task, CPU; peak memory = growth of the "
            f"process's peak resident set during the meta-gradient. Paper: {esc(PAPER['cost'])}</p>"
            + table(["K", "Reptile peak (MiB)", "MAML peak (MiB)", "MAML/Reptile memory", "Reptile (s)", "MAML (s)", "MAML/Reptile time"],
                    rows, [True] * 7))


def render(entries: dict[str, dict], args_line: str, wall: float, out: pathlib.Path) -> pathlib.Path:
    from reports.html import esc, page, pyplot, table, write

    plt = pyplot()
    by_system: dict[str, list[dict]] = {}
    for e in entries.values():
        by_system.setdefault(e["unit"]["system"], []).append(e)
    for v in by_system.values():
        v.sort(key=lambda e: e["unit"]["seed"] if e["unit"]["seed"] is not None else -1)
    quick = any(e["unit"]["quick"] for e in entries.values())

    body = [f"<h1>adaptcert: the paper's experiments{' (quick: figures are meaningless)' if quick else ''}</h1>",
            (f"<p>Command: <code>{esc(args_line)}</code><br>Code version {esc(code_version())}; written "
            f"{esc(datetime.datetime.now(datetime.UTC).isoformat(timespec='seconds'))}; this run's wall time "
            f"{wall / 60:.1f} min (cached units cost nothing). Machine: {os.cpu_count()} CPU cores, one torch thread per unit.</p>")]
    trows = [[esc(name), esc(e["unit"]["seed"]), f"{e['seconds']:.0f}",
              f"{e['result'].get('meta_seconds', e['result'].get('table2', {}).get('meta_seconds', float('nan'))):.0f}"
              if e["unit"]["system"] != "cost" else "–", esc(e["finished"])] for name, e in sorted(entries.items())]
    body.append("<details><summary>Units, wall times and settings</summary>"
                + table(["unit", "seed", "wall time (s)", "meta-training (s)", "finished"], trows, [False, False, True, True, False])
                + "<p class='small'>Settings: the defaults of <code>train.settings.for_system</code> (see each checkpoint's record); "
                "certificates: RoA settings of <code>certify.run</code> without Proposition 2.</p></details>")
    if by_system.get("pendulum"):
        body.append(section_pendulum(by_system["pendulum"], by_system.get("pendulum_roa", []), plt, out / "cache"))
    if by_system.get("pendulum_growth"):
        body.append(section_growth(by_system["pendulum_growth"][0], out / "cache", plt))
    for s in ("car", "uav"):
        if by_system.get(s):
            body.append(section_adaptation(s, by_system[s], plt))
    body.append(section_ablation(by_system, plt))
    if by_system.get("cost"):
        body.append(section_cost(by_system["cost"][0]))
    return write(out / "report.html", page("adaptcert: paper experiments", "\n".join(body)))


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m reports.paper", __doc__)
    p.add_argument("--system", choices=(*SYSTEMS, "all"), default="all", help="which experiments (default all, with the cost table)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds (default 0 1 2)")
    p.add_argument("--quick", action="store_true", help="tiny sizes, one seed: minutes; the figures are meaningless")
    add_jobs_argument(p)
    p.add_argument("--force", action="store_true", help="recompute even the cached units")
    p.add_argument("--render-only", action="store_true", help="write the report from whatever is cached; compute nothing")
    p.add_argument("--units", nargs="+", metavar="NAME", help="only these units (e.g. pendulum_s0 car_s1); the report shows the cached rest")
    p.add_argument("--out", required=True, help="output folder (report.html and cache/)")
    add_common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    argv_line = "python -m reports.paper " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        args.jobs = jobs(args.jobs)
        set_threads(args.threads, children=True)  # the units' worker processes read it
        out = pathlib.Path(args.out)
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out must be a folder: {out} is a file")
        if not out.parent.exists():
            raise UsageError(f"folder does not exist: {out.parent}")
        cache = out / "cache"
        cache.mkdir(parents=True, exist_ok=True)
        if not os.access(cache, os.W_OK):
            raise UsageError(f"cannot write to {cache}")
        seeds = [args.seeds[0]] if args.quick and args.seeds == [0, 1, 2] else args.seeds
        systems_ = SYSTEMS if args.system == "all" else (args.system,)
        units = [Unit(s, seed, args.quick) for s in systems_ for seed in seeds]
        units += [Unit("pendulum_roa", seed, args.quick) for seed in seeds if "pendulum" in systems_]
        if "pendulum" in systems_:
            units.append(Unit("pendulum_growth", seeds[0], args.quick))
        if args.system == "all":
            units.append(Unit("cost", None, args.quick))
        if args.units:
            unknown = sorted(set(args.units) - {u.name for u in units})
            if unknown:
                raise UsageError(f"unknown unit(s) {', '.join(unknown)}; this run has {', '.join(u.name for u in units)}")
            units = [u for u in units if u.name in args.units]

        log = progress_printer(not args.no_progress)

        t0 = time.perf_counter()
        if args.render_only:
            entries = {u.name: load_entry(cache, u) for u in units}
            missing = [n for n, e in entries.items() if e is None]
            if len(missing) == len(units):
                raise UsageError(f"nothing cached in {cache} for these units and this code version")
            if missing:
                log(f"not cached (left out): {', '.join(missing)}")
        else:
            entries = run_units(units, cache, args.jobs, args.force, log)
        entries = {k: v for k, v in entries.items() if v is not None}
        path = render(entries, argv_line, time.perf_counter() - t0, out)
        print(f"wrote {path}")
        return 0
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted (finished units are cached; rerun to continue)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
