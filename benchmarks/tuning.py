"""Gradient tuning against gradient-free tuning on the same batched rollouts.

For one tuning config (its ``tune`` section: tuned params, worlds, duration, loss, detuned start),
three optimisers minimise the same loss from the same start on the same device:

* **gradient** -- adam with clipping through the batched MJX rollout
  (:func:`armhand_jax.tune.run`, ``jax.value_and_grad``), with the config's ``tune.backtrack``
  (a rejected step is an evaluation like any other and counts its rollouts);
* **lbfgs** (``--methods``) -- optax's L-BFGS with a zoom line search on the loss of one fixed
  noise key (a line search needs a deterministic loss); each line-search step is a batch
  value-and-gradient and counts its rollouts;
* **cma_es** and **random_search** -- evosax (:func:`armhand_jax.tune.baselines.optimize`), a
  population of candidates per generation, each a batched rollout of the same worlds.

Every optimiser's step ``i`` sees the same noise key (``fold_in(PRNGKey(seed), i)``) and the same
randomized plant worlds. Cost is counted in **world-rollouts** (one closed-loop rollout of one
world: a gradient iteration costs ``worlds`` of them, forward and backward, twice that with
``tune.smoothing``; a generation costs ``population * worlds``) and in wall time. The table
reports, for each pair, the rollouts and time each method needs to reach the best loss the other
reached, and each method's best params re-evaluated on one common held-out key (the per-step
losses are noisy estimates).

    python benchmarks/tuning.py configs/ch4_regrasp.yaml --set tune.worlds=4 --iterations 5 \
        --generations 3 --population 4 --json /tmp/tuning.json          # CPU smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from _meta import run_metadata


def heldout_key(seed: int):
    """The one key every method's best params are re-scored on: ``PRNGKey(seed + 999)``."""
    import jax

    return jax.random.PRNGKey(seed + 999)


def _first_reaching(evals, losses, target):
    """Smallest evaluation count (and its index) whose best-so-far loss is <= target."""
    best = np.minimum.accumulate(np.asarray(losses, float))
    hit = np.nonzero(best <= target)[0]
    return (None, None) if hit.size == 0 else (int(evals[hit[0]]), int(hit[0]))


def _gradient_from_run(run_dir, task, s, W, held) -> dict:
    """The gradient method's record from an ``armhand tune`` run (``--gradient-from``).

    Refuses a run whose settings differ from this task's where they change the loss or the
    start (worlds, duration, start scale, seed, loss weights, tuned params, learning rate)."""
    from armhand_jax.errors import ConfigError
    from armhand_jax.tune.task import TUNE_DEFAULTS, params_from_json, params_to_json

    with open(os.path.join(run_dir, "tune.json")) as f:
        tj = json.load(f)
    with open(os.path.join(run_dir, "params.json")) as f:
        pj = json.load(f)
    rs = pj.get("settings", {})
    for k in ("worlds", "duration", "start_scale", "seed", "loss", "params", "learning_rate",
              "learning_rate_end", "clip", "backtrack", "backtrack_tolerance", "backtrack_diverged",
              "backtrack_growth",
              "world_clip", "diverged_loss", "resample", "smoothing", "gradient_horizon",
              "gradient_horizon_until", "optimizer", "momentum", "precondition"):
        there = rs.get(k, TUNE_DEFAULTS.get(k))  # a key newer than the run: its default
        if k in s and json.dumps(there, sort_keys=True, default=str) != json.dumps(
                s[k], sort_keys=True, default=str):
            raise ConfigError(f"--gradient-from {run_dir}: tune.{k} is {there!r} there and "
                              f"{s[k]!r} here")
    start = params_to_json(task.start)
    if any(not np.allclose(start[k], pj["params_initial"][k]) for k in start):
        raise ConfigError(f"--gradient-from {run_dir}: its start is not this task's start")
    h = tj["history"]
    best = pj.get("params_best") or pj["params"]
    return {"source": os.path.abspath(run_dir), "device": tj.get("device"),
            **_gradient_record(h, W, s, float(np.sum([x["wall_time_s"] for x in h])),
                               pj.get("best_iteration"), float(held(params_from_json(best))),
                               best)}


