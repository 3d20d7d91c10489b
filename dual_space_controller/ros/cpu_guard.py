"""The CPU guard of a realtime process, as a process of its own: ``python -m dual_space_controller.ros.cpu_guard``.

Usage (started by :class:`dual_space_controller.ros.realtime.CpuGuard`, not by hand)::

    python -m dual_space_controller.ros.cpu_guard PID BUDGET WINDOW PRIORITY

Every ``WINDOW`` s it reads the CPU time of the threads of process ``PID`` that run under SCHED_FIFO (or
SCHED_RR): the process's CPU-time clock, and each thread's ``/proc/PID/task/TID/schedstat`` only when that is above
the budget (a thread under normal scheduling cannot starve the machine). It prints ``ready`` once, then ``share
S`` whenever S, the share of one core those threads used over the window, is a new peak; when ``S > BUDGET`` it
puts every thread of ``PID`` back under normal scheduling (SCHED_OTHER), prints ``trip TEXT`` and exits.
It runs at SCHED_FIFO ``PRIORITY`` (one above the guarded loop) on the CPUs it inherited (the guarded
process's), so it runs while that process spins; it only sleeps and reads ``/proc``.

Why a process and not a thread: a guard thread of the guarded Python process needs its GIL, and a thread that
holds the GIL inside a C call (rclpy's ``publish`` does) while another thread spins starves it. Measured
(2026-12-20, ``experiment --mode realtime`` while a second realtime ``experiment`` on another ROS_DOMAIN_ID
started): the plant's main thread waited inside ``Publisher.publish`` holding the GIL while a Fast DDS thread of
the same process spun at SCHED_FIFO for 35 minutes; the guard thread never ran, and the second run's plant on the
same CPU never got it (it could not even die of SIGKILL).

It ends with the guarded process (PR_SET_PDEATHSIG SIGKILL, and it exits when ``PID`` is gone), or on SIGTERM.
No rclpy, no numpy: it starts in a few tens of ms.
"""

from __future__ import annotations

import ctypes
import os
import sys
import time

_PR_SET_PDEATHSIG = 1
_REALTIME_POLICIES = (os.SCHED_FIFO, os.SCHED_RR)


class ThreadClocks:
    """The CPU time of each thread of process ``pid``, read through files kept open.

    The guard runs above the loop it guards, on its CPU, so every pass is time that loop waits. Opening
    ``/proc/PID/task/TID/schedstat`` anew for each thread made a pass of a node process (~20 threads) cost
    0.35-0.73 ms of that CPU once a window -- a plant late by as much, a command missing at its deadline (measured
    2026-12-21, README); one ``listdir`` and one ``pread`` per thread of a file kept open cost ~35 us.
    """

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self._fds: dict[int, int] = {}

    def read(self) -> dict[int, tuple[int, bool]] | None:
        """Each thread: (CPU time so far in ns, whether it runs under SCHED_FIFO or SCHED_RR now).

        None once the process is gone.
        """
        try:
            names = os.listdir(f'/proc/{self.pid}/task')
        except OSError:
            self.close()
            return None
        out: dict[int, tuple[int, bool]] = {}
        fds = self._fds
        for name in names:
            tid = int(name)
            try:
                fd = fds.get(tid)
                if fd is None:
                    fd = fds[tid] = os.open(f'/proc/{self.pid}/task/{tid}/schedstat', os.O_RDONLY | os.O_CLOEXEC)
                ns = int(os.pread(fd, 64, 0).split()[0])
                out[tid] = (ns, os.sched_getscheduler(tid) in _REALTIME_POLICIES)
            except (OSError, ValueError, IndexError):   # a thread that ended meanwhile
                pass
        for tid in [t for t in fds if t not in out]:   # ended (or its tid reused: opened anew next time)
            os.close(fds.pop(tid))
        return out

    def close(self) -> None:
        """Close the files."""
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()


def thread_cpu_ns(pid: int) -> dict[int, tuple[int, bool]] | None:
    """Each thread of ``pid``: (CPU time so far in ns, whether it runs under SCHED_FIFO or SCHED_RR now).

    None once the process is gone. One reading (:class:`ThreadClocks` keeps its files for the next).
    """
    clocks = ThreadClocks(pid)
    try:
        return clocks.read()
    finally:
        clocks.close()


