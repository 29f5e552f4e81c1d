"""The checker on the shell proof's saturation leaves: a fixed-level shell proof of the car LQR loop
(results/certificates/car_lqr.pt, continuous time, the saturation split on), recorded as its
z-partition, then re-proven by :func:`certify.check.claims.shell.check_shell_decrease` (the checker's own
split, :mod:`certify.check.claims.sat`) for the decrease Vdot + kappa V < 0, kappa = 0, on
{x in box : rho0 <= V <= rho}. One JSON line: the search's status, boxes, seconds and leaves per rule,
the checker's verdict and seconds, and the load average.

  python benchmarks/check_sat.py [--rho 0.24] [--rho0 0.2] [--limit 600] [--out FILE.jsonl]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import pathlib
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parent.parent


@dataclasses.dataclass(frozen=True)
class CheckSatSettings:
    """The level rho, the inner level rho0 and the search's seconds."""

    rho: float = 0.24
    rho0: float = 0.2
    limit: float = 600.0
    out: str | None = None


def run(st: CheckSatSettings) -> dict:
    from certify import check
    from certify.check.claims import shell as check_shell
    from certify.api import closed_loop
    from certify.search.decrease import Decrease
    from certify.search.shell import SHELL_RULES, ShellSettings, prove_shell
    from train.checkpoint import load

    ck = load(ROOT / "results" / "certificates" / "car_lqr.pt")
    s = ck.system
    prop = Decrease(closed_loop(ck.V, ck.pi, s, ck.xi))
    t0 = time.perf_counter()
    r = prove_shell(prop, st.rho, st.rho0, ShellSettings(time_limit=st.limit, max_boxes=2_000_000, fallback=False), record=True)
    row = {"plant": "car", "rho": st.rho, "rho0": st.rho0, "search": r.status, "n_boxes": r.n_boxes,
           "search_seconds": time.perf_counter() - t0}
    if r.z_tree is not None:
        lo, hi, codes, cuts = r.z_tree
        row["leaf_rules"] = {k: int((codes == check.LEAF_BASE + v).sum()) for k, v in SHELL_RULES.items()}
        loop = check.Loop(s, check.network(ck.V, "V"), check.network(ck.pi, "pi"), ck.xi.numpy(),
                          (s.u_low.double().numpy(), s.u_high.double().numpy()))
        arrays = {"decrease.W": r.W, "decrease.root": np.stack([lo, hi]), "decrease.tree": codes, "decrease.cuts": cuts}
        blo, bhi = (b.double().numpy().reshape(-1) for b in s.box)
        rep = check.Report()
        t1 = time.perf_counter()
        check_shell.check_shell_decrease(rep, "decrease", loop, loop.V.S, arrays, {"rules": dict(SHELL_RULES)},
                                         st.rho, st.rho0, 0.0, blo, bhi)
        row.update(check=rep.status, check_seconds=time.perf_counter() - t1, check_text=rep.text().splitlines()[0])
    row.update(load_average=os.getloadavg(), date=f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M}")
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    d = CheckSatSettings()
    p.add_argument("--rho", type=float, default=d.rho)
    p.add_argument("--rho0", type=float, default=d.rho0)
    p.add_argument("--limit", type=float, default=d.limit, help="seconds of the shell proof")
    p.add_argument("--out", help="append the JSON line to this file (atomically rewritten)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    if not (0 < a.rho0 < a.rho) or not a.limit > 0 or a.threads < 1:
        print("check_sat: need 0 < rho0 < rho, limit > 0 and threads >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    row = run(CheckSatSettings(a.rho, a.rho0, a.limit, a.out))
    line = json.dumps(row)
    print(line, flush=True)
    if a.out:
        out = pathlib.Path(a.out)
        old = out.read_text() if out.exists() else ""
        tmp = out.with_suffix(out.suffix + ".tmp")
        tmp.write_text(old + line + "\n")
        os.replace(tmp, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
