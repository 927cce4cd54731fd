"""Gradient tuning of the chapter 3 planner on its plan (armhand_jax.tune.plan): settings and
their errors, the log / logit representation, and a tuning run on a small planner with the case
study's structure whose hard plan (the thesis's switching logic) ends better than it started."""

import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.errors import ConfigError
from armhand_jax.tune.anneal import schedule_from_settings
from armhand_jax.tune.loop import default_optimizer, run
from armhand_jax.tune.plan import (
    PlanTask,
    from_raw,
    plan_tune_settings,
    planner_overrides,
    planner_values,
    to_raw,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_relaxation import TH0, _toy_models, _toy_params  # noqa: E402


def test_settings_errors_name_the_key_and_the_valid_options():
    with pytest.raises(ConfigError, match=r"tune_plan.iteratons: unknown key; valid keys: "
                                          r"'iterations'"):
        plan_tune_settings({"tune_plan": {"iteratons": 3}})
    with pytest.raises(ConfigError, match=r"unknown planner param 'cost_hi'; valid: 'cost_high'"):
        plan_tune_settings({"tune_plan": {"params": ["cost_hi"]}})
    with pytest.raises(ConfigError, match=r"tune_plan.loss.efort: unknown term"):
        plan_tune_settings({"tune_plan": {"loss": {"efort": 1.0}}})
    with pytest.raises(ConfigError, match=r"tune_plan.backtrack: expected a factor in \(0, 1\)"):
        plan_tune_settings({"tune_plan": {"backtrack": 2.0}})
    with pytest.raises(ConfigError, match=r"tune_plan.loss.tasks\[1\]: expected a non-negative"):
        plan_tune_settings({"tune_plan": {"loss": {"tasks": [1.0, -1.0, 1.0]}}})
    s = plan_tune_settings({"tune_plan": {"params": ["mu"], "iterations": 2}})
    assert s["params"] == ["mu"] and s["iterations"] == 2 and s["loss"]["effort"] == 1.0


def test_values_round_trip_and_the_reinsertion_threshold_stays_below_the_removal_one():
    pp = _toy_params({k: jnp.asarray(v) for k, v in TH0.items()})
    vals = planner_values(pp)
    names = ["K_o", "k_t", "k_grad", "cost_high", "cost_low", "mu"]
    back = planner_values(from_raw(to_raw(vals, names), pp))
    for k in names:
        np.testing.assert_allclose(back[k], vals[k], rtol=1e-5)
    half = planner_values(from_raw(to_raw(vals, names, 0.5), pp))
    np.testing.assert_allclose(half["mu"], 0.5 * vals["mu"], rtol=1e-5)
    np.testing.assert_allclose(half["cost_low"] / half["cost_high"],
                               vals["cost_low"] / vals["cost_high"], rtol=1e-5)
    wild = {k: v + 8.0 for k, v in to_raw(vals, names).items()}
    w = planner_values(from_raw(wild, pp))
    assert 0.0 < w["cost_low"] < w["cost_high"]
    # only cost_high tuned: cost_low keeps its ratio
    only = planner_values(from_raw({"cost_high": jnp.log(jnp.asarray(0.04))}, pp))
    np.testing.assert_allclose(only["cost_low"], 0.01, rtol=1e-5)
    assert planner_overrides({"mu": 40.0, "k_t": [1.0, 2.5]}) == [
        "controller.params.planner.mu=40", "controller.params.planner.k_t=[1, 2.5]"]


def test_tuning_the_toy_planner_lowers_its_hard_plan_loss():
    """The 4-coordinate planner of test_relaxation (one removal and one reinsertion of task 1 over
    4 s): 12 adam steps on the relaxed plan, annealed from T = 0.3 to 0.01, lower the hard plan's
    loss (4.1 at the start, every term 1) by more than a third, the constraint term the most;
    the gradient w.r.t. every tuned value is finite and nonzero at the start."""
    _, soft = _toy_models()
    pp = _toy_params({k: jnp.asarray(v) for k, v in TH0.items()})
    s = plan_tune_settings({"tune_plan": {"loss": {"tasks": [1.0, 1.0], "effort": 0.1},
                                          "iterations": 12}})
    names = list(s["params"])
    start = to_raw(planner_values(pp), names)
    task = PlanTask(settings=s, problem=SimpleNamespace(params=pp, q_tilde0=np.zeros(4)),
                    relaxed=soft, names=names, start=start, dt=0.004, steps=1000, rho0=None)
    f = task.loss_fn()
    (l0, aux), g = jax.jit(jax.value_and_grad(f, has_aux=True))(start, None, 0.3)
    for k, v in g.items():
        assert np.all(np.isfinite(np.asarray(v))) and np.all(np.abs(np.asarray(v)) > 1e-6), k
    r = run(f, start, {k: "identity" for k in start}, iterations=12,
            optimizer=default_optimizer(0.1, 1.0), progress=False,
            temperature=schedule_from_settings(s["temperature"], 12), backtrack=0.5)
    e0, e1 = task.evaluate(start), task.evaluate(r.params_best)
    np.testing.assert_allclose(e0["loss"], 4.1, rtol=1e-4)  # 1 + 1 + 1 + 1 + 0.1 effort
    assert e0["stack_switches"] == 2  # the hard plan removes and reinserts task 1
    assert e1["loss"] < 0.67 * e0["loss"], (e0["loss"], e1["loss"])
    assert e1["terms"]["constraint"] < 0.5
    assert 0.0 < e1["values"]["cost_low"] < e1["values"]["cost_high"]


@pytest.mark.slow  # the case-study planner's gradient compiles in about 5 min on 2 cores
def test_tune_plan_on_the_case_study_writes_its_outputs(tmp_path):
    import json

    from armhand_jax.tune.plan import main

    out = tmp_path / "tp"
    assert main(["configs/ch3_dual_arm_box.yaml", "--iterations", "2", "--duration", "0.05",
                 "--set", "tune_plan.validate_duration=0.05", "--no-progress",
                 "--out", str(out)]) == 0
    pj = json.loads((out / "params.json").read_text())
    val = json.loads((out / "validation.json").read_text())
    assert pj["tuned"] == ["K_o", "k_t", "k_grad", "cost_high", "cost_low", "mu"]
    assert any(s.startswith("controller.params.planner.cost_high=") for s in pj["set"])
    np.testing.assert_allclose(val["start"]["loss"], 6.0, rtol=1e-4)  # six terms, 1 each
    assert np.isfinite(val["best"]["loss"]) and val["best"]["loss"] <= val["start"]["loss"]
    assert (out / "terms.png").exists() and (out / "loss.png").exists()
