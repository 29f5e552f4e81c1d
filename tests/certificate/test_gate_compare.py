"""certify.gate compares like with like: levels of the same V, sampled figures by their intervals,
certificates of the same conditions (issue 34).

A user's trial: the gate flagged roa.rho -39% between certificates of two V networks (their levels
have no common scale), flagged a volume fraction inside the baseline's own 99.9% interval, and passed
a --quick candidate against a full baseline without a word. Four small certificates (tests/helpers/certificates.py's
settings) back every test: the CI checkpoint, the same with another sampling seed, a checkpoint whose
pi is worse (the same V) and one whose V is another (0.36 V: the same sets, other levels).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import pytest
import torch

from certify import gate
from certify.api import certify_loop, closed_loop
from certify.certificate.document import Name
from certify.search.roa import clopper_pearson
from tests.helpers.certificates import CKPT, SETTINGS, certificate, copy, edit_json
from train.checkpoint import load

#: every test compares the four certificates of the module fixture (a quarter of a minute to build)
pytestmark = pytest.mark.slow

SEEDED = dataclasses.replace(SETTINGS, roa=dataclasses.replace(SETTINGS.roa, seed=1, bab=dataclasses.replace(SETTINGS.roa.bab, seed=1)))


def _variant_checkpoint(out: pathlib.Path, edit) -> pathlib.Path:
    data = torch.load(CKPT, weights_only=True)
    edit(data["nets"])
    torch.save(data, out)
    return out


def _certify(ckpt: pathlib.Path, out: pathlib.Path) -> pathlib.Path:
    ck = load(ckpt)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    certify_loop(cl, settings=SETTINGS, checkpoint={"path": str(ckpt), "sha256": ck.meta["sha256"]}).save(out)
    return out


def _stronger_pi(nets):
    """pi's gain x 1.5: it saturates early, and the same V certifies a far smaller level."""
    nets["pi"]["state"]["u_scale"] = nets["pi"]["state"]["u_scale"] * 1.5


def _scaled_V(nets):
    """V -> 0.36 V exactly (phi's last layer x 0.6, eps x 0.36): the same level sets, levels x 0.36."""
    st = nets["V"]["state"]
    st["phi.4.weight"], st["phi.4.bias"] = st["phi.4.weight"] * 0.6, st["phi.4.bias"] * 0.6
    nets["V"]["config"]["eps"] = nets["V"]["config"]["eps"] * 0.36


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, pathlib.Path]:
    d = tmp_path_factory.mktemp("gate_compare")
    return {
        "base": certificate(d / "base.json"),
        "seeded": certificate(d / "seeded.json", SEEDED),
        "worse": _certify(_variant_checkpoint(d / "worse.pt", _stronger_pi), d / "worse.json"),
        "other_v": _certify(_variant_checkpoint(d / "other_v.pt", _scaled_V), d / "other_v.json"),
    }


def run_gate(capsys, base, cand, *extra: str) -> tuple[int, str]:
    code = gate.main(["--baseline", str(base), "--candidate", str(cand), *extra])
    return code, capsys.readouterr().out


def last(out: str) -> str:
    lines = [ln for ln in out.splitlines() if ln.startswith("gate: ")]
    assert lines, out
    return lines[-1]


def row(out: str, name: str) -> list[str]:
    """The table row of a figure, split into its cells."""
    for ln in out.splitlines():
        cells = ln.split()
        if cells and cells[0] == name:
            return cells
    raise AssertionError(f"no row {name}:\n{out}")


def variant(path: pathlib.Path, tmp_path: pathlib.Path, edit, name: str = "cand") -> pathlib.Path:
    d = tmp_path / name
    d.mkdir()
    out = copy(path, d)
    edit_json(out, edit)
    return out


# ---- the same V: levels and volume compared, within the noise ---------------------------------------
@pytest.mark.parametrize("check", [False, True])
def test_the_same_checkpoint_with_another_sampling_seed_passes(files, capsys, check):
    code, out = run_gate(capsys, files["base"], files["seeded"], *(["--check"] if check else []))
    assert code == 0 and last(out) == "gate: pass", out
    assert "note: levels compared: the same V: the same checkpoint file (sha256 " in out
    assert "note: the seeds differ (not refused" in out
    assert "settings.roa.seed: 0 (baseline) vs 1 (candidate)" in out and "settings.roa.bab.seed: 0 (baseline) vs 1 (candidate)" in out
    assert row(out, Name.RHO)[3] != "n/c"
    if check:
        assert "the baseline re-sampled at the same states" in out


