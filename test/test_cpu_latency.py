"""The CPUs' wake-up latency request (ros/realtime.CpuLatency): held while open, gone with its process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from dual_space_controller.ros.realtime import CPU_LATENCY_DEVICE, CpuLatency, current_cpu_latency

_WRITABLE = os.access(CPU_LATENCY_DEVICE, os.W_OK)
needs_device = pytest.mark.skipif(not _WRITABLE, reason=f'{CPU_LATENCY_DEVICE} is not writable here (needs root)')


def test_a_refused_request_is_a_note_not_an_error(tmp_path):
    lat = CpuLatency(0, device=str(tmp_path / 'no_such_device')).open()
    assert not lat.held and 'No such file' in (lat.refused or '')
    assert lat.as_dict() == {'requested_us': 0, 'held': False, 'refused': lat.refused}
    lat.close()
    none = CpuLatency(-1).open()                       # -1: no request at all
    assert not none.held and none.refused is None


@needs_device
def test_the_request_holds_while_open_and_ends_on_close():
    before = current_cpu_latency()
    assert before is not None
    if before == 0:
        pytest.skip('another process already holds a 0 us request')
    with CpuLatency(0) as lat:
        assert lat.held and current_cpu_latency() == 0
    assert not lat.held and current_cpu_latency() == before
    lat.close()                                        # twice: harmless


@needs_device
def test_the_request_ends_with_its_process_even_when_killed():
    before = current_cpu_latency()
    if before == 0:
        pytest.skip('another process already holds a 0 us request')
    code = ('import time\nfrom dual_space_controller.ros.realtime import CpuLatency\n'
            'lat = CpuLatency(0).open()\nprint(lat.held, flush=True)\ntime.sleep(60)\n')
    p = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == 'True'
        assert current_cpu_latency() == 0
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
        end = time.monotonic() + 5
        while current_cpu_latency() != before and time.monotonic() < end:
            time.sleep(0.05)
        assert current_cpu_latency() == before
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
