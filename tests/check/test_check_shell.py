"""certify.check.claims.shell: the shell proof's and the face slices' z-partitions are stored, replayed
`valid` by certify.check on a 3-state quadratic-V loop, and tampered or falsely proven ones are
rejected."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil
import textwrap

import numpy as np
import pytest
import torch

import systems
from certify import check
from certify.check.claims import sat as check_sat
from certify.check.claims import shell as check_shell
from certify.api import CertifySettings, certify_loop, closed_loop
from certify.search.bab import BaBSettings
from certify.certificate.document import Name, proof_path
from certify.kernels.arith import Iv
from certify.search.decrease import Decrease
from certify.search.faces import FaceProblem, FaceSettings, prove_face
from certify.bounds.quadratic import quadratic_form
from certify.search.roa import RoASettings
from certify.search.shell import ShellProblem, ShellSettings, prove_shell
from tests.helpers.certificates import edit_json, edit_proof
from train import lqr
from train.checkpoint import Checkpoint, load
from train.nets import QuadraticV
from tests.helpers import committed

#: a third-order chain with a sine, its box narrow in x_2 so that {V <= rho} meets those faces
PLANT = textwrap.dedent('''
    import torch
    from systems._base import ParamSpace, System, as_vector


    def dynamics(x, u, xi, ops):
        a, b, c = x
        (f,) = u
        k, g = xi
        return [b, c - 0.2 * b, f - k * c + g * ops.sin(a)]


    def make():
        params = ParamSpace(names=("k", "g"), units=("1/s", "1/s^3"), nominal=as_vector([0.5, 0.5]),
                            low=as_vector([0.2, 0.2]), high=as_vector([1.0, 1.0]), ood={"strong": as_vector([0.5, 1.5])},
                            positive=frozenset({"k"}), nonnegative=frozenset({"g"}))
        return System(name="chain3", description="a third-order chain with a sine", state_names=("a", "b", "c"),
                      state_units=("1", "1/s", "1/s^2"), input_names=("f",), input_units=("1",), params=params,
                      box=(as_vector([-1.0, -1.0, -0.6]), as_vector([1.0, 1.0, 0.6])), u_low=as_vector([-20.0]), u_high=as_vector([20.0]),
                      dt=0.01, horizon=300, dynamics=dynamics,
                      trim=lambda xi: torch.zeros(*xi.shape[:-1], 1, dtype=xi.dtype))
''')

SETTINGS = CertifySettings(margins=None, roa=RoASettings(
    bab=BaBSettings(time_limit=20, n_samples=256, attack_boxes=8, attack_steps=2, max_boxes=200_000),
    core=None, n_samples=512, n_starts=6, ipopt_iter=80, face_samples=128, max_bisections=3, volume_samples=500,
    sim_samples=16, surface_samples=256, time_budget=60, shell=ShellSettings(time_limit=20, fallback=False)))


#: the plant's spec (set by the fixture): certify.check builds a plant of the user's own only from the spec it is given
PLANT_SPEC: list = []


def _check(path: pathlib.Path):
    return check.check(path, plant=PLANT_SPEC[0])


@pytest.fixture(scope="module")
def plant(tmp_path_factory) -> tuple[pathlib.Path, systems.System]:
    d = tmp_path_factory.mktemp("plant")
    (d / "chain3.py").write_text(PLANT)
    s = systems.get(f"{d / 'chain3.py'}:make")
    PLANT_SPEC[:] = [s.source]
    pi, V = lqr.controller(s, s.params.nominal, design_xi=s.params.nominal)
    ckpt = d / "chain3.pt"
    Checkpoint(V=V, D=None, pi=pi, system=s, xi=s.params.nominal, meta={"method": "lqr", "seed": 0}).save(ckpt)
    return ckpt, s


@pytest.fixture(scope="module")
def cert_file(plant, tmp_path_factory) -> pathlib.Path:
    ckpt, _ = plant
    torch.set_num_threads(1)
    ck = load(ckpt)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    cert = certify_loop(cl, settings=SETTINGS, checkpoint={"path": str(ckpt), "sha256": ck.meta["sha256"]})
    out = tmp_path_factory.mktemp("cert") / "cert.json"
    cert.save(out)
    return out


def _copy(cert_file: pathlib.Path, tmp_path: pathlib.Path) -> pathlib.Path:
    out = tmp_path / "cert.json"
    shutil.copy(cert_file, out)
    shutil.copy(proof_path(cert_file), proof_path(out))
    return out


def _claims(path: pathlib.Path) -> dict:
    return json.loads(path.read_text())["details"]["proof"]["claims"]


def _slice_faces(path: pathlib.Path) -> list:
    return [f for f in _claims(path)["faces"] if f.get("method") == check_shell.FACE_SLICE and not f.get("empty")]


@pytest.mark.slow
def test_proofs_are_stored_and_check_valid(cert_file):
    """The certificate's decrease is the shell proof and two faces are proven on their slices, all
    stored (nothing listed as not recorded); certify.check re-proves every one: valid."""
    doc = json.loads(cert_file.read_text())
    proof = doc["details"]["proof"]
    assert proof["claims"]["decrease"]["method"] == check_shell.SHELL_RATIO
    assert proof["claims"]["decrease"]["n_leaves"] >= 5  # a tree, not one box (the split closes it in few)
    assert len(_slice_faces(cert_file)) >= 2
    assert not proof["not_recorded"] and "faces_unrecorded" not in proof["claims"]
    rep = _check(cert_file)
    assert rep.status == "valid", rep.text()
    text = rep.text()
    assert "(shell proof)" in text and text.count("z-leaves of a bisection tree") >= 3
    assert not rep.unchecked


def _invalid(path: pathlib.Path, *words: str) -> str:
    rep = _check(path)
    assert rep.status == "invalid", rep.text()
    assert all(w in rep.failure for w in words), rep.failure
    return rep.failure


def _leaf_codes(arrays: dict, key: str, rule: int) -> np.ndarray:
    return np.nonzero(arrays[f"{key}.tree"] == check.LEAF_BASE + rule)[0]


@pytest.mark.slow
def test_a_removed_leaf_is_rejected(cert_file, tmp_path):
    path = _copy(cert_file, tmp_path)
    edit_proof(path, lambda a: a.update({"decrease.tree": a["decrease.tree"][:-1]}))
    _invalid(path, "shell proof", "not a bisection")


@pytest.mark.slow
def test_a_changed_rule_is_rejected(cert_file, tmp_path):
    """A 'proven' leaf relabelled 'above' (it holds states below rho: not above the level set)."""
    path = _copy(cert_file, tmp_path)

    def relabel(a):
        keys = ["decrease"] + [p["key"] for p in _claims(cert_file)["decrease"].get("parts", [])]
        key = next(k for k in keys if _leaf_codes(a, k, check_shell.SHELL_RULES["proven"]).size)
        k = _leaf_codes(a, key, check_shell.SHELL_RULES["proven"])[0]
        a[f"{key}.tree"] = a[f"{key}.tree"].copy()
        a[f"{key}.tree"][k] = check.LEAF_BASE + check_shell.SHELL_RULES["above"]

    edit_proof(path, relabel)
    _invalid(path, "shell proof", "not closed by its rule 'above'")


@pytest.mark.slow
def test_a_changed_face_rule_is_rejected(cert_file, tmp_path):
    path = _copy(cert_file, tmp_path)
    key = _slice_faces(cert_file)[0]["key"]

    def relabel(a):
        k = _leaf_codes(a, key, check_shell.FACE_RULES["proven"])[0]
        a[f"{key}.tree"] = a[f"{key}.tree"].copy()
        a[f"{key}.tree"][k] = check.LEAF_BASE + check_shell.FACE_RULES["outside"]

    edit_proof(path, relabel)
    _invalid(path, "face", "not closed by its rule 'outside'")


@pytest.mark.slow
def test_a_changed_or_missing_cubic_bound_is_rejected(cert_file, tmp_path):
    """The shell proof's cubic curvature bound (certify.search.cubic): stored with its SOS certificate and
    re-verified by the checker; d lowered below m, a Gram matrix shifted, or the arrays removed: invalid."""
    meta = _claims(cert_file)["decrease"]
    assert "cubic" in meta and meta["cubic"]["s1"] > 0
    for change, words in ((lambda a: a.update({"decrease.cubic.d": a["decrease.cubic.d"] - 1e3}), ("cubic bound", "does not verify")),
                          (lambda a: a.update({"decrease.cubic.G": a["decrease.cubic.G"] + 1.0}), ("cubic bound", "does not verify")),
                          (lambda a: a.pop("decrease.cubic.lam"), ("lacks the cubic bound",))):
        path = _copy(cert_file, tmp_path)
        edit_proof(path, change)
        _invalid(path, "shell proof", *words)


@pytest.mark.slow
def test_a_changed_W_is_rejected(cert_file, tmp_path):
    path = _copy(cert_file, tmp_path)

    def stretch(a):
        a["decrease.W"] = a["decrease.W"] * np.array([1.02, 1.0, 1.0])

    edit_proof(path, stretch)
    _invalid(path, "shell proof", "root box")


@pytest.mark.slow
def test_a_moved_root_box_is_rejected(cert_file, tmp_path):
    path = _copy(cert_file, tmp_path)
    edit_proof(path, lambda a: a.update({"decrease.root": a["decrease.root"] + 1e-3}))
    _invalid(path, "shell proof", "root box")


@pytest.mark.slow
def test_a_moved_face_frame_is_rejected(cert_file, tmp_path):
    """The slice's x0 moved off the face."""
    path = _copy(cert_file, tmp_path)
    f = _slice_faces(cert_file)[0]
    edit_proof(path, lambda a: a.update({f"{f['key']}.x0": a[f"{f['key']}.x0"] + 1e-3}))
    _invalid(path, "face", "does not lie on the face")


