"""Parameter specifications and ROS 2 YAML parameter files, without rclpy.

One :class:`ParamSpec` table per node is the single source of truth for a node's parameters: the ROS node
declares them from it (with descriptors: description, units, range, read-only), and the offline loop, the
command-line tools and the on-set callback validate values with it. A value that breaks a rule raises
:class:`~dual_space_controller.core.errors.ConfigError` naming the parameter, its value and the rule.

Parameter files use the ROS 2 format read by ``--ros-args --params-file``::

    controller:
      ros__parameters:
        gains:
          k_p: 50.0

Nested keys become dotted names (``gains.k_p``), as rcl's YAML parser does. ``/**`` applies to every node.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dual_space_controller.core.errors import ConfigError

#: Parameter type names, as in rcl_interfaces/ParameterType (without the PARAMETER_ prefix).
PARAM_TYPES = ('bool', 'integer', 'double', 'string', 'bool_array', 'integer_array', 'double_array',
               'string_array')

Check = Callable[[Any], str | None]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ROS name, type, default, documentation and the rules a value must meet.

    ``min``/``max`` bound a scalar or every element of an array (``min_exclusive`` makes ``min`` strict);
    ``length`` fixes an array's length (``None``: any length >= 1, ``0``: any length, also empty); ``choices``
    restricts a string; ``check`` is an extra rule returning an error text or ``None``.
    """

    name: str
    type: str
    default: Any
    description: str
    units: str = ''
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    length: int | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    check: Check | None = None

    def __post_init__(self) -> None:
        if self.type not in PARAM_TYPES:
            raise ValueError(f'ParamSpec {self.name}: unknown type {self.type!r}')

    @property
    def rule(self) -> str:
        """The rules as one human-readable sentence (also used in ROS descriptors)."""
        parts: list[str] = []
        if self.min is not None:
            parts.append(f"{'>' if self.min_exclusive else '>='} {self.min:g}")
        if self.max is not None:
            parts.append(f'<= {self.max:g}')
        if self.choices:
            parts.append('one of ' + ', '.join(self.choices))
        if self.type.endswith('_array') and self.length:
            parts.append(f'{self.length} elements')
        return ' and '.join(parts)

    def validate(self, value: Any) -> Any:
        """Return ``value`` converted to this parameter's Python type, or raise ConfigError."""
        v = _coerce(self, value)
        items: Sequence[Any] = v if isinstance(v, list) else [v]
        if isinstance(v, list):
            if self.length is None and len(v) == 0:
                raise ConfigError(self.name, value, 'must not be empty')
            if self.length and len(v) != self.length:
                raise ConfigError(self.name, value, f'must have {self.length} elements, has {len(v)}')
        for x in items:
            if isinstance(x, float) and not math.isfinite(x):
                raise ConfigError(self.name, value, 'must be finite')
            if self.min is not None and isinstance(x, int | float) and not isinstance(x, bool):
                if x < self.min or (self.min_exclusive and x == self.min):
                    raise ConfigError(self.name, value, f'must be {self.rule}')
            if self.max is not None and isinstance(x, int | float) and not isinstance(x, bool) and x > self.max:
                raise ConfigError(self.name, value, f'must be {self.rule}')
            if self.choices is not None and x not in self.choices:
                raise ConfigError(self.name, value, f'must be one of {", ".join(self.choices)}')
        if self.check is not None:
            msg = self.check(v)
            if msg:
                raise ConfigError(self.name, value, msg)
        return v


def _coerce(spec: ParamSpec, value: Any) -> Any:
    base = spec.type.removesuffix('_array')
    if spec.type.endswith('_array'):
        if isinstance(value, str | bytes) or not isinstance(value, Iterable):
            raise ConfigError(spec.name, value, f'must be a list ({spec.type})')
        return [_coerce_scalar(spec, base, x, value) for x in value]
    return _coerce_scalar(spec, base, value, value)


def _coerce_scalar(spec: ParamSpec, base: str, x: Any, whole: Any) -> Any:
    if base == 'bool':
        if isinstance(x, bool):
            return x
        raise ConfigError(spec.name, whole, 'must be true or false')
    if base == 'integer':
        if isinstance(x, int) and not isinstance(x, bool):
            return int(x)
        if isinstance(x, float) and x.is_integer():
            return int(x)
        raise ConfigError(spec.name, whole, 'must be an integer')
    if base == 'double':
        # An integer where a double is expected is accepted (YAML `50` for `50.0`).
        if isinstance(x, int | float) and not isinstance(x, bool):
            return float(x)
        raise ConfigError(spec.name, whole, 'must be a number')
    if isinstance(x, str):
        return x
    raise ConfigError(spec.name, whole, 'must be a string')


