"""The ROS 2 graph (plant, PSD camera, controller): lockstep == offline loop, real time, run-time parameters.

Launch-free: nodes in-process on one executor, or as subprocesses started by the experiment runner. Each
test has its own ROS_DOMAIN_ID (``ros_domain``), DDS on loopback, and leaves no process behind.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np
import pytest
import rclpy
from conftest import no_peers, wait_until
from geometry_msgs.msg import PoseArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.utilities import try_shutdown
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from dual_space_controller.core.errors import DscError
from dual_space_controller.ros import polling
from dual_space_controller.ros.controller_node import ControllerNode
from dual_space_controller.ros.messages import image_points_msg, joint_state_msg
from dual_space_controller.ros.process import make_executor
from dual_space_controller.ros.topics import (
    LOOP_QOS,
    TOPIC_COMMANDS,
    TOPIC_CONTROLLER_STATE,
    TOPIC_IMAGE_POINTS,
    TOPIC_JOINT_STATES,
    TOPIC_MARKER,
)
from dual_space_controller.tools.experiment import run_experiment
from dual_space_controller.tools.graph import LOCKSTEP_HOPS, lockstep_path, recorder_spec
from dual_space_controller.tools.in_process import in_process_recorder
from dual_space_controller.tools.offline import run_offline
from dual_space_controller.tools.scenario import load_scenario, scenario_files

pytestmark = pytest.mark.ros

#: Simulated seconds of the lockstep runs: past t_r ~ 2.2 s of the line scenario, so all three phases occur.
DURATION = 3.0
#: The lockstep graph carries float64 end to end and repeats the offline loop's arithmetic: exactly equal.
LOCKSTEP_TOL = 0.0
#: A gain change shows in the next torque as -(K_v' - K_v) s; only the rounding of (24)'s sum differs (N m).
TORQUE_TOL = 1e-12


@functools.lru_cache(maxsize=2)
def offline_line(extra: tuple[str, ...] = ()) -> object:
    return run_offline(load_scenario('line', list(extra)), DURATION)


#: A camera with 3 ms latency and the controller compensating it: the first frames are "no frame yet" messages,
#: the capture times reach the core's stale-image check and its encoder history.
LATENCY_YAML = """psd_camera:
  ros__parameters:
    latency: 0.003
controller:
  ros__parameters:
    latency_compensation: true
