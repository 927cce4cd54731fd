"""The ``armhand`` command line.

    armhand simulate CONFIG [--engine mjx|mujoco] [--worlds N] [--duration S] [--seed K]
                            [--devices N|all] [--out DIR] [--set key=value ...]
    armhand export-xml CONFIG -o FILE [--set key=value ...]

``simulate`` runs the config's world under its controller for N worlds (randomized when the
config's ``randomize.enabled``) and writes ``DIR/metrics.json`` (per-world values and a
``summary``), ``DIR/trajectory.npz`` (``t``, ``object_pos``, ``object_quat``, ``q``, ``qd``,
``normal_force``, ``tau``, ``ctrl``, ``diverged`` and the controller's info as ``info.<key>``;
worlds first) and PNG plots. A config whose ``task.case`` has an evaluator in
:mod:`armhand_jax.cases` gets that case study's metrics and figures too.

On MJX the worlds are split over ``--devices`` (default: all) with
:mod:`armhand_jax.parallel`; a world count the device count does not divide is padded with
copies of the last world, run and dropped, so the outputs do not depend on the device count.

``export-xml`` writes the world's MJCF (with its grasp keyframe) for MuJoCo's viewer.

Subcommands live in a registry: :func:`register_command` adds one in code, and
``EXTERNAL_COMMANDS`` maps names to ``module:function`` entry points that take the remaining
arguments (``tune``, ``validate``, ``demo`` join this way once their modules exist).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from armhand_jax.errors import ArmhandError

# XLA options trading run speed for compile time (``--fast-compile``)
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}

# name -> (help, add_arguments(parser), run(args) -> int)
_COMMANDS: dict[str, tuple[str, Callable, Callable]] = {}
# name -> "module:function" taking argv (a list of str); shown when the module is importable
EXTERNAL_COMMANDS: dict[str, str] = {
    "demo": "armhand_jax.demo:main",
    "tune": "armhand_jax.tune.cli:main",
    "validate": "armhand_jax.tune.cli:validate_main",
    "tune-plan": "armhand_jax.tune.plan:main",
}


def register_command(name: str, help: str, add_arguments: Callable, run: Callable) -> None:
    """Add subcommand ``name``: ``add_arguments(parser)`` declares its options, ``run(args)``
    executes it and returns the exit status."""
    _COMMANDS[name] = (help, add_arguments, run)


def _external_available(target: str) -> bool:
    mod = target.split(":")[0]
    try:
        return importlib.util.find_spec(mod) is not None
    except (ImportError, ValueError):
        return False


# ----------------------------------------------------------------------------------------------
# simulate
# ----------------------------------------------------------------------------------------------
def _add_simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="YAML config (see configs/)")
    p.add_argument("--engine", choices=("mjx", "mujoco"), default="mjx",
                   help="MJX (batched, JAX) or CPU MuJoCo (one world at a time)")
    p.add_argument("--worlds", type=int, default=1, help="number of worlds (default 1)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds (default: the config's sim.duration)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: sim.seed)")
    p.add_argument("--out", default=None, help="output directory (default: output.dir)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="config override, e.g. sensors.noise=false")
    p.add_argument("--chunk", type=int, default=None,
                   help="log records per compiled chunk (progress granularity, default 50)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--fast-compile", action="store_true",
                   help="XLA backend optimisation off: about half the compile time, slower "
                        "steps (for short CPU runs)")
    p.add_argument("--devices", default="all", metavar="N|all",
                   help="MJX: split the worlds over the first N devices (default: all); a "
                        "world count that N does not divide is padded with copies of the last "
                        "world, which are run and dropped")


def _load(args) -> Any:
    from armhand_jax.config import load_config

    return load_config(args.config, args.overrides)


def _world_metrics(log: dict, w: int, n_fingers: int) -> dict:
    p = log["object_pos"][w]
    p0 = p[0]
    drift = np.linalg.norm(p - p0, axis=-1)
    qa = log["object_quat"][w]
    ang = 2 * np.arccos(np.clip(np.abs(np.sum(qa * qa[0], axis=-1)), 0.0, 1.0))
    fn = log["normal_force"][w]
    div = log["diverged"][w]
    out = {
        "diverged": bool(div.any()),
        "diverged_at": float(log["t"][int(np.argmax(div))]) if div.any() else None,
        "object_drift_max_m": float(drift.max()),
        "object_drift_final_m": float(drift[-1]),
        "object_rotation_max_rad": float(ang.max()),
        "normal_force_mean_N": [float(v) for v in fn.mean(axis=0)] if n_fingers else [],
        "normal_force_min_N": [float(v) for v in fn.min(axis=0)] if n_fingers else [],
        "normal_force_final_N": [float(v) for v in fn[-1]] if n_fingers else [],
        "contact_lost": bool((fn <= 0).any()) if n_fingers else False,
    }
    return out


def _summary(per_world: list[dict]) -> dict:
    def stat(key):
        v = np.array([w[key] for w in per_world], dtype=float)
        return {"mean": float(v.mean()), "max": float(v.max()), "min": float(v.min())}
    return {
        "n_worlds": len(per_world),
        "n_diverged": int(sum(w["diverged"] for w in per_world)),
        "n_contact_lost": int(sum(w["contact_lost"] for w in per_world)),
        "object_drift_max_m": stat("object_drift_max_m"),
        "object_drift_final_m": stat("object_drift_final_m"),
        "object_rotation_max_rad": stat("object_rotation_max_rad"),
    }


def _plots(out: str, log: dict, world) -> list[str]:
    from armhand_jax.plotting import pyplot

    plt = pyplot()

    files = []
    t = log["t"]
    W = log["object_pos"].shape[0]
    planar = bool(world.meta.get("plane")) if hasattr(world, "meta") else False
    axes = (0, 2) if planar else (0, 1, 2)
    fig, ax = plt.subplots(len(axes), 1, figsize=(7, 2.2 * len(axes)), sharex=True)
    for a, k in zip(np.atleast_1d(ax), axes, strict=True):
        for w in range(W):
            a.plot(t, 1e3 * (log["object_pos"][w, :, k] - log["object_pos"][w, 0, k]),
                   lw=1.0 if w == 0 else 0.5, alpha=1.0 if w == 0 else 0.4)
        a.set_ylabel(f"object {'xyz'[k]} - start [mm]")
    np.atleast_1d(ax)[-1].set_xlabel("t [s]")
    fig.tight_layout()
    files.append(os.path.join(out, "object_position.png"))
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fn = log["normal_force"]
    if fn.shape[-1]:
        fig, ax = plt.subplots(figsize=(7, 3))
        for i in range(fn.shape[-1]):
            ax.plot(t, fn[0, :, i], label=f"finger {i + 1}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("normal force k dl [N]")
        ax.legend(fontsize=8)
        fig.tight_layout()
        files.append(os.path.join(out, "normal_forces.png"))
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(t, log["q"][0] - log["q"][0, :1], lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("q - q(0) [rad]")
    fig.tight_layout()
    files.append(os.path.join(out, "joints.png"))
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def _progress(total: int, desc: str, disable: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=disable or total <= 1, unit="chunk")


def _log_dict(log, n_records: int) -> dict:
    """Batched log (worlds, records, ...) -> plain arrays cut to ``n_records`` records."""
    out = {k: np.asarray(getattr(log, k))[:, :n_records]
           for k in ("q", "qd", "object_pos", "object_quat", "object_vel", "normal_force", "tau",
                     "ctrl", "diverged")}
    out["t"] = np.asarray(log.t)[0, :n_records]
    for k, v in _flat_info(log.info).items():
        out[f"info.{k}"] = np.asarray(v)[:, :n_records]
    return out


def _flat_info(info, prefix: str = "") -> dict:
    """The controller's (nested) info dict flattened to ``a.b`` keys."""
    out = {}
    for k, v in (info or {}).items():
        if isinstance(v, dict):
            out.update(_flat_info(v, f"{prefix}{k}."))
        elif v is not None:
            out[f"{prefix}{k}"] = v
    return out


