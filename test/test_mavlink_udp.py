"""End to end over real UDP on loopback: MavlinkLink + OffboardController ↔ VehicleEndpoint.

Connection style as PX4 SITL: the vehicle sends to the companion's port
(``udpout:127.0.0.1:P``) and the companion listens there (``udpin:127.0.0.1:P``); P is a
free port, not 14540, so parallel runs do not collide. Both sides run in lockstep on the
vehicle's simulated clock (one thread: vehicle step, link poll, controller update), so
the runs are deterministic and faster than real time; one test runs in real time to
measure the achieved setpoint rate.
"""
import logging
import math
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as common2

from quad_geometric_control.core.so3 import log_so3
from quad_geometric_control.mavlink import messages as M
from quad_geometric_control.mavlink import px4
from quad_geometric_control.mavlink.connection import CommandResult, MavlinkLink
from quad_geometric_control.mavlink.offboard import OffboardConfig, OffboardController, OffboardState
from quad_geometric_control.mavlink.setpoints import ThrustModel
from quad_geometric_control.sim.testing import free_udp_port
from quad_geometric_control.sim.vehicle_endpoint import VehicleConfig, VehicleEndpoint

pytestmark = pytest.mark.slow   # real-time MAVLink flights over UDP

MASS, G = 4.34, 9.81
TM = ThrustModel.from_hover_thrust(0.5, MASS, G)
Z_D = -2.0
# Measured on this rig (lockstep, matched thrust model, vehicle starting 0.5 rad off the
# commanded heading): 5 s after ACTIVE the altitude PD holds |z − z_d| ≤ 2.0e-4 m over the
# next 3 s, and a constant hover setpoint (f = m g, level) then holds altitude to 2e-5 m
# over 3 s, in both modes. Tolerances are ~25x / 250x those (a tick of UDP latency in
# lockstep must not fail the test; a wrong thrust map, quaternion or mask would, by far).
HOLD_TOL_M = 0.005
OPEN_LOOP_TOL_M = 0.005


class Rig:
    """Vehicle and companion on one UDP port pair, stepped together."""

    def __init__(self, mode='attitude', vehicle_kw=None, link_kw=None, ctl_cfg=None):
        self.port = free_udp_port()
        self.veh = VehicleEndpoint(VehicleConfig(url=f'udpout:127.0.0.1:{self.port}',
                                                 **(vehicle_kw or {}))).open()
        link_kw = dict(link_kw or {})
        link_kw.setdefault('stream_rates_hz', {'ODOMETRY': 50.0})
        self.link = MavlinkLink(f'udpin:127.0.0.1:{self.port}', clock=lambda: self.veh.t,
                                **link_kw).open(now=0.0)
        self.ctl = OffboardController(self.link, TM, ctl_cfg or OffboardConfig())
        self.mode = mode
        self.outer = 'pd'           # 'pd': altitude hold; 'hover': constant hover setpoint

    def close(self):
        self.link.close()
        self.veh.close()

    def command(self, now):
        """The test's stand-in for our position/attitude stages (NED/FRD)."""
        s = self.link.latest
        if s is None:
            return
        st = s.state
        if self.outer == 'hover':
            f = MASS * G
        else:
            az = -3.0 * (st.b[2] - Z_D) - 3.0 * st.v[2]
            f = MASS * (G - az) / max(0.5, st.R[2, 2])
        if self.mode == 'attitude':
            self.ctl.set_attitude(np.eye(3), f, now)
        else:
            omega = np.zeros(3) if self.outer == 'hover' else -4.0 * log_so3(st.R)
            self.ctl.set_body_rates(omega, f, now)

    def tick(self, vehicle=True):
        if vehicle:
            self.veh.step()
        now = self.veh.t if vehicle else self._t_frozen()
        self.link.poll(now)
        self.command(now)
        self.ctl.update(now)
        return now

    def _t_frozen(self):
        return self.veh.t

    def run(self, seconds, until=None):
        for _ in range(int(round(seconds * self.veh.config.rate_hz))):
            self.tick()
            if until is not None and until():
                return True
        return until is None

    def fly_to_active(self):
        self.ctl.start(0.0)
        assert self.run(8.0, until=lambda: self.ctl.state == OffboardState.ACTIVE), self.ctl.reason


