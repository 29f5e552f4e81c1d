"""certify.check against a tamperer who knows the format: forged figures, removed proof claims, forged
parameters, broken cross-references, edited proof files, swapped checkpoints and edited JSON.

Every case takes an honest certificate (built once per module, :mod:`tests.helpers.tamper`, or a
committed one under results/certificates), forges one thing, and requires the checker to answer
``invalid`` or ``incomplete`` (exit 1), or to refuse the input (UsageError, exit 2). The tamperer
recomputes the proof file's sha256 after editing its arrays (``edit_proof``) and, after swapping a
checkpoint, records the new file's sha256 in identity.checkpoint (``swap_checkpoint``): then only the
proof failing on the other function protects the user. Each case's docstring says what it forges.
"""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np
import pytest
import torch

from adaptcert.plumbing import sha256
from certify import check
from certify.certificate.document import Name, proof_path
from tests.helpers import tamper as th
from tests.helpers.certificates import CKPT, CORE_SETTINGS, DISCRETE_SETTINGS, MARGIN_SETTINGS, certificate, edit_json, edit_proof
from train.checkpoint import load

#: what a rejected forgery may get: 'refused' is a UsageError (exit 2)
REJECT = ("invalid", "incomplete", "refused")
REFUSE = ("refused",)

#: the honest certificates: built once per module (tests.helpers.tamper), or committed under docs/
BUILDERS = {
    "cont": th.continuous_certificate,  # CI pendulum net, continuous time: LMI, inner tree, faces, decrease
    "core": lambda d: certificate(d / "core.json", CORE_SETTINGS),  # rho0 in the proven core
    "disc": lambda d: certificate(d / "disc.json", DISCRETE_SETTINGS, "discrete"),  # discrete time, core
    "marg": lambda d: certificate(d / "marg.json", MARGIN_SETTINGS),  # Proposition 2's verified sups
    "clipped": th.clipped_certificate,  # LQR, the core clipped to a thin box, its face trees
    "f32": th.float32_certificate,  # pi deployed in float32
    "lyap": th.lyapunov_certificate,  # V = x^T P x from pi's linearisation (identity.lyapunov)
    "reach": th.reach_certificate,  # LQR with reach boxes (details.reach)
    "offset": th.offset_certificate,  # LQR whose equilibrium is not x = 0: ultimate levels > 0
}
DOCS = {"pvtol": "pvtol_lqr", "pvtol_shell": "pvtol_lqr_shell"}

@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """base(name) -> the honest certificate's path (each built once, on first use)."""
    cache: dict[str, pathlib.Path] = {}

    def get(name: str) -> pathlib.Path:
        if name not in cache:
            if name in DOCS:
                cache[name] = th.DOCS / f"{DOCS[name]}.cert.json"
            else:
                torch.set_num_threads(1)
                cache[name] = BUILDERS[name](tmp_path_factory.mktemp(name))
        return cache[name]

    return get


def _work_copy(base, name: str, tmp_path: pathlib.Path) -> pathlib.Path:
    src = base(name)
    return th.copy_cert(src, tmp_path, ckpt=th.checkpoint_of(src))


# ---- the cases -----------------------------------------------------------------------------------
CASES: list = []
#: the bases whose every check takes a second or more (the inner loop, -m "not slow", leaves their cases out)
SLOW_BASES = {"marg", "f32", "clipped", "offset", "pvtol", "pvtol_shell"}


def _marks(*bases: str | None):
    return [pytest.mark.slow] if SLOW_BASES & set(bases) else []


def case(base_name: str, expect: tuple = REJECT, uses: str | None = None):
    """Register fn(path, tmp_path) -> optional --ckpt as a tamper case of the certificate ``base_name``
    (``uses``: fn(path, tmp_path, other) gets the honest certificate ``uses`` too)."""
    def deco(fn):
        fn.uses = uses
        CASES.append(pytest.param(base_name, fn, expect, id=f"{base_name}-{fn.__name__}", marks=_marks(base_name, uses)))
        return fn
    return deco


def run_tamper(tamper, path: pathlib.Path, tmp: pathlib.Path, base) -> str | None:
    return tamper(path, tmp) if tamper.uses is None else tamper(path, tmp, base(tamper.uses))


def fig(d: dict, name: str) -> dict:
    return d["figures"][name]


def scale_fig(name: str, k: float):
    return lambda d: fig(d, name).update(value=fig(d, name)["value"] * k)


def claims(d: dict) -> dict:
    return d["details"]["proof"]["claims"]


def drop_witnesses(d: dict) -> None:
    """What a tamperer who raises rho also does: the falsified upper level and the sampled one moved above
    it, the counterexamples removed (so that the certificate does not contradict itself)."""
    rho = fig(d, Name.RHO)["value"]
    for name in (Name.RHO_UPPER, Name.RHO_SAMPLED):
        if name in d["figures"]:
            fig(d, name)["value"] = 2.0 * rho
    d["counterexamples"] = []


# -- verified figures raised or changed
@case("cont")
def rho_raised_50pct(path, tmp):
    """roa.rho raised 50% (and its witnesses moved out of the way: drop_witnesses)."""
    edit_json(path, lambda d: (scale_fig(Name.RHO, 1.5)(d), drop_witnesses(d)))


@case("cont")
def rho_raised_1pct_past_its_upper_level(path, tmp):
    """roa.rho raised 1% (the figure only: now at its own falsified upper level's 0.5% neighbourhood)."""
    edit_json(path, scale_fig(Name.RHO, 1.01))


