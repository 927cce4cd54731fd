"""The tuning loop: transforms, masking of non-finite gradients, and exact resume after SIGKILL."""

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from armhand_jax.errors import ConfigError
from armhand_jax.tune import constrain, run, unconstrain
from armhand_jax.tune.loop import default_optimizer


def test_transforms_round_trip_and_respect_their_ranges():
    spec = {"k": "log", "d": "softplus", "r": "unit", "b": "identity"}
    p = {"k": jnp.array([900.0, 30.0]), "d": jnp.array(120.0), "r": jnp.array(0.3),
         "b": jnp.array(-2.0)}
    raw = unconstrain(p, spec)
    back = constrain(raw, spec)
    for k in p:
        np.testing.assert_allclose(back[k], p[k], rtol=1e-10)
    wild = jax.tree.map(lambda x: x + 50.0, raw)
    out = constrain(wild, spec)
    assert bool(jnp.all(out["k"] > 0)) and float(out["d"]) > 0 and 0 < float(out["r"]) <= 1


def test_log_transform_refuses_non_positive_gain():
    with pytest.raises(ConfigError, match="positive"):
        unconstrain({"k": jnp.array(-1.0)}, {"k": "log"})


def test_unknown_transform_lists_valid_ones():
    with pytest.raises(ConfigError, match="valid: log, softplus, unit, identity"):
        constrain({"k": jnp.array(1.0)}, {"k": "exp"})


def test_loop_reduces_a_quadratic_and_records_history(tmp_path):
    target = jnp.array([5.0, 0.2])

    def loss(p, key):
        return jnp.sum((jnp.log(p["k"]) - jnp.log(target)) ** 2), {"diverged": 0.0}

    res = run(loss, {"k": jnp.array([1.0, 1.0])}, {"k": "log"}, iterations=150, seed=0,
              out_dir=str(tmp_path), progress=False)
    np.testing.assert_allclose(res.params["k"], target, rtol=2e-2)
    assert res.losses[-1] < 1e-3 * res.losses[0]
    tune = json.loads((tmp_path / "tune.json").read_text())
    assert tune["iterations"] == 150 and len(tune["history"]) == 150
    assert (tmp_path / "loss.png").stat().st_size > 1000
    params = json.loads((tmp_path / "params.json").read_text())
    np.testing.assert_allclose(params["params"]["k"], np.asarray(res.params["k"]))


def test_resample_false_scores_every_iteration_on_iteration_zeros_key():
    """tune.resample: by default iteration i gets fold_in(PRNGKey(seed), i); with
    resample=False every iteration gets iteration 0's key, so the loss of the same params is
    the same at every iteration (common random numbers) and the first iteration is the same
    in both modes."""
    def loss(p, key):  # a noisy loss: the key's draw shifts it
        return jnp.sum(p["k"] ** 2) + jax.random.normal(key), {}

    def keys_seen(resample):
        seen = []

        def rec(p, key):
            jax.debug.callback(lambda k: seen.append(np.asarray(k).copy()), key)
            return loss(p, key)

        # learning rate ~0: the params stay put, so only the key moves the loss
        res = run(rec, {"k": jnp.array([1.0])}, {"k": "identity"}, iterations=4, seed=3,
                  optimizer=default_optimizer(1e-12, 1.0), progress=False, resample=resample)
        return seen, res.losses

    fresh, l_fresh = keys_seen(True)
    fixed, l_fixed = keys_seen(False)
    base = jax.random.PRNGKey(3)
    for i in range(4):
        np.testing.assert_array_equal(fresh[i], np.asarray(jax.random.fold_in(base, i)))
        np.testing.assert_array_equal(fixed[i], np.asarray(jax.random.fold_in(base, 0)))
    assert len({float(x) for x in l_fresh}) == 4      # the noise moves the fresh-key losses
    np.testing.assert_allclose(l_fixed, l_fixed[0], rtol=1e-6)
    assert l_fixed[0] == pytest.approx(l_fresh[0], rel=1e-6)


def _stopped_and_resumed(loss, tmp_path, iterations, stop, full, **kw):
    """The run of ``loss`` from k = 3 stopped after ``stop`` iterations and resumed: checked to
    resume there and to end at ``full``'s params (the uninterrupted run)."""
    d = str(tmp_path)
    run(loss, {"k": jnp.array(3.0)}, {"k": "identity"}, iterations=iterations, progress=False,
        out_dir=d, checkpoint_every=2, stop_after=stop, **kw)
    res = run(loss, {"k": jnp.array(3.0)}, {"k": "identity"}, iterations=iterations,
              progress=False, out_dir=d, checkpoint_every=2, resume=True, **kw)
    assert res.resumed_from == stop
    np.testing.assert_array_equal(np.asarray(res.params["k"]), np.asarray(full.params["k"]))
    return res


def test_an_annealed_temperature_reaches_the_loss_and_resumes_with_the_run(tmp_path):
    """With a schedule the loss gets T_i as a third argument (one compilation for all i), the
    history records it, and a run stopped and resumed sees the same temperatures and ends at
    the same params as an uninterrupted one."""
    from armhand_jax.tune.anneal import temperature_schedule

    seen = []

    def loss(p, key, T):
        jax.debug.callback(lambda t: seen.append(float(t)), T)
        # a relaxed objective whose minimiser moves with T (as a smoothed threshold does)
        return jnp.sum((p["k"] - 1.0 - T) ** 2), {}

    sched = temperature_schedule(1.0, 0.01, 6)
    full = run(loss, {"k": jnp.array(3.0)}, {"k": "identity"}, iterations=6, progress=False,
               temperature=sched)
    np.testing.assert_allclose([h["temperature"] for h in full.history], np.geomspace(1, .01, 6))
    np.testing.assert_allclose(seen, np.geomspace(1.0, 0.01, 6))
    res = _stopped_and_resumed(loss, tmp_path, 6, 4, full, temperature=sched)
    assert [h["temperature"] for h in res.history] == [h["temperature"] for h in full.history]


