"""Recorder node: the graph's topics into a new rosbag2 directory (MCAP or sqlite3), as
received (raw CDR), stamped with the receive time in the node's clock. The ROS executable
``recorder``; the bag itself is :mod:`.bag`. README "Recording and analysis" gives the
guarantees (clean stop, SIGKILL loss bound ``flush_period_s``, errors at start = exit 2,
a write error while recording = exit 1).

Parameters (``core/params.py``, group ``recorder``, all read once at start): ``topics``
(empty: every topic of the graph, ``wire/topics.GRAPH``; relative names resolve in the
node's namespace; a topic the graph does not define is typed from the graph when a
publisher appears), ``output_dir`` (required, must not exist), ``storage``,
``flush_period_s``, ``fsync``, ``queue_depth``, ``discovery_period_s``, ``min_free_mb``,
``scenario_file`` (the bag describes itself: the file's text is the bag's first message,
on ``scenario`` (std_msgs/String), so that it survives a killed recorder too;
``qgc-analyze`` reads the vehicle and the step from it).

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
from pathlib import Path

import rclpy
from rclpy.clock import Clock, ClockType

from ..core.params import ParameterError
from .bag import BagSink, RecorderError
from .params import SchemaNode
from .recording import Recording
from .runtime import EXIT_PARAMETER_ERROR, exit_watchdog, run_node
from .wire import topics as T

MATCH_POLL_S = 0.2    # wall period of logging matched-publisher changes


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
    scenario_file: str = ''

    def __post_init__(self):
        if not self.output_dir:
            raise ParameterError('output_dir: required (the bag directory to create)')
        if len(set(self.topics)) != len(self.topics):
            raise ParameterError(f'topics: duplicates in {list(self.topics)}')


class RecorderNode(SchemaNode):
    """Records ``topics`` into a new bag at ``output_dir`` (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('recorder', **kwargs)
        cfg = self.config
        self.sink = BagSink(cfg.output_dir, cfg.storage, cfg.fsync, cfg.min_free_mb)
        try:
            self.rec = Recording(self, self.sink, cfg.queue_depth,
                                 bool(self.get_parameter('use_sim_time').value), self._fail)
            if cfg.scenario_file:
                self._record_scenario(cfg.scenario_file)
            self.rec.record(cfg.topics)
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self.create_timer(cfg.flush_period_s, self._flush, clock=steady)
            self.create_timer(MATCH_POLL_S, self.rec.watch_matches, clock=steady)
            if self.rec.pending:
                self.create_timer(cfg.discovery_period_s, self.rec.discover, clock=steady)
        except BaseException:
            # nothing half-made is left behind: no empty bag from a failed start
            self.sink.abort()
            shutil.rmtree(self.sink.path, ignore_errors=True)
            raise
        pending = sorted(self.rec.pending)
        self.get_logger().info(
            f'recording {len(self.rec.subs)} topic(s) to {self.sink.path} ({cfg.storage}, '
            f'flush every {cfg.flush_period_s} s)' +
            (f'; waiting for publishers of {pending}' if pending else ''))

    def build(self, values: dict) -> RecorderConfig:
        values = dict(values, topics=tuple(values['topics'] or (t.name for t in T.GRAPH)))
        return RecorderConfig(**values)

    def _record_scenario(self, path: str) -> None:
        """The scenario file's text as the bag's first message, on ``scenario``."""
        from rclpy.serialization import serialize_message
        from std_msgs.msg import String
        try:
            text = Path(path).read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ParameterError(f'scenario_file: cannot read {path}: {exc}') from None
        topic = self.resolve_topic_name(T.SCENARIO.name)
        self.sink.add_topic(topic, T.SCENARIO.type_name, [T.SCENARIO.qos])
        self.sink.write(topic, self.get_clock().now().nanoseconds,
                        serialize_message(String(data=text)))
        self.get_logger().info(f'{topic}: {path} recorded ({len(text)} characters)')

    @property
    def failed(self) -> bool:
        return self.rec.failed

    def _flush(self) -> None:
        if self.rec.failed:
            return
        try:
            self.sink.flush()
        except OSError as exc:
            self.rec.failed = True
            self._fail(f'flush failed: {exc}')

    def _fail(self, what: str) -> None:
        """Disk full or gone: stop recording, keep what is there, leave with status 1."""
        self.get_logger().error(f'{self.sink.path}: {what}; recording stopped')
        rclpy.try_shutdown(context=self.context)

    def on_shutdown(self) -> None:
        """Close the bag (complete and readable) and log what it holds (run_node calls
        this on SIGINT/SIGTERM)."""
        # Take what the middleware already delivered, so a clean stop loses nothing.
        self.rec.sweep(1_000_000)
        closed = True
        try:
            self.sink.close()
        except OSError as exc:
            self.rec.failed, closed = True, False
            self.get_logger().error(f'{self.sink.path}: closing failed: {exc}')
        if self.rec.pending:
            self.get_logger().warning(f'never saw a publisher of {sorted(self.rec.pending)}: '
                                      'not in the bag')
        counts = ', '.join(f'{t}: {n}' for t, n in self.sink.counts.items())
        msg = (f'bag closed: {self.sink.path}' if closed else
               f'bag NOT complete: {self.sink.path} keeps what was flushed (read it with '
               'qgc-analyze, complete it with qgc-analyze --recover)') + \
            f', {sum(self.sink.counts.values())} messages received ({counts})'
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
