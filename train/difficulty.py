"""Difficulty sweeps: a protocol that discriminates (issue 14, item 1).

One test plant is made harder along an *axis*, and every method is evaluated at each *level*:

  pendulum  torque  the actuator limit |u| <= u_max (N m) of the OOD plant (m, L, b) = (3, 1, 1)
            mass    the OOD plant's mass m (kg), L = 1, b = 1, at the protocol's 50 N m
  uav       factor  mass and inertia = factor x nominal (hover needs m g / 4 of each rotor's 0.16 N)
            box     the evaluation states: uniform in this fraction of the state box, at 1.5x

Methods (the same seed for every adaptation): LQR designed at the nominal xi and at the true xi
(for the UAV also the gain-scheduled LQR), and after k = 0, 1, 2, 5, 10 D-learning iterations on the
test plant: D-learning from the LQR-regressed start, transfer-and-finetune (D-learning on the
nominal plant first) and Reptile (from the meta-initialisation). One meta-checkpoint per seed
serves every level (meta-training never sees the test plant or its limit).

A changed actuator limit is a property of the plant (``System.with_input_limits``): data collection,
the safeguard's rollouts and the evaluation clip u to it. Every controller is designed as for the
protocol's plant (the LQR's Bryson weights, the networks' output scale), so at k = 0 each method runs
the very controller it runs at the protocol's limit, only through a weaker actuator.

Figures per evaluation (RK4, ``train.metrics``): the success rate (reach |x| <= 0.3 and stay to the
horizon), the mean settle step of the successful runs, and the mean steps to |x| <= 0.3 of the
runs that get there (with the count of those that do not).

The default difficulty, stated before any learned method is run and computed from LQR alone
(:func:`rule_level`): *the hardest level of the axis's fine grid at which LQR designed at the true
xi succeeds from every evaluation state, at that level and at every easier one.*
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import torch

import systems
from train import learn, lqr, metrics

#: the adaptation iteration counts every method is evaluated at (0: the start itself)
STEPS = (0, 1, 2, 5, 10)
PENDULUM_OOD = (3.0, 1.0, 1.0)
UAV_OOD_FACTOR = 1.5


@dataclass(frozen=True)
class Axis:
    """One difficulty axis: ``fine`` is the rule's LQR grid and ``levels`` the learned methods'
    levels, both ordered from easy to hard; ``valid`` (low, high, strict low) bounds a level."""

    system: str
    name: str
    label: str
    fine: tuple[float, ...]
    levels: tuple[float, ...]
    valid: tuple[float, float]


def ordered(axis: "Axis", levels) -> list[float]:
    """``levels`` from easy to hard, in the direction of the axis's fine grid."""
    down = len(axis.fine) > 1 and axis.fine[1] < axis.fine[0]
    return sorted(levels, reverse=down)


def _grid(lo: float, hi: float, step: float) -> tuple[float, ...]:
    n = int(round(abs(hi - lo) / step))
    return tuple(round(lo + math.copysign(step, hi - lo) * i, 6) for i in range(n + 1))


AXES: dict[str, tuple[Axis, ...]] = {
    "pendulum": (
        Axis("pendulum", "torque", "torque limit (N m)", _grid(50.0, 20.0, 0.5), (50.0, 27.0), (0.0, math.inf)),
        Axis("pendulum", "mass", "OOD mass m (kg)", _grid(3.0, 6.0, 0.1), (3.0, 6.0), (0.0, math.inf)),
    ),
    "uav": (
        Axis("uav", "factor", "mass and inertia factor", _grid(1.5, 2.45, 0.05), (1.5, 2.4), (0.0, math.inf)),
        Axis("uav", "box", "initial-state box fraction (at 1.5x)", _grid(0.25, 1.0, 0.25), (0.25, 0.5, 0.75, 1.0), (0.0, 1.0)),
    ),
}
#: --quick: a few levels, so that a smoke test (and experiments.run --quick) takes seconds
QUICK_AXES = {
    "pendulum": {"torque": ((50.0, 30.0, 25.0), (50.0,)), "mass": ((3.0, 6.0), (6.0,))},
    "uav": {"factor": ((1.5, 2.4), (1.5,)), "box": ((0.5, 1.0), (1.0,))},
}


