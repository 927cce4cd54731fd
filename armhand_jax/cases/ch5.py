"""Evaluator of the chapter 5 case study (thesis 5.2, ``task.case: arm_hand``): the metrics and
figures of 5.2.1 from a closed-loop run of the WAM world.

Phases come from ``task.phases`` (``grasp``, ``motion``, ``press``: [start, end] s), the set
points from ``task.normal_force``, the plan from ``task.trajectory`` (``profile: quintic``,
``displacement`` (3,) in the base frame, ``align_object_x``), timed by the motion phase. The
planned object trajectory is rebuilt here from the task and the measured object pose at t = 0
(it does not trust the controller's plan; the two are compared, ``plan_mismatch_m``).

Quantities (world = WAM base frame; per world, and summarised over worlds):

* normal-force errors per phase (set point - measured ``k dl`` of the pads, Fig. 5.3): RMS,
  max |.|, mean, per finger (F1, F2, thumb); ``settled`` = the grasp phase after
  ``task.settle`` s (default 2 s);
* ``contact_lost``: a measured normal force <= 0 anywhere; the minimum force per phase;
* the object's slip in the hand: the object's position and orientation in the palm frame
  relative to t = 0 (the palm pose from the plant's forward kinematics of the measured q),
  and its steady creep rate over the settled grasp (least-squares slope, palm axes);
* the pose error of the object (5.9) with measured pose, Fig. 5.7: dp_o = p_od - p_o, the
  vector part of Q_od * Q_o^-1, per base axis, RMS and max |.| per phase -- the stiff axis y
  (position) and about y (the masked components), the compliant x, z;
* the CLIK error, Fig. 5.6, (5.9) with the planned joint positions q_r of (5.6)/(5.7): the
  object pose p_or from the forward kinematics of q_r (the object rigidly in the palm as at
  t = 0); q_r is the controller's ``info.arm.q_e``, the joints whose kinematics the CLIK
  compares with the reference of the same period (the commanded ``q_r`` is one integration
  step ahead, v dt, 0.2 mm at the motion's peak speed), falling back to ``info.arm.q_r``.
  Reported twice: against the planned object pose (5.9 as printed: it contains the
  compliant displacement of the impedance reference) and against the impedance reference
  (the inverse-kinematics error proper, what the CLIK drives to zero);
* the wrist's tracking of the impedance reference (measured palm - reference), per axis;
* the wrist wrench h_a (Fig. 5.5; the wrench the hand exerts on the arm, about the palm
  origin, world axes) and the interaction wrench fed to the filter (masked);
* compliance: along the human's push direction, the impedance reference's displacement
  d^T (p_r - p_d) and the object's d^T (p_o - p_od) against the applied force, next to what
  the impedance (5.2) predicts for that force (M_d x'' + K_d x' + K x = F, integrated here,
  and the static K^-1 F); the least-squares compliance (m/N) against 1/K;
* the press: the interaction force along z on the table and the impedance's prediction
  K_z (z_r_blocked - z_d) from the reference held at the table.

The controller's info (``info.arm.*``, ``info.hand.*``, see
:func:`armhand_jax.control.wrist_impedance.wrist_impedance_controller`) is used when present;
a run under another controller gets the plant-side metrics only.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import mujoco
import numpy as np

from armhand_jax._util import plain
from armhand_jax.errors import ConfigError

FINGERS = ("F1", "F2", "thumb")
PHASES = ("grasp", "motion", "press")


# ----------------------------------------------------------------------------------------------
# numpy quaternion helpers ([w, x, y, z], batched on leading axes)
# ----------------------------------------------------------------------------------------------
def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, v1 = a[..., :1], a[..., 1:]
    w2, v2 = b[..., :1], b[..., 1:]
    w = w1 * w2 - np.sum(v1 * v2, axis=-1, keepdims=True)
    v = w1 * v2 + w2 * v1 + np.cross(v1, v2)
    return np.concatenate([w, v], axis=-1)


def _qconj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qmat(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _mat_quat(R: np.ndarray) -> np.ndarray:
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, r in enumerate(flat):
        mujoco.mju_mat2Quat(out[i], np.ascontiguousarray(r).ravel())
    return out.reshape(R.shape[:-2] + (4,))


def _rotvec_quat(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1, keepdims=True)
    s = np.where(th > 1e-12, np.sin(th / 2) / np.where(th > 1e-12, th, 1.0), 0.5)
    return np.concatenate([np.cos(th / 2), s * w], axis=-1)


def quat_error(q_d: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(..., 3) vector part of Q_d * Q^-1 (short way round), world frame, as (5.9)."""
    e = _qmul(q_d, _qconj(q))
    return np.where(e[..., :1] < 0, -1.0, 1.0) * e[..., 1:]


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation vector of the shortest rotation taking unit a onto unit b."""
    c = np.cross(a, b)
    s = np.linalg.norm(c)
    ang = np.arctan2(s, float(np.dot(a, b)))
    return c * (ang / s) if s > 1e-12 else np.zeros(3)


def quintic(s: np.ndarray) -> np.ndarray:
    """Rest-to-rest fifth-order time law sigma(s) on [0, 1] (clipped outside)."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


