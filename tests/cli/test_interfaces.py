"""The command-line interfaces: the ``adaptcert`` dispatcher, and every CLI's shared options
(--version, --threads, --no-progress on the long ones, --quick as the one tiny preset, --jobs 0)
with a help text for every option."""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tomllib

import pytest

from adaptcert import cli, plumbing
from tests.helpers import ROOT

#: every command-line module (the dispatcher's commands and the two it leaves to ``python -m``)
CLIS = ("train.run", "train.adapt", "train.experiments", "certify.run", "certify.gate", "reports.certificate",
        "reports.compare", "experiments.run", "systems.__main__")
LONG = ("train.run", "train.adapt", "train.experiments", "certify.run", "experiments.run")
QUICK = ("train.run", "train.experiments", "certify.run", "experiments.run")


pytestmark = pytest.mark.usefixtures("keep_threads")


def _parser(module: str) -> argparse.ArgumentParser:
    return importlib.import_module(module).build_parser()


def _options(p: argparse.ArgumentParser) -> set[str]:
    return {o for a in p._actions for o in a.option_strings if a.help != argparse.SUPPRESS}


@pytest.mark.parametrize("module", CLIS)
def test_every_option_has_help(module):
    p = _parser(module)
    visible = {a.dest for a in p._actions if a.help != argparse.SUPPRESS}
    for action in p._actions:
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            continue
        if action.help == argparse.SUPPRESS:  # a hidden deprecated alias of a visible option
            assert action.dest in visible, (module, action.option_strings)
        else:
            assert action.help and action.help.strip(), (module, action.option_strings or action.dest)


@pytest.mark.parametrize("module", CLIS)
def test_shared_options(module):
    opts = _options(_parser(module))
    assert {"--version", "--threads"} <= opts, module
    assert ("--no-progress" in opts) == (module in LONG), module
    assert ("--quick" in opts) == (module in QUICK), module
    assert "--fast" not in opts


def test_fast_is_a_hidden_alias_of_quick():
    p = _parser("certify.run")
    assert p.parse_args(["--ckpt", "c.pt", "--out", "x.json", "--fast"]).quick
    assert "--fast" not in p.format_help()


def test_jobs_zero_is_every_core():
    assert plumbing.jobs(0) == (os.cpu_count() or 1) and plumbing.jobs(3) == 3 and plumbing.jobs(None) == 1
    with pytest.raises(plumbing.UsageError, match="--jobs"):
        plumbing.jobs(-1)
    assert _parser("experiments.run").parse_args(["--jobs", "0", "--out", "p"]).jobs == 0


def test_bad_thread_count_is_one_line(capsys):
    from systems.__main__ import main

    assert main(["--threads", "0", "pendulum"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "thread count" in err


def test_progress_printer(capsys):
    plumbing.progress_printer(False)("hidden")
    plumbing.progress_printer(True)("shown")
    assert capsys.readouterr().err == "shown\n"


def test_no_progress_silences_training(tmp_path, capsys):
    from train.run import main

    out = tmp_path / "dl.pt"
    argv = ["--quick", "--method", "dlearning", "--set", "iterations=1", "--set", "pretrain_steps=0", "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    assert capsys.readouterr().err == "" and out.exists()


def test_dispatcher_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    for name, (module, summary) in cli.COMMANDS.items():
        assert f"  {name} " in text and summary in text and module in text


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_dispatcher_summaries_are_the_docstrings(name):
    module, summary = cli.COMMANDS[name]
    head = importlib.import_module(module).__doc__.split("\n")[0]
    assert head.split(": ", 1)[1].rstrip(".") == summary


def test_dispatcher_version_and_unknown_command(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("adaptcert 0.1.0 (")
    assert cli.main(["nosuch"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown command 'nosuch'") and err.count("\n") == 1
    assert cli.main([]) == 2


def test_dispatcher_runs_a_command_under_its_name(capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["gate", "--help"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.startswith("usage: adaptcert gate")
    assert _parser("certify.gate").prog == "python -m certify.gate"  # outside the dispatcher: its own name


def test_python_m_adaptcert_is_fast():
    """``python -m adaptcert --help`` imports none of the commands (no torch)."""
    code = "import runpy, sys; sys.argv = ['adaptcert', '--help']\ntry:\n    runpy.run_module('adaptcert', run_name='__main__')\n" \
           "except SystemExit as e:\n    print(e.code, 'torch' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr
    assert "commands:" in r.stdout and r.stdout.strip().endswith("0 False"), r.stdout
    r = subprocess.run([sys.executable, "-m", "adaptcert", "nosuch"], capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "unknown command" in r.stderr


def test_pyproject_declares_the_console_script_and_ruff():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["adaptcert"] == "adaptcert.cli:main"
    module, func = meta["project"]["scripts"]["adaptcert"].split(":")
    assert callable(getattr(importlib.import_module(module), func))
    assert any(dep.startswith("ruff") for dep in meta["project"]["optional-dependencies"]["test"])
    assert {"docs", ".venv"} <= set(meta["tool"]["ruff"]["extend-exclude"])


def test_ci_runs_ruff_after_the_install_and_before_the_tests():
    ci = (ROOT / ".ci" / "run").read_text()
    install, ruff, tests = (ci.index(s) for s in ("pip install -e '.[test,ray]'", ".venv/bin/ruff check .", "-m pytest"))
    assert install < ruff < tests
