"""Case-study evaluator of thesis 3.2 (``task.case: dual_arm_box``): the quantities of 3.2.4.

From a ``trajectory.npz``-like dict (plant truth and the ``parallel_force`` controller's info,
worlds first, see :mod:`armhand_jax.cases`) it computes, per world,

- the planner (Figs. 3.3-3.4): the object pose error through each extended finger
  (``info.object_error``, (3.4)), the stack status of the secondary tasks t1 = moment residual
  eps_m, t2 = symmetric grasp sigma_s, t3 = manipulability sigma_w (``info.active``, ``info.rho``)
  with their removal and reinsertion times, the constraint costs C_JL (3.44) and C_CA (3.45)
  (``info.costs``), eps_m (3.35), sigma_s3, sigma_s4 (3.38) and the simplified manipulabilities
  w_i (3.41) of the planned joints against their desired values;
- the controller (Figs. 3.5-3.7): the object pose error of the plant (no object feedback: the
  thesis expects a constant offset), the normal-force errors f_d - f_n (3.21), the joint
  torques;
- and the margins: joint-limit margins against the safety thresholds and the mechanical limits,
  pad-centre distances against d_s (3.46), where the sliding tips 3 and 4 end relative to
  the lines of tips 1 and 2, and the tilt of each pad axis from its face's normal.

:func:`plots` draws figures mirroring Figs. 3.3-3.7 (colours: finger 1 blue, 2 red, 3 green,
4 black, as in the thesis). Desired values come from the config (``controller.params`` of
``parallel_force`` and ``task``), defaulting to those of 3.2.4. :func:`theorem1_gains_check`
checks Theorem 1 for any gains of (3.21), e.g. tuned ones, finger by finger.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

TASKS = ("moment_residual", "symmetric_grasp", "manipulability")  # t1, t2, t3 in priority order
CONSTRAINTS = ("joint_limits", "collision")
COLORS = ("tab:blue", "tab:red", "tab:green", "black")
MECHANICAL_LIMIT = 1.74  # rad, 3.2.4: "the mechanical limits of each joint are about +-1.74 rad"
SETTLED = 0.5  # s: the window at the end of the run over which "final" values are averaged


def _get(node, path: str, default=None):
    for p in path.split("."):
        if not isinstance(node, Mapping) or p not in node:
            return default
        node = node[p]
    return node


def desired(cfg) -> dict:
    """Desired values of the case from the config, with the 3.2.4 defaults."""
    c = _get(cfg, "controller.params", {}) or {}
    pl = _get(c, "planner", {}) or {}
    pose = np.asarray(_get(cfg, "task.object_pose", (0.0, 0.1, 0.0)), dtype=float)
    return {
        "f_d": np.asarray(_get(c, "f_d", _get(cfg, "task.normal_force", (2.0, 2.0, 0.2, 0.2))),
                          dtype=float),
        "w_d": np.asarray(_get(pl, "w_d", (1.80, 1.30, 1.80, 1.30)), dtype=float),
        "q_limit": float(_get(pl, "q_limit", 1.6)),
        "d_s": float(_get(pl, "d_s", 0.05)),
        "object_pose": pose,  # x, z, angle about y
    }


def simplified_manipulability(q: np.ndarray, index_sets) -> np.ndarray:
    """(..., N) w_i = 0.5 sum_(a in S_i) sin(q_a)^2 of (3.41) for joints q (..., n)."""
    return np.stack([0.5 * np.sum(np.sin(q[..., list(S)]) ** 2, axis=-1) for S in index_sets],
                    axis=-1)


def _planar_angle(quat: np.ndarray) -> np.ndarray:
    """(...,) rotation angle about +y of unit quaternions (..., 4) [w, x, y, z] of a planar body."""
    return 2.0 * np.arctan2(quat[..., 2], quat[..., 0])


def switch_events(t: np.ndarray, active: np.ndarray) -> list[dict]:
    """Removal/reinsertion events of the secondary tasks from the logged stack status
    ``active`` (T, m): ``[{"t", "task", "event"}]`` in time order (resolution: the log period)."""
    events = []
    a = np.asarray(active) > 0.5
    for k in range(1, a.shape[0]):
        for h in np.nonzero(a[k] != a[k - 1])[0]:
            name = TASKS[h] if h < len(TASKS) else f"task{h + 1}"
            events.append({"t": float(t[k]), "task": name,
                           "event": "reinserted" if a[k, h] else "removed"})
    return events


def pad_frames(system, q: np.ndarray, compression: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per record, the world positions (T, N, 3) of the pad sphere centres (geoms
    ``pad{j}_geom``; the tip sites where a world has none) and the pad axes (T, N, 3) (the tip
    sites' z axes) for joints q (T, n) and pad compressions dl (T, N) (slide joints ``pad{j}``;
    0 if None), by MuJoCo C."""
    import mujoco

    m = system.mj_model
    d = mujoco.MjData(m)
    sites = [f.tip_site_id for f in system.fingers]
    geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"pad{j + 1}_geom")
             for j in range(len(sites))]
    pads = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"pad{j + 1}")
            for j in range(len(sites))]
    pad_adr = [int(m.jnt_qposadr[i]) if i >= 0 else -1 for i in pads]
    pos = np.zeros((q.shape[0], len(sites), 3))
    axis = np.zeros_like(pos)
    for k in range(q.shape[0]):
        d.qpos[:] = m.qpos0
        d.qpos[system.qpos_adr] = q[k]
        if compression is not None:
            for j, a in enumerate(pad_adr):
                if a >= 0:
                    d.qpos[a] = compression[k, j]
        mujoco.mj_kinematics(m, d)
        pos[k] = [d.geom_xpos[g] if g >= 0 else d.site_xpos[s] for g, s in zip(geoms, sites,
                                                                                   strict=True)]
        axis[k] = d.site_xmat[sites].reshape(-1, 3, 3)[:, :, 2]
    return pos, axis


