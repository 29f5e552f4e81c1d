"""certify.sweep: bad input refused before any work, the tasks it plans, and a kill -9 then a rerun
that computes only the missing tasks (the process pool; Ray is in tests/cli/test_executors_ray.py)."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from adaptcert import executors
from certify import sweep
from tests.helpers import CI_CKPT, ROOT

CKPT = CI_CKPT
#: the smallest certification settings certify.run has, deterministic (box budgets, no clock)
FAST = ["--quick", "--no-time-limits", "--no-margins", "--no-progress"]


@pytest.mark.parametrize("grid, says", [
    ("x=1:2:3", "unknown parameter 'x'"),
    ("m=a:2:3", "LO is not a number: 'a'"),
    ("m=1:2:0", "number of points must be a positive integer; got 0"),
    ("m=1:2:two", "number of points must be a positive integer; got 'two'"),
    ("m=-1:2:3", "parameter m must be positive"),
    ("b=-0.5:0:2", "parameter b must be non-negative"),
    ("m=2:1:3", "need LO <= HI"),
    ("m=1:nan:3", "must be finite"),
    ("m", "expects NAME=LO:HI:N or NAME=VALUE"),
])
def test_a_malformed_grid_is_one_line_and_writes_nothing(tmp_path, capsys, grid, says):
    out = tmp_path / "sweep"
    assert sweep.main(["--ckpt", str(CKPT), "--grid", grid, "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and says in err, err
    assert not out.exists()


def test_ray_without_the_extra_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    from experiments import run as paper_run
    from train import experiments

    runs = {"certify.sweep": (sweep.main, ["--ckpt", str(CKPT), "--grid", "m=1:2:2", "--out", str(tmp_path / "s")]),
            "experiments.run": (paper_run.main, ["--quick", "--out", str(tmp_path / "p")]),
            "train.experiments": (experiments.main, ["table2", "--quick", "--out", str(tmp_path / "t.json")])}
    for name, (main, argv) in runs.items():
        assert main([*argv, "--executor", "ray"]) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "pip install -e '.[ray]'" in err, (name, err)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.ray
def test_an_unreachable_address_is_refused_before_any_work(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "sweep"
    assert sweep.main(["--ckpt", str(CKPT), "--grid", "m=1:2:2", "--executor", "ray", "--address", "127.0.0.1:9",
                       "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot reach the Ray cluster at 127.0.0.1:9" in err, err
    assert not out.exists()
    with pytest.raises(executors.UsageError, match="needs --executor ray"):
        executors.check(executors.ExecutorSettings("process", 1, "127.0.0.1:9"))


def test_the_plan_spans_the_grid_adds_samples_and_named_tests_once():
    import systems

    sysm = systems.get("pendulum")
    grid = sweep.parse_grid("m=0.5:3:6,b=0.2:1:5,L=1", sysm.params)
    assert grid["m"] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0] and grid["L"] == [1.0]
    tasks = sweep.plan(sysm, sysm.params.nominal, grid, sample=4, seed=0, tests=True)
    # 30 grid plants, 4 sampled, the in-range and OOD tests minus the two the grid holds (b0.8, ood)
    assert len(tasks) == 30 + 4 + 2 and len({t.id for t in tasks}) == len(tasks)
    assert {t.source for t in tasks} == {"--grid", "sample", "m2", "L2"}
    low, high = sysm.params.low.tolist(), sysm.params.high.tolist()
    assert all(lo <= v <= hi for t in tasks if t.source == "sample" for v, lo, hi in zip(t.xi, low, high))
    again = sweep.plan(sysm, sysm.params.nominal, grid, sample=4, seed=0, tests=True)
    assert [t.xi for t in again] == [t.xi for t in tasks]  # the sample is seeded


@pytest.fixture(scope="module")
def lqr_ckpt(tmp_path_factory) -> pathlib.Path:
    """An LQR checkpoint: its quadratic V certifies in seconds."""
    from train import run

    path = tmp_path_factory.mktemp("lqr") / "lqr.pt"
    assert run.main(["--system", "pendulum", "--method", "lqr", "--out", str(path), "--no-progress"]) == 0
    return path


def _cmd(ckpt: pathlib.Path, out: pathlib.Path) -> list[str]:
    return [sys.executable, "-m", "certify.sweep", "--ckpt", str(ckpt), "--grid", "m=2.5:3:2", "--jobs", "1",
            "--out", str(out), *FAST[:-1]]


@pytest.mark.slow
def test_kill_9_mid_sweep_then_the_same_command_runs_only_the_missing_tasks(tmp_path, lqr_ckpt):
    out = tmp_path / "sweep"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(_cmd(lqr_ckpt, out), cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    certs = out / sweep.CERT_DIR
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(certs.glob("*.cert.json")) and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its worker, mid-sweep
    proc.wait()
    done = {p.name: p.read_bytes() for p in certs.glob("*.cert.json")}
    assert proc.returncode == -signal.SIGKILL and len(done) == 1, (proc.returncode, sorted(done))
    assert not (out / "summary.json").exists()

    rerun = subprocess.run(_cmd(lqr_ckpt, out), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert "2 task(s): 1 with a certificate of this checkpoint and these settings, 1 to run" in rerun.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["reused"], summary["computed"], summary["failed"]) == (1, 1, 0)
    assert all((certs / name).read_bytes() == data for name, data in done.items())  # not recomputed
    assert len(list(certs.glob("*.cert.json"))) == 2 and [r["status"] for r in summary["rows"]] == ["verified"] * 2
    csv = (out / "summary.csv").read_text().splitlines()
    assert csv[0].startswith("task,m,L,b,source,status,rho,") and len(csv) == 3
    html = (out / "map.html").read_text()
    assert 'data-figure="map"' in html and "2 plants" in html


def test_a_certificate_of_other_settings_is_not_reused(tmp_path):
    import systems

    sysm = systems.get("pendulum")
    task = sweep.plan(sysm, sysm.params.nominal, {"m": [2.0]}, 0, 0, False)[0]
    key = sweep.task_key("abc", task, sweep.SweepSettings())
    assert key != sweep.task_key("abd", task, sweep.SweepSettings())  # another checkpoint
    assert key != sweep.task_key("abc", task, sweep.SweepSettings(adapt=1))
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"identity": {"checkpoint": {"sweep": {"key": key}}}}))
    assert sweep.reusable(path, key) is not None and sweep.reusable(path, "other") is None
    path.write_text('{"identity": {"check')  # a torn file (never written by the atomic writes, but)
    assert sweep.reusable(path, key) is None
