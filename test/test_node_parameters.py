"""Node parameters at run time, over the real parameter services: every declared parameter
either applies (the node's ``LIVE``) or is read-only; arrays set as rclpy delivers them
(``array.array('d')``); every error names the node; an invalid parameter at start is a
non-zero exit status of ``python -m`` (as bring-up starts nodes).
"""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from graph_util import CONFIG, fresh_domain_id, graph_env, spin_until
from test_nodes import _overrides, ctx  # noqa: F401 (ctx: the fixture)
from quad_geometric_control.core.params import load_scenario, node_specs, spec_kind

SCEN = CONFIG / 'paper_helix.yaml'
WAYPOINTS = CONFIG / 'waypoint_flight.yaml'


class Remote:
    """Sets a node's parameters through its ``~/set_parameters`` service, as ``ros2 param
    set`` does (rclpy then hands the node array parameters as array.array)."""

    def __init__(self, ctx, node):
        self.node = node
        self.cli = rclpy.create_node('param_client', context=ctx)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(node)
        self.ex.add_node(self.cli)
        self.srv = self.cli.create_client(SetParameters, f'/{node.get_name()}/set_parameters')
        assert spin_until(self.ex, self.srv.service_is_ready, 10.0)

    def set(self, name, value):
        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        fut = self.srv.call_async(req)
        assert spin_until(self.ex, fut.done, 10.0)
        return fut.result().results[0]

    def close(self):
        self.ex.shutdown()
        self.cli.destroy_node()
        self.node.destroy_node()


def _make(ctx, name, tmp_path=None):
    """One node of each kind, with the scenario's parameters (the recorder's bag in
    ``tmp_path``)."""
    sc = load_scenario(SCEN if name != 'guidance' else WAYPOINTS)
    if name == 'recorder':
        from quad_geometric_control.ros.recorder_node import RecorderNode
        return RecorderNode(context=ctx, parameter_overrides=[
            Parameter('output_dir', value=str(tmp_path / 'bag'))])
    if name == 'guidance':
        from quad_geometric_control.ros.guidance_node import GuidanceNode as N
    elif name == 'position_control':
        from quad_geometric_control.ros.position_control_node import PositionControlNode as N
    elif name == 'attitude_control':
        from quad_geometric_control.ros.attitude_control_node import AttitudeControlNode as N
    elif name == 'mixer':
        from quad_geometric_control.ros.mixer_node import MixerNode as N
    elif name == 'simulator':
        from quad_geometric_control.ros.simulator_node import SimulatorNode as N
    else:
        from quad_geometric_control.ros.mavlink_bridge_node import MavlinkBridgeNode as N
        return N(context=ctx)    # its link opens in a timer: not spun here
    return N(context=ctx, parameter_overrides=_overrides(sc, name))


# A valid new value of every parameter a node applies at run time, and what shows it was
# applied: the node's configuration and the core object it flies with (for the two
# controllers a new stage built from it, checked below; guidance's own attributes).
LIVE = {
    'guidance': {'v_max': (1.2, lambda n: n.guidance.v_max == 1.2),
                 'a_max': (2.5, lambda n: n.guidance.a_max == 2.5),
                 'default_yaw': (0.5, lambda n: n.guidance.default_yaw == 0.5),
                 'trajectory.order': ('jerk', lambda n: n.guidance.order == 'jerk'),
                 'planning.max_poses': (20.0, lambda n: n.guidance.max_poses == 20),
                 'planning.merge_distance': (0.02, lambda n: n.guidance.merge_m == 0.02),
                 'planning.max_distance': (50.0, lambda n: n.guidance.max_distance_m == 50.0),
                 'planning.lead_s': (0.3, lambda n: n.replanner.lead_s == 0.3),
                 'planning.timeout_s': (2.0, lambda n: n.replanner.timeout_s == 2.0),
                 'geofence.enabled': (True, lambda n: n.guidance.geofence is not None),
                 'geofence.max_horizontal': (40.0, lambda n: n.guidance.geofence
                                             .max_horizontal_m == 40.0),
                 'geofence.altitude_min': (-1.0, lambda n: n.guidance.geofence
                                           .altitude_min_m == -1.0),
                 'geofence.altitude_max': (60.0, lambda n: n.guidance.geofence
                                           .altitude_max_m == 60.0)},
    'position_control': {
        'P_diag': ([30.0, 31.0, 32.0],
                   lambda n: np.diag(n.scenario.position.P).tolist() == [30.0, 31.0, 32.0]),
        'L_v_diag': ([20.0, 21.0, 22.0],
                     lambda n: np.diag(n.scenario.position.L_v).tolist() == [20.0, 21.0, 22.0]),
        's_d.method': ('heading', lambda n: n.scenario.position.s_d_method == 'heading'),
        's_d.mu': (5.0, lambda n: n.scenario.position.mu == 5.0),
        's_d.switch': (0.1, lambda n: n.scenario.position.s_d_switch == 0.1),
        's_d.return': (0.5, lambda n: n.scenario.position.s_d_return == 0.5),
        'omega_d.method': ('analytic',
                           lambda n: n.scenario.position.omega_d_method == 'analytic'),
        'thrust_margin': (0.5, lambda n: n.scenario.position.f_max
                          < n.scenario.vehicle.rotor.thrust_max),
        # vehicle.linear_drag is 0 here, so the law's drag is 0 either way: the flag itself
        'drag_feedforward': (False, lambda n: n.scenario.flat['position_control'][
            'drag_feedforward'] is False and n.scenario.position.drag == 0.0),
    },
    'attitude_control': {
        'K': ([1.5, 1.2, 1.0], lambda n: tuple(n.scenario.attitude.K) == (1.5, 1.2, 1.0)),
        'L_Omega_diag': ([4.0, 4.5, 5.0], lambda n: np.diag(
            n.scenario.attitude.L_Omega).tolist() == [4.0, 4.5, 5.0]),
        'k_p': (5.0, lambda n: n.scenario.attitude.k_p == 5.0),
        'kappa': (2.0, lambda n: n.scenario.attitude.kappa == 2.0),
        'p': (1.1, lambda n: n.scenario.attitude.p == 1.1),
        'eps': (0.01, lambda n: n.scenario.attitude.eps == 0.01),
    },
}
NODES = ('guidance', 'position_control', 'attitude_control', 'mixer', 'simulator',
         'mavlink_bridge', 'recorder')


