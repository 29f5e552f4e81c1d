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

``iterates``: the same figures from the meta-iterates ``benchmarks/meta_iterates.py`` saved: the
meta-validation selection made after the fact (``learn.Validation``/``learn.select``, as
``meta_train`` makes it in the run), the selected iterate (``--out``) and the last one (``--out-last``,
the run without selection) adapted, and the drift diagnosis of every iterate (``summary`` prints it).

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
from adaptcert.plumbing import Parser, atomic_write
from train import experiments, learn, metrics
from train.cli import main_guard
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
    selection = meta.meta.get("selection")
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
                    "reptile": {"figures": curve}, "meta_trace": meta_trace[key], "guard": guard, "selection": selection}
    return out


def _load(path: pathlib.Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _rel_step(new: dict, old: dict) -> float:
    """|theta_i - theta_{i-1}| / |theta_{i-1}| over one network's parameters (Frobenius)."""
    num = sum(float(((new[k] - v) ** 2).sum()) for k, v in old.items())
    den = sum(float((v**2).sum()) for v in old.values())
    return (num / den) ** 0.5


def _history(directory: pathlib.Path) -> dict:
    return json.loads((directory / "history.json").read_text())


def from_iterates(directory: pathlib.Path, steps: tuple[int, ...], picks: tuple[str, ...] = ("selected", "last"),
                  wait: float = 0.0, until: float = float("inf"), inner_every: int = 1) -> dict[str, dict]:
    """Meta-validation selection and the drift diagnosis on the iterates ``benchmarks/meta_iterates.py`` saved.

    Scores every Theta_i with ``learn.Validation`` and keeps them with ``learn.select`` exactly as
    ``learn.meta_train`` does in the run (the settings' reptile.select_* with the run's seed), then
    adapts the iterates in ``picks`` ("selected"; "last": the run without selection) on each OOD plant. Per iterate i it records (diagnosis only: the OOD figures never enter the
    selection): the validation score, the meta pi's figures on the OOD plants, the relative step
    |Theta_i - Theta_{i-1}| / |Theta_{i-1}| per network, and, on the meta-iteration's own sampled
    tasks xi_j from the validation states, the mean tracking error of the old meta pi, of each inner
    result pi_j on its own task, of their plain Reptile average and of the kept (guarded) pi.
    Each iterate's row is cached as ``score_{i}.json`` beside it; with ``wait`` > 0 iterates not yet
    written are waited for (polling every ``wait`` s) until the run's meta_iterations are done or the
    clock passes ``until`` (epoch seconds): then the selection is among the iterates done so far and
    says so (``truncated``). The inner-loop figures are computed on every ``inner_every``-th iterate.
    Returns {pick: {OOD key: entry}}.
    """
    run = _history(directory)
    sysm = systems.get(run["system"])
    settings = apply_overrides(for_system(run["system"], seed=run["seed"]), run["overrides"])
    fam = Family(sysm, settings.nets, seed=settings.seed)
    val = learn.Validation.of(sysm, settings)
    x0 = metrics.evaluation_states(sysm)
    ood = sysm.params.ood
    total = settings.reptile.meta_iterations if wait > 0 else run["done"]

    def figures(theta_pi: dict, xi: torch.Tensor) -> dict:
        return metrics.summary(metrics.evaluate(sysm, fam.module("pi", theta_pi, sysm.u_eq(xi)), xi, x0))

    def on_tasks(xis: torch.Tensor, theta_pi: dict, per_task: bool = False) -> float:
        return learn.Validation(xis=xis, x0=val.x0, horizon=val.horizon).score(fam, theta_pi, per_task)[0]

    def row_of(i: int) -> dict:
        cache = directory / f"score_{i}.json"
        if cache.exists():
            return json.loads(cache.read_text())
        theta = _load(directory / f"theta_{i}.pt")
        row = {"iterate": i, "validation_score": list(val.score(fam, theta["pi"])), "trace": {}}
        for key, xi in ood.items():
            row["trace"][key] = figures(theta["pi"], xi)
            row[key] = row["trace"][key].get("tracking_error", row["trace"][key]["success_rate"])
        if i > 0:
            prev, rec = _load(directory / f"theta_{i - 1}.pt"), _history(directory)["history"][i - 1]
            row["step"] = {net: _rel_step(theta[net], prev[net]) for net in theta}
            row.update({k: rec[k] for k in ("loss_V", "loss_D", "loss_pi", "pi_meta_step_kept") if k in rec})
            inner = _load(directory / f"inner_{i}.pt")
            if "xis" in inner and (i - 1) % inner_every == 0:
                xis, adapted = inner["xis"], inner["adapted"]["pi"]
                average = learn.reptile_update({"pi": prev["pi"]}, {"pi": adapted}, settings.reptile)["pi"]
                row["inner"] = {
                    "old": on_tasks(xis, prev["pi"]),
                    "own": on_tasks(xis, adapted, per_task=True),
                    "average": on_tasks(xis, average),
                    "kept": on_tasks(xis, theta["pi"]),
                }
        atomic_write(str(cache), lambda tmp: pathlib.Path(tmp).write_text(json.dumps(row, indent=1)))
        print(f"{directory.name}: iterate {i} scored", file=sys.stderr, flush=True)
        return row

    best, diagnosis = None, []
    for i in range(total + 1):
        while _history(directory)["done"] < i and time.time() < until:
            time.sleep(wait)
        if _history(directory)["done"] < i:
            total = i - 1
            break
        row = row_of(i)
        best = learn.select(best, i, tuple(row["validation_score"]), {})
        diagnosis.append(row)
    run = _history(directory)
    thetas = {"selected": _load(directory / f"theta_{best['unit']}.pt"), "last": _load(directory / f"theta_{total}.pt")}
    trace = {key: {r["iterate"]: r["trace"][key] for r in diagnosis} for key in ood}
    selection = {"unit": best["unit"], "score": best["score"], "scores": [r["validation_score"] for r in diagnosis],
                 "tasks": val.xis.tolist(), "iterates": total, "truncated": total < settings.reptile.meta_iterations}
    guard = [{k: r[k] for k in ("pi_meta_step_kept", "guard_successes") if k in r} for r in run["history"]]
    out: dict[str, dict] = {name: {} for name in picks}
    curves: dict[int, dict] = {}  # adapted curves by iterate: the last one is adapted once when it is selected
    for name in picks:
        theta = thetas[name]
        unit = best["unit"] if name == "selected" else total
        ckpt = learn.to_checkpoint(fam, theta, settings, "reptile", None, run["history"])
        for key, xi in ood.items():
            t1 = time.perf_counter()
            curve = curves.setdefault(unit, {}).get(key)
            if curve is None:
                curve = curves[unit][key] = {0: figures(theta["pi"], xi)}

                def record(state: learn.RunState, _rec: dict, curve=curve, xi=xi) -> None:
                    if state.done in steps:
                        curve[state.done] = figures(state.theta["pi"], xi)

                learn.adapt(ckpt, xi, max(steps), seed=run["seed"], on_unit=record)
            out[name][key] = {"system": run["system"], "xi": key, "seed": run["seed"], "overrides": run["overrides"],
                              "settings": to_dict(settings), "meta_seconds": run["elapsed"], "adapt_seconds": time.perf_counter() - t1,
                              "reptile": {"figures": curve}, "meta_trace": trace[key], "guard": guard,
                              "selection": selection if name == "selected" else None, "diagnosis": diagnosis}
            print(f"{directory.name}: {name} adapted on {key}", file=sys.stderr, flush=True)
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
                its = sorted(set.intersection(*({int(i) for i in t} for t in traces)))  # those every seed reached
                cells = [f"{i}: {_mean_sd([t.get(str(i), t.get(i))['tracking_error'] for t in traces])}" for i in its]
                lines.append(f"  {name} meta-init after meta-iterations  " + ", ".join(cells))
            picked = [(r["seed"], r["selection"]) for r in data[key] if r.get("selection")]
            if picked:
                lines.append(f"  {name} selected meta-iterate (seed: iterate, validation score): "
                             + ", ".join(f"{sd}: {sel['unit']}, {sel['score'][0]:.3g}" for sd, sel in picked))
            kept = [g["pi_meta_step_kept"] for r in data[key] for g in r.get("guard", []) if "pi_meta_step_kept" in g]
            if kept:
                lines.append(f"  {name} guard: pi meta-steps kept at alpha = 1 / 1/2 / 1/4 / dropped: "
                             + " / ".join(str(sum(1 for a in kept if a == v)) for v in (1.0, 0.5, 0.25, 0.0)))
    return "\n".join(lines)


def diagnosis(name: str, data: dict) -> str:
    """Per meta-iterate, mean over seeds: validation score, OOD figures, relative step per net, inner-loop tracking."""
    keys = list(data)
    runs = [r["diagnosis"] for r in data[keys[0]] if r.get("diagnosis")]
    if not runs:
        return ""
    n = min(len(r) for r in runs)
    cols = ["val", *keys, "|dpi|", "|dV|", "|dD|", "L_pi", "old", "own", "avg", "kept"]
    lines = [f"{name}: drift diagnosis, mean over {len(runs)} seeds (val: validation score on the training distribution; "
             f"{', '.join(keys)}: meta pi's mean tracking error on the OOD plants; |d.|: relative meta-step; "
             "old/own/avg/kept: mean tracking error on the iteration's own sampled tasks of the old meta pi, "
             "of each inner-loop pi_j on its task, of the plain average, of the kept pi)",
             "  i  " + "".join(f"{c:>9}" for c in cols)]

    def mean(vals: list) -> str:
        vals = [v for v in vals if v is not None]
        return f"{sum(vals) / len(vals):9.3g}" if vals else f"{'-':>9}"

    for i in range(n):
        rows = [r[i] for r in runs]
        cells = [mean([row["validation_score"][0] for row in rows])] + [mean([row.get(k) for row in rows]) for k in keys]
        cells += [mean([row.get("step", {}).get(net) for row in rows]) for net in ("pi", "V", "D")]
        cells += [mean([row.get("loss_pi") for row in rows])]
        cells += [mean([row.get("inner", {}).get(k) for row in rows]) for k in ("old", "own", "average", "kept")]
        lines.append(f"  {i:<3}" + "".join(cells))
    return "\n".join(lines)


def table2_seed(seed: int, overrides: list[str]) -> dict:
    """One seed of Table II with a meta checkpoint trained under the overrides."""
    settings = apply_overrides(TrainSettings(system="pendulum", seed=seed), overrides)
    t0 = time.perf_counter()
    meta = learn.meta_train(settings)
    out = experiments.table2(seed, meta=meta)
    out.update(meta_seconds=time.perf_counter() - t0, overrides=overrides, selection=meta.meta.get("selection"))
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
    p = Parser(prog="python benchmarks/reptile_attempts.py", description=__doc__,
               formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("car", "table2", "summary", "iterates"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--steps", type=int, nargs="+", default=[1, 2, 5, 10, 20])
    p.add_argument("--trace", type=int, nargs="*", default=[5, 10, 15], help="meta-iterations after which to evaluate the meta pi")
    p.add_argument("--out", help="car, table2, iterates: the JSON results file (iterates: the selected iterate's)")
    p.add_argument("--dirs", nargs="+", default=[], help="iterates: folders benchmarks/meta_iterates.py wrote")
    p.add_argument("--wait", type=float, default=0.0, help="iterates: poll every this many s for iterates still being written")
    p.add_argument("--until", type=float, default=float("inf"), help="iterates: stop waiting at this time (epoch s)")
    p.add_argument("--inner-every", type=int, default=1, help="iterates: the inner-loop figures on every this-many-th iterate")
    p.add_argument("--out-last", help="iterates: the JSON results file of the last iterate (the run without selection)")
    p.add_argument("--baseline", help="summary: a train.experiments car result file")
    p.add_argument("--inputs", nargs="+", default=[], metavar="[NAME=]FILE", help="summary: result files of car or table2")
    args = p.parse_args(argv)
    return main_guard(lambda: _run(p, args), 1)


def _run(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.mode == "summary":
        inputs = []
        for item in args.inputs:
            name, _, paths = item.rpartition("=")
            merged: dict[str, list] = {}
            for path in paths.split(","):  # one column from several files (e.g. one per seed): lists joined
                for key, entries in json.loads(pathlib.Path(path).read_text()).items():
                    merged.setdefault(key, []).extend(entries)
            inputs.append((name or pathlib.Path(paths.split(",")[0]).stem, merged))
        baseline = json.loads(pathlib.Path(args.baseline).read_text()) if args.baseline else None
        tables = [(name, data["table2"]) for name, data in inputs if "table2" in data]
        for name, rows in tables:
            print(f"{name} ({len(rows)} seeds)\n{experiments.summarise_table2(rows)}\n{table2_ratios(rows)}")
        cars = [(name, data) for name, data in inputs if "table2" not in data]
        if cars:
            print(summary(baseline, cars))
            for name, data in cars:
                text = diagnosis(name, data)
                if text:
                    print(text)
        return 0
    if not args.out:
        p.error("--out is required")
    results: dict[str, list] = {}
    if args.mode == "iterates":
        if not args.dirs:
            p.error("iterates needs --dirs")
        stores = {"selected": (results, args.out), "last": ({}, args.out_last)}
        for d in args.dirs:
            for pick, (store, path) in stores.items():  # each file written as soon as its iterate is adapted
                if path:
                    got = from_iterates(pathlib.Path(d), tuple(args.steps), (pick,), args.wait, args.until, args.inner_every)
                    for key, entry in got[pick].items():
                        store.setdefault(key, []).append(entry)
                    atomic_write(path, lambda tmp, store=store: pathlib.Path(tmp).write_text(json.dumps(store, indent=1, default=str)))
        return 0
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
