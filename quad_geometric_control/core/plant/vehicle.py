"""The one vehicle model: actuators → wrench → disturbances → LGVI (eq. 45) → measurement.

Every plant of the project is this code: the offline loop (``core/closed_loop.py``), the
simulator node (``ros/simulator_node.py``, through ``core/sim_loop.py``) and the PX4-like
test vehicle (``sim/vehicle_endpoint.py``) step a :class:`Plant`; the batch fleet
(``core/fleet.py``) steps its batched twin :class:`BatchPlant`, block by block. "Lockstep equals offline"
holds because it is the same code.

One step, from t_k = k h to t_{k+1}:

1. **actuators** (``vehicle.actuators``):

   * ``ideal`` — the paper's plant (eqs. 41–43): the wrench (f, τ) the controllers command
     drives the rigid body exactly, nothing is clipped, no rotor is modelled (the mixer
     still runs beside it, and its infeasible commands are counted by the caller);
   * ``rotors`` — the mixer's squared rotor speeds ω̄²_cmd (eq. 44) go through the rotor
     model (``rotors.py``): speed band, first-order motor lag (``vehicle.motor_time_constant``,
     exact over the step), optional rate limit (``vehicle.rotor_accel_max``); the wrench is
     K⟨ω̄²⟩, the step average. The rotor speeds are plant state.

2. **drag and disturbances**: the linear air drag −D v_k (``vehicle.linear_drag``, not in
   the paper's plant; 0 by default), held over the step like the thrust; from
   ``disturbances.py`` (the ``simulator`` group) wind, gusts and disturbance torque (plus a
   caller's own wrench), the simulated vehicle's mass and inertia (model error) and its
   rotors' top speed (``model_error.rotor_speed_max``);
3. **LGVI** (``lgvi.py``, eq. 45) with that wrench held over the step;
4. **measurement**: the odometry of the new state (noise and delay, ``disturbances.py``).

Contract (the same for both twins)::

    plant.state / plant.odometry / plant.rotor_speed     at t_k = plant.k · h
    f_a, tau_a = plant.actuate(f, tau, omega_sq)         wrench over [t_k, t_k+1]; no advance
    plant.integrate(...)                                 to t_k+1 with that wrench
    plant.step(f, tau, omega_sq, ...)                    both

``actuate`` is separate so that a loop can log the applied wrench of the last instant
without integrating it (``run_closed_loop`` computes the command at t_N, never applies it).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..laws.mixer import RotorParams
from ..so3 import matrix_from_quat_wxyz
from ..soa import Scratch
from ..types import RigidBodyState
from . import disturbances as dist
from .lgvi import LGVI
from .rotors import RotorModel, _nonneg_finite

__all__ = ['ACTUATORS', 'Plant', 'BatchPlant', 'plant_rotor_params']

#: ``vehicle.actuators`` choices.
ACTUATORS = ('ideal', 'rotors')


def plant_rotor_params(rotor: RotorParams, cfg: dist.DisturbanceConfig) -> RotorParams:
    """The simulated rotors: the vehicle's, with ``model_error.rotor_speed_max`` (when set,
    a top speed the mixer does not know) lowering the band's upper end."""
    if cfg.rotor_speed_max > 0.0:
        return replace(rotor, omega_max=min(rotor.omega_max, cfg.rotor_speed_max))
    return rotor


def _scenario_plant_args(sc, world_cfg: dist.DisturbanceConfig) -> dict:
    """Plant constructor arguments of a scenario (model error applied)."""
    veh = sc.vehicle
    mass, J = veh.mass, veh.J
    if world_cfg.has_model_error:
        mass, J = dist.plant_mass_inertia(veh.mass, veh.J, world_cfg)
    return dict(mass=mass, J=J, h=sc.sim.h, g=veh.g, integrator=sc.sim.integrator,
                actuators=veh.actuators, rotor=plant_rotor_params(veh.rotor, world_cfg),
                motor_time_constant=veh.motor_time_constant,
                rotor_accel_max=veh.rotor_accel_max, linear_drag=veh.linear_drag)



def _check_actuators(actuators: str) -> str:
    if actuators not in ACTUATORS:
        raise ValueError(f'vehicle.actuators must be one of {list(ACTUATORS)}, '
                         f'got {actuators!r}')
    return actuators


