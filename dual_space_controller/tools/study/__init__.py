"""Many offline runs at once on a Dask cluster: the baseline comparison and tuning sweeps (grid, random, TPE).

Both commands run the offline closed loop (``offline.run_offline``) once per parameter variant, as tasks of a
Dask distributed cluster: an embedded local cluster of worker processes by default, or an existing one
(``--scheduler ADDRESS``, workers on any machine that has this package installed). Modules:

- :mod:`.runs`: a job, the function a worker runs, result rows, CSV;
- :mod:`.cluster`: the client (local or remote), the runner that collects rows in job order and watches the
  workers, progress on stderr;
- :mod:`.space`: ``--set`` values, constraints, grid and random points, ranking;
- :mod:`.search`: the Optuna TPE search (ask/tell, trials in parallel on the cluster, study in storage);
- :mod:`.compare` and :mod:`.sweep`: the two commands.
"""

from typing import Any

from dual_space_controller.tools.study.cluster import Progress, Runner, StudyError, open_client, probe_scheduler
from dual_space_controller.tools.study.runs import Job, run_job, write_csv
from dual_space_controller.tools.study.space import (
    Dim,
    parse_constraint,
    parse_dim,
    parse_set,
    parse_values,
    sweep_points,
)

# The commands' modules are imported when used, so that ``python -m dual_space_controller.tools.study.sweep``
# does not find its module imported already by this package.
_LAZY = {'compare': ('CONTROLLERS', 'GRIDS', 'REACHED_TOL', 'calibration_overrides', 'comparison_jobs',
                     'comparison_table', 'inside_start')}


def compare_main(argv: list[str] | None = None) -> int:
    """Entry point of ``compare`` (see :mod:`.compare`)."""
    from dual_space_controller.tools.study.compare import compare_main as main

    return main(argv)


def sweep_main(argv: list[str] | None = None) -> int:
    """Entry point of ``sweep`` (see :mod:`.sweep`)."""
    from dual_space_controller.tools.study.sweep import sweep_main as main

    return main(argv)


def __getattr__(name: str) -> Any:
    import importlib

    for module, names in _LAZY.items():
        if name in names:
            return getattr(importlib.import_module(f'{__name__}.{module}'), name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')


__all__ = [
    'CONTROLLERS', 'GRIDS', 'REACHED_TOL', 'Dim', 'Job', 'Progress', 'Runner', 'StudyError',
    'calibration_overrides', 'compare_main', 'comparison_jobs', 'comparison_table', 'inside_start',
    'open_client', 'parse_constraint', 'parse_dim', 'parse_set', 'parse_values', 'probe_scheduler',
    'run_job', 'sweep_main', 'sweep_points', 'write_csv',
]
