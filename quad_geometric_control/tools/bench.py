"""``qgc-bench [--json] [--no-ros] [--recorder]``: benchmark figures (a script, not a timed test).

Prints, in sections:

* single vehicle: µs per controller step (guidance sample + position + attitude + mixer)
  at one state and as the median along a 100 Hz helix run, per LGVI step (implicit and
  explicit), per closed-loop step (controller + implicit LGVI, median along the run), per
  ``run_closed_loop`` step (with logging), the offline run's speed as a multiple of real
  time;
* rotorpy: the same 100 Hz helix loop with rotorpy's SE3Control and Multirotor, its µs per
  step and the ratio to ours (tools/rotorpy_compare.py; skipped with one line when rotorpy
  is not installed: ``pip install -r requirements-bench.txt``);
* batch: vehicle-steps per second of core/fleet.py at N = 10⁴ on the paper and the tuned
  helix, and the ratio to the single-vehicle ``run_closed_loop``;
* unless ``--no-ros``: the lockstep graph's real-time factor at h = 0.01 and h = 0.002, the
  free-running odom → rotor_cmd latency at 250 Hz (measured by the simulator) with the
  chain's nodes as separate processes and composed in one process (``--compose``), and
  each node's CPU;
* with ``--recorder``: the recorder's lossless throughput (tools/recorder_bench.py, short
  runs at 1000, 2000 and 3000 Hz per topic).

``--json`` prints one JSON object on the last line. Absolute times are noisy on a shared
2-core machine: compare figures from one run.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..configs import config_path


def _median_us(fn, n: int, repeats: int = 5) -> float:
    best = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(best))


def _section(title: str, fig: dict, keys) -> None:
    print(f'-- {title}')
    for k in keys:
        v = fig.get(k)
        print(f'   {k:40s} {v if v is None or isinstance(v, str) else round(v, 3)}')


def core_figures(scenario: str) -> dict:
    from ..core.closed_loop import build_stages, initial_state, run_closed_loop
    from ..core.plant.lgvi import LGVI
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
    from .rotorpy_compare import ours_step_cost
    run = min((ours_step_cost(500, scenario) for _ in range(3)), key=lambda r: r["step_us"])
    out['controller_step_median_us'] = run['controller_us']
    out['closed_loop_step_median_us'] = run['step_us']
    return out


def rotorpy_figures(scenario: str, steps: int = 500) -> dict:
    """rotorpy's SE3Control + Multirotor vs our loop on the 100 Hz helix; {} without rotorpy."""
    from .rotorpy_compare import compare
    res = compare(steps, scenario)
    return {} if res is None else {k: v for k, v in res.items() if k not in ('steps', 'h_s')}


def batch_figures(n: int = 10000, steps: int = 50, repeats: int = 2) -> dict:
    """Vehicle-steps per second of BatchClosedLoop at N = ``n`` (best of ``repeats`` runs of
    ``steps`` steps; random initial attitudes within ~0.3 rad, seed 0) on the paper helix
    with rotor limits (config/paper_helix_rotors.yaml: the plant's rotor path) and the tuned
    helix (implicit LGVI, analytic Ω_d, body s_d)."""
    from ..core.fleet import BatchClosedLoop, BatchState
    from ..core.params import load_scenario
    from ..core.so3 import exp_so3
    out = {}
    for name, f in (('paper', 'paper_helix_rotors.yaml'), ('tuned', 'helix_tuned.yaml')):
        sc = load_scenario(config_path(f))
        rng = np.random.default_rng(0)
        st = BatchState.from_scenario(sc, n)
        st = BatchState(R=np.array([exp_so3(0.3 * rng.normal(size=3)) for _ in range(n)]),
                        b=st.b, v=st.v, Omega=st.Omega)
        loop = BatchClosedLoop(sc, n)
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            loop.run(st, steps)
            best = min(best, time.perf_counter() - t0)
        out[f'batch_vehicle_steps_per_s_{name}'] = n * (steps + 1) / best
    return out


