"""The chain's messages straight from and to their CDR bytes (the per-step fast path).

rclpy turns a received message into Python objects field by field (~40 µs for an
Odometry with its two covariance arrays, ~45 µs for our ``reference``), and building and
serialising one costs another 15–35 µs; on the 2-core machine every node of the lockstep
chain pays that on every step, for messages whose layout we know. So the stages take
their inputs as raw bytes (``create_subscription(..., raw=True)``) and publish bytes
(``Publisher.publish(bytes)``), and this module reads and writes the CDR:

* the decoders return light views with the message's attribute names
  (``view.header.stamp.sec``, ``view.pose.pose.orientation.w``, ``view.points[0]…``), so
  the checks and frame conversions of :mod:`.conversions` run on them unchanged; fields
  the chain does not read (the covariances) are skipped;
* the encoders write what :mod:`.conversions`' builders put into a message, from the
  same core types, through the builders' own field arithmetic (they fill a view, and the
  view is packed).

The wire format is the one rmw_fastrtps uses: a 4-byte encapsulation header (CDR little
endian, 0x0001) then XCDR1 — each primitive aligned to its size counted from the end of
the header, strings as uint32 length (with the NUL) + bytes + NUL, sequences as uint32
count + elements (no alignment when empty). Anything else (big endian, a truncated or
malformed buffer) raises :class:`~.conversions.MessageError`. ``test_cdr.py`` checks
every decoder against rclpy's ``serialize_message`` and every encoder against rclpy's
``deserialize_message``, with random field values.
"""
from __future__ import annotations

import struct
from types import SimpleNamespace as _NS

from . import conversions as _cv
from .conversions import MessageError

CDR_LE = b'\x00\x01'
_HEADER = b'\x00\x01\x00\x00'
_OFF = 4  # alignment is counted from the end of the encapsulation header

_u32 = struct.Struct('<I')
_stamp = struct.Struct('<iI')
_d3 = struct.Struct('<3d')
_d6 = struct.Struct('<6d')
_d7 = struct.Struct('<7d')
_d13 = struct.Struct('<13d')  # Odometry: pose (7) + twist (6) with the covariance between
_COV_BYTES = 36 * 8


# -- reading ----------------------------------------------------------------------------
class _Reader:
    __slots__ = ('b', 'o')

    def __init__(self, raw: bytes, what: str):
        if len(raw) < 4 or raw[:2] != CDR_LE:
            raise MessageError(f'{what}: not little-endian CDR (encapsulation '
                               f'{bytes(raw[:4]).hex()})')
        self.b = raw
        self.o = _OFF

    def align(self, n: int) -> None:
        r = (self.o - _OFF) % n
        if r:
            self.o += n - r

    def unpack(self, st: struct.Struct, align: int):
        self.align(align)
        o = self.o
        self.o = o + st.size
        return st.unpack_from(self.b, o)

    def u32(self) -> int:
        return self.unpack(_u32, 4)[0]

    def string(self) -> str:
        n = self.u32()
        o = self.o
        if n == 0 or o + n > len(self.b):
            raise struct.error('string out of range')
        self.o = o + n
        return bytes(self.b[o:o + n - 1]).decode('utf-8')

    def header(self):
        sec, nanosec = self.unpack(_stamp, 4)
        return _NS(stamp=_NS(sec=sec, nanosec=nanosec), frame_id=self.string())

    def strings(self) -> list:
        return [self.string() for _ in range(self.count(5))]

    def count(self, item_size: int) -> int:
        n = self.u32()
        if n * item_size > len(self.b) - self.o:
            raise struct.error('sequence longer than the buffer')
        return n