@dataclass(frozen=True)
class SweepSettings:
    """What one sweep runs: the plant, the adaptation counts, each axis's learned levels
    (None: ``AXES``' defaults), the meta-iterations of Reptile (None: the protocol's), training
    setting overrides as ``train.run --set`` takes them (e.g. "dlearning.d_steps=500"), the
    pendulum's evaluation grid (n x n on |theta|, |theta_dot| <= 2) and the quick preset."""

    system: str = "pendulum"
    steps: tuple[int, ...] = STEPS
    levels: dict[str, tuple[float, ...]] = field(default_factory=dict)
    meta_iterations: int | None = None
    overrides: tuple[str, ...] = ()
    grid: int = 11
    quick: bool = False

    def axes(self) -> tuple[Axis, ...]:
        """The axes with their fine grids and learned levels (overrides and the quick preset applied)."""
        out = []
        for ax in AXES[self.system]:
            if self.quick:
                fine, levels = QUICK_AXES[self.system][ax.name]
                ax = dataclasses.replace(ax, fine=fine, levels=levels)
            if ax.name in self.levels:
                ax = dataclasses.replace(ax, levels=tuple(self.levels[ax.name]))
            out.append(ax)
        return tuple(out)


def check_settings(s: SweepSettings) -> None:
    """ValueError naming the first bad field (an unknown axis, a level out of range, a bad count)."""
    if s.system not in AXES:
        raise ValueError(f"no difficulty sweep for system {s.system!r}; known: {', '.join(AXES)}")
    names = {ax.name: ax for ax in AXES[s.system]}
    for name, levels in s.levels.items():
        if name not in names:
            raise ValueError(f"unknown axis {name!r} of {s.system}; known: {', '.join(names)}")
        lo, hi = names[name].valid
        if not levels:
            raise ValueError(f"axis {name}: give at least one level")
        for v in levels:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo < v <= hi):
                raise ValueError(f"axis {name}: level {v!r} must be a number in ({lo:g}, {hi:g}]")
    if not s.steps or any(int(k) != k or k < 0 for k in s.steps):
        raise ValueError("steps must be non-negative integers")
    if s.meta_iterations is not None and s.meta_iterations < 0:
        raise ValueError("meta_iterations must be >= 0")
    if s.grid < 2:
        raise ValueError("grid must be >= 2")
    train_settings(s.system, 0, s)  # the overrides (SettingsError, a ValueError, names the setting)


# ----------------------------------------------------------------------------- tasks


@dataclass(frozen=True)
class Task:
    """One level of one axis: the plant (its actuator limits), the task's xi and the evaluation states."""

    plant: systems.System
    xi: torch.Tensor
    x0: torch.Tensor

    def adapt_key(self) -> tuple:
        """Tasks with the same key share their adaptation runs (same plant limits and xi)."""
        return (tuple(self.plant.u_low.tolist()), tuple(self.plant.u_high.tolist()), tuple(self.xi.tolist()))


def box_states(system: systems.System, fraction: float, n: int = metrics.EVAL_COUNT) -> torch.Tensor:
    """n states uniform in ``fraction`` of the state box, with the protocol's evaluation seed:
    x = fraction (lo + (hi - lo) r), r ~ U[0, 1]^n_x (fraction 0.5 is ``metrics.evaluation_states``)."""
    lo, hi = system.box
    r = torch.rand(n, system.n_x, generator=torch.Generator().manual_seed(metrics.EVAL_SEED), dtype=torch.float64)
    return fraction * (lo + (hi - lo) * r)


def task(axis: Axis, level: float, grid: int = 11) -> Task:
    """The plant, xi and evaluation states of ``axis`` at ``level`` (module docstring)."""
    sysm = systems.get(axis.system)
    if axis.system == "pendulum":
        x0 = metrics.grid_states(sysm, [2.0, 2.0], grid)
        if axis.name == "torque":
            return Task(sysm.with_input_limits([-level], [level]), torch.tensor(PENDULUM_OOD, dtype=torch.float64), x0)
        return Task(sysm, sysm.xi(m=level, L=PENDULUM_OOD[1], b=PENDULUM_OOD[2]), x0)
    if axis.name == "factor":
        return Task(sysm, sysm.params.nominal * level, box_states(sysm, metrics.EVAL_BOX_FRACTION))
    return Task(sysm, sysm.params.nominal * UAV_OOD_FACTOR, box_states(sysm, level))


def figures(plant: systems.System, policy, xi: torch.Tensor, x0: torch.Tensor) -> dict:
    """Success rate, mean settle step (successful runs), mean steps to |x| <= 0.3 of the runs that
    get there and the number that do not (RK4 on ``plant``, its actuator limits)."""
    ev = metrics.evaluate(plant, policy, xi, x0)
    reached = [s for s in ev.steps[metrics.SUCCESS_RADIUS] if s is not None]
    return {**metrics.summary(ev), "mean_steps": statistics.mean(reached) if reached else None,
            "not_converged": len(ev.settle) - len(reached)}


