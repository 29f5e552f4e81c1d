"""HTML reports: self-contained pages whose numbers are the certificate's, opened in a real browser."""

from __future__ import annotations

import html.parser
import json
import math
import os
import pathlib
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from tests.helpers import CI_CKPT, COMMITTED, ROOT

CKPT = CI_CKPT
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


def _cli(module: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True, env=env, timeout=600)


@pytest.fixture(scope="module")
def certified(tmp_path_factory):
    """The committed CI checkpoint certified with the CLI, with its HTML report (--html)."""
    d = tmp_path_factory.mktemp("cert")
    r = _cli("certify.run", "--ckpt", str(CKPT), "--out", str(d / "cert.json"), "--html", str(d / "report.html"),
             "--quick", "--no-time-limits", "--no-progress")
    assert r.returncode == 0, r.stderr
    return d, json.loads((d / "cert.json").read_text())


class Spans(html.parser.HTMLParser):
    """Collects data-key/data-value spans, figures, images and any external reference."""

    def __init__(self):
        super().__init__()
        self.values: dict[str, str] = {}
        self.figures: list[str] = []
        self.images = 0
        self.external: list[str] = []
        self.scripts = 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "data-key" in a and "data-value" in a:
            self.values[a["data-key"]] = a["data-value"]
        if tag == "figure":
            self.figures.append(a.get("data-figure"))
        if tag == "img":
            self.images += 1
            if not a.get("src", "").startswith("data:image/png;base64,"):
                self.external.append(a.get("src"))
        if tag == "script":
            self.scripts += 1
        for k in ("href", "src"):
            if a.get(k, "").startswith(("http:", "https:", "//")):
                self.external.append(a[k])


class FigureImages(html.parser.HTMLParser):
    """The number of inlined PNG images inside each ``<figure data-figure=...>`` of a page."""

    def __init__(self):
        super().__init__()
        self.images: dict[str, int] = {}
        self._figure: str | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "figure":
            self._figure = a.get("data-figure") or ""
            self.images.setdefault(self._figure, 0)
        elif tag == "img" and self._figure is not None and a.get("src", "").startswith("data:image/png;base64,"):
            self.images[self._figure] += 1

    def handle_endtag(self, tag):
        if tag == "figure":
            self._figure = None


def parse(path: pathlib.Path) -> Spans:
    p = Spans()
    p.feed(path.read_text(encoding="utf-8"))
    return p


VOID = {"br", "img", "meta", "hr", "input", "link", "wbr", "col", "area", "base", "source"}


class Visible(html.parser.HTMLParser):
    """The visible text of a page: of every element carrying a given attribute (``texts[attr]``, in
    document order) and of every table row (``rows``: the cells' texts); images and styles are not text."""

    def __init__(self, attrs: tuple[str, ...] = ("data-claim", "data-set", "data-verdict")):
        super().__init__()
        self.watch = attrs
        self.texts: dict[str, list[str]] = {a: [] for a in attrs}
        self.keys: dict[str, list[str]] = {a: [] for a in attrs}
        self.rows: list[list[str]] = []
        self._open: list[list] = []  # [attr, depth, pieces]
        self._depth = 0
        self._row: list[str] | None = None
        self._cell: list[str] | None = None
        self._skip = 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag in ("style", "script", "title"):
            self._skip += 1
        if tag == "tr":
            self._row = []
        if tag in ("td", "th"):
            self._cell = []
        if tag in ("td", "th", "tr", "li", "p", "br", "div", "details", "summary", "ul", "table"):
            for o in self._open:  # a block or a cell starts: a word boundary in the visible text
                o[2].append(" ")
        if tag in VOID:
            return
        self._depth += 1
        for w in self.watch:
            if w in a:
                self._open.append([w, self._depth, []])
                self.keys[w].append(a[w] or "")

    def handle_endtag(self, tag):
        if tag in ("style", "script", "title"):
            self._skip -= 1
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append(" ".join("".join(self._cell).split()))
            self._cell = None
        if tag == "tr" and self._row is not None:
            self.rows.append(self._row)
            self._row = None
        if tag in VOID:
            return
        while self._open and self._open[-1][1] == self._depth:
            w, _, pieces = self._open.pop()
            self.texts[w].append(" ".join("".join(pieces).split()))
        self._depth -= 1

    def handle_data(self, data):
        if self._skip:
            return
        for o in self._open:
            o[2].append(data)
        if self._cell is not None:
            self._cell.append(data)


