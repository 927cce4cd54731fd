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
