"""Kinematics (thesis 2.1, (3.40)) against MuJoCo C, finite differences and closed forms.

Compilation budget: each world compiles one ``jit(vmap(...))`` bundle of the kinematics
(evaluated for many q at a fixed batch size), and the TINY world compiles the bundles that put
every public function under jit + vmap + reverse-mode gradients and float32.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from worlds import SEVEN_ARM_SPEC, SEVEN_ARM_XML, TINY_SPEC, TINY_XML

from armhand_jax import InputError, System
from armhand_jax import kinematics as K

BATCH = 40
TOL = 1e-10  # float64 agreement with MuJoCo C


@pytest.fixture(scope="module")
def seven_arm():
    return System.from_mjcf(SEVEN_ARM_XML, SEVEN_ARM_SPEC)


@pytest.fixture(scope="module")
def tiny():
    return System.from_mjcf(TINY_XML, TINY_SPEC)


@pytest.fixture(scope="module", params=["two_arm", "seven_arm"])
def world(request, two_arm, seven_arm):
    return {"two_arm": two_arm, "seven_arm": seven_arm}[request.param]


# ----- the per-world bundle: one compilation, many q ------------------------------------------

def _bundle(system, q):
    k = K.forward_kinematics(system, q)
    out = k._asdict()
    out.pop("data")
    out["manip"] = K.manipulability(system, None, kin=k)
    arm_jac = [K.arm_jacobian(system, None, i, kin=k) for i in range(len(system.arms))]
    fjp = [K.finger_jacobian_palm(system, None, j, kin=k) for j in range(system.n_fingers)]
    out["arm_jac"] = arm_jac
    out["finger_jac_palm"] = fjp
    out["chain_jac"] = [K.finger_chain_jacobian(system, None, j, kin=k)
                        for j in range(system.n_fingers)]
    out["composed"] = [
        K.compose_finger_jacobian(arm_jac[f.arm], fjp[j], k.palm_rot[f.arm],
                                  k.tip_pos[j] - k.palm_pos[f.arm])
        for j, f in enumerate(system.fingers)]
    return out


_batched = jax.jit(jax.vmap(_bundle, in_axes=(None, 0)))


def evaluate(system, qs):
    """Run the bundle over (B, n) configurations in chunks of the fixed size BATCH."""
    qs = np.asarray(qs, dtype=np.float64)
    outs = []
    for i in range(0, len(qs), BATCH):
        chunk = qs[i:i + BATCH]
        pad = np.zeros((BATCH - len(chunk), qs.shape[1]))
        out = _batched(system, jnp.asarray(np.concatenate([chunk, pad])))
        outs.append(jax.tree.map(lambda x, m=len(chunk): np.asarray(x[:m]), out))
    return jax.tree.map(lambda *x: np.concatenate(x), *outs)


def random_q(system, count, seed):
    return np.random.default_rng(seed).uniform(-1.2, 1.2, size=(count, system.n))


def mujoco_reference(system, q):
    """Frames and Jacobians (q columns) from MuJoCo C at one configuration."""
    m = system.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[system.qpos_adr] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    ref = {"tip_pos": d.site_xpos[system.tip_site_ids].copy(),
           "tip_rot": d.site_xmat[system.tip_site_ids].reshape(-1, 3, 3).copy(),
           "palm_pos": d.xpos[system.palm_body_ids].copy(),
           "palm_rot": d.xmat[system.palm_body_ids].reshape(-1, 3, 3).copy()}
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    tips = []
    for sid in system.tip_site_ids:
        mujoco.mj_jacSite(m, d, jp, jr, int(sid))
        tips.append(np.vstack([jp, jr])[:, system.dof_adr].copy())
    palms = []
    for bid in system.palm_body_ids:
        mujoco.mj_jacBody(m, d, jp, jr, int(bid))
        palms.append(np.vstack([jp, jr])[:, system.dof_adr].copy())
    ref["tip_jac"], ref["palm_jac"] = np.stack(tips), np.stack(palms)
    return ref


@pytest.fixture(scope="module")
def random_eval(world):
    qs = random_q(world, 6, seed=world.n)
    return qs, evaluate(world, qs)


# ----- frames and Jacobians against MuJoCo C ----------------------------------------------------

def test_fingertip_and_palm_frames_match_mujoco_c(world, random_eval):
    qs, out = random_eval
    worst = {}
    for i, q in enumerate(qs):
        ref = mujoco_reference(world, q)
        for key in ("tip_pos", "tip_rot", "palm_pos", "palm_rot"):
            worst[key] = max(worst.get(key, 0.0), np.abs(out[key][i] - ref[key]).max())
    assert max(worst.values()) < TOL, worst


def test_jacobians_match_mj_jac_site_and_mj_jac_body(world, random_eval):
    qs, out = random_eval
    err_tip = err_palm = 0.0
    for i, q in enumerate(qs):
        ref = mujoco_reference(world, q)
        err_tip = max(err_tip, np.abs(out["tip_jac"][i] - ref["tip_jac"]).max())
        err_palm = max(err_palm, np.abs(out["palm_jac"][i] - ref["palm_jac"]).max())
    assert err_tip < TOL and err_palm < TOL, (err_tip, err_palm)


def _rotvec_world(R_plus, R_minus):
    """World-frame rotation vector taking R_minus to R_plus, via MuJoCo's quaternion difference."""
    qp, qm, res = np.zeros(4), np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(qp, R_plus.reshape(-1))
    mujoco.mju_mat2Quat(qm, R_minus.reshape(-1))
    mujoco.mju_subQuat(res, qp, qm)  # local frame of R_minus
    return R_minus @ res


