"""Dynamics (thesis 2.4, 2.5, (2.65), (5.3)) against MuJoCo C's inverse dynamics.

References: ``mj_fullM`` (inertia matrix), ``qfrc_bias`` of ``mj_forward`` (bias and gravity),
``mj_inverse`` + ``mj_applyFT`` (inverse dynamics with contact wrenches, the floating-base hand
on a free joint, a free object), finite differences of ``mj_fullM`` (Christoffel symbols).
Compilation budget: one ``jit(vmap(...))`` bundle per world, one for the wrist wrench, and the
TINY world's bundles for reverse-mode gradients and float32.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from worlds import FLOATING_HAND_XML, SEVEN_ARM_SPEC, SEVEN_ARM_XML, TINY_SPEC, TINY_XML

from armhand_jax import InputError, System
from armhand_jax import dynamics as D
from armhand_jax.spatial import axis_angle_to_quat, quat_to_mat

BATCH = 16
TOL = 1e-9  # float64 agreement with MuJoCo C (the errors measured are ~1e-14)


@pytest.fixture(scope="module")
def seven_arm():
    return System.from_mjcf(SEVEN_ARM_XML, SEVEN_ARM_SPEC)


@pytest.fixture(scope="module")
def tiny():
    return System.from_mjcf(TINY_XML, TINY_SPEC)


@pytest.fixture(scope="module", params=["two_arm", "seven_arm"])
def world(request, two_arm, seven_arm):
    return {"two_arm": two_arm, "seven_arm": seven_arm}[request.param]


# ----- MuJoCo C references -----------------------------------------------------------------------

def _data(system, q, qd=None, qdd=None):
    m = system.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[system.qpos_adr] = q
    if qd is not None:
        d.qvel[system.dof_adr] = qd
    if qdd is not None:
        d.qacc[system.dof_adr] = qdd
    return m, d


def mj_mass(system, q):
    m, d = _data(system, q)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    return M[np.ix_(system.dof_adr, system.dof_adr)]


def mj_bias(system, q, qd):
    m, d = _data(system, q, qd)
    mujoco.mj_forward(m, d)
    return d.qfrc_bias[system.dof_adr].copy()


def mj_tip_jacobians(system, q):
    m, d = _data(system, q)
    mujoco.mj_forward(m, d)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    out = []
    for sid in system.tip_site_ids:
        mujoco.mj_jacSite(m, d, jp, jr, int(sid))
        out.append(np.vstack([jp, jr])[:, system.dof_adr].copy())
    return np.stack(out)


def mj_torques(system, q, qd, qdd, h):
    """Joint torques for (q, qd, qdd) with fingertips pushing the environment with wrenches h:
    MuJoCo's inverse dynamics minus the generalized force of the reaction -h at the tips."""
    m, d = _data(system, q, qd, qdd)
    mujoco.mj_inverse(m, d)
    qf = np.zeros(m.nv)
    for i, sid in enumerate(system.tip_site_ids):
        mujoco.mj_applyFT(m, d, -h[i, :3], -h[i, 3:], d.site_xpos[sid],
                          int(m.site_bodyid[sid]), qf)
    return (d.qfrc_inverse - qf)[system.dof_adr]


def random_state(system, count, seed):
    rng = np.random.default_rng(seed)
    u = lambda *s: rng.uniform(-1.0, 1.0, size=s)
    return (u(count, system.n) * 1.2, u(count, system.n) * 2.0, u(count, system.n) * 3.0,
            u(count, system.n_fingers, 6) * 5.0)


# ----- the per-world bundle ---------------------------------------------------------------------

def _bundle_joint(system, q, qd, qdd, Jc, h):
    jd = D.joint_dynamics(system, q, qd)
    return {"mass": jd.mass, "bias": jd.bias, "gravity": jd.gravity,
            "coriolis": D.coriolis_matrix(system, q, qd),
            "tau": D.inverse_dynamics(system, q, qd, qdd, contact_jac=Jc, contact_wrench=h)}


def _bundle_split(system, q, qd, qdd, Jc, h):
    """The same terms from the single-purpose functions."""
    return {"mass": D.mass_matrix(system, q), "bias": D.bias_forces(system, q, qd),
            "gravity": D.gravity_forces(system, q),
            "coriolis": D.coriolis_matrix(system, q, qd),
            "tau": D.inverse_dynamics(system, q, qd, qdd, contact_jac=Jc, contact_wrench=h)}


