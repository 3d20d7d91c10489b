# mypy: allow-untyped-calls
"""Parameter cases: garbage files, each parameter wrong in turn (start-up and run time)."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dual_space_controller.core.params import ParamSpec, ParamTable, write_param_file
from dual_space_controller.tools import harness
from dual_space_controller.tools.faults.base import NODE_EXIT_TIMEOUT, PARAM_CHECK_TIMEOUT, CaseResult


#: The nodes: (executable module, parameter table).
def node_tables() -> dict[str, tuple[str, ParamTable]]:
    """Each node's module and its full parameter table (core + ROS-only)."""
    from dual_space_controller.ros import controller_node
    from sim_plant import camera_node, plant_node

    return {'scara_plant': ('sim_plant.plant_node', plant_node.NODE_TABLE),
            'psd_camera': ('sim_plant.camera_node', camera_node.NODE_TABLE),
            'controller': ('dual_space_controller.ros.controller_node', controller_node.NODE_TABLE)}


_NO_RULE_TEXT = {'bool': 3, 'integer': 'seven', 'double': 'not a number', 'string': 12345}


def wrong_value(spec: ParamSpec) -> tuple[Any, str]:
    """A value that breaks ``spec``'s rules, and which rule: a bound, a choice, a length, else the type.

    Rules are preferred to type errors (they need the table's checks, not rclpy's): below ``min`` (or at an
    exclusive min), above ``max``, a string not among ``choices``, an odd order (``_even``), a list of the
    wrong length; otherwise a value of another type.
    """
    base = spec.type.removesuffix('_array')
    array = spec.type.endswith('_array')

    def wrap(x: Any) -> Any:
        n = (spec.length or len(spec.default) or 1) if array else 1
        return [x] * n if array else x

    if spec.choices:
        return wrap('no_such_choice'), f'one of {", ".join(spec.choices)}'
    if base in ('integer', 'double') and spec.min is not None:
        x = spec.min if spec.min_exclusive else spec.min - 1
        return wrap(int(x) if base == 'integer' else float(x)), f"{'>' if spec.min_exclusive else '>='} {spec.min:g}"
    if base in ('integer', 'double') and spec.max is not None:
        x = spec.max + 1
        return wrap(int(x) if base == 'integer' else float(x)), f'<= {spec.max:g}'
    if spec.check is not None and base == 'integer':
        return 21, 'the extra rule (odd)'
    if array and spec.length:
        return [spec.default[0] if spec.default else 1.0] * (spec.length + 1), f'{spec.length} elements'
    if array:
        return 'not a list', 'a list'
    return _NO_RULE_TEXT[base], f'a {base}'


def wrong_values(table: ParamTable) -> list[tuple[str, Any, str]]:
    """(name, wrong value, rule) for every parameter of ``table``."""
    return [(s.name, *wrong_value(s)) for s in table]


def check_startup(node: str, name: str, value: Any, run_dir: Path) -> tuple[int, str]:
    """Start ``node``'s ``main()`` here with a parameter file setting ``name`` to ``value``; (status, stderr).

    The executable's own code path (``rclpy.init`` with ``--params-file``, construction, ``run_node``'s
    error handling): the exit status it would return and what it printed. The file is the only one: rcl
    (Jazzy) silently keeps a parameter's first type when a later ``--params-file`` gives it a value of
    another type, so a wrongly typed value layered over ``config/<node>.yaml`` never reaches the node (the
    offline tools and ``experiment`` validate the files themselves and do see it). A value the node accepts
    would make it spin: SIGALRM stops it after :data:`PARAM_CHECK_TIMEOUT` (status 0 then: the check fails).
    """
    import importlib
    import tempfile

    module, _table = node_tables()[node]
    path = run_dir / f'{node}--{name}.yaml'
    write_param_file(path, {node: {name: value}})
    main = importlib.import_module(module).main

    def stop(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, stop)
    signal.setitimer(signal.ITIMER_REAL, PARAM_CHECK_TIMEOUT)
    # a real file, not a StringIO: the EventsExecutor enables faulthandler on sys.stderr's descriptor
    with tempfile.TemporaryFile('w+') as err:
        try:
            with contextlib.redirect_stderr(err):
                status = int(main([node, '--ros-args', '--params-file', str(path)]))
        except KeyboardInterrupt:
            status = 0
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, old)
        err.seek(0)
        text = err.read()
    return status, text


