"""Recorder node: the graph's topics into a rosbag2 directory, with ``rosbags`` (pinned
0.11.9 in requirements.txt). The ROS executable ``recorder``.

Parameters (all read once at start; descriptors give units and choices):

* ``topics`` (string[]) — topics to record; relative names resolve in the node's
  namespace (``-r __ns:=/uav1`` records ``/uav1/odom``). Default: every topic of the graph
  (DESIGN §4): odom, reference, attitude_target, wrench_cmd, rotor_cmd, waypoints,
  planned_path, waypoint_markers and /clock. Types of those are known up front; the type
  of any other topic is discovered from the graph when a publisher appears.
* ``output_dir`` (string, required) — the bag directory to create; it must not exist.
* ``storage`` — ``mcap`` (default) or ``sqlite3``.
* ``flush_period_s`` — wall-clock period of flushing to disk (MCAP: close the pending chunk
  and flush the file; sqlite3: commit). This is the loss bound on SIGKILL.
* ``fsync`` — also fsync at every flush (survives a power cut, not just a killed process).
* ``queue_depth`` — history depth of the recording subscriptions.
* ``discovery_period_s`` — how often to look for topics whose type is still unknown.
* ``min_free_mb`` — refuse to start when the target file system has less free space.

Bag contents: message bytes as received (raw CDR, no re-serialisation); timestamps are
the RECEIVE time in the node's clock — sim time under ``use_sim_time`` (the newest of
rclpy's time source and the node's own /clock subscription, so a message that overtakes
its /clock is not stamped 0 or one step early by a lagging time source); message
definitions and RIHS01 hashes from the rosbags typestore of ROS 2 Kilted (identical to
Jazzy's for these types) so ``ros2 bag info/play``, Foxglove and PlotJuggler open it;
offered QoS per topic in metadata (rosbag2 format version 9).

Nothing lost: SIGINT/SIGTERM close the bag (index, footer, metadata.yaml) after taking
what the middleware already delivered, and log per-topic counts. On SIGKILL whatever was
flushed stays on disk: lost are at most the messages received in the last
``flush_period_s`` of wall time (default 0.2 s; plus what the middleware had not handed
over yet). Such a bag has no metadata.yaml (MCAP: no footer either); ``tools.bag_analysis``
/ ``qgc-analyze`` read it as it is, and ``recover_bag`` / ``qgc-analyze --recover``
rewrite it complete. A path that exists or cannot be created, or a disk with less than
``min_free_mb`` free, is an error at start (exit 2, message on stderr), never a silent
empty bag. A write error while recording (disk filled up) is logged, recording stops,
the bag keeps what was flushed, and the node exits with status 1.

Like ``ros2 bag record``, the recorder only gets messages published after it matched the
publisher (the graph's topics are volatile, except the latched ones): start it before the
flight, and let the simulator's ``start_gate`` count it (``qgc-bringup`` does).
"""
from __future__ import annotations

import importlib
import os
import shutil
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import rclpy
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import qos as graph_qos
from .node_base import exit_watchdog, run_node

# Topic (relative unless absolute) → (ROS type name, QoS the graph's publisher offers).
GRAPH_TOPICS: dict[str, tuple[str, QoSProfile]] = {
    'odom': ('nav_msgs/msg/Odometry', graph_qos.STATE),
    'reference': ('trajectory_msgs/msg/MultiDOFJointTrajectory', graph_qos.STATE),
    'attitude_target': ('trajectory_msgs/msg/MultiDOFJointTrajectory', graph_qos.STATE),
    'wrench_cmd': ('geometry_msgs/msg/WrenchStamped', graph_qos.STATE),
    'rotor_cmd': ('sensor_msgs/msg/JointState', graph_qos.STATE),
    'waypoints': ('nav_msgs/msg/Path', graph_qos.LATCHED),
    'planned_path': ('nav_msgs/msg/Path', graph_qos.LATCHED),
    'waypoint_markers': ('visualization_msgs/msg/MarkerArray', graph_qos.LATCHED),
    'offboard_state': ('std_msgs/msg/String', graph_qos.LATCHED),
    '/clock': ('rosgraph_msgs/msg/Clock', graph_qos.CLOCK),
}
DEFAULT_TOPICS = tuple(GRAPH_TOPICS)
STORAGES = ('mcap', 'sqlite3')
ROSBAG2_VERSION = 9   # rosbag2 metadata version of Jazzy/Kilted
MATCH_POLL_S = 0.2    # wall period of logging matched-publisher changes
SWEEP_LIMIT = 1000    # messages taken per subscription per sweep (bounds one callback)