_axes = (None, 0, 0, 0, 0, 0)
_batched = {"two_arm": jax.jit(jax.vmap(_bundle_split, in_axes=_axes)),
            "seven_arm": jax.jit(jax.vmap(_bundle_joint, in_axes=_axes))}


def evaluate(system, q, qd, qdd, Jc, h):
    args = [np.asarray(a, dtype=np.float64) for a in (q, qd, qdd, Jc, h)]
    count, outs = len(args[0]), []
    for i in range(0, count, BATCH):
        chunk = [a[i:i + BATCH] for a in args]
        k = len(chunk[0])
        chunk = [np.concatenate([c, np.zeros((BATCH - k,) + c.shape[1:])]) for c in chunk]
        out = _batched["two_arm" if system.n == 19 else "seven_arm"](system,
                                                                     *map(jnp.asarray, chunk))
        outs.append(jax.tree.map(lambda x, k=k: np.asarray(x[:k]), out))
    return jax.tree.map(lambda *x: np.concatenate(x), *outs)


FD_H = 1e-6


@pytest.fixture(scope="module")
def world_eval(world):
    """Bundle outputs at random states; then at q +- h qd for each of them (for dB/dt)."""
    q, qd, qdd, h = random_state(world, 4, seed=world.n)
    Jc = np.stack([mj_tip_jacobians(world, x) for x in q])
    qs = np.concatenate([q, q + FD_H * qd, q - FD_H * qd])
    rep = lambda a: np.concatenate([a, a, a])
    out = evaluate(world, qs, rep(qd), rep(qdd), rep(Jc), rep(h))
    return (q, qd, qdd, Jc, h), out


def test_mass_matrix_matches_mj_full_m_and_is_symmetric_positive_definite(world, world_eval):
    (q, *_), out = world_eval
    err = max(np.abs(out["mass"][i] - mj_mass(world, q[i])).max() for i in range(len(q)))
    assert err < TOL, err
    for B in out["mass"][:len(q)]:
        np.testing.assert_array_equal(B, B.T)
        assert np.linalg.eigvalsh(B).min() > 1e-6


def test_mass_matrix_includes_the_armature(world, world_eval):
    (q, *_), out = world_eval
    m = world.mj_model
    arm = m.dof_armature[world.dof_adr].copy()
    assert world.n == 19 or arm[:7].min() > 0  # the seven_arm world has armature
    saved = m.dof_armature.copy()
    try:
        m.dof_armature[:] = 0
        bare = mj_mass(world, q[0])
    finally:
        m.dof_armature[:] = saved
    np.testing.assert_allclose(out["mass"][0] - bare, np.diag(arm), atol=TOL)


def test_bias_and_gravity_match_mujoco_qfrc_bias(world, world_eval):
    (q, qd, *_), out = world_eval
    err_b = max(np.abs(out["bias"][i] - mj_bias(world, q[i], qd[i])).max() for i in range(len(q)))
    err_g = max(np.abs(out["gravity"][i] - mj_bias(world, q[i], 0 * qd[i])).max()
                for i in range(len(q)))
    assert err_b < TOL and err_g < TOL, (err_b, err_g)


def test_coriolis_matrix_is_built_from_the_christoffel_symbols_of_mujocos_mass_matrix(
        world, world_eval):
    (q, qd, *_), out = world_eval
    n, h = world.n, 1e-5
    for i in range(2):
        dB = np.stack([(mj_mass(world, q[i] + h * e) - mj_mass(world, q[i] - h * e)) / (2 * h)
                       for e in np.eye(n)], axis=-1)  # dB[a, b, k] = d b_ab / d q_k
        C_ref = 0.5 * (np.einsum("abk,k->ab", dB, qd[i]) + np.einsum("akb,k->ab", dB, qd[i])
                       - np.einsum("bka,k->ab", dB, qd[i]))
        err = np.abs(out["coriolis"][i] - C_ref).max()
        assert err < 1e-7, err


def test_bdot_minus_2c_is_skew_symmetric(world, world_eval):
    (q, qd, *_), out = world_eval
    k = len(q)
    for i in range(k):
        Bdot = (out["mass"][k + i] - out["mass"][2 * k + i]) / (2 * FD_H)
        N = Bdot - 2 * out["coriolis"][i]
        assert np.abs(N + N.T).max() < 1e-7
        assert np.abs(N).max() > 1e-3  # not trivially zero


