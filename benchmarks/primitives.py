"""Batched evaluations per second of the grasp primitives: JAX (jit + vmap, one world
written, batched) against a per-grasp NumPy/SciPy loop of the same quantities.

Quantities (one grasp = one evaluation):

- ``grasp_matrix``: G of (2.66), hard fingers, 4 contacts (6 x 12);
- ``split``: the external/internal split (2.70)-(2.72) of random contact forces through G;
  reference: ``numpy.linalg.pinv``;
- ``closure_margin``: the jit-able frictional-form-closure margin of armhand_jax.closure for a
  planar-like 4-contact grasp on a rectangle (hard fingers, mu = 0.5, 8-edge pyramids,
  planar bilateral constraint); reference: the same L1 hull margin from 2d face LPs solved by
  SciPy's HiGHS, one grasp at a time;
- ``fingertip_jacobians`` (if ``armhand_jax.kinematics`` exists): the five fingertip
  Jacobians of the two-arm system of tests/worlds.py; reference: MuJoCo C ``mj_kinematics``,
  ``mj_comPos`` and ``mj_jacSite`` in a loop.

For each quantity and batch size: JAX compile time (``.lower().compile()``, apart), the
median run time over ``--repeats`` runs after a warm-up (``block_until_ready``), evaluations
per second, the per-grasp loop's evaluations per second (timed on at most ``--loop-cap``
grasps, its rate independent of the batch), their ratio, and the largest difference between
the two results on the first grasps. JAX runs in float32 unless ``--x64``; the loops run in
float64.

    python benchmarks/primitives.py --batch 1,256,4096
    python benchmarks/primitives.py --quick
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore", message=".*warp.*")

PLANAR_F = np.zeros((6, 3))
PLANAR_F[1, 0] = PLANAR_F[3, 1] = PLANAR_F[5, 2] = 1.0  # no f_y, no rotation about x or z
MU, K_EDGES = 0.5, 8


# --------------------------------------------------------------------------- inputs


def planar_grasps(batch: int, seed: int = 0):
    """(batch, 4, 3) contact points on the rectangle |x| <= 0.3, |z| <= 0.2 (left, right,
    bottom, top faces, positions drawn along each face) and their outward normals."""
    rng = np.random.default_rng(seed)
    a, b = 0.3, 0.2
    side = lambda lo, hi: rng.uniform(lo, hi, batch)
    const = lambda v: np.full(batch, v)
    r = np.stack([
        np.stack([const(-a), const(0.0), side(-b / 2, b / 2)], 1),  # left face
        np.stack([const(a), const(0.0), side(-b / 2, b / 2)], 1),  # right face
        np.stack([side(-a / 2, a / 2), const(0.0), const(-b)], 1),  # bottom face
        np.stack([side(-a / 2, a / 2), const(0.0), const(b)], 1),  # top face
    ], axis=1)
    n = np.broadcast_to(np.array([[-1.0, 0, 0], [1, 0, 0], [0, 0, -1], [0, 0, 1]]),
                        (batch, 4, 3)).copy()
    h = rng.normal(size=(batch, 12))
    return r, n, h


# --------------------------------------------------------------------------- NumPy loop


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def np_grasp_matrix(r):
    return np.hstack([np.vstack([np.eye(3), _skew(ri)]) for ri in r])


def np_split(r, h):
    G = np_grasp_matrix(r)
    h_e = np.linalg.pinv(G) @ (G @ h)
    return np.concatenate([h_e, h - h_e])


def np_primitive_wrenches(r, n, mu, k):
    """Reduced (f_x, f_z, m_y / L) pyramid-edge wrenches of a planar grasp, L = max |r_i|."""
    L = np.max(np.linalg.norm(r, axis=1))
    th = 2 * np.pi * np.arange(k) / k
    cols = []
    for ri, ni in zip(r, n, strict=True):
        t = np.cross([0.0, 1.0, 0.0], ni)
        t /= np.linalg.norm(t)
        kk = np.cross(ni, t)
        for a in th:
            f = -ni + mu * (np.cos(a) * t + np.sin(a) * kk)
            m = np.cross(ri, f) / L
            cols.append([f[0], f[2], m[1]])
    return np.array(cols).T


def np_margin(r, n, resolution):
    from scipy.optimize import linprog

    W = np_primitive_wrenches(r, n, MU, K_EDGES)
    d, m = W.shape
    best = np.inf
    for i in range(d):
        for s in (1.0, -1.0):
            others = [q for q in range(d) if q != i]
            cost = np.zeros(d)
            cost[-1] = 1.0
            A = np.hstack([W[others].T, -np.ones((m, 1))])
            res = linprog(cost, A_ub=A, b_ub=-s * W[i], method="highs",
                          bounds=[(-1, 1)] * (d - 1) + [(None, None)])
            best = min(best, res.fun)
    return np.array(best - resolution)


def mujoco_jacobians(system, q):
    import mujoco

    m = system.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[system.qpos_adr] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    jp = np.zeros((3, m.nv))
    jr = np.zeros((3, m.nv))
    out = []
    for sid in system.tip_site_ids:
        mujoco.mj_jacSite(m, d, jp, jr, int(sid))
        out.append(np.vstack([jp, jr])[:, system.dof_adr])
    return np.stack(out)


# --------------------------------------------------------------------------- timing


def time_jax(fn, args, repeats):
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), t_compile, out


def time_loop(fn, per_grasp_args, cap):
    n = min(cap, len(per_grasp_args))
    t0 = time.perf_counter()
    outs = [fn(*a) for a in per_grasp_args[:n]]
    dt = time.perf_counter() - t0
    return n / dt, outs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", default="1,256,4096",
                    help="comma-separated batch sizes (default 1,256,4096)")
    ap.add_argument("--quick", action="store_true",
                    help="small batches (1,64), 3 repeats, short loops: a smoke run")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--loop-cap", type=int, default=2000,
                    help="grasps timed in the per-grasp loops (the margin loop uses a tenth)")
    ap.add_argument("--x64", action="store_true", help="run JAX in float64")
    ap.add_argument("--only", default="",
                    help="comma-separated subset of quantities to run")
    args = ap.parse_args(argv)
    if args.quick:
        args.batch, args.repeats, args.loop_cap = "1,64", 3, 100

    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from armhand_jax import closure, grasp

    batches = [int(b) for b in args.batch.split(",") if b]
    only = {q for q in args.only.split(",") if q}
    dtype = np.float64 if args.x64 else np.float32
    res_default = float(np.sqrt(np.finfo(dtype).eps))  # the margin's default resolution
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}".rstrip(":")

    def w_grasp(r, n):
        return grasp.grasp_matrix(r, n, "hard_finger")

    def w_split(r, n, h):
        G = grasp.grasp_matrix(r, n, "hard_finger")
        h_e, h_i = grasp.decompose_forces(G, h)
        return jnp.concatenate([h_e, h_i])

    def w_margin(r, n):
        return closure.frictional_form_closure_margin(r, n, MU, "hard_finger", PLANAR_F,
                                                      k=K_EDGES)

    quantities = {
        # name: (batched JAX function, per-grasp loop function, loop-cap divisor)
        "grasp_matrix": (lambda r, n, h: jax.vmap(w_grasp)(r, n),
                         lambda r, n, h: np_grasp_matrix(r), 1),
        "split": (lambda r, n, h: jax.vmap(w_split)(r, n, h),
                  lambda r, n, h: np_split(r, h), 1),
        "closure_margin": (lambda r, n, h: jax.vmap(w_margin)(r, n),
                           lambda r, n, h: np_margin(r, n, res_default), 10),
    }

    system = None
    try:
        from armhand_jax import kinematics  # noqa: F401  (another issue's module)

        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..",
                                        "tests"))
        from worlds import TWO_ARM_SPEC, TWO_ARM_XML

        from armhand_jax import System

        system = System.from_mjcf(TWO_ARM_XML, TWO_ARM_SPEC)
    except ImportError as e:
        print(f"(fingertip Jacobians skipped: {e})")

    rows = []
    for batch in batches:
        r, n, h = planar_grasps(batch)
        jr, jn, jh = (jnp.asarray(x, dtype) for x in (r, n, h))
        for name, (batched, loop_fn, cap_div) in quantities.items():
            if only and name not in only:
                continue
            t, tc, out = time_jax(batched, (jr, jn, jh), args.repeats)
            per = [(r[i], n[i], h[i]) for i in range(batch)]
            rate_np, outs = time_loop(loop_fn, per, max(1, args.loop_cap // cap_div))
            k = min(len(outs), 16)
            diff = float(np.max(np.abs(np.asarray(out[:k], np.float64).reshape(k, -1)
                                       - np.stack(outs[:k]).reshape(k, -1))))
            rows.append((name, device, batch, tc, batch / t, rate_np, diff))
        if system is not None and (not only or "fingertip_jacobians" in only):
            from armhand_jax import kinematics

            rng = np.random.default_rng(1)
            q = rng.uniform(-0.5, 0.5, (batch, system.n))
            jq = jnp.asarray(q, dtype)
            def tips(qq):
                return jax.vmap(lambda qi: kinematics.fingertip_jacobians(system, qi))(qq)

            t, tc, out = time_jax(tips, (jq,), args.repeats)
            rate_np, outs = time_loop(lambda qi: mujoco_jacobians(system, qi),
                                      [(q[i],) for i in range(batch)], args.loop_cap)
            k = min(len(outs), 16)
            diff = float(np.max(np.abs(np.asarray(out[:k], np.float64) - np.stack(outs[:k]))))
            rows.append(("fingertip_jacobians", device, batch, tc, batch / t, rate_np, diff))

    print()
    print(f"float{'64' if args.x64 else '32'} JAX vs float64 per-grasp loop; "
          f"jax {jax.__version__}; {time.strftime('%Y-%m-%d')}")
    head = ("quantity", "device", "batch", "compile s", "jax evals/s", "loop evals/s",
            "ratio", "max |diff|")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name, device, batch, tc, rj, rn, diff in rows:
        print(f"| {name} | {device} | {batch} | {tc:.2f} | {rj:,.0f} | {rn:,.0f} | "
              f"{rj / rn:.1f} | {diff:.1e} |")
    return rows


if __name__ == "__main__":
    main()