def test_a_smoothing_schedule_reaches_the_loss_with_the_iteration_and_resumes(tmp_path):
    """With ``smoothing`` the loss gets ``smoothing=(sigma_i, i)`` (traced: one compilation),
    the history records sigma_i, and a stopped and resumed run ends where an uninterrupted one
    does."""
    from armhand_jax.tune.anneal import temperature_schedule

    seen, traces = [], []

    def loss(p, key, smoothing):
        traces.append(1)
        sigma, step = smoothing
        jax.debug.callback(lambda s, i: seen.append((float(s), int(i))), sigma, step)
        return jnp.sum((p["k"] - 1.0) ** 2) + 0.0 * sigma, {}

    sched = temperature_schedule(0.3, 0.0, 4, "linear", "tune.smoothing")
    full = run(loss, {"k": jnp.array(3.0)}, {"k": "identity"}, iterations=4, progress=False,
               smoothing=sched)
    np.testing.assert_allclose([h["smoothing_sigma"] for h in full.history], [.3, .2, .1, 0.])
    np.testing.assert_allclose(seen, [(.3, 0), (.2, 1), (.1, 2), (0., 3)], atol=1e-7)
    assert len(traces) == 1
    res = _stopped_and_resumed(loss, tmp_path, 4, 2, full, smoothing=sched)
    assert [h["smoothing_sigma"] for h in res.history] == [h["smoothing_sigma"]
                                                          for h in full.history]


def test_nonfinite_gradients_are_zeroed_and_nonfinite_losses_make_no_update():
    def loss(p, key):
        # a "diverged world" whose NaN reaches the gradient but is masked out of the loss value
        bad = jnp.sqrt(-p["k"])
        return jnp.sum((p["k"] - 2.0) ** 2) + 0.0 * jnp.where(True, 0.0, bad), {}

    res = run(loss, {"k": jnp.array(1.0)}, {"k": "identity"}, iterations=20, progress=False)
    assert float(res.params["k"]) == 1.0  # the NaN-carrying gradient was zeroed, not applied
    assert all(h["nonfinite_grad_entries"] == 1 and np.isfinite(h["loss"]) for h in res.history)

    def nan_loss(p, key):
        return jnp.nan * p["k"], {}

    res2 = run(nan_loss, {"k": jnp.array(1.5)}, {"k": "identity"}, iterations=5, progress=False)
    assert float(res2.params["k"]) == 1.5
    assert all(h["nonfinite_grad_entries"] == 1 for h in res2.history)


SCRIPT = textwrap.dedent(
    """
    import sys, time, jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)
    from armhand_jax.tune import run
    out, resume = sys.argv[1], sys.argv[2] == "1"
    def slow(x):
        time.sleep(0.03)
    def loss(p, key):
        jax.debug.callback(slow, p["k"])
        noise = jax.random.normal(key, (3,))
        return jnp.sum((p["k"] - 1.0 - 0.1 * noise) ** 2), {"diverged": 0.0}
    run(loss, {"k": jnp.array([3.0, 0.5, 2.0])}, {"k": "softplus"}, iterations=60, seed=7,
        out_dir=out, checkpoint_every=1, resume=resume, progress=False)
    print("DONE")
    """
)


def _final(out):
    with open(os.path.join(out, "checkpoint.pkl"), "rb") as f:
        ck = pickle.load(f)
    return ck


