# Thesis 4.2.2, second part: the object-motion trajectory executed against a purely elastic
# environment acting at the object CoG, h_e = -K_e (x_o - x_r) (4.10), with
# K_e = diag{5 N/mm, 5 N/mm, 0 N mm/rad} and rest pose x_r = [0, 60 mm, 0].
# Read as a surface at the rest height that the object meets near the end of the (downward,
# see ch4_object_motion.yaml) motion from [0, 150] to [50, 50] mm: the elastic force acts only
# while the object is below y_r = 60 mm, so the impedance gives "limited interaction forces at
# the expense of a position error" (4.2.2). Taken literally as a bilateral spring, x_r lies
# 90 mm below the start and pulls 450 N at t = 0, far beyond what 10 N grasp forces hold (the
# run diverges at 0.07 s; unilateral: false gives it). The surface is frictionless: K_e,x is
# not applied (with it, anchored at x_r = 0, the 50 mm horizontal motion would meet 250 N).
# Impedance prediction at rest (cases/ch4.py): K_e (K_p (z_r - z_od) + dm g) / (K_e + K_p) =
# 833 N/m * 10 mm + 5/6 * 0.49 N = 8.33 + 0.41 = 8.75 N, position error 8.25 mm; dm g = 0.49 N
# is the weight the controller's 95 % nominal object mass leaves to K_p (exact model: 8.33 N).
# Each newton of unmodelled vertical force on the object moves h_e by 5/6 N (0.17 mm of
# height). Measured (CPU MuJoCo, 4 s, final 0.4 s, seed 0): this config 10.25 N (seeds 1, 2:
# 10.23, 9.94 N), the grasp held throughout; over 6 s it is not at rest (13.0 N in the last
# 0.4 s, the object 0.7 mm lower; frictionless pads: 9.8 N, from 8.9 N at 4 s; a slow drift
# not explained yet). Frictionless pads (world.params.friction=0): 8.93 N
# against 8.75 N predicted; also without noise 8.77 N (8.74); without the nominal mismatch
# 8.20 N against the exact model's 8.33 N; neither 8.16 N (8.33). So the impedance's
# prediction holds within 2 % with frictionless pads, and the 1.5 N above it with mu = 0.1 is
# the pads' friction, a vertical force the controller neither measures nor models.
# With the regrasp's k_o = 0.1 (earlier) the object turned by up to 0.59 rad against the
# surface, the pad axes stood 46-63 deg off the contact normals, and the excess was 1 N even
# with frictionless pads (9.76 N).
world:
  name: planar
  object: ellipse
  params:
    object_pos: [0.0, 0.15]
    ellipse:
      mass: 1.0
      semi_axes: [0.07, 0.028]
      # printed as 10 kg m^2: a typo (7000 times a uniform elliptic plate of this mass and size,
      # m (a^2 + b^2) / 4 = 1.42e-3 kg m^2; probably 10 kg cm^2). null: the uniform plate.
      inertia: null
    # Pad-object Coulomb friction. The thesis's contact model has "a constant static and a
    # viscous term" it does not quantify; the controller measures normal forces only, so
    # friction is an unmodelled disturbance of the sliding fingers. Regrasp (noise and nominal
    # mismatch on, 3 s, CPU MuJoCo): mu = 0: force error 0.30 N; 0.1: 1.42 N (a stick-slip
    # oscillation of the pads, see ch4_regrasp.yaml), object within 3.6 mm; 0.5 (the world's
    # default): diverges at 1.9 s.
    friction: 0.1
    grasp:
      # the optimal (symmetric) contacts: sum of normals and of moments vanish, U = 0
      xi: [2.2416, 4.0416, 0.9, -0.9]
      faces: [top, bottom, top, bottom]
      normal_force: [10.0, 10.0, 10.0, 10.0]   # f_cId = f_o N(G) n = 10 n for this grasp
    environment:
      enabled: true
      stiffness: [5000.0, 5000.0, 0.0]   # K_e: N/m, N/m, N m/rad
      damping: [0.0, 0.0, 0.0]           # purely elastic
      rest: [0.0, 0.06, 0.0]             # x_r: m, m, rad (4.10)
      unilateral: true                   # a frictionless surface at z_r (worlds/planar.py)
