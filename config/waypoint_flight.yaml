# Waypoint flight: the vehicle hovers 1 m up (NED z = -1) and flies the waypoints that
# arrive on the `waypoints` topic (nav_msgs/Path in map/ENU). Heading-based s_d (NOTES 14),
# analytic Omega_d, implicit LGVI. Vehicle as config/paper_helix.yaml.
/**:
  ros__parameters:
    use_sim_time: true
    h: 0.01
    vehicle:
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
    trajectory:
      type: hover
      center_ned: [0.0, 0.0, -1.0]
    v_max: 1.5
    a_max: 2.0
    default_yaw: 0.0

/**/position_control:
  ros__parameters:
    P_diag: [38.0, 38.0, 38.0]
    L_v_diag: [25.0, 25.0, 25.0]
    s_d:
      method: heading
    omega_d:
      method: analytic

/**/attitude_control:
  ros__parameters:
    K: [1.2, 1.1, 1.0]
    L_Omega_diag: [3.5, 3.5, 3.5]
    k_p: 4.5
    kappa: 2.0
    p: 1.1
    eps: 0.0

# --plant mavlink (qgc-bringup): the bridge to PX4 / the test vehicle. In body_rates mode
# its kinematic stage of the finite-time law has its own K, kappa, p (here the same values
# as attitude_control's above; keep them in step by hand).
/**/mavlink_bridge:
  ros__parameters:
    mode: attitude
    thrust_model: hover
    hover_thrust: 0.5
    setpoint_rate_hz: 50.0
    K: [1.2, 1.1, 1.0]
    kappa: 2.0
    p: 1.1

/**/simulator:
  ros__parameters:
    integrator: implicit
    duration: 20.0
    initial:
      position_ned: [0.0, 0.0, -1.0]
      velocity_ned: [0.0, 0.0, 0.0]
      quat_wxyz: [1.0, 0.0, 0.0, 0.0]
      omega_frd: [0.0, 0.0, 0.0]
