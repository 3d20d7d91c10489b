"""The committed reference recordings (bags/*-reference) are reproduced by the current code.

They were made by ``experiment --scenario line|ellipse --mode lockstep --duration 5 --bag bags/<s>-reference``
(see README, "Reference bags"). A change of behaviour of the controller core, the plant, the camera or the
message conversions shows up here as a failing test instead of a silent drift:

- the controller core re-run on each bag's recorded joint states and image points commands exactly what was
  recorded (``rerun``: largest difference 0.0 N m);
- the offline loop with the parameters recorded in the bag reproduces the bag's time series and metrics.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO
from rosbags.highlevel import AnyReader

from dual_space_controller.bag.reader import BagReader
from dual_space_controller.core.config import CONTROLLER_PARAMS
from dual_space_controller.tools.bag_tools import bag_to_run, read_run_info
from dual_space_controller.tools.metrics import compute_metrics
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.rerun import rerun_bag
from dual_space_controller.tools.scenario import EXPERIMENT_PARAMS, Scenario
from sim_plant.params import CAMERA_PARAMS, PLANT_PARAMS

BAGS = ['line-reference', 'ellipse-reference']
# The bag stores float64 payloads and the same code computes both sides: identical on this machine. Across
# machines numpy/pinocchio builds may order floating-point sums differently; 1e-9 (relative to the signals'
# O(1) size) absorbs that and still catches any change of behaviour (which moves results by >> 1e-6).
TOL = 1e-9


@pytest.fixture(scope='module', params=BAGS)
def bag(request):
    path = REPO / 'bags' / request.param
    assert (path / 'metadata.yaml').is_file(), f'missing reference bag {path}'
    return path


def test_reference_bag_is_readable_by_rosbags(bag):
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts['/joint_states'] == 5002 and counts['/effort_controller/commands'] >= 5001
        assert {'/psd_camera/image_points', '/controller/controller_state', '/clock'} <= set(counts)


def test_core_rerun_reproduces_the_recorded_commands(bag, tmp_path):
    result = rerun_bag(bag, out=tmp_path / 'rerun')
    assert result['reproduced'] and result['max_abs_diff'] == 0.0, result


def test_offline_loop_reproduces_the_recording(bag):
    table, meta = bag_to_run(bag)
    with BagReader(bag) as reader:
        info = read_run_info(reader)
    stored = info.meta or {}
    scn = Scenario(name=str(stored.get('scenario', bag.name)), files=(),
                   plant=PLANT_PARAMS.validate(stored['plant_params']),
                   camera=CAMERA_PARAMS.validate(stored['camera_params']),
                   controller=CONTROLLER_PARAMS.validate(info.controller_params),
                   experiment=EXPERIMENT_PARAMS.validate({'duration': 5.0}))
    off = run_offline(scn)
    n = min(table['t'].size, off.table['t'].size)
    assert n == 5001
    for col in ('q1', 'q2', 'dq1', 'dq2', 'x_h', 'x_v', 'x_dh', 'x_dv', 'tau1', 'tau2', 'V', 'theta_hat1'):
        np.testing.assert_allclose(table[col][:n], off.table[col][:n], rtol=TOL, atol=TOL, err_msg=col)
    recorded, now = compute_metrics(table, meta), off.metrics
    for key in ('t_v', 't_r'):
        assert recorded[key] == pytest.approx(now[key], abs=1e-12)
    for key in ('image_error_rms_last_2s', 'tau_jump_max', 'V_final'):
        assert recorded[key] == pytest.approx(now[key], rel=1e-6, abs=TOL), key
