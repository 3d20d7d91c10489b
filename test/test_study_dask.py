"""Studies on a real Dask cluster: a ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1.

The cluster's processes are started from this environment's ``dask`` executable with this repository on
PYTHONPATH (so the workers import this package), on free ports (``--port 0``, the address read from the
scheduler file), each in a session of its own, and killed with their children when the test ends, also when
it fails. ``--death-timeout`` / ``--idle-timeout`` make them exit by themselves if this process dies first.
Short runs (1.5-2 s of simulated time) keep the file at about 80 s on two cores shared with other work.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import pytest
from conftest import REPO

from dual_space_controller.core.params import read_param_file
from dual_space_controller.tools.study.cluster import dask_environment, probe_scheduler
from dual_space_controller.tools.study.compare import compare_main
from dual_space_controller.tools.study.sweep import sweep_main

DASK = Path(sys.executable).parent / 'dask'
#: 3 x 2 = 6 runs of 1.5 s each (about 1 s of CPU per run on this machine)
SWEEP = ['--set', 'gains.k_p=30,80,120', '--set', 'gains.alpha_x=0.1,0.3', '--duration', '1.5',
         '--constraint', 'tau_peak_max<20']
N_RUNS = 6
#: seconds within which an unreachable scheduler or storage must be reported in this process, its imports
#: done (the timeout is 2 s; distributed's own connect timeout would be 30 s, a silent peer would never end)
FAST = 10.0
#: the same for a new process: Python's start-up and imports come on top (several seconds on a loaded machine)
FAST_PROCESS = 30.0


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(dask_environment())     # as the README advises for workers
    env['PYTHONPATH'] = os.pathsep.join([str(REPO), *[p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]])
    env['PYTHONUNBUFFERED'] = '1'
    return env


@dataclass
class DaskCluster:
    """A scheduler and its workers, each a process group of its own."""

    address: str
    root: Path
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    workers: list[subprocess.Popen[bytes]] = field(default_factory=list)
    files: list[IO[bytes]] = field(default_factory=list)

    def log(self, path: Path) -> IO[bytes]:
        f = open(path, 'wb')
        self.files.append(f)
        return f

    def start_worker(self, name: str, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        d = self.root / name
        d.mkdir()
        p = subprocess.Popen([str(DASK), 'worker', self.address, '--name', name, '--host', '127.0.0.1',
                              '--nthreads', '1', '--nworkers', '1', '--no-dashboard', '--dashboard-address',
                              '127.0.0.1:0', '--local-directory', str(d), '--death-timeout', '60'],
                             env=env or _env(), cwd=d, stdout=self.log(d / 'log'), stderr=subprocess.STDOUT,
                             start_new_session=True)
        self.procs.append(p)
        self.workers.append(p)
        return p

    def wait_for_workers(self, n: int, timeout: float = 90.0) -> dict[str, object]:
        end = time.monotonic() + timeout
        while True:
            ident = probe_scheduler(self.address, 5.0)
            if len(ident['workers']) >= n:    # type: ignore[arg-type]
                return ident
            assert time.monotonic() < end, f'{n} dask workers did not join in {timeout} s: {self.logs()}'
            time.sleep(0.2)

    def ensure_workers(self, n: int) -> None:
        """At least ``n`` live workers (new ones started if some were killed)."""
        alive = [p for p in self.workers if p.poll() is None]
        for _ in range(n - len(alive)):
            self.start_worker(f'w{len(self.workers)}')
        self.wait_for_workers(n)

    def kill(self, p: subprocess.Popen[bytes], sig: int = signal.SIGKILL) -> None:
        """``sig`` to every process of ``p``'s group but multiprocessing's resource tracker: left alive, it unlinks
        the semaphores (/dev/shm/sem.mp-*) of the processes killed when they are gone, and exits. Killed with them,
        it left the 6 of each killed worker's nanny behind for good."""
        for pid in _group(p.pid):
            if b'resource_tracker' not in _cmdline(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, sig)

    def logs(self) -> str:
        return '\n'.join(f.read_text()[-1500:] for f in sorted(self.root.glob('*/log')))


def _group(pgid: int) -> list[int]:
    """The processes of group ``pgid`` now."""
    out = []
    for d in os.listdir('/proc'):
        if d.isdigit():
            try:
                if int(Path(f'/proc/{d}/stat').read_text().rsplit(')', 1)[1].split()[2]) == pgid:
                    out.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f'/proc/{pid}/cmdline').read_bytes()
    except OSError:
        return b''


