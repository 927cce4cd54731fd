"""A tuning problem from a config: which gains, over which worlds, for which loss.

The ``tune`` section of a config (all keys optional; defaults in :data:`TUNE_DEFAULTS`)::

    tune:
      params: [K_d, K_pf, k_fc, k_fnabla, K_v, K_p, K_o]   # controller params to tune (nested
                              # fields as dotted paths: [gains.K_P, gains.K_D] for parallel_force)
      start_scale: 1.0        # detune the start: every tuned gain times this factor
      worlds: 8               # randomized training worlds (plant randomization of `randomize`)
      duration: 0.5           # s of closed loop per rollout
      iterations: 50
      learning_rate: 0.05     # adam on the controller's unconstrained params (log gains)
      optimizer: adam         # or normalized: steps of learning_rate along the gradient
                              # scaled to unit norm (tune.loop.default_optimizer); or
                              # preconditioned: steps as long, turned away from the directions
                              # in which the gradient keeps flipping (a zigzag across a valley)
      precondition: null      # with preconditioned: {floor: 0.1, decay: 0.9, power: 1.0}
                              # (tune.loop.precondition_by_gradient_changes); null: these
      momentum: null          # with normalized or preconditioned: a heavy-ball factor in
                              # [0, 1) on those steps
      learning_rate_end: null # > 0: the rate decays geometrically from learning_rate at the
                              # first iteration to this at the last (null: constant)
      clip: 1.0               # global-norm gradient clipping
      backtrack: 0.5          # a step whose loss is not finite or over (1 + backtrack_tolerance)
      backtrack_tolerance: 1.0  # times the best is rejected and retaken from the best params
                              # at this factor of the step (tune.loop.run); null: never
      backtrack_diverged: 0.05  # so is a step that makes more than this fraction of the
                              # worlds diverge beyond the best params' count (null: not looked
                              # at) -- a diverged world's constant can be below a detuned
                              # start's loss, where divergence would pass for progress
      backtrack_growth: null  # > 1: after a step that sets a new best the step length grows
                              # back by this factor, up to the full step (null: it stays short)
      world_clip: null        # c > 0: each world's gradient is clipped to c x the median of
                              # the worlds' gradient norms before the mean (world_mean_loss)
      resample: true          # a new sensor-noise key every iteration; false: iteration 0's
                              # key throughout (common random numbers, tune.loop.run)
      checkpoint_every: 5
      seed: 0                 # training worlds and noise; held-out validation uses seed + 1000
      validate_worlds: 4
      temperature: null       # {start: 1.0, end: 0.01, schedule: geometric}: relaxed switches
                              # annealed over the run (armhand_jax.tune.anneal); validation: hard
      smoothing: null         # {start: 0.3, end: 0.0, schedule: linear}: Gaussian smoothing of
                              # the gradient: each world's params perturbed by sigma x N(0, 1)
                              # in log-gain units (world_mean_loss); the loss stays unperturbed
      gradient_horizon: null  # s > 0: temporal gradient decay, the backpropagated sensitivity
                              # to the carried state damped by exp(-period / horizon) per
                              # control period (SimConfig.gradient_decay); values unchanged
      gradient_horizon_until: null  # n >= 0: the damped gradient for the first n iterations
                              # only, the exact one from iteration n on (null: damped throughout)
      loss:                   # per-world loss = sum of weight * term (each term is 1 at its scale)
        position: {weight: 1.0, scale: 1.0e-3}    # mean |p_od - p_o|^2 / scale^2   (m);
                                                  # axes: [1] counts only those world axes
        orientation: {weight: 1.0, scale: 1.0e-2} # mean angle^2 / scale^2         (rad)
        force: {weight: 1.0, scale: 0.1}          # mean normal-force error^2 / scale^2  (N)
        grasp_cost: {weight: 1.0}                 # U(final) / U(initial), (4.8)
        effort: {weight: 1.0e-3, scale: 1.0}      # mean |tau|^2 / scale^2          (N m)
        joint: {weight: 0.0, scale: 1.0e-2}       # mean |q_ref - q|^2 / scale^2    (rad)
        finger_pose: {weight: 1.0, scale: 1.0e-3} # mean |dx_j|^2 / scale^2 (parallel_force)
        internal_force: {weight: 1.0, scale: 0.1} # mean (f_nd - k dl)^2 / scale^2       (N)
        actuator_effort: {weight: 0.0, scale: 1.0} # mean |ctrl|^2 / scale^2 (motor units)
        slip: {weight: 0.0, scale: 1.0e-3}        # mean |object in the wrist frame - at
                                                  # init|^2 / scale^2 (m; wrist_impedance)
        slip_orientation: {weight: 0.0, scale: 1.0e-2}  # its angle^2 / scale^2   (rad)
      theorem1: null          # parallel_force: {weight: 1.0, Phi: 0.01, k_n: 0.0, delta: 0.05,
                              # rhos: null} adds weight * sum over fingers of Theorem 1's
                              # penalty (armhand_jax.control.parallel_force), a params-only term:
                              # per failing condition about log(factor by which it fails)^2
      diverged_loss: 1.0e6    # the loss a diverged world counts with in the batch loss (no
                              # gradient from it); null: diverged worlds are left out

The terms are read from the controller's ``info`` in the rollout log
(``object_position_error``, ``object_orientation_error``, ``normal_force_error`` (or
``force_error``), ``grasp_cost``, ``joint_error`` of the joint-space controllers and
``finger_pose_error`` of ``parallel_force``) and the log's ``tau``; ``internal_force``
compares the controller's normal-force set points ``f_nd`` (N,) (``wrist_impedance``: the
self-balancing internal forces of (5.1)) with the plant's pad forces k dl of the log
(``normal_force``, truth, not the 40 Hz held measurement), and ``actuator_effort`` reads the
log's ``ctrl`` (controllers that command through the world's motors, such as
``wrist_impedance`` on the WAM, whose ``tau`` is zero). ``slip`` and ``slip_orientation`` read
``object_slip`` and ``object_slip_angle`` (``wrist_impedance``'s arm stage): the measured object
pose in the measured wrist frame against the pose it had there at init, the grasp's firmness
apart from where the wrist is. Under the human push of 5.2 the wrist is meant to comply, so the
position term against the planned object pose (5.9) counts compliance as error and rewards a
stiffer wrist; ``position.axes`` restricts it to the world axes the impedance filter does not
see (``[1]``, the y axis, in the 5.2 config), and the slip terms keep the grasp. A stage's info
is read where the controller's top level lacks the key; it must be the base rate's (a slower
stage's info is zero between its updates). A
term whose info is absent is skipped, and a weight of 0 switches a term off. The loss of a
batch is the mean over its worlds with each diverged world counted at ``diverged_loss``, a
constant: a diverged world's NaN reaches neither the loss nor its gradient (double-``where``),
but gains that make worlds diverge cannot look better than gains that don't (with diverged
worlds simply left out, gains under which every world diverges scored a loss of 0, and the
gradient-free baselines took them as their best). ``diverged_loss: null`` leaves them out
instead. The number of diverged worlds and the mean over the running ones
(``loss_running``) are reported.

The optimiser works on the logs of the tuned gains (transform ``identity``), whatever the
controller's own representation (:data:`PARAM_REPRESENTATION`): for a log-gain controller
(``object_impedance``, ``parallel_force``) they are its params; for a softplus controller
(``wrist_impedance``, ``pd_hold``: param = softplus^-1(gain)) :meth:`TuneTask.full_params` maps
a log-gain u to the param softplus^-1(exp(u)). ``start_scale`` adds ``log(start_scale)`` to
each tuned log-gain, so it multiplies every tuned gain by ``start_scale`` in both cases (added to
a softplus param it would shift a gain of 400 by 0.7, not halve it), and an adam step is a
relative change of every gain. ``params.json`` holds these log-gains.

``parallel_force`` playing back a precomputed plan (``controller.params.plan_dt`` and
``duration`` both set, the 3.2 config) never runs its planner inside the rollout: the plan it was
built with does not depend on the tuned params. Where ``tune.params`` names planner params
(``planner.*``: K_o, k_grad, the supervisor's thresholds and rate (3.12), (3.16), (3.17)) or a
``tune.temperature`` is set, every rollout plays back the plan of its own params instead
(:func:`armhand_jax.control.parallel_force.replanner`, put into the params by
:meth:`TuneTask.full_params`): the planner runs once per rollout at its sample time, outside the
control loop (it never reads the plant), with the relaxed switches at the temperature of the
iteration, and the gradient of the closed-loop loss reaches the planner through the plan. The
validation plays back the hard plan (temperature 0) of the tuned values. The planner's values
are plain numbers in the params and are tuned as their logs (``params.json`` holds the logs;
``planner.supervisor.cost_low`` is refused, since a step could take it above cost_high). The default
``tune.params`` leaves the planner out. ``planner.task_gains`` (a tuple, one gain per task) is
not a tunable leaf here (``armhand tune-plan`` tunes it on the plan).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.config import _plain
from armhand_jax.errors import ConfigError, closest_first

LOSS_TERMS = ("position", "orientation", "force", "grasp_cost", "effort", "joint",
              "finger_pose", "internal_force", "actuator_effort", "slip", "slip_orientation")

PLANNER = "planner."  # the prefix of the chapter 3 planner's params (plain values, tuned as logs)

#: How a controller's factory stores its positive gains: ``"softplus"`` (param =
#: softplus^-1(gain), :func:`armhand_jax.control.base.raw_positive`); a controller not listed
#: stores their logs (``object_impedance``, ``parallel_force``). See the module notes.
PARAM_REPRESENTATION = {"wrist_impedance": "softplus", "pd_hold": "softplus"}

TUNE_DEFAULTS: dict = {
    "params": None,
    "start_scale": 1.0,
    "worlds": 8,
    "duration": 0.5,
    "iterations": 50,
    "learning_rate": 0.05,
    "learning_rate_end": None,  # the rate at the last iteration, geometric decay (null: constant)
    "optimizer": "adam",      # or "normalized", "preconditioned" (tune.loop.default_optimizer)
    "precondition": None,     # with "preconditioned": {floor, decay, power} (null: defaults)
    "momentum": None,         # not with "adam": heavy-ball factor in [0, 1) (null: none)
    "clip": 1.0,
    "backtrack": 0.5,         # reject a failed step, retake it this much shorter (null: never)
    "backtrack_tolerance": 1.0,  # a loss over (1 + this) x the best is a failed step
    "backtrack_diverged": 0.05,  # so is this fraction of the worlds more diverged than the best
    "backtrack_growth": None,  # > 1: a new best grows the shortened step back by this, up to 1
    "world_clip": None,       # each world's gradient at most this x the median world's
    "resample": True,         # a new noise key every iteration (false: iteration 0's for all)
    "checkpoint_every": 5,
    "seed": 0,
    "validate_worlds": 4,
    "temperature": None,      # {start, end, schedule}: anneal relaxed switching (tune.anneal)
    "smoothing": None,        # {start, end, schedule}: sigma of the gradient's perturbation
    "gradient_horizon": None,  # s: e-folding time of the backpropagated state sensitivity
    "gradient_horizon_until": None,  # the iteration from which the gradient is exact again
    "loss": {
        "position": {"weight": 1.0, "scale": 1e-3},
        "orientation": {"weight": 1.0, "scale": 1e-2},
        "force": {"weight": 1.0, "scale": 0.1},
        "grasp_cost": {"weight": 1.0},
        "effort": {"weight": 1e-3, "scale": 1.0},
        "joint": {"weight": 0.0, "scale": 1e-2},
        "finger_pose": {"weight": 1.0, "scale": 1e-3},
        "internal_force": {"weight": 1.0, "scale": 0.1},
        "actuator_effort": {"weight": 0.0, "scale": 1.0},
        "slip": {"weight": 0.0, "scale": 1e-3},
        "slip_orientation": {"weight": 0.0, "scale": 1e-2},
    },
    "theorem1": None,         # {weight, Phi, k_n, delta, rhos}: parallel_force only
    # weight of the played-back plan's own loss (the tune_plan section's terms and weights,
    # each 1 on the start's hard plan over tune.duration, as `armhand tune-plan` scores a
    # plan): parallel_force with planner params tuned (see the module notes) only
    "plan_weight": 0.0,
    "diverged_loss": 1.0e6,   # the loss a diverged world counts with (null: left out)
}

THEOREM1_DEFAULTS: dict = {"weight": 1.0, "Phi": 0.01, "k_n": 0.0, "delta": 0.05, "rhos": None}


def section_over_defaults(cfg, name: str, defaults: Mapping) -> tuple[dict, dict]:
    """``(raw, merged)``: the config's section ``name`` as plain values and a deep copy of
    ``defaults`` to merge it into, after refusing any key ``defaults`` lacks (the error names
    the nearest valid keys first)."""
    raw = cfg.get(name) if isinstance(cfg, Mapping) else None
    raw = {} if raw is None else _plain(raw)
    for k in raw:
        if k not in defaults:
            opts = ", ".join(repr(o) for o in closest_first(str(k), defaults))
            raise ConfigError(f"{name}.{k}: unknown key; valid keys: {opts}")
    return raw, copy.deepcopy(dict(defaults))


def check_backtrack(name: str, out: Mapping) -> None:
    """``out["backtrack"]`` a factor in (0, 1) or None, ``out["backtrack_tolerance"]`` >= 0
    (the step-back of :func:`armhand_jax.tune.loop.run`); errors name ``name.<key>``."""
    b = out["backtrack"]
    if b is not None and (isinstance(b, bool) or not isinstance(b, int | float)
                          or not 0.0 < b < 1.0):
        raise ConfigError(f"{name}.backtrack: expected a factor in (0, 1) or null, got {b!r}")
    bt = out["backtrack_tolerance"]
    if isinstance(bt, bool) or not isinstance(bt, int | float) or not bt >= 0.0:
        raise ConfigError(f"{name}.backtrack_tolerance: expected a non-negative number, "
                          f"got {bt!r}")


def optimizer_from(settings: Mapping):
    """:func:`armhand_jax.tune.loop.default_optimizer` of a checked ``tune`` section:
    ``learning_rate``, ``clip``, ``optimizer``, ``momentum`` and ``precondition`` (adam where
    a section predates the last three)."""
    from armhand_jax.tune.loop import default_optimizer

    return default_optimizer(float(settings["learning_rate"]), float(settings["clip"]),
                             settings.get("optimizer", "adam"), settings.get("momentum"),
                             settings.get("precondition"))


def backtrack_args(settings: Mapping) -> dict:
    """The step-back keywords of :func:`armhand_jax.tune.loop.run` from a checked ``tune`` or
    ``tune_plan`` section: ``backtrack``, ``backtrack_tolerance`` and, where the section has
    it, ``backtrack_diverged`` -- a fraction of the worlds there, a count of worlds here
    (None where null)."""
    b = settings["backtrack"]
    out = {"backtrack": None if b is None else float(b),
           "backtrack_tolerance": float(settings["backtrack_tolerance"])}
    if "backtrack_diverged" in settings:
        bd = settings["backtrack_diverged"]
        out["backtrack_diverged"] = None if bd is None else float(bd) * int(settings["worlds"])
    if settings.get("backtrack_growth") is not None:
        out["backtrack_growth"] = float(settings["backtrack_growth"])
    return out


def learning_rate_factor(settings: Mapping, iterations: int | None = None):
    """``i -> lr_i / tune.learning_rate`` of ``tune.learning_rate_end`` over ``iterations``
    (default ``settings["iterations"]``): geometric from 1 at the first iteration to
    ``learning_rate_end / learning_rate`` at the last, for the ``learning_rate_factor`` of
    :func:`armhand_jax.tune.loop.run` (None where ``learning_rate_end`` is null: a constant
    rate)."""
    from armhand_jax.tune.anneal import temperature_schedule

    end = settings.get("learning_rate_end")
    if end is None:
        return None
    n = int(settings["iterations"] if iterations is None else iterations)
    return temperature_schedule(1.0, float(end) / float(settings["learning_rate"]), n,
                                "geometric", "tune.learning_rate_end")


def tune_settings(cfg) -> dict:
    """The ``tune`` section merged over :data:`TUNE_DEFAULTS`, checked key by key."""
    raw, out = section_over_defaults(cfg, "tune", TUNE_DEFAULTS)
    for k, v in raw.items():
        if k == "loss":
            if not isinstance(v, Mapping):
                raise ConfigError(f"tune.loss: expected a mapping of terms, got {v!r}")
            for term, spec in v.items():
                if term not in LOSS_TERMS:
                    opts = ", ".join(repr(o) for o in closest_first(str(term), LOSS_TERMS))
                    raise ConfigError(f"tune.loss.{term}: unknown term; valid terms: {opts}")
                if not isinstance(spec, Mapping):
                    raise ConfigError(f"tune.loss.{term}: expected {{weight, scale}}, got {spec!r}")
                for kk, vv in spec.items():
                    if term == "position" and kk == "axes":
                        if vv is not None and (
                                not isinstance(vv, list | tuple) or not vv
                                or any(isinstance(a, bool) or a not in (0, 1, 2) for a in vv)
                                or len(set(vv)) != len(vv)):
                            raise ConfigError(f"tune.loss.position.axes: expected distinct "
                                              f"world axes among 0, 1, 2 (x, y, z) or null, "
                                              f"got {vv!r}")
                        continue
                    if kk not in ("weight", "scale"):
                        valid = "'weight', 'scale'" + (", 'axes'" if term == "position" else "")
                        raise ConfigError(f"tune.loss.{term}.{kk}: unknown key; valid keys: "
                                          f"{valid}")
                    if isinstance(vv, bool) or not isinstance(vv, int | float) or vv < 0 or (
                            kk == "scale" and vv == 0):
                        raise ConfigError(f"tune.loss.{term}.{kk}: expected a "
                                          f"{'positive' if kk == 'scale' else 'non-negative'} "
                                          f"number, got {vv!r}")
                out["loss"][term].update({kk: (None if vv is None else [int(a) for a in vv])
                                          if kk == "axes" else float(vv)
                                          for kk, vv in spec.items()})
        elif k == "theorem1" and v is not None:
            if not isinstance(v, Mapping):
                raise ConfigError(f"tune.theorem1: expected a mapping of "
                                  f"{sorted(THEOREM1_DEFAULTS)} or null, got {v!r}")
            t1 = dict(THEOREM1_DEFAULTS)
            for kk, vv in v.items():
                if kk not in THEOREM1_DEFAULTS:
                    opts = ", ".join(repr(o) for o in closest_first(str(kk), THEOREM1_DEFAULTS))
                    raise ConfigError(f"tune.theorem1.{kk}: unknown key; valid keys: {opts}")
                if kk == "rhos":
                    if vv is not None and (not isinstance(vv, list | tuple) or not vv or any(
                            isinstance(x, bool) or not isinstance(x, int | float) or x <= 0
                            for x in vv)):
                        raise ConfigError(f"tune.theorem1.rhos: expected a list of positive "
                                          f"numbers or null, got {vv!r}")
                elif isinstance(vv, bool) or not isinstance(vv, int | float) or vv < 0 or (
                        kk == "Phi" and vv == 0):
                    raise ConfigError(f"tune.theorem1.{kk}: expected a "
                                      f"{'positive' if kk == 'Phi' else 'non-negative'} number, "
                                      f"got {vv!r}")
                t1[kk] = vv
            out[k] = t1
        else:
            out[k] = v
    for k in ("worlds", "iterations", "checkpoint_every", "validate_worlds"):
        if isinstance(out[k], bool) or not isinstance(out[k], int) or out[k] < (0 if k ==
                                                                                  "iterations"
                                                                                  else 1):
            raise ConfigError(f"tune.{k}: expected a positive integer, got {out[k]!r}")
    for k in ("duration", "learning_rate", "clip", "start_scale"):
        if isinstance(out[k], bool) or not isinstance(out[k], int | float) or not out[k] > 0:
            raise ConfigError(f"tune.{k}: expected a positive number, got {out[k]!r}")
    check_backtrack("tune", out)
    bd = out["backtrack_diverged"]
    if bd is not None and (isinstance(bd, bool) or not isinstance(bd, int | float)
                           or not 0.0 <= bd <= 1.0):
        raise ConfigError(f"tune.backtrack_diverged: expected a fraction of the worlds in "
                          f"[0, 1] or null, got {bd!r}")
    bg = out["backtrack_growth"]
    if bg is not None and (isinstance(bg, bool) or not isinstance(bg, int | float)
                           or not math.isfinite(bg) or not bg > 1.0):
        raise ConfigError(f"tune.backtrack_growth: expected a factor > 1 (the step length's "
                          f"growth after a new best) or null, got {bg!r}")
    for k, what in (("world_clip", "a positive number (times the median world's gradient "
                                   "norm)"),
                    ("learning_rate_end", "a positive learning rate (that of the last "
                                          "iteration)"),
                    ("gradient_horizon", "a positive time in s (the e-folding time of the "
                                         "gradient through the state)")):
        v = out[k]
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not math.isfinite(v) or not v > 0):
            raise ConfigError(f"tune.{k}: expected {what} or null, got {v!r}")
    from armhand_jax.tune.loop import check_optimizer

    pc = check_optimizer(out["optimizer"], out["momentum"], out["precondition"])
    if pc is not None:  # the preconditioner's settings over their defaults, for the record
        out["precondition"] = pc
    gu = out["gradient_horizon_until"]
    if gu is not None:
        if isinstance(gu, bool) or not isinstance(gu, int) or gu < 0:
            raise ConfigError(f"tune.gradient_horizon_until: expected an iteration count >= 0 "
                              f"(the first iteration with the exact gradient) or null, got "
                              f"{gu!r}")
        if out["gradient_horizon"] is None:
            raise ConfigError("tune.gradient_horizon_until: needs tune.gradient_horizon (the "
                              "damping it ends)")
    if out["smoothing"] is not None:  # checked here, so that a bad section fails at build
        from armhand_jax.tune.anneal import schedule_from_settings

        schedule_from_settings(out["smoothing"], 1, "tune.smoothing")
    if not isinstance(out["resample"], bool):
        raise ConfigError(f"tune.resample: expected true or false, got {out['resample']!r}")
    pw = out["plan_weight"]
    if isinstance(pw, bool) or not isinstance(pw, int | float) or pw < 0:
        raise ConfigError(f"tune.plan_weight: expected a non-negative number, got {pw!r}")
    d = out["diverged_loss"]
    if d is not None and (isinstance(d, bool) or not isinstance(d, int | float)
                          or not math.isfinite(d) or d < 0):
        raise ConfigError(f"tune.diverged_loss: expected a finite non-negative number or null, "
                          f"got {d!r}")
    return out


def _is_struct(v) -> bool:
    return hasattr(v, "_fields") or isinstance(v, Mapping)


def _fields(params, prefix: str = "") -> tuple[str, ...]:
    """The tunable fields of controller params, nested ones as dotted paths
    (``ParallelForceParams.gains.K_P`` -> ``"gains.K_P"``)."""
    if not _is_struct(params):
        raise ConfigError("tuning needs controller params that are a NamedTuple or a dict")
    names = params._fields if hasattr(params, "_fields") else tuple(params)
    out: list[str] = []
    for n in names:
        v = getattr(params, n) if hasattr(params, "_fields") else params[n]
        out.extend(_fields(v, f"{prefix}{n}.") if _is_struct(v) else [f"{prefix}{n}"])
    return tuple(out)


def _get_field(params, name: str):
    for part in name.split("."):
        params = getattr(params, part) if hasattr(params, "_fields") else params[part]
    return params


def _replace(params, sub: Mapping):
    """``params`` with the (dotted) fields of ``sub`` replaced."""
    top: dict = {}
    for k, v in sub.items():
        head, _, rest = k.partition(".")
        top.setdefault(head, {})
        if rest:
            top[head][rest] = v
        else:
            top[head] = v
    new = {}
    for head, v in top.items():
        cur = getattr(params, head) if hasattr(params, "_fields") else params[head]
        new[head] = _replace(cur, v) if isinstance(v, dict) and _is_struct(cur) else v
    if hasattr(params, "_replace"):
        return params._replace(**new)
    out = dict(params)
    out.update(new)
    return out


def _is_inexact(v) -> bool:
    try:
        return bool(jnp.issubdtype(jnp.asarray(v).dtype, jnp.inexact))
    except (TypeError, ValueError):
        return False


def _softplus_param_of_log(u):
    """softplus^-1(exp(u)) of log-gains ``u`` (any shape), stable for small and large gains
    (the inverse of :func:`armhand_jax.control.base.positive` at exp(u))."""
    v = jnp.exp(u)
    return v + jnp.log(-jnp.expm1(-v))


def _log_of_softplus_param(raw):
    """log(softplus(raw)): the log-gain of a softplus param."""
    return jnp.log(jax.nn.softplus(jnp.asarray(raw)))


def per_world_loss(log, loss_cfg: Mapping) -> tuple[jax.Array, dict]:
    """Loss of one world from its :class:`~armhand_jax.sim.rollout.Log` (records first).

    Returns (loss, terms) with each term already divided by its scale (see module doc)."""
    info = log.info
    terms = {}
    lc = loss_cfg

    def w(name):
        return float(lc[name]["weight"])

    def find(key):
        if key in info:
            return info[key]
        return next((v[key] for v in info.values() if isinstance(v, Mapping) and key in v),
                    None)

    if w("position") and "object_position_error" in info:
        e = info["object_position_error"]
        axes = lc["position"].get("axes")
        if axes is not None:
            e = e[..., np.asarray(axes, int)]
        terms["position"] = jnp.mean(jnp.sum(e * e, axis=-1)) / lc["position"]["scale"] ** 2
    slip = find("object_slip") if w("slip") else None
    if slip is not None:
        terms["slip"] = jnp.mean(jnp.sum(slip * slip, axis=-1)) / lc["slip"]["scale"] ** 2
    slip_a = find("object_slip_angle") if w("slip_orientation") else None
    if slip_a is not None:
        terms["slip_orientation"] = jnp.mean(slip_a * slip_a) / lc["slip_orientation"][
            "scale"] ** 2
    if w("orientation") and "object_orientation_error" in info:
        e = info["object_orientation_error"]
        terms["orientation"] = jnp.mean(e * e) / lc["orientation"]["scale"] ** 2
    force_key = next((k for k in ("normal_force_error", "force_error") if k in info), None)
    if w("force") and force_key is not None:
        e = info[force_key]
        terms["force"] = jnp.mean(e * e) / lc["force"]["scale"] ** 2
    if w("grasp_cost") and "grasp_cost" in info:
        U = info["grasp_cost"]
        terms["grasp_cost"] = U[-1] / jnp.maximum(U[0], 1e-12)
    if w("joint") and "joint_error" in info:
        e = info["joint_error"]
        terms["joint"] = jnp.mean(jnp.sum(e * e, axis=-1)) / lc["joint"]["scale"] ** 2
    if w("finger_pose") and "finger_pose_error" in info:
        e = info["finger_pose_error"]
        terms["finger_pose"] = jnp.mean(jnp.sum(e * e, axis=-1)) / lc["finger_pose"][
            "scale"] ** 2
    if w("internal_force") and "f_nd" in info:
        # set points (T, N) against the plant's pad forces k dl (T, N) of the log
        f_nd = info["f_nd"]
        if f_nd.shape != log.normal_force.shape:
            raise ConfigError(f"tune.loss.internal_force: the controller's f_nd {f_nd.shape} "
                              f"and the log's normal forces {log.normal_force.shape} differ")
        e = f_nd - log.normal_force
        terms["internal_force"] = jnp.mean(e * e) / lc["internal_force"]["scale"] ** 2
    if w("effort"):
        terms["effort"] = jnp.mean(jnp.sum(log.tau * log.tau, axis=-1)) / lc["effort"][
            "scale"] ** 2
    if w("actuator_effort"):
        terms["actuator_effort"] = jnp.mean(jnp.sum(log.ctrl * log.ctrl, axis=-1)) / lc[
            "actuator_effort"]["scale"] ** 2
    total = sum(w(k) * v for k, v in terms.items())
    return jnp.asarray(total), terms


@dataclasses.dataclass(frozen=True, eq=False)
class TuneTask:
    """A built tuning problem (see :func:`build`)."""

    setup: Any                 # armhand_jax.sim.setup.Setup
    settings: dict
    names: tuple[str, ...]     # tuned fields of the controller params
    params_full: Any           # the controller's default params (untuned fields come from here)
    start: dict                # tuned fields at the start (start_scale applied), log-gains
    penalty: Any = None        # params-only loss term (tune.theorem1), gains -> scalar
    representation: str = "log"  # the controller's params: "log" or "softplus" of the gains
    # (planner params, duration s) -> the plan the rollout plays back (parallel_force.replanner),
    # or None: the controller's built-in plan (or none)
    replan: Any = None
    plan_loss: Any = None      # plan -> its weighted loss (tune.plan_weight applied), or None

    @property
    def engine(self):
        return self.setup.engine

    def full_params(self, sub: Mapping, temperature=None, duration: float | None = None,
                    plan: bool = True) -> Any:
        """Controller params with the tuned fields replaced by ``sub`` (log-gains; for a
        softplus controller each becomes softplus^-1(exp(sub)), see the module notes).

        ``temperature`` (None: the params' own, 0 in a config: the hard logic) goes into the
        planner's relaxed switches (:func:`armhand_jax.planner.relax.with_temperature`). Where
        the task replans (:attr:`replan`, see the module notes) and ``plan`` is true, the params
        carry the plan of their planner params over ``duration`` s (default
        ``tune.duration``)."""
        vals = {k: jnp.asarray(v) for k, v in sub.items()}
        if self.representation == "softplus":
            vals = {k: _softplus_param_of_log(v) for k, v in vals.items()}
        # the planner's values are plain numbers in the params: tuned as their logs
        vals = {k: jnp.exp(v) if k.startswith(PLANNER) else v for k, v in vals.items()}
        params = _replace(self.params_full, vals)
        if temperature is not None:
            from armhand_jax.planner.relax import with_temperature

            params = with_temperature(params, temperature)
        if plan and self.replan is not None:
            d = float(self.settings["duration"] if duration is None else duration)
            params = params._replace(plan=self.replan(params.planner, d))
        return params

    def n_logs(self, duration: float | None = None) -> int:
        return self.engine.n_logs_for(float(duration or self.settings["duration"]))

    def rollout_fn(self, n_worlds: int, seed: int, duration: float | None = None,
                   mesh=None):
        """``(full_params, key) -> (per-world loss (W,), diverged (W,), terms, log)`` over
        ``n_worlds`` plant worlds randomized with ``seed`` (noise keys split from ``key``).

        ``mesh`` (:func:`armhand_jax.parallel.world_mesh`; None: one device) splits the worlds
        over its devices (padded to a multiple of its size with copies of the last world and
        cut back, :func:`armhand_jax.parallel.map_worlds_padded`); the outputs, and a mean
        over them and its gradient, equal the one-device ones to rounding."""
        one = self._one_world(duration)
        return self._mapped(lambda p, m, k, _: one(p, m, k), n_worlds, seed, mesh,
                            lambda run: (lambda params, key: run(params, key, None)))

    def _one_world(self, duration=None):
        st = self.setup
        q0 = jnp.asarray(st.world.qpos0)
        qv0 = jnp.asarray(st.world.qvel0)
        n = self.n_logs(duration)
        lc = self.settings["loss"]
        eng = self.engine

        def one(params, model, key):
            carry, log = eng.rollout(params, model, q0, qv0, key, n_logs=n)
            loss, terms = per_world_loss(log, lc)
            diverged = carry.diverged | jnp.any(log.diverged)
            return loss, diverged, terms, log

        return one

    def _mapped(self, one, n_worlds, seed, mesh, wrap):
        """``one(arg, model, key, extra)`` of one world -> ``run(arg, key, extra)`` over the
        ``n_worlds`` randomized worlds (split over ``mesh``, padded and cut back)."""
        from armhand_jax import parallel

        models, axes = self.setup.models(n_worlds, seed)
        if mesh is not None and mesh.size > 1:
            W = parallel.padded_size(n_worlds, mesh.size)
            (models,) = parallel.place(parallel.pad_worlds((models,), (axes,), mesh.size)
                                       if axes is not None else (models,), (axes,), mesh)
        else:
            W = n_worlds
        fn = parallel.map_worlds(one, mesh, (None, axes, 0, None))

        def run(arg, key, extra):
            keys = jax.random.split(key, n_worlds)
            if W > n_worlds:  # copies of the last world's key (the models are padded alike)
                keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], W - n_worlds, 0)], 0)
            out = fn(arg, models, keys, extra)
            return jax.tree.map(lambda x: x[:n_worlds], out)

        return wrap(run)

    def schedule(self):
        """The annealing schedule of ``tune.temperature`` (None: no relaxation)."""
        from armhand_jax.tune.anneal import schedule_from_settings

        return schedule_from_settings(self.settings["temperature"],
                                      int(self.settings["iterations"]))

    def smoothing_schedule(self, iterations: int | None = None):
        """The sigma schedule of ``tune.smoothing`` over ``iterations`` (default
        ``tune.iterations``; None: the plain gradient)."""
        from armhand_jax.tune.anneal import schedule_from_settings

        n = int(self.settings["iterations"] if iterations is None else iterations)
        return schedule_from_settings(self.settings["smoothing"], n, "tune.smoothing")

    def gradient_switch(self, mesh=None):
        """``(n, exact loss_fn)`` for the ``gradient_switch`` of
        :func:`armhand_jax.tune.loop.run` where ``tune.gradient_horizon_until`` is ``n``: the
        same loss (:meth:`loss_fn`, the same values bit for bit) with the exact gradient, the
        engine's ``gradient_decay`` back at 1, to be used from iteration ``n`` on. None where
        the key is null (the damped gradient, if any, throughout)."""
        n = self.settings.get("gradient_horizon_until")
        if n is None:
            return None
        eng = self.setup.engine
        exact = dataclasses.replace(eng, cfg=dataclasses.replace(eng.cfg, gradient_decay=1.0))
        task = dataclasses.replace(self, setup=dataclasses.replace(self.setup, engine=exact))
        return int(n), task.loss_fn(mesh=mesh)

    def learning_rate_factor(self, iterations: int | None = None):
        """:func:`learning_rate_factor` of this task's settings over ``iterations`` (default
        ``tune.iterations``)."""
        return learning_rate_factor(self.settings, iterations)

    def loss_fn(self, mesh=None):
        """``(tuned params dict, key) -> (loss, aux)`` for :func:`armhand_jax.tune.run`;
        ``mesh`` as for :meth:`rollout_fn` (the mean over worlds and its gradient are reduced
        across devices by XLA). With ``tune.temperature`` set the loss takes a third argument,
        the temperature, put into the controller's relaxed switches
        (:func:`armhand_jax.planner.relax.with_temperature`).

        The value is the mean over the worlds, a diverged one counted at
        ``tune.diverged_loss`` (:func:`world_mean_loss`). The gradient is taken per
        world (``vmap`` of ``value_and_grad``: the same backward pass as the gradient of the
        mean, reduced after it) and averaged over the worlds that did not diverge and whose
        own gradient is finite; ``aux["nonfinite_grad_worlds"]`` counts the others, so one
        world with a non-finite gradient costs one world of the batch, not the iteration.
        Where every world's gradient is finite it is the gradient of the value.

        With ``tune.smoothing`` set the loss takes a keyword ``smoothing=(sigma, step)``
        (traced scalars; None: sigma 0, the plain loss and gradient): the value stays the loss
        of the params, and the gradient becomes that of the Gaussian-smoothed loss
        E[L(sub + sigma eps)] (:func:`world_mean_loss`), with world w's eps drawn from its
        noise key folded with ``step``, so that a run with ``tune.resample: false`` still draws
        new perturbations every iteration."""
        s = self.settings
        n_worlds, seed = int(s["worlds"]), int(s["seed"])
        relaxed = s["temperature"] is not None
        smoothed = s["smoothing"] is not None
        if relaxed:
            from armhand_jax.planner.relax import with_temperature

            with_temperature(self.params_full, 0.0)  # refuses params without relaxable logic
        one = self._one_world()

        def world(sub, model, key, extra):
            if smoothed:  # extra = (T, sigma, step): sub perturbed in log-gain units
                T, sigma, step = extra
                sub = perturb(sub, key, sigma, step)
            else:
                T = extra
            params = self.full_params(sub, T if relaxed else None)
            loss, diverged, terms, _ = one(params, model, key)
            return loss, (diverged, terms)

        mean_loss = world_mean_loss(
            world, lambda f: self._mapped(f, n_worlds, seed, mesh, lambda run: run),
            s["diverged_loss"], s["world_clip"], smoothing=smoothed)

        pen = self.penalty
        ftype = jnp.result_type(float)

        def loss(sub, key, temperature=None, smoothing=None):
            T = jnp.asarray(0.0 if temperature is None else temperature, ftype)
            if smoothed:
                sigma, step = (0.0, 0) if smoothing is None else smoothing
                T = (T, jnp.asarray(sigma, ftype), jnp.asarray(step, jnp.uint32))
            elif smoothing is not None:
                raise ConfigError("a smoothing argument needs tune.smoothing in the config")
            value, aux = mean_loss(sub, key, T)
            if pen is not None:  # a function of the gains alone, added outside the worlds
                p = pen(self.full_params(sub, plan=False).gains).astype(value.dtype)
                value, aux = value + p, {**aux, "term_theorem1": p}
            if self.plan_loss is not None:  # the plan is the same in every world
                p = self.plan_loss(self.full_params(sub, T if relaxed else None).plan)
                value, aux = value + p.astype(value.dtype), {**aux, "term_plan": p}
            return value, aux

        return loss


#: folded into a world's noise key for its smoothing perturbation (``tune.smoothing``)
SMOOTHING_TAG = 0x5300


def perturb(sub: Mapping, key: jax.Array, sigma, step) -> dict:
    """``sub`` (the tuned log-gains) plus ``sigma`` times standard normal draws, one per entry
    of each leaf, drawn from a world's noise ``key`` folded with :data:`SMOOTHING_TAG` and the
    iteration ``step``; at ``sigma = 0`` exactly ``sub``."""
    names = sorted(sub)
    key = jax.random.fold_in(jax.random.fold_in(key, SMOOTHING_TAG), step)
    keys = jax.random.split(key, len(names))
    out = {}
    for k, n in zip(keys, names, strict=True):
        v = jnp.asarray(sub[n])
        out[n] = v + jnp.asarray(sigma, v.dtype) * jax.random.normal(k, v.shape, v.dtype)
    return out


def world_mean_loss(world, mapped, diverged_loss=None, world_clip=None, smoothing=False):
    """The batch loss of :meth:`TuneTask.loss_fn` with its per-world gradient.

    Args:
      world: ``(sub, model, key, T) -> (loss, (diverged, terms))`` for one world.
      mapped: ``f -> run(sub, key, T)``, ``f`` mapped over the worlds (outputs batched).
      smoothing: ``T`` is ``(T, sigma, step)`` and ``world`` perturbs ``sub`` by sigma (its
        own draw per world). The value (and its aux) is then evaluated at sigma = 0, the
        params themselves, and the gradient is the mean of the per-world gradients at the
        perturbed params: the reparametrized estimate of the gradient of the Gaussian-smoothed
        loss E[L(sub + sigma eps)], which sees a steep rise or a narrow pit of L within about
        sigma of sub where the gradient of L at sub does not (issue 8's landscapes). A true
        jump has no pathwise gradient and stays unseen; MJX's soft contacts make most jumps
        steep slopes, seen with a variance that falls with the number of worlds. A
        world that diverges at its perturbed params gives no gradient, like one whose gradient
        is not finite (both counted in ``nonfinite_grad_worlds``). Under differentiation this
        costs a forward batch as well as the value-and-gradient batch.
      diverged_loss: the constant loss a diverged world counts with (``tune.diverged_loss``);
        None: diverged worlds are left out of the mean.
      world_clip: ``tune.world_clip``; None: the plain mean of the per-world gradients. A
        positive ``c``: each world's gradient is first scaled down to at most ``c`` times the
        median of the per-world norms (over the worlds in the mean), so that a few worlds with
        gradients orders of magnitude above the rest (nearly unstable ones) cannot set the
        direction alone -- at ``c = 1`` every world above the median gets the median's weight.
        The gradient is then no longer that of the value (the norms recorded in ``aux`` are
        those before the clip).

    Returns ``mean_loss(sub, key, T) -> (loss, aux)``: the mean of the per-world losses over
    all W worlds, each diverged one counted at ``diverged_loss`` (None: the mean over the
    worlds that did not diverge), with ``aux`` holding the counts ``diverged`` and
    ``nonfinite_grad_worlds``, the mean over the running worlds ``loss_running``, their
    masked means ``term_*`` and, under differentiation, the largest and the median norm of the
    per-world gradients in the mean, ``grad_norm_world_max`` and ``grad_norm_world_median``
    (0 without a gradient). Under differentiation (a ``custom_vjp``) each world's own
    gradient is taken (``vmap`` of ``value_and_grad``) and the gradient is their mean over the
    worlds that did not diverge and whose gradient is finite (a diverged world's constant has
    none) -- equal to the gradient of the value wherever no world diverged and all gradients
    are finite.
    """
    from armhand_jax.sim import masked_mean
    from armhand_jax.tune.loop import tree_norm

    forward = mapped(world)
    with_grad = mapped(jax.value_and_grad(world, has_aux=True))

    def summary(losses, diverged, terms, bad, norms=None):
        running = masked_mean(losses, diverged)
        aux = {"diverged": jnp.sum(diverged).astype(losses.dtype),
               "nonfinite_grad_worlds": jnp.sum(bad & ~diverged).astype(losses.dtype),
               "loss_running": running}
        # the spread of the per-world gradient norms over the worlds in the mean (0 without
        # a gradient): a mean dominated by a few worlds shows as a max far above the median
        out = diverged | bad
        if norms is None:
            norms = jnp.zeros(losses.shape, losses.dtype)
        kept = jnp.where(out, jnp.nan, norms)
        any_kept = ~jnp.all(out)
        for name, v in (("grad_norm_world_max", jnp.nanmax(kept)),
                        ("grad_norm_world_median", jnp.nanmedian(kept))):
            aux[name] = jnp.where(any_kept, v, 0.0).astype(losses.dtype)
        for k, v in terms.items():
            aux[f"term_{k}"] = masked_mean(v, diverged)
        if diverged_loss is None:
            return running, aux
        safe = jnp.where(diverged, 0.0, losses)  # a diverged world's NaN stays out
        value = jnp.mean(jnp.where(diverged, jnp.asarray(diverged_loss, losses.dtype), safe))
        return value, aux

    @jax.custom_vjp
    def mean_loss(sub, key, T):
        losses, (diverged, terms) = forward(sub, key, T)
        return summary(losses, diverged, terms, jnp.zeros_like(diverged))

    def fwd(sub, key, T):
        if smoothing:  # the value at the params; the gradient at the perturbed ones
            T0, sigma, step = T
            losses, (diverged, terms) = forward(sub, key, (T0, jnp.zeros_like(sigma), step))
            (_, (diverged_p, _)), g = with_grad(sub, key, T)
        else:
            (losses, (diverged, terms)), g = with_grad(sub, key, T)
            diverged_p = jnp.zeros_like(diverged)
        bad = diverged_p & ~diverged  # smoothing: diverged where perturbed, running unperturbed
        for leaf in jax.tree.leaves(g):
            bad = bad | ~jnp.all(jnp.isfinite(leaf.reshape(leaf.shape[0], -1)), axis=1)
        norms = tree_norm(jax.tree.map(
            lambda leaf: jnp.where(bad.reshape((-1,) + (1,) * (leaf.ndim - 1)), 0.0, leaf), g),
            per_world=True)
        if world_clip is not None:
            out = diverged | bad
            med = jnp.nanmedian(jnp.where(out, jnp.nan, norms))
            cap = jnp.where(jnp.isfinite(med), float(world_clip) * med, jnp.inf)
            # min(1, cap / norm), without a 0/0 where a world's gradient is zero
            factor = jnp.where(norms > cap, cap / jnp.where(norms > cap, norms, 1.0), 1.0)
            g = jax.tree.map(
                lambda x: x * factor.reshape((-1,) + (1,) * (x.ndim - 1)).astype(x.dtype), g)
        g_mean = jax.tree.map(lambda x: masked_mean(x, diverged | bad), g)
        return summary(losses, diverged, terms, bad, norms.astype(losses.dtype)), g_mean

    def bwd(g_mean, ct):
        return (jax.tree.map(lambda x: ct[0] * x, g_mean), None, None)

    mean_loss.defvjp(fwd, bwd)
    return mean_loss


def theorem1_term(settings: Mapping, finger_bounds, finger_rows, k: float):
    """``gains -> weight * sum_j theorem1_penalty_over_rho(gains_j)`` for ``parallel_force``.

    ``gains``: :class:`~armhand_jax.control.parallel_force.ParallelForceGains` of raw (log)
    values; finger j uses the rows ``finger_rows[j]`` of K_P, K_D, its k_F, k_I, and the model
    bounds ``finger_bounds[j]`` (``{"lambda_m", "lambda_M", "k_c"}``, from
    :func:`~armhand_jax.control.parallel_force.operational_space_bounds`) with ``k_n``,
    ``Phi`` of ``settings`` and pad stiffness ``k``; rho is chosen from ``settings["rhos"]``
    (default 141 values from 1e-3 to 1e4)."""
    from armhand_jax.control.parallel_force import (
        Theorem1Bounds,
        Theorem1Gains,
        theorem1_penalty_over_rho,
    )

    rhos = np.asarray(np.logspace(-3, 4, 141) if settings["rhos"] is None
                      else settings["rhos"], float)
    bounds = [Theorem1Bounds(lambda_m=float(b["lambda_m"]), lambda_M=float(b["lambda_M"]),
                             k_c=float(b["k_c"]), k_n=float(settings["k_n"]),
                             Phi=float(settings["Phi"]), rho=1.0, k=float(k))
              for b in finger_bounds]
    rows = [np.asarray(r, int) for r in finger_rows]

    def penalty(gains):
        K_P, K_D = jnp.exp(gains.K_P), jnp.exp(gains.K_D)
        k_F, k_I = jnp.exp(gains.k_F), jnp.exp(gains.k_I)
        total = 0.0
        for j, (b, r) in enumerate(zip(bounds, rows, strict=True)):
            g = Theorem1Gains(K_P=K_P[r], K_D=K_D[r], k_F=k_F[j], k_I=k_I[j])
            total = total + theorem1_penalty_over_rho(g, b, rhos, float(settings["delta"]))
        return float(settings["weight"]) * total

    return penalty


def _theorem1_for(st, settings):
    """:func:`theorem1_term` for a built parallel_force setup, the model bounds taken at the
    world's initial configuration."""
    from armhand_jax.cases.ch3 import PLANAR_ROWS
    from armhand_jax.control.parallel_force import operational_space_bounds

    if st.controller.name != "parallel_force":
        raise ConfigError(f"tune.theorem1: Theorem 1 is about the parallel force/pose law "
                          f"(controller parallel_force); this config's is "
                          f"{st.controller.name!r}")
    system = st.world.system
    q0 = np.asarray(system.q_from_qpos(np.asarray(st.world.qpos0)))
    rows = [PLANAR_ROWS.get(len(f.q_index), tuple(range(min(len(f.q_index), 6))))
            for f in system.fingers]
    bounds = [operational_space_bounds(system, q0[None], j, r) for j, r in enumerate(rows)]
    return theorem1_term(settings, bounds, rows, float(st.world.meta["pad"]["stiffness"]))


def plays_back_plan(cfg) -> bool:
    """Whether the config's controller is ``parallel_force`` playing back a plan computed once
    at build time (``controller.params.plan_dt`` and ``duration`` set, see
    :func:`armhand_jax.control.parallel_force.from_world`) instead of running its planner in
    the loop."""
    c = cfg.get("controller") if isinstance(cfg, Mapping) else None
    if not isinstance(c, Mapping) or c.get("name") != "parallel_force":
        return False
    p = c.get("params") or {}
    return isinstance(p, Mapping) and p.get("plan_dt") is not None and p.get(
        "duration") is not None


def replans(cfg, settings: Mapping) -> bool:
    """Whether the rollouts of a played-back plan (:func:`plays_back_plan`) must play back the
    plan of their own params: ``tune.params`` names planner params or ``tune.temperature`` is
    set (see the module notes)."""
    if not plays_back_plan(cfg):
        return False
    named = any(str(n).startswith(PLANNER) for n in settings.get("params") or [])
    return named or settings.get("temperature") is not None


def with_gradient_horizon(st, horizon: float):
    """The setup ``st`` with its engine's gradient decayed with e-folding time ``horizon`` s:
    ``SimConfig.gradient_decay = exp(-control period / horizon)`` (``tune.gradient_horizon``).
    Only the reverse pass changes; every rollout value stays the same."""
    eng = st.engine
    gamma = math.exp(-eng.control_period / horizon)
    eng = dataclasses.replace(eng, cfg=dataclasses.replace(eng.cfg, gradient_decay=gamma))
    return dataclasses.replace(st, engine=eng)


def build(cfg) -> TuneTask:
    """The tuning problem of a loaded config (controller, worlds and loss from its sections)."""
    from armhand_jax.sim.setup import from_config
    from armhand_jax.tune.anneal import schedule_from_settings

    settings = tune_settings(cfg)
    schedule_from_settings(settings["temperature"], int(settings["iterations"]))  # checks it
    if settings["plan_weight"] > 0 and not replans(cfg, settings):
        raise ConfigError("tune.plan_weight: only a played-back plan tuned with planner params "
                          "(parallel_force, tune.params naming planner.*) has a plan in the "
                          "rollout to score")
    st = from_config(cfg)
    if settings["gradient_horizon"] is not None:
        st = with_gradient_horizon(st, float(settings["gradient_horizon"]))
    params = st.params
    fields = _fields(params)
    names = settings["params"]
    if names is None:
        names = [f for f in fields if _is_inexact(_get_field(params, f))]
        names = [f for f in names if not (plays_back_plan(cfg) and f.startswith(PLANNER))]
    for n in names:
        if n not in fields:
            opts = ", ".join(repr(o) for o in closest_first(str(n), fields))
            raise ConfigError(f"tune.params: {n!r} is not a parameter of controller "
                              f"{st.controller.name!r}; valid: {opts}")
    rep = PARAM_REPRESENTATION.get(st.controller.name, "log")
    to_log = _log_of_softplus_param if rep == "softplus" else jnp.asarray
    shift = math.log(float(settings["start_scale"]))  # every tuned gain times start_scale
    start = {}
    for n in names:
        v = _get_field(params, n)
        if n.startswith(PLANNER):  # plain values in the params (log-gains for the law's)
            if n == PLANNER + "supervisor.cost_low":
                raise ConfigError("tune.params: 'planner.supervisor.cost_low' must stay below "
                                  "cost_high (3.16), which a closed-loop step does not keep; "
                                  "tune the pair on the plan with `armhand tune-plan`")
            if isinstance(v, tuple | list):
                raise ConfigError(f"tune.params: {n!r} is a tuple (one value per task), not a "
                                  f"tunable leaf; tune it on the plan with `armhand tune-plan`")
            if np.any(np.asarray(v) <= 0):
                raise ConfigError(f"tune.params: {n!r} = {v} must be positive to be tuned "
                                  f"(as its log)")
            start[n] = jnp.log(jnp.asarray(v)) + shift
        else:
            start[n] = to_log(v) + shift
    penalty = None if settings["theorem1"] is None else _theorem1_for(st, settings["theorem1"])
    replan = None
    if replans(cfg, settings):
        from armhand_jax._util import plain
        from armhand_jax.control.parallel_force import replanner

        replan = replanner(st.nominal, st.world, plain(cfg["controller"].get("params") or {}))
    task = TuneTask(setup=st, settings=settings, names=tuple(names), params_full=params,
                    start=start, penalty=penalty, representation=rep, replan=replan)
    if settings["plan_weight"] > 0:
        task = dataclasses.replace(task, plan_loss=_plan_loss(task, cfg))
    return task


def _plan_loss(task: TuneTask, cfg):
    """``plan -> tune.plan_weight x`` the ``tune_plan`` loss of a played-back plan: its terms
    (:func:`armhand_jax.tune.plan.plan_terms`) weighted by ``tune_plan.loss``, each divided by
    its value on the start's hard plan over ``tune.duration``."""
    from armhand_jax.tune.plan import plan_terms, plan_tune_settings

    rp = task.replan
    w = plan_tune_settings(cfg)["loss"]
    n_tasks = len(rp.task_desired)
    if len(w["tasks"]) != n_tasks:
        raise ConfigError(f"tune_plan.loss.tasks: {len(w['tasks'])} weights for a planner with "
                          f"{n_tasks} secondary tasks")
    wt = {"object": w["object"], **{f"task_{i + 1}": w["tasks"][i] for i in range(n_tasks)},
          "constraint": w["constraint"], "effort": w["effort"]}
    start = plan_terms(task.full_params(task.start).plan, rp.weights, rp.task_desired)
    norms = {k: max(float(v), 1e-12) for k, v in start.items()}
    scale = float(task.settings["plan_weight"])

    def loss(plan):
        t = plan_terms(plan, rp.weights, rp.task_desired)
        return scale * sum(wt[k] * t[k] / norms[k] for k in wt if wt[k] > 0)

    return loss


def start_from_json(task: TuneTask, path: str, which: str = "params_best") -> dict:
    """A start for ``task`` from a ``params.json`` of an earlier ``armhand tune`` run.

    ``which`` picks ``params_best`` (the lowest training loss; falls back to ``params`` where a
    run has none) or ``params``. The file's tuned names and leaf shapes must be the task's (same
    controller and ``tune.params``); values are in the tuning representation (log gains), as
    written. Used to continue a run on another horizon or batch (a horizon curriculum: a start
    that diverges on the long horizon is first tuned on a short one)."""
    import json

    if which not in ("params_best", "params"):
        raise ConfigError(f"start_from_json: which must be 'params_best' or 'params', "
                          f"got {which!r}")
    try:
        with open(path) as f:
            pj = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"--start {path}: cannot read a params.json ({e})") from None
    d = pj.get(which) or pj.get("params")
    if not isinstance(d, Mapping):
        raise ConfigError(f"--start {path}: no 'params' in the file (not written by armhand "
                          f"tune?); its keys: {', '.join(sorted(pj)) or 'none'}")
    missing = [n for n in task.names if n not in d]
    extra = [n for n in d if n not in task.names]
    if missing or extra:
        raise ConfigError(f"--start {path}: its tuned params differ from tune.params; missing: "
                          f"{', '.join(missing) or 'none'}; not tuned here: "
                          f"{', '.join(extra) or 'none'}; tuned here: {', '.join(task.names)}")
    out = {}
    for n in task.names:
        v = jnp.asarray(np.asarray(d[n], dtype=float), jnp.result_type(float))
        want = np.shape(task.start[n])
        if v.shape != want:
            raise ConfigError(f"--start {path}: {n} has shape {v.shape} there and {want} here")
        out[n] = v
    return out


def params_to_json(sub: Mapping) -> dict:
    return {k: np.asarray(v).tolist() for k, v in sub.items()}


def params_from_json(d: Mapping) -> dict:
    return {k: jnp.asarray(np.asarray(v, dtype=float)) for k, v in d.items()}
