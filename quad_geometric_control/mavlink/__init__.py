"""PX4 offboard control over MAVLink (pymavlink), usable without ROS.

Modules
-------
px4               PX4 facts: custom modes and their packing, COM_OF_LOSS_T, stream rates.
messages          builders of the companion's outgoing messages (COMMAND_LONG, HEARTBEAT, ...).
setpoints         SET_ATTITUDE_TARGET (attitude or body rates + thrust), ThrustModel,
                  ODOMETRY / LOCAL_POSITION_NED + ATTITUDE_QUATERNION → RigidBodyState.
connection        MavlinkLink: non-blocking link (discovery, heartbeat, commands, TIMESYNC,
                  telemetry, signing).
offboard          OffboardController: start-up and supervision state machine.
health            PX4's readiness (SYS_STATUS, ESTIMATOR_STATUS, EXTENDED_SYS_STATE).
thrust_calibration  hover-thrust calibration (MPC_THR_HOVER, online estimate).
timesync, signing helpers.

The PX4-like test vehicle and the in-memory transports for tests are fixtures, not
protocol code: they live in :mod:`quad_geometric_control.sim`.

Submodules are imported explicitly (``from quad_geometric_control.mavlink.connection
import MavlinkLink``); importing this package imports nothing else.
"""
