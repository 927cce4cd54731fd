"""Sensor models: noise statistics of 4.2, the switch, pad forces, object twist, wrist wrench,
sample-and-hold, and the same measurement from MJX and MuJoCo C data."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from test_sim_worlds import PINCH_SPEC, PINCH_XML

from armhand_jax import System
from armhand_jax.control import Obs
from armhand_jax.errors import ConfigError
from armhand_jax.sim import sensors as sens
from armhand_jax.sim.setup import noise_from_sensors, sensor_periods
from armhand_jax.spatial import quat_conj, quat_mul


@pytest.fixture(scope="module")
def pinch():
    return System.from_mjcf(PINCH_XML, PINCH_SPEC)


def _keyframe_data(m):
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_step1(m, d)
    return d


def _fixed_obs(n=4, nf=2, na=2):
    return Obs(q=jnp.linspace(-0.3, 0.4, n), qd=jnp.linspace(1.0, 2.0, n),
               object_pos=jnp.array([0.1, 0.0, 0.2]),
               object_quat=jnp.array([np.cos(0.2), 0.0, np.sin(0.2), 0.0]),
               object_vel=jnp.arange(6.0), normal_force=jnp.array([2.0, 3.0])[:nf],
               wrist_wrench=jnp.ones((na, 6)), t=jnp.asarray(0.0))


def test_noise_has_the_standard_deviations_of_section_4_2_and_zero_mean(pinch):
    sm = sens.sensor_model(pinch, sens.Noise())
    obs = _fixed_obs()
    N = 4000
    keys = jax.random.split(jax.random.PRNGKey(3), N)
    noisy = jax.jit(jax.vmap(lambda k: sens.add_noise(sm, obs, k)))(keys)
    dq = np.asarray(noisy.q - obs.q)
    dp = np.asarray(noisy.object_pos - obs.object_pos)
    df = np.asarray(noisy.normal_force - obs.normal_force)
    dw = np.asarray(noisy.wrist_wrench - obs.wrist_wrench)
    tol = 4 / np.sqrt(2 * N)  # 4 sigma of a sample standard deviation
    for x, s in ((dq, 5e-4), (dp, 1e-5), (df, 5e-3), (dw[..., :3], 5e-3)):
        np.testing.assert_allclose(x.std(axis=0), s, rtol=tol)
        assert np.all(np.abs(x.mean(axis=0)) < 4 * s / np.sqrt(N))
    # unspecified in the thesis: no noise on velocities, object twist, wrist torque
    assert np.all(np.asarray(noisy.qd) == np.asarray(obs.qd))
    assert np.all(np.asarray(noisy.object_vel) == np.asarray(obs.object_vel))
    assert np.all(dw[..., 3:] == 0)
    # channels draw independent noise: arm joints vs hand joints uncorrelated
    c = np.corrcoef(dq[:, 0], dq[:, 1])[0, 1]
    assert abs(c) < 4 / np.sqrt(N)


def test_orientation_noise_is_a_rotation_of_the_given_std_about_the_plane_normal_only(pinch):
    sm = sens.sensor_model(pinch, sens.noise_from_config(None, planar=True))
    obs = _fixed_obs()
    keys = jax.random.split(jax.random.PRNGKey(4), 3000)
    quats = jax.jit(jax.vmap(lambda k: sens.add_noise(sm, obs, k).object_quat))(keys)
    rel = np.array(jax.vmap(lambda q: quat_mul(q, quat_conj(obs.object_quat)))(quats))
    rel *= np.sign(rel[:, :1])
    np.testing.assert_allclose(np.linalg.norm(np.asarray(quats), axis=1), 1.0, atol=1e-12)
    assert np.abs(rel[:, [1, 3]]).max() < 1e-15        # no rotation off the y axis
    angle = 2 * np.arctan2(rel[:, 2], rel[:, 0])
    np.testing.assert_allclose(angle.std(), 0.01, rtol=4 / np.sqrt(6000))


def test_noise_switch_off_gives_the_exact_measurement(pinch):
    sm = sens.sensor_model(pinch, sens.noise_from_config(False))
    obs = _fixed_obs()
    out = sens.add_noise(sm, obs, jax.random.PRNGKey(0))
    for a, b in zip(out, obs, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    nz = noise_from_sensors({"noise": False, "joint_std": 1e-3}, planar=False)
    assert not nz.enabled and nz.q == 1e-3


def test_pad_normal_force_is_stiffness_times_compression_with_the_axis_sign(pinch):
    """Pinch pads point their slide axis at the box (q = -compression): k dl = 1000 * 2.5 mm
    = 2.5 N each, the same as the spring force MuJoCo C puts on the pad joint."""
    m = pinch.mj_model
    sm = sens.sensor_model(pinch, sens.Noise(enabled=False))
    assert list(sm.pad_sign) == [1.0, 1.0]
    d = _keyframe_data(m)
    raw = sens.raw_from_mujoco(sm, m, d)
    fn = np.asarray(sens.truth(sm, raw, 0.0).normal_force)
    dofs = pinch.pad_dof_adr
    np.testing.assert_allclose(fn, d.qfrc_passive[dofs], rtol=1e-12)
    np.testing.assert_allclose(fn, 2.5, rtol=1e-12)


def test_pad_sign_follows_an_inward_axis_as_in_the_planar_world(pinch):
    xml = PINCH_XML.replace('axis="1 0 0" stiffness', 'axis="-1 0 0" stiffness')
    xml = xml.replace('qpos="0 0 -0.0025 0 0', 'qpos="0 0 0.0025 0 0')
    s2 = System.from_mjcf(xml, PINCH_SPEC)
    sm = sens.sensor_model(s2, sens.Noise(enabled=False))
    assert list(sm.pad_sign) == [-1.0, 1.0]
    d = _keyframe_data(s2.mj_model)
    fn = np.asarray(sens.truth(sm, sens.raw_from_mujoco(sm, s2.mj_model, d), 0.0).normal_force)
    np.testing.assert_allclose(fn, [2.5, 2.5], rtol=1e-12)


def test_object_twist_is_the_body_origin_velocity_of_its_planar_joints(pinch):
    """Box joints slide x, slide z, hinge y at the body origin: v = (qd_x, 0, qd_z),
    w = (0, qd_ry, 0), independent of MuJoCo's com-based cvel the sensor starts from."""
    m = pinch.mj_model
    sm = sens.sensor_model(pinch, sens.Noise(enabled=False))
    d = _keyframe_data(m)
    d.qvel[6:9] = [0.3, -0.2, 1.7]
    d.qvel[0] = 0.5  # the arms move too (the root of cvel's reference point differs)
    mujoco.mj_step1(m, d)
    o = sens.truth(sm, sens.raw_from_mujoco(sm, m, d), 0.0)
    np.testing.assert_allclose(np.asarray(o.object_vel), [0.3, 0, -0.2, 0, 1.7, 0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(o.object_pos), d.xpos[pinch.object_body_id])


FT_XML = """
<mujoco>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="base">
      <joint name="a1" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <body name="palm" pos="0 0 -0.1" euler="0.3 -0.4 0.7">
        <site name="ft" euler="0.2 0.1 -0.5"/>
        <inertial pos="0 0 0" mass="0.4" diaginertia="1e-3 1e-3 1e-3"/>
        <body name="fing" pos="0.05 0.02 -0.03">
          <joint name="f1" type="hinge" axis="0 0 1"/>
          <inertial pos="0 0 0" mass="0.2" diaginertia="1e-4 1e-4 1e-4"/>
          <site name="tip"/>
        </body>
      </body>
    </body>
  </worldbody>
  <sensor>
    <force name="wf" site="ft"/>
    <torque name="wt" site="ft"/>
  </sensor>
</mujoco>
"""


def test_wrist_wrench_in_the_world_frame_carries_the_weight_of_the_hand():
    """A hand hanging at rest below the sensor (joints about z, gravity along -z, so nothing
    moves): the world-frame force is the hand's weight 0.6 * 9.81 N along z, the torque the
    weight's moment about the site, m_f g (r_f x z), whatever the site's orientation."""
    spec = {"arms": [{"name": "arm", "joints": ["a1"], "palm": "palm", "fingers": [
        {"name": "f", "joints": ["f1"], "tip": "tip"}]}]}
    s = System.from_mjcf(FT_XML, spec)
    m = s.mj_model
    sm = sens.sensor_model(s, sens.Noise(enabled=False))
    assert sm.wrist_force_adr[0] >= 0
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    w = np.asarray(sens.truth(sm, sens.raw_from_mujoco(sm, m, d), 0.0).wrist_wrench[0])
    g = 9.81
    np.testing.assert_allclose(np.abs(w[2]), 0.6 * g, rtol=1e-9)
    np.testing.assert_allclose(w[:2], 0.0, atol=1e-9)
    site = d.site_xpos[0]
    r = d.xipos[m.body("fing").id] - site
    moment = np.cross(r, [0.0, 0.0, -0.2 * g])
    np.testing.assert_allclose(np.abs(w[3:]), np.abs(moment), rtol=1e-9, atol=1e-12)
    # sign convention: both parts flip together (the force the hand exerts vs the arm's)
    s_f = np.sign(w[2] / -(0.6 * g))
    np.testing.assert_allclose(w[3:], s_f * moment, rtol=1e-9, atol=1e-12)


def test_sample_and_hold_takes_each_channel_only_when_due(pinch):
    sm = sens.sensor_model(pinch, sens.Noise(enabled=False))
    held = _fixed_obs()
    fresh = jax.tree_util.tree_map(lambda x: x + 1.0, held)
    due = {c: False for c in sens.CHANNELS}
    due["hand_joints"] = True
    due["contact_force"] = jnp.asarray(True)
    out = sens.hold(sm, held, fresh, due)
    arm = sm.arm_mask
    np.testing.assert_array_equal(np.asarray(out.q)[arm], np.asarray(held.q)[arm])
    np.testing.assert_array_equal(np.asarray(out.q)[~arm], np.asarray(fresh.q)[~arm])
    np.testing.assert_array_equal(np.asarray(out.normal_force), np.asarray(fresh.normal_force))
    np.testing.assert_array_equal(np.asarray(out.object_pos), np.asarray(held.object_pos))
    np.testing.assert_array_equal(np.asarray(out.wrist_wrench), np.asarray(held.wrist_wrench))


def test_mjx_and_mujoco_data_give_the_same_noisy_measurement(pinch):
    """Same state, same key: the MJX path and the MuJoCo C path measure the same values (the
    noise is drawn from fold_in(key, tick), not from engine state)."""
    m = pinch.mj_model
    sm = sens.sensor_model(pinch, sens.Noise())
    d = _keyframe_data(m)
    d.qvel[:] = np.linspace(-0.2, 0.3, m.nv)
    mujoco.mj_step1(m, d)
    dx = mjx.put_data(m, d)
    key = jax.random.PRNGKey(11)
    f = jax.jit(lambda raw: sens.sense(sm, raw, None, key, jnp.int32(7), 0.001))
    a = f(sens.raw_from_mujoco(sm, m, d))
    b = f(sens.raw_from_mjx(sm, pinch.model, dx))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-15)
    assert not np.allclose(np.asarray(a.q), d.qpos[pinch.qpos_adr])  # noise is on