sim:
  timestep: 0.001
  iterations: 4
  ls_iterations: 8
  duration: 4.0
  substeps: 1
  seed: 0
sensors:                      # 4.2
  noise: true
  joint_std: 5.0e-4
  force_std: 5.0e-3
  object_pos_std: 1.0e-5
  object_rot_std: 0.01
nominal:                      # 4.2: 90 % link masses, 95 % object mass and inertia,
  enabled: true               # links 3 and 7 of each manipulator 95 % and 105 % long
  link_mass: 0.9
  object_mass: 0.95
  object_inertia: 0.95
  link_length: [1.0, 1.0, 0.95, 1.0, 1.0, 1.0, 1.05]
randomize:
  enabled: false
controller:
  name: object_impedance      # issue 5: (4.1)-(4.7)
  # Thesis gains of 4.2 where they work in this world; the changes, each with its reason
  # (CPU MuJoCo runs of this config, noise and nominal mismatch on):
  params:
    M_d: 1.0                  # M_d = I_4
    K_d: 900.0                # K_d = 900 I_4
    K_pf: 800.0               # K_pf = 800 I_4
    k_fc: 30.0                # read with millimetres (length_unit, see object_impedance)
    k_fgrad: 30.0             # k_f-nabla, as k_fc
    # Object-level gains: the thesis's K_p = 3e3 I_2, K_v = diag(120, 120, 4), k_o = 12 diverge
    # here. The object impedance acts through the finger force loop, whose closed loop with
    # the 1000 N/m pads is M_d pddot + K_d pdot + K_pf k_fc k_pad p: poles at 27 and 870 1/s;
    # an object-level bandwidth above ~27 1/s is not realised and the loop chatters (desired
    # normal forces swing by +-30 N, fingers let go). The thesis's rotational pair was tuned
    # for the printed M_o = 10 kg m^2 (sqrt(k_o/M_o) = 1.1 rad/s); on the uniform plate
    # (1.42e-3 kg m^2) it is 92 rad/s, and K_v,theta / M_o = 2800 1/s is beyond the 1 kHz
    # control rate: with the 0.01 rad orientation noise of 4.2 the held optimal grasp drifts
    # 16 mm in 0.5 s (k_o = 1e-3: 0.46 mm). Translation: sqrt(K_p/m) = 55 rad/s. Chosen: the
    # bandwidths 8.4 rad/s (k_o = 0.1) and 32 rad/s (K_p = 1e3), critically damped
    # (K_v = 2 sqrt(K m)); with them the regrasp no longer diverges (CPU MuJoCo runs).
    # Rotation here: k_o = 3 (bandwidth 46 rad/s), K_v,theta = 2 sqrt(3 x 1.42e-3) = 0.1306.
    # With the regrasp's k_o = 0.1 the object turns once it meets the surface (0.09 rad at
    # 2.6 s, 0.43 rad at 3.8 s): the finger-force errors leave a moment that 0.1 N m/rad
    # hardly resists, finger 1's force runs to zero and the grasp is lost at 3.94 s (a 6 s run
    # diverges at 4.19 s). k_o = 0.3: 0.38 rad, held for 4 s; 1: 0.12 rad, held for 4 s but
    # finger 1 below 0.2 N at 5.9 s of a 6 s run; 3: 0.05 rad (seeds 1, 2: 0.07, 0.06), held
    # for 6 s, orientation within 0.08 rad; 10: 0.08 rad.
    K_v: [63.0, 63.0, 0.1306]
    K_p: 1000.0
    k_o: 3.0
    f_o: 10.0                 # internal force magnitude (4.2.1)
    # K_q0 (not in the thesis; package default 10): with damping only, the internal motions
    # of the 7-joint arms integrate the 90 % link-mass mismatch into joint drifts of 3-5
    # rad/s that kick the grasp after ~0.13 s. A posture spring (null_stiffness, 1/s^2) on the
    # null space of J_p with K_q0 = 100 1/s (overdamped: 100^2 / 4 = 2500 > 400) keeps
    # them bounded (holding the optimal grasp: drift 0.45 mm over 0.5 s instead of divergence).
    K_q0: 100.0
    # Per joint (joints 1-14 in the thesis's order; arms: 1, 2 and 8, 9), not in the thesis. With
    # one K_qp = 400 for all, the internal motions settle at the least equally weighted change
    # of posture, so the fingers make most of the 112 mm: finger 1's joint 5 reaches its 1.74
    # rad limit and joint 4 goes straight at 2.8-3.2 s, the finger lets go and the run diverges
    # (downward motion, CPU MuJoCo). Stiff fingers (2500 1/s^2, critically damped with K_q0 =
    # 100) and soft arms (25) make the arms carry the object: arm joints move by up to 1 rad,
    # finger joints by at most 0.66 rad (finger 1's distal joint); with k_o = 0.1 the grasp
    # then held until finger 1 let go at 3.94 s, with k_o = 3 (above) it holds throughout.
    null_stiffness: [25, 25, 2500, 2500, 2500, 2500, 2500, 25, 25, 2500, 2500, 2500, 2500, 2500]
    # The joint-limit cost (3.44) of 3.2.4 (+-1.6 rad, k_j = 2, delta = 2.2) in the null space,
    # k_nabla of (3.10): with the soft arms, arm 2's elbow (joint 9) otherwise runs into its
    # 1.74 rad limit at 2 s; with it, joint 9 stays at or below 1.73 rad.
    joint_limit_gain: 1000.0
    # w_t of the weighted pseudo-inverse G_W^dagger (2.70), "chosen according to the contact
    # model": the direct force law (4.6) tracks only normal forces, and with the plain
    # pseudo-inverse (w_t = 1) about 90 % of a horizontal object force lands in tangential
    # components nobody tracks (the normals are within 18 deg of vertical), so friction from the
    # sliding fingers pushes the object 50-70 mm sideways. w_t = 100 puts the wrench on the
    # normal components.
    tangential_weight: 100.0
    # Contact points from the sensed pad positions (tactile channel, 1e-5 m noise) instead of
    # the nominal kinematics: with links 3 and 7 at 95 % / 105 % the kinematic estimate is off
    # by about 3 mm, which near the ends of the minor axis (curvature 89 1/m) turns the normals
    # by up to 15 degrees (regrasp with the kinematic estimate, friction 0: normal-force error
    # 3.0 N, object drifting 5 mm; measured: 0.31 N, 0.78 mm).
    contact_points: measured
    # The position error during the motion (peak 9.5-10 mm at the 84 mm/s peak velocity) is
    # the direct force law (4.6) as printed: it damps the absolute fingertip velocity, so that
    # moving at v takes a normal-force error K_d v / (K_pf k_fc) = 3.2 N per finger, which the
    # object impedance balances with K_p times a lag. follow_object: planned feeds the planned
    # motion forward (the fingers damp their velocity relative to the planned contact-point
    # velocity, and get the planned acceleration) and tracks the motion within 0.3-2 mm, but
    # with k_o = 0.1 finger 1 lost its force within 0.3-0.7 s after the motion stopped and the
    # grasp was lost before 4 s (also with pad friction 0, or a pseudo-inverse damping of
    # 0.01). With k_o = 3 the grasp holds with it too (object error 4.4 mm RMS against 6.9 mm
    # off), but the interaction force ends at 12.6 N against the 8.75 N predicted (off:
    # 10.25 N), and the interaction force is what this case is about. Following the measured
    # object twist (follow_object: measured) removes the fingers' damping of the object and
    # diverged at 2.5 s (k_o = 0.1). Kept off.
    follow_object: false
    trajectory:               # the task's motion, for the controller (4.2.2)
      displacement: [0.05, -0.10, 0.0]   # downward, see ch4_object_motion.yaml
      t_start: 0.5
      t_end: 3.0
task:
  case: environment
  trajectory:                 # smooth (quintic) point-to-point motion of the object CoG
    start: [0.0, 0.15, 0.0]   # x, z (m), angle (rad)
    displacement: [0.05, -0.10, 0.0]  # 50 mm horizontal, 100 mm vertical, downward (4.2.2)
    t_start: 0.5              # s (not in the thesis)
    t_end: 3.0                # s (not in the thesis)
output:
  dir: runs/ch4_environment
  log_every: 10
  plots: true