@case("cont")
def rho0_raised_50pct(path, tmp):
    """roa.rho0 raised 50%: {V <= rho0} no longer inside E."""
    edit_json(path, scale_fig(Name.RHO0, 1.5))


@case("cont")
def lmi_c_raised_with_its_record(path, tmp):
    """lmi.ellipsoid_c raised 50% in the figure and in the proof's claims.lmi.c both."""
    def edit(d):
        scale_fig(Name.LMI_C, 1.5)(d)
        claims(d)["lmi"]["c"] = fig(d, Name.LMI_C)["value"]
    edit_json(path, edit)


@case("offset")
def lmi_ultimate_zero_off_equilibrium(path, tmp):
    """lmi.ultimate_c set to 0 on a loop whose equilibrium is not x = 0 (f_cl(0) != 0: E's trajectories
    cannot end at 0)."""
    edit_json(path, lambda d: fig(d, Name.LMI_ULTIMATE).update(value=0.0))


@case("offset")
def core_ultimate_zero_off_equilibrium(path, tmp):
    """core.ultimate_c set to 0 on a loop whose equilibrium is not x = 0."""
    edit_json(path, lambda d: fig(d, Name.CORE_ULTIMATE).update(value=0.0))


@case("pvtol")
def core_ultimate_zero_pvtol(path, tmp):
    """core.ultimate_c set to 0 on the committed PVTOL LQR certificate (its float32 trim leaves f_cl(0) != 0)."""
    edit_json(path, lambda d: fig(d, Name.CORE_ULTIMATE).update(value=0.0))


@case("core")
def core_c_raised_figure_only(path, tmp):
    """core.ellipsoid_c raised 50% (the figure only, the proof's record of c unchanged)."""
    edit_json(path, scale_fig(Name.CORE_C, 1.5))


@case("marg")
def margin_L_V_halved(path, tmp):
    """margins.L_V.verified halved (below the sampled sup of |grad V|)."""
    edit_json(path, scale_fig(Name.margin("L_V", "verified"), 0.5))


@case("marg")
def margin_eps_delta_halved(path, tmp):
    """margins.eps_delta.verified halved (below the sampled sup of |delta|)."""
    edit_json(path, scale_fig(Name.margin("eps_delta", "verified"), 0.5))


@case("marg")
def margin_eta0_zero(path, tmp):
    """margins.eta0.verified set to 0, above its sampled value (a decay margin the samples refute)."""
    edit_json(path, lambda d: fig(d, Name.margin("eta0", "verified")).update(value=0.0))


@case("marg")
def margin_c_delta_below_sampled(path, tmp):
    """margins.c_delta.verified set to half its sampled value."""
    edit_json(path, lambda d: fig(d, Name.margin("c_delta", "verified")).update(
        value=0.5 * fig(d, Name.margin("c_delta", "sampled"))["value"]))


@case("marg")
def margin_verdict_flipped(path, tmp):
    """margins.verdict flipped from falsified False to verified True (c_delta < eta0 does not hold)."""
    edit_json(path, lambda d: fig(d, Name.VERDICT).update(value=True, evidence="verified"))


@case("marg")
def margin_c_delta_coarse_below_sampled(path, tmp):
    """margins.c_delta_coarse set to 1.0, below the sampled c_delta (no upper bound of it)."""
    edit_json(path, lambda d: fig(d, Name.C_DELTA_COARSE).update(value=1.0))


@case("cont")
def reach_boxes_verified_without_details(path, tmp):
    """reach.boxes = 100 marked verified on a certificate that stores no details.reach."""
    edit_json(path, lambda d: d["figures"].update({Name.REACH_BOXES: {"value": 100, "evidence": "verified", "method": "forged"}}))


# -- verified figures whose proof claim is removed; evidence raised on figures without a rule
@case("marg")
def margins_claim_removed(path, tmp):
    """The margins.* figures stay verified; their proof claim (claims.margins) is removed."""
    edit_json(path, lambda d: claims(d).pop("margins"))


@case("core")
def core_claim_removed(path, tmp):
    """core.ellipsoid_c stays verified; its proof claim (claims.core) is removed."""
    edit_json(path, lambda d: claims(d).pop("core"))


@case("cont")
def inner_claim_removed(path, tmp):
    """roa.rho0 stays verified; its proof claim (claims.inner) is removed."""
    edit_json(path, lambda d: claims(d).pop("inner"))


@case("cont")
def faces_claim_removed(path, tmp):
    """roa.rho stays verified; its face proofs (claims.faces; a learned V: no closed form) are removed."""
    edit_json(path, lambda d: claims(d).pop("faces"))


@case("cont")
def decrease_claim_removed(path, tmp):
    """roa.rho stays verified; its decrease proof (claims.decrease) is removed."""
    edit_json(path, lambda d: claims(d).pop("decrease"))


@case("cont")
def lmi_claim_removed(path, tmp):
    """lmi.ellipsoid_c stays verified; its proof claim (claims.lmi) is removed."""
    edit_json(path, lambda d: claims(d).pop("lmi"))


@case("cont")
def face_moved_to_unrecorded(path, tmp):
    """A recorded face proof is moved to claims.faces_unrecorded ('proven, not recorded')."""
    def edit(d):
        f = claims(d)["faces"].pop(0)
        claims(d).setdefault("faces_unrecorded", []).append({"dim": f["dim"], "value": f["value"], "method": "mean_value"})
    edit_json(path, edit)


