"""The differentiable step against plain mjx.step (forward), finite differences and MJX's own
forward-mode derivative (reverse), plus the divergence flag and the gradient guard."""

import copy
import importlib.metadata

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from test_sim_worlds import PINCH_XML, fast_jit

from armhand_jax.errors import InputError
from armhand_jax.sim import step as sstep

N_STEPS = 40


# the worlds' default cone in the default suite; the pyramidal cone under `make test-all`
@pytest.fixture(scope="module",
                params=["elliptic", pytest.param("pyramidal", marks=pytest.mark.slow)])
def world(request):
    m = mujoco.MjModel.from_xml_string(PINCH_XML.replace('cone="elliptic"',
                                                         f'cone="{request.param}"'))
    mx = mjx.put_model(m, impl="jax")
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(d.qpos))
    # constant joint torques so that arms, pads and box all move
    qfrc = np.zeros(m.nv)
    qfrc[[0, 1, 3, 4]] = [0.05, -0.03, -0.04, 0.02]
    return m, mx, dx.replace(qfrc_applied=jnp.asarray(qfrc))


def _roll(step_fn):
    def f(mx, dx):
        def body(d, _):
            d = step_fn(mx, d)
            return d, (d.qpos, d.qvel, d.qacc, d._impl.efc_force)
        return jax.lax.scan(body, dx, None, length=N_STEPS)[1]
    return fast_jit(f)


@pytest.fixture(scope="module")
def rollouts():
    return _roll(mjx.step), _roll(sstep.step)  # retraced per cone (static model fields)


@pytest.mark.parametrize("tolerance", [None, 0.0])
def test_differentiable_step_equals_mjx_step_in_the_forward_pass(world, rollouts, tolerance):
    """Same iterates, same early stop: equal to mjx.step to 1e-12 over 40 steps in which the
    pad contacts carry up to 5 N, break and re-form (with the model's tolerance, and with
    tolerance 0 so that every step runs all 4 iterations)."""
    m, mx, dx = world
    if tolerance is not None:
        mx = mx.replace(opt=mx.opt.replace(tolerance=jnp.full_like(mx.opt.tolerance,
                                                                   tolerance)))
    ref, ours = rollouts[0](mx, dx), rollouts[1](mx, dx)
    for a, b in zip(ref, ours, strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-12)
    active = np.abs(np.asarray(ref[3])).sum(axis=1)
    assert (active > 2.0).sum() >= 10 and (active == 0).any()  # contacts made and broken


def test_split_step_equals_mujoco_c_step_at_converged_solver(world):
    """step2(step1(d)) against mj_step of MuJoCo C (100 solver iterations in both, so both
    solve the same convex problem to round-off): qpos within 1e-9 after 40 steps."""
    m, mx, dx = world
    m2 = copy.deepcopy(m)
    m2.opt.iterations, m2.opt.ls_iterations = 100, 50
    mx2 = mjx.put_model(m2, impl="jax")
    d = mujoco.MjData(m2)
    mujoco.mj_resetDataKeyframe(m2, d, 0)
    d.qfrc_applied[:] = np.asarray(dx.qfrc_applied)
    for _ in range(N_STEPS):
        mujoco.mj_step(m2, d)
    f = fast_jit(lambda mm, dd: jax.lax.scan(lambda c, _: (sstep.step(mm, c), None), dd, None,
                                             length=N_STEPS)[0])
    out = f(mx2, dx)
    np.testing.assert_allclose(np.asarray(out.qpos), d.qpos, atol=1e-9)


def _loss_fn(step_fn, mx, dx, n=30):
    box_z = 7  # qpos index of the box's vertical slide

    def loss(damping):
        mm = mx.replace(dof_damping=mx.dof_damping.at[0].set(damping))

        def body(d, _):
            return step_fn(mm, d), None
        d, _ = jax.lax.scan(body, dx, None, length=n)
        return d.qpos[box_z] + d.qpos[0]
    return loss


