"""The tuning loss along the straight line between two sets of tuned params.

Where two optimisers stop at different losses (``benchmarks/tuning.py``), the loss on the
segment between their best params tells whether they sit in one valley (the loss falls
monotonically from the worse to the better) or in two separated by a ridge, which no local
descent from the worse one crosses. The params are interpolated in the tuned representation
(log gains: a geometric interpolation of the gains), ``p(a) = (1 - a) p_A + a p_B``, for ``a``
from ``-margin`` to ``1 + margin``, and every point is scored with the loss of the comparison:
the held-out key of ``benchmarks/tuning.py`` (its ``heldout_key``), the same worlds. The
points are one batch (``vmap`` over ``a``), so one compilation scores them all.

    python benchmarks/landscape.py configs/ch3_dual_arm_box.yaml --set tune.duration=0.1 \\
        --from benchmarks/results/tuning_ch3_cpu_2026-12-23.json --a lbfgs --b cma_es \\
        --points 29 --json runs/landscape.json --plot runs/landscape.png

``--a``/``--b`` name a method of the ``--from`` file or ``start`` (the task's start).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from _meta import run_metadata
from tuning import heldout_key


def _endpoint(name, res, task, path):
    from armhand_jax.errors import ConfigError
    from armhand_jax.tune.task import params_from_json

    if name == "start":
        return task.start
    if name not in res.get("methods", {}):
        valid = ", ".join(["start", *res.get("methods", {})])
        raise ConfigError(f"--from {path}: no method {name!r} there; valid: {valid}")
    p = params_from_json(res["methods"][name]["params"])
    if set(p) != set(task.start):
        raise ConfigError(f"--from {path}: {name}'s params {sorted(p)} are not the tuned "
                          f"params {sorted(task.start)} of this config")
    return p


def line_losses(loss_fn, pa, pb, alphas, key):
    """``loss_fn((1 - a) pa + a pb, key)`` for every ``a`` of ``alphas`` (shape ``(N,)``), as
    one jitted batch; the ends are arguments, so one compilation serves any pair of the same
    structure. Returns the losses ``(N,)`` and the scalar entries of the aux dict, each
    ``(N,)``."""
    import jax
    import jax.numpy as jnp

    def at(alpha, pa, pb):
        p = jax.tree.map(lambda x, y: (1.0 - alpha) * x + alpha * y, pa, pb)
        loss, aux = loss_fn(p, key)
        return loss, {k: v for k, v in aux.items() if jnp.ndim(v) == 0}

    losses, aux = jax.jit(jax.vmap(at, in_axes=(0, None, None)))(
        jnp.asarray(alphas, jnp.result_type(float)), pa, pb)
    return np.asarray(losses, float), {k: np.asarray(v, float) for k, v in aux.items()}


def plot(results, path):
    """One figure of the loss along the line of each of ``results`` (this script's JSON
    records), on a log axis where every loss is positive; the ends at a = 0 and 1 marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    # overrides that not every line shares (e.g. sim.iterations) go into the labels
    common = set.intersection(*(set(r.get("overrides", [])) for r in results))
    for r in results:
        al, lo = np.asarray(r["alphas"]), np.asarray(r["losses"])
        own = [o for o in r.get("overrides", []) if o not in common]
        line, = ax.plot(al, lo, "o-", ms=3, label=f"{r['a']} (a = 0) to {r['b']} (a = 1)"
                        + (f", {', '.join(own)}" if own else ""))
        for x in (0.0, 1.0):
            i = int(np.argmin(np.abs(al - x)))
            ax.plot([al[i]], [lo[i]], "s", ms=6, color=line.get_color())
    if all("range" in r for r in results):  # a zoom: the ends outside it are not drawn
        lo = min(r["range"][0] for r in results)
        hi = max(r["range"][1] for r in results)
        ax.set_xlim(lo - 0.02 * (hi - lo), hi + 0.02 * (hi - lo))
    if all(np.min(r["losses"]) > 0 for r in results):
        ax.set_yscale("log")
    for x in (0.0, 1.0):
        ax.axvline(x, color="0.7", lw=0.8, zorder=0)
    r0 = results[0]
    ax.set_xlabel("a: params (1 - a) p_A + a p_B, in the tuned representation (log gains)")
    ax.set_ylabel("loss, held-out key")
    ax.set_title(f"{os.path.basename(r0['config'])}: {r0['worlds']} world(s) x "
                 f"{r0['duration_s']} s, {r0['device_kind']}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", help="YAML config (not with --replot)")
    ap.add_argument("--replot", nargs="+", default=None, metavar="JSON",
                    help="draw earlier results of this script (or files of them under "
                         "'segments') into one --plot, no rollout")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--from", dest="src", default=None, metavar="JSON",
                    help="a results file of benchmarks/tuning.py")
    ap.add_argument("--a", default="start", help="method at a = 0 (or 'start')")
    ap.add_argument("--b", default="cma_es", help="method at a = 1 (or 'start')")
    ap.add_argument("--points", type=int, default=29)
    ap.add_argument("--margin", type=float, default=0.2,
                    help="how far past either end the line goes, in units of the segment")
    ap.add_argument("--range", nargs=2, type=float, default=None, metavar=("LO", "HI"),
                    help="the a of the points, instead of -margin to 1 + margin (to zoom in "
                         "on one end)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--plot", default=None, metavar="PNG")
    a = ap.parse_args(argv)
    if a.replot:
        if not a.plot:
            ap.error("--replot needs --plot")
        rs = []
        for path in a.replot:
            with open(path) as f:
                r = json.load(f)
            rs.extend(r.get("segments", [r]))  # a file of several segments, or one
        plot(rs, a.plot)
        return {"replot": a.replot}
    if a.config is None or a.src is None:
        ap.error("a config and --from are required (or --replot)")
    if a.points < 2:
        ap.error("--points must be at least 2")

    from armhand_jax.config import load_config
    from armhand_jax.errors import ConfigError
    from armhand_jax.tune.task import build

    with open(a.src) as f:
        res_src = json.load(f)
    cfg = load_config(a.config, a.overrides)
    task = build(cfg)
    s = task.settings
    for k, want in (("config", a.config), ("duration_s", float(s["duration"]))):
        if k in res_src and res_src[k] != want:
            raise ConfigError(f"--from {a.src}: {k} is {res_src[k]!r} there and {want!r} "
                              "here; pass the --set overrides of that run")
    if res_src.get("worlds", int(s["worlds"])) != int(s["worlds"]):  # another sample: allowed
        print(f"note: {int(s['worlds'])} worlds here, {res_src['worlds']} in {a.src}")
    pa = _endpoint(a.a, res_src, task, a.src)
    pb = _endpoint(a.b, res_src, task, a.src)
    loss_fn = task.loss_fn()
    key = heldout_key(int(s["seed"]))
    # the ends themselves always among the points
    a_lo, a_hi = a.range if a.range else (-a.margin, 1.0 + a.margin)
    alphas = np.union1d(np.round(np.linspace(a_lo, a_hi, a.points), 12), [0.0, 1.0])

    t0 = time.perf_counter()
    losses, aux = line_losses(loss_fn, pa, pb, alphas, key)
    wall = time.perf_counter() - t0
    ends = {a.a: float(losses[alphas == 0.0][0]), a.b: float(losses[alphas == 1.0][0])}
    inner = (alphas >= 0) & (alphas <= 1)
    hi = float(np.max(losses[inner]))
    res = run_metadata(config=a.config, overrides=a.overrides, source=a.src,
                       source_worlds=res_src.get("worlds"), a=a.a, b=a.b, range=[a_lo, a_hi],
                       worlds=int(s["worlds"]), duration_s=float(s["duration"]),
                       alphas=alphas.tolist(), losses=losses.tolist(),
                       aux={k: v.tolist() for k, v in aux.items()},
                       loss_at_a=ends[a.a], loss_at_b=ends[a.b],
                       max_on_segment=hi, ridge_over_a=hi - ends[a.a],
                       monotone_a_to_b=bool(np.all(np.diff(losses[inner]) <= 0)
                                            or np.all(np.diff(losses[inner]) >= 0)),
                       compile_and_eval_s=wall)
    print(f"{task.setup.controller.name}: loss on p(a) = (1-a) {a.a} + a {a.b} "
          f"({int(s['worlds'])} worlds x {s['duration']} s, held-out key; {wall:.1f} s)")
    print(f"{'a':>7}{'loss':>12}")
    for al, lo in zip(alphas, losses, strict=True):
        print(f"{al:>7.3f}{lo:>12.5g}")
    print(f"on [0, 1]: max {hi:.5g}, ends {ends[a.a]:.5g} ({a.a}) and {ends[a.b]:.5g} ({a.b}); "
          f"monotone: {res['monotone_a_to_b']}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)
        print(f"wrote {a.json}")
    if a.plot:
        plot([res], a.plot)
    return res


if __name__ == "__main__":
    main()
