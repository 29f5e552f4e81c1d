"""reports.paper: the paper report, rendered from the units that ``python -m experiments.run`` computed.

:func:`render` writes one HTML page, ours beside the paper's: per seed the pendulum (Table II, OOD
adaptation curves, the RoA comparison of Reptile-adapted, D-learning and LQR on the OOD plant, and the
RoA growth with adaptation), the car (tracking error at -50% and +50% parameters vs adaptation
iterations) and the UAV (success rate and settle time at 1.5x mass and inertia vs adaptation
iterations, and the mass-shift sweep), the difficulty sweeps, certified adaptation against plain
adaptation, and the Reptile vs MAML cost table. The ablation figure (D-learning vs Reptile across the
three systems) is drawn from the same data. This module only renders; it runs nothing.
"""

from __future__ import annotations

import datetime
import math
import os
import pathlib
import statistics

import systems
from adaptcert.plumbing import (code_version)
from reports import difficulty

#: the systems of the ablation figure, in its order
PANELS = ("pendulum", "car", "uav")
#: the paper's reported figures (LaTeX source, Table II and the text of section IV)
PAPER = {
    "table2": {"m2": {"x0": (2.0, 2.0), "dlearning": 115, "reptile": 58},
               "L2": {"x0": (-2.0, 2.0), "dlearning": 176, "reptile": 106},
               "b0.8": {"x0": (2.0, -2.0), "dlearning": 119, "reptile": 49}},
    "ood": "Reptile reaches stable performance after 5 adaptation iterations; D-learning cannot match it after 20.",
    "car": "Reptile-D-learning steadily lowers the tracking error; D-learning diverges to meter-level error (figure only, no numbers).",
    "uav": "Reptile within 10 steps reaches what system-specific D-learning reaches at about 50; transfer-and-finetune "
           "stays below after 50; D-learning keeps its performance for the first two rounds, then collapses to 0% success.",
    "cost": "Reptile needs at most 5 GB of GPU memory, MAML above 900 GB (their sizes, GPU).",
}


# ----------------------------------------------------------------------------- statistics


def finite(values) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def mean_sd(values) -> tuple[float | None, float | None, int]:
    """(mean, sample sd, number of non-finite / missing values) over the finite ones."""
    vals = list(values)
    f = finite(vals)
    bad = len(vals) - len(f)
    if not f:
        return None, None, bad
    return statistics.mean(f), (statistics.stdev(f) if len(f) > 1 else 0.0), bad


def ms_html(values, digits: int = 3, bad_word: str = "diverged") -> str:
    from reports.html import fmt

    values = list(values)
    m, s, bad = mean_sd(values)
    if m is None:
        return f"{bad_word} ({bad}/{bad})" if bad else "–"
    text = f"{fmt(m, digits)} ± {fmt(s, 2)}" if len(finite(values)) > 1 else fmt(m, digits)
    return text + (f" <span class='small'>({bad} {bad_word})</span>" if bad else "")


def _at(d: dict, k: int):
    return d.get(k, d.get(str(k)))


# ----------------------------------------------------------------------------- report


def _step_value(curve: dict, k: int, field: str | None):
    """A curve's value at step k (JSON keys may be strings), or its ``field`` there."""
    v = curve.get(k) or curve.get(str(k)) if field is not None else curve.get(k, curve.get(str(k)))
    return v[field] if field is not None else v


def _sorted_steps(d: dict) -> list[int]:
    return sorted(int(k) for k in d)


#: section titles of the adaptation experiments
TITLES = {"car": "Single-track car", "uav": "Crazyflie UAV"}


def metric(system: str) -> tuple[str, str, float]:
    """(figure key, axis label, scale) of a plant's learning metric: ``systems.System.metric`` and
    ``metric_label`` where the plant has them, else the tracking error for the car and the success
    rate for the others. A success rate is shown in % on a linear axis, any other metric on a log axis."""
    plant = systems.get(system)
    key = getattr(plant, "metric", None) or ("tracking_error" if system == "car" else "success_rate")
    label = getattr(plant, "metric_label", None) or {"tracking_error": "mean tracking error (m)"}.get(key, "success rate (%)")
    return key, label, (100.0 if key == "success_rate" else 1.0)


