"""``sweep --search tpe``: Optuna's TPE sampler through its ask/tell interface, trials run on the Dask cluster.

The study is kept in Optuna storage (an RDB URL; the default is a SQLite file ``study.db`` in the output
directory), so it can be watched while it runs (``optuna trials --storage URL --study-name NAME``) and resumed:
``--trials N`` is the number of finished trials the study should have, so the same command run again after an
interruption runs only the missing ones. Each trial keeps its whole result row as the user attribute ``row``;
``sweep.csv`` and ``best.yaml`` are made from every trial of the study, not only this session's.

Up to ``parallel`` trials are in flight. Trial k is asked only after trials 0 .. k - parallel are told, and
results are told in the order the trials were asked, so the sequence of suggestions depends on the seed and
``parallel`` only, not on which worker finished first (with Optuna's constant liar, the running trials' points
count as bad while the sampler picks the next one). Trials left running by an interrupted session are failed
when the study is resumed and their parameters asked again.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dual_space_controller.tools.study.cluster import Future, Progress, Runner, StudyError
from dual_space_controller.tools.study.runs import Job
from dual_space_controller.tools.study.space import Dim, constraint_values, feasible, is_integer_param

if TYPE_CHECKING:
    import optuna

#: the study's user attribute that holds its definition (scenario, space, metric...), checked on resume
DEFINITION_ATTR = 'dsc_sweep'
#: the study's user attribute listing the trials failed because their session was interrupted
INTERRUPTED_ATTR = 'dsc_interrupted'


def default_storage(out: Path) -> str:
    """The embedded default: a SQLite file in the output directory."""
    return f'sqlite:///{(out / "study.db").resolve()}'


def shown_url(url: str) -> str:
    """A storage URL for messages (password hidden)."""
    try:
        from sqlalchemy.engine import make_url

        return str(make_url(url).render_as_string(hide_password=True))
    except Exception:
        return url


def open_storage(url: str, timeout: float) -> optuna.storages.BaseStorage:
    """Optuna's RDB storage at ``url``, or a one-line StudyError within about ``timeout`` s."""
    import optuna
    from sqlalchemy.engine import make_url

    try:
        backend = make_url(url).get_backend_name()
    except Exception as e:
        raise StudyError(f'--storage {url!r}: not a database URL ({_one_line(e)})') from None
    connect_args: dict[str, Any] = {}
    if backend == 'sqlite':
        connect_args['timeout'] = timeout                       # waiting for a lock (s)
    elif backend in ('postgresql', 'mysql', 'mariadb'):
        connect_args['connect_timeout'] = max(1, math.ceil(timeout))
    result: list[Any] = []

    def make() -> None:
        try:
            result.append(optuna.storages.RDBStorage(url, engine_kwargs={'connect_args': connect_args}))
        except BaseException as e:
            result.append(e)

    # a guard for drivers that ignore their connect timeout: the storage is made in a daemon thread
    th = threading.Thread(target=make, name='optuna-storage', daemon=True)
    th.start()
    th.join(timeout + 1.0)
    if th.is_alive() or not result:
        raise StudyError(f'optuna storage {shown_url(url)} (--storage) did not answer within {timeout:g} s')
    if isinstance(result[0], BaseException):
        raise StudyError(f'optuna storage {shown_url(url)} (--storage): {_one_line(result[0])}')
    storage: optuna.storages.BaseStorage = result[0]
    return storage


def _one_line(e: BaseException) -> str:
    orig = getattr(e, 'orig', None)   # SQLAlchemy wraps the driver's error
    err = orig if isinstance(orig, BaseException) else e
    text = (str(err) or type(err).__name__).splitlines()[0]
    cause = err.__cause__   # e.g. optuna's ImportError from the missing driver's ModuleNotFoundError
    if cause is not None and str(cause) and str(cause) not in text:
        text += f' ({str(cause).splitlines()[0]})'
    return f'{type(err).__name__}: {text}'


def suggest(trial: optuna.trial.Trial, dims: Mapping[str, Dim]) -> dict[str, Any]:
    """The trial's parameters: categorical for lists, stepped for lo:hi:n, (log-)uniform for intervals."""
    out: dict[str, Any] = {}
    for d in dims.values():
        integer = is_integer_param(d.name)
        step = d.step
        if d.values is not None and step is not None and d.lo is not None and d.hi is not None:
            if integer and float(step).is_integer() and float(d.lo).is_integer():
                out[d.name] = float(trial.suggest_int(d.name, int(d.lo), int(d.hi), step=int(step)))
            else:
                out[d.name] = float(trial.suggest_float(d.name, d.lo, d.hi, step=step))
        elif d.values is not None:
            out[d.name] = trial.suggest_categorical(d.name, list(d.values))
        elif integer:
            out[d.name] = float(trial.suggest_int(d.name, math.ceil(d.lo or 0), math.floor(d.hi or 0), log=d.log))
        else:
            out[d.name] = float(trial.suggest_float(d.name, float(d.lo or 0), float(d.hi or 0), log=d.log))
    return out


