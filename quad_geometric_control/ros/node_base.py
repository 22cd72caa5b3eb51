"""What every node of the package shares: parameters from the core schema, the
lockstep de-duplication cache, the stale-input watchdog and a portable ``main()``.

Nodes stay thin: declare parameters, convert messages, call core, publish.
"""
from __future__ import annotations

import math
import sys
import time
from typing import Callable

import rclpy
import rclpy.logging
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import (FloatingPointRange, ParameterDescriptor, ParameterType,
                                SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from rclpy.node import Node
from rclpy.parameter import Parameter

from . import cdr
from . import conversions as cv
from . import qos
from ..core.params import (SCHEMA, ParameterError, Scenario, scenario_from_flat,
                           validate_value, validated_groups)

# Wall-clock period of the stale-input watchdog. Steady time on purpose: when the
# simulator stops, /clock stops too and a sim-time timer would never fire.
WATCHDOG_PERIOD_S = 0.5


def _descriptor(spec) -> ParameterDescriptor:
    desc = spec.description + (f' [{spec.unit}]' if spec.unit else '')
    d = ParameterDescriptor(description=desc, read_only=spec.read_only)
    if isinstance(spec.default, bool):
        d.type = ParameterType.PARAMETER_BOOL
    elif isinstance(spec.default, str):
        d.type = ParameterType.PARAMETER_STRING
        if spec.choices:
            d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    elif isinstance(spec.default, list):
        d.type = ParameterType.PARAMETER_DOUBLE_ARRAY
    else:
        d.type = ParameterType.PARAMETER_DOUBLE
        if spec.min is not None or spec.max is not None:
            lo = spec.min if spec.min is not None else -1e300
            hi = spec.max if spec.max is not None else 1e300
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
    return d


class QgcNode(Node):
    """Base class: declares the shared parameters and the node's own group from the
    core schema, validates them (on start and on every set), and builds the
    :class:`Scenario` the core stages are made from (``self.scenario``).

    ``reads_clock=False`` is for a stage whose only time is the stamp of its input (the
    event-driven controllers) or that owns time (the simulator): it never reads
    ``get_clock()``, so it does not follow ``/clock`` (``use_sim_time`` is forced false
    and its clock is the system clock). That saves one ``/clock`` callback per step in
    the node and one delivery per step in the simulator's publish (measured: ~0.13 ms
    of CPU per node per step, docs/performance.md "ROS graph speed")."""

    def __init__(self, node_name: str, group: str | None, reads_clock: bool = True,
                 **kwargs):
        if not reads_clock:
            overrides = [p for p in kwargs.get('parameter_overrides') or []
                         if p.name != 'use_sim_time']
            kwargs['parameter_overrides'] = overrides + [Parameter('use_sim_time', value=False)]
        super().__init__(node_name, **kwargs)
        self._groups = ['shared'] + ([group] if group else [])
        for g in self._groups:
            for spec in SCHEMA[g]:
                default = spec.default
                if isinstance(default, list) and not default:
                    self.declare_parameter(spec.name, Parameter.Type.DOUBLE_ARRAY,
                                           _descriptor(spec))
                else:
                    self.declare_parameter(spec.name, default, _descriptor(spec))
        self.scenario = self._build_scenario(self._current_values())
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._stale_logged = False

    # -- parameters -------------------------------------------------------------------
    def _current_values(self, overrides: dict | None = None) -> dict:
        vals: dict = {}
        for g in self._groups:
            vals[g] = {}
            for spec in SCHEMA[g]:
                try:
                    v = self.get_parameter(spec.name).value
                except ParameterUninitializedException:  # typed, no default ([] lists)
                    v = None
                vals[g][spec.name] = [] if v is None else (list(v) if isinstance(
                    v, (list, tuple)) or hasattr(v, 'tolist') else v)
        for name, v in (overrides or {}).items():
            for g in self._groups:
                if name in vals[g]:
                    vals[g][name] = v
        return vals

    def _build_scenario(self, vals: dict) -> Scenario:
        return scenario_from_flat(validated_groups(vals), name=self.get_name())

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate a parameter change against the schema, then rebuild the stage."""
        overrides = {}
        try:
            for p in params:
                if p.name == 'use_sim_time':
                    continue
                value = list(p.value) if isinstance(p.value, (list, tuple)) else p.value
                overrides[p.name] = validate_value(p.name, value)
            scenario = self._build_scenario(self._current_values(overrides))
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if overrides:
            self.scenario = scenario
            self.on_scenario_changed()
            self.get_logger().info(f'parameters changed: {sorted(overrides)}; stage rebuilt')
        return SetParametersResult(successful=True)

    def on_scenario_changed(self) -> None:
        """Rebuild core stages from ``self.scenario`` (override in nodes with state)."""

    # -- watchdog ---------------------------------------------------------------------
    def start_watchdog(self, timeout_s: float, last_input_wall: Callable[[], float | None],
                       what: str) -> None:
        """Warn (once per outage) when ``what`` has not arrived for ``timeout_s`` of wall
        time; the node then publishes nothing until it returns (it is event-driven).
        ``last_input_wall`` returns a :meth:`wall_now` reading."""
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)

        def check():
            last = last_input_wall()
            now = self.wall_now()
            if last is None:
                return
            if now - last > timeout_s:
                if not self._stale_logged:
                    self.get_logger().warning(
                        f'{what} stale: nothing for {now - last:.2f} s; holding, publishing no '
                        'commands until it returns')
                    self._stale_logged = True
            elif self._stale_logged:
                self.get_logger().info(f'{what} is back')
                self._stale_logged = False

        self.create_timer(WATCHDOG_PERIOD_S, check, clock=self._steady)

    def take(self, raw: bytes, decode, convert, topic: str):
        """A raw CDR input decoded (ros/cdr.py) and converted: (stamp ns, value), or None
        after a throttled error log naming ``topic`` when the message cannot be used
        (nothing is computed from it)."""
        try:
            msg = decode(raw)
            return cv.stamp_ns(msg.header.stamp), convert(msg)
        except cv.MessageError as exc:
            self.get_logger().error(f'{topic} ignored: {exc}', throttle_duration_sec=1.0)
            return None

    @staticmethod
    def wall_now() -> float:
        """Steady (monotonic) wall time, s: the clock of the watchdog timer, read without
        building an rclpy Clock and Time per message (0.04 µs instead of ~3 µs)."""
        return time.monotonic()


class LogThrottle:
    """At most one log line per ``period_s`` of wall time; the message is only built then.

    For per-message warning paths (e.g. rotor saturation at every step). rclpy's own
    ``throttle_duration_sec`` is applied after the logger has located its caller with
    ``inspect`` (reading the source file), ~0.3 ms per call here (measured) even when
    nothing is printed.
    """

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self._next = -math.inf

    def ready(self) -> bool:
        now = time.monotonic()
        if now < self._next:
            return False
        self._next = now + self.period_s
        return True


class StampedStage(QgcNode):
    """A stage with two inputs joined on the odometry stamp: odom plus one more.

    Subclasses call :meth:`setup_inputs` and implement :meth:`compute` (state, other,
    t_ns) -> message. Inputs that fail conversion are logged (throttled) and dropped; the
    output for t_k is published only when both inputs carry t_k, once computed and then
    re-published from the cache for a repeated stamp (see :class:`StampCache`). Nothing
    is published without fresh odometry, so stale inputs never produce commands.
    """

    def setup_inputs(self, other_type, other_topic: str, other_convert, out_type,
                     out_topic: str) -> None:
        """Both inputs arrive as CDR bytes and are decoded by :mod:`.cdr` into views that
        ``cv.state_from_odom`` and ``other_convert`` read like messages; ``compute``
        returns the output as bytes (see cdr.py for why)."""
        self._cache = StampCache()
        self._latest = {'odom': (None, None), 'other': (None, None)}
        self._last_wall: float | None = None
        self._other_topic = other_topic
        self._other_convert = other_convert
        self._other_decode = cdr.DECODERS[other_type]
        self.pub = self.create_publisher(out_type, out_topic, qos.STATE)
        self.create_subscription(Odometry, 'odom', self._on_odom, qos.STATE, raw=True)
        self.create_subscription(other_type, other_topic, self._on_other, qos.STATE, raw=True)
        self.start_watchdog(1.0, lambda: self._last_wall, 'odom')

    def compute(self, state, other, t_ns: int) -> bytes:
        raise NotImplementedError

    def _on_odom(self, raw: bytes) -> None:
        got = self.take(raw, cdr.odometry, cv.state_from_odom, 'odom')
        if got is not None:
            self._last_wall = self.wall_now()
            self._put('odom', *got)

    def _on_other(self, raw: bytes) -> None:
        got = self.take(raw, self._other_decode, self._other_convert, self._other_topic)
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


# How long one slice of the events executor's spin may block (s). A slice that ends
# without work costs one wake-up; the bound is what makes it block at all (see spin()).
SPIN_SLICE_S = 1.0


def make_executor(kind: str = 'events', context=None):
    """'events' (rclpy's EventsExecutor, the default: measured faster per hop and per
    node, docs/performance.md "ROS graph speed") or 'single' (SingleThreadedExecutor)."""
    if kind == 'events':
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:  # older rclpy
            pass
    elif kind != 'single':
        raise ValueError(f"executor must be 'events' or 'single', got {kind!r}")
    return SingleThreadedExecutor(context=context)


def spin(executor, context=None) -> None:
    """Spin until the context shuts down (SIGINT/SIGTERM through rclpy's handler, or
    ``rclpy.shutdown()``); ends with ExternalShutdownException like ``Executor.spin``.

    The events executor is spun in bounded slices, never with its own ``spin()``: that
    waits on a condition variable until ``steady_clock::time_point::max()``, and the
    PyPI wheels are built without ``pthread_cond_clockwait``, so libstdc++ converts the
    deadline to the system clock, overflows, and the wait returns at once: a busy loop
    (80–100 % of a core when idle, measured), in which SIGINT/SIGTERM never ended the
    spin either. With a finite deadline the wait blocks (0 % idle) and a signal ends
    the slice; rclpy has shut the context down by then, so the loop ends with
    ExternalShutdownException (measured: both signals, exit status 0).
    """
    if isinstance(executor, SingleThreadedExecutor):
        executor.spin()
        return
    context = context if context is not None else executor.context
    while context.ok():
        executor.spin_once(timeout_sec=SPIN_SLICE_S)
    raise ExternalShutdownException()


EXIT_WATCHDOG_S = 5.0


def exit_watchdog(status: int, seconds: float = EXIT_WATCHDOG_S) -> None:
    """Make sure a process that is failing at start exits with ``status``: if tearing down
    rclpy and DDS takes longer than ``seconds`` (seen once on a loaded 2-core machine: a
    recorder refusing an unwritable path printed its error and then sat in the teardown
    of its half-built participant for 30 s), leave with ``os._exit(status)``."""
    import os
    import threading
    t = threading.Timer(seconds, lambda: (sys.stderr.flush(), os._exit(status)))
    t.daemon = True
    t.start()


def run_node(factory: Callable[..., Node], args=None, executor_kind: str | None = None) -> int:
    """Portable main(): init, spin, clean shutdown on SIGINT/SIGTERM/external shutdown."""
    import os
    # rclpy's default signal handling (SignalHandlerOptions.ALL) turns SIGINT and SIGTERM
    # into a context shutdown, which ends spin() with ExternalShutdownException.
    rclpy.init(args=args)
    node = None
    kind = executor_kind or os.environ.get('QGC_EXECUTOR', 'events')
    try:
        node = factory()
        executor = make_executor(kind)
        executor.add_node(node)
        spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterError as exc:
        print(f'[{getattr(node, "get_name", lambda: "node")()}] parameter error: {exc}',
              file=sys.stderr)
        exit_watchdog(2)
        return 2
    finally:
        status = getattr(node, 'exit_status', 0)
        if node is not None:
            try:
                node.on_shutdown()
            except AttributeError:
                pass
            # Not the node's logger: the context is shut down by now, and that one would
            # also try to publish on /rosout.
            rclpy.logging.get_logger(f'{node.get_logger().name}.exit').info(cpu_report(kind))
            node.destroy_node()
        rclpy.try_shutdown()
    return status


def cpu_report(executor_kind: str) -> str:
    """The process's CPU time so far, one parseable line (read by ``qgc-bench``)."""
    import resource
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return f'cpu: user={ru.ru_utime:.3f} s system={ru.ru_stime:.3f} s executor={executor_kind}'