def test_tuning_killed_with_sigkill_resumes_to_the_same_result(tmp_path):
    a, b = str(tmp_path / "uninterrupted"), str(tmp_path / "killed")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", SCRIPT, a, "0"], env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0 and "DONE" in p.stdout, p.stderr[-2000:]

    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, b, "0"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    ck_path = os.path.join(b, "checkpoint.pkl")
    deadline = time.time() + 240
    while time.time() < deadline:
        if os.path.exists(ck_path):
            try:
                if _final(b)["iteration"] >= 10:
                    break
            except Exception:  # being replaced right now
                pass
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = _final(b)["iteration"]
    assert 10 <= killed_at < 60, killed_at

    p = subprocess.run([sys.executable, "-c", SCRIPT, b, "1"], env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0 and "DONE" in p.stdout, p.stderr[-2000:]
    ra, rb = _final(a), _final(b)
    assert ra["iteration"] == rb["iteration"] == 60
    np.testing.assert_array_equal(ra["raw"]["k"], rb["raw"]["k"])
    assert [h["loss"] for h in ra["history"]] == [h["loss"] for h in rb["history"]]
    tune_b = json.loads(open(os.path.join(b, "tune.json")).read())
    assert tune_b["resumed_from"] == killed_at


def test_the_best_evaluated_params_are_kept_when_a_step_overshoots(tmp_path):
    # loss a^2 from a = 0.1 with adam at learning rate 1: the first update jumps to about -0.9,
    # so the params evaluated first (iteration 0) stay the best, while the last ones do not
    def loss_fn(p, key):
        return jnp.sum(p["a"] ** 2), {}

    p0 = {"a": jnp.asarray(0.1)}
    spec = {"a": "identity"}
    r = run(loss_fn, p0, spec, iterations=4, optimizer=default_optimizer(1.0, 10.0),
            progress=False)
    assert r.best_iteration == 0
    np.testing.assert_allclose(float(r.params_best["a"]), 0.1, rtol=1e-6)
    np.testing.assert_allclose(r.best_loss, 0.01, rtol=1e-5)
    assert abs(float(r.params["a"])) > 0.3
    assert r.best_loss == min(h["loss"] for h in r.history)
    # kept across an interruption: stop after 2, resume to 4, the same best
    d = str(tmp_path / "run")
    run(loss_fn, p0, spec, iterations=4, optimizer=default_optimizer(1.0, 10.0),
        out_dir=d, checkpoint_every=1, stop_after=2, progress=False)
    r2 = run(loss_fn, p0, spec, iterations=4, optimizer=default_optimizer(1.0, 10.0),
             out_dir=d, checkpoint_every=1, resume=True, progress=False)
    assert r2.best_iteration == 0 and r2.resumed_from == 2
    np.testing.assert_allclose(float(r2.params_best["a"]), 0.1, rtol=1e-6)
    pj = json.load(open(tmp_path / "run" / "params.json"))
    assert pj["best_iteration"] == 0 and abs(pj["params_best"]["a"] - 0.1) < 1e-6


def test_backtracking_rejects_a_step_into_divergence_and_retakes_it_shorter(tmp_path):
    # a loss that "diverges" (a constant 1e6, zero gradient, as a batch of diverged worlds
    # scores) beyond a = 1.2: adam at learning rate 1 from a = 0 jumps to 1 (fine), then to
    # about 2 (diverged). Without backtracking adam's momentum carries it on through the flat
    # diverged region; with it the step is rejected and retaken from a = 1 at half the length.
    def loss_fn(p, key):
        a = p["a"]
        return jnp.where(a > 1.2, 1e6, (a - 3.0) ** 2), {}

    p0, spec = {"a": jnp.asarray(0.0)}, {"a": "identity"}
    opt = default_optimizer(1.0, 100.0)
    plain = run(loss_fn, p0, spec, iterations=6, optimizer=opt, progress=False)
    assert all(h["loss"] == 1e6 for h in plain.history[2:])
    assert "rejected" not in plain.history[0]
    bt = run(loss_fn, p0, spec, iterations=6, optimizer=opt, progress=False, backtrack=0.5)
    h = bt.history
    assert h[2]["rejected"] == 1 and h[2]["loss"] == 1e6 and h[2]["step_scale"] == 0.5
    assert h[0]["rejected"] == h[1]["rejected"] == 0
    # after the rejection every evaluated point is a finite loss below the diverged one,
    # ending near the edge of the stable region
    assert bt.best_loss < plain.best_loss
    assert 1.0 < float(bt.params_best["a"]) <= 1.2
    # the retaken step starts from the best params: their evaluated losses are finite again
    assert any(x["loss"] < 1e6 for x in h[3:])
    # killed after the rejection and resumed, the same history as the uninterrupted run
    d = str(tmp_path / "run")
    run(loss_fn, p0, spec, iterations=6, optimizer=opt, out_dir=d, checkpoint_every=1,
        stop_after=3, progress=False, backtrack=0.5)
    r2 = run(loss_fn, p0, spec, iterations=6, optimizer=opt, out_dir=d, checkpoint_every=1,
             resume=True, progress=False, backtrack=0.5)
    assert [x["loss"] for x in r2.history] == [x["loss"] for x in h]
    assert [x["step_scale"] for x in r2.history] == [x["step_scale"] for x in h]


def test_backtrack_factor_outside_the_unit_interval_is_refused():
    with pytest.raises(ConfigError, match="backtrack"):
        run(lambda p, k: (jnp.sum(p["a"] ** 2), {}), {"a": jnp.asarray(1.0)},
            {"a": "identity"}, iterations=1, progress=False, backtrack=1.5)


def test_a_weakly_typed_start_traces_the_gradient_once():
    # a start made from Python floats is weakly typed; the first update returns strong arrays,
    # which, without the loop's cast, re-traced (on a real rollout: re-compiled) the gradient
    traces = []

    def loss_fn(p, key):
        traces.append(1)
        return jnp.sum((p["a"] - 2.0) ** 2), {}

    run(loss_fn, {"a": jnp.asarray(0.5)}, {"a": "identity"}, iterations=4, progress=False)
    assert len(traces) == 1


def test_peak_device_memory_is_recorded_where_the_device_reports_it(tmp_path, monkeypatch):
    from armhand_jax.tune import loop

    def loss(p, key):
        return jnp.sum(p["k"] ** 2), {}

    # the CPU backend reports no memory statistics: the key is absent and the summary None
    run(loss, {"k": jnp.array([1.0])}, {"k": "log"}, iterations=2, out_dir=str(tmp_path / "a"),
        progress=False)
    tune = json.loads((tmp_path / "a" / "tune.json").read_text())
    assert tune["peak_memory_bytes"] is None
    assert all("peak_memory_bytes" not in h for h in tune["history"])

    class Dev:  # a GPU-like device whose high-water mark grows with each call
        calls = 0

        def memory_stats(self):
            Dev.calls += 1
            return {"peak_bytes_in_use": 1000 * Dev.calls, "bytes_in_use": 10}

    monkeypatch.setattr(loop.jax, "local_devices", lambda: [Dev(), Dev()])
    assert loop.peak_memory_bytes() == 2000  # the largest over the devices
    run(loss, {"k": jnp.array([1.0])}, {"k": "log"}, iterations=3, out_dir=str(tmp_path / "b"),
        progress=False)
    tune = json.loads((tmp_path / "b" / "tune.json").read_text())
    per_it = [h["peak_memory_bytes"] for h in tune["history"]]
    assert per_it == sorted(per_it) and len(set(per_it)) == 3
    assert tune["peak_memory_bytes"] == per_it[-1]


def test_a_step_into_more_diverged_worlds_is_rejected_even_where_its_loss_is_lower():
    # the 5x detuned start: the running worlds score above the constant a diverged world
    # counts with, so a step that makes every world diverge lowers the batch loss. Loss of a
    # 4-world batch at a: running worlds score 1e7 (a - 3)^2 / 9, and every world diverges
    # (each counted at 1e6) once a > 1.2.
    def loss_fn(p, key):
        a = p["a"]
        div = a > 1.2
        running = 1e7 * (a - 3.0) ** 2 / 9.0
        return jnp.where(div, 1e6, running), {"diverged": jnp.where(div, 4.0, 0.0)}

    p0, spec = {"a": jnp.asarray(0.0)}, {"a": "identity"}
    opt = default_optimizer(1.0, 100.0)
    by_loss = run(loss_fn, p0, spec, iterations=6, optimizer=opt, progress=False,
                  backtrack=0.5)
    assert by_loss.history[2]["loss"] == 1e6 and by_loss.history[2]["rejected"] == 0
    assert by_loss.history[2]["diverged"] == 4.0 and by_loss.best_loss == 1e6
    both = run(loss_fn, p0, spec, iterations=6, optimizer=opt, progress=False, backtrack=0.5,
               backtrack_diverged=0.2)
    h = both.history
    assert h[2]["rejected"] == 1 and h[2]["diverged"] == 4.0
    # the best params are those of a running batch, not the all-diverged one
    assert float(both.params_best["a"]) <= 1.2
    assert all(x["diverged"] == 0.0 for x in h if not x["rejected"])
    with pytest.raises(ConfigError, match="backtrack_diverged"):
        run(loss_fn, p0, spec, iterations=1, progress=False, backtrack=0.5,
            backtrack_diverged=-1.0)


def test_tree_norm_and_the_clip_stay_finite_where_the_squares_overflow():
    """float32 gradients above 1.8e19 (0.3 s closed loops of nearly unstable worlds): their
    squares overflow, so the plain norm is inf and optax's clip by it returns a zero step; the
    loop's norm and clip give the finite norm and the clipped direction."""
    import optax

    from armhand_jax.tune.loop import clip_by_global_norm, tree_norm

    big = {"a": jnp.asarray([1e20, -3e20], jnp.float32), "b": jnp.asarray(2e20, jnp.float32)}
    assert not np.isfinite(float(optax.tree_utils.tree_norm(big)))
    np.testing.assert_allclose(float(tree_norm(big)), np.sqrt(14.0) * 1e20, rtol=1e-6)
    per = {"a": jnp.asarray([[3e20, 4e20], [0.0, 0.0], [1.0, 2.0]], jnp.float32)}
    np.testing.assert_allclose(np.asarray(tree_norm(per, per_world=True)),
                               [5e20, 0.0, np.sqrt(5.0)], rtol=1e-6)
    assert float(tree_norm({"a": jnp.zeros(3)})) == 0.0
    assert not np.isfinite(float(tree_norm({"a": jnp.asarray([1.0, jnp.nan])})))

    ours, theirs = clip_by_global_norm(1.0), optax.clip_by_global_norm(1.0)
    small = {"a": jnp.asarray([0.3, -0.4], jnp.float32), "b": jnp.asarray(2.0, jnp.float32)}
    for g in (small, jax.tree.map(lambda x: 0.1 * x, small)):  # clipped, and left alone
        a, b = ours.update(g, ours.init(g))[0], theirs.update(g, theirs.init(g))[0]
        for k in g:
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    assert not np.any(np.asarray(theirs.update(big, theirs.init(big))[0]["a"]))  # zero step
    out = ours.update(big, ours.init(big))[0]
    np.testing.assert_allclose(np.asarray(out["a"]), np.array([1.0, -3.0]) / np.sqrt(14.0),
                               rtol=1e-5)
    np.testing.assert_allclose(float(tree_norm(out)), 1.0, rtol=1e-5)


def test_a_learning_rate_factor_takes_the_steps_of_adam_with_that_schedule(tmp_path):
    """``learning_rate_factor`` against optax's own schedule: adam at ``lr0`` with the update of
    iteration i times ``f_i`` takes the steps of ``optax.adam(lr0 * f_i)`` (no backtracking,
    where the optimizer's count is the iteration); a stopped and resumed run ends the same."""
    import optax

    from armhand_jax.tune.task import learning_rate_factor

    target = jnp.array([2.0, -1.0, 0.5])

    def loss(p, key):
        return jnp.sum((p["x"] - target) ** 2 * jnp.array([1.0, 4.0, 0.25])), {}

    n, lr0, lr1 = 12, 0.3, 0.03
    f = learning_rate_factor({"learning_rate": lr0, "learning_rate_end": lr1}, n)
    np.testing.assert_allclose([f(0), f(n - 1)], [1.0, lr1 / lr0], rtol=1e-12)
    start = {"x": jnp.zeros(3)}
    ours = run(loss, start, {"x": "identity"}, iterations=n, progress=False,
               optimizer=default_optimizer(lr0, 1.0), learning_rate_factor=f)
    sched = optax.exponential_decay(lr0, transition_steps=n - 1, decay_rate=lr1 / lr0)
    ref = run(loss, start, {"x": "identity"}, iterations=n, progress=False,
              optimizer=optax.chain(optax.clip_by_global_norm(1.0), optax.adam(sched)))
    const = run(loss, start, {"x": "identity"}, iterations=n, progress=False,
                optimizer=default_optimizer(lr0, 1.0))
    np.testing.assert_allclose(ours.params["x"], ref.params["x"], rtol=1e-5, atol=1e-6)
    assert not np.allclose(ours.params["x"], const.params["x"], atol=1e-3)  # the factor acts
    np.testing.assert_allclose([h["learning_rate_factor"] for h in ours.history],
                               [f(i) for i in range(n)])
    kw = dict(iterations=n, progress=False, optimizer=default_optimizer(lr0, 1.0),
              learning_rate_factor=f, out_dir=str(tmp_path), checkpoint_every=2)
    run(loss, start, {"x": "identity"}, stop_after=5, **kw)
    res = run(loss, start, {"x": "identity"}, resume=True, **kw)
    assert res.resumed_from == 5  # stop_after checkpoints where it stops
    np.testing.assert_array_equal(res.params["x"], ours.params["x"])


def test_a_learning_rate_end_is_checked_and_null_keeps_the_rate():
    from armhand_jax.tune.task import learning_rate_factor, tune_settings

    assert learning_rate_factor(tune_settings({})) is None
    s = tune_settings({"tune": {"learning_rate": 0.2, "learning_rate_end": 0.02,
                                "iterations": 3}})
    f = learning_rate_factor(s)
    np.testing.assert_allclose([f(0), f(1), f(2)], [1.0, 0.1 ** 0.5, 0.1], rtol=1e-12)
    for bad in (0.0, -0.1, "fast", True):
        with pytest.raises(ConfigError, match="tune.learning_rate_end"):
            tune_settings({"tune": {"learning_rate_end": bad}})


def test_backtrack_growth_lengthens_a_shortened_step_after_each_new_best(tmp_path):
    """``backtrack_growth``: a spike at a = 1 rejects the first full step (scale halved), and
    each later step that sets a new best grows the scale back by the factor, up to 1; without
    it the scale stays halved. The recorded scales follow that rule step by step, the grown
    run gets nearer the minimum at a = 3 in as many steps, and a resumed run ends the same."""

    def loss_fn(p, key):
        a = p["a"]
        return (a - 3.0) ** 2 + 1e3 * jnp.exp(-(((a - 1.0) / 0.1) ** 2)), {}

    p0, spec = {"a": jnp.asarray(0.0)}, {"a": "identity"}
    kw = dict(iterations=8, optimizer=default_optimizer(1.0, 100.0), progress=False,
              backtrack=0.5)
    plain = run(loss_fn, p0, spec, **kw)
    grown = run(loss_fn, p0, spec, backtrack_growth=2.0, **kw)
    for res, g in ((plain, 1.0), (grown, 2.0)):
        h, scale, best = res.history, 1.0, float("inf")
        for i, x in enumerate(h):
            if x["rejected"]:
                scale *= 0.5
            elif x["loss"] < best:
                scale = min(1.0, scale * g) if i > 0 else scale
                best = x["loss"]
            assert x["step_scale"] == pytest.approx(scale), (g, i)
        assert h[1]["rejected"] == 1  # the step onto the spike
    sp = [x["step_scale"] for x in plain.history]
    assert sp[2] == 0.5  # and it never grows back:
    assert all(b <= a for a, b in zip(sp[:-1], sp[1:], strict=True))
    assert grown.history[2]["step_scale"] == 1.0
    assert grown.best_loss < plain.best_loss
    kw2 = dict(kw, backtrack_growth=2.0, out_dir=str(tmp_path), checkpoint_every=3)
    run(loss_fn, p0, spec, stop_after=4, **kw2)
    again = run(loss_fn, p0, spec, resume=True, **kw2)
    assert again.resumed_from == 4
    np.testing.assert_array_equal(again.params["a"], grown.params["a"])
    for bad in (1.0, 0.5):
        with pytest.raises(ConfigError, match="backtrack_growth"):
            run(loss_fn, p0, spec, iterations=1, progress=False, backtrack=0.5,
                backtrack_growth=bad)


def test_a_backtrack_growth_in_a_config_is_checked_and_passed_on():
    from armhand_jax.tune.task import backtrack_args, tune_settings

    assert "backtrack_growth" not in backtrack_args(tune_settings({}))
    s = tune_settings({"tune": {"backtrack_growth": 1.5}})
    assert backtrack_args(s)["backtrack_growth"] == 1.5
    for bad in (1.0, 0.9, "2", True, float("inf")):
        with pytest.raises(ConfigError, match="tune.backtrack_growth"):
            tune_settings({"tune": {"backtrack_growth": bad}})


def test_gradient_switch_takes_the_second_gradient_from_its_iteration(tmp_path):
    """``gradient_switch = (n, exact)``: iterations before ``n`` step with the first loss
    function's gradient, those from ``n`` on with the second's; the values (and so the history's
    losses where the params agree) come from whichever is in use. With plain SGD the params
    follow the two gradients by hand, and a run stopped before the switch and resumed after it
    ends where the uninterrupted one does."""

    def exact(p, key):
        return (p["a"] - 3.0) ** 2, {}

    def damped(p, key):  # the same value, a tenth of the gradient
        a = p["a"]
        v = (a - 3.0) ** 2
        return 0.1 * v + jax.lax.stop_gradient(0.9 * v), {}

    p0, spec = {"a": jnp.asarray(0.0)}, {"a": "identity"}
    kw = dict(iterations=5, optimizer=optax.sgd(0.25), progress=False,
              gradient_switch=(2, exact))
    res = run(damped, p0, spec, **kw)
    assert [h["exact_gradient"] for h in res.history] == [0, 0, 1, 1, 1]
    a = 0.0
    for i, h in enumerate(res.history):
        assert h["loss"] == pytest.approx((a - 3.0) ** 2, rel=1e-6)
        g = 2.0 * (a - 3.0) * (1.0 if i >= 2 else 0.1)
        assert h["grad_norm"] == pytest.approx(abs(g), rel=1e-6)
        a -= 0.25 * g
    assert float(res.params["a"]) == pytest.approx(a, rel=1e-6)
    never = run(damped, p0, spec, **{**kw, "gradient_switch": None})
    assert "exact_gradient" not in never.history[0]
    assert abs(float(never.params["a"]) - 3.0) > abs(float(res.params["a"]) - 3.0)
    kw2 = dict(kw, out_dir=str(tmp_path), checkpoint_every=1)
    run(damped, p0, spec, stop_after=1, **kw2)
    again = run(damped, p0, spec, resume=True, **kw2)
    assert again.resumed_from == 1
    np.testing.assert_array_equal(again.params["a"], res.params["a"])
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="gradient_horizon_until"):
            run(damped, p0, spec, iterations=1, progress=False, gradient_switch=(bad, exact))


