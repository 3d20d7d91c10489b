"""Where the runs execute: a Dask distributed cluster, embedded (local processes) or existing (``--scheduler``).

There is one code path. Without ``--scheduler`` an embedded ``LocalCluster`` of worker processes (one thread
each, on 127.0.0.1, inheriting this process's environment) is started and stopped around the study; with it
the jobs go to an existing scheduler (``dask scheduler``; ``dask worker`` processes anywhere, with this package
installed). A run whose worker dies is run again by the scheduler on another worker (up to the scheduler's
``distributed.scheduler.allowed-failures``, 3 by default; after that the run's row records the loss). Results
come back in job order whatever the order of completion, so the outputs do not depend on where the runs ran.

A scheduler address that does not answer is a one-line :class:`StudyError` within ``connect_timeout``: the
address is probed with a bounded identity request first, because ``distributed.Client`` waits forever on a
peer that accepts TCP connections but never speaks.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import shutil
import sys
import time
import uuid
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, TextIO

from dual_space_controller.core.errors import DscError
from dual_space_controller.tools.study.runs import Job, error_row, label_text, run_job_on_worker, worker_probe

#: distributed's Client and Future (distributed is only partly annotated; its objects are handled as Any)
Client = Any
Future = Any

#: seconds to reach a scheduler (or to wait for a storage) before it counts as unreachable
DEFAULT_CONNECT_TIMEOUT = 5.0
#: seconds between two looks at the cluster's workers while runs are pending
POLL_INTERVAL = 1.0
#: Dask settings of the embedded cluster (its workers get them) and of this client. Dask's defaults sample the
#: event loop every 20 ms, profile the task thread every 10 ms and poll memory every 100 ms: with them an idle
#: worker took 0.9 s of CPU per 20 s here (0.1 s with these), and the busy ones share the GIL with it. The
#: same settings suit external workers (README: DASK_DISTRIBUTED__... environment variables).
DASK_CONFIG: dict[str, Any] = {
    'distributed.worker.profile.enabled': False,
    'distributed.admin.tick.interval': '1s',
    'distributed.admin.system-monitor.interval': '5s',
    'distributed.worker.memory.monitor-interval': '1s',
}


def _distributed(module: str = 'distributed') -> Any:
    """Dask distributed, imported when a study runs (not when the CLI parses its options)."""
    import importlib

    return importlib.import_module(module)


def dask_environment() -> dict[str, str]:
    """:data:`DASK_CONFIG` as the environment variables that ``dask worker`` and ``dask scheduler`` read."""
    return {'DASK_' + k.upper().replace('.', '__').replace('-', '_'): str(v) for k, v in DASK_CONFIG.items()}


class StudyError(DscError):
    """A study cannot run: unreachable scheduler or storage, workers without this package, bad options."""


# ---------------------------------------------------------------------------------------------------------
# connecting


def probe_scheduler(address: str, timeout: float) -> dict[str, Any]:
    """Ask ``address`` who it is, within ``timeout`` s; a StudyError unless a Dask scheduler answers."""
    connect = _distributed('distributed.comm').connect

    async def identity() -> Any:
        comm = await connect(address, timeout=timeout)
        try:
            await comm.write({'op': 'identity', 'reply': True})
            return await comm.read()
        finally:
            await comm.close()

    try:
        # the outer bound catches a peer that accepts and never answers (connect's own timeout covers the rest)
        ident = asyncio.run(asyncio.wait_for(identity(), timeout + 0.5))
    except ValueError as e:   # a malformed address: distributed's parser says why
        raise StudyError(f'--scheduler {address!r}: {e}') from None
    except (TimeoutError, OSError) as e:   # refused, unknown host, silent peer
        why = str(e) or 'no answer'
        raise StudyError(f'cannot reach the Dask scheduler at {address} (--scheduler) within {timeout:g} s: '
                         f'{why}') from None
    kind = ident.get('type') if isinstance(ident, dict) else type(ident).__name__
    if kind != 'Scheduler':
        raise StudyError(f'{address} (--scheduler) is not a Dask scheduler (it answered as {kind})')
    return dict(ident)


@contextmanager
def open_client(scheduler: str | None = None, processes: int | None = None,
                connect_timeout: float = DEFAULT_CONNECT_TIMEOUT) -> Iterator[Client]:
    """A Dask client on an existing scheduler, or on an embedded local cluster of ``processes`` workers."""
    dd = _distributed()
    if not connect_timeout > 0:
        raise StudyError(f'--connect-timeout {connect_timeout}: must be > 0 (s)')
    with _distributed('dask').config.set(DASK_CONFIG):
        yield from _open_client(dd, scheduler, processes, connect_timeout)


def _open_client(dd: Any, scheduler: str | None, processes: int | None,
                 connect_timeout: float) -> Iterator[Client]:
    cluster = None
    if scheduler is not None:
        if processes is not None:
            raise StudyError('--processes sizes the embedded local cluster; with --scheduler the workers of that '
                             'cluster run the jobs')
        ident = probe_scheduler(scheduler, connect_timeout)
        if not ident.get('workers'):
            print(f'{scheduler} has no workers yet: the runs wait for some to join (dask worker {scheduler})',
                  file=sys.stderr, flush=True)
        # set as default: distributed.wait() finds its client there
        client = dd.Client(scheduler, timeout=connect_timeout, set_as_default=True)
    else:
        n = (os.cpu_count() or 1) if processes is None else processes
        if n < 1:
            raise StudyError(f'--processes {n}: must be >= 1')
        # loopback only, no dashboard (its HTTP port is a free one on 127.0.0.1), one thread per process
        cluster = dd.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host='127.0.0.1',
                                  dashboard_address='127.0.0.1:0', worker_dashboard_address='127.0.0.1:0',
                                  silence_logs=logging.ERROR)
        client = dd.Client(cluster, set_as_default=True)
    try:
        check_workers(client, scheduler or 'the local cluster')
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def check_workers(client: Client, where: str) -> None:
    """Every worker connected now can import this package (workers that join later are not checked)."""
    if not client.nthreads():
        return
    answers = client.run(worker_probe, on_error='return')
    bad = {w: a for w, a in answers.items() if isinstance(a, BaseException)}
    if bad:
        w, e = sorted(bad.items())[0]
        why = str(e.args[0] if isinstance(e.args[0] if e.args else None, BaseException) else e).splitlines()[0]
        raise StudyError(f'{len(bad)} of {len(answers)} Dask workers of {where} cannot import this package '
                         f'({w}: {why}); install dual_space_controller on every worker')


def add_cluster_options(ap: argparse.ArgumentParser) -> None:
    """``--scheduler``, ``--processes`` and ``--connect-timeout`` (shared by compare and sweep)."""
    g = ap.add_argument_group('where the runs execute (Dask distributed)')
    g.add_argument('--scheduler', default=None, metavar='ADDRESS',
                   help='address of a running Dask scheduler (tcp://host:8786); default: an embedded local '
                   'cluster of worker processes')
    g.add_argument('--processes', type=int, default=None, metavar='N',
                   help='worker processes of the embedded local cluster (default: one per core)')
    g.add_argument('--connect-timeout', type=float, default=DEFAULT_CONNECT_TIMEOUT, metavar='S',
                   help=f'seconds to reach the scheduler and the storage (default {DEFAULT_CONNECT_TIMEOUT:g})')


# ---------------------------------------------------------------------------------------------------------
# progress


class Progress:
    """Progress on a stream (stderr): one line rewritten in place on a terminal, else one line per event.

    ``describe(row)`` turns a finished run's row into a short text.
    """

    def __init__(self, describe: Callable[[Mapping[str, Any]], str], stream: TextIO | None = None, *,
                 tty: bool | None = None, prefix: str = '') -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.describe = describe
        self.prefix = prefix
        self.total = 0
        self.done = 0
        self.running = 0
        self.workers = 0
        self.last = ''
        self._t0 = time.monotonic()
        self._drawn = 0.0
        self._dirty = False
        self._active = False

    def start(self, total: int) -> None:
        """A batch of ``total`` runs begins."""
        self.total, self.done, self._t0, self._active = total, 0, time.monotonic(), True

    def finished(self, row: Mapping[str, Any]) -> None:
        """One run finished (or was given up)."""
        self.done += 1
        self.last = self.describe(row)
        if self.tty:
            self._draw(force=True)
        else:
            self._line(f'[{self.done}/{self.total}] {self.last}')

    def event(self, text: str) -> None:
        """Something worth a line of its own (a worker left, a study resumed...)."""
        if self.tty and self._dirty:
            self.stream.write('\r\x1b[K')
        self._line(text)
        if self.tty and self._active:
            self._draw(force=True)

    def tick(self, running: int, workers: int) -> None:
        """The cluster's state (runs held by workers, running or next, and workers connected)."""
        self.running, self.workers = running, workers
        if self.tty and self._active:
            self._draw()

    def close(self) -> None:
        """End the batch (a terminal line gets its newline)."""
        if self.tty and self._dirty:
            self.stream.write('\n')
            self.stream.flush()
        self._dirty = self._active = False

    def status(self) -> str:
        """The one-line state: counts, rate and the time still to go."""
        el = time.monotonic() - self._t0
        pct = 100.0 * self.done / self.total if self.total else 100.0
        eta = f'{_clock(el / self.done * (self.total - self.done))}' if self.done else '?'
        s = (f'{self.prefix}[{self.done}/{self.total}] {pct:3.0f}% | {self.running} in flight on '
             f'{self.workers} worker{"s" if self.workers != 1 else ""} | {_clock(el)} elapsed, eta {eta}')
        return s + (f' | last: {self.last}' if self.last else '')

    def _draw(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._drawn < 0.2:
            return
        self._drawn = now
        width = shutil.get_terminal_size((120, 20)).columns
        self.stream.write('\r' + self.status()[:max(width - 1, 20)] + '\x1b[K')
        self.stream.flush()
        self._dirty = True

    def _line(self, text: str) -> None:
        self.stream.write(self.prefix + text + '\n')
        self.stream.flush()
        self._dirty = False


def _clock(s: float) -> str:
    s = round(s)
    return f'{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}' if s >= 3600 else f'{s // 60}:{s % 60:02d}'


# ---------------------------------------------------------------------------------------------------------
# running


class Runner:
    """Submits jobs to a Dask client and collects their rows, watching the workers meanwhile."""

    def __init__(self, client: Client, progress: Progress, poll: float = POLL_INTERVAL) -> None:
        self.client = client
        self.progress = progress
        self.poll = poll
        self.workers_lost = 0
        self.ran_on: dict[str, int] = {}          # worker address -> runs it finished
        self._prefix = f'dsc-run-{uuid.uuid4().hex[:8]}'
        self._index: dict[str, Any] = {}          # future key -> the run's name (its label's run / index)
        self._processing: dict[str, set[str]] | None = None

    def threads(self) -> int:
        """Worker threads connected now."""
        return int(sum(self.client.nthreads().values()))

    def submit(self, job: Job, name: Any) -> Future:
        """Send one job; ``name`` identifies it in messages about lost workers."""
        key = f'{self._prefix}-{len(self._index)}'
        self._index[key] = name
        return self.client.submit(run_job_on_worker, job, key=key, pure=False)

    def wait_any(self, pending: Collection[Future], watch: Collection[Future] | None = None) -> set[Future]:
        """Block until at least one of ``pending`` is done, looking at the workers every ``poll`` s.

        ``watch``: the futures whose runs a lost worker may take with it (default ``pending``).
        """
        wait = _distributed().wait
        while True:
            try:
                done, _ = wait(list(pending), timeout=self.poll, return_when='FIRST_COMPLETED')
            except TimeoutError:
                done = set()
            self._watch(pending if watch is None else watch)
            if done:
                return set(done)

    def row(self, fut: Future, job: Job) -> dict[str, Any]:
        """The row of a finished future: the job's result, or an error row if it could not be had."""
        if fut.status == 'finished':
            row, where = fut.result()
            self.ran_on[where] = self.ran_on.get(where, 0) + 1
            return dict(row)
        if fut.status == 'cancelled':   # the scheduler forgot it: connection lost, or the scheduler restarted
            raise StudyError(f'{label_text(job.label)} was cancelled by the Dask cluster (scheduler lost?); the '
                             'runs finished so far are not written')
        exc = fut.exception()
        if isinstance(exc, _distributed().KilledWorker):
            return error_row(job, 'lost: every worker that ran it died (KilledWorker, after the scheduler\'s '
                             'allowed-failures)')
        msg = f'{type(exc).__name__} on its worker: {exc}'.splitlines()[0]
        self.progress.event(f'{label_text(job.label)}: {msg}')
        return error_row(job, msg)

    def run(self, jobs: Sequence[Job]) -> list[dict[str, Any]]:
        """Run every job; the rows in job order."""
        futs = {self.submit(j, j.label.get('run', i)): i for i, j in enumerate(jobs)}
        rows: list[dict[str, Any] | None] = [None] * len(jobs)
        pending = set(futs)
        self.progress.start(len(jobs))
        try:
            while pending:
                for f in self.wait_any(pending):
                    i = futs[f]
                    rows[i] = self.row(f, jobs[i])
                    pending.discard(f)
                    f.release()
                    self.progress.finished(rows[i] or {})
        finally:
            if pending:
                self.client.cancel(list(pending))
            self.progress.close()
        self.progress.event(self.summary())
        return [r for r in rows if r is not None]

    def summary(self) -> str:
        """Which workers ran how many runs (and how many workers were lost)."""
        per = ', '.join(f'{w} ({n})' for w, n in sorted(self.ran_on.items()))
        lost = f'; {self.workers_lost} worker{"s" if self.workers_lost != 1 else ""} lost' if self.workers_lost \
            else ''
        return f'{sum(self.ran_on.values())} runs on {len(self.ran_on)} workers: {per}{lost}'

    def _watch(self, pending: Collection[Future]) -> None:
        processing = {w: set(map(str, keys)) for w, keys in self.client.processing().items()}
        open_keys = {str(f.key) for f in pending if not f.done()}
        if self._processing is not None:
            for w, keys in self._processing.items():
                if w in processing:
                    continue
                self.workers_lost += 1
                lost = [self._index[k] for k in sorted(keys & open_keys, key=_key_order) if k in self._index]
                what = ('run ' + ', '.join(map(str, lost)) + ' in flight: the scheduler runs '
                        + ('it' if len(lost) == 1 else 'them') + ' again') if lost else 'no run in flight'
                self.progress.event(f'worker {w} left with {what}')
            for w in processing.keys() - self._processing.keys():
                self.progress.event(f'worker {w} joined')
        self._processing = processing
        self.progress.tick(sum(len(k & open_keys) for k in processing.values()), len(processing))


def _key_order(key: str) -> int:
    tail = key.rsplit('-', 1)[-1]
    return int(tail) if tail.isdigit() else 0
