"""python -m certify.check: replay a certificate's stored proof without the search code.

Example:
  python -m certify.check cert.json [--ckpt adapted.pt]
Reads the certificate, its proof file (``details.proof``: the ``.proof.npz`` beside it, sha256
checked) and the checkpoint (``--ckpt`` or the recorded path; refused when its sha256 is not the
certificate's), then re-checks, with its own float64 interval arithmetic (:mod:`certify.check_arith`,
outward rounding, plus the mean-value rule), every claim the certificate marks verified. Stored
partitions are bisection trees (:func:`tree_leaves`): the checker rebuilds their leaves, which tile
the tree's box by construction, requires that box to be the claim's, and re-bounds every leaf:

1. the LMI step: A = Df_cl(0) enclosed again, gamma = -lambda_max(A_z^T P + P A_z) (discrete:
   -lambda_max(A_d^T P A_d - P), A_d = I + dt A_z) and the Taylor remainder's Hessian bound
   recomputed, decay > 0 on E = {x^T P x <= c} inside the box, the ultimate set no larger than
   claimed, the stored decay margin no larger than recomputed (to 1e-4 gamma);
2. roa.rho0: on each leaf x^T P x < c (inside E) or V > rho0, or closed forms for a quadratic V;
3. the faces at rho (continuous time, S = {x in box : V <= rho}): on each face's leaves V > rho or
   the flow points strictly into the box;
4. the decrease on {rho0 <= V <= rho}: on each leaf V > rho, V < rho0, or Vdot + kappa V < 0
   (discrete: V(x+) - (1 - kappa) V(x) < 0 and x+ strictly inside the box, :func:`discrete_decrease_bounds`);
5. the proven core (:func:`check_core`): its boxes tile a box inside the region's that holds E_c =
   {x^T P x <= c} (closed form), each 'outside' box misses E_c, on each other box the Jacobian's
   enclosure (or its first-order model, 'taylor') meets the matrix condition by the checker's own
   rules (:mod:`certify.check_core`; discrete time: :func:`certify.check_core.discrete_rate`), the
   ultimate level from the checker's |f(0)|; a core clipped to the box also needs its faces
   (:func:`check_core_faces`); rho0's inclusion is then checked in that ellipsoid;
6. Proposition 2 (:func:`check_margins`): the checker's own bound of each sup over every leaf of
   its tree is at most the figure, then the verdict and the coarse bound;
7. the z-partitions (:mod:`certify.check_shell`): the shell proof of the decrease (x = W z) and the
   faces proven on their ellipsoid slices (x = x0 + E z), their coordinates' accuracy recomputed
   from V's matrix, each leaf contracted to the box and re-proven in z by the checker's own rules.
Before the claims: the parameters they rest on are range-checked (:func:`claim_parameters`: time,
dt > 0, kappa >= 0 and in discrete time < 1, the region definition; the box holds 0, the input
bounds are the plant's, xi names exactly its parameters), and the checker's reading of V and pi is
compared with the checkpoint's modules at sample states (:func:`agree`; every parameter and buffer
accounted for, :func:`_accounted`). In discrete time it also proves E inside S
(:func:`ellipsoid_in_level`: a step from {V <= rho0} lands in the invariant E); a verified rho at or
above the certificate's own falsified upper level, or a stored counterexample inside the ring, is
invalid; a reach target must be a set proven in the same run.
It prints one line per claim and then ``valid``, or ``invalid`` with the first failing leaf and a
state in it. ``valid`` means that every figure the certificate marks verified was re-derived in this
run (:attr:`Report.rederived`); otherwise ``incomplete``, naming each figure it did not re-derive (a
figure it proves only more weakly, a claim without a stored proof, a claim or figure it has no rule
for). ``--accept-incomplete`` makes ``incomplete`` exit 0.
Exit status 0 valid, 1 invalid or incomplete, 2 bad input (one line on stderr).

The checker's modules (this one, :mod:`certify.check_arith`, :mod:`certify.check_core`,
:mod:`certify.check_shell`, :mod:`certify.float32`) import none
of the search modules (roa, bab, bounds, graph, ops, intervals, jets, core, ...); importing the
package ``certify`` still loads them (``certify/__init__.py``), but none of their code runs in a
check (tests/test_check.py: both). It uses systems/ for the plant's dynamics (through its own
interval backend), the checkpoint loader for the weights, and re-implements V and pi for the
network types of train.nets (another module type is refused, naming it).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import re
import sys
from dataclasses import dataclass, field
from time import perf_counter
from typing import Callable

import numpy as np

import systems
from adaptcert.plumbing import UsageError, add_common_arguments, make_parser, run_main, sha256
from certify.certificate import Certificate, Name, load_certificate, proof_path
from certify import check_core as cc
from certify import check_shell as cs
from certify import float32
from certify.check_arith import Iv, Jet, Kink, centred, mean_value
from certify.check_reach import check_reach
from certify.lyapunov import P_of_record

#: leaf rule codes of the proof file (details.proof.rules gives them too)
ABOVE, BELOW, PROVEN, LINEAR = 0, 1, 2, 3
#: the proven core's box rules (details.proof.claims.core.rules)
OUTSIDE, INTERVAL, TAYLOR = 0, 1, 2
CORE_RULE_TEXT = {OUTSIDE: "'outside': x^T P x > c on the box", INTERVAL: "'interval': the matrix condition on the "
                  "Jacobian's enclosure", TAYLOR: "'taylor': the matrix condition on the Jacobian's first-order model"}
RULE_TEXT = {ABOVE: "'above': level > rho", BELOW: "'below': level < rho0", PROVEN: "'proven': the claim's bound < 0",
             LINEAR: "'linear': closed by the search's linear relaxations; re-proven here by the checker's own rules, "
                     "bisecting the leaf where they need it"}
#: bisection depth the checker may use below a leaf closed by the linear relaxations
LINEAR_DEPTH = 10
#: bisection depth below a Proposition-2 leaf whose bound the checker's wider arithmetic puts above the figure
MARGIN_DEPTH = 6


def _by_parts(fn: Callable[[Iv], np.ndarray], X: Iv, depth: int) -> np.ndarray:
    """Whether each box of X (all of which failed ``fn`` whole) passes ``fn`` through its parts: bisected
    along its widest side, both halves passing, themselves or through their parts, down to ``depth``."""
    n = X.lo.shape[0]
    if depth == 0 or n == 0:
        return np.zeros(n, dtype=bool)
    lo, hi = X.lo, X.hi
    d = np.argmax(hi - lo, axis=-1)
    rows = np.arange(n)
    m = 0.5 * lo[rows, d] + 0.5 * hi[rows, d]
    if not ((lo[rows, d] < m) & (m < hi[rows, d])).all():
        return np.zeros(n, dtype=bool)
    left_hi, right_lo = hi.copy(), lo.copy()
    left_hi[rows, d] = m
    right_lo[rows, d] = m
    parts = Iv(np.concatenate([lo, right_lo]), np.concatenate([left_hi, hi]))
    ok = fn(parts)
    if not ok.all():
        bad = np.nonzero(~ok)[0]
        ok[bad] = _by_parts(fn, parts[bad], depth - 1)
    return ok[:n] & ok[n:]


def _any_rule(judge: Callable[[Iv, np.ndarray], np.ndarray], X: Iv, depth: int) -> np.ndarray:
    """Whether each box of X is closed by one of the checker's rules ('above', 'below', 'proven'),
    itself or, bisected (:func:`_by_parts`), through all its parts down to ``depth``."""

    def whole(Y: Iv) -> np.ndarray:
        ok = np.zeros(Y.lo.shape[0], dtype=bool)
        for r in (ABOVE, BELOW, PROVEN):
            if not ok.all():
                ok[~ok] = judge(Y[~ok], np.full(int((~ok).sum()), r))
        return ok

    ok = whole(X)
    if not ok.all():
        ok[~ok] = _by_parts(whole, X[~ok], depth)
    return ok


def _with_linear(judge: Callable[[Iv, np.ndarray], np.ndarray], rules: dict) -> Callable[[Iv, np.ndarray], np.ndarray]:
    """``judge`` with the 'linear' leaves re-proven by :func:`_any_rule` (the checker has no linear
    relaxations of its own: a leaf passes only if its own interval and mean-value rules close it)."""
    if rules is not RULE_TEXT:
        return judge

    def wrapped(X: Iv, rule: np.ndarray) -> np.ndarray:
        lin = rule == LINEAR
        if not lin.any():
            return judge(X, rule)
        ok = np.zeros(rule.shape, dtype=bool)
        if (~lin).any():
            ok[~lin] = judge(X[~lin], rule[~lin])
        ok[lin] = _any_rule(judge, X[lin], LINEAR_DEPTH)
        return ok

    return wrapped
#: relative slack on float64 eigenvalues and norms (rounding is of order n 2**-52)
SLACK = 1e-9


@dataclass
class Report:
    """The outcome: ``status`` valid | invalid | incomplete, one line per claim, the first failure."""

    status: str = "valid"
    lines: list[str] = field(default_factory=list)
    failure: str | None = None
    unchecked: list[str] = field(default_factory=list)
    wall_time: float = 0.0
    #: every verified figure the checker re-derived in this run, with the value it holds it to
    rederived: dict = field(default_factory=dict)

    def fail(self, claim: str, why: str) -> None:
        if self.failure is None:
            self.status, self.failure = "invalid", f"{claim}: {why}"
        self.lines.append(f"FAILED   {claim}: {why}")

    def ok(self, claim: str, how: str) -> None:
        self.lines.append(f"checked  {claim}: {how}")

    def text(self) -> str:
        out = list(self.lines)
        out += [f"not re-checked: {u}" for u in self.unchecked]
        if self.status == "valid":
            out.append("valid")
        elif self.status == "invalid":
            out.append(f"invalid: {self.failure}")
        else:
            out.append("incomplete: the certificate holds verified figures this check did not re-derive, or claims it has "
                       "no rule for (listed above as not re-checked); every claim marked 'checked' holds")
        return "\n".join(out)


# ---- the networks, written again over the checker's jets --------------------------------------------
def _np(t) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def _layers(seq) -> list:
    """An nn.Sequential of Linear / Tanh / ReLU as [(kind, W, b)]; UsageError for anything else."""
    out = []
    for m in seq:
        kind = type(m).__name__
        if kind == "Linear":
            out.append(("linear", _np(m.weight), None if m.bias is None else _np(m.bias)))
        elif kind in ("Tanh", "ReLU"):
            out.append((kind.lower(), None, None))
        else:
            raise UsageError(f"the checker has no rule for a {kind} layer")
    return out


def _run(layers: list, x: Jet) -> Jet:
    for kind, W, b in layers:
        if kind == "linear":
            x = x.linear(W, b)
        elif kind == "tanh":
            x = x.tanh()
        else:
            x = x.clamp(np.array(0.0), np.array(np.inf))
    return x


def _clip(z: Jet, bounds: tuple[np.ndarray, np.ndarray]) -> Jet:
    """z with its value interval clipped to [L, U] (never inverted), its derivatives kept: sound at
    the states where the node's value is known to lie in [L, U] (the core's ellipsoid)."""
    L, U = bounds
    v = Iv(np.minimum(np.maximum(z.v.lo, L), U), np.maximum(np.minimum(z.v.hi, U), L))
    return Jet(v, z.g, z.h, z.order, z.t)


def _const(v: np.ndarray) -> Jet:
    return Jet(Iv(v[None, :]))


def _minus_at_zero(y: Jet, y0: Jet, x: Jet, zero: np.ndarray) -> Jet:
    """y - y0 for y = g(x inv), y0 = g(zero): exactly 0 in value on the rows where x is the point 0
    and zero = 0 (then x inv = zero: the same real number twice, where interval subtraction would
    leave its width), y's derivatives kept."""
    d = y - y0
    if np.any(zero != 0):
        return d
    at = ((x.v.lo == 0) & (x.v.hi == 0)).all(-1)
    if not np.any(at):
        return d
    at = np.broadcast_to(np.asarray(at)[..., None], d.v.lo.shape)
    return Jet(Iv(np.where(at, 0.0, d.v.lo), np.where(at, 0.0, d.v.hi)), d.g, d.h, d.order, d._t)


#: the parameters and buffers each network type of train.nets has, besides its nn.Sequential's
#: (``phi`` / ``g``): the checker reads every one of them, and refuses a module with any other
_BUFFERS = {"LyapunovNet": ("inv_scale", "zero"), "PolicyNet": ("inv_scale", "zero", "u_trim", "u_scale", "u_low", "u_high"),
            "QuadraticV": ("P",), "LinearPolicy": ("K", "u_trim", "u_low", "u_high")}
_SEQUENTIAL = {"LyapunovNet": "phi", "PolicyNet": "g"}


def _accounted(module, kind: str, what: str) -> None:
    """UsageError unless ``module`` is exactly train.nets' ``kind`` (not a subclass: its forward is the
    one this module writes again) and its parameters and buffers are exactly those the reading uses."""
    from train import nets  # the network types whose functions the checker writes again (no search code)

    if type(module) is not nets.REGISTRY.get(kind):
        raise UsageError(f"the checker has no rule for a {what} of type {type(module).__module__}.{kind}")
    seq = _SEQUENTIAL.get(kind)
    expected = set(_BUFFERS[kind])
    if seq is not None:
        expected |= {f"{seq}.{k}" for k in getattr(module, seq).state_dict()}
        extra_modules = {name for name, _ in module.named_children()} - {seq}
    else:
        extra_modules = {name for name, _ in module.named_children()}
    have = set(module.state_dict())
    if have != expected or extra_modules:
        odd = sorted((have ^ expected) | extra_modules)
        raise UsageError(f"the checker cannot account for the {what}'s parameters or buffers {', '.join(odd)}; refused")
    if module._forward_hooks or module._forward_pre_hooks or any(m._forward_hooks or m._forward_pre_hooks
                                                                    for m in module.modules()):
        raise UsageError(f"the {what} has forward hooks the checker does not read; refused")


