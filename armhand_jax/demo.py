"""A short tour of the modeling layer on the planar case-study world (thesis 3.2 / 4.2).

Builds the world of ``configs/ch4_regrasp.yaml``, evaluates at the initial grasp the fingertip
frames and Jacobians (2.4)-(2.7), the mass matrix B(q) (2.27) and bias forces (2.36), the
manipulability (3.40), the hard-finger grasp matrix (2.66) of the fingertip contacts and its
internal-force null space (2.72), the unit frictionless residuals (3.35) and the cost U (4.8),
checks the Jacobians against MuJoCo C, and draws the system with its contact normals.

    python -m armhand_jax.demo --out runs/demo
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="armhand demo", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "configs",
                                                     "ch4_regrasp.yaml"))
    ap.add_argument("--out", default="runs/demo")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    from armhand_jax import dynamics as dyn
    from armhand_jax import grasp, kinematics
    from armhand_jax.config import load_config
    from armhand_jax.worlds import build

    t0 = time.perf_counter()
    cfg = load_config(args.config)
    world = build(cfg.world, cfg.sim)
    system = world.system
    m = world.mj_model
    d = world.make_data()
    mujoco.mj_forward(m, d)
    q = jnp.asarray(system.q_from_qpos(d.qpos.copy()))
    qpos_ref = jnp.asarray(d.qpos.copy())

    kin = jax.jit(kinematics.forward_kinematics)(system, q, qpos_ref)
    B = jax.jit(dyn.mass_matrix)(system, q, qpos_ref)
    bias = jax.jit(dyn.bias_forces)(system, q, jnp.zeros_like(q), qpos_ref)
    manip = jax.jit(kinematics.manipulability)(system, q, qpos_ref)

    # MuJoCo C reference for the fingertip Jacobians
    jac_err = 0.0
    for i, f in enumerate(system.fingers):
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, f.tip_site_id)
        J_ref = np.vstack([jp, jr])[:, system.dof_adr]
        jac_err = max(jac_err, float(np.abs(np.asarray(kin.tip_jac[i]) - J_ref).max()))

    # contacts: pad apexes on the object, outward object normals from the contact solver
    obj = system.object_body_id
    p_obj = d.xpos[obj].copy()
    r, n = [], []
    for c in d.contact[: d.ncon]:
        gb = (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2])
        if obj not in gb:
            continue
        normal = np.array(c.frame[:3])  # from geom1 to geom2
        normal = -normal if gb[0] == obj else normal
        r.append(c.pos - p_obj)
        n.append(-normal)  # outward from the object
    r, n = np.array(r), np.array(n)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    G = grasp.grasp_matrix(jnp.asarray(r), jnp.asarray(n), "hard_finger")
    basis = grasp.internal_force_basis(G)
    eps_f, eps_m = grasp.frictionless_residuals(jnp.asarray(r), jnp.asarray(n))
    U = grasp.grasp_cost(jnp.asarray(r), jnp.asarray(n))
    elapsed = time.perf_counter() - t0

    report = {
        "world": repr(world), "n_joints": system.n, "n_fingers": system.n_fingers,
        "n_contacts": int(len(r)),
        "fingertip_jacobian_max_error_vs_mj_jacSite": jac_err,
        "mass_matrix_min_eigenvalue": float(np.linalg.eigvalsh(np.asarray(B)).min()),
        "gravity_torque_norm": float(np.linalg.norm(np.asarray(bias))),
        "manipulability": np.asarray(manip).tolist(),
        "grasp_matrix_rank": int(np.linalg.matrix_rank(np.asarray(G))),
        "internal_force_dimension": int(basis.shape[1]),
        "frictionless_residuals": [float(jnp.linalg.norm(eps_f)), float(jnp.linalg.norm(eps_m))],
        "grasp_cost_U": float(U),
        "seconds": elapsed,
    }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "demo.json"), "w") as f:
        json.dump(report, f, indent=2)
    _plot(m, d, system, np.asarray(kin.tip_pos), r + p_obj, n, os.path.join(args.out, "demo.png"))
    width = max(len(k) for k in report)
    for k, v in report.items():
        print(f"{k:<{width}}  {v}")
    print(f"wrote {os.path.join(args.out, 'demo.json')} and demo.png")
    return report


def _plot(m, d, system, tips, contacts, normals, path):
    from armhand_jax.plotting import pyplot

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6, 5))
    for arm in system.arms:
        chains = [[d.xpos[int(m.jnt_bodyid[j])] for j in arm.joint_ids]
                  + [d.xpos[arm.palm_body_id]]]
        for f in arm.fingers:
            chains.append([d.xpos[arm.palm_body_id]]
                          + [d.xpos[int(m.jnt_bodyid[j])] for j in f.joint_ids]
                          + [d.site_xpos[f.tip_site_id]])
        for ch in chains:
            pts = np.array(ch)
            ax.plot(pts[:, 0], pts[:, 2], "-o", color="tab:blue", ms=3, lw=2)
    ax.plot(tips[:, 0], tips[:, 2], "s", color="tab:green", label="fingertip frames")
    for tip in tips:  # the elastic pad from the fingertip frame to its contact
        k = int(np.argmin(np.linalg.norm(contacts - tip, axis=1)))
        ax.plot([tip[0], contacts[k, 0]], [tip[2], contacts[k, 2]], color="tab:orange", lw=3)
    for c, nn in zip(contacts, normals, strict=True):
        ax.annotate("", xy=(c[0] + 0.03 * nn[0], c[2] + 0.03 * nn[2]), xytext=(c[0], c[2]),
                    arrowprops={"arrowstyle": "->", "color": "tab:red"})
    ax.plot(contacts[:, 0], contacts[:, 2], "o", color="tab:red", ms=4,
            label="contacts, outward normals")
    obj = system.object_body_id
    ax.plot(*d.xpos[obj][[0, 2]], "k+", ms=12, label="object origin")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title("planar dual-arm/hand system at the initial grasp")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
