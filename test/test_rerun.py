"""``rerun``: the controller core on a recorded bag reproduces the recorded commands; a re-tuned set does not.

Two recordings for the module, made like ``experiment`` makes them (plant, camera, controller processes with
the scenario's parameter files, a recorder process, :func:`~dual_space_controller.tools.bag_tools.write_run_meta`):
a 3 s lockstep run of the ellipse scenario (past t_r ~ 2.3 s: all three phases, and the trajectory clock
starts with x_d_dot != 0) and a 3 s realtime run of the line scenario (the controller takes the latest image
and skips joint states when it falls behind, so the pairing must come from controller_state).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, next_domain_id, ros_env

from dual_space_controller.bag import BagReader, BagWriter
from dual_space_controller.bag.qos import load_qos
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.tools import bag_tools, rerun
from dual_space_controller.tools.experiment import recorder_spec, run_experiment
from dual_space_controller.tools.scenario import Scenario, load_scenario

pytestmark = pytest.mark.ros

DURATION = 3.0
STEPS = round(DURATION / 0.001) + 2      #: lockstep: states 0..K+1, one command each
#: A recorded run is reproduced bit for bit: the same float64 inputs through the same deterministic core.
EXACT = 0.0
#: Re-tuned K_v: in an open-loop re-run the inputs, hence s, θ_hat and every other term of (24) are those
#: of the recording, so the torque changes by exactly -(K_v' - K_v) s; only the rounding of (24)'s sum
#: (terms up to ~5 N m, 2^-52 relative) differs (N m).
TORQUE_TOL = 1e-12
K_V_RECORDED = np.array([8.0, 3.0])
K_V_RETUNED = np.array([4.0, 1.5])


@dataclass
class Bag:
    """A recorded run."""

    scn: Scenario
    path: Path
    mode: str


def _record(tmp: Path, scenario: str, mode: str) -> Bag:
    scn = load_scenario(scenario)
    with pytest.MonkeyPatch.context() as mp:      # a domain of its own (module scope: no ros_domain fixture)
        domain = next_domain_id()
        mp.setenv('ROS_DOMAIN_ID', str(domain))
        mp.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        # run_experiment stops every child (SIGINT, SIGTERM, SIGKILL) in its finally, also on failure
        res = run_experiment(scn, mode, DURATION, tmp, extra=[recorder_spec(tmp / 'bag')], priority=0)
    assert res.status == 0, res.errors
    assert res.meta is not None
    with BagReader(tmp / 'bag') as reader:    # one publisher per topic: nothing else ran on this domain
        crowded = {t: k for t, k in bag_tools.publishers_per_topic(reader, bag_tools.PACKAGE_TOPICS).items() if k > 1}
    assert not crowded, f'publishers per topic {crowded}: another process used ROS_DOMAIN_ID {domain}'
    bag_tools.write_run_meta(tmp / 'bag', res.meta, scn.controller, mode=mode, plant_params=scn.plant,
                             camera_params=scn.camera)
    return Bag(scn, tmp / 'bag', mode)


@pytest.fixture(scope='module')
def lockstep_bag(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bag]:
    yield _record(tmp_path_factory.mktemp('rerun_lockstep'), 'ellipse', 'lockstep')


@pytest.fixture(scope='module')
def realtime_bag(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bag]:
    yield _record(tmp_path_factory.mktemp('rerun_realtime'), 'line', 'realtime')


def _cli(args: list[str], domain: int) -> subprocess.CompletedProcess[str]:
    env = ros_env(domain)
    env['PYTHONPATH'] = str(REPO)
    return subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.rerun', *args], env=env,
                          capture_output=True, text=True, timeout=120)


def _commands(bag: Path) -> np.ndarray:
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    with BagReader(bag) as reader:
        return np.array([deserialize_message(m.data, Float64MultiArray).data
                         for m in reader.messages({ros_topics.TOPIC_COMMANDS})])


def _copy_topics(src: Path, dst: Path, topics: set[str], *, custom: bool) -> None:
    """A new bag with some of ``src``'s topics (definitions, QoS, times kept); custom_data only if ``custom``."""
    with BagReader(src) as reader, BagWriter(dst, custom_data=reader.custom_data if custom else None) as w:
        for name, info in reader.topics().items():
            if name in topics:
                w.add_topic(name, info.type_name, qos=load_qos(info.offered_qos_profiles) or None,
                            type_hash=info.type_hash, message_definition=reader.schema(info.type_name))
        for m in reader.messages(topics):
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)


