"""``qgc-robustness --out DIR [--quick | --motor-lag]``: the robustness matrix, offline.

Runs every case of :data:`CASES` (wind, gusts, torque disturbance, ±20 % mass and inertia
error, odometry noise and delay, tight rotor limits, a combination) on the paper's helix
with the tuned gains (config/helix_tuned.yaml), with the paper's gains on the
rotor-limited plant (config/paper_helix_rotors.yaml; the report's ``paper_helix``) and on
a waypoint course (config/waypoint_flight.yaml flying the square of
config/waypoints_square.yaml), for our finite-time law and — when
``core/laws/lee.py`` is present — the Lee et al. baseline with its nominal gains.
Cases are scenario parameter overrides (``core/params.py`` SCHEMA, ``simulator`` group;
see core/plant/disturbances.py), so any of them can be flown through the ROS graph too.

Writes DIR/robustness.md (table), DIR/robustness.json (every number) and PNG plots
(position error against time per scenario and law; RMS error per case). ``--quick``
flies the paper helix and the waypoint course only (≤ 30 s). ``--motor-lag`` runs the
motor-lag sweep instead (tools/experiments/motor_lag.py: DIR/motor_lag.md, motor_lag.json).
Progress on stderr.

Columns: max and RMS of ‖b − b_d‖ over the last half of the run (the window of the
DESIGN §8 RMS metric: the helix starts 1 m off its path and converges in ~2 s), max Φ after
the transient (t ≥ 1 s), fraction of steps with a saturated mixer, diverged (non-finite
state, a stage raising, or max error after the transient above :data:`DIVERGED_M`).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: A run whose position error after the transient exceeds this counts as diverged, m.
DIVERGED_M = 2.0
#: Metrics "after the transient" start here, s.
TRANSIENT_S = 1.0
#: Time the waypoint course hovers at its last point before the run ends, s.
WAYPOINT_HOLD_S = 3.0
#: The course of config/waypoints_square.yaml in NED, from the hover point of
#: config/waypoint_flight.yaml ([0, 0, -1] NED).
WAYPOINT_COURSE_NED = [[0.0, 0.0, -1.0], [0.0, 1.0, -1.5], [1.0, 1.0, -2.0],
                       [1.0, 0.0, -1.5], [0.0, 0.0, -1.0]]


@dataclass(frozen=True)
class Case:
    name: str
    overrides: dict = field(default_factory=dict)
    description: str = ''


CASES = (
    Case('nominal', {}, 'no disturbance'),
    Case('wind', {'disturbance.wind_force_ned': [4.0, 2.0, 0.0]},
         'constant 4.5 N horizontal force (~10 % of the weight)'),
    Case('gust', {'disturbance.gust_std_ned': [2.0, 2.0, 1.0], 'disturbance.gust_corner_hz': 0.5,
                  'disturbance.seed': 1.0},
         'gusts, std (2, 2, 1) N, corner 0.5 Hz'),
    Case('torque', {'disturbance.torque_frd': [0.05, 0.05, 0.005]},
         'constant torque (0.05, 0.05, 0.005) N m'),
    Case('mass+20%', {'model_error.mass_scale': 1.2}, 'plant 20 % heavier than the model'),
    Case('mass-20%', {'model_error.mass_scale': 0.8}, 'plant 20 % lighter'),
    Case('inertia+20%', {'model_error.inertia_scale': [1.2, 1.2, 1.2]}, 'plant J 20 % larger'),
    Case('inertia-20%', {'model_error.inertia_scale': [0.8, 0.8, 0.8]}, 'plant J 20 % smaller'),
    Case('odom-noise', {'odom_noise.position_std': 0.002, 'odom_noise.velocity_std': 0.01,
                        'odom_noise.attitude_std': 0.002, 'odom_noise.rate_std': 0.01,
                        'disturbance.seed': 2.0},
         'white odometry noise 2 mm, 1 cm/s, 0.11 deg, 0.01 rad/s'),
    Case('delay-1', {'odom_noise.delay_steps': 1.0}, 'odometry one step late'),
    Case('delay-2', {'odom_noise.delay_steps': 2.0}, 'odometry two steps late'),
    Case('rotors-800', {'vehicle.rotor_speed_max': 800.0},
         'rotor limit 800 rad/s, known to the mixer (thrust/weight 1.5)'),
    Case('weak-rotors', {'model_error.rotor_speed_max': 850.0},
         'plant rotors stop at 850 rad/s, the mixer assumes 1000'),
    Case('combined', {'disturbance.wind_force_ned': [3.0, 0.0, 0.0],
                      'disturbance.gust_std_ned': [1.0, 1.0, 0.5], 'model_error.mass_scale': 1.1,
                      'model_error.inertia_scale': [1.1, 1.1, 1.1],
                      'odom_noise.position_std': 0.001, 'odom_noise.velocity_std': 0.005,
                      'odom_noise.delay_steps': 1.0, 'disturbance.seed': 3.0},
         'wind 3 N + gusts + 10 % mass and inertia error + noise + 1-step delay'),
)


def config_dir() -> Path:
    """The package's config/ of this install (``configs.config_path``)."""
    from ...configs import config_path
    return config_path('paper_helix.yaml').parent


