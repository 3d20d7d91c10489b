# mypy: allow-untyped-calls
"""The one parameter bridge: ParamTable specs -> rclpy parameters with descriptors, and back.

:func:`declare_params` declares every parameter of a :class:`~dual_space_controller.core.params.ParamTable`
on a node with a ``ParameterDescriptor`` (description with units and rule, ``FloatingPointRange`` /
``IntegerRange`` for bounded scalars, ``read_only``), after validating the values the node got from
``--ros-args --params-file`` / ``-p`` with the table, so a bad value raises
:class:`~dual_space_controller.core.errors.ConfigError`
naming the parameter, its value and the rule (the same
text as the offline tools). Two ROS quirks are absorbed there: an integer where a double is declared
(YAML ``50`` for ``50.0``) is accepted, and an empty YAML list (which rcl passes as "not set") means an
empty array. :func:`read_params` reads the values back into the table's flat dict.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.params import ROS_BUILTIN_PARAMS, ParamSpec, ParamTable

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------------------
# Parameters


_ROS_TYPES = {
    'bool': Parameter.Type.BOOL,
    'integer': Parameter.Type.INTEGER,
    'double': Parameter.Type.DOUBLE,
    'string': Parameter.Type.STRING,
    'bool_array': Parameter.Type.BOOL_ARRAY,
    'integer_array': Parameter.Type.INTEGER_ARRAY,
    'double_array': Parameter.Type.DOUBLE_ARRAY,
    'string_array': Parameter.Type.STRING_ARRAY,
}
_INT64_MIN = -(1 << 63)
_INT64_MAX = (1 << 63) - 1


def descriptor_for(spec: ParamSpec, *, read_only: bool | None = None) -> ParameterDescriptor:
    """The ``ParameterDescriptor`` of one spec: description with units and rule, range, read-only."""
    text = spec.description
    if spec.units:
        text += f' [{spec.units}]'
    rule = spec.rule
    if spec.check is not None:
        rule = f'{rule}; further rules checked by the node' if rule else 'rules checked by the node'
    if spec.rule:
        text += f' (must be {spec.rule})'
    d = ParameterDescriptor(name=spec.name, type=_ROS_TYPES[spec.type].value, description=text,
                            additional_constraints=rule,
                            read_only=spec.read_only if read_only is None else read_only)
    # Ranges are defined for scalar parameters only (rcl_interfaces/ParameterDescriptor); they are inclusive,
    # so a strict bound (> 0) is stated in additional_constraints and enforced by the table.
    if spec.min is not None or spec.max is not None:
        if spec.type == 'double':
            d.floating_point_range = [FloatingPointRange(
                from_value=float(spec.min) if spec.min is not None else -math.inf,
                to_value=float(spec.max) if spec.max is not None else math.inf, step=0.0)]
        elif spec.type == 'integer':
            d.integer_range = [IntegerRange(
                from_value=math.ceil(spec.min) if spec.min is not None else _INT64_MIN,
                to_value=math.floor(spec.max) if spec.max is not None else _INT64_MAX, step=1)]
    return d


def _override_value(spec: ParamSpec, p: Parameter) -> Any:
    """The Python value of an override; rcl gives an empty YAML list as NOT_SET."""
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


def declare_params(node: Node, table: ParamTable, *, read_only: Callable[[ParamSpec], bool] | None = None,
                   warn_unknown: bool = True) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node``; return the validated flat values.

    The node's overrides (parameter files, ``-p``) are validated by the table first, so the error names the
    parameter and the rule; then each parameter is declared with its descriptor and the validated value.
    ``read_only(spec)`` overrides the descriptors' read-only flag (e.g. everything but the run-time gains).
    Overrides the table does not know are logged as warnings (they may come from a ``/**`` section).
    Raises ConfigError.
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
        given[name] = _override_value(spec, p)
    values = table.validate(given)
    for spec in table:
        v = values[spec.name]
        default: Any = _ROS_TYPES[spec.type] if spec.type.endswith('_array') and not v else ros_value(spec, v)
        ro = spec.read_only if read_only is None else read_only(spec)
        node.declare_parameter(spec.name, default, descriptor_for(spec, read_only=ro), ignore_override=True)
    return values


def read_params(node: Node, table: ParamTable) -> dict[str, Any]:
    """The current values of ``table``'s parameters on ``node`` (an unset array reads as empty)."""
    out: dict[str, Any] = {}
    for spec in table:
        p = node.get_parameter(spec.name)
        out[spec.name] = _override_value(spec, p)
    return out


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
            updates[p.name] = spec.validate(_override_value(spec, p))
        except ConfigError as e:
            return {}, str(e)
    return updates, None


