"""OffboardController state machine, deterministic: a scripted fake link on a fake clock."""
import math

import numpy as np
import pytest

from quad_geometric_control.mavlink import px4
from quad_geometric_control.mavlink.connection import CommandHandle, CommandResult
from quad_geometric_control.mavlink.offboard import OffboardConfig, OffboardController, OffboardState
from quad_geometric_control.mavlink.setpoints import ThrustModel

TM = ThrustModel.from_hover_thrust(0.5, 4.34)
HOVER_F = 4.34 * 9.81


class FakeLink:
    """The link interface the controller uses, with a scripted PX4 behind it.

    ``policy(step) -> list of results`` (MAV_RESULT values, one per attempt); an ACCEPTED
    command changes the vehicle state, which the next HEARTBEAT (1 Hz) reports, unless
    ``confirm`` is False.
    """

    def __init__(self, results=None, confirm=True, mode=px4.HOLD, said=None):
        self.results = {'offboard': [0], 'arm': [0]} if results is None else results
        self.said = said or {}          # step -> the STATUSTEXT PX4 sends with a refusal
        self.statustexts = [(-1.0, 2, 'an older text')]
        self.confirm = confirm
        self.true_mode, self.true_armed = mode, False
        self.vehicle = None
        self.vehicle_connected = False
        self.target_system, self.target_component = 1, 1
        self.last_msg = -math.inf
        self.alive = True
        self.setpoints = []
        self.commands = []
        self._pending = []
        self.now = 0.0
        self._next_hb = 0.0

    # --- interface used by the controller
    def seconds_since_vehicle_message(self, now):
        return now - self.last_msg

    def time_boot_ms(self, now):
        return int(now * 1000)

    def send_setpoint(self, sp):
        self.setpoints.append((self.now, sp))

    def _cmd(self, step, command):
        h = CommandHandle(command, step, (), self.now)
        self.commands.append((self.now, step))
        self._pending.append((self.now + 0.02, step, h))
        return h

    def set_mode_offboard(self, callback=None):
        return self._cmd('offboard', 176)

    def arm(self, callback=None):
        return self._cmd('arm', 400)

    def cancel(self, h):
        if not h.done:
            h.result = CommandResult.ABORTED

    # --- the scripted vehicle
    def tick(self, now):
        self.now = now
        for item in list(self._pending):
            t, step, h = item
            if now >= t and not h.done:
                seq = self.results[step]
                res = CommandResult(seq.pop(0) if len(seq) > 1 else seq[0])
                h.result = res
                if res != CommandResult.ACCEPTED and step in self.said:
                    self.statustexts.append((now, 2, self.said[step]))
                if res == CommandResult.ACCEPTED and self.confirm:
                    if step == 'offboard':
                        self.true_mode = px4.OFFBOARD
                    else:
                        self.true_armed = True
                self._pending.remove(item)
        if self.alive:
            self.last_msg = now                         # telemetry streams continuously
            if now >= self._next_hb:
                self._next_hb += 1.0
                self.vehicle = px4.VehicleHeartbeat(1, 1, 2, 12, self.true_armed, True,
                                                    self.true_mode, 4 if self.true_armed else 3)
                self.vehicle_connected = True


def run(ctl, link, t0, t1, dt=0.005, setpoint=True):
    """Tick link + controller from t0 to t1, refreshing an attitude setpoint each tick."""
    n = int(round((t1 - t0) / dt))
    for k in range(n + 1):
        t = round(t0 + k * dt, 9)
        link.tick(t)
        if setpoint:
            ctl.set_attitude(np.eye(3), HOVER_F, t)
        ctl.update(t)
    return t1


def started(link=None, config=None):
    link = link or FakeLink()
    ctl = OffboardController(link, TM, config or OffboardConfig())
    ctl.start(0.0)
    return ctl, link


def test_full_sequence_and_stream_rate():
    ctl, link = started()
    run(ctl, link, 0.0, 6.0)
    assert ctl.state == OffboardState.ACTIVE
    assert [s for _, s in link.commands] == ['offboard', 'arm']
    first_sp = link.setpoints[0][0]
    assert link.commands[0][0] - first_sp >= 1.0 - 1e-9          # pre-stream of 1 s
    times = np.array([t for t, _ in link.setpoints])
    assert np.max(np.diff(times)) <= 0.02 + 1e-9                # never slower than 50 Hz
    assert ctl.measured_rate_hz() == pytest.approx(50.0, rel=0.01)
    assert link.setpoints[-1][1].message.type_mask == 7


