"""``python -m quad_geometric_control.tools.latency_bench``: one rclpy hop between two
processes, per executor (a benchmark script, not a test).

A ping process publishes a geometry_msgs/WrenchStamped on ``ping``; an echo process (its
own Python, its own DDS participant, the executor of ros/runtime.py) republishes it on ``pong``.
Half the round trip is one hop: publish, DDS delivery, executor wake-up, take, callback.
The executors are interleaved round by round so that they share the machine's load.
Prints the median and 99th percentile of one hop per executor; ``--json`` adds one JSON
object on the last line.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ECHO = r'''
import sys
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from quad_geometric_control.ros.wire import qos
from quad_geometric_control.ros.runtime import run_node


class Echo(Node):
    def __init__(self):
        super().__init__('latency_echo')
        pub = self.create_publisher(WrenchStamped, 'pong', qos.STATE)
        self.create_subscription(WrenchStamped, 'ping', pub.publish, qos.STATE)


run_node(Echo, executor_kind=sys.argv[1])
'''


def measure(kind: str, n: int, domain_id: int) -> list:
    """Round trips (s) of ``n`` pings against an echo process spinning ``kind``."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from rclpy.context import Context

    from ..ros.wire import qos
    from ..ros.runtime import make_executor
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    echo = subprocess.Popen([sys.executable, '-c', ECHO, kind], env=env)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    try:
        node = rclpy.create_node('latency_ping', context=ctx)
        ex = make_executor(kind, context=ctx)
        ex.add_node(node)
        got = []
        node.create_subscription(WrenchStamped, 'pong', got.append, qos.STATE)
        pub = node.create_publisher(WrenchStamped, 'ping', qos.STATE)
        deadline = time.monotonic() + 30.0
        while (pub.get_subscription_count() < 1 or node.count_publishers('pong') < 1) and \
                time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        rtts = []
        msg = WrenchStamped()
        for i in range(n + 20):  # the first 20 warm up
            got.clear()
            t0 = time.perf_counter()
            pub.publish(msg)
            while not got and time.perf_counter() - t0 < 1.0:
                ex.spin_once(timeout_sec=0.1)
            if got and i >= 20:
                rtts.append(time.perf_counter() - t0)
            time.sleep(0.002)
        return rtts
    finally:
        echo.terminate()
        echo.wait(timeout=10)
        rclpy.try_shutdown(context=ctx)


def main(argv=None) -> int:
    import numpy as np
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=300, help='pings per round')
    ap.add_argument('--rounds', type=int, default=3)
    ap.add_argument('--executors', default='events,single')
    ap.add_argument('--domain-id', type=int, default=87)
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args(argv)
    kinds = args.executors.split(',')
    hops = {k: [] for k in kinds}
    for _ in range(args.rounds):
        for k in kinds:
            hops[k] += [r / 2.0 * 1e3 for r in measure(k, args.n, args.domain_id)]
    out = {}
    for k, h in hops.items():
        a = np.array(h)
        out[k] = {'hop_median_ms': float(np.median(a)) if a.size else None,
                  'hop_p99_ms': float(np.percentile(a, 99)) if a.size else None,
                  'samples': int(a.size)}
        print(f'{k:8s} one hop: median {out[k]["hop_median_ms"]:.3f} ms, '
              f'p99 {out[k]["hop_p99_ms"]:.3f} ms ({a.size} samples)')
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
