"""The learning pipelines: Reptile-D-learning meta-training, plain D-learning, adaptation, LQR.

Reptile (DESIGN section 1): each meta-iteration samples N tasks xi_j ~ p(Xi), runs K D-learning
iterations on copies of Theta = {theta_V, psi_D, phi}, and moves
``Theta <- Theta + eps * mean_j(Theta_j^K - Theta)`` with separate rates eps_V, eps_D, eps_pi.
Adaptation runs K' D-learning iterations on one task from a checkpoint's parameters.

Every pipeline is a loop of *units* (meta-iterations, or D-learning iterations) over a
:class:`RunState` holding the parameters, the random generator and the history, so that a long
run can be saved every few units and resumed exactly.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable

import torch

import systems
from train import lqr, metrics
from train.checkpoint import Checkpoint
from train.dlearning import Family, Theta, iteration, pretrain_policy, rollout_success, sample_states, stack, unstack
from train.nets import train_dtype
from train.settings import ReptileSettings, SettingsError, TrainSettings, to_dict

RATES = {"V": "eps_V", "D": "eps_D", "pi": "eps_pi"}


@dataclass
class RunState:
    """Everything a loop needs to continue: parameters, generator state, units done, history."""

    theta: Theta
    generator: torch.Generator
    done: int = 0
    history: list[dict] = field(default_factory=list)
    #: meta-validation selection (reptile.select_tasks): the kept iterate {"unit", "score", "theta"}
    best: dict | None = None

    def to_payload(self) -> dict:
        return {"theta": self.theta, "generator": self.generator.get_state(), "done": self.done, "history": self.history,
                "best": self.best}

    @classmethod
    def from_payload(cls, data: dict) -> "RunState":
        gen = torch.Generator()
        gen.set_state(data["generator"])
        return cls(theta=data["theta"], generator=gen, done=int(data["done"]), history=list(data["history"]),
                   best=data.get("best"))


def initial_state(settings: TrainSettings) -> tuple[Family, RunState]:
    """Fresh networks (seeded), pi regressed onto the nominal LQR controller."""
    sysm = systems.get(settings.system)
    fam = Family(sysm, settings.nets, seed=settings.seed)
    gen = torch.Generator().manual_seed(settings.seed)
    theta = fam.initial_theta()
    if settings.pretrain_steps > 0:
        K, _ = lqr.design(sysm)
        pretrain_policy(fam, theta, torch.tensor(K), settings.pretrain_steps, gen)
    return fam, RunState(theta=theta, generator=gen)


def reptile_update(theta: Theta, adapted: Theta, rates: ReptileSettings) -> Theta:
    """Theta + eps * mean_j(Theta_j - Theta), eps per network; ``adapted`` is stacked over j."""
    out: Theta = {}
    for net, params in theta.items():
        eps = getattr(rates, RATES[net])
        out[net] = {p: v + eps * (adapted[net][p].detach().mean(0) - v) for p, v in params.items()}
    return out


def check_guard(settings: TrainSettings) -> None:
    """SettingsError unless the guarded meta-update (reptile.guard) has a rollout horizon."""
    if settings.reptile.guard and settings.dlearning.pi_check_steps <= 0:
        raise SettingsError("reptile.guard needs dlearning.pi_check_steps > 0 (the rollout horizon)")


def guarded_update(fam: Family, theta: Theta, adapted: Theta, xis: torch.Tensor, settings: TrainSettings,
                   gen: torch.Generator) -> tuple[Theta, float, tuple[int, int]]:
    """:func:`reptile_update` with the policy's meta-step checked on the sampled tasks (reptile.guard).

    The candidates phi + alpha eps_pi mean_j(phi_j - phi), alpha = 1, 1/2, .., 2^-pi_check_backtracks,
    are rolled out (``rollout_success``: dlearning.pi_check_steps Euler steps of each task xi_j's
    plant from the same pi_check_states states in pi_check_scale of the box, per task); the first
    whose number of successful rollouts, summed over the tasks, is at least the old phi's is kept,
    else alpha = 0. V and D take their Reptile step either way. Returns the new Theta, alpha and
    (old successes, kept candidate's successes).
    """
    check_guard(settings)
    s = settings.dlearning
    new = reptile_update(theta, adapted, settings.reptile)
    N = len(xis)
    buf = fam.buffers(fam.system.u_eq(xis))["pi"]
    xi32 = xis.to(train_dtype())[:, None, :]
    x0 = sample_states(fam.system, N, s.pi_check_states, gen, s.pi_check_scale)

    def successes(pi: dict[str, torch.Tensor]) -> int:
        tasks = {k: v.unsqueeze(0).expand(N, *v.shape) for k, v in pi.items()}
        return int((rollout_success(fam, tasks, buf, x0, xi32, s.pi_check_steps) * s.pi_check_states).round().sum())

    old = theta["pi"]
    base = successes(old)
    for j in range(s.pi_check_backtracks + 1):
        a = 0.5**j
        cand = new["pi"] if j == 0 else {k: v + a * (new["pi"][k] - v) for k, v in old.items()}
        got = successes(cand)
        if got >= base:
            return {**new, "pi": cand}, a, (base, got)
    return {**new, "pi": {k: v.clone() for k, v in old.items()}}, 0.0, (base, base)


#: the validation generator's seed is the run's seed plus this (training draws from the run's seed)
SELECT_SEED_OFFSET = 7919


@dataclass
class Validation:
    """Held-out tasks of meta-validation selection (reptile.select_*): xis ~ p(Xi), states x0.

    Both are drawn once from their own generator (seed + SELECT_SEED_OFFSET): xis from the training
    distribution p(Xi) (``ParamSpace.sample``), x0 (B, n_x) float64 uniform in select_scale of the
    state box; the plant's test configurations (``params.ood``) are never drawn on purpose.
    """

    xis: torch.Tensor
    x0: torch.Tensor
    horizon: int

    @classmethod
    def of(cls, system: systems.System, settings: TrainSettings) -> "Validation":
        r = settings.reptile
        gen = torch.Generator().manual_seed(settings.seed + SELECT_SEED_OFFSET)
        xis = system.params.sample(r.select_tasks, gen)
        lo, hi = system.box
        u = torch.rand(r.select_states, system.n_x, generator=gen, dtype=torch.float64)
        return cls(xis=xis, x0=r.select_scale * (lo + (hi - lo) * u), horizon=r.select_horizon or system.horizon)

    def score(self, fam: Family, theta_pi: dict[str, torch.Tensor], per_task: bool = False) -> tuple[float, float]:
        """(primary, secondary), compared in that order, lower is better, of the meta pi on the tasks.

        The runs are ``metrics.evaluate``'s (RK4 in float64 from x0 on each task xi_j, pi trimmed
        for xi_j), all tasks in one batch. With a plant metric m (``System.metric_fn``; the car's
        tracking error): (mean_{j,b} m_jb, 0), infinite when a run diverges. Without: (1 - the share
        of runs that settle, the mean settle step of those that do, infinite when none does).
        ``per_task``: theta_pi is stacked over the tasks, task j run under its own pi_j.
        """
        sysm = fam.system
        N, B = len(self.xis), len(self.x0)
        u_trim = sysm.u_eq(self.xis).to(train_dtype())
        if per_task:
            buf = fam.buffers(u_trim)["pi"]

            def pi(x: torch.Tensor) -> torch.Tensor:
                return fam.call("pi", theta_pi, buf, x)
        else:
            pi = fam.module("pi", theta_pi)
            pi.u_trim = u_trim[:, None, :]  # the buffer, per task, broadcast over the states

        def pi64(x: torch.Tensor) -> torch.Tensor:
            with torch.no_grad():
                return pi(x.to(train_dtype())).double()

        r = sysm.rollout(pi64, self.x0.expand(N, B, sysm.n_x), self.xis[:, None, :], horizon=self.horizon)
        x = torch.nan_to_num(r.x, nan=float("inf")).reshape(-1, N * B, sysm.n_x)
        if sysm.metric_fn is not None:
            errors = sysm.metric_fn(x)
            return (float(errors.mean()) if bool(torch.isfinite(errors).all()) else float("inf"), 0.0)
        settled = [s for s in metrics.settle_steps(x) if s is not None]
        return (1.0 - len(settled) / (N * B), sum(settled) / len(settled) if settled else float("inf"))


def select(best: dict | None, unit: int, score: tuple[float, float], theta: Theta) -> dict:
    """The kept iterate after scoring iterate ``unit``: it replaces ``best`` only when strictly lower."""
    if best is not None and not tuple(score) < tuple(best["score"]):
        return best
    return {"unit": unit, "score": list(score), "theta": {n: {k: v.detach().clone() for k, v in d.items()} for n, d in theta.items()}}


def _inner_loops(fam: Family, theta: Theta, xis: torch.Tensor, settings: TrainSettings, gen: torch.Generator) -> tuple[Theta, list]:
    """K D-learning iterations from theta on each task of xis; batched or one task at a time."""
    dl, K = settings.dlearning, settings.reptile.inner
    u_trim = fam.system.u_eq(xis)
    if settings.reptile.batched:
        T = stack(theta, len(xis))
        stats = [iteration(fam, T, xis, u_trim, dl, gen) for _ in range(K)]
        return T, stats
    finals, stats = [], []
    for j in range(len(xis)):
        Tj = stack(theta, 1)
        stats += [iteration(fam, Tj, xis[j : j + 1], u_trim[j : j + 1], dl, gen) for _ in range(K)]
        finals.append(Tj)
    T = {net: {p: torch.cat([f[net][p] for f in finals]) for p in theta[net]} for net in theta}
    return T, stats


def meta_step(fam: Family, state: RunState, settings: TrainSettings) -> dict:
    """One Reptile meta-iteration (in place on ``state``); returns its record."""
    t0 = time.perf_counter()
    xis = fam.system.params.sample(settings.reptile.tasks, state.generator)
    adapted, stats = _inner_loops(fam, state.theta, xis, settings, state.generator)
    guard = None
    if settings.reptile.guard:
        state.theta, alpha, counts = guarded_update(fam, state.theta, adapted, xis, settings, state.generator)
        guard = {"pi_meta_step_kept": alpha, "guard_successes": list(counts)}
    else:
        state.theta = reptile_update(state.theta, adapted, settings.reptile)
    n = len(stats)
    return {
        "unit": state.done,
        "loss_V": sum(s.loss_V for s in stats) / n / len(xis),
        "loss_D": sum(s.loss_D for s in stats) / n / len(xis),
        "loss_pi": sum(s.loss_pi for s in stats) / n / len(xis),
        "seconds": time.perf_counter() - t0,
        **(guard or {}),
    }


def dlearning_step(fam: Family, state: RunState, xi: torch.Tensor, settings: TrainSettings) -> dict:
    """One D-learning iteration on the single task xi (in place on ``state``)."""
    t0 = time.perf_counter()
    T = stack(state.theta, 1)
    s = iteration(fam, T, xi[None], fam.system.u_eq(xi)[None], settings.dlearning, state.generator)
    state.theta = unstack(T, 0)
    rec = {"unit": state.done, "loss_V": s.loss_V, "loss_D": s.loss_D, "loss_pi": s.loss_pi, "seconds": time.perf_counter() - t0}
    if s.accepted is not None:
        rec["pi_step_kept"] = float(s.accepted[0])
    return rec


def run_units(
    state: RunState,
    total: int,
    step: Callable[[RunState], dict],
    on_unit: Callable[[RunState, dict], None] | None = None,
    progress: bool = False,
    desc: str = "",
) -> RunState:
    """Advance ``state`` to ``total`` units, calling ``on_unit`` after each (saving, evaluation)."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=state.done, desc=desc, unit="it", dynamic_ncols=True)
    try:
        while state.done < total:
            record = step(state)
            state.done += 1
            state.history.append(record)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(L_V=f"{record['loss_V']:.3g}", L_D=f"{record['loss_D']:.3g}", L_pi=f"{record['loss_pi']:.3g}")
            if on_unit is not None:
                on_unit(state, record)
    finally:
        if bar is not None:
            bar.close()
    return state