# ----------------------------------------------------------------------------------------------
# task
# ----------------------------------------------------------------------------------------------
_plain = plain  # nested mappings/sequences as plain dicts and lists


def task_of(cfg) -> dict:
    """The checked ``task`` section: phases, set points, plan, settle time."""
    task = _plain(cfg["task"] if "task" in cfg else {})
    phases = task.get("phases") or {}
    bad = set(phases) - set(PHASES)
    if bad:
        raise ConfigError(f"task.phases: unknown phases {sorted(bad)}; valid: "
                          f"{', '.join(PHASES)}")
    ph = {}
    for k in PHASES:
        if k not in phases:
            raise ConfigError(f"task.phases.{k}: missing ([start, end] s); the arm_hand case "
                              f"needs {', '.join(PHASES)}")
        v = np.asarray(phases[k], float)
        if v.shape != (2,) or not v[1] > v[0]:
            raise ConfigError(f"task.phases.{k}: [start, end] with end > start, got "
                              f"{phases[k]!r}")
        ph[k] = (float(v[0]), float(v[1]))
    f = np.asarray(task.get("normal_force", [5.0, 5.0, 10.0]), float)
    if f.shape != (3,):
        raise ConfigError(f"task.normal_force: three forces (F1, F2, thumb), got {f.tolist()}")
    tr = dict(task.get("trajectory") or {})
    bad = set(tr) - {"profile", "displacement", "align_object_x"}
    if bad:
        raise ConfigError(f"task.trajectory: unknown keys {sorted(bad)}; valid: profile, "
                          "displacement, align_object_x")
    if tr.get("profile", "quintic") != "quintic":
        raise ConfigError(f"task.trajectory.profile: {tr['profile']!r}; valid: 'quintic'")
    dp = np.asarray(tr.get("displacement", [0.0, 0.0, 0.0]), float)
    if dp.shape != (3,):
        raise ConfigError(f"task.trajectory.displacement: 3 values, got {dp.tolist()}")
    bad = set(task) - {"case", "phases", "normal_force", "trajectory", "settle"}
    if bad:
        raise ConfigError(f"task: unknown keys {sorted(bad)} for case arm_hand; valid: case, "
                          "phases, normal_force, trajectory, settle")
    return {"phases": ph, "normal_force": f, "displacement": dp,
            "align_object_x": bool(tr.get("align_object_x", False)),
            "settle": float(task.get("settle", 2.0))}


def planned_object(t: np.ndarray, p0: np.ndarray, quat0: np.ndarray, task: Mapping):
    """Planned object pose at times ``t`` (T,): positions (T, 3) and quaternions (T, 4).

    From the object pose (p0, quat0) at t = 0, at rest until the motion phase, then a
    fifth-order rest-to-rest motion by ``displacement`` and, with ``align_object_x``, the
    rotation taking the object's x axis onto the world x (about the fixed axis of that
    rotation), held afterwards.
    """
    t0, t1 = task["phases"]["motion"]
    sig = quintic((np.asarray(t) - t0) / (t1 - t0))[:, None]
    rv = np.zeros(3)
    if task["align_object_x"]:
        rv = _rotation_between(_qmat(quat0)[:, 0], np.array([1.0, 0.0, 0.0]))
    p = p0 + sig * task["displacement"]
    q = _qmul(_rotvec_quat(sig * rv), np.broadcast_to(quat0, (len(sig), 4)))
    return p, q


