# Thesis 3.2: the dual-arm/hand system (two 2-DOF arms, two 3+2-DOF hands, 14 joints) holding a
# cardboard box. Tips 1 and 2 (hand 1) hold the box on one line; tips 3 and 4 (hand 2) touch it
# "in arbitrary way" and slide, under the task-priority planner (3.20) and the parallel
# force/pose controller (3.21), to the positions symmetric to tips 1 and 2 about the box centre.
# Runnable now with pd_hold; the thesis controller and its parameters are recorded under
# thesis_controller for issue 6.
world:
  name: planar
  object: box
  params:
    object_pos: [0.0, 0.1]          # 3.2.4: the object keeps [0, 0.1] m and 0 rad
    box:
      mass: 0.05                    # not in the thesis: a light cardboard box
      half_size: [0.07, 0.025]      # not in the thesis
    grasp:
      # chart u along each face from its centre, counter-clockwise (top: u = -x, bottom: u = +x)
      # tips at world x = -0.04 (1, top), -0.04 (2, bottom), 0.055 (3, top), 0.045 (4, bottom)
      xi: [0.04, -0.04, -0.055, 0.045]
      faces: [top, bottom, top, bottom]
      normal_force: [2.0, 2.0, 0.2, 0.2]   # 3.2.4: 2, -2, 0.2, -0.2 N (signs: opposite sides)
    pad: {stiffness: 1000.0, damping: 20.0, rest_length: 0.0245}   # 3.2.4
sim:
  timestep: 0.0002      # 3.2.4: Runge-Kutta, 0.2 ms (here semi-implicit Euler at the same step)
  iterations: 8         # the light sliding contacts (0.07-0.3 N) need 8 Newton iterations
  ls_iterations: 16
  duration: 4.0         # 3.2.4
  substeps: 5           # control at 1 kHz
  seed: 0
sensors:
  noise: false          # 3.2 adds no sensor noise
nominal:
  enabled: false        # 3.2 states no model mismatch
controller: pd_hold
thesis_controller:
  name: task_priority_parallel_force   # issue 6: planner (3.20) + controller (3.21)
  planner:
    K_o: 450.0                          # K_o = 450 I_12 (object pose error)
    W: [4, 4, 1, 1, 1, 1, 1, 4, 4, 1, 1, 1, 1, 1]   # diag(4 4 e_5 4 4 e_5) in q order (arms 4)
    tasks:
      symmetric_grasp: {gain: 30.0, xi_threshold: [0.0, 0.0]}        # k_t1 (3.38)
      manipulability:                                                   # (3.41)-(3.42)
        gain: 180.0                                                     # K_t3 = 180 I_4
        w_desired: [1.80, 1.30, 1.80, 1.30]
        w_threshold: [0.0, 0.0, 0.0, 0.0]
      unit_frictionless: {gain: 73.5}                                   # K_t2 = 73.5 I_2
    joint_limits: {q_low: -1.6, q_high: 1.6, delta: 2.2, k_j: 2.0}     # (3.44)
    collision: {d_s: 0.05, k: 1.0}                                      # (3.45)-(3.46)
  force_pose:                           # (3.21)
    K_P: 2.0e+5                         # K_P = 2e5 I_3
    K_D: 150.0                          # K_D = 150 I_3
    k_F: [12.5, 12.5, 1.25, 1.25]
    k_I: 10.0
task:
  object_pose: [0.0, 0.1, 0.0]          # x, z (m), angle (rad), kept during the task
  normal_force: [2.0, 2.0, 0.2, 0.2]    # desired, compressive positive
  # The symmetric-grasp targets of (3.38) for tips 3 and 4 in this world's chart: the
  # mirror images of tips 1 and 2 (world x = +0.04). The thesis prints xi_d3 = -30 mm and
  # xi_d4 = 84.5 mm in the chart of its own (unpublished) box.
  xi_desired: [-0.04, 0.04]
  thesis_xi_desired: [-0.030, 0.0845]
output:
  dir: runs/ch3_dual_arm_box
  log_every: 10
  plots: true
