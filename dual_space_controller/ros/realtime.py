"""Real-time process set-up that cannot take the machine: SCHED_FIFO with a CPU budget, CPU affinity, bounded stats.

No rclpy here (the experiment runner and the bench use it too). Linux only.

SCHED_FIFO and its budget
    A SCHED_FIFO thread runs until it blocks; one that spins (a loop that polls, a bug, a storm of events) takes its
    CPU from every normal process, and two of them took both cores of this machine for 12 minutes (issue 9). So
    every process that raises its priority here also starts a :class:`CpuGuard`: a process of its own
    (:mod:`dual_space_controller.ros.cpu_guard`) one priority above the loop, on the same CPUs, that wakes every
    ``window`` s, reads the CPU time of the process's SCHED_FIFO threads and, when they used more than ``budget``
    of one core over that window, puts every thread of the process back under normal scheduling (SCHED_OTHER) for
    good and reports it (the node logs it and shows it on its status topic). The loops themselves block while
    they wait (see the plant's deadline loop); the guard is the second line, for what nobody foresaw (a Fast DDS
    thread that spun while a second realtime run started on the machine: README). It does not depend on the
    kernel's RT throttling
    (``sched_rt_runtime_us``), which only leaves 5 % to everyone else.

Affinity
    :func:`set_affinity` pins every thread of the process (middleware threads included) to a set of CPUs; threads
    created later inherit it. The experiment puts the loop's three nodes on the last CPU and everything else (the
    recorder, the runner) on the others, so that even a runaway realtime thread leaves a CPU to the rest.

Wake-up latency of the CPUs (PM QoS)
    An idle CPU of this virtual machine halts (cpuidle's ``haltpoll`` state), and waking it costs a trip through
    the hypervisor: every message that wakes a blocked loop and every deadline pays it. :class:`CpuLatency` holds
    a request on ``/dev/cpu_dma_latency`` (the kernel's PM QoS, what ``cyclictest`` and tuned's realtime profiles
    use) that the CPUs wake within N us; at 0 cpuidle keeps an idle CPU in its polling state (the kernel's idle
    loop, which gives way to any runnable thread at once: it cannot starve anything). The request lasts while
    the file is open and ends with the process, however it ends. Needs root; refused: a note, nothing else.

Bounded statistics
    :class:`Histogram` keeps a distribution of durations in 1 us bins up to a ceiling (plus an overflow count and the
    maximum): constant memory however long a node runs, percentiles exact to 1 us.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import subprocess
import sys
import threading
import time
from bisect import bisect_right
from collections.abc import Callable, Iterator, Sequence
from itertools import accumulate
from typing import Any

from dual_space_controller.ros.cpu_guard import demote

_PR_SET_TIMERSLACK = 29
_PR_SET_PDEATHSIG = 1


def _prctl(option: int, arg: int) -> bool:
    try:
        return int(ctypes.CDLL(None, use_errno=True).prctl(option, arg, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def thread_ids() -> list[int]:
    """The thread ids of this process."""
    return [int(t) for t in os.listdir('/proc/self/task')]


def set_affinity(cpus: Sequence[int]) -> list[int]:
    """Pin every thread of this process to ``cpus`` (empty: no change); returns the CPUs now allowed.

    Raises ValueError naming the CPUs when none of them exists on this machine.
    """
    if not cpus:
        return sorted(os.sched_getaffinity(0))
    allowed = set(cpus) & set(range(os.cpu_count() or 1))
    if not allowed:
        raise ValueError(f'realtime.cpus = {list(cpus)}: this machine has CPUs 0..{(os.cpu_count() or 1) - 1}')
    for tid in thread_ids():
        try:
            os.sched_setaffinity(tid, allowed)
        except OSError:   # a thread that ended meanwhile
            pass
    return sorted(allowed)


@contextlib.contextmanager
def pinned(cpus: Sequence[int], nice: int | None = None) -> Iterator[None]:
    """Every thread of this process on ``cpus`` (and at ``nice``) inside the block; the previous ones after it.

    The affinity and nice value are the process's own: a runner that set them for one run and kept them would hand
    them to the next run in the same process (its children inherit them, and the next run's CPU layout is read
    from them). Empty ``cpus`` and None ``nice``: no change.
    """
    before = os.sched_getaffinity(0)
    nice_before = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        if cpus:
            for tid in thread_ids():
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(tid, set(cpus))
        if nice is not None:
            set_nice(nice)
        yield
    finally:
        if cpus:
            for tid in thread_ids():
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(tid, before)
        if nice is not None:
            set_nice(nice_before)


def set_nice(value: int) -> None:
    """The nice value of every thread of this process (Linux schedules threads; threads made later inherit it)."""
    for tid in thread_ids():
        try:
            os.setpriority(os.PRIO_PROCESS, tid, value)
        except OSError:
            pass


def set_fifo(priority: int) -> str | None:
    """SCHED_FIFO ``priority`` for every thread of this process; None, or the reason it was refused.

    Fast DDS's threads too, its flow-controller sender (``dds.asyn.*``) included, although that thread polls and
    can livelock the loop thread at the same priority on the same CPU (README, "A Fast DDS thread that polls"):
    one priority lower, or on the other CPU, it fell behind with what it sends and a slow subscriber lost
    messages (the fault suite's stranger_publisher case); under SCHED_RR at the same priority (tried 2026-12-21)
    a recurring spin stalled the loop one time slice (100 ms) after another without the guard tripping. The CPU
    guard bounds the livelock.
    """
    try:
        for tid in thread_ids():
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            except ProcessLookupError:   # a thread that ended meanwhile
                pass
    except (OSError, AttributeError) as e:
        set_normal()
        return str(e)
    _prctl(_PR_SET_TIMERSLACK, 1)
    return None


def set_normal() -> None:
    """Normal scheduling (SCHED_OTHER) for every thread of this process (what the CPU guard does to a runaway)."""
    demote(os.getpid())


def die_with_parent(parent_pid: int) -> bool:
    """Ask the kernel to send SIGTERM when the parent ends (PR_SET_PDEATHSIG); False if it already has.

    Call early in a child process; ``parent_pid`` is the pid the parent gave it (an environment variable), so a
    parent that died before the call is noticed (the child was re-parented already).
    """
    _prctl(_PR_SET_PDEATHSIG, 15)
    return os.getppid() == parent_pid


class CpuGuard:
    """Demotes this process to normal scheduling when it uses more than ``budget`` of a core (see the module).

    The guard is a process of its own (:mod:`dual_space_controller.ros.cpu_guard`, SCHED_FIFO ``priority``, above
    the loop's, on this process's CPUs): a guard *thread* needs this process's GIL, which a thread blocked inside a
    C call holds while another spins. A reader thread here takes its reports: ``peak_share``, and on a trip
    ``tripped`` and ``on_trip(text)`` (called once, from that thread, after the demotion).
    """

    def __init__(self, budget: float, window: float, priority: int, on_trip: Callable[[str], None]) -> None:
        self.budget = budget
        self.window = window
        self.priority = min(priority, 99)
        self.on_trip = on_trip
        self.tripped: str | None = None
        self.peak_share = 0.0
        self._proc: subprocess.Popen[str] | None = None
        self._thread = threading.Thread(target=self._read, name='dsc-cpu-guard', daemon=True)

    def start(self) -> None:
        """Start the guard process and the thread that reads it."""
        self._proc = subprocess.Popen(
            [sys.executable, '-m', 'dual_space_controller.ros.cpu_guard', str(os.getpid()), repr(self.budget),
             repr(self.window), str(self.priority)],
            stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, close_fds=True)
        # SCHED_FIFO from its first instruction: a guard still starting Python under normal scheduling would wait
        # behind the very loop it guards. It says 'ready' once it has read the first CPU time.
        with contextlib.suppress(OSError):
            os.sched_setscheduler(self._proc.pid, os.SCHED_FIFO, os.sched_param(self.priority))
        assert self._proc.stdout is not None
        self._proc.stdout.readline()
        self._thread.start()

    def stop(self) -> None:
        """Stop the guard process (returns at once)."""
        if self._proc is not None and self._proc.poll() is None:
            with contextlib.suppress(OSError):
                self._proc.terminate()

    def _read(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        for line in proc.stdout:
            kind, _, value = line.rstrip('\n').partition(' ')
            if kind == 'share':
                with contextlib.suppress(ValueError):
                    self.peak_share = max(self.peak_share, float(value))
            elif kind == 'trip':
                self.tripped = value
                self.on_trip(value)
        with contextlib.suppress(Exception):
            proc.wait(timeout=5.0)


#: The kernel's PM QoS device for the CPUs' wake-up latency (an int32, us; the lowest open request wins).
CPU_LATENCY_DEVICE = '/dev/cpu_dma_latency'


class CpuLatency:
    """A PM QoS request that every CPU wakes within ``us`` microseconds, held from :meth:`open` to :meth:`close`.

    ``us < 0``: no request. ``refused``: why the request could not be made (no such device, not root), else None.
    A context manager; closing twice is harmless.
    """

    def __init__(self, us: int, device: str = CPU_LATENCY_DEVICE) -> None:
        self.us = int(us)
        self.device = device
        self.refused: str | None = None
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """The request is in force."""
        return self._fd is not None

    def open(self) -> CpuLatency:
        """Make the request (if ``us >= 0`` and not held yet)."""
        if self.us < 0 or self._fd is not None:
            return self
        fd = -1
        try:
            fd = os.open(self.device, os.O_WRONLY | os.O_CLOEXEC)
            os.write(fd, self.us.to_bytes(4, sys.byteorder, signed=True))
        except OSError as e:
            if fd >= 0:
                os.close(fd)
            self.refused = f'{self.device}: {e.strerror}'
            return self
        self._fd = fd
        return self

    def close(self) -> None:
        """End the request."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def __enter__(self) -> CpuLatency:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: what was asked and whether it holds."""
        return {'requested_us': self.us, 'held': self.held, 'refused': self.refused}


def current_cpu_latency(device: str = CPU_LATENCY_DEVICE) -> int | None:
    """The CPUs' wake-up latency limit in force (us; the lowest request), or None when it cannot be read."""
    try:
        fd = os.open(device, os.O_RDONLY)
    except OSError:
        return None
    try:
        return int.from_bytes(os.read(fd, 4), sys.byteorder, signed=True)
    finally:
        os.close(fd)


class RealtimeSetup:
    """What :func:`enter_realtime` did: priority and CPUs granted, the guard (None without SCHED_FIFO)."""

    def __init__(self) -> None:
        self.priority = 0
        self.cpus: list[int] = []
        self.refused: str | None = None
        self.guard: CpuGuard | None = None
        self.latency = CpuLatency(-1)

    def stop(self) -> None:
        """Stop the guard and end the wake-up latency request (the process keeps its scheduling)."""
        if self.guard is not None:
            self.guard.stop()
        self.latency.close()

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for stats files)."""
        g = self.guard
        return {'priority': self.priority, 'cpus': self.cpus, 'refused': self.refused,
                'cpu_latency': self.latency.as_dict(), 'guard_tripped': None if g is None else g.tripped,
                'peak_cpu_share': None if g is None else round(g.peak_share, 4)}


def enter_realtime(priority: int, cpus: Sequence[int], budget: float, window: float,
                   on_trip: Callable[[str], None]) -> RealtimeSetup:
    """Affinity, then SCHED_FIFO ``priority`` (0: none) with a :class:`CpuGuard` of ``budget`` (share of a core).

    Raises ValueError for CPUs that do not exist; a refused SCHED_FIFO (no CAP_SYS_NICE) is reported in
    ``refused`` and the process stays under normal scheduling.
    """
    setup = RealtimeSetup()
    setup.cpus = set_affinity(cpus)
    if priority <= 0:
        return setup
    reason = set_fifo(priority)
    if reason is not None:
        setup.refused = reason
        return setup
    setup.priority = priority
    setup.guard = CpuGuard(budget, window, priority + 1, on_trip)
    setup.guard.start()
    return setup


def enter_for_node(values: Any, logger: Any) -> RealtimeSetup:
    """:func:`enter_realtime` from a node's ``realtime.*`` parameters, logging what was granted or refused.

    Raises ConfigError naming ``realtime.cpus`` for CPUs this machine does not have.
    """
    from dual_space_controller.core.errors import ConfigError

    try:
        rt = enter_realtime(int(values['realtime.priority']), list(values['realtime.cpus']),
                            float(values['realtime.cpu_budget']), float(values['realtime.budget_window']),
                            lambda text: logger.error(text))
    except ValueError as e:
        raise ConfigError('realtime.cpus', list(values['realtime.cpus']), str(e)) from None
    rt.latency = CpuLatency(int(values['realtime.cpu_latency_us'])).open()
    if rt.latency.refused:
        logger.warning(f"realtime.cpu_latency_us = {rt.latency.us}: not requested ({rt.latency.refused})")
    elif rt.latency.held:
        logger.info(f'CPU wake-up latency limited to {rt.latency.us} us while the node runs (PM QoS)')
    if rt.refused:
        logger.warning(f"realtime.priority = {values['realtime.priority']}: SCHED_FIFO refused ({rt.refused}); "
                       'normal scheduling')
    elif rt.priority:
        logger.info(f"SCHED_FIFO priority {rt.priority} on CPUs {rt.cpus}, CPU budget "
                    f"{100 * float(values['realtime.cpu_budget']):.0f} %")
    return rt


def sleep_until(deadline_ns: int) -> None:
    """Block (never spin) until ``time.monotonic_ns() >= deadline_ns``."""
    remaining = deadline_ns - time.monotonic_ns()
    if remaining > 0:
        time.sleep(remaining * 1e-9)


class Histogram:
    """Durations (ns) in 1 us bins up to ``ceiling_ns``, plus overflow count and maximum: constant memory.

    The bins are counted twice, per 1 us and per :data:`BLOCK` us, so a percentile reads ~100 block counts and one
    block instead of every bin: a node's status asks for percentiles from inside its realtime loop, and a cumulative
    sum over the 100,000 bins of a 100 ms ceiling took ~1 ms there (a missed period).
    """

    BLOCK = 1000

    def __init__(self, ceiling_ns: int = 100_000_000) -> None:
        n = ceiling_ns // 1000 + 1
        # Python lists, not numpy arrays: an add is on every hop of every message, and a list item's increment
        # costs a fraction of a numpy scalar's (the adds were ~10 % of an in-process lockstep step)
        self.bins = [0] * n
        self.blocks = [0] * -(-n // self.BLOCK)
        self.count = 0
        self.overflow = 0
        self.max_ns = 0
        self.sum_ns = 0

    def add(self, ns: int) -> None:
        """One duration (ns; negative values count as 0)."""
        ns = int(ns) if ns > 0 else 0
        i = ns // 1000
        if i < len(self.bins):
            self.bins[i] += 1
            self.blocks[i // self.BLOCK] += 1
        else:
            self.overflow += 1
        self.count += 1
        self.sum_ns += ns
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile(self, q: float) -> float | None:
        """The q-th percentile in ms (bin centre; the maximum for the overflow), None when empty."""
        if not self.count:
            return None
        rank = q / 100.0 * (self.count - 1)
        cb = list(accumulate(self.blocks))
        b = bisect_right(cb, rank)
        if b >= len(self.blocks):
            return self.max_ns * 1e-6
        before = cb[b - 1] if b else 0
        lo = b * self.BLOCK
        i = lo + bisect_right(list(accumulate(self.bins[lo:lo + self.BLOCK])), rank - before)
        return min((i + 0.5) * 1e-3, self.max_ns * 1e-6)

    def summary(self) -> list[float | None]:
        """``[median, p99, mean]`` in ms (the hops of the nodes' statistics; means add up along a path)."""
        return [self.percentile(50), self.percentile(99), self.sum_ns / self.count * 1e-6 if self.count else None]

    def share_above(self, ns: int) -> float | None:
        """Share of the durations above ``ns``."""
        if not self.count:
            return None
        i = ns // 1000 + 1
        if i >= len(self.bins):
            return self.overflow / self.count
        b = -(-i // self.BLOCK)                       # first whole block at or after bin i
        head = sum(self.bins[i:min(b * self.BLOCK, len(self.bins))])
        return float((head + sum(self.blocks[b:]) + self.overflow) / self.count)


def summaries(**hops: Histogram) -> dict[str, list[float | None]]:
    """``{name: [median, p99, mean] ms}`` of the named histograms (a node's ``hops_ms`` in its stats file)."""
    return {name: h.summary() for name, h in hops.items()}


def record_arrival(transport: Histogram, wait: Histogram, info: Any, taken_ns: int) -> None:
    """A message's two hops into a node, system clock (one machine): ``transport`` and ``wait``.

    ``transport``: the publisher's ``source_timestamp`` to this process's middleware (``received_timestamp``);
    ``wait``: on to ``taken_ns``, when the node's loop took it. Nothing when rmw gave no timestamps.
    """
    rcv, src = int(info.get('received_timestamp') or 0), int(info.get('source_timestamp') or 0)
    if rcv and src:
        transport.add(rcv - src)
        wait.add(taken_ns - rcv)


#: Late periods and answers a :class:`LoopStats` lists with their times (``events``; the counts go on beyond it).
EVENT_CAP = 5000
#: A period is listed when its deadline's action started this late (ns), an answer when it took this long.
EVENT_LATE_NS = 200_000
EVENT_ANSWER_NS = 700_000


class LoopStats:
    """A deadline loop's statistics in constant memory: lateness, skipped periods, latency (ns histograms).

    ``events`` lists the first :data:`EVENT_CAP` late periods and late answers with their monotonic times, so a
    trace of the machine can say what ran instead (``bench/trace_realtime.py``): ``['deadline', k, late_ns,
    deadline_ns]`` (whole periods skipped included in late_ns), ``['answer', k, latency_ns, published_ns]`` (the
    state's publication).
    """

    def __init__(self, late_threshold_ns: int) -> None:
        self.late_threshold_ns = late_threshold_ns
        self.periods = 0             #: deadlines handled (steps published)
        self.skipped = 0             #: periods integrated without publishing (loop more than a period late)
        self.late = 0                #: periods whose step started later than the threshold
        self.missing_commands = 0    #: deadlines at which the previous state had no command yet
        self.late_answers = 0        #: answers (latency probe) that arrived after the next deadline
        self.lateness = Histogram()
        self.latency = Histogram()
        self.events: list[list[Any]] = []

    def deadline(self, k: int, deadline_ns: int, now_ns: int, behind: int, period_ns: int) -> None:
        """The action of period ``k`` (due at ``deadline_ns``) started at ``now_ns``, ``behind`` periods late."""
        self.skipped += behind
        late = now_ns - deadline_ns - behind * period_ns
        self.lateness.add(late)
        if late > self.late_threshold_ns:
            self.late += 1
        if now_ns - deadline_ns > EVENT_LATE_NS and len(self.events) < EVENT_CAP:
            self.events.append(['deadline', k, now_ns - deadline_ns, deadline_ns])

    def answer(self, k: int, latency_ns: int, late: bool, published_ns: int) -> None:
        """The answer to period ``k``'s state took ``latency_ns``.

        ``late``: it came after the next deadline; ``published_ns``: the state's publication (monotonic).
        """
        self.latency.add(latency_ns)
        self.late_answers += late
        if latency_ns > EVENT_ANSWER_NS and len(self.events) < EVENT_CAP:
            self.events.append(['answer', k, latency_ns, published_ns])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (times in ms)."""
        scheduled = self.periods + self.skipped
        missed = self.late + self.skipped
        lat, late = self.latency, self.lateness
        return {
            'periods': self.periods, 'skipped_periods': self.skipped, 'late_periods': self.late,
            'late_threshold_ms': self.late_threshold_ns * 1e-6,
            'missed_share': missed / scheduled if scheduled else None,
            'missing_commands': self.missing_commands,
            'missing_command_share': self.missing_commands / self.periods if self.periods else None,
            'late_answers': self.late_answers,
            'late_answer_share': self.late_answers / lat.count if lat.count else None,
            'latency_samples': lat.count,
            'latency_median_ms': lat.percentile(50), 'latency_p99_ms': lat.percentile(99),
            'latency_p999_ms': lat.percentile(99.9),
            'latency_max_ms': lat.max_ns * 1e-6 if lat.count else None,
            'latency_over_period_share': lat.share_above(1_000_000),
            'lateness_median_ms': late.percentile(50), 'lateness_p99_ms': late.percentile(99),
            'lateness_max_ms': late.max_ns * 1e-6 if late.count else None,
            'events': self.events,
        }
