"""Node parameters from the one schema (``core/params.py``): declared up front with
descriptors, validated in the on-set callback, applied in the post-set callback (the
pattern of ros2/demos' ``set_parameters_callback.py``).

* :class:`SchemaNode` — any node of the package: declares what
  ``core.params.NODE_PARAMETERS`` lists for it, builds its configuration with
  :meth:`~SchemaNode.build` (at start and for every candidate change) and hands a changed
  one to :meth:`~SchemaNode.apply`. Every parameter either applies at run time — the
  node lists it in :attr:`~SchemaNode.LIVE` — or is declared read-only (rclpy then
  refuses a set). Every parameter error names the node.
* :class:`QgcNode` — a stage of the control chain or the simulator: its configuration is
  the core :class:`~quad_geometric_control.core.params.Scenario`.
"""
from __future__ import annotations

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.exceptions import ParameterException, ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..core.params import (SCHEMA, ParameterError, ParamSpec, Scenario, node_specs,
                           scenario_from_flat, spec_kind, validate, validated_groups)

_TYPES = {'bool': ParameterType.PARAMETER_BOOL, 'str': ParameterType.PARAMETER_STRING,
          'int': ParameterType.PARAMETER_INTEGER, 'float': ParameterType.PARAMETER_DOUBLE,
          'floats': ParameterType.PARAMETER_DOUBLE_ARRAY,
          'strings': ParameterType.PARAMETER_STRING_ARRAY}


class NodeParameterError(ParameterError):
    """A parameter error of one node: ``node`` and ``reason``; the message names both."""

    def __init__(self, node: str, reason: str):
        super().__init__(f'{node}: {reason}')
        self.node, self.reason = node, reason


def descriptor(spec: ParamSpec, read_only: bool, ranges: bool = True) -> ParameterDescriptor:
    """The ROS descriptor of a schema entry: description with unit, type, range (step 0;
    not with ``ranges=False``), choices, read-only."""
    kind = spec_kind(spec)
    d = ParameterDescriptor(description=spec.description + (f' [{spec.unit}]' if spec.unit
                                                            else ''),
                            type=_TYPES[kind], read_only=read_only)
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if ranges and kind in ('float', 'int') and (spec.min is not None or spec.max is not None):
        lo = spec.min if spec.min is not None else -1e300
        hi = spec.max if spec.max is not None else 1e300
        if kind == 'int':
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(min(hi, 2**62)),
                                            step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
    return d


def plain(value):
    """A parameter value as the schema takes it: rclpy's array.array and tuples → list."""
    return list(value) if hasattr(value, '__len__') and not isinstance(value, str) else value


def wall_clock_overrides(kwargs: dict) -> dict:
    """``kwargs`` with ``use_sim_time`` forced false (a node that never reads /clock)."""
    overrides = [p for p in kwargs.get('parameter_overrides') or [] if p.name != 'use_sim_time']
    return dict(kwargs, parameter_overrides=overrides + [Parameter('use_sim_time', value=False)])


