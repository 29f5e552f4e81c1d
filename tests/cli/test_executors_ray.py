"""adaptcert.executors on a real local Ray cluster (2 CPUs, started once for the module): the same
results as the process pool for the same seeds, and a job that raises is reported while the
others finish. Skipped where the extra is not installed (``pip install -e '.[ray]'``; CI installs it)."""

import json
import pathlib
import sys

import pytest

#: a real Ray cluster, started once for the module (half a minute)
pytestmark = [pytest.mark.ray, pytest.mark.slow]
ray = pytest.importorskip("ray")

from adaptcert import executors  # noqa: E402

RAY = executors.ExecutorSettings("ray", workers=2)
POOL = executors.ExecutorSettings("process", workers=2)


@pytest.fixture(scope="module")
def cluster():
    """One local cluster for every test here (it takes seconds to start); the pools join it."""
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # this file's jobs travel by value
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def seeded(workdir: pathlib.Path, seed: int) -> list[float]:
    """A seeded job: draws of its own generator, and a file written beside it."""
    import random

    x = [random.Random(seed).random() for _ in range(4)]
    (workdir / f"x{seed}.txt").write_text(repr(x))
    return x


def raises(workdir: pathlib.Path, what: str):
    raise RuntimeError(what)


CLOCK = ("seconds", "wall_time", "adapt_seconds", "created")


def _timeless(doc):
    """A document without its clock readings (what may differ between two runs of the same work)."""
    if isinstance(doc, dict):
        return {k: _timeless(v) for k, v in doc.items() if k not in CLOCK}
    return [_timeless(v) for v in doc] if isinstance(doc, list) else doc


def test_a_sweep_on_ray_equals_the_process_pool(cluster, tmp_path):
    from certify import sweep
    from train import run

    ckpt = tmp_path / "lqr.pt"  # an LQR checkpoint: its quadratic V certifies in seconds
    assert run.main(["--system", "pendulum", "--method", "lqr", "--out", str(ckpt), "--no-progress"]) == 0
    argv = ["--ckpt", str(ckpt), "--grid", "m=2.5:3:2,b=0.8", "--quick", "--no-time-limits", "--no-margins", "--no-progress",
            "--jobs", "2"]
    assert sweep.main([*argv, "--out", str(tmp_path / "pool")]) == 0
    assert sweep.main([*argv, "--executor", "ray", "--out", str(tmp_path / "ray")]) == 0
    assert ray.is_initialized()  # the sweep joined the module's cluster and left it running
    pool, on_ray = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("pool", "ray"))
    assert on_ray["executor"]["kind"] == "ray" and len(on_ray["rows"]) == 2
    assert _timeless(on_ray["rows"]) == _timeless(pool["rows"])
    assert [r["status"] for r in pool["rows"]] == ["verified"] * 2
    for r in pool["rows"]:
        ray_cert, pool_cert = (json.loads((tmp_path / d / r["certificate"]).read_text()) for d in ("ray", "pool"))
        assert _timeless(ray_cert) == _timeless(pool_cert)


def test_same_values_and_files_on_both_and_a_job_that_raises_is_reported_while_the_others_finish(cluster):
    jobs = [executors.Job("s0", seeded, (0,)), executors.Job("bad", raises, ("unit bad broke",)), executors.Job("s1", seeded, (1,))]
    lines: list[str] = []
    got = {kind.kind: {o.name: o for o in executors.run(jobs, kind, lines.append)} for kind in (POOL, RAY)}
    for outs in got.values():
        assert set(outs) == {"s0", "bad", "s1"} and outs["s0"].ok and outs["s1"].ok
        assert outs["bad"].error == "RuntimeError: unit bad broke" and "raise RuntimeError(what)" in outs["bad"].detail
    assert {n: (o.value, o.files) for n, o in got["ray"].items()} == {n: (o.value, o.files) for n, o in got["process"].items()}
    assert got["ray"]["s1"].files == {"x1.txt": repr(got["ray"]["s1"].value).encode()}
    assert sum("bad FAILED (RuntimeError: unit bad broke)" in line for line in lines) == 2
    assert lines[0].startswith("3 job(s), about") and lines[-1].endswith("(3/3); about 0 s left")
