"""Node executables and the ``experiment`` command line as processes: bad parameters, an end-to-end run.

Every child gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the test's own ROS_DOMAIN_ID (``ros_env``).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import textwrap

import pytest
from conftest import CONFIG, REPO, ros_env

pytestmark = pytest.mark.ros

#: A node refuses a bad parameter within its start-up (a few seconds here, mostly importing).
NODE_TIMEOUT = 60.0

MODULES = {'scara_plant': 'sim_plant.plant_node', 'psd_camera': 'sim_plant.camera_node',
           'controller': 'dual_space_controller.ros.controller_node'}

# (node, YAML body of its ros__parameters, the parameter the error must name)
BAD_FILES = [
    ('scara_plant', 'control_period: -0.001', 'control_period'),
    ('scara_plant', 'torque_limit: [20.0]', 'torque_limit'),            # cross rule: one per joint
    ('scara_plant', 'mode: sometimes', 'mode'),                         # a ROS-only parameter
    ('psd_camera', 'frame_rate: -5.0', 'frame_rate'),
    ('controller', 'gains:\n  k_p: -1.0', 'gains.k_p'),
    ('controller', 'image_region:\n  N_h: 21', 'image_region.N_h'),    # must be even
]


def _write(tmp_path, name: str, node: str, body: str):
    p = tmp_path / name
    p.write_text(f'{node}:\n  ros__parameters:\n' + textwrap.indent(body, '    ') + '\n')
    return p


def test_bad_parameter_file_makes_each_node_exit_non_zero_naming_the_parameter(ros_domain, no_leftover_processes,
                                                                                 tmp_path):
    env = ros_env(ros_domain)
    procs = []
    try:
        for i, (node, body, param) in enumerate(BAD_FILES):
            bad = _write(tmp_path, f'bad{i}.yaml', node, body)
            argv = [sys.executable, '-m', MODULES[node], '--ros-args', '--params-file', str(CONFIG / f'{node}.yaml'),
                    '--params-file', str(bad)]
            procs.append((node, param, subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE,
                                                        stderr=subprocess.PIPE, text=True)))
        for node, param, p in procs:
            _out, err = p.communicate(timeout=NODE_TIMEOUT)
            assert p.returncode == 1, (node, param, p.returncode, err[-2000:])
            assert f"parameter '{param}'" in err, (node, param, err[-2000:])
            assert 'Traceback' not in err, err
    finally:
        for _, _, p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def _each_exits_naming_its_parameter(module: str, files: list[str], cases: list[tuple[list[str], str]],
                                     env: dict[str, str]) -> None:
    """Start ``python -m module --ros-args files more`` for each case (at once); each exits 1 naming its parameter."""
    procs = [(param, subprocess.Popen([sys.executable, '-m', module, '--ros-args', *files, *more], cwd=REPO, env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
             for more, param in cases]
    try:
        for param, p in procs:
            _out, err = p.communicate(timeout=NODE_TIMEOUT)
            assert p.returncode == 1, (param, p.returncode, err[-2000:])
            assert f"parameter '{param}'" in err and 'Traceback' not in err, (param, err[-2000:])
    finally:
        for _, p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def test_sim_hardware_refuses_realtime_and_a_bad_parameter_of_either_node(ros_domain, no_leftover_processes,
                                                                         tmp_path):
    """``sim_hardware`` (plant and camera in one process) checks each node's parameters as its own executable does."""
    env = ros_env(ros_domain)
    files = ['--params-file', str(CONFIG / 'scara_plant.yaml'), '--params-file', str(CONFIG / 'psd_camera.yaml')]
    cases = [(['-p', 'mode:=realtime'], 'mode'),
             (['--params-file', str(_write(tmp_path, 'cam.yaml', 'psd_camera', 'frame_rate: -5.0')),
               '-p', 'mode:=lockstep'], 'frame_rate'),
             (['-p', 'mode:=lockstep', '-p', 'scara_plant:control_period:=-0.001'], 'control_period')]
    _each_exits_naming_its_parameter('sim_plant.sim_hardware', files, cases, env)


def test_controller_recorder_refuses_realtime_and_a_bad_parameter_of_either_node(ros_domain, no_leftover_processes,
                                                                                tmp_path):
    """``controller_recorder`` (the controller and a recorder in one process) checks both nodes' parameters."""
    env = ros_env(ros_domain)
    files = ['--params-file', str(CONFIG / 'controller.yaml')]
    cases = [(['-p', 'mode:=realtime', '-p', f'recorder:output:={tmp_path / "a"}'], 'mode'),
             (['-p', 'controller:mode:=lockstep', '-p', 'recorder:chunk_size:=-1'], 'chunk_size'),
             (['-p', 'controller:mode:=lockstep', '-p', f'recorder:output:={tmp_path / "c"}',
               '-p', 'controller:max_wall_time:=-2.0'], 'max_wall_time')]
    _each_exits_naming_its_parameter('dual_space_controller.ros.controller_recorder', files, cases, env)


