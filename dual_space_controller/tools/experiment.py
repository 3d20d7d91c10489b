# mypy: allow-untyped-calls
"""``experiment``: run a scenario on the ROS 2 graph (plant, camera, controller) and report like ``simulate``.

    experiment --scenario line|ellipse|FILE.yaml --mode lockstep|realtime [--duration S] [--params-file FILE ...]
               [--out DIR] [--in-process] [--layout composed|separate] [--recorder-process] [--priority N]
               [--cpu-latency US] [--no-plots] [--no-report] [--hosts local|netns] [--netem SPEC] [--dds-heartbeat S]

The parameter files are the scenario's (:func:`~dual_space_controller.tools.scenario.scenario_files`), validated
first with :func:`~dual_space_controller.tools.scenario.load_scenario` (a bad file: the reason on stderr, exit 1).
The nodes then run as processes (``python -m sim_plant.plant_node --ros-args --params-file F1 ... -p mode:=...
-p duration:=...``, likewise ``sim_plant.camera_node`` and ``dual_space_controller.ros.controller_node``), each
with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and the runner's ``ROS_DOMAIN_ID``, output in
``DIR/<process>.log``. ``--layout composed`` (the default in lockstep): plant and camera as one process,
``sim_plant.sim_hardware`` (two process boundaries a step instead of three), and the recorder rides in the
controller's process (``dual_space_controller.ros.controller_recorder``; ``--recorder-process``: a process of its
own, as always in the separate layout and in realtime). ``--in-process``: the three nodes
on one loop in this process, their messages handed over in it (``ros/polling.LocalBus``), recorded in lockstep by a
recorder riding along in it (:mod:`~dual_space_controller.tools.in_process`; the same bag). In realtime mode the
node processes (and this process while it collects) run under SCHED_FIFO ``--priority`` (default 20; 0: normal
scheduling; refused without the privilege: a warning). While they run, the CPUs are asked to wake within
``--cpu-latency`` us (PM QoS; default 0: idle CPUs poll; :class:`~dual_space_controller.ros.realtime.CpuLatency`).

The plant ends the run itself after ``duration``; then the other processes are stopped with SIGINT, SIGTERM
after 5 s, SIGKILL after 5 s more. The exit status is 1 if any node failed (non-zero exit, a crash, or no end
within the time limit), else 0. Outputs (as ``simulate``): ``DIR/metrics.json``, ``DIR/timeseries.csv`` (one row
per control step, the columns of :func:`~dual_space_controller.tools.offline.timeseries_columns`),
``DIR/meta.json``, the plots and ``DIR/summary.md``, computed from the published messages (the true Lyapunov
function from the scenario's plant model, as the offline loop does); ``metrics.json`` also has the plant's loop
statistics (``plant_loop``: steps/s in lockstep; lateness, misses and latency in realtime). Default DIR:
``out/<scenario>-<mode>``. The time series is :func:`~dual_space_controller.tools.run_table.scenario_table` of
the recording: the bag's (:func:`report_from_bag`), or that of an in-process collector node (``--no-record``,
``--in-process`` in realtime; with both, the collector's table is the bag's cross-check).

``--hosts netns``: the graph across hosts (:mod:`~dual_space_controller.tools.hosts`): plant and camera, the
controller, the recorder (or this process's collector) each in a network namespace of the run, DDS over veth
links; ``--netem SPEC``: the controller's link through the relay of
:mod:`~dual_space_controller.tools.netem_relay`. ``metrics.json: hosts`` has what crossed each link.

Extending: :func:`run_experiment` takes ``extra`` child processes (:class:`ChildSpec`, e.g. :func:`recorder_spec`),
started first and, with ``subscribes``, counted in ``wait_for_subscribers``. Exit status 0, 1 on errors, 2 on usage.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.core.errors import DscError
from dual_space_controller.ros.realtime import CpuLatency
from dual_space_controller.ros.realtime import pinned as realtime_pinned
from dual_space_controller.tools.bag_tools import bag_to_run, recording_completeness, write_run_meta
from dual_space_controller.tools.collector import (
    drain,
    spin_for,
    start_collector,
    stop_collector,
)
from dual_space_controller.tools.dds_profile import HEARTBEAT_PERIOD
from dual_space_controller.tools.graph import (
    LAYOUTS,
    REALTIME_PRIORITY,
    RECORDER_NICE,
    RELAY_PRIORITY,
    cpu_layout,
    node_specs,
    recorder_spec,
    time_limit,
)
from dual_space_controller.tools.harness import (
    STOP_TIMEOUT,
    Child,
    ChildSpec,
    Interruption,
    child_env,
    fifo,
    one_realtime_graph,
    start_child,
    stop_all,
    supervise,
)
from dual_space_controller.tools.hosts import (
    HOSTS,
    HostsError,
    LinkCounters,
    NetnsHosts,
    link_report,
    shared_memory_maps,
    wait_relay,
)
from dual_space_controller.tools.in_process import run_in_process
from dual_space_controller.tools.metrics import compute_metrics
from dual_space_controller.tools.netem_relay import parse_spec
from dual_space_controller.tools.progress import Progress
from dual_space_controller.tools.recording import Recording
from dual_space_controller.tools.report import write_report
from dual_space_controller.tools.run_table import scenario_table
from dual_space_controller.tools.scenario import Scenario, load_scenario

# ---------------------------------------------------------------------------------------------------------
# The run


@dataclass
class ExperimentResult:
    """A finished (or interrupted) run on the graph."""

    status: int
    table: dict[str, np.ndarray] | None
    metrics: dict[str, Any] | None
    meta: dict[str, Any] | None
    recording: Recording | None
    children: dict[str, int]
    errors: list[str]
    wall_time: float
    interrupted: str | None = None                 #: the signal that stopped the run, if one did
    nodes: dict[str, Any] = field(default_factory=dict)   #: each node's stats file (published counts, loop)
    hosts: dict[str, Any] = field(default_factory=dict)   #: --hosts netns: what crossed each link (link_report)
    layout: str = ''                               #: the node processes: composed, separate or in-process
    cpu_latency: dict[str, Any] = field(default_factory=dict)  #: the CPU wake-up latency request (CpuLatency)


def default_layout(mode: str) -> str:
    """``composed`` in lockstep (two process boundaries a step instead of three), ``separate`` in realtime."""
    return 'composed' if mode == 'lockstep' else 'separate'


def run_experiment(scn: Scenario, mode: str, duration: float, run_dir: Path, *, in_process: bool = False,
                   extra: Sequence[ChildSpec] = (), env: Mapping[str, str] | None = None,
                   priority: int = REALTIME_PRIORITY, log: Any = None, collect: bool = True,
                   interruption: Interruption | None = None, hosts: NetnsHosts | None = None,
                   netem: str = '', layout: str | None = None, cpu_latency_us: int = 0) -> ExperimentResult:
    """Run the three nodes (processes, or in-process) with ``extra`` children; return what was recorded.

    ``collect``: an in-process collector records what the nodes publish and the table is built from it (else
    the caller reads the recording of an ``extra`` recorder: nothing grows in this process's memory, and this
    process does not run rclpy at all, so in realtime it supervises under SCHED_FIFO above the nodes, where
    nothing can starve it). ``priority``: SCHED_FIFO priority of the node processes in realtime mode (0: normal
    scheduling; not in-process, where it would apply to this process). ``interruption``: SIGINT/SIGTERM of the
    caller end the run early (the children are stopped; ``interrupted`` says which signal). ``hosts``: the
    run's network namespaces (:mod:`~dual_space_controller.tools.hosts`, entered by the caller): each node
    process runs in its host's, the collector in this thread joined to the base namespace; ``netem``: the spec
    of the relay on the controller's link (``hosts`` made with ``relay=True``); the link counters and the
    relay's counts are in ``metrics['hosts']``. ``layout``: the node processes (:func:`~.graph.node_specs`;
    default: :func:`default_layout`). ``cpu_latency_us``: the CPUs' wake-up latency asked for while the node
    processes run (:class:`~dual_space_controller.ros.realtime.CpuLatency`; -1: none), ``metrics['cpu_latency']``.
    """
    say = log or (lambda text: print(f'experiment: {text}', file=sys.stderr, flush=True))
    run_dir.mkdir(parents=True, exist_ok=True)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # this process runs ROS 2 code too
    realtime = mode == 'realtime'
    layout = 'in-process' if in_process else layout or default_layout(mode)
    for f in run_dir.glob('*_stats.json'):
        f.unlink()
    t_start = time.monotonic()
    limit = time_limit(mode, duration)
    errors: list[str] = []
    statuses: dict[str, int] = {}
    collector: Any = None
    link: dict[str, Any] = {}
    before: dict[str, LinkCounters] = {}
    shm: dict[str, list[str]] = {}
    cpu_latency: dict[str, Any] = {}
    if in_process:
        if hosts is not None:
            raise DscError('--hosts netns runs the nodes as processes: not with --in-process')
        collector, statuses, errors = run_in_process(scn, mode, duration, run_dir, extra, collect)
    else:
        loop_cpus, other_cpus = cpu_layout() if realtime else ([], [])
        subscribers = [s for s in extra if s.subscribes]
        # the composed layout: a recorder in the controller's process (not across --hosts: it has a host of its own)
        inside = next((s for s in extra if s.recorder is not None), None) if layout == 'composed' and not hosts \
            else None
        for s in subscribers:
            if realtime:
                s.nice = RECORDER_NICE if s.nice is None else s.nice
                s.cpus = s.cpus or other_cpus
        specs = [*(s for s in extra if s is not inside),
                 *node_specs(list(scn.files), mode, duration, len(subscribers), None if collect else (),
                             priority if realtime else 0, layout=layout, recorder=inside.recorder if inside else None,
                             wait_for_nodes=[s.node for s in subscribers if s.node], loop_cpus=loop_cpus,
                             other_cpus=other_cpus, stats_dir=run_dir, max_wall_time=limit + 2 * STOP_TIMEOUT)]
        children: list[Child] = []
        ctx: Any = None
        executor: Any = None
        relay: Child | None = None
        joined = contextlib.ExitStack()      # the realtime lock, the base namespace: closed in the finally
        if (cpu_latency := joined.enter_context(CpuLatency(cpu_latency_us)).as_dict())['refused']:
            say(f"note: --cpu-latency {cpu_latency_us}: not requested ({cpu_latency['refused']})")
        if collect and hosts is not None:
            joined.enter_context(hosts.joined('base'))
        try:
            if realtime:
                joined.enter_context(one_realtime_graph(say))
            environment = child_env(env)
            if hosts is not None:
                say(f'hosts: {hosts.describe()}')
                before = {h: hosts.counters(h) for h in HOSTS}
                if hosts.relay:
                    events = run_dir / 'netem_relay.events'
                    events.unlink(missing_ok=True)
                    relay = start_child(ChildSpec('netem_relay', hosts.relay_argv(
                        netem, events, priority=RELAY_PRIORITY if realtime and priority else 0), cpus=loop_cpus),
                        run_dir, environment)
                    wait_relay(relay.proc, run_dir / 'netem_relay.log')
            if collect:
                ctx, executor, collector = start_collector(mode)
            for spec in specs:
                children.append(start_child(spec, run_dir, environment, hosts))
            between = None if executor is None else (lambda: spin_for(executor, 0.05))
            # realtime and not collecting: supervise above the nodes, off their CPU (this thread only sleeps and
            # waits); both undone after the run
            with realtime_pinned(other_cpus if not collect else ()), \
                    fifo(min(priority + 10, 98) if realtime and priority and not collect else 0, say):
                errors += supervise(children, children[-1], limit, interruption, between=between)
                if executor is not None:
                    drain(executor, collector.rec)
                shm = {c.name: shared_memory_maps(c.proc.pid) for c in children if c.proc.poll() is None}
                statuses = stop_all(children)       # the nodes, then the recorders: before dropping priority
            for c in children:
                if c.signals[1:]:
                    errors.append(f'{c.name} needed {", ".join(c.signals)} to stop')
        finally:
            for c in children:
                if c.proc.poll() is None:
                    statuses[c.name] = c.stop()
            if executor is not None:
                stop_collector(ctx, executor, collector)
            joined.close()
            if relay is not None:
                rc = relay.stop()
                if rc != 0:
                    errors.append(f'netem_relay exited with status {rc} (see {run_dir / "netem_relay.log"})')
            if hosts is not None:
                link = link_report(hosts, before, run_dir / 'netem_relay.events' if relay else None, netem)
                link['shared_memory'] = shm
    wall = time.monotonic() - t_start
    interrupted = interruption.signal if interruption is not None else None
    for name, rc in statuses.items():
        if rc != 0 and not (interrupted and rc in (-2, -15, 130)):
            errors.append(f'{name} exited with status {rc}' + ('' if in_process else
                                                              f' (see {run_dir / (name + ".log")})'))
    nodes = {f.name[:-len('_stats.json')]: json.loads(f.read_text()) for f in sorted(run_dir.glob('*_stats.json'))}
    rec = collector.rec if collector is not None else None
    table = metrics = meta = None
    if rec is not None and not errors:
        rec.decode(list(scn.controller['joint_names']))
        try:
            table, meta = scenario_table(rec, scn, mode)
            metrics = compute_metrics(table, meta)
        except DscError as e:
            errors.append(str(e))
    if metrics is not None and rec is not None:
        metrics['messages'] = {'joint_states': len(rec.joint_states), 'image_points': len(rec.images),
                               'controller_state': len(rec.states), 'commands': len(rec.commands)}
    if metrics is not None:
        # cpu_latency: what the runner asked for while the nodes ran
        metrics |= {'mode': mode, 'in_process': in_process, 'layout': layout, 'cpu_latency': cpu_latency}
        metrics['wall_time_s'] = wall
        metrics['steps_per_second'] = metrics['steps'] / wall
        if 'scara_plant' in nodes:
            metrics['plant_loop'] = nodes['scara_plant']
        if link:
            metrics['hosts'] = link
    for text in errors:
        say(f'error: {text}')
    return ExperimentResult(1 if errors else 0, table, metrics, meta, rec, statuses, errors, wall, interrupted,
                            nodes, link, layout, cpu_latency)


# ---------------------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``experiment``."""
    ap = argparse.ArgumentParser(prog='experiment', description='Run a scenario on the ROS 2 graph (plant, '
                                 'PSD camera and controller nodes) and write the same report as simulate.')
    ap.add_argument('--scenario', default='line', help="'line', 'ellipse' or a scenario YAML file")
    ap.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep', help='time mode')
    ap.add_argument('--duration', type=float, default=None, help='seconds to run (default: the scenario)')
    ap.add_argument('--params-file', action='append', default=[], metavar='FILE',
                    help='ROS 2 parameter file applied after the scenario (repeatable; later wins)')
    ap.add_argument('--out', default=None, help='output directory (default: out/<scenario>-<mode>)')
    ap.add_argument('--in-process', action='store_true',
                    help='run the three nodes on one loop here (recorded by a recorder riding along, in lockstep)')
    ap.add_argument('--layout', choices=LAYOUTS, default=None,
                    help='the node processes: composed (plant and camera in one sim_hardware process; lockstep '
                         'only) or separate (each node its own); default: composed in lockstep, else separate')
    ap.add_argument('--cpu-latency', type=int, default=0, metavar='US', help='while the nodes run, CPUs wake '
                    'within US us (PM QoS; default 0: idle CPUs poll instead of halting; -1: no request; needs root)')
    ap.add_argument('--priority', type=int, default=REALTIME_PRIORITY,
                    help=f'realtime: SCHED_FIFO priority of the nodes, 0: normal (default {REALTIME_PRIORITY})')
    ap.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    ap.add_argument('--bag', default=None, metavar='DIR',
                    help='record every topic of the run into this bag directory (default: '
                         'bags/<scenario>-<mode>-<timestamp>); the report is computed from the bag')
    ap.add_argument('--no-record', action='store_true',
                    help='do not record (the report then comes from the in-process collector)')
    ap.add_argument('--recorder-process', action='store_true', help='layout composed: the recorder as a process '
                    "of its own (default: in the controller's, controller_recorder)")
    ap.add_argument('--hosts', choices=('local', 'netns'), default='local',
                    help='netns: the robot side (plant, camera), the controller and the recorder/collector each in '
                         'a network namespace of the run, DDS over veth links on a private subnet (needs root)')
    ap.add_argument('--netem', default='', metavar='SPEC',
                    help='with --hosts netns: a link fault on the controller\'s link, netem\'s words: "delay 2ms '
                         '0.5ms loss 1%%", "partition 0.5s at 4s" (a user-space relay: see README)')
    ap.add_argument('--dds-heartbeat', type=float, default=HEARTBEAT_PERIOD, metavar='S',
                    help='with --hosts netns: heartbeat period of the reliable writers (default '
                         f'{HEARTBEAT_PERIOD:g} s; 0: Fast DDS\'s default, 3 s: see README)')
    ap.add_argument('--no-report', action='store_true',
                    help='record only: the bag gets the run\'s meta and is checked for completeness, no report is '
                         'built (for long runs: building it holds the whole run in memory; `report BAG` later)')
    ap.add_argument('--accept-incomplete', action='store_true',
                    help='exit 0 even when the bag lacks messages the nodes published (the report says so)')
    return ap


