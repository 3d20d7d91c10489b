"""A recorded lockstep run: the bag read back by rosbags and mcap-ros2-support, the run and report from the bag,
and the bag replayed with /clock into a controller node in sim time.

One 3 s lockstep run of the line scenario (past t_r ~ 2.2 s, so all three phases occur) is recorded once for
the module: plant, camera and controller run as processes with the scenario's parameter files
(:func:`~dual_space_controller.tools.experiment.run_experiment`), a ``recorder`` process records every package topic
(:func:`~dual_space_controller.tools.experiment.recorder_spec`), and the experiment's in-process collector keeps what
the nodes published, which is the reference for counts and payloads. The same run is recorded three ways (the
module's tests see each): the recorder in the controller's process (the default), as a process of its own, and
riding along with the three nodes in the test's process (``in_process=True``). Launch-free; every ROS process on
loopback with a domain of its own.
"""

from __future__ import annotations

import json
import math
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
import yaml
from conftest import REPO, next_domain_id, ros_env, wait_until
from mcap_ros2.reader import read_ros2_messages
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader as Rosbag2Reader
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from dual_space_controller.bag import BagFormatError, BagReader, BagWriter
from dual_space_controller.bag.qos import load_qos
from dual_space_controller.bag.replay_node import Replayer
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.ros import messages as ros_messages
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.tools import bag_tools
from dual_space_controller.tools import report as report_mod
from dual_space_controller.tools.experiment import ExperimentResult, recorder_spec, run_experiment
from dual_space_controller.tools.metrics import compute_metrics
from dual_space_controller.tools.offline import RunResult, run_offline
from dual_space_controller.tools.run_table import build_table
from dual_space_controller.tools.scenario import Scenario, load_scenario

pytestmark = pytest.mark.ros

DURATION = 3.0   #: s of simulated time
DT = 0.001
#: The plant answers steps k = 0..K, K = round(T / dt), and publishes the state K + 1 as well; the camera one
#: image per marker message; the controller one command (and one controller_state) per joint state.
STEPS = round(DURATION / DT) + 2
#: The lockstep graph carries float64 end to end and repeats the offline loop's arithmetic: exactly equal.
EXACT = 0.0
#: Sim-time check of the replay (s): lag = the listener's sim time when controller_state k arrives minus the
#: recorded (log) time of joint state k. The listener's clock is the last /clock it received; the replay
#: sends /clock at CLOCK_HZ interleaved with the data by due time, so the clock is up to one clock period
#: behind js k's recorded time (two if that period's clock message arrives after the data, plus the
#: listener's own delay in handling it: LAG_MIN), and ahead of it by the controller's reaction time plus the
#: delivery. Idle machine: median about -1/(2 CLOCK_HZ), every lag within a few ms of the clock period; a loaded
#: 2-core host deschedules processes for tens of ms at times, and for over a second now and then (measured:
#: 1.26 s at a load average of 12). LAG_TYPICAL bounds the median, LAG_MIN and LAG_MAX every single message
#: (a wrong time base would be off by the recording's epoch, ~1.8e9 s). The median was -4 .. +1 ms in 14 runs of
#: this module on 2026-12-21 and 36 and 57 ms in two full-suite runs while the hypervisor stole CPU (the
#: controller behind the replay from its first messages on): LAG_TYPICAL leaves room for that, not for a
#: controller that falls behind the clock (its lag grows to seconds over the 3 s replay).
CLOCK_HZ = 100.0
LAG_MIN = -2 / CLOCK_HZ - 0.05
LAG_TYPICAL = 1 / CLOCK_HZ + 0.09
LAG_MAX = 3.0


@dataclass
class Recorded:
    """The module's recorded run."""

    scn: Scenario
    res: ExperimentResult
    bag: Path
    metadata_before: dict[str, Any]   #: metadata.yaml as the recorder wrote it (before write_run_meta)
    offline: RunResult


