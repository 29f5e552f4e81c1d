"""The checker's own reading of the closed loop: V and pi written again for the network types of train.nets
(:func:`network`, compared with the modules at sample states by :func:`agree`), the plant through the
checker's interval backend, and the bounds of V, Vdot and the discrete step on boxes."""

from __future__ import annotations
import pathlib
from typing import Callable
import numpy as np
import systems
from adaptcert.plumbing import UsageError, sha256
from certify.certificate.document import Certificate, proof_path
from certify.kernels import float32
from certify.kernels.arith import Iv, Jet, Kink, mean_value
from certify.kernels.quadform import P_of_record


# ---- the networks, written again over the checker's jets --------------------------------------------
def as_array(t) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def layers_of(seq) -> list:
    """An nn.Sequential of Linear / Tanh / ReLU as [(kind, W, b)]; UsageError for anything else."""
    out = []
    for m in seq:
        kind = type(m).__name__
        if kind == "Linear":
            out.append(("linear", as_array(m.weight), None if m.bias is None else as_array(m.bias)))
        elif kind in ("Tanh", "ReLU"):
            out.append((kind.lower(), None, None))
        else:
            raise UsageError(f"the checker has no rule for a {kind} layer")
    return out


def run_layers(layers: list, x: Jet) -> Jet:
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


def constant_jet(v: np.ndarray) -> Jet:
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
        phi, inv, zero, eps = layers_of(module.phi), as_array(module.inv_scale), as_array(module.zero), float(module.eps)
        if module.form not in ("plain", "pd"):
            raise UsageError(f"the checker has no rule for a LyapunovNet of form {module.form!r}")
        phi0 = None if module.form == "plain" else run_layers(phi, constant_jet(zero))

        def V(x: Jet) -> Jet:
            z = x * inv
            if phi0 is None:
                return run_layers(phi, z)[0]
            d = _minus_at_zero(run_layers(phi, z), phi0, x, zero)
            return (d * d).sum() + eps * (z * z).sum()

        return V
    if kind == "PolicyNet":
        # pi(x) = clamp(u_trim + u_scale (g(x inv) - g(zero)), u_low, u_high)
        g, inv, zero = layers_of(module.g), as_array(module.inv_scale), as_array(module.zero)
        trim, scale, lo, hi = (as_array(getattr(module, k)) for k in ("u_trim", "u_scale", "u_low", "u_high"))
        g0 = run_layers(g, constant_jet(zero))
        if not g or g[0][0] != "linear":
            def pi_plain(x: Jet, bounds=None) -> Jet:
                xs = x * inv
                return (trim + scale * _minus_at_zero(run_layers(g, xs), g0, x, zero)).clamp(lo, hi)

            return pi_plain
        W, b = g[0][1], g[0][2]

        def pi(x: Jet, bounds=None) -> Jet:
            xs = x * inv
            z = xs.linear(W, b)
            return (trim + scale * _minus_at_zero(run_layers(g[1:], z if bounds is None else _clip(z, bounds)), g0, x, zero)).clamp(lo, hi)

        # its first affine node W (x inv) + b as A x + b (A rounded: the range adds 2 eps |A| |x|)
        pi.affine = (W * inv[None, :], np.zeros(W.shape[0]) if b is None else b, True)
        return pi
    if kind == "QuadraticV":
        P = as_array(module.P)
        V = lambda x: (x.linear(P.T) * x).sum()  # noqa: E731 (x^T P x on jets)
        V.S = 0.5 * P + 0.5 * P.T  # its symmetric matrix (within 2**-53 |S| entrywise), for the closed forms
        return V
    K, trim, lo, hi = (as_array(getattr(module, k)) for k in ("K", "u_trim", "u_low", "u_high"))

    def lin(x: Jet, bounds=None) -> Jet:  # pi(x) = clamp(u_trim - K x, u_low, u_high)
        z = trim - x.linear(K)
        return (z if bounds is None else _clip(z, bounds)).clamp(lo, hi)

    lin.affine = (-K, trim, False)  # trim - K x, exact
    lin.clamp_affine = (-K, trim, lo, hi)  # pi = clamp(A x + b, lo, hi) exactly (certify.check.claims.sat)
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


def box_centre(X: Iv) -> np.ndarray:
    return np.clip(0.5 * X.lo + 0.5 * X.hi, X.lo, X.hi)


def level_bounds(V, X: Iv) -> Iv:
    """V over the boxes X (B, n): the natural enclosure intersected with the mean-value form."""
    c = box_centre(X)
    V1 = V(Jet.seed(X, 1))
    return mean_value(V1, V(Jet(Iv(c))).v, X, c)


def decrease_bounds(loop: Loop, X: Iv, kappa: float) -> tuple[Iv, Iv]:
    """(V, Vdot + kappa V) over the boxes X, continuous time (natural and mean-value forms)."""
    c = box_centre(X)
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
    c = box_centre(X)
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


def deployed_error(loop: Loop, X: Iv) -> np.ndarray:
    """Per box of X and state component, a bound on |f(x, u_deployed) - f(x, sat(pi(x)))| (certify.kernels.float32)."""
    return float32.deployed_error(loop.system, loop.xi_value, loop.u_lo, loop.u_hi, loop.u_err, X.lo, X.hi)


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
    if ident.get("lyapunov") is not None:  # V = x^T P x from pi's linearisation (certify.search.lyapunov), P as stored
        try:
            import torch  # (as the checkpoint's loader; the checker's arithmetic is numpy)

            from train.nets import QuadraticV

            V = QuadraticV(torch.as_tensor(P_of_record(ident["lyapunov"], sysm.n_x), dtype=torch.float64))
        except ValueError as e:
            raise UsageError(f"the certificate's V: {e}") from None
    lo, hi = box_of(ident, sysm.n_x)
    Vf, pif = network(V, "V"), network(ck.pi, "pi")
    agree(V, Vf, lo, hi, "V")
    agree(ck.pi, pif, lo, hi, "pi")
    loop = Loop(sysm, Vf, pif, xi, _u_bounds_of(ident, sysm))
    loop.pi_module = ck.pi  # for the float32 error bound, which reads its layers
    return loop


def box_of(ident: dict, n: int) -> tuple[np.ndarray, np.ndarray]:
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
