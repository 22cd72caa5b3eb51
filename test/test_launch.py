"""launch/helix.launch.py starts what qgc-bringup starts.

``launch`` and ``launch_ros`` are not on PyPI (no ``ros-launch*`` / ``ros-jazzy-launch*``
wheels), so here the file is checked from its syntax tree: its arguments, the nodes of
each plant, that every parameter it passes is one the node declares, the start gate, a
new bag directory per launch and the shutdown at the end of the run. Where launch_ros is
importable (a ROS 2 install) the description is also generated and walked.
"""
from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

from quad_geometric_control.core.params import node_specs
from quad_geometric_control.tools.bringup import start_gate

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / 'launch' / 'helix.launch.py'
TREE = ast.parse(LAUNCH.read_text())
SIM_GRAPH = {'recorder', 'guidance', 'position_control', 'attitude_control', 'mixer',
             'simulator'}
MAVLINK_GRAPH = {'recorder', 'guidance', 'position_control', 'mavlink_bridge'}
CHAIN_NODES = ('guidance', 'position_control', 'attitude_control', 'mixer')
# compose:=true: the chain's nodes of each plant are one control_chain process
COMPOSED = {'sim': {'recorder', 'control_chain', 'simulator'},
            'mavlink': {'recorder', 'control_chain', 'mavlink_bridge'}}
# each condition of the launch file: the (plant, composed) runs that start its nodes
CONDITIONS = {'sim': {('sim', False), ('sim', True)},
              'mavlink': {('mavlink', False), ('mavlink', True)},
              'sim_separate': {('sim', False)}, 'sim_composed': {('sim', True)},
              'mavlink_separate': {('mavlink', False)},
              'mavlink_composed': {('mavlink', True)}}


def _arguments() -> dict:
    (node,) = [n for n in ast.walk(TREE) if isinstance(n, ast.Assign)
               and any(getattr(t, 'id', '') == 'ARGUMENTS' for t in n.targets)]
    return {k.value: v for k, v in zip(node.value.keys, node.value.values)}


def _node_calls() -> list[tuple[str, str, list[str]]]:
    """(executable, condition variable, parameter names) of every ``_node(...)``."""
    out = []
    for n in ast.walk(TREE):
        if isinstance(n, ast.Call) and getattr(n.func, 'id', '') == '_node':
            exe, cond = n.args[0].value, n.args[1]
            cond = cond.id if isinstance(cond, ast.Name) else ast.unparse(cond)
            names = [k.value for d in n.args[2:] if isinstance(d, ast.Dict)
                     for k in d.keys]
            names += [k for d in n.args[2:] if isinstance(d, ast.Name)
                      for k in _dict_named(d.id)]
            out.append((exe, cond, names))
    return out


def _dict_named(name: str) -> list[str]:
    (node,) = [n for n in ast.walk(TREE) if isinstance(n, ast.Assign)
               and any(getattr(t, 'id', '') == name for t in n.targets)]
    return [k.value for k in node.value.keys]


def _declared(executable: str) -> set[str]:
    """What the node (every node of control_chain) declares: core/params.py's schema."""
    nodes = CHAIN_NODES if executable == 'control_chain' else (executable,)
    return {name for n in nodes for name in node_specs(n)} | {'use_sim_time'}


def test_arguments_are_those_of_bringup():
    args = _arguments()
    assert {'scenario', 'plant', 'mode', 'namespace', 'record', 'storage', 'bag_dir',
            'test_vehicle'} <= set(args)
    choices = {k: ast.literal_eval(v.elts[2]) for k, v in args.items()}
    assert choices['plant'] == ['sim', 'mavlink']
    assert choices['mode'] == ['lockstep', 'free_running']
    assert choices['storage'] == ['mcap', 'sqlite3']
    assert choices['record'] == ['true', 'false']
    # bag_dir: a new directory per launch (time and process id), the recorder refuses
    # an existing one
    default = ast.unparse(args['bag_dir'].elts[0])
    assert 'time.strftime' in default and 'os.getpid()' in default


