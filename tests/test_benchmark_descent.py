"""``benchmarks/descent.py``: the loss along the normalised negative gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from bench import load_benchmark

from armhand_jax.errors import ConfigError


@pytest.fixture(scope="module")
def descent():
    return load_benchmark("descent")


def _loss(p, key):
    return jnp.sum((p["k"] - 1.0) ** 2) + 4.0 * p["c"] ** 2, {"term": p["c"]}


def test_direction_losses_follow_the_normalised_negative_gradient(descent):
    p = {"k": jnp.array([0.0, 3.0]), "c": jnp.array(0.5)}
    key = jax.random.PRNGKey(0)
    g = jax.grad(lambda q: _loss(q, key)[0])(p)
    steps = [0.0, 1e-3, 1e-2, 0.1]
    losses, n = descent.direction_losses(_loss, p, g, steps, key)
    flat = np.concatenate([np.ravel(g["k"]), np.ravel(g["c"])])
    assert n == pytest.approx(np.linalg.norm(flat), rel=1e-6)
    for h, lo in zip(steps, losses, strict=True):
        q = {k: p[k] - h * g[k] / n for k in p}
        np.testing.assert_allclose(lo, _loss(q, key)[0], rtol=1e-6)
    assert losses[0] == pytest.approx(float(_loss(p, key)[0]), rel=1e-6)
    assert np.all(np.diff(losses) < 0)  # the true gradient points downhill
    up, _ = descent.direction_losses(_loss, p, jax.tree.map(lambda x: -x, g), steps, key)
    assert np.all(np.diff(up) > 0)  # and its negative uphill
    zero, nz = descent.direction_losses(_loss, p, jax.tree.map(jnp.zeros_like, g), steps, key)
    assert nz == 0.0
    np.testing.assert_allclose(zero, losses[0], rtol=1e-6)


def test_cosines_between_named_gradients(descent):
    c = descent.cosines({"a": {"x": np.array([1.0, 0.0])}, "b": {"x": np.array([1.0, 1.0])},
                         "c": {"x": np.array([-2.0, 0.0])}})
    assert c["a/b"] == pytest.approx(2 ** -0.5)
    assert c["a/c"] == pytest.approx(-1.0)
    assert set(c) == {"a/b", "a/c", "b/c"}


def test_variants_take_gradient_only_overrides(descent):
    assert descent.parse_variant("exact:tune.world_clip=null") == (
        "exact", ["tune.world_clip=null"])
    assert descent.parse_variant("base:") == ("base", [])
    assert descent.parse_variant("d:tune.gradient_horizon=0.02, tune.world_clip=null") == (
        "d", ["tune.gradient_horizon=0.02", "tune.world_clip=null"])
    with pytest.raises(ConfigError, match="not a gradient-only override; valid keys: "
                                          "tune.smoothing, tune.gradient_horizon"):
        descent.parse_variant("bad:sim.iterations=8")
    with pytest.raises(ConfigError, match="expected NAME:KEY=VALUE"):
        descent.parse_variant("no-colon")
