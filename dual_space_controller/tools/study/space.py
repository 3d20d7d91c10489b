"""A sweep's search space (``--set NAME=VALUES``), its constraints (``--constraint``) and its grid / random points.

Values of one controller parameter:

- ``a,b,c``: a list (numbers become floats, anything else stays a string): every search picks from it;
- ``lo:hi:n``: ``n`` evenly spaced values from ``lo`` to ``hi``: the grid takes all, random picks among them,
  TPE searches ``[lo, hi]`` with that step;
- ``lo:hi``: the continuous interval (random and TPE; the grid needs ``n``); ``lo:hi:log``: log-uniform.

Every value (or both ends of an interval) is checked against the parameter's rule before any run starts, so
a wrong name or value is an error that names the parameter.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dual_space_controller.core.errors import ConfigError, DscError


@dataclass(frozen=True)
class Dim:
    """One swept parameter: a list of values, or an interval ``[lo, hi]`` (``n`` steps or continuous)."""

    name: str
    values: tuple[Any, ...] | None = None   # the list, or the n values of lo:hi:n
    lo: float | None = None
    hi: float | None = None
    log: bool = False

    @property
    def continuous(self) -> bool:
        """An interval without a fixed list of values."""
        return self.values is None

    @property
    def step(self) -> float | None:
        """The spacing of ``lo:hi:n`` values (None for a list or a continuous interval)."""
        if self.values is None or self.lo is None or self.hi is None or len(self.values) < 2:
            return None
        return (self.hi - self.lo) / (len(self.values) - 1)


def parse_values(spec: str) -> list[Any]:
    """``a,b,c`` (a list) or ``lo:hi:n`` (n evenly spaced values); numbers become floats, else strings."""
    d = parse_dim('value', spec)
    if d.values is None:
        raise DscError(f'range {spec!r} is an interval: a list of values needs lo:hi:n')
    return list(d.values)


def parse_dim(name: str, spec: str) -> Dim:
    """One ``--set`` value specification (see the module docstring)."""
    spec = spec.strip()
    if ':' in spec and ',' not in spec:
        parts = [p.strip() for p in spec.split(':')]
        if len(parts) not in (2, 3):
            raise DscError(f'--set {name}={spec}: a range is lo:hi:n, lo:hi or lo:hi:log')
        try:
            lo, hi = float(parts[0]), float(parts[1])
        except ValueError:
            raise DscError(f'--set {name}={spec}: lo and hi must be numbers') from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
            raise DscError(f'--set {name}={spec}: needs finite lo <= hi')
        if len(parts) == 2 or parts[2] == 'log':
            log = len(parts) == 3
            if log and lo <= 0:
                raise DscError(f'--set {name}={spec}: a log range needs lo > 0')
            if hi == lo:
                raise DscError(f'--set {name}={spec}: an interval needs lo < hi')
            return Dim(name, lo=lo, hi=hi, log=log)
        try:
            n = int(parts[2])
        except ValueError:
            raise DscError(f'--set {name}={spec}: n must be an integer (or "log")') from None
        if n < 1:
            raise DscError(f'--set {name}={spec}: n must be >= 1')
        return Dim(name, values=tuple(float(x) for x in np.linspace(lo, hi, n)), lo=lo, hi=hi)
    out: list[Any] = []
    for tok in spec.split(','):
        tok = tok.strip()
        if not tok:
            raise DscError(f'--set {name}={spec}: empty value')
        try:
            out.append(float(tok))
        except ValueError:
            out.append(tok)
    return Dim(name, values=tuple(out))


def parse_set(items: Iterable[str]) -> dict[str, Dim]:
    """``--set name=values`` options -> {name: Dim}; names are controller parameters, checked here."""
    out: dict[str, Dim] = {}
    for it in items:
        if '=' not in it:
            raise DscError(f'--set {it!r} must be NAME=VALUES')
        name, vals = (s.strip() for s in it.split('=', 1))
        if not name:
            raise DscError(f'--set {it!r}: no parameter name')
        dim = parse_dim(name, vals)
        check_dim(dim)
        out[name] = dim
    return out


def check_dim(dim: Dim) -> None:
    """Every value of ``dim`` (both ends of an interval) satisfies its parameter's rule, or ConfigError."""
    from dual_space_controller.core.config import CONTROLLER_PARAMS

    spec = CONTROLLER_PARAMS.specs.get(dim.name)
    if spec is None:
        raise ConfigError(dim.name, dim.values if dim.values is not None else (dim.lo, dim.hi),
                          'unknown parameter of node controller')
    for v in dim.values if dim.values is not None else (dim.lo, dim.hi):
        spec.validate(as_param_value(dim.name, v))