@pytest.fixture(scope='module', params=['inside', 'process', 'in_process'])
def recorded(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Recorded]:
    """The recorder in the controller's process (``controller_recorder``, the default layout), or its own, or
    riding along with the three nodes in this process (``experiment --in-process``)."""
    inside, in_process = request.param == 'inside', request.param == 'in_process'
    run_dir = tmp_path_factory.mktemp('bag_experiment')
    bag = run_dir / 'bag'
    scn = load_scenario('line')
    with pytest.MonkeyPatch.context() as mp:      # a domain of its own (module scope: no ros_domain fixture)
        domain = next_domain_id()
        mp.setenv('ROS_DOMAIN_ID', str(domain))
        mp.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        # run_experiment stops every child (SIGINT, SIGTERM, SIGKILL) in its finally, also on failure
        res = run_experiment(scn, 'lockstep', DURATION, run_dir, in_process=in_process,
                             extra=[recorder_spec(bag, composable=inside or in_process)])
    if in_process:        # no processes, no logs: the recorder's and the plant's statuses
        assert res.status == 0, res.errors
        assert res.children == {'scara_plant': 0, 'recorder': 0}, res.children
    else:
        log = run_dir / ('controller.log' if inside else 'recorder.log')
        assert res.status == 0, (res.errors, log.read_text())
        # the default lockstep layout: plant and camera in one process (the recorder gets the marker through DDS)
        assert res.children == ({'sim_hardware': 0, 'controller': 0} if inside else
                                {'recorder': 0, 'sim_hardware': 0, 'controller': 0}), res.children
        assert 'recorder' in log.read_text() and 'closed' in log.read_text()
    with BagReader(bag) as reader:    # one publisher per topic: nothing else ran on this domain
        crowded = {t: k for t, k in bag_tools.publishers_per_topic(reader, bag_tools.PACKAGE_TOPICS).items() if k != 1}
    assert not crowded, f'publishers per topic {crowded}: another process used ROS_DOMAIN_ID {domain}'
    before = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert res.meta is not None
    bag_tools.write_run_meta(bag, res.meta, scn.controller, mode='lockstep', plant_params=scn.plant,
                             camera_params=scn.camera)
    yield Recorded(scn, res, bag, before, run_offline(scn, DURATION))


def _mcap_file(bag: Path) -> Path:
    files = sorted(bag.glob('*.mcap'))
    assert len(files) == 1, files
    return files[0]


# ---------------------------------------------------------------------------------------------------------
# The bag as the recorder wrote it


