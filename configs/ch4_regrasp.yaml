# Thesis 4.2.1: regrasping. The ellipse (m = 1 kg, semi-axes 70 and 28 mm) is held still while
# the fingers slide from non-optimal contacts to the minimum of the grasp-quality cost U (4.8),
# under the object-impedance / direct force controller of 4.1 with internal forces
# f_cId = f_o N(G) n. Runnable now with pd_hold; the thesis gains are under thesis_controller.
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
    grasp:
      # non-optimal contacts (parametric angle theta of c = (a cos theta, 0, b sin theta)):
      # unit frictionless residuals eps_f = 0.117, eps_m / |r|^2 = 0.013 at the start
      xi: [2.36, 3.73, 1.04, -1.14]
      faces: [top, bottom, top, bottom]
      normal_force: [10.0, 10.0, 10.0, 10.0]   # f_o = 10 N along each normal before projection
sim:
  timestep: 0.001
  iterations: 4
  ls_iterations: 8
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
controller: pd_hold
thesis_controller:
  name: object_impedance      # issue 5: (4.1)-(4.7)
  params:
    M_d: 1.0                  # M_d = I_4
    K_d: 900.0                # K_d = 900 I_4
    K_pf: 800.0               # K_pf = 800 I_4
    k_fc: 30.0
    k_fgrad: 30.0             # k_f∇
    K_v: [120.0, 120.0, 4.0]  # object impedance damping
    K_p: 3000.0               # K_p = 3e3 I_2
    k_o: 12.0                 # rotational stiffness
    f_o: 10.0                 # internal force magnitude (4.2.1)
task:
  case: regrasp
  object_pose: [0.0, 0.15, 0.0]   # held still
output:
  dir: runs/ch4_regrasp
  log_every: 10
  plots: true
