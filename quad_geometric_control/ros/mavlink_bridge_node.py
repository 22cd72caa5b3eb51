"""ROS bridge to a PX4 vehicle over MAVLink: ``attitude_target`` in, ``odom`` out.

A thin node on :class:`~quad_geometric_control.mavlink.bridge.BridgeRun` (the run: link,
offboard controller, duration, end action, latency, statistics; its docstring gives the
exit statuses 0/2/3/4):

* the link is opened in a one-shot timer after construction (no network I/O in the
  constructor); a steady-clock timer (PX4 runs in real time, never sim time) services it,
  and a reader thread wakes the executor (a guard condition) as soon as the socket is
  readable, so telemetry is not held for a tick;
* telemetry → ``odom`` (nav_msgs/Odometry ENU/FLU in ``world_frame``, map or odom,
  stamped with the wall clock's now, or with ``odom_clock: vehicle`` with the vehicle's
  telemetry time placed at the local epoch) and, with ``publish_tf`` where tf2_msgs
  exists, the same pose as ``world_frame → base_link`` on ``/tf`` (ros/odom_tf.py);
  the offboard state → ``offboard_state`` (std_msgs/String, latched: guidance's takeoff
  waits for ``active``);
  ``attitude_target`` → SET_ATTITUDE_TARGET (attitude + thrust, or body rates + thrust),
  at once with ``send_on_update`` (a target in another frame than ``world_frame`` is
  rejected with the reason); a target whose stamp is older than the setpoint age
  limit on the odom clock (or from the future) is not sent;
* ``mode: position`` is the comparison with PX4's own controller, not our law: the
  bridge reads ``reference`` instead (guidance's b_d, v_d, a_d, heading) and sends it as
  SET_POSITION_TARGET_LOCAL_NED with velocity and acceleration feed-forward, so PX4's
  mc_pos_control flies the same plan (``qgc-px4-compare``);
* services (std_srvs/Trigger) ``~/start``, ``~/resume``, ``~/stop`` for the operator (the
  bridge never re-takes the vehicle on its own);
* parameters: ``core/params.py`` group ``mavlink_bridge`` plus the shared ones
  (``vehicle.mass``, ``vehicle.gravity``, ``world_frame``, ``publish_tf``, ...) and the
  attitude law's ``K``, ``kappa``, ``p`` (body-rate mode), all
  read once at start; ``use_sim_time`` is forced false.
"""
from __future__ import annotations

import sys
import time

from rclpy.clock import Clock, ClockType
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ..mavlink.bridge import BridgeConfig, BridgeRun, SocketWatcher
from ..mavlink.connection import TelemetrySample
from .odom_tf import OdomTf
from .params import SchemaNode
from .runtime import run_node
from .wire import cdr
from .wire import conversions as cv
from .wire import topics as T


class _Log:
    """The node's logger while its context lives, stdout after (rosout is gone then)."""

    def __init__(self, node):
        self._node = node

    def __getattr__(self, level):
        if self._node.context.ok():
            return getattr(self._node.get_logger(), level)
        return lambda msg: print(f'[mavlink_bridge] {msg}', flush=True)


