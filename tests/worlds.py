"""Small MJCF worlds for the tests (not the thesis case studies, which live in armhand_jax.worlds).

``TWO_ARM``: a 3D tree with two arms of different joint counts (3 and 4) whose hands have
different numbers of fingers (2 and 3) and of finger joints, a slide joint in a finger, explicit
inertials everywhere, off-axis joint axes, and a free-floating box as the object.
"""

TWO_ARM_XML = """
<mujoco model="two_arm_test">
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="torso" pos="0 0 0.5">
      <inertial pos="0 0 0" mass="5" diaginertia="0.1 0.1 0.1"/>
      <!-- arm A: 3 joints -->
      <body name="a1" pos="0 0.2 0">
        <joint name="a_j1" type="hinge" axis="0 0 1"/>
        <inertial pos="0.1 0 0" mass="1.2" diaginertia="0.01 0.012 0.011"/>
        <body name="a2" pos="0.2 0 0">
          <joint name="a_j2" type="hinge" axis="0 1 0"/>
          <inertial pos="0.1 0.01 0" mass="1.0" diaginertia="0.008 0.009 0.007"/>
          <body name="a3" pos="0.2 0 0" euler="0.1 0.2 0.3">
            <joint name="a_j3" type="hinge" axis="0.3 0.9 0.3"/>
            <inertial pos="0.05 0 0" mass="0.6" diaginertia="0.003 0.004 0.002"/>
            <body name="a_palm" pos="0.1 0 0">
              <inertial pos="0.02 0 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
              <body name="a_f1_1" pos="0.03 0.02 0">
                <joint name="a_f1_j1" type="hinge" axis="0 0 1"/>
                <inertial pos="0.02 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
                <body name="a_f1_2" pos="0.04 0 0">
                  <joint name="a_f1_j2" type="hinge" axis="0 1 0"/>
                  <inertial pos="0.02 0 0" mass="0.04" diaginertia="8e-5 8e-5 8e-5"/>
                  <body name="a_f1_3" pos="0.04 0 0">
                    <joint name="a_f1_j3" type="hinge" axis="0 1 0"/>
                    <inertial pos="0.015 0 0" mass="0.03" diaginertia="5e-5 5e-5 5e-5"/>
                    <site name="a_f1_tip" pos="0.03 0 0" euler="0 0.3 0"/>
                  </body>
                </body>
              </body>
              <body name="a_f2_1" pos="0.03 -0.02 0">
                <joint name="a_f2_j1" type="hinge" axis="0 1 0"/>
                <inertial pos="0.02 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
                <body name="a_f2_2" pos="0.04 0 0">
                  <joint name="a_f2_j2" type="slide" axis="1 0 0"/>
                  <inertial pos="0.02 0 0" mass="0.04" diaginertia="8e-5 8e-5 8e-5"/>
                  <site name="a_f2_tip" pos="0.03 0 0"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <!-- arm B: 4 joints -->
      <body name="b1" pos="0 -0.2 0">
        <joint name="b_j1" type="hinge" axis="0 0 1"/>
        <inertial pos="0.1 0 0" mass="1.1" diaginertia="0.01 0.01 0.01"/>
        <body name="b2" pos="0.2 0 0">
          <joint name="b_j2" type="hinge" axis="0 1 0"/>
          <inertial pos="0.1 0 0.01" mass="0.9" diaginertia="0.008 0.008 0.006"/>
          <body name="b3" pos="0.2 0 0">
            <joint name="b_j3" type="hinge" axis="1 0 0"/>
            <inertial pos="0.05 0 0" mass="0.7" diaginertia="0.004 0.004 0.003"/>
            <body name="b4" pos="0.1 0 0">
              <joint name="b_j4" type="hinge" axis="0 1 0"/>
              <inertial pos="0.03 0 0" mass="0.5" diaginertia="0.002 0.002 0.002"/>
              <body name="b_palm" pos="0.06 0 0" euler="0 0 0.4">
                <inertial pos="0.02 0 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
                <body name="b_f1_1" pos="0.03 0.03 0">
                  <joint name="b_f1_j1" type="hinge" axis="0 1 0"/>
                  <inertial pos="0.02 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
                  <body name="b_f1_2" pos="0.04 0 0">
                    <joint name="b_f1_j2" type="hinge" axis="0 1 0"/>
                    <inertial pos="0.02 0 0" mass="0.04" diaginertia="8e-5 8e-5 8e-5"/>
                    <site name="b_f1_tip" pos="0.03 0 0"/>
                  </body>
                </body>
                <body name="b_f2_1" pos="0.03 0 0">
                  <joint name="b_f2_j1" type="hinge" axis="0 0 1"/>
                  <inertial pos="0.02 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
                  <body name="b_f2_2" pos="0.04 0 0">
                    <joint name="b_f2_j2" type="hinge" axis="0 1 0"/>
                    <inertial pos="0.02 0 0" mass="0.04" diaginertia="8e-5 8e-5 8e-5"/>
                    <site name="b_f2_tip" pos="0.03 0 0"/>
                  </body>
                </body>
                <body name="b_f3_1" pos="0.03 -0.03 0">
                  <joint name="b_f3_j1" type="hinge" axis="0 1 0"/>
                  <inertial pos="0.02 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
                  <body name="b_f3_2" pos="0.04 0 0">
                    <joint name="b_f3_j2" type="hinge" axis="0 1 0"/>
                    <inertial pos="0.02 0 0" mass="0.04" diaginertia="8e-5 8e-5 8e-5"/>
                    <body name="b_f3_3" pos="0.04 0 0">
                      <joint name="b_f3_j3" type="hinge" axis="0 0.6 0.8"/>
                      <inertial pos="0.015 0 0" mass="0.03" diaginertia="5e-5 5e-5 5e-5"/>
                      <body name="b_f3_tipbody" pos="0.03 0 0">
                        <inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>
                        <site name="b_f3_tip" pos="0.005 0 0"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="box" pos="0.6 0 0.5">
      <freejoint name="box_free"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.002 0.003 0.004"/>
      <geom type="box" size="0.05 0.05 0.05" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""

TWO_ARM_SPEC = {
    "arms": [
        {
            "name": "A",
            "joints": ["a_j1", "a_j2", "a_j3"],
            "palm": "a_palm",
            "fingers": [
                {"name": "a_index", "joints": ["a_f1_j1", "a_f1_j2", "a_f1_j3"], "tip": "a_f1_tip"},
                {"name": "a_thumb", "joints": ["a_f2_j1", "a_f2_j2"], "tip": "a_f2_tip"},
            ],
        },
        {
            "name": "B",
            "joints": ["b_j1", "b_j2", "b_j3", "b_j4"],
            "palm": "b_palm",
            "fingers": [
                {"name": "b_f1", "joints": ["b_f1_j1", "b_f1_j2"], "tip": "b_f1_tip"},
                {"name": "b_f2", "joints": ["b_f2_j1", "b_f2_j2"], "tip": "b_f2_tip"},
                {"name": "b_f3", "joints": ["b_f3_j1", "b_f3_j2", "b_f3_j3"], "tip": "b_f3_tip"},
            ],
        },
    ],
    "object": "box",
}


# ----- SEVEN_ARM and FLOATING_HAND -------------------------------------------------------------
# A 7-joint arm (axes z, y, z, y, z, y, z along a vertical line: stretched at q = 0) ending in a
# 3-finger hand: a middle finger on the arm's axis with three flexion joints (so the stretched
# arm is a kinematic singularity of its chain), an index finger with abduction, flexion and a
# slide joint, and a 2-joint thumb carrying a passive elastic pad (slide joint, not in q). The
# arm joints have armature; some links and the free-floating object have full (non-diagonal)
# inertias. FLOATING_HAND is the same hand mounted on a free joint, for checking the wrist
# wrench of the floating-base hand (thesis 2.5) against MuJoCo's inverse dynamics.

_HAND_BODY = """
        <inertial pos="0.004 -0.003 0.02" mass="0.4" fullinertia="6e-4 5e-4 4e-4 2e-5 -1e-5 3e-5"/>
        <site name="palm_site" pos="0 0 0"/>
        <body name="m1" pos="0 0 0.05">
          <joint name="m_j1" type="hinge" axis="0 1 0"/>
          <inertial pos="0.002 0 0.02" mass="0.05" fullinertia="1e-4 9e-5 5e-5 1e-6 2e-6 -1e-6"/>
          <body name="m2" pos="0 0 0.04">
            <joint name="m_j2" type="hinge" axis="0 1 0"/>
            <inertial pos="0 0.001 0.015" mass="0.04" diaginertia="6e-5 6e-5 3e-5"/>
            <body name="m3" pos="0 0 0.035">
              <joint name="m_j3" type="hinge" axis="0 1 0"/>
              <inertial pos="0 0 0.012" mass="0.03" diaginertia="4e-5 4e-5 2e-5"/>
              <site name="m_tip" pos="0 0 0.025" euler="0.2 0 0"/>
            </body>
          </body>
        </body>
        <body name="i1" pos="0.03 0.01 0.045" euler="0 0.2 0">
          <joint name="i_j1" type="hinge" axis="1 0 0"/>
          <inertial pos="0 0 0.015" mass="0.04" diaginertia="5e-5 5e-5 2e-5"/>
          <body name="i2" pos="0 0 0.03">
            <joint name="i_j2" type="hinge" axis="0 1 0"/>
            <inertial pos="0 0 0.02" mass="0.04" diaginertia="6e-5 6e-5 3e-5"/>
            <body name="i3" pos="0 0 0.04">
              <joint name="i_j3" type="slide" axis="0 0.6 0.8"/>
              <inertial pos="0 0 0.012" mass="0.03" diaginertia="4e-5 4e-5 2e-5"/>
              <site name="i_tip" pos="0 0 0.025"/>
            </body>
          </body>
        </body>
        <body name="t1" pos="-0.03 -0.01 0.03" euler="0 -0.6 0.3">
          <joint name="t_j1" type="hinge" axis="0 0 1"/>
          <inertial pos="0 0 0.015" mass="0.05" diaginertia="6e-5 6e-5 3e-5"/>
          <body name="t2" pos="0 0 0.035">
            <joint name="t_j2" type="hinge" axis="0 1 0"/>
            <inertial pos="0 0 0.015" mass="0.04" diaginertia="5e-5 5e-5 2e-5"/>
            <site name="t_tip" pos="0 0 0.03"/>
            <body name="t_pad" pos="0 0 0.03">
              <joint name="t_pad" type="slide" axis="0 0 1" stiffness="1000" damping="20"/>
              <inertial pos="0 0 0.002" mass="0.005" diaginertia="1e-7 1e-7 1e-7"/>
              <geom type="sphere" size="0.006" contype="0" conaffinity="0"/>
            </body>
          </body>
        </body>
