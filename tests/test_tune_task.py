"""The tune section of a config and the per-world loss."""

import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.errors import ConfigError
from armhand_jax.sim.rollout import Log
from armhand_jax.tune.task import TUNE_DEFAULTS, per_world_loss, tune_settings


def test_defaults_fill_an_absent_tune_section():
    s = tune_settings({})
    assert s["worlds"] == TUNE_DEFAULTS["worlds"] and s["loss"]["force"]["scale"] == 0.1


@pytest.mark.parametrize(
    "tune, match",
    [
        ({"wrolds": 4}, r"tune.wrolds: unknown key; valid keys: 'worlds'"),
        ({"loss": {"forse": {"weight": 1}}}, r"tune.loss.forse: unknown term.*'force'"),
        ({"loss": {"force": {"wieght": 1}}}, r"tune.loss.force.wieght: unknown key"),
        ({"loss": {"force": {"scale": 0}}}, r"tune.loss.force.scale: expected a positive"),
        ({"iterations": -1}, r"tune.iterations: expected a positive integer"),
        ({"learning_rate": "fast"}, r"tune.learning_rate: expected a positive number"),
    ],
)
def test_malformed_tune_sections_name_the_key(tune, match):
    with pytest.raises(ConfigError, match=match):
        tune_settings({"tune": tune})


def _log(T=5, N=4, n=14):
    t = jnp.arange(T, dtype=jnp.float64)
    info = {
        "object_position_error": jnp.stack([1e-3 * jnp.ones(T), jnp.zeros(T), jnp.zeros(T)], 1),
        "object_orientation_error": 2e-2 * jnp.ones(T),
        "normal_force_error": 0.2 * jnp.ones((T, N)),
        "grasp_cost": jnp.linspace(1.0, 0.25, T),
    }
    z = jnp.zeros
    return Log(t=t, q=z((T, n)), qd=z((T, n)), object_pos=z((T, 3)), object_quat=z((T, 4)),
               object_vel=z((T, 6)), normal_force=z((T, N)), tau=2.0 * jnp.ones((T, n)),
               ctrl=z((T, n)),
               diverged=z(T, bool), info=info)


def test_per_world_loss_terms_are_one_at_their_scale():
    s = tune_settings({})
    loss, terms = per_world_loss(_log(), s["loss"])
    np.testing.assert_allclose(float(terms["position"]), 1.0)
    np.testing.assert_allclose(float(terms["orientation"]), 4.0)
    np.testing.assert_allclose(float(terms["force"]), 4.0)
    np.testing.assert_allclose(float(terms["grasp_cost"]), 0.25)
    np.testing.assert_allclose(float(terms["effort"]), 14 * 4.0)
    np.testing.assert_allclose(float(loss), 1 + 4 + 4 + 0.25 + 1e-3 * 56)


def test_a_zero_weight_removes_its_term():
    s = tune_settings({"tune": {"loss": {"effort": {"weight": 0}, "grasp_cost": {"weight": 0}}}})
    loss, terms = per_world_loss(_log(), s["loss"])
    assert "effort" not in terms and "grasp_cost" not in terms
    np.testing.assert_allclose(float(loss), 9.0)


def test_joint_term_is_off_by_default_and_one_at_its_scale():
    log = _log()
    log = log._replace(info={**log.info, "joint_error": 1e-2 * jnp.ones((5, 1))})
    assert "joint" not in per_world_loss(log, tune_settings({})["loss"])[1]
    s = tune_settings({"tune": {"loss": {"joint": {"weight": 2.0}}}})
    loss, terms = per_world_loss(log, s["loss"])
    np.testing.assert_allclose(float(terms["joint"]), 1.0)
    np.testing.assert_allclose(float(loss), 9.0 + 0.25 + 1e-3 * 56 + 2.0)