def test_sensor_config_errors_name_the_key_and_the_valid_options(pinch):
    with pytest.raises(ConfigError, match=r"sensors\.rates\.contact_force.*multiple"):
        sens.sensor_model(pinch, periods={"contact_force": 0.0015})
    with pytest.raises(ConfigError, match=r"sensors\.rates\.tactil.*'contact_force'"):
        sens.sensor_model(pinch, periods={"tactil": 0.025})
    with pytest.raises(ConfigError, match=r"sensors\.joint_sd.*'joint_std'"):
        noise_from_sensors({"joint_sd": 1e-3}, planar=False)
    with pytest.raises(ConfigError, match="true or false"):
        noise_from_sensors({"noise": "yes"}, planar=False)
    with pytest.raises(ConfigError, match=r"sensors\.q.*>= 0"):
        sens.noise_from_config({"q": -1.0})
    with pytest.raises(ConfigError, match=r"sim\.rates\.tactile"):
        sensor_periods({"tactile": -40})
    with pytest.raises(ConfigError, match="not a sensor of the model"):
        sens.sensor_model(pinch, wrist_sensors={"L": ("nope", "nada")})


def test_rates_in_hz_map_onto_channels_by_their_chapter_5_names():
    p = sensor_periods({"arm": 500, "hand": 100, "tactile": 40, "wrist_ft": 500,
                        "impedance": 200})
    assert p == {"arm_joints": 0.002, "hand_joints": 0.01, "contact_force": 0.025,
                 "wrist_wrench": 0.002}