def section_pendulum(entries: list[dict], roa_entries: list[dict], plt, cache: pathlib.Path | None = None) -> str:
    from reports.html import esc, figure_png, num, table

    res = [e["result"] for e in entries]
    seeds = [e["unit"]["seed"] for e in entries]
    out = [(f"<h2>Inverted pendulum</h2><p class='small'>Seeds {esc(seeds)}; mean ± sample standard deviation; "
           "n.c. = runs that never reached |x| ≤ 0.3 in the horizon (counted apart, never averaged in).</p>")]
    sysm = systems.get("pendulum")
    x0s = sysm.initial_states.tolist()
    rows = []
    for name, paper in PAPER["table2"].items():
        i = [tuple(x) for x in x0s].index(paper["x0"])
        cells = [esc(name), esc(paper["x0"])]
        for m in ("lqr_nominal", "lqr_true", "dlearning", "reptile"):
            vals = [r["table2"]["rows"][name][m][i] for r in res]
            cells.append(ms_html(vals, bad_word="n.c."))
        dl = mean_sd([r["table2"]["rows"][name]["dlearning"][i] for r in res])[0]
        rp = mean_sd([r["table2"]["rows"][name]["reptile"][i] for r in res])[0]
        cells += [num(paper["dlearning"]), num(paper["reptile"]), num(rp / dl if dl and rp else None, digits=2),
                  num(paper["reptile"] / paper["dlearning"], digits=2)]
        rows.append(cells)
    k = res[0]["table2"]["adapt_iterations"]
    out.append(f"<h3>Table II: convergence steps to |x| ≤ 0.3 after K' = {k} D-learning iterations on the task</h3>")
    out.append(table(["config", "x0", "LQR (nominal)", "LQR (true xi)", "D-learning", "Reptile", "paper D-learning",
                      "paper Reptile", "ours Reptile/D", "paper Reptile/D"], rows, [False, False] + [True] * 8))
    full = []
    for name in res[0]["table2"]["rows"]:
        for i, x0 in enumerate(x0s):
            full.append([esc(name), esc(tuple(x0))] + [ms_html([r["table2"]["rows"][name][m][i] for r in res], bad_word="n.c.")
                                                        for m in ("lqr_nominal", "lqr_true", "dlearning", "reptile_meta_init", "reptile")])
    out.append("<details><summary>Every configuration from every initial state</summary>"
               + table(["config", "x0", "LQR (nominal)", "LQR (true xi)", "D-learning", "Reptile meta-init", "Reptile"], full,
                       [False, False] + [True] * 5) + "</details>")
    # OOD adaptation curves
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    steps = _sorted_steps(res[0]["ood"]["reptile"]["success"])
    rows = []
    for m, label in (("reptile", "Reptile init"), ("dlearning", "D-learning from scratch"), ("transfer", "transfer-and-finetune")):
        ms = [mean_sd([_at(r["ood"][m]["success"], k) for r in res]) for k in steps]
        ax.errorbar(steps, [100 * (a or 0) for a, _, _ in ms], yerr=[100 * (b or 0) for _, b, _ in ms], marker="o", capsize=3, label=label)
        rows.append([esc(label)] + [ms_html([_at(r["ood"][m]["success"], k) for r in res]) for k in steps])
    for m, style in (("lqr_nominal", ":"), ("lqr_true", "--")):
        ax.axhline(100 * statistics.mean(r["ood"][m] for r in res), ls=style, color="gray", label=f"LQR ({m[4:]})")
    ax.set_xscale("symlog", linthresh=1)
    ax.set_xlabel("adaptation iterations")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=8)
    grid = res[0]["ood"]["grid"]
    out.append(f"<h3>OOD plant (m, L, b) = (3, 1, 1): success over a {grid}×{grid} grid of |θ|, |θ̇| ≤ 2</h3>")
    out.append(figure_png(fig, f"Success rate vs adaptation iterations, mean ± sd over {len(res)} seeds. Paper: {PAPER['ood']}", "pendulum-ood"))
    out.append(table(["method"] + [str(k) for k in steps], rows, [False] + [True] * len(steps)))
    # RoA comparison
    if not roa_entries:
        return "\n".join(out)
    res = [e["result"] for e in roa_entries]
    out.append(f"<h3>Region of attraction on the OOD plant (after {res[0]['iterations']} iterations for the learned methods)</h3>")
    rows = []
    for m, label in (("reptile", "Reptile adapted"), ("dlearning", "D-learning"), ("lqr", "LQR (true xi)")):
        certs = [r["roa"][m]["certificate"]["figures"] for r in res]
        rho = [c["roa.rho"]["value"] for c in certs]
        ev = sorted({c["roa.rho"]["evidence"] for c in certs})
        ratio = [c["roa.rho"]["value"] / c["roa.rho_upper"]["value"] if c["roa.rho"]["value"] and c["roa.rho_upper"]["value"] else None for c in certs]
        rows.append([esc(label), ms_html(rho, 4, "none"), esc(", ".join(ev)), ms_html(ratio, 3, "none"),
                     ms_html([c["roa.volume_fraction"]["value"] for c in certs]),
                     ms_html([c["roa.empirical_fraction"]["value"] for c in certs]),
                     ms_html([r["roa"][m]["certificate"]["identity"]["wall_time"] for r in res])])
    out.append(table(["method", "certified rho", "evidence", "rho / upper rho", "certified volume fraction (sampled)",
                      "empirical RoA fraction (sampled)", "certify wall time (s)"], rows, [False, True, False, True, True, True, True]))
    from reports.compare import level_overlay

    if cache is not None:
        methods = ("reptile", "dlearning", "lqr")
        docs = [res[0]["roa"][m]["certificate"] for m in methods]
        out.append(level_overlay(docs, [f"{m} (seed {roa_entries[0]['unit']['seed']})" for m in methods], plt, [cache] * 3))
    out.append("<p class='small'>The paper compares RoA pictures without numbers. Volume fractions are of the state box "
               "[-π, π] × [-8, 8] (Monte Carlo with a Clopper–Pearson interval in each certificate).</p>")
    return "\n".join(out)


