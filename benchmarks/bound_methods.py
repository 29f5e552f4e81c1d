"""Bound methods compared on the LQR closed loops: python benchmarks/bound_methods.py

For each plant (pendulum, PVTOL, car, UAV; LQR checkpoints: the pendulum's is made with
``python -m train.run --system pendulum --method lqr`` into --ckpt-dir when missing, the others are
results/certificates/*_lqr.pt) and each method (interval, mean_value, linear) it measures, on
the decrease condition g = Vdot + kappa V (``--times discrete``: V(x+) - (1 - kappa) V(x), with the
excursion of x+) of the quadratic V:

1. ``throughput``: boxes per second of ``Decrease.bounds`` on a batch of random boxes (1% of the
   level set's bounding box, inside it);
2. ``width``: the width of the bound of g on fixed boxes of decreasing size around one fixed state
   of the shell, and its ratio to the sampled range of g on the box (>= the overestimation);
3. ``bab``: branch-and-bound on one fixed claim, the decrease on the shell
   {shell_lo L <= V <= shell_hi L} with L the system's level (``--level``; by default the
   certified level of results/certificates/<system>_lqr.cert.json, 0.02 for the pendulum),
   over the level set's bounding box: status, boxes needed, seconds, boxes per second; and
   ``bab_patch``: the same shell within a box around the fixed state of 2. (``--patch`` times the
   level set's box; a claim small enough for every method to prove, so boxes needed compare).

One JSON line per figure on stdout and in results/bound_methods_<date>.jsonl (``--out``), and
a table at the end. Single-threaded; wall times depend on the machine's load (reported per row).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

import certify  # noqa: F401  (registers the dynamics backend)
from certify.api import closed_loop
from certify.search.bab import BaBSettings, branch_and_bound
from certify.search.decrease import Decrease
from certify.bounds.intervals import DTYPE, Interval
from certify.bounds.quadratic import quadratic_form, quadratic_region_box

ROOT = Path(__file__).resolve().parents[1]
CERTS = ROOT / "results" / "certificates"
SYSTEMS = ("pendulum", "pvtol", "car", "uav")
METHODS = ("interval", "mean_value", "linear")


@dataclass(frozen=True)
class Settings:
    """What to measure (every field has a --flag of the same name, dashes for underscores)."""

    systems: tuple[str, ...] = SYSTEMS
    methods: tuple[str, ...] = METHODS
    figures: tuple[str, ...] = ("throughput", "width", "bab")
    times: tuple[str, ...] = ("continuous",)
    kappa: float = 0.0
    #: throughput: boxes per batch, timed repetitions, box size relative to the level set's box
    batch: int = 1024
    reps: int = 3
    rel_width: float = 0.01
    #: width scaling: box half-widths relative to the level set's box
    widths: tuple[float, ...] = (0.1, 0.03, 0.01, 0.003, 0.001)
    #: the branch-and-bound claim: shell_lo L <= V <= shell_hi L, and its budgets per method
    shell_lo: float = 1.0
    shell_hi: float = 1.5
    level: tuple[float, ...] = ()
    #: the patch claim: the same shell within a box of this relative half-width around the fixed state
    patch: float = 0.05
    bab_time: float = 60.0
    bab_boxes: int = 2_000_000
    bab_batch: int = 2048
    seed: int = 0
    ckpt_dir: str = "/tmp/adaptcert_bound_methods"
    out: str = ""


def emit(row: dict, sink) -> None:
    line = json.dumps(row)
    print(line, flush=True)
    sink.append(line)


def load_average() -> float:
    return round(os.getloadavg()[0], 2)


def checkpoint(name: str, ckpt_dir: Path) -> Path:
    """The system's LQR checkpoint (made with train.run for the pendulum when missing)."""
    path = CERTS / f"{name}_lqr.pt"
    if path.is_file():
        return path
    path = ckpt_dir / f"{name}_lqr.pt"
    if not path.is_file():
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "train.run", "--system", name, "--method", "lqr", "--out", str(path)],
                       check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return path


#: the level L of a system without a stored certificate: the pendulum LQR loop's V reaches the box
#: faces at 0.035 and its decrease first fails (200 000 samples) at V = 0.047
DEFAULT_LEVEL = {"pendulum": 0.02}


