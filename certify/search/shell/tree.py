"""The z-partition of the shell and face proofs: :class:`ZTree` (splits with their cuts) and bisection helpers."""

from __future__ import annotations
import numpy as np
import torch
from certify.search.bab import LEAF_BASE, TreeRecord
from certify.bounds.intervals import Interval


class ZTree:
    """The bisection tree of a z-box search whose boxes are contracted before they are bounded and
    split (this module, :mod:`certify.search.faces`), for :mod:`certify.check.claims.shell`.

    Each search box has a *tree box* T: the root, or one side of its parent's tree box cut along
    x_d at the point m where the search split the parent's *contracted* box (m is strictly inside
    it, hence inside T). The tree boxes tile the root exactly, and every z of a tree box that the
    contraction keeps (W z in B) lies in the search's box (by induction: the contraction is sound),
    so a leaf's rule, proven by the search on its contracted box, holds on the states of its tree
    box. Stored: the root, one uint8 code per node breadth-first (a split dimension, or
    :data:`certify.search.bab.LEAF_BASE` + the rule), and one float64 cut per split node, breadth-first.
    Inactive (``on`` False) every method does nothing."""

    def __init__(self, root_lo: torch.Tensor, root_hi: torch.Tensor, on: bool = True):
        self.on = on
        self.root = (root_lo.clone(), root_hi.clone())
        self.rec = TreeRecord()
        self.stack = (torch.zeros(1, dtype=torch.int64), root_lo.unsqueeze(0).clone(), root_hi.unsqueeze(0).clone())
        self.cur = self.stack
        self.cut_ids: list[torch.Tensor] = []
        self.cut_vals: list[torch.Tensor] = []
        self.closed: list[tuple] = []

    def pop(self, b: int) -> None:
        """The search took the last b boxes of its stack."""
        if self.on:
            self.cur = tuple(t[-b:] for t in self.stack)
            self.stack = tuple(t[:-b] for t in self.stack)

    def keep(self, mask: torch.Tensor) -> None:
        """The search kept the current boxes of ``mask``."""
        if self.on:
            self.cur = tuple(t[mask] for t in self.cur)

    def close(self, mask: torch.Tensor, rule: int) -> None:
        """The current boxes of ``mask`` are leaves closed by ``rule`` (they stay current)."""
        if self.on and bool(mask.any()):
            ids, lo, hi = (t[mask] for t in self.cur)
            self.rec.close(ids, torch.full(ids.shape, rule, dtype=torch.int64))
            self.closed.append((lo, hi, torch.full(ids.shape, rule, dtype=torch.int8)))

    def split(self, d: torch.Tensor, mid: torch.Tensor) -> None:
        """The current boxes were split along d (B, 1) at mid (B, 1); their children pushed (left first)."""
        if not self.on:
            return
        ids, lo, hi = self.cur
        left, right = self.rec.split(ids, d)
        self.cut_ids.append(ids)
        self.cut_vals.append(mid.reshape(-1))
        sids, slo, shi = self.stack
        self.stack = (torch.cat([sids, left, right]), torch.cat([slo, lo, lo.scatter(-1, d, mid)]),
                      torch.cat([shi, hi.scatter(-1, d, mid), hi]))

    def leaves(self) -> tuple | None:
        """(lo, hi, rule) of the tree boxes closed so far (they tile the root once the search is verified)."""
        if not self.closed:
            return None
        return tuple(torch.cat([c[k] for c in self.closed]) for k in range(3))

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(root lo, root hi, codes, cuts): codes as :meth:`TreeRecord.breadth_first`, cuts of the
        split nodes in the same breadth-first order."""
        codes = self.rec.breadth_first()
        cut = np.full(self.rec.next_id, np.nan)
        child = np.full(self.rec.next_id, -1, dtype=np.int64)
        if self.cut_ids:
            ids = torch.cat(self.cut_ids).numpy()
            cut[ids] = torch.cat(self.cut_vals).numpy()
            child[ids] = torch.cat(self.rec.children).numpy()
        out, level, pos = [], np.zeros(1, dtype=np.int64), 0
        while level.size:
            c = codes[pos:pos + level.size]
            pos += level.size
            inner = level[c < LEAF_BASE]
            out.append(cut[inner])
            level = np.stack([child[inner], child[inner] + 1], -1).reshape(-1)
        return (self.root[0].numpy().copy(), self.root[1].numpy().copy(), codes, np.concatenate(out))


def bisect_open(lo: torch.Tensor, hi: torch.Tensor, score: torch.Tensor, min_width: float, tree: ZTree,
                stuck: list, stack_lo: torch.Tensor, stack_hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One branching step of the z-box searches (shell and face slices): boxes narrower than
    ``min_width`` on every side, or whose midpoint along d = argmax score rounds onto an end, go to
    ``stuck`` (undecided); the others are halved along d and both halves pushed (left first, as
    ``tree`` records). Returns the new stack."""
    small = (hi - lo).amax(-1) < min_width
    if bool(small.any()):
        stuck.append(Interval(lo[small], hi[small]))
        lo, hi, score = lo[~small], hi[~small], score[~small]
        tree.keep(~small)
    d = score.argmax(-1, keepdim=True)
    a, z = lo.gather(-1, d), hi.gather(-1, d)
    mid = (0.5 * a + 0.5 * z).clamp(a, z)
    ok = ((mid > a) & (mid < z)).squeeze(-1)
    if bool((~ok).any()):
        stuck.append(Interval(lo[~ok], hi[~ok]))
        lo, hi, d, mid = lo[ok], hi[ok], d[ok], mid[ok]
        tree.keep(ok)
    tree.split(d, mid)
    return torch.cat([stack_lo, lo, lo.scatter(-1, d, mid)]), torch.cat([stack_hi, hi.scatter(-1, d, mid), hi])


def finish(result, stack_lo: torch.Tensor, stack_hi: torch.Tensor, stuck: list):
    """``result("verified")`` when no box is left open, else ``result("undecided", None, boxes)``."""
    parts = [Interval(stack_lo, stack_hi), *stuck]
    und = Interval(torch.cat([p.lo for p in parts]), torch.cat([p.hi for p in parts]))
    if und.shape[0] == 0:
        return result("verified")
    return result("undecided", None, und)