class RecorderError(RuntimeError):
    """The bag cannot be created or written; the message names the path and the reason."""


@dataclass(frozen=True)
class RecorderConfig:
    """Validated recorder parameters (see the module docstring)."""

    topics: tuple[str, ...]
    output_dir: str
    storage: str = 'mcap'
    flush_period_s: float = 0.2
    fsync: bool = False
    queue_depth: int = 1000
    discovery_period_s: float = 0.5
    min_free_mb: float = 16.0

    def __post_init__(self):
        if not self.output_dir:
            raise RecorderError('output_dir: required (the bag directory to create)')
        if self.storage not in STORAGES:
            raise RecorderError(f'storage: must be one of {list(STORAGES)}, got {self.storage!r}')
        if not self.topics:
            raise RecorderError('topics: nothing to record (empty list)')
        if len(set(self.topics)) != len(self.topics):
            raise RecorderError(f'topics: duplicates in {list(self.topics)}')
        if not self.flush_period_s > 0.0:
            raise RecorderError(f'flush_period_s: must be > 0, got {self.flush_period_s}')
        if self.queue_depth < 1:
            raise RecorderError(f'queue_depth: must be >= 1, got {self.queue_depth}')
        if not self.discovery_period_s > 0.0:
            raise RecorderError(f'discovery_period_s: must be > 0, got {self.discovery_period_s}')


