# Waypoint flight with gains for lagged rotors: config/waypoint_flight.yaml (hover 1 m up,
# waypoints on the `waypoints` topic, heading s_d, analytic Omega_d, implicit LGVI, the same
# vehicle) with a softer attitude law and position loop that fly the rotor model with a
# first-order motor lag up to 50 ms (vehicle.motor_time_constant; PX4 SIH's SIH_T_TAU):
# from starts 1 m off and tilted 30 or 60 deg at rest the position error stays within
# 1.35 x its initial value and Phi < 1 deg after 3 s at tau_m = 0, 20 and 50 ms
# (qgc-robustness --motor-lag; docs/plant.md). waypoint_flight.yaml's stiffer set tracks the
# waypoint course closer with instantaneous rotors (3.15 against 3.65 mm RMS) and is the
# one the studies use.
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
      motor_time_constant: 0.05               # PX4 SIH's SIH_T_TAU (docs/plant.md); the gains also fly 0 and 20 ms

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
    P_diag: [22.46, 22.46, 22.46]             # P >= 30 fails the 50 ms cells
    L_v_diag: [23.67, 23.67, 23.67]
    s_d:
      method: heading
    omega_d:
      method: analytic

/**/attitude_control:
  ros__parameters:
    K: [1.2, 1.1, 1.0]
    L_Omega_diag: [1.566, 1.566, 3.317]       # L_Omega,z 6-13 lets the rotor-limited yaw chatter under lag
    k_p: 3.377                                # k_p > ~5 diverges with 50 ms of lag
    kappa: 0.217                              # a slow heading: Lee et al.'s c_tauf gives ~0.03 N m of yaw
    p: 1.1
    eps: 0.0

# --plant mavlink (qgc-bringup): the bridge to PX4 / the test vehicle. In body_rates mode
# its kinematic stage of the finite-time law has its own K, kappa, p: it drives the
# autopilot's rate loop, not the rotor model, and keeps waypoint_flight.yaml's kappa = 2.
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
