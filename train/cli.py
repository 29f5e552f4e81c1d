"""Shared command-line plumbing for train.run and train.adapt: settings, errors, run records."""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Callable

from adaptcert.plumbing import add_common_arguments, atomic_write, code_version, run_main
from adaptcert.plumbing import parse_xi as _parse_xi, warn_out_of_distribution
from train.settings import TrainSettings, merge_into, apply_overrides, for_system, load_toml, quick


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="TOML", help="settings file (tables [nets], [dlearning], [reptile])")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one setting, e.g. --set dlearning.d_steps=500 (repeatable)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a run finishes in well under a minute")
    parser.add_argument("--seed", type=int, help="random seed, >= 0 (default 0)")
    add_common_arguments(parser)


def settings_from_args(args: argparse.Namespace, **fixed) -> TrainSettings:
    """System defaults, then the TOML file, then --system/--method, --seed, --quick, --set."""
    data = load_toml(args.config) if args.config else {}
    system = fixed.get("system") or data.get("system") or "pendulum"
    settings = merge_into(for_system(system), data)
    given = {key: value for key, value in {**fixed, "seed": args.seed}.items() if value is not None}
    settings = merge_into(settings, given)
    if args.quick:
        settings = quick(settings)
    return apply_overrides(settings, args.overrides)


def parse_xi(text: str | None) -> dict[str, float]:
    """--xi 'm=3,L=1' as {name: value} ({} when not given; UsageError when empty or malformed)."""
    return _parse_xi(text)


def warn_xi(system, values: dict[str, float]) -> str | None:
    """A one-line warning on stderr for a --xi value outside ``system``'s training box (the plant is
    out of distribution; the command goes on): the line, or None. Commands call it once every input
    is checked, just before the work, so that a refused command line still prints one line only."""
    return warn_out_of_distribution(system.params, values, system.name)


def write_record(out: pathlib.Path, record: dict) -> None:
    """The run record beside the checkpoint: settings, seed, code version, wall time, history."""
    record = {"code_version": code_version(), **record}
    atomic_write(out.with_name(out.name + ".json"), lambda tmp: pathlib.Path(tmp).write_text(json.dumps(record, indent=2, default=str)))


def main_guard(body: Callable[[], int], threads: int | None = None) -> int:
    """Run a CLI body; user mistakes become one-line errors with exit code 2."""
    return run_main(body, threads=threads)
