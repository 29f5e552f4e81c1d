"""Bad input to every command: one line naming the problem, exit code 2, no traceback, no output
file (not even a temporary one), and a pickled payload never runs."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

import pytest
import torch

import systems
from train import learn
from train.settings import TrainSettings

# the modules, not the functions train/__init__ exports under the same names
ENTRY = {name: importlib.import_module(name).main for name in ("train.run", "train.adapt", "certify.run", "reports.certificate")}


pytestmark = pytest.mark.usefixtures("keep_threads")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A good task checkpoint and every kind of bad one (built from it)."""
    d = tmp_path_factory.mktemp("inputs")
    s = systems.get("pendulum")
    good = learn.lqr_checkpoint(TrainSettings(system="pendulum", xi={"m": 3.0, "L": 1.0, "b": 1.0}))
    good.save(d / "good.pt")
    raw = (d / "good.pt").read_bytes()
    (d / "empty.pt").write_bytes(b"")
    (d / "truncated.pt").write_bytes(raw[: len(raw) // 2])
    (d / "random.pt").write_bytes(bytes(torch.randint(0, 256, (4096,), generator=torch.Generator().manual_seed(0), dtype=torch.uint8).tolist()))
    payload = torch.load(d / "good.pt", weights_only=True)

    def variant(name, edit):
        data = torch.load(d / "good.pt", weights_only=True)
        edit(data)
        torch.save(data, d / name)

    variant("newer.pt", lambda p: p.update(schema=99))
    variant("nan.pt", lambda p: p["nets"]["pi"]["state"][next(iter(p["nets"]["pi"]["state"]))].fill_(float("nan")))
    variant("inf.pt", lambda p: p["nets"]["V"]["state"][next(iter(p["nets"]["V"]["state"]))].fill_(float("inf")))

    def wrong_shape(p):
        k = next(iter(p["nets"]["V"]["state"]))
        p["nets"]["V"]["state"][k] = torch.zeros(5, 5, 5)

    variant("shape.pt", wrong_shape)
    variant("unknown_system.pt", lambda p: p.update(system="submarine"))
    (d / "bad.toml").write_text("[dlearning\nd_steps = 3")
    (d / "bad.resume").write_bytes(b"not a resume file")
    assert payload["kind"] == "adaptcert-checkpoint" and s.name == "pendulum"
    return d


CHECKPOINT_CASES = [
    ("missing.pt", "checkpoint not found"),
    ("empty.pt", "empty"),
    ("truncated.pt", "corrupt"),
    ("random.pt", "corrupt"),
    ("newer.pt", "schema 99"),
    ("nan.pt", "non-finite"),
    ("inf.pt", "non-finite"),
    ("shape.pt", "does not match its declared shape"),
    ("unknown_system.pt", "unknown system"),
]


def _call(cli, argv, capsys):
    code = ENTRY[cli](argv)
    out = capsys.readouterr()
    return code, out.err


def _assert_refused(code, err, message, outdir):
    assert code == 2, err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message in err, err
    assert "Traceback" not in err
    assert list(outdir.iterdir()) == [], "no output and no temporary file"


@pytest.mark.parametrize("name, message", CHECKPOINT_CASES)
def test_adapt_refuses_bad_checkpoints(files, tmp_path, capsys, name, message):
    code, err = _call("train.adapt", ["--ckpt", str(files / name), "--xi", "m=3", "--iterations", "1", "--no-progress",
                                      "--out", str(tmp_path / "a.pt")], capsys)
    _assert_refused(code, err, message, tmp_path)


@pytest.mark.parametrize("name, message", CHECKPOINT_CASES)
def test_certify_refuses_bad_checkpoints(files, tmp_path, capsys, name, message):
    code, err = _call("certify.run", ["--ckpt", str(files / name), "--out", str(tmp_path / "c.json"), "--html",
                                      str(tmp_path / "r.html"), "--quick", "--no-progress"], capsys)
    _assert_refused(code, err, message, tmp_path)


@pytest.mark.parametrize("args, message", [
    (["--xi", "mass=3"], "unknown parameter name"),
    (["--xi", "m=-3"], "must be positive"),
    (["--xi", "m=nan"], "m"),
    (["--xi", "m"], "expected name=value"),
    (["--xi", "m=heavy"], "not a number"),
    (["--config", "{d}/bad.toml"], "malformed TOML"),
    (["--config", "{d}/none.toml"], "settings file not found"),
    (["--set", "dlearning.nope=1"], "unknown setting"),
    (["--set", "dlearning.d_steps=many"], "cannot take the value"),
])
def test_train_run_refuses_bad_settings(files, tmp_path, capsys, args, message):
    argv = [a.format(d=files) for a in args] + ["--quick", "--no-progress", "--out", str(tmp_path / "m.pt")]
    code, err = _call("train.run", argv, capsys)
    _assert_refused(code, err, message, tmp_path)


@pytest.mark.parametrize("cli", ["train.run", "certify.run", "reports.certificate"])
def test_unwritable_outputs(files, tmp_path, capsys, cli):
    lead = {"train.run": ["--quick", "--no-progress"],
            "certify.run": ["--ckpt", str(files / "good.pt"), "--quick", "--no-progress"],
            "reports.certificate": [str(files / "good.pt")]}[cli]
    code, err = _call(cli, [*lead, "--out", str(tmp_path / "no" / "such" / "x")], capsys)
    _assert_refused(code, err, "does not exist", tmp_path)
    code, err = _call(cli, [*lead, "--out", str(tmp_path)], capsys)
    _assert_refused(code, err, "folder", tmp_path)


def test_corrupt_resume_file(files, tmp_path, capsys):
    out = tmp_path / "m.pt"
    (tmp_path / "m.pt.resume").write_bytes(b"garbage, not a resume file")
    code, err = _call("train.run", ["--quick", "--no-progress", "--resume", "--out", str(out)], capsys)
    assert code == 2 and "resume" in err and err.count("\n") == 1 and not out.exists()


def test_certificate_of_another_system(files, tmp_path, capsys):
    code, err = _call("certify.run", ["--ckpt", str(files / "good.pt"), "--system", "uav", "--out", str(tmp_path / "c.json")], capsys)
    _assert_refused(code, err, "not 'uav'", tmp_path)


@pytest.mark.parametrize("cli", ["train.adapt", "certify.run"])
def test_pickled_payload_never_runs(tmp_path, capsys, cli):
    """A checkpoint whose unpickling would create a file: refused, and the file never appears."""
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.makedirs, (str(marker),))

    evil = tmp_path / "evil.pt"
    torch.save({"kind": "adaptcert-checkpoint", "schema": 1, "system": "pendulum", "nets": Payload()}, evil)
    assert not marker.exists()
    outdir = tmp_path / "out"
    outdir.mkdir()
    extra = ["--xi", "m=3"] if cli == "train.adapt" else ["--quick"]
    code, err = _call(cli, ["--ckpt", str(evil), *extra, "--out", str(outdir / "x")], capsys)
    _assert_refused(code, err, "not plain data", outdir)
    assert not marker.exists(), "the payload ran"


@pytest.mark.slow
def test_real_command_lines_have_no_traceback(files, tmp_path):
    """The same through `python -m` (argparse errors included): exit 2, no traceback."""
    for argv in (["certify.run", "--ckpt", str(files / "truncated.pt"), "--out", str(tmp_path / "c.json")],
                 ["train.run", "--system", "rocket", "--out", str(tmp_path / "m.pt")],
                 ["train.adapt", "--ckpt", str(files / "nan.pt"), "--xi", "m=3", "--out", str(tmp_path / "a.pt")]):
        r = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=120,
                           env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert r.returncode == 2, (argv, r.stderr)
        assert "Traceback" not in r.stderr and "error" in r.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("cli", ["train.run", "certify.run", "reports.certificate"])
def test_output_folder_without_write_permission(files, tmp_path, capsys, monkeypatch, cli):
    """(The tests run as root, for whom every folder is writable: the permission check is faked.)"""
    import adaptcert.plumbing

    real = os.access
    monkeypatch.setattr(adaptcert.plumbing.os, "access", lambda p, mode: False if mode == os.W_OK else real(p, mode))
    lead = {"train.run": ["--quick", "--no-progress"],
            "certify.run": ["--ckpt", str(files / "good.pt"), "--quick", "--no-progress"],
            "reports.certificate": [str(files / "good.pt")]}[cli]
    code, err = _call(cli, [*lead, "--out", str(tmp_path / "x")], capsys)
    _assert_refused(code, err, "not writable", tmp_path)


#: a user's plant whose dynamics the certifier cannot bound as written (numpy on a state; a sqrt whose
#: argument reaches below 0 in the box), next to the same plant written with ops.sin for the controller
USER_PLANT = '''
import numpy as np
import torch
from systems._base import ParamSpace, System, as_vector


def _make(dynamics):
    params = ParamSpace(names=("m", "c"), units=("kg", "N s/m"), nominal=as_vector([1.0, 0.5]), low=as_vector([0.5, 0.2]),
                        high=as_vector([2.0, 1.0]), positive=frozenset({"m"}), nonnegative=frozenset({"c"}))
    return System(name="user_plant", description="a user's plant", state_names=("p", "v"), state_units=("m", "m/s"),
                  input_names=("force",), input_units=("N",), params=params, box=(as_vector([-2.0, -2.0]), as_vector([2.0, 2.0])),
                  u_low=as_vector([-10.0]), u_high=as_vector([10.0]), dt=0.01, horizon=300, dynamics=dynamics,
                  trim=lambda xi: torch.zeros(*xi.shape[:-1], 1, dtype=xi.dtype))


def smooth(x, u, xi, ops):
    p, v = x
    (force,) = u
    m, c = xi
    return [v, (force - c * v - 0.5 * ops.sin(p)) / m]


def numpy_sin(x, u, xi, ops):
    p, v = x
    (force,) = u
    m, c = xi
    return [v, (force - c * v - 0.5 * np.sin(p)) / m]


def sqrt_below(x, u, xi, ops):
    p, v = x
    (force,) = u
    m, c = xi
    return [v, (force - c * v - 0.1 * torch.sqrt(p + 1.7)) / m]


def make():
    return _make(smooth)


def make_numpy():
    return _make(numpy_sin)


def make_sqrt():
    return _make(sqrt_below)
'''


def _plant_line(code: str) -> int:
    return next(i for i, line in enumerate(USER_PLANT.splitlines(), 1) if code in line)


@pytest.mark.parametrize("maker, code, message", [
    ("make_numpy", "return [v, (force - c * v - 0.5 * np.sin(p)) / m]", "cannot be evaluated on bounds: a numpy function"),
    ("make_sqrt", "return [v, (force - c * v - 0.1 * torch.sqrt(p + 1.7)) / m]",
     "is not defined on part of the box (its argument reaches -0.3"),
])
def test_certify_refuses_dynamics_it_cannot_bound(tmp_path, capsys, maker, code, message):
    """A user's plant whose dynamics cannot be bounded as written: one line naming the line, exit 2, no file."""
    from train import lqr
    from train.checkpoint import Checkpoint

    src = tmp_path / "src"
    src.mkdir()
    (src / "plant.py").write_text(USER_PLANT)
    s = systems.get(f"{src / 'plant.py'}:{maker}")
    good = systems.get(f"{src / 'plant.py'}:make")
    pi, V = lqr.controller(good, good.params.nominal, design_xi=good.params.nominal)
    Checkpoint(V=V, D=None, pi=pi, system=s, xi=s.params.nominal, meta={"method": "lqr", "seed": 0}).save(src / "task.pt")
    out = tmp_path / "out"
    out.mkdir()
    status, err = _call("certify.run", ["--ckpt", str(src / "task.pt"), "--system", f"{src / 'plant.py'}:{maker}", "--quick",
                                      "--no-margins", "--no-progress", "--out", str(out / "c.json")], capsys)
    _assert_refused(status, err, f"plant.py:{_plant_line(code)} (`{code}`) {message}", out)
