"""Closed-loop throughput: MJX batches against CPU MuJoCo, under the same controller.

For each world config (default: the planar world of 4.2, ``configs/ch4_regrasp.yaml``, and the
chapter 5 world, ``configs/ch5_arm_hand.yaml``), under ``pd_hold`` with sensor noise on:

* **mjx** -- closed-loop world-steps/s of ``jit(vmap(Engine.run))`` against the batch size;
  compile time reported apart (``.lower().compile()``), the median of ``--repeats`` timed runs
  after a warm-up, ``block_until_ready``;
* **physics** -- plain physics, no controller: ``jit(vmap(scan(mjx.step)))`` and a
  single-thread ``mj_step`` loop, for the plain-physics ratio;
* **cpu** -- CPU MuJoCo with the same controller and sensors (``sim.validate.run_mujoco``: a
  ``mj_step1``/``mj_step2`` loop, the controller jitted on the CPU), single thread, and a
  process pool over all cores (``--workers``), each process running whole worlds;
* **grad** -- the gradient of a 1 s rollout loss (object position error at the end) with
  respect to the pd_hold gains, per batch in ``--grad-batch``: time, and memory per world
  (peak bytes in use from ``jax.devices()[0].memory_stats()`` where the device reports it, and
  the compiled executable's temporary buffer size);
* **iterations** -- a solver-iterations sweep (``--iterations``, default 1 2 4 8): MJX
  throughput at the largest batch and the MJX-vs-MuJoCo agreement of one world over 0.5 s
  with noise off (object position and normal-force deviation).

The mjx and grad batches are split over ``--devices`` (default: all local devices, with
:mod:`armhand_jax.parallel`; a batch the device count does not divide is padded with copies of
its last world, and only the real worlds are counted); several values sweep the device count,
each row carrying its ``devices``.

Prints a table and writes every number with device, date and command to ``--json``.

    python benchmarks/throughput.py --quick --json /tmp/quick.json        # CPU smoke run
    python benchmarks/throughput.py --batch 1024 4096 16384 65536 --json results.json
    python benchmarks/throughput.py --devices 1 2 4 8 --skip physics cpu iterations --json s.json
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import time

from _meta import run_metadata

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_CONFIGS = [os.path.join(ROOT, "configs", "ch4_regrasp.yaml"),
                   os.path.join(ROOT, "configs", "ch5_arm_hand.yaml")]


def _setup(config, overrides=()):
    from armhand_jax.config import load_config
    from armhand_jax.sim.setup import from_config

    cfg = load_config(config, ["controller=pd_hold", "output.log_every=1", *overrides])
    return from_config(cfg)


def _median_time(fn, repeats):
    import jax

    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


# ----------------------------------------------------------------------------------------------
def _mesh(devices):
    from armhand_jax import parallel

    return parallel.device_mesh(devices)


def bench_mjx(st, batch, periods, repeats, devices=1):
    """Closed-loop MJX: world-steps/s at one batch size (compile apart), the worlds split over
    ``devices`` (a batch they do not divide is padded; only the ``batch`` real worlds count)."""
    import jax
    import numpy as np

    from armhand_jax import parallel
    from armhand_jax.sim import world_keys

    mesh = _mesh(devices)
    eng = st.engine
    chunk = max(1, periods)
    keys = world_keys(0, batch)
    models, axes = st.models(batch, 0)
    params, models, keys = parallel.place(
        (st.params, *parallel.pad_worlds((models, keys), (axes, 0), mesh.size)), (None, axes, 0),
        mesh)
    q0 = np.asarray(st.world.qpos0)
    init = jax.jit(parallel.map_worlds(eng.init, mesh, (None, axes, None, None, 0)))
    carry = jax.block_until_ready(init(params, models, q0, None, keys))
    run = jax.jit(parallel.map_worlds(functools.partial(eng.run, n_logs=chunk), mesh,
                                      (None, axes, 0, None)))
    t0 = time.perf_counter()
    comp = run.lower(params, models, carry, 0).compile()
    compile_s = time.perf_counter() - t0
    out = comp(params, models, carry, 0)  # warm-up
    jax.block_until_ready(out)
    div = int(np.asarray(out[0].diverged)[:batch].sum())
    t = _median_time(lambda: comp(params, models, carry, 0), repeats)
    steps = batch * chunk * eng.ticks_per_log
    return {"batch": batch, "devices": mesh.size, "steps_per_world": chunk * eng.ticks_per_log,
            "compile_s": compile_s, "run_s": t, "world_steps_per_s": steps / t, "diverged": div}


def bench_physics(st, batch, steps, repeats):
    """Plain physics: MJX scan of mjx.step over a batch, and a single-thread mj_step loop."""
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import mjx

    m = st.plant.mj_model
    mx = st.plant.model
    d0 = mjx.make_data(mx).replace(qpos=jnp.asarray(np.asarray(st.world.qpos0)),
                                   ctrl=jnp.asarray(np.asarray(st.world.ctrl0)))
    batch_d = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), d0)

    def roll(d):
        return jax.lax.scan(lambda c, _: (mjx.step(mx, c), None), d, None, length=steps)[0]

    f = jax.jit(jax.vmap(roll))
    t0 = time.perf_counter()
    comp = f.lower(batch_d).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(comp(batch_d))
    t = _median_time(lambda: comp(batch_d), repeats)
    out = {"batch": batch, "compile_s": compile_s, "mjx_world_steps_per_s": batch * steps / t}
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    n = max(steps, 1000)
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    out["cpu_steps_per_s"] = n / (time.perf_counter() - t0)
    return out


# ----------------------------------------------------------------------------------------------
_WORKER = {}


def _worker_init(config, overrides, periods):
    os.environ["JAX_PLATFORMS"] = "cpu"
    import numpy as np

    from armhand_jax.sim import world_keys
    from armhand_jax.sim.validate import run_mujoco

    st = _setup(config, overrides)
    keys = world_keys(0, 1)
    run_mujoco(st.engine, st.params, None, np.asarray(st.world.qpos0), None, keys[0], 2)
    _WORKER.update(st=st, periods=periods)


def _worker_task(seed):
    import numpy as np

    from armhand_jax.sim import world_keys
    from armhand_jax.sim.validate import run_mujoco

    st = _WORKER["st"]
    r = run_mujoco(st.engine, st.params, None, np.asarray(st.world.qpos0), None,
                   world_keys(seed, 1)[0], _WORKER["periods"])
    return os.getpid(), r.steps, r.wall_s


def bench_cpu(st, config, overrides, periods, workers, worlds_per_worker):
    """CPU MuJoCo + the same controller: single thread, then a process pool."""
    import multiprocessing as mp

    import numpy as np

    from armhand_jax.sim import world_keys
    from armhand_jax.sim.validate import run_mujoco

    r = run_mujoco(st.engine, st.params, None, np.asarray(st.world.qpos0), None,
                   world_keys(0, 1)[0], periods)
    out = {"single_thread_world_steps_per_s": r.steps / r.wall_s, "compile_s": r.compile_s,
           "steps": r.steps}
    if workers > 1:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_worker_init,
                      initargs=(config, tuple(overrides), periods)) as pool:
            res = pool.map(_worker_task, range(workers * worlds_per_worker), chunksize=1)
        by_pid = {}
        for pid, steps, wall in res:
            s, w = by_pid.get(pid, (0, 0.0))
            by_pid[pid] = (s + steps, w + wall)
        total = sum(s for s, _ in by_pid.values())
        longest = max(w for _, w in by_pid.values())
        out.update(workers=workers, processes_used=len(by_pid),
                   pool_world_steps_per_s=total / longest)
    return out


# ----------------------------------------------------------------------------------------------
def bench_grad(st, batch, seconds, repeats, devices=1, per_world=False, world_ids=None):
    """Gradient of a rollout loss (final object position error) w.r.t. the pd_hold gains, the
    worlds split over ``devices`` (the mean and its gradient reduced across them by XLA).

    ``per_world``: take each world's own gradient (``vmap`` of ``value_and_grad``; the same
    backward pass, the reduction after it) and report how many worlds' gradients are not
    finite, the first such world indices, and whether those worlds had diverged -- the
    diagnosis of a non-finite batch gradient, with the largest and median per-world gradient
    norm and each world's norm.

    ``world_ids``: of the ``batch`` worlds (keyed and randomized as for the full batch), take
    only these -- the same worlds, one by one, that a large batch flagged, on another machine
    or at another precision."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from armhand_jax import parallel
    from armhand_jax.sim import world_keys
    from armhand_jax.tune.loop import tree_norm

    mesh = _mesh(devices)
    eng = st.engine
    n = eng.n_logs_for(seconds)
    keys = world_keys(0, batch)
    models, axes = st.models(batch, 0)
    if world_ids is not None:
        ids = np.asarray(world_ids, dtype=int)
        if ids.min() < 0 or ids.max() >= batch:
            raise ValueError(f"--grad-world-ids must lie in [0, {batch}), got {world_ids}")
        models = jax.tree.map(lambda ax, sub: sub if ax is None else jax.tree.map(
            lambda x: jnp.asarray(x)[ids], sub), axes, models, is_leaf=lambda x: x is None)
        keys = keys[ids]
        batch = len(ids)
    models, keys = parallel.place(parallel.pad_worlds((models, keys), (axes, 0), mesh.size),
                                  (axes, 0), mesh)
    q0 = np.asarray(st.world.qpos0)

    def world_loss(params, model, key):
        carry, log = eng.rollout(params, model, q0, None, key, n_logs=n)
        err = log.object_pos[-1] - log.object_pos[0]
        return jnp.where(carry.diverged, 0.0, jnp.sum(err * err)), carry.diverged

    if per_world:
        fw = parallel.map_worlds(jax.value_and_grad(world_loss, has_aux=True), mesh,
                                 (None, axes, 0))

        def loss(params):
            (per, div), gw = fw(params, models, keys)
            per, div, gw = jax.tree_util.tree_map(lambda x: x[:batch], (per, div, gw))
            g = jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=0), gw)
            bad = sum(jnp.any(~jnp.isfinite(x.reshape(batch, -1)), axis=1).astype(jnp.int32)
                      for x in jax.tree_util.tree_leaves(gw)) > 0
            norm = tree_norm(gw, per_world=True)  # overflow-safe
            return jnp.mean(per), g, bad, div, norm

        g = jax.jit(loss)
    else:
        f = parallel.map_worlds(lambda p, m, k: world_loss(p, m, k)[0], mesh, (None, axes, 0))

        def loss(params):
            return jnp.mean(f(params, models, keys)[:batch])  # real worlds only

        g = jax.jit(jax.value_and_grad(loss))
    dev = jax.devices()[0]
    stats0 = dev.memory_stats() or {}
    t0 = time.perf_counter()
    comp = g.lower(st.params).compile()
    compile_s = time.perf_counter() - t0
    temp = None
    try:
        ma = comp.memory_analysis()
        temp = int(ma.temp_size_in_bytes) if ma is not None else None
    except Exception:  # noqa: BLE001 - not every backend reports it
        temp = None
    out = comp(st.params)
    v, grads = out[0], out[1]
    per_dev = -(-batch // mesh.size)
    jax.block_until_ready(grads)
    finite = bool(all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(grads)))
    t = _median_time(lambda: comp(st.params), repeats)
    stats = dev.memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    base = stats0.get("bytes_in_use", 0)
    row = {"batch": batch, "devices": mesh.size, "seconds": n * eng.ticks_per_log * eng.dt,
           "per_world": per_world, "matmul_precision": str(jax.config.jax_default_matmul_precision),
           "compile_s": compile_s,
           "grad_s": t, "finite": finite, "loss": float(v),
           # device 0's figures (per device under SPMD) over the worlds one device holds
           "peak_bytes_per_world": None if peak is None else (peak - base) / per_dev,
           "temp_bytes_per_world": None if temp is None else temp / per_dev}
    if per_world:
        bad, div = np.asarray(out[2]), np.asarray(out[3])
        norm = np.asarray(out[4], dtype=float)
        ok = np.isfinite(norm)
        row.update(nonfinite_worlds=int(bad.sum()), nonfinite_world_ids=np.flatnonzero(bad)[:16]
                   .tolist(), nonfinite_and_diverged=int((bad & div).sum()),
                   diverged_worlds=int(div.sum()),
                   grad_norm_world_max=float(norm[ok].max()) if ok.any() else None,
                   grad_norm_world_median=float(np.median(norm[ok])) if ok.any() else None)
        if world_ids is not None:
            row.update(world_ids=[int(i) for i in world_ids],
                       grad_norm_per_world=[float(x) for x in norm])
    return row


