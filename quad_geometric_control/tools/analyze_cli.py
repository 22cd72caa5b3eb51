"""``qgc-analyze BAG --out DIR``: a recorded bag → the paper's figures and the metrics.

Reads a rosbag2 bag (MCAP or sqlite3; also one a killed recorder left without
metadata.yaml) and writes ``DIR/metrics.json`` (the keys of ``qgc-sim``, DESIGN §8),
``DIR/results.npz``, ``DIR/bag_info.json`` and ``DIR/*.png`` (Figures 2–5, rotor speeds).
A bag of a MAVLink flight (no wrench_cmd / rotor_cmd) gives the tracking error and lag,
attitude target vs attitude, thrust and latency instead (docs/mavlink.md).
The vehicle parameters (mass, rotor constants) and the step h come from ``--scenario``
(default: the package's config/paper_helix.yaml). ``--recover OUT_BAG`` also rewrites
the bag complete (index, metadata.yaml) for ``ros2 bag`` and Foxglove.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    from ..core.params import ParameterError
    from ..configs import resolve_scenario
    from .bag_analysis import AnalysisError, analyze_bag, recover_bag
    from .plots import FIGURES

    ap = argparse.ArgumentParser(prog='qgc-analyze', description=__doc__.splitlines()[0])
    ap.add_argument('bag', help='bag directory (the recorder\'s output_dir)')
    ap.add_argument('--out', required=True, help='output directory')
    ap.add_argument('--scenario', default=None,
                    help='scenario YAML with the vehicle parameters, a path or a name in the '
                         "package's config/ (default: paper_helix.yaml)")
    ap.add_argument('--namespace', default=None,
                    help='namespace of the vehicle (default: the only one with an odom topic)')
    ap.add_argument('--no-plots', action='store_true', help='skip the PNG figures')
    ap.add_argument('--window', nargs=2, type=float, metavar=('T0', 'T1'), default=None,
                    help='analyse the control instants with stamps in [T0, T1] s only '
                         "(default all; a MAVLink flight: while offboard_state was 'active')")
    ap.add_argument('--recover', metavar='OUT_BAG', default=None,
                    help='also write a complete copy of the bag here (for a killed recorder)')
    args = ap.parse_args(argv)
    try:
        if args.recover:
            print(f'qgc-analyze: complete bag written to {recover_bag(args.bag, args.recover)}')
        metrics = analyze_bag(args.bag, args.out, scenario=(
                                  None if args.scenario is None
                                  else resolve_scenario(args.scenario)),
                              namespace=args.namespace, plots=not args.no_plots,
                              window=args.window)
    except (AnalysisError, ParameterError, OSError) as exc:  # FileNotFoundError: no config
        print(f'qgc-analyze: {exc}', file=sys.stderr)
        return 2
    out = Path(args.out)
    keys = (('rms_position_error_m', 'max_position_error_m', 'tracking_lag_s',
             'rms_attitude_error_deg', 'max_thrust_N', 'steps')
            if metrics.get('plant') == 'mavlink' else
            ('final_position_error_m', 'max_thrust_N', 'max_torque_Nm', 't_attitude_0p1deg_s',
             'steps'))
    print(json.dumps({k: metrics[k] for k in keys}))
    print(f'qgc-analyze: wrote {out / "metrics.json"}, {out / "bag_info.json"}, '
          f'{out / "results.npz"}' +
          ('' if args.no_plots else ', ' + ', '.join(str(out / f) for f in FIGURES)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
