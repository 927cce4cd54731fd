"""Temperature schedules for tuning through relaxed switching logic (issue 8).

A relaxed controller (the chapter 3 supervisor and tasks at temperature T > 0, see
:mod:`armhand_jax.planner.relax`) is smooth enough to differentiate; the relaxation is annealed
towards the hard logic over the tuning run, and validation always runs the hard logic (T = 0).

The ``tune.temperature`` section of a config::

    tune:
      temperature: {start: 1.0, end: 0.01, schedule: geometric}   # or linear, constant

gives T_i for iteration i of N: geometric ``start (end / start)^(i / (N - 1))``, linear
``start + (end - start) i / (N - 1)``, constant ``start``. T depends on the iteration alone, so a
resumed run sees the same temperatures as an uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from armhand_jax.errors import ConfigError, closest_first

SCHEDULES = ("geometric", "linear", "constant")


def temperature_schedule(start: float, end: float | None = None, iterations: int = 1,
                         schedule: str = "geometric", name: str = "tune.temperature"
                         ) -> Callable[[int], float]:
    """``i -> T_i`` for ``iterations`` iterations (see the module docstring); ``name`` is the
    config section errors name (``tune.smoothing`` uses the same schedules for its sigma)."""
    if schedule not in SCHEDULES:
        opts = ", ".join(repr(o) for o in closest_first(str(schedule), SCHEDULES))
        raise ConfigError(f"{name}.schedule: unknown schedule {schedule!r}; valid: {opts}")
    for k, v in (("start", start), ("end", end)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or v < 0):
            raise ConfigError(f"{name}.{k}: expected a number >= 0, got {v!r}")
    start = float(start)
    end = start if end is None else float(end)
    if schedule == "geometric" and (start <= 0 or end <= 0):
        raise ConfigError(f"{name}: a geometric schedule needs start > 0 and end > 0 "
                          f"(got {start}, {end}); use linear to end at 0")
    span = max(int(iterations) - 1, 1)

    def T(i: int) -> float:
        s = min(max(int(i), 0), span) / span
        if schedule == "constant":
            return start
        if schedule == "linear":
            return start + (end - start) * s
        return start * (end / start) ** s

    return T


def schedule_from_settings(section: Mapping | None, iterations: int,
                           name: str = "tune.temperature") -> Callable[[int], float] | None:
    """The schedule of a ``tune.temperature`` mapping (None: no relaxation), or of another
    section of the same form named ``name`` (``tune.smoothing``)."""
    if section is None:
        return None
    if not isinstance(section, Mapping):
        raise ConfigError(f"{name}: expected {{start, end, schedule}}, got {section!r}")
    keys = ("start", "end", "schedule")
    for k in section:
        if k not in keys:
            opts = ", ".join(repr(o) for o in closest_first(str(k), keys))
            raise ConfigError(f"{name}.{k}: unknown key; valid keys: {opts}")
    if "start" not in section:
        raise ConfigError(f"{name}.start: required (the first iteration's value)")
    return temperature_schedule(section["start"], section.get("end"), iterations,
                                str(section.get("schedule", "geometric")), name)