def check_runtime(table_nodes: Mapping[str, Any], wrong: Mapping[str, Sequence[tuple[str, Any, str]]]
                  ) -> list[tuple[str, str, bool, str]]:
    """Set every wrong value on the running nodes; (node, name, refused and unchanged, reason)."""
    from rclpy.exceptions import ParameterUninitializedException
    from rclpy.parameter import Parameter

    def value_of(node: Any, name: str) -> Any:
        try:
            return node.get_parameter(name).value
        except ParameterUninitializedException:    # an empty array parameter (declared by type)
            return []

    out = []
    for node_name, node in table_nodes.items():
        for name, value, _rule in wrong[node_name]:
            before = value_of(node, name)
            try:
                r = node.set_parameters([Parameter(name, value=value)])[0]
                ok, reason = not r.successful, r.reason
            except Exception as e:    # rclpy raises for some type mismatches: refused as well
                ok, reason = True, f'{type(e).__name__}: {e}'
            out.append((node_name, name, ok and _same(before, value_of(node, name)), reason))
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list | tuple) or isinstance(b, list | tuple) or hasattr(a, 'tolist'):
        return list(a) == list(b)
    return bool(a == b)


GARBAGE = b'\x00\xff\xfe garbage: [unclosed, {\n\t- ::: not yaml\n'


def parameter_files(run_dir: Path) -> CaseResult:
    """Garbage parameter files and every parameter wrong in turn, at start-up and at run time.

    Injected: for each node, a parameter file of garbage (a node process each); every parameter of every node
    (core and ROS-only) set to a value that breaks its rule, one file per parameter, at start-up (the
    executable's main(), in this process); the same values set at run time through the parameter service (the
    three nodes running in this process).
    Holds: garbage -> exit status 1 with the parse error on stderr, no traceback; each wrong parameter -> exit
    status 1 and the parameter named on stderr; at run time every one refused (by its rule, or read-only) and
    the value unchanged.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from dual_space_controller.tools.scenario import scenario_files

    res = CaseResult('parameter_files')
    run_dir.mkdir(parents=True, exist_ok=True)
    tables = node_tables()
    env = harness.child_env()
    base = scenario_files('line')
    procs = []
    try:
        for node, (module, _t) in tables.items():
            bad = run_dir / f'{node}-garbage.yaml'
            bad.write_bytes(GARBAGE)
            argv = [sys.executable, '-m', module, '--ros-args', '--params-file', str(bad)]
            procs.append((node, subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                                 stdin=subprocess.DEVNULL, text=True)))
        garbage = []
        for node, p in procs:
            try:
                _o, err = p.communicate(timeout=NODE_EXIT_TIMEOUT)
            except subprocess.TimeoutExpired:
                p.kill()
                _o, err = p.communicate()
            garbage.append((node, p.returncode, err))
    finally:
        for _n, p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for node, rc, err in garbage:
        res.check(f'{node}: a garbage file -> exit 1, the error on stderr, no traceback',
                  rc == 1 and 'error' in err.lower() and 'Traceback' not in err,
                  f'exit {rc}: {err.strip().splitlines()[-1][:160] if err.strip() else "(no stderr)"}')
    wrong = {node: wrong_values(t) for node, (_m, t) in tables.items()}
    startup_fail: list[str] = []
    n_startup = 0
    for node, rows in wrong.items():
        for name, value, rule in rows:
            status, err = check_startup(node, name, value, run_dir)
            n_startup += 1
            if status != 1 or f"parameter '{name}'" not in err:
                startup_fail.append(f'{node} {name}={value!r} (rule {rule}): exit {status}, {err.strip()[-200:]!r}')
    res.check('start-up: every parameter of every node wrong in turn -> exit 1 naming it',
              not startup_fail, f'{n_startup - len(startup_fail)}/{n_startup} refused' +
              ('; ' + ' | '.join(startup_fail[:5]) if startup_fail else ''))
    ctx = Context()
    rclpy.init(args=['faults', '--ros-args', *[a for f in base for a in ('--params-file', str(f))]], context=ctx)
    nodes: dict[str, Any] = {}
    try:
        from dual_space_controller.ros.controller_node import ControllerNode
        from sim_plant.camera_node import CameraNode
        from sim_plant.plant_node import PlantNode

        lockstep = [Parameter('mode', value='lockstep')]
        nodes = {'scara_plant': PlantNode(context=ctx, parameter_overrides=lockstep),
                 'psd_camera': CameraNode(context=ctx, parameter_overrides=lockstep),
                 'controller': ControllerNode(context=ctx, parameter_overrides=lockstep)}
        runtime = check_runtime(nodes, wrong)
    finally:
        for n in nodes.values():
            n.destroy_node()
        from rclpy.utilities import try_shutdown

        try_shutdown(context=ctx)
    bad_rt = [f'{n} {p}: {why[:120]}' for n, p, ok, why in runtime if not ok]
    res.check('run time: every wrong value refused, the parameter unchanged', not bad_rt,
              f'{len(runtime) - len(bad_rt)}/{len(runtime)} refused'
              + ('; ' + ' | '.join(bad_rt[:5]) if bad_rt else ''))
    res.figures |= {'recovery time': 'n/a', 'peak error': 'n/a', 'peak torque': 'n/a',
                    'messages rejected': f'{len(garbage)} garbage files, {n_startup} wrong files at start-up, '
                                         f'{len(runtime)} run-time sets: all refused'
                    if res.passed else 'see the checks'}
    return res


