"""The CPU guard of a realtime process (ros/realtime.CpuGuard, ros/cpu_guard.py): a runaway SCHED_FIFO process is
put back under normal scheduling within its budget window; the guard process ends with its process; a second
realtime graph waits for the machine's realtime lock (tools/harness.one_realtime_graph).

Each case runs in a child process on the last CPU: it enters SCHED_FIFO with a budget of 50 % over 0.2 s and then
spins for a bounded time (a numpy sort releases the GIL: ~2-6 s of one core), so a guard that fails costs seconds,
never the machine. Skipped where SCHED_FIFO is refused (no CAP_SYS_NICE). The case that made the guard a process
of its own (a thread holding the GIL inside a C call while another spins, which starves a guard *thread*) is
shown at the graph level: README, "One realtime graph per machine".
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import time

import pytest
from conftest import ros_env

from dual_space_controller.ros import realtime

CHILD = textwrap.dedent('''
    import json, os, sys, threading, time
    import numpy as np
    from dual_space_controller.ros import realtime
    trips = []
    cpu = max(os.sched_getaffinity(0))
    data = np.random.default_rng(0).random(20_000_000)
    rt = realtime.enter_realtime(10, [cpu], 0.5, 0.2, trips.append)
    if rt.refused:
        print(json.dumps({'refused': rt.refused})); sys.exit(0)
    spinner = threading.Thread(target=lambda: [np.sort(data) for _ in range(3)])
    t0 = time.monotonic()
    print('start', flush=True)
    spinner.start()
    spinner.join()
    time.sleep(0.3)                               # the reader thread reports the trip
    print(json.dumps({'trips': trips, 'policy': os.sched_getscheduler(0), 'spin_s': time.monotonic() - t0,
                      'peak': rt.guard.peak_share}))
    rt.stop()
''')


def _run() -> dict:
    """The child's report, plus ``demoted_after``: seconds from its spin's start until this process saw its main
    thread under SCHED_OTHER (polled every 10 ms)."""
    p = subprocess.Popen([sys.executable, '-c', CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env={**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)})
    assert p.stdout is not None and p.stderr is not None
    first = p.stdout.readline()
    demoted_after = None
    if first.strip() == 'start':
        t0 = time.monotonic()
        while p.poll() is None and time.monotonic() - t0 < 30.0:
            try:
                if os.sched_getscheduler(p.pid) == os.SCHED_OTHER:
                    demoted_after = time.monotonic() - t0
                    break
            except OSError:
                break
            time.sleep(0.01)
    rest, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    res = json.loads((first + rest).strip().splitlines()[-1])
    if 'refused' in res:
        pytest.skip(f"SCHED_FIFO refused here: {res['refused']}")
    return res | {'demoted_after': demoted_after}


def test_a_runaway_fifo_process_is_demoted_within_its_budget_window() -> None:
    """A thread spins (in a C call, without the GIL) at SCHED_FIFO: within the window (+0.5 s) every thread of the
    process is under SCHED_OTHER, the trip is reported once with the budget, and the peak share is above it."""
    res = _run()
    assert res['demoted_after'] is not None and res['demoted_after'] < 0.2 + 0.5, res   # window + slack
    assert len(res['trips']) == 1, res
    assert 'SCHED_FIFO dropped: its SCHED_FIFO threads used' in res['trips'][0]
    assert 'realtime.cpu_budget = 50 %' in res['trips'][0]
    assert res['policy'] == os.SCHED_OTHER, res
    assert res['peak'] > 0.5


LIVELOCK_CHILD = textwrap.dedent('''
    import ctypes, json, os, sys, threading, time
    from dual_space_controller.ros import realtime
    libc = ctypes.CDLL(None)
    name, demote_spinner = sys.argv[1], sys.argv[2] == 'demote'
    lock = ctypes.c_int(0)                                  # a pthread_spinlock_t
    libc.pthread_spin_init(ctypes.byref(lock), 0)
    libc.pthread_spin_lock(ctypes.byref(lock))              # this (the loop's) thread holds it
    trips, out, ready, go = [], {}, threading.Event(), threading.Event()

    def spinner():
        libc.prctl(15, name.encode(), 0, 0, 0)              # PR_SET_NAME, as Fast DDS names its threads
        out['tid'] = threading.get_native_id()
        ready.set()
        go.wait()
        t0 = time.monotonic()
        libc.pthread_spin_lock(ctypes.byref(lock))          # spins (in C, without the GIL) until the loop lets go
        out['waited'] = time.monotonic() - t0
        libc.pthread_spin_unlock(ctypes.byref(lock))

    th = threading.Thread(target=spinner)
    th.start()
    ready.wait()
    rt = realtime.enter_realtime(10, [max(os.sched_getaffinity(0))], 0.5, 0.3, trips.append)
    if rt.refused:
        print(json.dumps({'refused': rt.refused})); sys.exit(0)
    if demote_spinner:
        os.sched_setscheduler(out['tid'], os.SCHED_OTHER, os.sched_param(0))
    out['policy'] = [os.sched_getscheduler(out['tid']), os.sched_getparam(out['tid']).sched_priority]
    go.set()
    time.sleep(0.05 if not demote_spinner else 1.0)         # the loop sleeps; woken, it must run to let go
    libc.pthread_spin_unlock(ctypes.byref(lock))
    th.join()
    time.sleep(0.4)                                         # another guard window
    print(json.dumps(out | {'trips': trips, 'main': os.sched_getscheduler(0), 'peak': rt.guard.peak_share}))
    rt.stop()
''')


def _livelock(name: str, demote: bool = False) -> dict:
    p = subprocess.run([sys.executable, '-c', LIVELOCK_CHILD, name, 'demote' if demote else 'keep'],
                       capture_output=True, text=True, timeout=60,
                       env={**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)})
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    if 'refused' in res:
        pytest.skip(f"SCHED_FIFO refused here: {res['refused']}")
    return res


def test_a_thread_polling_at_the_loops_priority_livelocks_it_until_the_guard_acts() -> None:
    """What the guard is for, as Fast DDS's sender thread does it (README, "A Fast DDS thread that polls"): a
    thread of the loop's priority, on its CPU, spins for a lock the loop holds; the loop wakes from a 50 ms sleep
    to release it but cannot run (SCHED_FIFO does not preempt an equal priority) until the guard demotes the
    process, one window (0.3 s) later."""
    res = _livelock('dds.asyn.0.0')
    assert res['policy'] == [os.SCHED_FIFO, 10], res
    assert res['waited'] > 0.3 and len(res['trips']) == 1, res
    assert res['main'] == os.SCHED_OTHER, res


def test_the_guard_counts_only_threads_under_sched_fifo() -> None:
    """A thread under SCHED_OTHER in a realtime process spins for a second: it cannot starve the machine, and
    the guard (budget 50 %) does not trip."""
    res = _livelock('worker', demote=True)
    assert res['policy'] == [os.SCHED_OTHER, 0], res
    assert res['waited'] > 0.9 and res['trips'] == [] and res['main'] == os.SCHED_FIFO, res
    assert res['peak'] < 0.5, res


def test_the_runner_under_sched_fifo_has_a_guard_too() -> None:
    """harness.fifo (the experiment runner's priority above the nodes) starts a CPU guard: a runner that spins
    is demoted within the window, the trip is reported, and normal scheduling holds after the block."""
    code = textwrap.dedent('''
        import json, os, sys, threading, time
        import numpy as np
        from dual_space_controller.ros import realtime
        from dual_space_controller.tools import harness
        realtime.set_affinity([max(os.sched_getaffinity(0))])
        harness.RUNNER_GUARD_WINDOW = 0.2
        trips, data = [], np.random.default_rng(0).random(20_000_000)
        with harness.fifo(10, trips.append) as granted:
            if not granted:
                print(json.dumps({'refused': 'SCHED_FIFO'})); sys.exit(0)
            t0 = time.monotonic()
            spinner = threading.Thread(target=lambda: [np.sort(data) for _ in range(3)])
            spinner.start()
            spinner.join()
            time.sleep(0.3)
            inside, spun = os.sched_getscheduler(0), time.monotonic() - t0
        print(json.dumps({'trips': trips, 'inside': inside, 'after': os.sched_getscheduler(0), 'spun': spun}))
    ''')
    p = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)})
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    if 'refused' in res:
        pytest.skip('SCHED_FIFO refused here')
    assert res['spun'] > 0.5 and len(res['trips']) == 1, res
    assert 'realtime.cpu_budget = 50 %' in res['trips'][0], res
    assert res['inside'] == os.SCHED_OTHER and res['after'] == os.SCHED_OTHER, res


def test_the_guard_process_ends_with_the_guarded_process() -> None:
    """A guard whose process exits (or is killed) does not stay behind."""
    code = textwrap.dedent('''
        import os, sys, time
        from dual_space_controller.ros import realtime
        rt = realtime.enter_realtime(10, [max(os.sched_getaffinity(0))], 0.9, 0.2, print)
        print(rt.guard._proc.pid if rt.guard else -1, flush=True)
        time.sleep(30)
    ''')
    p = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE, text=True,
                         env={**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)})
    assert p.stdout is not None
    guard = int(p.stdout.readline())
    if guard < 0:
        p.kill()
        p.wait()
        pytest.skip('SCHED_FIFO refused here')
    assert os.path.exists(f'/proc/{guard}')
    p.kill()
    p.wait()
    for _ in range(50):
        if not os.path.exists(f'/proc/{guard}') or open(f'/proc/{guard}/stat').read().split()[2] == 'Z':
            break
        time.sleep(0.1)
    else:
        pytest.fail(f'guard process {guard} outlived its process')


def test_the_guard_reads_every_thread_of_a_process() -> None:
    """thread_cpu_ns reads every thread's schedstat and tells its policy; a process that is gone reads None."""
    from dual_space_controller.ros import cpu_guard

    def cpu_ns(pid: int) -> int | None:
        per = cpu_guard.thread_cpu_ns(pid)
        return None if per is None else sum(ns for ns, _ in per.values())

    per = cpu_guard.thread_cpu_ns(os.getpid())
    assert per is not None and per[threading.get_native_id()][1] is (os.sched_getscheduler(0) == os.SCHED_FIFO)
    a = cpu_ns(os.getpid())
    sum(range(2_000_000))
    b = cpu_ns(os.getpid())
    assert a is not None and b is not None and b > a
    assert cpu_guard.thread_cpu_ns(2 ** 22 + 12345) is None
    assert realtime.CpuGuard(0.5, 0.2, 5, print).tripped is None


def test_the_process_clock_is_the_sum_of_its_threads() -> None:
    """process_cpu_ns (the guard's reading every window, one system call) is every thread's CPU time together, as
    the per-thread files say it, and grows with a thread's work; a process that is gone reads None."""
    from dual_space_controller.ros import cpu_guard

    def spin() -> None:
        t = time.thread_time() + 0.2
        while time.thread_time() < t:
            pass

    worker = threading.Thread(target=spin)
    before = cpu_guard.process_cpu_ns(os.getpid())
    worker.start()
    worker.join()
    per = cpu_guard.thread_cpu_ns(os.getpid())
    total = cpu_guard.process_cpu_ns(os.getpid())
    assert before is not None and total is not None and per is not None
    assert total - before >= 0.2e9
    # the ended worker's time stays in the process clock, gone from the thread files: at least their sum
    assert total >= sum(ns for ns, _ in per.values())
    assert cpu_guard.process_cpu_ns(2 ** 22 + 12345) is None


def test_the_guards_clocks_keep_their_files_and_follow_new_and_ended_threads() -> None:
    """ThreadClocks: one file per thread, kept open from one reading to the next (a pass of the guard is time its
    loop waits), a thread started since the last reading read too, an ended one's file closed; CPU times rise."""
    from dual_space_controller.ros import cpu_guard

    clocks = cpu_guard.ThreadClocks(os.getpid())
    first = clocks.read()
    assert first is not None and set(clocks._fds) == set(first)
    fds = dict(clocks._fds)
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait, daemon=True)
    worker.start()
    try:            # a failed assert must not leave the worker waiting (pytest would wait for it at exit)
        second = clocks.read()
        assert second is not None and worker.native_id in second
        # the same open files for the threads still there (in the full suite another test's thread may end
        # meanwhile)
        kept = {t: fd for t, fd in fds.items() if t in second}
        main = threading.get_native_id()
        assert main in kept and {t: clocks._fds[t] for t in kept} == kept
        sum(range(2_000_000))
        again = clocks.read()
        assert again is not None and again[main][0] > second[main][0]
    finally:
        stop.set()
    worker.join()
    for _ in range(100):       # join() returns before the kernel has removed the thread's task
        if not os.path.exists(f'/proc/{os.getpid()}/task/{worker.native_id}'):
            break
        time.sleep(0.01)
    third = clocks.read()
    assert third is not None and worker.native_id not in third and worker.native_id not in clocks._fds
    clocks.close()
    assert not clocks._fds
    assert cpu_guard.ThreadClocks(2 ** 22 + 12345).read() is None