def recorder_figures(rates=(1000.0, 2000.0, 3000.0), seconds: float = 3.0,
                     domain_id: int | None = None) -> dict:
    """The recorder's throughput (tools/recorder_bench.py): per rate, 6 topics published
    at that rate; the largest total message rate recorded without loss, and the recorder's
    CPU at it."""
    import os

    from .recorder_bench import run_rate
    domain = domain_id if domain_id is not None else 100 + os.getpid() % 100
    runs = []
    with tempfile.TemporaryDirectory(prefix='qgc_bench_rec_') as tmp:
        for r in rates:
            try:
                runs.append(run_rate(float(r), seconds, 'mcap', domain, Path(tmp)))
            except Exception as exc:  # a failed bring-up is a figure, not a crash
                return {'recorder_error': f'{type(exc).__name__}: {exc}'}
    ok = [r for r in runs if r['lossless']]
    best = max(ok, key=lambda r: r['messages_per_s_total']) if ok else None
    out = {'recorder_max_lossless_messages_per_s': best['messages_per_s_total'] if best else None,
           'recorder_cpu_percent_at_max': (best['recorder_cpu_percent_of_one_core']
                                           if best else None)}
    for r in runs:
        out[f'recorder_lost_at_{int(r["rate_hz_per_topic"])}hz'] = sum(r['lost'].values())
    return out


GRAPH_NODES = ('guidance', 'position_control', 'attitude_control', 'mixer', 'simulator')


