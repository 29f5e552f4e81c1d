"""python -m train.experiments: the pendulum learning experiments of the paper, per seed.

  table2  Table II: convergence steps (to |x| <= 0.3) of LQR, D-learning from scratch and
          Reptile-D-learning (meta-init adapted) on the in-range plants from the paper's initial
          states, after the same number K' of D-learning iterations on the test task.
  ood     OOD plant (m, L, b) = (3, 1, 1): success rate over a grid of initial states in
          |theta|, |theta_dot| <= 2 after 1, 2, 5, 10, 20 adaptation iterations, for Reptile
          initialisation, D-learning from scratch and transfer-and-finetune (D-learning on the
          nominal plant, then fine-tuned).
  sweep-pendulum, sweep-uav
          difficulty sweeps (``train.difficulty``): success and steps of every method at k = 0, 1,
          2, 5, 10 adaptation iterations against the torque limit and the OOD mass (pendulum), the
          mass/inertia factor and the box of initial states (UAV); the default level by a rule
          computed from LQR alone first. ``--levels AXIS=V,V,...`` replaces an axis's levels,
          ``--meta-iterations N`` Reptile's meta-iterations, ``--set KEY=VALUE`` a training setting;
          beside the JSON a summary ``*_summary.txt``.
Results go to a JSON file (one entry per seed) and a summary (mean and spread over seeds) is printed.
Each seed runs in a fresh worker process, --jobs N at a time (--executor ray: on Ray, a local cluster or
--address HOST:PORT); a seed that fails is reported, the others finish (exit status 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import statistics
import sys
import time

import systems
from train import difficulty, learn, lqr, metrics
from adaptcert import executors
from adaptcert.plumbing import (UsageError, add_common_arguments, add_jobs_argument, atomic_write, check_number, check_output, jobs,
                                make_parser, progress_printer, run_main, set_threads)
from train.settings import TrainSettings

CHECKPOINTS_AT = (1, 2, 5, 10, 20)


def _steps(sysm, policy, xi) -> list[int | None]:
    return metrics.evaluate(sysm, policy, xi, sysm.initial_states).steps[0.3]


def _settings(seed: int, quick: bool) -> TrainSettings:
    from train.settings import quick as quick_preset

    s = TrainSettings(system="pendulum", seed=seed)
    return quick_preset(s) if quick else s


def table2(seed: int, adapt_iterations: int = 5, quick: bool = False, meta=None) -> dict:
    """Table II rows for one seed (see module docstring)."""
    sysm = systems.get("pendulum")
    settings = _settings(seed, quick)
    t0 = time.perf_counter()
    meta = meta or learn.meta_train(settings)
    meta_seconds = time.perf_counter() - t0
    rows = {}
    for name, xi in sysm.params.in_range.items():
        pi_nom, _ = lqr.controller(sysm, xi)
        pi_true, _ = lqr.controller(sysm, xi, design_xi=xi)
        dl = learn.dlearning(dataclasses.replace(settings, xi=dict(zip(sysm.params.names, xi.tolist())), iterations=adapt_iterations))
        rep = learn.adapt(meta, xi, adapt_iterations, seed=seed)
        rows[name] = {
            "xi": xi.tolist(),
            "lqr_nominal": _steps(sysm, pi_nom, xi),
            "lqr_true": _steps(sysm, pi_true, xi),
            "dlearning": _steps(sysm, dl.pi, xi),
            "reptile_meta_init": _steps(sysm, meta.pi, xi),
            "reptile": _steps(sysm, rep.pi, xi),
        }
    return {"seed": seed, "adapt_iterations": adapt_iterations, "meta_seconds": meta_seconds, "rows": rows}


def ood(seed: int, quick: bool = False, meta=None, grid: int = 11) -> dict:
    """OOD adaptation curves for one seed (see module docstring)."""
    sysm = systems.get("pendulum")
    settings = _settings(seed, quick)
    xi = sysm.params.ood["ood"]
    x0 = metrics.grid_states(sysm, [2.0, 2.0], grid)
    meta = meta or learn.meta_train(settings)
    nominal = learn.dlearning(dataclasses.replace(settings, iterations=max(CHECKPOINTS_AT)))
    scratch = learn.dlearning(dataclasses.replace(settings, xi=dict(zip(sysm.params.names, xi.tolist())), iterations=0))

    def curve(start) -> dict[int, float]:
        out: dict[int, float] = {0: metrics.evaluate(sysm, start.pi, xi, x0).success_rate}
        times: list[float] = []

        def record(state, rec):
            times.append(rec["seconds"])
            if state.done in CHECKPOINTS_AT:
                fam, _ = learn.family_of(start)
                pi = fam.module("pi", state.theta["pi"], sysm.u_eq(xi))
                out[state.done] = metrics.evaluate(sysm, pi, xi, x0).success_rate

        learn.adapt(start, xi, max(CHECKPOINTS_AT), seed=seed, on_unit=record)
        return {"success": out, "seconds_per_iteration": statistics.mean(times)}

    pi_lqr, _ = lqr.controller(sysm, xi)
    pi_true, _ = lqr.controller(sysm, xi, design_xi=xi)
    return {
        "seed": seed,
        "grid": grid,
        "lqr_nominal": metrics.evaluate(sysm, pi_lqr, xi, x0).success_rate,
        "lqr_true": metrics.evaluate(sysm, pi_true, xi, x0).success_rate,
        "reptile": curve(meta),
        "dlearning": curve(scratch),
        "transfer": curve(nominal),
    }


def adaptation(system: str, xi_key: str, seed: int, quick: bool = False, meta=None, steps=None) -> dict:
    """Car / UAV: the evaluation figures (metrics.summary on metrics.evaluation_states) after k
    adaptation iterations on the test task, for Reptile initialisation, D-learning from scratch
    and transfer-and-finetune, beside LQR designed at nominal and at the true xi."""
    from train.settings import for_system, quick as quick_preset

    sysm = systems.get(system)
    xi = sysm.params.ood[xi_key]
    steps = steps or sysm.adapt_steps
    settings = for_system(system, seed=seed)
    settings = quick_preset(settings) if quick else settings
    x0 = metrics.evaluation_states(sysm)
    t0 = time.perf_counter()
    meta = meta or learn.meta_train(settings)
    meta_seconds = time.perf_counter() - t0
    nominal = learn.dlearning(dataclasses.replace(settings, iterations=max(steps)))
    scratch = learn.dlearning(dataclasses.replace(settings, xi=dict(zip(sysm.params.names, xi.tolist())), iterations=0))

    def curve(start) -> dict:
        fam, _ = learn.family_of(start)
        pi0 = fam.module("pi", learn.theta_of(fam, start)["pi"], sysm.u_eq(xi))  # the task's trim, as for every k
        out = {0: metrics.summary(metrics.evaluate(sysm, pi0, xi, x0))}
        secs = []

        def record(state, rec):
            secs.append(rec["seconds"])
            if state.done in steps:
                pi = fam.module("pi", state.theta["pi"], sysm.u_eq(xi))
                out[state.done] = metrics.summary(metrics.evaluate(sysm, pi, xi, x0))

        learn.adapt(start, xi, max(steps), seed=seed, on_unit=record)
        return {"figures": out, "seconds_per_iteration": statistics.mean(secs)}

    pi_nom, _ = lqr.controller(sysm, xi)
    pi_true, _ = lqr.controller(sysm, xi, design_xi=xi)
    res = {"system": system, "xi": xi_key, "seed": seed, "meta_seconds": meta_seconds,
           "lqr_nominal": metrics.summary(metrics.evaluate(sysm, pi_nom, xi, x0)),
           "lqr_true": metrics.summary(metrics.evaluate(sysm, pi_true, xi, x0)),
           "reptile": curve(meta), "dlearning": curve(scratch), "transfer": curve(nominal)}
    if system == "uav":
        sched = lqr.GainScheduledLQR(sysm, m=float(xi[0]))
        res["lqr_scheduled"] = metrics.summary(metrics.evaluate(sysm, sched, xi, x0))
    return res


def summarise_adaptation(results: list[dict]) -> str:
    r0 = results[0]
    key = systems.get(r0["system"]).metric
    lines = [f"{r0['system']} {r0['xi']}: {key} (mean +- sd over {len(results)} seeds); mean settle steps in brackets"]
    for base in ("lqr_nominal", "lqr_true", "lqr_scheduled"):
        if base in r0:
            lines.append(f"  {base:<14} {_mean_sd([r[base][key] for r in results])}")
    steps = sorted(int(k) for k in r0["reptile"]["figures"])
    lines.append("  iterations " + "  ".join(f"{m:>22}" for m in ("reptile", "dlearning", "transfer")))
    for k in steps:
        cells = []
        for m in ("reptile", "dlearning", "transfer"):
            figs = [r[m]["figures"].get(k, r[m]["figures"].get(str(k))) for r in results]
            settle = [f["mean_settle_steps"] for f in figs if f["mean_settle_steps"] is not None]
            cells.append(f"{_mean_sd([f[key] for f in figs]) + (f' [{statistics.mean(settle):.0f}]' if settle else ''):>22}")
        lines.append(f"  {k:>10} " + "  ".join(cells))
    return "\n".join(lines)


def _mean_sd(values: list) -> str:
    """mean +- sample sd of the finite values; non-finite ones (diverged runs) are counted apart."""
    if not values:
        return "n/a"
    finite = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    bad = len(values) - len(finite)
    tail = f" ({bad} diverged)" if bad else ""
    if not finite:
        return "diverged" if bad else "n/a"
    if len(finite) == 1:
        return f"{finite[0]:.3g}{tail}"
    return f"{statistics.mean(finite):.3g} +- {statistics.stdev(finite):.2g}{tail}"


def summarise_table2(results: list[dict]) -> str:
    lines = ["config  x0        " + "  ".join(f"{m:>18}" for m in ("lqr_nominal", "lqr_true", "dlearning", "reptile"))]
    sysm = systems.get("pendulum")
    for name in results[0]["rows"]:
        for i, x0 in enumerate(sysm.initial_states.tolist()):
            cells = []
            for m in ("lqr_nominal", "lqr_true", "dlearning", "reptile"):
                vals = [r["rows"][name][m][i] for r in results]
                conv = [v for v in vals if v is not None]
                cell = _mean_sd([float(v) for v in conv])
                if len(conv) < len(vals):
                    cell += f" ({len(vals) - len(conv)} n.c.)"
                cells.append(f"{cell:>18}")
            lines.append(f"{name:<7} {str(tuple(x0)):<9} " + "  ".join(cells))
    return "\n".join(lines)


def summarise_ood(results: list[dict]) -> str:
    lines = [f"OOD success rate (grid {results[0]['grid']}^2), LQR nominal {_mean_sd([r['lqr_nominal'] for r in results])}, LQR true {_mean_sd([r['lqr_true'] for r in results])}"]
    lines.append("iterations " + "  ".join(f"{m:>16}" for m in ("reptile", "dlearning", "transfer")))
    for k in (0, *CHECKPOINTS_AT):
        cells = [f"{_mean_sd([r[m]['success'][k] if k in r[m]['success'] else r[m]['success'][str(k)] for r in results]):>16}" for m in ("reptile", "dlearning", "transfer")]
        lines.append(f"{k:>10} " + "  ".join(cells))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m train.experiments", __doc__)
    p.add_argument("experiment", choices=("table2", "ood", "both", "car", "uav", "sweep-pendulum", "sweep-uav", "summary"),
                   help="what to run; 'summary' prints the mean and spread over the --inputs result files")
    p.add_argument("--inputs", nargs="+", help="summary: result files of earlier runs (pendulum table2/ood)")
    p.add_argument("--steps", type=int, nargs="+", help="car/uav: adaptation iterations to evaluate at, each > 0 (default per system)")
    p.add_argument("--xi", help="car/uav: the named test configuration (default: every OOD entry of the system)")
    p.add_argument("--levels", nargs="+", metavar="AXIS=V,V,...", help="sweeps: an axis's levels for the learned methods "
                   "(pendulum: torque, mass; uav: factor, box)")
    p.add_argument("--meta-iterations", type=int, help="sweeps: Reptile meta-iterations (default: the protocol's)")
    p.add_argument("--rules-only", action="store_true", help="sweeps: compute the rule (LQR alone) and write it; no learning")
    p.add_argument("--skip-rule", action="store_true", help="sweeps: compute no rule (give every axis's --levels; merge "
                   "with a --rules-only file by 'summary --inputs RULES SEEDS --out MERGED')")
    p.add_argument("--rules-from", metavar="JSON", help="sweeps: take the rule from an earlier sweep or --rules-only file "
                   "(same axes and fine grids) instead of recomputing it")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="sweeps: override one training setting, e.g. --set dlearning.d_steps=500 (repeatable)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds, each >= 0 (default 0 1 2)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (for a smoke test; figures are meaningless)")
    p.add_argument("--out", help="JSON results file (required except for summary)")
    add_jobs_argument(p, "seeds")
    executors.add_executor_arguments(p)
    add_common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.experiment != "summary" and not args.out:
        p.error("--out is required")
    return run_main(lambda: _run(args), threads=args.threads, out_arg=args.out)


def _run(args: argparse.Namespace) -> int:
    for seed in args.seeds:
        check_number("--seeds", seed, 0)
    for k in args.steps or ():
        check_number("--steps", k, 0, strict=True)
    if args.out:
        check_output(args.out)
    say = progress_printer(not args.no_progress)
    if args.experiment.startswith("sweep-"):
        return _run_sweep(args, say)
    if args.experiment == "summary":
        merged: dict[str, list] = {"table2": [], "ood": []}
        sweeps: dict[str, dict] = {}
        for path in args.inputs or []:
            data = json.loads(pathlib.Path(path).read_text())
            if "rules" in data:  # a difficulty sweep (or its rule alone): merged per system
                system = data["settings"]["system"]
                into = sweeps.setdefault(system, {"settings": data["settings"], "rules": {}, "seeds": []})
                into["rules"].update(data["rules"])
                into["seeds"] += data["seeds"]
                continue
            for key, rows in data.items():
                merged.setdefault(key, []).extend(rows)
        for key, rows in merged.items():
            if key not in ("table2", "ood") and rows:
                print(summarise_adaptation(rows))
        for system, data in sweeps.items():
            if not data["rules"] or not data["seeds"]:
                raise UsageError(f"{system} sweep: the inputs hold no {'rule' if not data['rules'] else 'seeds'}")
            text = difficulty.summarise(data)
            print(text)
            if args.out:
                out = pathlib.Path(args.out)
                out = out.with_name(f"{out.stem}_{system}{out.suffix}") if len(sweeps) > 1 else out
                atomic_write(out, lambda tmp: pathlib.Path(tmp).write_text(json.dumps(data, indent=1, default=str)))
                atomic_write(out.with_name(out.stem + "_summary.txt"), lambda tmp: pathlib.Path(tmp).write_text(text + "\n"))
        if merged["table2"]:
            print(summarise_table2(merged["table2"]))
        if merged["ood"]:
            print(summarise_ood(merged["ood"]))
        return 0
    keys = _result_keys(args)
    ex = executors.check(executors.ExecutorSettings(args.executor, jobs(args.jobs), args.address, set_threads(args.threads)))
    steps = tuple(args.steps) if args.steps else None
    expected = 30.0 if args.quick else 1000.0 * (2 if args.experiment == "both" else 1)
    work = [executors.Job(f"seed {seed}", seed_unit, (args.experiment, seed, args.quick, keys, steps), expected=expected)
            for seed in args.seeds]
    per_seed: dict[int, dict] = {}
    failed = []
    for outcome in executors.run(work, ex, say):
        seed = int(outcome.name.split()[-1])
        if not outcome.ok:
            failed.append(outcome.name)
            say(outcome.detail.rstrip())
            continue
        per_seed[seed] = outcome.value
        # in seed order, whatever order the units finished in: the same file from any executor
        out = {k: [per_seed[s][k] for s in args.seeds if k in per_seed.get(s, {})] for k in _file_keys(args, keys)}
        atomic_write(args.out, lambda tmp: pathlib.Path(tmp).write_text(json.dumps(out, indent=1, default=str)))
    if not per_seed:
        say(f"every unit failed ({', '.join(failed)}); nothing written")
        return 1
    out = json.loads(pathlib.Path(args.out).read_text())  # JSON keys, as a rerun of summary reads them
    if args.experiment in ("car", "uav"):
        for k in keys:
            print(summarise_adaptation(out[k]))
    if out.get("table2"):
        print(summarise_table2(out["table2"]))
    if out.get("ood"):
        print(summarise_ood(out["ood"]))
    if failed:
        say(f"failed: {', '.join(failed)} (the others are in {args.out})")
    return 1 if failed else 0


def sweep_settings(args: argparse.Namespace) -> "difficulty.SweepSettings":
    """SweepSettings from the command line; UsageError (exit 2) on a bad axis, level or count."""
    levels = {}
    for item in args.levels or ():
        name, sep, values = item.partition("=")
        try:
            levels[name.strip()] = tuple(float(v) for v in values.split(",") if v.strip())
        except ValueError:
            raise UsageError(f"--levels {item}: levels must be numbers (AXIS=V,V,...)") from None
        if not sep:
            raise UsageError(f"--levels {item}: expected AXIS=V,V,...")
    steps = tuple(sorted({0, *args.steps})) if args.steps else difficulty.STEPS
    s = difficulty.SweepSettings(system=args.experiment.removeprefix("sweep-"), steps=steps, levels=levels,
                                 meta_iterations=args.meta_iterations, overrides=tuple(args.overrides), quick=args.quick)
    try:
        difficulty.check_settings(s)
    except ValueError as err:
        raise UsageError(str(err)) from None
    return s


def _run_sweep(args: argparse.Namespace, say) -> int:
    """Rule first (LQR alone, in the driver), then one unit per seed; the file after every seed."""
    s = sweep_settings(args)
    ex = executors.check(executors.ExecutorSettings(args.executor, jobs(args.jobs), args.address, set_threads(args.threads)))
    t0 = time.perf_counter()
    if args.skip_rule:
        missing = [ax.name for ax in s.axes() if ax.name not in s.levels]
        if missing:
            raise UsageError(f"--skip-rule needs --levels for every axis (missing: {', '.join(missing)})")
        rules = {}
    else:
        rules = _rules_from(args.rules_from, s) if args.rules_from else difficulty.rules(s)
    defaults = {k: r["default"] for k, r in rules.items()}
    say(f"rule ({time.perf_counter() - t0:.0f} s, LQR alone): default " + ", ".join(f"{k} = {v}" for k, v in defaults.items()))
    out_path = pathlib.Path(args.out)
    if args.rules_only:
        data = {"settings": dataclasses.asdict(s), "rules": rules, "seeds": []}
        atomic_write(out_path, lambda tmp: pathlib.Path(tmp).write_text(json.dumps(data, indent=1, default=str)))
        print(json.dumps({k: r["default"] for k, r in rules.items()}))
        return 0
    expected = 20.0 if s.quick else 3000.0
    work = [executors.Job(f"seed {seed}", sweep_unit, (seed, s, defaults), expected=expected) for seed in args.seeds]
    per_seed, failed = {}, []
    summary_path = out_path.with_name(out_path.stem + "_summary.txt")
    for outcome in executors.run(work, ex, say):
        if not outcome.ok:
            failed.append(outcome.name)
            say(outcome.detail.rstrip())
            continue
        per_seed[int(outcome.name.split()[-1])] = outcome.value
        data = {"settings": dataclasses.asdict(s), "rules": rules, "seeds": [per_seed[k] for k in args.seeds if k in per_seed]}
        atomic_write(out_path, lambda tmp: pathlib.Path(tmp).write_text(json.dumps(data, indent=1, default=str)))
        if rules:
            text = difficulty.summarise(json.loads(out_path.read_text()))
            atomic_write(summary_path, lambda tmp: pathlib.Path(tmp).write_text(text + "\n"))
    if not per_seed:
        say(f"every unit failed ({', '.join(failed)}); nothing written")
        return 1
    if rules:
        print(summary_path.read_text(), end="")
    if failed:
        say(f"failed: {', '.join(failed)} (the others are in {args.out})")
    return 1 if failed else 0


def _rules_from(path: str, s: "difficulty.SweepSettings") -> dict:
    """The rule of an earlier file; UsageError unless it has the same axes and fine grids as ``s``."""
    try:
        rules = json.loads(pathlib.Path(path).read_text())["rules"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UsageError(f"--rules-from {path}: not a sweep or rules file ({err})") from None
    for ax in s.axes():
        fine = [r.get("level") for r in rules.get(ax.name, {}).get("fine", [])] if isinstance(rules, dict) else []
        if fine != list(ax.fine):
            raise UsageError(f"--rules-from {path}: axis {ax.name}'s fine grid differs from this sweep's")
    return rules


def sweep_unit(_workdir, seed: int, s: "difficulty.SweepSettings", defaults: dict) -> dict:
    """One seed of a difficulty sweep (in a fresh worker process)."""
    return difficulty.sweep_seed(seed, s, defaults, log=progress_printer(True))


def _result_keys(args: argparse.Namespace) -> list[str]:
    """The result file's keys: the test configurations (car, uav) or the pendulum experiments."""
    if args.experiment in ("car", "uav"):
        return [args.xi] if args.xi else list(systems.get(args.experiment).params.ood)
    return [k for k in ("table2", "ood") if args.experiment in (k, "both")]