def _final(t: np.ndarray, x: np.ndarray, window: float = SETTLED) -> np.ndarray:
    """Mean of x (T, ...) over the last ``window`` seconds."""
    sel = t >= t[-1] - window + 1e-12
    return np.mean(x[sel], axis=0)


def _flt(x) -> Any:
    x = np.asarray(x, dtype=float)
    return float(x) if x.ndim == 0 else [_flt(v) for v in x]


PLANNER_KEYS = ("object_error", "active", "rho", "costs", "sigmas", "q_d", "main_residual")


def has_planner_info(traj: Mapping) -> bool:
    """Whether the trajectory carries the ``parallel_force`` controller's planner info."""
    return all(f"info.{k}" in traj for k in PLANNER_KEYS)


def world_quantities(cfg, traj: Mapping, setup, w: int) -> dict:
    """Time series of world ``w`` (numpy) the metrics and plots are made of; the planner's
    (``None`` without the planner's info, e.g. under ``pd_hold``) and the plant's."""
    from armhand_jax.planner.tasks import manipulability_index_sets

    des = desired(cfg)
    system = setup.world.system
    t = np.asarray(traj["t"], dtype=float)
    q = np.asarray(traj["q"][w], dtype=float)
    sets = manipulability_index_sets(system)
    N = system.n_fingers
    pos = np.asarray(traj["object_pos"][w], dtype=float)
    ang = _planar_angle(np.asarray(traj["object_quat"][w], dtype=float))
    pose = np.stack([pos[:, 0], pos[:, 2], ang], axis=-1)
    f_n = np.asarray(traj["normal_force"][w], dtype=float)
    k_pad = float(setup.world.meta["pad"]["stiffness"])
    tips, axes = pad_frames(system, q, f_n / k_pad)  # pads compressed by k dl = f_n
    pairs = [(i, j) for i in range(N) for j in range(i + 1, N)]
    dist = np.stack([np.linalg.norm(tips[:, i] - tips[:, j], axis=-1) for i, j in pairs], -1)
    obj = setup.world.meta["object"]
    # tip positions along the box (object frame x) for the "same line" check of Fig. 3.8
    c, s = np.cos(ang), np.sin(ang)
    rel = tips - pos[:, None, :]
    x_obj = c[:, None] * rel[..., 0] - s[:, None] * rel[..., 2]
    # tilt of each pad axis from the face's normal: the thesis's pad pushes along the normal
    # whatever the finger's angle (3.2.2); a pad fixed to the link pushes along its own axis
    faces = list(setup.world.meta["contacts"]["faces"])
    normal = {"top": (0.0, 0.0, 1.0), "bottom": (0.0, 0.0, -1.0), "right": (1.0, 0.0, 0.0),
              "left": (-1.0, 0.0, 0.0)}
    n_obj = np.array([normal[f] for f in faces])  # outward, object frame
    n_w = np.stack([c[:, None] * n_obj[None, :, 0] + s[:, None] * n_obj[None, :, 2],
                    np.zeros((len(t), N)),
                    -s[:, None] * n_obj[None, :, 0] + c[:, None] * n_obj[None, :, 2]], -1)
    tilt = np.arccos(np.clip(np.abs(np.sum(axes * n_w, axis=-1)), 0.0, 1.0))
    out = {
        "t": t,
        "planner": has_planner_info(traj),
        "w_plant": simplified_manipulability(q, sets),
        "w_d": des["w_d"],
        "object_pose_error": des["object_pose"][None, :] - pose,  # (T, 3) x, z, angle
        "force_error": des["f_d"][None, :] - f_n,  # (T, N)
        "f_n": f_n,
        "tau": np.asarray(traj["tau"][w], dtype=float),
        "q": q,
        "limit_margin_safety": des["q_limit"] - np.abs(q),  # (T, n)
        "limit_margin_mechanical": MECHANICAL_LIMIT - np.abs(q),
        "finger_distance": dist,  # (T, P)
        "pairs": pairs,
        "d_s": des["d_s"],
        "tip_x_object": x_obj,  # (T, N)
        "pad_tilt": tilt,  # (T, N) rad
        "half_size": np.asarray(obj["half_size"], dtype=float),
        "diverged": np.asarray(traj["diverged"][w], dtype=bool),
    }
    if not out["planner"]:
        return out
    info = lambda k: np.asarray(traj[f"info.{k}"][w], dtype=float)  # noqa: E731
    err = info("object_error").reshape(len(t), N, 3)  # per finger [x, z, angle]
    sig = info("sigmas")
    q_d = info("q_d")
    out.update({
        "planner_pos_error": np.linalg.norm(err[..., :2], axis=-1),  # (T, N) m
        "planner_ang_error": err[..., 2],  # (T, N) rad
        "active": info("active"),
        "rho": info("rho"),
        "costs": info("costs"),  # (T, 2): C_JL, C_CA
        "eps_m": sig[:, 0],
        "sigma_s": sig[:, 1:3],
        "sigma_w": sig[:, 3:7],
        "q_d": q_d,
        "w_planned": simplified_manipulability(q_d, sets),
        "main_residual": info("main_residual"),
    })
    return out


