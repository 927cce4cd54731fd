"""The 3.2 case study from its config: the evaluator (armhand_jax.cases.ch3) on a synthetic
trajectory with known answers, and a short closed-loop run of the configured planner +
parallel force/pose controller on CPU MuJoCo through ``armhand simulate``."""

import json
import os
import types

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from armhand_jax import cases, cli
from armhand_jax.config import load_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CH3 = os.path.join(ROOT, "configs", "ch3_dual_arm_box.yaml")


@pytest.fixture(scope="module")
def world():
    from armhand_jax import worlds

    cfg = load_config(CH3)
    return cfg, worlds.build(cfg.world, cfg.sim)


def _synthetic(w, T=60, dt=0.01):
    """A trajectory of one world with known values: joints drifting linearly from q0, the
    manipulability task removed at record 10 and reinserted at 30, forces decaying to f_d."""
    n, N = w.system.n, 4
    t = dt * np.arange(T)
    drift = np.linspace(0, 1, T)[:, None] * np.linspace(-0.1, 0.1, n)[None, :]
    q = np.asarray(w.q0)[None, :] + drift
    active = np.ones((T, 3))
    active[10:30, 2] = 0.0
    f_d = np.array([2.0, 2.0, 0.2, 0.2])
    f_n = f_d[None, :] + np.exp(-t)[:, None] * np.array([0.5, -0.5, 0.1, -0.1])
    pos = np.tile([0.001, 0.0, 0.102], (T, 1))
    a = 0.01  # object angle about +y
    quat = np.tile([np.cos(a / 2), 0.0, np.sin(a / 2), 0.0], (T, 1))
    costs = np.stack([np.linspace(0, 0.02, T), np.zeros(T)], -1)
    sig = np.zeros((T, 7))
    sig[:, 0] = np.exp(-5 * t) * 1e-4
    sig[:, 1:3] = np.exp(-5 * t)[:, None] * np.array([0.02, 0.01])
    traj = {"t": t, "q": q[None], "normal_force": f_n[None], "object_pos": pos[None],
            "object_quat": quat[None], "tau": np.zeros((1, T, n)),
            "diverged": np.zeros((1, T), bool),
            "info.object_error": np.zeros((1, T, 3 * N)), "info.active": active[None],
            "info.rho": active[None], "info.costs": costs[None], "info.sigmas": sig[None],
            "info.q_d": q[None], "info.main_residual": np.zeros((1, T, 3 * N))}
    return traj, q, f_d, f_n, pos, a


def test_evaluator_recovers_the_known_quantities_of_a_synthetic_trajectory(world, tmp_path):
    cfg, w = world
    traj, q, f_d, f_n, pos, a = _synthetic(w)
    setup = types.SimpleNamespace(world=w)
    ev = cases.get("dual_arm_box")
    assert cases.evaluator(cfg) is ev
    res = ev.evaluate(cfg, traj, setup)
    m = res["worlds"][0]
    t = traj["t"]
    # stack history from the logged stack status
    assert m["stack_history"] == [
        {"t": t[10], "task": "manipulability", "event": "removed"},
        {"t": t[30], "task": "manipulability", "event": "reinserted"}]
    assert m["task_removed_at_s"]["moment_residual"] == []
    # simplified manipulability (3.41), thesis joint numbers (1-based)
    qf = q[-1]
    s2 = lambda *j: 0.5 * sum(np.sin(qf[i - 1]) ** 2 for i in j)  # noqa: E731
    ref = [s2(2, 3, 4, 5), s2(2, 6, 7), s2(9, 10, 11, 12), s2(9, 13, 14)]
    np.testing.assert_allclose(m["manipulability_final"], ref, rtol=1e-12)
    np.testing.assert_allclose(m["manipulability_shortfall_final"],
                               np.maximum(np.array([1.8, 1.3, 1.8, 1.3]) - ref, 0), rtol=1e-12)
    # force errors: mean of f_d - f_n over the last 0.5 s
    late = t >= t[-1] - 0.5 + 1e-12
    np.testing.assert_allclose(m["normal_force_error_final_N"], (f_d - f_n)[late].mean(0),
                               rtol=1e-12)
    # object pose offset: desired (0, 0.1, 0) minus actual (x, z, angle about +y)
    np.testing.assert_allclose(m["object_pose_offset_final"], [-0.001, -0.002, -a], atol=1e-12)
    assert m["joint_limit_cost_max"] == pytest.approx(0.02)
    assert m["moment_residual_final"] == pytest.approx(sig_final := 1e-4 * np.exp(-5 * t[-1]))
    assert sig_final > 0
    np.testing.assert_allclose(m["symmetric_grasp_error_final_m"],
                               np.exp(-5 * t[-1]) * np.array([0.02, 0.01]), rtol=1e-12)
    assert m["joint_limit_margin_mechanical_min_rad"] == pytest.approx(
        1.74 - np.abs(q).max(), abs=1e-12)
    # fingertip distances against MuJoCo C's site positions at the last record
    mm, d = w.mj_model, mujoco.MjData(w.mj_model)
    mins = []
    for k in range(len(t)):
        d.qpos[w.system.qpos_adr] = q[k]
        for j in range(4):  # the pads compressed by f_n / k (the slide joints' coordinate)
            d.qpos[mm.jnt_qposadr[mm.joint(f"pad{j + 1}").id]] = f_n[k, j] / 1000.0
        mujoco.mj_forward(mm, d)
        p = np.array([d.geom(f"pad{j}_geom").xpos for j in (3, 4)])
        mins.append(np.linalg.norm(p[0] - p[1]))
        if k == len(t) - 1:  # pad axes (site z) against the faces' normals (top: +z)
            z = d.site_xmat[[f.tip_site_id for f in w.system.fingers]].reshape(-1, 3, 3)[:, :, 2]
            # outward normals of the top, bottom, top, bottom faces turned by a about +y
            n_w = np.array([1.0, -1.0, 1.0, -1.0])[:, None] * np.array([np.sin(a), 0, np.cos(a)])
    assert m["finger_distance_min_m"]["3-4"] == pytest.approx(min(mins), abs=1e-12)
    tilt = np.arccos(np.minimum(np.abs(np.sum(z * n_w, axis=1)), 1.0))
    np.testing.assert_allclose(m["pad_tilt_final_rad"], tilt, atol=1e-9)
    summary = res["summary"]["ch3"]
    assert summary["stack_history"] == m["stack_history"] and summary["n_worlds"] == 1
    # Theorem 1 per finger: planar rows (x, z, theta) for 3 joints, (x, z) for 2; the printed
    # gains 2e5 I, 150 I hold for some rho on the 2-joint fingers at their final configuration
    th = summary["theorem1"]["fingers"]
    assert [f["rows"] for f in th] == [[0, 2, 4], [0, 2], [0, 2, 4], [0, 2]]
    assert th[1]["thesis_final"]["holds"] and th[3]["thesis_final"]["holds"]
    for f in th:
        b = f["bounds_final"]
        assert 0 < b["lambda_m"] <= b["lambda_M"] and b["cond_max"] >= 1.0
    json.dumps(res)  # JSON-ready
    files = ev.plots(str(tmp_path), cfg, traj, setup)
    assert len(files) == 6 and all(os.path.getsize(f) > 1000 for f in files)