def test_pad_positions_are_the_pad_spheres_with_noise_and_hold_with_the_contact_forces(pinch):
    m = pinch.mj_model
    d = _keyframe_data(m)
    sm = sens.sensor_model(pinch, sens.Noise())
    obs = sens.truth(sm, sens.raw_from_mujoco(sm, m, d), 0.0)
    for i, f in enumerate(pinch.fingers):
        g = int(sm.pad_geom[i])
        if f.pad_joint_id < 0:
            assert g == -1 and np.all(np.asarray(obs.pad_pos[i]) == 0)
        else:
            assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
            np.testing.assert_allclose(obs.pad_pos[i], d.geom_xpos[g], atol=1e-12)
    # the same fields read from MJX data (the MuJoCo data put on the device)
    raw_x = sens.raw_from_mjx(sm, mjx.put_model(m), mjx.put_data(m, d))
    np.testing.assert_allclose(raw_x.pad_xpos, sens.raw_from_mujoco(sm, m, d).pad_xpos,
                               atol=1e-6)
    keys = jax.random.split(jax.random.PRNGKey(5), 2000)
    noisy = jax.jit(jax.vmap(lambda k: sens.add_noise(sm, obs, k)))(keys)
    dp = np.asarray(noisy.pad_pos - obs.pad_pos)
    np.testing.assert_allclose(dp.std(axis=0), 1e-5, rtol=0.1)
    # held between tactile samples, replaced when the contact-force channel samples
    fresh = obs._replace(pad_pos=obs.pad_pos + 1.0)
    due = {c: False for c in sens.CHANNELS}
    np.testing.assert_array_equal(sens.hold(sm, obs, fresh, due).pad_pos, obs.pad_pos)
    due["contact_force"] = True
    np.testing.assert_array_equal(sens.hold(sm, obs, fresh, due).pad_pos, fresh.pad_pos)
