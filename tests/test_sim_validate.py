"""MJX against MuJoCo C on the planar world of 4.2 under pd_hold, noise off: the two engines of
``armhand simulate`` (one MJX compilation for the module)."""

import json
import os

import numpy as np
import pytest

from armhand_jax import cli
from armhand_jax.sim.rollout import Log
from armhand_jax.sim.validate import compare

CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs",
                      "ch4_regrasp.yaml")
SETS = ["--set", "sensors.noise=false", "--set", "output.log_every=25", "--set",
        "output.plots=false", "--set", "controller=pd_hold"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for engine in ("mjx", "mujoco"):
        d = tmp_path_factory.mktemp(engine)
        rc = cli.main(["simulate", CONFIG, "--engine", engine, "--duration", "0.5", "--out",
                       str(d), "--no-progress", "--fast-compile", "--x64", *SETS])
        assert rc == 0
        out[engine] = (d, dict(np.load(d / "trajectory.npz")),
                       json.loads((d / "metrics.json").read_text()))
    return out


def _log(traj, w=0):
    return Log(t=traj["t"], q=traj["q"][w], qd=traj["qd"][w], object_pos=traj["object_pos"][w],
               object_quat=traj["object_quat"][w], object_vel=traj["object_vel"][w],
               normal_force=traj["normal_force"][w], tau=traj["tau"][w], ctrl=traj["ctrl"][w],
               diverged=traj["diverged"][w], info={})


# MJX compile of the planar world: 100 s on 2 cores; the pinch world agreement stays in the
# default suite
@pytest.mark.slow
def test_mjx_and_mujoco_agree_on_the_planar_world_under_pd_hold_over_half_a_second(runs):
    """Object position within 0.5 mm and pad normal forces within 5 % over 0.5 s (records every
    25 ms), the bound of issue 4; both runs hold the ellipse (no divergence, no lost contact)."""
    a, b = runs["mjx"][1], runs["mujoco"][1]
    np.testing.assert_allclose(a["t"], b["t"])
    assert a["t"][-1] >= 0.475
    dev = compare(_log(a), _log(b))
    print("MJX vs MuJoCo C:", dev)
    assert dev["object_pos_max"] < 5e-4, dev
    assert dev["normal_force_rel_max"] < 0.05, dev
    for _, _, m in runs.values():
        assert m["summary"]["n_diverged"] == 0 and m["summary"]["n_contact_lost"] == 0
    assert np.all(b["normal_force"] > 1.0)  # the grasp squeezes in both engines


@pytest.mark.slow  # shares the planar MJX run above
def test_simulate_records_timing_device_and_per_world_metrics(runs):
    for engine, (_d, traj, m) in runs.items():
        assert m["engine"] == engine and m["n_worlds"] == 1 and not m["noise"]
        assert set(m["timing"]) >= {"setup_s", "compile_s", "run_s", "world_steps_per_s"}
        w = m["worlds"][0]
        np.testing.assert_allclose(
            w["object_drift_max_m"],
            np.linalg.norm(traj["object_pos"][0] - traj["object_pos"][0, 0], axis=-1).max())
        assert len(w["normal_force_mean_N"]) == 4
        assert traj["q"].shape == (1, len(traj["t"]), 14)
