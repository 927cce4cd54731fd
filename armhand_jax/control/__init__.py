"""Controllers: the pure :class:`Controller` interface and a registry of factories.

``make(name, system, world, cfg) -> (controller, params)`` builds a registered controller for
a *nominal* system (the controller's model of the plant). Controllers of other modules join
the registry with :func:`register`::

    from armhand_jax import control

    @control.register("object_impedance")
    def _make(system, world, cfg):
        ...
        return controller, params

Factories take ``(system, world, cfg)`` (and optionally ``period=``, the engine's control
period): ``world`` is the built world (its metadata: keyframe,
grasp, trajectories) or ``None``; ``cfg`` the controller's options as a mapping. Unknown
names and unknown options raise :class:`~armhand_jax.errors.ConfigError` listing the valid
ones.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from armhand_jax.control.base import (
    Command,
    Controller,
    MultiRateState,
    Obs,
    Stage,
    command,
    log_positive,
    multirate,
    positive,
    raw_log_positive,
    raw_positive,
)
from armhand_jax.errors import ConfigError, closest_first

Factory = Callable[[Any, Any, Mapping], tuple[Controller, Any]]

_REGISTRY: dict[str, Factory] = {}
# Controllers living in modules that register themselves on import (imported lazily by make).
_LAZY: dict[str, str] = {}


def register(name: str, factory: Factory | None = None, *, replace: bool = False):
    """Register ``factory(system, world, cfg) -> (controller, params)`` under ``name``
    (usable as a decorator)."""
    def deco(f: Factory) -> Factory:
        if name in _REGISTRY and not replace and _REGISTRY[name] is not f:
            raise ConfigError(f"controller {name!r} is already registered")
        _REGISTRY[name] = f
        return f
    return deco if factory is None else deco(factory)


def register_lazy(name: str, module: str) -> None:
    """Declare that importing ``module`` registers controller ``name`` (imported on demand)."""
    _LAZY.setdefault(name, module)


def names() -> list[str]:
    """Names of the registered controllers (lazy ones included)."""
    return sorted(set(_REGISTRY) | set(_LAZY))


def make(name: str, system, world=None, cfg: Mapping | None = None,
         period: float | None = None) -> tuple[Controller, Any]:
    """Build controller ``name`` for the (nominal) ``system``; returns ``(controller, params)``.

    ``period`` (s), the engine's control period, is passed to factories that take a
    ``period`` keyword (single-rate controllers default to it)."""
    if name not in _REGISTRY and name in _LAZY:
        importlib.import_module(_LAZY[name])
    if name not in _REGISTRY:
        opts = ", ".join(repr(v) for v in closest_first(str(name), names()))
        raise ConfigError(f"controller.name: unknown controller {name!r}; valid: {opts}")
    f = _REGISTRY[name]
    kw = {"period": period} if period is not None and _accepts(f, "period") else {}
    return f(system, world, dict(cfg or {}), **kw)


def options_of(fn: Callable, skip: int = 1) -> list[str]:
    """Keyword options a factory function accepts (after its first ``skip`` arguments)."""
    params = list(inspect.signature(fn).parameters.values())[skip:]
    return [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def check_options(cfg: Mapping, valid: list[str], where: str) -> None:
    """Raise a :class:`ConfigError` naming ``where.key`` for any key of ``cfg`` not in
    ``valid``."""
    for k in cfg:
        if k not in valid:
            opts = ", ".join(repr(v) for v in closest_first(str(k), valid))
            raise ConfigError(f"{where}.{k}: unknown option; valid options: {opts}")


def actuation_matrix(system, world=None):
    """(nu, n) map from system-joint torques to actuator controls, ``ctrl = A tau``, or
    ``None`` when some actuator does not drive a system joint directly.

    Each actuator with a joint transmission on q joint j and gear g gets ``A[a, j] = 1 / g``;
    a q joint without a motor that ``world.meta["couplings"]`` lists as ``(joint, driver,
    ratio)`` passes its torque to its driver's motor by virtual work (``A[a, joint] = ratio /
    g``); any other joint without a motor cannot be actuated (zero column).
    """
    import mujoco
    import numpy as np

    m = system.mj_model
    if m.nu == 0:
        return None
    A = np.zeros((m.nu, system.n))
    jid = {int(j): i for i, j in enumerate(system._meta.q_joint_ids)}
    motor_of = {}
    for a in range(m.nu):
        j = int(m.actuator_trnid[a, 0])
        if int(m.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT) or j not in jid:
            return None
        g = float(m.actuator_gear[a, 0])
        A[a, jid[j]] = 1.0 / g
        motor_of[jid[j]] = (a, g)
    meta = getattr(world, "meta", None) or {}
    for joint, driver, ratio in meta.get("couplings", ()):
        if int(joint) not in motor_of and int(driver) in motor_of:
            a, g = motor_of[int(driver)]
            A[a, int(joint)] = float(ratio) / g
    return A


def _accepts(fn, name: str) -> bool:
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):  # pragma: no cover
        return False


@register("pd_hold")
def _make_pd_hold(system, world, cfg, period=None):
    """pd_hold from config options: those of :func:`~armhand_jax.control.pd_hold.pd_hold`
    plus ``feedforward`` (default true). With a world whose actuators drive the q joints, the
    command goes through them (``actuation``) and the keyframe's static controls
    ``world.ctrl0`` are fed forward (``ctrl_ff = ctrl0 - A g_nom(q0)``): at the initial grasp
    the command equals the world's holding controls, so the pads stay squeezed. The reference
    is the keyframe's joints ``world.q0``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from armhand_jax.control.pd_hold import _gravity, pd_hold

    valid = [*options_of(pd_hold), "feedforward"]
    check_options(cfg, valid, "controller.params")
    cfg = dict(cfg)
    if period is not None and cfg.get("period") is None:
        cfg["period"] = period
    ff = cfg.pop("feedforward", True)
    if world is not None:
        A = actuation_matrix(system, world)
        if A is not None and cfg.get("actuation") is None:
            cfg["actuation"] = A
            ctrl0 = getattr(world, "ctrl0", None)
            if ff and cfg.get("ctrl_ff") is None and ctrl0 is not None:
                q0 = jnp.asarray(np.asarray(world.q0, dtype=float))
                g0 = (np.asarray(jax.jit(_gravity)(system, q0))
                      if cfg.get("gravity_compensation", True) else np.zeros(system.n))
                cfg["ctrl_ff"] = np.asarray(ctrl0, dtype=float) - A @ g0
        if cfg.get("q_ref") is None and getattr(world, "q0", None) is not None:
            cfg["q_ref"] = np.asarray(world.q0, dtype=float)
    return pd_hold(system, **cfg)


__all__ = [
    "Command", "Controller", "MultiRateState", "Obs", "Stage", "actuation_matrix",
    "check_options", "command",
    "log_positive", "make", "multirate", "names", "options_of", "positive", "raw_log_positive",
    "raw_positive", "register", "register_lazy",
]

# The thesis controllers register themselves when their modules are imported.
register_lazy("object_impedance", "armhand_jax.control.object_impedance")
register_lazy("parallel_force", "armhand_jax.control.parallel_force")
register_lazy("wrist_impedance", "armhand_jax.control.wrist_impedance")