FD_H = 1e-6


@pytest.fixture(scope="module")
def fd_eval(world):
    """Bundle outputs at a base q and at q +- h e_k for every joint k."""
    q0 = random_q(world, 1, seed=100 + world.n)[0]
    eye = np.eye(world.n)
    qs = np.concatenate([q0[None], q0 + FD_H * eye, q0 - FD_H * eye])
    return q0, evaluate(world, qs)


def test_jacobians_match_finite_differences_of_positions_and_rotations(world, fd_eval):
    _, out = fd_eval
    n = world.n
    J = out["tip_jac"][0]
    Jp = out["palm_jac"][0]
    err = 0.0
    for k in range(n):
        plus, minus = 1 + k, 1 + n + k
        dp = (out["tip_pos"][plus] - out["tip_pos"][minus]) / (2 * FD_H)
        err = max(err, np.abs(dp - J[:, :3, k]).max())
        dpp = (out["palm_pos"][plus] - out["palm_pos"][minus]) / (2 * FD_H)
        err = max(err, np.abs(dpp - Jp[:, :3, k]).max())
        for i in range(world.n_fingers):
            w = _rotvec_world(out["tip_rot"][plus][i], out["tip_rot"][minus][i]) / (2 * FD_H)
            err = max(err, np.abs(w - J[i, 3:, k]).max())
        for a in range(len(world.arms)):
            w = _rotvec_world(out["palm_rot"][plus][a], out["palm_rot"][minus][a]) / (2 * FD_H)
            err = max(err, np.abs(w - Jp[a, 3:, k]).max())
    assert err < 1e-7, err


def test_finger_jacobian_in_palm_frame_matches_finite_differences_of_the_relative_frame(
        world, fd_eval):
    _, out = fd_eval
    n = world.n
    err = 0.0
    for j, f in enumerate(world.fingers):
        Jf = out["finger_jac_palm"][j][0]
        assert Jf.shape == (6, len(f.joints))
        for c, k in enumerate(f.q_index):
            rel = []
            for row in (1 + k, 1 + n + k):
                Ra, oa = out["palm_rot"][row][f.arm], out["palm_pos"][row][f.arm]
                rel.append((Ra.T @ (out["tip_pos"][row][j] - oa), Ra.T @ out["tip_rot"][row][j]))
            dp = (rel[0][0] - rel[1][0]) / (2 * FD_H)
            w = _rotvec_world(rel[0][1], rel[1][1]) / (2 * FD_H)  # in palm coordinates
            err = max(err, np.abs(dp - Jf[:3, c]).max(), np.abs(w - Jf[3:, c]).max())
    assert err < 1e-7, err


