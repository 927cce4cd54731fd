"""Tuning the chapter 5 controller (hand planner (5.1)/(5.8), wrist impedance (5.2)): the tune
section of configs/ch5_arm_hand.yaml, the internal-force and actuator-effort loss terms, and the
log-gain coordinates of a softplus controller. Nothing here compiles an MJX rollout."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.config import load_config
from armhand_jax.control.base import positive, raw_positive
from armhand_jax.errors import ConfigError
from armhand_jax.sim.rollout import Log
from armhand_jax.tune.task import (
    PARAM_REPRESENTATION,
    _get_field,
    _log_of_softplus_param,
    _softplus_param_of_log,
    build,
    per_world_loss,
    tune_settings,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CH5 = os.path.join(ROOT, "configs", "ch5_arm_hand.yaml")
CH5_GAINS = ("hand.M", "hand.K_d", "hand.K_p", "hand.C_f", "hand.C_I", "arm.impedance.M_d",
             "arm.impedance.K_d", "arm.impedance.K_p", "arm.impedance.K_o")


def _log(T=4, N=3, nu=10, f_nd=(5.0, 5.0, 10.0), f_err=0.2, ctrl=3.0):
    """A synthetic log: pad forces ``f_err`` below the set points, constant motor commands."""
    f_nd = jnp.broadcast_to(jnp.asarray(f_nd), (T, N))
    z = jnp.zeros
    return Log(t=jnp.arange(T, dtype=float), q=z((T, 13)), qd=z((T, 13)), object_pos=z((T, 3)),
               object_quat=z((T, 4)), object_vel=z((T, 6)), normal_force=f_nd - f_err,
               tau=z((T, 13)), ctrl=ctrl * jnp.ones((T, nu)), diverged=z(T, bool),
               info={"f_nd": f_nd})


def test_ch5_tune_section_names_the_planner_and_impedance_gains():
    s = tune_settings(load_config(CH5))
    assert tuple(s["params"]) == CH5_GAINS
    lc = s["loss"]
    # the terms the chapter 5 controller reports are on; those it cannot feed are off
    assert lc["internal_force"]["weight"] > 0 and lc["position"]["weight"] > 0
    assert lc["orientation"]["weight"] > 0 and lc["actuator_effort"]["weight"] > 0
    assert lc["force"]["weight"] == 0 and lc["effort"]["weight"] == 0


def test_internal_force_term_compares_the_set_points_with_the_pad_forces():
    s = tune_settings({})
    loss, terms = per_world_loss(_log(f_err=0.2), s["loss"])
    np.testing.assert_allclose(float(terms["internal_force"]), (0.2 / 0.1) ** 2, rtol=1e-6)
    assert "actuator_effort" not in terms  # off by default
    assert set(terms) == {"internal_force", "effort"}
    np.testing.assert_allclose(float(loss), 4.0, rtol=1e-6)  # effort: tau = 0
    # at its scale the term is one, whatever the set points
    s = tune_settings({"tune": {"loss": {"internal_force": {"scale": 0.5}}}})
    _, terms = per_world_loss(_log(f_nd=(2.0, 7.0, 1.0), f_err=-0.5), s["loss"])
    np.testing.assert_allclose(float(terms["internal_force"]), 1.0, rtol=1e-6)


def test_actuator_effort_term_reads_the_motor_commands():
    s = tune_settings({"tune": {"loss": {"actuator_effort": {"weight": 0.5, "scale": 2.0}}}})
    loss, terms = per_world_loss(_log(ctrl=3.0, nu=10), s["loss"])
    np.testing.assert_allclose(float(terms["actuator_effort"]), 10 * 9.0 / 4.0, rtol=1e-6)
    np.testing.assert_allclose(float(loss), 4.0 + 0.5 * 22.5, rtol=1e-6)


def test_slip_terms_read_the_arm_stage_and_position_axes_select_world_axes():
    T = 4
    slip = jnp.broadcast_to(jnp.asarray([3e-3, 0.0, 4e-3]), (T, 3))  # 5 mm in the wrist frame
    e_p = jnp.broadcast_to(jnp.asarray([2e-3, 1e-3, 0.0]), (T, 3))
    log = _log(T=T)._replace(info={"f_nd": _log(T=T).info["f_nd"],
                                   "object_position_error": e_p,
                                   "arm": {"object_slip": slip,
                                           "object_slip_angle": jnp.full((T,), 0.02)}})
    s = tune_settings({"tune": {"loss": {
        "slip": {"weight": 2.0, "scale": 1e-3}, "slip_orientation": {"weight": 1.0},
        "position": {"axes": [1]}, "internal_force": {"weight": 0.0},
        "effort": {"weight": 0.0}}}})
    loss, terms = per_world_loss(log, s["loss"])
    np.testing.assert_allclose(float(terms["slip"]), 25.0, rtol=1e-5)
    np.testing.assert_allclose(float(terms["slip_orientation"]), 4.0, rtol=1e-5)  # 0.02 / 0.01
    np.testing.assert_allclose(float(terms["position"]), 1.0, rtol=1e-5)  # y only: 1 mm
    np.testing.assert_allclose(float(loss), 2 * 25.0 + 4.0 + 1.0, rtol=1e-5)
    # all axes by default: (2 mm)^2 + (1 mm)^2; the slip terms are off by default
    _, terms = per_world_loss(log, tune_settings({})["loss"])
    np.testing.assert_allclose(float(terms["position"]), 5.0, rtol=1e-5)
    assert "slip" not in terms and "slip_orientation" not in terms
    # gradient-safe at zero slip (the angle's norm at the identity rotation)
    g = jax.grad(lambda a: per_world_loss(log._replace(info={
        "arm": {"object_slip": slip * a, "object_slip_angle": jnp.zeros(T) * a}}),
        s["loss"])[0])(0.0)
    assert np.isfinite(float(g))


def test_internal_force_term_refuses_set_points_of_another_shape():
    log = _log()
    log = log._replace(info={"f_nd": jnp.ones((4, 2))})
    with pytest.raises(ConfigError, match=r"tune.loss.internal_force: .*\(4, 2\).*\(4, 3\)"):
        per_world_loss(log, tune_settings({})["loss"])


@pytest.mark.parametrize(
    "tune, match",
    [
        ({"loss": {"internal_forse": {"weight": 1}}},
         r"tune.loss.internal_forse: unknown term.*'internal_force'"),
        ({"loss": {"actuator_effort": {"scale": 0}}},
         r"tune.loss.actuator_effort.scale: expected a positive"),
        ({"loss": {"internal_force": {"weight": -1}}},
         r"tune.loss.internal_force.weight: expected a non-negative"),
        ({"loss": {"actuator_effort": {"sacle": 1}}},
         r"tune.loss.actuator_effort.sacle: unknown key"),
        ({"loss": {"slip": {"axes": [1]}}},
         r"tune.loss.slip.axes: unknown key; valid keys: 'weight', 'scale'$"),
        ({"loss": {"position": {"axes": [3]}}}, r"tune.loss.position.axes: expected distinct"),
        ({"loss": {"position": {"axes": [1, 1]}}}, r"tune.loss.position.axes: expected"),
        ({"loss": {"position": {"axes": "y"}}}, r"tune.loss.position.axes: expected"),
        ({"loss": {"position": {"axes": [True]}}}, r"tune.loss.position.axes: expected"),
    ],
)
def test_malformed_ch5_loss_terms_name_the_key(tune, match):
    with pytest.raises(ConfigError, match=match):
        tune_settings({"tune": tune})


def test_log_gain_coordinates_of_softplus_params_round_trip_with_unit_slope():
    gains = jnp.asarray([1e-6, 2e-4, 0.5, 1.0, 40.0, 500.0, 2500.0])
    u = jnp.log(gains)
    raw = _softplus_param_of_log(u)
    np.testing.assert_allclose(np.asarray(raw), np.asarray(raw_positive(gains)), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(positive(raw)), np.asarray(gains), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(_log_of_softplus_param(raw)), np.asarray(u),
                               rtol=1e-9, atol=1e-12)
    # d log(gain) / du = 1: an adam step on u is the same relative change of every gain
    slope = jax.vmap(jax.grad(lambda x: jnp.log(positive(_softplus_param_of_log(x)))))(u)
    np.testing.assert_allclose(np.asarray(slope), 1.0, rtol=1e-6)


@pytest.fixture(scope="module")
def ch5_task():
    return build(load_config(CH5, ["tune.start_scale=0.5"]))


def test_start_scale_multiplies_every_gain_of_the_softplus_controller(ch5_task):
    task = ch5_task
    assert PARAM_REPRESENTATION[task.setup.controller.name] == "softplus"
    assert task.representation == "softplus" and task.names == CH5_GAINS
    default = task.params_full
    full = task.full_params(task.start)
    for name in CH5_GAINS:
        g0 = np.asarray(positive(_get_field(default, name)))
        np.testing.assert_allclose(np.exp(np.asarray(task.start[name])), 0.5 * g0, rtol=1e-9)
        np.testing.assert_allclose(np.asarray(positive(_get_field(full, name))), 0.5 * g0,
                                   rtol=1e-9)
    # e.g. the wrist stiffness K_p of (5.2): 500 -> 250 N/m (a raw shift of log 0.5 would
    # have left 499.3)
    np.testing.assert_allclose(np.asarray(positive(full["arm"].impedance.K_p)), 250.0)
    # untuned fields keep the controller's defaults
    np.testing.assert_array_equal(np.asarray(full["arm"].K), np.asarray(default["arm"].K))
    np.testing.assert_array_equal(np.asarray(full["joint"].kp), np.asarray(default["joint"].kp))
