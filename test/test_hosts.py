"""The graph across hosts (issue 13, part 1): network namespaces of the run, veth links, the link relay.

Launch-free. Needs root and ``ip netns`` (skipped with the reason otherwise). Every test removes what it made: the
namespaces are checked gone after each test, also after a failure inside the ``with``, SIGTERM, and a SIGKILLed
runner (its namespaces are removed by the next run). Processes inside the namespaces use the private subnet
only; the runner's own DDS stays on loopback outside them.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dual_space_controller.tools import experiment, hosts, simulate
from dual_space_controller.tools.main_job import max_abs_difference
from dual_space_controller.tools.netem_relay import NetemSpec, _fix_checksum, parse_spec

REPO = Path(__file__).resolve().parent.parent
_WHY = hosts.netns_unavailable()
needs_netns = pytest.mark.skipif(_WHY is not None, reason=f'network namespaces not permitted here: {_WHY}')


def _ours(pid: int | None = None) -> list[str]:
    prefix = f'dsc{pid if pid is not None else os.getpid()}-'
    return [n for n in hosts.namespaces() if n.startswith(prefix)]


# ---------------------------------------------------------------------------------------------------------
# The relay's spec and frames (no privilege needed)


def test_netem_spec_reads_netems_words_and_refuses_the_rest():
    assert parse_spec('delay 2ms 0.5ms loss 1%') == NetemSpec(delay=0.002, jitter=0.0005, loss=0.01)
    assert parse_spec('loss 1% delay 2') == NetemSpec(delay=0.002, loss=0.01)      # ms by default, as netem
    assert parse_spec('partition 0.5s at 3s') == NetemSpec(partition=0.5, partition_at=3.0)
    assert parse_spec('delay 500us').delay == pytest.approx(5e-4)
    for bad, why in (('delay', 'needs a value'), ('loss 1', 'percentage'), ('loss 101%', 'percentage'),
                     ('jitter 1ms', 'unknown word'), ('delay 1ms 2ms', 'exceeds the delay'),
                     ('delay 1ms delay 2ms', 'twice'), ('delay fast', 'not a duration')):
        with pytest.raises(ValueError, match=why):
            parse_spec(bad)


def test_relay_zeroes_only_an_offloaded_udp_checksum():
    """A UDP/IPv4 frame marked TP_STATUS_CSUMNOTREADY leaves with checksum 0; others leave unchanged."""
    import struct

    eth = b'\xff' * 12 + b'\x08\x00'
    ip = bytes([0x45, 0, 0, 32, 0, 0, 0x40, 0, 64, 17, 0, 0]) + bytes([10, 231, 0, 2, 10, 231, 0, 3])
    udp = struct.pack('!HHHH', 7400, 7410, 12, 0xBEEF) + b'abcd'
    frame = eth + ip + udp
    aux = struct.pack('IIIHHHH', 1 << 3, len(frame), len(frame), 0, 14, 0, 0)
    anc = [(263, 8, aux)]
    fixed = _fix_checksum(frame, anc)
    assert fixed[14 + 20 + 6:14 + 20 + 8] == b'\x00\x00' and fixed[:40] == frame[:40] and len(fixed) == len(frame)
    ready = [(263, 8, struct.pack('IIIHHHH', 0, len(frame), len(frame), 0, 14, 0, 0))]
    assert _fix_checksum(frame, ready) == frame
    tcp = frame[:23] + b'\x06' + frame[24:]
    assert _fix_checksum(tcp, anc) == tcp


def test_experiment_refuses_netem_without_hosts_and_a_bad_spec(capsys):
    assert experiment.main(['--netem', 'delay 1ms', '--no-record']) == 1
    assert '--netem needs --hosts netns' in capsys.readouterr().err
    assert experiment.main(['--hosts', 'netns', '--netem', 'loss 1', '--no-record']) == 1
    assert 'loss must be a percentage' in capsys.readouterr().err
    assert experiment.main(['--hosts', 'netns', '--in-process']) == 1
    assert '--hosts netns runs processes: not with --in-process' in capsys.readouterr().err
    assert experiment.main(['--recorder-process', '--in-process']) == 1
    assert '--recorder-process runs processes: not with --in-process' in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------------
# Namespaces: made, linked, removed


@needs_netns
def test_namespaces_are_made_linked_and_removed_also_after_a_failure():
    with hosts.NetnsHosts() as h:
        names = set(_ours())
        assert names == {h.ns(x) for x in ('lan', 'robot', 'ctrl', 'base')}
        for host, (addr, _) in hosts.HOSTS.items():
            out = subprocess.run(['ip', '-n', h.ns(host), '-j', 'addr', 'show', 'dev', hosts.HOST_IF],
                                 capture_output=True, text=True, check=True)
            assert [a['local'] for a in json.loads(out.stdout)[0]['addr_info'] if a['family'] == 'inet'] == [addr]
            routes = subprocess.run(['ip', '-n', h.ns(host), 'route', 'show'], capture_output=True, text=True,
                                    check=True).stdout
            assert 'default' not in routes      # nothing leaves the subnet
        # the robot reaches the controller over the link (UDP, three datagrams and their echoes), the packets show
        # on the controller's veth; the root namespace's loopback does not reach into the namespaces
        before = h.counters('ctrl')
        echo = subprocess.Popen(h.argv('ctrl', [sys.executable, '-c', _ECHO]), stdout=subprocess.PIPE, text=True)
        try:
            assert echo.stdout is not None and echo.stdout.readline().strip() == 'ready'
            sent = subprocess.run(h.argv('robot', [sys.executable, '-c', _SEND, hosts.HOSTS['ctrl'][0]]),
                                  capture_output=True, text=True, timeout=30)
            assert sent.returncode == 0 and sent.stdout.split() == ['0', '1', '2'], sent.stderr
            local = subprocess.run([sys.executable, '-c', _SEND, '127.0.0.1'], capture_output=True, text=True,
                                   timeout=30)
            assert local.returncode != 0        # nobody listens on the root namespace's loopback: no echo
        finally:
            echo.kill()
            echo.wait()
        after = h.counters('ctrl')
        assert after.rx_packets - before.rx_packets >= 3 and after.tx_packets - before.tx_packets >= 3
    assert _ours() == []
    with hosts.NetnsHosts():
        with pytest.raises(hosts.HostsError, match='one run across hosts at a time'):
            with hosts.NetnsHosts():
                pass
        assert len(_ours()) == 4                # the refused second one left the first one's alone
    assert _ours() == []
    with pytest.raises(RuntimeError, match='inside'):
        with hosts.NetnsHosts():
            assert len(_ours()) == 4
            raise RuntimeError('a failure inside the run')
    assert _ours() == []


_ECHO = """
import socket
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(('0.0.0.0', 47474))
print('ready', flush=True)
while True:
    data, addr = s.recvfrom(100)
    s.sendto(data, addr)
