"""The case-study worlds: structure against the thesis tables, the initial grasp, holding it in
CPU MuJoCo, one MJX step against mj_step, and the nominal-model mismatch of 4.2."""

import warnings

import mujoco
import numpy as np
import pytest
from bench import load_benchmark

from armhand_jax import ConfigError, worlds
from armhand_jax.config import load_config
from armhand_jax.worlds import planar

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
    assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
    # the prism's section is the polygon tangent to the ellipse (semi-axes 70, 28 mm)
    mid = m.mesh_vertadr[m.geom_dataid[g]]
    v = m.mesh_vert[mid:mid + m.mesh_vertnum[m.geom_dataid[g]]]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.geom_quat[g])
    v = v.astype(float) @ R.reshape(3, 3).T + m.geom_pos[g]  # mesh frame -> object frame
    v = v[v[:, 1] > 0][:, [0, 2]]
    assert len(v) == 128
    assert np.all((v[:, 0] / 0.07) ** 2 + (v[:, 1] / 0.028) ** 2 >= 1.0 - 1e-5)  # outside
    th = np.linspace(0, 2 * np.pi, 20000)
    e = np.column_stack([0.07 * np.cos(th), 0.028 * np.sin(th)])
    gap = np.min(np.linalg.norm(v[:, None] - e[None], axis=2), axis=1)
    assert gap.max() < 6e-5  # corners within 60 um of the ellipse (128 faces)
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
        # at the object point, pressed in along the normal by the soft-contact penetration
        # f / stiffness its force needs (tens of micrometres)
        off = apex - target
        assert np.linalg.norm(off - (off @ n) * n) < 1e-9
        kc = planar.contact_stiffness(w.object, w.params)
        assert off @ n == pytest.approx(-c["normal_force"][i] / kc, abs=1e-12)
        assert -2e-4 < off @ n <= 0.0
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


# ----------------------------------------------------------------------------------------
# The chapter 5 world
# ----------------------------------------------------------------------------------------
WAM_DH = [(0.0, -np.pi / 2, 0.0), (0.0, np.pi / 2, 0.0), (0.045, -np.pi / 2, 0.55),
          (-0.045, np.pi / 2, 0.0), (0.0, -np.pi / 2, 0.3), (0.0, np.pi / 2, 0.0),
          (0.0, 0.0, 0.06)]


@pytest.fixture(scope="module")
def wam_world():
    cfg = load_config("configs/ch5_arm_hand.yaml")
    return worlds.build(cfg.world, cfg.sim)


def _dh_flange(q):
    """Standard DH forward kinematics of the WAM (base to the tool flange), 4x4."""
    T = np.eye(4)
    for (a, al, d), th in zip(WAM_DH, q, strict=True):
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                          [0, sa, ca, d], [0, 0, 0, 1]])
    return T


def test_wam_arm_follows_the_published_dh_parameters(wam_world):
    m = wam_world.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    palm = _bid(m, "palm")
    for _ in range(5):
        q = rng.uniform(-1.0, 1.0, 7)
        d.qpos[:] = wam_world.qpos0
        d.qpos[wam_world.system.qpos_adr[:7]] = q
        mujoco.mj_kinematics(m, d)
        T = _dh_flange(q)
        assert np.allclose(d.xpos[palm], T[:3, 3], atol=1e-12)
        assert np.allclose(d.xmat[palm].reshape(3, 3), T[:3, :3], atol=1e-12)


def test_wam_structure_masses_motors_and_sensors(wam_world):
    w = wam_world
    m = w.mj_model
    s = w.system
    assert s.n == 13 and [f.name for f in s.fingers] == ["F1", "F2", "thumb"]
    masses = [10.7677, 3.8749, 1.8023, 2.4007, 0.1238, 0.4177, 0.0691]
    assert [m.body_mass[_bid(m, f"wam_link{i}")] for i in range(1, 8)] == pytest.approx(masses)
    assert m.nu == 10  # 7 arm motors and one per finger (the spread is fixed)
    assert list(w.meta["actuated"]) == [True] * 7 + [True, False] * 3
    assert m.neq == 3 and all(m.eq_type == mujoco.mjtEq.mjEQ_JOINT)
    assert np.allclose(m.eq_data[:, 1], 1.0 / 3.0)
    types = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SENSOR, i): m.sensor_type[i]
             for i in range(m.nsensor)}
    assert types["wrist_force"] == mujoco.mjtSensor.mjSENS_FORCE
    assert types["wrist_torque"] == mujoco.mjtSensor.mjSENS_TORQUE
    site = m.sensor_objid[list(types).index("wrist_force")]
    assert m.site_bodyid[site] == _bid(m, "palm") and m.body_parentid[_bid(m, "palm")] == _bid(
        m, "wam_link7")
    # contacts: the three pads against the object, the object against the table
    g = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    pairs = {frozenset((int(a), int(b))) for a, b in zip(m.pair_geom1, m.pair_geom2,
                                                          strict=True)}
    assert pairs == {frozenset((g(f"f{f}_pad_geom"), g("object_geom"))) for f in (1, 2, 3)} | {
        frozenset((g("object_geom"), g("table")))}
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)


