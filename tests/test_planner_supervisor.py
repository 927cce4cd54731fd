"""Supervisor (3.11)-(3.19) and the scanned planner: smooth gains against the closed form
(3.19), the compatibility metric (3.13)-(3.14), and a scenario that forces a removal and a
reinsertion while checking that the main task stays exact and qdot~_d stays continuous."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.errors import InputError
from armhand_jax.planner import (
    MainTask,
    PlannerModel,
    PlannerParams,
    compatibility_metrics,
    joint_limit_cost,
    plan,
    planner_init,
    predict_configuration,
    reinsertion_configurations,
    rho_step,
    select_max,
    supervisor_init,
    supervisor_params,
    supervisor_update,
    weighted_pinv,
)


def test_rho_steps_reproduce_the_closed_form_of_reactivation_and_deactivation():
    """(3.17)-(3.19): a task inserted at tau rises as 1 - exp(-mu (t - tau)); one removed at
    tau' decays as exp(-mu (t - tau'))."""
    mu, dt = 7.0, 1e-3
    tau, tau_p = 0.2, 0.9
    t = np.arange(0, 1.6, dt)
    active = jnp.asarray(((t >= tau) & (t < tau_p)).astype(float))

    def body(rho, a):
        r = rho_step(rho, a, mu, dt)
        return r, r

    _, rho = jax.lax.scan(body, jnp.zeros(()), active)
    rho = np.asarray(rho)  # rho at t + dt
    t1 = t + dt
    on = (t1 > tau + 1e-12) & (t1 <= tau_p + 1e-12)
    np.testing.assert_allclose(rho[on], 1 - np.exp(-mu * (t1[on] - tau)), atol=1e-12)
    off = t1 > tau_p + 1e-12
    # removal at tau' from the value reached at tau' (the closed form assumes it had reached 1)
    r_tp = 1 - np.exp(-mu * (tau_p - tau))
    np.testing.assert_allclose(rho[off], r_tp * np.exp(-mu * (t1[off] - tau_p)), atol=1e-12)
    assert np.max(np.abs(np.diff(rho))) <= mu * dt + 1e-12  # no jump, even at the switches


def test_compatibility_metric_is_zero_for_annihilating_tasks_and_positive_otherwise():
    rng = np.random.default_rng(0)
    n = 6
    w = jnp.asarray(rng.uniform(1, 4, n))
    Jx = jnp.asarray(rng.normal(size=(2, n)))
    # task y annihilating with x in the W metric: rows W-orthogonal to x's rows (3.13)
    Wi = np.diag(1 / np.asarray(w))
    basis = np.linalg.svd(np.asarray(Jx) @ Wi)[2][2:]  # rows orthogonal to Jx W^-1
    Jy = jnp.asarray(basis[:3])
    Jy_pinv = weighted_pinv(Jy, w)
    np.testing.assert_allclose(np.asarray(Jx @ Jy_pinv), 0.0, atol=1e-12)
    grad = jnp.asarray(rng.normal(size=2)) @ Jx  # a constraint gradient in the row space of Jx
    M = compatibility_metrics(grad, [Jy_pinv, weighted_pinv(Jx, w)])
    assert float(M[0]) < 1e-12
    # second metric: || grad J_x^+ || = || a || since Jx Jx^+ = I
    a = np.linalg.lstsq(np.asarray(Jx).T, np.asarray(grad), rcond=None)[0]
    np.testing.assert_allclose(float(M[1]), np.linalg.norm(a), rtol=1e-10)


def test_select_max_picks_the_largest_eligible_metric_or_nothing():
    m = jnp.array([0.3, 2.0, 1.0])
    np.testing.assert_array_equal(np.asarray(select_max(m, jnp.array([1.0, 1.0, 1.0]))), [0, 1, 0])
    np.testing.assert_array_equal(np.asarray(select_max(m, jnp.array([1.0, 0.0, 1.0]))), [0, 0, 1])
    np.testing.assert_array_equal(np.asarray(select_max(m, jnp.zeros(3))), [0, 0, 0])


def test_predictions_of_the_two_layers_follow_3_11_and_3_15():
    q = jnp.array([0.1, 0.2, 0.3])
    qd = jnp.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(np.asarray(predict_configuration(q, qd, 0.01)),
                               [0.11, 0.18, 0.305])
    P = [jnp.array([[1.0], [0.0], [0.0]]), jnp.array([[0.0, 0.5], [0.0, 0.0], [1.0, 0.0]])]
    e = [jnp.array([0.4]), jnp.array([2.0, 1.0])]
    out = reinsertion_configurations(q, P, e, 1.0)
    np.testing.assert_allclose(np.asarray(out), [[0.5, 0.2, 0.3], [0.6, 0.2, 2.3]])


def test_tasks_can_start_in_the_stack_with_rho_fading_in_from_zero():
    st = supervisor_init(3, rho=0.0)
    np.testing.assert_array_equal(np.asarray(st.active), [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(st.rho), [0.0, 0.0, 0.0])
    r = rho_step(st.rho, st.active, 10.0, 0.01)
    np.testing.assert_allclose(np.asarray(r), 1 - np.exp(-0.1))  # (3.19) with tau = 0


def test_supervisor_params_reject_thresholds_in_the_wrong_order():
    with pytest.raises(InputError, match="cost_low"):
        supervisor_params(cost_high=0.1, cost_low=0.2, mu=10.0)


def test_one_supervisor_update_removes_the_task_with_the_largest_metric():
    params = supervisor_params(cost_high=0.5, cost_low=0.1, mu=10.0)
    state = supervisor_init(2)
    cost_fn = lambda q: q[0] ** 2  # predicted cost 0.81 >= 0.5: remove
    q = jnp.array([0.9, 0.0])
    grad = jax.grad(cost_fn)(q)
    pinvs = [jnp.array([[0.0], [1.0]]), jnp.array([[1.0], [0.0]])]  # task 2 moves q0
    errs = [jnp.array([1.0]), jnp.array([1.0])]
    st, info = supervisor_update(params, state, 0.0, 0.01, cost_fn, q, jnp.zeros(2), grad, pinvs,
                                 errs)
    np.testing.assert_array_equal(np.asarray(st.active), [1.0, 0.0])
    np.testing.assert_allclose(np.asarray(st.rho), [1.0, np.exp(-0.1)])
    assert float(info.remove) == 1.0 and float(info.reinserted.sum()) == 0.0


# ----- a scenario through the scanned planner ----------------------------------------------------
# q~ = [q0, q1, q2, q3]. Main task: x = q3 follows x_d(t) (0 until 1 s, smooth ramp to 1.5 at 2 s).
# Task 1: sigma = q0 + q3 -> 2 (pushes q0 towards 2, past the joint limit 1, until x_d has risen).
# Task 2: sigma = q1 -> 0.5 (compatible with the constraint). Constraint: joint limits +-1 on
# q0 and q1.
def _x_d(t):
    s = jnp.clip(t - 1.0, 0.0, 1.0)
    return 1.5 * (3 * s**2 - 2 * s**3), 1.5 * (6 * s - 6 * s**2) * ((t > 1.0) & (t < 2.0))


def _main(q, t):
    x_d, xd_d = _x_d(t)
    return MainTask(J=jnp.array([[0.0, 0.0, 0.0, 1.0]]), G=jnp.eye(1),
                    error=jnp.array([x_d - q[3]]), xdot_d=jnp.array([xd_d]))


def _costs(q, p):
    return jnp.array([joint_limit_cost(q[:2], -p["lim"], p["lim"], p["k"], p["delta"])])


MODEL = PlannerModel(
    main=_main,
    tasks=(lambda q, p: q[0:1] + q[3:4], lambda q, p: q[1:2]),
    costs=_costs,
    weights=np.ones(4),
)


def _params(mu):
    return PlannerParams(
        K_o=jnp.asarray(10.0),
        task_gains=(jnp.asarray(6.0), jnp.asarray(3.0)),
        task_desired=(jnp.array([2.0]), jnp.array([0.5])),
        task_params=(None, None),
        cost_params={"lim": jnp.asarray(1.0), "k": jnp.asarray(2.0), "delta": jnp.asarray(2.2)},
        gammas=jnp.ones(1),
        k_grad=jnp.asarray(5.0),
        damping=jnp.asarray(0.0),
        task_damping=jnp.asarray(1e-6),
        supervisor=supervisor_params(cost_high=0.02, cost_low=0.005, mu=mu),
    )


@functools.partial(jax.jit, static_argnames=("dt", "steps"))
def _run(params, dt, steps):
    return plan(MODEL, params, planner_init(MODEL, jnp.zeros(4)), dt, steps)[1]


@pytest.fixture(scope="module")
def scenario():
    T = 4.0
    return {dt: _run(_params(20.0), dt, int(round(T / dt))) for dt in (0.004, 0.002)}


def test_scenario_removes_only_the_conflicting_task_and_reinserts_it_later(scenario):
    out = scenario[0.002]
    t = 0.002 * np.arange(out.q.shape[0])
    active = np.asarray(out.active)
    removed_at = t[1:][np.diff(active[:, 0]) < 0]
    reinserted_at = t[1:][np.diff(active[:, 0]) > 0]
    assert len(removed_at) >= 1 and removed_at[0] < 1.0  # while x_d = 0 task 1 hits the limit
    assert len(reinserted_at) >= 1 and reinserted_at[-1] > removed_at[0]
    assert np.all(active[:, 1] == 1.0)  # the annihilating task 2 is never removed
    assert active[-1, 0] == 1.0  # task 1 back in the stack at the end
    # every removal happened when (3.12) held, and chose task 1 by its metric (3.14)
    rem = np.asarray(out.supervisor.removed)
    assert np.all(rem[:, 1] == 0.0) and rem[:, 0].sum() == len(removed_at)
    k = np.flatnonzero(rem[:, 0])
    assert np.all(np.asarray(out.supervisor.cost_predicted)[k] >= 0.02)
    M = np.asarray(out.supervisor.metrics)[k]
    assert np.all(M[:, 0] > M[:, 1])
    # the constraint is kept: q0 overshoots the safety threshold 1 by under 0.15 while rho fades
    # (without the supervisor task 1 would take it to 2)
    q = np.asarray(out.q)
    assert q[:, 0].max() < 1.15
    # final state: main task, task 1 (q0 + q3 = 2 with q3 = 1.5) and task 2 reached
    np.testing.assert_allclose(q[-1], [0.5, 0.5, 0.0, 1.5], atol=2e-3)


def test_scenario_keeps_the_main_task_exact_through_removal_and_reinsertion(scenario):
    out = scenario[0.002]
    assert float(jnp.max(jnp.abs(out.main_residual))) < 1e-9


def test_scenario_planned_velocity_is_continuous_across_task_switches(scenario):
    """Continuity of qdot~_d: its largest increment per step shrinks in proportion to the step
    (halving dt halves it) with the smooth gains; with rho switching instantly (mu -> inf) the
    jump at a removal does not shrink."""
    jumps = {}
    for dt, out in scenario.items():
        jumps[dt] = float(np.max(np.abs(np.diff(np.asarray(out.qdot), axis=0))))
    assert jumps[0.002] < 0.6 * jumps[0.004]
    hard = {dt: _run(_params(1e9), dt, int(round(4.0 / dt))) for dt in (0.004, 0.002)}
    hard_jumps = {dt: float(np.max(np.abs(np.diff(np.asarray(o.qdot), axis=0))))
                  for dt, o in hard.items()}
    assert hard_jumps[0.002] > 0.8 * hard_jumps[0.004]
    assert hard_jumps[0.002] > 3 * jumps[0.002]
