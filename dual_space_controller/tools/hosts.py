"""The graph across hosts: network namespaces made by the run, joined by veth links on a private subnet.

``experiment --hosts netns`` (and the fault suite's link cases) run the robot side and the controller as if on
separate computers. Layout (``N`` = ``dsc<runner pid>``)::

    N-robot  10.231.0.2  scara_plant, psd_camera ─┐
    N-ctrl   10.231.0.3  controller ──────[relay]─┤  N-lan: a bridge (the switch); with --netem the
    N-base   10.231.0.4  recorder, the runner's  ─┘  controller's port goes through the user-space relay
                         collector                    (tools/netem_relay.py) instead of straight to the bridge

Each host namespace has ``lo`` and one veth, ``dsc0``; the only route out is the private subnet
:data:`SUBNET` (plus multicast on ``dsc0``), so no packet can reach any address outside the namespaces of the
run. DDS inside: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (multicast discovery on the link; the namespace's
subnet is the only one it has) and ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (Fast DDS's shared-memory transport is
off: ``/dev/shm`` is shared by all namespaces, and with it Fast DDS would pass samples between namespaces
without touching the link). Fast DDS reads that variable each time it creates a participant, so the runner
can set it for its own collector's context (:meth:`NetnsHosts.joined`) after other contexts of the process.

Lifetime: :class:`NetnsHosts` is a context manager; on exit (also on an exception, SIGINT or SIGTERM: the
runner's :class:`~dual_space_controller.tools.harness.Interruption` makes those a flag, else a SIGTERM here
raises ``SystemExit`` inside the ``with``) every namespace it made is deleted, which deletes its veths. A run
killed with SIGKILL leaves its namespaces; the next run deletes every ``dsc<pid>-*`` namespace whose pid is
no longer alive (:func:`remove_stale`).

Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and ``ip`` (iproute2); :func:`netns_unavailable` says why not.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, ClassVar

from dual_space_controller.core.errors import DscError
from dual_space_controller.tools.dds_profile import HEARTBEAT_PERIOD, write_profile

#: The private test subnet, used only inside the run's namespaces.
SUBNET = '10.231.0.0/24'
#: Each host namespace: its address on the subnet and the node processes (log names) it runs.
HOSTS: dict[str, tuple[str, tuple[str, ...]]] = {
    'robot': ('10.231.0.2', ('scara_plant', 'psd_camera', 'sim_hardware')),
    'ctrl': ('10.231.0.3', ('controller',)),
    'base': ('10.231.0.4', ('recorder',)),
}
#: The interface of every host namespace (the other end is a port of the bridge in the ``lan`` namespace).
HOST_IF = 'dsc0'
#: The host whose link goes through the relay when the run has a link fault (``--netem``).
FAULTED_HOST = 'ctrl'
#: The relay's interfaces in the lan namespace: the controller's port and a veth pair into the bridge.
RELAY_HOST_SIDE, RELAY_BRIDGE_SIDE, RELAY_BRIDGE_PORT = 'p-ctrl', 'rly0', 'rly1'
_PREFIX = 'dsc'
_NAME = re.compile(rf'^{_PREFIX}(\d+)-(lan|robot|ctrl|base)$')
_CLONE_NEWNET = 0x40000000
class HostsError(DscError):
    """The namespaces of a run could not be made (no privilege, no ``ip``, a failed command)."""


def host_of(name: str) -> str:
    """The host namespace (key of :data:`HOSTS`) of a process by its log name (``controller-restart1``: ctrl)."""
    base = name.split('-restart')[0]
    for host, (_, names) in HOSTS.items():
        if base in names:
            return host
    return 'base'


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    try:
        out = subprocess.run(['ip', *args], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise HostsError(f'ip {" ".join(args)}: {e}') from e
    if check and out.returncode != 0:
        raise HostsError(f'ip {" ".join(args)}: {out.stderr.strip() or f"exit status {out.returncode}"}')
    return out


def namespaces() -> list[str]:
    """Names of the network namespaces on this machine (``ip netns list``)."""
    out = _ip('netns', 'list', check=False)
    return [line.split()[0] for line in out.stdout.splitlines() if line.strip()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Delete the namespaces of runs that are gone (``dsc<pid>-*`` with no process ``pid``); their names."""
    gone = []
    for name in namespaces():
        m = _NAME.match(name)
        if m and not _alive(int(m.group(1))):
            _ip('netns', 'delete', name, check=False)
            gone.append(name)
    return gone


