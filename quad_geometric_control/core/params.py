"""Parameters: one schema for YAML files and ROS nodes, validated frozen dataclasses.

A scenario file is a ROS 2 parameter file (``--ros-args --params-file``):

    /**:                      # shared by every node: vehicle, step, sim time
      ros__parameters:
        vehicle: {mass: 4.34, inertia_diag: [...], ...}
        h: 0.01
    guidance:          {ros__parameters: {trajectory: {type: helix, ...}}}
    position_control:  {ros__parameters: {P_diag: [...], ...}}
    attitude_control:  {ros__parameters: {K: [...], ...}}
    simulator:         {ros__parameters: {initial: {...}, duration: 5.0, ...}}

Nested keys are the dotted ROS parameter names (``vehicle.mass``). :data:`SCHEMA` lists
every parameter once — name, default, unit, description, whether it is read-only — and
both the offline runner (:func:`load_scenario`) and the nodes (``ros/params.py``)
declare and validate from it, so the two worlds cannot disagree. The MAVLink bridge and
the recorder have groups of their own; :data:`NODE_PARAMETERS` says which groups (or
parts of groups) each node declares.

All values are in the core frame (NED inertial, FRD body, SI); names say so (``_ned``).
"""
from __future__ import annotations

import array
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .frames import WORLD_FRAMES
from .laws.attitude import AttitudeGains
from .laws.mixer import RotorParams
from .laws.position import OMEGA_D_METHODS, S_D_METHODS, PositionGains
from .param_yaml import ParamFileError, read_ros_param_file
from .planning import Geofence
from .plant.vehicle import ACTUATORS
from .so3 import unit_quat_wxyz

__all__ = [
    'ParamSpec', 'SCHEMA', 'NODE_PARAMETERS', 'VehicleParams', 'SimParams', 'Scenario',
    'load_scenario', 'scenario_from_flat', 'flatten', 'read_param_file', 'check_ros_types',
    'ParameterError', 'geofence_from', 'node_specs', 'validate', 'validate_value', 'spec_kind',
]


class ParameterError(ValueError):
    """A parameter is missing, malformed or out of range; the message names it."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter. Its type is its default's (bool, str, int, float, a list of floats,
    a list of strings) unless ``kind`` names it (see :func:`spec_kind`; an empty list
    needs it to be a list of strings). ``read_only``: a physical constant or a value read
    once at start; a node may declare more of its parameters read-only (those it does not
    apply at run time, ``ros/params.py``)."""

    name: str
    default: Any
    description: str
    unit: str = ''
    read_only: bool = False
    min: float | None = None
    max: float | None = None
    choices: tuple | None = None
    length: int | None = None
    kind: str | None = None


def spec_kind(spec: ParamSpec) -> str:
    """'bool', 'str', 'int', 'float', 'floats' or 'strings': the type of ``spec``."""
    if spec.kind is not None:
        return spec.kind
    d = spec.default
    if isinstance(d, bool):
        return 'bool'
    if isinstance(d, str):
        return 'str'
    if isinstance(d, int):
        return 'int'
    if isinstance(d, (list, tuple)):
        return 'strings' if d and isinstance(d[0], str) else 'floats'
    return 'float'


#: Default ``vehicle.motor_time_constant`` (s): PX4 SIH's SIH_T_TAU
#: (src/modules/simulation/simulator_sih/sih_params.yaml), the PX4 reference plant.
MOTOR_TIME_CONSTANT_S = 0.05

