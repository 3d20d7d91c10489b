"""QoS profiles as rosbag2 stores them (``offered_qos_profiles``), without rclpy.

rosbag2 (Jazzy, metadata version 9) stores the QoS profiles the publishers of a topic offered in two places:

* the MCAP channel metadata ``offered_qos_profiles``: one string, the YAML that yaml-cpp's ``YAML::Dump``
  makes of the list of profiles (``rosbag2_storage::serialize_rclcpp_qos_vector``), policies as lower-case
  names (``reliable``, ``keep_last``...), durations as ``{sec, nsec}``;
* ``metadata.yaml``: the same list, as a YAML sequence under ``topic_metadata.offered_qos_profiles``.

Both are produced here from the same :class:`QosProfile` list, so they always parse to equal values; rosbags
matches the two and silently returns no messages when they differ (DESIGN.md section 5).

Policy names are those of ``rmw/qos_string_conversions.h``; an infinite duration is
``RMW_DURATION_INFINITE`` = 2^63 - 1 ns = ``{sec: 9223372036, nsec: 854775807}``, which is what the
middleware reports for a publisher that left deadline, lifespan and lease duration at their defaults.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import yaml

from dual_space_controller.bag.errors import BagFormatError

#: RMW_DURATION_INFINITE split as rosbag2 writes it (seconds, nanoseconds).
INFINITE_SEC = 9223372036
INFINITE_NSEC = 854775807

# Policy names in rmw enum order (rmw_qos_*_policy_e values 0, 1, 2, ...).
HISTORY = ('system_default', 'keep_last', 'keep_all', 'unknown')
RELIABILITY = ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available')
DURABILITY = ('system_default', 'transient_local', 'volatile', 'unknown', 'best_available')
LIVELINESS = ('system_default', 'automatic', 'manual_by_node', 'manual_by_topic', 'unknown', 'best_available')


@dataclass(frozen=True)
class QosTime:
    """A QoS duration as rmw_time_t: whole seconds and nanoseconds."""

    sec: int
    nsec: int

    @property
    def is_infinite(self) -> bool:
        """True for RMW_DURATION_INFINITE (and anything longer)."""
        return self.sec * 1_000_000_000 + self.nsec >= INFINITE_SEC * 1_000_000_000 + INFINITE_NSEC

    @property
    def is_unspecified(self) -> bool:
        """True for RMW_DURATION_UNSPECIFIED (0 s): the middleware's default."""
        return self.sec == 0 and self.nsec == 0

    @property
    def nanoseconds(self) -> int:
        """The duration in ns."""
        return self.sec * 1_000_000_000 + self.nsec


INFINITE = QosTime(INFINITE_SEC, INFINITE_NSEC)


@dataclass(frozen=True)
class QosProfile:
    """One QoS profile in rosbag2's vocabulary (the fields of rmw_qos_profile_t that rosbag2 records)."""

    history: str = 'unknown'
    depth: int = 0
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline: QosTime = INFINITE
    lifespan: QosTime = INFINITE
    liveliness: str = 'automatic'
    liveliness_lease_duration: QosTime = INFINITE
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        for field, allowed in (('history', HISTORY), ('reliability', RELIABILITY),
                               ('durability', DURABILITY), ('liveliness', LIVELINESS)):
            value = getattr(self, field)
            if value not in allowed:
                raise ValueError(f'QoS {field} {value!r} is not one of {", ".join(allowed)}')
        if self.depth < 0:
            raise ValueError(f'QoS depth {self.depth} must be >= 0')

    def as_dict(self) -> dict[str, Any]:
        """The profile as rosbag2 v9 writes it (key order as rosbag2's encoder)."""
        return {
            'history': self.history,
            'depth': self.depth,
            'reliability': self.reliability,
            'durability': self.durability,
            'deadline': {'sec': self.deadline.sec, 'nsec': self.deadline.nsec},
            'lifespan': {'sec': self.lifespan.sec, 'nsec': self.lifespan.nsec},
            'liveliness': self.liveliness,
            'liveliness_lease_duration': {'sec': self.liveliness_lease_duration.sec,
                                          'nsec': self.liveliness_lease_duration.nsec},
            'avoid_ros_namespace_conventions': self.avoid_ros_namespace_conventions,
        }


def default_offered_qos() -> QosProfile:
    """What the graph reports for a publisher created with rclpy's defaults (reliable, volatile, depth 10).

    The middleware does not report history or depth of remote endpoints, so they read ``unknown``/0, as in
    bags that ``ros2 bag record`` writes in Jazzy.
    """
    return QosProfile()


