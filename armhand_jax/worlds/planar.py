"""The planar dual-arm/hand system of thesis 3.2.1 and 4.2 (Fig. 3.2, Table 4.1), as MJCF.

Two identical planar arms (2 DOF each) carry two-fingered hands (3 + 2 DOF): 14 actuated hinge
joints, numbered as the thesis numbers them (Fig. 3.2, and the index sets of (3.41)):

    arm 1: joints 1, 2   finger 1: joints 3, 4, 5    finger 2: joints 6, 7
    arm 2: joints 8, 9   finger 3: joints 10, 11, 12 finger 4: joints 13, 14

Link ``i`` is the body moved by joint ``i``; its mass, inertia about the hinge axis (about its
centre of mass, taken at mid-length) and length are those of Table 4.1. Motion is in the world
x-z plane: every hinge axis is along y, gravity acts along -z (4.2.2 speaks of "horizontal" and
"vertical" displacements, so the plane is vertical; configurable). Arm 2 is arm 1 rotated by pi
about the vertical axis, so the hands face each other and mirror-symmetric grasps have equal
joint angles; its hinge axes are therefore along -y in the world.

Fingertips carry elastic pads (Assumption 3, (2.13)): a passive slide joint (stiffness k,
damping, rest length l) whose coordinate is the pad compression Δl (positive when compressed),
so the normal force is k·Δl, read from the joint. The tip site (frame Σ_f) sits at the distal end
of the last finger link with its z axis along the pad axis (the "fingertip axis"); the pad axis is
turned from the link axis by ``pad.angle`` towards the palmar side, so that the distal phalanx can
lie along the object surface (a straight fingertip, angle 0, cannot span the object with the
link lengths of Table 4.1). The pad is a small sphere whose apex is the contact point o_k.

The object is planar: slide x, slide z, hinge y (positive angle right-handed about +y). Shapes:
``box`` (the cardboard box of 3.2; size and mass are not in the thesis) and ``ellipse`` (4.2:
m = 1 kg, semi-axes 70 and 28 mm), the latter by default a convex prism whose 128 faces are
tangent to the ellipse (MJX's sphere-ellipsoid contact is too inexact for stiff pad contacts;
``ellipse.geom: ellipsoid`` keeps the primitive). Hand 1 holds the object's left part, hand 2
its right part; in each hand finger 1 (3) goes over the top and finger 2 (4) under the bottom.
Collisions exist only between the pads and the object (explicit ``<pair>``s, elliptic friction
cone; every geom has contype = conaffinity = 0). The pad contacts are stiff (solref 2 ms) so
that the pad spring is the compliance the thesis models; the initial pads sit at the few
micrometres of soft-contact penetration their force needs.

Initial grasp: the contact points are given as chart coordinates ξ per finger; the normal
forces are the given internal forces plus the weighted least-norm correction that balances the
object's weight without friction; the 14 joints come from damped least squares with MuJoCo C
(per hand, several deterministic starts), with each pad's axis along the inward normal and its
compression Δl = f/k. The keyframe ``grasp`` holds this state and the static motor torques
g(q) - J_c^T f_c.

The elastic environment of (4.10), h_e = -K_e (x_o - x_r), is realised exactly as linear
springs on the object's three planar joints (joint ``stiffness`` with ``springref`` at the rest
pose x_r), a bilateral spring acting at the object CoG as the thesis writes it. With
``environment.unilateral`` it is a frictionless elastic surface at the rest height z_r instead:
h_e,z = K_e,z max(z_r - z_o, 0) at the CoG, zero above the surface, and no horizontal force
(K_e,x unused); realised as a fixed tendon on ``object_z`` whose spring has the dead band
[z_r - z_0, 1e3 m] (``springlength`` with two values), a passive force that MuJoCo and MJX
compute alike (exact, not a soft constraint). The rotational entry stays a joint spring.

Surface charts (recorded in the world metadata): box faces use ξ = u, the coordinate along the
face from its centre in the direction c_u = n × y (counter-clockwise in the x-z plane seen with x
to the right and z up), c_v = -y; the ellipse uses the parametric angle ξ = θ,
c(θ) = (a cos θ, 0, b sin θ), whose tangent is counter-clockwise too. Both give right-handed Gauss
frames [c_u, c_v, n] (2.8) with the outward normal n.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping

import mujoco
import numpy as np

from armhand_jax.errors import ConfigError
from armhand_jax.worlds import _ik
from armhand_jax.worlds._mjcf import contact_friction, fmt, keyframe_block, option_block

OBJECTS = ("box", "ellipse")
N_LINKS = 7  # per arm/hand manipulator: arm links 1-2, finger links 3-5 and 6-7

# Table 4.1, per manipulator (links 1..7; links 8..14 of arm 2 repeat them).
_TABLE_MASS = [72e-3, 56e-3, 72e-3, 72e-3, 75e-3, 72e-3, 75e-3]
_TABLE_INERTIA = [445e-6, 245e-6, 445e-6, 445e-6, 595e-6, 445e-6, 595e-6]
_TABLE_LENGTH = [67.5e-3, 64.5e-3, 67.5e-3, 67.5e-3, 62e-3, 67.5e-3, 62e-3]

DEFAULTS: dict = {
    # world frame: x horizontal, z vertical; the system moves in the x-z plane
    "gravity": [0.0, 0.0, -9.81],
    "base_x": 0.22,            # arm bases at x = -base_x (arm 1) and +base_x (arm 2), z = 0
    "base_z": -0.06,
    "finger_offset": 0.012,    # finger bases at +-offset across the palm (palm frame x)
    "links": {                 # Table 4.1, links 1..7 of one manipulator (arm 2 the same)
        "mass": list(_TABLE_MASS),
        "inertia": list(_TABLE_INERTIA),  # about the hinge axis, at the link CoM (mid-length)
        "length": list(_TABLE_LENGTH),
    },
    "joint_range": 1.74,       # rad, mechanical limits (3.2.4)
    "joint_limits": True,      # add MuJoCo limit constraints at +-joint_range
    "joint_damping": 0.0,      # N m s/rad on the 14 actuated joints (the thesis gives none)
    "armature": 0.0,
    "pad": {
        "stiffness": 1000.0,   # N/m (3.2.4)
        "damping": 20.0,       # N s/m (3.2.4)
        "rest_length": 24.5e-3,  # m, l_i of (2.13)
        "radius": 4e-3,        # m, pad sphere
        "mass": 5e-3,          # kg
        "angle": 1.2,          # rad, pad axis turned from the distal link axis to the palm side
    },
    "friction": 0.5,           # pad-object Coulomb friction
    "contact": {
        "condim": 3,
        "solref": [0.002, 1.0],   # stiff contact: the pad spring is the compliance
        "solimp": [0.99, 0.999, 0.0005, 0.5, 2.0],
        # Contacts act below this distance. MJX's sphere-box contact ignores a positive
        # margin, so keep 0: the initial grasp then puts each pad at the small soft-contact
        # penetration f / stiffness its force needs (see contact_stiffness).
        "margin": 0.0,
    },
    "box": {                   # the cardboard box of 3.2 (dimensions and mass not in the thesis)
        "mass": 0.05,                 # a light cardboard box
        "half_size": [0.07, 0.025],   # m, along x and z
        "thickness": 0.05,            # m, along y (out of plane; no dynamic role)
        "inertia": None,              # kg m^2 about y; None: uniform box m (w^2 + h^2) / 12
    },
    "ellipse": {               # the ellipse of 4.2
        "mass": 1.0,
        "semi_axes": [0.07, 0.028],   # m, along x and z
        "thickness": 0.02,
        # "mesh": a convex prism whose 128 faces are tangent to the ellipse at equally spaced
        # normal directions (normals within +-1.4 deg, corners within 55 um of the ellipse).
        # MJX's sphere-ellipsoid contact (an approximate SDF and 10 gradient steps) misplaces
        # these contacts by 30-50 um and 3-6 deg, which the stiff pad contacts turn into
        # newtons of disagreement with MuJoCo; sphere-mesh contacts agree. "ellipsoid" keeps the
        # exact primitive (CPU MuJoCo only, in practice).
        "geom": "mesh",
        "facets": 128,
        # Printed as 10 kg m^2, which is 7000 times a uniform elliptic plate's m (a^2 + b^2) / 4
        # = 1.42e-3 kg m^2 of this mass and size: a typo (likely 10 kg cm^2 = 1e-3 kg m^2).
        # None means the uniform plate's value; set 10.0 to use the printed number.
        "inertia": None,
    },
    "object_pos": [0.0, 0.10],  # m, (x, z) of the object CoG; 3.2.4: [0, 0.1]; 4.2.2: [0, 0.15]
    "object_angle": 0.0,
    "grasp": {
        # chart coordinate of each finger's contact (box: u along the face, m; ellipse: theta)
        # 3.2.1: tips 1 and 2 on one line (force closure), tips 3 and 4 "in arbitrary way"
        # (box: world x = -0.04, -0.04, 0.055, 0.045; u = -x on top, +x on the bottom face)
        "xi": [0.04, -0.04, -0.055, 0.045],
        "faces": ["top", "bottom", "top", "bottom"],   # box only
        # N, internal (squeezing) normal force per finger, compressive positive (3.2.4: 2, 2,
        # 0.2, 0.2 in magnitude). The initial forces are these plus the weighted least-norm
        # correction that makes the frictionless contact forces balance the object's weight
        # (support_weight), so the initial grasp is in static equilibrium without friction.
        "normal_force": [2.0, 2.0, 0.2, 0.2],
        "support_weight": True,
    },
    "environment": {           # (4.10): h_e = -K_e (x_o - x_r), springs on the object joints
        "enabled": False,
        "stiffness": [5000.0, 5000.0, 0.0],   # N/m, N/m, N m/rad (K_e = diag{5 N/mm, 5 N/mm, 0})
        "damping": [0.0, 0.0, 0.0],
        "rest": [0.0, 0.06, 0.0],             # x_r: m, m, rad
        # False: (4.10) as printed, bilateral springs. True: a frictionless surface at the rest
        # height, pushing up with K_e,z (z_r - z_o) only while the CoG is below it (a dead-band
        # tendon spring on object_z); the horizontal entry K_e,x is not applied (no friction
        # along the surface), the rotational one stays a joint spring.
        "unilateral": False,
    },
}

# Object-specific defaults of the case studies (applied under the user's params).
OBJECT_DEFAULTS = {
    "box": {},
    "ellipse": {
        "object_pos": [0.0, 0.15],
        "base_z": -0.02,       # the arms placed relative to the object as for the box
        "grasp": {
            # a symmetric grasp: Σ n = 0 and Σ r × n = 0, so the residuals of (3.35) vanish
            "xi": [np.pi - 0.9, np.pi + 0.9, 0.9, -0.9],
            "faces": ["top", "bottom", "top", "bottom"],
            # f_cId = f_o N(G) n with f_o = 10 N (4.2.1): 10 N per finger for this grasp
            "normal_force": [10.0, 10.0, 10.0, 10.0],
        },
    },
}

_FACES = {
    "top": np.array([0.0, 0.0, 1.0]),
    "bottom": np.array([0.0, 0.0, -1.0]),
    "left": np.array([-1.0, 0.0, 0.0]),
    "right": np.array([1.0, 0.0, 0.0]),
}
_Y = np.array([0.0, 1.0, 0.0])


def merge(base: Mapping, over: Mapping | None) -> dict:
    """Deep merge of plain dicts (``over`` wins); neither input is modified."""
    out = copy.deepcopy(dict(base))
    for k, v in (over or {}).items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def default_params(obj: str) -> dict:
    """The full parameter set of the planar world for one object (thesis values)."""
    if obj not in OBJECTS:
        raise ConfigError(f"world.object: {obj!r} is not an object of world 'planar'; valid: "
                          + ", ".join(repr(o) for o in OBJECTS))
    return merge(DEFAULTS, OBJECT_DEFAULTS[obj])


# ----------------------------------------------------------------------------------------
# Surface charts of the planar objects (object frame)
# ----------------------------------------------------------------------------------------
def object_inertia(obj: str, p: Mapping) -> float:
    """Moment of inertia about y of the object (kg m^2)."""
    o = p[obj]
    if o["inertia"] is not None:
        return float(o["inertia"])
    if obj == "box":
        w, h = 2 * o["half_size"][0], 2 * o["half_size"][1]
        return o["mass"] * (w * w + h * h) / 12.0
    a, b = o["semi_axes"]
    return o["mass"] * (a * a + b * b) / 4.0


def chart(obj: str, p: Mapping, xi: float, face: str | None = None):
    """Contact point c(ξ), outward unit normal n and unit tangent c_u/|c_u| (object frame, (3,))."""
    if obj == "box":
        if face not in _FACES:
            raise ConfigError(f"world.params.grasp.faces: {face!r} is not a box face; valid: "
                              + ", ".join(repr(f) for f in _FACES))
        hx, hz = p["box"]["half_size"]
        n = _FACES[face]
        t = np.cross(n, _Y)
        half_len = hx if face in ("top", "bottom") else hz
        if abs(xi) > half_len:
            raise ConfigError(f"world.params.grasp.xi: {xi} lies outside the {face} face "
                              f"(|u| <= {half_len})")
        centre = np.array([n[0] * hx, 0.0, n[2] * hz])
        return centre + xi * t, n, t
    a, b = p["ellipse"]["semi_axes"]
    c = np.array([a * np.cos(xi), 0.0, b * np.sin(xi)])
    n = np.array([b * np.cos(xi), 0.0, a * np.sin(xi)])
    n /= np.linalg.norm(n)
    t = np.array([-a * np.sin(xi), 0.0, b * np.cos(xi)])
    t /= np.linalg.norm(t)
    return c, n, t


def ellipse_polygon(a: float, b: float, n: int):
    """The convex polygon of ``n`` edges tangent to the ellipse (x/a)^2 + (z/b)^2 = 1 at the
    points of outward normal angle phi_k = 2 pi k / n.

    Returns (vertices (n, 2) as (x, z): vertex k joins edge k and edge k+1, edge normals
    (n, 2), edge offsets h (n,): edge k is the line n_k . x = h_k).
    """
    if n < 8:
        raise ConfigError(f"world.params.ellipse.facets: at least 8, got {n}")
    phi = 2 * np.pi * np.arange(n) / n
    nrm = np.column_stack([np.cos(phi), np.sin(phi)])
    h = np.sqrt((a * nrm[:, 0]) ** 2 + (b * nrm[:, 1]) ** 2)
    nxt = np.roll(np.arange(n), -1)
    verts = np.empty((n, 2))
    for k in range(n):
        A = np.stack([nrm[k], nrm[nxt[k]]])
        verts[k] = np.linalg.solve(A, [h[k], h[nxt[k]]])
    return verts, nrm, h


def surface_contact(obj: str, p: Mapping, xi: float, face: str | None = None):
    """Where the world's object geom is touched at chart coordinate ξ: (point, outward normal,
    tangent) in the object frame. The chart itself for the box and the ellipsoid; for the
    ellipse prism, the chart point pushed out onto the tangent face of nearest normal."""
    c, n, t = chart(obj, p, xi, face)
    if obj != "ellipse" or p["ellipse"]["geom"] != "mesh":
        return c, n, t
    o = p["ellipse"]
    N = int(o["facets"])
    _, nrm, h = ellipse_polygon(*o["semi_axes"], N)
    k = int(np.round(np.arctan2(n[2], n[0]) / (2 * np.pi / N))) % N
    nk = np.array([nrm[k, 0], 0.0, nrm[k, 1]])
    point = c + (h[k] - nk @ c) * nk
    return point, nk, np.cross(nk, _Y)


# ----------------------------------------------------------------------------------------
# MJCF
# ----------------------------------------------------------------------------------------
def _link(i: int, p: Mapping, arm: int, inner: str, pos, quat=None) -> str:
    """Body ``link{n}`` (n = thesis number) with its hinge, inertial and a visual capsule."""
    k = i  # 0..6 within the manipulator
    n = 7 * arm + k + 1
    L = p["links"]
    m, M, a = L["mass"][k], L["inertia"][k], L["length"][k]
    lim = p["joint_range"]
    limited = "true" if p["joint_limits"] else "false"
    q = f' quat="{fmt(quat)}"' if quat is not None else ""
    return (
        f'<body name="link{n}" pos="{fmt(pos)}"{q}>\n'
        f'  <joint name="joint{n}" type="hinge" axis="0 1 0" limited="{limited}" '
        f'range="{fmt([-lim, lim])}" damping="{fmt(p["joint_damping"])}" '
        f'armature="{fmt(p["armature"])}"/>\n'
        f'  <inertial pos="0 0 {fmt(a / 2)}" mass="{fmt(m)}" '
        f'diaginertia="{fmt([M, M, M / 10])}"/>\n'
        f'  <geom name="link{n}_geom" type="capsule" fromto="0 0 0 0 0 {fmt(a)}" size="0.007" '
        f'contype="0" conaffinity="0" group="1" mass="0" rgba="0.3 0.4 0.6 1"/>\n'
        f"{inner}"
        f"</body>\n"
    )


def _pad(finger: int, p: Mapping, side: float, a: float) -> str:
    """Tip site and elastic pad at the distal end of a finger's last link."""
    pad = p["pad"]
    ang = side * pad["angle"]
    quat = [np.cos(ang / 2), 0.0, np.sin(ang / 2), 0.0]
    l, r = pad["rest_length"], pad["radius"]
    return (
        f'<site name="tip{finger}" pos="0 0 {fmt(a)}" quat="{fmt(quat)}" size="0.003"/>\n'
        f'<body name="pad{finger}_body" pos="0 0 {fmt(a)}" quat="{fmt(quat)}">\n'
        f'  <joint name="pad{finger}" type="slide" axis="0 0 -1" '
        f'stiffness="{fmt(pad["stiffness"])}" damping="{fmt(pad["damping"])}" '
        f'springref="0" limited="false"/>\n'
        f'  <inertial pos="0 0 {fmt(l - r)}" mass="{fmt(pad["mass"])}" '
        f'diaginertia="{fmt([1e-7, 1e-7, 1e-7])}"/>\n'
        f'  <geom name="pad{finger}_stalk" type="capsule" fromto="0 0 0 0 0 {fmt(l - r)}" '
        f'size="0.0015" contype="0" conaffinity="0" group="1" mass="0" rgba="0.8 0.8 0.8 1"/>\n'
        f'  <geom name="pad{finger}_geom" type="sphere" pos="0 0 {fmt(l - r)}" size="{fmt(r)}" '
        f'contype="0" conaffinity="0" mass="0" rgba="0.9 0.3 0.2 1"/>\n'
        f"</body>\n"
    )


