"""A small grasp world for the engine's tests, and its sanity checks against MuJoCo C.

``PINCH``: two one-joint "arms" (hinges about y), each carrying a one-joint finger whose tip
has an elastic pad (slide joint, k = 1000 N/m, 20 N s/m; its coordinate is minus the
compression), squeezing a box (slide x, slide z, hinge y) from both sides. The keyframe starts
the pads compressed by 2.5 mm with 0.5 mm of contact penetration left, so contacts exist from
the first step and the box is held by friction (it creeps slowly under soft contacts, which
keeps rollout losses smooth in the gains). nq = nv = 9: arms and fingers 4, pads 2, box 3.
"""

import jax
import mujoco
import numpy as np

# XLA options that halve MJX compile times on CPU at the price of slower runs: the engine
# tests run short horizons, where compilation dominates.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def fast_jit(f, **kw):
    """``jax.jit`` with :data:`FAST_COMPILE`."""
    return jax.jit(f, compiler_options=FAST_COMPILE, **kw)

PINCH_XML = """
<mujoco model="pinch">
  <option timestep="0.001" gravity="0 0 -9.81" iterations="4" ls_iterations="8"
          cone="elliptic"/>
  <default>
    <joint damping="0.05"/>
    <geom contype="0" conaffinity="0" solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <body name="l_base" pos="-0.12 0 0.2">
      <joint name="l_a1" type="hinge" axis="0 1 0" range="-1.74 1.74"/>
      <inertial pos="0 0 -0.03" mass="0.2" diaginertia="1e-4 1e-4 1e-4"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.06" size="0.01"/>
      <body name="l_palm" pos="0 0 -0.06">
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <body name="l_fing" pos="0 0 0">
          <joint name="l_f1" type="hinge" axis="0 1 0" range="-1.74 1.74"/>
          <inertial pos="0.03 0 0" mass="0.07" diaginertia="4e-5 4e-5 4e-5"/>
          <geom type="capsule" fromto="0 0 0 0.06 0 0" size="0.008"/>
          <site name="l_tip" pos="0.06 0 0"/>
          <body name="l_padb" pos="0.06 0 0">
            <joint name="l_pad" type="slide" axis="1 0 0" stiffness="1000" damping="20"
                   springref="0"/>
            <inertial pos="0 0 0" mass="0.005" diaginertia="1e-7 1e-7 1e-7"/>
            <geom name="l_padg" type="sphere" size="0.01" contype="1" conaffinity="2"
                  friction="1 0.005 0.0001"/>
          </body>
        </body>
      </body>
    </body>
    <body name="r_base" pos="0.12 0 0.2">
      <joint name="r_a1" type="hinge" axis="0 1 0" range="-1.74 1.74"/>
      <inertial pos="0 0 -0.03" mass="0.2" diaginertia="1e-4 1e-4 1e-4"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.06" size="0.01"/>
      <body name="r_palm" pos="0 0 -0.06">
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <body name="r_fing" pos="0 0 0">
          <joint name="r_f1" type="hinge" axis="0 1 0" range="-1.74 1.74"/>
          <inertial pos="-0.03 0 0" mass="0.07" diaginertia="4e-5 4e-5 4e-5"/>
          <geom type="capsule" fromto="0 0 0 -0.06 0 0" size="0.008"/>
          <site name="r_tip" pos="-0.06 0 0"/>
          <body name="r_padb" pos="-0.06 0 0">
            <joint name="r_pad" type="slide" axis="-1 0 0" stiffness="1000" damping="20"
                   springref="0"/>
            <inertial pos="0 0 0" mass="0.005" diaginertia="1e-7 1e-7 1e-7"/>
            <geom name="r_padg" type="sphere" size="0.01" contype="1" conaffinity="2"
                  friction="1 0.005 0.0001"/>
          </body>
        </body>
      </body>
    </body>
    <body name="box" pos="0 0 0.14">
      <joint name="box_x" type="slide" axis="1 0 0"/>
      <joint name="box_z" type="slide" axis="0 0 1"/>
      <joint name="box_ry" type="hinge" axis="0 1 0"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
      <geom name="boxg" type="box" size="0.053 0.02 0.03" contype="2" conaffinity="1"
            friction="1 0.005 0.0001"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0 0 -0.0025 0 0 -0.0025 0 0 0"/>
  </keyframe>
</mujoco>
"""

PINCH_SPEC = {
    "arms": [
        {"name": "L", "joints": ["l_a1"], "palm": "l_palm",
         "fingers": [{"name": "l", "joints": ["l_f1"], "tip": "l_tip", "pad": "l_pad"}]},
        {"name": "R", "joints": ["r_a1"], "palm": "r_palm",
         "fingers": [{"name": "r", "joints": ["r_f1"], "tip": "r_tip", "pad": "r_pad"}]},
    ],
    "object": "box",
}


def pinch_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(PINCH_XML)


def test_pinch_world_starts_with_both_pads_in_contact_with_the_box():
    m = pinch_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    pairs = {tuple(sorted((int(d.contact[i].geom1), int(d.contact[i].geom2))))
             for i in range(d.ncon)}
    box = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "boxg")
    for pad in ("l_padg", "r_padg"):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, pad)
        assert tuple(sorted((g, box))) in pairs
    assert all(d.contact[i].dist < 0 for i in range(d.ncon))
    # the pad springs push: k * 2.5 mm = 2.5 N on each pad joint
    for j in ("l_pad", "r_pad"):
        dof = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]
        np.testing.assert_allclose(d.qfrc_passive[dof], 2.5, rtol=1e-9)
