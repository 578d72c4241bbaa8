# arm2dof_mpc parameters: near objects.
# One ROS 2 parameter file for sim_node, mpc_node and the arm2dof tool
# (sim_node --ros-args --params-file THIS_FILE). Write floats with a decimal point.
/**:
  ros__parameters:
    m1: 1.0  # [kg] mass of link 1
    m2: 1.0  # [kg] mass of link 2
    l1: 1.0  # [m] length of link 1
    l2: 1.0  # [m] length of link 2
    lc1: 0.5  # [m] pivot to centre of mass of link 1 (<= l1)
    lc2: 0.5  # [m] elbow to centre of mass of link 2 (<= l2)
    g: 9.81  # [m/s^2] gravity
    tau_max: 10.0  # [N m] torque limit of each joint
    omega_max: 2.5  # [rad/s] speed limit of each joint
    obstacle_x: [1.45, 1.45]  # [m] x of each circle centre
    obstacle_y: [1.45, -1.45]  # [m] y of each circle centre
    obstacle_r: [0.5, 0.5]  # [m] radius of each circle
    link_points: 5  # [-] P: link 2 is checked at P+1 evenly spaced points
    target: [3.141592653589793, 0.0, 0.0, 0.0]  # [rad, rad, rad/s, rad/s] target state xf
    horizon: 20  # [steps] MPC horizon N
    dt: 0.1  # [s] control sample time and RK4 step
    q_diag: [1000.0, 100.0, 0.1, 0.1]  # [-] diagonal of the state weight Q
    r_diag: [0.01, 0.01]  # [-] diagonal of the torque weight R
    solver: ipopt  # [-] optimiser back-end
    hessian: auto  # [-] IPOPT Hessian of the warm-started MPC solves: gauss-newton (the cost Hessian, constant per solve: cheaper iterations, same converged solution; after 15 iterations the exact one takes over), exact, or auto (gauss-newton for horizon <= 40, exact beyond); cold starts use exact
    estimator: ekf  # [-] state estimator: ekf, or none (raw measurement)
    deadline: 0.1  # [s] control deadline, measurement arrival to command
    rate_hz: 10.0  # [Hz] simulator sample rate
    noise_std: [0.25, 0.25, 0.25, 0.25]  # [rad, rad, rad/s, rad/s] measurement noise std per state (also the EKF measurement model)
    seed: 0  # [-] seed of the measurement noise generator
    initial_state: [0.0, 0.0, 0.0, 0.0]  # [rad, rad, rad/s, rad/s] initial state x0
    command_timeout: 0.5  # [s] sim: zero torque after this long without a valid command
    plant_dt: 0.001  # [s] integration step of the simulated plant
    solve_budget: 0.06  # [s] wall-time limit of one solve (<= deadline); then fall back
    max_iter: 100  # [-] iteration limit of one MPC solve
    obstacle_margin: 0.1  # [m] MPC keeps link 2 this far outside the circles (estimation error)
    omega_margin: 0.0  # [rad/s] MPC keeps the planned speeds this far below omega_max
    slack_weight: 10000.0  # [-] L1 penalty on softened state constraints (speed, objects)
    ekf_process_std: [0.002, 0.002, 0.02, 0.02]  # [rad, rad, rad/s, rad/s] EKF process noise std per sample
    fallback_cold_start: 3  # [-] cold-start the solver after this many failures in a row
    max_measurement_gap: 0.5  # [s] predict without measurements at most this long, then stop
    jit: false  # [-] compile the CasADi functions with the C compiler
    inject_solver_failures: 0  # [solves] TEST HOOK: report this many solves as failed (0: off)
    inject_failures_after: 0  # [solves] TEST HOOK: the injected failures start after this many solves
    open_loop_steps: 100  # [steps] open-loop horizon N
    terminal_nodes: 10  # [steps] open loop: x_k = target for k = N - terminal_nodes .. N