def _run_simulate(args) -> int:
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    if args.engine == "mjx":
        from armhand_jax.parallel import initialize_distributed

        initialize_distributed()  # several hosts: JAX_COORDINATOR_ADDRESS etc. (README)
    from armhand_jax.sim import randomize as rnd
    from armhand_jax.sim import world_keys
    from armhand_jax.sim.setup import from_config
    from armhand_jax.sim.validate import run_mujoco

    if args.worlds < 1:
        raise _UsageError(f"--worlds must be >= 1, got {args.worlds}")
    if args.duration is not None and not args.duration > 0:
        raise _UsageError(f"--duration must be positive, got {args.duration}")
    if args.chunk is not None and args.chunk < 1:
        raise _UsageError(f"--chunk must be >= 1, got {args.chunk}")
    cfg = _load(args)
    duration = float(args.duration if args.duration is not None else cfg.sim.duration)
    seed = int(args.seed if args.seed is not None else cfg.sim.seed)
    out = args.out or cfg.output.dir
    os.makedirs(out, exist_ok=True)

    t_setup = time.perf_counter()
    st = from_config(cfg)
    eng = st.engine
    n_rec = eng.n_logs_for(duration)
    W = int(args.worlds)
    keys = world_keys(seed, W)
    models, axes = st.models(W, seed)
    q0 = np.asarray(st.world.qpos0)
    qv0 = np.asarray(st.world.qvel0)
    setup_s = time.perf_counter() - t_setup
    timing: dict[str, Any] = {"setup_s": setup_s}

    if args.engine == "mjx":
        import functools

        from armhand_jax import parallel

        mesh = parallel.device_mesh(args.devices)
        n_dev = mesh.size
        # pad the world batch to a multiple of the device count (copies of the last world)
        params, models_p, keys_p = parallel.place(
            (st.params, *parallel.pad_worlds((models, keys), (axes, 0), n_dev)),
            (None, axes, 0), mesh)
        timing["devices"] = n_dev
        timing["padded_worlds"] = parallel.padded_size(W, n_dev)
        chunk = min(args.chunk or 50, n_rec)
        n_chunks = -(-n_rec // chunk)
        init = jax.jit(parallel.map_worlds(eng.init, mesh, (None, axes, None, None, 0)))
        run = jax.jit(parallel.map_worlds(functools.partial(eng.run, n_logs=chunk), mesh,
                                          (None, axes, 0, None)))
        models = models_p
        t0 = time.perf_counter()
        carry = init(params, models, q0, qv0, keys_p)
        jax.block_until_ready(carry)
        opts = FAST_COMPILE if args.fast_compile else None
        run_c = run.lower(params, models, carry, 0).compile(compiler_options=opts)
        timing["compile_s"] = time.perf_counter() - t0
        logs = []
        t1 = time.perf_counter()
        with _progress(n_chunks, "simulate (mjx)", args.no_progress) as bar:
            for i in range(n_chunks):
                carry, lg = run_c(params, models, carry, i * chunk * eng.ticks_per_log)
                logs.append(jax.tree_util.tree_map(lambda x: x[:W], parallel.to_host(lg)))
                bar.update(1)
        jax.block_until_ready(carry)
        timing["run_s"] = time.perf_counter() - t1
        log = jax.tree_util.tree_map(lambda *x: np.concatenate(x, axis=1), *logs)
        steps = n_chunks * chunk * eng.ticks_per_log * W
    else:
        per = []
        timing["run_s"] = timing["compile_s"] = 0.0
        with _progress(W, "simulate (mujoco)", args.no_progress) as bar:
            for w in range(W):
                mj = (st.plant.mj_model if axes is None
                      else rnd.to_mujoco(st.plant.mj_model, models, axes, w))
                r = run_mujoco(eng, st.params, mj, q0, qv0, keys[w], n_rec)
                per.append(r.log)
                timing["run_s"] += r.wall_s
                timing["compile_s"] += r.compile_s
                bar.update(1)
        log = jax.tree_util.tree_map(lambda *x: np.stack(x), *per)
        steps = n_rec * eng.ticks_per_log * W
    timing["world_steps_per_s"] = steps / max(timing["run_s"], 1e-12)
    traj = _log_dict(log, n_rec)
    # diverged in the logs is the flag at the start of a record; include the final state's
    if args.engine == "mjx":
        traj["diverged"][:, -1] |= parallel.to_host(carry.diverged)[:W]
        if jax.process_index() != 0:  # several hosts: the first one writes the outputs
            return 0
    np.savez_compressed(os.path.join(out, "trajectory.npz"), **traj)

    nf = traj["normal_force"].shape[-1]
    per_world = [_world_metrics(traj, w, nf) for w in range(W)]
    from armhand_jax import cases

    case_eval = cases.evaluator(cfg)
    case_summary = {}
    if case_eval is not None:
        extra = case_eval.evaluate(cfg, traj, st)
        for pw, ex in zip(per_world, extra.get("worlds", [{}] * W), strict=True):
            pw.update(ex)
        case_summary = extra.get("summary", {})
    metrics = {
        "config": os.path.abspath(args.config),
        "overrides": list(args.overrides),
        "engine": args.engine,
        "world": st.world.name,
        "object": st.world.object,
        "controller": st.controller.name,
        "duration_s": float(traj["t"][-1] + eng.ticks_per_log * eng.dt),
        "seed": seed,
        "n_worlds": W,
        "control_period_s": eng.control_period,
        "timestep_s": eng.dt,
        "noise": bool(st.sensors.noise.enabled),
        "randomized": st.randomize is not None,
        "device": str(jax.devices()[0]) if args.engine == "mjx" else "cpu (MuJoCo C)",
        "devices": timing.get("devices", 1),
        "x64": bool(jax.config.jax_enable_x64),
        "timing": timing,
        "worlds": per_world,
        "case": cases.case_of(cfg),
        "summary": {**_summary(per_world), **case_summary},
    }
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2)
    plots = _plots(out, traj, st.world) if bool(cfg.output.plots) else []
    if plots and case_eval is not None and hasattr(case_eval, "plots"):
        plots += case_eval.plots(out, cfg, traj, st)
    s = metrics["summary"]
    print(f"{W} world(s), {metrics['duration_s']:.3f} s on {args.engine}: "
          f"{s['n_diverged']} diverged, object drift max "
          f"{1e3 * s['object_drift_max_m']['max']:.3f} mm; wrote {out}/metrics.json, "
          f"trajectory.npz" + (f" and {len(plots)} plots" if plots else ""))
    return 0


