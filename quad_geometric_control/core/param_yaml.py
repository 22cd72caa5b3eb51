"""ROS 2 parameter files read the way rcl reads them.

``ros2 run ... --ros-args --params-file F`` parses F with rcl's own YAML reader
(``rcl_yaml_param_parser``, on libyaml), not with a YAML 1.1 resolver: PyYAML's
``safe_load`` reads ``1.0e6`` as the string ``'1.0e6'``, ``0x1A`` as 26 but ``08`` as a
string, and accepts ``[1, 2.5]``; rcl reads the first as a double, the second as 26, the
third as the double 8.0 and rejects the last. :func:`read_ros_param_file` walks the
libyaml event stream (PyYAML's ``yaml.parse``) and applies rcl's rules, so an offline run
and a node reading the same file see the same values of the same types.

The rules, from ``rcl_yaml_param_parser/src/parse.c`` (``get_value``, ``parse_value``,
``parse_file_events``; ros2/rcl, Jazzy 9.2 and Kilted 10.1), in the order rcl applies
them to a scalar:

* R1 ``!!str`` tag: a string (Kilted's rcl; Jazzy's ignores the tag, see
  :data:`STR_TAG_IS_STRING`).
* R2 quoted (``'...'``, ``"..."``): a string, whatever it looks like.
* R3 bool: exactly one of ``y Y yes Yes YES true True TRUE on On ON`` /
  ``n N no No NO false False FALSE off Off OFF`` (``tRUE`` is a string).
* R4 integer: C ``strtoll(value, &end, 0)`` consumes the whole text without overflow:
  decimal, ``0x`` hex, leading-``0`` octal (``017`` = 15); ``0o17``, ``0b101``, ``1_000``
  are not integers.
* R5 double: ``.nan .NaN .NAN``, ``[+-].inf .Inf .INF``, else C ``strtod`` consumes the
  whole text without ``ERANGE``: ``1e6``, ``1.0e6``, ``.5``, ``5.``, ``08`` (8.0, not
  octal), ``0x1p3`` (hex float), ``inf``, ``nan``, an integer beyond int64; ``1e999``
  (overflow) and ``1e-400`` / ``4e-320`` (underflow) are not doubles.
* R6 anything else is a string (``null`` and ``~`` included: there is no null).
* R7 an empty unquoted value (``key:``) is an error: "No value at line N".
* R8 a sequence is one array: every element of the type of the first, else
  "Sequence should be of same type"; a sequence inside a sequence is an error
  ("Sequences cannot be key"); an empty sequence is an array with no value.
* R9 aliases (``*name``) are an error: "Will not support aliasing".
* R10 node names nest (``ns: {node: {ros__parameters: ...}}`` is ``/ns/node``); nested
  mappings under ``ros__parameters`` are dotted parameter names (``vehicle.mass``); a
  value outside a ``ros__parameters`` block is an error.

One departure: rcl turns a mapping inside a sequence (``a: [{b: 1}]``) into the array
``a.b = [1]``; we reject it (it is never what the author meant).
"""
from __future__ import annotations

import math
import re
import sys
from pathlib import Path
from typing import Any

import yaml

__all__ = ['ParamFileError', 'read_ros_param_file', 'parse_ros_params', 'scalar_value',
           'ros_type_name', 'STR_TAG_IS_STRING']

PARAMS_KEY = 'ros__parameters'
YAML_STR_TAG = 'tag:yaml.org,2002:str'
# R1: rcl >= 10 (Kilted) reads a scalar tagged !!str as a string; rcl 9 (Jazzy) ignores
# tags. We follow the newer rule: a file that relies on the difference is ambiguous.
STR_TAG_IS_STRING = True

_TRUE = frozenset({'Y', 'y', 'yes', 'Yes', 'YES', 'true', 'True', 'TRUE', 'on', 'On', 'ON'})
_FALSE = frozenset({'N', 'n', 'no', 'No', 'NO', 'false', 'False', 'FALSE', 'off', 'Off',
                    'OFF'})
_SPECIAL_DOUBLES = {'.nan': math.nan, '.NaN': math.nan, '.NAN': math.nan}
for _s in ('.inf', '.Inf', '.INF'):
    _SPECIAL_DOUBLES[_s] = _SPECIAL_DOUBLES['+' + _s] = math.inf
    _SPECIAL_DOUBLES['-' + _s] = -math.inf
# C isspace() in the "C" locale: strtoll and strtod skip it before the number.
_WS = '[ \t\n\v\f\r]*'
# R4: strtoll(base 0). The whole text must be consumed.
_INT = re.compile(_WS + r'([+-]?)(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)')
# R5: strtod: decimal with optional exponent, hex float, inf/infinity, nan(n-char-seq).
_DEC = re.compile(_WS + r'[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?')
_HEX = re.compile(_WS + r'[+-]?0[xX](?:[0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)'
                  r'(?:[pP][+-]?[0-9]+)?')
_INFNAN = re.compile(_WS + r'([+-]?)(inf|infinity|nan(?:\([0-9A-Za-z_]*\))?)', re.I)
_INT64 = (-2 ** 63, 2 ** 63 - 1)


