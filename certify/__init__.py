"""Certification of adapted closed loops: sound bounds, proof search, certificates, an independent checker.

Main entry: ``certify.certify(V, pi, system, xi, ...)`` -> :class:`Certificate`; ``load_certificate(path)``.

The package is four groups and the commands beside them (docs/architecture.md):

- :mod:`certify.bounds`: sound bound arithmetic (intervals, jets, linear relaxations, the op registry
  ``register_op``, tracing V, pi and the plant into bound graphs);
- :mod:`certify.search`: the proof search (LMI step, core, level search, shell, faces, margins, reach);
- :mod:`certify.certificate`: the certificate document and the proof file's format, as data;
- :mod:`certify.check`: the independent checker, which imports none of the search or the bounds
  (tests/repository/test_architecture.py); :mod:`certify.kernels` holds the trusted kernels both use.

Importing ``certify`` loads nothing of them: each name below is imported on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> (module, attribute)
_LAZY = {
    "Interval": ("certify.bounds.intervals", "Interval"), "IntervalError": ("certify.bounds.intervals", "IntervalError"),
    "as_box": ("certify.bounds.intervals", "as_box"),
    "Jet": ("certify.bounds.jets", "Jet"), "NotSmooth": ("certify.bounds.jets", "NotSmooth"),
    "mean_value": ("certify.bounds.jets", "mean_value"),
    "BoundGraph": ("certify.bounds.graph", "BoundGraph"), "UnsupportedOperation": ("certify.bounds.graph", "UnsupportedOperation"),
    "REGISTRY": ("certify.bounds.ops", "REGISTRY"), "BoundOp": ("certify.bounds.ops", "BoundOp"),
    "register_op": ("certify.bounds.ops", "register_op"),
    "network_bounds": ("certify.bounds.network", "bounds"), "interval_bounds": ("certify.bounds.network", "interval_bounds"),
    "jet_bounds": ("certify.bounds.network", "jet_bounds"), "grad_bounds": ("certify.bounds.network", "grad_bounds"),
    "graph": ("certify.bounds.network", "graph"),
    "Decrease": ("certify.search.decrease", "Decrease"), "Positivity": ("certify.search.decrease", "Positivity"),
    "BaBResult": ("certify.search.bab", "BaBResult"), "BaBSettings": ("certify.search.bab", "BaBSettings"),
    "branch_and_bound": ("certify.search.bab", "branch_and_bound"), "verify_decrease": ("certify.search.bab", "verify_decrease"),
    "Certificate": ("certify.certificate", "Certificate"), "CertificateError": ("certify.certificate", "CertificateError"),
    "load_certificate": ("certify.certificate", "load_certificate"),
    "LMISettings": ("certify.search.lmi", "LMISettings"), "LocalCertificate": ("certify.search.lmi", "LocalCertificate"),
    "local_certificate": ("certify.search.lmi", "local_certificate"),
    "MarginSettings": ("certify.search.margins", "MarginSettings"), "Margins": ("certify.search.margins", "Margins"),
    "proposition2": ("certify.search.margins", "proposition2"),
    "RoAResult": ("certify.search.roa", "RoAResult"), "RoASettings": ("certify.search.roa", "RoASettings"),
    "region_of_attraction": ("certify.search.roa", "region_of_attraction"),
    "CertifySettings": ("certify.api", "CertifySettings"), "certify": ("certify.api", "certify"),
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    """``certify.<name>``: the public object, its module imported on first use (PEP 562)."""
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'certify' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