_S = ParamSpec
# Groups: 'shared' lives under /** (every node reads it); the others under one node each.
SCHEMA: dict[str, tuple[ParamSpec, ...]] = {
    'shared': (
        _S('vehicle.mass', 4.34, 'vehicle mass m', 'kg', True, 1e-6),
        _S('vehicle.inertia_diag', [0.0820, 0.0845, 0.1377],
           'diagonal of J (paper prints 0.820, a typo for 0.0820: NOTES item 1)', 'kg m^2',
           True, 1e-9, length=3),
        _S('vehicle.gravity', 9.81, 'gravitational acceleration g', 'm/s^2', True, 0.0),
        _S('vehicle.k_f', 2.5e-5, 'rotor thrust coefficient k_f (f_i = k_f w_i^2)',
           'N s^2/rad^2', True, 1e-12),
        _S('vehicle.c_tauf', 8.004e-4, 'torque-to-thrust ratio k_tau/k_f (Lee et al.)', 'm',
           True, 1e-12),
        _S('vehicle.arm_length', 0.315, 'rotor arm length D (eq. 44)', 'm', True, 1e-6),
        _S('vehicle.rotor_speed_min', 100.0, 'lowest rotor speed (idle)', 'rad/s', True, 0.0),
        _S('vehicle.rotor_speed_max', 1000.0, 'highest rotor speed', 'rad/s', True, 1e-6),
        _S('vehicle.actuators', 'rotors', 'plant actuators: ideal (the wrench (f, tau) drives '
           'the body exactly, eqs. 41-45; the mixer still runs and its infeasible commands are '
           'counted) or rotors (the mixer\'s rotor speeds through speed limits and motor lag, '
           'u = K <w^2>, eq. 44)', '', True, choices=ACTUATORS),
        _S('vehicle.motor_time_constant', MOTOR_TIME_CONSTANT_S, 'first-order rotor-speed lag '
           'tau_m of the simulated rotors (0 = instantaneous; ignored with ideal actuators). '
           'Default: PX4 SIH\'s SIH_T_TAU (0.05 s); published values run from 5 ms (rotorpy '
           'hummingbird, 0.5 kg) over 12.5/25 ms up/down (RotorS firefly, 1.5 kg) to 50 ms, '
           'and grow with rotor size', 's', True, 0.0, 1.0),
        _S('vehicle.rotor_accel_max', 0.0, 'rotor-speed rate limit |dw/dt| of the simulated '
           'rotors (0 = none)', 'rad/s^2', True, 0.0),
        _S('vehicle.linear_drag', 0.0, 'linear aerodynamic drag D: the air exerts -D v on the '
           'vehicle (not in the paper, eqs. 41-43 have none; PX4 SIH: SIH_KDV = 1 N s/m on '
           '1 kg). The simulated plants apply it and position_control feeds it forward '
           '(drag_feedforward)', 'N s/m', True, 0.0),
        _S('h', 0.01, 'control and integration step h', 's', True, 1e-6, 1.0),
        _S('input_timeout_s', 0.25, 'a stage whose second input (reference, attitude_target) '
           'is this much older than the odometry (plant time), or missing this long (wall), '
           'logs it and holds a safe state (core/failsafe.py); > 2 h', 's', True, 1e-3),
        _S('world_frame', WORLD_FRAMES[0], 'frame_id of odometry and of everything the nodes '
           'publish or accept in the world frame (reference, attitude_target, waypoints, '
           'planned_path, markers, TF parent): map or odom (REP-105); all ENU',
           read_only=True, choices=WORLD_FRAMES),
        _S('publish_tf', True, 'the simulator and the MAVLink bridge broadcast world_frame -> '
           'base_link on /tf with each odometry (needs tf2_msgs; without it one log line '
           'says TF is off)', read_only=True),
    ),
    'guidance': (
        _S('trajectory.type', 'helix', 'helix | circle | lemniscate | hover | waypoints',
           choices=('helix', 'circle', 'lemniscate', 'hover', 'waypoints')),
        _S('trajectory.radius_x', 0.4, 'helix x amplitude (paper 0.4)', 'm'),
        _S('trajectory.radius_y', 0.6, 'helix y amplitude (paper 0.6)', 'm'),
        _S('trajectory.omega', math.pi, 'helix/circle angular rate (paper pi)', 'rad/s'),
        _S('trajectory.climb_rate', 0.4, 'helix rate along +z NED (paper 0.4, i.e. down)', 'm/s'),
        _S('trajectory.center_ned', [0.0, 0.0, 0.0], 'circle/lemniscate/hover centre', 'm',
           length=3),
        _S('trajectory.radius', 1.0, 'circle radius / lemniscate size', 'm', min=0.0),
        _S('trajectory.offset_ned', [0.0, 0.0, 0.0], "the scenario's plan (any type) moved by "
           "this: a fleet vehicle's copy (qgc-bringup --vehicles); waypoints received on the "
           'topic are not moved (they are absolute, in the world frame)', 'm', length=3),
        _S('trajectory.points_ned', [0.0] * 0, 'waypoints flattened [x1,y1,z1,x2,...] NED',
           'm'),
        _S('trajectory.times', [0.0] * 0, 'waypoint times (empty: allocate from limits)', 's'),
        _S('trajectory.yaws', [0.0] * 0, 'waypoint headings NED (empty: none)', 'rad'),
        _S('trajectory.order', 'snap', 'minimum snap or jerk', choices=('snap', 'jerk')),
        _S('trajectory.start', 'zero', "analytic plans: time origin at t = 0 of the graph's "
           "clock ('zero': simulation), at the first odometry ('first_odometry'), or "
           "'takeoff': hold where the vehicle is, climb to the plan's start once the bridge "
           "reports it active, start the plan's clock when the vehicle is there and join "
           'the plan (core/takeoff.py; a vehicle on the ground, e.g. PX4)',
           choices=('zero', 'first_odometry', 'takeoff')),
        _S('trajectory.duration', 0.0, 'helix/circle/lemniscate: end after this long and '
           'hold the end point (0: endless)', 's', min=0.0),
        _S('takeoff.min_height', 1.0, "trajectory.start takeoff: the plan's lowest point "
           'stays this far above the ground point (else the plan is shifted up)', 'm',
           min=0.0),
        _S('takeoff.horizon_s', 30.0, 'trajectory.start takeoff: how much of an endless plan '
           'is checked for ground clearance', 's', min=1e-3),
        _S('takeoff.join_s', 3.0, "trajectory.start takeoff: the plan's clock speeds up from "
           'rest to full rate over this long (the plan then runs half of it behind)', 's',
           min=1e-3),
        _S('takeoff.climb_speed', 0.0, 'trajectory.start takeoff: speed limit of the climb '
           'to the plan start (0: v_max)', 'm/s', min=0.0),
        _S('takeoff.climb_accel', 0.0, 'trajectory.start takeoff: acceleration limit of the '
           'climb (0: a_max; the join to the plan keeps a_max)', 'm/s^2', min=0.0),
        _S('v_max', 2.0, 'speed limit for time allocation and Path validation', 'm/s', min=1e-6),
        _S('a_max', 3.0, 'acceleration limit for time allocation and validation', 'm/s^2',
           min=1e-6),
        _S('default_yaw', 0.0, 'heading when the plan has none (NED)', 'rad'),
        # Paths from the waypoints topic (core/planning.py, README "Waypoints")
        _S('planning.max_poses', 1000.0, 'most poses a Path may have; more is rejected before '
           'any planning (whole number)', '', min=1.0),
        _S('planning.merge_distance', 0.01, 'consecutive waypoints closer than this are one '
           '(without times merged, with times a hold)', 'm', min=1e-6),
        _S('planning.max_distance', 1000.0, 'sanity bound: no waypoint farther than this from '
           'the origin of map', 'm', min=1.0),
        _S('planning.lead_s', 0.2, 'a new plan takes over at least this long after the latest '
           'odometry stamp (longer when planning is predicted to take longer)', 's', min=0.0),
        _S('planning.timeout_s', 5.0, 'give up planning one Path after this much wall time',
           's', min=0.01),
        _S('geofence.enabled', False, 'hold waypoints and the whole planned path inside the '
           'fence below'),
        _S('geofence.max_horizontal', 100.0, 'fence radius about the origin of map, horizontal',
           'm', min=0.1),
        _S('geofence.altitude_min', 0.0, 'lowest altitude (up positive: -z NED)', 'm'),
        _S('geofence.altitude_max', 120.0, 'highest altitude (up positive)', 'm'),
    ),
    'position_control': (
        _S('P_diag', [38.0, 38.0, 38.0], 'diagonal of P (eq. 17)', 'N/m', min=0.0, length=3),
        _S('L_v_diag', [25.0, 25.0, 25.0], 'diagonal of L_v (eq. 17)', 'N s/m', min=0.0, length=3),
        _S('s_d.method', 'prop1', 's_d choice: prop1 (eq. 22), prop2 (eq. 25), heading '
           '(desired yaw), body (keep the current yaw)',
           choices=S_D_METHODS),
        _S('s_d.mu', 4.0, 'mu of Prop. 1 (> 3; paper leaves it open, NOTES item 8)', '', min=3.0),
        _S('s_d.switch', 0.2, 'switch s_d to its fallback below this |r3d x s_d|', '', min=0.0),
        _S('s_d.return', 0.4, 'return to the primary s_d above this |r3d x s_d|', '', min=0.0),
        _S('omega_d.method', 'analytic', 'Omega_d, dOmega_d: analytic or finite_difference '
           '(eq. 45)', choices=OMEGA_D_METHODS),
        _S('thrust_margin', 1.0, 'fraction of the rotors\' collective thrust range used', '',
           min=0.0, max=1.0),
        _S('drag_feedforward', True, 'add -D v_d to eq. (17) and the drag -D v/m to the model '
           'acceleration of the analytic Omega_d (D = vehicle.linear_drag; our addition, '
           'core/laws/position.py)'),
    ),
    'attitude_control': (
        _S('K', [1.2, 1.1, 1.0], 'diagonal of K, k1 > k2 > k3 >= 1 (Lemma 2; NOTES 8)', '',
           min=1.0, length=3),
        _S('L_Omega_diag', [3.5, 3.5, 3.5], 'diagonal of L_Omega (Theorem 1)', 'N m s/rad',
           min=0.0, length=3),
        _S('k_p', 4.5, 'k_p (Theorem 1)', 'N m', min=0.0),
        _S('kappa', 0.04, 'kappa, a gain (paper 0.04; NOTES item 7)', '1/s', min=0.0),
        _S('p', 4.0 / 3.0, 'p: (1, 2) for Theorem 1, or the paper\'s literal 0.75 (NOTES 6)',
           '', min=0.5, max=2.0),
        _S('eps', 0.0, 'regularisation epsilon of the fractional powers (NOTES item 13)', '',
           min=0.0),
    ),
    'simulator': (
        _S('integrator', 'implicit', 'LGVI rotational update: implicit (Newton) or explicit '
           '(paper F = exp(h Omega^))', choices=('implicit', 'explicit')),
        _S('duration', 5.0, 'simulated time T', 's', min=0.0),
        _S('initial.position_ned', [1.0, 0.0, 0.0], 'b(0)', 'm', length=3),
        _S('initial.velocity_ned', [0.0, 0.0, 0.0], 'v(0)', 'm/s', length=3),
        _S('initial.quat_wxyz', [1.0, 0.0, 0.0, 0.0], 'R(0) as a quaternion, FRD->NED', '',
           length=4),
        _S('initial.omega_frd', [0.0, 0.0, 0.0], 'Omega(0)', 'rad/s', length=3),
        _S('mode', 'lockstep', 'lockstep (wait for each rotor command) or free_running '
           '(step on the wall clock, hold the last command)',
           choices=('lockstep', 'free_running')),
        _S('step_period_s', 0.0, 'free_running: wall time between two steps (0: h, real '
           'time; more runs the plant slower than real time, e.g. on a loaded machine)', 's',
           min=0.0),
        _S('retry_s', 0.2, 'lockstep: re-publish odom of the waiting step after this wall time',
           's', min=1e-3),
        _S('warn_after_s', 5.0, 'lockstep: warn when a rotor command is this late (wall)', 's',
           min=0.0),
        _S('exit_at_end', True, 'exit after the last step of duration (0 = run forever)'),
        _S('linger_s', 1.0, 'stay up this long after the last step before exiting, so reliable '
           'subscribers (recorder, tools) receive the final messages', 's', min=0.0),
        _S('stats_file', '', 'write run statistics (speed, latency) as JSON here on exit'),
        _S('divergence.max_distance', 1000.0, 'end the run (exit status 3) when the vehicle '
           'is farther than this from the origin of the world frame', 'm', True, 1e-3),
        _S('divergence.max_speed', 100.0, 'end the run (exit status 3) when the vehicle is '
           'faster than this', 'm/s', True, 1e-3),
        _S('divergence.max_rate', 50.0, 'end the run (exit status 3) when the vehicle turns '
           'faster than this: h |Omega| = 0.5 rad per step at h = 0.01 s, beyond which a step '
           "no longer resolves the rotation (the implicit LGVI's Newton solve fails near "
           '1 rad per step)', 'rad/s', True, 1e-3),
        _S('fleet.namespaces', [], 'fly several vehicles, one per namespace (e.g. '
           '["uav1", "uav2"]): odom and the command topic of each in its namespace, one /clock '
           'for all; empty: one vehicle on the node\'s own topics', read_only=True,
           kind='strings'),
        _S('fleet.initial_positions_ned', [], 'b(0) of each fleet vehicle, three numbers per '
           'vehicle in fleet.namespaces order (empty: each at initial.position_ned)', 'm',
           read_only=True, kind='floats'),
        _S('start_gate', '', 'do not leave t_0 before these subscriptions exist, e.g. '
           '"odom:4,reference:2" (topic:count, relative names); empty: no gate'),
        _S('start_settle_s', 0.0, 'after the gate opens, wait this long (wall) for the rest '
           'of the graph to discover itself', 's', min=0.0),
        # Robustness (core/plant/disturbances.py): the simulated world vs the controllers' model
        # (vehicle.*). All off by default.
        _S('disturbance.seed', 0.0, 'seed of the gust and odometry-noise generators (whole '
           'number)', '', min=0.0),
        _S('disturbance.wind_force_ned', [0.0, 0.0, 0.0], 'constant wind force on the body '
           '(a force, no aerodynamic model)', 'N', length=3),
        _S('disturbance.gust_std_ned', [0.0, 0.0, 0.0], 'gust force standard deviation per '
           'axis (seeded sum of sines, Dryden-like spectrum)', 'N', min=0.0, length=3),
        _S('disturbance.gust_corner_hz', 0.5, 'corner frequency f_c of the gust spectrum '
           '1/(1 + (f/f_c)^2)', 'Hz', min=1e-3, max=100.0),
        _S('disturbance.torque_frd', [0.0, 0.0, 0.0], 'constant disturbance torque', 'N m',
           length=3),
        _S('disturbance.torque_gust_std_frd', [0.0, 0.0, 0.0], 'gust torque standard '
           'deviation per axis (same spectrum)', 'N m', min=0.0, length=3),
        _S('model_error.mass_scale', 1.0, 'simulated mass / vehicle.mass (the controllers '
           'keep vehicle.mass)', '', min=0.5, max=2.0),
        _S('model_error.inertia_scale', [1.0, 1.0, 1.0], 'simulated inertia diagonal / '
           'vehicle.inertia_diag', '', min=0.5, max=2.0, length=3),
        _S('model_error.rotor_speed_max', 0.0, 'rotor speed the simulated rotors cannot '
           'exceed, unknown to the mixer (0 = vehicle.rotor_speed_max)', 'rad/s', min=0.0),
        _S('odom_noise.position_std', 0.0, 'odometry position noise (white, per axis)', 'm',
           min=0.0),
        _S('odom_noise.velocity_std', 0.0, 'odometry velocity noise (white, per axis)', 'm/s',
           min=0.0),
        _S('odom_noise.attitude_std', 0.0, 'odometry attitude noise (body rotation vector, '
           'per axis)', 'rad', min=0.0),
        _S('odom_noise.rate_std', 0.0, 'odometry body-rate noise (white, per axis)', 'rad/s',
           min=0.0),
        _S('odom_noise.delay_steps', 0.0, 'odometry delay in whole control steps (odom at '
           't_k carries the state of t_(k-d))', 'steps', min=0.0, max=1000.0),
        _S('odom_noise.position_bias_ned', [0.0, 0.0, 0.0], 'constant odometry position '
           'error (an estimator offset)', 'm', length=3),
        _S('odom_noise.velocity_bias_ned', [0.0, 0.0, 0.0], 'constant odometry velocity '
           'error (an estimator whose velocity disagrees with its position)', 'm/s', length=3),
    ),
    # ROS-side nodes, not part of a closed-loop scenario (read once at start).
    'mavlink_bridge': (
        _S('url', 'udpin:127.0.0.1:14540', 'mavutil connection string of the vehicle link',
           read_only=True),
        _S('mode', 'attitude', "setpoint kind: attitude (R_d + thrust), body_rates "
           '(kinematic stage of eq. 32 + thrust) or position (the comparison, not our law: '
           "guidance's reference to PX4's own position controller)", read_only=True,
           choices=('attitude', 'body_rates', 'position')),
        _S('setpoint_rate_hz', 50.0, 'SET_ATTITUDE_TARGET stream rate', 'Hz', True, 0.1, 1000.0),
        _S('thrust_model', 'hover', 'linear (thrust_max_N) or hover (hover_thrust)',
           read_only=True, choices=('linear', 'hover')),
        _S('thrust_max_N', 85.0, 'linear thrust model: force at normalised thrust 1', 'N',
           True, 1e-6),
        _S('hover_thrust', 0.5, 'hover thrust model: normalised thrust at hover, in (0, 1)',
           '', True, 1e-3, 0.999),
        _S('gcs_heartbeat', True, 'also send a MAV_TYPE_GCS HEARTBEAT: PX4 sends STATUSTEXT '
           '(why it refused to arm, failsafes) only to a link with a GCS, and counts this link '
           'for its data-link-loss failsafe (NAV_DLL_ACT)', read_only=True),
        _S('signing_key_file', '', 'file with the 32-byte MAVLink 2 signing key (empty: off)',
           read_only=True),
        _S('autostart', True, 'run the start sequence (pre-stream, OFFBOARD, arm)',
           read_only=True),
        _S('send_on_update', True, 'send each new attitude_target at once (the stream timer '
           're-sends the last one after 1.25 periods without a send: at least 0.8 x '
           'setpoint_rate_hz)', read_only=True),
        _S('duration', 0.0, 'stop after this long ACTIVE in OFFBOARD and exit (0: run until '
           'shut down)', 's', True, 0.0),
        _S('end_action', 'hold', "after duration: hold (AUTO.LOITER), land or none (stop "
           'streaming only: PX4 fails safe after COM_OF_LOSS_T)', read_only=True,
           choices=('hold', 'land', 'none')),
        _S('stats_file', '', 'JSON written at exit: setpoints, rate, telemetry-to-setpoint '
           'latency (empty: none)', read_only=True),
        _S('start_timeout_s', 60.0, 'with duration > 0: end the run (status 3) if not ACTIVE '
           'in OFFBOARD this long after the link opened (0: wait forever)', 's', True, 0.0),
        _S('thrust_curve', 'linear', "the airframe's thrust curve c(u): linear, quadratic "
           '(PX4 THR_MDL_FAC = thrust_curve_k) or rotor_speed (omega linear in u, thrust ~ '
           'omega^2)', read_only=True, choices=('linear', 'quadratic', 'rotor_speed')),
        _S('thrust_curve_k', 0.0, 'quadratic curve: c(u) = (1 - k) u + k u^2', '', True, 0.0,
           1.0),
        _S('thrust_curve_omega', [0.0, 1.0], 'rotor_speed curve: rotor speed at u = 0 and '
           'u = 1', 'rad/s', True, 0.0, length=2),
        _S('hover_thrust_from_vehicle', False, "thrust_model hover: start from the vehicle's "
           'MPC_THR_HOVER (PARAM_REQUEST_READ) instead of hover_thrust', read_only=True),
        _S('hover_thrust_estimate', False, 'thrust_model hover: estimate the hover thrust '
           'online from the vertical dynamics (as PX4 mc_hover_thrust_estimator)',
           read_only=True),
        _S('wait_for_health', True, "start only when the vehicle's pre-arm checks pass, its "
           'estimator reports a position solution and the estimate sits still (settle_s)',
           read_only=True),
        _S('settle_s', 3.0, 'wait_for_health: the estimate must be still this long while the '
           'vehicle sits still', 's', True, 0.0),
        _S('odom_clock', 'wall', "odom stamps: vehicle (the vehicle's telemetry time placed "
           "at the local epoch: plans run on the vehicle's clock) or wall (receipt time)",
           read_only=True, choices=('vehicle', 'wall')),
        _S('velocity_filter_hz', 0.0, "odom's velocity made consistent with the estimator's "
           'position below this corner (core/velocity_filter.py: removes the slow disagreement '
           'of an EKF velocity with its position derivative, which eq. (17) turns into an '
           'offset -P^-1 L_v dv); 0 = the estimator\'s velocity as is', 'Hz', True, 0.0, 1.5),
        _S('attitude_lead_s', 0.0, 'attitude mode: send R_d carried this far ahead along the '
           "target's Omega_d, dOmega_d: compensates the autopilot's attitude-loop lag (PX4 "
           'SIH: ~0.15 s); 0 = the target as computed', 's', True, 0.0, 0.5),
        _S('velocity_filter_max_accel', 8.0, 'velocity_filter_hz: learn only while the '
           "estimate's acceleration (low-passed 0.2 s) is below this", 'm/s^2', True, 1e-3),
    ),
    'recorder': (
        _S('topics', [], 'topics to record; relative names resolve in the node namespace '
           '(empty: every topic of the graph)', read_only=True, kind='strings'),
        _S('output_dir', '', 'bag directory to create (must not exist)', read_only=True),
        _S('storage', 'mcap', 'storage plugin', read_only=True, choices=('mcap', 'sqlite3')),
        _S('flush_period_s', 0.2, 'flush to disk every (wall); the loss bound on SIGKILL', 's',
           True, 1e-3),
        _S('fsync', False, 'fsync at every flush (survive power loss too)', read_only=True),
        _S('queue_depth', 1000, 'history depth of each recording subscription', '', True, 1,
           1_000_000),
        _S('discovery_period_s', 0.5, 'look for publishers of not-yet-typed topics every '
           '(wall)', 's', True, 1e-3),
        _S('min_free_mb', 16.0, 'refuse to start with less free disk space', 'MB', True, 0.0),
        _S('scenario_file', '', "a parameter file recorded into the bag as its first message, "
           "on 'scenario' (std_msgs/String, the file's text): qgc-analyze then needs no "
           '--scenario (empty: none)', read_only=True),
    ),
}