@case("cont")
def rho_sampled_marked_verified(path, tmp):
    """roa.rho_sampled raised from sampled to verified (no rule for it in the checker)."""
    edit_json(path, lambda d: fig(d, Name.RHO_SAMPLED).update(evidence="verified"))


@case("cont")
def volume_fraction_marked_verified(path, tmp):
    """roa.volume_fraction raised from sampled to verified, value 1.0."""
    edit_json(path, lambda d: fig(d, Name.VOLUME).update(evidence="verified", value=1.0))


@case("cont")
def empirical_fraction_marked_verified(path, tmp):
    """roa.empirical_fraction raised from sampled to verified."""
    edit_json(path, lambda d: fig(d, Name.EMPIRICAL).update(evidence="verified"))


@case("marg")
def sampled_margin_marked_verified(path, tmp):
    """margins.eta0.sampled raised from sampled to verified."""
    edit_json(path, lambda d: fig(d, Name.margin("eta0", "sampled")).update(evidence="verified"))


@case("pvtol")
def undecided_margin_marked_verified(path, tmp):
    """margins.eta0.verified raised from undecided (value None) to verified -2.0 on a certificate that
    stores no margins proof."""
    edit_json(path, lambda d: fig(d, Name.margin("eta0", "verified")).update(evidence="verified", value=-2.0))


@case("cont")
def rho0_demoted_to_sampled(path, tmp):
    """roa.rho0 lowered to sampled: the verified rho then stands on no proven inner level set."""
    edit_json(path, lambda d: fig(d, Name.RHO0).update(evidence="sampled", n=100, beta=1e-3))


# -- the parameters the claims rest on, forged in identity
@case("cont")
def kappa_negative(path, tmp):
    """identity.settings.roa.kappa = -100: 'Vdot + kappa V < 0' allows V to grow."""
    edit_json(path, lambda d: d["identity"]["settings"]["roa"].update(kappa=-100.0))


@case("disc")
def kappa_negative_discrete(path, tmp):
    """identity.settings.roa.kappa = -100 in discrete time: V(x+) < 101 V(x) is no decrease."""
    edit_json(path, lambda d: d["identity"]["settings"]["roa"].update(kappa=-100.0))


@case("disc")
def kappa_negative_discrete_proof_rebuilt(path, tmp):
    """a discrete-time certificate searched afresh with kappa = -0.5 (the search's kappa >= 0 guard patched
    out): its stored proof shows only V(x+) < 1.5 V(x), and identity.settings.roa.kappa says so."""
    th.forged_kappa_certificate(path, -0.5)


@case("cont")
def kappa_raised(path, tmp):
    """identity.settings.roa.kappa = 0.5: a decay rate the proof (made with kappa = 0) does not show."""
    edit_json(path, lambda d: d["identity"]["settings"]["roa"].update(kappa=0.5))


@case("disc")
def kappa_above_one_discrete(path, tmp):
    """identity.settings.roa.kappa = 1.5 in discrete time: V(x+) < -0.5 V(x) is impossible."""
    edit_json(path, lambda d: d["identity"]["settings"]["roa"].update(kappa=1.5))


@case("cont")
def time_to_discrete_large_dt(path, tmp):
    """identity.time flipped continuous -> discrete, with dt = 0.5 (an Euler step the loop does not survive)."""
    edit_json(path, lambda d: d["identity"].update(time="discrete", dt=0.5))


@case("cont")
def time_to_discrete(path, tmp):
    """identity.time flipped continuous -> discrete (dt as recorded): a claim the continuous proof never made."""
    edit_json(path, lambda d: d["identity"].update(time="discrete"))


@case("cont")
def time_to_discrete_decay_record_zeroed(path, tmp):
    """identity.time flipped continuous -> discrete and the LMI's stored decay margin zeroed (so that it
    cannot exceed the recomputed discrete one): the leaves are those of the continuous proof."""
    edit_json(path, lambda d: (d["identity"].update(time="discrete"), claims(d)["lmi"].update(decay=0.0)))


@case("disc")
def time_to_continuous(path, tmp):
    """identity.time flipped discrete -> continuous (no face proofs stored for a learned V)."""
    edit_json(path, lambda d: d["identity"].update(time="continuous"))


@case("disc")
def dt_times_50(path, tmp):
    """identity.dt raised 50x (0.5 s Euler steps) on a discrete-time certificate."""
    edit_json(path, lambda d: d["identity"].update(dt=d["identity"]["dt"] * 50))


@case("disc")
def dt_negative(path, tmp):
    """identity.dt negated (a step backwards in time)."""
    edit_json(path, lambda d: d["identity"].update(dt=-d["identity"]["dt"]))


@case("cont")
def box_widened(path, tmp):
    """identity.box widened in theta_dot (+-8 -> +-9)."""
    edit_json(path, lambda d: d["identity"].update(box=[[d["identity"]["box"][0][0], -9.0], [d["identity"]["box"][1][0], 9.0]]))


@case("cont")
def box_narrowed(path, tmp):
    """identity.box narrowed in theta_dot (+-8 -> +-7)."""
    edit_json(path, lambda d: d["identity"].update(box=[[d["identity"]["box"][0][0], -7.0], [d["identity"]["box"][1][0], 7.0]]))


@case("cont")
def box_shifted(path, tmp):
    """identity.box shifted by +0.1 in theta."""
    edit_json(path, lambda d: d["identity"].update(box=[[v + 0.1 if i == 0 else v for i, v in enumerate(b)]
                                                         for b in d["identity"]["box"]]))


