"""Shared plumbing: one user-error type, atomic writes, hashes, the code version, CLI helpers.

Imports none of the project's packages (``systems``, ``train``, ``certify``, ``reports``), so any
of them may import it; ``tests/repository/test_repository.py`` enforces that.

Atomic write: the content goes to a hidden temporary file in the target folder, is flushed and
fsync'ed, then renamed onto the target (``os.replace``, atomic on POSIX), and the folder is
fsync'ed; a failure at any point removes the temporary, so a reader sees the old file or the
complete new one, never a half-written one.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import difflib
import hashlib
import math
import os
import pathlib
import re
import subprocess
import sys
import tempfile
from typing import Any, Callable, Iterator, Mapping, NoReturn, Sequence

from adaptcert import __version__

#: environment variable that sets the torch thread count of every command (default 1)
THREADS_ENV = "ADAPTCERT_THREADS"


class UsageError(ValueError):
    """A user mistake (bad option, file, setting): reported as one line, exit code 2, no traceback."""


def first_line(err: BaseException) -> str:
    """The first line of an error's message (its type name when the message is empty)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


# ---- files -----------------------------------------------------------------------------------
def atomic_write(path: str | os.PathLike, write: Callable[[str], Any]) -> pathlib.Path:
    """Call ``write(tmp_path)``, fsync, rename onto ``path``; no partial file is left on failure.

    UsageError when the target's folder does not exist.
    """
    path = pathlib.Path(path)
    if not path.parent.is_dir():
        raise UsageError(f"output folder does not exist: {path.parent}")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would differ from a plain open()
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def _fsync_dir(folder: pathlib.Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory descriptors
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some file systems refuse fsync on folders
        pass
    finally:
        os.close(fd)


def write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Write a text file atomically (UTF-8)."""
    return atomic_write(path, lambda tmp: pathlib.Path(tmp).write_text(text, encoding="utf-8"))


def sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_output(path: str | os.PathLike) -> pathlib.Path:
    """Fail early (before any work) if the output file cannot be written; remove stale temporaries."""
    out = pathlib.Path(path)
    if out.is_dir():
        raise UsageError(f"output path is a folder: {out}")
    if not out.parent.exists():
        raise UsageError(f"output folder does not exist: {out.parent}")
    if not os.access(out.parent, os.W_OK):
        raise UsageError(f"output folder is not writable: {out.parent}")
    remove_stale_temporaries(out)
    return out


def remove_stale_temporaries(out: pathlib.Path) -> None:
    """A run killed while writing leaves at most a hidden temporary (``.<name>.*.tmp``, also of
    its ``.resume`` and ``.json`` companions); the next run writing the same output removes them."""
    for tmp in out.parent.glob(f".{out.name}.*.tmp"):
        try:
            tmp.unlink()
        except OSError:
            pass


# ---- identity --------------------------------------------------------------------------------
def code_version() -> str:
    """``git describe --always --dirty`` of the source tree, or the package version."""
    here = pathlib.Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(here), "describe", "--always", "--dirty"],
                             capture_output=True, text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return f"adaptcert {__version__}"


def parse_assignments(text: str) -> dict[str, float]:
    """'m=3,L=1,b=1' -> {'m': 3.0, 'L': 1.0, 'b': 1.0}; UsageError on a malformed pair."""
    out: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        if not sep or not name.strip():
            raise UsageError(f"expected name=value, got {part!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"value of {name.strip()} is not a number: {value!r}") from None
    return out


def parse_xi(text: str | None, option: str = "--xi") -> dict[str, float]:
    """An ``--xi NAME=VALUE,...`` option as {name: value}: {} when it was not given (``None``);
    UsageError naming the option when it holds no pair ('', spaces, commas only) or a malformed one.
    The names and values are checked against the plant by its ``ParamSpace``, not here."""
    if text is None:
        return {}
    try:
        values = parse_assignments(text)
    except UsageError as err:
        raise UsageError(f"{option}: {err}") from None
    if not values:
        raise UsageError(f"{option} is empty; give NAME=VALUE pairs, e.g. {option} m=3,L=1,b=1")
    return values


def warn_out_of_distribution(params: Any, values: Mapping[str, float], family: str, option: str = "--xi") -> str | None:
    """One warning line on stderr when a value of ``values`` ({name: value}, as :func:`parse_xi`
    gives) lies outside its parameter's training box ``[params.low, params.high]`` (a
    ``systems.ParamSpace``): the plant is out of distribution; the command goes on. Returns the
    line, or None when every value is inside."""
    outside = []
    for i, name in enumerate(params.names):
        if name in values:
            value, low, high = float(values[name]), float(params.low[i]), float(params.high[i])
            if not low <= value <= high:
                outside.append(f"{name} = {value:g} outside the training box [{low:g}, {high:g}]")
    if not outside:
        return None
    line = f"warning: {option}: the plant is out of distribution for {family} ({'; '.join(outside)}); continuing"
    print(line, file=sys.stderr, flush=True)
    return line


# ---- numbers ---------------------------------------------------------------------------------
def check_number(name: str, value: float, low: float | None = None, high: float | None = None, *, strict: bool = False,
                 error: type[UsageError] = UsageError) -> float:
    """``value`` itself when it is finite and in range: ``>= low`` (``> low`` when ``strict``) and ``<= high``.

    Otherwise ``error`` naming ``name``, e.g. "--budget must be > 0; got -1.0".
    """
    if not math.isfinite(value):
        raise error(f"{name} must be finite; got {value!r}")
    too_low = low is not None and (value <= low if strict else value < low)
    if too_low or (high is not None and value > high):
        raise error(f"{name} must be {describe_range(low, high, strict)}; got {value!r}")
    return value


def describe_range(low: float | None, high: float | None, strict: bool = False) -> str:
    """'> 0', '>= 0', 'in (0, 1]', '<= 1': the range :func:`check_number` accepts, in words."""
    if low is not None and high is not None:
        return f"in {'(' if strict else '['}{low:g}, {high:g}]"
    if low is not None:
        return f"{'>' if strict else '>='} {low:g}"
    return f"<= {high:g}" if high is not None else "finite"


# ---- command lines ---------------------------------------------------------------------------
#: the program name the ``adaptcert`` dispatcher runs a command under (``None``: the command's own)
_invoked_as: str | None = None


def version_text() -> str:
    """What ``--version`` prints: the package version and the code version."""
    return f"adaptcert {__version__} ({code_version()})"


@contextlib.contextmanager
def invoked_as(prog: str) -> Iterator[None]:
    """Within the block, :func:`make_parser` names its program ``prog`` (``adaptcert train``, ...)."""
    global _invoked_as
    before, _invoked_as = _invoked_as, prog
    try:
        yield
    finally:
        _invoked_as = before


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose mistakes are one line on stderr (``error: ...``) and exit code 2, not
    the usage: a mistyped option names the closest one ("unrecognized option --sytem (did you mean
    --system?)"), an unknown choice the closest choice."""

    def parse_known_args(self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None):
        self._argv = list(sys.argv[1:] if args is None else args)  # for error(): the options it did not know
        return super().parse_known_args(args, namespace)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {self.explain(message)}\n")

    def explain(self, message: str) -> str:
        """The one line that :meth:`error` prints for argparse's ``message``."""
        message = " ".join(message.split())
        m = re.fullmatch(r"unrecognized arguments: (.*)", message)
        if m:
            extras = m.group(1).split()
            unknown = [a for a in extras if self._looks_like_option(a)]
            if unknown:
                return self._unknown_options(unknown)
            return f"unexpected argument(s): {' '.join(extras)} (see --help)"
        if message.startswith("the following arguments are required"):
            unknown = [a for a in self._tokens() if self._looks_like_option(a) and not self._knows(a)]
            if unknown:  # the mistyped option is why the right one is missing
                return self._unknown_options(unknown)
            return message
        m = re.fullmatch(r"argument (?P<arg>.+?): invalid choice: (?P<value>.*?) \(choose from (?P<choices>.*)\)", message)
        if m:
            action = next((a for a in self._actions if "/".join(a.option_strings) == m["arg"]
                           or (not a.option_strings and m["arg"] in (a.metavar, a.dest))), None)
            choices = [str(c) for c in getattr(action, "choices", None) or ()]
            try:
                value = str(ast.literal_eval(m["value"]))
            except (ValueError, SyntaxError):
                value = m["value"]
            close = difflib.get_close_matches(value, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            listed = ", ".join(choices) if choices else m["choices"]
            return f"argument {m['arg']}: invalid choice {value!r}{hint}; choose from {listed}"
        return message

    def _tokens(self) -> list[str]:
        argv = getattr(self, "_argv", [])
        return argv[:argv.index("--")] if "--" in argv else argv

    def _looks_like_option(self, token: str) -> bool:
        if not token.startswith(tuple(self.prefix_chars)) or len(token) < 2:
            return False
        try:  # a negative number is a value
            float(token)
            return False
        except ValueError:
            return True

    def _options(self) -> set[str]:
        """The option strings of this parser and of its subcommands' (whose options its command line holds too)."""
        out = set(self._option_string_actions)
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    out |= Parser._options(sub)
        return out

    def _knows(self, token: str) -> bool:
        name, options = token.split("=", 1)[0], self._options()
        if name in options:
            return True
        if name[1] not in self.prefix_chars:  # -xVALUE: a short option with its value
            return name[:2] in options
        return self.allow_abbrev and any(o.startswith(name) for o in options)

    def _suggestable(self) -> list[str]:
        return [o for o, a in self._option_string_actions.items() if a.help is not argparse.SUPPRESS]

    def _unknown_options(self, tokens: list[str]) -> str:
        parts = []
        known = {o.lstrip(self.prefix_chars): o for o in self._suggestable()}  # the dashes are alike in all
        for token in dict.fromkeys(t.split("=", 1)[0] for t in tokens):
            close = [known[c] for c in difflib.get_close_matches(token.lstrip(self.prefix_chars), known, n=1)]
            parts.append(f"unrecognized option {token} " + (f"(did you mean {close[0]}?)" if close else "(see --help)"))
        return "; ".join(parts)


def make_parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """A :class:`Parser` whose description is the docstring's first line (after 'prog: '), whose
    epilog is the rest of the docstring (examples), with ``--version``."""
    head = doc.split("\n")[0]
    p = Parser(prog=_invoked_as or prog, description=head.split(": ", 1)[-1],
               epilog=doc.split("\n", 2)[2] if doc.count("\n") >= 2 else None,
               formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=version_text(), help="print the version and exit")
    return p


def add_common_arguments(p: argparse.ArgumentParser, progress: bool = True) -> None:
    """``--threads`` (and ``--no-progress``): the options every command (every long one) shares."""
    p.add_argument("--threads", type=int, metavar="N",
                   help=f"torch threads (default ${THREADS_ENV} or 1: the networks are small, more threads rarely pay)")
    if progress:
        p.add_argument("--no-progress", action="store_true", help="no progress bars or progress lines")


def progress_printer(enabled: bool = True) -> Callable[[str], None]:
    """What a command says about its progress: each message as one stderr line, or nothing
    when not ``enabled`` (``--no-progress``)."""

    def say(message: str) -> None:
        if enabled:
            print(message, file=sys.stderr, flush=True)

    return say


def set_threads(n: int | None = None, children: bool = False) -> int:
    """Set torch's thread count: ``n``, else ``$ADAPTCERT_THREADS``, else 1; with ``children`` also
    export it, so that the worker processes this one starts use the same count."""
    import torch

    if n is None:
        text = os.environ.get(THREADS_ENV, "1")
        try:
            n = int(text)
        except ValueError:
            raise UsageError(f"${THREADS_ENV} must be a positive integer, got {text!r}") from None
    if n < 1:
        raise UsageError(f"the thread count must be a positive integer, got {n}")
    torch.set_num_threads(n)
    if children:
        os.environ[THREADS_ENV] = str(n)
    return n


def add_jobs_argument(p: argparse.ArgumentParser, what: str = "units") -> None:
    """``--jobs N``: how many worker processes (0: one per core); resolve it with :func:`jobs`."""
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help=f"{what} computed in parallel, each in its own process on one core (0: all cores; default 1)")


def jobs(n: int | None) -> int:
    """A ``--jobs`` value: 0 means every core, a positive number itself; UsageError otherwise."""
    if n is None:
        return 1
    if n < 0:
        raise UsageError(f"--jobs must be 0 (all cores) or a positive integer, got {n}")
    return n if n > 0 else (os.cpu_count() or 1)


def run_main(body: Callable[[], int], errors: tuple[type[BaseException], ...] = (), threads: int | None = None,
             out_arg: str | None = None) -> int:
    """Run a CLI body; user mistakes become one line on stderr and exit code 2.

    ``errors`` adds further exception types counted as user mistakes (``UsageError`` and
    ``ValueError`` always are); an ``OSError`` while writing ``out_arg`` is reported as such.
    """
    try:
        set_threads(threads)
        return body()
    except (UsageError, ValueError, *errors) as err:
        print(f"error: {first_line(err)}", file=sys.stderr)
        return 2
    except OSError as err:
        where = f" {out_arg}" if out_arg else ""
        print(f"error: cannot write{where}: {err.strerror or err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