def section_adaptation(system: str, entries: list[dict], plt) -> str:
    from reports.html import esc, figure_png, table

    res = [e["result"] for e in entries]
    key, label_y, scale = metric(system)
    rate = key == "success_rate"
    out = [(f"<h2>{TITLES.get(system, system)}</h2><p class='small'>Seeds {esc([e['unit']['seed'] for e in entries])}; mean ± sample sd; "
           f"64 evaluation states (seed 1234, half the box). Paper: {esc(PAPER[system])}</p>")]
    for cfg in res[0]["configs"]:
        runs = [r["configs"][cfg] for r in res]
        steps = _sorted_steps(runs[0]["reptile"]["figures"])
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        rows = []
        for m, lab in (("reptile", "Reptile init"), ("dlearning", "D-learning from scratch"), ("transfer", "transfer-and-finetune")):
            vals = [[_at(r[m]["figures"], k)[key] for r in runs] for k in steps]
            ms = [mean_sd(v) for v in vals]
            xs = [k for k, (a, _, _) in zip(steps, ms) if a is not None]
            ax.errorbar(xs, [scale * a for a, _, _ in ms if a is not None], yerr=[scale * b for a, b, _ in ms if a is not None],
                        marker="o", capsize=3, label=lab)
            rows.append([esc(lab)] + [ms_html(v) for v in vals])
        for base in ("lqr_nominal", "lqr_true", "lqr_scheduled"):
            if base in runs[0]:
                v = mean_sd([r[base][key] for r in runs])[0]
                if v is not None:
                    ax.axhline(scale * v, ls="--" if base != "lqr_nominal" else ":", color="gray" if base != "lqr_scheduled" else "k", label=base.replace("_", " "))
                rows.append([esc(base.replace("_", " "))] + [ms_html([r[base][key] for r in runs])] * len(steps))
        ax.set_xscale("symlog", linthresh=1)
        ax.set_xlim(-0.5, 1.5 * max(steps))
        ax.set_xlabel("adaptation iterations")
        ax.set_ylabel(label_y)
        if rate:
            ax.set_ylim(-5, 105)
        else:
            ax.set_yscale("log")
        ax.legend(fontsize=8)
        out.append(f"<h3>{esc(cfg)}</h3>")
        out.append(figure_png(fig, f"{label_y} vs adaptation iterations ({cfg}); non-finite runs are left out of the mean "
                                   "and counted in the table.", f"{system}-{cfg}"))
        out.append(table(["method"] + [str(k) for k in steps], rows, [False] + [True] * len(steps)))
        if rate:  # the convergence time of the successful runs
            srows = []
            fig, ax = plt.subplots(figsize=(6.4, 3.6))
            for m in ("reptile", "dlearning", "transfer"):
                vals = [[_at(r[m]["figures"], k)["mean_settle_steps"] for r in runs] for k in steps]
                srows.append([esc(m)] + [ms_html(v, 3, "none settled") for v in vals])
                pts = [(k, a, b) for k, (a, b, _) in ((k, mean_sd(v)) for k, v in zip(steps, vals)) if a is not None]
                ax.errorbar([p[0] for p in pts], [p[1] for p in pts], yerr=[p[2] for p in pts], marker="o", capsize=3, label=m)
            for base in ("lqr_nominal", "lqr_scheduled"):
                v = mean_sd([r[base]["mean_settle_steps"] for r in runs if base in r])[0]
                if v is not None:
                    ax.axhline(v, ls=":" if base == "lqr_nominal" else "--", color="gray" if base == "lqr_nominal" else "k",
                               label=base.replace("_", " "))
            ax.set_xscale("symlog", linthresh=1)
            ax.set_xlim(-0.5, 1.5 * max(steps))
            ax.set_xlabel("adaptation iterations")
            ax.set_ylabel("mean settle step (0.01 s)")
            ax.legend(fontsize=8)
            out.append(figure_png(fig, f"convergence time of the successful runs vs adaptation iterations ({cfg}); lower is faster.",
                                  f"{system}-{cfg}-settle"))
            out.append("<p>Mean settle step (convergence time, steps of 0.01 s) of the successful runs:</p>"
                       + table(["method"] + [str(k) for k in steps], srows, [False] + [True] * len(steps)))
    if "shift" in res[0]:
        rows_by = [r["shift"]["rows"] for r in res]
        shifts = [row["shift"] for row in rows_by[0]]
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        trows = []
        for m in ("lqr_nominal", "lqr_scheduled", "reptile_meta_init", "reptile_adapted"):
            vals = [[rb[i][m]["success_rate"] for rb in rows_by] for i in range(len(shifts))]
            ax.plot(shifts, [100 * (mean_sd(v)[0] or 0) for v in vals], marker="o", label=m.replace("_", " "))
            trows.append([esc(m.replace("_", " "))] + [ms_html(v) for v in vals])
        ax.set_xlabel("factor on mass and inertia")
        ax.set_ylabel("success rate (%)")
        ax.axvspan(0.5, 1.5, color="0.93", zorder=0, label="training range")
        ax.legend(fontsize=8)
        it = res[0]["shift"]["iterations"]
        out.append("<h3>Mass-shift robustness</h3>")
        out.append(figure_png(fig, f"Success rate vs the factor on mass and inertia; Reptile adapted = {it} adaptation iterations at that factor.", "uav-shift"))
        out.append(table(["method"] + [f"{s:g}x" for s in shifts], trows, [False] + [True] * len(shifts)))
    return "\n".join(out)