def dump_channel_qos(profiles: Sequence[QosProfile]) -> str:
    """The ``offered_qos_profiles`` channel-metadata string, in the layout yaml-cpp's ``YAML::Dump`` emits.

    >>> print(dump_channel_qos([QosProfile()]).splitlines()[0])
    - history: unknown
    """
    if not profiles:
        return '[]'
    lines: list[str] = []
    for p in profiles:
        d = p.as_dict()
        first = True
        for key, value in d.items():
            prefix = '- ' if first else '  '
            first = False
            if isinstance(value, dict):
                lines.append(f'{prefix}{key}:')
                lines.extend(f'    {k}: {v}' for k, v in value.items())
            elif isinstance(value, bool):
                lines.append(f'{prefix}{key}: {"true" if value else "false"}')
            else:
                lines.append(f'{prefix}{key}: {value}')
    return '\n'.join(lines)


def _policy(item: Mapping[str, Any], key: str, allowed: tuple[str, ...]) -> str:
    value = item.get(key, 'unknown')
    if isinstance(value, bool):
        raise BagFormatError(f'offered_qos_profiles: {key} = {value!r} is not a policy')
    if isinstance(value, int):
        # metadata version <= 8: the rmw enum value; the tuples above are in enum order.
        return allowed[value] if 0 <= value < len(allowed) else 'unknown'
    name = str(value).lower()
    return name if name in allowed else 'unknown'


def _time(item: Mapping[str, Any], key: str) -> QosTime:
    value = item.get(key)
    if value is None:
        return INFINITE
    if not isinstance(value, Mapping):
        raise BagFormatError(f'offered_qos_profiles: {key} must be {{sec, nsec}}, got {value!r}')
    try:
        return QosTime(int(value['sec']), int(value['nsec']))
    except (KeyError, TypeError, ValueError) as e:
        raise BagFormatError(f'offered_qos_profiles: {key} must be {{sec, nsec}}, got {value!r}') from e


def load_qos(data: str | Sequence[Mapping[str, Any]] | None) -> list[QosProfile]:
    """Parse ``offered_qos_profiles`` from a channel string or a metadata.yaml list (v8 integers or v9 names).

    Raises :class:`BagFormatError` when it is not a list of profiles.
    """
    if data is None or data == '':
        return []
    items: Any = data
    if isinstance(data, str):
        try:
            items = yaml.safe_load(data)
        except yaml.YAMLError as e:
            raise BagFormatError(f'offered_qos_profiles is not valid YAML: {e}') from e
        if items is None:
            return []
    if not isinstance(items, list) or not all(isinstance(i, Mapping) for i in items):
        raise BagFormatError(f'offered_qos_profiles must be a list of profiles, got {data!r:.200}')
    out: list[QosProfile] = []
    for item in items:
        try:
            depth = int(item.get('depth', 0))
        except (TypeError, ValueError) as e:
            raise BagFormatError(
                f'offered_qos_profiles: depth {item.get("depth")!r} is not an integer') from e
        out.append(QosProfile(
            history=_policy(item, 'history', HISTORY),
            depth=max(depth, 0),
            reliability=_policy(item, 'reliability', RELIABILITY),
            durability=_policy(item, 'durability', DURABILITY),
            deadline=_time(item, 'deadline'),
            lifespan=_time(item, 'lifespan'),
            liveliness=_policy(item, 'liveliness', LIVELINESS),
            liveliness_lease_duration=_time(item, 'liveliness_lease_duration'),
            avoid_ros_namespace_conventions=bool(item.get('avoid_ros_namespace_conventions', False)),
        ))
    return out


def adapt_request_to_offers(offers: Sequence[QosProfile]) -> tuple[str, str]:
    """Reliability and durability a subscription should request to connect to every offer.

    rosbag2's rule (``Rosbag2QoS::adapt_request_to_offers``): reliable only if every publisher offers
    reliable, transient_local only if every publisher offers it; otherwise best_effort / volatile, which
    match any offer. No offers: reliable, volatile (rosbag2's default request).
    """
    if not offers:
        return 'reliable', 'volatile'
    reliability = 'reliable' if all(o.reliability == 'reliable' for o in offers) else 'best_effort'
    durability = 'transient_local' if all(o.durability == 'transient_local' for o in offers) else 'volatile'
    return reliability, durability


def adapt_offer_to_recorded(profiles: Sequence[QosProfile]) -> QosProfile | None:
    """The profile a replaying publisher should offer, or ``None`` for the default.

    rosbag2's rule (``Rosbag2QoS::adapt_offer_to_recorded_offers``): if every recorded offer is the same in
    the policies that decide compatibility (reliability, durability, deadline, liveliness, lease duration),
    use it with keep_last 10 (the caller may change the history); a mixed set or no set falls back to the
    default.
    """
    if not profiles:
        return None
    ref = profiles[0]
    for p in profiles[1:]:
        if (p.reliability, p.durability, p.deadline, p.liveliness, p.liveliness_lease_duration) != (
                ref.reliability, ref.durability, ref.deadline, ref.liveliness, ref.liveliness_lease_duration):
            return None
    return replace(ref, history='keep_last', depth=10)
