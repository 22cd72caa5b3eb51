"""Recorder node: the graph's topics into a new rosbag2 directory (MCAP or sqlite3), as
received (raw CDR), stamped with the receive time in the node's clock. The ROS executable
``recorder``; the bag itself is :mod:`.bag`. README "Recording and analysis" gives the
guarantees (clean stop, SIGKILL loss bound ``flush_period_s``, errors at start = exit 2,
a write error while recording = exit 1).

Parameters (``core/params.py``, group ``recorder``, all read once at start): ``topics``
(empty: every topic of the graph, ``wire/topics.GRAPH``; relative names resolve in the
node's namespace; a topic the graph does not define is typed from the graph when a
publisher appears), ``output_dir`` (required, must not exist), ``storage``,
``flush_period_s``, ``fsync``, ``queue_depth``, ``discovery_period_s``, ``min_free_mb``.

Time: sim time under ``use_sim_time`` — the newest of rclpy's time source and the node's
own /clock subscription, so a message that overtakes its /clock is not stamped 0 or one
step early by a lagging time source. Like ``ros2 bag record``, only messages published
after the recorder matched the publisher are recorded: start it before the flight and let
the simulator's ``start_gate`` count it (``qgc-bringup`` does).
"""
from __future__ import annotations

import shutil
import sys
from dataclasses import dataclass

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks

from ..core.params import ParameterError
from .bag import BagSink, RecorderError
from .params import SchemaNode
from .runtime import EXIT_PARAMETER_ERROR, exit_watchdog, run_node
from .wire import topics as T
from .wire.cdr import clock_ns_from_cdr
from .wire.qos import subscription_qos

MATCH_POLL_S = 0.2    # wall period of logging matched-publisher changes
SWEEP_LIMIT = 1000    # messages taken per subscription per sweep (bounds one callback)


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's parameters, each checked by the schema; here what ties them."""

    topics: tuple[str, ...]
    output_dir: str
    storage: str
    flush_period_s: float
    fsync: bool
    queue_depth: int
    discovery_period_s: float
    min_free_mb: float

    def __post_init__(self):
        if not self.output_dir:
            raise ParameterError('output_dir: required (the bag directory to create)')
        if len(set(self.topics)) != len(self.topics):
            raise ParameterError(f'topics: duplicates in {list(self.topics)}')


