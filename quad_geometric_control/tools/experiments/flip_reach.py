"""How close can *any* controller keep a vehicle flipped at rest? A feasibility check.

``python -m quad_geometric_control.tools.experiments.flip_reach [--tilt 120] [--trials 3]``

The motor-lag sweep (motor_lag.py) asks for a peak position error ≤ 1.5 × the initial 1 m
from starts tilted up to 120° at rest. Its worst 120° start (rolled 120° about e1, 1 m east
of the hover point) needs a roll of ~160° to the attitude the position law asks for, and the
thrust helps only once the body is back within 90° of upright. This script searches for the
best manoeuvre with no controller in the way: the paper's vehicle (m, J₁₁, D, k_f, rotor band
[ω_min, ω_max]) in the roll plane (east y, down z, roll θ; plus layout: rotors 2 and 4 give
the roll torque D (f₄ − f₂), rotors 1 and 3 thrust only), instantaneous rotors, the rotor
thrusts piecewise constant over ``intervals`` steps of a horizon ``horizon_s``. SLSQP
minimises the peak ‖b − b_d‖ subject to ending at rest, level, from ``trials`` random
starting guesses. A manoeuvre it returns is a constructive upper bound on the smallest
possible peak (re-simulated by :func:`simulate`); it is not a proof that nothing does better.
"""
from __future__ import annotations

import argparse
import functools
import math

import numpy as np

from ...core.params import load_scenario

#: sub-steps per interval of the explicit (semi-implicit Euler) integration
SUBSTEPS = 10


def vehicle(scenario: str = 'waypoint_flight.yaml') -> dict:
    """The roll-plane constants of ``scenario``'s vehicle."""
    from ...configs import config_path
    sc = load_scenario(config_path(scenario))
    v = sc.vehicle
    return {'m': float(v.mass), 'g': float(v.g), 'J': float(np.asarray(v.J)[0, 0]),
            'D': float(v.rotor.D), 'f_min': float(v.rotor.k_f * v.rotor.omega_min ** 2),
            'f_max': float(v.rotor.k_f * v.rotor.omega_max ** 2)}


def simulate(u, veh: dict, tilt_rad: float, horizon_s: float, offset_m: float = 1.0):
    """States (intervals, 6) = (y, z, v_y, v_z, θ, θ̇) at the end of each interval, from
    (offset_m, 0) at rest rolled ``tilt_rad``; ``u`` (intervals × 3) the thrusts of rotor 2,
    rotor 4 and the pair 1 + 3, N. Body b3 = (−sin θ, cos θ) in (y, z); the rotor force is
    −F b3 (NED, z down)."""
    u = np.asarray(u, float).reshape(-1, 3)
    m, g, J, D = veh['m'], veh['g'], veh['J'], veh['D']
    h = horizon_s / len(u) / SUBSTEPS
    y, z, vy, vz, th, w = offset_m, 0.0, 0.0, 0.0, tilt_rad, 0.0
    out = np.empty((len(u), 6))
    for k, (f2, f4, f13) in enumerate(u):
        F, tau = f2 + f4 + f13, D * (f4 - f2)
        for _ in range(SUBSTEPS):
            vy += F * math.sin(th) / m * h
            vz += (g - F * math.cos(th) / m) * h
            y += vy * h
            z += vz * h
            w += tau / J * h
            th += w * h
        out[k] = (y, z, vy, vz, th, w)
    return out


def best_flip(tilt_deg: float = 120.0, horizon_s: float = 1.6, intervals: int = 32,
              trials: int = 3, seed: int = 0, scenario: str = 'waypoint_flight.yaml',
              maxiter: int = 400) -> dict:
    """The best manoeuvre found: {'peak_m', 'u', 'states', 'success'} (module docstring)."""
    from scipy.optimize import minimize
    veh = vehicle(scenario)
    th0 = math.radians(tilt_deg)
    lo = np.tile([veh['f_min'], veh['f_min'], 2 * veh['f_min']], intervals)
    hi = np.tile([veh['f_max'], veh['f_max'], 2 * veh['f_max']], intervals)

    # SLSQP asks both constraints (and their finite-difference Jacobians) at the same
    # points: simulate each point once
    @functools.lru_cache(maxsize=8 * (3 * intervals + 2))
    def states(key: bytes):
        return simulate(np.frombuffer(key)[:-1], veh, th0, horizon_s)

    def errors(x):
        s = states(np.asarray(x, float).tobytes())
        return np.hypot(s[:, 0], s[:, 1])

    cons = [{'type': 'ineq', 'fun': lambda x: x[-1] - errors(x)},            # peak ≥ every error
            {'type': 'eq', 'fun': lambda x: states(np.asarray(x, float).tobytes())[-1, 2:]}]
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(trials):
        x0 = np.append(rng.uniform(lo, hi), 3.0)
        r = minimize(lambda x: x[-1], x0, method='SLSQP', constraints=cons,
                     bounds=list(zip(lo, hi)) + [(0.0, 100.0)],
                     options={'maxiter': maxiter, 'ftol': 1e-6})
        if not r.success:
            continue
        peak = float(errors(r.x).max())
        if best is None or peak < best['peak_m']:
            best = {'peak_m': peak, 'u': r.x[:-1].reshape(-1, 3),
                    'states': simulate(r.x[:-1], veh, th0, horizon_s), 'success': True}
    return best or {'peak_m': math.inf, 'u': None, 'states': None, 'success': False}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--tilt', type=float, default=120.0, help='start roll, deg (at rest)')
    ap.add_argument('--horizon', type=float, default=1.6, help='manoeuvre length, s')
    ap.add_argument('--trials', type=int, default=3, help='random starting guesses')
    args = ap.parse_args(argv)
    r = best_flip(args.tilt, args.horizon, trials=args.trials)
    if not r['success']:
        print('flip_reach: no feasible manoeuvre found (try more --trials or a longer --horizon)')
        return 1
    print(f"flip_reach: rolled {args.tilt:g} deg at rest, 1 m east of the hover point: a "
          f"manoeuvre with peak error {r['peak_m']:.3f} m exists "
          f"(ends {np.round(r['states'][-1, :2], 3)} m from the point, at rest and level)")
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
