"""Closed-loop rollouts on the pinch world: randomized batches, reproducibility, the multi-rate
schedule of sensors and sub-controllers, agreement with the MuJoCo C path, and gradients
(finite differences, checkpointing, diverged worlds).

Compilations are shared through module fixtures (one forward batch, two gradients)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sim_worlds import PINCH_SPEC, PINCH_XML, fast_jit

from armhand_jax import System, control
from armhand_jax.control import Command, Stage, multirate, positive, raw_positive
from armhand_jax.errors import ConfigError
from armhand_jax.sim import SimConfig, make_engine, sensor_model, world_keys
from armhand_jax.sim import randomize as rnd
from armhand_jax.sim import sensors as sens
from armhand_jax.sim.validate import compare, run_mujoco

BOX_Z = 7  # qpos index of the box's vertical slide


@pytest.fixture(scope="module")
def pinch():
    return System.from_mjcf(PINCH_XML, PINCH_SPEC)


def _qpos0(system):
    return np.asarray(system.mj_model.key_qpos[0])


# ---------------------------------------------------------------------------------------------
# a two-rate controller: arm PD every 2 ms, finger PD every 4 ms
# ---------------------------------------------------------------------------------------------
def _pd_stage(name, period, idx, n):
    mask = np.zeros(n, bool)
    mask[idx] = True

    def init(p, obs):
        return obs.q, jnp.zeros(n, obs.q.dtype)

    def step(p, q_ref, obs, t, held):
        tau = jnp.where(mask, positive(p["kp"]) * (q_ref - obs.q) - positive(p["kd"]) * obs.qd, 0)
        return q_ref, tau, {"updated": jnp.int32(1)}

    return Stage(name=name, period=period, init=init, step=step)


def two_rate_controller(system):
    n = system.n
    arm = np.concatenate([a.q_index for a in system.arms])
    hand = np.concatenate([f.q_index for f in system.fingers])

    def combine(p, held, obs, t):
        tau = held["arm"] + held["hand"]
        info = {"q": obs.q, "normal_force": obs.normal_force, "object_pos": obs.object_pos}
        return Command(tau=tau, ctrl=jnp.zeros(0, tau.dtype)), info

    ctrl = multirate([_pd_stage("arm", 0.002, arm, n), _pd_stage("hand", 0.004, hand, n)],
                     0.002, combine, name="two_rate")
    g = {"kp": raw_positive(3.0), "kd": raw_positive(0.03)}
    return ctrl, {"arm": g, "hand": g}


N_PERIODS = 25  # 50 ms at 2 ms


@pytest.fixture(scope="module")
def multi(pinch):
    ctrl, params = two_rate_controller(pinch)
    sm = sensor_model(pinch, sens.Noise(), control_period=0.002,
                      periods={"hand_joints": 0.004, "contact_force": 0.005})
    eng = make_engine(pinch, ctrl, sm, SimConfig(log_every=1))
    rc = rnd.RandomizeConfig(link_mass=(0.8, 1.2), object_mass=(0.8, 1.2), friction=(0.8, 1.2),
                             pad_stiffness=(0.9, 1.1))
    models, axes = rnd.randomize(pinch, jax.random.PRNGKey(5), 3, rc)
    f = fast_jit(eng.batched(N_PERIODS, model_axes=axes, jit=False))
    keys = world_keys(0, 3)
    carry, log = f(params, models, _qpos0(pinch), None, keys)
    return dict(eng=eng, params=params, models=models, axes=axes, f=f, keys=keys, carry=carry,
                log=log)


def test_randomized_batch_runs_without_divergence_and_holds_the_box(multi, pinch):
    log, carry = multi["log"], multi["carry"]
    assert not np.asarray(carry.diverged).any() and not np.asarray(log.diverged).any()
    z = np.asarray(log.object_pos[..., 2])
    t = np.asarray(log.t[0])
    free_fall = 0.5 * 9.81 * t**2
    assert np.all(z[:, -1] - z[:, 0] > -0.5 * free_fall[-1])  # friction carries the box
    assert np.all(np.asarray(log.normal_force) > 0.5)    # both pads keep squeezing
    mass = np.asarray(multi["models"].body_mass)
    box = pinch.object_body_id
    assert len(set(np.round(mass[:, box], 12))) == 3     # three different object masses
    assert np.ptp(z[:, -1]) > 1e-6                        # and three different motions


def test_same_seed_reproduces_the_batch_bit_for_bit_and_another_seed_differs(multi, pinch):
    f = multi["f"]
    _, again = f(multi["params"], multi["models"], _qpos0(pinch), None, multi["keys"])
    for a, b in zip(jax.tree_util.tree_leaves(multi["log"]), jax.tree_util.tree_leaves(again),
                    strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    _, other = f(multi["params"], multi["models"], _qpos0(pinch), None, world_keys(1, 3))
    assert not np.array_equal(np.asarray(other.info["q"]), np.asarray(multi["log"].info["q"]))


def test_sensor_channels_and_controller_stages_update_on_their_own_periods(multi, pinch):
    """Arm joints every 2 ms, hand joints every 4 ms, contact forces every 5 ms (samples that
    fall inside a control period are held until the next one), arm stage 2 ms, hand stage 4 ms.
    Noise is on, so a held value repeats exactly and a new sample never does."""
    info = multi["log"].info
    t = np.asarray(multi["log"].t[0])
    ticks = np.round(t / 0.001).astype(int)
    q = np.asarray(info["q"])[0]
    fn = np.asarray(info["normal_force"])[0]
    arm = np.concatenate([a.q_index for a in pinch.arms])
    hand = np.concatenate([f.q_index for f in pinch.fingers])
    changed = lambda x: np.any(x[1:] != x[:-1], axis=tuple(range(1, x.ndim)))  # noqa: E731
    assert np.all(changed(q[:, arm]))
    np.testing.assert_array_equal(changed(q[:, hand]), ticks[1:] % 4 == 0)
    np.testing.assert_array_equal(changed(fn), ticks[1:] // 5 != ticks[:-1] // 5)
    np.testing.assert_array_equal(np.asarray(info["hand"]["updated"])[0], ticks % 4 == 0)
    np.testing.assert_array_equal(np.asarray(info["arm"]["updated"])[0], 1)


def test_mjx_engine_and_mujoco_c_path_agree_on_a_randomized_noisy_world(multi, pinch):
    """World 1 of the batch replayed on MuJoCo C (its randomized parameters written into an
    MjModel): same controller, noise samples and schedule; box within 1e-6 m, pad forces within
    1e-3 relative, every held measurement within 1e-6."""
    w = 1
    mj = rnd.to_mujoco(pinch.mj_model, multi["models"], multi["axes"], w)
    run = run_mujoco(multi["eng"], multi["params"], mj, _qpos0(pinch), None, multi["keys"][w],
                     N_PERIODS)
    one = jax.tree_util.tree_map(lambda x: np.asarray(x)[w], multi["log"])
    dev = compare(one, run.log)
    print("pinch, randomized world 1, MJX vs MuJoCo C:", dev)
    assert dev["object_pos_max"] < 1e-6, dev
    assert dev["normal_force_rel_max"] < 1e-3, dev
    np.testing.assert_allclose(np.asarray(run.log.info["normal_force"]),
                               np.asarray(one.info["normal_force"]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(run.log.info["q"]), np.asarray(one.info["q"]),
                               atol=1e-6)


def test_engine_rejects_periods_that_do_not_fit_the_timestep(pinch):
    ctrl, _ = control.make("pd_hold", pinch, None, {"period": 0.0015})
    with pytest.raises(ConfigError, match="multiple of the physics timestep"):
        make_engine(pinch, ctrl)
    ctrl, _ = control.make("pd_hold", pinch)
    with pytest.raises(ConfigError, match="log_every"):
        make_engine(pinch, ctrl, cfg=SimConfig(log_every=0))


def test_randomize_config_errors_name_the_key_and_valid_parameters():
    with pytest.raises(ConfigError, match=r"randomize\.link_mas.*'link_mass'"):
        rnd.config_from_mapping({"link_mas": [0.9, 1.1]})
    with pytest.raises(ConfigError, match=r"randomize\.friction.*0 < lo <= hi"):
        rnd.config_from_mapping({"friction": [1.2, 0.8]})
    assert rnd.config_from_mapping({"object_mass": 0.1}).object_mass == (0.9, 1.1)


def test_randomize_scales_mass_and_inertia_together_and_is_reproducible(pinch):
    rc = rnd.RandomizeConfig(link_mass=(0.5, 2.0))
    a, axes = rnd.randomize(pinch, jax.random.PRNGKey(0), 4, rc)
    b, _ = rnd.randomize(pinch, jax.random.PRNGKey(0), 4, rc)
    np.testing.assert_array_equal(np.asarray(a.body_mass), np.asarray(b.body_mass))
    m0 = pinch.mj_model
    s = np.asarray(a.body_mass)[:, 1:] / m0.body_mass[1:]  # body 0 is the world
    s = np.concatenate([np.ones((4, 1)), s], axis=1)
    links, objs = rnd._bodies(pinch)
    np.testing.assert_allclose(np.asarray(a.body_inertia)[:, links],
                               s[:, links, None] * m0.body_inertia[links], rtol=1e-12)
    np.testing.assert_array_equal(s[:, objs], 1.0)       # the object is not a link
    assert np.all((s[:, links] >= 0.5) & (s[:, links] <= 2.0)) and np.ptp(s[:, links]) > 0.1
    assert rnd.batched_fields(axes) == ["body_mass", "body_inertia"]
    mj = rnd.to_mujoco(m0, a, axes, 2)
    np.testing.assert_allclose(mj.body_mass, np.asarray(a.body_mass)[2])


# ---------------------------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------------------------
G_PERIODS = 30  # 30 ms at 1 ms


def _grad_fns(pinch):
    """value_and_grad of the final box-height error: over a batch of two worlds with a shared
    gain offset ``s`` (checkpointed periods), and over one world without checkpointing."""
    ctrl, params = control.make("pd_hold", pinch, None, {"kp": 3.0, "kd": 0.03})
    q0 = _qpos0(pinch)
    z0 = float(q0[BOX_Z])

    def world_loss(eng, s, kr, key):
        p = params._replace(kp_raw=kr + s)
        carry, _ = eng.rollout(p, pinch.model, q0, None, key, 1)
        return 1e4 * (carry.data.qpos[BOX_Z] - z0) ** 2, carry.diverged

    eng_ck = make_engine(pinch, ctrl, cfg=SimConfig(log_every=G_PERIODS, checkpoint=True))
    eng_plain = make_engine(pinch, ctrl, cfg=SimConfig(log_every=G_PERIODS, checkpoint=False))

    def batch_loss(s, kp_raw, keys):
        L, div = jax.vmap(lambda kr, k: world_loss(eng_ck, s, kr, k))(kp_raw, keys)
        return jnp.sum(jnp.where(div, 0.0, L)), (L, div)

    f_ck = fast_jit(jax.value_and_grad(batch_loss, argnums=(0, 1), has_aux=True))
    f_plain = fast_jit(jax.value_and_grad(lambda s, kr, k: world_loss(eng_plain, s, kr, k),
                                          argnums=(0, 1), has_aux=True))
    return params, f_ck, f_plain


@pytest.fixture(scope="module")
def grads(pinch):
    params, f_ck, f_plain = _grad_fns(pinch)
    kp_raw = jnp.stack([params.kp_raw, raw_positive(jnp.full(4, 5.0))])
    return dict(params=params, f_ck=f_ck, f_plain=f_plain, kp_raw=kp_raw,
                keys=world_keys(0, 2))


def test_rollout_gradient_wrt_a_gain_matches_central_differences(grads):
    f, kp_raw, keys = grads["f_ck"], grads["kp_raw"], grads["keys"]
    (v, (L, div)), (g_s, g_kp) = f(0.0, kp_raw, keys)
    assert not np.asarray(div).any() and float(v) > 1e-3   # the box moves: the loss is live
    eps = 1e-4
    (vp, _), _ = f(eps, kp_raw, keys)
    (vm, _), _ = f(-eps, kp_raw, keys)
    fd = (float(vp) - float(vm)) / (2 * eps)
    assert abs(float(g_s)) > 1e-3
    np.testing.assert_allclose(float(g_s), fd, rtol=1e-4)
    # the shared gain's gradient is the sum of the per-joint ones
    np.testing.assert_allclose(float(g_s), float(np.sum(np.asarray(g_kp))), rtol=1e-10)


@pytest.mark.slow  # a second gradient compilation without jax.checkpoint: 150 s on 2 cores
def test_rollout_gradient_is_the_same_with_and_without_checkpointing(grads):
    """World 0 of the checkpointed batch against the same world without jax.checkpoint."""
    (_, (L, _)), (_, g_kp) = grads["f_ck"](0.0, grads["kp_raw"], grads["keys"])
    (L0, _), (g_s0, g_kp0) = grads["f_plain"](0.0, grads["kp_raw"][0], grads["keys"][0])
    np.testing.assert_allclose(float(L0), float(L[0]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g_kp0), np.asarray(g_kp)[0], rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(float(g_s0), float(np.sum(np.asarray(g_kp0))), rtol=1e-10)


def test_no_nan_gradient_when_one_world_of_the_batch_diverges(grads):
    """World 1 gets K_p = 1e7 N m/rad at 1 kHz: it explodes within a few steps, is flagged and
    frozen; the batch loss and every gradient stay finite, and world 0's gradient is exactly
    its gradient in the all-good batch (worlds are independent)."""
    f, kp_raw, keys = grads["f_ck"], grads["kp_raw"], grads["keys"]
    bad = kp_raw.at[1].set(raw_positive(jnp.full(4, 1e7)))
    (v, (L, div)), (g_s, g_kp) = f(0.0, bad, keys)
    np.testing.assert_array_equal(np.asarray(div), [False, True])
    for x in (v, L, g_s, g_kp):
        assert np.all(np.isfinite(np.asarray(x)))
    (_, _), (_, g_good) = f(0.0, kp_raw, keys)
    np.testing.assert_allclose(np.asarray(g_kp)[0], np.asarray(g_good)[0], rtol=1e-12)
