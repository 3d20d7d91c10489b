"""Every parameter of every node answers list, get, describe and dump, and a node starts from its own dump.

Each node executable (controller, scara_plant, psd_camera, recorder, replay) runs as a process with its
parameter file; a probe node in this process lists every parameter through the node's parameter services,
gets them all in ONE request (rclpy answers no values at all when one of them is an uninitialized typed
array: issue 10 item 2), describes them, and writes what it got as a ``ros2 param dump`` file
(``/node: ros__parameters: ...``). The node is then started again from that file alone and must give
identical values back. Finally a run-time empty array is set as ``ros2 param set`` would send it.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import rclpy
import yaml
from conftest import CONFIG, REPO, ros_env
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import get_parameter_value, parameter_value_to_python
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from dual_space_controller.bag import BagWriter
from dual_space_controller.bag.tables import RECORDER_PARAMS, REPLAY_PARAMS
from dual_space_controller.core.params import ROS_BUILTIN_PARAMS, ParamTable
from dual_space_controller.ros.params import ROS_TYPES
from dual_space_controller.ros.tables import CONTROLLER_NODE_TABLE
from sim_plant.params import CAMERA_NODE_TABLE, PLANT_NODE_TABLE

pytestmark = pytest.mark.ros

#: A node process answers its parameter services within this (importing and start-up, on a loaded host).
START_TIMEOUT = 60.0

MODULES = {'controller': 'dual_space_controller.ros.controller_node', 'scara_plant': 'sim_plant.plant_node',
           'psd_camera': 'sim_plant.camera_node', 'recorder': 'dual_space_controller.bag.recorder_node',
           'replay': 'dual_space_controller.bag.replay_node'}
TABLES: dict[str, ParamTable] = {'controller': CONTROLLER_NODE_TABLE, 'scara_plant': PLANT_NODE_TABLE,
                                 'psd_camera': CAMERA_NODE_TABLE, 'recorder': RECORDER_PARAMS,
                                 'replay': REPLAY_PARAMS}


class Probe:
    """A node that calls other nodes' parameter services, spun in a thread."""

    def __init__(self, ctx: rclpy.Context) -> None:
        self.node = Node('param_probe', context=ctx)
        self._clients: dict[tuple[str, str], Any] = {}
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.02)

    def call(self, node: str, srv: Any, service: str, request: Any, timeout: float = 10.0) -> Any:
        """One request; re-sent (at most twice) when no answer came within ``timeout``.

        A client that has just discovered the service may send before the server has matched the client's
        response reader, and that response is lost (a DDS discovery race of ROS 2 services, not the node's
        fault); the services called here only read or set to the same value, so re-sending is safe.
        """
        key = (node, service)
        client = self._clients.get(key)
        if client is None:
            client = self._clients[key] = self.node.create_client(srv, f'/{node}/{service}')
        assert client.wait_for_service(timeout_sec=START_TIMEOUT), f'/{node}/{service} never appeared'
        for _attempt in range(3):
            fut = client.call_async(request)
            deadline = time.monotonic() + timeout
            while not fut.done() and time.monotonic() < deadline:
                time.sleep(0.005)
            if fut.done():
                return fut.result()
            client.remove_pending_request(fut)
        raise AssertionError(f'/{node}/{service}: no answer to 3 requests of {timeout} s each')

    def everything(self, node: str) -> tuple[list[str], list[ParameterValue], list[Any]]:
        """Names (list_parameters, recursive), values (ONE get_parameters request), descriptors."""
        names = list(self.call(node, ListParameters, 'list_parameters', ListParameters.Request()).result.names)
        values = list(self.call(node, GetParameters, 'get_parameters', GetParameters.Request(names=names)).values)
        described = list(self.call(node, DescribeParameters, 'describe_parameters',
                                   DescribeParameters.Request(names=names)).descriptors)
        return names, values, described

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.node.destroy_node()
        self.executor.shutdown()


@pytest.fixture
def probe(ros_domain: int) -> Iterator[Probe]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    p = Probe(ctx)
    try:
        yield p
    finally:
        p.close()
        rclpy.try_shutdown(context=ctx)


def dump_document(node: str, names: list[str], values: list[ParameterValue]) -> dict[str, Any]:
    """What ``ros2 param dump /node`` writes: ``{/node: {ros__parameters: nested}}``."""
    tree: dict[str, Any] = {}
    for name, value in zip(names, values, strict=True):
        v = parameter_value_to_python(value)
        cur = tree
        *head, last = name.split('.')
        for h in head:
            cur = cur.setdefault(h, {})
        cur[last] = list(v) if isinstance(v, list | tuple) or hasattr(v, 'tolist') else v
    return {f'/{node}': {'ros__parameters': tree}}


def _start(node: str, params_files: list[Path], env: dict[str, str], extra: list[str] = ()) -> subprocess.Popen[str]:
    argv = [sys.executable, '-m', MODULES[node], *extra, '--ros-args']
    for f in params_files:
        argv += ['--params-file', str(f)]
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(procs: dict[str, subprocess.Popen[str]]) -> dict[str, str]:
    out = {}
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for name, p in procs.items():
        try:
            out[name] = p.communicate(timeout=20)[0]
        except subprocess.TimeoutExpired:
            p.kill()
            out[name] = p.communicate()[0]
    return out


