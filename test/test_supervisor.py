"""Bring-up's supervisor (tools/bringup.py) on plain processes, without ROS: respawn with
a limit and a doubling backoff, the end node's status, a respawned node's new command."""
from __future__ import annotations

import re
import sys

from quad_geometric_control.tools.bringup import Proc, Supervisor, recording_incomplete


def _proc(tmp_path, name, code):
    return Proc(name, [sys.executable, '-c', code], tmp_path / f'{name}.log', env={})


def test_a_node_that_keeps_dying_is_respawned_with_backoff_then_the_run_stops(tmp_path):
    lines = []
    crasher = _proc(tmp_path, 'crasher', 'import sys; sys.exit(7)')
    end = _proc(tmp_path, 'end', 'import time; time.sleep(60)')
    sup = Supervisor([crasher, end], respawn=True, log=lines.append, max_restarts=3,
                     backoff_s=(0.1, 0.3))
    sup.start_all(settle_s=0.0)
    status = sup.run('end', timeout_s=30.0)
    assert status == 1, lines
    assert crasher.restarts == 3
    waits = [float(w) for w in re.findall(r'respawning crasher in ([\d.]+) s', '\n'.join(lines))]
    assert waits == [0.1, 0.2, 0.3]                  # doubling, capped
    assert any('crasher died 4 times: no more respawns' in x for x in lines), lines
    assert end.poll() is not None                    # the rest was stopped


def test_the_end_nodes_own_status_is_the_runs(tmp_path):
    end = _proc(tmp_path, 'end', 'import sys; sys.exit(3)')
    sup = Supervisor([end], respawn=True, log=lambda m: None)
    sup.start_all(settle_s=0.0)
    assert sup.run('end', timeout_s=30.0) == 3      # never respawned: its status is the run's


def test_a_respawned_node_gets_its_restart_command(tmp_path):
    marker = tmp_path / 'second'
    rec = _proc(tmp_path, 'recorder', 'import sys; sys.exit(2)')
    rec.restart_cmd = lambda k: [sys.executable, '-c',
                                 f'open({str(marker)!r} + "{k}", "w").close()']
    end = _proc(tmp_path, 'end', 'import time; time.sleep(60)')
    sup = Supervisor([rec, end], respawn=True, log=lambda m: None, max_restarts=1,
                     backoff_s=(0.05, 0.05))
    sup.start_all(settle_s=0.0)
    assert sup.run('end', timeout_s=30.0) == 1       # the second one exits 0: not the end
    assert (tmp_path / 'second1').exists() and rec.restarts == 1
    # and the recording is reported incomplete, naming the segments
    why = recording_incomplete(tmp_path / 'bag', rec)
    assert why.startswith('the recorder was restarted 1 time(s)') and 'bag.1' in why


def test_bringup_gives_bridge_and_test_vehicle_the_signing_key(tmp_path):
    """--signing-key-file reaches both ends of the MAVLink link (the bridge's parameter and
    the test vehicle's option), as an absolute path."""
    from types import SimpleNamespace

    from quad_geometric_control.configs import config_path
    from quad_geometric_control.core.params import load_scenario
    from quad_geometric_control.tools.bringup import mavlink_bridge_params, vehicle_command
    key = tmp_path / 'key'
    key.write_bytes(bytes(range(32)))
    sc = load_scenario(config_path('waypoint_flight.yaml'))
    args = SimpleNamespace(mavlink_port=14540, duration=5.0, bridge_mode=None,
                           signing_key_file=str(key))
    assert mavlink_bridge_params(args, sc, tmp_path)['signing_key_file'] == str(key.resolve())
    cmd = vehicle_command(14540, sc, signing_key_file=str(key))
    assert cmd[cmd.index('--signing-key-file') + 1] == str(key.resolve())
    args.signing_key_file = None
    assert 'signing_key_file' not in mavlink_bridge_params(args, sc, tmp_path)
    assert '--signing-key-file' not in vehicle_command(14540, sc)
