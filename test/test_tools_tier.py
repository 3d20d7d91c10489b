"""The tools tier's structure: no import circle, offline tools without rclpy, modules of one job, θ_true, progress.

- no import circle among the package's modules (module-level and function-local imports alike; imports under
  ``if TYPE_CHECKING:`` are for the type checker only and do not count);
- ``simulate``, ``report`` and ``sweep`` (and what they import) import, and run offline, without rclpy;
- no module over 600 lines;
- the one θ_true helper equals what the controller's own regressor gives (SCARA, 3R arm, scaled links);
- the progress line: quiet for short work, one line per step % in a log, carriage returns on a terminal.
"""

from __future__ import annotations

import ast
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController
from dual_space_controller.tools.progress import Progress
from dual_space_controller.tools.run_table import controller_regressor, true_theta
from dual_space_controller.tools.scenario import load_scenario
from sim_plant.plant import ScaraPlant

PACKAGES = ('dual_space_controller', 'sim_plant')
MAX_LINES = 600
#: Modules allowed over MAX_LINES for now, and why.
TOO_LONG_FOR_NOW: dict[str, str] = {}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob('*.py')):
            name = '.'.join(path.relative_to(REPO).with_suffix('').parts)
            out[name.removesuffix('.__init__')] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package modules ``name`` imports anywhere in its file (not under ``if TYPE_CHECKING:``)."""
    found: set[str] = set()

    def add(target: str) -> None:
        if target in known and target != name:
            found.add(target)

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == 'TYPE_CHECKING':
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                parent = name.split('.')[:-node.level] if not path.name == '__init__.py' else \
                    name.split('.')[:len(name.split('.')) - node.level + 1]
                base = '.'.join([*parent, *([node.module] if node.module else [])])
            add(base)
            for alias in node.names:
                add(f'{base}.{alias.name}')
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(encoding='utf-8')))
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return out


def test_no_import_circle() -> None:
    mods = _modules()
    graph = {name: _imports(name, path, set(mods)) for name, path in mods.items()}
    assert 'dual_space_controller.tools.run_table' in graph['dual_space_controller.tools.bag_tools']
    assert _cycles(graph) == []
    # the checker sees a circle, also through a function-local import
    assert _cycles({**graph, 'dual_space_controller.tools.recording': {'dual_space_controller.tools.bag_tools'}})


def test_offline_tools_import_and_run_without_rclpy(tmp_path: Path) -> None:
    code = f'''
import sys
from dual_space_controller.tools import metrics, offline, progress, report, run_table, scenario, simulate, study
from dual_space_controller.core import state_vector
assert simulate.main(['--scenario', 'line', '--duration', '0.02', '--out', {str(tmp_path)!r}, '--no-plots']) == 0
assert report.main([{str(tmp_path)!r}, '--no-plots']) == 0
loaded = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.'))
assert not loaded, loaded
print('ok')
'''
    proc = subprocess.run([sys.executable, '-c', code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip().endswith('ok'), proc.stderr
    # and the check itself can fail: the bag tools do import rclpy
    proc = subprocess.run([sys.executable, '-c', "import sys; import dual_space_controller.tools.bag_tools; "
                           "assert 'rclpy' not in sys.modules"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0


def test_no_module_over_600_lines() -> None:
    long = {name: n for name, path in _modules().items()
            if (n := len(path.read_text(encoding='utf-8').splitlines())) > MAX_LINES}
    assert set(long) <= set(TOO_LONG_FOR_NOW), {k: v for k, v in long.items() if k not in TOO_LONG_FOR_NOW}


@pytest.mark.parametrize(('scenario', 'overrides'), [
    ('line', {}),
    ('planar3', {}),                                                 # numerically found base set (7)
    ('line', {'controller': {'kinematic_scale': 1.05}}),             # the controller's model has other links
    ('line', {'controller': {'adaptation.parameterization': 'base', 'adaptation.theta_hat0': [],
                             'adaptation.L_d': [0.5]}}),
])
def test_true_theta_is_the_controllers_parameterization(scenario: str, overrides: dict) -> None:
    scn = load_scenario(scenario, overrides=overrides)
    plant = ScaraPlant.from_params(scn.plant)
    ctrl = DualSpaceController(build_config(scn.controller))
    want = ctrl.reg.base_from_inertial(plant.true_inertial_parameters())
    got = true_theta(controller_regressor(scn.controller), plant)
    assert got.shape == (ctrl.n_theta,) and np.array_equal(got, want)
    assert np.array_equal(true_theta(ctrl.reg, plant), want)


def test_true_theta_of_another_arm_is_nan() -> None:
    scara, planar3 = load_scenario('line'), load_scenario('planar3')
    got = true_theta(controller_regressor(scara.controller), ScaraPlant.from_params(planar3.plant))
    assert got.shape == (3,) and np.isnan(got).all()


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_progress_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr('dual_space_controller.tools.progress.time.monotonic', clock)
    # a log: nothing during the first second, then one line per 25 %, and the end
    log = io.StringIO()
    with Progress('job', 100, stream=log, step=25.0, delay=1.0) as p:
        for k in range(100):
            clock.now = k * 0.05 + 0.01   # 5 s in all
            p.advance()
    lines = log.getvalue().splitlines()
    assert lines == ['job: 25% (25/100, 1.2 s)', 'job: 50% (50/100, 2.5 s)', 'job: 75% (75/100, 3.7 s)',
                     'job: done (100/100, 5.0 s)'], lines
    # short work stays quiet, also when it fails
    quiet = io.StringIO()
    clock.now = 0.0
    with pytest.raises(RuntimeError), Progress('short', 10, stream=quiet) as p:
        p.advance(5)
        raise RuntimeError('boom')
    assert quiet.getvalue() == ''
    # a terminal: redrawn in place (no newline before the end), at most every interval; 'stopped' on failure
    tty = io.StringIO()
    clock.now = 0.0
    with pytest.raises(RuntimeError), Progress('tty', 1000, stream=tty, delay=0.0, interval=0.5, tty=True) as p:
        p.set_total(2000)
        for k in range(1000):
            clock.now = k * 0.001 + 0.0001  # 1 s: redrawn at 0 and 0.5 s (checked every 2000 // 500 units)
            p.advance()
        raise RuntimeError('boom')
    assert tty.getvalue() == ('\rtty    0% (4/2000) 0.0 s\rtty   25% (504/2000) 0.5 s'
                              '\rtty   50% (1000/2000) 1.0 s stopped\n'), repr(tty.getvalue())
    with pytest.raises(ValueError, match='step'):
        Progress('bad', 1, step=0.0)