def _manipulator(arm: int, p: Mapping) -> str:
    """Arm ``arm`` (0 or 1) with its hand, as nested bodies (thesis link/joint numbering)."""
    L = p["links"]["length"]
    e = p["finger_offset"]
    f_a, f_b = 2 * arm + 1, 2 * arm + 2  # finger numbers (1, 2) or (3, 4)
    # finger a: links 3, 4, 5 (k = 2, 3, 4); palmar side +x (it curls with positive angles)
    fa = _pad(f_a, p, +1.0, L[4])
    fa = _link(4, p, arm, fa, [0, 0, L[3]])
    fa = _link(3, p, arm, fa, [0, 0, L[2]])
    fa = _link(2, p, arm, fa, [-e, 0, 0])
    # finger b: links 6, 7 (k = 5, 6); palmar side -x
    fb = _pad(f_b, p, -1.0, L[6])
    fb = _link(6, p, arm, fb, [0, 0, L[5]])
    fb = _link(5, p, arm, fb, [e, 0, 0])
    palm = (f'<body name="palm{arm + 1}" pos="0 0 {fmt(L[1])}">\n'
            f'  <site name="palm{arm + 1}_site" size="0.004"/>\n{fa}{fb}</body>\n')
    arm_xml = _link(1, p, arm, palm, [0, 0, L[0]])
    sign = -1.0 if arm == 0 else 1.0
    base_quat = [1, 0, 0, 0] if arm == 0 else [0, 0, 0, 1]  # arm 2: rotated by pi about z
    return _link(0, p, arm, arm_xml, [sign * p["base_x"], 0, p["base_z"]], quat=base_quat)


