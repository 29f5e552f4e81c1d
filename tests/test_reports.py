"""HTML reports: self-contained pages whose numbers are the certificate's, opened in a real browser."""

from __future__ import annotations

import html.parser
import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
CKPT = ROOT / "configs" / "ci" / "pendulum_adapted.pt"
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


def parse(path: pathlib.Path) -> Spans:
    p = Spans()
    p.feed(path.read_text(encoding="utf-8"))
    return p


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


def test_certificate_report_from_the_json_alone(certified, tmp_path):
    d, doc = certified
    r = _cli("reports.certificate", str(d / "cert.json"), "--out", str(tmp_path / "r.html"))
    assert r.returncode == 0, r.stderr
    page = parse(tmp_path / "r.html")
    # the recorded checkpoint path is the committed file with the same hash: pictures included
    assert "roa-theta-theta_dot" in page.figures
    assert float(page.values["roa.rho"]) == doc["figures"]["roa.rho"]["value"]


def test_margin_map_is_drawn_from_the_recorded_proof_not_recomputed(certified, tmp_path, monkeypatch):
    """The report only renders: the map comes from details.roa.decrease_boxes, and no branch-and-bound
    runs while rendering (it would raise here); without the checkpoint the map is still there."""
    import certify.bab
    from certify.certificate import load_certificate
    from reports.certificate import render

    d, doc = certified
    rec = doc["details"]["roa"]["decrease_boxes"]
    assert len(rec["g"]) == len(rec["lo"]) == len(rec["hi"]) > 0 and max(rec["g"]) < 0  # every box proven
    assert rec["n_boxes"] == doc["details"]["roa"]["decrease"]["n_boxes"]

    def forbidden(*a, **k):
        raise AssertionError("the report reran branch-and-bound")

    monkeypatch.setattr(certify.bab, "branch_and_bound", forbidden)
    html = render(load_certificate(d / "cert.json"), None, "no checkpoint")
    assert 'data-figure="bab-margin-map"' in html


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


def test_paper_bad_input(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = _cli("reports.paper", "--quick", "--out", str(f))
    assert r.returncode == 2 and "is a file" in r.stderr
    r = _cli("reports.paper", "--quick", "--jobs", "-1", "--out", str(tmp_path / "p"))
    assert r.returncode == 2 and "--jobs" in r.stderr
    r = _cli("reports.paper", "--quick", "--render-only", "--out", str(tmp_path / "p"))
    assert r.returncode == 2 and "nothing cached" in r.stderr and not (tmp_path / "p" / "report.html").exists()


@pytest.fixture(scope="module")
def paper_quick(tmp_path_factory):
    """The pendulum part of the paper report at --quick sizes (learning, RoA after it, RoA growth)."""
    d = tmp_path_factory.mktemp("paper")
    r = _cli("reports.paper", "--system", "pendulum", "--quick", "--jobs", "2", "--out", str(d))
    assert r.returncode == 0, r.stderr
    return d, r


def test_paper_quick_report_and_rerun_is_cached(paper_quick):
    d, first = paper_quick
    assert "5 to compute" in first.stderr  # with the difficulty sweep and certified adaptation
    page = parse(d / "report.html")
    assert page.external == [] and {"pendulum-ood", "level-overlay", "ablation", "roa-growth", "sweep-pendulum-torque",
                                     "sweep-pendulum-mass", "certified-adaptation"} <= set(page.figures)
    text = (d / "report.html").read_text()
    assert "115" in text and "58" in text  # the paper's Table II beside ours
    # the certified-adaptation unit: --certify never lets the certified volume fraction decrease
    res = json.loads((d / "cache" / "pendulum_certified_s0.json").read_text())["result"]
    vols = [res["curves"]["certified"][str(k)]["volume_fraction"] for k in res["steps"]]
    assert res["steps"] == [0, 1] and vols == sorted(vols)
    assert res["curves"]["certified"]["0"] == res["curves"]["plain"]["0"]  # the same start, certified alike
    again = _cli("reports.paper", "--system", "pendulum", "--quick", "--out", str(d))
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


def test_paper_report_in_a_browser(browser, paper_quick):
    d, _ = paper_quick
    info = _open(browser, d / "report.html")
    assert info["errors"] == []
    assert info["n"] >= 3 and info["loaded"] == info["n"]