def visible(page: str) -> Visible:
    v = Visible()
    v.feed(page)
    return v


@pytest.mark.slow
def test_certificate_report_numbers_equal_the_json(certified):
    d, doc = certified
    page = parse(d / "report.html")
    assert page.external == [] and page.scripts == 0, "the report must open from disk with no network and no scripts"
    for name in ("roa.rho", "roa.volume_fraction", "lmi.ellipsoid_c", "roa.rho_upper", "margins.c_delta.verified"):
        assert float(page.values[name]) == doc["figures"][name]["value"], name
    assert float(page.values["identity.wall_time"]) == doc["identity"]["wall_time"]
    # every figure of the certificate is in the table with its value
    shown = {k for k in page.values if k in doc["figures"]}
    numeric = {k for k, f in doc["figures"].items() if isinstance(f["value"], (int, float)) and not isinstance(f["value"], bool)}
    assert numeric <= shown
    assert {"roa-theta-theta_dot", "bab-margin-map", "margins"} <= set(page.figures)
    assert page.images == len(page.figures)
    text = (d / "report.html").read_text(encoding="utf-8")
    legend = set(re.search(r'data-figure="roa-theta-theta_dot" data-legend="([^"]*)"', text).group(1).split())
    assert {"S", "core", "lmi", "upper", "traj", "converges"} <= legend  # every verified set drawn, beside the falsified level
    v = visible(text)
    assert v.texts["data-claim"][0].startswith(f"Proven: every state of S = {{x ∈ box : V(x) ≤ {doc['figures']['roa.rho']['value']:.6g}}}")
    assert set(v.keys["data-set"]) >= {"S", "core", "lmi"}


@pytest.mark.slow
def test_certificate_report_from_the_json_alone(certified, tmp_path):
    d, doc = certified
    r = _cli("reports.certificate", str(d / "cert.json"), "--out", str(tmp_path / "r.html"))
    assert r.returncode == 0, r.stderr
    page = parse(tmp_path / "r.html")
    # the recorded checkpoint path is the committed file with the same hash: pictures included
    assert "roa-theta-theta_dot" in page.figures
    assert float(page.values["roa.rho"]) == doc["figures"]["roa.rho"]["value"]


@pytest.mark.slow
def test_margin_map_is_drawn_from_the_recorded_proof_not_recomputed(certified, tmp_path, monkeypatch):
    """The report only renders: the map comes from details.roa.decrease_boxes, and no branch-and-bound
    runs while rendering (it would raise here); without the checkpoint the map is still there."""
    import certify.search.bab
    from certify.certificate.document import load_certificate
    from reports.certificate import render

    d, doc = certified
    rec = doc["details"]["roa"]["decrease_boxes"]
    assert len(rec["g"]) == len(rec["lo"]) == len(rec["hi"]) > 0 and max(rec["g"]) < 0  # every box proven
    assert rec["n_boxes"] == doc["details"]["roa"]["decrease"]["n_boxes"]

    def forbidden(*a, **k):
        raise AssertionError("the report reran branch-and-bound")

    monkeypatch.setattr(certify.search.bab, "branch_and_bound", forbidden)
    html = render(load_certificate(d / "cert.json"), None, "no checkpoint")
    figures = FigureImages()
    figures.feed(html)
    assert figures.images.get("bab-margin-map") == 1  # a <figure> of its own, its picture inlined


# ----------------------------------------------------------------------------- what the report says (fast: no certification)

CERTS = COMMITTED
P2 = [[0.36, 0.078], [0.078, 0.039]]  # near the pendulum CI checkpoint's LMI matrix


def _fig(value, evidence, method="m", **extra):
    return {"value": value, "evidence": evidence, "method": method, **extra}


