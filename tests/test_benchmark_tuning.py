"""The bookkeeping of ``benchmarks/tuning.py``: who reaches whose best, and ``--reuse``."""

import json

import pytest
from bench import load_benchmark

from armhand_jax.errors import ConfigError


@pytest.fixture(scope="module")
def tuning():
    return load_benchmark("tuning")


def test_first_reaching_counts_the_best_so_far(tuning):
    evals, losses = [16, 32, 48, 64], [5.0, 7.0, 3.0, 4.0]
    assert tuning._first_reaching(evals, losses, 5.0) == (16, 0)
    assert tuning._first_reaching(evals, losses, 3.5) == (48, 2)
    assert tuning._first_reaching(evals, losses, 2.9) == (None, None)


def _res(**kw):
    r = {"config": "configs/ch5_arm_hand.yaml", "controller": "wrist_impedance",
         "tuned": ["a", "b"], "worlds": 1, "duration_s": 1.0, "start_scale": 1.0,
         "device_kind": "cpu", "overrides": ["tune.worlds=1", "tune.duration=1.0"],
         "start_heldout_loss": 383.0413, "date": "2026-12-23T21:17:17",
         "methods": {"gradient": {"losses": [3.0, 2.0], "evaluations": [1, 2]},
                     "cma_es": {"losses": [2.5, 1.0], "evaluations": [16, 32]}}}
    r.update(kw)
    return r


def test_reuse_takes_the_named_methods_it_holds(tuning, tmp_path):
    p = tmp_path / "old.json"
    p.write_text(json.dumps(_res()))
    here = _res(overrides=["tune.duration=1.0", "tune.worlds=1"], methods={})  # order free
    got = tuning._reused_methods(str(p), here, ["gradient", "random_search"])
    assert list(got) == ["gradient"]
    assert got["gradient"]["losses"] == [3.0, 2.0]
    assert got["gradient"]["reused_from"] == "old.json"
    assert got["gradient"]["reused_run_date"] == "2026-12-23T21:17:17"


@pytest.mark.parametrize("change, key", [
    ({"worlds": 8}, "worlds"),
    ({"device_kind": "NVIDIA H100 80GB HBM3"}, "device_kind"),
    ({"tuned": ["a"]}, "tuned"),
    ({"overrides": ["tune.worlds=1"]}, "overrides"),
    ({"start_heldout_loss": 384.0}, "held-out loss"),
])
def test_reuse_refuses_another_problem_or_machine(tuning, tmp_path, change, key):
    p = tmp_path / "old.json"
    p.write_text(json.dumps(_res()))
    with pytest.raises(ConfigError, match=key):
        tuning._reused_methods(str(p), _res(methods={}, **change), ["gradient"])


def test_reuse_across_a_gradient_only_override_takes_the_baselines_alone(tuning, tmp_path):
    p = tmp_path / "old.json"
    p.write_text(json.dumps(_res()))
    sm = "tune.smoothing={start: 0.3, end: 0.0, schedule: linear}"
    here = _res(overrides=["tune.worlds=1", "tune.duration=1.0", sm], methods={})
    got = tuning._reused_methods(str(p), here, ["gradient", "cma_es"])
    assert list(got) == ["cma_es"]  # the gradient of the file ran without the smoothing
    assert tuning._gradient_only(sm) and tuning._gradient_only("tune.smoothing.start=0.1")
    assert not tuning._gradient_only("tune.smoothing_x=1")
    assert tuning._gradient_only("tune.gradient_horizon=0.02")
    assert tuning._gradient_only("tune.learning_rate=0.4")
    assert not tuning._gradient_only("tune.learning_rate_x=0.4")
    assert not tuning._gradient_only("tune.worlds=8")
    assert tuning._gradient_only("tune.world_clip=null")
    assert not tuning._gradient_only("tune.resample=false")  # the baselines' key changes
    # any other difference still refuses
    with pytest.raises(ConfigError, match="overrides"):
        tuning._reused_methods(str(p), _res(overrides=["tune.worlds=1", sm], methods={}),
                               ["cma_es"])


def test_reuse_runs_again_a_method_of_another_step_count(tuning, tmp_path, capsys):
    p = tmp_path / "old.json"
    p.write_text(json.dumps(_res()))
    here = _res(methods={})
    # the file's gradient took 2 iterations and its CMA-ES 2 generations
    got = tuning._reused_methods(str(p), here, ["gradient", "cma_es"],
                                 {"gradient": 4, "cma_es": 2})
    assert list(got) == ["cma_es"]
    assert "its gradient took 2 steps, not 4" in capsys.readouterr().out
    got = tuning._reused_methods(str(p), here, ["gradient", "cma_es"],
                                 {"gradient": 2, "cma_es": 3})
    assert list(got) == ["gradient"]
    assert list(tuning._reused_methods(str(p), here, ["gradient", "cma_es"])) == [
        "gradient", "cma_es"]  # no counts: any length


def test_a_smoothed_gradient_step_counts_two_batches(tuning):
    h = [{"loss": 3.0, "wall_time_s": 1.0, "nonfinite_grad_entries": 0}] * 3
    s = {"learning_rate": 0.5, "backtrack": 0.5}
    plain = tuning._gradient_record(h, 8, {**s, "smoothing": None}, 3.0, 0, 3.0, {})
    smooth = tuning._gradient_record(h, 8, {**s, "smoothing": {"start": 0.3}}, 3.0, 0, 3.0, {})
    assert plain["evaluations"] == [8, 16, 24] and smooth["evaluations"] == [16, 32, 48]


def test_lbfgs_method_minimises_a_quadratic_and_counts_line_search_steps(tuning):
    import jax.numpy as jnp
    import numpy as np

    A = jnp.diag(jnp.asarray([1.0, 10.0, 100.0]))

    def loss_fn(p, key):
        e = p["a"] - jnp.asarray([1.0, -2.0, 0.5])
        return e @ A @ e + 0.0 * key[0], {}

    start = {"a": jnp.zeros(3)}
    rec = tuning._lbfgs(loss_fn, start, 0, 20, 4, lambda p: loss_fn(p, jnp.zeros(2))[0])
    assert rec["losses"][0] == float(loss_fn(start, jnp.zeros(2))[0])  # 104.25 at the start
    assert min(rec["losses"]) < 1e-6
    np.testing.assert_allclose(rec["params"]["a"], [1.0, -2.0, 0.5], atol=1e-3)
    ev = np.asarray(rec["evaluations"])
    assert ev[0] == 4 and np.all(np.diff(ev) >= 4) and np.all(np.diff(ev) % 4 == 0)
    assert rec["heldout_loss"] < 1e-6


def test_lbfgs_method_compiles_its_step_once(tuning):
    # the state of opt.init holds weak types that an update's state does not: without care the
    # second iteration compiles the step (a rollout gradient's size in a real problem) again
    import jax.numpy as jnp

    def traces(iterations):
        n = [0]

        def loss_fn(p, key):
            n[0] += 1
            return jnp.sum((p["a"] - 1.0) ** 2 * jnp.arange(1.0, 4.0)), {}

        tuning._lbfgs(loss_fn, {"a": jnp.zeros(3)}, 0, iterations, 1,
                      lambda p: loss_fn(p, None)[0])
        return n[0]

    assert traces(5) == traces(1)
