"""Settings of a training run: dataclasses with defaults, overridable from TOML or the CLI.

Defaults follow the D-learning authors' known-working pendulum settings where they apply
(DESIGN section 1), with fewer V and pi steps per iteration so that meta-training fits the 2-core
budget. Measured on the nominal pendulum (8 iterations from the LQR-regressed policy): with 200 D
steps D's fit was too poor for policy improvement to help (steps-to-0.3 rose from 125 to 237);
with 1000 D steps, half the states drawn near the equilibrium and lam = lam' = 0.01 it fell to 66.
``for_system`` applies a plant's own departures from these defaults (``System.train_defaults``, set
and justified in the plant modules); ``quick()`` gives the tiny preset used by tests and the README demo.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from typing import Any

import systems
from adaptcert.plumbing import UsageError, parse_assignments


@dataclass
class NetSettings:
    """Network sizes (the same for every learned method)."""

    v_hidden: tuple[int, ...] = (64, 64)
    v_features: int = 16
    v_eps: float = 1e-2
    #: "pd": V = |phi(z) - phi(0)|^2 + eps |z|^2 (structurally positive definite, the default:
    #: the paper's L_V has the trivial minimiser V = 0, which this form cannot reach);
    #: "plain": V = phi(z), the paper's scalar network.
    v_form: str = "pd"
    d_hidden: tuple[int, ...] = (64, 64)
    d_form: str = "generic"  # "generic": D(x, u) the paper's way; "affine": h0(x) + h1(x) . u
    pi_hidden: tuple[int, ...] = (32,)


@dataclass
class DLearningSettings:
    """One D-learning iteration: collect, evaluate (V then D), improve (pi)."""

    samples: int = 2000  # states per iteration for V and D
    policy_samples: int = 700  # separate states for the policy step
    policy_box_scale: float = 0.75  # policy states are drawn from this fraction of the box
    near_fraction: float = 0.5  # fraction of states drawn from the box shrunk by near_scale
    near_scale: float = 0.2
    noise: float = 0.2  # exploration noise std, as a fraction of the input half-range
    v_steps: int = 200
    d_steps: int = 1000
    pi_steps: int = 100
    v_lr: float = 2e-3
    d_lr: float = 1e-3
    pi_lr: float = 1e-3
    #: "margin": w0 V(0)^2 + w_neg mean relu(-V) + mean relu(Vdot + margin) (the authors' code's
    #: decrease margin, immune to the V = 0 collapse); "paper": mean[relu(-V) + relu(Vdot)] + V(0)^2.
    v_loss: str = "margin"
    v_margin: float = 0.5
    v_rate: float = 1.0  # decrease rate of the "rate" form: relu(Vdot + v_rate V)
    v_w0: float = 100.0
    v_wneg: float = 10.0
    lam: float = 0.01  # L_D normaliser |z|^2 + lam
    #: "paper": mean[D / (|z|^2 + lam') + relu(D)]; "sharp": 10 max D + 50 mean D + 100 sum relu(D).
    pi_loss: str = "paper"
    lam_pi: float = 0.01
    #: proximal weight: + pi_prox mean |(pi(x) - pi_before(x)) / u_scale|^2 keeps one policy step
    #: close to the policy that collected the data (0 = the paper's loss alone)
    pi_prox: float = 0.0
    #: input-effort weight mu: + mu mean[|w|^2 / (|z|^2 + lam')], w = (pi(x) - u_trim) / u_scale.
    #: With a control-affine D the paper's L_pi is linear in u and drives pi to bang-bang; the
    #: effort term makes the pointwise minimiser w = -h_1(z) / (2 mu), the L_gV (inverse-optimal)
    #: form, which for a quadratic V is LQR's -R^-1 B^T S x (0 = the paper's loss alone)
    pi_effort: float = 0.0
    #: safeguarded policy improvement (0 = off, the paper's step): after the L_pi steps, roll the
    #: candidate pi out for this many Euler steps of the task's plant from pi_check_states fresh
    #: states in pi_check_scale of the box; a rollout succeeds when it stays finite and ends with a
    #: smaller |z| than it began. The step is kept only if no fewer rollouts succeed than under the
    #: policy before it; otherwise it is halved (pi_check_backtracks times) and then dropped.
    pi_check_steps: int = 0
    pi_check_states: int = 256
    pi_check_scale: float = 0.5
    pi_check_backtracks: int = 2


@dataclass
class ReptileSettings:
    """Meta-training: N tasks per meta-iteration, K inner D-learning iterations each."""

    tasks: int = 4
    inner: int = 2
    meta_iterations: int = 20
    #: separate meta-rates: V captures the energy shape shared across tasks (less sensitive),
    #: D and pi the task's dynamics (more sensitive); the paper gives no values.
    eps_V: float = 0.3
    eps_D: float = 0.5
    eps_pi: float = 0.5
    batched: bool = True  # run the N inner loops as one vmapped computation


@dataclass
class TrainSettings:
    system: str = "pendulum"
    method: str = "reptile"  # reptile | dlearning | lqr
    seed: int = 0
    #: task parameters for dlearning / adaptation as {name: value}; empty = nominal
    xi: dict[str, float] = field(default_factory=dict)
    iterations: int = 40  # D-learning iterations for method = dlearning
    pretrain_steps: int = 500  # regress pi onto the nominal LQR controller first (0: off)
    save_every: int = 5  # resume checkpoint every this many (meta-)iterations
    nets: NetSettings = field(default_factory=NetSettings)
    dlearning: DLearningSettings = field(default_factory=DLearningSettings)
    reptile: ReptileSettings = field(default_factory=ReptileSettings)


def for_system(name: str, **fields) -> TrainSettings:
    """Default settings for the plant ``name`` (a name or spec; its ``train_defaults`` applied), then ``fields``."""
    settings = from_dict(systems.get(name).train_defaults)
    settings.system = name
    for key, value in fields.items():
        setattr(settings, key, value)
    return settings


def quick(settings: TrainSettings) -> TrainSettings:
    """The --quick preset: tiny sizes, a run finishes in well under a minute."""
    s = dataclasses.replace(settings)
    s.nets = dataclasses.replace(settings.nets, v_hidden=(16, 16), v_features=8, d_hidden=(16, 16), pi_hidden=(16,))
    s.dlearning = dataclasses.replace(
        settings.dlearning, samples=256, policy_samples=128, v_steps=30, d_steps=30, pi_steps=15
    )
    s.reptile = dataclasses.replace(settings.reptile, tasks=3, inner=2, meta_iterations=3)
    s.iterations = 3
    s.pretrain_steps = 100
    return s


class SettingsError(UsageError):
    """A bad settings file or override (reported to the user without a traceback)."""


def to_dict(settings: Any) -> dict:
    return dataclasses.asdict(settings)


def from_dict(data: dict, cls: type = TrainSettings) -> Any:
    """Build settings from a (possibly partial) nested dict; unknown keys raise SettingsError."""
    return merge_into(cls(), data, cls.__name__)


def merge_into(obj: Any, data: dict, where: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in data.items():
        if key not in fields:
            raise SettingsError(f"unknown setting {where}.{key}; known: {', '.join(fields)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise SettingsError(f"setting {where}.{key} must be a table")
            setattr(obj, key, merge_into(dataclasses.replace(current), value, f"{where}.{key}"))
        else:
            setattr(obj, key, _coerce(current, value, f"{where}.{key}"))
    return obj


def _coerce(current: Any, value: Any, where: str) -> Any:
    try:
        if isinstance(current, bool):
            if isinstance(value, str):
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                return value.lower() in ("true", "1")
            return bool(value)
        if isinstance(current, tuple):
            items = value.split(",") if isinstance(value, str) else value
            return tuple(int(v) for v in items)
        if isinstance(current, dict):
            return dict(value) if not isinstance(value, str) else parse_assignments(value)
        if isinstance(current, (int, float, str)):
            return type(current)(value)
    except (TypeError, ValueError):
        raise SettingsError(f"setting {where} cannot take the value {value!r}") from None
    return value


def load_toml(path: str) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise SettingsError(f"settings file not found: {path}") from None
    except tomllib.TOMLDecodeError as err:
        raise SettingsError(f"malformed TOML in {path}: {err}") from None


def apply_overrides(settings: TrainSettings, overrides: list[str]) -> TrainSettings:
    """Apply 'section.key=value' overrides (e.g. 'dlearning.v_steps=100', 'seed=3')."""
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise SettingsError(f"--set expects key=value, got {item!r}")
        nested: dict = {}
        node = nested
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value.strip()
        settings = merge_into(settings, nested, "settings")
    return settings
