"""The controller as deployed: a sound bound on pi evaluated in float32, and what it does to f.

On the robot pi runs in float32: the state arrives rounded to float32, every layer rounds. For
the network types of train.nets (PolicyNet, LinearPolicy; their weights are float32 already, so
the certified real-arithmetic network has exactly the deployed weights) :func:`pi_error` bounds
``|pi_32(fl32(x)) - pi(x)|`` over the state box, per input, by propagating per neuron a magnitude
bound of the exact values and an error bound of the computed ones (u = 2**-24):

- the input: ``|fl32(x) - x| <= u |x|``; scaling ``x * s``: one more rounding;
- ``Linear`` (any summation order, FMA or not): ``|fl(W a + b) - (W a + b)| <= gamma_{n+2} (|W| |a| + |b|)``
  with ``gamma_k = k u / (1 - k u)``, plus ``|W| e`` for the error e already in a;
- ``tanh``: Lipschitz 1, plus its float32 error, taken as ``8 u |tanh|`` (libm/SLEEF float32 tanh is
  accurate to a few ulps: an assumption, stated in the certificate) plus ``2**-126``; ReLU is exact;
- products, sums and differences after the network: one rounding each; clamp: Lipschitz 1.

:func:`deployed_error` turns that into a bound on ``|f(x, u_32) - f(x, sat(pi(x)))|`` per state
component over boxes: ``sum_j sup |df_i / du_j| e_j``, df/du enclosed over the boxes and the
whole input box with the checker's arithmetic (:mod:`certify.kernels.arith`); the decrease proof adds
``sum_i |dV/dx_i| * that`` to each box's bound of Vdot, the face proof adds it to the flow, the
LMI step adds it to the offset |f_cl(0)|. This module imports none of the search code: the
checker recomputes everything with it.
"""

from __future__ import annotations

import numpy as np

from certify.kernels.arith import Iv, Jet  # (importing it registers its dynamics backend)

U32 = 2.0**-24
#: the float32 tanh's error, in units of u times the result (an assumption: see the module docstring)
TANH_ULPS = 8.0
TINY32 = 2.0**-126


def _g(k: int) -> float:
    return k * U32 / (1 - k * U32)


def _np(t) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def _mlp(seq, mag: np.ndarray, err: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(magnitude of the exact outputs, error of the float32 outputs) of an nn.Sequential."""
    for m in seq:
        kind = type(m).__name__
        if kind == "Linear":
            W = np.abs(_np(m.weight))
            b = np.zeros(W.shape[0]) if m.bias is None else np.abs(_np(m.bias))
            err = W @ err + _g(W.shape[1] + 2) * (W @ (mag + err) + b)
            mag = W @ mag + b
        elif kind == "Tanh":
            out = np.minimum(1.0, mag + err)
            err = err + TANH_ULPS * U32 * out + TINY32
            mag = np.minimum(1.0, mag)
        elif kind == "ReLU":
            pass
        else:
            raise ValueError(f"no float32 error rule for a {kind} layer")
    return mag, err


def pi_error(pi, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A bound on |pi_32(fl32(x)) - pi(x)| over the box [lo, hi], per input (module docstring).
    ValueError for a controller type it has no rule for."""
    xmag = np.maximum(np.abs(np.asarray(lo, dtype=np.float64)), np.abs(np.asarray(hi, dtype=np.float64)))
    xerr = U32 * xmag
    kind = type(pi).__name__
    if kind == "PolicyNet":
        s = np.abs(_np(pi.inv_scale))
        zmag = xmag * s
        zerr = xerr * s + U32 * (zmag + xerr * s)
        gm, ge = _mlp(pi.g, zmag, zerr)
        g0m, g0e = _mlp(pi.g, np.zeros_like(zmag), np.zeros_like(zmag))  # g(zero), computed by the deployed pi too
        dm, de = gm + g0m, ge + g0e
        de = de + U32 * (dm + de)  # the difference's rounding
        us, ut = np.abs(_np(pi.u_scale)), np.abs(_np(pi.u_trim))
        pe = us * de + U32 * us * (dm + de)  # u_scale * diff
        pm = us * dm
        return (pe + U32 * (ut + pm + pe)) * (1 + 1e-6) + TINY32  # + u_trim; the clamp is Lipschitz 1
    if kind == "LinearPolicy":
        K = np.abs(_np(pi.K))
        ut = np.abs(_np(pi.u_trim))
        e = K @ xerr + _g(K.shape[1] + 2) * (K @ (xmag + xerr) + ut)
        return e * (1 + 1e-6) + TINY32
    raise ValueError(f"--deploy-dtype float32 has no error rule for a controller of type {kind} "
                     "(PolicyNet and LinearPolicy have one)")


def deployed_error(system, xi: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray, u_err: np.ndarray,
                   lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per box (B, n) and state component: sum_j sup |df_i / du_j| u_err_j over the boxes [lo, hi]
    and every input in [u_lo, u_hi] (f is the plant's; the saturation is Lipschitz 1)."""
    X = Iv(np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))
    B = X.shape[0]
    m = np.asarray(u_lo).size
    Ub = Iv(np.broadcast_to(np.asarray(u_lo, dtype=np.float64), (B, m)), np.broadcast_to(np.asarray(u_hi, dtype=np.float64), (B, m)))
    Uj = Jet(Ub, Iv(np.broadcast_to(np.eye(m), (B, m, m))), None, 1)
    G = system.f(Jet(X), Uj, Jet(Iv(np.asarray(xi, dtype=np.float64)))).g  # (B, n, m)
    return (G.mag() * np.asarray(u_err, dtype=np.float64)).sum(-1) * (1 + 1e-12)  # (covers this product's rounding)