def network(module, what: str) -> Callable[[Jet], Jet]:
    """The function of a checkpoint's V or pi on the checker's jets, written again from the module's
    own equations (the network types of train.nets: LyapunovNet, PolicyNet, QuadraticV,
    LinearPolicy), every parameter and buffer read (:func:`_accounted`); UsageError for another
    type. :func:`agree` then compares it with the module at sample states."""
    kind = type(module).__name__
    if kind not in _BUFFERS:
        raise UsageError(f"the checker has no rule for a {what} of type {kind}")
    _accounted(module, kind, what)
    if kind == "LyapunovNet":
        # V(x) = |phi(x inv) - phi(zero)|^2 + eps |x inv|^2 ("pd"), or phi(x inv) ("plain"): zero as the module reads it
        phi, inv, zero, eps = _layers(module.phi), _np(module.inv_scale), _np(module.zero), float(module.eps)
        if module.form not in ("plain", "pd"):
            raise UsageError(f"the checker has no rule for a LyapunovNet of form {module.form!r}")
        phi0 = None if module.form == "plain" else _run(phi, _const(zero))

        def V(x: Jet) -> Jet:
            z = x * inv
            if phi0 is None:
                return _run(phi, z)[0]
            d = _minus_at_zero(_run(phi, z), phi0, x, zero)
            return (d * d).sum() + eps * (z * z).sum()

        return V
    if kind == "PolicyNet":
        # pi(x) = clamp(u_trim + u_scale (g(x inv) - g(zero)), u_low, u_high)
        g, inv, zero = _layers(module.g), _np(module.inv_scale), _np(module.zero)
        trim, scale, lo, hi = (_np(getattr(module, k)) for k in ("u_trim", "u_scale", "u_low", "u_high"))
        g0 = _run(g, _const(zero))
        if not g or g[0][0] != "linear":
            def pi_plain(x: Jet, bounds=None) -> Jet:
                xs = x * inv
                return (trim + scale * _minus_at_zero(_run(g, xs), g0, x, zero)).clamp(lo, hi)

            return pi_plain
        W, b = g[0][1], g[0][2]

        def pi(x: Jet, bounds=None) -> Jet:
            xs = x * inv
            z = xs.linear(W, b)
            return (trim + scale * _minus_at_zero(_run(g[1:], z if bounds is None else _clip(z, bounds)), g0, x, zero)).clamp(lo, hi)

        # its first affine node W (x inv) + b as A x + b (A rounded: the range adds 2 eps |A| |x|)
        pi.affine = (W * inv[None, :], np.zeros(W.shape[0]) if b is None else b, True)
        return pi
    if kind == "QuadraticV":
        P = _np(module.P)
        V = lambda x: (x.linear(P.T) * x).sum()  # noqa: E731 (x^T P x on jets)
        V.S = 0.5 * P + 0.5 * P.T  # its symmetric matrix (within 2**-53 |S| entrywise), for the closed forms
        return V
    K, trim, lo, hi = (_np(getattr(module, k)) for k in ("K", "u_trim", "u_low", "u_high"))

    def lin(x: Jet, bounds=None) -> Jet:  # pi(x) = clamp(u_trim - K x, u_low, u_high)
        z = trim - x.linear(K)
        return (z if bounds is None else _clip(z, bounds)).clamp(lo, hi)

    lin.affine = (-K, trim, False)  # trim - K x, exact
    lin.clamp_affine = (-K, trim, lo, hi)  # pi = clamp(A x + b, lo, hi) exactly (certify.check_sat)
    return lin


#: states at which the checker's reading of each network is compared with the module itself
AGREE_SAMPLES = 256


def agree(module, fn: Callable[[Jet], Jet], lo: np.ndarray, hi: np.ndarray, what: str) -> None:
    """UsageError unless the checker's reading ``fn`` of ``module`` contains the module's own float64
    value (to 1e-9 relative) at x = 0, the box's corners' midpoints and AGREE_SAMPLES seeded states
    of the box [lo, hi]: the checker evaluates exactly the checkpoint's function, or refuses."""
    import copy

    import torch  # (as the checkpoint's loader; the checker's arithmetic is numpy)

    rng = np.random.default_rng(20261225)
    xs = np.concatenate([np.zeros((1, lo.size)), 0.5 * lo[None, :], 0.5 * hi[None, :],
                         lo + (hi - lo) * rng.random((AGREE_SAMPLES, lo.size))])
    m64 = copy.deepcopy(module).double().eval()
    with torch.no_grad():
        ref = m64(torch.as_tensor(xs, dtype=torch.float64)).numpy().reshape(xs.shape[0], -1)
    got = fn(Jet(Iv(xs))).v
    glo, ghi = got.lo.reshape(xs.shape[0], -1), got.hi.reshape(xs.shape[0], -1)
    tol = 1e-9 * (1.0 + np.abs(ref))
    bad = ~((glo - tol <= ref) & (ref <= ghi + tol))
    if bad.any() or glo.shape != ref.shape:
        i = int(np.nonzero(bad.any(-1))[0][0]) if bad.any() else 0
        raise UsageError(f"the checker's reading of the {what} differs from the checkpoint's module at x = "
                         f"({', '.join(f'{v:.6g}' for v in xs[i])}): {ref[i].tolist()} against [{glo[i].tolist()}, "
                         f"{ghi[i].tolist()}]; refused")


class Loop:
    """The certified closed loop x' = f(x, sat(pi(x)); xi) and V on the checker's jets."""

    def __init__(self, system: systems.System, V, pi, xi: np.ndarray, u_bounds):
        self.system, self.V, self.pi = system, V, pi
        self.xi_value = np.asarray(xi, dtype=np.float64)
        self.xi = Jet(Iv(self.xi_value))
        self.u_lo, self.u_hi = (np.asarray(b, dtype=np.float64) for b in u_bounds)
        #: a sound bound on |u_deployed(x) - sat(pi(x))| per input (0: pi in real arithmetic)
        self.u_err: np.ndarray | None = None
        #: the certificate's time setting and Euler step (discrete: x+ = x + dt f(x))
        self.time, self.dt = "continuous", 0.0

    def f(self, x: Jet, bounds=None) -> Jet:
        """The closed loop; ``bounds``: pi's first affine node clipped there (:func:`core_bounds`)."""
        u = (self.pi(x) if bounds is None else self.pi(x, bounds)).clamp(self.u_lo, self.u_hi)
        return self.system.f(x, u, self.xi)


def _centre(X: Iv) -> np.ndarray:
    return np.clip(0.5 * X.lo + 0.5 * X.hi, X.lo, X.hi)


def level_bounds(V, X: Iv) -> Iv:
    """V over the boxes X (B, n): the natural enclosure intersected with the mean-value form."""
    c = _centre(X)
    V1 = V(Jet.seed(X, 1))
    return mean_value(V1, V(Jet(Iv(c))).v, X, c)


def decrease_bounds(loop: Loop, X: Iv, kappa: float) -> tuple[Iv, Iv]:
    """(V, Vdot + kappa V) over the boxes X, continuous time (natural and mean-value forms)."""
    c = _centre(X)
    try:
        V2 = loop.V(Jet.seed(X, 2))
        grad = Jet(V2.g, V2.h, None, 1)  # grad V as a first-order jet (its gradient: the Hessian)
        g = (grad * loop.f(Jet.seed(X, 1))).sum() + kappa * Jet(V2.v, V2.g, None, 1)
        Vc = loop.V(Jet.seed(Iv(c), 1))
        gc = (Vc.g * loop.f(Jet(Iv(c))).v).sum(-1) + kappa * Vc.v
        return mean_value(Jet(V2.v, V2.g, None, 1), Vc.v, X, c), mean_value(g, gc, X, c)
    except Kink:  # V not twice differentiable in some box: the natural enclosure of grad V . f
        V1 = loop.V(Jet.seed(X, 1))
        return V1.v, (V1.g * loop.f(Jet(X)).v).sum(-1) + kappa * V1.v


def discrete_decrease_bounds(loop: Loop, X: Iv, kappa: float, lo: np.ndarray, hi: np.ndarray) -> tuple[Iv, Iv, np.ndarray]:
    """(V, F = V(x+) - (1 - kappa) V(x), whether x+ = x + dt f(x) lies strictly inside the box
    [lo, hi]) over the boxes X, discrete time. F is enclosed two ways and intersected: the
    mean-value form of the composition, and the Taylor form along the segment [x, x+] (inside the
    hull of X and its image's enclosure): F = dt grad V(x) . f(x) + kappa V(x) + (dt^2 / 2) f^T H(y) f,
    the bracket by its mean-value form, H by V's second-order jet over the hull."""
    dt = loop.dt
    c = _centre(X)
    C = Iv(c)
    xj = Jet.seed(X, 1)
    fj = loop.f(xj)
    xp = xj + dt * fj
    fc = loop.f(Jet(C)).v
    Cp = C + dt * fc
    Vj = loop.V(xj)
    Vc = loop.V(Jet(C)).v
    F = mean_value(loop.V(xp) - (1.0 - kappa) * Vj, loop.V(Jet(Cp)).v - (1.0 - kappa) * Vc, X, c)
    Xp = mean_value(xp, Cp, X, c)
    try:
        V2 = loop.V(Jet.seed(X, 2))
        hull = Iv(np.minimum(X.lo, Xp.lo), np.maximum(X.hi, Xp.hi))
        H = loop.V(Jet.seed(hull, 2)).h
        grad = Jet(V2.g, V2.h, None, 1)
        G = dt * (grad * fj).sum() + kappa * Jet(V2.v, V2.g, None, 1)
        Vc1 = loop.V(Jet.seed(C, 1))
        Gc = dt * (Vc1.g * fc).sum(-1) + kappa * Vc1.v
        f = fj.v
        R = (0.5 * dt * dt) * ((f[..., :, None] * f[..., None, :]) * H).sum(-1).sum(-1)
        F = F.intersect(mean_value(G, Gc, X, c) + R)
    except Kink:  # V not twice differentiable on some box: the mean-value form alone
        pass
    inside = (Xp.lo > lo).all(-1) & (Xp.hi < hi).all(-1)
    return mean_value(Vj, Vc, X, c), F, inside


# ---- partitions --------------------------------------------------------------------------------------
def tiling_error(lo: np.ndarray, hi: np.ndarray, blo: np.ndarray, bhi: np.ndarray) -> str | None:
    """None when the boxes [lo_i, hi_i] tile the box [blo, bhi] exactly (disjoint interiors, union
    the box), else where they do not. A sweep: every leaf edge along x_0 cuts the box into slabs; a
    leaf either spans a slab or misses its interior, and the leaves spanning each slab must tile it
    in the remaining coordinates (recursively; along the last, their intervals must chain exactly)."""
    if lo.shape[0] == 0:
        return "no leaves"
    bad = np.nonzero(~(lo < hi).all(-1))[0]
    if bad.size:
        return f"leaf {bad[0]} is empty or not a box"
    out = np.nonzero(((lo < blo) | (hi > bhi)).any(-1))[0]
    if out.size:
        return f"leaf {out[0]} sticks out of the region's box"
    return _sweep(lo, hi, blo, bhi, 0)


def _sweep(lo, hi, blo, bhi, d) -> str | None:
    if d == lo.shape[1] - 1:
        order = np.argsort(lo[:, d], kind="stable")
        a, b = lo[order, d], hi[order, d]
        if a[0] != blo[d]:
            return f"x_{d} in [{float(blo[d])!r}, {float(a[0])!r}] is covered by no leaf"
        if b[-1] != bhi[d]:
            return f"x_{d} in [{float(b[-1])!r}, {float(bhi[d])!r}] is covered by no leaf"
        gap = np.nonzero(b[:-1] != a[1:])[0]
        if gap.size:
            k = gap[0]
            what = "overlap" if b[k] > a[k + 1] else "a gap"
            return f"{what} at x_{d} between {float(b[k])!r} and {float(a[k + 1])!r}"
        return None
    cuts = np.unique(np.concatenate([lo[:, d], hi[:, d]]))
    if cuts[0] != blo[d] or cuts[-1] != bhi[d]:
        return f"the leaves do not reach the box's faces along x_{d}"
    order = np.argsort(lo[:, d], kind="stable")
    lo, hi = lo[order], hi[order]
    start = np.searchsorted(lo[:, d], cuts[:-1], side="right")  # leaves with lo_d <= cut
    for k in range(cuts.size - 1):
        head = slice(0, start[k])
        sel = hi[head, d] >= cuts[k + 1]
        if not sel.any():
            return f"x_{d} in [{float(cuts[k])!r}, {float(cuts[k + 1])!r}] is covered by no leaf"
        msg = _sweep(lo[head][sel], hi[head][sel], blo, bhi, d + 1)
        if msg is not None:
            return f"x_{d} in [{float(cuts[k])!r}, {float(cuts[k + 1])!r}]: {msg}"
    return None


#: the first leaf code of a stored bisection tree (codes below it are split dimensions; certify.bab)
LEAF_BASE = 250


