"""``qgc-px4-compare``: the same reference flown on a PX4 vehicle through our bridge and
through PX4's own position controller, side by side.

For each ``--modes`` entry (default ``attitude body_rates position``) it runs
``qgc-bringup SCENARIO --plant mavlink --external-vehicle --bridge-mode MODE`` against
the vehicle on ``--mavlink-port`` (a PX4 SITL you started; see docs/mavlink.md), waits
until guidance is on its hover plan, holds ``--hover-s`` seconds, publishes the waypoints
(default the README's 1.5 m square, 1 m up) and lets the run end (the bridge hands the
vehicle to HOLD). ``attitude`` and ``body_rates`` are our position law (eqs. 17–25) with
PX4 closing the attitude or rate loop; ``position`` sends guidance's reference b_d, v_d,
a_d and heading as SET_POSITION_TARGET_LOCAL_NED, so PX4's mc_pos_control flies it. The
tracking error is measured the same way for all (``qgc-analyze`` on each run's bag, over
the waypoint plan's interval: ‖b − b_d‖ against PX4's estimate, RMS, max, and the lag
that best aligns the flown path with the reference).

Writes ``OUT/<mode>/`` (each bring-up's bag, logs, metrics), ``OUT/compare.json`` and
``OUT/compare.png`` (the paths over the plan and the error against time), and prints
one table. The runs follow each other on the same vehicle, each from the ground: the
bridge ends a run with LAND (``end_action: land`` in a copy of the scenario, written to
``OUT/scenario.yaml``) and the next run starts once PX4 reports the vehicle disarmed.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: the README's square (NED, m): 1.5 m sides at 1 m height, back to the start
SQUARE_NED = ((1.5, 0.0, -1.0), (1.5, 1.5, -1.0), (0.0, 1.5, -1.0), (0.0, 0.0, -1.0))
MODES = ('attitude', 'body_rates', 'position')
_PLAN_RE = re.compile(r'new plan #\d+: (\d+) waypoints, t = ([0-9.]+) \.\. ([0-9.]+) s')


class CompareError(RuntimeError):
    """A run of the comparison failed; the message says which and why."""


def _read(path: Path) -> str:
    try:
        return path.read_text(errors='replace')
    except OSError:
        return ''


def _waypoint_plans(guidance_log: str, n: int) -> list:
    """guidance's 'new plan' lines (matches of _PLAN_RE) for a plan of ``n`` waypoints."""
    return [m for m in _PLAN_RE.finditer(guidance_log) if int(m.group(1)) == n]


def _publish_waypoints(domain: int, namespace: str, points_ned, planned, wait_s: float = 10.0
                       ) -> None:
    """Publish a latched Path on ``waypoints`` (as qgc-waypoints does) and keep it up
    until ``planned()`` says guidance has it (up to ``wait_s`` more). A writer that has
    matched the reader may still be unknown to the reader (discovery is two-sided): the
    latched sample reaches it only while the writer lives."""
    import rclpy
    from rclpy.context import Context

    from ..ros.wire import conversions as cv
    from ..ros.wire import qos

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        node = rclpy.create_node('qgc_px4_compare', namespace=namespace or None, context=ctx)
        pub = node.create_publisher(cv.Path, 'waypoints', qos.LATCHED)
        end = time.monotonic() + wait_s
        while pub.get_subscription_count() == 0 and time.monotonic() < end:
            time.sleep(0.05)
        if pub.get_subscription_count() == 0:
            raise CompareError(f'no guidance subscribed to waypoints within {wait_s:g} s')
        pub.publish(cv.path_msg(np.asarray(points_ned, dtype=float)))
        end = time.monotonic() + wait_s
        while not planned() and time.monotonic() < end:
            time.sleep(0.1)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def landing_scenario(src: Path, dst: Path) -> Path:
    """A copy of the scenario whose bridge ends a run with LAND."""
    import yaml

    doc = yaml.safe_load(src.read_text()) or {}
    key = next((k for k in doc if str(k).rsplit('/', 1)[-1] == 'mavlink_bridge'),
               '/**/mavlink_bridge')
    doc.setdefault(key, {}).setdefault('ros__parameters', {})['end_action'] = 'land'
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(yaml.safe_dump(doc, sort_keys=False))
    return dst


