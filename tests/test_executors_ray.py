"""adaptcert.executors on a real local Ray cluster (2 CPUs, started once for the module): the same
results as the process pool for the same seeds, and a job that raises is reported while the
others finish. Skipped where the extra is not installed (``pip install -e '.[ray]'``; CI installs it)."""

import json
import pathlib
import sys

import pytest

ray = pytest.importorskip("ray")

from adaptcert import executors  # noqa: E402
from certify import sweep  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
CKPT = ROOT / "configs" / "ci" / "pendulum_adapted.pt"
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
    """A seeded job: a draw of its own generator, and a file written beside it."""
    import torch

    g = torch.Generator().manual_seed(seed)
    x = torch.randn(4, generator=g, dtype=torch.float64)
    (workdir / f"x{seed}.txt").write_text(repr(x.tolist()))
    return x.tolist()


def raises(workdir: pathlib.Path, what: str):
    raise RuntimeError(what)


def _strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "seconds"}


def _cert(path: pathlib.Path) -> dict:
    doc = json.loads(path.read_text())
    for key in ("wall_time", "created"):
        doc["identity"].pop(key)
    doc["identity"]["checkpoint"]["sweep"].pop("adapt_seconds")
    doc["details"] = {k: {kk: vv for kk, vv in v.items() if "time" not in kk} if isinstance(v, dict) else v
                      for k, v in doc["details"].items()}
    return doc


def test_a_sweep_on_ray_equals_the_process_pool(cluster, tmp_path):
    argv = ["--ckpt", str(CKPT), "--grid", "m=2.5:3:2", "--adapt", "1", "--quick", "--no-time-limits", "--no-margins",
            "--no-progress", "--jobs", "2"]
    assert sweep.main([*argv, "--out", str(tmp_path / "pool")]) == 0
    assert sweep.main([*argv, "--executor", "ray", "--out", str(tmp_path / "ray")]) == 0
    assert ray.is_initialized()  # the sweep joined the module's cluster and left it running
    pool, on_ray = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("pool", "ray"))
    assert on_ray["executor"]["kind"] == "ray" and len(on_ray["rows"]) == 2
    assert [_strip(r) for r in on_ray["rows"]] == [_strip(r) for r in pool["rows"]]
    for r in pool["rows"]:
        assert _cert(tmp_path / "ray" / r["certificate"]) == _cert(tmp_path / "pool" / r["certificate"])
        name = r["certificate"].replace(".cert.json", ".pt")  # the adapted checkpoint came back too
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "pool" / name).read_bytes()


def test_seeded_jobs_give_the_same_values_and_files_on_both(cluster):
    jobs = [executors.Job(f"s{s}", seeded, (s,)) for s in (0, 1, 2)]
    got = {kind.kind: {o.name: (o.value, o.files) for o in executors.run(jobs, kind)} for kind in (POOL, RAY)}
    assert got["ray"] == got["process"] and set(got["ray"]) == {"s0", "s1", "s2"}
    assert got["ray"]["s1"][1] == {"x1.txt": repr(got["ray"]["s1"][0]).encode()}


def test_a_job_that_raises_is_reported_and_the_others_finish(cluster):
    jobs = [executors.Job("a", seeded, (0,)), executors.Job("bad", raises, ("unit bad broke",)), executors.Job("b", seeded, (1,))]
    lines: list[str] = []
    outs = {o.name: o for o in executors.run(jobs, RAY, lines.append)}
    assert set(outs) == {"a", "bad", "b"} and outs["a"].ok and outs["b"].ok
    assert outs["bad"].error == "RuntimeError: unit bad broke" and "raise RuntimeError(what)" in outs["bad"].detail
    assert any("bad FAILED (RuntimeError: unit bad broke)" in line for line in lines)
    assert lines[0].startswith("3 job(s), about") and lines[-1].endswith("(3/3); about 0 s left")
