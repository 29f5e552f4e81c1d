"""python -m train.experiments: the pendulum learning experiments of the paper, per seed.

  table2  Table II: convergence steps (to |x| <= 0.3) of LQR, D-learning from scratch and
          Reptile-D-learning (meta-init adapted) on the in-range plants from the paper's initial
          states, after the same number K' of D-learning iterations on the test task.
  ood     OOD plant (m, L, b) = (3, 1, 1): success rate over a grid of initial states in
          |theta|, |theta_dot| <= 2 after 1, 2, 5, 10, 20 adaptation iterations, for Reptile
          initialisation, D-learning from scratch and transfer-and-finetune (D-learning on the
          nominal plant, then fine-tuned).
Results go to a JSON file (one entry per seed) and a summary (mean and spread over seeds) is printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import sys
import time

import torch

import systems
from train import learn, lqr, metrics
from train.checkpoint import atomic_write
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


def _mean_sd(values: list[float]) -> str:
    if not values:
        return "n/a"
    if len(values) == 1:
        return f"{values[0]:.3g}"
    return f"{statistics.mean(values):.3g} +- {statistics.stdev(values):.2g}"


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.experiments", description=__doc__.split("\n")[0].split(": ", 1)[1],
                                epilog=__doc__.split("\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", choices=("table2", "ood", "both"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--quick", action="store_true", help="tiny sizes (for a smoke test; figures are meaningless)")
    p.add_argument("--out", required=True, help="JSON results file")
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    results: dict[str, list] = {"table2": [], "ood": []}
    for seed in args.seeds:
        t0 = time.perf_counter()
        meta = learn.meta_train(_settings(seed, args.quick))
        meta_seconds = time.perf_counter() - t0
        if args.experiment in ("table2", "both"):
            r = table2(seed, quick=args.quick, meta=meta)
            r["meta_seconds"] = meta_seconds
            results["table2"].append(r)
        if args.experiment in ("ood", "both"):
            results["ood"].append(ood(seed, quick=args.quick, meta=meta))
        atomic_write(args.out, lambda tmp: pathlib.Path(tmp).write_text(json.dumps(results, indent=1)))
        print(f"seed {seed} done ({time.perf_counter() - t0:.0f} s, meta-training {meta_seconds:.0f} s)", file=sys.stderr)
    if results["table2"]:
        print(summarise_table2(results["table2"]))
    if results["ood"]:
        print(summarise_ood(results["ood"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