@pytest.fixture
def rig_factory():
    rigs = []

    def make(**kw):
        r = Rig(**kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


def test_offboard_refused_before_setpoints_accepted_after_and_arming(rig_factory):
    r = rig_factory()
    assert r.run(2.0, until=lambda: r.link.target_system is not None)
    h = r.link.set_mode_offboard()
    r.run(0.5, until=lambda: h.done)
    assert h.result == CommandResult.TEMPORARILY_REJECTED
    assert r.veh.mode == px4.HOLD and r.veh.stats.setpoints_accepted == 0
    r.fly_to_active()
    hb = r.link.vehicle
    assert hb.in_offboard and hb.armed and r.veh.mode == px4.OFFBOARD and r.veh.armed
    # order on the wire: setpoints for >= 1 s, then DO_SET_MODE(6), then ARM
    cmds = [(c, p[1]) for (t, c, p, res) in r.veh.command_log if c in (176, 400) and res == 0]
    assert cmds == [(176, 6.0), (400, 0.0)]
    t_mode = next(t for (t, c, p, res) in r.veh.command_log if c == 176 and res == 0)
    assert r.veh.stats.setpoints_accepted >= 50 and t_mode >= 1.0


@pytest.mark.parametrize('mode', ['attitude', 'body_rates'])
def test_hover_holds_altitude(rig_factory, mode):
    r = rig_factory(mode=mode, vehicle_kw=dict(initial_yaw=0.5))
    r.fly_to_active()
    r.run(5.0)                                         # climb to 2 m and settle
    z_err = []
    for _ in range(int(3.0 * 250)):
        r.tick()
        z_err.append(abs(r.veh.state.b[2] - Z_D))
    assert max(z_err) < HOLD_TOL_M
    r.outer = 'hover'                                  # constant hover setpoint from now on
    z0 = r.veh.state.b[2]
    drift = []
    for _ in range(int(3.0 * 250)):
        r.tick()
        drift.append(abs(r.veh.state.b[2] - z0))
    assert max(drift) < OPEN_LOOP_TOL_M
    assert np.linalg.norm(r.veh.state.b[:2]) < 0.05 and r.veh.mode == px4.OFFBOARD
    assert math.degrees(np.linalg.norm(log_so3(r.veh.state.R))) < 0.5
    assert r.ctl.measured_rate_hz() == pytest.approx(50.0, rel=0.01)
    assert r.ctl.thrust_saturations == 0


def test_telemetry_loss_stops_setpoints_and_no_reentry(rig_factory, caplog):
    r = rig_factory()
    r.fly_to_active()
    r.run(3.0)
    n_cmds = len(r.veh.command_log)
    r.veh.link_down = True                              # radio dies both ways
    t_down = r.veh.t
    with caplog.at_level(logging.ERROR, logger='quad_geometric_control.mavlink.offboard'):
        assert r.run(1.0, until=lambda: r.ctl.state == OffboardState.LINK_LOST)
    t_lost = r.veh.t
    assert t_lost - t_down == pytest.approx(0.5, abs=0.03)    # telemetry_timeout_s
    assert any('setpoints stopped' in rec.message for rec in caplog.records)
    sent = r.ctl.setpoints_sent
    r.run(1.5)                                         # PX4 side: COM_OF_LOSS_T → Hold
    assert r.ctl.setpoints_sent == sent
    assert r.veh.mode == px4.HOLD and r.veh.armed
    r.veh.link_down = False                             # link returns
    assert r.run(2.0, until=lambda: r.ctl.state == OffboardState.YIELDED)
    r.run(3.0)
    assert r.ctl.setpoints_sent == sent                # still nothing streamed
    assert len(r.veh.command_log) == n_cmds            # no re-request, no re-arm
    assert r.veh.mode == px4.HOLD and abs(r.veh.state.b[2] - Z_D) < 0.2


def test_vehicle_forced_out_of_offboard_is_not_fought(rig_factory):
    r = rig_factory()
    r.fly_to_active()
    r.run(3.0)
    n_cmds = len(r.veh.command_log)
    r.veh.force_mode(px4.HOLD, 'pilot')
    assert r.run(1.5, until=lambda: r.ctl.state == OffboardState.YIELDED)
    sent = r.ctl.setpoints_sent
    r.run(4.0)
    assert len(r.veh.command_log) == n_cmds
    assert r.ctl.setpoints_sent == sent
    assert r.veh.mode == px4.HOLD and r.veh.armed and abs(r.veh.state.b[2] - Z_D) < 0.2
    r.ctl.resume(r.veh.t)                               # explicit request: allowed again
    assert r.run(6.0, until=lambda: r.ctl.state == OffboardState.ACTIVE)
    assert r.veh.mode == px4.OFFBOARD


def test_malformed_bytes_and_foreign_systems_are_ignored(rig_factory):
    rng = np.random.default_rng(5)
    r = rig_factory()
    r.fly_to_active()
    r.run(4.0)
    vehicle_port = r.veh._conn.address[1]
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    foreign = common2.MAVLink(None, srcSystem=42, srcComponent=1)
    try:
        for k in range(600):
            junk = rng.integers(0, 256, size=int(rng.integers(1, 280)), dtype=np.uint8).tobytes()
            if k % 4 == 0:
                junk = b'\xfd' + junk
            raw.sendto(junk, ('127.0.0.1', r.port))          # at the companion
            raw.sendto(junk[::-1], ('127.0.0.1', vehicle_port))  # at the vehicle
            if k % 50 == 0:
                # another "vehicle" in OFFBOARD-less HOLD, disarmed: must not be adopted
                raw.sendto(common2.MAVLink_heartbeat_message(
                    2, 12, 1, px4.HOLD.custom_mode, 3, 3).pack(foreign), ('127.0.0.1', r.port))
                # a setpoint and a disarm for system 7, sent to our vehicle
                raw.sendto(common2.MAVLink_set_attitude_target_message(
                    0, 7, 1, 7, [0.0, 1.0, 0.0, 0.0], 0, 0, 0, 0.0).pack(foreign),
                    ('127.0.0.1', vehicle_port))
                raw.sendto(M.arm_disarm(7, 1, False, force=True).pack(foreign),
                           ('127.0.0.1', vehicle_port))
            r.tick()
    finally:
        raw.close()
    r.run(1.0)
    # the companion's link is locked to the vehicle's address: everything from the raw
    # socket (600 junk datagrams, 12 foreign heartbeats) is dropped unread
    rx = r.link.receive_counters()
    assert rx['foreign_address'] == 612 and rx['malformed'] == 0 and rx['foreign'] == 0
    assert r.veh.stats.rx_bad > 100 and r.veh.stats.setpoints_ignored >= 12
    assert r.link.target_system == 1 and r.link.vehicle.in_offboard
    assert r.ctl.state == OffboardState.ACTIVE and r.veh.armed
    assert abs(r.veh.state.b[2] - Z_D) < HOLD_TOL_M


def test_flood_from_other_ports_is_dropped_and_never_answered(rig_factory):
    """Issue 13 item 6, replayed: 5,000 one-byte datagrams from distinct source ports in
    flight, then 300 listening sockets that each sent one datagram. pymavlink's udpin
    took every sender as a client (the bridge then reported link loss, the vehicle failed
    safe, and the 300 sockets got 60,272 datagrams in 3 s); the link locked to its vehicle
    drops them all unread and sends nothing to any of them."""
    r = rig_factory()
    r.fly_to_active()
    r.run(2.0)
    sent_before = r.link.stats.tx_messages
    for k in range(5000):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(('127.0.0.1', 0))                        # a fresh source port each time
        s.sendto(b'\x00', ('127.0.0.1', r.port))
        s.close()
        if k % 25 == 0:
            r.tick()
    listeners = []
    try:
        for _ in range(300):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(('127.0.0.1', 0))
            s.setblocking(False)
            s.sendto(b'\xfd', ('127.0.0.1', r.port))
            listeners.append(s)
        r.run(3.0)
        got = 0
        for s in listeners:
            while True:
                try:
                    s.recv(4096)
                except BlockingIOError:
                    break
                got += 1
    finally:
        for s in listeners:
            s.close()
    rx = r.link.receive_counters()
    assert got == 0
    # (the kernel may drop part of the 5,000-datagram burst when the socket buffer is
    # full between two reads; whatever arrived is counted, none parsed)
    assert 300 + 4500 <= rx['foreign_address'] <= 5300 and rx['malformed'] == 0
    # the flight went on: no link loss, the vehicle never failed safe, no traffic blow-up
    # (3+ s at 50 Hz of setpoints plus heartbeats/timesync: ~10 % slack over 50 Hz)
    assert r.ctl.state == OffboardState.ACTIVE and r.veh.mode == px4.OFFBOARD and r.veh.armed
    assert not r.veh.failsafe and abs(r.veh.state.b[2] - Z_D) < HOLD_TOL_M
    flown_s = 3.0 + 5000 / 25 / r.veh.config.rate_hz
    assert r.link.stats.tx_messages - sent_before < 1.1 * (50 + 12) * flown_s


def test_signing_wrong_key_rejected_right_key_works(rig_factory):
    key_v, key_bad = bytes(range(32)), bytes(range(1, 33))
    bad = rig_factory(vehicle_kw=dict(signing_key=key_v), link_kw=dict(signing_key=key_bad))
    bad.ctl.start(0.0)
    bad.run(3.0)
    assert bad.link.target_system is None and bad.link.stats.rx_signature_rejected > 100
    assert bad.ctl.state == OffboardState.WAITING_FOR_VEHICLE and bad.veh.command_log == []
    unsigned = rig_factory(vehicle_kw=dict(signing_key=key_v))
    unsigned.run(2.0)                         # the link discovers (vehicle packets signed,
    unsigned.link.arm()                       # the link does not check) but is not obeyed
    unsigned.run(1.0)
    assert unsigned.veh.stats.rx_signature_rejected > 0 and unsigned.veh.command_log == []
    good = rig_factory(vehicle_kw=dict(signing_key=key_v), link_kw=dict(signing_key=key_v))
    good.fly_to_active()
    assert good.veh.armed and good.link.stats.rx_signature_rejected == 0


def test_timesync_offset_over_udp(rig_factory):
    r = rig_factory(vehicle_kw=dict(boot_time_s=123.0))
    r.run(3.0)
    # vehicle clock = 123 s + t, ours = t: offset local − remote = −123 s (lockstep: ~0 delay)
    assert r.link.timesync.converged
    assert r.link.timesync.offset_ns * 1e-9 == pytest.approx(-123.0, abs=2e-3)
    s = r.link.latest
    assert s.t_local == pytest.approx(s.state.t - 123.0, abs=2e-3)
    assert abs(s.t_local - s.t_received) < 0.03          # a sample is at most one period old


def test_realtime_setpoint_rate():
    """Wall-clock run: vehicle thread at 250 Hz, companion loop on time.monotonic."""
    port = free_udp_port()
    veh = VehicleEndpoint(VehicleConfig(url=f'udpout:127.0.0.1:{port}'))
    link = MavlinkLink(f'udpin:127.0.0.1:{port}', stream_rates_hz={'ODOMETRY': 50.0}).open()
    ctl = OffboardController(link, TM, OffboardConfig(prestream_s=0.3))
    veh.start()
    try:
        t0 = time.monotonic()
        ctl.start(t0)
        n0, t_active = None, None
        while time.monotonic() - t0 < 6.0:
            now = time.monotonic()
            link.poll(now)
            s = link.latest
            if s is not None:
                az = -3.0 * (s.state.b[2] - Z_D) - 3.0 * s.state.v[2]
                ctl.set_attitude(np.eye(3), MASS * (G - az), now)
            ctl.update(now)
            if ctl.state == OffboardState.ACTIVE and t_active is None:
                t_active, n0 = now, veh.stats.setpoints_accepted
            if t_active is not None and now - t_active >= 1.5:
                break
            time.sleep(0.004)
        assert t_active is not None, ctl.reason
        rate = (veh.stats.setpoints_accepted - n0) / (time.monotonic() - t_active)
    finally:
        veh.close()
        link.close()
    # the vehicle accepted a stream PX4 keeps OFFBOARD on (> 2 Hz), and the controller
    # measures one; the wall-clock rate itself (nominal 50 Hz) depends on the load and is
    # not asserted
    assert rate > 2.0, rate
    assert ctl.measured_rate_hz() > 2.0


def test_the_vehicle_locks_onto_whoever_talks_first_as_px4_does(caplog):
    """PX4's UDP link sends to 127.0.0.1:<remote port> until the first datagram arrives,
    then to that datagram's source for good (sim/px4_udp.py). Our link talks only after
    the vehicle's HEARTBEAT, so it is that first sender; a stray program that talks first
    takes the telemetry instead: our link hears nothing and says what to check."""
    def fly(stray=None):
        port = free_udp_port()
        veh = VehicleEndpoint(VehicleConfig(url=f'udpout:127.0.0.1:{port}')).open()
        link = MavlinkLink(f'udpin:127.0.0.1:{port}', clock=lambda: veh.t).open(now=0.0)
        ctl = OffboardController(link, TM)
        try:
            if stray is not None:
                stray.sendto(M.heartbeat_onboard().pack(
                    common2.MAVLink(None, srcSystem=7, srcComponent=191)), veh._conn.address)
            ctl.start(0.0)
            for _ in range(int(6.0 * veh.config.rate_hz)):
                veh.step()
                link.poll(veh.t)
                ctl.update(veh.t)
            return port, veh._conn.partner, veh._conn.locked, link.target_system, link.stats
        finally:
            link.close()
            veh.close()

    port, partner, locked, target, _ = fly()
    assert locked and partner == ('127.0.0.1', port) and target == 1
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stray.bind(('127.0.0.1', 0))
    stray.setblocking(False)
    try:
        with caplog.at_level(logging.INFO, logger='quad_geometric_control.mavlink.offboard'):
            port, partner, locked, target, stats = fly(stray)
        assert locked and partner == stray.getsockname()
        assert target is None and stats.rx_bytes == 0
        assert len(stray.recv(65535)) > 0                  # the stray gets the telemetry
    finally:
        stray.close()
    assert f'nothing received on udpin:127.0.0.1:{port}' in caplog.text
    assert 'first address that talked to its port' in caplog.text
