"""One ``/clock`` per domain: the simulator's check for a second clock publisher.

Every node with ``use_sim_time`` follows whatever arrives on ``/clock``; two simulators on
one domain would interleave two clocks for all of them. :class:`ClockAuthority` looks at
the topic's publishers every :data:`CHECK_PERIOD_S`. A second publisher seen while the
run is still at t_0 is refused: an error that names the publishers, then ``on_refuse()``
(the simulator exits with status 4). One that appears during a run is logged as an error
once, and the run goes on.
"""
from __future__ import annotations

from typing import Callable

from .wire import topics as T

CHECK_PERIOD_S = 1.0   # wall time between two looks for another /clock publisher
#: looks (one per CHECK_PERIOD_S) that a refusal at t_0 waits for discovery to name every
#: /clock publisher: a writer is discovered before its node's name (rmw's placeholder
#: until then, seen on Jazzy), and the error should say whose clock it is
NAME_WAIT_CHECKS = 5
#: the node name rmw reports for a writer whose participant's node info has not arrived
_UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'


class ClockAuthority:
    """``node``'s watch over ``/clock``, on a timer of ``clock``. ``started()`` tells
    whether the run has left t_0, ``done()`` whether it is over (no more looks);
    ``on_refuse()`` is called once if a second clock is seen before the start. ``holding``
    is true while a second clock was seen at t_0 whose publisher discovery has not named
    yet: the run must not start meanwhile."""

    def __init__(self, node, clock, started: Callable[[], bool], done: Callable[[], bool],
                 on_refuse: Callable[[], None]):
        self._node = node
        self._started = started
        self._done = done
        self._on_refuse = on_refuse
        self._unnamed_looks = 0
        self._conflict_logged = False
        node.create_timer(CHECK_PERIOD_S, self.check, clock=clock)

    @property
    def holding(self) -> bool:
        return self._unnamed_looks > 0

    def check(self) -> None:
        node = self._node
        if self._done() or node.count_publishers(T.CLOCK.name) <= 1:
            self._unnamed_looks = 0        # a writer that went away holds nothing back
            return
        infos = node.get_publishers_info_by_topic(T.CLOCK.name)
        unnamed = sum(i.node_name == _UNKNOWN_NODE for i in infos)
        at_start = not self._started()
        if at_start and unnamed and self._unnamed_looks < NAME_WAIT_CHECKS:
            self._unnamed_looks += 1       # the run does not start meanwhile (holding)
            return
        who = ', '.join(sorted(f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in infos
                               if i.node_name != _UNKNOWN_NODE)
                        + ['a node discovery has not named'] * unnamed)
        what = (f'{T.CLOCK.name} has {len(infos)} publishers on this domain ({who}): one clock '
                'authority per domain')
        if at_start:
            node.get_logger().error(
                f'{what}; refusing to start a second clock (every node with use_sim_time would '
                'follow two interleaved clocks). Fly several vehicles with one simulator '
                '(fleet.namespaces; qgc-bringup --vehicles N) or give each its own '
                'ROS_DOMAIN_ID')
            self._on_refuse()
        elif not self._conflict_logged:
            self._conflict_logged = True
            node.get_logger().error(f'{what}: another clock appeared during the run; this '
                                    'run goes on with its own')
