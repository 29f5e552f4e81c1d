"""Certificate of the PVTOL's nominal LQR (default settings of certify.run), one JSON line per time setting.

Builds the LQR checkpoint as ``python -m train.run --system pvtol --method lqr`` does and certifies
it with ``certify.run``'s default settings, in continuous and in discrete time. Each line holds
rho, rho0 and where rho0 came from (the LMI, V's own ellipsoid or the proven core, read from the
progress lines), the upper limit, the sampled level, the certified volume fraction and the wall time.

``--exact-trim`` adds a line per time setting for the same gains with float64 buffers: the
checkpoint's ``LinearPolicy`` (``train/nets.py``) stores the trim m g / 2 = 19.6 N in float32,
which moves the closed loop's equilibrium off x = 0 by |f_cl(0)| = 1.9e-7, more than the LMI's
ellipsoid can absorb, so the checkpoint's certificate is undecided from the start.

  python benchmarks/pvtol_lqr.py [--time continuous discrete] [--exact-trim]
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import torch

import systems
from adaptcert.plumbing import set_threads
from certify.api import certify_loop, closed_loop
from certify.certificate.document import Name
from certify.run import build_parser, settings_from_args
from train.learn import lqr_checkpoint
from train.settings import for_system

#: progress-line prefixes that name where rho0 came from (certify/search/roa.py), latest wins
RHO0_SOURCES = (("roa: ellipsoid c = ", "lmi"), ("roa: V's own ellipsoid", "own_ellipsoid"),
                ("roa: the proven core", "core"))


def exact_trim(pi: torch.nn.Module, system: systems.System, xi: torch.Tensor) -> torch.nn.Module:
    """The same LinearPolicy with float64 buffers from its float64 config (the trim exact in float64)."""
    out = copy.deepcopy(pi).double()
    out.K = pi.config["K"].to(torch.float64)
    out.u_trim = system.u_eq(xi).to(torch.float64)
    out.u_low, out.u_high = (b.to(torch.float64) for b in (system.u_low, system.u_high))
    return out


def rho0_source(messages: list[str]) -> str | None:
    """Where rho0 came from, per the progress lines; None if no rho0 was proven."""
    found = None
    for msg in messages:
        found = next((src for prefix, src in RHO0_SOURCES if msg.startswith(prefix)), found)
    return found


def one_certificate(ckpt, pi: torch.nn.Module, time_setting: str, policy: str) -> dict:
    """Certify (V, pi) of the checkpoint's task with certify.run's defaults; the figures as a dict."""
    settings = settings_from_args(build_parser().parse_args(["--ckpt", "-", "--out", "-"]))
    messages: list[str] = []
    t0 = time.perf_counter()
    cl = closed_loop(ckpt.V, pi, ckpt.system, ckpt.xi, time=time_setting)
    cert = certify_loop(cl, D=ckpt.D, settings=settings, progress=messages.append)
    wall = time.perf_counter() - t0
    value = cert.value
    return {"figure": "pvtol_lqr_certificate", "time": time_setting, "policy": policy,
            "rho": value(Name.RHO), "rho_evidence": cert.evidence(Name.RHO),
            "rho0": value(Name.RHO0), "rho0_source": rho0_source(messages),
            "rho_upper": value(Name.RHO_UPPER), "rho_sampled": value(Name.RHO_SAMPLED),
            "volume_fraction": value(Name.VOLUME), "empirical_fraction": value(Name.EMPIRICAL),
            "lmi_c": value(Name.LMI_C), "core_c": value(Name.CORE_C),
            "core_lines": [m for m in messages if m.startswith("roa: core")],
            "reason": cert.document["details"]["roa"].get("reason"), "wall_s": round(wall, 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--time", nargs="+", choices=("continuous", "discrete"), default=["continuous", "discrete"])
    p.add_argument("--exact-trim", action="store_true", help="also certify the gains with a float64 trim")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    set_threads(args.threads)
    ckpt = lqr_checkpoint(for_system("pvtol"))
    policies = [("checkpoint", ckpt.pi)]
    if args.exact_trim:
        policies.append(("float64_trim", exact_trim(ckpt.pi, ckpt.system, ckpt.xi)))
    for policy, pi in policies:
        for time_setting in args.time:
            print(json.dumps(one_certificate(ckpt, pi, time_setting, policy)), flush=True)


if __name__ == "__main__":
    main()
