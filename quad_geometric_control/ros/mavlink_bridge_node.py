"""ROS bridge to a PX4 vehicle over MAVLink: ``attitude_target`` in, ``odom`` out.

A thin node on the ROS-free layer in :mod:`quad_geometric_control.mavlink`:

* a :class:`MavlinkLink` to the vehicle (``url``), opened in a one-shot timer after
  construction (no network I/O in the constructor);
* an :class:`OffboardController` that pre-streams, requests OFFBOARD, arms
  (``autostart``) and streams SET_ATTITUDE_TARGET at ``setpoint_rate_hz``;
* a steady-clock timer (PX4 runs in real time, so never sim time) that polls the link
  and updates the controller, plus a reader thread that wakes the executor (a guard
  condition) as soon as the socket is readable, so telemetry is not held for a tick;
* telemetry → ``odom`` (nav_msgs/Odometry ENU/FLU, stamped with the node clock's now);
* with ``send_on_update`` each new ``attitude_target`` goes out at once (the timer keeps
  ``setpoint_rate_hz`` as the minimum rate), and the bridge measures the latency from a
  telemetry sample's receipt to the first setpoint computed from it (the target carries
  the odom stamp through guidance and position control): logged, and written to
  ``stats_file`` with the setpoint rate;
* services (std_srvs/Trigger) for the operator: ``~/start`` runs the start sequence (when
  ``autostart`` is false, or after a stop), ``~/resume`` re-enters OFFBOARD and re-arms
  after the vehicle left it, the link was lost or a step failed (never done on its own:
  the bridge does not fight the pilot or a failsafe), ``~/stop`` stops streaming (PX4
  then leaves OFFBOARD after COM_OF_LOSS_T);
* ``duration`` > 0 (a run, as ``qgc-bringup --plant mavlink`` makes it): after that long
  ACTIVE in OFFBOARD (time in other states does not count) the bridge stops streaming,
  asks for ``end_action`` (HOLD or LAND, as a pilot would), waits up to 3 s for the
  vehicle's HEARTBEAT to confirm it and exits with status 0 (4 if unconfirmed). The run
  ends early, with status 3 and no mode request, when the vehicle leaves OFFBOARD or
  disarms (the pilot or a failsafe has it: the bridge does not take it back), the link is
  lost, a start-up step fails, or nothing is ACTIVE within ``start_timeout_s``;
* a link that cannot be opened (port in use, bad URL) is exit status 2;
* the bridge runs on the wall clock whatever ``use_sim_time`` says (PX4 runs in real
  time); an ``attitude_target`` older than 0.5 s by its stamp (or from the future) is not
  sent.
* ``attitude_target`` → f = e3ᵀRᵀφ̄_c (eq. 18, R from the latest telemetry) and either
  the attitude R_d (``mode: attitude``) or the kinematic body-rate command
  Ω = QᵀΩ_d − κ z_K(Q), Q = R_dᵀR (``mode: body_rates``);
* ``mode: position`` is the comparison with PX4's own controller, not our law: the
  bridge reads ``reference`` instead (guidance's b_d, v_d, a_d, heading) and sends it as
  SET_POSITION_TARGET_LOCAL_NED with velocity and acceleration feed-forward, so PX4's
  mc_pos_control and attitude loop fly the same plan (``qgc-px4-compare``).
"""
from __future__ import annotations

import json
import math
import select
import sys
import threading
import time
from collections import OrderedDict, deque
from pathlib import Path

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from nav_msgs.msg import Odometry
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ..core.laws.attitude import AttitudeGains, kinematic_rate_command
from ..core.laws.position import thrust_magnitude
from ..mavlink import px4
from ..core.thrust import ThrustCurve
from ..mavlink.connection import MavlinkLink, TelemetrySample
from ..mavlink.health import HealthConfig, VehicleHealth
from ..mavlink.thrust_calibration import ThrustCalibration
from ..mavlink.timesync import VehicleClock
from ..mavlink.offboard import OffboardConfig, OffboardController, OffboardState
from ..mavlink.setpoints import ThrustModel
from . import conversions as cv
from . import qos
from .node_base import run_node

_STR = ParameterType.PARAMETER_STRING
_DBL = ParameterType.PARAMETER_DOUBLE
_BOOL = ParameterType.PARAMETER_BOOL
_DARR = ParameterType.PARAMETER_DOUBLE_ARRAY