# ----------------------------------------------------------------------------------------------
# export-xml
# ----------------------------------------------------------------------------------------------
def _add_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="YAML config")
    p.add_argument("-o", "--output", required=True, help="MJCF file to write")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="config override")


def _run_export(args) -> int:
    from armhand_jax import worlds

    cfg = _load(args)
    world = worlds.build(cfg.world, cfg.sim)
    d = os.path.dirname(os.path.abspath(args.output))
    os.makedirs(d, exist_ok=True)
    with open(args.output, "w") as f:
        f.write(world.xml)
    print(f"wrote {args.output} ({world.name}, object {world.object}, "
          f"nq={world.mj_model.nq}, keyframe 'grasp')")
    return 0


register_command("simulate", "closed-loop simulation of a config (MJX batch or CPU MuJoCo)",
                 _add_simulate, _run_simulate)
register_command("export-xml", "write the world's MJCF (for MuJoCo's viewer)", _add_export,
                 _run_export)


# ----------------------------------------------------------------------------------------------
class _UsageError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="armhand", description="armhand_jax command line")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for name, (hlp, add, _run) in _COMMANDS.items():
        add(sub.add_parser(name, help=hlp, description=hlp))
    for name, target in EXTERNAL_COMMANDS.items():
        if name not in _COMMANDS and _external_available(target):
            sub.add_parser(name, help=f"see `armhand {name} --help`", add_help=False)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``armhand`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in EXTERNAL_COMMANDS and argv[0] not in _COMMANDS:
        target = EXTERNAL_COMMANDS[argv[0]]
        if not _external_available(target):
            print(f"armhand: command {argv[0]!r} is not available in this installation",
                  file=sys.stderr)
            return 2
        mod, fn = target.split(":")
        res = getattr(importlib.import_module(mod), fn)(argv[1:])
        return res if isinstance(res, int) else 0
    ap = _parser()
    args = ap.parse_args(argv)
    if args.command is None:
        ap.print_help()
        return 2
    _help, _add, run = _COMMANDS[args.command]
    try:
        return int(run(args) or 0)
    except (ArmhandError, _UsageError) as e:
        print(f"armhand {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
