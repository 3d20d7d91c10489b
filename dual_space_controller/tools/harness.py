"""The graph harness: the processes of one run, started, supervised and stopped so that none outlives it.

Every tool that runs the graph as processes (``experiment``, the fault suite, the benchmarks) starts its children
here. What it guarantees (issue 10):

* **Children end with the run, whatever kills it.** Each child gets ``DSC_PARENT_PID`` and asks the kernel for
  SIGTERM when the runner dies (PR_SET_PDEATHSIG, in :func:`dual_space_controller.ros.process.run_node`); a child
  whose runner is already gone does not start. Each also has its own ``max_wall_time`` (set by the runner from
  the run's time limit), so even a starved runner's run ends. Children run in their own session, so a Ctrl-C
  at the terminal reaches the runner only, which then stops them in order.
* **Stopping escalates in bounded time**: SIGINT, then SIGTERM after ``timeout`` s, then SIGKILL
  (:meth:`Child.stop`); :func:`stop_all` stops the loop's nodes before the recorder, so the recorder sees their
  last messages and closes a complete bag.
* **Supervision cannot be starved**: :func:`supervise` blocks in short sleeps (never polls in a loop) and may
  run under SCHED_FIFO above the nodes (``priority``); it also watches each child's CPU time (its CPU-time clock) and
  puts a child that uses more than ``cpu_limit`` of a core at SCHED_FIFO back under normal scheduling (the
  outer line behind each node's own CPU guard, see :mod:`dual_space_controller.ros.realtime`).
* **Signals**: :class:`Interruption` turns SIGINT/SIGTERM of the runner into a flag that the supervision loop
  checks, so the runner stops its children, keeps what they recorded and reports it (exit status 130).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

from dual_space_controller.ros.cpu_guard import demote, process_cpu_ns
from dual_space_controller.tools.dds_profile import default_profile_file
from dual_space_controller.tools.hosts import NetnsHosts, host_of

#: Seconds to wait after SIGINT, then after SIGTERM, before the next signal.
STOP_TIMEOUT = 5.0
#: Environment variable of the runner's pid (see :func:`dual_space_controller.ros.process.run_node`).
PARENT_PID_ENV = 'DSC_PARENT_PID'


@dataclass
class ChildSpec:
    """A process of the run: a name (log file ``<name>.log``), its argv, and how to schedule it."""

    name: str
    argv: list[str]
    subscribes: bool = False    #: subscribes to the loop topics (the nodes wait for it)
    node: str = ''              #: its fully qualified ROS node name, when it subscribes (e.g. /recorder)
    nice: int | None = None     #: nice value set right after the start (before the child makes its threads)
    cpus: Sequence[int] = ()    #: CPU affinity set likewise (empty: no change)
    #: a recorder's parameters: the composed layout runs it in the controller's process instead (graph.node_specs)
    recorder: Mapping[str, Any] | None = None


@dataclass
class Child:
    """A running child process."""

    spec: ChildSpec
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    signals: list[str] = field(default_factory=list)
    demoted: str | None = None          #: set when the harness took SCHED_FIFO away (see :func:`supervise`)
    _cpu: tuple[float, float] | None = None   # (CPU s, monotonic s) at the last look

    @property
    def name(self) -> str:
        """The child's name."""
        return self.spec.name

    def stop(self, timeout: float = STOP_TIMEOUT) -> int:
        """SIGINT, then SIGTERM, then SIGKILL (each after ``timeout`` s); the exit status."""
        for sig, name in ((signal.SIGINT, 'SIGINT'), (signal.SIGTERM, 'SIGTERM'), (signal.SIGKILL, 'SIGKILL')):
            if self.proc.poll() is not None:
                break
            self.signals.append(name)
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                continue
        rc = self.proc.wait()
        self.log.close()
        return rc


