"""Sharding the world batch: identical results on 4 forced CPU devices (issue 9, part 2):
the library's map over worlds, and ``armhand simulate`` / ``armhand tune`` with ``--devices``."""

import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np, mujoco
    jax.config.update("jax_enable_x64", True)
    from mujoco import mjx
    from armhand_jax.parallel import map_worlds, world_mesh, shard_worlds
    assert len(jax.devices()) == 4, jax.devices()
    xml = '''<mujoco><option timestep="0.002"/><worldbody>
      <body name="l1"><joint name="j1" type="hinge" axis="0 1 0" damping="0.1"/>
        <geom type="capsule" size=".02" fromto="0 0 0 .3 0 0" mass="1"/>
        <body name="l2" pos=".3 0 0"><joint name="j2" type="hinge" axis="0 1 0"/>
          <geom type="capsule" size=".02" fromto="0 0 0 .2 0 0" mass=".5"/></body></body>
    </worldbody></mujoco>'''
    mx = mjx.put_model(mujoco.MjModel.from_xml_string(xml), impl="jax")

    def rollout(gain, q0):
        d = mjx.make_data(mx).replace(qpos=q0)
        def body(d, _):
            d = d.replace(ctrl=jnp.zeros(0), qfrc_applied=-gain * d.qpos)
            d = mjx.step(mx, d)
            return d, d.qpos
        _, qs = jax.lax.scan(body, d, None, length=20)
        return qs

    gains = jnp.linspace(0.5, 2.0, 8)
    q0 = jnp.stack([jnp.array([0.1 * i, -0.05 * i]) for i in range(8)])
    ref = jax.jit(jax.vmap(rollout, in_axes=(None, 0)))(1.3, q0)
    mesh = world_mesh(4)
    out = jax.jit(map_worlds(rollout, mesh, in_axes=(None, 0)))(1.3, shard_worlds(q0, mesh))
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-12, atol=1e-12)
    assert len(out.sharding.device_set) == 4

    def loss(g):
        qs = map_worlds(rollout, mesh, in_axes=(None, 0))(g, shard_worlds(q0, mesh))
        return jnp.mean(qs[:, -1] ** 2)
    def loss_ref(g):
        return jnp.mean(jax.vmap(rollout, in_axes=(None, 0))(g, q0)[:, -1] ** 2)
    g1 = jax.jit(jax.grad(loss))(1.3); g0 = jax.jit(jax.grad(loss_ref))(1.3)
    np.testing.assert_allclose(float(g1), float(g0), rtol=1e-10)
    assert abs(float(g0)) > 1e-6
    try:
        map_worlds(rollout, mesh, in_axes=(None, 0))(1.3, q0[:6])
    except Exception as e:
        assert "multiple of the number of devices (4)" in str(e), e
    else:
        raise AssertionError("a batch of 6 on 4 devices must be refused")
    # tuning iterations (armhand_jax.tune.run) over 3 worlds padded to 4 devices
    from armhand_jax.parallel import map_worlds_padded
    from armhand_jax.tune import run as tune_run
    def decay(g, x):  # a cheap one-world rollout (the MJX one is checked above)
        return jax.lax.scan(lambda c, _: (c - 0.01 * g * c * c, c), x, None, length=20)[1]
    def make_loss(m):
        f = map_worlds_padded(decay, m, in_axes=(None, 0))
        def loss(p, key):
            qs = f(p["gain"], q0[1:4] + 0.01 * jax.random.normal(key, (3, 2)))
            return jnp.mean(qs[:, -1] ** 2), {"q_end": jnp.mean(qs[:, -1, 0])}
        return loss
    res = [tune_run(make_loss(m), {"gain": jnp.asarray(1.3)}, {"gain": "identity"},
                    iterations=2, progress=False) for m in (mesh, None)]
    np.testing.assert_allclose(float(res[0].params["gain"]), float(res[1].params["gain"]),
                               rtol=1e-12)
    assert abs(float(res[1].params["gain"]) - 1.3) > 1e-3
    for h4, h1 in zip(res[0].history, res[1].history):
        np.testing.assert_allclose([h4["loss"], h4["grad_norm"], h4["q_end"]],
                                   [h1["loss"], h1["grad_norm"], h1["q_end"]], rtol=1e-10)
    print("SHARDING-OK")
    """
)


@pytest.mark.slow  # 68 s on 2 cores; the four-device tune iteration stays in the default suite
def test_sharded_rollout_and_gradient_equal_single_device_on_four_cpu_devices(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                       timeout=1800)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "SHARDING-OK" in p.stdout


def test_world_mesh_refuses_more_devices_than_present():
    from armhand_jax.errors import InputError
    from armhand_jax.parallel import world_mesh

    with pytest.raises(InputError, match="choose 1 to"):
        world_mesh(10_000)


CLI_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    import jax, numpy as np
    jax.config.update("jax_compilation_cache_dir", sys.argv[2])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from armhand_jax import cli
    assert len(jax.devices()) == 4, jax.devices()
    out, cfg, what = sys.argv[1], sys.argv[3], sys.argv[4]
    # 3 randomized worlds: padded to 4 on 4 devices (a copy of world 3, dropped)
    common = ["--worlds", "3", "--duration", "0.004", "--x64", "--no-progress", "--set",
              "randomize.enabled=true", "--set", "output.log_every=1", "--set",
              "controller=pd_hold"]
    if what == "simulate":
        for d in ("4", "1"):
            assert cli.main(["simulate", cfg, "--devices", d, "--out", f"{out}/sim{d}",
                             "--fast-compile", "--set", "output.plots=false", *common]) == 0
        m4 = json.load(open(f"{out}/sim4/metrics.json"))
        assert m4["devices"] == 4 and m4["timing"]["padded_worlds"] == 4
        assert m4["n_worlds"] == 3
        a, b = np.load(f"{out}/sim4/trajectory.npz"), np.load(f"{out}/sim1/trajectory.npz")
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            assert a[k].shape == b[k].shape, (k, a[k].shape, b[k].shape)
            assert k == "t" or a[k].shape[0] == 3, (k, a[k].shape)
            np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-9, err_msg=k)
        # the randomized worlds differ (the comparison is not of three copies of one world)
        assert np.ptp(a["qd"][:, -1], axis=0).max() > 1e-9
        # more devices than present: a clear error before anything runs
        assert cli.main(["simulate", cfg, "--devices", "8", "--out", f"{out}/bad",
                         *common]) == 2
    else:
        for d in ("4", "1"):
            assert cli.main(["tune", cfg, "--devices", d, "--out", f"{out}/tune{d}",
                             "--iterations", "1", "--set", "tune.loss.joint.weight=1",
                             *common]) == 0
        t4, t1 = (json.load(open(f"{out}/tune{d}/tune.json")) for d in "41")
        assert t4["devices"] == 4 and t1["devices"] == 1
        h4, h1 = t4["history"][0], t1["history"][0]
        np.testing.assert_allclose(h4["loss"], h1["loss"], rtol=1e-9)
        np.testing.assert_allclose(h4["grad_norm"], h1["grad_norm"], rtol=1e-7)
        assert h1["grad_norm"] > 0 and h1["nonfinite_grad_entries"] == 0
        p4, p1 = (json.load(open(f"{out}/tune{d}/params.json")) for d in "41")
        for k in p1["params"]:
            np.testing.assert_allclose(p4["params"][k], p1["params"][k], rtol=1e-9, atol=1e-12)
            assert not np.allclose(p1["params"][k], p1["params_initial"][k]), k  # it moved
    print("CLI-SHARDING-OK")
    """
)


