"""MavlinkLink against a scripted autopilot over an in-memory pipe, on a simulated clock."""
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as common2

from quad_geometric_control.mavlink import messages as M
from quad_geometric_control.mavlink import px4
from quad_geometric_control.mavlink.connection import CommandResult, MavlinkLink, NoVehicleError
from quad_geometric_control.mavlink.testing import memory_pipe


class Autopilot:
    """The far end: packs messages as a given system and reads what the link sent."""

    def __init__(self, far, sysid=1, compid=1, key=None):
        self.far = far
        self.mav = common2.MAVLink(far, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            from quad_geometric_control.mavlink.signing import apply_signing
            apply_signing(self.mav, key)
        self.parser = common2.MAVLink(None)
        self.parser.robust_parsing = True
        self.seen = 0

    def heartbeat(self, mode=px4.HOLD, armed=False, vtype=2, autopilot=12):
        base = 1 | (128 if armed else 0)
        self.mav.send(common2.MAVLink_heartbeat_message(vtype, autopilot, base, mode.custom_mode, 3, 3))

    def ack(self, command, result, target=1):
        self.mav.send(common2.MAVLink_command_ack_message(command, result, 0, 0, target, 191))

    def received(self, mtype=None):
        """Messages the link sent since the last call (optionally of one type)."""
        out = []
        for raw in self.far.peer.sent[self.seen:]:
            out += self.parser.parse_buffer(raw) or []
        self.seen = len(self.far.peer.sent)
        return [m for m in out if mtype is None or m.get_type() == mtype]


def make(**kw):
    near, far = memory_pipe()
    kw.setdefault('timesync_period_s', 0.0)
    kw.setdefault('stream_rates_hz', {})
    link = MavlinkLink(None, connection=near, **kw).open(now=0.0)
    return link, Autopilot(far)


def test_constructor_does_no_io():
    calls = []

    def factory(url, s, c):
        calls.append(url)
        return memory_pipe()[0]

    link = MavlinkLink('udpin:127.0.0.1:1', connection_factory=factory)
    assert calls == [] and not link.is_open
    with pytest.raises(RuntimeError, match='before open'):
        link.poll(0.0)
    link.open(now=0.0)
    assert calls == ['udpin:127.0.0.1:1']


def test_discovery_ignores_gcs_and_companion_heartbeats():
    link, ap = make()
    gcs = Autopilot(ap.far, sysid=255, compid=190)
    gcs.heartbeat(vtype=common2.MAV_TYPE_GCS, autopilot=common2.MAV_AUTOPILOT_INVALID)
    Autopilot(ap.far, sysid=2, compid=191).heartbeat(
        vtype=common2.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=common2.MAV_AUTOPILOT_INVALID)
    link.poll(0.1)
    assert link.target_system is None and link.stats.rx_non_vehicle_heartbeats == 2
    with pytest.raises(NoVehicleError):
        link.arm()
    ap.heartbeat(mode=px4.OFFBOARD, armed=True)
    link.poll(0.2)
    assert (link.target_system, link.target_component) == (1, 1)
    assert link.vehicle.armed and link.vehicle.mode == px4.OFFBOARD and link.vehicle_connected


def test_configured_target_ignores_other_vehicles():
    link, ap = make(target_system=3)
    ap.heartbeat()                                  # system 1: a vehicle, but not ours
    link.poll(0.0)
    assert link.target_system is None and link.stats.rx_foreign == 1
    v3 = Autopilot(ap.far, sysid=3)
    v3.heartbeat()
    ap.heartbeat(mode=px4.OFFBOARD)                 # still foreign after discovery
    link.poll(0.1)
    assert link.target_system == 3 and link.vehicle.mode == px4.HOLD
    assert link.stats.rx_foreign == 2


def test_heartbeat_at_1hz_and_vehicle_loss_detected():
    link, ap = make(vehicle_timeout_s=3.0)
    ap.heartbeat()
    for k in range(36):                             # 0 .. 3.5 s
        link.poll(0.1 * k)
    assert len(ap.received('HEARTBEAT')) == 4      # t = 0, 1, 2, 3
    assert not link.vehicle_connected               # no vehicle heartbeat for > 3 s
    ap.heartbeat()
    link.poll(3.6)
    assert link.vehicle_connected


def test_command_ack_matching():
    link, ap = make()
    ap.heartbeat()
    link.poll(0.0)
    h = link.arm()
    assert ap.received('COMMAND_LONG')[0].command == 400
    Autopilot(ap.far, sysid=7).ack(400, 0)          # from another system: ignored
    Autopilot(ap.far, compid=191).ack(400, 0)       # another component of system 1
    #                                                 (a MAVROS, a camera): ignored
    ap.ack(176, 0)                                  # another command: ignored
    ap.ack(400, 0, target=42)                       # for another commander: ignored
    link.poll(0.1)
    assert not h.done and link.receive_counters()['foreign'] == 2
    ap.ack(400, common2.MAV_RESULT_TEMPORARILY_REJECTED)
    link.poll(0.2)
    assert h.result == CommandResult.TEMPORARILY_REJECTED and not h.accepted


def test_retries_with_confirmation_then_timeout():
    link, ap = make(command_timeout_s=0.5, command_retries=3)
    ap.heartbeat()
    link.poll(0.0)
    h = link.set_mode_offboard()
    t = 0.0
    while not h.done and t < 5.0:
        t = round(t + 0.05, 2)
        link.poll(t)
    sent = ap.received('COMMAND_LONG')
    assert [m.confirmation for m in sent] == [0, 1, 2, 3]
    assert all((m.command, m.param2) == (176, 6.0) for m in sent)
    assert h.result == CommandResult.TIMEOUT and h.attempts == 4
    assert h.resolved_at == pytest.approx(2.0)      # 4 transmissions x 0.5 s


def test_in_progress_extends_deadline():
    link, ap = make(command_timeout_s=0.5, command_retries=0)
    ap.heartbeat()
    link.poll(0.0)
    h = link.arm()
    ap.mav.send(common2.MAVLink_command_ack_message(400, common2.MAV_RESULT_IN_PROGRESS, 50, 0, 1, 191))
    link.poll(0.4)
    link.poll(0.9)
    assert not h.done                               # would have timed out at 0.5 s
    ap.ack(400, 0)
    link.poll(1.0)
    assert h.accepted


def test_default_streams_requested_on_discovery_one_at_a_time():
    link, ap = make(stream_rates_hz=None)           # defaults: ODOMETRY 50 Hz, the rest off
    ap.heartbeat()
    link.poll(0.0)
    got = []
    for k in range(40):
        sent = ap.received('COMMAND_LONG')
        assert len(sent) <= 1                       # same command id: never interleaved
        got += [(m.command, m.param1, m.param2) for m in sent]
        for m in sent:
            ap.ack(511, 0)
        link.poll(0.1 * (k + 1))
    assert got[0] == (511, 331.0, 20000.0)          # ODOMETRY every 20 ms
    stopped = {int(p1) for c, p1, p2 in got[1:] if c == 511 and p2 == -1.0}
    assert stopped == {M.message_id(n) for n in px4.UNUSED_ONBOARD_STREAMS}
    assert len(got) == 1 + len(px4.UNUSED_ONBOARD_STREAMS)


def test_random_bytes_do_not_break_the_link():
    rng = np.random.default_rng(7)
    link, ap = make()
    ap.heartbeat()
    link.poll(0.0)
    for k in range(300):
        junk = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        if k % 3 == 0:
            junk = b'\xfd' + junk                   # start marker, then garbage
        ap.far.write(junk)
    ap.far.write(b'\xfd\x09\x00')                   # truncated header at the end
    link.poll(0.5)
    assert link.stats.rx_bad > 0
    ap.heartbeat(mode=px4.OFFBOARD, armed=True)
    for k in range(3):
        ap.heartbeat(mode=px4.OFFBOARD, armed=True)
        link.poll(0.6 + 0.1 * k)
    assert link.vehicle.mode == px4.OFFBOARD and link.vehicle.armed


def test_telemetry_sample_and_rejection():
    link, ap = make()
    ap.heartbeat()
    link.poll(0.0)
    nan21 = [float('nan')] * 21
    ap.mav.send(common2.MAVLink_odometry_message(
        2_000_000, 1, 1, 1.0, 2.0, -3.0, [1, 0, 0, 0], 0.5, 0, 0, 0, 0, 0, nan21, nan21))
    link.poll(0.1)
    s = link.latest
    assert s.source == 'ODOMETRY' and s.t_received == 0.1 and s.state.t == 2.0
    np.testing.assert_allclose(s.state.b, [1, 2, -3])
    ap.mav.send(common2.MAVLink_odometry_message(
        2_100_000, 1, 1, 9.0, 9.0, 9.0, [float('nan'), 0, 0, 0], 0, 0, 0, 0, 0, 0, nan21, nan21))
    link.poll(0.2)
    assert link.stats.telemetry_rejected == 1 and link.latest is s


def test_timesync_answers_requests_and_estimates_offset():
    link, ap = make(timesync_period_s=0.1)
    ap.heartbeat()
    link.poll(1.0)                                  # discovery → first request at t = 1 s
    req = ap.received('TIMESYNC')
    assert len(req) == 1 and req[0].tc1 == 0 and req[0].ts1 == 1_000_000_000
    # autopilot's clock is 5 s behind ours; answer arrives 1 ms later
    ap.mav.send(common2.MAVLink_timesync_message(1_000_500_000 - 5_000_000_000, req[0].ts1))
    ap.mav.send(common2.MAVLink_timesync_message(0, 777))        # its own request
    link.poll(1.001)
    assert link.timesync.offset_ns == pytest.approx(5e9, abs=1)
    reply = [m for m in ap.received('TIMESYNC') if m.ts1 == 777]
    assert reply and reply[0].tc1 == 1_001_000_000


def test_signing_rejects_unsigned_and_wrong_key():
    key = bytes(range(1, 33))
    near, far = memory_pipe()
    link = MavlinkLink(None, connection=near, signing_key=key, timesync_period_s=0).open(now=0.0)
    Autopilot(far).heartbeat()                                      # unsigned
    Autopilot(far, key=bytes(32)).heartbeat()                       # wrong key
    link.poll(0.0)
    assert link.target_system is None and link.stats.rx_signature_rejected == 2
    Autopilot(far, key=key).heartbeat()                             # right key
    link.poll(0.1)
    assert link.target_system == 1


def test_signing_key_file(tmp_path):
    key = bytes(range(32))
    (tmp_path / 'raw.key').write_bytes(key)
    (tmp_path / 'hex.key').write_text(key.hex() + '\n')
    (tmp_path / 'bad.key').write_bytes(b'short')
    for name in ('raw.key', 'hex.key'):
        link = MavlinkLink(None, connection=memory_pipe()[0], signing_key_file=str(tmp_path / name))
        link.open(now=0.0)
        assert link._mav.signing.secret_key == key
    with pytest.raises(ValueError, match='32 raw bytes'):
        MavlinkLink(None, connection=memory_pipe()[0],
                    signing_key_file=str(tmp_path / 'bad.key')).open(now=0.0)


@pytest.mark.parametrize('kw,match', [(dict(source_system=0), 'source_system'),
                                      (dict(command_timeout_s=0.0), 'command_timeout_s'),
                                      (dict(telemetry_source='gps'), 'telemetry_source'),
                                      (dict(stream_rates_hz={'NOPE': 1.0}), 'NOPE')])
def test_constructor_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        MavlinkLink('udpin:127.0.0.1:1', **kw)