# The groups of a closed-loop scenario (scenario_from_flat); their names are unique.
SCENARIO_GROUPS = ('shared', 'guidance', 'position_control', 'attitude_control', 'simulator')

# The parameters each ROS node declares: whole groups, or (group, names) for part of one
# (the bridge's body-rate mode runs the kinematic stage of the attitude law: K, kappa, p).
NODE_PARAMETERS: dict[str, tuple] = {
    'guidance': ('shared', 'guidance'),
    'position_control': ('shared', 'position_control'),
    'attitude_control': ('shared', 'attitude_control'),
    'mixer': ('shared',),
    'simulator': ('shared', 'simulator'),
    'mavlink_bridge': ('shared', 'mavlink_bridge', ('attitude_control', ('K', 'kappa', 'p'))),
    'recorder': ('recorder',),
}


def node_specs(node: str) -> dict[str, tuple[str, ParamSpec]]:
    """name → (home group, spec) of every parameter ``node`` declares, in order."""
    out: dict[str, tuple[str, ParamSpec]] = {}
    for entry in NODE_PARAMETERS[node]:
        group, names = (entry, None) if isinstance(entry, str) else entry
        for s in SCHEMA[group]:
            if names is None or s.name in names:
                out[s.name] = (group, s)
    return out


def _spec_index() -> dict[str, tuple[str, ParamSpec]]:
    out = {}
    for group in SCENARIO_GROUPS:
        for s in SCHEMA[group]:
            assert s.name not in out, f'{s.name} is declared twice'
            out[s.name] = (group, s)
    return out


