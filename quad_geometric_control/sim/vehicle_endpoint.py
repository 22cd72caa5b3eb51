"""A PX4-like MAVLink *vehicle* for tests and demos: the core plant behind a UDP link.

This is a documented test fixture and demo plant, **not PX4**. It implements the part of
PX4's behaviour that an offboard companion depends on, as read from the PX4 sources
(see :mod:`quad_geometric_control.mavlink.px4` for the file list), so that the bridge can
be exercised end to end without a PX4 build:

* Identity: system 1, component 1; HEARTBEAT at 1 Hz with MAV_TYPE_QUADROTOR,
  MAV_AUTOPILOT_PX4, base_mode = CUSTOM_MODE_ENABLED (| SAFETY_ARMED), custom_mode packed
  ``main << 16 | sub << 24`` (``streams/HEARTBEAT.hpp``).
* Link: by default ``udpout:127.0.0.1:14540`` — like PX4 SITL's offboard link, the
  vehicle sends to the companion's port, and the companion (``udpin:127.0.0.1:14540``)
  answers to the address the packets came from. Loopback only. As in PX4
  (:mod:`.px4_udp`), the first datagram the vehicle receives locks its partner: it sends
  to that datagram's source from then on, whoever it was.
* STATUSTEXT (``streams/STATUSTEXT.hpp``): sent only while a HEARTBEAT of MAV_TYPE_GCS
  has arrived within the last 2.5 s (``telemetry_status.HEARTBEAT_TIMEOUT_US``); PX4
  drops its messages on a link without a GCS.
* Commands (COMMAND_LONG / COMMAND_INT, ``mavlink_receiver.cpp``, ``Commander.cpp``):
  a command not addressed to this system/component is acked FAILED; ARM_DISARM,
  DO_SET_MODE (param1 CUSTOM_MODE_ENABLED, param2 main mode, param3 sub mode, each cast to
  uint8 — so the packed heartbeat word is a silent no-op, as in PX4) and
  SET_MESSAGE_INTERVAL are acked; anything else UNSUPPORTED. A refused mode change or
  arm is acked TEMPORARILY_REJECTED.
* OFFBOARD (``offboardCheck.cpp``): available only while the last accepted setpoint is
  younger than ``COM_OF_LOSS_T`` (1 s); switching to OFFBOARD, or arming in OFFBOARD,
  without it is refused. In OFFBOARD with no setpoint for ``COM_OF_LOSS_T`` the vehicle
  leaves OFFBOARD for the offboard-loss action (``'hold'`` by default = AUTO.LOITER; PX4's
  default ``COM_OBL_RC_ACT = 0`` is Position mode, which needs RC that this vehicle does
  not have; ``'land'`` is the other choice). Setpoints are applied only in OFFBOARD.
* Modes needing manual control (MANUAL, ALTCTL, POSCTL, STABILIZED, ACRO) are refused:
  there is no RC. HOLD holds the position where it was entered; LAND descends at 0.7 m/s
  (``MPC_LAND_SPEED``) and disarms 2 s after touchdown (``COM_DISARM_LAND``). An armed
  vehicle that has not taken off disarms after 10 s (``COM_DISARM_PRFLT``).
* SET_ATTITUDE_TARGET in both PX4 forms: attitude (quaternion [w, x, y, z], body FRD →
  NED) + thrust, or body rates (FRD) + thrust, thrust normalised → newtons through the
  same :class:`~quad_geometric_control.mavlink.setpoints.ThrustModel` the companion uses.
  Inner loop modelled on PX4's multicopter cascade: attitude P (quaternion error,
  ``MC_ROLL_P = MC_PITCH_P = 6.5``, ``MC_YAW_P = 2.8``, rate limits 220/220/200 °/s) →
  rate PI (here in physical units: τ = J(K_p e + K_i ∫e) + Ω × JΩ) → torque.
* Telemetry at PX4's onboard-mode rates (``mavlink_main.cpp``): ATTITUDE_QUATERNION
  50 Hz, ATTITUDE 100 Hz, LOCAL_POSITION_NED 30 Hz, ODOMETRY 30 Hz (frame LOCAL_NED,
  velocity LOCAL_NED as current PX4; optionally BODY_FRD as older PX4), TIMESYNC requests
  10 Hz; MAV_CMD_SET_MESSAGE_INTERVAL changes them; TIMESYNC requests are answered.
* Robustness: malformed bytes are counted and dropped; packets from systems outside
  ``accept_from_systems`` (when set) are dropped; MAVLink 2 signing optional (unsigned or
  wrongly signed packets rejected).
* Plant: the core plant (``core/plant``: ``Plant``, the one the offline loop and the
  simulator node step), NED/FRD, stepped at ``rate_hz`` (250 Hz). ``actuators='ideal'``
  (default) applies the inner loop's thrust and torque exactly; ``'rotors'`` mixes them
  with the core mixer (eq. 44, the priority saturation of PX4's allocator without airmode)
  and flies the rotor model: speed band, first-order motor lag ``motor_time_constant``
  (PX4 SIH models the same, ``SIH_T_TAU``), optional rate limit. Simple ground contact:
  NED z ≤ 0 is above ground; the vehicle rests at z = 0 (no velocity, no rotation) until
  the upward component of the thrust the actuators produce exceeds its weight.
* Estimate: the telemetry carries the true state unless ``estimate_error`` (a
  ``core.plant.disturbances.DisturbanceConfig``; its odometry fields only) makes it an
  estimate: constant position and velocity biases (PX4's EKF2 on SIH: its velocity and the
  derivative of its position disagree by 0.07–0.16 m/s), white noise and a delay, drawn
  once per 250 Hz step from ``estimate_error.seed``. The vehicle's own HOLD and LAND
  control flies on the truth.

Time is simulated: :meth:`VehicleEndpoint.step` advances it by ``1/rate_hz``;
:meth:`run_for` steps without sleeping (deterministic tests); :meth:`start` runs a
background thread that paces the steps to the wall clock. Run it as a demo with
``python -m quad_geometric_control.sim.vehicle_endpoint --help``.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.laws.mixer import Mixer, RotorParams
from ..core.plant.disturbances import DisturbanceConfig, OdometryModel, make_generators
from ..core.plant.vehicle import ACTUATORS, Plant
from ..core.so3 import matrix_from_quat_wxyz, quat_wxyz_from_matrix
from ..core.thrust import LINEAR, ThrustCurve
from ..core.types import RigidBodyState
from ..mavlink import px4
from ..mavlink.messages import discard_partial_frame, mavlink2, message_id, rejection
from ..mavlink.setpoints import ThrustModel
from ..mavlink.signing import apply_signing, load_signing_key
from ..mavlink.transport import TransportOwner, mavutil_connection
from .px4_udp import Px4UdpLink

__all__ = ['VehicleConfig', 'InnerLoopGains', 'AttitudeRateController', 'VehicleEndpoint',
           'main']

_log = logging.getLogger(__name__)

#: PX4 SITL's offboard link target: the companion's port on loopback.
DEFAULT_VEHICLE_URL = 'udpout:127.0.0.1:14540'

#: Streams this vehicle can send, with their default rates (PX4 onboard mode), Hz.
DEFAULT_STREAMS_HZ = {
    'HEARTBEAT': px4.ONBOARD_STREAM_RATES_HZ['HEARTBEAT'],
    'TIMESYNC': px4.ONBOARD_STREAM_RATES_HZ['TIMESYNC'],
    'ATTITUDE_QUATERNION': px4.ONBOARD_STREAM_RATES_HZ['ATTITUDE_QUATERNION'],
    'ATTITUDE': px4.ONBOARD_STREAM_RATES_HZ['ATTITUDE'],
    'LOCAL_POSITION_NED': px4.ONBOARD_STREAM_RATES_HZ['LOCAL_POSITION_NED'],
    'ODOMETRY': px4.ONBOARD_STREAM_RATES_HZ['ODOMETRY'],
    'SYS_STATUS': px4.ONBOARD_STREAM_RATES_HZ['SYS_STATUS'],
    'ESTIMATOR_STATUS': px4.ONBOARD_STREAM_RATES_HZ['ESTIMATOR_STATUS'],
    'EXTENDED_SYS_STATE': px4.ONBOARD_STREAM_RATES_HZ['EXTENDED_SYS_STATE'],
}
#: What PX4 1.14 SIH reports (measured): SYS_STATUS health before / after its pre-arm
#: checks pass, ESTIMATOR_STATUS flags before GPS / settled.
_SYS_HEALTH_EARLY, _SYS_HEALTH_READY = 0x2220803F, 0x3220803F
_EST_FLAGS_EARLY, _EST_FLAGS_READY = 0x00A4, 0x033F

#: PX4 counts a link as having a GCS while its last MAV_TYPE_GCS HEARTBEAT is younger than
#: this (``telemetry_status.HEARTBEAT_TIMEOUT_US``), s.
GCS_TIMEOUT_S = 2.5

_MANUAL_MODES = frozenset({px4.MAIN_MODE_MANUAL, px4.MAIN_MODE_ALTCTL, px4.MAIN_MODE_POSCTL,
                           px4.MAIN_MODE_STABILIZED, px4.MAIN_MODE_ACRO,
                           px4.MAIN_MODE_RATTITUDE})
_E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class InnerLoopGains:
    """Gains of the PX4-like attitude/rate cascade (per axis roll, pitch, yaw).

    att_p : attitude P, rad/s per rad (PX4 MC_ROLL_P, MC_PITCH_P, MC_YAW_P defaults).
    rate_max : rate set-point limits, rad/s (PX4 MC_*RATE_MAX: 220, 220, 200 °/s).
    rate_p : rate loop bandwidth, 1/s (angular acceleration per rad/s of error).
    rate_i : rate loop integral gain, 1/s².
    rate_i_limit : |∫e| limit, rad.
    tau_max : torque limits, N·m.
    """

    att_p: tuple = (6.5, 6.5, 2.8)
    rate_max: tuple = (math.radians(220.0), math.radians(220.0), math.radians(200.0))
    rate_p: tuple = (20.0, 20.0, 12.0)
    rate_i: tuple = (4.0, 4.0, 2.0)
    rate_i_limit: tuple = (0.3, 0.3, 0.3)
    tau_max: tuple = (6.0, 6.0, 2.0)


class AttitudeRateController:
    """PX4-like cascade: attitude error → rate set-point → rate PI → body torque (FRD).

    Pure apart from the integrator state; ``h`` (s) is the sample time.
    """

    def __init__(self, J, h: float, gains: InnerLoopGains | None = None):
        self.J = np.asarray(J, dtype=float)
        self.h = float(h)
        g = gains or InnerLoopGains()
        self.gains = g
        self._att_p = np.array(g.att_p, dtype=float)
        self._rate_max = np.array(g.rate_max, dtype=float)
        self._kp = np.array(g.rate_p, dtype=float)
        self._ki = np.array(g.rate_i, dtype=float)
        self._ilim = np.array(g.rate_i_limit, dtype=float)
        self._tau_max = np.array(g.tau_max, dtype=float)
        self.integral = np.zeros(3)

    def reset(self) -> None:
        self.integral = np.zeros(3)

    def rate_setpoint(self, R, R_d) -> np.ndarray:
        """Body-rate set-point (FRD, rad/s) from the attitude error.

        q_e = q⁻¹ ⊗ q_d (body frame); Ω_sp = 2 sign(w_e) vec(q_e) ⊙ att_p, clamped.
        """
        q = quat_wxyz_from_matrix(R)
        qd = quat_wxyz_from_matrix(R_d)
        w, x, y, z = q[0], -q[1], -q[2], -q[3]            # q⁻¹ (unit)
        a, b, c, d = qd
        ew = w * a - x * b - y * c - z * d
        ex = w * b + x * a + y * d - z * c
        ey = w * c - x * d + y * a + z * b
        ez = w * d + x * c - y * b + z * a
        s = 2.0 if ew >= 0.0 else -2.0
        rate = s * np.array([ex, ey, ez]) * self._att_p
        return np.clip(rate, -self._rate_max, self._rate_max)

    def torque(self, Omega, rate_sp, integrate: bool = True) -> np.ndarray:
        """Body torque (FRD, N·m) tracking ``rate_sp`` (rad/s) from body rate Ω (rad/s)."""
        Omega = np.asarray(Omega, dtype=float)
        rate_sp = np.clip(np.asarray(rate_sp, dtype=float), -self._rate_max, self._rate_max)
        e = rate_sp - Omega
        if integrate:
            self.integral = np.clip(self.integral + e * self.h, -self._ilim, self._ilim)
        acc = self._kp * e + self._ki * self.integral
        J = self.J
        JW = J @ Omega
        gyro = np.array([Omega[1] * JW[2] - Omega[2] * JW[1],
                         Omega[2] * JW[0] - Omega[0] * JW[2],
                         Omega[0] * JW[1] - Omega[1] * JW[0]])
        return np.clip(J @ acc + gyro, -self._tau_max, self._tau_max)


@dataclass(frozen=True)
class VehicleConfig:
    """Configuration of :class:`VehicleEndpoint` (SI units, NED/FRD).

    url : the link (default ``udpout:127.0.0.1:14540``): ``udpout:HOST:PORT`` is PX4's UDP
        link (:class:`~.px4_udp.Px4UdpLink`: sends to PORT, partner locked by the first
        datagram); anything else a mavutil connection string.
    local_port : ``udpout`` only: the port the vehicle binds (PX4 SITL: 14580 + instance;
        0 = any free port).
    system_id, component_id : our MAVLink ids (PX4: 1, 1).
    rate_hz : plant and inner-loop rate, Hz.
    mass : kg; J : (3,) principal inertia, kg m² (the paper's vehicle); g : m/s².
    hover_thrust : normalised hover thrust defining the thrust model
        (f = m g c(u) / c(hover_thrust)), used unless ``thrust_model`` is given.
    thrust_curve : c(u), the motors' thrust curve (:class:`~..core.thrust.ThrustCurve`,
        default linear as SIH; gz_x500: ``ThrustCurve.rotor_speed(150, 1000)``, hovering at
        0.60), used with ``hover_thrust``.
    thrust_model : explicit :class:`ThrustModel` (overrides ``hover_thrust``).
    of_loss_timeout_s : COM_OF_LOSS_T, s.
    offboard_loss_action : ``'hold'`` or ``'land'``.
    stream_rates_hz : message name → rate, Hz (0 disables); defaults: PX4 onboard mode.
    odometry_velocity_frame : ``'local_ned'`` (current PX4) or ``'body_frd'`` (older PX4).
    accept_from_systems : if set, packets from other source system ids are dropped.
    signing_key / signing_key_file : optional MAVLink 2 signing key (32 bytes).
    initial_mode : mode after boot (default HOLD = AUTO.LOITER).
    initial_yaw : heading at boot, rad (NED, from north).
    boot_time_s : the vehicle clock at simulation time 0, s (time since "boot").
    disarm_preflight_s : auto-disarm if armed without taking off (COM_DISARM_PRFLT), s;
        None disables.
    disarm_land_s : auto-disarm after touchdown in LAND (COM_DISARM_LAND), s.
    land_speed : LAND descent rate, m/s (MPC_LAND_SPEED).
    gains : :class:`InnerLoopGains`.
    actuators : ``'ideal'`` (thrust and torque applied exactly) or ``'rotors'`` (mixed to
        rotor speeds, through the rotor model; core/plant/vehicle.py).
    rotor : RotorParams of the rotors (k_f, c_τf, arm, speed band); rotors only.
    motor_time_constant : τ_m, s (0 = instantaneous); rotor_accel_max : rad/s² (0 = none).
    linear_drag : air drag D, N·s/m: the force −D v on the body (PX4 SIH: SIH_KDV, 1 N·s/m
        on its 1 kg); 0 = none.
    estimator_ready_s : simulation time after which SYS_STATUS reports the pre-arm checks
        passed and ESTIMATOR_STATUS a full position solution (before: PX4's early flags), s.
    estimate_error : what the telemetry's estimate gets wrong (module docstring): the
        odometry fields of a DisturbanceConfig (``position_bias_ned``, ``velocity_bias_ned``
        m, m/s; ``*_std``; ``delay_steps`` in 250 Hz steps; ``seed``). Default: the truth.
    """

    url: str = DEFAULT_VEHICLE_URL
    local_port: int = 0
    system_id: int = 1
    component_id: int = 1
    rate_hz: float = 250.0
    mass: float = 4.34
    J: tuple = (0.0820, 0.0845, 0.1377)
    g: float = 9.81
    hover_thrust: float = 0.5
    thrust_curve: ThrustCurve = LINEAR
    thrust_model: ThrustModel | None = None
    of_loss_timeout_s: float = px4.COM_OF_LOSS_T_DEFAULT
    offboard_loss_action: str = 'hold'
    stream_rates_hz: dict = field(default_factory=lambda: dict(DEFAULT_STREAMS_HZ))
    odometry_velocity_frame: str = 'local_ned'
    accept_from_systems: tuple | None = None
    signing_key: bytes | None = None
    signing_key_file: str | None = None
    initial_mode: px4.FlightMode = px4.HOLD
    initial_yaw: float = 0.0
    boot_time_s: float = 10.0
    disarm_preflight_s: float | None = 10.0
    disarm_land_s: float = 2.0
    land_speed: float = 0.7
    gains: InnerLoopGains = field(default_factory=InnerLoopGains)
    actuators: str = 'ideal'
    rotor: RotorParams = field(default_factory=RotorParams)
    motor_time_constant: float = 0.0
    rotor_accel_max: float = 0.0
    linear_drag: float = 0.0
    estimator_ready_s: float = 0.0
    estimate_error: DisturbanceConfig = field(default_factory=DisturbanceConfig)

    def __post_init__(self):
        for name in ('rate_hz', 'mass', 'g', 'of_loss_timeout_s', 'land_speed'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'VehicleConfig.{name} must be finite and > 0, got {v!r}')
        if len(self.J) != 3 or not all(math.isfinite(x) and x > 0 for x in self.J):
            raise ValueError(f'VehicleConfig.J must be 3 positive inertias (kg m^2), got {self.J!r}')
        if not (isinstance(self.local_port, int) and 0 <= self.local_port <= 65535):
            raise ValueError(f'VehicleConfig.local_port must be a port in [0, 65535], '
                             f'got {self.local_port!r}')
        if not isinstance(self.thrust_curve, ThrustCurve):
            raise ValueError(f'VehicleConfig.thrust_curve must be a ThrustCurve, '
                             f'got {self.thrust_curve!r}')
        if self.actuators not in ACTUATORS:
            raise ValueError(f'VehicleConfig.actuators must be one of {list(ACTUATORS)}, '
                             f'got {self.actuators!r}')
        for name in ('motor_time_constant', 'rotor_accel_max', 'linear_drag'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f'VehicleConfig.{name} must be finite and >= 0, got {v!r}')
        if self.offboard_loss_action not in ('hold', 'land'):
            raise ValueError("offboard_loss_action must be 'hold' or 'land', "
                             f'got {self.offboard_loss_action!r}')
        if self.odometry_velocity_frame not in ('local_ned', 'body_frd'):
            raise ValueError("odometry_velocity_frame must be 'local_ned' or 'body_frd', "
                             f'got {self.odometry_velocity_frame!r}')
        for name, rate in self.stream_rates_hz.items():
            if name not in DEFAULT_STREAMS_HZ:
                raise ValueError(f'stream {name!r} not supported; supported: {sorted(DEFAULT_STREAMS_HZ)}')
            if not (math.isfinite(rate) and rate >= 0):
                raise ValueError(f'stream_rates_hz[{name!r}] must be >= 0 Hz, got {rate!r}')
        for name in ('system_id', 'component_id'):
            v = getattr(self, name)
            if not (isinstance(v, int) and 1 <= v <= 255):
                raise ValueError(f'VehicleConfig.{name} must be an integer in [1, 255], got {v!r}')

    def make_thrust_model(self) -> ThrustModel:
        if self.thrust_model is not None:
            return self.thrust_model
        return ThrustModel.from_hover_thrust(self.hover_thrust, self.mass, self.g,
                                             self.thrust_curve)


class _Writer:
    def __init__(self, vehicle: 'VehicleEndpoint'):
        self._v = vehicle

    def write(self, buf) -> None:
        self._v._write(bytes(buf))


@dataclass
class VehicleStats:
    """What the vehicle received and did."""

    rx_messages: int = 0
    rx_bad: int = 0
    rx_signature_rejected: int = 0
    rx_foreign: int = 0
    setpoints_accepted: int = 0
    setpoints_ignored: int = 0    # addressed to another system
    tx_messages: int = 0
    statustext_dropped: int = 0   # no GCS on the link (PX4 sends STATUSTEXT only to one)


class VehicleEndpoint(TransportOwner):
    """PX4-like MAVLink vehicle around the core plant (see the module docstring).

    Parameters
    ----------
    config : :class:`VehicleConfig`.
    connection : transport to adopt instead of opening ``config.url`` (``recv()`` →
        bytes, ``write(bytes)``, ``close()``).
    plant : a core ``Plant`` with step ``1/rate_hz`` to fly instead of the one the
        configuration describes (its state is the vehicle's).
    logger : ``logging.Logger``.
    """

    def __init__(self, config: VehicleConfig | None = None, *, connection=None, plant=None,
                 logger: logging.Logger | None = None):
        self.config = cfg = config or VehicleConfig()
        self._log = logger or _log
        self._injected = connection
        self._conn = None
        self._mav = None
        self.h = 1.0 / cfg.rate_hz
        self.thrust_model = cfg.make_thrust_model()
        self.J = np.diag(np.asarray(cfg.J, dtype=float))
        self.inner = AttitudeRateController(self.J, self.h, cfg.gains)
        cy, sy = math.cos(cfg.initial_yaw), math.sin(cfg.initial_yaw)
        R0 = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        #: The simulated vehicle (core/plant), on the ground with its rotors at idle.
        self.plant = plant if plant is not None else Plant(
            cfg.mass, self.J, self.h, g=cfg.g, integrator='implicit', actuators=cfg.actuators,
            rotor=cfg.rotor, motor_time_constant=cfg.motor_time_constant,
            rotor_accel_max=cfg.rotor_accel_max, linear_drag=cfg.linear_drag,
            state=RigidBodyState(R=R0, b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3)),
            rotor_speed=cfg.rotor.omega_min)
        #: the telemetry's estimate of the state (None: the truth)
        self._estimator = (OdometryModel(cfg.estimate_error,
                                         make_generators(cfg.estimate_error.seed)['odom'])
                           if cfg.estimate_error.has_odometry_error else None)
        self.estimate = self._estimator.measure(self.state) if self._estimator else None
        #: the allocator of the inner loop's wrench to the rotors (rotors only)
        self._mixer = Mixer(cfg.rotor) if self.plant.rotors is not None else None
        self.landed = True
        self.armed = False
        self.mode: px4.FlightMode = cfg.initial_mode
        self.failsafe = False
        self.stats = VehicleStats()
        #: (t, command, params, result) of every command addressed to this vehicle.
        self.command_log: list[tuple] = []
        #: Last accepted setpoint: dict(kind, R_d | rates, thrust, t), or None.
        self.setpoint: dict | None = None
        self.last_setpoint_time = -math.inf
        #: Inject faults: while True, nothing is sent or received (a dead radio).
        self.link_down = False
        self._gcs_heartbeat_t: float | None = None      # vehicle time of the last GCS HEARTBEAT
        self._f = 0.0
        self._tau = np.zeros(3)
        self._u = 0.0
        self._hold_b = np.zeros(3)
        self._hold_yaw = cfg.initial_yaw
        self._armed_at = None
        self._touchdown_at = None
        self._taken_off = False
        self._streams = {}
        for name, rate in cfg.stream_rates_hz.items():
            self._set_stream(name, rate)
        self._lock = threading.RLock()
        self._thread = None
        self._stop_evt = threading.Event()

    # ------------------------------------------------------------------ life cycle
    def open(self) -> 'VehicleEndpoint':
        """Open the transport and the parser (idempotent)."""
        if self._mav is not None:
            return self
        cfg = self.config
        key = cfg.signing_key
        if cfg.signing_key_file is not None:
            key = load_signing_key(cfg.signing_key_file)
        if self._injected is not None:
            self._conn = self._injected
        elif cfg.url.startswith('udpout:'):
            host, _, port = cfg.url[len('udpout:'):].rpartition(':')
            if not host or not port.isdigit():
                raise ValueError(f'udpout URL must be udpout:HOST:PORT, got {cfg.url!r}')
            self._conn = Px4UdpLink(host, int(port), cfg.local_port)
        else:
            self._conn = mavutil_connection(cfg.url, cfg.system_id, cfg.component_id)
        mav = mavlink2.MAVLink(_Writer(self), srcSystem=cfg.system_id, srcComponent=cfg.component_id)
        mav.robust_parsing = True
        if key is not None:
            apply_signing(mav, key, link_id=0)
        self._mav = mav
        self._log.info('vehicle %d/%d on %s, mode %s%s', cfg.system_id, cfg.component_id,
                       cfg.url if self._injected is None else type(self._conn).__name__,
                       self.mode.name, ' (signing on)' if key is not None else '')
        return self

    def close(self) -> None:
        self.stop()
        self._close_transport()

    # ------------------------------------------------------------------ clocks
    @property
    def state(self) -> RigidBodyState:
        """Plant state (core frame), simulation time ``state.t`` (s)."""
        return self.plant.state

    @property
    def t(self) -> float:
        """Simulation time, s."""
        return self.state.t

    def vehicle_time(self) -> float:
        """The vehicle's clock (time since boot), s."""
        return self.config.boot_time_s + self.state.t

    def _time_boot_ms(self) -> int:
        return int(self.vehicle_time() * 1e3) & 0xFFFFFFFF

    def _time_usec(self) -> int:
        return int(self.vehicle_time() * 1e6)

    def _time_ns(self) -> int:
        return max(1, int(round(self.vehicle_time() * 1e9)))

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        """One cycle: receive, supervise modes, control, integrate, send due messages."""
        if self._mav is None:
            raise RuntimeError('VehicleEndpoint.step() before open()')
        with self._lock:
            self._receive()
            self._supervise()
            self._control()
            self._integrate()
            if self._estimator is not None:
                self.estimate = self._estimator.measure(self.state)
            self._send_streams()

    def run_for(self, seconds: float) -> None:
        """Step for ``seconds`` of simulation time, as fast as possible (no sleeping)."""
        for _ in range(int(round(seconds * self.config.rate_hz))):
            self.step()

    def start(self) -> None:
        """Run :meth:`step` in a background thread paced to the wall clock."""
        if self._thread is not None:
            return
        self.open()
        self._stop_evt.clear()
        self._thread = threading.Thread(target=self._run_realtime, name='vehicle-endpoint',
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the background thread (if running)."""
        if self._thread is None:
            return
        self._stop_evt.set()
        self._thread.join(timeout=2.0)
        self._thread = None

    def _run_realtime(self) -> None:
        t0 = time.monotonic()
        k = 0
        while not self._stop_evt.is_set():
            self.step()
            k += 1
            delay = t0 + k * self.h - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:          # fell far behind (debugger, suspend): re-anchor
                t0, k = time.monotonic(), 0

    # ------------------------------------------------------------------ faults / pilot
    def force_mode(self, mode: px4.FlightMode, reason: str = 'pilot') -> None:
        """Switch mode as the pilot (RC) or a failsafe would, bypassing MAVLink."""
        with self._lock:
            self._enter_mode(mode, reason)

    def inject_bytes(self, data: bytes) -> None:
        """Parse bytes as if received on the link (for fuzzing without a socket)."""
        with self._lock:
            self._feed(bytes(data))

    # ------------------------------------------------------------------ receive
    def _receive(self) -> None:
        for _ in range(256):
            try:
                data = self._conn.recv()
            except OSError:
                break
            if not data:
                break
            if self.link_down:
                continue
            if isinstance(data, str):
                data = data.encode('latin-1')
            self._feed(data)

    def _feed(self, data: bytes) -> None:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # never let bytes from the wire stop the vehicle
            self.stats.rx_bad += 1
            self._mav.buf = bytearray()
            self._mav.buf_index = 0
            return
        if discard_partial_frame(self._mav):       # UDP: a datagram holds whole packets
            self.stats.rx_bad += 1
        for msg in msgs:
            why = rejection(msg)
            if why is not None:
                if why == 'signature':
                    self.stats.rx_signature_rejected += 1
                else:
                    self.stats.rx_bad += 1
                continue
            mtype = msg.get_type()
            allowed = self.config.accept_from_systems
            if allowed is not None and msg.get_srcSystem() not in allowed:
                self.stats.rx_foreign += 1
                continue
            self.stats.rx_messages += 1
            handler = getattr(self, f'_on_{mtype.lower()}', None)
            if handler is not None:
                handler(msg)

    def _target_ok(self, target_system: int, target_component: int) -> bool:
        cfg = self.config
        return target_system == cfg.system_id and target_component in (cfg.component_id, 0)

    def _on_set_attitude_target(self, msg) -> None:
        cfg = self.config
        if msg.target_system not in (0, cfg.system_id) or msg.target_component not in (0, cfg.component_id):
            self.stats.setpoints_ignored += 1
            return
        mask = int(msg.type_mask)
        attitude = not (mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
        rates = (not (mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE)
                 and not (mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE))
        prev_u = self.setpoint['thrust'] if self.setpoint else 0.0
        u = prev_u if mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE else float(msg.thrust)
        if not math.isfinite(u):
            self.stats.setpoints_ignored += 1
            return
        if attitude:
            try:
                R_d = matrix_from_quat_wxyz(msg.q)
            except ValueError:
                self.stats.setpoints_ignored += 1
                return
            sp = {'kind': 'attitude', 'R_d': R_d, 'thrust': u}
        elif rates:
            yaw = 0.0 if mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE \
                else float(msg.body_yaw_rate)
            w = np.array([float(msg.body_roll_rate), float(msg.body_pitch_rate), yaw])
            if not np.all(np.isfinite(w)):
                self.stats.setpoints_ignored += 1
                return
            sp = {'kind': 'body_rates', 'rates': w, 'thrust': u}
        else:
            self.stats.setpoints_ignored += 1      # PX4 ignores this combination
            return
        sp['t'] = self.t
        self.setpoint = sp
        self.last_setpoint_time = self.t           # offboard proof of life
        self.stats.setpoints_accepted += 1

    def _on_timesync(self, msg) -> None:
        if int(msg.tc1) == 0:
            self._send(mavlink2.MAVLink_timesync_message(self._time_ns(), int(msg.ts1)))

    def _on_command_long(self, msg) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        self._on_command(msg, params)

    def _on_command_int(self, msg) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z)
        self._on_command(msg, params)

    def _on_command(self, msg, params) -> None:
        command = int(msg.command)
        if not self._target_ok(msg.target_system, msg.target_component):
            self._ack(msg, command, mavlink2.MAV_RESULT_FAILED)
            return
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._cmd_arm_disarm(params)
        elif command == mavlink2.MAV_CMD_DO_SET_MODE:
            result = self._cmd_set_mode(params)
        elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._cmd_message_interval(params)
        else:
            result = mavlink2.MAV_RESULT_UNSUPPORTED
        self.command_log.append((self.t, command, tuple(params), result))
        self._ack(msg, command, result)

    def _ack(self, msg, command: int, result: int) -> None:
        self._send(mavlink2.MAVLink_command_ack_message(
            command=command, result=result, progress=0, result_param2=0,
            target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent()))

    # ------------------------------------------------------------------ commands
    def offboard_available(self) -> bool:
        """PX4's offboard signal: a setpoint younger than COM_OF_LOSS_T."""
        return self.t - self.last_setpoint_time < self.config.of_loss_timeout_s

    def _cmd_arm_disarm(self, params) -> int:
        action = int(round(params[0]))
        forced = int(round(params[1])) == int(px4.FORCE_ARM_DISARM_MAGIC)
        if action == 1:
            if self.armed:
                return mavlink2.MAV_RESULT_ACCEPTED
            if not forced and self.mode == px4.OFFBOARD and not self.offboard_available():
                self._statustext(mavlink2.MAV_SEVERITY_CRITICAL,
                                 'Arming denied: no offboard signal')
                return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
            if not forced and self.mode.main in _MANUAL_MODES:
                self._statustext(mavlink2.MAV_SEVERITY_CRITICAL,
                                 'Arming denied: manual control lost')
                return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_armed(True, 'arm command')
            return mavlink2.MAV_RESULT_ACCEPTED
        if action == 0:
            if not self.armed:
                return mavlink2.MAV_RESULT_ACCEPTED
            if not self.landed and not forced:
                self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, 'Disarming denied: not landed')
                return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_armed(False, 'disarm command')
            return mavlink2.MAV_RESULT_ACCEPTED
        self._statustext(mavlink2.MAV_SEVERITY_CRITICAL,
                         f'Unsupported ARM_DISARM param: {params[0]:.3f}')
        return mavlink2.MAV_RESULT_UNSUPPORTED          # Commander's default result

    def _cmd_set_mode(self, params) -> int:
        base_mode = _uint8(params[0])
        main = _uint8(params[1])
        sub = _uint8(params[2])
        if not base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink2.MAV_RESULT_ACCEPTED        # base-mode-only requests: no change here
        if main == px4.MAIN_MODE_OFFBOARD:
            target = px4.OFFBOARD
        elif main == px4.MAIN_MODE_AUTO and sub == px4.SUB_MODE_AUTO_LOITER:
            target = px4.HOLD
        elif main == px4.MAIN_MODE_AUTO and sub == px4.SUB_MODE_AUTO_LAND:
            target = px4.LAND
        elif main in _MANUAL_MODES or main == px4.MAIN_MODE_AUTO:
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL,
                             f'{px4.FlightMode(main, sub).name} mode not available')
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        else:
            # PX4: no mode branch matches (e.g. the packed word cast to uint8 = 0), the
            # transition is "not changed" and the command is still ACCEPTED.
            return mavlink2.MAV_RESULT_ACCEPTED
        if target == px4.OFFBOARD and not self.offboard_available():
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL,
                             'Offboard mode not available: no offboard signal')
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        self._enter_mode(target, 'DO_SET_MODE')
        return mavlink2.MAV_RESULT_ACCEPTED

    def _cmd_message_interval(self, params) -> int:
        msg_id = int(round(params[0]))
        interval_us = float(params[1])
        name = next((n for n in DEFAULT_STREAMS_HZ if message_id(n) == msg_id), None)
        if not math.isfinite(interval_us):
            return mavlink2.MAV_RESULT_FAILED
        if name is None:           # a stream this vehicle never sends: stopping it is a no-op
            return (mavlink2.MAV_RESULT_ACCEPTED if interval_us < 0 and msg_id in mavlink2.mavlink_map
                    else mavlink2.MAV_RESULT_FAILED)
        if interval_us < 0:
            rate = 0.0
        elif interval_us == 0:
            rate = DEFAULT_STREAMS_HZ[name]
        else:
            rate = 1e6 / interval_us
        self._set_stream(name, rate)
        return mavlink2.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ modes
    def _enter_mode(self, mode: px4.FlightMode, reason: str) -> None:
        if mode == self.mode:
            return
        self._log.info('vehicle: %s -> %s (%s)', self.mode.name, mode.name, reason)
        if mode in (px4.HOLD, px4.LAND):
            self._hold_b = self.state.b.copy()
            self._hold_yaw = _yaw_of(self.state.R)
        if reason != 'offboard loss':
            self.failsafe = False
        self.mode = mode
        self.inner.reset()

    def _set_armed(self, armed: bool, reason: str) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        self._log.info('vehicle: %s (%s)', 'armed' if armed else 'disarmed', reason)
        self.inner.reset()
        self._armed_at = self.t if armed else None
        self._taken_off = False
        if not armed:
            self.failsafe = False

    def _supervise(self) -> None:
        cfg = self.config
        if self.mode == px4.OFFBOARD and not self.offboard_available():
            action = px4.HOLD if cfg.offboard_loss_action == 'hold' else px4.LAND
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL,
                             f'Failsafe: offboard lost, switching to {action.name}')
            self._log.warning('vehicle: offboard signal lost for %.2f s (> COM_OF_LOSS_T)',
                              self.t - self.last_setpoint_time)
            self._enter_mode(action, 'offboard loss')
            self.failsafe = True
        if self.armed and not self._taken_off and cfg.disarm_preflight_s is not None \
                and self._armed_at is not None and self.t - self._armed_at > cfg.disarm_preflight_s:
            self._set_armed(False, f'no takeoff within {cfg.disarm_preflight_s} s (COM_DISARM_PRFLT)')
        if self.armed and self.mode == px4.LAND and self.landed and self._touchdown_at is not None \
                and self.t - self._touchdown_at > cfg.disarm_land_s:
            self._set_armed(False, 'landed (COM_DISARM_LAND)')

    # ------------------------------------------------------------------ control
    def _control(self) -> None:
        s = self.state
        if not self.armed:
            self._f, self._tau, self._u = 0.0, np.zeros(3), 0.0
            return
        if self.mode == px4.OFFBOARD:
            sp = self.setpoint
            if sp is None:
                self._f, self._tau = 0.0, np.zeros(3)
                return
            self._u = sp['thrust']
            f = self.thrust_model.force(self._u)
            rate_sp = (self.inner.rate_setpoint(s.R, sp['R_d']) if sp['kind'] == 'attitude'
                       else sp['rates'])
        elif self.mode in (px4.HOLD, px4.LAND):
            if self.landed and (self.mode == px4.LAND or not self._taken_off):
                self._f, self._tau = 0.0, np.zeros(3)     # idle on the ground
                return
            R_d, f = self._hold_attitude_thrust()
            rate_sp = self.inner.rate_setpoint(s.R, R_d)
        else:
            self._f, self._tau = 0.0, np.zeros(3)
            return
        self._f = f
        self._tau = self.inner.torque(s.Omega, rate_sp, integrate=not self.landed)

    def _hold_attitude_thrust(self):
        """Position hold (HOLD) or constant-rate descent (LAND): R_d and f (N)."""
        cfg = self.config
        s = self.state
        e = s.b - self._hold_b
        a = np.empty(3)
        a[:2] = -1.5 * e[:2] - 2.0 * s.v[:2]
        if self.mode == px4.LAND:
            a[2] = -2.0 * (s.v[2] - cfg.land_speed)
        else:
            a[2] = -3.0 * e[2] - 3.0 * s.v[2]
        a = np.clip(a, -4.0, 4.0)
        T = cfg.mass * (a - cfg.g * _E3)                 # thrust force wanted, NED
        b3 = -T / np.linalg.norm(T)
        # limit tilt to 35 deg
        cmax = math.cos(math.radians(35.0))
        if b3[2] < cmax:
            h = math.hypot(b3[0], b3[1])
            sxy = math.sqrt(1.0 - cmax * cmax)
            b3 = np.array([b3[0] / h * sxy, b3[1] / h * sxy, cmax])
        b1c = np.array([math.cos(self._hold_yaw), math.sin(self._hold_yaw), 0.0])
        b2 = np.cross(b3, b1c)
        b2 /= np.linalg.norm(b2)
        b1 = np.cross(b2, b3)
        R_d = np.column_stack([b1, b2, b3])   # b3: body z (down); thrust acts along −b3
        f = float(max(0.0, -T @ s.R[:, 2]))
        return R_d, f

    def _integrate(self) -> None:
        s = self.state
        cfg = self.config
        plant = self.plant
        weight = cfg.mass * cfg.g
        w_sq = (None if self._mixer is None
                else self._mixer.mix(self._f, self._tau).omega_sq)
        f_a, _ = plant.actuate(self._f, self._tau, w_sq)
        up_thrust = f_a * s.R[2, 2]                      # −f R e3 · (−e3)
        if self.landed:
            if self.armed and up_thrust > weight:
                self.landed = False
                self._taken_off = True
                self._touchdown_at = None
                self._log.info('vehicle: takeoff at t = %.2f s', s.t)
            else:
                plant.integrate()   # time and rotors advance; the ground holds the body
                plant.place(RigidBodyState(R=s.R, b=np.array([s.b[0], s.b[1], 0.0]),
                                           v=np.zeros(3), Omega=np.zeros(3)))
                return
        new = plant.integrate()
        if new.b[2] > 0.0 or (new.b[2] >= 0.0 and new.v[2] > 0.0):   # touchdown
            self.landed = True
            self._touchdown_at = new.t
            self.inner.reset()
            plant.place(RigidBodyState(R=_level(new.R), b=np.array([new.b[0], new.b[1], 0.0]),
                                       v=np.zeros(3), Omega=np.zeros(3)))
            self._log.info('vehicle: touchdown at t = %.2f s', new.t)

    # ------------------------------------------------------------------ sending
    def _set_stream(self, name: str, rate_hz: float) -> None:
        interval = math.inf if rate_hz <= 0 else 1.0 / rate_hz
        prev = self._streams.get(name)
        nxt = self.state.t if prev is None else min(prev[1], self.state.t + interval)
        self._streams[name] = [interval, nxt]

    def stream_rate_hz(self, name: str) -> float:
        interval = self._streams[name][0]
        return 0.0 if math.isinf(interval) else 1.0 / interval

    def _send_streams(self) -> None:
        t = self.state.t
        for name, slot in self._streams.items():
            interval, due = slot
            if math.isinf(interval) or t + 1e-9 < due:
                continue
            slot[1] = due + interval if t - due < interval else t + interval
            self._send(self._build(name))

    def _build(self, name: str):
        s = self.state
        if name == 'HEARTBEAT':
            return self._heartbeat()
        if name == 'TIMESYNC':
            return mavlink2.MAVLink_timesync_message(0, self._time_ns())
        ready = s.t >= self.config.estimator_ready_s
        if name == 'SYS_STATUS':
            health = _SYS_HEALTH_READY if ready else _SYS_HEALTH_EARLY
            return mavlink2.MAVLink_sys_status_message(
                0x220002D, 0x221002D, health, 0, 16000, -1, -1, 0, 0, 0, 0, 0, 0)
        if name == 'ESTIMATOR_STATUS':
            return mavlink2.MAVLink_estimator_status_message(
                self._time_usec(), _EST_FLAGS_READY if ready else _EST_FLAGS_EARLY,
                0.0, 0.01, 0.01, 0.0, 0.0, 0.0, 0.3, 0.04)
        if name == 'EXTENDED_SYS_STATE':
            landed = (mavlink2.MAV_LANDED_STATE_ON_GROUND if self.landed
                      else mavlink2.MAV_LANDED_STATE_IN_AIR)
            return mavlink2.MAVLink_extended_sys_state_message(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, landed)
        s = self.estimate or s        # what PX4's estimator would report
        q = quat_wxyz_from_matrix(s.R)
        w = s.Omega
        if name == 'ATTITUDE_QUATERNION':
            return mavlink2.MAVLink_attitude_quaternion_message(
                self._time_boot_ms(), float(q[0]), float(q[1]), float(q[2]), float(q[3]),
                float(w[0]), float(w[1]), float(w[2]), [0.0, 0.0, 0.0, 0.0])
        if name == 'ATTITUDE':
            roll, pitch, yaw = _euler_zyx(s.R)
            return mavlink2.MAVLink_attitude_message(self._time_boot_ms(), roll, pitch, yaw,
                                                     float(w[0]), float(w[1]), float(w[2]))
        if name == 'LOCAL_POSITION_NED':
            return mavlink2.MAVLink_local_position_ned_message(
                self._time_boot_ms(), *(float(x) for x in s.b), *(float(x) for x in s.v))
        if name == 'ODOMETRY':
            if self.config.odometry_velocity_frame == 'body_frd':
                child, vel = mavlink2.MAV_FRAME_BODY_FRD, s.R.T @ s.v
            else:
                child, vel = mavlink2.MAV_FRAME_LOCAL_NED, s.v
            nan21 = [float('nan')] * 21
            return mavlink2.MAVLink_odometry_message(
                self._time_usec(), mavlink2.MAV_FRAME_LOCAL_NED, child,
                *(float(x) for x in s.b), [float(x) for x in q], *(float(x) for x in vel),
                float(w[0]), float(w[1]), float(w[2]), nan21, nan21,
                reset_counter=0, estimator_type=mavlink2.MAV_ESTIMATOR_TYPE_AUTOPILOT,
                quality=100)
        raise ValueError(f'no builder for stream {name!r}')

    def _heartbeat(self):
        base = px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= px4.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode.main == px4.MAIN_MODE_AUTO:
            base |= (mavlink2.MAV_MODE_FLAG_AUTO_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
                     | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED)
        elif self.mode == px4.OFFBOARD:
            base |= mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            status = mavlink2.MAV_STATE_CRITICAL if self.failsafe else mavlink2.MAV_STATE_ACTIVE
        else:
            status = mavlink2.MAV_STATE_STANDBY
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base,
            self.mode.custom_mode, status, 3)

    def _statustext(self, severity: int, text: str) -> None:
        # STATUSTEXT.text is char[50]; keep messages within one chunk
        self._log.info('vehicle STATUSTEXT: %s', text)
        if self.gcs_connected:
            self._send(mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))
        else:
            self.stats.statustext_dropped += 1

    @property
    def gcs_connected(self) -> bool:
        """A MAV_TYPE_GCS HEARTBEAT arrived within the last 2.5 s of vehicle time (PX4's
        ``is_gcs_connected()``, which gates STATUSTEXT)."""
        return self._gcs_heartbeat_t is not None and self.t - self._gcs_heartbeat_t <= GCS_TIMEOUT_S

    def _on_heartbeat(self, msg) -> None:
        if msg.type == mavlink2.MAV_TYPE_GCS:
            self._gcs_heartbeat_t = self.t

    def _send(self, msg) -> None:
        if self._mav is None:
            return
        self._mav.send(msg)

    def _write(self, buf: bytes) -> None:
        if self.link_down:
            return
        try:
            self._conn.write(buf)
            self.stats.tx_messages += 1
        except OSError:
            pass


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------