def to_checkpoint(fam: Family, theta: Theta, settings: TrainSettings, method: str, xi: torch.Tensor | None, history: list, extra: dict | None = None) -> Checkpoint:
    """A Checkpoint of (unstacked) theta; pi trimmed for xi (nominal for meta checkpoints)."""
    u_trim = fam.system.u_eq(xi) if xi is not None else fam.u_nominal
    meta = {"method": method, "settings": to_dict(settings), "seed": settings.seed, "history": history, **(extra or {})}
    return Checkpoint(
        V=fam.module("V", theta["V"]),
        D=fam.module("D", theta["D"]),
        pi=fam.module("pi", theta["pi"], u_trim),
        system=fam.system,
        xi=None if xi is None else xi.clone(),
        meta=meta,
    )


def theta_of(fam: Family, ckpt: Checkpoint) -> Theta:
    """The learnable parameters of a checkpoint's networks, as a Theta."""
    theta = {}
    for net, module in (("V", ckpt.V), ("D", ckpt.D), ("pi", ckpt.pi)):
        names = dict(fam.modules[net].named_parameters())
        theta[net] = {n: p.detach().clone() for n, p in module.named_parameters() if n in names}
    return theta


def family_of(ckpt: Checkpoint) -> tuple[Family, TrainSettings]:
    """The Family (architecture) and settings a learned checkpoint was made with."""
    from train.settings import from_dict

    if ckpt.D is None or ckpt.meta.get("method") == "lqr":
        raise ValueError("an LQR checkpoint has no learned networks to adapt")
    settings = from_dict(ckpt.meta["settings"])
    return Family(ckpt.system, settings.nets, seed=settings.seed), settings