def test_a_gradient_horizon_until_in_a_config_is_checked_and_gives_the_exact_loss(monkeypatch):
    from armhand_jax.config import load_config
    from armhand_jax.tune.task import TuneTask, build, tune_settings

    assert tune_settings({})["gradient_horizon_until"] is None
    for tune, match in (({"gradient_horizon_until": 3}, "needs tune.gradient_horizon"),
                        ({"gradient_horizon": 0.02, "gradient_horizon_until": -1}, ">= 0"),
                        ({"gradient_horizon": 0.02, "gradient_horizon_until": 2.5}, ">= 0"),
                        ({"gradient_horizon": 0.02, "gradient_horizon_until": True}, ">= 0")):
        with pytest.raises(ConfigError, match="tune.gradient_horizon_until: .*" + match):
            tune_settings({"tune": tune})
    cfg = "configs/ch4_regrasp.yaml"
    assert build(load_config(cfg, ["tune.worlds=2", "tune.gradient_horizon=0.02"])
                 ).gradient_switch() is None
    task = build(load_config(cfg, ["tune.worlds=2", "tune.gradient_horizon=0.02",
                                   "tune.gradient_horizon_until=4"]))
    decays = []
    monkeypatch.setattr(TuneTask, "loss_fn",
                        lambda self, mesh=None: decays.append(self.engine.cfg.gradient_decay)
                        or "loss")
    n, fn = task.gradient_switch()
    assert (n, fn, decays) == (4, "loss", [1.0])
    assert task.engine.cfg.gradient_decay < 1.0  # the task itself stays damped