def base_groups(name: str, cfg_dir: Path | None = None) -> dict:
    """Validated parameter groups of a report scenario: 'helix_tuned', 'paper_helix' or
    'waypoints' (the square course, duration = end of the plan + WAYPOINT_HOLD_S)."""
    from ...core.params import read_param_file, validated_groups
    from ...core.trajectory import WaypointTrajectory
    d = cfg_dir or config_dir()
    if name == 'helix_tuned':
        return validated_groups(read_param_file(d / 'helix_tuned.yaml'))
    if name == 'paper_helix':  # the paper's gains on rotors: the cases limit the rotors
        return validated_groups(read_param_file(d / 'paper_helix_rotors.yaml'))
    if name != 'waypoints':
        raise ValueError(f'unknown report scenario {name!r}')
    raw = read_param_file(d / 'waypoint_flight.yaml')
    gd = raw.setdefault('guidance', {})
    gd['trajectory.type'] = 'waypoints'
    gd['trajectory.points_ned'] = [x for p in WAYPOINT_COURSE_NED for x in p]
    groups = validated_groups(raw)
    g = groups['guidance']
    traj = WaypointTrajectory.from_limits(WAYPOINT_COURSE_NED, g['v_max'], g['a_max'],
                                          order=g['trajectory.order'])
    groups['simulator']['duration'] = float(math.ceil(traj.t_end + WAYPOINT_HOLD_S))
    return groups


def case_scenario(groups: dict, overrides: dict, name: str = 'case'):
    """A Scenario: ``groups`` with ``overrides`` (dotted names, any group) applied."""
    from ...core.params import _INDEX, scenario_from_flat, validate_value
    out = {g: dict(v) for g, v in groups.items()}
    for key, value in overrides.items():
        home, _ = _INDEX[key]
        out[home][key] = validate_value(key, value)
    return scenario_from_flat(out, name=name)


def lee_factory():
    """``f(sc) -> attitude stage`` for the Lee baseline, or None if it is not available."""
    try:
        from ...core.laws.lee import LEE_NOMINAL, LeeAttitudeController
    except ImportError:
        return None
    return lambda sc: LeeAttitudeController(sc.vehicle.J, LEE_NOMINAL)


