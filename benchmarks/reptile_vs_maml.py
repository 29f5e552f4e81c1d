"""Peak memory and time of one meta-gradient: Reptile (first order) vs MAML (second order) vs K.

Each (method, K) runs in a fresh subprocess (``train.cost``); peak memory is the growth of the
process's peak resident set (ru_maxrss) during the meta-gradient, after the networks and data are
set up. Prints one JSON line per (method, K) and one per K with the MAML / Reptile ratios.

  python benchmarks/reptile_vs_maml.py [--system pendulum] [--K 1 2 5 10] [--samples 2000]
"""

from __future__ import annotations

import json

from train.cost import compare
from adaptcert.plumbing import Parser


def main() -> None:
    p = Parser(description=__doc__.split("\n")[0])
    p.add_argument("--system", default="pendulum")
    p.add_argument("--K", type=int, nargs="+", default=[1, 2, 5, 10])
    p.add_argument("--samples", type=int, default=2000)
    args = p.parse_args()
    for K in args.K:
        row = compare(K, args.system, args.samples)
        for r in (row["reptile"], row["maml"]):
            print(json.dumps({"figure": "meta_gradient_cost", "system": args.system, "samples": args.samples, **r}))
        print(json.dumps({"figure": "maml_over_reptile", "system": args.system, "K": K,
                          "memory_ratio": row["memory_ratio"], "time_ratio": row["time_ratio"]}))


if __name__ == "__main__":
    main()
