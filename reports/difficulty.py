"""python -m reports.difficulty: the difficulty sweeps' curves and the table at the rule's default.

Renders the result files of ``python -m train.experiments sweep-pendulum|sweep-uav`` (or the
paper's sweep units): per axis, success rate and mean settle step against the level, one panel per
adaptation count k, mean +- sample sd over seeds, with LQR (nominal and true xi) beside and the
level the rule picked (computed from LQR alone) marked; and Reptile vs D-learning vs LQR at each k
at that level. Computes nothing. Example:
  python -m reports.difficulty results/difficulty/sweep_pendulum.json --out results/difficulty
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import statistics
import sys

from adaptcert.plumbing import add_common_arguments, make_parser

METHODS = (("reptile", "Reptile"), ("dlearning", "D-learning (regressed start)"), ("transfer", "transfer-and-finetune"))
BASELINES = (("lqr_nominal", "LQR (nominal)", ":"), ("lqr_true", "LQR (true xi)", "--"), ("lqr_scheduled", "LQR (scheduled)", "-."))
FIELDS = {"success_rate": ("success rate (%)", 100.0), "mean_settle_steps": ("mean settle step (0.01 s)", 1.0)}


def _at(d: dict, k):
    return d.get(k, d.get(str(k)))


def _mean_sd(values) -> tuple[float | None, float | None]:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return None, None
    return statistics.mean(vals), (statistics.stdev(vals) if len(vals) > 1 else 0.0)


def series(seeds: list[dict], axis: str, method: str, field: str, k: int | None = None) -> tuple[list, list, list]:
    """(levels, means, sds) of ``field`` over seeds for a method (at step k) or a baseline (k None)."""
    rows0 = seeds[0]["axes"][axis]["rows"]
    xs, ms, ss = [], [], []
    for i, row in enumerate(rows0):
        if method not in row:
            continue
        vals = [(_at(r["axes"][axis]["rows"][i][method], k) if k is not None else r["axes"][axis]["rows"][i][method])[field]
                for r in seeds]
        m, s = _mean_sd(vals)
        if m is not None:
            xs.append(row["level"])
            ms.append(m)
            ss.append(s)
    return xs, ms, ss


def curves_figure(result: dict, axis: str, plt):
    """Success rate (top) and mean settle step (bottom) against the level, one column per k."""
    seeds = result["seeds"]
    steps = seeds[0]["steps"]
    ax0 = seeds[0]["axes"][axis]
    default = result["rules"][axis]["default"]
    fig, axes = plt.subplots(2, len(steps), figsize=(3.1 * len(steps), 5.6), squeeze=False, sharey="row")
    for col, k in enumerate(steps):
        for row, (field, (ylabel, scale)) in enumerate(FIELDS.items()):
            ax = axes[row][col]
            for method, label in METHODS:
                xs, ms, ss = series(seeds, axis, method, field, k)
                ax.errorbar(xs, [scale * m for m in ms], yerr=[scale * s for s in ss], marker="o", ms=3, capsize=2, label=label)
            for base, label, style in BASELINES:
                if base in ax0["rows"][0]:
                    xs, ms, _ = series(seeds, axis, base, field)
                    ax.plot(xs, [scale * m for m in ms], ls=style, marker="x", ms=4, color="gray" if base != "lqr_scheduled" else "k", label=label)
            if default is not None:
                ax.axvline(default, color="tab:red", lw=0.8, alpha=0.6, label="rule's default")
            if row == 0:
                ax.set_title(f"k = {k}")
                ax.set_ylim(-5, 105)
            else:
                ax.set_xlabel(ax0["label"])
            if col == 0:
                ax.set_ylabel(ylabel)
            if xs and len(ax0["rows"]) > 1 and ax0["rows"][0]["level"] > ax0["rows"][-1]["level"]:
                ax.invert_xaxis()  # easy on the left
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return fig


def default_rows(result: dict, axis: str) -> tuple[list[str], list[list[str]]]:
    """(header, rows) at the rule's default level: each method and baseline at each k."""
    from reports.html import esc

    seeds = result["seeds"]
    steps = seeds[0]["steps"]
    default = result["rules"][axis]["default"]
    rows0 = seeds[0]["axes"][axis]["rows"]
    i = next((j for j, r in enumerate(rows0) if r["level"] == default), None)
    if i is None:
        return [], []

    def cell(figs) -> str:
        m, s = _mean_sd([f["success_rate"] for f in figs])
        t, _ = _mean_sd([f["mean_settle_steps"] for f in figs])
        return ("–" if m is None else f"{100 * m:.1f} ± {100 * s:.1f}%") + ("" if t is None else f" [{t:.0f}]")

    rows = []
    for method, label in METHODS:
        rows.append([esc(label)] + [cell([_at(r["axes"][axis]["rows"][i][method], k) for r in seeds]) for k in steps])
    for base, label, _ in BASELINES:
        if base in rows0[i]:
            rows.append([esc(label)] + [cell([r["axes"][axis]["rows"][i][base] for r in seeds])] * len(steps))
    return ["method"] + [f"k = {k}" for k in steps], rows


