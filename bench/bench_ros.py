"""ROS 2 graph benchmark: real-time loop latency and deadlines, lockstep speed, beside the bare round trip.

Usage::

    .venv/bin/python bench/bench_ros.py [--json FILE] [--realtime-periods N] [--lockstep-duration S]
                                        [--skip-realtime] [--skip-lockstep] [--priorities P ...] [--repeat R]
                                        [--bare-lockstep-steps N] [--cpu-latency US]

Prints, measured side by side in one run (the machine is shared: compare ratios, not single figures):

* the platform's floor: how late a process that only sleeps to 1 kHz deadlines wakes up (the plant's wait, CPU
  and priority, no ROS; median, p99, the share of periods more than 0.5 ms late -- on a virtual machine this
  is the hypervisor's timer and scheduling, and no graph can miss fewer periods than this floor);
* the bare baseline: round trip of a 2-element Float64MultiArray between two processes (EventsExecutor,
  reliable depth 100), median and p99;
* per realtime run, where the time goes hop by hop (median and p99): the plant's deadline to its state
  published, the state's transport to the controller's middleware, its wait until the controller's loop takes
  it, the controller's step (take to command published), the command's transport to the plant;
* real time at 1 kHz over ``N`` periods (default 10,000), the three nodes as processes exactly as
  ``experiment --mode realtime`` starts them (CPU layout, SCHED_FIFO priority, their CPU guards, the
  recorder process at nice -10 when recording), one run per configuration: at the default priority with the
  recorder, without it, under normal scheduling, and at the default priority with two busy processes beside
  it (``stress``). Per run: the state-to-command latency (the plant publishing state k to the command answering
  it arriving in the plant's subscription), median and p99; the share of periods missed (the plant's step
  started > 0.5 ms late, or was skipped); the share of deadlines at which the previous state had no answer yet;
  with the recorder, the share of published messages the bag lacks;
* lockstep steps/s (= x real time at 1 kHz) of the line scenario, in each layout of ``experiment``: composed (its
  default in lockstep: plant and camera in one ``sim_hardware`` process, the controller in another) without the
  recorder, with it in the controller's process (``controller_recorder``: what ``experiment`` records with) and
  with it as a process of its own, separate (plant, camera and controller each a process) without and with the
  recorder process, and the three nodes in one process without and with the recorder riding along in it
  (``experiment --in-process``, recorded); timed by the plant from its first published state to
  its last (start-up excluded); beside each, the bare pattern of the same processes (plant -> camera ->
  controller -> plant of small Float64MultiArrays through EventsExecutor callbacks, no maths; + a recorder node
  subscribed to its four topics, in the controller's process, its own or the one process), the anchor measured
  in the same run;
  and for each, where a step's time goes hop by hop (the nodes'
  histograms: median and mean per hop, and the mean along the step's critical path beside the measured time
  per step).

``--json FILE`` writes ``{"bare_rtt_median_ms", "bare_rtt_p99_ms", "timer_wake": {"median_ms", "p99_ms",
"over_0_5ms_share", ...}, "realtime": [{"priority", "recorder", "steal_share",
"stress", "latency_median_ms", "latency_p99_ms", "missed_share", "missing_command_share", ...}], "lockstep":
{"multi_process_steps_per_s", "multi_process_recorder_steps_per_s", "in_process_steps_per_s" (the default
layout), "recorder_process_steps_per_s", "separate_steps_per_s", "separate_recorder_steps_per_s",
"in_process_recorder_steps_per_s", "bare_steps_per_s": {"multi_process", "multi_process_recorder",
"recorder_process", "separate", "separate_recorder", "in_process", "in_process_recorder"}, "hops_ms": {the same
seven}}}`` (each
hop ``[median, p99, mean]`` ms).

The whole bench runs under the CPU wake-up latency request ``experiment`` makes (``--cpu-latency``, default 0 us:
idle CPUs poll instead of halting; ``ros/realtime.CpuLatency``), so the anchors and the runs see the same
machine; ``-1`` measures without it.

Every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the ROS_DOMAIN_ID of this process
(default 229 if unset).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '229')
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='bench-ros-log-'))
if sys.prefix not in os.environ.get('AMENT_PREFIX_PATH', '').split(':'):
    os.environ['AMENT_PREFIX_PATH'] = ':'.join(p for p in (sys.prefix, os.environ.get('AMENT_PREFIX_PATH')) if p)

from dual_space_controller.ros.realtime import CpuLatency, current_cpu_latency  # noqa: E402
from dual_space_controller.tools.bag_tools import recording_completeness  # noqa: E402
from dual_space_controller.tools.experiment import recorder_spec, run_experiment  # noqa: E402
from dual_space_controller.tools.graph import (  # noqa: E402
    LOCKSTEP_HOPS,
    PRIORITY_OFFSET,
    REALTIME_PRIORITY,
    cpu_layout,
    lockstep_path,
)
from dual_space_controller.tools.harness import child_env, remove_stale_segments  # noqa: E402
from dual_space_controller.tools.scenario import load_scenario  # noqa: E402

TARGET_MEDIAN_MS = 0.4          # and <= 2x the bare round trip of the same run
TARGET_P99_MS = 1.0
TARGET_MISSED = 0.001
TARGET_MISSING = 0.001
TARGET_LOCKSTEP_MULTI_RECORDER = 2500.0
TARGET_LOCKSTEP_IN = 6000.0

_BARE = r'''
import sys, time, rclpy
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
rclpy.init()
role, n_rt = sys.argv[1], int(sys.argv[2])
node = Node('bench_' + role)
q = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
ex = EventsExecutor(); ex.add_node(node)
if role == 'echo':
    pub = node.create_publisher(Float64MultiArray, 'bench_b', q)
    node.create_subscription(Float64MultiArray, 'bench_a', pub.publish, q)
    try:
        while rclpy.ok(): ex.spin_once(timeout_sec=0.1)
    except Exception: pass
else:
    pub = node.create_publisher(Float64MultiArray, 'bench_a', q)
    got = [0]
    node.create_subscription(Float64MultiArray, 'bench_b', lambda m: got.__setitem__(0, got[0] + 1), q)
    t_end = time.monotonic() + 30
    while (pub.get_subscription_count() < 1 or node.count_publishers('bench_b') < 1) and time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.05)
    time.sleep(0.3)
    ts = []
    for i in range(n_rt):
        t0 = time.perf_counter(); pub.publish(Float64MultiArray(data=[1.0, 2.0]))
        while got[0] <= i: ex.spin_once(timeout_sec=0.1)
        ts.append(time.perf_counter() - t0)
        time.sleep(0.001)
    print(' '.join(f'{x:.9f}' for x in ts))
rclpy.try_shutdown()
'''


def _interrupt(procs: Sequence[subprocess.Popen[bytes]]) -> None:
    """SIGINT to each of ``procs``, SIGKILL to those still running 10 s later; waits for all."""
    for p in procs:
        p.send_signal(2)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def bare_round_trip(n: int, env: dict[str, str]) -> tuple[float, float]:
    """Median and p99 round trip (ms) of the bare two-process pattern (one round trip per ms)."""
    echo = subprocess.Popen([sys.executable, '-c', _BARE, 'echo', '0'], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        out = subprocess.run([sys.executable, '-c', _BARE, 'ping', str(n)], env=env, capture_output=True,
                             text=True, timeout=120, check=True).stdout
    finally:
        _interrupt([echo])
    ts = sorted(float(x) * 1e3 for x in out.split())
    return statistics.median(ts), ts[int(0.99 * (len(ts) - 1))]


_BARE_LOCKSTEP = r"""
import sys, time, rclpy
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
rclpy.init()
roles, n, readers = sys.argv[1].split(','), int(sys.argv[2]), int(sys.argv[3])
q = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
ex = EventsExecutor()
def node(name):
    nd = Node('bench_bare_' + name); ex.add_node(nd); return nd
