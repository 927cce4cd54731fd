"""The tuning loss's gradient against central finite differences, on one device.

For one tuning config (its ``tune`` section: tuned params, loss, randomized worlds with the
mismatch and noise of the config), the gradient that :func:`armhand_jax.tune.run` follows
(``TuneTask.loss_fn``: ``jax.value_and_grad`` through the batched closed-loop MJX rollout) is
compared with central differences of the same loss, one tuned scalar at a time:

    g_fd[i] = (L(p + h e_i) - L(p - h e_i)) / (2 h)

at the config's detuned start, with the same noise key for every evaluation (the loss is then a
deterministic function of the params). The 2P perturbed losses are one ``vmap`` call (one
compilation). Run it in float64 (``--x64``, the default): in float32 the differences of a
contact rollout are rounding noise at any step small enough to be local.

Printed per scalar: autodiff, central difference at each step ``h``, and the relative error
``|g - g_fd| / max(|g|, |g_fd|, floor)`` (``floor`` = 1e-6 of the largest gradient entry).

    python benchmarks/grad_check.py configs/ch4_regrasp.yaml --set tune.worlds=2 \\
        --set tune.duration=0.02 --json /tmp/grad_check.json       # CPU: ~10 min, compilation
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _meta import run_metadata


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--steps", type=float, nargs="+", default=[1e-3, 1e-4, 1e-5],
                    help="finite-difference steps h, in the tuned (log-gain) coordinates")
    ap.add_argument("--no-x64", dest="x64", action="store_false",
                    help="float32 instead of float64")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)

    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    from armhand_jax.config import load_config
    from armhand_jax.tune.task import build

    cfg = load_config(a.config, a.overrides)
    task = build(cfg)
    s = task.settings
    loss_fn = task.loss_fn()
    key = jax.random.PRNGKey(int(s["seed"]))
    p0 = jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(float)), task.start)
    flat0, unravel = ravel_pytree(p0)
    P = int(flat0.size)
    names = []
    for n in sorted(p0):  # ravel_pytree's order: the dict's sorted keys
        size = int(np.size(p0[n]))
        names += [n] if size == 1 else [f"{n}[{j}]" for j in range(size)]

    res = run_metadata(config=a.config, overrides=a.overrides, x64=bool(a.x64),
                       controller=task.setup.controller.name, worlds=int(s["worlds"]),
                       duration_s=float(s["duration"]), start_scale=float(s["start_scale"]),
                       params=names, steps=a.steps)

    def flat_loss(x):
        return loss_fn(unravel(x), key)

    t0 = time.perf_counter()
    (value, aux), g = jax.jit(jax.value_and_grad(flat_loss, has_aux=True))(flat0)
    g = np.asarray(g, float)
    res["gradient_s"] = time.perf_counter() - t0
    res["loss"] = float(value)
    res["aux"] = {k: float(v) for k, v in aux.items()}
    res["autodiff"] = g.tolist()

    batched = jax.jit(jax.vmap(lambda x: flat_loss(x)[0]))
    eye = np.eye(P)
    fd = {}
    t0 = time.perf_counter()
    for h in a.steps:
        xs = jnp.asarray(np.concatenate([flat0[None] + h * eye, flat0[None] - h * eye]),
                         flat0.dtype)
        ls = np.asarray(batched(xs), float)
        fd[h] = (ls[:P] - ls[P:]) / (2 * h)
    res["fd_s"] = time.perf_counter() - t0
    floor = 1e-6 * max(float(np.max(np.abs(g))), 1e-30)
    res["finite_differences"] = {str(h): v.tolist() for h, v in fd.items()}
    rel = {h: np.abs(g - v) / np.maximum(np.maximum(np.abs(g), np.abs(v)), floor)
           for h, v in fd.items()}
    res["relative_error"] = {str(h): r.tolist() for h, r in rel.items()}
    best = np.min(np.stack(list(rel.values())), axis=0)
    res["relative_error_best_step_max"] = float(np.max(best))
    res["cosine"] = {str(h): float(g @ v / max(np.linalg.norm(g) * np.linalg.norm(v), 1e-300))
                     for h, v in fd.items()}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)

    print(f"{res['controller']} on {res['device']} ({'float64' if a.x64 else 'float32'}): "
          f"{res['worlds']} worlds x {res['duration_s']} s, start x{res['start_scale']}; loss "
          f"{res['loss']:.6g}; gradient {res['gradient_s']:.1f} s (with compilation), "
          f"differences {res['fd_s']:.1f} s; diverged {res['aux'].get('diverged', 0):.0f}, "
          f"worlds with a non-finite gradient {res['aux'].get('nonfinite_grad_worlds', 0):.0f}")
    head = "".join(f"{'fd h=' + format(h, 'g'):>14}{'rel':>9}" for h in a.steps)
    print(f"{'param':<28}{'autodiff':>14}{head}")
    for i, n in enumerate(names):
        row = "".join(f"{fd[h][i]:>14.6g}{rel[h][i]:>9.1e}" for h in a.steps)
        print(f"{n:<28}{g[i]:>14.6g}{row}")
    print("cosine(autodiff, fd): " + ", ".join(f"h={h}: {c:.8f}"
                                               for h, c in res["cosine"].items()))
    print(f"largest relative error at each scalar's best step: "
          f"{res['relative_error_best_step_max']:.2e}")
    if a.json:
        print(f"wrote {a.json}")
    return res


if __name__ == "__main__":
    main()
