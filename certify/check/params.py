"""The parameters a claim rests on, range-checked before any claim (:func:`claim_parameters`)."""

from __future__ import annotations
import math
from dataclasses import dataclass
import numpy as np
from certify.certificate.document import Certificate
from certify.check.loop import box_of


def figure_of(cert: Certificate, name: str) -> float | None:
    f = cert.figure(name)
    if f is None or f.evidence.value != "verified" or isinstance(f.value, bool) or not isinstance(f.value, (int, float)):
        return None
    return float(f.value)


@dataclass(frozen=True)
class Parameters:
    """The parameters the claims rest on, read from the certificate and checked for range and meaning."""

    lo: np.ndarray
    hi: np.ndarray
    time: str
    dt: float
    kappa: float
    region: str


#: RoASettings.region: the face condition the level was certified with (certify.search.roa)
REGIONS = ("invariant", "inside")


def claim_parameters(cert: Certificate, n: int) -> tuple[Parameters | None, str | None]:
    """(the checked parameters, None), or (None, why they cannot hold a claim): time continuous or
    discrete; dt finite and positive (discrete: the Euler step x+ = x + dt f); the decay rate kappa
    finite, kappa >= 0 (continuous: Vdot + kappa V < 0 is a decrease only then) and kappa < 1
    (discrete: V(x+) < (1 - kappa) V(x)); the region definition one of REGIONS."""
    ident = cert.identity
    lo, hi = box_of(ident, n)
    time = ident.get("time")
    if time not in ("continuous", "discrete"):
        return None, f"identity.time = {time!r} is neither 'continuous' nor 'discrete'"
    try:
        dt = float(ident.get("dt") or 0.0)
    except (TypeError, ValueError):
        return None, f"identity.dt = {ident.get('dt')!r} is not a number"
    if time == "discrete" and not (math.isfinite(dt) and dt > 0):
        return None, f"identity.dt = {dt!r}: a discrete-time claim needs a finite step dt > 0"
    roa = (ident.get("settings") or {}).get("roa") or {}
    try:
        kappa = float(roa.get("kappa") or 0.0)
    except (TypeError, ValueError):
        return None, f"identity.settings.roa.kappa = {roa.get('kappa')!r} is not a number"
    if not (math.isfinite(kappa) and kappa >= 0 and (time == "continuous" or kappa < 1)):
        return None, (f"identity.settings.roa.kappa = {kappa!r} is outside [0, {'inf' if time == 'continuous' else '1'}): "
                      "the condition it states would not be a decrease of V")
    region = roa.get("region", "invariant")
    if region not in REGIONS:
        return None, f"identity.settings.roa.region = {region!r} is not one of {REGIONS}"
    return Parameters(lo, hi, time, dt, kappa, region), None