def test_the_runner_demotes_a_child_spinning_under_sched_fifo_reading_one_child_a_call(tmp_path) -> None:
    """harness.watch_cpu (the runner's look every 50 ms, above the nodes on their CPU): a child under SCHED_FIFO
    that used more than the limit over the window goes back to normal scheduling, a sleeping child is left alone,
    and no call reads more than one child's CPU time (reading every child each call cost ~0.45 ms there)."""
    from dual_space_controller.tools import harness

    cpu = max(os.sched_getaffinity(0))
    spin = [sys.executable, '-c', 'import time\nt = time.monotonic() + 3\nwhile time.monotonic() < t: pass']
    sleep = [sys.executable, '-c', 'import time; time.sleep(3)']
    children = []
    for name, argv in (('sleeper', sleep), ('spinner', spin), ('sleeper2', sleep)):
        log = open(tmp_path / f'{name}.log', 'wb')
        children.append(harness.Child(harness.ChildSpec(name, argv), subprocess.Popen(argv, stdout=log), log))
    spinner = children[1].proc
    try:
        os.sched_setaffinity(spinner.pid, {cpu})
        try:
            os.sched_setscheduler(spinner.pid, os.SCHED_FIFO, os.sched_param(1))
        except PermissionError:
            pytest.skip('SCHED_FIFO refused here')
        demoted_after = None
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.5 and demoted_after is None:
            before = [c._cpu for c in children]
            harness.watch_cpu(children, 0.5, window=0.3)
            assert sum(c._cpu is not b for c, b in zip(children, before, strict=True)) <= 1
            if children[1].demoted:
                demoted_after = time.monotonic() - t0
            time.sleep(0.05)
        assert demoted_after is not None and demoted_after < 1.5, demoted_after
        assert os.sched_getscheduler(spinner.pid) == os.SCHED_OTHER
        assert 'spinner used' in (children[1].demoted or '') and not children[0].demoted and not children[2].demoted
    finally:
        for c in children:
            c.proc.kill()
            c.proc.wait()
            c.log.close()