# 117 s on 2 cores; the rollout gradient against central differences stays in the default suite
@pytest.mark.slow
def test_reverse_gradient_matches_central_differences_and_mjx_forward_mode(world):
    """d(loss)/d(arm damping) through 30 contact steps: reverse mode through the fixed-count
    solver = central differences (eps 1e-6, float64) = forward mode through MJX's own
    while_loop solver (an independent derivative of the unmodified step). With the elliptic
    cone the contacts start without tangential force, where MJX's own linesearch has an
    infinite derivative (its sqrt): reverse mode returned NaN before the port, and MJX's own
    forward mode is NaN there, so the elliptic case is checked against the differences."""
    m, mx, dx = world
    ours = _loss_fn(sstep.step, mx, dx)
    theirs = _loss_fn(mjx.step, mx, dx)
    x0 = 0.05
    vg = fast_jit(jax.value_and_grad(ours))  # one compilation for the gradient and the FD
    g = float(vg(x0)[1])
    eps = 1e-6
    fd = (float(vg(x0 + eps)[0]) - float(vg(x0 - eps)[0])) / (2 * eps)
    _, jvp = fast_jit(lambda x: jax.jvp(theirs, (x,), (1.0,)))(x0)
    assert abs(g) > 1e-3  # the loss really depends on the damping
    np.testing.assert_allclose(g, fd, rtol=1e-5)
    if int(m.opt.cone) == int(mujoco.mjtCone.mjCONE_PYRAMIDAL):
        np.testing.assert_allclose(g, float(jvp), rtol=1e-9)
    else:  # MJX differentiates its sqrt at zero tangential force, even in forward mode
        assert np.isnan(float(jvp))


# ---------------------------------------------------------------------------------------------
def test_is_diverged_flags_non_finite_and_huge_states(world):
    _, _, dx = world
    f = jax.jit(sstep.is_diverged)
    assert not bool(f(dx))
    assert bool(f(dx.replace(qpos=dx.qpos.at[3].set(jnp.nan))))
    assert bool(f(dx.replace(qvel=dx.qvel.at[0].set(1e5))))
    assert bool(f(dx.replace(qacc=dx.qacc.at[0].set(-jnp.inf))))
    lim = sstep.DivergenceLimits(qpos=0.1)
    assert bool(sstep.is_diverged(dx.replace(qpos=dx.qpos.at[0].set(0.2)), lim))


def test_guard_zeroes_the_gradient_of_flagged_worlds_where_where_alone_gives_nan():
    """f(x) = sqrt(x) for x >= 0; a 'diverged' world x = -1 is masked with where. Without the
    guard its NaN reaches the gradient of the batch sum; with it the gradient is exact for
    the good world (1 / (2 sqrt x)) and zero for the flagged one."""
    def fn(x):
        y = jnp.sqrt(x)
        return y, x < 0

    def loss(xs, guard):
        f = sstep.guarded(fn) if guard else fn
        y, flag = jax.vmap(f)(xs)
        return jnp.sum(jnp.where(flag, 0.0, y))

    xs = jnp.array([4.0, -1.0])
    g_plain = jax.grad(loss)(xs, False)
    assert np.isnan(np.asarray(g_plain)).any()
    g = jax.grad(loss)(xs, True)
    np.testing.assert_allclose(np.asarray(g), [0.25, 0.0], rtol=1e-15)
    # a shared (unbatched) parameter: the flagged world's contribution is cut, not NaN
    gs = jax.grad(lambda s: loss(xs * s, True))(1.0)
    np.testing.assert_allclose(float(gs), 0.25 * 4.0, rtol=1e-15)


def test_decay_gradient_damps_the_sensitivity_k_periods_back_by_gamma_to_the_k():
    """x_{k+1} = a decay(x_k) + p over N periods, L = x_N: the value is the undecayed one bit
    for bit, dL/dp = sum_j (gamma a)^j and dL/dx_0 = (gamma a)^N (closed forms); gamma = 1 is
    the exact gradient sum_j a^j."""
    a, N = 1.3, 12

    def loss(p, x0, gamma):
        def body(x, _):
            x = sstep.decay_gradient(x, gamma) if gamma != 1.0 else x
            return a * x + p, None
        return jax.lax.scan(body, x0, None, length=N)[0]

    for gamma in (1.0, 0.7, 0.0):
        v, (gp, gx) = jax.value_and_grad(loss, argnums=(0, 1))(0.5, 0.2, gamma)
        assert float(v) == float(loss(0.5, 0.2, 1.0))
        ga = gamma * a
        np.testing.assert_allclose(float(gp), sum(ga ** j for j in range(N)), rtol=1e-12)
        np.testing.assert_allclose(float(gx), ga ** N, rtol=1e-12, atol=1e-300)