def msg(k, size):
    return Float64MultiArray(data=[float(k)] * size)
if 'camera' in roles:
    cam = node('camera'); image = cam.create_publisher(Float64MultiArray, 'bare_image', q)
    cam.create_subscription(Float64MultiArray, 'bare_marker', lambda m: image.publish(msg(m.data[0], 2)), q)
if 'controller' in roles:
    ctl = node('controller'); cmd = ctl.create_publisher(Float64MultiArray, 'bare_command', q); have = {}
    def got(m):
        k = m.data[0]; have[k] = have.get(k, 0) + 1
        if have[k] == 2:
            del have[k]; cmd.publish(msg(k, 2))
    ctl.create_subscription(Float64MultiArray, 'bare_state', got, q)
    ctl.create_subscription(Float64MultiArray, 'bare_image', got, q)
if 'recorder' in roles:
    rec = node('recorder')
    for t in ('bare_state', 'bare_marker', 'bare_image', 'bare_command'):
        rec.create_subscription(Float64MultiArray, t, lambda m: None, q, raw=True)
if 'plant' in roles:
    pl = node('plant'); state = pl.create_publisher(Float64MultiArray, 'bare_state', q)
    marker = pl.create_publisher(Float64MultiArray, 'bare_marker', q); k = [0]; t0 = [0.0]
    def step(m=None):
        if m is not None:
            if m.data[0] != k[0]:
                return
            k[0] += 1
            if k[0] == 100:
                t0[0] = time.perf_counter()
            if k[0] == n + 100:
                print((n / (time.perf_counter() - t0[0])), flush=True); raise SystemExit
        marker.publish(msg(k[0], 3)); state.publish(msg(k[0], 6))
    pl.create_subscription(Float64MultiArray, 'bare_command', step, q)
    end = time.monotonic() + 30
    while time.monotonic() < end and (state.get_subscription_count() < readers or marker.get_subscription_count()
                                      < readers or pl.count_publishers('bare_command') < 1):
        ex.spin_once(timeout_sec=0.05)
    time.sleep(0.5); step()
    last, last_k = time.monotonic(), 0
    try:
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
            if k[0] == last_k and time.monotonic() - last > 1.0:
                step()                                       # the first message went before a reader matched
            if k[0] != last_k:
                last, last_k = time.monotonic(), k[0]
    except SystemExit:
        pass
