"""Evaluator of the chapter 4 case studies (thesis 4.2): ``task.case`` ``regrasp`` (4.2.1),
``object_motion`` and ``environment`` (4.2.2), from a closed-loop run of the planar world under
the ``object_impedance`` controller (:mod:`armhand_jax.control.object_impedance`).

Quantities (world frame, planar x-z; plant truth unless stated; per world, and summarised over
worlds as the worst world: max of errors, costs and forces, any of the flags):

* ``grasp_cost_initial`` / ``grasp_cost_final``: the controller's U (4.8) (``info.grasp_cost``,
  computed from the measured contacts) at the first and the last record;
  ``grasp_cost_ratio`` = final / initial (aim of issue 5 for the regrasp: <= 0.05);
* ``normal_force_error_final_N``: the largest over fingers of the mean over the last 10 % of the
  run of |f_nd - f_n|, f_nd the controller's desired normal force (``info.
  normal_force_desired``, the normal component of f_cEd + f_cId) and f_n the plant's pad force
  k dl (Figs. 4.4, 4.8); ``normal_force_error_max_N`` over the whole run;
* ``object_position_error_max_m`` / ``_rms_m``: |p_od - p_o| of the object CoG, p_od the
  controller's desired position (``info.p_od``), p_o the plant's CoG (Figs. 4.5, 4.7, 4.10);
* ``object_orientation_error_max_rad``: the angle of R_od^T R_o (``info.quat_od``; without it
  the orientation at t = 0 is taken as the desired one);
* ``contact_lost``: a plant normal force <= 0 at any record; ``normal_force_min_N``;
* environment only, (4.10): the interaction force h_e = -K_e (x_o - x_r) on the object (K_e,
  x_r from ``world.params.environment``; with ``unilateral`` the one-sided frictionless surface
  at z_r, h_e = [0, K_e,z max(z_r - z_o, 0)], :func:`interaction_force`),
  ``interaction_force_final_N`` = |h_e| (x, z) averaged
  over the last 10 %, and what the impedance (4.2) predicts at rest with exact force tracking
  (``interaction_force_predicted_N``): K_p (p_od - p_o) + K_e (x_r - p_o) + f_u = 0, so
  p_o = (K_p p_od + K_e x_r + f_u) / (K_p + K_e) and h_e = K_e (K_p (x_r - p_od) - f_u) /
  (K_p + K_e) per axis (for the surface: its z entry where positive, else zero), with p_od the
  planned final position (start + ``controller.params.trajectory.displacement``, else the last
  logged p_od), K_p the controller's ``params.K_p`` and f_u = (m_o - m_o,nominal) g the weight
  that the controller's nominal object mass leaves uncompensated (4.2: 95 %, f_u,z = -0.49 N,
  which adds K_e / (K_p + K_e) 0.49 N to h_e; ``object_weight_uncompensated_xz_N``;
  :func:`uncompensated_weight`). ``interaction_force_predicted_exact_model_N``: the same with
  f_u = 0 (the prediction of an exact object model, K_e K_p / (K_p + K_e) (x_r - p_od)).

Plots mirroring Figs. 4.4-4.10: normal-force errors (fingers 1, 2 / 3, 4), object position and
orientation errors, virtual forces and U, normal forces, and for the environment the
interaction force against its prediction.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

#: the case names this module evaluates (``task.case``)
CASES = ("regrasp", "object_motion", "environment")

#: fraction of the run at its end over which "final" values are averaged
FINAL_FRACTION = 0.1


def _get(cfg, path: str, default=None):
    cur: Any = cfg
    for k in path.split("."):
        if cur is None:
            return default
        try:
            cur = cur[k] if isinstance(cur, Mapping) or hasattr(cur, "__getitem__") else None
        except (KeyError, TypeError, AttributeError):
            return default
    return default if cur is None else cur


def _plain(x):
    if hasattr(x, "to_dict"):
        return x.to_dict()
    return x


def _case(cfg) -> str:
    from armhand_jax.cases import case_of

    c = case_of(cfg)
    if c not in CASES:
        from armhand_jax.errors import ConfigError, closest_first

        opts = ", ".join(repr(v) for v in closest_first(str(c), CASES))
        raise ConfigError(f"task.case: {c!r} is not a chapter 4 case; valid: {opts}")
    return c


def _final_slice(T: int) -> slice:
    n = max(1, int(np.ceil(FINAL_FRACTION * T)))
    return slice(T - n, T)


def _quat_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) [w, x, y, z] -> (..., 3, 3)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _object_ipos(setup) -> np.ndarray:
    """The object's CoG in its body frame (3,) (zeros when no setup or object is known)."""
    try:
        m = setup.world.system.mj_model
        return np.asarray(m.body_ipos[int(setup.world.system.object_body_id)], float)
    except (AttributeError, TypeError, IndexError):
        return np.zeros(3)