def test_wam_grasp_is_symmetric_and_self_balancing(wam_world):
    c = wam_world.meta["contacts"]
    r, n, f = (np.asarray(c[k]) for k in ("point_object", "normal_object", "normal_force"))
    assert list(f) == [5.0, 5.0, 10.0]
    # internal forces: the normal parts alone have zero resultant and zero moment about the CoG
    fc = -f[:, None] * n
    assert np.abs(fc.sum(0)).max() < 1e-9 and np.abs(np.cross(r, fc).sum(0)).max() < 1e-9
    # the thumb's contact opposite the mean of F1 and F2 through the CoG
    assert np.allclose(r[2], -(r[0] + r[1]) / 2, atol=1e-9)
    # the planned contact forces carry the weight: their sum balances m g
    W = wam_world.meta["object"]["mass"] * np.array([0, 0, -9.81])
    assert np.abs(np.asarray(c["force_world"]).sum(0) + W).max() < 1e-9


def test_wam_coupling_keeps_distal_at_a_third_of_proximal(wam_world):
    w = wam_world
    m, d = w.mj_model, w.make_data()
    s = w.system
    d.ctrl[:] = w.ctrl0
    d.ctrl[7:] += 0.05  # close the fingers a little harder
    for _ in range(200):
        mujoco.mj_step(m, d)
    q = d.qpos[s.qpos_adr]
    for dist, prox, ratio in w.meta["couplings"]:
        assert q[dist] == pytest.approx(ratio * q[prox], abs=5e-4)  # a soft equality


def test_wam_pd_holds_the_grasp_and_the_wrist_sensor_reads_the_hand_load(wam_world):
    w = wam_world
    m, d, s = w.mj_model, w.make_data(), w.system
    act = np.asarray(w.meta["actuated"])
    kp = np.array([200.0] * 7 + [20.0] * 3)
    kd = np.array([2.0] * 7 + [0.05] * 3)
    ff = np.asarray(w.ctrl0) - d.qfrc_bias[s.dof_adr][act]
    q0 = np.asarray(w.q0)
    ob = m.jnt_qposadr[_jid(m, "object_free")]
    p0 = d.qpos[ob:ob + 3].copy()
    for _ in range(500):
        q, qd = d.qpos[s.qpos_adr], d.qvel[s.dof_adr]
        d.ctrl[:] = d.qfrc_bias[s.dof_adr][act] + ff + kp * (q0 - q)[act] - kd * qd[act]
        mujoco.mj_step(m, d)
    assert np.abs(d.qpos[ob:ob + 3] - p0).max() < 1e-3  # held within 1 mm over 0.5 s
    pads = [m.jnt_qposadr[f.pad_joint_id] for f in s.fingers]
    forces = w.params["pad"]["stiffness"] * d.qpos[pads]
    assert np.allclose(forces, [5.0, 5.0, 10.0], rtol=0.03)
    # the F/T sensor (arm on hand) balances the weight of the hand and the object
    hand = sum(m.body_mass[_bid(m, b)] for b in w.meta["links"]["hand_bodies"]) + sum(
        m.body_mass[m.jnt_bodyid[f.pad_joint_id]] for f in s.fingers)
    load = (hand + w.meta["object"]["mass"]) * 9.81
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "wrist_ft")
    f_world = d.site_xmat[site].reshape(3, 3) @ d.sensordata[:3]
    assert f_world == pytest.approx([0.0, 0.0, load], abs=0.02 * load)


def test_table_lies_just_above_the_objects_bottom_at_the_end_of_the_trajectory(wam_world):
    meta = wam_world.meta
    start = np.asarray(meta["trajectory"]["start"])
    end = start + np.asarray(meta["trajectory"]["displacement"])
    bottom = end[2] - meta["object"]["half_size"][2]
    assert meta["table"]["height"] == pytest.approx(bottom + 0.005)
    assert end == pytest.approx(start + [0.3, 0.0, -0.5])


