"""Budgets by boxes and progress bars: one :class:`Meter` per certification.

A box budget counts the boxes the proofs bound (one box = one enclosure of the property over one
box of the search, whatever its dimension). Counting boxes instead of seconds makes the work, hence
the certificate, a function of the checkpoint and the settings alone: the same boxes are split in
the same order on any machine and at any load (the same code and torch build, one thread,
float64). Boxes are counted where they are bounded: per batch of a branch-and-bound, per box of the
core's Jacobian enclosures, per box of each of Proposition 2's sups (a box two sups share counts
twice), per box of the reach step.

The budget ``boxes`` bounds the total over the whole certificate, ``stages[name]`` the total of one
stage (:data:`STAGES`). A search asks the active meter for each batch, ``take(want)``, and bounds
only the boxes it is granted, ``min(want, boxes left in total, boxes left in its stage)``; it stops
when granted fewer than it asked for. So at any moment ``used <= boxes`` and ``used[stage] <=
stages[stage]``, exactly. A search stopped by the budget keeps what it proved and reports the rest
as undecided: a spent budget can only lose a certificate, never make one wrong.

The meter is installed for the duration of a certification with ``with metered(meter):`` (a context
variable, so separate certifications in threads do not share one); with no meter active every
``take`` grants what is asked and nothing is counted (the searches behave as without budgets).

Progress: with ``bar=True`` the meter draws a tqdm bar on stderr (off when stderr is not a TTY):
the stage, boxes done (of the budget), boxes per second, the undecided volume fraction the search
reports, and the estimated time left, (boxes left in the budget) / (boxes per second so far): the
time until the budget is spent at the current rate, an upper estimate when the proof closes first.
Without a box total the estimate is the time left of the level bisection's time budget.
"""

from __future__ import annotations

import contextlib
import contextvars
import sys
from time import perf_counter
from dataclasses import dataclass, field
from typing import Iterator

#: a time limit at or above this is none ("--no-time-limits": the box and step counts alone bound the work)
NO_LIMIT = 1e9
#: the proof stages a budget can cap; a search charges the innermost stage opened around it
STAGES = ("margins", "core", "rho0", "faces", "decrease", "reach")


@dataclass(frozen=True)
class BoxBudget:
    """At most ``boxes`` boxes bounded over the whole certificate (None: no total) and at most
    ``stages[name]`` in stage ``name`` (one of :data:`STAGES`; absent: no cap of its own)."""

    boxes: int | None = None
    stages: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.boxes is not None and (isinstance(self.boxes, bool) or not isinstance(self.boxes, int) or self.boxes < 1):
            raise ValueError(f"the box budget must be a positive integer, got {self.boxes!r}")
        for name, n in self.stages.items():
            if name not in STAGES:
                raise ValueError(f"unknown budget stage {name!r}; known: {', '.join(STAGES)}")
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ValueError(f"the box budget of stage {name} must be a positive integer, got {n!r}")

    @property
    def active(self) -> bool:
        return self.boxes is not None or bool(self.stages)


