"""The graph's topics, declared once: name, message type and the QoS their publisher offers.

Names are relative (a namespace such as ``/uav1`` isolates a vehicle), except ``/clock``.
The README's topic table describes what each carries; :mod:`.conversions` converts them.

    from .wire import topics as T
    pub = T.publisher(node, T.REFERENCE)
    T.subscription(node, T.ODOM, on_odom, raw=True)
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from functools import cached_property

from rclpy.qos import QoSProfile

from . import qos as Q


@dataclass(frozen=True, eq=False)   # each topic is one object: compared (and hashed) by identity
class Topic:
    """One topic of the graph: ``name``, ROS ``type_name`` (``pkg/msg/Name``) and the QoS
    profile the graph's publisher offers; ``sub_qos`` what our subscribers ask for (None:
    the same; see wire/qos.py)."""

    name: str
    type_name: str
    qos: QoSProfile
    sub_qos: QoSProfile | None = None

    @cached_property
    def msg_type(self):
        """The rclpy message class."""
        return message_class(self.type_name)

    @property
    def decode(self):
        """The CDR decoder of this topic's type (``wire/cdr.py``)."""
        from . import cdr
        return cdr.DECODERS[self.type_name]


def message_class(type_name: str):
    """The rclpy message class of ``pkg/msg/Name`` (ImportError / AttributeError if absent)."""
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


ODOM = Topic('odom', 'nav_msgs/msg/Odometry', Q.STATE, Q.STATE_INPUT)
REFERENCE = Topic('reference', 'trajectory_msgs/msg/MultiDOFJointTrajectory', Q.STATE,
                  Q.STATE_HOP)
ATTITUDE_TARGET = Topic('attitude_target', 'trajectory_msgs/msg/MultiDOFJointTrajectory',
                        Q.STATE, Q.STATE_INPUT)
WRENCH_CMD = Topic('wrench_cmd', 'geometry_msgs/msg/WrenchStamped', Q.STATE, Q.STATE_HOP)
ROTOR_CMD = Topic('rotor_cmd', 'sensor_msgs/msg/JointState', Q.STATE, Q.STATE_HOP)
WAYPOINTS = Topic('waypoints', 'nav_msgs/msg/Path', Q.LATCHED)
PLANNED_PATH = Topic('planned_path', 'nav_msgs/msg/Path', Q.LATCHED)
WAYPOINT_MARKERS = Topic('waypoint_markers', 'visualization_msgs/msg/MarkerArray', Q.LATCHED)
OFFBOARD_STATE = Topic('offboard_state', 'std_msgs/msg/String', Q.LATCHED)
CLOCK = Topic('/clock', 'rosgraph_msgs/msg/Clock', Q.CLOCK)
#: world_frame -> base_link with each odometry (ros/odom_tf.py); tf2_msgs is not among the
#: interface packages every install has, so it is not part of GRAPH (not recorded by
#: default; the recorder's ``topics`` can name it)
TF = Topic('/tf', 'tf2_msgs/msg/TFMessage', Q.TF)
#: the scenario file's text, written into a bag by the recorder itself (not a DDS topic)
SCENARIO = Topic('scenario', 'std_msgs/msg/String', Q.LATCHED)

#: the control chain, in the order a step flows through it
CHAIN = (ODOM, REFERENCE, ATTITUDE_TARGET, WRENCH_CMD, ROTOR_CMD)
#: every topic of the graph (what the recorder records by default)
GRAPH = CHAIN + (WAYPOINTS, PLANNED_PATH, WAYPOINT_MARKERS, OFFBOARD_STATE, CLOCK)
BY_NAME = {t.name: t for t in GRAPH}


def publisher(node, topic: Topic, name: str | None = None):
    """``node.create_publisher`` with the topic's type, name and QoS (through the node's
    ``bus`` in composed mode: ``ros/local_bus.py``). ``name``: another name for it (a
    fleet vehicle's ``/uav1/odom``); not through a bus."""
    bus = getattr(node, 'bus', None)
    if bus is not None and name is None:
        return bus.publisher(node, topic, topic.qos)
    return node.create_publisher(topic.msg_type, name or topic.name, topic.qos)


def subscription(node, topic: Topic, callback, qos: QoSProfile | None = None,
                 name: str | None = None, **kwargs):
    """``node.create_subscription`` with the topic's type, name and QoS (a raw one through
    the node's ``bus`` in composed mode); ``name`` as in :func:`publisher`."""
    qos = qos if qos is not None else (topic.sub_qos or topic.qos)
    bus = getattr(node, 'bus', None)
    if bus is not None and kwargs.get('raw') and name is None:
        return bus.subscription(node, topic, callback, qos)
    return node.create_subscription(topic.msg_type, name or topic.name, callback, qos,
                                    **kwargs)