def test_the_normalized_optimizer_steps_a_fixed_length_along_the_gradient():
    """``tune.optimizer: normalized``: every step is ``learning_rate`` long (global norm over
    the leaves) and points along the negative gradient; a zero gradient makes no step."""
    from armhand_jax.tune.loop import default_optimizer as make
    from armhand_jax.tune.task import tune_settings

    opt = make(0.3, kind="normalized")
    p = {"a": jnp.array([1.0, -2.0]), "b": jnp.array(0.5)}
    g = {"a": jnp.array([3.0, 0.0]), "b": jnp.array(-4.0)}
    state = opt.init(p)
    u, state = opt.update(g, state, p)
    np.testing.assert_allclose(u["a"], [-0.3 * 3 / 5, 0.0], rtol=1e-6)
    np.testing.assert_allclose(u["b"], 0.3 * 4 / 5, rtol=1e-6)
    huge = jax.tree.map(lambda x: 1e25 * x, g)  # the norm of these overflows a plain sum
    u2, _ = opt.update(huge, state, p)
    np.testing.assert_allclose(u2["a"], u["a"], rtol=1e-5)
    z, _ = opt.update(jax.tree.map(jnp.zeros_like, g), state, p)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(z))

    def loss_fn(q, key):
        return jnp.sum((q["a"] - 3.0) ** 2), {}

    res = run(loss_fn, {"a": jnp.array([0.0, 0.0])}, {"a": "identity"}, iterations=4,
              optimizer=make(0.5, kind="normalized"), progress=False)
    a = np.array([0.0, 0.0])
    for h in res.history:
        assert h["loss"] == pytest.approx(float(np.sum((a - 3.0) ** 2)), rel=1e-6)
        a = a + 0.5 * np.array([1.0, 1.0]) / np.sqrt(2.0)
    assert tune_settings({})["optimizer"] == "adam"
    assert tune_settings({"tune": {"optimizer": "normalized"}})["optimizer"] == "normalized"
    with pytest.raises(ConfigError, match="tune.optimizer: expected one of adam, normalized"):
        tune_settings({"tune": {"optimizer": "sgd"}})
    with pytest.raises(ConfigError, match="tune.optimizer"):
        make(0.1, kind="lbfgs")


