"""Replaying a stored bisection tree: its leaves (:func:`tree_leaves`) tile its root box by construction;
:func:`replay_tree` re-bounds every leaf by the checker's own rules."""

from __future__ import annotations
from typing import Callable
import numpy as np
from certify.kernels.arith import Iv
from certify.check.loop import box_centre
from certify.check.report import Report
from certify.certificate.format import LEAF_BASE, LEAF_RULES


#: leaf rule codes of the proof file (details.proof.rules gives them too)
ABOVE, BELOW, PROVEN, LINEAR = (LEAF_RULES[k] for k in ("above", "below", "proven", "linear"))


RULE_TEXT = {ABOVE: "'above': level > rho", BELOW: "'below': level < rho0", PROVEN: "'proven': the claim's bound < 0",
             LINEAR: "'linear': closed by the search's linear relaxations; re-proven here by the checker's own rules, "
                     "bisecting the leaf where they need it"}


#: bisection depth the checker may use below a leaf closed by the linear relaxations
LINEAR_DEPTH = 10


def by_parts(fn: Callable[[Iv], np.ndarray], X: Iv, depth: int) -> np.ndarray:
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
        ok[bad] = by_parts(fn, parts[bad], depth - 1)
    return ok[:n] & ok[n:]


def _any_rule(judge: Callable[[Iv, np.ndarray], np.ndarray], X: Iv, depth: int) -> np.ndarray:
    """Whether each box of X is closed by one of the checker's rules ('above', 'below', 'proven'),
    itself or, bisected (:func:`by_parts`), through all its parts down to ``depth``."""

    def whole(Y: Iv) -> np.ndarray:
        ok = np.zeros(Y.lo.shape[0], dtype=bool)
        for r in (ABOVE, BELOW, PROVEN):
            if not ok.all():
                ok[~ok] = judge(Y[~ok], np.full(int((~ok).sum()), r))
        return ok

    ok = whole(X)
    if not ok.all():
        ok[~ok] = by_parts(whole, X[~ok], depth)
    return ok


def with_linear(judge: Callable[[Iv, np.ndarray], np.ndarray], rules: dict) -> Callable[[Iv, np.ndarray], np.ndarray]:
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
    judge = with_linear(judge, rules)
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
                    rep.fail(claim, f"{leaf_text(lo, hi, k, embed).replace(f'leaf {k}', f'{name} {count + k}', 1)} is not "
                                    f"closed by its rule {rules.get(int(rule[k]), int(rule[k]))}")
                    return None
            count += lo.shape[0]
    except ValueError as err:
        rep.fail(claim, f"the stored tree is not a bisection of the box: {err}")
        return None
    return count


def leaf_text(lo: np.ndarray, hi: np.ndarray, i: int, embed=None) -> str:
    c = box_centre(Iv(lo[i], hi[i]))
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


def check_partition(rep: Report, claim: str, lo: np.ndarray, hi: np.ndarray, rule: np.ndarray, blo: np.ndarray,
                    bhi: np.ndarray, judge: Callable[[Iv, np.ndarray], np.ndarray], embed=None, rules: dict = RULE_TEXT,
                    batch: int = 2048) -> bool:
    """Tiling, then ``judge(boxes, rules) -> ok per leaf`` over batches; the first failure is reported."""
    judge = with_linear(judge, rules)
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
            rep.fail(claim, f"{leaf_text(lo, hi, k, embed)} is not closed by its rule {rules.get(int(rule[k]), int(rule[k]))}")
            return False
    rep.ok(claim, f"{lo.shape[0]} leaves tile the box, each closed by its rule")
    return True