def section_growth(entry: dict, cache: pathlib.Path, plt) -> str:
    from reports.compare import level_overlay
    from reports.html import esc, figure_png, num, table

    rows = entry["result"]["rows"]
    figs = [r["certificate"]["figures"] for r in rows]
    ks = [r["k"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.0, 3.4))
    vol = [f["roa.volume_fraction"]["value"] for f in figs]
    emp = [f["roa.empirical_fraction"]["value"] for f in figs]
    ax.plot(ks, vol, marker="o", label="certified (V ≤ ρ, verified ρ)")
    ax.plot(ks, emp, marker="s", ls="--", label="empirical RoA (simulation)")
    ax.set_xlabel("adaptation iterations on the OOD plant")
    ax.set_ylabel("fraction of the state box")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    trows = [[num(k), num(f["roa.rho"]["value"]), esc(f["roa.rho"]["evidence"]), num(f["roa.volume_fraction"]["value"]),
              num(f["roa.empirical_fraction"]["value"]), num(r["certificate"]["identity"]["wall_time"], digits=3)]
             for k, f, r in zip(ks, figs, rows)]
    out = ["<h3>The certified region of attraction as it grows with adaptation (Reptile, seed "
           f"{entry['unit']['seed']}, OOD pendulum)</h3>",
           figure_png(fig, "Certified and empirical RoA fractions of the state box after k adaptation iterations from the "
                           "meta-initialisation (k = 0: the meta-init at the task's trim). Not a figure of the paper.", "roa-growth"),
           table(["k", "certified ρ", "evidence", "certified volume fraction", "empirical fraction", "certify (s)"], trows,
                 [True, True, False, True, True, True])]
    out.append(level_overlay([r["certificate"] for r in rows], [f"k = {k}" for k in ks], plt, [cache] * len(rows)))
    return "\n".join(out)