def test_arm_jacobian_is_the_palm_jacobian_over_the_arms_joints(world, random_eval):
    qs, out = random_eval
    ref = mujoco_reference(world, qs[0])
    for a, arm in enumerate(world.arms):
        assert out["arm_jac"][a][0].shape == (6, len(arm.joints))
        np.testing.assert_allclose(out["arm_jac"][a][0], ref["palm_jac"][a][:, arm.q_index],
                                   atol=TOL, rtol=0)


def test_composed_finger_jacobian_equals_the_direct_jacobian(world, random_eval):
    _, out = random_eval
    err = 0.0
    for j, f in enumerate(world.fingers):
        cols = np.concatenate([world.arms[f.arm].q_index, f.q_index])
        err = max(err, np.abs(out["composed"][j] - out["chain_jac"][j]).max(),
                  np.abs(out["chain_jac"][j] - out["tip_jac"][:, j][:, :, cols]).max())
        others = np.setdiff1d(np.arange(world.n), cols)
        assert np.all(out["tip_jac"][:, j][:, :, others] == 0.0)
    assert err < 1e-12, err
    # the arm block is the twist transfer G_a^T(o_fa) of the palm Jacobian: not an identity
    assert np.abs(out["composed"][0][0][:3, 0] - out["arm_jac"][0][0][:3, 0]).max() > 1e-3


# ----- manipulability (3.40) ----------------------------------------------------------------------

def test_manipulability_is_the_product_of_singular_values_of_the_chain_jacobian(
        world, random_eval):
    qs, out = random_eval
    err = 0.0
    for i, q in enumerate(qs):
        ref = mujoco_reference(world, q)
        for j, f in enumerate(world.fingers):
            cols = np.concatenate([world.arms[f.arm].q_index, f.q_index])
            sv = np.linalg.svd(ref["tip_jac"][j][:, cols], compute_uv=False)
            err = max(err, abs(out["manip"][i][j] - np.prod(sv)) / max(np.prod(sv), 1e-300))
    assert err < 1e-9, err


def test_the_stretched_seven_joint_arm_is_singular_for_its_middle_finger(seven_arm):
    out = evaluate(seven_arm, np.zeros((1, seven_arm.n)))
    assert out["manip"][0][0] < 1e-12  # the 6 x 10 chain Jacobian has rank 3 there
    assert evaluate(seven_arm, random_q(seven_arm, 1, seed=4))["manip"][0][0] > 1e-4


# ----- every public function under jit, vmap, grad and float32 (TINY world) ----------------------

def _core_outputs(system, q):
    """Every public kinematics function that can share one kinematics pass (``kin=``)."""
    k = K.forward_kinematics(system, q)
    J_a = K.arm_jacobian(system, None, "arm", kin=k)
    J_f = K.finger_jacobian_palm(system, None, "f", kin=k)
    return {
        "fk_tip_pos": k.tip_pos, "fk_tip_rot": k.tip_rot, "fk_tip_jac": k.tip_jac,
        "fk_palm_pos": k.palm_pos, "fk_palm_rot": k.palm_rot, "fk_palm_jac": k.palm_jac,
        "arm_jac": J_a, "finger_jac_palm": J_f,
        "chain_jac": K.finger_chain_jacobian(system, None, 0, kin=k),
        "composed": K.compose_finger_jacobian(J_a, J_f, k.palm_rot[0],
                                              k.tip_pos[0] - k.palm_pos[0]),
        "manip": K.manipulability(system, None, kin=k),
        "manip_pos": K.manipulability(system, None, rows=(0, 2), kin=k),
        "site_jac": K.site_jacobian(system, k.data, int(system.tip_site_ids[0])),
        "point_jac": K.point_jacobian(system, k.data, k.data.xipos[2], 2),
    }


