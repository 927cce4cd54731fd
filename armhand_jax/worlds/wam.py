"""The chapter 5 set-up (thesis 5.2) as MJCF: a 7-DOF arm with Barrett WAM kinematics, a
BarrettHand-like three-finger underactuated hand, a wrist force/torque sensor, fingertip pads,
an object with a handle, a horizontal table for the final press, and the "human" wrench.

Arm: the WAM's published standard Denavit-Hartenberg parameters (a, alpha, d; metres, rad):

    1: (0, -pi/2, 0)      2: (0, pi/2, 0)      3: (0.045, -pi/2, 0.55)   4: (-0.045, pi/2, 0)
    5: (0, -pi/2, 0.3)    6: (0, pi/2, 0)      7: (0, 0, 0.06)

with the joint ranges of the WAM user manual. Link masses, centres of mass and (diagonal parts
of the) inertias follow the "Barrett WAM inertial specifications" (7-DOF, link frames),
approximately: the off-diagonal products of inertia are dropped. The world frame is the WAM
base frame (origin at the shoulder, z up).

Hand (BarrettHand BH-280-like, approximate dimensions): a palm on the flange with a wrist
force/torque sensor (MuJoCo ``force`` and ``torque`` sensors on the site ``wrist_ft`` of the
palm body, whose parent is link 7: they measure the wrench the arm applies to the hand side,
in the site frame); three fingers F1, F2 (side by side) and F3 (the thumb, opposite). The spread
is fixed at zero, so it is not modelled as a joint; each finger has a proximal and a distal
joint coupled by an equality constraint q_distal = ratio * q_proximal (the BarrettHand's 1/3,
i.e. 48 deg of distal travel for 140 deg proximal) and one motor on the proximal joint:
3 finger motors + 7 arm motors. Both finger joints are in q (thesis order: arm, F1, F2, F3), so
the kinematics see the real finger shape; ``meta["actuated"]`` says which q joints carry a motor
and ``meta["couplings"]`` lists (distal, proximal, ratio) in q indices.

Fingertip normal-force sensing: elastic pads as in the planar world (a passive slide joint whose
coordinate is the compression, force k·Δl), mounted at the distal tip and turned so that at the
initial flexion the pads face the object's side faces along their normals.

Object: a box (grasped on two opposite side faces, thumb against F1 and F2, symmetric about its
centre of mass as in Fig. 5.2) with a handle (a bar on top, part of the same body, no
collisions); the human push/pull acts at the handle site (:func:`human_wrench`, applied by the
engine through ``xfrc_applied``). The table is a horizontal plane just above the object's bottom
at the end of the 5.2 trajectory (-0.5 m along z, +0.3 m along x), so the final press happens.
Collisions: pads-object and object-table only.

Creep of the held object: MuJoCo's friction is soft. A friction row of an elliptic cone with
regulariser R (``(1 - d)/d`` times the contact's inverse weight, divided by ``impratio``) and
reference acceleration ``-B v`` (``B = 2 / (dmax timeconst)``) carries a force f only while its
contact slips at ``v = R f / B``, so the object's weight, shared by the three pads, makes it
creep down through the grasp at about ``R m g / (3 B)`` however well the normal forces are
regulated. With solimp d0 = 0.99 (R = 0.257, B = 1001 1/s) that is 0.34 mm/s predicted, 0.36
mm/s measured under the chapter 5 controller (8.6 mm over the 24 s grasp of 5.2; fingers and
forces steady to 1e-4 rad and 1e-3 N); the measured rate follows R (d0 = 0.997: 0.100
predicted, 0.111 measured; impratio 2: 0.168, 0.184; d0 = 0.998: 0.067, 0.074). Stiffer
friction does not hold: d0 = 0.999 or impratio = 4 lets the object roll and slide out of
balance in the grasp (13 and 43 mm in 10 s, a pad force down to 0.3 N); more solver
iterations do not change that, and MJX has no noslip solver. The stiffer contact also passes
more sensor noise into the grasp: with the 4.2 noise the normal-force ripple grows from
0.03-0.05 N RMS (d0 = 0.99) to 0.12-0.21 N (0.997, 0.998) and the object creeps 1.45-1.5 mm/s
instead of 0.38 mm/s. The default stays d0 = 0.99; configs/ch5_arm_hand.yaml (no noise, as
the experiment) sets 0.998, 1.8 mm of creep over the 24 s grasp.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping

import jax.numpy as jnp
import mujoco
import numpy as np

from armhand_jax.errors import ConfigError
from armhand_jax.worlds import _ik
from armhand_jax.worlds._mjcf import contact_friction, fmt, keyframe_block, option_block
from armhand_jax.worlds.planar import contact_stiffness, merge

OBJECTS = ("handle_box",)
N_LINKS = 7

_DH = [  # a, alpha, d
    (0.0, -np.pi / 2, 0.0), (0.0, np.pi / 2, 0.0), (0.045, -np.pi / 2, 0.55),
    (-0.045, np.pi / 2, 0.0), (0.0, -np.pi / 2, 0.3), (0.0, np.pi / 2, 0.0), (0.0, 0.0, 0.06)]
_RANGE = [(-2.6, 2.6), (-2.0, 2.0), (-2.8, 2.8), (-0.9, 3.1), (-4.76, 1.24), (-1.6, 1.6),
          (-3.0, 3.0)]
# Barrett WAM inertial specifications (7-DOF), approximate: mass (kg), CoM in link frame i (m),
# principal moments (kg m^2; off-diagonal products dropped).
_MASS = [10.7677, 3.8749, 1.8023, 2.4007, 0.1238, 0.4177, 0.0691]
_COM = [(-0.00443, 0.12189, -0.00066), (-0.00237, -0.01542, 0.03106),
        (-0.03826, 0.20751, 0.00003), (0.00499, -0.00023, 0.13272),
        (0.00009, 0.00436, -0.00511), (-0.00012, -0.02468, -0.01703),
        (-0.00008, 0.00016, -0.00324)]
_INERTIA = [(0.13488, 0.11328, 0.09046), (0.02141, 0.01559, 0.01378),
            (0.05911, 0.00325, 0.05927), (0.01492, 0.01483, 0.00294),
            (0.00005, 0.00008, 0.00006), (0.00056, 0.00024, 0.00045),
            (0.00004, 0.00004, 0.00007)]

DEFAULTS: dict = {
    "gravity": [0.0, 0.0, -9.81],
    "links": {
        "mass": list(_MASS),
        "length_scale": [1.0] * 7,   # factors on each link's DH offsets (a_i, d_i)
    },
    "joint_damping": 0.5,            # N m s/rad, arm joints (viscous friction of the drives)
    "armature": 0.05,                # kg m^2, arm joints (reflected rotor inertia, approximate)
    "hand": {
        "palm_mass": 0.9,            # BH-280 about 1.2 kg in all
        "palm_height": 0.084,        # flange to finger knuckles
        "knuckle_radius": 0.08,      # knuckles at x = +-r (F1/F2 at +r, F3 at -r), palm frame
        "finger_spacing": 0.05,      # F1 and F2 at y = +-spacing/2
        "proximal_length": 0.07,
        "distal_length": 0.058,
        "distal_offset": 0.35,       # rad, fixed bend of the distal link at zero flexion
        "coupling_ratio": 1.0 / 3.0,   # q_distal = ratio * q_proximal
        "proximal_mass": 0.08,
        "distal_mass": 0.05,
        "finger_damping": 0.05,
        "finger_range": [0.0, 2.44],   # proximal (140 deg)
    },
    # fingertip pads (normal-force sensing, k·Δl); 20 g keeps the pad stable at 1 ms steps
    "pad": {"stiffness": 2000.0, "damping": 20.0, "rest_length": 0.015, "radius": 0.006,
            "mass": 0.02},
    "friction": 1.0,
    # pad-object pairs; solimp d0 sets the creep of the held object under soft friction (see
    # the module notes): 0.99 creeps 0.36 mm/s, 0.998 0.074 mm/s without sensor noise, but
    # 1.5 mm/s with the 4.2 noise (0.99: 0.38); 0.999 loses the grasp
    "contact": {"condim": 3, "solref": [0.002, 1.0],
                "solimp": [0.99, 0.999, 0.0005, 0.5, 2.0], "margin": 0.0},
    "handle_box": {
        "mass": 0.4,
        "half_size": [None, 0.05, 0.06],  # along the grasp axis (set by the grasp), y, z
        "handle_length": 0.10,
        "handle_height": 0.05,           # bar standing off the +x_o face
        "handle_radius": 0.01,
    },
    "grasp": {
        "normal_force": [5.0, 5.0, 10.0],   # 5.2.1: 5 N (F1, F2), 10 N (thumb)
        "flexion": 0.1,                    # rad, proximal flexion of the initial grasp
        # initial wrist pose (world = WAM base frame): palm pointing down, yaw about z
        "palm_pos": [0.45, 0.0, 0.3],
        # rad; the object's x axis is the palm's y axis, parallel to the world x at yaw pi/2
        # (the end of the 5.2 trajectory), so the motion turns the object by 0.5 rad
        "palm_yaw": 1.0708,
    },
    "trajectory": {"displacement": [0.3, 0.0, -0.5]},   # 5.2: x +0.3 m, z -0.5 m
    "table": {"press": 0.005, "friction": 0.8},  # table top this far above the final bottom
    "human": {                                    # push/pull on the handle (human_wrench)
        "t_start": 25.0, "t_end": 31.0, "amplitude": 10.0, "lobes": 4,
        "direction": [1.0, 0.0, 0.0],
    },
}


def default_params(obj: str) -> dict:
    if obj not in OBJECTS:
        raise ConfigError(f"world.object: {obj!r} is not an object of world 'wam'; valid: "
                          + ", ".join(repr(o) for o in OBJECTS))
    return copy.deepcopy(DEFAULTS)


# ----------------------------------------------------------------------------------------
# The human push/pull (jax)
# ----------------------------------------------------------------------------------------
def human_force(t, params: Mapping):
    """(3,) force of the human on the handle at time ``t`` (world frame), N.

    Alternating push/pull lobes ``amplitude * sin(pi * lobes * s)``, ``s = (t - t_start) /
    (t_end - t_start)``, along ``direction``, zero outside [t_start, t_end]; smooth (C^1) at
    both ends for an even or odd number of lobes alike.
    """
    t0, t1 = params["t_start"], params["t_end"]
    d = jnp.asarray(params["direction"], dtype=float)
    d = d / jnp.linalg.norm(d)
    s = jnp.clip((jnp.asarray(t, dtype=float) - t0) / (t1 - t0), 0.0, 1.0)
    window = jnp.sin(jnp.pi * s) ** 2
    return params["amplitude"] * jnp.sin(jnp.pi * params["lobes"] * s) * window * d


def human_wrench(t, params: Mapping, r_handle=None):
    """(6,) [force; torque] about the object's CoM (world frame) of the human's push/pull on the
    handle, for ``MjData.xfrc_applied`` of the object body (which MuJoCo applies at the CoM).

    ``r_handle`` (3,): the handle point relative to the object CoM in the world frame (the
    handle site position minus the object's ``xipos``); None: no torque.
    """
    f = human_force(t, params)
    tau = jnp.zeros(3) if r_handle is None else jnp.cross(jnp.asarray(r_handle), f)
    return jnp.concatenate([f, tau])


# ----------------------------------------------------------------------------------------
# MJCF
# ----------------------------------------------------------------------------------------
def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _quat_rx(a):
    return [np.cos(a / 2), np.sin(a / 2), 0.0, 0.0]


def _arm_link(i: int, p: Mapping, inner: str, pos, quat) -> str:
    a, al, d = _DH[i]
    sc = p["links"]["length_scale"][i]
    a, d = a * sc, d * sc
    R = _rot_x(al)
    com = np.array([a, 0.0, d]) + R @ np.array(_COM[i])
    Ib = R @ np.diag(_INERTIA[i]) @ R.T
    n = i + 1
    lo, hi = _RANGE[i]
    seg = (f'  <geom name="wam_link{n}_geom" type="capsule" fromto="0 0 0 {fmt([a, 0, d])}" '
           f'size="0.04" contype="0" conaffinity="0" group="1" mass="0" '
           f'rgba="0.75 0.75 0.78 1"/>\n') if abs(a) + abs(d) > 0 else ""
    return (
        f'<body name="wam_link{n}" pos="{fmt(pos)}" quat="{fmt(quat)}">\n'
        f'  <joint name="wam_j{n}" type="hinge" axis="0 0 1" range="{fmt([lo, hi])}" '
        f'damping="{fmt(p["joint_damping"])}" armature="{fmt(p["armature"])}"/>\n'
        f'  <inertial pos="{fmt(com)}" mass="{fmt(p["links"]["mass"][i])}" '
        f'fullinertia="{fmt([Ib[0, 0], Ib[1, 1], Ib[2, 2], Ib[0, 1], Ib[0, 2], Ib[1, 2]])}"/>\n'
        f"{seg}{inner}</body>\n")


def _finger_geometry(h: Mapping, f: int):
    """Knuckle position (palm frame) and the sign of the flexion axis of finger f (0, 1, 2)."""
    r, sp = h["knuckle_radius"], h["finger_spacing"]
    y = [sp / 2, -sp / 2, 0.0][f]
    x = r if f < 2 else -r
    return np.array([x, y, h["palm_height"]]), (1.0 if f < 2 else -1.0)


def _finger_xml(f: int, p: Mapping, pad_angle: float) -> str:
    """Finger f: proximal and distal links in the x-z plane of the palm; flexion curls the
    finger towards the palm axis (about -y for F1/F2 at +x, +y for F3 at -x)."""
    h, pad = p["hand"], p["pad"]
    knuckle, sgn = _finger_geometry(h, f)
    axis = [0.0, -sgn, 0.0]
    Lp, Ld = h["proximal_length"], h["distal_length"]
    n = f + 1
    lo, hi = h["finger_range"]
    # the distal body is bent by distal_offset at zero flexion; the pad turned by pad_angle
    q_off = [np.cos(h["distal_offset"] / 2), 0.0, -sgn * np.sin(h["distal_offset"] / 2), 0.0]
    q_pad = [np.cos(pad_angle / 2), 0.0, -sgn * np.sin(pad_angle / 2), 0.0]
    l, rp = pad["rest_length"], pad["radius"]
    return (
        f'<body name="f{n}_prox" pos="{fmt(knuckle)}">\n'
        f'  <joint name="f{n}_j1" type="hinge" axis="{fmt(axis)}" range="{fmt([lo, hi])}" '
        f'damping="{fmt(h["finger_damping"])}"/>\n'
        f'  <inertial pos="0 0 {fmt(Lp / 2)}" mass="{fmt(h["proximal_mass"])}" '
        f'diaginertia="{fmt([4e-5, 4e-5, 5e-6])}"/>\n'
        f'  <geom type="capsule" fromto="0 0 0 0 0 {fmt(Lp)}" size="0.011" contype="0" '
        f'conaffinity="0" group="1" mass="0" rgba="0.2 0.2 0.2 1"/>\n'
        f'  <body name="f{n}_dist" pos="0 0 {fmt(Lp)}" quat="{fmt(q_off)}">\n'
        f'    <joint name="f{n}_j2" type="hinge" axis="{fmt(axis)}" '
        f'range="{fmt([lo, hi * p["hand"]["coupling_ratio"]])}" '
        f'damping="{fmt(h["finger_damping"])}"/>\n'
        f'    <inertial pos="0 0 {fmt(Ld / 2)}" mass="{fmt(h["distal_mass"])}" '
        f'diaginertia="{fmt([2e-5, 2e-5, 3e-6])}"/>\n'
        f'    <geom type="capsule" fromto="0 0 0 0 0 {fmt(Ld)}" size="0.01" contype="0" '
        f'conaffinity="0" group="1" mass="0" rgba="0.2 0.2 0.2 1"/>\n'
        f'    <site name="f{n}_tip" pos="0 0 {fmt(Ld)}" quat="{fmt(q_pad)}" size="0.004"/>\n'
        f'    <body name="f{n}_pad_body" pos="0 0 {fmt(Ld)}" quat="{fmt(q_pad)}">\n'
        f'      <joint name="f{n}_pad" type="slide" axis="0 0 -1" '
        f'stiffness="{fmt(pad["stiffness"])}" damping="{fmt(pad["damping"])}" springref="0" '
        f'limited="false"/>\n'
        f'      <inertial pos="0 0 {fmt(l - rp)}" mass="{fmt(pad["mass"])}" '
        f'diaginertia="{fmt([1e-7, 1e-7, 1e-7])}"/>\n'
        f'      <geom name="f{n}_pad_geom" type="sphere" pos="0 0 {fmt(l - rp)}" '
        f'size="{fmt(rp)}" contype="0" conaffinity="0" mass="0" rgba="0.9 0.3 0.2 1"/>\n'
        f"    </body>\n"
        f"  </body>\n"
        f"</body>\n")


def _hand_xml(p: Mapping, pad_angles) -> str:
    h = p["hand"]
    fingers = "".join(_finger_xml(f, p, pad_angles[f]) for f in range(3))
    return (
        f'<body name="palm" pos="0 0 0">\n'
        f'  <inertial pos="0 0 0.04" mass="{fmt(h["palm_mass"])}" '
        f'diaginertia="{fmt([1.5e-3, 1.5e-3, 1.2e-3])}"/>\n'
        f'  <geom type="cylinder" fromto="0 0 0 0 0 {fmt(h["palm_height"])}" size="0.045" '
        f'contype="0" conaffinity="0" group="1" mass="0" rgba="0.3 0.3 0.3 1"/>\n'
        f'  <site name="wrist_ft" pos="0 0 0" size="0.01"/>\n'
        f'  <site name="palm_site" pos="0 0 {fmt(h["palm_height"])}" size="0.006"/>\n'
        f"{fingers}</body>\n")


def _arm_xml(p: Mapping, pad_angles) -> str:
    inner = _hand_xml(p, pad_angles)
    for i in reversed(range(7)):
        if i == 6:
            a, al, d = _DH[6]
            sc = p["links"]["length_scale"][6]
            inner = inner.replace('<body name="palm" pos="0 0 0">',
                                  f'<body name="palm" pos="{fmt([a * sc, 0, d * sc])}">', 1)
        if i == 0:
            pos, quat = [0, 0, 0], [1, 0, 0, 0]
        else:
            a, al, d = _DH[i - 1]
            sc = p["links"]["length_scale"][i - 1]
            pos, quat = [a * sc, 0, d * sc], _quat_rx(al)
        inner = _arm_link(i, p, inner, pos, quat)
    return inner


def _object_xml(p: Mapping, obj_pos, obj_quat, half) -> str:
    """The box with a handle: a vertical bar standing off its +x_o face (object frame)."""
    o = p["handle_box"]
    hx, hy, hz = half
    m = o["mass"]
    I = m / 3.0 * np.array([hy * hy + hz * hz, hx * hx + hz * hz, hx * hx + hy * hy])
    out = hx + o["handle_height"]
    L = o["handle_length"] / 2
    br = "contype=\"0\" conaffinity=\"0\" group=\"1\" mass=\"0\" rgba=\"0.4 0.2 0.1 1\""
    return (
        f'<body name="object" pos="{fmt(obj_pos)}" quat="{fmt(obj_quat)}">\n'
        f'  <freejoint name="object_free"/>\n'
        f'  <inertial pos="0 0 0" mass="{fmt(m)}" diaginertia="{fmt(I)}"/>\n'
        f'  <geom name="object_geom" type="box" size="{fmt([hx, hy, hz])}" contype="0" '
        f'conaffinity="0" mass="0" rgba="0.8 0.65 0.4 1"/>\n'
        f'  <geom name="handle_bar" type="capsule" fromto="{fmt([out, 0, -L])} '
        f'{fmt([out, 0, L])}" size="{fmt(o["handle_radius"])}" {br}/>\n'
        f'  <geom type="capsule" fromto="{fmt([hx, 0, -L])} {fmt([out, 0, -L])}" '
        f'size="0.006" {br}/>\n'
        f'  <geom type="capsule" fromto="{fmt([hx, 0, L])} {fmt([out, 0, L])}" '
        f'size="0.006" {br}/>\n'
        f'  <site name="handle" pos="{fmt([out, 0, 0])}" size="0.008"/>\n'
        f'  <site name="object_site" size="0.005"/>\n'
        f"</body>\n")


def mjcf(obj: str, p: Mapping, sim: Mapping | None, keyframe: str = "", *,
         layout: Mapping | None = None) -> str:
    """The MJCF text; ``layout`` (pad angles, object pose and size, table height) comes from the
    initial grasp (:func:`grasp_layout`); the default layout is recomputed from ``p``."""
    if layout is None:
        layout = grasp_layout(p)
    c = p["contact"]
    fr = contact_friction(p["friction"])
    pairs = "".join(
        f'    <pair name="pad{f}_object" geom1="f{f}_pad_geom" geom2="object_geom" '
        f'condim="{int(c["condim"])}" friction="{fmt(fr)}" solref="{fmt(c["solref"])}" '
        f'solimp="{fmt(c["solimp"])}" margin="{fmt(c["margin"])}"/>\n' for f in range(1, 4))
    tf = p["table"]["friction"]
    pairs += (f'    <pair name="object_table" geom1="object_geom" geom2="table" condim="3" '
              f'friction="{fmt(contact_friction(tf))}" solref="0.005 1" '
              f'solimp="0.95 0.99 0.001"/>\n')
    ratio = p["hand"]["coupling_ratio"]
    eqs = "".join(f'    <joint name="f{f}_coupling" joint1="f{f}_j2" joint2="f{f}_j1" '
                  f'polycoef="0 {fmt(ratio)} 0 0 0" solref="0.002 1" solimp="0.99 0.999 0.001"/>\n'
                  for f in range(1, 4))
    motors = "".join(f'    <motor name="wam_m{i}" joint="wam_j{i}" gear="1"/>\n'
                     for i in range(1, 8))
    motors += "".join(f'    <motor name="f{f}_m" joint="f{f}_j1" gear="1"/>\n'
                      for f in range(1, 4))
    sensors = ('    <force name="wrist_force" site="wrist_ft"/>\n'
               '    <torque name="wrist_torque" site="wrist_ft"/>\n'
               + "".join(f'    <jointpos name="f{f}_pad_compression" joint="f{f}_pad"/>\n'
                         for f in range(1, 4)))
    zt = layout["table_z"]
    return (
        f'<mujoco model="wam_barretthand_{obj}">\n'
        f'  <compiler angle="radian" autolimits="true"/>\n'
        f"  {option_block(sim, p['gravity'])}\n"
        f"  <worldbody>\n"
        f'    <light pos="0.5 -1 1.5" dir="0 1 -1"/>\n'
        f'    <geom name="table" type="plane" pos="0 0 {fmt(zt)}" size="0 0 0.05" contype="0" '
        f'conaffinity="0" rgba="0.6 0.5 0.4 1"/>\n'
        f'    <geom name="pedestal" type="cylinder" fromto="0 0 -0.9 0 0 -0.35" size="0.08" '
        f'contype="0" conaffinity="0" group="1" rgba="0.4 0.4 0.45 1"/>\n'
        f"{_arm_xml(p, layout['pad_angles'])}"
        f"{_object_xml(p, layout['object_pos'], layout['object_quat'], layout['half_size'])}"
        f"  </worldbody>\n"
        f"  <contact>\n{pairs}  </contact>\n"
        f"  <equality>\n{eqs}  </equality>\n"
        f"  <actuator>\n{motors}  </actuator>\n"
        f"  <sensor>\n{sensors}  </sensor>\n"
        f"{keyframe}"
        f"</mujoco>\n")


def spec() -> dict:
    return {"arms": [{
        "name": "wam", "joints": [f"wam_j{i}" for i in range(1, 8)], "palm": "palm",
        "fingers": [{"name": nm, "joints": [f"f{f}_j1", f"f{f}_j2"], "tip": f"f{f}_tip",
                     "pad": f"f{f}_pad"} for f, nm in ((1, "F1"), (2, "F2"), (3, "thumb"))],
    }], "object": "object"}


# ----------------------------------------------------------------------------------------
# Initial grasp
# ----------------------------------------------------------------------------------------
def _finger_chain(h: Mapping, f: int, theta: float):
    """Palm-frame tip position and distal-link direction (x-z plane) of finger f at flexion
    theta (distal joint = ratio * theta)."""
    knuckle, sgn = _finger_geometry(h, f)
    a1 = theta
    a2 = theta + h["distal_offset"] + h["coupling_ratio"] * theta
    # angle a measured from +z towards the palm axis (-x for F1/F2, +x for F3)
    u1 = np.array([-sgn * np.sin(a1), 0.0, np.cos(a1)])
    u2 = np.array([-sgn * np.sin(a2), 0.0, np.cos(a2)])
    tip = knuckle + h["proximal_length"] * u1 + h["distal_length"] * u2
    return tip, a2


def grasp_layout(p: Mapping) -> dict:
    """Pad angles, object size and pose (palm frame and world) of the initial grasp.

    All fingers take the same proximal flexion ``grasp.flexion``; each pad is turned so that it
    points horizontally at the palm axis (along the contact normals of the box's side faces),
    and the box's grasp-axis half-width puts its faces at the pad apexes (compressed by f/k,
    less the contact margin). F1/F2 and the thumb then press at the same height, symmetric
    about the object's centre of mass (Fig. 5.2); the forces 5, 5 and 10 N are self-balancing.
    """
    h, pad, g = p["hand"], p["pad"], p["grasp"]
    f_n = np.asarray(g["normal_force"], float)
    if len(f_n) != 3 or np.any(f_n < 0):
        raise ConfigError("world.params.grasp.normal_force: three non-negative forces "
                          f"(F1, F2, thumb), got {list(f_n)}")
    dl = f_n / pad["stiffness"]
    if np.any(dl >= pad["rest_length"] - pad["radius"]):
        raise ConfigError("world.params.grasp.normal_force: pad compressions f/k reach the pad "
                          f"length ({np.round(dl, 4).tolist()} m)")
    theta = g["flexion"]
    apex_x, apex_z, angles = [], [], []
    for f in range(3):
        tip, a2 = _finger_chain(h, f, theta)
        angles.append(np.pi / 2 - a2)     # turn the pad from the distal axis to horizontal
        _, sgn = _finger_geometry(h, f)
        gap = p["contact"]["margin"] - f_n[f] / contact_stiffness("handle_box", p)
        reach = pad["rest_length"] - dl[f] + gap   # the face lies `gap` beyond the apex
        apex_x.append(tip[0] - sgn * reach)
        apex_z.append(tip[2])
    if abs(apex_z[0] - apex_z[2]) > 1e-12:
        raise ConfigError("world.params.hand: the thumb and F1/F2 must be symmetric")
    half_x = 0.5 * (apex_x[0] - apex_x[2])
    if half_x <= 0.005:
        raise ConfigError(f"world.params.grasp.flexion: {theta} rad closes the hand too far "
                          f"(object half-width {half_x:.4f} m); open it")
    centre_palm = np.array([0.5 * (apex_x[0] + apex_x[2]), 0.0, apex_z[0]])
    o = p["handle_box"]
    half = [half_x if o["half_size"][0] is None else o["half_size"][0],
            o["half_size"][1], o["half_size"][2]]
    if abs(half[0] - half_x) > 1e-9:
        raise ConfigError("world.params.handle_box.half_size[0] is set by the grasp "
                          f"({half_x:.5f} m at this flexion); leave it null")
    # palm pose in the world: palm z pointing down, yawed about the world z
    yaw = g["palm_yaw"]
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    R_palm = Rz @ np.diag([1.0, -1.0, -1.0])  # x kept, z down
    p_palm = np.asarray(g["palm_pos"], float)
    # object frame: x_o along the palm's y (the handle side), y_o along the palm's x (the grasp
    # axis), z_o = -z_palm (up)
    R_obj = np.column_stack([R_palm[:, 1], R_palm[:, 0], -R_palm[:, 2]])
    half_obj = [half[1], half[0], half[2]]
    obj_pos = p_palm + R_palm @ centre_palm
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, R_obj.flatten())
    disp = np.asarray(p["trajectory"]["displacement"], float)
    bottom_end = obj_pos[2] + disp[2] - half_obj[2]
    return {
        "pad_angles": angles, "half_size": half_obj, "object_pos": obj_pos, "object_quat": q,
        "R_obj": R_obj, "palm_pos": p_palm, "R_palm": R_palm, "centre_palm": centre_palm,
        "pad_compression": dl, "normal_force": f_n,
        "table_z": bottom_end + p["table"]["press"],
    }


def contact_forces(r: np.ndarray, n: np.ndarray, f_n: np.ndarray,
                   weight: np.ndarray) -> np.ndarray:
    """(N, 3) forces of the pads on the object (world frame) in static equilibrium with the
    object's ``weight``: normal parts -f_n n (compressive), tangential parts the least-norm
    friction that balances the remaining wrench. ``r`` (N, 3) contact points relative to the
    CoG, ``n`` (N, 3) outward normals."""
    N = len(f_n)
    T = []
    for i in range(N):
        a = np.eye(3)[np.argmin(np.abs(n[i]))]
        t1 = np.cross(n[i], a)
        t1 /= np.linalg.norm(t1)
        T.append(np.column_stack([t1, np.cross(n[i], t1)]))
    A = np.zeros((6, 2 * N))
    c0 = -f_n[:, None] * n
    for i in range(N):
        A[:3, 2 * i:2 * i + 2] = T[i]
        A[3:, 2 * i:2 * i + 2] = np.cross(r[i], T[i].T).T
    b = -np.concatenate([weight + c0.sum(0), np.cross(r, c0).sum(0)])
    s = np.linalg.pinv(A, rcond=1e-10) @ b
    return c0 + np.stack([T[i] @ s[2 * i:2 * i + 2] for i in range(N)])


def build(obj: str, p: Mapping, sim: Mapping | None) -> tuple[str, dict, dict]:
    lay = grasp_layout(p)
    m0 = mujoco.MjModel.from_xml_string(mjcf(obj, p, sim, layout=lay))
    d0 = mujoco.MjData(m0)
    J = mujoco.mjtObj.mjOBJ_JOINT
    jid = lambda s: mujoco.mj_name2id(m0, J, s)  # noqa: E731
    qpos = m0.qpos0.copy()
    theta, ratio = p["grasp"]["flexion"], p["hand"]["coupling_ratio"]
    for f in range(1, 4):
        qpos[m0.jnt_qposadr[jid(f"f{f}_j1")]] = theta
        qpos[m0.jnt_qposadr[jid(f"f{f}_j2")]] = ratio * theta
        qpos[m0.jnt_qposadr[jid(f"f{f}_pad")]] = lay["pad_compression"][f - 1]
    # arm IK: the palm frame at the planned wrist pose (position + z and x axes)
    palm = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_BODY, "palm")
    arm = [jid(f"wam_j{i}") for i in range(1, 8)]
    guess = np.array([0.0, 0.6, 0.0, 1.9, 0.0, 0.6, 0.0])
    targets = [
        _ik.Target(body=palm, point=np.zeros(3), pos=lay["palm_pos"],
                   axis=np.array([0.0, 0.0, 1.0]), direction=lay["R_palm"][:, 2],
                   orient_weight=0.3),
        _ik.Target(body=palm, point=np.zeros(3), pos=lay["palm_pos"],
                   axis=np.array([1.0, 0.0, 0.0]), direction=lay["R_palm"][:, 0],
                   orient_weight=0.3),
    ]
    best = None
    rng = np.random.default_rng(0)
    for trial in range(12):
        start = qpos.copy()
        g = guess + (0.0 if trial == 0 else rng.normal(0, 0.4, 7))
        for j, v in zip(arm, g, strict=True):
            start[m0.jnt_qposadr[j]] = v
        sol, res = _ik.solve(m0, start, targets, arm, posture=guess, margin=0.05)
        if best is None or res < best[1]:
            best = (sol, res)
        if res < 1e-9:
            break
    qpos, res = best
    if res > 1e-6:
        raise ConfigError(f"world.params.grasp.palm_pos/palm_yaw: the wrist pose cannot be "
                          f"reached (miss {res * 1e3:.2f} mm)")
    fj = m0.jnt_qposadr[m0.body_jntadr[mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_BODY,
                                                         "object")]]
    qpos[fj:fj + 3] = lay["object_pos"]
    qpos[fj + 3:fj + 7] = lay["object_quat"]
    # the contact points and the static torques
    d0.qpos[:] = qpos
    mujoco.mj_forward(m0, d0)
    # contact points: the pad apexes moved onto the faces (y_o = +-half width) along the
    # normals; the normals are the outward face normals, against the pad axes
    R_o = lay["R_obj"]
    hw = lay["half_size"][1]
    apex_w, nrm_w = [], []
    for f in range(1, 4):
        b = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_BODY, f"f{f}_pad_body")
        Rb = d0.xmat[b].reshape(3, 3)
        apex_w.append(d0.xpos[b] + Rb @ np.array([0, 0, p["pad"]["rest_length"]]))
        nrm_w.append(-Rb[:, 2])
    apex_w, nrm_w = np.array(apex_w), np.array(nrm_w)
    c_obj = (apex_w - lay["object_pos"]) @ R_o
    n_obj = nrm_w @ R_o
    face_offset = np.abs(c_obj[:, 1]) - hw   # apex distance outside the face (< margin)
    c_obj[:, 1] = np.sign(c_obj[:, 1]) * hw
    pts_w = lay["object_pos"] + c_obj @ R_o.T
    c_force = contact_forces(pts_w - lay["object_pos"], nrm_w, lay["normal_force"],
                             p["handle_box"]["mass"] * np.asarray(p["gravity"], float))
    tangential = np.linalg.norm(c_force + lay["normal_force"][:, None] * nrm_w, axis=1)
    if np.any(tangential > p["friction"] * lay["normal_force"] + 1e-12):
        raise ConfigError("world.params.grasp.normal_force: the grasp cannot carry the object "
                          f"with friction {p['friction']} (tangential {tangential.round(3)} N)")
    tau = d0.qfrc_bias.copy()
    jacp = np.zeros((3, m0.nv))
    for f in range(3):
        b = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_BODY, f"f{f + 1}_pad_body")
        mujoco.mj_jac(m0, d0, jacp, None, pts_w[f], b)
        tau += jacp.T @ c_force[f]  # the pad feels -c, so tau = g + J^T c
    act_dofs = m0.jnt_dofadr[m0.actuator_trnid[:, 0]]
    ctrl = tau[act_dofs]
    # the distal joints carry no motor: their torque goes to the proximal motor through the
    # coupling (virtual work: tau_p + ratio * tau_d)
    for f in range(1, 4):
        a = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_ACTUATOR, f"f{f}_m")
        ctrl[a] += ratio * tau[m0.jnt_dofadr[jid(f"f{f}_j2")]]
    xml = mjcf(obj, p, sim, keyframe_block(qpos, ctrl), layout=lay)
    actuated = np.array([True] * 7 + [True, False] * 3)  # distal finger joints: coupled
    couplings = [(7 + 2 * f + 1, 7 + 2 * f, ratio) for f in range(3)]
    handle_obj = np.array([lay["half_size"][0] + p["handle_box"]["handle_height"], 0.0, 0.0])
    meta = {
        "keyframe": "grasp",
        "object": {"shape": "box", "half_size": list(lay["half_size"]), "body": "object",
                   "geom": "object_geom", "mass": float(p["handle_box"]["mass"]),
                   "pos0": lay["object_pos"], "quat0": lay["object_quat"],
                   "handle_site": "handle", "handle_object": handle_obj},
        "contacts": {"fingers": ["F1", "F2", "thumb"], "point_object": c_obj,
                     "force_world": c_force,
                     "normal_object": n_obj, "normal_force": lay["normal_force"],
                     "pad_compression": lay["pad_compression"],
                     "face_offset": face_offset},
        "pad": {k: float(v) for k, v in p["pad"].items()}
        | {"joints": [f"f{f}_pad" for f in range(1, 4)],
           "geoms": [f"f{f}_pad_geom" for f in range(1, 4)]},
        "pairs": [f"pad{f}_object" for f in range(1, 4)] + ["object_table"],
        "links": {"bodies": [f"wam_link{i}" for i in range(1, 8)],
                  "mass": list(p["links"]["mass"]),
                  "hand_bodies": ["palm"] + [f"f{f}_{s}" for f in (1, 2, 3)
                                             for s in ("prox", "dist")]},
        "actuated": actuated,
        "couplings": couplings,
        "wrist_sensor": {"site": "wrist_ft", "force": "wrist_force", "torque": "wrist_torque"},
        "table": {"geom": "table", "height": float(lay["table_z"])},
        "trajectory": {"start": lay["object_pos"], "start_quat": lay["object_quat"],
                       "displacement": list(p["trajectory"]["displacement"]),
                       "end_quat": np.array([1.0, 0.0, 0.0, 0.0]),  # x_o along world x
                       "palm_start": lay["palm_pos"], "palm_rot_start": lay["R_palm"]},
        "human": dict(p["human"]),
        "tau_hold": ctrl,
        "rates": {"arm": 500.0, "hand": 100.0, "tactile": 40.0},
    }
    return xml, spec(), meta


def nominal_params(obj: str, p: Mapping, mismatch: Mapping) -> dict:
    """Nominal model parameters: arm link masses scaled by link_mass, the object's mass by
    object_mass, arm link offsets by link_length (7 factors)."""
    q = copy.deepcopy(dict(p))
    lm = float(mismatch["link_mass"])
    q["links"] = {"mass": [lm * v for v in p["links"]["mass"]],
                  "length_scale": [f * s for f, s in zip(mismatch["link_length"],
                                                         p["links"]["length_scale"],
                                                         strict=True)]}
    q["hand"] = dict(p["hand"])
    for k in ("palm_mass", "proximal_mass", "distal_mass"):
        q["hand"][k] = lm * p["hand"][k]
    q["handle_box"] = dict(p["handle_box"])
    q["handle_box"]["mass"] = float(mismatch["object_mass"]) * p["handle_box"]["mass"]
    return merge(q, {})