class RecorderNode(SchemaNode):
    """Records ``topics`` into a new bag at ``output_dir`` (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('recorder', **kwargs)
        self.failed = False
        self.sink = BagSink(self.config.output_dir, self.config.storage, self.config.fsync,
                            self.config.min_free_mb)
        try:
            self._setup()
        except BaseException:
            # nothing half-made is left behind: no empty bag from a failed start
            self.sink.abort()
            shutil.rmtree(self.sink.path, ignore_errors=True)
            raise

    def build(self, values: dict) -> RecorderConfig:
        values = dict(values, topics=tuple(values['topics'] or (t.name for t in T.GRAPH)))
        return RecorderConfig(**values)

    def _setup(self) -> None:
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._sim_time = bool(self.get_parameter('use_sim_time').value)
        self._clock_ns = 0          # newest /clock we received ourselves
        self._subs = {}
        self._takers = []           # (subscription, handler) for sweeping
        self._pending: dict[str, str] = {}    # resolved topic -> as given, type unknown yet
        clock_topic = self.resolve_topic_name('/clock')
        for name in self.config.topics:
            topic = self.resolve_topic_name(name)
            known = T.BY_NAME.get(name)
            if known is not None:
                self._start(topic, known.type_name, [known.qos],
                            subscription_qos([known.qos], self.config.queue_depth))
            else:
                self._pending[topic] = name
        if self._sim_time and clock_topic not in self._subs:
            # Only to stamp with the newest sim time; not recorded.
            T.subscription(self, T.CLOCK, self._on_clock_only, raw=True,
                           qos=subscription_qos([T.CLOCK.qos], self.config.queue_depth))
        self.create_timer(self.config.flush_period_s, self._flush, clock=self._steady)
        self._matched: dict[str, int] = {}
        self._unmatched_since: dict[str, int] = {}
        self._warned: set[str] = set()
        self.create_timer(MATCH_POLL_S, self._watch_matches, clock=self._steady)
        if self._pending:
            self.create_timer(self.config.discovery_period_s, self._discover, clock=self._steady)
        self.get_logger().info(
            f'recording {len(self._subs)} topic(s) to {self.sink.path} ({self.config.storage}, '
            f'flush every {self.config.flush_period_s} s)' +
            (f'; waiting for publishers of {sorted(self._pending)}' if self._pending else ''))

    # -- subscriptions ------------------------------------------------------------------
    def _start(self, topic: str, ros_type: str, offered: list, sub_qos) -> None:
        self.sink.add_topic(topic, ros_type, offered)
        is_clock = ros_type == T.CLOCK.type_name and topic.endswith(T.CLOCK.name)
        handler = self._clock_handler(topic) if is_clock else self._record_handler(topic)
        def cb(raw: bytes) -> None:
            handler(raw)
            self._sweep(SWEEP_LIMIT)

        # No event handlers (not even rclpy's defaults): each one joins every wait set and
        # rclpy's executor costs ~10 µs per entity per wake-up (measured: 58 entities made
        # ~600 µs). Matches and unmatched publishers are polled by _watch_matches instead.
        sub = self.create_subscription(
            T.message_class(ros_type), topic, cb, sub_qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        self._subs[topic] = sub
        self._takers.append((sub, handler))

    def _watch_matches(self) -> None:
        """Log every change of the number of matched publishers of a recorded topic, and
        warn when the graph has publishers that did not match (incompatible QoS)."""
        for topic, sub in self._subs.items():
            n = sub.get_publisher_count()
            if n != self._matched.get(topic, 0):
                self._matched[topic] = n
                self.get_logger().info(f'{topic}: {n} publisher(s) matched')
                self._unmatched_since.pop(topic, None)
            if self.count_publishers(topic) > n:
                # discovery takes a moment: complain only when it lasts
                t0 = self._unmatched_since.setdefault(topic, self._steady.now().nanoseconds)
                if self._steady.now().nanoseconds - t0 > 2e9 and topic not in self._warned:
                    self._warned.add(topic)
                    self.get_logger().warning(
                        f'{topic}: {self.count_publishers(topic) - n} publisher(s) in the graph '
                        'do not match the recorder (incompatible QoS?); they are NOT recorded')
            else:
                self._unmatched_since.pop(topic, None)

    def _now_ns(self) -> int:
        t = self.get_clock().now().nanoseconds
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

    def _sweep(self, limit: int) -> None:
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
            self._fail(f'write failed: {exc}')

    # -- timers -------------------------------------------------------------------------
    def _flush(self) -> None:
        if self.failed:
            return
        try:
            self.sink.flush()
        except OSError as exc:
            self._fail(f'flush failed: {exc}')

    def _fail(self, what: str) -> None:
        """Disk full or gone: stop recording, keep what is there, leave with status 1."""
        self.failed = True
        self.get_logger().error(f'{self.sink.path}: {what}; recording stopped')
        rclpy.try_shutdown(context=self.context)

    def _discover(self) -> None:
        if not self._pending:
            return
        types = dict(self.get_topic_names_and_types())
        for topic in list(self._pending):
            if topic not in types:
                continue
            if len(types[topic]) != 1:
                self.get_logger().error(f'{topic}: several types {types[topic]}; not recorded')
                del self._pending[topic]
                continue
            ros_type = types[topic][0]
            offered = [p.qos_profile for p in self.get_publishers_info_by_topic(topic)]
            if not offered:
                continue
            try:
                T.message_class(ros_type)
                self._start(topic, ros_type, offered,
                            subscription_qos(offered, self.config.queue_depth))
            except (ImportError, AttributeError, RecorderError) as exc:
                self.get_logger().error(f'{topic}: cannot record type {ros_type}: {exc}')
            else:
                self.get_logger().info(f'{topic}: recording as {ros_type}')
            del self._pending[topic]

    # -- end ----------------------------------------------------------------------------
    def counts_summary(self) -> str:
        return ', '.join(f'{t}: {n}' for t, n in self.sink.counts.items())

    def on_shutdown(self) -> None:
        """Close the bag (complete and readable) and log what it holds (run_node calls
        this on SIGINT/SIGTERM)."""
        # Take what the middleware already delivered, so a clean stop loses nothing.
        self._sweep(1_000_000)
        closed = True
        try:
            self.sink.close()
        except OSError as exc:
            self.failed, closed = True, False
            self.get_logger().error(f'{self.sink.path}: closing failed: {exc}')
        if self._pending:
            self.get_logger().warning(f'never saw a publisher of {sorted(self._pending)}: '
                                      'not in the bag')
        total = sum(self.sink.counts.values())
        msg = (f'bag closed: {self.sink.path}' if closed else
               f'bag NOT complete: {self.sink.path} keeps what was flushed (read it with '
               'qgc-analyze, complete it with qgc-analyze --recover)') + \
            f', {total} messages received ({self.counts_summary()})'
        # The context may be shut down already (signal): the logger still works.
        self.get_logger().info(msg)


def main(args=None) -> int:
    """``ros2 run quad_geometric_control recorder --ros-args -p output_dir:=DIR``."""
    state = {}

    def factory():
        try:
            node = RecorderNode()
        except (RecorderError, ParameterError) as exc:
            print(f'[recorder] cannot record: {getattr(exc, "reason", exc)}', file=sys.stderr)
            exit_watchdog(EXIT_PARAMETER_ERROR)
            raise SystemExit(EXIT_PARAMETER_ERROR) from None
        state['node'] = node
        return node

    # The single-threaded executor: the events executor does not stop on SIGINT here.
    rc = run_node(factory, args, executor_kind='single')
    node = state.get('node')
    return 1 if rc == 0 and node is not None and node.failed else rc


if __name__ == '__main__':
    sys.exit(main())