def _all_outputs(system, q):
    """The core outputs plus the single-purpose wrappers (each its own kinematics pass)."""
    out = _core_outputs(system, q)
    out["tip_frames"] = K.fingertip_frames(system, q)
    out["palm_frames"] = K.palm_frames(system, q)
    out["tip_jac"] = K.fingertip_jacobians(system, q)
    out["palm_jac"] = K.palm_jacobians(system, q)
    out["mjx_xpos"] = K.mjx_kinematics(system, q).xpos
    return out


def _weighted(out, xp):
    """One weighted scalar per public function (fixed weights), with numpy or jax.numpy."""
    vals = []
    for key in sorted(out):
        vals.append(sum(xp.sum(x * xp.sin(1.0 + xp.arange(x.size).reshape(x.shape)))
                        for x in jax.tree.leaves(out[key])))
    return xp.stack(vals)


def _scalars(system, q):
    out = _core_outputs(system, q)
    return _weighted(out, jnp), out


_tiny64 = jax.jit(jax.vmap(jax.jacrev(_scalars, argnums=1, has_aux=True), in_axes=(None, 0)))
_tiny32 = jax.jit(jax.vmap(_all_outputs, in_axes=(None, 0)))


@pytest.fixture(scope="module")
def tiny_eval(tiny):
    rng = np.random.default_rng(11)
    q = rng.uniform(-1, 1, (3, tiny.n))
    q[0] = [0.6, 1.1, -0.8]  # well conditioned, for the finite differences
    q[2] = 0.0  # stretched: singular
    d = rng.normal(size=tiny.n)
    h = 1e-6
    qs = np.concatenate([q, q[:1] + h * d, q[:1] - h * d])
    jac, out = jax.tree.map(np.asarray, _tiny64(tiny, jnp.asarray(qs)))
    vals = [_weighted(jax.tree.map(lambda x, i=i: x[i], out), np) for i in (3, 4)]
    return qs, d, h, jac, out, vals


def test_every_kinematics_function_under_jit_and_vmap_matches_mujoco_c(tiny, tiny_eval):
    qs, _, _, _, out, _ = tiny_eval
    for i in range(3):
        ref = mujoco_reference(tiny, qs[i])
        pairs = [
            (out["fk_tip_pos"][i], ref["tip_pos"]), (out["fk_tip_rot"][i], ref["tip_rot"]),
            (out["fk_palm_pos"][i], ref["palm_pos"]), (out["fk_palm_rot"][i], ref["palm_rot"]),
            (out["fk_tip_jac"][i], ref["tip_jac"]), (out["fk_palm_jac"][i], ref["palm_jac"]),
            (out["site_jac"][i], ref["tip_jac"][0]), (out["chain_jac"][i], ref["tip_jac"][0]),
            (out["composed"][i], ref["tip_jac"][0]), (out["arm_jac"][i], ref["palm_jac"][0][:, :2]),
            (out["finger_jac_palm"][i],
             np.kron(np.eye(2), ref["palm_rot"][0].T) @ ref["tip_jac"][0][:, 2:]),
        ]
        for got, want in pairs:
            np.testing.assert_allclose(got, want, atol=TOL, rtol=0)
        m, d = tiny.mj_model, mujoco.MjData(tiny.mj_model)
        d.qpos[tiny.qpos_adr] = qs[i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, d.xipos[2], 2)
        np.testing.assert_allclose(out["point_jac"][i], np.vstack([jp, jr])[:, tiny.dof_adr],
                                   atol=TOL, rtol=0)
        for rows, key in ((slice(None), "manip"), ([0, 2], "manip_pos")):
            sv = np.linalg.svd(ref["tip_jac"][0][rows], compute_uv=False)
            assert abs(out[key][i][0] - np.prod(sv)) < 1e-7 * np.prod(sv) + 1e-14, key
    assert out["manip"][2][0] < 1e-12  # the stretched configuration is singular


