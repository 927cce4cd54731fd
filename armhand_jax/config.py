"""YAML configs for simulations, controllers and tuning: defaults in code, checked, read-only.

A config has the sections

``world``      ``name`` (a registered world), ``object``, ``params`` (checked against that
               world's own defaults, the thesis values, and merged with them);
``sim``        solver settings written into the MJCF (``timestep``, ``integrator``, ``solver``,
               ``iterations``, ``ls_iterations``, ``tolerance``, ``cone``, ``eulerdamp``) and the
               run (``duration`` s, ``substeps`` physics steps per control period, ``rates``
               name -> Hz for multi-rate controllers and sensors, ``seed``);
``sensors``    ``noise`` (bool) and the standard deviations of 4.2: ``joint_std`` (rad),
               ``force_std`` (N), ``object_pos_std`` (m), ``object_rot_std`` (rad),
               ``contact_pos_std`` (m, the sensed pad positions);
``nominal``    the controller's model mismatch of 4.2 (see ``worlds.nominal_model``);
``randomize``  per-world plant randomization: ``enabled`` and [low, high] scale factors of
               ``link_mass``, ``object_mass``, ``friction``, ``pad_stiffness``, ``pad_damping``,
               ``joint_damping`` (applied by ``armhand_jax.sim.randomize``);
``controller`` ``name`` and ``params`` (free: a controller checks them against its own
               defaults, with :func:`check_keys`); the shortcut ``controller: pd_hold`` means
               ``{name: pd_hold, params: {}}``;
``thesis_controller``  free: the thesis controller and gains of the case study, recorded for
               the issues that implement them (swap it into ``controller`` once it exists);
``task``       free, case-specific (trajectories, desired forces, ...);
``tune``       free, for the tuner;
``output``     ``dir``, ``log_every`` (control periods between logged samples), ``plots``.

``load_config(path_or_dict, overrides=())`` reads a YAML file (or a dict), applies
``"a.b=value"`` overrides (the value parsed as YAML: ``sensors.noise=false``,
``world.params.grasp.normal_force=[1, 1, 1, 1]``), checks every key and type against the defaults
and returns a locked :class:`Config`. Mistakes raise ``ConfigError`` naming the full key path and
the valid options (closest first), or the expected and the given type.
"""

from __future__ import annotations

import copy
import json
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import yaml

from armhand_jax import worlds
from armhand_jax._util import plain
from armhand_jax.errors import ConfigError
from armhand_jax.worlds._mjcf import SIM_KEYS, sim_settings
from armhand_jax.worlds._schema import OPEN, check_keys, check_tree, check_value, type_name

__all__ = ["DEFAULTS", "Config", "ConfigError", "check_keys", "default_config", "load_config",
           "parse_override"]

DEFAULT_NOMINAL = worlds.DEFAULT_NOMINAL

# Every section and key a config may hold, with its default (the thesis values, 4.2 noise).
DEFAULTS: dict = {
    "world": {"name": "planar", "object": None, "params": OPEN},
    "sim": {
        **SIM_KEYS,
        "duration": 1.0,      # s
        "substeps": 1,        # physics steps per control period
        "rates": OPEN,        # e.g. {arm: 500, hand: 100, tactile: 40} (Hz), chapter 5
        "seed": 0,
    },
    "sensors": {
        "noise": True,
        "joint_std": 5e-4,        # rad (4.2)
        "force_std": 5e-3,        # N (4.2)
        "object_pos_std": 1e-5,   # m, 0.01 mm (4.2)
        "object_rot_std": 0.01,   # rad (4.2)
        "contact_pos_std": 1e-5,  # m, pad positions (not in the thesis; as object_pos_std)
    },
    "nominal": dict(DEFAULT_NOMINAL),
    "randomize": {
        "enabled": False,
        "link_mass": [1.0, 1.0],      # [low, high] scale factors of the plant's link masses
        "object_mass": [1.0, 1.0],
        "friction": [1.0, 1.0],
        "pad_stiffness": [1.0, 1.0],
        "pad_damping": [1.0, 1.0],
        "joint_damping": [1.0, 1.0],
    },
    "controller": {"name": "pd_hold", "params": OPEN},
    "thesis_controller": OPEN,
    "task": OPEN,
    "tune": OPEN,
    "tune_plan": OPEN,
    "output": {"dir": "runs/default", "log_every": 10, "plots": True},
}

_SHORTCUT_SECTIONS = ("controller",)  # `controller: name` == {name: name, params: {}}