def world_metrics(cfg, traj: Mapping, setup, w: int) -> dict:
    """The metrics of world ``w`` (JSON-ready); the planner's only with its info."""
    s = world_quantities(cfg, traj, setup, w)
    t = s["t"]
    late = t >= t[-1] - SETTLED + 1e-12
    fe = s["force_error"]
    pe = s["object_pose_error"]
    pairs = [f"{i + 1}-{j + 1}" for i, j in s["pairs"]]
    x = s["tip_x_object"][-1]
    out = {
        "normal_force_error_final_N": _flt(_final(t, fe)),
        "normal_force_error_max_abs_late_N": _flt(np.abs(fe[late]).max(axis=0)),
        "normal_force_error_rms_N": _flt(np.sqrt(np.mean(fe**2, axis=0))),
        "normal_force_min_N": _flt(s["f_n"].min(axis=0)),
        "manipulability_final_plant": _flt(s["w_plant"][-1]),
        "manipulability_desired": _flt(s["w_d"]),
        "joint_limit_margin_safety_min_rad": float(s["limit_margin_safety"].min()),
        "joint_limit_margin_mechanical_min_rad": float(s["limit_margin_mechanical"].min()),
        "joint_limit_margin_min_joint": int(np.argmin(s["limit_margin_mechanical"].min(0))) + 1,
        "finger_distance_min_m": dict(zip(pairs, _flt(s["finger_distance"].min(axis=0)),
                                          strict=True)),
        "finger_distance_below_d_s": bool((s["finger_distance"] < s["d_s"]).any()),
        "object_pose_offset_final": _flt(_final(t, pe)),  # x (m), z (m), angle (rad)
        "object_pose_offset_std_late": _flt(np.std(pe[late], axis=0)),
        "tip_x_object_final_m": _flt(x),
        "pad_tilt_max_rad": _flt(s["pad_tilt"].max(axis=0)),
        "pad_tilt_final_rad": _flt(s["pad_tilt"][-1]),
        # tips 3 and 4 on one line across the box (force closure, Fig. 3.8), mirror of 1 and 2
        "tips34_line_offset_m": float(x[2] - x[3]),
        "tips_symmetry_offset_m": _flt([x[2] + x[0], x[3] + x[1]]),
    }
    if not s["planner"]:
        return out
    events = switch_events(t, s["active"])
    removals = {name: [e["t"] for e in events if e["task"] == name and e["event"] == "removed"]
                for name in TASKS}
    reins = {name: [e["t"] for e in events if e["task"] == name and e["event"] == "reinserted"]
             for name in TASKS}
    w_fin = s["w_planned"][-1]
    out.update({
        # the main task is outside the supervisor's stack (3.20): it is never removed, and
        # J~ qdot~_d = G~^T xdot_c holds to this residual through every switch
        "main_residual_max": float(np.abs(s["main_residual"]).max()),
        "stack_history": events,
        "task_removed_at_s": removals,
        "task_reinserted_at_s": reins,
        "tasks_active_final": {n: bool(a > 0.5) for n, a in zip(TASKS, s["active"][-1],
                                                                 strict=False)},
        "moment_residual_final": float(s["eps_m"][-1]),
        "moment_residual_max": float(s["eps_m"].max()),
        "symmetric_grasp_error_final_m": _flt(s["sigma_s"][-1]),
        "manipulability_final": _flt(w_fin),
        "manipulability_shortfall_final": _flt(np.maximum(s["w_d"] - w_fin, 0.0)),
        "planner_object_position_error_final_m": _flt(s["planner_pos_error"][-1]),
        "planner_object_angle_error_final_rad": _flt(s["planner_ang_error"][-1]),
        "joint_limit_cost_max": float(s["costs"][:, 0].max()),
        "collision_cost_max": float(s["costs"][:, 1].max()),
    })
    return out


