"""The tune section of a config, the per-world loss and the batch loss with per-world
gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.errors import ConfigError
from armhand_jax.sim.rollout import Log
from armhand_jax.tune.task import TUNE_DEFAULTS, per_world_loss, tune_settings, world_mean_loss


def test_defaults_fill_an_absent_tune_section():
    s = tune_settings({})
    assert s["worlds"] == TUNE_DEFAULTS["worlds"] and s["loss"]["force"]["scale"] == 0.1
    from armhand_jax.tune.task import backtrack_args

    # the fraction of the config is handed to the loop as a count of worlds
    assert backtrack_args({**s, "worlds": 1024})["backtrack_diverged"] == pytest.approx(51.2)
    assert backtrack_args({**s, "backtrack_diverged": None})["backtrack_diverged"] is None
    assert backtrack_args(s)["backtrack"] == 0.5 and backtrack_args(s)["backtrack_tolerance"] == 1.0


@pytest.mark.parametrize(
    "tune, match",
    [
        ({"wrolds": 4}, r"tune.wrolds: unknown key; valid keys: 'worlds'"),
        ({"loss": {"forse": {"weight": 1}}}, r"tune.loss.forse: unknown term.*'force'"),
        ({"loss": {"force": {"wieght": 1}}}, r"tune.loss.force.wieght: unknown key"),
        ({"loss": {"force": {"scale": 0}}}, r"tune.loss.force.scale: expected a positive"),
        ({"iterations": -1}, r"tune.iterations: expected a positive integer"),
        ({"learning_rate": "fast"}, r"tune.learning_rate: expected a positive number"),
        ({"backtrack_diverged": 1.5}, r"tune.backtrack_diverged: expected a fraction"),
        ({"resample": "no"}, r"tune.resample: expected true or false"),
        ({"gradient_horizon": 0}, r"tune.gradient_horizon: expected a positive time"),
        ({"gradient_horizon": "short"}, r"tune.gradient_horizon: expected a positive time"),
    ],
)
def test_malformed_tune_sections_name_the_key(tune, match):
    with pytest.raises(ConfigError, match=match):
        tune_settings({"tune": tune})


def _log(T=5, N=4, n=14):
    t = jnp.arange(T, dtype=jnp.float64)
    info = {
        "object_position_error": jnp.stack([1e-3 * jnp.ones(T), jnp.zeros(T), jnp.zeros(T)], 1),
        "object_orientation_error": 2e-2 * jnp.ones(T),
        "normal_force_error": 0.2 * jnp.ones((T, N)),
        "grasp_cost": jnp.linspace(1.0, 0.25, T),
    }
    z = jnp.zeros
    return Log(t=t, q=z((T, n)), qd=z((T, n)), object_pos=z((T, 3)), object_quat=z((T, 4)),
               object_vel=z((T, 6)), normal_force=z((T, N)), tau=2.0 * jnp.ones((T, n)),
               ctrl=z((T, n)),
               diverged=z(T, bool), info=info)


def test_per_world_loss_terms_are_one_at_their_scale():
    s = tune_settings({})
    loss, terms = per_world_loss(_log(), s["loss"])
    np.testing.assert_allclose(float(terms["position"]), 1.0)
    np.testing.assert_allclose(float(terms["orientation"]), 4.0)
    np.testing.assert_allclose(float(terms["force"]), 4.0)
    np.testing.assert_allclose(float(terms["grasp_cost"]), 0.25)
    np.testing.assert_allclose(float(terms["effort"]), 14 * 4.0)
    np.testing.assert_allclose(float(loss), 1 + 4 + 4 + 0.25 + 1e-3 * 56)


def test_a_zero_weight_removes_its_term():
    s = tune_settings({"tune": {"loss": {"effort": {"weight": 0}, "grasp_cost": {"weight": 0}}}})
    loss, terms = per_world_loss(_log(), s["loss"])
    assert "effort" not in terms and "grasp_cost" not in terms
    np.testing.assert_allclose(float(loss), 9.0)


def test_joint_term_is_off_by_default_and_one_at_its_scale():
    log = _log()
    log = log._replace(info={**log.info, "joint_error": 1e-2 * jnp.ones((5, 1))})
    assert "joint" not in per_world_loss(log, tune_settings({})["loss"])[1]
    s = tune_settings({"tune": {"loss": {"joint": {"weight": 2.0}}}})
    loss, terms = per_world_loss(log, s["loss"])
    np.testing.assert_allclose(float(terms["joint"]), 1.0)
    np.testing.assert_allclose(float(loss), 9.0 + 0.25 + 1e-3 * 56 + 2.0)


def _toy_mapped(data):
    """``f -> run(sub, key, T)``: ``f`` vmapped over the toy 'worlds' ``data``."""
    def mapped(f):
        def run(sub, key, T):
            keys = jax.random.split(key, data.shape[0])
            return jax.vmap(f, in_axes=(None, 0, 0, None))(sub, data, keys, T)
        return run
    return mapped


def _toy_world(sub, x, key, T):
    # sqrt(a x): at x = 0 the value is finite and d/da = x / (2 sqrt(a x)) = 0/0 is not;
    # x > 3.5 'diverges' (NaN loss), as a blown-up world would
    diverged = x > 3.5
    loss = jnp.where(diverged, jnp.nan, jnp.sqrt(sub["a"] * x) + 0.0 * T)
    return loss, (diverged, {"x": x})


def test_world_mean_loss_leaves_out_worlds_with_a_nonfinite_gradient():
    a = 2.0
    data = jnp.array([1.0, 3.0, 0.0, 4.0])  # world 2: NaN gradient; world 3: diverged
    f = world_mean_loss(_toy_world, _toy_mapped(data))
    key, T = jax.random.PRNGKey(0), jnp.asarray(0.0)
    (v, aux), g = jax.value_and_grad(f, has_aux=True)({"a": jnp.asarray(a)}, key, T)
    # value: mean over the worlds that did not diverge (0, 1, 2)
    np.testing.assert_allclose(float(v), (np.sqrt(a) + np.sqrt(3 * a) + 0.0) / 3, rtol=1e-6)
    assert float(aux["diverged"]) == 1 and float(aux["nonfinite_grad_worlds"]) == 1
    np.testing.assert_allclose(float(aux["term_x"]), (1.0 + 3.0 + 0.0) / 3, rtol=1e-6)
    # gradient: mean over worlds 0 and 1 of sqrt(x) / (2 sqrt(a)), finite
    np.testing.assert_allclose(float(g["a"]), (1.0 + np.sqrt(3.0)) / (2 * np.sqrt(a)) / 2,
                               rtol=1e-6)
    # the spread of the per-world gradient norms over the worlds in the mean (0 and 1)
    per_world = np.array([1.0, np.sqrt(3.0)]) / (2 * np.sqrt(a))
    np.testing.assert_allclose(float(aux["grad_norm_world_max"]), per_world.max(), rtol=1e-6)
    np.testing.assert_allclose(float(aux["grad_norm_world_median"]), per_world.mean(),
                               rtol=1e-6)
    assert float(f({"a": jnp.asarray(a)}, key, T)[1]["grad_norm_world_max"]) == 0.0  # no grad
    # the gradient of the plain masked mean is not finite: world 2 poisons it
    from armhand_jax.sim import masked_mean

    def plain(sub):
        losses, (div, _) = _toy_mapped(data)(_toy_world)(sub, key, T)
        return masked_mean(losses, div)

    assert not np.isfinite(float(jax.grad(plain)({"a": jnp.asarray(a)})["a"]))


def test_a_diverged_world_counts_at_the_diverged_loss_and_gives_no_gradient():
    a, D = 2.0, 100.0
    data = jnp.array([1.0, 3.0, 4.0])  # world 2 diverges
    f = world_mean_loss(_toy_world, _toy_mapped(data), diverged_loss=D)
    key, T = jax.random.PRNGKey(0), jnp.asarray(0.0)
    (v, aux), g = jax.value_and_grad(f, has_aux=True)({"a": jnp.asarray(a)}, key, T)
    np.testing.assert_allclose(float(v), (np.sqrt(a) + np.sqrt(3 * a) + D) / 3, rtol=1e-6)
    np.testing.assert_allclose(float(aux["loss_running"]), (np.sqrt(a) + np.sqrt(3 * a)) / 2,
                               rtol=1e-6)
    # the gradient: mean over the two running worlds, finite
    np.testing.assert_allclose(float(g["a"]), (1.0 + np.sqrt(3.0)) / (2 * np.sqrt(a)) / 2,
                               rtol=1e-6)
    # every world diverged: the value is the constant, never the 0 of an empty mean
    f_all = world_mean_loss(_toy_world, _toy_mapped(jnp.array([4.0, 5.0])), diverged_loss=D)
    assert float(f_all({"a": jnp.asarray(a)}, key, T)[0]) == D
    f_old = world_mean_loss(_toy_world, _toy_mapped(jnp.array([4.0, 5.0])))
    assert float(f_old({"a": jnp.asarray(a)}, key, T)[0]) == 0.0


@pytest.mark.parametrize("bad", [-1.0, float("inf"), "big", True])
def test_diverged_loss_must_be_a_finite_non_negative_number_or_null(bad):
    with pytest.raises(ConfigError, match="tune.diverged_loss"):
        tune_settings({"tune": {"diverged_loss": bad}})
    assert tune_settings({"tune": {"diverged_loss": None}})["diverged_loss"] is None
    assert tune_settings({})["diverged_loss"] == 1.0e6


def test_world_clip_caps_each_world_at_a_multiple_of_the_median_gradient_norm():
    def world(sub, x, key, T):  # d/da = a x: world 3 is a hundred times the typical one
        return 0.5 * sub["a"] ** 2 * x + 0.0 * T, (x > 1e3, {"x": x})

    data = jnp.array([1.0, 2.0, 3.0, 100.0, 5e3])  # world 4 diverged: out of the median too
    a, key, T = 2.0, jax.random.PRNGKey(0), jnp.asarray(0.0)
    sub = {"a": jnp.asarray(a)}
    def grad_at(c):
        f = world_mean_loss(world, _toy_mapped(data), 0.0, c)
        return jax.grad(lambda s: f(s, key, T)[0])(sub)["a"]

    grad = {c: grad_at(c) for c in (None, 1.0, 1.5, 1e3)}
    # the mean over the four running worlds of a x, plain: dominated by world 3
    np.testing.assert_allclose(float(grad[None]), a * (1 + 2 + 3 + 100) / 4, rtol=1e-6)
    # median of the running worlds' norms 2.5 a: worlds above it count at c x 2.5 a
    np.testing.assert_allclose(float(grad[1.0]), a * (1 + 2 + 2.5 + 2.5) / 4, rtol=1e-6)
    np.testing.assert_allclose(float(grad[1.5]), a * (1 + 2 + 3 + 3.75) / 4, rtol=1e-6)
    np.testing.assert_allclose(float(grad[1e3]), float(grad[None]), rtol=1e-6)
    # the recorded norms are those before the clip
    (_, aux), _ = jax.value_and_grad(world_mean_loss(world, _toy_mapped(data), 0.0, 1.0),
                                     has_aux=True)(sub, key, T)
    np.testing.assert_allclose(float(aux["grad_norm_world_max"]), 100 * a, rtol=1e-6)
    with pytest.raises(ConfigError, match="tune.world_clip"):
        tune_settings({"tune": {"world_clip": 0.0}})
    assert tune_settings({})["world_clip"] is None


def test_world_mean_loss_gradient_is_the_gradient_of_the_mean_when_all_are_finite():
    data = jnp.array([1.0, 3.0, 0.5, 2.0])
    f = world_mean_loss(_toy_world, _toy_mapped(data))
    key, T = jax.random.PRNGKey(0), jnp.asarray(0.0)
    sub = {"a": jnp.asarray(1.5)}
    (v, aux), g = jax.value_and_grad(f, has_aux=True)(sub, key, T)
    ref_v, ref_g = jax.value_and_grad(lambda s: jnp.mean(jnp.sqrt(s["a"] * data)))(sub)
    np.testing.assert_allclose(float(v), float(ref_v), rtol=1e-6)
    np.testing.assert_allclose(float(g["a"]), float(ref_g["a"]), rtol=1e-6)
    assert float(aux["nonfinite_grad_worlds"]) == 0 and float(aux["diverged"]) == 0
    # without differentiation the primal path gives the same value
    np.testing.assert_allclose(float(f(sub, key, T)[0]), float(ref_v), rtol=1e-6)


def test_nested_controller_params_are_named_by_dotted_paths_and_replaced_in_place():
    from typing import NamedTuple

    from armhand_jax.tune.task import _fields, _get_field, _is_inexact, _replace

    class Gains(NamedTuple):
        K_P: jax.Array
        k_I: jax.Array

    class Params(NamedTuple):
        gains: Gains
        f_d: jax.Array
        planner: dict

    p = Params(gains=Gains(K_P=jnp.ones(3), k_I=jnp.asarray(2.0)), f_d=jnp.zeros(2),
               planner={"K_o": jnp.asarray(450.0), "n_tasks": 3, "mode": None})
    assert _fields(p) == ("gains.K_P", "gains.k_I", "f_d", "planner.K_o", "planner.n_tasks",
                          "planner.mode")
    assert [f for f in _fields(p) if _is_inexact(_get_field(p, f))] == [
        "gains.K_P", "gains.k_I", "f_d", "planner.K_o"]
    q = _replace(p, {"gains.k_I": jnp.asarray(5.0), "planner.K_o": jnp.asarray(1.0),
                     "f_d": jnp.ones(2)})
    assert isinstance(q, Params) and isinstance(q.gains, Gains)
    assert float(q.gains.k_I) == 5.0 and float(q.planner["K_o"]) == 1.0
    np.testing.assert_array_equal(q.gains.K_P, p.gains.K_P)  # untouched fields kept
    assert q.planner["n_tasks"] == 3 and q.planner["mode"] is None
    np.testing.assert_array_equal(q.f_d, np.ones(2))
    # a gradient flows through the replacement into the nested field
    g = jax.grad(lambda v: jnp.sum(_replace(p, {"gains.K_P": v}).gains.K_P ** 2))(jnp.ones(3))
    np.testing.assert_allclose(g, 2 * np.ones(3))


def test_theorem1_term_is_zero_for_gains_inside_the_set_and_pulls_weak_gains_in():
    from armhand_jax.control.parallel_force import ParallelForceGains
    from armhand_jax.tune.task import THEOREM1_DEFAULTS, theorem1_term

    bounds = [{"lambda_m": 0.01, "lambda_M": 0.05, "k_c": 0.1}] * 2
    rows = [(0, 2, 4), (0, 2)]
    s = {**THEOREM1_DEFAULTS, "weight": 2.0}
    pen = theorem1_term(s, bounds, rows, 1000.0)

    def gains(kp, kd, kf=(1.25, 1.25), ki=(10.0, 10.0)):
        lg = lambda v, n: jnp.log(jnp.broadcast_to(jnp.asarray(v, float), (n,)))  # noqa: E731
        return ParallelForceGains(K_P=lg(kp, 6), K_D=lg(kd, 6), k_F=lg(kf, 2), k_I=lg(ki, 2),
                                  arm_kp=lg(1.0, 2), arm_kd=lg(1.0, 2))

    assert float(pen(gains(2e5, 150.0))) == 0.0  # the thesis's finger 3-4 gains (3.2.4)
    weak = gains(10.0, 150.0)
    p = float(pen(weak))
    assert p > 0.0
    np.testing.assert_allclose(float(theorem1_term({**s, "weight": 1.0}, bounds, rows,
                                                   1000.0)(weak)), p / 2, rtol=1e-12)
    g = jax.grad(pen)(weak)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
    assert float(jnp.sum(g.K_P)) < 0  # raising K_P lowers the penalty


@pytest.mark.parametrize(
    "t1, match",
    [
        ({"wieght": 1.0}, r"tune.theorem1.wieght: unknown key; valid keys: 'weight'"),
        ({"Phi": 0.0}, r"tune.theorem1.Phi: expected a positive number"),
        ({"rhos": [1.0, -2.0]}, r"tune.theorem1.rhos: expected a list of positive"),
        (3.0, r"tune.theorem1: expected a mapping"),
    ],
)
def test_malformed_theorem1_sections_name_the_key(t1, match):
    with pytest.raises(ConfigError, match=match):
        tune_settings({"tune": {"theorem1": t1}})


def test_force_term_reads_force_error_and_finger_pose_term_is_one_at_its_scale():
    log = _log()
    info = {k: v for k, v in log.info.items() if k != "normal_force_error"}
    info.update(force_error=0.1 * jnp.ones((5, 4)), finger_pose_error=1e-3 * jnp.ones((5, 4, 1)))
    _, terms = per_world_loss(log._replace(info=info), tune_settings({})["loss"])
    np.testing.assert_allclose(float(terms["force"]), 1.0)
    np.testing.assert_allclose(float(terms["finger_pose"]), 1.0)
    assert tune_settings({"tune": {"theorem1": {"Phi": 0.02}}})["theorem1"]["Phi"] == 0.02


def test_theorem1_term_traces_under_jit():
    from armhand_jax.control.parallel_force import ParallelForceGains
    from armhand_jax.tune.task import THEOREM1_DEFAULTS, theorem1_term

    pen = theorem1_term(THEOREM1_DEFAULTS, [{"lambda_m": 0.01, "lambda_M": 0.05, "k_c": 0.1}],
                        [(0, 2)], 1000.0)
    g = ParallelForceGains(K_P=jnp.log(jnp.full(6, 10.0)), K_D=jnp.log(jnp.full(6, 150.0)),
                           k_F=jnp.log(jnp.full(1, 1.25)), k_I=jnp.log(jnp.full(1, 10.0)),
                           arm_kp=jnp.zeros(1), arm_kd=jnp.zeros(1))
    np.testing.assert_allclose(float(jax.jit(pen)(g)), float(pen(g)), rtol=1e-6)
    assert float(pen(g)) > 0


def test_planner_params_or_a_temperature_make_a_played_back_plan_replan():
    """A played-back plan (plan_dt and duration set) is the plan of the rollout's own params
    where tune.params names planner params or a temperature is set; otherwise the built-in
    plan is kept (no planner work per rollout)."""
    from armhand_jax.tune.task import plays_back_plan, replans

    pb = {"controller": {"name": "parallel_force", "params": {"plan_dt": 1e-3, "duration": 4.0}}}
    assert plays_back_plan(pb)
    assert replans(pb, tune_settings({"tune": {
        "params": ["gains.K_D", "planner.supervisor.cost_high"]}}))
    assert replans(pb, tune_settings({"tune": {"temperature": {"start": 1.0}}}))
    assert not replans(pb, tune_settings({"tune": {"params": ["gains.K_P", "gains.k_I"]}}))
    in_loop = {"controller": {"name": "parallel_force",
                              "params": {"plan_dt": None, "duration": None}}}
    other = {"controller": {"name": "object_impedance", "params": {"plan_dt": 1e-3,
                                                                   "duration": 1.0}}}
    assert not plays_back_plan(in_loop) and not plays_back_plan(other)
    assert not replans(in_loop, tune_settings({"tune": {"params": ["planner.K_o"],
                                                        "temperature": {"start": 1.0}}}))


def test_ch3_config_tunes_the_parallel_law_gains_with_a_theorem1_term():
    import os

    from armhand_jax.config import load_config
    from armhand_jax.tune.task import plays_back_plan, replans

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = load_config(os.path.join(root, "configs", "ch3_dual_arm_box.yaml"))
    s = tune_settings(cfg)
    assert plays_back_plan(cfg)
    assert not replans(cfg, s)  # the configured params are all the law's gains
    assert all(p.startswith("gains.") for p in s["params"]) and s["temperature"] is None
    assert s["theorem1"]["weight"] > 0 and s["loss"]["force"]["weight"] > 0


def test_start_from_json_reads_an_earlier_runs_best_params_and_names_what_differs(tmp_path):
    """`armhand tune --start`: the best params of an earlier run's params.json become the start
    (the last params where the run kept no best); other names or shapes are refused."""
    import json

    from armhand_jax.tune.task import TuneTask, params_to_json, start_from_json

    start = {"K_d": jnp.log(jnp.full(4, 900.0)), "f_o": jnp.log(jnp.asarray(10.0))}
    task = TuneTask(setup=None, settings={}, names=("K_d", "f_o"), params_full=None,
                    start=start)
    best = {k: v - 1.0 for k, v in start.items()}
    last = {k: v + 1.0 for k, v in start.items()}
    f = tmp_path / "params.json"
    f.write_text(json.dumps({"params": params_to_json(last), "params_best": params_to_json(best),
                             "params_initial": params_to_json(start)}))
    got = start_from_json(task, str(f))
    for k in start:
        np.testing.assert_allclose(got[k], best[k], rtol=1e-6)
        assert got[k].shape == start[k].shape
    np.testing.assert_allclose(start_from_json(task, str(f), "params")["f_o"], last["f_o"],
                               rtol=1e-6)
    f.write_text(json.dumps({"params": params_to_json(last), "params_best": None}))
    np.testing.assert_allclose(start_from_json(task, str(f))["K_d"], last["K_d"], rtol=1e-6)

    f.write_text(json.dumps({"params": {"K_d": [1.0] * 4, "K_p": 1.0}}))
    with pytest.raises(ConfigError, match=r"missing: f_o; not tuned here: K_p; tuned here: "
                                          r"K_d, f_o"):
        start_from_json(task, str(f))
    f.write_text(json.dumps({"params": {"K_d": [1.0] * 3, "f_o": 1.0}}))
    with pytest.raises(ConfigError, match=r"K_d has shape \(3,\) there and \(4,\) here"):
        start_from_json(task, str(f))
    f.write_text(json.dumps({"settings": {}}))
    with pytest.raises(ConfigError, match="no 'params' in the file.*its keys: settings"):
        start_from_json(task, str(f))
    with pytest.raises(ConfigError, match="cannot read a params.json"):
        start_from_json(task, str(tmp_path / "absent.json"))


def test_world_gradient_norms_and_world_clip_stay_finite_where_the_squares_overflow():
    def world(sub, x, key, T):  # d/da = a x, about 1e20 in float32: squares overflow
        return 0.5 * sub["a"] ** 2 * x + 0.0 * T, (x < 0, {"x": x})

    data = jnp.asarray([1e20, 2e20, 3e20], jnp.float32)
    sub, key, T = {"a": jnp.asarray(2.0, jnp.float32)}, jax.random.PRNGKey(0), jnp.asarray(0.0)
    (_, aux), g = jax.value_and_grad(world_mean_loss(world, _toy_mapped(data), 0.0, 1e-3),
                                     has_aux=True)(sub, key, T)
    np.testing.assert_allclose(float(aux["grad_norm_world_max"]), 6e20, rtol=1e-6)
    np.testing.assert_allclose(float(aux["grad_norm_world_median"]), 4e20, rtol=1e-6)
    # one vote per world: each capped at 1e-3 x the median norm (4e17), all of them here
    np.testing.assert_allclose(float(g["a"]), 4e17, rtol=1e-5)


def _smoothed_world(sub, x, key, extra):
    """|a - x| with ``sub`` perturbed as :meth:`TuneTask.loss_fn` does under
    ``tune.smoothing``; a perturbed a above 5 'diverges'."""
    from armhand_jax.tune.task import perturb

    T, sigma, step = extra
    sub = perturb(sub, key, sigma, step)
    a = sub["a"]
    return jnp.abs(a - x) + 0.0 * T, (a > 5.0, {"x": x})


def test_smoothed_gradient_is_that_of_the_gaussian_smoothed_loss_and_the_value_is_exact():
    from scipy.special import erf

    W = 20000
    f = world_mean_loss(_smoothed_world, _toy_mapped(jnp.zeros(W)), 1e6, smoothing=True)
    key = jax.random.PRNGKey(3)

    def at(a, sigma, step=0):
        extra = (jnp.asarray(0.0), jnp.asarray(sigma), jnp.asarray(step, jnp.uint32))
        return jax.value_and_grad(f, has_aux=True)({"a": jnp.asarray(a)}, key, extra)

    a, sigma = 0.1, 0.2
    (v, aux), g = at(a, sigma)
    np.testing.assert_allclose(float(v), a, rtol=1e-6)  # the loss of the params themselves
    # d/da E|a + sigma eps| = erf(a / (sigma sqrt 2)) = 0.383, where |a|'s own slope is 1;
    # Monte Carlo standard error about 0.0065
    np.testing.assert_allclose(float(g["a"]), erf(a / (sigma * np.sqrt(2))), atol=0.03)
    assert float(aux["nonfinite_grad_worlds"]) == 0
    # at the kink: finite and near the smoothed slope 0
    (_, _), g0 = at(0.0, sigma)
    assert np.isfinite(float(g0["a"])) and abs(float(g0["a"])) < 0.03
    # sigma 0: the plain gradient, exactly
    assert float(at(a, 0.0)[1]["a"]) == 1.0
    # the step draws new perturbations; the same step the same ones
    assert float(at(a, sigma, 1)[1]["a"]) != float(g["a"])
    assert float(at(a, sigma, 0)[1]["a"]) == float(g["a"])


def test_a_world_diverged_at_its_perturbed_params_gives_no_gradient():
    # a = 4.5, sigma = 1: about 31 % of the perturbed a are over 5 ('diverged'), none unperturbed
    W = 4000
    f = world_mean_loss(_smoothed_world, _toy_mapped(jnp.zeros(W)), 1e6, smoothing=True)
    extra = (jnp.asarray(0.0), jnp.asarray(1.0), jnp.asarray(0, jnp.uint32))
    (v, aux), g = jax.value_and_grad(f, has_aux=True)({"a": jnp.asarray(4.5)},
                                                      jax.random.PRNGKey(0), extra)
    assert float(v) == pytest.approx(4.5) and float(aux["diverged"]) == 0
    assert 0.25 * W < float(aux["nonfinite_grad_worlds"]) < 0.37 * W
    assert float(g["a"]) == pytest.approx(1.0)  # the slope of the worlds kept (all a > 0)


@pytest.mark.parametrize(
    "smoothing, match",
    [({"strat": 0.3}, r"tune.smoothing.strat: unknown key; valid keys: 'start'"),
     ({"start": -1.0}, r"tune.smoothing.start: expected a number >= 0"),
     ({"start": 0.3, "end": 0.0, "schedule": "geometric"}, r"tune.smoothing: a geometric"),
     ({"end": 0.0}, r"tune.smoothing.start: required"),
     (0.3, r"tune.smoothing: expected \{start, end, schedule\}")],
)
def test_malformed_smoothing_sections_name_the_key(smoothing, match):
    with pytest.raises(ConfigError, match=match):
        tune_settings({"tune": {"smoothing": smoothing}})
    assert tune_settings({})["smoothing"] is None


def test_gradient_horizon_sets_the_engine_decay_per_control_period():
    import math

    from armhand_jax.config import load_config
    from armhand_jax.tune.task import build

    cfg = "configs/ch4_regrasp.yaml"
    plain = build(load_config(cfg, ["tune.worlds=2"]))
    task = build(load_config(cfg, ["tune.worlds=2", "tune.gradient_horizon=0.02"]))
    assert plain.engine.cfg.gradient_decay == 1.0
    period = task.engine.control_period
    assert period == pytest.approx(1e-3)
    assert task.engine.cfg.gradient_decay == pytest.approx(math.exp(-period / 0.02), rel=1e-15)
    # only the gradient changes: everything else of the engine is the plain one's
    assert task.engine.cfg.log_every == plain.engine.cfg.log_every
    assert task.setup.randomize == plain.setup.randomize
