"""Command-line manners: a mistyped option or choice is one line naming the closest one (exit 2),
an empty --xi is refused, an --xi outside the training box is a one-line warning (and the work goes on)."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import systems
from adaptcert import plumbing

pytestmark = pytest.mark.usefixtures("keep_threads")

#: (command, a command line with one mistyped option, the option meant)
TYPOS = [
    ("train.run", ["--sytem", "pendulum", "--out", "m.pt"], "--system"),
    ("train.run", ["--sytem", "pendulum"], "--system"),  # also when a required option is missing
    ("train.adapt", ["--ckpt", "m.pt", "--xi", "m=3", "--iteratons", "3", "--out", "a.pt"], "--iterations"),
    ("certify.run", ["--ckpt", "m.pt", "--bugdet", "3", "--out", "c.json"], "--budget"),
    ("certify.run", ["--ckpt", "m.pt", "--out=c.json", "--no-margnis"], "--no-margins"),
    ("certify.check", ["cert.json", "--ckpp", "m.pt"], "--ckpt"),
    ("certify.gate", ["--basline", "a.json", "--candidate", "b.json"], "--baseline"),
]


def _main(command: str):
    module = "certify.check.cli" if command == "certify.check" else command
    return importlib.import_module(module).main


def _one_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].strip(), err
    assert "usage:" not in err and "Traceback" not in err, err
    return lines[0]


def _exit_code(command: str, argv: list[str], capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as stop:
        _main(command)(argv)
    return stop.value.code, capsys.readouterr().err


@pytest.mark.parametrize("command, argv, meant", TYPOS)
def test_a_mistyped_option_names_the_right_one(command, argv, meant, capsys):
    code, err = _exit_code(command, argv, capsys)
    line = _one_line(err)
    assert code == 2
    assert line.startswith("error: unrecognized option ") and f"(did you mean {meant}?)" in line, line


@pytest.mark.slow
def test_the_real_command_line_is_one_line_too():
    r = subprocess.run([sys.executable, "-m", "train.run", "--sytem", "pendulum", "--out", "m.pt"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert _one_line(r.stderr) == "error: unrecognized option --sytem (did you mean --system?)"


def test_an_unknown_choice_is_one_line_naming_the_closest(capsys):
    code, err = _exit_code("train.run", ["--method", "reptil", "--out", "m.pt"], capsys)
    line = _one_line(err)
    assert code == 2 and "invalid choice 'reptil'" in line and "did you mean 'reptile'?" in line
    assert "choose from reptile, dlearning, lqr" in line
    code, err = _exit_code("certify.run", ["--ckpt", "m.pt", "--out", "c.json", "--bounds", "affine"], capsys)
    line = _one_line(err)
    assert code == 2 and line.startswith("error: argument --bounds: invalid choice 'affine'") and "linear" in line


def test_other_parser_mistakes_are_one_line(capsys):
    code, err = _exit_code("certify.check", [], capsys)
    assert code == 2 and _one_line(err) == "error: the following arguments are required: certificate"
    code, err = _exit_code("train.run", ["--s", "1", "--out", "m.pt"], capsys)  # --system, --set, --seed
    assert code == 2 and _one_line(err).startswith("error: ambiguous option: --s could match")
    code, err = _exit_code("train.run", ["--out", "m.pt", "stray"], capsys)
    assert code == 2 and "stray" in _one_line(err)
    code, err = _exit_code("train.adapt", ["--ckpt", "m.pt", "--xi", "m=3", "--iterations", "many", "--out", "a.pt"], capsys)
    assert code == 2 and "--iterations" in _one_line(err)
    code, err = _exit_code("certify.gate", ["--frobnicate"], capsys)  # nothing close: pointed at --help
    assert code == 2 and _one_line(err) == "error: unrecognized option --frobnicate (see --help)"


def test_unknown_options_only_abbreviations_and_negative_numbers_are_known():
    p = plumbing.make_parser("prog", "prog: a test")
    p.add_argument("--system")
    p.add_argument("-n", type=int)
    assert p.parse_args(["--sys", "x", "-n", "-3"]).n == -3  # a unique prefix, a negative value
    p._argv = ["--sys", "x", "-n3", "--sytem=y", "-1", "--", "--zzz"]
    assert p.explain("the following arguments are required: --out") == \
        "unrecognized option --sytem (did you mean --system?)"


# ---- --xi ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("text", ["", "   ", ",", " , ,"])
def test_an_empty_xi_is_refused(text):
    with pytest.raises(plumbing.UsageError, match="--xi is empty"):
        plumbing.parse_xi(text)


@pytest.mark.parametrize("text, message", [("m", "expected name=value"), ("m=heavy", "not a number"), ("=3", "expected name=value")])
def test_a_malformed_xi_is_refused_naming_the_option(text, message):
    with pytest.raises(plumbing.UsageError, match=message) as err:
        plumbing.parse_xi(text)
    assert str(err.value).startswith("--xi: ") and "\n" not in str(err.value)


def test_xi_not_given_is_nothing_and_a_good_one_is_parsed():
    assert plumbing.parse_xi(None) == {}
    assert plumbing.parse_xi(" m=3, L=1 ,") == {"m": 3.0, "L": 1.0}


@pytest.fixture(scope="module")
def lqr_ckpt(tmp_path_factory):
    from train import learn
    from train.settings import TrainSettings

    path = tmp_path_factory.mktemp("ckpt") / "lqr.pt"
    learn.lqr_checkpoint(TrainSettings(system="pendulum", xi={"m": 1.0})).save(path)
    return path


@pytest.mark.parametrize("command, lead", [
    ("train.run", ["--method", "lqr", "--no-progress"]),
    ("train.adapt", ["--ckpt", "absent.pt", "--no-progress"]),  # the form of --xi is checked before the file
    ("certify.run", ["--ckpt", "{ckpt}", "--quick", "--no-progress"]),
])
@pytest.mark.parametrize("text", ["", " , "])
def test_the_commands_refuse_an_empty_xi(command, lead, text, lqr_ckpt, tmp_path, capsys):
    argv = [a.format(ckpt=lqr_ckpt) for a in lead] + ["--xi", text, "--out", str(tmp_path / "out")]
    code = _main(command)(argv)
    line = _one_line(capsys.readouterr().err)
    assert code == 2 and line.startswith("error: --xi is empty"), line
    assert list(tmp_path.iterdir()) == []


def test_an_xi_outside_the_training_box_is_a_warning(capsys):
    params = systems.get("pendulum").params  # m, L in [0.5, 2], b in [0.2, 0.8]
    line = plumbing.warn_out_of_distribution(params, {"m": 3.0, "L": 1.0}, "pendulum")
    assert capsys.readouterr().err == line + "\n"
    assert line.startswith("warning: --xi: the plant is out of distribution for pendulum")
    assert "m = 3 outside the training box [0.5, 2]" in line and "L =" not in line
    line = plumbing.warn_out_of_distribution(params, {"m": 0.1, "b": 1.0}, "pendulum")
    assert "m = 0.1 outside the training box [0.5, 2]" in line and "b = 1 outside the training box [0.2, 0.8]" in line
    assert len(capsys.readouterr().err.splitlines()) == 1


def test_an_xi_inside_the_training_box_says_nothing(capsys):
    params = systems.get("pendulum").params
    assert plumbing.warn_out_of_distribution(params, {"m": 2.0, "L": 0.5, "b": 0.8}, "pendulum") is None
    assert plumbing.warn_out_of_distribution(params, {}, "pendulum") is None
    assert capsys.readouterr().err == ""


def test_train_run_warns_and_goes_on(tmp_path, capsys):
    """The LQR design at m=3 (outside the box): the warning line, then the checkpoint as usual."""
    from train.run import main

    out = tmp_path / "lqr.pt"
    assert main(["--method", "lqr", "--xi", "m=3", "--no-progress", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert line.startswith("warning: ") and "m = 3 outside the training box [0.5, 2]" in line
    assert out.exists() and captured.out.startswith(f"wrote {out}")
