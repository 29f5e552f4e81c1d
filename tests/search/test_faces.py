"""The face proof on the ellipsoid slice (certify.search.faces): every box's bounds (V from below, s f_d
from above) hold at dense samples of the box's states (PVTOL, car and UAV LQR loops), a mean-value
form with its offset term dropped is caught by that comparison, a level at which the flow leaves
the box inside the ellipsoid is never proven (and its witness is real), a PVTOL level is proven
and faces_hold uses the proof and says so."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import certify.search.faces as faces
import systems
from certify.search.bab import BaBSettings
from certify.bounds.closedloop import ClosedLoop
from certify.search.faces import FaceProblem, FaceSettings, prove_face
from certify.bounds.intervals import DTYPE, Interval
from certify.bounds.jets import Jet
from certify.search.shell import ShellProblem
from certify.bounds.quadratic import quadratic_above_on_hyperplane, quadratic_form
from certify.search.roa import faces_hold
from train import lqr

PLANTS = ("pvtol", "car", "uav")


def _loop(name: str, pi=None) -> ClosedLoop:
    s = systems.get(name)
    xi = s.params.nominal
    pi0, V0 = lqr.controller(s, xi)
    return ClosedLoop(s, V0, pi0 if pi is None else pi, xi)


def _open_faces(cl: ClosedLoop, rho: float):
    """The faces x_d = b whose slice {V <= rho} is not empty in closed form."""
    Q = quadratic_form(cl)
    lo, hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    return [(d, b) for d in range(cl.n_x) for b in (float(lo[d]), float(hi[d]))
            if not quadratic_above_on_hyperplane(Q.S, d, b, rho, Q.err)]


def _reach_level(cl: ClosedLoop, factor: float) -> float:
    """factor x the smallest level whose ellipsoid touches a face of the box."""
    Q = quadratic_form(cl)
    Sinv = np.linalg.inv(0.5 * (Q.S + Q.S.T))
    hi = cl.box.hi.reshape(-1).numpy()
    return factor * float(min(hi[i] ** 2 / Sinv[i, i] for i in range(cl.n_x)))


def _slice_states(fp: FaceProblem, n: int, gen: torch.Generator) -> torch.Tensor:
    """States x0 + E z of the face with |z| <= R (uniform in the ball), kept in the box."""
    m = fp.n - 1
    u = torch.randn(n, m, generator=gen, dtype=DTYPE)
    z = u / u.norm(dim=-1, keepdim=True) * fp.R * torch.rand(n, 1, generator=gen, dtype=DTYPE) ** (1.0 / m)
    x = fp.embed(z)
    return x[((x >= fp.lo) & (x <= fp.hi)).all(-1)]


def _gaps(cl: ClosedLoop, rho: float, n_boxes: int = 60, per_box: int = 200, seed: int = 0) -> tuple[float, float, int]:
    """(max of s f_d - bound, max of V_lower - V, samples) over random z-boxes of every open face."""
    gen = torch.Generator().manual_seed(seed)
    Q = quadratic_form(cl)
    lo, hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    worst_f, worst_v, count = -np.inf, -np.inf, 0
    for d, b in _open_faces(cl, rho):
        fp = FaceProblem(cl, Q, lo, hi, d, b, rho)
        m = cl.n_x - 1
        c = (2 * torch.rand(n_boxes, m, generator=gen, dtype=DTYPE) - 1) * fp.R * 0.7
        w = fp.R * (0.02 + 0.5 * torch.rand(n_boxes, m, generator=gen, dtype=DTYPE))
        Z, empty = ShellProblem.contract(fp.rows, Interval(c - w / 2, c + w / 2), 2)
        Z = Interval(Z.lo[~empty], Z.hi[~empty])
        if Z.shape[0] == 0:
            continue
        ub, _ = fp.flow_upper(Z)
        vl = fp.v_lower(Z)
        t = torch.rand(Z.shape[0], per_box, m, generator=gen, dtype=DTYPE)
        z = Z.lo.unsqueeze(1) + (Z.hi - Z.lo).unsqueeze(1) * t
        x = fp.embed(z.reshape(-1, m)).reshape(Z.shape[0], per_box, -1)
        inside = ((x >= lo) & (x <= hi)).all(-1)
        assert torch.equal(x[..., d], torch.full_like(x[..., d], b))  # on the face exactly
        with torch.no_grad():
            fd = fp.sign * cl.f64(x.reshape(-1, cl.n_x))[:, d].reshape(Z.shape[0], per_box)
            v = cl.V64(x.reshape(-1, cl.n_x)).reshape(Z.shape[0], per_box)
        gap_f = torch.where(inside, fd - ub.unsqueeze(-1), torch.full_like(fd, -np.inf))
        worst_f = max(worst_f, float(gap_f.max()))
        worst_v = max(worst_v, float((vl.unsqueeze(-1) - v).max()))
        count += int(inside.sum())
    return worst_f, worst_v, count


@pytest.mark.parametrize("name", PLANTS)
def test_box_bounds_enclose_sampled_flow_and_V(name):
    torch.manual_seed(0)
    cl = _loop(name)
    worst_f, worst_v, count = _gaps(cl, _reach_level(cl, 3.0))
    assert count > 1000
    assert worst_f <= 0.0, f"s f_d above its bound by {worst_f}"
    assert worst_v <= 1e-12, f"V below its lower bound by {worst_v}"


def test_dropping_the_remainder_is_caught(monkeypatch):
    """The comparison above is sharp enough to see a mean-value form without its J E (z - z_c),
    the plain interval extension left out (f taken constant on each box), for the plain form about the
    x-box's centre and for the centred form about c = x0 + E z_c."""
    cl = _loop("pvtol")

    def wrong(self, X, Z):
        xc = X.mid
        J = self.cl.f(Jet.seed(X, 1)).grad[..., self.d, :] * self.sign
        Fc = self.cl.f(Interval.point(xc))[..., self.d] * self.sign
        JE = J.matmul(self.Et)
        return Fc.hi, torch.maximum(JE.lo.abs(), JE.hi.abs()) * (Z.hi - Z.lo)

    def wrong_centred(self, X, Z):
        C = Interval.point(Z.mid).linear(self.Et, self.x0t)
        Fc = self.cl.f(C)[..., self.d] * self.sign
        return Fc.hi, (Z.hi - Z.lo).clone()

    def no_interval(self, Z):
        X = self.x_box(Z)
        return self._mean_value(X, Z)

    monkeypatch.setattr(FaceProblem, "flow_upper", no_interval)
    for form in (wrong, wrong_centred):
        monkeypatch.setattr(FaceProblem, "_mean_value", form)
        worst_f, _, _ = _gaps(cl, _reach_level(cl, 3.0))
        assert worst_f > 0.0


