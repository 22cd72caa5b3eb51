"""The recorder's subscriptions (``ros/recorder_node.py`` wires them): every recorded topic
taken raw into a :class:`~.bag.BagSink`, swept in bursts; the matched publishers polled;
topics the graph does not define typed from the graph when a publisher appears.
"""
from __future__ import annotations

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks

from .bag import RecorderError
from .wire import topics as T
from .wire.cdr import clock_ns_from_cdr
from .wire.qos import subscription_qos

SWEEP_LIMIT = 1000    # messages taken per subscription per sweep (bounds one callback)


class Recording:
    """The subscriptions of ``node`` that write into ``sink``. ``on_error(what)`` is called
    once when a write fails (disk full); nothing is written after it."""

    def __init__(self, node, sink, queue_depth: int, sim_time: bool, on_error):
        self.node, self.sink, self.queue_depth = node, sink, queue_depth
        self._sim_time = sim_time
        self._on_error = on_error
        self.failed = False
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._clock_ns = 0          # newest /clock we received ourselves
        self.subs = {}
        self._takers = []           # (subscription, handler) for sweeping
        self.pending: dict[str, str] = {}    # resolved topic -> as given, type unknown yet
        self._matched: dict[str, int] = {}
        self._unmatched_since: dict[str, int] = {}
        self._warned: set[str] = set()

    def record(self, names) -> None:
        """Subscribe to ``names`` (as given: relative names resolve in the namespace);
        a name the graph does not define waits for :meth:`discover`."""
        for name in names:
            topic = self.node.resolve_topic_name(name)
            known = T.BY_NAME.get(name)
            if known is not None:
                self._start(topic, known.type_name, [known.qos],
                            subscription_qos([known.qos], self.queue_depth))
            else:
                self.pending[topic] = name
        if self._sim_time and self.node.resolve_topic_name(T.CLOCK.name) not in self.subs:
            # Only to stamp with the newest sim time; not recorded.
            T.subscription(self.node, T.CLOCK, self._on_clock_only, raw=True,
                           qos=subscription_qos([T.CLOCK.qos], self.queue_depth))

    def _start(self, topic: str, ros_type: str, offered: list, sub_qos) -> None:
        self.sink.add_topic(topic, ros_type, offered)
        is_clock = ros_type == T.CLOCK.type_name and topic.endswith(T.CLOCK.name)
        handler = self._clock_handler(topic) if is_clock else self._record_handler(topic)
        def cb(raw: bytes) -> None:
            handler(raw)
            self.sweep(SWEEP_LIMIT)

        # No event handlers (not even rclpy's defaults): each one joins every wait set and
        # rclpy's executor costs ~10 µs per entity per wake-up (measured: 58 entities made
        # ~600 µs). Matches and unmatched publishers are polled by watch_matches instead.
        sub = self.node.create_subscription(
            T.message_class(ros_type), topic, cb, sub_qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        self.subs[topic] = sub
        self._takers.append((sub, handler))

    def watch_matches(self) -> None:
        """Log every change of the number of matched publishers of a recorded topic, and
        warn when the graph has publishers that did not match (incompatible QoS)."""
        for topic, sub in self.subs.items():
            n = sub.get_publisher_count()
            if n != self._matched.get(topic, 0):
                self._matched[topic] = n
                self.node.get_logger().info(f'{topic}: {n} publisher(s) matched')
                self._unmatched_since.pop(topic, None)
            if self.node.count_publishers(topic) > n:
                # discovery takes a moment: complain only when it lasts
                t0 = self._unmatched_since.setdefault(topic, self._steady.now().nanoseconds)
                if self._steady.now().nanoseconds - t0 > 2e9 and topic not in self._warned:
                    self._warned.add(topic)
                    extra = self.node.count_publishers(topic) - n
                    self.node.get_logger().warning(
                        f'{topic}: {extra} publisher(s) in the graph do not match the recorder '
                        '(incompatible QoS?); they are NOT recorded')
            else:
                self._unmatched_since.pop(topic, None)

    def _now_ns(self) -> int:
        t = self.node.get_clock().now().nanoseconds
        # The time source may not have taken the /clock that came with this message yet.
        return self._clock_ns if self._sim_time and self._clock_ns > t else t

    def _record_handler(self, topic: str):
        def handle(raw: bytes) -> None:
            self._write(topic, self._now_ns(), raw)
        return handle

    def _clock_handler(self, topic: str):
        def handle(raw: bytes) -> None:
            self._on_clock_only(raw)
            self._write(topic, self._now_ns(), raw)
        return handle

    def sweep(self, limit: int) -> None:
        """Take what is already waiting on every subscription. One executor wake-up then
        records a whole burst: rclpy's executor costs ~100 µs per callback here, a take
        ~5 µs (measured with tools/recorder_bench.py)."""
        for sub, handler in self._takers:
            for _ in range(limit):
                try:
                    with sub.handle:
                        got = sub.handle.take_message(sub.msg_type, True)
                except Exception:  # context shut down or handle gone: nothing more to take
                    break
                if got is None:
                    break
                handler(got[0])

    def _on_clock_only(self, raw: bytes) -> None:
        t = clock_ns_from_cdr(raw)
        if t > self._clock_ns:
            self._clock_ns = t

    def _write(self, topic: str, t_ns: int, raw: bytes) -> None:
        if self.failed:
            return
        try:
            self.sink.write(topic, t_ns, raw)
        except OSError as exc:
            self.failed = True
            self._on_error(f'write failed: {exc}')

    def discover(self) -> None:
        """Type the pending topics whose publishers the graph knows now, and record them."""
        if not self.pending:
            return
        types = dict(self.node.get_topic_names_and_types())
        for topic in list(self.pending):
            if topic not in types:
                continue
            if len(types[topic]) != 1:
                self.node.get_logger().error(
                    f'{topic}: several types {types[topic]}; not recorded')
                del self.pending[topic]
                continue
            ros_type = types[topic][0]
            offered = [p.qos_profile for p in self.node.get_publishers_info_by_topic(topic)]
            if not offered:
                continue
            try:
                T.message_class(ros_type)
                self._start(topic, ros_type, offered,
                            subscription_qos(offered, self.queue_depth))
            except (ImportError, AttributeError, RecorderError) as exc:
                self.node.get_logger().error(f'{topic}: cannot record type {ros_type}: {exc}')
            else:
                self.node.get_logger().info(f'{topic}: recording as {ros_type}')
            del self.pending[topic]