@pytest.mark.slow
def test_rho_raised_is_rejected(cert_file, tmp_path):
    path = _copy(cert_file, tmp_path)

    def raise_rho(d):
        d["figures"][Name.RHO]["value"] *= 1.01

    edit_json(path, raise_rho)
    _invalid(path, "roa.rho", "root box")


@pytest.mark.slow
def test_a_dropped_face_tree_is_rejected(cert_file, tmp_path):
    path = _copy(cert_file, tmp_path)
    f = _slice_faces(cert_file)[0]
    edit_json(path, lambda d: d["details"]["proof"]["claims"].update(
        faces=[g for g in d["details"]["proof"]["claims"]["faces"] if g["key"] != f["key"]]))
    _invalid(path, f"face x_{f['dim']}")
    (tmp_path / "b").mkdir()
    path2 = _copy(cert_file, tmp_path / "b")
    edit_proof(path2, lambda a: a.pop(f"{f['key']}.tree"))
    _invalid(path2, "lacks its z-partition")


@pytest.mark.slow
def test_a_stack_of_shells_is_checked_shell_by_shell_and_must_chain(cert_file, tmp_path):
    """The fixture's decrease is a stack (certify.search.shell.prove_stacked, ShellSettings.stack): its inner
    shells stored as decrease.partK, each checked on its own [a, b]; a gap between two shells (a part's
    rho0 raised above the previous rho), a part dropped from the list, or the first shell starting above
    rho0: invalid, as is a part's W changed."""
    meta = _claims(cert_file)["decrease"]
    parts = meta["parts"]
    assert len(parts) >= 1 and parts[0]["rho0"] <= meta["rho0"] * (1 + 1e-12)
    chain = [(p["rho0"], p["rho"]) for p in parts] + [(meta["shell_rho0"], meta["rho"])]
    assert all(b >= a2 for (_, b), (a2, _) in zip(chain[:-1], chain[1:])) and all(b > a for a, b in chain)
    text = _check(cert_file).text()
    assert text.count(", shell [") == len(chain)
    cases = []
    if len(parts) >= 2:
        cases.append(lambda d: d["details"]["proof"]["claims"]["decrease"]["parts"][1].update(
            rho0=d["details"]["proof"]["claims"]["decrease"]["parts"][0]["rho"] * 1.01))
    cases.append(lambda d: d["details"]["proof"]["claims"]["decrease"].update(parts=parts[1:]))
    cases.append(lambda d: d["details"]["proof"]["claims"]["decrease"].update(shell_rho0=chain[-2][1] * 1.01))
    cases.append(lambda d: d["details"]["proof"]["claims"]["decrease"]["parts"][0].update(rho0=d["figures"][Name.RHO0]["value"] * 1.01))
    for i, change in enumerate(cases):
        (tmp_path / str(i)).mkdir()
        path = _copy(cert_file, tmp_path / str(i))
        edit_json(path, change)
        _invalid(path, "shell proof", "does not chain")
    path = _copy(cert_file, tmp_path)
    key = parts[0]["key"]
    edit_proof(path, lambda a: a.update({f"{key}.W": a[f"{key}.W"] * np.array([1.02, 1.0, 1.0])}))
    _invalid(path, "shell [", "root box")


