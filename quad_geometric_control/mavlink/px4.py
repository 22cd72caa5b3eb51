"""PX4 facts the offboard protocol depends on (pure constants and functions, no I/O).

Every number here was read from the PX4-Autopilot sources; the file is named next to
each group so that a reader can check it again.

* Custom flight modes — ``src/modules/commander/px4_custom_mode.h``: main modes
  MANUAL=1 … OFFBOARD=6, STABILIZED=7; AUTO sub-modes READY=1 … LOITER=3, MISSION=4,
  RTL=5, LAND=6. The HEARTBEAT ``custom_mode`` word is the union
  ``{uint16 reserved; uint8 main_mode; uint8 sub_mode}``, i.e.
  ``custom_mode = main_mode << 16 | sub_mode << 24``.
* MAV_CMD_DO_SET_MODE — ``Commander.cpp``: ``base_mode = (uint8_t)param1``,
  ``custom_main_mode = (uint8_t)param2``, ``custom_sub_mode = (uint8_t)param3``. The
  main mode is a small integer in param2, *not* the packed heartbeat word (the packed
  word 0x00060000 casts to 0, matches no mode and is still ACKed ACCEPTED: a silent
  no-op). A refused transition is acked ``MAV_RESULT_TEMPORARILY_REJECTED``; so is a
  refused arm/disarm (MAV_CMD_COMPONENT_ARM_DISARM; param2 = 21196 forces a disarm in
  flight, but an arm over MAVLink still runs the pre-flight checks:
  ``arm(reason, cmd.from_external || !forced)``).
* Offboard loss — ``commander_params.c``: ``COM_OF_LOSS_T`` default 1.0 s;
  ``HealthAndArmingChecks/checks/offboardCheck.cpp``: the offboard signal is available
  while the last ``offboard_control_mode`` (published by the MAVLink receiver for every
  accepted setpoint message) is younger than ``COM_OF_LOSS_T`` — one fresh setpoint is
  enough, there is no minimum streaming time; OFFBOARD can be neither
  entered nor armed in without it (``docs/en/flight_modes/offboard.md``: "mode
  requirements ... to arm in this mode, or to switch to this mode"). On loss the
  failsafe ``commander/failsafe/failsafe.cpp`` applies ``COM_OBL_RC_ACT`` (default 0,
  Position mode; 1 = Altitude, 4 = Land, 5 = Hold, 7 = Disarm).
* Onboard MAVLink stream rates — ``src/modules/mavlink/mavlink_main.cpp``
  (``MAVLINK_MODE_ONBOARD``, the mode of the SITL offboard link on UDP 14580 → 14540):
  TIMESYNC 10 Hz, LOCAL_POSITION_NED 30 Hz, ATTITUDE 100 Hz, ODOMETRY 30 Hz,
  ATTITUDE_QUATERNION 50 Hz, ATTITUDE_TARGET 10 Hz; HEARTBEAT is a constant 1 Hz stream
  (``streams/HEARTBEAT.hpp``). Measured on PX4 SITL (SIH, release/1.14): about 380
  messages/s on that link, one message per datagram; the companion needs ODOMETRY, the
  health reports (SYS_STATUS, ESTIMATOR_STATUS, EXTENDED_SYS_STATE), HEARTBEAT and
  TIMESYNC, so :data:`UNUSED_ONBOARD_STREAMS` are stopped (MAV_CMD_SET_MESSAGE_INTERVAL
  −1): each costs our parser 0.1–0.3 ms of Python per message, in the thread that
  answers the telemetry.
"""
from __future__ import annotations

from dataclasses import dataclass

# --- px4_custom_mode.h -------------------------------------------------------------
MAIN_MODE_MANUAL = 1
MAIN_MODE_ALTCTL = 2
MAIN_MODE_POSCTL = 3
MAIN_MODE_AUTO = 4
MAIN_MODE_ACRO = 5
MAIN_MODE_OFFBOARD = 6
MAIN_MODE_STABILIZED = 7
MAIN_MODE_RATTITUDE = 8

SUB_MODE_AUTO_READY = 1
SUB_MODE_AUTO_TAKEOFF = 2
SUB_MODE_AUTO_LOITER = 3
SUB_MODE_AUTO_MISSION = 4
SUB_MODE_AUTO_RTL = 5
SUB_MODE_AUTO_LAND = 6

_MAIN_NAMES = {
    MAIN_MODE_MANUAL: 'MANUAL', MAIN_MODE_ALTCTL: 'ALTCTL', MAIN_MODE_POSCTL: 'POSCTL',
    MAIN_MODE_AUTO: 'AUTO', MAIN_MODE_ACRO: 'ACRO', MAIN_MODE_OFFBOARD: 'OFFBOARD',
    MAIN_MODE_STABILIZED: 'STABILIZED', MAIN_MODE_RATTITUDE: 'RATTITUDE',
}
_AUTO_SUB_NAMES = {
    SUB_MODE_AUTO_READY: 'READY', SUB_MODE_AUTO_TAKEOFF: 'TAKEOFF',
    SUB_MODE_AUTO_LOITER: 'LOITER', SUB_MODE_AUTO_MISSION: 'MISSION',
    SUB_MODE_AUTO_RTL: 'RTL', SUB_MODE_AUTO_LAND: 'LAND',
}

# --- Commander.cpp -------------------------------------------------------------------
#: MAV_CMD_COMPONENT_ARM_DISARM param2 value that forces the transition (a disarm in
#: flight; an arm over MAVLink still runs the pre-flight checks).
FORCE_ARM_DISARM_MAGIC = 21196.0