def netns_unavailable() -> str | None:
    """Why this process cannot make network namespaces (None: it can): tried with a throw-away one."""
    if sys.platform != 'linux':
        return 'network namespaces need Linux'
    name = f'{_PREFIX}{os.getpid()}-lan'
    if NetnsHosts._active or name in namespaces():
        return None
    try:
        _ip('netns', 'add', name)
    except HostsError as e:
        return str(e)
    try:
        _ip('-n', name, 'link', 'add', 'probe0', 'type', 'veth', 'peer', 'name', 'probe1')
    except HostsError as e:
        return str(e)
    finally:
        _ip('netns', 'delete', name, check=False)
    return None


def _setns(path: str | int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(path, os.O_RDONLY) if isinstance(path, str) else path
    try:
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise HostsError(f'setns({path}): {os.strerror(err)}')
    finally:
        if isinstance(path, str):
            os.close(fd)


def shared_memory_maps(pid: int) -> list[str]:
    """The Fast DDS shared-memory segments (``/dev/shm/fast*``) process ``pid`` has mapped (none across hosts)."""
    try:
        lines = Path(f'/proc/{pid}/maps').read_text().splitlines()
    except OSError:
        return []
    return sorted({x.split()[-1] for x in lines if '/dev/shm/fast' in x})


def wait_relay(proc: subprocess.Popen[bytes], log: Path, timeout: float = 20.0) -> None:
    """Wait until the relay process forwards (its first line in ``log``); HostsError if it died or hung."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            text = log.read_text(errors='replace').strip() if log.is_file() else ''
            raise HostsError(f'the netem relay exited with status {proc.returncode}: {text}')
        if log.is_file() and 'netem_relay: ' in log.read_text(errors='replace'):
            return
        time.sleep(0.05)
    raise HostsError(f'the netem relay did not start within {timeout:g} s (see {log})')


#: Fast DDS 2.14's ``eprosima::SystemInfo::update_interfaces()`` (exported; see :func:`refresh_dds_interfaces`).
_UPDATE_INTERFACES = '_ZN8eprosima10SystemInfo17update_interfacesEv'


def _fastdds_library() -> str | None:
    """The path of the Fast DDS library this process has loaded (None: not loaded yet)."""
    try:
        maps = Path('/proc/self/maps').read_text().splitlines()
    except OSError:
        return None
    paths = {x.split()[-1] for x in maps if '/libfastrtps.so' in x or '/libfastdds.so' in x}
    return min(paths) if paths else None


def refresh_dds_interfaces() -> None:
    """Make Fast DDS in this process see the network interfaces of the calling thread's namespace now.

    Fast DDS caches the interface list process-wide at its first participant (``SystemInfo``): a participant
    made later inside a namespace would bind its sockets to the addresses of the namespace the process started
    in and never send on the namespace's veth (measured: 0 packets out). This asks Fast DDS to read them again;
    nothing to do while the library is not loaded (the first participant reads them itself). HostsError when the
    library is loaded but has no such function and a participant already ran here.
    """
    path = _fastdds_library()
    if path is None:
        return
    try:
        fn = getattr(ctypes.CDLL(path), _UPDATE_INTERFACES)
    except (OSError, AttributeError):
        fn = None
    if fn is not None:
        fn.restype = ctypes.c_bool
        fn()
        return
    threads = [Path(f'/proc/self/task/{t}/comm').read_text().strip() for t in os.listdir('/proc/self/task')]
    if any(t.startswith('dds.') for t in threads):
        raise HostsError(f'{path} has no SystemInfo::update_interfaces and this process already ran Fast DDS '
                         'outside the namespaces: its cached interfaces would keep the collector off the link; '
                         'run across hosts in a fresh process')


@dataclass(frozen=True)
class LinkCounters:
    """Packets and bytes through one host's veth (``ip -s link``)."""

    rx_packets: int
    tx_packets: int
    rx_bytes: int
    tx_bytes: int


class NetnsHosts:
    """The namespaces, links and (optionally) the link relay of one run; see the module.

    ``relay``: the controller's port goes through a relay (the caller starts it: :meth:`relay_argv`).
    """

    def __init__(self, *, relay: bool = False, heartbeat: float = HEARTBEAT_PERIOD) -> None:
        self.relay = relay
        self.heartbeat = heartbeat
        self.prefix = f'{_PREFIX}{os.getpid()}'
        self.made: list[str] = []
        self.stale: list[str] = []
        self.profile: Path | None = None
        self._old_term: Any = None

    def ns(self, host: str) -> str:
        """The namespace name of ``host`` (``robot``, ``ctrl``, ``base``, ``lan``)."""
        return f'{self.prefix}-{host}'

    # -- lifetime -----------------------------------------------------------------------------------------
    _active: ClassVar[set[int]] = set()      # ids of the instances of this process inside their ``with``

    def __enter__(self) -> NetnsHosts:
        if NetnsHosts._active:
            raise HostsError('one run across hosts at a time in a process (the namespaces are named by its pid)')
        NetnsHosts._active.add(id(self))
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:      # no Interruption: unwind, do not die here
            def on_term(signum: int, frame: FrameType | None) -> None:
                raise SystemExit(128 + signum)
            self._old_term = signal.signal(signal.SIGTERM, on_term)
        try:
            self.stale = remove_stale()
            for name in [n for n in namespaces() if n.startswith(self.prefix + '-')]:
                _ip('netns', 'delete', name, check=False)      # this pid's own, left by an earlier failure
            self._make()
            if self.heartbeat > 0:
                self.profile = write_profile(self.heartbeat, self.prefix)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _make(self) -> None:
        lan = self.ns('lan')
        for host in ('lan', *HOSTS):
            _ip('netns', 'add', self.ns(host))
            self.made.append(self.ns(host))
            self._sysctl(host, 'net.ipv6.conf.all.disable_ipv6=1', 'net.ipv6.conf.default.disable_ipv6=1')
            _ip('-n', self.ns(host), 'link', 'set', 'lo', 'up')
        _ip('-n', lan, 'link', 'add', 'br0', 'type', 'bridge', 'stp_state', '0', 'mcast_snooping', '0')
        _ip('-n', lan, 'link', 'set', 'br0', 'up')
        for host, (addr, _) in HOSTS.items():
            ns = self.ns(host)
            port = f'p-{host}'
            _ip('link', 'add', HOST_IF, 'netns', ns, 'type', 'veth', 'peer', 'name', port, 'netns', lan)
            _ip('-n', ns, 'addr', 'add', f'{addr}/{SUBNET.split("/")[1]}', 'dev', HOST_IF)
            _ip('-n', ns, 'link', 'set', HOST_IF, 'up')
            _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', HOST_IF)
            if not (self.relay and host == FAULTED_HOST):
                _ip('-n', lan, 'link', 'set', port, 'master', 'br0')
            _ip('-n', lan, 'link', 'set', port, 'up')
        if self.relay:
            _ip('-n', lan, 'link', 'add', RELAY_BRIDGE_SIDE, 'type', 'veth', 'peer', 'name', RELAY_BRIDGE_PORT)
            _ip('-n', lan, 'link', 'set', RELAY_BRIDGE_PORT, 'master', 'br0')
            for dev in (RELAY_BRIDGE_SIDE, RELAY_BRIDGE_PORT):
                _ip('-n', lan, 'link', 'set', dev, 'up')

    def _sysctl(self, host: str, *settings: str) -> None:
        subprocess.run(['ip', 'netns', 'exec', self.ns(host), 'sysctl', '-q', '-w', *settings],
                       capture_output=True, timeout=20, check=False)

    def __exit__(self, *exc: object) -> None:
        for name in reversed(self.made):
            _ip('netns', 'delete', name, check=False)
        self.made = []
        if self.profile is not None:
            self.profile.unlink(missing_ok=True)
            self.profile = None
        if self._old_term is not None:
            signal.signal(signal.SIGTERM, self._old_term)
            self._old_term = None
        NetnsHosts._active.discard(id(self))

    # -- processes ----------------------------------------------------------------------------------------
    def argv(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside ``host``'s namespace (``ip netns exec`` execs it: the pid is the process's own)."""
        return ['ip', 'netns', 'exec', self.ns(host), *argv]

    def env(self, base: Mapping[str, str]) -> dict[str, str]:
        """The environment of a ROS 2 process inside a host namespace (see the module: SUBNET, UDPv4 only)."""
        env = dict(base)
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
        env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
        env.pop('ROS_STATIC_PEERS', None)
        env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
        env.pop('FASTDDS_DEFAULT_PROFILES_FILE', None)
        if self.profile is not None:
            env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(self.profile)
        return env

    def relay_argv(self, spec: str, events: Path, seed: int = 0, priority: int = 0) -> list[str]:
        """The relay process (in the lan namespace) between the controller's port and the bridge.

        ``priority``: its SCHED_FIFO priority in a realtime run (:data:`~dual_space_controller.tools.graph.
        RELAY_PRIORITY`: on the plant's CPU, below the plant; it blocks in ``select`` between frames).
        """
        return self.argv('lan', [sys.executable, '-m', 'dual_space_controller.tools.netem_relay',
                                 '--a', RELAY_HOST_SIDE, '--b', RELAY_BRIDGE_SIDE, '--spec', spec,
                                 '--events', str(events), '--seed', str(seed), '--priority', str(priority)])

    @contextlib.contextmanager
    def joined(self, host: str = 'base') -> Iterator[None]:
        """This thread inside ``host``'s namespace, with its DDS environment, while inside (for the collector).

        An rclpy context made inside keeps its sockets in that namespace; leave only after it is shut down.
        """
        keys = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'FASTDDS_BUILTIN_TRANSPORTS', 'ROS_STATIC_PEERS')
        old_env = {k: os.environ.get(k) for k in keys}
        own = os.open(f'/proc/self/task/{threading.get_native_id()}/ns/net', os.O_RDONLY)
        try:
            _setns(f'/run/netns/{self.ns(host)}')
            try:
                refresh_dds_interfaces()
            except BaseException:
                _setns(own)
                raise
            os.environ.update({k: v for k, v in self.env({}).items() if k in keys})
            os.environ.pop('ROS_STATIC_PEERS', None)
            try:
                yield
            finally:
                _setns(own)
                refresh_dds_interfaces()        # the next participant outside sees this namespace's again
                for k, v in old_env.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
        finally:
            os.close(own)

    # -- what crossed the links ---------------------------------------------------------------------------
    def counters(self, host: str) -> LinkCounters:
        """Packets and bytes through ``host``'s veth so far."""
        out = _ip('-n', self.ns(host), '-s', '-j', 'link', 'show', HOST_IF)
        stats = json.loads(out.stdout)[0]['stats64']
        return LinkCounters(int(stats['rx']['packets']), int(stats['tx']['packets']), int(stats['rx']['bytes']),
                            int(stats['tx']['bytes']))

    def describe(self) -> str:
        """One line: the namespaces and addresses (for logs)."""
        hosts = ', '.join(f'{self.ns(h)} {a} ({" ".join(n)})' for h, (a, n) in HOSTS.items())
        return f'{hosts}; links through the bridge in {self.ns("lan")}' + (
            f', the {FAULTED_HOST} link through the relay' if self.relay else '')


def link_report(hosts: NetnsHosts, before: Mapping[str, LinkCounters], events: Path | None,
                 netem: str) -> dict[str, Any]:
    """Packets through each host's veth during the run and, with a relay, its counts and partitions."""
    out: dict[str, Any] = {'namespaces': {h: hosts.ns(h) for h in HOSTS}, 'links': {}}
    for h in HOSTS:
        try:
            now = hosts.counters(h)
        except HostsError:
            continue
        b = before[h]
        out['links'][h] = {'rx_packets': now.rx_packets - b.rx_packets, 'tx_packets': now.tx_packets - b.tx_packets,
                           'rx_bytes': now.rx_bytes - b.rx_bytes, 'tx_bytes': now.tx_bytes - b.tx_bytes}
    if events is not None:
        out['netem'] = netem
        lines = [json.loads(x) for x in events.read_text().splitlines() if x.strip()] if events.is_file() else []
        out['partitions'] = [[e['start_ns'], e['end_ns']] for e in lines if e.get('event') == 'partition']
        counts = [e['counts'] for e in lines if e.get('event') == 'counts']
        out['relay'] = counts[-1] if counts else None
    return out