def test_rate_holds_with_a_jittery_50hz_timer():
    rng = np.random.default_rng(0)
    ctl, link = started()
    t = 0.0
    for _ in range(400):
        t += 0.02 + rng.uniform(-0.003, 0.003)
        link.tick(t)
        ctl.set_attitude(np.eye(3), HOVER_F, t)
        ctl.update(t)
    times = np.array([t for t, _ in link.setpoints])
    assert len(times) >= 395                      # one per tick: jitter costs no setpoint
    assert np.max(np.diff(times)) < 0.024


def test_send_on_update_follows_the_upstream_and_keeps_alive_when_it_stalls():
    """send_on_update: every new setpoint goes out at once (timer at 200 Hz never adds a
    duplicate while setpoints arrive at 50 Hz); when they stop, the last one is re-sent
    every 1.25 periods until it is older than setpoint_max_age_s."""
    ctl, link = started(config=OffboardConfig(send_on_update=True))
    run(ctl, link, 0.0, 5.0)                       # start-up (setpoint every 5 ms tick)
    assert ctl.state == OffboardState.ACTIVE
    n0 = len(link.setpoints)
    t, arrivals = 5.0, []
    for k in range(1, 1001):                       # 5 s of ticks at 200 Hz
        t = round(5.0 + k * 0.005, 9)
        link.tick(t)
        if k % 4 == 0 and t <= 8.0:                # upstream at 50 Hz for 3 s, then stalls
            ctl.set_attitude(np.eye(3), HOVER_F, t)
            ctl.update(t, send_now=True)
            arrivals.append(t)
            assert link.setpoints[-1][0] == t      # out at once, in the same call
        ctl.update(t)
    during = [ts for ts, _ in link.setpoints[n0:] if ts <= 8.0]
    assert during == arrivals                      # no timer duplicates
    after = np.array([ts for ts, _ in link.setpoints if ts > 8.0])
    assert len(after) > 0 and np.all(np.diff(np.r_[8.0, after]) <= 1.25 * 0.02 + 0.005 + 1e-9)
    assert after[-1] <= 8.0 + 0.5 + 1e-9           # stale after setpoint_max_age_s: stops


def test_nothing_sent_before_vehicle_or_setpoint():
    link = FakeLink()
    link.alive = False
    ctl, _ = started(link)
    run(ctl, link, 0.0, 2.0)
    assert link.setpoints == [] and link.commands == []
    assert ctl.state == OffboardState.WAITING_FOR_VEHICLE
    run(ctl, link, 2.0, 3.0, setpoint=False)      # the last setpoint goes stale
    link.alive = True
    run(ctl, link, 3.0, 4.0, setpoint=False)      # vehicle, but no fresh setpoint
    assert link.setpoints == [] and ctl.state == OffboardState.WAITING_FOR_VEHICLE
    run(ctl, link, 4.0, 9.0)
    assert ctl.state == OffboardState.ACTIVE


def test_arm_first_order():
    ctl, link = started(config=OffboardConfig(order=('arm', 'offboard')))
    run(ctl, link, 0.0, 6.0)
    assert [s for _, s in link.commands] == ['arm', 'offboard'] and ctl.state == OffboardState.ACTIVE


def test_temporarily_rejected_is_retried():
    link = FakeLink(results={'offboard': [1, 1, 0], 'arm': [0]})
    ctl, _ = started(link)
    run(ctl, link, 0.0, 8.0)
    assert ctl.state == OffboardState.ACTIVE
    assert [s for _, s in link.commands] == ['offboard'] * 3 + ['arm']


def test_denied_fails_at_once_and_stops_streaming():
    link = FakeLink(results={'offboard': [2], 'arm': [0]},
                    said={'offboard': 'Offboard mode not available'})
    ctl, _ = started(link)
    run(ctl, link, 0.0, 3.0)
    assert ctl.state == OffboardState.FAILED and 'DENIED' in ctl.reason
    # the reason PX4 gives in STATUSTEXT since the command, not an older text
    assert '(vehicle: Offboard mode not available)' in ctl.reason
    assert 'older' not in ctl.reason
    n = len(link.setpoints)
    run(ctl, link, 3.0, 5.0)
    assert len(link.setpoints) == n and len(link.commands) == 1


def test_accepted_but_never_confirmed_fails_after_attempts():
    link = FakeLink(confirm=False)     # e.g. the packed custom-mode word: ACK yet no change
    ctl, _ = started(link, OffboardConfig(step_timeout_s=2.0, step_attempts=2, retry_interval_s=0.5))
    run(ctl, link, 0.0, 8.0)
    assert ctl.state == OffboardState.FAILED and 'still in AUTO.LOITER' in ctl.reason
    assert [s for _, s in link.commands] == ['offboard', 'offboard']


