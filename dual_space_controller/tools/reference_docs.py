"""The reference pages ``docs/parameters.md`` and ``docs/topics.md``, generated from the tables.

* parameters: every parameter of every node, from the node tables (plain data):
  :data:`~dual_space_controller.ros.tables.CONTROLLER_NODE_TABLE`,
  :data:`~sim_plant.params.PLANT_NODE_TABLE`, :data:`~sim_plant.params.CAMERA_NODE_TABLE`,
  :data:`~dual_space_controller.bag.tables.RECORDER_PARAMS`, :data:`~dual_space_controller.bag.tables.REPLAY_PARAMS`
  -- the same tables the nodes declare through :func:`~dual_space_controller.ros.params.declare_params`;
* topics: every topic of the graph, from :data:`~dual_space_controller.ros.topics.TOPICS`, with the QoS
  profiles they use.

Regenerate after changing a table::

    scripts/dev.sh env python -m dual_space_controller.tools.reference_docs          # writes docs/
    scripts/dev.sh env python -m dual_space_controller.tools.reference_docs --check  # exit 1 if docs/ is stale

``test/test_reference_docs.py`` holds the committed files equal to the generated ones.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rclpy.qos import QoSProfile

from dual_space_controller.bag.tables import RECORDER_PARAMS, REPLAY_PARAMS
from dual_space_controller.core.params import ParamSpec, ParamTable
from dual_space_controller.ros.tables import CONTROLLER_NODE_TABLE
from dual_space_controller.ros.topics import QOS_PROFILES, TOPICS, Endpoint
from sim_plant.params import CAMERA_NODE_TABLE, PLANT_NODE_TABLE

#: (executable, table, what the node is) per node, in the order of the page.
NODES: tuple[tuple[str, ParamTable, str], ...] = (
    ('controller', CONTROLLER_NODE_TABLE,
     'the dual-space controller. Its core parameters outside `RUNTIME_TUNABLE` (structure: URDF, regions, '
     'trajectory, camera model, ...) are read-only on the node; the tunable ones change at run time through '
     'the parameter services and apply at the top of the next control cycle, after the whole configuration '
     'was checked again.'),
    ('scara_plant', PLANT_NODE_TABLE,
     'the simulated SCARA arm. Cross-parameter rules (one value per joint of the URDF, ...) are checked when '
     'the plant is built, at start-up and for every run-time change.'),
    ('psd_camera', CAMERA_NODE_TABLE,
     'the simulated PSD camera. Lengths must match the number of feature points; h_min < h_max, v_min < v_max.'),
    ('recorder', RECORDER_PARAMS, 'records topics into a rosbag2 MCAP bag.'),
    ('replay', REPLAY_PARAMS,
     'republishes a bag with its recorded timing. Each parameter is also a command-line option '
     '(`replay BAG --rate 2 ...`); options win over `--ros-args -p`.'),
)

DOCS_DIR = Path(__file__).resolve().parents[2] / 'docs'
REGENERATE = 'scripts/dev.sh env python -m dual_space_controller.tools.reference_docs'


def _cell(text: str) -> str:
    return text.replace('|', '\\|').replace('\n', ' ')


def format_value(value: Any) -> str:
    """A default as it is written in a ROS 2 parameter file (YAML flow style)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple):
        return '[' + ', '.join(format_value(v) for v in value) + ']'
    return str(value)


def _rule(spec: ParamSpec) -> str:
    parts = [spec.rule] if spec.rule else []
    if spec.type.endswith('_array') and spec.length is None:
        parts.append('not empty')
    if spec.check is not None:   # a rule function's docstring says what it checks
        doc = (spec.check.__doc__ or '').strip().splitlines()
        text = re.sub(r'^``[^`]+``:\s*', '', doc[0]).rstrip('.') if doc else 'further rules checked by the node'
        parts.append(text[:1].lower() + text[1:])
    return '; '.join(parts)