"""

SEVEN_ARM_XML = f"""
<mujoco model="seven_arm_test">
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="base" pos="0.1 -0.2 0.3" euler="0 0 0.5">
      <inertial pos="0 0 0" mass="3" diaginertia="0.02 0.02 0.02"/>
      <body name="l1" pos="0 0 0.1">
        <joint name="j1" type="hinge" axis="0 0 1" armature="0.05"/>
        <inertial pos="0.01 0 0.1" mass="2.0" fullinertia="0.02 0.021 0.008 1e-3 -5e-4 2e-4"/>
        <body name="l2" pos="0 0 0.2">
          <joint name="j2" type="hinge" axis="0 1 0" armature="0.04"/>
          <inertial pos="0 0.01 0.1" mass="1.8" diaginertia="0.018 0.017 0.006"/>
          <body name="l3" pos="0 0 0.2">
            <joint name="j3" type="hinge" axis="0 0 1" armature="0.03"/>
            <inertial pos="0 0 0.08" mass="1.4" fullinertia="0.012 0.011 0.004 -4e-4 3e-4 1e-4"/>
            <body name="l4" pos="0 0 0.16">
              <joint name="j4" type="hinge" axis="0 1 0" armature="0.03"/>
              <inertial pos="0.01 0 0.08" mass="1.2" diaginertia="0.01 0.01 0.003"/>
              <body name="l5" pos="0 0 0.16">
                <joint name="j5" type="hinge" axis="0 0 1" armature="0.02"/>
                <inertial pos="0 0 0.05" mass="0.8" diaginertia="0.004 0.004 0.002"/>
                <body name="l6" pos="0 0 0.1">
                  <joint name="j6" type="hinge" axis="0 1 0" armature="0.01"/>
                  <inertial pos="0 0 0.03" mass="0.5" diaginertia="0.002 0.002 0.001"/>
                  <body name="l7" pos="0 0 0.06">
                    <joint name="j7" type="hinge" axis="0 0 1" armature="0.01"/>
                    <inertial pos="0 0 0.02" mass="0.3" diaginertia="8e-4 8e-4 5e-4"/>
                    <body name="palm" pos="0 0 0.04" euler="0 0 0.3">
{_HAND_BODY}
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="ball" pos="0.4 0.3 0.8">
      <freejoint name="ball_free"/>
      <inertial pos="0 0 0" mass="0.7" fullinertia="0.003 0.004 0.005 4e-4 -3e-4 2e-4"/>
      <geom type="sphere" size="0.05" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""