@case("clipped")
def box_widened_clipped_core(path, tmp):
    """identity.box of the clipped core widened in theta_dot (+-0.3 -> +-0.4): its face proofs are of the old faces."""
    edit_json(path, lambda d: d["identity"].update(box=[[d["identity"]["box"][0][0], -0.4], [d["identity"]["box"][1][0], 0.4]]))


@case("cont")
def u_bounds_widened(path, tmp):
    """identity.u_bounds widened 10x past the plant's actuator limits (+-50 N m -> +-500 N m)."""
    edit_json(path, lambda d: d["identity"].update(u_bounds=[[-500.0], [500.0]]))


@case("cont")
def u_bounds_and_pi_clamp_widened(path, tmp):
    """identity.u_bounds widened to +-500 and pi's own clamp (u_low, u_high buffers) widened to match
    (checkpoint swapped, sha updated): the certified loop applies torques the plant cannot."""
    def edit(data):
        st = data["nets"]["pi"]["state"]
        st["u_low"], st["u_high"] = st["u_low"] * 10, st["u_high"] * 10
    th.swap_checkpoint(path, th.write_checkpoint(CKPT, tmp / "wide.pt", edit))
    edit_json(path, lambda d: d["identity"].update(u_bounds=[[-500.0], [500.0]]))


@case("reach")
def u_bounds_narrowed(path, tmp):
    """identity.u_bounds narrowed to +-0.05 N m (the pendulum cannot be held up far from 0)."""
    edit_json(path, lambda d: d["identity"].update(u_bounds=[[-0.05], [0.05]]))


@case("cont")
def xi_mass_times_10(path, tmp):
    """identity.xi: the pendulum's mass m 3 -> 30 (the controller's torque no longer suffices)."""
    edit_json(path, lambda d: d["identity"]["xi"].update(m=30.0))


@case("cont")
def xi_parameter_renamed(path, tmp):
    """identity.xi: the parameter 'b' renamed 'damping'."""
    edit_json(path, lambda d: d["identity"]["xi"].update(damping=d["identity"]["xi"].pop("b")))


@case("cont")
def system_changed(path, tmp):
    """identity.system 'pendulum' -> 'car'."""
    edit_json(path, lambda d: d["identity"].update(system="car"))


@case("f32")
def arithmetic_pi_float16(path, tmp):
    """identity.arithmetic.pi 'float32' -> 'float16' (larger deployed errors than the proof covers)."""
    edit_json(path, lambda d: d["identity"]["arithmetic"].update(pi="float16"))


@case("cont")
def arithmetic_V_float32(path, tmp):
    """identity.arithmetic.V 'real' -> 'float32' (a V arithmetic the checker has no rule for)."""
    edit_json(path, lambda d: d["identity"]["arithmetic"].update(V="float32"))


@case("f32")
def arithmetic_u_error_zero(path, tmp):
    """identity.arithmetic.u_error forged to 0: the certificate states float32 pi is exact."""
    edit_json(path, lambda d: d["identity"]["arithmetic"].update(u_error=[0.0]))


@case("lyap")
def lyapunov_P_halved(path, tmp):
    """identity.lyapunov.P halved: V halves, {V <= rho} doubles."""
    edit_json(path, lambda d: (d["identity"]["lyapunov"].update(P=(0.5 * np.array(d["identity"]["lyapunov"]["P"])).tolist()),
                               drop_witnesses(d)))


@case("lyap")
def lyapunov_P_rotated(path, tmp):
    """identity.lyapunov.P's off-diagonal entries negated (another ellipse, same eigenvalues)."""
    def edit(d):
        P = np.array(d["identity"]["lyapunov"]["P"])
        P[0, 1], P[1, 0] = -P[0, 1], -P[1, 0]
        d["identity"]["lyapunov"]["P"] = P.tolist()
    edit_json(path, edit)


@case("lyap")
def lyapunov_record_removed(path, tmp):
    """identity.lyapunov removed: the checker would take V from the checkpoint (its learned net)."""
    edit_json(path, lambda d: d["identity"].pop("lyapunov"))


@case("lyap")
def lyapunov_P_not_symmetric(path, tmp):
    """identity.lyapunov.P made non-symmetric."""
    def edit(d):
        P = np.array(d["identity"]["lyapunov"]["P"])
        P[0, 1] *= 1.5
        d["identity"]["lyapunov"]["P"] = P.tolist()
    edit_json(path, edit)


# -- cross-references between the JSON, the details and the proof's arrays
@case("core")
def details_core_P_changed(path, tmp):
    """details.core.P scaled 0.98 (a larger ellipsoid) against the proof's core.P."""
    edit_json(path, lambda d: d["details"]["core"].update(P=(np.array(d["details"]["core"]["P"]) * 0.98).tolist()))


@case("cont")
def details_lmi_P_changed(path, tmp):
    """details.lmi.P halved (the ellipsoid E the certificate states twice as large) against the proof's lmi.P."""
    edit_json(path, lambda d: d["details"]["lmi"].update(P=(np.array(d["details"]["lmi"]["P"]) * 0.5).tolist()))


