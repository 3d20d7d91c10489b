# mypy: allow-untyped-calls
"""The Foxglove layout of the package's topics, generated from the controller's state vector.

    python -m dual_space_controller.tools.foxglove_layout [--scenario line] [--out config/foxglove_layout.json]
        [--check]

``/controller/controller_state`` is a named vector (a JointState: ``name[i]`` = field, ``position[i]`` =
value; see the index table in :mod:`dual_space_controller.core.state_vector`). Foxglove's plot paths address
it by index (``/controller/controller_state.position[12]``), so the indices must match the node's layout:
this module builds the names with the node's own codec
(:meth:`~dual_space_controller.core.state_vector.StateLayout.from_step`) from one control step of the
scenario's controller, and writes the layout from them
(``test/test_ros_visualization.py`` checks that the committed file equals the generated one, and that the names
equal those of a running node). The layout is for the scenario's world (default: the SCARA, one feature
point, three dynamic parameters); regenerate it with ``--scenario planar3`` for the 3-joint arm.

Panels: two 3D panels, one in ``base_link`` (field of view on the plane, Cartesian region, desired and
end-effector paths) and one in ``psd_image`` (image region, desired and measured image paths, x and x_d),
both showing ``/controller/markers`` and ``/controller/path_markers`` (no TF is needed: each panel's display
frame is the markers' frame); plots of the image error, the image point against x_d, the phase flags, the
torques (commanded, and applied from ``/joint_states``), θ_hat, V_hat and the potentials, and the fault
counters; the three status topics as raw messages. Import it in Foxglove with Layouts -> Import from file,
connected to the graph through foxglove_bridge (or opened on an MCAP recording).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.core.config import build_config
from dual_space_controller.core.controller import DualSpaceController
from dual_space_controller.core.state_vector import StateLayout
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.tools.scenario import load_scenario

#: The committed layout.
LAYOUT_FILE = Path(__file__).resolve().parents[2] / 'config' / 'foxglove_layout.json'


def state_names(scenario: str = 'line') -> list[str]:
    """The names of ``/controller/controller_state`` for the scenario's controller (the node's own layout)."""
    scn = load_scenario(scenario)
    ctrl = DualSpaceController(build_config(scn.controller))
    cfg = ctrl.cfg
    state = ctrl.initial_state()
    q = np.asarray(scn.plant['initial_position'], dtype=np.float64)
    x = np.full(2 * cfg.m, math.nan)
    _tau, _new, out = ctrl.step(state, 0.0, q, np.zeros(cfg.n), x, None)
    return list(StateLayout.from_step(x, state.theta_hat, out).names)


def _plot(title: str, names: Sequence[str], fields: Sequence[str],
          extra: Sequence[tuple[str, str]] = ()) -> dict[str, Any]:
    """A Plot panel of controller_state fields (by index) and extra (path, label) series."""
    layout = StateLayout(names)
    paths = [{'value': f'{ros_topics.TOPIC_CONTROLLER_STATE}.position[{layout.position(f)}]', 'label': f,
              'enabled': True, 'timestampMethod': 'headerStamp'} for f in fields]
    paths += [{'value': v, 'label': label, 'enabled': True, 'timestampMethod': 'headerStamp'} for v, label in extra]
    return {'foxglovePanelTitle': title, 'title': title, 'paths': paths, 'showXAxisLabels': True,
            'showYAxisLabels': True, 'showLegend': True, 'legendDisplay': 'floating', 'showPlotValuesInLegend': True,
            'isSynced': True, 'xAxisVal': 'timestamp', 'followingViewWidth': 10}


def _scene(title: str, frame: str, target: Sequence[float], distance: float) -> dict[str, Any]:
    """A 3D panel following ``frame`` (top-down), with the controller's two marker topics."""
    return {'foxglovePanelTitle': title, 'followTf': frame, 'followMode': 'follow-pose',
            'cameraState': {'perspective': False, 'distance': distance, 'phi': 0.0, 'thetaOffset': 0.0,
                            'target': [0.0, 0.0, 0.0], 'targetOffset': [round(float(t), 6) for t in (*target[:2], 0.0)],
                            'targetOrientation': [0.0, 0.0, 0.0, 1.0], 'fovy': 45, 'near': 0.001, 'far': 100},
            'scene': {'transforms': {'showLabel': False}},
            'transforms': {}, 'layers': {},
            'topics': {ros_topics.TOPIC_MARKERS: {'visible': True}, ros_topics.TOPIC_PATH_MARKERS: {'visible': True}}}