def lqr_figures(t: Task, scheduled: bool = True) -> dict:
    """LQR designed at the nominal and at the true xi (UAV, ``scheduled``: also gain-scheduled), on the task's plant."""
    sysm = systems.get(t.plant.name)  # designed for the protocol's plant (module docstring)
    pi_nom, _ = lqr.controller(sysm, t.xi)
    pi_true, _ = lqr.controller(sysm, t.xi, design_xi=t.xi)
    out = {"lqr_nominal": figures(t.plant, pi_nom, t.xi, t.x0), "lqr_true": figures(t.plant, pi_true, t.xi, t.x0)}
    if sysm.name == "uav" and scheduled:
        out["lqr_scheduled"] = figures(t.plant, lqr.GainScheduledLQR(sysm, m=float(t.xi[0])), t.xi, t.x0)
    return out


# ----------------------------------------------------------------------------- the rule


def rule_level(levels: Sequence[float], success: Sequence[float]) -> float | None:
    """The default difficulty: with ``levels`` ordered from easy to hard and ``success`` LQR's (true
    xi) success rates there, the last level before the first with success < 1 (every easier level
    succeeds too); None when the easiest level already fails."""
    if len(levels) != len(success) or not levels:
        raise ValueError("levels and success must be non-empty and of the same length")
    best = None
    for level, s in zip(levels, success):
        if s < 1.0:
            break
        best = level
    return best


def lqr_rule(axis: Axis, grid: int = 11) -> dict:
    """LQR (nominal and true xi) success on the axis's fine grid and the level :func:`rule_level` picks."""
    rows = []
    for level in axis.fine:
        f = lqr_figures(task(axis, level, grid), scheduled=False)
        rows.append({"level": level, **{k: v["success_rate"] for k, v in f.items()}})
    default = rule_level([r["level"] for r in rows], [r["lqr_true"] for r in rows])
    return {"axis": axis.name, "rule": RULE, "fine": rows, "default": default}


RULE = ("the hardest level of the fine grid at which LQR designed at the true xi succeeds from every "
        "evaluation state, at that level and at every easier one (computed from LQR alone, before any learned method)")


def rules(s: SweepSettings) -> dict[str, dict]:
    return {ax.name: lqr_rule(ax, s.grid) for ax in s.axes()}


# ----------------------------------------------------------------------------- learning


def adapt_curve(start, plant: systems.System, xi: torch.Tensor, steps: Sequence[int], seed: int,
                evaluate: Callable[[torch.nn.Module], Any]) -> dict[int, Any]:
    """{k: evaluate(pi_k)} along K' = max(steps) D-learning iterations on (plant, xi) from the
    checkpoint ``start``, as ``learn.adapt`` runs them (same seed, same settings), except that the
    data, the safeguard and the evaluation see ``plant``'s actuator limits while the networks keep
    their design input range (module docstring). pi_k carries the task's trim."""
    fam, base = learn.family_of(start)
    fam.system = plant
    settings = dataclasses.replace(base, seed=seed)
    state = learn.RunState(theta=learn.theta_of(fam, start), generator=torch.Generator().manual_seed(seed))
    out: dict[int, Any] = {}

    def record(st, _rec=None):
        if st.done in steps:
            out[st.done] = evaluate(fam.module("pi", st.theta["pi"], plant.u_eq(xi)))

    record(state)
    learn.run_units(state, max(steps), lambda st: learn.dlearning_step(fam, st, xi, settings), record)
    return out


def train_settings(system: str, seed: int, s: SweepSettings):
    from train.settings import apply_overrides, for_system, quick as quick_preset

    st = for_system(system, seed=seed)
    st = quick_preset(st) if s.quick else st
    if s.meta_iterations is not None:
        st.reptile = dataclasses.replace(st.reptile, meta_iterations=s.meta_iterations)
    return apply_overrides(st, list(s.overrides))


METHODS = ("reptile", "dlearning", "transfer")


def levels_of(s: SweepSettings, defaults: dict[str, float | None]) -> dict[str, list[float]]:
    """Each axis's learned levels with the rule's default added, from easy to hard."""
    return {ax.name: ordered(ax, set(ax.levels) | ({defaults.get(ax.name)} - {None})) for ax in s.axes()}