def test_a_worse_checkpoint_fails_naming_the_figure(files, capsys):
    """pi made worse, V unchanged (another checkpoint file, the same V network): rho is compared and shrank."""
    base, worse = (json.loads(files[k].read_text())["figures"] for k in ("base", "worse"))
    assert worse[Name.RHO]["value"] < 0.1 * base[Name.RHO]["value"]
    code, out = run_gate(capsys, files["base"], files["worse"])
    assert code == 1, out
    assert last(out) == f"gate: FAIL (2 regression(s): {Name.RHO}, {Name.VOLUME})"
    assert "note: levels compared: the same V: the V network (V sha256 " in out
    assert row(out, Name.RHO)[-4:] == ["shrank", "beyond", "tolerance", "0.02"]
    rb, rc = base[Name.RHO]["value"], worse[Name.RHO]["value"]
    assert (f"regression: {Name.RHO} shrank {rb:.6g} -> {rc:.6g} ({(rc - rb) / rb * 100:+.2f}%), more than the tolerance 0.02"
            in out)
    assert f"look at {Name.RHO_UPPER} (" in out
    assert f"regression: {Name.VOLUME} shrank " in out and "beyond the sampling noise and the tolerance" in out


# ---- another V: the volume compared, not the levels -------------------------------------------------
def test_two_different_Vs_compare_by_volume(files, capsys):
    base, other = (json.loads(files[k].read_text())["figures"] for k in ("base", "other_v"))
    assert other[Name.RHO]["value"] < 0.5 * base[Name.RHO]["value"]  # the old gate's "roa.rho -64%"
    code, out = run_gate(capsys, files["base"], files["other_v"])
    assert code == 0 and last(out) == "gate: pass", out
    assert row(out, Name.RHO)[3] == "n/c" and row(out, Name.RHO)[-1] == "ok"
    assert row(out, Name.VOLUME)[3] == "+0.00%"
    assert (f"note: levels not compared ({Name.RHO}, {Name.RHO0}, {Name.RHO_UPPER}, {Name.RHO_SAMPLED}): different V's "
            "(baseline: the V network (V sha256 ") in out
    assert f"so their levels have no common scale; the certified volume {Name.VOLUME} (the same box) is compared instead" in out


def test_two_different_Vs_checked_compare_their_resampled_volumes(files, capsys):
    code, out = run_gate(capsys, files["base"], files["other_v"], "--check")
    assert code == 0 and last(out) == "gate: pass", out
    assert "valid" in out and row(out, Name.RHO)[3] == "n/c" and "different V's" in out
    assert f"note: {Name.VOLUME}: re-sampled by the gate" in out and "the baseline re-sampled at the same states" in out


def test_another_V_whose_volume_shrank_fails_on_the_volume(files, tmp_path, capsys):
    f = json.loads(files["other_v"].read_text())["figures"][Name.VOLUME]
    low = clopper_pearson(round(0.3 * f["n"]), f["n"], f["beta"])
    cand = variant(files["other_v"], tmp_path, lambda d: d["figures"][Name.VOLUME].update(value=low.value, ci=[low.low, low.high]))
    code, out = run_gate(capsys, files["base"], cand)
    assert code == 1 and last(out) == f"gate: FAIL (1 regression(s): {Name.VOLUME})", out
    assert row(out, Name.RHO)[3] == "n/c"
    assert f"regression: {Name.VOLUME} shrank 0.532 -> {low.value:.6g}" in out
    assert f"look at the candidate's V and {Name.RHO} (its level, not comparable with the baseline's: different V's" in out


def test_a_quadratic_V_is_another_V(files, tmp_path, capsys):
    """identity.lyapunov: V = x^T P x, not the checkpoint's network (as certify.check rebuilds it)."""
    from certify.search.lyapunov import record_of

    cand = variant(files["base"], tmp_path, lambda d: d["identity"].update(lyapunov=record_of([[2.0, 0.5], [0.5, 1.0]], "continuous")))
    code, out = run_gate(capsys, files["base"], cand)
    assert code == 0 and last(out) == "gate: pass", out
    assert "different V's (baseline: the V network (V sha256 " in out and "candidate: x^T P x (P sha256 " in out
    assert row(out, Name.RHO)[3] == "n/c"
    # the same P on both sides: the same V, its levels compared
    code, out = run_gate(capsys, cand, cand)
    assert code == 0 and "note: levels compared: the same V: x^T P x (P sha256 " in out, out