def test_coriolis_times_velocity_plus_gravity_equals_mujoco_bias(world, world_eval):
    (q, qd, *_), out = world_eval
    for i in range(len(q)):
        Cqd_g = out["coriolis"][i] @ qd[i] + out["gravity"][i]
        assert np.abs(Cqd_g - mj_bias(world, q[i], qd[i])).max() < TOL


def test_inverse_dynamics_matches_mj_inverse_with_fingertip_contact_wrenches(world, world_eval):
    (q, qd, qdd, Jc, h), out = world_eval
    err = max(np.abs(out["tau"][i] - mj_torques(world, q[i], qd[i], qdd[i], h[i])).max()
              for i in range(len(q)))
    assert err < TOL, err
    # the contact term matters: without it MuJoCo's torques differ
    free = mj_torques(world, q[0], qd[0], qdd[0], 0 * h[0])
    assert np.abs(out["tau"][0] - free).max() > 1e-2


# ----- the floating-base hand (2.5), (5.3) -----------------------------------------------------

_wrist = jax.jit(jax.vmap(
    lambda s, q, qd, qdd, v, a, h: (D.wrist_wrench(s, "arm", q, qd, qdd, v, a, h),
                                    D.wrist_wrench_static(s, "arm", q, h)),
    in_axes=(None, 0, 0, 0, 0, 0, 0)))


def floating_hand_wrench(system, q, qd, qdd, v_a, a_a, h):
    """h_a from MuJoCo's inverse dynamics of the same hand on a free joint: minus the wrench
    the free joint must apply (force; torque about the palm origin, world frame)."""
    mf = mujoco.MjModel.from_xml_string(FLOATING_HAND_XML)
    df = mujoco.MjData(mf)
    m, d = _data(system, q)
    mujoco.mj_kinematics(m, d)
    palm = system.arms[0].palm_body_id
    p, R = d.xpos[palm].copy(), d.xmat[palm].reshape(3, 3).copy()
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.reshape(-1))
    df.qpos[:3], df.qpos[3:7] = p, quat
    df.qvel[:3], df.qvel[3:6] = v_a[:3], R.T @ v_a[3:]   # free joint: local angular velocity
    df.qacc[:3], df.qacc[3:6] = a_a[:3], R.T @ a_a[3:]
    for k, name in enumerate(system.joint_names):
        j = mujoco.mj_name2id(mf, mujoco.mjtObj.mjOBJ_JOINT, name)
        if j < 0:
            continue  # an arm joint
        df.qpos[mf.jnt_qposadr[j]] = q[k]
        df.qvel[mf.jnt_dofadr[j]] = qd[k]
        df.qacc[mf.jnt_dofadr[j]] = qdd[k]
    mujoco.mj_inverse(mf, df)
    qf = np.zeros(mf.nv)
    for i, f in enumerate(system.arms[0].fingers):
        sid = mujoco.mj_name2id(mf, mujoco.mjtObj.mjOBJ_SITE, f.tip)
        mujoco.mj_applyFT(mf, df, -h[i, :3], -h[i, 3:], df.site_xpos[sid],
                          int(mf.site_bodyid[sid]), qf)
    gen = df.qfrc_inverse[:6] - qf[:6]
    return -np.concatenate([gen[:3], R @ gen[3:]])


@pytest.fixture(scope="module")
def wrist_eval(seven_arm):
    rng = np.random.default_rng(7)
    count = 6
    q, qd, qdd, h = random_state(seven_arm, count, seed=70)
    v, a = rng.normal(size=(count, 6)), rng.normal(size=(count, 6)) * 3
    h[1] = 0.0
    v[2], a[2], qd[2], qdd[2] = 0.0, 0.0, 0.0, 0.0  # the hand at rest
    out = jax.tree.map(np.asarray, _wrist(seven_arm, *map(jnp.asarray, (q, qd, qdd, v, a, h))))
    return (q, qd, qdd, v, a, h), out


def test_wrist_wrench_matches_mj_inverse_of_the_hand_on_a_free_joint(seven_arm, wrist_eval):
    (q, qd, qdd, v, a, h), (h_a, _) = wrist_eval
    err = max(np.abs(h_a[i] - floating_hand_wrench(seven_arm, q[i], qd[i], qdd[i], v[i], a[i],
                                                   h[i])).max() for i in range(len(q)))
    assert err < TOL, err


