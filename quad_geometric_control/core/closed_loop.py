"""Offline closed loop: guidance → position control → attitude control → mixer → LGVI.

This is the exact sequence the ROS graph runs in lockstep (DESIGN §4), one stage per
node, so that a graph run must equal :func:`run_closed_loop` of the same scenario to
round-off. At each control instant t_k = k h (k = 0 … N):

    ref_k    = with_heading(trajectory.sample(t_k))         guidance
    target_k = position.update(state_k, ref_k)              eq. (17)–(21), Ω_d, Ω̇_d
    f_k      = thrust_magnitude(φ̄_c, R_k)                   eq. (18)
    τ_k      = attitude.update(state_k, target_k)           eq. (32)
    ω̄_k      = mixer.mix(f_k, τ_k)                          eq. (44), saturated
    state_k+1 = lgvi.step(state_k, K ω̄_k²)                  eq. (45)

The command at t_N is computed and logged but not integrated. Every signal of the
paper's Figures 2–5 is logged (see :class:`Log`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import disturbances as dist
from .laws.attitude import (FastFiniteTimeAttitudeController, FiniteTimeAttitudeController,
                            attitude_errors)
from .laws.mixer import FastMixer, Mixer
from .laws.position import (FastPositionController, PositionController, _raise_non_finite,
                            thrust_magnitude)
from .lgvi import LGVI
from .metrics import compute_metrics
from .params import Scenario
from .so3 import matrix_from_quat_wxyz, principal_angle
from .trajectory import HelixTrajectory, trajectory_from_config
from .types import FlatOutput, RigidBodyState, frozen_instance, resolve_heading, with_heading

__all__ = ['Stages', 'FastStages', 'build_stages', 'initial_state', 'run_closed_loop',
           'LOG_FIELDS']


@dataclass
class Stages:
    """The five stages of one vehicle, each a plain core object."""

    trajectory: object
    position: PositionController
    attitude: FiniteTimeAttitudeController
    mixer: Mixer
    plant: LGVI
    default_yaw: float

    def control(self, state: RigidBodyState):
        """Guidance + position + attitude + mixer at ``state.t``. Returns
        (ref, target, f, tau, mix)."""
        ref = with_heading(self.trajectory.sample(state.t), self.default_yaw)
        target = self.position.update(state, ref)
        gm = self.position.gains
        f = thrust_magnitude(target.phi_c, state.R, gm.f_min, gm.f_max)
        tau = self.attitude.update(state, target)
        mix = self.mixer.mix(f, tau)
        return ref, target, f, tau, mix


_array = np.array


class FastStages(Stages):
    """Stages whose ``control`` is the fast step (same results as :class:`Stages`).

    f is taken from the target, where the position stage computed it by eq. (18) from the
    same φ̄_c and R (``Stages.control`` evaluates it a second time). When the stages are
    the fast forms of the laws (:class:`FastPositionController`,
    :class:`FastFiniteTimeAttitudeController`, :class:`FastMixer`), the step is fused: the
    stages hand each other floats instead of converting their output arrays back (R, Ω,
    R_d, Ω_d, Ω̇_d, τ), and the paper's helix is sampled on floats
    (:meth:`HelixTrajectory.sample_floats`); the outputs are the same objects with the
    same values (test/test_closed_loop_fast.py).
    """

    def control(self, state: RigidBodyState):
        """Guidance + position + attitude + mixer at ``state.t``. Returns
        (ref, target, f, tau, mix), as :meth:`Stages.control`."""
        pos, att, mixer, traj = self.position, self.attitude, self.mixer, self.trajectory
        if (type(pos) is FastPositionController and type(att) is FastFiniteTimeAttitudeController
                and type(mixer) is FastMixer):
            return self._fused_control(state, pos, att, mixer, traj)
        ref = with_heading(traj.sample(state.t), self.default_yaw)
        target = pos.update(state, ref)
        f = target.f
        tau = att.update(state, target)
        return ref, target, f, tau, mixer.mix(f, tau)

    def _fused_control(self, state, pos, att, mixer, traj):
        """:meth:`control` for the fast stages (same calls, floats between)."""
        t = state.t
        if type(traj) is HelixTrajectory and traj.t_start <= t <= traj.t_end:
            t = float(t)
            rf = traj.sample_floats(t)
            if rf[15] is None:
                rf = rf[:15] + resolve_heading(None, 0.0, 0.0, self.default_yaw)
            ref = frozen_instance(FlatOutput, t=t, b=_array(rf[0:3]), v=_array(rf[3:6]),
                                  a=_array(rf[6:9]), j=_array(rf[9:12]), s=_array(rf[12:15]),
                                  yaw=rf[15], yaw_rate=rf[16], yaw_acc=rf[17])
        else:  # outside [t_start, t_end] (held boundary), non-finite t, other trajectories
            ref, rf = with_heading(traj.sample(t), self.default_yaw), None
        try:
            target, (R9, o0, o1, o2, Rd9, W0, W1, W2, X0, X1, X2) = pos.update_floats(
                state, ref, rf)
        except (ZeroDivisionError, OverflowError):
            _raise_non_finite(state, ref)  # as FastPositionController.update
        f = target.f
        t0, t1, t2 = att.torque_floats(R9, o0, o1, o2, Rd9, W0, W1, W2, X0, X1, X2)
        if not math.isfinite(t0 + t1 + t2):
            tau = att.update(state, target)  # raises the reference's error, as update()
            return ref, target, f, tau, mixer.mix(f, tau)
        return ref, target, f, _array((t0, t1, t2)), mixer.mix_floats(f, t0, t1, t2)


def build_stages(sc: Scenario, trajectory=None, attitude=None, fast: bool = True) -> Stages:
    """Stages for a scenario; ``trajectory`` / ``attitude`` override the configured ones
    (e.g. a baseline attitude law with the same ``update(state, target)`` contract).

    ``fast`` (default) builds the fast scalar forms of the laws (core/laws/), which agree
    with the reference forms to round-off (test/test_laws_*.py) and run ~10× faster;
    ``fast=False`` builds the reference forms (the paper's equations on arrays).
    """
    veh = sc.vehicle
    traj = trajectory if trajectory is not None else trajectory_from_config(sc.trajectory)
    plant = LGVI(veh.mass, veh.J, sc.sim.h, g=veh.g, method=sc.sim.integrator)
    if fast:
        pos = FastPositionController(veh.mass, veh.g, sc.position, sc.sim.h)
        att = (attitude if attitude is not None
               else FastFiniteTimeAttitudeController(veh.J, sc.attitude))
        return FastStages(traj, pos, att, FastMixer(veh.rotor), plant,
                          sc.position.default_yaw)
    pos = PositionController(veh.mass, veh.g, sc.position, sc.sim.h)
    att = attitude if attitude is not None else FiniteTimeAttitudeController(veh.J, sc.attitude)
    mixer = Mixer(veh.rotor)
    return Stages(traj, pos, att, mixer, plant, sc.position.default_yaw)


def initial_state(sc: Scenario) -> RigidBodyState:
    """b(0), v(0), R(0), Ω(0) of the scenario, core frame."""
    sm = sc.sim
    return RigidBodyState(R=matrix_from_quat_wxyz(sm.quat0_wxyz), b=np.array(sm.b0, float),
                          v=np.array(sm.v0, float), Omega=np.array(sm.Omega0, float), t=0.0)


LOG_FIELDS = {
    # name: shape per sample (all core frame, SI)
    't': (), 'b': (3,), 'v': (3,), 'R': (3, 3), 'Omega': (3,),
    'b_d': (3,), 'v_d': (3,), 'a_d': (3,), 'yaw_d': (),
    'R_d': (3, 3), 'Omega_d': (3,), 'dOmega_d': (3,), 'phi_c': (3,),
    'f_cmd': (), 'tau_cmd': (3,), 'f_applied': (), 'tau_applied': (3,),
    'rotor_speed': (4,), 'omega_sq_unsat': (4,), 'saturated': (),
    'Phi': (), 'omega_err': (3,), 'pos_err': (3,), 'vel_err': (3,), 's_d_branch': (),
}


def run_closed_loop(sc: Scenario, stages: Stages | None = None, progress=None,
                    disturbance=None):
    """Run a scenario offline. Returns (log dict of arrays with N+1 rows, metrics dict).

    ``progress``: optional callable(k, N) for a progress bar. ``disturbance``: optional
    callable(t, state) -> (force_ned (3,), torque_frd (3,)) added in the plant.

    The scenario's ``disturbance.*`` / ``model_error.*`` / ``odom_noise.*`` parameters
    (core/disturbances.py; all off by default) act on the simulated world only: the
    controllers keep ``vehicle.*`` and see the measured state, the plant is the perturbed
    vehicle, and the log's errors are of the true state.
    """
    st = stages if stages is not None else build_stages(sc)
    N = sc.sim.steps
    h = sc.sim.h
    log = {k: np.zeros((N + 1,) + s) for k, s in LOG_FIELDS.items()}
    state = initial_state(sc)
    world_cfg = dist.config_from_flat(sc.flat.get('simulator', {}))
    world = dist.SimulatedWorld.from_config(world_cfg)
    plant = st.plant
    if world_cfg.has_model_error:
        m_p, J_p = dist.plant_mass_inertia(sc.vehicle.mass, sc.vehicle.J, world_cfg)
        plant = LGVI(m_p, J_p, h, g=sc.vehicle.g, method=sc.sim.integrator)
    # the log's rows written straight into its arrays (one row view per field and step
    # would cost more than the values: no per-step dict, no dataclasses.replace)
    (L_t, L_b, L_v, L_R, L_Omega, L_bd, L_vd, L_ad, L_yaw, L_Rd, L_Wd, L_dWd, L_phi, L_f,
     L_tau, L_fa, L_taua, L_rs, L_usq, L_sat, L_Phi, L_werr, L_perr, L_verr,
     L_branch) = (log[k] for k in (
        't', 'b', 'v', 'R', 'Omega', 'b_d', 'v_d', 'a_d', 'yaw_d', 'R_d', 'Omega_d',
        'dOmega_d', 'phi_c', 'f_cmd', 'tau_cmd', 'f_applied', 'tau_applied', 'rotor_speed',
        'omega_sq_unsat', 'saturated', 'Phi', 'omega_err', 'pos_err', 'vel_err',
        's_d_branch'))
    subtract, isfinite = np.subtract, math.isfinite
    speed_max = world_cfg.rotor_speed_max
    for k in range(N + 1):
        t = k * h  # exact instants, no accumulated round-off
        state = RigidBodyState(R=state.R, b=state.b, v=state.v, Omega=state.Omega, t=t)
        ref, target, f, tau, mix = st.control(world.measure(state))
        Q, omega = attitude_errors(state.R, state.Omega, target.R_d, target.Omega_d)
        L_t[k] = t
        L_b[k] = state.b
        L_v[k] = state.v
        L_R[k] = state.R
        L_Omega[k] = state.Omega
        L_bd[k] = ref.b
        L_vd[k] = ref.v
        L_ad[k] = ref.a
        L_yaw[k] = ref.yaw
        L_Rd[k] = target.R_d
        L_Wd[k] = target.Omega_d
        L_dWd[k] = target.dOmega_d
        L_phi[k] = target.phi_c
        L_f[k] = f
        L_tau[k] = tau
        L_fa[k] = mix.f
        L_taua[k] = mix.tau
        L_rs[k] = mix.omega
        L_usq[k] = mix.omega_sq_unsat
        L_sat[k] = float(mix.saturated)
        L_Phi[k] = principal_angle(Q.tolist())  # floats: the same arithmetic, no indexing
        L_werr[k] = omega
        subtract(state.b, ref.b, out=L_perr[k])
        subtract(state.v, ref.v, out=L_verr[k])
        L_branch[k] = target.s_d_branch
        if progress is not None:
            progress(k, N)
        if k == N:
            break
        fe, te = world.external_wrench(t, state)
        if disturbance is not None:
            fu, tu = disturbance(t, state)
            fe = fu if fe is None else fe + np.asarray(fu, float)
            te = tu if te is None else te + np.asarray(tu, float)
        f_p, tau_p = mix.f, mix.tau
        if speed_max > 0.0:
            f_p, tau_p = st.mixer.wrench_from_omega_sq(
                np.square(dist.clip_rotor_speeds(mix.omega, world_cfg)))
        state = plant.step(state, f_p, tau_p, force_ext_ned=fe, torque_ext_frd=te)
        if not all(map(isfinite, state.b.tolist() + state.R.ravel().tolist())):
            raise FloatingPointError(f'closed loop diverged at t = {state.t:.3f} s (non-finite)')
    metrics = metrics_from_log(log, h, N)
    return log, metrics


def metrics_from_log(log: dict, h: float, steps: int) -> dict:
    """DESIGN §8 metrics of a closed-loop log (same function the bag analysis uses)."""
    return compute_metrics(
        t=log['t'], pos_err=np.linalg.norm(log['pos_err'], axis=1), Phi=log['Phi'],
        f_cmd=log['f_cmd'], tau_cmd=log['tau_cmd'], omega_sq_unsat=log['omega_sq_unsat'],
        h=h, steps=steps, f_applied=log['f_applied'], tau_applied=log['tau_applied'],
        saturated=log['saturated'], omega_err=log['omega_err'])


def realtime_factor(elapsed_s: float, sc: Scenario) -> float:
    """Simulated time over wall time."""
    return sc.sim.T / elapsed_s if elapsed_s > 0 else math.inf