# ---- sampled figures: by their confidence intervals --------------------------------------------------
def _fraction(value: float, n: int = 20000, beta: float = 1e-3):
    fr = clopper_pearson(round(value * n), n, beta)
    return fr, lambda d: d["figures"][Name.VOLUME].update(value=fr.value, n=n, beta=beta, ci=[fr.low, fr.high])


def test_sampled_fractions_are_compared_by_their_intervals(files, tmp_path, capsys):
    """The user's numbers: 0.5225 [0.5108, 0.5341] -> 0.5119 is noise; -> 0.48 [0.4683, 0.4917] is a drop."""
    bf, edit = _fraction(0.5225)
    base = variant(files["base"], tmp_path, edit, "base")
    assert (round(bf.low, 4), round(bf.high, 4)) == (0.5108, 0.5341)
    nf, edit = _fraction(0.5119)
    noise = variant(files["base"], tmp_path, edit, "noise")
    code, out = run_gate(capsys, base, noise)
    assert code == 0 and last(out) == "gate: pass", out
    assert (f"note: {Name.VOLUME} 0.5225 -> 0.5119 (-2.03%) is within the sampling noise: the candidate's interval "
            f"[{nf.low:.4g}, {nf.high:.4g}] at 99.9% reaches (1 - 0.02) x the baseline's lower bound 0.5108 (baseline "
            "[0.5108, 0.5341] at 99.9%); not a regression") in out
    df, edit = _fraction(0.48)
    drop = variant(files["base"], tmp_path, edit, "drop")
    code, out = run_gate(capsys, base, drop)
    assert code == 1 and last(out) == f"gate: FAIL (1 regression(s): {Name.VOLUME})", out
    assert (f"regression: {Name.VOLUME} shrank 0.5225 -> 0.48 (-8.13%), beyond the sampling noise and the tolerance: the "
            f"candidate's interval [{df.low:.4g}, {df.high:.4g}] at 99.9% lies below (1 - 0.02) x the baseline's lower bound "
            "0.5108 (baseline [0.5108, 0.5341] at 99.9%)") in out
    assert f"look at {Name.RHO} (" in out
    # a wider tolerance takes the same drop
    code, out = run_gate(capsys, base, drop, "--tolerance", "0.1")
    assert code == 0 and last(out) == "gate: pass", out


# ---- other conditions: refused unless accepted, named either way ------------------------------------
def _settings(*argv: str) -> dict:
    from certify.run import build_parser, settings_from_args

    return dataclasses.asdict(settings_from_args(build_parser().parse_args(["--ckpt", "x.pt", "--out", "x.json", *argv])))


def test_a_quick_candidate_against_a_full_baseline_is_refused(files, tmp_path, capsys):
    full = variant(files["base"], tmp_path, lambda d: d["identity"].update(settings=_settings()), "full")
    quick = variant(files["base"], tmp_path, lambda d: d["identity"].update(settings=_settings("--quick")), "quick")
    code, out = run_gate(capsys, full, quick, "--check")
    assert code == 1, out
    assert last(out) == "gate: FAIL (refused: the settings differ; pass --accept-settings to compare anyway)"
    assert "refused: the candidate was certified under other conditions than the baseline" in out
    assert "  the settings differ (--accept-settings compares anyway):" in out
    for line in ("settings.roa.n_samples: 8192 (baseline) vs 2048 (candidate)",
                 "settings.roa.volume_samples: 20000 (baseline) vs 10000 (candidate)",
                 "settings.roa.bab.max_boxes: 2000000 (baseline) vs 200000 (candidate)"):
        assert f"    {line}\n" in out
    assert "valid" not in out and "figure " not in out  # refused before the check and the comparison
    code, out = run_gate(capsys, full, quick, "--accept-settings")
    assert code == 0 and last(out) == "gate: pass", out
    assert "note: compared although the settings differ (accepted by --accept-settings):" in out
    assert "  settings.roa.n_samples: 8192 (baseline) vs 2048 (candidate)\n" in out


