"""Certified adaptation (train/certified.py, train.adapt --certify) and the certificate a checkpoint
carries (train/checkpoint.py, certify.gate on a checkpoint).

One real run (module fixture: the CI checkpoint adapted to the OOD pendulum for one certified
iteration with the real certifier, quick sizes, no time limits) backs the step-by-step volume
assertion, the embedded certificate and the gate; the keep/reject logic over longer runs is tested
with a stand-in certifier whose volumes come from a seeded generator (fast)."""

from __future__ import annotations

import dataclasses
import json
import random

import pytest
import torch

from certify import gate
from certify.certificate.document import Name
import importlib
from train import learn
from train.certified import CertifiedSettings, Verdict, certified_adapt, extra_batch
from train.checkpoint import CheckpointError, embedded_certificate, load, model_sha256
from train.dlearning import iteration, stack
from tests.helpers import CI_CKPT, ROOT

adapt_cli = importlib.import_module("train.adapt")  # the module, not train.adapt the function
CKPT = CI_CKPT
OOD = {"m": 3.0, "L": 1.0, "b": 1.0}

pytestmark = pytest.mark.usefixtures("keep_threads")


def small(ckpt, seed=0):
    """The checkpoint's own settings with fewer samples and Adam steps (seconds per iteration)."""
    _, base = learn.family_of(ckpt)
    dl = dataclasses.replace(base.dlearning, samples=128, policy_samples=64, v_steps=10, d_steps=10, pi_steps=5)
    return dataclasses.replace(base, seed=seed, dlearning=dl)