def test_evaluator_without_the_planners_info_reports_the_plant_metrics_only(world):
    cfg, w = world
    traj, *_ = _synthetic(w)
    plain = {k: v for k, v in traj.items() if not k.startswith("info.")}
    m = cases.get("dual_arm_box").evaluate(cfg, plain, types.SimpleNamespace(world=w))["worlds"][0]
    assert "normal_force_error_final_N" in m and "stack_history" not in m


@pytest.mark.slow  # 86 s on 2 cores (controller compile)
def test_configured_controller_runs_a_few_periods_on_mujoco_and_logs_its_info(tmp_path):
    """The config's controller is the planner (3.20) + parallel force/pose law (3.21): a few
    control periods from the initial grasp on CPU MuJoCo, with its info in the trajectory and
    the case metrics in metrics.json. The gains of this config (thesis's k_t1 = 30 on the
    scalar moment residual, K_t2 = 73.5 I_2 on the symmetric grasp) reach the planner."""
    rc = cli.main(["simulate", CH3, "--engine", "mujoco", "--out", str(tmp_path), "--x64",
                   "--no-progress", "--duration", "0.003",
                   "--set", "controller.params.duration=0.003", "--set", "output.plots=false",
                   "--set", "output.log_every=5"])
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    traj = np.load(tmp_path / "trajectory.npz")
    assert m["controller"] == "parallel_force" and m["case"] == "dual_arm_box"
    assert m["control_period_s"] == pytest.approx(1e-4)
    T = len(traj["t"])
    assert T == 6 and not traj["diverged"].any()
    for k in ("q_d", "active", "rho", "costs", "sigmas", "object_error", "force_error",
              "finger_pose_error"):
        assert f"info.{k}" in traj, k
    assert traj["info.sigmas"].shape == (1, T, 7) and traj["info.active"].shape == (1, T, 3)
    # at t = 0 the reference is the measured grasp: the finger pose errors vanish and the
    # force errors are f_d minus the world's initial (weight-supporting) pad forces
    assert np.abs(traj["info.finger_pose_error"][0, 0]).max() < 1e-9
    np.testing.assert_allclose(traj["info.force_error"][0, 0],
                               np.array([2.0, 2.0, 0.2, 0.2]) - traj["normal_force"][0, 0],
                               atol=1e-9)
    # the rho of the tasks fade in from 0 (3.17) and the pads keep contact
    assert traj["info.rho"][0, 0].max() == 0.0 and traj["info.rho"][0, -1].min() > 0.0
    assert np.all(traj["normal_force"] > 0.0)
    w = m["worlds"][0]
    for k in ("stack_history", "moment_residual_final", "symmetric_grasp_error_final_m",
              "manipulability_final", "normal_force_error_final_N", "joint_limit_cost_max",
              "collision_cost_max", "object_pose_offset_final"):
        assert k in w, k


