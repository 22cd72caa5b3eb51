"""``qgc-waypoints``: publish a nav_msgs/Path on ``waypoints`` (what ``ros2 topic pub``
would do, made convenient).

Points are ENU (REP-103), as on the topic, in frame ``map`` (``--frame-id odom`` for a
graph whose ``world_frame`` is ``odom``; guidance rejects a Path in another frame):

    qgc-waypoints --point 1 0 1.5 --point 1 1 2 --point 0 1 1.5
    qgc-waypoints --file config/waypoints_square.yaml --namespace /uav1
    qgc-waypoints --point 1 0 1.5 --yaw-deg 90 --times 4          # arrival 4 s from now

``--times`` are seconds from now (sim time of the graph); without them guidance allocates
times from its speed and acceleration limits. The publisher is latched (transient
local), so a guidance node that starts later still receives the plan; the command
waits until a subscriber is matched (or ``--wait`` seconds) and keeps the message
available for ``--linger`` seconds.

YAML file: ``{points_enu: [[x, y, z], ...], yaws_deg: [...], times_from_now_s: [...]}``.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import yaml

from ..core.frames import WORLD_FRAMES


def parse_plan(args):
    points, yaws, times = [], None, None
    if args.file:
        doc = yaml.safe_load(open(args.file)) or {}
        points = [list(map(float, p)) for p in doc.get('points_enu', [])]
        if 'yaws_deg' in doc:
            yaws = [float(y) for y in doc['yaws_deg']]
        if 'times_from_now_s' in doc:
            times = [float(t) for t in doc['times_from_now_s']]
    points += [list(map(float, p)) for p in (args.point or [])]
    if args.yaw_deg:
        yaws = [float(y) for y in args.yaw_deg]
    if args.times:
        times = [float(t) for t in args.times]
    if not points:
        raise SystemExit('qgc-waypoints: no points (use --point X Y Z or --file)')
    for name, seq in (('--yaw-deg', yaws), ('--times', times)):
        if seq is not None and len(seq) != len(points):
            raise SystemExit(f'qgc-waypoints: {name} needs one value per point '
                             f'({len(points)}), got {len(seq)}')
    return points, yaws, times


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='qgc-waypoints', description=__doc__.splitlines()[0])
    ap.add_argument('--point', nargs=3, action='append', metavar=('X', 'Y', 'Z'),
                    help='a waypoint in the world frame (ENU), m; repeat')
    ap.add_argument('--file', help='YAML file with points_enu (and yaws_deg, times_from_now_s)')
    ap.add_argument('--yaw-deg', nargs='+', type=float, help='heading per point, ENU, deg')
    ap.add_argument('--times', nargs='+', type=float, help='arrival times from now, s')
    ap.add_argument('--namespace', default='', help='vehicle namespace, e.g. /uav1')
    ap.add_argument('--frame-id', default=WORLD_FRAMES[0], choices=WORLD_FRAMES,
                    help="the Path's frame: the graph's world_frame (default %(default)s)")
    ap.add_argument('--wait', type=float, default=10.0, help='wait this long for guidance [s]')
    ap.add_argument('--linger', type=float, default=1.0, help='stay up after publishing [s]')
    import rclpy
    from rclpy.utilities import remove_ros_args
    args = ap.parse_args(remove_ros_args(sys.argv if argv is None else ['x'] + argv)[1:])
    points, yaws, times = parse_plan(args)

    from ..core import frames
    from ..ros.wire import conversions as cv
    from ..ros.wire import topics as T
    rclpy.init()
    node = rclpy.create_node('waypoint_sender', namespace=args.namespace or None)
    try:
        pub = T.publisher(node, T.WAYPOINTS)
        deadline = time.monotonic() + args.wait
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        if pub.get_subscription_count() == 0:
            node.get_logger().warning('no subscriber on waypoints yet; the Path stays latched')
        now_ns = node.get_clock().now().nanoseconds
        t_ns = None if times is None else [now_ns + int(t * 1e9) for t in times]
        yaws_ned = None if yaws is None else [
            frames.yaw_ned_from_yaw_enu(math.radians(y)) for y in yaws]
        pts_ned = [frames.ned_from_enu(p) for p in points]
        pub.publish(cv.path_msg(pts_ned, t_ns_list=t_ns, yaws_ned=yaws_ned, stamp_ns_=now_ns,
                                frame_id=args.frame_id))
        node.get_logger().info(f'published {len(points)} waypoints on '
                               f'{pub.topic_name}')
        end = time.monotonic() + args.linger
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
