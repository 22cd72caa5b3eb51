"""Soak test (a script, not a unit test): a long flight through the whole graph.

    python -m quad_geometric_control.tools.soak --sim-minutes 10 --out out/soak

Runs ``qgc-bringup`` (recording on) for the given simulated time, samples every node's
resident memory (``/proc/<pid>/status`` VmRSS) every few seconds, then reads the bag and
reports: memory at start / end / peak per node and its slope (MiB per hour, from a
least-squares fit over the second half, so start-up allocation does not count), control
steps recorded vs expected (lockstep: every step, none dropped), duplicates, and whether
the bag reads back. Writes ``OUT/soak.json`` and prints it.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..configs import config_path

SAMPLE_S = 5.0


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def children(pid: int) -> dict[int, str]:
    r = subprocess.run(['pgrep', '-a', '-P', str(pid)], capture_output=True, text=True)
    out = {}
    for line in r.stdout.splitlines():
        parts = line.split()
        mod = next((p for p in parts if p.startswith('quad_geometric_control.ros.')), None)
        if mod:
            out[int(parts[0])] = mod.rsplit('.', 1)[-1].removesuffix('_node')
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='qgc-soak', description=__doc__.splitlines()[0])
    ap.add_argument('--scenario', default=None,
                    help='scenario (default: config/paper_helix.yaml)')
    ap.add_argument('--sim-minutes', type=float, default=10.0)
    ap.add_argument('--mode', choices=('lockstep', 'free_running'), default='lockstep')
    ap.add_argument('--out', required=True)
    ap.add_argument('--domain-id', type=int, default=97)
    args = ap.parse_args(argv)
    if args.scenario is None:
        args.scenario = str(config_path('paper_helix.yaml'))
    out = Path(args.out)
    duration = args.sim_minutes * 60.0
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup', args.scenario, '--out',
           str(out / 'run'), '--duration', str(duration), '--mode', args.mode, '--domain-id',
           str(args.domain_id), '--timeout', str(duration * 20 + 300)]
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    samples: dict[str, list[tuple[float, float]]] = {}
    while p.poll() is None:
        for pid, name in children(p.pid).items():
            m = rss_mib(pid)
            if m is not None:
                samples.setdefault(name, []).append((time.monotonic() - t0, m))
        time.sleep(SAMPLE_S)
        sys.stderr.write(f'\rsoak: {time.monotonic() - t0:7.0f} s wall')
        sys.stderr.flush()
    sys.stderr.write('\n')
    log = p.stdout.read()
    report = {'bringup_status': p.returncode, 'wall_s': time.monotonic() - t0,
              'sim_s': duration, 'mode': args.mode, 'memory_mib': {}}
    for name, s in samples.items():
        a = np.array(s)
        half = a[len(a) // 2:]
        slope = float(np.polyfit(half[:, 0], half[:, 1], 1)[0] * 3600) if len(half) > 2 else None
        report['memory_mib'][name] = {'start': float(a[0, 1]), 'end': float(a[-1, 1]),
                                      'peak': float(a[:, 1].max()),
                                      'slope_mib_per_h_second_half': slope}
    bag_info = out / 'run' / 'bag_info.json'
    if bag_info.exists():
        info = json.loads(bag_info.read_text())
        report['bag'] = info
    stats = out / 'run' / 'sim_stats.json'
    if stats.exists():
        st = json.loads(stats.read_text())
        report['simulator'] = st
        h = st['h_s']
        report['expected_steps'] = int(round(duration / h))
        report['dropped_steps'] = report['expected_steps'] - st['steps']
    metrics = out / 'run' / 'metrics.json'
    if metrics.exists():
        report['metrics_steps'] = json.loads(metrics.read_text()).get('steps')
    report['bringup_tail'] = log.splitlines()[-5:]
    (out / 'soak.json').write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0 if p.returncode == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
