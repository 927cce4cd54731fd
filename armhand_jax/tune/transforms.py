"""Parameter transforms for tuning: optimise unconstrained leaves, run the constrained gains.

A *transform spec* is a pytree with the structure of the params whose leaves are names:

- ``"log"``: positive gains, ``value = exp(raw)`` (scale-free steps, right for gains that span
  orders of magnitude such as K_d = 900 and k_fc = 30);
- ``"softplus"``: positive, ``value = log(1 + exp(raw))``; near-linear for large values;
- ``"unit"``: in (0, 1), ``value = sigmoid(raw)`` (rates, ratios);
- ``"identity"``: unconstrained.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from armhand_jax.errors import ConfigError

TRANSFORMS = ("log", "softplus", "unit", "identity")


def _fwd(name: str, raw):
    if name == "log":
        return jnp.exp(raw)
    if name == "softplus":
        return jax.nn.softplus(raw)
    if name == "unit":
        return jax.nn.sigmoid(raw)
    if name == "identity":
        return raw
    raise ConfigError(f"unknown parameter transform {name!r}; valid: {', '.join(TRANSFORMS)}")


def _inv(name: str, value):
    value = jnp.asarray(value)
    if name == "log":
        _check_positive(value, name)
        return jnp.log(value)
    if name == "softplus":
        _check_positive(value, name)
        return value + jnp.log(-jnp.expm1(-value))
    if name == "unit":
        return jnp.log(value) - jnp.log1p(-value)
    if name == "identity":
        return value
    raise ConfigError(f"unknown parameter transform {name!r}; valid: {', '.join(TRANSFORMS)}")


def _check_positive(value, name):
    try:
        bad = bool(jnp.any(value <= 0))
    except jax.errors.ConcretizationTypeError:
        return
    if bad:
        raise ConfigError(f"transform {name!r} needs positive values, got {value}")


def _map(fn, spec: Any, tree: Any):
    return jax.tree.map(lambda s, x: fn(s, x), spec, tree, is_leaf=lambda s: isinstance(s, str))


def constrain(raw: Any, spec: Any) -> Any:
    """Unconstrained leaves -> gains, leaf by leaf as ``spec`` names."""
    return _map(_fwd, spec, raw)


def unconstrain(params: Any, spec: Any) -> Any:
    """Gains -> unconstrained leaves (inverse of :func:`constrain`)."""
    return _map(_inv, spec, params)


def uniform_spec(params: Any, name: str = "log") -> Any:
    """A spec giving every leaf of ``params`` the same transform."""
    return jax.tree.map(lambda _: name, params)
