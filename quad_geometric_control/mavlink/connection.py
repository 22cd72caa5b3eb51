"""``MavlinkLink``: the companion side of a MAVLink link to a PX4 vehicle (ROS-free).

Design
------
* **No I/O in the constructor.** :meth:`MavlinkLink.open` creates the transport
  (``mavutil.mavlink_connection(url)``; default ``udpin:127.0.0.1:14540``, the port PX4
  SITL's offboard link sends to) or adopts an injected one.
* **Non-blocking.** :meth:`MavlinkLink.poll` drains whatever the transport has, parses
  it, dispatches messages and runs the periodic work (1 Hz heartbeat, TIMESYNC requests,
  command retries and time-outs), then returns. A ROS timer calls it.
* **Injectable time.** ``poll(now)`` takes the time (s, any monotonic clock); without
  it the injected ``clock`` is read. Every time-out is evaluated on that clock, so the
  link runs deterministically under a simulated clock in tests.
* **Own parser.** Bytes are parsed and packed by a private instance of pymavlink's
  MAVLink 2 *common* dialect with ``robust_parsing``: malformed bytes become counted
  ``BAD_DATA``, never exceptions, and the process-global ``mavutil`` dialect is not used.
  The transport is anything with ``recv() -> bytes`` (empty when nothing is pending),
  ``write(bytes)`` and ``close()``; ``mavutil`` connections are.

Vehicle discovery: the first HEARTBEAT that comes from an autopilot (``autopilot !=
MAV_AUTOPILOT_INVALID``, not a GCS or companion) fixes the target system/component —
or, if ``target_system`` is configured, only that system is accepted. Messages from any
other system are counted as foreign and dropped; so are COMMAND_ACKs from another
component of the vehicle's system (a MAVROS or a camera cannot resolve our commands).

Partner lock: on a ``udpin`` URL the transport is a
:class:`~.transport.UdpPartnerServer`. It sends nothing before discovery; from the
discovering HEARTBEAT on it sends to that datagram's source address only and drops
datagrams from any other address unread (``receive_counters()['foreign_address']``),
for the link's lifetime. So no other local sender receives the setpoint stream, and N
senders never multiply our traffic (pymavlink's ``udpin`` sends every packet to every
address it ever heard from).

Commands (COMMAND_LONG): one command per command id is in flight at a time (the MAVLink
command protocol matches COMMAND_ACK by command id only); further commands with the
same id wait in a FIFO. A command is re-sent with ``confirmation`` incremented after
``command_timeout_s`` without an ACK, up to ``command_retries`` times, then resolves as
:attr:`CommandResult.TIMEOUT`. An IN_PROGRESS ack extends the deadline.
"""
from __future__ import annotations

import enum
import logging
import math
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Sequence

from . import messages, px4
from .messages import mavlink2
from .setpoints import (AttitudeTargetSetpoint, TelemetryError,
                        state_from_local_position_attitude, state_from_odometry)
from .signing import apply_signing, load_signing_key
from .timesync import TimesyncEstimator
from .transport import TransportOwner, mavutil_connection

__all__ = ['DEFAULT_URL', 'CommandResult', 'CommandHandle', 'TelemetrySample', 'LinkStats',
           'NoVehicleError', 'MavlinkLink']

_log = logging.getLogger(__name__)

#: Companion side of PX4 SITL's offboard link (PX4 sends from UDP 14580 to 14540).
DEFAULT_URL = 'udpin:127.0.0.1:14540'

#: Telemetry rate requested on discovery, Hz (PX4's onboard default is 30 Hz).
TELEMETRY_RATE_HZ = 50.0


def default_stream_rates(telemetry_source: str = 'odometry') -> dict:
    """Streams requested on discovery: the telemetry the link reads at
    :data:`TELEMETRY_RATE_HZ`, every other high-rate onboard stream stopped (rate 0)."""
    wanted = {'odometry': ('ODOMETRY',),
              'local_position_attitude': ('LOCAL_POSITION_NED', 'ATTITUDE_QUATERNION'),
              'any': ('ODOMETRY', 'LOCAL_POSITION_NED', 'ATTITUDE_QUATERNION')}[telemetry_source]
    rates = {name: TELEMETRY_RATE_HZ for name in wanted}
    rates.update({name: 0.0 for name in px4.UNUSED_ONBOARD_STREAMS if name not in wanted})
    return rates

_INT_PARAM_TYPES = frozenset({mavlink2.MAV_PARAM_TYPE_UINT8, mavlink2.MAV_PARAM_TYPE_INT8,
                              mavlink2.MAV_PARAM_TYPE_UINT16, mavlink2.MAV_PARAM_TYPE_INT16,
                              mavlink2.MAV_PARAM_TYPE_UINT32, mavlink2.MAV_PARAM_TYPE_INT32})

