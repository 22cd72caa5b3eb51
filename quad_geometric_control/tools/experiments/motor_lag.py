"""Motor-lag sweep: do the tuned gain sets survive the rotors' first-order lag?

Every gain set of :data:`CONFIGS` is flown on the rotor plant (core/plant: speed band,
exact first-order motor lag τ_m, ``vehicle.motor_time_constant``) for each τ_m of
:data:`TAUS_S`, from starts :data:`OFFSET_M` off the reference's start point and tilted
:data:`TILTS_DEG` (at rest: v = 0, Ω = 0). One start set per tilt θ: the offset along each
of the 6 axis and 8 diagonal directions (NED), each with R(0) = exp(θ â) for a ∈ {±e1, ±e2}
(a horizontal axis: the body's b3 is θ from the vertical) — 56 starts, all flown at once by
the batch fleet (core/fleet.py).

Per (gain set, tilt, τ_m), the worst start: peak ‖b − b_d‖ over the run against its
initial value (the requirement: ≤ :data:`PEAK_RATIO_MAX` ×), max Φ for t ≥
:data:`PHI_AFTER_S` (requirement: < :data:`PHI_MAX_DEG`), final ‖b − b_d‖, and whether a
vehicle diverged (non-finite, or a failed LGVI solve). ``qgc-robustness --motor-lag``
writes the table (:func:`markdown_table`) and the numbers.

:func:`gain_search` (``qgc-robustness --motor-lag --search-tilt θ``) asks whether *any* gain
set of the attitude law (eq. 32: κ, k_p, L_Ω) and the position loop (eq. 17: P, L_v) meets
one cell: it flies :data:`SEARCH_SPACE`'s random sets (log-uniform where a range spans a
decade or more) from that tilt's 56 starts with one τ_m, and returns them best first.
"""
from __future__ import annotations

import math

import numpy as np

#: gain sets swept (package config/ names)
CONFIGS = ('helix_tuned.yaml', 'waypoint_flight.yaml', 'waypoint_flight_lag.yaml')
#: motor time constants, s
TAUS_S = (0.0, 0.02, 0.05)
#: start tilts, deg
TILTS_DEG = (30.0, 60.0, 120.0)
#: start offset from the reference's start point, m
OFFSET_M = 1.0
#: requirements: peak position error ≤ ratio × initial; Φ < PHI_MAX_DEG for t ≥ PHI_AFTER_S
PEAK_RATIO_MAX = 1.5
PHI_AFTER_S = 3.0
PHI_MAX_DEG = 1.0


def directions() -> np.ndarray:
    """(14, 3) unit offsets: ±e_i and the 8 diagonals (±1, ±1, ±1)/√3."""
    axes = np.vstack([np.eye(3), -np.eye(3)])
    diag = np.array([[x, y, z] for x in (1, -1) for y in (1, -1) for z in (1, -1)],
                    float) / math.sqrt(3.0)
    return np.vstack([axes, diag])


def start_states(sc, tilt_deg: float, offset_m: float = OFFSET_M):
    """BatchState of the 56 starts of one tilt (module docstring) for scenario ``sc``."""
    from ...core.fleet import BatchState
    from ...core.so3 import exp_so3
    from ...core.trajectory import trajectory_from_config
    b_d0 = np.asarray(trajectory_from_config(sc.trajectory).sample(0.0).b, float)
    th = math.radians(tilt_deg)
    tilt_axes = (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]),
                 np.array([-1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]))
    R, b = [], []
    for d in directions():
        for a in tilt_axes:
            R.append(exp_so3(th * a))
            b.append(b_d0 + offset_m * d)
    n = len(R)
    return BatchState(R=np.array(R), b=np.array(b), v=np.zeros((n, 3)),
                      Omega=np.zeros((n, 3)))


def config_groups(config: str, cfg_dir=None) -> dict:
    """``config``'s validated parameter groups (a package config name, or a file in
    ``cfg_dir``)."""
    from ...configs import config_path
    from ...core.params import read_param_file, validated_groups
    path = config_path(config) if cfg_dir is None else cfg_dir / config
    return validated_groups(read_param_file(path))


def lag_case(groups: dict, tau_m: float, overrides=None, name: str = 'case'):
    """The scenario of ``groups`` on rotors with motor time constant ``tau_m`` s, and
    ``overrides`` (dotted parameter names) on top."""
    from .robustness_report import case_scenario
    return case_scenario(groups, {'vehicle.actuators': 'rotors',
                                  'vehicle.motor_time_constant': float(tau_m),
                                  **(overrides or {})}, name=name)


def lag_scenario(config: str, tau_m: float, cfg_dir=None):
    """``config`` (a package config name) on rotors with motor time constant ``tau_m`` s."""
    return lag_case(config_groups(config, cfg_dir), tau_m, name=f'{config}-tau{tau_m:g}')


def fly(sc, state0) -> dict:
    """Fly the starts ``state0``; the worst start's metrics (module docstring)."""
    from ...core.fleet import BatchClosedLoop
    res = BatchClosedLoop(sc, state0.n).run(state0, log_fields=('pos_err', 'Phi'))
    e = np.linalg.norm(res.log['pos_err'], axis=2)          # (steps + 1, N)
    phi = np.degrees(res.log['Phi'])
    late = res.t >= PHI_AFTER_S - 1e-9
    ok = ~res.diverged
    ratio = e.max(axis=0) / e[0]
    return {'peak_ratio': float(np.max(ratio[ok])) if ok.any() else math.inf,
            'peak_m': float(np.max(e.max(axis=0)[ok])) if ok.any() else math.inf,
            'phi_after_deg': float(np.max(phi[late][:, ok])) if ok.any() else math.inf,
            'final_m': float(np.max(e[-1][ok])) if ok.any() else math.inf,
            'diverged': int(res.diverged.sum()), 'starts': int(state0.n),
            'horizon_s': float(res.t[-1])}


