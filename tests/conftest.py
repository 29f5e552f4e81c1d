import os

import pytest
import torch

import systems
from tests.helpers import SYSTEM_NAMES

# The networks and batches in tests are small: one thread is as fast and avoids oversubscribing
# the 2-core machines (subprocesses started by tests inherit this through the environment).
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def keep_threads():
    """Restore torch's thread count after a test that runs a command in-process (--threads)."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(params=SYSTEM_NAMES)
def system(request):
    return systems.get(request.param)
