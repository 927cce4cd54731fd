"""The static description of a multi-arm/hand system (thesis 2.1), built from MJCF plus a spec.

A spec names, per arm, its joints from base to wrist, its palm body (frame Sigma_a) and per
finger its joints and the site of its fingertip frame (Sigma_f); optionally the grasped object's
body. As a dict or the same in YAML::

    arms:
      - name: right
        joints: [r_j1, r_j2, r_j3]        # base to wrist, hinge or slide
        palm: r_palm                      # body whose frame is the palm/wrist frame
        fingers:
          - {name: index, joints: [r_i1, r_i2, r_i3], tip: r_index_tip, pad: r_index_pad}
    object: box                           # optional: body of the grasped object

``pad`` (optional) names the passive slide joint of an elastic fingertip pad (2.13).

The system's joint vector ``q`` (length ``n``) is ordered as the thesis orders it: arm 1's
joints, then arm 1's fingers' joints in spec order, then arm 2 and so on. Every other degree of
freedom of the MJCF (the object's joints, the pads, the environment) is not part of ``q`` and sits
at its reference value ``qpos0`` unless given.

``System`` is a JAX pytree: its only leaf is the MJX model (so masses, lengths and friction can
be randomized or differentiated and worlds can be vmapped); names and indices are static numpy.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from armhand_jax.errors import SpecError, closest_first, unknown_name

Array = jax.Array

_ARM_KEYS = ("name", "joints", "palm", "fingers")
_FINGER_KEYS = ("name", "joints", "tip", "pad")
_TOP_KEYS = ("arms", "object")
_CHAIN_JOINTS = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


@dataclasses.dataclass(frozen=True, eq=False)
class FingerInfo:
    """One finger: names and MuJoCo ids; ``q_index`` are its joints' positions in ``q``."""

    name: str
    arm: int
    joints: tuple[str, ...]
    joint_ids: np.ndarray
    tip: str
    tip_site_id: int
    tip_body_id: int
    q_index: np.ndarray
    pad: str | None = None
    pad_joint_id: int = -1


@dataclasses.dataclass(frozen=True, eq=False)
class ArmInfo:
    """One arm: its chain joints, palm body and fingers."""

    name: str
    joints: tuple[str, ...]
    joint_ids: np.ndarray
    palm: str
    palm_body_id: int
    q_index: np.ndarray  # positions of the arm's own joints in q
    fingers: tuple[FingerInfo, ...]


@dataclasses.dataclass(frozen=True, eq=False)
class _Meta:
    """Static part of a System (compared by identity, so jit caches per System)."""

    mj_model: Any
    arms: tuple[ArmInfo, ...]
    q_joint_ids: np.ndarray
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    object_body_id: int
    object_name: str | None
    spec: dict


def _names(m: mujoco.MjModel, objtype, count: int) -> list[str]:
    return [mujoco.mj_id2name(m, objtype, i) or "" for i in range(count)]


def _is_descendant(m: mujoco.MjModel, body: int, ancestor: int, strict: bool = False) -> bool:
    if body == ancestor:
        return not strict
    while body > 0:
        body = int(m.body_parentid[body])
        if body == ancestor:
            return True
    return ancestor == 0


def _load_spec(spec: Mapping | str | os.PathLike) -> dict:
    if isinstance(spec, Mapping):
        return dict(spec)
    import yaml

    text = str(spec)
    if os.path.exists(text):
        with open(text) as f:
            text = f.read()
    try:
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise SpecError(f"system spec is not valid YAML: {e}") from None
    if not isinstance(loaded, Mapping):
        raise SpecError("system spec must be a mapping with key 'arms' (and optionally 'object')")
    return dict(loaded)


def _check_keys(d: Any, valid: Sequence[str], where: str, required: Sequence[str]) -> None:
    if not isinstance(d, Mapping):
        raise SpecError(
            f"{where} must be a mapping with keys {list(valid)}, got {type(d).__name__}")
    for k in d:
        if k not in valid:
            opts = ", ".join(repr(v) for v in closest_first(str(k), valid))
            raise SpecError(f"unknown key {k!r} in {where}; valid keys: {opts}")
    for k in required:
        if k not in d:
            raise SpecError(f"missing key {k!r} in {where}")