def test_normalized_momentum_adds_up_agreeing_steps_and_cancels_a_zigzag():
    """``tune.momentum: beta`` with ``normalized``: the step is ``lr * t_n`` with ``t_n = u_n +
    beta t_{n-1}`` on the unit gradients; the same gradient every step gives lengths ``lr (1 +
    beta + ... + beta^n)``, a component that flips sign every step shrinks to ``lr (1 - beta +
    beta^2 ...)``. Only with ``normalized``; beta must be in [0, 1)."""
    from armhand_jax.tune.loop import default_optimizer as make
    from armhand_jax.tune.task import tune_settings

    beta, lr = 0.5, 0.2
    opt = make(lr, kind="normalized", momentum=beta)
    p = {"a": jnp.zeros(2)}
    state = opt.init(p)
    along, across = [], []
    for n in range(6):  # a valley along x0 (always +), the gradient zigzags in x1
        g = {"a": jnp.array([3.0, 4.0 * (-1.0) ** n])}
        u, state = opt.update(g, state, p)
        along.append(-float(u["a"][0]))
        across.append(-float(u["a"][1]))
    t_along = t_across = 0.0
    for n in range(6):
        t_along = 0.6 + beta * t_along
        t_across = 0.8 * (-1.0) ** n + beta * t_across
        assert along[n] == pytest.approx(lr * t_along, rel=1e-5)
        assert across[n] == pytest.approx(lr * t_across, rel=1e-5)
    assert along[-1] > 1.9 * along[0] and abs(across[-1]) < 0.7 * abs(across[0])
    u0, _ = make(lr, kind="normalized", momentum=0.0).update(
        {"a": jnp.array([3.0, 4.0])}, make(lr, kind="normalized").init(p), p)
    np.testing.assert_allclose(u0["a"], [-lr * 0.6, -lr * 0.8], rtol=1e-6)
    assert tune_settings({})["momentum"] is None
    assert tune_settings({"tune": {"optimizer": "normalized", "momentum": 0.9}})["momentum"] == 0.9
    with pytest.raises(ConfigError, match="tune.momentum: only with tune.optimizer normalized"):
        tune_settings({"tune": {"momentum": 0.9}})
    for bad in (1.0, -0.1, True, "0.5"):
        with pytest.raises(ConfigError, match=r"tune.momentum: expected a factor in \[0, 1\)"):
            tune_settings({"tune": {"optimizer": "normalized", "momentum": bad}})
    with pytest.raises(ConfigError, match="tune.momentum"):
        make(lr, kind="adam", momentum=0.5)


