"""Small sound kernels of the shell proof: outward-rounded Frobenius norms, interval matrix products,
the sup of a parabola over an interval, lambda_max upper bounds."""

from __future__ import annotations
import math
import numpy as np
import torch
from certify.bounds.intervals import DTYPE, Interval, einsum, up
from certify.bounds.jets import Jet


def fro_up(a: torch.Tensor) -> float:
    """An upper bound on the Frobenius norm of a (float rounding covered by a relative 1e-12)."""
    return float(torch.sqrt((a * a).sum())) * (1 + 1e-12) + 1e-300


def ipoint(a) -> Interval:
    return Interval.point(torch.as_tensor(np.asarray(a), dtype=DTYPE))


def imatmul(a: Interval, b: Interval) -> Interval:
    """Interval matrix product a @ b over the last two dimensions (outward rounded, in
    midpoint-radius form: :func:`certify.bounds.intervals.einsum`)."""
    return einsum("...ij,...jk->...ik", a, b)


def parabola_sup(a: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, p_lo: torch.Tensor, p_hi: torch.Tensor) -> torch.Tensor:
    """An upper bound (rounded up) on sup a t^2 + 2 t p over t in [lo, hi], p in [p_lo, p_hi].

    Linear in p: t >= 0 takes p_hi, t <= 0 takes p_lo. For a fixed p the parabola on an interval
    peaks at an end point or, when a < 0 and the vertex -p / a may lie inside, at the vertex with
    value p^2 / (-a) (which bounds the whole parabola)."""
    out = torch.full(lo.shape, -math.inf, dtype=DTYPE)
    Ai = Interval.point(a)
    concave = a < 0
    safe = Interval.point(torch.where(concave, a, torch.full_like(a, -1.0)))
    for s, t, p in ((lo.clamp(min=0.0), hi, p_hi), (lo, hi.clamp(max=0.0), p_lo)):
        P = Interval.point(p)
        best = torch.full(lo.shape, -math.inf, dtype=DTYPE)
        for e in (s, t):
            E = Interval.point(e)
            best = torch.maximum(best, (Ai * E.square() + 2.0 * E * P).hi)
        v = -P / safe  # the vertex, enclosed
        vertex_in = concave & (v.hi >= s) & (v.lo <= t)
        peak = (P.square() / -safe).hi
        best = torch.where(vertex_in, torch.maximum(best, peak), best)
        out = torch.where(s <= t, torch.maximum(out, best), out)
    return out


def lambda_max_up(Mi: Interval) -> torch.Tensor:
    """Per batch element, an upper bound on max(0, lambda_max) of every symmetric matrix in the
    interval matrix Mi (..., n, n): the computed lambda_max of the symmetrised centre, plus a
    backward-error margin 1e3 n eps |centre|_F (the eigensolver is backward stable), plus the
    radius' Frobenius norm (Weyl). +inf where the centre is not finite or eigvalsh fails."""
    n = Mi.shape[-1]
    C = Mi.mid
    C = 0.5 * (C + C.transpose(-1, -2))
    rad = up(torch.maximum(Mi.hi - Mi.mid, Mi.mid - Mi.lo))
    fro_c = torch.sqrt((C * C).sum((-2, -1)))
    fro_r = torch.sqrt((rad * rad).sum((-2, -1)))
    ok = torch.isfinite(fro_c) & torch.isfinite(fro_r)
    lam = torch.full(fro_c.shape, math.inf, dtype=DTYPE)
    if bool(ok.any()):
        try:
            lam[ok] = torch.linalg.eigvalsh(C[ok])[..., -1]
        except RuntimeError:  # (torch's LinAlgError): no eigenvalues, no bound
            return torch.full(fro_c.shape, math.inf, dtype=DTYPE)
    return up(lam.clamp(min=0.0) + (1e3 * n * 2.0**-52 * fro_c + fro_r) * (1 + 1e-12))


def clip_range(rng: Interval):
    """v -> v with its value clipped to the per-box range rng (never inverted: a box whose value
    range misses rng holds no state of W Z, so any value is sound for it)."""

    def clip(iv: Interval) -> Interval:
        lo, hi = rng.lo.reshape(iv.lo.shape), rng.hi.reshape(iv.hi.shape)
        return Interval(torch.minimum(torch.maximum(iv.lo, lo), hi), torch.maximum(torch.minimum(iv.hi, hi), lo))

    def fn(v):
        if isinstance(v, Jet):
            return v.with_val(clip(v.val))
        return clip(v) if isinstance(v, Interval) else v

    return fn


def judge_rows(judge: tuple | None, rows: torch.Tensor) -> tuple | None:
    """ShellProblem._second_order's ``judge`` for a subset of its boxes."""
    return None if judge is None else (*judge[:3], judge[3][rows])


def scatter_rows(t, mask: torch.Tensor, fill: float):
    """A per-box value t computed on the boxes of ``mask`` spread back to all boxes (``fill``
    elsewhere: a bound that proves nothing)."""
    if isinstance(t, Interval):
        lo = torch.full((mask.shape[0], *t.shape[1:]), -fill, dtype=DTYPE)
        hi = torch.full((mask.shape[0], *t.shape[1:]), fill, dtype=DTYPE)
        lo[mask], hi[mask] = t.lo, t.hi
        return Interval(lo, hi)
    out = torch.full((mask.shape[0], *t.shape[1:]), fill, dtype=DTYPE)
    out[mask] = t
    return out
