r"""A user-space link emulator: forwards Ethernet frames between two interfaces with delay, jitter, loss, partitions.

    python -m dual_space_controller.tools.netem_relay --a IF --b IF --spec "delay 2ms 0.5ms loss 1%" \\
        [--events FILE] [--seed N]

Why not ``tc qdisc ... netem``: this machine's kernel has no netem qdisc (``Specified qdisc kind is unknown``),
no classifiers or actions for ``tc filter`` and no nftables/iptables, and modules cannot be loaded; ``tbf``
(rate only) is all ``tc`` offers. So the run puts the controller's veth through this relay instead of
straight into the bridge (:mod:`dual_space_controller.tools.hosts`): two AF_PACKET raw sockets, one per
interface; every frame received on one is sent out of the other after its delay, unless it is dropped.

SPEC (a subset of netem's words, same meaning; any order):

- ``delay D [J]``: every frame waits D, plus a jitter uniform in [-J, +J] (netem's default distribution
  without a table; frames may overtake each other when J exceeds their spacing, as with netem);
- ``loss P%``: each frame is dropped with probability P (independently, netem's default loss model);
- ``partition D [at T]``: drop everything for D; it starts on SIGUSR1 or, with ``at T``, T after the relay
  started (a partition already under way is extended to end D after the newest trigger).

Units: ``us``, ``ms``, ``s`` (delay and jitter default to ms, as netem). Both directions get the same treatment,
each frame drawn independently (netem on both ends of a link). Frames that Linux handed over with the UDP
checksum still to be filled in (checksum offload on veth: ``TP_STATUS_CSUMNOTREADY``) are sent with checksum
0 (IPv4: "no checksum"), since no offload follows once they leave a raw socket.

On SIGINT/SIGTERM it exits 0. ``--events FILE``: one JSON object per line, written as it happens: ``start``,
each ``partition`` (its start and end, system time in ns) and, at the end, ``counts`` (frames forwarded and
dropped per direction).
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import random
import re
import select
import signal
import socket
import struct
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import IO

_ETH_P_ALL = 0x0003
_SOL_PACKET = 263
_PACKET_AUXDATA = 8
_PACKET_OUTGOING = 4
_TP_STATUS_CSUMNOTREADY = 1 << 3
_AUX = struct.Struct('IIIHHHH')      # struct tpacket_auxdata
_UNITS = {'us': 1e-6, 'ms': 1e-3, 's': 1.0}


@dataclass(frozen=True)
class NetemSpec:
    """Delay, jitter (s), loss (probability), partition length (s) and its scheduled start (s; None: on signal)."""

    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    partition: float = 0.0
    partition_at: float | None = None

    def describe(self) -> str:
        """The spec in netem's words."""
        parts = []
        if self.delay or self.jitter:
            parts.append(f'delay {self.delay * 1e3:g}ms' + (f' {self.jitter * 1e3:g}ms' if self.jitter else ''))
        if self.loss:
            parts.append(f'loss {self.loss * 100:g}%')
        if self.partition:
            parts.append(f'partition {self.partition:g}s' + (f' at {self.partition_at:g}s'
                                                            if self.partition_at is not None else ''))
        return ' '.join(parts) or 'none'


def _duration(word: str, default_unit: str) -> float:
    m = re.fullmatch(r'(\d+(?:\.\d*)?|\.\d+)(us|ms|s)?', word)
    if m is None:
        raise ValueError(f'{word!r} is not a duration (a number with us, ms or s)')
    return float(m.group(1)) * _UNITS[m.group(2) or default_unit]