def test_preconditioned_steps_follow_the_formula_and_turn_along_a_zigzagging_valley():
    """``tune.optimizer: preconditioned``: the direction is ``(C + floor I)^-power u_n``
    scaled to the learning rate, ``C`` the decayed sum of ``y y^T`` over the changes ``y =
    u_n - u_{n-1}`` of the unit gradient. The first step is the normalised gradient's; where
    the gradient flips across a valley from step to step the step turns along its floor."""
    from armhand_jax.tune.loop import default_optimizer as make

    lr, floor, decay, power = 0.2, 0.1, 0.9, 1.0
    opt = make(lr, kind="preconditioned",
               precondition={"floor": floor, "decay": decay, "power": power})
    p = {"a": jnp.zeros(2), "b": jnp.zeros(())}
    state = opt.init(p)
    C, u_prev = np.zeros((3, 3)), None
    along = []
    for n in range(5):  # the floor along x0 (always +), a zigzag in x1, nothing in b
        g = {"a": jnp.array([1.0, 6.0 * (-1.0) ** n]), "b": jnp.array(0.0)}
        step, state = opt.update(g, state, p)
        v = np.array([1.0, 6.0 * (-1.0) ** n, 0.0])
        u = v / np.linalg.norm(v)
        if u_prev is not None:
            C = decay * C + np.outer(u - u_prev, u - u_prev)
        u_prev = u
        lam, Q = np.linalg.eigh(C)
        d = Q @ ((np.clip(lam, 0, None) + floor) ** -power * (Q.T @ u))
        want = -lr * d / np.linalg.norm(d)
        got = np.concatenate([np.asarray(step["a"]), np.asarray(step["b"])[None]])
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
        assert np.linalg.norm(got) == pytest.approx(lr, rel=1e-5)
        along.append(abs(got[0]) / lr)
    assert along[0] == pytest.approx(1 / np.sqrt(37), rel=1e-5)  # the normalised gradient
    assert along[-1] > 0.9  # after the flips: mostly along the floor (x0)
    zero, _ = opt.update({"a": jnp.zeros(2), "b": jnp.array(0.0)}, opt.init(p), p)
    assert all(bool(jnp.all(x == 0)) for x in jax.tree.leaves(zero))
    # entries whose squares overflow float32 still give a step of the learning rate
    huge, _ = opt.update({"a": jnp.array([3e20, 4e20], jnp.float32),
                          "b": jnp.array(0.0, jnp.float32)}, opt.init(p), p)
    np.testing.assert_allclose(np.asarray(huge["a"]), [-lr * 0.6, -lr * 0.8], rtol=1e-5)