# name, default, type, description
PARAMETERS = (
    ('url', 'udpin:127.0.0.1:14540', _STR, 'mavutil connection string of the vehicle link'),
    ('mode', 'attitude', _STR, "setpoint kind: 'attitude', 'body_rates' or 'position' (PX4's "
     'own position controller flies the reference: the comparison)'),
    ('setpoint_rate_hz', 50.0, _DBL, 'SET_ATTITUDE_TARGET stream rate [Hz]'),
    ('thrust_model', 'hover', _STR, "'linear' (thrust_max_N) or 'hover' (hover_thrust)"),
    ('thrust_max_N', 85.0, _DBL, 'linear thrust model: force at normalised thrust 1 [N]'),
    ('hover_thrust', 0.5, _DBL, 'hover thrust model: normalised thrust at hover (0..1)'),
    ('vehicle.mass', 4.34, _DBL, 'vehicle mass m [kg]'),
    ('vehicle.gravity', 9.81, _DBL, 'gravitational acceleration g [m/s^2]'),
    ('kappa', 0.04, _DBL, 'body_rates mode: gain kappa of the kinematic stage [1/s]'),
    ('p', 4.0 / 3.0, _DBL, 'body_rates mode: exponent p'),
    ('K', [1.2, 1.1, 1.0], _DARR, 'body_rates mode: diagonal of K, k1 > k2 > k3 >= 1'),
    ('signing_key_file', '', _STR, 'file with the 32-byte MAVLink 2 signing key (empty: off)'),
    ('autostart', True, _BOOL, 'run the start sequence (pre-stream, OFFBOARD, arm)'),
    ('send_on_update', True, _BOOL, 'send each new attitude_target at once (the stream '
     'timer re-sends the last one after 1.25 periods without a send: at least 0.8 x '
     'setpoint_rate_hz)'),
    ('duration', 0.0, _DBL, 'stop after this many seconds ACTIVE in OFFBOARD and exit '
     '(0: run until shut down) [s]'),
    ('end_action', 'hold', _STR, "after duration: 'hold' (AUTO.LOITER), 'land' or 'none' "
     '(stop streaming only: PX4 fails safe after COM_OF_LOSS_T)'),
    ('stats_file', '', _STR, 'JSON written at exit: setpoints, rate, telemetry-to-setpoint '
     'latency (empty: none)'),
    ('start_timeout_s', 60.0, _DBL, 'with duration > 0: end the run (status 3) if not ACTIVE '
     'in OFFBOARD this long after the link opened (0: wait forever) [s]'),
    ('thrust_curve', 'linear', _STR, "the airframe's thrust curve c(u): 'linear', "
     "'quadratic' (PX4 THR_MDL_FAC = thrust_curve_k) or 'rotor_speed' (omega linear in u, "
     'thrust ~ omega^2)'),
    ('thrust_curve_k', 0.0, _DBL, "'quadratic' curve: c(u) = (1 - k) u + k u^2"),
    ('thrust_curve_omega', [0.0, 1.0], _DARR, "'rotor_speed' curve: rotor speed at u = 0 and "
     'u = 1 [rad/s]'),
    ('hover_thrust_from_vehicle', False, _BOOL, "thrust_model 'hover': start from the "
     "vehicle's MPC_THR_HOVER (PARAM_REQUEST_READ) instead of hover_thrust"),
    ('hover_thrust_estimate', False, _BOOL, "thrust_model 'hover': estimate the hover thrust "
     'online from the vertical dynamics (as PX4 mc_hover_thrust_estimator)'),
    ('wait_for_health', True, _BOOL, "start only when the vehicle's pre-arm checks pass, its "
     'estimator reports a position solution and the estimate sits still (settle_s)'),
    ('settle_s', 3.0, _DBL, 'wait_for_health: the estimate must be still this long while the '
     'vehicle sits still [s]'),
    ('odom_clock', 'wall', _STR, "odom stamps: 'vehicle' (the vehicle's telemetry time "
     "placed at the local epoch: plans run on the vehicle's clock) or 'wall' (receipt time)"),
)
MODES = ('attitude', 'body_rates', 'position')
END_CONFIRM_S = 3.0         # wait for the HEARTBEAT confirming end_action
EXIT_LINK = 2               # the link could not be opened
EXIT_NOT_COMPLETED = 3      # the flight did not run its duration (see the log)
EXIT_END_UNCONFIRMED = 4    # flown, but end_action not confirmed by the vehicle
END_ACTIONS = {'hold': px4.HOLD, 'land': px4.LAND, 'none': None}
LATENCY_SAMPLES = 100_000   # latencies kept for the statistics (~30 min at 50 Hz)
STAMPS_KEPT = 256           # odom stamps remembered for matching targets to telemetry