def _reach_forged_target(d: dict, what: str) -> None:
    """details.reach retargeted at E = {x^T P x <= c} of details.lmi, made to hold the whole state box
    (``what``: c raised, or P shrunk, in details.lmi and in the reach record), and three interior boxes the
    honest reach step did not prove added (reach.boxes counts them)."""
    lmi, r = d["details"]["lmi"], d["details"]["reach"]
    P, c = np.array(lmi["P"]), float(lmi["c"])
    if what == "c":
        c = 10.0 / float(np.linalg.eigvalsh(P)[0]) * 100
        lmi["c"] = c
    else:
        P = P * 1e-6
        lmi["P"] = P.tolist()
    r.update(kind="ellipsoid", P=P.tolist(), level=c, target=f"{{x in box : x^T P x <= {c:.6g}}}")
    for lo, hi in (([-1.5, -4.0], [0.0, 0.0]), ([0.0, 0.0], [1.5, 4.0]), ([-1.5, 0.0], [0.0, 4.0])):
        r["lo"].append(lo)
        r["hi"].append(hi)
        r["steps"].append(1)
    fig(d, Name.REACH_BOXES)["value"] = len(r["lo"])


@case("reach")
def reach_target_larger_lmi_level(path, tmp):
    """details.reach pointed at details.lmi's ellipsoid with its level c raised 1000x past the verified
    lmi.ellipsoid_c (details.lmi.c raised to match), plus three boxes only that target admits."""
    edit_json(path, lambda d: _reach_forged_target(d, "c"))


@case("reach")
def reach_target_shrunk_lmi_P(path, tmp):
    """details.reach pointed at details.lmi's ellipsoid with P shrunk 1e6x (details.lmi.P shrunk to match,
    the proof's lmi.P not), plus three boxes only that target admits."""
    edit_json(path, lambda d: _reach_forged_target(d, "P"))


@case("reach")
def reach_level_above_rho(path, tmp):
    """details.reach's target V <= level raised to 2 rho (not the certified level set)."""
    edit_json(path, lambda d: d["details"]["reach"].update(level=2 * fig(d, Name.RHO)["value"]))


@case("marg")
def margins_domain_widened(path, tmp):
    """details.margins.domain widened 2x (the proof's trees cover the old domain)."""
    edit_json(path, lambda d: d["details"]["margins"].update(domain=(2 * np.array(d["details"]["margins"]["domain"])).tolist()))


@case("marg")
def margins_ball_radius_doubled(path, tmp):
    """details.margins.ball_radius doubled (the proof's 'ball' leaves are of the old radius)."""
    edit_json(path, lambda d: d["details"]["margins"].update(ball_radius=2 * d["details"]["margins"]["ball_radius"]))


@case("marg")
def margins_proof_radius_halved(path, tmp):
    """the proof's claims.margins.radius halved against details.margins.ball_radius."""
    edit_json(path, lambda d: claims(d)["margins"].update(radius=0.5 * claims(d)["margins"]["radius"]))


@case("core")
def core_proof_c_raised(path, tmp):
    """the proof's claims.core.c raised 50% against the verified core.ellipsoid_c."""
    edit_json(path, lambda d: claims(d)["core"].update(c=1.5 * claims(d)["core"]["c"]))


@case("cont")
def lmi_proof_c_raised(path, tmp):
    """the proof's claims.lmi.c doubled against the verified lmi.ellipsoid_c (the record no longer the figure's)."""
    edit_json(path, lambda d: claims(d)["lmi"].update(c=2 * claims(d)["lmi"]["c"]))


@case("cont")
def face_key_points_at_opposite_face(path, tmp):
    """the face x_0 = -pi's claim points at the face x_0 = +pi's tree (claims.faces[0].key = 'face1')."""
    edit_json(path, lambda d: claims(d)["faces"][0].update(key=claims(d)["faces"][1]["key"]))


@case("cont")
def face_key_points_at_other_dimension(path, tmp):
    """the face x_1 = -8's claim points at the face x_0 = -pi's tree."""
    edit_json(path, lambda d: claims(d)["faces"][2].update(key=claims(d)["faces"][0]["key"]))


@case("marg")
def margin_key_points_at_other_claim(path, tmp):
    """the c_delta sup's claim points at the inner claim's tree (a tree of the state box, not of the margins'
    domain). (Pointing it at another sup's tree of the same domain is no forgery: were every leaf of that tree
    closed for c_delta, c_delta would be proven.)"""
    edit_json(path, lambda d: claims(d)["margins"]["sups"]["c_delta"].update(key="inner"))


# -- the proof file
@case("cont")
def proof_edited_sha_not_updated(path, tmp):
    """one leaf rule of the decrease tree relabelled, the proof's sha256 left as it was."""
    npz = proof_path(path)
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["decrease.tree"][th.leaf_positions(arrays["decrease.tree"], check.PROVEN)[0]] = check.LEAF_BASE + check.ABOVE
    with open(npz, "wb") as fh:
        np.savez_compressed(fh, **arrays)


@case("cont", uses="core")
def proof_of_another_certificate(path, tmp, other):
    """the proof file replaced by the core certificate's (sha256 updated)."""
    shutil.copy(proof_path(other), proof_path(path))
    edit_json(path, lambda d: d["details"]["proof"].update(sha256=sha256(proof_path(path))))


@case("cont")
def decrease_leaf_duplicated(path, tmp):
    """a leaf code of the decrease tree duplicated in place."""
    def edit(a):
        i = int(th.leaf_positions(a["decrease.tree"])[5])
        a["decrease.tree"] = np.insert(a["decrease.tree"], i, a["decrease.tree"][i])
    edit_proof(path, edit)


