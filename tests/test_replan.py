"""The chapter 3 closed loop playing back the plan of its own planner params (issue 8): the
replanned hard plan is the built-in one, and the gradient of the controller's output reaches
the planner's params through it."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CFG = os.path.join(ROOT, "configs", "ch3_dual_arm_box.yaml")
# a plan of 21 samples at 1 ms: short enough to build and differentiate in seconds
SHORT = ["controller.params.duration=0.02", "tune.duration=0.02",
         "tune.params=[gains.K_P, planner.k_grad, planner.supervisor.mu]", "tune.plan_weight=1"]


@pytest.fixture(scope="module")
def task():
    from armhand_jax.config import load_config
    from armhand_jax.tune.task import build

    return build(load_config(CFG, SHORT))


def _obs(task):
    from armhand_jax.control.base import Obs

    st = task.setup
    q0 = jnp.asarray(st.world.system.q_from_qpos(np.asarray(st.world.qpos0)))
    N = st.world.system.n_fingers
    return Obs(q=q0, qd=jnp.zeros_like(q0), object_pos=jnp.zeros(3),
               object_quat=jnp.array([1.0, 0, 0, 0]), object_vel=jnp.zeros(6),
               normal_force=jnp.ones(N), wrist_wrench=jnp.zeros((2, 6)), t=jnp.zeros(()))


def test_the_replanned_hard_plan_is_the_plan_the_controller_was_built_with(task):
    """At the start's params and temperature 0 the replanned (relaxed-model) plan is the hard
    plan that ``from_world`` precomputes for the controller to play back."""
    from armhand_jax._util import plain
    from armhand_jax.control.parallel_force import _case_problem, precompute_plan

    assert task.replan is not None and task.params_full.plan is None
    replanned = task.full_params(task.start).plan
    st = task.setup
    prob, rho0, rest = _case_problem(st.nominal, st.world,
                                     plain(st.cfg["controller"]["params"]))
    built_in = precompute_plan(prob.model, prob.params, prob.q_tilde0, rest["plan_dt"], 21,
                               rho0)
    assert replanned.q.shape == built_in.q.shape == (21, prob.q_tilde0.shape[0])
    for a, b in zip(jax.tree.leaves(replanned), jax.tree.leaves(built_in), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # the plan moves within the window (fingers 3 and 4 start sliding), so the check has teeth
    assert np.abs(np.asarray(replanned.q[-1] - replanned.q[0])).max() > 1e-5


def test_the_controllers_output_is_differentiable_in_the_planner_params(task):
    """d(fingertip reference)/d(k_grad, mu) through the replanned plan against central
    differences (float32: a step of 0.005 in the log values, 5 % agreement), and finite."""
    ctrl = task.setup.controller
    obs = _obs(task)
    state = ctrl.init(task.params_full, obs)
    t = jnp.asarray(0.0186)

    def f(sub):
        _, _, info = ctrl.step(task.full_params(sub), state, obs, t)
        return jnp.sum(info["eta_d"] ** 2) * 1e4

    vg = jax.jit(jax.value_and_grad(f))  # one compilation for the gradient and the values
    g = vg(task.start)[1]
    for name in ("planner.k_grad", "planner.supervisor.mu"):
        gv = float(g[name])
        assert np.isfinite(gv) and abs(gv) > 0, (name, gv)
        h = 0.005
        up = {**task.start, name: task.start[name] + h}
        dn = {**task.start, name: task.start[name] - h}
        fd = (float(vg(up)[0]) - float(vg(dn)[0])) / (2 * h)
        assert abs(gv - fd) <= 0.05 * abs(fd) + 1e-6, (name, gv, fd)
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(g))


def test_the_plan_term_is_one_per_weighted_plan_term_at_the_start_and_needs_a_replan(task):
    """tune.plan_weight: the tune_plan loss of the played-back plan, each of its six terms
    (object, three tasks, constraint, effort; weights 1) normalised to 1 on the start's plan."""
    from armhand_jax.config import load_config
    from armhand_jax.errors import ConfigError
    from armhand_jax.tune.task import build

    start_plan = task.full_params(task.start).plan
    np.testing.assert_allclose(float(task.plan_loss(start_plan)), 6.0, rtol=1e-5)
    with pytest.raises(ConfigError, match="tune.plan_weight: only a played-back plan"):
        build(load_config(CFG, ["tune.plan_weight=1"]))  # gains only: no plan in the rollout