def meta_train(settings: TrainSettings, state: RunState | None = None, on_unit=None, progress: bool = False) -> Checkpoint:
    """Reptile-D-learning meta-training over p(Xi) -> meta checkpoint (nominal trim).

    With reptile.select_tasks > 0 the checkpoint holds the meta-iterate Theta_i (i = 0, the start,
    .. meta_iterations) of lowest validation score (:class:`Validation`) instead of the last one;
    each record carries its iterate's ``validation_score`` and the meta ``selection`` the kept unit,
    its score and the start's.
    """
    check_guard(settings)
    fam, fresh = initial_state(settings)
    state = state or fresh
    val = Validation.of(fam.system, settings) if settings.reptile.select_tasks > 0 else None
    if val is not None and state.best is None:
        state.best = select(None, state.done, val.score(fam, state.theta["pi"]), state.theta)
        state.best["start_score"] = state.best["score"]

    def unit(st: RunState) -> dict:
        rec = meta_step(fam, st, settings)
        if val is not None:
            score = val.score(fam, st.theta["pi"])
            rec["validation_score"] = list(score)
            kept = select(st.best, st.done + 1, score, st.theta)
            st.best = kept if kept is st.best else {**kept, "start_score": st.best["start_score"]}
        return rec

    run_units(state, settings.reptile.meta_iterations, unit, on_unit, progress, "meta-train")
    if val is None:
        return to_checkpoint(fam, state.theta, settings, "reptile", None, state.history)
    selection = {k: state.best[k] for k in ("unit", "score", "start_score")}
    selection["tasks"] = val.xis.tolist()
    return to_checkpoint(fam, state.best["theta"], settings, "reptile", None, state.history, {"selection": selection})


