"""Baselines in their favourable cases, the comparison table on a small grid, and a tuning sweep (on the embedded
local Dask cluster; the external cluster and the TPE search are in test_study_dask.py)."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from dual_space_controller.core.config import build_config
from dual_space_controller.core.errors import DscError
from dual_space_controller.core.params import read_param_file
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.scenario import load_scenario
from dual_space_controller.tools.study.cluster import Progress
from dual_space_controller.tools.study.compare import compare_main, inside_start
from dual_space_controller.tools.study.space import parse_dim, parse_set, parse_values, sweep_points
from dual_space_controller.tools.study.sweep import sweep_main

RMS_TARGET = 1e-4   # V, as in test_experiments


def test_cartesian_baseline_converges_with_exact_calibration():
    """Cartesian-space Slotine-Li tracking is good when camera and kinematics are known exactly."""
    scn = load_scenario('line', overrides={'controller': {'controller_type': 'cartesian_only',
                                                          'torque_limit': [20.0, 10.0]}})
    res = run_offline(scn, 8.0)
    assert res.metrics['image_error_rms_last_2s'] < RMS_TARGET
    assert res.metrics['t_r'] is None     # it has no Cartesian region


def test_cartesian_baseline_keeps_an_error_that_grows_with_the_calibration_error():
    errs = []
    for deg in (0.0, 5.0, 10.0):
        phi = float(np.radians(20.0 + deg))
        scn = load_scenario('line', overrides={'controller': {'controller_type': 'cartesian_only',
                                                              'camera.phi': [phi], 'torque_limit': [20.0, 10.0]}})
        errs.append(run_offline(scn, 6.0).metrics['image_error_final'])
    assert errs[0] < 1e-5 < errs[1] < errs[2]


def test_dual_space_is_robust_to_the_same_calibration_error():
    phi = float(np.radians(30.0))
    scn = load_scenario('line', overrides={'controller': {'camera.phi': [phi]}})
    m = run_offline(scn, 12.0).metrics
    assert m['entered_image_region'] and m['image_error_final'] < 1e-4


def test_inside_start_is_in_view_and_outside_the_cartesian_region():
    scn = load_scenario('line')
    q0 = inside_start(scn.plant)
    res = run_offline(load_scenario('line', overrides={'scara_plant': {'initial_position': q0}}), 0.01)
    assert res.table['visible'][0] == 1.0 and res.table['in_cartesian'][0] == 0.0


def test_comparison_table_is_regenerated_on_a_small_grid(tmp_path):
    out = tmp_path / 'cmp'
    assert compare_main(['--grid', 'small', '--duration', '6', '--out', str(out), '--processes', '2']) == 0
    with open(out / 'compare.csv') as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 2 * 3          # errors x starts x controllers
    by = {(r['error_kind'], r['start'], r['controller']): r for r in rows}
    # the expected shape of the paper's claim, on this grid
    assert by[('none', 'outside', 'dual_space')]['reached'] == 'True'
    assert by[('none', 'outside', 'image_only')]['reached'] == 'False'      # cannot start outside the view
    assert by[('rotation_deg', 'outside', 'dual_space')]['reached'] == 'True'
    assert by[('rotation_deg', 'outside', 'cartesian_only')]['reached'] == 'False'
    assert float(by[('rotation_deg', 'inside', 'cartesian_only')]['image_error_final']) > \
        10 * float(by[('rotation_deg', 'inside', 'dual_space')]['image_error_final'])
    assert (out / 'compare.png').stat().st_size > 10_000
    assert '| rotation_deg | 10 |' in (out / 'compare.md').read_text()


def test_parse_values():
    assert parse_values('1,2.5,x') == [1.0, 2.5, 'x']
    assert parse_values('0:1:3') == [0.0, 0.5, 1.0]
    assert len(sweep_points({'a': [1, 2, 3], 'b': [4, 5, 6]}, None, 0)) == 9
    r1 = sweep_points({'a': [1, 2, 3]}, 5, 7)
    assert r1 == sweep_points({'a': [1, 2, 3]}, 5, 7) and len(r1) == 5


def test_sweep_3x3_grid_writes_a_loadable_best_parameter_file(tmp_path):
    out = tmp_path / 'sweep'
    rc = sweep_main(['--set', 'gains.k_p=30,50,80', '--set', 'gains.alpha_x=0.1:0.3:3', '--duration', '5',
                     '--constraint', 'tau_peak_max<10', '--out', str(out), '--processes', '2'])
    assert rc == 0
    with open(out / 'sweep.csv') as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 9 and rows[0]['rank'] == '1' and rows[0]['feasible'] == 'True'
    metric = [float(r['image_error_rms_last_2s']) for r in rows if r['feasible'] == 'True']
    assert metric == sorted(metric)
    best = read_param_file(out / 'best.yaml')['controller']
    assert set(best) == {'gains.k_p', 'gains.alpha_x'}
    assert best['gains.k_p'] == float(rows[0]['p:gains.k_p'])
    cfg = build_config(load_scenario('line', [out / 'best.yaml']).controller)
    assert cfg.gains.k_p == best['gains.k_p'] and cfg.gains.alpha_x == pytest.approx(best['gains.alpha_x'])
    json.dumps(best)


def test_sweep_with_unknown_parameter_fails_cleanly(tmp_path, capsys):
    assert sweep_main(['--set', 'gains.nope=1,2', '--out', str(tmp_path / 's')]) == 1
    assert 'gains.nope' in capsys.readouterr().err


def test_parse_intervals_and_random_points_in_them():
    d = parse_dim('gains.k_p', '10:150')
    assert d.continuous and (d.lo, d.hi, d.log) == (10.0, 150.0, False)
    assert parse_dim('gains.k_p', '1:1000:log').log
    assert parse_dim('gains.k_p', '0:1:3').step == pytest.approx(0.5)
    space = parse_set(['gains.k_p=10:150', 'gains.alpha_x=0.1,0.2'])
    pts = sweep_points(space, 20, 1)
    assert all(10 <= p['gains.k_p'] <= 150 and p['gains.alpha_x'] in (0.1, 0.2) for p in pts)
    assert len({p['gains.k_p'] for p in pts}) == 20
    with pytest.raises(DscError, match=r'gains\.k_p'):
        sweep_points(space, None, 0)          # the grid needs n


@pytest.mark.parametrize('spec, says', [
    ('gains.k_p=-1,50', "'gains.k_p'"),            # breaks the parameter's rule
    ('gains.k_p=a:b', 'gains.k_p'),
    ('gains.k_p=0:1:log', 'gains.k_p'),
    ('gains.k_p=10:150', 'gains.k_p'),               # an interval on the grid
    ('gains.nope=1,2', 'gains.nope'),
    ('gains.k_p', 'NAME=VALUES'),
])
def test_a_bad_set_names_the_parameter_before_any_run(spec, says, tmp_path, capsys):
    assert sweep_main(['--set', spec, '--out', str(tmp_path / 's')]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err, err
    assert not (tmp_path / 's' / 'sweep.csv').exists()


def test_progress_is_one_rewritten_line_on_a_terminal_and_line_per_run_elsewhere():
    def describe(row):
        return f"run {row['run']}"

    tty = io.StringIO()
    p = Progress(describe, tty, tty=True)
    p.start(3)
    p.tick(2, 2)
    p.finished({'run': 0})
    p.event('worker tcp://127.0.0.1:1 left with run 1 in flight: the scheduler runs it again')
    p.finished({'run': 1})
    p.finished({'run': 2})
    p.close()
    p.event('3 runs on 2 workers')        # after the batch: a plain line, no status line again
    text = tty.getvalue().removesuffix('3 runs on 2 workers\n')
    assert text.count('\n') == 2            # the event's line and the final newline
    assert '\r[3/3] 100% | 2 in flight on 2 workers' in text and text.endswith('last: run 2\x1b[K\n')
    plain = io.StringIO()
    p = Progress(describe, plain, tty=False)
    p.start(2)
    p.tick(1, 1)
    p.finished({'run': 0})
    p.event('worker joined')
    p.finished({'run': 1})
    p.close()
    assert plain.getvalue().splitlines() == ['[1/2] run 0', 'worker joined', '[2/2] run 1']