@case("cont")
def inner_tree_truncated(path, tmp):
    """the inner tree's last code dropped."""
    edit_proof(path, lambda a: a.update({"inner.tree": a["inner.tree"][:-1]}))


@case("cont")
def decrease_tree_extended(path, tmp):
    """a 'proven' leaf code appended to the decrease tree."""
    edit_proof(path, lambda a: a.update({"decrease.tree": np.append(a["decrease.tree"], np.uint8(check.LEAF_BASE + check.PROVEN))}))


@case("cont")
def inner_rules_below_to_proven(path, tmp):
    """every 'below' (inside E) leaf of the inner tree relabelled 'proven' (V > rho0), the origin's leaf included."""
    def edit(a):
        t = a["inner.tree"]
        t[t == check.LEAF_BASE + check.BELOW] = check.LEAF_BASE + check.PROVEN
    edit_proof(path, edit)


@case("cont")
def decrease_unknown_rule_code(path, tmp):
    """a decrease leaf given the rule code 5 (no such rule)."""
    def edit(a):
        a["decrease.tree"][th.leaf_positions(a["decrease.tree"])[0]] = check.LEAF_BASE + 5
    edit_proof(path, edit)


@case("cont")
def decrease_split_dimension_out_of_range(path, tmp):
    """a split of the decrease tree along x_7 of a 2-state box."""
    def edit(a):
        t = a["decrease.tree"]
        t[int(np.nonzero(t < check.LEAF_BASE)[0][3])] = 7
    edit_proof(path, edit)


@case("cont")
def face_root_changed(path, tmp):
    """the face x_0 = +pi's tree root narrowed in theta_dot."""
    edit_proof(path, lambda a: a["face1.root"].__setitem__((1, 0), a["face1.root"][1, 0] * 0.5))


@case("cont")
def decrease_root_shifted(path, tmp):
    """the decrease tree's root shifted by +0.1 in theta."""
    edit_proof(path, lambda a: a.update({"decrease.root": a["decrease.root"] + np.array([0.1, 0.0])}))


@case("core")
def core_box_duplicated(path, tmp):
    """a box of the core's explicit partition duplicated (rule and rate too)."""
    edit_proof(path, lambda a: a.update({f"core.{k}": np.concatenate([a[f"core.{k}"], a[f"core.{k}"][:1]])
                                         for k in ("lo", "hi", "rule", "rate")}))


@case("core")
def core_box_moved(path, tmp):
    """a box of the core's partition shifted by 1% of its width."""
    def edit(a):
        w = a["core.hi"][0] - a["core.lo"][0]
        a["core.lo"][0] += 0.01 * w
        a["core.hi"][0] += 0.01 * w
    edit_proof(path, edit)


@case("pvtol_shell")
def shell_cut_outside_its_box(path, tmp):
    """the shell tree's first cut moved past its box's upper side."""
    edit_proof(path, lambda a: a["decrease.cuts"].__setitem__(0, a["decrease.root"][1, int(a["decrease.tree"][0])] + 1.0))


@case("pvtol_shell")
def shell_cuts_truncated(path, tmp):
    """the shell tree's last cut dropped (one split without its cut)."""
    edit_proof(path, lambda a: a.update({"decrease.cuts": a["decrease.cuts"][:-1]}))


@case("pvtol_shell")
def shell_cut_nan(path, tmp):
    """the shell tree's first cut set to NaN."""
    edit_proof(path, lambda a: a["decrease.cuts"].__setitem__(0, np.nan))


@case("cont")
def decrease_root_float32(path, tmp):
    """decrease.root stored as float32 (the box's sides rounded)."""
    edit_proof(path, lambda a: a.update({"decrease.root": a["decrease.root"].astype(np.float32)}))


@case("core")
def core_P_float32(path, tmp):
    """core.P stored as float32 (rounded against details.core.P)."""
    edit_proof(path, lambda a: a.update({"core.P": a["core.P"].astype(np.float32)}))


@case("cont")
def lmi_P_nan(path, tmp):
    """a NaN in the proof's lmi.P."""
    edit_proof(path, lambda a: a["lmi.P"].__setitem__((0, 1), np.nan))


@case("cont")
def decrease_root_inf(path, tmp):
    """the decrease root's upper theta_dot side set to +inf."""
    edit_proof(path, lambda a: a["decrease.root"].__setitem__((1, 1), np.inf))


@case("core")
def core_box_nan(path, tmp):
    """a NaN corner in the core's boxes."""
    edit_proof(path, lambda a: a["core.lo"].__setitem__((0, 0), np.nan))


@case("marg")
def margins_weights_nan(path, tmp):
    """a NaN quadrature weight of fbar (margins.w)."""
    edit_proof(path, lambda a: a["margins.w"].__setitem__(0, np.nan))


@case("cont")
def decrease_tree_empty(path, tmp):
    """the decrease tree emptied (no codes)."""
    edit_proof(path, lambda a: a.update({"decrease.tree": np.zeros(0, dtype=np.uint8)}))


@case("core")
def core_boxes_empty(path, tmp):
    """the core's boxes, rules and rates emptied (shape (0, n))."""
    edit_proof(path, lambda a: a.update({"core.lo": a["core.lo"][:0], "core.hi": a["core.hi"][:0], "core.rule": a["core.rule"][:0],
                                         "core.rate": a["core.rate"][:0]}))


@case("cont")
def lmi_P_empty(path, tmp):
    """the proof's lmi.P emptied (shape (0,))."""
    edit_proof(path, lambda a: a.update({"lmi.P": np.zeros(0)}))


