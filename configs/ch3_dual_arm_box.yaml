# Thesis 3.2: the dual-arm/hand system (two 2-DOF arms, two 3+2-DOF hands, 14 joints) holding a
# cardboard box. Tips 1 and 2 (hand 1) hold the box on one line; tips 3 and 4 (hand 2) touch it
# "in arbitrary way" and slide, under the task-priority planner (3.20) and the parallel
# force/pose controller (3.21), to the positions symmetric to tips 1 and 2 about the box centre.
# Run with `armhand simulate configs/ch3_dual_arm_box.yaml --engine mujoco` (or mjx); the
# case evaluator (task.case, armhand_jax.cases.ch3) adds the quantities of Figs. 3.3-3.7.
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
  # 3.2.4: Runge-Kutta at 0.2 ms. Here semi-implicit Euler at 0.1 ms with the controller every
  # step: K_P = 2e5 on the light fingertips needs omega T < 2 (with 0.2 ms steps and the
  # controller at 1 kHz the run diverged within 10 ms; parallel_force.from_world notes the
  # translational rows unstable at 0.2 ms even every step).
  timestep: 0.0001
  iterations: 8         # the light sliding contacts (0.07-0.3 N) need 8 Newton iterations
  ls_iterations: 16
  duration: 4.0         # 3.2.4
  substeps: 1           # the controller (3.21) at 10 kHz; the planner's plan at 1 kHz (plan_dt)
  seed: 0
sensors:
  noise: false          # 3.2 adds no sensor noise
nominal:
  enabled: false        # 3.2 states no model mismatch
randomize:
  # Off for the case study (3.2 has one plant). For tuning over a batch of plants:
  # `armhand tune ... --worlds 2 --set randomize.enabled=true` (benchmarks/RESULTS.md, chapter 3
  # closed-loop gains over randomized worlds). Not in the thesis: plausible spreads of a
  # Bioloid-like build and a cardboard box.
  enabled: false
  link_mass: [0.9, 1.1]
  object_mass: [0.8, 1.2]
  friction: [0.7, 1.3]
  pad_stiffness: [0.9, 1.1]
  pad_damping: [0.8, 1.2]
  joint_damping: [0.8, 1.2]
controller:
  name: parallel_force                  # planner (3.20) + parallel force/pose control (3.21)
  params:
    f_d: [2.0, 2.0, 0.2, 0.2]           # 3.2.4: 2, -2, 0.2, -0.2 N (signs: opposite sides)
    # (3.21): K_P = 2e5 I_3, K_D = 150 I_3 on the planar pose (x, z, theta); the rows
    # [x, y, z, rx, ry, rz] here. The rotational rows at 2e5 N m/rad are not stable on these
    # links at any affordable step, so they are softer (see parallel_force.from_world).
    K_P: [2.0e+5, 2.0e+5, 2.0e+5, 20.0, 20.0, 20.0]
    K_D: [150.0, 150.0, 150.0, 0.2, 0.2, 0.2]
    k_F: [12.5, 12.5, 1.25, 1.25]
    k_I: 10.0
    arm_kp: 20.0                        # not in the thesis: "any joint motion control" (3.1.2)
    arm_kd: 0.5
    rho0: 0.0                           # tasks fade in from t = 0 as (3.17) with tau = 0
    # The planner never reads the plant (no object feedback), so its plan (3.20) is computed
    # once with sample time plan_dt (its T of (3.11)) over `duration` s and played back,
    # q_d(t) = q_d(k) + (t - kT) qdot_d(k) (its own Euler integration); set both to null to
    # run the planner inside the loop every control period instead.
    plan_dt: 0.001
    duration: 4.0
    planner:
      K_o: 450.0                        # K_o = 450 I_12 (object pose error)
      # task gains in priority order: t1 moment residual eps_m (scalar, k_t1 = 30),
      # t2 symmetric grasp sigma_s (2 rows, K_t2 = 73.5 I_2), t3 manipulability sigma_w
      # (4 rows, K_t3 = 180 I_4); the sizes of I_2 and I_4 fix which gain is which
      k_t: [30.0, 73.5, 180.0]
      xi_bar: 0.0                       # (3.38) activation threshold
      w_d: [1.80, 1.30, 1.80, 1.30]     # (3.42)
      w_bar: 0.0
      q_limit: 1.6                      # (3.44): +-1.6 rad, delta = 2.2, k_j = 2
      delta: 2.2
      k_jl: 2.0
      d_s: 0.05                         # (3.46): d_s = 50 mm, k = 1
      k_ca: 1.0
      arm_weight: 4.0                   # W = diag(4 4 e_5 4 4 e_5) on q (3.2.4)
      # not in the thesis (see planner.case_study): supervisor thresholds and rates
      cost_high: 0.01
      cost_low: 0.002
      mu: 100.0
      k_grad: 5.0
      reinsert_step: 0.1
      slide_weight: 100.0
task:
  case: dual_arm_box                    # armhand_jax.cases.ch3
  object_pose: [0.0, 0.1, 0.0]          # x, z (m), angle (rad), kept during the task
  normal_force: [2.0, 2.0, 0.2, 0.2]    # desired, compressive positive
  # The symmetric-grasp targets of (3.38) for tips 3 and 4 in this world's chart: the
  # mirror images of tips 1 and 2 (world x = +0.04). The thesis prints xi_d3 = -30 mm and
  # xi_d4 = 84.5 mm in the chart of its own (unpublished) box.
  xi_desired: [-0.04, 0.04]
  thesis_xi_desired: [-0.030, 0.0845]
