"""The map report of a certificate sweep (``certify.sweep``'s summary): one self-contained HTML page.

A heat map of the certified volume fraction over two parameters (the grid's cells; where the grid
spans further parameters, each cell shows their mean and the marks of every task in it), the
simulated (empirical) RoA fraction beside it, the training box drawn over both, the sampled and
named plants as dots, and every task in a table with its evidence. Marks: F a task that failed
(no certificate), ? undecided (no level proven), x falsified (a proof of instability or a
counterexample); a cell holding such a task is hatched. Renders only: every number comes from the
summary, which comes from the certificates.

  python -m reports.sweep OUT/summary.json --out map.html [--map m,b]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys

from adaptcert.plumbing import UsageError, add_common_arguments, check_output, make_parser
from reports.html import esc, evidence, figure_png, num, page, pyplot, run_cli, table, write

MARKS = {"failed": "F", "undecided": "?", "falsified": "x"}


def _edges(values: list[float]) -> list[float]:
    """Cell edges around sorted centre values (midpoints; half a step beyond the ends)."""
    if len(values) == 1:
        w = abs(values[0]) * 0.1 or 0.5
        return [values[0] - w, values[0] + w]
    mids = [(a + b) / 2 for a, b in zip(values, values[1:])]
    return [2 * values[0] - mids[0], *mids, 2 * values[-1] - mids[-1]]


def cells(rows: list[dict], x: str, y: str, key: str) -> tuple[list[float], list[float], list[list], list[list[str]]]:
    """The grid's x and y values, the mean of ``key`` per cell (None: no certificate in it) and each cell's marks."""
    grid = [r for r in rows if r["source"] == "--grid"]
    xs = sorted({r["xi"][x] for r in grid})
    ys = sorted({r["xi"][y] for r in grid})
    val = [[None] * len(xs) for _ in ys]
    marks = [[""] * len(xs) for _ in ys]
    for j, yv in enumerate(ys):
        for i, xv in enumerate(xs):
            here = [r for r in grid if r["xi"][x] == xv and r["xi"][y] == yv]
            got = [r[key] for r in here if r["status"] != "failed" and r.get(key) is not None]
            val[j][i] = statistics.mean(got) if got else None
            marks[j][i] = "".join(sorted({MARKS[r["status"]] for r in here if r["status"] in MARKS}))
    return xs, ys, val, marks


def _panel(ax, plt, summary: dict, key: str, title: str, vmax: float):
    import numpy as np

    x, y = summary["map_axes"]
    rows = summary["rows"]
    xs, ys, val, marks = cells(rows, x, y, key)
    cmap = plt.get_cmap("viridis").with_extremes(bad="#d9d9d9")
    mesh = None
    if xs and ys:
        arr = np.ma.masked_invalid(np.array([[np.nan if v is None else v for v in r] for r in val], dtype=float))
        mesh = ax.pcolormesh(_edges(xs), _edges(ys), arr, cmap=cmap, vmin=0.0, vmax=vmax, shading="flat")
        ex, ey = _edges(xs), _edges(ys)
        for j, yv in enumerate(ys):
            for i, xv in enumerate(xs):
                if marks[j][i]:
                    ax.add_patch(plt.Rectangle((ex[i], ey[j]), ex[i + 1] - ex[i], ey[j + 1] - ey[j], fill=False,
                                               hatch="///", edgecolor="#b91c1c", lw=0))
                    ax.text(xv, yv, marks[j][i], ha="center", va="center", fontsize=9, fontweight="bold", color="#b91c1c")
    others = [r for r in rows if r["source"] != "--grid"]
    if others:
        pts = ax.scatter([r["xi"][x] for r in others], [r["xi"][y] for r in others],
                         c=[0.0 if r.get(key) is None else r[key] for r in others], cmap=cmap, vmin=0.0, vmax=vmax,
                         edgecolors="k", s=46, zorder=3)
        mesh = mesh or pts
        for r in others:
            if r["status"] in MARKS:
                ax.annotate(MARKS[r["status"]], (r["xi"][x], r["xi"][y]), xytext=(5, 4), textcoords="offset points",
                            color="#b91c1c", fontweight="bold", fontsize=9)
            elif r["source"] not in ("sample",):
                ax.annotate(r["source"], (r["xi"][x], r["xi"][y]), xytext=(5, 4), textcoords="offset points", fontsize=7)
    box = summary.get("training_box", {})
    if x in box and y in box:
        (x0, x1), (y0, y1) = box[x], box[y]
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", lw=1.6, edgecolor="white", zorder=4))
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls=(0, (2, 4)), lw=1.6, edgecolor="k", zorder=4,
                                   label="training box"))
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(title, fontsize=10)
    if mesh is not None:
        plt.colorbar(mesh, ax=ax, fraction=0.046, pad=0.04)


def heat_map(summary: dict):
    """The figure: certified volume fraction (left), simulated RoA fraction (right)."""
    plt = pyplot()
    rows = summary["rows"]
    vols = [r["volume_fraction"] for r in rows if r.get("volume_fraction") is not None]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11.5, 4.6))
    _panel(a, plt, summary, "volume_fraction", "certified volume fraction {x in box: V(x) <= rho}", max([0.05, *vols]))
    _panel(b, plt, summary, "empirical_fraction", "simulated RoA fraction (sampled, for comparison)", 1.0)
    fig.tight_layout()
    return fig


def _fixed(summary: dict) -> str:
    """What the map holds fixed or averages over."""
    x, y = summary["map_axes"]
    rest = [n for n in summary["names"] if n not in (x, y)]
    grid = summary.get("grid") or {}
    parts = []
    for n in rest:
        vals = sorted({r["xi"][n] for r in summary["rows"] if r["source"] == "--grid"})
        if len(vals) == 1:
            parts.append(f"{esc(n)} = {vals[0]:g} fixed")
        elif vals:
            parts.append(f"{esc(n)} averaged over {len(vals)} values {vals[0]:g}..{vals[-1]:g}")
    if not grid:
        parts.append("no grid: the plants are drawn as dots")
    return "; ".join(parts) or "no other parameters"


def render(summary: dict) -> str:
    """The map page of a sweep summary."""
    rows = summary["rows"]
    names = summary["names"]
    counts = {s: sum(r["status"] == s for r in rows) for s in ("verified", "undecided", "falsified", "failed")}
    st = summary["settings"]
    head = [f"<h1>Certificate map: {esc(summary['system'])}, {len(rows)} plants</h1>",
            f"<p>Checkpoint <code>{esc(summary['checkpoint']['path'])}</code> (sha256 "
            f"<code>{esc(summary['checkpoint']['sha256'][:16])}</code>), adapted {st['adapt']} iteration(s) per plant "
            f"(seed {st['seed']}), {esc(st['time'])} time; code {esc(summary['code_version'])}.</p>",
            "<p>" + ", ".join(f"{num(n, f'count:{s}')} {evidence(s) if s != 'failed' else 'failed'}" for s, n in counts.items())
            + f"; this run computed {num(summary['computed'], 'computed')}, reused {num(summary['reused'], 'reused')} "
            f"in {num(summary['wall_seconds'], 'wall_seconds', 3)} s on {num(summary['executor']['workers'], 'workers')} "
            f"{esc(summary['executor']['kind'])} worker(s).</p>"]
    fig = figure_png(heat_map(summary), (
        f"Left: certified volume fraction (verified level, its volume a Monte Carlo fraction of the state box) over "
        f"{esc(summary['map_axes'][0])} and {esc(summary['map_axes'][1])}; {_fixed(summary)}. Right: the simulated RoA "
        "fraction (RK4 of the true plant from uniform states: sampled, not a proof). Dashed: the training box. "
        "F failed (no certificate), ? undecided, x falsified; grey: no certificate in the cell."), "map")
    table_rows = []
    for r in rows:
        cells_ = [esc(r["task"]), esc(r["source"]), *(num(r["xi"][n], f"{r['task']}:{n}") for n in names)]
        if r["status"] == "failed":
            cells_ += ["failed", "–", "–", "–", "–", esc(r.get("error"))]
        else:
            cells_ += [evidence(r["status"]), num(r["rho"], f"{r['task']}:rho"),
                       num(r["volume_fraction"], f"{r['task']}:volume_fraction"),
                       num(r["empirical_fraction"], f"{r['task']}:empirical_fraction"),
                       num(r["ratio"], f"{r['task']}:ratio", 3),
                       f'<a href="{esc(r["certificate"])}">certificate</a>']
        cells_.append(num(r.get("seconds"), digits=3))
        table_rows.append(cells_)
    tab = table(["task", "from", *names, "evidence of ρ", "certified ρ", "certified volume", "simulated RoA", "ρ / upper ρ",
                 "file / error", "seconds"], table_rows, [False, False, *[True] * len(names), False, True, True, True, True,
                                                         False, True])
    return page(f"certificate map: {summary['system']}", "\n".join([*head, fig, "<h2>Tasks</h2>", tab]))


def write_map(summary: dict, out: str | pathlib.Path) -> pathlib.Path:
    return write(out, render(summary))


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m reports.sweep", __doc__)
    p.add_argument("summary", help="summary.json of certify.sweep")
    p.add_argument("--out", required=True, help="HTML file to write")
    p.add_argument("--map", metavar="X,Y", help="the two parameters of the map (default the sweep's)")
    add_common_arguments(p, progress=False)
    return p


def _run(args: argparse.Namespace) -> pathlib.Path:
    out = check_output(args.out)
    try:
        summary = json.loads(pathlib.Path(args.summary).read_text())
        summary["rows"], summary["names"]
    except (OSError, ValueError, KeyError, TypeError):
        raise UsageError(f"not a certify.sweep summary: {args.summary}") from None
    if args.map:
        axes = [a.strip() for a in args.map.split(",")]
        if len(axes) != 2 or any(a not in summary["names"] for a in axes) or axes[0] == axes[1]:
            raise UsageError(f"--map must name two different parameters of {', '.join(summary['names'])}")
        summary["map_axes"] = axes
    return write_map(summary, out)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli(lambda: _run(args), args.out, args.threads)


if __name__ == "__main__":
    sys.exit(main())