# ----------------------------------------------------------------------------------------------
# forward kinematics of the plant (MuJoCo C)
# ----------------------------------------------------------------------------------------------
def palm_poses(setup, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Palm positions (T, 3) and quaternions (T, 4) of the plant at joint vectors q (T, n)."""
    m = setup.plant.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(setup.world.qpos0)
    adr = np.asarray(setup.plant.qpos_adr)
    palm = int(setup.plant.arms[0].palm_body_id)
    P, Q = np.empty((len(q), 3)), np.empty((len(q), 4))
    for k, qk in enumerate(np.asarray(q, float)):
        d.qpos[adr] = qk
        mujoco.mj_kinematics(m, d)
        P[k], Q[k] = d.xpos[palm], d.xquat[palm]
    return P, Q


def _compose(p_a, q_a, r_rel, q_rel):
    """Pose palm (p_a, q_a) composed with a fixed relative pose (r_rel in palm coordinates)."""
    return p_a + np.einsum("tij,j->ti", _qmat(q_a), r_rel), _qmul(q_a, np.broadcast_to(
        q_rel, q_a.shape))


# ----------------------------------------------------------------------------------------------
# statistics
# ----------------------------------------------------------------------------------------------
def _mask(t, span):
    return (t >= span[0] - 1e-9) & (t < span[1] - 1e-9)


def _stats(x: np.ndarray, sel: np.ndarray) -> dict:
    """RMS, max |.|, mean per component over the selected samples (lists of floats)."""
    x = np.asarray(x, float)[sel]
    if x.shape[0] == 0:
        return {"rms": None, "max_abs": None, "mean": None}
    return {"rms": np.sqrt(np.mean(x**2, axis=0)).tolist(),
            "max_abs": np.max(np.abs(x), axis=0).tolist(),
            "mean": np.mean(x, axis=0).tolist()}


def _axes(x: np.ndarray, sel: np.ndarray, names=("x", "y", "z")) -> dict:
    s = _stats(x, sel)
    if s["rms"] is None:
        return {}
    return {a: {"rms": s["rms"][i], "max_abs": s["max_abs"][i], "mean": s["mean"][i]}
            for i, a in enumerate(names)}


def impedance_response(t: np.ndarray, force: np.ndarray, M: float, D: float, K: float,
                       dt: float = 1e-3) -> np.ndarray:
    """Response x(t) of M x'' + D x' + K x = F(t) from rest, F sampled at ``t`` (linearly
    interpolated onto steps of ``dt``, semi-implicit Euler as the filter), read at ``t``."""
    tf = np.arange(t[0], t[-1] + 0.5 * dt, dt)
    F = np.interp(tf, t, force)
    x = v = 0.0
    xs = np.empty_like(tf)
    for k, f in enumerate(F):
        xs[k] = x
        v += dt * (f - D * v - K * x) / M
        x += dt * v
    return np.interp(t, tf, xs)


def _impedance_gains(setup) -> dict | None:
    """Positive impedance gains of the setup's wrist_impedance controller, or None."""
    try:
        from armhand_jax.control.base import positive

        imp = setup.params["arm"].impedance
        return {k: np.asarray(positive(getattr(imp, k)), float) for k in ("M_d", "K_d", "K_p",
                                                                            "K_o")}
    except (AttributeError, KeyError, TypeError, IndexError):
        return None


