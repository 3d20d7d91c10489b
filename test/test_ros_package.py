"""It is a real ROS package: ``colcon build`` into a temporary workspace, then an installed executable runs.

colcon-common-extensions come from PyPI (the venv); the build uses the venv's interpreter, so the installed
scripts do too. The installed package is put first on PYTHONPATH and AMENT_PREFIX_PATH (what sourcing
``install/setup.bash`` does), and the check confirms the code and the config files come from the install.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, ros_env

pytestmark = pytest.mark.ros

PACKAGE = 'dual_space_controller'
#: What colcon must not see or copy: the venv, caches, outputs and other workspaces.
IGNORE = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', 'out', 'bags', '.*_cache', '.hypothesis',
                                '__pycache__', '*.egg-info')


def _console_scripts() -> list[str]:
    import ast

    tree = ast.parse((REPO / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, 'id', '') == 'ENTRY_POINTS' for t in node.targets):
            return list(ast.literal_eval(node.value))
    raise AssertionError('setup.py has no ENTRY_POINTS')


def test_colcon_build_installs_a_ros_package_and_its_executables_run(ros_domain, no_leftover_processes, tmp_path):
    colcon = Path(sys.executable).parent / 'colcon'
    assert colcon.exists(), 'colcon-common-extensions are not installed in this environment'
    src = tmp_path / 'ws' / 'src' / PACKAGE
    shutil.copytree(REPO, src, ignore=IGNORE)
    ws = tmp_path / 'ws'
    env = ros_env(ros_domain)
    r = subprocess.run([str(colcon), 'build', '--merge-install', '--base-paths', 'src', '--build-base', 'build',
                        '--install-base', 'install'], cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    inst = ws / 'install'
    for exe in _console_scripts():
        p = inst / 'lib' / PACKAGE / exe
        assert p.is_file() and os.access(p, os.X_OK), f'missing executable lib/{PACKAGE}/{exe}'
    assert (inst / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    share = inst / 'share' / PACKAGE
    assert (share / 'package.xml').is_file()
    for f in ('scara_plant.yaml', 'psd_camera.yaml', 'controller.yaml', 'scara.urdf', 'scenarios/line.yaml',
              'scenarios/ellipse.yaml'):
        assert (share / 'config' / f).is_file(), f

    site = inst / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' / 'site-packages'
    run_env = dict(env)
    run_env['PYTHONPATH'] = os.pathsep.join([str(site), *[p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]])
    run_env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(inst), env.get('AMENT_PREFIX_PATH', '')])
    where = subprocess.run([sys.executable, '-c', 'import sim_plant.plant_node as m, '
                            'dual_space_controller.core.params as p; print(m.__file__); print(p.config_dir())'],
                           env=run_env, cwd=tmp_path,
                           capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr
    module_file, config = where.stdout.split()
    assert module_file.startswith(str(site)) and config == str(share / 'config'), where.stdout

    stats = tmp_path / 'stats.json'
    r = subprocess.run([str(inst / 'lib' / PACKAGE / 'scara_plant'), '--ros-args', '--params-file',
                        str(share / 'config' / 'scara_plant.yaml'), '-p', 'mode:=realtime', '-p', 'duration:=0.2',
                        '-p', 'wait_for_subscribers:=0', '-p', "peers.controller:=''", '-p', "peers.camera:=''",
                        '-p', f'stats_file:={stats}'],
                       env=run_env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(stats.read_text())
    assert d['mode'] == 'realtime' and d['periods'] + d['skipped_periods'] >= 150, d


def test_parameter_files_may_carry_every_ros_only_parameter(tmp_path):
    """The offline loader accepts every ROS-only parameter of every node table (plain data, ros/tables.py and
    sim_plant/params.py) and ignores it; a name in no table is refused; each node declares its core's table plus
    exactly those ROS-only names."""
    import yaml

    from dual_space_controller.core.errors import ConfigError
    from dual_space_controller.ros import controller_node
    from dual_space_controller.tools.scenario import ROS_ONLY_PARAMS, load_scenario
    from sim_plant import camera_node, plant_node

    doc = {}
    for node, table in (('controller', controller_node.NODE_TABLE), ('scara_plant', plant_node.NODE_TABLE),
                        ('psd_camera', camera_node.NODE_TABLE)):
        assert ROS_ONLY_PARAMS[node] <= set(table.specs), node
        doc[node] = {'ros__parameters': {}}
        for spec in table:
            if spec.name in ROS_ONLY_PARAMS[node]:
                node_doc = doc[node]['ros__parameters']
                *path, leaf = spec.name.split('.')
                for part in path:
                    node_doc = node_doc.setdefault(part, {})
                node_doc[leaf] = spec.default
    f = tmp_path / 'ros_only.yaml'
    f.write_text(yaml.safe_dump(doc))
    plain = load_scenario('line')
    loaded = load_scenario('line', [str(f)])
    assert loaded.controller == plain.controller and loaded.plant == plain.plant and loaded.camera == plain.camera
    bad = tmp_path / 'bad.yaml'
    bad.write_text('controller:\n  ros__parameters:\n    no_such_parameter: 1\n')
    with pytest.raises(ConfigError, match='no_such_parameter'):
        load_scenario('line', [str(bad)])
