"""The gradient tuning loop: optax over a batched-rollout loss, with checkpoints and exact resume.

``loss_fn(params, key) -> (loss, aux)`` is a pure function of the (constrained) params and a PRNG
key — typically the mean over a batch of randomized MJX worlds of a closed-loop rollout cost,
with diverged worlds masked (double-``where``) and counted in ``aux["diverged"]``. The loop
optimises the unconstrained leaves of :mod:`armhand_jax.tune.transforms`:

- gradients with a non-finite entry are zeroed and counted, and an iteration whose loss is not
  finite makes no update, so the optimizer state never turns non-finite;
- the key of iteration ``i`` is ``fold_in(PRNGKey(seed), i)``, so a run's result depends only
  on its seed and settings, not on where it was interrupted; with ``resample=False`` every
  iteration uses iteration 0's key (common random numbers: the loss is then a deterministic
  function of the params, so the backtracking test below compares like with like, at the
  price of fitting one draw of the sensor noise);
- the params with the lowest loss seen (the params each iteration evaluated, before its update)
  are kept as ``params_best`` with their iteration: a per-iteration loss is that of the params
  going in, so the last update is never evaluated, and a step into divergence (every world
  diverged, the loss at ``tune.diverged_loss``) leaves the best params behind it;
- with ``backtrack`` (a factor in (0, 1)), a step that made things worse — an evaluated loss
  that is not finite or above ``(1 + backtrack_tolerance)`` times the best loss so far, as a step
  into divergence is — is rejected: the loop returns to the best params and the optimizer
  state they had, scales the step by ``backtrack`` (cumulatively; accepted steps keep the scale),
  and takes the step from there again with the gradient evaluated there. The rejected
  evaluation stays in the history (``rejected``: 1, with the ``step_scale`` in force), so the
  count of rollouts is honest. Without it (this function's default; a config's ``tune.backtrack``
  defaults to 0.5) every step is taken. With ``backtrack_diverged`` a step is failed as well
  where its evaluation has more than that many diverged worlds (``aux["diverged"]``) above the
  best params': a diverged world counts at a constant (``tune.diverged_loss``), and from a start
  whose running worlds score above that constant (the 5x detuned start over 10 ms scores about
  1e7 against the constant's 1e6) a step that makes every world diverge would otherwise look
  like an improvement, and become the best; with ``backtrack_growth`` (a factor > 1) the step
  scale grows back by it, up to 1, after each step whose evaluation set a new best (a trust
  region that widens on success, where the plain cumulative halving never recovers its length);
- every ``checkpoint_every`` iterations the whole state (iteration, params, optimizer state,
  history, best params with their optimizer state and gradient, step scale) is written
  atomically to ``out_dir/checkpoint.pkl``; ``resume=True`` continues from it
  to the same result as an uninterrupted run (a killed run loses at most the iterations since
  its last checkpoint);
- with ``learning_rate_factor`` (``i -> f_i``, ``tune.learning_rate_end``) the update of
  iteration ``i`` is multiplied by ``f_i``: an adam update is proportional to its learning rate,
  so this is the learning-rate schedule ``f_i`` times the optimizer's rate (without
  backtracking the same steps as ``optax.adam(schedule)``: the moments do not depend on the
  rate). A function of the iteration alone, it resumes with the run; a retaken step takes it
  on top of its ``step_scale``;
- with ``gradient_switch = (n, loss_fn_exact)`` (``tune.gradient_horizon_until``) the
  value-and-gradient of ``loss_fn_exact`` (the same loss values, another gradient: the exact one
  where ``loss_fn`` damps it) is taken from iteration ``n`` on; a step retaken after a
  rejection uses the gradient stored with the best params, of whichever function evaluated
  them. A function of the iteration alone, it resumes with the run.
"""

from __future__ import annotations

import json
import os
import pickle
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from armhand_jax.errors import ConfigError
from armhand_jax.tune.transforms import constrain, unconstrain

CHECKPOINT = "checkpoint.pkl"


