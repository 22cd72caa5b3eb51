"""Running nodes: the executor, a portable ``main()`` for one node or several composed in
one process, the exit watchdog, the CPU report, and wall-clock helpers.

* :func:`run_node` / :func:`run_nodes` — init, spin, clean shutdown on SIGINT/SIGTERM or
  an external shutdown; a parameter error at start is exit status 2 with one line naming
  the node. :func:`run_nodes` puts several nodes in one process on one executor
  (composed mode: ``ros/control_chain.py``); they still talk over their topics.
* :func:`make_executor` / :func:`spin` — rclpy's EventsExecutor (default) spun in bounded
  slices (see :func:`spin` for why), or the SingleThreadedExecutor.
"""
from __future__ import annotations

import math
import os
import sys
import threading
import time
from typing import Callable, Sequence

import rclpy
import rclpy.logging
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from ..core.params import ParameterError

# How long one slice of the events executor's spin may block (s). A slice that ends
# without work costs one wake-up; the bound is what makes it block at all (see spin()).
SPIN_SLICE_S = 1.0
EXIT_WATCHDOG_S = 5.0
EXIT_PARAMETER_ERROR = 2


def wall_now() -> float:
    """Steady (monotonic) wall time, s: the clock of the watchdog timers, read without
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


def make_executor(kind: str = 'events', context=None):
    """'events' (rclpy's EventsExecutor, the default: measured faster per hop and per
    node, docs/performance.md) or 'single' (SingleThreadedExecutor)."""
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


def exit_watchdog(status: int, seconds: float = EXIT_WATCHDOG_S) -> None:
    """Make sure a process that is failing at start exits with ``status``: if tearing down
    rclpy and DDS takes longer than ``seconds`` (seen once on a loaded 2-core machine: a
    recorder refusing an unwritable path printed its error and then sat in the teardown
    of its half-built participant for 30 s), leave with ``os._exit(status)``."""
    t = threading.Timer(seconds, lambda: (sys.stderr.flush(), os._exit(status)))
    t.daemon = True
    t.start()


def run_node(factory: Callable, args=None, executor_kind: str | None = None) -> int:
    """Portable main() of one node: see :func:`run_nodes`."""
    return run_nodes([factory], args, executor_kind)


def run_nodes(factories: Sequence[Callable], args=None, executor_kind: str | None = None) -> int:
    """Make the nodes (in order), spin them on one executor until SIGINT/SIGTERM or an
    external shutdown, then shut each down (``on_shutdown()`` if it has one) and log the
    process's CPU time. Returns the exit status: 2 for a parameter error at start (one
    line on stderr naming the node), else the largest ``exit_status`` of the nodes."""
    # rclpy's default signal handling (SignalHandlerOptions.ALL) turns SIGINT and SIGTERM
    # into a context shutdown, which ends spin() with ExternalShutdownException.
    rclpy.init(args=args)
    nodes = []
    kind = executor_kind or os.environ.get('QGC_EXECUTOR', 'events')
    status = 0
    try:
        for factory in factories:
            nodes.append(factory())
        executor = make_executor(kind)
        for node in nodes:
            executor.add_node(node)
        spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterError, ParameterException) as exc:
        node = getattr(exc, 'node', None)    # ros/params.NodeParameterError
        print(f'[{node}] parameter error: {exc.reason}' if node else f'parameter error: {exc}',
              file=sys.stderr)
        exit_watchdog(EXIT_PARAMETER_ERROR)
        status = EXIT_PARAMETER_ERROR
    except Exception:
        if rclpy.ok():
            raise
        # SIGINT or SIGTERM while the nodes were being made: rclpy shut the context down
        # and the next call on it failed ("rcl node's context is invalid"). A stop, as one
        # during spin(), not a crash.
    finally:
        status = max([status] + [getattr(n, 'exit_status', 0) for n in nodes])
        for node in nodes:
            if hasattr(node, 'on_shutdown'):
                node.on_shutdown()
        for node in nodes:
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
