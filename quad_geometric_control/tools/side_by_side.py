"""``python -m quad_geometric_control.tools.side_by_side DIR... --out OUT``: runs side by side.

Each DIR is the output of ``qgc-bringup`` / ``qgc-analyze`` / ``qgc-sim`` (``results.npz``
with the log of ``core.closed_loop.LOG_FIELDS`` and ``metrics.json``). Writes
``OUT/side_by_side.png`` — attitude error Φ (Fig. 3), position error (Fig. 4), commanded
and applied thrust and yaw torque (Fig. 5) and the mixer's infeasible fraction, one column
per run — and ``OUT/side_by_side.md``, a table of the main metrics. The main job
(``scripts/demo.sh``) uses it for the paper's helix with ideal actuators next to the same
run with rotor limits.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

#: metrics.json keys of the table: (key, label, scale, format)
TABLE = (
    ('max_thrust_N', 'peak thrust (N)', 1.0, '{:.2f}'),
    ('final_position_error_m', 'final position error (mm)', 1e3, '{:.1f}'),
    ('rms_position_error_m', 'RMS position error, last half (mm)', 1e3, '{:.1f}'),
    ('max_attitude_error_after_transient_deg', 'max Φ after 1 s (°)', 1.0, '{:.2f}'),
    ('final_attitude_error_deg', 'Φ at the end (°)', 1.0, '{:.2f}'),
    ('t_attitude_0p1deg_s', 'Φ < 0.1° for good from (s)', 1.0, '{:.2f}'),
    ('infeasible_mix_fraction_after_transient', 'eq. (44) infeasible after 1 s (%)', 100.0,
     '{:.1f}'),
    ('max_torque_applied_Nm', 'peak applied ‖τ‖ (N m)', 1.0, '{:.2f}'),
)


def load_run(path) -> tuple[dict, dict]:
    """(log, metrics) of one output directory."""
    d = Path(path)
    with np.load(d / 'results.npz') as z:
        log = {k: z[k] for k in z.files}
    return log, json.loads((d / 'metrics.json').read_text())


def table(runs: dict[str, dict]) -> str:
    """Markdown table of :data:`TABLE` for {label: metrics}."""
    labels = list(runs)
    lines = ['| metric | ' + ' | '.join(labels) + ' |',
             '|---|' + '---|' * len(labels)]
    for key, name, scale, fmt in TABLE:
        cells = []
        for lab in labels:
            v = runs[lab].get(key)
            cells.append('never' if v is None else fmt.format(v * scale))
        lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def write_side_by_side(runs: dict[str, tuple[dict, dict]], out_dir) -> list[Path]:
    """Figure and table of ``runs`` = {label: (log, metrics)} into ``out_dir``."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = len(runs)
    fig, axs = plt.subplots(4, n, figsize=(5.5 * n, 11), sharex='col', squeeze=False)
    for j, (label, (log, _)) in enumerate(runs.items()):
        t = log['t']
        a = axs[0, j]
        a.semilogy(t, np.maximum(np.degrees(log['Phi']), 1e-6))
        a.set_title(label)
        a.set_ylabel(r'$\Phi$ [deg] (Fig. 3)')
        a = axs[1, j]
        a.semilogy(t, np.maximum(np.linalg.norm(log['pos_err'], axis=1), 1e-9))
        a.set_ylabel(r'$\|b - b_d\|$ [m] (Fig. 4)')
        a = axs[2, j]
        a.plot(t, log['f_cmd'], label='f commanded')
        a.plot(t, log['f_applied'], '--', label='f applied')
        a2 = a.twinx()
        a2.plot(t, log['tau_cmd'][:, 2], 'C2', lw=0.8, label=r'$\tau_3$ commanded')
        a2.plot(t, log['tau_applied'][:, 2], 'C3--', lw=0.8, label=r'$\tau_3$ applied')
        a2.set_ylabel(r'yaw torque $\tau_3$ [N m]')
        a.set_ylabel('thrust [N] (Fig. 5)')
        a.legend(loc='upper left', fontsize=8)
        a2.legend(loc='upper right', fontsize=8)
        a = axs[3, j]
        bad = np.asarray(log['saturated'], float) > 0.5
        a.fill_between(t, 0.0, 1.0, where=bad, step='mid', color='C3', alpha=0.25,
                       label='eq. (44) infeasible')
        a.plot(t, np.cumsum(bad) / np.arange(1, len(t) + 1), 'C3', label='fraction so far')
        a.set_ylim(0.0, 1.05)
        a.set_ylabel('mixer infeasible')
        a.set_xlabel('t [s]')
        a.legend(fontsize=8)
        for a in axs[:, j]:
            a.grid(True, which='both', alpha=0.3)
    fig.tight_layout()
    png = out / 'side_by_side.png'
    fig.savefig(png, dpi=100)
    plt.close(fig)
    md = out / 'side_by_side.md'
    md.write_text(table({lab: m for lab, (_, m) in runs.items()}))
    return [png, md]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='side_by_side', description=__doc__.splitlines()[0])
    ap.add_argument('dirs', nargs='+', help='run output directories (results.npz, metrics.json)')
    ap.add_argument('--labels', nargs='+', help='one label per directory (default: names)')
    ap.add_argument('--out', required=True, help='output directory')
    args = ap.parse_args(argv)
    labels = args.labels or [Path(d).name for d in args.dirs]
    if len(labels) != len(args.dirs):
        print('side_by_side: give one label per directory', file=sys.stderr)
        return 2
    try:
        runs = {lab: load_run(d) for lab, d in zip(labels, args.dirs)}
    except (OSError, KeyError, ValueError) as exc:
        print(f'side_by_side: {exc}', file=sys.stderr)
        return 2
    paths = write_side_by_side(runs, args.out)
    print(table({lab: m for lab, (_, m) in runs.items()}), end='')
    print('side_by_side: wrote ' + ', '.join(str(p) for p in paths))
    return 0


if __name__ == '__main__':
    sys.exit(main())