def test_wam_end_pose_of_the_trajectory_is_reachable(wam_world):
    """The wrist pose that puts the object at the end of the 5.2 trajectory with its x axis
    along the world x has an IK solution within the joint ranges."""
    from armhand_jax.worlds import _ik

    w = wam_world
    m = w.mj_model
    tr = w.meta["trajectory"]
    R_end = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])  # palm: x_o = y_p along world x
    centre = np.asarray(tr["start"]) - np.asarray(tr["palm_start"])
    p_end = np.asarray(tr["palm_start"]) + np.asarray(tr["displacement"])
    # the object centre sits at the same palm-frame offset at the end
    off_palm = np.asarray(tr["palm_rot_start"]).T @ centre
    p_end = np.asarray(tr["start"]) + np.asarray(tr["displacement"]) - R_end @ off_palm
    palm = _bid(m, "palm")
    targets = [_ik.Target(palm, np.zeros(3), p_end, np.array([0, 0, 1.0]), R_end[:, 2], 0.3),
               _ik.Target(palm, np.zeros(3), p_end, np.array([1.0, 0, 0]), R_end[:, 0], 0.3)]
    arm = list(w.system.arms[0].joint_ids)
    qpos, res = _ik.solve(m, np.asarray(w.qpos0), targets, arm, posture=np.asarray(w.q0[:7]))
    assert res < 1e-8
    q = qpos[w.system.qpos_adr[:7]]
    assert np.all(q > m.jnt_range[arm, 0]) and np.all(q < m.jnt_range[arm, 1])


def test_human_wrench_is_a_smooth_push_pull_on_the_handle():
    import jax
    import jax.numpy as jnp

    from armhand_jax.worlds.wam import human_force, human_wrench

    p = {"t_start": 1.0, "t_end": 3.0, "amplitude": 10.0, "lobes": 2,
         "direction": [2.0, 0.0, 0.0]}
    assert np.allclose(human_force(0.5, p), 0.0) and np.allclose(human_force(3.5, p), 0.0)
    # closed form: 10 sin(2 pi s) sin(pi s)^2 along x
    for t in (1.3, 1.9, 2.4):
        s = (t - 1.0) / 2.0
        assert human_force(t, p)[0] == pytest.approx(
            10.0 * np.sin(2 * np.pi * s) * np.sin(np.pi * s) ** 2)
    assert human_force(1.5, p)[0] > 0 > human_force(2.5, p)[0]  # a push, then a pull
    r = jnp.array([0.0, 0.1, 0.0])
    wr = human_wrench(1.5, p, r)
    assert np.allclose(wr[3:], np.cross(np.asarray(r), np.asarray(wr[:3])))
    g = jax.grad(lambda a: human_wrench(1.7, {**p, "amplitude": a}, r)[0])(10.0)
    assert g == pytest.approx(float(human_force(1.7, p)[0]) / 10.0)
    dt = jax.grad(lambda t: human_force(t, p)[0])
    assert abs(dt(1.0)) < 1e-9 and abs(dt(3.0)) < 1e-9  # smooth at both ends


def test_wam_nominal_model_scales_arm_hand_and_object_masses(wam_world):
    nom = worlds.nominal_model(wam_world, {"link_mass": 0.9, "object_mass": 0.95,
                                           "link_length": [1.0] * 7})
    m = wam_world.mj_model
    for i in range(1, 8):
        b = _bid(m, f"wam_link{i}")
        assert nom.body_mass[b] == pytest.approx(0.9 * m.body_mass[b])
    assert nom.body_mass[_bid(m, "palm")] == pytest.approx(0.9 * m.body_mass[_bid(m, "palm")])
    ob = _bid(m, "object")
    assert nom.body_mass[ob] == pytest.approx(0.95 * m.body_mass[ob])


# ----------------------------------------------------------------------------------------
# MJX: one compiled step per world agrees with MuJoCo C
# ----------------------------------------------------------------------------------------
def _assert_mjx_steps_like_mujoco(world, steps=10):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    m = world.mj_model
    d = world.make_data()
    d.ctrl[:] = world.ctrl0
    with warnings.catch_warnings():  # the ellipse prism's caps (never touched in the plane)
        warnings.filterwarnings("ignore", message=".*coplanar face with more than 20")
        mx = mjx.put_model(m, impl="jax")
    dx = mjx.put_data(m, d, impl="jax")
    step = jax.jit(mjx.step)
    for _ in range(steps):
        dx = step(mx, dx)
        mujoco.mj_step(m, d)
    qpos, qvel = np.asarray(dx.qpos), np.asarray(dx.qvel)
    assert np.all(np.isfinite(qpos)) and jnp.all(jnp.isfinite(dx.qacc))
    assert np.abs(qpos - d.qpos).max() < 1e-9
    assert np.abs(qvel - d.qvel).max() < 1e-6 * max(1.0, np.abs(d.qvel).max())
    # the contacts MJX found are MuJoCo's (pads against the object)
    dist = np.asarray(dx._impl.contact.dist)
    assert np.sum(dist < 0) == d.ncon


