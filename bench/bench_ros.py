"""ROS 2 graph benchmark: lockstep speed and real-time loop latency of the plant, camera and controller nodes.

Usage::

    .venv/bin/python bench/bench_ros.py [--lockstep-duration S] [--realtime-periods N] [--skip-realtime]
                                        [--skip-lockstep] [--repeat R]

Prints, measured side by side in one run (the machine is shared: compare ratios, not single figures):

* a bare baseline: round trip of a 2-element Float64MultiArray between two processes (EventsExecutor,
  reliable depth 100), median and p99, so the figures below can be set against PERFORMANCE-NOTES.md;
* lockstep steps/s (= x real time at 1 kHz) of the line scenario with the three nodes as separate
  processes and with the three nodes on one executor in one process, timed by the plant from its first
  published state to its last (start-up excluded), without the experiment's collector;
* real time at 1 kHz over ``N`` periods (default 10,000), three processes: the state-to-command latency
  (the plant publishing a joint state to the plant receiving the next command), median and p99, the share of
  control periods missed (the plant's step started > 0.5 ms late, or was skipped), and the commands that had
  not arrived by the next deadline.

Every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the ROS_DOMAIN_ID of this process
(default 229 if unset).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '229')
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='bench-ros-log-'))
if sys.prefix not in os.environ.get('AMENT_PREFIX_PATH', '').split(':'):
    os.environ['AMENT_PREFIX_PATH'] = ':'.join(p for p in (sys.prefix, os.environ.get('AMENT_PREFIX_PATH')) if p)

from dual_space_controller.tools.graph import node_specs  # noqa: E402
from dual_space_controller.tools.harness import child_env, start_child  # noqa: E402
from dual_space_controller.tools.scenario import scenario_files  # noqa: E402

TARGET_LOCKSTEP_MULTI = 2.0    # x real time
TARGET_LOCKSTEP_IN = 5.0
TARGET_P99_MS = 1.0
TARGET_MISSED = 0.01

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
    print(' '.join(f'{x:.9f}' for x in ts))
rclpy.try_shutdown()
'''


def bare_round_trip(n: int, env: dict[str, str]) -> tuple[float, float]:
    """Median and p99 round trip (ms) of the bare two-process pattern."""
    echo = subprocess.Popen([sys.executable, '-c', _BARE, 'echo', '0'], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        out = subprocess.run([sys.executable, '-c', _BARE, 'ping', str(n)], env=env, capture_output=True,
                             text=True, timeout=120, check=True).stdout
    finally:
        echo.send_signal(2)
        try:
            echo.wait(10)
        except subprocess.TimeoutExpired:
            echo.kill()
            echo.wait()
    ts = sorted(float(x) * 1e3 for x in out.split())
    return statistics.median(ts), ts[int(0.99 * (len(ts) - 1))]


def run_graph(mode: str, duration: float, run_dir: Path, env: dict[str, str], priority: int = 0,
              executor: str = 'events') -> dict[str, Any]:
    """The three nodes as processes (no collector); the plant's statistics."""
    stats = run_dir / f'plant_stats_{mode}_{priority}_{executor}.json'
    specs = node_specs(scenario_files('line'), mode, duration, collect=(), priority=priority, executor=executor)
    specs[-1].argv += ['-p', f'stats_file:={stats}']
    children = [start_child(s, run_dir, env) for s in specs]
    try:
        rc = children[-1].proc.wait(timeout=120 + 30 * duration)
    finally:
        codes = [c.stop() for c in reversed(children)]
    if rc != 0 or any(codes):
        raise RuntimeError(f'{mode} run failed: exit codes {codes}; logs in {run_dir}')
    return json.loads(stats.read_text())


