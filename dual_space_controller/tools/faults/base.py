# mypy: allow-untyped-calls
"""Bounds (what must hold, with their reasons), the results of the fault cases, and helpers several kinds share."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.core.params import write_param_file

#: Ellipse dropout: the image error may grow while the camera is out (x_d frozen, the arm coasts on -K_v s)
#: but must stay far inside the 0.13 V wide view: 15 mV is 12 % of it (measured 8.2 mV / 9.4 mV).
DROPOUT_ERROR_BOUND = 0.015          # V
#: ... and come back below its peak over the 0.5 s before the fault within this time after the camera returns.
DROPOUT_RECOVERY_BOUND = 1.5         # s
#: "Converged" in the realtime cases: 1 % of the view (as ``compare``'s "reached").
CONVERGED_ERROR = 1.3e-3             # V
#: Realtime camera outage: the arm stops on -K_v s once the image is stale, but for up to image_timeout it acts
#: on the last (aging) frame and moves (measured 0.3-1.7 mV of error): 5 mV (4 % of the view) bounds that.
OUTAGE_ERROR_BOUND = 5e-3            # V
#: Realtime: after a restart, the controller must be tracking within this error within this time (s) of its
#: first command (reaching from where the arm stopped takes about 2.5 s, as from the start).
CONVERGE_TIME_BOUND = 8.0            # s
#: Realtime: the share of the last second's steps that must be in the tracking phase (see Graph.tracking_at_end).
TRACKING_SHARE = 0.9
#: Realtime slack on the watchdog time: a deadline handled late by up to a few periods on this 2-core host.
WATCHDOG_SLACK = 0.02                # s
#: Realtime slack on the image timeout (the last frame's age when the camera died, loop jitter).
IMAGE_TIMEOUT_SLACK = 0.05           # s
#: The brake (2 N m s/rad in the case: time constants about 0.2 s on joint 1 and 0.03 s on joint 2) must take
#: the joint speeds down to this fraction of their value at the kill within BRAKE_TIME of the trip.
VELOCITY_DECAY = 0.05
BRAKE_TIME = 1.0                     # s
#: Noise: with 1 mV of PSD noise the true image error (RMS, last 2 s) must stay below the noise itself.
NOISE_STD = 1e-3                     # V
#: Latency: 20 ms of camera latency on the ellipse (about 6 mV of lag at 0.3 V/s).
LATENCY = 0.02                       # s
#: Compensated latency: the error must be within this factor of the latency-free run's ...
LATENCY_COMPENSATED_FACTOR = 1.5
#: ... and uncompensated at least this factor above the compensated one.
LATENCY_HURTS_FACTOR = 10.0
#: A node process refuses a bad parameter file within this time (start-up is mostly imports).
NODE_EXIT_TIMEOUT = 60.0             # s
#: In-process start-up check of one wrong parameter: an accepted value would spin; stopped after this.
PARAM_CHECK_TIMEOUT = 5.0            # s

#: Realtime: the controller is killed this long after the plant's first step, when the arm moves fastest in the
#: reaching phase (0.24 rad/s at 0.25 s in the line scenario; offline loop).
KILL_AFTER_TRACKING = 0.5            # s of tracking before the controller is killed
#: Messages per second of the rogue publisher (over all topics) and how long it floods.
ROGUE_RATE = 1000.0
ROGUE_DURATION = 2.0                 # s
#: The rogue's 1e9 N m commands go out once every this many cycles (about 4 per second): each is a valid command
#: the plant cannot tell from the controller's, applied saturated for a period (20 N m for 1 ms).
SATURATED_EVERY = 10
ROGUE_FRAME = 'rogue'                #: header.frame_id of the rogue's messages (the analysis filters them out)


# ---------------------------------------------------------------------------------------------------------
# Results


@dataclass
class Check:
    """One condition of a case: what must hold, whether it did, and the measured value."""

    what: str
    ok: bool
    detail: str = ''


@dataclass
class CaseResult:
    """What one case measured."""

    case: str
    checks: list[Check] = field(default_factory=list)
    figures: dict[str, str] = field(default_factory=dict)
    wall_time: float = 0.0

    @property
    def passed(self) -> bool:
        """Every check held."""
        return bool(self.checks) and all(c.ok for c in self.checks)

    def check(self, what: str, ok: bool | np.bool_, detail: str = '') -> bool:
        """Record one check; return whether it held."""
        self.checks.append(Check(what, bool(ok), detail))
        return bool(ok)

    def failures(self) -> str:
        """The checks that failed, one per line (for assertion messages)."""
        bad = [c for c in self.checks if not c.ok] or ([] if self.checks else [Check('no checks ran', False)])
        return '\n'.join(f'{self.case}: FAILED {c.what} ({c.detail})' for c in bad)


@dataclass(frozen=True)
class FaultCase:
    """A fault case: its name, a short label, what is injected, what must hold, and the function."""

    name: str
    fault: str
    injected: str
    holds: str
    run: Callable[[Path], CaseResult]


def _fmt(x: float | None, unit: str = '', digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return 'n/a'
    return f'{x:.{digits}g}{(" " + unit) if unit else ""}'


def _torque_text(peak: Sequence[float]) -> str:
    return '[' + ', '.join(f'{p:.3g}' for p in peak) + '] N m'


# Helpers of several kinds of case


def _fault_file(run_dir: Path, nodes: Mapping[str, Mapping[str, Any]]) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / 'fault.yaml'
    write_param_file(path, nodes)
    return path


def _log_time(line: str) -> int:
    """System time (ns) of a ROS log line ``[LEVEL] [sec.nsec] [node]: ...`` (0 if it has none)."""
    try:
        sec, _, nsec = line.split('] [', 2)[1].partition('.')
        return int(sec) * 1_000_000_000 + int(nsec.ljust(9, '0')[:9])
    except (IndexError, ValueError):
        return 0


def _first_index(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _recovery(stamps: np.ndarray, err: np.ndarray, start_ns: int, bound: float) -> float | None:
    """Seconds from ``start_ns`` until the error is below ``bound`` for good (None: never)."""
    after = (stamps >= start_ns) & np.isfinite(err)
    bad = np.flatnonzero(after & (err >= bound))
    good = np.flatnonzero(after & (err < bound))
    if good.size == 0:
        return None
    last_bad = bad[-1] if bad.size else -1
    if last_bad >= good[-1]:
        return None
    first_good_after = good[good > last_bad][0]
    return float((stamps[first_good_after] - start_ns) * 1e-9)
