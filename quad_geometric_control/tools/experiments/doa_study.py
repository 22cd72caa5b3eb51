"""``qgc-doa --n N --seed S --out DIR [--horizon T]``: domain-of-attraction study.

Initial conditions (one seeded ``numpy.random.Generator``):

* attitude error Q0 = R_d(0)ᵀR(0) uniform over SO(3) (Haar: a normalised Gaussian
  quaternion), plus a stratum (``--near-pi``, default 5 % of the samples) whose angle lies
  within 0.1° of 180° (axis uniform on the sphere) — uniform sampling alone puts only
  ~0.1 % there;
* angular velocity Ω(0) uniform in a ball of radius ``--omega-max`` (rad/s, FRD);
* position and velocity errors uniform in balls of radius ``--pos-max`` (m) and
  ``--vel-max`` (m/s) around the reference at t = 0 (NED).

R_d(0) is what eq. (17)–(21) give for that position and velocity, so Φ(0) is exactly the
sampled angle. Every sample is flown by the batch closed loop (core/fleet.py) twice on the
same plant: with our finite-time law (eq. 32, the scenario's gains) and with the
Lee–Leok–McClamroch law, its gains matched to the same peak commanded torque on a
reference manoeuvre (hover at the reference's start point, a 90° roll error, 3 s;
tools/experiments/matched_gains.py).

A run *converges* when Φ < ``--phi-tol`` (deg) and ‖b − b_d‖ < ``--pos-tol`` (m) hold from
some time t_c ≤ T − ``--dwell`` to the end of the horizon T; t_c is its convergence time.
Writes DIR/doa.json (fractions, convergence-time statistics and histogram, worst cases)
and DIR/doa.png. A progress bar goes to stderr when it is a terminal (``--progress``
forces it).

Default scenario: config/waypoint_flight.yaml (hover 1 m up; heading-based s_d, analytic
Ω_d, implicit LGVI, h = 0.01 s; κ = 2, p = 1.1, k_p = 4.5, L_Ω = 3.5 I) with the rotor
torque-to-thrust ratio raised to c_τf = 0.016 m (``--c-tauf``): with Lee et al.'s
8.004e-4 m the rotors give only ~0.033 N·m of yaw torque at hover, and a large heading
error then takes tens of seconds to remove whatever the law (NOTES.md item 14; the
numbers are in docs/studies.md). ``--motor-time-constant TAU`` flies the rotors with
that first-order motor lag (core/plant; default the config's ``vehicle.motor_time_constant``):
the study's τ_m dimension.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ...configs import config_path
from ..sim_cli import ProgressBar
from .matched_gains import matched_lee_gains

DEFAULT_CONFIG = 'waypoint_flight.yaml'     # in the package's config/ (configs.py)
LAWS = ('finite_time', 'lee')
BINS_DEG = (0.0, 90.0, 150.0, 179.0, 179.9, 180.0 + 1e-9)


def study_scenario(config=DEFAULT_CONFIG, reference: str = 'hover', c_tauf: float | None = 0.016,
                   horizon: float = 10.0, motor_time_constant: float | None = None):
    """The scenario of the study: ``config`` with the reference, c_τf and horizon set, and
    (unless None) the rotors' motor time constant τ_m, s (core/plant; the config's
    ``vehicle.actuators`` must be ``rotors``)."""
    from ...core.params import read_param_file, scenario_from_flat, validated_groups

    if config == DEFAULT_CONFIG or (not Path(config).exists() and Path(config).name == config):
        config = config_path(str(config))          # a bare name: the package's config/
    raw = read_param_file(config)
    if c_tauf is not None:
        raw.setdefault('shared', {})['vehicle.c_tauf'] = float(c_tauf)
    if motor_time_constant is not None:
        raw.setdefault('shared', {})['vehicle.motor_time_constant'] = float(motor_time_constant)
    gd = raw.setdefault('guidance', {})
    if reference == 'helix':
        for k in [k for k in gd if k.startswith('trajectory.')]:
            del gd[k]
        gd['trajectory.type'] = 'helix'
    elif reference != 'hover':
        raise ValueError(f"reference must be 'hover' or 'helix', got {reference!r}")
    elif gd.get('trajectory.type', 'hover') != 'hover':
        gd['trajectory.type'] = 'hover'
    raw.setdefault('simulator', {})['duration'] = float(horizon)
    return scenario_from_flat(validated_groups(raw), name=f'doa_{reference}')


def _quat_to_matrix(q):
    """(n, 4) unit quaternions [w, x, y, z] → (n, 3, 3) rotation matrices."""
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)


def _ball(rng, n, radius):
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (radius * rng.random((n, 1)) ** (1.0 / 3.0))


def sample_initial_conditions(rng: np.random.Generator, n: int, near_pi: float = 0.05,
                              omega_max: float = 2.0, pos_max: float = 1.0,
                              vel_max: float = 1.0) -> dict:
    """Random initial errors (module docstring). Returns {'Q0' (n,3,3), 'angle_deg' (n,),
    'Omega0' (n,3) rad/s, 'db' (n,3) m, 'dv' (n,3) m/s}."""
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    k = int(round(near_pi * n))
    if k:
        axis = rng.standard_normal((k, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        ang = math.pi - np.radians(0.1) * rng.random(k)
        q[:k] = np.column_stack([np.cos(ang / 2), np.sin(ang / 2)[:, None] * axis])
    Q0 = _quat_to_matrix(q)
    angle = np.degrees(2.0 * np.arctan2(np.linalg.norm(q[:, 1:], axis=1), np.abs(q[:, 0])))
    return {'Q0': Q0, 'angle_deg': angle, 'Omega0': _ball(rng, n, omega_max),
            'db': _ball(rng, n, pos_max), 'dv': _ball(rng, n, vel_max)}


def initial_states(sc, ic: dict):
    """BatchState with R(0) = R_d(0) Q0, b(0) = b_d(0) + db, v(0) = v_d(0) + dv."""
    from ...core.fleet import BatchClosedLoop, BatchState

    n = ic['Q0'].shape[0]
    loop = BatchClosedLoop(sc, n)
    ref = loop.traj.sample(0.0)
    b0 = ref.b[None] + ic['db']
    v0 = ref.v[None] + ic['dv']
    R_d0 = loop.desired_attitude(b0, v0)
    return BatchState(R=R_d0 @ ic['Q0'], b=b0, v=v0, Omega=ic['Omega0'].copy())


def _stats(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {'count': 0}
    return {'count': int(x.size), 'min': float(x.min()), 'median': float(np.median(x)),
            'mean': float(x.mean()), 'p90': float(np.percentile(x, 90)),
            'p99': float(np.percentile(x, 99)), 'max': float(x.max())}


def run_law(sc, state0, law: str, lee_gains, phi_tol_deg: float, pos_tol: float,
            dwell: float, progress=None) -> dict:
    """Fly every sample with one law; per-vehicle arrays and the wall time."""
    from ...core.fleet import BatchClosedLoop

    loop = BatchClosedLoop(sc, state0.n, attitude=law, lee_gains=lee_gains)
    t0 = time.perf_counter()
    res = loop.run(state0, Phi_tol=math.radians(phi_tol_deg), pos_tol=pos_tol, progress=progress)
    wall = time.perf_counter() - t0
    tc = res.convergence_time()
    T = float(res.t[-1])
    conv = np.isfinite(tc) & (tc <= T - dwell + 1e-9)
    tc = np.where(conv, tc, np.nan)
    return {'res': res, 'conv': conv, 'tc': tc, 'wall_s': wall,
            'vehicle_steps_per_s': state0.n * len(res.t) / wall}


def summarise(law_out: dict, ic: dict, phi0_deg, top: int = 10) -> dict:
    """JSON-ready summary of one law's run."""
    res, conv, tc = law_out['res'], law_out['conv'], law_out['tc']
    below = phi0_deg < 179.0
    by_bin = []
    for lo, hi in zip(BINS_DEG[:-1], BINS_DEG[1:]):
        m = (phi0_deg >= lo) & (phi0_deg < hi)
        by_bin.append({'phi0_deg': [lo, min(hi, 180.0)], 'n': int(m.sum()),
                       'fraction_converged': float(conv[m].mean()) if m.any() else None,
                       'convergence_time_s': _stats(tc[m])})
    finite = tc[np.isfinite(tc)]
    edges = np.linspace(0.0, float(res.t[-1]), 41)
    counts, _ = np.histogram(finite, bins=edges)
    # worst: not converged first (largest final Φ), then the slowest
    key = np.where(conv, np.nan_to_num(tc), 1e6 + np.degrees(res.Phi_final))
    order = np.argsort(-key)[:top]
    worst = [{'index': int(i), 'phi0_deg': float(phi0_deg[i]),
              'omega0_rad_s': float(np.linalg.norm(ic['Omega0'][i])),
              'pos_err0_m': float(np.linalg.norm(ic['db'][i])),
              'vel_err0_m_s': float(np.linalg.norm(ic['dv'][i])),
              'converged': bool(conv[i]),
              'convergence_time_s': None if not conv[i] else float(tc[i]),
              'final_phi_deg': float(np.degrees(res.Phi_final[i])),
              'final_pos_err_m': float(res.pos_err_final[i]),
              'peak_torque_cmd_Nm': float(res.max_tau_cmd[i]),
              'diverged': bool(res.diverged[i])} for i in order]
    return {
        'fraction_converged': float(conv.mean()),
        'fraction_converged_phi0_below_179deg': float(conv[below].mean()) if below.any() else None,
        'n_diverged': int(res.diverged.sum()),
        'convergence_time_s': _stats(tc),
        'by_initial_error': by_bin,
        'histogram': {'edges_s': edges.tolist(), 'counts': counts.tolist()},
        'peak_torque_cmd_Nm': _stats(res.max_tau_cmd),
        'peak_thrust_cmd_N': _stats(res.max_f_cmd),
        'worst': worst,
        'wall_time_s': law_out['wall_s'],
        'vehicle_steps_per_s': law_out['vehicle_steps_per_s'],
    }