def _files(tmp_path: Path) -> dict[str, list[Path]]:
    bag = tmp_path / 'small_bag'
    with BagWriter(bag) as w:
        w.add_topic('/counter', 'std_msgs/msg/Float64MultiArray')
        w.write('/counter', serialize_message(Float64MultiArray(data=[1.0])), 1_700_000_000_000_000_000)
    lockstep = tmp_path / 'lockstep.yaml'
    lockstep.write_text('/**:\n  ros__parameters:\n    mode: lockstep\n')
    rec = tmp_path / 'recorder.yaml'
    rec.write_text(f'recorder:\n  ros__parameters:\n    output: {tmp_path / "rec_bag"}\n')
    rep = tmp_path / 'replay.yaml'
    # a long delay: the node sits (spinning, serving parameters) before it plays anything
    rep.write_text(f'replay:\n  ros__parameters:\n    bag: {bag}\n    delay: 3600.0\n')
    return {'controller': [CONFIG / 'controller.yaml', lockstep],
            'scara_plant': [CONFIG / 'scara_plant.yaml', lockstep],
            'psd_camera': [CONFIG / 'psd_camera.yaml', lockstep],
            'recorder': [rec], 'replay': [rep]}


def test_every_parameter_of_every_node_answers_and_a_node_starts_from_its_own_dump(
        probe: Probe, ros_domain: int, no_leftover_processes: None, tmp_path: Path) -> None:
    env = ros_env(ros_domain)
    files = _files(tmp_path)
    procs = {n: _start(n, files[n], env) for n in MODULES}
    first: dict[str, tuple[list[str], list[ParameterValue]]] = {}
    dumps: dict[str, Path] = {}
    try:
        for node, table in TABLES.items():
            names, values, described = probe.everything(node)
            assert procs[node].poll() is None, f'{node} exited: {_stop({node: procs[node]})[node][-3000:]}'
            # every parameter of the table is listed (plus rclpy's own), and ONE get answers all of them
            assert set(table.specs) <= set(names), (node, set(table.specs) - set(names))
            assert set(names) - set(table.specs) <= ROS_BUILTIN_PARAMS, node
            assert len(values) == len(names), f'{node}: get_parameters answered {len(values)} of {len(names)}'
            for name, value, desc in zip(names, values, described, strict=True):
                spec = table.specs.get(name)
                assert value.type != ParameterType.PARAMETER_NOT_SET, (node, name)
                if spec is None:
                    continue
                assert value.type == ROS_TYPES[spec.type].value == desc.type, (node, name, value.type, desc.type)
                assert desc.read_only == spec.read_only, (node, name)
                assert desc.description.startswith(spec.description), (node, name)
            first[node] = (names, values)
            doc = dump_document(node, names, values)
            empties = [n for n, v in zip(names, values, strict=True) if n in table.specs
                       and table.specs[n].type.endswith('_array') and not parameter_value_to_python(v)]
            if node in ('controller', 'recorder', 'replay'):
                assert empties, f'{node}: the test needs an empty array parameter'   # e.g. torque_limit, topics
            dumps[node] = tmp_path / f'{node}_dump.yaml'
            dumps[node].write_text(yaml.safe_dump(doc, default_flow_style=False))
    finally:
        _stop(procs)
    # The recorder wrote its bag into `output`: the second recorder must get a fresh directory with the same
    # name, so the first one's bag is moved away (the value in the dump stays identical).
    (tmp_path / 'rec_bag').rename(tmp_path / 'rec_bag.first')

    procs = {n: _start(n, [dumps[n]], env) for n in MODULES}
    try:
        for node in TABLES:
            names, values, _ = probe.everything(node)
            want_names, want_values = first[node]
            assert names == want_names, node
            assert values == want_values, (node, [(n, a, b) for n, a, b in zip(names, values, want_values,
                                                                                strict=True) if a != b])
        # An empty array set at run time, as `ros2 param set /controller torque_limit "[]"` sends it (a
        # BOOL_ARRAY: its YAML guess for an empty list), after a non-empty one.
        limit = ParameterMsg(name='torque_limit', value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=[20.0, 10.0]))
        empty = ParameterMsg(name='torque_limit', value=get_parameter_value('[]'))
        assert empty.value.type == ParameterType.PARAMETER_BOOL_ARRAY
        for msg, want in ((limit, [20.0, 10.0]), (empty, [])):
            (res,) = probe.call('controller', SetParameters, 'set_parameters',
                                SetParameters.Request(parameters=[msg])).results
            assert res.successful, res.reason
            (got,) = probe.call('controller', GetParameters, 'get_parameters',
                                GetParameters.Request(names=['torque_limit'])).values
            assert got.type == ParameterType.PARAMETER_DOUBLE_ARRAY and list(got.double_array_value) == want
        # ... and an integer for a double gain (`ros2 param set /controller gains.k_p 40`)
        (res,) = probe.call('controller', SetParameters, 'set_parameters', SetParameters.Request(parameters=[
            ParameterMsg(name='gains.k_p', value=get_parameter_value('40'))])).results
        assert res.successful, res.reason
        (got,) = probe.call('controller', GetParameters, 'get_parameters',
                            GetParameters.Request(names=['gains.k_p'])).values
        assert got.type == ParameterType.PARAMETER_DOUBLE and got.double_value == 40.0
        # a read-only empty array stays read-only
        (res,) = probe.call('controller', SetParameters, 'set_parameters', SetParameters.Request(parameters=[
            ParameterMsg(name='adaptation.theta_min', value=get_parameter_value('[0.1, 0.1, 0.1]'))])).results
        assert not res.successful and 'read-only' in res.reason
    finally:
        out = _stop(procs)
    for node in ('recorder', 'replay'):   # the bag nodes stop cleanly on SIGINT (the graph nodes: issue 10 item 4)
        assert procs[node].returncode == 0, (node, out[node][-3000:])
        assert 'Traceback' not in out[node], out[node][-3000:]