def test_bag_has_every_topic_with_the_published_messages(recorded: Recorded, ros_domain: int,
                                                         no_leftover_processes: None) -> None:
    bag, rec, off = recorded.bag, recorded.res.recording, recorded.offline
    expected = dict.fromkeys(bag_tools.PACKAGE_TOPICS, STEPS)
    q_off, tau_off = np.column_stack([off.table['q1'], off.table['q2']]), \
        np.column_stack([off.table['tau1'], off.table['tau2']])
    assert q_off.shape[0] == STEPS - 1       # the offline loop: steps 0..K

    # rosbags (pure Python, independent of our reader): topics, counts, payloads
    got: dict[str, list[Any]] = {t: [] for t in expected}
    raw: dict[str, list[bytes]] = {t: [] for t in expected}
    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == expected
        for conn, _, data in reader.messages():
            got[conn.topic].append(reader.deserialize(data, conn.msgtype))
            raw[conn.topic].append(bytes(data))
    assert {t: len(v) for t, v in got.items()} == expected
    # the bytes the recorder stored are the bytes the experiment's collector received from the same publishers
    for topic, published in rec.raw.items():
        assert raw[topic] == [bytes(b) for b in published], topic
    js = got[ros_topics.TOPIC_JOINT_STATES]
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in js] == [k * 10**6 for k in range(STEPS)]
    q_bag = np.array([m.position for m in js])
    cmd_bag = np.array([m.data for m in got[ros_topics.TOPIC_COMMANDS]])
    assert np.max(np.abs(q_bag[:-1] - q_off)) <= EXACT           # joint states 0..K = the offline q_k
    assert np.max(np.abs(cmd_bag[:-1] - tau_off)) <= EXACT       # commands 0..K = the offline tau_k
    clocks = [c.clock.sec * 10**9 + c.clock.nanosec for c in got[ros_topics.TOPIC_CLOCK]]
    assert clocks == [k * 10**6 for k in range(STEPS)]
    xd_bag = np.array([[p.position.x, p.position.y] for m in got[ros_topics.TOPIC_DESIRED_POINTS] for p in m.poses])
    assert np.max(np.abs(xd_bag[:-1] - np.column_stack([off.table['x_dh'], off.table['x_dv']]))) <= EXACT

    # mcap + mcap-ros2-support on the .mcap file alone
    counts = dict.fromkeys(expected, 0)
    q_mcap: list[list[float]] = []
    cmd_mcap: list[list[float]] = []
    for m in read_ros2_messages(str(_mcap_file(bag))):
        counts[m.channel.topic] += 1
        assert m.channel.message_encoding == 'cdr' and m.schema.encoding == 'ros2msg'
        if m.channel.topic == ros_topics.TOPIC_JOINT_STATES:
            q_mcap.append(list(m.ros_msg.position))
        elif m.channel.topic == ros_topics.TOPIC_COMMANDS:
            cmd_mcap.append(list(m.ros_msg.data))
    assert counts == expected
    assert np.array_equal(np.array(q_mcap), q_bag) and np.array_equal(np.array(cmd_mcap), cmd_bag)

    # the recorder's own counters agree with what the nodes published
    with BagReader(bag) as reader:
        assert reader.complete
        for topic in expected:
            assert reader.custom_data[f'recorder.received.{topic}'] == str(STEPS), topic
            assert reader.custom_data[f'recorder.written.{topic}'] == str(STEPS), topic
    assert recorded.res.metrics is not None
    assert recorded.res.metrics['messages'] == {'joint_states': STEPS, 'image_points': STEPS,
                                                'controller_state': STEPS, 'commands': STEPS}


def test_run_meta_in_custom_data_keeps_the_bag_readable(recorded: Recorded, tmp_path: Path, ros_domain: int,
                                                        no_leftover_processes: None) -> None:
    bag = recorded.bag
    after = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    # only custom_data changed; the recorder's entries are kept, ours added
    assert {k: v for k, v in after.items() if k != 'custom_data'} == \
        {k: v for k, v in recorded.metadata_before.items() if k != 'custom_data'}
    added = set(after['custom_data']) - set(recorded.metadata_before['custom_data'])
    assert added == {bag_tools.META_KEY, bag_tools.PARAMS_KEY}
    assert all(after['custom_data'][k] == v for k, v in recorded.metadata_before['custom_data'].items())
    # rosbags: the custom data, and still every message (a QoS string that no longer matched the channel's
    # would make it return none, silently)
    with Rosbag2Reader(bag) as r:
        custom = r.storage.metadata.custom
        assert r.message_count == STEPS * len(bag_tools.PACKAGE_TOPICS)
        assert sum(1 for _ in r.messages()) == STEPS * len(bag_tools.PACKAGE_TOPICS)
    params = json.loads(custom[bag_tools.PARAMS_KEY])
    assert params == dict(recorded.scn.controller)          # the validated flat parameters, bit for bit
    meta = json.loads(custom[bag_tools.META_KEY])
    assert meta['mode'] == 'lockstep' and meta['plant_params'] == dict(recorded.scn.plant)
    assert meta['camera_params'] == dict(recorded.scn.camera)
    assert recorded.res.meta is not None
    assert {k: meta[k] for k in recorded.res.meta} == json.loads(json.dumps(recorded.res.meta))
    for info in after['topics_with_message_count']:      # the QoS rosbag2 and rosbags read back
        assert load_qos(yaml.safe_dump(info['topic_metadata']['offered_qos_profiles']))
    # errors: an unclosed bag (no metadata.yaml), a bad parameter (named)
    (tmp_path / 'open').mkdir()
    shutil.copy(_mcap_file(bag), tmp_path / 'open' / 'open_0.mcap')
    with pytest.raises(BagFormatError, match=r'no metadata\.yaml'):
        bag_tools.write_run_meta(tmp_path / 'open', {}, recorded.scn.controller)
    copy = tmp_path / 'copy'
    shutil.copytree(bag, copy)
    with pytest.raises(ConfigError, match=r"'gains\.k_p'"):
        bag_tools.write_run_meta(copy, {}, {**recorded.scn.controller, 'gains.k_p': -1.0})
    assert (copy / 'metadata.yaml').read_text() == (bag / 'metadata.yaml').read_text()   # left unchanged


