"""Certified adaptation: K' D-learning iterations that never shrink the certified region.

Plain adaptation (:func:`train.learn.adapt`) relearns V every iteration, and the certificate
follows V: the certified volume fraction of the box jumps up and down along the run. Here every
iteration is followed by certification of the true closed loop xdot = f(x, sat(pi(x)); xi):

1. adapt:    one D-learning iteration from theta = (V, D, pi) -> theta' = (V', D', pi'), with the
             certifier's counterexamples of the previous iteration added to its training states
             (the ``extra_states`` hook of :func:`train.dlearning.iteration`);
2. propose:  candidate V's for the new controller pi': the previous V (the certified one), the
             adapted V', and the previous V refitted to pi' (``refit_steps`` Adam steps on L_V over
             data of the new closed loop);
3. certify:  :func:`certify.certify` on each (V_c, pi'); the certified volume fraction
             vol_c = |{x in box : V_c(x) <= rho_c}| / |box| (a Monte Carlo fraction of the
             verified set S_c, with the same seeded samples for every candidate);
4. keep:     the best candidate c* = argmax vol_c; the step is kept iff vol_c* >= vol_prev, and
             then theta <- (V_c*, D', pi') and the certificate is c*'s; else theta and the certificate
             stay as they were (a rejected step). So vol_0 <= vol_1 <= ... <= vol_K' by construction.

The certifier is handed in (a :data:`Certifier`: checkpoint -> :class:`Verdict`), so this module
stays on the train side of the layering; ``train.adapt`` wires in ``certify.certify``
(:func:`train.adapt.certifier`).

Counterexamples: every certificate's stored states (the witnesses of failed claims, the state
attaining the upper limit rho_upper) are kept in a buffer of the most recent ``max_witnesses``;
each enters the next iteration's data with ``witness_copies - 1`` Gaussian neighbours
(standard deviation ``witness_spread`` x the box's half-width, clipped to the box).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import torch

from train.checkpoint import Checkpoint, attach_certificate, model_sha256
from train.dlearning import Family, Theta, iteration, stack, unstack
from train.learn import family_of, theta_of, to_checkpoint
from train.nets import train_dtype
from train.settings import TrainSettings

#: the candidate V's, in the order ties are broken (the first of equal volume is kept)
CANDIDATES = ("adapted", "refit", "previous")


@dataclass
class Verdict:
    """What certified adaptation reads from one certificate of a closed loop."""

    #: the certified volume fraction of the box (0 when no level is certified)
    volume: float
    #: the states the certificate stores (counterexamples, the upper limit's state)
    states: list[list[float]]
    #: the certificate's JSON document, and its proof arrays (embedded in the checkpoint)
    document: dict
    proof: dict | None = None
    #: a few figures for the log (rho, its evidence, the simulated RoA fraction)
    figures: dict = field(default_factory=dict)


#: certifies a checkpoint's closed loop (its V and pi on its xi)
Certifier = Callable[[Checkpoint], Verdict]


@dataclass(frozen=True)
class CertifiedSettings:
    """What certified adaptation proposes and feeds back (module docstring)."""

    candidates: tuple[str, ...] = CANDIDATES
    #: Adam steps on L_V for the "refit" candidate; None: the D-learning settings' v_steps
    refit_steps: int | None = None
    witness_copies: int = 16
    witness_spread: float = 0.05
    max_witnesses: int = 32

    def __post_init__(self) -> None:
        unknown = set(self.candidates) - set(CANDIDATES)
        if not self.candidates or unknown:
            raise ValueError(f"candidates must be a non-empty subset of {CANDIDATES}")
        if self.witness_copies < 1 or self.max_witnesses < 0 or not self.witness_spread >= 0:
            raise ValueError("witness_copies >= 1, max_witnesses >= 0 and witness_spread >= 0 are required")


def checkpoint_of(fam: Family, theta: Theta, settings: TrainSettings, xi: torch.Tensor, history: list,
                  extra: dict | None = None) -> Checkpoint:
    """The adapted checkpoint of theta (pi trimmed for xi)."""
    return to_checkpoint(fam, theta, settings, "adapted", xi, history, extra)


def certify_theta(fam: Family, theta: Theta, xi: torch.Tensor, certifier: Certifier) -> Verdict:
    """The verdict on the closed loop of theta's V and pi on task xi."""
    return certifier(checkpoint_of(fam, theta, TrainSettings(), xi, []))