@dataclass
class TuneResult:
    """What a tuning run returns: the tuned params (after the last update), the start, the
    per-iteration history, and the evaluated params with the lowest loss (``params_best``, its
    ``best_iteration`` and ``best_loss``; None where no loss was finite)."""

    params: Any
    params_initial: Any
    history: list[dict] = field(default_factory=list)
    iterations: int = 0
    resumed_from: int | None = None
    params_best: Any = None
    best_iteration: int | None = None
    best_loss: float | None = None

    @property
    def losses(self) -> np.ndarray:
        return np.array([h["loss"] for h in self.history])


def tree_norm(tree: Any, per_world: bool = False) -> jax.Array:
    """The Euclidean norm of all entries of ``tree``; ``per_world``: one norm per index of the
    leaves' leading (world) axis, shape ``(W,)``.

    Computed as ``m sqrt(sum (x / m)^2)`` with ``m`` the largest ``|x|``, so that entries
    whose squares overflow (above about 1.8e19 in float32, as the closed-loop gradients of
    nearly unstable worlds over 0.3 s reach) still give their finite norm. The plain
    ``sqrt(sum x^2)`` gives inf there, and a clip by it a zero step. A non-finite entry gives
    a non-finite norm; an all-zero tree gives 0."""
    leaves = [x for x in jax.tree.leaves(tree) if x.size]
    flat = [x.reshape(x.shape[0] if per_world else 1, -1) for x in leaves]
    m = jnp.max(jnp.stack([jnp.max(jnp.abs(f), axis=1) for f in flat]), axis=0)
    s = jnp.where(m > 0, m, 1.0)
    norm = s * jnp.sqrt(sum(jnp.sum(jnp.square(f / s[:, None]), axis=1) for f in flat))
    return norm if per_world else norm[0]


def _stateless(fn) -> optax.GradientTransformation:
    """A transformation without state (an ``EmptyState``) that maps updates to ``fn(updates,
    tree_norm(updates))``."""

    def init(params):
        del params
        return optax.EmptyState()

    def update(updates, state, params=None):
        del params
        return fn(updates, tree_norm(updates)), state

    return optax.GradientTransformation(init, update)


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
    """``optax.clip_by_global_norm`` with the overflow-safe :func:`tree_norm`: updates whose
    global norm exceeds ``max_norm`` are scaled to it (the same state, an ``EmptyState``, and
    the same arithmetic wherever the plain norm is finite)."""

    def clip(updates, g):
        trigger = g < max_norm
        return jax.tree.map(
            lambda t: jnp.where(trigger, t, (t / g.astype(t.dtype)) * max_norm), updates)

    return _stateless(clip)


def normalize_by_global_norm() -> optax.GradientTransformation:
    """Updates scaled to unit global norm (:func:`tree_norm`, overflow-safe); a zero update
    stays zero."""

    def normalize(updates, g):
        s = jnp.where(g > 0, 1.0 / jnp.where(g > 0, g, 1.0), 0.0)
        return jax.tree.map(lambda t: t * s.astype(t.dtype), updates)

    return _stateless(normalize)