def test_tree_cuts_are_validated():
    root = np.array([[-1.0, -1.0], [1.0, 1.0]])
    codes = np.array([0, 250, 1, 250, 250], dtype=np.uint8)  # split x_0, then the right half along x_1
    leaves = list(check.tree_leaves(root, codes, np.array([0.25, -0.5])))
    lo = np.concatenate([lv[0] for lv in leaves])
    hi = np.concatenate([lv[1] for lv in leaves])
    assert check.tiling_error(lo, hi, root[0], root[1]) is None
    assert float(lo[1, 1]) == -1.0 and float(hi[1, 1]) == -0.5 and float(lo[0, 0]) == -1.0 and float(hi[0, 0]) == 0.25
    for cuts in (np.array([1.5, 0.0]), np.array([0.25]), np.array([0.25, 0.0, 0.1]), np.array([np.nan, 0.0])):
        with pytest.raises(ValueError):
            list(check.tree_leaves(root, codes, cuts))


def test_contraction_keeps_every_state_of_the_box():
    """Random z in a box with W z in B all stay in the contracted box; an empty answer only where
    none of a dense sample maps into B."""
    gen = np.random.default_rng(0)
    W = gen.normal(size=(3, 3))
    blo, bhi = np.array([-1.0, -0.5, -0.2]), np.array([1.0, 0.5, 0.2])
    c = gen.uniform(-1.5, 1.5, size=(200, 3))
    lo, hi = c - 0.4, c + 0.4
    clo, chi, empty = check_shell.contract(lo, hi, W, blo, bhi)
    z = lo[:, None, :] + (hi - lo)[:, None, :] * gen.uniform(size=(200, 400, 3))
    x = z @ W.T
    inB = ((x >= blo) & (x <= bhi)).all(-1)
    inside = ((z >= clo[:, None, :]) & (z <= chi[:, None, :])).all(-1)
    assert not (inB & ~inside & ~empty[:, None]).any()
    assert not (inB.any(-1) & empty).any()
    assert empty.any() and (chi - clo < hi - lo - 1e-9).any()


def test_parabola_sup_bounds_the_parabola():
    gen = np.random.default_rng(1)
    a = gen.normal(size=500)
    lo = gen.normal(size=500)
    hi = lo + gen.uniform(0, 2, size=500)
    plo = gen.normal(size=500)
    phi = plo + gen.uniform(0, 1, size=500)
    ub = check_shell.parabola_sup(a, lo, hi, plo, phi)
    t = lo[:, None] + (hi - lo)[:, None] * np.linspace(0, 1, 1001)
    best = np.maximum(a[:, None] * t * t + 2 * t * phi[:, None], a[:, None] * t * t + 2 * t * plo[:, None]).max(-1)
    assert np.all(ub >= best)
    assert np.all(ub - best < 1e-3 * (1 + np.abs(best)))


# ---- planted search bugs ------------------------------------------------------------------------------
def _checker_loop(cert_file: pathlib.Path) -> check.Loop:
    cert = check.load_certificate(cert_file)
    return check.load_loop(cert, cert_file, None, PLANT_SPEC[0])


@pytest.mark.slow
def test_a_shell_rule_claiming_every_box_is_caught(cert_file, monkeypatch):
    """A planted search bug: ShellProblem.bound_rules claims every z-box (-1 everywhere). On a V whose
    decrease fails on part of the shell the search then says verified; the checker rejects its tree."""
    loop = _checker_loop(cert_file)
    ck = load(json.loads(cert_file.read_text())["identity"]["checkpoint"]["path"])
    cl0 = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    A = cl0.jacobian_at_zero()[0].mid.numpy()
    gen = np.random.default_rng(0)
    for _ in range(200):  # a diagonal P with P A + A^T P indefinite: V increases along some direction
        P = np.diag(10.0 ** gen.uniform(-1, 1, 3))
        if np.linalg.eigvalsh(P @ A + A.T @ P)[-1] > 1e-2:
            break
    V = QuadraticV(torch.tensor(P))
    cl = closed_loop(V, ck.pi, ck.system, ck.xi)
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    rho, rho0 = 0.05, 0.005
    honest = prove_shell(prop, rho, rho0, ShellSettings(max_boxes=4000, time_limit=10), problem=sp)
    assert honest.status != "verified"

    def bogus(self, Z, r0, r1, nu=()):
        B = Z.shape[0]
        return (torch.full((B,), -1.0, dtype=torch.float64), (Z.hi - Z.lo).clone(),
                torch.full((B,), check_shell.SHELL_RULES["proven"], dtype=torch.int8))

    monkeypatch.setattr(ShellProblem, "bound_rules", bogus)  # (prove_shell's one call for the bounds)
    r = prove_shell(prop, rho, rho0, ShellSettings(max_boxes=4000, time_limit=10), record=True, problem=sp)
    assert r.status == "verified" and r.z_tree is not None
    lo, hi, codes, cuts = r.z_tree
    arrays = {"decrease.W": r.W, "decrease.root": np.stack([lo, hi]), "decrease.tree": codes, "decrease.cuts": cuts}
    rep = check.Report()
    b = [np.asarray(v, dtype=np.float64).reshape(-1) for v in ck.system.box]
    S = check.network(V, "V").S  # (the module's own matrix, as the checker reads it from a checkpoint)
    ok = check_shell.check_shell_decrease(rep, "decrease", loop, S, arrays, {"rules": check_shell.SHELL_RULES}, rho, rho0,
                                          0.0, b[0], b[1])
    assert not ok and rep.status == "invalid" and "not closed by its rule 'proven'" in rep.failure


