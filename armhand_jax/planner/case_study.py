"""The planning problem of the chapter 3 case study (thesis 3.2) on the planar dual-arm world.

:func:`ch3_problem` turns the planar world's System and metadata (``armhand_jax.worlds``,
object ``box``) into a :class:`~armhand_jax.planner.PlannerModel` with the thesis's tasks and
constraints and a :class:`~armhand_jax.planner.PlannerParams` with the parameters of 3.2.4:

- q~ = [q (14); eta]: every contact has a ball angle theta_j about y (``ball="hinge_y"``); the
  contacts of fingers 3 and 4, which slide (3.2.1), also have their chart coordinate xi_j on a
  box side (:class:`~armhand_jax.surfaces.PlanarRectangleFace`), while fingers 1 and 2 keep
  theirs constant ((3.38) calls xi_1, xi_2 "constant values"): eta = [theta_1, theta_2, xi_3,
  theta_3, xi_4, theta_4], n~ = 20, W = diag(4 on the arm joints, 1 elsewhere);
- main task: the object pose seen through each extended finger (x, z and the angle about y),
  J~ (12 x 22) and G~ (12 x 12) the planar rows of (3.2) from
  :func:`armhand_jax.contact_kinematics.extended_finger`, the quaternion error of (3.6),
  K_o = 450 I_12, desired pose = the initial one;
- tasks in priority order: t1 the unit frictionless moment residual eps_m (3.35), k_t1 = 30;
  t2 the symmetric grasp of fingers 3 and 4 (3.38), K_t2 = 73.5 I_2; t3 the simplified
  manipulability (3.41)-(3.42) with w_d = 1.80, 1.30, 1.80, 1.30, K_t3 = 180 I_4;
- constraints: joint limits (3.44) at +-1.6 rad, delta = 2.2, k_j = 2, and finger collision
  (3.45)-(3.46) with d_s = 50 mm, k = 1, combined by (3.9).

Pad model: with ``pad_model="sphere"`` (default) the extended finger's point is the centre of
the world's spherical pad at the desired compression, p_f + (l - r - dl_d) z_f, and the pad
length of (2.13) is the sphere radius r: the contact then stays on the sphere when the finger
turns about the contact (the passive angle theta), as it does in the world. ``"thesis"`` uses
the tip site and (2.13) with the rest length l and dl_d = f_d / k along the normal.

The thesis's xi_d3 = -30 mm, xi_d4 = 84.5 mm are coordinates of its own charts; the stated intent
(fingers 3 and 4 symmetric to fingers 1 and 2 about the object's centre) is reproduced by the
default ``xi_d``: the mirror images (x -> -x) of the initial contacts of fingers 1 and 2 in the
world's charts. The thesis does not give C-bar, C-underbar, mu, k_grad and gamma_s. Defaults
chosen here (they reproduce the thesis's qualitative findings in the planner, see the issue note):
C-bar = 0.01, C-underbar = 0.002, mu = 100 1/s, k_grad = 5, gamma = (1, 1), a reinsertion
prediction of 0.1 J^+ e ((3.15) prints the full step J^+ e, with which the manipulability task,
far from its target, is never predicted safe again), and a weight of 100 on the sliding
coordinates xi_3, xi_4 in W (printed: 1). With weight 1, sliding is so cheap that the main task's
pseudo-inverse slides the contacts to correct pose errors and the projection N(J~) J_t^+ of the
xi-tasks keeps about 1 % of their velocity: they converge at 0.3 1/s instead of k_t.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import ConfigError
from armhand_jax.grasp import frictionless_residuals
from armhand_jax.planner.clik import object_pose_error, whole_system_weights
from armhand_jax.planner.plan import MainTask, PlannerModel, PlannerParams
from armhand_jax.planner.supervisor import supervisor_params
from armhand_jax.planner.tasks import (
    collision_cost,
    joint_limit_cost,
    manipulability_index_sets,
    simplified_manipulability_task,
    symmetric_grasp_task,
)

Array = jax.Array

ROWS = np.array([0, 2, 4])  # planar components of a twist: v_x, v_z, omega_y
_FACE = {"top": "+z", "bottom": "-z", "right": "+x", "left": "-x"}


class Ch3Problem(NamedTuple):
    """The case study's planning problem (static parts numpy, params a pytree)."""

    model: PlannerModel
    params: PlannerParams
    q_tilde0: np.ndarray  # (22,) initial [q; eta]
    eta0: np.ndarray  # (8,)
    xi_index: np.ndarray  # (4,) positions of xi_j in q~ (-1: a fixed contact, xi constant)
    theta_index: np.ndarray  # (4,) positions of theta_j in q~
    xi_fixed: np.ndarray  # (4,) the constant xi of the fixed contacts (initial values)
    charts: tuple  # PlanarRectangleFace per finger
    f_d: np.ndarray  # (4,) desired compressive normal forces
    push_directions: Any  # q~ -> (4, 3) world-frame push directions (-outward normals)
    finger_points: Any  # q -> (4, 3) the extended fingers' points (world)
    object_poses: Any  # q~ -> ((4, 3) positions, (4, 3, 3) rotations) through each finger
    pose_d: tuple  # (p_od (3,), R_od (3, 3))