@contextmanager
def dask_cluster(root: Path, n_workers: int = 2) -> Iterator[DaskCluster]:
    """``dask scheduler`` + ``n_workers`` x ``dask worker`` on 127.0.0.1, all gone when the block ends."""
    (root / 'scheduler').mkdir(parents=True)
    sfile = root / 'scheduler' / 'scheduler.json'
    cluster = DaskCluster(address='', root=root)
    sched = subprocess.Popen([str(DASK), 'scheduler', '--host', '127.0.0.1', '--port', '0', '--no-dashboard',
                              '--dashboard-address', '127.0.0.1:0', '--scheduler-file', str(sfile),
                              '--idle-timeout', '300'], env=_env(), cwd=root / 'scheduler',
                             stdout=cluster.log(root / 'scheduler' / 'log'), stderr=subprocess.STDOUT,
                             start_new_session=True)
    cluster.procs.append(sched)
    try:
        end = time.monotonic() + 60.0
        while not cluster.address:
            assert sched.poll() is None, f'dask scheduler exited: {cluster.logs()}'
            assert time.monotonic() < end, 'dask scheduler did not write its address'
            time.sleep(0.1)
            try:
                cluster.address = json.loads(sfile.read_text())['address']
            except (OSError, ValueError, KeyError):
                pass          # not there yet, or half written
        assert cluster.address.startswith('tcp://127.0.0.1:')
        for i in range(n_workers):
            cluster.start_worker(f'w{i}')
        cluster.wait_for_workers(n_workers)
        yield cluster
    finally:
        for p in reversed(cluster.procs):
            cluster.kill(p, signal.SIGTERM)
        for p in reversed(cluster.procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                cluster.kill(p)
                p.wait(timeout=10)
        for p in cluster.procs:
            cluster.kill(p)    # a worker process its nanny left behind
        end = time.monotonic() + 10.0
        while any(_group(p.pid) for p in cluster.procs) and time.monotonic() < end:
            time.sleep(0.1)    # the resource trackers unlink what the killed processes left, then exit
        for p in cluster.procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
        for f in cluster.files:
            f.close()


@pytest.fixture(scope='module')
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaskCluster]:
    """One scheduler and two workers for the tests of this module."""
    with dask_cluster(tmp_path_factory.mktemp('dask')) as cl:
        yield cl


@pytest.fixture
def two_workers(cluster: DaskCluster) -> DaskCluster:
    """The module's cluster with two live workers (a killed one replaced): list it before
    ``no_leftover_processes``, so that a replacement is not counted as left behind by the test."""
    cluster.ensure_workers(2)
    return cluster