@pytest.mark.slow
def test_a_face_rule_claiming_every_box_is_caught(cert_file, monkeypatch):
    """A planted bug in the face proof: flow_upper claims every box. At a level whose slice holds an
    outflow state the search then says verified; the checker rejects the tree."""
    loop = _checker_loop(cert_file)
    ck = load(json.loads(cert_file.read_text())["identity"]["checkpoint"]["path"])
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    Q = quadratic_form(cl)
    lo, hi = (v.to(torch.float64).reshape(-1) for v in ck.system.box)
    d, b, rho = 2, float(hi[2]), 2.0
    honest = prove_face(cl, Q, lo, hi, d, b, rho, FaceSettings(time_limit=10))
    assert honest.status == "falsified"

    def bogus(self, Z):
        return torch.full((Z.shape[0],), -1.0, dtype=torch.float64), (Z.hi - Z.lo).clone()

    monkeypatch.setattr(FaceProblem, "flow_upper", bogus)
    r = prove_face(cl, Q, lo, hi, d, b, rho, FaceSettings(time_limit=10), record=True)
    assert r.status == "verified" and r.z_tree is not None
    zlo, zhi, codes, cuts = r.z_tree
    arrays = {"f.x0": r.x0, "f.E": r.E, "f.root": np.stack([zlo, zhi]), "f.tree": codes, "f.cuts": cuts}
    rep = check.Report()
    S = loop.V.S
    ok = check_shell.check_face_slice(rep, "face", loop, S, arrays, {"key": "f", "rules": check_shell.FACE_RULES}, d, b,
                                      True, rho, lo.numpy(), hi.numpy())
    assert not ok and "not closed by its rule 'proven'" in rep.failure


def test_the_interval_matrix_holds_the_true_S():
    """S = fl(0.5 P + 0.5 P^T) and the exact (P + P^T) / 2 (in rationals) lies in its interval."""
    from fractions import Fraction

    gen = np.random.default_rng(2)
    P = gen.normal(size=(4, 4)) * 10.0 ** gen.uniform(-3, 3, size=(4, 4))
    S = 0.5 * P + 0.5 * P.T
    Si = check_shell.interval_matrix(S)
    for i in range(4):
        for j in range(4):
            true = (Fraction(P[i, j]) + Fraction(P[j, i])) / 2
            assert Fraction(Si.lo[i, j]) <= true <= Fraction(Si.hi[i, j])
    G = check_shell.imat(Iv(np.eye(4)), Si)
    assert check_shell.deviation(G - Iv(S) + Iv(np.eye(4))) < 1e-9 * (1 + np.abs(S).max())



@pytest.mark.slow
def test_discrete_time_shell_proof_checks_valid(plant, tmp_path):
    """The discrete-time loop (Euler step): its decrease V(x+) - V(x) < 0 with x+ in the box is the
    shell proof, re-proven valid; 1% more rho is rejected."""
    ckpt, _ = plant
    ck = load(ckpt)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi, time="discrete")
    settings = dataclasses.replace(SETTINGS, roa=dataclasses.replace(SETTINGS.roa, max_bisections=2))
    cert = certify_loop(cl, settings=settings, checkpoint={"path": str(ckpt), "sha256": ck.meta["sha256"]})
    path = tmp_path / "discrete.json"
    cert.save(path)
    assert _claims(path)["decrease"]["method"] == check_shell.SHELL_RATIO
    rep = _check(path)
    assert rep.status == "valid", rep.text()
    assert "(shell proof)" in rep.text()
    edit_json(path, lambda d: d["figures"][Name.RHO].update(value=d["figures"][Name.RHO]["value"] * 1.01))
    why = _invalid(path, "shell proof")
    assert "root box" in why or "the stack of shells ends at" in why  # (one shell, or a stack's outermost)


def _sorted_boxes(lo: np.ndarray, hi: np.ndarray, rule: np.ndarray) -> np.ndarray:
    rows = np.concatenate([lo, hi, rule[:, None].astype(np.float64)], 1)
    return rows[np.lexsort(rows.T[::-1])]


@pytest.mark.slow
def test_the_stored_tree_decodes_to_the_searched_boxes(cert_file):
    """The ZTree written by the shell and face searches, decoded by the checker (tree_leaves with the
    cuts), gives exactly the tree boxes and rules the searches closed, and they tile the root box."""
    ck = load(json.loads(cert_file.read_text())["identity"]["checkpoint"]["path"])
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    prop = Decrease(cl)
    lo, hi = (v.to(torch.float64).reshape(-1) for v in ck.system.box)
    r_shell = prove_shell(prop, 0.3, 0.02, ShellSettings(max_boxes=20000, time_limit=20, batch_size=64), record=True)
    # (the centred face bound closes this face in one box at lower levels: the first level whose proof splits)
    faces = (prove_face(cl, quadratic_form(cl), lo, hi, 2, float(hi[2]), rho, FaceSettings(time_limit=10, batch_size=4),
                        record=True) for rho in (0.3, 0.6, 0.9, 0.95))
    r_face = next(r for r in faces if r.status == "verified" and r.z_tree is not None and r.z_tree[3].size >= 2)
    for r in (r_shell, r_face):
        assert r.status == "verified" and r.z_tree is not None
        root_lo, root_hi, codes, cuts = r.z_tree
        leaves = list(check.tree_leaves(np.stack([root_lo, root_hi]), codes, cuts))
        dlo, dhi, drule = (np.concatenate([lv[k] for lv in leaves]) for k in range(3))
        assert dlo.shape[0] >= 3 and cuts.size == dlo.shape[0] - 1
        slo, shi, srule = (t.numpy() for t in r.z_leaves)
        assert np.array_equal(_sorted_boxes(dlo, dhi, drule), _sorted_boxes(slo, shi, srule))
        assert check.tiling_error(dlo, dhi, root_lo, root_hi) is None


