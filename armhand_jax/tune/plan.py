"""Gradient tuning of the chapter 3 planner: supervisor thresholds, rates and task gains.

The planner of 3.1 (CLIK (3.3)/(3.6), task priority (3.20), the supervisor of (3.11)-(3.19)) is a
reference generator: it integrates its own q~_d and never reads the plant, so what its gains and
thresholds decide is the plan itself. This module tunes them on the plan, by gradient through
``lax.scan`` of :func:`armhand_jax.planner.planner_step` with the relaxed switching of
:mod:`armhand_jax.planner.relax` (the removal / reinsertion thresholds C-bar (3.12) and
C-underbar (3.16), the softmax of (3.14), the dead zones of (3.38), (3.42) and the costs (3.44),
(3.46) as smooth surrogates at temperature T, annealed over the run), and validates with the hard
logic of the thesis (T = 0). The played-back plan then drives the closed loop (3.21) in MuJoCo
with the tuned values set in ``controller.params.planner`` (``armhand simulate``).

A plan is good when (3.2) it keeps the object where the main task wants it (the stacked object
pose errors e~_o of (3.4)), drives the secondary tasks to their goals (moment residual (3.35),
symmetric grasp (3.38), manipulability (3.42)), keeps away from the joint limits and finger
collisions (C_Sigma of (3.9)) and does so without needless motion (qdot~_d^T W qdot~_d). The
per-plan loss is the weighted sum of these terms (one per task), each divided by its value on
the hard plan of the configured (start) params, so every term is 1 at the start::

    tune_plan:
      params: [K_o, k_t, k_grad, cost_high, cost_low, mu]   # any subset
      start_scale: 1.0     # detune the start: every tuned value times this factor (cost_low:
                           # its ratio to cost_high is kept)
      duration: null       # s of plan (null: controller.params.duration)
      plan_dt: null        # planner sample time T of (3.11) (null: controller.params.plan_dt)
      validate_duration: null  # s of hard plan for the validation (null: the played-back plan's
                           # length, controller.params.duration)
      iterations: 20
      learning_rate: 0.1   # adam on the log values
      clip: 1.0
      backtrack: 0.5       # as tune.backtrack (armhand_jax.tune.loop.run)
      backtrack_tolerance: 1.0
      checkpoint_every: 1
      seed: 0
      temperature: {start: 0.3, end: 0.01, schedule: geometric}
      loss:                # weights; each term is 1 on the start's hard plan
        object: 1.0        # mean |e~_o|^2
        tasks: [1.0, 1.0, 1.0]   # per task h, mean |sigma_hd - sigma_h|^2
        constraint: 1.0    # mean C_Sigma
        effort: 1.0        # mean qdot~_d^T W qdot~_d

The tuned values are held as logs (``cost_low`` as the logit of C-underbar / C-bar, so the
reinsertion threshold stays below the removal one, as (3.16) requires). There is no batch of
worlds: the plan does not depend on the plant, so the plant randomization, model mismatch and
noise of a config cannot change it (they enter when the tuned plan is run in closed loop).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from armhand_jax.errors import ConfigError, closest_first

PLAN_PARAMS = ("K_o", "k_t", "k_grad", "cost_high", "cost_low", "mu")

PLAN_TUNE_DEFAULTS: dict = {
    "params": list(PLAN_PARAMS),
    "start_scale": 1.0,
    "duration": None,
    "plan_dt": None,
    "validate_duration": None,
    "iterations": 20,
    "learning_rate": 0.1,
    "clip": 1.0,
    "backtrack": 0.5,
    "backtrack_tolerance": 1.0,
    "checkpoint_every": 1,
    "seed": 0,
    "temperature": {"start": 0.3, "end": 0.01, "schedule": "geometric"},
    "loss": {"object": 1.0, "tasks": [1.0, 1.0, 1.0], "constraint": 1.0, "effort": 1.0},
}
LOSS_KEYS = ("object", "tasks", "constraint", "effort")


def term_names(n_tasks: int) -> tuple[str, ...]:
    """The loss terms of a planner with ``n_tasks`` secondary tasks (3 in the case study)."""
    return ("object", *(f"task_{i + 1}" for i in range(n_tasks)), "constraint", "effort")


def _num(path: str, v, positive: bool = True, allow_none: bool = False):
    if v is None and allow_none:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or (
            v <= 0 if positive else v < 0):
        raise ConfigError(f"{path}: expected a {'positive' if positive else 'non-negative'} "
                          f"number{' or null' if allow_none else ''}, got {v!r}")
    return float(v)


def plan_tune_settings(cfg) -> dict:
    """The ``tune_plan`` section merged over :data:`PLAN_TUNE_DEFAULTS`, checked key by key."""
    from armhand_jax.tune.task import check_backtrack, section_over_defaults

    raw, out = section_over_defaults(cfg, "tune_plan", PLAN_TUNE_DEFAULTS)
    for k, v in raw.items():
        if k == "loss":
            if not isinstance(v, Mapping):
                raise ConfigError(f"tune_plan.loss: expected a mapping {list(LOSS_KEYS)}, "
                                  f"got {v!r}")
            for kk, vv in dict(v).items():
                if kk not in LOSS_KEYS:
                    opts = ", ".join(repr(o) for o in closest_first(str(kk), LOSS_KEYS))
                    raise ConfigError(f"tune_plan.loss.{kk}: unknown term; valid terms: {opts}")
                if kk == "tasks":
                    if not isinstance(vv, list | tuple) or not vv:
                        raise ConfigError(f"tune_plan.loss.tasks: expected one weight per "
                                          f"secondary task (t1, t2, t3 of 3.2), got {vv!r}")
                    out["loss"]["tasks"] = [_num(f"tune_plan.loss.tasks[{i}]", x, False)
                                            for i, x in enumerate(vv)]
                else:
                    out["loss"][kk] = _num(f"tune_plan.loss.{kk}", vv, False)
        elif k == "params":
            if not isinstance(v, list | tuple) or not v:
                raise ConfigError(f"tune_plan.params: expected a non-empty list of "
                                  f"{list(PLAN_PARAMS)}, got {v!r}")
            for name in v:
                if name not in PLAN_PARAMS:
                    opts = ", ".join(repr(o) for o in closest_first(str(name), PLAN_PARAMS))
                    raise ConfigError(f"tune_plan.params: unknown planner param {name!r}; "
                                      f"valid: {opts}")
            out[k] = list(v)
        else:
            out[k] = v
    for k in ("iterations", "checkpoint_every"):
        v = out[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if k == "iterations" else 1):
            raise ConfigError(f"tune_plan.{k}: expected a positive integer, got {v!r}")
    for k in ("start_scale", "learning_rate", "clip"):
        out[k] = _num(f"tune_plan.{k}", out[k])
    for k in ("duration", "plan_dt", "validate_duration"):
        out[k] = _num(f"tune_plan.{k}", out[k], allow_none=True)
    check_backtrack("tune_plan", out)
    return out


# ----- params: planner values <-> tuned log values ---------------------------------------------

def planner_values(pp) -> dict:
    """The tunable values of :class:`~armhand_jax.planner.PlannerParams` ``pp`` as plain
    numbers, under the config's key names (``controller.params.planner``)."""
    sv = pp.supervisor
    return {"K_o": float(np.asarray(pp.K_o).reshape(-1)[0]),
            "k_t": [float(np.asarray(g).reshape(-1)[0]) for g in pp.task_gains],
            "k_grad": float(pp.k_grad), "cost_high": float(sv.cost_high),
            "cost_low": float(sv.cost_low), "mu": float(sv.mu)}