def certified_figure(table: dict, steps: list[int], plt, title: str | None = None):
    """Certified volume fraction and simulated RoA fraction against adaptation steps, plain vs
    ``--certify`` (a :func:`train.certified.curves_summary` table): mean, band min-max over seeds."""
    from train.certified import MODES

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    for ax, what, label in zip(axes, ("volume_fraction", "empirical_fraction"),
                               ("certified volume fraction", "simulated RoA fraction")):
        for mode, style in zip(MODES, ("o--", "s-")):
            cells = [table[f"{mode}|{k}|{what}"] for k in steps]
            ax.plot(steps, [c["mean"] for c in cells], style, label=f"{mode} (mean)")
            ax.fill_between(steps, [c["min"] for c in cells], [c["max"] for c in cells], alpha=0.2)
        ax.set_xlabel("adaptation steps K'")
        ax.set_ylabel(label)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title + " (mean; band: min-max over seeds)")
    fig.tight_layout()
    return fig


def section_certified(entries: list[dict], plt) -> str:
    """Certified adaptation (units pendulum_certified): the figure over steps and the table."""
    from reports.html import esc, figure_png, table
    from train.certified import MODES, curves_summary

    res = [e["result"] for e in entries]
    steps = res[0]["steps"]
    summ = curves_summary([r["curves"] for r in res], steps)
    xi = ", ".join(f"{k} = {v:g}" for k, v in res[0]["xi"].items())

    def cell(mode: str, k: int, fig: str) -> str:
        c = summ[f"{mode}|{k}|{fig}"]
        return f"{c['mean']:.3f} ± {c['std']:.3f} [{c['min']:.3f}, {c['max']:.3f}]"

    rows = [[esc(mode), esc(k), cell(mode, k, "volume_fraction"), cell(mode, k, "empirical_fraction")]
            for mode in MODES for k in steps]
    logs = [rec for r in res for rec in r["curves"]["certified_log"] if rec["unit"] > 0]
    kept = sum(1 for rec in logs if rec["kept"])
    chosen: dict[str, int] = {}
    for rec in logs:
        chosen[rec["chosen"]] = chosen.get(rec["chosen"], 0) + 1
    seeds = ", ".join(str(e["unit"]["seed"]) for e in entries)
    return ("<h2>Certified adaptation: the certified region along adaptation (not in the paper)</h2>"
            f"<p>OOD pendulum ({esc(xi)}), seeds {esc(seeds)}; a Reptile meta-checkpoint at the --quick preset's sizes per "
            f"seed; certifier <code>{esc(res[0]['certifier'])}</code>. <b>plain</b>: <code>train.adapt</code>, the closed loop "
            "(V, π) certified after each step; <b>certified</b>: <code>train.adapt --certify</code>, which keeps a step only "
            "if the best of its candidate V's (the previous, the adapted and the refitted one) certifies no smaller a volume "
            f"fraction. Of its {len(logs)} steps {kept} were kept; chosen: "
            f"{esc(', '.join(f'{k} {v}' for k, v in sorted(chosen.items())))}.</p>"
            + figure_png(certified_figure(summ, steps, plt), "Certified volume fraction (Monte Carlo volume of the verified "
                         "set {V ≤ ρ}) and simulated RoA fraction (RK4 runs of the true plant) after K' steps; mean over "
                         "seeds, band min–max.", "certified-adaptation")
            + table(["mode", "K'", "certified volume fraction: mean ± sd [min, max]", "simulated RoA fraction"], rows,
                    [False, True, False, False]))


def section_ablation(by_system: dict[str, list[dict]], plt) -> str:
    from reports.html import figure_png

    panels = [s for s in PANELS if by_system.get(s)]
    if not panels:
        return ""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, s in zip(axes[0], panels):
        res = [e["result"] for e in by_system[s]]
        key, ylab, scale = metric(s)
        for m, lab in (("reptile", "Reptile"), ("dlearning", "D-learning")):
            if s == "pendulum":  # the OOD success curves
                curves = [r["ood"][m]["success"] for r in res]
                field = None
            else:
                cfg = next(iter(res[0]["configs"]))
                curves = [r["configs"][cfg][m]["figures"] for r in res]
                field = key
            steps = _sorted_steps(curves[0])
            ys = [mean_sd([_step_value(c, k, field) for c in curves])[0] for k in steps]
            ax.plot([k for k, y in zip(steps, ys) if y is not None], [scale * y for y in ys if y is not None], marker="o", label=lab)
        ax.set_xscale("symlog", linthresh=1)
        ax.set_title(s)
        ax.set_xlabel("adaptation iterations")
        ax.set_ylabel(ylab)
        if key != "success_rate":
            ax.set_yscale("log")
        ax.legend(fontsize=8)
    return ("<h2>Ablation: Reptile initialisation vs plain D-learning</h2>"
            + figure_png(fig, "Same networks, same D-learning settings and budget; the only difference is the initialisation "
                              "(Reptile meta-init vs fresh networks). Means over seeds.", "ablation"))