def _object_xml(obj: str, p: Mapping) -> str:
    x0, z0 = p["object_pos"]
    env = p["environment"]
    on = bool(env["enabled"])
    k = list(env["stiffness"]) if on else [0.0, 0.0, 0.0]
    c = list(env["damping"]) if on else [0.0, 0.0, 0.0]
    if on and _unilateral(env):
        k[0] = k[1] = 0.0      # the surface: a dead-band tendon spring (_tendon_xml), no x
        c[0] = c[1] = 0.0
    ref = [env["rest"][0] - x0, env["rest"][1] - z0, env["rest"][2]]
    o = p[obj]
    I_y = object_inertia(obj, p)
    t = o["thickness"]
    if obj == "box":
        hx, hz = o["half_size"]
        geom = (f'<geom name="object_geom" type="box" size="{fmt([hx, t / 2, hz])}" '
                f'contype="0" conaffinity="0" mass="0" rgba="0.8 0.65 0.4 1"/>')
    elif o["geom"] == "ellipsoid":
        a, b = o["semi_axes"]
        geom = (f'<geom name="object_geom" type="ellipsoid" size="{fmt([a, t / 2, b])}" '
                f'contype="0" conaffinity="0" mass="0" rgba="0.8 0.65 0.4 1"/>')
    else:
        geom = ('<geom name="object_geom" type="mesh" mesh="ellipse_prism" contype="0" '
                'conaffinity="0" mass="0" rgba="0.8 0.65 0.4 1"/>')
    joints = "".join(
        f'  <joint name="object_{nm}" type="{ty}" axis="{ax}" stiffness="{fmt(k[i])}" '
        f'damping="{fmt(c[i])}" springref="{fmt(ref[i])}" limited="false"/>\n'
        for i, (nm, ty, ax) in enumerate(
            [("x", "slide", "1 0 0"), ("z", "slide", "0 0 1"), ("rot", "hinge", "0 1 0")]))
    quat = [np.cos(p["object_angle"] / 2), 0, np.sin(p["object_angle"] / 2), 0]
    return (
        f'<body name="object" pos="{fmt([x0, 0, z0])}" quat="{fmt(quat)}">\n{joints}'
        f'  <inertial pos="0 0 0" mass="{fmt(o["mass"])}" '
        f'diaginertia="{fmt([I_y, I_y, I_y])}"/>\n'
        f'  {geom}\n'
        f'  <site name="object_site" size="0.004"/>\n'
        f"</body>\n"
    )