def to_raw(values: Mapping, names, scale: float = 1.0) -> dict:
    """Planner values (config units) -> the tuned leaves: logs, ``cost_low`` as
    ``logit(C-underbar / C-bar)``. ``scale`` multiplies every value (the detuned start; the
    threshold ratio is kept)."""
    raw = {}
    for n in names:
        if n == "cost_low":
            r = float(values["cost_low"]) / float(values["cost_high"])
            if not 0.0 < r < 1.0:
                raise ConfigError(f"planner cost_low ({values['cost_low']}) must lie in (0, "
                                  f"cost_high = {values['cost_high']}), as (3.16) requires")
            raw[n] = jnp.asarray(np.log(np.asarray(r / (1.0 - r), float)))
        else:
            v = np.asarray(values[n], float) * scale
            if np.any(v <= 0):
                raise ConfigError(f"planner {n} must be positive to be tuned, got {values[n]}")
            raw[n] = jnp.asarray(np.log(v))
    return raw


def from_raw(raw: Mapping, base) -> Any:
    """The :class:`~armhand_jax.planner.PlannerParams` ``base`` with the tuned leaves of ``raw``
    put in (inverse of :func:`to_raw`; untuned leaves stay as in ``base``)."""
    sv = base.supervisor
    K_o = jnp.exp(raw["K_o"]) * jnp.ones_like(base.K_o) if "K_o" in raw else base.K_o
    gains = base.task_gains
    if "k_t" in raw:
        e = jnp.exp(raw["k_t"])
        gains = tuple(e[i] * jnp.ones_like(g) for i, g in enumerate(base.task_gains))
    k_grad = jnp.exp(raw["k_grad"]) if "k_grad" in raw else base.k_grad
    c_hi = jnp.exp(raw["cost_high"]) if "cost_high" in raw else sv.cost_high
    c_lo = c_hi * jax.nn.sigmoid(raw["cost_low"]) if "cost_low" in raw else (
        sv.cost_low * (c_hi / sv.cost_high))  # untuned: the ratio is kept
    mu = jnp.exp(raw["mu"]) if "mu" in raw else sv.mu
    return base._replace(K_o=K_o, task_gains=gains, k_grad=k_grad,
                         supervisor=sv._replace(cost_high=c_hi, cost_low=c_lo, mu=mu))


