"""Normalised thrust: thrust curves and an online hover-thrust estimator (no ROS, no I/O).

An autopilot such as PX4 takes the collective thrust as a number u ∈ [0, 1], not in
newtons. What force u makes depends on the airframe: the *thrust curve* c(u) ∈ [0, 1]
(the fraction of full thrust at command u, c(0) ≥ 0, c(1) = 1, increasing) and the full
thrust f_max, so f(u) = f_max · c(u). Three curves:

* ``linear`` — c(u) = u: PX4 SIH (rotor thrust ``SIH_T_MAX · u``), or any vehicle whose
  PX4 ``THR_MDL_FAC`` matches its motors (the mixer then linearises the thrust).
* ``quadratic`` — c(u) = (1 − k) u + k u², k ∈ [0, 1]: PX4's own motor model with
  ``THR_MDL_FAC = k`` (``mixer_module``), for a vehicle whose mixer does *not* linearise.
* ``rotor_speed`` — rotor speed linear in the command, ω = ω₀ + (ω₁ − ω₀) u, thrust ∝ ω²:
  c(u) = ((ω₀ + (ω₁ − ω₀) u) / ω₁)². Gazebo's multicopter motor model (gz_x500:
  ω = 150 + 850 u rad/s, hover near u = 0.60).

The scale f_max is rarely known; the *hover thrust* u_h (the command that holds the
weight, PX4's ``MPC_THR_HOVER``) is: m g = f_max c(u_h), so f(u) = m g c(u) / c(u_h).

:class:`HoverThrustEstimator` estimates u_h in flight from the vertical dynamics, as PX4's
``mc_hover_thrust_estimator`` (``zero_order_hover_thrust_ekf.cpp``) does: a one-state
Kalman filter whose state is u_h (a random walk), fed with the measured vertical
acceleration and the vertical part of the commanded thrust, with an innovation gate,
a recovery when the gate keeps rejecting, and a measurement noise learnt from the
residuals. Here the model holds for any of the curves above:

    a_up = g · c(u) cos θ / c(u_h) − g        (θ the tilt; PX4: c(u) = u)

None of this is in the paper (its plant takes f in newtons); see README, "Where we depart
from the paper".
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ['ThrustCurve', 'LINEAR', 'HoverThrustEstimator', 'HoverThrustConfig']


@dataclass(frozen=True)
class ThrustCurve:
    """c(u): fraction of full thrust at the normalised command u ∈ [0, 1].

    kind : ``'linear'``, ``'quadratic'`` (``k`` = PX4 THR_MDL_FAC ∈ [0, 1]) or
        ``'rotor_speed'`` (``omega_min``, ``omega_max``: rotor speed at u = 0 and u = 1,
        rad/s, 0 ≤ omega_min < omega_max).
    """

    kind: str = 'linear'
    k: float = 0.0
    omega_min: float = 0.0
    omega_max: float = 1.0

    def __post_init__(self):
        if self.kind not in ('linear', 'quadratic', 'rotor_speed'):
            raise ValueError("thrust curve kind must be 'linear', 'quadratic' or "
                             f"'rotor_speed', got {self.kind!r}")
        if self.kind == 'quadratic' and not (0.0 <= self.k <= 1.0):
            raise ValueError(f'quadratic thrust curve: k (THR_MDL_FAC) must lie in [0, 1], '
                             f'got {self.k!r}')
        if self.kind == 'rotor_speed' and not (
                math.isfinite(self.omega_min) and math.isfinite(self.omega_max)
                and 0.0 <= self.omega_min < self.omega_max):
            raise ValueError('rotor_speed thrust curve: need 0 <= omega_min < omega_max '
                             f'(rad/s), got {self.omega_min!r}, {self.omega_max!r}')

    @classmethod
    def quadratic(cls, k: float) -> 'ThrustCurve':
        return cls('quadratic', k=float(k))

    @classmethod
    def rotor_speed(cls, omega_min: float, omega_max: float) -> 'ThrustCurve':
        return cls('rotor_speed', omega_min=float(omega_min), omega_max=float(omega_max))

    def _ab(self) -> tuple[float, float]:
        """c(u) = (a + b u)² for rotor_speed, with a + b = 1."""
        a = self.omega_min / self.omega_max
        return a, 1.0 - a

    def c(self, u: float) -> float:
        """Thrust fraction at command u (u clamped to [0, 1])."""
        u = min(max(float(u), 0.0), 1.0)
        if self.kind == 'linear':
            return u
        if self.kind == 'quadratic':
            return (1.0 - self.k) * u + self.k * u * u
        a, b = self._ab()
        return (a + b * u) ** 2

    def dc(self, u: float) -> float:
        """dc/du at u (clamped to [0, 1])."""
        u = min(max(float(u), 0.0), 1.0)
        if self.kind == 'linear':
            return 1.0
        if self.kind == 'quadratic':
            return (1.0 - self.k) + 2.0 * self.k * u
        a, b = self._ab()
        return 2.0 * b * (a + b * u)

    def inverse(self, c: float) -> float:
        """The command u ∈ [0, 1] whose thrust fraction is c (c clamped to [c(0), 1])."""
        c = min(max(float(c), self.c(0.0)), 1.0)
        if self.kind == 'linear':
            return c
        if self.kind == 'quadratic':
            k = self.k
            if k < 1e-12 or c <= 0.0:
                return c
            # k u² + (1 − k) u − c = 0, the root in [0, 1] (stable form)
            return 2.0 * c / ((1.0 - k) + math.sqrt((1.0 - k) ** 2 + 4.0 * k * c))
        a, b = self._ab()
        return min(max((math.sqrt(c) - a) / b, 0.0), 1.0)


LINEAR = ThrustCurve()


@dataclass(frozen=True)
class HoverThrustConfig:
    """Tuning of :class:`HoverThrustEstimator` (PX4's names and defaults where they exist).

    process_noise : u_h random-walk std, 1/s (HTE_HT_NOISE 0.0036).
    initial_std : initial u_h std (HTE_HT_ERR_INIT 0.1).
    gate : innovation gate, standard deviations (HTE_ACC_GATE 3).
    thrust_range : u_h stays within initial ± this (HTE_THR_RANGE 0.2), and in [0.1, 0.9].
    acc_noise_var : initial acceleration noise variance, (m/s²)² (PX4: 5), learnt within
        [1, 400] with time constant 2 s; residual bias filter and recovery trigger 1 s.
    max_speed_z, max_speed_xy : measurements are used only below these speeds, m/s
        (HTE_VZ_THR 2, HTE_VXY_THR 10: drag makes the model wrong at speed).
    """

    process_noise: float = 0.0036
    initial_std: float = 0.1
    gate: float = 3.0
    thrust_range: float = 0.2
    acc_noise_var: float = 5.0
    max_speed_z: float = 2.0
    max_speed_xy: float = 10.0


class HoverThrustEstimator:
    """Online estimate of the hover thrust u_h (see the module docstring).

    ``update(dt, acc_up, u, cos_tilt)``: one measurement — ``acc_up`` the vehicle's
    vertical acceleration (m/s², up positive), ``u`` the normalised thrust command acting
    on it, ``cos_tilt`` = e3ᵀ R e3 (the vertical part of the body thrust axis). ``dt`` (s)
    since the previous update. Returns True if the measurement was fused.
    """

    def __init__(self, hover_thrust: float, g: float = 9.81, curve: ThrustCurve = LINEAR,
                 config: HoverThrustConfig | None = None):
        if not (0.0 < hover_thrust < 1.0):
            raise ValueError(f'hover_thrust must lie in (0, 1), got {hover_thrust!r}')
        self.cfg = cfg = config or HoverThrustConfig()
        self.g = float(g)
        self.curve = curve
        self.initial = float(hover_thrust)
        self.u_min = max(0.1, self.initial - cfg.thrust_range)
        self.u_max = min(0.9, self.initial + cfg.thrust_range)
        self.hover_thrust = self.initial
        self.var = cfg.initial_std ** 2
        self.acc_var = cfg.acc_noise_var
        self._residual_lpf = 0.0
        self._ratio_lpf = 0.0
        self.innovation = 0.0
        self.test_ratio = 0.0
        self.fused = 0
        self.rejected = 0

    @property
    def std(self) -> float:
        return math.sqrt(self.var)

    def predicted_acc_up(self, u: float, cos_tilt: float, hover_thrust: float | None = None) -> float:
        """a_up = g c(u) cos θ / c(u_h) − g (m/s²)."""
        uh = self.hover_thrust if hover_thrust is None else hover_thrust
        return self.g * self.curve.c(u) * cos_tilt / self.curve.c(uh) - self.g

    def update(self, dt: float, acc_up: float, u: float, cos_tilt: float) -> bool:
        if not (dt > 0.0 and math.isfinite(acc_up) and math.isfinite(u)
                and math.isfinite(cos_tilt)):
            return False
        cfg = self.cfg
        self.var += (cfg.process_noise * dt) ** 2             # predict: state constant
        uh = self.hover_thrust
        cu, cuh = self.curve.c(u), self.curve.c(uh)
        H = -self.g * cu * cos_tilt * self.curve.dc(uh) / (cuh * cuh)
        R = self.acc_var
        S = max(H * self.var * H + R, R)
        innov = acc_up - self.predicted_acc_up(u, cos_tilt)
        ratio = innov * innov / (cfg.gate * cfg.gate * S)
        residual = innov
        fused = ratio < 1.0
        if fused:
            K = self.var * H / S
            self.hover_thrust = min(max(uh + K * innov, self.u_min), self.u_max)
            self.var = min(max((1.0 - K * H) * self.var, 1e-10), 1.0)
            residual = acc_up - self.predicted_acc_up(u, cos_tilt)
            self.fused += 1
        else:
            self.rejected += 1
            if abs(self._ratio_lpf) > 0.2:      # keeps rejecting: the hover thrust moved
                self.var += 1e3 * (cfg.process_noise * dt) ** 2
        alpha = dt / (1.0 + dt)                   # 1 s residual / test-ratio filters
        self._residual_lpf += alpha * (residual - self._residual_lpf)
        signed = math.copysign(min(ratio, 1.0), innov)
        self._ratio_lpf += alpha * (signed - self._ratio_lpf)
        beta = dt / (2.0 + dt)                    # 2 s noise learning
        r = residual - self._residual_lpf
        self.acc_var = min(max((1.0 - beta) * self.acc_var + beta * (r * r + H * self.var * H),
                               1.0), 400.0)
        self.innovation, self.test_ratio = innov, ratio
        return fused