def refit_V(fam: Family, theta: Theta, V: dict, xi: torch.Tensor, settings: TrainSettings, steps: int,
            gen: torch.Generator, extra: torch.Tensor | None) -> Theta:
    """theta with V replaced by ``V`` refitted to theta's pi: ``steps`` Adam steps on L_V over data
    collected under pi (one D-learning iteration with no D or pi steps and no policy check)."""
    dl = dataclasses.replace(settings.dlearning, v_steps=steps, d_steps=0, pi_steps=0, pi_check_steps=0)
    T = stack({**theta, "V": V}, 1)
    iteration(fam, T, xi[None], fam.system.u_eq(xi)[None], dl, gen, extra_states=extra)
    return {**theta, "V": unstack(T, 0)["V"]}


def extra_batch(fam: Family, states: list[list[float]], opts: CertifiedSettings, gen: torch.Generator) -> torch.Tensor | None:
    """The training states of the witnesses: each with witness_copies - 1 Gaussian neighbours
    (std witness_spread x the box half-width), clipped to the box; shape (1, k, n_x), or None."""
    if not states:
        return None
    lo, hi = (b.to(train_dtype()) for b in fam.system.box)
    w = torch.tensor(states, dtype=torch.float32).clamp(lo, hi)
    noise = torch.randn(len(states), opts.witness_copies - 1, fam.system.n_x, generator=gen) * opts.witness_spread * (hi - lo) / 2
    near = torch.cat([w[:, None, :], w[:, None, :] + noise], dim=1).reshape(-1, fam.system.n_x)
    return torch.max(torch.min(near, hi), lo)[None]


def _remember(buffer: list, verdicts: list[Verdict], limit: int) -> list:
    """The most recent ``limit`` distinct witness states of the buffer and the verdicts, in order."""
    fresh = [tuple(x) for x in buffer + [x for v in verdicts for x in v.states]]
    return [list(x) for x in dict.fromkeys(fresh)][-limit:] if limit else []


def _record(name: str, v: Verdict) -> dict:
    return {"V": name, "volume_fraction": v.volume, **v.figures}


def certified_adapt(
    ckpt: Checkpoint,
    xi: torch.Tensor,
    iterations: int,
    certifier: Certifier,
    seed: int = 0,
    settings: TrainSettings | None = None,
    options: CertifiedSettings = CertifiedSettings(),
    on_unit: Callable[[int, Theta, Verdict, dict], None] | None = None,
    progress: Callable[[str], None] | None = None,
) -> Checkpoint:
    """K' certified D-learning iterations on task xi from a checkpoint (module docstring).

    Returns the adapted checkpoint with its certificate embedded (:func:`attach_certificate`);
    ``meta["certified_adaptation"]`` lists, per iteration, the candidates' figures, the chosen V and
    whether the step was kept. ``on_unit(k, theta, verdict, record)`` is called after step 0 (the
    start) and after every iteration.
    """
    fam, base = family_of(ckpt)
    settings = settings or dataclasses.replace(base, seed=seed)
    say = progress or (lambda _m: None)
    gen = torch.Generator().manual_seed(seed)
    refit_steps = settings.dlearning.v_steps if options.refit_steps is None else options.refit_steps
    theta = theta_of(fam, ckpt)
    cert = certify_theta(fam, theta, xi, certifier)
    log = [{"unit": 0, "kept": True, "chosen": "start", "volume_fraction": cert.volume, **cert.figures,
            "candidates": [_record("start", cert)]}]
    say(f"step 0: certified volume fraction {cert.volume:.4g}")
    if on_unit is not None:
        on_unit(0, theta, cert, log[-1])
    buffer = _remember([], [cert], options.max_witnesses)
    history = []
    for k in range(1, iterations + 1):
        t0 = time.perf_counter()
        extra = extra_batch(fam, buffer, options, gen)
        T = stack(theta, 1)
        s = iteration(fam, T, xi[None], fam.system.u_eq(xi)[None], settings.dlearning, gen, extra_states=extra)
        adapted = unstack(T, 0)
        proposals = {"adapted": lambda: adapted, "previous": lambda: {**adapted, "V": theta["V"]},
                     "refit": lambda: refit_V(fam, adapted, theta["V"], xi, settings, refit_steps, gen, extra)}
        cands = {name: proposals[name]() for name in options.candidates}
        verdicts = {name: certify_theta(fam, c, xi, certifier) for name, c in cands.items()}
        best = max(options.candidates, key=lambda n: (verdicts[n].volume, -options.candidates.index(n)))
        kept = verdicts[best].volume >= cert.volume
        if kept:
            theta, cert = cands[best], verdicts[best]
        buffer = _remember(buffer, [cert, *verdicts.values()], options.max_witnesses)
        rec = {"unit": k, "kept": kept, "chosen": best if kept else "previous step", "volume_fraction": cert.volume,
               **cert.figures, "candidates": [_record(n, v) for n, v in verdicts.items()],
               "extra_states": 0 if extra is None else extra.shape[1],
               "loss_V": s.loss_V, "loss_D": s.loss_D, "loss_pi": s.loss_pi, "seconds": time.perf_counter() - t0}
        log.append(rec)
        history.append({key: rec[key] for key in ("unit", "loss_V", "loss_D", "loss_pi", "seconds")})
        say(f"step {k}: {'kept ' + best if kept else 'rejected'}; certified volume fraction {cert.volume:.4g} "
            f"(candidates {', '.join(f'{n} {v.volume:.4g}' for n, v in verdicts.items())}; {rec['seconds']:.1f} s)")
        if on_unit is not None:
            on_unit(k, theta, cert, rec)
    extra_meta = {"adapted_from": ckpt.meta.get("method"), "source_sha256": ckpt.meta.get("sha256"),
                  "adapt_iterations": iterations, "certified_adaptation": log,
                  "certified_options": dataclasses.asdict(options)}
    out = checkpoint_of(fam, theta, settings, xi, ckpt.meta.get("history", []) + history, extra_meta)
    document: dict[str, Any] = dict(cert.document)
    document["identity"] = {**document["identity"], "checkpoint": {
        "model_sha256": model_sha256(out), "method": "adapted", "seed": seed, "source_sha256": ckpt.meta.get("sha256")}}
    attach_certificate(out, document, cert.proof)
    return out


