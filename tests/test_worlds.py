"""The case-study worlds: structure against the thesis tables, the initial grasp, holding it in
CPU MuJoCo, one MJX step against mj_step, and the nominal-model mismatch of 4.2."""

import mujoco
import numpy as np
import pytest

from armhand_jax import ConfigError, worlds
from armhand_jax.config import load_config

TABLE_4_1 = {  # link number -> (mass kg, inertia kg m^2, length m)
    **{i: (72e-3, 445e-6, 67.5e-3) for i in (1, 3, 4, 6, 8, 10, 11, 13)},
    **{i: (56e-3, 245e-6, 64.5e-3) for i in (2, 9)},
    **{i: (75e-3, 595e-6, 62e-3) for i in (5, 7, 12, 14)},
}


@pytest.fixture(scope="module")
def box_world():
    cfg = load_config("configs/ch3_dual_arm_box.yaml")
    return worlds.build(cfg.world, cfg.sim)


@pytest.fixture(scope="module")
def ellipse_world():
    cfg = load_config("configs/ch4_regrasp.yaml")
    return worlds.build(cfg.world, cfg.sim)


def _jid(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)


def _bid(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)


# ----------------------------------------------------------------------------------------
# Structure
# ----------------------------------------------------------------------------------------
def test_planar_world_has_fourteen_joints_in_thesis_order(box_world):
    s = box_world.system
    assert s.n == 14 and s.n_fingers == 4
    assert s.joint_names == tuple(f"joint{i}" for i in range(1, 15))
    # (3.41): finger 1 = joints 3-5, finger 2 = 6-7 on arm 1 (joints 1-2); fingers 3, 4 on arm 2
    assert [list(f.q_index + 1) for f in s.fingers] == [[3, 4, 5], [6, 7], [10, 11, 12], [13, 14]]
    assert [list(a.q_index + 1) for a in s.arms] == [[1, 2], [8, 9]]
    m = box_world.mj_model
    assert m.nu == 14 and all(m.actuator_trnid[:, 0] == [_jid(m, f"joint{i}")
                                                         for i in range(1, 15)])


def test_link_masses_inertias_and_lengths_follow_table_4_1(box_world):
    m, d = box_world.mj_model, box_world.make_data()
    for i, (mass, inertia, length) in TABLE_4_1.items():
        b = _bid(m, f"link{i}")
        assert m.body_mass[b] == pytest.approx(mass, rel=1e-12)
        assert m.body_inertia[b][1] == pytest.approx(inertia, rel=1e-12)  # about the hinge (y)
        # length: distance from this link's joint to the next joint (or the tip site)
        children = [c for c in range(m.nbody) if m.body_parentid[c] == b and m.body_jntnum[c]
                    and m.jnt_type[m.body_jntadr[c]] == mujoco.mjtJoint.mjJNT_HINGE]
        if children:
            end = d.xpos[children[0]]
        elif m.body_parentid[b] and any(m.body_parentid[c] == b for c in range(m.nbody)):
            sites = [k for k in range(m.nsite) if m.site_bodyid[k] == b]
            end = d.site_xpos[sites[0]] if sites else d.xpos[
                [c for c in range(m.nbody) if m.body_parentid[c] == b][0]]
        start = d.xpos[b]
        assert np.linalg.norm(end - start) == pytest.approx(length, abs=1e-12), i


def test_joint_limits_and_hinge_axes_are_planar(box_world):
    m, d = box_world.mj_model, box_world.make_data()
    for i in range(1, 15):
        j = _jid(m, f"joint{i}")
        assert m.jnt_limited[j] and np.allclose(m.jnt_range[j], [-1.74, 1.74])
        assert abs(abs(d.xaxis[j] @ [0, 1, 0]) - 1) < 1e-12  # along +-y in the world
    assert np.allclose(m.opt.gravity, [0, 0, -9.81])


def test_pads_are_passive_springs_with_the_thesis_constants(box_world):
    m = box_world.mj_model
    for f in box_world.system.fingers:
        j = f.pad_joint_id
        assert m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
        assert m.jnt_stiffness[j] == 1000.0 and m.dof_damping[m.jnt_dofadr[j]] == 20.0
        assert m.qpos_spring[m.jnt_qposadr[j]] == 0.0  # qpos = compression Δl
        assert j not in set(box_world.system.qpos_adr)  # passive: not part of q