"""
_SEND = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.settimeout(2.0)
for k in range(3):
    s.sendto(str(k).encode(), (sys.argv[1], 47474))
    print(s.recvfrom(100)[0].decode())
"""
# The holder takes SIGINT as a plain Python program does (KeyboardInterrupt) whatever it inherited: in the full
# suite it slept through the signal in four runs of four (sleeping in 0.1 s slices did not help) while the test
# passed alone; the cause is not found -- an inherited SIG_IGN (Python then installs no handler) or a blocked
# SIGINT would do it. It prints what it inherited to stderr, which a failure report shows.
_HOLDER = """
import signal, sys, time
inherited = (signal.getsignal(signal.SIGINT), sorted(signal.pthread_sigmask(signal.SIG_BLOCK, [])))
signal.signal(signal.SIGINT, signal.default_int_handler)
signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
print('inherited SIGINT handler and blocked signals:', inherited, file=sys.stderr, flush=True)
from dual_space_controller.tools.hosts import NetnsHosts
with NetnsHosts():
    print('ready', flush=True)
    for _ in range(600):
        time.sleep(0.1)
"""


@needs_netns
@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
def test_a_runner_stopped_by_a_signal_removes_its_namespaces(sig):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.Popen([sys.executable, '-c', _HOLDER], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == 'ready'
        assert len(_ours(p.pid)) == 4
        p.send_signal(sig)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert _ours(p.pid) == []


@needs_netns
def test_the_namespaces_of_a_sigkilled_runner_are_removed_by_the_next_run():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.Popen([sys.executable, '-c', _HOLDER], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == 'ready'
    finally:
        p.kill()
        p.wait()
    assert len(_ours(p.pid)) == 4          # SIGKILL: nothing could clean up
    with hosts.NetnsHosts() as h:
        assert _ours(p.pid) == [] and sorted(h.stale) == sorted(f'dsc{p.pid}-{x}' for x in
                                                                 ('lan', 'robot', 'ctrl', 'base'))
    assert _ours() == []


# ---------------------------------------------------------------------------------------------------------
# The graph across hosts


def _lockstep_across_hosts(tmp_path: Path, duration: float, *extra: str) -> tuple[float, int, dict]:
    out, off = tmp_path / 'netns', tmp_path / 'offline'
    rc = experiment.main(['--scenario', 'line', '--mode', 'lockstep', '--duration', str(duration), '--hosts',
                          'netns', '--no-record', '--no-plots', '--out', str(out), *extra])
    log = out / 'sim_hardware.log'           # plant and camera: one process on the robot's host (lockstep default)
    assert rc == 0, log.read_text() if log.is_file() else rc
    assert simulate.main(['--scenario', 'line', '--duration', str(duration), '--out', str(off), '--no-plots']) == 0
    diff, n = max_abs_difference(out / 'timeseries.csv', off / 'timeseries.csv')
    return diff, n, json.loads((out / 'metrics.json').read_text())


@needs_netns
@pytest.mark.slow
def test_lockstep_across_hosts_is_bit_identical_to_offline_and_crossed_the_veth(ros_domain, tmp_path,
                                                                                no_leftover_processes):
    """Plant and camera, controller, collector in three namespaces: every column equals the offline loop."""
    duration = 1.0
    diff, n, m = _lockstep_across_hosts(tmp_path, duration)
    steps = round(duration / 0.001) + 1
    assert n == steps and diff == 0.0
    links = m['hosts']['links']
    # each step: the controller receives a joint state and an image, and sends a command, a state and x_d
    assert links['ctrl']['rx_packets'] >= 2 * steps and links['ctrl']['tx_packets'] >= 3 * steps, links
    assert links['robot']['tx_packets'] >= 2 * steps and links['base']['rx_packets'] >= 4 * steps, links
    shm = m['hosts']['shared_memory']      # sampled from the nodes still running when the plant ended
    assert shm and not any(shm.values()), shm   # no shared memory across hosts
    assert _ours() == []


@needs_netns
@pytest.mark.slow
def test_lockstep_through_a_lossy_delayed_link_is_still_bit_identical(ros_domain, tmp_path, no_leftover_processes):
    """The relay delays, jitters and drops 2 % of the controller's frames; reliable DDS repairs every loss."""
    diff, n, m = _lockstep_across_hosts(tmp_path, 0.5, '--netem', 'delay 0.5ms 0.2ms loss 2%')
    assert n == 501 and diff == 0.0
    relay = m['hosts']['relay']
    forwarded = sum(d['forwarded'] for d in relay.values())
    lost = sum(d['dropped_loss'] for d in relay.values())
    assert forwarded >= 5 * 501 and lost > 0
    assert 0.005 < lost / (lost + forwarded) < 0.04         # 2 % of ~5000 frames: sd 0.2 %
    assert m['hosts']['netem'] == 'delay 0.5ms 0.2ms loss 2%'
    assert _ours() == []


@needs_netns
def test_a_failing_run_across_hosts_still_removes_its_namespaces(ros_domain, tmp_path, no_leftover_processes,
                                                                capsys):
    """A node that exits at start-up (a bad parameter) fails the run; the namespaces go anyway."""
    bad = tmp_path / 'bad.yaml'
    bad.write_text('controller:\n  ros__parameters:\n    gains.k_p: -1.0\n')
    t0 = time.monotonic()
    rc = experiment.main(['--scenario', 'line', '--mode', 'lockstep', '--duration', '0.2', '--hosts', 'netns',
                          '--no-record', '--no-plots', '--out', str(tmp_path / 'out'), '--params-file', str(bad)])
    assert rc == 1 and time.monotonic() - t0 < 120
    assert 'k_p' in capsys.readouterr().err
    assert _ours() == []


def _dds_threads() -> list[str]:
    return sorted(Path(f'/proc/self/task/{t}/comm').read_text().strip() for t in os.listdir('/proc/self/task'))


def _participant(seconds: float, netns: str | None = None) -> tuple[list[str], list[str]]:
    """An rclpy context and node for ``seconds`` here; the Fast DDS threads it had and this process's UDP sockets."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('hosts_probe', context=ctx)
    try:
        time.sleep(seconds)
        ss = subprocess.run(['ip', 'netns', 'exec', netns, 'ss', '-uapn'] if netns else ['ss', '-uapn'],
                            capture_output=True, text=True, check=True).stdout
        mine = [line.split()[3] for line in ss.splitlines() if f'pid={os.getpid()},' in line]
        return [t for t in _dds_threads() if t.startswith('dds.')], mine
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


@needs_netns
def test_the_runners_participant_in_a_namespace_after_one_outside_uses_the_link(ros_domain):
    """Fast DDS caches the interfaces per process: joined() refreshes them both ways (see refresh_dds_interfaces).

    Without it a participant made in the namespace after one outside sent nothing on the veth (measured: 0 packets).
    """
    _participant(0.2)                                       # one outside first (loopback, as every other test)
    with hosts.NetnsHosts() as h:
        before = h.counters('base')
        with h.joined('base'):
            threads, sockets = _participant(1.0, h.ns('base'))
        after = h.counters('base')
        assert any(x.startswith(f'{hosts.HOSTS["base"][0]}:') for x in sockets), sockets  # on its own address
        assert after.tx_packets > before.tx_packets         # discovery went out on the veth
        assert not [t for t in threads if t.startswith('dds.shm.') and t != 'dds.shm.wdog'], threads  # UDPv4 only
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST' and 'FASTDDS_BUILTIN_TRANSPORTS' not in os.environ
    _, outside = _participant(0.2)                          # and outside again: the root namespace's interfaces
    assert not any(x.startswith('10.231.') for x in outside), outside
    assert any(not x.startswith(('0.0.0.0:', '*:')) for x in outside), outside   # bound to an address of its own
