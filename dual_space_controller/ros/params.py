# mypy: allow-untyped-calls
# (rclpy in Jazzy leaves Parameter and Node methods unannotated.)
"""The one parameter bridge: ParamTable specs -> rclpy parameters with descriptors, and back.

Every node of the package (controller, scara_plant, psd_camera, recorder, replay) declares its parameters
with :func:`declare_params`:

1. the node's overrides (``--ros-args --params-file`` / ``-p``, or ``parameter_overrides=`` of the
   constructor) are validated by the table *first*, so a bad value raises
   :class:`~dual_space_controller.core.errors.ConfigError` naming the parameter, its value and the rule (the
   same text as the offline tools), before rclpy's own type check could answer with a less helpful one;
2. each parameter is then declared with its ``ParameterDescriptor`` (:func:`descriptor_for`: description with
   units and rule, ``FloatingPointRange`` / ``IntegerRange`` for bounded scalars, ``read_only``) and the
   validated value (``ignore_override``: the value is already the override);
3. a pre-set callback (:func:`retype_parameters`) makes run-time sets forgiving in the two ways rcl is at
   start-up: an integer where a double is declared, and an empty list of any array type for an array.

Three ROS quirks are absorbed here:

* an integer where a double is declared (YAML ``50`` for ``50.0``) is accepted;
* an empty YAML list, which rcl passes as "not set", means an empty array;
* **a typed empty array has to be declared with a value.** rclpy infers ``BYTE_ARRAY`` from ``[]``, and a
  parameter declared by type alone (``declare_parameter(name, Parameter.Type.DOUBLE_ARRAY)``) has no value:
  ``get_parameter`` raises ``ParameterUninitializedException``, on which rclpy's ``get_parameters`` service
  answers *no values at all* for the whole request (``ParameterService._get_parameters_callback``), so
  ``ros2 param get`` says "Parameter not set" and ``ros2 param dump`` gives ``{}``. :func:`declare_params`
  therefore declares such a parameter by type with a writable descriptor, sets the typed empty array with
  ``set_parameters([Parameter(name, Parameter.Type.DOUBLE_ARRAY, [])])``, and then applies the real
  descriptor with ``set_descriptor`` (all public rclpy API; it happens in the constructor, before the node
  spins, so nobody can set the parameter in between).

:func:`read_params` reads the values back into the table's flat dict; :func:`parameter_updates` validates
the parameters of an on-set callback; :func:`validate_on_set` is such a callback for nodes without
cross-parameter rules (the bag nodes).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.params import ROS_BUILTIN_PARAMS, ParamSpec, ParamTable

#: rclpy's type of each :data:`~dual_space_controller.core.params.PARAM_TYPES` name.
ROS_TYPES = {
    'bool': Parameter.Type.BOOL,
    'integer': Parameter.Type.INTEGER,
    'double': Parameter.Type.DOUBLE,
    'string': Parameter.Type.STRING,
    'bool_array': Parameter.Type.BOOL_ARRAY,
    'integer_array': Parameter.Type.INTEGER_ARRAY,
    'double_array': Parameter.Type.DOUBLE_ARRAY,
    'string_array': Parameter.Type.STRING_ARRAY,
}
_ARRAY_TYPES = frozenset({Parameter.Type.BYTE_ARRAY, Parameter.Type.BOOL_ARRAY, Parameter.Type.INTEGER_ARRAY,
                          Parameter.Type.DOUBLE_ARRAY, Parameter.Type.STRING_ARRAY})
INT64_MIN = -(1 << 63)
INT64_MAX = (1 << 63) - 1


def descriptor_for(spec: ParamSpec, *, read_only: bool | None = None) -> ParameterDescriptor:
    """The ``ParameterDescriptor`` of one spec: description with units and rule, range, read-only.

    ``additional_constraints`` holds the rule (and says when the node checks more, e.g. lengths that must
    match the URDF). Ranges are defined for scalar parameters only (rcl_interfaces/ParameterDescriptor) and
    are inclusive, so a strict bound (> 0) is stated in the rule and enforced by the table.
    """
    text = spec.description
    if spec.units:
        text += f' [{spec.units}]'
    if spec.rule:
        text += f' (must be {spec.rule})'
    rule = spec.rule
    if spec.check is not None:
        rule = f'{rule}; further rules checked by the node' if rule else 'rules checked by the node'
    d = ParameterDescriptor(name=spec.name, type=ROS_TYPES[spec.type].value, description=text,
                            additional_constraints=rule,
                            read_only=spec.read_only if read_only is None else read_only)
    if spec.min is not None or spec.max is not None:
        if spec.type == 'double':
            d.floating_point_range = [FloatingPointRange(
                from_value=float(spec.min) if spec.min is not None else -math.inf,
                to_value=float(spec.max) if spec.max is not None else math.inf, step=0.0)]
        elif spec.type == 'integer':
            d.integer_range = [IntegerRange(
                from_value=math.ceil(spec.min) if spec.min is not None else INT64_MIN,
                to_value=math.floor(spec.max) if spec.max is not None else INT64_MAX, step=1)]
    return d


def python_value(spec: ParamSpec, p: Parameter) -> Any:
    """The Python value of a parameter (an override, a set request, a declared one) for ``spec``'s table.

    rcl gives an empty YAML list as NOT_SET: that is an empty array here. Arrays come back as lists (rclpy
    hands out ``array.array`` for numbers). Raises ConfigError for NOT_SET on a scalar.
    """
    if p.type_ == Parameter.Type.NOT_SET:
        if spec.type.endswith('_array'):
            return []
        raise ConfigError(spec.name, None, f'has no value (expected {spec.type})')
    v = p.value
    # an array parameter given a scalar (a string is iterable!) stays a scalar: the table says 'must be a list'
    return list(v) if spec.type.endswith('_array') and isinstance(v, list | tuple | array) else v


def ros_value(spec: ParamSpec, value: Any) -> Any:
    """A validated value as rclpy wants it for ``spec``'s type (floats for doubles, lists for arrays)."""
    if spec.type == 'double':
        return float(value)
    if spec.type == 'double_array':
        return [float(x) for x in value]
    if spec.type.endswith('_array'):
        return list(value)
    return value


