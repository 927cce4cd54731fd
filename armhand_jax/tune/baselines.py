"""Gradient-free baselines for tuning: CMA-ES and random search from evosax.

They optimise the same unconstrained leaves (:mod:`armhand_jax.tune.transforms`) of the same
``loss_fn(params, key) -> (loss, aux)`` as the gradient loop, with the same per-generation key
(``fold_in(PRNGKey(seed), generation)``, so every candidate of a generation sees the same
randomized worlds), and record the best loss so far against the number of loss evaluations, so
the comparison with :func:`armhand_jax.tune.run` counts rollouts the same way.
evosax minimises fitness; here fitness is the loss.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import ConfigError
from armhand_jax.tune.transforms import constrain, unconstrain

METHODS = ("cma_es", "random_search")


@dataclass
class BaselineResult:
    """Best params found and, per generation, the best loss so far and evaluations used."""

    method: str
    params: Any
    history: list[dict] = field(default_factory=list)

    @property
    def best_losses(self) -> np.ndarray:
        return np.array([h["best_loss"] for h in self.history])


def optimize(
    loss_fn: Callable[[Any, jax.Array], tuple[jax.Array, dict]],
    params0: Any,
    transform_spec: Any,
    *,
    method: str = "cma_es",
    generations: int = 50,
    population: int = 16,
    sigma0: float = 0.3,
    seed: int = 0,
    progress: bool = False,
    resample: bool = True,
) -> BaselineResult:
    """Minimise ``loss_fn`` with evosax's CMA-ES or random search started at ``params0``.

    Args:
      method: ``"cma_es"`` or ``"random_search"`` (Gaussian samples of std ``sigma0`` around the
        start in unconstrained coordinates).
      sigma0: initial step size (CMA-ES) / sampling radius (random search), unconstrained units
        (for ``"log"`` leaves, 0.3 is about a 35 % change of a gain).
      population: candidates per generation; each costs one evaluation of ``loss_fn``.
      resample: the candidates of generation ``g`` share the key ``fold_in(PRNGKey(seed), g)``
        (the key of the gradient loop's iteration ``g``); False: generation 0's key for all
        (``tune.resample``, as :func:`armhand_jax.tune.loop.run`).
    """
    from evosax.algorithms import CMA_ES, RandomSearch

    if method not in METHODS:
        raise ConfigError(f"unknown baseline {method!r}; valid: {', '.join(METHODS)}")
    raw0 = unconstrain(params0, transform_spec)
    flat0, unravel = jax.flatten_util.ravel_pytree(raw0)

    if method == "cma_es":
        es = CMA_ES(population_size=population, solution=flat0)
        es_params = es.default_params.replace(std_init=jnp.asarray(sigma0))
    else:
        def sampling_fn(key):
            return flat0 + sigma0 * jax.random.normal(key, flat0.shape, flat0.dtype)

        es = RandomSearch(population_size=population, solution=flat0, sampling_fn=sampling_fn)
        es_params = es.default_params

    def fitness_one(x, key):
        loss, _ = loss_fn(constrain(unravel(x), transform_spec), key)
        return jnp.where(jnp.isfinite(loss), loss, jnp.inf)

    fitness = jax.jit(jax.vmap(fitness_one, in_axes=(0, None)))
    base = jax.random.PRNGKey(seed)
    es_key = jax.random.PRNGKey(seed + 1_000_003)
    state = es.init(es_key, flat0, es_params)
    ask = jax.jit(es.ask)
    tell = jax.jit(es.tell)
    best, best_x = np.inf, flat0
    history: list[dict] = []
    evals = 0
    it = range(generations)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc=method, unit="gen")
    for g in it:
        t0 = time.perf_counter()
        k_ask, k_tell = jax.random.split(jax.random.fold_in(es_key, g))
        xs, state = ask(k_ask, state, es_params)
        fit = fitness(xs, jax.random.fold_in(base, g if resample else 0))
        state, _ = tell(k_tell, xs, fit, state, es_params)
        fit = np.asarray(fit)
        evals += population
        i = int(np.argmin(fit))
        if fit[i] < best:
            best, best_x = float(fit[i]), xs[i]
        history.append({"generation": g, "evaluations": evals, "best_loss": best,
                        "generation_best": float(fit[i]),
                        "wall_time_s": time.perf_counter() - t0})
    return BaselineResult(method=method, params=constrain(unravel(best_x), transform_spec),
                          history=history)
