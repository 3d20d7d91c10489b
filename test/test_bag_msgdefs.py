"""Message definitions, RIHS01 type hashes (vs what rclpy reports) and rosbag2 QoS strings."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from hypothesis import given
from hypothesis import strategies as st
from rclpy.node import Node

from dual_space_controller.bag.errors import BagFormatError, MessageDefinitionError
from dual_space_controller.bag.msgdefs import (
    MessageDefinitions,
    compute_type_hash,
    default_definitions,
    normalize_type_name,
)
from dual_space_controller.bag.qos import (
    DURABILITY,
    HISTORY,
    LIVELINESS,
    RELIABILITY,
    QosProfile,
    QosTime,
    adapt_offer_to_recorded,
    adapt_request_to_offers,
    dump_channel_qos,
    load_qos,
)

TYPES = ['sensor_msgs/msg/JointState', 'std_msgs/msg/Float64MultiArray', 'geometry_msgs/msg/PointStamped',
         'rosgraph_msgs/msg/Clock', 'std_msgs/msg/String']


@pytest.mark.parametrize('type_name', TYPES)
def test_installed_hash_equals_rep2011_computation(type_name: str) -> None:
    defs = MessageDefinitions()
    doc = defs.type_description(type_name)
    assert doc is not None
    assert defs.type_hash(type_name) == compute_type_hash(doc['type_description_msg'])
    assert defs.type_hash(type_name).startswith('RIHS01_') and len(defs.type_hash(type_name)) == 7 + 64


@pytest.mark.ros
def test_type_hash_equals_what_rclpy_reports(ros_domain: int) -> None:
    from geometry_msgs.msg import PointStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    classes = [JointState, Float64MultiArray, PointStamped, Clock, String]
    context = rclpy.Context()
    rclpy.init(context=context)
    node = None
    try:
        node = Node('hash_probe', context=context)
        for i, cls in enumerate(classes):
            node.create_publisher(cls, f'/probe_{i}', 1)
        reported: dict[str, str] = {}
        deadline = time.monotonic() + 10.0
        while len(reported) < len(classes) and time.monotonic() < deadline:
            for i, type_name in enumerate(TYPES):
                infos = node.get_publishers_info_by_topic(f'/probe_{i}')
                if infos:
                    assert infos[0].topic_type == type_name
                    reported[type_name] = str(infos[0].topic_type_hash)
            time.sleep(0.02)
        assert reported == {t: default_definitions().type_hash(t) for t in TYPES}
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_definition_errors_and_names() -> None:
    assert normalize_type_name('sensor_msgs/JointState') == 'sensor_msgs/msg/JointState'
    assert normalize_type_name('sensor_msgs/msg/JointState') == 'sensor_msgs/msg/JointState'
    with pytest.raises(MessageDefinitionError, match='not of the form'):
        normalize_type_name('sensor_msgs/msg/JointState/extra')
    with pytest.raises(MessageDefinitionError, match="package 'nope_msgs' is not in the ament index"):
        default_definitions().definition('nope_msgs/msg/Thing')
    with pytest.raises(MessageDefinitionError, match=r'no \.msg or \.idl'):
        default_definitions().definition('std_msgs/msg/NoSuchType')
    with pytest.raises(MessageDefinitionError, match='AMENT_PREFIX_PATH is empty'):
        MessageDefinitions('').definition('std_msgs/msg/String')
    assert default_definitions().type_hash('std_msgs/msg/String') != ''
    # Definitions are cached: the same object comes back.
    defs = MessageDefinitions()
    assert defs.definition('std_msgs/msg/String') is defs.definition('std_msgs/msg/String')


times = st.one_of(st.just(QosTime(9223372036, 854775807)), st.just(QosTime(0, 0)),
                  st.builds(QosTime, st.integers(0, 10**6), st.integers(0, 999_999_999)))
profiles = st.builds(QosProfile, history=st.sampled_from(HISTORY), depth=st.integers(0, 10**6),
                     reliability=st.sampled_from(RELIABILITY), durability=st.sampled_from(DURABILITY),
                     deadline=times, lifespan=times, liveliness=st.sampled_from(LIVELINESS),
                     liveliness_lease_duration=times, avoid_ros_namespace_conventions=st.booleans())


@given(st.lists(profiles, max_size=4))
def test_channel_qos_string_round_trips(qos: list[QosProfile]) -> None:
    text = dump_channel_qos(qos)
    assert load_qos(text) == qos
    # It is plain YAML for the same list of mappings that metadata.yaml holds.
    assert (yaml.safe_load(text) or []) == [p.as_dict() for p in qos]
    assert load_qos([p.as_dict() for p in qos]) == qos
    assert not text.endswith('\n')  # yaml-cpp's Dump has no trailing newline


def test_qos_parsing_of_older_and_bad_input() -> None:
    v8 = ('- history: 3\n  depth: 0\n  reliability: 2\n  durability: 1\n'
          '  deadline:\n    sec: 1\n    nsec: 2\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n'
          '  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false')
    (p,) = load_qos(v8)
    assert (p.history, p.reliability, p.durability, p.liveliness) == \
        ('unknown', 'best_effort', 'transient_local', 'automatic')
    assert p.deadline == QosTime(1, 2) and p.lifespan.is_unspecified
    assert load_qos('') == [] and load_qos(None) == [] and load_qos('[]') == []
    with pytest.raises(BagFormatError, match='list of profiles'):
        load_qos('just a string')
    with pytest.raises(BagFormatError, match='not valid YAML'):
        load_qos('- [unclosed')
    with pytest.raises(BagFormatError, match='deadline'):
        load_qos('- deadline: 5')
    with pytest.raises(ValueError, match='reliability'):
        QosProfile(reliability='sometimes')


def test_rosbag2_adaptation_rules() -> None:
    reliable, best_effort = QosProfile(), QosProfile(reliability='best_effort')
    latched = QosProfile(durability='transient_local')
    assert adapt_request_to_offers([]) == ('reliable', 'volatile')
    assert adapt_request_to_offers([reliable, reliable]) == ('reliable', 'volatile')
    assert adapt_request_to_offers([reliable, best_effort]) == ('best_effort', 'volatile')
    assert adapt_request_to_offers([latched]) == ('reliable', 'transient_local')
    assert adapt_request_to_offers([latched, reliable]) == ('reliable', 'volatile')
    assert adapt_offer_to_recorded([]) is None
    assert adapt_offer_to_recorded([reliable, best_effort]) is None
    offer = adapt_offer_to_recorded([latched, QosProfile(durability='transient_local', depth=7)])
    assert offer is not None and offer.durability == 'transient_local' and offer.history == 'keep_last'


def test_dependency_rules_and_idl_fallback(tmp_path: Path) -> None:
    """rosbag2's rules on a synthetic package: same-package short names, sorted depth-first, once each;
    constants and bounded strings are no dependencies; IDL-only types fall back to ros2idl."""
    prefix = tmp_path / 'prefix'
    (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages').mkdir(parents=True)
    (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'fake_msgs').write_text('')
    msg = prefix / 'share' / 'fake_msgs' / 'msg'
    msg.mkdir(parents=True)
    texts = {
        'A.msg': '# comment: Ignored words\nint32 FOO=1\nstring<=5 short\nfake_msgs/C[] cs\nB b\n'
                 'std_msgs/Header header\n',
        'B.msg': 'float64 x\n',
        'C.msg': 'B[3] bs  # B again: listed once\n',
        'D.idl': '#include "fake_msgs/msg/E.idl"\nmodule fake_msgs { module msg { struct D { E e; }; }; };\n',
        'E.idl': 'module fake_msgs { module msg { struct E { double x; }; }; };\n',
    }
    for name, text in texts.items():
        (msg / name).write_text(text)
    defs = MessageDefinitions(f'{prefix}:{sys.prefix}')
    std = defs.share_dir('std_msgs').parent
    header = (std / 'std_msgs' / 'msg' / 'Header.msg').read_text()
    time_ = (std / 'builtin_interfaces' / 'msg' / 'Time.msg').read_text()
    d = '=' * 80
    assert defs.definition('fake_msgs/A') == ('ros2msg', texts['A.msg']
                                              + f'\n{d}\nMSG: fake_msgs/B\n' + texts['B.msg']
                                              + f'\n{d}\nMSG: fake_msgs/C\n' + texts['C.msg']
                                              + f'\n{d}\nMSG: std_msgs/Header\n' + header
                                              + f'\n{d}\nMSG: builtin_interfaces/Time\n' + time_)
    assert defs.definition('fake_msgs/msg/D') == ('ros2idl', f'{d}\nIDL: fake_msgs/msg/D\n' + texts['D.idl']
                                                  + f'\n{d}\nIDL: fake_msgs/msg/E\n' + texts['E.idl'])
    assert defs.type_hash('fake_msgs/msg/A') == ''  # no rosidl .json installed for it