#: overrides that change the gradient method alone (its optimizer, step control, the per-world
#: clip of its batch mean, smoothing and damping; the loss values the baselines score are the
#: same under any of them): a gradient-free method of a results file whose overrides differ
#: from this run's in these only is still reused (``--reuse``)
GRADIENT_ONLY = ("tune.smoothing", "tune.gradient_horizon", "tune.gradient_horizon_until",
                 "tune.optimizer", "tune.momentum", "tune.precondition", "tune.learning_rate",
                 "tune.learning_rate_end", "tune.clip",
                 "tune.backtrack", "tune.backtrack_tolerance", "tune.backtrack_diverged",
                 "tune.backtrack_growth",
                 "tune.world_clip")


def _gradient_only(override: str) -> bool:
    key = override.split("=", 1)[0].strip()
    return any(key == g or key.startswith(g + ".") for g in GRADIENT_ONLY)


def _reused_methods(path, res, methods, counts=None) -> dict:
    """The records of ``methods`` from an earlier results file of this script (``--reuse``).

    ``counts``: the steps each method is to take here (``{"gradient": iterations, "cma_es":
    generations, ...}``); a record of another length is not reused, so that method runs again
    with this run's count (None, or a method not named: any length).

    Refuses a file of another problem or machine: its config, overrides (as a set), controller,
    tuned params, worlds, duration, start and device kind must be this run's, and its held-out
    loss of the start must equal this run's to a relative 1e-4 (the same problem on the same
    kind of machine, so that rollouts and wall times compare). Overrides of
    :data:`GRADIENT_ONLY` keys are left out of the comparison, and then the file's gradient
    method is not reused."""
    from armhand_jax.errors import ConfigError

    with open(path) as f:
        old = json.load(f)
    for k in ("config", "controller", "tuned", "worlds", "duration_s", "start_scale",
              "device_kind"):
        if old.get(k) != res.get(k):
            raise ConfigError(f"--reuse {path}: {k} is {old.get(k)!r} there and "
                              f"{res.get(k)!r} here")
    o_old, o_new = old.get("overrides", []), res["overrides"]
    if sorted(o for o in o_old if not _gradient_only(o)) != sorted(
            o for o in o_new if not _gradient_only(o)):
        raise ConfigError(f"--reuse {path}: its overrides {o_old} are not this run's {o_new}")
    if sorted(o_old) != sorted(o_new):  # gradient-only settings differ: baselines only
        methods = [m for m in methods if m != "gradient"]
    lo, ln = float(old["start_heldout_loss"]), float(res["start_heldout_loss"])
    if not np.isclose(lo, ln, rtol=1e-4, atol=0.0):
        raise ConfigError(f"--reuse {path}: the start's held-out loss is {lo} there and {ln} "
                          "here")
    out = {}
    for m in methods:
        rec = old.get("methods", {}).get(m)
        want = (counts or {}).get(m)
        if rec is not None and want is not None and len(rec["losses"]) != want:
            print(f"--reuse {path}: its {m} took {len(rec['losses'])} steps, not {want}: "
                  "run again here")
            continue
        if rec is not None:
            out[m] = {**rec, "reused_from": os.path.basename(path),
                      "reused_run_date": old.get("date")}
    return out