# --- commander_params.c ----------------------------------------------------------------
#: COM_OF_LOSS_T default, s.
COM_OF_LOSS_T_DEFAULT = 1.0

# --- mavlink_main.cpp, MAVLINK_MODE_ONBOARD ----------------------------------------
#: Default stream rates of PX4's onboard MAVLink mode, Hz (HEARTBEAT from HEARTBEAT.hpp).
ONBOARD_STREAM_RATES_HZ = {
    'HEARTBEAT': 1.0,
    'TIMESYNC': 10.0,
    'LOCAL_POSITION_NED': 30.0,
    'ATTITUDE': 100.0,
    'ODOMETRY': 30.0,
    'ATTITUDE_QUATERNION': 50.0,
    'ATTITUDE_TARGET': 10.0,
    'HIGHRES_IMU': 50.0,
    'GLOBAL_POSITION_INT': 50.0,
    'SYS_STATUS': 5.0,
    'EXTENDED_SYS_STATE': 5.0,
    'ESTIMATOR_STATUS': 1.0,
}

#: Streams of PX4's onboard mode (rates above 0.4 Hz, as measured on SITL) that an
#: offboard companion flying on ODOMETRY does not read.
UNUSED_ONBOARD_STREAMS = (
    'ATTITUDE', 'HIGHRES_IMU', 'ATTITUDE_QUATERNION', 'GLOBAL_POSITION_INT',
    'LOCAL_POSITION_NED', 'ALTITUDE', 'DISTANCE_SENSOR', 'ATTITUDE_TARGET',
    'POSITION_TARGET_LOCAL_NED', 'SERVO_OUTPUT_RAW', 'VFR_HUD', 'GPS_RAW_INT',
    'UTM_GLOBAL_POSITION', 'OPEN_DRONE_ID_LOCATION', 'OPEN_DRONE_ID_SYSTEM',
    'SCALED_PRESSURE', 'SYSTEM_TIME', 'PING', 'VIBRATION', 'BATTERY_STATUS')


def pack_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` word of a PX4 mode: ``main << 16 | sub << 24``."""
    for name, val in (('main_mode', main_mode), ('sub_mode', sub_mode)):
        if not (isinstance(val, int) and 0 <= val <= 255):
            raise ValueError(f'{name} must be an integer in [0, 255], got {val!r}')
    return (main_mode << 16) | (sub_mode << 24)


def unpack_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a HEARTBEAT ``custom_mode`` word."""
    custom_mode = int(custom_mode)
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


@dataclass(frozen=True)
class FlightMode:
    """A PX4 flight mode: custom main mode and (for AUTO) sub-mode."""

    main: int
    sub: int = 0

    @property
    def name(self) -> str:
        """Human name as QGroundControl shows it, e.g. ``'OFFBOARD'``, ``'AUTO.LOITER'``."""
        main = _MAIN_NAMES.get(self.main, f'MAIN{self.main}')
        if self.main == MAIN_MODE_AUTO:
            return f'{main}.{_AUTO_SUB_NAMES.get(self.sub, f"SUB{self.sub}")}'
        return main

    @property
    def custom_mode(self) -> int:
        """The packed HEARTBEAT word."""
        return pack_custom_mode(self.main, self.sub)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> 'FlightMode':
        main, sub = unpack_custom_mode(custom_mode)
        # PX4 reports sub_mode 0 for every main mode except AUTO (and POSCTL sub-modes);
        # keep what was sent so that equality is exact.
        return cls(main, sub)

    def __str__(self) -> str:
        return self.name


OFFBOARD = FlightMode(MAIN_MODE_OFFBOARD)
HOLD = FlightMode(MAIN_MODE_AUTO, SUB_MODE_AUTO_LOITER)   # "Hold" in QGC = AUTO.LOITER
LAND = FlightMode(MAIN_MODE_AUTO, SUB_MODE_AUTO_LAND)
POSCTL = FlightMode(MAIN_MODE_POSCTL)


# --- HEARTBEAT decoding ---------------------------------------------------------------
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128


@dataclass(frozen=True)
class VehicleHeartbeat:
    """What a PX4 HEARTBEAT says about the vehicle.

    Attributes
    ----------
    system, component : MAVLink ids of the sender.
    vehicle_type : MAV_TYPE (2 = quadrotor).
    autopilot : MAV_AUTOPILOT (12 = PX4).
    armed : MAV_MODE_FLAG_SAFETY_ARMED set in base_mode.
    custom_mode_enabled : MAV_MODE_FLAG_CUSTOM_MODE_ENABLED set (always, for PX4).
    mode : the PX4 flight mode decoded from custom_mode.
    system_status : MAV_STATE (3 standby, 4 active, 5 critical = failsafe).
    """

    system: int
    component: int
    vehicle_type: int
    autopilot: int
    armed: bool
    custom_mode_enabled: bool
    mode: FlightMode
    system_status: int

    @property
    def in_offboard(self) -> bool:
        return self.custom_mode_enabled and self.mode.main == MAIN_MODE_OFFBOARD


def decode_heartbeat(msg) -> VehicleHeartbeat:
    """Decode a pymavlink HEARTBEAT message object (source ids from its header)."""
    base_mode = int(msg.base_mode)
    return VehicleHeartbeat(
        system=int(msg.get_srcSystem()), component=int(msg.get_srcComponent()),
        vehicle_type=int(msg.type), autopilot=int(msg.autopilot),
        armed=bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
        custom_mode_enabled=bool(base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
        mode=FlightMode.from_custom_mode(int(msg.custom_mode)),
        system_status=int(msg.system_status))