class ParamFileError(ValueError):
    """A parameter file rcl would reject (or that is not a parameter file)."""


def _strtod(text: str) -> float | None:
    """C ``strtod`` consuming all of ``text`` with errno 0, else None (R5)."""
    m = _INFNAN.fullmatch(text)
    if m:
        v = math.nan if m.group(2).lower().startswith('nan') else math.inf
        return -v if m.group(1) == '-' else v
    if _DEC.fullmatch(text):
        v = float(text.strip(' \t\n\v\f\r'))
    elif _HEX.fullmatch(text):
        s = text.strip(' \t\n\v\f\r')
        v = float.fromhex(s if re.search('[pP]', s) else s + 'p0')
    else:
        return None
    # ERANGE: overflow to infinity, or a result below the smallest normal double
    # (glibc reports underflow for a zero or subnormal result of a non-zero input).
    if math.isinf(v):
        return None
    if abs(v) < sys.float_info.min and _has_nonzero_digit(text):
        return None
    return v


def _has_nonzero_digit(text: str) -> bool:
    mantissa = re.split('[eEpP]', text.strip().lstrip('+-'), maxsplit=1)[0]
    if mantissa[:2].lower() == '0x':
        mantissa = mantissa[2:]
    return any(c not in '0.' for c in mantissa)


def scalar_value(value: str, style: str | None = None, tag: str | None = None) -> Any:
    """One scalar as rcl types it (rules R1-R6): bool, int, float or str.

    ``style`` is the YAML scalar style (None or '' plain, "'" or '"' quoted, '|' or '>'
    block); ``tag`` the explicit tag, if any."""
    if STR_TAG_IS_STRING and tag == YAML_STR_TAG:
        return value                                         # R1
    if style in ("'", '"'):
        return value                                         # R2
    if value in _TRUE:                                       # R3
        return True
    if value in _FALSE:
        return False
    m = _INT.fullmatch(value)                                # R4
    if m:
        digits = m.group(2)
        if digits[:2] in ('0x', '0X'):
            n = int(digits, 16)
        elif len(digits) > 1 and digits[0] == '0':
            n = int(digits, 8)
        else:
            n = int(digits)
        n = -n if m.group(1) == '-' else n
        if _INT64[0] <= n <= _INT64[1]:
            return n
    if value in _SPECIAL_DOUBLES:                            # R5
        return _SPECIAL_DOUBLES[value]
    d = _strtod(value)
    if d is not None:
        return d
    return value                                             # R6


def ros_type_name(value: Any) -> str:
    """rcl's word for a value's type, as in its error messages."""
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'double'
    return 'string'


# -- the event stream ---------------------------------------------------------------
class _Scalar:
    __slots__ = ('value', 'style', 'tag', 'line')

    def __init__(self, ev):
        self.value, self.style, self.tag = ev.value, ev.style, ev.tag
        self.line = ev.start_mark.line + 1


class _Collection(list):
    def __init__(self, ev):
        super().__init__()
        self.line = ev.start_mark.line + 1


class _Seq(_Collection):
    pass


class _Map(_Collection):   # [(key _Scalar, value node)], in file order
    pass


def _until(events, end_type):
    """Iterate until the next event is ``end_type``, then consume it."""
    while not isinstance(events.peek(), end_type):
        yield
    next(events)


def _tree(events, where: str):
    """The next node of ``events`` as _Scalar / _Seq / _Map (R9: no aliases)."""
    ev = next(events)
    if isinstance(ev, yaml.AliasEvent):
        raise ParamFileError(f'{where}: Will not support aliasing at line '
                             f'{ev.start_mark.line + 1} (rcl)')
    if isinstance(ev, yaml.ScalarEvent):
        return _Scalar(ev)
    if isinstance(ev, yaml.SequenceStartEvent):
        seq = _Seq(ev)
        for _ in _until(events, yaml.SequenceEndEvent):
            seq.append(_tree(events, where))
        return seq
    if isinstance(ev, yaml.MappingStartEvent):
        mp = _Map(ev)
        for _ in _until(events, yaml.MappingEndEvent):
            key = _tree(events, where)
            if not isinstance(key, _Scalar):
                raise ParamFileError(f'{where}: Sequences cannot be key at line {key.line} '
                                     '(rcl): a key must be a plain name')
            mp.append((key, _tree(events, where)))
        return mp
    raise ParamFileError(f'{where}: unexpected YAML event {type(ev).__name__}')


class _Peekable:
    def __init__(self, it):
        self._it, self._buf = iter(it), []

    def __iter__(self):
        return self

    def __next__(self):
        return self._buf.pop() if self._buf else next(self._it)

    def peek(self):
        if not self._buf:
            self._buf.append(next(self._it))
        return self._buf[-1]


