# The paper's §6.2 simulation, as literally as the paper allows: its plant (eqs. 41-45) takes
# the thrust f and torque tau directly, so the actuators are ideal. The same run with real
# rotor limits: config/paper_helix_rotors.yaml.
# A ROS 2 parameter file: `qgc-sim config/paper_helix.yaml` reads it offline, and every
# node takes it with `--ros-args --params-file`. Core frame: NED inertial (e3 down), FRD
# body, SI units. Values the paper leaves open or gets wrong are marked [OPEN] / [ERRATUM].
/**:
  ros__parameters:
    use_sim_time: true
    h: 0.01                                   # §6.2: h = 0.01 s
    vehicle:
      mass: 4.34                              # §6.2: m = 4.34 kg
      inertia_diag: [0.0820, 0.0845, 0.1377]  # [ERRATUM] printed 0.820; Lee et al. 2010 give 0.0820 (NOTES 1)
      gravity: 9.81
      actuators: ideal                        # §6.1 eqs. (41)-(45): (f, tau) drive the body; nothing is clipped
      # [OPEN] eq. (44) rotor constants are not given. Lee et al.: D = 0.315 m,
      # c_tauf = 8.004e-4 m. k_f and the speed limits are ours: 25 N per rotor at
      # 1000 rad/s (thrust/weight 2.35), idle 100 rad/s (0.25 N per rotor). With ideal
      # actuators the mixer still runs on them and reports the samples these rotors could
      # not fly (metrics infeasible_mix_fraction, figure mixer_feasibility.png).
      arm_length: 0.315
      c_tauf: 8.004e-4
      k_f: 2.5e-5
      rotor_speed_min: 100.0
      rotor_speed_max: 1000.0

/**/guidance:
  ros__parameters:
    trajectory:
      type: helix          # §6.2: b_d(t) = [0.4 sin(pi t), 0.6 cos(pi t), 0.4 t]
      radius_x: 0.4
      radius_y: 0.6
      omega: 3.141592653589793
      climb_rate: 0.4

/**/position_control:
  ros__parameters:
    P_diag: [38.0, 38.0, 38.0]      # §6.2: P = 38 I
    L_v_diag: [25.0, 25.0, 25.0]    # §6.2: L_v = 25 I
    s_d:
      method: prop1                 # §6.2 uses Prop. 1 (eq. 22)
      mu: 4.0                       # [OPEN] mu > 3 not given; public re-implementations use 4 (NOTES 8)
    omega_d:
      method: finite_difference     # §6.1 eq. (45): Omega_d by finite difference of R_d

/**/attitude_control:
  ros__parameters:
    K: [1.2, 1.1, 1.0]              # [OPEN] K not given; public re-implementations use diag(1.2, 1.1, 1.0)
    L_Omega_diag: [3.5, 3.5, 3.5]   # §6.2: L_Omega = 3.5 I
    k_p: 4.5                        # §6.2
    kappa: 0.04                     # §6.2 (a gain; Theorem 1's definition would give ~19, NOTES 7)
    p: 1.3333333333333333           # [ERRATUM] §6.2 prints p = 0.75, outside Theorem 1's (1, 2); we read
                                    # 1/p = 0.75 (p = 4/3). config/paper_helix_p075.yaml takes 0.75 literally.
    eps: 0.0                        # the paper's law, unregularised

/**/simulator:
  ros__parameters:
    integrator: explicit            # §6.1 eq. (45) as printed: F_k = exp(h Omega_k^)
    duration: 5.0                   # §6.2: five seconds
    initial:
      position_ned: [1.0, 0.0, 0.0] # b(0) = [1, 0, 0]
      velocity_ned: [0.0, 0.0, 0.0] # v(0) = 0
      quat_wxyz: [1.0, 0.0, 0.0, 0.0]  # R(0) = I
      omega_frd: [0.0, 0.0, 0.0]    # Omega(0) = 0