def _pendulum_doc() -> dict:
    """A hand-made pendulum certificate (schema 2) with every kind of verified set, the sampled and the
    falsified level, whose checkpoint is the committed CI one (its V draws the pictures)."""
    return {
        "kind": "adaptcert-certificate", "schema_version": 2,
        "identity": {"system": "pendulum", "xi": {"m": 3.0, "L": 1.0, "b": 1.0}, "time": "continuous", "dt": 0.01,
                     "box": [[-math.pi, -8.0], [math.pi, 8.0]], "u_bounds": [[-50.0], [50.0]],
                     "checkpoint": {"path": str(CKPT), "method": "adapted", "seed": 0}, "settings": {}, "wall_time": 1.0},
        "figures": {
            "lmi.ellipsoid_c": _fig(0.0063, "verified", "LMI; E = {x^T P x <= c} invariant and attractive (P in details.lmi)"),
            "lmi.ultimate_c": _fig(0.0, "verified"),
            "core.ellipsoid_c": _fig(0.39, "verified", "Jacobian enclosures; E invariant and attractive (P in details.core)", clipped=False),
            "core.ultimate_c": _fig(3.9e-07, "verified"),
            "roa.rho": _fig(1.2, "verified", "bisection; each level: Vdot < -kappa V on {rho0 <= V <= rho}; {V <= rho0} inside the "
                                             "proven ellipsoid E (the core's), so every state of S = {x in box : V(x) <= rho} "
                                             "stays in S and ends in the ultimate set {x^T P x <= core.ultimate_c} of E",
                            ultimate="core.ultimate_c"),
            "roa.rho0": _fig(0.1, "verified", "{V <= rho0} inside the proven core's ellipsoid {x^T P x <= core.ellipsoid_c}"),
            "roa.volume_fraction": _fig(0.4, "sampled", n=1000, beta=0.001, ci=[0.35, 0.45]),
            "roa.rho_sampled": _fig(1.35, "sampled", n=500, beta=0.001, scenario_bound=0.0138),
            "roa.rho_upper": _fig(1.5, "falsified", state=[3.14, 0.0], claim="on every face of the box: V > rho or the flow points into the box"),
            "reach.boxes": _fig(2, "verified", "zonotope enclosures until the enclosure lies in T"),
            "reach.volume_fraction": _fig(0.6, "sampled", n=1000, beta=0.001, ci=[0.55, 0.65]),
        },
        "counterexamples": [{"role": "upper limit", "claim": "on every face", "x": [3.14, 0.0], "V": 1.5, "g": None}],
        "details": {"lmi": {"P": P2}, "core": {"P": P2, "clipped": False},
                    "reach": {"lo": [[1.0, 1.0], [-2.0, -6.0]], "hi": [[1.5, 2.0], [-1.0, -5.0]], "horizon": 1.0,
                              "target": "S = {x in box : V(x) <= 1.2}"}},
    }


def _render(doc: dict, model=None) -> str:
    from certify.certificate.document import Certificate
    from reports.certificate import render

    return render(Certificate.from_document(doc), model, "no checkpoint")


def test_first_sentence_of_a_proven_certificate():
    page = visible(_render(_pendulum_doc()))
    assert page.keys["data-verdict"] == ["good"]
    assert page.texts["data-claim"] == [
        "Proven: every state of S = {x ∈ box : V(x) ≤ 1.2} stays in S and ends in the ultimate set {xᵀPx ≤ 3.9e-07} of E_c "
        f"(continuous time, the closed loop of checkpoint {CKPT} at m = 3, L = 1, b = 1) verified."]
    # the committed UAV LQR certificate: its own method text, its own numbers
    doc = json.loads((CERTS / "uav_lqr.cert.json").read_text())
    f = doc["figures"]
    claim = visible(_render(doc)).texts["data-claim"][0]
    assert claim.startswith(f"Proven: every state of S = {{x ∈ box : V(x) ≤ {f['roa.rho']['value']:.6g}}} stays in S and ends in "
                            f"the ultimate set {{xᵀPx ≤ {f['core.ultimate_c']['value']:.4g}}} of E_c (continuous time, the closed "
                            "loop of checkpoint uav_lqr.pt at m = 0.027, ")


def test_first_sentence_when_nothing_or_only_an_ellipsoid_is_proven():
    # the committed UAV Reptile certificate proves nothing: no "verified" anywhere in the verdict box
    doc = json.loads((CERTS / "uav_reptile.cert.json").read_text())
    page = visible(_render(doc))
    assert page.keys["data-verdict"] == ["bad"] and page.keys["data-set"] == []  # "No set of states is verified."
    claim = page.texts["data-claim"][0]
    assert claim.startswith("Nothing was proven about any set of states: no level set S and no invariant ellipsoid (continuous time,")
    assert claim.endswith(f"ρ is undecided: {doc['figures']['roa.rho']['method']}.")
    assert "verified" not in page.texts["data-verdict"][0].replace("No set of states is verified", "")
    # the case: the LMI ellipsoid proven, no level set (not "No region of attraction" beside "verified")
    doc = _pendulum_doc()
    for k in ("core.ellipsoid_c", "core.ultimate_c", "roa.rho0", "reach.boxes", "reach.volume_fraction"):
        del doc["figures"][k]
    doc["figures"]["roa.rho"] = _fig(None, "undecided", "the decrease was not proven at any level")
    doc["figures"]["roa.volume_fraction"] = _fig(0.0, "undecided", "no certified level")
    page = visible(_render(doc))
    assert page.keys["data-verdict"] == ["mixed"] and page.keys["data-set"] == ["lmi"]
    assert page.texts["data-claim"] == [
        "No level set S was proven; proven: the ellipsoid E = {xᵀPx ≤ 0.0063} (the LMI, lmi.ellipsoid_c) is invariant and "
        "attractive: every state of it stays in it and converges to its ultimate set (continuous time, the closed loop of "
        f"checkpoint {CKPT} at m = 3, L = 1, b = 1) verified."]
    assert "Level set S: not proven undecided (the decrease was not proven at any level)." in page.texts["data-verdict"][0]