# ----------------------------------------------------------------------------------------------
# evaluation
# ----------------------------------------------------------------------------------------------
def evaluate_world(traj: Mapping, w: int, setup, task: Mapping) -> dict:
    """The chapter 5 metrics of world ``w`` of ``traj`` (see the module notes)."""
    t = np.asarray(traj["t"], float)
    ph = task["phases"]
    sel = {k: _mask(t, v) for k, v in ph.items()}
    sel["settled"] = _mask(t, (ph["grasp"][0] + task["settle"], ph["grasp"][1]))
    info = {k[5:]: np.asarray(v[w]) for k, v in traj.items() if k.startswith("info.")}
    out: dict[str, Any] = {}

    # --- normal forces (Fig. 5.3)
    fn = np.asarray(traj["normal_force"][w], float)
    f_set = task["normal_force"]
    err = f_set - fn
    out["normal_force_setpoint_N"] = f_set.tolist()
    if "hand.f_nd" in info:  # the planner's self-balanced set points (held, 100 Hz)
        out["normal_force_planner_setpoint_N"] = info["hand.f_nd"][-1].tolist()
    out["normal_force_error_N"] = {k: _stats(err, sel[k]) for k in
                                   ("grasp", "settled", "motion", "press")}
    out["normal_force_min_phase_N"] = {k: (fn[sel[k]].min(axis=0).tolist() if sel[k].any()
                                           else None) for k in PHASES}
    out["contact_lost"] = bool((fn <= 0).any())
    out["contact_lost_at"] = float(t[np.argmax((fn <= 0).any(axis=1))]) \
        if out["contact_lost"] else None

    # --- object in the palm (slip / creep of the grasp)
    q = np.asarray(traj["q"][w], float)
    p_a, q_a = palm_poses(setup, q)
    p_o = np.asarray(traj["object_pos"][w], float)
    q_o = np.asarray(traj["object_quat"][w], float)
    R_a = _qmat(q_a)
    rel = np.einsum("tji,tj->ti", R_a, p_o - p_a)           # object centre, palm coordinates
    q_rel = _qmul(_qconj(q_a), q_o)                         # object orientation in the palm
    slip = rel - rel[0]
    slip_ang = 2 * np.arcsin(np.clip(np.linalg.norm(quat_error(q_rel, q_rel[0]), axis=-1),
                                     0, 1))
    out["object_slip_in_palm_m"] = {k: (float(np.linalg.norm(slip[sel[k]], axis=1).max())
                                        if sel[k].any() else None) for k in PHASES}
    st_ = sel["settled"]
    if st_.sum() > 2:  # steady creep of the held object (palm axes), least squares over time
        A = np.column_stack([t[st_], np.ones(st_.sum())])
        out["object_creep_rate_grasp_m_per_s"] = np.linalg.lstsq(
            A, slip[st_], rcond=None)[0][0].tolist()
    out["object_slip_in_palm_final_m"] = slip[-1].tolist()   # palm axes
    out["object_slip_in_palm_rot_max_rad"] = float(slip_ang.max())
    out["object_slip_world_final_m"] = (R_a[-1] @ slip[-1]).tolist()

    # --- planned object and pose error (5.9) with the measured pose (Fig. 5.7)
    p_od, q_od = planned_object(t, p_o[0], q_o[0], task)
    dp = p_od - p_o
    de = quat_error(q_od, q_o)
    out["pose_error"] = {}
    for k in ("grasp", "motion", "press"):
        out["pose_error"][k] = {"position_m": _axes(dp, sel[k]),
                                "orientation": _axes(de, sel[k])}
    out["pose_error_final"] = {"position_m": dp[-1].tolist(), "orientation": de[-1].tolist()}
    # stiff (y) against compliant (x, z) in the motion phase
    mo = sel["motion"]
    if mo.any():
        out["stiff_y_max_abs_m"] = float(np.abs(dp[mo, 1]).max())
        out["compliant_xz_max_abs_m"] = float(np.abs(dp[mo][:, [0, 2]]).max())
        # the error the motion itself adds (the grasp-phase offset at its start removed)
        i0 = int(np.argmax(mo))
        out["stiff_y_motion_added_max_abs_m"] = float(np.abs(dp[mo, 1] - dp[i0, 1]).max())

    # --- controller-side quantities
    has_arm = all(f"arm.{k}" in info for k in ("p_d", "quat_d", "p_r", "quat_r"))
    if has_arm:
        # the object rigidly in the palm as at t = 0 (palm coordinates)
        r_rel, qr0 = rel[0], q_rel[0]
        pd_a, qd_a = info["arm.p_d"], info["arm.quat_d"]
        pr_a, qr_a = info["arm.p_r"], info["arm.quat_r"]
        p_od_c, q_od_c = _compose(pd_a, qd_a, r_rel, qr0)
        out["plan_mismatch_m"] = float(np.linalg.norm(p_od_c - p_od, axis=1).max())
        out["plan_mismatch_rad"] = float(2 * np.arcsin(np.clip(np.linalg.norm(
            quat_error(q_od_c, q_od), axis=1), 0, 1)).max())
        p_or_ref, q_or_ref = _compose(pr_a, qr_a, r_rel, qr0)   # impedance reference
        # the joint-space tracking of the reference: measured palm - reference palm
        e_track = np.concatenate([p_a - pr_a, quat_error(q_a, qr_a)], axis=1)
        out["wrist_tracking_error"] = {k: _axes(e_track, sel[k], ("x", "y", "z", "ox", "oy",
                                                                   "oz")) for k in PHASES}
        q_e = info.get("arm.q_e", info.get("arm.q_r"))
        if q_e is not None:  # CLIK error (Fig. 5.6): FK of the planned joints
            pe_a, qe_a = palm_poses(setup, q_e)
            p_or, q_or = _compose(pe_a, qe_a, r_rel, qr0)
            clik_d = np.concatenate([p_od - p_or, quat_error(q_od, q_or)], axis=1)
            clik_r = np.concatenate([p_or_ref - p_or, quat_error(q_or_ref, q_or)], axis=1)
            names = ("x", "y", "z", "ox", "oy", "oz")
            out["clik_error_desired"] = {k: _axes(clik_d, sel[k], names) for k in PHASES}
            out["clik_error_reference"] = {k: _axes(clik_r, sel[k], names) for k in PHASES}
            out["clik_error_reference_max_m"] = float(np.linalg.norm(clik_r[:, :3], axis=1).max())
            out["clik_error_reference_max_rad"] = float(
                np.linalg.norm(clik_r[:, 3:], axis=1).max())
        if "arm.clik_error" in info:  # the CLIK's own task error: wrist pose and squeezes
            e = info["arm.clik_error"]
            out["clik_task_error_max"] = {
                "wrist_position_m": float(np.linalg.norm(e[:, :3], axis=1).max()),
                "wrist_orientation": float(np.linalg.norm(e[:, 3:6], axis=1).max()),
                "finger_squeeze_m": np.abs(e[:, 6:]).max(axis=0).tolist()}

        # --- wrist wrench (Fig. 5.5)
        if "arm.h_a" in info:
            names = ("fx", "fy", "fz", "mx", "my", "mz")
            out["wrist_wrench"] = {k: _axes(info["arm.h_a"], sel[k], names) for k in PHASES}
        if "arm.h" in info:
            names = ("fx", "fy", "fz", "mx", "my", "mz")
            out["interaction_wrench"] = {k: _axes(info["arm.h"], sel[k], names)
                                         for k in PHASES}

        # --- compliance against the human's push (5.2)
        gains = _impedance_gains(setup)
        human = setup.world.meta.get("human") if hasattr(setup.world, "meta") else None
        if human is not None:
            from armhand_jax.worlds import human_force

            hum = {k: (np.asarray(v, float) if k == "direction" else float(v))
                   for k, v in dict(human).items()}
            d = hum["direction"] / np.linalg.norm(hum["direction"])
            F = np.array([float(np.dot(np.asarray(human_force(tk, hum)), d)) for tk in t])
            win = (t >= hum["t_start"]) & (t <= hum["t_end"])
            x_ref = (pr_a - pd_a) @ d
            x_obj = (p_o - p_od) @ d
            x_palm = (p_a - pr_a) @ d      # the arm's tracking of the reference
            # the push the filter saw along d: h is the held system's wrench on its
            # environment (after compensation and masking), so the human's force is -h
            F_seen = -info["arm.h"][:, :3] @ d if "arm.h" in info else None
            c = {"direction": d.tolist(), "window_s": [hum["t_start"], hum["t_end"]],
                 "applied_force_max_abs_N": float(np.abs(F).max())}
            if win.any():
                c["reference_disp_max_abs_m"] = float(np.abs(x_ref[win]).max())
                c["object_disp_max_abs_m"] = float(np.abs(x_obj[win] - x_obj[win][0]).max())
                c["palm_tracking_max_abs_m"] = float(np.abs(x_palm[win] - x_palm[win][0]).max())
                if F_seen is not None:
                    c["sensed_force_rms_error_N"] = float(np.sqrt(np.mean(
                        (F_seen[win] - F[win]) ** 2)))
                Fw = F[win]
                if np.dot(Fw, Fw) > 0:
                    c["compliance_reference_m_per_N"] = float(np.dot(Fw, x_ref[win])
                                                              / np.dot(Fw, Fw))
                    c["compliance_object_m_per_N"] = float(np.dot(
                        Fw, x_obj[win] - x_obj[win][0]) / np.dot(Fw, Fw))
            if gains is not None:
                i = int(np.argmax(np.abs(d)))  # the base axis of the push (diagonal M_d, K_d)
                R = _qmat(qd_a[win]) if win.any() else np.eye(3)[None]
                # d^T R K_p R^T d, the translational stiffness K'_p of (5.2) along the push
                K_dir = float(np.einsum("tij,j,tkj,i,k->t", R, gains["K_p"], R, d, d).mean())
                x_pred = impedance_response(t, F, float(gains["M_d"][i]), float(gains["K_d"][i]),
                                            K_dir)
                c["stiffness_N_per_m"] = K_dir
                c["compliance_predicted_m_per_N"] = 1.0 / K_dir
                if win.any():
                    c["predicted_disp_max_abs_m"] = float(np.abs(x_pred[win]).max())
                    c["reference_vs_predicted_rms_m"] = float(np.sqrt(np.mean(
                        (x_ref[win] - x_pred[win]) ** 2)))
                    c["object_vs_predicted_rms_m"] = float(np.sqrt(np.mean(
                        (x_obj[win] - x_obj[win][0] - x_pred[win]) ** 2)))
                out["_series"] = {"F_human": F, "x_ref": x_ref, "x_obj": x_obj - (
                    x_obj[win][0] if win.any() else 0.0), "x_pred": x_pred}
            out["compliance"] = c

        # --- the press on the table
        table = setup.world.meta.get("table") if hasattr(setup.world, "meta") else None
        pr = sel["press"]
        if table is not None and pr.any() and "arm.h" in info:
            fz = info["arm.h"][pr, 2]          # the held system's force on the environment
            press = {"interaction_force_z_mean_N": float(fz.mean()),
                     "interaction_force_z_final_N": float(fz[-1]),
                     "reference_z_minus_desired_final_m": float(pr_a[-1, 2] - pd_a[-1, 2]),
                     "object_z_error_final_m": float(dp[-1, 2]),
                     "object_xy_speed_max_m_s": float(np.linalg.norm(
                         np.asarray(traj["object_vel"][w])[pr][:, :2], axis=1).max())
                     if "object_vel" in traj else None,
                     # sliding on the table: horizontal travel through the press phase
                     "object_xy_travel_m": float(np.linalg.norm(
                         p_o[pr][-1, :2] - p_o[pr][0, :2]))}
            if gains is not None:
                Rz = _qmat(qd_a[-1])
                Kz = float((Rz @ np.diag(gains["K_p"]) @ Rz.T)[2, 2])
                # static impedance: the reference held above the desired by dz pushes with
                # -K dz on the environment (the held system's force, negative = downwards)
                press["predicted_force_z_N"] = -Kz * press["reference_z_minus_desired_final_m"]
            out["press"] = press
    return out


