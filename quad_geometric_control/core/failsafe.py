"""Safe inputs for a stage whose upstream has gone quiet (the chain's input watchdogs).

When the plant's time moves on and a stage's second input does not (guidance stalled or
gone, position control gone), the stage does not wait for it: it computes from the input
below instead, and says so. These are our additions; the paper has no failure handling.

* :func:`hold_reference` — position control without a reference: the last reference's
  position and heading as a hover point (v_d = a_d = jerk = snap = 0), so eq. (17)–(21)
  bring the vehicle to rest there.
* :func:`level_target` — attitude control without an attitude target: level attitude at
  the current heading, Ω_d = Ω̇_d = 0, φ̄_c = m g e3 (the thrust of hover). Without the
  position loop nothing holds the position; the vehicle stays level and keeps roughly
  its vertical speed, which is as much as the attitude stage alone can do.
* :func:`plant_divergence` — the simulator's check that its vehicle is still in an
  envelope worth simulating (a chain that stopped commanding, or a bad command, can
  send it away): a run that leaves it ends with a clear reason instead of integrating
  until the LGVI's Newton solve fails.
"""
from __future__ import annotations

import math

import numpy as np

from .types import AttitudeTarget, FlatOutput

_E3 = np.array([0.0, 0.0, 1.0])


def hold_reference(last: FlatOutput, t: float) -> FlatOutput:
    """The hover point of the last reference sample at time ``t`` (NED): b_d = last.b,
    heading last.yaw, every derivative zero."""
    z = np.zeros(3)
    return FlatOutput(t=t, b=np.array(last.b, dtype=float), v=z, a=z, j=z, s=z,
                      yaw=last.yaw, yaw_rate=0.0, yaw_acc=0.0)


def level_target(R, mass: float, g: float, t: float) -> AttitudeTarget:
    """Level attitude at the heading of ``R`` (body FRD → NED): R_d = R_z(ψ) with ψ the
    heading of the body x axis projected on the horizontal plane (0 if it is vertical),
    Ω_d = Ω̇_d = 0, φ̄_c = m g e3 (N, NED), f = m g."""
    R = np.asarray(R, dtype=float)
    psi = math.atan2(R[1, 0], R[0, 0]) if math.hypot(R[0, 0], R[1, 0]) > 1e-9 else 0.0
    c, s = math.cos(psi), math.sin(psi)
    R_d = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    z = np.zeros(3)
    return AttitudeTarget(R_d=R_d, Omega_d=z, dOmega_d=z, phi_c=mass * g * _E3,
                          f=mass * g, t=t)


def plant_divergence(state, max_distance_m: float, max_speed_mps: float,
                     max_rate_radps: float) -> str | None:
    """Why the plant ``state`` (NED position b, velocity v, FRD body rate Ω) has left the
    envelope — a non-finite state, ‖b‖ > ``max_distance_m`` from the origin, ‖v‖ >
    ``max_speed_mps``, ‖Ω‖ > ``max_rate_radps`` — or None while it is inside."""
    b, v, w = (np.asarray(x, dtype=float) for x in (state.b, state.v, state.Omega))
    if not (np.all(np.isfinite(b)) and np.all(np.isfinite(v)) and np.all(np.isfinite(w))
            and np.all(np.isfinite(state.R))):
        return 'the state is not finite'
    for what, x, limit, name, unit in (
            ('is', float(np.linalg.norm(b)), max_distance_m, 'max_distance', 'm from the '
             'origin'),
            ('moves at', float(np.linalg.norm(v)), max_speed_mps, 'max_speed', 'm/s'),
            ('turns at', float(np.linalg.norm(w)), max_rate_radps, 'max_rate', 'rad/s')):
        if x > limit:
            return (f'the vehicle {what} {x:.4g} {unit}, beyond divergence.{name} = '
                    f'{limit:g}')
    return None