def tree_leaves(root: np.ndarray, codes: np.ndarray, cuts: np.ndarray | None = None):
    """The leaves of a stored bisection tree, level by level: yields (lo, hi, rule) arrays.

    ``root`` is [lo, hi] of the tree's box, ``codes`` one uint8 per node in breadth-first order (left
    child first): d < LEAF_BASE splits the node's box along x_d at m = 0.5 lo_d + 0.5 hi_d (or, with
    ``cuts``, at the next of the stored cuts, one per split node breadth-first) into [lo_d, m] and
    [m, hi_d] (lo_d < m < hi_d is required), LEAF_BASE + rule closes a leaf. The leaves tile the
    root box exactly by construction (each split tiles its node), so coverage needs no trust in the
    search; ValueError when the codes are not such a tree."""
    root = np.asarray(root, dtype=np.float64)
    codes = np.asarray(codes)
    if root.ndim != 2 or root.shape[0] != 2 or not (root[0] < root[1]).all() or codes.ndim != 1:
        raise ValueError("malformed tree (its root box or codes)")
    n = root.shape[1]
    lo, hi = root[:1].copy(), root[1:].copy()
    pos = n_cut = 0
    while lo.shape[0]:
        k = lo.shape[0]
        if pos + k > codes.size:
            raise ValueError(f"the tree's codes end inside level of {k} nodes (a node has no code)")
        c = codes[pos:pos + k].astype(np.int64)
        pos += k
        leaf = c >= LEAF_BASE
        if leaf.any():
            yield lo[leaf], hi[leaf], c[leaf] - LEAF_BASE
        inner = ~leaf
        d = c[inner]
        if (d >= n).any():
            raise ValueError(f"a split along x_{int(d[d >= n][0])} of a {n}-dimensional box")
        a, b = lo[inner], hi[inner]
        rows = np.arange(d.size)
        if cuts is None:
            m = 0.5 * a[rows, d] + 0.5 * b[rows, d]
        else:
            if n_cut + d.size > cuts.size:
                raise ValueError("the tree has more splits than stored cuts")
            m = np.asarray(cuts[n_cut:n_cut + d.size], dtype=np.float64)
            n_cut += d.size
        if not ((a[rows, d] < m) & (m < b[rows, d])).all():
            raise ValueError("a split at a point that is not strictly inside its box")
        left_hi, right_lo = b.copy(), a.copy()
        left_hi[rows, d] = m
        right_lo[rows, d] = m
        lo = np.stack([a, right_lo], 1).reshape(-1, n)  # left, right per parent: the breadth-first order
        hi = np.stack([left_hi, b], 1).reshape(-1, n)
    if pos != codes.size:
        raise ValueError(f"{codes.size - pos} codes after the tree's last level")
    if cuts is not None and n_cut != cuts.size:
        raise ValueError(f"{cuts.size - n_cut} cuts more than the tree's splits")


def check_stored(rep: "Report", claim: str, arrays: dict, key: str, blo: np.ndarray, bhi: np.ndarray,
                 judge: Callable[[Iv, np.ndarray], np.ndarray], embed=None, rules: dict | None = None,
                 batch: int = 2048) -> bool:
    """A stored partition ``key`` re-checked: a bisection tree (``key.root``, ``key.tree``) whose
    root must be the box [blo, bhi], or explicit leaves (``key.lo``, ``key.hi``, ``key.rule``: the
    sweep of :func:`tiling_error`); then every leaf by ``judge``."""
    rules = RULE_TEXT if rules is None else rules
    judge = _with_linear(judge, rules)
    if f"{key}.tree" not in arrays:
        if f"{key}.lo" not in arrays:
            rep.fail(claim, "the proof file lacks its partition")
            return False
        return check_partition(rep, claim, arrays[f"{key}.lo"], arrays[f"{key}.hi"], arrays[f"{key}.rule"], blo, bhi, judge,
                               embed, rules, batch)
    root = np.asarray(arrays.get(f"{key}.root"), dtype=np.float64)
    if root.shape != (2, blo.size) or not (np.array_equal(root[0], blo) and np.array_equal(root[1], bhi)):
        rep.fail(claim, "the tree's root is not the region's box")
        return False
    count = replay_tree(rep, claim, root, arrays[f"{key}.tree"], judge, embed, rules, batch)
    if count is None:
        return False
    rep.ok(claim, f"{count} leaves of a bisection tree of the box (tiling by construction), each closed by its rule")
    return True


def replay_tree(rep: "Report", claim: str, root: np.ndarray, codes: np.ndarray, judge: Callable[[Iv, np.ndarray], np.ndarray],
                embed=None, rules: dict = RULE_TEXT, batch: int = 2048, cuts: np.ndarray | None = None,
                name: str = "leaf") -> int | None:
    """Every leaf of a stored bisection tree (:func:`tree_leaves`) by ``judge``; the number of
    leaves, or None after the first failure (reported with the leaf, a state in it and its rule)."""
    count = 0
    try:
        for lo, hi, rule in tree_leaves(root, codes, cuts):
            for sl in _batches(lo.shape[0], batch):
                try:
                    ok = judge(Iv(lo[sl], hi[sl]), rule[sl])
                except ArithmeticError as err:
                    rep.fail(claim, f"leaves {count + sl.start}-{count + sl.stop - 1} cannot be bounded by the checker ({err})")
                    return None
                i = _first(~ok)
                if i is not None:
                    k = sl.start + i
                    rep.fail(claim, f"{_leaf_text(lo, hi, k, embed).replace(f'leaf {k}', f'{name} {count + k}', 1)} is not "
                                    f"closed by its rule {rules.get(int(rule[k]), int(rule[k]))}")
                    return None
            count += lo.shape[0]
    except ValueError as err:
        rep.fail(claim, f"the stored tree is not a bisection of the box: {err}")
        return None
    return count


def _leaf_text(lo: np.ndarray, hi: np.ndarray, i: int, embed=None) -> str:
    c = _centre(Iv(lo[i], hi[i]))
    if embed is not None:
        c = embed(c[None, :])[0]
    box = ", ".join(f"[{a:.9g}, {b:.9g}]" for a, b in zip(lo[i], hi[i]))
    return f"leaf {i} {box}, state x = ({', '.join(f'{v:.9g}' for v in c)})"


def _first(bad: np.ndarray) -> int | None:
    idx = np.nonzero(bad)[0]
    return int(idx[0]) if idx.size else None


def _batches(n: int, size: int = 2048):
    for s in range(0, n, size):
        yield slice(s, min(n, s + size))


# ---- the claims --------------------------------------------------------------------------------------
def check_lmi(loop: Loop, P: np.ndarray, c: float, stored: dict, claimed_ultimate: float | None, lo: np.ndarray,
              hi: np.ndarray, rep: Report) -> bool:
    """The LMI step (certify.lmi's argument, recomputed): E = {x^T P x <= c} inside the box and
    invariant, its ultimate set no larger than claimed, the stored margins no larger than recomputed."""
    claim = f"{Name.LMI_C} = {c:.6g}"
    n = lo.size
    if not (np.all(lo < 0) and np.all(hi > 0)):
        rep.fail(claim, "x = 0 is not inside the box")
        return False
    s = 0.5 * (hi - lo)
    S, Sinv = np.diag(s), np.diag(1.0 / s)
    zero = Iv(np.zeros((1, n)))
    try:
        F0 = loop.f(Jet.seed(zero, 1))
    except ArithmeticError as err:
        rep.fail(claim, f"the checker cannot enclose the closed loop's Jacobian at 0 ({err})")
        return False
    A_lo, A_hi = F0.g.lo[0], F0.g.hi[0]
    A_mid = 0.5 * A_lo + 0.5 * A_hi
    A_rad = np.nextafter(np.maximum(A_hi - A_mid, A_mid - A_lo), np.inf)
    f0 = F0.v[0].mag()  # |f_cl(0)|, plus the deployed controller's effect anywhere in the box (lmi.f_error)
    if loop.u_err is not None:
        f0 = f0 + deployed_error(loop, Iv(lo[None, :], hi[None, :]))[0]
    delta = 0.0 if not np.any(f0) else float(np.linalg.norm(f0 / s)) * (1 + SLACK)
    Pz = S @ P @ S
    Pz = 0.5 * (Pz + Pz.T)
    fro = np.linalg.norm(Pz)
    ev = np.linalg.eigvalsh(Pz)
    p_min, p_max = ev[0] - SLACK * fro, ev[-1] + SLACK * fro
    if not p_min > 0:
        rep.fail(claim, "P is not positive definite")
        return False
    Az = Sinv @ A_mid @ S
    discrete = loop.time == "discrete"
    if discrete:  # A_d = I + dt A_z: lambda_max(A_d^T P A_d - P) <= -gamma
        dt = loop.dt
        Ad = np.eye(n) + dt * Az
        N = Ad.T @ Pz @ Ad - Pz
        N = 0.5 * (N + N.T)
        gamma_ = -(np.linalg.eigvalsh(N)[-1] + SLACK * (np.linalg.norm(N) + np.linalg.norm(Ad) ** 2 * fro + fro))
        adp = float(np.linalg.norm(Ad.T @ Pz, 2)) * (1 + SLACK) + SLACK * np.linalg.norm(Ad) * fro
        ad_norm = float(np.linalg.norm(Ad, 2)) * (1 + SLACK)
    else:
        N = Az.T @ Pz + Pz @ Az
        N = 0.5 * (N + N.T)
        gamma_ = -(np.linalg.eigvalsh(N)[-1] + SLACK * (np.linalg.norm(N) + 2 * np.linalg.norm(Az) * fro))
    a = float(np.linalg.norm(Sinv @ A_rad @ S)) * (1 + SLACK)
    # E's bounding box, proven: E (convex, around 0) meets no hyperplane z_i = +-zbox_i (closed form)
    # (widened until the closed form proves it: an ill-conditioned P needs more than 1e-6 of slack)
    for widen in (1e-6, 1e-5, 1e-4):
        zbox = np.sqrt(c * np.diag(np.linalg.inv(Pz))) * (1 + widen)
        if all(above_on_hyperplane(Pz, i, float(zbox[i]), c) > 0 for i in range(n)):
            break
    if not all(above_on_hyperplane(Pz, i, float(zbox[i]), c) > 0 for i in range(n)):
        rep.fail(claim, "the ellipsoid's bounding box is not proven (P too ill-conditioned)")
        return False
    if np.any(zbox >= np.minimum(-lo, hi) / s):
        rep.fail(claim, "the ellipsoid is not inside the box")
        return False
    splits = 4 if n <= 3 else (2 if n <= 6 else 1)  # sub-boxes per side for the Hessian bound
    edges = [np.linspace(-zb, zb, splits + 1) for zb in zbox]
    idx = np.stack(np.meshgrid(*[np.arange(splits)] * n, indexing="ij"), -1).reshape(-1, n)
    xlo = np.nextafter(np.stack([edges[j][idx[:, j]] for j in range(n)], -1) * s, -np.inf)
    xhi = np.nextafter(np.stack([edges[j][idx[:, j] + 1] for j in range(n)], -1) * s, np.inf)
    try:
        H = loop.f(Jet.seed(Iv(xlo, xhi), 2)).h
    except Kink:
        rep.fail(claim, "the closed loop is not twice differentiable on the ellipsoid's box (a saturation)")
        return False
    except ArithmeticError as err:
        rep.fail(claim, f"the checker cannot enclose the closed loop's Hessian on the ellipsoid's box ({err})")
        return False
    mag = H.mag().max(0)  # (n_out, n, n)
    Hz = mag * s[None, :, None] * s[None, None, :] / s[:, None, None]
    Hs = np.maximum(Hz, np.transpose(Hz, (0, 2, 1)))
    lam = np.linalg.eigvalsh(Hs)[:, -1] + SLACK * np.sqrt((Hs**2).sum(axis=(1, 2)))
    M = float(np.sqrt((lam**2).sum())) * (1 + SLACK)
    R = math.sqrt(c / p_min) * (1 + SLACK)
    q = (a + 0.5 * M * R) * (1 + SLACK)  # |r(z)| <= q |z| on E
    if discrete:  # W(z+) - W(z) <= -gamma |z|^2 + 2 dt |A_d^T P| q |z|^2 + dt^2 |P| q^2 |z|^2 (+ the offset's terms)
        decay = gamma_ - 2.0 * dt * adp * q - dt * dt * p_max * q * q
    else:
        decay = gamma_ - 2.0 * p_max * q
    if not decay > 0:
        rep.fail(claim, f"recomputed decay {decay:.6g} <= 0 (gamma {gamma_:.6g}, remainder M {M:.6g})")
        return False
    ultimate = 0.0
    if delta > 0 and discrete:  # decrease for |z| > r (the positive root); a step from |z| <= r reaches |z+| <= reach
        b = 2.0 * dt * delta * (adp + dt * p_max * q)
        c0 = dt * dt * p_max * delta * delta
        r = (b + math.sqrt(b * b + 4.0 * decay * c0)) / (2.0 * decay) * (1 + SLACK)
        reach = (ad_norm * r + dt * (q * r + delta)) * (1 + SLACK)
        ultimate = p_max * max(r, reach) ** 2 * (1 + 1e-6)
    elif delta > 0:
        r = 2.0 * p_max * delta / decay
        ultimate = p_max * r * r * (1 + SLACK)
    if delta > 0:
        if ultimate > 0.25 * c:
            rep.fail(claim, f"the offset's ultimate set {ultimate:.3g} is not far inside E")
            return False
    # (to 1e-4 of the linear rate gamma: the checker's own bounds, e.g. E's box and q, are a little wider,
    # and in discrete time the decay is a small difference of such terms)
    v = stored.get("decay")
    if v is not None and v > decay + 1e-4 * gamma_:
        rep.fail(claim, f"the stored margin decay = {v:.9g} exceeds the recomputed {decay:.9g}")
        return False
    rep.ok(claim, f"decay {decay:.4g} > 0 (gamma {gamma_:.4g}, Taylor remainder M {M:.4g} on {splits ** n} boxes), "
                  f"ultimate level {ultimate:.3g}")
    if claimed_ultimate is not None:
        if ultimate <= claimed_ultimate * (1 + 1e-6):
            rep.ok(f"{Name.LMI_ULTIMATE} = {claimed_ultimate:.6g}", f"recomputed {ultimate:.6g}")
            rep.rederived[Name.LMI_ULTIMATE] = claimed_ultimate
        else:  # the checker's own enclosure of f_cl(0) is wider than the search's: a weaker bound only
            rep.unchecked.append(f"{Name.LMI_ULTIMATE} = {claimed_ultimate:.6g} (the checker's own, wider bounds prove "
                                 f"{ultimate:.6g}: trajectories in E end in that set; E's invariance does not depend on it)")
    return True


