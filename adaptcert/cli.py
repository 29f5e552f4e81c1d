"""adaptcert: meta-learned Lyapunov control of uncertain plants and certification of the closed loop.

usage: adaptcert COMMAND [OPTIONS]    (adaptcert COMMAND --help: the command's options)
Each command is also ``python -m MODULE`` (the module is named in brackets below).
"""

from __future__ import annotations

import importlib
import sys

from adaptcert.plumbing import invoked_as, version_text

#: subcommand -> (module whose ``main(argv)`` runs it, one line of help: the module docstring's)
COMMANDS = {
    "train": ("train.run", "meta-train (Reptile-D-learning), train plain D-learning, or design LQR"),
    "adapt": ("train.adapt", "adapt a checkpoint to a new task with K' D-learning iterations"),
    "certify": ("certify.run", "certify a checkpoint's closed loop and write the certificate (JSON)"),
    "sweep": ("certify.sweep", "certify one checkpoint over a family of plants (a certificate per task, a summary, a map)"),
    "gate": ("certify.gate", "fail when a candidate certificate is weaker than the baseline"),
    "check": ("certify.check", "replay a certificate's stored proof without the search code"),
    "report": ("reports.certificate", "one self-contained HTML report of a certificate"),
    "paper": ("experiments.run", "rerun the paper's experiments and write one HTML report, ours beside the paper's"),
    "compare": ("reports.compare", "several certificates side by side in one HTML page"),
}


def usage() -> str:
    """The dispatcher's help: the docstring and one line per subcommand."""
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {summary} ({module})" for name, (module, summary) in COMMANDS.items()]
    return __doc__.strip() + "\n\ncommands:\n" + "\n".join(lines) + "\n\noptions:\n  -h, --help  this help\n  --version   print the version\n"


def main(argv: list[str] | None = None) -> int:
    """Run ``adaptcert COMMAND ARGS...``: the command's module is imported only now (a fast ``--help``)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        print(usage(), file=sys.stderr, end="")
        return 2
    head, rest = argv[0], argv[1:]
    if head in ("-h", "--help"):
        print(usage(), end="")
        return 0
    if head == "--version":
        print(version_text())
        return 0
    if head not in COMMANDS:
        print(f"error: unknown command {head!r}; known: {', '.join(COMMANDS)} (adaptcert --help)", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[head][0])
    with invoked_as(f"adaptcert {head}"):
        return module.main(rest)


if __name__ == "__main__":
    sys.exit(main())