def evaluate(sc, attitude=None) -> tuple[dict, dict | None]:
    """Fly one scenario; (row of report metrics, log or None if it blew up)."""
    from ...core.closed_loop import build_stages, run_closed_loop
    row = {'diverged': False, 'error': ''}
    try:
        stages = build_stages(sc, attitude=attitude)
        log, m = run_closed_loop(sc, stages=stages)
    except (FloatingPointError, ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
        row.update(diverged=True, error=f'{type(exc).__name__}: {exc}')
        return row, None
    t = log['t']
    e = np.linalg.norm(log['pos_err'], axis=1)
    after = t >= TRANSIENT_S - 1e-9
    finite = all(np.all(np.isfinite(log[k])) for k in ('b', 'R', 'rotor_speed', 'tau_cmd'))
    half = t >= 0.5 * t[-1] - 1e-9
    row.update(
        max_pos_err_m=float(e[half].max()), rms_pos_err_m=m['rms_position_error_m'],
        final_pos_err_m=m['final_position_error_m'],
        max_Phi_deg=float(np.degrees(log['Phi'][after].max())),
        saturated_fraction=m['saturated_fraction'])
    if not finite or float(e[after].max()) > DIVERGED_M:
        row['diverged'] = True
        row['error'] = 'non-finite' if not finite else f'error > {DIVERGED_M} m'
    return row, log


def _bar(k: int, n: int, label: str, stream) -> None:
    done = int(25 * k / max(n, 1))
    stream.write(f'\rqgc-robustness [{"#" * done:<25}] {k}/{n} {label:<40.40}')
    if k >= n:
        stream.write('\n')
    stream.flush()


def run_matrix(scenarios, cases=CASES, laws=None, progress=None, cfg_dir=None):
    """Every (scenario, law, case). Returns (rows, logs) with rows a list of dicts and
    logs {(scenario, law, case): (t, ‖b − b_d‖)}."""
    if laws is None:
        laws = {'finite-time': None}
        lee = lee_factory()
        if lee is not None:
            laws['lee'] = lee
    rows, logs = [], {}
    total = len(scenarios) * len(laws) * len(cases)
    k = 0
    for scen in scenarios:
        groups = base_groups(scen, cfg_dir)
        for law, factory in laws.items():
            for case in cases:
                if progress is not None:
                    progress(k, total, f'{scen} {law} {case.name}')
                sc = case_scenario(groups, case.overrides, name=f'{scen}-{case.name}')
                row, log = evaluate(sc, None if factory is None else factory(sc))
                row.update(scenario=scen, law=law, case=case.name)
                rows.append(row)
                if log is not None:
                    logs[(scen, law, case.name)] = (log['t'], np.linalg.norm(log['pos_err'],
                                                                              axis=1))
                k += 1
    if progress is not None:
        progress(total, total, 'done')
    return rows, logs


def markdown_table(rows) -> str:
    head = ('| scenario | law | case | max ‖b̃‖ last half (m) | RMS ‖b̃‖ last half (m) | '
            'max Φ after 1 s (deg) | saturated | diverged |\n'
            '|---|---|---|---:|---:|---:|---:|---|\n')
    lines = []
    for r in rows:
        if 'max_pos_err_m' in r:
            lines.append(f"| {r['scenario']} | {r['law']} | {r['case']} | "
                         f"{r['max_pos_err_m']:.4f} | {r['rms_pos_err_m']:.4f} | "
                         f"{r['max_Phi_deg']:.2f} | {100 * r['saturated_fraction']:.0f} % | "
                         f"{'**yes** (' + r['error'] + ')' if r['diverged'] else 'no'} |")
        else:
            lines.append(f"| {r['scenario']} | {r['law']} | {r['case']} | – | – | – | – | "
                         f"**yes** ({r['error']}) |")
    return head + '\n'.join(lines) + '\n'


def write_plots(out: Path, rows, logs) -> list[str]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    files = []
    keys = sorted({(s, law) for s, law, _ in logs})
    for scen, law in keys:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        ax.set_prop_cycle(color=plt.cm.tab20(np.linspace(0.0, 1.0, len(CASES))))
        for case in CASES:
            if (scen, law, case.name) in logs:
                t, e = logs[(scen, law, case.name)]
                ax.semilogy(t, np.maximum(e, 1e-6), label=case.name, lw=1)
        ax.set_xlabel('t (s)')
        ax.set_ylabel('‖b − b_d‖ (m)')
        ax.set_title(f'position error: {scen}, {law}')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
        name = f'pos_err_{scen}_{law}.png'
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(name)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    groups = sorted({(r['scenario'], r['law']) for r in rows})
    width = 0.8 / max(len(groups), 1)
    for i, (scen, law) in enumerate(groups):
        vals = [next((r.get('rms_pos_err_m', np.nan) for r in rows if r['scenario'] == scen
                      and r['law'] == law and r['case'] == c.name), np.nan) for c in CASES]
        ax.bar(np.arange(len(CASES)) + i * width, vals, width, label=f'{scen} {law}')
    ax.set_xticks(np.arange(len(CASES)) + 0.4 - width / 2)
    ax.set_xticklabels([c.name for c in CASES], rotation=40, ha='right', fontsize=8)
    ax.set_yscale('log')
    ax.set_ylabel('RMS ‖b − b_d‖, last half (m)')
    ax.legend(fontsize=7)
    ax.grid(True, axis='y', alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / 'rms_by_case.png', dpi=110)
    plt.close(fig)
    files.append('rms_by_case.png')
    return files


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='qgc-robustness', description=__doc__.splitlines()[0])
    ap.add_argument('--out', required=True, help='output directory')
    ap.add_argument('--quick', action='store_true',
                    help='paper helix and waypoint course only (about 15 s)')
    ap.add_argument('--no-lee', action='store_true', help='our law only')
    ap.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    ap.add_argument('--config-dir', default=None, help='where the scenario YAMLs are '
                                                       '(default: the package config/)')
    ap.add_argument('--motor-lag', action='store_true',
                    help='instead of the matrix: the motor-lag sweep (tools/experiments/'
                         'motor_lag.py: tuned gain sets x tau_m in {0, 20, 50} ms x starts '
                         '1 m off, tilted 30/60/120 deg) -> DIR/motor_lag.md, motor_lag.json')
    ap.add_argument('--search-tilt', type=float, default=None, metavar='DEG',
                    help='with --motor-lag: instead of the sweep, random gain sets of one '
                         'cell (motor_lag.gain_search) -> DIR/gain_search.md, gain_search.json')
    ap.add_argument('--search-config', default='waypoint_flight_lag.yaml',
                    help='--search-tilt: the scenario whose vehicle and plan are flown')
    ap.add_argument('--search-tau', type=float, default=0.0, help='--search-tilt: tau_m, s')
    ap.add_argument('--samples', type=int, default=100, help='--search-tilt: gain sets')
    ap.add_argument('--seed', type=int, default=1, help='--search-tilt: random seed')
    args = ap.parse_args(argv)
    if args.search_tilt is not None and not args.motor_lag:
        ap.error('--search-tilt goes with --motor-lag')
    if args.samples < 1:
        ap.error(f'--samples must be >= 1, got {args.samples}')
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.motor_lag and args.search_tilt is not None:
        return gain_search_main(out, args, Path(args.config_dir) if args.config_dir else None)
    if args.motor_lag:
        return motor_lag_main(out, Path(args.config_dir) if args.config_dir else None)
    scenarios = (['paper_helix', 'waypoints'] if args.quick
                 else ['helix_tuned', 'paper_helix', 'waypoints'])
    laws = {'finite-time': None}
    lee = None if args.no_lee else lee_factory()
    if lee is not None:
        laws['lee'] = lee
    t0 = time.perf_counter()
    rows, logs = run_matrix(scenarios, laws=laws, cfg_dir=Path(args.config_dir)
                            if args.config_dir else None,
                            progress=lambda k, n, lab: _bar(k, n, lab, sys.stderr))
    elapsed = time.perf_counter() - t0
    cases = {c.name: {'overrides': c.overrides, 'description': c.description} for c in CASES}
    doc = {'rows': rows, 'cases': cases, 'scenarios': scenarios, 'laws': list(laws),
           'lee_available': lee_factory() is not None, 'diverged_threshold_m': DIVERGED_M,
           'transient_s': TRANSIENT_S, 'wall_time_s': elapsed, 'quick': args.quick}
    (out / 'robustness.json').write_text(json.dumps(doc, indent=2) + '\n')
    md = ['# Robustness matrix (qgc-robustness' + (' --quick' if args.quick else '') + ')\n',
          f'Laws: {", ".join(laws)}' + ('' if 'lee' in laws else
                                        ' (Lee baseline not available or not requested)') +
          f'. Diverged: non-finite, a stage raising, or max error after {TRANSIENT_S:g} s '
          f'above {DIVERGED_M:g} m. Wall time {elapsed:.1f} s.\n',
          markdown_table(rows), '\n## Cases\n',
          '\n'.join(f'* **{c.name}**: {c.description} — `{json.dumps(c.overrides)}`'
                    for c in CASES) + '\n']
    if not args.no_plots:
        files = write_plots(out, rows, logs)
        md.append('\n## Plots\n\n' + '\n'.join(f'![{f}]({f})' for f in files) + '\n')
    (out / 'robustness.md').write_text('\n'.join(md))
    n_div = sum(r['diverged'] for r in rows)
    print(f'qgc-robustness: {len(rows)} runs, {n_div} diverged, {elapsed:.1f} s; wrote '
          f'{out}/robustness.md, robustness.json' + ('' if args.no_plots else ', *.png'))
    return 0