def test_each_plant_starts_the_nodes_bringup_starts():
    calls = _node_calls()
    runs = {(p, c): set() for p in ('sim', 'mavlink') for c in (False, True)}
    for exe, cond, _ in calls:
        if cond in CONDITIONS:
            for run in CONDITIONS[cond]:
                runs[run].add(exe)
        elif exe == 'simulator':  # made by _simulator, an OpaqueFunction under plant:=sim
            assert cond == 'None'
            assert 'OpaqueFunction(function=_simulator, condition=sim)' in LAUNCH.read_text()
            runs['sim', False].add(exe)
            runs['sim', True].add(exe)
        else:
            assert exe == 'recorder' and cond.startswith('IfCondition(recording')
            for started in runs.values():
                started.add(exe)
    assert runs['sim', False] == SIM_GRAPH
    assert runs['mavlink', False] == MAVLINK_GRAPH
    assert runs['sim', True] == COMPOSED['sim']
    assert runs['mavlink', True] == COMPOSED['mavlink']
    # the conditions are what their names say
    src = LAUNCH.read_text()
    assert 'sim_composed = IfCondition(AndSubstitution(is_sim, composed))' in src
    assert 'mavlink_separate = IfCondition(AndSubstitution(is_mavlink, NotSubstitution(' \
        'composed)))' in src
    # every executable is one setup.py installs for ros2 run
    setup = (REPO / 'setup.py').read_text()
    for exe, _, _ in calls:
        assert f"('{exe}', 'quad_geometric_control.ros." in setup, exe


def test_every_parameter_passed_is_declared_by_its_node():
    for exe, _, names in _node_calls():
        unknown = set(names) - _declared(exe)
        assert not unknown, (exe, unknown)
    sim = [names for exe, _, names in _node_calls() if exe == 'simulator'][0]
    assert {'mode', 'start_gate', 'start_settle_s'} <= set(sim)
    rec = [names for exe, _, names in _node_calls() if exe == 'recorder'][0]
    assert set(rec) == {'output_dir', 'storage', 'scenario_file'}   # the bag carries its scenario


def test_start_gate_is_bringups():
    src = LAUNCH.read_text()
    assert 'from quad_geometric_control.tools.bringup import start_gate' in src
    # the launch's gate: the scenario's actuators, whether the recorder runs and whether
    # the chain is composed
    assert ("start_gate(record=LaunchConfiguration('record').perform(context) == 'true', "
            "compose=LaunchConfiguration('compose').perform(context) == 'true', "
            "ideal=ideal == 'ideal')") in ' '.join(src.split())
    # the gate counts every reader of the chain: 3 stages read odom, one reads each other
    # topic, and the recorder reads them all
    assert start_gate(True)['start_gate'] == ('odom:4,reference:2,attitude_target:2,'
                                              'wrench_cmd:2,rotor_cmd:2')
    assert start_gate(False) == {'start_gate': 'odom:3,reference:1,attitude_target:1,'
                                               'wrench_cmd:1,rotor_cmd:1',
                                 'start_settle_s': 0.0}
    # ideal actuators: the simulator reads wrench_cmd (beside the mixer), nobody but the
    # recorder rotor_cmd
    assert start_gate(True, ideal=True)['start_gate'] == (
        'odom:4,reference:2,attitude_target:2,wrench_cmd:3,rotor_cmd:1')
    assert start_gate(False, ideal=True)['start_gate'] == (
        'odom:3,reference:1,attitude_target:1,wrench_cmd:2,rotor_cmd:0')
    # composed: the process has one odom reader, the chain's own topics stay inside it
    assert start_gate(True, compose=True)['start_gate'] == (
        'odom:2,reference:1,attitude_target:1,wrench_cmd:1,rotor_cmd:2')
    # then the writers' own discovery of the recorder: longer for one composed participant
    assert start_gate(True)['start_settle_s'] == 1.0
    assert start_gate(True, compose=True)['start_settle_s'] == 4.0