def graph_figures(scenario: str, duration: float, h: float, mode: str,
                  domain_id: int | None = None, executor: str | None = None,
                  compose: bool = False) -> dict:
    """One bring-up run (no recording): the simulator's statistics, plus ``cpu_s``, each
    node process's CPU time (user + system, start-up included) from its exit log line
    (``compose``: the four chain nodes in one process, ``control_chain``)."""
    import contextlib
    import io
    import os
    import re

    from ..core.param_yaml import dump_ros_params, read_ros_param_file
    from .bringup import main as bringup
    old_executor = os.environ.get('QGC_EXECUTOR')
    if executor:
        os.environ['QGC_EXECUTOR'] = executor
    try:
        with tempfile.TemporaryDirectory() as d:
            merged = Path(d) / 'scenario.yaml'
            # read and written as rcl does (a PyYAML round trip would quote 1.0e6)
            doc = read_ros_param_file(scenario)
            doc.setdefault('/**', {})['h'] = float(h)
            merged.write_text(dump_ros_params(doc))
            argv = [str(merged), '--out', str(Path(d) / 'run'), '--no-record', '--duration',
                    str(duration), '--mode', mode, '--timeout', '300'] + \
                (['--compose'] if compose else [])
            if domain_id is not None:
                argv += ['--domain-id', str(domain_id)]
            with contextlib.redirect_stdout(io.StringIO()):
                rc = bringup(argv)
            stats_path = Path(d) / 'run' / 'sim_stats.json'
            if rc != 0 or not stats_path.exists():
                return {'error': f'bring-up failed with status {rc}'}
            out = json.loads(stats_path.read_text())
            cpu = {}
            for n in GRAPH_NODES + ('control_chain',):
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
    node's CPU over the h = 0.002 run; the lockstep factor at h = 0.01 and the latency
    again in composed mode (``_composed`` keys). Several ``executors`` (QGC_EXECUTOR
    values; None: the default) and the composed runs are interleaved run by run, so that
    they share the machine's load."""
    runs = {ex: {'l1': [], 'l2': [], 'med': [], 'p99': [], 'cpu': []} for ex in executors}
    composed = {'l1': [], 'med': [], 'p99': []}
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
        # composed mode, interleaved with the separate processes' runs
        c1 = graph_figures(scenario, 2.0, 0.01, 'lockstep', domain_id, compose=True)
        composed['l1'].append(c1.get('realtime_factor'))
        c3 = graph_figures(scenario, 4.0, 0.004, 'free_running', domain_id, compose=True)
        composed['med'].append(c3.get('latency_median_ms'))
        composed['p99'].append(c3.get('latency_p99_ms'))
    out = {'chain_latency_composed_median_ms': _median(composed['med']),
           'chain_latency_composed_p99_ms': _median(composed['p99']),
           'lockstep_realtime_factor_composed': _median(composed['l1'])}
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
    ap.add_argument('--scenario', default=None,
                    help='scenario of the single-vehicle and graph figures (default: '
                         "config/paper_helix_rotors.yaml, the paper's helix with rotor limits, "
                         'so the chain runs through the mixer to the simulator)')
    ap.add_argument('--repeats', type=int, default=3,
                    help='bring-ups per graph figure; the median is reported (default 3)')
    ap.add_argument('--domain-id', type=int, default=None,
                    help='ROS_DOMAIN_ID of the benchmark graphs (default: the environment\'s)')
    ap.add_argument('--compare-executors', action='store_true',
                    help='also run the graph figures with QGC_EXECUTOR=events and =single')
    ap.add_argument('--recorder', action='store_true',
                    help='also measure the recorder\'s throughput (tools/recorder_bench.py, '
                         'three 3 s runs; needs ROS)')
    ap.add_argument('--batch-n', type=int, default=10000,
                    help='vehicles of the batch figure (default 10000)')
    args = ap.parse_args(argv)
    if args.scenario is None:
        args.scenario = str(config_path('paper_helix_rotors.yaml'))
    fig = core_figures(args.scenario)
    single = ['controller_step_us', 'controller_step_median_us', 'lgvi_step_us',
              'lgvi_explicit_step_us', 'closed_loop_step_median_us', 'closed_loop_step_us',
              'offline_realtime_factor']
    _section('single vehicle (µs)', fig, single)
    rp = rotorpy_figures(args.scenario)
    fig.update(rp)
    if rp:
        _section('rotorpy SE3Control + Multirotor vs ours, 100 Hz helix (µs per step)', fig,
                 ['rotorpy_step_us', 'rotorpy_controller_us', 'rotorpy_plant_us',
                  'ours_step_us', 'ours_controller_us', 'ours_plant_us',
                  'rotorpy_over_ours_step', 'rotorpy_rms_pos_err_m', 'ours_rms_pos_err_m'])
    else:
        print('-- rotorpy comparison skipped: pip install -r requirements-bench.txt')
    fig['batch_vehicle_steps_per_s'] = None  # filled below (the paper helix's figure)
    fig.update(batch_figures(args.batch_n))
    fig['batch_vehicle_steps_per_s'] = fig['batch_vehicle_steps_per_s_paper']
    fig['single_vehicle_steps_per_s'] = 1e6 / fig['closed_loop_step_us']
    fig['batch_over_single_paper'] = (fig['batch_vehicle_steps_per_s_paper']
                                      / fig['single_vehicle_steps_per_s'])
    _section(f'batch, N = {args.batch_n} (vehicle-steps/s)', fig,
             ['batch_vehicle_steps_per_s_paper', 'batch_vehicle_steps_per_s_tuned',
              'single_vehicle_steps_per_s', 'batch_over_single_paper'])
    if not args.no_ros:
        graph = graph_suite(args.scenario, args.repeats, args.domain_id,
                            ('events', 'single') if args.compare_executors else (None,))
        fig.update(graph)
        _section('ROS graph (lockstep real-time factor, chain latency ms, CPU s)', fig, graph)
        if args.recorder:
            rec = recorder_figures(domain_id=args.domain_id)
            fig.update(rec)
            _section('recorder (messages/s, % of one core)', fig, rec)
    elif args.recorder:
        print('-- recorder skipped: --no-ros')
    if args.json:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    sys.exit(main())