def test_publishers_per_topic_from_the_sequence_numbers(tmp_path: Path, ros_domain: int,
                                                        no_leftover_processes: None) -> None:
    data = b'\x00\x01\x00\x00' + bytes(8)     # any payload: only the sequence numbers are read
    with BagWriter(tmp_path / 'two') as w:
        w.add_topic('/one', 'std_msgs/msg/Float64MultiArray')
        w.add_topic('/two', 'std_msgs/msg/Float64MultiArray')
        w.add_topic('/none', 'std_msgs/msg/Float64MultiArray')
        for k in range(1, 6):
            w.write('/one', data, 1000 * k, sequence=k)
            w.write('/two', data, 1000 * k, sequence=k)          # two publishers, interleaved
            w.write('/two', data, 1000 * k + 1, sequence=k)
            w.write('/none', data, 1000 * k)                     # no sequence numbers stored
    with BagReader(tmp_path / 'two') as reader:
        assert bag_tools.publishers_per_topic(reader, ['/one', '/two', '/none']) == {'/one': 1, '/two': 2,
                                                                                     '/none': 0}


# ---------------------------------------------------------------------------------------------------------
# The run from the bag


def test_bag_to_run_equals_the_experiment_and_the_offline_loop(recorded: Recorded, ros_domain: int,
                                                                no_leftover_processes: None) -> None:
    table, meta = bag_tools.bag_to_run(recorded.bag)
    exp = recorded.res.table
    assert exp is not None
    assert list(table) == list(exp)
    for c in exp:     # the one table builder on the same messages, from the collector and from the bag
        assert np.array_equal(table[c], exp[c], equal_nan=True), c
    off = recorded.offline.table
    for c in off:
        assert np.array_equal(table[c], off[c], equal_nan=True), c
    assert meta['mode'] == 'lockstep' and meta['image_truth'] == 'true projection' and meta['has_true_V']
    assert meta['fov'] == recorded.offline.meta['fov'] and meta['theta_true'] == recorded.offline.meta['theta_true']
    # the same builder with part of the truth: without the plant only V (28) and θ_true are lost, without the
    # true camera the image truth is the measurement; every other column stays bit for bit
    with BagReader(recorded.bag) as reader:
        info = bag_tools.read_run_info(reader)
        rec = bag_tools.recording_from_bag(reader, recorded.scn.controller['joint_names'])
    assert info.meta is not None and info.controller_params is not None
    no_plant, theta_true = build_table(rec, 'lockstep', controller_params=info.controller_params,
                                       true_camera=info.meta['true_camera'])
    assert np.isnan(no_plant['V']).all() and np.isnan(theta_true).all()
    no_camera, theta_true = build_table(rec, 'lockstep', controller_params=info.controller_params,
                                        plant_params=info.meta['plant_params'])
    assert theta_true.tolist() == meta['theta_true']
    for c in ('x_h', 'x_v'):
        assert np.array_equal(no_camera[c], table[c.replace('x_', 'x_meas_')], equal_nan=True), c
        assert not np.array_equal(no_camera[c], table[c], equal_nan=True), c    # before t_v: not visible
    for c in table:
        if c != 'V':
            assert np.array_equal(no_plant[c], table[c], equal_nan=True), c
        if c not in ('x_h', 'x_v'):
            assert np.array_equal(no_camera[c], table[c], equal_nan=True), c
    m = compute_metrics(table, meta)
    assert m['t_v'] == recorded.offline.metrics['t_v'] and m['t_r'] == recorded.offline.metrics['t_r']