_NON_VEHICLE_TYPES = frozenset({
    mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_TYPE_GIMBAL,
    mavlink2.MAV_TYPE_CAMERA, mavlink2.MAV_TYPE_ADSB, mavlink2.MAV_TYPE_ANTENNA_TRACKER})


class CommandResult(enum.IntEnum):
    """Outcome of a command: MAV_RESULT values 0–9, plus local outcomes (≥ 1000)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    COMMAND_LONG_ONLY = 7
    COMMAND_INT_ONLY = 8
    UNSUPPORTED_MAV_FRAME = 9
    TIMEOUT = 1000          # no COMMAND_ACK after all retries
    ABORTED = 1001          # cancelled locally, or the link was closed

    @classmethod
    def from_mav_result(cls, value: int) -> 'CommandResult':
        try:
            return cls(int(value))
        except ValueError:
            return cls.FAILED


class NoVehicleError(RuntimeError):
    """A command or setpoint needs the vehicle's ids, but no vehicle has been discovered."""


@dataclass
class CommandHandle:
    """A command in flight. ``result`` is None until an ACK (or a time-out) resolves it.

    Attributes: ``command`` (MAV_CMD id), ``name``, ``params`` (7 floats), ``created``
    (s, link clock), ``attempts`` (transmissions so far), ``result``
    (:class:`CommandResult`), ``resolved_at`` (s), ``result_param2`` (from the ACK).
    """

    command: int
    name: str
    params: tuple
    created: float
    attempts: int = 0
    deadline: float = math.inf
    result: CommandResult | None = None
    resolved_at: float | None = None
    result_param2: int = 0
    in_progress: bool = False
    callbacks: list = field(default_factory=list, repr=False)

    @property
    def done(self) -> bool:
        return self.result is not None

    @property
    def accepted(self) -> bool:
        return self.result == CommandResult.ACCEPTED


@dataclass(frozen=True)
class TelemetrySample:
    """A vehicle state from telemetry.

    Attributes
    ----------
    state : RigidBodyState in the core frame (NED/FRD); ``state.t`` is the vehicle's
        timestamp of the sample, s (vehicle boot clock).
    source : ``'ODOMETRY'`` or ``'LOCAL_POSITION_NED+ATTITUDE_QUATERNION'``.
    t_received : local time when the message was processed, s (link clock).
    t_local : ``state.t`` mapped to the link clock with the TIMESYNC offset, or None
        before the offset is known.
    """

    state: object
    source: str
    t_received: float
    t_local: float | None


@dataclass
class LinkStats:
    """Counters of what the link saw and sent."""

    rx_bytes: int = 0
    rx_messages: int = 0           # well-formed messages parsed (any system)
    rx_accepted: int = 0           # messages of the target vehicle, dispatched
    rx_bad: int = 0                # malformed bytes / CRC errors (BAD_DATA)
    rx_signature_rejected: int = 0  # unsigned or wrongly signed packets (signing on)
    rx_unknown: int = 0            # valid frames of message ids outside the dialect
    rx_foreign: int = 0            # messages from systems other than the target
    rx_non_vehicle_heartbeats: int = 0
    telemetry_rejected: int = 0    # telemetry messages refused by the converters
    tx_messages: int = 0
    tx_errors: int = 0


class _Writer:
    """File-like adapter: pymavlink's ``MAVLink.send`` writes packed bytes here."""

    def __init__(self, link: 'MavlinkLink'):
        self._link = link

    def write(self, buf) -> None:
        self._link._write(bytes(buf))


