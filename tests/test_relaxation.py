"""Smooth surrogates of the chapter 3 switching logic (issue 8, item 1): each surrogate tends to
its hard function as the temperature goes to 0, is the hard one at 0, and has finite, nonzero
gradients w.r.t. its threshold at positive temperature; the relaxed case-study planner
approaches the hard one as the temperature goes to 0; the annealing schedules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.errors import ConfigError
from armhand_jax.planner import supervisor as sv
from armhand_jax.planner import tasks
from armhand_jax.planner.relax import (
    soft_collision_cost,
    soft_dead_zone,
    soft_joint_limit_cost,
)
from armhand_jax.tune.anneal import schedule_from_settings, temperature_schedule

WIDTHS = (0.3, 0.1, 0.03, 0.01, 0.003)


def _errors(soft, hard, xs):
    return [float(jnp.max(jnp.abs(soft(xs, w) - hard(xs)))) for w in WIDTHS]


def _decreasing(errs):
    return all(b < a for a, b in zip(errs, errs[1:], strict=False))


def test_soft_threshold_tests_tend_to_the_hard_ones_away_from_the_threshold():
    x = jnp.concatenate([jnp.linspace(0.0, 0.009, 10), jnp.linspace(0.011, 0.05, 10)])
    th = jnp.asarray(0.01)
    for soft, hard in ((sv.soft_at_or_above, sv.at_or_above),
                       (sv.soft_at_or_below, sv.at_or_below)):
        errs = _errors(lambda xs, w, s=soft: s(xs, th, w * th), lambda xs, h=hard: h(xs, th), x)
        assert _decreasing(errs) and errs[-1] < 1e-10, errs
        np.testing.assert_array_equal(soft(x, th, 0.0), hard(x, th))  # hard at width 0
        g = jax.grad(lambda t, s=soft: jnp.sum(s(x, t, 0.1 * t)))(th)
        assert np.isfinite(float(g)) and abs(float(g)) > 1.0


def test_soft_select_max_tends_to_the_one_hot_of_3_14_over_eligible_tasks():
    M = jnp.array([0.3, 1.0, 0.8, 2.0])
    e = jnp.array([1.0, 1.0, 1.0, 0.0])  # task 4 (largest metric) is out of the stack
    hard = sv.select_max(M, e)
    np.testing.assert_array_equal(hard, [0.0, 1.0, 0.0, 0.0])
    errs = [float(jnp.max(jnp.abs(sv.soft_select_max(M, e, T) - hard))) for T in WIDTHS]
    assert _decreasing(errs[:-1]) and errs[-1] < 1e-12, errs
    np.testing.assert_array_equal(sv.soft_select_max(M, e, 0.0), hard)
    np.testing.assert_array_equal(sv.soft_select_max(M, jnp.zeros(4), 0.1), jnp.zeros(4))
    w = sv.soft_select_max(M, e, 0.1)
    np.testing.assert_allclose(float(jnp.sum(w)), 1.0, rtol=1e-12)
    assert float(w[3]) == 0.0
    J = jax.jacobian(lambda m: sv.soft_select_max(m, e, 0.1))(M)
    assert np.all(np.isfinite(np.asarray(J))) and abs(float(J[1, 1])) > 0.1


def test_soft_dead_zone_tends_to_3_38_and_has_a_threshold_gradient():
    x = jnp.linspace(-0.2, 0.2, 41)
    for th in (0.0, 0.05):
        errs = _errors(lambda xs, w, t=th: soft_dead_zone(xs, t, w),
                       lambda xs, t=th: tasks.dead_zone(xs, t),
                       x[jnp.abs(jnp.abs(x) - th) > 0.004])
        assert _decreasing(errs) and errs[-1] < 0.05 * errs[0], errs
        np.testing.assert_array_equal(soft_dead_zone(x, th, 0.0), tasks.dead_zone(x, th))
    g = jax.grad(lambda t: jnp.sum(soft_dead_zone(x, t, 0.02)))(jnp.asarray(0.05))
    g_hard = jax.grad(lambda t: jnp.sum(tasks.dead_zone(x, t)))(jnp.asarray(0.05))
    assert np.isfinite(float(g)) and float(g) < -0.1 and float(g_hard) == 0.0


def test_soft_costs_tend_to_3_44_and_3_46():
    q = jnp.linspace(-2.0, 2.0, 9)[:, None] * jnp.ones((1, 3))
    lo, hi, k, d = -1.6, 1.6, 2.0, 2.2
    errs = [max(abs(float(soft_joint_limit_cost(qq, lo, hi, k, d, w)
                          - tasks.joint_limit_cost(qq, lo, hi, k, d))) for qq in q)
            for w in WIDTHS]
    assert _decreasing(errs) and errs[-1] < 1e-4, errs
    g = jax.grad(lambda lim: soft_joint_limit_cost(q[-1], -lim, lim, k, d, 0.05))(1.6)
    assert np.isfinite(float(g)) and float(g) < 0  # a wider range costs less
    p = jnp.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.0, 0.2], [0.08, 0.0, 0.0]])
    hard = tasks.collision_cost(p, 0.05)
    errs = [abs(float(soft_collision_cost(p, 0.05, width=w * 0.01) - hard)) for w in WIDTHS]
    assert hard > 0 and _decreasing(errs) and errs[-1] < 1e-3 * float(hard), errs
    g = jax.grad(lambda ds: soft_collision_cost(p, ds, width=1e-3))(0.05)
    assert np.isfinite(float(g)) and float(g) > 0
    assert float(soft_collision_cost(p, 0.05, width=0.0)) == float(hard)


def test_supervisor_update_is_hard_at_temperature_zero_and_relaxed_above():
    """One update in which (3.12) holds: at T = 0 the task with the largest metric leaves the
    stack outright; at T > 0 the membership is fractional and tends to the hard one."""
    cost_fn = lambda q: jnp.sum(q * q)
    q, qdot = jnp.array([0.35, 0.0]), jnp.array([1.0, 0.0])  # C_pred = 0.13 > C-bar = 0.1
    pinvs = [jnp.array([[1.0], [0.0]]), jnp.array([[0.2], [0.1]])]
    errors = [jnp.array([0.5]), jnp.array([0.5])]
    state = sv.supervisor_init(2)

    def upd(T):
        p = sv.supervisor_params(0.1, 0.02, 50.0, 1.0)._replace(temperature=T)
        return sv.supervisor_update(p, state, 0.0, 0.01, cost_fn, q, qdot, jax.grad(cost_fn)(q),
                                    pinvs, errors)[0]

    hard = sv.supervisor_update(sv.supervisor_params(0.1, 0.02, 50.0, 1.0), state, 0.0, 0.01,
                                cost_fn, q, qdot, jax.grad(cost_fn)(q), pinvs, errors)[0]
    np.testing.assert_array_equal(hard.active, [0.0, 1.0])
    np.testing.assert_array_equal(upd(0.0).active, hard.active)
    errs = [float(jnp.max(jnp.abs(upd(T).active - hard.active))) for T in WIDTHS]
    assert _decreasing(errs[:3]) and errs[-1] < 1e-6 and errs[0] > 1e-3, errs
    g = jax.grad(lambda c: jnp.sum(sv.supervisor_update(
        sv.supervisor_params(0.1, 0.02, 50.0, 1.0)._replace(cost_high=c, temperature=0.5),
        state, 0.0, 0.01, cost_fn, q, qdot, jax.grad(cost_fn)(q), pinvs, errors)[0].rho))(0.1)
    assert np.isfinite(float(g)) and float(g) > 0  # a higher C-bar keeps more of the stack


def test_temperature_schedules_and_their_errors():
    T = temperature_schedule(1.0, 0.01, 5)
    np.testing.assert_allclose([T(i) for i in range(5)], np.geomspace(1.0, 0.01, 5))
    L = temperature_schedule(0.5, 0.0, 3, "linear")
    np.testing.assert_allclose([L(i) for i in range(4)], [0.5, 0.25, 0.0, 0.0])
    assert schedule_from_settings(None, 5) is None
    assert schedule_from_settings({"start": 0.2, "schedule": "constant"}, 5)(4) == 0.2
    with pytest.raises(ConfigError, match="unknown schedule 'geometrc'; valid: 'geometric'"):
        schedule_from_settings({"start": 1.0, "schedule": "geometrc"}, 5)
    with pytest.raises(ConfigError, match="tune.temperature.strat: unknown key"):
        schedule_from_settings({"strat": 1.0}, 5)
    with pytest.raises(ConfigError, match="geometric schedule needs start > 0 and end > 0"):
        temperature_schedule(1.0, 0.0, 5)


# ----- the relaxed planner through lax.scan ------------------------------------------------------
# A 4-coordinate problem with the case study's structure: main task x = q3 follows x_d(t)
# (0 until 1 s, then a ramp to 1.5 at 2 s); task 1 sigma = q0 + q3 -> 2 pushes q0 past its joint
# limit 1 until x_d has risen (the supervisor removes it, then reinserts it); task 2 is a dead
# zone (3.38) on 0.5 - q1 with threshold 0.05; joint-limit cost (3.44) on q0, q1.
from test_planner_supervisor import _main  # noqa: E402  (the same main task and x_d(t))


def _toy_models():
    from armhand_jax.planner import PlannerModel

    T = lambda p: p.get("temperature", 0.0)  # noqa: E731
    t1 = lambda q, p: q[0:1] + q[3:4]  # noqa: E731
    hard = PlannerModel(
        main=_main, tasks=(t1, lambda q, p: tasks.dead_zone(0.5 - q[1:2], p["bar"])),
        costs=lambda q, p: jnp.array([tasks.joint_limit_cost(q[:2], -p["lim"], p["lim"],
                                                             p["k"], p["delta"])]),
        weights=np.ones(4))
    soft = PlannerModel(
        main=_main,
        tasks=(t1, lambda q, p: soft_dead_zone(0.5 - q[1:2], p["bar"], 0.05 * T(p))),
        costs=lambda q, p: jnp.array([soft_joint_limit_cost(q[:2], -p["lim"], p["lim"], p["k"],
                                                            p["delta"], 0.05 * T(p))]),
        weights=np.ones(4))
    return hard, soft


TH0 = {"cost_high": 0.02, "cost_low": 0.005, "mu": 20.0, "bar": 0.05, "lim": 1.0}


def _toy_params(th):
    from armhand_jax.planner import PlannerParams

    sup = sv.supervisor_params(0.02, 0.005, 20.0)._replace(
        cost_high=th["cost_high"], cost_low=th["cost_low"], mu=th["mu"])
    return PlannerParams(
        K_o=jnp.asarray(10.0), task_gains=(jnp.asarray(6.0), jnp.asarray(3.0)),
        task_desired=(jnp.array([2.0]), jnp.array([0.0])), task_params=(None, {"bar": th["bar"]}),
        cost_params={"lim": th["lim"], "k": jnp.asarray(2.0), "delta": jnp.asarray(2.2)},
        gammas=jnp.ones(1), k_grad=jnp.asarray(5.0), damping=jnp.asarray(0.0),
        task_damping=jnp.asarray(1e-6), supervisor=sup)


def test_relaxed_planner_rollout_tends_to_the_hard_one_and_has_threshold_gradients():
    """4 s at T = 4 ms with one removal and one reinsertion of task 1 (hard logic): the relaxed
    rollout's deviation from the hard one decreases with the temperature (about linearly) and is
    zero at temperature 0; at T = 0.3 the gradient of a rollout loss w.r.t. C-bar, C-underbar,
    mu, the dead-zone threshold and the joint limit is finite and nonzero."""
    from armhand_jax.planner import plan, planner_init
    from armhand_jax.planner.relax import with_temperature

    hard_m, soft_m = _toy_models()
    th0 = {k: jnp.asarray(v) for k, v in TH0.items()}
    dt, steps = 0.004, 1000
    hard = jax.jit(lambda th: plan(hard_m, _toy_params(th), planner_init(hard_m, jnp.zeros(4)),
                                   dt, steps)[1])(th0)
    a = np.asarray(hard.active)
    switches = np.flatnonzero(np.any(np.diff(a, axis=0) != 0, axis=1))
    assert len(switches) == 2 and a[switches[0] + 1, 0] == 0.0 and a[-1, 0] == 1.0

    @jax.jit
    def soft(th, T):
        return plan(soft_m, with_temperature(_toy_params(th), T),
                    planner_init(soft_m, jnp.zeros(4)), dt, steps)[1]

    np.testing.assert_array_equal(np.asarray(soft(th0, 0.0).q), np.asarray(hard.q))
    errs = [float(np.max(np.abs(np.asarray(soft(th0, T).q) - np.asarray(hard.q))))
            for T in (0.3, 0.1, 0.03, 0.01, 0.003, 0.001)]
    assert _decreasing(errs) and errs[-1] < 1e-3 and errs[0] > 1e-2, errs

    def loss(th):
        o = soft(th, 0.3)
        return jnp.sum(o.q[-1] ** 2) + jnp.sum(o.rho[:, 0])

    g = jax.jit(jax.grad(loss))(th0)
    for k, v in g.items():
        assert np.isfinite(float(v)) and abs(float(v)) > 1e-3, (k, float(v))


@pytest.mark.slow
def test_relaxed_case_study_planner_tends_to_the_hard_one():
    """The 3.2 planner on the planar world's kinematics (0.5 s at T = 2 ms; the hard supervisor
    removes the manipulability task at step 4): the relaxed model (:func:`relaxed_ch3_model`)
    plans exactly as the case study's hard model at temperature 0, its deviation decreases with
    the temperature (0.14, 2.2e-3, 7.7e-5 rad at 0.3, 0.03, 0.001 when measured), and at
    temperature 0.3 the gradients of a 20-step rollout loss w.r.t. C-bar, C-underbar, mu, the
    dead-zone thresholds and the cost parameters d_s, q_limit are finite and nonzero. Slow: each
    case-study planner compiles in 2-5 min on a 2-core CPU."""
    from armhand_jax import worlds
    from armhand_jax.planner import plan, planner_init
    from armhand_jax.planner.case_study import ch3_problem
    from armhand_jax.planner.relax import relaxed_ch3_model, with_temperature

    w = worlds.build({"name": "planar", "object": "box"})
    pr = ch3_problem(w.system, w.meta, w.q0)
    rm = relaxed_ch3_model(pr, w.system)
    dt, steps = 0.002, 250
    q0 = jnp.asarray(pr.q_tilde0)
    hard = jax.jit(lambda p: plan(pr.model, p, planner_init(pr.model, q0), dt, steps)[1])(
        pr.params)
    a = np.asarray(hard.active)
    assert np.any(np.diff(a, axis=0) != 0)  # the horizon holds a switch of the stack
    soft = jax.jit(lambda p, T: plan(rm, with_temperature(p, T), planner_init(rm, q0), dt,
                                     steps)[1])
    np.testing.assert_array_equal(np.asarray(soft(pr.params, 0.0).q), np.asarray(hard.q))
    errs = [float(np.max(np.abs(np.asarray(soft(pr.params, T).q) - np.asarray(hard.q))))
            for T in (0.3, 0.1, 0.03, 0.01, 0.003, 0.001)]
    assert _decreasing(errs) and errs[-1] < 1e-3 and errs[0] > 1e-2, errs

    p = pr.params
    th0 = {"cost_high": p.supervisor.cost_high, "cost_low": p.supervisor.cost_low,
           "mu": p.supervisor.mu, "xi_bar": p.task_params[1]["xi_bar"],
           "w_bar": p.task_params[2]["w_bar"], "d_s": p.cost_params["d_s"],
           "q_limit": p.cost_params["q_limit"]}

    def put(th):
        s = p.supervisor._replace(cost_high=th["cost_high"], cost_low=th["cost_low"],
                                  mu=th["mu"])
        tp = (p.task_params[0], {**p.task_params[1], "xi_bar": th["xi_bar"]},
              {**p.task_params[2], "w_bar": th["w_bar"]})
        return p._replace(supervisor=s, task_params=tp, cost_params={
            **p.cost_params, "d_s": th["d_s"], "q_limit": th["q_limit"]})

    def loss(th):
        o = plan(rm, with_temperature(put(th), 0.3), planner_init(rm, q0), dt, 20)[1]
        return jnp.sum(o.q[-1] ** 2) + jnp.sum(o.rho[-1])

    g = jax.jit(jax.grad(loss))(th0)
    for k, v in g.items():
        assert np.isfinite(float(v)) and abs(float(v)) > 1e-9, (k, float(v))


def test_with_temperature_reaches_every_relaxation_and_refuses_other_params():
    from armhand_jax.control.pd_hold import PdHoldParams
    from armhand_jax.planner.relax import with_temperature

    p = _toy_params({k: jnp.asarray(v) for k, v in TH0.items()})
    q = with_temperature(p, 0.2)
    assert float(q.supervisor.temperature) == pytest.approx(0.2)
    assert float(q.task_params[1]["temperature"]) == pytest.approx(0.2)
    assert float(q.cost_params["temperature"]) == pytest.approx(0.2)
    assert q.task_params[0] is None and p.supervisor.temperature == 0.0  # p unchanged
    with pytest.raises(ConfigError, match="a temperature needs planner params"):
        with_temperature(PdHoldParams(jnp.ones(2), jnp.ones(2)), 0.1)
