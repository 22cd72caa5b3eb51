"""``qgc-sim SCENARIO.yaml --out DIR``: run a scenario offline (core only, no ROS).

Writes ``DIR/results.npz`` (every logged signal, core frame), ``DIR/metrics.json``
(DESIGN §8 keys) and the paper's Figures 2–5 as PNG.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


class ProgressBar:
    """A one-line text progress bar on stderr (silent when not a terminal)."""

    def __init__(self, label: str, stream=sys.stderr, enabled: bool | None = None):
        self.label = label
        self.stream = stream
        self.enabled = stream.isatty() if enabled is None else enabled
        self._last = -1

    def __call__(self, k: int, n: int) -> None:
        if not self.enabled or n <= 0:
            return
        pct = int(100 * k / n)
        if pct != self._last:
            self._last = pct
            bar = '#' * (pct // 4)
            self.stream.write(f'\r{self.label} [{bar:<25}] {pct:3d}%')
            if k >= n:
                self.stream.write('\n')
            self.stream.flush()


def write_results(out: Path, log: dict, metrics: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / 'results.npz', **log)
    (out / 'metrics.json').write_text(json.dumps(metrics, indent=2, sort_keys=True) + '\n')


def main(argv=None) -> int:
    from ..core.closed_loop import realtime_factor, run_closed_loop
    from ..configs import resolve_scenario
    from ..core.params import ParameterError, load_scenario
    from .plots import write_figures

    ap = argparse.ArgumentParser(prog='qgc-sim', description=__doc__.splitlines()[0])
    ap.add_argument('scenario', help='scenario YAML (a ROS 2 parameter file): a path, or a '
                                     "name in the package's config/ (paper_helix.yaml)")
    ap.add_argument('--out', required=True, help='output directory')
    ap.add_argument('--no-plots', action='store_true', help='skip the PNG figures')
    args = ap.parse_args(argv)
    try:
        sc = load_scenario(resolve_scenario(args.scenario))
    except ParameterError as exc:
        print(f'qgc-sim: {exc}', file=sys.stderr)
        return 2
    out = Path(args.out)
    t0 = time.perf_counter()
    log, metrics = run_closed_loop(sc, progress=ProgressBar(f'qgc-sim {sc.name}'))
    elapsed = time.perf_counter() - t0
    metrics['wall_time_s'] = elapsed
    metrics['realtime_factor'] = realtime_factor(elapsed, sc)
    write_results(out, log, metrics)
    if not args.no_plots:
        write_figures(log, out, title=f'({sc.name})')
    print(json.dumps({k: metrics[k] for k in ('final_position_error_m', 'max_thrust_N',
                                              'max_torque_Nm', 't_attitude_0p1deg_s',
                                              'realtime_factor')}))
    print(f'qgc-sim: wrote {out}/metrics.json, results.npz' + ('' if args.no_plots else ', *.png'))
    return 0


if __name__ == '__main__':
    sys.exit(main())