def _unilateral(env: Mapping) -> bool:
    """Whether the environment is the one-sided surface (``environment.unilateral``); checks
    that it has no damping on x, z (a tendon damper would act above the surface too)."""
    if not bool(env.get("unilateral", False)):
        return False
    if any(float(v) != 0.0 for v in list(env["damping"])[:2]):
        raise ConfigError("world.params.environment.damping: the unilateral surface is purely "
                          "elastic; give damping 0 on x and z (a damper would act off contact)")
    return True


#: upper end (m) of the dead band of the unilateral surface spring: never reached
SURFACE_FREE_LENGTH = 1e3


def _tendon_xml(p: Mapping) -> str:
    """The unilateral environment's surface spring (``environment.unilateral``): a fixed tendon
    of length z_o - z_0 (the object_z coordinate) with stiffness K_e,z and the dead band
    [z_r - z_0, SURFACE_FREE_LENGTH], so its passive force is K_e,z (z_r - z_o) below z_r and
    zero above; empty otherwise."""
    env = p["environment"]
    if not (bool(env["enabled"]) and _unilateral(env)):
        return ""
    low = float(env["rest"][1]) - float(p["object_pos"][1])
    return ("  <tendon>\n"
            f'    <fixed name="environment_surface" stiffness="{fmt(env["stiffness"][1])}" '
            f'springlength="{fmt([low, SURFACE_FREE_LENGTH])}">\n'
            '      <joint joint="object_z" coef="1"/>\n'
            "    </fixed>\n  </tendon>\n")


