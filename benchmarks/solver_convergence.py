"""How far the constraint solver's caps leave MuJoCo C and MJX from the converged step.

A closed-loop run of a config in CPU MuJoCo (``armhand simulate --engine mujoco``) is recorded
at every physics step: the state ``mj_step2`` receives, taken after ``mj_step1`` with the
controller's command applied. Every ``--every``-th state is then stepped once more in MuJoCo C
and in MJX with the solver capped at each ``ITERATIONS:LS_ITERATIONS`` pair
(``opt.iterations``, ``opt.ls_iterations``). Each step is compared with MuJoCo C's step at
100:100, the converged one. The score of a step is its largest velocity error, divided by
max(1, the converged step's largest velocity). The table counts the steps whose score is above
``--bound``, with the largest and the median score. ``--states NPZ`` steps recorded states
instead (as ``tests/data/make_ch4_sliding_states.py`` writes them) on the config's model.

    python benchmarks/solver_convergence.py configs/ch4_regrasp.yaml --duration 4 --every 10 \\
        --mujoco 4:8 4:24 8:16 8:24 16:24 --mjx 4:8 8:8 8:24 16:24 --json runs/conv.json
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
import warnings

import numpy as np
from _meta import run_metadata

FIELDS = ("qpos", "qvel", "act", "ctrl", "qfrc_applied", "xfrc_applied", "qacc_warmstart")
REFERENCE = (100, 100)


def _pair(text: str) -> tuple[int, int]:
    try:
        it, ls = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: want ITERATIONS:LS_ITERATIONS, e.g. 8:16") from None
    if it < 1 or ls < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: both counts must be positive")
    return it, ls


def record(config: str, overrides: list[str], duration: float | None):
    """The MuJoCo model and the states of a CPU MuJoCo closed-loop run (dict of (T, ...))."""
    import mujoco

    from armhand_jax.cli import main

    model, recs, step2 = [], [], mujoco.mj_step2

    def recording(m, d):
        if not model:
            model.append(m)
        recs.append({k: getattr(d, k).copy() for k in FIELDS})
        return step2(m, d)

    argv = ["simulate", config, "--engine", "mujoco", "--no-progress"]
    argv += ["--duration", str(duration)] if duration is not None else []
    for o in overrides:
        argv += ["--set", o]
    with tempfile.TemporaryDirectory() as tmp:
        mujoco.mj_step2 = recording
        try:
            rc = main([*argv, "--out", tmp])
        finally:
            mujoco.mj_step2 = step2
    if rc:
        raise SystemExit(rc)
    return model[0], {k: np.stack([r[k] for r in recs]) for k in FIELDS}


def _capped(m, pair):
    mm = copy.copy(m)
    mm.opt.iterations, mm.opt.ls_iterations = pair
    return mm


def _data(m, states, i):
    import mujoco

    d = mujoco.MjData(m)
    for k, v in states.items():
        getattr(d, k)[:] = v[i]
    return d


def mujoco_steps(m, states, pair) -> np.ndarray:
    """qvel after one ``mj_step`` from each state at the caps ``pair``; (T, nv)."""
    import mujoco

    mm = _capped(m, pair)
    out = []
    for i in range(len(states["qpos"])):
        d = _data(mm, states, i)
        mujoco.mj_step(mm, d)
        out.append(d.qvel.copy())
    return np.array(out)


def mjx_steps(m, states, pair) -> np.ndarray:
    """qvel after one ``mjx.step`` (the JAX implementation) from each state; (T, nv)."""
    import jax
    from mujoco import mjx

    mm = _capped(m, pair)
    with warnings.catch_warnings():  # the mesh prism's caps warn; they are never touched
        warnings.filterwarnings("ignore", message=".*coplanar face")
        mx = mjx.put_model(mm, impl="jax")
    step = jax.jit(mjx.step)
    return np.array([np.asarray(step(mx, mjx.put_data(mm, _data(mm, states, i), impl="jax")).qvel)
                     for i in range(len(states["qpos"]))])


def score(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.abs(q - ref).max(axis=1) / np.maximum(1.0, np.abs(ref).max(axis=1))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--duration", type=float, default=None, help="s (default: the config's)")
    ap.add_argument("--every", type=int, default=10, help="keep every k-th recorded state")
    ap.add_argument("--states", default=None, help="an .npz of recorded states instead of a run")
    ap.add_argument("--mujoco", type=_pair, nargs="*", default=[(4, 8), (8, 16)])
    ap.add_argument("--mjx", type=_pair, nargs="*", default=[(4, 8), (8, 16)])
    ap.add_argument("--bound", type=float, default=1e-3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)

    if a.states:
        from armhand_jax import worlds
        from armhand_jax.config import load_config

        cfg = load_config(a.config, a.overrides)
        m = worlds.build(cfg.world, cfg.sim).mj_model
        with np.load(a.states) as f:
            states = {k: f[k] for k in f.files if k in FIELDS}
    else:
        m, states = record(a.config, a.overrides, a.duration)
        states = {k: v[::a.every] for k, v in states.items()}
    n = len(states["qpos"])
    ref = mujoco_steps(m, states, REFERENCE)
    rows = []
    for engine, pairs, fn in (("mujoco", a.mujoco, mujoco_steps), ("mjx", a.mjx, mjx_steps)):
        for pair in pairs:
            e = score(fn(m, states, pair), ref)
            rows.append({"engine": engine, "iterations": pair[0], "ls_iterations": pair[1],
                         "states": n, "above_bound": int((e > a.bound).sum()),
                         "max": float(e.max()), "median": float(np.median(e))})
    print(f"\n{os.path.basename(a.config)}: {n} states, against MuJoCo C at "
          f"{REFERENCE[0]}:{REFERENCE[1]}; model at {m.opt.iterations}:{m.opt.ls_iterations}")
    print(f"{'engine':>8} {'iterations':>10} {'ls_iter':>8} {'> ' + format(a.bound, 'g'):>8} "
          f"{'max':>9} {'median':>9}")
    for r in rows:
        print(f"{r['engine']:>8} {r['iterations']:>10} {r['ls_iterations']:>8} "
              f"{r['above_bound']:>8} {r['max']:>9.2e} {r['median']:>9.1e}")
    res = run_metadata(config=a.config, overrides=a.overrides, duration=a.duration,
                       every=a.every, states_file=a.states, bound=a.bound,
                       reference=list(REFERENCE), rows=rows)
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
        print(f"wrote {a.json}")
    return res


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