#: The 3R arm on the graph and in the offline loop differ by float rounding (measured: 3e-17 rad in q, 1e-16
#: rad/s in q_dot after 0.2 s, relative ~1e-16 elsewhere, e.g. deps_r ~ 3e3); the recording's time series
#: must follow the offline one to well below the scale of any real error, relative to each column's size.
PLANAR3_TOL = 1e-12


def test_record_only_run_keeps_its_bag_checked_and_reportable(tmp_path: Path, ros_domain: int,
                                                             no_leftover_processes: None) -> None:
    """``experiment --no-report`` (long runs): no report in --out, the bag has the run's meta, the console line
    has the completeness check; ``report BAG`` makes the report later."""
    out, bag = tmp_path / 'out', tmp_path / 'bag'
    proc = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.experiment', '--scenario', 'line',
                           '--mode', 'lockstep', '--duration', '0.5', '--out', str(out), '--bag', str(bag),
                           '--no-report'], env=ros_env(ros_domain), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert 'no report (--no-report): recorded 3514 of 3514 published messages' in proc.stdout, proc.stdout
    assert not (out / 'metrics.json').exists()
    with BagReader(bag) as reader:
        info = bag_tools.read_run_info(reader)
    assert info.meta is not None and info.controller_params is not None
    assert report_mod.main([str(bag), '--no-plots']) == 0 and (bag / 'report' / 'metrics.json').is_file()


def test_table_of_a_run_whose_estimate_comes_from_the_urdf(tmp_path: Path, ros_domain: int,
                                                          no_leftover_processes: None) -> None:
    # planar3: adaptation.theta_hat0 is empty (θ_hat0 from the URDF, 7 base parameters): the columns are sized
    # by the controller_state layout, not by theta_hat0
    scn = load_scenario('planar3')
    assert list(scn.controller['adaptation.theta_hat0']) == []
    res = run_experiment(scn, 'lockstep', 0.2, tmp_path / 'run', in_process=True)
    assert res.status == 0, res.errors
    off = run_offline(scn, 0.2)
    table, theta_true = build_table(res.recording, 'lockstep', controller_params=scn.controller,
                                    plant_params=scn.plant, true_camera=off.meta['true_camera'])
    assert list(table) == list(off.table) and 'theta_hat7' in table
    for c in off.table:
        assert np.allclose(table[c], off.table[c], rtol=PLANAR3_TOL, atol=PLANAR3_TOL, equal_nan=True), c
    # θ_true in the numerically found base set: the same to rounding (the base is computed per controller)
    assert np.allclose(theta_true, off.meta['theta_true'], rtol=PLANAR3_TOL, atol=PLANAR3_TOL)


