# The paper's helix (radii 0.4 / 0.6 m, omega = pi rad/s, 0.4 m/s) flown on a PX4 vehicle from the ground:
# guidance takes off to the helix start (trajectory.start: takeoff, set by qgc-bringup --plant mavlink),
# joins it (its clock speeding up from rest over takeoff.join_s), flies 20 s climbing (climb_rate < 0: up in NED), then holds the end point.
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
      linear_drag: 4.34      # PX4 SIH: SIH_KDV 1 N s/m on 1 kg = 1/s on the model mass (px4_waypoints.yaml)
      motor_time_constant: 0.05  # PX4 SIH's SIH_T_TAU (the default, written out): the lag of the vehicle this is for

/**/guidance:
  ros__parameters:
    trajectory:
      type: helix
      radius_x: 0.4
      radius_y: 0.6
      omega: 3.141592653589793
      climb_rate: -0.4
      duration: 20.0
      start: takeoff
    takeoff:
      min_height: 1.0
      join_s: 10.0         # the helix's clock ramps up over 10 s (5 periods): a 3 s ramp rang PX4's loop up to 1 m
      climb_speed: 1.0     # the climb within 1 m/s, 2 m/s^2 (the helix itself needs a_max 7: a
      climb_accel: 2.0     # 1 m climb at those flipped SIH in body-rates mode, Phi > 80 deg)
    v_max: 3.0
    a_max: 7.0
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
    velocity_filter_hz: 1.0  # odom velocity consistent with EKF2's position below 1 Hz (px4_waypoints.yaml)
    attitude_lead_s: 0.15    # attitude mode: R_d sent 0.15 s ahead (PX4's attitude-loop lag on SIH)
    K: [1.2, 1.1, 1.0]
    kappa: 2.0
    p: 1.1

/**/simulator:
  ros__parameters:
    integrator: implicit
    duration: 40.0
    initial:
      position_ned: [0.0, 0.0, -1.0]
      velocity_ned: [0.0, 0.0, 0.0]
      quat_wxyz: [1.0, 0.0, 0.0, 0.0]
      omega_frd: [0.0, 0.0, 0.0]
