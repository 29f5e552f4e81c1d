"""python -m reports.compare: several certificates side by side in one HTML page.

For example LQR vs D-learning vs Reptile on one task, or one method across adaptation steps (the
certified RoA as it grows with adaptation). The table holds every certificate's headline figures
with their evidence; the bar chart the certified volume fraction with its confidence interval and
the empirical RoA fraction; when the checkpoints are at hand (recorded paths with matching sha256)
and the plant has two states, the certified level sets are drawn over one another.

Examples:
  python -m reports.compare lqr.json dlearning.json reptile.json --out compare.html
  python -m reports.compare k1.json k2.json k5.json --labels "1 step" "2 steps" "5 steps" --out growth.html
Exit status 0 when the page was written, 2 on bad input (one line on stderr, no output file).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch

from adaptcert.plumbing import UsageError, add_common_arguments, check_output, make_parser
from certify.certificate.document import Certificate, Figure, as_certificate, load_certificate
from reports.certificate import model_from_checkpoint
from train.checkpoint import CheckpointError
from reports.html import esc, evidence, figure_png, num, page, pyplot, run_cli, table, write

HEADLINE = ("roa.rho", "roa.rho_upper", "roa.volume_fraction", "roa.empirical_fraction", "lmi.ellipsoid_c", "margins.verdict")


def _fig(cert: Certificate, name: str) -> Figure | dict:
    return cert.figure(name) or {}


def render(docs: list[Certificate | dict], labels: list[str], bases: list | None = None) -> str:
    """The comparison page of certificates (typed, or their JSON documents)."""
    docs = [as_certificate(d) for d in docs]
    plt = pyplot()
    systems_ = {d.identity["system"] for d in docs}
    rows = []
    for lab, d in zip(labels, docs):
        cells = [esc(lab)]
        for name in HEADLINE:
            f = _fig(d, name)
            cells.append((num(f.get("value"), f"{lab}:{name}") + " " + evidence(f.get("evidence"))) if f else "–")
        rho, up = _fig(d, "roa.rho").get("value"), _fig(d, "roa.rho_upper").get("value")
        cells.append(num(rho / up if rho and up else None, digits=3))
        cells.append(num(d.identity.get("wall_time"), digits=3))
        rows.append(cells)
    body = [f"<h1>Certificates compared ({esc(', '.join(sorted(systems_)))})</h1>",
            table(["certificate", "certified ρ", "upper ρ", "certified volume fraction", "empirical RoA fraction", "LMI c",
                   "Proposition 2", "ρ / upper ρ", "wall time (s)"], rows, [False] + [True] * 8)]
    # volume fractions
    fig, ax = plt.subplots(figsize=(max(4.5, 1.1 * len(docs) + 2), 3.4))
    xs = range(len(docs))
    vol = [_fig(d, "roa.volume_fraction") for d in docs]
    emp = [_fig(d, "roa.empirical_fraction") for d in docs]
    for off, series, lab, col in ((-0.2, vol, "certified (V ≤ ρ)", "#2b6cb0"), (0.2, emp, "empirical (simulation)", "#a0aec0")):
        vals = [f.get("value") or 0.0 for f in series]
        err = [[max(0.0, v - (f.get("ci") or [v, v])[0]) for v, f in zip(vals, series)],
               [max(0.0, (f.get("ci") or [v, v])[1] - v) for v, f in zip(vals, series)]]
        ax.bar([x + off for x in xs], vals, width=0.4, yerr=err, capsize=3, color=col, label=lab)
    ax.set_xticks(list(xs), labels, rotation=20 if len(docs) > 4 else 0)
    ax.set_ylabel("fraction of the state box")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    body.append(figure_png(fig, "Certified and empirical RoA as fractions of the state box, with their Clopper–Pearson intervals "
                                "(both Monte Carlo estimates: sampled evidence; the certified set itself is proven where ρ is verified).",
                           "volume-fractions"))
    overlay = level_overlay(docs, labels, plt, bases)
    if overlay:
        body.append(overlay)
    body.append("<p class='small'>Each certificate's own report (<code>python -m reports.certificate</code>) shows every figure and "
                "how it was obtained.</p>")
    return page("adaptcert: certificates compared", "\n".join(body))


def level_overlay(docs: list[Certificate | dict], labels: list[str], plt, bases: list | None = None) -> str:
    """Certified level sets {V <= rho} of 2-state certificates over one box (needs their checkpoints)."""
    docs = [as_certificate(d) for d in docs]
    models = []
    for lab, d, base in zip(labels, docs, bases or [None] * len(docs)):
        try:
            model, _ = model_from_checkpoint(d, None, base)
        except (CheckpointError, ValueError, OSError):  # a checkpoint that cannot be read leaves its curve out
            model = None
        rho = _fig(d, "roa.rho")
        if model is not None and model.system.n_x == 2 and rho.get("evidence") == "verified" and rho.get("value"):
            models.append((lab, model, rho["value"]))
    if not models:
        return ""
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    sysm = models[0][1].system
    lo, hi = (b.to(torch.float64) for b in sysm.box)
    n = 161
    a = torch.linspace(float(lo[0]), float(hi[0]), n, dtype=torch.float64)
    b = torch.linspace(float(lo[1]), float(hi[1]), n, dtype=torch.float64)
    A, B = torch.meshgrid(a, b, indexing="xy")
    X = torch.stack([A.reshape(-1), B.reshape(-1)], -1)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (lab, model, rho) in enumerate(models):
        with torch.no_grad():
            Vg = model.V64(X).reshape(n, n)
        ax.contour(A.numpy(), B.numpy(), Vg.numpy(), levels=[rho], colors=[colors[k % len(colors)]], linewidths=1.8)
        ax.plot([], [], color=colors[k % len(colors)], label=lab)
    names = list(sysm.state_names)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_xlim(float(lo[0]), float(hi[0]))
    ax.set_ylim(float(lo[1]), float(hi[1]))
    ax.legend(fontsize=8)
    return figure_png(fig, "Certified level sets {V ≤ ρ} of each certificate over the state box (each proven to lie in the region "
                           "of attraction of its own closed loop).", "level-overlay")


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m reports.compare", __doc__)
    p.add_argument("certificates", nargs="+", help="certificate JSON files, in the order to show them")
    p.add_argument("--labels", nargs="+", help="one label per certificate (default: method and xi from each)")
    p.add_argument("--out", required=True, help="HTML file to write")
    add_common_arguments(p, progress=False)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> pathlib.Path:
        out = check_output(args.out)
        docs = [load_certificate(c) for c in args.certificates]
        if args.labels and len(args.labels) != len(docs):
            raise UsageError(f"{len(args.labels)} labels for {len(docs)} certificates")
        labels = args.labels or [_label(d, i) for i, d in enumerate(docs)]
        return write(out, render(docs, labels, [pathlib.Path(c).parent for c in args.certificates]))

    return run_cli(body, args.out, args.threads)


def _label(cert: Certificate, i: int) -> str:
    ck = cert.identity.get("checkpoint") or {}
    return f"{i + 1}: {ck.get('method') or 'certificate'}"


if __name__ == "__main__":
    sys.exit(main())