# ----------------------------------------------------------------------------------------
# YAML with floats like 1e-3 (PyYAML's YAML 1.1 reads them as strings)
# ----------------------------------------------------------------------------------------
class _Loader(yaml.SafeLoader):
    pass


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                 |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                 |\.[0-9_]+(?:[eE][-+][0-9]+)?
                 |[-+]?\.(?:inf|Inf|INF)
                 |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def _yaml_load(text: str, where: str):
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as e:
        raise ConfigError(f"{where} is not valid YAML: {e}") from None


# ----------------------------------------------------------------------------------------
# The read-only config object
# ----------------------------------------------------------------------------------------
_plain = plain  # nested mappings/sequences as plain dicts and lists


class Config(Mapping):
    """A read-only nested mapping with attribute access (``cfg.sim.timestep``).

    Lists come back as tuples; sections as Configs. ``to_dict``, ``to_yaml``, ``to_json`` and
    ``save`` serialize it; ``with_overrides`` returns a new, checked Config.
    """

    __slots__ = ("_data", "_path")

    def __init__(self, data: Mapping, _path: str = ""):
        object.__setattr__(self, "_data", data)
        object.__setattr__(self, "_path", _path)

    def _wrap(self, key, v):
        if isinstance(v, Mapping):
            return Config(v, f"{self._path}.{key}" if self._path else str(key))
        if isinstance(v, list):
            return tuple(self._wrap(key, x) for x in v)
        return v

    def __getitem__(self, key):
        if key not in self._data:
            where = f"'{self._path}'" if self._path else "the config"
            opts = ", ".join(repr(k) for k in sorted(self._data, key=str))
            raise KeyError(f"no key {key!r} in {where}; keys: {opts}")
        return self._wrap(key, self._data[key])

    def __getattr__(self, key):
        if key.startswith("__"):
            raise AttributeError(key)
        try:
            return self[key]
        except KeyError as e:
            raise AttributeError(e.args[0]) from None

    def __setattr__(self, key, value):
        raise ConfigError(f"config is read-only (tried to set {key!r}); use with_overrides")

    def __setitem__(self, key, value):
        raise ConfigError(f"config is read-only (tried to set {key!r}); use with_overrides")

    def __delattr__(self, key):
        raise ConfigError("config is read-only")

    def __iter__(self) -> Iterator:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return f"Config({self.to_dict()!r})"

    def __eq__(self, other) -> bool:
        if isinstance(other, Config):
            return self.to_dict() == other.to_dict()
        if isinstance(other, Mapping):
            return self.to_dict() == _plain(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def get_path(self, dotted: str, default: Any = ...):
        """The value at a dotted path (``"sim.timestep"``)."""
        node: Any = self
        for part in dotted.split("."):
            if not isinstance(node, Mapping) or part not in node:
                if default is not ...:
                    return default
                raise KeyError(f"no key {dotted!r} in the config")
            node = node[part]
        return node

    def to_dict(self) -> dict:
        """A deep copy as plain dicts and lists."""
        return copy.deepcopy(_plain(dict(self._data)))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)

    def to_json(self, **kw) -> str:
        return json.dumps(self.to_dict(), **kw)

    def save(self, path: str | os.PathLike) -> None:
        """Write YAML (``.yaml``/``.yml``) or JSON (any other suffix)."""
        path = os.fspath(path)
        text = self.to_yaml() if path.endswith((".yaml", ".yml")) else self.to_json(indent=2)
        with open(path, "w") as f:
            f.write(text)

    def with_overrides(self, overrides: Iterable[str]) -> Config:
        """A new checked Config with ``"a.b=value"`` overrides applied."""
        return load_config(self.to_dict(), overrides)


# ----------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------
def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=value"`` -> (["a", "b"], value parsed as YAML)."""
    if not isinstance(text, str) or "=" not in text:
        raise ConfigError(f"bad override {text!r}: expected KEY=VALUE with a dotted key, "
                          "e.g. sensors.noise=false")
    key, value = text.split("=", 1)
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p or not re.fullmatch(r"[A-Za-z0-9_\-]+", p) for p in parts):
        raise ConfigError(f"bad override {text!r}: the key {key!r} must be dot-separated names "
                          "like sim.timestep")
    return parts, _yaml_load(value, f"the value of override {text!r}")


def _normalize(d: dict) -> dict:
    for sec in _SHORTCUT_SECTIONS:
        if isinstance(d.get(sec), str):
            d[sec] = {"name": d[sec], "params": {}}
    return d


