"""Sharding the world batch: identical results on 4 forced CPU devices (issue 9, part 2)."""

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
    print("SHARDING-OK")
    """
)


def test_sharded_rollout_and_gradient_equal_single_device_on_four_cpu_devices(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "SHARDING-OK" in p.stdout


def test_world_mesh_refuses_more_devices_than_present():
    from armhand_jax.errors import InputError
    from armhand_jax.parallel import world_mesh

    with pytest.raises(InputError, match="choose 1 to"):
        world_mesh(10_000)