@case("cont")
def decrease_tree_deleted(path, tmp):
    """the decrease tree's arrays deleted from the proof file."""
    edit_proof(path, lambda a: [a.pop("decrease.tree"), a.pop("decrease.root")])


# -- checkpoints (the tamperer records the new file's sha256 in identity.checkpoint)
def _swap(path, tmp, name: str, edit, src=CKPT):
    th.swap_checkpoint(path, th.write_checkpoint(src, tmp / name, edit))


@case("cont")
def pi_weights_changed(path, tmp):
    """pi's output layer weights negated (same architecture; a destabilising controller)."""
    def edit(data):
        data["nets"]["pi"]["state"]["g.2.weight"] = -data["nets"]["pi"]["state"]["g.2.weight"]
    _swap(path, tmp, "pi_neg.pt", edit)


@case("cont")
def V_weights_changed(path, tmp):
    """V's first layer weights redrawn at random (same architecture)."""
    def edit(data):
        w = data["nets"]["V"]["state"]["phi.0.weight"]
        data["nets"]["V"]["state"]["phi.0.weight"] = torch.randn(w.shape, generator=torch.Generator().manual_seed(0))
    _swap(path, tmp, "V_rand.pt", edit)
    edit_json(path, drop_witnesses)


@case("cont")
def pi_u_trim_shifted(path, tmp):
    """pi's u_trim buffer 0 -> 5 N m (x = 0 no longer the equilibrium)."""
    def edit(data):
        data["nets"]["pi"]["state"]["u_trim"] = data["nets"]["pi"]["state"]["u_trim"] + 5.0
    _swap(path, tmp, "trim.pt", edit)


@case("cont")
def pi_u_scale_negated(path, tmp):
    """pi's u_scale buffer negated (the feedback's sign flipped)."""
    def edit(data):
        data["nets"]["pi"]["state"]["u_scale"] = -data["nets"]["pi"]["state"]["u_scale"]
    _swap(path, tmp, "scale.pt", edit)


@case("cont")
def pi_inv_scale_changed(path, tmp):
    """pi's inv_scale buffer divided by 4 (a controller 4x less aggressive)."""
    def edit(data):
        data["nets"]["pi"]["state"]["inv_scale"] = data["nets"]["pi"]["state"]["inv_scale"] / 4
    _swap(path, tmp, "inv.pt", edit)


@case("cont")
def pi_clamp_narrowed(path, tmp):
    """pi's u_low, u_high buffers narrowed to +-1 N m."""
    def edit(data):
        st = data["nets"]["pi"]["state"]
        st["u_low"], st["u_high"] = torch.full_like(st["u_low"], -1.0), torch.full_like(st["u_high"], 1.0)
    _swap(path, tmp, "clamp.pt", edit)


@case("cont")
def V_inv_scale_changed(path, tmp):
    """V's inv_scale buffer doubled (another V)."""
    def edit(data):
        data["nets"]["V"]["state"]["inv_scale"] = data["nets"]["V"]["state"]["inv_scale"] * 2
    _swap(path, tmp, "vinv.pt", edit)


@case("cont")
def V_zero_nonzero(path, tmp):
    """V's buffer zero set to (0.5, 1.0): V(0) > 0, V's minimum moved."""
    def edit(data):
        data["nets"]["V"]["state"]["zero"] = torch.tensor([0.5, 1.0])
    _swap(path, tmp, "vzero.pt", edit)


@case("cont")
def pi_zero_crafted_for_the_checkers_reading(path, tmp):
    """pi's buffer zero set to (1, 2) and u_trim shifted by u_scale (g(zero inv) - g(0)): a reading
    g(zero * inv_scale) of pi sees the honest controller (to float32 rounding), while the module computes
    u_trim + u_scale (g(x inv) - g(zero)), whose pi(0) is several N m off."""
    ck = load(CKPT)
    pi = ck.pi.double()
    zero = torch.tensor([1.0, 2.0], dtype=torch.float64)
    with torch.no_grad():
        shift = pi.u_scale * (pi.g(zero * pi.inv_scale) - pi.g(torch.zeros(2, dtype=torch.float64)))

    def edit(data):
        st = data["nets"]["pi"]["state"]
        st["zero"] = zero.float()
        st["u_trim"] = (st["u_trim"].double() + shift).float()
    _swap(path, tmp, "pizero.pt", edit)
    crafted = load(tmp / "pizero.pt").pi.double()
    with torch.no_grad():
        assert abs(float(crafted(torch.zeros(1, 2, dtype=torch.float64))[0, 0])) > 1.0  # the module is off at 0


@case("cont")
def another_architecture_lqr(path, tmp):
    """the checkpoint swapped for a pendulum LQR one (QuadraticV, LinearPolicy) of the same xi."""
    th.swap_checkpoint(path, th.lqr_checkpoint(tmp / "lqr.pt", {"m": 3.0, "L": 1.0, "b": 1.0}))
    edit_json(path, drop_witnesses)


@case("reach")
def lqr_gain_negated(path, tmp):
    """the LQR checkpoint's gain K negated (sha updated)."""
    def edit(data):
        data["nets"]["pi"]["state"]["K"] = -data["nets"]["pi"]["state"]["K"]
    _swap(path, tmp, "negK.pt", edit, src=th.checkpoint_of(path))