def _param_value(node, name: str, where: str) -> Any:
    if isinstance(node, _Scalar):
        if node.style not in ("'", '"') and node.value == '':
            raise ParamFileError(f'{where}: {name}: No value at line {node.line} (rcl): '
                                 'write a value (or quote an empty string: "")')     # R7
        return scalar_value(node.value, node.style, node.tag)
    if isinstance(node, _Seq):                                                      # R8
        out, first = [], None
        for item in node:
            if not isinstance(item, _Scalar):
                what = 'a sequence' if isinstance(item, _Seq) else 'a mapping'
                raise ParamFileError(f'{where}: {name}: {what} inside a sequence at line '
                                     f'{item.line} is not a parameter value (rcl: '
                                     '"Sequences cannot be key"); arrays hold scalars')
            v = _param_value(item, name, where)
            t = ros_type_name(v)
            if first is None:
                first = t
            elif t != first:
                raise ParamFileError(
                    f'{where}: {name}: Sequence should be of same type. Value type {t!r} do '
                    f'not belong at line_num {item.line} (rcl): the array started with '
                    f'{first} values, {item.value!r} is {t}'
                    + (' (write every number with a decimal point)'
                       if {t, first} == {'integer', 'double'} else ''))
            out.append(v)
        return out
    raise AssertionError(node)


def _params(node: _Map, prefix: str, where: str, out: dict) -> None:
    for key, val in node:
        name = prefix + key.value
        if isinstance(val, _Map):
            _params(val, name + '.', where, out)          # R10: nested names are dotted
        else:
            out[name] = _param_value(val, name, where)


def _nodes(node: _Map, path: list, where: str, out: dict) -> None:
    for key, val in node:
        if key.value == PARAMS_KEY:
            if not path:
                raise ParamFileError(f'{where}: There are no node names before '
                                     f'{PARAMS_KEY} at line {key.line} (rcl)')
            if not isinstance(val, _Map):
                raise ParamFileError(f'{where}: {"/".join(path)}: {PARAMS_KEY} at line '
                                     f'{key.line} must be a mapping of parameter names '
                                     '(rcl: "Cannot have a value before ros__parameters")')
            _params(val, '', where, out.setdefault('/'.join(path), {}))
        elif isinstance(val, _Map):
            _nodes(val, path + [key.value], where, out)   # R10: node names nest
        else:
            raise ParamFileError(f'{where}: {"/".join(path + [key.value])}: Cannot have a '
                                 f'value before {PARAMS_KEY} at line {key.line} (rcl): '
                                 f'node blocks hold a {PARAMS_KEY} mapping')


def parse_ros_params(text: str, where: str = '<string>') -> dict[str, dict[str, Any]]:
    """A parameter file's text → {node path: {dotted parameter name: value}}.

    Node paths are the file's keys joined by '/' (``/**``, ``/**/guidance``,
    ``uav1/guidance``). Values are typed by rcl's rules (module docstring); errors name
    the parameter, the line and rcl's message."""
    try:
        events = _Peekable(yaml.parse(text, Loader=yaml.SafeLoader))
        docs = []
        for ev in events:
            if isinstance(ev, yaml.DocumentStartEvent):
                docs.append(_tree(events, where))
    except yaml.YAMLError as exc:
        raise ParamFileError(f'{where}: not YAML: {exc}') from exc
    out: dict[str, dict[str, Any]] = {}
    for doc in docs:
        if isinstance(doc, _Scalar) and doc.value == '' and doc.style in (None, ''):
            continue                                       # an empty document
        if not isinstance(doc, _Map):
            raise ParamFileError(f'{where}: expected a mapping of node names, got a '
                                 f'{"sequence" if isinstance(doc, _Seq) else "scalar"}')
        _nodes(doc, [], where, out)
    return out


def read_ros_param_file(path) -> dict[str, dict[str, Any]]:
    """:func:`parse_ros_params` of a file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ParamFileError(f'{path}: cannot read parameter file: {exc}') from exc
    return parse_ros_params(text, str(path))


def dump_ros_params(nodes: dict[str, dict[str, Any]]) -> str:
    """{node path: {dotted name: value}} → a parameter file rcl reads back to the same
    values and types (the inverse of :func:`parse_ros_params`): dotted names nest,
    floats keep a decimal point or an exponent (``4.0``, ``1e-06``: R5), strings that
    look like numbers or booleans are quoted (R2)."""
    doc: dict = {}
    for node, params in nodes.items():
        nested: dict = {}
        for name, value in params.items():
            d = nested
            *parents, leaf = name.split('.')
            for part in parents:
                d = d.setdefault(part, {})
            d[leaf] = value
        doc[node] = {PARAMS_KEY: nested}
    return yaml.dump(doc, Dumper=_RclDumper, sort_keys=False)


class _RclDumper(yaml.SafeDumper):
    """SafeDumper whose plain strings are the ones rcl reads back as strings: PyYAML
    leaves ``1.0e6`` or ``08`` unquoted (not numbers in YAML 1.1), rcl would read them
    as doubles."""


def _represent_str(dumper, value: str):
    plain = scalar_value(value)
    style = None if isinstance(plain, str) and plain == value else "'"
    return dumper.represent_scalar('tag:yaml.org,2002:str', value, style=style)


_RclDumper.add_representer(str, _represent_str)
