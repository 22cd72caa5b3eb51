"""Tests of the parameter schema and of input validation (core/params.py, stage guards).

Checked: the shipped scenario files load, carry the paper's values where the paper gives
them, keep the same vehicle / rotors / path across the variants, and write every float
parameter as a float; every kind of bad input (NaN/inf, out of range, non-positive-definite
gains, K ordering, unknown or misplaced parameter, wrong type or length, bad choice,
malformed file) is rejected with a ParameterError naming the field; NaN/inf in a state,
reference or target fed to the stages raises a ValueError naming the field instead of
sending NaN to the rotors.
"""
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from quad_geometric_control.core.closed_loop import build_stages, initial_state
from quad_geometric_control.core.laws.attitude import AttitudeGains, FiniteTimeAttitudeController
from quad_geometric_control.core.laws.position import PositionController, PositionGains
from quad_geometric_control.core.params import (
    NODE_PARAMETERS, SCENARIO_GROUPS, SCHEMA, ParameterError, load_scenario, node_specs,
    read_param_file, validate_value)
from quad_geometric_control.core.types import AttitudeTarget, FlatOutput, RigidBodyState

CONFIG = Path(__file__).resolve().parents[1] / 'config'
PAPER = CONFIG / 'paper_helix.yaml'


def _is_scenario(path):
    """A ROS 2 parameter file: every top-level block has ros__parameters (config/ also
    holds other YAML, e.g. waypoint lists for qgc-waypoints)."""
    doc = yaml.safe_load(path.read_text())
    return isinstance(doc, dict) and all(isinstance(v, dict) and 'ros__parameters' in v
                                         for v in doc.values())


SCENARIOS = sorted(p for p in CONFIG.glob('*.yaml') if _is_scenario(p))


def _write_variant(tmp_path, edit, name='variant.yaml'):
    doc = yaml.safe_load(PAPER.read_text())
    edit(doc)
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    return p


def _block(doc, node):
    """The block of a node: '/**' or the key naming the node ('node', '/**/node', ...)."""
    if node == '/**':
        return doc['/**']
    (key,) = [k for k in doc if k != '/**' and k.split('/')[-1] == node]
    return doc[key]


def _set(block, dotted, value):
    def edit(doc):
        d = _block(doc, block)['ros__parameters']
        *path, last = dotted.split('.')
        for k in path:
            d = d.setdefault(k, {})
        d[last] = value
    return edit


# ------------------------------------------------------------------ shipped files
def test_paper_scenario_has_the_papers_values():
    sc = load_scenario(PAPER)
    assert sc.vehicle.mass == 4.34
    np.testing.assert_array_equal(np.diag(sc.vehicle.J), [0.0820, 0.0845, 0.1377])  # item 1
    np.testing.assert_array_equal(sc.position.P, 38.0 * np.eye(3))
    np.testing.assert_array_equal(sc.position.L_v, 25.0 * np.eye(3))
    np.testing.assert_array_equal(sc.attitude.L_Omega, 3.5 * np.eye(3))
    assert (sc.attitude.k_p, sc.attitude.kappa) == (4.5, 0.04)
    assert sc.attitude.p == pytest.approx(4.0 / 3.0)     # 1/p = 0.75 reading (item 6)
    assert sc.sim.h == 0.01 and sc.sim.T == 5.0 and sc.sim.integrator == 'explicit'
    assert sc.position.s_d_method == 'prop1' and sc.position.omega_d_method == 'finite_difference'
    np.testing.assert_array_equal(sc.sim.b0, [1.0, 0.0, 0.0])
    assert sc.trajectory == {'type': 'helix', 'radius_x': 0.4, 'radius_y': 0.6,
                             'omega': math.pi, 'climb_rate': 0.4}
    # thrust limits from the rotors: 4 k_f ω² at 100 and 1000 rad/s
    assert sc.position.f_min == pytest.approx(1.0) and sc.position.f_max == pytest.approx(100.0)


@pytest.mark.parametrize('path', SCENARIOS, ids=lambda p: p.name)
def test_every_shipped_scenario_loads_and_writes_floats_as_floats(path):
    sc = load_scenario(path)
    assert sc.sim.steps > 0
    # a double given as 1 in a file fails to declare in a node: every value has its type
    for group, values in read_param_file(path).items():
        specs = {s.name: ('', s) for g in SCENARIO_GROUPS for s in SCHEMA[g]}
        specs.update(node_specs(group) if group in NODE_PARAMETERS else {})
        for name, value in values.items():
            if name == 'use_sim_time':
                continue
            spec = specs[name][1]
            if isinstance(spec.default, float):
                assert isinstance(value, float), f'{path.name}: {name} = {value!r} not a float'
            elif isinstance(spec.default, list) and spec.default and isinstance(
                    spec.default[0], float):
                assert all(isinstance(x, float) for x in value), f'{path.name}: {name}'