class _RosLogger:
    """``logging.Logger``-like front of an rclpy logger, so that what the ROS-free layer
    logs (the link, the offboard controller: e.g. what the start waits for) is in the
    node's log."""

    def __init__(self, ros_logger):
        self._ros = ros_logger

    def log(self, level: int, msg: str, *args) -> None:
        text = msg % args if args else msg
        if level >= 40:
            self._ros.error(text)
        elif level >= 30:
            self._ros.warning(text)
        elif level >= 20:
            self._ros.info(text)

    def debug(self, msg, *args):
        pass

    def info(self, msg, *args):
        self.log(20, msg, *args)

    def warning(self, msg, *args):
        self.log(30, msg, *args)

    def error(self, msg, *args):
        self.log(40, msg, *args)


class MavlinkBridgeNode(Node):
    def __init__(self, **kwargs):
        # PX4 runs in real time and nothing publishes /clock for it: always the wall
        # clock (a scenario file's use_sim_time: true would stamp every odom 0)
        overrides = [p for p in kwargs.get('parameter_overrides') or []
                     if p.name != 'use_sim_time']
        kwargs['parameter_overrides'] = overrides + [Parameter('use_sim_time', value=False)]
        super().__init__('mavlink_bridge', **kwargs)
        for name, default, typ, desc in PARAMETERS:
            self.declare_parameter(name, default,
                                   ParameterDescriptor(type=typ, description=desc, read_only=True))
        gp = lambda n: self.get_parameter(n).value  # noqa: E731
        self.mode = gp('mode')
        if self.mode not in MODES:
            raise ValueError(f'mode must be one of {list(MODES)}, got {self.mode!r}')
        rate = float(gp('setpoint_rate_hz'))
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f'setpoint_rate_hz must be > 0, got {rate}')
        self.mass = float(gp('vehicle.mass'))
        self.g = float(gp('vehicle.gravity'))
        kind = gp('thrust_model')
        curve_kind = gp('thrust_curve')
        omega = [float(x) for x in gp('thrust_curve_omega')]
        if curve_kind not in ('linear', 'quadratic', 'rotor_speed') or len(omega) != 2:
            raise ValueError("thrust_curve must be 'linear', 'quadratic' or 'rotor_speed' "
                             f'(thrust_curve_omega two speeds), got {curve_kind!r}, {omega}')
        curve = ThrustCurve(curve_kind, k=float(gp('thrust_curve_k')), omega_min=omega[0],
                            omega_max=omega[1])
        self.thrust_kind = kind
        if kind == 'linear':
            self.thrust_model = ThrustModel.linear(float(gp('thrust_max_N')), curve)
        elif kind == 'hover':
            self.thrust_model = ThrustModel.from_hover_thrust(float(gp('hover_thrust')),
                                                              self.mass, self.g, curve)
        else:
            raise ValueError(f"thrust_model must be 'linear' or 'hover', got {kind!r}")
        self.f_max = self.thrust_model.f_max
        self.gains = AttitudeGains(K=tuple(float(k) for k in gp('K')), kappa=float(gp('kappa')),
                                   p=float(gp('p')))
        key_file = gp('signing_key_file') or None
        self.autostart = bool(gp('autostart'))
        self.send_on_update = bool(gp('send_on_update'))
        self.duration = float(gp('duration'))
        if not (math.isfinite(self.duration) and self.duration >= 0.0):
            raise ValueError(f'duration must be >= 0 s, got {self.duration}')
        if gp('end_action') not in END_ACTIONS:
            raise ValueError(f"end_action must be one of {sorted(END_ACTIONS)}, "
                             f"got {gp('end_action')!r}")
        self.end_mode = END_ACTIONS[gp('end_action')]
        self.stats_file = gp('stats_file')
        self.start_timeout_s = float(gp('start_timeout_s'))
        if not (math.isfinite(self.start_timeout_s) and self.start_timeout_s >= 0.0):
            raise ValueError(f'start_timeout_s must be >= 0 s, got {self.start_timeout_s}')
        #: the process's exit status (see the module docstring)
        self.exit_status = 0

        ros_log = _RosLogger(self.get_logger())
        self.link = MavlinkLink(gp('url'), signing_key_file=key_file,
                                clock=time.monotonic, logger=ros_log)
        self.health = (VehicleHealth(HealthConfig(settle_s=float(gp('settle_s')))).attach(self.link)
                       if gp('wait_for_health') else None)
        self.ctl = OffboardController(self.link, self.thrust_model,
                                      OffboardConfig(setpoint_rate_hz=rate,
                                                     send_on_update=self.send_on_update),
                                      on_state_change=self._on_state_change,
                                      health=self.health, logger=ros_log)
        self.thrust_cal = None
        if kind == 'hover' and self.mode != 'position':    # position: PX4's own thrust
            self.thrust_cal = ThrustCalibration(
                self.ctl, self.link, self.mass, self.g, float(gp('hover_thrust')), curve,
                read_vehicle_param=bool(gp('hover_thrust_from_vehicle')),
                estimate=bool(gp('hover_thrust_estimate')), logger=ros_log)
        if gp('odom_clock') not in ('vehicle', 'wall'):
            raise ValueError(f"odom_clock must be 'vehicle' or 'wall', got {gp('odom_clock')!r}")
        self.vclock = VehicleClock() if gp('odom_clock') == 'vehicle' else None
        self._latest_odom: tuple | None = None     # (stamp ns, monotonic when published)
        # a target older than the controller streams a setpoint is not taken at all
        self.max_target_age_s = self.ctl.config.setpoint_max_age_s or math.inf
        self.link.add_state_listener(self._on_telemetry)

        self.pub_odom = self.create_publisher(Odometry, 'odom', qos.STATE)
        # the offboard state, latched: guidance's takeoff waits for 'active'
        self.pub_state = self.create_publisher(String, 'offboard_state', qos.LATCHED)
        self.pub_state.publish(String(data=self.ctl.state.value))
        if self.mode == 'position':
            self.create_subscription(MultiDOFJointTrajectory, 'reference', self._on_reference,
                                     qos.STATE)
        else:
            self.create_subscription(MultiDOFJointTrajectory, 'attitude_target',
                                     self._on_target, qos.STATE)
        self.targets_rejected = 0
        self.targets_received = 0
        self.telemetry_samples = 0
        for name, handler in (('~/start', self._srv_start), ('~/resume', self._srv_resume),
                              ('~/stop', self._srv_stop)):
            self.create_service(Trigger, name, handler)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._open_timer = self.create_timer(0.0, self._open, clock=self._steady)
        self._tick_timer = None
        self._period = 1.0 / rate
        # latency bookkeeping: odom stamp → telemetry receipt time (link clock)
        # (receipt, odom published); a target's (receipt, published, target in)
        self._rx_of_stamp: OrderedDict[int, tuple] = OrderedDict()
        self._pending_rx: tuple | None = None
        self._sent_seen = 0
        #: per target: (receipt → odom out, odom out → target in, target in → setpoint
        #: sent), s; their sum is the telemetry-to-setpoint latency
        self.latencies_s: deque[tuple] = deque(maxlen=LATENCY_SAMPLES)
        self._opened_at: float | None = None
        self._active_since: float | None = None
        self._active_s = 0.0            # time ACTIVE so far (closed intervals)
        self._ending = False            # the flight is over: no more setpoints or services
        self._end_deadline: float | None = None
        self._shut = False
        self._rx_wake: float | None = None
        self._rx_thread: threading.Thread | None = None
        self._rx_stop = threading.Event()
        self._rx_idle = threading.Event()

    # ------------------------------------------------------------------ life cycle
    def _open(self) -> None:
        self._open_timer.cancel()
        self.destroy_timer(self._open_timer)
        now = time.monotonic()
        try:
            self.link.open(now)
        except OSError as exc:
            self.get_logger().error(f'cannot open {self.link.url}: {exc}')
            self._finish(EXIT_LINK, f'cannot open {self.link.url}')
            return
        self._opened_at = now
        self.get_logger().info(f'MAVLink link open on {self.link.url} (mode {self.mode})')
        if self.autostart:
            self.ctl.start(now)
        # send_on_update: a finer tick, so that the keep-alive re-send is on time
        tick = self._period / 4.0 if self.send_on_update else self._period
        self._tick_timer = self.create_timer(tick, self._tick, clock=self._steady)
        self._start_reader()

    def _start_reader(self) -> None:
        """Wake the executor when the socket has data (an injected transport without a
        file descriptor is polled by the timer only)."""
        fd = self.link.fileno()
        if fd is None:
            return
        self._rx_gc = self.create_guard_condition(self._on_readable)
        self._rx_idle.set()
        self._rx_thread = threading.Thread(target=self._watch, args=(fd,), daemon=True,
                                           name='mavlink-rx')
        self._rx_thread.start()

    def _watch(self, fd: int) -> None:
        # Only waits and signals: the link is touched by the executor thread alone.
        while not self._rx_stop.is_set():
            if not self._rx_idle.wait(0.1):
                continue
            try:
                readable, _, _ = select.select([fd], [], [], 0.1)
            except (OSError, ValueError):   # closed under us: shutting down
                return
            if readable and not self._rx_stop.is_set():
                self._rx_idle.clear()
                self._rx_wake = time.monotonic()   # the data's arrival, for the latency
                self._rx_gc.trigger()

    def _on_readable(self) -> None:
        try:
            self._service(self._rx_wake)
        finally:
            self._rx_idle.set()

    def _tick(self) -> None:
        self._service()

    def _service(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if not self.link.is_open or self._shut:
            return
        self.link.poll(now)
        self.ctl.update(now)
        self._account_sends()
        if self.duration > 0.0:
            self._check_run(time.monotonic())

    def active_s(self, now: float) -> float:
        """Time spent ACTIVE in OFFBOARD so far, s."""
        return self._active_s + (now - self._active_since if self._active_since else 0.0)

    def _check_run(self, now: float) -> None:
        """``duration`` > 0: end the flight on time, early on trouble, and confirm."""
        if self._end_deadline is not None:             # waiting for end_action's HEARTBEAT
            hb = self.link.vehicle
            if hb is not None and hb.mode == self.end_mode:
                self.get_logger().info(f'vehicle confirmed {self.end_mode.name}')
                self._finish(0, f'duration {self.duration:g} s flown')
            elif now >= self._end_deadline:
                self.get_logger().warning(f'vehicle did not confirm {self.end_mode.name} '
                                          f'within {END_CONFIRM_S:g} s (now '
                                          f'{hb.mode.name if hb else "no heartbeat"})')
                self._finish(EXIT_END_UNCONFIRMED, 'end_action unconfirmed')
            return
        if self._ending:
            return
        st = self.ctl.state
        if st == OffboardState.ACTIVE and self.active_s(now) >= self.duration:
            self._end_flight(now)
        elif st in (OffboardState.YIELDED, OffboardState.FAILED, OffboardState.LINK_LOST):
            # the pilot or a failsafe has the vehicle, or we never got it: no mode request
            self._finish(EXIT_NOT_COMPLETED, f'run did not complete: {st.value} '
                                             f'({self.ctl.reason})')
        elif self._active_since is None and self._active_s == 0.0 and self.start_timeout_s \
                and self._opened_at is not None and now - self._opened_at > self.start_timeout_s:
            self._finish(EXIT_NOT_COMPLETED, f'not ACTIVE within start_timeout_s = '
                                             f'{self.start_timeout_s:g} s ({st.value}: '
                                             f'{self.ctl.reason})')

    def _account_sends(self) -> None:
        """A setpoint went out: if it carries a target not yet counted, its latency."""
        if self.ctl.setpoints_sent != self._sent_seen:
            self._sent_seen = self.ctl.setpoints_sent
            if self._pending_rx is not None:
                t_rx, t_pub, t_in = self._pending_rx
                self.latencies_s.append((t_pub - t_rx, t_in - t_pub, time.monotonic() - t_in))
                self._pending_rx = None

    def _end_flight(self, now: float) -> None:
        """The duration is flown (the vehicle is ours, ACTIVE): stop, ask end_action."""
        self._ending = True
        self.ctl.stop(now, f'duration {self.duration:g} s reached')
        if self.end_mode is None:
            self._finish(0, f'duration {self.duration:g} s flown')
            return
        self.link.set_mode(self.end_mode)
        self.get_logger().info(f'requested {self.end_mode.name}')
        self._end_deadline = now + END_CONFIRM_S

    def _finish(self, status: int, reason: str) -> None:
        """End the process (after a moment for what is in flight) with ``status``."""
        if self._shut:
            return
        self._ending = True
        self._end_deadline = None
        self.exit_status = status
        if self.ctl.streaming:
            self.ctl.stop(time.monotonic(), reason)
        log = self.get_logger().info if status == 0 else self.get_logger().error
        log(f'{reason}; exiting with status {status}. {self.stats_line()}')
        self._exit_timer = self.create_timer(0.5, self.context.try_shutdown, clock=self._steady)

    # ------------------------------------------------------------------ services
    def _request(self, response, action, what: str):
        if not self.link.is_open:
            response.success, response.message = False, 'MAVLink link not open'
            return response
        if self._ending:
            response.success, response.message = False, 'the run is ending'
            return response
        try:
            action(time.monotonic())
        except RuntimeError as exc:       # not allowed in this state: say which
            response.success, response.message = False, str(exc)
            return response
        self.get_logger().info(f'{what} requested over ~/{what}')
        response.success = True
        response.message = f'{what}: now {self.ctl.state.value}'
        return response

    def _srv_start(self, _request, response):
        return self._request(response, self.ctl.start, 'start')

    def _srv_resume(self, _request, response):
        return self._request(response, self.ctl.resume, 'resume')

    def _srv_stop(self, _request, response):
        def stop(now):
            if not self.ctl.streaming:
                raise RuntimeError(f'stop() in state {self.ctl.state.value}: not streaming')
            self.ctl.stop(now, 'stop requested over ~/stop')
        return self._request(response, stop, 'stop')

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict:
        parts = np.array(self.latencies_s).reshape(-1, 3) * 1e3
        lat = parts.sum(axis=1)
        active_s = self.active_s(time.monotonic())
        out = {'mode': self.mode, 'state': self.ctl.state.value,
               'setpoints_sent': self.ctl.setpoints_sent,
               'setpoint_rate_hz_recent': round(self.ctl.measured_rate_hz(), 2),
               'active_s': round(active_s, 3),
               'thrust_saturations': self.ctl.thrust_saturations,
               'telemetry_samples': self.telemetry_samples,
               'targets_received': self.targets_received,
               'targets_rejected': self.targets_rejected,
               'latency_samples': int(lat.size), 'send_on_update': self.send_on_update,
               'link_rx': self.link.receive_counters()}
        if self.health is not None:
            out['health'] = self.health.summary()
        if self.thrust_cal is not None:
            out['thrust'] = self.thrust_cal.summary()
        if self.vclock is not None:
            out['odom_clock_anchors'] = self.vclock.anchors
        if lat.size:
            out.update({f'latency_{k}_ms': round(float(v), 3) for k, v in (
                ('median', np.median(lat)), ('p99', np.percentile(lat, 99)),
                ('max', lat.max()))})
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

    def _write_stats(self) -> None:
        if not self.stats_file:
            return
        try:
            Path(self.stats_file).write_text(json.dumps(self.stats()) + '\n')
        except OSError as exc:
            print(f'[mavlink_bridge] cannot write {self.stats_file}: {exc}')

    def on_shutdown(self) -> None:
        if self._shut:          # run_node calls it, then destroy_node() again
            return
        self._shut = True
        self._rx_stop.set()
        if self._rx_thread is not None:
            self._rx_idle.set()
            self._rx_thread.join(timeout=1.0)
        if self.link.is_open:
            if self.ctl.state not in (OffboardState.IDLE, OffboardState.STOPPED):
                self.ctl.stop(time.monotonic(), 'node shutdown')
            self.link.close()
        self._write_stats()

    def destroy_node(self):
        self.on_shutdown()
        return super().destroy_node()

    # ------------------------------------------------------------------ callbacks
    def _on_state_change(self, old, new, reason) -> None:
        if not self.context.ok():       # shutting down after the context: rosout is gone
            print(f'[mavlink_bridge] offboard: {old.value} -> {new.value} ({reason})')
            self._count_active(old, new)
            return
        self.get_logger().info(f'offboard: {old.value} -> {new.value} ({reason})')
        self._count_active(old, new)
        self.pub_state.publish(String(data=new.value))

    def _count_active(self, old, new) -> None:
        now = time.monotonic()
        if new == OffboardState.ACTIVE and self._active_since is None:
            self._active_since = now
        elif old == OffboardState.ACTIVE and new != OffboardState.ACTIVE \
                and self._active_since is not None:
            self._active_s += now - self._active_since
            self._active_since = None

    def _on_telemetry(self, sample: TelemetrySample) -> None:
        stamp = self.get_clock().now().nanoseconds
        if self.vclock is not None:
            stamp = int(round(self.vclock.stamp(sample.state.t, stamp * 1e-9) * 1e9))
        self.telemetry_samples += 1
        self.pub_odom.publish(cv.odom_from_state(sample.state, stamp))
        self._rx_of_stamp[stamp] = (sample.t_received, time.monotonic())
        self._latest_odom = (stamp, time.monotonic())
        if len(self._rx_of_stamp) > STAMPS_KEPT:
            self._rx_of_stamp.popitem(last=False)

    def _target_age(self, stamp: int) -> float:
        """Age (s) of a stamp on the odom clock: "now" is the newest odom's stamp plus the
        time since it went out (the vehicle's clock may run at another rate than ours)."""
        now_ns = (self._latest_odom[0] + int((time.monotonic() - self._latest_odom[1]) * 1e9)
                  if self._latest_odom is not None else self.get_clock().now().nanoseconds)
        return (now_ns - stamp) * 1e-9

    def _reject_age(self, what: str, age: float) -> bool:
        if -self.max_target_age_s <= age <= self.max_target_age_s:
            return False
        self.targets_rejected += 1
        self.get_logger().warning(
            f'{what} rejected: its stamp is {age:+.3f} s from now (beyond '
            f'±{self.max_target_age_s} s: stale, replayed or on another clock)',
            throttle_duration_sec=2.0)
        return True

    def _sent_for(self, stamp: int, t_in: float, now: float) -> None:
        seen = self._rx_of_stamp.pop(stamp, None)
        if seen is not None:
            self._pending_rx = (seen[0], seen[1], t_in)
        if self.send_on_update and not self._ending:
            self.ctl.update(now, send_now=True)
        self._account_sends()

    def _on_reference(self, msg) -> None:
        """mode position: guidance's reference → SET_POSITION_TARGET_LOCAL_NED."""
        t_in = time.monotonic()
        self.targets_received += 1
        if self.link.latest is None:
            return
        try:
            ref = cv.flat_from_reference(msg)
            yaw = 0.0 if ref.yaw is None else ref.yaw
            stamp = cv.stamp_ns(msg.header.stamp)
            age = self._target_age(stamp)
            if self._reject_age('reference', age):
                return
            now = time.monotonic()
            self.ctl.set_position(ref.b, ref.v, ref.a, yaw, now - max(age, 0.0))
        except ValueError as exc:
            self.targets_rejected += 1
            self.get_logger().warning(f'reference rejected: {exc}', throttle_duration_sec=2.0)
            return
        self._sent_for(stamp, t_in, now)

    def _on_target(self, msg) -> None:
        t_in = time.monotonic()
        self.targets_received += 1
        s = self.link.latest
        if s is None:
            return
        try:
            tgt = cv.target_from_attitude_msg(msg, self.mass)
        except ValueError as exc:
            self.targets_rejected += 1
            self.get_logger().warning(f'attitude_target rejected: {exc}',
                                      throttle_duration_sec=2.0)
            return
        stamp = cv.stamp_ns(msg.header.stamp)
        age = self._target_age(stamp)
        if self._reject_age('attitude_target', age):
            return
        R = s.state.R
        f = thrust_magnitude(tgt.phi_c, R, 0.0, math.inf)
        now = time.monotonic()
        born = now - max(age, 0.0)      # the setpoint's age counts from its stamp
        if self.mode == 'attitude':
            self.ctl.set_attitude(tgt.R_d, f, born)
        else:
            Q = tgt.R_d.T @ R
            omega = kinematic_rate_command(Q, np.asarray(tgt.Omega_d, dtype=float), self.gains)
            self.ctl.set_body_rates(omega, f, born)
        self._sent_for(stamp, t_in, now)


def main(args=None):
    # SingleThreadedExecutor: rclpy's EventsExecutor does not support guard conditions
    # ("Guard conditions not supported"), which wake us when the socket is readable.
    return run_node(MavlinkBridgeNode, args, executor_kind='single')


if __name__ == '__main__':
    sys.exit(main())
