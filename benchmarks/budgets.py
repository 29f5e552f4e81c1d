"""Budgets by boxes: the certified level as a function of the box budget, each budget certified
twice in fresh processes (the two certificates must agree: same rho, same boxes per stage), beside a
time-limited run; one JSON line per run, with the load average (1 min) before and after it.

  python benchmarks/budgets.py [--ckpt configs/ci/pendulum_adapted.pt] [--budgets 20000 100000 400000]
                               [--repeats 2] [--time-budget 45] [--out FILE] [-- extra certify.run options]

Each run is ``python -m certify.run --ckpt CKPT --quick --no-margins --quiet`` with ``--box-budget N``
(deterministic) or with the default time limits and ``--budget S`` (for comparison).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent


def one(ckpt: str, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = pathlib.Path(d) / "cert.json"
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "certify.run", "--ckpt", ckpt, "--out", str(out), "--quick", "--no-margins", "--quiet",
               "--threads", "1", *extra]
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        doc = json.loads(out.read_text())
    bud = doc["identity"]["budget"]
    return {"ckpt": ckpt, "options": extra, "rho": doc["figures"]["roa.rho"]["value"],
            "evidence": doc["figures"]["roa.rho"]["evidence"], "rho0": doc["figures"].get("roa.rho0", {}).get("value"),
            "levels": [[e["rho"], e["decrease"]] for e in doc["details"]["roa"]["bisection"]],
            "budget": bud["kind"], "boxes": bud["boxes"], "used": bud["used"], "used_by_stage": bud["used_by_stage"],
            "spent_in": bud["spent_in"], "wall_s": round(wall, 1), "load_before": round(load0, 2),
            "load_after": round(os.getloadavg()[0], 2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", default="configs/ci/pendulum_adapted.pt")
    p.add_argument("--budgets", type=int, nargs="+", default=[20_000, 100_000, 400_000])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--time-budget", type=float, nargs="*", default=[45.0], help="time-limited runs for comparison")
    p.add_argument("--out", help="append the JSON lines to this file")
    p.add_argument("extra", nargs="*", help="further certify.run options (after --)")
    args = p.parse_args(argv)
    rows = []
    for n in args.budgets:
        for _ in range(args.repeats):
            rows.append(one(args.ckpt, ["--box-budget", str(n), *args.extra]))
            print(json.dumps(rows[-1]), flush=True)
    for s in args.time_budget:
        for _ in range(args.repeats):
            rows.append(one(args.ckpt, ["--budget", str(s), *args.extra]))
            print(json.dumps(rows[-1]), flush=True)
    if args.out:
        with open(args.out, "a", encoding="utf-8") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in rows)
    print("\n| budget | rho (evidence) | boxes used (by stage) | wall s | load avg before/after |")
    print("|---|---|---|---|---|")
    for r in rows:
        what = f"{r['boxes']} boxes" if r["boxes"] is not None else f"time ({' '.join(r['options'])})"
        print(f"| {what} | {r['rho']:.6g} ({r['evidence']}) | {r['used']} {r['used_by_stage']} | {r['wall_s']} | "
              f"{r['load_before']} / {r['load_after']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