def _stack(ids: Sequence[str], direction: str) -> Any:
    """A balanced split tree of panel ids (equal shares)."""
    if len(ids) == 1:
        return ids[0]
    half = len(ids) // 2
    return {'first': _stack(ids[:half], direction), 'second': _stack(ids[half:], direction),
            'direction': direction, 'splitPercentage': round(100.0 * half / len(ids), 3)}


def layout(names: Sequence[str], *, region_center: Sequence[float] = (0.42, 0.18),
           image_center: Sequence[float] = (-0.57, 0.69)) -> dict[str, Any]:
    """The Foxglove layout (``configById`` / ``layout`` tree) for a controller_state of these ``names``."""
    state = StateLayout(names)

    def vec(base: str) -> list[str]:
        return [f'{base}[{i}]' for i in range(state.size(base))]

    n_joints = len(vec('tau'))
    panels: dict[str, dict[str, Any]] = {
        '3D!base_link': _scene('base_link: field of view, Cartesian region, paths (m)', ros_topics.FRAME_BASE,
                               region_center, 0.6),
        '3D!psd_image': _scene('psd_image: image region, image paths (V)', ros_topics.FRAME_IMAGE, image_center, 0.25),
        'Plot!image_error': _plot('image error ||x - x_d|| (V)', names, ['image_error']),
        'Plot!image_point': _plot('image point x and x_d (V)', names, [*vec('x')[:2], *vec('x_d')[:2]]),
        'Plot!phase': _plot('phase (0 reaching, 1 transition, 2 tracking) and flags', names,
                            ['phase', 'in_image_region', 'in_cartesian_region', 'visible', 'running']),
        'Plot!torque': _plot('torque: commanded tau and applied effort (N m)', names, vec('tau'),
                             [(f'{ros_topics.TOPIC_JOINT_STATES}.effort[{j}]', f'effort[{j}]')
                              for j in range(n_joints)]),
        'Plot!theta_hat': _plot('theta_hat (adaptation)', names, vec('theta_hat')),
        'Plot!lyapunov': _plot('V_hat, P_c, P_r', names, ['V_hat', 'P_c', 'P_r']),
        'Plot!faults': _plot('faults: rejected inputs, stale states, withheld commands', names,
                             ['rejected_joint_states', 'rejected_images', 'stale_joint_states', 'withheld_commands',
                              'last_withheld_reason', 'input_age']),
    }
    status = {'RawMessages!plant_status': ros_topics.TOPIC_PLANT_STATUS,
              'RawMessages!camera_status': ros_topics.TOPIC_CAMERA_STATUS,
              'RawMessages!controller_status': ros_topics.TOPIC_CONTROLLER_STATUS}
    for pid, topic in status.items():
        panels[pid] = {'foxglovePanelTitle': topic, 'topicPath': topic, 'diffEnabled': False, 'diffMethod': 'custom',
                       'diffTopicPath': '', 'showFullMessageForDiff': False}
    plots = [p for p in panels if p.startswith('Plot!')]
    tree = {'first': {'first': '3D!base_link', 'second': '3D!psd_image', 'direction': 'column',
                      'splitPercentage': 50},
            'second': {'first': _stack(plots, 'column'), 'second': _stack(list(status), 'column'),
                       'direction': 'row', 'splitPercentage': 70},
            'direction': 'row', 'splitPercentage': 40}
    return {'configById': panels, 'globalVariables': {}, 'userNodes': {}, 'linkedGlobalVariables': [],
            'playbackConfig': {'speed': 1.0}, 'layout': tree}


def layout_text(scenario: str = 'line') -> str:
    """The layout file's text for a scenario (sorted keys: the file is reproducible)."""
    scn = load_scenario(scenario)
    c = scn.controller
    image_center = [0.5 * (c['image_region.x_hL'][0] + c['image_region.x_hR'][0]),
                    0.5 * (c['image_region.x_vB'][0] + c['image_region.x_vT'][0])]
    doc = layout(state_names(scenario), region_center=c['cartesian_region.center'], image_center=image_center)
    return json.dumps(doc, indent=2, sort_keys=True) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Write (or, with ``--check``, compare) the layout file; exit 1 when ``--check`` finds a difference."""
    ap = argparse.ArgumentParser(prog='foxglove_layout', description=__doc__.split('\n')[0])
    ap.add_argument('--scenario', default='line')
    ap.add_argument('--out', default=str(LAYOUT_FILE))
    ap.add_argument('--check', action='store_true', help='only compare the file with the generated layout')
    args = ap.parse_args(argv)
    text = layout_text(args.scenario)
    out = Path(args.out)
    if args.check:
        if not out.is_file() or out.read_text() != text:
            print(f'foxglove_layout: {out} differs from the generated layout (run without --check)', file=sys.stderr)
            return 1
        return 0
    out.write_text(text)
    print(f'foxglove_layout: wrote {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