def test_decay_tree_gradient_scales_float_leaves_and_passes_keys_and_flags():
    tree = {"x": jnp.array([1.0, 2.0]), "key": jax.random.PRNGKey(3),
            "flag": jnp.array(True), "n": jnp.array(4, jnp.int32)}
    out = sstep.decay_tree_gradient(tree, 0.25)
    for k in tree:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(tree[k]))
        assert out[k].dtype == tree[k].dtype
    g = jax.grad(lambda x: jnp.sum(sstep.decay_tree_gradient({**tree, "x": x}, 0.25)["x"] ** 2)
                 )(tree["x"])
    np.testing.assert_allclose(np.asarray(g), 0.25 * 2 * np.array([1.0, 2.0]), rtol=1e-15)


# ---------------------------------------------------------------------------------------------
def _mjx_middle_zone(dm, mu, n, t, tsqr, v0, uv, vv, alpha, middle_zone):
    """The middle-zone terms as mujoco-mjx 3.17.0 computes them inside _LSPoint.create."""
    t = t + (t == 0) * mujoco.mjMINVAL
    tsqr = tsqr + (tsqr == 0) * mujoco.mjMINVAL
    t1 = (uv + alpha * vv) / t
    t2 = vv / t - (uv + alpha * vv) * t1 / tsqr
    dm = dm * middle_zone
    nmt = n - mu * t
    return (0.5 * jnp.sum(dm * jnp.square(nmt)), jnp.sum(dm * nmt * (v0 - mu * t1)),
            jnp.sum(dm * (jnp.square(v0 - mu * t1) - nmt * mu * t2)))


def test_elliptic_middle_zone_gradient_is_finite_at_a_tiny_tangential_force():
    """Two contacts of the elliptic cone in float32: one in the middle zone, one outside it
    whose squared tangential force is 1e-25 (rounding's leftover, not zero). MJX's formula
    gives the same value, but NaN in the gradient (0 weight times an overflowed 1 / tsqr^2);
    the port's is finite and equal to MJX's wherever MJX's is finite."""
    f32 = lambda *x: jnp.asarray(x, jnp.float32)
    mu, dm = f32(0.5, 0.5), f32(3.0, 3.0)

    def total(fn, u0, uu, uv, vv, v0, alpha):
        n = u0 + alpha * v0
        tsqr = uu + alpha * (2 * uv + alpha * vv)
        pos = tsqr > 0
        t = jnp.where(pos, jnp.sqrt(jnp.where(pos, tsqr, 1.0)), 0.0)
        middle = pos & (n < mu * t) & ((mu * n + t) > 0)
        return sum(fn(dm, mu, n, t, tsqr, v0, uv, vv, alpha, middle))

    args = (f32(0.5, 1.0), f32(4.0, 1e-25), f32(0.3, 0.0), f32(0.2, 0.0), f32(0.1, 0.2),
            jnp.float32(0.7))
    grad = lambda fn: jax.value_and_grad(lambda *a: total(fn, *a), argnums=range(6))(*args)
    v_mjx, g_mjx = grad(_mjx_middle_zone)
    v, g = grad(sstep._elliptic_middle_zone)
    assert float(v) == float(v_mjx) and float(v) > 0
    assert not all(np.all(np.isfinite(x)) for x in g_mjx)  # the failure this guards against
    for a, b in zip(g, g_mjx, strict=True):
        assert np.all(np.isfinite(a))
        ok = np.isfinite(b)
        np.testing.assert_allclose(np.asarray(a)[ok], np.asarray(b)[ok], rtol=1e-6)
    assert float(g[5]) != 0.0  # the step's own derivative survives


def test_step_refuses_the_cg_solver_and_rk4(world):
    m, _, _ = world
    m2 = mujoco.MjModel.from_xml_string(PINCH_XML.replace(
        'iterations="4"', 'iterations="4" solver="CG"'))
    mx2 = mjx.put_model(m2, impl="jax")
    with pytest.raises(InputError, match="CG solver"):
        sstep.step(mx2, mjx.make_data(mx2))
    m3 = mujoco.MjModel.from_xml_string(PINCH_XML.replace(
        'iterations="4"', 'iterations="4" integrator="RK4"'))
    mx3 = mjx.put_model(m3, impl="jax")
    with pytest.raises(InputError, match="RK4"):
        sstep.step(mx3, mjx.make_data(mx3))


def test_step_module_refuses_an_mjx_version_it_was_not_written_for(monkeypatch):
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "3.99.0")
    with pytest.raises(ImportError, match="written for mujoco-mjx 3.17"):
        sstep._check_mjx_version()
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "3.17.4")
    assert sstep._check_mjx_version() == "3.17.4"
