"""Drivers of the shell proof: :func:`prove_shell` over one shell, :func:`prove_stacked` over a stack of shells."""

from __future__ import annotations
import math
from dataclasses import replace
from time import perf_counter
import torch
from certify.search import progress
from certify.search.decrease import Decrease
from certify.bounds.intervals import DTYPE, Interval
from certify.certificate.format import SHELL_METHOD as METHOD, SHELL_RULES
from certify.search.shell.problem import ShellProblem, ShellResult, ShellSettings
from certify.search.shell.tree import ZTree, bisect_open, finish


def _check(prop: Decrease, x: torch.Tensor, rho: float, rho0: float) -> tuple[torch.Tensor, float] | None:
    """A state of x in B with rho0 <= V <= rho and g >= 0 (plain float64), or None."""
    if x.shape[0] == 0:
        return None
    lo, hi = prop.domain.lo.reshape(-1), prop.domain.hi.reshape(-1)
    x = x[((x >= lo) & (x <= hi)).all(-1)]
    if x.shape[0] == 0:
        return None
    with torch.no_grad():
        v, g = prop.evaluate(x)
    ok = (v >= rho0) & (v <= rho) & (g >= 0)
    if not bool(ok.any()):
        return None
    i = int(torch.where(ok, g, -torch.inf).argmax())
    return x[i].clone(), float(g[i])


def prove_shell(prop: Decrease, rho: float, rho0: float, settings: ShellSettings = ShellSettings(),
                record: bool = False, problem: ShellProblem | None = None) -> ShellResult:
    """Prove or refute Vdot + kappa V < 0 (discrete: the fused V(x+) - V(x) + kappa V < 0 with x+
    in B) on {x in B : rho0 <= V(x) <= rho} for a quadratic V (module docstring). ValueError
    when the whitening does not apply. ``record``: keep the partition as a :class:`ZTree`."""
    sp = ShellProblem.of(prop, settings) if problem is None else problem
    gen = torch.Generator().manual_seed(settings.seed)
    n = prop.cl.n_x
    r0, r1 = sp.radii(rho, rho0)
    sp.use_cubic(r1 if settings.cubic else None)  # (its SOS program before the clock: the limit is the boxes')
    t0 = perf_counter()
    R = math.sqrt(r1) * (1 + 1e-12)
    n_boxes = 0
    stack_lo = torch.full((1, n), -R, dtype=DTYPE)
    stack_hi = torch.full((1, n), R, dtype=DTYPE)
    tree = ZTree(stack_lo[0], stack_hi[0], bool(record))
    stuck: list[Interval] = []

    def result(status: str, hit=None, undecided=None) -> ShellResult:
        und = 0.0
        if undecided is not None and undecided.shape[0]:
            und = float(((undecided.hi - undecided.lo) / (2 * R)).prod(-1).sum())
        done = status == "verified" and tree.on
        return ShellResult(status=status, counterexample=None if hit is None else hit[0],
                           counterexample_g=None if hit is None else hit[1], n_boxes=n_boxes,
                           undecided_fraction=und, proven_fraction=1.0 - und if status != "falsified" else 0.0,
                           wall_time=perf_counter() - t0, margin=0.0, method=METHOD, rho=rho, rho0=rho0,
                           undecided=undecided, z_leaves=tree.leaves() if tree.on else None,
                           z_tree=tree.result() if done else None, W=sp.W, delta=sp.delta, r0=r0, r1=r1,
                           cubic=sp._cubic)

    while stack_lo.shape[0] > 0:
        if n_boxes >= settings.max_boxes or perf_counter() - t0 > settings.time_limit:
            break
        b = progress.take(min(settings.batch_size, stack_lo.shape[0]))  # (the box budget: certify.search.progress)
        if b == 0:
            break
        lo, hi = stack_lo[-b:], stack_hi[-b:]
        stack_lo, stack_hi = stack_lo[:-b], stack_hi[:-b]
        tree.pop(b)
        n_boxes += b
        Z, empty = sp.contract(Interval(lo, hi), settings.contract_rounds)
        lo, hi = Z.lo, Z.hi
        tree.close(empty, SHELL_RULES["outside"])
        zmin = Interval.point(torch.where(lo > 0, lo, torch.where(hi < 0, -hi, torch.zeros_like(lo)))).square().sum(-1).lo
        zmax = Interval.point(torch.maximum(lo.abs(), hi.abs())).square().sum(-1).hi
        above = ~empty & (zmin > r1 * (1 + 1e-12))
        below = ~empty & ~above & (zmax < r0 * (1 - 1e-12))
        tree.close(above, SHELL_RULES["above"])
        tree.close(below, SHELL_RULES["below"])
        live = ~(empty | above | below)
        lo, hi = lo[live], hi[live]
        tree.keep(live)
        if lo.shape[0] == 0:
            continue
        ub, score, rule = sp.bound_rules(Interval(lo, hi), r0, r1, settings.nu)
        proven = ub < 0  # (a NaN never proves)
        for name in ("proven", "saturation"):
            tree.close(proven & (rule == SHELL_RULES[name]), SHELL_RULES[name])
        lo, hi, ub, score = lo[~proven], hi[~proven], ub[~proven], score[~proven]
        tree.keep(~proven)
        if lo.shape[0] == 0:
            continue
        # falsify: the centres, and random states in the most suspicious boxes
        zs = [0.5 * (lo + hi)]
        k = min(settings.attack_boxes, lo.shape[0])
        worst = torch.argsort(torch.nan_to_num(ub, nan=math.inf), descending=True)[:k]
        zs.append(lo[worst] + (hi[worst] - lo[worst]) * torch.rand(k, n, generator=gen, dtype=DTYPE))
        hit = _check(prop, torch.cat(zs) @ sp.Wt.T, rho, rho0)
        if hit is not None:
            return result("falsified", hit, Interval(torch.cat([stack_lo, lo]), torch.cat([stack_hi, hi])))
        stack_lo, stack_hi = bisect_open(lo, hi, score, settings.min_width * R, tree, stuck, stack_lo, stack_hi)
    return finish(result, stack_lo, stack_hi, stuck)