@pytest.fixture(scope='module')
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The reference: SWEEP on the embedded local cluster (two processes)."""
    out = tmp_path_factory.mktemp('local') / 'sweep'
    assert sweep_main([*SWEEP, '--out', str(out), '--processes', '2']) == 0
    return out


def _sweep_process(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, '-m', 'dual_space_controller.tools.study.sweep', *args], env=_env(),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_sweep_on_a_dask_cluster_writes_the_same_csv_as_the_local_run(local_sweep, two_workers, tmp_path,
                                                                      no_leftover_processes):
    out = tmp_path / 'remote'
    cluster = two_workers
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.study.sweep', *SWEEP, '--out', str(out),
                        '--scheduler', cluster.address], env=_env(), cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    print(f'{N_RUNS} runs on the external cluster: {time.monotonic() - t0:.1f} s')
    assert r.returncode == 0, r.stderr[-3000:] + cluster.logs()
    assert (out / 'sweep.csv').read_text() == (local_sweep / 'sweep.csv').read_text()
    assert (out / 'best.yaml').read_text() == (local_sweep / 'best.yaml').read_text()
    assert len((out / 'sweep.csv').read_text().splitlines()) == 1 + N_RUNS
    # the runs really went to the external workers, both of them
    workers = list(probe_scheduler(cluster.address, 5.0)['workers'])
    assert len(workers) == 2
    summary = [ln for ln in r.stderr.splitlines() if ln.startswith(f'{N_RUNS} runs on 2 workers: ')]
    assert summary and all(w in summary[0] for w in workers), r.stderr
    # a worker's address is not a scheduler: a clear error, not a hang
    t0 = time.monotonic()
    bad = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.study.sweep', *SWEEP, '--out',
                          str(tmp_path / 'bad'), '--scheduler', workers[0], '--connect-timeout', '2'], env=_env(),
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and 'not a Dask scheduler' in bad.stderr and workers[0] in bad.stderr, bad.stderr
    assert time.monotonic() - t0 < FAST_PROCESS


def test_a_worker_killed_mid_sweep_loses_no_result(local_sweep, two_workers, tmp_path, no_leftover_processes):
    """SIGKILL one of the two workers (nanny and worker process) after the first result: the scheduler runs the
    runs it held on the other worker; the CSV equals the local run's, with no error row."""
    out = tmp_path / 'remote'
    cluster = two_workers
    victim = next(p for p in cluster.workers if p.poll() is None)
    lines: queue.Queue[str | None] = queue.Queue()
    err: list[str] = []
    killed = False
    proc = _sweep_process([*SWEEP, '--out', str(out), '--scheduler', cluster.address])
    try:
        def read() -> None:
            assert proc.stderr is not None
            for line in proc.stderr:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=read, daemon=True).start()
        end = time.monotonic() + 300
        while (line := lines.get(timeout=max(1.0, end - time.monotonic()))) is not None:
            err.append(line)
            if not killed and line.startswith(f'[1/{N_RUNS}]'):
                cluster.kill(victim)
                killed = True
        proc.wait(timeout=60)
        stdout = proc.stdout.read() if proc.stdout else ''
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = ''.join(err)
    print(text)
    assert proc.returncode == 0, text + stdout
    assert killed and victim.wait(timeout=10) == -signal.SIGKILL
    # the sweep saw the worker go with runs in flight, and got every result all the same
    assert any(ln.startswith('worker ') and ' left with run ' in ln for ln in err), text
    assert sum(ln.startswith('[') for ln in err) == N_RUNS
    assert (out / 'sweep.csv').read_text() == (local_sweep / 'sweep.csv').read_text()


def test_tpe_search_resumes_its_study_and_finds_a_better_best_than_its_first_trials(two_workers, tmp_path, capsys,
                                                                                    no_leftover_processes):
    """On the two workers, two trials at a time. Session 1: 4 trials (the random start-up trials). Then a trial
    is left RUNNING in the storage (as by a killed session). Session 2, the same command with --trials 10: the
    stale trial is failed and its parameters asked again, 5 TPE trials follow; their best beats the start's."""
    import optuna

    cluster = two_workers
    out = tmp_path / 'tpe'
    args = ['--search', 'tpe', '--set', 'gains.k_p=10:150', '--set', 'gains.alpha_x=0.05:0.5', '--duration', '2',
            '--startup', '4', '--parallel', '2', '--seed', '0', '--out', str(out), '--scheduler', cluster.address]
    assert sweep_main([*args, '--trials', '4']) == 0
    url = f'sqlite:///{out / "study.db"}'
    study = optuna.load_study(study_name='sweep', storage=url)
    first = {t.number: t.params for t in study.trials}
    assert len(first) == 4 and all(t.state.name == 'COMPLETE' for t in study.trials)
    best_start = study.best_value
    study.enqueue_trial({'gains.k_p': 100.0, 'gains.alpha_x': 0.2})
    stale = study.ask()
    stale.suggest_float('gains.k_p', 10, 150)
    stale.suggest_float('gains.alpha_x', 0.05, 0.5)

    assert sweep_main([*args, '--trials', '10']) == 0
    study = optuna.load_study(study_name='sweep', storage=url)
    trials = study.trials
    assert {t.number: t.params for t in trials[:4]} == first
    assert trials[4].state.name == 'FAIL' and trials[5].params == trials[4].params   # asked again
    assert len([t for t in trials if t.state.name == 'COMPLETE']) == 10
    tpe_best = min(t.value for t in trials[6:] if t.value is not None)     # 6..10: suggested by TPE
    print(f'best of the 4 random start-up trials: {best_start:.4g} V; of the 5 TPE trials: {tpe_best:.4g} V')
    assert tpe_best < best_start
    rows = (out / 'sweep.csv').read_text().splitlines()
    assert len(rows) == 1 + 10
    assert rows[1].startswith(f'{study.best_trial.number},')
    best = read_param_file(out / 'best.yaml')['controller']
    assert best == pytest.approx(study.best_trial.params)
    # the same study with another search space: refused before any cluster starts
    capsys.readouterr()
    t0 = time.monotonic()
    other = [a.replace('gains.alpha_x=0.05:0.5', 'gains.alpha_x=0.1:0.2') for a in args]
    assert sweep_main([*other, '--trials', '12']) == 1
    err = capsys.readouterr().err.strip()
    assert err == ("sweep: error: study 'sweep' was made with a different set; use another --study or --out "
                   '(or the same options to resume it)') and time.monotonic() - t0 < FAST
    assert len(optuna.load_study(study_name='sweep', storage=url).trials) == len(trials)