def bench_iterations(config, iterations, batch, periods, repeats, agree_s, rows=None,
                     on_row=None):
    """Solver-iterations sweep: MJX throughput and MJX-vs-MuJoCo agreement (noise off).

    Each iteration count's row is appended to ``rows`` and ``on_row()`` called after it, so a
    sweep cut short by a time limit keeps the rows it finished."""
    import jax
    import numpy as np

    from armhand_jax.sim import world_keys
    from armhand_jax.sim.validate import compare, run_mujoco

    rows = [] if rows is None else rows
    for it in iterations:
        ov = [f"sim.iterations={it}"]
        st = _setup(config, ov)
        row = {"iterations": it, **bench_mjx(st, batch, periods, repeats)}
        sq = _setup(config, [*ov, "sensors.noise=false"])
        eng = sq.engine
        n = eng.n_logs_for(agree_s)
        key = world_keys(0, 1)[0]
        q0 = np.asarray(sq.world.qpos0)
        roll = jax.jit(functools.partial(eng.rollout, model=sq.plant.model, qpos=q0, qvel=None,
                                         n_logs=n))
        c, log = roll(sq.params, key=key)
        log = jax.tree_util.tree_map(np.asarray, log)
        ref = run_mujoco(eng, sq.params, None, q0, None, key, n)
        dev = compare(log, ref.log)
        row.update(agree_seconds=agree_s, object_pos_dev_m=dev["object_pos_max"],
                   normal_force_rel_dev=dev["normal_force_rel_max"],
                   mjx_diverged=bool(np.asarray(c.diverged)), mujoco_diverged=ref.diverged)
        rows.append(row)
        if on_row is not None:
            on_row()
    return rows


