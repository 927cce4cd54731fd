"""Write ``ch4_sliding_states.npz``: 100 CPU MuJoCo states of the chapter 4 regrasp world with
its pads sliding under tuned gains, for ``tests/test_worlds.py``'s line-search checks.

The gains are the best of the 1024-world preconditioned run of 2026-12-25
(``benchmarks/results/tuning_ch4_preconditioned_h200_2026-12-25.json``); the states are those
``armhand validate --engine mujoco`` passes to ``mj_step2`` over the 0.1 s of one held-out world
(seed 1000), at 8 solver and 8 line-search iterations, each taken after ``mj_step1`` with the
controller's command applied. Run from the repository root:

    python tests/data/make_ch4_sliding_states.py
"""

import json
import os
import sys
import tempfile

import mujoco
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RAW = os.path.join("benchmarks", "results", "tuning_ch4_preconditioned_h200_2026-12-25.json")
FIELDS = ("qpos", "qvel", "ctrl", "qfrc_applied", "qacc_warmstart")
OVERRIDES = ["tune.worlds=1024", "tune.duration=0.1", "tune.start_scale=0.2",
             "tune.world_clip=0.001", "tune.gradient_horizon=0.02", "sim.iterations=8",
             "sim.ls_iterations=8"]


def main() -> int:
    from armhand_jax.tune.cli import validate_main

    with open(RAW) as f:
        params = json.load(f)["preconditioned_run"]["params"]
    recs = []
    step2 = mujoco.mj_step2

    def recording(m, d):
        recs.append({k: getattr(d, k).copy() for k in FIELDS})
        return step2(m, d)

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "params.json")
        with open(path, "w") as f:
            json.dump(params, f)
        mujoco.mj_step2 = recording
        try:
            argv = ["configs/ch4_regrasp.yaml", "--params", path, "--engine", "mujoco",
                    "--worlds", "1", "--duration", "0.1", "--best", "--out", tmp]
            for o in OVERRIDES:
                argv += ["--set", o]
            rc = validate_main(argv)
        finally:
            mujoco.mj_step2 = step2
    if rc:
        return rc
    tuned = recs[-100:]  # validate runs the initial gains first, then the tuned ones
    out = os.path.join(HERE, "ch4_sliding_states.npz")
    np.savez_compressed(out, **{k: np.stack([r[k] for r in tuned]) for k in FIELDS})
    print(f"wrote {out}: {len(tuned)} states")
    return 0


if __name__ == "__main__":
    sys.exit(main())