def as_param_value(name: str, value: Any) -> Any:
    """A swept scalar for an array parameter (e.g. gains.K_v) applies to every element."""
    from dual_space_controller.core.config import CONTROLLER_PARAMS

    spec = CONTROLLER_PARAMS.specs.get(name)
    if spec is None:
        raise ConfigError(name, value, 'unknown parameter of node controller')
    if spec.type.endswith('_array') and not isinstance(value, list):
        n = len(spec.default) if spec.default else 1
        return [value] * n
    if spec.type == 'integer' and isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def is_integer_param(name: str) -> bool:
    """The controller parameter takes whole numbers (TPE then suggests integers)."""
    from dual_space_controller.core.config import CONTROLLER_PARAMS

    spec = CONTROLLER_PARAMS.specs.get(name)
    return spec is not None and spec.type.removesuffix('_array') == 'integer'


def sweep_points(space: Mapping[str, Dim | Sequence[Any]], random_n: int | None,
                 seed: int) -> list[dict[str, Any]]:
    """The grid (all combinations) or ``random_n`` seeded random picks (uniform in intervals)."""
    dims = {n: d if isinstance(d, Dim) else Dim(n, values=tuple(d)) for n, d in space.items()}
    names = list(dims)
    if random_n is None:
        for d in dims.values():
            if d.values is None:
                raise DscError(f'--set {d.name}={d.lo:g}:{d.hi:g}{":log" if d.log else ""} is an interval: '
                               'the grid needs lo:hi:n or a list (or use --search random/tpe)')
        return [dict(zip(names, combo, strict=True))
                for combo in itertools.product(*(dims[n].values or () for n in names))]
    if random_n < 1:
        raise DscError(f'--trials/--random {random_n}: must be >= 1')
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(random_n):
        p: dict[str, Any] = {}
        for n in names:
            d = dims[n]
            if d.values is not None:
                p[n] = d.values[int(rng.integers(len(d.values)))]
            else:
                lo, hi = float(d.lo or 0.0), float(d.hi or 0.0)
                x = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if d.log else float(rng.uniform(lo, hi))
                p[n] = float(round(x)) if is_integer_param(n) else x
        out.append(p)
    return out


_OPS: dict[str, Callable[[float, float], bool]] = {
    '<=': lambda a, b: a <= b, '>=': lambda a, b: a >= b, '<': lambda a, b: a < b, '>': lambda a, b: a > b}


def parse_constraint(c: str) -> tuple[str, str, float]:
    """``metric<value`` (also <=, >, >=)."""
    for op in ('<=', '>=', '<', '>'):
        if op in c:
            k, v = c.split(op, 1)
            try:
                return k.strip(), op, float(v)
            except ValueError:
                raise DscError(f'constraint {c!r}: {v.strip()!r} is not a number') from None
    raise DscError(f'constraint {c!r} must be METRIC<VALUE (or <=, >, >=)')


def feasible(row: Mapping[str, Any], metric: str, constraints: Sequence[tuple[str, str, float]]) -> bool:
    """The run finished, has the metric, and meets every constraint."""
    ok = not row.get('error') and row.get(metric) is not None
    for k, op, v in constraints:
        x = row.get(k)
        ok = ok and x is not None and _OPS[op](float(x), v)
    return bool(ok)


def constraint_values(row: Mapping[str, Any], constraints: Sequence[tuple[str, str, float]]) -> list[float]:
    """Optuna's form of the constraints: <= 0 where met (a missing metric counts as violated by 1)."""
    out = []
    for k, op, v in constraints:
        x = row.get(k)
        if x is None:
            out.append(1.0)
        else:
            out.append(float(x) - v if op in ('<', '<=') else v - float(x))
    return out


def rank(rows: Sequence[dict[str, Any]], metric: str,
         constraints: Sequence[tuple[str, str, float]]) -> list[dict[str, Any]]:
    """Rows with ``feasible`` and ``rank``: feasible first, then by the metric (stable: by run on ties)."""
    for r in rows:
        r['feasible'] = feasible(r, metric, constraints)
    ranked = sorted(rows, key=lambda r: (not r['feasible'], r.get(metric) if r.get(metric) is not None
                                         else math.inf))
    for i, r in enumerate(ranked, start=1):
        r['rank'] = i
    return ranked
