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
from adaptcert.plumbing import UsageError, check_number, parse_assignments

#: the allowed values of the mode settings (train.nets and train.losses implement them)
V_FORMS = ("pd", "plain")
D_FORMS = ("generic", "affine")
V_LOSSES = ("margin", "paper", "rate")
PI_LOSSES = ("paper", "sharp")
METHODS = ("reptile", "dlearning", "lqr")
KERNELS = ("autograd", "fused")


def _rule(default: Any, **rule) -> Any:
    """A settings field whose values ``merge_into`` checks against ``rule`` (see :func:`check_rule`)."""
    return field(default=default, metadata=rule)


def positive(default: Any) -> Any:
    """A field that must be > 0 (every element, for a tuple of sizes)."""
    return _rule(default, low=0, strict=True)


def non_negative(default: Any) -> Any:
    """A field that must be >= 0 (a count or weight where 0 switches something off)."""
    return _rule(default, low=0)


def fraction(default: float) -> Any:
    """A field in (0, 1]: a scale of the state box."""
    return _rule(default, low=0, high=1, strict=True)


def share(default: float) -> Any:
    """A field in [0, 1]: a share of the samples."""
    return _rule(default, low=0, high=1)


def one_of(default: str, choices: tuple[str, ...]) -> Any:
    """A mode field: one of ``choices``."""
    return _rule(default, choices=choices)


@dataclass
class NetSettings:
    """Network sizes (the same for every learned method)."""

    v_hidden: tuple[int, ...] = positive((64, 64))
    v_features: int = positive(16)
    v_eps: float = non_negative(1e-2)
    #: "pd": V = |phi(z) - phi(0)|^2 + eps |z|^2 (structurally positive definite, the default:
    #: the paper's L_V has the trivial minimiser V = 0, which this form cannot reach);
    #: "plain": V = phi(z), the paper's scalar network.
    v_form: str = one_of("pd", V_FORMS)
    d_hidden: tuple[int, ...] = positive((64, 64))
    d_form: str = one_of("generic", D_FORMS)  # "generic": D(x, u) the paper's way; "affine": h0(x) + h1(x) . u
    pi_hidden: tuple[int, ...] = positive((32,))


@dataclass
class DLearningSettings:
    """One D-learning iteration: collect, evaluate (V then D), improve (pi)."""

    samples: int = positive(2000)  # states per iteration for V and D
    policy_samples: int = positive(700)  # separate states for the policy step
    policy_box_scale: float = fraction(0.75)  # policy states are drawn from this fraction of the box
    near_fraction: float = share(0.5)  # fraction of states drawn from the box shrunk by near_scale
    near_scale: float = fraction(0.2)
    noise: float = non_negative(0.2)  # exploration noise std, as a fraction of the input half-range
    v_steps: int = non_negative(200)
    d_steps: int = non_negative(1000)
    pi_steps: int = non_negative(100)
    v_lr: float = positive(2e-3)
    d_lr: float = positive(1e-3)
    pi_lr: float = positive(1e-3)
    #: "margin": w0 V(0)^2 + w_neg mean relu(-V) + mean relu(Vdot + margin) (the authors' code's
    #: decrease margin, immune to the V = 0 collapse); "paper": mean[relu(-V) + relu(Vdot)] + V(0)^2.
    v_loss: str = one_of("margin", V_LOSSES)
    v_margin: float = non_negative(0.5)
    v_rate: float = non_negative(1.0)  # decrease rate of the "rate" form: relu(Vdot + v_rate V)
    v_w0: float = non_negative(100.0)
    v_wneg: float = non_negative(10.0)
    lam: float = positive(0.01)  # L_D normaliser |z|^2 + lam
    #: "paper": mean[D / (|z|^2 + lam') + relu(D)]; "sharp": 10 max D + 50 mean D + 100 sum relu(D).
    pi_loss: str = one_of("paper", PI_LOSSES)
    lam_pi: float = positive(0.01)
    #: proximal weight: + pi_prox mean |(pi(x) - pi_before(x)) / u_scale|^2 keeps one policy step
    #: close to the policy that collected the data (0 = the paper's loss alone)
    pi_prox: float = non_negative(0.0)
    #: input-effort weight mu: + mu mean[|w|^2 / (|z|^2 + lam')], w = (pi(x) - u_trim) / u_scale.
    #: With a control-affine D the paper's L_pi is linear in u and drives pi to bang-bang; the
    #: effort term makes the pointwise minimiser w = -h_1(z) / (2 mu), the L_gV (inverse-optimal)
    #: form, which for a quadratic V is LQR's -R^-1 B^T S x (0 = the paper's loss alone)
    pi_effort: float = non_negative(0.0)
    #: safeguarded policy improvement (0 = off, the paper's step): after the L_pi steps, roll the
    #: candidate pi out for this many Euler steps of the task's plant from pi_check_states fresh
    #: states in pi_check_scale of the box; a rollout succeeds when it stays finite and ends with a
    #: smaller |z| than it began. The step is kept only if no fewer rollouts succeed than under the
    #: policy before it; otherwise it is halved (pi_check_backtracks times) and then dropped.
    pi_check_steps: int = non_negative(0)
    pi_check_states: int = positive(256)
    pi_check_scale: float = fraction(0.5)
    pi_check_backtracks: int = non_negative(2)
    #: "autograd": the networks' modules and autograd (bitwise the results recorded so far);
    #: "fused": hand-written forward and backward passes (train/fast.py), equal up to rounding
    kernels: str = one_of("autograd", KERNELS)


