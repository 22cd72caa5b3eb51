"""Readiness to fly: PX4's pre-arm bit, the estimator flags, a settled estimate, and the
offboard controller waiting for them (and saying what it waits for)."""
from types import SimpleNamespace

import numpy as np
import pytest

from quad_geometric_control.core.types import RigidBodyState
from quad_geometric_control.mavlink.health import (FORBIDDEN_FLAGS, PREARM_CHECK, REQUIRED_FLAGS,
                                                   HealthConfig, VehicleHealth)
from quad_geometric_control.mavlink import px4
from quad_geometric_control.mavlink.offboard import OffboardController, OffboardState

from test_mavlink_offboard import TM, FakeLink, run

SETTLED_FLAGS = 0x033F           # PX4 1.14 SIH once EKF2 has GPS (measured)
EARLY_FLAGS = 0x00A4             # ~2 s after boot: vertical only, constant-position mode


def state(b=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0)):
    return RigidBodyState(R=np.eye(3), b=np.array(b, float), v=np.array(v, float),
                          Omega=np.zeros(3), t=0.0)


def reports(h, t, health=0x3220803F, flags=SETTLED_FLAGS):
    h.on_sys_status(SimpleNamespace(onboard_control_sensors_health=health), t)
    h.on_estimator_status(SimpleNamespace(flags=flags), t)


def test_each_missing_check_is_named():
    h = VehicleHealth()
    assert not h.ready(0.0) and 'SYS_STATUS' in h.reason
    reports(h, 0.0, health=0x2220803F)                 # PX4 before its checks pass
    assert not h.ready(0.0) and 'PREARM_CHECK' in h.reason
    reports(h, 0.1, flags=EARLY_FLAGS)
    assert not h.ready(0.1)
    assert 'ATTITUDE' in h.reason and 'POS_HORIZ_ABS' in h.reason and '0x00a4' in h.reason
    reports(h, 0.2, flags=SETTLED_FLAGS | 1024)        # GPS glitch
    assert not h.ready(0.2) and 'GPS_GLITCH' in h.reason
    reports(h, 0.3)
    assert not h.ready(0.3) and 'settle' in h.reason   # no telemetry yet
    for k in range(200):                                # 4 s still at 50 Hz
        h.on_state(state(), 0.3 + 0.02 * k)
    reports(h, 4.2)
    assert h.ready(4.28) and h.reason == 'ready'
    assert not h.ready(4.28 + 3.1)                      # reports went stale
    assert 'SYS_STATUS' in h.reason


def test_a_drifting_estimate_is_not_settled_a_jittering_one_is():
    rng = np.random.default_rng(1)
    h = VehicleHealth(HealthConfig(settle_s=3.0, settle_speed=0.2, settle_position=0.25))
    t = 0.0
    for k in range(300):                               # reads 0.3 m/s while at rest
        t = 0.02 * k
        reports(h, t)
        h.on_state(state(b=(0.3 * t, 0.0, 0.0), v=(0.3, 0.0, 0.0)), t)
    assert not h.ready(t) and 'velocity is 0.30' in h.reason
    for k in range(300):                               # slow drift: 0.12 m/s, 0.27 m in 3 s
        t = 6.0 + 0.02 * k
        reports(h, t)
        h.on_state(state(b=(0.12 * t, 0.0, 0.0), v=(0.0, 0.0, 0.0)), t)
    assert not h.ready(t) and 'drifted 0.27' in h.reason
    for k in range(160):                  # jitter as SIH's settled EKF2: 0.15 m/s, 5 cm
        t += 0.02
        reports(h, t)
        h.on_state(state(b=0.05 * rng.standard_normal(3), v=0.15 * rng.standard_normal(3)), t)
    assert h.ready(t), h.reason


def test_airborne_vehicle_skips_the_settling_check():
    h = VehicleHealth()
    reports(h, 0.0)
    h.on_state(state(v=(1.0, 0.0, 0.0)), 0.0)
    assert not h.ready(0.0) and h.ready(0.0, still_expected=False)


def test_flag_sets_match_px4():
    assert SETTLED_FLAGS & REQUIRED_FLAGS == REQUIRED_FLAGS and not SETTLED_FLAGS & FORBIDDEN_FLAGS
    assert EARLY_FLAGS & FORBIDDEN_FLAGS            # CONST_POS_MODE before GPS
    assert PREARM_CHECK == 0x10000000


def test_controller_streams_only_once_healthy_and_logs_why(caplog):
    link = FakeLink()
    h = VehicleHealth(HealthConfig(settle_s=1.0))
    ctl = OffboardController(link, TM, health=h)
    ctl.start(0.0)
    with caplog.at_level('INFO'):
        run(ctl, link, 0.0, 2.0)                   # no reports: not a single setpoint
    assert link.setpoints == [] and ctl.state == OffboardState.WAITING_FOR_VEHICLE
    assert 'SYS_STATUS' in ctl.reason and 'waiting for SYS_STATUS' in caplog.text
    t = 2.0
    for k in range(100):                           # healthy and still from t = 2 s
        t = 2.0 + 0.02 * k
        reports(h, t)
        h.on_state(state(), t)
        link.tick(t)
        ctl.set_attitude(np.eye(3), 42.0, t)
        ctl.update(t)
        if link.setpoints:
            break
    assert link.setpoints and link.setpoints[0][0] >= 2.0 + 0.95 - 1e-9  # ~1 s still, then stream
    run(ctl, link, t, t + 5.0)
    assert ctl.state == OffboardState.ACTIVE


def test_a_disarmed_vehicle_left_in_offboard_is_not_waited_for_prearm():
    """PX4's pre-arm checks are the current mode's: a disarmed vehicle sitting in OFFBOARD
    (PX4 1.14 after a flight ended by LAND and auto-disarm) lacks PREARM_CHECK until an
    offboard setpoint stream exists. Waiting for the bit would wait forever (measured on
    PX4 SIH: 60 s, then the bridge's start timeout); the stream starts instead, and PX4
    checks everything at arming. The estimator and the settling are still required."""
    h = VehicleHealth(HealthConfig(settle_s=1.0))
    for k in range(100):
        h.on_state(state(), 0.02 * k)
    reports(h, 2.0, health=0x2220803F)                # no PREARM_CHECK
    assert not h.ready(2.0) and 'PREARM_CHECK' in h.reason
    assert h.ready(2.0, in_offboard=True)
    reports(h, 2.1, health=0x2220803F, flags=EARLY_FLAGS)
    assert not h.ready(2.1, in_offboard=True) and 'estimator' in h.reason
    # the controller: the vehicle reports OFFBOARD and disarmed, the bit never comes
    link = FakeLink(mode=px4.OFFBOARD)
    h = VehicleHealth(HealthConfig(settle_s=1.0))
    ctl = OffboardController(link, TM, health=h)
    ctl.start(0.0)
    t = 0.0
    for k in range(300):
        t = 0.02 * k
        reports(h, t, health=0x2220803F)
        h.on_state(state(), t)
        link.tick(t)
        ctl.set_attitude(np.eye(3), 42.0, t)
        ctl.update(t)
    assert link.setpoints, ctl.reason
    assert ctl.state == OffboardState.ACTIVE and link.true_armed