def _run_cli_script(tmp_path, what):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run([sys.executable, "-c", CLI_SCRIPT, str(tmp_path),
                        os.path.join(root, ".jax_cache"),
                        os.path.join(root, "configs", "ch4_regrasp.yaml"), what],
                       env=env, capture_output=True, text=True, timeout=3600)
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-4000:])
    assert "CLI-SHARDING-OK" in p.stdout
    return p


@pytest.mark.slow  # 110 s on 2 cores; the sharded rollout and gradient test stays in CI
def test_simulate_on_four_devices_gives_the_single_device_trajectory(tmp_path):
    """``armhand simulate --devices 4`` on 3 randomized worlds of the planar world (padded to
    4) writes the trajectory of ``--devices 1``; ``--devices 8`` on 4 is refused."""
    p = _run_cli_script(tmp_path, "simulate")
    assert "choose 1 to 4" in p.stderr


@pytest.mark.slow
def test_a_tune_iteration_on_four_devices_equals_one_device(tmp_path):
    """One ``armhand tune`` iteration (pd_hold gains, joint-error loss, 3 randomized worlds):
    loss, gradient norm and updated gains on 4 devices equal those on 1. Slow: the gradient of
    the closed loop compiles for about 10-20 min per device count on a 2-core CPU (the loop
    level is checked in CI by the tune-loop test above)."""
    _run_cli_script(tmp_path, "tune")


