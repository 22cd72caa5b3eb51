"""``OffboardController``: the PX4 OFFBOARD start-up and supervision state machine (ROS-free).

What PX4 requires (``docs/en/flight_modes/offboard.md``, ``mavlink_receiver.cpp``,
``Commander.cpp``, ``offboardCheck.cpp``):

* a setpoint younger than ``COM_OF_LOSS_T`` (1 s) must exist before OFFBOARD is
  requested or the vehicle is armed in OFFBOARD (``offboardCheck.cpp``: one is enough;
  the offboard docs ask for a stream faster than 2 Hz), and the stream must keep
  flowing: after ``COM_OF_LOSS_T`` without one, PX4 leaves OFFBOARD (failsafe
  ``COM_OBL_RC_ACT``). ``prestream_s`` streams a little first anyway, so that the
  chain upstream is known to deliver before the vehicle depends on it;
* OFFBOARD is MAV_CMD_DO_SET_MODE(param1 = CUSTOM_MODE_ENABLED, param2 = 6); arming is
  MAV_CMD_COMPONENT_ARM_DISARM(1); PX4 accepts either order;
* setpoints are applied only while the vehicle is in OFFBOARD.

The controller does exactly this and no more::

    IDLE --start()--> WAITING_FOR_VEHICLE --heartbeat + healthy + fresh setpoint--> PRESTREAM
      --prestream_s of streaming--> REQUESTING_OFFBOARD / ARMING (configurable order)
      --each confirmed by the vehicle's HEARTBEAT--> ACTIVE

and, from any streaming state:

* no message from the vehicle for ``telemetry_timeout_s`` → LINK_LOST: setpoints stop
  (we cannot see what we would be steering). When messages return → YIELDED.
* the vehicle leaves OFFBOARD or disarms (pilot, failsafe) → YIELDED: setpoints stop; no
  re-request, no re-arm. The pilot has the vehicle.
* a start-up step is refused or never confirmed after ``step_attempts`` → FAILED.

Only :meth:`OffboardController.resume` (an explicit request) starts the sequence again.
The controller never disarms and never changes the mode on its own except to request
OFFBOARD during start-up.

Time is an argument of every method (s, the same clock as the link's ``poll(now)``),
so the controller is deterministic under a simulated clock. It sends through a link
object with the :class:`~quad_geometric_control.mavlink.connection.MavlinkLink`
interface but never polls it: the owner calls ``link.poll(now)`` then
``controller.update(now)`` from one timer.
"""
from __future__ import annotations

import enum
import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..core.so3 import is_rotation
from .connection import CommandResult
from .setpoints import (ThrustModel, attitude_thrust_setpoint, body_rates_thrust_setpoint,
                        position_target_setpoint)

__all__ = ['OffboardState', 'OffboardConfig', 'AttitudeCommand', 'BodyRatesCommand',
           'PositionCommand',
           'OffboardController']

_log = logging.getLogger(__name__)


class OffboardState(str, enum.Enum):
    IDLE = 'idle'
    WAITING_FOR_VEHICLE = 'waiting_for_vehicle'
    PRESTREAM = 'prestream'
    REQUESTING_OFFBOARD = 'requesting_offboard'
    ARMING = 'arming'
    ACTIVE = 'active'
    YIELDED = 'yielded'
    LINK_LOST = 'link_lost'
    FAILED = 'failed'
    STOPPED = 'stopped'


_STREAMING = frozenset({OffboardState.PRESTREAM, OffboardState.REQUESTING_OFFBOARD,
                        OffboardState.ARMING, OffboardState.ACTIVE})
_STEP_STATE = {'offboard': OffboardState.REQUESTING_OFFBOARD, 'arm': OffboardState.ARMING}
_RETRYABLE = frozenset({CommandResult.TEMPORARILY_REJECTED, CommandResult.TIMEOUT,
                        CommandResult.FAILED, CommandResult.IN_PROGRESS})


# send_on_update: the periodic stream re-sends the last setpoint after this many periods
# without a send (1.25: a stream at the telemetry rate is never doubled by the timer, and
# a stalled upstream still gets >= 0.8 x setpoint_rate_hz)
KEEPALIVE_PERIODS = 1.25


