# Thesis 4.2.1: regrasping. The ellipse (m = 1 kg, semi-axes 70 and 28 mm) is held still while
# the fingers slide from non-optimal contacts to the minimum of the grasp-quality cost U (4.8),
# under the object-impedance / direct force controller of 4.1 with internal forces
# f_cId = f_o N(G) n. Gains below (the changes from the thesis, with their reasons, there).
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
    # mismatch on, 3 s, CPU MuJoCo): mu = 0: force error 0.30 N; 0.1: 1.42 N, object within
    # 3.6 mm; 0.5 (the world's default): diverges at 1.9 s.
    # The 1.42 N at mu = 0.1 is not a bias but a friction-induced stick-slip oscillation of the
    # pads: over the last 0.3 s the signed errors average 0.07-0.24 N while their standard
    # deviations are 1.2-2.2 N (the metric averages |f_nd - f_n|); the pads slip to and fro at
    # 30-50 mm/s rms, stuck only 20-40 % of the time, the pad contact force swings with a std
    # of 10-16 N (the pad spring filters that to +-1-2 N) and the object shakes at 0.7-0.9
    # rad/s rms (mu = 0: 0.06). Noise off 1.06 N, nominal mismatch off 1.36 N, both off 1.85 N;
    # the exact ellipsoid primitive instead of the 128-facet prism 1.51 N; 50 solver iterations
    # instead of 4 halve it (0.71 N, an oscillation at 71 Hz remains). No controller gain
    # removes it: K_v halved 1.83 N, K_d = 1800 1.99 N, K_pf = 400 1.52 N, k_fgrad = 3 2.29 N.
    # At mu = 0 the 0.30 N is a steady bias of the proportional force loop against the
    # nominal mismatch (finger 4: mean 0.30 N, std 0.03 N); mismatch off: 0.105 N; noise and
    # mismatch off: 0.10 N.
    friction: 0.1
    grasp:
      # non-optimal contacts (parametric angle theta of c = (a cos theta, 0, b sin theta)):
      # unit frictionless residuals eps_f = 0.117, eps_m / |r|^2 = 0.013 at the start
      xi: [2.36, 3.73, 1.04, -1.14]
      faces: [top, bottom, top, bottom]
      normal_force: [10.0, 10.0, 10.0, 10.0]   # f_o = 10 N along each normal before projection
sim:
  timestep: 0.001
  iterations: 4
  # MuJoCo C's line search needs 16 here where MJX's meets its tolerance in 8: with 8, CPU
  # MuJoCo scored tuned gains 19.9 on 8 held-out worlds where MJX scored 6.42, all of it in the
  # force term of the sliding pads; with 16 (and 50) both give 6.42 (benchmarks/RESULTS.md,
  # 2026-12-25, "the line search's cap")
  ls_iterations: 16
  duration: 3.0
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
    K_v: [63.0, 63.0, 0.024]
    K_p: 1000.0
    k_o: 0.1
    f_o: 10.0                 # internal force magnitude (4.2.1)
    # K_q0 (not in the thesis; package default 10): with damping only, the internal motions
    # of the 7-joint arms integrate the 90 % link-mass mismatch into joint drifts of 3-5
    # rad/s that kick the grasp after ~0.13 s. A posture spring (null_stiffness, 1/s^2) on the
    # null space of J_p with K_q0 = 100 1/s (overdamped: 100^2 / 4 = 2500 > 400) keeps
    # them bounded (holding the optimal grasp: drift 0.45 mm over 0.5 s instead of divergence).
    K_q0: 100.0
    null_stiffness: 400.0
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
task:
  case: regrasp
  object_pose: [0.0, 0.15, 0.0]   # held still
output:
  dir: runs/ch4_regrasp
  log_every: 10
  plots: true
tune:                         # armhand tune / validate; every other key at its default (README)
  # One vote per world: each world's gradient scaled to 1e-3 x the median per-world norm
  # before the mean. The per-world norms of this closed loop spread over four to nine orders
  # of magnitude (nearly unstable worlds), so the plain mean follows one or two worlds. From
  # the 0.2x start, 1024 worlds x 0.1 s, 50 iterations: best loss 2192 with the plain mean,
  # 94.0 with one vote (GPU); 8 worlds: 3255 against 1370 (0.1 s), 4032 against 99.5 (0.05 s).
  # With 2 worlds one vote is little more than a normalisation, and the quick start does
  # worse with it at its seed (training 42.8 plain against 75.7, held out 95.5 against 214;
  # benchmarks/RESULTS.md). null: the plain mean.
  world_clip: 0.001