# ----- the plan and its loss -------------------------------------------------------------------

def plan_terms(out, weights: np.ndarray, desired=None) -> dict:
    """Raw (unnormalised) loss terms of a stacked :class:`~armhand_jax.planner.PlannerOutput`:
    ``object`` mean |e~_o|^2, ``task_h`` mean |sigma_hd - sigma_h|^2 (the tasks' errors as the
    supervisor sees them; ``desired``: the sigma_hd, default 0 as in the case study),
    ``constraint`` mean C_Sigma (3.9), ``effort`` mean qdot~^T W qdot~ (W the planner's weights,
    3.2.4)."""
    t = {"object": jnp.mean(jnp.sum(out.error ** 2, axis=-1))}
    for i, s in enumerate(out.sigmas):
        e = jnp.reshape(s, (s.shape[0], -1))
        if desired is not None:
            e = jnp.reshape(jnp.asarray(desired[i]), (1, -1)) - e
        t[f"task_{i + 1}"] = jnp.mean(jnp.sum(e ** 2, axis=-1))
    t["constraint"] = jnp.mean(out.cost)
    t["effort"] = jnp.mean(jnp.sum(jnp.asarray(weights) * out.qdot ** 2, axis=-1))
    return t


def _switches(active: np.ndarray) -> int:
    a = np.asarray(active)
    return int(np.sum(np.abs(np.diff(a, axis=0)) > 0.5))


