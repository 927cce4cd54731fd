"""Chapter 5 case-study evaluator (armhand_jax.cases.ch5): metrics on a synthetic trajectory with
known errors, the impedance prediction against the closed-form step response, and a short
closed-loop smoke of configs/ch5_arm_hand.yaml in CPU MuJoCo through ``armhand simulate``."""

import json
import os

import numpy as np
import pytest

from armhand_jax.cases import ch5
from armhand_jax.errors import ConfigError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, "configs", "ch5_arm_hand.yaml")


@pytest.fixture(scope="module")
def setup():
    from armhand_jax.config import load_config
    from armhand_jax.sim.setup import from_config

    cfg = load_config(CONFIG)
    return cfg, from_config(cfg)


def _synthetic(cfg, st, dt=0.02):
    """A trajectory whose errors are known: the palm still at the grasp, the object on its plan
    plus offsets, forces off their set points by known amounts, controller info built to give
    known CLIK errors, compliance and press force."""
    task = ch5.task_of(cfg)
    t = np.arange(0.0, 40.0, dt)
    T = len(t)
    adr = np.asarray(st.plant.qpos_adr)
    q0 = np.asarray(st.world.qpos0)[adr]
    q = np.tile(q0, (T, 1))
    p_a, q_a = ch5.palm_poses(st, q[:1])
    p_o0 = np.asarray(st.world.meta["object"]["pos0"], float)
    quat_o0 = np.asarray(st.world.meta["object"]["quat0"], float)
    p_od, q_od = ch5.planned_object(t, p_o0, quat_o0, task)
    p_o = p_od.copy()
    mo = (t >= 24.0) & (t < 32.0)
    p_o[mo, 1] += 1e-3          # 1 mm off along the stiff y in the motion
    p_o[mo, 0] -= 4e-3          # 4 mm along the compliant x (planned - measured = +4 mm)
    fn = np.tile(task["normal_force"], (T, 1))
    fn[mo, 2] -= 0.5            # thumb 0.5 N short in the motion
    fn[(t >= 32.0), 0] += 0.2   # F1 0.2 N over in the press
    # controller info: the desired wrist at the start, the reference displaced by F/K along
    # the push (the static impedance), planned joints = measured (FK(q_r) = palm) except a
    # 1 mm offset of the reference along z
    hum = dict(st.world.meta["human"])
    from armhand_jax.worlds import human_force

    F = np.array([float(np.asarray(human_force(tk, hum))[0]) for tk in t])
    K = 500.0
    p_d = np.tile(p_a[0], (T, 1))
    quat_d = np.tile(q_a[0], (T, 1))
    p_r = p_d.copy()
    p_r[:, 0] += F / K
    p_r[:, 2] += 1e-3
    h = np.zeros((T, 6))
    h[:, 0] = -F                      # the held system's force on the human
    pr = t >= 32.0
    h[pr, 2] = -3.0                   # pressing down on the table with 3 N
    h_a = np.tile([0.1, 0.0, 17.0, 0.0, 0.02, 0.0], (T, 1))
    traj = {
        "t": t, "q": q[None], "qd": np.zeros((1, T, len(adr))), "object_pos": p_o[None],
        "object_quat": q_od[None], "object_vel": np.zeros((1, T, 6)), "normal_force": fn[None],
        "info.arm.p_d": p_d[None], "info.arm.quat_d": quat_d[None], "info.arm.p_r": p_r[None],
        "info.arm.quat_r": quat_d[None], "info.arm.q_r": q[None], "info.arm.h": h[None],
        "info.arm.h_a": h_a[None], "info.hand.f_nd": fn[None] * 0 + task["normal_force"],
    }
    return traj, F


def test_planned_object_is_rest_to_rest_and_ends_with_its_x_axis_along_the_world_x(setup):
    cfg, _ = setup
    task = ch5.task_of(cfg)
    rng = np.random.default_rng(0)
    q0 = rng.normal(size=4)
    q0 /= np.linalg.norm(q0)
    p0 = np.array([0.4, 0.1, 0.2])
    t = np.array([0.0, 23.9, 24.0, 28.0, 32.0, 40.0])
    p, q = ch5.planned_object(t, p0, q0, task)
    np.testing.assert_allclose(p[:3], np.tile(p0, (3, 1)), atol=1e-15)
    np.testing.assert_allclose(p[3], p0 + 0.5 * task["displacement"], atol=1e-12)  # sigma(1/2)
    np.testing.assert_allclose(p[-1], p0 + task["displacement"], atol=1e-12)
    np.testing.assert_allclose(ch5._qmat(q[-1])[:, 0], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.abs(q[-2] @ q[-1]), 1.0, atol=1e-12)