class Meter:
    """Counts the boxes of one certification against a :class:`BoxBudget` and shows progress."""

    def __init__(self, budget: BoxBudget | None = None, bar: bool = False):
        self.budget = budget or BoxBudget()
        self.used: dict[str, int] = {}
        self.total = 0
        #: stages in which a search asked for more than the budget granted
        self.spent: list[str] = []
        #: searches a wall-clock limit was seen to stop (branch-and-bound, the bisection)
        self.time_stops: list[str] = []
        self._stage = ["other"]
        self._deadline: float | None = None
        self._bar = None
        if bar:
            from tqdm import tqdm

            # disable=None: tqdm turns itself off when stderr is not a TTY
            self._bar = tqdm(total=self.budget.boxes, unit="box", unit_scale=True, file=sys.stderr, disable=None,
                             dynamic_ncols=True, leave=False, desc="certify")

    # ---- stages -----------------------------------------------------------------------------
    @property
    def stage_name(self) -> str:
        return self._stage[-1]

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Charge the searches inside the block to stage ``name``."""
        self._stage.append(name)
        if self._bar is not None:  # (a stage's undecided fraction is its own: cleared on entry)
            self._bar.set_description(name, refresh=False)
            self._bar.set_postfix_str("", refresh=False)
        try:
            yield
        finally:
            self._stage.pop()
            if self._bar is not None:
                self._bar.set_description(self._stage[-1], refresh=False)

    def left(self) -> int | None:
        """Boxes the current stage may still bound (None: unbounded)."""
        caps = []
        if self.budget.boxes is not None:
            caps.append(self.budget.boxes - self.total)
        cap = self.budget.stages.get(self.stage_name)
        if cap is not None:
            caps.append(cap - self.used.get(self.stage_name, 0))
        return max(0, min(caps)) if caps else None

    # ---- charging -----------------------------------------------------------------------------
    def take(self, want: int) -> int:
        """Grant up to ``want`` boxes to the current stage and count them (fewer: the budget is
        spent; the caller bounds only the boxes granted and stops)."""
        left = self.left()
        got = want if left is None else min(want, left)
        if got < want and self.stage_name not in self.spent:
            self.spent.append(self.stage_name)
        self.used[self.stage_name] = self.used.get(self.stage_name, 0) + got
        self.total += got
        if self._bar is not None and got:
            self._bar.update(got)
        return got

    def room(self, want: int) -> bool:
        """Whether ``want`` more boxes fit the budget (nothing is counted)."""
        left = self.left()
        ok = left is None or want <= left
        if not ok and self.stage_name not in self.spent:
            self.spent.append(self.stage_name)
        return ok

    def time_stop(self, what: str) -> None:
        """Note that a time limit stopped ``what`` (recorded in the certificate)."""
        if what not in self.time_stops:
            self.time_stops.append(what)

    def deadline(self, when: float | None) -> None:
        """The perf_counter time a time limit ends the work (None: none): without a box total, the
        bar's estimate of the time left is the time to it."""
        self._deadline = when

    def report(self, undecided: float | None) -> None:
        """The undecided volume fraction of the current search (shown beside the bar)."""
        if self._bar is None or undecided is None:
            return
        text = f"undecided {100.0 * undecided:.3g}%"
        if self.budget.boxes is None and self._deadline is not None:
            text += f", <= {max(0.0, self._deadline - perf_counter()):.0f} s left"
        self._bar.set_postfix_str(text, refresh=False)

    def say(self, message: str) -> None:
        """A progress line on stderr that does not tear the bar."""
        if self._bar is not None and not self._bar.disable:
            self._bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def record(self, time_limits: bool) -> dict:
        """What a certificate states about its budget (identity.budget)."""
        b = self.budget
        if b.active:
            kind = "boxes and time" if time_limits else "boxes"
        else:
            kind = "time" if time_limits else "none"
        rule = {"boxes": "the box budget alone bounded the work (deterministic: the same checkpoint and settings give "
                         "this certificate on any machine)",
                "boxes and time": "box budget and time limits: whichever ran out first stopped a stage; the result "
                                  "depends on the machine's speed only where a time limit stopped it",
                "time": "wall-clock time limits (the result depends on the machine's speed and load)",
                "none": "neither a box budget nor time limits: the stages' own box and step counts bounded the work"}[kind]
        return {"kind": kind, "boxes": b.boxes, "stages": dict(b.stages), "used": self.total,
                "used_by_stage": dict(self.used), "spent_in": list(self.spent), "time_limits": time_limits,
                "stopped_by_time": list(self.time_stops), "deterministic": not time_limits, "rule": rule}


_METER: contextvars.ContextVar[Meter | None] = contextvars.ContextVar("adaptcert_meter", default=None)


@contextlib.contextmanager
def metered(meter: Meter) -> Iterator[Meter]:
    """Make ``meter`` the one every search in the block charges (and close its bar at the end)."""
    token = _METER.set(meter)
    try:
        yield meter
    finally:
        _METER.reset(token)
        meter.close()


def current() -> Meter | None:
    return _METER.get()


def take(want: int) -> int:
    """:meth:`Meter.take` of the active meter (all of ``want`` when none is active)."""
    m = _METER.get()
    return want if m is None else m.take(want)


def room(want: int) -> bool:
    """:meth:`Meter.room` of the active meter (True when none is active)."""
    m = _METER.get()
    return True if m is None else m.room(want)


def left() -> int | None:
    """:meth:`Meter.left` of the active meter (None: unbounded, also when none is active)."""
    m = _METER.get()
    return None if m is None else m.left()


def current_stage() -> str:
    m = _METER.get()
    return "other" if m is None else m.stage_name


def deadline(when: float | None) -> None:
    """:meth:`Meter.deadline` of the active meter."""
    m = _METER.get()
    if m is not None:
        m.deadline(when)


def time_stop(what: str) -> None:
    m = _METER.get()
    if m is not None:
        m.time_stop(what)


def report(undecided: float | None) -> None:
    m = _METER.get()
    if m is not None:
        m.report(undecided)


@contextlib.contextmanager
def stage(name: str) -> Iterator[None]:
    """:meth:`Meter.stage` of the active meter (nothing when none is active)."""
    m = _METER.get()
    if m is None:
        yield
        return
    with m.stage(name):
        yield