def run_in_process(duration: float, run_dir: Path, executor: str = 'events') -> dict[str, Any]:
    """The three nodes on one executor in this process (lockstep, no collector)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.utilities import try_shutdown

    from dual_space_controller.ros.controller_node import ControllerNode
    from dual_space_controller.ros.process import make_executor
    from dual_space_controller.tools.graph import node_params, ros_args
    from sim_plant.camera_node import CameraNode
    from sim_plant.plant_node import PlantNode

    stats = run_dir / 'plant_stats_in_process.json'
    p = node_params('lockstep', duration, 0, collect=())
    p['scara_plant']['stats_file'] = str(stats)
    ctx = Context()
    rclpy.init(args=['bench', *ros_args(scenario_files('line'), {})], context=ctx)
    ex = make_executor(executor, context=ctx)
    nodes: list[Any] = []
    try:
        for cls, name in ((ControllerNode, 'controller'), (CameraNode, 'psd_camera'), (PlantNode, 'scara_plant')):
            nodes.append(cls(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in p[name].items()]))
            ex.add_node(nodes[-1])
        if nodes[-1].run(ex) != 0:
            raise RuntimeError('in-process lockstep run failed')
    finally:
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
        try_shutdown(context=ctx)
    return json.loads(stats.read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--lockstep-duration', type=float, default=3.0, help='simulated s per lockstep run')
    ap.add_argument('--realtime-periods', type=int, default=10_000, help='1 kHz periods of the realtime run')
    ap.add_argument('--repeat', type=int, default=1, help='repeat the lockstep runs, report the median')
    ap.add_argument('--bare-round-trips', type=int, default=2000)
    ap.add_argument('--skip-lockstep', action='store_true')
    ap.add_argument('--compare-single', action='store_true',
                    help='also run the lockstep loop with the SingleThreadedExecutor')
    ap.add_argument('--skip-realtime', action='store_true')
    ap.add_argument('--priorities', type=int, nargs='+', default=[0, 20],
                    help='realtime runs, one per SCHED_FIFO priority (0: normal scheduling)')
    args = ap.parse_args(argv)
    env = child_env()
    run_dir = Path(tempfile.mkdtemp(prefix='bench-ros-'))
    print(f'bench_ros: ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]}, logs in {run_dir}, load average '
          f'{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores')
    med, p99 = bare_round_trip(args.bare_round_trips, env)
    print(f'bare round trip, 2 processes, EventsExecutor: median {med:.3f} ms, p99 {p99:.3f} ms '
          '(PERFORMANCE-NOTES: 0.15-0.23 ms median on a quiet machine)')
    if not args.skip_lockstep:
        multi = [run_graph('lockstep', args.lockstep_duration, run_dir, env)['steps_per_second']
                 for _ in range(args.repeat)]
        inproc = [run_in_process(args.lockstep_duration, run_dir)['steps_per_second'] for _ in range(args.repeat)]
        m, i = statistics.median(multi), statistics.median(inproc)
        if args.compare_single:
            ms = statistics.median(run_graph('lockstep', args.lockstep_duration, run_dir, env, executor='single')
                                   ['steps_per_second'] for _ in range(args.repeat))
            ins = statistics.median(run_in_process(args.lockstep_duration, run_dir, 'single')['steps_per_second']
                                    for _ in range(args.repeat))
            print(f'lockstep with SingleThreadedExecutor: 3 processes {ms:.0f} steps/s, in-process {ins:.0f} '
                  f'steps/s (EventsExecutor below: {m / ms:.2f}x and {i / ins:.2f}x of these)')
        print(f'lockstep, 3 processes:   {m:7.0f} steps/s = {m / 1000:.2f}x real time at 1 kHz '
              f'(target >= {TARGET_LOCKSTEP_MULTI}x) {"ok" if m / 1000 >= TARGET_LOCKSTEP_MULTI else "MISSED"}')
        print(f'lockstep, in-process:    {i:7.0f} steps/s = {i / 1000:.2f}x real time at 1 kHz '
              f'(target >= {TARGET_LOCKSTEP_IN}x) {"ok" if i / 1000 >= TARGET_LOCKSTEP_IN else "MISSED"}')
    for prio in ([] if args.skip_realtime else args.priorities):
        d = run_graph('realtime', args.realtime_periods / 1000.0, run_dir, env, prio)
        print(f'realtime, SCHED_FIFO priority {prio}' if prio else 'realtime, normal scheduling')
        p99_ok = d['latency_p99_ms'] is not None and d['latency_p99_ms'] < TARGET_P99_MS
        miss_ok = d['missed_share'] is not None and d['missed_share'] < TARGET_MISSED
        print(f"realtime 1 kHz, 3 processes, {d['periods'] + d['skipped_periods']} periods: state-to-command "
              f"latency median {d['latency_median_ms']:.3f} ms, p99 {d['latency_p99_ms']:.3f} ms "
              f"(target p99 < {TARGET_P99_MS} ms) {'ok' if p99_ok else 'MISSED'}")
        print(f"  missed periods {100 * d['missed_share']:.2f} % ({d['late_periods']} late > 0.5 ms, "
              f"{d['skipped_periods']} skipped; target < {100 * TARGET_MISSED:.0f} %) {'ok' if miss_ok else 'MISSED'}; "
              f"commands missing at the next deadline {100 * d['missing_command_share']:.2f} %; "
              f"plant lateness median {d['lateness_median_ms']:.3f} ms, p99 {d['lateness_p99_ms']:.3f} ms")
    print(f'bench_ros: load average at the end {os.getloadavg()[0]:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
