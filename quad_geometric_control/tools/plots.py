"""The paper's Figures 2–5, the rotor speeds and the mixer's feasibility from a flight log,
as PNG files.

The log is the dict of arrays of ``core.closed_loop.LOG_FIELDS`` (core frame, NED/FRD);
``qgc-sim`` passes the offline log, ``qgc-analyze`` the same dict rebuilt from a bag.
Plots show the core frame the paper uses (z down), labelled so.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

FIGURES = ('fig2_path_3d.png', 'fig3_attitude_error.png', 'fig4_position_velocity_error.png',
           'fig5_thrust_torque.png', 'rotor_speeds.png', 'mixer_feasibility.png')


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def write_figures(log: dict, out_dir, title: str = '', waypoints_ned=None,
                  rotor_band=None, rotors: bool = True) -> list[Path]:
    """Write the figures of :data:`FIGURES` into ``out_dir`` (the first four only without
    ``rotors``: a MAVLink flight, where PX4 mixes); return their paths.

    ``rotor_band``: (ω_min, ω_max) rad/s of the mixer, drawn in the feasibility figure."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = log['t']
    paths = []

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection='3d')
    ax.plot(*log['b_d'].T, 'k--', lw=1, label='desired $b_d$')
    ax.plot(*log['b'].T, 'C0', lw=1.5, label='vehicle $b$')
    ax.scatter(*log['b'][0], color='C3', label='start')
    if waypoints_ned is not None and len(waypoints_ned):
        w = np.asarray(waypoints_ned)
        ax.scatter(w[:, 0], w[:, 1], w[:, 2], color='C2', marker='^', s=40, label='waypoints')
    ax.set_xlabel('x north [m]')
    ax.set_ylabel('y east [m]')
    ax.set_zlabel('z down [m]')
    ax.invert_zaxis()
    ax.legend(loc='upper left')
    ax.set_title(f'Fig. 2 — trajectory {title}')
    paths.append(_save(fig, out / FIGURES[0], plt))

    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    axs[0].semilogy(t, np.maximum(np.degrees(log['Phi']), 1e-12))
    axs[0].set_ylabel(r'$\Phi$ [deg]')
    axs[0].set_title(f'Fig. 3 — attitude error and angular velocity error {title}')
    axs[0].grid(True, which='both', alpha=0.3)
    for i, c in enumerate('xyz'):
        axs[1].plot(t, log['omega_err'][:, i], label=rf'$\omega_{c}$')
    axs[1].set_ylabel(r'$\omega = \Omega - Q^T\Omega_d$ [rad/s]')
    axs[1].set_xlabel('t [s]')
    axs[1].legend()
    axs[1].grid(True, alpha=0.3)
    paths.append(_save(fig, out / FIGURES[1], plt))

    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, c in enumerate(('x', 'y', 'z')):
        axs[0].plot(t, log['pos_err'][:, i], label=rf'$\tilde b_{c}$')
        axs[1].plot(t, log['vel_err'][:, i], label=rf'$\tilde v_{c}$')
    axs[0].set_ylabel('position error [m] (NED)')
    axs[1].set_ylabel('velocity error [m/s] (NED)')
    axs[1].set_xlabel('t [s]')
    axs[0].set_title(f'Fig. 4 — position and velocity tracking errors {title}')
    for a in axs:
        a.legend()
        a.grid(True, alpha=0.3)
    paths.append(_save(fig, out / FIGURES[2], plt))

    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    axs[0].plot(t, log['f_cmd'], label='commanded f (eq. 18)')
    axs[0].plot(t, log['f_applied'], '--', label='applied by the actuators')
    axs[0].set_ylabel('thrust f [N]')
    axs[0].legend()
    for i in range(3):
        axs[1].plot(t, log['tau_cmd'][:, i], label=rf'$\tau_{i + 1}$ cmd')
        axs[1].plot(t, log['tau_applied'][:, i], '--', color=f'C{i}', lw=0.8,
                    label=rf'$\tau_{i + 1}$ applied')
    axs[1].set_ylabel('torque [N m] (FRD)')
    axs[1].set_xlabel('t [s]')
    axs[1].legend(ncol=2, fontsize=8)
    axs[0].set_title(f'Fig. 5 — thrust and torques {title}')
    for a in axs:
        a.grid(True, alpha=0.3)
    paths.append(_save(fig, out / FIGURES[3], plt))

    if not rotors:
        return paths
    plant_w = log.get('rotor_speed_plant')
    simulated = plant_w is not None and bool(np.all(np.isfinite(plant_w)))
    fig, ax = plt.subplots(figsize=(8, 4))
    for i in range(4):
        ax.plot(t, log['rotor_speed'][:, i], color=f'C{i}', label=f'rotor {i + 1} command')
        if simulated:
            ax.plot(t, plant_w[:, i], '--', color=f'C{i}', lw=0.8,
                    label=f'rotor {i + 1} simulated')
    ax.set_ylabel('rotor speed [rad/s]')
    ax.set_xlabel('t [s]')
    note = '' if simulated else '; not simulated: ideal actuators'
    ax.set_title(f'Rotor speeds (eq. 44, saturated{note}) {title}')
    ax.legend(ncol=2, fontsize=8)
    ax.grid(True, alpha=0.3)
    paths.append(_save(fig, out / FIGURES[4], plt))

    paths.append(_feasibility_figure(log, out / FIGURES[5], plt, title, rotor_band,
                                     clipped=simulated))
    return paths


