"""The rollout engine: differentiable MJX step, sensors, randomization, closed-loop rollouts,
and the single-world MuJoCo C validation path.

- :mod:`armhand_jax.sim.step` -- the reverse-differentiable step (MJX internals, pinned);
- :mod:`armhand_jax.sim.sensors` -- measurement channels, noise of 4.2, sample-and-hold;
- :mod:`armhand_jax.sim.rollout` -- :class:`Engine`: one world's closed loop, ``vmap`` ped;
- :mod:`armhand_jax.sim.randomize` -- batched plant models and their ``in_axes``;
- :mod:`armhand_jax.sim.validate` -- the same controller on CPU MuJoCo and the comparison.
"""

from armhand_jax.sim.rollout import (
    Carry,
    Engine,
    Log,
    SimConfig,
    make_engine,
    masked_mean,
    world_keys,
)
from armhand_jax.sim.sensors import Noise, SensorModel, noise_from_config, sensor_model
from armhand_jax.sim.step import DivergenceLimits, is_diverged

__all__ = [
    "Carry", "DivergenceLimits", "Engine", "Log", "Noise", "SensorModel", "SimConfig",
    "is_diverged", "make_engine", "masked_mean", "noise_from_config", "sensor_model",
    "world_keys",
]
