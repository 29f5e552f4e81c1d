"""--device (certify.bounds.device): the plumbing, checked on the CPU (CUDA is never required).

- every tensor certify.search.bab creates names its device (or is made *_like / by an op on its inputs),
  so a search follows the device of its domain;
- the device path of certify.search.roa (the searches on a copy of the closed loop) proves exactly what
  the CPU path proves, with results on the CPU;
- ``--device cuda`` without CUDA is a one-line error, exit 2.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
import scipy.linalg as sla
import torch
from torch.overrides import TorchFunctionMode

import systems
from certify import BaBSettings, Decrease, branch_and_bound, run
from certify.search import roa
from certify.bounds.closedloop import ClosedLoop
from certify.bounds.device import copy_loop, loop_on, resolve_device
from certify.search.progress import BoxBudget, Meter, metered
from certify.search.roa import RoASettings
from train import lqr as lqr_design
from tests.helpers.loops import task_checkpoint

D64 = torch.float64
#: torch's thread count restored after each test (run.main sets one thread)
pytestmark = pytest.mark.usefixtures("keep_threads")
FACTORIES = {torch.zeros, torch.ones, torch.full, torch.empty, torch.arange, torch.rand, torch.randn, torch.randint,
             torch.randperm, torch.tensor, torch.as_tensor, torch.linspace, torch.eye}


class FactoryWatch(TorchFunctionMode):
    """Records tensor factory calls made from the given source files without a ``device``."""

    def __init__(self, files):
        super().__init__()
        self.files, self.calls, self.unplaced = files, 0, []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES:
            frame = sys._getframe(1)
            if frame.f_code.co_filename.endswith(self.files):
                self.calls += 1
                if "device" not in kwargs:
                    self.unplaced.append(f"{frame.f_code.co_filename}:{frame.f_lineno} {func.__name__}")
        return func(*args, **kwargs)


@pytest.fixture(scope="module")
def lqr_loop():
    s = systems.get("pendulum")
    xi = s.params.nominal
    pi, V = lqr_design.controller(s, xi, design_xi=xi)
    A, B = s.linearize(xi)
    P = sla.solve_continuous_are(A, B, np.eye(2), np.eye(1))
    return ClosedLoop(s, V, pi, xi), P


@pytest.mark.parametrize("claim", ["true", "false"])
def test_every_tensor_the_search_creates_names_its_device(lqr_loop, claim):
    """A verified search (with its recorded tree and a box budget) and a falsified one."""
    cl, P = lqr_loop
    half = torch.as_tensor(np.sqrt(np.diag(np.linalg.inv(P))), dtype=D64)
    rho = 0.5 if claim == "true" else 1e4
    dom = (-half, half) if claim == "true" else (-30 * half, 30 * half)
    prop = Decrease(cl, domain=dom)
    settings = BaBSettings(time_limit=math.inf, batch_size=128, n_samples=64, attack_boxes=8, attack_steps=2)
    watch = FactoryWatch(("certify/search/bab.py", "certify/search/progress.py"))
    with metered(Meter(BoxBudget(boxes=100_000))), watch:
        r = branch_and_bound(prop, rho, 0.01, settings, record=True)
    assert r.status == ("verified" if claim == "true" else "falsified")
    assert watch.calls > 0 and watch.unplaced == [], watch.unplaced
    for t in (r.counterexample, None if r.tree is None else r.tree[0], None if r.proven is None else r.proven.lo):
        assert t is None or t.device.type == "cpu"


def test_watch_catches_an_unplaced_factory():
    """The watch itself: a factory call without a device, from a watched file, is reported."""
    watch = FactoryWatch(("tests/bounds/test_device.py",))
    with watch:
        torch.zeros(3)
        torch.zeros(3, device="cpu")
    assert watch.calls == 2 and len(watch.unplaced) == 1


@pytest.mark.slow
def test_device_path_proves_what_the_cpu_path_proves(lqr_loop, monkeypatch):
    """region_of_attraction with its searches on a copy of the loop (as on a device) gives the same
    levels, proofs and witnesses as on the loop itself."""
    cl, _ = lqr_loop
    settings = RoASettings(n_samples=1024, n_starts=2, face_samples=64, max_bisections=3, volume_samples=2000,
                           sim_samples=20, surface_samples=256, time_budget=math.inf, core=None,
                           bab=BaBSettings(time_limit=math.inf, batch_size=1024, n_samples=512))
    plain = roa.region_of_attraction(cl, settings)
    copies = []

    def device_loop(loop, s):
        copies.append(copy_loop(loop, "cpu"))
        return copies[-1]

    monkeypatch.setattr(roa, "device_loop", device_loop)
    moved = roa.region_of_attraction(cl, settings)
    assert copies and copies[0] is not cl and copies[0].V_module is not cl.V_module
    assert plain.status == moved.status == "verified"
    assert moved.rho == plain.rho and moved.rho0 == plain.rho0 and moved.bisection and \
        [e["decrease"] for e in moved.bisection] == [e["decrease"] for e in plain.bisection]
    assert moved.decrease.n_boxes == plain.decrease.n_boxes
    assert moved.decrease.tree is None or all(np.array_equal(a, b) for a, b in zip(moved.decrease.tree, plain.decrease.tree))


def test_loop_on_cpu_is_the_loop_itself(lqr_loop):
    cl, _ = lqr_loop
    assert loop_on(cl, "cpu") is cl
    c = copy_loop(cl, "cpu")
    x = torch.tensor([[0.3, -0.2]], dtype=D64)
    assert torch.equal(c.f64(x), cl.f64(x)) and torch.equal(c.V64(x), cl.V64(x))


def test_resolve_device():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="one of"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return task_checkpoint(tmp_path_factory.mktemp("ckpt"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("device, message", [("cuda", "no CUDA device"), ("gpu", "--device must be one of")])
def test_device_without_cuda_exits_2_with_one_line(ckpt, tmp_path, capsys, device, message):
    out = tmp_path / "c.json"
    code = run.main(["--ckpt", str(ckpt), "--out", str(out), "--quick", "--no-margins", "--quiet", "--device", device])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert "Traceback" not in err and not out.exists()


@pytest.mark.slow
def test_device_auto_certifies_and_records_the_device(ckpt, tmp_path):
    out = tmp_path / "c.json"
    assert run.main(["--ckpt", str(ckpt), "--out", str(out), "--quick", "--no-margins", "--quiet", "--no-time-limits",
                     "--device", "auto"]) == 0
    doc = json.loads(out.read_text())
    assert doc["identity"]["settings"]["roa"]["device"] == resolve_device("auto")
    assert doc["figures"]["roa.rho"]["evidence"] == "verified"
