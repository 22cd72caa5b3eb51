"""The lockstep join of the chain's stages: inputs matched on the odometry stamp, a
cache for repeated stamps, and the wall-clock watchdog of an input.

The stages are event-driven on the odometry stamp: the output for t_k is computed once,
when every input carries t_k, and re-published from :class:`StampCache` for a repeated
stamp (the simulator re-publishes the odometry of the step it waits for).
"""
from __future__ import annotations

from typing import Callable

from rclpy.clock import Clock, ClockType

from .params import QgcNode
from .runtime import wall_now
from .wire import conversions as cv
from .wire import topics as T

# Wall-clock period of the stale-input watchdog. Steady time on purpose: when the
# simulator stops, /clock stops too and a sim-time timer would never fire.
WATCHDOG_PERIOD_S = 0.5


def take(node, raw: bytes, decode, convert, topic: str):
    """A raw CDR input decoded (``wire/cdr.py``) and converted: (stamp ns, value), or
    None after a throttled error log naming ``topic`` (nothing is computed from it)."""
    try:
        msg = decode(raw)
        return cv.stamp_ns(msg.header.stamp), convert(msg)
    except cv.MessageError as exc:
        node.get_logger().error(f'{topic} ignored: {exc}', throttle_duration_sec=1.0)
        return None


class StampCache:
    """Lockstep de-duplication: the output for the last input stamp.

    The simulator re-publishes odom for the current step until the rotor command for it
    arrives (a subscriber may not have matched yet at start-up). A stateful stage must
    not advance twice on the same stamp, so a repeated stamp re-publishes the cached
    output instead of recomputing.
    """

    def __init__(self):
        self.stamp_ns: int | None = None
        self.msg = None

    def hit(self, stamp_ns: int):
        return self.msg if stamp_ns == self.stamp_ns else None

    def store(self, stamp_ns: int, msg) -> None:
        self.stamp_ns, self.msg = stamp_ns, msg


def start_watchdog(node, timeout_s: float, last_input_wall: Callable[[], float | None],
                   what: str) -> None:
    """Warn (once per outage) when ``what`` has not arrived for ``timeout_s`` of wall time;
    the node then publishes nothing until it returns (it is event-driven).
    ``last_input_wall`` returns a :func:`~.runtime.wall_now` reading (None: not yet)."""
    state = {'logged': False}

    def check():
        last = last_input_wall()
        if last is None:
            return
        gap = wall_now() - last
        if gap > timeout_s:
            if not state['logged']:
                node.get_logger().warning(
                    f'{what} stale: nothing for {gap:.2f} s; holding, publishing no '
                    'commands until it returns')
                state['logged'] = True
        elif state['logged']:
            node.get_logger().info(f'{what} is back')
            state['logged'] = False

    node.create_timer(WATCHDOG_PERIOD_S, check, clock=Clock(clock_type=ClockType.STEADY_TIME))


class StampedStage(QgcNode):
    """A stage with two inputs joined on the odometry stamp: odom plus one more.

    Subclasses call :meth:`setup_inputs` and implement :meth:`compute` (state, other,
    t_ns) -> output bytes. Inputs that fail conversion are logged (throttled) and
    dropped; the output for t_k is published only when both inputs carry t_k, once
    computed and then re-published from the cache for a repeated stamp. Nothing is
    published without fresh odometry, so stale inputs never produce commands.
    """

    def setup_inputs(self, other: T.Topic, other_convert, out: T.Topic) -> None:
        """Both inputs arrive as CDR bytes, decoded into views that
        ``cv.state_from_odom`` and ``other_convert`` read like messages; ``compute``
        returns the output as bytes (see wire/cdr.py for why)."""
        self._cache = StampCache()
        self._latest = {'odom': (None, None), 'other': (None, None)}
        self._last_wall: float | None = None
        self._other = other
        self._other_convert = other_convert
        self._decode_odom, self._decode_other = T.ODOM.decode, other.decode
        self.pub = T.publisher(self, out)
        T.subscription(self, T.ODOM, self._on_odom, raw=True)
        T.subscription(self, other, self._on_other, raw=True)
        start_watchdog(self, 1.0, lambda: self._last_wall, T.ODOM.name)

    def compute(self, state, other, t_ns: int) -> bytes:
        raise NotImplementedError

    def _on_odom(self, raw: bytes) -> None:
        got = take(self, raw, self._decode_odom, cv.state_from_odom, T.ODOM.name)
        if got is not None:
            self._last_wall = wall_now()
            self._put('odom', *got)

    def _on_other(self, raw: bytes) -> None:
        got = take(self, raw, self._decode_other, self._other_convert, self._other.name)
        if got is not None:
            self._put('other', *got)

    def _put(self, which: str, t_ns: int, value) -> None:
        self._latest[which] = (t_ns, value)
        (t_odom, state), (t_other, other) = self._latest['odom'], self._latest['other']
        if t_odom != t_ns or t_other != t_ns:
            return
        out = self._cache.hit(t_ns)
        if out is None:
            out = self.compute(state, other, t_ns)
            self._cache.store(t_ns, out)
        self.pub.publish(out)