def test_impedance_response_matches_the_mass_spring_damper_step_response():
    M, D, K, F0 = 5.0, 20.0, 500.0, 3.0
    t = np.linspace(0.0, 2.0, 401)
    x = ch5.impedance_response(t, np.full_like(t, F0), M, D, K, dt=1e-4)
    wn, z = np.sqrt(K / M), D / (2 * np.sqrt(K * M))
    wd = wn * np.sqrt(1 - z**2)
    x_ref = F0 / K * (1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / np.sqrt(1 - z**2)
                                                  * np.sin(wd * t)))
    assert np.max(np.abs(x - x_ref)) < 2e-3 * F0 / K


def test_evaluator_reports_the_known_errors_of_a_synthetic_trajectory(setup):
    cfg, st = setup
    traj, F = _synthetic(cfg, st)
    r = ch5.evaluate(cfg, traj, st)
    w = r["worlds"][0]
    fe = w["normal_force_error_N"]
    np.testing.assert_allclose(fe["grasp"]["max_abs"], 0.0, atol=1e-12)
    np.testing.assert_allclose(fe["motion"]["rms"], [0.0, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(fe["motion"]["mean"], [0.0, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(fe["press"]["mean"], [-0.2, 0.0, 0.0], atol=1e-12)
    assert w["contact_lost"] is False and w["contact_lost_at"] is None
    # pose error (5.9): planned - measured, stiff y and compliant x in the motion
    pe = w["pose_error"]["motion"]["position_m"]
    assert pe["y"]["max_abs"] == pytest.approx(1e-3, abs=1e-12)
    assert pe["x"]["mean"] == pytest.approx(4e-3, abs=1e-12)
    assert w["pose_error"]["grasp"]["position_m"]["y"]["max_abs"] == pytest.approx(0, abs=1e-12)
    assert w["stiff_y_max_abs_m"] == pytest.approx(1e-3, abs=1e-12)
    assert w["compliant_xz_max_abs_m"] == pytest.approx(4e-3, abs=1e-12)
    # the palm stands still, so the object's motion is all slip in the hand
    assert w["object_slip_in_palm_m"]["press"] == pytest.approx(
        np.linalg.norm(ch5.task_of(cfg)["displacement"]), rel=1e-9)
    np.testing.assert_allclose(w["object_creep_rate_grasp_m_per_s"], 0.0, atol=1e-12)
    # CLIK error: the reference 1 mm above FK(q_r) along z, nothing else
    ce = w["clik_error_reference"]["grasp"]
    assert ce["z"]["max_abs"] == pytest.approx(1e-3, abs=1e-9)
    assert ce["z"]["mean"] == pytest.approx(1e-3, abs=1e-9)
    for k in ("x", "y", "ox", "oy", "oz"):
        assert ce[k]["max_abs"] < 1e-9
    # (the reference also carries the compliant F/K along x during the push)
    assert w["clik_error_reference_max_m"] == pytest.approx(
        np.sqrt((F / 500.0) ** 2 + 1e-6).max(), abs=1e-9)
    # the palm stands at the desired pose, so it trails the reference by -(F/K, 0, 1 mm)
    wt = w["wrist_tracking_error"]["grasp"]
    assert wt["z"]["mean"] == pytest.approx(-1e-3, abs=1e-9) and wt["ox"]["max_abs"] < 1e-9
    assert w["compliance"]["palm_tracking_max_abs_m"] == pytest.approx(
        np.abs(F).max() / 500.0, rel=1e-9)
    # compliance: the reference moves F/K along the push; the prediction knows K = 500 N/m
    c = w["compliance"]
    assert c["compliance_reference_m_per_N"] == pytest.approx(1 / 500.0, rel=1e-9)
    assert c["compliance_predicted_m_per_N"] == pytest.approx(1 / 500.0, rel=1e-6)
    assert c["applied_force_max_abs_N"] == pytest.approx(np.abs(F).max())
    assert c["sensed_force_rms_error_N"] == pytest.approx(0.0, abs=1e-9)
    # the static F/K peaks where the force does; the (5.2) response (zeta = 1, wn = 10 rad/s)
    # to the 1/3 Hz push lags it and peaks a little lower
    assert c["reference_disp_max_abs_m"] == pytest.approx(np.abs(F).max() / 500.0, rel=1e-9)
    assert 0.8 < c["predicted_disp_max_abs_m"] / c["reference_disp_max_abs_m"] < 1.0
    # the press: 3 N down, the reference 1 mm above the desired -> K dz = -0.5 N predicted
    assert w["press"]["interaction_force_z_mean_N"] == pytest.approx(-3.0)
    assert w["press"]["predicted_force_z_N"] == pytest.approx(-0.5, rel=1e-6)
    assert w["press"]["object_xy_travel_m"] == pytest.approx(0.0, abs=1e-12)  # at rest
    ww = w["wrist_wrench"]["motion"]
    assert ww["fz"]["mean"] == pytest.approx(17.0) and ww["my"]["max_abs"] == pytest.approx(0.02)
    s = r["summary"]["arm_hand"]
    assert s["contact_lost"] is False
    assert s["normal_force_error_rms_motion_N"][2] == pytest.approx(0.5)
    json.dumps(r)  # the metrics are plain JSON


def test_evaluator_flags_a_lost_contact_and_runs_without_controller_info(setup):
    cfg, st = setup
    traj, _ = _synthetic(cfg, st)
    traj = {k: v for k, v in traj.items() if not k.startswith("info.")}
    i = np.searchsorted(traj["t"], 30.0)
    traj["normal_force"] = traj["normal_force"].copy()
    traj["normal_force"][0, i, 1] = 0.0
    # a steady creep down of 0.3 mm/s through the grasp phase (the palm holds still)
    t = traj["t"]
    traj["object_pos"] = traj["object_pos"].copy()
    traj["object_pos"][0, :, 2] -= 3e-4 * np.minimum(t, 24.0)
    r = ch5.evaluate(cfg, traj, st)
    w = r["worlds"][0]
    _, q_a = ch5.palm_poses(st, traj["q"][0, :1])
    np.testing.assert_allclose(w["object_creep_rate_grasp_m_per_s"],
                               ch5._qmat(q_a[0]).T @ [0.0, 0.0, -3e-4], atol=1e-12)
    assert r["summary"]["arm_hand"]["object_creep_speed_grasp_m_per_s"] == pytest.approx(3e-4)
    assert w["contact_lost"] is True
    assert w["contact_lost_at"] == pytest.approx(traj["t"][i])
    assert "clik_error_reference" not in w and "compliance" not in w
    assert r["summary"]["arm_hand"]["contact_lost"] is True


def test_plots_mirror_the_thesis_figures(setup, tmp_path):
    cfg, st = setup
    traj, _ = _synthetic(cfg, st, dt=0.1)
    files = ch5.plots(str(tmp_path), cfg, traj, st)
    names = sorted(os.path.basename(f) for f in files)
    assert names == ["fig5_3_normal_forces.png", "fig5_4_object_path.png",
                     "fig5_5_wrist_wrench.png", "fig5_6_clik_error.png", "fig5_7_pose_error.png",
                     "fig5_compliance.png"]
    assert all(os.path.getsize(f) > 1000 for f in files)


@pytest.mark.parametrize("task, message", [
    ({"case": "arm_hand", "phases": {"grasp": [0, 1], "motion": [1, 2]}}, "task.phases.press"),
    ({"case": "arm_hand", "phases": {"grasp": [0, 1], "motion": [2, 1], "press": [2, 3]}},
     "task.phases.motion"),
    ({"case": "arm_hand", "phases": {"grasp": [0, 1], "motion": [1, 2], "press": [2, 3],
                                     "lift": [3, 4]}}, "lift"),
    ({"case": "arm_hand", "phases": {"grasp": [0, 1], "motion": [1, 2], "press": [2, 3]},
      "normal_force": [1, 2]}, "task.normal_force"),
    ({"case": "arm_hand", "phases": {"grasp": [0, 1], "motion": [1, 2], "press": [2, 3]},
      "trajectory": {"profile": "cubic"}}, "task.trajectory.profile"),
])
def test_task_section_errors_name_the_key(task, message):
    with pytest.raises(ConfigError, match=message):
        ch5.task_of({"task": task})


@pytest.mark.slow  # 67 s on 2 cores (controller compile)
def test_config_runs_the_chapter_5_controller_closed_loop_in_cpu_mujoco(tmp_path):
    # A few control periods of configs/ch5_arm_hand.yaml through ``armhand simulate``: the
    # wrist_impedance controller, the case's metrics in metrics.json and its figures.
    from armhand_jax.cli import main

    out = tmp_path / "run"
    rc = main(["simulate", CONFIG, "--engine", "mujoco", "--duration", "0.1", "--out", str(out),
               "--set", "output.log_every=5", "--no-progress"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["controller"] == "wrist_impedance" and m["case"] == "arm_hand"
    s = m["summary"]["arm_hand"]
    assert s["contact_lost"] is False
    w = m["worlds"][0]
    # the grasp phase's first 0.1 s: forces near 5/5/10 N (the start transient dips the
    # thumb by about 0.6 N), the wrist where it started
    assert max(w["normal_force_error_N"]["grasp"]["max_abs"]) < 0.8
    assert w["clik_error_reference"]["grasp"]["x"]["max_abs"] < 1e-3
    assert w["pose_error"]["grasp"]["position_m"]["y"]["max_abs"] < 1e-3
    traj = np.load(out / "trajectory.npz")
    assert traj["info.arm.q_r"].shape == traj["q"].shape == traj["info.arm.q_e"].shape
    assert os.path.exists(out / "fig5_3_normal_forces.png")


@pytest.mark.slow
def test_grasp_creep_is_the_soft_friction_regularisation_of_the_pad_contacts(setup):
    # A held object creeps under MuJoCo's soft friction: a friction row with regulariser R
    # and reference acceleration -B v (B = 2 / (dmax timeconst)) carries f only while the
    # contact slips at v = R f / B, so the weight m g, shared by the three pads, makes the
    # object creep at about R m g / (3 B). 6 s of the grasp phase, CPU MuJoCo.
    import mujoco

    from armhand_jax.sim import world_keys
    from armhand_jax.sim.validate import run_mujoco

    cfg, st = setup
    eng = st.engine
    m = st.plant.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = st.world.qpos0
    mujoco.mj_forward(m, d)
    R = np.mean([d.efc_R[c.efc_address + 1] for c in d.contact[:d.ncon]])
    B = np.mean([d.efc_KBIP[c.efc_address + 1, 1] for c in d.contact[:d.ncon]])
    v_pred = R * st.world.meta["object"]["mass"] * 9.81 / (3 * B)
    r = run_mujoco(eng, st.params, None, st.world.qpos0, st.world.qvel0, world_keys(0, 1)[0],
                   eng.n_logs_for(6.0))
    lg = r.log
    p_a, q_a = ch5.palm_poses(st, np.asarray(lg.q))
    rel = np.einsum("tji,tj->ti", ch5._qmat(q_a), np.asarray(lg.object_pos) - p_a)
    t = np.asarray(lg.t)
    late = t > 3.0
    v = np.polyfit(t[late], rel[late, 2], 1)[0]   # palm z points down: creep downwards
    assert v == pytest.approx(v_pred, rel=0.2)
    np.testing.assert_allclose(np.asarray(lg.normal_force)[-1], [5.0, 5.0, 10.0], atol=0.01)


def test_summary_over_worlds_gives_mean_and_max(setup):
    cfg, st = setup
    traj, _ = _synthetic(cfg, st, dt=0.1)
    one = ch5.evaluate(cfg, traj, st)["summary"]["arm_hand"]
    two_traj = {k: (v if k == "t" else np.concatenate([v, v], axis=0)) for k, v in traj.items()}
    two_traj["normal_force"][1, :, 2] -= 0.5          # world 1: thumb 0.5 N short throughout
    r = ch5.evaluate(cfg, two_traj, st)
    assert len(r["worlds"]) == 2
    s = r["summary"]["arm_hand"]
    assert s["stiff_y_max_abs_m"]["mean"] == pytest.approx(one["stiff_y_max_abs_m"])
    e = s["normal_force_error_rms_settled_N"]
    assert e["max"][2] == pytest.approx(0.5) and e["mean"][2] == pytest.approx(0.25)