def _environment(cfg) -> dict:
    from armhand_jax.worlds import planar

    env = dict(planar.DEFAULTS["environment"]) if hasattr(planar, "DEFAULTS") else {}
    env.update(_plain(_get(cfg, "world.params.environment", {}) or {}))
    return env


def environment_params(cfg) -> tuple[np.ndarray, np.ndarray]:
    """(K_e (3,), x_r (3,)) of (4.10) from ``world.params.environment`` (planar x, z, theta;
    defaults of the planar world where the config gives none)."""
    env = _environment(cfg)
    return (np.asarray(env.get("stiffness", [0.0, 0.0, 0.0]), float),
            np.asarray(env.get("rest", [0.0, 0.0, 0.0]), float))


def environment_unilateral(cfg) -> bool:
    """Whether the environment is the planar world's one-sided frictionless surface at the
    rest height (``world.params.environment.unilateral``, see :mod:`armhand_jax.worlds.planar`)."""
    return bool(_environment(cfg).get("unilateral", False))


def interaction_force(p: np.ndarray, K_e: np.ndarray, x_r: np.ndarray,
                      unilateral: bool = False) -> np.ndarray:
    """Interaction force h_e (..., 2) (x, z) on the object at CoG positions p (..., 2) (x, z):
    (4.10) h_e = -K_e (p - x_r) per axis, or for the ``unilateral`` surface [0, K_e,z max(z_r -
    z, 0)] (no horizontal force, a push only below the rest height). K_e, x_r: (2,)."""
    p, K_e, x_r = np.asarray(p, float), np.asarray(K_e, float), np.asarray(x_r, float)
    if not unilateral:
        return -(p - x_r) * K_e
    h = np.zeros_like(p)
    h[..., 1] = K_e[1] * np.maximum(x_r[1] - p[..., 1], 0.0)
    return h


def predicted_interaction_force(K_p: np.ndarray, K_e: np.ndarray, p_od: np.ndarray,
                                x_r: np.ndarray, unilateral: bool = False,
                                uncompensated_force: np.ndarray | None = None) -> np.ndarray:
    """Steady interaction force h_e (2,) (x, z) of the impedance (4.2) against (4.10), per axis:

        h_e = K_e (K_p (x_r - p_od) - f_u) / (K_p + K_e),

    the rest point of K_p (p_od - p_o) + K_e (x_r - p_o) + f_u = 0 with exact force tracking.
    f_u (``uncompensated_force``, (2,), default zero) is a static force on the object that the
    controller's model leaves out: with the nominal-model mismatch of 4.2 the gravity term g_o
    of (4.1) holds only the nominal weight, so f_u = (m_o - m_o,nominal) g (z entry -0.49 N for
    the 95 % object mass; :func:`uncompensated_weight`). With f_u = 0 it is K_e K_p / (K_p +
    K_e) (x_r - p_od). K_p, K_e, p_od, x_r: (2,). For the ``unilateral`` surface: the z entry
    where it is positive (the object rests below the surface and presses on it), zero
    otherwise, and no x entry."""
    K_p, K_e = np.asarray(K_p, float), np.asarray(K_e, float)
    f_u = np.zeros(2) if uncompensated_force is None else np.asarray(uncompensated_force, float)
    den = np.where(K_p + K_e > 0, K_p + K_e, 1.0)
    h = np.where(K_p + K_e > 0,
                 K_e * (K_p * (np.asarray(x_r, float) - np.asarray(p_od, float)) - f_u) / den,
                 0.0)
    if unilateral:
        h = np.array([0.0, max(float(h[1]), 0.0)])
    return h


