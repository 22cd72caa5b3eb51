"""Composed mode's in-process delivery: what a node publishes reaches the other nodes of
its process by a function call, and the rest of the graph over DDS as always.

rclpy has no intra-process path (rclcpp's ``use_intra_process_comms``): between two
nodes of one process a message still goes through the middleware and the executor,
~0.2 ms per hop here (docs/performance.md). In a composed process (``ros/control_chain.py``)
the stages share one :class:`LocalBus`:

* a publisher on the bus publishes on DDS (the recorder, RViz and any other process see
  every message) and then calls each local subscriber of that topic with the same CDR
  bytes, in the order they subscribed — so one odometry message runs the whole chain,
  guidance to mixer, in one call stack;
* a topic with a local publisher gets no DDS subscription in the process (its own
  messages would otherwise arrive twice); a topic without one (``odom`` from the
  simulator or the bridge) gets one DDS subscription for the whole process, whose
  messages the bus hands to every local subscriber.

So in composed mode a publisher *outside* the process on one of the chain's internal
topics (``reference``, ``attitude_target``, ``wrench_cmd``) is not heard by the composed
stages: to feed a stage from elsewhere, run it as its own process.
"""
from __future__ import annotations

from rclpy.serialization import serialize_message


class BusPublisher:
    """A publisher whose messages also go to the bus's local subscribers of its topic."""

    def __init__(self, publisher, local: list):
        self._pub = publisher
        self._local = local

    def publish(self, msg) -> None:
        self._pub.publish(msg)
        if self._local:
            raw = msg if isinstance(msg, (bytes, bytearray, memoryview)) else \
                serialize_message(msg)
            for callback in self._local:
                callback(raw)

    def __getattr__(self, name):        # get_subscription_count, topic_name, ...
        return getattr(self._pub, name)


class LocalBus:
    """The local subscribers and publishers of one composed process, by resolved topic."""

    def __init__(self):
        self._local: dict[str, list] = {}      # topic → raw callbacks of local subscribers
        self._published: set[str] = set()      # topics with a local publisher
        self._dds: dict[str, tuple] = {}       # topic → (node, its DDS subscription)

    def publisher(self, node, topic, qos):
        name = node.resolve_topic_name(topic.name)
        self._published.add(name)
        if name in self._dds:                  # subscribed before we published: local now
            owner, sub = self._dds.pop(name)
            owner.destroy_subscription(sub)
        pub = node.create_publisher(topic.msg_type, topic.name, qos)
        return BusPublisher(pub, self._local.setdefault(name, []))

    def subscription(self, node, topic, callback, qos):
        """``callback(raw bytes)`` for every message of ``topic``, local or from DDS."""
        name = node.resolve_topic_name(topic.name)
        local = self._local.setdefault(name, [])
        local.append(callback)
        if name not in self._published and name not in self._dds:
            def deliver(raw, local=local):
                for cb in local:
                    cb(raw)
            self._dds[name] = (node, node.create_subscription(topic.msg_type, topic.name,
                                                              deliver, qos, raw=True))