def test_config_gains_reach_the_planner_in_the_thesis_order(world):
    """3.2.4: k_t1 = 30 (scalar: the moment residual t1), K_t2 = 73.5 I_2 (the two rows of the
    symmetric grasp t2), K_t3 = 180 I_4 (the four manipulabilities t3)."""
    from armhand_jax.planner.case_study import ch3_problem

    cfg, w = world
    pl = cfg.controller.params.planner.to_dict()
    pr = ch3_problem(w.system, w.meta, w.q0, **pl)
    assert [float(g) for g in pr.params.task_gains] == [30.0, 73.5, 180.0]
    sizes = [int(np.size(pr.model.tasks[h](jnp.asarray(pr.q_tilde0), pr.params.task_params[h])))
             for h in range(3)]
    assert sizes == [1, 2, 4]
    assert float(pr.params.K_o) == 450.0
    np.testing.assert_allclose(np.asarray(pr.params.task_params[2]["w_d"]), [1.8, 1.3, 1.8, 1.3])


@pytest.mark.slow
def test_configured_controller_on_mjx_follows_cpu_mujoco(tmp_path):
    """The same config on MJX and on CPU MuJoCo (float64, 5 ms from the grasp): the planner
    + parallel force/pose loop gives the same joints and pad forces on both engines (a full
    4 s run agreed to 2e-9 rad and 2.4e-7 N)."""
    runs = {}
    for eng in ("mjx", "mujoco"):
        out = tmp_path / eng
        assert cli.main(["simulate", CH3, "--engine", eng, "--out", str(out), "--x64",
                         "--no-progress", "--duration", "0.005",
                         "--set", "controller.params.duration=0.005",
                         "--set", "output.plots=false", "--set", "output.log_every=5"]) == 0
        runs[eng] = np.load(out / "trajectory.npz")
    a, b = runs["mjx"], runs["mujoco"]
    assert len(a["t"]) == len(b["t"]) == 10
    np.testing.assert_allclose(a["q"], b["q"], atol=1e-9)
    np.testing.assert_allclose(a["normal_force"], b["normal_force"], atol=1e-6)
    np.testing.assert_allclose(a["info.force_error"], b["info.force_error"], atol=1e-6)
    assert np.abs(a["q"][0, -1] - a["q"][0, 0]).max() > 1e-6  # the loop moved the joints


def test_theorem1_gains_check_agrees_with_the_rho_scan_and_the_tuners_term(world):
    """Per finger at the initial grasp: holding for some rho is what the rho scan says, the
    reported ratios are > 1 for every condition exactly where that finger's penalty is 0 at
    margin 0, and the penalties add up to the tuner's Theorem 1 term."""
    from armhand_jax.cases.ch3 import PLANAR_ROWS, theorem1_gains_check
    from armhand_jax.control.parallel_force import (
        ParallelForceGains,
        Theorem1Bounds,
        Theorem1Gains,
        theorem1_rho_scan,
    )
    from armhand_jax.tune.task import THEOREM1_DEFAULTS, theorem1_term

    cfg, w = world
    c = cfg.controller.params
    q0 = np.asarray(w.system.q_from_qpos(np.asarray(w.qpos0)))
    k = float(w.meta["pad"]["stiffness"])
    res = theorem1_gains_check(w.system, q0, c.K_P, c.K_D, c.k_F, c.k_I, k)
    K_P, K_D = np.asarray(c.K_P, float), np.asarray(c.K_D, float)
    rhos = jnp.asarray(np.logspace(-3, 4, 141))
    for j, r in enumerate(res):
        rows = list(PLANAR_ROWS[len(w.system.fingers[j].q_index)])
        assert r["rows"] == rows
        b = r["bounds"]
        scan = theorem1_rho_scan(
            Theorem1Gains(K_P=jnp.asarray(K_P[rows]), K_D=jnp.asarray(K_D[rows]),
                          k_F=float(np.asarray(c.k_F)[j]), k_I=float(c.k_I)),
            Theorem1Bounds(b["lambda_m"], b["lambda_M"], b["k_c"], 0.0, 0.01, 1.0, k), rhos)
        assert r["holds_corrected"] == bool(np.any(np.asarray(scan.holds_corrected)))
        assert (r["penalty"] == 0.0) == (min(r["ratio"].values()) >= 1.05 * (1 - 1e-6))
    lg = lambda v, n: jnp.log(jnp.broadcast_to(jnp.asarray(v, float), (n,)))  # noqa: E731
    gains = ParallelForceGains(K_P=lg(K_P, 6), K_D=lg(K_D, 6), k_F=lg(c.k_F, 4),
                               k_I=lg(c.k_I, 4), arm_kp=lg(1.0, 4), arm_kd=lg(1.0, 4))
    term = theorem1_term({**THEOREM1_DEFAULTS, "weight": 1.0}, [r["bounds"] for r in res],
                         [r["rows"] for r in res], k)
    np.testing.assert_allclose(float(term(gains)), sum(r["penalty"] for r in res), rtol=1e-5)