def test_every_verified_set_is_listed_with_its_evidence():
    page = visible(_render(_pendulum_doc()))
    assert page.keys["data-set"] == ["S", "rho0", "core", "lmi", "reach"]
    rows = dict(zip(page.keys["data-set"], page.texts["data-set"]))
    assert all(t.endswith("verified") for t in rows.values())
    assert rows["S"].startswith("level set S S = {x ∈ box : V(x) ≤ ρ = 1.2}; V the checkpoint's Lyapunov function every state of S stays in S")
    assert rows["rho0"].startswith("inner level {x ∈ box : V(x) ≤ ρ₀ = 0.1} lies inside E_c")
    assert rows["core"].startswith("proven core E_c E_c = {xᵀPx ≤ 0.39}, P in details.core E_c is invariant and attractive; every "
                                   "trajectory from E_c ends in {xᵀPx ≤ 3.9e-07}")
    assert rows["lmi"].startswith("LMI ellipsoid E E = {xᵀPx ≤ 0.0063}, P in details.lmi E is invariant and attractive; every "
                                  "trajectory from E converges to x = 0")
    assert rows["reach"].startswith("reach boxes 2 boxes of the state box (details.reach) every trajectory from a reach box enters "
                                    "T = S = {x ∈ box : V(x) ≤ 1.2} within 1 s and converges with it")
    verdict = page.texts["data-verdict"][0]
    assert "Sampled level ρ_s = 1.35 (drawn dashed)" in verdict and "Upper level 1.5 (drawn dotted) falsified" in verdict


def test_certificate_strings_are_escaped():
    doc = json.loads((CERTS / "uav_reptile.cert.json").read_text())
    bad = "<script>alert(1)</script>"
    doc["identity"]["system"] = "uav" + bad
    doc["identity"]["checkpoint"]["path"] = bad
    doc["identity"]["xi"] = {bad: 1.0}
    doc["identity"]["settings"] = {"note": bad}
    doc["figures"]["roa.rho"]["method"] = bad
    doc["figures"]["lmi.ellipsoid_c"]["reason"] = bad
    doc["figures"][bad] = _fig(bad, "undecided", bad, claim=bad)
    doc["counterexamples"][0]["claim"] = bad
    page = _render(doc)
    assert "<script" not in page.lower()
    assert page.count("&lt;script&gt;alert(1)&lt;/script&gt;") >= 8
    p = Spans()
    p.feed(page)
    assert p.scripts == 0 and p.external == []
    assert bad in visible(page).texts["data-claim"][0]  # shown to the reader as text