class System:
    """Static description of a tree-structured multi-arm/hand system; a JAX pytree.

    Attributes:
      model: the MJX model (``mjx.Model``), the only pytree leaf.
      n: length of the system joint vector q.
      arms: per-arm :class:`ArmInfo`, each with its :class:`FingerInfo` tuple.
      fingers: all fingers in q order (arm 1's first).
    """

    def __init__(self, model: mjx.Model, meta: _Meta):
        self.model = model
        self._meta = meta

    # ----- construction -------------------------------------------------------------------
    @classmethod
    def from_mjcf(cls, path_or_xml: str | os.PathLike, spec) -> System:
        """Build from an MJCF file path or an MJCF XML string, plus a spec (dict or YAML)."""
        text = str(path_or_xml)
        try:
            if text.lstrip().startswith("<"):
                m = mujoco.MjModel.from_xml_string(text)
            else:
                m = mujoco.MjModel.from_xml_path(text)
        except ValueError as e:
            raise SpecError(f"could not load MJCF {text[:80]!r}: {e}") from None
        return cls.from_model(m, spec)

    @classmethod
    def from_model(cls, mj_model: mujoco.MjModel, spec, impl: str = "jax") -> System:
        """Build from a compiled ``mujoco.MjModel`` plus a spec (dict or YAML text/path)."""
        meta = _build_meta(mj_model, _load_spec(spec))
        return cls(mjx.put_model(mj_model, impl=impl), meta)

    def with_model(self, model: mjx.Model) -> System:
        """The same structure over another (randomized, nominal, batched) MJX model."""
        return System(model, self._meta)

    # ----- static structure ---------------------------------------------------------------
    @property
    def mj_model(self) -> mujoco.MjModel:
        """The host MuJoCo model this system was built from (for CPU MuJoCo and export)."""
        return self._meta.mj_model

    @property
    def arms(self) -> tuple[ArmInfo, ...]:
        return self._meta.arms

    @property
    def fingers(self) -> tuple[FingerInfo, ...]:
        return tuple(f for a in self._meta.arms for f in a.fingers)

    @property
    def spec(self) -> dict:
        return self._meta.spec

    @property
    def n(self) -> int:
        return int(self._meta.q_joint_ids.shape[0])

    @property
    def n_fingers(self) -> int:
        return len(self.fingers)

    @property
    def joint_names(self) -> tuple[str, ...]:
        m = self.mj_model
        return tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(j))
                     for j in self._meta.q_joint_ids)

    @property
    def qpos_adr(self) -> np.ndarray:
        """(n,) addresses of q's entries in MuJoCo's qpos."""
        return self._meta.qpos_adr

    @property
    def dof_adr(self) -> np.ndarray:
        """(n,) addresses of q's entries in MuJoCo's qvel (columns of MuJoCo Jacobians)."""
        return self._meta.dof_adr

    @property
    def object_body_id(self) -> int:
        """MuJoCo body id of the object, or -1 when the spec names none."""
        return self._meta.object_body_id

    @property
    def tip_site_ids(self) -> np.ndarray:
        return np.array([f.tip_site_id for f in self.fingers], dtype=np.int32)

    @property
    def tip_body_ids(self) -> np.ndarray:
        return np.array([f.tip_body_id for f in self.fingers], dtype=np.int32)

    @property
    def palm_body_ids(self) -> np.ndarray:
        return np.array([a.palm_body_id for a in self.arms], dtype=np.int32)

    @property
    def finger_arm(self) -> np.ndarray:
        """(N,) index of the arm each finger belongs to."""
        return np.array([f.arm for f in self.fingers], dtype=np.int32)

    @property
    def pad_dof_adr(self) -> np.ndarray:
        """(N,) qvel address of each finger's pad slide joint, -1 where it has none."""
        m = self.mj_model
        return np.array([int(m.jnt_dofadr[f.pad_joint_id]) if f.pad_joint_id >= 0 else -1
                         for f in self.fingers], dtype=np.int32)

    # ----- q <-> MuJoCo state -------------------------------------------------------------
    def qpos(self, q: Array, qpos_ref: Array | None = None) -> Array:
        """(n,) system joints -> (nq,) MuJoCo qpos; other coordinates from ``qpos_ref``
        (default: the model's reference configuration qpos0)."""
        base = self.model.qpos0 if qpos_ref is None else qpos_ref
        base = jnp.asarray(base, dtype=jnp.result_type(q, base))
        return base.at[self.qpos_adr].set(q)

    def qvel(self, qd: Array, qvel_ref: Array | None = None) -> Array:
        """(n,) system joint velocities -> (nv,) MuJoCo qvel (others zero unless given)."""
        nv = self.mj_model.nv
        base = jnp.zeros(nv, dtype=qd.dtype) if qvel_ref is None else qvel_ref
        return base.at[self.dof_adr].set(qd)

    def q_from_qpos(self, qpos: Array) -> Array:
        """(nq,) MuJoCo qpos -> (n,) system joints."""
        return qpos[self.qpos_adr]

    def q0(self) -> Array:
        """(n,) the system joints at the model's reference configuration."""
        return jnp.asarray(self.mj_model.qpos0[self.qpos_adr])

    def __repr__(self) -> str:
        arms = ", ".join(f"{a.name}({len(a.joints)}+{[len(f.joints) for f in a.fingers]})"
                         for a in self.arms)
        return f"System(n={self.n}, arms=[{arms}], object={self._meta.object_name!r})"