def thetas_equal(a, b):
    return all(torch.equal(a[n][p], b[n][p]) for n in a for p in a[n])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One certified iteration with the real certifier; the saved checkpoint and the per-step log."""
    d = tmp_path_factory.mktemp("certified")
    ckpt = load(CKPT)
    xi = ckpt.system.xi(**OOD)
    steps = []
    cs = adapt_cli.certifier(adapt_cli.certify_settings(0, no_core=True, no_time_limits=True))
    out = certified_adapt(ckpt, xi, 1, cs, 0, small(ckpt), CertifiedSettings(candidates=("adapted", "previous")),
                          on_unit=lambda k, theta, cert, rec: steps.append((k, {n: dict(v) for n, v in theta.items()}, cert, rec)))
    out.save(d / "adapted.pt")
    return d, out, steps


@pytest.mark.slow
def test_certified_volume_never_decreases_along_a_real_run(run):
    _, out, steps = run
    vols = [v.volume for _, _, v, _ in steps]
    assert len(vols) == 2
    for k in range(1, len(vols)):
        assert vols[k] >= vols[k - 1], (k, vols)
        rec = steps[k][3]
        # the kept figure is the best candidate's when the step is kept, the previous one's otherwise
        best = max(c["volume_fraction"] for c in rec["candidates"])
        assert rec["volume_fraction"] == (best if rec["kept"] else vols[k - 1])
    assert vols[0] > 0.3  # the start itself certifies: the assertion above is not about zeros
    # each step's certificate is about that step's own V and pi
    fam, _ = learn.family_of(out)
    for _, theta, v, _ in steps:
        ck = learn.to_checkpoint(fam, theta, small(out), "adapted", out.xi, [])
        assert v.document["identity"]["checkpoint"]["model_sha256"] == model_sha256(ck)
        assert v.document["figures"][Name.VOLUME]["value"] == v.volume
    assert [r["volume_fraction"] for r in out.meta["certified_adaptation"]] == vols


@pytest.mark.slow
def test_embedded_certificate_matches_its_checkpoint(run):
    d, out, steps = run
    saved = load(d / "adapted.pt")
    document, proof = embedded_certificate(saved)
    assert saved.meta["certificate"]["model_sha256"] == model_sha256(saved) == model_sha256(out)
    assert document["figures"][Name.VOLUME]["value"] == steps[-1][2].volume
    assert document["identity"]["checkpoint"]["model_sha256"] == model_sha256(saved)
    assert "lmi.P" in proof  # the proof arrays travel with it
    old = load(CKPT)  # a checkpoint without one still loads, and says so when asked
    with pytest.raises(CheckpointError, match="carries no certificate"):
        embedded_certificate(old)


def _baseline(d, out, figure_scale=1.0):
    """The embedded certificate as a JSON baseline, its guarded figures scaled."""
    doc, _ = embedded_certificate(out)
    for name in Name.GUARDED:
        doc["figures"][name]["value"] *= figure_scale
    path = d / f"baseline_{figure_scale}.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.slow
def test_gate_reads_the_checkpoint_and_refuses_a_stale_certificate(run, tmp_path, capsys):
    d, out, _ = run
    ckpt = d / "adapted.pt"
    base = _baseline(tmp_path, out)
    assert gate.main(["--baseline", str(base), "--candidate", str(ckpt)]) == 0
    assert "gate: pass" in capsys.readouterr().out
    assert gate.main(["--baseline", str(_baseline(tmp_path, out, 1.2)), "--candidate", str(ckpt)]) == 1
    assert "shrank beyond tolerance" in capsys.readouterr().out
    # new weights under the old certificate: stale, refused
    data = torch.load(ckpt, weights_only=True)
    key = next(iter(data["nets"]["pi"]["state"]))
    data["nets"]["pi"]["state"][key] = data["nets"]["pi"]["state"][key] * 1.01
    torch.save(data, tmp_path / "stale.pt")
    assert gate.main(["--baseline", str(base), "--candidate", str(tmp_path / "stale.pt")]) == 1
    text = capsys.readouterr().out
    assert "stale" in text and "gate: FAIL" in text and "gate: pass" not in text


@pytest.mark.slow
def test_gate_recertify_refuses_inflated_figures(run, tmp_path, capsys):
    d, out, _ = run
    data = torch.load(d / "adapted.pt", weights_only=True)
    doc = json.loads(data["certificate"]["document"])
    doc["figures"][Name.VOLUME]["value"] = min(1.0, 1.5 * doc["figures"][Name.VOLUME]["value"])
    doc["figures"][Name.RHO]["value"] *= 1.5
    data["certificate"]["document"] = json.dumps(doc)
    torch.save(data, tmp_path / "inflated.pt")
    base = _baseline(tmp_path, out)
    # the binding alone cannot see it (same networks): the gate passes on the inflated figures...
    assert gate.main(["--baseline", str(base), "--candidate", str(tmp_path / "inflated.pt")]) == 0
    capsys.readouterr()
    # ...re-certification does, and fails the gate; the untampered checkpoint re-certifies to its own figures
    assert gate.main(["--baseline", str(base), "--candidate", str(d / "adapted.pt"), "--recertify"]) == 0
    assert "gate: pass" in capsys.readouterr().out
    assert gate.main(["--baseline", str(base), "--candidate", str(tmp_path / "inflated.pt"), "--recertify"]) == 1
    text = capsys.readouterr().out
    assert "claims more than re-certification gives" in text and Name.VOLUME in text


def test_keep_or_reject_over_many_steps_with_a_stand_in_certifier():
    """Whatever the candidates certify, the kept volume never decreases; a rejected step leaves
    theta (V, D and pi) unchanged, a kept one takes the best candidate's theta."""
    real = load(CKPT)
    fam, _ = learn.family_of(real)
    rng = random.Random(3)
    calls = []

    def stand_in(ck):
        v = 0.4 if not calls else rng.choice([0.0, 0.2, 0.35, 0.4, 0.45, 0.6, rng.random()])
        calls.append((learn.theta_of(fam, ck), v))
        return Verdict(v, [[0.1 * len(calls), -0.2]], {"identity": {}, "figures": {}})

    seen = []
    out = certified_adapt(real, real.system.xi(**OOD), 8, stand_in, 1, small(real),
                          on_unit=lambda k, theta, cert, rec: seen.append(({n: dict(p) for n, p in theta.items()}, rec)))
    vols = [rec["volume_fraction"] for _, rec in seen]
    assert all(b >= a for a, b in zip(vols, vols[1:])), vols
    kept = [rec["kept"] for _, rec in seen[1:]]
    assert True in kept and False in kept, kept  # both branches ran
    per_step = [calls[1 + 3 * i : 4 + 3 * i] for i in range(8)]  # three candidates per step, after the start
    for k in range(1, 9):
        prev, now = seen[k - 1][0], seen[k][0]
        if seen[k][1]["kept"]:
            best = max(per_step[k - 1], key=lambda c: c[1])
            assert thetas_equal(now, best[0]) and seen[k][1]["volume_fraction"] == best[1]
        else:
            assert thetas_equal(now, prev)
            assert max(v for _, v in per_step[k - 1]) < seen[k - 1][1]["volume_fraction"]
    # counterexamples went into the next iterations' data: 16 states per witness
    assert seen[-1][1]["extra_states"] % 16 == 0 and seen[-1][1]["extra_states"] >= 16
    assert thetas_equal(learn.theta_of(fam, out), seen[-1][0])
    assert out.meta["certificate"]["model_sha256"] == model_sha256(out)