@dataclass
class PlanTask:
    """A planner tuning problem built from a config (:func:`build_plan_task`)."""

    settings: dict
    problem: Any           # armhand_jax.planner.case_study.Ch3Problem (hard model, start params)
    relaxed: Any           # the relaxed PlannerModel (armhand_jax.planner.relax)
    names: list
    start: dict            # tuned leaves at the (detuned) start
    dt: float
    steps: int
    rho0: Any
    validate_steps: int | None = None  # the validation's hard-plan length (None: steps)

    def __post_init__(self):
        # per plan length: the jitted hard plan, and the start's hard-plan terms (normalisers)
        self._hard, self._norms = {}, {}

    @property
    def start_values(self) -> dict:
        """Planner values at the start (config units)."""
        return planner_values(self.problem.params)

    @property
    def norms(self) -> dict | None:
        """The start's hard-plan terms over the tuning horizon (None until :meth:`calibrate`)."""
        return self._norms.get(self.steps)

    def _plan(self, raw, T, steps=None):
        from armhand_jax.planner import plan, planner_init
        from armhand_jax.planner.relax import with_temperature

        pp = with_temperature(from_raw(raw, self.problem.params), T)
        st = planner_init(self.relaxed, jnp.asarray(self.problem.q_tilde0), None, self.rho0)
        return plan(self.relaxed, pp, st, self.dt, self.steps if steps is None else steps,
                    remat=True)[1]

    def terms(self, raw, T=0.0) -> dict:
        """Raw terms of the plan at ``raw`` and temperature ``T`` (0: the thesis's hard logic)."""
        return plan_terms(self._plan(raw, T), self.relaxed.weights,
                          self.problem.params.task_desired)

    def calibrate(self) -> dict:
        """Set the normalisers: the terms of the start's hard plan over the tuning horizon
        (floored at 1e-12)."""
        self.evaluate(self.start)
        return self.norms

    @property
    def terms_names(self) -> tuple[str, ...]:
        return term_names(len(self.relaxed.tasks))

    def weights(self) -> dict:
        w = self.settings["loss"]
        n = len(self.relaxed.tasks)
        if len(w["tasks"]) != n:
            raise ConfigError(f"tune_plan.loss.tasks: {len(w['tasks'])} weights for a planner "
                              f"with {n} secondary tasks")
        return {"object": w["object"], **{f"task_{i + 1}": w["tasks"][i] for i in range(n)},
                "constraint": w["constraint"], "effort": w["effort"]}

    def loss(self, terms: Mapping, norms: Mapping | None = None) -> Any:
        """The weighted sum of ``terms``, each divided by its normaliser (default: the tuning
        horizon's, :attr:`norms`)."""
        wt, norms = self.weights(), self.norms if norms is None else norms
        return sum(wt[k] * terms[k] / norms[k] for k in self.terms_names if wt[k] > 0)

    def loss_fn(self):
        """``(raw, key, T) -> (loss, aux)`` for :func:`armhand_jax.tune.run` (the key is unused:
        the plan is deterministic)."""
        if self.norms is None:
            self.calibrate()

        def f(raw, key, T):
            t = self.terms(raw, T)
            return self.loss(t), {k: t[k] / self.norms[k] for k in self.terms_names}

        return f

    def evaluate(self, raw, steps: int | None = None) -> dict:
        """The hard plan (T = 0) at ``raw`` over ``steps`` samples (default: the tuning
        horizon): loss and terms normalised by the start's hard plan over the same horizon, the
        number of stack switches (removals plus reinsertions), the final task errors
        |sigma_hd - sigma_h| and the largest C_Sigma."""
        steps = self.steps if steps is None else int(steps)
        fn = self._hard.get(steps)
        if fn is None:
            fn = self._hard[steps] = jax.jit(lambda r: self._plan(r, 0.0, steps))
        if steps not in self._norms:
            t0 = plan_terms(fn(self.start), self.relaxed.weights, self.problem.params.task_desired)
            self._norms[steps] = {k: max(float(v), 1e-12) for k, v in t0.items()}
        norms = self._norms[steps]
        out = fn(raw)
        t = plan_terms(out, self.relaxed.weights, self.problem.params.task_desired)
        return {"loss": float(self.loss(t, norms)),
                "terms": {k: float(t[k] / norms[k]) for k in self.terms_names},
                "plan_steps": steps, "plan_s": (steps - 1) * self.dt,
                "stack_switches": _switches(out.active),
                "final_task_error": [
                    float(np.linalg.norm(np.asarray(d).reshape(-1) - np.asarray(s)[-1].reshape(-1)))
                    for d, s in zip(self.problem.params.task_desired, out.sigmas, strict=True)],
                "max_constraint_cost": float(np.max(np.asarray(out.cost))),
                "values": planner_values(from_raw(raw, self.problem.params))}


