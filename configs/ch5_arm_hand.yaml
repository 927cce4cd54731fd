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
tune:                   # armhand tune / armhand validate (armhand_jax.tune): what a good run is
  # The gains of the two loops of Fig. 5.1 (the thesis prints none): the normal-projected hand
  # planner (5.1)/(5.8) per finger -- M_df (hand.M), K_df (hand.K_d), K_pf (hand.K_p), C_f,
  # C_I -- and the wrist impedance filter (5.2) -- M_d, K_d (6,), K_p, K_o (3,). The CLIK (5.7)
  # and the joint tracking gains keep their defaults. The controller stores softplus^-1 of
  # its gains; the tuner works on their logs (start_scale multiplies every gain, an adam step
  # is a relative change; armhand_jax.tune.task).
  params: [hand.M, hand.K_d, hand.K_p, hand.C_f, hand.C_I,
           arm.impedance.M_d, arm.impedance.K_d, arm.impedance.K_p, arm.impedance.K_o]
  # The rollouts start at t = 0, in the grasp phase of 5.2.1 (motion from 24 s, push 25-31 s):
  # the short horizons a gradient affords see the grasp settle -- the fingers' force transient
  # after release of the initial grasp and the object settling in the hand -- where the
  # impedance gains act only through the residual of the static compensation (5.3). To tune
  # against the push as well, move it into the window, e.g. --set world.params.human.t_start=0
  # --set world.params.human.t_end=0.2 --set world.params.human.lobes=1.
  duration: 0.3         # s: the force transient of the grasp settles in about 0.1 s
  worlds: 1             # no randomization and no noise in 5.2: every world would be the same
  validate_worlds: 1    # plant; for a batch enable `randomize` (e.g. object_mass: 0.2)
  iterations: 50
  learning_rate: 0.05   # adam on the log-gains: at most about 5 % per step and gain
  clip: 1.0
  start_scale: 1.0
  loss:                 # per-world loss = sum of weight * mean(error^2) / scale^2
    position: {weight: 1.0, scale: 1.0e-3}      # object pose error (5.9), Fig. 5.7: p_od - p_o
                                                # against the object rigid in the planned
                                                # wrist pose as at t = 0; 1 mm counts 1 (the
                                                # default gains let it settle by ~0.6 mm)
    orientation: {weight: 1.0, scale: 5.0e-3}   # angle of Q_od Q_o^-1, rad; 5 mrad ~ 0.5 mm
                                                # at the 0.1 m scale of the object
    internal_force: {weight: 1.0, scale: 0.25}  # Fig. 5.3: the pads' k dl against the self-
                                                # balancing set points f_nd of (5.1) (5, 5,
                                                # 10 N), N; 0.25 N = 5 % of the 5 N set point
    force: {weight: 0.0}                        # (the controller reports no measured
                                                # normal_force_error: internal_force instead)
    effort: {weight: 0.0}                       # tau is zero: the command goes to the motors
    actuator_effort: {weight: 1.0e-3, scale: 10.0}  # mean |ctrl|^2 / (10 N m)^2 of the WAM's
                                                # motors (gear 1); ~4.5 at rest, mostly the
                                                # holding torques: a light regulariser
    # Grasp firmness apart from where the wrist goes: the measured object pose in the measured
    # wrist frame against its pose there at init. Off here. With the push in the window the
    # position and orientation terms above count the wrist's compliance as error and tuning
    # stiffens the wrist; a loss that lets it comply counts position along y only (the axis
    # the filter does not see) and the slip instead: --set tune.loss.position.axes=[1]
    # --set tune.loss.orientation.weight=0 --set tune.loss.slip.weight=1 --set
    # tune.loss.slip_orientation.weight=1 (benchmarks/RESULTS.md, chapter 5 sections).
    slip: {weight: 0.0, scale: 1.0e-3}           # m
    slip_orientation: {weight: 0.0, scale: 5.0e-3}  # rad
  # No constraint margins: the chapter 5 controller reports none (no friction-cone or joint-
  # limit margins; tune.theorem1 is the chapter 3 law's). A finger losing contact shows as an
  # internal-force error of its whole set point.
