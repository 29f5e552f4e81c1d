"""adaptcert training: D-learning, Reptile-D-learning meta-training, adaptation, LQR baselines.

Public entry points: ``meta_train(settings)``, ``dlearning(settings)``, ``adapt(ckpt, xi, K)``,
``lqr_checkpoint(settings)``, ``load(path)`` (a :class:`Checkpoint` with ``.V``, ``.D``, ``.pi``,
``.system``, ``.xi``, ``.meta``), and the settings dataclasses.
"""

from train.checkpoint import Checkpoint, CheckpointError, load
from train.learn import adapt, dlearning, lqr_checkpoint, meta_train
from train.settings import TrainSettings, quick

__all__ = ["Checkpoint", "CheckpointError", "load", "adapt", "dlearning", "lqr_checkpoint", "meta_train", "TrainSettings", "quick"]