def write_plot(path, outs: dict, phi0_deg, horizon: float, title: str) -> Path:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = {'finite_time': 'finite-time (eq. 32)', 'lee': 'Lee et al. (matched)'}
    fig, axs = plt.subplots(2, 2, figsize=(11, 8))
    edges = np.linspace(0.0, horizon, 41)
    for j, (law, o) in enumerate(outs.items()):
        c = f'C{j}'
        axs[0, 0].hist(o['tc'][np.isfinite(o['tc'])], bins=edges, alpha=0.6, color=c,
                       label=f"{names[law]}: {100 * o['conv'].mean():.2f} % converge")
        ok = o['conv']
        axs[0, 1].scatter(phi0_deg[ok], o['tc'][ok], s=4, color=c, alpha=0.5, label=names[law])
        axs[0, 1].scatter(phi0_deg[~ok], np.full((~ok).sum(), horizon), s=14, color=c,
                          marker='x')
        centers, frac = [], []
        ed = np.linspace(0.0, 180.0, 19)
        for lo, hi in zip(ed[:-1], ed[1:]):
            m = (phi0_deg >= lo) & (phi0_deg < hi + (1e-9 if hi == 180.0 else 0.0))
            if m.any():
                centers.append(0.5 * (lo + hi))
                frac.append(o['conv'][m].mean())
        axs[1, 0].plot(centers, frac, 'o-', color=c, label=names[law])
        res = o['res']
        axs[1, 1].scatter(phi0_deg, res.max_tau_cmd, s=3, color=c, alpha=0.4, label=names[law])
    axs[0, 0].set(xlabel='convergence time t_c [s]', ylabel='samples',
                  title='distribution of convergence times')
    axs[0, 1].set(xlabel='initial attitude error Φ(0) [deg]', ylabel='t_c [s] (x: not converged)',
                  title='convergence time vs initial error')
    axs[1, 0].set(xlabel='Φ(0) [deg]', ylabel='fraction converged', ylim=(-0.02, 1.02),
                  title='fraction converged by initial error')
    axs[1, 1].set(xlabel='Φ(0) [deg]', ylabel='peak commanded |τ| [N m]', yscale='log',
                  title='peak commanded torque')
    for ax in axs.flat:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_study(n: int, seed: int, horizon: float = 10.0, config=DEFAULT_CONFIG,
              reference: str = 'hover', c_tauf: float | None = 0.016, near_pi: float = 0.05,
              omega_max: float = 2.0, pos_max: float = 1.0, vel_max: float = 1.0,
              phi_tol_deg: float = 1.0, pos_tol: float = 0.05, dwell: float = 1.0,
              progress: bool | None = None, motor_time_constant: float | None = None):
    """The whole study; returns (summary dict, per-law raw outputs, Φ(0) in degrees)."""
    sc = study_scenario(config, reference, c_tauf, horizon, motor_time_constant)
    rng = np.random.default_rng(seed)
    ic = sample_initial_conditions(rng, n, near_pi, omega_max, pos_max, vel_max)
    state0 = initial_states(sc, ic)
    lee_gains, match = matched_lee_gains(sc)
    outs = {}
    for law in LAWS:
        bar = ProgressBar(f'qgc-doa {law:11s}', enabled=progress)
        outs[law] = run_law(sc, state0, law, lee_gains, phi_tol_deg, pos_tol, dwell, bar)
    phi0 = np.degrees(outs['finite_time']['res'].Phi0)
    summary = {
        'config': str(config), 'reference': reference, 'n': n, 'seed': seed,
        'horizon_s': horizon, 'h_s': sc.sim.h, 'c_tauf_m': sc.vehicle.rotor.c_tauf,
        'actuators': sc.vehicle.actuators, 'motor_time_constant_s': sc.vehicle.motor_time_constant,
        'sampling': {'near_pi_fraction': near_pi, 'omega_max_rad_s': omega_max,
                     'pos_max_m': pos_max, 'vel_max_m_s': vel_max},
        'criterion': {'phi_tol_deg': phi_tol_deg, 'pos_tol_m': pos_tol, 'dwell_s': dwell},
        'finite_time_gains': {'K': list(sc.attitude.K),
                              'L_Omega_diag': np.diag(sc.attitude.L_Omega).tolist(),
                              'k_p': sc.attitude.k_p, 'kappa': sc.attitude.kappa,
                              'p': sc.attitude.p, 'eps': sc.attitude.eps},
        'lee_gains_matched': match,
        'initial_error_deg': _stats(phi0),
        'laws': {law: summarise(o, ic, phi0) for law, o in outs.items()},
    }
    return summary, outs, phi0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='qgc-doa', description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=10000, help='number of samples (default 10000)')
    ap.add_argument('--seed', type=int, default=0, help='seed of the numpy Generator')
    ap.add_argument('--out', required=True, help='output directory (doa.json, doa.png)')
    ap.add_argument('--horizon', type=float, default=10.0, help='simulated time T, s')
    ap.add_argument('--config', default=str(DEFAULT_CONFIG), help='scenario YAML (gains, vehicle)')
    ap.add_argument('--reference', choices=('hover', 'helix'), default='hover')
    ap.add_argument('--c-tauf', type=float, default=0.016,
                    help='rotor torque-to-thrust ratio, m (default 0.016; <= 0: keep the config)')
    ap.add_argument('--motor-time-constant', type=float, default=None,
                    help="rotors' motor time constant tau_m, s (default: the config's)")
    ap.add_argument('--near-pi', type=float, default=0.05,
                    help='fraction of samples with an error within 0.1 deg of 180 deg')
    ap.add_argument('--omega-max', type=float, default=2.0, help='|Omega(0)| bound, rad/s')
    ap.add_argument('--pos-max', type=float, default=1.0, help='|b(0) - b_d(0)| bound, m')
    ap.add_argument('--vel-max', type=float, default=1.0, help='|v(0) - v_d(0)| bound, m/s')
    ap.add_argument('--phi-tol', type=float, default=1.0, help='attitude tolerance, deg')
    ap.add_argument('--pos-tol', type=float, default=0.05, help='position tolerance, m')
    ap.add_argument('--dwell', type=float, default=1.0,
                    help='converged at least this long before the end of the horizon, s')
    ap.add_argument('--progress', action='store_true', help='progress bar even without a tty')
    args = ap.parse_args(argv)
    if args.n < 1 or not args.horizon > args.dwell:
        print('qgc-doa: need --n >= 1 and --horizon > --dwell', file=sys.stderr)
        return 2
    from ...core.params import ParameterError
    try:
        summary, outs, phi0 = run_study(
            args.n, args.seed, args.horizon, args.config, args.reference,
            args.c_tauf if args.c_tauf > 0 else None, args.near_pi, args.omega_max,
            args.pos_max, args.vel_max, args.phi_tol, args.pos_tol, args.dwell,
            True if args.progress else None, args.motor_time_constant)
    except (ParameterError, ValueError) as exc:
        print(f'qgc-doa: {exc}', file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'doa.json').write_text(json.dumps(summary, indent=2) + '\n')
    title = (f"{summary['reference']} reference, N = {args.n}, seed {args.seed}, T = "
             f"{args.horizon} s, c_tauf = {summary['c_tauf_m']} m, tau_m = "
             f"{1e3 * summary['motor_time_constant_s']:g} ms; converged: Φ < "
             f"{args.phi_tol}°, |b̃| < {args.pos_tol} m for the last {args.dwell} s or more")
    write_plot(out / 'doa.png', outs, phi0, args.horizon, title)
    for law, s in summary['laws'].items():
        ct = s['convergence_time_s']
        print(f"{law:11s} converged {100 * s['fraction_converged']:.2f} % "
              f"(Φ0 < 179°: {100 * (s['fraction_converged_phi0_below_179deg'] or 0):.2f} %), "
              f"t_c median {ct.get('median', float('nan')):.2f} s, p99 "
              f"{ct.get('p99', float('nan')):.2f} s, max {ct.get('max', float('nan')):.2f} s, "
              f"{s['vehicle_steps_per_s']:.3g} vehicle-steps/s")
    print(f'qgc-doa: wrote {out}/doa.json, {out}/doa.png')
    return 0


if __name__ == '__main__':
    sys.exit(main())
