"""Sound bound arithmetic on torch tensors, vectorised over many boxes.

:mod:`.intervals` (outward-rounded float64 intervals), :mod:`.jets` (first- and second-order jets
over intervals), :mod:`.linear` (linear relaxations), :mod:`.ops` (the operation registry:
``register_op``), :mod:`.graph` (tracing a module into a :class:`~certify.bounds.graph.BoundGraph`),
:mod:`.network` (bounds of a network on boxes), :mod:`.quadratic` (recognising a quadratic V),
:mod:`.closedloop` (the traced closed loop V, pi, f), :mod:`.device` (placing it on a device) and
:mod:`.backend` (the plant's dynamics evaluated on bound objects; importing this package registers it).
"""

from certify.bounds import backend as _backend  # noqa: F401  (registers the dynamics backend of systems)
