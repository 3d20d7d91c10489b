# mypy: allow-untyped-calls
"""Realtime cases across hosts: the controller's link delayed, lossy, or cut (tools/hosts.py, netem_relay.py)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.tools.faults.base import (
    CONVERGE_TIME_BOUND,
    CONVERGED_ERROR,
    OUTAGE_ERROR_BOUND,
    WATCHDOG_SLACK,
    CaseResult,
    _first_index,
    _fmt,
    _log_time,
    _recovery,
)
from dual_space_controller.tools.faults.realtime_graph import Graph

#: The lossy link of the first case (netem's words; each direction of the controller's link).
LOSSY_LINK = 'delay 2ms 0.5ms loss 1%'
#: How long the arm tracks across the lossy link after it first tracked for a second.
LOSSY_TRACKING = 4.0                 # s
#: The relay's loss share must be within this of the spec's 1 %: with ~40k frames the binomial standard deviation
#: is 0.05 %, so 0.3 % is six of them.
LOSS_TOLERANCE = 0.003
#: The partition of the second case, and the plant watchdog it meets (as in the controller-kill case).
PARTITION = 0.5                      # s
PARTITION_WATCHDOG = {'watchdog.timeout': 0.1, 'watchdog.brake_damping': 2.0}


def _relay_counts(g: Graph) -> dict[str, dict[str, int]]:
    counts = [e['counts'] for e in g.relay_events() if e.get('event') == 'counts']
    return counts[-1] if counts else {}


def _plant_stats(g: Graph) -> dict[str, Any]:
    path = g.run_dir / 'plant_stats.json'
    return json.loads(path.read_text()) if path.is_file() else {}


def link_delay_loss(run_dir: Path) -> CaseResult:
    """Delay with jitter and 1 % loss on the controller's link (realtime, across hosts).

    Injected: the graph across hosts (plant and camera, controller, collector each in a network namespace of the
    run, DDS over veth links), the controller's link through the relay with "delay 2ms 0.5ms loss 1%" in each
    direction from the start (discovery included), while the arm reaches, sees and tracks the line (realtime,
    4 s of tracking measured).
    Holds: the arm reaches, sees and tracks across the link; while it tracks the true image error stays below
    5 mV (4 % of the view), and over the last second below 1.3 mV with the controller tracking; the relay
    really dropped 1 % (+-0.3 %) of the frames and the state-to-command latency is at least the two delays less
    their jitter (3 ms); no shared-memory segment mapped (the samples crossed the veth). The plant's watchdog
    trips (0.1 s without a command: a repair that took longer, or a process starved on this shared host) are
    counted in the figures, with the longest braking.
    """
    res = CaseResult('link_delay_loss')
    with Graph('line', run_dir, netem=LOSSY_LINK) as g:
        if not g.tracking_first(res, 1.0):
            return res
        t_tracking = g.states[-1][0]
        g.spin(LOSSY_TRACKING)
        g.stop()
        st = g.state_stamps()
        err = g.true_error()
        during = st >= t_tracking
        peak = float(np.nanmax(err[during])) if during.any() else math.nan
        res.check(f'while tracking across the lossy link the true error stays below {OUTAGE_ERROR_BOUND:g} V',
                  peak < OUTAGE_ERROR_BOUND, f'{_fmt(peak, "V")} over {LOSSY_TRACKING:g} s')
        last = st >= st[-1] - 1_000_000_000
        worst = float(np.nanmax(err[last])) if last.any() else math.nan
        rms = float(np.sqrt(np.nanmean(err[last] ** 2))) if last.any() else math.nan
        res.check(f'tracking across the lossy link: true error below {CONVERGED_ERROR:g} V over the last second',
                  worst < CONVERGED_ERROR and g.tracking_at_end(), f'max {_fmt(worst, "V")}; {g.end_phases()}')
        stats = _plant_stats(g)
        trips = stats.get('trips', {}).get('watchdog')
        plant_log = (run_dir / 'scara_plant.log').read_text(errors='replace')
        braked = [float(m) for m in re.findall(r'watchdog: cleared after ([\d.]+) s of braking', plant_log)]
        counts = _relay_counts(g)
        sent = sum(d['forwarded'] + d['dropped_loss'] for d in counts.values())
        lost = sum(d['dropped_loss'] for d in counts.values())
        share = lost / sent if sent else math.nan
        res.check(f'the relay dropped 1 % (+-{100 * LOSS_TOLERANCE:g} %) of the frames', sent > 0
                  and abs(share - 0.01) <= LOSS_TOLERANCE, f'{lost} of {sent} frames ({100 * share:.2f} %)')
        lat, p99 = stats.get('latency_median_ms'), stats.get('latency_p99_ms')
        res.check('state-to-command latency at least two delays less their jitter (3 ms)',
                  lat is not None and lat >= 3.0, f'median {_fmt(lat, "ms")}, p99 {_fmt(p99, "ms")}')
        shm = sorted(f'{name}: {seg}' for name, segs in g.shm.items() for seg in segs)
        res.check('no node process maps a Fast DDS shared-memory segment', not shm, ', '.join(shm) or 'none')
        g.common_checks(res)
        res.figures |= {
            'recovery time': f'n/a (a standing fault); state-to-command latency median {_fmt(lat, "ms")}, '
                             f'p99 {_fmt(p99, "ms")}; {trips} watchdog trip(s)'
                             + (f' (braking {max(braked):.3g} s at most)' if braked else ''),
            'peak error': f'{_fmt(peak, "V")} while tracking; {_fmt(worst, "V")} over the last second (RMS '
                          f'{_fmt(rms, "V")})',
            'messages rejected': f'{lost} of {sent} frames dropped by the link'}
    return res


def link_partition(run_dir: Path) -> CaseResult:
    """A 0.5 s partition of the controller's link (realtime, across hosts).

    Injected: the graph across hosts as in the lossy-link case, the controller's link cut for 0.5 s (the relay
    drops every frame, both directions) after the arm has tracked the line for 1 s; plant watchdog.timeout
    0.1 s, brake 2 N m s/rad.
    Holds: the plant's watchdog applies zero torque within watchdog.timeout (+20 ms) of the cut and keeps it
    while the link is down; the trip is logged once and so is the recovery; once the link returns the controller
    commands again and tracks below 1.3 mV within 8 s; no process restarts.
    """
    res = CaseResult('link_partition')
    with Graph('line', run_dir, {'scara_plant': PARTITION_WATCHDOG}, netem=f'partition {PARTITION:g}s') as g:
        if not g.tracking_first(res, 1.0):
            return res
        g.partition()
        g.spin(PARTITION + 0.5)
        parts = [e for e in g.relay_events() if e.get('event') == 'partition']
        t_cut = int(parts[0]['start_ns']) if parts else 0
        t_back = int(parts[0]['end_ns']) if parts else 0
        g.spin_until(lambda: bool(g.states) and g.state_stamps()[-1] > t_back and g.value('phase') == 2.0
                     and g.value('image_error') < CONVERGED_ERROR, CONVERGE_TIME_BOUND + 10.0)
        g.spin(1.0)
        g.stop()
        res.check('the relay cut the link once', len(parts) == 1, f'{len(parts)} partition(s)')
        timeout = PARTITION_WATCHDOG['watchdog.timeout']
        js_t = np.array([s for s, *_ in g.js], dtype=np.int64)
        eff = np.array([x[3] for x in g.js]) if g.js else np.zeros((0, 2))
        dt_ns = round(float(g.scn.plant['control_period']) * 1e9)
        zero = np.all(eff == 0.0, axis=1) if eff.size else np.zeros(0, dtype=bool)
        i_zero = _first_index((js_t > t_cut) & zero)
        to_zero = None if i_zero is None else (js_t[i_zero] - dt_ns - t_cut) * 1e-9
        res.check(f'zero torque within watchdog.timeout + {WATCHDOG_SLACK:g} s of the cut',
                  to_zero is not None and to_zero <= timeout + WATCHDOG_SLACK, _fmt(to_zero, 's'))
        held = (js_t > (js_t[i_zero] if i_zero is not None else t_cut)) & (js_t <= t_back)
        res.check('zero torque while the link is down', held.any() and bool(zero[held].all()),
                  f'{int(held.sum())} periods, {int((~zero[held]).sum())} with torque')
        i_cmd = _first_index((js_t > t_back) & ~zero)
        to_cmd = None if i_cmd is None else (js_t[i_cmd] - t_back) * 1e-9
        res.check('commands again after the link returns', to_cmd is not None, f'{_fmt(to_cmd, "s")} after it')
        plant_log = (run_dir / 'scara_plant.log').read_text(errors='replace').splitlines()
        trips = [_log_time(x) for x in plant_log if 'watchdog: no valid command' in x]
        cleared = [_log_time(x) for x in plant_log if 'watchdog: cleared after' in x]
        in_cut = [t for t in trips if t_cut <= t <= t_back]
        res.check('the trip logged once during the cut, the recovery logged after it',
                  len(in_cut) == 1 and any(t >= t_back for t in cleared),
                  f'{len(in_cut)} trip line(s) during the cut, {len(cleared)} recovery line(s); '
                  f'{len(trips) - len(in_cut)} other trip(s)')
        st = g.state_stamps()
        err = g.true_error()
        rec = _recovery(st, err, t_back, CONVERGED_ERROR)
        res.check(f'tracking again below {CONVERGED_ERROR:g} V within {CONVERGE_TIME_BOUND:g} s of the link '
                  'returning', rec is not None and rec <= CONVERGE_TIME_BOUND and g.tracking_at_end(),
                  f'{_fmt(rec, "s")}; {g.end_phases()}')
        counts = _relay_counts(g)
        cut = {k: d['dropped_partition'] for k, d in counts.items()}
        res.check('frames dropped by the cut in both directions', len(cut) == 2 and all(cut.values()),
                  ', '.join(f'{k}: {v}' for k, v in cut.items()) or 'no relay counts')
        after = st > t_back
        peak = float(np.nanmax(err[after])) if after.any() else math.nan
        g.common_checks(res)
        res.figures |= {
            'recovery time': f'zero torque {_fmt(to_zero, "s")} after the cut; commands {_fmt(to_cmd, "s")} after '
                             f'the link returned; below {CONVERGED_ERROR:g} V {_fmt(rec, "s")} after it',
            'peak error': f'{_fmt(peak, "V")} after the link returned',
            'messages rejected': f'{sum(cut.values())} frames dropped by the cut'}
    return res