def _feasibility_figure(log, path: Path, plt, title: str, rotor_band, clipped: bool) -> Path:
    """Eq. (44)'s unclipped ω̄² = K⁻¹[f, τ] per rotor against the rotors' band, and the
    running fraction of infeasible samples (what the mixer had to change)."""
    t = log['t']
    w2 = np.asarray(log['omega_sq_unsat'], dtype=float)
    bad = np.asarray(log['saturated'], dtype=float) > 0.5
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True,
                            gridspec_kw={'height_ratios': (2, 1)})
    if rotor_band is not None:
        lo, hi = rotor_band
        axs[0].axhspan(lo * lo, hi * hi, color='0.85', label=r'rotor band $[\bar\omega_{min}^2,'
                       r' \bar\omega_{max}^2]$')
        # linear inside the band, logarithmic beyond: the band stays readable next to
        # commands two orders of magnitude outside it
        axs[0].set_yscale('symlog', linthresh=hi * hi)
    axs[0].axhline(0.0, color='k', lw=0.6)
    for i, style in enumerate(('-', '-', '--', '--')):
        axs[0].plot(t, w2[:, i], style, color=f'C{i}', lw=0.9, label=f'rotor {i + 1}')
    axs[0].set_ylabel(r'$\bar\omega_i^2 = K^{-1}[f, \tau]$ [rad$^2$/s$^2$]')
    axs[0].set_title('Mixer feasibility (eq. 44 unclipped; '
                     + ('the rotors got the saturated command' if clipped
                        else 'ideal actuators: nothing clipped') + f') {title}')
    axs[0].legend(ncol=3, fontsize=8)
    axs[0].grid(True, alpha=0.3)
    axs[1].fill_between(t, 0.0, 1.0, where=bad, step='mid', color='C3', alpha=0.25,
                        label='infeasible sample')
    axs[1].plot(t, np.cumsum(bad) / np.arange(1, len(t) + 1), 'C3',
                label=f'fraction so far (all: {100 * bad.mean():.1f} %)')
    axs[1].set_ylim(0.0, 1.05)
    axs[1].set_ylabel('infeasible')
    axs[1].set_xlabel('t [s]')
    axs[1].legend(fontsize=8)
    axs[1].grid(True, alpha=0.3)
    return _save(fig, path, plt)


def _save(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