def precondition_by_gradient_changes(floor: float = 0.1, decay: float = 0.9,
                                     power: float = 1.0) -> optax.GradientTransformation:
    """Unit-length steps turned away from the directions in which the gradient keeps changing.

    With ``u_n`` the gradient of iteration ``n`` scaled to unit norm (all leaves flattened
    into one vector of the ``P`` unconstrained params), the state keeps ``u_{n-1}`` and the
    matrix of its changes ``C_n = decay C_{n-1} + y_n y_n^T``, ``y_n = u_n - u_{n-1}``
    (``y_0 = 0``). The update is

        ``d_n = (C_n + floor I)^(-power) u_n``, scaled to unit norm (``P``-vector, log-gain
        units; a zero gradient gives a zero update).

    Across a narrow valley the gradient flips sign from step to step, so ``y`` is large
    there, ``C`` grows in that direction and the step in it shrinks; along the valley's floor
    the gradient changes little and the step keeps its share. For steps of a fixed length
    ``h`` the secant relation ``y ~ h H s`` (``H`` the Hessian) makes ``C`` about ``h^2 H^2``
    on the directions explored, so ``power = 1/2`` scales like a Newton step and ``power = 1``
    damps the stiff directions more. ``floor`` (dimensionless: ``|y| <= 2``) bounds the gain
    of the directions never explored, and the first step is the normalised gradient itself.
    ``decay`` in (0, 1] forgets old changes (1: none). The state is ``{"C": (P, P), "u":
    (P,)}``: it checkpoints and resumes with the loop. Follow it with ``optax.sgd(lr)``
    (:func:`default_optimizer`, ``tune.optimizer: preconditioned``)."""
    from jax.flatten_util import ravel_pytree

    def init(params):
        v, _ = ravel_pytree(params)
        return {"C": jnp.zeros((v.size, v.size), v.dtype), "u": jnp.zeros_like(v)}

    def unit(v):  # overflow-safe (tree_norm): closed-loop gradients can pass 1e19
        n = tree_norm(v)
        return jnp.where(n > 0, v / jnp.where(n > 0, n, 1.0), 0.0)

    def update(updates, state, params=None):
        del params
        v, unravel = ravel_pytree(updates)
        u = unit(v)
        seen = jnp.any(state["u"] != 0)  # no change before the first gradient
        y = jnp.where(seen, u - state["u"], 0.0)
        C = decay * state["C"] + jnp.outer(y, y)
        lam, Q = jnp.linalg.eigh(0.5 * (C + C.T))
        w = (jnp.clip(lam, 0.0) + floor) ** (-power)
        d = unit(Q @ (w * (Q.T @ u)))
        return unravel(d.astype(v.dtype)), {"C": C, "u": u}

    return optax.GradientTransformation(init, update)


#: the optimizers of ``tune.optimizer`` (:func:`default_optimizer`)
OPTIMIZERS = ("adam", "normalized", "preconditioned")

#: ``tune.precondition``'s keys and defaults (:func:`precondition_by_gradient_changes`)
PRECONDITION_DEFAULTS = {"floor": 0.1, "decay": 0.9, "power": 1.0}


def check_optimizer(kind: str, momentum=None, precondition=None) -> dict | None:
    """``tune.optimizer`` one of :data:`OPTIMIZERS`; ``tune.momentum`` null, or a factor in
    [0, 1) with ``normalized`` or ``preconditioned``; ``tune.precondition`` null or a mapping
    of :data:`PRECONDITION_DEFAULTS`'s keys (``floor`` > 0, ``decay`` in (0, 1], ``power`` >
    0), with ``preconditioned`` only. ConfigError otherwise. Returns the preconditioner's
    settings over their defaults (None for the other optimizers)."""
    if kind not in OPTIMIZERS:
        raise ConfigError(f"tune.optimizer: expected one of {', '.join(OPTIMIZERS)}, got "
                          f"{kind!r}")
    if momentum is not None:
        if (isinstance(momentum, bool) or not isinstance(momentum, int | float)
                or not 0.0 <= momentum < 1.0):
            raise ConfigError(f"tune.momentum: expected a factor in [0, 1) or null, got "
                              f"{momentum!r}")
        if kind == "adam":
            raise ConfigError(f"tune.momentum: only with tune.optimizer normalized or "
                              f"preconditioned, not {kind!r}")
    if kind != "preconditioned":
        if precondition is not None:
            raise ConfigError(f"tune.precondition: only with tune.optimizer preconditioned, "
                              f"not {kind!r}")
        return None
    if precondition is None:
        precondition = {}
    if not isinstance(precondition, dict):
        raise ConfigError(f"tune.precondition: expected a mapping with keys "
                          f"{', '.join(PRECONDITION_DEFAULTS)} or null, got {precondition!r}")
    out = dict(PRECONDITION_DEFAULTS)
    for k, v in precondition.items():
        if k not in out:
            raise ConfigError(f"tune.precondition.{k}: unknown key; valid keys: "
                              f"{', '.join(PRECONDITION_DEFAULTS)}")
        ok = not isinstance(v, bool) and isinstance(v, int | float) and np.isfinite(v)
        ok = ok and (0.0 < v <= 1.0 if k == "decay" else v > 0.0)
        if not ok:
            what = "a factor in (0, 1]" if k == "decay" else "a positive number"
            raise ConfigError(f"tune.precondition.{k}: expected {what}, got {v!r}")
        out[k] = float(v)
    return out