def child_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a child: loopback-only DDS, the Fast DDS profile, the package, this runner's pid.

    Loopback-only always; the package's Fast DDS profile (:mod:`~dual_space_controller.tools.dds_profile`)
    unless the environment names one.
    """
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if not env.get('FASTRTPS_DEFAULT_PROFILES_FILE') and not env.get('FASTDDS_DEFAULT_PROFILES_FILE'):
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(default_profile_file())    # 10 ms heartbeats (dds_profile)
    env['PYTHONUNBUFFERED'] = '1'
    env[PARENT_PID_ENV] = str(os.getpid())
    root = str(Path(__file__).resolve().parents[2])
    paths = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    if root not in paths:
        env['PYTHONPATH'] = os.pathsep.join([root, *paths])
    prefixes = [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    if sys.prefix not in prefixes:     # the pip-installed ROS 2 message packages (ament index) live here
        env['AMENT_PREFIX_PATH'] = os.pathsep.join([*prefixes, sys.prefix])
    return env


#: Held (``flock``) by the runner of a realtime graph for as long as it runs: realtime graphs do not share a
#: machine. Measured (2026-12-20, two ``experiment --mode realtime`` started 25 s apart on different
#: ROS_DOMAIN_IDs): the second graph's start livelocked the first graph's plant (Fast DDS's sender thread polling
#: at the loop's priority, README) until its CPU guard demoted it; and the two graphs' plants share the loop's CPU
#: and their recorders the other, so both runs lose periods and recorded messages.
REALTIME_LOCK = Path(tempfile.gettempdir()) / 'dsc-realtime-graph.lock'
#: How long a realtime run waits for another one on the machine to end (s).
REALTIME_WAIT = 900.0


@contextlib.contextmanager
def one_realtime_graph(say: Callable[[str], None], wait: float = REALTIME_WAIT) -> Iterator[None]:
    """Hold the machine's realtime lock (:data:`REALTIME_LOCK`) inside the block; wait for it if another run has it.

    Raises RuntimeError naming the holder after ``wait`` s. The kernel releases the lock when its holder exits,
    however it ends (SIGKILL included).
    """
    fd = os.open(REALTIME_LOCK, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        deadline = time.monotonic() + wait
        told = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                holder = os.pread(fd, 32, 0).decode(errors='replace').strip() or '?'
                if time.monotonic() > deadline:
                    raise RuntimeError(f'another realtime run (pid {holder}) has held {REALTIME_LOCK} for more '
                                       f'than {wait:g} s: realtime runs do not share a machine (README)') from None
                if not told:
                    say(f'waiting for the realtime run of pid {holder} to end: realtime graphs do not share a '
                        'machine (README, "One realtime graph per machine")')
                    told = True
                time.sleep(0.5)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f'{os.getpid()}\n'.encode(), 0)
        yield
    finally:
        os.close(fd)


def start_child(spec: ChildSpec, run_dir: Path, env: Mapping[str, str], hosts: NetnsHosts | None = None) -> Child:
    """Start one child (own session) with stdout and stderr into ``run_dir/<name>.log``.

    ``hosts``: the run's network namespaces; the child runs inside its host's (``ip netns exec``, which execs
    the child: the pid is the child's own) with that namespace's DDS environment (:meth:`NetnsHosts.env`).
    """
    log = open(run_dir / f'{spec.name}.log', 'wb')
    environment = dict(env)
    environment[PARENT_PID_ENV] = str(os.getpid())
    argv = spec.argv
    if hosts is not None:
        host = host_of(spec.name)
        argv, environment = hosts.argv(host, argv), hosts.env(environment)
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=environment, start_new_session=True)
    # the child is still starting Python: its middleware threads, made later, inherit these
    if spec.nice is not None:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, proc.pid, spec.nice)
    if spec.cpus:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(proc.pid, set(spec.cpus) & set(range(os.cpu_count() or 1)))
    return Child(spec, proc, log)


#: Where Fast DDS keeps its shared-memory segments, and the name of a participant's own one (random, never reused).
SHM_DIR = Path('/dev/shm')
_PARTICIPANT_SEGMENT = re.compile(r'fastrtps_[0-9a-f]{16}')


def remove_stale_segments(directory: Path = SHM_DIR) -> int:
    """Remove the shared-memory segments of Fast DDS participants that are gone; how many.

    A process that could not close its participant (SIGKILL, a crash: the fault suite kills nodes on purpose, a
    stop escalates to SIGKILL) leaves its segment, ~0.5 MB, and its lock file in ``/dev/shm``, and nothing reuses
    them (the name is random). Each live user of a segment holds a ``flock`` on its ``NAME_el`` file, so a lock
    this process can take means nobody uses the segment any more (the test ``fastdds shm clean`` makes). The
    ports' segments (``fastrtps_portN``) are left alone: their names are reused by the next participant on the
    port, which may be opening one right now.
    """
    n = 0
    for el in sorted(directory.glob('fastrtps_*_el')):
        name = el.name[:-len('_el')]
        if not _PARTICIPANT_SEGMENT.fullmatch(name):
            continue
        try:
            fd = os.open(el, os.O_RDONLY | os.O_CLOEXEC)
        except OSError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:          # a live participant holds it
                continue
            for f in (directory / name, el):
                with contextlib.suppress(FileNotFoundError):
                    f.unlink()
            n += 1
        finally:
            os.close(fd)
    return n


def stop_all(children: Sequence[Child], timeout: float = STOP_TIMEOUT) -> dict[str, int]:
    """Stop every child: the ones that do not subscribe (the loop's nodes) first, then the recorders.

    Then the shared-memory segments of participants that are gone are removed (:func:`remove_stale_segments`:
    those of a child that needed SIGKILL, or that a node killed in a fault case left).
    """
    order = [c for c in children if not c.spec.subscribes] + [c for c in children if c.spec.subscribes]
    statuses = {c.name: c.stop(timeout) for c in order}
    remove_stale_segments()
    return statuses


class Interruption:
    """SIGINT/SIGTERM of this process as a flag (``signal``: the first one's name), restored on exit."""

    def __init__(self) -> None:
        self.signal: str | None = None
        self._old: dict[int, object] = {}

    def __enter__(self) -> Interruption:
        def on_signal(signum: int, frame: FrameType | None) -> None:
            if self.signal is None:
                self.signal = signal.Signals(signum).name
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)   # type: ignore[arg-type]


#: The runner's CPU guard under SCHED_FIFO (:func:`fifo`): share of a core over :data:`RUNNER_GUARD_WINDOW` s.
#: The supervision loop sleeps between short looks; more than this is a runaway.
RUNNER_CPU_BUDGET = 0.5
RUNNER_GUARD_WINDOW = 1.0


@contextlib.contextmanager
def fifo(priority: int, on_trip: Callable[[str], None] | None = None) -> Iterator[bool]:
    """SCHED_FIFO ``priority`` for the calling thread while inside (True if granted); normal scheduling after.

    With its own CPU guard (:class:`~dual_space_controller.ros.realtime.CpuGuard`, :data:`RUNNER_CPU_BUDGET`),
    like every SCHED_FIFO process of a run: measured 2026-12-20 (two realtime graphs overlapping on purpose), a
    runner at SCHED_FIFO 30 used 94 % of its CPU in ``Child.stop`` for minutes -- no system call in 4 s under
    strace, cause not found -- and the camera it waited for, on the same CPU, never ran to exit. ``on_trip(text)``
    (default: stderr) when the guard demotes this process.
    """
    from dual_space_controller.ros.realtime import CpuGuard

    granted = False
    guard = None
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(priority, 99)))
            granted = True
        except OSError:
            granted = False
    try:
        if granted:
            guard = CpuGuard(RUNNER_CPU_BUDGET, RUNNER_GUARD_WINDOW, priority + 1,
                             on_trip or (lambda text: print(f'runner: {text}', file=sys.stderr, flush=True)))
            guard.start()
        yield granted
    finally:
        if guard is not None:
            guard.stop()
        if granted:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _cpu_seconds(pid: int) -> float | None:
    ns = process_cpu_ns(pid)      # its process CPU-time clock: one system call (/proc/PID/stat: 30-50 us)
    return None if ns is None else ns * 1e-9


