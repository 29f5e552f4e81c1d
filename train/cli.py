"""Shared command-line plumbing for train.run and train.adapt: settings, errors, run records."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
from typing import Callable

import torch

from train.checkpoint import CheckpointError, atomic_write, code_version
from train.settings import SettingsError, TrainSettings, merge_into, apply_overrides, for_system, load_toml, parse_assignments, quick


def make_parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """A parser whose description is the module docstring's first line (after 'prog: ') and
    whose epilog is the rest of the docstring (examples)."""
    return argparse.ArgumentParser(prog=prog, description=doc.split("\n")[0].split(": ", 1)[1],
                                   epilog=doc.split("\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="TOML", help="settings file (tables [nets], [dlearning], [reptile])")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one setting, e.g. --set dlearning.d_steps=500 (repeatable)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a run finishes in well under a minute")
    parser.add_argument("--seed", type=int, help="random seed (default 0)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def settings_from_args(args: argparse.Namespace, **fixed) -> TrainSettings:
    """System defaults, then the TOML file, then --system/--method, --seed, --quick, --set."""
    data = load_toml(args.config) if args.config else {}
    system = fixed.get("system") or data.get("system") or "pendulum"
    settings = merge_into(for_system(system), data, "settings")
    for key, value in fixed.items():
        if value is not None:
            setattr(settings, key, value)
    if args.seed is not None:
        settings.seed = args.seed
    if args.quick:
        settings = quick(settings)
    return apply_overrides(settings, args.overrides)


def parse_xi(text: str | None) -> dict[str, float]:
    return parse_assignments(text) if text else {}


def check_output(path: str) -> pathlib.Path:
    """Fail early (before any work) if the output cannot be written."""
    out = pathlib.Path(path)
    if out.is_dir():
        raise SettingsError(f"output path is a folder: {out}")
    if not out.parent.exists():
        raise SettingsError(f"output folder does not exist: {out.parent}")
    if not os.access(out.parent, os.W_OK):
        raise SettingsError(f"output folder is not writable: {out.parent}")
    remove_stale_temporaries(out)
    return out


def remove_stale_temporaries(out: pathlib.Path) -> None:
    """A run killed while writing leaves at most a hidden temporary file (atomic_write's
    ``.<name>.*.tmp``, also of its .resume and .json companions); the next run writing the same
    output removes them."""
    for tmp in out.parent.glob(f".{out.name}.*.tmp"):  # also matches .<name>.resume.* and .<name>.json.*
        try:
            tmp.unlink()
        except OSError:
            pass


def write_record(out: pathlib.Path, record: dict) -> None:
    """The run record beside the checkpoint: settings, seed, code version, wall time, history."""
    record = {"code_version": code_version(), **record}
    atomic_write(out.with_name(out.name + ".json"), lambda tmp: pathlib.Path(tmp).write_text(json.dumps(record, indent=2, default=str)))


def main_guard(body: Callable[[], int]) -> int:
    """Run a CLI body; user mistakes become one-line errors with exit code 2."""
    torch.set_num_threads(int(os.environ.get("ADAPTCERT_THREADS", "1")))  # small nets: more threads rarely pay
    try:
        return body()
    except (SettingsError, CheckpointError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