def test_static_wrist_wrench_matches_mj_inverse_at_rest_and_the_hands_weight(
        seven_arm, wrist_eval):
    (q, qd, qdd, v, a, h), (h_a, h_static) = wrist_eval
    z = np.zeros(6)
    for i in range(len(q)):
        ref = floating_hand_wrench(seven_arm, q[i], 0 * qd[i], 0 * qdd[i], z, z, h[i])
        assert np.abs(h_static[i] - ref).max() < TOL
    np.testing.assert_allclose(h_static[2], h_a[2], atol=1e-12)  # at rest: the same wrench
    # no contact: the weight of the hand, hanging from the palm origin
    m, d = _data(seven_arm, q[1])
    mujoco.mj_forward(m, d)
    palm = seven_arm.arms[0].palm_body_id
    mass, com = m.body_subtreemass[palm], d.subtree_com[palm]
    weight = mass * m.opt.gravity
    np.testing.assert_allclose(h_static[1], np.concatenate(
        [weight, np.cross(com - d.xpos[palm], weight)]), atol=1e-12)


def test_coordinates_outside_q_are_held_at_qpos_ref(seven_arm):
    # the thumb's passive pad (not in q) pushed out by 5 mm moves the hand's centre of mass
    m = seven_arm.mj_model
    pad = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "t_pad")
    qpos_ref = m.qpos0.copy()
    qpos_ref[m.jnt_qposadr[pad]] = 0.005
    q = random_state(seven_arm, 1, seed=9)[0][0]
    got = np.asarray(D.wrist_wrench_static(seven_arm, "arm", jnp.asarray(q),
                                           qpos_ref=jnp.asarray(qpos_ref)))
    d = mujoco.MjData(m)
    d.qpos[:] = qpos_ref
    d.qpos[seven_arm.qpos_adr] = q
    mujoco.mj_forward(m, d)
    palm = seven_arm.arms[0].palm_body_id
    weight = m.body_subtreemass[palm] * m.opt.gravity
    ref = np.concatenate([weight, np.cross(d.subtree_com[palm] - d.xpos[palm], weight)])
    np.testing.assert_allclose(got, ref, atol=1e-12)
    at_rest = np.asarray(D.wrist_wrench_static(seven_arm, "arm", jnp.asarray(q)))
    assert np.abs(got - at_rest).max() > 1e-6


# ----- object dynamics (2.65) --------------------------------------------------------------------

_object = jax.jit(jax.vmap(D.object_dynamics, in_axes=(None, None, 0, 0)))


def test_object_dynamics_matches_mj_inverse_of_a_free_body(seven_arm):
    m = seven_arm.mj_model
    d = mujoco.MjData(m)
    body = seven_arm.object_body_id
    jnt = int(m.body_jntadr[body])
    qa, va = int(m.jnt_qposadr[jnt]), int(m.jnt_dofadr[jnt])
    rng = np.random.default_rng(3)
    Rs, vs, refs, accs = [], [], [], []
    for _ in range(5):
        quat = rng.normal(size=4)
        d.qpos[:] = m.qpos0
        d.qpos[qa + 3:qa + 7] = quat / np.linalg.norm(quat)
        d.qvel[:], d.qacc[:] = 0, 0
        d.qvel[va:va + 6] = rng.normal(size=6) * 2
        d.qacc[va:va + 6] = rng.normal(size=6) * 2
        mujoco.mj_inverse(m, d)
        R = d.xmat[body].reshape(3, 3)
        Ri = d.ximat[body].reshape(3, 3).copy()  # frame of the principal inertia
        w, dw = R @ d.qvel[va + 3:va + 6], R @ d.qacc[va + 3:va + 6]
        vs.append(np.concatenate([d.qvel[va:va + 3], w]))
        accs.append(np.concatenate([d.qacc[va:va + 3], dw]))
        refs.append(np.concatenate([d.qfrc_inverse[va:va + 3], R @ d.qfrc_inverse[va + 3:va + 6]]))
        Rs.append(Ri)
    B, c, g = map(np.asarray, _object(float(m.body_mass[body]), m.body_inertia[body],
                                      jnp.asarray(np.stack(Rs)), jnp.asarray(np.stack(vs))))
    lhs = np.einsum("bij,bj->bi", B, np.stack(accs)) + c + g
    assert np.abs(lhs - np.stack(refs)).max() < TOL
    assert np.abs(c).max() > 1e-4  # the gyroscopic term is exercised


# ----- every public function under jit, vmap, grad and float32 (TINY world) ----------------------