class ParamTable:
    """An ordered set of :class:`ParamSpec` for one node."""

    def __init__(self, node_name: str, specs: Iterable[ParamSpec]) -> None:
        self.node_name = node_name
        self.specs: dict[str, ParamSpec] = {}
        for s in specs:
            if s.name in self.specs:
                raise ValueError(f'duplicate parameter {s.name}')
            self.specs[s.name] = s

    def __iter__(self) -> Any:
        return iter(self.specs.values())

    def __contains__(self, name: object) -> bool:
        return name in self.specs

    def defaults(self) -> dict[str, Any]:
        """All parameters at their defaults."""
        return {n: s.default for n, s in self.specs.items()}

    def validate(self, values: Mapping[str, Any], *, base: Mapping[str, Any] | None = None,
                 allow_unknown: bool = False) -> dict[str, Any]:
        """Validate ``values`` over ``base`` (default: the defaults); unknown names are errors."""
        out = dict(self.defaults() if base is None else base)
        for name, value in values.items():
            spec = self.specs.get(name)
            if spec is None:
                if allow_unknown:
                    continue
                raise ConfigError(name, value, f'unknown parameter of node {self.node_name!r}')
            out[name] = spec.validate(value)
        return out


# ---------------------------------------------------------------------------------------------------------
# ROS 2 parameter files


def flatten(tree: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    """Nested mapping -> dotted names, as rcl's YAML parameter parser does."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        name = f'{prefix}.{k}' if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten(v, name))
        else:
            out[name] = v
    return out


def read_param_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read one ROS 2 parameter file: ``{node_name: {dotted_param: value}}``.

    Node names are given without a leading slash (``/controller`` and ``controller`` are the same);
    ``/**`` is kept as the key ``'/**'``.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError('params_file', str(p), f'cannot be read: {e.strerror}') from e
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError('params_file', str(p), f'is not valid YAML: {e}') from e
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError('params_file', str(p), 'must map node names to {ros__parameters: ...}')
    out: dict[str, dict[str, Any]] = {}
    for node, body in doc.items():
        if not isinstance(body, dict) or 'ros__parameters' not in body:
            raise ConfigError('params_file', str(p), f'node {node!r} has no ros__parameters mapping')
        params = body['ros__parameters']
        if params is None:
            params = {}
        if not isinstance(params, dict):
            raise ConfigError('params_file', str(p), f'{node}.ros__parameters must be a mapping')
        key = str(node) if str(node) == '/**' else str(node).lstrip('/')
        out.setdefault(key, {}).update(flatten(params))
    return out


def merge_param_files(paths: Iterable[str | Path]) -> dict[str, dict[str, Any]]:
    """Read several parameter files; later files override earlier ones, parameter by parameter."""
    merged: dict[str, dict[str, Any]] = {}
    for p in paths:
        for node, params in read_param_file(p).items():
            merged.setdefault(node, {}).update(params)
    return merged


def params_for_node(merged: Mapping[str, Mapping[str, Any]], node_name: str) -> dict[str, Any]:
    """The overrides a node sees: ``/**`` first, then its own section."""
    out: dict[str, Any] = dict(merged.get('/**', {}))
    out.update(merged.get(node_name.lstrip('/'), {}))
    return out


def write_param_file(path: str | Path, nodes: Mapping[str, Mapping[str, Any]]) -> None:
    """Write ``{node: {dotted: value}}`` as a ROS 2 parameter file (nested keys)."""
    doc: dict[str, Any] = {}
    for node, params in nodes.items():
        tree: dict[str, Any] = {}
        for name, value in params.items():
            cur = tree
            *head, last = name.split('.')
            for h in head:
                cur = cur.setdefault(h, {})
            cur[last] = value
        doc[node] = {'ros__parameters': tree}
    Path(path).write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def config_dir() -> Path:
    """The package's ``config/`` directory: the installed share directory if found, else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory('dual_space_controller')) / 'config'
        if share.is_dir():
            return share
    except Exception:
        pass
    return Path(__file__).resolve().parents[2] / 'config'


def resolve_config_path(value: str) -> Path:
    """Resolve a file parameter: absolute, ``package://dual_space_controller/config/NAME``, or relative to config/."""
    prefix = 'package://dual_space_controller/config/'
    if value.startswith(prefix):
        return config_dir() / value[len(prefix):]
    p = Path(value)
    return p if p.is_absolute() else config_dir() / p


#: Parameters every rclpy node has; accepted in any section and ignored by the offline tools.
ROS_BUILTIN_PARAMS = frozenset({'use_sim_time', 'start_type_description_service'})


def node_overrides(merged: Mapping[str, Mapping[str, Any]], table: ParamTable,
                   ignore: frozenset[str] = frozenset()) -> dict[str, Any]:
    """The validated parameters of ``table``'s node from merged files (its section strict, ``/**`` lenient).

    A name in the node's own section that the node does not have is a ConfigError (a typo must not pass
    silently), unless it is in ``ignore`` (parameters of the ROS node that the core does not use);
    ``/**`` entries apply only where the node has the parameter, as in ROS.
    """
    own = {k: v for k, v in merged.get(table.node_name, {}).items()
           if k not in ROS_BUILTIN_PARAMS and k not in ignore}
    wild = {k: v for k, v in merged.get('/**', {}).items() if k in table}
    return table.validate(wild | own)