def _asset_xml(obj: str, p: Mapping) -> str:
    if obj != "ellipse" or p["ellipse"]["geom"] != "mesh":
        return ""
    o = p["ellipse"]
    v, _, _ = ellipse_polygon(*o["semi_axes"], int(o["facets"]))
    t = o["thickness"] / 2
    verts = np.concatenate([np.column_stack([v[:, 0], np.full(len(v), y), v[:, 1]])
                            for y in (-t, t)])
    return (f'  <asset>\n    <mesh name="ellipse_prism" vertex="{fmt(verts.ravel())}"/>\n'
            "  </asset>\n")


def mjcf(obj: str, p: Mapping, sim: Mapping | None, keyframe: str = "") -> str:
    """The MJCF text of the planar world (``keyframe``: an optional ``<keyframe>`` block)."""
    c = p["contact"]
    fr = contact_friction(p["friction"])
    pairs = "".join(
        f'    <pair name="pad{f}_object" geom1="pad{f}_geom" geom2="object_geom" '
        f'condim="{int(c["condim"])}" friction="{fmt(fr)}" solref="{fmt(c["solref"])}" '
        f'solimp="{fmt(c["solimp"])}" margin="{fmt(c["margin"])}"/>\n' for f in range(1, 5))
    motors = "".join(
        f'    <motor name="motor{n}" joint="joint{n}" gear="1"/>\n' for n in range(1, 15))
    pad_sensors = "".join(
        f'    <jointpos name="pad{f}_compression" joint="pad{f}"/>\n' for f in range(1, 5))
    return (
        f'<mujoco model="planar_dual_arm_{obj}">\n'
        f'  <compiler angle="radian" autolimits="true"/>\n'
        f"  {option_block(sim, p['gravity'])}\n"
        f'  <visual><global offwidth="1280" offheight="960"/></visual>\n'
        f"{_asset_xml(obj, p)}"
        f"  <worldbody>\n"
        f'    <light pos="0 -1 1" dir="0 1 -1"/>\n'
        f'    <camera name="front" pos="0 -0.9 0.12" xyaxes="1 0 0 0 0 1"/>\n'
        f"{_manipulator(0, p)}{_manipulator(1, p)}{_object_xml(obj, p)}"
        f"  </worldbody>\n"
        f"  <contact>\n{pairs}  </contact>\n"
        f"{_tendon_xml(p)}"
        f"  <actuator>\n{motors}  </actuator>\n"
        f"  <sensor>\n{pad_sensors}  </sensor>\n"
        f"{keyframe}"
        f"</mujoco>\n"
    )


