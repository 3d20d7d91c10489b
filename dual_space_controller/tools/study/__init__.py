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
