# mypy: allow-untyped-calls
"""Realtime cases: a rogue publisher flooding every input, a second well-formed publisher; their processes."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.tools.faults.base import (
    CONVERGED_ERROR,
    OUTAGE_ERROR_BOUND,
    ROGUE_DURATION,
    ROGUE_FRAME,
    ROGUE_RATE,
    SATURATED_EVERY,
    CaseResult,
    _fmt,
    _recovery,
)
from dual_space_controller.tools.faults.realtime_graph import Graph


def rogue_messages(joint_names: Sequence[str], m: int) -> list[tuple[str, str, Callable[[int], Any]]]:
    """The rogue's cycle: (topic key, the reason the receiver must give, builder(now_ns) -> message).

    Topic keys: ``joint_states`` and ``image_points`` (the controller's inputs), ``commands`` (the plant's),
    ``marker`` (the camera's). Every message is malformed or out of range; all carry frame_id ``rogue`` except
    the image messages with a stamp problem (which need a frame to be checked by stamp).
    """
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import JointState

    from dual_space_controller.ros import messages as ros_messages
    from dual_space_controller.ros import topics as ros_topics
    n = len(joint_names)
    names = list(joint_names)

    def js(nm: Sequence[str], q: Sequence[float], v: Sequence[float], lead: float = 0.0) -> Callable[[int], Any]:
        def build(now: int) -> Any:
            msg = JointState()
            msg.header.stamp = ros_messages.time_msg(max(0, now + round(lead * 1e9)))
            msg.header.frame_id = ROGUE_FRAME
            msg.name, msg.position, msg.velocity, msg.effort = list(nm), list(q), list(v), [0.0] * len(nm)
            return msg
        return build

    def img(values: Sequence[float], lead: float = 0.0, frame: str = ROGUE_FRAME) -> Callable[[int], Any]:
        def build(now: int) -> Any:
            return ros_messages.image_points_msg(max(0, now + round(lead * 1e9)), np.array(values, dtype=np.float64),
                                                 frame)
        return build

    def cmd(values: Sequence[float]) -> Callable[[int], Any]:
        def build(now: int) -> Any:
            return ros_messages.command_msg(np.array(values, dtype=np.float64))
        return build

    def marker(x: float, y: float) -> Callable[[int], Any]:
        def build(now: int) -> Any:
            p = PointStamped()
            p.header.stamp = ros_messages.time_msg(now)
            p.header.frame_id = ROGUE_FRAME
            p.point.x, p.point.y = x, y
            return p
        return build

    def garbage(now: int) -> Any:
        """Serialized bytes that are no message of the topic's type (a valid CDR header, then too little)."""
        return b'\x00\x01\x00\x00\xff\xff\xff'

    zeros, ones = [0.0] * n, [1.0] * n
    x_ok = [-0.57, 0.69] * m
    nan, inf = math.nan, math.inf
    return [
        ('joint_states', 'malformed', garbage),
        ('image_points', 'malformed', garbage),
        ('commands', 'malformed', garbage),
        ('marker', 'malformed', garbage),
        ('joint_states', 'unknown_joint', js([*names, 'rogue_joint'], [*zeros, 0.0], [*zeros, 0.0])),
        ('joint_states', 'missing_joint', js(names[:-1], zeros[:-1], zeros[:-1])),
        ('joint_states', 'wrong_size', js(names, zeros[:-1], zeros)),
        ('joint_states', 'non_finite', js(names, [nan, *zeros[1:]], zeros)),
        ('joint_states', 'non_finite', js(names, zeros, [inf, *zeros[1:]])),
        ('joint_states', 'out_of_range', js(names, zeros, [1e6, *zeros[1:]])),
        ('joint_states', 'stamp_backwards', js(names, ones, zeros, lead=-10.0)),
        ('joint_states', 'stamp_future', js(names, ones, zeros, lead=10.0)),
        ('image_points', 'wrong_size', img([])),
        ('image_points', 'wrong_size', img(x_ok * 2)),
        ('image_points', 'non_finite', img([nan, *x_ok[1:]])),
        ('image_points', 'non_finite', img([inf, *x_ok[1:]])),
        ('image_points', 'out_of_range', img([1e6, *x_ok[1:]])),
        ('image_points', 'stamp_backwards', img(x_ok, lead=-10.0, frame=ros_topics.FRAME_IMAGE)),
        ('image_points', 'stamp_future', img(x_ok, lead=10.0, frame=ros_topics.FRAME_IMAGE)),
        ('commands', 'wrong_length', cmd([1.0])),
        ('commands', 'wrong_length', cmd([1.0] * (n + 1))),
        ('commands', 'wrong_length', cmd([])),
        ('commands', 'non_finite', cmd([nan, *zeros[1:]])),
        ('commands', 'non_finite', cmd([inf, *zeros[1:]])),
        ('commands', 'saturated', cmd([1e9, *([-1e9] * (n - 1))])),
        ('marker', 'non_finite', marker(nan, 0.2)),
        ('marker', 'non_finite', marker(0.4, inf)),
    ]


#: Every node of the graph trusting any publisher (``peers.*: ''``): the content checks see every message.
ANY_PEER: dict[str, dict[str, Any]] = {
    'scara_plant': {'peers': {'controller': '', 'camera': ''}},
    'psd_camera': {'peers': {'plant': '', 'controller': ''}},
    'controller': {'peers': {'plant': '', 'camera': ''}},
}
#: The rogue case: the controller and the camera trust any publisher (their inputs meet the content checks);
#: the plant keeps its controller lock (the rogue's commands are refused, whatever they hold).
ROGUE_PEERS: dict[str, dict[str, Any]] = {k: v for k, v in ANY_PEER.items() if k != 'scara_plant'}
#: The stranger's well-formed commands (N m): far from the controller's, so an applied one would show.
STRANGER_TORQUE = (3.0, -3.0)
STRANGER_RATE = 200.0      #: Hz, per topic
STRANGER_DURATION = 2.0    #: s


def _wait_for_subscribers(prog: str, pubs: Sequence[tuple[Any, int]], timeout: float = 30.0) -> bool:
    """Wait until each publisher has its number of subscriptions; False (error on stderr) after ``timeout`` s.

    Then 0.5 s more, for the other side of the discovery.
    """
    end = time.monotonic() + timeout
    while any(p.get_subscription_count() < n for p, n in pubs):
        if time.monotonic() > end:
            print(f'{prog}: error: the nodes did not subscribe within {timeout:g} s', file=sys.stderr)
            return False
        time.sleep(0.05)
    time.sleep(0.5)
    return True


def stranger_main(argv: Sequence[str]) -> int:
    """The stranger process: well-formed commands and joint states from a second node; write the counts, exit 0."""
    ap = argparse.ArgumentParser(prog='faults stranger')
    ap.add_argument('--counts', required=True, help='JSON file of the messages sent per topic')
    ap.add_argument('--joints', default='joint1,joint2')
    args = ap.parse_args(list(argv))
    import rclpy
    from rclpy.node import Node
    from rclpy.utilities import try_shutdown
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from dual_space_controller.ros import messages as ros_messages
    from dual_space_controller.ros import topics as ros_topics
    rclpy.init(args=['stranger'])
    node = Node('stranger')
    qos = ros_topics.LOOP_QOS
    cmd_pub = node.create_publisher(Float64MultiArray, ros_topics.TOPIC_COMMANDS, qos)
    js_pub = node.create_publisher(JointState, ros_topics.TOPIC_JOINT_STATES, qos)
    names = args.joints.split(',')
    sent = {'commands': 0, 'joint_states': 0}
    cmd = Float64MultiArray(data=list(STRANGER_TORQUE))
    js = JointState(name=names, position=[0.0] * len(names), velocity=[0.0] * len(names), effort=[0.0] * len(names))
    js.header.frame_id = ROGUE_FRAME       # well-formed; the frame only lets the case's decoder skip it
    try:
        if not _wait_for_subscribers('stranger', [(cmd_pub, 1), (js_pub, 1)]):
            return 1
        t_start = time.time_ns()
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < STRANGER_DURATION:
            cmd_pub.publish(cmd)
            js.header.stamp = ros_messages.time_msg(time.time_ns())
            js_pub.publish(js)
            sent['commands'] += 1
            sent['joint_states'] += 1
            k += 1
            delay = t0 + k / STRANGER_RATE - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        t_end = time.time_ns()
        time.sleep(0.5)
        Path(args.counts).write_text(json.dumps({'sent': sent, 'start_ns': t_start, 'end_ns': t_end}, indent=1))
    finally:
        node.destroy_node()
        try_shutdown()
    return 0


def rogue_main(argv: Sequence[str]) -> int:
    """The rogue publisher process: wait for the nodes' subscriptions, flood, write the counts, exit 0."""
    ap = argparse.ArgumentParser(prog='faults rogue')
    ap.add_argument('--rate', type=float, default=ROGUE_RATE, help='messages per second, all topics')
    ap.add_argument('--duration', type=float, default=ROGUE_DURATION)
    ap.add_argument('--counts', required=True, help='JSON file of the messages sent per topic and reason')
    ap.add_argument('--joints', default='joint1,joint2')
    ap.add_argument('--points', type=int, default=1)
    args = ap.parse_args(list(argv))
    import rclpy
    from geometry_msgs.msg import PointStamped, PoseArray
    from rclpy.node import Node
    from rclpy.utilities import try_shutdown
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from dual_space_controller.ros import topics as ros_topics
    rclpy.init(args=['rogue'])
    node = Node('rogue_publisher')
    qos = ros_topics.LOOP_QOS
    pubs = {'joint_states': node.create_publisher(JointState, ros_topics.TOPIC_JOINT_STATES, qos),
            'image_points': node.create_publisher(PoseArray, ros_topics.TOPIC_IMAGE_POINTS, qos),
            'commands': node.create_publisher(Float64MultiArray, ros_topics.TOPIC_COMMANDS, qos),
            'marker': node.create_publisher(PointStamped, ros_topics.TOPIC_MARKER, qos)}
    need = {'joint_states': 2, 'image_points': 1, 'commands': 1, 'marker': 2}   # (+ the collector's)
    cycle = rogue_messages(args.joints.split(','), args.points)
    sent: dict[str, int] = {}
    try:
        if not _wait_for_subscribers('rogue', [(pubs[k], n) for k, n in need.items()]):
            return 1
        t_start = time.time_ns()
        period = 1.0 / args.rate
        t0 = time.monotonic()
        k = 0
        i = 0
        while time.monotonic() - t0 < args.duration:
            topic, reason, build = cycle[i % len(cycle)]
            i += 1
            if reason == 'saturated' and (i // len(cycle)) % SATURATED_EVERY:
                continue
            pubs[topic].publish(build(time.time_ns()))
            key = f'{topic}.{reason}'
            sent[key] = sent.get(key, 0) + 1
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        t_end = time.time_ns()
        time.sleep(1.0)                  # reliable delivery: keep the writers alive for retransmissions
        Path(args.counts).write_text(json.dumps({'sent': sent, 'start_ns': t_start, 'end_ns': t_end,
                                                 'messages': k}, indent=1))
    finally:
        node.destroy_node()
        try_shutdown()
    return 0


def stranger_publisher(run_dir: Path) -> CaseResult:
    """A second, well-formed publisher of commands and joint states (realtime, default peers).

    Injected: while the arm tracks the line (realtime), a process with another node name publishes well-formed
    commands of [3, -3] N m and well-formed joint states (q = 0) at 200 Hz each for 2 s.
    Holds: the plant applies commands from its controller only -- the stranger's are refused and counted
    (``rejected.foreign_publisher``), no applied torque equals the stranger's; the controller refuses the
    stranger's joint states likewise; the arm holds (true error below 5 mV: the stranger's messages cost the
    loop CPU) and tracks below 1.3 mV after it.
    """
    res = CaseResult('stranger_publisher')
    counts_file = run_dir / 'stranger_counts.json'
    with Graph('line', run_dir) as g:
        if not g.tracking_first(res, 0.5):
            return res
        log = g.run_intruder(res, 'stranger', counts_file, 2.0)
        if log is None:
            return res
        plant, ctl = g.last_status('scara_plant'), g.last_status('controller')
        refused_cmd = int(plant.get('rejected.foreign_publisher', '-1'))
        refused_js = int(ctl.get('joint_state.rejected.foreign_publisher', '-1'))
        res.check('the stranger\'s commands refused and counted by the plant', 0 < refused_cmd
                  <= log['sent']['commands'], f"{refused_cmd} of {log['sent']['commands']} refused")
        res.check('the stranger\'s joint states refused and counted by the controller', 0 < refused_js
                  <= log['sent']['joint_states'], f"{refused_js} of {log['sent']['joint_states']} refused")
        applied = [e for _, _, _, e in g.js if len(e) == 2 and (float(e[0]), float(e[1])) == STRANGER_TORQUE]
        res.check('no applied torque is the stranger\'s', not applied and bool(g.js),
                  f'{len(applied)} of {len(g.js)} joint states with effort {list(STRANGER_TORQUE)} N m')
        st = g.state_stamps()
        err = g.true_error()
        during = (st >= log['start_ns']) & (st <= log['end_ns'])
        peak = float(np.nanmax(err[during])) if during.any() else math.nan
        final = float(err[-1]) if err.size else math.nan
        res.check(f'the arm holds during it (true error below {OUTAGE_ERROR_BOUND:g} V) and tracks below '
                  f'{CONVERGED_ERROR:g} V after it', peak < OUTAGE_ERROR_BOUND and final < CONVERGED_ERROR
                  and g.tracking_at_end(), f'peak error during it {peak:.3g} V, final {final:.3g} V; {g.end_phases()}')
        g.common_checks(res)
        res.figures |= {'peak error': f'{_fmt(peak, "V")} during it',
                        'messages rejected': f'{refused_cmd} commands, {refused_js} joint states'}
    return res


def rogue_publisher(run_dir: Path) -> CaseResult:
    """A rogue publisher floods every input topic (realtime).

    Injected: a rogue process publishes 1000 malformed or out-of-range messages per second for 2 s on every
    input topic while the arm tracks the line (realtime): joint states with unknown or missing joints, wrong
    sizes, NaN, inf, |v| = 1e6 rad/s, stamps 10 s in the past or future; image points with the wrong number of
    points, inf or a single NaN, 1e6 V, stamps in the past or future; commands of the wrong length, NaN, inf and
    (4 per second) 1e9 N m; marker positions with NaN or inf. The controller and the camera run with
    ``peers.*: ''`` (any publisher), so that each message meets their content checks; the plant keeps its lock on
    the controller's publisher (the plant's content checks and saturation are the lockstep test's, in
    test_faults_ros.py).
    Holds: no node crashes or logs a traceback; every rejected message is counted by reason on the status topics
    (marker messages exactly as many as were sent; joint states and image points, keep-last 100 realtime inputs,
    at least one and at most as many); every rogue command is refused by the plant as not its controller's;
    after the flood the arm tracks again below 1.3 mV.
    """
    res = CaseResult('rogue_publisher')
    counts_file = run_dir / 'rogue_counts.json'
    with Graph('line', run_dir, nodes=ROGUE_PEERS) as g:
        if not g.tracking_first(res, 0.5):
            return res
        rogue_log = g.run_intruder(res, 'rogue', counts_file, 3.0)
        if rogue_log is None:
            return res
        sent: dict[str, int] = rogue_log['sent']
        ctl, cam, plant = g.last_status('controller'), g.last_status('psd_camera'), g.last_status('scara_plant')

        def got(status: Mapping[str, str], key: str) -> int:
            return int(status.get(key, '-1'))

        exact, bounded = [], []
        commands_sent = 0
        for key, n in sorted(sent.items()):
            topic, reason = key.split('.', 1)
            if topic == 'image_points':
                bounded.append((key, n, got(ctl, f'image.rejected.{reason}')))
            elif topic == 'marker':
                exact.append((key, n, got(cam, f'rejected.{reason}')))
            elif topic == 'joint_states':
                bounded.append((key, n, got(ctl, f'joint_state.rejected.{reason}')))
            else:
                commands_sent += n
        queued, latest = _merge(exact), _merge(bounded)
        res.check('marker messages: every one rejected and counted by reason',
                  all(c == n for _, n, c in queued), '; '.join(f'{k}: {c}/{n}' for k, n, c in queued))
        res.check('joint states and image points (keep-last 100 realtime inputs: a flood may overflow them): each '
                  'reason counted, never more than sent',
                  all(0 < c <= n for _, n, c in latest), '; '.join(f'{k}: {c}/{n}' for k, n, c in latest))
        refused = got(plant, 'rejected.foreign_publisher')
        res.check('every command (malformed, non-finite, 1e9 N m) refused by the plant as not its controller\'s',
                  0 < refused <= commands_sent, f'{refused} refused of {commands_sent} sent')
        st = g.state_stamps()
        err = g.true_error()
        during = (st >= rogue_log['start_ns']) & (st <= rogue_log['end_ns'])
        peak = float(np.nanmax(err[during])) if during.any() else math.nan
        rec = _recovery(st, err, int(rogue_log['end_ns']), CONVERGED_ERROR)
        res.check(f'tracking below {CONVERGED_ERROR:g} V after the flood', rec is not None and g.tracking_at_end(),
                  f'{_fmt(rec, "s")} after it; peak error during it {peak:.3g} V; {g.end_phases()}')
        g.common_checks(res)
        total = sum(c for _, _, c in queued) + sum(c for _, _, c in latest)
        res.figures |= {'recovery time': f'{_fmt(rec, "s")} after the flood',
                        'peak error': f'{_fmt(peak, "V")} during the flood',
                        'messages rejected': f'{total} of {rogue_log["messages"]} sent (by the receivers\' counters)'}
    return res


def _merge(rows: Sequence[tuple[str, int, int]]) -> list[tuple[str, int, int]]:
    """(key, sent, counted): the sent counts of rows with the same key summed (builders share reasons)."""
    out: dict[str, list[int]] = {}
    for key, n, c in rows:
        cur = out.setdefault(key, [0, c])
        cur[0] += n
    return [(k, v[0], v[1]) for k, v in out.items()]