def _headline(w: Mapping) -> dict:
    """The scalars of one world summarised across worlds."""
    def get(path):
        node = w
        for p in path:
            if not isinstance(node, Mapping | list) or (isinstance(node, Mapping)
                                                         and p not in node):
                return None
            node = node[p]
        return node

    out = {}
    for ph in ("settled", "motion", "press"):
        v = get(("normal_force_error_N", ph, "rms"))
        if v is not None:
            out[f"normal_force_error_rms_{ph}_N"] = v
        v = get(("normal_force_error_N", ph, "max_abs"))
        if v is not None:
            out[f"normal_force_error_max_{ph}_N"] = v
    for k in ("stiff_y_max_abs_m", "compliant_xz_max_abs_m", "clik_error_reference_max_m",
              "clik_error_reference_max_rad"):
        if k in w:
            out[k] = w[k]
    if "object_creep_rate_grasp_m_per_s" in w:
        out["object_creep_speed_grasp_m_per_s"] = float(np.linalg.norm(
            w["object_creep_rate_grasp_m_per_s"]))
    for ph in PHASES:
        v = get(("object_slip_in_palm_m", ph))
        if v is not None:
            out[f"object_slip_in_palm_{ph}_m"] = v
    for k in ("compliance_reference_m_per_N", "compliance_object_m_per_N",
              "compliance_predicted_m_per_N", "applied_force_max_abs_N",
              "reference_disp_max_abs_m", "predicted_disp_max_abs_m", "object_disp_max_abs_m"):
        v = get(("compliance", k))
        if v is not None:
            out[k] = v
    for k in ("interaction_force_z_mean_N", "predicted_force_z_N", "object_xy_travel_m"):
        v = get(("press", k))
        if v is not None:
            out[f"press_{k}"] = v
    for ph in PHASES:
        v = get(("wrist_wrench", ph))
        if v:
            out[f"wrist_force_max_abs_{ph}_N"] = [v[a]["max_abs"] for a in ("fx", "fy", "fz")]
            out[f"wrist_moment_max_abs_{ph}_Nm"] = [v[a]["max_abs"] for a in ("mx", "my", "mz")]
    return out