MULTIHOST_SCRIPT = textwrap.dedent(
    """
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    from armhand_jax.parallel import (initialize_distributed, map_worlds_padded, pad_worlds,
                                      place, to_host, world_mesh)
    assert initialize_distributed()  # JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID
    import jax.numpy as jnp, numpy as np
    assert jax.process_count() == 2 and len(jax.devices()) == 4 and len(jax.local_devices()) == 2
    mesh = world_mesh(None)  # spans both processes' devices

    def f(g, x):
        def body(c, _):
            c = c - 0.01 * g * c * c
            return c, c
        return jax.lax.scan(body, x, None, length=10)[1]

    x = np.arange(1.0, 7.0).reshape(3, 2)
    ref = jax.vmap(f, in_axes=(None, 0))(1.3, x)
    out = to_host(jax.jit(map_worlds_padded(f, mesh, (None, 0)))(1.3, x))
    np.testing.assert_allclose(out, np.asarray(ref), rtol=1e-12)
    g, xs = place(pad_worlds((jnp.asarray(1.3), x), (None, 0), 4), (None, 0), mesh)
    assert not xs.is_fully_addressable
    out = to_host(jax.jit(map_worlds_padded(f, mesh, (None, 0)))(g, xs))[:3]
    np.testing.assert_allclose(out, np.asarray(ref), rtol=1e-12)
    loss = lambda g: jnp.mean(map_worlds_padded(f, mesh, (None, 0))(g, x)[:, -1] ** 2)
    loss_ref = lambda g: jnp.mean(jax.vmap(f, in_axes=(None, 0))(g, x)[:, -1] ** 2)
    np.testing.assert_allclose(float(jax.jit(jax.grad(loss))(1.3)),
                               float(jax.grad(loss_ref)(1.3)), rtol=1e-12)
    print("MULTIHOST-OK", jax.process_index())
    """
)


def test_two_processes_through_initialize_distributed_map_and_reduce_over_all_devices():
    """Two processes of 2 CPU devices each, started with the usual environment
    (JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID): a mesh over the 4 devices
    of both, the padded map, the host gather and a gradient equal the one-process vmap."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = []
    for i in range(2):
        env = dict(os.environ)
        env.update(XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
                   JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                   JAX_PROCESS_ID=str(i))
        procs.append(subprocess.Popen([sys.executable, "-c", MULTIHOST_SCRIPT], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = [p.communicate(timeout=600) for p in procs]
    for i, (p, (out, err)) in enumerate(zip(procs, outs, strict=True)):
        assert p.returncode == 0, err[-3000:]
        assert f"MULTIHOST-OK {i}" in out