PLANAR_ROWS = {3: (0, 2, 4), 2: (0, 2)}  # operational rows of a planar finger: x, z (, theta)


def theorem1_check(cfg, traj: Mapping, setup, w: int = 0, stride: int = 50,
                   Phi: float = 0.01, rhos=None) -> dict:
    """Theorem 1's conditions (A.20), (A.29) for the configured gains of each finger, with the
    model bounds (lambda_m, lambda_M, k_c of :func:`~armhand_jax.control.parallel_force.
    operational_space_bounds`) taken at the final configuration of world ``w`` and over every
    ``stride``-th record; k_n = 0 (flat box faces: n is constant along a face, (3.27)), pad
    stiffness k of the world, domain radius ``Phi``. rho is free in the proof: a finger's
    conditions hold if some rho of ``rhos`` (default 1e-3..1e4) satisfies them. The gains are
    also checked as the thesis prints them, K_P = 2e5 I_3, K_D = 150 I_3 on every row."""
    import jax.numpy as jnp

    from armhand_jax.control.parallel_force import (
        Theorem1Bounds,
        Theorem1Gains,
        operational_space_bounds,
        theorem1_rho_scan,
    )

    system = setup.world.system
    c = _get(cfg, "controller.params", {}) or {}
    N = system.n_fingers
    K_P = np.broadcast_to(np.asarray(_get(c, "K_P", (2e5, 2e5, 2e5, 20.0, 20.0, 20.0)),
                                     float), (6,))
    K_D = np.broadcast_to(np.asarray(_get(c, "K_D", (150.0, 150.0, 150.0, 0.2, 0.2, 0.2)),
                                     float), (6,))
    k_F = np.broadcast_to(np.asarray(_get(c, "k_F", (12.5, 12.5, 1.25, 1.25)), float), (N,))
    k_I = np.broadcast_to(np.asarray(_get(c, "k_I", 10.0), float), (N,))
    k = float(setup.world.meta["pad"]["stiffness"])
    rhos = jnp.asarray(np.logspace(-3, 4, 141) if rhos is None else rhos)
    q = np.asarray(traj["q"][w], dtype=float)
    out = {"Phi": Phi, "k_n": 0.0, "k": k, "fingers": []}
    for j in range(N):
        rows = PLANAR_ROWS.get(len(system.fingers[j].q_index), (0, 2))
        res_j = {"rows": list(rows)}
        for where, qs in (("final", q[-1:]), ("trajectory", q[::stride])):
            b = operational_space_bounds(system, qs, j, rows)
            res_j[f"bounds_{where}"] = b
            bounds = Theorem1Bounds(lambda_m=b["lambda_m"], lambda_M=b["lambda_M"],
                                    k_c=b["k_c"], k_n=0.0, Phi=Phi, rho=1.0, k=k)
            for name, (kp, kd) in (("configured", (K_P[list(rows)], K_D[list(rows)])),
                                   ("thesis", (2e5, 150.0))):
                g = Theorem1Gains(K_P=jnp.asarray(kp), K_D=jnp.asarray(kd),
                                  k_F=float(k_F[j]), k_I=float(k_I[j]))
                r = theorem1_rho_scan(g, bounds, rhos)
                ok, okc = np.asarray(r.holds), np.asarray(r.holds_corrected)
                q22 = np.asarray(r.q22_positive)
                rng = lambda m: [float(rhos[m].min()), float(rhos[m].max())] if m.any() else None  # noqa: E731,E501
                res_j[f"{name}_{where}"] = {
                    "holds": bool(ok.any()), "holds_corrected": bool(okc.any()),
                    "rho_range": rng(ok), "rho_range_corrected": rng(okc),
                    # which condition fails: each one's rho set (A.29 only where Q22 > 0)
                    "a20_rho_range": rng(np.asarray(r.a20)),
                    "a29_rho_range": rng(np.asarray(r.a29) & q22),
                    "q22_rho_range": rng(q22),
                }
        out["fingers"].append(res_j)
    return out


