"""Plain data types shared by the core stages (core frame: NED inertial, FRD body, SI).

These are small frozen dataclasses of numpy arrays. They are the one contract between
guidance, position control, attitude control, mixer and plant, offline and in the ROS
nodes (which convert messages into exactly these).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ['RigidBodyState', 'FlatOutput', 'AttitudeTarget', 'Wrench', 'resolve_heading',
           'with_heading', 'frozen_instance']

_new = object.__new__


def frozen_instance(cls, **fields):
    """An instance of the frozen dataclass ``cls`` with ``fields`` (all of them).

    The generated ``__init__`` of a frozen dataclass sets each field through
    ``object.__setattr__`` (~1.2 µs for AttitudeTarget, a tenth of a fast control step);
    filling ``__dict__`` directly gives the same object. Only for the types of this module
    and :class:`~.laws.mixer.MixResult`, which have no ``__post_init__``, no slots and no
    validation in ``__init__``.
    """
    obj = _new(cls)
    obj.__dict__.update(fields)
    return obj


@dataclass(frozen=True)
class RigidBodyState:
    """Vehicle state at one instant.

    Attributes
    ----------
    R : (3, 3) attitude, body FRD → inertial NED (paper's R, §2.1).
    b : (3,) position of the body origin in NED, m (paper's b).
    v : (3,) inertial velocity in NED, m/s (paper's v = R ν).
    Omega : (3,) body angular velocity in FRD, rad/s (paper's Ω).
    t : time, s.
    """

    R: np.ndarray
    b: np.ndarray
    v: np.ndarray
    Omega: np.ndarray
    t: float = 0.0

    @property
    def nu(self) -> np.ndarray:
        """Body-frame translational velocity ν = Rᵀ v (FRD, m/s), as in eq. (45)."""
        return self.R.T @ self.v

    def check_finite(self, where: str = 'state') -> None:
        """Raise ValueError naming the field if anything is NaN/inf."""
        for name in ('R', 'b', 'v', 'Omega'):
            val = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(val)):
                raise ValueError(f'{where}.{name} must be finite, got {val.tolist()}')
        if not np.isfinite(self.t):
            raise ValueError(f'{where}.t must be finite, got {self.t}')


@dataclass(frozen=True)
class FlatOutput:
    """Sample of a desired trajectory b_d(t) and its derivatives (eq. 2–3), NED, SI.

    Attributes
    ----------
    t : time, s.
    b, v, a, j, s : (3,) desired position, velocity, acceleration, jerk and snap
        (m, m/s, m/s², m/s³, m/s⁴), NED.
    yaw, yaw_rate, yaw_acc : desired heading in NED (rad from north toward east) and its
        first two derivatives, or ``None`` when the trajectory carries no heading.
    """

    t: float
    b: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray = field(default_factory=lambda: np.zeros(3))
    s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float | None = None
    yaw_rate: float = 0.0
    yaw_acc: float = 0.0


@dataclass(frozen=True)
class AttitudeTarget:
    """Output of the position / thrust-direction stage (eq. 17–21), input of eq. (32).

    Attributes
    ----------
    R_d : (3, 3) desired attitude, body FRD → NED (eq. 21).
    Omega_d : (3,) desired body angular velocity, FRD, rad/s.
    dOmega_d : (3,) its time derivative Ω̇_d, FRD, rad/s².
    phi_c : (3,) desired control force φ̄_c (eq. 17), NED, N (after the thrust clamp).
    f : thrust magnitude along −b3, N (eq. 18), clamped to [f_min, f_max].
    t : time, s.
    s_d_branch : which transverse vector produced R_d (0 = primary, 1 = fallback).
    """

    R_d: np.ndarray
    Omega_d: np.ndarray
    dOmega_d: np.ndarray
    phi_c: np.ndarray
    f: float
    t: float = 0.0
    s_d_branch: int = 0


@dataclass(frozen=True)
class Wrench:
    """Thrust magnitude f (N, along −b3) and body torque tau (3,), FRD, N·m."""

    f: float
    tau: np.ndarray


def resolve_heading(yaw, yaw_rate, yaw_acc, default_yaw: float) -> tuple:
    """The heading the stages fly: (yaw, yaw_rate, yaw_acc) of a reference, or, when it
    carries none (``yaw is None``), ``default_yaw`` held (rates 0). rad, rad/s, rad/s², NED.

    The one place where the default heading is filled in: guidance, the closed loop, the
    position law (all three forms) and the fleet call it.
    """
    if yaw is None:
        return float(default_yaw), 0.0, 0.0
    return float(yaw), float(yaw_rate), float(yaw_acc)


def with_heading(ref: FlatOutput, default_yaw: float) -> FlatOutput:
    """The reference guidance publishes: ``ref`` with a heading always present
    (:func:`resolve_heading`)."""
    if ref.yaw is not None:
        return ref
    yaw, yaw_rate, yaw_acc = resolve_heading(None, 0.0, 0.0, default_yaw)
    return frozen_instance(FlatOutput, t=ref.t, b=ref.b, v=ref.v, a=ref.a, j=ref.j, s=ref.s,
                           yaw=yaw, yaw_rate=yaw_rate, yaw_acc=yaw_acc)
