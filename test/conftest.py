"""Shared test set-up: a loopback-only ROS 2 environment with its own domain per test, and cleanup checks.

Set before anything imports rclpy: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (DDS stays on loopback),
``ROS_LOG_DIR`` in a temporary directory, ``AMENT_PREFIX_PATH`` with this interpreter's prefix (so
``ament_index_python`` finds the message packages). Each test that uses the ``ros_domain`` fixture gets a
``ROS_DOMAIN_ID`` of its own, derived from a per-run random base and locked against every other process on the
machine (a lock file per domain), so concurrent runs and consecutive tests do not cross-talk.
"""

from __future__ import annotations

import fcntl
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
os.environ.setdefault('MPLBACKEND', 'Agg')
os.environ['ROS_LOG_DIR'] = tempfile.mkdtemp(prefix='dsc-test-roslog-')
_prefix = sys.prefix
if _prefix not in os.environ.get('AMENT_PREFIX_PATH', '').split(':'):
    os.environ['AMENT_PREFIX_PATH'] = ':'.join(p for p in (_prefix, os.environ.get('AMENT_PREFIX_PATH')) if p)

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config'

# Domain IDs: a random base per run (per pytest process), then the next free one per test. Fast DDS with default
# ports supports 0..232; stay within 1..230. A domain is "free" when no other process holds its lock file
# (fcntl.flock on /tmp/dsc-ros-domains/<id>.lock, released by the kernel when the holder exits, even after
# SIGKILL), so concurrent suites on one machine never share a domain.
_DOMAIN_BASE = int(os.environ.get('DSC_TEST_DOMAIN_BASE', random.Random().randrange(1, 200)))
_domain_counter = 0
_LOCK_DIR = Path(tempfile.gettempdir()) / 'dsc-ros-domains'
_held: dict[int, int] = {}     # domain -> fd of its lock file (held by this process)


def _try_lock(domain: int) -> bool:
    _LOCK_DIR.mkdir(exist_ok=True)
    fd = os.open(_LOCK_DIR / f'{domain}.lock', os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False
    os.ftruncate(fd, 0)
    os.write(fd, f'{os.getpid()}\n'.encode())
    _held[domain] = fd
    return True


def release_domain(domain: int) -> None:
    """Give a domain taken by :func:`next_domain_id` back (its lock file is unlocked)."""
    fd = _held.pop(domain, None)
    if fd is not None:
        os.close(fd)


def next_domain_id() -> int:
    """A ROS_DOMAIN_ID that no other test of this run, and no other process on this machine, is using."""
    global _domain_counter
    for _ in range(230):
        _domain_counter += 1
        d = 1 + (_DOMAIN_BASE + _domain_counter) % 230
        if d not in _held and _try_lock(d):
            return d
    raise RuntimeError('no free ROS_DOMAIN_ID in 1..230 on this machine')


os.environ['ROS_DOMAIN_ID'] = str(next_domain_id())


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """Give the test its own ROS_DOMAIN_ID (in-process rclpy contexts and child processes inherit it)."""
    d = next_domain_id()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(d))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    yield d
    release_domain(d)


def ros_env(domain_id: int | None = None) -> dict[str, str]:
    """Environment for a child process that runs ROS 2 code (loopback only, own domain)."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(domain_id if domain_id is not None else os.environ['ROS_DOMAIN_ID'])
    env['PYTHONUNBUFFERED'] = '1'
    return env


def wait_until(predicate: Callable[[], Any], timeout: float = 10.0) -> bool:
    """Poll ``predicate`` every 20 ms until it is truthy or ``timeout`` s passed; its last truth value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def _children() -> set[int]:
    try:
        out = subprocess.run(['pgrep', '-P', str(os.getpid())], capture_output=True, text=True, check=False)
    except FileNotFoundError:
        return set()
    return {int(x) for x in out.stdout.split()}


@pytest.fixture
def no_leftover_processes() -> Iterator[None]:
    """Fail the test if it leaves a child process running (and kill what it left)."""
    before = _children()
    yield
    deadline = time.monotonic() + 5.0
    left = _children() - before
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = _children() - before
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f'test left child processes behind: {sorted(left)}'


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """The suite leaves no Fast DDS segments behind: those of the participants it killed (fault cases, SIGKILL)."""
    from dual_space_controller.tools.harness import remove_stale_segments

    remove_stale_segments()


#: The peers each node trusts by default (ros/tables.py, sim_plant/params.py); a test that feeds a node from a
#: probe node clears them, so the node accepts the probe's messages and does not wait for the real peers.
_PEERS = {'controller': ('peers.plant', 'peers.camera'), 'scara_plant': ('peers.controller', 'peers.camera'),
          'psd_camera': ('peers.plant', 'peers.controller')}


def no_peers(node: str) -> list:
    """Parameter overrides that make ``node`` accept inputs from any publisher and wait for no named peer."""
    from rclpy.parameter import Parameter

    return [Parameter(name, value='') for name in _PEERS[node]]


def two_point_world() -> dict:
    """Scenario overrides for m = 2: two affine cameras of the same marker, the second's x_d the first's mapped
    through the plane (test_experiments' convergence run, test_state_vector's layout)."""
    import numpy as np

    from dual_space_controller.core.camera_model import AffineCamera

    c1 = AffineCamera(1.0, np.radians(20.0), (0.42, 0.18), (-0.57, 0.69))
    c2 = AffineCamera(1.0, 0.0, (0.42, 0.18), (0.0, 0.0))
    o1, v1 = np.array([-0.55, 0.71]), np.array([-0.002, -0.002])
    o2 = c2.project(c1.inverse(o1))
    v2 = c2.J_I @ np.linalg.solve(c1.J_I, v1)
    cams = {'model': ['affine', 'affine'], 'beta': [1.0, 1.0], 'phi': [float(np.radians(20.0)), 0.0],
            'r_o': [0.42, 0.18, 0.42, 0.18], 'x_o': [-0.57, 0.69, 0.0, 0.0],
            'focal': [1.0, -1.0, 1.0, -1.0], 'principal_point': [-0.57, 0.69, 0.0, 0.0],
            'position': [0.42, 0.18, 1.0, 0.42, 0.18, 1.0],
            'rpy': [np.pi, 0.0, -float(np.radians(20.0)), np.pi, 0.0, 0.0], 'marker_height': [0.0, 0.0]}
    fov = {'fov.h_min': [-0.635, -0.065], 'fov.h_max': [-0.505, 0.065], 'fov.v_min': [0.625, -0.065],
           'fov.v_max': [0.755, 0.065]}
    ctrl = {f'camera.{k}': v for k, v in cams.items()} | {
        'image_region.x_hL': [-0.635, -0.065], 'image_region.x_hR': [-0.505, 0.065],
        'image_region.x_vB': [0.625, -0.065], 'image_region.x_vT': [0.755, 0.065],
        'trajectory.origin': [*o1, *o2], 'trajectory.velocity': [*v1, *v2]}
    return {'psd_camera': cams | fov, 'controller': ctrl}
