"""Certified volume fraction and simulated RoA fraction against adaptation steps, with and without
``train.adapt --certify``, on the OOD pendulum (m, L, b) = (3, 1, 1), over seeds (mean and spread).

Per seed S: a Reptile meta-checkpoint (``python -m train.run --system pendulum --method reptile
--quick --seed S``, trained here into --meta-dir when missing), then
- plain:     ``learn.adapt`` (K' D-learning iterations, seed S), the closed loop certified after
             each reported step;
- certified: ``train.certified.certified_adapt`` (seed S), whose kept certificate is reported.
Both use the same certifier settings (certify.run --quick, no Proposition 2; --no-core and
--no-time-limits by default here, so the figures do not depend on the machine's speed). The
figures: ``roa.volume_fraction`` (the Monte Carlo volume of the verified set S = {V <= rho}) and
``roa.empirical_fraction`` (RK4 simulations of the true plant from uniform box states).

  nice -n 10 python benchmarks/certified_adaptation.py [--seeds 0,1,2] [--steps 0,1,2,5,10]

Prints the table, writes results/certified_adaptation_<date>.json and .png (atomic writes).
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import pathlib
import sys
import time

import torch

from adaptcert.plumbing import atomic_write, set_threads, write_text
from train.certified import MODES, adaptation_curves, curves_summary
from train.checkpoint import load
from train import run as train_run

adapt_cli = importlib.import_module("train.adapt")  # the module (train.adapt is also the function)

ROOT = pathlib.Path(__file__).resolve().parent.parent


def meta_checkpoint(folder: pathlib.Path, seed: int) -> pathlib.Path:
    """The seed's quick Reptile meta-checkpoint (trained as train.run --quick would, if missing)."""
    path = folder / f"meta_s{seed}.pt"
    if not path.exists():
        code = train_run.main(["--system", "pendulum", "--method", "reptile", "--quick", "--seed", str(seed),
                               "--out", str(path), "--no-progress", "--threads", "1"])
        if code != 0:
            raise SystemExit(code)
    return path


def print_table(table: dict, steps: list[int]) -> str:
    lines = [f"{'mode':<10} {'step':>4}  {'certified volume fraction':>28}  {'simulated RoA fraction':>26}"]
    for mode in MODES:
        for k in steps:
            v, e = table[f"{mode}|{k}|volume_fraction"], table[f"{mode}|{k}|empirical_fraction"]
            lines.append(f"{mode:<10} {k:>4}  {v['mean']:>8.3f} +- {v['std']:.3f} [{v['min']:.3f}, {v['max']:.3f}]"
                         f"  {e['mean']:>8.3f} +- {e['std']:.3f} [{e['min']:.3f}, {e['max']:.3f}]")
    return "\n".join(lines)


def plot(table: dict, steps: list[int], path: pathlib.Path, title: str) -> None:
    from reports.html import pyplot
    from reports.paper import certified_figure

    plt = pyplot()
    fig = certified_figure(table, steps, plt, title)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)


def title(xi: dict, n_seeds: int) -> str:
    return f"OOD pendulum ({', '.join(f'{k}={v:g}' for k, v in xi.items())}), {n_seeds} seeds, with and without --certify"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/certified_adaptation.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", default="0,1,2,5,10")
    p.add_argument("--xi", default="m=3,L=1,b=1")
    p.add_argument("--meta-dir", default="/tmp/certified_adaptation_meta", help="where the meta-checkpoints are kept")
    p.add_argument("--out-dir", default=str(ROOT / "results"))
    p.add_argument("--date", default=datetime.date.today().isoformat())
    p.add_argument("--core", action="store_true", help="let the certifier use the proven core (slower)")
    p.add_argument("--time-limits", action="store_true", help="the certifier's time limits (results depend on machine speed)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--replot", metavar="JSON", help="only redraw the PNG beside a results file of this script")
    args = p.parse_args(argv)
    if args.replot:
        rec = json.loads(pathlib.Path(args.replot).read_text())
        png = pathlib.Path(args.replot).with_suffix(".png")
        plot(rec["summary"], rec["steps"], png, title(rec["xi"], len(rec["seeds"])))
        print(f"wrote {png}")
        return 0
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
        steps = sorted({int(s) for s in args.steps.split(",")} | {0})
        xi_values = {k: float(v) for k, v in (pair.split("=") for pair in args.xi.split(","))}
    except ValueError:
        print("error: --seeds and --steps take integers, --xi name=value pairs", file=sys.stderr)
        return 2
    if min(seeds) < 0 or min(steps) < 0:
        print("error: seeds and steps must be >= 0", file=sys.stderr)
        return 2
    set_threads(args.threads)
    torch.set_num_threads(args.threads)
    meta_dir = pathlib.Path(args.meta_dir)
    meta_dir.mkdir(parents=True, exist_ok=True)
    out_dir = pathlib.Path(args.out_dir)
    cs = adapt_cli.certifier(adapt_cli.certify_settings(0, quick=True, no_core=not args.core, no_time_limits=not args.time_limits))
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

    runs = {}
    for seed in seeds:
        meta = meta_checkpoint(meta_dir, seed)
        ckpt = load(meta)
        runs[seed] = adaptation_curves(ckpt, ckpt.system.xi(**xi_values), steps, cs, seed, say)
    table = curves_summary(list(runs.values()), steps)
    text = print_table(table, steps)
    print(text)
    load_avg = open("/proc/loadavg").read().split()[:3] if pathlib.Path("/proc/loadavg").exists() else None
    record = {"benchmark": "certified_adaptation", "system": "pendulum", "xi": xi_values, "seeds": seeds, "steps": steps,
              "meta": "train.run --system pendulum --method reptile --quick --seed S (nets V 16-16 (8 features), "
                      "D 16-16, pi 16; 3 meta-iterations of 3 tasks x 2 inner; adaptation 256 samples, 30 V, 30 D, "
                      "15 pi Adam steps per iteration)",
              "certifier": {"preset": "certify.run --quick --no-margins", "core": args.core, "time_limits": args.time_limits},
              "summary": table, "runs": {str(s): r for s, r in runs.items()}, "wall_seconds": time.perf_counter() - t0,
              "load_average_end": load_avg, "torch_threads": args.threads}
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = out_dir / f"certified_adaptation_{args.date}"
    write_text(stem.with_suffix(".json"), json.dumps(record, indent=2, default=str))
    plot(table, steps, stem.with_suffix(".png"), title(xi_values, len(seeds)))
    print(f"wrote {stem}.json and {stem}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
