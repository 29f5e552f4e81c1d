"""python benchmarks/meta_iterates.py --system car --seed 1 --dir out/iterates/car_s1 [--set KEY=VALUE ...]

Meta-train (``learn.meta_train``) and save every meta-iterate Theta_0 (the regressed start), Theta_1,
.., Theta_M as ``theta_{i}.pt``, and for each meta-iteration the sampled tasks xi_j and the inner-loop
results Theta_j^K (``inner_{i}.pt``), plus ``history.json``. Nothing here touches the training's
random generator, so the trajectory is the one ``meta_train`` gives with the same settings; the
saved iterates let ``benchmarks/reptile_attempts.py`` score them afterwards (meta-validation
selection, the drift diagnosis) without re-training.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import torch

from adaptcert.plumbing import Parser, atomic_write
from train import learn
from train.cli import main_guard
from train.settings import apply_overrides, for_system


def _save(obj, path: pathlib.Path) -> None:
    atomic_write(str(path), lambda tmp: torch.save(obj, tmp))


def record(system: str, seed: int, overrides: list[str], out: pathlib.Path) -> None:
    """Run meta_train with the overrides, saving Theta_i after each meta-iteration i (i = 0 first)."""
    settings = apply_overrides(for_system(system, seed=seed), overrides)
    out.mkdir(parents=True, exist_ok=True)
    # scored afterwards (reptile_attempts iterates, with the overrides' reptile.select_*): not in the run,
    # which leaves the trajectory as it is
    settings.reptile = dataclasses.replace(settings.reptile, select_tasks=0)
    _fam, start = learn.initial_state(settings)
    _save(start.theta, out / "theta_0.pt")
    inner: dict = {}
    loops = learn._inner_loops

    def capture(fam, theta, xis, *args, **kw):
        adapted, stats = loops(fam, theta, xis, *args, **kw)
        inner.update(xis=xis.clone(), adapted={n: {k: v.detach().clone() for k, v in d.items()} for n, d in adapted.items()})
        return adapted, stats

    learn._inner_loops = capture
    t0 = time.perf_counter()

    def on_unit(state: learn.RunState, rec: dict) -> None:
        _save(state.theta, out / f"theta_{state.done}.pt")
        _save(dict(inner), out / f"inner_{state.done}.pt")
        inner.clear()
        meta = {"system": system, "seed": seed, "overrides": overrides, "elapsed": time.perf_counter() - t0,
                "done": state.done, "history": state.history}
        atomic_write(str(out / "history.json"), lambda tmp: pathlib.Path(tmp).write_text(json.dumps(meta, indent=1, default=str)))
        print(f"meta-iteration {state.done} after {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    try:
        learn.meta_train(settings, on_unit=on_unit)
    finally:
        learn._inner_loops = loops


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="python benchmarks/meta_iterates.py", description=__doc__,
               formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--system", default="car")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--dir", required=True)
    args = p.parse_args(argv)
    return main_guard(lambda: record(args.system, args.seed, args.overrides, pathlib.Path(args.dir)) or 0, 1)


if __name__ == "__main__":
    sys.exit(main())
