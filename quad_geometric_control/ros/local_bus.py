"""Composed mode's in-process delivery: what a node publishes reaches the other nodes of
its process by a function call, and the rest of the graph over DDS as always.

rclpy has no intra-process path (rclcpp's ``use_intra_process_comms``): between two
nodes of one process a message still goes through the middleware and the executor,
~0.2 ms per hop here (docs/performance.md). In a composed process (``ros/control_chain.py``)
the stages share one :class:`LocalBus`:

* a publisher on the bus publishes on DDS (the recorder, RViz and any other process see
  every message; a volatile topic while one listens, :class:`BusPublisher`) and then calls each local subscriber of that topic with the same CDR
  bytes object, in the order they subscribed — so one odometry message runs the whole
  chain, guidance to mixer, in one call stack, and each message is decoded once
  (``wire/cdr.py`` remembers the view of the bytes it packed or decoded last);
* a topic with a local publisher gets no DDS subscription in the process (its own
  messages would otherwise arrive twice); a topic without one (``odom`` from the
  simulator or the bridge) gets one DDS subscription for the whole process, whose
  messages the bus hands to every local subscriber.

So in composed mode a publisher *outside* the process on one of the chain's internal
topics (``reference``, ``attitude_target``, ``wrench_cmd``) is not heard by the composed
stages: to feed a stage from elsewhere, run it as its own process.
"""
from __future__ import annotations

from rclpy.event_handler import PublisherEventCallbacks
from rclpy.qos import DurabilityPolicy
from rclpy.serialization import serialize_message


class BusPublisher:
    """A publisher whose messages also go to the bus's local subscribers of its topic.

    On a volatile topic a message goes out on DDS only while a subscription outside the
    process is matched (as rclcpp's intra-process publisher does; one that matches later
    would not get earlier messages anyway): the count follows the publisher's matched
    events, as asking rclpy per message costs more than publishing to no one (measured).
    Latched (transient local) topics always go out, for late joiners."""

    def __init__(self, node, topic, qos, local: list):
        self._local = local
        self._always = qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        self.remote = 0          # matched subscriptions outside the process
        self._pub = node.create_publisher(
            topic.msg_type, topic.name, qos,
            event_callbacks=PublisherEventCallbacks(matched=self._on_matched))

    def _on_matched(self, info) -> None:
        self.remote = info.current_count

    def publish(self, msg) -> None:
        if self.remote or self._always:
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
        return BusPublisher(node, topic, qos, self._local.setdefault(name, []))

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