def spec() -> dict:
    """The System spec: two arms, fingers in thesis order, pads, the object."""
    arms = []
    for arm in range(2):
        b = 7 * arm
        fa, fb = 2 * arm + 1, 2 * arm + 2
        arms.append({
            "name": f"arm{arm + 1}",
            "joints": [f"joint{b + 1}", f"joint{b + 2}"],
            "palm": f"palm{arm + 1}",
            "fingers": [
                {"name": f"finger{fa}", "joints": [f"joint{b + 3}", f"joint{b + 4}",
                                                    f"joint{b + 5}"],
                 "tip": f"tip{fa}", "pad": f"pad{fa}"},
                {"name": f"finger{fb}", "joints": [f"joint{b + 6}", f"joint{b + 7}"],
                 "tip": f"tip{fb}", "pad": f"pad{fb}"},
            ],
        })
    return {"arms": arms, "object": "object"}


# ----------------------------------------------------------------------------------------
# Initial grasp
# ----------------------------------------------------------------------------------------
# A posture the IK starts from and is weakly pulled to: palm facing the object, finger a curled
# over the top, finger b under the bottom (arm 1; arm 2 mirrors it with the same angles).
_GUESS = [0.5, 0.9, 0.3, 0.9, 0.9, -0.6, -0.9]


def _rot_y(th: float) -> np.ndarray:
    return np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])


def grasp_forces(r_world: np.ndarray, n_world: np.ndarray, internal: np.ndarray,
                 weight: np.ndarray | None) -> np.ndarray:
    """(N,) compressive normal forces: ``internal`` plus the weighted least-norm correction that
    makes the frictionless contact wrenches balance the object's weight (zero net wrench).

    ``r_world`` (N, 3) contact points relative to the object CoG, ``n_world`` (N, 3) outward
    normals, ``weight`` (3,) the gravity force on the object (None: no weight support). A unit
    compressive force on contact i exerts the planar wrench (-n_x, -n_z, -(r x n)_y) (2.66).
    """
    G = np.stack([-n_world[:, 0], -n_world[:, 2], -np.cross(r_world, n_world)[:, 1]])
    # Weighted least-norm correction (weights ~ the internal forces): lightly loaded fingers,
    # such as the sliding fingers 3 and 4 of 3.2, keep their small forces.
    W = np.diag(np.maximum(np.abs(internal), 1e-3 * max(np.abs(internal).max(), 1e-9)))
    target = np.zeros(3) if weight is None else -np.array([weight[0], weight[2], 0.0])
    Gw = W @ G.T @ np.linalg.pinv(G @ W @ G.T, rcond=1e-9)
    return internal + Gw @ (target - G @ internal)