def test_report_of_the_bag(recorded: Recorded, tmp_path: Path, ros_domain: int,
                           no_leftover_processes: None) -> None:
    env = ros_env(ros_domain)
    env['PYTHONPATH'] = str(REPO)
    proc = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.report', str(recorded.bag)], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = recorded.bag / 'report'
    for png in ('cartesian_path', 'image_path', 'tracking_errors', 'torque', 'theta_hat', 'lyapunov', 'phases'):
        assert (out / f'{png}.png').stat().st_size > 10_000, png
    metrics = json.loads((out / 'metrics.json').read_text())
    off = recorded.offline.metrics
    for key in ('steps', 't_v', 't_r', 'tau_peak', 'tau_jump_max', 'theta_hat_final', 'v_max_rise', 'V_final',
                'image_error_final'):
        assert metrics[key] == off[key], key
    assert metrics['mode'] == 'lockstep'
    summary = (out / 'summary.md').read_text()
    assert '| t_r: end effector reaches the Cartesian region (s) | 2.213 |' in summary
    assert '![phases](phases.png)' in summary and 'lockstep' in summary
    # the .mcap file alone (its metadata.yaml beside it gives the meta): default output beside it, same metrics
    mcap = _mcap_file(recorded.bag)
    assert report_mod.main([str(mcap), '--no-plots']) == 0
    beside = mcap.with_name(f'{mcap.stem}_report')
    assert json.loads((beside / 'metrics.json').read_text()) == {**metrics, 'source': str(mcap)}
    shutil.rmtree(beside)
    # not a bag
    (tmp_path / 'empty').mkdir()
    proc = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.report', str(tmp_path / 'empty')],
                          env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and 'neither a bag' in proc.stderr


def _copy_topics(src: Path, dst: Path, topics: set[str], *, custom: bool) -> None:
    """A new bag with some of ``src``'s topics (definitions, QoS, times kept); custom_data only if ``custom``."""
    with BagReader(src) as reader, BagWriter(dst, custom_data=reader.custom_data if custom else None) as w:
        for name, info in reader.topics().items():
            if name in topics:
                w.add_topic(name, info.type_name, qos=load_qos(info.offered_qos_profiles) or None,
                            type_hash=info.type_hash, message_definition=reader.schema(info.type_name))
        for m in reader.messages(topics):
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)


def test_report_of_a_bag_without_the_simulators_truth(recorded: Recorded, tmp_path: Path, ros_domain: int,
                                                      no_leftover_processes: None) -> None:
    # what a real robot's bag has: no marker, no /clock, no custom_data (no regions, no plant, no camera)
    robot = tmp_path / 'robot'
    _copy_topics(recorded.bag, robot, {ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_IMAGE_POINTS,
                                       ros_topics.TOPIC_COMMANDS,
                                       ros_topics.TOPIC_CONTROLLER_STATE}, custom=False)
    table, meta = bag_tools.bag_to_run(robot)
    full = recorded.offline.table
    assert list(table) == list(full)
    assert meta['mode'] == 'lockstep'    # inferred: input_age is 0 in every controller_state
    assert meta['dt'] == pytest.approx(DT, abs=1e-12)
    for c in ('r_x', 'r_y', 'V'):
        assert np.isnan(table[c]).all(), c
    for c in ('x_h', 'x_v'):             # the measured image point stands in for the truth
        assert np.array_equal(table[c], table[c.replace('x_', 'x_meas_')], equal_nan=True), c
    for c in ('t', 'q1', 'q2', 'dq1', 'tau1', 'tau2', 'effort1', 'theta_hat1', 'theta_hat3', 'V_hat', 'phase',
              'x_meas_h', 'x_dh', 'r_hat_x'):
        assert np.array_equal(table[c], full[c], equal_nan=True), c
    assert 'image_region' not in meta and 'fov' not in meta and meta['image_truth'] == 'measured'
    assert math.isnan(meta['theta_true'][0]) and not meta['has_marker'] and not meta['has_true_V']
    assert any('no marker topic' in n for n in meta['notes'])
    out = tmp_path / 'robot_report'
    assert report_mod.main([str(robot), '--out', str(out)]) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['t_v'] == recorded.offline.metrics['t_v'] and metrics['t_r'] == recorded.offline.metrics['t_r']
    assert metrics['V_final'] is None                      # no true V without the plant
    for png in ('cartesian_path', 'image_path', 'torque', 'lyapunov', 'phases'):
        assert (out / f'{png}.png').stat().st_size > 10_000, png
    assert 'measured image points' in (out / 'summary.md').read_text()
    # the recorded parameters alone (no plant, no camera) bring back the regions
    with_params = tmp_path / 'robot_with_params'
    _copy_topics(robot, with_params, {ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_IMAGE_POINTS,
                                      ros_topics.TOPIC_COMMANDS,
                                      ros_topics.TOPIC_CONTROLLER_STATE}, custom=False)
    bag_tools.write_run_meta(with_params, {'scenario': 'line-on-robot'}, recorded.scn.controller)
    _, meta2 = bag_tools.bag_to_run(with_params)
    assert meta2['image_region'] == recorded.offline.meta['image_region']
    assert meta2['scenario'] == 'line-on-robot' and meta2['dt'] == DT
    # a bag without controller_state cannot be reported, and says why
    inputs_only = tmp_path / 'inputs_only'
    _copy_topics(recorded.bag, inputs_only, {ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_COMMANDS}, custom=True)
    with pytest.raises(bag_tools.BagRunError, match='/controller/controller_state'):
        bag_tools.bag_to_run(inputs_only)
    assert report_mod.main([str(inputs_only)]) == 1