@pytest.mark.parametrize('name', NODES)
def test_every_parameter_applies_at_run_time_or_is_read_only(ctx, name, tmp_path):
    """Over the services: each LIVE parameter takes a new value and the node flies with
    it; every other one is declared read-only and a set of it is refused, naming the node
    and the parameter, with the value kept."""
    node = _make(ctx, name, tmp_path)
    remote = Remote(ctx, node)
    try:
        live = LIVE.get(name, {})
        assert set(live) == set(node.LIVE)
        for pname in node_specs(name):
            desc = node.describe_parameter(pname)
            if pname not in live:
                assert desc.read_only, f'{name}.{pname}: neither applied nor read-only'
                try:
                    value = node.get_parameter(pname).value
                except ParameterUninitializedException:   # a typed array without a value
                    value = None
                if value is None:
                    value = [0.0] if spec_kind(node_specs(name)[pname][1]) == 'floats' \
                        else ['x']
                config = node.config
                r = remote.set(pname, value)          # even its own value: read-only
                assert not r.successful, f'{name}.{pname}: a read-only set succeeded'
                assert r.reason.startswith(f'{name}:') and pname in r.reason \
                    and 'read-only' in r.reason, r.reason
                assert node.config is config
                continue
            assert not desc.read_only
            value, applied = live[pname]
            before = node.stage if hasattr(node, 'stage') else None
            r = remote.set(pname, value)
            assert r.successful, (pname, r.reason)
            assert applied(node), f'{name}.{pname} accepted but not applied'
            if before is not None:
                assert node.stage is not before          # the stage was rebuilt
    finally:
        remote.close()


def _bad_value(spec):
    """A value of the right type that the node refuses, and the start of the reason it
    must give (after the node's name): a choice that is not one; an array element that is
    not finite (the schema's check); a number outside its range (the descriptor's range,
    which rclpy checks before the node's callback) or, without a range, not finite."""
    kind = spec_kind(spec)
    if spec.choices:
        return 'bogus', f'{spec.name}: must be one of'
    if kind == 'floats':
        n = spec.length or max(len(spec.default), 1)
        return [math.nan] * n, f'{spec.name}[0]: must be finite'
    if kind == 'float' and (spec.min is not None or spec.max is not None):
        bad = spec.min - 1.0 if spec.min is not None else spec.max + 1.0
        return bad, f'Parameter {spec.name} out of range'
    if kind == 'float':
        return math.nan, f'{spec.name}: must be finite'
    return None, None


LIVE_NUMBERS = [(node, pname) for node, params in LIVE.items() for pname in params
                if _bad_value(node_specs(node)[pname][1])[0] is not None]


@pytest.mark.parametrize('name', sorted(LIVE))
def test_bad_values_of_live_parameters_are_refused_with_the_reason(ctx, name):
    """Every run-time parameter, set over the services to a value of its type that the
    schema refuses: refused with the node, the field and the reason; the parameter reads
    back its old value and the node keeps flying its old configuration (and stage)."""
    node = _make(ctx, name)
    remote = Remote(ctx, node)
    try:
        for node_name, pname in LIVE_NUMBERS:
            if node_name != name:
                continue
            bad, reason = _bad_value(node_specs(name)[pname][1])
            old = node.get_parameter(pname).value
            config, stage = node.config, getattr(node, 'stage', None)
            r = remote.set(pname, bad)
            assert not r.successful, f'{name}.{pname} := {bad!r} accepted'
            assert r.reason.startswith(f'{name}: {reason}'), (pname, r.reason)
            now = node.get_parameter(pname).value
            assert (list(now) == list(old)) if isinstance(old, (list, tuple)) or \
                hasattr(old, 'typecode') else now == old, (pname, now, old)
            assert node.config is config and getattr(node, 'stage', None) is stage
    finally:
        remote.close()


