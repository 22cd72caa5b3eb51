"""TF for RViz: ``world_frame → base_link`` on ``/tf`` with each odometry.

The simulator and the MAVLink bridge, which publish ``odom``, each own one
:class:`OdomTf`: one tf2_msgs/TFMessage per odometry, holding the one
geometry_msgs/TransformStamped of ``conversions.transform_from_odom`` (the odometry's
stamp, frames and pose). tf2_msgs is part of every ROS 2 install but is not among the
interface packages this package needs (it has no wheel on PyPI): it is imported here and
nowhere else; where it is missing, or ``publish_tf`` is false, the node logs one info
line saying TF is off and why, and publishes no TF.
"""
from __future__ import annotations

from .wire import conversions as cv
from .wire import topics as T


class OdomTf:
    """The /tf broadcast of ``node``'s odometry (``enabled``: the ``publish_tf`` parameter).

    :meth:`publish` takes an odometry message or a ``wire/cdr`` view of one;
    :attr:`active` says whether anything is sent."""

    def __init__(self, node, enabled: bool):
        self._pub = None
        if not enabled:
            node.get_logger().info('TF off: publish_tf is false')
            return
        try:
            self._msg_type = T.TF.msg_type
        except ImportError as exc:
            node.get_logger().info(f'TF off: tf2_msgs is not importable ({exc}); install '
                                   'ros-$ROS_DISTRO-tf2-msgs (a ROS install has it) for '
                                   f'{T.TF.name}')
            return
        self._pub = T.publisher(node, T.TF)

    @property
    def active(self) -> bool:
        return self._pub is not None

    def publish(self, odom, prefix: str = '') -> None:
        """``world_frame → base_link`` of this odometry on /tf (nothing when off);
        ``prefix``: a fleet vehicle's namespace, the child is then ``uav1/base_link``
        (``conversions.transform_from_odom``)."""
        if self._pub is not None:
            self._pub.publish(self._msg_type(
                transforms=[cv.transform_from_odom(odom, prefix)]))
