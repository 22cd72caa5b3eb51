"""Recorder throughput: how many messages per second it records without loss, and its CPU.

``python -m quad_geometric_control.tools.recorder_bench [--rates 1000 2000] [--seconds 5]
[--storage mcap] [--json]``

For each rate R a separate publisher process publishes, at R Hz each, the graph's stream
topics as the lockstep chain does — odom (nav_msgs/Odometry), reference, attitude_target,
wrench_cmd, rotor_cmd and /clock, so 6 R messages/s — with the graph's QoS (reliable, keep
last 10), for ``--seconds``; a recorder process (default topics, wall clock) records them.
Reported per rate: messages published and recorded per topic, lost = published − recorded,
the publisher's achieved rate, and the recorder's CPU (user + system time of its process
over the publishing window, in % of one core, from /proc). Nothing here is a test: it
prints numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PUBLISHER = r'''
import sys, time
import numpy as np
import rclpy
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from quad_geometric_control.core.types import AttitudeTarget, FlatOutput, RigidBodyState
from quad_geometric_control.ros.wire import conversions as cv, topics as T

rate, seconds = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = rclpy.create_node('bench_publisher')
s = RigidBodyState(R=np.eye(3), b=np.array([1.0, 2.0, -3.0]), v=np.ones(3), Omega=np.ones(3))
ref = FlatOutput(t=0.0, b=np.ones(3), v=np.ones(3), a=np.ones(3), yaw=0.3)
tg = AttitudeTarget(R_d=np.eye(3), Omega_d=np.ones(3), dOmega_d=np.ones(3),
                    phi_c=np.array([0.0, 0.0, -40.0]), f=40.0, t=0.0)
msgs = {T.ODOM: cv.odom_from_state(s, 0), T.REFERENCE: cv.reference_msg(ref, 0),
        T.ATTITUDE_TARGET: cv.attitude_target_msg(tg, ref.b, 4.34, 0),
        T.WRENCH_CMD: cv.wrench_msg(40.0, np.ones(3), 0),
        T.ROTOR_CMD: cv.rotor_msg([500.0] * 4, 0), T.CLOCK: Clock()}
pubs = {t: T.publisher(node, t) for t in msgs}
deadline = time.monotonic() + 20.0
while any(p.get_subscription_count() < 1 for p in pubs.values()):
    rclpy.spin_once(node, timeout_sec=0.05)
    if time.monotonic() > deadline:
        print('no recorder matched', file=sys.stderr); sys.exit(1)
time.sleep(0.5)
n = 0
period = 1.0 / rate
t0 = time.monotonic()
print('start', flush=True)
while True:
    now = time.monotonic()
    if now - t0 >= seconds:
        break
    due = t0 + n * period
    if now < due:
        time.sleep(min(due - now, 0.0005))
        continue
    stamp = cv.time_msg(n * 1_000_000)
    for t, m in msgs.items():
        if t is T.CLOCK:
            m.clock = stamp
        else:
            m.header.stamp = stamp
        pubs[t].publish(m)
    n += 1
elapsed = time.monotonic() - t0
print('done', n, elapsed, flush=True)
time.sleep(1.0)  # keep the writers alive for reliable re-sends
node.destroy_node()
rclpy.try_shutdown()
'''


def _cpu_s(pid: int) -> float:
    f = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf('SC_CLK_TCK')


def run_rate(rate: float, seconds: float, storage: str, domain: int, tmp: Path) -> dict:
    from .bag_analysis import read_bag
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONUNBUFFERED='1')
    bag = tmp / f'bag_{int(rate)}_{storage}'
    rec_log = open(tmp / f'rec_{int(rate)}.log', 'wb')
    rec = subprocess.Popen([sys.executable, '-m', 'quad_geometric_control.ros.recorder_node',
                            '--ros-args', '-p', f'output_dir:={bag}', '-p', f'storage:={storage}'],
                           stdout=rec_log, stderr=subprocess.STDOUT, env=env)
    pub = None
    try:
        pub = subprocess.Popen([sys.executable, '-c', PUBLISHER, str(rate), str(seconds)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        line = pub.stdout.readline().strip()
        if line != 'start':
            raise RuntimeError(f'publisher did not start: {line} {pub.stderr.read()}')
        cpu0, w0 = _cpu_s(rec.pid), time.monotonic()
        done = pub.stdout.readline().split()
        cpu1, w1 = _cpu_s(rec.pid), time.monotonic()
        n, elapsed = int(done[1]), float(done[2])
        pub.wait(timeout=30)
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=60)
    finally:
        for p in (pub, rec):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    from ..ros.wire import topics as T
    counts = read_bag(bag).counts()
    topics = ['/' + t.name.lstrip('/') for t in T.CHAIN + (T.CLOCK,)]
    lost = {t: n - counts.get(t, 0) for t in topics}
    return {'rate_hz_per_topic': rate, 'storage': storage, 'seconds': round(elapsed, 3),
            'published_per_topic': n, 'achieved_rate_hz': round(n / elapsed, 1),
            'messages_per_s_total': round(6 * n / elapsed, 1),
            'recorded': {t: counts.get(t, 0) for t in topics}, 'lost': lost,
            'lossless': all(v == 0 for v in lost.values()),
            'recorder_cpu_percent_of_one_core': round(100.0 * (cpu1 - cpu0) / (w1 - w0), 1),
            'bag_mb': round(sum(f.stat().st_size for f in bag.iterdir()) / 2**20, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='recorder_bench', description=__doc__.splitlines()[0])
    ap.add_argument('--rates', type=float, nargs='+', default=[1000.0, 2000.0, 3000.0],
                    help='per-topic publishing rates to try, Hz')
    ap.add_argument('--seconds', type=float, default=5.0, help='publishing time per rate')
    ap.add_argument('--storage', default='mcap', choices=('mcap', 'sqlite3'))
    ap.add_argument('--domain', type=int, default=100 + os.getpid() % 100)
    ap.add_argument('--json', action='store_true', help='one JSON object on the last line')
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix='qgc_recbench_') as tmp:
        for r in args.rates:
            res = run_rate(r, args.seconds, args.storage, args.domain, Path(tmp))
            results.append(res)
            print(f'{args.storage}: {r:7.0f} Hz x 6 topics -> {res["messages_per_s_total"]:8.1f} '
                  f'msg/s published, lost {sum(res["lost"].values())} '
                  f'({"lossless" if res["lossless"] else "LOSS " + str(res["lost"])}), '
                  f'recorder CPU {res["recorder_cpu_percent_of_one_core"]:.1f} % of a core, '
                  f'bag {res["bag_mb"]} MB', flush=True)
    ok = [r['messages_per_s_total'] for r in results if r['lossless']]
    summary = {'storage': args.storage, 'max_lossless_messages_per_s': max(ok) if ok else None,
               'cpus': os.cpu_count(), 'runs': results}
    if args.json:
        print(json.dumps(summary))
    return 0


if __name__ == '__main__':
    sys.exit(main())