def _rot_y(a):
    c, s = jnp.cos(a), jnp.sin(a)
    z, o = jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


def _block_diag(blocks: Sequence[Array]) -> Array:
    r = sum(b.shape[0] for b in blocks)
    c = sum(b.shape[1] for b in blocks)
    out = jnp.zeros((r, c), dtype=blocks[0].dtype)
    i = j = 0
    for b in blocks:
        out = out.at[i : i + b.shape[0], j : j + b.shape[1]].set(b)
        i, j = i + b.shape[0], j + b.shape[1]
    return out


def ch3_problem(
    system,
    meta: Mapping,
    q0,
    *,
    K_o: float = 450.0,
    f_d: Sequence[float] = (2.0, 2.0, 0.2, 0.2),
    xi_d: Sequence[float] | None = None,
    xi_bar: float = 0.0,
    w_d: Sequence[float] = (1.80, 1.30, 1.80, 1.30),
    w_bar: float = 0.0,
    k_t: Sequence[float] = (30.0, 73.5, 180.0),
    q_limit: float = 1.6,
    delta: float = 2.2,
    k_jl: float = 2.0,
    d_s: float = 0.05,
    k_ca: float = 1.0,
    gammas: Sequence[float] = (1.0, 1.0),
    k_grad: float = 5.0,
    cost_high: float = 0.01,
    cost_low: float = 0.002,
    mu: float = 100.0,
    reinsert_step: float = 0.1,
    damping: float = 1e-4,
    task_damping: float = 1e-6,
    arm_weight: float = 4.0,
    passive_weight: float = 1.0,
    slide_weight: float | None = 100.0,
    pad_model: str = "sphere",
    sliding: Sequence[int] = (2, 3),
    printed_joint_cost: bool = False,
) -> Ch3Problem:
    """Build the 3.2 planning problem for the planar world (``meta`` = ``World.meta``, ``q0`` the
    initial joints). Keyword arguments are the parameters of 3.2.4 (see the module docstring)."""
    from armhand_jax.contact_kinematics import (
        ball_rotation,
        consistent_object_position,
        contact_angles,
        extended_finger,
    )
    from armhand_jax.kinematics import forward_kinematics
    from armhand_jax.spatial import twist_transfer
    from armhand_jax.surfaces import PlanarRectangleFace

    obj = meta["object"]
    if obj.get("shape") != "box":
        raise ConfigError(f"ch3_problem: the 3.2 case study uses the box, got {obj.get('shape')!r}")
    if pad_model not in ("sphere", "thesis"):
        raise ConfigError(f"ch3_problem: pad_model must be 'sphere' or 'thesis', got {pad_model!r}")
    n, N = system.n, system.n_fingers
    if N != 4 or n != 14:
        raise ConfigError(f"ch3_problem expects the planar world's 14 joints and 4 fingers, got "
                          f"{n} and {N}")
    con, pad = meta["contacts"], meta["pad"]
    faces = list(con["faces"])
    for f in faces:
        if f not in _FACE:
            raise ConfigError(f"ch3_problem: unknown box face {f!r}; valid: {sorted(_FACE)}")
    charts = tuple(PlanarRectangleFace(np.asarray(obj["half_size"], float), _FACE[f])
                   for f in faces)
    f_d = np.asarray(f_d, dtype=float)
    k_pad, l_rest, radius = float(pad["stiffness"]), float(pad["rest_length"]), float(pad["radius"])
    dl_d = f_d / k_pad
    if pad_model == "sphere":
        shift = l_rest - radius - dl_d  # along z_f, tip site -> pad sphere centre
        l_m, dl_m = np.full(N, radius), np.zeros(N)
    else:
        shift = np.zeros(N)
        l_m, dl_m = np.full(N, l_rest), dl_d
    x0, z0 = obj["pos0"]
    p_od = jnp.array([x0, 0.0, z0])
    R_od = _rot_y(jnp.asarray(float(obj["angle0"])))

    sliding = tuple(int(j) for j in sliding)
    xi_index, th_index, k = np.full(N, -1), np.zeros(N, dtype=int), n
    for j in range(N):
        if j in sliding:
            xi_index[j], k = k, k + 1
        th_index[j], k = k, k + 1
    n_eta = k - n
    pts = np.asarray(con["point_object"], float)
    xi0 = np.array([float(np.asarray(charts[j].tangents(jnp.zeros(1)))[:, 0] @ pts[j])
                    for j in range(N)])

    def xi_of(q_tilde, j):
        if xi_index[j] < 0:
            return jnp.asarray(xi0[j : j + 1], dtype=q_tilde.dtype)
        return q_tilde[xi_index[j] : xi_index[j] + 1]

    def xis(q_tilde):
        return jnp.stack([xi_of(q_tilde, j) for j in range(N)])

    # The hinge_y ball needs finger frames whose y axis is the world's +y; arm 2 is arm 1 turned
    # by pi about the vertical, so its tip frames have y along -y: turn them by pi about their z
    # (the pad axis is kept; a frame change does not change the world-frame twist).
    q0 = jnp.asarray(q0, dtype=float)
    kin0 = forward_kinematics(system, q0)
    flip = np.asarray(kin0.tip_rot)[:, 1, 1] < 0
    F = jnp.asarray(np.where(flip[:, None, None], np.diag([-1.0, -1.0, 1.0]), np.eye(3)))

    def fingers(q):
        kin = forward_kinematics(system, q)
        R_f = kin.tip_rot @ F
        s = jnp.asarray(shift)[:, None] * R_f[:, :, 2]
        p = kin.tip_pos + s
        J = jnp.stack([twist_transfer(s[j]) @ kin.tip_jac[j] for j in range(N)])
        return p, R_f, J

    def finger_points(q):
        return fingers(q)[0]

    def poses(q_tilde, p_f, R_f):
        ps, Rs = [], []
        for j in range(N):
            xi, th = xi_of(q_tilde, j), q_tilde[th_index[j] : th_index[j] + 1]
            R_c = R_f[j] @ ball_rotation(th, "hinge_y")
            R_o = R_c @ charts[j].gauss_frame(xi).T
            ps.append(consistent_object_position(charts[j], xi, R_o, p_f[j], l_m[j], dl_m[j]))
            Rs.append(R_o)
        return jnp.stack(ps), jnp.stack(Rs)

    def object_poses(q_tilde):
        p_f, R_f, _ = fingers(q_tilde[:n])
        return poses(q_tilde, p_f, R_f)

    def main(q_tilde, t):
        p_f, R_f, J_F = fingers(q_tilde[:n])
        p_o, R_o = poses(q_tilde, p_f, R_f)
        J_rows, J_eta, G, err = [], [], [], []
        for j in range(N):
            xi, th = xi_of(q_tilde, j), q_tilde[th_index[j] : th_index[j] + 1]
            ef = extended_finger(charts[j], xi, th, R_o[j], R_f[j], l_m[j], dl_m[j], "hinge_y")
            J_rows.append(J_F[j][ROWS])
            cols = slice(0, 2) if xi_index[j] >= 0 else slice(1, 2)  # [xi, theta] or [theta]
            J_eta.append(ef.J_eta[ROWS][:, cols])
            G.append(ef.G[np.ix_(ROWS, ROWS)])
            err.append(object_pose_error(p_od, R_od, p_o[j], R_o[j])[ROWS])
        J = jnp.concatenate([jnp.concatenate(J_rows), _block_diag(J_eta)], axis=1)
        return MainTask(J=J, G=_block_diag(G), error=jnp.concatenate(err),
                        xdot_d=jnp.zeros(3 * N, dtype=J.dtype))

    def contact_fn(xi):
        c = jnp.stack([charts[j].point(xi[j]) for j in range(N)])
        nn = jnp.stack([charts[j].normal(xi[j]) for j in range(N)])
        return c, nn

    sets = manipulability_index_sets(system)
    if any(xi_index[j] < 0 for j in (2, 3)):
        raise ConfigError("ch3_problem: fingers 3 and 4 must slide (they carry the symmetric-grasp "
                          f"task), got sliding={sliding}")
    sym_index = xi_index[2:]
    tasks = (
        lambda q, p: frictionless_residuals(*contact_fn(xis(q)))[1][None],
        lambda q, p: symmetric_grasp_task(q, sym_index, p["xi_d"], p["xi_bar"]),
        lambda q, p: simplified_manipulability_task(q, sets, p["w_d"], p["w_bar"]),
    )

    def costs(q_tilde, p):
        q = q_tilde[:n]
        c_jl = joint_limit_cost(q, -p["q_limit"], p["q_limit"], p["k_jl"], p["delta"],
                                printed=printed_joint_cost)
        c_ca = collision_cost(finger_points(q), p["d_s"], p["k_ca"])
        return jnp.stack([c_jl, c_ca])

    # initial contact variables from the world's initial grasp
    _, R_f0, _ = fingers(q0)
    th0 = np.array([float(contact_angles(charts[j], jnp.array([xi0[j]]), R_od, R_f0[j],
                                         "hinge_y")[0]) for j in range(N)])
    eta0 = np.zeros(n_eta)
    for j in range(N):
        if xi_index[j] >= 0:
            eta0[xi_index[j] - n] = xi0[j]
        eta0[th_index[j] - n] = th0[j]
    if xi_d is None:  # mirror images of fingers 1 and 2 about the object's vertical axis
        mirror = pts[:2] * np.array([-1.0, 1.0, 1.0])
        xi_d = [float(np.asarray(charts[2 + i].tangents(jnp.zeros(1)))[:, 0] @ mirror[i])
                for i in range(2)]
    f = lambda x: jnp.asarray(x, dtype=float)
    params = PlannerParams(
        K_o=f(K_o),
        task_gains=(f(k_t[0]), f(k_t[1]), f(k_t[2])),
        task_desired=(jnp.zeros(1), jnp.zeros(2), jnp.zeros(4)),
        task_params=(None, {"xi_d": f(xi_d), "xi_bar": f(xi_bar)},
                     {"w_d": f(w_d), "w_bar": f(w_bar)}),
        cost_params={"q_limit": f(q_limit), "delta": f(delta), "k_jl": f(k_jl), "d_s": f(d_s),
                     "k_ca": f(k_ca)},
        gammas=f(gammas),
        k_grad=f(k_grad),
        damping=f(damping),
        task_damping=f(task_damping),
        supervisor=supervisor_params(cost_high, cost_low, mu, reinsert_step),
    )
    weights = whole_system_weights(system, n_eta, arm_weight)
    weights[n:] = passive_weight
    if slide_weight is not None:  # the sliding coordinates xi_3, xi_4 (m) apart from theta (rad)
        weights[xi_index[xi_index >= 0]] = slide_weight
    model = PlannerModel(main=main, tasks=tasks, costs=costs, weights=weights)

    def push_directions(q_tilde):
        return jnp.stack([-(R_od @ charts[j].normal(xi_of(q_tilde, j))) for j in range(N)])

    return Ch3Problem(model, params, np.concatenate([np.asarray(q0), eta0]), eta0, xi_index,
                      th_index, xi0, charts, f_d, push_directions, finger_points, object_poses,
                      (p_od, R_od))