def test_yields_when_vehicle_leaves_offboard_and_never_fights():
    ctl, link = started()
    run(ctl, link, 0.0, 6.0)
    assert ctl.state == OffboardState.ACTIVE
    n_cmd = len(link.commands)
    link.true_mode = px4.HOLD                      # pilot / failsafe
    run(ctl, link, 6.0, 7.5)
    assert ctl.state == OffboardState.YIELDED and 'AUTO.LOITER' in ctl.reason
    n_sp = len(link.setpoints)
    run(ctl, link, 7.5, 15.0)
    assert len(link.commands) == n_cmd             # no re-request, no re-arm
    assert len(link.setpoints) == n_sp             # and no setpoints
    ctl.resume(15.0)                               # only an explicit request restarts
    run(ctl, link, 15.0, 20.0)
    assert ctl.state == OffboardState.ACTIVE and link.commands[-1][1] == 'offboard'


def test_disarm_by_pilot_yields():
    ctl, link = started()
    run(ctl, link, 0.0, 6.0)
    link.true_armed = False
    run(ctl, link, 6.0, 7.5)
    assert ctl.state == OffboardState.YIELDED and 'disarmed' in ctl.reason


def test_link_loss_stops_setpoints_and_return_yields():
    ctl, link = started(config=OffboardConfig(telemetry_timeout_s=0.5))
    run(ctl, link, 0.0, 6.0)
    link.alive = False
    run(ctl, link, 6.0, 6.45)
    assert ctl.state == OffboardState.ACTIVE
    run(ctl, link, 6.45, 6.6)
    assert ctl.state == OffboardState.LINK_LOST
    n_sp = len(link.setpoints)
    assert link.setpoints[-1][0] <= 6.51
    run(ctl, link, 6.6, 9.0)
    assert len(link.setpoints) == n_sp
    link.alive = True
    n_cmd = len(link.commands)
    run(ctl, link, 9.0, 12.0)
    assert ctl.state == OffboardState.YIELDED and 'link returned' in ctl.reason
    assert len(link.commands) == n_cmd and len(link.setpoints) == n_sp


def test_stale_setpoint_is_not_streamed():
    ctl, link = started(config=OffboardConfig(setpoint_max_age_s=0.2))
    run(ctl, link, 0.0, 6.0)
    n = len(link.setpoints)
    run(ctl, link, 6.0, 7.0, setpoint=False)       # upstream controller stopped
    assert len(link.setpoints) - n == pytest.approx(10, abs=1)   # 0.2 s more at 50 Hz


def test_set_attitude_rejects_bad_input_and_keeps_previous():
    ctl, _ = started()
    ctl.set_attitude(np.eye(3), 40.0, 0.0)
    good = ctl.command
    with pytest.raises(ValueError, match='R_d'):
        ctl.set_attitude(np.ones((3, 3)), 40.0, 0.1)
    with pytest.raises(ValueError, match='Omega_d'):
        ctl.set_body_rates([0, 0, np.inf], 40.0, 0.1)
    assert ctl.command is good


@pytest.mark.parametrize('kw,match', [(dict(setpoint_rate_hz=2.0), '2 Hz'),
                                      (dict(order=('arm', 'arm')), 'order'),
                                      (dict(step_attempts=0), 'step_attempts'),
                                      (dict(telemetry_timeout_s=0.0), 'telemetry_timeout_s')])
def test_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        OffboardConfig(**kw)


def test_position_mode_streams_position_targets_and_no_thrust():
    """mode position (the comparison with PX4's controller): the same start sequence
    and stream, SET_POSITION_TARGET_LOCAL_NED instead of SET_ATTITUDE_TARGET."""
    ctl, link = started()
    for k in range(int(6.0 / 0.005) + 1):
        t = round(k * 0.005, 9)
        link.tick(t)
        ctl.set_position((1.0, 2.0, -1.0), (0.5, 0.0, 0.0), (0.0, 0.25, 0.0), 0.25, t)
        ctl.update(t)
    assert ctl.state == OffboardState.ACTIVE
    msg = link.setpoints[-1][1].message
    assert msg.get_type() == 'SET_POSITION_TARGET_LOCAL_NED'
    assert (msg.x, msg.y, msg.z, msg.vx, msg.afy, msg.yaw) == (1.0, 2.0, -1.0, 0.5, 0.25, 0.25)
    assert len(ctl.thrust_sent) == 0 and ctl.thrust_saturations == 0
    with pytest.raises(ValueError, match='b must'):
        ctl.set_position((0.0, float('nan'), 0.0), (0, 0, 0), (0, 0, 0), 0.0, 6.0)
    assert ctl.command.b.tolist() == [1.0, 2.0, -1.0]          # the previous one is kept
