"""The controller's published state vector: its layout, encode AND decode (no rclpy, no messages).

``/controller/controller_state`` is a named vector (a ``sensor_msgs/JointState``: ``name[i]`` = field,
``position[i]`` = value). This module is the one place that knows its layout; the controller node encodes with
it, every reader (the run table, the bag tools, ``rerun``, the fault suite, the Foxglove layout) decodes with it.

Layout (fixed at the controller's first step, :meth:`StateLayout.from_step`)
    :data:`NODE_FIELDS` (what the node adds: times, the Cartesian-region flag, input counters), ``x[...]`` (the
    measurement given to the step), ``theta_hat[...]`` (the estimate used), then every field of
    :class:`~dual_space_controller.core.controller.StepOutput` in its order: scalars by name (booleans 0/1, the
    phase as its number), 1-D arrays as ``name[i]``; 2-D arrays (Y_d) are left out; an optional array that is
    None at the first step (``x_used``) is measurement-like: 2m entries, NaN while it is None. A new field of
    the core appears here, in every reader and in the Foxglove layout without a change anywhere else.

Index table (m feature points, n joints, p = 2 task coordinates, n_theta dynamic parameters; ``[i]`` = element i
of a vector; booleans are 0/1; "never" is NaN):

==========================  ==========================================================================
name                        value
==========================  ==========================================================================
t                           control time of the step (s)
clock_tau                   trajectory clock τ before the step (s)
t_r, t_v                    first time in the Cartesian region / in the image region (s)
in_cartesian_region         Δε_r = 0 (inside the Cartesian region)
rejected_joint_states       joint states rejected so far (every reason)
input_age                   realtime: system time at the command's publication minus the joint state's
                            stamp (s); lockstep: 0
rejected_images             image messages rejected so far (every reason)
stale_joint_states          joint states too old to act on (no command) so far
withheld_commands           steps without a torque command so far (every reason)
last_withheld_reason        why the last command was withheld: 0 never, 1 stale joint state, 2 step error,
                            3 non-finite torque or estimate (:data:`WITHHELD_REASONS`)
x[0..2m-1]                  measured image points used (x_h, x_v per point, V)
theta_hat[0..n_theta-1]     the estimate used in this step (before the update (25))
tau[0..n-1], tau_raw[..]    commanded torque after / before the optional limit (N m)
phase                       0 reaching, 1 transition, 2 tracking (``core.controller.Phase``)
visible                     every feature point measured
in_image_region             feature inside the image region (f_h < 0 for every point)
running                     the trajectory clock (22) advances after this step
r[0..p-1]                   end effector position from the controller's kinematics (m)
x_d[0..2m-1]                desired image points (V);  x_d_dot[...] their rate (V/s)
x_a_dot[0..2m-1]            the reference vector (before (23)) (V/s)
dxi_h[..], dxi_l[..]        image region errors (16)-(17)
deps_r[0..p-1]              Cartesian region error (21)
f_h[0..m-1]                 high-order region function per point
s[0..n-1], q_dot_r[..]      sliding vector (23) (rad/s) and reference joint rate; q_ddot_r[..] its rate
theta_dot[..]               the rate of θ_hat (25)
P_c, P_r, V_hat             image and Cartesian potentials (13), (19); 1/2 s^T M(θ_hat) s + P_c + P_r
image_error                 ||x - x_d|| (V); NaN when not visible
damping                     λ of the singularity guard (m); 0 away from singular configurations
theta_held                  the update (25) was refused (it would have made M(θ_hat) indefinite)
x_used[0..2m-1]             the measurement after the timeout and latency handling (V; NaN: not used)
==========================  ==========================================================================

Decoding (:class:`StateLayout` of the names a message carries)
    ``layout.get(vec, 'x')`` is the vector slice, ``layout.get(vec, 'V_hat')`` or ``layout.get(vec, 'x[1]')`` a
    scalar; :meth:`StateLayout.step_output` rebuilds a StepOutput (a field the vector does not carry keeps its
    default, or is empty if it has none: Y_d). A vector published by an older version decodes by its own names.

Example (one point, two joints, three parameters)::

    layout = StateLayout.from_step(x, state.theta_hat, out)
    vec = layout.encode(t, x, state, new_state, out, counters, input_age)   # float per name
    layout.names[:4]                     # ('t', 'clock_tau', 't_r', 't_v')
    StateLayout(layout.names).get(vec, 'tau')   # array([tau_1, tau_2])
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dual_space_controller.core.controller import ControllerState, Phase, StepOutput
from dual_space_controller.core.errors import DscError

Array = NDArray[np.float64]

#: The fields of the vector that come from the node, not from :class:`StepOutput` (in this order).
NODE_FIELDS = ('t', 'clock_tau', 't_r', 't_v', 'in_cartesian_region', 'rejected_joint_states', 'input_age',
               'rejected_images', 'stale_joint_states', 'withheld_commands', 'last_withheld_reason')

#: Why a step published no torque command: the code in ``last_withheld_reason`` (0: never happened).
WITHHELD_REASONS = {'stale_joint_state': 1, 'step_error': 2, 'non_finite_output': 3}

#: The node's counters, in the order :meth:`StateLayout.encode` takes them.
COUNTERS = ('rejected_joint_states', 'rejected_images', 'stale_joint_states', 'withheld_commands',
            'last_withheld_reason')

#: The vectors the node adds after :data:`NODE_FIELDS` (the measurement and the estimate used).
NODE_VECTORS = ('x', 'theta_hat')

_FIELDS = tuple(dataclasses.fields(StepOutput))
_KIND_FLOAT, _KIND_BOOL, _KIND_PHASE, _KIND_VECTOR = range(4)


class StateLayoutError(DscError, LookupError):
    """A state vector lacks a field a reader asked for, or its names are not a layout."""


def _kind(fld: dataclasses.Field[Any], index: int | slice) -> int:
    if isinstance(index, slice):
        return _KIND_VECTOR
    if fld.name == 'phase':
        return _KIND_PHASE
    return _KIND_BOOL if fld.type in (bool, 'bool') else _KIND_FLOAT


def _empty(fld: dataclasses.Field[Any]) -> Any:
    """The value of a StepOutput field the vector does not carry (None: keep the field's default)."""
    if fld.default is not dataclasses.MISSING or fld.default_factory is not dataclasses.MISSING:
        return None
    return np.zeros((0, 0)) if fld.name == 'Y_d' else np.zeros(0)


class StateLayout:
    """Names and positions of the fields of one ``controller_state`` vector; encodes and decodes it.

    ``StateLayout(names)`` reads the names a message carries: ``index[name]`` is the position of a scalar or
    of one element (``'x[0]'``), the slice of a vector (``'x'``); vectors are contiguous ``base[0..k-1]``.
    """

    def __init__(self, names: Sequence[str]) -> None:
        self.names: tuple[str, ...] = tuple(str(n) for n in names)
        index: dict[str, int | slice] = {}
        starts: dict[str, list[int]] = {}
        for i, n in enumerate(self.names):
            index[n] = i
            if n.endswith(']') and '[' in n:
                starts.setdefault(n[:n.index('[')], []).append(i)
        for base, idx in starts.items():
            if base in index or idx != list(range(idx[0], idx[0] + len(idx))) or \
                    [self.names[i] for i in idx] != [f'{base}[{k}]' for k in range(len(idx))]:
                raise StateLayoutError(f'controller_state names: {base}[..] must be {base}[0], {base}[1], ... '
                                       f'side by side (and no scalar {base!r})')
            index[base] = slice(idx[0], idx[-1] + 1)
        self.index: Mapping[str, int | slice] = index
        # StepOutput fields: (name, kind, index) of those carried, (name, value) of those not carried
        self._carried = [(f.name, _kind(f, index[f.name]), index[f.name]) for f in _FIELDS if f.name in index]
        self._absent = [(f.name, v) for f in _FIELDS if f.name not in index and (v := _empty(f)) is not None]
        # encoding: the StepOutput fields in their order, 0 for a scalar, else the vector's size
        self._encoded: list[tuple[str, int]] = [(n, 0 if k != _KIND_VECTOR else self.size(n))
                                                 for n, k, _ in self._carried]
        expected = [*NODE_FIELDS, *(f'{v}[{i}]' for v in NODE_VECTORS for i in range(self._size_or_0(v)))]
        for n, size in self._encoded:
            expected += [n] if size == 0 else [f'{n}[{i}]' for i in range(size)]
        self._encodable = self.names == tuple(expected)

    @classmethod
    def from_step(cls, x: Array, theta_hat: Array, out: StepOutput) -> StateLayout:
        """The layout the controller node fixes at its first step (see the module docstring)."""
        names = [*NODE_FIELDS, *(f'x[{i}]' for i in range(x.shape[0])),
                 *(f'theta_hat[{i}]' for i in range(theta_hat.shape[0]))]
        for f in _FIELDS:
            v = getattr(out, f.name)
            if v is None:
                size = x.shape[0]          # the optional arrays are measurement-like (x_used)
            elif isinstance(v, np.ndarray | list | tuple):
                a = np.asarray(v)
                if a.ndim != 1:
                    continue
                size = a.shape[0]
            else:
                names.append(f.name)
                continue
            names += [f'{f.name}[{i}]' for i in range(size)]
        return cls(names)

    # -- encode ---------------------------------------------------------------------------------------------
    def encode(self, t: float, x: Array, state: ControllerState, new_state: ControllerState, out: StepOutput,
               counters: Sequence[float], input_age: float) -> list[float]:
        """The values in the order of :attr:`names` (``state``: before the step, ``new_state``: after).

        ``counters``: :data:`COUNTERS` (rejected_joint_states, rejected_images, stale_joint_states,
        withheld_commands, last_withheld_reason).
        """
        if not self._encodable:
            raise StateLayoutError('this layout was read from names that are not in the order the node encodes '
                                   '(NODE_FIELDS, x, theta_hat, the StepOutput fields): decode only')
        nan = math.nan
        clk = new_state.clock
        vals = [t, state.clock.tau, nan if clk.t_r is None else clk.t_r,
                nan if new_state.t_v is None else new_state.t_v, float(not any(np.asarray(out.deps_r).tolist())),
                float(counters[0]), input_age, *(float(c) for c in counters[1:])]
        vals += x.tolist()
        vals += state.theta_hat.tolist()
        for name, size in self._encoded:
            v = getattr(out, name)
            if size == 0:
                vals.append(float(v))
            elif v is None:
                vals += [nan] * size
            elif type(v) is np.ndarray and v.dtype == np.float64:    # the step's arrays (no copy to convert)
                vals += v.tolist()
            else:
                vals += np.asarray(v, dtype=np.float64).tolist()
        return vals

    def _size_or_0(self, name: str) -> int:
        where = self.index.get(name)
        return int(where.stop) - int(where.start) if isinstance(where, slice) else 0

    # -- decode ---------------------------------------------------------------------------------------------
    def __contains__(self, name: object) -> bool:
        return name in self.index

    def __len__(self) -> int:
        return len(self.names)

    def _where(self, name: str) -> int | slice:
        where = self.index.get(name)
        if where is None:
            raise StateLayoutError(f'controller_state has no field {name!r} (it has {len(self.names)} fields'
                                   + (f' from {self.names[0]!r}' if self.names else '') + ')')
        return where

    def position(self, name: str) -> int:
        """The index of a scalar field or of one element (``'x[0]'``)."""
        where = self._where(name)
        if isinstance(where, slice):
            raise StateLayoutError(f'controller_state field {name!r} is a vector ({self.size(name)} values)')
        return where

    def slice(self, name: str) -> slice:
        """The slice of a vector field (``'x'`` -> the positions of ``x[0]``, ``x[1]``, ...)."""
        where = self._where(name)
        if not isinstance(where, slice):
            raise StateLayoutError(f'controller_state field {name!r} is a scalar, not {name}[..] entries')
        return where

    def size(self, name: str) -> int:
        """The number of values of a vector field (0 for a scalar)."""
        where = self._where(name)
        return 0 if not isinstance(where, slice) else int(where.stop) - int(where.start)

    def get(self, vec: Sequence[float] | Array, name: str) -> Any:
        """Field ``name`` of one vector: a float for a scalar or an element, a float64 array for a vector."""
        where = self._where(name)
        if isinstance(where, slice):
            return np.asarray(vec[where], dtype=np.float64)
        return float(vec[where])

    def series(self, vecs: Sequence[Sequence[float] | Array], name: str) -> Array:
        """Field ``name`` of many vectors: shape (K,) for a scalar, (K, size) for a vector."""
        where = self._where(name)
        if not vecs:
            return np.zeros((0,) if not isinstance(where, slice) else (0, self.size(name)))
        return np.asarray(np.asarray(vecs, dtype=np.float64)[:, where], dtype=np.float64)

    def decode(self, vec: Sequence[float] | Array) -> dict[str, Any]:
        """Every field of one vector by name (vectors as arrays, not their elements)."""
        out: dict[str, Any] = {}
        for name, where in self.index.items():
            if isinstance(where, slice) or not (name.endswith(']') and '[' in name):
                out[name] = self.get(vec, name)
        return out

    def step_output(self, vec: Sequence[float] | Array) -> StepOutput:
        """A StepOutput from one vector: booleans from 0/1, the phase from its number (module docstring)."""
        a = np.asarray(vec, dtype=np.float64)
        kw: dict[str, Any] = dict(self._absent)
        for name, kind, where in self._carried:
            if kind == _KIND_VECTOR:
                kw[name] = np.array(a[where])
            elif kind == _KIND_FLOAT:
                kw[name] = float(a[where])
            elif kind == _KIND_BOOL:
                kw[name] = bool(a[where] > 0.5)
            else:
                kw[name] = Phase(int(a[where]))
        return StepOutput(**kw)