_INDEX = _spec_index()


def flatten(d: dict, prefix: str = '') -> dict[str, Any]:
    """{'a': {'b': 1}} → {'a.b': 1}, as ROS 2 turns nested YAML into parameter names."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f'{prefix}{k}'
        if isinstance(v, dict):
            out.update(flatten(v, key + '.'))
        else:
            out[key] = v
    return out


def read_param_file(path) -> dict[str, dict[str, Any]]:
    """Read a ROS 2 parameter file into {group: {dotted name: value}}, typed as rcl types
    it (``core/param_yaml.py``: ``1.0e6`` is a double, ``4`` an integer, arrays
    homogeneous).

    Groups are '/**' (stored as 'shared') and node names (the last part of a node path:
    ``/**/guidance`` and ``uav1/guidance`` are 'guidance'). Raises ParameterError with the
    file name for malformed files and for what rcl rejects.
    """
    try:
        nodes = read_ros_param_file(path)
    except ParamFileError as exc:
        raise ParameterError(str(exc)) from exc
    out: dict[str, dict[str, Any]] = {}
    for node, params in nodes.items():
        group = 'shared' if node in ('/**', '**') else node.rstrip('/').split('/')[-1]
        out.setdefault(group, {}).update(params)
    return out


def check_ros_types(raw: dict[str, dict[str, Any]], where: str = '') -> None:
    """Refuse what a node would refuse when it declares the schema's parameters: rcl
    reads ``4`` as an INTEGER and ``[1, 2]`` as an INTEGER_ARRAY, and rclpy will not set
    a DOUBLE (DOUBLE_ARRAY) parameter from them (InvalidParameterTypeException). So a
    file that flies offline also starts the nodes."""
    pre = f'{where}: ' if where else ''
    for group, values in raw.items():
        specs = (node_specs(group) if group in NODE_PARAMETERS and group not in SCENARIO_GROUPS
                 else _INDEX)
        for name, value in values.items():
            if name not in specs:
                continue                      # validated_groups names unknown ones
            spec = specs[name][1]
            if spec.choices or spec_kind(spec) not in ('float', 'floats'):
                continue
            ints = (value if isinstance(value, list) else [value])
            if any(isinstance(x, int) and not isinstance(x, bool) for x in ints):
                shown = ([float(x) for x in value] if isinstance(value, list)
                         else float(value))
                kind = 'a DOUBLE_ARRAY' if spec_kind(spec) == 'floats' else 'a DOUBLE'
                raise ParameterError(
                    f'{pre}{name}: {value!r} is an integer to ROS (rcl types a number '
                    f'without a decimal point as INTEGER) and the node declares {name} as '
                    f'{kind}, so it would refuse the file; write {shown!r}')


def validate_value(name: str, value: Any, node: str | None = None) -> Any:
    """Check one parameter against its spec (of ``node``'s parameters, or of the
    scenario's); return it normalised (floats, lists of floats). ParameterError names it."""
    specs = node_specs(node) if node is not None else _INDEX
    if name not in specs:
        raise ParameterError(f'unknown parameter {name!r}')
    return validate(specs[name][1], value)


def validate(spec: ParamSpec, value: Any) -> Any:
    """Check ``value`` against ``spec``; return it normalised. Any sequence (a list, a
    tuple, the ``array.array`` rclpy hands over) is accepted where a list is expected."""
    name, kind = spec.name, spec_kind(spec)
    if spec.choices is not None:
        if value not in spec.choices:
            raise ParameterError(f'{name}: must be one of {list(spec.choices)}, got {value!r}')
        return value
    if kind == 'bool':
        if not isinstance(value, bool):
            raise ParameterError(f'{name}: must be true or false, got {value!r}')
        return value
    if kind == 'str':
        if not isinstance(value, str):
            raise ParameterError(f'{name}: must be a string, got {value!r}')
        return value
    if kind in ('floats', 'strings'):
        if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, array.array)):
            raise ParameterError(f'{name}: must be a list of '
                                 f'{"numbers" if kind == "floats" else "strings"}, got {value!r}')
        vals = []
        for i, x in enumerate(value):
            if kind == 'strings':
                if not isinstance(x, str):
                    raise ParameterError(f'{name}[{i}]: must be a string, got {x!r}')
                vals.append(x)
                continue
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ParameterError(f'{name}[{i}]: must be a number, got {x!r}')
            vals.append(_check_number(f'{name}[{i}]', float(x), spec))
        if spec.length is not None and len(vals) != spec.length:
            raise ParameterError(f'{name}: must have {spec.length} elements, got {len(vals)}')
        return vals
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f'{name}: must be a number, got {value!r}')
    if kind == 'int':
        if not math.isfinite(value) or value != int(value):
            raise ParameterError(f'{name}: must be a whole number, got {value!r}')
        return int(_check_number(name, float(value), spec))
    return _check_number(name, float(value), spec)


