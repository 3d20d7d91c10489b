"""What a killed participant leaves in /dev/shm is removed; what a live one uses, and the ports' segments, stay."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ros_env, wait_until

from dual_space_controller.tools.harness import SHM_DIR, remove_stale_segments


def _pair(d: Path, name: str) -> Path:
    (d / name).write_bytes(b'\0' * 64)
    (d / f'{name}_el').write_bytes(b'')
    return d / name


def test_only_segments_nobody_holds_are_removed(tmp_path: Path) -> None:
    gone = _pair(tmp_path, 'fastrtps_0123456789abcdef')
    live = _pair(tmp_path, 'fastrtps_fedcba9876543210')
    port = _pair(tmp_path, 'fastrtps_port7411')                # a port's: its name is reused, left alone
    lone = tmp_path / 'fastrtps_00000000000000aa'              # no lock file: not Fast DDS's pattern, left alone
    lone.write_bytes(b'')
    fd = os.open(f'{live}_el', os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)          # as a live participant holds its segment
        assert remove_stale_segments(tmp_path) == 1
    finally:
        os.close(fd)
    assert not gone.exists() and not Path(f'{gone}_el').exists()
    assert live.exists() and Path(f'{live}_el').exists()
    assert port.exists() and lone.exists()
    assert remove_stale_segments(tmp_path) == 1                # the lock released: now it goes too
    assert not live.exists()


_NODE = 'import rclpy, time; rclpy.init(); from rclpy.node import Node; n = Node("shm_probe"); time.sleep(30)'


def _segments() -> set[str]:
    return {p.name for p in SHM_DIR.glob('fastrtps_*') if not p.name.startswith('fastrtps_port')}


@pytest.mark.ros
@pytest.mark.skipif(not SHM_DIR.is_dir(), reason='no /dev/shm')
def test_a_killed_participants_segment_is_removed_a_live_ones_stays(ros_domain: int,
                                                                    no_leftover_processes: None) -> None:
    before = _segments()
    killed = subprocess.Popen([sys.executable, '-c', _NODE], env=ros_env(ros_domain))
    live = subprocess.Popen([sys.executable, '-c', _NODE], env=ros_env(ros_domain))
    try:
        # each participant makes its segment and lock file at rclpy.init
        assert wait_until(lambda: len(_segments() - before) >= 4, 20), sorted(_segments() - before)
        time.sleep(0.5)
        mine = _segments() - before
        killed.send_signal(signal.SIGKILL)
        killed.wait(10)
        assert _segments() >= mine                   # SIGKILL: Fast DDS could not remove them
        remove_stale_segments()
        left = _segments() & mine
        assert len(left) == 2 and all(Path(SHM_DIR / n).exists() for n in left), sorted(left)   # the live one's
    finally:
        for p in (killed, live):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (killed, live):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    remove_stale_segments()
    assert not (_segments() & mine)
