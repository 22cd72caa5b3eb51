"""Builders of the outgoing MAVLink messages of a companion (onboard controller), no I/O.

Every builder returns a message object of pymavlink's MAVLink 2 *common* dialect
(``pymavlink.dialects.v20.common``), which this package uses directly rather than
``mavutil``'s process-global dialect: parsing, packing and signing do not depend on the
``MAVLINK20`` / ``MAVLINK_DIALECT`` environment of the process.

Commands follow the MAVLink command protocol (COMMAND_LONG, answered by COMMAND_ACK,
re-sent with ``confirmation`` incremented); the PX4-specific parameter layouts are
documented in :mod:`quad_geometric_control.mavlink.px4`.
"""
from __future__ import annotations

import math
from typing import Sequence

from pymavlink.dialects.v20 import common as mavlink2

from . import px4

__all__ = [
    'mavlink2', 'heartbeat_onboard', 'command_long', 'arm_disarm', 'do_set_mode',
    'set_message_interval', 'timesync', 'message_id', 'discard_partial_frame',
]

#: MAV_COMP_ID_ONBOARD_COMPUTER: the component id a companion computer uses.
COMP_ID_ONBOARD_COMPUTER = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
#: MAV_COMP_ID_MISSIONPLANNER: the component our GCS HEARTBEAT comes from.
COMP_ID_GCS = mavlink2.MAV_COMP_ID_MISSIONPLANNER


def message_id(name: str) -> int:
    """MAVLink message id of a message name, e.g. ``'ODOMETRY'`` → 331."""
    try:
        return getattr(mavlink2, f'MAVLINK_MSG_ID_{name.upper()}')
    except AttributeError:
        raise ValueError(f'unknown MAVLink message name {name!r}') from None


def heartbeat_onboard(system_status: int = mavlink2.MAV_STATE_ACTIVE):
    """HEARTBEAT of an onboard controller: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID.

    MAV_AUTOPILOT_INVALID tells the autopilot (and GCSs) that this is not a flight
    controller, so it is never mistaken for the vehicle.
    """
    return mavlink2.MAVLink_heartbeat_message(
        type=mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot=mavlink2.MAV_AUTOPILOT_INVALID,
        base_mode=0, custom_mode=0, system_status=int(system_status), mavlink_version=3)


def heartbeat_gcs():
    """HEARTBEAT of a ground station: MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID.

    PX4 sends STATUSTEXT on a link only while a GCS HEARTBEAT arrived there within 2.5 s
    (``streams/STATUSTEXT.hpp``: ``is_gcs_connected()``), and counts the link as the
    ground-station link of its data-link-loss failsafe (``NAV_DLL_ACT``).
    """
    return mavlink2.MAVLink_heartbeat_message(
        type=mavlink2.MAV_TYPE_GCS, autopilot=mavlink2.MAV_AUTOPILOT_INVALID,
        base_mode=0, custom_mode=0, system_status=mavlink2.MAV_STATE_ACTIVE, mavlink_version=3)


def command_long(target_system: int, target_component: int, command: int,
                 params: Sequence[float] = (), confirmation: int = 0):
    """COMMAND_LONG with up to 7 float parameters (missing ones are 0)."""
    p = [float(x) for x in params]
    if len(p) > 7:
        raise ValueError(f'COMMAND_LONG takes at most 7 params, got {len(p)}')
    for i, x in enumerate(p):
        if math.isinf(x):
            raise ValueError(f'COMMAND_LONG param{i + 1} must not be infinite, got {x}')
    p += [0.0] * (7 - len(p))
    return mavlink2.MAVLink_command_long_message(
        int(target_system), int(target_component), int(command), int(confirmation) & 0xFF, *p)


def arm_disarm(target_system: int, target_component: int, arm: bool, force: bool = False,
               confirmation: int = 0):
    """MAV_CMD_COMPONENT_ARM_DISARM: param1 = 1 arm / 0 disarm; param2 = 21196 forces.

    Forcing allows disarming in flight. It does not skip PX4's arming checks for a command
    that comes over MAVLink (``Commander.cpp``: ``arm(reason, cmd.from_external ||
    !forced)`` runs the pre-flight checks for every external command). Never the default.
    """
    return command_long(target_system, target_component,
                        mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                        (1.0 if arm else 0.0, px4.FORCE_ARM_DISARM_MAGIC if force else 0.0),
                        confirmation)


def do_set_mode(target_system: int, target_component: int, main_mode: int, sub_mode: int = 0,
                confirmation: int = 0):
    """MAV_CMD_DO_SET_MODE as PX4 decodes it (Commander.cpp).

    param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = custom **main** mode (e.g. 6 for
    OFFBOARD), param3 = custom sub mode (e.g. 3 for AUTO.LOITER). param2 is *not* the
    packed HEARTBEAT word: PX4 casts each parameter to uint8.
    """
    for name, val in (('main_mode', main_mode), ('sub_mode', sub_mode)):
        if not (isinstance(val, int) and 0 <= val <= 255):
            raise ValueError(f'{name} must be an integer in [0, 255], got {val!r}')
    return command_long(target_system, target_component, mavlink2.MAV_CMD_DO_SET_MODE,
                        (float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main_mode),
                         float(sub_mode)), confirmation)


def set_message_interval(target_system: int, target_component: int, msg_id: int,
                         rate_hz: float | None, confirmation: int = 0):
    """MAV_CMD_SET_MESSAGE_INTERVAL: param1 = message id, param2 = interval in µs.

    ``rate_hz > 0`` → interval 1e6/rate µs; ``rate_hz == 0`` → −1 (stop the stream);
    ``None`` → 0 (the autopilot's default rate), per the MAVLink command definition.
    """
    if rate_hz is None:
        interval_us = 0.0
    else:
        rate_hz = float(rate_hz)
        if not math.isfinite(rate_hz) or rate_hz < 0.0:
            raise ValueError(f'rate_hz must be finite and >= 0 (Hz), got {rate_hz}')
        interval_us = -1.0 if rate_hz == 0.0 else 1e6 / rate_hz
    return command_long(target_system, target_component, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                        (float(msg_id), interval_us), confirmation)


def timesync(tc1: int, ts1: int):
    """TIMESYNC: a request has ``tc1 = 0`` and ``ts1 = sender's time`` (ns); the answer
    carries ``tc1 = responder's time`` and echoes ``ts1``."""
    return mavlink2.MAVLink_timesync_message(int(tc1), int(ts1))


def discard_partial_frame(mav) -> int:
    """Drop the bytes a pymavlink parser holds of an incomplete frame; returns how many.

    For datagram transports (UDP): a datagram carries whole MAVLink packets, so bytes left
    over at its end are garbage. Without this, a junk datagram that starts with a frame
    marker and a large length would swallow the next, valid, datagram.
    """
    left = len(mav.buf) - mav.buf_index
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False
    return left


def rejection(msg) -> str | None:
    """Why a parsed message is not to be used: ``'signature'`` (MAVLink 2 signing rejected
    it), ``'bad'`` (BAD_DATA: CRC, framing), ``'unknown'`` (an id outside the dialect), or
    None for a good message."""
    mtype = msg.get_type()
    if mtype == 'BAD_DATA':
        return 'signature' if 'signature' in str(getattr(msg, 'reason', '')).lower() else 'bad'
    if mtype.startswith('UNKNOWN'):
        return 'unknown'
    return None