def motor_lag_main(out: Path, cfg_dir: Path | None = None) -> int:
    """``qgc-robustness --motor-lag``: the sweep of tools/experiments/motor_lag.py."""
    from . import motor_lag as ml
    t0 = time.perf_counter()
    rows = ml.sweep(cfg_dir=cfg_dir, progress=lambda k, n, lab: _bar(k, n, lab, sys.stderr))
    elapsed = time.perf_counter() - t0
    doc = {'rows': rows, 'taus_s': list(ml.TAUS_S), 'tilts_deg': list(ml.TILTS_DEG),
           'offset_m': ml.OFFSET_M, 'peak_ratio_max': ml.PEAK_RATIO_MAX,
           'phi_after_s': ml.PHI_AFTER_S, 'phi_max_deg': ml.PHI_MAX_DEG,
           'wall_time_s': elapsed}
    (out / 'motor_lag.json').write_text(json.dumps(doc, indent=2) + '\n')
    md = ['# Motor-lag sweep (qgc-robustness --motor-lag)\n',
          f'Cells: peak ‖b − b_d‖ over the run as a multiple of the initial {ml.OFFSET_M:g} m '
          f'(required ≤ {ml.PEAK_RATIO_MAX:g}), max Φ for t ≥ {ml.PHI_AFTER_S:g} s (required '
          f'< {ml.PHI_MAX_DEG:g}°), final ‖b − b_d‖; the worst of '
          f'{rows[0]["starts"]} starts each. Wall time {elapsed:.1f} s.\n',
          ml.markdown_table(rows)]
    (out / 'motor_lag.md').write_text('\n'.join(md))
    n_fail = sum(not r['pass'] for r in rows)
    print(f'qgc-robustness --motor-lag: {len(rows)} rows, {n_fail} failing, {elapsed:.1f} s; '
          f'wrote {out}/motor_lag.md, motor_lag.json')
    return 0