class SchemaNode(Node):
    """A node whose parameters come from the schema (see the module docstring).

    ``LIVE``: the parameters this node applies at run time (in :meth:`apply`); every
    other one is declared read-only.

    ``wall_clock=True`` is for a node that never reads ``get_clock()`` in sim time: an
    event-driven stage whose only time is the stamp of its input, the simulator that owns
    time, the bridge whose vehicle runs in real time. Its ``use_sim_time`` is forced false,
    which saves one ``/clock`` callback per step in the node and one delivery per step in
    the simulator's publish (~0.13 ms of CPU per node per step, docs/performance.md).
    ``bus``: composed mode's :class:`~.local_bus.LocalBus` (see ``wire/topics.py``).
    """

    LIVE: frozenset = frozenset()

    def __init__(self, node_name: str, wall_clock: bool = False, bus=None, **kwargs):
        super().__init__(node_name, **(wall_clock_overrides(kwargs) if wall_clock else kwargs))
        #: composed mode: the process's in-process delivery (ros/local_bus.py), else None
        self.bus = bus
        self._specs = node_specs(node_name)
        # A number is declared without its range (and writable) first, so that a bad value
        # given at start gets the schema's message; its full descriptor is set once the
        # configuration is built.
        ranged = []
        try:
            for name, (_, spec) in self._specs.items():
                full = descriptor(spec, spec.read_only or name not in self.LIVE)
                kind = spec_kind(spec)
                if kind in ('floats', 'strings') and not spec.default:   # typed, no value
                    self.declare_parameter(name, Parameter.Type.DOUBLE_ARRAY if kind ==
                                           'floats' else Parameter.Type.STRING_ARRAY, full)
                elif kind in ('float', 'int'):
                    self.declare_parameter(name, spec.default,
                                           descriptor(spec, read_only=False, ranges=False))
                    ranged.append((name, full))
                else:   # a value of the wrong type in a parameter file raises here
                    self.declare_parameter(name, spec.default, full)
            self.config = self.build(self.values())
        except (ParameterError, ParameterException) as exc:
            raise NodeParameterError(node_name, str(exc)) from None
        for name, full in ranged:
            self.set_descriptor(name, full)
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._apply)

    # -- what a node provides -----------------------------------------------------------
    def build(self, values: dict):
        """The node's configuration from {name: validated value}; ParameterError if the
        values do not fit together. Default: the values themselves."""
        return dict(values)

    def apply(self, config) -> None:
        """Take a new configuration (post-set; ``self.config`` is already ``config``)."""

    # -- machinery ----------------------------------------------------------------------
    def values(self, changes: dict | None = None) -> dict:
        """{name: validated value} of every declared schema parameter, ``changes`` on top
        (ParameterError naming the first that fails)."""
        vals = {}
        for name, (_, spec) in self._specs.items():
            if changes and name in changes:
                v = changes[name]
            else:
                try:
                    v = self.get_parameter(name).value
                except ParameterUninitializedException:   # a typed parameter, no value
                    v = None
            vals[name] = validate(spec, [] if v is None else plain(v))
        return vals

    def _validate(self, params: list[Parameter]) -> SetParametersResult:
        """On-set: every value against its schema entry, then the whole configuration."""
        changes = {p.name: p.value for p in params if p.name in self._specs}
        try:
            if changes:
                self.build(self.values(changes))
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply(self, params: list[Parameter]) -> None:
        """Post-set: rebuild the configuration from the values now set and apply it."""
        names = sorted(p.name for p in params if p.name in self._specs)
        if names:
            self.config = self.build(self.values())
            self.apply(self.config)
            self.get_logger().info(f'parameters changed: {names}; applied')

    def _named(self, result: SetParametersResult) -> SetParametersResult:
        if not result.successful and not result.reason.startswith(f'{self.get_name()}:'):
            result.reason = f'{self.get_name()}: {result.reason}'
        return result

    def set_parameters(self, parameter_list):
        """As rclpy's, with the node's name in every failure's reason."""
        return [self._named(r) for r in super().set_parameters(parameter_list)]

    def set_parameters_atomically(self, parameter_list):
        """As rclpy's (the parameter services call it), naming the node in a failure."""
        return self._named(super().set_parameters_atomically(parameter_list))


def group_names(group: str) -> frozenset:
    """Every parameter name of a schema group (for a node's ``LIVE``)."""
    return frozenset(s.name for s in SCHEMA[group])


class QgcNode(SchemaNode):
    """A chain stage or the simulator: ``self.scenario`` is the core Scenario built from
    the node's parameters; :meth:`on_scenario_changed` rebuilds its core stages."""

    def build(self, values: dict) -> Scenario:
        groups: dict = {}
        for name, v in values.items():
            groups.setdefault(self._specs[name][0], {})[name] = v
        return scenario_from_flat(validated_groups(groups), name=self.get_name())

    @property
    def scenario(self) -> Scenario:
        return self.config

    @property
    def world_frame(self) -> str:
        """The frame_id of odometry and of what the node publishes in the world (ENU):
        parameter ``world_frame``, map or odom (read once at start)."""
        return self.config.flat['shared']['world_frame']

    def apply(self, config) -> None:
        self.on_scenario_changed()

    def on_scenario_changed(self) -> None:
        """Rebuild core stages from ``self.scenario`` (override in nodes with state)."""
