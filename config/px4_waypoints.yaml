# Waypoint flight on PX4 SITL with the SIH quadrotor (docs/mavlink.md, "Flying a real PX4
# SITL"): config/waypoint_flight.yaml with what SIH's vehicle and PX4's EKF2 need:
#   vehicle.linear_drag  SIH's air drag SIH_KDV = 1 N s/m on its 1 kg, i.e. 1/s: 4.34 N s/m
#                        on the model mass (the bridge's normalised thrust scales f by the
#                        hover thrust, so the model's accelerations are SIH's); fed forward
#                        in eq. (17) (position_control.drag_feedforward)
#   velocity_filter_hz   EKF2's velocity disagrees with its own position derivative by
#                        0.07-0.16 m/s over seconds; eq. (17) turns that into an offset
#                        -P^-1 L_v dv. Below 1 Hz the bridge's odom velocity follows the
#                        position (core/velocity_filter.py).
#   attitude_lead_s      PX4's attitude and rate loops with SIH's 50 ms motors follow the
#                        thrust axis ~0.15 s late; attitude mode sends R_d that far ahead
#                        along Omega_d, dOmega_d (mavlink/bridge.py setpoint_of_target).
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
      motor_time_constant: 0.0                # (the test vehicle's rotors; PX4 mixes for itself)
      linear_drag: 4.34                       # SIH_KDV / SIH mass x 4.34 kg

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
    velocity_filter_hz: 1.0
    attitude_lead_s: 0.15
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