def default_optimizer(learning_rate: float = 0.05, clip: float = 1.0,
                      kind: str = "adam", momentum: float | None = None,
                      precondition: dict | None = None) -> optax.GradientTransformation:
    """``kind`` ``"adam"``: adam on the unconstrained leaves with global-norm gradient clipping
    (:func:`clip_by_global_norm`, overflow-safe). ``"normalized"``: steepest descent of fixed
    length, each step ``learning_rate`` times the gradient scaled to unit global norm
    (:func:`normalize_by_global_norm`; no moments, so a step retaken after a rejection follows
    the gradient at the best params, and ``clip`` is not used). ``"preconditioned"``: steps of
    the same length along :func:`precondition_by_gradient_changes`'s direction (its settings
    ``precondition``, over :data:`PRECONDITION_DEFAULTS`). ``momentum`` ``beta`` (not with
    ``"adam"``): heavy-ball steps ``learning_rate * t_n``, ``t_n = u_n + beta t_{n-1}`` on
    the unit-norm directions ``u_n``: along a valley whose floor falls gently the components
    that agree from step to step add up (to ``1 / (1 - beta)`` times the step), those that
    zigzag across it cancel. A retaken step restarts from the best params' trace (and
    preconditioner)."""
    pc = check_optimizer(kind, momentum, precondition)
    if kind == "adam":
        return optax.chain(clip_by_global_norm(clip), optax.adam(learning_rate))
    if kind == "preconditioned":
        first = precondition_by_gradient_changes(**pc)
    else:
        first = normalize_by_global_norm()
    return optax.chain(first, optax.sgd(learning_rate, momentum=momentum or None))


def peak_memory_bytes() -> int | None:
    """The largest ``peak_bytes_in_use`` over the local devices since the process started, or
    None where no device reports it (the CPU backend does not)."""
    peaks = []
    for dev in jax.local_devices():
        try:
            stats = dev.memory_stats()
        except Exception:  # a backend without memory statistics
            stats = None
        if stats and stats.get("peak_bytes_in_use") is not None:
            peaks.append(int(stats["peak_bytes_in_use"]))
    return max(peaks) if peaks else None


def _to_host(tree):
    return jax.tree.map(lambda x: np.asarray(x), tree)


def _atomic_write(path: str, payload: bytes) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def to_jsonable(tree: Any) -> Any:
    """Params pytree (dicts of arrays) -> nested lists/floats for ``params.json``."""
    return jax.tree.map(lambda x: np.asarray(x).tolist(), tree)