# ---- the proven core ---------------------------------------------------------------------------------
def core_bounds(loop: Loop, ell: tuple, c: float, xmax: np.ndarray):
    """(L, U) of pi's first affine node over E_c = {x^T P x <= c}: b -+ max a_i^T x (the support
    function, :func:`certify.check_core.support`), widened for a rounded A by 2 eps |A| xmax
    (|x| <= xmax on E_c); None when pi has no such node."""
    aff = getattr(loop.pi, "affine", None)
    if aff is None:
        return None
    A, b, rounded = aff
    r = cc.support(A, ell, c)
    if rounded:
        r = r + 2 * cc.EPS * (np.abs(A) @ xmax) * (1 + SLACK)
    r = np.nextafter(r + np.abs(b) * 4 * cc.EPS, np.inf)
    return np.nextafter(b - r, -np.inf), np.nextafter(b + r, np.inf)


def _pull_in(Y: Iv, P: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """(p, inside): each box's centre scaled onto E_c = {x^T P x <= c} and clipped to the box, and
    whether p in E_c is proven."""
    xc = _centre(Y)
    w = np.einsum("bi,ij,bj->b", xc, P, xc)
    scale = np.where(w > 0, np.sqrt(c / np.maximum(w, 1e-300)) * (1 - 1e-6), 1.0).clip(max=1.0)
    p = np.clip(xc * scale[:, None], Y.lo, Y.hi)
    Ip = Jet(Iv(p))
    return p, (Ip.linear(P.T) * Ip).sum().v.hi <= c


def _centred_f(loop: Loop, Y: Iv, p: np.ndarray, order: int, bounds) -> Jet:
    """f_cl's jet over the boxes Y with every node narrowed by its mean-value form about p (a point
    of each box in E_c: ``bounds`` hold on E_c only; :class:`certify.check_arith.centred`)."""
    B = Y.shape[0]
    with centred(Y, p, order) as xj:
        F = loop.f(xj, bounds)
    return Jet(F.v[:B], F.g[:B], None if F.h is None else F.h[:B], F.order, None if F.t is None else F.t[:B])


def _core_rates(loop: Loop, X: Iv, rule: np.ndarray, P: np.ndarray, c: float, bounds, ell) -> np.ndarray:
    """Per box of X (none 'outside'): the checker's own gamma_b (> 0 proven; NaN or <= 0 not), the
    better of the plain jets and the centred ones (about a point of the box proven in E_c)."""
    J = loop.f(Jet.seed(X, 1), bounds).g
    p_all, in_all = _pull_in(X, P, c)
    Jc = _centred_f(loop, X, p_all, 1, bounds).g.intersect(J)

    def better(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # (b counts only where p is in E_c)
        b = np.where(in_all, b, np.nan)
        return np.where(b > a, b, np.where(np.isnan(a), b, a))

    if loop.time == "discrete":  # (the search's 'taylor' rule is continuous time only)
        rate = better(cc.discrete_rate(J.lo, J.hi, P, loop.dt), cc.discrete_rate(Jc.lo, Jc.hi, P, loop.dt))
        return np.where(rule == INTERVAL, rate, np.nan)
    rate = better(cc.interval_rate(J.lo, J.hi, P), cc.interval_rate(Jc.lo, Jc.hi, P))
    todo = np.nonzero(~(rate > 0) & (rule == TAYLOR))[0]
    if todo.size:
        Y = X[todo]
        p, inside = _pull_in(Y, P, c)
        Jp = loop.f(Jet.seed(Iv(p), 1), bounds).g
        best = np.full(todo.size, -np.inf)
        for cen in (False, True):
            try:
                H = (_centred_f(loop, Y, p, 2, bounds) if cen else loop.f(Jet.seed(Y, 2), bounds)).h
            except Kink:
                continue
            gt = cc.taylor_rate(Jp.lo, Jp.hi, H.lo, H.hi, p, Y.lo, Y.hi, P, c, ell)
            best = np.where(gt > best, gt, best)
        rate[todo] = np.where(inside & (best > 0), best, rate[todo])
    return rate


def check_core(loop: Loop, arrays: dict, meta: dict, c: float, details_P, claimed_ultimate: float | None,
               lo: np.ndarray, hi: np.ndarray, rep: Report) -> bool:
    """The proven core (certify.core's argument, re-checked): its boxes tile a box inside the
    region's that holds E_c (closed form), every 'outside' box misses E_c, on every other box the
    checker's own Jacobian enclosure (pi's first affine node clipped to its range over E_c, which
    the search's record ``refine`` says it did too) meets the matrix condition by its own rule; E_c is then invariant, and
    trajectories in it end in {x^T P x <= ultimate}, recomputed from the checker's |f(0)|."""
    claim = f"{Name.CORE_C} = {c:.6g}"
    if not all(f"core.{k}" in arrays for k in ("P", "lo", "hi", "rule")):
        rep.fail(claim, "the proof file lacks the core's P, boxes or rules")
        return False
    P = np.asarray(arrays["core.P"], dtype=np.float64)
    blo, bhi, rule = (np.asarray(arrays[f"core.{k}"]) for k in ("lo", "hi", "rule"))
    n = lo.size
    if P.shape != (n, n) or not np.isfinite(P).all() or not np.array_equal(P, P.T):
        rep.fail(claim, "the core's P is not an exactly symmetric n x n matrix")
        return False
    if details_P is not None and not np.array_equal(np.asarray(details_P, dtype=np.float64), P):
        rep.fail(claim, "the proof's P is not the certificate's (details.core.P)")
        return False
    if not pd_margin(P) > 0:
        rep.fail(claim, "P is not proven positive definite")
        return False
    if meta.get("c") != c:
        rep.fail(claim, f"the proof is of the level {meta.get('c')!r}, not {c!r}")
        return False
    if blo.ndim != 2 or blo.shape[1] != n or rule.shape != (blo.shape[0],) or not np.isin(rule, list(CORE_RULE_TEXT)).all():
        rep.fail(claim, "malformed boxes or rules")
        return False
    if blo.shape[0] == 0 or bhi.shape != blo.shape:
        rep.fail(claim, "the proof stores no boxes for the core")
        return False
    Blo, Bhi = blo.min(0), bhi.max(0)
    if not (np.all(Blo < 0) and np.all(Bhi > 0) and np.all(Blo >= lo) and np.all(Bhi <= hi)):
        rep.fail(claim, "the boxes' box is not inside the region's box around x = 0")
        return False
    clipped = bool(meta.get("clipped"))
    if clipped and loop.time != "continuous":  # (its faces are an inflow condition of the flow, not of a step)
        rep.fail(claim, "a core clipped to the box is proven in continuous time only (a step may jump its faces)")
        return False
    for d in range(n):
        for v, edge in ((float(Blo[d]), float(lo[d])), (float(Bhi[d]), float(hi[d]))):
            if clipped and v == edge:  # K = E_c in the box is clipped by the region's face here (faces below)
                continue
            if not above_on_hyperplane(P, d, v, c) > 0:
                rep.fail(claim, f"E_c is not proven inside the boxes (it may reach x_{d} = {v:.9g})")
                return False
    try:
        ell = cc.ellipsoid_factor(P)
    except (ArithmeticError, np.linalg.LinAlgError):
        rep.fail(claim, "P is not positive definite enough for the ellipsoid factor")
        return False
    # (sound whatever the search did: the matrix condition is only needed at the states of E_c)
    bounds = core_bounds(loop, ell, c, np.maximum(-Blo, Bhi))
    W = lambda x: (x.linear(P.T) * x).sum()  # noqa: E731 (x^T P x on jets)
    rates: list[float] = []

    def judge(X: Iv, r: np.ndarray) -> np.ndarray:
        ok = np.zeros(r.shape, dtype=bool)
        out = r == OUTSIDE
        if out.any():
            Xo = X[out]
            cx = _centre(Xo)
            ok[out] = mean_value(W(Jet.seed(Xo, 1)), W(Jet(Iv(cx))).v, Xo, cx).lo > c
        if (~out).any():
            rate = _core_rates(loop, X[~out], r[~out], P, c, bounds, ell)
            ok[~out] = rate > 0
            rates.extend(rate[rate > 0].tolist())
        return ok

    if not check_partition(rep, f"{claim}: the matrix condition on its boxes", blo, bhi, rule, Blo, Bhi, judge,
                           rules=CORE_RULE_TEXT, batch=512):
        return False
    gamma, counts = min(rates, default=math.nan), np.bincount(rule.astype(np.int64), minlength=3)
    if not (gamma > 0 and math.isfinite(gamma)):
        rep.fail(claim, "no box meets E_c")
        return False
    try:
        f0 = loop.f(Jet(Iv(np.zeros((1, n))))).v[0].mag()
    except ArithmeticError as err:
        rep.fail(claim, f"the checker cannot enclose f_cl(0) ({err})")
        return False
    if loop.u_err is not None:
        f0 = f0 + deployed_error(loop, Iv(Blo[None, :], Bhi[None, :]))[0]
    delta = 0.0 if not np.any(f0) else float(np.linalg.norm(f0)) * (1 + SLACK)
    p_max = float(np.linalg.eigvalsh(P)[-1] + SLACK * np.linalg.norm(P)) * (1 + SLACK)
    ultimate = 0.0
    if delta > 0 and loop.time == "discrete":  # sqrt W(x+) <= q sqrt W(x) + dt sqrt(||P||) delta, q = sqrt(1 - gamma / ||P||)
        qd = math.sqrt(max(0.0, 1.0 - gamma / p_max * (1 - SLACK))) * (1 + SLACK)
        b = loop.dt * math.sqrt(p_max) * delta * (1 + SLACK)
        ultimate = (b / (1.0 - qd)) ** 2 * (1 + 1e-6) if qd < 1 else math.inf
    elif delta > 0:  # Wdot <= -gamma |x|^2 + 2 ||P|| delta |x| < 0 for |x| > r
        r = 2.0 * p_max * delta / gamma * (1 + SLACK)
        ultimate = p_max * r * r * (1 + SLACK)
        far = ultimate <= 0.25 * c
        if clipped:  # far inside K too: {x^T P x <= 4 ultimate} meets no face of the region's box
            far = far and all(above_on_hyperplane(P, d, v, 4 * ultimate) > 0 for d in range(n) for v in (lo[d], hi[d]))
        if not far:
            rep.fail(claim, f"the offset's ultimate set {ultimate:.3g} is not far inside E_c")
            return False
    if clipped and not check_core_faces(loop, P, c, meta.get("faces"), arrays, lo, hi, rep):
        return False
    rep.ok(claim, f"E_c invariant: its {blo.shape[0]} boxes ({counts[OUTSIDE]} outside E_c, {counts[INTERVAL]} by the "
                  f"Jacobian's interval, {counts[TAYLOR]} by its first-order model{', pi clipped to E_c' if bounds else ''}); "
                  f"rate gamma {gamma:.4g}, ultimate level {ultimate:.3g}")
    if claimed_ultimate is not None:
        if ultimate <= claimed_ultimate * (1 + 1e-6):
            rep.ok(f"{Name.CORE_ULTIMATE} = {claimed_ultimate:.6g}", f"recomputed {ultimate:.6g}")
            rep.rederived[Name.CORE_ULTIMATE] = claimed_ultimate
        else:
            rep.unchecked.append(f"{Name.CORE_ULTIMATE} = {claimed_ultimate:.6g} (the checker's own, wider bounds prove "
                                 f"{ultimate:.6g}: trajectories in E_c end in that set; E_c's invariance does not depend on it)")
    return True


def check_core_faces(loop: Loop, P: np.ndarray, c: float, faces: dict | None, arrays: dict, lo: np.ndarray,
                     hi: np.ndarray, rep: Report) -> bool:
    """K = {x in box : x^T P x <= c} is entered through the box's faces: E_c inside {V <= rho_f}
    (closed form: rho_f P - c S positive definite, S V's matrix) and, on each face x_d = b, E_c
    misses the hyperplane (closed form in P), or V > rho_f there (closed form in S), or the stored
    partition proves V > rho_f or the flow strictly into the box on every leaf."""
    claim = f"{Name.CORE_C} = {c:.6g}: the flow enters K = E_c in the box on its faces"
    S = getattr(loop.V, "S", None)
    if not isinstance(faces, dict) or S is None:
        rep.fail(claim, "a core clipped to the box needs its face proofs and a quadratic V (none stored)")
        return False
    rho_f = float(faces.get("rho_f"))
    m = pd_margin(rho_f * P - c * S, 4 * 2.0**-53 * (rho_f * np.linalg.norm(P) + c * np.linalg.norm(S)))
    if not m > 0:
        rep.fail(claim, f"E_c is not proven inside {{V <= rho_f = {rho_f:.6g}}} (rho_f P - c S: margin {m:.3g})")
        return False
    stored = {(f["dim"], f["value"]): f for f in faces.get("faces", [])}
    n_part = 0
    for d in range(lo.size):
        for value, upper in ((float(lo[d]), False), (float(hi[d]), True)):
            name = f"{claim}: x_{d} = {value:.6g}"
            if above_on_hyperplane(P, d, value, c) > 0 or above_on_hyperplane(S, d, value, rho_f) > 0:
                continue  # closed form: E_c misses the face, or V > rho_f on all of it
            f = stored.get((d, value))
            if f is None:
                rep.fail(name, "no partition stored and neither closed form holds")
                return False
            judge, embed, keep = _inflow_face(loop, loop.V, d, value, upper, rho_f, lo, hi)
            if not check_stored(rep, name, arrays, f["key"], lo[keep], hi[keep], judge, embed):
                return False
            n_part += 1
    rep.ok(claim, f"E_c inside {{V <= {rho_f:.6g}}} (lambda_min >= {m:.3g}); {n_part} faces by partitions, the others "
                  "in closed form")
    return True


# ---- Proposition 2 ------------------------------------------------------------------------------------
#: the leaf rules of a sup's tree (details.proof.claims.margins.rules)
BOUNDED, BALL, OUTSIDE_S, INSIDE_E = 0, 1, 2, 3
#: each sup of Proposition 2: its figure, and the sign that turns the sup into the figure
SUP_FIGURES = {"minus_eta0": ("eta0", -1.0), "c_delta": ("c_delta", 1.0), "L_V": ("L_V", 1.0), "eps_delta": ("eps_delta", 1.0)}


def _norm(v: Iv) -> Iv:
    return v.sqr().sum(-1).sqrt()


def margin_uppers(loop: Loop, xis: np.ndarray, w: np.ndarray, X: Iv, q: str) -> np.ndarray:
    """Per box of X (none holding 0 in every coordinate), an upper bound of the sup q's function
    (certify.margins): fbar = sum_k w_k f(x, u; xi_k), delta = f(x, u; xi) - fbar, u = sat(pi(x)), and
    minus_eta0: grad V . fbar / |x|^2, c_delta: |grad V . delta| / |x|^2, L_V: |grad V|, eps_delta:
    |delta|; mean-value forms (the ratios' own, intersected with the ratio of the enclosures), or the
    natural enclosures where V is not twice differentiable."""
    def parts(x: Jet) -> tuple[Jet, Jet]:
        u = loop.pi(x).clamp(loop.u_lo, loop.u_hi)
        fbar = None
        for k in range(xis.shape[0]):
            term = loop.system.f(x, u, Jet(Iv(xis[k]))) * float(w[k])
            fbar = term if fbar is None else fbar + term
        return fbar, loop.system.f(x, u, loop.xi) - fbar

    c = _centre(X)
    C = Iv(c)
    try:
        V2 = loop.V(Jet.seed(X, 2))
    except Kink:
        V2 = None
    if V2 is None:  # natural enclosures
        grad = loop.V(Jet.seed(X, 1)).g
        fbar, delta = (p.v for p in parts(Jet(X)))
        nsq = X.sqr().sum(-1)
        val = {"L_V": lambda: _norm(grad), "eps_delta": lambda: _norm(delta),
               "minus_eta0": lambda: (grad * fbar).sum(-1) / nsq, "c_delta": lambda: (grad * delta).sum(-1) / nsq}[q]()
    else:
        G, Vc = Jet(V2.g, V2.h, None, 1), loop.V(Jet.seed(C, 1))
        if q == "L_V":
            val = _norm(mean_value(G, Vc.g, X, c))
        else:
            xj = Jet.seed(X, 1)
            fbar_j, delta_j = parts(xj)
            fbar_c, delta_c = (p.v for p in parts(Jet(C)))
            if q == "eps_delta":
                val = _norm(mean_value(delta_j, delta_c, X, c))
            else:
                Fj, Fc = (fbar_j, fbar_c) if q == "minus_eta0" else (delta_j, delta_c)
                nsq_j, nsq_c = (xj * xj).sum(), C.sqr().sum(-1)
                qj, qc = (G * Fj).sum(), (Vc.g * Fc).sum(-1)
                key = mean_value(qj, qc, X, c)
                val = mean_value(qj / nsq_j, qc / nsq_c, X, c).intersect(key / nsq_j.v)
    return val.mag() if q == "c_delta" else val.hi


def _quadrature_error(loop: Loop, settings: dict, xis: np.ndarray, w: np.ndarray) -> str | None:
    """None when the stored nodes and weights of fbar are the certificate's quadrature (tensor
    Gauss-Legendre with ``nodes`` points per parameter on the training box, recomputed here; seeded
    uniform samples are taken as stored, with weights 1 / K), else why not."""
    if xis.ndim != 2 or w.shape != (xis.shape[0],) or not (np.isfinite(xis).all() and np.isfinite(w).all()):
        return "the proof's quadrature nodes or weights are malformed"
    lo, hi = (loop.system.params.low.double().numpy(), loop.system.params.high.double().numpy())
    if settings.get("quadrature") == "gauss":
        t, wt = np.polynomial.legendre.leggauss(int(settings["nodes"]))
        t, wt = 0.5 * (t + 1.0), 0.5 * wt
        pts = np.array(np.meshgrid(*[t] * lo.size, indexing="ij")).reshape(lo.size, -1).T
        wts = np.prod(np.array(np.meshgrid(*[wt] * lo.size, indexing="ij")).reshape(lo.size, -1).T, axis=1)
        if not (xis.shape == pts.shape and np.allclose(xis, lo + (hi - lo) * pts, rtol=1e-14, atol=0.0)
                and np.allclose(w, wts, rtol=1e-14, atol=0.0)):
            return "the proof's quadrature is not the certificate's Gauss-Legendre rule"
        return None
    if settings.get("quadrature") == "samples":
        inside = ((xis >= lo) & (xis <= hi)).all()
        return None if inside and np.array_equal(w, np.full(w.shape, 1.0 / w.size)) else "the proof's samples are not uniform weights in the training box"
    return f"unknown quadrature {settings.get('quadrature')!r}"


#: the reasons certify.margins gives for the box domain where the certified one was asked for
_BOX_WHY = re.compile(r"( \(no level rho > rho0 was certified\)| \(the certified set minus E held \d+ of \d+ uniform "
                      r"draws, fewer than \d+: too thin to sample\))?")


def _margin_text_error(cert: Certificate, meta: dict, region: dict, r: float) -> str | None:
    """None when the margin domain the figures state is the one the proof's tree is checked on: the box
    domain equal to the box scaled by settings.margins.domain_scale, its ball ball_fraction x the smallest
    half-width, and its text; the certified domain's text from its rho, c and r; every margin figure's
    method ending with that text. Else why not (a stated domain other than the checked one)."""
    settings = (cert.identity.get("settings") or {}).get("margins") or {}
    kind = region.get("kind")
    if kind == "box":
        scale, bf = float(settings.get("domain_scale", 1.0)), float(settings.get("ball_fraction", 0.1))
        lo, hi = (np.asarray(b, dtype=np.float64) for b in cert.identity["box"])
        dlo, dhi = (np.asarray(b, dtype=np.float64) for b in meta["domain"])
        if not (np.array_equal(dlo, scale * lo) and np.array_equal(dhi, scale * hi)
                and r == bf * float(np.min(0.5 * (dhi - dlo)))):
            return "the margin domain is not the box scaled by settings.margins.domain_scale minus its ball_fraction ball"
        if "text" not in region:  # (certificates before the domain was stated)
            return None if set(region) == {"kind"} else "malformed margin domain record"
        head = f"the box {'' if scale == 1 else f'scaled by {scale:g} '}minus the ball |x| < {r:.4g}"
        text = region.get("text")
        if set(region) != {"kind", "text"} or not isinstance(text, str) or not text.startswith(head) \
                or _BOX_WHY.fullmatch(text[len(head):]) is None:
            return "the margin domain's text is not the box domain the proof is checked on"
    elif kind == "certified":
        if settings.get("region", "certified") != "certified":
            return "settings.margins.region is not 'certified'"
        try:
            rho, c = float(region["rho"]), float(region["c"])
        except (KeyError, TypeError, ValueError):
            return "malformed margin domain record"
        text = (f"the certified set S = {{x in box : V(x) <= {rho:.6g}}} minus the proven ellipsoid {{x^T P x < {c:.6g}}} "
                f"(where the decrease is proven; |x| >= {r:.4g} there)")
        if region.get("text") != text or set(region) != {"kind", "rho", "P", "c", "text"}:
            return "the margin domain's text is not the certified domain the proof is checked on"
    else:
        return f"unknown margin domain {kind!r}"
    tail = f" (the margin domain: {text})"
    for k, f in cert.figures.items():
        if k.startswith("margins.") and k not in (Name.VERDICT, Name.C_DELTA_COARSE, Name.D_FIT) \
                and not str(f.method).endswith(tail):
            return f"{k} states another margin domain than the one its proof is checked on"
    return None


def _margin_region(cert: Certificate, meta: dict, r: float, rederived: dict, ellipsoids: dict, rep: Report):
    """The margin domain's exclusions: None for the box domain; (rho, P, c) for the certified set
    minus the proven ellipsoid, which must be the level set and an ellipsoid this run proved (and
    the excluded ball inside that ellipsoid); False after a failure or when they are not proven."""
    region = meta.get("region") or {"kind": "box"}
    if region != ((cert.details.get("margins") or {}).get("region") or {"kind": "box"}):
        rep.fail("margins", "the proof's margin domain is not the certificate's (details.margins.region)")
        return False
    why = _margin_text_error(cert, meta, region, r)
    if why is not None:
        rep.fail("margins", why)
        return False
    if region.get("kind") == "box":
        return None
    rho, c = float(region.get("rho")), float(region.get("c"))
    P = np.asarray(region.get("P"), dtype=np.float64)
    if rederived.get(Name.RHO) != rho or not any(Pp.shape == P.shape and np.array_equal(np.asarray(Pp, dtype=np.float64), P)
                                                 and cp == c for Pp, cp in ellipsoids.values()):
        rep.unchecked.append("margins: their domain, the certified set minus the proven ellipsoid, is not the level set and "
                             "an ellipsoid proven in this run")
        return False
    Ps = 0.5 * (P + P.T)
    lam = float(np.linalg.eigvalsh(Ps)[-1] + SLACK * np.linalg.norm(Ps)) * (1 + SLACK)
    if not (math.isfinite(r) and r > 0 and lam * r * r * (1 + SLACK) < c):
        rep.fail("margins", f"the excluded ball |x| < {r!r} is not inside the proven ellipsoid")
        return False
    return rho, P, c


def check_margins(loop: Loop, cert: Certificate, meta: dict, arrays: dict, rep: Report, rederived: dict | None = None,
                  ellipsoids: dict | None = None) -> None:
    """Proposition 2's verified figures re-proven: each sup's tree has the domain as its root, its
    'ball' leaves lie in the open ball |x| < r (the certified domain: 'outside_S' leaves have V > rho,
    'inside_E' leaves x^T P x < c, with rho and (P, c) proven in this run, :func:`_margin_region`),
    and the checker's own upper bound over every 'bounded' leaf is at most the figure's bound (its
    max is what the checker proves); then the verdict c_delta < eta0 and the coarse bound
    L_V eps_delta / r^2 from the checked values."""
    try:
        dlo, dhi = (np.asarray(b, dtype=np.float64) for b in meta["domain"])
        r = float(meta["radius"])
    except (KeyError, TypeError, ValueError):
        rep.fail("margins", "the proof's margin domain or ball radius is malformed")
        return
    blo, bhi = _box_of(cert.identity, loop.system.n_x)
    if dlo.shape != blo.shape or dhi.shape != bhi.shape or not (np.all(blo <= dlo) & np.all(dlo < 0) & np.all(0 < dhi)
                                                                  & np.all(dhi <= bhi)):
        rep.fail("margins", "the margin domain is not a box around x = 0 inside the certificate's box")
        return
    excl = _margin_region(cert, meta, r, rederived or {}, ellipsoids or {}, rep)
    if excl is False:
        return
    if excl is None and not (math.isfinite(r) and 0 < r <= 0.5 * float(np.min(0.5 * (dhi - dlo)))):
        rep.fail("margins", f"the excluded ball's radius {r!r} is not a small ball inside the domain (0 < r <= half "
                            "of the domain's smallest half-width): the margins would hold on little or nothing")
        return
    if excl is not None and not (np.array_equal(dlo, blo) and np.array_equal(dhi, bhi)):
        rep.fail("margins", "the certified margin domain's tree is not over the certificate's box")
        return
    xis, w = np.asarray(arrays.get("margins.xis")), np.asarray(arrays.get("margins.w"))
    r2 = Iv(r).sqr().lo
    stated = cert.details.get("margins") or {}
    if stated.get("domain") != meta["domain"] or stated.get("ball_radius") != meta["radius"]:
        rep.fail("margins", "the proof's region is not the certificate's (details.margins: domain, ball_radius)")
        return
    why = _quadrature_error(loop, (cert.identity.get("settings") or {}).get("margins") or {}, xis, w)
    if why is not None:
        rep.fail("margins", why)
        return
    proven: dict[str, float] = {}
    for q, (fig, sign) in SUP_FIGURES.items():
        name = Name.margin(fig, "verified")
        value = _figure(cert, name)
        if value is None:
            continue
        s = (meta.get("sups") or {}).get(q)
        if s is None or xis.ndim != 2 or w.shape != (xis.shape[0],):
            rep.unchecked.append(f"{name} (Proposition 2's bound: no tree stored)")
            continue
        claimed = sign * value  # the sup's upper bound
        worst: list[float] = []

        def judge(X: Iv, rule: np.ndarray, q=q, worst=worst) -> np.ndarray:
            ok = np.zeros(rule.shape, dtype=bool)
            ball = rule == BALL
            if ball.any():
                ok[ball] = Iv(X[ball].mag()).sqr().sum(-1).hi < r2
            if excl is not None:
                rho_m, P_m, c_m = excl
                out, ins = rule == OUTSIDE_S, rule == INSIDE_E
                if out.any():
                    ok[out] = level_bounds(loop.V, X[out]).lo > rho_m
                if ins.any():
                    Y = X[ins]
                    cy = _centre(Y)
                    W = lambda x: (x.linear(P_m.T) * x).sum()  # noqa: E731 (x^T P x on jets)
                    ok[ins] = mean_value(W(Jet.seed(Y, 1)), W(Jet(Iv(cy))).v, Y, cy).hi < c_m
            b = rule == BOUNDED
            if b.any():
                ub = margin_uppers(loop, xis, w, X[b], q)
                okb = ub <= claimed
                if not okb.all():  # the checker's bounds are wider than the search's: the leaf's parts may pass
                    okb[~okb] = _by_parts(lambda Y: margin_uppers(loop, xis, w, Y, q) <= claimed, X[b][~okb], MARGIN_DEPTH)
                ok[b] = okb
                if not okb.all():  # the largest bound among the leaves that failed (a NaN bound counts as infinite)
                    worst.append(float(np.max(np.where(np.isnan(ub), np.inf, ub)[~okb])))
            return ok

        sub = Report()
        if check_stored(sub, f"{name} = {value:.9g}", arrays, s["key"], dlo, dhi, judge, rules={
                BOUNDED: f"'bounded': its bound <= {claimed:.9g}", BALL: "'ball': inside |x| < r",
                OUTSIDE_S: "'outside_S': V > rho on it", INSIDE_E: "'inside_E': x^T P x < c on it"}):
            proven[q] = claimed
            rep.rederived[name] = value
            rep.lines += sub.lines
            continue
        # a leaf above the figure: by how much (the checker's own bounds are a little wider than the search's)
        top = max(worst, default=math.inf)
        if math.isfinite(top) and top <= claimed + 1e-6 * abs(claimed) and "is not closed by its rule 'bounded'" in (sub.failure or ""):
            rep.unchecked.append(f"{name} = {value:.9g} (the checker's own, slightly wider bounds prove {sign * top:.9g} on the "
                                 "first leaves it could not match)")
            continue
        rep.lines += sub.lines
        rep.fail(name, sub.failure.split(": ", 1)[1] if sub.failure else "not re-proven")
    eta, cd, lv, ed = (proven.get(k) for k in ("minus_eta0", "c_delta", "L_V", "eps_delta"))
    verdict = cert.figure(Name.VERDICT)
    if verdict is not None and verdict.evidence.value == "verified":
        if eta is not None and cd is not None and cd < -eta:
            rep.ok(f"{Name.VERDICT}", f"c_delta <= {cd:.6g} < eta0 >= {-eta:.6g}")
            rep.rederived[Name.VERDICT] = verdict.value
        elif "minus_eta0" in proven and "c_delta" in proven:
            rep.fail(Name.VERDICT, f"c_delta <= {cd:.6g} is not below eta0 >= {-eta:.6g}")
        else:
            rep.unchecked.append(f"{Name.VERDICT} (its bounds are not re-checked)")
    coarse = _figure(cert, Name.C_DELTA_COARSE)
    if coarse is not None:
        if lv is not None and ed is not None:
            bound = (Iv(lv) * Iv(ed) / Iv(r).sqr()).hi
            if bound <= coarse:
                rep.ok(Name.C_DELTA_COARSE, f"L_V eps_delta / r^2 <= {bound:.6g}")
                rep.rederived[Name.C_DELTA_COARSE] = coarse
            else:
                rep.unchecked.append(f"{Name.C_DELTA_COARSE} = {coarse:.9g} (from the re-checked bounds: {bound:.9g})")
        else:
            rep.unchecked.append(f"{Name.C_DELTA_COARSE} (L_V or eps_delta not re-checked)")


def pd_margin(M: np.ndarray, err: float = 0.0) -> float:
    """A lower bound of lambda_min(M) minus ``err`` (the rounding of M): > 0 proves M positive definite."""
    Ms = 0.5 * (M + M.T)
    return float(np.linalg.eigvalsh(Ms)[0] - SLACK * (np.linalg.norm(Ms) + 1e-300) - err)


def above_on_hyperplane(S: np.ndarray, d: int, value: float, rho: float) -> float:
    """> 0 proves x^T S x > rho wherever x_d = value (value != 0): S - (rho / value^2) e_d e_d^T
    positive definite (then x^T S x - rho = x^T (that) x > 0 on the hyperplane)."""
    t = rho / (value * value) * (1 + 1e-12)
    M = S.copy()
    M[d, d] -= t
    return pd_margin(M, 4 * 2.0**-53 * (np.linalg.norm(S) + t))


def check_partition(rep: Report, claim: str, lo: np.ndarray, hi: np.ndarray, rule: np.ndarray, blo: np.ndarray,
                    bhi: np.ndarray, judge: Callable[[Iv, np.ndarray], np.ndarray], embed=None, rules: dict = RULE_TEXT,
                    batch: int = 2048) -> bool:
    """Tiling, then ``judge(boxes, rules) -> ok per leaf`` over batches; the first failure is reported."""
    judge = _with_linear(judge, rules)
    why = tiling_error(lo, hi, blo, bhi)
    if why is not None:
        rep.fail(claim, f"the leaves do not tile the region's box: {why}")
        return False
    if rule.shape != (lo.shape[0],):
        rep.fail(claim, "one rule per leaf is required")
        return False
    for sl in _batches(lo.shape[0], batch):
        try:
            ok = judge(Iv(lo[sl], hi[sl]), rule[sl])
        except ArithmeticError as err:  # (division by an interval holding 0, tan at a pole, ...)
            rep.fail(claim, f"leaves {sl.start}-{sl.stop - 1} cannot be bounded by the checker ({err})")
            return False
        i = _first(~ok)
        if i is not None:
            k = sl.start + i
            rep.fail(claim, f"{_leaf_text(lo, hi, k, embed)} is not closed by its rule {rules.get(int(rule[k]), int(rule[k]))}")
            return False
    rep.ok(claim, f"{lo.shape[0]} leaves tile the box, each closed by its rule")
    return True


def deployed_error(loop: Loop, X: Iv) -> np.ndarray:
    """Per box of X and state component, a bound on |f(x, u_deployed) - f(x, sat(pi(x)))| (certify.float32)."""
    return float32.deployed_error(loop.system, loop.xi_value, loop.u_lo, loop.u_hi, loop.u_err, X.lo, X.hi)


def _inflow_face(loop: Loop, V, d: int, value: float, upper: bool, rho: float, lo: np.ndarray, hi: np.ndarray,
                 inflow: bool = True):
    """(judge, embed, keep) of the face x_d = value: on each leaf V > rho or (``inflow``) the flow strictly into the box."""
    keep = [i for i in range(lo.size) if i != d]

    def embed(y: np.ndarray) -> np.ndarray:
        x = np.full((y.shape[0], lo.size), value)
        x[:, keep] = y
        return x

    def judge(Y: Iv, rule: np.ndarray) -> np.ndarray:
        X = Iv(embed(Y.lo), embed(Y.hi))
        v = level_bounds(V, X)
        c = _centre(X)
        sgn = 1.0 if upper else -1.0
        F = mean_value(loop.f(Jet.seed(X, 1))[d], loop.f(Jet(Iv(c))).v[..., d], X, c) * sgn
        if loop.u_err is not None:
            F = F + deployed_error(loop, X)[:, d]
        return (rule == PROVEN) & ((v.lo > rho) | ((F.hi < 0) & inflow))

    return judge, embed, keep


def _decrease_judge(loop: Loop, rho: float, rho0: float, kappa: float, lo: np.ndarray, hi: np.ndarray):
    def judge(X: Iv, rule: np.ndarray) -> np.ndarray:
        if loop.time == "discrete":  # V(x+) - (1 - kappa) V(x) < 0 and x+ strictly inside the box
            v, g, inside = discrete_decrease_bounds(loop, X, kappa, lo, hi)
            return (((rule == ABOVE) & (v.lo > rho)) | ((rule == BELOW) & (v.hi < rho0))
                    | ((rule == PROVEN) & (g.hi < 0) & inside))
        v, g = decrease_bounds(loop, X, kappa)
        if loop.u_err is not None:  # Vdot of the deployed loop: grad V . (f(x, u_deployed) - f(x, sat(pi(x))))
            grad = loop.V(Jet.seed(X, 1)).g
            g = g + (grad.mag() * deployed_error(loop, X)).sum(-1) * (1 + 1e-12)
        return (((rule == ABOVE) & (v.lo > rho)) | ((rule == BELOW) & (v.hi < rho0))
                | ((rule == PROVEN) & (g.hi < 0)))

    return judge


def _inner_judge(loop: Loop, P: np.ndarray, c: float, rho0: float):
    def judge(X: Iv, rule: np.ndarray) -> np.ndarray:
        cc = _centre(X)
        W = lambda x: (x.linear(P.T) * x).sum()  # noqa: E731 (x^T P x on jets)
        w = mean_value(W(Jet.seed(X, 1)), W(Jet(Iv(cc))).v, X, cc)
        v = level_bounds(loop.V, X)
        return ((rule == BELOW) & (w.hi < c)) | ((rule == PROVEN) & (v.lo > rho0))

    return judge


def _figure(cert: Certificate, name: str) -> float | None:
    f = cert.figure(name)
    if f is None or f.evidence.value != "verified" or isinstance(f.value, bool) or not isinstance(f.value, (int, float)):
        return None
    return float(f.value)


def load_proof(cert_path: pathlib.Path, cert: Certificate) -> tuple[dict, dict]:
    """(details.proof, its arrays); UsageError when there is none or its file is not the recorded one."""
    meta = cert.details.get("proof")
    if not isinstance(meta, dict) or "file" not in meta:
        raise UsageError(f"{cert_path} stores no proof (certificates written before proof files, or of more than "
                         "record_max_dim states); nothing to check")
    path = cert_path.parent / pathlib.Path(meta["file"]).name
    if not path.is_file():  # a certificate renamed with its proof file (the sha256 still binds them)
        path = proof_path(cert_path)
    if not path.is_file():
        raise UsageError(f"proof file not found: {path}")
    if sha256(path) != meta.get("sha256"):
        raise UsageError(f"proof file {path} has changed since certification (sha256 differs); refused")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return meta, arrays


def _plant(cert: Certificate, plant: str | None, name, source) -> systems.System | None:
    """The plant to check with, from the checkpoint's recorded system ``name`` and ``source`` and
    without running code the checkpoint points at: None for a built-in plant (the checkpoint names
    it); for a plant of the user's own, the one ``plant`` (the user's own spec, ``--system``) builds,
    whose source must be the file the certificate recorded (sha256). UsageError otherwise."""
    if not isinstance(name, str) or ":" in name:
        raise UsageError(f"the checkpoint's system {name!r} is not a plant name; refused")
    sysm = None if plant is None else systems.get(plant)
    if sysm is not None and sysm.name != name:
        raise UsageError(f"--system {plant} builds the plant {sysm.name!r}, not the checkpoint's {name!r}")
    if name in systems.builtin_names():  # (built-in: named, no code of the checkpoint's runs)
        return sysm
    if sysm is None:
        raise UsageError(f"the checkpoint's plant {name!r} is not a built-in one ({source or 'no source recorded'}); "
                         f"certify.check runs plant code only when you name it: give --system FILE.py:FUNCTION")
    rec = cert.identity.get("system_source") or {}
    if not isinstance(rec, dict) or rec.get("sha256") is None:
        raise UsageError("the certificate records no sha256 of its plant's source (identity.system_source); refused")
    if systems.source_sha256(plant) != rec.get("sha256"):
        raise UsageError(f"the plant source of --system {plant} is not the one certified (sha256 differs); refused")
    return sysm


def load_loop(cert: Certificate, cert_path: pathlib.Path, ckpt: str | None, plant: str | None = None) -> Loop:
    """The closed loop of the certificate from its checkpoint; UsageError when the checkpoint's sha256
    is not the certificate's, or when its plant is code of the user's own that ``plant`` does not
    name (:func:`_plant`)."""
    from train.checkpoint import load  # a command may read checkpoints (safely: weights only)

    ident = cert.identity
    rec = ident.get("checkpoint") or {}
    path = ckpt or rec.get("path")
    if path is None:
        raise UsageError("the certificate names no checkpoint; give --ckpt")
    p = pathlib.Path(path)
    if not p.is_file() and not p.is_absolute() and (cert_path.parent / p).is_file():
        p = cert_path.parent / p
    if not p.is_file():
        raise UsageError(f"checkpoint not found: {p} (give --ckpt)")
    digest = sha256(p)
    if digest != rec.get("sha256"):
        raise UsageError(f"checkpoint {p} is not the certified one (sha256 {digest[:12]}... differs from the "
                         f"certificate's {str(rec.get('sha256'))[:12]}...); refused")
    ck = load(p, plant=lambda name, source: _plant(cert, plant, name, source))
    sysm = ck.system
    if sysm.name != ident.get("system"):
        raise UsageError(f"the checkpoint is for {sysm.name}, the certificate for {ident.get('system')}")
    names = list(sysm.params.names)
    xi_rec = ident.get("xi")
    if not isinstance(xi_rec, dict) or sorted(xi_rec) != sorted(names):
        raise UsageError(f"the certificate's identity.xi must name exactly the plant's parameters {names}")
    try:
        xi = np.array([float(xi_rec[k]) for k in names])
    except (TypeError, ValueError):
        raise UsageError("the certificate's identity.xi holds a value that is not a number") from None
    if not np.isfinite(xi).all():
        raise UsageError("the certificate's identity.xi holds a value that is not finite")
    V = ck.V
    if ident.get("lyapunov") is not None:  # V = x^T P x from pi's linearisation (certify.lyapunov), P as stored
        try:
            import torch  # (as the checkpoint's loader; the checker's arithmetic is numpy)

            from train.nets import QuadraticV

            V = QuadraticV(torch.as_tensor(P_of_record(ident["lyapunov"], sysm.n_x), dtype=torch.float64))
        except ValueError as e:
            raise UsageError(f"the certificate's V: {e}") from None
    lo, hi = _box_of(ident, sysm.n_x)
    Vf, pif = network(V, "V"), network(ck.pi, "pi")
    agree(V, Vf, lo, hi, "V")
    agree(ck.pi, pif, lo, hi, "pi")
    loop = Loop(sysm, Vf, pif, xi, _u_bounds_of(ident, sysm))
    loop.pi_module = ck.pi  # for the float32 error bound, which reads its layers
    return loop


def _box_of(ident: dict, n: int) -> tuple[np.ndarray, np.ndarray]:
    """identity.box as (lo, hi): finite, n components each, lo < 0 < hi; UsageError otherwise."""
    try:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in ident["box"])
    except (KeyError, TypeError, ValueError):
        raise UsageError("the certificate's identity.box is not a box (lo, hi)") from None
    if lo.shape != (n,) or hi.shape != (n,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise UsageError(f"the certificate's identity.box must be two finite vectors of {n} components")
    if not (np.all(lo < 0) and np.all(hi > 0)):
        raise UsageError("the certificate's identity.box does not hold the equilibrium x = 0 in its interior")
    return lo, hi


def _u_bounds_of(ident: dict, sysm: systems.System) -> tuple[np.ndarray, np.ndarray]:
    """identity.u_bounds, which must be the plant's own input bounds (the saturation of the real
    loop); UsageError otherwise."""
    try:
        ulo, uhi = (np.asarray(b, dtype=np.float64).reshape(-1) for b in ident["u_bounds"])
    except (KeyError, TypeError, ValueError):
        raise UsageError("the certificate's identity.u_bounds is not (lo, hi)") from None
    plo, phi = (np.asarray(b.detach().double().numpy()).reshape(-1) for b in (sysm.u_low, sysm.u_high))
    if ulo.shape != plo.shape or uhi.shape != phi.shape or not (np.array_equal(ulo, plo) and np.array_equal(uhi, phi)):
        raise UsageError(f"the certificate's input bounds {ulo.tolist()} .. {uhi.tolist()} are not the plant's "
                         f"{plo.tolist()} .. {phi.tolist()}: this checker replays loops saturated at the plant's bounds; refused")
    return ulo, uhi


@dataclass(frozen=True)
class Parameters:
    """The parameters the claims rest on, read from the certificate and checked for range and meaning."""

    lo: np.ndarray
    hi: np.ndarray
    time: str
    dt: float
    kappa: float
    region: str


#: RoASettings.region: the face condition the level was certified with (certify.roa)
REGIONS = ("invariant", "inside")


def claim_parameters(cert: Certificate, n: int) -> tuple[Parameters | None, str | None]:
    """(the checked parameters, None), or (None, why they cannot hold a claim): time continuous or
    discrete; dt finite and positive (discrete: the Euler step x+ = x + dt f); the decay rate kappa
    finite, kappa >= 0 (continuous: Vdot + kappa V < 0 is a decrease only then) and kappa < 1
    (discrete: V(x+) < (1 - kappa) V(x)); the region definition one of REGIONS."""
    ident = cert.identity
    lo, hi = _box_of(ident, n)
    time = ident.get("time")
    if time not in ("continuous", "discrete"):
        return None, f"identity.time = {time!r} is neither 'continuous' nor 'discrete'"
    try:
        dt = float(ident.get("dt") or 0.0)
    except (TypeError, ValueError):
        return None, f"identity.dt = {ident.get('dt')!r} is not a number"
    if time == "discrete" and not (math.isfinite(dt) and dt > 0):
        return None, f"identity.dt = {dt!r}: a discrete-time claim needs a finite step dt > 0"
    roa = (ident.get("settings") or {}).get("roa") or {}
    try:
        kappa = float(roa.get("kappa") or 0.0)
    except (TypeError, ValueError):
        return None, f"identity.settings.roa.kappa = {roa.get('kappa')!r} is not a number"
    if not (math.isfinite(kappa) and kappa >= 0 and (time == "continuous" or kappa < 1)):
        return None, (f"identity.settings.roa.kappa = {kappa!r} is outside [0, {'inf' if time == 'continuous' else '1'}): "
                      "the condition it states would not be a decrease of V")
    region = roa.get("region", "invariant")
    if region not in REGIONS:
        return None, f"identity.settings.roa.region = {region!r} is not one of {REGIONS}"
    return Parameters(lo, hi, time, dt, kappa, region), None


def check(cert_path: str | pathlib.Path, ckpt: str | None = None, plant: str | None = None) -> Report:
    """Re-check a certificate's stored proof (module docstring); a :class:`Report`. ``valid`` only when
    every figure the certificate marks verified was re-derived in this run (``Report.rederived``). A
    proof or record malformed in a way no rule foresaw (a missing array, an empty one, a wrong type) is
    ``invalid``, never a traceback; a file that is not the certified one is a UsageError."""
    t0 = perf_counter()
    cert_path = pathlib.Path(cert_path)
    cert = load_certificate(cert_path)
    try:
        meta, arrays = load_proof(cert_path, cert)
        loop = load_loop(cert, cert_path, ckpt, plant)
    except UsageError:
        raise
    except Exception as err:  # a malformed record or file (a broken zip, a string for a record, ...): one line
        raise UsageError(f"{cert_path}: malformed certificate, proof file or checkpoint record ({type(err).__name__}: "
                         f"{str(err).splitlines()[0] if str(err) else ''})") from None
    rep = Report()
    try:
        return _check(cert, meta, arrays, loop, rep, t0)
    except UsageError:
        raise
    except (KeyError, IndexError, ValueError, TypeError, AttributeError, np.linalg.LinAlgError) as err:
        rep.fail("proof", f"malformed certificate or proof file ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})")
        return _done(rep, t0)


def _check(cert: Certificate, meta: dict, arrays: dict, loop: Loop, rep: Report, t0: float) -> Report:
    ident = cert.identity
    par, why = claim_parameters(cert, loop.system.n_x)
    if par is None:
        rep.fail("identity", why)
        return _done(rep, t0)
    lo, hi = par.lo, par.hi
    loop.time, loop.dt = par.time, par.dt
    claims = meta.get("claims") or {}
    if not isinstance(claims, dict):
        rep.fail("details.proof.claims", "not a mapping of claims")
        return _done(rep, t0)
    rep.unchecked += [str(u) for u in (meta.get("not_recorded") or [])]
    arith = ident.get("arithmetic") or meta.get("arithmetic") or {}
    if arith.get("pi") not in (None, "real", "float32") or arith.get("V") not in (None, "real"):
        rep.fail("identity.arithmetic", f"pi in {arith.get('pi')!r}, V in {arith.get('V')!r} arithmetic: this checker knows "
                                        "pi in 'real' or 'float32' and V in 'real'")
        return _done(rep, t0)
    if arith.get("pi") == "float32" and (par.time != "continuous" or cert.details.get("reach")
                                         or (cert.figure(Name.REACH_BOXES) or {}).get("evidence") == "verified"):
        rep.fail("identity.arithmetic", "pi in float32 as deployed is checked in continuous time without reach only (the "
                                        "discrete step and the reach replay do not carry its error bound)")
        return _done(rep, t0)
    if arith.get("pi") == "float32":
        loop.u_err = float32.pi_error(loop.pi_module, lo, hi)
        stated = arith.get("u_error")
        if stated is not None:
            try:
                stated = np.asarray(stated, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                stated = None
            if stated is None or stated.shape != loop.u_err.shape or not np.all(stated >= loop.u_err):
                rep.fail("identity.arithmetic.u_error", f"the stated bound {arith.get('u_error')!r} on |u_32 - u| is below "
                                                        f"the one recomputed, {loop.u_err.tolist()}")
                return _done(rep, t0)
        rep.ok("pi in float32 as deployed", f"a-priori error bound |u_32 - u| <= {', '.join(f'{e:.3g}' for e in loop.u_err)} "
                                            "recomputed; every bound below includes it")
    rho, rho0, c = _figure(cert, Name.RHO), _figure(cert, Name.RHO0), _figure(cert, Name.LMI_C)
    # ---- the invariant ellipsoids: the LMI's E and the proven core's E_c, each proven here or not at all
    proven: dict[str, tuple[np.ndarray, float]] = {}  # "lmi" / "core": (P, c) proven in this run
    P = arrays.get("lmi.P")
    if c is not None and P is not None and "lmi" in claims:
        P = np.asarray(P, dtype=np.float64)
        stated_P = (cert.details.get("lmi") or {}).get("P")
        if P.shape != (lo.size, lo.size) or not np.isfinite(P).all():
            rep.fail(Name.LMI_C, "the proof's lmi.P is not a finite n x n matrix")
        elif stated_P is not None and not np.array_equal(np.asarray(stated_P, dtype=np.float64), P):
            rep.fail(Name.LMI_C, "the proof's P is not the certificate's (details.lmi.P)")
        elif claims["lmi"].get("c", c) != c:
            rep.fail(Name.LMI_C, f"the proof is of the level {claims['lmi'].get('c')!r}, not {c!r}")
        elif check_lmi(loop, P, c, claims["lmi"], _figure(cert, Name.LMI_ULTIMATE), lo, hi, rep):
            proven["lmi"] = (P, c)
            rep.rederived[Name.LMI_C] = c
    core_c = _figure(cert, Name.CORE_C)
    clipped = bool((cert.details.get("core") or {}).get("clipped"))
    if core_c is not None and clipped and not (claims.get("core") or {}).get("clipped"):
        rep.fail(Name.CORE_C, "the certificate's core is clipped to the box, its proof is not")
    elif core_c is not None and "core" in claims and "core.P" in arrays:
        if check_core(loop, arrays, claims["core"], core_c, (cert.details.get("core") or {}).get("P"),
                      _figure(cert, Name.CORE_ULTIMATE), lo, hi, rep):
            proven["core"] = (np.asarray(arrays["core.P"], dtype=np.float64), core_c)
            rep.rederived[Name.CORE_C] = core_c
    for key, fig in (("lmi", Name.LMI_C), ("core", Name.CORE_C)):  # what the report and reach read of E
        rec, value = cert.details.get(key) or {}, _figure(cert, fig)
        if value is not None and isinstance(rec, dict) and rec.get("c") is not None and rec.get("c") != value:
            rep.fail(fig, f"details.{key}.c = {rec.get('c')!r} is not the verified figure {value!r}")
    # ---- the region S = {x in box : V(x) <= rho}
    S = getattr(loop.V, "S", None)  # a quadratic V's matrix: closed forms
    region_ok = rho is not None
    if rho is not None and cert.figure(Name.RHO).get("region") is None:
        rep.unchecked.append(f"{Name.RHO}: not a certificate of the region S (this checker replays those only)")
        region_ok = False
    if rho is not None and rho0 is None:
        rep.unchecked.append(f"{Name.RHO}: {Name.RHO0} is not verified, and rho's argument starts from it")
        region_ok = False
    if region_ok:
        rho_upper = cert.figure(Name.RHO_UPPER)
        if not (math.isfinite(rho) and math.isfinite(rho0) and 0 <= rho0 <= rho):
            rep.fail(Name.RHO, f"rho0 = {rho0!r} and rho = {rho!r} are not levels 0 <= rho0 <= rho")
            region_ok = False
        elif rho > rho0 and rho_upper is not None and rho_upper.evidence.value == "falsified" \
                and isinstance(rho_upper.value, (int, float)) and rho >= float(rho_upper.value):
            # (at rho = rho0 the claim is E's invariance alone: a failure of the ring's claims at V = rho0 is none of it)
            rep.fail(Name.RHO, f"the certificate contradicts itself: verified rho = {rho!r} is not below its own falsified "
                               f"upper level {Name.RHO_UPPER} = {rho_upper.value!r} (a counterexample inside S)")
            region_ok = False
        elif rho > rho0 and not _counterexamples_outside(loop, cert, rho, rho0, lo, hi, rep):
            region_ok = False
    inner = claims.get("inner") or {}
    E = None  # the proven ellipsoid that holds {V <= rho0} (P, c)
    if region_ok:
        which = "core" if inner.get("ellipsoid") == "core" else "lmi"
        E = proven.get(which)
        if E is None:
            rep.unchecked.append(f"{Name.RHO0}: its ellipsoid, {'the proven core' if which == 'core' else 'the LMI ellipsoid'}"
                                 ", is not proven in this run")
            region_ok = False
    if region_ok:
        P, c = E
        if inner.get("closed_form") and S is not None:
            m = pd_margin(c * S - rho0 * P, 4 * 2.0**-53 * (c * np.linalg.norm(S) + rho0 * np.linalg.norm(P)))
            name = f"{Name.RHO0} = {rho0:.6g} ({{V <= rho0}} inside E, closed form)"
            if m > 0:
                rep.ok(name, f"c S - rho0 P positive definite (lambda_min >= {m:.3g})")
                rep.rederived[Name.RHO0] = rho0
            else:
                region_ok = False
                rep.fail(name, f"c S - rho0 P is not proven positive definite (margin {m:.3g})")
        elif "inner" in claims and ("inner.lo" in arrays or "inner.tree" in arrays):
            if check_stored(rep, f"{Name.RHO0} = {rho0:.6g} ({{V <= rho0}} inside E)", arrays, "inner", lo, hi,
                            _inner_judge(loop, P, c, rho0)):
                rep.rederived[Name.RHO0] = rho0
            else:
                region_ok = False
        else:
            rep.unchecked.append(f"{Name.RHO0}: no partition stored")
            region_ok = False
    if region_ok and rho > rho0:
        region_ok &= _check_faces(loop, claims, arrays, S, rho, par, rep)
        region_ok &= _check_decrease(loop, claims, arrays, S, rho, rho0, par, rep)
        if par.time == "discrete":  # a step from {V <= rho0} stays in E; E itself must lie in S
            region_ok &= ellipsoid_in_level(loop, E[0], E[1], rho, lo, hi, rep)
    if region_ok and rep.failure is None:
        rep.rederived[Name.RHO] = rho
    # ---- Proposition 2 (its default domain is the certified set minus the proven ellipsoid: after the region)
    if "margins" in claims:
        check_margins(loop, cert, claims["margins"], arrays, rep, rep.rederived, proven)
    # ---- reach: boxes entering a set proven in this run
    reach, rb = cert.details.get("reach"), cert.figure(Name.REACH_BOXES)
    if rb is not None and rb.evidence.value == "verified":
        if not isinstance(reach, dict):
            rep.unchecked.append(f"{Name.REACH_BOXES}: verified, but the certificate holds no details.reach to replay")
        else:
            targets = {"V": rho if Name.RHO in rep.rederived and rho > rho0 else None,
                       "ellipsoids": [proven[k] for k in ("core", "lmi") if k in proven]}
            passed, text, _ = check_reach(loop, reach, targets, cert.figures, lo, hi, loop.time, loop.dt,
                                          lambda H: level_bounds(loop.V, H))
            (rep.ok if passed else rep.fail)(f"{Name.REACH_BOXES} = {rb.value}", text)
            if passed:
                rep.rederived[Name.REACH_BOXES] = rb.value
    _unknown(cert, claims, rep)
    missing = [k for k, f in cert.figures.items() if f.evidence.value == "verified" and k not in rep.rederived]
    rep.unchecked += [f"{k}: verified in the certificate, not re-derived by this check" for k in missing]
    if rep.status == "valid" and (missing or rep.unchecked):
        rep.status = "incomplete"
    return _done(rep, t0)


def _counterexamples_outside(loop: Loop, cert: Certificate, rho: float, rho0: float, lo: np.ndarray, hi: np.ndarray,
                             rep: Report) -> bool:
    """Every counterexample the certificate stores for the region's claims lies outside the ring
    {x in box : rho0 <= V(x) <= rho} that verified rho says they hold on (else it contradicts itself)."""
    for k, w in enumerate(cert.counterexamples or []):
        if not isinstance(w, dict) or "Proposition 2" in str(w.get("claim", "")) or w.get("x") is None:
            continue
        try:
            x = np.asarray(w["x"], dtype=np.float64).reshape(1, lo.size)
        except (TypeError, ValueError):
            continue
        if not (np.isfinite(x).all() and ((x >= lo) & (x <= hi)).all()):
            continue
        v = loop.V(Jet(Iv(x))).v
        if v.lo[0] >= rho0 and v.hi[0] <= rho:
            rep.fail(Name.RHO, f"the certificate contradicts itself: its counterexample {k} ({w.get('claim')}) at x = "
                               f"{x[0].tolist()} has V in [{v.lo[0]:.9g}, {v.hi[0]:.9g}], inside the ring rho0 <= V <= rho")
            return False
    return True


def _check_faces(loop: Loop, claims: dict, arrays: dict, S, rho: float, par: Parameters, rep: Report) -> bool:
    """The faces at rho (continuous time; discrete time: x+ in the box, in the decrease): on each face
    of the box, V > rho or (region "invariant") the flow strictly into the box."""
    if par.time != "continuous":
        return True
    lo, hi, all_ok = par.lo, par.hi, True
    faces = {(f["dim"], f["value"]): f for f in claims.get("faces", [])}
    unrecorded = {(f["dim"], f["value"]): f for f in claims.get("faces_unrecorded", [])}
    for d in range(lo.size):
        for value, upper in ((float(lo[d]), False), (float(hi[d]), True)):
            f = faces.get((d, value))
            name = f"{Name.RHO} = {rho:.6g}: face x_{d} = {value:.6g}"
            if f is None and S is not None:  # proven in closed form: V > rho on the whole hyperplane
                m = above_on_hyperplane(S, d, value, rho)
                if m > 0:
                    rep.ok(name, f"closed form: V > rho on the hyperplane (lambda_min >= {m:.3g})")
                    continue
                if (d, value) not in unrecorded:
                    rep.fail(name, f"no partition stored and V > rho on the face is not proven in closed form ({m:.3g})")
                    return False
            if f is None and (d, value) in unrecorded:  # proven by a search whose partition is not stored
                rep.unchecked.append(f"{name} (proven by {unrecorded[(d, value)].get('method')}, not recorded)")
                all_ok = False
                continue
            if f is None:
                rep.unchecked.append(f"{name} (no partition stored)")
                all_ok = False
                continue
            if f.get("method") == cs.FACE_SLICE:  # proven on the face's ellipsoid slice (certify.check_shell)
                if par.region == "inside":
                    rep.unchecked.append(f"{name} (region 'inside' needs V > rho on the face; a slice proof proves the inflow)")
                    all_ok = False
                    continue
                if not cs.check_face_slice(rep, name, loop, S, arrays, f, d, value, upper, rho, lo, hi):
                    return False
                continue
            judge, embed, keep = _inflow_face(loop, loop.V, d, value, upper, rho, lo, hi, inflow=par.region == "invariant")
            if not check_stored(rep, name, arrays, f["key"], lo[keep], hi[keep], judge, embed):
                return False
    return all_ok


def _check_decrease(loop: Loop, claims: dict, arrays: dict, S, rho: float, rho0: float, par: Parameters,
                    rep: Report) -> bool:
    """The decrease on {rho0 <= V <= rho}: Vdot + kappa V < 0 (discrete: V(x+) < (1 - kappa) V(x), x+ in the box)."""
    lo, hi, kappa = par.lo, par.hi, par.kappa
    dec = claims.get("decrease")
    if isinstance(dec, dict) and dec.get("method") == cs.SHELL_RATIO:  # z-boxes (certify.check_shell)
        return cs.check_shell_decrease(rep, f"{Name.RHO} = {rho:.6g}: V decreases on {{rho0 <= V <= rho}} (shell proof)",
                                       loop, S, arrays, dec, rho, rho0, kappa, lo, hi)
    if dec is None:
        rep.unchecked.append(f"{Name.RHO}: the decrease partition is not stored")
        return False
    dlo, dhi = _decrease_domain(rep, arrays, lo, hi, S, rho)
    if dlo is None:
        return False
    return check_stored(rep, f"{Name.RHO} = {rho:.6g}: V decreases on {{rho0 <= V <= rho}}", arrays, "decrease",
                        dlo, dhi, _decrease_judge(loop, rho, rho0, kappa, lo, hi))


#: boxes the checker may bisect to prove E inside {V <= rho} for a V that is not quadratic (discrete time)
CONTAIN_BOXES = 100_000


def ellipsoid_in_level(loop: Loop, P: np.ndarray, c: float, rho: float, lo: np.ndarray, hi: np.ndarray, rep: Report) -> bool:
    """Discrete time: a step from a state of {V <= rho0} lands in the invariant ellipsoid E = {x^T P x <= c}
    (within the box), which must then lie in S: proven that V <= rho on E cap box. Closed form for a
    quadratic V (rho P - c S positive definite), else E's bounding box (proven in closed form) cut
    into boxes each outside E (x^T P x > c) or with V <= rho, by the checker's own bounds."""
    name = f"{Name.RHO} = {rho:.6g}: E = {{x^T P x <= {c:.6g}}} inside S (a step from {{V <= rho0}} stays in S)"
    S = getattr(loop.V, "S", None)
    if S is not None:
        m = pd_margin(rho * P - c * S, 4 * 2.0**-53 * (rho * np.linalg.norm(P) + c * np.linalg.norm(S)))
        if m > 0:
            rep.ok(name, f"closed form: rho P - c S positive definite (lambda_min >= {m:.3g})")
            return True
    n = lo.size
    try:
        diag = np.diag(np.linalg.inv(P))
    except np.linalg.LinAlgError:
        rep.fail(name, "P is singular")
        return False
    xb = None
    for widen in (1e-6, 1e-5, 1e-4, 1e-3):
        t = np.sqrt(c * np.abs(diag)) * (1 + widen)
        if all(above_on_hyperplane(P, i, s * float(t[i]), c) > 0 for i in range(n) for s in (-1.0, 1.0)):
            xb = t
            break
    if xb is None:
        rep.fail(name, "E's bounding box is not proven (P too ill-conditioned)")
        return False
    queue = [Iv(np.maximum(-xb, lo)[None, :], np.minimum(xb, hi)[None, :])]
    W = lambda x: (x.linear(P.T) * x).sum()  # noqa: E731 (x^T P x on jets)
    done = 0
    while queue:
        X = queue.pop()
        cx = _centre(X)
        outside = mean_value(W(Jet.seed(X, 1)), W(Jet(Iv(cx))).v, X, cx).lo > c
        below = level_bounds(loop.V, X).hi <= rho
        open_ = np.nonzero(~(outside | below))[0]
        done += X.lo.shape[0]
        if open_.size == 0:
            continue
        if done + 2 * open_.size > CONTAIN_BOXES:
            Y = X[open_[:1]]
            rep.fail(name, f"not proven within {CONTAIN_BOXES} boxes ({_leaf_text(Y.lo, Y.hi, 0)} open)")
            return False
        Y = X[open_]
        d = np.argmax(Y.hi - Y.lo, axis=-1)
        rows = np.arange(open_.size)
        m = 0.5 * Y.lo[rows, d] + 0.5 * Y.hi[rows, d]
        left_hi, right_lo = Y.hi.copy(), Y.lo.copy()
        left_hi[rows, d] = m
        right_lo[rows, d] = m
        queue.append(Iv(np.concatenate([Y.lo, right_lo]), np.concatenate([left_hi, Y.hi])))
    rep.ok(name, f"{done} boxes of E's bounding box, each outside E or with V <= rho")
    return True


#: the proof file's claims and the verified figures this checker has rules for; any other makes it
#: say ``incomplete``, naming it (nothing is skipped silently)
KNOWN_CLAIMS = frozenset({"lmi", "core", "inner", "faces", "faces_unrecorded", "decrease", "margins"})
KNOWN_FIGURES = frozenset({Name.LMI_C, Name.LMI_ULTIMATE, Name.CORE_C, Name.CORE_ULTIMATE, Name.RHO, Name.RHO0, Name.VERDICT,
                           Name.REACH_BOXES,
                           Name.C_DELTA_COARSE, *(Name.margin(q, "verified") for q, _ in SUP_FIGURES.values())})


def _unknown(cert: Certificate, claims: dict, rep: Report) -> bool:
    """Name every stored claim and verified figure the checker has no rule for; whether there was one."""
    names = [f"{k}: a claim of the proof file this checker has no rule for" for k in claims if k not in KNOWN_CLAIMS]
    names += [f"{k}: a verified figure this checker has no rule for" for k, f in cert.figures.items()
              if f.evidence.value == "verified" and k not in KNOWN_FIGURES]
    rep.unchecked += names
    return bool(names)


def _decrease_domain(rep: Report, arrays: dict, lo: np.ndarray, hi: np.ndarray, S: np.ndarray | None, rho: float):
    """The box the decrease partition must tile: the region's box, or (a quadratic V in continuous
    time) a smaller box around {V <= rho}, each of whose sides inside the box is proven in closed
    form not to meet {V <= rho}; (None, None) after a failure."""
    if "decrease.root" in arrays:
        dlo, dhi = (np.asarray(b, dtype=np.float64) for b in arrays["decrease.root"])
    elif "decrease.lo" not in arrays or arrays["decrease.lo"].size == 0:
        rep.fail(f"{Name.RHO} = {rho:.6g}: V decreases on {{rho0 <= V <= rho}}", "the proof file lacks its partition")
        return None, None
    else:
        dlo, dhi = arrays["decrease.lo"].min(0), arrays["decrease.hi"].max(0)
    if np.array_equal(dlo, lo) and np.array_equal(dhi, hi):
        return lo, hi
    name = f"{Name.RHO} = {rho:.6g}: {{V <= rho}} inside the decrease proof's box"
    if S is None or np.any(dlo < lo) or np.any(dhi > hi) or not (np.all(dlo < 0) and np.all(dhi > 0)):
        rep.fail(name, "the leaves do not tile the region's box (and V is not a quadratic whose level set a smaller box holds)")
        return None, None
    for d in range(lo.size):
        for side, edge in ((dlo[d], lo[d]), (dhi[d], hi[d])):
            if side != edge and not above_on_hyperplane(S, d, float(side), rho) > 0:
                rep.fail(name, f"{{V <= rho}} may reach x_{d} = {side:.9g}, outside the partition")
                return None, None
    rep.ok(name, "closed form: V > rho on every side of the partition's box inside the region's box")
    return dlo, dhi


def _done(rep: Report, t0: float) -> Report:
    rep.wall_time = perf_counter() - t0
    return rep


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m certify.check", __doc__)
    p.add_argument("certificate", help="the certificate (JSON) whose stored proof to replay")
    p.add_argument("--ckpt", help="the checkpoint it certifies (default: the recorded path); its sha256 must match")
    p.add_argument("--system", metavar="FILE.py:FUNCTION|MODULE:FUNCTION",
                   help="the plant file of a plant of your own (the checker never runs plant code a checkpoint points "
                        "at; the file's sha256 must be the certificate's identity.system_source)")
    p.add_argument("--accept-incomplete", action="store_true",
                   help="exit 0 also when the answer is 'incomplete' (every claim it checked holds, but some verified "
                        "figures were not re-derived: they are listed); 'invalid' always exits 1")
    add_common_arguments(p, progress=False)
    return p


def _main(args: argparse.Namespace) -> int:
    rep = check(args.certificate, args.ckpt, args.system)
    print(rep.text())
    print(f"({rep.wall_time:.2f} s)")
    if rep.status == "valid":
        return 0
    return 0 if rep.status == "incomplete" and args.accept_incomplete else 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_main(lambda: _main(args), threads=args.threads)


if __name__ == "__main__":
    sys.exit(main())
