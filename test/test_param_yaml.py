"""Parameter files are read the way rcl reads them (core/param_yaml.py).

Each accepted form names the rule of rcl_yaml_param_parser/src/parse.c (``get_value``)
that types it; each rejected form the error rcl gives. Where rclpy is importable the same
forms go through rcl itself (``--params-file`` into a Context, the node's overrides read
back), so the table is checked against the real parser, not only against our reading of
its source.
"""
from __future__ import annotations

import math

import pytest

from graph_util import fresh_domain_id
from quad_geometric_control.core.param_yaml import ParamFileError, parse_ros_params
from quad_geometric_control.core.params import ParameterError, load_scenario

# (YAML value text, the value rcl gives it: type and value)
ACCEPTED = [
    ('1.0e6', 1.0e6),           # R5 strtod: scientific notation is a double (PyYAML: str)
    ('1e6', 1.0e6),             # R5: no decimal point needed with an exponent
    ('1.5E+3', 1500.0),         # R5
    ('.5', 0.5),                # R5
    ('5.', 5.0),                # R5
    ('08', 8.0),                # R4 fails (8 is no octal digit), R5 strtod: 8.0
    ('0x1p3', 8.0),             # R5: C99 hex float
    ('9223372036854775808', 9.223372036854775808e18),  # R4 overflows int64 (ERANGE): R5
    ('-.inf', -math.inf),       # R5 special list
    ('4', 4),                   # R4 strtoll: an integer
    ('+5', 5),                  # R4: sign allowed
    ('017', 15),                # R4 base 0: a leading 0 is octal
    ('0x1A', 26),               # R4 base 0: hex
    ('-0x10', -16),             # R4
    ('9223372036854775807', 2 ** 63 - 1),   # R4: int64 max
    ('true', True), ('Yes', True), ('ON', True), ('y', True),   # R3: the exact list
    ('off', False), ('N', False), ('FALSE', False),             # R3
    ('tRUE', 'tRUE'),           # R3 is case-exact: a string (R6)
    ("'1'", '1'),               # R2: quoted is a string
    ('"1.5"', '1.5'),           # R2
    ('!!str 1', '1'),           # R1: the str tag (rcl 10)
    ('0o17', '0o17'),           # R4/R5 do not read YAML 1.2 octal: R6
    ('0b101', '0b101'),         # R6
    ('1_000', '1_000'),         # R6: no digit separators (PyYAML: 1000)
    ('1e999', '1e999'),         # R5 overflow (ERANGE): R6
    ('1e-400', '1e-400'),       # R5 underflow (ERANGE): R6
    ('null', 'null'), ('~', '~'),   # R6: there is no null
    ("''", ''),                 # R2: an empty string must be quoted
    ('[1.0, 2.5e-3]', [1.0, 2.5e-3]),   # R8: a DOUBLE_ARRAY
    ('[1, 2]', [1, 2]),         # R8: an INTEGER_ARRAY
    ('[true, yes, on]', [True, True, True]),
    ('[a, b]', ['a', 'b']),
    ('[]', []),                 # R8: an array with no value
    ('{b: 1.0, c: {d: [1, 2]}}', {'a.b': 1.0, 'a.c.d': [1, 2]}),   # R10: dotted names
]

REJECTED = [
    ('[1, 2.0]', "Sequence should be of same type. Value type 'double'"),       # R8
    ('[a, 1]', "Sequence should be of same type. Value type 'integer'"),        # R8
    ('["1", 1]', "Sequence should be of same type"),                            # R8 + R2
    ('[[1, 2], [3]]', 'a sequence inside a sequence'),                          # R8
    ('', 'No value at line 3'),                                                 # R7
    ('[{b: 1}]', 'a mapping inside a sequence'),          # ours: rcl makes it a.b = [1]
]


def _doc(value: str) -> str:
    return '/**:\n  ros__parameters:\n    a: ' + value + '\n'


def _ours(value: str) -> dict:
    return parse_ros_params(_doc(value))['/**']


def _expected(value, want) -> dict:
    return want if isinstance(want, dict) else {'a': want}


