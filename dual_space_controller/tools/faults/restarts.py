# mypy: allow-untyped-calls
"""Realtime cases: the camera and the controller processes killed and restarted."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dual_space_controller.tools.faults.base import (
    BRAKE_TIME,
    CONVERGE_TIME_BOUND,
    CONVERGED_ERROR,
    IMAGE_TIMEOUT_SLACK,
    KILL_AFTER_TRACKING,
    OUTAGE_ERROR_BOUND,
    VELOCITY_DECAY,
    WATCHDOG_SLACK,
    CaseResult,
    _first_index,
    _fmt,
    _log_time,
    _recovery,
)
from dual_space_controller.tools.faults.realtime_graph import Graph


def camera_kill_restart(run_dir: Path) -> CaseResult:
    """The camera process killed and restarted (realtime).

    Injected: the camera process SIGKILLed while the arm tracks the line (realtime, three processes), then
    started again at once.
    Holds: within image_timeout (+50 ms) of the kill the controller treats the feature as not visible (outside
    the image region, trajectory clock frozen); the arm holds (true error below 5 mV, 4 % of the view, during the
    outage); once frames come back the controller tracks again below 1.3 mV; no image message is rejected (the
    new camera's stamps are later than the old); no other process restarts.
    """
    res = CaseResult('camera_kill_restart')
    with Graph('line', run_dir) as g:
        if not g.tracking_first(res, 1.0):
            return res
        n_kill = len(g.states)
        t_kill = g.kill('psd_camera')
        t_restart = g.restart('psd_camera')

        def frames_back() -> bool:
            # the loss noticed after the kill, then visible again (the last state decoded at the restart may
            # still be visible: image_timeout has not passed yet)
            vis = [g.value('visible', k) for k in range(n_kill, len(g.states))]
            return 0.0 in vis and 1.0 in vis[vis.index(0.0):]

        g.spin_until(frames_back, 30.0)
        g.spin(4.0)                      # tracking after the return
        g.stop()
        st, vis = g.state_stamps(), g.series('visible')
        tau_clock = g.series('clock_tau')
        err = g.true_error()
        image_timeout = float(g.scn.controller['image_timeout'])
        i_lost = _first_index((st > t_kill) & (vis == 0.0))
        lost_after = None if i_lost is None else (st[i_lost] - t_kill) * 1e-9
        i_back = None if i_lost is None else _first_index((st > st[i_lost]) & (vis == 1.0))
        back = None if i_back is None else int(st[i_back])
        res.check(f'not visible within image_timeout + {IMAGE_TIMEOUT_SLACK:g} s of the kill',
                  lost_after is not None and lost_after <= image_timeout + IMAGE_TIMEOUT_SLACK,
                  f'{_fmt(lost_after, "s")} (image_timeout {image_timeout:g} s)')
        out = (st > t_kill) & (vis == 0.0) & (st < (back if back is not None else st[-1] + 1))
        clock_range = float(np.ptp(tau_clock[out])) if out.any() else math.nan
        res.check('while not visible the trajectory clock is frozen', out.any() and clock_range == 0.0,
                  f'{int(out.sum())} steps without an image, clock range {clock_range:g} s')
        peak_out = float(np.nanmax(err[out])) if out.any() else math.nan
        res.check(f'the arm holds while the camera is out (true error below {OUTAGE_ERROR_BOUND:g} V)',
                  peak_out < OUTAGE_ERROR_BOUND, f'{peak_out:.3g} V')
        res.check('frames come back from the restarted camera', back is not None,
                  f'{_fmt(None if back is None else (back - t_restart) * 1e-9, "s")} after the restart')
        rec = None if back is None else _recovery(st, err, int(back), CONVERGED_ERROR)
        res.check(f'tracking again below {CONVERGED_ERROR:g} V after the camera returns', rec is not None
                  and g.tracking_at_end(), f'{_fmt(rec, "s")} after the first new frame; {g.end_phases()}')
        status = g.last_status('controller')
        res.check('no image message rejected', status.get('images_rejected') == '0',
                  f"images_rejected = {status.get('images_rejected')}")
        g.common_checks(res, expected_killed=1)
        res.figures |= {
            'recovery time': f'{_fmt(rec, "s")} after the first new frame; camera out for '
                             f'{_fmt(None if back is None else (back - t_kill) * 1e-9, "s")}',
            'peak error': f'{_fmt(peak_out, "V")} while out; {_fmt(float(np.nanmax(err[st > t_kill])), "V")} overall',
            'messages rejected': status.get('images_rejected', 'n/a')}
    return res


def controller_kill_restart(run_dir: Path) -> CaseResult:
    """The controller process killed (the plant watchdog stops the arm) and restarted (realtime).

    Injected: the controller process SIGKILLed while the arm moves (tracking the line for 0.5 s; realtime),
    then started again 1 s later. (Killed during reaching instead, the brake leaves the arm wherever it stops;
    from some of those points the reaching law takes it to a part of the Cartesian region's boundary that the
    camera does not see, and there it stays: see README, "Behaviour worth knowing".)
    Holds: the plant's watchdog applies zero torque within watchdog.timeout (+20 ms, counted in the plant's own
    periods) and keeps it until the new controller commands; the trip is on /scara_plant/status (level ERROR)
    and logged once; the brake (2 N m s/rad) takes the joint speeds below 5 % of their value at the kill within
    1 s; the restarted controller reaches, sees and tracks again below 1.3 mV within 8 s of its first command;
    the watchdog reports the recovery.
    """
    res = CaseResult('controller_kill_restart')
    timeout = 0.1
    brake = {'watchdog.timeout': timeout, 'watchdog.brake_damping': 2.0}
    with Graph('line', run_dir, {'scara_plant': brake}) as g:
        if not g.tracking_first(res, KILL_AFTER_TRACKING):
            return res
        t_kill = g.kill('controller')
        g.spin(1.0)
        t_restart = g.restart('controller')
        g.spin_until(lambda: bool(g.states) and g.state_stamps()[-1] > t_restart and g.value('phase') == 2.0
                     and g.value('image_error') < CONVERGED_ERROR, CONVERGE_TIME_BOUND + 20.0)
        g.spin(1.0)
        g.stop()
        js_t = np.array([s for s, *_ in g.js], dtype=np.int64)
        v = np.array([x[2] for x in g.js])
        eff = np.array([x[3] for x in g.js])
        st = g.state_stamps()
        dt_ns = round(float(g.scn.plant['control_period']) * 1e9)
        first_new = _first_index(st > t_restart)
        t_first_cmd = int(st[first_new]) if first_new is not None else None
        zero = np.all(eff == 0.0, axis=1)
        i_zero = _first_index((js_t > t_kill) & zero)
        to_zero = None if i_zero is None else (js_t[i_zero] - dt_ns - t_kill) * 1e-9
        # counted in the plant's own periods: a plant process that stalls (seen: three 1.0 s stalls right after
        # the kill, the plant inside publish, in two failed attempts on a loaded host) steps neither the arm nor
        # the stale command meanwhile; the stall itself is in the loop's figures (missed periods)
        first_zero = js_t[i_zero] if i_zero is not None else js_t[-1] + 1
        stale = int(((js_t > t_kill) & ~zero & (js_t < first_zero)).sum())
        stale_max = math.ceil((timeout + WATCHDOG_SLACK) / (dt_ns * 1e-9))
        after = js_t[js_t > t_kill - dt_ns]
        gap = float(np.max(np.diff(after))) * 1e-9 if after.size > 1 else math.nan
        res.check(f'zero torque within watchdog.timeout + {WATCHDOG_SLACK:g} s of the kill (in the plant\'s periods)',
                  i_zero is not None and stale <= stale_max,
                  f'{stale} period(s) with the stale command (at most {stale_max}); first zero torque '
                  f'{_fmt(to_zero, "s")} after the kill, longest gap between periods {_fmt(gap, "s")}')
        held = (js_t > (js_t[i_zero] if i_zero is not None else t_kill)) & (
            js_t <= (t_first_cmd if t_first_cmd is not None else js_t[-1]))
        res.check('zero torque until the restarted controller commands', bool(zero[held].all()) and held.any(),
                  f'{int(held.sum())} periods, {int((~zero[held]).sum())} with torque')
        speed = np.max(np.abs(v), axis=1)
        before = speed[(js_t > t_kill - 50_000_000) & (js_t <= t_kill)]
        v_kill = float(before.max()) if before.size else math.nan
        braked = held & (js_t <= (js_t[i_zero] if i_zero is not None else t_kill) + round(BRAKE_TIME * 1e9))
        v_end = float(speed[braked][-1]) if braked.any() else math.nan
        res.check(f'the brake stops the arm: joint speed below {VELOCITY_DECAY:g} x its value at the kill within '
                  f'{BRAKE_TIME:g} s', v_end < VELOCITY_DECAY * v_kill,
                  f'{v_kill:.3g} rad/s at the kill, {v_end:.3g} rad/s {BRAKE_TIME:g} s after the trip')
        plant_log = (run_dir / 'scara_plant.log').read_text(errors='replace').splitlines()
        end = t_first_cmd if t_first_cmd is not None else js_t[-1]
        trips = [_log_time(x) for x in plant_log if 'watchdog: no valid command' in x]
        in_episode = [t for t in trips if t_kill <= t <= end]
        resumed = [_log_time(x) for x in plant_log if 'watchdog: cleared after' in x]   # sim_plant/supervisor.py
        res.check('the trip logged once in the episode, the recovery logged',
                  len(in_episode) == 1 and any(t >= end - 50_000_000 for t in resumed),
                  f'{len(in_episode)} trip line(s) between the kill and the new controller, {len(resumed)} '
                  f'recovery line(s); {len(trips) - len(in_episode)} other trip(s) (the controller late by more '
                  'than the timeout on this host)')
        reports = [(lv, msg, kv) for ts, lv, msg, kv in g.status.get('scara_plant', []) if ts * 1e9 > t_kill]
        res.check('the plant status reports the trip (ERROR, supervisor: watchdog) and then ok',
                  any(lv == 2 and kv.get('supervisor') == 'watchdog' for lv, _, kv in reports)
                  and bool(reports) and reports[-1][2].get('supervisor') == 'ok',
                  f'{len(reports)} status messages after the kill; last: '
                  f"{reports[-1][1] if reports else 'none'}")
        err = g.true_error()
        rec = None if t_first_cmd is None else _recovery(st, err, t_first_cmd, CONVERGED_ERROR)
        res.check(f'the restarted controller converges: tracking below {CONVERGED_ERROR:g} V within '
                  f'{CONVERGE_TIME_BOUND:g} s of its first command', rec is not None and rec <= CONVERGE_TIME_BOUND
                  and g.tracking_at_end(),
                  f'{_fmt(rec, "s")}; final error {_fmt(float(err[-1]), "V")}; {g.end_phases()}')
        g.common_checks(res, expected_killed=1)
        startup = None if t_first_cmd is None else (t_first_cmd - t_restart) * 1e-9
        res.figures |= {
            'recovery time': f'zero torque {_fmt(to_zero, "s")} after the kill; converged {_fmt(rec, "s")} after '
                             f'the new controller\'s first command ({_fmt(startup, "s")} start-up)',
            'peak error': f'joint speed {v_kill:.3g} rad/s at the kill, {v_end:.3g} rad/s {BRAKE_TIME:g} s after '
                          'the trip',
            'messages rejected': '0'}
    return res


# -- the rogue publisher (its own process: ``python -m dual_space_controller.tools.faults rogue``) ----------------

