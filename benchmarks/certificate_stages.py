"""Wall time of each stage of a pendulum certificate, one JSON line per stage (and the total).

Certifies the CI checkpoint (configs/ci/pendulum_adapted.pt, default settings, one thread as
``certify.run`` uses) and times the gaps between the progress messages of ``certify_loop``:
margins, LMI, rho0, upper limit (IPOPT), bisection, volumes/simulation. The last line is the
total and the margins figures of the certificate (to compare runs: values must not move, verified
bounds may only tighten). Each stage line has wall-clock and process CPU seconds (median and runs).

  python benchmarks/certificate_stages.py [--repeat 3] [--ckpt configs/ci/pendulum_adapted.pt]
"""

from __future__ import annotations

import json
import pathlib
import statistics
import time

from adaptcert.plumbing import Parser, set_threads
from certify.api import CertifySettings, certify_loop, closed_loop

ROOT = pathlib.Path(__file__).resolve().parent.parent
#: (stage name, prefix of the progress message that *ends* it)
STAGES = (
    ("margins", "roa: region of attraction"),
    ("lmi", "roa: ellipsoid"),
    ("rho0", "roa: rho0 = "),
    ("upper_ipopt", "roa: upper rho"),
    ("bisection", "roa: certified rho"),
)


def stage_times(stamps: list[tuple[float, str]], total: float) -> dict[str, float]:
    """Seconds per stage from (time, message) pairs; volumes run from the last message to the end.
    Used twice: wall-clock and process CPU time (steadier on a shared machine)."""
    out, start = {}, 0.0
    for name, prefix in STAGES:
        end = next((t for t, m in stamps if m.startswith(prefix)), None)
        if end is None:
            continue
        out[name], start = end - start, end
    out["volumes_simulation"] = total - start
    out["total"] = total
    return out


def one_run(ckpt_path: pathlib.Path) -> tuple[dict[str, float], dict]:
    from train.checkpoint import load  # a benchmark may read checkpoints, like the CLIs

    ckpt = load(ckpt_path)
    cl = closed_loop(ckpt.V, ckpt.pi, ckpt.system, ckpt.xi)
    wall: list[tuple[float, str]] = []
    cpu: list[tuple[float, str]] = []
    t0, c0 = time.perf_counter(), time.process_time()

    def progress(m: str) -> None:
        wall.append((time.perf_counter() - t0, m))
        cpu.append((time.process_time() - c0, m))

    cert = certify_loop(cl, D=ckpt.D, settings=CertifySettings(), progress=progress)
    times = {"wall": stage_times(wall, time.perf_counter() - t0), "cpu": stage_times(cpu, time.process_time() - c0)}
    figures = {k: v for k, v in cert.document["figures"].items() if k.startswith("margins.")}
    return times, figures


def main() -> None:
    p = Parser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", type=pathlib.Path, default=ROOT / "configs/ci/pendulum_adapted.pt")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    set_threads(args.threads)
    runs = [one_run(args.ckpt) for _ in range(args.repeat)]
    for name in runs[0][0]["wall"]:
        row = {"stage": name}
        for clock in ("wall", "cpu"):
            vals = [r[0][clock][name] for r in runs]
            row[f"{clock}_median_s"] = round(statistics.median(vals), 3)
            row[f"{clock}_runs_s"] = [round(v, 3) for v in vals]
        print(json.dumps(row))
    margins = {k: {f: v.get(f) for f in ("value", "evidence", "n_boxes") if f in v} for k, v in runs[-1][1].items()}
    print(json.dumps({"margins_figures": margins}))


if __name__ == "__main__":
    main()