@pytest.mark.parametrize('path', [p for p in SCENARIOS if p.name.startswith(('paper_', 'helix_'))],
                         ids=lambda p: p.name)
def test_variants_keep_the_paper_vehicle_rotors_and_path(path):
    """The tuned set and p = 0.75 variant differ in gains only (Task B's rules)."""
    ref, sc = load_scenario(PAPER), load_scenario(path)
    assert sc.vehicle.mass == ref.vehicle.mass and sc.vehicle.g == ref.vehicle.g
    np.testing.assert_array_equal(sc.vehicle.J, ref.vehicle.J)
    assert sc.vehicle.rotor == ref.vehicle.rotor
    assert sc.trajectory == ref.trajectory
    np.testing.assert_array_equal(sc.sim.b0, ref.sim.b0)
    np.testing.assert_array_equal(sc.sim.v0, ref.sim.v0)
    np.testing.assert_array_equal(sc.sim.quat0_wxyz, ref.sim.quat0_wxyz)
    np.testing.assert_array_equal(sc.sim.Omega0, ref.sim.Omega0)
    assert sc.sim.T == ref.sim.T


def test_gain_dataclass_defaults_match_the_schema():
    d = {s.name: s.default for group in SCHEMA.values() for s in group}
    a, p = AttitudeGains(), PositionGains()
    assert list(a.K) == d['K'] and a.k_p == d['k_p'] and a.kappa == d['kappa']
    assert a.p == d['p'] and a.eps == d['eps']
    assert np.diag(a.L_Omega).tolist() == d['L_Omega_diag']
    assert np.diag(p.P).tolist() == d['P_diag'] and np.diag(p.L_v).tolist() == d['L_v_diag']
    assert p.mu == d['s_d.mu'] and p.s_d_method == d['s_d.method']


# ------------------------------------------------------------------ bad files
BAD = [
    # (block, dotted name, value, message fragment naming the field and reason)
    ('/**', 'vehicle.mass', float('nan'), r'vehicle\.mass: must be finite'),
    ('/**', 'vehicle.mass', float('inf'), r'vehicle\.mass: must be finite'),
    ('/**', 'vehicle.mass', -4.34, r'vehicle\.mass: must be >='),
    ('/**', 'vehicle.mass', 'heavy', r'vehicle\.mass: must be a number'),
    ('/**', 'vehicle.mass', True, r'vehicle\.mass: must be a number'),
    ('/**', 'h', float('inf'), r'h: must be finite'),
    ('/**', 'h', 0.0, r'h: must be >='),
    ('/**', 'h', 2.0, r'h: must be <= 1.0'),
    ('/**', 'vehicle.inertia_diag', [0.082, -0.0845, 0.1377], r'vehicle\.inertia_diag\[1\]: must be >='),
    ('/**', 'vehicle.inertia_diag', [0.082, 0.0845], r'vehicle\.inertia_diag: must have 3 elements'),
    ('/**', 'vehicle.inertia_diag', [0.082, float('nan'), 0.1], r'vehicle\.inertia_diag\[1\]: must be finite'),
    ('/**', 'vehicle.inertia_diag', 0.1, r'vehicle\.inertia_diag: must be a list'),
    ('/**', 'vehicle.rotor_speed_max', 50.0, r'rotor_speed_max: must exceed'),
    ('/**', 'vehicle.k_f', 0.0, r'vehicle\.k_f: must be >='),
    ('position_control', 'P_diag', [38.0, 0.0, 38.0], r'P_diag: gain must be positive definite'),
    ('position_control', 'L_v_diag', [-1.0, 25.0, 25.0], r'L_v_diag\[0\]: must be >= 0'),
    ('position_control', 'L_v_diag', [25.0, 25.0, 0.0], r'L_v_diag: gain must be positive definite'),
    ('position_control', 's_d.method', 'prop3', r's_d\.method: must be one of'),
    ('position_control', 's_d.mu', 2.0, r's_d\.mu: must be >= 3'),
    ('position_control', 's_d.return', 0.1, r's_d\.return: must exceed s_d\.switch'),
    ('position_control', 'omega_d.method', 'spline', r'omega_d\.method: must be one of'),
    ('position_control', 'thrust_margin', 1.5, r'thrust_margin: must be <= 1'),
    ('attitude_control', 'K', [1.0, 1.1, 1.2], r'K: must satisfy k1 > k2 > k3 >= 1'),
    ('attitude_control', 'K', [1.2, 1.2, 1.0], r'K: must satisfy k1 > k2 > k3 >= 1'),
    ('attitude_control', 'K', [1.2, 1.1, 0.9], r'K\[2\]: must be >= 1'),
    ('attitude_control', 'K', '1.2 1.1 1.0', r'K: must be a list'),
    ('attitude_control', 'K', [1.2, 'x', 1.0], r'K: Sequence should be of same type'),  # rcl
    ('attitude_control', 'L_Omega_diag', [3.5, 3.5, 0.0], r'L_Omega_diag: gain must be positive definite'),
    ('attitude_control', 'kappa', 0.0, r'kappa, k_p: must be positive'),
    ('attitude_control', 'k_p', -1.0, r'k_p: must be >= 0'),
    ('attitude_control', 'p', 3.0, r'p: must be <= 2'),
    ('attitude_control', 'p', float('nan'), r'p: must be finite'),
    ('attitude_control', 'eps', -0.1, r'eps: must be >= 0'),
    ('attitude_control', 'k_d', 1.0, r"unknown parameter 'k_d'"),
    ('attitude_control', 'P_diag', [1.0, 1.0, 1.0], r"P_diag: belongs to node 'position_control'"),
    ('simulator', 'integrator', 'rk4', r'integrator: must be one of'),
    ('simulator', 'duration', -1.0, r'duration: must be >= 0'),
    ('simulator', 'initial.quat_wxyz', [0.0, 0.0, 0.0, 0.0], r'initial\.quat_wxyz must be a finite non-zero quaternion'),
    ('simulator', 'initial.omega_frd', [0.0, 0.0], r'initial\.omega_frd: must have 3'),
    ('simulator', 'exit_at_end', 'yes', r'exit_at_end: must be true or false'),
    ('guidance', 'trajectory.type', 'spiral', r'trajectory\.type: must be one of'),
    ('/**', 'world_frame', 'world', r"world_frame: must be one of \['map', 'odom'\], got 'world'"),
    ('/**', 'world_frame', 'base_link', r"world_frame: must be one of \['map', 'odom'\]"),
    ('/**', 'publish_tf', 'no', r'publish_tf: must be true or false'),
]