def watch_cpu(children: Sequence[Child], cpu_limit: float, window: float = 2.0) -> list[str]:
    """Demote a child that used more than ``cpu_limit`` of a core over the last ``window`` s (see the module).

    Reads at most one child's CPU time a call (the one whose window is over first in ``children``'s order).
    """
    out = []
    now = time.monotonic()
    for c in children:
        # The window first, and one child's CPU time a call: the runner calls this above the nodes, on the
        # controller's CPU, and reading every child's /proc/PID/stat each time made a call ~0.45 ms there (answers
        # late: README, realtime).
        if c.demoted or (c._cpu is not None and now - c._cpu[1] < window) or c.proc.poll() is not None:
            continue
        cpu = _cpu_seconds(c.proc.pid)
        if cpu is None:
            continue
        if c._cpu is not None:
            share = (cpu - c._cpu[0]) / (now - c._cpu[1])
            if share > cpu_limit and demote(c.proc.pid):
                c.demoted = (f'{c.name} used {100 * share:.0f} % of a core over {window:g} s under SCHED_FIFO: put '
                             'back to normal scheduling by the runner')
                out.append(c.demoted)
        c._cpu = (cpu, now)
        break
    return out


#: How often the runner looks at its children (s). In a realtime run it looks at SCHED_FIFO 30 on the controller's
#: CPU, and a look cost 0.14 ms of it (measured per wake, 2026-12-21): every 50 ms that was a delayed command now
#: and then; 0.2 s keeps a child's death, a signal or the time limit noticed within a fifth of a second.
SUPERVISE_POLL = 0.2


def supervise(children: Sequence[Child], main: Child, time_limit: float, interruption: Interruption | None,
              *, poll: float = SUPERVISE_POLL, cpu_limit: float = 0.97,
              between: Callable[[], None] | None = None) -> list[str]:
    """Wait until ``main`` ends, another child dies, ``time_limit`` s pass or a signal arrives; the problems.

    Blocks in sleeps of ``poll`` s (or in ``between()``, e.g. an executor's spin, when the runner also
    collects). Watches the children's CPU (:func:`watch_cpu`). Returns error texts (empty: ``main`` ended).
    """
    errors: list[str] = []
    limit = time.monotonic() + time_limit
    while True:
        if between is None:
            time.sleep(poll)
        else:
            between()
        errors += watch_cpu(children, cpu_limit, window=2.0)
        if main.proc.poll() is not None:
            return errors
        if interruption is not None and interruption.signal:
            return [*errors, f'interrupted ({interruption.signal})']
        dead = [c for c in children if c is not main and c.proc.poll() is not None]
        if dead:
            return [*errors, f'{dead[0].name} exited early with status {dead[0].proc.returncode}']
        if time.monotonic() > limit:
            return [*errors, f'{main.name} did not finish within {time_limit:.0f} s']