def test_the_composed_layout_gives_each_node_its_own_overrides(tmp_path):
    from dual_space_controller.tools.graph import node_specs

    specs = node_specs([CONFIG / 'scara_plant.yaml'], 'lockstep', 2.5, 1, layout='composed', stats_dir=tmp_path)
    assert [s.name for s in specs] == ['controller', 'sim_hardware']
    argv = specs[1].argv
    assert argv[argv.index('-m') + 1] == 'sim_plant.sim_hardware'
    stats = tmp_path / 'psd_camera_stats.json'
    assert 'scara_plant:duration:=2.5' in argv and f'psd_camera:stats_file:={stats}' in argv
    assert not any(a.startswith(('mode:=', 'duration:=')) for a in argv)
    with pytest.raises(ValueError, match='lockstep only'):
        node_specs([], 'realtime', 1.0, layout='composed')
    # a recorder in the controller's process: each node's parameters prefixed with its name
    specs = node_specs([CONFIG / 'controller.yaml'], 'lockstep', 2.5, 1, layout='composed', stats_dir=tmp_path,
                       recorder={'output': str(tmp_path / 'bag'), 'topics': ['/joint_states', '/clock']})
    argv = specs[0].argv
    assert specs[0].name == 'controller' and argv[argv.index('-m') + 1].endswith('ros.controller_recorder')
    assert f'recorder:output:={tmp_path / "bag"}' in argv and 'recorder:topics:=[/joint_states, /clock]' in argv
    assert 'controller:mode:=lockstep' in argv and not any(a.startswith('mode:=') for a in argv)
    with pytest.raises(ValueError, match='layout must be one of'):
        node_specs([], 'lockstep', 1.0, layout='together')


def _experiment(args, env, timeout=240.0):
    return subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.experiment', *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_experiment_cli_lockstep_writes_the_report(ros_domain, no_leftover_processes, tmp_path):
    out = tmp_path / 'run'
    r = _experiment(['--scenario', 'line', '--mode', 'lockstep', '--duration', '0.5', '--out', str(out),
                     '--no-plots'], ros_env(ros_domain))
    assert r.returncode == 0, r.stderr[-3000:]
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['mode'] == 'lockstep' and metrics['steps'] == 501 and not metrics['in_process']
    assert metrics['layout'] == 'composed'                    # the default in lockstep: plant and camera one process
    assert metrics['cpu_latency']['requested_us'] == 0        # idle CPUs poll while the nodes run (PM QoS)
    with open(out / 'timeseries.csv', newline='') as f:
        rows = list(csv.reader(f))
    assert rows[0][:3] == ['t', 'q1', 'q2'] and len(rows) == 1 + 501
    assert float(rows[-1][0]) == pytest.approx(0.5)
    assert (out / 'meta.json').is_file()
    for process in ('controller', 'sim_hardware'):
        assert (out / f'{process}.log').is_file()
    assert 'experiment: line (lockstep)' in r.stdout


def test_experiment_cli_fails_on_an_invalid_file_and_on_a_failing_node(ros_domain, no_leftover_processes,
                                                                        tmp_path):
    env = ros_env(ros_domain)
    # rejected by the validation before any node starts
    bad = _write(tmp_path, 'bad.yaml', 'controller', 'gains:\n  k_p: -1.0')
    r = _experiment(['--mode', 'lockstep', '--duration', '0.2', '--out', str(tmp_path / 'a'),
                     '--params-file', str(bad)], env, timeout=60)
    assert r.returncode == 1 and "parameter 'gains.k_p'" in r.stderr, r.stderr
    assert not (tmp_path / 'a' / 'metrics.json').exists()
    # valid for the offline tables (a /** entry applies only where a node has it), refused by the plant node
    ros_only = tmp_path / 'ros_only.yaml'
    ros_only.write_text("/**:\n  ros__parameters:\n    wait_timeout: -1.0\n")
    r = _experiment(['--mode', 'lockstep', '--duration', '0.2', '--out', str(tmp_path / 'b'), '--no-plots',
                     '--params-file', str(ros_only)], env)
    assert r.returncode == 1, r.stderr[-3000:]
    assert 'sim_hardware exited with status 1' in r.stderr, r.stderr[-3000:]
    assert "parameter 'wait_timeout'" in (tmp_path / 'b' / 'sim_hardware.log').read_text()
    assert not (tmp_path / 'b' / 'metrics.json').exists()