# ---------------------------------------------------------------------------------------------------------
# Replay into a controller node in sim time


class Listener:
    """A sim-time node in its own context, spun in a thread: the controller's outputs with the sim time."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node('replay_listener', context=self.context,
                         parameter_overrides=[Parameter('use_sim_time', value=True)])
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20_000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.commands: list[bytes] = []
        self.states: list[tuple[bytes, int]] = []   # (serialized controller_state, sim time at arrival, ns)
        self.lock = threading.Lock()
        self.node.create_subscription(Float64MultiArray, ros_topics.TOPIC_COMMANDS, self._on_command, qos, raw=True)
        self.node.create_subscription(JointState, ros_topics.TOPIC_CONTROLLER_STATE, self._on_state, qos, raw=True)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _on_command(self, data: bytes) -> None:
        with self.lock:
            self.commands.append(data)

    def _on_state(self, data: bytes) -> None:
        now = self.node.get_clock().now().nanoseconds
        with self.lock:
            self.states.append((data, now))

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _stop(proc: subprocess.Popen[str]) -> str:
    """SIGINT, then SIGKILL after 10 s; the process's output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=10)
            return out
        except subprocess.TimeoutExpired:
            proc.kill()
    out, _ = proc.communicate()
    return out


def test_replay_with_clock_drives_a_controller_in_sim_time(recorded: Recorded, ros_domain: int,
                                                           no_leftover_processes: None) -> None:
    """The replay node plays the bag's inputs with --clock into a controller process (use_sim_time).

    The replay runs in this process, in the listener's context (one DDS participant): the listener's sim clock
    then sees the first /clock. A replay process is a new participant that an existing one may discover only
    after its next announcement (measured here: up to 2.4 s), so the listener would miss the start of the
    clock; the command-line path of ``replay --clock`` is covered by test_bag_replay.py.
    """
    if recorded.res.layout == 'in-process':
        # the replay plays at the recording's pace: an in-process run steps ~2x faster than the processes, and a
        # controller process fed its 3,000 states in 0.8 s falls behind under load (lags of 0.1-0.25 s seen); the
        # replay is the same code whatever recorded the bag, and its pace is tested with the other two bags
        pytest.skip('replay pace: tested with the bags of the multi-process runs')
    with BagReader(recorded.bag) as reader:
        js_log = [m.log_time_ns for m in reader.messages({ros_topics.TOPIC_JOINT_STATES})]
        recorded_commands = [m.data for m in reader.messages({ros_topics.TOPIC_COMMANDS})]
        last_played = max(m.log_time_ns for m in
                          reader.messages({ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_IMAGE_POINTS}))
    env = ros_env(ros_domain)
    env['PYTHONPATH'] = str(REPO)
    ctrl_argv = [sys.executable, '-m', 'dual_space_controller.ros.controller_node', '--ros-args']
    for f in recorded.scn.files:
        ctrl_argv += ['--params-file', str(f)]
    # peers '': the joint states and images come from the replay node, the commands go to the listener
    ctrl_argv += ['-p', 'mode:=lockstep', '-p', 'use_sim_time:=true', '-p', 'wait_for_subscribers:=1',
                  '-p', 'wait_for_state_subscribers:=1', '-p', "peers.plant:=''", '-p', "peers.camera:=''"]
    listener = Listener()
    controller: subprocess.Popen[str] | None = None
    replayer: Replayer | None = None
    try:
        controller = subprocess.Popen(ctrl_argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True)
        # wait_for_subscribers: /joint_states (the controller takes it once its outputs are matched), the image
        # points and /clock (the controller's sim-time clock subscribes to it) each have a subscriber
        replayer = Replayer(context=listener.context, parameter_overrides=[
            Parameter('bag', value=str(recorded.bag)),
            Parameter('topics', value=[ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_IMAGE_POINTS]),
            Parameter('clock_hz', value=CLOCK_HZ), Parameter('wait_for_subscribers', value=30.0),
            Parameter('queue_depth', value=2 * STEPS), Parameter('wait_for_all_acked', value=10.0)])
        stats = replayer.play()
        assert controller.poll() is None, _stop(controller)
        assert wait_until(lambda: len(listener.commands) >= STEPS and len(listener.states) >= STEPS, 30), \
            (len(listener.commands), len(listener.states))
        time.sleep(0.2)      # nothing more may come
        clock_subscribers = {i.node_name for i in listener.node.get_subscriptions_info_by_topic('/clock')}
        assert controller.poll() is None, _stop(controller)
    finally:
        controller_out = _stop(controller) if controller is not None else ''
        sim_now = listener.node.get_clock().now().nanoseconds
        sim_active = listener.node.get_clock().ros_time_is_active
        if replayer is not None:
            replayer.destroy_node()
        listener.close()
    assert controller is not None and controller.returncode == 0, controller_out
    assert stats.published == {ros_topics.TOPIC_JOINT_STATES: STEPS, ros_topics.TOPIC_IMAGE_POINTS: STEPS}
    assert not stats.stopped
    assert stats.clocks > 0
    # the controller runs on the replayed /clock: its clock subscribes to /clock (use_sim_time)
    assert 'controller' in clock_subscribers, clock_subscribers
    # one command per replayed joint state: tolerance 0 -- lockstep pairs the k-th joint state with the k-th
    # image over reliable topics whose queues hold the whole bag, so none is lost or unanswered
    assert len(listener.commands) == STEPS and len(listener.states) == STEPS
    # ... and they are the recorded commands, bit for bit (the same inputs in the same order)
    assert listener.commands == recorded_commands
    # the stamps follow the recorded times: each controller_state carries its joint state's recorded stamp,
    # and arrives when the replayed clock is at that joint state's recorded (log) time
    stamps = [ros_messages.stamp_ns(deserialize_message(d, JointState).header.stamp) for d, _ in listener.states]
    assert stamps == [k * 10**6 for k in range(STEPS)]
    sim = [s for _, s in listener.states]
    assert sim == sorted(sim)
    lag = [(s - log) / 1e9 for s, log in zip(sim, js_log, strict=True)]
    detail = (f'min {min(lag) * 1e3:.1f} ms, median {statistics.median(lag) * 1e3:.1f} ms, max {max(lag) * 1e3:.1f} '
              f'ms; median of the first 100 {statistics.median(lag[:100]) * 1e3:.1f} ms, of the last half '
              f'{statistics.median(lag[len(lag) // 2:]) * 1e3:.1f} ms')
    print(f'replay into the sim-time controller: {STEPS} commands; arrival sim time - recorded time: {detail}')
    assert min(lag) >= LAG_MIN, detail
    assert statistics.median(lag) <= LAG_TYPICAL, detail
    assert max(lag) <= LAG_MAX, detail
    # the clock ends at the last message played
    assert sim_active and sim_now == last_played
