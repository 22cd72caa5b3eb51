"""Keep the bridge's thrust model fitted to the airframe while it flies (ROS-free).

The bridge sends PX4 a normalised thrust u = c⁻¹(f c(u_h) / (m g)) (``ThrustModel``
with the airframe's curve c and hover thrust u_h). A wrong u_h is a wrong force at
every instant, and the position loop of eq. (17) has no integral action: with the
paper's P/m ≈ 8.8 s⁻² every 1 % of thrust error holds the vehicle ~1.1 cm off its
altitude. :class:`ThrustCalibration`

* reads ``MPC_THR_HOVER`` from the vehicle (PARAM_REQUEST_READ) when it is discovered,
  if asked to (``read_vehicle_param``), as the starting u_h;
* estimates u_h online from the vertical dynamics (:class:`~..core.thrust.
  HoverThrustEstimator`, PX4's hover-thrust EKF): once per ``window_s`` the mean vertical
  acceleration over the window from the telemetry velocities (vehicle timestamps), the
  thrust command that was acting (the mean of the setpoints sent over the same
  interval, ``command_delay_s`` earlier: PX4's pipeline and the motors' lag), the tilt
  from the attitude; only while ACTIVE, airborne, below the estimator's speed limits and
  when the commands over the window were nearly constant (spread < ``max_command_spread``:
  a quickly changing thrust cannot be matched to its acceleration through the
  telemetry's timing jitter);
* replaces the offboard controller's thrust model after every fused measurement.
"""
from __future__ import annotations

import logging
import math

import numpy as np

from ..core.thrust import LINEAR, HoverThrustConfig, HoverThrustEstimator, ThrustCurve
from .messages import mavlink2
from .offboard import OffboardState
from .setpoints import ThrustModel

__all__ = ['ThrustCalibration']

_log = logging.getLogger(__name__)


class ThrustCalibration:
    """See the module docstring.

    Parameters
    ----------
    ctl : the :class:`~.offboard.OffboardController` whose ``thrust_model`` this keeps.
    link : its :class:`~.connection.MavlinkLink`.
    mass, g : kg, m/s² (the mass the thrust model is calibrated with).
    hover_thrust : the starting u_h ∈ (0, 1).
    curve : the airframe's thrust curve.
    read_vehicle_param : start from the vehicle's ``MPC_THR_HOVER`` once it answers.
    estimate : run the online estimator.
    command_delay_s : delay between a setpoint leaving and its thrust acting, s.
    min_height_m : airborne = this far above the altitude where the vehicle was armed
        (EXTENDED_SYS_STATE's landed state IN_AIR also counts), m.
    """

    def __init__(self, ctl, link, mass: float, g: float, hover_thrust: float,
                 curve: ThrustCurve = LINEAR, read_vehicle_param: bool = False,
                 estimate: bool = True, command_delay_s: float = 0.06,
                 min_height_m: float = 0.3, window_s: float = 0.2,
                 max_command_spread: float = 0.05, config: HoverThrustConfig | None = None,
                 logger: logging.Logger | None = None):
        self.ctl, self.link = ctl, link
        self.mass, self.g = float(mass), float(g)
        self.curve = curve
        self.estimate = bool(estimate)
        self.command_delay_s = float(command_delay_s)
        self.min_height_m = float(min_height_m)
        self.window_s = float(window_s)
        self.max_command_spread = float(max_command_spread)
        if config is None:              # PX4's 0.1: a hover thrust known to ±0.05 here
            config = HoverThrustConfig(initial_std=0.05)
        self._cfg = config
        self._log = logger or _log
        self.source = 'parameter'
        self.hte = HoverThrustEstimator(hover_thrust, g, curve, config)
        self._apply(hover_thrust)
        self._read = bool(read_vehicle_param)
        self._start = None              # window start: (t_vehicle, t_received, v_z)
        self._ground_z: float | None = None
        self._in_air_reported = False
        link.add_state_listener(self.on_sample)
        link.add_heartbeat_listener(self._on_heartbeat)
        link.add_message_listener('EXTENDED_SYS_STATE', self._on_ext_state)

    @property
    def hover_thrust(self) -> float:
        return self.hte.hover_thrust

    def _apply(self, u_h: float) -> None:
        self.ctl.thrust_model = ThrustModel.from_hover_thrust(u_h, self.mass, self.g, self.curve)

    def _on_heartbeat(self, hb) -> None:
        if self._read:
            self._read = False
            self.link.request_param('MPC_THR_HOVER', self._on_param)
        if not hb.armed:
            self._ground_z = None

    def _on_param(self, name, value) -> None:
        if value is None or not 0.05 < value < 0.95:
            self._log.warning('MPC_THR_HOVER %s: keeping hover_thrust %.3f',
                              'unanswered' if value is None else f'= {value!r} unusable',
                              self.hte.initial)
            return
        if self.hte.fused:                  # the estimate already knows better
            return
        self.hte = HoverThrustEstimator(value, self.g, self.curve, self._cfg)
        self.source = 'MPC_THR_HOVER'
        self._apply(value)
        self._log.info('thrust model: hover thrust %.3f from the vehicle (MPC_THR_HOVER)', value)

    def _on_ext_state(self, msg) -> None:
        self._in_air_reported = int(msg.landed_state) == mavlink2.MAV_LANDED_STATE_IN_AIR

    def _airborne(self, z: float) -> bool:
        hb = self.link.vehicle
        if hb is None or not hb.armed:
            return False
        if self._ground_z is None:
            self._ground_z = z
        return self._in_air_reported or self._ground_z - z > self.min_height_m

    def _command_over(self, t0: float, t1: float) -> float | None:
        """Mean command acting over [t0, t1] (receipt times), None if none was sent or
        they spread more than ``max_command_spread``."""
        d = self.command_delay_s
        sent = [u for t, u in self.ctl.thrust_sent if t0 - d <= t < t1 - d]
        if not sent or max(sent) - min(sent) > self.max_command_spread:
            return None
        return float(np.mean(sent))

    def on_sample(self, sample) -> None:
        """A telemetry sample (``TelemetrySample``): fuse the vertical acceleration."""
        st = sample.state
        now = (st.t, sample.t_received, float(st.v[2]))
        if not self.estimate or self.ctl.state != OffboardState.ACTIVE \
                or not self._airborne(float(st.b[2])):
            self._start = None
            return
        if self._start is None or st.t < self._start[0]:
            self._start = now
            return
        prev = self._start
        dt = st.t - prev[0]
        if dt < self.window_s:
            return
        self._start = now
        if dt > 3.0 * self.window_s:    # a gap in the telemetry
            return
        cfg = self.hte.cfg
        if abs(st.v[2]) > cfg.max_speed_z or math.hypot(st.v[0], st.v[1]) > cfg.max_speed_xy:
            return
        u = self._command_over(prev[1], sample.t_received)
        if u is None:
            return
        acc_up = -(float(st.v[2]) - prev[2]) / dt
        if self.hte.update(dt, acc_up, u, float(st.R[2, 2])):
            self._apply(self.hte.hover_thrust)

    def summary(self) -> dict:
        return {'hover_thrust': round(self.hte.hover_thrust, 4),
                'hover_thrust_std': round(self.hte.std, 4), 'source': self.source,
                'fused': self.hte.fused, 'rejected': self.hte.rejected,
                'curve': self.curve.kind}