def run(
    loss_fn: Callable[[Any, jax.Array], tuple[jax.Array, dict]],
    params0: Any,
    transform_spec: Any,
    *,
    iterations: int,
    seed: int = 0,
    optimizer: optax.GradientTransformation | None = None,
    out_dir: str | None = None,
    checkpoint_every: int = 5,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    temperature: Callable[[int], float] | None = None,
    backtrack: float | None = None,
    backtrack_tolerance: float = 1.0,
    backtrack_diverged: float | None = None,
    backtrack_growth: float | None = None,
    resample: bool = True,
    smoothing: Callable[[int], float] | None = None,
    learning_rate_factor: Callable[[int], float] | None = None,
    gradient_switch: tuple[int, Callable] | None = None,
) -> TuneResult:
    """Tune ``params0`` for ``iterations`` steps of ``optimizer`` (default adam + clipping).

    Args:
      loss_fn: ``(params, key) -> (loss, aux)``; aux is a dict of scalars (e.g. "diverged",
        "finite_fraction") recorded in the history.
      params0: the starting gains (a pytree of arrays).
      transform_spec: per-leaf transform names (see :mod:`armhand_jax.tune.transforms`).
      out_dir: where ``checkpoint.pkl``, ``params.json`` and ``tune.json`` go (None: nowhere).
      resume: continue from ``out_dir/checkpoint.pkl`` if present.
      stop_after: end (as if interrupted, after checkpointing) once this iteration is reached.
      temperature: an annealing schedule ``i -> T_i`` (:mod:`armhand_jax.tune.anneal`); with
        one, ``loss_fn`` is called as ``loss_fn(params, key, T)`` (T a traced scalar: one
        compilation for the whole schedule) and T is recorded in the history.
      backtrack: the step-length factor after a failed step (None: every step is taken).
      backtrack_tolerance: a loss over ``(1 + this)`` times the best is a failed step.
      backtrack_diverged: more diverged worlds than the best params' plus this is a failed step
        (None: the diverged count is not looked at); needs ``backtrack``.
      backtrack_growth: after a step whose evaluation is a new best, the step scale is
        multiplied by this (> 1), up to 1 (None: a shortened step stays short); needs
        ``backtrack``.
      resample: a new key every iteration (``fold_in(PRNGKey(seed), i)``); False: iteration
        0's key for all of them (``tune.resample``).
      smoothing: a schedule ``i -> sigma_i`` (``tune.smoothing``); with one, ``loss_fn`` is
        also given ``smoothing=(sigma_i, i)`` (traced: one compilation) and returns the loss
        of the params with the gradient of its Gaussian smoothing
        (:meth:`armhand_jax.tune.task.TuneTask.loss_fn`); sigma is recorded in the history.
      learning_rate_factor: a schedule ``i -> f_i`` multiplying iteration ``i``'s update (the
        learning rate of the optimizer times ``f_i``; ``tune.learning_rate_end``, see
        :meth:`armhand_jax.tune.task.TuneTask.learning_rate_factor`); recorded in the history.
      gradient_switch: ``(n, loss_fn_exact)``: from iteration ``n`` on the gradient is that of
        ``loss_fn_exact`` (same signature and values as ``loss_fn``;
        :meth:`armhand_jax.tune.task.TuneTask.gradient_switch`); the history records
        ``exact_gradient`` (0 or 1) for each iteration.
    """
    if iterations < 0:
        raise ConfigError(f"tune.iterations must be >= 0, got {iterations}")
    if checkpoint_every < 1:
        raise ConfigError(f"tune.checkpoint_every must be >= 1, got {checkpoint_every}")
    if backtrack is not None and not 0.0 < backtrack < 1.0:
        raise ConfigError(f"tune.backtrack must be in (0, 1) or null, got {backtrack}")
    if not backtrack_tolerance >= 0.0:
        raise ConfigError(f"tune.backtrack_tolerance must be >= 0, got {backtrack_tolerance}")
    if backtrack_diverged is not None and not backtrack_diverged >= 0.0:
        raise ConfigError(f"tune.backtrack_diverged must be >= 0 or null, got "
                          f"{backtrack_diverged}")
    if backtrack_growth is not None and not backtrack_growth > 1.0:
        raise ConfigError(f"tune.backtrack_growth must be > 1 or null, got {backtrack_growth}")
    if gradient_switch is not None and (isinstance(gradient_switch[0], bool)
                                        or int(gradient_switch[0]) != gradient_switch[0]
                                        or gradient_switch[0] < 0):
        raise ConfigError(f"tune.gradient_horizon_until must be an iteration >= 0, got "
                          f"{gradient_switch[0]!r}")
    opt = optimizer or default_optimizer()
    # strongly typed leaves: an update returns strong arrays, and a weakly typed start (a leaf
    # made from a Python float) would make the second iteration compile the gradient again
    raw = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype),
                       unconstrain(params0, transform_spec))
    opt_state = opt.init(raw)
    history: list[dict] = []
    start, resumed = 0, None
    best_raw, best_it, best_loss = raw, None, float("inf")
    best_state, best_grads, step_scale = opt_state, None, 1.0
    best_diverged = None  # the diverged-world count of the best params' evaluation
    ckpt_path = os.path.join(out_dir, CHECKPOINT) if out_dir else None
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    if resume and ckpt_path and os.path.exists(ckpt_path):
        with open(ckpt_path, "rb") as f:
            ck = pickle.load(f)
        if ck["seed"] != seed:
            raise ConfigError(
                f"checkpoint in {out_dir} was made with seed {ck['seed']}, not {seed}")
        treedef = jax.tree.structure(raw)
        if jax.tree.structure(ck["raw"]) != treedef:
            raise ConfigError(f"checkpoint in {out_dir} holds params of another structure")
        raw = jax.tree.map(jnp.asarray, ck["raw"])
        opt_state = jax.tree.map(jnp.asarray, ck["opt_state"])
        history = ck["history"]
        start = resumed = ck["iteration"]
        if ck.get("best_iteration") is not None:
            best_raw = jax.tree.map(jnp.asarray, ck["best_raw"])
            best_it, best_loss = ck["best_iteration"], ck["best_loss"]
        if ck.get("best_opt_state") is not None:
            best_state = jax.tree.map(jnp.asarray, ck["best_opt_state"])
        if ck.get("best_grads") is not None:
            best_grads = jax.tree.map(jnp.asarray, ck["best_grads"])
        step_scale = float(ck.get("step_scale", 1.0))
        best_diverged = ck.get("best_diverged")

    def objective_of(fn):
        def objective(raw_p, key, T, sm):
            args = () if temperature is None else (T,)
            kw = {} if smoothing is None else {"smoothing": sm}
            return fn(constrain(raw_p, transform_spec), key, *args, **kw)
        return objective

    grad_fn = jax.jit(jax.value_and_grad(objective_of(loss_fn), has_aux=True))
    switch_at, grad_fn_exact = None, None
    if gradient_switch is not None:  # compiled when first used
        switch_at = int(gradient_switch[0])
        grad_fn_exact = jax.jit(jax.value_and_grad(objective_of(gradient_switch[1]),
                                                   has_aux=True))

    def clean(grads):
        finite = jax.tree.map(jnp.isfinite, grads)
        n_bad = sum(jnp.sum(~f) for f in jax.tree.leaves(finite))
        grads = jax.tree.map(lambda g, f: jnp.where(f, g, 0.0), grads, finite)
        return grads, tree_norm(grads), n_bad

    @jax.jit
    def grad_stats(grads):
        _, gnorm, n_bad = clean(grads)
        return gnorm, n_bad

    @jax.jit
    def apply(raw_p, opt_state, grads, loss, scale):  # loss, scale: Python floats (weak types)
        grads, gnorm, n_bad = clean(grads)
        updates, new_state = opt.update(grads, opt_state, raw_p)
        updates = jax.tree.map(lambda u: scale * u, updates)
        new_raw = optax.apply_updates(raw_p, updates)
        ok = jnp.isfinite(loss)
        new_raw = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_raw, raw_p)
        new_state = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_state, opt_state)
        return new_raw, new_state, gnorm, n_bad

    def save(it):
        if not ckpt_path:
            return
        payload = pickle.dumps({"iteration": it, "seed": seed, "raw": _to_host(raw),
                                "opt_state": _to_host(opt_state), "history": history,
                                "best_raw": _to_host(best_raw), "best_iteration": best_it,
                                "best_loss": best_loss, "best_opt_state": _to_host(best_state),
                                "best_grads": None if best_grads is None
                                else _to_host(best_grads), "step_scale": step_scale,
                                "best_diverged": best_diverged})
        _atomic_write(ckpt_path, payload)

    base = jax.random.PRNGKey(seed)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, initial=start, desc="tune", unit="it")
    t_run = time.perf_counter()
    for it in range(start, iterations):
        t0 = time.perf_counter()
        key = jax.random.fold_in(base, it if resample else 0)
        T = 0.0 if temperature is None else float(temperature(it))
        sigma = 0.0 if smoothing is None else float(smoothing(it))
        sm = (jnp.asarray(sigma), jnp.asarray(it, jnp.uint32))
        lr_f = 1.0 if learning_rate_factor is None else float(learning_rate_factor(it))
        exact = switch_at is not None and it >= switch_at
        (loss, aux), grads = (grad_fn_exact if exact else grad_fn)(raw, key, jnp.asarray(T), sm)
        lv = float(loss)
        n_div = float(aux["diverged"]) if "diverged" in aux else None
        more_diverged = (backtrack_diverged is not None and n_div is not None
                         and best_diverged is not None
                         and n_div > best_diverged + backtrack_diverged)
        rejected = (backtrack is not None and best_grads is not None
                    and (not np.isfinite(lv) or lv > (1.0 + backtrack_tolerance) * best_loss
                         or more_diverged))
        if rejected:  # back to the best params and their optimizer state, a shorter step
            step_scale *= backtrack
            raw, opt_state, _, _ = apply(best_raw, best_state, best_grads, best_loss,
                                         step_scale * lr_f)
            gnorm, n_bad = grad_stats(grads)  # of the rejected evaluation, for the record
        else:
            if np.isfinite(lv) and lv < best_loss:  # the params evaluated
                if backtrack_growth is not None and best_grads is not None:
                    step_scale = min(1.0, step_scale * backtrack_growth)
                best_raw, best_it, best_loss = raw, it, lv
                best_state, best_grads, best_diverged = opt_state, grads, n_div
            raw, opt_state, gnorm, n_bad = apply(raw, opt_state, grads, lv, step_scale * lr_f)
        loss = lv
        rec = {"iteration": it, "loss": loss, "grad_norm": float(gnorm),
               "nonfinite_grad_entries": int(n_bad), "wall_time_s": time.perf_counter() - t0}
        if backtrack is not None:
            rec["rejected"] = int(rejected)
            rec["step_scale"] = step_scale
        if temperature is not None:
            rec["temperature"] = T
        if smoothing is not None:
            rec["smoothing_sigma"] = sigma
        if learning_rate_factor is not None:
            rec["learning_rate_factor"] = lr_f
        if switch_at is not None:
            rec["exact_gradient"] = int(exact)
        peak = peak_memory_bytes()
        if peak is not None:  # the process's device-memory high-water mark so far
            rec["peak_memory_bytes"] = peak
        rec.update({k: float(v) for k, v in aux.items()})
        history.append(rec)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4g}")
        done = it + 1
        if done % checkpoint_every == 0 or done == iterations:
            save(done)
        if stop_after is not None and done >= stop_after:
            save(done)
            break
    if bar is not None:
        bar.close()
    result = TuneResult(params=constrain(raw, transform_spec), params_initial=params0,
                        history=history, iterations=len(history), resumed_from=resumed,
                        params_best=None if best_it is None else constrain(best_raw,
                                                                           transform_spec),
                        best_iteration=best_it,
                        best_loss=None if best_it is None else best_loss)
    if out_dir:
        write_outputs(result, out_dir, wall_time_s=time.perf_counter() - t_run)
    return result


