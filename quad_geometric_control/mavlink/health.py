"""Is the vehicle ready to fly? PX4's estimator and pre-arm health, and a settled estimate.

A flight started on an estimate that is still converging follows the estimate's drift:
on PX4 SITL (SIH), flown ~5 s after boot, EKF2's position was 0.5 m off the truth
horizontally and up to 0.9 m vertically and its velocity read 0.3–0.7 m/s while the
vehicle sat still. :class:`VehicleHealth` reads what PX4 reports and says *what* it is
still waiting for:

1. **Pre-arm checks** — SYS_STATUS ``onboard_control_sensors_health`` bit
   ``MAV_SYS_STATUS_PREARM_CHECK`` (PX4 sets it when its health and arming checks pass;
   on SIH ~9–11 s after boot).
2. **Estimator solution** — ESTIMATOR_STATUS ``flags`` hold attitude, horizontal and
   vertical velocity, relative and absolute horizontal position and absolute vertical
   position (``REQUIRED_FLAGS``), and none of constant-position mode, GPS glitch,
   accelerometer error (``FORBIDDEN_FLAGS``). PX4 1.14 SIH: 0x00a4 at ~2 s, 0x033f at ~7 s.
3. **A settled estimate** — while the vehicle sits still (disarmed on the ground), the
   estimate sits still too: over the last ``settle_s`` the *mean* estimated velocity is
   below ``settle_speed`` and the estimated position moved less than ``settle_position``
   (mean of the window's last quarter against its first quarter). An estimate still
   converging drifts while nothing moves (0.3–0.7 m/s on SIH ~5 s after boot); a settled
   one only jitters: on SIH with the EKF2 settings of docs/mavlink.md, at rest a minute
   after boot, single samples read up to 0.3 m/s, 3 s means 0.09 m/s (median, 0.16 at
   the 95th percentile) and the 3 s drift 0.10 m (0.16): GPS noise (0.2 m per fix in SIH)
   that EKF2 follows.

Time is the caller's clock (s), the same as the link's ``poll(now)``. Pure bookkeeping on
the link's messages: register with :meth:`attach` (or feed the ``on_*`` methods).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .messages import mavlink2

__all__ = ['HealthConfig', 'VehicleHealth', 'REQUIRED_FLAGS', 'FORBIDDEN_FLAGS', 'flag_names']

REQUIRED_FLAGS = (mavlink2.ESTIMATOR_ATTITUDE | mavlink2.ESTIMATOR_VELOCITY_HORIZ
                  | mavlink2.ESTIMATOR_VELOCITY_VERT | mavlink2.ESTIMATOR_POS_HORIZ_REL
                  | mavlink2.ESTIMATOR_POS_HORIZ_ABS | mavlink2.ESTIMATOR_POS_VERT_ABS)
FORBIDDEN_FLAGS = (mavlink2.ESTIMATOR_CONST_POS_MODE | mavlink2.ESTIMATOR_GPS_GLITCH
                   | mavlink2.ESTIMATOR_ACCEL_ERROR)
PREARM_CHECK = mavlink2.MAV_SYS_STATUS_PREARM_CHECK

_FLAG_NAMES = {mavlink2.ESTIMATOR_ATTITUDE: 'ATTITUDE',
               mavlink2.ESTIMATOR_VELOCITY_HORIZ: 'VELOCITY_HORIZ',
               mavlink2.ESTIMATOR_VELOCITY_VERT: 'VELOCITY_VERT',
               mavlink2.ESTIMATOR_POS_HORIZ_REL: 'POS_HORIZ_REL',
               mavlink2.ESTIMATOR_POS_HORIZ_ABS: 'POS_HORIZ_ABS',
               mavlink2.ESTIMATOR_POS_VERT_ABS: 'POS_VERT_ABS',
               mavlink2.ESTIMATOR_CONST_POS_MODE: 'CONST_POS_MODE',
               mavlink2.ESTIMATOR_GPS_GLITCH: 'GPS_GLITCH',
               mavlink2.ESTIMATOR_ACCEL_ERROR: 'ACCEL_ERROR'}


def flag_names(bits: int) -> str:
    """Names of the ESTIMATOR_STATUS flags in ``bits``, e.g. ``'POS_HORIZ_ABS, ATTITUDE'``."""
    return ', '.join(n for b, n in _FLAG_NAMES.items() if bits & b) or 'none'


@dataclass(frozen=True)
class HealthConfig:
    """What :class:`VehicleHealth` requires.

    require_prearm : wait for SYS_STATUS's PREARM_CHECK health bit.
    require_estimator : wait for ESTIMATOR_STATUS with REQUIRED_FLAGS and no FORBIDDEN_FLAGS.
    settle_s : the window over which the estimate must be still while the vehicle is
        (0: skip), s.
    settle_speed : largest mean estimated speed over the window, m/s.
    settle_position : largest drift of the estimated position over the window, m.
    report_timeout_s : a SYS_STATUS / ESTIMATOR_STATUS older than this is not trusted, s
        (PX4 sends them at 5 Hz / 1 Hz).
    """

    require_prearm: bool = True
    require_estimator: bool = True
    settle_s: float = 3.0
    settle_speed: float = 0.2
    settle_position: float = 0.25
    report_timeout_s: float = 3.0

    def __post_init__(self):
        for name in ('settle_s', 'settle_speed', 'settle_position', 'report_timeout_s'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'HealthConfig.{name} must be finite and >= 0, got {v!r}')


class VehicleHealth:
    """Readiness of the vehicle from its reports (see the module docstring).

    ``ready(now)`` → bool; ``reason`` says what is missing (or ``'ready'``).
    """

    def __init__(self, config: HealthConfig | None = None):
        self.config = config or HealthConfig()
        self.sys_health: int | None = None
        self.estimator_flags: int | None = None
        self.landed_state: int | None = None
        self._sys_t = -math.inf
        self._est_t = -math.inf
        self._still: deque = deque()          # (t, b (3,), |v|) of the recent samples
        self._still_since: float | None = None
        self.reason = 'no report from the vehicle yet'
        self._now = 0.0

    def attach(self, link) -> 'VehicleHealth':
        """Listen to ``link``'s SYS_STATUS, ESTIMATOR_STATUS, EXTENDED_SYS_STATE and
        telemetry."""
        link.add_message_listener('SYS_STATUS', lambda m: self.on_sys_status(m, link.now()))
        link.add_message_listener('ESTIMATOR_STATUS',
                                  lambda m: self.on_estimator_status(m, link.now()))
        link.add_message_listener('EXTENDED_SYS_STATE', self.on_extended_sys_state)
        # the window runs on the samples' own (vehicle) time: receipt times jitter
        link.add_state_listener(lambda s: self.on_state(s.state, s.state.t))
        return self

    # ------------------------------------------------------------------ inputs
    def on_sys_status(self, msg, now: float) -> None:
        self.sys_health = int(msg.onboard_control_sensors_health)
        self._sys_t = float(now)

    def on_estimator_status(self, msg, now: float) -> None:
        self.estimator_flags = int(msg.flags)
        self._est_t = float(now)

    def on_extended_sys_state(self, msg) -> None:
        self.landed_state = int(msg.landed_state)

    def on_state(self, state, now: float) -> None:
        """A telemetry state (core frame) of time ``now`` (s, any clock that increases
        with the samples; :meth:`attach` uses the vehicle's)."""
        now = float(now)
        self._still.append((now, np.asarray(state.b, dtype=float), 0.0,
                            np.asarray(state.v, dtype=float)))
        while self._still and self._still[0][0] < now - self.config.settle_s - 1.0:
            self._still.popleft()

    # ------------------------------------------------------------------ verdict
    def stillness(self) -> tuple[float, float, float] | None:
        """(span s, |mean velocity| m/s, drift m) of the telemetry of the last
        ``settle_s``, or None without telemetry."""
        if not self._still:
            return None
        t_new = self._still[-1][0]
        window = [x for x in self._still if x[0] >= t_new - self.config.settle_s]
        span = t_new - window[0][0]
        v = np.mean([x[3] for x in window], axis=0)
        k = max(1, len(window) // 4)
        drift = np.linalg.norm(np.mean([x[1] for x in window[-k:]], axis=0)
                               - np.mean([x[1] for x in window[:k]], axis=0))
        return span, float(np.linalg.norm(v)), float(drift)

    def ready(self, now: float, still_expected: bool = True,
              in_offboard: bool = False) -> bool:
        """True when every required check passes at ``now``; ``reason`` names the first
        missing one. ``still_expected``: the vehicle should be sitting still (disarmed
        on the ground), so the settling check applies; an airborne vehicle skips it.

        ``in_offboard``: the (disarmed) vehicle is already in OFFBOARD, e.g. left there
        by an earlier flight. PX4's pre-arm checks are those of the current mode, and
        OFFBOARD's need a setpoint stream (``offboard_control_signal_lost``), so
        PREARM_CHECK stays off until we stream: the check is not waited for then (PX4
        still checks everything when we arm, and a refusal fails the arming step).
        """
        cfg = self.config
        self._now = now = float(now)
        why = None
        if cfg.require_prearm and not in_offboard:
            if self.sys_health is None or now - self._sys_t > cfg.report_timeout_s:
                why = 'waiting for SYS_STATUS (pre-arm check state)'
            elif not self.sys_health & PREARM_CHECK:
                why = ("waiting for the vehicle's pre-arm checks (SYS_STATUS health has no "
                       'PREARM_CHECK)')
        if why is None and cfg.require_estimator:
            flags = self.estimator_flags
            if flags is None or now - self._est_t > cfg.report_timeout_s:
                why = 'waiting for ESTIMATOR_STATUS'
            elif (flags & REQUIRED_FLAGS) != REQUIRED_FLAGS:
                why = (f'waiting for the estimator: no {flag_names(REQUIRED_FLAGS & ~flags)} '
                       f'yet (flags 0x{flags:04x})')
            elif flags & FORBIDDEN_FLAGS:
                why = f'waiting for the estimator: {flag_names(flags & FORBIDDEN_FLAGS)}'
        if why is None and still_expected and cfg.settle_s > 0.0:
            st = self.stillness()
            if st is None:
                why = 'waiting for the estimate to settle: no telemetry'
            elif st[0] < 0.95 * cfg.settle_s or st[1] >= cfg.settle_speed \
                    or st[2] >= cfg.settle_position:
                why = (f'waiting for the estimate to settle while the vehicle sits still: '
                       f'over {st[0]:.1f} s (needs {cfg.settle_s:g}) the mean estimated '
                       f'velocity is {st[1]:.2f} m/s (needs < {cfg.settle_speed:g}) and the '
                       f'position drifted {st[2]:.2f} m (needs < {cfg.settle_position:g})')
        self.reason = 'ready' if why is None else why
        return why is None

    def summary(self) -> dict:
        """The last reports, for statistics."""
        return {'sys_health': self.sys_health, 'estimator_flags': self.estimator_flags,
                'landed_state': self.landed_state,
                'stillness': None if self.stillness() is None else
                [round(x, 3) for x in self.stillness()], 'reason': self.reason}