def sweep_seed(seed: int, s: SweepSettings, defaults: dict[str, float | None] | None = None,
               log: Callable[[str], None] = lambda _m: None) -> dict:
    """One seed of a sweep: meta-train once, then every method at every level of every axis (the
    rule's default level added to each axis's levels). ``defaults``: {axis: level} from
    :func:`rules` (computed here when None)."""
    t0 = time.perf_counter()
    if defaults is None:
        defaults = {k: r["default"] for k, r in rules(s).items()}
    st = train_settings(s.system, seed, s)
    meta = learn.meta_train(st)
    meta_seconds = time.perf_counter() - t0
    starts = {"reptile": meta,
              "transfer": learn.dlearning(dataclasses.replace(st, iterations=max(s.steps))),  # on the nominal plant
              "dlearning": learn.dlearning(dataclasses.replace(st, iterations=0))}  # the LQR-regressed start
    log(f"seed {seed}: meta-training and starts took {time.perf_counter() - t0:.0f} s")
    levels = levels_of(s, defaults)
    tasks = {(ax.name, lv): task(ax, lv, s.grid) for ax in s.axes() for lv in levels[ax.name]}
    groups: dict[tuple, list] = {}
    for key, t in tasks.items():
        groups.setdefault(t.adapt_key(), []).append(key)
    curves: dict[tuple, dict] = {}
    for members in groups.values():
        t = tasks[members[0]]
        # members with the same evaluation states (box 0.5 is the factor axis's 1.5x) are evaluated once
        same = {m: tasks[m].x0.numpy().tobytes() for m in members}
        evals = {x0: tasks[m] for m, x0 in reversed(list(same.items()))}
        for method, start in starts.items():
            t1 = time.perf_counter()
            curve = adapt_curve(start, t.plant, t.xi, s.steps, seed,
                                lambda pi: {x0: figures(tt.plant, pi, tt.xi, tt.x0) for x0, tt in evals.items()})
            for m in members:
                curves.setdefault(m, {})[method] = {k: v[same[m]] for k, v in curve.items()}
            log(f"seed {seed}: {method} at {', '.join(f'{a}={v:g}' for a, v in members)}: {time.perf_counter() - t1:.0f} s")
    axes = {}
    for ax in s.axes():
        rows = [{"level": lv, **lqr_figures(tasks[(ax.name, lv)]), **curves[(ax.name, lv)]} for lv in levels[ax.name]]
        axes[ax.name] = {"label": ax.label, "default": defaults.get(ax.name), "rows": rows}
    return {"system": s.system, "seed": seed, "steps": list(s.steps), "meta_iterations": st.reptile.meta_iterations,
            "overrides": list(s.overrides),
            "meta_seconds": meta_seconds, "seconds": time.perf_counter() - t0, "axes": axes}


# ----------------------------------------------------------------------------- summary


def _ms(values) -> str:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    miss = len(list(values)) - len(vals)
    if not vals:
        return "n/a"
    text = f"{statistics.mean(vals):.3g}" + (f" +- {statistics.stdev(vals):.2g}" if len(vals) > 1 else "")
    return text + (f" ({miss} n/a)" if miss else "")


def _at(d: dict, k: int):
    return d.get(k, d.get(str(k)))


def summarise(result: dict) -> str:
    """The sweep as text: per axis the rule's default, and per level the success rate (mean +- sd
    over seeds) of LQR and of every method at every k; the mean settle step in brackets."""
    seeds = result["seeds"]
    lines = [f"{seeds[0]['system']} difficulty sweep, seeds {[r['seed'] for r in seeds]}, mean +- sd over seeds; "
             f"success rate [mean settle step of the successful runs]", f"rule: {RULE}"]
    steps = seeds[0]["steps"]
    for name, rule in result["rules"].items():
        ax0 = seeds[0]["axes"][name]
        lines.append(f"\naxis {name} ({ax0['label']}): default {rule['default']} by the rule "
                     f"(LQR true-xi success on the fine grid: "
                     + ", ".join(f"{r['level']:g}:{r['lqr_true']:.2f}" for r in rule["fine"] if r["lqr_true"] < 1.0)[:200] + " ...)")
        for i, row in enumerate(ax0["rows"]):
            mark = "  <- default" if row["level"] == rule["default"] else ""
            lines.append(f"  level {row['level']:g}{mark}")
            for base in ("lqr_nominal", "lqr_true", "lqr_scheduled"):
                if base in row:
                    figs = [r["axes"][name]["rows"][i][base] for r in seeds]
                    lines.append(f"    {base:<14} {_ms([f['success_rate'] for f in figs])} [{_ms([f['mean_settle_steps'] for f in figs])}]")
            lines.append("    k    " + "".join(f"{m:>30}" for m in METHODS))
            for k in steps:
                cells = []
                for m in METHODS:
                    figs = [_at(r["axes"][name]["rows"][i][m], k) for r in seeds]
                    cells.append(f"{_ms([f['success_rate'] for f in figs]) + ' [' + _ms([f['mean_settle_steps'] for f in figs]) + ']':>30}")
                lines.append(f"    {k:<4} " + "".join(cells))
    return "\n".join(lines)
