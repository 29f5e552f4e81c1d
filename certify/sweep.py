"""python -m certify.sweep: certify one checkpoint over a family of plants (a certificate per task, a summary, a map).

Examples:
  python -m certify.sweep --ckpt meta.pt --system pendulum --grid m=0.5:3:11,b=0.2:1:5 --out sweep
  python -m certify.sweep --ckpt meta.pt --grid m=0.5:3:6,L=1 --sample 10 --ood --adapt 2 --out sweep
  python -m certify.sweep --ckpt meta.pt --grid m=0.5:3:11 --executor ray --address head:6379 --out sweep
--grid NAME=LO:HI:N,... spans N evenly spaced values of each named parameter (NAME=VALUE fixes one);
parameters not named keep the checkpoint's xi (or the nominal one). --sample N adds N plants drawn
uniformly from the training box (seeded), --ood the system's in-range and OOD test configurations.
Each task (one xi) optionally adapts the checkpoint K iterations (--adapt K, seed --seed), then
certifies the closed loop with certify.run's settings (--quick, --budget, --no-time-limits, ...).

OUT gets certificates/<task>.cert.json (and <task>.pt when adapting), summary.json, summary.csv
(xi, verified rho, certified and simulated volume fractions, evidence, seconds) and map.html (the
certified volume fraction over two parameters, --map X,Y; failed and undecided tasks marked).
Rerunning the same command computes only the tasks without a certificate of this checkpoint hash
and these settings (each certificate is written atomically, so a killed sweep loses at most the
tasks that were running). Exit status 0 when every task has a certificate (whatever it proves),
1 when a task failed (the others finish; the summary names the error), 2 on bad input (one line on
stderr, nothing written).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import io
import json
import pathlib
import sys
import time
from dataclasses import dataclass

import torch

import systems
from adaptcert import executors
from adaptcert.plumbing import (UsageError, add_common_arguments, add_jobs_argument, check_number, code_version, jobs,
                                make_parser, progress_printer, run_main, sha256, write_text)
from certify import run as certify_run
from certify.api import CertifySettings, certify_loop, closed_loop
from certify.certificate.document import Name
from certify.bounds.graph import UnsupportedOperation

#: certify.run's options that set the certification (its parser defines them once)
CERTIFY_OPTIONS = ("time", "dt", "seed", "budget", "no_margins", "margins_domain", "margins_scale", "quick", "no_time_limits", "no_core", "bounds",
                   "reach", "reach_boxes", "box_budget", "stage_budget", "budget_file", "device")
CERT_DIR = "certificates"
#: seconds one task takes at --quick on the 2-core project machine (process start, certify), for the estimate
EXPECTED_SECONDS = {"quick": 12.0, "full": 60.0, "adapt_iteration": 2.0}
FIELDS = ("task", "source", "status", "rho", "rho_evidence", "volume_fraction", "volume_evidence", "empirical_fraction",
          "rho_upper", "ratio", "seconds", "certificate", "error")


@dataclass(frozen=True)
class SweepSettings:
    """What every task of a sweep runs with (recorded in the summary; part of each task's key)."""

    certify: CertifySettings = CertifySettings()
    adapt: int = 0  # D-learning iterations on each task before certifying
    seed: int = 0  # of the adaptation data (the certification's seeds are in ``certify``)
    time: str = "continuous"
    dt: float | None = None


@dataclass(frozen=True)
class Task:
    """One plant of the sweep: its id (the file stem), xi, and where it came from (grid, sample, a named test)."""

    id: str
    xi: tuple[float, ...]
    source: str


# ---- the tasks ----------------------------------------------------------------------------------
def parse_grid(text: str, params) -> dict[str, list[float]]:
    """``m=0.5:3:11,b=0.2`` -> {"m": [0.5, 0.75, ..., 3.0], "b": [0.2]}; UsageError naming the mistake."""
    out: dict[str, list[float]] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, spec = (s.strip() for s in part.partition("="))
        if not sep or not name or not spec:
            raise UsageError(f"--grid expects NAME=LO:HI:N or NAME=VALUE, got {part!r}")
        if name not in params.names:
            raise UsageError(f"--grid: unknown parameter {name!r}; valid: {', '.join(params.names)}")
        if name in out:
            raise UsageError(f"--grid names {name} twice")
        fields = spec.split(":")
        if len(fields) not in (1, 3):
            raise UsageError(f"--grid {name}: expected LO:HI:N or one value, got {spec!r}")
        values = []
        for what, f in zip(("LO", "HI") if len(fields) == 3 else ("value",), fields):
            try:
                values.append(check_number(f"--grid {name} {what}", float(f)))
            except ValueError as err:
                if isinstance(err, UsageError):
                    raise
                raise UsageError(f"--grid {name}: {what} is not a number: {f!r}") from None
        if len(fields) == 1:
            out[name] = values
            continue
        try:
            n = int(fields[2])
        except ValueError:
            raise UsageError(f"--grid {name}: the number of points must be a positive integer; got {fields[2]!r}") from None
        lo, hi = values
        if n < 1:
            raise UsageError(f"--grid {name}: the number of points must be a positive integer; got {n}")
        if lo > hi or (n == 1 and lo != hi):
            raise UsageError(f"--grid {name}: need LO <= HI (and LO == HI for one point); got {lo:g}:{hi:g}:{n}")
        out[name] = [lo] if n == 1 else [float(v) for v in torch.linspace(lo, hi, n, dtype=torch.float64)]
    if not out:
        raise UsageError("--grid is empty; give NAME=LO:HI:N pairs, e.g. --grid m=0.5:3:11")
    return out


def task_id(names, xi) -> str:
    return "_".join(f"{n}{v:.6g}" for n, v in zip(names, xi))


def plan(sysm: systems.System, base_xi: torch.Tensor, grid: dict[str, list[float]] | None, sample: int, seed: int,
         tests: bool) -> list[Task]:
    """The sweep's tasks: the grid's product, ``sample`` plants from the training box, the named
    test configurations; each xi checked physical (UsageError naming the parameter), duplicates once."""
    names = sysm.params.names
    tasks: dict[str, Task] = {}

    def add(xi: torch.Tensor, source: str) -> None:
        try:
            sysm.params.check(xi)
        except ValueError as err:
            raise UsageError(f"{source}: {err}") from None
        values = tuple(float(v) for v in xi)
        tid = task_id(names, values)
        tasks.setdefault(tid, Task(tid, values, source))

    if grid:
        axes = [grid.get(n, [float(base_xi[i])]) for i, n in enumerate(names)]
        for point in torch.cartesian_prod(*(torch.tensor(a, dtype=torch.float64) for a in axes)).reshape(-1, len(names)):
            add(point, "--grid")
    if sample:
        for xi in sysm.params.sample(sample, torch.Generator().manual_seed(seed)):
            add(xi, "sample")
    if tests:
        for label, xi in {**sysm.params.in_range, **sysm.params.ood}.items():
            add(xi.to(torch.float64), label)
    return list(tasks.values())


def task_key(ckpt_sha: str, task: Task, settings: SweepSettings) -> str:
    """What a certificate must match to be reused: the checkpoint's hash, xi and every setting."""
    blob = json.dumps({"checkpoint": ckpt_sha, "xi": [repr(v) for v in task.xi], "settings": dataclasses.asdict(settings)},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


# ---- one task (in a worker process) -------------------------------------------------------------
def certify_task(workdir: pathlib.Path, task: Task, settings: SweepSettings, key: str, ckpt_path: str) -> dict:
    """Adapt (``settings.adapt`` iterations) and certify one task; writes ``<id>.cert.json`` (and
    ``<id>.pt`` when adapting) into ``workdir`` and returns the summary row."""
    from train import learn
    from train.checkpoint import load

    ckpt = load(workdir / "checkpoint.pt")
    xi = torch.tensor(task.xi, dtype=torch.float64)
    ident = {"path": ckpt_path, "sha256": ckpt.meta.get("sha256"), "method": ckpt.meta.get("method"),
             "seed": ckpt.meta.get("seed"), "code_version": ckpt.meta.get("code_version"),
             "xi": None if ckpt.xi is None else ckpt.xi.tolist()}
    t0 = time.perf_counter()
    if settings.adapt > 0:
        adapted = learn.adapt(ckpt, xi, settings.adapt, seed=settings.seed)
        adapted.save(workdir / f"{task.id}.pt")
        ckpt = load(workdir / f"{task.id}.pt")  # its hash goes into the certificate
        ident = {"path": f"{task.id}.pt", "sha256": ckpt.meta["sha256"], "method": "adapted", "seed": settings.seed,
                 "source": ident}
    ident["sweep"] = {"key": key, "task": task.id, "source": task.source, "adapt": settings.adapt,
                      "adapt_seed": settings.seed, "adapt_seconds": time.perf_counter() - t0}
    cl = closed_loop(ckpt.V, ckpt.pi, ckpt.system, xi, time=settings.time, dt=settings.dt)
    cert = certify_loop(cl, D=ckpt.D, settings=settings.certify, checkpoint=ident)
    path = workdir / f"{task.id}.cert.json"
    cert.save(path)
    return row(json.loads(path.read_text()), task)


def row(cert: dict, task: Task) -> dict:
    """A task's summary row from its certificate (the same whether computed now or reused)."""
    figs = cert["figures"]

    def value(name):
        return (figs.get(name) or {}).get("value")

    rho_ev = figs[Name.RHO]["evidence"]
    sweep = cert["identity"]["checkpoint"]["sweep"]
    return {"task": task.id, "xi": dict(zip(cert["identity"]["xi"], task.xi)), "source": task.source, "status": rho_ev,
            "rho": value(Name.RHO), "rho_evidence": rho_ev, "volume_fraction": value(Name.VOLUME),
            "volume_evidence": figs[Name.VOLUME]["evidence"], "empirical_fraction": value(Name.EMPIRICAL),
            "rho_upper": value(Name.RHO_UPPER), "ratio": cert.get("derived", {}).get(Name.RATIO, {}).get("value"),
            "seconds": cert["identity"]["wall_time"] + sweep.get("adapt_seconds", 0.0),
            "certificate": f"{CERT_DIR}/{task.id}.cert.json", "error": None}


def reusable(path: pathlib.Path, key: str) -> dict | None:
    """The certificate at ``path`` if it is complete JSON made for ``key``, else None."""
    try:
        cert = json.loads(path.read_text())
        return cert if cert["identity"]["checkpoint"]["sweep"]["key"] == key else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


# ---- the summary ---------------------------------------------------------------------------------
def to_csv(rows: list[dict], names) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([FIELDS[0], *names, *FIELDS[1:]])
    for r in rows:
        w.writerow([r["task"], *(repr(r["xi"][n]) for n in names), *("" if r.get(f) is None else r[f] for f in FIELDS[1:])])
    return buf.getvalue()


def write_summary(out: pathlib.Path, summary: dict, names) -> None:
    write_text(out / "summary.json", json.dumps(summary, indent=1, allow_nan=False))
    write_text(out / "summary.csv", to_csv(summary["rows"], names))


# ---- the command --------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m certify.sweep", __doc__)
    p.add_argument("--ckpt", required=True, help="checkpoint (meta, D-learning or adapted)")
    p.add_argument("--system", metavar="NAME", help="plant family; must match the checkpoint's")
    p.add_argument("--grid", metavar="NAME=LO:HI:N,...", help="parameters to span (NAME=VALUE fixes one)")
    p.add_argument("--sample", type=int, default=0, metavar="N", help="also N plants drawn uniformly from the training box")
    p.add_argument("--ood", action="store_true", help="also the system's in-range and OOD test configurations")
    p.add_argument("--adapt", type=int, default=0, metavar="K", help="D-learning iterations on each task before certifying (default 0)")
    p.add_argument("--map", metavar="X,Y", help="the map's two axes (default: the grid's two most varied parameters)")
    p.add_argument("--out", required=True, help="output folder (created; reused by a rerun)")
    src = certify_run.build_parser()  # certify.run's certification options, defined there once
    group = p.add_argument_group("certification (as certify.run)")
    for action in src._actions:
        if action.dest in CERTIFY_OPTIONS:
            group._add_action(action)
    add_jobs_argument(p, "tasks")
    executors.add_executor_arguments(p)
    add_common_arguments(p)
    return p


def _map_axes(text: str | None, grid: dict | None, names) -> tuple[str, str]:
    if text:
        axes = tuple(a.strip() for a in text.split(","))
        if len(axes) != 2 or any(a not in names for a in axes) or axes[0] == axes[1]:
            raise UsageError(f"--map must name two different parameters of {', '.join(names)}; got {text!r}")
        return axes  # type: ignore[return-value]
    ranked = sorted(names, key=lambda n: -len((grid or {}).get(n, [])))
    return ranked[0], ranked[1]


def _run(args: argparse.Namespace, argv: list[str]) -> int:
    from train.checkpoint import load  # a CLI may read checkpoints; certify's library code never does

    certify_run.check_numbers(args)
    check_number("--sample", args.sample, 0)
    check_number("--adapt", args.adapt, 0)
    n_jobs = jobs(args.jobs)
    ex = executors.check(executors.ExecutorSettings(args.executor, n_jobs, args.address, args.threads or 1))
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out must be a folder: {out} is a file")
    if not out.parent.is_dir():
        raise UsageError(f"folder does not exist: {out.parent}")
    if not (args.grid or args.sample or args.ood):
        raise UsageError("nothing to sweep: give --grid, --sample N or --ood")
    expected = systems.get(args.system).name if args.system is not None else None
    ckpt = load(args.ckpt, system=expected)
    sysm = ckpt.system
    if args.adapt and (ckpt.D is None or ckpt.meta.get("method") == "lqr"):
        raise UsageError(f"--adapt: {args.ckpt} has no learned networks to adapt (an LQR checkpoint)")
    names = sysm.params.names
    grid = parse_grid(args.grid, sysm.params) if args.grid else None
    axes = _map_axes(args.map, grid, names)
    base = (ckpt.xi if ckpt.xi is not None else sysm.params.nominal).to(torch.float64)
    tasks = plan(sysm, base, grid, args.sample, args.seed, args.ood)
    settings = SweepSettings(certify=certify_run.settings_from_args(args), adapt=args.adapt, seed=args.seed,
                             time=args.time, dt=args.dt)
    ckpt_sha = sha256(args.ckpt)
    say = progress_printer(not args.no_progress)

    # -- all input checked: from here on files are written
    certs = out / CERT_DIR
    certs.mkdir(parents=True, exist_ok=True)
    keys = {t.id: task_key(ckpt_sha, t, settings) for t in tasks}
    rows: dict[str, dict] = {}
    for t in tasks:
        cert = reusable(certs / f"{t.id}.cert.json", keys[t.id])
        if cert is not None:
            rows[t.id] = row(cert, t)
    todo = [t for t in tasks if t.id not in rows]
    say(f"{len(tasks)} task(s): {len(rows)} with a certificate of this checkpoint and these settings, {len(todo)} to run")
    per_task = EXPECTED_SECONDS["quick" if args.quick else "full"] + args.adapt * EXPECTED_SECONDS["adapt_iteration"]
    data = pathlib.Path(args.ckpt).read_bytes()
    work = [executors.Job(t.id, certify_task, (t, settings, keys[t.id], str(args.ckpt)), {"checkpoint.pt": data}, per_task)
            for t in todo]
    by_id = {t.id: t for t in tasks}
    t0 = time.perf_counter()
    failed = 0
    summary = {"command": "certify.sweep", "argv": argv, "system": sysm.name, "names": list(names),
               "checkpoint": {"path": str(args.ckpt), "sha256": ckpt_sha}, "settings": dataclasses.asdict(settings),
               "seed": args.seed, "code_version": code_version(), "grid": grid, "map_axes": list(axes),
               "training_box": {n: [float(lo), float(hi)] for n, lo, hi in zip(names, sysm.params.low, sysm.params.high)},
               "executor": {"kind": ex.kind, "workers": ex.workers, "address": ex.address}}
    for outcome in executors.run(work, ex, say):
        task = by_id[outcome.name]
        if outcome.ok:
            # the certificate last: it marks the task done
            files = dict(sorted(outcome.files.items(), key=lambda kv: kv[0].endswith(".cert.json")))
            executors.save_files(dataclasses.replace(outcome, files=files), certs)
            rows[task.id] = outcome.value
        else:
            failed += 1
            say(outcome.detail.rstrip())
            rows[task.id] = {"task": task.id, "xi": dict(zip(names, task.xi)), "source": task.source, "status": "failed",
                             "error": outcome.error, "seconds": outcome.seconds}
    summary.update({"wall_seconds": time.perf_counter() - t0, "computed": len(todo) - failed, "reused": len(tasks) - len(todo),
                    "failed": failed, "rows": [rows[t.id] for t in tasks]})
    write_summary(out, summary, names)
    from reports.sweep import write_map  # a CLI may render; certify's library code never does

    path = write_map(summary, out / "map.html")
    counts = {s: sum(r["status"] == s for r in summary["rows"]) for s in ("verified", "undecided", "falsified", "failed")}
    print(f"wrote {out}/summary.json, summary.csv and {path.name}: {len(tasks)} tasks ("
          + ", ".join(f"{n} {s}" for s, n in counts.items() if n) + f"), {summary['wall_seconds']:.1f} s")
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    return run_main(lambda: _run(args, argv), errors=(UnsupportedOperation,), threads=args.threads, out_arg=args.out)


if __name__ == "__main__":
    from certify import sweep  # the tasks' function and types by their importable name, for the workers

    sys.exit(sweep.main())