def test_a_different_xi_is_refused_unless_accepted(files, tmp_path, capsys):
    cand = variant(files["base"], tmp_path, lambda d: d["identity"]["xi"].update(m=2.5))
    code, out = run_gate(capsys, files["base"], cand)
    assert code == 1 and last(out) == "gate: FAIL (refused: xi differs; pass --accept-xi to compare anyway)", out
    assert "  xi differs (--accept-xi compares anyway):\n    xi.m: 3 (baseline) vs 2.5 (candidate)\n" in out
    code, out = run_gate(capsys, files["base"], cand, "--accept-settings")  # another flag does not accept it
    assert code == 1 and "refused: xi differs" in last(out), out
    code, out = run_gate(capsys, files["base"], cand, "--accept-xi")
    assert code == 0 and last(out) == "gate: pass", out
    assert "note: compared although xi differs (accepted by --accept-xi):\n  xi.m: 3 (baseline) vs 2.5 (candidate)\n" in out


@pytest.mark.parametrize("part", ["box", "time"])
def test_a_different_box_or_time_step_is_refused_unless_accepted(files, tmp_path, capsys, part):
    if part == "box":  # theta_dot to 9 instead of 8: a box 9/8 as large, the same fraction a larger volume
        cand = variant(files["base"], tmp_path, lambda d: d["identity"]["box"][1].__setitem__(1, 9.0))
        box = json.loads(files["base"].read_text())["identity"]["box"]
        line, flag, what = f"box: {json.dumps(box, separators=(',', ':'))} (baseline) vs ", "--accept-box", "the box differs"
    else:
        cand = variant(files["base"], tmp_path, lambda d: d["identity"].update(dt=0.02))
        line, flag, what = "dt: 0.01 (baseline) vs 0.02 (candidate)", "--accept-time", "the time setting differs"
    code, out = run_gate(capsys, files["base"], cand)
    assert code == 1 and last(out) == f"gate: FAIL (refused: {what}; pass {flag} to compare anyway)", out
    assert f"  {what} ({flag} compares anyway):\n    {line}" in out
    code, out = run_gate(capsys, files["base"], cand, flag)
    assert code == 0 and last(out) == "gate: pass", out
    assert f"note: compared although {what} (accepted by {flag}):\n  {line}" in out
    if part == "box":
        assert f"note: the boxes differ: {Name.VOLUME} is compared as the certified volume" in out
        b, c = (float(x) for x in row(out, Name.VOLUME)[1:3])
        assert c == pytest.approx(b * 17 / 16, rel=1e-5) and row(out, Name.VOLUME)[3] == "+6.25%"


def test_fields_that_cannot_change_a_figure_are_not_refused(files, tmp_path, capsys):
    """record_max_dim (the report's margin map), two time limits that limit nothing, and a field only one
    certificate records (another code version): compared, named, not refused."""
    def edit(d):
        roa = d["identity"]["settings"]["roa"]
        roa["record_max_dim"] = 3
        roa["time_budget"] = 1e12  # as 1e9 (certify.search.progress.NO_LIMIT): no limit
        roa["future_option"] = True

    cand = variant(files["base"], tmp_path, edit)
    code, out = run_gate(capsys, files["base"], cand)
    assert code == 0 and last(out) == "gate: pass", out
    assert ("note: not compared (no certified figure depends on it):\n  settings.roa.record_max_dim: 2 (baseline) vs 3 "
            "(candidate): how many proven boxes the report's margin map keeps") in out
    assert "not compared: settings.roa.future_option (candidate only)" in out
    assert "time_budget" not in out
    # a time limit that does limit is a difference
    cand = variant(files["base"], tmp_path, lambda d: d["identity"]["settings"]["roa"].update(time_budget=30.0), "limited")
    code, out = run_gate(capsys, files["base"], cand)
    assert code == 1 and "settings.roa.time_budget: no limit (baseline) vs 30 (candidate)" in out, out


def test_another_system_is_bad_input(files, tmp_path, capsys):
    cand = variant(files["base"], tmp_path, lambda d: d["identity"].update(system="car"))
    code = gate.main(["--baseline", str(files["base"]), "--candidate", str(cand)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: the certificates are for different systems (pendulum vs car)"), err
