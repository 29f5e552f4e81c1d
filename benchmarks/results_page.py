"""Write docs/results.md: the recorded benchmark figures as tables, with a few plots in docs/img/.

Reads what the benchmark scripts and the certification commands left under results/ (the JSON lines
files ``results/*.jsonl``, the committed certificates ``results/certificates/*.cert.json`` and the CI
baseline ``configs/ci/baseline.json``, the certificate sweep ``results/sweep_pendulum/`` and the
certified-adaptation run ``results/certified_adaptation_*.json``) and renders one Markdown page. It
computes nothing new: every number on the page is a recorded one, linked to the file it came from.
Missing files, unreadable lines and missing fields are skipped (a cell shows "-"), so the page can
be regenerated after any subset of the benchmarks was rerun.

  python -m benchmarks.results_page                # writes docs/results.md and docs/img/*.png
  python benchmarks/results_page.py --no-plots     # tables only
  python -m benchmarks.results_page --results results --out docs/results.md --img docs/img
  python -m benchmarks.results_page --check-links  # every relative link of README.md and docs/*.md resolves

Only the standard library and matplotlib (for the plots) are used; nothing of the project is imported.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import pathlib
import statistics
from typing import Any, Callable, Iterable

ROOT = pathlib.Path(__file__).resolve().parent.parent

#: the command that wrote each recorded file (from results/README.md), by file-name prefix
COMMANDS = {
    "benchmarks_2026-12-12b": "python benchmarks/main_command.py; python benchmarks/reptile_batched.py --tasks 8 --inner 1; "
                              "python benchmarks/reptile_vs_maml.py --K 1 2 5 10; python benchmarks/bounds.py",
    "benchmarks_2026-12-12": "python benchmarks/reptile_batched.py --tasks 8 --inner 1; python benchmarks/reptile_vs_maml.py --K 1 2 5 10",
    "check_times": "python benchmarks/check_times.py; python benchmarks/check_times.py --recorded",
    "reach": "python benchmarks/reach.py",
    "budgets": "python benchmarks/budgets.py --budgets 5000 25000 100000 --repeats 2 --time-budget 45",
    "bound_methods": "python benchmarks/bound_methods.py (--times discrete for the _discrete file)",
    "shell_levels": "python benchmarks/shell_levels.py --plants car uav pvtol",
    "face_levels": "python benchmarks/shell_levels.py --plants pvtol car --budget 240 --level-limit 60",
    "shell_speed": "python benchmarks/shell_levels.py --plants uav --levels 0.012 (and --plants car --levels 0.3)",
    "shell_stack": "python benchmarks/shell_levels.py --plants uav --levels 0.069 --stack 1.4142 (and --stack inf)",
    "shell_strength": "python benchmarks/shell_levels.py --plants car --levels 0.216 (with and without --no-split)",
    "cubic": "python benchmarks/shell_levels.py --plants uav --levels RHO --level-limit T --audit 0 (--no-cubic for before)",
    "third_order": "python benchmarks/third_order.py",
    "core_levels": "python benchmarks/core_levels.py",
    "dlearning_iteration": "python benchmarks/dlearning_iteration.py --repeats 3",
    "certified_adaptation": "python benchmarks/certified_adaptation.py",
    "sweep_pendulum": "python -m certify.sweep ... --out results/sweep_pendulum; python benchmarks/sweep.py --jobs 1 2",
}


# ---- reading -------------------------------------------------------------------------------------

def read_jsonl(path: pathlib.Path) -> list[dict]:
    """The JSON objects of a JSON lines file; blank and unreadable lines are skipped."""
    rows = []
    try:
        text = path.read_text()
    except OSError:
        return rows
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict):
            obj["_file"] = path.name
            rows.append(obj)
    return rows


def read_json(path: pathlib.Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def files(results: pathlib.Path, pattern: str) -> list[pathlib.Path]:
    return sorted(pathlib.Path(p) for p in glob.glob(str(results / pattern)))


def records(results: pathlib.Path, pattern: str, keep: Callable[[dict], bool] = lambda r: True) -> list[dict]:
    return [r for p in files(results, pattern) for r in read_jsonl(p) if keep(r)]


def get(row: Any, path: str, default: Any = None) -> Any:
    """``row["a"]["b"]`` for ``path = "a.b"``, or ``default`` where anything is missing."""
    cur = row
    for key in path.split("."):
        if not isinstance(cur, dict) or key not in cur:
            return default
        cur = cur[key]
    return cur


def num(v: Any) -> float | None:
    """A finite float, or None."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v) if math.isfinite(v) else None