def test_preconditioned_descends_a_narrow_valley_that_normalized_steps_zigzag_across():
    """The loop on ``f = 100 (x0 - x1)^2 + (x0 + x1 - 6)^2 / 10`` (a valley along x0 = x1,
    its minimum at (3, 3)) from (-1, 1), steps of lr 0.3 with backtracking: the normalised
    gradient zigzags across the valley's walls, the preconditioned steps go down its floor;
    both runs resume from a checkpoint to the uninterrupted result."""

    def loss_fn(params, key):
        del key
        x0, x1 = params["x"][0], params["x"][1]
        return 100.0 * (x0 - x1) ** 2 + (x0 + x1 - 6.0) ** 2 / 10.0, {}

    p0 = {"x": jnp.array([-1.0, 1.0])}
    spec = {"x": "identity"}
    best = {}
    for kind in ("normalized", "preconditioned"):
        r = run(loss_fn, p0, spec, iterations=30, optimizer=default_optimizer(0.3, kind=kind),
                backtrack=0.5, backtrack_growth=2.0, progress=False)
        best[kind] = r.best_loss
    assert best["preconditioned"] < 0.1 * best["normalized"], best
    assert best["preconditioned"] < 0.05 and best["normalized"] > 0.5, best


def test_preconditioned_resumes_to_the_uninterrupted_result(tmp_path):
    """The preconditioner's state (``C`` and the last unit gradient) checkpoints with the
    loop: a run stopped after 4 iterations and resumed ends where an uninterrupted one does."""

    def loss_fn(params, key):
        del key
        x = params["x"]
        return 100.0 * (x[0] - x[1]) ** 2 + (x[0] + x[1] - 6.0) ** 2 / 10.0 + x[2] ** 2, {}

    p0 = {"x": jnp.array([-1.0, 1.0, 0.5])}
    kw = dict(iterations=9, backtrack=0.5, backtrack_growth=2.0, progress=False,
              checkpoint_every=2)
    mk = lambda: default_optimizer(0.3, kind="preconditioned", momentum=0.3)  # noqa: E731
    full = run(loss_fn, p0, {"x": "identity"}, optimizer=mk(), **kw)
    run(loss_fn, p0, {"x": "identity"}, optimizer=mk(), out_dir=str(tmp_path), stop_after=4,
        **kw)
    resumed = run(loss_fn, p0, {"x": "identity"}, optimizer=mk(), out_dir=str(tmp_path),
                  resume=True, **kw)
    assert resumed.resumed_from == 4
    np.testing.assert_array_equal(np.asarray(resumed.params["x"]), np.asarray(full.params["x"]))
    assert resumed.best_loss == full.best_loss


def test_precondition_settings_are_checked_and_named():
    from armhand_jax.tune.task import tune_settings

    pc = tune_settings({"tune": {"optimizer": "preconditioned"}})["precondition"]
    assert pc == {"floor": 0.1, "decay": 0.9, "power": 1.0}
    pc = tune_settings({"tune": {"optimizer": "preconditioned",
                                 "precondition": {"floor": 0.3, "power": 0.5}}})["precondition"]
    assert pc == {"floor": 0.3, "decay": 0.9, "power": 0.5}
    assert tune_settings({})["precondition"] is None
    with pytest.raises(ConfigError, match="tune.precondition: only with tune.optimizer "
                                          "preconditioned, not 'normalized'"):
        tune_settings({"tune": {"optimizer": "normalized", "precondition": {"floor": 0.3}}})
    with pytest.raises(ConfigError, match="tune.precondition.flor: unknown key; valid keys: "
                                          "floor, decay, power"):
        tune_settings({"tune": {"optimizer": "preconditioned", "precondition": {"flor": 1}}})
    for k, bad in (("decay", 0.0), ("decay", 1.5), ("floor", 0.0), ("power", -1.0),
                   ("floor", True), ("floor", float("nan"))):
        with pytest.raises(ConfigError, match=f"tune.precondition.{k}: expected"):
            tune_settings({"tune": {"optimizer": "preconditioned", "precondition": {k: bad}}})
    with pytest.raises(ConfigError, match="tune.precondition: expected a mapping"):
        tune_settings({"tune": {"optimizer": "preconditioned", "precondition": 0.1}})
    assert tune_settings({"tune": {"optimizer": "preconditioned", "momentum": 0.5}})[
        "momentum"] == 0.5
    from armhand_jax.tune.task import optimizer_from

    s = tune_settings({"tune": {"optimizer": "preconditioned", "learning_rate": 0.2,
                                "precondition": {"floor": 0.5, "power": 0.5}}})
    opt, p = optimizer_from(s), {"a": jnp.zeros(2)}
    state = opt.init(p)
    _, state = opt.update({"a": jnp.array([3.0, 4.0])}, state, p)
    step, _ = opt.update({"a": jnp.array([3.0, -4.0])}, state, p)
    y = np.array([0.0, -1.6])  # the change of the unit gradient
    lam, Q = np.linalg.eigh(np.outer(y, y))
    d = Q @ ((lam + 0.5) ** -0.5 * (Q.T @ np.array([0.6, -0.8])))
    np.testing.assert_allclose(np.asarray(step["a"]), -0.2 * d / np.linalg.norm(d), rtol=1e-5)