def test_a_worker_without_this_package_is_a_clear_error_before_any_run(two_workers, tmp_path,
                                                                       no_leftover_processes):
    """A third worker whose ``dual_space_controller`` is some other module (first on its PYTHONPATH)."""
    cluster = two_workers
    fake = tmp_path / 'elsewhere'
    fake.mkdir()
    (fake / 'dual_space_controller.py').write_text('# not this package\n')
    env = _env()
    env['PYTHONPATH'] = str(fake)
    stranger = cluster.start_worker('stranger', env)
    try:
        workers = set(cluster.wait_for_workers(3)['workers'])    # type: ignore[arg-type]
        r = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.study.sweep', *SWEEP, '--out',
                            str(tmp_path / 's'), '--scheduler', cluster.address], env=_env(), cwd=REPO,
                           capture_output=True, text=True, timeout=120)
    finally:
        cluster.kill(stranger)
        stranger.wait(timeout=10)
    err = r.stderr.strip()
    print(err)
    assert r.returncode == 1 and len(err.splitlines()) == 1
    assert '1 of 3 Dask workers' in err and 'install dual_space_controller on every worker' in err
    assert any(w in err for w in workers) and "'dual_space_controller' is not a package" in err
    assert not (tmp_path / 's' / 'sweep.csv').exists()


def _silent_listener() -> tuple[socket.socket, int]:
    s = socket.socket()
    s.bind(('127.0.0.1', 0))
    s.listen(8)     # accepts connections (the kernel does), never answers
    return s, s.getsockname()[1]


def _free_port() -> int:
    s = socket.socket()
    s.bind(('127.0.0.1', 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.parametrize('kind', ['refused', 'silent', 'malformed', 'compare'])
def test_an_unreachable_scheduler_is_a_one_line_error_within_seconds(kind, tmp_path, capsys):
    import distributed.comm  # noqa: F401  (imports before the clock starts: the bound is for connecting)

    import dual_space_controller.core.config  # noqa: F401
    listener = None
    main, args = sweep_main, SWEEP
    if kind == 'compare':
        main, args = compare_main, ['--grid', 'small']
        kind = 'refused'
    if kind == 'silent':
        listener, port = _silent_listener()
        addr = f'tcp://127.0.0.1:{port}'
    elif kind == 'refused':
        addr = f'tcp://127.0.0.1:{_free_port()}'
    else:
        addr = 'tcp://127.0.0.1:notaport'
    try:
        t0 = time.monotonic()
        rc = main([*args, '--out', str(tmp_path / 's'), '--scheduler', addr, '--connect-timeout', '2'])
        elapsed = time.monotonic() - t0
    finally:
        if listener is not None:
            listener.close()
    err = capsys.readouterr().err.strip()
    print(f'{kind}: {elapsed:.1f} s: {err}')
    assert rc == 1 and elapsed < FAST
    assert len(err.splitlines()) == 1 and err.startswith(f'{main.__name__[:-5]}: error:') and addr in err


@pytest.mark.parametrize('url, says', [
    ('sqlite:////nonexistent-dir/study.db', 'unable to open database file'),
    ('postgresql://dsc@127.0.0.1:1/studies', 'No module named'),   # no driver installed: said, no traceback
    ('not a url', 'not a database URL'),
])
def test_a_bad_storage_url_is_a_one_line_error_before_any_run(url, says, tmp_path, capsys):
    import optuna  # noqa: F401  (imported before the clock starts)

    t0 = time.monotonic()
    rc = sweep_main(['--search', 'tpe', '--trials', '3', *SWEEP, '--out', str(tmp_path / 's'), '--storage', url,
                     '--connect-timeout', '2'])
    elapsed = time.monotonic() - t0
    err = capsys.readouterr().err.strip()
    print(f'{elapsed:.1f} s: {err}')
    assert rc == 1 and elapsed < FAST
    assert len(err.splitlines()) == 1 and says in err and (url in err or url.split('@')[-1] in err)