class Plant:
    """One simulated vehicle (see the module docstring for the step).

    Parameters
    ----------
    mass : kg; J : (3, 3) inertia, kg m² (FRD); h : step, s; g : m/s² (NED +e3);
    integrator : ``'implicit'`` | ``'explicit'`` (lgvi.LGVI ``method``).
    actuators : ``'ideal'`` | ``'rotors'``.
    rotor : RotorParams of the simulated rotors (k_f, c_τf, D, speed band); rotors only.
    motor_time_constant : τ_m, s (0 = instantaneous); rotor_accel_max : rad/s² (0 = none).
    linear_drag : D, N·s/m: the force −D v on the body (0 = none, the paper's plant).
    world : dist.SimulatedWorld (disturbances and odometry model); default: none.
    state : RigidBodyState at t = 0 (its t is replaced by 0); default hover at the origin.
    rotor_speed : (4,) rad/s at t = 0; default the hover speed of this mass, in the band.

    Attributes: ``state`` (true, core frame), ``odometry`` (what a sensor reports for it),
    ``rotor_speed`` (tuple of 4 floats rad/s, None with ideal actuators), ``k`` (step
    count; ``state.t == k h``), ``lgvi``, ``rotors`` (RotorModel or None), ``world``.
    """

    def __init__(self, mass, J, h, *, g: float = 9.81, integrator: str = 'implicit',
                 actuators: str = 'rotors', rotor: RotorParams = RotorParams(),
                 motor_time_constant: float = 0.0, rotor_accel_max: float = 0.0,
                 linear_drag: float = 0.0, world: dist.SimulatedWorld | None = None,
                 state: RigidBodyState | None = None, rotor_speed=None):
        self.lgvi = LGVI(mass, J, h, g=g, method=integrator)
        self.h = self.lgvi.h
        self.actuators = _check_actuators(actuators)
        self.rotors = (RotorModel(rotor, self.h, motor_time_constant, rotor_accel_max)
                       if actuators == 'rotors' else None)
        self.linear_drag = _nonneg_finite(linear_drag, 'vehicle.linear_drag', 'N s/m')
        self.world = world if world is not None else dist.SimulatedWorld.from_config(
            dist.DisturbanceConfig())
        self.k = 0
        if state is None:
            z = np.zeros(3)
            state = RigidBodyState(R=np.eye(3), b=z, v=z.copy(), Omega=z.copy(), t=0.0)
        state.check_finite('state')
        self.state = replace(state, t=0.0)
        self.rotor_speed = None
        if self.rotors is not None:
            w = (self.rotors.hover_speed(self.lgvi.mass, self.lgvi.g) if rotor_speed is None
                 else rotor_speed)
            self.rotor_speed = self._band(w)
        self.odometry = self.world.measure(self.state)
        self._pending = None

    @classmethod
    def from_scenario(cls, sc, state: RigidBodyState | None = None) -> 'Plant':
        """The scenario's simulated vehicle: ``vehicle.*`` with the ``simulator`` group's
        disturbances, model error and odometry model; ``state`` default its initial state."""
        cfg = dist.config_from_flat(sc.flat.get('simulator', {}))
        if state is None:
            sm = sc.sim
            state = RigidBodyState(R=matrix_from_quat_wxyz(sm.quat0_wxyz),
                                   b=np.array(sm.b0, float), v=np.array(sm.v0, float),
                                   Omega=np.array(sm.Omega0, float), t=0.0)
        return cls(**_scenario_plant_args(sc, cfg), world=dist.SimulatedWorld.from_config(cfg),
                   state=state)

    def __repr__(self) -> str:
        return (f'Plant({self.actuators}, {self.rotors!r}, {self.lgvi!r}, k={self.k})'
                if self.rotors is not None else f'Plant(ideal, {self.lgvi!r}, k={self.k})')

    def _band(self, w):
        lo, hi = self.rotors.lo, self.rotors.hi
        try:
            ws = [float(x) for x in (np.broadcast_to(np.asarray(w, float), (4,)))]
        except (TypeError, ValueError):
            raise ValueError(f'rotor_speed must be 4 numbers (rad/s), got {w!r}') from None
        if not all(math.isfinite(x) for x in ws):
            raise ValueError(f'rotor_speed must be finite (rad/s), got {ws}')
        return tuple(min(max(x, lo), hi) for x in ws)

    # -- the step ------------------------------------------------------------------------
    def actuate(self, f, tau, omega_sq=None):
        """The wrench the actuators produce over [t_k, t_k+1] for this command.

        f : commanded thrust, N, and tau : (3,) commanded torque, N·m FRD (eq. 18, 32) —
        used with ideal actuators; omega_sq : (4,) the mixer's squared rotor speeds,
        rad²/s² (eq. 44) — used with rotors (the other may be None).
        Returns (f_applied N, (τ1, τ2, τ3) N·m FRD); the state does not advance.
        """
        if self.rotors is None:
            if f is None or tau is None:
                raise ValueError('ideal actuators need the wrench command (f, tau)')
            self._pending = (self.k, f, tau, None)
            return f, tau
        try:
            w0, w1, w2, w3 = (omega_sq.tolist() if type(omega_sq) is np.ndarray
                              else (float(x) for x in omega_sq))
        except (TypeError, ValueError):
            raise ValueError(f'omega_sq must be 4 squared rotor speeds (rad^2/s^2), got '
                             f'{omega_sq!r}') from None
        if not math.isfinite(w0 + w1 + w2 + w3):
            raise ValueError(f'omega_sq must be finite, got {[w0, w1, w2, w3]}')
        nxt, (m0, m1, m2, m3) = self.rotors.step(self.rotor_speed, w0, w1, w2, w3)
        fa, t0, t1, t2 = self.rotors.wrench(m0, m1, m2, m3)
        tau_a = (t0, t1, t2)
        self._pending = (self.k, fa, tau_a, nxt)
        return fa, tau_a

    def integrate(self, force_ext_ned=None, torque_ext_frd=None) -> RigidBodyState:
        """Advance to t_{k+1} with the wrench of the last :meth:`actuate` (at this k).

        force_ext_ned (3,) N / torque_ext_frd (3,) N·m FRD: a caller's own disturbance,
        added to the world's. Returns the new true state (also ``self.state``)."""
        pend = self._pending
        if pend is None or pend[0] != self.k:
            raise RuntimeError('Plant.integrate: call actuate() for this step first')
        _, f, tau, nxt = pend
        s = self.state
        fe, te = self.world.external_wrench(s.t, s)
        if self.linear_drag:
            drag = -self.linear_drag * s.v
            fe = drag if fe is None else fe + drag
        if force_ext_ned is not None:
            fe = force_ext_ned if fe is None else fe + np.asarray(force_ext_ned, float)
        if torque_ext_frd is not None:
            te = torque_ext_frd if te is None else te + np.asarray(torque_ext_frd, float)
        k1 = self.k + 1
        self.state = self.lgvi.step(s, f, tau, force_ext_ned=fe, torque_ext_frd=te,
                                    t_next=k1 * self.h)
        if nxt is not None:
            self.rotor_speed = nxt
        self.k = k1
        self._pending = None
        self.odometry = self.world.measure(self.state)
        return self.state

    def step(self, f, tau, omega_sq=None, force_ext_ned=None, torque_ext_frd=None):
        """:meth:`actuate` then :meth:`integrate`; returns the applied wrench."""
        applied = self.actuate(f, tau, omega_sq)
        self.integrate(force_ext_ned, torque_ext_frd)
        return applied

    def place(self, state: RigidBodyState) -> None:
        """Put the vehicle at ``state`` now (ground contact, a reset); its time stays k h."""
        self.state = replace(state, t=self.state.t)


