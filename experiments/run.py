"""python -m experiments.run: rerun the paper's experiments and write one HTML report, ours beside the paper's.

The experiments are the units of ``experiments.paper`` (docs/methods.md): per seed the
pendulum (Table II, OOD adaptation curves, the RoA comparison of Reptile-adapted, D-learning and LQR
on the OOD plant, and the RoA growth with adaptation), the car (tracking error at -50% and +50%
parameters vs adaptation iterations) and the UAV (success rate and settle time at 1.5x mass and
inertia vs adaptation iterations, and the mass-shift sweep), the difficulty sweeps of the pendulum and
the UAV (every method at k = 0..10 against the torque limit, the OOD mass, the mass/inertia factor
and the box of initial states, with the default level by a rule computed from LQR alone:
``train.difficulty``), certified adaptation against plain adaptation on the OOD pendulum (certified
volume fraction and simulated RoA fraction per step: ``train.certified.adaptation_curves``), plus the
Reptile vs MAML cost table.
The ablation figure (D-learning vs Reptile across the three systems) is drawn from the same data.
``experiments.schedule`` computes and caches the units; :func:`reports.paper.render` writes the report.

Results are cached under OUT/cache, keyed by the unit and its settings, with the hash of every
source file of systems/, train/ and certify/ the unit ran: a rerun recomputes only the units whose
settings or code changed (--force recomputes all). Examples:
  python -m experiments.run --quick --out paper-quick       # a few minutes on 2 cores
  python -m experiments.run --system all --jobs 2 --out paper   # the full run (hours; stated up front)
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

from adaptcert import executors
from adaptcert.plumbing import (UsageError, add_common_arguments, add_jobs_argument, jobs, make_parser, progress_printer,
                                set_threads)
from experiments import schedule
from experiments.paper import SYSTEMS
from reports.paper import render


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m experiments.run", __doc__)
    p.add_argument("--system", choices=(*SYSTEMS, "all"), default="all", help="which experiments (default all, with the cost table)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds (default 0 1 2)")
    p.add_argument("--quick", action="store_true", help="tiny sizes, one seed: minutes; the figures are meaningless")
    add_jobs_argument(p)
    executors.add_executor_arguments(p)
    p.add_argument("--force", action="store_true", help="recompute even the cached units")
    p.add_argument("--render-only", action="store_true", help="write the report from whatever is cached; compute nothing")
    p.add_argument("--units", nargs="+", metavar="NAME", help="only these units (e.g. pendulum_s0 car_s1); the report shows the cached rest")
    p.add_argument("--out", required=True, help="output folder (report.html and cache/)")
    add_common_arguments(p)
    return p


def _cache_folder(out: pathlib.Path) -> pathlib.Path:
    """OUT/cache, created; UsageError when OUT is a file or cannot be written."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out must be a folder: {out} is a file")
    if not out.parent.exists():
        raise UsageError(f"folder does not exist: {out.parent}")
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    if not os.access(cache, os.W_OK):
        raise UsageError(f"cannot write to {cache}")
    return cache


def _units(args) -> list[schedule.Unit]:
    """The run's units (``--quick`` alone: the first seed only), narrowed to ``--units``."""
    seeds = [args.seeds[0]] if args.quick and args.seeds == [0, 1, 2] else args.seeds
    units = schedule.plan(args.system, seeds, args.quick)
    if args.units:
        unknown = sorted(set(args.units) - {u.name for u in units})
        if unknown:
            raise UsageError(f"unknown unit(s) {', '.join(unknown)}; this run has {', '.join(u.name for u in units)}")
        units = [u for u in units if u.name in args.units]
    return units


def _cached(units: list[schedule.Unit], cache: pathlib.Path, log) -> dict[str, dict | None]:
    """--render-only: the cached entries; UsageError when none is."""
    entries = {u.name: schedule.load_entry(cache, u) for u in units}
    missing = [n for n, e in entries.items() if e is None]
    if len(missing) == len(units):
        raise UsageError(f"nothing cached in {cache} for these units and this code version")
    if missing:
        log(f"not cached (left out): {', '.join(missing)}")
    return entries


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    argv_line = "python -m experiments.run " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        n_jobs = jobs(args.jobs)
        threads = set_threads(args.threads, children=True)  # the units' worker processes get it
        ex = executors.check(executors.ExecutorSettings(args.executor, n_jobs, args.address, threads))
        log = progress_printer(not args.no_progress)
        out = pathlib.Path(args.out)
        cache = _cache_folder(out)
        units = _units(args)
        t0 = time.perf_counter()
        if args.render_only:
            entries = _cached(units, cache, log)
        else:
            entries = schedule.run_units(units, cache, n_jobs, args.force, log, executor=ex)
        missing = [k for k, v in entries.items() if v is None]
        entries = {k: v for k, v in entries.items() if v is not None}
        path = render(entries, argv_line, time.perf_counter() - t0, out)
        print(f"wrote {path}" + (f" (without the failed unit(s) {', '.join(missing)})" if missing else ""))
        return 1 if missing and not args.render_only else 0
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted (finished units are cached; rerun to continue)", file=sys.stderr)
        return 130



if __name__ == "__main__":
    sys.exit(main())
