"""python benchmarks/reptile_attempts.py: Reptile settings tried on the car and on Table II.

``car``: for each seed: meta-train with the car's defaults (``systems/car.py`` ``train_defaults``) plus the
``--set`` overrides, evaluate the meta pi on the OOD plants after the meta-iterations in ``--trace``,
then adapt it for k = 1, 2, 5, 10, 20 D-learning iterations on each OOD plant and evaluate it at each
k: the figures of ``python -m train.experiments car``'s Reptile column, computed the same way
(``metrics.summary`` on ``metrics.evaluation_states``, ``learn.adapt`` with the seed, the task's trim),
without recomputing the D-learning and transfer baselines, which do not depend on the Reptile
settings. ``summary`` prints the Reptile column of each result file beside a baseline file's columns
(a ``train.experiments car`` result file), mean +- sd over seeds.

``table2``: for each seed, meta-train on the pendulum with train.settings' defaults plus the
``--set`` overrides, then ``train.experiments.table2`` with that meta checkpoint (the evaluation and
the D-learning baseline unchanged); prints the table and Reptile / D-learning at the paper's pairs.

  python benchmarks/reptile_attempts.py car --seeds 0 1 2 --set reptile.guard=true --out car_guard.json
  python benchmarks/reptile_attempts.py summary --baseline today.json --inputs car_guard.json
  python benchmarks/reptile_attempts.py table2 --seeds 0 1 2 --set reptile.meta_iterations=40 --out t2.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import torch

import systems
from adaptcert.plumbing import atomic_write
from train import experiments, learn, metrics
from train.dlearning import Family
from train.experiments import _mean_sd
from train.settings import TrainSettings, apply_overrides, for_system, to_dict

#: Table II's pairs as the paper reports them: configuration -> (initial state, D-learning, Reptile steps)
PAPER_TABLE2 = {"m2": ((2.0, 2.0), 115, 58), "L2": ((-2.0, 2.0), 176, 106), "b0.8": ((2.0, -2.0), 119, 49)}


def run_seed(seed: int, overrides: list[str], steps: tuple[int, ...], trace: tuple[int, ...]) -> dict:
    """One seed: {OOD key: {"reptile": {"figures": {k: summary}}, "meta_trace": {...}, ...}}."""
    sysm = systems.get("car")
    settings = apply_overrides(for_system("car", seed=seed), overrides)
    x0 = metrics.evaluation_states(sysm)
    fam = Family(sysm, settings.nets, seed=settings.seed)
    ood = sysm.params.ood
    meta_trace: dict[str, dict[int, dict]] = {key: {} for key in ood}

    def figures(theta_pi: dict, xi: torch.Tensor) -> dict:
        return metrics.summary(metrics.evaluate(sysm, fam.module("pi", theta_pi, sysm.u_eq(xi)), xi, x0))

    def on_meta(state: learn.RunState, _rec: dict) -> None:
        if state.done in trace:
            for key, xi in ood.items():
                meta_trace[key][state.done] = figures(state.theta["pi"], xi)

    t0 = time.perf_counter()
    meta = learn.meta_train(settings, on_unit=on_meta)
    meta_seconds = time.perf_counter() - t0
    guard = [{k: r[k] for k in ("pi_meta_step_kept", "guard_successes") if k in r} for r in meta.meta["history"]]
    out = {}
    for key, xi in ood.items():
        curve = {0: figures(learn.theta_of(fam, meta)["pi"], xi)}

        def record(state: learn.RunState, _rec: dict, curve=curve, xi=xi) -> None:
            if state.done in steps:
                curve[state.done] = figures(state.theta["pi"], xi)

        t1 = time.perf_counter()
        learn.adapt(meta, xi, max(steps), seed=seed, on_unit=record)
        out[key] = {"system": "car", "xi": key, "seed": seed, "overrides": overrides, "settings": to_dict(settings),
                    "meta_seconds": meta_seconds, "adapt_seconds": time.perf_counter() - t1,
                    "reptile": {"figures": curve}, "meta_trace": meta_trace[key], "guard": guard}
    return out


def _figure(entry: dict, k: int) -> dict:
    figs = entry["figures"]
    return figs.get(k, figs.get(str(k)))


def summary(baseline: dict | None, inputs: list[tuple[str, dict]]) -> str:
    """Mean tracking error +- sd (success rate in brackets) of each input's Reptile column beside the baseline's."""
    keys = list(inputs[0][1])
    lines = []
    for key in keys:
        cols: list[tuple[str, list[dict]]] = []
        if baseline:
            cols += [(f"today {m}", [r[m] for r in baseline[key]]) for m in ("reptile", "dlearning")]
        cols += [(name, [r["reptile"] for r in data[key]]) for name, data in inputs]
        n = {len(c) for _, c in cols}
        lines.append(f"car {key}: mean tracking error (m), mean +- sd over seeds ({'/'.join(map(str, sorted(n)))}); "
                     "success rate in brackets")
        lines.append("  k   " + "".join(f"{name:>30}" for name, _ in cols))
        steps = sorted({int(k) for _, c in cols for k in c[0]["figures"]})
        for k in steps:
            cells = []
            for _, c in cols:
                figs = [_figure(e, k) for e in c]
                if any(f is None for f in figs):
                    cells.append(f"{'-':>30}")
                    continue
                rate = sum(f["success_rate"] for f in figs) / len(figs)
                cells.append(f"{_mean_sd([f['tracking_error'] for f in figs]) + f' [{rate:.0%}]':>30}")
            lines.append(f"  {k:<3} " + "".join(cells))
        for name, data in inputs:
            traces = [r["meta_trace"] for r in data[key] if r.get("meta_trace")]
            if traces:
                its = sorted({int(i) for t in traces for i in t})
                cells = [f"{i}: {_mean_sd([t.get(str(i), t.get(i))['tracking_error'] for t in traces])}" for i in its]
                lines.append(f"  {name} meta-init after meta-iterations  " + ", ".join(cells))
            kept = [g["pi_meta_step_kept"] for r in data[key] for g in r.get("guard", []) if "pi_meta_step_kept" in g]
            if kept:
                lines.append(f"  {name} guard: pi meta-steps kept at alpha = 1 / 1/2 / 1/4 / dropped: "
                             + " / ".join(str(sum(1 for a in kept if a == v)) for v in (1.0, 0.5, 0.25, 0.0)))
    return "\n".join(lines)


def table2_seed(seed: int, overrides: list[str]) -> dict:
    """One seed of Table II with a meta checkpoint trained under the overrides."""
    settings = apply_overrides(TrainSettings(system="pendulum", seed=seed), overrides)
    t0 = time.perf_counter()
    meta = learn.meta_train(settings)
    out = experiments.table2(seed, meta=meta)
    out.update(meta_seconds=time.perf_counter() - t0, overrides=overrides)
    return out


def table2_ratios(results: list[dict]) -> str:
    """Reptile / D-learning steps (ratio of the means over seeds) at the paper's pairs, beside the paper's."""
    x0s = [tuple(x) for x in systems.get("pendulum").initial_states.tolist()]
    cells = []
    for name, (x0, dl_paper, rep_paper) in PAPER_TABLE2.items():
        i = x0s.index(x0)
        dl = [r["rows"][name]["dlearning"][i] for r in results]
        rep = [r["rows"][name]["reptile"][i] for r in results]
        nc = sum(v is None for v in dl + rep)
        ok_dl, ok_rep = [v for v in dl if v is not None], [v for v in rep if v is not None]
        ratio = (sum(ok_rep) / len(ok_rep)) / (sum(ok_dl) / len(ok_dl)) if ok_dl and ok_rep else float("nan")
        cells.append(f"{name} {ratio:.2f} (paper {rep_paper / dl_paper:.2f}{f', {nc} n.c.' if nc else ''})")
    return "Reptile / D-learning steps at the paper's pairs: " + ", ".join(cells)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/reptile_attempts.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("car", "table2", "summary"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--steps", type=int, nargs="+", default=[1, 2, 5, 10, 20])
    p.add_argument("--trace", type=int, nargs="*", default=[5, 10, 15], help="meta-iterations after which to evaluate the meta pi")
    p.add_argument("--out", help="car, table2: the JSON results file")
    p.add_argument("--baseline", help="summary: a train.experiments car result file")
    p.add_argument("--inputs", nargs="+", default=[], metavar="[NAME=]FILE", help="summary: result files of car or table2")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.mode == "summary":
        inputs = []
        for item in args.inputs:
            name, _, path = item.rpartition("=")
            inputs.append((name or pathlib.Path(path).stem, json.loads(pathlib.Path(path).read_text())))
        baseline = json.loads(pathlib.Path(args.baseline).read_text()) if args.baseline else None
        tables = [(name, data["table2"]) for name, data in inputs if "table2" in data]
        for name, rows in tables:
            print(f"{name} ({len(rows)} seeds)\n{experiments.summarise_table2(rows)}\n{table2_ratios(rows)}")
        cars = [(name, data) for name, data in inputs if "table2" not in data]
        if cars:
            print(summary(baseline, cars))
        return 0
    if not args.out:
        p.error("--out is required")
    results: dict[str, list] = {}
    for seed in args.seeds:
        if args.mode == "table2":
            results.setdefault("table2", []).append(table2_seed(seed, args.overrides))
        else:
            for key, entry in run_seed(seed, args.overrides, tuple(args.steps), tuple(args.trace)).items():
                results.setdefault(key, []).append(entry)
        atomic_write(args.out, lambda tmp: pathlib.Path(tmp).write_text(json.dumps(results, indent=1, default=str)))
        print(f"seed {seed} done", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
