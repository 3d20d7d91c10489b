"""Scenarios: the set of ROS 2 parameter files that defines one experiment, for every host of the cores.

A scenario is ``config/scara_plant.yaml``, ``config/psd_camera.yaml``, ``config/controller.yaml`` (every
parameter at its default), then ``config/scenarios/<name>.yaml`` (the experiment's overrides), then any
``--params-file`` the user adds; later files override earlier ones parameter by parameter. The same files are
what the ROS nodes get with ``--ros-args --params-file``. The ``experiment`` section holds the run's own
settings (duration, ...), read by ``simulate`` and ``experiment``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dual_space_controller.core.config import CONTROLLER_PARAMS
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.core.params import (
    ParamSpec,
    ParamTable,
    config_dir,
    merge_param_files,
    node_overrides,
)
from dual_space_controller.ros.tables import CONTROLLER_NODE_PARAMS
from sim_plant.params import CAMERA_NODE_PARAMS, CAMERA_PARAMS, PLANT_NODE_PARAMS, PLANT_PARAMS

EXPERIMENT_PARAMS = ParamTable('experiment', [
    ParamSpec('duration', 'double', 20.0, 'simulated time of the run', 's', min=0.0, min_exclusive=True),
])

NODE_FILES = ('scara_plant.yaml', 'psd_camera.yaml', 'controller.yaml')

#: Parameters that only the ROS nodes have (their node tables, plain data): accepted in parameter files and
#: ignored by the offline tools.
ROS_ONLY_PARAMS: dict[str, frozenset[str]] = {
    'scara_plant': frozenset(s.name for s in PLANT_NODE_PARAMS),
    'psd_camera': frozenset(s.name for s in CAMERA_NODE_PARAMS),
    'controller': frozenset(s.name for s in CONTROLLER_NODE_PARAMS),
}
SCENARIOS = ('line', 'ellipse')   #: the paper's two experiments (config/scenarios has more)


@dataclass(frozen=True)
class Scenario:
    """Validated flat parameters of every node of one experiment, and the files they came from."""

    name: str
    files: tuple[Path, ...]
    plant: Mapping[str, Any]
    camera: Mapping[str, Any]
    controller: Mapping[str, Any]
    experiment: Mapping[str, Any]


def scenario_files(scenario: str | None, extra: Sequence[str | Path] = ()) -> list[Path]:
    """The parameter files of a scenario, in load order (``scenario`` None: the node defaults only)."""
    cdir = config_dir()
    files = [cdir / f for f in NODE_FILES]
    if scenario is not None:
        p = Path(scenario)
        named = cdir / 'scenarios' / f'{scenario}.yaml'
        if p.suffix in ('.yaml', '.yml') or p.exists():
            if not p.is_file():
                raise ConfigError('scenario', scenario, 'no such file')
            files.append(p)
        elif named.is_file():
            files.append(named)
        else:
            known = sorted(f.stem for f in (cdir / 'scenarios').glob('*.yaml'))
            raise ConfigError('scenario', scenario, f'must be one of {", ".join(known)} or a YAML file')
    files += [Path(f) for f in extra]
    return files


def load_scenario(scenario: str | None, extra: Sequence[str | Path] = (),
                  overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Scenario:
    """Read and validate every node's parameters of a scenario; ``overrides`` = {node: {param: value}} last."""
    files = scenario_files(scenario, extra)
    merged = merge_param_files(files)
    for node, params in (overrides or {}).items():
        merged.setdefault(node, {}).update(params)
    known = {'scara_plant', 'psd_camera', 'controller', 'experiment', '/**', 'recorder'}
    for node in merged:
        if node not in known:
            raise ConfigError('params_file', node, f'unknown node section (known: {", ".join(sorted(known))})')
    return Scenario(
        name=Path(scenario).stem if scenario else 'default',
        files=tuple(files),
        plant=node_overrides(merged, PLANT_PARAMS, ROS_ONLY_PARAMS['scara_plant']),
        camera=node_overrides(merged, CAMERA_PARAMS, ROS_ONLY_PARAMS['psd_camera']),
        controller=node_overrides(merged, CONTROLLER_PARAMS, ROS_ONLY_PARAMS['controller']),
        experiment=node_overrides(merged, EXPERIMENT_PARAMS),
    )