def test_the_end_of_the_run_shuts_the_launch_down():
    handlers = [n for n in ast.walk(TREE) if isinstance(n, ast.Call)
                and getattr(n.func, 'id', '') == 'OnProcessExit']
    assert len(handlers) == 1
    text = ast.unparse(handlers[0])
    assert 'target_action=action' in text and 'Shutdown(' in text
    calls = {ast.unparse(n) for n in ast.walk(TREE) if isinstance(n, ast.Call)
             and getattr(n.func, 'id', '') == '_shutdown_on_exit'}
    assert calls == {"_shutdown_on_exit('simulator', simulator)",
                     "_shutdown_on_exit('mavlink_bridge', bridge)"}


def test_launch_description_where_launch_ros_is_installed():
    pytest.importorskip('launch_ros', reason='launch_ros is not on PyPI: no ROS 2 install')
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument
    from launch_ros.actions import Node
    spec = importlib.util.spec_from_file_location('helix_launch', LAUNCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ld = mod.generate_launch_description()
    assert isinstance(ld, LaunchDescription)
    names = {e.name for e in ld.entities if isinstance(e, DeclareLaunchArgument)}
    assert set(_arguments()) == names
    nodes = [e for e in ld.entities if isinstance(e, Node)]
    assert len(nodes) == len(_node_calls())


FLEET_LAUNCH = REPO / 'launch' / 'fleet.launch.py'


def test_the_fleet_launch_starts_what_bringup_vehicles_starts():
    """launch/fleet.launch.py takes its nodes from bringup.fleet_graph (checked from its
    syntax tree), and fleet_graph is the layout of qgc-bringup --vehicles: a chain and a
    recorder in each /uavK, the plan and the start moved by the spacing, one simulator
    with the start gate of every namespace; every parameter passed is one its node
    declares."""
    from quad_geometric_control.tools.bringup import fleet_graph
    src = FLEET_LAUNCH.read_text()
    tree = ast.parse(src)
    (args,) = [n for n in ast.walk(tree) if isinstance(n, ast.Assign)
               and any(getattr(t, 'id', '') == 'ARGUMENTS' for t in n.targets)]
    assert {k.value for k in args.value.keys} == {
        'vehicles', 'spacing', 'scenario', 'mode', 'record', 'storage', 'bag_dir', 'compose'}
    assert 'from quad_geometric_control.tools.bringup import fleet_graph' in src
    assert 'Shutdown(' in src and 'OnProcessExit(' in src
    scen = str(REPO / 'config' / 'paper_helix.yaml')
    for compose in (False, True):
        nodes = fleet_graph(scen, 3, 2.5, '/tmp/bags', compose=compose)
        chain = ['control_chain'] if compose else list(CHAIN_NODES)
        for k in (1, 2, 3):
            ns = f'/uav{k}'
            assert [e for e, n, _ in nodes if n == ns] == ['recorder', *chain]
            rec = next(p for e, n, p in nodes if n == ns and e == 'recorder')
            assert rec['output_dir'] == f'/tmp/bags/uav{k}'
            plan = next(p for e, n, p in nodes if n == ns and e == chain[0])
            assert plan['trajectory.offset_ned'] == [0.0, 2.5 * (k - 1), 0.0]
        (sim,) = [p for e, n, p in nodes if e == 'simulator']
        assert sim['fleet.namespaces'] == ['uav1', 'uav2', 'uav3']
        assert sim['fleet.initial_positions_ned'] == [1.0, 0.0, 0.0, 1.0, 2.5, 0.0,
                                                      1.0, 5.0, 0.0]
        gate = start_gate(True, compose=compose, ideal=True)
        assert sim['start_gate'] == gate['start_gate']
        for exe, _, params in nodes:
            assert set(params) <= _declared(exe), exe
    with pytest.raises(ValueError, match='at least 2 vehicles'):
        fleet_graph(scen, 1, 2.0, '/tmp/bags')