# ---- Markdown --------------------------------------------------------------------------------------

def fmt(v: Any) -> str:
    if v is None or v == "":
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(fmt(x) for x in v) or "-"
    if isinstance(v, dict):
        return ", ".join(f"{k} {fmt(x)}" for k, x in v.items()) or "-"
    return str(v).replace("|", "\\|").replace("\n", " ")


Column = tuple[str, "str | Callable[[dict], Any]"]


def table(rows: Iterable[dict], columns: list[Column]) -> list[str]:
    rows = list(rows)
    if not rows:
        return ["(no records)", ""]
    out = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = []
        for _, key in columns:
            try:
                v = key(r) if callable(key) else get(r, key)
            except (KeyError, TypeError, ValueError, ZeroDivisionError):
                v = None
            cells.append(fmt(v))
        out.append("| " + " | ".join(cells) + " |")
    return out + [""]


class Page:
    """The page being written: its lines, where it lies (for relative links) and the plots."""

    def __init__(self, out: pathlib.Path, img: pathlib.Path, results: pathlib.Path, plots: bool):
        self.out, self.img, self.results, self.plots = out, img, results, plots
        self.lines: list[str] = []
        self.images: list[pathlib.Path] = []

    def link(self, path: pathlib.Path, text: str | None = None) -> str:
        rel = os.path.relpath(path, self.out.parent).replace(os.sep, "/")
        return f"[{text or path.name}]({rel})"

    def sources(self, paths: Iterable[pathlib.Path], key: str | None = None) -> None:
        paths = [p for p in paths if p.exists()]
        if paths:
            self.lines.append("Recorded in " + ", ".join(self.link(p) for p in paths) + ".")
        cmd = COMMANDS.get(key) if key else None
        if cmd:
            self.lines.append(f"Command: `{cmd}`.")
        self.lines.append("")

    def figure(self, name: str, draw: Callable[[Any], bool], caption: str) -> None:
        """Draw a plot into img/<name>.png with ``draw(ax) -> drawn?`` and link it."""
        if not self.plots:
            return
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            self.lines += [f"(plot {name} skipped: matplotlib is not installed)", ""]
            return
        fig, ax = plt.subplots(figsize=(7.0, 3.8))
        try:
            drawn = draw(ax)
            if drawn:
                self.img.mkdir(parents=True, exist_ok=True)
                path = self.img / f"{name}.png"
                fig.tight_layout()
                fig.savefig(path, dpi=110, metadata={"Software": None})
                self.images.append(path)
                self.lines += [f"![{caption}]({os.path.relpath(path, self.out.parent).replace(os.sep, '/')})", "",
                               f"*{caption}*", ""]
        finally:
            plt.close(fig)


# ---- sections ----------------------------------------------------------------------------------------

def lyapunov_kind(doc: dict) -> str:
    if get(doc, "identity.lyapunov"):
        return "x^T P x from pi's linearisation"
    return "checkpoint's V"


def fig_value(doc: dict, name: str) -> Any:
    """A figure's value (figure names hold dots, so not through :func:`get`)."""
    f = (doc.get("figures") or {}).get(name)
    return f.get("value") if isinstance(f, dict) else None


def fig_evidence(doc: dict, name: str) -> Any:
    f = (doc.get("figures") or {}).get(name)
    return f.get("evidence") if isinstance(f, dict) else None


def ratio(a: Any, b: Any) -> float | None:
    a, b = num(a), num(b)
    return a / b if a is not None and b else None


