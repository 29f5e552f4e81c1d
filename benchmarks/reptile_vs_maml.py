"""Peak memory and time of one meta-gradient: Reptile (first order) vs MAML (second order) vs K.

Each (method, K) runs in a fresh subprocess; peak memory is the growth of the process's peak
resident set (ru_maxrss) during the meta-gradient, after the networks and data are set up.
Prints one JSON line per (method, K) and one per K with the MAML / Reptile ratios.

  python benchmarks/reptile_vs_maml.py [--system pendulum] [--K 1 2 5 10] [--samples 2000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time, torch
torch.set_num_threads(1)
import systems
from train import maml
from train.dlearning import Family
from train.settings import TrainSettings
method, K, name, samples = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
st = TrainSettings(system=name); st.dlearning.samples = samples
fam = Family(systems.get(name), st.nets, seed=0)
theta = fam.initial_theta()
xi = fam.system.params.nominal
def run():
    gen = torch.Generator().manual_seed(0)
    if method == "reptile":
        return maml.reptile_direction(fam, theta, xi, st.dlearning, K, 1e-3, gen)
    return maml.maml_gradient(fam, theta, xi, st.dlearning, K, 1e-3, gen)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter(); run(); dt = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"method": method, "K": K, "seconds": dt, "peak_mib": (peak - base) / 1024}))
"""


def measure(method: str, K: int, system: str, samples: int) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, method, str(K), system, str(samples)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--system", default="pendulum")
    p.add_argument("--K", type=int, nargs="+", default=[1, 2, 5, 10])
    p.add_argument("--samples", type=int, default=2000)
    args = p.parse_args()
    for K in args.K:
        r = measure("reptile", K, args.system, args.samples)
        m = measure("maml", K, args.system, args.samples)
        for row in (r, m):
            print(json.dumps({"figure": "meta_gradient_cost", "system": args.system, "samples": args.samples, **row}))
        print(json.dumps({"figure": "maml_over_reptile", "system": args.system, "K": K,
                          "memory_ratio": m["peak_mib"] / max(r["peak_mib"], 1e-3), "time_ratio": m["seconds"] / r["seconds"]}))


if __name__ == "__main__":
    main()