@pytest.mark.parametrize('block, name, value, message', BAD,
                         ids=[f'{b}:{n}={v!r}' for b, n, v, _ in BAD])
def test_bad_parameter_is_rejected_naming_the_field(tmp_path, block, name, value, message):
    p = _write_variant(tmp_path, _set(block, name, value))
    with pytest.raises(ParameterError, match=message):
        load_scenario(p)


def test_validate_value_names_the_field():
    with pytest.raises(ParameterError, match=r"unknown parameter 'nope'"):
        validate_value('nope', 1.0)
    assert validate_value('K', [2, 1.5, 1]) == [2.0, 1.5, 1.0]   # ints become floats
    assert validate_value('h', 0.005) == 0.005


@pytest.mark.parametrize('text, message', [
    ('- just\n- a list\n', 'expected a mapping'),
    ('/**:\n  h: 0.01\n', "Cannot have a value before ros__parameters"),
    ('/**: {ros__parameters: {h: [0.01}\n', 'not YAML'),
])
def test_malformed_files_are_rejected(tmp_path, text, message):
    p = tmp_path / 'bad.yaml'
    p.write_text(text)
    with pytest.raises(ParameterError, match=message):
        load_scenario(p)


def test_missing_file_is_a_parameter_error(tmp_path):
    with pytest.raises(ParameterError, match='cannot read'):
        load_scenario(tmp_path / 'nope.yaml')


def test_sim_cli_reports_bad_file_and_exits_2(tmp_path, capsys):
    from quad_geometric_control.tools.sim_cli import main
    p = _write_variant(tmp_path, _set('attitude_control', 'K', [1.0, 1.1, 1.2]))
    assert main([str(p), '--out', str(tmp_path / 'out'), '--no-plots']) == 2
    assert 'K: must satisfy' in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()


# ------------------------------------------------------------ NaN/inf into the stages
@pytest.fixture
def stages():
    sc = load_scenario(PAPER)
    return sc, build_stages(sc)


def _replace(obj, **kw):
    d = {k: getattr(obj, k) for k in obj.__dataclass_fields__}
    d.update(kw)
    return type(obj)(**d)