jax.tree_util.register_pytree_node(
    System, lambda s: ((s.model,), s._meta), lambda meta, ch: System(ch[0], meta)
)


def _build_meta(m: mujoco.MjModel, spec: dict) -> _Meta:
    _check_keys(spec, _TOP_KEYS, "the system spec", required=("arms",))
    arms_spec = spec["arms"]
    if not isinstance(arms_spec, Sequence) or isinstance(arms_spec, str) or not arms_spec:
        raise SpecError("'arms' must be a non-empty list of arm specs")

    joint_names = _names(m, mujoco.mjtObj.mjOBJ_JOINT, m.njnt)
    body_names = _names(m, mujoco.mjtObj.mjOBJ_BODY, m.nbody)
    site_names = _names(m, mujoco.mjtObj.mjOBJ_SITE, m.nsite)

    def joint_id(name: str, where: str) -> int:
        if not isinstance(name, str) or name not in joint_names:
            raise unknown_name("joint", str(name), joint_names, where)
        j = joint_names.index(name)
        if int(m.jnt_type[j]) not in _CHAIN_JOINTS:
            raise SpecError(f"joint {name!r} in {where} is not a hinge or slide joint; "
                            "arm and finger chains take hinge or slide joints only")
        return j

    def body_id(name: str, where: str) -> int:
        if not isinstance(name, str) or name not in body_names:
            raise unknown_name("body", str(name), body_names, where)
        return body_names.index(name)

    seen: dict[str, str] = {}
    q_ids: list[int] = []
    arms: list[ArmInfo] = []
    arm_names: set[str] = set()
    finger_names: set[str] = set()

    def claim(jname: str, where: str) -> None:
        if jname in seen:
            raise SpecError(f"joint {jname!r} is listed twice: in {seen[jname]} and in {where}")
        seen[jname] = where

    def check_chain(ids: list[int], names: list[str], root: int, where: str) -> None:
        prev = root
        for j, jn in zip(ids, names, strict=True):
            b = int(m.jnt_bodyid[j])
            if not _is_descendant(m, b, prev):
                raise SpecError(
                    f"joint {jn!r} in {where} is not on a body that descends from "
                    f"{body_names[prev]!r}; list a chain's joints from base to tip")
            prev = b

    for ia, a in enumerate(arms_spec):
        where_a = f"arms[{ia}]"
        _check_keys(a, _ARM_KEYS, where_a, required=("name", "joints", "palm"))
        aname = str(a["name"])
        where_a = f"arm {aname!r}"
        if aname in arm_names:
            raise SpecError(f"arm name {aname!r} is used twice")
        arm_names.add(aname)
        ajoints = list(a["joints"])
        if not ajoints:
            raise SpecError(f"{where_a} lists no joints")
        aids = [joint_id(j, where_a) for j in ajoints]
        for j in ajoints:
            claim(j, where_a)
        check_chain(aids, ajoints, 0, where_a)
        palm = body_id(a["palm"], where_a)
        last_arm_body = int(m.jnt_bodyid[aids[-1]])
        if not _is_descendant(m, palm, last_arm_body):
            raise SpecError(f"palm {a['palm']!r} of {where_a} does not descend from the body of "
                            f"its last joint {ajoints[-1]!r} ({body_names[last_arm_body]!r})")
        arm_q = np.arange(len(q_ids), len(q_ids) + len(aids))
        q_ids.extend(aids)
        fingers: list[FingerInfo] = []
        for jf, fs in enumerate(a.get("fingers") or []):
            where_f = f"{where_a} fingers[{jf}]"
            _check_keys(fs, _FINGER_KEYS, where_f, required=("name", "joints", "tip"))
            fname = str(fs["name"])
            where_f = f"finger {fname!r} of {where_a}"
            if fname in finger_names:
                raise SpecError(f"finger name {fname!r} is used twice")
            finger_names.add(fname)
            fjoints = list(fs["joints"])
            if not fjoints:
                raise SpecError(f"{where_f} lists no joints")
            fids = [joint_id(j, where_f) for j in fjoints]
            for j in fjoints:
                claim(j, where_f)
            first_body = int(m.jnt_bodyid[fids[0]])
            if not _is_descendant(m, first_body, palm, strict=True):
                raise SpecError(f"joint {fjoints[0]!r} of {where_f} does not descend from its "
                                f"palm {a['palm']!r}")
            check_chain(fids, fjoints, palm, where_f)
            tip = fs["tip"]
            if not isinstance(tip, str) or tip not in site_names:
                raise unknown_name("site", str(tip), site_names, where_f)
            sid = site_names.index(tip)
            last_body = int(m.jnt_bodyid[fids[-1]])
            sbody = int(m.site_bodyid[sid])
            # The tip must be rigidly attached to the finger's last body: on it, or on a
            # descendant reached through bodies without joints.
            b, rigid = sbody, True
            while b != last_body:
                if m.body_jntnum[b] > 0 or b == 0:
                    rigid = False
                    break
                b = int(m.body_parentid[b])
            if not rigid:
                raise SpecError(
                    f"tip site {tip!r} of {where_f} is on body {body_names[sbody]!r}, not on the "
                    f"finger's last body {body_names[last_body]!r} (nor rigidly attached to it)")
            pad, pad_id = fs.get("pad"), -1
            if pad is not None:
                if not isinstance(pad, str) or pad not in joint_names:
                    raise unknown_name("joint", str(pad), joint_names, where_f + " (pad)")
                pad_id = joint_names.index(pad)
                if int(m.jnt_type[pad_id]) != int(mujoco.mjtJoint.mjJNT_SLIDE):
                    raise SpecError(f"pad joint {pad!r} of {where_f} must be a slide joint")
                if not _is_descendant(m, int(m.jnt_bodyid[pad_id]), last_body):
                    raise SpecError(f"pad joint {pad!r} of {where_f} does not descend from the "
                                    f"finger's last body {body_names[last_body]!r}")
                claim(pad, where_f + " (pad)")
            f_q = np.arange(len(q_ids), len(q_ids) + len(fids))
            q_ids.extend(fids)
            fingers.append(FingerInfo(
                name=fname, arm=ia, joints=tuple(fjoints), joint_ids=np.array(fids),
                tip=tip, tip_site_id=sid, tip_body_id=sbody, q_index=f_q,
                pad=pad, pad_joint_id=pad_id))
        arms.append(ArmInfo(name=aname, joints=tuple(ajoints), joint_ids=np.array(aids),
                            palm=a["palm"], palm_body_id=palm, q_index=arm_q,
                            fingers=tuple(fingers)))

    obj_name = spec.get("object")
    obj_id = -1
    if obj_name is not None:
        obj_id = body_id(obj_name, "'object'")

    q_ids_np = np.array(q_ids, dtype=np.int32)
    return _Meta(
        mj_model=m, arms=tuple(arms), q_joint_ids=q_ids_np,
        qpos_adr=np.asarray(m.jnt_qposadr[q_ids_np], dtype=np.int32),
        dof_adr=np.asarray(m.jnt_dofadr[q_ids_np], dtype=np.int32),
        object_body_id=obj_id, object_name=obj_name, spec=spec)