class BatchPlant:
    """:class:`Plant` for N vehicles at once, in the fleet's structure-of-arrays layout.

    The caller owns the rigid-body state (R (3,3,N), b, v, W (3,N)); this object owns the
    rotor speeds (4, N), the time t_k = k h and the buffers the new state is written to (two
    sets, alternating, so the caller can read the old state while the new one is formed).
    Disturbances are those of the scenario that are the same for every vehicle — wind,
    gusts and disturbance torque (functions of t), model error, rotor top speed; odometry
    noise and delay need a per-vehicle measurement model the fleet does not have, and are
    rejected with a clear error.

    Parameters as :class:`Plant` (``n`` vehicles), plus ``ws``: the caller's aligned work
    arrays (core/soa.py ``Scratch``; a fresh one if None).
    """

    def __init__(self, n: int, mass, J, h, *, g: float = 9.81, integrator: str = 'implicit',
                 actuators: str = 'rotors', rotor: RotorParams = RotorParams(),
                 motor_time_constant: float = 0.0, rotor_accel_max: float = 0.0,
                 linear_drag: float = 0.0, world_cfg: dist.DisturbanceConfig | None = None,
                 ws=None, rotor_speed=None):
        self.n = int(n)
        self.lgvi = LGVI(mass, J, h, g=g, method=integrator)
        self.h = self.lgvi.h
        self.actuators = _check_actuators(actuators)
        self.rotors = (RotorModel(rotor, self.h, motor_time_constant, rotor_accel_max)
                       if actuators == 'rotors' else None)
        self.linear_drag = _nonneg_finite(linear_drag, 'vehicle.linear_drag', 'N s/m')
        cfg = world_cfg if world_cfg is not None else dist.DisturbanceConfig()
        if cfg.has_odometry_error:
            raise ValueError('odom_noise.*: the batch fleet has no odometry model (noise and '
                             'delay are per vehicle); run core.closed_loop.run_closed_loop')
        self.wrench_disturbance = (dist.WrenchDisturbance(cfg, dist.make_generators(cfg.seed))
                                   if cfg.has_wrench else None)
        if ws is None:
            ws = Scratch(self.n)
        self._ws = ws
        self.k = 0
        self._parity = 0
        self._pending = None
        self._rotor = None          # (4, N) speeds, or squared speeds when instantaneous
        if self.rotors is not None:
            w = (self.rotors.hover_speed(self.lgvi.mass, self.lgvi.g) if rotor_speed is None
                 else rotor_speed)
            w = np.clip(np.broadcast_to(np.asarray(w, float), (4, self.n)),
                        self.rotors.lo, self.rotors.hi)
            self._rotor = w * w if self.rotors.instant else w.copy()

    @classmethod
    def from_scenario(cls, sc, n: int, ws=None) -> 'BatchPlant':
        """The scenario's simulated vehicle for N vehicles (see :meth:`Plant.from_scenario`)."""
        cfg = dist.config_from_flat(sc.flat.get('simulator', {}))
        return cls(n, **_scenario_plant_args(sc, cfg), world_cfg=cfg, ws=ws)

    @property
    def rotor_speed(self):
        """(4, N) rotor speeds at t_k, rad/s (None with ideal actuators)."""
        if self._rotor is None:
            return None
        return np.sqrt(self._rotor) if self.rotors.instant else self._rotor

    def _rows4(self, name):
        return self._ws.m(name).reshape(9, self.n)[:4]

    def actuate(self, f, tau, omega_sq=None):
        """Applied wrench over [t_k, t_k+1]: f (N,) N and tau (3, N) N·m from the commands
        f (N,), tau (3, N) (ideal) or the squared rotor speeds omega_sq (4, N) (rotors)."""
        if self.rotors is None:
            self._pending = (self.k, f, tau, None)
            return f, tau
        # the clipped command goes to one of two buffers, alternating with the step: with
        # instantaneous rotors it becomes the rotor state, which the next step still reads
        nxt, msq = self.rotors.step_batch(self._rotor, omega_sq,
                                          self._rows4(f'pl_wc{self._parity}'))
        fa, taua = self.rotors.wrench_batch(msq)
        self._pending = (self.k, fa, taua, nxt)
        return fa, taua

    def integrate(self, R, b, v, W):
        """Advance every vehicle to t_{k+1} with the wrench of the last :meth:`actuate`.
        Returns (R, b, v, W, failed): the new state (this object's buffers, valid until the
        call after next) and a (N,) mask of vehicles whose implicit solve failed."""
        pend = self._pending
        if pend is None or pend[0] != self.k:
            raise RuntimeError('BatchPlant.integrate: call actuate() for this step first')
        _, f, tau, nxt = pend
        ws, par = self._ws, self._parity
        self._parity ^= 1
        out = (ws.m(f'R{par}'), ws.v(f'b{par}'), ws.v(f'v{par}'), ws.v(f'W{par}'))
        fe = te = None
        if self.wrench_disturbance is not None:
            fe, te = self.wrench_disturbance(self.k * self.h)
        if self.linear_drag:
            drag = np.multiply(-self.linear_drag, v, out=ws.v('pl_drag'))
            fe = drag if fe is None else drag + np.reshape(fe, (3, -1))
        failed = self.lgvi.step_batch(R, b, v, W, f, tau, ws, out, force_ext_ned=fe,
                                      torque_ext_frd=te)
        if nxt is not None:
            self._rotor = nxt
        self.k += 1
        self._pending = None
        return (*out, failed)