output:
  dir: runs/ch3_dual_arm_box
  log_every: 10         # a record every 1 ms
  plots: true
tune:
  # Gradient tuning of the parallel force/pose law (3.21): `armhand tune` / `armhand validate`
  # (armhand_jax.tune). The gains are held as logs (value = exp(raw)), so adam moves them by
  # factors. K_P, K_D: the operational rows [x, y, z, rx, ry, rz], shared by the four fingers
  # (a planar finger uses x, z and, with 3 joints, ry); k_F, k_I: one per finger.
  # Not tuned here: the planner's K_o, k_grad, the supervisor's C-bar, C-underbar, mu ((3.12),
  # (3.16), (3.17)) are leaves of the params (planner.*). The plan (3.20) is computed once and
  # played back (plan_dt, duration above); naming planner.* here (or setting a temperature)
  # makes every rollout play back the plan of its own planner params, so the closed-loop loss
  # tunes them too, with `plan_weight` adding the plan's own loss (tune_plan.loss; see
  # armhand_jax.tune.task and benchmarks/RESULTS.md). They are tuned on the plan alone by
  # `armhand tune-plan` (tune_plan below).
  params: [gains.K_P, gains.K_D, gains.k_F, gains.k_I]
  start_scale: 1.0
  worlds: 1             # randomize off: every world is the nominal plant (see randomize above)
  # a CPU smoke size: 200 steps of 0.1 ms; on 2 CPU cores the gradient compiles in 4 to 9 min
  # (the latter on a busy machine), then 0.4 to 1.5 s per iteration
  duration: 0.02
  iterations: 3
  learning_rate: 0.05   # adam on the log gains: at most about 5 % per iteration
  clip: 1.0
  checkpoint_every: 1
  seed: 0
  validate_worlds: 1
  temperature: null     # the relaxed switches are the planner's, not in the rollout (above)
  loss:                 # per-world loss = sum of weight * (mean error^2 / scale^2)
    # no object feedback in 3.2: the controller's info has no plant object pose error
    position: {weight: 0.0}
    orientation: {weight: 0.0}
    # f_d - f_n of (3.21), N: about 11 at the configured gains over the first 20 ms
    force: {weight: 1.0, scale: 0.1}
    # dx_j of (3.21), the planned fingertip pose relative to the palm minus the measured one,
    # all six rows (m and rad, so the angle rows dominate, including the angle a 2-joint
    # finger cannot control): about 11 at the configured gains over the first 20 ms
    finger_pose: {weight: 1.0, scale: 0.01}
    # |tau|^2 over the 14 joints, N m: about 35, so 0.35 with this weight
    effort: {weight: 0.01, scale: 1.0}
    grasp_cost: {weight: 0.0}   # chapter 4's U (4.8), absent here
    joint: {weight: 0.0}        # joint-space controllers only
  # Theorem 1 (A.19)-(A.30) as a params-only term (armhand_jax.control.parallel_force.
  # theorem1_penalty): per finger, the sum over its three conditions (P > 0, Q22 > 0, (A.29))
  # of max(0, log(1 + delta) + log(rhs / lhs))^2 at the best rho of rhos (null: 1e-3..1e4),
  # with the model bounds of the finger at the initial grasp; Phi: domain radius (A.22),
  # k_n = 0: flat box faces (3.27). At the configured gains it is about 550: fingers 2 and 4
  # satisfy Theorem 1, the 3-joint fingers 1 and 3, near-singular at the initial grasp, fail
  # (A.29) by factors of about 2e7 and 2e5; the weight 0.02 makes it about 11, the size of the
  # force and pose terms.
  theorem1: {weight: 0.02, Phi: 0.01, k_n: 0.0, delta: 0.05, rhos: null}

tune_plan:
  # Gradient tuning of the planner on its plan (`armhand tune-plan`, armhand_jax.tune.plan):
  # the supervisor's removal / reinsertion thresholds C-bar (3.12), C-underbar (3.16) and rate
  # mu (3.17), the CLIK gain K_o (3.6), the task gains k_t (3.7) and k_grad (3.10), through the
  # relaxed switches (armhand_jax.planner.relax) at a temperature annealed over the run;
  # validated on the hard plan (the thesis's logic). The plan does not read the plant, so there
  # is no batch of worlds. Each loss term is 1 on the start's hard plan.
  params: [K_o, k_t, k_grad, cost_high, cost_low, mu]
  start_scale: 1.0
  duration: 1.0         # s of plan at plan_dt = 1 ms (a CPU size; the case study plans 4 s)
  iterations: 10
  learning_rate: 0.1    # adam on the log values: about 10 % per iteration
  clip: 1.0
  backtrack: 0.5
  backtrack_tolerance: 1.0
  checkpoint_every: 1
  seed: 0
  temperature: {start: 0.3, end: 0.01, schedule: geometric}
  loss:
    object: 1.0               # mean |e~_o|^2, the object poses through the fingers (3.4)
    tasks: [1.0, 1.0, 1.0]    # eps_m (3.35), sigma_s (3.38), sigma_w (3.42)
    constraint: 1.0           # mean C_Sigma (3.9): joint limits (3.44), collisions (3.46)
    # mean qdot~^T W qdot~ (W of 3.2.4). At 0.1 the tuned plan (the same loss otherwise) made
    # the object drift 8.0 mm in the first second of closed loop (CPU MuJoCo; start: 4.7 mm),
    # at 1 it drifts 5.4 mm and ends 2.1 mm off (start: 3.2 mm); benchmarks/RESULTS.md
    effort: 1.0