def test_manipulability_gradient_is_finite_at_the_stretched_singular_arm(tiny_eval):
    _, _, _, jac, out, _ = tiny_eval
    keys = sorted(out)
    for key in ("manip", "manip_pos"):  # 6 x 3 (sqrt det J^T J) and 2 x 3 (sqrt det J J^T)
        assert out[key][2][0] < 1e-12
        assert np.all(np.isfinite(jac[2][keys.index(key)]))


def test_every_kinematics_function_has_gradients_that_match_finite_differences(tiny_eval):
    _, d, h, jac, _, vals = tiny_eval
    assert np.all(np.isfinite(jac))  # includes the singular stretched configuration
    fd = (vals[0] - vals[1]) / (2 * h)
    np.testing.assert_allclose(jac[0] @ d, fd, atol=1e-7, rtol=1e-6)


def test_every_kinematics_function_runs_in_float32(tiny, tiny_eval):
    qs, _, _, _, out64, _ = tiny_eval
    to32 = lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x
    tiny32 = tiny.with_model(jax.tree.map(to32, tiny.model))
    out = jax.tree.map(np.asarray, _tiny32(tiny32, jnp.asarray(qs[:3], dtype=jnp.float32)))
    for key, val in out.items():
        assert all(x.dtype == np.float32 for x in jax.tree.leaves(val)), key
    for key in out64:
        # at the singular configuration (row 2) sqrt(det) turns float32 roundoff into ~1e-4
        rows = slice(0, 2) if key.startswith("manip") else slice(0, 3)
        for got, want in zip(jax.tree.leaves(out[key]), jax.tree.leaves(out64[key]), strict=True):
            np.testing.assert_allclose(got[rows], want[rows], atol=2e-5, rtol=1e-4)
    assert out["manip"][2, 0] < 1e-3
    # the single-purpose wrappers are the forward_kinematics fields
    for key, fields in (("tip_frames", ("fk_tip_pos", "fk_tip_rot")),
                        ("palm_frames", ("fk_palm_pos", "fk_palm_rot")),
                        ("tip_jac", ("fk_tip_jac",)), ("palm_jac", ("fk_palm_jac",))):
        for got, field in zip(jax.tree.leaves(out[key]), fields, strict=True):
            np.testing.assert_allclose(got, out[field], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(out["mjx_xpos"][:, tiny.palm_body_ids[0]], out["fk_palm_pos"][:, 0])
    ref = mujoco_reference(tiny, qs[0])
    np.testing.assert_allclose(out["tip_frames"][0][0], ref["tip_pos"], atol=1e-6)
    np.testing.assert_allclose(out["tip_jac"][0], ref["tip_jac"], atol=1e-6)


# ----- bad input ----------------------------------------------------------------------------------

def test_raises_if_q_has_the_wrong_shape(two_arm):
    with pytest.raises(InputError, match=r"q must have shape \(19,\).*vmap"):
        K.forward_kinematics(two_arm, jnp.zeros(18))
    with pytest.raises(InputError, match=r"q must have shape \(19,\)"):
        K.fingertip_jacobians(two_arm, jnp.zeros((4, 19)))


def test_raises_if_arm_or_finger_unknown_and_lists_closest_first(two_arm):
    with pytest.raises(InputError, match=r"unknown arm 'BB'.*valid arm names: 'B', 'A'"):
        K.arm_jacobian(two_arm, jnp.zeros(19), "BB")
    with pytest.raises(InputError, match=r"unknown finger 'a_indx'.*'a_index'"):
        K.finger_jacobian_palm(two_arm, jnp.zeros(19), "a_indx")
    with pytest.raises(InputError, match="index in"):
        K.finger_chain_jacobian(two_arm, jnp.zeros(19), 7)


def test_raises_if_manipulability_rows_are_out_of_range(two_arm):
    with pytest.raises(InputError, match="rows must be indices in 0..5"):
        K.manipulability(two_arm, jnp.zeros(19), rows=(0, 6))
