"""One offline run as a job a Dask worker can execute, its result row, and rows as CSV.

A :class:`Job` is plain data (pickled by reference to this module, so a worker needs this package installed);
:func:`run_job` is the function the workers execute: it loads the scenario, runs ``offline.run_offline`` and
returns the metrics as one flat row. A parameter set that the controller refuses is an outcome of the run (the
row's ``error``), not a failure of the study.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dual_space_controller.core.errors import ConfigError, DscError

#: The metrics a row carries (from ``metrics.compute_metrics``), then ``tau_peak_max`` and ``tau_peak``.
ROW_METRICS = ('t_v', 't_r', 'image_error_rms_last_2s', 'image_error_max_last_2s', 'image_error_final',
               'tau_jump_max', 'v_max_rise', 'entered_image_region', 'reached_cartesian_region')


@dataclass(frozen=True)
class Job:
    """One offline run: a scenario, extra parameter files and overrides ``{node: {param: value}}``.

    ``label`` is what identifies the run in the result row (``run``, ``p:<param>``, or the comparison's
    ``controller``/``start``/``error_kind``/``error_amount``).
    """

    label: dict[str, Any]
    scenario: str
    files: tuple[str, ...] = ()
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    duration: float | None = None


def run_job(job: Job) -> dict[str, Any]:
    """Run one job (on a worker); a ConfigError is an outcome (``error``), not a crash."""
    from dual_space_controller.tools.offline import run_offline
    from dual_space_controller.tools.scenario import load_scenario

    row: dict[str, Any] = dict(job.label)
    try:
        res = run_offline(load_scenario(job.scenario, job.files, job.overrides), job.duration)
    except (ConfigError, DscError, ValueError) as e:
        row['error'] = str(e)
        return row
    m = res.metrics
    row.update({k: m[k] for k in ROW_METRICS})
    row['tau_peak_max'] = max(m['tau_peak'])
    row['tau_peak'] = m['tau_peak']
    row['error'] = ''
    return row


def run_job_on_worker(job: Job) -> tuple[dict[str, Any], str]:
    """What a Dask worker runs: :func:`run_job` and the address of the worker that ran it."""
    from distributed import get_worker

    try:
        where = str(get_worker().address)
    except ValueError:   # not on a worker (called directly)
        where = 'here'
    return run_job(job), where


def error_row(job: Job, error: str) -> dict[str, Any]:
    """The row of a run that did not finish (lost with too many workers, or raised on its worker)."""
    row: dict[str, Any] = dict(job.label)
    row['error'] = error
    return row


#: label keys of a comparison (a sweep's are ``run`` and ``p:<param>``)
LABEL_KEYS = ('run', 'controller', 'start', 'error_kind', 'error_amount')


def label_text(row: Mapping[str, Any]) -> str:
    """The label of a row as ``key=value`` words (the swept parameters without their ``p:``)."""
    return ' '.join(f'{k.removeprefix("p:")}={v:g}' if isinstance(v, float) else f'{k.removeprefix("p:")}={v}'
                    for k, v in row.items() if k in LABEL_KEYS or k.startswith('p:'))


def worker_probe() -> str:
    """Run on every worker before a study starts: imports what :func:`run_job` needs, returns its location."""
    import dual_space_controller.tools.offline as offline

    return str(Path(offline.__file__).resolve().parent.parent)


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Rows (dicts) as CSV, columns in first-seen order."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with open(path, 'w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(v) for k, v in r.items()})


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f'{v:.6g}'
    if isinstance(v, list):
        return ' '.join(str(_fmt(x)) for x in v)
    return v
