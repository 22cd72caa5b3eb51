"""The bridge's run on the ROS-free layer: a PX4 offboard flight driven by attitude targets.

:class:`BridgeRun` owns the :class:`~.connection.MavlinkLink` and the
:class:`~.offboard.OffboardController` and adds what a *run* needs: the flight's
``duration`` counted only while ACTIVE in OFFBOARD, the end action confirmed by the
vehicle, an early end (exit status 3, no mode request) when the pilot or a failsafe takes
the vehicle, the operator's start/resume/stop requests, the telemetry-to-setpoint latency
and the statistics. ``ros/mavlink_bridge_node.py`` wraps it in a node (parameters, topics,
services, timers); everything here runs and is tested without ROS.

Exit statuses: 0 the run completed (end action confirmed), 2 the link could not be opened,
3 the flight did not run its duration (see the log), 4 flown but the end action was not
confirmed within :data:`END_CONFIRM_S`.
"""
from __future__ import annotations

import json
import math
import select
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.laws.attitude import AttitudeGains, kinematic_rate_command
from ..core.laws.position import thrust_magnitude
from ..core.metrics import latency_stats
from ..core.so3 import exp_so3
from ..core.params import ParameterError
from ..core.thrust import ThrustCurve
from ..core.velocity_filter import ConsistentVelocity
from . import px4
from .connection import MavlinkLink
from .health import HealthConfig, VehicleHealth
from .offboard import OffboardConfig, OffboardController, OffboardState
from .setpoints import ThrustModel
from .thrust_calibration import ThrustCalibration
from .timesync import VehicleClock

END_CONFIRM_S = 3.0         # wait for the HEARTBEAT confirming end_action
EXIT_LINK = 2               # the link could not be opened
EXIT_NOT_COMPLETED = 3      # the flight did not run its duration (see the log)
EXIT_END_UNCONFIRMED = 4    # flown, but end_action not confirmed by the vehicle
END_ACTIONS = {'hold': px4.HOLD, 'land': px4.LAND, 'none': None}
LATENCY_SAMPLES = 100_000   # latencies kept for the statistics (~30 min at 50 Hz)
STAMPS_KEPT = 256           # odom stamps remembered for matching targets to telemetry


@dataclass(frozen=True)
class BridgeConfig:
    """The bridge's parameters (schema group ``mavlink_bridge`` of ``core/params.py``,
    plus ``vehicle.mass``, ``vehicle.gravity`` and the attitude law's K, kappa, p)."""

    url: str
    mode: str
    setpoint_rate_hz: float
    thrust_model: ThrustModel
    mass: float
    g: float
    gains: AttitudeGains
    signing_key_file: str | None
    autostart: bool
    send_on_update: bool
    duration: float
    end_mode: object
    stats_file: str
    start_timeout_s: float
    curve: ThrustCurve
    hover_thrust: float
    hover_thrust_from_vehicle: bool
    hover_thrust_estimate: bool
    wait_for_health: bool
    settle_s: float
    odom_clock: str
    velocity_filter_hz: float = 0.0
    attitude_lead_s: float = 0.0
    velocity_filter_max_accel: float = 8.0
    gcs_heartbeat: bool = True

    @classmethod
    def from_values(cls, v: dict) -> 'BridgeConfig':
        """From the node's validated parameter values; ParameterError when the thrust
        model cannot be made from them."""
        m, g = v['vehicle.mass'], v['vehicle.gravity']
        try:
            curve = ThrustCurve(v['thrust_curve'], k=v['thrust_curve_k'],
                                omega_min=v['thrust_curve_omega'][0],
                                omega_max=v['thrust_curve_omega'][1])
        except ValueError as exc:
            raise ParameterError(f'thrust_curve: {exc}') from None
        try:
            thrust = (ThrustModel.linear(v['thrust_max_N'], curve)
                      if v['thrust_model'] == 'linear'
                      else ThrustModel.from_hover_thrust(v['hover_thrust'], m, g, curve))
        except ValueError as exc:
            raise ParameterError(f'thrust_model: {exc}') from None
        return cls(url=v['url'], mode=v['mode'], setpoint_rate_hz=v['setpoint_rate_hz'],
                   thrust_model=thrust, mass=m, g=g,
                   gains=AttitudeGains(K=tuple(v['K']), kappa=v['kappa'], p=v['p']),
                   signing_key_file=v['signing_key_file'] or None, autostart=v['autostart'],
                   send_on_update=v['send_on_update'], duration=v['duration'],
                   end_mode=END_ACTIONS[v['end_action']], stats_file=v['stats_file'],
                   start_timeout_s=v['start_timeout_s'], curve=curve,
                   hover_thrust=v['hover_thrust'],
                   hover_thrust_from_vehicle=v['hover_thrust_from_vehicle'],
                   hover_thrust_estimate=v['hover_thrust_estimate'],
                   wait_for_health=v['wait_for_health'], settle_s=v['settle_s'],
                   odom_clock=v['odom_clock'], velocity_filter_hz=v['velocity_filter_hz'],
                   attitude_lead_s=v['attitude_lead_s'],
                   velocity_filter_max_accel=v['velocity_filter_max_accel'],
                   gcs_heartbeat=v['gcs_heartbeat'])