def _with_nan(arr, index, value=math.nan):
    a = np.array(arr, dtype=float)
    a[index] = value
    return a


@pytest.mark.filterwarnings('ignore:invalid value:RuntimeWarning')
@pytest.mark.parametrize('field, index, value', [
    ('b', 0, math.nan), ('v', 2, math.inf), ('Omega', 1, math.nan), ('R', (0, 0), math.nan),
    ('R', (2, 2), -math.inf)])
@pytest.mark.parametrize('omega_d', ['analytic', 'finite_difference'])
def test_non_finite_state_is_rejected_by_the_pipeline(stages, field, index, value, omega_d):
    sc, st = stages
    st.position.gains = _replace(st.position.gains, omega_d_method=omega_d)
    good = initial_state(sc)
    st.control(good)  # a good step first
    bad = _replace(good, **{field: _with_nan(getattr(good, field), index, value)}, t=0.01)
    with pytest.raises(ValueError, match=rf'state\.{field} must be finite'):
        st.control(bad)


@pytest.mark.filterwarnings('ignore:invalid value:RuntimeWarning')
@pytest.mark.parametrize('field, value', [('b', [math.nan, 0, 0]), ('v', [0, math.inf, 0]),
                                          ('a', [0, 0, math.nan]), ('j', [math.nan, 0, 0]),
                                          ('s', [0, math.nan, 0]), ('yaw', math.nan)])
def test_non_finite_reference_is_rejected(field, value):
    gains = PositionGains(s_d_method='heading', omega_d_method='analytic')
    pc = PositionController(4.34, 9.81, gains, 0.01)
    st = RigidBodyState(R=np.eye(3), b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3))
    ref = FlatOutput(t=0.0, b=np.zeros(3), v=np.zeros(3), a=np.zeros(3), yaw=0.0)
    bad = _replace(ref, **{field: np.array(value, float) if isinstance(value, list) else value})
    with pytest.raises(ValueError, match=rf'ref\.{field} must be finite'):
        pc.update(st, bad)
    assert pc.update(st, ref).f == pytest.approx(4.34 * 9.81)   # still works afterwards


@pytest.mark.parametrize('field', ['R_d', 'Omega_d', 'dOmega_d'])
def test_non_finite_attitude_target_is_rejected(field):
    ctl = FiniteTimeAttitudeController(np.diag([0.082, 0.0845, 0.1377]), AttitudeGains())
    st = RigidBodyState(R=np.eye(3), b=np.zeros(3), v=np.zeros(3), Omega=np.zeros(3))
    tg = AttitudeTarget(R_d=np.eye(3), Omega_d=np.zeros(3), dOmega_d=np.zeros(3),
                        phi_c=np.zeros(3), f=0.0)
    bad = _replace(tg, **{field: _with_nan(getattr(tg, field), 0)})
    with pytest.raises(ValueError, match=rf'target\.{field} must be finite'):
        ctl.update(st, bad)


def test_fleet_starts_name_each_vehicle_and_reject_what_is_not_a_fleet():
    from quad_geometric_control.core.params import fleet_starts
    base = {'initial.position_ned': [1.0, 0.0, 0.0], 'fleet.namespaces': [],
            'fleet.initial_positions_ned': []}
    (one,) = fleet_starts(base)
    assert one[0] == '' and one[1].tolist() == [1.0, 0.0, 0.0]
    two = fleet_starts(dict(base, **{'fleet.namespaces': ['uav1', '/team/uav2'],
                                     'fleet.initial_positions_ned': [0, 0, 0, 0, 2, 0]}))
    assert [n for n, _ in two] == ['/uav1', '/team/uav2']
    assert two[1][1].tolist() == [0.0, 2.0, 0.0]
    same = fleet_starts(dict(base, **{'fleet.namespaces': ['a', 'b']}))
    assert all(b.tolist() == [1.0, 0.0, 0.0] for _, b in same)
    for bad, match in (({'fleet.namespaces': ['uav1', '/uav1']}, 'appears twice'),
                       ({'fleet.namespaces': ['1uav']}, 'not a ROS namespace'),
                       ({'fleet.namespaces': ['uav 1']}, 'not a ROS namespace'),
                       ({'fleet.namespaces': ['a', 'b'],
                         'fleet.initial_positions_ned': [0, 0, 0]}, '3 numbers per vehicle'),
                       ({'fleet.initial_positions_ned': [0, 0, 0]}, 'without fleet.namespaces')):
        with pytest.raises(ParameterError, match=match):
            fleet_starts(dict(base, **bad))