def parameters_markdown() -> str:
    """The text of ``docs/parameters.md``."""
    lines = [
        '# Parameters of every node', '',
        f'Generated from the node tables by `{REGENERATE}`; do not edit (`test/test_reference_docs.py` holds '
        'this file equal to the generated one).', '',
        'Every parameter is declared with a descriptor (`ros2 param describe NODE NAME` shows the description, '
        'units, rule and range) and answers `ros2 param get` / `ros2 param dump`; a dump is a valid '
        '`--params-file`. A bad value at start-up is an error naming the parameter (exit status 1); at run '
        'time it is refused with the rule. *run time*: settable while the node runs; *read-only*: set it at '
        'start-up (`--ros-args --params-file FILE` or `-p NAME:=VALUE`). Arrays: "not empty" unless the rule '
        'says otherwise; an empty array is `[]` in a file and `"[]"` with `ros2 param set`.', '',
    ]
    for node, table, what in NODES:
        lines += [f'## `{node}`', '', f'`{node}`: {what}', '',
                  '| parameter | type | default | units | range / rule | set | description |',
                  '|---|---|---|---|---|---|---|']
        for spec in table:
            lines.append(f'| `{spec.name}` | {spec.type} | `{_cell(format_value(spec.default))}` | '
                         f'{_cell(spec.units)} | {_cell(_rule(spec))} | '
                         f'{"read-only" if spec.read_only else "run time"} | {_cell(spec.description)} |')
        lines.append('')
    return '\n'.join(lines)


def describe_qos(profile: QoSProfile) -> str:
    """``reliable, volatile, keep-last 1000`` for a profile."""
    history = profile.history.name.lower().replace('_', '-')
    depth = f' {profile.depth}' if history == 'keep-last' else ''
    return f'{profile.reliability.name.lower().replace("_", " ")}, ' \
        f'{profile.durability.name.lower().replace("_", " ")}, {history}{depth}'


def _endpoints(eps: Sequence[Endpoint]) -> str:
    return '<br>'.join(f'`{e.node}` ({e.qos}' + (f', {e.when}' if e.when else '') + ')' for e in eps) or '-'


def topics_markdown() -> str:
    """The text of ``docs/topics.md``."""
    lines = [
        '# Topics of the graph', '',
        f'Generated from `dual_space_controller/ros/topics.py` (`TOPICS`) by `{REGENERATE}`; do not edit '
        '(`test/test_reference_docs.py` holds this file equal to the generated one).', '',
        'Names are absolute; remap with `--ros-args -r OLD:=NEW`. Each endpoint names its QoS profile (below) '
        'and, if it exists only then, its condition. The `recorder` subscribes to the topics it is given (or '
        'every topic it discovers) with the reliability and durability their publishers offer; `replay` '
        'publishes a bag\'s topics with the QoS they were recorded with.', '',
        '| topic | type | publishers | subscribers | content, units |', '|---|---|---|---|---|',
    ]
    for t in TOPICS:
        lines.append(f'| `{t.name}` | {t.type} | {_endpoints(t.publishers)} | {_endpoints(t.subscribers)} | '
                     f'{_cell(t.content)} |')
    used = [name for name in QOS_PROFILES if any(e.qos == name for t in TOPICS
                                                 for e in (*t.publishers, *t.subscribers))]
    lines += ['', '## QoS profiles', '', '| profile | reliability, durability, history |', '|---|---|']
    lines += [f'| {name} | {describe_qos(QOS_PROFILES[name])} |' for name in used]
    lines.append('')
    return '\n'.join(lines)


def generated() -> dict[str, str]:
    """File name -> text of every generated page."""
    return {'parameters.md': parameters_markdown(), 'topics.md': topics_markdown()}


def main(argv: Sequence[str] | None = None) -> int:
    """Write the pages into ``--out`` (default: the repository's docs/); ``--check``: exit 1 if they differ."""
    ap = argparse.ArgumentParser(prog='reference_docs', description=(__doc__ or '').splitlines()[0])
    ap.add_argument('--out', default=str(DOCS_DIR), help='directory (default: docs/ of the source tree)')
    ap.add_argument('--check', action='store_true', help='only compare; exit 1 naming the stale files')
    args = ap.parse_args(argv)
    out = Path(args.out)
    pages = generated()
    if args.check:
        stale = [n for n, text in pages.items() if not (out / n).is_file() or (out / n).read_text() != text]
        if stale:
            print(f'reference_docs: stale in {out}: {", ".join(stale)} (regenerate: {REGENERATE})', file=sys.stderr)
            return 1
        print(f'reference_docs: {out}: up to date')
        return 0
    out.mkdir(parents=True, exist_ok=True)
    for name, text in pages.items():
        (out / name).write_text(text)
        print(f'reference_docs: wrote {out / name}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