@dataclass(frozen=True)
class OffboardConfig:
    """Parameters of :class:`OffboardController` (validated on construction).

    Attributes
    ----------
    setpoint_rate_hz : SET_ATTITUDE_TARGET stream rate, Hz (> 2, PX4's minimum; default 50).
    prestream_s : streaming time before the first start-up command, s (default 1).
    order : start-up steps, ``('offboard', 'arm')`` (default, as PX4's MAVROS example) or
        ``('arm', 'offboard')``.
    step_timeout_s : per attempt, time for the command's ACK *and* the HEARTBEAT
        confirming it (PX4 heartbeats at 1 Hz), s.
    step_attempts : attempts per step before FAILED (retries after TEMPORARILY_REJECTED,
        a time-out, or an ACCEPTED that the vehicle's HEARTBEAT never confirms).
    retry_interval_s : pause between attempts, s.
    telemetry_timeout_s : no message from the vehicle for this long → LINK_LOST, s.
    setpoint_max_age_s : a setpoint older than this is not streamed (None: no limit), s.
        If the upstream controller stops, PX4 then fails safe instead of flying a stale
        attitude.
    send_on_update : each new setpoint is sent at once by ``update(now, send_now=True)``
        (the stream then follows the upstream controller, i.e. the telemetry rate); the
        periodic stream only fills gaps: it re-sends the last setpoint when none went out
        for ``KEEPALIVE_PERIODS`` stream periods (default False: a fixed-rate stream).
    """

    setpoint_rate_hz: float = 50.0
    prestream_s: float = 1.0
    order: tuple = ('offboard', 'arm')
    step_timeout_s: float = 3.0
    step_attempts: int = 3
    retry_interval_s: float = 0.5
    telemetry_timeout_s: float = 0.5
    setpoint_max_age_s: float | None = 0.5
    send_on_update: bool = False

    def __post_init__(self):
        if not (math.isfinite(self.setpoint_rate_hz) and self.setpoint_rate_hz > 2.0):
            raise ValueError('setpoint_rate_hz must be finite and > 2 Hz (PX4 needs more than '
                             f'2 Hz), got {self.setpoint_rate_hz!r}')
        for name in ('prestream_s', 'retry_interval_s'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'{name} must be finite and >= 0 (s), got {v!r}')
        for name in ('step_timeout_s', 'telemetry_timeout_s'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f'{name} must be finite and > 0 (s), got {v!r}')
        if self.setpoint_max_age_s is not None and not (self.setpoint_max_age_s > 0.0):
            raise ValueError(f'setpoint_max_age_s must be None or > 0 (s), got {self.setpoint_max_age_s!r}')
        order = tuple(self.order)
        if sorted(order) != ['arm', 'offboard']:
            raise ValueError("order must be ('offboard', 'arm') or ('arm', 'offboard'), "
                             f'got {self.order!r}')
        object.__setattr__(self, 'order', order)
        if not (isinstance(self.step_attempts, int) and self.step_attempts >= 1):
            raise ValueError(f'step_attempts must be an integer >= 1, got {self.step_attempts!r}')


@dataclass(frozen=True)
class AttitudeCommand:
    """Attitude + thrust: R_d (3, 3) body FRD → NED, f (N, along −b3), stamp (s)."""

    R_d: np.ndarray
    f: float
    stamp: float


@dataclass(frozen=True)
class BodyRatesCommand:
    """Body rates + thrust: Omega_d (3,) FRD rad/s, f (N), stamp (s)."""

    Omega_d: np.ndarray
    f: float
    stamp: float


@dataclass(frozen=True)
class PositionCommand:
    """Position, velocity, acceleration (NED, SI) and yaw (rad) for PX4's own position
    controller (the comparison mode), stamp (s)."""

    b: np.ndarray
    v: np.ndarray
    a: np.ndarray
    yaw: float
    stamp: float


