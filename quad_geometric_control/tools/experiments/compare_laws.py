"""``qgc-compare --out DIR``: our finite-time law and the Lee baseline, side by side.

Each course is flown through the ordinary offline closed loop (core.closed_loop, the same
plant, position stage, mixer and LGVI for every law; only the attitude law differs):

* ``helix (paper gains)`` — config/paper_helix.yaml, the paper's §6.2 run as printed;
* ``helix (tuned)`` — config/helix_tuned.yaml, the paper's helix with our tuned set;
* ``waypoint course`` — config/waypoint_flight.yaml flying config/waypoints_square.yaml
  (ENU file → NED), minimum-snap, from hover, until 3 s after the last waypoint.

Laws: ``finite-time`` (eq. 32, the course's gains); ``Lee (matched)`` — k_R, k_Ω scaled
along the constant-damping-ratio curve until its peak commanded ‖τ‖ equals the
finite-time law's on the reference manoeuvre of qgc-doa (hover at the course's start
point, 90° roll error, 3 s; tools/experiments/matched_gains.py). Matching on the course
itself is ill-posed for a gentle course: there the peak is the feed-forward torque, the
same for both laws, and the match drives k_R to ~150. ``Lee (nominal)`` — Lee et al.'s
k_R = 8.81, k_Ω = 2.54.

Columns: RMS and max ‖b − b_d‖ for t ≥ ``--transient`` (s); first time after which
Φ < 0.1° for the rest of the run; peak commanded thrust f and torque ‖τ‖ (eq. 18 / law
output, before the mixer); the fraction of samples the mixer had to saturate. Writes
DIR/compare.md (the table) and DIR/compare.png (position error and Φ against time).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import yaml

from ...configs import config_path



def courses(config_dir=None) -> dict:
    """{name: Scenario} of the three courses (module docstring)."""
    from ...core.params import load_scenario, read_param_file, scenario_from_flat, validated_groups
    from ...core.trajectory import trajectory_from_config

    config_dir = Path(config_dir) if config_dir else config_path('paper_helix.yaml').parent
    out = {'helix (paper gains)': load_scenario(config_dir / 'paper_helix.yaml'),
           'helix (tuned)': load_scenario(config_dir / 'helix_tuned.yaml')}
    enu = np.asarray(yaml.safe_load((config_dir / 'waypoints_square.yaml').read_text())
                     ['points_enu'], dtype=float)
    ned = np.column_stack([enu[:, 1], enu[:, 0], -enu[:, 2]])
    raw = read_param_file(config_dir / 'waypoint_flight.yaml')
    start = np.asarray(raw['guidance']['trajectory.center_ned'], float)
    pts = np.vstack([start, ned]) if np.linalg.norm(ned[0] - start) > 1e-9 else ned
    gd = raw['guidance']
    for k in [k for k in gd if k.startswith('trajectory.')]:
        del gd[k]
    gd['trajectory.type'] = 'waypoints'
    gd['trajectory.points_ned'] = pts.ravel().tolist()
    sc = scenario_from_flat(validated_groups(raw), name='waypoint_course')
    t_end = trajectory_from_config(sc.trajectory).t_end
    raw.setdefault('simulator', {})['duration'] = float(math.ceil(t_end) + 3.0)
    out['waypoint course'] = scenario_from_flat(validated_groups(raw), name='waypoint_course')
    return out


def fly(sc, law: str, lee_gains=None):
    """(log, metrics) of one course with one attitude law ('finite_time' or 'lee')."""
    from ...core.closed_loop import build_stages, run_closed_loop
    from ...core.laws.lee import LeeAttitudeController

    att = None if law == 'finite_time' else LeeAttitudeController(sc.vehicle.J, lee_gains)
    return run_closed_loop(sc, stages=build_stages(sc, attitude=att))


def row_metrics(log: dict, m: dict, transient: float) -> dict:
    t = log['t']
    e = np.linalg.norm(log['pos_err'], axis=1)
    after = t >= transient - 1e-9
    return {'rms_pos_mm': 1e3 * float(np.sqrt(np.mean(e[after] ** 2))),
            'max_pos_mm': 1e3 * float(np.max(e[after])),
            't_phi_0p1_s': m['t_attitude_0p1deg_s'],
            'max_phi_after_deg': float(np.degrees(np.max(log['Phi'][after]))),
            'peak_thrust_N': m['max_thrust_N'], 'peak_torque_Nm': m['max_torque_Nm'],
            'peak_torque_applied_Nm': m.get('max_torque_applied_Nm'),
            'saturated_pct': 100.0 * m.get('saturated_fraction', 0.0)}


def compare(transient: float = 2.0, config_dir=None):
    """Fly every course with every law. Returns (rows, logs, matched-gain info)."""
    from ...core.laws.lee import LEE_NOMINAL
    from .matched_gains import matched_lee_gains

    rows, logs, matched = [], {}, {}
    for name, sc in courses(config_dir).items():
        gains, info = matched_lee_gains(sc)
        matched[name] = info
        for label, law, g in (('finite-time', 'finite_time', None), ('Lee (matched)', 'lee', gains),
                              ('Lee (nominal)', 'lee', LEE_NOMINAL)):
            log, m = fly(sc, law, g)
            logs[(name, label)] = log
            rows.append({'course': name, 'law': label, 'T_s': sc.sim.T, 'h_s': sc.sim.h,
                         **row_metrics(log, m, transient)})
    return rows, logs, matched


def markdown(rows, matched, transient: float) -> str:
    def f(x, fmt):
        return '—' if x is None else format(x, fmt)
    lines = [f'| course | law | RMS ‖b̃‖ (t ≥ {transient:g} s) [mm] | max ‖b̃‖ [mm] | '
             't(Φ < 0.1°) [s] | max Φ (t ≥ transient) [°] | peak f [N] | peak ‖τ‖ [N·m] | '
             'saturated [%] |',
             '|---|---|---:|---:|---:|---:|---:|---:|---:|']
    for r in rows:
        lines.append(f"| {r['course']} | {r['law']} | {f(r['rms_pos_mm'], '.3f')} | "
                     f"{f(r['max_pos_mm'], '.3f')} | {f(r['t_phi_0p1_s'], '.3f')} | "
                     f"{f(r['max_phi_after_deg'], '.3f')} | {f(r['peak_thrust_N'], '.1f')} | "
                     f"{f(r['peak_torque_Nm'], '.2f')} | {f(r['saturated_pct'], '.1f')} |")
    lines.append('')
    lines.append('Lee (matched) gains: peak commanded torque equal to the finite-time law\'s on '
                 'the reference manoeuvre (hover, 90° roll error, 3 s):')
    lines.append('')
    for name, info in matched.items():
        lines.append(f"- {name}: k_R = {info['k_R'][0]:.3f}, k_Ω = {info['k_Omega'][0]:.3f} "
                     f"(scale {info['scale']:.3f} of 8.81 / 2.54; peaks "
                     f"{info['peak_torque_finite_time_Nm']:.2f} vs "
                     f"{info['peak_torque_lee_Nm']:.2f} N·m)")
    return '\n'.join(lines) + '\n'


def write_plot(path, logs: dict) -> Path:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = sorted({k[0] for k in logs}, key=list(dict.fromkeys(k[0] for k in logs)).index)
    fig, axs = plt.subplots(2, len(names), figsize=(5 * len(names), 7), squeeze=False)
    for j, name in enumerate(names):
        for i, ((course, label), log) in enumerate(
                [(k, v) for k, v in logs.items() if k[0] == name]):
            t = log['t']
            axs[0, j].semilogy(t, np.maximum(np.linalg.norm(log['pos_err'], axis=1), 1e-7),
                               lw=1, label=label)
            axs[1, j].semilogy(t, np.maximum(np.degrees(log['Phi']), 1e-6), lw=1, label=label)
        axs[0, j].set(title=name, ylabel='‖b − b_d‖ [m]')
        axs[1, j].axhline(0.1, color='k', ls=':', lw=0.8)
        axs[1, j].set(xlabel='t [s]', ylabel='Φ [deg]')
        for ax in axs[:, j]:
            ax.grid(True, which='both', alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='qgc-compare', description=__doc__.splitlines()[0])
    ap.add_argument('--out', required=True, help='output directory (compare.md, compare.png)')
    ap.add_argument('--transient', type=float, default=2.0,
                    help='position errors are taken for t >= this, s (default 2)')
    args = ap.parse_args(argv)
    from ...core.params import ParameterError
    try:
        rows, logs, matched = compare(args.transient)
    except (ParameterError, ValueError) as exc:
        print(f'qgc-compare: {exc}', file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = markdown(rows, matched, args.transient)
    (out / 'compare.md').write_text(md)
    write_plot(out / 'compare.png', logs)
    print(md, end='')
    print(f'qgc-compare: wrote {out}/compare.md, {out}/compare.png')
    return 0


if __name__ == '__main__':
    sys.exit(main())