@dataclass
class ReptileSettings:
    """Meta-training: N tasks per meta-iteration, K inner D-learning iterations each."""

    tasks: int = positive(4)
    inner: int = positive(2)
    meta_iterations: int = non_negative(20)
    #: separate meta-rates: V captures the energy shape shared across tasks (less sensitive),
    #: D and pi the task's dynamics (more sensitive); the paper gives no values.
    eps_V: float = non_negative(0.3)
    eps_D: float = non_negative(0.5)
    eps_pi: float = non_negative(0.5)
    batched: bool = True  # run the N inner loops as one vmapped computation
    #: guarded meta-update (off = the plain Reptile average): the averaged policy
    #: phi + eps_pi alpha mean_j(phi_j - phi) is rolled out on each sampled task's plant the way the
    #: safeguarded policy step does it (dlearning.pi_check_steps Euler steps from pi_check_states
    #: fresh states in pi_check_scale of the box; needs pi_check_steps > 0); alpha = 1 is kept if no
    #: fewer rollouts succeed over all tasks than under the old phi, else alpha = 1/2, ..,
    #: 2^-pi_check_backtracks is tried, then alpha = 0 (V and D are updated either way)
    guard: bool = False
    #: meta-validation selection (0 = off: the last meta-iterate is the meta checkpoint): after each
    #: meta-iteration the meta pi is rolled out (RK4, select_horizon steps, 0 = the plant's horizon)
    #: on select_tasks held-out tasks xi ~ p(Xi) (the training distribution, never the test plants)
    #: from select_states states uniform in select_scale of the box, drawn once from a generator of
    #: their own (seed + learn.SELECT_SEED_OFFSET, so training's random numbers are untouched); the
    #: checkpoint keeps the iterate Theta_i, i = 0 (the regressed start) .. meta_iterations, of lowest
    #: score (the plant's metric, e.g. the car's mean tracking error; without one, the share of runs
    #: not settled, then the mean settle step); a later iterate replaces the kept one only when lower.
    #: Default 8 = 2 x tasks, on for every plant (the rule in the README, fixed before any test figure).
    select_tasks: int = non_negative(8)
    select_states: int = positive(32)
    select_scale: float = fraction(0.5)
    select_horizon: int = non_negative(0)