def setpoint_of_target(target, R, mode: str, gains: AttitudeGains, lead_s: float = 0.0):
    """What PX4 gets for an attitude target and the latest attitude R (NED/FRD):
    ('attitude', R_d, f) or ('body_rates', Ω, f), f = e3ᵀRᵀφ̄_c (eq. 18, unclamped) and
    Ω = QᵀΩ_d − κ z_K(Q), Q = R_dᵀR (the kinematic stage of eq. 32).

    ``lead_s`` τ > 0 (``attitude_lead_s``, our addition; attitude mode only): R_d is sent
    carried τ ahead along the target's own derivatives, R_d exp((τ Ω_d + ½ τ² Ω̇_d)^), the
    attitude it asks for τ from now. PX4's attitude and rate loops (with SIH's 50 ms
    motors) follow a thrust axis ~0.15 s late; leading by that lag puts the thrust where
    eq. (17) wants it now. Body rates are computed from the attitude measured now and
    carry Ω_d themselves: no lead there."""
    f = thrust_magnitude(target.phi_c, R, 0.0, math.inf)
    if mode == 'attitude':
        R_d = target.R_d
        if lead_s > 0.0:
            R_d = R_d @ exp_so3(lead_s * np.asarray(target.Omega_d, float)
                                + (0.5 * lead_s * lead_s) * np.asarray(target.dOmega_d, float))
        return 'attitude', R_d, f
    Q = target.R_d.T @ R
    return 'body_rates', kinematic_rate_command(Q, np.asarray(target.Omega_d, float), gains), f


class SocketWatcher:
    """A thread that calls ``wake()`` when ``fd`` is readable, then waits for
    :meth:`idle` before watching again (it only waits and signals: the link is read by
    the caller's thread alone). ``woke_at`` is the monotonic time of the data's arrival."""

    def __init__(self, fd: int, wake: Callable[[], None]):
        self.woke_at: float | None = None
        self._wake = wake
        self._stop = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._thread = threading.Thread(target=self._watch, args=(fd,), daemon=True,
                                        name='mavlink-rx')
        self._thread.start()

    def _watch(self, fd: int) -> None:
        while not self._stop.is_set():
            if not self._idle.wait(0.1):
                continue
            try:
                readable, _, _ = select.select([fd], [], [], 0.1)
            except (OSError, ValueError):   # closed under us: shutting down
                return
            if readable and not self._stop.is_set():
                self._idle.clear()
                self.woke_at = time.monotonic()
                self._wake()

    def idle(self) -> None:
        self._idle.set()

    def close(self) -> None:
        self._stop.set()
        self._idle.set()
        self._thread.join(timeout=1.0)


