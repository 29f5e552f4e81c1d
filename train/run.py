"""python -m train.run: meta-train (Reptile-D-learning), train plain D-learning, or design LQR.

Examples:
  python -m train.run --system pendulum --method reptile --out meta.pt
  python -m train.run --system pendulum --method dlearning --xi m=2 --out dl.pt
  python -m train.run --system uav --method lqr --xi m=0.0405 --out lqr.pt
  python -m train.run --quick --out meta.pt          # tiny sizes, well under a minute
  python -m train.run --system myplant.py:make --quick --out meta.pt   # a plant of your own
Long runs save <out>.resume every few iterations; --resume continues from it.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

import systems
from train import learn
from adaptcert.plumbing import atomic_write, check_output, make_parser
from train.cli import add_settings_arguments, main_guard, parse_xi, settings_from_args, warn_xi, write_record
from train.settings import METHODS, SettingsError, from_dict, to_dict

RESUME_KIND = "adaptcert-resume"


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m train.run", __doc__)
    p.add_argument("--system", metavar="NAME|SPEC", help=f"plant: {', '.join(systems.names())} (default pendulum), "
                   "or a plant of your own as FILE.py:FUNCTION or MODULE:FUNCTION (FUNCTION() returns a systems.System)")
    p.add_argument("--method", choices=METHODS, help="what to train (default reptile)")
    p.add_argument("--xi", metavar="NAME=VALUE,...", help="task parameters for dlearning/lqr (others nominal)")
    p.add_argument("--out", required=True, help="checkpoint to write")
    p.add_argument("--resume", action="store_true", help="continue from <out>.resume if it exists")
    add_settings_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return main_guard(lambda: _run(args), args.threads)


def _run(args: argparse.Namespace) -> int:
    out = check_output(args.out)
    resume_path = out.with_name(out.name + ".resume")
    settings = settings_from_args(args, system=args.system, method=args.method)
    given_xi = parse_xi(args.xi)  # ({} when not given; an empty --xi is refused)
    if args.xi is not None:
        settings.xi = given_xi
    sysm = systems.get(settings.system)
    settings.system = sysm.source or sysm.name  # a spec made absolute, so the run can be resumed from anywhere
    sysm.xi(**settings.xi)  # validate names and physical sense before any work
    state = None
    if args.resume and resume_path.exists():
        try:
            data = torch.load(resume_path, map_location="cpu", weights_only=True)
        except Exception:  # corrupt, truncated, or objects that are not plain data (never unpickled)
            data = None
        if not isinstance(data, dict) or data.get("kind") != RESUME_KIND:
            raise SettingsError(f"{resume_path} is not a resume file (corrupt or from elsewhere); delete it to start afresh")
        settings = from_dict(data["settings"])
        state = learn.RunState.from_payload(data["state"])
        print(f"resuming from {resume_path} at iteration {state.done}", file=sys.stderr)

    def save_resume(st: learn.RunState, _record: dict) -> None:
        if settings.save_every > 0 and st.done % settings.save_every == 0:
            payload = {"kind": RESUME_KIND, "settings": to_dict(settings), "state": st.to_payload()}
            atomic_write(resume_path, lambda tmp: torch.save(payload, tmp))

    warn_xi(sysm, given_xi)
    t0 = time.perf_counter()
    progress = not args.no_progress
    if settings.method == "reptile":
        ckpt = learn.meta_train(settings, state, save_resume, progress)
    elif settings.method == "dlearning":
        ckpt = learn.dlearning(settings, state, save_resume, progress)
    else:
        ckpt = learn.lqr_checkpoint(settings)
    wall = time.perf_counter() - t0
    ckpt.meta["wall_seconds"] = wall
    ckpt.save(out)
    write_record(out, {"command": "train.run", "method": settings.method, "system": settings.system, "seed": settings.seed,
                       "wall_seconds": wall, "settings": to_dict(settings), "history": ckpt.meta.get("history", [])})
    if resume_path.exists():
        resume_path.unlink()
    print(f"wrote {out} ({settings.method}, {settings.system}, {wall:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
