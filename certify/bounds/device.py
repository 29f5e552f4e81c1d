"""The device the branch-and-bound proofs run on: ``--device cpu | cuda | auto``.

With a CUDA device the searches of :mod:`certify.search.bab` (the decrease over x-boxes, the face
conditions by boxes, the rho0 inclusion) run on a copy of the closed loop whose V, pi, xi, box and
input bounds live on that device (:func:`loop_on`), inside :func:`placed`, which makes it the default
device of every tensor the bound code creates without naming one. Their results (boxes, trees,
counterexamples) come back to the CPU, and everything else (LMI, core, shell, IPOPT, volumes, the
certificate) stays on the CPU. Nothing requires a GPU: :func:`resolve_device` refuses "cuda" where
torch has no CUDA device (a ValueError the CLI reports in one line, exit 2).

Why the bounds stay sound on a CUDA device (the rounding argument of :mod:`certify.bounds.intervals`):
float64 ``+ - * /`` and ``sqrt`` are IEEE 754 round-to-nearest on NVIDIA GPUs as on the CPU, and
``torch.nextafter`` is exact, so the one-ulp outward moves enclose each result; float64 has no
flush-to-zero on CUDA (``-ftz`` concerns float32 only), so subnormals behave as assumed; the CUDA
math library's float64 ``sin cos tan tanh exp log1p`` are within 2 ulps (CUDA Math API, maximum
ulp errors), far inside the 2**-44 relative widening; sums and matrix products (cuBLAS, tree
reductions, split-K) add in some order, which the order-free bound gamma_n of intervals.py covers,
with or without fused multiply-adds; TF32 and reduced-precision reductions apply to float32/16, not
float64. What is proven on the device is re-evaluated nowhere else: the arguments above are the
whole case, and they are assumptions about the GPU's arithmetic, as libm's accuracy is on the CPU.
"""

from __future__ import annotations

import contextlib
import copy
from typing import Iterator

import torch

from certify.bounds.closedloop import ClosedLoop
from certify.bounds.intervals import Interval

DEVICES = ("cpu", "cuda", "auto")


def resolve_device(name: str) -> str:
    """"cpu" or "cuda" (the one "auto" picks); ValueError for "cuda" without a CUDA device."""
    if name not in DEVICES:
        raise ValueError(f"--device must be one of {', '.join(DEVICES)}; got {name!r}")
    available = torch.cuda.is_available()
    if name == "auto":
        return "cuda" if available else "cpu"
    if name == "cuda" and not available:
        raise ValueError("--device cuda: no CUDA device is available to torch on this machine "
                         f"(torch {torch.__version__}); use --device cpu or auto")
    return name


def on_cpu(device: str | torch.device) -> bool:
    return torch.device(device).type == "cpu"


@contextlib.contextmanager
def placed(device: str | torch.device) -> Iterator[None]:
    """Within the block, tensors created without a device go to ``device`` (nothing on the CPU)."""
    if on_cpu(device):
        yield
        return
    with torch.device(device):
        yield


def interval_to(iv: Interval, device: str | torch.device) -> Interval:
    return Interval(iv.lo.to(device), iv.hi.to(device))


def loop_on(cl: ClosedLoop, device: str | torch.device) -> ClosedLoop:
    """``cl`` itself on the CPU; else a copy whose V, pi, xi, box and input bounds live on ``device``
    (the copy is traced anew on the device)."""
    if on_cpu(device) and cl.box.lo.device.type == "cpu":
        return cl
    return copy_loop(cl, device)


def copy_loop(cl: ClosedLoop, device: str | torch.device) -> ClosedLoop:
    """A copy of ``cl`` with V, pi, xi, box and input bounds on ``device``, traced anew there."""
    xi = interval_to(cl.xi, device) if isinstance(cl.xi, Interval) else cl.xi.to(device)
    with placed(device):
        V = None if cl.V_module is None else copy.deepcopy(cl.V_module).to(device)
        pi = copy.deepcopy(cl.pi_module).to(device)
        return ClosedLoop(cl.system, V, pi, xi, cl.time, cl.dt, interval_to(cl.box, device),
                          (cl.u_low.to(device), cl.u_high.to(device)))