def evaluate(cfg, traj: Mapping, setup) -> dict:
    """``{"worlds": [...], "summary": {...}}`` for ``armhand simulate`` (see
    :mod:`armhand_jax.cases`): per-world chapter 5 metrics and, in the summary, their headline
    values (world 0's when there is one world, else mean and max over worlds) and
    ``n_contact_lost``."""
    task = task_of(cfg)
    W = np.asarray(traj["normal_force"]).shape[0]
    worlds = []
    for w in range(W):
        r = evaluate_world(traj, w, setup, task)
        r.pop("_series", None)
        worlds.append(r)
    heads = [_headline(r) for r in worlds]
    summ: dict[str, Any] = {"contact_lost": any(r["contact_lost"] for r in worlds)}
    if W == 1:
        summ.update(heads[0])
    else:
        for k in heads[0]:
            v = np.array([h[k] for h in heads if k in h], dtype=float)
            summ[k] = {"mean": v.mean(axis=0).tolist(), "max": v.max(axis=0).tolist()}
    return {"worlds": worlds, "summary": {"arm_hand": summ}}


# ----------------------------------------------------------------------------------------------
# figures (Figs. 5.3-5.7 of the thesis)
# ----------------------------------------------------------------------------------------------
def plots(out: str, cfg, traj: Mapping, setup, world: int = 0) -> list[str]:
    """PNG figures of world ``world``, mirroring Figs. 5.3-5.7, plus the compliance against the
    applied push; returns their paths."""
    from armhand_jax.plotting import pyplot

    plt = pyplot()

    task = task_of(cfg)
    t = np.asarray(traj["t"], float)
    r = evaluate_world(traj, world, setup, task)
    info = {k[5:]: np.asarray(v[world]) for k, v in traj.items() if k.startswith("info.")}
    files = []

    def shade(ax):
        cols = {"grasp": "0.95", "motion": "#e8f0ff", "press": "#fff0e0"}
        for k, (a, b) in task["phases"].items():
            ax.axvspan(a, b, color=cols[k], zorder=0)

    def save(fig, name):
        fig.tight_layout()
        files.append(os.path.join(out, name))
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)

    # Fig. 5.3: normal forces
    fn = np.asarray(traj["normal_force"][world])
    fig, ax = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for i in range(3):
        shade(ax[i])
        ax[i].plot(t, fn[:, i], lw=0.9, label="measured k dl")
        ax[i].axhline(task["normal_force"][i], color="k", ls="--", lw=0.8, label="desired")
        ax[i].set_ylabel(f"{FINGERS[i]} [N]")
    ax[0].legend(fontsize=8)
    ax[-1].set_xlabel("t [s]")
    ax[0].set_title("normal contact forces (Fig. 5.3)")
    save(fig, "fig5_3_normal_forces.png")

    # Fig. 5.4: initial and final configuration -> the object's path (planned and measured)
    p_o = np.asarray(traj["object_pos"][world])
    p_od, _ = planned_object(t, p_o[0], np.asarray(traj["object_quat"][world][0]), task)
    fig, ax = plt.subplots(1, 2, figsize=(9, 4))
    for a, (i, j) in zip(ax, ((0, 2), (0, 1)), strict=True):
        a.plot(p_od[:, i], p_od[:, j], "k--", lw=0.8, label="planned")
        a.plot(p_o[:, i], p_o[:, j], lw=1.0, label="measured")
        a.plot(*p_o[0, [i, j]], "go", label="initial")
        a.plot(*p_o[-1, [i, j]], "rs", label="final")
        a.set_xlabel(f"{'xyz'[i]} [m]")
        a.set_ylabel(f"{'xyz'[j]} [m]")
        a.set_aspect("equal", adjustable="datalim")
    ax[0].legend(fontsize=8)
    fig.suptitle("object path, initial to final configuration (Fig. 5.4)")
    save(fig, "fig5_4_object_path.png")

    # Fig. 5.5: wrist wrench
    if "arm.h_a" in info:
        h = info["arm.h_a"]
        fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        for a, sl, unit, nm in ((ax[0], slice(0, 3), "N", "f"), (ax[1], slice(3, 6), "N m", "m")):
            shade(a)
            for k, c in zip(range(sl.start, sl.stop), "xyz", strict=True):
                a.plot(t, h[:, k], lw=0.8, label=f"{nm}_{c}")
            a.set_ylabel(f"wrist {'force' if nm == 'f' else 'moment'} [{unit}]")
            a.legend(fontsize=8, ncol=3)
        if "_series" in r:
            ax[0].plot(t, r["_series"]["F_human"], "k:", lw=0.8, label="human push")
            ax[0].legend(fontsize=8, ncol=4)
        ax[-1].set_xlabel("t [s]")
        ax[0].set_title("wrist wrench h_a, hand on arm, base axes (Fig. 5.5)")
        save(fig, "fig5_5_wrist_wrench.png")

    # Fig. 5.6: CLIK error (object, (5.9) with the planned joints)
    q_e = info.get("arm.q_e", info.get("arm.q_r"))
    if q_e is not None and "arm.p_r" in info:
        q = np.asarray(traj["q"][world])
        p_a, q_a = palm_poses(setup, q[:1])
        R0 = _qmat(q_a[0])
        r_rel = R0.T @ (p_o[0] - p_a[0])
        q_rel = _qmul(_qconj(q_a[0]), np.asarray(traj["object_quat"][world][0]))
        pe, qe = palm_poses(setup, q_e)
        p_or, q_or = _compose(pe, qe, r_rel, q_rel)
        p_ref, q_ref = _compose(info["arm.p_r"], info["arm.quat_r"], r_rel, q_rel)
        e = np.concatenate([p_ref - p_or, quat_error(q_ref, q_or)], axis=1)
        fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        for a, sl, lab in ((ax[0], slice(0, 3), "position [mm]"),
                           (ax[1], slice(3, 6), "orientation (quat. vector) x1e3")):
            shade(a)
            for k, c in zip(range(sl.start, sl.stop), "xyz", strict=True):
                a.plot(t, 1e3 * e[:, k], lw=0.8, label=c)
            a.set_ylabel(lab)
            a.legend(fontsize=8, ncol=3)
        ax[-1].set_xlabel("t [s]")
        ax[0].set_title("CLIK error: impedance reference - FK(q_r), object (Fig. 5.6)")
        save(fig, "fig5_6_clik_error.png")

    # Fig. 5.7: object pose error
    q_o = np.asarray(traj["object_quat"][world])
    _, q_od = planned_object(t, p_o[0], q_o[0], task)
    dp, de = p_od - p_o, quat_error(q_od, q_o)
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for a, x, lab in ((ax[0], 1e3 * dp, "position [mm]"),
                      (ax[1], de, "orientation (quat. vector)")):
        shade(a)
        for k, c in enumerate("xyz"):
            a.plot(t, x[:, k], lw=0.9 if c == "y" else 0.7, label=c + (" (stiff)" if c == "y"
                                                                       else ""))
        a.set_ylabel(lab)
        a.legend(fontsize=8, ncol=3)
    ax[-1].set_xlabel("t [s]")
    ax[0].set_title("object pose error, planned - measured (Fig. 5.7)")
    save(fig, "fig5_7_pose_error.png")

    # compliance: displacement along the push against the impedance's prediction
    if "_series" in r:
        s = r["_series"]
        fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        shade(ax[0])
        ax[0].plot(t, s["F_human"], "k", lw=0.8)
        ax[0].set_ylabel("applied push [N]")
        shade(ax[1])
        ax[1].plot(t, 1e3 * s["x_ref"], lw=0.9, label="reference - desired (wrist)")
        ax[1].plot(t, 1e3 * s["x_obj"], lw=0.9, label="object - planned")
        ax[1].plot(t, 1e3 * s["x_pred"], "k--", lw=0.8, label="impedance (5.2) prediction")
        ax[1].set_ylabel("displacement along push [mm]")
        ax[1].legend(fontsize=8)
        ax[-1].set_xlabel("t [s]")
        save(fig, "fig5_compliance.png")
    return files