def parse_spec(text: str) -> NetemSpec:
    """A :class:`NetemSpec` from netem's words (see the module); ValueError naming what is wrong."""
    words = text.split()
    out: dict[str, float | None] = {}
    i = 0

    def number_after(k: int) -> str:
        if k >= len(words):
            raise ValueError(f'netem spec {text!r}: {words[k - 1]!r} needs a value')
        return words[k]

    while i < len(words):
        w = words[i]
        if w in out or (w == 'delay' and 'delay' in out):
            raise ValueError(f'netem spec {text!r}: {w!r} given twice')
        if w == 'delay':
            out['delay'] = _duration(number_after(i + 1), 'ms')
            i += 2
            if i < len(words) and re.fullmatch(r'[\d.]+(us|ms|s)?', words[i]):
                out['jitter'] = _duration(words[i], 'ms')
                i += 1
        elif w == 'loss':
            m = re.fullmatch(r'(\d+(?:\.\d*)?)%', number_after(i + 1))
            if m is None or float(m.group(1)) > 100:
                raise ValueError(f'netem spec {text!r}: loss must be a percentage 0-100%, e.g. 1%')
            out['loss'] = float(m.group(1)) / 100
            i += 2
        elif w == 'partition':
            out['partition'] = _duration(number_after(i + 1), 's')
            i += 2
            if i < len(words) and words[i] == 'at':
                out['partition_at'] = _duration(number_after(i + 1), 's')
                i += 2
        else:
            raise ValueError(f'netem spec {text!r}: unknown word {w!r} (delay D [J], loss P%, partition D [at T])')
    spec = NetemSpec(**{k: v for k, v in out.items()})   # type: ignore[arg-type]
    if spec.jitter > spec.delay:
        raise ValueError(f'netem spec {text!r}: jitter {spec.jitter * 1e3:g} ms exceeds the delay '
                         f'{spec.delay * 1e3:g} ms (a frame cannot leave before it arrived)')
    return spec