def _same(a, b) -> bool:
    """Equal with types: 1 is not 1.0 is not True (rcl's types differ)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k])
                                                                     for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize('value, want', ACCEPTED, ids=[v for v, _ in ACCEPTED])
def test_scalar_and_array_forms_are_typed_as_rcl_types_them(value, want):
    got = _ours(value)
    assert _same(got, _expected(value, want)), got


@pytest.mark.parametrize('value, message', REJECTED, ids=[v or '<empty>' for v, _ in REJECTED])
def test_forms_rcl_rejects_are_errors_naming_the_parameter_and_line(value, message):
    with pytest.raises(ParamFileError, match=message) as exc:
        _ours(value)
    assert 'a:' in str(exc.value) or 'a ' in str(exc.value)


def test_structure_rules():
    # R10: node names nest into a path; the group is its last part
    d = parse_ros_params('uav1:\n  guidance:\n    ros__parameters:\n      v_max: 2.0\n')
    assert d == {'uav1/guidance': {'v_max': 2.0}}
    with pytest.raises(ParamFileError, match='Will not support aliasing'):     # R9
        parse_ros_params('/**:\n  ros__parameters:\n    a: &x 1.0\n    b: *x\n')
    with pytest.raises(ParamFileError, match='Cannot have a value before ros__parameters'):
        parse_ros_params('/**:\n  h: 0.01\n')
    with pytest.raises(ParamFileError, match='no node names before ros__parameters'):
        parse_ros_params('ros__parameters:\n  h: 0.01\n')
    with pytest.raises(ParamFileError, match='expected a mapping of node names'):
        parse_ros_params('- a\n- b\n')


def _scenario_file(tmp_path, line: str):
    p = tmp_path / 's.yaml'
    p.write_text('/**:\n  ros__parameters:\n    ' + line + '\n')
    return p


def test_scenario_scientific_notation_is_a_number(tmp_path):
    sc = load_scenario(_scenario_file(tmp_path, 'vehicle: {rotor_speed_max: 1.0e3}'))
    assert sc.vehicle.rotor.omega_max == 1000.0


@pytest.mark.parametrize('line, name', [
    ('vehicle: {mass: 4}', 'vehicle.mass'),
    ('vehicle: {inertia_diag: [1, 1, 1]}', 'vehicle.inertia_diag'),
])
def test_an_integer_for_a_double_parameter_is_refused_as_the_node_would(tmp_path, line,
                                                                         name):
    # rclpy: "Trying to set parameter ... of type 'INTEGER', expecting type 'DOUBLE'"
    with pytest.raises(ParameterError, match=rf'{name}: .* is an integer to ROS .* write'):
        load_scenario(_scenario_file(tmp_path, line))


# -- the same table through rcl itself ---------------------------------------------
def _rcl_read(tmp_path, text: str):
    """rcl's reading of a parameter file: the overrides a node gets from it, or the
    RCLError message of a file rcl rejects."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.context import Context
    from rclpy.node import Node
    p = tmp_path / 'rcl.yaml'
    p.write_text(text)
    ctx = Context()
    try:
        rclpy.init(args=['--ros-args', '--params-file', str(p)], context=ctx,
                   domain_id=fresh_domain_id())
    except Exception as exc:        # rclpy._rclpy_pybind11.RCLError
        return ('rejected', str(exc))
    try:
        node = Node('probe', context=ctx)
        out = {}
        for name, p in node._parameter_overrides.items():
            if name == 'use_sim_time':
                continue
            v = p.value
            out[name] = v.tolist() if hasattr(v, 'tolist') else (
                list(v) if isinstance(v, (list, tuple)) else v)
            if p.type_.name == 'NOT_SET':
                out[name] = []          # R8: an empty sequence has no value
        node.destroy_node()
        return out
    finally:
        rclpy.shutdown(context=ctx)


@pytest.mark.parametrize('value, want', ACCEPTED, ids=[v for v, _ in ACCEPTED])
def test_accepted_forms_agree_with_rcl(tmp_path, value, want):
    got = _rcl_read(tmp_path, _doc(value))
    if value == '!!str 1' and got == {'a': 1}:
        pytest.skip("this rcl ignores the !!str tag (rcl 9, Jazzy): R1 is rcl 10's")
    assert _same(got, _expected(value, want)), got


@pytest.mark.parametrize('value, message', REJECTED[:-1],
                         ids=[v or '<empty>' for v, _ in REJECTED[:-1]])
def test_rejected_forms_agree_with_rcl(tmp_path, value, message):
    got = _rcl_read(tmp_path, _doc(value))
    assert got[0] == 'rejected', got


def test_dump_reads_back_to_the_same_values_and_types(tmp_path):
    from quad_geometric_control.core.param_yaml import dump_ros_params
    nodes = {'/**': {'h': 0.01, 'vehicle.mass': 4.0, 'vehicle.k_f': 2.5e-5, 'n': 4,
                     'flag': True, 'name': '1.0e6', 'word': 'yes', 'xs': [1.0, 2.0e6]},
             '/**/guidance': {'trajectory.type': 'helix', 'big': 1.0e300}}
    back = parse_ros_params(dump_ros_params(nodes))
    assert _same(back, nodes), back
    # strings PyYAML would leave plain although rcl reads them as numbers
    for text in ('1.0e6', '08', '0x1p3', 'nan', '1e-3'):
        assert _same(parse_ros_params(dump_ros_params({'/**': {'s': text}})),
                     {'/**': {'s': text}}), text
