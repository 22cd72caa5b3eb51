"""The simulator's start gate: lockstep does not leave t_0 before the graph is complete.

A recorder or a stage that discovers a publisher late would otherwise miss the first
steps (discovery between two processes took up to ~3 s on a loaded 2-core machine).
"""
from __future__ import annotations

from .runtime import wall_now
from .wire import topics as T


def parse_gate(spec: str) -> dict[str, int]:
    """``"odom:4,reference:2"`` → {'odom': 4, 'reference': 2} (ValueError naming the item)."""
    gate = {}
    for item in filter(None, (x.strip() for x in spec.split(','))):
        topic, _, count = item.partition(':')
        if not count.isdigit():
            raise ValueError(f'start_gate: expected topic:count, got {item!r}')
        gate[topic] = int(count)
    return gate


class StartGate:
    """Open once every gated topic has its subscribers, then ``settle_s`` of wall time more.

    ``odom`` is the simulator's own: the readers its writer matched are counted (the
    graph's count can come first, and a reader not yet matched misses steps)."""

    def __init__(self, node, odom_publisher, spec: str, settle_s: float,
                 namespace: str | None = None):
        self.node, self.odom_publisher = node, odom_publisher
        #: where the gate's relative names resolve (a fleet vehicle's; default the node's)
        self.namespace = namespace
        self.gate = parse_gate(spec)
        self.settle_s = settle_s
        self.opened_wall = None if (self.gate or settle_s > 0) else 0.0

    def is_open(self) -> bool:
        now = wall_now()
        if self.opened_wall is None:
            ns = (self.namespace if self.namespace is not None
                  else self.node.get_namespace()).rstrip('/')
            for topic, count in self.gate.items():
                name = topic if topic.startswith('/') else f'{ns}/{topic}'
                n = (self.odom_publisher.get_subscription_count() if topic == T.ODOM.name
                     else self.node.count_subscribers(name))
                if n < count:
                    return False
            self.opened_wall = now
            where = f' ({ns})' if self.namespace else ''
            self.node.get_logger().info(f'start gate open{where}: {self.gate}')
        return now - self.opened_wall >= self.settle_s
