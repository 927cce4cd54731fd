"""The quick-start report is built from the tune and validate outputs (the run itself, 8 min
on 2 cores, is ``make run``)."""

import json

import numpy as np
import pytest

from armhand_jax.quickstart import write_report


def _res(loss, force):
    return {"loss_mean": loss, "term_force": force, "normal_force_error_final_N": 1.5,
            "object_position_error_max_m": 0.002, "grasp_cost_final": 0.06, "n_diverged": 0}


def test_report_states_the_loss_history_and_whether_the_tuned_gains_beat_the_start(tmp_path):
    (tmp_path / "tune").mkdir()
    (tmp_path / "validate").mkdir()
    hist = [{"loss": 4718.0, "wall_time_s": 540.0, "nonfinite_grad_worlds": 1.0, "diverged": 0},
            {"loss": 1e6, "wall_time_s": 0.7, "nonfinite_grad_worlds": 0.0, "diverged": 2,
             "rejected": 1},
            {"loss": 56.5, "wall_time_s": 0.7, "nonfinite_grad_worlds": 0.0, "diverged": 0,
             "rejected": 0}]
    json.dump({"history": hist, "n_worlds": 2, "duration_s": 0.05, "device": "cpu",
               "time_per_iteration_s": 0.7}, open(tmp_path / "tune" / "tune.json", "w"))
    json.dump({"worlds": 2, "seed": 1000, "duration_s": 0.05,
               "engines": {"mujoco": {"initial": _res(4980.0, 4900.0),
                                      "tuned": _res(532.3, 500.0),
                                      "tuned_beats_initial": True}}},
              open(tmp_path / "validate" / "validate.json", "w"))
    text = write_report(str(tmp_path), {"tune.worlds": 2}, 700.0)
    assert (tmp_path / "report.md").read_text() == text
    assert "loss 4718 -> 56.5" in text and "non-finite gradient: 1" in text
    assert "diverged: 2; steps rejected and retaken shorter (tune.backtrack): 1." in text
    assert "| mujoco / initial | 4980 |" in text and "| mujoco / tuned | 532.3 |" in text
    assert "mujoco: the tuned gains beat the start." in text


@pytest.mark.slow  # the README's main job, shortened to 2 iterations: ~8 min on 2 cores
def test_quickstart_runs_end_to_end_and_writes_its_report(tmp_path):
    from armhand_jax.quickstart import main

    out = tmp_path / "qs"
    assert main(["--out", str(out), "--no-progress", "--set", "tune.iterations=2"]) == 0
    tj = json.load(open(out / "tune" / "tune.json"))
    assert len(tj["history"]) == 2
    assert all(np.isfinite(h["loss"]) and h["nonfinite_grad_entries"] == 0
               for h in tj["history"])
    vj = json.load(open(out / "validate" / "validate.json"))
    assert set(vj["engines"]) == {"mujoco"}
    for label in ("initial", "tuned"):
        assert vj["engines"]["mujoco"][label]["n_diverged"] == 0
    assert "| mujoco / tuned |" in (out / "report.md").read_text()
    assert (out / "tune" / "loss.png").exists() and (out / "validate" / "validate.png").exists()