def _gradient_record(h, W, s, wall, best_iteration, heldout, params) -> dict:
    """The gradient method's entry of the results from its loop history ``h``; ``params``
    and ``heldout`` are of the best evaluated params, as the baselines report theirs (the last
    update is never evaluated and may have stepped into divergence)."""
    steps = [x["wall_time_s"] for x in h]
    # a smoothed step is a forward batch at the params and a value-and-gradient batch at the
    # perturbed ones: both counted
    per_step = W * (2 if s.get("smoothing") is not None else 1)
    return {
        "losses": [x["loss"] for x in h],
        "evaluations": [per_step * (i + 1) for i in range(len(h))],
        "wall_s": list(np.cumsum(steps)), "total_wall_s": wall,
        "first_step_s (compile)": steps[0] if steps else None,
        "step_s_median": float(np.median(steps[1:])) if len(steps) > 1 else None,
        "nonfinite_grad_iterations": int(sum(x["nonfinite_grad_entries"] > 0 for x in h)),
        "learning_rate": float(s["learning_rate"]), "optimizer": s.get("optimizer", "adam"),
        "momentum": s.get("momentum"), "precondition": s.get("precondition"),
        "learning_rate_end": s.get("learning_rate_end"), "backtrack": s["backtrack"],
        "backtrack_growth": s.get("backtrack_growth"),
        "rejected_steps": int(sum(x.get("rejected", 0) for x in h)),
        "step_scales": [x.get("step_scale", 1.0) for x in h],
        "smoothing": s.get("smoothing"), "gradient_horizon": s.get("gradient_horizon"),
        "gradient_horizon_until": s.get("gradient_horizon_until"),
        "best_iteration": best_iteration, "heldout_loss": heldout, "params": params}


