"""What a check found: :class:`Report` (one line per claim, the first failure, the figures re-derived)."""

from __future__ import annotations
from dataclasses import dataclass, field


#: relative slack on float64 eigenvalues and norms (rounding is of order n 2**-52)
SLACK = 1e-9


@dataclass
class Report:
    """The outcome: ``status`` valid | invalid | incomplete, one line per claim, the first failure."""

    status: str = "valid"
    lines: list[str] = field(default_factory=list)
    failure: str | None = None
    unchecked: list[str] = field(default_factory=list)
    wall_time: float = 0.0
    #: every verified figure the checker re-derived in this run, with the value it holds it to
    rederived: dict = field(default_factory=dict)

    def fail(self, claim: str, why: str) -> None:
        if self.failure is None:
            self.status, self.failure = "invalid", f"{claim}: {why}"
        self.lines.append(f"FAILED   {claim}: {why}")

    def ok(self, claim: str, how: str) -> None:
        self.lines.append(f"checked  {claim}: {how}")

    def text(self) -> str:
        out = list(self.lines)
        out += [f"not re-checked: {u}" for u in self.unchecked]
        if self.status == "valid":
            out.append("valid")
        elif self.status == "invalid":
            out.append(f"invalid: {self.failure}")
        else:
            out.append("incomplete: the certificate holds verified figures this check did not re-derive, or claims it has "
                       "no rule for (listed above as not re-checked); every claim marked 'checked' holds")
        return "\n".join(out)
