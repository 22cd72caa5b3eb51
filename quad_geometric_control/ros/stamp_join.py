"""The lockstep join of the chain's stages: inputs matched on the odometry stamp, a
cache for repeated stamps, the input watchdogs and the safe hold of a stage.

The stages are event-driven on the odometry stamp: the output for t_k is computed once,
when every input carries t_k, and re-published from :class:`StampCache` for a repeated
stamp (the simulator re-publishes the odometry of the step it waits for). Every input is
watched (:class:`InputWatch`): a silence is logged, and a stage whose second input falls
behind the plant's time holds a safe state (:meth:`StampedStage.hold`).
"""
from __future__ import annotations

import functools

from rclpy.clock import Clock, ClockType

from .params import QgcNode
from .runtime import wall_now
from .wire import conversions as cv
from .wire import topics as T

# Wall-clock period of the input watchdogs. Steady time on purpose: when the simulator
# stops, /clock stops too and a sim-time timer would never fire.
WATCHDOG_PERIOD_S = 0.1
ODOM_TIMEOUT_S = 1.0   # odometry silent this long (wall): the stage says so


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


class InputWatch:
    """The watchdog of one input of a node. The node's timer (:func:`start_watchdog`)
    logs a wall-clock silence longer than ``timeout_s`` once per outage — with
    ``while_fresh``, only while that other input still arrives (a stage's second input is
    missing only while odometry comes: when everything stops, the run is over or the
    plant is gone, and the odometry watch says so). A stage that then holds a safe state
    logs that too (:meth:`holding`, with the plant-time age). One line when it is back."""

    def __init__(self, node, what: str, timeout_s: float, consequence: str,
                 while_fresh: 'InputWatch | None' = None):
        self.node, self.what, self.timeout_s = node, what, timeout_s
        self.consequence, self.while_fresh = consequence, while_fresh
        self.last: float | None = None      # wall time of the last arrival
        self.missing = self.held = False
        self.outages = 0

    def seen(self, now: float) -> None:
        self.last = now
        if self.missing or self.held:
            self.missing = self.held = False
            self.node.get_logger().info(f'{self.what} is back')

    def stop(self) -> None:
        """Nothing more is expected (the run is over): no more warnings."""
        self.last = None

    def check(self, now: float) -> None:
        if self.last is None or self.missing:
            return
        up = self.while_fresh
        if up is not None and (up.last is None or now - up.last > self.timeout_s):
            return
        if now - self.last > self.timeout_s:
            self.missing = True
            self.outages += 1
            if up is None:
                self.node.get_logger().warning(
                    f'{self.what} stale: nothing for {now - self.last:.2f} s (wall time); '
                    f'{self.consequence}')
            else:
                self.node.get_logger().warning(
                    f'{self.what} missing: nothing for {now - self.last:.2f} s (wall time) '
                    f'while {up.what} arrives')

    def holding(self, age_s: float) -> None:
        """The stage holds its safe state: the input is ``age_s`` behind the plant."""
        if not self.held:
            self.held = True
            self.outages += not self.missing
            self.node.get_logger().warning(
                f'{self.what} missing: {age_s:.2f} s behind {self.while_fresh.what} '
                f'(plant time); {self.consequence}')


def start_watchdog(node, watches) -> None:
    """Check ``watches`` every :data:`WATCHDOG_PERIOD_S` of steady wall time."""
    def check():
        now = wall_now()
        for w in watches:
            w.check(now)

    node.create_timer(WATCHDOG_PERIOD_S, check, clock=Clock(clock_type=ClockType.STEADY_TIME))


class StampedStage(QgcNode):
    """A stage with two inputs joined on the odometry stamp: odom plus one more.

    Subclasses call :meth:`setup_inputs` and implement :meth:`compute` (state, other,
    t_ns) -> output bytes and :meth:`hold` (the safe output when the second input is
    missing). Inputs that fail conversion are logged (throttled) and dropped; the output
    for t_k is published only when both inputs carry t_k, once computed and then
    re-published from the cache for a repeated stamp. Nothing is published without fresh
    odometry. When odometry t_k comes and the newest second input is older than
    ``HOLD_AFTER`` × ``input_timeout_s`` by its stamp (the plant's time has moved on
    without it: never in lockstep, where time waits for the chain), the stage logs it and
    publishes :meth:`hold` for t_k instead of waiting. A stage further down the chain
    waits longer, so that the hold of the stage above it comes first and is followed.
    """

    HOLD_AFTER = 1

    def setup_inputs(self, other: T.Topic, other_convert, out: T.Topic,
                     consequence: str) -> None:
        """Both inputs arrive as CDR bytes, decoded into views that
        ``cv.state_from_odom`` and ``other_convert`` read like messages; ``compute``
        returns the output as bytes (see wire/cdr.py for why). ``consequence`` says, in
        the log, what the stage does while ``other`` is missing. Odometry must carry
        the node's ``world_frame``."""
        self._cache = StampCache()
        self._odom_convert = functools.partial(cv.state_from_odom, frame_id=self.world_frame)
        self._latest = {'odom': (None, None), 'other': (None, None)}
        self._other = other
        self._other_convert = other_convert
        self._decode_odom, self._decode_other = T.ODOM.decode, other.decode
        timeout = self.scenario.flat['shared']['input_timeout_s']
        self._hold_after_ns = int(round(self.HOLD_AFTER * timeout * 1e9))
        self.watch_odom = InputWatch(self, T.ODOM.name, ODOM_TIMEOUT_S,
                                     'holding, publishing no commands until it returns')
        self.watch_other = InputWatch(self, other.name, timeout, consequence,
                                      while_fresh=self.watch_odom)
        self.pub = T.publisher(self, out)
        T.subscription(self, T.ODOM, self._on_odom, raw=True)
        T.subscription(self, other, self._on_other, raw=True)
        start_watchdog(self, (self.watch_odom, self.watch_other))

    def compute(self, state, other, t_ns: int) -> bytes:
        raise NotImplementedError

    def hold(self, state, last_other, t_ns: int) -> bytes:
        """The output for t_k while the second input is missing (``last_other``: the
        newest one received)."""
        raise NotImplementedError

    def _on_odom(self, raw: bytes) -> None:
        got = take(self, raw, self._decode_odom, self._odom_convert, T.ODOM.name)
        if got is not None:
            self.watch_odom.seen(wall_now())
            self._put('odom', *got)

    def _on_other(self, raw: bytes) -> None:
        got = take(self, raw, self._decode_other, self._other_convert, self._other.name)
        if got is not None:
            self.watch_other.seen(wall_now())
            self._put('other', *got)

    def _put(self, which: str, t_ns: int, value) -> None:
        self._latest[which] = (t_ns, value)
        (t_odom, state), (t_other, other) = self._latest['odom'], self._latest['other']
        if t_odom != t_ns:
            return
        if t_other != t_ns:
            if which == 'odom' and t_other is not None and \
                    t_ns - t_other > self._hold_after_ns:
                self._publish(t_ns, lambda: self.hold(state, other, t_ns))
                self.watch_other.holding((t_ns - t_other) * 1e-9)
            return
        self._publish(t_ns, lambda: self.compute(state, other, t_ns))

    def _publish(self, t_ns: int, make) -> None:
        out = self._cache.hit(t_ns)
        if out is None:
            out = make()
            self._cache.store(t_ns, out)
        self.pub.publish(out)