def test_outflow_inside_the_ellipsoid_is_never_proven():
    """At a level whose slice holds a sampled state with outward flow, the proof is not verified;
    a falsified result's witness is a face state with V <= rho and s f_d >= 0."""
    cl = _loop("pvtol")
    Q = quadratic_form(cl)
    lo, hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    gen = torch.Generator().manual_seed(3)
    rho_big = _reach_level(cl, 40.0)
    tried = 0
    for d, b in _open_faces(cl, rho_big):
        fp = FaceProblem(cl, Q, lo, hi, d, b, rho_big)
        x = _slice_states(fp, 20000, gen)
        with torch.no_grad():
            out = fp.sign * cl.f64(x)[:, d] > 0
            v = cl.V64(x)
        if not bool(out.any()):
            continue
        rho = float(v[out].min()) * 1.000001  # a level whose slice holds an outflow state
        r = prove_face(cl, Q, lo, hi, d, b, rho, FaceSettings(time_limit=5.0, max_boxes=50_000))
        tried += 1
        assert r.status != "verified"
        if r.status == "falsified":
            xw = r.counterexample.unsqueeze(0)
            assert float(xw[0, d]) == b and bool(((xw >= lo) & (xw <= hi)).all())
            assert float(cl.V64(xw)[0]) <= rho and float(fp.sign * cl.f64(xw)[0, d]) >= 0
        bnd = faces_hold(cl, cl.box, rho, BaBSettings(time_limit=5.0, max_boxes=50_000))
        assert bnd.status != "verified"
        if bnd.witness is not None:
            xw = torch.tensor([bnd.witness.x], dtype=DTYPE)
            assert bnd.witness.V <= rho and bool(((xw >= lo) & (xw <= hi)).all())
    assert tried > 0


def test_a_pvtol_level_is_proven_and_used_by_faces_hold():
    cl = _loop("pvtol")
    Q = quadratic_form(cl)
    lo, hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    rho = _reach_level(cl, 3.0)
    open_ = _open_faces(cl, rho)
    assert open_  # some face's slice is not empty: the proof has work to do
    for d, b in open_:
        r = prove_face(cl, Q, lo, hi, d, b, rho, FaceSettings(time_limit=20.0), record=True)
        assert r.status == "verified" and r.method == faces.METHOD
        if r.z_leaves is not None:
            assert set(r.z_leaves[2].tolist()) <= set(faces.FACE_RULES.values())
        # the proven slice's sampled states flow inward
        fp = FaceProblem(cl, Q, lo, hi, d, b, rho)
        x = _slice_states(fp, 5000, torch.Generator().manual_seed(1))
        with torch.no_grad():
            keep = cl.V64(x) <= rho
            assert bool((fp.sign * cl.f64(x[keep])[:, d] < 0).all())
    bnd = faces_hold(cl, cl.box, rho, BaBSettings(time_limit=20.0))
    assert bnd.status == "verified"
    assert len(bnd.proofs) == len(open_) and all(r.method == faces.METHOD for _, _, r in bnd.proofs)