def wait_disarmed(port: int, timeout_s: float) -> None:
    """Listen on the offboard port (the bridge has exited) until the autopilot's
    HEARTBEAT says disarmed: the vehicle has landed."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f'udpin:127.0.0.1:{port}', source_system=254)
    try:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            hb = conn.recv_match(type='HEARTBEAT', blocking=True, timeout=1.0)
            if hb is None or hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_INVALID:
                continue
            if not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
                return
        raise CompareError(f'the vehicle did not land and disarm within {timeout_s:g} s')
    finally:
        conn.close()


def fly(mode: str, out: Path, args, domain: int, log=print) -> dict:
    """One bring-up in ``mode``; returns its analysis over the waypoint plan."""
    from .bag_analysis import analyze_bag

    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup', args.scenario,
           '--out', str(out), '--plant', 'mavlink', '--external-vehicle',
           '--mavlink-port', str(args.mavlink_port), '--bridge-mode', mode,
           '--duration', str(args.duration), '--domain-id', str(domain),
           '--timeout', str(args.duration + 120.0)] + (['--compose'] if args.compose else [])
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE=os.environ.get(
        'ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST'), PYTHONUNBUFFERED='1')
    logs = out / 'logs'     # composed: guidance and the bridge log into one file
    glog, blog = ((logs / 'control_chain.log',) * 2 if args.compose
                  else (logs / 'guidance.log', logs / 'mavlink_bridge.log'))
    log(f'[{mode}] qgc-bringup ... --bridge-mode {mode} (logs in {out / "logs"})')
    with open(out / 'bringup.log', 'w') as bl:
        proc = subprocess.Popen(cmd, stdout=bl, stderr=subprocess.STDOUT, env=env)
        try:
            end = time.monotonic() + args.start_timeout
            while 'takeoff: plan: on the plan' not in _read(glog):
                if proc.poll() is not None or time.monotonic() > end:
                    raise CompareError(f'[{mode}] never on the hover plan; bridge log ends:\n'
                                       + _read(blog)[-2000:])
                time.sleep(0.2)
            log(f'[{mode}] hovering; waypoints in {args.hover_s:g} s')
            time.sleep(args.hover_s)
            _publish_waypoints(domain, '', args.points,
                               lambda: _waypoint_plans(_read(glog), len(args.points)))
            rc = proc.wait(timeout=args.duration + 120.0)
        finally:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=30)
    plans = _waypoint_plans(_read(glog), len(args.points))
    if not plans:
        raise CompareError(f'[{mode}] guidance never planned the waypoints; its log ends:\n'
                           + _read(glog)[-2000:])
    t0, t1 = float(plans[-1].group(2)), float(plans[-1].group(3))
    metrics = analyze_bag(out / 'bag', out / 'analysis', scenario=args.scenario,
                          window=(t0, t1), plots=False)
    metrics.update({'mode': mode, 'bringup_status': rc, 'plan_s': [t0, t1]})
    return metrics


def _figure(runs: dict, out: Path) -> Path:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    first = True
    for i, (mode, d) in enumerate(runs.items()):
        log = np.load(d / 'analysis' / 'results.npz')
        if first:
            ax.plot(log['b_d'][:, 1], log['b_d'][:, 0], 'k--', lw=1, label='reference')
            first = False
        ax.plot(log['b'][:, 1], log['b'][:, 0], f'C{i}', lw=1.2, label=mode)
        ax2.plot(log['t'] - log['t'][0], np.linalg.norm(log['pos_err'], axis=1), f'C{i}',
                 label=mode)
    ax.set_xlabel('east [m]')
    ax.set_ylabel('north [m]')
    ax.set_aspect('equal')
    ax.set_title('flown path (PX4 estimate) over the waypoint plan')
    ax.legend()
    ax2.set_xlabel('t from the plan start [s]')
    ax2.set_ylabel('‖b − b_d‖ [m]')
    ax2.set_title('tracking error')
    ax2.legend()
    for a in (ax, ax2):
        a.grid(True, alpha=0.3)
    path = out / 'compare.png'
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def table(results: dict) -> str:
    ref = results.get('position')
    rows = ['| mode | RMS [m] | max [m] | lag [s] | RMS / PX4 own | '
            'telemetry→setpoint median / p99 [ms] |', '|---|---|---|---|---|---|']
    for mode, m in results.items():
        ratio = (f"{m['rms_position_error_m'] / ref['rms_position_error_m']:.2f}"
                 if ref and mode != 'position' else '—')
        lat = (f"{m['bridge_latency_median_ms']:.1f} / {m['bridge_latency_p99_ms']:.1f}"
               if 'bridge_latency_median_ms' in m else '—')
        rows.append(f"| {mode}{' (PX4 own)' if mode == 'position' else ''} | "
                    f"{m['rms_position_error_m']:.3f} | {m['max_position_error_m']:.3f} | "
                    f"{m['tracking_lag_s']:.3f} | {ratio} | {lat} |")
    return '\n'.join(rows)


def main(argv=None) -> int:
    from ..configs import resolve_scenario

    ap = argparse.ArgumentParser(prog='qgc-px4-compare', description=__doc__.splitlines()[0])
    ap.add_argument('--out', required=True, help='output directory')
    ap.add_argument('--scenario', default='px4_waypoints.yaml',
                    help="scenario (a path or a name in the package's config/)")
    ap.add_argument('--mavlink-port', type=int, default=14540,
                    help="the port PX4 sends offboard telemetry to (14540 + instance)")
    ap.add_argument('--modes', nargs='+', choices=MODES, default=list(MODES))
    ap.add_argument('--point', nargs=3, type=float, action='append', metavar=('N', 'E', 'D'),
                    help='a waypoint, NED m (repeat; default the 1.5 m square, 1 m up)')
    ap.add_argument('--hover-s', type=float, default=3.0, help='hover before the waypoints [s]')
    ap.add_argument('--compose', action='store_true',
                    help='guidance, position_control and the bridge in one process '
                         '(qgc-bringup --compose): the telemetry-to-setpoint latency without '
                         'process hops')
    ap.add_argument('--duration', type=float, default=50.0,
                    help='seconds of OFFBOARD flight per run (takeoff, settle, hover, plan; '
                         "on SIH PX4's own controller once took 22 s to settle within 0.15 m "
                         'and 0.2 m/s of the hover point) [s]')
    ap.add_argument('--start-timeout', type=float, default=90.0,
                    help='give up on a run not on its hover plan after this long [s]')
    ap.add_argument('--domain-id', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', '0')))
    args = ap.parse_args(argv)
    args.points = [tuple(p) for p in (args.point or SQUARE_NED)]
    out = Path(args.out)
    args.scenario = str(landing_scenario(Path(resolve_scenario(args.scenario)),
                                         out / 'scenario.yaml'))
    results, dirs = {}, {}
    try:
        for k, mode in enumerate(args.modes):
            if k:
                print(f'[{mode}] waiting for the vehicle to land and disarm')
                wait_disarmed(args.mavlink_port, 60.0)
            dirs[mode] = out / mode
            results[mode] = fly(mode, dirs[mode], args, args.domain_id)
            m = results[mode]
            print(f"[{mode}] RMS {m['rms_position_error_m']:.3f} m, max "
                  f"{m['max_position_error_m']:.3f} m, lag {m['tracking_lag_s']:.3f} s")
    except (CompareError, subprocess.TimeoutExpired, OSError, ValueError) as exc:
        print(f'qgc-px4-compare: {exc}', file=sys.stderr)
        if not results:
            return 2
    (out / 'compare.json').write_text(json.dumps(results, indent=2, sort_keys=True) + '\n')
    print(table(results))
    fig = _figure({m: dirs[m] for m in results}, out)
    print(f'qgc-px4-compare: wrote {out / "compare.json"}, {fig}')
    return 0 if len(results) == len(args.modes) else 1


if __name__ == '__main__':
    sys.exit(main())