@pytest.mark.slow
def test_slice_pictures_draw_every_verified_set_with_a_legend():
    from certify.certificate.document import Certificate
    from reports.certificate import ellipse_slice, model_from_checkpoint, proven_sets, roa_figures, slice_boxes, slice_figure
    from reports.html import pyplot

    cert = Certificate.from_document(_pendulum_doc())
    model, note = model_from_checkpoint(cert, None)
    assert note is None
    plt = pyplot()
    sets = proven_sets(cert)
    fig, legend, caption = slice_figure(cert, model, sets, 0, 1, plt, simulate=False)
    ax = fig.axes[0]
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    plt.close(fig)
    assert [e["key"] for e in legend] == ["reach", "lmi", "core", "S", "sampled", "upper", "traj"]
    assert texts[:6] == ["R: reach boxes into S within 1 s (verified; 2 of 2 meet this slice)",
                         "E: xᵀPx ≤ 0.0063 (LMI ellipsoid, verified)",
                         "E_c: xᵀPx ≤ 0.39 (proven core, verified)",
                         "S: V ≤ 1.2 in the box (level set, verified)",
                         "sampled level V = 1.35 (sampled, not proven)",
                         "upper level V = 1.5 (falsified)"]
    # the line styles: verified solid, sampled dashed, upper dotted; S thickest
    lines = {t: h for t, h in zip(texts, ax.get_legend().legend_handles)}
    assert lines[texts[3]].get_linestyle() == "-" and lines[texts[1]].get_linestyle() == "-"
    assert lines[texts[4]].get_linestyle() == "--" and lines[texts[5]].get_linestyle() == ":"
    assert lines[texts[3]].get_linewidth() > max(lines[t].get_linewidth() for t in texts[1:3] + texts[4:6])
    # the page: one figure per slice, its legend's entries named, the image embedded
    figs = roa_figures(cert, model, plt, sets, simulate=False)
    assert [f["name"] for f in figs] == ["roa-theta-theta_dot"] and figs[0]["png"]
    assert "Legend: R: reach boxes" in figs[0]["alt"]
    # the geometry: an ellipsoid's slice is its 2-D quadratic form; boxes meet a slice where the others hold 0
    P = [[2.0, 0.3, 0.1], [0.3, 1.0, 0.0], [0.1, 0.0, 5.0]]
    pts = ellipse_slice(np.asarray(P), 0.5, 0, 2)
    Q = np.asarray([[2.0, 0.1], [0.1, 5.0]])
    assert np.allclose(np.einsum("ni,ij,nj->n", pts, Q, pts), 0.5)
    lo, hi = np.asarray([[0, -1, 0], [0, 0.5, 0]]), np.asarray([[1, 1, 1], [1, 1, 1]])
    assert slice_boxes(lo, hi, 0, 2).tolist() == [0]


@pytest.mark.slow
@pytest.mark.parametrize("case", ["missing", "not-json", "not-certificate", "newer-schema", "wrong-ckpt", "out-folder-missing"])
def test_certificate_report_bad_input(certified, tmp_path, case):
    d, doc = certified
    cert, extra = d / "cert.json", []
    out = tmp_path / "r.html"
    if case == "missing":
        cert = tmp_path / "nope.json"
    elif case == "not-json":
        cert = tmp_path / "bad.json"
        cert.write_text("{not json")
    elif case == "not-certificate":
        cert = tmp_path / "other.json"
        cert.write_text(json.dumps({"kind": "something else"}))
    elif case == "newer-schema":
        cert = tmp_path / "newer.json"
        cert.write_text(json.dumps({**doc, "schema_version": 99}))
    elif case == "wrong-ckpt":
        extra = ["--ckpt", str(tmp_path / "other.pt")]
        (tmp_path / "other.pt").write_bytes(CKPT.read_bytes() + b"x")
    elif case == "out-folder-missing":
        out = tmp_path / "no" / "such" / "r.html"
    r = _cli("reports.certificate", str(cert), *extra, "--out", str(out))
    assert r.returncode == 2
    assert r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not out.exists()
    want = {"missing": "not found", "not-json": "not valid JSON", "not-certificate": "not an adaptcert certificate",
            "newer-schema": "newer", "wrong-ckpt": "not the checkpoint", "out-folder-missing": "does not exist"}[case]
    assert want in r.stderr


@pytest.mark.slow
def test_compare_page(certified, tmp_path):
    d, doc = certified
    other = json.loads(json.dumps(doc))
    other["figures"]["roa.rho"]["value"] = doc["figures"]["roa.rho"]["value"] / 2
    (tmp_path / "half.json").write_text(json.dumps(other))
    out = tmp_path / "cmp.html"
    r = _cli("reports.compare", str(d / "cert.json"), str(tmp_path / "half.json"), "--labels", "full", "half", "--out", str(out))
    assert r.returncode == 0, r.stderr
    page = parse(out)
    assert float(page.values["full:roa.rho"]) == doc["figures"]["roa.rho"]["value"]
    assert float(page.values["half:roa.rho"]) == doc["figures"]["roa.rho"]["value"] / 2
    # the copy's recorded checkpoint path is relative to the repository: found from the cwd
    assert {"volume-fractions", "level-overlay"} <= set(page.figures)
    r = _cli("reports.compare", str(d / "cert.json"), "--labels", "a", "b", "--out", str(tmp_path / "x.html"))
    assert r.returncode == 2 and "2 labels for 1 certificates" in r.stderr and not (tmp_path / "x.html").exists()