def build_plan_task(cfg) -> PlanTask:
    """The planner tuning problem of a config whose controller is ``parallel_force`` on the
    planar box world (the 3.2 case study, ``configs/ch3_dual_arm_box.yaml``)."""
    from armhand_jax import worlds
    from armhand_jax._util import plain
    from armhand_jax.planner.case_study import ch3_problem
    from armhand_jax.planner.relax import relaxed_ch3_model

    s = plan_tune_settings(cfg)
    c = cfg["controller"]
    name = c if isinstance(c, str) else c["name"]
    if name != "parallel_force":
        raise ConfigError(f"tune_plan: the chapter 3 planner belongs to controller "
                          f"'parallel_force', this config's is {name!r}")
    cp = plain(c.get("params", {}) or {})
    world = worlds.build(cfg["world"], cfg["sim"])
    pl = dict(cp.get("planner", {}) or {})
    if pl.get("printed_joint_cost"):
        raise ConfigError("tune_plan: the relaxed joint-limit cost needs the continuous form; "
                          "controller.params.planner.printed_joint_cost must be false")
    prob = ch3_problem(world.system, world.meta, world.q0,
                       f_d=cp.get("f_d", (2.0, 2.0, 0.2, 0.2)), **pl)
    dt = s["plan_dt"] if s["plan_dt"] is not None else cp.get("plan_dt")
    dur = s["duration"] if s["duration"] is not None else cp.get("duration")
    if dt is None or dur is None:
        raise ConfigError("tune_plan: set tune_plan.plan_dt and tune_plan.duration (or "
                          "controller.params.plan_dt and duration)")
    steps = int(np.ceil(float(dur) / float(dt))) + 1
    vdur = s["validate_duration"] if s["validate_duration"] is not None else cp.get(
        "duration", dur)
    vsteps = int(np.ceil(float(vdur) / float(dt))) + 1
    names = list(s["params"])
    start_vals = planner_values(prob.params)
    start = to_raw(start_vals, names, s["start_scale"])
    # the start's problem is the detuned one: its hard plan is the normaliser
    prob = prob._replace(params=from_raw(start, prob.params))
    return PlanTask(settings=s, problem=prob, relaxed=relaxed_ch3_model(prob, world.system),
                    names=names, start=start, dt=float(dt),
                    steps=steps, rho0=cp.get("rho0", 0.0), validate_steps=vsteps)


def planner_overrides(values: Mapping) -> list[str]:
    """``--set`` arguments that put tuned planner values into a config
    (``armhand simulate CONFIG --set ...``)."""
    out = []
    for k, v in values.items():
        val = "[" + ", ".join(f"{x:.6g}" for x in v) + "]" if isinstance(v, list) else f"{v:.6g}"
        out.append(f"controller.params.planner.{k}={val}")
    return out


# ----- the command line: armhand tune-plan ------------------------------------------------------