def _decoder(what: str):
    """Wrap a body reader: truncated or garbled bytes become one MessageError.

    The decoder remembers its last (bytes, view): the same bytes *object* again — one
    message handed to several nodes of a composed process (``ros/local_bus.py``), or the
    bytes this module just packed from that view — gives the view back without decoding
    (bytes that are merely equal are decoded as usual)."""
    def wrap(fn):
        memo = [None, None]

        def decode(raw: bytes):
            if raw is memo[0]:
                return memo[1]
            r = _Reader(raw, what)
            try:
                view = fn(r)
            except (struct.error, UnicodeDecodeError, IndexError) as exc:
                raise MessageError(f'{what}: malformed CDR ({exc})') from None
            memo[0], memo[1] = raw, view
            return view
        decode.__name__ = fn.__name__
        decode.__doc__ = fn.__doc__
        decode.memo = memo
        return decode
    return wrap


def _packed(decoder, raw: bytes, view) -> bytes:
    """``raw`` was packed from ``view`` (this module's own view): what ``decoder`` gives
    for that very bytes object (see :func:`_decoder`)."""
    decoder.memo[0], decoder.memo[1] = raw, view
    return raw


def _vec(x, y, z):
    return _NS(x=x, y=y, z=z)


def _twist(v):
    return _NS(linear=_vec(v[0], v[1], v[2]), angular=_vec(v[3], v[4], v[5]))


@_decoder('odom')
def odometry(r: _Reader):
    """nav_msgs/Odometry view: header, child_frame_id, pose.pose, twist.twist."""
    header = r.header()
    child = r.string()
    r.align(8)
    o = r.o
    p = _d7.unpack_from(r.b, o)
    t = _d6.unpack_from(r.b, o + 56 + _COV_BYTES)
    r.o = o + 56 + _COV_BYTES + 48 + _COV_BYTES
    if r.o > len(r.b):
        raise struct.error('odometry truncated')
    pose = _NS(position=_vec(p[0], p[1], p[2]),
               orientation=_NS(x=p[3], y=p[4], z=p[5], w=p[6]))
    return _NS(header=header, child_frame_id=child, pose=_NS(pose=pose),
               twist=_NS(twist=_twist(t)))


@_decoder('trajectory')
def multi_dof_joint_trajectory(r: _Reader):
    """trajectory_msgs/MultiDOFJointTrajectory view: header, joint_names, points with
    transforms, velocities, accelerations, time_from_start."""
    header = r.header()
    names = r.strings()
    points = []
    for _ in range(r.count(12)):
        tfs = []
        for _ in range(r.count(56)):
            v = r.unpack(_d7, 8)
            tfs.append(_NS(translation=_vec(v[0], v[1], v[2]),
                           rotation=_NS(x=v[3], y=v[4], z=v[5], w=v[6])))
        vels = [_twist(r.unpack(_d6, 8)) for _ in range(r.count(48))]
        accs = [_twist(r.unpack(_d6, 8)) for _ in range(r.count(48))]
        sec, nanosec = r.unpack(_stamp, 4)
        points.append(_NS(transforms=tfs, velocities=vels, accelerations=accs,
                          time_from_start=_NS(sec=sec, nanosec=nanosec)))
    return _NS(header=header, joint_names=names, points=points)


@_decoder('wrench_cmd')
def wrench_stamped(r: _Reader):
    """geometry_msgs/WrenchStamped view: header, wrench.force, wrench.torque."""
    header = r.header()
    w = r.unpack(_d6, 8)
    return _NS(header=header, wrench=_NS(force=_vec(w[0], w[1], w[2]),
                                         torque=_vec(w[3], w[4], w[5])))


def _doubles(r: _Reader) -> list:
    n = r.count(8)
    if n == 0:
        return []
    r.align(8)
    o = r.o
    r.o = o + 8 * n
    return list(struct.unpack_from(f'<{n}d', r.b, o))


@_decoder('rotor_cmd')
def joint_state(r: _Reader):
    """sensor_msgs/JointState view: header, name, position, velocity, effort."""
    header = r.header()
    names = r.strings()
    return _NS(header=header, name=names, position=_doubles(r), velocity=_doubles(r),
               effort=_doubles(r))


