"""Peak memory and time of one meta-gradient: Reptile (first order) vs MAML (second order) vs K.

Each (method, K) runs in a fresh subprocess; peak memory is the growth of the process's peak
resident set (ru_maxrss) during the meta-gradient, after the networks and data are set up.
``measure(method, K, system, samples)`` gives one such figure, ``compare(K, system, samples)``
both methods and their MAML / Reptile ratios (the paper's cost unit and
``benchmarks/reptile_vs_maml.py`` use these).
"""

from __future__ import annotations

import json
import subprocess
import sys

#: the subprocess: a fresh interpreter that measures one (method, K) and prints it as JSON
CHILD = "import json, sys; from train.cost import measure_here; print(json.dumps(measure_here(sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4]))))"


def measure_here(method: str, K: int, system: str, samples: int) -> dict:
    """Time and peak-memory growth of one meta-gradient in this process (one torch thread)."""
    import resource
    import time

    import torch

    torch.set_num_threads(1)
    import systems
    from train import maml
    from train.dlearning import Family
    from train.settings import TrainSettings

    st = TrainSettings(system=system)
    st.dlearning.samples = samples
    fam = Family(systems.get(system), st.nets, seed=0)
    theta = fam.initial_theta()
    xi = fam.system.params.nominal

    def run():
        gen = torch.Generator().manual_seed(0)
        if method == "reptile":
            return maml.reptile_direction(fam, theta, xi, st.dlearning, K, 1e-3, gen)
        return maml.maml_gradient(fam, theta, xi, st.dlearning, K, 1e-3, gen)

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    run()
    dt = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"method": method, "K": K, "seconds": dt, "peak_mib": (peak - base) / 1024}


def measure(method: str, K: int, system: str, samples: int) -> dict:
    """``measure_here`` in a fresh subprocess, so that its peak memory is its own."""
    out = subprocess.run([sys.executable, "-c", CHILD, method, str(K), system, str(samples)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare(K: int, system: str, samples: int) -> dict:
    """Reptile and MAML at one K, with the MAML / Reptile memory and time ratios."""
    r, m = measure("reptile", K, system, samples), measure("maml", K, system, samples)
    return {"K": K, "reptile": r, "maml": m, "memory_ratio": m["peak_mib"] / max(r["peak_mib"], 1e-3),
            "time_ratio": m["seconds"] / r["seconds"]}
