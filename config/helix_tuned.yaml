# Tuned gain set for the paper's §6.2 helix: same vehicle (m, J), same rotor constants and
# limits, same path and initial state as config/paper_helix.yaml; only gains, the s_d and
# Omega_d choices, the integrator and the step h differ. The sweep behind these numbers,
# what they achieve and which targets this vehicle cannot meet (yaw: the rotors give
# ~0.035 N m of yaw torque, the helix's heading reference needs ~0.3 N m) are in
# docs/tuning.md. Core frame: NED inertial, FRD body, SI units.
/**:
  ros__parameters:
    use_sim_time: true
    h: 0.001                                  # 1 kHz (paper 0.01): the position error at t = 5 s scales with h
                                              # (6.4, 3.3, 1.4, 0.80 mm at h = 0.01, 0.005, 0.002, 0.001 s)
    vehicle:                                  # unchanged from paper_helix.yaml
      mass: 4.34
      inertia_diag: [0.0820, 0.0845, 0.1377]
      gravity: 9.81
      arm_length: 0.315
      c_tauf: 8.004e-4
      k_f: 2.5e-5
      rotor_speed_min: 100.0
      rotor_speed_max: 1000.0
      motor_time_constant: 0.0                # instantaneous rotors: the gains are tuned without motor lag

/**/guidance:
  ros__parameters:
    trajectory:                               # unchanged: b_d(t) = [0.4 sin(pi t), 0.6 cos(pi t), 0.4 t]
      type: helix
      radius_x: 0.4
      radius_y: 0.6
      omega: 3.141592653589793
      climb_rate: 0.4
    default_yaw: 0.0                          # hold the initial heading (R(0) = I)

/**/position_control:
  ros__parameters:
    P_diag: [38.0, 38.0, 38.0]                # paper's position gains
    L_v_diag: [25.0, 25.0, 25.0]
    s_d:
      method: body                            # keep the current yaw (our addition, NOTES 14): no yaw demand the rotors cannot give
    omega_d:
      method: analytic                        # exact Omega_d, dOmega_d: no h/2 lag, no cold-start spike (NOTES 9)

/**/attitude_control:
  ros__parameters:
    K: [1.2, 1.1, 1.0]
    L_Omega_diag: [10.0, 10.0, 60.0]          # heavy yaw damping: the yaw channel saturates and must not ring
    k_p: 40.0                                 # stiff roll/pitch: holds the thrust direction while yaw lags
    kappa: 2.0                                # with s_d = body, kappa can be large: Phi < 0.1 deg from 0.34 s
    p: 1.1                                    # in (1, 2) (Theorem 1); close to 1 keeps the sampled loop's chatter small
    eps: 0.0                                  # no regularisation needed at this kappa (eps = 0.01 changes nothing)

/**/simulator:
  ros__parameters:
    integrator: implicit                      # the variational integrator (NOTES 10)
    duration: 5.0
    initial:
      position_ned: [1.0, 0.0, 0.0]
      velocity_ned: [0.0, 0.0, 0.0]
      quat_wxyz: [1.0, 0.0, 0.0, 0.0]
      omega_frd: [0.0, 0.0, 0.0]
