# mypy: allow-untyped-calls
# (rclpy in Jazzy leaves Parameter and Node methods unannotated.)
"""Declaring a :class:`~dual_space_controller.core.params.ParamTable` on an rclpy node (used by the bag nodes).

Every parameter gets a ``ParameterDescriptor`` built from its
:class:`~dual_space_controller.core.params.ParamSpec`: description with units and rule,
``FloatingPointRange``/``IntegerRange`` when bounded, ``read_only``. Values (defaults, ``--ros-args -p``,
``--params-file``, constructor overrides) are then validated by the table, so a bad value raises
:class:`~dual_space_controller.core.errors.ConfigError` naming the parameter, its value and the rule.
Writable parameters are validated again by an on-set callback.

An array parameter whose default is empty is declared by type (rclpy would infer ``BYTE_ARRAY`` from
``[]``); if nothing overrides it, it reads as not set, which means its (empty) default.
"""

from __future__ import annotations

import math
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.params import ParamSpec, ParamTable

_TYPES = {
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


def descriptor_for(spec: ParamSpec) -> ParameterDescriptor:
    """The ROS parameter descriptor of one spec (description incl. units and rule, range, read-only)."""
    text = spec.description
    if spec.units:
        text += f' [{spec.units}]'
    d = ParameterDescriptor(name=spec.name, type=_TYPES[spec.type].value, description=text,
                            additional_constraints=spec.rule, read_only=spec.read_only)
    if spec.min is not None or spec.max is not None:
        base = spec.type.removesuffix('_array')
        if base == 'double':
            d.floating_point_range = [FloatingPointRange(
                from_value=float(spec.min) if spec.min is not None else -math.inf,
                to_value=float(spec.max) if spec.max is not None else math.inf, step=0.0)]
        elif base == 'integer':
            d.integer_range = [IntegerRange(
                from_value=math.ceil(spec.min) if spec.min is not None else _INT64_MIN,
                to_value=math.floor(spec.max) if spec.max is not None else _INT64_MAX, step=1)]
    return d


def declare_table(node: Node, table: ParamTable) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node`` and return the validated values.

    Raises ConfigError for a value of the wrong type, out of range or breaking a rule.
    """
    for spec in table:
        default: Any = spec.default
        if spec.type.endswith('_array') and not default:
            default = _TYPES[spec.type]
        try:
            node.declare_parameter(spec.name, default, descriptor_for(spec))
        except InvalidParameterTypeException as e:
            raise ConfigError(spec.name, _override(node, spec.name), f'must be of type {spec.type}') from e
        except InvalidParameterValueException as e:
            raise ConfigError(spec.name, _override(node, spec.name), f'must be {spec.rule}') from e
    values: dict[str, Any] = {}
    for spec in table:
        p = node.get_parameter_or(spec.name, Parameter(spec.name, Parameter.Type.NOT_SET))
        values[spec.name] = spec.default if p.type_ == Parameter.Type.NOT_SET else p.value
    validated = table.validate(values)

    def on_set(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            spec = table.specs.get(p.name)
            if spec is None:
                continue
            try:
                spec.validate(p.value)
            except ConfigError as e:
                return SetParametersResult(successful=False, reason=str(e))
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
    return validated


def _override(node: Node, name: str) -> Any:
    p = getattr(node, '_parameter_overrides', {}).get(name)
    return p.value if p is not None else None