def theorem1_gains_check(system, q, K_P, K_D, k_F, k_I, k: float, Phi: float = 0.01,
                         k_n: float = 0.0, rhos=None, delta: float = 0.05) -> list[dict]:
    """Theorem 1 (A.19)-(A.30) for given gains of the parallel force/pose law (3.21), finger by
    finger, with the model bounds of :func:`~armhand_jax.control.parallel_force.
    operational_space_bounds` over the joint configurations ``q`` (K, n) (one row: e.g. the
    initial grasp) on each finger's planar rows (:data:`PLANAR_ROWS`).

    ``K_P``, ``K_D``: (6,) operational rows [x, y, z, rx, ry, rz] shared by the fingers;
    ``k_F``, ``k_I``: scalars or (N,); ``k``: pad stiffness; rho is scanned over ``rhos``
    (default 141 values from 1e-3 to 1e4). Per finger: ``rows``, ``bounds``, ``holds`` (as
    printed) and ``holds_corrected`` (P > 0 in place of (A.20), see
    :class:`~armhand_jax.control.parallel_force.Theorem1Result`) for some rho, the rho of the
    smallest :func:`~armhand_jax.control.parallel_force.theorem1_penalty` (``rho_best``), that
    penalty, and ``ratio``: lhs / rhs of each condition of
    :data:`~armhand_jax.control.parallel_force.THEOREM1_CONDITIONS` at ``rho_best`` (> 1: holds
    by that factor)."""
    import jax
    import jax.numpy as jnp

    from armhand_jax.control.parallel_force import (
        THEOREM1_CONDITIONS,
        Theorem1Bounds,
        Theorem1Gains,
        operational_space_bounds,
        theorem1_penalty,
        theorem1_rho_scan,
        theorem1_sides,
    )

    N = system.n_fingers
    K_P = np.broadcast_to(np.asarray(K_P, float), (6,))
    K_D = np.broadcast_to(np.asarray(K_D, float), (6,))
    k_F = np.broadcast_to(np.asarray(k_F, float), (N,))
    k_I = np.broadcast_to(np.asarray(k_I, float), (N,))
    rhos = jnp.asarray(np.logspace(-3, 4, 141) if rhos is None else rhos, float)
    qs = np.atleast_2d(np.asarray(q, float))
    out = []
    for j in range(N):
        rows = PLANAR_ROWS.get(len(system.fingers[j].q_index), (0, 2))
        b = operational_space_bounds(system, qs, j, rows)
        bounds = Theorem1Bounds(lambda_m=b["lambda_m"], lambda_M=b["lambda_M"], k_c=b["k_c"],
                                k_n=float(k_n), Phi=float(Phi), rho=1.0, k=float(k))
        g = Theorem1Gains(K_P=jnp.asarray(K_P[list(rows)]), K_D=jnp.asarray(K_D[list(rows)]),
                          k_F=float(k_F[j]), k_I=float(k_I[j]))
        r = theorem1_rho_scan(g, bounds, rhos)
        pens = np.asarray(jax.vmap(lambda rr, g=g, bounds=bounds: theorem1_penalty(
            g, bounds._replace(rho=rr), delta))(rhos))
        i = int(np.argmin(pens))
        lhs, rhs = theorem1_sides(g, bounds._replace(rho=rhos[i]), delta)
        out.append({
            "finger": j + 1, "rows": list(rows), "bounds": b,
            "holds": bool(np.any(np.asarray(r.holds))),
            "holds_corrected": bool(np.any(np.asarray(r.holds_corrected))),
            "rho_best": float(rhos[i]), "penalty": float(pens[i]),
            "ratio": dict(zip(THEOREM1_CONDITIONS, _flt(np.asarray(lhs) / np.asarray(rhs)),
                              strict=True)),
        })
    return out


