"""python -m reports.certificate: one self-contained HTML report of a certificate.

The report shows the verdicts and every figure with its evidence level, the identity block and
the counterexamples from the JSON alone. With the checkpoint (``--ckpt``, or the path recorded in
the certificate when its sha256 still matches) it also draws the region of attraction: the
certified and upper level sets over the state box (2-D slices through 0 for more states) with
simulated trajectories of the true plant and the empirical RoA, and for 2-state plants the map of
the sound decrease bound sup Vdot per branch-and-bound box.

Examples:
  python -m reports.certificate cert.json --out report.html
  python -m reports.certificate cert.json --ckpt adapted.pt --out report.html
Exit status 0 when the report was written, 2 on bad input (one line on stderr, no output file).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch

from adaptcert.plumbing import UsageError, add_common_arguments, check_output, make_parser
from certify.certificate import KIND, Certificate, Evidence, Figure, Name, load_certificate
from certify.closedloop import ClosedLoop
from certify.lyapunov import P_of_record
from certify.roa import converges
from reports.html import esc, evidence, figure_png, num, page, pyplot, run_cli, table, write

#: grid points per axis of the slice pictures, and of the simulated empirical RoA
GRID = 161
SIM_GRID = 21


def _f(cert: Certificate, name: str) -> Figure | None:
    return cert.figure(name)


def _value(cert: Certificate, name: str):
    return cert.value(name)


# ----------------------------------------------------------------------------- sections


def verdict_block(cert: Certificate) -> str:
    rho, vol = _f(cert, "roa.rho"), _f(cert, "roa.volume_fraction")
    verdict = _f(cert, "margins.verdict")
    lines = []
    good = rho is not None and rho.get("evidence") == "verified" and (rho.get("value") or 0) > 0
    if good:
        ult_name = rho.get("ultimate") or Name.LMI_ULTIMATE  # the ellipsoid rho0 lies in: the LMI's or the core's
        ult = _value(cert, ult_name) or 0.0
        goal = ("converges to the equilibrium" if ult == 0 else
                f"ends within {{x<sup>T</sup>P x ≤ {num(ult, ult_name, 3)}}} of the equilibrium (f(0) is enclosed, not exactly 0)")
        lines.append(f"Region of attraction <b>proven</b>: every state of the box with V(x) ≤ ρ = {num(rho['value'], 'roa.rho', 6)} "
                     f"{goal} {evidence('verified')}.")
        if vol:
            ci = vol.get("ci") or [None, None]
            lines.append(f"That set fills {num(vol['value'], 'roa.volume_fraction')} of the state box "
                         f"({100 * (1 - vol.get('beta', 0.001)):.1f}% interval {num(ci[0])}–{num(ci[1])}, n = {vol.get('n')}) {evidence(vol['evidence'])}.")
    elif rho is not None:
        lines.append(f"No region of attraction was proven (ρ: {num(rho.get('value'), 'roa.rho')} {evidence(rho.get('evidence'))}).")
    rv, rb = _f(cert, Name.REACH_VOLUME), _f(cert, Name.REACH_BOXES)
    if good and rv is not None and rv.get("value") is not None:
        ci = rv.get("ci") or [None, None]
        lines.append(f"Reach, then Lyapunov: {rb['value']} boxes of states are proven to enter that set "
                     f"{evidence(rb['evidence'])}; with them the certified region fills {num(rv['value'], Name.REACH_VOLUME)} of "
                     f"the box (interval {num(ci[0])}–{num(ci[1])}, n = {rv.get('n')}) {evidence(rv['evidence'])}.")
    samp = _f(cert, "roa.rho_sampled")
    if samp is not None and samp.get("value") is not None and (not good or samp["value"] > rho["value"] * 1.0001):
        lines.append(f"Sampled level ρ = {num(samp['value'], 'roa.rho_sampled', 6)}: V decreased at all n = {samp.get('n')} uniform "
                     f"samples of its ring (violating fraction ≤ {num(samp.get('scenario_bound'), digits=3)} at confidence "
                     f"{1 - samp.get('beta', 0.001):.3g}) {evidence('sampled')}; not a proof.")
    lmi = _f(cert, "lmi.ellipsoid_c")
    if lmi is not None:
        lines.append(f"Local certificate (LMI ellipsoid, c = {num(lmi['value'], 'lmi.ellipsoid_c')}) {evidence(lmi['evidence'])}.")
    core = _f(cert, Name.CORE_C)
    if core is not None:
        lines.append(f"Proven core (Jacobian enclosures in P's norm, c = {num(core['value'], Name.CORE_C)}) "
                     f"{evidence(core['evidence'])}.")
    if verdict is not None:
        word = {True: "holds", False: "fails"}.get(verdict.get("value"), "undecided")
        lines.append(f"Proposition 2 robustness condition c_δ &lt; η₀ on the margin domain: <b>{word}</b> {evidence(verdict.get('evidence'))}.")
    klass = "good" if good and (verdict is None or verdict.get("value") is not False) else ("bad" if not good else "mixed")
    return f'<div class="verdict {klass}">' + "<br>".join(lines) + "</div>"


def figures_table(cert: Certificate) -> str:
    rows = []
    for name, f in cert.figures.items():
        extra = []
        if f.get("n") is not None:
            extra.append(f"n = {f['n']}")
        if f.get("ci"):
            extra.append(f"CI [{num(f['ci'][0])}, {num(f['ci'][1])}]")
        if f.get("scenario_bound") is not None:
            extra.append(f"P(violation) ≤ {num(f['scenario_bound'], digits=3)} at confidence {1 - f.get('beta', 0):.3g}")
        if f.get("n_boxes") is not None:
            extra.append(f"{f['n_boxes']} boxes")
        if f.get("state") is not None:
            extra.append(f"at x = {esc(_vec(f['state']))}")
        if f.get("claim"):
            extra.append(f"claim: {esc(f['claim'])}")
        rows.append([f"<code>{esc(name)}</code>", num(f.get("value"), name, 6), evidence(f.get("evidence")),
                     esc(f.get("method", "")) + (f"<br><span class='small'>{'; '.join(extra)}</span>" if extra else "")])
    return table(["figure", "value", "evidence", "how it was obtained"], rows, [False, True, False, False])


def _vec(x) -> str:
    return "(" + ", ".join(f"{float(v):.4g}" for v in x) + ")"


def identity_block(cert: Certificate) -> str:
    ident = cert.identity
    ck = ident.get("checkpoint") or {}
    xi = ident.get("xi") or {}
    rows = [["system", esc(ident.get("system"))],
            ["xi", esc(", ".join(f"{k} = {v:g}" for k, v in xi.items()) if isinstance(xi, dict) else xi)],
            ["time", esc(f"{ident.get('time')} (dt = {ident.get('dt')})")],
            ["state box", esc(_box_text(ident.get("box")))],
            ["input bounds", esc(_box_text(ident.get("u_bounds")))],
            ["checkpoint", esc(f"{ck.get('path', '–')} (method {ck.get('method', '–')}, seed {ck.get('seed', '–')})")],
            ["checkpoint sha256", f"<code>{esc(ck.get('sha256') or '–')}</code>"],
            ["code version", f"<code>{esc(ident.get('code_version'))}</code>"],
            ["created", esc(ident.get("created"))],
            ["wall time", num(ident.get("wall_time"), "identity.wall_time", 3) + " s"],
            ["schema", esc(f"{KIND} v{cert.schema_version}")]]
    if isinstance(ident.get("arithmetic"), dict):
        rows.insert(5, ["arithmetic covered", esc(ident["arithmetic"].get("text", ""))])
    lyap = ident.get("lyapunov")
    rows.insert(6, ["Lyapunov candidate V", esc("the checkpoint's V" if not isinstance(lyap, dict) else
                                                f"x^T P x from pi's linearisation ({lyap.get('equation', '')}; "
                                                f"P in identity.lyapunov.P; Proposition 2 uses the checkpoint's V and D)")])
    proof = cert.details.get("proof")
    if isinstance(proof, dict) and proof.get("file"):
        rows.append(["stored proof", esc(f"{proof['file']} (sha256 {proof.get('sha256')}); replay it with "
                                         "python -m certify.check")])
    import json

    settings = esc(json.dumps(ident.get("settings"), indent=1))
    return (table(["", ""], rows) + f"<details><summary>Settings</summary><pre class='small'>{settings}</pre></details>")


def _box_text(box) -> str:
    if not box:
        return "–"
    lo, hi = box
    return " × ".join(f"[{a:.4g}, {b:.4g}]" for a, b in zip(lo, hi))


def counterexamples_block(cert: Certificate, names: list[str] | None) -> str:
    cx = cert.counterexamples
    if not cx:
        return "<p>None: no claim of this certificate was refuted.</p>"
    rows = []
    for c in cx:
        x = c.get("x") or c.get("state")
        rows.append([esc(c.get("role", "")), esc(c.get("claim", "")), esc(_vec(x) if x is not None else "–"),
                     num(c.get("V")), num(c.get("g"))])
    head = "state" + (f" ({', '.join(names)})" if names else "")
    return ("<p class='small'>States where a claim fails in plain float64 evaluation (the upper limit of ρ is such a state: "
            "it marks where a larger level would fail).</p>" + table(["role", "claim", head, "V(x)", "g(x)"], rows))


def margins_figure(cert: Certificate, plt) -> str:
    names = [("eta0", "η₀ (inf of −V̇ on the ring)"), ("c_delta", "c_δ")]
    vals = {n: {lvl: _value(cert, f"margins.{n}.{lvl}") for lvl in ("sampled", "verified")} for n, _ in names}
    if all(v is None for d in vals.values() for v in d.values()):
        return "<p>Proposition 2 was not computed for this certificate.</p>"
    fig, ax = plt.subplots(figsize=(6.0, 2.6))
    ys, labels = [], []
    for i, (n, lab) in enumerate(names):
        for j, lvl in enumerate(("sampled", "verified")):
            v = vals[n][lvl]
            if v is None:
                continue
            y = 2 * i + 0.8 * j
            ax.barh(y, v, height=0.7, color=("#2b6cb0" if lvl == "sampled" else "#2f855a"), alpha=0.85)
            ax.text(v, y, f" {v:.3g}", va="center", fontsize=8)
            ys.append(y)
            labels.append(f"{lab} [{lvl}]")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(ys, labels, fontsize=8)
    ax.set_xlabel("value")
    cap = ("Proposition 2 needs c_δ &lt; η₀: the drift of V̇ under the task's dynamics relative to the mean dynamics must stay "
           "below the decrease margin. Sampled values are attained at stored states (a sampled η₀ is an upper bound of the "
           "infimum, a sampled c_δ a lower bound of the supremum); verified ones are sound bounds over the whole domain.")
    extra = []
    for n in ("L_V", "eps_delta"):
        for lvl in ("sampled", "verified"):
            v = _value(cert, f"margins.{n}.{lvl}")
            if v is not None:
                extra.append(f"{n} ({lvl}) = {num(v, f'margins.{n}.{lvl}')}")
    fit = _f(cert, "margins.D_fit")
    if fit:
        extra.append(f"D's fit error max |D − V̇| = {num(fit['value'], 'margins.D_fit')} (mean {num(fit.get('mean'))}, sampled)")
    return figure_png(fig, cap, "margins") + ("<p>" + "; ".join(extra) + ".</p>" if extra else "")


# ----------------------------------------------------------------------------- model pictures


def _slice_states(model: ClosedLoop, i: int, j: int, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    lo, hi = (b.to(torch.float64) for b in model.system.box)
    a = torch.linspace(float(lo[i]), float(hi[i]), n, dtype=torch.float64)
    b = torch.linspace(float(lo[j]), float(hi[j]), n, dtype=torch.float64)
    A, B = torch.meshgrid(a, b, indexing="xy")
    X = torch.zeros(n * n, model.system.n_x, dtype=torch.float64)
    X[:, i], X[:, j] = A.reshape(-1), B.reshape(-1)
    return A, B, X


def _V(model: ClosedLoop, X: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return model.V64(X).reshape(-1)


def roa_figures(cert: Certificate, model: ClosedLoop, plt) -> str:
    rho, rho_up = _value(cert, "roa.rho"), _value(cert, "roa.rho_upper")
    sysm = model.system
    names = list(sysm.state_names)
    out = []
    for i, j in [s for s in sysm.report_slices if max(s) < sysm.n_x]:
        A, B, X = _slice_states(model, i, j, GRID)
        Vg = _V(model, X).reshape(GRID, GRID)
        fig, ax = plt.subplots(figsize=(6.4, 4.6))
        pc = ax.pcolormesh(A.numpy(), B.numpy(), torch.log10(Vg.clamp_min(1e-12)).numpy(), shading="auto", cmap="Greys_r", alpha=0.35)
        fig.colorbar(pc, ax=ax, label="log10 V(x)")
        # empirical RoA on a coarse grid of the slice
        As, Bs, Xs = _slice_states(model, i, j, SIM_GRID)
        ok = converges(model, Xs)
        ax.scatter(Xs[ok, i], Xs[ok, j], s=9, c="#2f855a", marker="o", label="simulated: converges")
        ax.scatter(Xs[~ok, i], Xs[~ok, j], s=9, c="#c53030", marker="x", label="simulated: does not")
        if rho_up:
            ax.contour(A.numpy(), B.numpy(), Vg.numpy(), levels=[rho_up], colors=["#dd6b20"], linestyles="dashed", linewidths=1.4)
            ax.plot([], [], color="#dd6b20", ls="--", label=f"upper level {rho_up:.4g} (falsified beyond)")
        if rho:
            # the certified set S = {x in box : V <= rho}: filled, so where it meets the box it shows
            ax.contourf(A.numpy(), B.numpy(), Vg.numpy(), levels=[-1e300, rho], colors=["#2b6cb0"], alpha=0.18)
            ax.contour(A.numpy(), B.numpy(), Vg.numpy(), levels=[rho], colors=["#2b6cb0"], linewidths=2.0)
            ax.plot([], [], color="#2b6cb0", label=f"certified set S: V ≤ {rho:.4g} in the box")
            # trajectories from states on (or just inside) the certified level in the slice
            starts = _on_level(model, X, Vg.reshape(-1), rho, 8)
            if starts is not None:
                roll = sysm.rollout(model.pi64, starts, model.xi_point, horizon=sysm.horizon, method="rk4")
                for k in range(starts.shape[0]):
                    ax.plot(roll.x[:, k, i].numpy(), roll.x[:, k, j].numpy(), color="#553c9a", lw=0.9, alpha=0.8)
                ax.plot([], [], color="#553c9a", label="trajectories from the certified level")
        reach = cert.details.get("reach") if isinstance(cert.details, dict) else None
        if reach and reach.get("lo") and sysm.n_x == 2:
            from matplotlib.patches import Rectangle

            for blo, bhi in zip(reach["lo"], reach["hi"]):
                ax.add_patch(Rectangle((blo[i], blo[j]), bhi[i] - blo[i], bhi[j] - blo[j], facecolor="#38a169",
                                       edgecolor="#276749", lw=0.3, alpha=0.25))
            ax.plot([], [], color="#38a169", lw=6, alpha=0.4,
                    label=f"reach boxes: enter S within {reach.get('horizon', 0):g} s ({len(reach['lo'])})")
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        lo, hi = sysm.box
        ax.set_xlim(float(lo[i]), float(hi[i]))
        ax.set_ylim(float(lo[j]), float(hi[j]))
        ax.legend(fontsize=7, loc="upper right", framealpha=0.9)
        others = "" if sysm.n_x == 2 else " The other states are held at 0 (a slice, not a projection)."
        out.append(figure_png(fig, f"Level sets of V over the state box in ({names[i]}, {names[j]}).{others} "
                                   f"Dots: {SIM_GRID}×{SIM_GRID} RK4 simulations of the true plant (sampled evidence).",
                              f"roa-{names[i]}-{names[j]}"))
    return "<div class='grid'>" + "".join(out) + "</div>"


def _on_level(model: ClosedLoop, X: torch.Tensor, Vx: torch.Tensor, rho: float, k: int) -> torch.Tensor | None:
    """k grid states just inside the certified level (0.9 rho < V <= rho), spread by angle."""
    ring = (Vx <= rho) & (Vx > 0.9 * rho)
    if not bool(ring.any()):
        return None
    P = X[ring]
    nz = [d for d in range(P.shape[1]) if bool((P[:, d] != 0).any())][:2]
    ang = torch.atan2(P[:, nz[1]], P[:, nz[0]]) if len(nz) == 2 else torch.zeros(P.shape[0], dtype=torch.float64)
    order = torch.argsort(ang)
    idx = order[torch.linspace(0, order.numel() - 1, min(k, order.numel())).round().long()]
    return P[idx]


def margin_map(cert: Certificate, state_names: list[str] | None, plt) -> str:
    """2-state plants: the proven boxes the certificate's decrease proof recorded, coloured by
    their sound margin -sup g (details.roa.decrease_boxes; nothing is recomputed here)."""
    rec = ((cert.details or {}).get("roa") or {}).get("decrease_boxes")
    if not rec or not rec.get("g") or cert.evidence(Name.RHO) != Evidence.VERIFIED:
        return ""
    lo, hi, g = (torch.tensor(rec[k], dtype=torch.float64) for k in ("lo", "hi", "g"))
    if lo.dim() != 2 or lo.shape[1] != 2:
        return ""
    import matplotlib.colors as mcolors
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    box = cert.identity["box"]
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    rects = [Rectangle((float(a[0]), float(a[1])), float(b[0] - a[0]), float(b[1] - a[1])) for a, b in zip(lo, hi)]
    coll = PatchCollection(rects, cmap="viridis", edgecolor="white", linewidths=0.15)
    coll.set_array((-g).numpy())
    coll.set_norm(mcolors.LogNorm(vmin=max(1e-6, float((-g).min())), vmax=max(1e-5, float((-g).max()))))
    ax.add_collection(coll)
    fig.colorbar(coll, ax=ax, label="proven margin  −sup g over the box")
    names = state_names or ["x1", "x2"]
    ax.set_xlim(float(box[0][0]), float(box[1][0]))
    ax.set_ylim(float(box[0][1]), float(box[1][1]))
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    return figure_png(fig, f"The {rec.get('n_boxes', len(g))} branch-and-bound boxes of the certificate's decrease proof on "
                           f"{{ρ₀ ≤ V ≤ ρ}}: {len(g)} boxes met the region and were proven, coloured by their sound margin "
                           "−sup g; white space is outside the region (discarded by V's bounds). As recorded by the proof.",
                      "bab-margin-map")


# ----------------------------------------------------------------------------- page


def render(cert: Certificate, model: ClosedLoop | None = None, note: str | None = None) -> str:
    plt = pyplot()
    ident = cert.identity
    xi = ident.get("xi") or {}
    xi_text = ", ".join(f"{k} = {v:g}" for k, v in xi.items()) if isinstance(xi, dict) else str(xi)
    body = [f"<h1>Certificate: {esc(ident.get('system'))} ({esc(xi_text)})</h1>", verdict_block(cert)]
    names = list(model.system.state_names) if model is not None else None
    body.append("<h2>Region of attraction</h2>")
    if model is not None:
        body.append(roa_figures(cert, model, plt))
    else:
        body.append(f"<p class='small'>{esc(note or 'No checkpoint: the level-set pictures need the checkpoint (--ckpt).')}</p>")
    body.append(margin_map(cert, names, plt))
    body += ["<h2>Proposition 2 margins</h2>", margins_figure(cert, plt),
             "<h2>Every figure</h2>", figures_table(cert),
             "<h2>Counterexamples</h2>", counterexamples_block(cert, names),
             "<h2>Identity</h2>", identity_block(cert),
             "<p class='small'>Evidence levels: <b>verified</b> = a sound computation over the whole region; <b>sampled</b> = "
             "seen on the stated number of samples (with its scenario bound); <b>falsified</b> = refuted by a stored state; "
             "<b>undecided</b> = neither proven nor refuted within the budget.</p>"]
    return page(f"adaptcert certificate: {ident.get('system')}", "\n".join(body))


def model_from_checkpoint(cert: Certificate, path: str | None, base: str | pathlib.Path | None = None) -> tuple[ClosedLoop | None, str | None]:
    """The certified closed loop for the pictures: from ``path`` (must match the certificate's hash), else from the
    recorded path (as given, or relative to ``base``, the certificate's folder) when it still exists
    with the same hash; else (None, why)."""
    from train.checkpoint import load  # this module's CLI reads checkpoints; its rendering never does
    from train.nets import QuadraticV

    ident = cert.identity
    ck = ident.get("checkpoint") or {}
    want = ck.get("sha256")
    given = path is not None
    if not given:
        rec = ck.get("path")
        if rec and not pathlib.Path(rec).is_file() and base is not None and (pathlib.Path(base) / rec).is_file():
            rec = str(pathlib.Path(base) / rec)
        if not rec or not pathlib.Path(rec).is_file():
            return None, "The checkpoint recorded in the certificate is not here; give --ckpt for the level-set pictures."
        path = rec
    ckpt = load(path, system=ident.get("system"))  # its meta carries the file's sha256
    if want and ckpt.meta["sha256"] != want:
        if given:
            raise UsageError(f"{path} is not the checkpoint this certificate was made from (sha256 differs)")
        return None, f"The file at the recorded checkpoint path {path} has changed since certification; pictures left out."
    xi = ident.get("xi")
    xi_t = torch.tensor([float(xi[n]) for n in ckpt.system.params.names], dtype=torch.float64) if isinstance(xi, dict) else ckpt.xi
    lyap = ident.get("lyapunov")  # V from pi's linearisation (certify.run --lyapunov linearised), P as stored
    try:
        V = ckpt.V if lyap is None else QuadraticV(torch.as_tensor(P_of_record(lyap, ckpt.system.n_x), dtype=torch.float64))
    except ValueError as e:
        raise UsageError(f"the certificate's V: {e}") from None
    return ClosedLoop(ckpt.system, V, ckpt.pi, xi_t, ident.get("time", "continuous"), ident.get("dt"),
                      _box(ident.get("box")), _box(ident.get("u_bounds"))), None


def _box(b) -> tuple[torch.Tensor, torch.Tensor] | None:
    return None if not b else (torch.tensor(b[0], dtype=torch.float64), torch.tensor(b[1], dtype=torch.float64))


def write_report(cert: Certificate, out: str | pathlib.Path, model: ClosedLoop | None = None, note: str | None = None) -> pathlib.Path:
    return write(out, render(cert, model, note))


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m reports.certificate", __doc__)
    p.add_argument("certificate", help="certificate JSON (certify.run output)")
    p.add_argument("--ckpt", help="the checkpoint it certifies (for the pictures; default: the recorded path)")
    p.add_argument("--out", required=True, help="HTML file to write")
    add_common_arguments(p, progress=False)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> pathlib.Path:
        out = check_output(args.out)
        cert = load_certificate(args.certificate)
        model, note = model_from_checkpoint(cert, args.ckpt, pathlib.Path(args.certificate).parent)
        return write_report(cert, out, model, note)

    return run_cli(body, args.out, args.threads)


if __name__ == "__main__":
    sys.exit(main())
