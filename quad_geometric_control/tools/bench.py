"""``qgc-bench [--json] [--no-ros]``: benchmark figures (a script, not a timed test).

Prints µs per controller step (guidance sample + position + attitude + mixer), per LGVI
step (implicit and explicit), per offline closed-loop step, the offline run's speed as a
multiple of real time, and — unless ``--no-ros`` — the lockstep graph's real-time factor
at h = 0.01 and h = 0.002 and the free-running odom → rotor_cmd latency at 250 Hz
(separate processes over DDS, measured by the simulator). ``--json`` prints one JSON
object on the last line. Absolute times are noisy on a shared 2-core machine: compare
figures from one run.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _median_us(fn, n: int, repeats: int = 5) -> float:
    best = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(best))


def core_figures(scenario: str) -> dict:
    from ..core.closed_loop import build_stages, initial_state, run_closed_loop
    from ..core.lgvi import LGVI
    from ..core.params import load_scenario
    sc = load_scenario(scenario)
    st = build_stages(sc)
    s0 = initial_state(sc)
    s1 = replace(s0, Omega=np.array([0.3, 2.0, 0.1]), t=0.5)
    imp = LGVI(sc.vehicle.mass, sc.vehicle.J, sc.sim.h, method='implicit')
    exp = LGVI(sc.vehicle.mass, sc.vehicle.J, sc.sim.h, method='explicit')
    tau = np.array([0.01, -0.02, 0.001])
    out = {
        'controller_step_us': _median_us(lambda: st.control(s1), 500),
        'lgvi_step_us': _median_us(lambda: imp.step(s1, 42.0, tau), 2000),
        'lgvi_explicit_step_us': _median_us(lambda: exp.step(s1, 42.0, tau), 2000),
    }
    t0 = time.perf_counter()
    run_closed_loop(sc)
    wall = time.perf_counter() - t0
    out['closed_loop_step_us'] = wall / (sc.sim.steps + 1) * 1e6
    out['offline_realtime_factor'] = sc.sim.T / wall
    return out


GRAPH_NODES = ('guidance', 'position_control', 'attitude_control', 'mixer', 'simulator')


def graph_figures(scenario: str, duration: float, h: float, mode: str,
                  domain_id: int | None = None, executor: str | None = None) -> dict:
    """One bring-up run (no recording): the simulator's statistics, plus ``cpu_s``, each
    node process's CPU time (user + system, start-up included) from its exit log line."""
    import contextlib
    import io
    import os
    import re

    import yaml

    from .bringup import main as bringup
    old_executor = os.environ.get('QGC_EXECUTOR')
    if executor:
        os.environ['QGC_EXECUTOR'] = executor
    try:
        with tempfile.TemporaryDirectory() as d:
            merged = Path(d) / 'scenario.yaml'
            doc = yaml.safe_load(Path(scenario).read_text())
            doc['/**']['ros__parameters']['h'] = float(h)
            merged.write_text(yaml.safe_dump(doc))
            argv = [str(merged), '--out', str(Path(d) / 'run'), '--no-record', '--duration',
                    str(duration), '--mode', mode, '--timeout', '300']
            if domain_id is not None:
                argv += ['--domain-id', str(domain_id)]
            with contextlib.redirect_stdout(io.StringIO()):
                rc = bringup(argv)
            stats_path = Path(d) / 'run' / 'sim_stats.json'
            if rc != 0 or not stats_path.exists():
                return {'error': f'bring-up failed with status {rc}'}
            out = json.loads(stats_path.read_text())
            cpu = {}
            for n in GRAPH_NODES:
                log = Path(d) / 'run' / 'logs' / f'{n}.log'
                m = re.search(r'cpu: user=([\d.]+) s system=([\d.]+) s',
                              log.read_text(errors='replace') if log.exists() else '')
                if m:
                    cpu[n] = float(m.group(1)) + float(m.group(2))
            out['cpu_s'] = cpu
            return out
    finally:
        if executor:
            if old_executor is None:
                os.environ.pop('QGC_EXECUTOR', None)
            else:
                os.environ['QGC_EXECUTOR'] = old_executor


def _median(values):
    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def graph_suite(scenario: str, repeats: int, domain_id: int | None,
                executors=(None,)) -> dict:
    """The graph figures, each the median of ``repeats`` bring-ups: lockstep real-time
    factor at h = 0.01 and 0.002 (2 s of the helix; speed counted from the graph's first
    answer), free-running odom → rotor_cmd latency at 250 Hz (h = 0.004, 4 s), and each
    node's CPU over the h = 0.002 run. Several ``executors`` (QGC_EXECUTOR values; None:
    the default) are interleaved run by run, so that they share the machine's load."""
    runs = {ex: {'l1': [], 'l2': [], 'med': [], 'p99': [], 'cpu': []} for ex in executors}
    for _ in range(repeats):
        for ex in executors:
            r = runs[ex]
            r['l1'].append(graph_figures(scenario, 2.0, 0.01, 'lockstep', domain_id, ex)
                           .get('realtime_factor'))
            s2 = graph_figures(scenario, 2.0, 0.002, 'lockstep', domain_id, ex)
            r['l2'].append(s2.get('realtime_factor'))
            r['cpu'].append(s2.get('cpu_s', {}))
            s3 = graph_figures(scenario, 4.0, 0.004, 'free_running', domain_id, ex)
            r['med'].append(s3.get('latency_median_ms'))
            r['p99'].append(s3.get('latency_p99_ms'))
    out = {}
    for ex, r in runs.items():
        sfx = f'_{ex}' if ex else ''
        out.update({f'lockstep_realtime_factor{sfx}': _median(r['l1']),
                    f'lockstep_realtime_factor_h0p002{sfx}': _median(r['l2']),
                    f'chain_latency_median_ms{sfx}': _median(r['med']),
                    f'chain_latency_p99_ms{sfx}': _median(r['p99'])})
        for n in GRAPH_NODES:
            out[f'cpu_s_{n}{sfx}'] = _median([c.get(n) for c in r['cpu']])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='qgc-bench', description=__doc__.splitlines()[0])
    ap.add_argument('--json', action='store_true', help='one JSON object on the last line')
    ap.add_argument('--no-ros', action='store_true', help='core figures only')
    ap.add_argument('--scenario', default=str(Path(__file__).resolve().parents[2] / 'config'
                                              / 'paper_helix.yaml'))
    ap.add_argument('--repeats', type=int, default=3,
                    help='bring-ups per graph figure; the median is reported (default 3)')
    ap.add_argument('--domain-id', type=int, default=None,
                    help='ROS_DOMAIN_ID of the benchmark graphs (default: the environment\'s)')
    ap.add_argument('--compare-executors', action='store_true',
                    help='also run the graph figures with QGC_EXECUTOR=events and =single')
    args = ap.parse_args(argv)
    fig = core_figures(args.scenario)
    fig['batch_vehicle_steps_per_s'] = None  # batch closed loop: not built yet (issue 6)
    if not args.no_ros:
        fig.update(graph_suite(args.scenario, args.repeats, args.domain_id,
                               ('events', 'single') if args.compare_executors else (None,)))
    for k, v in fig.items():
        print(f'{k:36s} {v if v is None else round(v, 3)}')
    if args.json:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    sys.exit(main())