@pytest.mark.slow  # 26 s on 2 cores (MJX compile of the mesh ellipse)
def test_mjx_steps_the_planar_ellipse_world_like_mujoco(ellipse_world):
    _assert_mjx_steps_like_mujoco(ellipse_world)


@pytest.mark.slow
def test_mjx_steps_the_planar_box_world_like_mujoco(box_world):
    _assert_mjx_steps_like_mujoco(box_world)


@pytest.mark.slow
def test_mjx_steps_the_wam_world_like_mujoco(wam_world):
    _assert_mjx_steps_like_mujoco(wam_world)


@pytest.fixture(scope="module")
def frictionless_ellipse_world():
    cfg = load_config("configs/ch4_regrasp.yaml").with_overrides(["world.params.friction=0.0"])
    return worlds.build(cfg.world, cfg.sim)


def test_a_frictionless_pad_pair_gets_mujocos_smallest_friction(frictionless_ellipse_world):
    """``friction: 0`` writes MuJoCo's bound mjMINMU (1e-5) into the pad pairs, the value
    MuJoCo C uses for it, so that MJX (which takes a pair's friction as it is) steps alike."""
    m = frictionless_ellipse_world.mj_model
    assert m.npair == 4
    np.testing.assert_array_equal(m.pair_friction[:, :2], mujoco.mjMINMU)
    np.testing.assert_allclose(m.pair_friction[:, 2:], [[0.005, 1e-4, 1e-4]] * 4)
    cfg = load_config("configs/ch4_regrasp.yaml")  # friction 0.1: as written
    np.testing.assert_allclose(worlds.build(cfg.world, cfg.sim).mj_model.pair_friction[:, :2],
                               0.1)


@pytest.mark.slow  # an MJX compilation of the mesh ellipse
def test_mjx_steps_the_frictionless_planar_ellipse_world_like_mujoco(frictionless_ellipse_world):
    """With the pads' friction written as 0, MJX's elliptic cone stepped the regrasp 1.8 (joint
    positions) away from MuJoCo C in 10 steps; at mjMINMU it matches."""
    _assert_mjx_steps_like_mujoco(frictionless_ellipse_world)


SLIDING_STATES = "tests/data/ch4_sliding_states.npz"  # tests/data/make_ch4_sliding_states.py
# stepping recorded states in MuJoCo C and MJX, and scoring the steps: the benchmark's own
CONV = load_benchmark("solver_convergence")


@pytest.fixture(scope="module")
def sliding_regrasp():
    """The regrasp world at the 8 solver iterations its states were recorded with (the config's
    line search), and 100 CPU MuJoCo states of its pads sliding under tuned gains."""
    cfg = load_config("configs/ch4_regrasp.yaml").with_overrides(["sim.iterations=8"])
    m = worlds.build(cfg.world, cfg.sim).mj_model
    with np.load(SLIDING_STATES) as f:
        states = {k: f[k] for k in f.files}
    assert states["qpos"].shape == (100, m.nq)
    return m, states


def _caps(m, ls_iterations=None):
    """The model's (iterations, ls_iterations), the line search's cap replaced if given."""
    return m.opt.iterations, m.opt.ls_iterations if ls_iterations is None else ls_iterations


def test_the_regrasp_configs_line_search_cap_lets_mujoco_converge_on_sliding_pads(
        sliding_regrasp):
    """MuJoCo C's line search at the config's ``sim.ls_iterations`` (16) gives the converged
    step (the one with 100) from every recorded state of the sliding pads; at the earlier cap
    of 8 it stopped short in a third of them, by up to 0.4 of the velocities. That cap made
    CPU MuJoCo score tuned gains 19.9 where MJX scored 6.42 (benchmarks/RESULTS.md)."""
    m, states = sliding_regrasp
    assert m.opt.ls_iterations == 16
    ref = CONV.mujoco_steps(m, states, _caps(m, 100))
    assert CONV.score(CONV.mujoco_steps(m, states, _caps(m)), ref).max() < 1e-9
    short = CONV.score(CONV.mujoco_steps(m, states, _caps(m, 8)), ref)
    assert (short > 1e-3).sum() >= 10 and short.max() > 0.1