def retyped(spec: ParamSpec, p: Parameter) -> Parameter:
    """``p`` in ``spec``'s rclpy type where the conversion is exact; otherwise ``p`` unchanged.

    An empty array of any type becomes the declared array type (``ros2 param set NODE NAME "[]"`` sends a
    BOOL_ARRAY: its YAML guess for an empty list); an integer becomes a double, integers a double array.
    Anything else is left for rclpy's type check and the table's rules to refuse.
    """
    want = ROS_TYPES[spec.type]
    if p.type_ == want:
        return p
    if want in _ARRAY_TYPES and p.type_ in _ARRAY_TYPES and len(p.value) == 0:
        return Parameter(p.name, want, [])
    if want == Parameter.Type.DOUBLE and p.type_ == Parameter.Type.INTEGER and float(p.value) == p.value:
        return Parameter(p.name, want, float(p.value))
    if want == Parameter.Type.DOUBLE_ARRAY and p.type_ == Parameter.Type.INTEGER_ARRAY \
            and all(float(x) == x for x in p.value):
        return Parameter(p.name, want, [float(x) for x in p.value])
    return p


def retype_parameters(table: ParamTable) -> Callable[[list[Parameter]], list[Parameter]]:
    """A pre-set parameters callback: :func:`retyped` on every parameter of ``table`` in a set request."""

    def pre_set(params: list[Parameter]) -> list[Parameter]:
        out = []
        for p in params:
            spec = table.specs.get(p.name)
            out.append(p if spec is None else retyped(spec, p))
        return out

    return pre_set


def _declare(node: Node, spec: ParamSpec, value: Any, descriptor: ParameterDescriptor) -> None:
    if not (spec.type.endswith('_array') and len(value) == 0):
        node.declare_parameter(spec.name, ros_value(spec, value), descriptor, ignore_override=True)
        return
    # A typed empty array (see the module docstring): by type, then the value, then the real descriptor.
    ptype = ROS_TYPES[spec.type]
    node.declare_parameter(spec.name, ptype, descriptor_for(spec, read_only=False), ignore_override=True)
    result = node.set_parameters([Parameter(spec.name, ptype, [])])[0]
    if not result.successful:
        raise ConfigError(spec.name, [], result.reason)
    if descriptor.read_only:
        node.set_descriptor(spec.name, descriptor)


def declare_params(node: Node, table: ParamTable, *, read_only: Callable[[ParamSpec], bool] | None = None,
                   warn_unknown: bool = True) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node``; return the validated flat values.

    The node's overrides are validated by the table first (the error names the parameter and the rule),
    then each parameter is declared with its descriptor and the validated value, and
    :func:`retype_parameters` is added as a pre-set callback. ``read_only(spec)`` overrides the
    descriptors' read-only flag. Overrides the table does not know are logged as warnings (they may come
    from a ``/**`` section). Call it before adding the node's own on-set callback. Raises ConfigError.
    """
    overrides: Mapping[str, Parameter] = getattr(node, '_parameter_overrides', {}) or {}
    given: dict[str, Any] = {}
    for name, p in overrides.items():
        spec = table.specs.get(name)
        if spec is None:
            if warn_unknown and name not in ROS_BUILTIN_PARAMS and not name.startswith('qos_overrides.'):
                node.get_logger().warning(f"parameter '{name}' is not a parameter of node "
                                          f"'{table.node_name}': ignored")
            continue
        given[name] = python_value(spec, p)
    values = table.validate(given)
    for spec in table:
        ro = spec.read_only if read_only is None else read_only(spec)
        _declare(node, spec, values[spec.name], descriptor_for(spec, read_only=ro))
    node.add_pre_set_parameters_callback(retype_parameters(table))
    return values


def read_params(node: Node, table: ParamTable) -> dict[str, Any]:
    """The current values of ``table``'s parameters on ``node``."""
    return {spec.name: python_value(spec, node.get_parameter(spec.name)) for spec in table}


def parameter_updates(table: ParamTable, params: Sequence[Parameter]) -> tuple[dict[str, Any], str | None]:
    """The table's parameters among ``params`` as ``{name: python value}``, or an error text.

    Used by on-set callbacks: each value is validated by its spec; names outside the table are skipped.
    """
    updates: dict[str, Any] = {}
    for p in params:
        spec = table.specs.get(p.name)
        if spec is None:
            continue
        try:
            updates[p.name] = spec.validate(python_value(spec, p))
        except ConfigError as e:
            return {}, str(e)
    return updates, None


def validate_on_set(table: ParamTable) -> Callable[[list[Parameter]], SetParametersResult]:
    """An on-set parameters callback that refuses any value breaking its spec's rules (the reason: the rule)."""

    def on_set(params: list[Parameter]) -> SetParametersResult:
        _, error = parameter_updates(table, params)
        return SetParametersResult(successful=error is None, reason=error or '')

    return on_set
