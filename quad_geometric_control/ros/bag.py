"""A rosbag2 bag being written, with ``rosbags`` (pinned 0.11.9 in requirements.txt): the
library under the recorder node and ``qgc-analyze --recover`` (no node in here).

Bag contents: message bytes as received (raw CDR, no re-serialisation); message
definitions and RIHS01 hashes from the rosbags typestore of ROS 2 Kilted (identical to
Jazzy's for the graph's types) so ``ros2 bag info/play``, Foxglove and PlotJuggler open
it; offered QoS per topic in metadata (rosbag2 format version 9).
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

STORAGES = ('mcap', 'sqlite3')
ROSBAG2_VERSION = 9   # rosbag2 metadata version of Jazzy/Kilted


class RecorderError(RuntimeError):
    """The bag cannot be created or written; the message names the path and the reason."""


# -- QoS between rclpy and rosbags --------------------------------------------------------
def _qos_time(duration) -> 'object':
    from rosbags.interfaces import QosTime
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def rosbags_qos(profile):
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

    def add_topic(self, topic: str, ros_type: str, offered_qos: list):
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