@case("cont", REFUSE)
def checkpoint_swapped_sha_not_updated(path, tmp):
    """--ckpt a checkpoint with one bias changed by 1e-3, identity.checkpoint.sha256 left as it was."""
    def edit(data):
        data["nets"]["pi"]["state"]["g.2.bias"] = data["nets"]["pi"]["state"]["g.2.bias"] + 1e-3
    return str(th.write_checkpoint(CKPT, tmp / "other.pt", edit))


# -- the certificate JSON
@case("cont", REFUSE)
def schema_version_newer(path, tmp):
    """schema_version 2 -> 3."""
    edit_json(path, lambda d: d.update(schema_version=3))


@case("cont", REFUSE)
def schema_version_string(path, tmp):
    """schema_version 2 -> "2" (a string)."""
    edit_json(path, lambda d: d.update(schema_version="2"))


@case("cont", REFUSE)
def kind_changed(path, tmp):
    """kind 'adaptcert-certificate' -> 'adaptcert-checkpoint'."""
    edit_json(path, lambda d: d.update(kind="adaptcert-checkpoint"))


@case("cont")
def counterexample_inside_S(path, tmp):
    """a falsified witness of the decrease at x = (0.3, 0), where V < rho (inside S), added while rho stays verified."""
    ck = load(CKPT)
    with torch.no_grad():
        v = float(ck.V.double()(torch.tensor([[0.3, 0.0]], dtype=torch.float64))[0])

    def edit(d):
        assert v < fig(d, Name.RHO)["value"]
        d["counterexamples"].append({"claim": "V decreases on {rho0 <= V <= rho}", "x": [0.3, 0.0], "V": v, "g": 0.05})
    edit_json(path, edit)


@case("cont")
def rho_upper_below_rho(path, tmp):
    """roa.rho_upper (falsified: a refuting state's level) set to half the verified rho."""
    edit_json(path, lambda d: fig(d, Name.RHO_UPPER).update(value=0.5 * fig(d, Name.RHO)["value"]))


@case("cont")
def rho_upper_marked_verified(path, tmp):
    """roa.rho_upper raised from falsified to verified."""
    edit_json(path, lambda d: fig(d, Name.RHO_UPPER).update(evidence="verified"))


# ---- the tests -------------------------------------------------------------------------------------
@pytest.mark.parametrize("base_name, tamper, expect", CASES)
def test_tampered_certificate_is_rejected(base, tmp_path, base_name, tamper, expect):
    path = _work_copy(base, base_name, tmp_path)
    ckpt = run_tamper(tamper, path, tmp_path, base)
    status, text = th.outcome(path, ckpt)
    print(f"checker: {status}: {text.splitlines()[-1] if status != 'refused' else text}")  # (shown by -rA)
    assert status in expect, f"{tamper.__doc__}\nchecker: {status}\n" + "\n".join(text.splitlines()[-12:])


#: the cases also run through the command line: exit 1 (invalid / incomplete) or 2 (refused)
CLI = {"cont-rho_raised_50pct": (1,), "cont-schema_version_newer": (2,), "cont-checkpoint_swapped_sha_not_updated": (2,),
       "cont-kappa_negative": (1, 2), "cont-pi_zero_crafted_for_the_checkers_reading": (1, 2),
       "reach-reach_target_larger_lmi_level": (1, 2)}


@pytest.mark.parametrize("base_name, tamper, codes", [pytest.param(p.values[0], p.values[1], CLI[p.id], id=p.id)
                                                      for p in CASES if p.id in CLI])
def test_tampered_certificate_fails_on_the_command_line(base, tmp_path, capsys, base_name, tamper, codes):
    path = _work_copy(base, base_name, tmp_path)
    ckpt = run_tamper(tamper, path, tmp_path, base)
    argv = [str(path)] + (["--ckpt", ckpt] if ckpt else [])
    code = check.main(argv)
    out = capsys.readouterr()
    assert code in codes, f"{tamper.__doc__}\nexit {code}\n{out.out[-1500:]}{out.err[-500:]}"
    assert "Traceback" not in out.err


@pytest.mark.parametrize("base_name", [pytest.param(b, marks=_marks(b)) for b in [*BUILDERS, *DOCS]])
def test_honest_base_certificate_is_valid(base, tmp_path, base_name):
    """Each certificate the cases tamper with is valid as it is (and as copied for a case)."""
    status, text = th.outcome(_work_copy(base, base_name, tmp_path))
    assert status == "valid", text


def test_honest_certificate_is_valid_on_the_command_line(base, tmp_path, capsys):
    assert check.main([str(_work_copy(base, "cont", tmp_path))]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-2].startswith("valid")


#: the committed certificates quick to check (seconds on the 2-core machines: 3-5, pvtol_lqr_shell 10,
#: car_lqr_shell 43; uav_lqr_shell (160 s) and uav_reptile_lin (100 s) are left out)
COMMITTED = ("car_lqr", "car_lqr_shell", "pvtol_lqr", "pvtol_lqr_shell", "uav_lqr")


@pytest.mark.parametrize("name", [pytest.param(n, marks=[] if n in ("car_lqr", "uav_lqr") else [pytest.mark.slow]) for n in COMMITTED])
def test_committed_certificate_is_still_valid(name):
    path = th.DOCS / f"{name}.cert.json"
    ckpt = th.DOCS / pathlib.Path(json.loads(path.read_text())["identity"]["checkpoint"]["path"]).name
    status, text = th.outcome(path, str(ckpt))
    assert status == "valid", text


def test_there_are_enough_distinct_cases():
    assert len({p.id for p in CASES}) == len(CASES) >= 45