def certified_level(name: str) -> float:
    """The certified rho of the system's LQR certificate (DEFAULT_LEVEL where there is none)."""
    path = CERTS / f"{name}_lqr.cert.json"
    if not path.is_file():
        return DEFAULT_LEVEL.get(name, 1.0)
    roa = json.loads(path.read_text())["figures"]["roa.rho"]
    return float(roa["value"])


def random_boxes(region: Interval, n: int, rel: float, gen: torch.Generator) -> Interval:
    lo, hi = region.lo.reshape(-1), region.hi.reshape(-1)
    c = lo + (hi - lo) * torch.rand(n, lo.numel(), generator=gen, dtype=DTYPE)
    half = 0.5 * rel * (hi - lo)
    return Interval(torch.maximum(c - half, lo), torch.minimum(c + half, hi))


def shell_state(S: torch.Tensor, level: float, gen: torch.Generator) -> torch.Tensor:
    """A fixed state with V = level (a random direction scaled onto the level set)."""
    d = torch.randn(S.shape[0], generator=gen, dtype=DTYPE)
    return d * math.sqrt(level / float(d @ S @ d))


class Within:
    """A property searched over a smaller domain (the claim's own domain, e.g. the excursion target
    of discrete time, stays the property's)."""

    def __init__(self, prop, domain: Interval):
        self.prop, self.domain = prop, domain

    def bounds(self, box: Interval, method: str):
        return self.prop.bounds(box, method)

    def evaluate(self, x: torch.Tensor, create_graph: bool = False):
        return self.prop.evaluate(x, create_graph)


def run_system(name: str, time_: str, st: Settings, sink: list) -> list[dict]:
    from train.checkpoint import load  # a benchmark reads checkpoints; certify's library code never does

    ckpt = load(checkpoint(name, Path(st.ckpt_dir)), system=name)
    xi = ckpt.xi if ckpt.xi is not None else ckpt.system.params.nominal
    cl = closed_loop(ckpt.V, ckpt.pi, ckpt.system, xi, time=time_)
    Q = quadratic_form(cl)
    if Q is None:
        raise SystemExit(f"{name}: the checkpoint's V is not quadratic")
    i = SYSTEMS.index(name) if name in SYSTEMS else 0
    L = st.level[i] if len(st.level) > i else certified_level(name)
    rho0, rho = st.shell_lo * L, st.shell_hi * L
    region = quadratic_region_box(Q.S, rho, cl.box, Q.err) or cl.box
    prop = Decrease(cl, kappa=st.kappa, domain=region)
    gen = torch.Generator().manual_seed(st.seed)
    rows = []
    common = {"system": name, "n_x": cl.n_x, "time": time_, "threads": torch.get_num_threads()}
    # 1. throughput
    box = random_boxes(region, st.batch, st.rel_width, gen)
    for method in st.methods if "throughput" in st.figures else ():
        prop.bounds(box[:8], method)  # warm-up
        t = time.perf_counter()
        for _ in range(st.reps):
            prop.bounds(box, method)
        dt = (time.perf_counter() - t) / st.reps
        emit({**common, "figure": "throughput", "method": method, "batch": st.batch, "rel_width": st.rel_width,
              "boxes_per_s": round(st.batch / dt, 1), "load_avg": load_average()}, sink)
    # 2. width of the bound of g on boxes of decreasing size around one state of the shell
    S = torch.as_tensor(Q.S, dtype=DTYPE)
    x0 = shell_state(S, 0.5 * (rho0 + rho), gen)
    half_region = 0.5 * (region.hi.reshape(-1) - region.lo.reshape(-1))
    for w in st.widths if "width" in st.figures else ():
        B = Interval((x0 - w * half_region)[None], (x0 + w * half_region)[None])
        pts = B.lo + (B.hi - B.lo) * torch.rand(4096, x0.numel(), generator=gen, dtype=DTYPE)
        _, g = prop.evaluate(pts)
        seen = float(g.max() - g.min())
        for method in st.methods:
            _, G = prop.bounds(B, method)
            width = float(G.hi[0] - G.lo[0])
            emit({**common, "figure": "width", "method": method, "rel_half_width": w, "g_width": width,
                  "sampled_range": seen, "ratio": width / seen if seen > 0 else None}, sink)
    # 3. branch-and-bound on the shell, and on a patch of it (a box around the fixed state)
    patch = Interval(torch.maximum(x0 - st.patch * half_region, region.lo.reshape(-1)),
                     torch.minimum(x0 + st.patch * half_region, region.hi.reshape(-1)))
    claims = [("bab", prop), ("bab_patch", Within(prop, patch))]
    for (figure, claim), method in ((c, m) for c in claims for m in st.methods if c[0].split("_")[0] in st.figures):
        bab = BaBSettings(method=method, time_limit=st.bab_time, max_boxes=st.bab_boxes, batch_size=st.bab_batch,
                          seed=st.seed)
        r = branch_and_bound(claim, rho, rho0, bab)
        row = {**common, "figure": figure, "method": method, "rho0": rho0, "rho": rho, "status": r.status,
               "boxes": r.n_boxes, "seconds": round(r.wall_time, 2), "boxes_per_s": round(r.n_boxes / max(r.wall_time, 1e-9), 1),
               "undecided_fraction": r.undecided_fraction, "proven_fraction": r.proven_fraction,
               "time_limit": st.bab_time, "max_boxes": st.bab_boxes, "load_avg": load_average(),
               **({"patch": st.patch} if figure == "bab_patch" else {})}
        emit(row, sink)
        rows.append(row)
    return rows


