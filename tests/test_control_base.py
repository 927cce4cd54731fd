"""The controller interface: transforms, multi-rate composition, registry, pd_hold (no MJX
rollouts here: plain arrays, MuJoCo C references)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from test_sim_worlds import PINCH_SPEC, PINCH_XML

from armhand_jax import System, control
from armhand_jax.control import (
    Command,
    Obs,
    Stage,
    log_positive,
    multirate,
    positive,
    raw_log_positive,
    raw_positive,
)
from armhand_jax.control.pd_hold import PdHoldParams, gains, pd_hold
from armhand_jax.errors import ConfigError, InputError


@pytest.fixture(scope="module")
def pinch():
    return System.from_mjcf(PINCH_XML, PINCH_SPEC)


def _obs(n, n_fingers=2, n_arms=2, q=None, qd=None, t=0.0):
    q = jnp.zeros(n) if q is None else jnp.asarray(q)
    qd = jnp.zeros(n) if qd is None else jnp.asarray(qd)
    return Obs(q=q, qd=qd, object_pos=jnp.zeros(3), object_quat=jnp.array([1.0, 0, 0, 0]),
               object_vel=jnp.zeros(6), normal_force=jnp.zeros(n_fingers),
               wrist_wrench=jnp.zeros((n_arms, 6)), t=jnp.asarray(t))


# ---------------------------------------------------------------------------------------------
def test_positive_and_raw_positive_are_inverse_over_many_decades():
    v = np.array([1e-6, 1e-3, 0.5, 3.0, 900.0, 1e6])
    np.testing.assert_allclose(np.asarray(positive(raw_positive(v))), v, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(log_positive(raw_log_positive(v))), v, rtol=1e-12)


def test_positive_gradient_is_the_logistic_function_and_finite_far_out():
    raw = jnp.array([-50.0, -3.0, 0.0, 3.0, 50.0])
    g = jax.vmap(jax.grad(positive))(raw)
    np.testing.assert_allclose(np.asarray(g), 1 / (1 + np.exp(-np.asarray(raw))), rtol=1e-12)
    assert np.all(np.isfinite(np.asarray(g)))


def test_raw_positive_rejects_non_positive_gains():
    with pytest.raises(InputError, match="> 0"):
        raw_positive(-1.0)
    with pytest.raises(InputError, match="> 0"):
        raw_log_positive(0.0)


# ---------------------------------------------------------------------------------------------
def _counting_stage(name, period):
    """A stage whose state counts its updates and whose output is the time of its update."""
    def init(p, obs):
        return jnp.int32(0), jnp.asarray(-1.0)

    def step(p, count, obs, t, held):
        return count + 1, jnp.asarray(t, float) * p, {"updated": jnp.int32(1)}

    return Stage(name=name, period=period, init=init, step=step)


def test_multirate_stages_update_on_their_own_periods_and_hold_outputs_between():
    base = 0.002
    ctrl = multirate([_counting_stage("arm", 0.002), _counting_stage("hand", 0.010)], base,
                     combine=lambda p, held, obs, t: (
                         Command(tau=jnp.stack([held["arm"], held["hand"]]), ctrl=jnp.zeros(0)),
                         {}))
    params = {"arm": 1.0, "hand": 1.0}
    obs = _obs(2)
    state = ctrl.init(params, obs)
    step = jax.jit(ctrl.step)
    arm_out, hand_out, hand_flags = [], [], []
    for k in range(23):
        t = k * base
        state, cmd, info = step(params, state, obs, jnp.asarray(t))
        arm_out.append(float(cmd.tau[0]))
        hand_out.append(float(cmd.tau[1]))
        hand_flags.append(int(info["hand"]["updated"]))
    ts = np.arange(23) * base
    np.testing.assert_allclose(arm_out, ts, atol=1e-15)              # every base period
    np.testing.assert_allclose(hand_out, np.floor(ts / 0.010 + 1e-9) * 0.010, atol=1e-15)
    assert hand_flags == [1 if k % 5 == 0 else 0 for k in range(23)]
    assert int(state.stages["arm"]) == 23 and int(state.stages["hand"]) == 5


def test_multirate_later_stage_reads_an_earlier_stage_output_of_the_same_instant():
    def hand_step(p, x, obs, t, held):
        return x, held["arm"] * 2.0, {}

    hand = Stage("hand", 0.004, lambda p, o: (None, jnp.asarray(0.0)), hand_step)
    arm = _counting_stage("arm", 0.002)
    ctrl = multirate([arm, hand], 0.002, combine=lambda p, h, o, t: (
        Command(tau=jnp.stack([h["arm"], h["hand"]]), ctrl=jnp.zeros(0)), {}))
    params = {"arm": 1.0, "hand": None}
    st = ctrl.init(params, _obs(2))
    outs = []
    for k in range(4):
        st, cmd, _ = ctrl.step(params, st, _obs(2), jnp.asarray(k * 0.002))
        outs.append(np.asarray(cmd.tau))
    # at t = 0.004 the hand sees the arm's output of t = 0.004 (0.004), doubles it
    np.testing.assert_allclose(outs[2], [0.004, 0.008], atol=1e-15)
    np.testing.assert_allclose(outs[3], [0.006, 0.008], atol=1e-15)  # hand held


def test_multirate_rejects_periods_that_are_not_multiples_of_the_base():
    with pytest.raises(ConfigError, match="integer multiple"):
        multirate([_counting_stage("hand", 0.003)], 0.002, combine=lambda *a: None)
    with pytest.raises(ConfigError, match="unique"):
        multirate([_counting_stage("a", 0.002), _counting_stage("a", 0.004)], 0.002,
                  combine=lambda *a: None)


# ---------------------------------------------------------------------------------------------
def test_pd_hold_command_is_pd_plus_mujoco_gravity_of_the_nominal_model(pinch):
    """tau = qfrc_bias(q, qd=0) of MuJoCo C on the nominal model + K_p e - K_d qd."""
    m = pinch.mj_model
    nom = mujoco.MjModel.from_xml_string(PINCH_XML)
    nom.body_mass[:] *= 0.9  # a nominal model that differs from the plant
    nominal = pinch.with_model(mjx.put_model(nom, impl="jax"))
    kp = np.array([3.0, 4.0, 5.0, 6.0])
    kd = np.array([0.1, 0.2, 0.3, 0.4])
    ctrl, params = pd_hold(nominal, kp=kp, kd=kd)
    q_ref = np.array([0.1, -0.2, 0.05, 0.3])
    q = np.array([0.12, -0.25, 0.0, 0.31])
    qd = np.array([0.5, -0.1, 0.2, 0.0])
    state = ctrl.init(params, _obs(4, q=q_ref))
    _, cmd, info = jax.jit(ctrl.step)(params, state, _obs(4, q=q, qd=qd), 0.0)
    d = mujoco.MjData(nom)
    d.qpos[:] = m.qpos0
    d.qpos[pinch.qpos_adr] = q
    mujoco.mj_forward(nom, d)
    g = d.qfrc_bias[pinch.dof_adr]
    expected = g + kp * (q_ref - q) - kd * qd
    np.testing.assert_allclose(np.asarray(cmd.tau), expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(info["joint_error"]), q_ref - q, atol=1e-15)
    # and it is not the plant's gravity: the mismatch reaches the command
    dp = mujoco.MjData(m)
    dp.qpos[:] = d.qpos
    mujoco.mj_forward(m, dp)
    assert np.max(np.abs(dp.qfrc_bias[pinch.dof_adr] - g)) > 1e-3


def test_pd_hold_gradient_wrt_raw_gains_matches_closed_form(pinch):
    ctrl, params = pd_hold(pinch, kp=2.0, kd=0.5, gravity_compensation=False)
    q_ref = jnp.array([0.1, 0.0, 0.0, 0.0])
    obs = _obs(4, q=jnp.array([0.0, 0.0, 0.1, 0.0]), qd=jnp.array([0.0, 1.0, 0.0, 0.0]))
    state = ctrl.init(params, _obs(4, q=q_ref))

    def f(p):
        return jnp.sum(ctrl.step(p, state, obs, 0.0)[1].tau)

    g = jax.grad(f)(params)
    sig = lambda x: 1 / (1 + np.exp(-np.asarray(x)))  # noqa: E731
    np.testing.assert_allclose(np.asarray(g.kp_raw), sig(params.kp_raw) * np.asarray(
        q_ref - obs.q), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.kd_raw), -sig(params.kd_raw) * np.asarray(obs.qd),
                               rtol=1e-12)
    kp, kd = gains(params)
    np.testing.assert_allclose(np.asarray(kp), 2.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(kd), 0.5, rtol=1e-12)


def test_pd_hold_rejects_bad_gains_and_shapes(pinch):
    with pytest.raises(InputError, match="positive"):
        pd_hold(pinch, kp=-1.0)
    with pytest.raises(InputError, match=r"\(4,\)"):
        pd_hold(pinch, kp=np.ones(3))
    with pytest.raises(InputError, match="q_ref"):
        pd_hold(pinch, q_ref=np.zeros(5))
    with pytest.raises(InputError, match="actuation"):
        pd_hold(pinch, actuation=np.zeros((2, 4)))


def test_pd_hold_params_are_a_pytree_optax_can_update(pinch):
    import optax

    _, params = pd_hold(pinch)
    opt = optax.sgd(0.1)
    st = opt.init(params)
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    upd, _ = opt.update(grads, st, params)
    new = optax.apply_updates(params, upd)
    assert isinstance(new, PdHoldParams)
    np.testing.assert_allclose(np.asarray(new.kp_raw), np.asarray(params.kp_raw) - 0.1)


# ---------------------------------------------------------------------------------------------
def test_registry_builds_pd_hold_and_passes_the_engine_period(pinch):
    ctrl, params = control.make("pd_hold", pinch, None, {"kp": 4.0}, period=0.002)
    assert ctrl.period == 0.002 and ctrl.name == "pd_hold"
    np.testing.assert_allclose(np.asarray(gains(params)[0]), 4.0, rtol=1e-12)
    assert "pd_hold" in control.names()


def test_registry_rejects_unknown_controller_listing_the_valid_ones_closest_first(pinch):
    with pytest.raises(ConfigError, match="controller.name.*'pd_hold'"):
        control.make("pd_hodl", pinch)


def test_registry_rejects_unknown_controller_options_naming_their_path(pinch):
    with pytest.raises(ConfigError, match=r"controller\.params\.kpp.*'kp'"):
        control.make("pd_hold", pinch, None, {"kpp": 1.0})


def test_registered_factories_cannot_be_silently_replaced():
    with pytest.raises(ConfigError, match="already registered"):
        control.register("pd_hold", lambda s, w, c: None)


def test_command_helper_checks_shapes(pinch):
    c = control.command(pinch, tau=jnp.ones(4))
    assert c.ctrl.shape == (0,)
    with pytest.raises(InputError, match="tau"):
        control.command(pinch, tau=jnp.ones(3))


def test_actuation_matrix_maps_motor_and_coupled_joint_torques_by_virtual_work():
    """Two motors with gears 2 and 1 on joints 0 and 2; joint 1 coupled to joint 0 (ratio
    1/3); joint 3 has no motor. ctrl = A tau gives the motor controls whose joint torques do
    the same virtual work."""
    xml = PINCH_XML.replace("</worldbody>", """</worldbody>
  <actuator>
    <motor joint="l_a1" gear="2"/>
    <motor joint="r_a1" gear="1"/>
  </actuator>""")
    sysm = System.from_mjcf(xml, PINCH_SPEC)

    class W:
        meta = {"couplings": [(1, 0, 1.0 / 3.0)]}

    A = control.actuation_matrix(sysm, W())
    tau = np.array([1.0, 0.6, 2.0, 5.0])
    np.testing.assert_allclose(A @ tau, [(1.0 + 0.6 / 3.0) / 2.0, 2.0], rtol=1e-12)