def _checker_loop_of(ck, time: str) -> check.Loop:
    s = ck.system
    loop = check.Loop(s, check.network(ck.V, "V"), check.network(ck.pi, "pi"), ck.xi.numpy(),
                      (s.u_low.double().numpy(), s.u_high.double().numpy()))
    loop.time, loop.dt = time, float(s.dt)
    return loop


def _sampled_boxes(gen, sp: ShellProblem, prop: Decrease, r1: float, count: int, per_box: int, radius: tuple,
                   log_width: tuple) -> tuple:
    """z-boxes centred at radius (a fraction in ``radius``) x sqrt(r1) in random directions, of half-widths
    10^U(log_width) x sqrt(r1) x U(0.3, 1) per side; (lo, hi, z samples, x samples, V, decrease) with
    the samples' values shaped (count, per_box)."""
    n, R = sp.W.shape[0], np.sqrt(r1)
    u = gen.normal(size=(count, n))
    c = u / np.linalg.norm(u, axis=1, keepdims=True) * R * gen.uniform(*radius, size=(count, 1))
    w = R * 10.0 ** gen.uniform(*log_width, size=(count, 1)) * gen.uniform(0.3, 1.0, size=(count, n))
    lo, hi = c - w, c + w
    z = lo[:, None, :] + (hi - lo)[:, None, :] * gen.uniform(size=(count, per_box, n))
    x = torch.tensor(z.reshape(-1, n) @ sp.W.T)
    v, g = (t.numpy().reshape(count, -1) for t in prop.evaluate(x))
    return lo, hi, z, x, v, g


