# Thesis 5.2: a 7-DOF Barrett WAM with a BarrettHand (here a BarrettHand-like underactuated hand:
# 3 fingers, spread fixed at zero, each finger's two joints coupled 1/3) grasps an object with a
# handle, fingertips symmetric about its centre of mass; normal forces are regulated to 5, 5 and
# 10 N (thumb); then a fifth-order trajectory moves the object -0.5 m along z and +0.3 m along x
# of the base frame, holding y, ending with the object's x axis parallel to the world x, while a
# human pushes and pulls the handle; finally the object is pressed against a horizontal table.
# Feedback: arm joints 500 Hz, hand joints 100 Hz, wrist F/T 500 Hz, tactile 40 Hz.
world:
  name: wam
  object: handle_box
  params:
    grasp:
      normal_force: [5.0, 5.0, 10.0]   # 5.2.1 (F1, F2, thumb): self-balancing internal forces
      flexion: 0.1
      palm_pos: [0.45, 0.0, 0.3]       # wrist start (m, WAM base frame; not in the thesis)
      palm_yaw: 1.0708                 # object x axis 0.5 rad off the world x at the start
    trajectory:
      displacement: [0.3, 0.0, -0.5]   # 5.2.1
    table:
      press: 0.005                     # table top 5 mm above the object's final bottom
    contact:                           # pad-object pairs: d0 0.998 (world default 0.99) cuts
      solimp: [0.998, 0.999, 0.0005, 0.5, 2.0]   # the object's creep under MuJoCo's soft
                                       # friction 5x, 0.36 -> 0.074 mm/s (worlds/wam.py notes)
    human:                             # push/pull on the handle during the motion
      t_start: 25.0
      t_end: 31.0
      amplitude: 10.0                  # N (not in the thesis: Fig. 5.5 shows the wrist wrench)
      lobes: 4
      direction: [1.0, 0.0, 0.0]
sim:
  timestep: 0.001
  iterations: 8
  ls_iterations: 16
  duration: 40.0        # 5.2.1: 24 s grasp and force regulation, 16 s trajectory
  substeps: 2           # control period 2 ms (the 500 Hz arm loop)
  rates: {arm: 500, hand: 100, tactile: 40, wrist_ft: 500}
  seed: 0
sensors:
  noise: false          # a real experiment: no noise model in the thesis
nominal:
  enabled: false        # 5.2: static compensation (5.3) only; no mismatch stated
  link_length: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
controller:
  name: wrist_impedance   # (5.1)/(5.8) hand planner 100 Hz, (5.2)-(5.3) wrist impedance and
  params:                 # (5.7) CLIK 500 Hz, joint tracking (Fig. 5.1)
    f_desired: [5.0, 5.0, 10.0]   # 5.2.1: F1, F2, thumb (projected on the internal forces)
    compensation: static          # only the static compensation (5.3) was used (5.2.1)
    mask: [1, 0, 1, 1, 0, 1]      # the y force and the moment about y are not fed back
    trajectory:                   # fifth-order, -0.5 m z and +0.3 m x of the base, y held,
      - start: 24.0               # ending with the object's x axis along the world x
        duration: 8.0             # the thesis's last 16 s: motion to ~32 s, then the press
        dp: [0.3, 0.0, -0.5]
        align_object_x: true
    # the thesis prints no gains for chapter 5: the controller's defaults (DEFAULT_GAINS)
task:
  case: arm_hand
  normal_force: [5.0, 5.0, 10.0]
  phases:
    grasp: [0.0, 24.0]            # s
    motion: [24.0, 32.0]          # s; the object meets the table around 32 s (5.2.1)
    press: [32.0, 40.0]
  trajectory:
    profile: quintic
    displacement: [0.3, 0.0, -0.5]
    align_object_x: true
output:
  dir: runs/ch5_arm_hand
  log_every: 10
  plots: true