# -- QoS between rclpy and rosbags --------------------------------------------------------
def _qos_time(duration) -> 'object':
    from rosbags.interfaces import QosTime
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def rosbags_qos(profile: QoSProfile):
    """rosbags ``Qos`` of an rclpy profile, as rosbag2 stores offered QoS in metadata."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability)
    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)),
               deadline=_qos_time(profile.deadline), lifespan=_qos_time(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def subscription_qos(offered: list[QoSProfile], depth: int) -> QoSProfile:
    """What to subscribe with so that every offered profile matches and nothing is lost:
    reliable unless a publisher is best effort; transient local if every publisher is
    (then latched messages published before we joined arrive too)."""
    reliable = all(p.reliability != ReliabilityPolicy.BEST_EFFORT for p in offered)
    latched = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                    for p in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


def message_class(ros_type: str):
    """The rclpy message class of ``pkg/msg/Name`` (ImportError / AttributeError if absent)."""
    pkg, kind, name = ros_type.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def clock_ns_from_cdr(raw: bytes) -> int:
    """rosgraph_msgs/Clock → integer ns, read straight from its CDR bytes (4-byte
    encapsulation header, then int32 sec, uint32 nanosec)."""
    fmt = '<iI' if raw[1] & 1 else '>iI'
    sec, nsec = struct.unpack_from(fmt, raw, 4)
    return sec * 1_000_000_000 + nsec


# -- the bag (no ROS in here: testable on its own) ----------------------------------------
class BagSink:
    """A rosbag2 bag being written: rosbags ``Writer`` plus periodic flushing.

    ``flush()`` makes everything written so far durable against a killed process: MCAP —
    the pending chunk is closed and the file flushed (rosbags' MCAP writer otherwise keeps
    up to 1 MiB in memory); sqlite3 — the open transaction is committed. This uses the
    storage objects of rosbags 0.11.9 (``writer.storage``), which is why it is pinned.
    """

    def __init__(self, path, storage: str = 'mcap', fsync: bool = False,
                 min_free_mb: float = 0.0, typestore=None):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.errors import WriterError
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.storage = storage
        self.fsync = fsync
        self.typestore = typestore if typestore is not None else get_typestore(Stores.ROS2_KILTED)
        if storage not in STORAGES:
            raise RecorderError(f'storage: must be one of {list(STORAGES)}, got {storage!r}')
        if self.path.exists():
            raise RecorderError(f'{self.path}: exists already; a bag is never overwritten '
                                '(choose a new output_dir)')
        parent = self.path.parent
        probe = parent
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if probe.exists():
            if not probe.is_dir():
                raise RecorderError(f'{self.path}: cannot be created, {probe} is not a directory')
            free_mb = shutil.disk_usage(probe).free / 2**20
            if free_mb < min_free_mb:
                raise RecorderError(f'{self.path}: only {free_mb:.1f} MB free on that file '
                                    f'system, need at least min_free_mb = {min_free_mb:g} MB')
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self.writer = Writer(self.path, version=ROSBAG2_VERSION, storage_plugin=plugin)
        try:
            self.writer.open()
        except (WriterError, OSError) as exc:
            raise RecorderError(f'{self.path}: cannot create the bag: {exc}') from exc
        self.connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.closed = False
        self._dirty = True
        try:
            self.flush()  # the header reaches the disk now, or we fail now
        except OSError as exc:
            self.abort()
            raise RecorderError(f'{self.path}: cannot write: {exc}') from exc

    def add_topic(self, topic: str, ros_type: str, offered_qos: list[QoSProfile]):
        """Register a topic (once) with its type, definition and offered QoS."""
        if ros_type not in self.typestore.fielddefs:
            self._register_type(ros_type)
        conn = self.writer.add_connection(
            topic, ros_type, typestore=self.typestore, serialization_format='cdr',
            offered_qos_profiles=[rosbags_qos(p) for p in offered_qos])
        self.connections[topic] = conn
        self.counts[topic] = 0
        self._dirty = True
        return conn

    def _register_type(self, ros_type: str) -> None:
        """A type outside the typestore: read its .msg from the package's share dir."""
        from rosbags.typesys import get_types_from_msg
        pkg, _, name = ros_type.split('/')
        try:
            from ament_index_python.packages import get_package_share_directory
            text = (Path(get_package_share_directory(pkg)) / 'msg' / f'{name}.msg').read_text()
        except Exception as exc:  # package not installed, or no share dir
            raise RecorderError(f'{ros_type}: message definition not found ({exc})') from exc
        self.typestore.register(get_types_from_msg(text, ros_type))

    def write(self, topic: str, t_ns: int, raw: bytes) -> None:
        self.writer.write(self.connections[topic], t_ns, raw)
        self.counts[topic] += 1
        self._dirty = True

    def flush(self) -> None:
        """Make what was written durable against a killed process (see class doc)."""
        if self.closed or not self._dirty:
            return
        st = self.writer.storage
        if self.storage == 'mcap':
            if st.chunk.bio.tell():
                st.close_chunk()
            st.bio.flush()
            if self.fsync:
                os.fsync(st.bio.fileno())
        else:
            st.conn.commit()
        self._dirty = False

    def close(self) -> None:
        """Index, footer and metadata.yaml: a complete bag."""
        if not self.closed:
            self.closed = True
            self.writer.close()

    def abort(self) -> None:
        if not self.closed:
            self.closed = True
            self.writer.abort()


# -- the node -----------------------------------------------------------------------------
def _desc(text: str, ptype, **kw) -> ParameterDescriptor:
    return ParameterDescriptor(description=text, type=ptype, read_only=True, **kw)


