"""Checking time beside proving time, and float64 beside float32-as-deployed, for the pendulum.

Certifies the CI checkpoint (configs/ci/pendulum_adapted.pt, continuous time, no Proposition 2,
no time limits: deterministic) three ways: the default (rho0 from the proven core, whose boxes the
checker re-proves), ``--no-core`` (pi in real arithmetic) and ``--deploy-dtype float32`` (pi as
deployed), then replays each with ``certify.check``; ``--larger`` also the car and UAV LQR
checkpoints of docs/results/certificates (default settings, a few minutes each). One JSON line per
certificate: prove and check wall seconds, the number of leaves and core boxes checked, the
checker's verdict, rho, rho0, the LMI and core levels and ultimate levels, the float32 error bound of pi.

  python benchmarks/check_times.py [--quick] [--larger] [--out-dir DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import pathlib
import tempfile
import time

from adaptcert.plumbing import set_threads
from certify import check, run
from certify.certificate import Name, load_certificate

ROOT = pathlib.Path(__file__).resolve().parent.parent
CKPT = ROOT / "configs" / "ci" / "pendulum_adapted.pt"
VARIANTS = {"float64, core": [], "float64, no core": ["--no-core"], "float32 as deployed": ["--deploy-dtype", "float32"]}
CERTS = ROOT / "docs" / "results" / "certificates"
LARGER = {"car LQR": ["--ckpt", str(CERTS / "car_lqr.pt"), "--system", "car"],
          "UAV LQR": ["--ckpt", str(CERTS / "uav_lqr.pt"), "--system", "uav"]}


def one(name: str, extra: list[str], out: pathlib.Path, quick: bool) -> dict:
    base = ["--ckpt", str(CKPT), "--no-time-limits"] if "--ckpt" not in extra else []
    args = [*base, "--out", str(out), "--no-margins", "--no-progress", *extra]
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        assert run.main(args + (["--quick"] if quick else [])) == 0
    prove = time.perf_counter() - t0
    t0 = time.perf_counter()
    rep = check.check(out)
    checked = time.perf_counter() - t0
    cert = load_certificate(out)
    proof = cert.details.get("proof") or {}
    claims = proof.get("claims") or {}
    n_leaves = sum(c.get("n_leaves", 0) for c in [claims.get("inner") or {}, claims.get("decrease") or {}, *claims.get("faces", [])])
    core = claims.get("core") or {}
    return {"figure": "certificate: prove vs check", "variant": name, "core_boxes": core.get("n_boxes"),
            "core_c": cert.value(Name.CORE_C), "core_ultimate_c": cert.value(Name.CORE_ULTIMATE), "prove_s": round(prove, 2),
            "check_s": round(checked, 3), "check_fraction": round(checked / prove, 4), "leaves": n_leaves,
            "verdict": rep.status, "rho": cert.value(Name.RHO), "rho0": cert.value(Name.RHO0),
            "lmi_c": cert.value(Name.LMI_C), "lmi_ultimate_c": cert.value(Name.LMI_ULTIMATE),
            "pi_arithmetic": cert.identity.get("arithmetic", {}).get("pi"),
            "u_error": cert.identity.get("arithmetic", {}).get("u_error"), "not_rechecked": rep.unchecked}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="certify.run --quick")
    p.add_argument("--larger", action="store_true", help="also the car and UAV LQR certificates")
    p.add_argument("--out-dir", help="keep the certificates here (default: a temporary folder)")
    a = p.parse_args()
    set_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        d = pathlib.Path(a.out_dir or tmp)
        d.mkdir(parents=True, exist_ok=True)
        for i, (name, extra) in enumerate({**VARIANTS, **(LARGER if a.larger else {})}.items()):
            print(json.dumps(one(name, extra, d / f"cert{i}.json", a.quick)), flush=True)


if __name__ == "__main__":
    main()
