"""Run independent jobs, each in a fresh worker process: a local process pool (default) or Ray.

A :class:`Job` is a module-level function ``fn(workdir, *args)`` (importable by name where it
runs), its arguments and its input files. The worker makes an empty ``workdir``, writes the
job's input files into it, calls ``fn`` and sends back an :class:`Outcome`: the return value
(plain data), every file the job wrote into ``workdir`` (bytes) and the seconds it took, or the
error it raised. Nothing assumes a shared file system: the driver writes the returned files
where they belong. A job that raises (or whose worker dies) is an outcome with ``error`` set;
the other jobs go on.

Both executors run each job in a process of its own (``max_tasks_per_child=1``; Ray's
``max_calls=1``), so one job's imports, torch threads and global state never leak into the
next, and a result does not depend on the executor: the same job gives the same value under
both. With ``kind="ray"`` and no address, Ray starts a local cluster of ``workers`` CPUs (and
stops it afterwards); with an address (``--address`` or ``$RAY_ADDRESS``) it joins that cluster,
where every node needs this package installed at the same code version.

This module imports none of the project's packages (only :mod:`adaptcert.plumbing`).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing
import os
import pathlib
import socket
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Mapping, Sequence

from adaptcert.plumbing import UsageError, atomic_write, first_line, set_threads

KINDS = ("process", "ray")
RAY_INSTALL = "pip install -e '.[ray]'"


@dataclass(frozen=True)
class ExecutorSettings:
    """Where jobs run: ``kind`` "process" (local pool) or "ray"; ``workers`` parallel jobs (a
    local Ray cluster's CPUs; ignored when joining a cluster, which has its own); ``address`` of
    a Ray cluster (None: ``$RAY_ADDRESS``, else a local cluster); torch ``threads`` per job."""

    kind: str = "process"
    workers: int = 1
    address: str | None = None
    threads: int = 1


@dataclass(frozen=True)
class Job:
    """``fn(workdir, *args)`` with ``inputs`` ({relative path: bytes}) written into workdir first;
    ``expected`` seconds feed the time estimate."""

    name: str
    fn: Callable[..., Any]
    args: tuple = ()
    inputs: Mapping[str, bytes] = field(default_factory=dict)
    expected: float = 1.0


@dataclass
class Outcome:
    """What a job sent back: its value and written files, or the error it raised."""

    name: str
    value: Any = None
    files: dict[str, bytes] = field(default_factory=dict)
    error: str | None = None
    detail: str = ""  # the traceback's tail, for a log
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


# ---- the worker side ----------------------------------------------------------------------------
def execute(name: str, fn: Callable[..., Any], args: tuple, inputs: Mapping[str, bytes], threads: int) -> Outcome:
    """Run one job in a fresh temporary folder and return its outcome (never raises)."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="adaptcert-job-") as tmp:
        work = pathlib.Path(tmp)
        try:
            set_threads(threads)
            for rel, data in inputs.items():
                target = work / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(data)
            value = fn(work, *args)
            files = {str(p.relative_to(work)): p.read_bytes() for p in sorted(work.rglob("*"))
                     if p.is_file() and str(p.relative_to(work)) not in inputs}
            return Outcome(name, value, files, seconds=time.perf_counter() - t0)
        except Exception as err:  # a job's failure is data for the driver, not a crash
            return Outcome(name, error=f"{type(err).__name__}: {first_line(err)}",
                           detail="".join(traceback.format_exc().splitlines(keepends=True)[-12:]),
                           seconds=time.perf_counter() - t0)


def save_files(outcome: Outcome, folder: str | os.PathLike) -> list[pathlib.Path]:
    """Write an outcome's files under ``folder``, each atomically; returns their paths."""
    out = []
    for rel, data in outcome.files.items():
        target = pathlib.Path(folder) / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        out.append(atomic_write(target, lambda tmp, data=data: pathlib.Path(tmp).write_bytes(data)))
    return out


# ---- checks before any work ---------------------------------------------------------------------
def check(settings: ExecutorSettings) -> ExecutorSettings:
    """The settings, checked before any work starts (UsageError, one line): a known kind, at least
    one worker, Ray installed for ``kind="ray"``, a cluster address that answers. Returns them with
    ``address`` resolved from ``$RAY_ADDRESS``."""
    if settings.kind not in KINDS:
        raise UsageError(f"--executor must be one of {', '.join(KINDS)}; got {settings.kind!r}")
    if settings.workers < 1:
        raise UsageError(f"need at least one worker, got {settings.workers}")
    if settings.kind == "process":
        if settings.address:
            raise UsageError("--address needs --executor ray")
        return settings
    try:
        import ray  # noqa: F401
    except ImportError:
        raise UsageError(f"--executor ray needs Ray, which is not installed: {RAY_INSTALL}") from None
    address = settings.address or os.environ.get("RAY_ADDRESS") or None
    if address and address != "auto":
        _check_reachable(address)
    return dataclasses.replace(settings, address=address)


def _check_reachable(address: str, timeout: float = 3.0) -> None:
    """UsageError unless something listens at ``host:port`` (``ray://host:port`` too)."""
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UsageError(f"--address must be HOST:PORT (or ray://HOST:PORT, or auto); got {address!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as err:
        raise UsageError(f"cannot reach the Ray cluster at {address}: {err.strerror or err}") from None


# ---- the driver side ----------------------------------------------------------------------------
class Pool:
    """``submit(job)`` and ``next_done()`` over the chosen executor; use as a context manager."""

    def __init__(self, settings: ExecutorSettings):
        self.settings = check(settings)
        self._pending: dict[Any, Job] = {}
        self._started_ray = False

    def __enter__(self) -> "Pool":
        s = self.settings
        if s.kind == "process":
            self._pool = cf.ProcessPoolExecutor(max_workers=s.workers, mp_context=multiprocessing.get_context("spawn"),
                                                max_tasks_per_child=1)
        else:
            import ray

            if not ray.is_initialized():
                try:
                    if s.address:
                        ray.init(address=s.address, log_to_driver=False)
                    else:
                        ray.init(num_cpus=s.workers, include_dashboard=False, log_to_driver=False)
                except (ConnectionError, RuntimeError) as err:
                    raise UsageError(f"cannot start or join the Ray cluster: {first_line(err)}") from None
                self._started_ray = True
            self._remote = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(execute)
        return self

    def __exit__(self, *exc) -> None:
        if self.settings.kind == "process":
            self._pool.shutdown(wait=exc[0] is None, cancel_futures=True)
        elif self._started_ray:
            import ray

            ray.shutdown()

    def submit(self, job: Job) -> None:
        call = (job.name, job.fn, tuple(job.args), dict(job.inputs), self.settings.threads)
        if self.settings.kind == "process":
            handle = self._pool.submit(execute, *call)
        else:
            handle = self._remote.remote(*call)
        self._pending[handle] = job

    def __len__(self) -> int:
        return len(self._pending)

    def next_done(self) -> Outcome:
        """The next finished job's outcome (blocks); a dead worker gives an outcome with its error."""
        if self.settings.kind == "process":
            handle = next(cf.as_completed(self._pending))
            job = self._pending.pop(handle)
            try:
                return handle.result()
            except Exception as err:  # the worker process died (killed, out of memory)
                return Outcome(job.name, error=f"worker failed: {type(err).__name__}: {first_line(err)}")
        import ray

        (handle,), _ = ray.wait(list(self._pending), num_returns=1)
        job = self._pending.pop(handle)
        try:
            return ray.get(handle)
        except Exception as err:  # ray.exceptions.RayError: the worker died or could not run the job
            return Outcome(job.name, error=f"worker failed: {type(err).__name__}: {first_line(err)}")


class Estimate:
    """Progress lines with a time estimate: the jobs' expected seconds up front, then the wall time
    so far scaled by the expected work left over the expected work done."""

    def __init__(self, jobs: Sequence[Job], workers: int):
        self.total = len(jobs)
        self.left = {j.name: j.expected for j in jobs}
        self.workers = max(1, workers)
        self.done = 0
        self.expected_spent = 0.0
        self.t0 = time.perf_counter()

    def plan(self) -> str:
        return (f"{self.total} job(s), about {_duration(sum(self.left.values()) / min(self.workers, self.total or 1))} "
                f"with {self.workers} worker(s)")

    def finished(self, outcome: Outcome) -> str:
        self.done += 1
        self.expected_spent += self.left.pop(outcome.name, 0.0)
        elapsed = time.perf_counter() - self.t0
        # the pace so far (wall clock: process starts and a loaded machine included) times the expected work left
        left = elapsed * sum(self.left.values()) / self.expected_spent if self.expected_spent > 0 else 0.0
        what = "done" if outcome.ok else f"FAILED ({outcome.error})"
        return (f"[{_duration(elapsed)}] {outcome.name} {what} in {outcome.seconds:.1f} s "
                f"({self.done}/{self.total}); about {_duration(left)} left")


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def run(jobs: Sequence[Job], settings: ExecutorSettings, log: Callable[[str], None] = lambda _m: None) -> Iterator[Outcome]:
    """Every job's outcome, in the order they finish; ``log`` gets the plan and a progress line each."""
    est = Estimate(jobs, settings.workers)
    log(est.plan())
    if not jobs:
        return
    with Pool(settings) as pool:
        for job in jobs:
            pool.submit(job)
        while len(pool):
            outcome = pool.next_done()
            log(est.finished(outcome))
            yield outcome


def add_executor_arguments(p) -> None:
    """``--executor`` and ``--address`` (the worker count is ``--jobs``)."""
    p.add_argument("--executor", choices=KINDS, default="process",
                   help=f"where the jobs run: a local process pool (default) or Ray ({RAY_INSTALL})")
    p.add_argument("--address", metavar="HOST:PORT",
                   help="Ray cluster to join (default $RAY_ADDRESS, else a local cluster of --jobs CPUs)")