def _split(x):
    """Flat input vector -> (q, qd, qdd, palm twist, palm accel, contact wrench, object twist)."""
    return x[0:3], x[3:6], x[6:9], x[9:15], x[15:21], x[21:27].reshape(1, 6), x[27:33]


def _outputs(system, x, Jc, every=True):
    """Every public dynamics function; with ``every=False`` only those with distinct code
    (the single-purpose ``mass_matrix``, ``bias_forces``, ``gravity_forces`` and
    ``mass_matrix_derivative`` run the same code as ``joint_dynamics`` and ``coriolis_matrix``)."""
    q, qd, qdd, v_a, a_a, h, v_o = _split(x)
    B_o, c_o, g_o = D.object_dynamics(0.2, jnp.array([1e-3, 2e-3, 3e-3]),
                                      quat_to_mat(axis_angle_to_quat(v_o[3:])), v_o)
    out = {
        "jd": tuple(D.joint_dynamics(system, q, qd)),
        "coriolis": D.coriolis_matrix(system, q, qd),
        "tau_c": D.inverse_dynamics(system, q, qd, qdd, contact_jac=Jc, contact_wrench=h),
        "wrist": D.wrist_wrench(system, 0, q, qd, qdd, v_a, a_a, h),
        "wrist_static": D.wrist_wrench_static(system, 0, q, h),
        "object": (B_o, c_o, g_o),
    }
    if every:
        out.update({
            "mass": D.mass_matrix(system, q), "dmass": D.mass_matrix_derivative(system, q),
            "bias": D.bias_forces(system, q, qd), "gravity": D.gravity_forces(system, q),
            "tau": D.inverse_dynamics(system, q, qd, qdd)})
    return out


def _weighted(out, xp):
    vals = []
    for key in sorted(out):
        vals.append(sum(xp.sum(x * xp.sin(1.0 + xp.arange(x.size).reshape(x.shape)))
                        for x in jax.tree.leaves(out[key])))
    return xp.stack(vals)


def _total(system, x, Jc):
    out = _outputs(system, x, Jc, every=False)
    return jnp.sum(_weighted(out, jnp)), out


_tiny64 = jax.jit(jax.value_and_grad(_total, argnums=1, has_aux=True))
_tiny32 = jax.jit(jax.vmap(_outputs, in_axes=(None, 0, None)))


@pytest.fixture(scope="module")
def tiny_eval(tiny):
    rng = np.random.default_rng(12)
    x = rng.uniform(-1, 1, (2, 33))
    Jc = jnp.asarray(mj_tip_jacobians(tiny, x[0, :3]))
    d = rng.normal(size=33)
    h = 1e-6
    (_, out), grad = jax.tree.map(np.asarray, _tiny64(tiny, jnp.asarray(x[0]), Jc))
    vals = [float(_tiny64(tiny, jnp.asarray(x[0] + s * h * d), Jc)[0][0]) for s in (1, -1)]
    return x, np.asarray(Jc), d, h, grad, out, vals


def test_every_dynamics_function_under_jit_matches_mujoco_c(tiny, tiny_eval):
    x, Jc, _, _, _, out, _ = tiny_eval
    q, qd, qdd, v_a, a_a, h, v_o = _split(x[0])
    M, b, g = mj_mass(tiny, q), mj_bias(tiny, q, qd), mj_bias(tiny, q, 0 * qd)
    pairs = [(out["jd"][0], M), (out["jd"][1], b), (out["jd"][2], g),
             (out["coriolis"] @ qd + g, b), (out["tau_c"], mj_torques(tiny, q, qd, qdd, h))]
    for got, want in pairs:
        np.testing.assert_allclose(got, want, atol=TOL, rtol=0)
    B_o, c_o, g_o = out["object"]
    assert B_o.shape == (6, 6) and c_o.shape == (6,) and g_o.shape == (6,)
    np.testing.assert_allclose(g_o, [0, 0, 0.2 * 9.81, 0, 0, 0], atol=1e-12)
    # the static wrist wrench of the one-finger hand: its weight and the contact wrench
    m, d = _data(tiny, q)
    mujoco.mj_forward(m, d)
    palm, tip = tiny.arms[0].palm_body_id, int(tiny.tip_site_ids[0])
    wgt = m.body_subtreemass[palm] * m.opt.gravity
    o = d.xpos[palm]
    ref = -np.concatenate([h[0, :3] - wgt, h[0, 3:] + np.cross(d.site_xpos[tip] - o, h[0, :3])
                           - np.cross(d.subtree_com[palm] - o, wgt)])
    np.testing.assert_allclose(out["wrist_static"], ref, atol=1e-12)
    assert out["wrist"].shape == (6,)