class LogLines:
    """``logging.Logger``-like front of a logger that has ``info``/``warning``/``error``
    of one finished line (the node's), so that what the link, the offboard controller and
    the thrust calibration log (e.g. what the start waits for) is in the node's log."""

    def __init__(self, lines):
        self._lines = lines

    def log(self, level: int, msg: str, *args) -> None:
        text = msg % args if args else msg
        # one call site per severity: rclpy's logger refuses a second severity at one site
        if level >= 40:
            self._lines.error(text)
        elif level >= 30:
            self._lines.warning(text)
        elif level >= 20:
            self._lines.info(text)

    def debug(self, msg, *args):
        pass

    def info(self, msg, *args):
        self.log(20, msg, *args)

    def warning(self, msg, *args):
        self.log(30, msg, *args)

    def error(self, msg, *args):
        self.log(40, msg, *args)


class BridgeRun:
    """One bridge run (see the module docstring). ``log`` has ``info``/``warning``/
    ``error``; ``on_finish(status)`` is called once when the run is over (the node then
    exits after a moment for what is in flight); ``on_state(state)`` at every change of
    the offboard state (the node publishes it: ``offboard_state``)."""

    def __init__(self, config: BridgeConfig, log, on_finish: Callable[[int], None],
                 on_state: Callable[[OffboardState], None] = lambda state: None):
        self.config = config
        self.log = LogLines(log)
        self._on_finish = on_finish
        self._on_state = on_state
        self.exit_status = 0
        self.link = MavlinkLink(config.url, signing_key_file=config.signing_key_file,
                                gcs_heartbeat=config.gcs_heartbeat, clock=time.monotonic,
                                logger=self.log)
        self.health = (VehicleHealth(HealthConfig(settle_s=config.settle_s)).attach(self.link)
                       if config.wait_for_health else None)
        self.ctl = OffboardController(self.link, config.thrust_model,
                                      OffboardConfig(setpoint_rate_hz=config.setpoint_rate_hz,
                                                     send_on_update=config.send_on_update),
                                      on_state_change=self._on_state_change,
                                      health=self.health, logger=self.log)
        self.thrust_cal = None
        if config.thrust_model.kind == 'hover' and config.mode != 'position':
            self.thrust_cal = ThrustCalibration(   # (position: PX4 sets its own thrust)
                self.ctl, self.link, config.mass, config.g, config.hover_thrust, config.curve,
                read_vehicle_param=config.hover_thrust_from_vehicle,
                estimate=config.hover_thrust_estimate, logger=self.log)
        #: the odometry's velocity made consistent with its position (None: as received)
        self.velocity_filter = (ConsistentVelocity(config.velocity_filter_hz,
                                                   max_accel=config.velocity_filter_max_accel)
                                if config.velocity_filter_hz > 0.0 else None)
        #: odom stamps on the vehicle's clock (odom_clock vehicle), else receipt time
        self.vclock = VehicleClock() if config.odom_clock == 'vehicle' else None
        self._latest_odom: tuple | None = None     # (stamp ns, monotonic when published)
        # a target older than the controller streams a setpoint is not taken at all
        self.max_target_age_s = self.ctl.config.setpoint_max_age_s or math.inf
        self.targets_rejected = self.targets_received = self.telemetry_samples = 0
        # odom stamp → (telemetry receipt, odom published), link clock
        self._rx_of_stamp: OrderedDict[int, tuple] = OrderedDict()
        self._pending_rx: tuple | None = None
        self._sent_seen = 0
        #: per target: (receipt → odom out, odom out → target in, target in → setpoint
        #: sent), s; their sum is the telemetry-to-setpoint latency
        self.latencies_s: deque[tuple] = deque(maxlen=LATENCY_SAMPLES)
        self._opened_at: float | None = None
        self._active_since: float | None = None
        self._active_s = 0.0            # time ACTIVE so far (closed intervals)
        self.ending = False             # the flight is over: no more setpoints or services
        self._end_deadline: float | None = None
        self.finished = False

    # ------------------------------------------------------------------ life cycle
    def open(self, now: float) -> bool:
        """Open the link and (``autostart``) start the sequence; False if it cannot open."""
        try:
            self.link.open(now)
        except OSError as exc:
            self.log.error(f'cannot open {self.link.url}: {exc}')
            self.finish(EXIT_LINK, f'cannot open {self.link.url}')
            return False
        self._opened_at = now       # (the link logs that it is open)
        if self.config.autostart:
            self.ctl.start(now)
        return True

    def service(self, now: float) -> None:
        """Read the link, advance the controller, check the run."""
        if not self.link.is_open or self.finished:
            return
        self.link.poll(now)
        self.ctl.update(now)
        self._account_sends()
        if self.config.duration > 0.0:
            self._check_run(time.monotonic())

    def active_s(self, now: float) -> float:
        """Time spent ACTIVE in OFFBOARD so far, s."""
        return self._active_s + (now - self._active_since if self._active_since else 0.0)

    def _check_run(self, now: float) -> None:
        """``duration`` > 0: end the flight on time, early on trouble, and confirm."""
        cfg = self.config
        if self._end_deadline is not None:             # waiting for end_action's HEARTBEAT
            hb = self.link.vehicle
            if hb is not None and hb.mode == cfg.end_mode:
                self.log.info(f'vehicle confirmed {cfg.end_mode.name}')
                self.finish(0, f'duration {cfg.duration:g} s flown')
            elif now >= self._end_deadline:
                self.log.warning(f'vehicle did not confirm {cfg.end_mode.name} within '
                                 f'{END_CONFIRM_S:g} s (now '
                                 f'{hb.mode.name if hb else "no heartbeat"})')
                self.finish(EXIT_END_UNCONFIRMED, 'end_action unconfirmed')
            return
        if self.ending:
            return
        st = self.ctl.state
        if st == OffboardState.ACTIVE and self.active_s(now) >= cfg.duration:
            self._end_flight(now)
        elif st in (OffboardState.YIELDED, OffboardState.FAILED, OffboardState.LINK_LOST):
            # the pilot or a failsafe has the vehicle, or we never got it: no mode request
            self.finish(EXIT_NOT_COMPLETED, f'run did not complete: {st.value} '
                                            f'({self.ctl.reason})')
        elif self._active_since is None and self._active_s == 0.0 and cfg.start_timeout_s \
                and self._opened_at is not None and now - self._opened_at > cfg.start_timeout_s:
            self.finish(EXIT_NOT_COMPLETED, f'not ACTIVE within start_timeout_s = '
                                            f'{cfg.start_timeout_s:g} s ({st.value}: '
                                            f'{self.ctl.reason})')

    def _end_flight(self, now: float) -> None:
        """The duration is flown (the vehicle is ours, ACTIVE): stop, ask end_action."""
        self.ending = True
        self.ctl.stop(now, f'duration {self.config.duration:g} s reached')
        if self.config.end_mode is None:
            self.finish(0, f'duration {self.config.duration:g} s flown')
            return
        self.link.set_mode(self.config.end_mode)
        self.log.info(f'requested {self.config.end_mode.name}')
        self._end_deadline = now + END_CONFIRM_S

    def finish(self, status: int, reason: str) -> None:
        """The run is over with ``status``: stop streaming, log, tell the node (once)."""
        if self.finished:
            return
        self.finished = self.ending = True
        self._end_deadline = None
        self.exit_status = status
        if self.ctl.streaming:
            self.ctl.stop(time.monotonic(), reason)
        (self.log.info if status == 0 else self.log.error)(
            f'{reason}; exiting with status {status}. {self.stats_line()}')
        self._on_finish(status)

    def close(self) -> None:
        """Stop the vehicle stream (if any), close the link, write the statistics."""
        if self.link.is_open:
            if self.ctl.state not in (OffboardState.IDLE, OffboardState.STOPPED):
                self.ctl.stop(time.monotonic(), 'node shutdown')
            self.link.close()
        self.write_stats()

    # ------------------------------------------------------------------ operator requests
    def request(self, what: str, now: float) -> tuple[bool, str]:
        """'start', 'resume' or 'stop' from the operator: (success, message)."""
        if not self.link.is_open:
            return False, 'MAVLink link not open'
        if self.ending:
            return False, 'the run is ending'
        try:
            if what == 'stop':
                if not self.ctl.streaming:
                    raise RuntimeError(f'stop() in state {self.ctl.state.value}: not streaming')
                self.ctl.stop(now, 'stop requested over ~/stop')
            else:
                getattr(self.ctl, what)(now)
        except RuntimeError as exc:       # not allowed in this state: say which
            return False, str(exc)
        self.log.info(f'{what} requested over ~/{what}')
        return True, f'{what}: now {self.ctl.state.value}'

    # ------------------------------------------------------------------ data
    def odom_state(self, sample):
        """The state published as ``odom`` for a telemetry sample: the estimator's, with
        the velocity through :attr:`velocity_filter` when one is configured."""
        if self.velocity_filter is None:
            return sample.state
        return self.velocity_filter.filter(sample.state)

    def odom_stamp(self, sample, now_ns: int) -> int:
        """The odom stamp of a telemetry sample received at ``now_ns`` (wall clock): that,
        or with ``odom_clock`` vehicle the sample's vehicle time placed at the local epoch."""
        if self.vclock is None:
            return now_ns
        return int(round(self.vclock.stamp(sample.state.t, now_ns * 1e-9) * 1e9))

    def odom_now_ns(self, wall_ns: int) -> int:
        """"Now" on the odom clock: the newest odom's stamp plus the time since it went
        out (the vehicle's clock may run at another rate than ours); ``wall_ns`` before
        any odom."""
        if self._latest_odom is None:
            return wall_ns
        stamp, t_pub = self._latest_odom
        return stamp + int((time.monotonic() - t_pub) * 1e9)

    def note_odom(self, stamp_ns: int, t_received: float) -> None:
        """Telemetry published as odom stamped ``stamp_ns`` (for the latency)."""
        self.telemetry_samples += 1
        self._latest_odom = (stamp_ns, time.monotonic())
        self._rx_of_stamp[stamp_ns] = (t_received, time.monotonic())
        if len(self._rx_of_stamp) > STAMPS_KEPT:
            self._rx_of_stamp.popitem(last=False)

    def _admit(self, value, stamp_ns: int, now_ns: int) -> tuple[float | None, str | None]:
        """Count an input and check it: (its age in s, None) when it is to be taken, else
        (None, why) — why None before any telemetry (nothing is taken then), else the
        conversion's error or a stamp beyond the age limit (both counted rejected)."""
        self.targets_received += 1
        if self.link.latest is None:
            return None, None
        if isinstance(value, Exception):
            self.targets_rejected += 1
            return None, str(value)
        age = (now_ns - stamp_ns) * 1e-9
        if -self.max_target_age_s <= age <= self.max_target_age_s:
            return age, None
        self.targets_rejected += 1
        return None, (f'its stamp is {age:+.3f} s from now (beyond ±{self.max_target_age_s} s: '
                      'stale, replayed or on another clock)')

    def _sent_for(self, stamp_ns: int, t_in: float, now: float) -> None:
        seen = self._rx_of_stamp.pop(stamp_ns, None)
        if seen is not None:
            self._pending_rx = (seen[0], seen[1], t_in)
        if self.config.send_on_update and not self.ending:
            self.ctl.update(now, send_now=True)
        self._account_sends()

    def on_reference(self, ref, stamp_ns: int, now_ns: int, t_in: float) -> str | None:
        """``mode: position`` (the comparison with PX4's own controller, not our law):
        guidance's reference (a FlatOutput, or the exception its conversion raised) as
        SET_POSITION_TARGET_LOCAL_NED with velocity and acceleration feed-forward. The
        same checks and return as :meth:`on_target`."""
        age, why = self._admit(ref, stamp_ns, now_ns)
        if age is None:
            return why
        now = time.monotonic()
        try:
            self.ctl.set_position(ref.b, ref.v, ref.a, 0.0 if ref.yaw is None else ref.yaw,
                                  now - max(age, 0.0))
        except ValueError as exc:
            self.targets_rejected += 1
            return str(exc)
        self._sent_for(stamp_ns, t_in, now)
        return None

    def on_target(self, target, stamp_ns: int, now_ns: int, t_in: float) -> str | None:
        """An attitude target (or the exception its conversion raised) stamped
        ``stamp_ns`` arrived at ``now_ns`` (the odom clock: :meth:`odom_now_ns`) and
        monotonic ``t_in``:
        hand its setpoint to the controller. Returns why it was not taken (invalid,
        stale, replayed, on another clock), or None. Nothing is taken before telemetry."""
        age, why = self._admit(target, stamp_ns, now_ns)
        if age is None:
            return why
        kind, value, f = setpoint_of_target(target, self.link.latest.state.R, self.config.mode,
                                            self.config.gains, self.config.attitude_lead_s)
        now = time.monotonic()
        born = now - max(age, 0.0)      # the setpoint's age counts from its stamp
        (self.ctl.set_attitude if kind == 'attitude' else self.ctl.set_body_rates)(value, f, born)
        self._sent_for(stamp_ns, t_in, now)
        return None

    def _account_sends(self) -> None:
        """A setpoint went out: if it carries a target not yet counted, its latency."""
        if self.ctl.setpoints_sent != self._sent_seen:
            self._sent_seen = self.ctl.setpoints_sent
            if self._pending_rx is not None:
                t_rx, t_pub, t_in = self._pending_rx
                self.latencies_s.append((t_pub - t_rx, t_in - t_pub, time.monotonic() - t_in))
                self._pending_rx = None

    def _on_state_change(self, old, new, reason) -> None:
        self._on_state(new)         # (the offboard controller logs the transition)
        now = time.monotonic()
        if new == OffboardState.ACTIVE and self._active_since is None:
            self._active_since = now
        elif old == OffboardState.ACTIVE and new != OffboardState.ACTIVE \
                and self._active_since is not None:
            self._active_s += now - self._active_since
            self._active_since = None

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict:
        parts = np.array(self.latencies_s).reshape(-1, 3) * 1e3
        lat = parts.sum(axis=1)
        out = {'mode': self.config.mode, 'state': self.ctl.state.value,
               'setpoints_sent': self.ctl.setpoints_sent,
               'setpoint_rate_hz_recent': round(self.ctl.measured_rate_hz(), 2),
               'active_s': round(self.active_s(time.monotonic()), 3),
               'thrust_saturations': self.ctl.thrust_saturations,
               'telemetry_samples': self.telemetry_samples,
               'targets_received': self.targets_received,
               'targets_rejected': self.targets_rejected,
               'latency_samples': int(lat.size), 'send_on_update': self.config.send_on_update,
               'link_rx': self.link.receive_counters()}
        if self.health is not None:
            out['health'] = self.health.summary()
        if self.thrust_cal is not None:
            out['thrust'] = self.thrust_cal.summary()
        if self.vclock is not None:
            out['odom_clock_anchors'] = self.vclock.anchors
        if self.velocity_filter is not None:
            out['velocity_filter'] = {
                'corner_hz': self.config.velocity_filter_hz,
                'correction_ned_m_s': [round(float(x), 4) for x in self.velocity_filter.delta],
                'resets': self.velocity_filter.resets, 'held': self.velocity_filter.held}
        out.update({k: round(v, 3) for k, v in latency_stats(lat).items()})
        if lat.size:
            # where it goes (medians): the bridge's receive path, the ROS chain out and
            # back (guidance, position_control: 3 hops), the bridge's send path
            out['latency_median_parts_ms'] = {
                k: round(float(v), 3) for k, v in zip(
                    ('receipt_to_odom', 'odom_to_target', 'target_to_setpoint'),
                    np.median(parts, axis=0))}
        return out

    def stats_line(self) -> str:
        s = self.stats()
        lat = (f"telemetry-to-setpoint latency median {s['latency_median_ms']:.2f} ms, "
               f"p99 {s['latency_p99_ms']:.2f} ms over {s['latency_samples']} targets"
               if s['latency_samples'] else 'no telemetry-to-setpoint latency sample')
        return (f"{s['setpoints_sent']} setpoints, recent rate "
                f"{s['setpoint_rate_hz_recent']:.1f} Hz; {lat}")

    def write_stats(self) -> None:
        if not self.config.stats_file:
            return
        try:
            Path(self.config.stats_file).write_text(json.dumps(self.stats()) + '\n')
        except OSError as exc:
            self.log.error(f'cannot write {self.config.stats_file}: {exc}')