@_decoder('waypoints')
def path(r: _Reader):
    """nav_msgs/Path view: header, poses (each header, pose.position, pose.orientation).

    Guidance decodes a Path here on its planning worker rather than through rclpy's
    message classes: rclpy builds the Python objects in C with the interpreter locked
    (~0.65 s for 10,000 poses, measured), which would stall the thread answering
    odometry; this loop lets the interpreter switch threads."""
    header = r.header()
    poses = []
    for _ in range(r.count(72)):
        h = r.header()
        v = r.unpack(_d7, 8)
        poses.append(_NS(header=h, pose=_NS(position=_vec(v[0], v[1], v[2]),
                                            orientation=_NS(x=v[3], y=v[4], z=v[5], w=v[6]))))
    return _NS(header=header, poses=poses)


@_decoder('waypoints')
def path_pose_count(r: _Reader) -> int:
    """The number of poses of a nav_msgs/Path, read without decoding them."""
    r.header()
    return r.u32()


def clock_ns_from_cdr(raw: bytes) -> int:
    """rosgraph_msgs/Clock → integer ns, read straight from its CDR bytes (4-byte
    encapsulation header, then int32 sec, uint32 nanosec)."""
    fmt = '<iI' if raw[1] & 1 else '>iI'
    sec, nsec = struct.unpack_from(fmt, raw, 4)
    return sec * 1_000_000_000 + nsec


#: ROS type name → decoder of its CDR into a view
DECODERS = {'nav_msgs/msg/Odometry': odometry,
            'trajectory_msgs/msg/MultiDOFJointTrajectory': multi_dof_joint_trajectory,
            'geometry_msgs/msg/WrenchStamped': wrench_stamped,
            'sensor_msgs/msg/JointState': joint_state,
            'nav_msgs/msg/Path': path}


# -- writing ----------------------------------------------------------------------------
class _Writer:
    __slots__ = ('parts', 'n')

    def __init__(self):
        self.parts = [_HEADER]
        self.n = 0           # bytes after the encapsulation header

    def align(self, k: int) -> None:
        r = self.n % k
        if r:
            self.parts.append(b'\x00' * (k - r))
            self.n += k - r

    def put(self, data: bytes, align: int = 1) -> None:
        if align > 1:
            self.align(align)
        self.parts.append(data)
        self.n += len(data)

    def string(self, s: str) -> None:
        data = s.encode('utf-8') + b'\x00'
        self.put(_u32.pack(len(data)), 4)
        self.put(data)

    def header(self, h) -> None:
        self.put(_stamp.pack(h.stamp.sec, h.stamp.nanosec), 4)
        self.string(h.frame_id)

    def strings(self, items) -> None:
        self.u32(len(items))
        for s in items:
            self.string(s)

    def u32(self, n: int) -> None:
        self.put(_u32.pack(n), 4)

    def doubles(self, values) -> None:
        self.u32(len(values))
        if values:
            self.put(struct.pack(f'<{len(values)}d', *values), 8)

    def bytes(self) -> bytes:
        return b''.join(self.parts)


_ZERO_COV = bytes(_COV_BYTES)


def pack_odometry(m) -> bytes:
    """CDR of an Odometry (view or message); the covariances are written as zeros."""
    w = _Writer()
    w.header(m.header)
    w.string(m.child_frame_id)
    p, q = m.pose.pose.position, m.pose.pose.orientation
    t = m.twist.twist
    w.put(_d7.pack(p.x, p.y, p.z, q.x, q.y, q.z, q.w), 8)
    w.put(_ZERO_COV)
    w.put(_d6.pack(t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y,
                   t.angular.z))
    w.put(_ZERO_COV)
    return w.bytes()


def _pack_twist(w: _Writer, tw) -> None:
    w.put(_d6.pack(tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y,
                   tw.angular.z), 8)


def pack_multi_dof_joint_trajectory(m) -> bytes:
    w = _Writer()
    w.header(m.header)
    w.strings(m.joint_names)
    w.u32(len(m.points))
    for pt in m.points:
        w.u32(len(pt.transforms))
        for tf in pt.transforms:
            a, q = tf.translation, tf.rotation
            w.put(_d7.pack(a.x, a.y, a.z, q.x, q.y, q.z, q.w), 8)
        for seq in (pt.velocities, pt.accelerations):
            w.u32(len(seq))
            for tw in seq:
                _pack_twist(w, tw)
        d = pt.time_from_start
        w.put(_stamp.pack(d.sec, d.nanosec), 4)
    return w.bytes()


