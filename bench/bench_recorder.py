"""Recorder throughput: BagWriter alone, and the recorder process fed through the middleware.

1. BagWriter: JointState-sized serialized messages written straight into BagWriter (no middleware), zstd
   and uncompressed, next to mcap's plain Writer on the same bytes; messages per second, bytes per message
   on disk.
2. Middleware: this process publishes at RATE Hz on 4 topics (2 JointState, 1 Float64MultiArray,
   1 PointStamped per period) for DURATION s into the `recorder` executable (a separate process, with the
   EventsExecutor and with the SingleThreadedExecutor); counts what was published vs recorded (loss) and
   the recorder's CPU use (utime+stime from /proc over the publishing phase, in cores).

Run: .venv/bin/python bench/bench_recorder.py [--duration S] [--rate HZ] [--repeat N]
DDS stays on loopback; the ROS_DOMAIN_ID is ROS_DOMAIN_ID if set, else a random one in 150-199.
The machine is shared and noisy: compare figures measured side by side in one run (PERFORMANCE-NOTES).
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.randrange(150, 200)))
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='bench-roslog-'))
if sys.prefix not in os.environ.get('AMENT_PREFIX_PATH', '').split(':'):
    os.environ['AMENT_PREFIX_PATH'] = ':'.join(
        p for p in (sys.prefix, os.environ.get('AMENT_PREFIX_PATH')) if p)
sys.path.insert(0, str(REPO))

import rclpy  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from mcap.writer import CompressionType, Writer  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from dual_space_controller.bag import BagReader, BagWriter  # noqa: E402
from dual_space_controller.ros.cpu_guard import process_cpu_ns  # noqa: E402


def joint_state() -> JointState:
    m = JointState(name=['shoulder', 'elbow'], position=[0.1, 1.7], velocity=[0.01, -0.02],
                   effort=[1.5, -0.7])
    m.header.stamp.sec, m.header.frame_id = 1, ''
    return m


def bench_writer(n: int, repeat: int, tmp: Path) -> None:
    data = serialize_message(joint_state())
    print(f'== BagWriter, {n} JointState messages of {len(data)} B, median of {repeat}')
    rows = []
    for label, compression in (('BagWriter zstd', 'zstd'), ('BagWriter none', 'none')):
        rates, sizes = [], []
        for r in range(repeat):
            d = tmp / f'w-{compression}-{r}'
            t = time.time_ns()
            t0 = time.perf_counter()
            with BagWriter(d, compression=compression, max_chunk_duration_s=0.5) as bag:
                bag.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
                write = bag.write
                for i in range(n):
                    write('/joint_states', data, t + i, t + i)
            rates.append(n / (time.perf_counter() - t0))
            sizes.append(bag.mcap_path.stat().st_size / n)
            shutil.rmtree(d)
        rows.append((label, statistics.median(rates), statistics.median(sizes)))
    rates, sizes = [], []
    for r in range(repeat):
        path = tmp / f'plain-{r}.mcap'
        with path.open('wb') as f:
            t0 = time.perf_counter()
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start('ros2', 'bench')
            cid = w.register_channel('/joint_states', 'cdr', w.register_schema('x', 'ros2msg', b''))
            t = time.time_ns()
            for i in range(n):
                w.add_message(cid, t + i, data, t + i)
            w.finish()
            rates.append(n / (time.perf_counter() - t0))
        sizes.append(path.stat().st_size / n)
        path.unlink()
    rows.append(('mcap Writer zstd (reference)', statistics.median(rates), statistics.median(sizes)))
    for label, rate, size in rows:
        print(f'  {label:30s} {rate / 1e3:8.1f} k msg/s   {size:6.1f} B/msg on disk')


def _cpu_seconds(pid: int) -> float:
    ns = process_cpu_ns(pid)        # the process's CPU-time clock (ns, all threads)
    if ns is None:
        raise RuntimeError(f'process {pid} is gone')
    return ns * 1e-9


def bench_middleware(executor: str, rate: float, duration: float, tmp: Path) -> dict[str, float]:
    bag_dir = tmp / f'mw-{executor}'
    topics = {'/joint_states': joint_state(), '/joint_states_desired': joint_state(),
              '/effort_controller/commands': Float64MultiArray(data=[0.1, -0.2]), '/marker': PointStamped()}
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED='1')
    cmd = [sys.executable, '-m', 'dual_space_controller.bag.recorder_node', '--ros-args',
           '-p', f'output:={bag_dir}', '-p', 'topics:=[' + ', '.join(topics) + ']',
           '-p', 'discovery_period:=0.1', '-p', f'executor:={executor}']
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = Node('bench_talker', context=ctx)
    published = dict.fromkeys(topics, 0)
    try:
        pubs = {t: node.create_publisher(type(m), t, 1000) for t, m in topics.items()}
        deadline = time.monotonic() + 30
        while not all(p.get_subscription_count() for p in pubs.values()):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError('the recorder did not subscribe:\n' + (proc.communicate()[0] or ''))
            time.sleep(0.01)
        time.sleep(0.2)
        period = 1.0 / rate
        cpu0, t0 = _cpu_seconds(proc.pid), time.monotonic()
        next_t = t0
        late = 0
        while next_t - t0 < duration:
            for t, m in topics.items():
                pubs[t].publish(m)
                published[t] += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:
                late += 1
        wall = time.monotonic() - t0
        time.sleep(0.5)  # the last messages arrive
        cpu1 = _cpu_seconds(proc.pid)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    if proc.returncode != 0:
        raise RuntimeError(f'recorder exited with {proc.returncode}:\n{out}')
    with BagReader(bag_dir) as reader:
        recorded = {t: i.message_count for t, i in reader.topics().items()}
    shutil.rmtree(bag_dir)
    total_pub = sum(published.values())
    total_rec = sum(recorded.get(t, 0) for t in topics)
    return {'published': total_pub, 'recorded': total_rec, 'lost': total_pub - total_rec,
            'rate': total_pub / wall, 'cpu': (cpu1 - cpu0) / (wall + 0.5), 'late_periods': late}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--messages', type=int, default=200_000, help='messages for the BagWriter part')
    ap.add_argument('--repeat', type=int, default=3)
    ap.add_argument('--rate', type=float, default=1000.0, help='publishing rate per topic, Hz')
    ap.add_argument('--duration', type=float, default=5.0, help='publishing time per executor, s')
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='bench-recorder-'))
    try:
        bench_writer(a.messages, a.repeat, tmp)
        print(f'== recorder process, 4 topics x {a.rate:g} Hz for {a.duration:g} s through Fast DDS '
              f'(ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]}, loopback)')
        for executor in ('events', 'single'):
            r = bench_middleware(executor, a.rate, a.duration, tmp)
            print(f'  executor {executor:6s}: published {r["published"]:.0f} ({r["rate"]:.0f} msg/s), '
                  f'recorded {r["recorded"]:.0f}, lost {r["lost"]:.0f} '
                  f'({100 * r["lost"] / r["published"]:.2f} %), recorder CPU {r["cpu"]:.2f} core, '
                  f'publisher periods >1 late: {r["late_periods"]:.0f}')
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == '__main__':
    main()