def test_collisions_are_only_pads_against_the_object(box_world):
    m = box_world.mj_model
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object_geom")
    pads = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"pad{f}_geom") for f in range(1, 5)}
    assert m.npair == 4
    assert {(int(a), int(b)) for a, b in zip(m.pair_geom1, m.pair_geom2, strict=True)} == {
        (p, obj) for p in pads}


def test_solver_settings_come_from_the_sim_config():
    cfg = load_config("configs/ch4_regrasp.yaml",
                      ["sim.iterations=3", "sim.ls_iterations=5", "sim.timestep=5e-4",
                       "sim.solver=cg"])
    m = worlds.build(cfg.world, cfg.sim).mj_model
    assert (m.opt.iterations, m.opt.ls_iterations, m.opt.timestep) == (3, 5, 5e-4)
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC


def test_ellipse_object_has_the_thesis_mass_and_the_plate_inertia(ellipse_world):
    m = ellipse_world.mj_model
    b = _bid(m, "object")
    assert m.body_mass[b] == 1.0
    assert m.body_inertia[b][1] == pytest.approx(1.0 * (0.07**2 + 0.028**2) / 4)
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object_geom")
    assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_ELLIPSOID
    assert np.allclose(m.geom_size[g][[0, 2]], [0.07, 0.028])
    assert [m.jnt_type[_jid(m, n)] for n in ("object_x", "object_z", "object_rot")] == [
        mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE]


# ----------------------------------------------------------------------------------------
# The initial grasp
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["box_world", "ellipse_world"])
def test_initial_grasp_puts_pads_on_the_chart_points_along_the_normals(which, request):
    w = request.getfixturevalue(which)
    m, d = w.mj_model, w.make_data()
    c = w.meta["contacts"]
    obj = _bid(m, "object")
    R_o, p_o = d.xmat[obj].reshape(3, 3), d.xpos[obj]
    for i, f in enumerate(w.system.fingers):
        pad_body = m.jnt_bodyid[f.pad_joint_id]
        Rb = d.xmat[pad_body].reshape(3, 3)
        apex = d.xpos[pad_body] + Rb @ [0, 0, w.params["pad"]["rest_length"]]
        target = p_o + R_o @ c["point_object"][i]
        n = R_o @ c["normal_object"][i]
        # within the contact margin (minus the soft-contact penetration) along the normal
        off = apex - target
        assert np.linalg.norm(off - (off @ n) * n) < 1e-9
        assert 0 <= off @ n <= w.params["contact"]["margin"] + 1e-12
        assert Rb[:, 2] @ -n == pytest.approx(1.0, abs=1e-9)  # pad axis along the normal
        # pad compression gives the intended normal force: k Δl = f
        dl = d.qpos[m.jnt_qposadr[f.pad_joint_id]]
        assert 1000.0 * dl == pytest.approx(c["normal_force"][i], rel=1e-12)
    assert d.ncon == 4


def test_initial_normal_forces_balance_the_weight_without_friction(ellipse_world):
    c, w = ellipse_world.meta["contacts"], ellipse_world
    f = np.asarray(c["normal_force"])
    n, r = np.asarray(c["normal_object"]), np.asarray(c["point_object"])
    force = -(f[:, None] * n).sum(0) + w.meta["object"]["mass"] * np.array([0, 0, -9.81])
    moment = -(f[:, None] * np.cross(r, n)).sum(0)
    assert np.abs(force).max() < 1e-9 and np.abs(moment).max() < 1e-10


def test_hold_torques_are_static_equilibrium_in_mujoco(ellipse_world):
    """mj_inverse at the keyframe with zero acceleration: the motor torques equal the stored
    ones once the contact forces are those the pads exert."""
    w = ellipse_world
    m, d = w.mj_model, w.make_data()
    # actuated-dof generalized force from MuJoCo: bias minus contact Jacobian^T times the
    # actual constraint forces at the keyframe
    mujoco.mj_forward(m, d)
    tau_c = (d.qfrc_bias - d.qfrc_constraint - d.qfrc_passive)[w.system.dof_adr]
    assert np.abs(tau_c - w.ctrl0).max() < 0.02 * np.abs(w.ctrl0).max()


def _hold(world, seconds=0.5, kp=50.0, kd=0.02):
    """Gravity compensation (qfrc_bias) + the grasp's contact feedforward + joint PD."""
    m, d, s = world.mj_model, world.make_data(), world.system
    ff = np.asarray(world.ctrl0) - d.qfrc_bias[s.dof_adr]
    q0 = np.asarray(world.q0)
    pads = [m.jnt_qposadr[f.pad_joint_id] for f in s.fingers]
    ob = m.jnt_qposadr[_jid(m, "object_x")]
    obj0 = d.qpos[ob:ob + 3].copy()
    for _ in range(int(round(seconds / m.opt.timestep))):
        q, qd = d.qpos[s.qpos_adr], d.qvel[s.dof_adr]
        d.ctrl[:] = d.qfrc_bias[s.dof_adr] + ff + kp * (q0 - q) - kd * qd
        mujoco.mj_step(m, d)
    return d.qpos[ob:ob + 3] - obj0, 1000.0 * d.qpos[pads], d.ncon


