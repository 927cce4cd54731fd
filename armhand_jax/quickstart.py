"""The quick-start job: a small chapter 4 gain tuning through MJX, validated in CPU MuJoCo.

On the regrasp world of 4.2 (``configs/ch4_regrasp.yaml``: nominal-model mismatch and sensor
noise on), the ten gains of the object-impedance controller (4.1)-(4.7) start detuned to 0.2
times the config's values and are tuned by adam through the gradient of batched MJX rollouts
(``armhand tune``); the initial and the tuned gains are then re-run on held-out randomized
worlds in single-world CPU MuJoCo (``armhand validate --engine mujoco --best``: the tuned
gains are the evaluated ones with the lowest training loss, ``params_best``). Writes, under
``--out``:

* ``tune/`` -- ``params.json``, ``tune.json`` (loss history, gradient norms, counts of
  diverged worlds and of worlds with a non-finite gradient), ``loss.png``;
* ``validate/`` -- ``validate.json`` (per-engine metrics of both gain sets), ``validate.png``;
* ``report.md`` -- the numbers of both in one table.

The default is sized for a 2-core CPU: 2 worlds, 0.05 s rollouts, 12 iterations at learning
rate 0.5 (log-gain space), with the loop's backtracking: the first step takes both worlds into
divergence, is rejected and retaken at half the length (without backtracking no rate above 0.1
was stable here, and 0.1 ended at half the start's loss); the time goes almost
all into compiling the gradient of the closed loop (about 7.5 minutes cold on 2 cores) and the
controller for MuJoCo. ``--set`` passes config overrides through (``--set tune.worlds=1024`` on
a GPU).

    python -m armhand_jax.quickstart --out runs/quickstart
"""

from __future__ import annotations

import argparse
import json
import os
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_CONFIG = os.path.join(ROOT, "configs", "ch4_regrasp.yaml")
DEFAULT_SETTINGS = {"tune.worlds": 2, "tune.validate_worlds": 2, "tune.duration": 0.05,
                    "tune.iterations": 12, "tune.start_scale": 0.2, "tune.learning_rate": 0.5}


def _row(name, res):
    return (f"| {name} | {res['loss_mean']:.4g} | {res.get('term_force', float('nan')):.4g} | "
            f"{res.get('normal_force_error_final_N', float('nan')):.3g} | "
            f"{1e3 * res.get('object_position_error_max_m', float('nan')):.3g} | "
            f"{res.get('grasp_cost_final', float('nan')):.3g} | {res['n_diverged']} |")


def write_report(out: str, settings: dict, wall_s: float) -> str:
    """``report.md`` from ``out/tune/tune.json`` and ``out/validate/validate.json``."""
    with open(os.path.join(out, "tune", "tune.json")) as f:
        tj = json.load(f)
    with open(os.path.join(out, "validate", "validate.json")) as f:
        vj = json.load(f)
    hist = tj["history"]
    lines = [
        "# Quick start: chapter 4 gain tuning, validated in MuJoCo", "",
        "Settings: " + ", ".join(f"`{k}={v}`" for k, v in settings.items()), "",
        f"Tuning ({tj['n_worlds']} worlds x {tj['duration_s']} s, {tj['device']}): loss "
        f"{hist[0]['loss']:.4g} -> {hist[-1]['loss']:.4g} (best {min(h['loss'] for h in hist):.4g})"
        f" in {len(hist)} iterations; {tj['time_per_iteration_s']:.2f} s per iteration after "
        f"the first ({hist[0]['wall_time_s']:.0f} s, compilation); worlds with a non-finite "
        f"gradient: {int(sum(h.get('nonfinite_grad_worlds', 0) for h in hist))}; diverged: "
        f"{int(sum(h.get('diverged', 0) for h in hist))}; steps rejected and retaken shorter "
        f"(tune.backtrack): {int(sum(h.get('rejected', 0) for h in hist))}.", "",
        f"Held-out validation ({vj['worlds']} worlds, seed {vj['seed']}, {vj['duration_s']} s):",
        "",
        "| engine / gains | loss | force term | normal-force error, final (N) | "
        "object error max (mm) | U final | diverged |",
        "|---|---|---|---|---|---|---|",
    ]
    for eng, res in vj["engines"].items():
        for label in ("initial", "tuned"):
            lines.append(_row(f"{eng} / {label}", res[label]))
    for eng, res in vj["engines"].items():
        lines.append("")
        lines.append(f"{eng}: the tuned gains "
                     f"{'beat' if res['tuned_beats_initial'] else 'do NOT beat'} the start.")
    lines += ["", f"Wall time: {wall_s:.0f} s. Plots: `tune/loss.png`, `validate/validate.png`."]
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write(text)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m armhand_jax.quickstart",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--out", default="runs/quickstart")
    ap.add_argument("--engine", default="mujoco", choices=["mujoco", "both", "mjx"],
                    help="validation engine(s) (default: CPU MuJoCo only)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. --set tune.iterations=30 (repeatable)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from armhand_jax import cli

    settings = dict(DEFAULT_SETTINGS)
    for o in args.overrides:
        k, _, v = o.partition("=")
        settings[k] = v
    sets = [x for k, v in settings.items() for x in ("--set", f"{k}={v}")]
    t0 = time.perf_counter()
    tune_dir = os.path.join(args.out, "tune")
    rc = cli.main(["tune", args.config, "--out", tune_dir, *sets,
                   *(["--no-progress"] if args.no_progress else [])])
    if rc:
        return rc
    # the evaluated gains with the lowest training loss (params_best), not those after the
    # last update, which no rollout has checked
    rc = cli.main(["validate", args.config, "--params", os.path.join(tune_dir, "params.json"),
                   "--best", "--engine", args.engine, "--out",
                   os.path.join(args.out, "validate"), *sets])
    if rc:
        return rc
    print(write_report(args.out, settings, time.perf_counter() - t0))
    print(f"wrote {args.out}/report.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
