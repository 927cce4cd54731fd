"""Is the tuning gradient a descent direction? The batch loss along -g/|g| from tuned params.

At the best params of one method of a ``benchmarks/tuning.py`` result (``--from``,
``--method``), each gradient variant (``--variant NAME:KEY=VALUE,...``: config overrides on
top of ``--set`` that change the gradient alone, such as ``tune.gradient_horizon`` or
``tune.world_clip``) gives its batch gradient ``g`` (``TuneTask.loss_fn``, the gradient that
:func:`armhand_jax.tune.run` follows before adam) on the training key of a one-key run,
``fold_in(PRNGKey(seed), 0)``. The loss is then scored at ``p - h g / |g|`` for every step
``h`` of ``--steps`` (in the tuned coordinates, log gains), one ``vmap``ped batch per variant
(:func:`landscape.line_losses`). A variant whose losses fall below the loss at ``p`` for small
``h`` points downhill there; one whose losses all lie above it does not. The cosines between
the variants' gradients are printed too.

    python benchmarks/descent.py configs/ch4_regrasp.yaml --set tune.worlds=8 \\
        --set tune.duration=0.1 --set tune.start_scale=0.2 --set tune.resample=false \\
        --set sim.iterations=8 --from RESULTS.json --method gradient \\
        --variant exact_plain:tune.world_clip=null \\
        --variant damped_vote:tune.gradient_horizon=0.02 --json OUT.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _meta import run_metadata
from landscape import _endpoint, line_losses
from tuning import GRADIENT_ONLY, _gradient_only


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``NAME:KEY=VALUE,KEY=VALUE`` (or ``NAME:`` for none) -> (name, overrides); only keys
    that change the gradient method alone (``tuning.GRADIENT_ONLY``: the loss values are the
    same under any of them), so that the loss along every variant's direction is the same
    function."""
    from armhand_jax.errors import ConfigError

    name, sep, rest = text.partition(":")
    if not sep or not name:
        raise ConfigError(f"--variant {text!r}: expected NAME:KEY=VALUE,... (NAME: for none)")
    over = [o.strip() for o in rest.split(",") if o.strip()]
    for o in over:
        if "=" not in o or not _gradient_only(o):
            raise ConfigError(f"--variant {name}: {o!r} is not a gradient-only override; valid "
                              f"keys: {', '.join(GRADIENT_ONLY)}")
    return name, over


def direction_losses(loss_fn, p, grad, steps, key):
    """``loss_fn(p - h g / |g|, key)`` for each ``h`` of ``steps`` (shape ``(N,)``), ``g`` the
    pytree ``grad`` (its global norm over all leaves), and that norm. A zero gradient gives the
    loss at ``p`` for every step."""
    import jax

    from armhand_jax.tune.loop import tree_norm

    n = float(tree_norm(grad))
    d = jax.tree.map(lambda x: x / (n if n > 0 else 1.0), grad)
    pb = jax.tree.map(lambda x, y: x - y, p, d)  # a = h on the line from p to p - d
    losses, _ = line_losses(loss_fn, p, pb, np.asarray(steps, float), key)
    return losses, n


def cosines(grads: dict) -> dict:
    """The cosine between each pair of the named gradients (pytrees of the same structure)."""
    import jax

    flat = {k: np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(g)])
            for k, g in grads.items()}
    names = list(flat)
    out = {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            den = np.linalg.norm(flat[a]) * np.linalg.norm(flat[b])
            out[f"{a}/{b}"] = float(flat[a] @ flat[b] / den) if den > 0 else float("nan")
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--from", dest="src", required=True, metavar="JSON",
                    help="a results file of benchmarks/tuning.py")
    ap.add_argument("--method", default="gradient", help="whose best params (or 'start')")
    ap.add_argument("--variant", action="append", required=True, metavar="NAME:KEY=VALUE,...",
                    help="a gradient to check (repeatable)")
    ap.add_argument("--steps", type=float, nargs="+", default=[1e-3, 3e-3, 1e-2, 3e-2, 1e-1])
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    variants = dict(parse_variant(v) for v in a.variant)

    import jax

    from armhand_jax.config import load_config
    from armhand_jax.tune.task import build

    with open(a.src) as f:
        src = json.load(f)
    base = build(load_config(a.config, a.overrides))
    p = _endpoint(a.method, src, base, a.src)
    key = jax.random.fold_in(jax.random.PRNGKey(int(base.settings["seed"])), 0)
    value_fn = base.loss_fn()
    res = run_metadata(config=a.config, overrides=a.overrides, source=a.src, method=a.method,
                       worlds=int(base.settings["worlds"]), steps=list(a.steps),
                       loss_at_params=None, variants={})
    grads = {}
    print(f"{'variant':<16}{'|g|':>11}{'h=0':>11}" + "".join(f"{f'h={h:g}':>11}" for h in a.steps)
          + f"{'s':>7}")
    for name, over in variants.items():
        t0 = time.perf_counter()
        task = build(load_config(a.config, a.overrides + over))
        lf = task.loss_fn()
        g = jax.jit(jax.grad(lambda q, lf=lf: lf(q, key)[0]))(p)
        # h = 0, the params themselves, in the same batch program as the steps
        losses, n = direction_losses(value_fn, p, g, [0.0, *a.steps], key)
        l0, losses = float(losses[0]), losses[1:]
        res["loss_at_params"] = l0
        grads[name] = g
        res["variants"][name] = {"overrides": over, "grad_norm": n,
                                 "grad": {k: np.asarray(v).tolist() for k, v in g.items()},
                                 "losses": [float(x) for x in losses],
                                 "downhill": bool(np.min(losses) < l0),
                                 "wall_s": time.perf_counter() - t0}
        print(f"{name:<16}{n:>11.4g}{l0:>11.5g}" + "".join(f"{x:>11.5g}" for x in losses)
              + f"{time.perf_counter() - t0:>7.0f}", flush=True)
        if a.json:
            with open(a.json, "w") as f:
                json.dump(res, f, indent=2)
    res["cosines"] = cosines(grads)
    for k, c in res["cosines"].items():
        print(f"cos({k}) = {c:.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    main()
