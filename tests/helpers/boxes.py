"""Random boxes, samples in them and containment (float64), for the soundness tests of the bounds."""

from __future__ import annotations

import torch

from certify.bounds.intervals import Interval

D64 = torch.float64


def inside(iv: Interval, v: torch.Tensor) -> bool:
    """Every value of v lies in iv (exactly: no tolerance)."""
    return bool(((iv.lo <= v) & (v <= iv.hi)).all())


def samples_in(box: Interval, n: int, gen: torch.Generator) -> torch.Tensor:
    """n uniform samples in each box plus its two extreme corners: (n + 2, *box.shape)."""
    r = torch.rand(n, *box.shape, generator=gen, dtype=D64)
    pts = torch.minimum(torch.maximum(box.lo + (box.hi - box.lo) * r, box.lo), box.hi)  # rounding may overshoot
    return torch.cat([pts, box.lo.unsqueeze(0), box.hi.unsqueeze(0)])


def random_boxes(lo: torch.Tensor, hi: torch.Tensor, n: int, rel_width: float, gen: torch.Generator) -> Interval:
    """n boxes in [lo, hi], centres uniform, half-widths uniform up to rel_width / 2 of the range."""
    c = lo + (hi - lo) * torch.rand(n, lo.numel(), generator=gen, dtype=D64)
    half = 0.5 * rel_width * (hi - lo) * torch.rand(n, lo.numel(), generator=gen, dtype=D64)
    return Interval(torch.maximum(c - half, lo), torch.minimum(c + half, hi))