def demote(pid: int) -> int:
    """SCHED_OTHER for every SCHED_FIFO/RR thread of ``pid``; how many were demoted."""
    n = 0
    try:
        tids = [int(t) for t in os.listdir(f'/proc/{pid}/task')]
    except OSError:
        return 0
    for tid in tids:
        try:
            if os.sched_getscheduler(tid) in _REALTIME_POLICIES:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                n += 1
        except OSError:   # a thread that ended meanwhile
            continue
    return n


def process_cpu_ns(pid: int) -> int | None:
    """The CPU time of all threads of ``pid`` together (ns); None once it is gone.

    Its process CPU-time clock (what ``clock_getcpuclockid`` gives: ``(~pid << 3) | CPUCLOCK_SCHED``): one system
    call.
    """
    try:
        return time.clock_gettime_ns(((~pid) << 3) | 2)
    except OSError:
        return None


def _fifo_share(cpu: dict[int, tuple[int, bool]], cpu0: dict[int, tuple[int, bool]], wall0: int, wall: int) -> float:
    """The share of a core the threads now under SCHED_FIFO/RR used between two readings.

    ``cpu0`` at ``wall0`` to ``cpu`` at ``wall`` (ns); a thread new since then: all of its time.
    """
    return sum(ns - cpu0.get(tid, (0, False))[0] for tid, (ns, rt) in cpu.items() if rt) / max(1, wall - wall0)


def guard(pid: int, budget: float, window: float) -> str | None:
    """Watch ``pid`` until it exceeds ``budget`` (then demote it and return the text) or ends (None).

    Each window reads the whole process's CPU time (:func:`process_cpu_ns`, ~1 us); only when that share is above
    the budget -- its SCHED_FIFO threads' share cannot be above it otherwise -- does it read each thread
    (:class:`ThreadClocks`): every thread under SCHED_FIFO/RR, as in a node, trips at once; else the threads'
    readings are the start of the next window, which then counts the SCHED_FIFO threads alone. The per-thread
    pass of every window cost its loop 0.18-0.31 ms of the CPU once a second (measured 2026-12-21, README).
    """
    def say(line: str) -> None:
        print(line, flush=True)

    clocks = ThreadClocks(pid)
    total0, wall0 = process_cpu_ns(pid), time.monotonic_ns()
    threads0: tuple[dict[int, tuple[int, bool]], int] | None = None    # per-thread readings (ns) and when
    say('ready')
    peak = -1.0
    while total0 is not None:
        time.sleep(window)
        total, wall = process_cpu_ns(pid), time.monotonic_ns()
        if total is None:
            return None
        # all threads together: the SCHED_FIFO ones cannot have used more
        share = (total - total0) / max(1, wall - wall0)
        total0, wall0 = total, wall
        if share <= budget:
            threads0 = None
        else:
            cpu = clocks.read()
            if cpu is None:
                return None
            last, threads0 = threads0, (cpu, wall)
            if not all(rt for _, rt in cpu.values()):   # count the SCHED_FIFO threads alone, from the next window
                if last is None:
                    continue
                share = _fifo_share(cpu, *last, wall)
        if share > peak:   # only a new peak: each line wakes a thread of the guarded process
            peak = share
            say(f'share {share:.4f}')
        if share > budget:
            demote(pid)
            text = (f'SCHED_FIFO dropped: its SCHED_FIFO threads used {100 * share:.0f} % of a core over '
                    f'{window:g} s (> realtime.cpu_budget = {100 * budget:.0f} %); normal scheduling from now on')
            say(f'trip {text}')
            return text
    return None


def main(argv: list[str] | None = None) -> int:
    """Guard the process named on the command line (see the module); 0, or 2 for a bad command line."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 4:
        print('usage: python -m dual_space_controller.ros.cpu_guard PID BUDGET WINDOW PRIORITY', file=sys.stderr)
        return 2
    pid, budget, window, priority = int(args[0]), float(args[1]), float(args[2]), int(args[3])
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, 9, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != pid:          # the guarded process is gone already
        return 0
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(priority, 99)))
    except OSError:
        pass
    try:
        guard(pid, budget, window)
    except (KeyboardInterrupt, BrokenPipeError):
        pass
    return 0


if __name__ == '__main__':
    sys.exit(main())