def scenario_meta(scn: Scenario) -> dict[str, Any]:
    """The report's meta of a scenario (theta_true from the plant's inertial parameters), without a recording."""
    from dual_space_controller.core.config import build_config
    from dual_space_controller.core.controller import DualSpaceController
    from dual_space_controller.tools.metrics import run_meta
    from sim_plant.plant import ScaraPlant

    ctrl = DualSpaceController(build_config(scn.controller))
    try:
        theta_true = ctrl.reg.base_from_inertial(ScaraPlant.from_params(scn.plant).true_inertial_parameters())
    except ValueError:
        theta_true = np.full(ctrl.n_theta, np.nan)
    return run_meta(scn, theta_true)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``experiment`` executable.

    Exit status: 0 on success; 1 on any error (a node failed, the recording is incomplete without
    ``--accept-incomplete``, the bag cannot be reported); 130 when interrupted by SIGINT or SIGTERM (after the
    children are stopped, the bag is closed with the run's meta and the report of what ran is written).
    """
    args = build_parser().parse_args(argv)
    try:
        for f in args.params_file:
            if not Path(f).is_file():
                raise DscError(f'--params-file {f}: no such file')
        overrides = {} if args.duration is None else {'experiment': {'duration': args.duration}}
        scn = load_scenario(args.scenario, [str(Path(f).resolve()) for f in args.params_file], overrides)
    except (DscError, ValueError, OSError) as e:
        print(f'experiment: error: {e}', file=sys.stderr)
        return 1
    if args.netem:
        try:
            parse_spec(args.netem)
        except ValueError as e:
            print(f'experiment: error: --netem: {e}', file=sys.stderr)
            return 1
        if args.hosts != 'netns':
            print('experiment: error: --netem needs --hosts netns (the fault is on the controller\'s link)',
                  file=sys.stderr)
            return 1
    duration = float(scn.experiment['duration'])
    out = Path(args.out) if args.out else Path('out') / f'{scn.name}-{args.mode}'
    record = not args.no_record and not (args.in_process and args.mode == 'realtime')
    if args.in_process and (args.recorder_process or args.hosts == 'netns'):
        print(f"experiment: error: {'--hosts netns' if args.hosts == 'netns' else '--recorder-process'} runs "
              'processes: not with --in-process (whose recorder rides along in the process)', file=sys.stderr)
        return 1
    if not args.no_record and not record:
        print('experiment: note: --in-process realtime runs are not recorded (in realtime the recorder is a '
              'process of its own)', file=sys.stderr)
    bag = (Path(args.bag) if args.bag else
           Path('bags') / f'{scn.name}-{args.mode}-{time.strftime("%Y%m%d-%H%M%S")}').resolve()
    extra: list[ChildSpec] = []
    if record:
        if bag.exists() and any(bag.iterdir()):
            print(f'experiment: error: bag directory {bag} exists and is not empty', file=sys.stderr)
            return 1
        bag.parent.mkdir(parents=True, exist_ok=True)
        extra.append(recorder_spec(bag, composable=not args.recorder_process))
    with Interruption() as interruption:
        try:
            with (NetnsHosts(relay=bool(args.netem), heartbeat=args.dds_heartbeat) if args.hosts == 'netns'
                  else contextlib.nullcontext()) as hosts:
                res = run_experiment(scn, args.mode, duration, out.resolve(), in_process=args.in_process,
                                     priority=args.priority, extra=extra, collect=not record,
                                     interruption=interruption, hosts=hosts, netem=args.netem, layout=args.layout,
                                     cpu_latency_us=args.cpu_latency)
        except HostsError as e:
            print(f'experiment: error: --hosts netns: {e}', file=sys.stderr)
            return 1
        except (DscError, ValueError, OSError) as e:
            print(f'experiment: error: {e}', file=sys.stderr)
            return 1
        interrupted = res.interrupted or interruption.signal
        if interrupted:
            print('experiment: interrupted', file=sys.stderr, flush=True)
        if res.status != 0 and not interrupted:
            return 1
        if record and args.no_report:
            return _record_only(bag, scn, args, res, interrupted)
        if record:
            try:
                table, metrics, meta = report_from_bag(bag, scn, args.mode, res)
            except (DscError, ValueError, OSError) as e:
                print(f'experiment: error: the recording {bag} cannot be reported: {e}', file=sys.stderr)
                return 130 if interrupted else 1
        elif res.table is None or res.metrics is None or res.meta is None:
            return 130 if interrupted else 1
        else:
            table, metrics, meta = res.table, res.metrics, res.meta
        if interrupted:
            meta = dict(meta) | {'notes': [*meta.get('notes', []), f'interrupted by {interrupted}']}
        paths = write_report(out, table, metrics, meta, plots=not args.no_plots)
    m = metrics
    rt = m.get('plant_loop')
    rt_info = ''
    if rt and args.mode == 'realtime':
        rt_info = (f", state-to-command latency median {_ms(rt.get('latency_median_ms'))}, p99 "
                   f"{_ms(rt.get('latency_p99_ms'))}, missed periods {_share(rt.get('missed_share'))}, commands "
                   f"missing at a deadline {_share(rt.get('missing_command_share'))}")
    link = m.get('hosts')
    if link:
        c = link['links'].get('ctrl', {})
        rt_info += (f", across hosts: the controller's veth {c.get('rx_packets', 0)} packets in, "
                    f"{c.get('tx_packets', 0)} out")
        if link.get('relay'):
            drops = sum(d['dropped_loss'] + d['dropped_partition'] for d in link['relay'].values())
            fwd = sum(d['forwarded'] for d in link['relay'].values())
            rt_info += f", relay ({link['netem']}) forwarded {fwd} frames, dropped {drops}"
    rec_info = ''
    complete = m.get('recording')
    if complete is not None:
        rec_info = ', ' + complete['summary']
    where = (', in-process' if args.in_process else '') + (', hosts netns' if args.hosts == 'netns' else '')
    print(f"experiment: {scn.name} ({args.mode}{where}): t_v = {m['t_v']} s, "
          f"t_r = {m['t_r']} s, image error RMS (last 2 s) = {m['image_error_rms_last_2s']:.3e} V, "
          f"{m['steps']} steps in {m['wall_time_s']:.1f} s ({m['steps_per_second']:.0f} steps/s){rt_info}"
          f"{rec_info} -> {paths['metrics'].parent}" + (f", bag {bag}" if record else ''))
    return _exit_status(interrupted, complete, args.accept_incomplete)


def _record_only(bag: Path, scn: Scenario, args: argparse.Namespace, res: ExperimentResult,
                 interrupted: str | None) -> int:
    """``--no-report``: the run's meta into the bag and its completeness (streamed from the bag), one line."""
    _store_meta(bag, scn, args.mode, res)
    complete = recording_completeness(bag, res.nodes)
    print(f"experiment: {scn.name} ({args.mode}): recorded, no report (--no-report): {complete['summary']}, "
          f"{res.wall_time:.1f} s -> bag {bag} (report: `report {bag}`)", flush=True)
    return _exit_status(interrupted, complete, args.accept_incomplete)


def _exit_status(interrupted: str | None, complete: Mapping[str, Any] | None, accept_incomplete: bool) -> int:
    """130 when interrupted; 1 (the error on stderr) for an incomplete recording not accepted; else 0."""
    if interrupted:
        return 130
    if complete is not None and not complete['complete'] and not accept_incomplete:
        print(f"experiment: error: the recording is incomplete: {complete['summary']} (--accept-incomplete to "
              'accept it)', file=sys.stderr)
        return 1
    return 0


def _store_meta(bag: Path, scn: Scenario, mode: str, res: ExperimentResult) -> None:
    """The run's meta and parameters into the bag's custom_data (from the collector's meta, else the scenario)."""
    write_run_meta(bag, res.meta if res.meta is not None else scenario_meta(scn), scn.controller, mode=mode,
                   plant_params=scn.plant, camera_params=scn.camera)


def _ms(x: float | None) -> str:
    return 'n/a' if x is None else f'{x:.3f} ms'


def _share(x: float | None) -> str:
    return 'n/a' if x is None else f'{100 * x:.2f} %'


def report_from_bag(bag: Path, scn: Scenario, mode: str, res: ExperimentResult
                    ) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, Any]]:
    """Store the run's meta in the bag, then compute the time series and metrics from the bag itself.

    The recording is checked against what the nodes say they published (:func:`recording_completeness`):
    ``metrics['recording']``. When the run also had a collector, its table is kept as a cross-check:
    ``bag_vs_collector_max_abs_diff`` (0.0 when the recorder got every message the collector got).
    """
    _store_meta(bag, scn, mode, res)
    with Progress(f'experiment: report from {bag}') as progress:
        table, meta = bag_to_run(bag, progress=progress)
    metrics = compute_metrics(table, meta)
    recording = recording_completeness(bag, res.nodes)
    metrics['recording'] = recording
    if not recording['complete']:
        meta = dict(meta) | {'notes': [*meta.get('notes', []), f"incomplete recording: {recording['summary']}"]}
    metrics |= {'mode': mode, 'in_process': res.layout == 'in-process', 'layout': res.layout,
                'cpu_latency': res.cpu_latency}
    metrics['wall_time_s'] = res.wall_time
    metrics['steps_per_second'] = metrics['steps'] / res.wall_time if res.wall_time > 0 else None
    if 'scara_plant' in res.nodes:
        metrics['plant_loop'] = res.nodes['scara_plant']
    metrics['nodes'] = res.nodes
    if res.hosts:
        metrics['hosts'] = res.hosts
    metrics['bag'] = str(bag)
    if res.table is not None and res.metrics is not None:
        metrics['messages_collected'] = res.metrics.get('messages')
        n = min(table['t'].shape[0], res.table['t'].shape[0])
        diffs = [float(np.nanmax(np.abs(table[c][:n] - res.table[c][:n])))
                 for c in table if c in res.table and np.isfinite(table[c][:n]).any()]
        metrics['bag_vs_collector_rows'] = [int(table['t'].shape[0]), int(res.table['t'].shape[0])]
        metrics['bag_vs_collector_max_abs_diff'] = max(diffs) if diffs else None
    return table, metrics, meta


if __name__ == '__main__':
    sys.exit(main())