def grasp_targets(obj: str, p: Mapping) -> dict:
    """Contact points, normals and tangents (object and world frame) and normal forces of the
    initial grasp."""
    g = p["grasp"]
    x0, z0 = p["object_pos"]
    R = _rot_y(p["object_angle"])
    if not (len(g["xi"]) == 4 and len(g["faces"]) == 4 and len(g["normal_force"]) == 4):
        raise ConfigError("world.params.grasp: xi, faces and normal_force need 4 entries each "
                          "(fingers 1-4)")
    pts, nrm, tan = [], [], []
    for i in range(4):
        c, n, t = surface_contact(obj, p, float(g["xi"][i]), g["faces"][i])
        pts.append(c)
        nrm.append(n)
        tan.append(t)
    pts, nrm, tan = np.array(pts), np.array(nrm), np.array(tan)
    o = np.array([x0, 0.0, z0])
    weight = p[obj]["mass"] * np.asarray(p["gravity"], float) if g["support_weight"] else None
    f = grasp_forces(pts @ R.T, nrm @ R.T, np.asarray(g["normal_force"], float), weight)
    return {
        "xi": np.asarray(g["xi"], dtype=float),
        "faces": list(g["faces"]),
        "point_object": pts, "normal_object": nrm, "tangent_object": tan,
        "point_world": o + pts @ R.T, "normal_world": nrm @ R.T,
        "normal_force": f,
    }


def contact_stiffness(obj: str, p: Mapping) -> float:
    """Approximate static stiffness (N/m) of a MuJoCo soft contact between a pad and the object:
    f = d/(1-d) k_ref r / A with k_ref = 1/(dmax tc dr)^2 (solref, solimp at small penetration)
    and A ~ 1/m_pad + 1/m_object the inverse effective mass along the normal."""
    tc, dr = p["contact"]["solref"]
    d0, dmax = p["contact"]["solimp"][0], p["contact"]["solimp"][1]
    k_ref = 1.0 / (dmax * tc * dr) ** 2
    A = 1.0 / p["pad"]["mass"] + 1.0 / p[obj]["mass"]
    return d0 / (1.0 - d0) * k_ref / A


def initial_grasp(m: mujoco.MjModel, obj: str, p: Mapping) -> tuple[np.ndarray, dict]:
    """qpos of the initial grasp: pads touch the object at the chart points, compressed by
    Δl = f_n / k along the object normal (2.13); found by damped least squares with MuJoCo C."""
    tg = grasp_targets(obj, p)
    k = p["pad"]["stiffness"]
    dl = tg["normal_force"] / k
    if np.any(dl < 0) or np.any(dl >= p["pad"]["rest_length"] - p["pad"]["radius"]):
        raise ConfigError(
            "world.params.grasp.normal_force: the initial pad compressions f/k must lie in "
            f"[0, rest_length - radius); got {np.round(dl, 5).tolist()} m for forces "
            f"{np.round(tg['normal_force'], 3).tolist()} N")
    qpos = m.qpos0.copy()
    name = lambda t, s: mujoco.mj_name2id(m, t, s)  # noqa: E731
    J = mujoco.mjtObj.mjOBJ_JOINT
    for f in range(4):
        qpos[m.jnt_qposadr[name(J, f"pad{f + 1}")]] = dl[f]
    residual = []
    for arm in range(2):
        joints = [name(J, f"joint{7 * arm + i + 1}") for i in range(7)]
        targets = []
        for f in (2 * arm, 2 * arm + 1):
            body = name(mujoco.mjtObj.mjOBJ_BODY, f"pad{f + 1}_body")
            gap = p["contact"]["margin"] - tg["normal_force"][f] / contact_stiffness(obj, p)
            targets.append(_ik.Target(
                body=body, point=np.array([0.0, 0.0, p["pad"]["rest_length"]]),
                pos=tg["point_world"][f] + gap * tg["normal_world"][f],
                axis=np.array([0.0, 0.0, 1.0]), direction=-tg["normal_world"][f]))
        # A few deterministic starts around the guess posture; the best solution is kept.
        rng = np.random.default_rng(arm)
        best = None
        for trial in range(12):
            start = qpos.copy()
            guess = np.array(_GUESS) + (0.0 if trial == 0 else rng.normal(0.0, 0.35, 7))
            for j, v in zip(joints, guess, strict=True):
                start[m.jnt_qposadr[j]] = v
            sol, res = _ik.solve(m, start, targets, joints, posture=np.array(_GUESS))
            qa = sol[[m.jnt_qposadr[j] for j in joints]]
            score = res + 1e-3 * float(np.sum((qa - np.array(_GUESS)) ** 2))
            if best is None or score < best[0]:
                best = (score, sol, res)
            if res < 1e-9 and trial >= 3:
                break
        qpos = best[1]
        residual.append(best[2])
    tg["pad_compression"] = dl
    tg["ik_residual"] = np.array(residual)
    return qpos, tg