def _check_number(name: str, x: float, spec: ParamSpec) -> float:
    if not math.isfinite(x):
        raise ParameterError(f'{name}: must be finite, got {x}')
    if spec.min is not None and x < spec.min:
        raise ParameterError(f'{name}: must be >= {spec.min}, got {x}')
    if spec.max is not None and x > spec.max:
        raise ParameterError(f'{name}: must be <= {spec.max}, got {x}')
    return x


@dataclass(frozen=True)
class VehicleParams:
    """Mass m (kg), inertia J (3,3) kg·m² FRD, gravity g (m/s²), rotors; the plant's
    actuators ('ideal' | 'rotors'), motor time constant τ_m (s), rotor-speed rate limit
    (rad/s², 0 = none) and linear drag D (N·s/m, force −D v) — core/plant/vehicle.py."""

    mass: float = 4.34
    J: np.ndarray = field(default_factory=lambda: np.diag([0.0820, 0.0845, 0.1377]))
    g: float = 9.81
    rotor: RotorParams = RotorParams()
    actuators: str = 'rotors'
    motor_time_constant: float = MOTOR_TIME_CONSTANT_S
    rotor_accel_max: float = 0.0
    linear_drag: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.mass) and self.mass > 0.0):
            raise ParameterError(f'vehicle.mass: must be positive and finite, got {self.mass}')
        J = np.asarray(self.J, dtype=float)
        if J.shape != (3, 3) or not np.all(np.isfinite(J)):
            raise ParameterError('vehicle.inertia: must be a finite 3x3 matrix')
        if not np.allclose(J, J.T) or np.linalg.eigvalsh(J).min() <= 0.0:
            raise ParameterError(f'vehicle.inertia: must be symmetric positive definite, got '
                                 f'{J.tolist()}')
        if self.rotor.omega_max <= self.rotor.omega_min:
            raise ParameterError('vehicle.rotor_speed_max: must exceed vehicle.rotor_speed_min')