def section_certificates(page: Page) -> None:
    paths = files(page.results, "certificates/*.cert.json")
    baseline = ROOT / "configs" / "ci" / "baseline.json"
    if baseline.exists():
        paths = [baseline] + paths
    docs = []
    for p in paths:
        d = read_json(p)
        if isinstance(d, dict) and d.get("kind") == "adaptcert-certificate":
            d["_path"] = p
            docs.append(d)
    page.lines += ["## Certificates", "",
                   "Every committed certificate, read from its JSON. rho is the certified level of S = {x in box : V(x) <= rho} "
                   "(its evidence beside it), rho_sampled the largest level at which the decrease held at every sample of its "
                   "ring (a statistic), volume the Monte Carlo fraction of the box inside S, simulated the fraction of sampled "
                   "initial states whose RK4 trajectory converged. The Lyapunov candidate is the checkpoint's V unless the "
                   "certificate was made with `--lyapunov linearised`.", ""]
    page.lines += table(docs, [
        ("certificate", lambda d: page.link(d["_path"])),
        ("system", "identity.system"),
        ("controller", "identity.checkpoint.method"),
        ("V", lyapunov_kind),
        ("time", "identity.time"),
        ("rho", lambda d: fig_value(d, "roa.rho")),
        ("evidence", lambda d: fig_evidence(d, "roa.rho")),
        ("rho_sampled", lambda d: fig_value(d, "roa.rho_sampled")),
        ("rho / rho_sampled", lambda d: ratio(fig_value(d, "roa.rho"), fig_value(d, "roa.rho_sampled"))),
        ("volume", lambda d: fig_value(d, "roa.volume_fraction")),
        ("simulated", lambda d: fig_value(d, "roa.empirical_fraction")),
        ("Prop. 2", lambda d: fig_evidence(d, "margins.verdict") and f"{fig_value(d, 'margins.verdict')} "
                              f"({fig_evidence(d, 'margins.verdict')})"),
        ("proof file", lambda d: bool(get(d, "details.proof"))),
        ("wall s", "identity.wall_time"),
    ])

    def draw(ax) -> bool:
        pts = [(f"{d['_path'].stem.replace('.cert', '')}", num(fig_value(d, "roa.rho")), num(fig_value(d, "roa.rho_sampled")))
               for d in docs]
        pts = [p for p in pts if p[1] and p[2]]
        if not pts:
            return False
        ys = range(len(pts))
        ax.barh([y + 0.2 for y in ys], [p[2] for p in pts], height=0.4, label="sampled level", color="#bbbbbb")
        ax.barh([y - 0.2 for y in ys], [p[1] for p in pts], height=0.4, label="certified (verified) level", color="#1f5fa8")
        ax.set_yticks(list(ys), [p[0] for p in pts], fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel("level of V")
        ax.invert_yaxis()
        ax.legend(fontsize=8, loc="lower right")
        return True

    page.figure("certified_vs_sampled", draw, "Certified level beside the sampled level, per certificate (log scale).")


def section_sweep(page: Page) -> None:
    path = page.results / "sweep_pendulum" / "summary.json"
    d = read_json(path)
    page.lines += ["## Certificate map over the pendulum family", ""]
    if not isinstance(d, dict) or not isinstance(d.get("rows"), list):
        page.lines += ["(no records)", ""]
        return
    rows = [r for r in d["rows"] if isinstance(r, dict)]
    box = d.get("training_box") or {}

    def inside(r: dict) -> bool:
        xi = r.get("xi") or {}
        return all(lo <= xi.get(k, lo) <= hi for k, (lo, hi) in box.items())

    def summary(group: list[dict], label: str) -> dict:
        vols = [num(r.get("volume_fraction")) for r in group]
        vols = [v for v in vols if v is not None]
        emp = [num(r.get("empirical_fraction")) for r in group]
        emp = [v for v in emp if v is not None]
        rat = [num(r.get("ratio")) for r in group]
        rat = [v for v in rat if v is not None]
        return {"group": label, "plants": len(group), "verified": sum(r.get("status") == "verified" for r in group),
                "vol": vols, "emp": emp, "ratio": rat}

    groups = [summary([r for r in rows if inside(r)], "inside the training box"),
              summary([r for r in rows if not inside(r)], "beyond it"), summary(rows, "all")]

    def span(key: str) -> Callable[[dict], str]:
        def f(g: dict) -> str:
            v = g[key]
            return f"{statistics.mean(v):.3g} [{min(v):.3g}, {max(v):.3g}]" if v else "-"
        return f

    page.lines += ["One meta-checkpoint, adapted 2 D-learning iterations to each plant of a grid over (m, b) and the test "
                   "plants, each closed loop certified (`certify.sweep`). Mean [min, max] per group.", ""]
    page.lines += table(groups, [("plants", "group"), ("count", "plants"), ("verified rho", "verified"),
                                 ("rho / upper limit", span("ratio")), ("certified volume", span("vol")),
                                 ("simulated region", span("emp"))])
    bench = read_jsonl(page.results / "sweep_pendulum" / "benchmarks.jsonl")
    page.lines += table([b for b in bench if b.get("wall_seconds") is not None], [
        ("tasks", "tasks"), ("grid", "grid"), ("workers", "workers"), ("executor", "executor"),
        ("wall s", "wall_seconds"), ("verified", "verified")])
    kill = [b for b in bench if b.get("rerun_computed") is not None]
    for b in kill:
        page.lines += [f"`kill -9` after {fmt(b.get('certificates_at_kill'))} of {fmt(b.get('tasks'))} certificates, then the "
                       f"same command: {fmt(b.get('rerun_computed'))} computed, {fmt(b.get('rerun_reused'))} reused "
                       f"(unchanged: {fmt(b.get('reused_unchanged'))}), {fmt(b.get('rerun_wall_seconds'))} s.", ""]
    page.sources([path, page.results / "sweep_pendulum" / "benchmarks.jsonl", page.results / "sweep_pendulum" / "map.html"],
                 "sweep_pendulum")

    def draw(ax) -> bool:
        def points(group: list[dict]) -> list[tuple]:
            pts = [(get(r, "xi.m"), get(r, "xi.b"), num(r.get("volume_fraction"))) for r in group]
            return [p for p in pts if num(p[0]) is not None and num(p[1]) is not None and p[2] is not None]

        grid = points([r for r in rows if r.get("source", "--grid") == "--grid"])
        other = points([r for r in rows if r.get("source", "--grid") != "--grid"])
        if not grid and not other:
            return False
        for b in sorted({p[1] for p in grid}):
            sel = sorted((p[0], p[2]) for p in grid if p[1] == b)
            ax.plot([s[0] for s in sel], [s[1] for s in sel], marker="o", ms=3, label=f"b = {b:g}")
        if other:
            ax.plot([p[0] for p in other], [p[2] for p in other], "kx", label="test plants")
        if "m" in box:
            ax.axvspan(box["m"][0], box["m"][1], color="#eeeeee", zorder=0, label="training box (m)")
        ax.set_xlabel("mass m")
        ax.set_ylabel("certified volume fraction")
        ax.legend(fontsize=7, ncol=2)
        return True

    page.figure("sweep_pendulum", draw, "Certified volume fraction of the box against the pendulum's mass, per friction b.")


def section_certified_adaptation(page: Page) -> None:
    paths = files(page.results, "certified_adaptation_*.json")
    page.lines += ["## Certified adaptation", ""]
    if not paths:
        page.lines += ["(no records)", ""]
        return
    path = paths[-1]
    d = read_json(path) or {}
    summ = d.get("summary") or {}
    steps = d.get("steps") or sorted({int(k.split("|")[1]) for k in summ if k.count("|") == 2})
    modes = sorted({k.split("|")[0] for k in summ if k.count("|") == 2})
    rows = []
    for mode in modes:
        for key, label in (("volume_fraction", "certified volume"), ("empirical_fraction", "simulated region")):
            row = {"mode": mode, "figure": label}
            for s in steps:
                e = summ.get(f"{mode}|{s}|{key}") or {}
                m, sd = num(e.get("mean")), num(e.get("std"))
                row[str(s)] = None if m is None else (f"{m:.3g} +- {sd:.2g}" if sd is not None else f"{m:.3g}")
            rows.append(row)
    page.lines += [f"OOD pendulum {fmt(d.get('xi'))}, seeds {fmt(d.get('seeds'))}: mean +- sd over seeds after k adaptation "
                   "steps, plain `train.adapt` against `train.adapt --certify` (a step is kept only if the certified "
                   "volume does not shrink).", ""]
    page.lines += table(rows, [("mode", "mode"), ("figure", "figure")] + [(f"k = {s}", str(s)) for s in steps])
    png = path.with_suffix(".png")
    if png.exists():
        page.lines += [f"![certified adaptation]({os.path.relpath(png, page.out.parent).replace(os.sep, '/')})", ""]
    page.sources([path], "certified_adaptation")


def section_check_times(page: Page) -> None:
    paths = files(page.results, "check_times_*.jsonl")
    recs = read_jsonl(paths[-1]) if paths else []  # the latest run (the earlier files are linked below)
    page.lines += ["## Proving and checking", "",
                   "Wall seconds of the search (`certify.run`) beside the independent replay (`certify.check`) of the same "
                   "certificate.", ""]
    prove = [r for r in recs if r.get("prove_s") is not None]
    page.lines += table(prove, [("certificate", "variant"), ("time", "time"), ("states", "n_x"),
                                ("rho", "rho"), ("prove s", "prove_s"), ("check s", "check_s"), ("leaves", "leaves"),
                                ("core boxes", "core_boxes"), ("proof bytes", "proof_bytes"), ("verdict", "verdict")])
    per_leaf = [r for r in recs if r.get("check_s_per_1000_leaves") is not None]
    if per_leaf:
        page.lines += ["The checker's decrease rule per 1000 leaves, and a stored tree's size per leaf:", ""]
        page.lines += table(per_leaf, [("certificate", "variant"), ("states", "n_x"), ("leaves", "leaves"),
                                       ("check s / 1000 leaves", "check_s_per_1000_leaves"),
                                       ("tree bytes / leaf", "tree_bytes_per_leaf")])
    page.sources(files(page.results, "check_times_*.jsonl"), "check_times")

    def draw(ax) -> bool:
        pts = [(str(r.get("variant")), num(r.get("prove_s")), num(r.get("check_s"))) for r in prove]
        pts = [p for p in pts if p[1] and p[2]]
        if not pts:
            return False
        ys = range(len(pts))
        ax.barh([y - 0.2 for y in ys], [p[1] for p in pts], height=0.4, label="prove (certify.run)", color="#bbbbbb")
        ax.barh([y + 0.2 for y in ys], [p[2] for p in pts], height=0.4, label="check (certify.check)", color="#1f5fa8")
        ax.set_yticks(list(ys), [p[0] for p in pts], fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel("wall seconds")
        ax.invert_yaxis()
        ax.legend(fontsize=8, loc="lower right")
        return True

    page.figure("check_times", draw, "Proving against checking, wall seconds per certificate (log scale).")


def section_reach(page: Page) -> None:
    page.lines += ["## Reach, then Lyapunov", "",
                   "Boxes of states proven to enter the certified set within the horizon (`certify.run --reach`); the audit "
                   "simulates states drawn in the proven boxes.", ""]
    page.lines += table(records(page.results, "reach_*.jsonl"), [
        ("checkpoint", "checkpoint"), ("rho", "rho"), ("horizon s", "horizon"), ("reach boxes", "reach_boxes"),
        ("fraction in S", "fraction_S"), ("in S or a reach box", "fraction_S_or_reach"), ("simulated region", "fraction_simulated"),
        ("audit: not converging", lambda r: f"{fmt(r.get('audit_not_converging'))} of {fmt(r.get('audit_states'))}"),
        ("reach s", "reach_seconds")])
    page.sources(files(page.results, "reach_*.jsonl"), "reach")


def section_budgets(page: Page) -> None:
    page.lines += ["## Box budgets", "",
                   "`certify.run` under budgets counted in boxes; each run twice in fresh processes (identical certificates).", ""]
    page.lines += table(records(page.results, "budgets_*.jsonl"), [
        ("checkpoint", "ckpt"), ("options", lambda r: " ".join(map(str, r.get("options") or []))), ("rho", "rho"),
        ("rho0", "rho0"), ("boxes used", "used"), ("by stage", "used_by_stage"), ("spent in", "spent_in"),
        ("wall s", "wall_s"), ("check", "check")])
    page.sources(files(page.results, "budgets_*.jsonl"), "budgets")


def audit(r: dict) -> str | None:
    """``"100% of 300"``: the share of audited states (RK4 on the true plant) that converged."""
    share, n = num(r.get("audit_converged")), r.get("audit_n")
    return None if share is None or not n else f"{share:.0%} of {n}"


def section_levels(page: Page) -> None:
    page.lines += ["## Level searches with the shell and face proofs", "",
                   "The certified level the bisection reached for the LQR loops, beside the upper limit and the sampled level.", ""]
    recs = records(page.results, "shell_levels_*.jsonl") + records(page.results, "face_levels_*.jsonl")
    page.lines += table(recs, [("file", "_file"), ("plant", "plant"), ("time", "time"), ("rho0", "rho0"), ("rho", "rho"),
                               ("upper limit", "rho_upper"), ("rho / upper", "ratio_upper"), ("boxes", "n_boxes"),
                               ("seconds", "seconds"),
                               ("audit: converged", audit)])
    page.sources(files(page.results, "shell_levels_*.jsonl") + files(page.results, "face_levels_*.jsonl"), "shell_levels")

    page.lines += ["### Fixed-level shell proofs", "",
                   "One shell {rho0 <= V <= rho} proven at a fixed level: boxes, seconds and the undecided share of the root "
                   "box when the limit was reached. The `variant` column says which code or option each row measured.", ""]

    def variant(r: dict) -> str:
        parts = []
        for key in ("variant", "code", "mode", "interval_products"):
            if r.get(key):
                parts.append(str(r[key]))
        for key in ("split", "centred", "third", "stack"):
            if key in r and r[key] is not None:
                parts.append(f"{key}={fmt(r[key])}")
        return "; ".join(parts)

    def first(*keys: str) -> Callable[[dict], Any]:
        return lambda r: next((r[k] for k in keys if r.get(k) is not None), None)

    for pattern, key in (("shell_speed_*.jsonl", "shell_speed"), ("shell_stack_*.jsonl", "shell_stack"),
                         ("shell_strength_*.jsonl", "shell_strength"), ("cubic_*.jsonl", "cubic"),
                         ("third_order*.jsonl", "third_order")):
        recs = records(page.results, pattern, lambda r: r.get("kind") != "bisection")
        if not recs:
            continue
        several = len({r["_file"] for r in recs}) > 1
        page.lines += table(recs, [("file", "_file")] * several + [("plant", "plant"), ("rho0", "rho0"), ("rho", "rho"),
                                   ("result", first("decrease", "status")), ("boxes", first("n_boxes", "boxes")),
                                   ("seconds", first("decrease_seconds", "seconds", "t")),
                                   ("undecided", first("undecided_fraction", "undecided")), ("variant", variant)])
        page.sources(files(page.results, pattern), key)


def section_core(page: Page) -> None:
    page.lines += ["## The proven core", "",
                   "The level c of the ellipsoid {x^T P x <= c} proven invariant by Jacobian enclosures over boxes.", ""]
    page.lines += table(records(page.results, "core_levels_*.jsonl"), [
        ("plant", "plant"), ("states", "n_x"), ("Taylor model", "taylor"), ("faces", "faces"), ("clipped", "clipped"),
        ("status", "status"), ("c", "c"), ("sampled level", "sampled_level"), ("c / sampled", "ratio_to_sampled"),
        ("wall s", "wall_s")])
    page.sources(files(page.results, "core_levels_*.jsonl"), "core_levels")


def section_bounds(page: Page) -> None:
    recs = records(page.results, "bound_methods_*.jsonl")
    page.lines += ["## Bound methods", "",
                   "Intervals, the mean-value form and linear relaxations on the LQR loops: boxes per second of the "
                   "decrease bound (batch of 1024 boxes), and boxes to prove the decrease on a patch of the shell.", ""]
    thr = [r for r in recs if r.get("figure") == "throughput"]
    systems_ = []
    for r in thr:
        k = (r.get("system"), r.get("time"))
        if k not in systems_:
            systems_.append(k)
    methods = ["interval", "mean_value", "linear"]
    pivot = []
    for sysm, time in systems_:
        row = {"system": sysm, "time": time}
        for m in methods:
            row[m] = next((r.get("boxes_per_s") for r in thr if (r.get("system"), r.get("time"), r.get("method")) == (sysm, time, m)),
                          None)
        pivot.append(row)
    page.lines += table(pivot, [("system", "system"), ("time", "time")] + [(f"{m} boxes/s", m) for m in methods])
    bab = [r for r in recs if r.get("figure") in ("bab", "bab_patch")]
    page.lines += table(bab, [("system", "system"), ("time", "time"), ("proof", "figure"), ("method", "method"),
                              ("rho0", "rho0"), ("rho", "rho"), ("status", "status"), ("boxes", "boxes"),
                              ("seconds", "seconds"), ("undecided", "undecided_fraction")])
    page.sources(files(page.results, "bound_methods_*.jsonl"), "bound_methods")

    width = [r for r in recs if r.get("figure") == "width" and r.get("time") == "continuous"]

    def draw(ax) -> bool:
        drawn = False
        styles = {"interval": ":", "mean_value": "--", "linear": "-"}
        colours = ["#1f5fa8", "#c0392b", "#27ae60", "#8e44ad", "#e67e22", "#555555"]
        for i, sysm in enumerate(sorted({r.get("system") for r in width if r.get("system")})):
            for m in methods:
                pts = sorted((num(r.get("rel_half_width")), num(r.get("ratio"))) for r in width
                             if r.get("system") == sysm and r.get("method") == m
                             and num(r.get("rel_half_width")) and num(r.get("ratio")))
                if pts:
                    ax.plot([p[0] for p in pts], [p[1] for p in pts], styles.get(m, "-"), marker="o", ms=3,
                            color=colours[i % len(colours)], label=f"{sysm} {m}")
                    drawn = True
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("box half-width (fraction of the level set's box)")
        ax.set_ylabel("bound width / sampled range")
        if drawn:
            ax.legend(fontsize=6, ncol=3)
        return drawn

    page.figure("bound_overestimation", draw, "Overestimation of the continuous-time decrease bound against box size.")


def section_dlearning(page: Page) -> None:
    recs = records(page.results, "dlearning_iteration_*.jsonl", lambda r: r.get("figure") == "dlearning_iteration")
    page.lines += ["## D-learning iteration timings", "",
                   "One D-learning iteration at the D-learning authors' sizes (2000 states; V and D hidden 64-64, pi 32; 1000 V, "
                   "1000 D and 500 pi Adam steps), CPU seconds by phase, medians of 3 repeats, for the three code paths: "
                   "reference (vmap at N = 1), autograd (the default) and fused (`--set dlearning.kernels=fused`). The "
                   "floor is the phase's matmul FLOPs over the measured matmul rate.", ""]
    new = [r for r in recs if r.get("reference_cpu_s") is not None]
    old = [r for r in recs if r.get("before_s") is not None]
    page.lines += table(new, [("file", "_file"), ("phase", "phase"), ("reference", "reference_cpu_s"), ("autograd", "autograd_cpu_s"),
                              ("fused", "fused_cpu_s"), ("fused / reference", "cpu_speedup_fused_vs_reference"),
                              ("fused / autograd", "cpu_speedup_fused_vs_autograd"), ("floor", "floor_s")])
    if old:
        page.lines += ["Earlier layout (one path before and after a change, wall seconds):", ""]
        page.lines += table(old, [("file", "_file"), ("phase", "phase"), ("before s", "before_s"), ("after s", "after_s"),
                                  ("speedup", "speedup"), ("floor", "floor_s")])
    page.sources(files(page.results, "dlearning_iteration_*.jsonl"), "dlearning_iteration")

    totals = [r for r in new if r.get("phase") == "total"]

    def draw(ax) -> bool:
        if not totals:
            return False
        labels = [f"{r['_file'].replace('dlearning_iteration_', '').replace('.jsonl', '')}" for r in totals]
        xs = range(len(totals))
        for i, (key, colour) in enumerate((("reference_cpu_s", "#bbbbbb"), ("autograd_cpu_s", "#7f9fcf"), ("fused_cpu_s", "#1f5fa8"))):
            ax.bar([x + (i - 1) * 0.27 for x in xs], [num(r.get(key)) or 0 for r in totals], width=0.27,
                   label=key.replace("_cpu_s", ""), color=colour)
        floor = [num(r.get("floor_s")) for r in totals]
        if any(floor):
            ax.plot(list(xs), [f or float("nan") for f in floor], "k_", ms=20, label="compute floor")
        ax.set_xticks(list(xs), labels, fontsize=7, rotation=30)
        ax.set_ylabel("CPU seconds per iteration")
        ax.set_ylim(0, 1.3 * max(num(r.get("reference_cpu_s")) or 0 for r in totals) or None)
        ax.legend(fontsize=7, ncol=4, loc="upper left")
        return True

    page.figure("dlearning_iteration", draw, "One D-learning iteration, total CPU seconds per run and code path.")


def section_training(page: Page) -> None:
    recs = records(page.results, "benchmarks_*.jsonl")
    latest = max((r["_file"] for r in recs), default=None)
    recs = [r for r in recs if r["_file"] == latest]
    page.lines += ["## Training and the main command", ""]
    main = [r for r in recs if r.get("figure") in ("main_command_stage", "main_command")]
    page.lines += ["The README's main command (quick meta-training, adaptation, certification with Proposition 2, HTML report), "
                   "stage by stage:", ""]
    page.lines += table(main, [("stage", lambda r: r.get("stage") or "all"), ("seconds", "seconds")])
    rep = [r for r in recs if r.get("figure") == "reptile_meta_iteration"]
    page.lines += ["One Reptile meta-iteration (N tasks, K inner iterations), the tasks batched (vmap) or one after another:", ""]
    page.lines += table(rep, [("system", "system"), ("N", "tasks"), ("K", "inner"), ("mode", "mode"), ("seconds", "seconds")])
    cost = [r for r in recs if r.get("figure") == "meta_gradient_cost"]
    page.lines += ["Peak memory and time of one meta-gradient, Reptile against second-order MAML:", ""]
    page.lines += table(cost, [("method", "method"), ("K", "K"), ("seconds", "seconds"), ("peak MiB", "peak_mib")])
    page.sources([page.results / latest] if latest else [], latest.replace(".jsonl", "") if latest else None)

    def draw(ax) -> bool:
        drawn = False
        for m, colour in (("reptile", "#1f5fa8"), ("maml", "#c0392b")):
            pts = sorted((num(r.get("K")), num(r.get("peak_mib"))) for r in cost if r.get("method") == m
                         and num(r.get("K")) is not None and num(r.get("peak_mib")) is not None)
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", color=colour, label=m)
                drawn = True
        ax.set_xlabel("inner steps K")
        ax.set_ylabel("peak memory of one meta-gradient (MiB)")
        if drawn:
            ax.legend(fontsize=8)
        return drawn

    page.figure("reptile_vs_maml", draw, "Peak memory of one meta-gradient against the number of inner steps.")


SECTIONS = (section_certificates, section_sweep, section_certified_adaptation, section_check_times, section_reach,
            section_budgets, section_levels, section_core, section_bounds, section_dlearning, section_training)


def build(results: pathlib.Path, out: pathlib.Path, img: pathlib.Path, plots: bool = True) -> Page:
    page = Page(out, img, results, plots)
    page.lines += ["# Recorded results", "",
                   "<!-- generated by `python -m benchmarks.results_page`; edit that script, not this file -->", "",
                   "Every figure below is read from a file under " + page.link(results, "results/") + ", written by the "
                   "command named under its table; nothing here is recomputed. Timings were taken on a shared 2-core "
                   "machine with one torch thread per process, so they vary with the load and are comparable only "
                   "within a table. The raw files and how each was made: " + page.link(results / "README.md", "results/README.md")
                   + "; the paper's experiments: " + page.link(results / "paper" / "README.md", "results/paper/") + ".", ""]
    toc_at = len(page.lines)
    for section in SECTIONS:
        start = len(page.lines)
        try:
            section(page)
        except Exception as err:  # one broken record file must not cost the rest of the page
            del page.lines[start:]
            page.lines += [f"## {section.__name__.removeprefix('section_')}", "",
                           f"(could not be rendered: {type(err).__name__}: {err})", ""]
    heads = [ln[3:] for ln in page.lines[toc_at:] if ln.startswith("## ")]
    page.lines[toc_at:toc_at] = ["Contents: " + " · ".join(f"[{h}](#{anchor(h)})" for h in heads) + ".", ""]
    return page


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    keep = "".join(c for c in heading.lower() if c.isalnum() or c in " -_")
    return keep.replace(" ", "-")


def broken_links(pages: Iterable[pathlib.Path]) -> list[str]:
    """Relative links of Markdown pages (``[text](path#anchor)``, ``![alt](path)``) whose file, or whose
    anchor in a Markdown target, does not exist. External links (``scheme:``) are not followed."""
    import re

    bad = []
    for page in pages:
        text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)  # links inside code blocks are not links
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):
                continue
            path, _, frag = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                bad.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif frag and dest.suffix == ".md":
                heads = [anchor(h) for h in re.findall(r"^#+ (.+)$", dest.read_text(), flags=re.M)]
                if frag not in heads:
                    bad.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    return bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.results_page",
                                 description="write docs/results.md (tables) and docs/img/*.png (plots) from the recorded "
                                             "results under results/")
    ap.add_argument("--results", type=pathlib.Path, default=ROOT / "results", help="folder of recorded results (default results/)")
    ap.add_argument("--out", type=pathlib.Path, default=ROOT / "docs" / "results.md", help="page to write (default docs/results.md)")
    ap.add_argument("--img", type=pathlib.Path, default=ROOT / "docs" / "img", help="folder of the plots (default docs/img/)")
    ap.add_argument("--no-plots", action="store_true", help="tables only (no matplotlib needed)")
    ap.add_argument("--check-links", action="store_true",
                    help="write nothing; check that every relative link of README.md and docs/*.md points to a file "
                         "(and heading) that exists; exit 1 naming the broken ones")
    args = ap.parse_args(argv)
    if args.check_links:
        bad = broken_links([ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])
        print("\n".join(bad) if bad else "every relative link resolves")
        return 1 if bad else 0
    results, out, img = args.results.resolve(), args.out.resolve(), args.img.resolve()
    if not results.is_dir():
        ap.error(f"no results folder {results}")
    page = build(results, out, img, plots=not args.no_plots)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(page.lines).rstrip() + "\n")
    print(f"wrote {out} ({len(page.lines)} lines) and {len(page.images)} plots in {img}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