def test_values_that_do_not_fit_together_are_refused(ctx):
    """Each value valid alone, the configuration not: the reason names the conflict."""
    node = _make(ctx, 'guidance')
    remote = Remote(ctx, node)
    try:
        r = remote.set('geofence.altitude_min', 500.0)       # above altitude_max = 120
        assert not r.successful
        assert r.reason.startswith('guidance: geofence.altitude_min: must be below '
                                   'geofence.altitude_max'), r.reason
        r = remote.set('planning.max_poses', 2.5)
        assert not r.successful
        assert r.reason.startswith('guidance: planning.max_poses: must be a whole number'), \
            r.reason
        assert node.guidance.max_poses == 1000
    finally:
        remote.close()
    node = _make(ctx, 'position_control')
    remote = Remote(ctx, node)
    try:
        stage = node.stage
        r = remote.set('s_d.switch', 0.9)                    # above s_d.return = 0.4
        assert not r.successful
        assert r.reason == 'position_control: s_d.return: must exceed s_d.switch (hysteresis)', \
            r.reason
        assert node.stage is stage
    finally:
        remote.close()


def test_read_only_plan_parameter_is_refused_naming_the_node(ctx):
    """trajectory.type := helix on a hovering guidance: refused (the plan is read at
    start; a new plan comes as a Path on ``waypoints``), and it keeps reading hover."""
    node = _make(ctx, 'guidance')
    remote = Remote(ctx, node)
    try:
        plan = node.guidance.trajectory
        r = remote.set('trajectory.type', 'helix')
        assert not r.successful
        assert r.reason.startswith('guidance:') and 'read-only' in r.reason, r.reason
        assert node.get_parameter('trajectory.type').value == 'hover'
        assert node.guidance.trajectory is plan
    finally:
        remote.close()


def test_array_parameters_are_set_over_the_service(ctx):
    """rclpy delivers a double array from the service as array.array('d'): a valid K is
    taken and flown, an invalid one is refused with the node, the field and the reason."""
    node = _make(ctx, 'attitude_control')
    remote = Remote(ctx, node)
    try:
        r = remote.set('K', [1.6, 1.3, 1.05])
        assert r.successful, r.reason
        assert type(node.get_parameter('K').value).__name__ == 'array'   # what rclpy keeps
        assert tuple(node.scenario.attitude.K) == (1.6, 1.3, 1.05)
        r = remote.set('K', [1.0, 1.1, 1.2])
        assert not r.successful
        assert r.reason == ('attitude_control: K: must satisfy k1 > k2 > k3 >= 1 (Lemma 2), '
                            'got [1.0, 1.1, 1.2]'), r.reason
        assert tuple(node.scenario.attitude.K) == (1.6, 1.3, 1.05)   # the good value kept
        r = remote.set('L_Omega_diag', [1.0, -2.0, 1.0])
        assert not r.successful and r.reason.startswith('attitude_control: L_Omega_diag[1]')
        r = remote.set('K', 'abc')                              # wrong type: rclpy's check
        assert not r.successful and r.reason.startswith('attitude_control:'), r.reason
    finally:
        remote.close()


# (module, an invalid parameter, what the one-line error must say)
BAD_START = [
    ('guidance_node', 'trajectory.type:=spiral', "[guidance] parameter error: trajectory.type"),
    ('position_control_node', 's_d.mu:=2.0', '[position_control] parameter error: s_d.mu'),
    ('attitude_control_node', 'p:=3.0', '[attitude_control] parameter error: p: must be <='),
    ('mixer_node', 'vehicle.mass:=-1.0', '[mixer] parameter error: vehicle.mass'),
    ('simulator_node', 'mode:=fast', '[simulator] parameter error: mode'),
    ('simulator_node', 'world_frame:=earth',
     "[simulator] parameter error: world_frame: must be one of ['map', 'odom'], got 'earth'"),
    ('mavlink_bridge_node', 'end_action:=crash', '[mavlink_bridge] parameter error: end_action'),
    ('recorder_node', 'storage:=rosbag1', '[recorder] cannot record: storage'),
    ('control_chain', 'kappa:=-1.0', '[attitude_control] parameter error: kappa'),
]


def test_an_invalid_parameter_at_start_is_a_non_zero_exit_status():
    """``python -m`` of every node module (as bring-up starts them) with one invalid
    parameter: exit status 2 and one line naming the node and the field, no traceback.
    (``-p`` without the scenario file: a file's node-specific block would win over it.)"""
    env = graph_env(fresh_domain_id())
    procs = [(subprocess.Popen(
        [sys.executable, '-m', f'quad_geometric_control.ros.{mod}', '--ros-args',
         '-p', bad, '-p', 'output_dir:=/nonexistent/never'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True), text)
        for mod, bad, text in BAD_START]
    for p, text in procs:
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 2, (p.args, p.returncode, out)
        assert text in out and 'Traceback' not in out, out