def section_cost(entry: dict) -> str:
    from reports.html import esc, num, table

    res = entry["result"]
    rows = [[num(r["K"]), num(r["reptile"]["peak_mib"]), num(r["maml"]["peak_mib"]), num(r["memory_ratio"], digits=3),
             num(r["reptile"]["seconds"]), num(r["maml"]["seconds"]), num(r["time_ratio"], digits=3)] for r in res["rows"]]
    return ("<h2>Reptile vs MAML: cost of one meta-gradient</h2>"
            f"<p class='small'>Pendulum, {res['samples']} samples per batch, one task, CPU; peak memory = growth of the "
            f"process's peak resident set during the meta-gradient. Paper: {esc(PAPER['cost'])}</p>"
            + table(["K", "Reptile peak (MiB)", "MAML peak (MiB)", "MAML/Reptile memory", "Reptile (s)", "MAML (s)", "MAML/Reptile time"],
                    rows, [True] * 7))


def render(entries: dict[str, dict], args_line: str, wall: float, out: pathlib.Path) -> pathlib.Path:
    from reports.html import esc, page, pyplot, table, write

    plt = pyplot()
    by_system: dict[str, list[dict]] = {}
    for e in entries.values():
        by_system.setdefault(e["unit"]["system"], []).append(e)
    for v in by_system.values():
        v.sort(key=lambda e: e["unit"]["seed"] if e["unit"]["seed"] is not None else -1)
    quick = any(e["unit"]["quick"] for e in entries.values())

    body = [f"<h1>adaptcert: the paper's experiments{' (quick: figures are meaningless)' if quick else ''}</h1>",
            (f"<p>Command: <code>{esc(args_line)}</code><br>Code version {esc(code_version())}; written "
            f"{esc(datetime.datetime.now(datetime.UTC).isoformat(timespec='seconds'))}; this run's wall time "
            f"{wall / 60:.1f} min (cached units cost nothing). Machine: {os.cpu_count()} CPU cores, one torch thread per unit.</p>")]
    trows = [[esc(name), esc(e["unit"]["seed"]), f"{e['seconds']:.0f}",
              f"{e['result'].get('meta_seconds', e['result'].get('table2', {}).get('meta_seconds', float('nan'))):.0f}"
              if e["unit"]["system"] != "cost" else "–", esc(e["finished"])] for name, e in sorted(entries.items())]
    body.append("<details><summary>Units, wall times and settings</summary>"
                + table(["unit", "seed", "wall time (s)", "meta-training (s)", "finished"], trows, [False, False, True, True, False])
                + "<p class='small'>Settings: the defaults of <code>train.settings.for_system</code> (see each checkpoint's record); "
                "certificates: RoA settings of <code>certify.run</code> without Proposition 2.</p></details>")
    if by_system.get("pendulum"):
        body.append(section_pendulum(by_system["pendulum"], by_system.get("pendulum_roa", []), plt, out / "cache"))
    if by_system.get("pendulum_growth"):
        body.append(section_growth(by_system["pendulum_growth"][0], out / "cache", plt))
    if by_system.get("pendulum_certified"):
        body.append(section_certified(by_system["pendulum_certified"], plt))
    for s in ("car", "uav"):
        if by_system.get(s):
            body.append(section_adaptation(s, by_system[s], plt))
    for name in ("pendulum_sweep", "uav_sweep"):
        if by_system.get(name):
            body.append(difficulty.section(difficulty.merge([e["result"] for e in by_system[name]]), plt,
                                           f"Difficulty sweeps: {name.split('_')[0]} (a protocol that discriminates)"))
    body.append(section_ablation(by_system, plt))
    if by_system.get("cost"):
        body.append(section_cost(by_system["cost"][0]))
    return write(out / "report.html", page("adaptcert: paper experiments", "\n".join(body)))