#: the two runs of :func:`adaptation_curves`
MODES = ("plain", "certified")
#: the figures each curve reports per step
CURVE_FIGURES = ("volume_fraction", "empirical_fraction")


def _curve_point(v: Verdict) -> dict:
    return {"volume_fraction": v.volume, "empirical_fraction": v.figures.get("empirical_fraction"),
            "rho": v.figures.get("rho"), "rho_evidence": v.figures.get("rho_evidence")}


def adaptation_curves(ckpt: Checkpoint, xi: torch.Tensor, steps: list[int], certifier: Certifier, seed: int = 0,
                      progress: Callable[[str], None] | None = None) -> dict:
    """The certified volume fraction vol_k and the simulated RoA fraction after k in ``steps``
    adaptation iterations from ``ckpt`` on task xi, in two runs with the same seed:

    - plain:     :func:`train.learn.adapt` (K' = max(steps) D-learning iterations), the closed loop
                 (V_k, pi_k) certified after each reported k;
    - certified: :func:`certified_adapt`, whose kept certificate is reported (vol_k never decreases).

    Returns {"plain": {k: point}, "certified": {k: point}, "certified_log": [...], "<mode>_seconds"},
    a point {"volume_fraction", "empirical_fraction", "rho", "rho_evidence"}."""
    from train.learn import adapt

    say = progress or (lambda _m: None)
    fam, _ = family_of(ckpt)
    K = max(steps)
    out: dict[str, Any] = {"plain": {}, "certified": {}, "certified_log": []}
    t0 = time.perf_counter()
    out["plain"][0] = _curve_point(certify_theta(fam, theta_of(fam, ckpt), xi, certifier))

    def plain_unit(state, _rec) -> None:
        if state.done in steps:
            out["plain"][state.done] = _curve_point(certify_theta(fam, state.theta, xi, certifier))
            say(f"seed {seed} plain step {state.done}: {out['plain'][state.done]}")

    adapt(ckpt, xi, K, seed, on_unit=plain_unit)
    out["plain_seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()

    def cert_unit(k: int, _theta, cert: Verdict, rec: dict) -> None:
        out["certified_log"].append({key: rec[key] for key in ("unit", "kept", "chosen", "volume_fraction", "candidates")})
        if k in steps:
            out["certified"][k] = _curve_point(cert)
            say(f"seed {seed} certified step {k}: {out['certified'][k]} ({rec['chosen']})")

    certified_adapt(ckpt, xi, K, certifier, seed, on_unit=cert_unit)
    out["certified_seconds"] = time.perf_counter() - t0
    return out


def curves_summary(runs: list[dict], steps: list[int]) -> dict:
    """Per mode, k and figure of :func:`adaptation_curves` runs (one per seed; a step's key may be
    an int or its string, as after JSON): {"mode|k|figure": {mean, std (population), min, max, n}}."""
    import statistics

    table = {}
    for mode in MODES:
        for k in steps:
            for fig in CURVE_FIGURES:
                vals = [float((r[mode].get(k) or r[mode][str(k)])[fig] or 0.0) for r in runs]
                table[f"{mode}|{k}|{fig}"] = {"mean": statistics.fmean(vals), "std": statistics.pstdev(vals),
                                              "min": min(vals), "max": max(vals), "n": len(vals)}
    return table