def dlearning(settings: TrainSettings, state: RunState | None = None, on_unit=None, progress: bool = False) -> Checkpoint:
    """Plain D-learning on the single task settings.xi (nominal if empty)."""
    fam, fresh = initial_state(settings)
    state = state or fresh
    xi = fam.system.xi(**settings.xi)
    run_units(state, settings.iterations, lambda st: dlearning_step(fam, st, xi, settings), on_unit, progress, "d-learning")
    return to_checkpoint(fam, state.theta, settings, "dlearning", xi, state.history)


def adapt(
    ckpt: Checkpoint,
    xi: torch.Tensor,
    iterations: int,
    seed: int = 0,
    settings: TrainSettings | None = None,
    on_unit=None,
    progress: bool = False,
) -> Checkpoint:
    """K' D-learning iterations on task xi starting from a checkpoint's V, D, pi.

    Uses the checkpoint's own D-learning settings unless ``settings`` is given; the adapted
    checkpoint records the source method (``adapted-from``) and its hash.
    """
    fam, base = family_of(ckpt)
    settings = settings or dataclasses.replace(base, seed=seed)
    state = RunState(theta=theta_of(fam, ckpt), generator=torch.Generator().manual_seed(seed))
    run_units(state, iterations, lambda st: dlearning_step(fam, st, xi, settings), on_unit, progress, "adapt")
    extra = {"adapted_from": ckpt.meta.get("method"), "source_sha256": ckpt.meta.get("sha256"), "adapt_iterations": iterations}
    return to_checkpoint(fam, state.theta, settings, "adapted", xi, ckpt.meta.get("history", []) + state.history, extra)


def lqr_checkpoint(settings: TrainSettings) -> Checkpoint:
    """LQR on the linearisation at the task xi (settings.xi, nominal if empty): V = x^T S x, pi = sat(u* - K x)."""
    sysm = systems.get(settings.system)
    xi = sysm.xi(**settings.xi)
    pi, V = lqr.controller(sysm, xi, design_xi=xi)
    meta = {"method": "lqr", "settings": to_dict(settings), "seed": settings.seed, "history": []}
    return Checkpoint(V=V, D=None, pi=pi, system=sysm, xi=xi, meta=meta)
