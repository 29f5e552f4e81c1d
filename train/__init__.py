"""adaptcert training: D-learning, Reptile-D-learning meta-training, adaptation, LQR baselines.

Public entry points: ``meta_train(settings)``, ``dlearning(settings)``, ``adapt(ckpt, xi, K)``,
``lqr_checkpoint(settings)``, ``load(path)`` (a :class:`Checkpoint` with ``.V``, ``.D``, ``.pi``,
``.system``, ``.xi``, ``.meta``), and the settings dataclasses. Each is imported on first use, so
that reading a checkpoint (:mod:`train.checkpoint`, as the checker does) loads no training code.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {"Checkpoint": "train.checkpoint", "CheckpointError": "train.checkpoint", "load": "train.checkpoint",
         "adapt": "train.learn", "dlearning": "train.learn", "lqr_checkpoint": "train.learn", "meta_train": "train.learn",
         "TrainSettings": "train.settings", "quick": "train.settings"}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    """``train.<name>``: the public object, its module imported on first use (PEP 562)."""
    if name not in _LAZY:
        raise AttributeError(f"module 'train' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value