@pytest.mark.slow
@pytest.mark.parametrize("name,time", [("pvtol", "continuous"), ("car", "continuous"), ("pvtol", "discrete")])
def test_checker_shell_bound_encloses_the_true_decrease(name, time):
    """The checker's own bound of the decrease over random z-boxes (of 0.02 to 0.5 of sqrt(r1) per
    side, near and across the box's faces) is at least the float64 decrease at every sampled state
    of the box in B and in the shell; and it proves some boxes (the test is not vacuous)."""
    ck = committed(f"{name}_lqr")
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi, time=time)
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    loop = _checker_loop_of(ck, time)
    blo, bhi = (b.double().numpy().reshape(-1) for b in ck.system.box)
    rho, rho0 = 0.15, 0.01
    sc = check_shell.ShellCheck(loop, loop.V.S, sp.W, rho, rho0, 0.0, blo, bhi)
    assert sc.why is None
    models = (None, 0, 1, 2)
    if time == "continuous":  # the cubic curvature bound (certify.search.cubic) for the checker's shell: the model (iv)
        cb = sp.use_cubic(sc.r1)
        assert cb is not None
        assert sc.use_cubic(cb.d, cb.s1, cb.G, cb.lam, cb.t) is None
        models += (3,)
    gen = np.random.default_rng(3)
    n = blo.size
    lo, hi, z, x, v, g = _sampled_boxes(gen, sp, prop, sc.r1, 96, 3000, (0.3, 1.0), (-1.7, -0.3))
    xs = x.numpy().reshape(96, -1, n)
    keep = ((xs >= blo) & (xs <= bhi)).all(-1) & (v >= rho0) & (v <= rho)
    worst = np.where(keep, g, -np.inf).max(-1)
    assert keep.any(-1).sum() > 40
    for only in models:  # the best of the models, and each model alone
        ub = sc.decrease_upper(lo, hi, only)
        assert np.all(ub >= worst), (only, ub[ub < worst], worst[ub < worst])
        assert np.isfinite(ub).sum() >= 10, only
    assert (sc.decrease_upper(lo, hi) < 0).sum() >= 5
    # the second-order model's enclosure itself: p(z) = W^T S r(W z) (discrete: W^T A_d^T S r_d) in
    # c0 + L (z - z_2) +- e at every sampled state
    X = Iv(lo, hi).linear(sp.W).intersect(Iv(blo, bhi))
    xc = np.clip(0.5 * X.lo + 0.5 * X.hi, X.lo, X.hi)
    parts = sc.taylor_parts(X, xc, lo, hi)
    assert sum(k.size for k, _ in parts) >= 10
    Km = 0.5 * sc.K.lo + 0.5 * sc.K.hi
    Ad = sc.Ad if time == "discrete" else sc.A
    with torch.no_grad():
        f = cl.f64(x).numpy().reshape(96, -1, n)
    r = (xs + float(ck.system.dt) * f - xs @ Ad.T) if time == "discrete" else (f - xs @ Ad.T)
    p = r @ Km.T
    if time == "continuous":  # the model (iv)'s enclosure: p3 = W^T S r3(W z), r3 = r - H0[x, x] / 2
        H0 = 0.5 * sc.cubic[1].lo + 0.5 * sc.cubic[1].hi
        p3 = (r - 0.5 * np.einsum("kij,bsi,bsj->bsk", H0, z, z)) @ Km.T
        parts = parts + [(k, (L3, c3, e3, z2, None)) for k, (_, _, _, z2, (L3, c3, e3)) in parts]
        pk = [p] * (len(parts) // 2) + [p3] * (len(parts) // 2)
    else:
        pk = [p] * len(parts)
    for (k, (L, c0, e, z2, _)), p in zip(parts, pk):
        dz = z[k] - z2[:, None, :]
        Lc = 0.5 * L.lo + 0.5 * L.hi
        pred = (0.5 * c0.lo + 0.5 * c0.hi)[:, None, :] + np.einsum("bij,bsj->bsi", Lc, dz)
        tol = (0.5 * (c0.hi - c0.lo))[:, None, :] + np.einsum("bij,bsj->bsi", 0.5 * (L.hi - L.lo), np.abs(dz)) + e[:, None, :]
        err = np.abs(p[k] - pred) - tol - 1e-9 * (np.abs(p[k]) + np.abs(pred) + 1e-12)
        assert np.all(np.where(keep[k][..., None], err, -1.0) <= 0)


def test_checker_face_bound_encloses_the_true_flow():
    """The checker's bound of s f_d over random z-boxes of a PVTOL face slice is at least the flow at
    every sampled state of the face in B."""
    ck = committed("pvtol_lqr")
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    loop = _checker_loop_of(ck, "continuous")
    lo, hi = (b.double().reshape(-1) for b in ck.system.box)
    d, b, rho = 5, float(lo[5]), 0.3
    fp = FaceProblem(cl, quadratic_form(cl), lo, hi, d, b, rho)
    fc = check_shell.FaceCheck(loop, loop.V.S, fp.x0, fp.E, d, b, False, rho, lo.numpy(), hi.numpy())
    assert fc.why is None and not fc.empty
    gen = np.random.default_rng(4)
    m = fp.E.shape[1]
    c = gen.uniform(-fc.R, fc.R, size=(96, m))
    w = fc.R * 10.0 ** gen.uniform(-1.5, -0.3, size=(96, m))
    zlo, zhi = c - w, c + w
    ub = fc.flow_upper(zlo, zhi)
    z = zlo[:, None, :] + (zhi - zlo)[:, None, :] * gen.uniform(size=(96, 2000, m))
    x = torch.tensor(fp.x0 + z.reshape(-1, m) @ fp.E.T)
    x[:, d] = b
    with torch.no_grad():
        flow = (-cl.f64(x)[:, d]).numpy().reshape(96, -1)
    xs = x.numpy().reshape(96, -1, lo.numel())
    keep = ((xs >= lo.numpy()) & (xs <= hi.numpy())).all(-1)
    worst = np.where(keep, flow, -np.inf).max(-1)
    assert keep.any(-1).sum() > 20
    assert np.all(ub >= worst)


# ---- the saturation rule (certify.check.claims.sat) ------------------------------------------------------------
#: the pendulum's LQR gain with its output clamped to +-U_SAT (the plant's own bound is 50): the
#: torque saturates inside the shell {rho / 2 <= V <= rho} at RHO_SAT (2 x the level where |v| reaches U_SAT)
U_SAT = 6.0


def _sat_pendulum(u_sat: float = U_SAT):
    from train.nets import LinearPolicy

    s = systems.get("pendulum")
    xi = s.params.nominal
    pi0, V = lqr.controller(s, xi, design_xi=xi)
    pi = LinearPolicy(pi0.K, pi0.u_trim, torch.tensor([-u_sat]), torch.tensor([u_sat]))
    K, S = pi0.K.double().numpy(), V.P.double().numpy()
    rho = (2.0 * u_sat) ** 2 / float((K @ np.linalg.solve(S, K.T))[0, 0])  # |v| <= 2 u_sat on {V <= rho}
    return s, xi, V, pi, rho


def _sat_checker_loop(s, xi, V, pi) -> check.Loop:
    return check.Loop(s, check.network(V, "V"), check.network(pi, "pi"), xi.numpy(),
                      (s.u_low.double().numpy(), s.u_high.double().numpy()))


@pytest.fixture(scope="module")
def sat_proof():
    """(arrays, rho, rho0, s, xi, V, pi) of a recorded shell proof of the saturating pendulum."""
    torch.set_num_threads(1)
    s, xi, V, pi, rho = _sat_pendulum()
    prop = Decrease(closed_loop(V, pi, s, xi))
    r = prove_shell(prop, rho, 0.5 * rho, ShellSettings(time_limit=20, max_boxes=20000, split=True), record=True)
    assert r.status == "verified" and r.z_tree is not None
    lo, hi, codes, cuts = r.z_tree
    arrays = {"decrease.W": r.W, "decrease.root": np.stack([lo, hi]), "decrease.tree": codes, "decrease.cuts": cuts}
    return arrays, rho, 0.5 * rho, s, xi, V, pi


def _check_sat(sat_proof, loop: check.Loop, rules: dict | None = None, arrays: dict | None = None):
    arr, rho, rho0, s, _, V, _ = sat_proof
    rep = check.Report()
    blo, bhi = (b.double().numpy().reshape(-1) for b in s.box)
    ok = check_shell.check_shell_decrease(rep, "decrease", loop, check.network(V, "V").S, arr if arrays is None else arrays,
                                          {"rules": dict(check_shell.SHELL_RULES) if rules is None else rules},
                                          rho, rho0, 0.0, blo, bhi)
    return ok, rep


def test_a_saturating_clamp_affine_loop_checks_valid_by_the_saturation_rule(sat_proof):
    """The shell proof of the pendulum whose LQR torque saturates closes leaves by rule 4; the
    checker re-proves every one (its own split, from the checkpoint's pi): valid."""
    arrays = sat_proof[0]
    assert len(_leaf_codes(arrays, "decrease", check_shell.SHELL_RULES["saturation"])) >= 3
    ok, rep = _check_sat(sat_proof, _sat_checker_loop(*sat_proof[3:]))
    assert ok and rep.status == "valid", rep.text()


def test_a_changed_policy_limit_fails_the_saturation_leaves(sat_proof):
    """The checkpoint's pi with its limit lowered to +-0.5 (too little torque to hold the pendulum
    up on the shell): the checker's split, re-derived from that pi, fails the rule-4 leaves."""
    from train.nets import LinearPolicy

    s, xi, V, pi = sat_proof[3:]
    weak = LinearPolicy(pi.K, pi.u_trim, torch.tensor([-0.5]), torch.tensor([0.5]))
    loop = _sat_checker_loop(s, xi, V, weak)
    ok, rep = _check_sat(sat_proof, loop)
    assert not ok and rep.status == "invalid"
    assert "not closed by its rule 'saturation'" in rep.failure or "not closed by its rule 'proven'" in rep.failure
    # the rule-4 leaves themselves: most fail by the tampered loop's split (on a few the torque that
    # is left still suffices), all pass by the true one
    arrays, rho, rho0 = sat_proof[:3]
    blo, bhi = (b.double().numpy().reshape(-1) for b in s.box)
    code = check_shell.SHELL_RULES["saturation"]
    leaves = list(check.tree_leaves(arrays["decrease.root"], arrays["decrease.tree"], arrays["decrease.cuts"]))
    dlo, dhi, drule = (np.concatenate([lv[k] for lv in leaves]) for k in range(3))
    sel = drule == code
    Z = Iv(dlo[sel], dhi[sel])
    for lp, want in ((loop, False), (_sat_checker_loop(*sat_proof[3:]), True)):
        sc = check_shell.ShellCheck(lp, lp.V.S, arrays["decrease.W"], rho, rho0, 0.0, blo, bhi)
        got = check.by_parts(check_shell._family(sc.judge, check_shell.SHELL_RULES, code), Z, check_shell.DEPTH)
        assert (got.all() if want else (~got).sum() >= got.size // 2), (want, got)


def test_a_leaf_relabelled_saturation_on_a_non_clamp_policy_is_rejected(sat_proof):
    """Rule 4 on a pi the checker cannot read as clamp(affine) (the same function, its structure
    hidden), and in discrete time: the split does not apply, so every rule-4 leaf fails."""
    loop = _sat_checker_loop(*sat_proof[3:])
    lin = loop.pi

    def hidden(x, bounds=None):
        return lin(x, bounds)

    hidden.affine = lin.affine
    loop.pi = hidden
    ok, rep = _check_sat(sat_proof, loop)
    assert not ok and "not closed by its rule 'saturation'" in rep.failure, rep.text()
    assert "pi = clamp(A x + b)" in check_shell.ShellCheck(loop, loop.V.S, sat_proof[0]["decrease.W"], sat_proof[1],
                                                           sat_proof[2], 0.0, np.full(2, -9.0), np.full(2, 9.0)).split.why
    disc = _sat_checker_loop(*sat_proof[3:])
    disc.time, disc.dt = "discrete", 0.01
    assert "continuous time only" in check_sat.SatSplit(disc).why


@pytest.mark.slow
def test_old_rule_tables_are_accepted_and_a_changed_code_is_not(sat_proof, cert_file, tmp_path):
    """A proof written before rule 4 (its table names codes 0-3) checks valid; a table whose code
    for a name differs from the checker's is rejected; the certificate's own table is accepted."""
    old = {k: v for k, v in check_shell.SHELL_RULES.items() if k != "saturation"}
    assert check_shell._rules_error(old, check_shell.SHELL_RULES) is None
    assert check_shell._rules_error({**old, "saturation": 5}, check_shell.SHELL_RULES) is not None
    assert check_shell._rules_error({**old, "proven": 4}, check_shell.SHELL_RULES) is not None
    path = _copy(cert_file, tmp_path)
    edit_json(path, lambda d: d["details"]["proof"]["claims"]["decrease"].update(rules=old))
    rep = _check(path)
    assert rep.status == "valid", rep.text()
    edit_json(path, lambda d: d["details"]["proof"]["claims"]["decrease"].update(rules={**old, "proven": 3}))
    _invalid(path, "rule codes")


def test_checker_saturation_bound_encloses_the_true_decrease(sat_proof, monkeypatch):
    """Random small z-boxes around saturated states of the pendulum's shell: the checker's rule-4 bound
    is >= the float64 decrease at every sampled state of the box in B and in the shell; it proves
    some boxes; and with d dropped (G d = 0) it falls below the true decrease somewhere (caught)."""
    arrays, rho, rho0, s, xi, V, pi = sat_proof
    loop = _sat_checker_loop(s, xi, V, pi)
    W = arrays["decrease.W"]
    blo, bhi = (b.double().numpy().reshape(-1) for b in s.box)
    sc = check_shell.ShellCheck(loop, loop.V.S, W, rho, rho0, 0.0, blo, bhi)
    assert sc.why is None and sc.split.why is None
    prop = Decrease(closed_loop(V, pi, s, xi))
    gen = np.random.default_rng(7)
    R = np.sqrt(sc.r1)
    ang = gen.uniform(0, 2 * np.pi, 4000)
    z0 = np.stack([np.cos(ang), np.sin(ang)], -1) * R * gen.uniform(0.72, 1.0, (4000, 1))
    v0 = (z0 @ W.T) @ (-pi.K.double().numpy().T)
    z0 = z0[np.abs(v0[:, 0]) > U_SAT][:48]
    assert z0.shape[0] >= 20
    w = R * 10.0 ** gen.uniform(-2.5, -1.5, size=(z0.shape[0], 1))
    lo, hi = z0 - w, z0 + w
    z = lo[:, None, :] + (hi - lo)[:, None, :] * gen.uniform(size=(z0.shape[0], 2000, 2))
    x = torch.tensor(z.reshape(-1, 2) @ W.T)
    v, g = (t.numpy().reshape(z0.shape[0], -1) for t in prop.evaluate(x))
    keep = (v >= rho0) & (v <= rho)
    worst = np.where(keep, g, -np.inf).max(-1)
    assert keep.any(-1).sum() >= 15
    ub = sc.saturation_upper(lo, hi)
    assert np.all(ub >= worst), (ub[ub < worst], worst[ub < worst])
    assert (ub < 0).sum() >= 5
    real = check_sat.SatSplit.correction

    def dropped(self, X, Vr):
        Gd, d = real(self, X, Vr)
        return Iv(np.zeros_like(Gd.lo)), Iv(np.zeros_like(d.lo))

    monkeypatch.setattr(check_sat.SatSplit, "correction", dropped)
    assert np.any(sc.saturation_upper(lo, hi) < worst)


def test_the_checkers_interval_dot_encloses_exact_products():
    """certify.kernels.arith.dot (the checker's K H products): every exact sum_k x_k a_mk (Fractions) of
    sampled x in X, a in A lies in it, at ordinary, tiny (subnormal partial products) and huge
    magnitudes; for a nearly point A (as K is) it is as tight as the elementwise broadcast it replaced;
    an infinite bound gives the whole line, never a NaN."""
    from fractions import Fraction

    from certify.kernels.arith import Iv, dot

    rng = np.random.default_rng(0)
    for scale, arel in ((1.0, 1e-3), (1e-300, 1e-3), (1e150, 1e-3), (1.0, 1e-15)):
        Xm = rng.normal(size=(12, 9)) * scale
        Xr = np.abs(rng.normal(size=(12, 9))) * scale * 1e-2
        Am = rng.normal(size=(5, 9))
        Ar = np.abs(Am) * arel
        X, A = Iv(Xm - Xr, Xm + Xr), Iv(Am - Ar, Am + Ar)
        R = dot(X, A)
        assert R.lo.shape == (12, 5) and np.isfinite(R.lo).all() and np.isfinite(R.hi).all()
        for _ in range(6):
            x = X.lo + (X.hi - X.lo) * rng.uniform(size=X.lo.shape)
            a = A.lo + (A.hi - A.lo) * rng.uniform(size=A.lo.shape)
            for b in range(12):
                for m in range(5):
                    exact = sum(Fraction(float(x[b, k])) * Fraction(float(a[m, k])) for k in range(9))
                    assert Fraction(float(R.lo[b, m])) <= exact <= Fraction(float(R.hi[b, m]))
        if arel < 1e-12:
            old = (X[:, None, :] * A[None]).sum(-1)
            assert (R.hi - R.lo <= (old.hi - old.lo) * (1 + 1e-6) + 1e-300).all()
    Xm[0, 3] = np.inf
    R = dot(Iv(Xm - Xr, Xm + Xr), Iv(Am - Ar, Am + Ar))
    assert (R.lo[0] == -np.inf).all() and (R.hi[0] == np.inf).all() and not np.isnan(R.lo).any()


def _reptile_uav():
    """(the search's loop, the checker's loop, the shell problem) of the committed Reptile-adapted UAV
    (a 32-unit tanh pi) with V from pi's linearisation (certify.search.lyapunov)."""
    from certify.search.lyapunov import linearised_P

    ck = committed("uav_reptile")
    V = QuadraticV(torch.as_tensor(linearised_P(closed_loop(ck.V, ck.pi, ck.system, ck.xi), *lqr.weights(ck.system))))
    ck = dataclasses.replace(ck, V=V)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    return ck, cl, _checker_loop_of(ck, "continuous"), ShellProblem(Decrease(cl))


@pytest.mark.slow
def test_checker_bound_with_a_tanh_network_pi_encloses_the_true_decrease_and_its_node_ranges_hold():
    """With a network pi the checker's decrease bound is >= the sampled decrease on random boxes across
    the shell's outer sphere and proves some; its pi node ranges (over the box's states in the ball,
    joined with the value at z_2) hold on sampled segments [z_2, z]; without the value at z_2 they do
    not (so the join is what makes them sound)."""
    ck, cl, loop, sp = _reptile_uav()
    blo, bhi = (b.double().numpy().reshape(-1) for b in ck.system.box)
    rho, rho0 = 0.0015, 0.0012
    sc = check_shell.ShellCheck(loop, loop.V.S, sp.W, rho, rho0, 0.0, blo, bhi)
    assert sc.why is None
    gen = np.random.default_rng(7)
    lo, hi, z, x, v, g = _sampled_boxes(gen, sp, Decrease(cl), sc.r1, 32, 1500, (0.9, 1.1), (-1.3, -0.5))
    keep = (v >= rho0) & (v <= rho)
    worst = np.where(keep, g, -np.inf).max(-1)
    ub = sc.decrease_upper(lo, hi)
    assert keep.any(-1).sum() >= 20 and np.all(ub >= worst) and (ub < 0).sum() >= 3
    # the node ranges on the segments [z_2, z], z in the box and the ball
    z2 = lo + (hi - lo) * gen.uniform(size=lo.shape)
    a, b, _ = loop.pi.affine

    def misses(L: np.ndarray, U: np.ndarray) -> int:
        t = gen.uniform(size=(32, 1500, 1))
        inball = (z * z).sum(-1, keepdims=True) <= sc.r1
        xi = (z2[:, None, :] + t * (z - z2[:, None, :])) @ sp.W.T
        val = xi @ a.T + b
        out = ((val < L[:, None, :]) | (val > U[:, None, :])) & inball
        return int(out.any(-1).sum())

    xmag = np.abs(Iv(lo, hi).linear(sp.W).mag())
    assert misses(*sc._bounds(lo, hi, xmag, None, z2)) == 0
    assert misses(*sc._bounds(lo, hi, xmag, None, np.zeros_like(z2))) > 0


@pytest.mark.slow
def test_the_checker_replays_the_third_order_model_on_a_thin_shell_of_the_reptile_uav(monkeypatch):
    """The search's model (v) (certify.search.shell ``third``) proves the Reptile UAV's shell [0.0015, 0.0017] in a
    few boxes; the checker's own model (v) (certify.check.claims.shell._third_order, its numpy order-3 jets)
    closes every leaf of that partition; without it the checker closes none of the large ones; the same
    leaves claimed for a shell reaching 0.004 (the search leaves [0.002, 0.0022] open) are not closed."""
    ck, cl, loop, sp = _reptile_uav()
    blo, bhi = (b.double().numpy().reshape(-1) for b in ck.system.box)
    rho0, rho = 0.0015, 0.0017
    prop = Decrease(cl)
    sp3 = ShellProblem(prop, third=True)
    r = prove_shell(prop, rho, rho0, ShellSettings(third=True, time_limit=60, fallback=False), record=True, problem=sp3)
    assert r.status == "verified" and r.n_boxes <= 8
    lo, hi, rule = (t.numpy() for t in r.z_leaves)

    def closed(rho_claim: float) -> np.ndarray:
        sc = check_shell.ShellCheck(loop, loop.V.S, sp3.W, rho_claim, rho0, 0.0, blo, bhi)
        cb = r.cubic
        assert sc.why is None
        if rho_claim == rho:  # (the cubic bound's ball holds only the claimed shell)
            assert sc.use_cubic(cb.d, cb.s1, cb.G, cb.lam, cb.t) is None
        return sc.judge(Iv(lo, hi), rule)

    assert closed(rho).all()
    assert not closed(0.004).any()
    monkeypatch.setattr(check_shell.ShellCheck, "_third_order", lambda self, *a: [])
    big = (hi - lo).max(-1) > 0.5 * (r.r1 ** 0.5)
    assert big.any() and not closed(rho)[big].any()