def _uint8(x: float) -> int:
    """C's (uint8_t) cast of a float as PX4 does it (truncate, keep the low byte)."""
    if not math.isfinite(x):
        return 0
    return int(x) & 0xFF


def _yaw_of(R) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def _euler_zyx(R):
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def _level(R) -> np.ndarray:
    """The attitude with the same heading and zero roll/pitch (resting on the ground)."""
    yaw = _yaw_of(R)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------

def main(argv=None) -> int:
    """Run the demo vehicle in real time until Ctrl-C (or ``--duration``)."""
    p = argparse.ArgumentParser(
        prog='python -m quad_geometric_control.sim.vehicle_endpoint',
        description='PX4-like MAVLink test vehicle (the core plant: LGVI, optionally rotors '
                    'with motor lag). Not PX4: a fixture that speaks the offboard protocol, '
                    'for demos and tests.')
    p.add_argument('--url', default=DEFAULT_VEHICLE_URL,
                   help='mavutil connection (default %(default)s: send to the companion '
                        'port, like PX4 SITL)')
    p.add_argument('--sysid', type=int, default=1, help='MAVLink system id (default 1)')
    p.add_argument('--compid', type=int, default=1, help='MAVLink component id (default 1)')
    p.add_argument('--rate', type=float, default=250.0, help='plant rate, Hz (default 250)')
    p.add_argument('--mass', type=float, default=4.34, help='mass, kg (default 4.34)')
    p.add_argument('--hover-thrust', type=float, default=0.5,
                   help='normalised hover thrust of the thrust model (default 0.5)')
    p.add_argument('--thrust-curve', choices=('linear', 'quadratic', 'rotor_speed'),
                   default='linear', help="the motors' thrust curve c(u): linear (SIH, "
                   "default), quadratic (PX4's THR_MDL_FAC model, --thrust-curve-k) or "
                   'rotor_speed (thrust ∝ ω², ω linear in u: --thrust-curve-omega)')
    p.add_argument('--thrust-curve-k', type=float, default=0.0,
                   help='quadratic: THR_MDL_FAC in [0, 1] (default 0)')
    p.add_argument('--thrust-curve-omega', type=float, nargs=2, default=(150.0, 1000.0),
                   metavar=('W0', 'W1'), help='rotor_speed: rotor speed at u = 0 and u = 1, '
                   'rad/s (default 150 1000: gz_x500, hovering at --hover-thrust 0.60)')
    p.add_argument('--local-port', type=int, default=0,
                   help='udpout: the port the vehicle binds (PX4 SITL: 14580 + instance; '
                        'default 0: any)')
    p.add_argument('--of-loss-timeout', type=float, default=px4.COM_OF_LOSS_T_DEFAULT,
                   help='COM_OF_LOSS_T, s (default 1.0)')
    p.add_argument('--offboard-loss-action', choices=('hold', 'land'), default='hold')
    p.add_argument('--odometry-velocity-frame', choices=('local_ned', 'body_frd'),
                   default='local_ned')
    p.add_argument('--signing-key-file', default=None,
                   help='32-byte MAVLink 2 signing key (raw or 64 hex digits)')
    p.add_argument('--actuators', choices=ACTUATORS, default='ideal',
                   help='ideal: thrust and torque applied exactly (default); rotors: mixed to '
                        'rotor speeds through the rotor model')
    rp = RotorParams()
    p.add_argument('--motor-time-constant', type=float, default=0.0,
                   help='rotors: first-order rotor-speed lag, s (default 0: instantaneous)')
    p.add_argument('--rotor-accel-max', type=float, default=0.0,
                   help='rotors: rotor-speed rate limit, rad/s^2 (default 0: none)')
    p.add_argument('--linear-drag', type=float, default=0.0,
                   help='air drag D, N s/m: the force -D v on the body (PX4 SIH: 1 N s/m on '
                        '1 kg; default 0: none)')
    p.add_argument('--k-f', type=float, default=rp.k_f,
                   help='rotors: thrust coefficient, N s^2/rad^2 (default %(default)s)')
    p.add_argument('--c-tauf', type=float, default=rp.c_tauf,
                   help='rotors: torque-to-thrust ratio, m (default %(default)s)')
    p.add_argument('--arm-length', type=float, default=rp.D,
                   help='rotors: arm length, m (default %(default)s)')
    p.add_argument('--rotor-speed-min', type=float, default=rp.omega_min,
                   help='rotors: idle speed, rad/s (default %(default)s)')
    p.add_argument('--rotor-speed-max', type=float, default=rp.omega_max,
                   help='rotors: top speed, rad/s (default %(default)s)')
    p.add_argument('--velocity-bias-ned', type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=('N', 'E', 'D'), help="estimate: constant velocity error of the "
                   "telemetry, m/s (PX4's EKF2 on SIH: 0.07-0.16 m/s; default 0)")
    p.add_argument('--position-bias-ned', type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=('N', 'E', 'D'), help='estimate: constant position error of the '
                   'telemetry, m (default 0)')
    p.add_argument('--duration', type=float, default=None, help='stop after this many seconds')
    p.add_argument('--log-level', default='INFO')
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format='%(asctime)s %(levelname)s %(name)s: %(message)s')
    try:
        curve = ThrustCurve(args.thrust_curve, k=args.thrust_curve_k,
                            omega_min=args.thrust_curve_omega[0],
                            omega_max=args.thrust_curve_omega[1])
    except ValueError as exc:
        p.error(str(exc))
    cfg = VehicleConfig(url=args.url, local_port=args.local_port, system_id=args.sysid,
                        component_id=args.compid,
                        rate_hz=args.rate, mass=args.mass, hover_thrust=args.hover_thrust,
                        thrust_curve=curve,
                        of_loss_timeout_s=args.of_loss_timeout,
                        offboard_loss_action=args.offboard_loss_action,
                        odometry_velocity_frame=args.odometry_velocity_frame,
                        signing_key_file=args.signing_key_file, actuators=args.actuators,
                        rotor=RotorParams(k_f=args.k_f, c_tauf=args.c_tauf, D=args.arm_length,
                                          omega_min=args.rotor_speed_min,
                                          omega_max=args.rotor_speed_max),
                        motor_time_constant=args.motor_time_constant,
                        rotor_accel_max=args.rotor_accel_max, linear_drag=args.linear_drag,
                        estimate_error=DisturbanceConfig(
                            position_bias_ned=tuple(args.position_bias_ned),
                            velocity_bias_ned=tuple(args.velocity_bias_ned)))
    vehicle = VehicleEndpoint(cfg)
    vehicle.start()
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