def test_extra_states_hook_enters_the_data_and_none_changes_nothing():
    ckpt = load(CKPT)
    fam, _ = learn.family_of(ckpt)
    s = small(ckpt).dlearning
    xi = ckpt.system.xi(**OOD)[None]
    theta = learn.theta_of(fam, ckpt)
    runs = []
    for extra in (None, "none-again", extra_batch(fam, [[3.0, -6.0]], CertifiedSettings(), torch.Generator().manual_seed(0))):
        T = stack(theta, 1)
        iteration(fam, T, xi, fam.system.u_eq(xi), s, torch.Generator().manual_seed(4), extra_states=None if extra == "none-again" else extra)
        runs.append(T)
    assert thetas_equal(runs[0], runs[1])
    assert not thetas_equal(runs[0], runs[2])
    batch = extra_batch(fam, [[3.0, -6.0], [10.0, 0.0]], CertifiedSettings(witness_copies=4), torch.Generator().manual_seed(0))
    lo, hi = fam.system.box
    assert batch.shape == (1, 8, 2) and bool((batch >= lo.float()).all() and (batch <= hi.float()).all())
    assert batch[0, 4].tolist() == [float(hi[0].float()), 0.0]  # the witness itself, clipped to the box


@pytest.mark.parametrize("argv, message", [
    (["--certify-no-core"], "--certify-no-core needs --certify"),
    (["--certify", "--candidates", "adapted,bogus"], "--candidates must name distinct ones"),
    (["--certify", "--candidates", "adapted,adapted"], "--candidates must name distinct ones"),
    (["--certify", "--witness-copies", "0"], "--witness-copies must be >= 1"),
    (["--certify", "--certify-budget", "-1"], "--certify-budget must be > 0"),
    (["--certify", "--refit-steps", "-2"], "--refit-steps must be >= 0"),
])
def test_adapt_certify_bad_input(tmp_path, capsys, argv, message):
    code = adapt_cli.main(["--ckpt", str(CKPT), "--xi", "m=3", "--out", str(tmp_path / "a.pt"), "--no-progress", *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and message in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("extra, message", [
    (["--recertify"], "--recertify needs a checkpoint"),
])
def test_gate_bad_input_json_candidate(tmp_path, capsys, extra, message):
    base = str(ROOT / "configs" / "ci" / "baseline.json")
    code = gate.main(["--baseline", base, "--candidate", base, *extra])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err


def test_gate_refuses_a_checkpoint_without_certificate(capsys):
    base = str(ROOT / "configs" / "ci" / "baseline.json")
    code = gate.main(["--baseline", base, "--candidate", str(CKPT)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "carries no certificate" in err, err


@pytest.mark.slow
def test_adapt_certify_cli_writes_a_checkpoint_the_gate_accepts(tmp_path, capsys):
    """--iterations 0: the start certified, embedded, written beside it (--cert-out) and gated."""
    out, cert = tmp_path / "a.pt", tmp_path / "a.json"
    code = adapt_cli.main(["--ckpt", str(CKPT), "--xi", "m=3,L=1,b=1", "--iterations", "0", "--certify", "--certify-no-core",
                           "--certify-no-time-limits", "--cert-out", str(cert), "--out", str(out), "--no-progress"])
    text = capsys.readouterr().out
    assert code == 0 and "certified volume fraction" in text
    doc = json.loads(cert.read_text())
    from adaptcert.plumbing import sha256

    assert doc["identity"]["checkpoint"]["sha256"] == sha256(out)
    assert doc["identity"]["checkpoint"]["model_sha256"] == model_sha256(load(out))
    assert doc["figures"][Name.VOLUME]["value"] > 0.3
    assert gate.main(["--baseline", str(cert), "--candidate", str(out)]) == 0
    assert gate.main(["--baseline", str(cert), "--candidate", str(out), "--check"]) == 0  # the embedded proof replays
    assert "valid" in capsys.readouterr().out
    assert json.loads(out.with_name("a.pt.json").read_text())["certified_adaptation"][0]["chosen"] == "start"
