"""The arb-ball verdict the independent oracles share (python-flint; import it only after
``pytest.importorskip("flint")``)."""

from __future__ import annotations

from flint import arb


def verdict(lo: float, hi: float, candidates: list) -> bool | None:
    """True if lo <= c <= hi for every ball c, False if some c is certainly outside, None if
    undecided at this precision (a float64 bound is an exact rational, so ``arb(lo)`` is exact)."""
    result = True
    for c in candidates:
        for below, above in ((arb(lo), c), (c, arb(hi))):
            if bool(below <= above):
                continue
            if bool(below > above):
                return False
            result = None
    return result