class OffboardController:
    """Start OFFBOARD on a PX4 vehicle, stream setpoints, and yield when PX4 takes over.

    Parameters
    ----------
    link : a :class:`~quad_geometric_control.mavlink.connection.MavlinkLink` (or an object
        with its interface: ``vehicle``, ``vehicle_connected``, ``target_system``,
        ``target_component``, ``time_boot_ms(now)``, ``seconds_since_vehicle_message(now)``,
        ``send_setpoint(sp)``, ``set_mode_offboard(callback)``, ``arm(callback)``).
    thrust_model : newtons → PX4 normalised thrust (an attribute: the owner may replace it,
        e.g. with an online hover-thrust estimate).
    config : :class:`OffboardConfig`.
    logger : ``logging.Logger`` (default: this module's).
    on_state_change : optional ``cb(old, new, reason)``.
    health : optional readiness gate (:class:`~.health.VehicleHealth`): the stream starts
        only once it reports ready — pre-arm checks passed, an estimator solution, and (for
        a disarmed vehicle) an estimate that sits still; until then ``reason`` and the log
        say what it waits for.
    """

    def __init__(self, link, thrust_model: ThrustModel, config: OffboardConfig | None = None,
                 logger: logging.Logger | None = None,
                 on_state_change: Callable[[OffboardState, OffboardState, str], None] | None = None,
                 health=None):
        self.link = link
        #: readiness gate (:class:`~.health.VehicleHealth`, or anything with
        #: ``ready(now, still_expected) -> bool`` and ``reason``); None: no gate
        self.health = health
        self._health_logged = None
        self.thrust_model = thrust_model
        self.config = config or OffboardConfig()
        self._log = logger or _log
        self._listeners = [on_state_change] if on_state_change else []
        self.state = OffboardState.IDLE
        self.reason = 'not started'
        self._command: AttitudeCommand | BodyRatesCommand | None = None
        self._period = 1.0 / self.config.setpoint_rate_hz
        self._next_send = -math.inf
        self._stream_started: float | None = None
        self._last_sent: float | None = None
        self._stale_warned = False
        self._sat_warned = -math.inf
        self._steps: list[str] = []
        self._step_handle = None
        self._step_attempt = 0
        self._step_deadline = math.inf
        self._step_retry_at: float | None = None
        self._achieved: set[str] = set()
        self._now = 0.0
        self._wait_logged = -math.inf
        #: SET_ATTITUDE_TARGET messages sent, and how many had a clamped thrust.
        self.setpoints_sent = 0
        self.thrust_saturations = 0
        self._send_times: deque[float] = deque(maxlen=256)
        #: (time sent, normalised thrust) of the recent setpoints
        self.thrust_sent: deque[tuple] = deque(maxlen=256)

    # ------------------------------------------------------------------ setpoints
    def set_attitude(self, R_d, f: float, now: float) -> None:
        """New attitude + thrust setpoint (R_d body FRD → NED, f in N, time ``now``).

        A bad input raises ValueError naming it; the previous setpoint is kept.
        """
        R = np.array(R_d, dtype=float)
        if R.shape != (3, 3) or not is_rotation(R, tol=1e-6):
            raise ValueError(f'R_d must be a 3x3 rotation (body FRD -> NED), got {R.tolist()}')
        f = float(f)
        if not math.isfinite(f):
            raise ValueError(f'f must be finite (N), got {f}')
        self._command = AttitudeCommand(R, f, float(now))

    def set_body_rates(self, Omega_d_frd, f: float, now: float) -> None:
        """New body-rates + thrust setpoint (FRD rad/s, N, time ``now``)."""
        w = np.array(Omega_d_frd, dtype=float)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f'Omega_d_frd must be a finite 3-vector (rad/s), got {w.tolist()}')
        f = float(f)
        if not math.isfinite(f):
            raise ValueError(f'f must be finite (N), got {f}')
        self._command = BodyRatesCommand(w, f, float(now))

    def set_position(self, b, v, a, yaw: float, now: float) -> None:
        """New position target for PX4's position controller (NED b, v, a; yaw rad)."""
        vals = [np.array(x, dtype=float) for x in (b, v, a)]
        for name, x in zip(('b', 'v', 'a'), vals):
            if x.shape != (3,) or not np.all(np.isfinite(x)):
                raise ValueError(f'{name} must be a finite NED 3-vector, got {x.tolist()}')
        if not math.isfinite(float(yaw)):
            raise ValueError(f'yaw must be finite (rad), got {yaw}')
        self._command = PositionCommand(*vals, float(yaw), float(now))

    @property
    def command(self):
        return self._command

    # ------------------------------------------------------------------ requests
    def start(self, now: float) -> None:
        """Begin: wait for the vehicle, pre-stream, request OFFBOARD and arm."""
        if self.state not in (OffboardState.IDLE, OffboardState.STOPPED):
            raise RuntimeError(f'start() in state {self.state.value}; use resume()')
        self._begin(now, 'start requested')

    def resume(self, now: float) -> None:
        """Explicit request to go through the start-up sequence again (after YIELDED,
        FAILED, LINK_LOST or STOPPED). This *does* re-request OFFBOARD and re-arm."""
        if self.state in (OffboardState.IDLE,) or self.state in _STREAMING \
                or self.state == OffboardState.WAITING_FOR_VEHICLE:
            raise RuntimeError(f'resume() in state {self.state.value}')
        self._begin(now, 'resume requested')

    def stop(self, now: float, reason: str = 'stop requested') -> None:
        """Stop streaming (does not disarm or change the vehicle's mode)."""
        self._now = float(now)
        self._cancel_step()
        self._transition(OffboardState.STOPPED, reason, logging.INFO)

    def _begin(self, now, reason):
        self._now = float(now)
        self._achieved.clear()
        self._stream_started = None
        self._stale_warned = False
        self._transition(OffboardState.WAITING_FOR_VEHICLE, reason, logging.INFO)

    # ------------------------------------------------------------------ main update
    def update(self, now: float, send_now: bool = False) -> OffboardState:
        """Advance the state machine and stream a setpoint if one is due. Returns the state.

        ``send_now``: send the current setpoint at once if streaming (a new setpoint has
        just arrived); the next periodic send is then a full period later, so the stream
        rate is a minimum rate."""
        now = float(now)
        self._now = now
        st = self.state
        link = self.link
        age = link.seconds_since_vehicle_message(now)
        link_ok = age <= self.config.telemetry_timeout_s and link.vehicle is not None

        if st == OffboardState.LINK_LOST:
            if link_ok and link.vehicle_connected:
                hb = link.vehicle
                self._transition(OffboardState.YIELDED,
                                 f'link returned (vehicle in {hb.mode.name}, '
                                 f'{"armed" if hb.armed else "disarmed"}); call resume() to '
                                 're-enter OFFBOARD', logging.WARNING)
            return self.state

        if st in _STREAMING and not link_ok:
            self._cancel_step()
            self._transition(OffboardState.LINK_LOST,
                             f'no message from the vehicle for {age:.2f} s '
                             f'(> {self.config.telemetry_timeout_s} s): setpoints stopped',
                             logging.ERROR)
            return self.state

        if st == OffboardState.WAITING_FOR_VEHICLE:
            healthy = True
            if link_ok and link.vehicle_connected and self.health is not None:
                hb = link.vehicle
                healthy = self.health.ready(now, still_expected=not hb.armed,
                                            in_offboard=hb.in_offboard and not hb.armed)
                kind = self.health.reason.split(':')[0]     # the check, not its numbers
                if not healthy and (kind != self._health_logged
                                    or now - self._wait_logged >= 5.0):
                    self._health_logged = kind
                    self._wait_logged = now
                    self.reason = self.health.reason
                    self._log.info('offboard: %s', self.health.reason)
            if link_ok and link.vehicle_connected and healthy and self._fresh(now):
                self._transition(OffboardState.PRESTREAM,
                                 f'vehicle {link.target_system}/{link.target_component} in '
                                 f'{link.vehicle.mode.name}; streaming setpoints for '
                                 f'{self.config.prestream_s} s before requesting OFFBOARD',
                                 logging.INFO)
                self._stream_started = None
                self._next_send = -math.inf
            elif healthy and now - self._wait_logged >= 5.0:
                self._wait_logged = now
                why = ('no vehicle heartbeat' if not (link_ok and link.vehicle_connected)
                       else 'no fresh setpoint')
                stats = getattr(link, 'stats', None)
                if why == 'no vehicle heartbeat' and stats is not None and stats.rx_bytes == 0:
                    why = (f'nothing received on {link.url}: is the vehicle running and '
                           'sending here? PX4 sends to the first address that talked to its '
                           'port (14580 + instance) and keeps it: if another program did, '
                           'restart PX4 or give that program other ports')
                self._log.info('offboard: waiting (%s)', why)
            if self.state != OffboardState.PRESTREAM:
                return self.state

        if self.state not in _STREAMING:
            return self.state

        self._stream(now, send_now)
        hb = link.vehicle

        if self.state == OffboardState.PRESTREAM:
            if (self._stream_started is not None and self._last_sent is not None
                    and now - self._stream_started >= self.config.prestream_s
                    and now - self._last_sent <= 2.0 * self._period):
                self._steps = list(self.config.order)
                self._next_step(now)
            return self.state

        # a step already achieved being undone is the pilot or a failsafe taking over
        if 'offboard' in self._achieved and not hb.in_offboard:
            self._yield(f'vehicle left OFFBOARD (now {hb.mode.name})')
            return self.state
        if 'arm' in self._achieved and not hb.armed:
            self._yield(f'vehicle disarmed (mode {hb.mode.name})')
            return self.state

        if self.state == OffboardState.ACTIVE:
            return self.state
        self._run_step(now, hb)
        return self.state

    # ------------------------------------------------------------------ steps
    def _satisfied(self, step: str, hb) -> bool:
        return hb.in_offboard if step == 'offboard' else hb.armed

    def _next_step(self, now: float) -> None:
        while self._steps:
            step = self._steps[0]
            self._transition(_STEP_STATE[step], 'requesting OFFBOARD' if step == 'offboard'
                             else 'arming', logging.INFO)
            if self._satisfied(step, self.link.vehicle):
                self._log.info('offboard: %s already satisfied', step)
                self._achieved.add(step)
                self._steps.pop(0)
                continue
            self._step_attempt = 0
            self._send_step(now)
            return
        self._transition(OffboardState.ACTIVE, 'vehicle armed in OFFBOARD; streaming', logging.INFO)

    def _send_step(self, now: float) -> None:
        step = self._steps[0]
        self._step_attempt += 1
        self._step_retry_at = None
        self._step_deadline = now + self.config.step_timeout_s
        send = self.link.set_mode_offboard if step == 'offboard' else self.link.arm
        self._step_handle = send()

    def _run_step(self, now: float, hb) -> None:
        step = self._steps[0]
        if self._satisfied(step, hb):
            self._log.info('offboard: %s confirmed by HEARTBEAT (attempt %d)', step,
                           self._step_attempt)
            self._achieved.add(step)
            self._steps.pop(0)
            self._step_handle = None
            self._next_step(now)
            return
        if self._step_retry_at is not None:
            if now >= self._step_retry_at:
                self._send_step(now)
            return
        h = self._step_handle
        failure = None
        if h is not None and h.done and not h.accepted:
            failure = f'{h.name} answered {h.result.name}'
            said = [text for t, _, text in getattr(self.link, 'statustexts', ())
                    if t >= h.created]
            if said:                   # PX4 says why only in STATUSTEXT (gcs_heartbeat)
                failure += f" (vehicle: {'; '.join(said)})"
            if h.result not in _RETRYABLE:
                self._fail(step, failure)
                return
        elif now >= self._step_deadline:
            failure = (f'{h.name} ACCEPTED but the vehicle is still in {hb.mode.name} '
                       f'({"armed" if hb.armed else "disarmed"}) after '
                       f'{self.config.step_timeout_s} s' if h is not None and h.accepted
                       else f'{step}: no result within {self.config.step_timeout_s} s')
        if failure is None:
            return
        if self._step_attempt >= self.config.step_attempts:
            self._fail(step, failure)
            return
        self._log.warning('offboard: %s (attempt %d/%d); retrying in %.2f s', failure,
                          self._step_attempt, self.config.step_attempts,
                          self.config.retry_interval_s)
        if h is not None and not h.done:
            self.link.cancel(h)
        self._step_retry_at = now + self.config.retry_interval_s

    def _fail(self, step: str, why: str) -> None:
        self._cancel_step()
        self._transition(OffboardState.FAILED, f'{step} failed after {self._step_attempt} '
                         f'attempt(s): {why}; setpoints stopped', logging.ERROR)

    def _yield(self, why: str) -> None:
        self._cancel_step()
        self._transition(OffboardState.YIELDED, f'{why}: not fighting it, setpoints stopped; '
                         'call resume() to re-enter OFFBOARD', logging.WARNING)

    def _cancel_step(self) -> None:
        h = self._step_handle
        if h is not None and not h.done and hasattr(self.link, 'cancel'):
            self.link.cancel(h)
        self._step_handle = None
        self._steps = []
        self._step_retry_at = None

    # ------------------------------------------------------------------ streaming
    def _fresh(self, now: float) -> bool:
        c = self._command
        if c is None:
            return False
        max_age = self.config.setpoint_max_age_s
        return max_age is None or now - c.stamp <= max_age

    def _stream(self, now: float, send_now: bool = False) -> None:
        # Deadline scheduling with a 20 % early window: a timer at the stream rate sends
        # on every tick despite jitter; a faster timer still sends at the stream rate.
        if send_now and self.config.send_on_update:
            pass                                       # a new setpoint: out at once
        elif self.config.send_on_update and self._last_sent is not None:
            if now < self._last_sent + KEEPALIVE_PERIODS * self._period:
                return                                 # the upstream keeps the stream
        elif now < self._next_send - 0.2 * self._period:
            return
        else:
            self._next_send = max(self._next_send + self._period, now)
        if not self._fresh(now):
            if not self._stale_warned:
                self._stale_warned = True
                c = self._command
                self._log.warning('offboard: %s; not streaming (PX4 leaves OFFBOARD after '
                                  'COM_OF_LOSS_T without setpoints)',
                                  'no setpoint' if c is None else
                                  f'setpoint is {now - c.stamp:.2f} s old')
            return
        self._stale_warned = False
        link = self.link
        c = self._command
        kw = dict(target_system=link.target_system, target_component=link.target_component,
                  time_boot_ms=link.time_boot_ms(now))
        if isinstance(c, AttitudeCommand):
            sp = attitude_thrust_setpoint(c.R_d, c.f, self.thrust_model, **kw)
        elif isinstance(c, PositionCommand):
            sp = position_target_setpoint(c.b, c.v, c.a, c.yaw, **kw)
        else:
            sp = body_rates_thrust_setpoint(c.Omega_d, c.f, self.thrust_model, **kw)
        if sp.thrust_saturated:
            self.thrust_saturations += 1
            if now - self._sat_warned > 1.0:
                self._sat_warned = now
                self._log.warning('offboard: thrust %.2f N outside [0, %.2f] N, clamped to %.3f',
                                  c.f, self.thrust_model.f_max, sp.thrust)
        link.send_setpoint(sp)
        self.setpoints_sent += 1
        self._send_times.append(now)
        if not math.isnan(sp.thrust):
            self.thrust_sent.append((now, sp.thrust))
        self._last_sent = now
        if self._stream_started is None:
            self._stream_started = now

    @property
    def streaming(self) -> bool:
        """True while the controller is in a state that streams setpoints."""
        return self.state in _STREAMING

    def measured_rate_hz(self) -> float:
        """Mean setpoint rate over the last (up to 256) sends, Hz (0 if fewer than 2)."""
        t = self._send_times
        if len(t) < 2 or t[-1] <= t[0]:
            return 0.0
        return (len(t) - 1) / (t[-1] - t[0])

    # ------------------------------------------------------------------ transitions
    def add_state_listener(self, cb: Callable[[OffboardState, OffboardState, str], None]) -> None:
        self._listeners.append(cb)

    def _transition(self, new: OffboardState, reason: str, level: int) -> None:
        old = self.state
        self.state = new
        self.reason = reason
        if old != new:
            self._log.log(level, 'offboard: %s -> %s: %s', old.value, new.value, reason)
            for cb in self._listeners:
                cb(old, new, reason)
