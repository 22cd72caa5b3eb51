"""Flights on a real PX4 SITL (SIH quadrotor), started by the test from a PX4 build.

Skipped unless ``QGC_PX4_SITL_DIR`` names a PX4 ``build/px4_sitl_default`` directory
(PX4 is built separately, following PX4's documentation; nothing of it is in this
repository). ``QGC_PX4_INSTANCE`` (default 0) picks the instance: PX4 then uses UDP
14540+i / 14580+i (offboard link) and 19410+i (SIH ground truth) on loopback.

The fixture starts ``bin/px4`` with the SIH environment and a ``px4-rc.params`` file
(first on ``PATH``, sourced by PX4's rcS before EKF2 starts) holding the parameters of
docs/mavlink.md, and the test starts the bridge at once: the bridge must wait for PX4's
pre-arm checks and a settled estimate by itself, take off, fly, and hand the vehicle
to HOLD.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

PX4_DIR = os.environ.get('QGC_PX4_SITL_DIR')
INSTANCE = int(os.environ.get('QGC_PX4_INSTANCE', '0'))
REPO = Path(__file__).resolve().parents[1]
PARAMS = """#!/bin/sh
param set COM_RC_IN_MODE 4
param set COM_RCL_EXCEPT 4
param set NAV_RCL_ACT 0
param set NAV_DLL_ACT 0
param set EKF2_HGT_REF 0
param set EKF2_BARO_NOISE 0.1
param set EKF2_ACC_NOISE 1.0
param set EKF2_GYR_NOISE 0.1
param set EKF2_GPS_DELAY 0
param set EKF2_GPS_V_NOISE 0.1
param set SDLOG_MODE -1
"""
# SIH: 1 kg, 4 x 5 N rotors linear in u: the true hover thrust is 9.81 / 20
SIH_HOVER_THRUST = 9.81 / 20.0

if PX4_DIR is None or not (Path(PX4_DIR) / 'bin' / 'px4').exists():
    pytest.skip('no PX4 SITL: set QGC_PX4_SITL_DIR to a PX4 build/px4_sitl_default '
                'directory (PX4 built separately) to fly these tests', allow_module_level=True)


@pytest.fixture
def px4(tmp_path):
    """A fresh PX4 SIH instance; stopped (SIGTERM, then SIGKILL) after the test."""
    work = tmp_path / 'px4'
    (work / 'rc').mkdir(parents=True)
    rc = work / 'rc' / 'px4-rc.params'
    rc.write_text(PARAMS)
    rc.chmod(0o755)
    build = Path(PX4_DIR)
    env = dict(os.environ, PX4_SIM_MODEL='sihsim_quadx', PX4_SIMULATOR='sihsim', HEADLESS='1',
               PATH=f'{work / "rc"}:{os.environ.get("PATH", "")}')
    log = open(work / 'px4.log', 'wb')
    proc = subprocess.Popen([str(build / 'bin' / 'px4'), '-d', '-i', str(INSTANCE), '-w',
                             str(work), str(build / 'etc')], cwd=work, env=env, stdout=log,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 60.0
    while b'Startup script returned successfully' not in (work / 'px4.log').read_bytes():
        assert proc.poll() is None and time.monotonic() < deadline, \
            (work / 'px4.log').read_text(errors='replace')[-3000:]
        time.sleep(0.2)
    yield proc, work
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    log.close()


def bringup(out: Path, scenario: str, mode: str, duration: float, domain: int):
    cmd = [sys.executable, '-m', 'quad_geometric_control.tools.bringup',
           str(REPO / 'config' / scenario), '--out', str(out), '--plant', 'mavlink',
           '--external-vehicle', '--mavlink-port', str(14540 + INSTANCE), '--bridge-mode',
           mode, '--duration', str(duration), '--domain-id', str(domain), '--timeout', '180']
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)


@pytest.mark.parametrize('mode', ['attitude', 'body_rates'])
def test_px4_waits_for_health_takes_off_hovers_and_holds(px4, tmp_path, mode):
    from graph_util import fresh_domain_id
    out = tmp_path / 'run'
    res = bringup(out, 'px4_waypoints.yaml', mode, 25.0, fresh_domain_id())
    bridge = (out / 'logs' / 'mavlink_bridge.log').read_text(errors='replace')
    guidance = (out / 'logs' / 'guidance.log').read_text(errors='replace')
    assert res.returncode == 0, res.stdout[-3000:] + bridge[-3000:]
    # started right after PX4's boot: the bridge waited and said for what
    assert re.search(r'waiting for (SYS_STATUS|the vehicle.s pre-arm|ESTIMATOR_STATUS|the '
                     r'estimator|the estimate to settle)', bridge), bridge[:3000]
    assert 'takeoff: climb' in guidance and 'takeoff: plan: on the plan' in guidance, guidance
    stats = json.loads((out / 'bridge_stats.json').read_text())
    assert stats['health']['reason'] == 'ready'
    # the online estimate finds SIH's hover thrust (1 kg, 20 N at u = 1: 0.4905): its
    # filter std after ~20 s of hover is < 0.005; 0.015 leaves room for SIH's drag and the
    # EKF's velocity noise entering the 0.2 s window means
    assert abs(stats['thrust']['hover_thrust'] - SIH_HOVER_THRUST) < 0.015, stats['thrust']
    assert stats['link_rx']['malformed'] == 0 and stats['targets_rejected'] == 0
    assert 'vehicle confirmed AUTO.LOITER' in bridge


def test_px4_flies_the_paper_helix_from_the_ground(px4, tmp_path):
    from graph_util import fresh_domain_id
    out = tmp_path / 'run'
    res = bringup(out, 'px4_helix.yaml', 'attitude', 40.0, fresh_domain_id())
    guidance = (out / 'logs' / 'guidance.log').read_text(errors='replace')
    assert res.returncode == 0, res.stdout[-3000:]
    # the helix starts at ground level (z = 0): shifted up to 1 m above the ground point
    # (the estimate at rest, within ~0.1 m of where the plan's frame puts the ground)
    shift = re.search(r'shifted up by ([0-9.]+) m', guidance)
    assert shift is not None and abs(float(shift.group(1)) - 1.0) < 0.15, guidance
    assert 'plan clock started' in guidance and 'on the plan' in guidance
    # tracking over the helix, from the end of the join (the plan's clock at full rate) to
    # the helix's end, 20 s of plan time after the plan clock started, T/2 later on the wall
    # clock. Measured here with px4_helix.yaml (10 s clock ramp): RMS 0.092 and 0.098 m
    # (max 0.20 m; docs/mavlink.md). The bound is the target, 0.15 m: a join that
    # rings the loop (a 3 s ramp: 0.31 m) or a wrong frame or thrust map fails it
    from quad_geometric_control.tools.bag_analysis import analyze_bag
    start = re.search(r'plan clock started at t = ([0-9.]+) s; joining it in ([0-9.]+) s',
                      guidance)
    t_plan, join = float(start.group(1)), float(start.group(2))
    m = analyze_bag(out / 'bag', out / 'analysis', scenario=str(REPO / 'config' /
                                                                'px4_helix.yaml'),
                    window=(t_plan + join, t_plan + 0.5 * join + 20.0), plots=False)
    print(f"\nhelix on PX4: RMS {m['rms_position_error_m']:.3f} m, max "
          f"{m['max_position_error_m']:.3f} m, lag {m['tracking_lag_s']:.3f} s")
    # the bag covers the window (analyze_bag cuts a window to the stamps it has)
    assert m['T_s'] >= 0.95 * (20.0 - 0.5 * join), m
    assert m['rms_position_error_m'] < 0.15, m


def test_px4_square_through_our_bridge_and_through_px4s_own_controller(px4, tmp_path):
    """qgc-px4-compare on a fresh PX4: the README's square in attitude, body_rates and
    PX4's own position controller (pos/vel/acc feed-forward of the same reference), each
    from the ground, each landing before the next. Ours (eq. 17–25 with PX4's attitude
    or rate loop, px4_waypoints.yaml: SIH's drag fed forward, odom velocity consistent with
    EKF2's position) tracks the estimate at under half PX4's own controller's error. Measured
    here: attitude 0.074 m RMS (max 0.12 m), body rates 0.081 m (0.15 m), PX4's own ~0.40 m
    (issue 12: 0.41 m); the bound 0.5× is the issue's target, ~2.5× ours: SIH's GPS noise
    moves a run by ~0.02 m RMS. Ours has no lag to speak of (drag fed forward)."""
    from graph_util import fresh_domain_id
    from quad_geometric_control.tools.px4_compare import main
    out = tmp_path / 'compare'
    rc = main(['--out', str(out), '--mavlink-port', str(14540 + INSTANCE),
               '--domain-id', str(fresh_domain_id())])
    res = json.loads((out / 'compare.json').read_text())
    assert rc == 0, res
    print('\n' + json.dumps({m: {k: res[m][k] for k in ('rms_position_error_m',
                                                        'max_position_error_m', 'tracking_lag_s')}
                             for m in res}))
    own = res['position']['rms_position_error_m']
    for mode in ('attitude', 'body_rates'):
        assert res[mode]['rms_position_error_m'] < 0.5 * own, res
        assert res[mode]['tracking_lag_s'] < res['position']['tracking_lag_s']
    assert (out / 'compare.png').exists()