def write_outputs(result: TuneResult, out_dir: str, wall_time_s: float | None = None) -> None:
    """``params.json`` (tuned, best and initial gains), ``tune.json`` (history) and
    ``loss.png``."""
    best = None if result.params_best is None else to_jsonable(result.params_best)
    with open(os.path.join(out_dir, "params.json"), "w") as f:
        json.dump({"params": to_jsonable(result.params), "params_best": best,
                   "best_iteration": result.best_iteration,
                   "params_initial": to_jsonable(result.params_initial)}, f, indent=2)
    summary = {"iterations": result.iterations, "resumed_from": result.resumed_from,
               "wall_time_s": wall_time_s, "best_iteration": result.best_iteration,
               "best_loss": result.best_loss, "history": result.history}
    if result.history:
        summary["loss_initial"] = result.history[0]["loss"]
        summary["loss_final"] = result.history[-1]["loss"]
    # peak device memory of the process (None on a backend that does not report it; a resumed
    # run's figure covers its own process, the history keeps every process's)
    peaks = [h["peak_memory_bytes"] for h in result.history if "peak_memory_bytes" in h]
    summary["peak_memory_bytes"] = max(peaks) if peaks else peak_memory_bytes()
    with open(os.path.join(out_dir, "tune.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if result.history:
        from armhand_jax.plotting import pyplot

        plt = pyplot()

        fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
        ax[0].semilogy(result.losses)
        ax[0].set_xlabel("iteration")
        ax[0].set_ylabel("loss")
        ax[1].semilogy([h["grad_norm"] + 1e-16 for h in result.history])
        ax[1].set_xlabel("iteration")
        ax[1].set_ylabel("gradient norm")
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, "loss.png"), dpi=110)
        plt.close(fig)