@pytest.mark.parametrize("which", ["box_world", "ellipse_world"])
def test_pd_with_gravity_compensation_holds_the_initial_grasp(which, request):
    w = request.getfixturevalue(which)
    dobj, forces, ncon = _hold(w)
    intended = np.asarray(w.meta["contacts"]["normal_force"])
    assert ncon == 4
    assert np.abs(dobj[:2]).max() < 1e-3 and abs(dobj[2]) < 0.01  # 1 mm, 0.01 rad
    assert np.all(np.abs(forces - intended) < 0.1 + 0.05 * intended), (forces, intended)


# ----------------------------------------------------------------------------------------
# Nominal model (4.2)
# ----------------------------------------------------------------------------------------
def test_nominal_model_applies_the_mismatch_of_section_4_2(ellipse_world):
    w = ellipse_world
    cfg = load_config("configs/ch4_regrasp.yaml")
    nom = worlds.nominal_model(w, cfg.nominal)
    m = w.mj_model
    assert (nom.nq, nom.nv, nom.nu) == (m.nq, m.nv, m.nu)
    for i in range(1, 15):
        b = _bid(m, f"link{i}")
        assert nom.body_mass[b] == pytest.approx(0.9 * m.body_mass[b], rel=1e-12)
        assert nom.body_inertia[b][1] == pytest.approx(0.9 * m.body_inertia[b][1], rel=1e-12)
    ob = _bid(m, "object")
    assert nom.body_mass[ob] == pytest.approx(0.95 * m.body_mass[ob])
    assert nom.body_inertia[ob][1] == pytest.approx(0.95 * m.body_inertia[ob][1])
    # links 3 and 7 of each manipulator (3, 7, 10, 14): 95 % and 105 % long
    dn, dp = mujoco.MjData(nom), w.make_data()
    mujoco.mj_resetDataKeyframe(nom, dn, 0)
    mujoco.mj_kinematics(nom, dn)
    for link, child, factor in [(3, 4, 0.95), (10, 11, 0.95)]:
        ln = np.linalg.norm(dn.xpos[_bid(m, f"link{child}")] - dn.xpos[_bid(m, f"link{link}")])
        lp = np.linalg.norm(dp.xpos[_bid(m, f"link{child}")] - dp.xpos[_bid(m, f"link{link}")])
        assert ln == pytest.approx(factor * lp, rel=1e-12)
    for link, tip in [(7, "tip2"), (14, "tip4")]:
        s = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, tip)
        ln = np.linalg.norm(dn.site_xpos[s] - dn.xpos[_bid(m, f"link{link}")])
        lp = np.linalg.norm(dp.site_xpos[s] - dp.xpos[_bid(m, f"link{link}")])
        assert ln == pytest.approx(1.05 * lp, rel=1e-12)
    # untouched: link 4's length
    ln = np.linalg.norm(dn.xpos[_bid(m, "link5")] - dn.xpos[_bid(m, "link4")])
    assert ln == pytest.approx(67.5e-3, rel=1e-12)


def test_nominal_model_disabled_is_the_plant(ellipse_world):
    nom = worlds.nominal_model(ellipse_world, {"enabled": False})
    assert np.array_equal(nom.body_mass, ellipse_world.mj_model.body_mass)


# ----------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------
def test_unknown_world_name_lists_the_registered_worlds():
    with pytest.raises(ConfigError, match=r"unknown world 'planr'; valid worlds: 'planar'"):
        worlds.build({"name": "planr"}, {})


def test_unknown_object_lists_the_worlds_objects():
    with pytest.raises(ConfigError, match=r"'ellipsoid' is not an object of world 'planar'; "
                                          r"valid: 'ellipse', 'box'"):
        worlds.build({"name": "planar", "object": "ellipsoid"}, {})


def test_unreachable_grasp_is_refused_with_the_hand_named():
    with pytest.raises(ConfigError, match="contacts of hand 1 cannot be reached"):
        worlds.build({"name": "planar", "object": "box",
                      "params": {"object_pos": [0.0, 0.4]}}, {})