def hold_torques(m: mujoco.MjModel, qpos: np.ndarray, tg: Mapping) -> np.ndarray:
    """(nu,) motor torques holding the grasp statically: tau = g(q) - J_c^T f_c on the actuated
    joints, f_c = f_n n the force of the object on each pad at its contact point (2.39)."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    tau_full = d.qfrc_bias.copy()
    jacp = np.zeros((3, m.nv))
    for f in range(4):
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"pad{f + 1}_body")
        mujoco.mj_jac(m, d, jacp, None, tg["point_world"][f], body)
        tau_full -= jacp.T @ (tg["normal_force"][f] * tg["normal_world"][f])
    dofs = m.jnt_dofadr[m.actuator_trnid[:, 0]]
    return tau_full[dofs]


def link_bodies() -> list[str]:
    """Body names of links 1..14 in thesis order."""
    return [f"link{i}" for i in range(1, 15)]


def build(obj: str, p: Mapping, sim: Mapping | None) -> tuple[str, dict, dict]:
    """(MJCF with the grasp keyframe, System spec, metadata) of the planar world."""
    m0 = mujoco.MjModel.from_xml_string(mjcf(obj, p, sim))
    qpos, tg = initial_grasp(m0, obj, p)
    worst = int(np.argmax(tg["ik_residual"]))
    if tg["ik_residual"][worst] > 1e-6:
        raise ConfigError(
            f"world.params.grasp: the contacts of hand {worst + 1} cannot be reached "
            f"(miss of {tg['ik_residual'][worst] * 1e3:.2f} mm); choose other xi, object_pos "
            "or base_x/base_z")
    ctrl = hold_torques(m0, qpos, tg)
    xml = mjcf(obj, p, sim, keyframe=keyframe_block(qpos, ctrl))
    o = p[obj]
    shape = ({"shape": "box", "half_size": list(o["half_size"])} if obj == "box"
             else {"shape": "ellipse", "semi_axes": list(o["semi_axes"])})
    meta = {
        "plane": "xz",
        "keyframe": "grasp",
        "object": {**shape, "body": "object", "geom": "object_geom",
                   "joints": ["object_x", "object_z", "object_rot"],
                   "mass": float(o["mass"]), "inertia": object_inertia(obj, p),
                   "pos0": list(p["object_pos"]), "angle0": float(p["object_angle"]),
                   "chart": ("box faces: xi = u along the face from its centre, c_u = n x y"
                             if obj == "box" else
                             "ellipse: xi = theta, c = (a cos theta, 0, b sin theta)"),
                   "geom_type": ("box" if obj == "box" else o["geom"]),
                   "facets": (None if obj == "box" else int(o["facets"]))},
        "contacts": {
            "fingers": ["finger1", "finger2", "finger3", "finger4"],
            "xi": tg["xi"], "faces": tg["faces"],
            "point_object": tg["point_object"], "normal_object": tg["normal_object"],
            "tangent_object": tg["tangent_object"],
            "normal_force": tg["normal_force"], "pad_compression": tg["pad_compression"],
        },
        "pad": {k: float(v) for k, v in p["pad"].items()}
        | {"joints": [f"pad{f}" for f in range(1, 5)],
           "geoms": [f"pad{f}_geom" for f in range(1, 5)]},
        "pairs": [f"pad{f}_object" for f in range(1, 5)],
        "links": {"bodies": link_bodies(),
                  "mass": list(p["links"]["mass"]) * 2,
                  "inertia": list(p["links"]["inertia"]) * 2,
                  "length": list(p["links"]["length"]) * 2},
        "tau_hold": ctrl,
        "environment": {k: (list(v) if isinstance(v, list | tuple) else v)
                        for k, v in p["environment"].items()},
    }
    return xml, spec(), meta


def nominal_params(obj: str, p: Mapping, mismatch: Mapping) -> dict:
    """World parameters of the controller's nominal model (the mismatch of 4.2): link masses
    (and inertias) scaled, object mass and inertia scaled, link lengths scaled per link number
    of each manipulator (1..7; links 3 and 7 of 4.2 are finger 1's (3)'s first phalanx and finger
    2's (4)'s distal phalanx)."""
    q = copy.deepcopy(dict(p))
    lm = float(mismatch["link_mass"])
    li = lm if mismatch.get("link_inertia") is None else float(mismatch["link_inertia"])
    fl = list(mismatch["link_length"])
    if len(fl) != N_LINKS:
        raise ConfigError(f"nominal.link_length: expected {N_LINKS} factors (links 1..7 of each "
                          f"manipulator), got {len(fl)}")
    q["links"] = {
        "mass": [lm * v for v in p["links"]["mass"]],
        "inertia": [li * v for v in p["links"]["inertia"]],
        "length": [f * v for f, v in zip(fl, p["links"]["length"], strict=True)],
    }
    o = dict(p[obj])
    o["mass"] = float(mismatch["object_mass"]) * o["mass"]
    o["inertia"] = float(mismatch["object_inertia"]) * object_inertia(obj, p)
    q[obj] = o
    return q
