"""Certification of adapted closed loops: sound bounds, branch-and-bound, certificates.

Main entry: ``certify.certify(V, pi, system, xi, ...)`` -> :class:`Certificate`; ``load_certificate(path)``.

Importing this package registers the bound backend of ``systems`` (``system.f`` on boxes).
The bound operations, and the hook to add one, are in :mod:`certify.ops` (``register_op``).
"""

from certify import backend as _backend  # noqa: F401  (registers the dynamics backend)
from certify.bab import BaBResult, BaBSettings, branch_and_bound, verify_decrease
from certify.bounds import bounds as network_bounds
from certify.bounds import grad_bounds, graph, interval_bounds, jet_bounds
from certify.decrease import Decrease, Positivity
from certify.graph import BoundGraph, UnsupportedOperation
from certify.intervals import Interval, IntervalError, as_box
from certify.jets import Jet, NotSmooth, mean_value
from certify.ops import REGISTRY, BoundOp, register_op
from certify.certificate import Certificate, CertificateError, load_certificate
from certify.lmi import LMISettings, LocalCertificate, local_certificate
from certify.margins import MarginSettings, Margins, proposition2
from certify.roa import RoAResult, RoASettings, region_of_attraction
from certify.api import CertifySettings, certify

__all__ = [
    "Interval", "IntervalError", "as_box", "Jet", "NotSmooth", "mean_value", "BoundGraph",
    "UnsupportedOperation", "REGISTRY", "BoundOp", "register_op", "network_bounds", "interval_bounds", "jet_bounds", "grad_bounds", "graph",
    "Decrease", "Positivity", "BaBResult", "BaBSettings", "branch_and_bound", "verify_decrease",
    "Certificate", "CertificateError", "load_certificate", "LMISettings", "LocalCertificate", "local_certificate",
    "MarginSettings", "Margins", "proposition2", "RoAResult", "RoASettings", "region_of_attraction",
    "CertifySettings", "certify",
]
