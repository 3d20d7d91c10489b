"""The plant's safety supervisor (sim_plant/supervisor.py), rule by rule, on a hand-moved clock (ns)."""

from __future__ import annotations

import numpy as np

from sim_plant.supervisor import Supervisor, SupervisorConfig

MS = 1_000_000
SLOW = np.array([0.1, -0.2])


def _sup(**kw) -> Supervisor:
    cfg = SupervisorConfig(watchdog_ns=100 * MS, velocity_limit=(10.0, 10.0), saturation_ns=250 * MS,
                           hold_ns=500 * MS, resume_fraction=0.1, **kw)
    s = Supervisor(cfg)
    s.start(0)
    return s


def test_watchdog_trips_only_after_an_unanswered_state_and_clears_with_a_command():
    s = _sup()
    assert s.decide(1000 * MS, SLOW) == (False, None), 'nothing published yet: nothing to answer'
    s.published(1000 * MS)
    assert s.decide(1099 * MS, SLOW)[0] is False
    brake, ev = s.decide(1101 * MS, SLOW)
    assert brake and ev is not None and ev.rule == 'watchdog' and not ev.cleared and 'watchdog' in ev.text
    assert s.decide(1200 * MS, SLOW) == (True, None), 'one event per episode'
    s.command(1300 * MS, saturated=False)
    brake, ev = s.decide(1301 * MS, SLOW)
    assert not brake and ev is not None and ev.cleared and s.trips['watchdog'] == 1


def test_overspeed_brakes_holds_and_resumes_below_a_tenth_of_the_limit():
    s = _sup()
    brake, ev = s.decide(10 * MS, np.array([10.5, 0.0]))
    assert brake and ev is not None and ev.rule == 'overspeed' and '10.500 rad/s' in ev.text
    assert s.decide(400 * MS, np.array([0.5, 0.0]))[0], 'held for hold_ns'
    assert s.decide(600 * MS, np.array([2.0, 0.0]))[0], 'still above resume_fraction of the limit'
    brake, ev = s.decide(700 * MS, np.array([0.5, 0.0]))
    assert not brake and ev is not None and ev.cleared


def test_sustained_saturation_trips_in_realtime_only():
    for realtime in (True, False):
        s = _sup(realtime=realtime)
        for t in range(0, 300, 1):
            s.command(t * MS, saturated=True)
            brake, ev = s.decide(t * MS, SLOW)
            if brake:
                break
        assert brake == realtime, realtime
        if realtime:
            assert ev is not None and ev.rule == 'saturation' and t > 250
            # commands keep saturating: the brake stays on after the hold
            for t2 in range(t, t + 800):
                s.command(t2 * MS, saturated=True)
            assert s.decide((t + 800) * MS, SLOW)[0]
            s.command((t + 801) * MS, saturated=False)
            assert not s.decide((t + 802) * MS, SLOW)[0]


def test_a_non_finite_state_brakes_and_is_reported_once():
    s = _sup()
    s.report_non_finite()
    brake, ev = s.decide(5 * MS, np.zeros(2))
    assert brake and ev is not None and ev.rule == 'non_finite'
    brake, ev = s.decide(600 * MS, np.zeros(2))
    assert not brake and ev is not None and ev.cleared and s.trips['non_finite'] == 1


def test_lockstep_has_no_watchdog():
    s = _sup(realtime=False)
    s.published(0)
    assert s.decide(10_000 * MS, SLOW) == (False, None)