def table(lines: list[str]) -> str:
    rows = [json.loads(s) for s in lines]
    out = ["system   time  method      claim     boxes/s(batch)   BaB status   boxes      s       BaB boxes/s  undecided  "
           "width ratio (per rel. half-width)"]
    for name, time_ in dict.fromkeys((r["system"], r["time"]) for r in rows):
        for m in dict.fromkeys(r["method"] for r in rows if r["system"] == name):
            pick = [r for r in rows if r["system"] == name and r["method"] == m and r["time"] == time_]
            tp = next((r["boxes_per_s"] for r in pick if r["figure"] == "throughput"), None)
            ratios = " ".join(f"{r['rel_half_width']:g}:{r['ratio']:.3g}" for r in pick if r["figure"] == "width" and r["ratio"])
            for fig in ("bab", "bab_patch"):
                bab = next((r for r in pick if r["figure"] == fig), None)
                b = (f"{bab['status']:<11}  {bab['boxes']:<9}  {bab['seconds']:<6}  {bab['boxes_per_s']:<11}  "
                     f"{bab['undecided_fraction']:<9.3g}" if bab else "-")
                out.append(f"{name:<8} {time_[:4]:<5} {m:<11} {fig:<9} {tp!s:<16} {b}  {ratios if fig == 'bab' else ''}")
    return "\n".join(out)


def parse(argv: list[str] | None) -> Settings:
    p = argparse.ArgumentParser(prog="python benchmarks/bound_methods.py", description=__doc__.split("\n\n")[0])
    for f in dataclasses.fields(Settings):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        if isinstance(default, tuple):
            kind = float if f.name in ("widths", "level") else str
            p.add_argument(flag, nargs="*", type=kind, default=default)
        else:
            p.add_argument(flag, type=type(default), default=default)
    args = vars(p.parse_args(argv))
    st = Settings(**{k: tuple(v) if isinstance(v, list) else v for k, v in args.items()})
    bad = [s for s in st.systems if s not in SYSTEMS] + [m for m in st.methods if m not in METHODS]
    bad += [t for t in st.times if t not in ("continuous", "discrete")]
    if bad:
        p.exit(2, f"bound_methods: unknown system, method or time {bad}\n")
    return st


def main(argv: list[str] | None = None) -> int:
    st = parse(argv)
    torch.set_num_threads(1)
    out = Path(st.out) if st.out else ROOT / "results" / f"bound_methods_{datetime.date.today():%Y-%m-%d}.jsonl"
    sink: list[str] = []
    for time_ in st.times:
        for name in st.systems:
            run_system(name, time_, st, sink)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text("\n".join(sink) + "\n")
    os.replace(tmp, out)  # atomic
    print(table(sink))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