def _raw_socket(ifname: str) -> socket.socket:
    s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(_ETH_P_ALL))
    s.bind((ifname, 0))
    s.setsockopt(_SOL_PACKET, _PACKET_AUXDATA, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    s.setblocking(False)
    return s


def _fix_checksum(frame: bytes, anc: list[tuple[int, int, bytes]]) -> bytes:
    """Zero the UDP checksum of an IPv4 frame whose checksum the kernel left to an offload (see the module)."""
    for level, kind, data in anc:
        if level == _SOL_PACKET and kind == _PACKET_AUXDATA and len(data) >= _AUX.size:
            if not _AUX.unpack_from(data)[0] & _TP_STATUS_CSUMNOTREADY:
                return frame
            break
    else:
        return frame
    if len(frame) < 34 or frame[12:14] != b'\x08\x00' or frame[23] != 17:
        return frame
    ihl = (frame[14] & 0x0F) * 4
    off = 14 + ihl + 6
    return frame[:off] + b'\x00\x00' + frame[off + 2:]


class Relay:
    """The forwarding loop (see the module)."""

    def __init__(self, a: str, b: str, spec: NetemSpec, events: IO[str] | None, seed: int) -> None:
        self.spec = spec
        self.socks = {a: _raw_socket(a), b: _raw_socket(b)}
        self.other = {a: b, b: a}
        self.names = (a, b)
        self.rng = random.Random(seed)
        self.queue: list[tuple[float, int, str, bytes]] = []
        self.seq = 0
        self.counts = {f'{x}->{self.other[x]}': {'forwarded': 0, 'dropped_loss': 0, 'dropped_partition': 0}
                       for x in (a, b)}
        self.events = events
        self.partition_until = 0.0
        self.stop = False
        self.t0 = time.monotonic()

    def _event(self, **kv: object) -> None:
        if self.events is not None:
            self.events.write(json.dumps(kv) + '\n')
            self.events.flush()

    def trigger_partition(self) -> None:
        """Start (or extend) a partition of ``spec.partition`` s now."""
        now = time.monotonic()
        start = time.time_ns()
        self.partition_until = now + self.spec.partition
        self._event(event='partition', start_ns=start, end_ns=start + round(self.spec.partition * 1e9))

    def run(self) -> None:
        """Forward until :attr:`stop` is set."""
        self._event(event='start', t_ns=time.time_ns(), spec=self.spec.describe())
        fds = {s.fileno(): name for name, s in self.socks.items()}
        scheduled = self.spec.partition_at
        while not self.stop:
            now = time.monotonic()
            if scheduled is not None and now - self.t0 >= scheduled:
                scheduled = None
                self.trigger_partition()
            timeout = 0.05
            if self.queue:
                timeout = max(0.0, min(timeout, self.queue[0][0] - now))
            if scheduled is not None:
                timeout = max(0.0, min(timeout, self.t0 + scheduled - now))
            try:
                ready, _, _ = select.select(list(fds), [], [], timeout)
            except InterruptedError:
                continue
            for fd in ready:
                self._receive(fds[fd])
            self._send_due(time.monotonic())
        self._event(event='counts', counts=self.counts)

    def _receive(self, name: str) -> None:
        sock = self.socks[name]
        direction = f'{name}->{self.other[name]}'
        for _ in range(64):
            try:
                frame, anc, _flags, addr = sock.recvmsg(65536, socket.CMSG_SPACE(_AUX.size))
            except (BlockingIOError, InterruptedError):
                return
            if addr[2] == _PACKET_OUTGOING:          # our own sends on this interface
                continue
            now = time.monotonic()
            if now < self.partition_until:
                self.counts[direction]['dropped_partition'] += 1
                continue
            if self.spec.loss and self.rng.random() < self.spec.loss:
                self.counts[direction]['dropped_loss'] += 1
                continue
            frame = _fix_checksum(frame, anc)
            due = now + self.spec.delay + (self.rng.uniform(-self.spec.jitter, self.spec.jitter)
                                           if self.spec.jitter else 0.0)
            if due <= now and not self.queue:
                self._send(self.other[name], frame, direction)
            else:
                self.seq += 1
                heapq.heappush(self.queue, (due, self.seq, self.other[name], frame))

    def _send_due(self, now: float) -> None:
        while self.queue and self.queue[0][0] <= now:
            _, _, out, frame = heapq.heappop(self.queue)
            self._send(out, frame, f'{self.other[out]}->{out}')

    def _send(self, out: str, frame: bytes, direction: str) -> None:
        try:
            self.socks[out].send(frame)
            self.counts[direction]['forwarded'] += 1
        except OSError:          # a full send buffer (never seen at these rates): counted, not forwarded
            self.counts[direction]['send_errors'] = self.counts[direction].get('send_errors', 0) + 1


def main(argv: list[str] | None = None) -> int:
    """Entry point (a child of the runner, in the lan namespace)."""
    ap = argparse.ArgumentParser(prog='netem_relay', description=__doc__.split('\n\n')[0])
    ap.add_argument('--a', required=True, help='first interface')
    ap.add_argument('--b', required=True, help='second interface')
    ap.add_argument('--spec', required=True, help='netem words: delay D [J], loss P%%, partition D [at T]')
    ap.add_argument('--events', default=None, help='append events (JSON lines) here')
    ap.add_argument('--seed', type=int, default=0, help='seed of the loss and jitter draws')
    ap.add_argument('--priority', type=int, default=0,
                    help='SCHED_FIFO priority (0: normal): the relay is the wire, it must not wait for the CPU')
    args = ap.parse_args(argv)
    try:
        spec = parse_spec(args.spec)
    except ValueError as e:
        print(f'netem_relay: error: {e}', file=sys.stderr)
        return 2
    parent = os.environ.get('DSC_PARENT_PID')
    if parent:
        from dual_space_controller.ros.realtime import die_with_parent
        if not die_with_parent(int(parent)):
            return 1
    if args.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(args.priority, 98)))
        except OSError as e:
            print(f'netem_relay: warning: SCHED_FIFO {args.priority} refused ({e}): normal scheduling',
                  file=sys.stderr, flush=True)
    events = open(Path(args.events), 'a') if args.events else None
    try:
        relay = Relay(args.a, args.b, spec, events, args.seed)
    except OSError as e:
        print(f'netem_relay: error: {e}', file=sys.stderr)
        return 1

    def on_stop(signum: int, frame: FrameType | None) -> None:
        relay.stop = True

    def on_partition(signum: int, frame: FrameType | None) -> None:
        relay.trigger_partition()        # the handler runs in the loop's thread, between two of its steps

    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGUSR1, on_partition)
    print(f'netem_relay: {args.a} <-> {args.b}: {spec.describe()}', flush=True)
    relay.run()
    print(f'netem_relay: {json.dumps(relay.counts)}', flush=True)
    if events is not None:
        events.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