def pack_wrench_stamped(m) -> bytes:
    w = _Writer()
    w.header(m.header)
    f, t = m.wrench.force, m.wrench.torque
    w.put(_d6.pack(f.x, f.y, f.z, t.x, t.y, t.z), 8)
    return w.bytes()


def pack_joint_state(m) -> bytes:
    w = _Writer()
    w.header(m.header)
    w.strings(m.name)
    w.doubles(list(m.position))
    w.doubles(list(m.velocity))
    w.doubles(list(m.effort))
    return w.bytes()


# -- views the builders of conversions.py fill (same names and defaults as the messages) --
def _header0():
    return _NS(stamp=_NS(sec=0, nanosec=0), frame_id='')


def _quat0():
    return _NS(x=0.0, y=0.0, z=0.0, w=1.0)


def _twist0():
    return _NS(linear=_vec(0.0, 0.0, 0.0), angular=_vec(0.0, 0.0, 0.0))


VIEWS = _NS(
    Odometry=lambda: _NS(header=_header0(), child_frame_id='',
                         pose=_NS(pose=_NS(position=_vec(0.0, 0.0, 0.0), orientation=_quat0())),
                         twist=_NS(twist=_twist0())),
    MultiDOFJointTrajectory=lambda: _NS(header=_header0(), joint_names=[], points=[]),
    MultiDOFJointTrajectoryPoint=lambda: _NS(transforms=[], velocities=[], accelerations=[],
                                             time_from_start=_NS(sec=0, nanosec=0)),
    Transform=lambda: _NS(translation=_vec(0.0, 0.0, 0.0), rotation=_quat0()),
    Twist=_twist0,
    WrenchStamped=lambda: _NS(header=_header0(),
                              wrench=_NS(force=_vec(0.0, 0.0, 0.0), torque=_vec(0.0, 0.0, 0.0))),
    JointState=lambda: _NS(header=_header0(), name=[], position=[], velocity=[], effort=[]),
)


# -- the chain's messages as bytes, from core types (conversions' builders on views) -------
def odom(state, t_ns: int, frame_id: str = _cv.WORLD_FRAME) -> bytes:
    """``odom`` of a core state: :func:`conversions.odom_from_state` as CDR."""
    view = _cv.odom_from_state(state, t_ns, frame_id, types=VIEWS)
    return _packed(odometry, pack_odometry(view), view)


def reference(ref, t_ns: int, frame_id: str = _cv.WORLD_FRAME) -> bytes:
    """``reference`` of a sample: :func:`conversions.reference_msg` as CDR."""
    view = _cv.reference_msg(ref, t_ns, frame_id, types=VIEWS)
    return _packed(multi_dof_joint_trajectory, pack_multi_dof_joint_trajectory(view), view)


def attitude_target(target, b_d_ned, mass: float, t_ns: int,
                    frame_id: str = _cv.WORLD_FRAME) -> bytes:
    """``attitude_target``: :func:`conversions.attitude_target_msg` as CDR."""
    view = _cv.attitude_target_msg(target, b_d_ned, mass, t_ns, frame_id, types=VIEWS)
    return _packed(multi_dof_joint_trajectory, pack_multi_dof_joint_trajectory(view), view)


def wrench(f: float, tau_frd, t_ns: int) -> bytes:
    """``wrench_cmd``: :func:`conversions.wrench_msg` as CDR."""
    view = _cv.wrench_msg(f, tau_frd, t_ns, types=VIEWS)
    return _packed(wrench_stamped, pack_wrench_stamped(view), view)


def rotors(omega, t_ns: int, thrust=None) -> bytes:
    """``rotor_cmd``: :func:`conversions.rotor_msg` as CDR."""
    view = _cv.rotor_msg(omega, t_ns, thrust, types=VIEWS)
    return _packed(joint_state, pack_joint_state(view), view)
