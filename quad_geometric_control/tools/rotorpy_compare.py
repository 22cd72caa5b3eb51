"""Per-step cost of rotorpy's SE(3) controller and multirotor next to ours (``qgc-bench``).

``python -m quad_geometric_control.tools.rotorpy_compare [--steps 500] [--json]``

Optional: needs rotorpy (``pip install -r requirements-bench.txt``); without it
:func:`compare` returns ``None`` and qgc-bench prints one "skipped" line.

Both loops fly a helix at 100 Hz (h = 0.01 s) for the same number of steps, starting on
the reference, and time each step with ``perf_counter_ns`` (medians):

* **rotorpy** (public API only, our glue): ``SE3Control(quad_params).update(t, state,
  flat_output)`` (Lee et al. 2010 geometric SE(3) tracking, rotor speeds out) and
  ``Multirotor(quad_params).step(state, control, h)`` (rotor dynamics, drag, and
  scipy ``solve_ivp`` RK45 over the step, quaternion renormalised), with rotorpy's
  Hummingbird parameters (0.5 kg). rotorpy's world frame has z up and quaternions
  [x, y, z, w]; the helix is the paper's, b_d(t) = [0.4 sin πt, 0.6 cos πt, 1 + 0.4 t] m
  (climbing), heading 0, its derivatives exact (written here in rotorpy's flat-output keys).
* **ours**: the paper's helix scenario (config/paper_helix.yaml: m = 4.34 kg, NED, from its
  initial state 1.2 m off the reference, as in the paper) with the implicit LGVI,
  ``Stages.control`` (guidance sample + eq. 17–21 + eq. 32 + eq. 44, fast path) and
  ``LGVI.step`` (eq. 45).

The vehicles and gains differ, so the tracking errors printed alongside only show that
both loops fly the course; the figure compared is time per closed-loop step.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..configs import config_path

__all__ = ['rotorpy_available', 'helix_flat_output', 'rotorpy_step_cost', 'ours_step_cost',
           'compare']

H = 0.01  # s, 100 Hz
_RX, _RY, _W, _CLIMB, _Z0 = 0.4, 0.6, math.pi, 0.4, 1.0


def rotorpy_available() -> bool:
    try:
        import rotorpy.controllers.quadrotor_control  # noqa: F401
        import rotorpy.vehicles.multirotor  # noqa: F401
    except ImportError:
        return False
    return True


def helix_flat_output(t: float) -> dict:
    """The paper's helix in rotorpy's frame (z up, climbing) as rotorpy's flat output:
    x, x_dot, x_ddot, x_dddot, x_ddddot (m, m/s, …, m/s⁴), yaw, yaw_dot, yaw_ddot (rad…)."""
    sn, cs = math.sin(_W * t), math.cos(_W * t)
    w2, w3, w4 = _W ** 2, _W ** 3, _W ** 4
    return {'x': np.array([_RX * sn, _RY * cs, _Z0 + _CLIMB * t]),
            'x_dot': np.array([_RX * _W * cs, -_RY * _W * sn, _CLIMB]),
            'x_ddot': np.array([-_RX * w2 * sn, -_RY * w2 * cs, 0.0]),
            'x_dddot': np.array([-_RX * w3 * cs, _RY * w3 * sn, 0.0]),
            'x_ddddot': np.array([_RX * w4 * sn, _RY * w4 * cs, 0.0]),
            'yaw': 0.0, 'yaw_dot': 0.0, 'yaw_ddot': 0.0}


def rotorpy_step_cost(steps: int) -> dict:
    """rotorpy's SE3Control + Multirotor for ``steps`` steps of h = 0.01 s on the helix.

    Returns median µs per step of the whole loop (reference + controller + vehicle), of the
    controller (reference sample included) and of ``Multirotor.step``, and the RMS position
    error (m) over the run."""
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor
    ref0 = helix_flat_output(0.0)
    hover = math.sqrt(quad_params['mass'] * 9.81 / (4 * quad_params['k_eta']))  # rad/s
    state = {'x': ref0['x'].copy(), 'v': ref0['x_dot'].copy(),
             'q': np.array([0.0, 0.0, 0.0, 1.0]), 'w': np.zeros(3), 'wind': np.zeros(3),
             'rotor_speeds': np.full(4, hover)}
    vehicle = Multirotor(quad_params, initial_state=state, control_abstraction='cmd_motor_speeds')
    controller = SE3Control(quad_params)
    clk = time.perf_counter_ns
    ctl, veh, err2 = [], [], 0.0
    for k in range(steps):
        t = k * H
        t0 = clk()
        flat = helix_flat_output(t)
        cmd = controller.update(t, state, flat)
        t1 = clk()
        state = vehicle.step(state, cmd, H)
        t2 = clk()
        ctl.append(t1 - t0)
        veh.append(t2 - t1)
        err2 += float(np.sum((state['x'] - helix_flat_output(t + H)['x']) ** 2))
    ctl, veh = np.array(ctl) / 1e3, np.array(veh) / 1e3
    return {'step_us': float(np.median(ctl + veh)), 'controller_us': float(np.median(ctl)),
            'plant_us': float(np.median(veh)), 'rms_pos_err_m': math.sqrt(err2 / steps)}


def ours_step_cost(steps: int, scenario: str | None = None) -> dict:
    """Our fast stages + implicit LGVI for ``steps`` steps of the paper's helix at h = 0.01 s;
    the same figures as :func:`rotorpy_step_cost`."""
    from ..core.closed_loop import build_stages, initial_state
    from ..core.params import load_scenario
    path = scenario or config_path('paper_helix.yaml')
    sc = load_scenario(path)
    sc = replace(sc, sim=replace(sc.sim, h=H, integrator='implicit'))
    st = build_stages(sc)
    state = initial_state(sc)
    clk = time.perf_counter_ns
    ctl, veh, err2 = [], [], 0.0
    for k in range(steps):
        state = replace(state, t=k * H)
        t0 = clk()
        _, _, _, _, mix = st.control(state)
        t1 = clk()
        state = st.plant.step(state, mix.f, mix.tau)
        t2 = clk()
        ctl.append(t1 - t0)
        veh.append(t2 - t1)
        err2 += float(np.sum((state.b - st.trajectory.sample(state.t).b) ** 2))
    ctl, veh = np.array(ctl) / 1e3, np.array(veh) / 1e3
    return {'step_us': float(np.median(ctl + veh)), 'controller_us': float(np.median(ctl)),
            'plant_us': float(np.median(veh)), 'rms_pos_err_m': math.sqrt(err2 / steps)}


def compare(steps: int = 500, scenario: str | None = None) -> dict | None:
    """Both loops, interleaved twice (best of two runs each, so that both see the same
    load); None when rotorpy is not installed. Keys: ``rotorpy_*``, ``ours_*`` (µs per
    step, RMS error) and ``rotorpy_over_ours_step`` (ratio of the closed-loop steps)."""
    if not rotorpy_available():
        return None
    runs = {'rotorpy': [], 'ours': []}
    for _ in range(2):
        runs['rotorpy'].append(rotorpy_step_cost(steps))
        runs['ours'].append(ours_step_cost(steps, scenario))
    out = {'steps': steps, 'h_s': H}
    for who, rs in runs.items():
        best = min(rs, key=lambda r: r['step_us'])
        out.update({f'{who}_{k}': v for k, v in best.items()})
    out['rotorpy_over_ours_step'] = out['rotorpy_step_us'] / out['ours_step_us']
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='rotorpy_compare', description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=500, help='steps of h = 0.01 s (default 500)')
    ap.add_argument('--json', action='store_true', help='one JSON object on the last line')
    args = ap.parse_args(argv)
    res = compare(args.steps)
    if res is None:
        print('rotorpy comparison skipped: pip install -r requirements-bench.txt')
        return 0
    for k, v in res.items():
        print(f'{k:28s} {round(v, 4)}')
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == '__main__':
    sys.exit(main())