class MavlinkBridgeNode(SchemaNode):
    def __init__(self, **kwargs):
        # PX4 runs in real time and nothing publishes /clock for it: the wall clock
        super().__init__('mavlink_bridge', wall_clock=True, **kwargs)
        self.pub_state = T.publisher(self, T.OFFBOARD_STATE)
        self.run = BridgeRun(self.config, _Log(self), on_finish=self._on_finish,
                             on_state=self._on_state)
        self.run.link.add_state_listener(self._on_telemetry)
        self.pub_odom = T.publisher(self, T.ODOM)
        self.world_frame = self.get_parameter('world_frame').value    # validated (build)
        self._tf = OdomTf(self, self.get_parameter('publish_tf').value)
        self._on_state(self.run.ctl.state)
        # the chain's messages as CDR (composed, ros/control_chain.py: by a call), read by
        # wire/cdr.py; a malformed one is rejected with the reason like an invalid one
        topic, on_msg = ((T.REFERENCE, self._on_reference) if self.config.mode == 'position'
                         else (T.ATTITUDE_TARGET, self._on_target))
        decode = topic.decode

        def on_raw(raw, on_msg=on_msg, decode=decode, what=topic.name):
            try:
                msg = decode(raw)
            except cv.MessageError as exc:
                self.run.targets_rejected += 1
                self.get_logger().warning(f'{what} rejected: {exc}', throttle_duration_sec=2.0)
                return
            on_msg(msg)
        T.subscription(self, topic, on_raw, raw=True)
        for what in ('start', 'resume', 'stop'):
            self.create_service(Trigger, f'~/{what}',
                                lambda _req, resp, what=what: self._request(resp, what))
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._open_timer = self.create_timer(0.0, self._open, clock=self._steady)
        self._watcher: SocketWatcher | None = None
        self._shut = False

    def build(self, values: dict) -> BridgeConfig:
        return BridgeConfig.from_values(values)

    @property
    def exit_status(self) -> int:
        return self.run.exit_status

    def _open(self) -> None:
        self.destroy_timer(self._open_timer)
        if not self.run.open(time.monotonic()):
            return
        # one tick per setpoint period: with send_on_update the targets drive the stream and
        # the tick only re-sends when they stall (then every second tick, far above PX4's
        # 2 Hz); a finer tick would wake the executor more often than the telemetry does,
        # and telemetry arriving during a wake-up waits for it
        self.create_timer(1.0 / self.config.setpoint_rate_hz,
                          lambda: self.run.service(time.monotonic()), clock=self._steady)
        fd = self.run.link.fileno()   # an injected transport without one: the timer only
        if fd is not None:
            gc = self.create_guard_condition(self._on_readable)
            self._watcher = SocketWatcher(fd, gc.trigger)

    def _on_readable(self) -> None:
        try:
            self.run.service(self._watcher.woke_at)
        finally:
            self._watcher.idle()

    def _on_finish(self, status: int) -> None:
        # a moment for what is in flight, then a context shutdown ends spin() (run_node
        # returns exit_status)
        self.create_timer(0.5, self.context.try_shutdown, clock=self._steady)

    def _request(self, response, what: str):
        response.success, response.message = self.run.request(what, time.monotonic())
        return response

    def _on_state(self, state) -> None:
        if self.context.ok():           # not after the context (shutting down)
            self.pub_state.publish(String(data=state.value))

    def _on_telemetry(self, sample: TelemetrySample) -> None:
        stamp = self.run.odom_stamp(sample, self.get_clock().now().nanoseconds)
        odom = cdr.odom(self.run.odom_state(sample), stamp, self.world_frame)
        # noted first: composed, the publish runs guidance and position_control and hands
        # their target back to this node before it returns
        self.run.note_odom(stamp, sample.t_received)
        self.pub_odom.publish(odom)
        self._tf.publish(cdr.odometry(odom))          # the view odom was packed from

    def _on_target(self, msg) -> None:
        t_in = time.monotonic()
        try:
            target = cv.target_from_attitude_msg(msg, self.config.mass, self.world_frame)
        except ValueError as exc:
            target = exc
        why = self.run.on_target(target, cv.stamp_ns(msg.header.stamp),
                                 self.run.odom_now_ns(self.get_clock().now().nanoseconds), t_in)
        if why is not None:
            self.get_logger().warning(f'attitude_target rejected: {why}',
                                      throttle_duration_sec=2.0)

    def _on_reference(self, msg) -> None:
        t_in = time.monotonic()
        try:
            ref = cv.flat_from_reference(msg, self.world_frame)
        except ValueError as exc:
            ref = exc
        why = self.run.on_reference(ref, cv.stamp_ns(msg.header.stamp),
                                    self.run.odom_now_ns(self.get_clock().now().nanoseconds),
                                    t_in)
        if why is not None:
            self.get_logger().warning(f'reference rejected: {why}', throttle_duration_sec=2.0)

    def on_shutdown(self) -> None:
        if self._shut:          # run_node calls it, then destroy_node() again
            return
        self._shut = True
        if self._watcher is not None:
            self._watcher.close()
        self.run.close()

    def destroy_node(self):
        self.on_shutdown()
        return super().destroy_node()


def main(args=None):
    # SingleThreadedExecutor: rclpy's EventsExecutor does not support guard conditions
    # ("Guard conditions not supported"), which wake us when the socket is readable. (Its
    # create_task from the reader thread works, but was not faster here, and a task that
    # raises crashes the process.)
    return run_node(MavlinkBridgeNode, args, executor_kind='single')


if __name__ == '__main__':
    sys.exit(main())