"""


def max_abs_difference(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> tuple[float, str]:
    """Largest |a - b| over every column (NaN must match NaN); the column where it occurs."""
    assert list(a) == list(b), 'the two time series have different columns'
    worst, where = 0.0, 'every column equal'
    for c in a:
        x, y = a[c], b[c]
        assert x.shape == y.shape, f'{c}: {x.shape} rows vs {y.shape}'
        nan_x, nan_y = np.isnan(x), np.isnan(y)
        assert np.array_equal(nan_x, nan_y), f'{c}: NaN at different steps'
        d = float(np.max(np.abs(x[~nan_x] - y[~nan_y]), initial=0.0))
        if d > worst:
            worst, where = d, c
    return worst, where


def _check_equal_to_offline(res: object, label: str, extra: tuple[str, ...] = ()) -> None:
    assert res.status == 0, res.errors
    off = offline_line(extra)
    diff, col = max_abs_difference(off.table, res.table)
    print(f'{label}: {res.table["t"].shape[0]} steps, largest |lockstep - offline| over every column = {diff!r} '
          f'({col}); t_v = {res.metrics["t_v"]} s, t_r = {res.metrics["t_r"]} s, '
          f'{res.metrics["steps_per_second"]:.0f} steps/s including start-up')
    assert diff <= LOCKSTEP_TOL, (diff, col)
    m = res.metrics
    assert m['reached_cartesian_region'] and m['entered_image_region']
    assert m['t_v'] == off.metrics['t_v'] and m['t_r'] == off.metrics['t_r']
    assert 0 < m['t_v'] <= m['t_r'] < DURATION
    assert m['messages']['joint_states'] == round(DURATION / 0.001) + 2   # states 0..K+1
    assert m['messages']['image_points'] == m['messages']['joint_states']  # one frame per marker message
    # where a step's time goes (bench_ros.py prints it): every hop of the step measured by the node it ends in
    hops = {k: v for node in ('scara_plant', 'psd_camera', 'controller') for k, v in res.nodes[node]['hops_ms'].items()}
    for h in LOCKSTEP_HOPS:
        median, p99, mean = hops[h]
        assert median is not None and 0 <= median <= p99 and mean >= 0, (h, hops[h])
    assert lockstep_path(hops) > 0


@pytest.mark.parametrize('variant', ['default', 'camera_latency'])
def test_lockstep_in_process_equals_offline(ros_domain, no_leftover_processes, tmp_path, variant):
    extra: tuple[str, ...] = ()
    if variant == 'camera_latency':
        (tmp_path / 'latency.yaml').write_text(LATENCY_YAML)
        extra = (str(tmp_path / 'latency.yaml'),)
    res = run_experiment(load_scenario('line', list(extra)), 'lockstep', DURATION, tmp_path / 'run', in_process=True)
    _check_equal_to_offline(res, f'lockstep in-process ({variant})', extra)


def test_in_process_runs_record_with_a_recorder_that_rides_along_only(tmp_path):
    # the run records what a composable recorder child asks for, in the process (test_bag_experiment.py: the bag)
    assert in_process_recorder('lockstep', []) is None
    params = in_process_recorder('lockstep', [recorder_spec(tmp_path / 'bag')])
    assert params is not None and params['output'] == str(tmp_path / 'bag')
    with pytest.raises(DscError, match='starts no processes: not recorder'):
        in_process_recorder('lockstep', [recorder_spec(tmp_path / 'bag', composable=False)])
    with pytest.raises(DscError, match='starts no processes: not recorder, recorder'):
        in_process_recorder('lockstep', [recorder_spec(tmp_path / 'a'), recorder_spec(tmp_path / 'b')])
    with pytest.raises(DscError, match='lockstep only'):
        in_process_recorder('realtime', [recorder_spec(tmp_path / 'bag')])


@pytest.mark.parametrize('layout', ['composed', 'separate'])
def test_lockstep_multi_process_equals_offline(ros_domain, no_leftover_processes, tmp_path, layout):
    # composed (the default in lockstep): plant and camera in one sim_hardware process, the marker handed over in it
    res = run_experiment(load_scenario('line'), 'lockstep', DURATION, tmp_path,
                         layout=None if layout == 'composed' else layout)
    _check_equal_to_offline(res, f'lockstep multi-process ({layout})')
    plant_process = 'sim_hardware' if layout == 'composed' else 'scara_plant'
    assert res.children == ({'sim_hardware': 0, 'controller': 0} if layout == 'composed' else
                            {'scara_plant': 0, 'psd_camera': 0, 'controller': 0})
    for name in res.children:
        log = (tmp_path / f'{name}.log').read_text()
        assert 'Traceback' not in log, log
    assert 'lockstep run finished: 3001 steps' in (tmp_path / f'{plant_process}.log').read_text()
    # the marker reached the camera in the process (no transport) and the collector through the middleware
    assert (res.nodes['psd_camera']['hops_ms']['marker_transport'][2] == 0.0) == (layout == 'composed')


def test_realtime_reaches_the_cartesian_region_and_sees(ros_domain, no_leftover_processes, tmp_path):
    res = run_experiment(load_scenario('line'), 'realtime', 4.0, tmp_path)
    assert res.status == 0, res.errors
    m, rt = res.metrics, res.metrics['plant_loop']
    print(f"realtime 3 processes: t_v = {m['t_v']} s, t_r = {m['t_r']} s, {m['steps']} rows; plant: "
          f"{rt['periods']} periods, missed {rt['missed_share']:.3%}, latency median {rt['latency_median_ms']} ms, "
          f"p99 {rt['latency_p99_ms']} ms; received {m['messages']}")
    assert m['entered_image_region'] and m['reached_cartesian_region']
    assert m['t_v'] is not None and m['t_r'] is not None and 0 < m['t_v'] <= m['t_r'] < 4.0
    assert m['theta_hat_bounded']
    assert rt['periods'] + rt['skipped_periods'] >= 3900, rt   # the plant kept to the wall clock
    # the offline loop enters the image region at 1.99 s; real time differs only by the loop's delays
    assert abs(m['t_v'] - offline_line().metrics['t_v']) < 0.5


# ---------------------------------------------------------------------------------------------------------
# run-time parameters through the parameter services


class _Probe:
    """A test node that plays plant and camera for one controller in lockstep, and calls its services."""

    def __init__(self, ctx: Context) -> None:
        self.node = Node('probe', context=ctx)
        self.cmds: list[Float64MultiArray] = []
        self.states: list[JointState] = []
        n = self.node
        self.subs = [n.create_subscription(Float64MultiArray, TOPIC_COMMANDS, self.cmds.append, LOOP_QOS),
                     n.create_subscription(JointState, TOPIC_CONTROLLER_STATE, self.states.append, LOOP_QOS)]
        self.js_pub = n.create_publisher(JointState, TOPIC_JOINT_STATES, LOOP_QOS)
        self.img_pub = n.create_publisher(PoseArray, TOPIC_IMAGE_POINTS, LOOP_QOS)
        self.set_client = n.create_client(SetParameters, '/controller/set_parameters')
        self.get_client = n.create_client(GetParameters, '/controller/get_parameters')


def _spin_until(ex, cond, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, 'timed out'
        polling.spin_once(ex, 0.02)


def _call(ex, client, request):
    assert client.wait_for_service(timeout_sec=10.0)
    fut = client.call_async(request)
    _spin_until(ex, fut.done)
    return fut.result()


def _double_array(name: str, values: list[float]) -> ParameterMsg:
    return ParameterMsg(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                                        double_array_value=values))


def test_runtime_gain_change_takes_effect_and_invalid_ones_are_refused(ros_domain, no_leftover_processes):
    files = scenario_files('line')
    ctx = Context()
    rclpy.init(args=['test', '--ros-args', *[a for f in files for a in ('--params-file', str(f))]], context=ctx)
    ex = make_executor('events', context=ctx)
    nodes: list[Node] = []
    try:
        ctrl = ControllerNode(context=ctx, parameter_overrides=[
            *no_peers('controller'), Parameter('mode', value='lockstep')])
        probe = _Probe(ctx)
        nodes = [ctrl, probe.node]
        for n in nodes:
            ex.add_node(n)
        _spin_until(ex, lambda: probe.js_pub.get_subscription_count() >= 1
                    and probe.img_pub.get_subscription_count() >= 1
                    and all(sub.get_publisher_count() >= 1 for sub in probe.subs))

        q, v = np.array([0.3, 1.2]), np.array([0.1, -0.2])
        nan = np.full(2, math.nan)

        def step(k: int) -> tuple[np.ndarray, np.ndarray]:
            probe.js_pub.publish(joint_state_msg(k * 1_000_000, ['joint1', 'joint2'], q, v, np.zeros(2)))
            probe.img_pub.publish(image_points_msg(k * 1_000_000, nan))
            _spin_until(ex, lambda: len(probe.cmds) > k and len(probe.states) > k)
            st = probe.states[k]
            s = np.array([st.position[list(st.name).index(f's[{j}]')] for j in range(2)])
            return np.array(probe.cmds[k].data), s

        def set_params(*params: ParameterMsg):
            return _call(ex, probe.set_client, SetParameters.Request(parameters=list(params))).results

        # hold theta_hat (adaptation off) so that two steps with the same inputs differ only by the gain
        off = ParameterMsg(name='adaptation.enabled', value=ParameterValue(type=ParameterType.PARAMETER_BOOL,
                                                                           bool_value=False))
        assert set_params(off)[0].successful
        tau1, s1 = step(0)
        r = set_params(_double_array('gains.K_v', [16.0, 6.0]))
        assert r[0].successful, r[0].reason
        got = _call(ex, probe.get_client, GetParameters.Request(names=['gains.K_v'])).values[0]
        assert list(got.double_array_value) == [16.0, 6.0]
        tau2, s2 = step(1)
        np.testing.assert_array_equal(s2, s1)
        expected = tau1 - np.array([16.0 - 8.0, 6.0 - 3.0]) * s1
        np.testing.assert_allclose(tau2, expected, rtol=0, atol=TORQUE_TOL)
        assert np.max(np.abs(tau2 - tau1)) > 1e-3, 'the gain change must show in the torque'

        # invalid values: the reason names the parameter and the rule; nothing changes
        def k_p(value: float) -> ParameterMsg:
            return ParameterMsg(name='gains.k_p', value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                                       double_value=value))

        r = set_params(k_p(-1.0))[0]     # outside the descriptor's range: rclpy refuses it first
        assert not r.successful and 'gains.k_p' in r.reason and 'range' in r.reason, r.reason
        r = set_params(k_p(0.0))[0]      # inside the (inclusive) range, but the rule is > 0: the on-set callback
        assert not r.successful and "parameter 'gains.k_p' = 0.0: must be > 0" in r.reason, r.reason
        r = set_params(_double_array('gains.K_v', [1.0]))[0]
        assert not r.successful and 'gains.K_v' in r.reason and 'one value per joint' in r.reason, r.reason
        odd = ParameterMsg(name='image_region.N_h', value=ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                                                         integer_value=21))
        r = set_params(odd)[0]
        assert not r.successful and 'read-only' in r.reason, r.reason
        got = _call(ex, probe.get_client, GetParameters.Request(names=['gains.K_v', 'gains.k_p',
                                                                      'image_region.N_h'])).values
        assert list(got[0].double_array_value) == [16.0, 6.0] and got[1].double_value == 50.0
        assert got[2].integer_value == 20
        tau3, _ = step(2)
        np.testing.assert_array_equal(tau3, tau2)   # the refused changes did not reach the controller

        # a joint state without a configured joint is rejected and counted; the node goes on
        probe.js_pub.publish(joint_state_msg(3_000_000, ['joint1'], q[:1], v[:1], np.zeros(1)))
        _spin_until(ex, lambda: ctrl.rejected_joint_states == 1)
        tau4, _ = step(3)
        assert len(probe.cmds) == 4
        np.testing.assert_array_equal(tau4, tau2)
        st = probe.states[3]
        assert st.position[list(st.name).index('rejected_joint_states')] == 1.0
    finally:
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
        try_shutdown(context=ctx)


def test_plant_and_camera_parameters_are_validated_at_run_time(ros_domain, no_leftover_processes):
    """The world's nodes: the plant's physics and safety limits are not run-time knobs (read-only, and the torque
    limit never above the URDF's effort limits); the camera's noise and latency are, checked by the core's rules."""
    from dual_space_controller.core.errors import ConfigError
    from sim_plant.camera_node import CameraNode
    from sim_plant.params import PLANT_NODE_TABLE
    from sim_plant.plant_node import PlantNode

    files = scenario_files('line')
    ctx = Context()
    rclpy.init(args=['test', '--ros-args', *[a for f in files for a in ('--params-file', str(f))]], context=ctx)
    nodes: list[Node] = []
    try:
        with pytest.raises(ConfigError, match=r"'torque_limit'.*URDF effort limits"):
            PlantNode(context=ctx, parameter_overrides=[Parameter('torque_limit', value=[1e9, 1e9])])
        plant = PlantNode(context=ctx, parameter_overrides=[
            *no_peers('scara_plant'), Parameter('mode', value='lockstep')])
        camera = CameraNode(context=ctx, parameter_overrides=[
            *no_peers('psd_camera'), Parameter('mode', value='lockstep')])
        nodes = [plant, camera]
        assert all(spec.read_only for spec in PLANT_NODE_TABLE), 'every plant parameter is read-only'
        for name, value in (('torque_limit', [1e9, 1e9]), ('viscous_friction', [0.0, 0.0]),
                            ('integrator_substeps', 4), ('control_period', 0.002), ('watchdog.timeout', 0.0)):
            r = plant.set_parameters([Parameter(name, value=value)])[0]
            assert not r.successful and 'read-only' in r.reason, (name, r.reason)
        assert plant.plant.torque_limit.tolist() == [20.0, 10.0]
        r = camera.set_parameters([Parameter('noise_std', value=-1.0)])[0]
        assert not r.successful and 'noise_std' in r.reason, r.reason
        r = camera.set_parameters([Parameter('latency', value=0.002)])[0]
        assert r.successful, r.reason
        camera._apply_pending_parameters()
        assert camera.camera.latency == 0.002
    finally:
        for n in nodes:
            n.destroy_node()
        try_shutdown(context=ctx)


#: Where the line scenario's marker ends (its last row, m): in the camera's view.
MARKER_IN_VIEW = (0.400038639922, 0.170691825917, 0.0)


def test_a_realtime_camera_captures_only_once_its_image_topic_has_its_subscribers(ros_domain, no_leftover_processes):
    """Realtime: the camera captures (and publishes) frames only once the image topic has ``wait_for_subscribers``
    matched subscriptions, as in lockstep; a recorder that matched after the first frames lacked them (its bag was
    incomplete by 20 images). Here: markers flow, nobody subscribes to the images (nothing published), then a
    subscriber in another context comes: it gets every frame from the camera's first (sequence number 1) on."""
    from geometry_msgs.msg import PointStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from sim_plant.camera_node import CameraNode

    files = scenario_files('line')
    ctx, other = Context(), Context()
    rclpy.init(args=['test', '--ros-args', *[a for f in files for a in ('--params-file', str(f))]], context=ctx)
    rclpy.init(context=other)
    nodes: list[Node] = []
    sub = None
    try:
        camera = CameraNode(context=ctx, parameter_overrides=[
            *no_peers('psd_camera'), Parameter('mode', value='realtime'), Parameter('wait_for_subscribers', value=1)])
        talker, listener = Node('marker_talker', context=ctx), Node('image_listener', context=other)
        nodes = [camera, talker, listener]
        marker = talker.create_publisher(PointStamped, TOPIC_MARKER, 10)
        msg = PointStamped()
        msg.header.frame_id = 'base_link'
        msg.point.x, msg.point.y, msg.point.z = MARKER_IN_VIEW
        talker.create_timer(0.005, lambda: marker.publish(msg))
        executor = make_executor('events', context=ctx)
        for n in (camera, talker):
            executor.add_node(n)

        def run(seconds: float) -> None:
            end = time.monotonic() + seconds
            polling.run_loop(executor, [camera], idle=lambda: time.monotonic() > end)

        run(0.5)
        assert camera.counts['markers_received'] > 0 and camera.frames_published == 0
        sub = polling.PolledSubscription(listener, PoseArray, TOPIC_IMAGE_POINTS,
                                         QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE))
        assert wait_until(lambda: camera.image_pub.get_subscription_count() == 1)
        run(0.5)
        published = camera.frames_published
        assert published > 100, published
        seqs: list[tuple[bytes, dict]] = []
        assert wait_until(lambda: (seqs.extend(sub.take_all()), len(seqs))[1] >= published)
        numbers = [int(info['publication_sequence_number']) for _, info in seqs]
        assert numbers == list(range(1, published + 1))
        executor.shutdown()
    finally:
        if sub is not None:
            sub.destroy()
        for n in nodes:
            n.destroy_node()
        try_shutdown(context=ctx)
        try_shutdown(context=other)
