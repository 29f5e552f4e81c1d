import os

import pytest
import torch

import systems

# The networks and batches in tests are small: one thread is as fast and avoids oversubscribing
# the 2-core machines (subprocesses started by tests inherit this through the environment).
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")

SYSTEM_NAMES = ("pendulum", "car", "uav", "pvtol")


@pytest.fixture
def keep_threads():
    """Restore torch's thread count after a test that runs a command in-process (--threads)."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(params=SYSTEM_NAMES)
def system(request):
    return systems.get(request.param)


def random_states(s, n, gen, scale=1.0):
    """n states uniform in the (scaled) state box, float64."""
    lo, hi = s.box
    return scale * (lo + (hi - lo) * torch.rand(n, s.n_x, generator=gen, dtype=torch.float64))


def random_inputs(s, n, gen):
    """n inputs uniform within the input bounds, float64."""
    return s.u_low + (s.u_high - s.u_low) * torch.rand(n, s.n_u, generator=gen, dtype=torch.float64)