@pytest.mark.slow  # an MJX compilation of the mesh ellipse
def test_mjx_steps_the_sliding_pads_like_converged_mujoco(sliding_regrasp):
    """From the same states MJX (float32, the config's settings) takes MuJoCo C's converged
    step to 1e-3 of the velocities (median about 1e-6), and not the step of C's cap of 8."""
    m, states = sliding_regrasp
    got = CONV.mjx_steps(m, states, _caps(m))
    assert np.all(np.isfinite(got))
    err = CONV.score(got, CONV.mujoco_steps(m, states, _caps(m)))
    assert err.max() < 1e-3 and np.median(err) < 1e-5
    assert CONV.score(got, CONV.mujoco_steps(m, states, _caps(m, 8))).max() > 0.1


def test_elastic_environment_is_the_spring_of_4_10():
    """h_e = -K_e (x_o - x_r) with K_e = diag{5 N/mm, 5 N/mm, 0} and x_r = [0, 60 mm, 0]: the
    passive forces MuJoCo applies to the object's joints at a displaced pose."""
    cfg = load_config("configs/ch4_environment.yaml").with_overrides(
        ["world.params.environment.unilateral=false"])
    w = worlds.build(cfg.world, cfg.sim)
    m = w.mj_model
    assert m.ntendon == 0
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    adr = m.jnt_qposadr[_jid(m, "object_x")]
    dof = m.jnt_dofadr[_jid(m, "object_x")]
    d.qpos[adr:adr + 3] = [0.013, -0.021, 0.2]
    mujoco.mj_forward(m, d)
    x_o = np.array([0.0 + 0.013, 0.15 - 0.021, 0.2])
    h_e = -np.diag([5000.0, 5000.0, 0.0]) @ (x_o - np.array([0.0, 0.06, 0.0]))
    assert np.allclose(d.qfrc_passive[dof:dof + 3], h_e, atol=1e-9)
    # without the environment the object's joints carry no spring
    w0 = worlds.build(load_config("configs/ch4_object_motion.yaml").world, cfg.sim)
    assert np.all(w0.mj_model.jnt_stiffness[[_jid(m, "object_x"), _jid(m, "object_z")]] == 0)


def test_unilateral_environment_is_a_frictionless_surface_at_the_rest_height_in_mujoco_and_mjx():
    """environment.unilateral: the passive force on the object's joints is [0, K_e,z (z_r -
    z_o), 0] while the CoG is below z_r = 60 mm and zero above it, whatever x; MuJoCo C and MJX
    compute the same force, equal to the world's K_e and x_r at every penetration."""
    from mujoco import mjx

    cfg = load_config("configs/ch4_environment.yaml").with_overrides(
        ["world.params.environment.unilateral=true"])
    env = cfg.world.params.environment
    k_z, z_r = float(env.stiffness[1]), float(env.rest[1])
    w = worlds.build(cfg.world, cfg.sim)
    m = w.mj_model
    mx = mjx.put_model(m)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    adr = m.jnt_qposadr[_jid(m, "object_x")]
    dof = m.jnt_dofadr[_jid(m, "object_x")]
    z0 = float(cfg.world.params.object_pos[1])
    for dx, z, rot in ((0.013, 0.15, 0.0), (0.05, 0.061, 0.1), (0.05, 0.055, 0.2),
                       (-0.02, 0.03, -0.1)):
        d.qpos[adr:adr + 3] = [dx, z - z0, rot]
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        want = np.array([0.0, k_z * max(z_r - z, 0.0), 0.0])
        np.testing.assert_allclose(d.qfrc_passive[dof:dof + 3], want, atol=1e-9)
        dm = mjx.forward(mx, mjx.put_data(m, d))
        np.testing.assert_allclose(np.asarray(dm.qfrc_passive)[dof:dof + 3], want, atol=1e-6)
    # the evaluator's force law is the same
    from armhand_jax.cases import ch4

    h = ch4.interaction_force(np.array([0.05, 0.055]), np.array(env.stiffness[:2]),
                              np.array(env.rest[:2]), unilateral=True)
    np.testing.assert_allclose(h, [0.0, k_z * (z_r - 0.055)])
    # a damper would act off the surface too: refused
    bad = load_config("configs/ch4_environment.yaml").with_overrides(
        ["world.params.environment.unilateral=true",
         "world.params.environment.damping=[0.0,10.0,0.0]"])
    with pytest.raises(ConfigError, match="damping"):
        worlds.build(bad.world, bad.sim)