def stack_levels(rho0: float, rho: float, ratio: float) -> list[float]:
    """[rho0, ..., rho]: the fewest geometric levels whose consecutive ratios are <= ``ratio``
    (just [rho0, rho] for ratio inf, or rho0 <= 0)."""
    if not (rho0 > 0 and math.isfinite(ratio) and ratio > 1 and rho > ratio * rho0):
        return [rho0, rho]
    k = math.ceil(math.log(rho / rho0) / math.log(ratio) - 1e-9)
    q = (rho / rho0) ** (1.0 / k)
    return [rho0] + [rho0 * q ** i for i in range(1, k)] + [rho]


def prove_stacked(prop: Decrease, rho: float, rho0: float, settings: ShellSettings = ShellSettings(),
                  record: bool = False, problem: ShellProblem | None = None,
                  below: ShellResult | None = None) -> ShellResult:
    """The decrease on {rho0 <= V <= rho} as a stack of shells [rho_a, rho_b] (:func:`stack_levels`,
    ratios <= ``settings.stack``), each proven by :func:`prove_shell`, from the inside out: their
    union is the whole shell. A thick shell costs more than its thin parts: a box must then bound the
    decrease at every radius it spans, and the S-procedure's multiplier (|z|^2 >= r0) gains little
    where r0 is small. ``below``: a verified result for {rho0 <= V <= rho_b} (rho_b < rho, e.g. a
    lower level of certify.search.roa's search), kept as the stack's inner part, so only [rho_b, rho] is
    proven. The time and box limits of ``settings`` hold for the whole call. Returns the outermost
    shell's result with ``parts`` the inner ones (rho0 the innermost's), or the first shell that is not
    verified (its own status; the inner parts proven so far in ``parts``)."""
    sp = ShellProblem.of(prop, settings) if problem is None else problem
    parts: list = []
    if below is not None and below.status == "verified" and below.rho0 <= rho0 * (1 + 1e-12) and below.rho < rho:
        parts = [*below.parts, replace(below, parts=[], rho0=below.shell_rho0, own_rho0=None)]
        rho0 = below.rho
    levels = stack_levels(rho0, rho, settings.stack)
    if settings.cubic:  # the outermost ball's bound first: it serves every inner shell as tightly (use_cubic)
        sp.use_cubic(sp.radii(rho, levels[-2])[1])
    t0, boxes = perf_counter(), 0
    for k, (a, b) in enumerate(zip(levels[:-1], levels[1:])):
        left = replace(settings, time_limit=max(0.0, settings.time_limit - (perf_counter() - t0)),
                       max_boxes=max(0, settings.max_boxes - boxes), seed=settings.seed + k)
        r = prove_shell(prop, b, a, left, record, sp)
        boxes += r.n_boxes
        if r.status != "verified":
            return replace(r, parts=parts, n_boxes=boxes, wall_time=perf_counter() - t0)
        parts.append(r)
    return _as_stack(parts, boxes, perf_counter() - t0)


def _as_stack(parts: list, n_boxes: int, wall_time: float) -> ShellResult:
    """The verified shells ``parts`` (inside out, chained) as one result: the outermost with the inner
    ones in ``parts`` and rho0 the innermost's."""
    parts = list(parts)
    outer = parts.pop()
    return replace(outer, parts=parts, rho0=parts[0].rho0 if parts else outer.rho0, own_rho0=outer.rho0 if parts else None,
                   n_boxes=n_boxes, wall_time=wall_time)


def verified_prefix(r: ShellResult) -> ShellResult | None:
    """Of a stack that stopped at a shell it did not verify (:func:`prove_stacked`), the shells it did
    verify below it, as a verified result for {rho0 <= V <= their outer level}; None without one."""
    if r.status == "verified" or not r.parts:
        return None
    return _as_stack(r.parts, r.n_boxes, r.wall_time)