def _lbfgs(loss_fn, start, seed, iterations, W, held, memory=10, linesearch_steps=15):
    """Deterministic quasi-Newton tuning: optax's L-BFGS with its zoom line search (strong
    Wolfe conditions) on the loss of one fixed key, ``fold_in(PRNGKey(seed), 0)`` (the loss
    must be a deterministic function for a line search: common random numbers, as
    ``tune.resample: false``). Every line-search step is a value-and-gradient evaluation of
    the batch (``W`` world-rollouts); the first is the start's. Returns the method's record."""
    import jax
    import optax
    from jax.flatten_util import ravel_pytree

    from armhand_jax.tune.task import params_to_json

    x0, unravel = ravel_pytree(start)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 0)

    def f(x):
        return loss_fn(unravel(x), key)[0]

    opt = optax.lbfgs(memory_size=memory,
                      linesearch=optax.scale_by_zoom_linesearch(linesearch_steps))
    vag = jax.jit(jax.value_and_grad(f))

    @jax.jit
    def step(x, state, value, grad):
        u, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=f)
        x = optax.apply_updates(x, u)
        return (x, state, optax.tree_utils.tree_get(state, "value"),
                optax.tree_utils.tree_get(state, "grad"),
                optax.tree_utils.tree_get(state, "num_linesearch_steps"))

    def strong(tree):
        # no weak types in the step's arguments: the state of opt.init holds weakly typed
        # scalars where the state of an update holds strong ones, and the mismatch would
        # compile the (rollout-gradient-sized) step a second time
        return jax.tree_util.tree_map(lambda a: jax.numpy.array(a, dtype=jax.numpy.result_type(a)),
                                      tree)

    t0 = time.perf_counter()
    v, grad = vag(x0)
    value = float(v)
    walls, losses, evals, xs = [time.perf_counter() - t0], [value], [W], [x0]
    state, x = opt.init(x0), x0
    for _ in range(iterations):
        t0 = time.perf_counter()
        x, state, v, grad, n = step(*strong((x, state, v, grad)))
        value = float(v)
        walls.append(time.perf_counter() - t0)
        losses.append(value)
        evals.append(evals[-1] + W * max(int(n), 1))
        xs.append(x)
        print(f"lbfgs {len(losses) - 1}: loss {value:.6g}, line-search steps {int(n)}",
              flush=True)
        if not np.isfinite(value):
            break
    i_best = int(np.nanargmin(losses))
    best = unravel(xs[i_best])
    return {"losses": losses, "evaluations": evals, "wall_s": list(np.cumsum(walls)),
            "total_wall_s": float(np.sum(walls)), "first_step_s (compile)": walls[0],
            "step_s_median": float(np.median(walls[2:])) if len(walls) > 2 else None,
            "second_step_s (compile)": walls[1] if len(walls) > 1 else None,
            "memory": memory, "linesearch_steps": linesearch_steps, "best_iteration": i_best,
            "heldout_loss": float(held(best)), "params": params_to_json(best)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--iterations", type=int, default=None, help="gradient iterations")
    ap.add_argument("--generations", type=int, default=None, help="CMA-ES / random-search "
                    "generations (default: as many world-rollouts as the gradient run, times 3)")
    ap.add_argument("--population", type=int, default=16)
    ap.add_argument("--sigma0", type=float, default=0.3)
    ap.add_argument("--methods", nargs="+", default=["gradient", "cma_es", "random_search"],
                    choices=["gradient", "lbfgs", "cma_es", "random_search"],
                    help="lbfgs: optax's L-BFGS with a zoom line search on the loss of one "
                         "fixed key, every line-search step counted as a batch of rollouts")
    ap.add_argument("--gradient-from", default=None, metavar="DIR",
                    help="take the gradient method from an `armhand tune` run in DIR (its "
                         "tune.json history and params.json) instead of running it here; the "
                         "run must be of the same config, worlds, duration, start and seed")
    ap.add_argument("--reuse", default=None, metavar="JSON",
                    help="take each method of --methods that this earlier results file holds "
                         "from it instead of running it (same config, overrides, worlds, "
                         "duration, start and device kind), e.g. to add random search to an "
                         "earlier gradient/CMA-ES comparison; overrides of the gradient "
                         "method alone (" + ", ".join(GRADIENT_ONLY) + ") may differ, and "
                         "then the gradient runs here; so does a method whose record there "
                         "has another number of steps than --iterations (gradient) or "
                         "--generations")
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)

    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    from armhand_jax.config import load_config
    from armhand_jax.tune import run
    from armhand_jax.tune.baselines import optimize
    from armhand_jax.tune.task import backtrack_args, build, optimizer_from, params_to_json

    cfg = load_config(a.config, a.overrides)
    task = build(cfg)
    s = task.settings
    W = int(s["worlds"])
    iters = int(a.iterations if a.iterations is not None else s["iterations"])
    gens = a.generations if a.generations is not None else max(1, -(-3 * iters // a.population))
    spec = {k: "identity" for k in task.start}
    loss_fn = task.loss_fn()
    seed = int(s["seed"])
    held = jax.jit(lambda p: loss_fn(p, heldout_key(seed))[0])

    res = run_metadata(config=a.config, overrides=a.overrides,
                       controller=task.setup.controller.name, tuned=list(task.names),
                       worlds=W, duration_s=float(s["duration"]),
                       start_scale=float(s["start_scale"]), population=a.population,
                       methods={})

    def save():
        if a.json:
            with open(a.json, "w") as f:
                json.dump(res, f, indent=2)

    t0 = time.perf_counter()
    l_start = float(held(task.start))
    res["start_heldout_loss"] = l_start
    res["heldout_compile_and_eval_s"] = time.perf_counter() - t0
    if a.reuse:
        counts = {"gradient": iters, "cma_es": gens, "random_search": gens}
        res["methods"].update(_reused_methods(a.reuse, res, a.methods, counts))
        save()

    todo = [m for m in a.methods if m not in res["methods"]]  # not taken from --reuse
    if "gradient" in todo and a.gradient_from:
        res["methods"]["gradient"] = _gradient_from_run(a.gradient_from, task, s, W, held)
        save()
    elif "gradient" in todo:
        t0 = time.perf_counter()
        r = run(loss_fn, task.start, spec, iterations=iters, seed=seed,
                optimizer=optimizer_from(s),
                progress=not a.no_progress, resample=bool(s["resample"]),
                smoothing=task.smoothing_schedule(iters),
                learning_rate_factor=task.learning_rate_factor(iters),
                gradient_switch=task.gradient_switch(), **backtrack_args(s))
        wall = time.perf_counter() - t0
        best = r.params_best if r.params_best is not None else r.params
        res["methods"]["gradient"] = _gradient_record(
            r.history, W, s, wall, r.best_iteration, float(held(best)), params_to_json(best))
        save()
    if "lbfgs" in todo:
        res["methods"]["lbfgs"] = _lbfgs(loss_fn, task.start, seed, iters, W, held)
        save()
    for m in ("cma_es", "random_search"):
        if m not in todo:
            continue
        t0 = time.perf_counter()
        b = optimize(loss_fn, task.start, spec, method=m, generations=gens,
                     population=a.population, sigma0=a.sigma0, seed=seed,
                     progress=not a.no_progress, resample=bool(s["resample"]))
        wall = time.perf_counter() - t0
        steps = [x["wall_time_s"] for x in b.history]
        res["methods"][m] = {
            "losses": [x["generation_best"] for x in b.history],
            "evaluations": [W * x["evaluations"] for x in b.history],
            "wall_s": list(np.cumsum(steps)), "total_wall_s": wall,
            "first_step_s (compile)": steps[0] if steps else None,
            "step_s_median": float(np.median(steps[1:])) if len(steps) > 1 else None,
            "heldout_loss": float(held(b.params)), "params": params_to_json(b.params),
            "population": a.population, "sigma0": a.sigma0}
        save()

    # who reaches whose best, at what cost
    ms = res["methods"]
    rows = []
    for m, r in ms.items():
        rows.append({"method": m, "best_loss": float(np.min(r["losses"])),
                     "heldout_loss": r["heldout_loss"], "world_rollouts": r["evaluations"][-1],
                     "wall_s": r["total_wall_s"], "step_s": r["step_s_median"]})
    cmp = []
    for m, r in ms.items():
        for o, ro in ms.items():
            if m == o:
                continue
            target = float(np.min(ro["losses"]))
            ev, i = _first_reaching(r["evaluations"], r["losses"], target)
            ev_o, i_o = _first_reaching(ro["evaluations"], ro["losses"], target)
            cmp.append({"method": m, "target": f"best of {o}", "target_loss": target,
                        "world_rollouts": ev, "wall_s": None if i is None else r["wall_s"][i],
                        "other_world_rollouts": ev_o,
                        "rollout_ratio": None if ev is None else ev / ev_o})
    res["table"], res["reach"] = rows, cmp
    save()

    print(f"\n{res['controller']} on {res['device']}: {W} worlds x {s['duration']} s, tuned "
          f"{', '.join(task.names)}, start x{s['start_scale']}; held-out loss at the start "
          f"{l_start:.4g}")
    print(f"{'method':<14}{'best loss':>12}{'held-out':>12}{'rollouts':>10}{'wall s':>9}"
          f"{'s/step':>9}")
    for r in rows:
        st = "-" if r["step_s"] is None else f"{r['step_s']:.3f}"
        print(f"{r['method']:<14}{r['best_loss']:>12.4g}{r['heldout_loss']:>12.4g}"
              f"{r['world_rollouts']:>10d}{r['wall_s']:>9.1f}{st:>9}")
    print(f"\n{'method':<14}{'reaches':<22}{'rollouts':>10}{'wall s':>9}{'other':>8}{'ratio':>8}")
    for c in cmp:
        ev = "never" if c["world_rollouts"] is None else str(c["world_rollouts"])
        ws = "-" if c["wall_s"] is None else f"{c['wall_s']:.1f}"
        ra = "-" if c["rollout_ratio"] is None else f"{c['rollout_ratio']:.3g}"
        print(f"{c['method']:<14}{c['target']:<22}{ev:>10}{ws:>9}{c['other_world_rollouts']:>8}"
              f"{ra:>8}")
    if a.json:
        print(f"\nwrote {a.json}")
    return res


if __name__ == "__main__":
    main()