def passes(row: dict) -> bool:
    """The requirement on one (gain set, tilt, τ_m) row."""
    return (row['diverged'] == 0 and row['peak_ratio'] <= PEAK_RATIO_MAX
            and row['phi_after_deg'] < PHI_MAX_DEG)


def sweep(configs=CONFIGS, taus=TAUS_S, tilts=TILTS_DEG, progress=None, cfg_dir=None):
    """Every (config, tilt, τ_m): a list of rows (dicts with config, tilt_deg, tau_m_s and
    the metrics of :func:`fly`, plus 'pass')."""
    rows = []
    total, k = len(configs) * len(taus) * len(tilts), 0
    for cfg in configs:
        for tau in taus:
            sc = lag_scenario(cfg, tau, cfg_dir)
            for tilt in tilts:
                if progress is not None:
                    progress(k, total, f'{cfg} tau {1e3 * tau:g} ms tilt {tilt:g}')
                row = {'config': cfg, 'tilt_deg': float(tilt), 'tau_m_s': float(tau),
                       **fly(sc, start_states(sc, tilt))}
                row['pass'] = passes(row)
                rows.append(row)
                k += 1
    if progress is not None:
        progress(total, total, 'done')
    return rows


#: gain_search's ranges: name -> (low, high, log-uniform?); L_Omega_xy / L_Omega_z are the
#: roll/pitch and yaw entries of L_Ω, P and L_v are isotropic
SEARCH_SPACE = {'kappa': (0.1, 3.0, True), 'k_p': (1.0, 60.0, True),
                'L_Omega_xy': (0.5, 15.0, True), 'L_Omega_z': (1.0, 10.0, True),
                'P': (5.0, 40.0, False), 'L_v': (5.0, 30.0, False)}


def search_overrides(gains: dict) -> dict:
    """Scenario overrides (dotted parameter names) of one :data:`SEARCH_SPACE` point."""
    return {'kappa': gains['kappa'], 'k_p': gains['k_p'],
            'L_Omega_diag': [gains['L_Omega_xy'], gains['L_Omega_xy'], gains['L_Omega_z']],
            'P_diag': [gains['P']] * 3, 'L_v_diag': [gains['L_v']] * 3}


def gain_search(config: str = 'waypoint_flight_lag.yaml', tau_m: float = 0.0,
                tilt_deg: float = 120.0, samples: int = 100, seed: int = 1,
                progress=None, cfg_dir=None) -> list[dict]:
    """``samples`` random gain sets (:data:`SEARCH_SPACE`, ``numpy`` seed ``seed``) on
    ``config``'s scenario with motor lag ``tau_m``, each flown from the ``tilt_deg`` starts:
    rows of the gains and :func:`fly`'s metrics (plus 'pass'), best (smallest peak ratio)
    first. A set whose run raises is a row with 'error' and an infinite peak ratio."""
    groups = config_groups(config, cfg_dir)
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(samples):
        gains = {}
        for name, (lo, hi, log) in SEARCH_SPACE.items():
            gains[name] = float(math.exp(rng.uniform(math.log(lo), math.log(hi))) if log
                                else rng.uniform(lo, hi))
        if progress is not None:
            progress(k, samples, f'{config} tau {1e3 * tau_m:g} ms tilt {tilt_deg:g}')
        row = {'config': config, 'tilt_deg': float(tilt_deg), 'tau_m_s': float(tau_m),
               'gains': gains}
        try:
            sc = lag_case(groups, tau_m, search_overrides(gains), name=f'search-{k}')
            row.update(fly(sc, start_states(sc, tilt_deg)))
            row['pass'] = passes(row)
        except (ValueError, FloatingPointError, RuntimeError, np.linalg.LinAlgError) as exc:
            row.update(peak_ratio=math.inf, error=f'{type(exc).__name__}: {exc}', diverged=-1)
            row['pass'] = False
        rows.append(row)
    if progress is not None:
        progress(samples, samples, 'done')
    return sorted(rows, key=lambda r: r['peak_ratio'])


def markdown_table(rows) -> str:
    """Rows: config × start tilt; columns: τ_m; cells: peak excursion (× initial), Φ after
    3 s (max, deg), final error (max, m); **fail** where the requirement does not hold."""
    taus = sorted({r['tau_m_s'] for r in rows})
    head = ('| gain set | start (1 m off, at rest) | '
            + ' | '.join(f'τ_m = {1e3 * t:g} ms' for t in taus) + ' |\n'
            + '|---|---|' + '---|' * len(taus) + '\n')
    lines = []
    for cfg in dict.fromkeys(r['config'] for r in rows):
        for tilt in sorted({r['tilt_deg'] for r in rows if r['config'] == cfg}):
            cells = []
            for t in taus:
                r = next(x for x in rows if x['config'] == cfg and x['tilt_deg'] == tilt
                         and x['tau_m_s'] == t)
                if r['diverged'] == r['starts']:
                    cells.append('**diverged**')
                    continue
                cell = (f"{r['peak_ratio']:.2f}×, {r['phi_after_deg']:.2g}°, "
                        f"{r['final_m']:.2g} m")
                if r['diverged']:
                    cell += f" ({r['diverged']} diverged)"
                cells.append(cell if r['pass'] else f'**fail** {cell}')
            lines.append(f"| {cfg.removesuffix('.yaml')} | tilted {tilt:g}° | "
                         + ' | '.join(cells) + ' |')
    return head + '\n'.join(lines) + '\n'