def _apply_override(d: dict, parts: list[str], value, text: str) -> None:
    node = d
    for i, p in enumerate(parts[:-1]):
        sub = node.get(p)
        if sub is None:
            sub = node[p] = {}
        elif isinstance(sub, str) and ".".join(parts[: i + 1]) in _SHORTCUT_SECTIONS:
            sub = node[p] = {"name": sub, "params": {}}
        elif not isinstance(sub, dict):
            path = ".".join(parts[: i + 1])
            raise ConfigError(f"bad override {text!r}: '{path}' is a {type_name(sub)}, "
                              "not a section")
        node = sub
    node[parts[-1]] = value


def _merge(base: Mapping, over: Mapping) -> dict:
    out = {k: (dict(v) if type(v).__name__ == "_Open" else copy.deepcopy(v))
           for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read(path_or_dict) -> dict:
    if isinstance(path_or_dict, Config):
        return path_or_dict.to_dict()
    if isinstance(path_or_dict, Mapping):
        return copy.deepcopy(_plain(path_or_dict))
    if isinstance(path_or_dict, str | os.PathLike):
        path = os.fspath(path_or_dict)
        if not os.path.exists(path):
            raise ConfigError(f"config file {path!r} does not exist")
        with open(path) as f:
            loaded = _yaml_load(f.read(), f"config file {path!r}")
        if loaded is None:
            return {}
        if not isinstance(loaded, Mapping):
            raise ConfigError(f"config file {path!r} must hold a mapping of sections "
                              f"({', '.join(DEFAULTS)}), got {type_name(loaded)}")
        return dict(loaded)
    raise ConfigError(f"load_config takes a YAML path, a dict or a Config, got "
                      f"{type(path_or_dict).__name__}")


def load_config(path_or_dict: str | os.PathLike | Mapping | None = None,
                overrides: Iterable[str] = ()) -> Config:
    """Read, override, check and lock a config (see the module docstring)."""
    d = _normalize(_read(path_or_dict if path_or_dict is not None else {}))
    if isinstance(overrides, str):
        overrides = [overrides]
    for text in overrides:
        parts, value = parse_override(text)
        _apply_override(d, parts, value, text)
        d = _normalize(d)
    check_keys(d, list(DEFAULTS), "")
    for sec, v in d.items():
        check_value(v, DEFAULTS[sec], sec)
    cfg = _merge(DEFAULTS, d)
    # world: name, object and params checked against that world's own defaults
    w = cfg["world"]
    mod_objects = worlds.objects(w["name"]) if isinstance(w["name"], str) else None
    if mod_objects is None:
        raise ConfigError(f"world.name: expected str, got {type_name(w['name'])}")
    if w["object"] is None:
        w["object"] = mod_objects[0]
    w["params"] = worlds.resolve_params(w["name"], w["object"], w["params"])
    # sim: solver names and positivity
    sim_settings(cfg["sim"])
    for k in ("duration",):
        if not cfg["sim"][k] > 0:
            raise ConfigError(f"sim.{k} must be positive, got {cfg['sim'][k]!r}")
    if cfg["sim"]["substeps"] < 1:
        raise ConfigError(f"sim.substeps must be at least 1, got {cfg['sim']['substeps']!r}")
    for k, v in cfg["sim"]["rates"].items():
        if isinstance(v, bool) or not isinstance(v, int | float) or v <= 0:
            raise ConfigError(f"sim.rates.{k}: expected a positive rate in Hz, got {v!r}")
    for k in ("joint_std", "force_std", "object_pos_std", "object_rot_std", "contact_pos_std"):
        if cfg["sensors"][k] < 0:
            raise ConfigError(f"sensors.{k} must be non-negative, got {cfg['sensors'][k]!r}")
    for k, v in cfg["randomize"].items():
        if k != "enabled" and not (0 < v[0] <= v[1]):
            raise ConfigError(f"randomize.{k}: expected [low, high] with 0 < low <= high, "
                              f"got {v!r}")
    c = cfg["controller"]
    if not isinstance(c["name"], str) or not c["name"]:
        raise ConfigError(f"controller.name: expected a controller name, got {c['name']!r}")
    return Config(cfg)


def default_config(world: str = "planar", obj: str | None = None) -> Config:
    """The defaults of every section for one world (thesis parameters)."""
    return load_config({"world": {"name": world, "object": obj}})


def float_check(v, path: str) -> float:
    """``v`` as a float, or a ConfigError naming ``path`` (for controllers' own params)."""
    check_value(v, 0.0, path)
    return float(v)


check_tree = check_tree  # re-exported for controllers validating their params sections