def main(argv=None) -> int:
    """``armhand tune-plan CONFIG [--iterations K] [--duration S] [--start-scale X] [--out DIR]
    [--resume] [--no-progress] [--set key=value ...]``: tune the config's planner values by
    gradient (the module docstring), then evaluate the start and the best evaluated values on
    the hard plan. Writes ``OUT/params.json`` (start, tuned and best values in config units, and
    the ``--set`` overrides that put the best into the config), ``tune.json`` (history),
    ``loss.png``, ``validation.json`` (hard-plan loss, terms, stack switches, final task errors,
    largest C_Sigma; start and best) and ``terms.png``."""
    import argparse
    import json
    import os
    import sys
    import time

    from armhand_jax.errors import ArmhandError

    p = argparse.ArgumentParser(prog="armhand tune-plan",
                                description="gradient tuning of the chapter 3 planner's "
                                            "thresholds, rates and gains on its plan")
    p.add_argument("config")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="plan length, s")
    p.add_argument("--start-scale", type=float, default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--x64", action="store_true")
    a = p.parse_args(argv)
    try:
        if a.x64:
            jax.config.update("jax_enable_x64", True)
        from armhand_jax.config import load_config
        from armhand_jax.tune.loop import default_optimizer, run
        from armhand_jax.tune.task import backtrack_args

        over = list(a.overrides)
        for flag, key in ((a.iterations, "iterations"), (a.duration, "duration"),
                          (a.start_scale, "start_scale")):
            if flag is not None:
                over.append(f"tune_plan.{key}={flag}")
        cfg = load_config(a.config, over)
        out = a.out or os.path.join(str(cfg.output.dir), "tune_plan")
        os.makedirs(out, exist_ok=True)
        t0 = time.perf_counter()
        task = build_plan_task(cfg)
        s = task.settings
        from armhand_jax.tune.anneal import schedule_from_settings

        task.calibrate()
        res = run(task.loss_fn(), task.start, {k: "identity" for k in task.start},
                  iterations=int(s["iterations"]), seed=int(s["seed"]),
                  optimizer=default_optimizer(float(s["learning_rate"]), float(s["clip"])),
                  out_dir=out, checkpoint_every=int(s["checkpoint_every"]), resume=a.resume,
                  progress=not a.no_progress,
                  temperature=schedule_from_settings(s["temperature"], int(s["iterations"])),
                  **backtrack_args(s))
        best = res.params_best if res.params_best is not None else res.params
        val = {"start": task.evaluate(task.start), "best": task.evaluate(best),
               "note": "hard logic of the thesis (temperature 0); terms are 1 on the start's "
                       "plan of the same length"}
        if task.validate_steps and task.validate_steps != task.steps:
            val["start_full"] = task.evaluate(task.start, task.validate_steps)
            val["best_full"] = task.evaluate(best, task.validate_steps)
        best_vals = planner_values(from_raw(best, task.problem.params))
        pj = {"config": os.path.abspath(a.config), "overrides": list(a.overrides),
              "tuned": task.names, "start": task.start_values,
              "last": planner_values(from_raw(res.params, task.problem.params)),
              "best": best_vals, "best_iteration": res.best_iteration,
              # cost_low follows a tuned cost_high (their ratio is kept when it is not tuned)
              "set": planner_overrides({k: v for k, v in best_vals.items() if k in task.names
                                        or (k == "cost_low" and "cost_high" in task.names)}),
              "settings": s, "plan_steps": task.steps, "plan_dt": task.dt}
        with open(os.path.join(out, "params.json"), "w") as f:
            json.dump(pj, f, indent=2)
        with open(os.path.join(out, "validation.json"), "w") as f:
            json.dump(val, f, indent=2)
        _plot_terms(val, os.path.join(out, "terms.png"))
        wall = time.perf_counter() - t0
        print(f"tuned {', '.join(task.names)} on a {task.steps}-step plan: hard-plan loss "
              f"{val['start']['loss']:.4g} -> {val['best']['loss']:.4g}, stack switches "
              f"{val['start']['stack_switches']} -> {val['best']['stack_switches']} "
              f"({wall:.1f} s); wrote {out}/params.json, tune.json, validation.json")
        if "best_full" in val:
            print(f"over the whole {val['best_full']['plan_s']:.3g} s plan: loss "
                  f"{val['start_full']['loss']:.4g} -> {val['best_full']['loss']:.4g}, stack "
                  f"switches {val['start_full']['stack_switches']} -> "
                  f"{val['best_full']['stack_switches']}")
        print("closed loop with the tuned plan: armhand simulate " + a.config + " " +
              " ".join(f"--set {x}" for x in pj["set"]))
        return 0
    except ArmhandError as e:
        print(f"armhand tune-plan: error: {e}", file=sys.stderr)
        return 2


def _plot_terms(val: Mapping, path: str) -> None:
    from armhand_jax.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3))
    names = list(val["start"]["terms"])
    x = np.arange(len(names))
    for i, k in enumerate(("start", "best")):
        ax.bar(x + (i - 0.5) * 0.38, [val[k]["terms"][t] for t in names], 0.38, label=k)
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylabel("term / start's value")
    ax.set_title("hard plan (T = 0)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