else:
    try:
        while rclpy.ok(): ex.spin_once(timeout_sec=0.1)
    except Exception: pass
rclpy.try_shutdown()
"""


def bare_lockstep(n: int, env: dict[str, str], *, recorder: bool = False, in_process: bool = False,
                  layout: str = 'composed', recorder_process: bool = False) -> float:
    """Steps/s of the bare lockstep pattern (plant -> camera -> controller -> plant, Float64MultiArray,
    EventsExecutor callbacks) in the processes of ``layout`` (composed: plant and camera in one, the recorder in the
    controller's unless ``recorder_process``): the anchor of the lockstep figures, measured in the same run."""
    if in_process:
        roles = 'camera,controller,recorder,plant' if recorder else 'camera,controller,plant'
        out = subprocess.run([sys.executable, '-c', _BARE_LOCKSTEP, roles, str(n), str(2 if recorder else 1)],
                             env=env, capture_output=True, text=True, timeout=120, check=True).stdout
        return float(out.split()[0])
    composed = layout == 'composed'
    inside = recorder and composed and not recorder_process
    others = ([] if composed else ['camera']) + (['controller,recorder'] if inside else
                                                 ['controller'] + (['recorder'] if recorder else []))
    procs = [subprocess.Popen([sys.executable, '-c', _BARE_LOCKSTEP, r, '0', '0'], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for r in others]
    try:
        out = subprocess.run([sys.executable, '-c', _BARE_LOCKSTEP, 'camera,plant' if composed else 'plant', str(n),
                              str(2 if recorder else 1)],
                             env=env, capture_output=True, text=True, timeout=120, check=True).stdout
    finally:
        _interrupt(procs)
    return float(out.split()[0])

_BARE_REALTIME = r"""
import os, sys, time
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from dual_space_controller.ros.realtime import die_with_parent, set_affinity, set_fifo
role, n, prio = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
cpus = [int(c) for c in sys.argv[4].split(',') if c]
if not die_with_parent(int(sys.argv[5])):
    raise SystemExit(1)
set_affinity(cpus)
if role == 'recorder':
    try:
        os.nice(-10)
    except PermissionError:
        pass
elif prio:
    set_fifo(prio)
rclpy.init()
q = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
ex = EventsExecutor()
nd = Node('bench_rt_' + role); ex.add_node(nd)
def msg(k, size):
    return Float64MultiArray(data=[float(k)] * size)
end = time.monotonic() + n / 1000 + 90            # every role ends, whatever happens
if role == 'camera':
    image = nd.create_publisher(Float64MultiArray, 'rt_image', q)
    nd.create_subscription(Float64MultiArray, 'rt_marker', lambda m: image.publish(msg(m.data[0], 2)), q)
elif role == 'controller':
    cmd = nd.create_publisher(Float64MultiArray, 'rt_command', q)
    diag = nd.create_publisher(Float64MultiArray, 'rt_diag', q)
    def on_state(m):
        cmd.publish(msg(m.data[0], 2))               # the command first, then a controller_state-sized message
        diag.publish(msg(m.data[0], 60))
    nd.create_subscription(Float64MultiArray, 'rt_image', lambda m: None, q)
    nd.create_subscription(Float64MultiArray, 'rt_state', on_state, q)
elif role == 'recorder':
    for t in ('rt_state', 'rt_marker', 'rt_image', 'rt_command', 'rt_diag'):
        nd.create_subscription(Float64MultiArray, t, lambda m: None, q, raw=True)
if role != 'plant':
    while rclpy.ok() and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.1)
    raise SystemExit(0)
readers = int(sys.argv[6])
state = nd.create_publisher(Float64MultiArray, 'rt_state', q)
marker = nd.create_publisher(Float64MultiArray, 'rt_marker', q)
answered, sent, latency = [-1], {}, []
def on_command(m):
    k = int(m.data[0])
    answered[0] = max(answered[0], k)
    if k in sent:
        latency.append(time.monotonic_ns() - sent.pop(k))
nd.create_subscription(Float64MultiArray, 'rt_command', on_command, q)
while time.monotonic() < end - n / 1000 and (state.get_subscription_count() < readers
                                              or marker.get_subscription_count() < readers):
    ex.spin_once(timeout_sec=0.05)
t0 = time.monotonic_ns() + 200_000_000
missing = late = 0
for k in range(n):
    deadline = t0 + k * 1_000_000
    while (rem := deadline - 100_000 - time.monotonic_ns()) > 0:   # as run_loop: messages until the margin,
        ex.spin_once(timeout_sec=rem * 1e-9)
    if (rem := deadline - time.monotonic_ns()) > 0:                 # then a sleep to the deadline itself
        time.sleep(rem * 1e-9)
    late += time.monotonic_ns() - deadline > 500_000
    for _ in range(3):                          # what arrived at the deadline itself (one command a period)
        ex.spin_once(timeout_sec=0)
    if k > 0 and answered[0] < k - 1:
        missing += 1
    sent[k] = time.monotonic_ns()
    marker.publish(msg(k, 3)); state.publish(msg(k, 6))
latency.sort()
print(missing / (n - 1), late / n, latency[len(latency) // 2] * 1e-6, latency[int(0.99 * (len(latency) - 1))] * 1e-6,
      flush=True)
rclpy.try_shutdown()
"""


def bare_realtime(n: int, priority: int, env: dict[str, str]) -> dict[str, Any]:
    """The realtime graph's pattern without its work: the anchor of the realtime figures, same run.

    Four processes as ``experiment --mode realtime`` lays them out (the plant alone on the loop's CPU at SCHED_FIFO
    ``priority + 2``; controller ``+ 1``, camera ``+ 0`` and a recorder at nice -10 on the others): the plant sleeps
    to 1 kHz deadlines (taking what arrives meanwhile, EventsExecutor) and publishes a state and a marker; the
    camera answers the marker with an image; the controller answers the state with a command and a
    controller_state-sized message; the recorder subscribes to all five. Small Float64MultiArrays, no maths. The
    plant counts, as ours does, the deadlines at which the previous state had no command yet, and the periods begun
    > 0.5 ms late; and the state-to-command latency.
    """
    loop_cpus, other_cpus = cpu_layout()
    prios = {'plant': priority + PRIORITY_OFFSET['scara_plant'] if priority else 0,
             'controller': priority + PRIORITY_OFFSET['controller'] if priority else 0,
             'camera': priority + PRIORITY_OFFSET['psd_camera'] if priority else 0, 'recorder': 0}

    def argv(role: str) -> list[str]:
        return [sys.executable, '-c', _BARE_REALTIME, role, str(n), str(prios[role]),
                ','.join(map(str, loop_cpus if role == 'plant' else other_cpus)), str(os.getpid()), '2']
    procs = [subprocess.Popen(argv(r), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for r in ('recorder', 'camera', 'controller')]
    try:
        out = subprocess.run(argv('plant'), env=env, capture_output=True, text=True, timeout=n / 1000 + 120,
                             check=True).stdout.split()
    finally:
        _interrupt(procs)
    missing, missed, median, p99 = (float(x) for x in out[:4])
    return {'priority': priority, 'missing_command_share': missing, 'missed_share': missed,
            'latency_median_ms': median, 'latency_p99_ms': p99}


_TIMER = r'''
import sys, time
from dual_space_controller.ros.realtime import set_affinity, set_fifo, sleep_until
n, prio, cpus = int(sys.argv[1]), int(sys.argv[2]), [int(c) for c in sys.argv[3].split(',') if c]
set_affinity(cpus)
refused = set_fifo(prio) if prio else None
late = []
t = time.monotonic_ns()
for _ in range(n):
    t += 1_000_000
    sleep_until(t)
    late.append(time.monotonic_ns() - t)
print(refused or '', file=sys.stderr)
print(' '.join(map(str, late)))
'''


def timer_wakes(n: int, priority: int, env: dict[str, str]) -> dict[str, Any]:
    """The platform's own floor: a process that only sleeps to 1 kHz deadlines, as the plant does (same wait,
    priority and CPU), and how late it wakes (ms). No ROS: what this machine gives any realtime loop."""
    loop_cpus, _ = cpu_layout()
    prio = priority + PRIORITY_OFFSET['scara_plant'] if priority else 0
    r = subprocess.run([sys.executable, '-c', _TIMER, str(n), str(prio), ','.join(map(str, loop_cpus))],
                       env=env, capture_output=True, text=True, timeout=n / 1000 + 60, check=True)
    late = sorted(int(x) * 1e-6 for x in r.stdout.split())
    return {'periods': n, 'priority': prio, 'cpus': loop_cpus, 'refused': r.stderr.strip() or None,
            'median_ms': statistics.median(late), 'p99_ms': late[int(0.99 * (len(late) - 1))],
            'p999_ms': late[int(0.999 * (len(late) - 1))], 'max_ms': late[-1],
            'over_0_5ms_share': sum(x > 0.5 for x in late) / len(late),
            'over_1ms_share': sum(x > 1.0 for x in late) / len(late)}


def _cpu_ticks() -> tuple[int, int]:
    """(all, steal) jiffies of the machine so far (/proc/stat): the hypervisor's share shows as steal."""
    f = Path('/proc/stat').read_text().split('\n')[0].split()[1:]
    ticks = [int(x) for x in f]
    return sum(ticks[:8]), ticks[7]


@contextlib.contextmanager
def stress(n: int) -> Iterator[None]:
    """``n`` busy processes at normal priority (no affinity) while inside."""
    procs = [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def realtime_run(periods: int, run_dir: Path, *, priority: int, recorder: bool, stressed: int,
                 cpu_latency_us: int = 0) -> dict[str, Any]:
    """One realtime experiment run (as ``experiment`` starts it); the plant's loop figures and the bag's."""
    scn = load_scenario('line')
    run_dir.mkdir(parents=True, exist_ok=True)
    bag = run_dir / 'bag'
    extra = [recorder_spec(bag)] if recorder else []
    ticks0 = _cpu_ticks()
    with stress(stressed):
        res = run_experiment(scn, 'realtime', periods / 1000.0, run_dir, priority=priority, extra=extra,
                             collect=False, cpu_latency_us=cpu_latency_us,
                             log=lambda text: print(f'  {text}', file=sys.stderr))
    ticks1 = _cpu_ticks()
    plant = res.nodes.get('scara_plant') or {}
    out: dict[str, Any] = {
        'steal_share': (ticks1[1] - ticks0[1]) / max(1, ticks1[0] - ticks0[0]),
        'priority': priority, 'recorder': recorder, 'stress': stressed, 'status': res.status,
        'periods': plant.get('periods'), 'latency_median_ms': plant.get('latency_median_ms'),
        'latency_p99_ms': plant.get('latency_p99_ms'), 'latency_p999_ms': plant.get('latency_p999_ms'),
        'missed_share': plant.get('missed_share'), 'missing_command_share': plant.get('missing_command_share'),
        'late_answer_share': plant.get('late_answer_share'), 'skipped_periods': plant.get('skipped_periods'),
        'cpu_share': {name: (d.get('realtime') or {}).get('peak_cpu_share') for name, d in res.nodes.items()},
        'guard_trips': {name: (d.get('realtime') or {}).get('guard_tripped') for name, d in res.nodes.items()
                        if (d.get('realtime') or {}).get('guard_tripped')},
        'supervisor_trips': plant.get('trips'), 'errors': res.errors,
        'controller_step_p99_ms': (res.nodes.get('controller') or {}).get('step_time_p99_ms'),
        # where the time goes, hop by hop: [median, p99] ms (the nodes' own histograms, system clock)
        'hops_ms': {**(plant.get('hops_ms') or {}), **((res.nodes.get('controller') or {}).get('hops_ms') or {})},
    }
    if recorder and bag.exists():
        try:
            rec = recording_completeness(bag, res.nodes)
            published = sum(v['published'] for v in rec['topics'].values())
            out['recorded_share'] = (published - sum(rec['missing'].values())) / published if published else None
            out['log_time_backwards'] = rec['log_time_backwards']
        except Exception as e:   # a benchmark reports what it could not measure
            out['recording_error'] = str(e)
    return out


def lockstep_run(duration: float, run_dir: Path, *, recorder: bool = False, in_process: bool = False,
                 layout: str = 'composed', cpu_latency_us: int = 0,
                 recorder_process: bool = False) -> tuple[float, dict[str, Any]]:
    """Lockstep steps/s of the line scenario (the plant's own timing) and the nodes' hops (ms, [median, p99, mean]).

    The hops are the three nodes' ``hops_ms`` merged (their names and order: ``graph.LOCKSTEP_HOPS``).
    """
    scn = load_scenario('line')
    extra = [recorder_spec(run_dir / 'bag', composable=not recorder_process)] if recorder else []
    res = run_experiment(scn, 'lockstep', duration, run_dir, in_process=in_process, extra=extra, collect=False,
                         layout=layout, cpu_latency_us=cpu_latency_us)
    stats = res.nodes.get('scara_plant') or {}
    if res.status != 0 or not stats.get('steps_per_second'):
        raise RuntimeError(f'lockstep run failed: {res.errors}; logs in {run_dir}')
    hops: dict[str, Any] = {}
    for node in ('scara_plant', 'psd_camera', 'controller'):
        hops |= (res.nodes.get(node) or {}).get('hops_ms') or {}
    return float(stats['steps_per_second']), hops


def _ms(x: float | None, unit: str = ' ms') -> str:
    return 'n/a' if x is None else f'{x:.3f}{unit}'


def _pct(x: float | None) -> str:
    return 'n/a' if x is None else f'{100 * x:.2f} %'


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or '').splitlines()[0])
    ap.add_argument('--json', metavar='FILE', help='write the figures as JSON here')
    ap.add_argument('--lockstep-duration', type=float, default=3.0, help='simulated s per lockstep run')
    ap.add_argument('--realtime-periods', type=int, default=10_000, help='1 kHz periods of each realtime run')
    ap.add_argument('--repeat', type=int, default=1, help='repeat the lockstep runs, report the median')
    ap.add_argument('--bare-round-trips', type=int, default=2000)
    ap.add_argument('--bare-lockstep-steps', type=int, default=3000, help='steps per bare lockstep run')
    ap.add_argument('--timer-periods', type=int, default=10_000, help='1 kHz periods of the platform-floor loop')
    ap.add_argument('--cpu-latency', type=int, default=0, metavar='US',
                    help='CPU wake-up latency asked for during the whole bench, as experiment does (PM QoS; '
                         '-1: none)')
    ap.add_argument('--skip-lockstep', action='store_true')
    ap.add_argument('--skip-realtime', action='store_true')
    ap.add_argument('--priorities', type=int, nargs='+', default=[REALTIME_PRIORITY, 0],
                    help='realtime runs with the recorder, one per SCHED_FIFO priority (0: normal scheduling)')
    ap.add_argument('--no-extra-runs', action='store_true',
                    help='only the --priorities runs (not the run without recorder nor the stressed one)')
    args = ap.parse_args(argv)
    with CpuLatency(args.cpu_latency) as latency:     # the anchors and the runs under the same request
        return _main(args, latency)


def _main(args: argparse.Namespace, latency: CpuLatency) -> int:
    env = child_env()
    run_dir = Path(tempfile.mkdtemp(prefix='bench-ros-'))
    print(f'bench_ros: ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]}, logs in {run_dir}, load average '
          f'{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; CPU wake-up latency request '
          + (f'{latency.us} us' + (f' refused ({latency.refused})' if latency.refused else '') if latency.us >= 0
             else 'none') + f' (in force: {current_cpu_latency()} us)')
    med, p99 = bare_round_trip(args.bare_round_trips, env)
    out: dict[str, Any] = {'bare_rtt_median_ms': med, 'bare_rtt_p99_ms': p99, 'realtime': [], 'lockstep': {},
                           'cpu_latency': latency.as_dict()}
    print(f'bare round trip, 2 processes, EventsExecutor: median {med:.3f} ms, p99 {p99:.3f} ms')
    if not args.skip_realtime:
        tw = timer_wakes(args.timer_periods, REALTIME_PRIORITY, env)
        out['timer_wake'] = tw
        print(f"platform floor, a loop that only sleeps to 1 kHz deadlines (SCHED_FIFO {tw['priority']} on CPUs "
              f"{tw['cpus']}{', refused: ' + tw['refused'] if tw['refused'] else ''}): wakes late by median "
              f"{_ms(tw['median_ms'])}, p99 {_ms(tw['p99_ms'])}, p99.9 {_ms(tw['p999_ms'])}, max {_ms(tw['max_ms'])}; "
              f"> 0.5 ms late in {_pct(tw['over_0_5ms_share'])} of the periods, > 1 ms in {_pct(tw['over_1ms_share'])}")
        br = bare_realtime(args.realtime_periods, REALTIME_PRIORITY, env)
        out['bare_realtime'] = br
        print(f"bare realtime pattern (plant, camera, controller, recorder as experiment lays them out, no work; "
              f"SCHED_FIFO {br['priority']}): latency median {_ms(br['latency_median_ms'])}, p99 "
              f"{_ms(br['latency_p99_ms'])}; missed periods {_pct(br['missed_share'])}, commands missing at a "
              f"deadline {_pct(br['missing_command_share'])}")
    if not args.skip_realtime:
        configs = [(p, True, 0) for p in args.priorities]
        if not args.no_extra_runs:
            configs += [(REALTIME_PRIORITY, False, 0), (REALTIME_PRIORITY, True, 2)]
        for i, (prio, rec, st) in enumerate(configs):
            d = realtime_run(args.realtime_periods, run_dir / f'realtime{i}', priority=prio, recorder=rec,
                             stressed=st, cpu_latency_us=args.cpu_latency)
            out['realtime'].append(d)
            label = (f"{'SCHED_FIFO ' + str(prio) if prio else 'normal scheduling'}, "
                     f"{'recorder' if rec else 'no recorder'}" + (f', {st} busy processes beside it' if st else ''))
            lat_ok = (d['latency_median_ms'] is not None and d['latency_median_ms'] <= min(TARGET_MEDIAN_MS, 2 * med)
                      and d['latency_p99_ms'] is not None and d['latency_p99_ms'] <= TARGET_P99_MS)
            dl_ok = (d['missed_share'] is not None and d['missed_share'] <= TARGET_MISSED
                     and d['missing_command_share'] is not None and d['missing_command_share'] <= TARGET_MISSING)
            print(f"realtime 1 kHz ({label}), {d['periods']} periods: state-to-command latency median "
                  f"{_ms(d['latency_median_ms'])} ({(d['latency_median_ms'] or 0) / med:.2f}x the bare round trip), "
                  f"p99 {_ms(d['latency_p99_ms'])} {'ok' if lat_ok else 'MISSED'}; missed periods "
                  f"{_pct(d['missed_share'])}, commands missing at a deadline {_pct(d['missing_command_share'])} "
                  f"{'ok' if dl_ok else 'MISSED'}"
                  + (f"; recorded {_pct(d.get('recorded_share'))} of the published messages" if rec else '')
                  + (f"; errors {d['errors']}" if d['errors'] else ''))
            print(f"  CPU stolen by the hypervisor during the run {_pct(d['steal_share'])}; "
                  f"peak CPU share per node {d['cpu_share']}; controller step p99 "
                  f"{_ms(d['controller_step_p99_ms'])}; supervisor trips {d['supervisor_trips']}"
                  + (f"; CPU guard trips {d['guard_trips']}" if d['guard_trips'] else ''))
            hops = d['hops_ms']
            order = ('deadline_to_state_published', 'state_transport', 'state_wait', 'step', 'command_transport')
            print('  hops, median / p99: ' + ', '.join(f'{h.replace("_", " ")} {_ms(hops[h][0])} / {_ms(hops[h][1])}'
                                                      for h in order if h in hops))
    if not args.skip_lockstep:
        def median_of(i: int, **kw: Any) -> tuple[float, dict[str, Any]]:
            runs = sorted((lockstep_run(args.lockstep_duration, run_dir / f'lockstep{i}-{j}', **kw,
                                        cpu_latency_us=args.cpu_latency)
                           for j in range(args.repeat)), key=lambda r: r[0])
            return runs[(len(runs) - 1) // 2]           # the median run (the lower one of an even count)
        kinds: dict[str, dict[str, Any]] = {'multi_process': {}, 'multi_process_recorder': {'recorder': True},
                 'recorder_process': {'recorder': True, 'recorder_process': True},
                 'separate': {'layout': 'separate'}, 'separate_recorder': {'layout': 'separate', 'recorder': True},
                 'in_process': {'in_process': True}, 'in_process_recorder': {'in_process': True, 'recorder': True}}
        rate: dict[str, float] = {}
        hops_of: dict[str, dict[str, Any]] = {}
        for i, (key, kw) in enumerate(kinds.items()):
            rate[key], hops_of[key] = median_of(i, **kw)
        bare = {key: statistics.median(bare_lockstep(args.bare_lockstep_steps, env, **kw) for _ in range(args.repeat))
                for key, kw in kinds.items()}
        out['lockstep'] = {f'{key}_steps_per_s': r for key, r in rate.items()} | {'bare_steps_per_s': bare,
                                                                                 'hops_ms': hops_of}

        def beside(key: str) -> str:
            return f'{rate[key]:7.0f} steps/s = {rate[key] / 1000:.2f}x real time (bare pattern {bare[key]:.0f}: ' \
                   f'{rate[key] / bare[key]:.2f}x)'
        labels = {'multi_process': 'composed (sim_hardware | controller)', 'multi_process_recorder':
                  'composed + recorder in the controller', 'recorder_process': 'composed + recorder process',
                  'separate': 'separate (3 processes)',
                  'separate_recorder': 'separate + recorder (4 processes)', 'in_process': 'in-process',
                  'in_process_recorder': 'in-process + recorder'}
        targets = {'multi_process_recorder': TARGET_LOCKSTEP_MULTI_RECORDER, 'in_process': TARGET_LOCKSTEP_IN,
                   'in_process_recorder': TARGET_LOCKSTEP_MULTI_RECORDER}
        for key in kinds:
            target = targets.get(key)
            print(f'lockstep, {labels[key]:37} {beside(key)}' + ('' if target is None else
                  f' (target >= {target:.0f}) {"ok" if rate[key] >= target else "MISSED"}'))
        print('lockstep, where a step goes, hop by hop (median / mean, ms; the means add up along the path):')
        for key, hops in hops_of.items():
            path = lockstep_path(hops)
            print(f'  {labels[key]}: '
                  + ', '.join(f'{h.replace("_", " ")} {_ms(hops[h][0], "")} / {_ms(hops[h][2], "")}'
                              for h in LOCKSTEP_HOPS if h in hops)
                  + (f'; critical path {path:.3f} of {1000 / rate[key]:.3f} ms per step' if path is not None else ''))
    remove_stale_segments()        # what the bare patterns' interrupted participants left in /dev/shm
    out['load_average_end'] = os.getloadavg()[0]
    print(f'bench_ros: load average at the end {out["load_average_end"]:.2f}')
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
