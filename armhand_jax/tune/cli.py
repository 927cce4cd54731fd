"""``armhand tune`` and ``armhand validate``.

    armhand tune CONFIG [--worlds N] [--iterations K] [--duration S] [--start-scale F]
                        [--start PARAMS_JSON] [--devices N|all] [--out DIR] [--resume]
                        [--set key=value ...] [--x64] [--no-progress]
    armhand validate CONFIG --params FILE [--worlds N] [--duration S] [--engine both|mjx|mujoco]
                        [--devices N|all] [--out DIR] [--set key=value ...] [--x64]

``tune`` optimises the controller gains named by the config's ``tune`` section (see
:mod:`armhand_jax.tune.task`) by gradient through batched MJX rollouts (adam, clipping,
diverged worlds masked), checkpointing every ``tune.checkpoint_every`` iterations; ``--resume``
continues an interrupted run to the same result; ``--start`` starts from the best params of an
earlier run's ``params.json`` (a horizon curriculum: a start that diverges on the full horizon
is first tuned on a short one). It writes ``params.json`` (initial and tuned
controller params), ``tune.json`` (loss history, gradient norms, diverged counts, wall time)
and ``loss.png``.

``validate`` re-runs the initial and the tuned params of a ``params.json`` on held-out
randomized worlds (seed ``tune.seed + 1000``) in batched MJX and in single-world CPU MuJoCo, and
writes ``validate.json`` with the two side by side and ``validate.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

from armhand_jax.errors import ArmhandError


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="YAML config (configs/*.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set tune.worlds=16 (repeatable)")
    p.add_argument("--worlds", type=int, default=None, help="number of worlds")
    p.add_argument("--duration", type=float, default=None, help="rollout length, s")
    p.add_argument("--out", default=None, help="output folder")
    p.add_argument("--x64", action="store_true", help="float64 throughout")
    p.add_argument("--devices", default="all", metavar="N|all",
                   help="split the MJX worlds over the first N devices (default: all); a world "
                        "count N does not divide is padded with copies of the last world, "
                        "which are run and left out of the loss")


def _load(args):
    from armhand_jax.config import load_config

    over = list(args.overrides)
    if args.worlds is not None:
        over.append(f"tune.worlds={args.worlds}")
        over.append(f"tune.validate_worlds={args.worlds}")
    if args.duration is not None:
        over.append(f"tune.duration={args.duration}")
    if getattr(args, "iterations", None) is not None:
        over.append(f"tune.iterations={args.iterations}")
    if getattr(args, "start_scale", None) is not None:
        over.append(f"tune.start_scale={args.start_scale}")
    return load_config(args.config, over)


def tune_main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="armhand tune", description=__doc__.split("\n\n")[2])
    _common(p)
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--start-scale", type=float, default=None,
                   help="detuned start: every tuned gain times this factor")
    p.add_argument("--start", default=None, metavar="PARAMS_JSON",
                   help="start from the params_best of an earlier run's params.json (same "
                        "controller and tune.params) instead of the configured gains times "
                        "--start-scale")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pkl")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        return _tune(args)
    except ArmhandError as e:
        print(f"armhand tune: error: {e}", file=sys.stderr)
        return 2


def _tune(args) -> int:
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    from armhand_jax import parallel

    parallel.initialize_distributed()  # several hosts: the usual environment (README)
    mesh = parallel.device_mesh(args.devices)
    from armhand_jax.tune import run
    from armhand_jax.tune.task import backtrack_args, build, optimizer_from, params_to_json

    cfg = _load(args)
    out = args.out or os.path.join(str(cfg.output.dir), "tune")
    os.makedirs(out, exist_ok=True)
    t0 = time.perf_counter()
    task = build(cfg)
    s = task.settings
    if args.start is not None:
        from armhand_jax.tune.task import start_from_json

        task = dataclasses.replace(task, start=start_from_json(task, args.start))
    spec = {k: "identity" for k in task.start}
    res = run(task.loss_fn(mesh=mesh), task.start, spec, iterations=int(s["iterations"]),
              seed=int(s["seed"]),
              optimizer=optimizer_from(s),
              out_dir=out, checkpoint_every=int(s["checkpoint_every"]), resume=args.resume,
              progress=not args.no_progress, temperature=task.schedule(),
              smoothing=task.smoothing_schedule(),
              learning_rate_factor=task.learning_rate_factor(),
              gradient_switch=task.gradient_switch(mesh=mesh),
              resample=bool(s["resample"]), **backtrack_args(s))
    wall = time.perf_counter() - t0
    with open(os.path.join(out, "params.json")) as f:
        pj = json.load(f)
    pj.update({"config": os.path.abspath(args.config), "overrides": list(args.overrides),
               "start_from": None if args.start is None else os.path.abspath(args.start),
               "controller": task.setup.controller.name, "tuned": list(task.names),
               "representation": "log gains" + (
                   " (the controller's params are softplus^-1(exp(value)))"
                   if task.representation == "softplus" else " (the controller's own params)"),
               "params": params_to_json(res.params),
               "params_best": None if res.params_best is None else params_to_json(
                   res.params_best),
               "best_iteration": res.best_iteration,
               "params_initial": params_to_json(task.start), "settings": s})
    with open(os.path.join(out, "params.json"), "w") as f:
        json.dump(pj, f, indent=2)
    with open(os.path.join(out, "tune.json")) as f:
        tj = json.load(f)
    hist = tj["history"]
    tj.update({"device": str(jax.devices()[0]), "devices": mesh.size,
               "x64": bool(jax.config.jax_enable_x64),
               "matmul_precision": str(jax.config.jax_default_matmul_precision),
               "n_worlds": int(s["worlds"]),
               "duration_s": float(s["duration"]), "total_wall_time_s": wall,
               "finite_gradient_fraction": float(np.mean(
                   [h["nonfinite_grad_entries"] == 0 for h in hist])) if hist else None,
               # per world: the worlds whose own gradient was not finite (left out of that
               # iteration's mean gradient; armhand_jax.tune.task.TuneTask.loss_fn)
               "finite_world_gradient_fraction": 1.0 - float(np.sum(
                   [h.get("nonfinite_grad_worlds", 0.0) for h in hist])) / (
                   len(hist) * int(s["worlds"])) if hist else None,
               "time_per_iteration_s": float(np.median([h["wall_time_s"] for h in hist[1:]]))
               if len(hist) > 1 else None})
    with open(os.path.join(out, "tune.json"), "w") as f:
        json.dump(tj, f, indent=2)
    if hist:
        print(f"tuned {', '.join(task.names)} over {s['worlds']} worlds x {s['duration']} s: "
              f"loss {hist[0]['loss']:.4g} -> {hist[-1]['loss']:.4g} in {len(hist)} iterations "
              f"({wall:.1f} s"
              + ("" if tj.get("peak_memory_bytes") is None
                 else f", peak device memory {tj['peak_memory_bytes'] / 2**30:.2f} GiB")
              + f"); wrote {out}/params.json, tune.json, loss.png")
    return 0


def validate_main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="armhand validate", description=__doc__.split("\n\n")[3])
    _common(p)
    p.add_argument("--params", required=True, help="params.json written by armhand tune")
    p.add_argument("--engine", choices=("both", "mjx", "mujoco"), default="both")
    p.add_argument("--best", action="store_true",
                   help="validate the params with the lowest training loss (params_best) "
                        "instead of those after the last update")
    args = p.parse_args(argv)
    try:
        return _validate(args)
    except ArmhandError as e:
        print(f"armhand validate: error: {e}", file=sys.stderr)
        return 2


def _metrics(losses, diverged, terms, log, diverged_loss=None) -> dict:
    """Validation metrics of one gain set on one engine. ``loss_mean`` is the batch loss of
    tuning: the mean over the worlds with each diverged one counted at ``diverged_loss``
    (``tune.diverged_loss``; None: left out), so gains that make worlds diverge cannot beat
    gains that don't; ``loss_mean_running`` is the mean over the running worlds."""
    info = log.info
    ok = ~np.asarray(diverged)
    losses = np.asarray(losses, float)
    running = float(np.mean(losses[ok])) if ok.any() else float("nan")
    mean = running if diverged_loss is None else float(
        np.mean(np.where(ok, losses, float(diverged_loss))))
    out = {"loss_mean": mean, "loss_mean_running": running,
           "loss_per_world": losses.tolist(), "n_diverged": int((~ok).sum())}
    for k, v in terms.items():
        out[f"term_{k}"] = float(np.mean(np.asarray(v)[ok])) if ok.any() else float("nan")
    if "object_position_error" in info:
        e = np.linalg.norm(np.asarray(info["object_position_error"]), axis=-1)
        out["object_position_error_max_m"] = float(e.max())
        out["object_position_error_rms_m"] = float(np.sqrt(np.mean(e ** 2)))
    if "normal_force_error" in info or "f_nd" in info:  # f_nd: against the plant's k dl
        e = np.abs(np.asarray(info["normal_force_error"]) if "normal_force_error" in info
                   else np.asarray(info["f_nd"]) - np.asarray(log.normal_force))
        k = max(1, e.shape[1] // 10)
        out["normal_force_error_final_N"] = float(e[:, -k:].mean(axis=1).max())
    if "grasp_cost" in info:
        U = np.asarray(info["grasp_cost"])
        out["grasp_cost_initial"] = float(U[:, 0].mean())
        out["grasp_cost_final"] = float(U[:, -1].mean())
    return out


def _validate(args) -> int:
    import jax
    import jax.numpy as jnp

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    from armhand_jax import parallel

    parallel.initialize_distributed()
    mesh = parallel.device_mesh(args.devices) if args.engine != "mujoco" else None
    from armhand_jax.sim import randomize as rnd
    from armhand_jax.sim.validate import run_mujoco
    from armhand_jax.tune.task import build, params_from_json, per_world_loss

    with open(args.params) as f:
        pj = json.load(f)
    cfg = _load(args)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.params)), "validate")
    os.makedirs(out, exist_ok=True)
    task = build(cfg)
    s = task.settings
    W, seed = int(s["validate_worlds"]), int(s["seed"]) + 1000
    key = jax.random.PRNGKey(seed)
    keys = jax.random.split(key, W)
    if args.best and pj.get("params_best") is None:
        raise ArmhandError(f"{args.params}: no params_best (no finite training loss)")
    sets = {"initial": params_from_json(pj["params_initial"]),
            "tuned": params_from_json(pj["params_best"] if args.best else pj["params"])}
    unknown = [k for k in sets["tuned"] if k not in task.names]
    if unknown:
        raise ArmhandError(f"{args.params} tunes {unknown}, which the config's tune.params "
                           f"does not name ({list(task.names)})")
    report = {"config": os.path.abspath(args.config), "params": os.path.abspath(args.params),
              "worlds": W, "seed": seed, "duration_s": float(s["duration"]), "engines": {}}
    if args.engine in ("both", "mjx"):
        run = jax.jit(task.rollout_fn(W, seed, mesh=mesh))
        res = {}
        for label, sub in sets.items():
            losses, div, terms, log = run(task.full_params(sub), key)
            res[label] = _metrics(losses, div, terms, parallel.to_host(log), s["diverged_loss"])
        report["engines"]["mjx"] = res
        report["mjx_devices"] = mesh.size
    if args.engine in ("both", "mujoco"):
        st = task.setup
        models, axes = st.models(W, seed)
        n_logs = task.n_logs()
        q0, qv0 = np.asarray(st.world.qpos0), np.asarray(st.world.qvel0)
        res = {}
        for label, sub in sets.items():
            params = task.full_params(sub)
            logs, divs = [], []
            for w in range(W):
                mj = st.plant.mj_model if axes is None else rnd.to_mujoco(
                    st.plant.mj_model, models, axes, w)
                r = run_mujoco(task.engine, params, mj, q0, qv0, keys[w], n_logs)
                logs.append(r.log)
                divs.append(r.diverged)
            log = jax.tree.map(lambda *x: np.stack(x), *logs)
            lw = [per_world_loss(jax.tree.map(lambda x, i=i: jnp.asarray(x[i]), log),
                                 s["loss"]) for i in range(W)]
            losses = np.array([float(x[0]) for x in lw])
            terms = {k: np.array([float(x[1][k]) for x in lw]) for k in lw[0][1]}
            res[label] = _metrics(losses, np.array(divs), terms, log, s["diverged_loss"])
        report["engines"]["mujoco"] = res
    for res in report["engines"].values():
        res["tuned_beats_initial"] = bool(res["tuned"]["loss_mean"] < res["initial"]["loss_mean"])
    with open(os.path.join(out, "validate.json"), "w") as f:
        json.dump(report, f, indent=2)
    _plot(report, os.path.join(out, "validate.png"))
    for eng, res in report["engines"].items():
        print(f"{eng:>7}: loss initial {res['initial']['loss_mean']:.4g}, tuned "
              f"{res['tuned']['loss_mean']:.4g} on {W} held-out worlds "
              f"({'better' if res['tuned_beats_initial'] else 'NOT better'})")
    print(f"wrote {out}/validate.json and validate.png")
    return 0


def _plot(report, path):
    from armhand_jax.plotting import pyplot

    plt = pyplot()

    engines = list(report["engines"])
    fig, ax = plt.subplots(figsize=(5, 3.2))
    x = np.arange(len(engines))
    for j, label in enumerate(("initial", "tuned")):
        vals = [report["engines"][e][label]["loss_mean"] for e in engines]
        ax.bar(x + 0.38 * (j - 0.5), vals, width=0.38, label=f"{label} gains")
    ax.set_xticks(x, engines)
    ax.set_yscale("log")
    ax.set_ylabel("loss on held-out worlds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


main = tune_main

if __name__ == "__main__":
    sys.exit(tune_main())