def test_every_dynamics_function_has_gradients_that_match_finite_differences(tiny_eval):
    _, _, d, h, grad, _, vals = tiny_eval
    assert np.all(np.isfinite(grad))
    fd = (vals[0] - vals[1]) / (2 * h)
    assert abs(grad @ d - fd) < 1e-6 * max(1.0, abs(fd)), (grad @ d, fd)


def test_every_dynamics_function_under_vmap_runs_in_float32(tiny, tiny_eval):
    x, Jc, _, _, _, out64, _ = tiny_eval
    to32 = lambda y: y.astype(jnp.float32) if jnp.issubdtype(y.dtype, jnp.floating) else y
    tiny32 = tiny.with_model(jax.tree.map(to32, tiny.model))
    out = jax.tree.map(np.asarray, _tiny32(tiny32, jnp.asarray(x, jnp.float32),
                                           jnp.asarray(Jc, jnp.float32)))
    for key, val in out.items():
        assert all(y.dtype == np.float32 and y.shape[0] == 2 and np.all(np.isfinite(y))
                   for y in jax.tree.leaves(val)), key
    for key in out64:
        for got, want in zip(jax.tree.leaves(out[key]), jax.tree.leaves(out64[key]), strict=True):
            scale = max(1.0, np.abs(want).max())
            np.testing.assert_allclose(got[0], want, atol=1e-4 * scale, rtol=1e-4)
    # the single-purpose functions, against MuJoCo C at float32 accuracy
    q, qd, qdd, _, _, h, _ = _split(x[0])
    M, b = mj_mass(tiny, q), mj_bias(tiny, q, qd)
    hb = 1e-6
    dB = np.stack([(mj_mass(tiny, q + hb * e) - mj_mass(tiny, q - hb * e)) / (2 * hb)
                   for e in np.eye(3)], axis=-1)
    for got, want in ((out["mass"][0], M), (out["bias"][0], b), (out["dmass"][0][0], M),
                      (out["dmass"][1][0], dB), (out["gravity"][0], mj_bias(tiny, q, 0 * qd)),
                      (out["tau"][0], mj_torques(tiny, q, qd, qdd, 0 * h))):
        np.testing.assert_allclose(got, want, atol=1e-4 * max(1.0, np.abs(want).max()))


# ----- bad input ----------------------------------------------------------------------------------

def test_raises_if_velocity_has_the_wrong_shape(two_arm):
    with pytest.raises(InputError, match=r"qd must have shape \(19,\)"):
        D.bias_forces(two_arm, jnp.zeros(19), jnp.zeros(7))


def test_raises_if_contact_jacobian_and_wrench_do_not_fit(two_arm):
    z = jnp.zeros(19)
    with pytest.raises(InputError, match="give both or neither"):
        D.inverse_dynamics(two_arm, z, z, z, contact_jac=jnp.zeros((5, 6, 19)))
    with pytest.raises(InputError, match="contact_jac must have shape"):
        D.inverse_dynamics(two_arm, z, z, z, contact_jac=jnp.zeros((6, 18)),
                           contact_wrench=jnp.zeros(6))
    with pytest.raises(InputError, match="30 rows"):
        D.inverse_dynamics(two_arm, z, z, z, contact_jac=jnp.zeros((5, 6, 19)),
                           contact_wrench=jnp.zeros((4, 6)))


def test_raises_if_wrist_inputs_have_the_wrong_shape(two_arm):
    z = jnp.zeros(19)
    with pytest.raises(InputError, match=r"palm_twist must have shape \(6,\)"):
        D.wrist_wrench(two_arm, "A", z, z, z, jnp.zeros(3), jnp.zeros(6))
    with pytest.raises(InputError, match=r"contact_wrench must have shape \(2, 6\) for arm 'A'"):
        D.wrist_wrench_static(two_arm, "A", z, contact_wrench=jnp.zeros((3, 6)))
    with pytest.raises(InputError, match="unknown arm 'C'"):
        D.wrist_wrench_static(two_arm, "C", z)


def test_raises_if_object_inputs_have_the_wrong_shape():
    with pytest.raises(InputError, match="object_dynamics takes"):
        D.object_dynamics(1.0, jnp.ones(3), jnp.eye(3), jnp.zeros(3))
