"""Chapter 4 case-study evaluator (armhand_jax.cases.ch4) on synthetic trajectories with known
metrics, and a short closed-loop regrasp in CPU MuJoCo that must not diverge."""

from __future__ import annotations

import os

import numpy as np
import pytest

from armhand_jax import cases
from armhand_jax.cases import ch4

ROOT = os.path.dirname(os.path.dirname(__file__))
CFG = {n: os.path.join(ROOT, "configs", f"ch4_{n}.yaml") for n in ch4.CASES}


def _quat_y(theta):
    """(T, 4) [w, x, y, z] rotations about +y."""
    theta = np.asarray(theta, float)
    return np.stack([np.cos(theta / 2), 0 * theta, np.sin(theta / 2), 0 * theta], -1)


def _synthetic(T=100, W=2):
    """A trajectory dict whose metrics are known in closed form (see each test)."""
    t = np.arange(T) * 0.01
    p_od = np.zeros((W, T, 3))
    p_od[..., 2] = 0.15
    pos = p_od.copy()
    # world 0: x error 3 mm for the first half, 0 after; world 1: 1 mm all along
    pos[0, : T // 2, 0] = 3e-3
    th = np.zeros((W, T))
    th[0, 10] = 0.02                     # one orientation spike in world 0
    fn = np.full((W, T, 4), 10.0)
    fnd = np.full((W, T, 4), 10.0)
    fnd[0, :, 2] = 10.5                  # finger 3: 0.5 N error all along (world 0)
    U = np.linspace(0.2, 0.004, T)[None].repeat(W, 0)
    if W > 1:
        pos[1, :, 0] = -1e-3
        th[1] = 0.005
        fn[1, -5:, 1] = 9.0              # finger 2: 1 N error on the last 5 of 10 final records
        U[1] *= 0.5
    return {
        "t": t, "object_pos": pos, "object_quat": _quat_y(th),
        "normal_force": fn, "info.normal_force_desired": fnd, "info.p_od": p_od,
        "info.quat_od": _quat_y(np.zeros((W, T))), "info.grasp_cost": U,
        "info.f_nabla": np.zeros((W, T, 4, 3)),
    }


class _Cfg(dict):
    """The bits of a config the evaluator reads (item and attribute access, as Config)."""

    def __getattr__(self, k):
        try:
            return self[k]
        except KeyError:
            raise AttributeError(k) from None


def _cfg(case, **world_params):
    return _Cfg(task={"case": case}, world={"params": world_params},
                controller={"name": "object_impedance", "params": {"K_p": 3000.0}})


def test_cases_are_registered():
    for name in ch4.CASES:
        assert cases.get(name) is ch4


def test_regrasp_metrics_of_a_synthetic_run():
    traj = _synthetic()
    ev = ch4.evaluate(_cfg("regrasp"), traj, None)
    w0, w1 = ev["worlds"]
    assert w0["object_position_error_max_m"] == pytest.approx(3e-3)
    assert w0["object_position_error_rms_m"] == pytest.approx(3e-3 / np.sqrt(2))
    assert w1["object_position_error_rms_m"] == pytest.approx(1e-3)
    assert w0["object_orientation_error_max_rad"] == pytest.approx(0.02, rel=1e-6)
    assert w1["object_orientation_error_max_rad"] == pytest.approx(0.005, rel=1e-6)
    assert w0["normal_force_error_final_N"] == pytest.approx(0.5)
    assert w1["normal_force_error_final_N"] == pytest.approx(0.5)   # 1 N on half the 10 %
    assert w0["grasp_cost_initial"] == pytest.approx(0.2)
    assert w0["grasp_cost_final"] == pytest.approx(0.004)
    assert w0["grasp_cost_ratio"] == pytest.approx(0.02)
    assert w0["contact_lost"] is False
    assert w0["aims"] == {"grasp_cost_final_le_5pct": True, "normal_force_error_le_0.2N": False,
                          "object_position_error_le_5mm": True}
    s = ev["summary"]
    assert s["object_position_error_max_m"] == pytest.approx(3e-3)   # the worst world
    assert s["grasp_cost_initial"] == pytest.approx(0.2)
    assert s["normal_force_error_final_per_finger_N"] == pytest.approx([0, 0.5, 0.5, 0])
    for key in ("grasp_cost_initial", "grasp_cost_final", "normal_force_error_final_N",
                "object_position_error_max_m", "object_position_error_rms_m",
                "object_orientation_error_max_rad", "contact_lost"):
        assert key in s


def test_object_motion_metrics_and_contact_loss():
    traj = _synthetic()
    traj["normal_force"][1, 50, 3] = -0.01
    ev = ch4.evaluate(_cfg("object_motion"), traj, None)
    assert ev["worlds"][0]["contact_lost"] is False
    assert ev["worlds"][1]["contact_lost"] is True
    assert ev["summary"]["contact_lost"] is True
    assert ev["summary"]["aims"] == {"object_position_error_rms_le_2mm": False}
    assert ev["worlds"][1]["aims"] == {"object_position_error_rms_le_2mm": True}


def test_environment_interaction_force_and_its_prediction():
    """A run that sits exactly at the impedance's equilibrium: p_o = (K_p p_od + K_e x_r) /
    (K_p + K_e) per axis; then |h_e| equals the prediction."""
    traj = _synthetic(W=1)
    K_e, x_r = np.array([5000.0, 5000.0, 0.0]), np.array([0.0, 0.06, 0.0])
    K_p = 3000.0
    p_od = np.array([0.05, 0.25])
    p_o = (K_p * p_od + K_e[:2] * x_r[:2]) / (K_p + K_e[:2])
    traj["info.p_od"][0, :, [0, 2]] = p_od[:, None]
    traj["object_pos"][0, :, [0, 2]] = p_o[:, None]
    cfg = _cfg("environment", environment={"stiffness": K_e.tolist(), "rest": x_r.tolist()})
    ev = ch4.evaluate(cfg, traj, None)
    w = ev["worlds"][0]
    h = K_e[:2] * (x_r[:2] - p_o)
    assert w["interaction_force_final_N"] == pytest.approx(np.linalg.norm(h))
    assert w["interaction_force_predicted_N"] == pytest.approx(np.linalg.norm(h))
    assert w["interaction_force_predicted_xz_N"] == pytest.approx(list(h))
    assert w["interaction_force_rel_error"] == pytest.approx(0.0, abs=1e-9)
    assert w["aims"]["interaction_force_within_10pct"] is True
    assert "interaction_force_final_N" in ev["summary"]



def test_unilateral_environment_pushes_only_below_the_surface_and_has_no_horizontal_force():
    """The unilateral surface at z_r: the object held at the impedance's equilibrium below it
    (z_o = (K_p z_od + K_e z_r) / (K_p + K_e)) feels K_e (z_r - z_o) upwards and nothing along
    x, whatever its x; above the surface it feels nothing and the prediction is zero."""
    K_e, x_r, K_p = np.array([5000.0, 5000.0, 0.0]), np.array([0.0, 0.06, 0.0]), 1000.0
    env = {"stiffness": K_e.tolist(), "rest": x_r.tolist(), "unilateral": True}
    for z_od, touching in ((0.05, True), (0.08, False)):
        traj = _synthetic(W=1)
        z_o = (K_p * z_od + K_e[1] * x_r[1]) / (K_p + K_e[1]) if touching else z_od
        traj["info.p_od"][0, :, 0], traj["info.p_od"][0, :, 2] = 0.05, z_od
        traj["object_pos"][0, :, 0], traj["object_pos"][0, :, 2] = 0.05, z_o
        cfg = _cfg("environment", environment=env)
        cfg["controller"]["params"]["K_p"] = K_p
        w = ch4.evaluate(cfg, traj, None)["worlds"][0]
        h_z = K_e[1] * (x_r[1] - z_o) if touching else 0.0
        assert w["interaction_force_final_xz_N"] == pytest.approx([0.0, h_z])
        assert w["interaction_force_predicted_xz_N"] == pytest.approx([0.0, h_z])
        if touching:
            assert h_z > 0
            assert w["interaction_force_rel_error"] == pytest.approx(0.0, abs=1e-9)
        else:
            assert w["interaction_force_rel_error"] is None
    # the bilateral spring of (4.10) at the same poses pulls along x too
    h = ch4.interaction_force(np.array([0.05, 0.05]), K_e[:2], x_r[:2], unilateral=False)
    assert h == pytest.approx([-250.0, 50.0])


def test_prediction_includes_the_weight_the_nominal_object_mass_leaves_out():
    """With the 95 % nominal object mass of 4.2 the controller's g_o holds 0.95 m g, so at
    rest K_p (p_od - p_o) + K_e (x_r - p_o) + f_u = 0 with f_u = (m - m_nominal) g; the
    evaluator reads both masses and g from the setup and predicts h_e at that rest point."""
    from types import SimpleNamespace as NS

    K_e, x_r, K_p = np.array([5000.0, 5000.0, 0.0]), np.array([0.0, 0.06, 0.0]), 1000.0
    g = np.array([0.0, 0.0, -9.81])
    body = lambda mass: NS(body_mass=np.array([0.0, mass]), body_ipos=np.zeros((2, 3)),  # noqa: E731
                           opt=NS(gravity=g))
    setup = NS(world=NS(system=NS(mj_model=body(1.0), object_body_id=1)),
               nominal=NS(model=body(0.95), mj_model=body(1.0)), randomize=None)
    f_u = ch4.uncompensated_weight(setup)
    assert f_u == pytest.approx([0.0, -0.05 * 9.81])
    z_od = 0.05
    z_o = (K_p * z_od + K_e[1] * x_r[1] + f_u[1]) / (K_p + K_e[1])
    traj = _synthetic(W=1)
    traj["info.p_od"][0, :, 0], traj["info.p_od"][0, :, 2] = 0.05, z_od
    traj["object_pos"][0, :, 0], traj["object_pos"][0, :, 2] = 0.05, z_o
    cfg = _cfg("environment", environment={"stiffness": K_e.tolist(), "rest": x_r.tolist(),
                                           "unilateral": True})
    cfg["controller"]["params"]["K_p"] = K_p
    w = ch4.evaluate(cfg, traj, setup)["worlds"][0]
    h_z = K_e[1] * (x_r[1] - z_o)
    assert h_z == pytest.approx(5000 * 1000 / 6000 * 0.01 + 5 / 6 * 0.05 * 9.81)
    assert w["interaction_force_predicted_xz_N"] == pytest.approx([0.0, h_z])
    assert w["interaction_force_rel_error"] == pytest.approx(0.0, abs=1e-9)
    assert w["interaction_force_predicted_exact_model_N"] == pytest.approx(5000 / 6 * 0.01)
    assert w["object_weight_uncompensated_xz_N"] == pytest.approx(list(f_u))
    # without a setup (or for a randomized plant) nothing is known: the exact-model prediction
    assert ch4.uncompensated_weight(None) == pytest.approx([0.0, 0.0])
    assert ch4.uncompensated_weight(NS(**{**vars(setup), "randomize": object()})) == \
        pytest.approx([0.0, 0.0])


def test_unknown_case_names_the_valid_ones():
    from armhand_jax.errors import ConfigError

    with pytest.raises(ConfigError, match="regrasp"):
        ch4.evaluate(_cfg("regrasping"), _synthetic(), None)


def test_plots_are_written(tmp_path):
    traj = _synthetic(W=1)
    cfg = _cfg("environment", environment={"stiffness": [5000.0, 5000.0, 0.0],
                                           "rest": [0.0, 0.06, 0.0]})
    files = ch4.plots(str(tmp_path), cfg, traj, None)
    assert len(files) == 5
    for f in files:
        assert os.path.getsize(f) > 1000


def test_regrasp_closed_loop_does_not_diverge_in_mujoco():
    """The regrasp config (object_impedance, thesis noise and nominal mismatch) for 0.3 s in
    CPU MuJoCo: no divergence, the grasp cost falls below 5 % of its start, the object stays
    within the 5 mm aim of issue 5."""
    from armhand_jax.config import load_config
    from armhand_jax.sim import world_keys
    from armhand_jax.sim.setup import from_config
    from armhand_jax.sim.validate import run_mujoco

    cfg = load_config(CFG["regrasp"])
    st = from_config(cfg)
    eng = st.engine
    r = run_mujoco(eng, st.params, None, st.world.qpos0, st.world.qvel0, world_keys(0, 1)[0],
                   eng.n_logs_for(0.3))
    assert not r.diverged
    lg = r.log
    traj = {"t": np.asarray(lg.t)[None][0], "object_pos": np.asarray(lg.object_pos)[None],
            "object_quat": np.asarray(lg.object_quat)[None],
            "normal_force": np.asarray(lg.normal_force)[None]}
    for k, v in lg.info.items():
        traj[f"info.{k}"] = np.asarray(v)[None]
    ev = ch4.evaluate(cfg, traj, st)["worlds"][0]
    assert np.isfinite(np.asarray(lg.q)).all()
    assert ev["grasp_cost_final"] < 0.05 * ev["grasp_cost_initial"]
    assert ev["object_position_error_max_m"] < 5e-3
    assert not ev["contact_lost"]
