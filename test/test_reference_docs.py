"""docs/parameters.md and docs/topics.md are the pages generated from the tables, and the tables are complete.

Regenerate with ``scripts/dev.sh env python -m dual_space_controller.tools.reference_docs``.
"""

from __future__ import annotations

import re
import subprocess
import sys

from conftest import REPO

from dual_space_controller.ros import topics
from dual_space_controller.tools import reference_docs

REGENERATE = 'run: scripts/dev.sh env python -m dual_space_controller.tools.reference_docs'


def test_committed_docs_are_the_generated_ones() -> None:
    for name, text in reference_docs.generated().items():
        committed = (REPO / 'docs' / name).read_text()
        assert committed == text, f'docs/{name} is stale; {REGENERATE}'
    r = subprocess.run([sys.executable, '-m', 'dual_space_controller.tools.reference_docs', '--check'], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_check_finds_a_stale_page(tmp_path) -> None:
    reference_docs.main(['--out', str(tmp_path)])
    assert reference_docs.main(['--out', str(tmp_path), '--check']) == 0
    (tmp_path / 'topics.md').write_text('old\n')
    assert reference_docs.main(['--out', str(tmp_path), '--check']) == 1


def test_parameter_page_has_every_parameter_of_every_node() -> None:
    text = reference_docs.parameters_markdown()
    for node, table, _ in reference_docs.NODES:
        section = text.split(f'## `{node}`', 1)[1].split('\n## ', 1)[0]
        rows = re.findall(r'^\| `([^`]+)` \|', section, flags=re.M)
        assert rows == [s.name for s in table], node
    assert '| `torque_limit` | double_array | `[]` | N m |' in text     # an empty array default, written as in YAML


def test_topic_table_names_every_topic_constant_and_qos_profile() -> None:
    """Every TOPIC_* name of ros/topics.py is in the table (markers and the three status topics included),
    once, and every endpoint names a profile of the module."""
    constants = {v for k, v in vars(topics).items() if k.startswith('TOPIC_')}
    names = [t.name for t in topics.TOPICS]
    assert sorted(names) == sorted(constants) and len(set(names)) == len(names)
    for t in topics.TOPICS:
        assert t.publishers, t.name
        for e in (*t.publishers, *t.subscribers):
            assert e.qos in topics.QOS_PROFILES, (t.name, e.qos)
    page = reference_docs.topics_markdown()
    for name in names:
        assert f'| `{name}` |' in page


def test_readme_topic_table_is_complete_and_points_to_the_reference() -> None:
    readme = (REPO / 'README.md').read_text()
    section = readme.split('\n### Topics\n', 1)[1].split('\n### ', 1)[0]
    assert '(docs/topics.md)' in section
    missing = [t.name for t in topics.TOPICS if f'`{t.name}`' not in section]
    assert not missing, f"README's topic table lacks {missing}"
    assert '(docs/parameters.md)' in readme
