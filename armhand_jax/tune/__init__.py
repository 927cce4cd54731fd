"""Tuning: parameter transforms, the optax loop with checkpoints, gradient-free baselines."""

from armhand_jax.tune.loop import TuneResult, default_optimizer, run
from armhand_jax.tune.transforms import constrain, unconstrain, uniform_spec

__all__ = ["TuneResult", "constrain", "default_optimizer", "run", "unconstrain", "uniform_spec"]