class MavlinkLink(TransportOwner):
    """Companion-side MAVLink link to one PX4 vehicle.

    Parameters
    ----------
    url : mavutil connection string, used by :meth:`open` (default
        ``'udpin:127.0.0.1:14540'``; loopback only unless you say otherwise).
    connection : an already-made transport to adopt instead of opening ``url``
        (tests inject in-memory transports).
    connection_factory : ``f(url, source_system, source_component) -> transport``;
        default ``mavutil.mavlink_connection``.
    source_system, source_component : our ids (default 1 / 191 = MAV_COMP_ID_ONBOARD_COMPUTER
        on vehicle 1, as a companion computer).
    target_system, target_component : the vehicle; None = discover from the first
        autopilot HEARTBEAT (with ``target_system`` set, other systems are ignored).
    heartbeat_period_s : our HEARTBEAT period (MAVLink: 1 Hz).
    gcs_heartbeat : also send a MAV_TYPE_GCS HEARTBEAT (from component
        MAV_COMP_ID_MISSIONPLANNER) every period: PX4 sends its STATUSTEXT (why it refused
        to arm, failsafes) only to a link with a GCS, and this link then is one for its
        data-link-loss failsafe (``NAV_DLL_ACT``). The texts are logged and kept
        (:attr:`statustexts`).
    timesync_period_s : TIMESYNC request period (0 disables requests; we always answer).
    command_timeout_s, command_retries : ACK wait per transmission, and re-sends.
    command_in_progress_timeout_s : after an IN_PROGRESS ack, wait this long for the final
        ack (without re-sending, which would restart a long-running command).
    vehicle_timeout_s : the vehicle counts as lost after this long without its HEARTBEAT
        (PX4 uses 3 s for its own link-connected check).
    stream_rates_hz : message name → rate (Hz) requested with MAV_CMD_SET_MESSAGE_INTERVAL
        when the vehicle is discovered (0 stops a stream). None (default):
        :func:`default_stream_rates` — the telemetry of ``telemetry_source`` at 50 Hz,
        PX4's other high-rate onboard streams stopped; ``{}``: request nothing.
    telemetry_source : ``'odometry'``, ``'local_position_attitude'`` or ``'any'``: which
        messages produce :class:`TelemetrySample` s.
    signing_key, signing_key_file : a 32-byte MAVLink 2 signing key (or a file holding
        it); when given, outgoing packets are signed and unsigned/wrongly signed incoming
        packets are rejected.
    signing_link_id : link id in our signatures.
    datagram : the transport delivers whole datagrams (UDP, the in-memory pipes): bytes
        of an incomplete frame left at the end of a datagram are dropped instead of being
        joined to the next one. Default: True for ``udp…`` URLs and injected connections.
    clock : monotonic time source (s) used when ``poll()`` gets no ``now``.
    logger : ``logging.Logger``; default this module's logger.
    """

    def __init__(self, url: str | None = DEFAULT_URL, *, connection=None,
                 connection_factory: Callable | None = None, source_system: int = 1,
                 source_component: int = messages.COMP_ID_ONBOARD_COMPUTER,
                 target_system: int | None = None, target_component: int | None = None,
                 heartbeat_period_s: float = 1.0, gcs_heartbeat: bool = False,
                 timesync_period_s: float = 1.0,
                 command_timeout_s: float = 0.5, command_retries: int = 3,
                 command_in_progress_timeout_s: float = 5.0,
                 vehicle_timeout_s: float = 3.0,
                 stream_rates_hz: dict | None = None,
                 telemetry_source: str = 'odometry',
                 signing_key: bytes | None = None, signing_key_file: str | None = None,
                 signing_link_id: int = 0, datagram: bool | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 logger: logging.Logger | None = None):
        if url is None and connection is None:
            raise ValueError('give a url or a connection')
        for name, val in (('source_system', source_system), ('source_component', source_component)):
            if not (isinstance(val, int) and 1 <= val <= 255):
                raise ValueError(f'{name} must be an integer in [1, 255], got {val!r}')
        for name, val in (('target_system', target_system), ('target_component', target_component)):
            if val is not None and not (isinstance(val, int) and 1 <= val <= 255):
                raise ValueError(f'{name} must be None or an integer in [1, 255], got {val!r}')
        for name, val in (('heartbeat_period_s', heartbeat_period_s),
                          ('command_timeout_s', command_timeout_s),
                          ('command_in_progress_timeout_s', command_in_progress_timeout_s),
                          ('vehicle_timeout_s', vehicle_timeout_s)):
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f'{name} must be finite and > 0 (s), got {val!r}')
        if not (math.isfinite(timesync_period_s) and timesync_period_s >= 0.0):
            raise ValueError(f'timesync_period_s must be finite and >= 0 (s), got {timesync_period_s!r}')
        if not (isinstance(command_retries, int) and command_retries >= 0):
            raise ValueError(f'command_retries must be an integer >= 0, got {command_retries!r}')
        if telemetry_source not in ('odometry', 'local_position_attitude', 'any'):
            raise ValueError("telemetry_source must be 'odometry', 'local_position_attitude' "
                             f"or 'any', got {telemetry_source!r}")
        if signing_key is not None and signing_key_file is not None:
            raise ValueError('give signing_key or signing_key_file, not both')
        if stream_rates_hz is None:
            stream_rates_hz = default_stream_rates(telemetry_source)
        else:
            for name, rate in stream_rates_hz.items():
                messages.message_id(name)  # raises on an unknown name
                if rate is not None and not (math.isfinite(rate) and rate >= 0.0):
                    raise ValueError(f'stream_rates_hz[{name!r}] must be >= 0 Hz, got {rate!r}')

        self.url = url
        self.source_system = source_system
        self.source_component = source_component
        self._configured_target = target_system
        self._configured_target_component = target_component
        #: The vehicle's ids, set from its first accepted HEARTBEAT.
        self.target_system: int | None = None
        self.target_component: int | None = None
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.gcs_heartbeat = bool(gcs_heartbeat)
        self._gcs_mav = None
        #: the vehicle's last STATUSTEXTs: (link time, severity, text), oldest first
        self.statustexts: deque = deque(maxlen=16)
        self.timesync_period_s = float(timesync_period_s)
        self.command_timeout_s = float(command_timeout_s)
        self.command_retries = command_retries
        self.command_in_progress_timeout_s = float(command_in_progress_timeout_s)
        self.vehicle_timeout_s = float(vehicle_timeout_s)
        self.stream_rates_hz = dict(stream_rates_hz)
        self.telemetry_source = telemetry_source
        self._signing_key = signing_key
        self._signing_key_file = signing_key_file
        self._signing_link_id = signing_link_id
        if datagram is None:
            datagram = connection is not None or (url is not None and url.startswith('udp'))
        self.datagram = bool(datagram)
        self._clock = clock
        self._log = logger or _log
        self._factory = connection_factory
        self._injected = connection
        self._conn = None

        self.stats = LinkStats()
        self.timesync = TimesyncEstimator()
        #: Last HEARTBEAT of the vehicle (:class:`px4.VehicleHeartbeat`), or None.
        self.vehicle: px4.VehicleHeartbeat | None = None
        #: Local time of the vehicle's last HEARTBEAT / of its last message of any kind.
        self.last_heartbeat_time: float | None = None
        self.last_vehicle_message_time: float | None = None
        #: Latest telemetry sample, and the local time it was received.
        self.latest: TelemetrySample | None = None
        self.vehicle_connected = False

        self._mav = None
        self._rx_address = None
        #: the vehicle's (host, port), once the link is locked to it (UDP server links)
        self.partner_address: tuple | None = None
        self._opened_at: float | None = None
        self._now = 0.0
        self._next_heartbeat = -math.inf
        self._next_timesync = -math.inf
        self._queues: dict[int, deque[CommandHandle]] = {}
        self._lpos = None
        self._listeners: dict[str, list[Callable]] = {}
        self._state_listeners: list[Callable[[TelemetrySample], None]] = []
        self._heartbeat_listeners: list[Callable[[px4.VehicleHeartbeat], None]] = []
        self._telemetry_warned = 0.0
        #: vehicle parameters read so far (name → value)
        self.params: dict[str, float] = {}
        self._param_requests: dict[str, list] = {}

    # ------------------------------------------------------------------ life cycle
    @property
    def is_open(self) -> bool:
        return self._mav is not None

    def open(self, now: float | None = None) -> 'MavlinkLink':
        """Create the transport (or adopt the injected one) and the parser. Idempotent."""
        if self._mav is not None:
            return self
        key = self._signing_key
        if self._signing_key_file is not None:
            key = load_signing_key(self._signing_key_file)
        if self._injected is not None:
            self._conn = self._injected
        else:
            factory = self._factory or mavutil_connection
            self._conn = factory(self.url, self.source_system, self.source_component)
        mav = mavlink2.MAVLink(_Writer(self), srcSystem=self.source_system,
                               srcComponent=self.source_component)
        mav.robust_parsing = True
        if key is not None:
            apply_signing(mav, key, link_id=self._signing_link_id)
        self._mav = mav
        if self.gcs_heartbeat:
            gcs = mavlink2.MAVLink(_Writer(self), srcSystem=self.source_system,
                                   srcComponent=messages.COMP_ID_GCS)
            if key is not None:
                apply_signing(gcs, key, link_id=self._signing_link_id)
            self._gcs_mav = gcs
        self._now = self._clock() if now is None else float(now)
        self._opened_at = self._now
        self._log.info('MAVLink link open on %s as system %d component %d%s',
                       self.url if self.url else type(self._conn).__name__,
                       self.source_system, self.source_component,
                       ' (signing on)' if key is not None else '')
        return self

    def close(self) -> None:
        """Close the transport; pending commands resolve as ABORTED."""
        pending = [h for q in self._queues.values() for h in q]
        self._queues.clear()
        for h in pending:
            self._resolve(h, CommandResult.ABORTED)
        self._close_transport()

    # ------------------------------------------------------------------ listeners
    def add_state_listener(self, cb: Callable[[TelemetrySample], None]) -> None:
        """``cb(sample)`` for every accepted telemetry sample."""
        self._state_listeners.append(cb)

    def add_heartbeat_listener(self, cb: Callable[[px4.VehicleHeartbeat], None]) -> None:
        """``cb(heartbeat)`` for every HEARTBEAT of the target vehicle."""
        self._heartbeat_listeners.append(cb)

    def add_message_listener(self, msg_type: str, cb: Callable) -> None:
        """``cb(msg)`` for every message of type ``msg_type`` (e.g. 'STATUSTEXT') from the
        target vehicle; ``'*'`` for all of them."""
        self._listeners.setdefault(msg_type.upper(), []).append(cb)

    def receive_counters(self) -> dict:
        """What the link received, by verdict: ``accepted`` (the vehicle's messages),
        ``malformed`` (CRC, framing, truncation), ``foreign`` (well-formed, from another
        system, or a component of the vehicle that is not the autopilot answering our
        commands), ``foreign_address`` (datagrams from another address than the
        vehicle's, dropped unread once the link is locked), ``signature_rejected``
        (unsigned or wrongly signed, signing on), ``unknown`` (ids outside the dialect),
        ``non_vehicle_heartbeats`` (GCSs, companions)."""
        st = self.stats
        return {'accepted': st.rx_accepted, 'malformed': st.rx_bad, 'foreign': st.rx_foreign,
                'foreign_address': int(getattr(self._conn, 'foreign_datagrams', 0) or 0),
                'signature_rejected': st.rx_signature_rejected, 'unknown': st.rx_unknown,
                'non_vehicle_heartbeats': st.rx_non_vehicle_heartbeats,
                'unaddressed_writes': int(getattr(self._conn, 'unaddressed_writes', 0) or 0)}

    # ------------------------------------------------------------------ time
    def now(self) -> float:
        """The time of the last poll (or open)."""
        return self._now

    def time_boot_ms(self, now: float | None = None) -> int:
        """Our ``time_boot_ms`` (ms since open, uint32) for outgoing messages."""
        t = self._now if now is None else now
        base = self._opened_at if self._opened_at is not None else t
        return int(max(0.0, t - base) * 1000.0) & 0xFFFFFFFF

    def seconds_since_vehicle_message(self, now: float | None = None) -> float:
        """Time since the last message of any kind from the vehicle (inf if none)."""
        if self.last_vehicle_message_time is None:
            return math.inf
        return (self._now if now is None else now) - self.last_vehicle_message_time

    # ------------------------------------------------------------------ polling
    def poll(self, now: float | None = None, max_reads: int = 512) -> int:
        """Drain the transport, dispatch messages, run periodic tasks; never blocks.

        Returns the number of messages dispatched from the target vehicle.
        """
        if self._mav is None:
            raise RuntimeError('MavlinkLink.poll() before open()')
        self._now = self._clock() if now is None else float(now)
        n = 0
        recv_from = getattr(self._conn, 'recv_from', None)
        for _ in range(max_reads):
            try:
                if recv_from is not None:
                    data, self._rx_address = recv_from()
                else:
                    data = self._conn.recv()
            except OSError as exc:
                self._log.debug('transport recv error: %s', exc)
                break
            if not data:
                break
            if isinstance(data, str):
                data = data.encode('latin-1')
            n += self.feed(data)
        self._rx_address = None
        self._periodic()
        return n

    def feed(self, data: bytes) -> int:
        """Parse raw bytes (as if received) and dispatch them; returns messages dispatched."""
        self.stats.rx_bytes += len(data)
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception as exc:  # robust parsing should not raise; never let bytes kill us
            self.stats.rx_bad += 1
            self._mav.buf = bytearray()
            self._mav.buf_index = 0
            self._log.debug('parser error, buffer reset: %s', exc)
            return 0
        if self.datagram and messages.discard_partial_frame(self._mav):
            self.stats.rx_bad += 1
        n = 0
        for msg in msgs:
            why = messages.rejection(msg)
            if why is not None:
                if why == 'signature':
                    self.stats.rx_signature_rejected += 1
                elif why == 'unknown':
                    self.stats.rx_unknown += 1
                else:
                    self.stats.rx_bad += 1
                continue
            mtype = msg.get_type()
            self.stats.rx_messages += 1
            if self._dispatch(msg, mtype):
                n += 1
        self.stats.rx_accepted += n
        return n

    # ------------------------------------------------------------------ dispatch
    def _dispatch(self, msg, mtype: str) -> bool:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == 'HEARTBEAT':
            return self._on_heartbeat(msg, src, comp)
        if self.target_system is None or src != self.target_system:
            self.stats.rx_foreign += 1
            return False
        now = self._now
        self.last_vehicle_message_time = now
        if mtype == 'COMMAND_ACK':
            if comp != self.target_component:   # another component of the system (MAVROS,
                self.stats.rx_foreign += 1       # a camera) cannot resolve our commands
                return False
            self._on_command_ack(msg)
        elif mtype == 'TIMESYNC':
            reply = self.timesync.handle(msg.tc1, msg.ts1, self._now_ns())
            if reply is not None:
                self.send(messages.timesync(*reply))
        elif mtype == 'ODOMETRY':
            if self.telemetry_source in ('odometry', 'any'):
                self._emit(lambda: state_from_odometry(msg), 'ODOMETRY')
        elif mtype == 'LOCAL_POSITION_NED':
            self._lpos = msg
        elif mtype == 'ATTITUDE_QUATERNION':
            if self.telemetry_source in ('local_position_attitude', 'any') and self._lpos is not None:
                lpos = self._lpos
                self._emit(lambda: state_from_local_position_attitude(lpos, msg),
                           'LOCAL_POSITION_NED+ATTITUDE_QUATERNION')
        elif mtype == 'PARAM_VALUE':
            self._on_param_value(msg)
        elif mtype == 'STATUSTEXT':
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode('utf-8', 'replace')
            text = text.rstrip('\x00')
            level = logging.WARNING if msg.severity <= mavlink2.MAV_SEVERITY_WARNING else logging.INFO
            self._log.log(level, 'vehicle: %s', text)
            self.statustexts.append((now, int(msg.severity), text))
        for cb in self._listeners.get(mtype, []) + self._listeners.get('*', []):
            cb(msg)
        return True

    def _on_heartbeat(self, msg, src: int, comp: int) -> bool:
        hb = px4.decode_heartbeat(msg)
        if hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or hb.vehicle_type in _NON_VEHICLE_TYPES:
            self.stats.rx_non_vehicle_heartbeats += 1
            return False
        if self.target_system is None:
            if self._configured_target is not None and src != self._configured_target:
                self.stats.rx_foreign += 1
                return False
            if self._configured_target_component is not None and comp != self._configured_target_component:
                self.stats.rx_foreign += 1
                return False
            self.target_system, self.target_component = src, comp
            self._lock_partner()
            self._log.info('vehicle discovered: system %d component %d (autopilot %d, type %d), '
                           'mode %s, %s', src, comp, hb.autopilot, hb.vehicle_type, hb.mode.name,
                           'armed' if hb.armed else 'disarmed')
            self._on_discovered()
        if src != self.target_system:
            self.stats.rx_foreign += 1
            return False
        if comp != self.target_component:
            return False              # another component of the vehicle (camera, gimbal)
        now = self._now
        self.last_vehicle_message_time = now
        self.last_heartbeat_time = now
        prev = self.vehicle
        self.vehicle = hb
        if not self.vehicle_connected:
            self.vehicle_connected = True
            if prev is not None:
                self._log.info('vehicle heartbeat back: mode %s, %s', hb.mode.name,
                               'armed' if hb.armed else 'disarmed')
        elif prev is not None and (prev.mode != hb.mode or prev.armed != hb.armed):
            self._log.info('vehicle now in %s, %s', hb.mode.name, 'armed' if hb.armed else 'disarmed')
        for cb in self._heartbeat_listeners:
            cb(hb)
        for cb in self._listeners.get('HEARTBEAT', []) + self._listeners.get('*', []):
            cb(msg)
        return True

    def _lock_partner(self) -> None:
        """Talk only to the address the vehicle's HEARTBEAT came from (transports that
        know addresses: :class:`~.transport.UdpPartnerServer`)."""
        lock = getattr(self._conn, 'lock', None)
        if lock is not None and self._rx_address is not None:
            lock(self._rx_address)
            self.partner_address = tuple(self._rx_address)
            self._log.info('link locked to the vehicle at %s:%d', *self.partner_address)

    def _on_discovered(self) -> None:
        for name, rate in self.stream_rates_hz.items():
            self.request_message_interval(name, rate)
        self._next_timesync = self._now

    def _emit(self, convert, source: str) -> None:
        try:
            state = convert()
        except TelemetryError as exc:
            self.stats.telemetry_rejected += 1
            if self._now - self._telemetry_warned > 1.0:
                self._telemetry_warned = self._now
                self._log.warning('telemetry rejected: %s', exc)
            return
        sample = TelemetrySample(state=state, source=source, t_received=self._now,
                                 t_local=self.timesync.remote_to_local_s(state.t))
        self.latest = sample
        for cb in self._state_listeners:
            cb(sample)

    # ------------------------------------------------------------------ periodic
    def _periodic(self) -> None:
        now = self._now
        if now >= self._next_heartbeat:
            self.send(messages.heartbeat_onboard())
            if self._gcs_mav is not None:
                self._gcs_mav.send(messages.heartbeat_gcs())
            self._next_heartbeat = now + self.heartbeat_period_s
        if (self.target_system is not None and self.timesync_period_s > 0.0
                and now >= self._next_timesync):
            self.send(messages.timesync(*self.timesync.make_request(self._now_ns())))
            self._next_timesync = now + self.timesync_period_s
        for q in list(self._queues.values()):
            if q and not q[0].done and now >= q[0].deadline:
                h = q[0]
                if h.attempts <= self.command_retries and not h.in_progress:
                    self._log.debug('%s: no ACK after %.2f s, re-sending (attempt %d)',
                                    h.name, self.command_timeout_s, h.attempts + 1)
                    self._transmit(h)
                else:
                    self._log.warning('%s: no COMMAND_ACK after %d transmissions', h.name,
                                      h.attempts)
                    self._resolve(h, CommandResult.TIMEOUT)
        if self._param_requests and self.target_system is not None:
            self._param_periodic()
        if self.vehicle_connected and self.last_heartbeat_time is not None \
                and now - self.last_heartbeat_time > self.vehicle_timeout_s:
            self.vehicle_connected = False
            self._log.warning('vehicle heartbeat lost (%.1f s without HEARTBEAT)',
                              now - self.last_heartbeat_time)

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> None:
        """Pack (and sign, if on) a message object and write it to the transport."""
        if self._mav is None:
            raise RuntimeError('MavlinkLink.send() before open()')
        self._mav.send(msg)

    def _write(self, buf: bytes) -> None:
        try:
            self._conn.write(buf)
            self.stats.tx_messages += 1
        except OSError as exc:
            self.stats.tx_errors += 1
            self._log.debug('transport write error: %s', exc)

    def send_setpoint(self, setpoint: AttitudeTargetSetpoint) -> None:
        """Send a built SET_ATTITUDE_TARGET (see :mod:`.setpoints`)."""
        self.send(setpoint.message)

    def _require_target(self) -> tuple[int, int]:
        if self.target_system is None or self.target_component is None:
            raise NoVehicleError('no vehicle discovered yet (no autopilot HEARTBEAT received)')
        return self.target_system, self.target_component

    # ------------------------------------------------------------------ commands
    def send_command(self, command: int, params: Sequence[float] = (), *, name: str | None = None,
                     callback: Callable[[CommandHandle], None] | None = None) -> CommandHandle:
        """Queue a COMMAND_LONG to the vehicle; returns its :class:`CommandHandle`.

        Non-blocking: the ACK is processed by a later :meth:`poll`. ``callback(handle)``
        runs when the result is known.
        """
        self._require_target()
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        h = CommandHandle(command=int(command), name=name or _command_name(command), params=p,
                          created=self._now)
        if callback is not None:
            h.callbacks.append(callback)
        q = self._queues.setdefault(h.command, deque())
        q.append(h)
        if len(q) == 1:
            self._transmit(h)
        return h

    def cancel(self, handle: CommandHandle) -> None:
        """Stop waiting for a command (resolves ABORTED; the vehicle may still execute it)."""
        if not handle.done:
            self._resolve(handle, CommandResult.ABORTED)

    def _transmit(self, h: CommandHandle) -> None:
        ts, tc = self._require_target()
        self.send(messages.command_long(ts, tc, h.command, h.params, confirmation=h.attempts))
        h.attempts += 1
        h.deadline = self._now + self.command_timeout_s

    def _on_command_ack(self, msg) -> None:
        # PX4 fills the ACK's target fields with the commander's ids; 0 means "anyone".
        tgt = getattr(msg, 'target_system', 0)
        if tgt not in (0, self.source_system):
            return
        q = self._queues.get(int(msg.command))
        if not q:
            self._log.debug('unsolicited COMMAND_ACK for command %d', msg.command)
            return
        h = q[0]
        result = CommandResult.from_mav_result(msg.result)
        if result == CommandResult.IN_PROGRESS:
            h.in_progress = True
            h.deadline = self._now + self.command_in_progress_timeout_s
            return
        h.result_param2 = int(getattr(msg, 'result_param2', 0))
        self._resolve(h, result)

    def _resolve(self, h: CommandHandle, result: CommandResult) -> None:
        if h.done:
            return
        h.result = result
        h.resolved_at = self._now
        level = logging.INFO if result == CommandResult.ACCEPTED else logging.WARNING
        self._log.log(level, '%s -> %s (after %d transmission%s)', h.name, result.name,
                      h.attempts, '' if h.attempts == 1 else 's')
        q = self._queues.get(h.command)
        if q and h in q:
            head = q[0] is h
            q.remove(h)
            if head and q and self._mav is not None:
                self._transmit(q[0])
        for cb in h.callbacks:
            cb(h)

    # ------------------------------------------------------------------ conveniences
    def arm(self, callback=None) -> CommandHandle:
        """MAV_CMD_COMPONENT_ARM_DISARM, param1 = 1 (arming checks apply)."""
        ts, tc = self._require_target()
        m = messages.arm_disarm(ts, tc, True)
        return self.send_command(m.command, _params(m), name='ARM', callback=callback)

    def disarm(self, force: bool = False, callback=None) -> CommandHandle:
        """MAV_CMD_COMPONENT_ARM_DISARM, param1 = 0 (param2 = 21196 if ``force``)."""
        ts, tc = self._require_target()
        m = messages.arm_disarm(ts, tc, False, force=force)
        return self.send_command(m.command, _params(m), name='DISARM', callback=callback)

    def set_mode(self, mode: px4.FlightMode, callback=None) -> CommandHandle:
        """MAV_CMD_DO_SET_MODE with param1 = CUSTOM_MODE_ENABLED, param2 = main, param3 = sub."""
        ts, tc = self._require_target()
        m = messages.do_set_mode(ts, tc, mode.main, mode.sub)
        return self.send_command(m.command, _params(m), name=f'SET_MODE {mode.name}',
                                 callback=callback)

    def set_mode_offboard(self, callback=None) -> CommandHandle:
        """Request OFFBOARD (custom main mode 6)."""
        return self.set_mode(px4.OFFBOARD, callback=callback)

    def request_message_interval(self, message: str | int, rate_hz: float | None,
                                 callback=None) -> CommandHandle:
        """MAV_CMD_SET_MESSAGE_INTERVAL for a message name or id (rate 0 stops it,
        None restores the default)."""
        ts, tc = self._require_target()
        msg_id = messages.message_id(message) if isinstance(message, str) else int(message)
        m = messages.set_message_interval(ts, tc, msg_id, rate_hz)
        label = message if isinstance(message, str) else str(msg_id)
        return self.send_command(m.command, _params(m),
                                 name=f'SET_MESSAGE_INTERVAL {label} {rate_hz} Hz',
                                 callback=callback)

    # ------------------------------------------------------------------ parameters
    def request_param(self, name: str, callback: Callable[[str, float | None], None],
                      attempts: int = 3, timeout_s: float = 1.0) -> None:
        """Read one vehicle parameter (PARAM_REQUEST_READ by name); ``callback(name,
        value)`` once, with None if the vehicle never answers within ``attempts`` ×
        ``timeout_s``. PX4 sends integer parameters bytewise (the int's bytes in the
        float field): they are decoded back to ints."""
        name = str(name)
        if not 0 < len(name) <= 16:
            raise ValueError(f'parameter name must have 1..16 characters, got {name!r}')
        self._require_target()
        self._param_requests[name] = [callback, attempts, -math.inf, float(timeout_s)]
        self._param_periodic()

    def _param_periodic(self) -> None:
        now = self._now
        for name, req in list(self._param_requests.items()):
            cb, left, deadline, timeout = req
            if now < deadline:
                continue
            if left <= 0:
                del self._param_requests[name]
                self._log.warning('parameter %s: no PARAM_VALUE from the vehicle', name)
                cb(name, None)
                continue
            ts, tc = self._require_target()
            self.send(mavlink2.MAVLink_param_request_read_message(ts, tc, name.encode(), -1))
            req[1], req[2] = left - 1, now + timeout

    def _on_param_value(self, msg) -> None:
        pid = msg.param_id
        name = (pid.decode('ascii', 'replace') if isinstance(pid, bytes) else str(pid)).rstrip('\x00')
        value = float(msg.param_value)
        if msg.param_type in _INT_PARAM_TYPES:           # PX4: the int's bytes, bytewise
            value = float(struct.unpack('<i', struct.pack('<f', value))[0])
        self.params[name] = value
        req = self._param_requests.pop(name, None)
        if req is not None:
            self._log.info('vehicle parameter %s = %g', name, value)
            req[0](name, value)

    # ------------------------------------------------------------------ scripting helper
    def spin_until(self, predicate: Callable[[], bool], timeout_s: float,
                   sleep_s: float = 0.002) -> bool:
        """Blocking helper for scripts and tests: poll until ``predicate()`` or time-out.

        Not for nodes (a ROS node calls :meth:`poll` from a timer). Uses the link clock.
        """
        deadline = self._clock() + timeout_s
        while True:
            self.poll()
            if predicate():
                return True
            if self._clock() >= deadline:
                return False
            time.sleep(sleep_s)

    def _now_ns(self) -> int:
        return int(round(self._now * 1e9))


def _params(m) -> tuple:
    return (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)


def _command_name(command: int) -> str:
    entry = mavlink2.enums.get('MAV_CMD', {}).get(int(command))
    return entry.name if entry is not None else f'MAV_CMD {command}'