SEVEN_ARM_SPEC = {
    "arms": [
        {
            "name": "arm",
            "joints": ["j1", "j2", "j3", "j4", "j5", "j6", "j7"],
            "palm": "palm",
            "fingers": [
                {"name": "middle", "joints": ["m_j1", "m_j2", "m_j3"], "tip": "m_tip"},
                {"name": "index", "joints": ["i_j1", "i_j2", "i_j3"], "tip": "i_tip"},
                {"name": "thumb", "joints": ["t_j1", "t_j2"], "tip": "t_tip", "pad": "t_pad"},
            ],
        },
    ],
    "object": "ball",
}

FLOATING_HAND_XML = f"""
<mujoco model="floating_hand_test">
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="palm" pos="0 0 1">
      <freejoint name="palm_free"/>
{_HAND_BODY}
    </body>
  </worldbody>
</mujoco>
"""


# ----- TINY: the smallest arm/hand, for checking every function under jit/vmap/grad/float32 ----
# A planar arm (2 hinges about y) with a 1-joint finger, stretched along z at q = 0: there the
# 6 x 3 Jacobian of the finger's chain loses rank (a singular configuration).

TINY_XML = """
<mujoco model="tiny_test">
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="l1" pos="0 0 0.1">
      <joint name="j1" type="hinge" axis="0 1 0" armature="0.01"/>
      <inertial pos="0.01 0 0.1" mass="1.0" fullinertia="0.01 0.011 0.002 1e-4 2e-4 -1e-4"/>
      <body name="l2" pos="0 0 0.2">
        <joint name="j2" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0.1" mass="0.8" diaginertia="0.008 0.008 0.002"/>
        <body name="palm" pos="0 0 0.2">
          <inertial pos="0 0.01 0.02" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
          <body name="f1" pos="0 0 0.03">
            <joint name="f_j1" type="hinge" axis="0 1 0"/>
            <inertial pos="0 0 0.02" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
            <site name="f_tip" pos="0 0 0.04"/>
          </body>
        </body>
      </body>
    </body>
    <body name="puck" pos="0.3 0 0.2">
      <freejoint name="puck_free"/>
      <inertial pos="0 0 0" mass="0.2" diaginertia="1e-3 2e-3 3e-3"/>
    </body>
  </worldbody>
</mujoco>
"""

TINY_SPEC = {
    "arms": [{"name": "arm", "joints": ["j1", "j2"], "palm": "palm",
              "fingers": [{"name": "f", "joints": ["f_j1"], "tip": "f_tip"}]}],
    "object": "puck",
}