def test_rerun_reproduces_a_lockstep_recording_exactly(lockstep_bag: Bag, ros_domain: int,
                                                       no_leftover_processes: None) -> None:
    proc = _cli([str(lockstep_bag.path)], ros_domain)
    assert proc.returncode == 0, proc.stderr
    print(proc.stdout)
    res = json.loads((lockstep_bag.path / 'rerun' / 'rerun.json').read_text())
    assert res['mode'] == 'lockstep' and res['pairing_exact'] and res['parameters'] == 'recorded'
    assert res['steps'] == res['recorded_commands'] == res['compared'] == STEPS
    assert res['max_abs_diff'] == EXACT and res['max_abs_diff_per_joint'] == [EXACT, EXACT]
    assert res['reproduced'] and res['commanded_only_in_rerun'] == res['commanded_only_in_recording'] == 0
    assert res['rejected_inputs'] == {} and res['withheld_in_rerun'] == {}
    assert 'largest |tau_rerun - tau_recorded| = 0.0 N m' in proc.stdout
    assert res['notes'] == [] and res['recovery'] == []
    assert set(res['files']) == {'result', 'summary'}     # no CSV and no plot when equal


def test_rerun_with_retuned_K_v_gives_the_other_controllers_commands(lockstep_bag: Bag, tmp_path: Path,
                                                                    ros_domain: int,
                                                                    no_leftover_processes: None) -> None:
    retuned = tmp_path / 'kv.yaml'
    retuned.write_text('controller:\n  ros__parameters:\n    gains:\n      K_v: [4.0, 1.5]\n')
    out = tmp_path / 'out'
    assert list(lockstep_bag.scn.controller['gains.K_v']) == K_V_RECORDED.tolist()
    assert rerun.main([str(lockstep_bag.path), '--params-file', str(retuned), '--out', str(out)]) == 0
    res = json.loads((out / 'rerun.json').read_text())
    assert res['changed_parameters'] == {'gains.K_v': {'recorded': K_V_RECORDED.tolist(),
                                                       'rerun': K_V_RETUNED.tolist()}}
    assert res['max_abs_diff'] > 0.1, res            # a different controller: different commands
    data = np.loadtxt(out / 'commands.csv', delimiter=',', skiprows=1)
    assert data.shape == (STEPS, 6)
    recorded, retuned_tau = data[:, 2:4], data[:, 4:6]
    assert np.array_equal(recorded, _commands(lockstep_bag.path))
    # the difference is -(K_v' - K_v) s with the recorded sliding vector s of every step
    with BagReader(lockstep_bag.path) as reader:
        rec = bag_tools.recording_from_bag(reader, lockstep_bag.scn.controller['joint_names'],
                                           topics=(ros_topics.TOPIC_CONTROLLER_STATE,))
    assert rec.state_names is not None
    i = rec.state_names.index('s[0]')
    s = np.array([vec[i:i + 2] for _, vec in rec.states])
    expected = -(K_V_RETUNED - K_V_RECORDED) * s
    assert np.max(np.abs((retuned_tau - recorded) - expected)) <= TORQUE_TOL
    assert float(np.max(np.abs(expected))) == pytest.approx(res['max_abs_diff'], abs=TORQUE_TOL)
    assert (out / 'torque_rerun.png').stat().st_size > 10_000
    # a bad re-tuned value is refused, naming the parameter
    bad = tmp_path / 'bad.yaml'
    bad.write_text('controller:\n  ros__parameters:\n    gains:\n      K_v: [4.0, -1.5]\n')
    proc = _cli([str(lockstep_bag.path), '--params-file', str(bad), '--out', str(tmp_path / 'bad')], ros_domain)
    assert proc.returncode == 1 and "parameter 'gains.K_v'" in proc.stderr, proc.stderr


