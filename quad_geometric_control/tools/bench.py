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


def graph_figures(scenario: str, duration: float, h: float, mode: str) -> dict:
    """One bring-up run (no recording); returns the simulator's statistics."""
    from .bringup import main as bringup
    with tempfile.TemporaryDirectory() as d:
        merged = Path(d) / 'scenario.yaml'
        import yaml
        doc = yaml.safe_load(Path(scenario).read_text())
        doc['/**']['ros__parameters']['h'] = float(h)
        merged.write_text(yaml.safe_dump(doc))
        rc = bringup([str(merged), '--out', str(Path(d) / 'run'), '--no-record', '--duration',
                      str(duration), '--mode', mode, '--timeout', '300'])
        stats_path = Path(d) / 'run' / 'sim_stats.json'
        if rc != 0 or not stats_path.exists():
            return {'error': f'bring-up failed with status {rc}'}
        return json.loads(stats_path.read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='qgc-bench', description=__doc__.splitlines()[0])
    ap.add_argument('--json', action='store_true', help='one JSON object on the last line')
    ap.add_argument('--no-ros', action='store_true', help='core figures only')
    ap.add_argument('--scenario', default=str(Path(__file__).resolve().parents[2] / 'config'
                                              / 'paper_helix.yaml'))
    args = ap.parse_args(argv)
    fig = core_figures(args.scenario)
    fig['batch_vehicle_steps_per_s'] = None  # batch closed loop: not built yet (issue 6)
    if not args.no_ros:
        for h, key in ((0.01, 'lockstep_realtime_factor'), (0.002, 'lockstep_realtime_factor_h0p002')):
            s = graph_figures(args.scenario, 2.0, h, 'lockstep')
            fig[key] = s.get('realtime_factor')
        s = graph_figures(args.scenario, 4.0, 0.004, 'free_running')
        fig['chain_latency_median_ms'] = s.get('latency_median_ms')
        fig['chain_latency_p99_ms'] = s.get('latency_p99_ms')
    for k, v in fig.items():
        print(f'{k:36s} {v if v is None else round(v, 3)}')
    if args.json:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    sys.exit(main())