@dataclass
class TrainSettings:
    system: str = "pendulum"
    method: str = one_of("reptile", METHODS)
    seed: int = non_negative(0)
    #: task parameters for dlearning / adaptation as {name: value}; empty = nominal
    xi: dict[str, float] = field(default_factory=dict)
    iterations: int = non_negative(40)  # D-learning iterations for method = dlearning
    pretrain_steps: int = non_negative(500)  # regress pi onto the nominal LQR controller first (0: off)
    save_every: int = non_negative(5)  # resume checkpoint every this many (meta-)iterations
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
    """The --quick preset: tiny sizes, a run finishes in well under a minute (meta-validation
    selection off: its rollouts would cost more than the three tiny meta-iterations)."""
    s = dataclasses.replace(settings)
    s.nets = dataclasses.replace(settings.nets, v_hidden=(16, 16), v_features=8, d_hidden=(16, 16), pi_hidden=(16,))
    s.dlearning = dataclasses.replace(
        settings.dlearning, samples=256, policy_samples=128, v_steps=30, d_steps=30, pi_steps=15
    )
    s.reptile = dataclasses.replace(settings.reptile, tasks=3, inner=2, meta_iterations=3, select_tasks=0)
    s.iterations = 3
    s.pretrain_steps = 100
    return s


class SettingsError(UsageError):
    """A bad settings file or override (reported to the user without a traceback)."""


def to_dict(settings: Any) -> dict:
    return dataclasses.asdict(settings)


def from_dict(data: dict, cls: type = TrainSettings) -> Any:
    """Build settings from a (possibly partial) nested dict; unknown keys or bad values raise SettingsError."""
    return merge_into(cls(), data)


def merge_into(obj: Any, data: dict, where: str = "") -> Any:
    """Set ``data``'s values on the settings ``obj`` (nested tables into nested settings), each
    coerced to the field's type and checked against its rule; SettingsError naming the setting."""
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in data.items():
        name = f"{where}.{key}" if where else key
        if key not in fields:
            raise SettingsError(f"unknown setting {name}; known: {', '.join(fields)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise SettingsError(f"setting {name} must be a table")
            setattr(obj, key, merge_into(dataclasses.replace(current), value, name))
        else:
            setattr(obj, key, check_rule(fields[key], _coerce(current, value, name), name))
    return obj


def check_rule(f: dataclasses.Field, value: Any, name: str) -> Any:
    """``value`` when it satisfies the field's rule (its choices, or its range for every number)."""
    choices = f.metadata.get("choices")
    if choices is not None and value not in choices:
        raise SettingsError(f"setting {name} must be one of {', '.join(map(repr, choices))}; got {value!r}")
    rule = {k: f.metadata[k] for k in ("low", "high", "strict") if k in f.metadata}
    numbers = value if isinstance(value, tuple) else value.values() if isinstance(value, dict) else (value,)
    for number in numbers:
        if isinstance(number, (int, float)) and not isinstance(number, bool):
            check_number(f"setting {name}", number, error=SettingsError, **rule)
    return value


def _coerce(current: Any, value: Any, name: str) -> Any:
    """``value`` (from TOML, a --set string or a dict) as the type of the field's ``current`` value."""
    try:
        if isinstance(current, bool):
            return _boolean(value)
        if isinstance(current, tuple):
            items = value.split(",") if isinstance(value, str) else value
            return tuple(_integer(v, name) for v in items)
        if isinstance(current, dict):
            return parse_assignments(value) if isinstance(value, str) else {str(k): _real(v) for k, v in dict(value).items()}
        if isinstance(current, int):
            return _integer(value, name)
        if isinstance(current, float):
            return _real(value)
        if isinstance(current, str):
            if not isinstance(value, str):
                raise TypeError(value)
            return value
    except SettingsError:
        raise
    except (TypeError, ValueError):
        raise SettingsError(f"setting {name} cannot take the value {value!r}") from None
    return value


def _boolean(value: Any) -> bool:
    if isinstance(value, str):
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(value)
        return value.lower() in ("true", "1")
    if not isinstance(value, (bool, int)) or value not in (0, 1):
        raise ValueError(value)
    return bool(value)


def _real(value: Any) -> float:
    """A float from a number or a string; booleans are refused."""
    if isinstance(value, bool):
        raise TypeError(value)
    return float(value)


def _integer(value: Any, name: str) -> int:
    """An int from an int, an integer-valued float (2.0 -> 2) or a string of either; 2.7 is refused."""
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, str):
        try:
            return int(value.strip())
        except ValueError:
            pass
    number = check_number(f"setting {name}", _real(value), error=SettingsError)
    if not number.is_integer():
        raise SettingsError(f"setting {name} must be an integer; got {value!r}")
    return int(number)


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
        settings = merge_into(settings, nested)
    return settings
