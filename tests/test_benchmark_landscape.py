"""``benchmarks/landscape.py``: the loss along the segment between two params sets."""

import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from bench import load_benchmark

from armhand_jax.errors import ConfigError


@pytest.fixture(scope="module")
def landscape():
    return load_benchmark("landscape")


def _loss(p, key):
    """A loss of two leaves with a key-dependent offset and a non-scalar aux entry."""
    off = jax.random.normal(key, ())
    v = jnp.sum((p["k"] - 1.0) ** 2) + (p["c"] - off) ** 2
    return v, {"term_k": jnp.sum(p["k"] ** 2), "per_world": jnp.zeros(3)}


def test_line_losses_are_the_loss_at_the_interpolated_params(landscape):
    pa = {"k": jnp.array([0.0, 2.0]), "c": jnp.array(3.0)}
    pb = {"k": jnp.array([1.0, 1.0]), "c": jnp.array(-1.0)}
    key = jax.random.PRNGKey(7)
    alphas = np.array([-0.5, 0.0, 0.25, 1.0, 1.5])
    losses, aux = landscape.line_losses(_loss, pa, pb, alphas, key)
    for a, lo, tk in zip(alphas, losses, aux["term_k"], strict=True):
        p = {n: (1 - a) * pa[n] + a * pb[n] for n in pa}
        want, waux = _loss(p, key)
        np.testing.assert_allclose(lo, want, rtol=1e-6)
        np.testing.assert_allclose(tk, waux["term_k"], rtol=1e-6)
    assert set(aux) == {"term_k"}  # only the scalar entries
    # the ends are the endpoints' own losses
    np.testing.assert_allclose(losses[1], _loss(pa, key)[0], rtol=1e-6)
    np.testing.assert_allclose(losses[3], _loss(pb, key)[0], rtol=1e-6)


def test_endpoint_names_the_valid_methods(landscape):
    task = types.SimpleNamespace(start={"k": jnp.zeros(2)})
    res = {"methods": {"cma_es": {"params": {"k": [1.0, 2.0]}},
                       "gradient": {"params": {"q": [1.0]}}}}
    assert landscape._endpoint("start", res, task, "r.json") is task.start
    np.testing.assert_array_equal(landscape._endpoint("cma_es", res, task, "r.json")["k"],
                                  [1.0, 2.0])
    with pytest.raises(ConfigError, match="valid: start, cma_es, gradient"):
        landscape._endpoint("cmaes", res, task, "r.json")
    with pytest.raises(ConfigError, match="not the tuned params"):
        landscape._endpoint("gradient", res, task, "r.json")


def test_replot_draws_a_file_of_segments(landscape, tmp_path):
    seg = {"a": "start", "b": "cma_es", "alphas": [-0.1, 0.0, 0.5, 1.0, 1.1],
           "losses": [5.0, 4.0, 2.0, 1.0, 3.0], "config": "configs/x.yaml", "worlds": 1,
           "duration_s": 0.1, "device_kind": "cpu"}
    f = tmp_path / "segments.json"
    f.write_text(json.dumps({"note": "two", "segments": [seg, {**seg, "a": "gradient"}]}))
    png = tmp_path / "out.png"
    landscape.main(["--replot", str(f), "--plot", str(png)])
    assert png.stat().st_size > 1000
    with pytest.raises(SystemExit):  # --replot without --plot
        landscape.main(["--replot", str(f)])