def test_rerun_reproduces_a_realtime_recording_exactly(realtime_bag: Bag, tmp_path: Path, ros_domain: int,
                                                       no_leftover_processes: None) -> None:
    out = tmp_path / 'rt'
    assert rerun.main([str(realtime_bag.path), '--out', str(out)]) == 0
    res = json.loads((out / 'rerun.json').read_text())
    with BagReader(realtime_bag.path) as reader:
        counts = {t: i.message_count for t, i in reader.topics().items()}
    print(f"realtime bag: {counts}; re-run: {res['steps']} steps, largest difference {res['max_abs_diff']!r}")
    assert res['mode'] == 'realtime' and res['pairing_exact'], res['notes']
    # one step per controller_state (the node's realtime steps; under load it skips joint states)
    assert res['steps'] == res['recorded_commands'] == counts[ros_topics.TOPIC_CONTROLLER_STATE] > 100
    assert res['steps'] <= counts[ros_topics.TOPIC_JOINT_STATES]
    assert res['max_abs_diff'] == EXACT and res['reproduced'], res
    # the pairing matters: the lockstep rule (k-th joint state with k-th image) does not reproduce this run
    assert rerun.main([str(realtime_bag.path), '--mode', 'lockstep', '--out', str(tmp_path / 'as_lockstep')]) == 0
    wrong = json.loads((tmp_path / 'as_lockstep' / 'rerun.json').read_text())
    assert wrong['max_abs_diff'] > 0.0


def test_rerun_errors_and_a_bag_without_recorded_parameters(lockstep_bag: Bag, tmp_path: Path, ros_domain: int,
                                                            no_leftover_processes: None) -> None:
    no_images = tmp_path / 'no_images'
    _copy_topics(lockstep_bag.path, no_images, {ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_COMMANDS}, custom=True)
    proc = _cli([str(no_images)], ros_domain)
    assert proc.returncode == 1
    assert 'no messages on /psd_camera/image_points' in proc.stderr and '/joint_states (3002)' in proc.stderr, \
        proc.stderr
    # no custom_data: the parameters must be given ...
    bare = tmp_path / 'bare'
    _copy_topics(lockstep_bag.path, bare,
                 {ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_IMAGE_POINTS, ros_topics.TOPIC_COMMANDS},
                 custom=False)
    proc = _cli([str(bare)], ros_domain)
    assert proc.returncode == 1 and '--params-file' in proc.stderr, proc.stderr
    assert rerun.main([str(bare), '--params-file', str(tmp_path / 'missing.yaml')]) == 1
    # ... and the scenario's own files reproduce the run (no controller_state or /clock to infer the mode from)
    files = [str(f) for f in lockstep_bag.scn.files]
    args = [str(bare), *[a for f in files for a in ('--params-file', f)], '--mode', 'lockstep',
            '--out', str(tmp_path / 'bare_out')]
    assert rerun.main(args) == 0
    res = json.loads((tmp_path / 'bare_out' / 'rerun.json').read_text())
    assert res['parameters'].startswith('defaults + ') and res['max_abs_diff'] == EXACT
    assert res['steps'] == STEPS


def test_a_step_the_node_would_withhold_gets_no_command_and_does_not_advance(lockstep_bag: Bag,
                                                                             ros_domain: int,
                                                                             no_leftover_processes: None) -> None:
    params = dict(lockstep_bag.scn.controller)
    with BagReader(lockstep_bag.path) as reader:
        inputs = rerun.load_inputs(reader, params)
    steps = inputs.steps[:60]
    bad = 30
    broken = [*steps[:bad], dataclasses.replace(steps[bad], q=np.full(2, np.nan)), *steps[bad + 1:]]
    taus, withheld = rerun.run_core(broken, params)
    assert withheld[bad] in ('step_error', 'non_finite_output')
    assert [w for k, w in enumerate(withheld) if k != bad] == [None] * (len(steps) - 1)
    assert np.isnan(taus[bad]).all()
    # the state did not advance: the steps after it are those of a run without the bad step
    skipped, _ = rerun.run_core([*steps[:bad], *steps[bad + 1:]], params)
    assert np.array_equal(np.delete(taus, bad, axis=0), skipped)
    # compared by stamp with the recorded commands: the bad step is commanded only in the recording, and
    # the steps before it are reproduced exactly
    cut = dataclasses.replace(inputs, steps=broken, commands=inputs.commands[:60],
                              command_stamps=None if inputs.command_stamps is None else inputs.command_stamps[:60])
    cmp = rerun.compare(cut, taus, withheld)
    assert cmp.summary['commanded_only_in_recording'] == 1 and cmp.summary['commanded_only_in_rerun'] == 0
    assert cmp.summary['withheld_in_rerun'] == {withheld[bad]: 1}
    assert np.array_equal(cmp.recorded[:bad], taus[:bad])