_NAME_TOKEN = re.compile(r'[A-Za-z_][A-Za-z0-9_]*')


def fleet_starts(sm: dict) -> list[tuple[str, np.ndarray]]:
    """The simulator group's vehicles: [(namespace, b(0))], namespaces absolute
    (``/uav1``); ``[('', initial.position_ned)]`` for the one vehicle of an empty
    ``fleet.namespaces``. ParameterError for a bad or repeated name or a position list
    that is not three numbers per vehicle."""
    names = list(sm['fleet.namespaces'])
    b0 = np.asarray(sm['initial.position_ned'], dtype=float)
    if not names:
        if len(sm['fleet.initial_positions_ned']):
            raise ParameterError('fleet.initial_positions_ned: given without fleet.namespaces')
        return [('', b0)]
    out = []
    for name in names:
        tokens = str(name).strip('/').split('/')
        if not all(_NAME_TOKEN.fullmatch(t) for t in tokens):
            raise ParameterError(f'fleet.namespaces: {name!r} is not a ROS namespace '
                                 '(letters, digits, _ and /, not starting with a digit)')
        out.append('/' + '/'.join(tokens))
    if len(set(out)) != len(out):
        raise ParameterError(f'fleet.namespaces: a namespace appears twice in {names}')
    pos = np.asarray(sm['fleet.initial_positions_ned'], dtype=float)
    if pos.size == 0:
        return [(n, b0.copy()) for n in out]
    if pos.size != 3 * len(out):
        raise ParameterError(f'fleet.initial_positions_ned: expected 3 numbers per vehicle '
                             f'({3 * len(out)} for {len(out)}), got {pos.size}')
    return [(n, p) for n, p in zip(out, pos.reshape(-1, 3))]


