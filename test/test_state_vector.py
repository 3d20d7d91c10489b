"""The codec of ``/controller/controller_state`` (dual_space_controller.core.state_vector).

- the layout and the values the node publishes are those of the reference recordings, bit for bit (the core
  re-run on a reference bag's inputs, encoded with the codec, gives the recorded vectors);
- decode is the inverse of encode: every StepOutput field the vector carries comes back exactly, for the SCARA
  (2 joints, 3 parameters), the redundant 3R arm (3 joints, 7 parameters) and two feature points;
- readers get clear errors for fields a vector lacks and for names that are not a layout.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import REPO, two_point_world

from dual_space_controller.bag.reader import BagReader
from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController, Phase, StepOutput
from dual_space_controller.core.state_vector import NODE_FIELDS, StateLayout, StateLayoutError
from dual_space_controller.tools.bag_tools import read_run_info, recording_from_bag
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.rerun_inputs import load_inputs
from dual_space_controller.tools.scenario import load_scenario


def _same(a: object, b: object) -> bool:
    """Bitwise equal, NaN equal to NaN, same shape."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return x.shape == y.shape and bool(np.all((x == y) | (np.isnan(x) & np.isnan(y))))


@pytest.mark.parametrize('name', ['line-reference', 'ellipse-reference'])
def test_encoding_reproduces_the_recorded_state_vectors(name: str) -> None:
    bag = REPO / 'bags' / name
    with BagReader(bag) as reader:
        params = read_run_info(reader).controller_params
        assert params is not None
        inputs = load_inputs(reader, params)
        rec = recording_from_bag(reader, params['joint_names'], topics=('/controller/controller_state',))
    assert rec.state_names is not None and len(rec.states) == len(inputs.steps)
    recorded = {stamp: vec for stamp, vec in rec.states}
    ctrl = DualSpaceController(build_config(params))
    state = ctrl.initial_state()
    layout = None
    counters = (0, 0, 0, 0, 0)          # a lockstep run on a clean graph: nothing rejected or withheld
    for k, s in enumerate(inputs.steps):
        _tau, new_state, out = ctrl.step(state, s.t, s.q, s.q_dot, s.x, s.x_stamp)
        if layout is None:
            layout = StateLayout.from_step(s.x, state.theta_hat, out)
            assert layout.names == tuple(rec.state_names), 'the published layout changed'
        vec = layout.encode(s.t, s.x, state, new_state, out, counters, 0.0)
        assert _same(vec, recorded[s.stamp_ns]), (k, [n for n, a, b in zip(layout.names, vec, recorded[s.stamp_ns],
                                                                        strict=True) if not _same(a, b)])
        state = new_state


def _outputs(scenario: str, duration: float, overrides: dict | None = None) -> tuple[list[StepOutput], np.ndarray]:
    """Every StepOutput of a short offline run (reaching, and for the line also seeing and tracking)."""
    outs: list[StepOutput] = []
    scn = load_scenario(scenario, overrides=overrides or {})
    run_offline(scn, duration, on_step=lambda _k, out: outs.append(out))
    return outs, np.asarray(scn.plant['initial_position'], dtype=np.float64)


@pytest.mark.parametrize(('scenario', 'duration', 'overrides', 'n', 'm', 'n_theta'), [
    ('line', 2.5, None, 2, 1, 3),            # all three phases (t_v 1.99 s, t_r 2.21 s)
    ('planar3', 0.3, None, 3, 1, 7),
    ('line', 0.3, two_point_world(), 2, 2, 3),
])
def test_decode_inverts_encode(scenario: str, duration: float, overrides: dict | None, n: int, m: int,
                               n_theta: int) -> None:
    outs, _q0 = _outputs(scenario, duration, overrides)
    theta = np.linspace(0.1, 0.7, n_theta)
    x = np.full(2 * m, math.nan)
    layout = StateLayout.from_step(x, theta, outs[0])
    assert layout.size('tau') == n and layout.size('x') == 2 * m and layout.size('theta_hat') == n_theta
    assert layout.size('x_used') == 2 * m and layout.names[:len(NODE_FIELDS)] == NODE_FIELDS
    assert 'Y_d' not in layout and 'Y_d[0]' not in layout       # 2-D: not published
    reader = StateLayout(layout.names)                             # what a subscriber rebuilds from the names
    state = DualSpaceController(build_config(load_scenario(scenario, overrides=overrides or {}).controller)
                                ).initial_state()
    phases = set()
    for out in outs:
        vec = np.array(layout.encode(1.5, x, state, state, out, (1, 2, 3, 4, 1), 0.25))
        back = reader.step_output(vec)
        for f in dataclasses.fields(StepOutput):
            if f.name == 'Y_d':
                assert back.Y_d.shape == (0, 0)
                continue
            want = getattr(out, f.name)
            if want is None:        # an optional array that is None goes out as NaN
                assert np.isnan(getattr(back, f.name)).all()
                continue
            assert type(getattr(back, f.name)) is type(want), f.name
            assert _same(getattr(back, f.name), want), f.name
        phases.add(back.phase)
        assert reader.get(vec, 't') == 1.5 and reader.get(vec, 'input_age') == 0.25
        assert reader.get(vec, 'stale_joint_states') == 3 and reader.get(vec, 'last_withheld_reason') == 1
        assert _same(reader.get(vec, 'theta_hat'), state.theta_hat)
        assert reader.get(vec, 'tau[1]') == out.tau[1]
        assert reader.get(vec, 'in_cartesian_region') == float(not out.deps_r.any())
    if scenario == 'line' and overrides is None:
        assert phases == {Phase.REACHING, Phase.TRANSITION, Phase.TRACKING}
    decoded = reader.decode(vec)
    assert set(decoded) == {*NODE_FIELDS, 'x', 'theta_hat', *(f.name for f in dataclasses.fields(StepOutput)
                                                                 if f.name != 'Y_d')}
    series = reader.series([vec, vec], 'x_d')
    assert series.shape == (2, 2 * m) and _same(series[1], outs[-1].x_d)


def test_readers_get_clear_errors() -> None:
    outs, _ = _outputs('line', 0.01)
    x = np.full(2, math.nan)
    layout = StateLayout.from_step(x, np.zeros(3), outs[0])
    with pytest.raises(StateLayoutError, match="no field 'spin'"):
        layout.get(np.zeros(len(layout)), 'spin')
    with pytest.raises(StateLayoutError, match='is a vector'):
        layout.position('tau')
    with pytest.raises(StateLayoutError, match='is a scalar'):
        layout.slice('phase')
    for names in (['t', 'x[1]', 'x[0]'], ['t', 'x[0]', 'phase', 'x[1]'], ['x', 'x[0]']):
        with pytest.raises(StateLayoutError, match=r'x\[0\], x\[1\]'):
            StateLayout(names)
    # an older vector (fewer fields, another order) still decodes by its own names, but cannot be encoded
    old = StateLayout(['phase', 't', 'tau[0]', 'tau[1]', 'visible'])
    out = old.step_output(np.array([2.0, 0.5, 1.0, -1.0, 1.0]))
    assert out.phase is Phase.TRACKING and out.visible is True and out.tau.tolist() == [1.0, -1.0]
    assert out.damping == 0.0 and out.x_used is None and out.s.shape == (0,)    # defaults / empty
    state = DualSpaceController(build_config({})).initial_state()
    with pytest.raises(StateLayoutError, match='decode only'):
        old.encode(0.0, x, state, state, outs[0], (0, 0, 0, 0, 0), 0.0)