def _file_keys(args: argparse.Namespace, keys: list[str]) -> list[str]:
    """The pendulum's result file always holds both lists (one may stay empty), as before."""
    return keys if args.experiment in ("car", "uav") else ["table2", "ood"]


def seed_unit(_workdir, experiment: str, seed: int, quick: bool, keys: list[str], steps: tuple | None) -> dict:
    """One seed of an experiment (in a fresh worker process): meta-train, then {result key: entry}."""
    if experiment in ("car", "uav"):
        from train.settings import for_system, quick as quick_preset

        st = for_system(experiment, seed=seed)
        t0 = time.perf_counter()
        meta = learn.meta_train(quick_preset(st) if quick else st)
        meta_seconds = time.perf_counter() - t0
        out = {}
        for k in keys:
            out[k] = adaptation(experiment, k, seed, quick, meta=meta, steps=steps)
            out[k]["meta_seconds"] = meta_seconds
        return out
    t0 = time.perf_counter()
    meta = learn.meta_train(_settings(seed, quick))
    meta_seconds = time.perf_counter() - t0
    out = {}
    if "table2" in keys:
        out["table2"] = table2(seed, quick=quick, meta=meta)
        out["table2"]["meta_seconds"] = meta_seconds
    if "ood" in keys:
        out["ood"] = ood(seed, quick=quick, meta=meta)
    return out


if __name__ == "__main__":
    from train import experiments  # the units' functions by their importable name, for the workers

    sys.exit(experiments.main())
