"""Flight metrics shared by ``qgc-sim``, ``qgc-bringup`` and ``qgc-analyze`` (DESIGN §8).

All inputs are per-sample arrays in the core frame (NED/FRD, SI), sampled at the control
instants t_0 … t_N (N = steps; the command at t_N is computed but never integrated).

Keys (exactly as DESIGN.md §8 defines them):

* ``max_thrust_N`` — max commanded thrust f (eq. 18 output, before the mixer).
* ``max_torque_Nm`` — max ‖τ‖ of the commanded torque (eq. 32 output).
* ``final_position_error_m`` — ‖b − b_d‖ at the last sample.
* ``rms_position_error_m`` — RMS of ‖b − b_d‖ over the last half of the run (t ≥ T/2).
* ``max_attitude_error_after_transient_deg`` — max Φ for t ≥ ``transient_s`` (reported;
  min(1 s, T/2)).
* ``t_position_1cm_s`` / ``t_attitude_0p1deg_s`` — first time after which ‖b̃‖ < 1 cm /
  Φ < 0.1° for the rest of the run (null if never).
* ``min_rotor_speed_sq`` / ``max_rotor_speed_sq`` — extremes of ω̄² = K⁻¹[f, τ] (eq. 44
  applied to the command, before saturation; negative means infeasible).
* ``steps``, ``h_s``, ``T_s``.

Extra keys: applied thrust/torque extremes (what the plant's actuators produced: the
command itself with ideal actuators), RMS/max attitude and angular-velocity errors, and the
mixer's feasibility:

* ``infeasible_mix_fraction`` / ``infeasible_mix_fraction_after_transient`` — fraction of
  samples (all; t ≥ ``transient_s``) whose eq. (44) command K⁻¹[f, τ] leaves the rotors'
  band [ω_min², ω_max²]: what the mixer had to change. With ``vehicle.actuators: rotors``
  the rotors got the changed command; with ``ideal`` nothing was clipped, this counts what
  real rotors could not have flown.
* ``saturated_fraction`` — the same samples under their rotor-side name;
  ``infeasible_rotor_fraction`` — those asking for some ω̄² < 0 (a rotor turning backwards).
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

REQUIRED_KEYS = (
    'max_thrust_N', 'max_torque_Nm', 'final_position_error_m', 'rms_position_error_m',
    'max_attitude_error_after_transient_deg', 't_position_1cm_s', 't_attitude_0p1deg_s',
    'min_rotor_speed_sq', 'max_rotor_speed_sq', 'steps', 'h_s', 'T_s',
)


def settle_time(t, err, threshold):
    """First time after which ``err < threshold`` holds for every later sample, or None."""
    t = np.asarray(t, dtype=float)
    bad = np.nonzero(~(np.asarray(err, dtype=float) < threshold))[0]
    if bad.size == 0:
        return float(t[0])
    last_bad = int(bad[-1])
    if last_bad == len(t) - 1:
        return None
    return float(t[last_bad + 1])


def compute_metrics(t, pos_err, Phi, f_cmd, tau_cmd, omega_sq_unsat, h, steps,
                    f_applied=None, tau_applied=None, saturated=None, omega_err=None) -> dict:
    """Metrics dict from per-sample arrays.

    t (N+1,) s; pos_err (N+1,) m, ‖b − b_d‖; Phi (N+1,) rad; f_cmd (N+1,) N;
    tau_cmd (N+1, 3) N·m; omega_sq_unsat (N+1, 4) rad²/s²; h s; steps N.
    """
    t = np.asarray(t, dtype=float)
    pos_err = np.asarray(pos_err, dtype=float)
    Phi = np.asarray(Phi, dtype=float)
    T = float(steps * h)
    half = t >= t[0] + 0.5 * T - 1e-9
    transient = min(1.0, 0.5 * T)
    after = t >= t[0] + transient - 1e-9
    tau_n = np.linalg.norm(np.asarray(tau_cmd, dtype=float), axis=1)
    w2 = np.asarray(omega_sq_unsat, dtype=float)
    m = {
        'max_thrust_N': float(np.max(f_cmd)),
        'max_torque_Nm': float(np.max(tau_n)),
        'final_position_error_m': float(pos_err[-1]),
        'rms_position_error_m': float(math.sqrt(np.mean(pos_err[half] ** 2))),
        'max_attitude_error_after_transient_deg': float(np.degrees(np.max(Phi[after]))),
        't_position_1cm_s': settle_time(t, pos_err, 0.01),
        't_attitude_0p1deg_s': settle_time(t, Phi, math.radians(0.1)),
        'min_rotor_speed_sq': float(np.min(w2)),
        'max_rotor_speed_sq': float(np.max(w2)),
        'steps': int(steps),
        'h_s': float(h),
        'T_s': T,
        'transient_s': transient,
        'final_attitude_error_deg': float(np.degrees(Phi[-1])),
        'rms_attitude_error_last_half_deg': float(np.degrees(math.sqrt(np.mean(Phi[half] ** 2)))),
        'infeasible_rotor_fraction': float(np.mean(np.any(w2 < 0.0, axis=1))),
    }
    if f_applied is not None:
        m['max_thrust_applied_N'] = float(np.max(f_applied))
        m['min_thrust_applied_N'] = float(np.min(f_applied))
    if tau_applied is not None:
        m['max_torque_applied_Nm'] = float(np.max(np.linalg.norm(tau_applied, axis=1)))
    if saturated is not None:
        sat = np.asarray(saturated, dtype=float)
        m['saturated_fraction'] = float(np.mean(sat))
        m['infeasible_mix_fraction'] = m['saturated_fraction']
        m['infeasible_mix_fraction_after_transient'] = float(np.mean(sat[after]))
    if omega_err is not None:
        oe = np.linalg.norm(np.asarray(omega_err, dtype=float), axis=1)
        m['max_angular_velocity_error_after_transient_rad_s'] = float(np.max(oe[after]))
    return m


def tracking_metrics(t, b, b_d, max_lag_s: float = 1.0, lag_step_s: float = 0.005) -> dict:
    """How closely a flown path ``b`` follows its reference ``b_d`` (both (n, 3), m) at
    the sample times ``t`` (n,) s, which need not be uniform (MAVLink telemetry).

    * ``rms_m`` / ``max_m`` — RMS and max of ‖b − b_d‖.
    * ``lag_s`` — the delay τ ∈ [0, max_lag_s] (grid ``lag_step_s``) that minimises the
      RMS of b(t) − b_d(t − τ): how far behind the reference the vehicle flies.
      ``rms_after_lag_m`` is that minimum (what is left once the lag is taken out).
    * ``samples``, ``duration_s``.
    """
    t = np.asarray(t, dtype=float)
    b = np.asarray(b, dtype=float)
    b_d = np.asarray(b_d, dtype=float)
    if t.ndim != 1 or b.shape != (t.size, 3) or b_d.shape != (t.size, 3) or t.size < 2:
        raise ValueError(f'tracking_metrics: need t (n,), b and b_d (n, 3) with n >= 2, got '
                         f'{t.shape}, {b.shape}, {b_d.shape}')
    if np.any(np.diff(t) <= 0.0):
        raise ValueError('tracking_metrics: t must increase')
    e = np.linalg.norm(b - b_d, axis=1)
    lags = np.arange(0.0, max_lag_s + 0.5 * lag_step_s, lag_step_s)
    inside = t - t[0] >= max_lag_s          # samples whose delayed reference is known
    if np.count_nonzero(inside) < 2:
        inside = np.ones(t.size, dtype=bool)
    best_lag, best = 0.0, math.inf
    for lag in lags:
        shifted = np.column_stack([np.interp(t[inside] - lag, t, b_d[:, i]) for i in range(3)])
        r = float(np.sqrt(np.mean(np.sum((b[inside] - shifted) ** 2, axis=1))))
        if r < best - 1e-15:
            best_lag, best = float(lag), r
    return {'rms_m': float(math.sqrt(np.mean(e ** 2))), 'max_m': float(e.max()),
            'lag_s': best_lag, 'rms_after_lag_m': best, 'samples': int(t.size),
            'duration_s': float(t[-1] - t[0])}


def latency_stats(samples_ms) -> dict:
    """``latency_median_ms``, ``latency_p99_ms`` and ``latency_max_ms`` of a sequence of
    latencies in ms ({} when it is empty)."""
    a = np.asarray(samples_ms, dtype=float)
    if a.size == 0:
        return {}
    return {'latency_median_ms': float(np.median(a)),
            'latency_p99_ms': float(np.percentile(a, 99)),
            'latency_max_ms': float(a.max())}


class StepLatency:
    """Latency of a stepped loop's answers: the wall time from the first publication of
    the state of step k to the arrival of the command stamped k (the simulator's
    odom → command latency). The publish times of the last ``window`` steps are kept, so
    an answer several steps late still counts; ``samples`` holds the newest ``keep``
    latencies, s (an endless run does not grow without bound)."""

    def __init__(self, window: int = 200, keep: int = 100_000):
        self.window = int(window)
        self._published: dict[int, float] = {}
        self.samples: deque = deque(maxlen=int(keep))

    def published(self, k: int, now: float) -> None:
        """State k went out at ``now`` (a re-publication keeps the first time)."""
        self._published.setdefault(k, now)
        self._published.pop(k - self.window, None)

    def published_at(self, k: int) -> float | None:
        return self._published.get(k)

    def answered(self, k: int, now: float) -> None:
        """The command for step k arrived at ``now``; step 0 is not counted (its wait is
        discovery and the start gate, not the loop)."""
        t = self._published.get(k)
        if t is not None and k > 0:
            self.samples.append(now - t)

    def stats(self) -> dict:
        """``latency_samples`` and :func:`latency_stats` of the samples, in ms."""
        return {'latency_samples': len(self.samples),
                **latency_stats([x * 1e3 for x in self.samples])}