def evaluate(cfg, traj: Mapping, setup, theorem1: bool = True) -> dict:
    """``{"worlds": [...], "summary": {...}}`` of the 3.2 case study (see the module doc);
    ``theorem1``: add :func:`theorem1_check` of world 0 to the summary."""
    W = np.asarray(traj["q"]).shape[0]
    worlds = [world_metrics(cfg, traj, setup, w) for w in range(W)]
    w0 = worlds[0]
    keys = ("moment_residual_final", "symmetric_grasp_error_final_m", "manipulability_final",
            "manipulability_desired", "normal_force_error_final_N", "joint_limit_cost_max",
            "collision_cost_max", "object_pose_offset_final", "stack_history",
            "joint_limit_margin_mechanical_min_rad")
    summary = {"ch3": {k: w0[k] for k in keys if k in w0}}
    summary["ch3"]["n_worlds"] = W
    if theorem1:
        summary["ch3"]["theorem1"] = theorem1_check(cfg, traj, setup)
    if W > 1:
        fe = np.array([np.abs(w["normal_force_error_final_N"]) for w in worlds])
        summary["ch3"]["normal_force_error_final_abs_max_N"] = _flt(fe.max(axis=0))
    return {"worlds": worlds, "summary": summary}


def plots(out: str, cfg, traj: Mapping, setup) -> list[str]:
    """Figures mirroring Figs. 3.3-3.7 of world 0, plus margins; returns the PNG paths."""
    from armhand_jax.plotting import pyplot

    plt = pyplot()

    s = world_quantities(cfg, traj, setup, 0)
    t = s["t"]
    files = []

    def save(fig, name):
        fig.tight_layout()
        files.append(os.path.join(out, name))
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)

    def per_finger(ax, y, label, scale=1.0):
        for j in range(y.shape[1]):
            ax.plot(t, scale * y[:, j], color=COLORS[j % 4], lw=0.9, label=f"{label} {j + 1}")

    if s["planner"]:  # Figs. 3.3-3.4 need the planner's info
        # Fig. 3.3: object pose error through each extended finger (planner)
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
        per_finger(ax[0], s["planner_pos_error"], "finger", 1e3)
        per_finger(ax[1], s["planner_ang_error"], "finger")
        ax[0].set_ylabel("|p_od - p_oj| [mm]")
        ax[1].set_ylabel("orientation error [rad]")
        for a in ax:
            a.set_xlabel("t [s]")
        ax[0].legend(fontsize=7)
        fig.suptitle("Fig. 3.3: planner object pose error per extended finger", fontsize=9)
        save(fig, "ch3_fig3_3_planner_object_error.png")

        # Fig. 3.4: stack, constraint costs, tasks
        fig, ax = plt.subplots(3, 2, figsize=(10, 8))
        a = ax[0, 0]
        a.step(t, np.ones_like(t), where="post", label="1 main", color="k")
        for h in range(s["active"].shape[1]):
            a.step(t, (h + 2) * s["active"][:, h], where="post", label=f"{h + 2} {TASKS[h]}")
            a.plot(t, (h + 2) * s["rho"][:, h], lw=0.6, ls=":", color=a.lines[-1].get_color())
        a.set_ylabel("(a) tasks in the stack")
        a.legend(fontsize=7)
        ax[0, 1].plot(t, s["costs"][:, 0])
        ax[0, 1].set_ylabel("(b) joint-limit cost C_JL")
        ax[1, 0].plot(t, s["costs"][:, 1])
        ax[1, 0].set_ylabel("(c) collision cost C_CA")
        ax[1, 1].semilogy(t, np.maximum(s["eps_m"], 1e-16))
        ax[1, 1].set_ylabel("(d) moment residual eps_m")
        for i in range(2):
            ax[2, 0].plot(t, 1e3 * s["sigma_s"][:, i], color=COLORS[2 + i], label=f"sigma_s{3 + i}")
        ax[2, 0].set_ylabel("(e) symmetric grasp [mm]")
        ax[2, 0].legend(fontsize=7)
        per_finger(ax[2, 1], s["w_planned"], "w")
        for j, wd in enumerate(s["w_d"]):
            ax[2, 1].axhline(wd, color=COLORS[j], ls="--", lw=0.6)
        ax[2, 1].set_ylabel("(f) manipulability w_i (dashed: w_di)")
        ax[2, 1].legend(fontsize=7)
        for a in ax.flat:
            a.set_xlabel("t [s]")
        fig.suptitle("Fig. 3.4: stack status, constraint costs and secondary tasks", fontsize=9)
        save(fig, "ch3_fig3_4_stack_constraints_tasks.png")

    # Fig. 3.5: object pose error of the plant
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
    ax[0].plot(t, 1e3 * np.linalg.norm(s["object_pose_error"][:, :2], axis=-1))
    ax[0].set_ylabel("object position error [mm]")
    ax[1].plot(t, s["object_pose_error"][:, 2])
    ax[1].set_ylabel("object orientation error [rad]")
    for a in ax:
        a.set_xlabel("t [s]")
    fig.suptitle("Fig. 3.5: object pose error (plant)", fontsize=9)
    save(fig, "ch3_fig3_5_object_pose_error.png")

    # Fig. 3.6: normal force errors
    fig, ax = plt.subplots(figsize=(7, 3.2))
    per_finger(ax, s["force_error"], "finger")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("f_d - f_n [N]")
    ax.legend(fontsize=7)
    fig.suptitle("Fig. 3.6: contact normal force errors", fontsize=9)
    save(fig, "ch3_fig3_6_force_errors.png")

    # Fig. 3.7: joint torques, grouped as the thesis (joints 1-2, 3-5, 6-7 and 8-9, 10-12, 13-14)
    groups = [(0, 1), (2, 3, 4), (5, 6), (7, 8), (9, 10, 11), (12, 13)]
    fig, ax = plt.subplots(2, 3, figsize=(11, 5))
    for a, g in zip(ax.flat, groups, strict=True):
        for c, j in zip(("tab:blue", "tab:red", "black"), g, strict=False):
            a.plot(t, s["tau"][:, j], color=c, lw=0.8, label=f"tau {j + 1}")
        a.legend(fontsize=7)
        a.set_xlabel("t [s]")
    ax[0, 0].set_ylabel("[N m]")
    ax[1, 0].set_ylabel("[N m]")
    fig.suptitle("Fig. 3.7: joint torques", fontsize=9)
    save(fig, "ch3_fig3_7_joint_torques.png")

    # margins: joint limits and finger distances
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
    ax[0].plot(t, s["limit_margin_mechanical"], lw=0.7)
    ax[0].axhline(MECHANICAL_LIMIT - desired(cfg)["q_limit"], ls="--", color="k", lw=0.6)
    ax[0].set_ylabel("1.74 - |q_j| [rad] (dashed: safety)")
    for k, (i, j) in enumerate(s["pairs"]):
        ax[1].plot(t, 1e3 * s["finger_distance"][:, k], lw=0.8, label=f"{i + 1}-{j + 1}")
    ax[1].axhline(1e3 * s["d_s"], ls="--", color="k", lw=0.6)
    ax[1].set_ylabel("fingertip distance [mm] (dashed: d_s)")
    ax[1].legend(fontsize=7)
    for a in ax:
        a.set_xlabel("t [s]")
    save(fig, "ch3_margins.png")
    return files