def test_a_second_realtime_graph_waits_for_the_first_and_names_it(tmp_path, monkeypatch) -> None:
    """harness.one_realtime_graph: while another process holds the machine's realtime lock, a run says whom it
    waits for and fails after its wait with the holder's pid; once the holder exits, it takes the lock."""
    from dual_space_controller.tools import harness

    lock = tmp_path / 'realtime.lock'
    monkeypatch.setattr(harness, 'REALTIME_LOCK', lock)
    holder = subprocess.Popen([sys.executable, '-c', textwrap.dedent(f'''
        import fcntl, os, sys, time
        fd = os.open({str(lock)!r}, os.O_RDWR | os.O_CREAT, 0o666)
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.pwrite(fd, f'{{os.getpid()}}\\n'.encode(), 0)
        print('held', flush=True)
        time.sleep(60)
    ''')], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == 'held'
        said: list[str] = []
        with pytest.raises(RuntimeError, match=f'pid {holder.pid}'):
            with harness.one_realtime_graph(said.append, wait=1.0):
                pass
        assert len(said) == 1 and f'pid {holder.pid}' in said[0]
    finally:
        holder.kill()
        holder.wait()
    with harness.one_realtime_graph(said.append, wait=5.0):
        assert lock.read_text().strip() == str(os.getpid())


def test_a_realtime_node_process_runs_every_thread_fast_dds_s_sender_included_at_the_loops_priority(
        ros_domain: int) -> None:
    """Where the policy has to land: a process with an rclpy node and a reliable publisher (Fast DDS makes its
    flow-controller sender ``dds.asyn.*`` with the first reliable writer) enters realtime as the nodes do; then
    every thread, the sender included, is SCHED_FIFO at the priority (one priority lower or on another CPU the
    sender fell behind and a subscriber lost messages: README, "A Fast DDS thread that polls")."""
    code = textwrap.dedent('''
        import json, os, sys
        import rclpy
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float64MultiArray
        from dual_space_controller.ros import realtime
        rclpy.init()
        node = Node('fifo_probe')
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub = node.create_publisher(Float64MultiArray, '/fifo_probe', qos)
        pub.publish(Float64MultiArray(data=[1.0]))
        rt = realtime.enter_realtime(10, [max(os.sched_getaffinity(0))], 0.9, 1.0, print)
        threads = {}
        for tid in realtime.thread_ids():
            try:
                with open(f'/proc/self/task/{tid}/comm') as f:
                    name = f.read().strip()
                threads[str(tid)] = [name, os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority]
            except OSError:
                pass
        print(json.dumps({'refused': rt.refused, 'threads': threads}))
        rt.stop()
        node.destroy_node()
        rclpy.shutdown()
    ''')
    env = {**ros_env(ros_domain), 'PYTHONPATH': os.pathsep.join(sys.path)}
    p = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    if res['refused']:
        pytest.skip(f"SCHED_FIFO refused here: {res['refused']}")
    threads = list(res['threads'].values())
    assert any(t[0].startswith('dds.asyn') for t in threads), threads
    assert all(t[1:] == [os.SCHED_FIFO, 10] for t in threads), threads
