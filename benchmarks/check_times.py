"""Checking time beside proving time, and float64 beside float32-as-deployed, for the pendulum.

Certifies the CI checkpoint (configs/ci/pendulum_adapted.pt, no time limits: deterministic) in
continuous time three ways: the default (rho0 from the proven core, whose boxes the checker
re-proves), ``--no-core`` (pi in real arithmetic) and ``--deploy-dtype float32`` (pi as deployed),
and in discrete time (the Euler step: the discrete core and the decrease with x+ in the box), all
without Proposition 2, and once with it (``--margins-scale 0.5``, its four verified sups re-proven
by the checker); then replays each with ``certify.check``; ``--larger`` also re-certifies the car,
UAV and PVTOL LQR checkpoints of results/certificates (default settings, minutes each);
``--recorded`` only re-checks their stored certificates (prove time: the certificate's recorded
wall time, measured when it was made) and measures the checker's cost per leaf in their 6, 7 and 12
dimensions (its decrease rule on 4096 random boxes, and a tree's bytes per leaf). One JSON line per certificate: prove and check wall
seconds, the load average (1 min) when checked, the proof file's size, the number of tree leaves
and core boxes checked, the checker's verdict, rho, rho0, the LMI and core levels and ultimate
levels, the float32 error bound of pi, what was not re-checked.

  python benchmarks/check_times.py [--quick] [--larger | --recorded] [--out-dir DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import pathlib
import tempfile
import time

from adaptcert.plumbing import set_threads
from certify import check, run
from certify.certificate.document import Name, load_certificate

ROOT = pathlib.Path(__file__).resolve().parent.parent
CKPT = ROOT / "configs" / "ci" / "pendulum_adapted.pt"
VARIANTS = {"float64, core": ["--no-margins"], "float64, no core": ["--no-margins", "--no-core"],
            "float32 as deployed": ["--no-margins", "--deploy-dtype", "float32"],
            "discrete, core": ["--no-margins", "--time", "discrete"], "float64, core, Proposition 2": ["--margins-scale", "0.5"]}
CERTS = ROOT / "results" / "certificates"
LARGER = {"car LQR": ["--ckpt", str(CERTS / "car_lqr.pt"), "--system", "car", "--no-margins"],
          "UAV LQR": ["--ckpt", str(CERTS / "uav_lqr.pt"), "--system", "uav", "--no-margins"],
          "PVTOL LQR": ["--ckpt", str(CERTS / "pvtol_lqr.pt"), "--system", "pvtol", "--no-margins"]}
RECORDED = {"car LQR": CERTS / "car_lqr.cert.json", "UAV LQR": CERTS / "uav_lqr.cert.json",
            "PVTOL LQR": CERTS / "pvtol_lqr.cert.json"}


def one(name: str, extra: list[str], out: pathlib.Path, quick: bool) -> dict:
    base = ["--ckpt", str(CKPT), "--no-time-limits"] if "--ckpt" not in extra else []
    args = [*base, "--out", str(out), "--no-progress", *extra]
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        assert run.main(args + (["--quick"] if quick else [])) == 0
    return checked(name, out, time.perf_counter() - t0)


def _leaves(claims: dict) -> int:
    """The tree leaves of every stored partition (rho0, faces, decrease, the clipped core's faces, the sups)."""
    parts = [claims.get("inner") or {}, claims.get("decrease") or {}, *claims.get("faces", [])]
    parts += ((claims.get("core") or {}).get("faces") or {}).get("faces", [])
    parts += list(((claims.get("margins") or {}).get("sups") or {}).values())
    return sum(c.get("n_leaves", 0) for c in parts)


def checked(name: str, out: pathlib.Path, prove: float) -> dict:
    """Replay the certificate ``out`` with certify.check: one JSON record beside its prove time."""
    t0 = time.perf_counter()
    rep = check.check(out)
    check_s = time.perf_counter() - t0
    cert = load_certificate(out)
    proof = cert.details.get("proof") or {}
    claims = proof.get("claims") or {}
    core = claims.get("core") or {}
    return {"figure": "certificate: prove vs check", "variant": name, "time": cert.identity.get("time"),
            "n_x": len(cert.identity["box"][0]), "proof_bytes": (out.parent / proof["file"]).stat().st_size if proof else None,
            "core_boxes": core.get("n_boxes"), "core_clipped": core.get("clipped"),
            "core_c": cert.value(Name.CORE_C), "core_ultimate_c": cert.value(Name.CORE_ULTIMATE), "prove_s": round(prove, 2),
            "check_s": round(check_s, 3), "check_fraction": round(check_s / prove, 4), "leaves": _leaves(claims),
            "load_1min": round(os.getloadavg()[0], 2),
            "verdict": rep.status, "rho": cert.value(Name.RHO), "rho0": cert.value(Name.RHO0),
            "lmi_c": cert.value(Name.LMI_C), "lmi_ultimate_c": cert.value(Name.LMI_ULTIMATE),
            "pi_arithmetic": cert.identity.get("arithmetic", {}).get("pi"),
            "u_error": cert.identity.get("arithmetic", {}).get("u_error"), "not_rechecked": rep.unchecked}


def per_leaf(name: str, path: pathlib.Path, n_leaves: int = 4096, seed: int = 0) -> dict:
    """The checker's cost per leaf in n dimensions: its decrease rule (continuous time, V's mean-value
    form) on ``n_leaves`` random boxes of 1% of the certificate's box, and what a tree of that many
    leaves costs in the proof file (one uint8 per node, compressed)."""
    import numpy as np

    cert = load_certificate(path)
    loop = check.load_loop(cert, path, None)
    lo, hi = (np.asarray(b, dtype=np.float64) for b in cert.identity["box"])
    rng = np.random.default_rng(seed)
    w = 0.01 * (hi - lo)
    blo = lo + (hi - lo - w) * rng.random((n_leaves, lo.size))
    judge = check._decrease_judge(loop, 1.0, 0.0, 0.0, lo, hi)
    t0 = time.perf_counter()
    for s in range(0, n_leaves, 2048):
        judge(check.Iv(blo[s:s + 2048], blo[s:s + 2048] + w), np.full(min(2048, n_leaves - s), check.PROVEN))
    dt = time.perf_counter() - t0
    splits = rng.integers(0, lo.size, n_leaves - 1).astype(np.uint8)  # random split dimensions, in random order
    codes = rng.permutation(np.concatenate([splits, np.full(n_leaves, check.LEAF_BASE + check.PROVEN, dtype=np.uint8)]))
    buf = io.BytesIO()
    np.savez_compressed(buf, tree=codes)  # (harder to compress than a real tree, whose levels repeat)
    return {"figure": "checker cost per leaf", "variant": name, "n_x": int(lo.size), "leaves": n_leaves,
            "check_s_per_1000_leaves": round(1000 * dt / n_leaves, 4), "tree_bytes_per_leaf": round(buf.getbuffer().nbytes / n_leaves, 3),
            "load_1min": round(os.getloadavg()[0], 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="certify.run --quick")
    p.add_argument("--larger", action="store_true", help="also re-certify the car, UAV and PVTOL LQR checkpoints")
    p.add_argument("--recorded", action="store_true", help="only re-check the stored car, UAV and PVTOL LQR certificates")
    p.add_argument("--out-dir", help="keep the certificates here (default: a temporary folder)")
    a = p.parse_args()
    set_threads(1)
    if a.recorded:
        for name, path in RECORDED.items():
            print(json.dumps(checked(name, path, float(load_certificate(path).identity["wall_time"]))), flush=True)
        for name, path in RECORDED.items():
            print(json.dumps(per_leaf(name, path)), flush=True)
        return
    with tempfile.TemporaryDirectory() as tmp:
        d = pathlib.Path(a.out_dir or tmp)
        d.mkdir(parents=True, exist_ok=True)
        for i, (name, extra) in enumerate({**VARIANTS, **(LARGER if a.larger else {})}.items()):
            print(json.dumps(one(name, extra, d / f"cert{i}.json", a.quick)), flush=True)


if __name__ == "__main__":
    main()
