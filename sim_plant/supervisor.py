"""The plant's safety supervisor: command watchdog, over-speed, sustained saturation, non-finite state (no ROS).

A real drive stops the arm when its controller goes quiet or loses control; the simulated plant does the same,
so a starved or misbehaving controller (issue 9: joint speeds of 160-342 rad/s, 30 s of saturated torque under CPU
load) cannot drive it into nonsense. The plant node asks :meth:`Supervisor.decide` at every period which torque to
apply; when a rule trips, the answer is **brake** (safe torque off: zero motor torque, plus the viscous brake the
node integrates with the dynamics) until the trip clears. Each trip is an :class:`Event` the node logs and reports
on its status topic.

Rules (all times on the monotonic clock, ns):

``watchdog`` (realtime only)
    no valid command for longer than ``watchdog_ns`` after the first state published since the last command (a
    plant that was itself late, and published nothing the controller could answer, does not trip it). Clears with
    the next valid command.
``overspeed``
    some ``|v_i|`` above ``velocity_limit_i`` (the URDF's joint velocity limits). Holds the brake for at least
    ``hold_ns`` and until every ``|v_i|`` is below ``resume_fraction`` of its limit.
``saturation`` (realtime only)
    the commanded torque saturated at the plant's limit without a break for longer than ``saturation_ns`` (a loop
    that has lost the arm pushes at the limit; the paper's runs stay far below it). Holds like ``overspeed``.
``non_finite``
    the integrated state is not finite (``report_non_finite``: the node restores the last finite position with
    zero velocity). Holds like ``overspeed``.

In lockstep only ``overspeed`` and ``non_finite`` apply: a lockstep run is a simulation that must equal the
offline loop, and its commands are never late; a lockstep run that trips reports it and differs from the offline
loop from then on (correctly: the offline loop has no drive to stop it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: The rules, in the order they are checked (the first that trips names the episode).
RULES = ('non_finite', 'overspeed', 'saturation', 'watchdog')


@dataclass(frozen=True)
class SupervisorConfig:
    """Thresholds of the rules (0 switches a time rule off; an empty velocity limit switches over-speed off)."""

    watchdog_ns: int = 100_000_000
    velocity_limit: tuple[float, ...] = ()      # rad/s per joint
    saturation_ns: int = 250_000_000
    hold_ns: int = 500_000_000
    resume_fraction: float = 0.1
    realtime: bool = True


@dataclass(frozen=True)
class Event:
    """A trip (``cleared`` False) or the end of one (``cleared`` True), with the text to log and report."""

    rule: str
    cleared: bool
    text: str


class Supervisor:
    """Decides, each period, whether the plant applies the command or brakes (see the module docstring)."""

    def __init__(self, cfg: SupervisorConfig) -> None:
        self.cfg = cfg
        self._vmax = np.array(cfg.velocity_limit, dtype=np.float64)
        self._vmax_list: list[float] = self._vmax.tolist()
        self.active: str | None = None        #: the rule of the current episode, None when not braking
        self.trips = dict.fromkeys(RULES, 0)  #: episodes per rule
        self._since = 0                       # monotonic ns of the trip
        self._last_cmd = 0                    # monotonic ns of the last valid command
        self._waiting_since = 0               # first state published after it (0: none yet)
        self._saturated_since = 0             # start of the current run of saturated commands (0: none)
        self._non_finite = False

    # -- inputs -----------------------------------------------------------------------------------------------
    def start(self, now: int) -> None:
        """The loop starts: the watchdog is armed from the first state published."""
        self._last_cmd = now

    def command(self, now: int, saturated: bool) -> None:
        """A valid command arrived (``saturated``: some element beyond the torque limit)."""
        self._last_cmd = now
        self._waiting_since = 0
        if saturated:
            if not self._saturated_since:
                self._saturated_since = now
        else:
            self._saturated_since = 0

    def published(self, now: int) -> None:
        """A state was published (the watchdog counts from the first one after the last command)."""
        if not self._waiting_since:
            self._waiting_since = now

    def report_non_finite(self) -> None:
        """The integrated state was not finite (the node has restored a finite one)."""
        self._non_finite = True

    # -- the decision -----------------------------------------------------------------------------------------
    def decide(self, now: int, v: FloatArray) -> tuple[bool, Event | None]:
        """(brake?, an event to report or None) for the period starting at ``now`` with joint speeds ``v``."""
        if self.active is None:
            rule, detail = self._tripped(now, v)
            if rule is None:
                return False, None
            self.active, self._since = rule, now
            self.trips[rule] += 1
            self._saturated_since = 0      # measured afresh from the next saturated command
            return True, Event(rule, False, detail)
        if self._clears(now, v):
            rule, self.active = self.active, None
            self._non_finite = False
            self._saturated_since = 0
            return False, Event(rule, True, f'{rule}: cleared after {(now - self._since) * 1e-9:.3f} s of braking')
        return True, None

    def _tripped(self, now: int, v: FloatArray) -> tuple[str | None, str]:
        cfg = self.cfg
        if self._non_finite:
            return 'non_finite', 'non_finite: the integrated state was not finite: restored, zero torque, brake on'
        if self._vmax.size:
            # every period: on Python floats (a few values), several times cheaper than numpy's abs/compare/any
            if any(abs(a) > b for a, b in zip(v.tolist(), self._vmax_list, strict=True)):
                i = int(np.argmax(np.abs(v) - self._vmax))
                return 'overspeed', (f'overspeed: |v[{i}]| = {abs(float(v[i])):.3f} rad/s > the URDF velocity limit '
                                     f'{float(self._vmax[i]):g} rad/s: zero torque, brake on')
        if cfg.realtime and cfg.saturation_ns and self._saturated_since and \
                now - self._saturated_since > cfg.saturation_ns:
            return 'saturation', (f'saturation: commands at the torque limit for '
                                  f'{(now - self._saturated_since) * 1e-9:.3f} s (> {cfg.saturation_ns * 1e-9:g} s): '
                                  'zero torque, brake on')
        if cfg.realtime and cfg.watchdog_ns and self._waiting_since and now - self._waiting_since > cfg.watchdog_ns:
            return 'watchdog', (f'watchdog: no valid command for {(now - self._waiting_since) * 1e-9:.3f} s after a '
                                f'published state (> watchdog.timeout = {cfg.watchdog_ns * 1e-9:g} s; last command '
                                f'{(now - self._last_cmd) * 1e-9:.3f} s ago): zero torque, brake on')
        return None, ''

    def _clears(self, now: int, v: FloatArray) -> bool:
        cfg = self.cfg
        if self.active == 'watchdog':
            return self._waiting_since == 0          # a valid command arrived
        if now - self._since < cfg.hold_ns:
            return False
        if self._vmax.size and bool((np.abs(v) > cfg.resume_fraction * self._vmax).any()):
            return False
        # saturation: the commands must have stopped saturating too (else the same loop trips again at once)
        return not (self.active == 'saturation' and self._saturated_since
                    and now - self._saturated_since > cfg.saturation_ns)