def gain_search_main(out: Path, args, cfg_dir: Path | None = None) -> int:
    """``qgc-robustness --motor-lag --search-tilt θ``: motor_lag.gain_search on one cell."""
    from . import motor_lag as ml
    t0 = time.perf_counter()
    rows = ml.gain_search(args.search_config, args.search_tau, args.search_tilt,
                          args.samples, args.seed, cfg_dir=cfg_dir,
                          progress=lambda k, n, lab: _bar(k, n, lab, sys.stderr))
    elapsed = time.perf_counter() - t0
    doc = {'rows': rows, 'space': {k: list(v) for k, v in ml.SEARCH_SPACE.items()},
           'config': args.search_config, 'tau_m_s': args.search_tau,
           'tilt_deg': args.search_tilt, 'samples': args.samples, 'seed': args.seed,
           'peak_ratio_max': ml.PEAK_RATIO_MAX, 'phi_after_s': ml.PHI_AFTER_S,
           'phi_max_deg': ml.PHI_MAX_DEG, 'wall_time_s': elapsed}
    (out / 'gain_search.json').write_text(json.dumps(doc, indent=2) + '\n')
    n_pass = sum(r['pass'] for r in rows)
    md = [f'# Gain search (qgc-robustness --motor-lag --search-tilt {args.search_tilt:g})\n',
          f'{args.samples} random gain sets (seed {args.seed}) on {args.search_config}, '
          f'τ_m = {1e3 * args.search_tau:g} ms, the {args.search_tilt:g}° starts; '
          f'{n_pass} meet the requirement. Wall time {elapsed:.1f} s. Best first:\n',
          '| peak × initial | Φ after 3 s | κ | k_p | L_Ω,xy | L_Ω,z | P | L_v |',
          '|---|---|---|---|---|---|---|---|']
    for r in rows[:20]:
        gn = r['gains']
        md.append(f"| {r['peak_ratio']:.3f} | {r.get('phi_after_deg', math.inf):.3g}° | "
                  + ' | '.join(f'{gn[k]:.3g}' for k in ml.SEARCH_SPACE) + ' |')
    (out / 'gain_search.md').write_text('\n'.join(md) + '\n')
    print(f'qgc-robustness --motor-lag --search-tilt {args.search_tilt:g}: {len(rows)} sets, '
          f'{n_pass} passing, best peak {rows[0]["peak_ratio"]:.3f}x, {elapsed:.1f} s; '
          f'wrote {out}/gain_search.md, gain_search.json')
    return 0


if __name__ == '__main__':
    sys.exit(main())