class RecorderNode(Node):
    """Records ``topics`` into a new bag at ``output_dir`` (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('recorder', **kwargs)
        self.config = self._read_config()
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
            known = GRAPH_TOPICS.get(name)
            if known is not None:
                ros_type, offered = known
                self._start(topic, ros_type, [offered],
                            subscription_qos([offered], self.config.queue_depth))
            else:
                self._pending[topic] = name
        if self._sim_time and clock_topic not in self._subs:
            # Only to stamp with the newest sim time; not recorded.
            self.create_subscription(
                message_class('rosgraph_msgs/msg/Clock'), clock_topic, self._on_clock_only,
                subscription_qos([graph_qos.CLOCK], self.config.queue_depth), raw=True)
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

    def _read_config(self) -> RecorderConfig:
        S, D, B, I = (ParameterType.PARAMETER_STRING_ARRAY, ParameterType.PARAMETER_DOUBLE,
                      ParameterType.PARAMETER_BOOL, ParameterType.PARAMETER_INTEGER)
        d = RecorderConfig.__dataclass_fields__
        self.declare_parameter('topics', list(DEFAULT_TOPICS), _desc(
            'topics to record; relative names resolve in the node namespace', S))
        self.declare_parameter('output_dir', '', _desc(
            'bag directory to create (must not exist)', ParameterType.PARAMETER_STRING))
        self.declare_parameter('storage', d['storage'].default, _desc(
            'storage plugin', ParameterType.PARAMETER_STRING,
            additional_constraints='one of: ' + ', '.join(STORAGES)))
        self.declare_parameter('flush_period_s', d['flush_period_s'].default, _desc(
            'flush to disk every (wall) [s]; the loss bound on SIGKILL', D))
        self.declare_parameter('fsync', d['fsync'].default, _desc(
            'fsync at every flush (survive power loss too)', B))
        self.declare_parameter('queue_depth', d['queue_depth'].default, _desc(
            'history depth of each recording subscription', I,
            integer_range=[IntegerRange(from_value=1, to_value=1_000_000, step=1)]))
        self.declare_parameter('discovery_period_s', d['discovery_period_s'].default, _desc(
            'look for publishers of not-yet-typed topics every (wall) [s]', D))
        self.declare_parameter('min_free_mb', d['min_free_mb'].default, _desc(
            'refuse to start with less free disk space [MB]', D))
        g = lambda n: self.get_parameter(n).value  # noqa: E731
        return RecorderConfig(
            topics=tuple(g('topics')), output_dir=g('output_dir'), storage=g('storage'),
            flush_period_s=float(g('flush_period_s')), fsync=bool(g('fsync')),
            queue_depth=int(g('queue_depth')),
            discovery_period_s=float(g('discovery_period_s')),
            min_free_mb=float(g('min_free_mb')))

    # -- subscriptions ------------------------------------------------------------------
    def _start(self, topic: str, ros_type: str, offered: list[QoSProfile],
               sub_qos: QoSProfile) -> None:
        self.sink.add_topic(topic, ros_type, offered)
        is_clock = ros_type == 'rosgraph_msgs/msg/Clock' and topic.endswith('/clock')
        handler = self._clock_handler(topic) if is_clock else self._record_handler(topic)
        def cb(raw: bytes) -> None:
            handler(raw)
            self._sweep(SWEEP_LIMIT)

        # No event handlers (not even rclpy's defaults): each one joins every wait set and
        # rclpy's executor costs ~10 µs per entity per wake-up (measured: 58 entities made
        # ~600 µs). Matches and unmatched publishers are polled by _watch_matches instead.
        sub = self.create_subscription(
            message_class(ros_type), topic, cb, sub_qos, raw=True,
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
                message_class(ros_type)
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
        except (RecorderError, ParameterException) as exc:
            print(f'[recorder] cannot record: {exc}', file=sys.stderr)
            exit_watchdog(2)
            raise SystemExit(2) from None
        state['node'] = node
        return node

    # The single-threaded executor: the events executor does not stop on SIGINT here.
    rc = run_node(factory, args, executor_kind='single')
    node = state.get('node')
    return 1 if rc == 0 and node is not None and node.failed else rc


if __name__ == '__main__':
    sys.exit(main())