# ----------------------------------------------------------------------------------------------
def _fmt(x, digits=3):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def _table(title, rows, cols):
    print(f"\n{title}")
    print("  " + "  ".join(f"{c:>18}" for c in cols))
    for r in rows:
        print("  " + "  ".join(f"{_fmt(r.get(c)):>18}" for c in cols))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", nargs="+", default=None, help="world configs")
    ap.add_argument("--batch", type=int, nargs="+", default=None)
    ap.add_argument("--periods", type=int, default=None, help="control periods per timed run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, nargs="+", default=None)
    ap.add_argument("--grad-batch", type=int, nargs="+", default=None)
    ap.add_argument("--grad-seconds", type=float, default=1.0)
    ap.add_argument("--agree-seconds", type=float, default=0.5)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--worlds-per-worker", type=int, default=2)
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--grad-per-world", action="store_true",
                    help="per-world gradients: count the worlds whose gradient is not finite")
    ap.add_argument("--grad-world-ids", type=int, nargs="+", default=None,
                    help="with --grad-per-world: of each --grad-batch batch, only these world "
                         "indices (a flagged world alone, e.g. on the CPU or in float64)")
    ap.add_argument("--matmul-precision", default=None,
                    choices=["default", "high", "highest"],
                    help="jax_default_matmul_precision (GPU float32 products use TF32 passes "
                         "unless 'highest')")
    ap.add_argument("--quick", action="store_true", help="CPU smoke run: small everything")
    ap.add_argument("--skip", nargs="*", default=[],
                    choices=["mjx", "physics", "cpu", "grad", "iterations"])
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--devices", nargs="+", default=["all"], metavar="N|all",
                    help="split the mjx and grad batches over the first N devices (default: "
                         "all); several values sweep the device count (scaling)")
    a = ap.parse_args(argv)
    if a.grad_world_ids and not a.grad_per_world:
        ap.error("--grad-world-ids needs --grad-per-world")

    import jax

    from armhand_jax import parallel
    from armhand_jax.errors import ArmhandError

    parallel.initialize_distributed()
    try:
        devs = [parallel.device_mesh(d).size for d in a.devices]
    except ArmhandError as e:
        ap.error(str(e))

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    if a.matmul_precision:
        jax.config.update("jax_default_matmul_precision", a.matmul_precision)
    q = a.quick
    configs = a.config or (DEFAULT_CONFIGS[:1] if q else DEFAULT_CONFIGS)
    batches = a.batch or ([1, 4] if q else [1, 64, 1024, 4096, 16384, 65536])
    periods = a.periods or (20 if q else 200)
    iters = a.iterations or ([1, 4] if q else [1, 2, 4, 8])
    gbatch = a.grad_batch or ([2] if q else [256, 1024])
    gsec = 0.05 if q else a.grad_seconds
    agree = 0.1 if q else a.agree_seconds
    workers = min(a.workers, 2) if q else a.workers

    res = run_metadata(n_devices=len(jax.devices()), devices_swept=devs,
                       cpu_count=os.cpu_count(), x64=bool(jax.config.jax_enable_x64),
                       matmul_precision=str(jax.config.jax_default_matmul_precision),
                       worlds={})
    import mujoco

    res["mujoco"] = mujoco.__version__

    def save():  # after every section, so a run cut short keeps what it measured
        if a.json:
            with open(a.json, "w") as f:
                json.dump(res, f, indent=2)

    for config in configs:
        name = os.path.splitext(os.path.basename(config))[0]
        st = _setup(config)
        r = res["worlds"][name] = {"config": config, "nq": st.plant.mj_model.nq,
                                   "control_period_s": st.engine.control_period,
                                   "iterations": int(st.plant.mj_model.opt.iterations)}
        if "mjx" not in a.skip:
            r["mjx"] = [bench_mjx(st, b, periods, a.repeats, d) for d in devs for b in batches]
            _table(f"{name}: closed loop, MJX ({res['device']})", r["mjx"],
                   ["devices", "batch", "compile_s", "run_s", "world_steps_per_s", "diverged"])
            save()
        if "physics" not in a.skip:
            steps = periods * st.engine.substeps
            r["physics"] = [bench_physics(st, b, steps, a.repeats) for b in batches]
            _table(f"{name}: plain physics", r["physics"],
                   ["batch", "compile_s", "mjx_world_steps_per_s", "cpu_steps_per_s"])
            save()
        if "cpu" not in a.skip:
            r["cpu"] = bench_cpu(st, config, (), periods * (5 if not q else 1), workers,
                                 a.worlds_per_worker)
            _table(f"{name}: closed loop, CPU MuJoCo + same controller", [r["cpu"]],
                   ["single_thread_world_steps_per_s", "workers", "pool_world_steps_per_s"])
            save()
        if "grad" not in a.skip:
            r["grad"] = [bench_grad(st, b, gsec, a.repeats, d, a.grad_per_world,
                                    a.grad_world_ids) for d in devs for b in gbatch]
            _table(f"{name}: gradient of a {gsec} s rollout", r["grad"],
                   ["devices", "batch", "compile_s", "grad_s", "finite", "peak_bytes_per_world",
                    "temp_bytes_per_world", "nonfinite_worlds", "diverged_worlds",
                    "grad_norm_world_max"])
            save()
        if "iterations" not in a.skip:
            r["iterations"] = []
            bench_iterations(config, iters, max(batches), periods, a.repeats, agree,
                             rows=r["iterations"], on_row=save)
            _table(f"{name}: solver iterations (batch {max(batches)})", r["iterations"],
                   ["iterations", "world_steps_per_s", "object_pos_dev_m",
                    "normal_force_rel_dev", "mjx_diverged"])
            save()
        if "mjx" in r and "cpu" in r:
            best = max(x["world_steps_per_s"] for x in r["mjx"])
            r["ratio_mjx_best_over_cpu_pool"] = best / r["cpu"].get(
                "pool_world_steps_per_s", r["cpu"]["single_thread_world_steps_per_s"])
            print(f"\n{name}: best MJX / CPU pool = {r['ratio_mjx_best_over_cpu_pool']:.3g}")
        if "physics" in r:
            best = max(x["mjx_world_steps_per_s"] for x in r["physics"])
            cores = workers if workers > 1 else 1
            r["ratio_physics_mjx_best_over_cpu_all_cores"] = best / (
                r["physics"][0]["cpu_steps_per_s"] * cores)
    save()
    if a.json:
        print(f"\nwrote {a.json}")
    return res


if __name__ == "__main__":
    main()