@pytest.mark.slow
def test_paper_bad_input(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = _cli("experiments.run", "--quick", "--out", str(f))
    assert r.returncode == 2 and "is a file" in r.stderr
    r = _cli("experiments.run", "--quick", "--jobs", "-1", "--out", str(tmp_path / "p"))
    assert r.returncode == 2 and "--jobs" in r.stderr
    r = _cli("experiments.run", "--quick", "--render-only", "--out", str(tmp_path / "p"))
    assert r.returncode == 2 and "nothing cached" in r.stderr and not (tmp_path / "p" / "report.html").exists()


@pytest.fixture(scope="module")
def paper_quick(tmp_path_factory):
    """The pendulum part of the paper report at --quick sizes (learning, RoA after it, RoA growth)."""
    d = tmp_path_factory.mktemp("paper")
    r = _cli("experiments.run", "--system", "pendulum", "--quick", "--jobs", "2", "--out", str(d))
    assert r.returncode == 0, r.stderr
    return d, r


@pytest.mark.slow
def test_paper_quick_report_and_rerun_is_cached(paper_quick):
    d, first = paper_quick
    assert "5 to compute" in first.stderr  # with the difficulty sweep and certified adaptation
    page = parse(d / "report.html")
    assert page.external == [] and {"pendulum-ood", "level-overlay", "ablation", "roa-growth", "sweep-pendulum-torque",
                                     "sweep-pendulum-mass", "certified-adaptation"} <= set(page.figures)
    rows = visible((d / "report.html").read_text(encoding="utf-8")).rows
    head = next(r for r in rows if "paper D-learning" in r and "paper Reptile" in r)  # the paper's Table II beside ours
    m2 = next(r for r in rows if r and r[0] == "m2" and len(r) == len(head))
    assert (m2[head.index("paper D-learning")], m2[head.index("paper Reptile")]) == ("115", "58")
    # the certified-adaptation unit: --certify never lets the certified volume fraction decrease
    res = json.loads((d / "cache" / "pendulum_certified_s0.json").read_text())["result"]
    vols = [res["curves"]["certified"][str(k)]["volume_fraction"] for k in res["steps"]]
    assert res["steps"] == [0, 1] and vols == sorted(vols)
    assert res["curves"]["certified"]["0"] == res["curves"]["plain"]["0"]  # the same start, certified alike
    again = _cli("experiments.run", "--system", "pendulum", "--quick", "--out", str(d))
    assert again.returncode == 0 and "5 cached, 0 to compute" in again.stderr


# ----------------------------------------------------------------------------- real browser


@pytest.fixture(scope="module")
def browser():
    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("Debian's chromium and chromium-driver are not installed (.ci/run installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-dev-shm-usage",
              "--disable-background-networking", "--disable-component-update", "--disable-sync", "--window-size=1280,900"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    yield drv
    drv.quit()


def _open(drv, path: pathlib.Path) -> dict:
    drv.get(path.resolve().as_uri())
    info = drv.execute_script(
        "const imgs=[...document.images];"
        "return {title: document.title, n: imgs.length, loaded: imgs.filter(i => i.complete && i.naturalWidth > 0).length,"
        " values: Object.fromEntries([...document.querySelectorAll('[data-key][data-value]')].map(e => [e.dataset.key, e.dataset.value])),"
        " shown: Object.fromEntries([...document.querySelectorAll('[data-key]')].map(e => [e.dataset.key, e.textContent])),"
        " width: document.documentElement.scrollWidth};")
    info["errors"] = [e for e in drv.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    return info


@pytest.mark.slow
@pytest.mark.browser
def test_certificate_report_in_a_browser(browser, certified, tmp_path):
    d, doc = certified
    info = _open(browser, d / "report.html")
    assert info["errors"] == []
    assert info["title"].startswith("adaptcert certificate")
    assert info["n"] >= 3 and info["loaded"] == info["n"]
    for name, f in doc["figures"].items():
        if isinstance(f["value"], float):
            assert float(info["values"][name]) == f["value"], name
            assert info["shown"][name] == f"{f['value']:.6g}", name
    assert info["width"] <= 1280, "no horizontal scrolling on a laptop screen"
    shot = tmp_path / "shot.png"
    assert browser.save_screenshot(str(shot)) and shot.stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.browser
def test_paper_report_in_a_browser(browser, paper_quick):
    d, _ = paper_quick
    info = _open(browser, d / "report.html")
    assert info["errors"] == []
    assert info["n"] >= 3 and info["loaded"] == info["n"]
