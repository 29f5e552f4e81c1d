"""Interrupted runs resume to the same result; the same seed gives the same certificate."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from train.checkpoint import load
from tests.helpers import CI_CKPT, ROOT

#: whole training runs and certifications in subprocesses (15-35 s each)
pytestmark = pytest.mark.slow

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
RUN = [sys.executable, "-m", "train.run", "--quick", "--no-progress", "--seed", "5",
       "--set", "reptile.meta_iterations=12", "--set", "save_every=1"]


def test_kill_9_midway_then_resume_matches_the_uninterrupted_run(tmp_path):
    full = tmp_path / "full" / "meta.pt"
    full.parent.mkdir()
    r = subprocess.run([*RUN, "--out", str(full)], capture_output=True, text=True, env=ENV, timeout=300)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "killed" / "meta.pt"
    out.parent.mkdir()
    resume = out.with_name("meta.pt.resume")
    proc = subprocess.Popen([*RUN, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    deadline = time.monotonic() + 240
    while not resume.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert resume.exists() and not out.exists(), "a killed run leaves its resume file and no checkpoint"
    # a temporary file as a kill during a write would leave it: the resumed run removes it
    (out.parent / ".meta.pt.resume.abc123.tmp").write_bytes(b"half")
    r = subprocess.run([*RUN, "--out", str(out), "--resume"], capture_output=True, text=True, env=ENV, timeout=300)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stderr.splitlines() if ln.startswith("resuming from"))
    done = int(line.rsplit(" ", 1)[1])
    assert 1 <= done < 12, line
    a, b = load(full), load(out)
    for net in ("V", "D", "pi"):
        for (name, x), y in zip(getattr(a, net).state_dict().items(), getattr(b, net).state_dict().values()):
            torch.testing.assert_close(x, y, rtol=0, atol=0, msg=f"{net}.{name}")
    assert sorted(p.name for p in out.parent.iterdir()) == ["meta.pt", "meta.pt.json"]


def test_same_seed_same_certificate(tmp_path):
    """Certificates with box budgets only (no wall-clock limits) are reproducible to the bit."""
    ckpt = CI_CKPT
    docs = []
    for k in range(2):
        out = tmp_path / f"c{k}.json"
        r = subprocess.run([sys.executable, "-m", "certify.run", "--ckpt", str(ckpt), "--out", str(out), "--quick",
                            "--no-time-limits", "--no-progress", "--seed", "3"], capture_output=True, text=True, env=ENV,
                           cwd=ROOT, timeout=300)
        assert r.returncode == 0, r.stderr
        docs.append(json.loads(out.read_text()))
    for d in docs:
        for key in ("created", "wall_time"):
            d["identity"].pop(key)
        d.pop("details")  # per-step wall times
    assert docs[0] == docs[1]
