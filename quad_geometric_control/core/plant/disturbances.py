"""Disturbances, model error and odometry imperfections for robustness runs (issue 7).

Everything here acts on the *simulated world*, never on the controllers: the scenario's
``vehicle.*`` parameters are the model the controllers use, and this module decides how
the simulated vehicle and its odometry differ from that model. The one plant
(core/plant/vehicle.py) applies these objects, built from the ``simulator`` parameters,
for every user — offline loop, batch fleet, simulator node — so a graph run still equals
the offline run.

Pieces (all OFF by default; parameters in ``core/params.py`` SCHEMA, group ``simulator``):

* **Wind force** ``disturbance.wind_force_ned`` (N, NED): a constant force on the body.
  It is a force, not an air speed — there is no aerodynamic model in the plant (eq. 45).
* **Gusts** ``disturbance.gust_std_ned`` (N, NED, per axis): a seeded sum of sines
  (:class:`GustField`) whose amplitudes follow a first-order, Dryden-like spectrum
  S(f) ∝ 1 / (1 + (f/f_c)²) with corner ``disturbance.gust_corner_hz``. The n frequencies
  are log-spaced over [f_c/10, 10 f_c] and jittered, the phases uniform; the amplitudes are
  scaled so that each axis has exactly the requested standard deviation (a sum of sines
  a_i sin(2π f_i t + φ_i) has variance Σ a_i²/2). Smooth, bounded (|F| ≤ Σ a_i), exactly
  reproducible for a seed, and cheap to evaluate at any t (no filter state to step).
* **Torque disturbance** ``disturbance.torque_frd`` (N·m, FRD, constant) plus an optional
  gust ``disturbance.torque_gust_std_frd`` (same spectrum, own phases).
* **Model error** ``model_error.mass_scale``, ``model_error.inertia_scale`` (plant /
  model, dimensionless): the simulated vehicle has m·s_m and diag(J)·s_J while the
  controllers keep ``vehicle.*``. ``model_error.rotor_speed_max`` (rad/s, 0 = off): the
  plant's rotors cannot exceed this (a weak motor or a low battery the mixer does not
  know about): it lowers the top of the simulated rotors' speed band (core/plant/rotors.py,
  ``vehicle.plant_rotor_params``); it needs ``vehicle.actuators: rotors``.
  Rotor limits *known* to the controller are ``vehicle.rotor_speed_min/max`` (the mixer
  saturates by priority, core/laws/mixer.py); a scenario overrides them there.
* **Odometry noise** ``odom_noise.{position,velocity,attitude,rate}_std`` (m, m/s, rad,
  rad/s; white, Gaussian, per axis): b + n_b, v + n_v, R exp(n_θ^) (body-frame rotation
  noise — stays on SO(3)), Ω + n_Ω. ``odom_noise.delay_steps`` (whole steps d): the
  controllers at t_k see the (noisy) state of t_{k−d} stamped t_k, as a late sensor gives;
  before k = d they see the initial state. ``odom_noise.position_bias_ned``,
  ``velocity_bias_ned`` (m, m/s, NED): constant errors added to every measurement, as an
  estimator gives whose velocity disagrees with the derivative of its position (PX4 EKF2 on
  SIH: 0.07–0.16 m/s, docs/mavlink.md). At a hover, eq. (17) then settles where
  P b̃ + L_v δv = 0: the vehicle sits −P⁻¹ L_v δv off its reference.

Randomness comes from one seed ``disturbance.seed`` through :func:`make_generators`, which
splits it into independent ``numpy.random.Generator`` streams (gusts, odometry noise), so
switching noise on does not change the gusts. No globals: every object gets its
Generator and keeps its state explicitly.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from ..so3 import exp_so3
from ..types import RigidBodyState

__all__ = [
    'DisturbanceConfig', 'GustField', 'WrenchDisturbance', 'OdometryModel',
    'make_generators', 'add_odometry_noise', 'plant_mass_inertia',
    'config_from_flat', 'GUST_COMPONENTS',
]

#: Number of sines per axis of a gust field.
GUST_COMPONENTS = 12
_ZERO3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class DisturbanceConfig:
    """What the simulated world does differently from the controllers' model.

    Units: forces N (NED), torques N·m (FRD), frequencies Hz, noise std in m, m/s, rad,
    rad/s, delay in steps, scales dimensionless (plant / model). Defaults: all off.
    """

    seed: int = 0
    wind_force_ned: tuple = _ZERO3
    gust_std_ned: tuple = _ZERO3
    gust_corner_hz: float = 0.5
    torque_frd: tuple = _ZERO3
    torque_gust_std_frd: tuple = _ZERO3
    mass_scale: float = 1.0
    inertia_scale: tuple = (1.0, 1.0, 1.0)
    rotor_speed_max: float = 0.0
    position_std: float = 0.0
    velocity_std: float = 0.0
    attitude_std: float = 0.0
    rate_std: float = 0.0
    delay_steps: int = 0
    position_bias_ned: tuple = _ZERO3
    velocity_bias_ned: tuple = _ZERO3

    def __post_init__(self):
        for name in ('mass_scale', 'gust_corner_hz'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f'{name}: must be positive and finite, got {v}')
        if any(not (math.isfinite(s) and s > 0.0) for s in self.inertia_scale):
            raise ValueError(f'inertia_scale: must be positive, got {list(self.inertia_scale)}')
        if self.delay_steps < 0 or int(self.delay_steps) != self.delay_steps:
            raise ValueError(f'delay_steps: must be a whole number >= 0, got {self.delay_steps}')
        for name in ('position_std', 'velocity_std', 'attitude_std', 'rate_std',
                     'rotor_speed_max'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'{name}: must be >= 0 and finite, got {v}')
        for name in ('position_bias_ned', 'velocity_bias_ned'):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ValueError(f'{name}: must be 3 finite numbers, got {list(v)}')

    @property
    def has_bias(self) -> bool:
        return any(x != 0.0 for x in (*self.position_bias_ned, *self.velocity_bias_ned))

    @property
    def has_wrench(self) -> bool:
        return any(any(x != 0.0 for x in v) for v in (
            self.wind_force_ned, self.gust_std_ned, self.torque_frd, self.torque_gust_std_frd))

    @property
    def has_model_error(self) -> bool:
        return self.mass_scale != 1.0 or any(s != 1.0 for s in self.inertia_scale)

    @property
    def has_odometry_error(self) -> bool:
        return self.delay_steps > 0 or self.has_bias or any(
            s > 0.0 for s in (self.position_std, self.velocity_std, self.attitude_std,
                              self.rate_std))

    @property
    def active(self) -> bool:
        return (self.has_wrench or self.has_model_error or self.has_odometry_error
                or self.rotor_speed_max > 0.0)


def config_from_flat(sm: dict) -> DisturbanceConfig:
    """DisturbanceConfig from the validated ``simulator`` group (dotted names)."""
    g = sm.get
    return DisturbanceConfig(
        seed=int(g('disturbance.seed', 0)),
        wind_force_ned=tuple(g('disturbance.wind_force_ned', _ZERO3)),
        gust_std_ned=tuple(g('disturbance.gust_std_ned', _ZERO3)),
        gust_corner_hz=float(g('disturbance.gust_corner_hz', 0.5)),
        torque_frd=tuple(g('disturbance.torque_frd', _ZERO3)),
        torque_gust_std_frd=tuple(g('disturbance.torque_gust_std_frd', _ZERO3)),
        mass_scale=float(g('model_error.mass_scale', 1.0)),
        inertia_scale=tuple(g('model_error.inertia_scale', (1.0, 1.0, 1.0))),
        rotor_speed_max=float(g('model_error.rotor_speed_max', 0.0)),
        position_std=float(g('odom_noise.position_std', 0.0)),
        velocity_std=float(g('odom_noise.velocity_std', 0.0)),
        attitude_std=float(g('odom_noise.attitude_std', 0.0)),
        rate_std=float(g('odom_noise.rate_std', 0.0)),
        delay_steps=int(g('odom_noise.delay_steps', 0)),
        position_bias_ned=tuple(g('odom_noise.position_bias_ned', _ZERO3)),
        velocity_bias_ned=tuple(g('odom_noise.velocity_bias_ned', _ZERO3)))


def make_generators(seed: int) -> dict[str, np.random.Generator]:
    """Independent Generators for the gusts and the odometry noise from one seed."""
    gust, torque, odom = np.random.SeedSequence(int(seed)).spawn(3)
    return {'gust': np.random.default_rng(gust), 'torque_gust': np.random.default_rng(torque),
            'odom': np.random.default_rng(odom)}


class GustField:
    """Seeded sum-of-sines gust, 3 axes: F(t) = Σ_i a_i ⊙ sin(2π f_i t + φ_i).

    std : (3,) standard deviation per axis (N or N·m); corner_hz : f_c of the
    first-order (Dryden-like) spectrum; rng : numpy Generator (consumed at construction
    only: F(t) is then a pure function of t). See the module docstring.
    """

    def __init__(self, std, corner_hz: float, rng: np.random.Generator,
                 n: int = GUST_COMPONENTS):
        std = np.asarray(std, dtype=float).reshape(3)
        f_c = float(corner_hz)
        base = np.geomspace(f_c / 10.0, 10.0 * f_c, n)
        ratio = (10.0 * f_c / (f_c / 10.0)) ** (1.0 / max(n - 1, 1))
        # jitter within each log bin so that no two axes or seeds share exact lines
        self.freq_hz = base * ratio ** rng.uniform(-0.5, 0.5, size=(3, n))   # (3, n)
        self.phase = rng.uniform(0.0, 2.0 * math.pi, size=(3, n))
        # amplitude² ∝ S(f) Δf with Δf ∝ f on a log grid
        shape = np.sqrt(self.freq_hz / (1.0 + (self.freq_hz / f_c) ** 2))
        var_unit = 0.5 * np.sum(shape ** 2, axis=1)                          # (3,)
        self.amp = shape * (std / np.sqrt(var_unit))[:, None]
        self.std = std
        self._w = 2.0 * math.pi * self.freq_hz

    def __call__(self, t: float) -> np.ndarray:
        """Gust at time t (s), (3,)."""
        return np.sum(self.amp * np.sin(self._w * t + self.phase), axis=1)

    @property
    def bound(self) -> np.ndarray:
        """|F_i(t)| ≤ bound_i for all t, (3,)."""
        return np.sum(np.abs(self.amp), axis=1)


class WrenchDisturbance:
    """External wrench on the plant: ``(t, state) -> (force_ned (3,), torque_frd (3,))``,
    the contract of ``run_closed_loop(disturbance=...)`` and ``LGVI.step``'s
    ``force_ext_ned`` / ``torque_ext_frd``. Wind + gust force, constant + gust torque."""

    def __init__(self, cfg: DisturbanceConfig, rngs: dict[str, np.random.Generator]):
        self.wind = np.asarray(cfg.wind_force_ned, dtype=float)
        self.torque = np.asarray(cfg.torque_frd, dtype=float)
        self.gust = (GustField(cfg.gust_std_ned, cfg.gust_corner_hz, rngs['gust'])
                     if any(cfg.gust_std_ned) else None)
        self.torque_gust = (GustField(cfg.torque_gust_std_frd, cfg.gust_corner_hz,
                                      rngs['torque_gust'])
                            if any(cfg.torque_gust_std_frd) else None)

    def __call__(self, t: float, state: RigidBodyState | None = None):
        f = self.wind if self.gust is None else self.wind + self.gust(t)
        tau = self.torque if self.torque_gust is None else self.torque + self.torque_gust(t)
        return f, tau


def add_odometry_noise(state: RigidBodyState, rng: np.random.Generator, position_std: float,
                       velocity_std: float, attitude_std: float, rate_std: float
                       ) -> RigidBodyState:
    """One noisy measurement of ``state``: b + n_b, v + n_v, R exp(n_θ^), Ω + n_Ω, with
    n ~ N(0, σ² I₃) each (σ in m, m/s, rad, rad/s). R stays a rotation. Always draws 12
    normals (in that order) so the stream does not depend on which σ are zero."""
    n = rng.standard_normal(12)
    R = state.R if attitude_std == 0.0 else state.R @ exp_so3(attitude_std * n[6:9])
    return RigidBodyState(R=R, b=state.b + position_std * n[0:3],
                          v=state.v + velocity_std * n[3:6],
                          Omega=state.Omega + rate_std * n[9:12], t=state.t)


class OdometryModel:
    """What the controllers see: biased, noisy and ``delay_steps`` late, stamped now.

    ``measure(state)`` is called once per control step k with the true state at t_k and
    returns the measurement for t_k (time field t_k): noise is drawn for the true state
    of step k, and the measurement of step k − d is returned (the first one until k ≥ d).
    State: the queue of the last d + 1 noisy samples.
    """

    def __init__(self, cfg: DisturbanceConfig, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        self.delay = int(cfg.delay_steps)
        self._queue: deque[RigidBodyState] = deque(maxlen=self.delay + 1)
        self._noisy = any(s > 0.0 for s in (cfg.position_std, cfg.velocity_std,
                                            cfg.attitude_std, cfg.rate_std))
        self._bias = ((np.asarray(cfg.position_bias_ned, float),
                       np.asarray(cfg.velocity_bias_ned, float)) if cfg.has_bias else None)

    def measure(self, state: RigidBodyState) -> RigidBodyState:
        c = self.cfg
        sample = (add_odometry_noise(state, self.rng, c.position_std, c.velocity_std,
                                     c.attitude_std, c.rate_std) if self._noisy else state)
        if self._bias is not None:
            sample = replace(sample, b=sample.b + self._bias[0], v=sample.v + self._bias[1])
        if not self._queue:  # before any history: the first sample stands in for k < 0
            for _ in range(self.delay):
                self._queue.append(sample)
        self._queue.append(sample)
        return replace(self._queue[0], t=state.t)


def plant_mass_inertia(mass: float, J, cfg: DisturbanceConfig):
    """The simulated vehicle's (m, J): m·s_m and S J S with S = diag(√s_J), i.e. the
    diagonal of a diagonal J scaled by s_J (kg, kg·m²)."""
    S = np.diag(np.sqrt(np.asarray(cfg.inertia_scale, dtype=float)))
    return float(mass) * cfg.mass_scale, S @ np.asarray(J, dtype=float) @ S


@dataclass
class SimulatedWorld:
    """The pieces a plant applies each step, built from one config and seed."""

    cfg: DisturbanceConfig
    wrench: WrenchDisturbance | None = None
    odometry: OdometryModel | None = None
    rngs: dict = field(default_factory=dict)

    @classmethod
    def from_config(cls, cfg: DisturbanceConfig) -> 'SimulatedWorld':
        rngs = make_generators(cfg.seed)
        return cls(cfg=cfg, wrench=WrenchDisturbance(cfg, rngs) if cfg.has_wrench else None,
                   odometry=OdometryModel(cfg, rngs['odom']) if cfg.has_odometry_error
                   else None, rngs=rngs)

    def measure(self, state: RigidBodyState) -> RigidBodyState:
        return state if self.odometry is None else self.odometry.measure(state)

    def external_wrench(self, t: float, state: RigidBodyState):
        if self.wrench is None:
            return None, None
        return self.wrench(t, state)


__all__.append('SimulatedWorld')