def uncompensated_weight(setup) -> np.ndarray:
    """(m_o - m_o,nominal) g (2,) (x, z), N: the part of the object's weight that the
    controller's gravity term g_o of (4.1) does not hold (plant mass minus the mass of the
    controller's nominal model ``setup.nominal.model``, times the plant's gravity; zero
    without a setup, or for a randomized plant whose per-world masses the evaluator does not
    see)."""
    try:
        ob = int(setup.world.system.object_body_id)
        m = setup.world.system.mj_model
        # the controller's masses are those of its (MJX) model, which carries the mismatch
        # (the nominal System keeps the plant's mj_model for its structure)
        dm = float(m.body_mass[ob]) - float(np.asarray(setup.nominal.model.body_mass)[ob])
        g = np.asarray(m.opt.gravity, float)
    except (AttributeError, TypeError, IndexError):
        return np.zeros(2)
    if getattr(setup, "randomize", None) is not None:
        return np.zeros(2)
    return dm * g[[0, 2]]


def _pose_errors(traj: Mapping, w: int, ipos: np.ndarray) -> tuple:
    """World ``w``'s object CoG (T, 3), desired position p_od (T, 3), position error
    |p_od - p_o| in the plane (T,) and orientation error angle (T,) against the controller's
    desired pose (``info.p_od``, ``info.quat_od``; without them, against the initial pose:
    the object held still)."""
    pos = np.asarray(traj["object_pos"][w], float)
    R = _quat_mat(np.asarray(traj["object_quat"][w], float))
    cog = pos + R @ ipos
    T = cog.shape[0]
    p_od = np.asarray(traj["info.p_od"][w], float) if "info.p_od" in traj else cog[:1].repeat(T, 0)
    perr = np.linalg.norm((p_od - cog)[:, [0, 2]], axis=1)
    if "info.quat_od" in traj:
        R_d = _quat_mat(np.asarray(traj["info.quat_od"][w], float))
    else:
        R_d = np.broadcast_to(R[0], R.shape)
    Rrel = np.einsum("tji,tjk->tik", R_d, R)
    oerr = np.arccos(np.clip((np.trace(Rrel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    return cog, p_od, perr, oerr


def world_metrics(traj: Mapping, w: int, case: str, ipos: np.ndarray | None = None,
                  K_e: np.ndarray | None = None, x_r: np.ndarray | None = None,
                  K_p: np.ndarray | None = None, p_od_final: np.ndarray | None = None,
                  unilateral: bool = False, uncompensated_force: np.ndarray | None = None
                  ) -> dict:
    """Metrics of world ``w`` of a trajectory dict (see the module docstring).
    ``p_od_final`` (2,): the planned final (x, z) of the object for the interaction-force
    prediction (default: the last logged p_od, which a diverged run freezes early);
    ``uncompensated_force`` (2,): the f_u of :func:`predicted_interaction_force`."""
    t = np.asarray(traj["t"])
    T = t.shape[0]
    fin = _final_slice(T)
    ipos = np.zeros(3) if ipos is None else np.asarray(ipos, float)
    cog, p_od, perr, oerr = _pose_errors(traj, w, ipos)
    fn = np.asarray(traj["normal_force"][w], float)
    out: dict[str, Any] = {}
    if "info.normal_force_desired" in traj:
        fe = np.abs(np.asarray(traj["info.normal_force_desired"][w], float) - fn)
        out["normal_force_error_final_N"] = float(fe[fin].mean(axis=0).max())
        out["normal_force_error_final_per_finger_N"] = [float(v) for v in fe[fin].mean(axis=0)]
        out["normal_force_error_max_N"] = float(fe.max())
    if "info.grasp_cost" in traj:
        U = np.asarray(traj["info.grasp_cost"][w], float)
        out["grasp_cost_initial"] = float(U[0])
        out["grasp_cost_final"] = float(U[-1])
        out["grasp_cost_final_mean"] = float(U[fin].mean())
        out["grasp_cost_ratio"] = float(U[-1] / U[0]) if U[0] > 0 else None
    if "info.f_nabla" in traj:
        fv = np.asarray(traj["info.f_nabla"][w], float)
        out["virtual_force_norm_final"] = float(np.linalg.norm(fv[-1]))
    out.update(
        object_position_error_max_m=float(perr.max()),
        object_position_error_rms_m=float(np.sqrt(np.mean(perr ** 2))),
        object_position_error_final_m=float(perr[-1]),
        object_orientation_error_max_rad=float(oerr.max()),
        object_orientation_error_rms_rad=float(np.sqrt(np.mean(oerr ** 2))),
        contact_lost=bool((fn <= 0).any()),
        normal_force_min_N=float(fn.min()),
    )
    if case == "environment" and K_e is not None:
        K = np.asarray(K_e, float)[:2]
        xr = np.asarray(x_r, float)[:2]
        h_e = interaction_force(cog[:, [0, 2]], K, xr, unilateral)   # (T, 2) x, z
        hn = np.linalg.norm(h_e, axis=1)
        p_end = p_od[-1, [0, 2]] if p_od_final is None else np.asarray(p_od_final, float)
        f_u = np.zeros(2) if uncompensated_force is None else np.asarray(uncompensated_force,
                                                                          float)
        pred = predicted_interaction_force(np.asarray(K_p, float), K, p_end, xr, unilateral, f_u)
        pred0 = predicted_interaction_force(np.asarray(K_p, float), K, p_end, xr, unilateral)
        out.update(
            interaction_force_final_N=float(hn[fin].mean()),
            interaction_force_final_xz_N=[float(v) for v in h_e[fin].mean(axis=0)],
            interaction_force_predicted_N=float(np.linalg.norm(pred)),
            interaction_force_predicted_xz_N=[float(v) for v in pred],
            interaction_force_predicted_exact_model_N=float(np.linalg.norm(pred0)),
            object_weight_uncompensated_xz_N=[float(v) for v in f_u],
            interaction_force_max_N=float(hn.max()),
        )
        out["interaction_force_rel_error"] = (
            float(abs(out["interaction_force_final_N"] - out["interaction_force_predicted_N"])
                  / out["interaction_force_predicted_N"])
            if out["interaction_force_predicted_N"] > 0 else None)
    return out


def aims(case: str, m: Mapping) -> dict:
    """The aims of issue 5 for a case, checked on one world's (or the summary's) metrics."""
    a: dict[str, Any] = {}
    if case == "regrasp":
        r = m.get("grasp_cost_ratio")
        a["grasp_cost_final_le_5pct"] = None if r is None else bool(r <= 0.05)
        a["normal_force_error_le_0.2N"] = bool(m.get("normal_force_error_final_N", np.inf) <= 0.2)
        a["object_position_error_le_5mm"] = bool(m["object_position_error_max_m"] <= 5e-3)
    elif case == "object_motion":
        a["object_position_error_rms_le_2mm"] = bool(m["object_position_error_rms_m"] <= 2e-3)
    else:
        a["grasp_holds"] = not bool(m["contact_lost"])
        e = m.get("interaction_force_rel_error")
        a["interaction_force_within_10pct"] = None if e is None else bool(e <= 0.1)
    return a


def _summarise(worlds: list[dict]) -> dict:
    out: dict[str, Any] = {}
    for k, v in worlds[0].items():
        vals = [w[k] for w in worlds]
        if isinstance(v, bool):
            out[k] = bool(any(vals))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            vv = [x for x in vals if x is not None]
            out[k] = float(max(vv)) if vv else None
        elif v is None:
            vv = [x for x in vals if x is not None]
            out[k] = float(max(vv)) if vv else None
        elif isinstance(v, list):
            out[k] = [float(max(col)) for col in zip(*vals, strict=True)]
    return out


def evaluate(cfg, traj: Mapping, setup) -> dict:
    """The evaluator interface of :mod:`armhand_jax.cases`: per-world metrics and a summary
    (the worst world) for ``task.case`` in :data:`CASES`."""
    case = _case(cfg)
    W = np.asarray(traj["object_pos"]).shape[0]
    ipos = _object_ipos(setup)
    K_e = x_r = K_p = None
    if case == "environment":
        K_e, x_r = environment_params(cfg)
        K_p = np.broadcast_to(np.asarray(_plain(_get(cfg, "controller.params.K_p", 3e3)),
                                         float), (2,))
    p_end = None
    disp = _plain(_get(cfg, "controller.params.trajectory.displacement"))
    if case == "environment" and disp is not None and "info.p_od" in traj:
        disp = np.asarray(disp, float)
        p0 = np.asarray(traj["info.p_od"], float)[:, 0][:, [0, 2]]
        p_end = p0 + (disp[:2] if disp.shape == (3,) else disp[[0, 2]])
    uni = case == "environment" and environment_unilateral(cfg)
    f_u = uncompensated_weight(setup) if case == "environment" else None
    worlds = [world_metrics(traj, w, case, ipos, K_e, x_r, K_p,
                            None if p_end is None else p_end[w], uni, f_u) for w in range(W)]
    for w in worlds:
        w["aims"] = aims(case, w)
    summary = _summarise([{k: v for k, v in w.items() if k != "aims"} for w in worlds])
    summary["aims"] = aims(case, summary)
    return {"worlds": worlds, "summary": summary}


def plots(out: str, cfg, traj: Mapping, setup) -> list[str]:
    """PNG figures mirroring Figs. 4.4-4.10 for world 0; returns their paths."""
    from armhand_jax.plotting import pyplot

    plt = pyplot()

    case = _case(cfg)
    ev = evaluate(cfg, traj, setup)["worlds"][0]
    t = np.asarray(traj["t"])
    w = 0
    ipos = _object_ipos(setup)
    cog, p_od, perr, oerr = _pose_errors(traj, w, ipos)
    files: list[str] = []

    def save(fig, name):
        fig.tight_layout()
        files.append(os.path.join(out, name))
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)

    fn = np.asarray(traj["normal_force"][w], float)
    N = fn.shape[1]
    halves = [list(range(min(2, N))), list(range(2, N))]
    if "info.normal_force_desired" in traj:
        fe = np.abs(np.asarray(traj["info.normal_force_desired"][w], float) - fn)
        fig, ax = plt.subplots(2, 1, figsize=(7, 4.4), sharex=True)
        for a, idx in zip(ax, halves, strict=True):
            for i in idx:
                a.plot(t, fe[:, i], lw=0.8, label=f"finger {i + 1}")
            a.set_ylabel("|f_nd - f_n| [N]")
            a.legend(fontsize=8)
        ax[-1].set_xlabel("t [s]")
        ax[0].set_title("normal force errors (Figs. 4.4, 4.8)")
        save(fig, f"ch4_{case}_normal_force_error.png")

    fig, ax = plt.subplots(2, 1, figsize=(7, 4.4), sharex=True)
    ax[0].plot(t, 1e3 * perr, lw=0.8)
    ax[0].set_ylabel("|p_od - p_o| [mm]")
    ax[1].plot(t, oerr, lw=0.8)
    ax[1].set_ylabel("orientation error [rad]")
    ax[1].set_xlabel("t [s]")
    ax[0].set_title("object pose error (Figs. 4.5, 4.7, 4.10)")
    save(fig, f"ch4_{case}_object_error.png")

    if "info.grasp_cost" in traj:
        fig, ax = plt.subplots(2, 1, figsize=(7, 4.4), sharex=True)
        if "info.f_nabla" in traj:
            fv = np.linalg.norm(np.asarray(traj["info.f_nabla"][w], float), axis=-1)
            for i in range(fv.shape[1]):
                ax[0].plot(t, fv[:, i], lw=0.8, label=f"finger {i + 1}")
            ax[0].legend(fontsize=8)
        ax[0].set_ylabel("|f_nabla| [1/m]")
        ax[1].semilogy(t, np.maximum(np.asarray(traj["info.grasp_cost"][w], float), 1e-12),
                       lw=0.8)
        ax[1].set_ylabel("U (4.8)")
        ax[1].set_xlabel("t [s]")
        ax[0].set_title("virtual forces and grasp cost (Fig. 4.6)")
        save(fig, f"ch4_{case}_virtual_forces_cost.png")

    fig, ax = plt.subplots(2, 1, figsize=(7, 4.4), sharex=True)
    fnd = (np.asarray(traj["info.normal_force_desired"][w], float)
           if "info.normal_force_desired" in traj else None)
    for a, idx in zip(ax, halves, strict=True):
        for i in idx:
            line, = a.plot(t, fn[:, i], lw=0.8, label=f"finger {i + 1}")
            if fnd is not None:
                a.plot(t, fnd[:, i], lw=0.5, ls="--", color=line.get_color())
        a.set_ylabel("f_n [N] (dashed: desired)")
        a.legend(fontsize=8)
    ax[-1].set_xlabel("t [s]")
    ax[0].set_title("normal forces (Fig. 4.9)")
    save(fig, f"ch4_{case}_normal_forces.png")

    if case == "environment":
        K_e, x_r = environment_params(cfg)
        h_e = interaction_force(cog[:, [0, 2]], K_e[:2], x_r[:2], environment_unilateral(cfg))
        fig, ax = plt.subplots(figsize=(7, 3))
        ax.plot(t, np.linalg.norm(h_e, axis=1), lw=0.8, label="|h_e| (4.10)")
        ax.axhline(ev["interaction_force_predicted_N"], ls="--", color="k",
                   label="impedance prediction")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("interaction force [N]")
        ax.legend(fontsize=8)
        save(fig, f"ch4_{case}_interaction_force.png")
    return files