def section(result: dict, plt, title: str | None = None) -> str:
    """HTML: the rule, and per axis the curves and the table at the default."""
    from reports.html import esc, figure_png, table

    seeds = result["seeds"]
    system = seeds[0]["system"]
    meta = sorted({r.get("meta_iterations") for r in seeds}, key=str)
    out = [f"<h2>{esc(title or f'Difficulty sweeps: {system}')}</h2>",
           f"<p class='small'>Seeds {esc([r['seed'] for r in seeds])}; mean ± sample sd over seeds; Reptile meta-iterations "
           f"{esc(meta)}; k = D-learning iterations on the test plant. <b>Rule for the default difficulty</b> (stated and "
           f"computed before any learned method ran, from LQR alone): {esc(next(iter(result['rules'].values()))['rule'])}.</p>"]
    for axis, rule in result["rules"].items():
        label = seeds[0]["axes"][axis]["label"]
        out.append(f"<h3>{esc(system)}: {esc(label)}; the rule's default: {esc(rule['default'])}</h3>")
        out.append(figure_png(curves_figure(result, axis, plt),
                              f"Success rate and mean settle step (successful runs) against {esc(label)}, per adaptation count k; "
                              "mean ± sd over seeds; gray: LQR; red line: the rule's default.", f"sweep-{system}-{axis}"))
        header, rows = default_rows(result, axis)
        if rows:
            out.append(f"<p>At the default ({esc(label)} = {esc(rule['default'])}): success rate [mean settle step]</p>"
                       + table(header, rows, [False] + [True] * (len(header) - 1)))
    return "\n".join(out)


def merge(entries: list[dict]) -> dict:
    """One sweep result {"rules", "seeds"} from per-seed paper units ({"rules", "seed"} each)."""
    return {"rules": entries[0]["rules"], "seeds": [e["seed"] for e in entries]}


def write_figures(result: dict, out: pathlib.Path, plt) -> list[pathlib.Path]:
    """PNG per axis, ``sweep_<system>_<axis>.png`` in ``out`` (atomic)."""
    from adaptcert.plumbing import atomic_write

    paths = []
    system = result["seeds"][0]["system"]
    for axis in result["rules"]:
        fig = curves_figure(result, axis, plt)
        path = out / f"sweep_{system}_{axis}.png"
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
        plt.close(fig)
        paths.append(path)
    return paths


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m reports.difficulty", __doc__)
    p.add_argument("inputs", nargs="+", help="sweep result files (train.experiments sweep-pendulum|sweep-uav)")
    p.add_argument("--out", required=True, help="folder for the PNGs and sweeps.html")
    add_common_arguments(p, progress=False)
    return p


def main(argv: list[str] | None = None) -> int:
    from reports.html import page, pyplot, run_cli, write

    args = build_parser().parse_args(argv)

    def body() -> pathlib.Path:
        from adaptcert.plumbing import UsageError

        out = pathlib.Path(args.out)
        if not out.is_dir():
            raise UsageError(f"--out must be an existing folder: {out}")
        results = []
        for path in args.inputs:
            try:
                data = json.loads(pathlib.Path(path).read_text())
            except (OSError, ValueError) as err:
                raise UsageError(f"cannot read {path}: {err}") from None
            if not isinstance(data, dict) or "rules" not in data or not data.get("seeds"):
                raise UsageError(f"{path} is not a difficulty sweep result (no rules or seeds)")
            results.append(data)
        plt = pyplot()
        for r in results:
            for p in write_figures(r, out, plt):
                print(f"wrote {p}")
        return write(out / "sweeps.html", page("adaptcert: difficulty sweeps", "\n".join(section(r, plt) for r in results)))

    return run_cli(body, args.out, args.threads)


if __name__ == "__main__":
    sys.exit(main())