@dataclass(frozen=True)
class SimParams:
    """Step h (s), duration T (s), LGVI method, initial state (core frame)."""

    h: float = 0.01
    T: float = 5.0
    integrator: str = 'implicit'
    b0: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    v0: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat0_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    Omega0: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def steps(self) -> int:
        return int(round(self.T / self.h))


@dataclass(frozen=True)
class Scenario:
    """Everything a closed-loop run needs; built by :func:`load_scenario`."""

    name: str
    vehicle: VehicleParams
    position: PositionGains
    attitude: AttitudeGains
    sim: SimParams
    trajectory: dict
    guidance: dict
    flat: dict  # the validated flat parameters, by group


def _pd_diag(name: str, diag) -> np.ndarray:
    d = np.asarray(diag, dtype=float)
    if np.any(d <= 0.0):
        raise ParameterError(f'{name}: gain must be positive definite (all > 0), got {d.tolist()}')
    return np.diag(d)


def validated_groups(raw: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Defaults from SCHEMA overlaid with ``raw`` ({group: {name: value}}), validated.

    Shared parameters may appear in any block (ROS merges them); a parameter in the
    wrong block, or one the schema does not know, is an error naming it. The blocks of
    the bridge and the recorder are checked against what those nodes declare
    (:data:`NODE_PARAMETERS`) and kept in their own group.
    """
    out = {g: {s.name: s.default for s in specs} for g, specs in SCHEMA.items()}
    for group, values in raw.items():
        own = None if group in SCENARIO_GROUPS or group not in NODE_PARAMETERS \
            else node_specs(group)
        for name, value in values.items():
            if name == 'use_sim_time':
                continue
            if own is not None:
                if name not in own:
                    raise ParameterError(f'{group}: unknown parameter {name!r}')
                home, spec = own[name]
                out['shared' if home == 'shared' else group][name] = validate(spec, value)
                continue
            if name not in _INDEX:
                raise ParameterError(f'{group}: unknown parameter {name!r}')
            home, _ = _INDEX[name]
            if home not in ('shared', group) and group != 'shared':
                raise ParameterError(f'{name}: belongs to node {home!r}, found under {group!r}')
            out[home][name] = validate_value(name, value)
    return out


def scenario_from_flat(groups: dict[str, dict[str, Any]], name: str = 'scenario') -> Scenario:
    """Build the dataclasses from validated flat groups (see :func:`validated_groups`)."""
    sh, pc, ac, sm, gd = (groups['shared'], groups['position_control'],
                          groups['attitude_control'], groups['simulator'], groups['guidance'])
    rotor = RotorParams(k_f=sh['vehicle.k_f'], c_tauf=sh['vehicle.c_tauf'],
                        D=sh['vehicle.arm_length'], omega_min=sh['vehicle.rotor_speed_min'],
                        omega_max=sh['vehicle.rotor_speed_max'])
    J = np.diag(sh['vehicle.inertia_diag'])
    if np.any(np.diag(J) <= 0.0):
        raise ParameterError('vehicle.inertia_diag: must be positive')
    vehicle = VehicleParams(mass=sh['vehicle.mass'], J=J, g=sh['vehicle.gravity'], rotor=rotor,
                            actuators=sh['vehicle.actuators'],
                            motor_time_constant=sh['vehicle.motor_time_constant'],
                            rotor_accel_max=sh['vehicle.rotor_accel_max'],
                            linear_drag=sh['vehicle.linear_drag'])
    rsm = sm['model_error.rotor_speed_max']
    if rsm > 0.0 and vehicle.actuators == 'ideal':
        raise ParameterError('model_error.rotor_speed_max: limits the simulated rotors, which '
                             'vehicle.actuators: ideal does not model (use rotors)')
    if 0.0 < rsm <= rotor.omega_min:
        raise ParameterError(f'model_error.rotor_speed_max: must exceed vehicle.rotor_speed_min '
                             f'({rotor.omega_min} rad/s), got {rsm}')
    if sh['input_timeout_s'] <= 2.0 * sh['h']:
        raise ParameterError(f"input_timeout_s: must exceed 2 h = {2.0 * sh['h']:g} s (a stage "
                             f"waits up to one step for its input), got {sh['input_timeout_s']}")
    margin = pc['thrust_margin']
    f_lo, f_hi = rotor.thrust_min, rotor.thrust_max
    position = PositionGains(
        P=_pd_diag('P_diag', pc['P_diag']), L_v=_pd_diag('L_v_diag', pc['L_v_diag']),
        f_min=f_lo, f_max=f_lo + margin * (f_hi - f_lo),
        s_d_method=pc['s_d.method'], mu=pc['s_d.mu'], s_d_switch=pc['s_d.switch'],
        s_d_return=pc['s_d.return'], omega_d_method=pc['omega_d.method'],
        default_yaw=gd['default_yaw'],
        drag=vehicle.linear_drag if pc['drag_feedforward'] else 0.0)
    if position.s_d_return <= position.s_d_switch:
        raise ParameterError('s_d.return: must exceed s_d.switch (hysteresis)')
    K = tuple(ac['K'])
    if not (K[0] > K[1] > K[2] >= 1.0):
        raise ParameterError(f'K: must satisfy k1 > k2 > k3 >= 1 (Lemma 2), got {list(K)}')
    attitude = AttitudeGains(K=K, L_Omega=_pd_diag('L_Omega_diag', ac['L_Omega_diag']),
                             k_p=ac['k_p'], kappa=ac['kappa'], p=ac['p'], eps=ac['eps'])
    if attitude.kappa <= 0.0 or attitude.k_p <= 0.0:
        raise ParameterError('kappa, k_p: must be positive')
    for key in ('disturbance.seed', 'odom_noise.delay_steps'):
        if float(sm[key]) != int(sm[key]):
            raise ParameterError(f'{key}: must be a whole number, got {sm[key]}')
    try:
        q0 = np.array(unit_quat_wxyz(*sm['initial.quat_wxyz'], name='initial.quat_wxyz'))
    except ValueError as exc:
        raise ParameterError(str(exc)) from None
    sim = SimParams(h=sh['h'], T=sm['duration'], integrator=sm['integrator'],
                    b0=np.asarray(sm['initial.position_ned']),
                    v0=np.asarray(sm['initial.velocity_ned']),
                    quat0_wxyz=q0 / np.linalg.norm(q0),
                    Omega0=np.asarray(sm['initial.omega_frd']))
    fleet_starts(sm)   # validated here, used by the simulator
    if float(gd['planning.max_poses']) != int(gd['planning.max_poses']):
        raise ParameterError(f"planning.max_poses: must be a whole number, got "
                             f"{gd['planning.max_poses']}")
    if not gd['geofence.altitude_min'] < gd['geofence.altitude_max']:
        raise ParameterError('geofence.altitude_min: must be below geofence.altitude_max, got '
                             f"{gd['geofence.altitude_min']} and {gd['geofence.altitude_max']}")
    traj = trajectory_config(gd)
    return Scenario(name=name, vehicle=vehicle, position=position, attitude=attitude, sim=sim,
                    trajectory=traj, guidance=dict(gd), flat=groups)


def trajectory_config(gd: dict[str, Any]) -> dict:
    """Guidance parameters → the dict that ``trajectory.trajectory_from_config`` takes
    (with 'offset' when ``trajectory.offset_ned`` is not zero)."""
    cfg = _trajectory_config(gd)
    offset = [float(x) for x in gd.get('trajectory.offset_ned', (0.0, 0.0, 0.0))]
    if any(offset):
        cfg['offset'] = offset
    return cfg


def _trajectory_config(gd: dict[str, Any]) -> dict:
    typ = gd['trajectory.type']
    end = {'t_end': gd['trajectory.duration']} if gd.get('trajectory.duration', 0.0) > 0 else {}
    if typ == 'helix':
        return {'type': 'helix', 'radius_x': gd['trajectory.radius_x'],
                'radius_y': gd['trajectory.radius_y'], 'omega': gd['trajectory.omega'],
                'climb_rate': gd['trajectory.climb_rate'], **end}
    if typ == 'circle':
        return {'type': 'circle', 'center': gd['trajectory.center_ned'],
                'radius': gd['trajectory.radius'], 'omega': gd['trajectory.omega'], **end}
    if typ == 'lemniscate':
        return {'type': 'lemniscate', 'center': gd['trajectory.center_ned'],
                'a': gd['trajectory.radius'], 'omega': gd['trajectory.omega'], **end}
    if typ == 'hover':
        return {'type': 'hover', 'point': gd['trajectory.center_ned']}
    pts = gd['trajectory.points_ned']
    if len(pts) % 3 != 0 or len(pts) < 6:
        raise ParameterError('trajectory.points_ned: needs at least two waypoints, flattened '
                             f'as [x1, y1, z1, x2, ...]; got {len(pts)} numbers')
    cfg = {'type': 'waypoints', 'points': np.reshape(pts, (-1, 3)).tolist(),
           'order': gd['trajectory.order']}
    if gd['trajectory.times']:
        cfg['times'] = list(gd['trajectory.times'])
    else:
        cfg.update(v_max=gd['v_max'], a_max=gd['a_max'])
    if gd['trajectory.yaws']:
        cfg['yaws'] = list(gd['trajectory.yaws'])
    return cfg


def load_scenario(path) -> Scenario:
    """Read and validate a scenario (ROS 2 parameter file). Errors name the field."""
    raw = read_param_file(path)
    check_ros_types(raw, str(path))
    groups = validated_groups(raw)
    return scenario_from_flat(groups, name=Path(path).stem)


def geofence_from(gd: dict[str, Any]):
    """The guidance parameters' :class:`~.planning.Geofence`, or None when disabled."""
    if not gd['geofence.enabled']:
        return None
    return Geofence(max_horizontal_m=gd['geofence.max_horizontal'],
                    altitude_min_m=gd['geofence.altitude_min'],
                    altitude_max_m=gd['geofence.altitude_max'])