def prepare_study(storage: optuna.storages.BaseStorage, study_name: str, definition: Mapping[str, Any], *,
                  seed: int, startup: int, progress: Progress) -> optuna.Study:
    """Create or load the study, before any cluster starts.

    Its definition must be the one it was made with; trials an interrupted session left running are failed and
    their parameters enqueued, to be asked again.
    """
    import optuna
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if startup < 1:
        raise StudyError(f'--startup {startup}: must be >= 1')
    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=startup, constant_liar=True)
    study = optuna.create_study(storage=storage, study_name=study_name, direction='minimize', sampler=sampler,
                                load_if_exists=True)
    old = study.user_attrs.get(DEFINITION_ATTR)
    if old is None:
        study.set_user_attr(DEFINITION_ATTR, dict(definition))
    elif old != dict(definition):
        diff = ', '.join(k for k in sorted(set(old) | set(definition)) if old.get(k) != definition.get(k))
        raise StudyError(f'study {study_name!r} was made with a different {diff}; use another --study or --out '
                         '(or the same options to resume it)')
    interrupted = set(study.user_attrs.get(INTERRUPTED_ATTR, []))
    stale = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    for t in stale:
        study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
        study.enqueue_trial(dict(t.params))
        interrupted.add(t.number)
    if stale:
        study.set_user_attr(INTERRUPTED_ATTR, sorted(interrupted))
        progress.event(f'study {study_name!r}: trial {", ".join(str(t.number) for t in stale)} of an interrupted '
                       'session failed; asked again')
    return study


def finished_trials(study: optuna.Study) -> int:
    """Trials that count towards ``--trials``: complete or failed, not failed by an interruption."""
    from optuna.trial import TrialState

    interrupted = set(study.user_attrs.get(INTERRUPTED_ATTR, []))
    return sum(t.number not in interrupted
               for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.FAIL)))


def run_tpe(runner: Runner, study: optuna.Study, dims: Mapping[str, Dim],
            make_job: Callable[[int, dict[str, Any]], Job], *, trials: int, parallel: int | None, metric: str,
            constraints: Sequence[tuple[str, str, float]], progress: Progress) -> list[dict[str, Any]]:
    """Run the study up to ``trials`` finished trials; the rows of all its trials (any session)."""
    if trials < 1:
        raise StudyError(f'--trials {trials}: must be >= 1')
    finished = finished_trials(study)
    needed = max(0, trials - finished)
    if finished:
        progress.event(f'resuming study {study.study_name!r}: {finished} trials finished, {needed} to go')
    if parallel is None:
        parallel = runner.threads()
        if parallel < 1:
            raise StudyError('the cluster has no workers yet; start some (dask worker ADDRESS) or pass --parallel')
    if parallel < 1:
        raise StudyError(f'--parallel {parallel}: must be >= 1')

    inflight: deque[tuple[optuna.trial.Trial, Job, Future]] = deque()
    asked = told = 0
    progress.start(needed)
    try:
        while told < needed:
            while len(inflight) < parallel and asked < needed:
                trial = study.ask()
                job = make_job(trial.number, suggest(trial, dims))
                inflight.append((trial, job, runner.submit(job, trial.number)))
                asked += 1
            trial, job, fut = inflight[0]
            while not fut.done():
                runner.wait_any([fut], watch=[f for _, _, f in inflight])
            inflight.popleft()
            row = runner.row(fut, job)
            fut.release()
            _tell(study, trial, row, metric, constraints)
            told += 1
            progress.finished(row)
    finally:
        if inflight:   # interrupted: these trials stay RUNNING; resuming the study asks them again
            runner.client.cancel([f for _, _, f in inflight])
        progress.close()
    progress.event(runner.summary())
    rows = [dict(t.user_attrs['row']) for t in study.get_trials(deepcopy=False) if 'row' in t.user_attrs]
    return rows


def _tell(study: optuna.Study, trial: optuna.trial.Trial, row: dict[str, Any], metric: str,
          constraints: Sequence[tuple[str, str, float]]) -> None:
    from optuna.trial import TrialState

    trial.set_user_attr('row', row)
    value = row.get(metric)
    if row.get('error') or value is None or not math.isfinite(float(value)):
        study.tell(trial, state=TrialState.FAIL)
        return
    for (k, op, v), c in zip(constraints, constraint_values(row, constraints), strict=True):
        trial.set_constraint(f'{k}{op}{v:g}', c)     # <= 0: met (the sampler prefers feasible trials)
    trial.set_user_attr('feasible', feasible(row, metric, constraints))
    study.tell(trial, float(value))
