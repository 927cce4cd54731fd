"""The controller interface: pure functions, optax-like.

A controller factory returns a :class:`Controller`, a NamedTuple of two pure functions and
its rate::

    ctrl, params = pd_hold(system, kp=5.0, kd=0.1)
    state = ctrl.init(params, obs)                          # once, from the first observation
    state, command, info = ctrl.step(params, state, obs, t) # every ctrl.period seconds

* ``params`` is any pytree of arrays (NamedTuples, dicts): optax updates it directly. Gains
  that must stay positive are stored unconstrained and mapped through a documented transform
  (:func:`positive` = softplus, or ``exp``) inside ``step``; :func:`raw_positive` gives the raw
  value of a wanted gain. A factory returns defaults with the thesis's values.
* ``state`` is the controller's memory (references, integrators, planner and supervisor
  state, held multi-rate outputs); a pytree of arrays with fixed shapes.
* ``obs`` is an :class:`Obs` of *measured* quantities (sensor noise included); ``t`` the time
  in seconds. A controller never sees the plant: it gets its model through the *nominal*
  :class:`~armhand_jax.system.System` its factory was given (the model mismatch of 4.2), and
  it does not know which engine (MJX or MuJoCo C) runs it.
* ``command`` is a :class:`Command`: joint torques ``tau`` on the system joints q (applied as
  generalized forces) and optional actuator controls ``ctrl``.
* ``info`` a dict of arrays for logs (task activations, force errors, ...).

Everything is written for one world; the engine ``vmap`` s it.

How the thesis controllers fit:

* Chapter 3 (planner + parallel force/pose control, (3.20)-(3.21)): ``state`` carries the
  planner's integrated references (q_r, qdot_r of the CLIK (3.3)), the supervisor's task
  set as smooth activation values rho in [0, 1] (3.16)-(3.19) with their switching times, and
  the force-loop integrals; ``params`` the CLIK/force gains and the removal/insertion
  thresholds (smooth sigmoid relaxations for tuning, hard logic at validation); ``info`` the
  activations, so the logs show when tasks are removed and inserted.
* Chapter 4 (object impedance with virtual forces, (4.1)-(4.7)): a single-rate ``step``;
  ``state`` holds the desired-trajectory phase, ``info`` the cost U and the virtual forces.
* Chapter 5 (internal-force hand planner at 100 Hz, wrist impedance + second-order CLIK at
  500 Hz, tactile forces sampled at 40 Hz): build it with :func:`multirate` from one
  :class:`Stage` per sub-controller -- the hand planner (5.1) with ``period=0.01``, the arm
  impedance filter (5.2)/(5.3) and CLIK (5.6) with ``period=0.002`` -- and a ``combine``
  that turns the held stage outputs into joint torques. Each stage updates on its own period
  and holds its output in between; the 40 Hz tactile rate is a *sensor* rate, handled by the
  engine's sample-and-hold (``armhand_jax.sim.sensors``), so the hand planner reads the last
  tactile sample.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import ConfigError, InputError

Array = jax.Array
Params = Any
State = Any
Info = dict


class Obs(NamedTuple):
    """What a controller measures (noisy when the engine's sensor noise is on).

    Attributes:
      q: (n,) joint positions of the system joints, thesis order.
      qd: (n,) joint velocities.
      object_pos: (3,) object body origin, world frame.
      object_quat: (4,) object orientation, world frame, [w, x, y, z].
      object_vel: (6,) object twist [linear; angular] at its body origin, world frame.
      normal_force: (N,) fingertip normal forces k * dl from the pad joints (0 without pad).
      wrist_wrench: (n_arms, 6) wrist force/torque [force; torque] in the world frame (zeros
        where the world has no wrist sensor).
      t: () time of the measurement, seconds.
      pad_pos: (N, 3) world position of each fingertip pad's sphere centre, sampled with the
        contact forces (tactile channel; zeros for fingers without a pad), or None where the
        caller builds an Obs by hand without it. A controller that reads it instead of the
        nominal forward kinematics locates the contacts independently of the model's link
        lengths (``contact_points="measured"`` of the chapter 4 controller).
    """

    q: Array
    qd: Array
    object_pos: Array
    object_quat: Array
    object_vel: Array
    normal_force: Array
    wrist_wrench: Array
    t: Array
    pad_pos: Array | None = None


class Command(NamedTuple):
    """What a controller commands.

    Attributes:
      tau: (n,) joint torques/forces on the system joints (added to ``qfrc_applied``).
      ctrl: (nu,) actuator controls (``MjData.ctrl``); zeros when unused.
    """

    tau: Array
    ctrl: Array


class Controller(NamedTuple):
    """A controller: ``init(params, obs) -> state`` and
    ``step(params, state, obs, t) -> (state, Command, info)``, called every ``period`` s."""

    init: Callable[[Params, Obs], State]
    step: Callable[[Params, State, Obs, Array], tuple[State, Command, Info]]
    period: float
    name: str = ""


def command(system, tau: Array | None = None, ctrl: Array | None = None, dtype=None) -> Command:
    """A :class:`Command` for ``system`` with zeros where ``tau`` or ``ctrl`` is not given."""
    n, nu = system.n, system.mj_model.nu
    dtype = dtype or (tau.dtype if tau is not None else jnp.result_type(float))
    tau = jnp.zeros(n, dtype) if tau is None else jnp.asarray(tau, dtype)
    ctrl = jnp.zeros(nu, dtype) if ctrl is None else jnp.asarray(ctrl, dtype)
    if tau.shape != (n,):
        raise InputError(f"command tau must have shape ({n},) (system joints), got {tau.shape}")
    if ctrl.shape != (nu,):
        raise InputError(f"command ctrl must have shape ({nu},) (actuators), got {ctrl.shape}")
    return Command(tau=tau, ctrl=ctrl)


# ----------------------------------------------------------------------------------------------
# positivity transforms for gains
# ----------------------------------------------------------------------------------------------
def positive(raw: Array) -> Array:
    """Softplus ``log(1 + exp(raw))``: the positive gain of an unconstrained raw parameter.
    Smooth, near-linear for large gains, gradient ``sigmoid(raw)`` never exactly 0."""
    return jax.nn.softplus(raw)


def raw_positive(value) -> Array:
    """Inverse of :func:`positive`: the raw parameter of a positive gain ``value``
    (``value + log(-expm1(-value))``, stable for small and large values)."""
    value = jnp.asarray(value, dtype=jnp.result_type(float))
    if not isinstance(value, jax.core.Tracer) and bool(jnp.any(value <= 0)):
        raise InputError(f"a positive gain must be > 0, got {np.asarray(value)}")
    return value + jnp.log(-jnp.expm1(-value))


def log_positive(raw: Array) -> Array:
    """``exp(raw)``: a positive gain on a log scale (for gains spanning decades)."""
    return jnp.exp(raw)


def raw_log_positive(value) -> Array:
    """Inverse of :func:`log_positive`."""
    value = jnp.asarray(value, dtype=jnp.result_type(float))
    if not isinstance(value, jax.core.Tracer) and bool(jnp.any(value <= 0)):
        raise InputError(f"a positive gain must be > 0, got {np.asarray(value)}")
    return jnp.log(value)


# ----------------------------------------------------------------------------------------------
# multi-rate composition
# ----------------------------------------------------------------------------------------------
class Stage(NamedTuple):
    """One sub-controller of a :func:`multirate` controller.

    ``init(params, obs) -> (state, output0)`` (``output0`` fixes the output's shapes and is
    what other stages see before this one first runs); ``step(params, state, obs, t, held) ->
    (state, output, info)`` where ``held`` maps every stage name to its latest (held) output
    -- stages listed earlier already updated at this instant. ``period`` (s) must be an
    integer multiple of the base period.
    """

    name: str
    period: float
    init: Callable[[Params, Obs], tuple[State, Any]]
    step: Callable[[Params, State, Obs, Array, Mapping[str, Any]], tuple[State, Any, Info]]


class MultiRateState(NamedTuple):
    """State of a :func:`multirate` controller: per-stage state and held output, by name."""

    stages: dict
    held: dict


def _ratio(period: float, base: float, what: str) -> int:
    r = period / base
    k = int(round(r))
    if k < 1 or abs(r - k) > 1e-6 * max(1.0, r):
        raise ConfigError(f"{what}: period {period} s is not an integer multiple of the base "
                          f"period {base} s")
    return k


def multirate(stages: Sequence[Stage], base_period: float,
              combine: Callable[[Params, Mapping[str, Any], Obs, Array], tuple[Command, Info]],
              name: str = "multirate") -> Controller:
    """A :class:`Controller` running each stage on its own period, holding its output between
    updates (the multi-rate scheme of 5.2: hand 100 Hz, arm 500 Hz).

    The returned controller is called every ``base_period``; at time ``t`` (a multiple of
    ``base_period``, as the engine passes it) stage ``s`` updates iff
    ``round(t / base_period) % (s.period / base_period) == 0`` -- all stages update at t = 0.
    ``params`` is a dict by stage name (plus any extra keys ``combine`` reads) and ``combine
    (params, held_outputs, obs, t) -> (Command, info)`` runs every base period.

    The update test depends only on ``t``, which the engine does not batch over worlds, so
    under ``vmap`` a skipped stage costs nothing (``lax.cond`` stays a branch).
    """
    stages = tuple(stages)
    if not stages:
        raise ConfigError("multirate needs at least one stage")
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise ConfigError(f"multirate stage names must be unique, got {names}")
    ratios = {s.name: _ratio(s.period, base_period, f"stage {s.name!r}") for s in stages}

    def init(params, obs):
        st, held = {}, {}
        for s in stages:
            st[s.name], held[s.name] = s.init(params[s.name], obs)
        return MultiRateState(stages=st, held=held)

    def step(params, state, obs, t):
        tick = jnp.round(jnp.asarray(t) / base_period).astype(jnp.int32)
        st, held = dict(state.stages), dict(state.held)
        infos = {}
        for s in stages:
            k = ratios[s.name]

            def update(args, s=s):
                x, h = args
                x2, out, info = s.step(params[s.name], x, obs, t, h)
                return x2, out, info

            def keep(args, s=s):
                x, h = args
                _, _, info = jax.eval_shape(update, args)
                zeros = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), info)
                return x, h[s.name], zeros

            if k == 1:
                x2, out, info = update((st[s.name], held))
            else:
                x2, out, info = jax.lax.cond(tick % k == 0, update, keep, (st[s.name], held))
            st[s.name], held[s.name] = x2, out
            infos[s.name] = info
        cmd, info_c = combine(params, held, obs, t)
        return MultiRateState(stages=st, held=held), cmd, {**infos, **info_c}

    return Controller(init=init, step=step, period=float(base_period), name=name)
