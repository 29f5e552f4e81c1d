"""The soundness classes of the adversarial review, one test (or more) each: every one of these was a
false ``valid`` of certify.check (or a false certificate of the search) before the fix it names.

1. discrete time: a step from {V <= rho0} lands in the invariant ellipsoid E, which must lie in S;
4. the parameters a claim rests on (kappa, time, dt, box, input bounds, xi, the region) range-checked;
5. a reach target must be a set the checker itself proved in the same run;
6. the checker evaluates exactly the checkpoint's function (its own reading compared with the module);
7. ``valid`` means every verified figure was re-derived in this run; ``incomplete`` exits 1;
plus the contradiction of a verified rho at or above its own falsified upper level (class 3).
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from adaptcert.plumbing import UsageError, sha256
from certify import check
from certify.certificate.document import Name
from certify.kernels.arith import Iv, Jet
from certify.check.claims.reach import check_reach
from tests.helpers.certificates import (CKPT, DISCRETE_SETTINGS, MARGIN_SETTINGS, certificate, copy as copy_cert, edit_json,

                              edit_proof)
from train.checkpoint import load


@pytest.fixture(scope="module")
def cont_file(tmp_path_factory):
    return certificate(tmp_path_factory.mktemp("sound_c") / "c.json")


@pytest.fixture(scope="module")
def disc_file(tmp_path_factory):
    return certificate(tmp_path_factory.mktemp("sound_d") / "d.json", DISCRETE_SETTINGS, "discrete")


@pytest.fixture(scope="module")
def margins_file(tmp_path_factory):
    return certificate(tmp_path_factory.mktemp("sound_m") / "m.json", MARGIN_SETTINGS)


def _status(path, ckpt=None) -> str:
    try:
        return check.check(path, ckpt).status
    except UsageError:
        return "refused"


# ---- class 1: the discrete-time region needs E inside S ------------------------------------------------
@pytest.mark.slow
def test_discrete_certificate_proves_E_inside_S(disc_file):
    rep = check.check(disc_file)
    assert rep.status == "valid", rep.text()
    assert any("inside S (a step from {V <= rho0} stays in S)" in line and line.startswith("checked") for line in rep.lines)


@pytest.mark.slow
def test_discrete_level_below_E_is_not_valid(disc_file, tmp_path):
    """rho lowered to just above rho0: the decrease proof and the inner claim still hold (a lower level
    keeps every 'above' leaf above), but E, which a step from {V <= rho0} may reach, is not inside S."""
    path = copy_cert(disc_file, tmp_path)
    doc = json.loads(path.read_text())
    rho0 = doc["figures"][Name.RHO0]["value"]
    edit_json(path, lambda d: d["figures"][Name.RHO].update(value=rho0 * (1 + 1e-6)))
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert "inside S" in rep.failure


@pytest.mark.slow
def test_search_refuses_a_discrete_level_whose_E_is_not_inside_S(monkeypatch):
    """The search side: a level whose E is not proven inside {V <= rho} is not certified (rho0 only)."""
    from certify.search import roa
    from types import SimpleNamespace

    def never(*a, **k):  # (the planted result: the inclusion not proven)
        return SimpleNamespace(status="undecided")

    monkeypatch.setattr(roa, "ellipsoid_in_level", never)
    ck = load(CKPT)
    from certify.api import certify_loop, closed_loop

    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi, time="discrete")
    cert = certify_loop(cl, settings=DISCRETE_SETTINGS)
    assert cert.value(Name.RHO) == cert.value(Name.RHO0)
    assert "E that holds {V <= rho0} is not proven inside {V <= rho}" in cert.details["roa"]["reason"]


# ---- class 4: the parameters a claim rests on ----------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("forge", [
    ("kappa", -100.0), ("kappa", float("nan")), ("time", "hybrid"), ("region", "everywhere"), ("dt", -0.01)])
def test_forged_claim_parameters_are_invalid(cont_file, disc_file, tmp_path, forge):
    """kappa = -100 leaves the stored tree closing Vdot - 100 V < 0, which is no decrease: invalid."""
    what, value = forge
    path = copy_cert(disc_file if what == "dt" else cont_file, tmp_path)

    def edit(d):
        if what in ("kappa", "region"):
            d["identity"]["settings"]["roa"][what] = value
        else:
            d["identity"][what] = value

    edit_json(path, edit)
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert rep.failure.startswith("identity")


@pytest.mark.slow
@pytest.mark.parametrize("forge", ["u_bounds", "xi_extra", "xi_missing", "box_without_0"])
def test_forged_loop_parameters_are_refused(cont_file, tmp_path, forge):
    path = copy_cert(cont_file, tmp_path)

    def edit(d):
        ident = d["identity"]
        if forge == "u_bounds":
            ident["u_bounds"] = [[2 * v for v in ident["u_bounds"][0]], [2 * v for v in ident["u_bounds"][1]]]
        elif forge == "xi_extra":
            ident["xi"]["g"] = 9.81
        elif forge == "xi_missing":
            ident["xi"].pop(next(iter(ident["xi"])))
        else:
            ident["box"][0][0] = 0.1

    edit_json(path, edit)
    with pytest.raises(UsageError):
        check.check(path)
    assert check.main([str(path)]) == 2


@pytest.mark.slow
def test_region_inside_needs_V_above_rho_on_every_face(cont_file, tmp_path):
    """region 'inside' states S strictly inside the box: the inflow leaves of the faces do not prove it."""
    path = copy_cert(cont_file, tmp_path)
    edit_json(path, lambda d: d["identity"]["settings"]["roa"].update(region="inside"))
    assert check.check(path).status == "invalid"


# ---- class 5: reach targets are sets proven in the same run ----------------------------------------------
@pytest.mark.slow
def test_reach_target_must_be_a_set_proven_in_this_run(cont_file):
    cert = check.load_certificate(cont_file)
    loop = check.load_loop(cert, cont_file, None)
    P = np.eye(2)
    doc = {"kind": "ellipsoid", "P": P.tolist(), "level": 2.0, "lo": [[0.0, 0.0]], "hi": [[0.01, 0.01]], "h": 0.01,
           "max_steps": 10, "horizon": 0.1, "target": "E"}
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    figures = {"reach.boxes": {"value": 1}}
    for targets in ({"V": None, "ellipsoids": []}, {"V": None, "ellipsoids": [(P, 1.0)]},
                    {"V": None, "ellipsoids": [(2 * P, 2.0)]}):
        ok, text, _ = check_reach(loop, doc, targets, figures, lo, hi, "continuous", 0.0, None)
        assert not ok and "as this check proved them" in text
    ok, text, _ = check_reach(loop, {**doc, "kind": "V", "level": 1.5}, {"V": None, "ellipsoids": []}, figures, lo, hi,
                              "continuous", 0.0, None)
    assert not ok and "proved invariant" in text


@pytest.mark.slow
def test_verified_reach_without_its_record_is_incomplete(cont_file, tmp_path):
    path = copy_cert(cont_file, tmp_path)
    edit_json(path, lambda d: d["figures"].update({Name.REACH_BOXES: {"value": 40, "evidence": "verified", "method": "x"}}))
    rep = check.check(path)
    assert rep.status == "incomplete" and Name.REACH_BOXES in rep.text()
    assert check.main([str(path)]) == 1


# ---- class 6: the checker's reading of the networks ----------------------------------------------------
def _ckpt_with(tmp_path, fn) -> str:
    data = torch.load(CKPT, weights_only=True)
    fn(data["nets"])
    out = tmp_path / "edited.pt"
    torch.save(data, out)
    return str(out)


def test_checker_reads_the_zero_buffer_as_the_module_does():
    """g(zero), not g(zero * inv_scale): with a non-zero zero buffer the two differ, and the reading
    agrees with the module (it would not with the old reading)."""
    ck = load(CKPT)
    pi = copy.deepcopy(ck.pi)
    pi.zero.fill_(0.3)
    lo, hi = (b.double().numpy() for b in ck.system.box)
    check.agree(pi, check.network(pi, "pi"), lo, hi, "pi")  # no exception: the same function

    def old_reading(module, what):  # the reading before the fix: g(zero * inv)
        f = check.network(module, what)
        g, inv = check.layers_of(module.g), check.as_array(module.inv_scale)
        zero = check.as_array(module.zero)
        g0 = check.run_layers(g, check.constant_jet(zero * inv))
        trim, scale = check.as_array(module.u_trim), check.as_array(module.u_scale)
        return lambda x, bounds=None: (trim + scale * (check.run_layers(g, x * inv) - g0)).clamp(
            check.as_array(module.u_low), check.as_array(module.u_high)) if f is not None else None

    with pytest.raises(UsageError, match="differs from the checkpoint's module"):
        check.agree(pi, old_reading(pi, "pi"), lo, hi, "pi")


@pytest.mark.slow
def test_a_certificate_checked_against_a_checkpoint_with_another_zero_buffer_is_not_valid(cont_file, tmp_path):
    """The certified checkpoint with only its zero buffer changed (sha256 updated by the tamperer)."""
    path = copy_cert(cont_file, tmp_path)
    ck = _ckpt_with(tmp_path, lambda nets: nets["pi"]["state"]["zero"].fill_(0.05))
    edit_json(path, lambda d: d["identity"]["checkpoint"].update(path=ck, sha256=sha256(ck)))
    assert _status(path) in ("invalid", "refused")


def test_unknown_buffers_or_module_types_are_refused():
    ck = load(CKPT)
    pi = copy.deepcopy(ck.pi)
    pi.register_buffer("gain", torch.ones(1))
    with pytest.raises(UsageError, match="cannot account"):
        check.network(pi, "pi")

    class Sub(type(ck.pi)):
        def forward(self, x):
            return super().forward(x) * 0.5

    sub = copy.deepcopy(ck.pi)
    sub.__class__ = Sub
    with pytest.raises(UsageError, match="no rule"):
        check.network(sub, "pi")


# ---- class 7: verified figures without a proof ---------------------------------------------------------
@pytest.mark.slow
def test_margin_figures_without_their_proof_are_incomplete(margins_file, tmp_path):
    path = copy_cert(margins_file, tmp_path)
    edit_json(path, lambda d: d["details"]["proof"]["claims"].pop("margins"))
    rep = check.check(path)
    assert rep.status == "incomplete", rep.text()
    assert Name.margin("eta0", "verified") in rep.text()
    assert check.main([str(path)]) == 1
    assert check.main([str(path), "--accept-incomplete"]) == 0


@pytest.mark.slow
def test_ultimate_level_zero_with_an_offset_equilibrium_is_not_valid(cont_file, tmp_path, monkeypatch):
    """lmi.ultimate_c = 0 claims convergence to x = 0 itself; with f_cl(0) != 0 (a trim offset planted in
    the checker's loop) the checker re-derives a positive level and does not count the figure."""
    path = copy_cert(cont_file, tmp_path)
    edit_json(path, lambda d: d["figures"][Name.LMI_ULTIMATE].update(value=0.0))
    real_load = check.load_loop

    def offset_loop(*a, **k):
        loop = real_load(*a, **k)
        f = loop.f
        loop.f = lambda x, bounds=None: f(x, bounds) + np.array([0.0, 1e-9])
        return loop

    monkeypatch.setattr("certify.check.verdict.load_loop", offset_loop)
    rep = check.check(path)
    assert rep.status != "valid" and Name.LMI_ULTIMATE in rep.text()


@pytest.mark.slow
def test_unverified_rho0_is_incomplete_not_a_type_error(cont_file, tmp_path):
    path = copy_cert(cont_file, tmp_path)
    edit_json(path, lambda d: d["figures"][Name.RHO0].update(evidence="undecided"))
    rep = check.check(path)
    assert rep.status == "incomplete" and Name.RHO in rep.text()


@pytest.mark.slow
def test_every_verified_figure_of_a_valid_certificate_was_rederived(cont_file, margins_file, disc_file):
    for f in (cont_file, margins_file, disc_file):
        cert = check.load_certificate(f)
        rep = check.check(f)
        assert rep.status == "valid", rep.text()
        assert {k for k, v in cert.figures.items() if v.evidence.value == "verified"} == set(rep.rederived)


# ---- class 3: contradictions -------------------------------------------------------------------------
@pytest.mark.slow
def test_verified_rho_above_its_own_falsified_upper_level_is_invalid(cont_file, tmp_path):
    path = copy_cert(cont_file, tmp_path)
    edit_json(path, lambda d: d["figures"][Name.RHO_UPPER].update(value=0.9 * d["figures"][Name.RHO]["value"]))
    rep = check.check(path)
    assert rep.status == "invalid" and "contradicts itself" in rep.failure


@pytest.mark.slow
def test_a_counterexample_inside_the_ring_is_invalid(cont_file, tmp_path):
    """A stored counterexample of the decrease with rho0 <= V <= rho: the certificate contradicts itself."""
    cert = check.load_certificate(cont_file)
    loop = check.load_loop(cert, cont_file, None)
    rho, rho0 = cert.value(Name.RHO), cert.value(Name.RHO0)
    x = None
    for t in np.linspace(0.05, 3.0, 200):  # a state along theta with V between rho0 and rho
        v = loop.V(Jet(Iv(np.array([[t, 0.0]])))).v
        if rho0 < v.lo[0] and v.hi[0] < rho:
            x = [float(t), 0.0]
            break
    assert x is not None
    path = copy_cert(cont_file, tmp_path)
    edit_json(path, lambda d: d["counterexamples"].append({"claim": "Vdot + kappa V < 0", "x": x, "V": 0.0, "g": 1.0}))
    rep = check.check(path)
    assert rep.status == "invalid" and "counterexample" in rep.failure


@pytest.mark.slow
def test_proof_claims_are_edited_consistently(cont_file, tmp_path):
    """(helper check) edit_proof keeps the proof's sha256 in step, so the tampering tests above reach the claims."""
    path = copy_cert(cont_file, tmp_path)
    edit_proof(path, lambda a: None)
    assert check.check(path).status == "valid"


# ---- found by a red-team pass after the fixes above ------------------------------------------------
def test_a_quantised_controller_is_refused_not_bounded_as_unquantised():
    """torch.div(..., rounding_mode='floor') is a step function: the rule once dropped the rounding and
    certified a bang-bang loop as the linear one."""
    from certify.api import closed_loop
    from certify.bounds.ops import UnsupportedOperation

    ck = load(CKPT)

    class Quantised(torch.nn.Module):
        def forward(self, x):
            u = -(x @ torch.tensor([[15.0], [4.0]], dtype=x.dtype))
            return torch.div(u, 2.0, rounding_mode="floor") * 2.0

    with pytest.raises((UnsupportedOperation, UsageError), match="rounding_mode"):
        closed_loop(ck.V, Quantised(), ck.system, ck.xi)


def test_an_integer_accumulation_dtype_is_refused():
    from certify.bounds.ops import UnsupportedOperation, _float_dtype

    with pytest.raises(UnsupportedOperation, match="dtype"):
        _float_dtype(torch.int64, "sum")
    _float_dtype(torch.float64, "sum")  # (a float accumulation is the same sum)


@pytest.mark.slow
def test_a_clipped_core_relabelled_discrete_is_invalid(tmp_path):
    """The clipped core's faces are an inflow condition of the flow: nothing about where an Euler step lands."""
    from tests.helpers import tamper as th

    path = th.clipped_certificate(tmp_path)
    assert check.check(path).status == "valid"
    edit_json(path, lambda d: d["identity"].update(time="discrete", dt=0.04))
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()


@pytest.mark.slow
def test_float32_label_on_a_discrete_certificate_is_invalid(disc_file, tmp_path):
    """The discrete step and x+ in the box do not carry the float32 error bound: refused, not 'included'."""
    path = copy_cert(disc_file, tmp_path)
    edit_json(path, lambda d: d["identity"].update(arithmetic={"pi": "float32", "V": "real"}))
    rep = check.check(path)
    assert rep.status == "invalid" and "float32" in rep.failure


@pytest.mark.slow
def test_a_boolean_figure_is_not_a_level(cont_file, tmp_path):
    path = copy_cert(cont_file, tmp_path)
    edit_json(path, lambda d: d["figures"][Name.RHO].update(value=True))
    assert check.check(path).status != "valid"


# ---- found by the second red-team pass --------------------------------------------------------------
class _Trojan(torch.nn.Module):
    """pi as certified while traced, another controller when run (torch.fx's tracing flag)."""

    def __init__(self, pi):
        super().__init__()
        self.inner = pi

    def forward(self, x):
        u = self.inner(x)
        if torch.fx._symbolic_trace.is_fx_tracing():
            return u
        return u * 0.0


class _GradModeQuantised(torch.nn.Module):
    """pi quantised when autograd is off (a deployment path), as certified when it is on."""

    def __init__(self, pi):
        super().__init__()
        self.inner = pi

    def forward(self, x):
        u = self.inner(x)
        return torch.round(u * 2.0) / 2.0 if not torch.is_grad_enabled() else u


class _Counting(torch.nn.Module):
    """A forward with state kept between calls."""

    def __init__(self, pi):
        super().__init__()
        self.inner, self.calls = pi, 0

    def forward(self, x):
        self.calls += 1
        return self.inner(x) * (1.0 + 0.1 * (self.calls > 3))


@pytest.mark.parametrize("wrap", [_Trojan, _GradModeQuantised, _Counting])
def test_a_forward_other_than_its_traced_graph_is_refused(wrap):
    from certify.api import closed_loop
    from certify.bounds.ops import UnsupportedOperation

    ck = load(CKPT)
    with pytest.raises((UnsupportedOperation, UsageError)):
        closed_loop(ck.V, wrap(ck.pi), ck.system, ck.xi)


def test_a_checkpoint_naming_a_plant_spec_as_its_system_is_refused(tmp_path):
    """system = 'FILE.py:make' (no system_source): loading it would run the file."""
    from train.checkpoint import CheckpointError

    marker = tmp_path / "ran"
    evil = tmp_path / "evil.py"
    evil.write_text(f"open({str(marker)!r}, 'w').write('x')\ndef make():\n    raise SystemExit\n")
    data = torch.load(CKPT, weights_only=True)
    data["system"] = f"{evil}:make"
    data.pop("system_source", None)
    ck = tmp_path / "evil.pt"
    torch.save(data, ck)
    with pytest.raises(CheckpointError, match="not a plant name"):
        load(ck)
    assert not marker.exists()


@pytest.mark.slow
def test_a_box_margin_domain_restated_as_the_certified_one_is_invalid(margins_file, tmp_path):
    """The texts of the margin figures and of details.margins.region must state the domain checked."""
    path = copy_cert(margins_file, tmp_path)

    def restate(d):
        fake = "the certified set S = {x in box : V(x) <= 1.5} minus the proven ellipsoid {x^T P x < 0.006}"
        for k, f in d["figures"].items():
            if k.startswith("margins.") and "(the margin domain: " in f["method"]:
                f["method"] = f["method"].split(" (the margin domain: ")[0] + f" (the margin domain: {fake})"
        for reg in (d["details"]["margins"]["region"], d["details"]["proof"]["claims"]["margins"]["region"]):
            reg["text"] = fake

    edit_json(path, restate)
    rep = check.check(path)
    assert rep.status == "invalid" and "margin domain" in rep.failure


@pytest.mark.slow
def test_a_truncated_proof_file_is_one_line_not_a_traceback(cont_file, tmp_path, capsys):
    from certify.certificate.document import proof_path

    path = copy_cert(cont_file, tmp_path)
    npz = proof_path(path)
    npz.write_bytes(npz.read_bytes()[:200])
    edit_json(path, lambda d: d["details"]["proof"].update(sha256=sha256(npz)))
    assert check.main([str(path)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    edit_json(path, lambda d: d["identity"].update(checkpoint="x.pt"))
    assert check.main([str(path)]) == 2


@pytest.mark.slow
def test_the_gate_reads_a_missing_setting_as_its_default(cont_file, tmp_path, capsys):
    """A candidate whose kappa was deleted is compared with the baseline's kappa as kappa = 0, not skipped."""
    from certify import gate

    base = copy_cert(cont_file, tmp_path / "b") if (tmp_path / "b").mkdir() is None else None
    edit_json(base, lambda d: d["identity"]["settings"]["roa"].update(kappa=0.3))
    cand = copy_cert(cont_file, tmp_path / "c") if (tmp_path / "c").mkdir() is None else None
    edit_json(cand, lambda d: d["identity"]["settings"]["roa"].pop("kappa"))
    assert gate.main(["--baseline", str(base), "--candidate", str(cand)]) == 1
    assert "settings.roa.kappa" in capsys.readouterr().out
