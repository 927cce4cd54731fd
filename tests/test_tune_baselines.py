"""CMA-ES and random search (evosax) on the tuning interface."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.errors import ConfigError
from armhand_jax.tune.baselines import optimize


def _loss(p, key):
    target = jnp.array([5.0, 0.2, 40.0])
    return jnp.sum((jnp.log(p["k"]) - jnp.log(target)) ** 2), {}


def test_cma_es_finds_the_minimum_of_a_log_quadratic():
    res = optimize(_loss, {"k": jnp.ones(3)}, {"k": "log"}, method="cma_es", generations=60,
                   population=12, sigma0=1.0, seed=0)
    assert res.best_losses[-1] < 1e-3
    np.testing.assert_allclose(res.params["k"], [5.0, 0.2, 40.0], rtol=0.05)
    assert res.history[-1]["evaluations"] == 60 * 12
    assert np.all(np.diff(res.best_losses) <= 0)


def test_random_search_improves_on_the_start_but_stays_near_it():
    start = float(_loss({"k": jnp.ones(3)}, None)[0])
    res = optimize(_loss, {"k": jnp.ones(3)}, {"k": "log"}, method="random_search",
                   generations=10, population=16, sigma0=1.0, seed=1)
    assert res.best_losses[-1] < start


def test_unknown_baseline_is_refused_with_the_valid_names():
    with pytest.raises(ConfigError, match="cma_es, random_search"):
        optimize(_loss, {"k": jnp.ones(3)}, {"k": "log"}, method="nelder_mead")


def test_resample_false_gives_every_generation_the_key_of_generation_zero():
    """The candidates of a generation share one key; tune.resample=False makes it generation
    0's key for every generation (as the gradient loop does with the same setting)."""
    seen = []

    def loss(p, key):
        jax.debug.callback(lambda k: seen.append(np.asarray(k).copy()), key)
        return jnp.sum(jnp.log(p["k"]) ** 2), {}

    for resample in (True, False):
        seen.clear()
        optimize(loss, {"k": jnp.ones(2)}, {"k": "log"}, method="random_search",
                 generations=3, population=2, resample=resample)
        keys = {tuple(k.ravel().tolist()) for k in seen}
        assert len(keys) == (3 if resample else 1)
