"""certify.sweep: wall time with 1 and 2 workers, and a kill -9 mid-sweep followed by the same command.

Runs ``python -m certify.sweep`` on the committed quick meta checkpoint of results/sweep_pendulum
(the pendulum grid of the docs' map unless --grid says otherwise) in fresh temporary folders, once
per --jobs value, and prints one JSON line each (wall seconds, tasks, their verdicts). With
--kill-after N it then starts the sweep again in a fresh folder, kills it and its workers with
SIGKILL once N certificates exist, reruns the same command and prints how many tasks the rerun
computed and reused (the reused certificates' bytes unchanged).

  python benchmarks/sweep.py [--jobs 1 2] [--grid m=0.5:3:11,b=0.2:1:5] [--kill-after 5] [--executor ray]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
CKPT = ROOT / "results" / "sweep_pendulum" / "meta.pt"


def command(out: pathlib.Path, args: argparse.Namespace, jobs: int) -> list[str]:
    return [sys.executable, "-m", "certify.sweep", "--ckpt", str(CKPT), "--system", "pendulum", "--grid", args.grid,
            *(["--ood"] if args.ood else []), "--adapt", str(args.adapt), "--quick", "--no-time-limits", "--no-margins",
            "--jobs", str(jobs), "--executor", args.executor, "--no-progress", "--out", str(out)]


def timed(args: argparse.Namespace, jobs: int, tmp: pathlib.Path) -> dict:
    out = tmp / f"jobs{jobs}"
    t0 = time.perf_counter()
    run = subprocess.run(command(out, args, jobs), cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    counts = {s: sum(r["status"] == s for r in summary["rows"]) for s in ("verified", "undecided", "falsified", "failed")}
    return {"figure": "certify.sweep wall time", "workers": jobs, "executor": args.executor, "tasks": len(summary["rows"]),
            "wall_seconds": round(wall, 1), "exit": run.returncode, **counts, "grid": args.grid, "adapt": args.adapt,
            "load_average": os.getloadavg()}


def killed(args: argparse.Namespace, tmp: pathlib.Path) -> dict:
    out = tmp / "killed"
    certs = out / "certificates"
    proc = subprocess.Popen(command(out, args, max(args.jobs)), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    while len(list(certs.glob("*.cert.json"))) < args.kill_after and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {p.name: p.read_bytes() for p in certs.glob("*.cert.json")}
    t0 = time.perf_counter()
    subprocess.run(command(out, args, max(args.jobs)), cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    unchanged = all((certs / n).read_bytes() == b for n, b in before.items())
    return {"figure": "kill -9 mid-sweep, then the same command", "tasks": len(summary["rows"]),
            "certificates_at_kill": len(before), "rerun_computed": summary["computed"], "rerun_reused": summary["reused"],
            "rerun_failed": summary["failed"], "reused_unchanged": unchanged, "rerun_wall_seconds": round(wall, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    p.add_argument("--grid", default="m=0.5:3:11,b=0.2:1:5")
    p.add_argument("--ood", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--adapt", type=int, default=2)
    p.add_argument("--executor", default="process", choices=("process", "ray"))
    p.add_argument("--kill-after", type=int, default=0, metavar="N", help="also the kill -9 demonstration, after N certificates")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for jobs in args.jobs:
            print(json.dumps(timed(args, jobs, pathlib.Path(tmp))), flush=True)
        if args.kill_after:
            print(json.dumps(killed(args, pathlib.Path(tmp))), flush=True)


if __name__ == "__main__":
    main()
