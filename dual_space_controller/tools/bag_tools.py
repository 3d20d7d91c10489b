# mypy: allow-untyped-calls
"""A run from a bag: the time series of ``simulate``/``experiment`` and the meta a report needs.

:func:`bag_to_run` reads any rosbag2 MCAP bag with the package's topics (a bag directory or one ``.mcap``
file) -- one recorded from an ``experiment``, or on a real robot -- into the columns of
:func:`~dual_space_controller.tools.run_table.timeseries_columns` plus a ``meta`` mapping, so that
:func:`~dual_space_controller.tools.metrics.compute_metrics` and
:func:`~dual_space_controller.tools.report.write_report` serve it as they serve the offline loop.

What a bag carries (topics of :mod:`~dual_space_controller.ros`)
    ``/controller/controller_state`` (required: x_d, phase, s, τ, θ_hat, V_hat, ... of every step; decoded with
    :mod:`~dual_space_controller.core.state_vector`) and ``/joint_states`` (required: q, q_dot, and the applied
    effort); ``/scara_plant/marker_position`` (the simulator's ground truth, optional). The bag's messages
    fill a :class:`~dual_space_controller.tools.recording.Recording`, and the table is
    :func:`~dual_space_controller.tools.run_table.build_table` of it, as for the experiment's collector (one
    code path).

What the bag's ``metadata.yaml`` ``custom_data`` adds (written by :func:`write_run_meta`)
    ``dual_space_controller.meta``: a JSON object, :func:`~dual_space_controller.tools.metrics.run_meta` of the run
    (regions, field of view, true camera, θ_true, ...) plus, when the run was simulated, ``mode``,
    ``plant_params`` and ``camera_params`` (the simulator's validated flat parameters);
    ``dual_space_controller.core.config``: a JSON object, the controller's validated flat parameters
    (:data:`~dual_space_controller.core.config.CONTROLLER_PARAMS`). Both are compact one-line JSON
    strings; NaN in the meta is written as null (strict JSON), the parameters are finite after validation.

Which columns a bag yields
    * everything, bit-identical to the experiment's own table and the offline loop: with the controller,
      plant and camera parameters and the marker topic;
    * otherwise (a real robot, or a bag without ``custom_data``) what can be derived (see
      :mod:`~dual_space_controller.tools.run_table`): ``r_x``, ``r_y`` are NaN without the marker; ``x_h``,
      ``x_v`` (the "true" image point) are the **measured** image point without the true camera and the marker
      (the only image truth a real robot has; ``meta['image_truth']`` says which); ``V`` (28) is NaN without
      ``plant_params``; θ_true is NaN unless known; the control period comes from the parameters, else from
      the joint-state stamps; regions and field of view appear in the meta only when they are known.

A bag in which a topic had several publishers (another graph on the same ROS_DOMAIN_ID, seen from the recorded
sequence numbers: :func:`publishers_per_topic`) is read, with a note in the meta.
"""

from __future__ import annotations

import array
import json
import math
import os
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.reader import make_reader
from numpy.typing import NDArray
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from dual_space_controller.bag.errors import BagError, BagFormatError
from dual_space_controller.bag.reader import BagReader
from dual_space_controller.bag.recover import recovery_notes
from dual_space_controller.bag.writer import dump_metadata
from dual_space_controller.core.config import CONTROLLER_PARAMS
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.ros.tables import MODES
from dual_space_controller.tools.metrics import controller_meta, world_meta
from dual_space_controller.tools.progress import Progress
from dual_space_controller.tools.recording import DECODE_UNITS, RECORDING_TOPICS, Recording
from dual_space_controller.tools.run_table import TABLE_UNITS, RunTableError, build_table
from sim_plant.params import CAMERA_PARAMS, PLANT_PARAMS

Array = NDArray[np.float64]

#: custom_data key of the run's meta (JSON object).
META_KEY = 'dual_space_controller.meta'
#: custom_data key of the controller's validated flat parameters (JSON object).
PARAMS_KEY = 'dual_space_controller.core.config'

#: Every topic of the package's graph (what a run's bag should hold).
PACKAGE_TOPICS = (ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_MARKER, ros_topics.TOPIC_IMAGE_POINTS,
                  ros_topics.TOPIC_COMMANDS,
                  ros_topics.TOPIC_CONTROLLER_STATE, ros_topics.TOPIC_DESIRED_POINTS, ros_topics.TOPIC_CLOCK)

class BagRunError(BagError, ValueError):
    """A bag cannot be turned into a run (a required topic is missing or empty, inconsistent content)."""


# ---------------------------------------------------------------------------------------------------------
# Recording a run


def _strict_json(obj: Any) -> Any:
    """``obj`` with non-finite floats as None and numpy values as Python ones (strict JSON)."""
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _strict_json(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): _strict_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_strict_json(v) for v in obj]
    return obj


def _compact(obj: Any) -> str:
    """One-line JSON (no spaces between tokens: YAML never folds it)."""
    return json.dumps(obj, separators=(',', ':'), allow_nan=False, ensure_ascii=True)


def write_run_meta(bag_dir: str | os.PathLike[str], meta: Mapping[str, Any], controller_params: Mapping[str, Any],
                   *, mode: str | None = None, plant_params: Mapping[str, Any] | None = None,
                   camera_params: Mapping[str, Any] | None = None) -> dict[str, str]:
    """Add the run's meta and the controller's parameters to a closed bag's ``metadata.yaml`` ``custom_data``.

    ``meta``: :func:`~dual_space_controller.tools.metrics.run_meta` of the run (any JSON-able mapping; NaN is
    written as null). ``controller_params``: the controller's flat parameters; validated with
    :data:`~dual_space_controller.core.config.CONTROLLER_PARAMS` (missing names get their defaults,
    a bad value raises :class:`~dual_space_controller.core.errors.ConfigError` naming it) and stored complete.
    ``mode`` ('lockstep' | 'realtime'), ``plant_params`` and ``camera_params`` (the simulator's validated
    flat parameters) are added to the meta when given: with them, :func:`bag_to_run` rebuilds the true V
    and the true image point exactly as the experiment does.

    Only ``custom_data`` changes: the rest of metadata.yaml is re-emitted with the writer's own
    :func:`~dual_space_controller.bag.writer.dump_metadata` (same layout and QoS strings, which rosbags
    compares with the MCAP channels), written to a temporary file and renamed over the old one. The MCAP
    file is not touched (its embedded ``rosbag2`` metadata record keeps the custom_data of the recording).
    Existing keys are kept; these two are replaced. Returns the two added entries.
    Raises BagFormatError if the bag has no (readable) metadata.yaml -- e.g. its recorder was killed:
    :func:`~dual_space_controller.bag.recover.recover_bag` it first.
    """
    path = Path(bag_dir)
    meta_path = path / 'metadata.yaml'
    if not meta_path.is_file():
        raise BagFormatError(f'{path}: no metadata.yaml (is the bag closed? a killed recording needs '
                             'recover_bag BAG NEW first)')
    params = CONTROLLER_PARAMS.validate(dict(controller_params))
    doc_meta = dict(meta)
    if mode is not None:
        if mode not in MODES:
            raise ConfigError('mode', mode, f'must be one of {", ".join(MODES)}')
        doc_meta['mode'] = mode
    if plant_params is not None:
        doc_meta['plant_params'] = dict(plant_params)
    if camera_params is not None:
        doc_meta['camera_params'] = dict(camera_params)
    try:
        entries = {META_KEY: _compact(_strict_json(doc_meta)), PARAMS_KEY: _compact(params)}
    except (TypeError, ValueError) as e:
        raise ConfigError('controller_params', None, f'cannot be stored as JSON: {e}') from e
    try:
        doc = yaml.safe_load(meta_path.read_text(encoding='utf-8'))
    except (OSError, yaml.YAMLError) as e:
        raise BagFormatError(f'{meta_path}: cannot be read: {e}') from e
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagFormatError(f'{meta_path} has no rosbag2_bagfile_information mapping')
    custom = info.get('custom_data')
    custom = {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}
    custom.update(entries)
    info['custom_data'] = custom
    tmp = meta_path.with_name('.metadata.yaml.run-meta.tmp')
    tmp.write_text(dump_metadata(info), encoding='utf-8')
    os.replace(tmp, meta_path)
    with BagReader(path) as reader:     # the round trip must give the same strings back
        back = reader.custom_data
    if any(back.get(k) != v for k, v in entries.items()):
        raise BagFormatError(f'{meta_path}: custom_data did not read back unchanged')
    return entries


@dataclass
class RunInfo:
    """What a bag's ``custom_data`` says about its run (None: not recorded)."""

    meta: dict[str, Any] | None = None
    controller_params: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)   #: what was dropped or could not be read


def read_run_info(reader: BagReader) -> RunInfo:
    """Parse :data:`META_KEY` and :data:`PARAMS_KEY` from the bag's custom_data (absent: None).

    The parameters are validated again (a name this version does not know is dropped, one it lacks gets its
    default, each with a note, so an older bag still opens); a bad value raises ConfigError naming the
    parameter, text that is not a JSON object BagFormatError naming the key.
    """
    custom = reader.custom_data
    info = RunInfo()
    for key in (META_KEY, PARAMS_KEY):
        text = custom.get(key)
        if text is None:
            continue
        try:
            obj = json.loads(text)
        except ValueError as e:
            raise BagFormatError(f'{reader.path}: custom_data {key} is not valid JSON: {e}') from e
        if not isinstance(obj, dict):
            raise BagFormatError(f'{reader.path}: custom_data {key} must be a JSON object')
        if key == META_KEY:
            if isinstance(obj.get('theta_true'), list):      # strict JSON wrote NaN as null
                obj['theta_true'] = [math.nan if v is None else float(v) for v in obj['theta_true']]
            info.meta = obj
        else:
            unknown = sorted(set(obj) - set(CONTROLLER_PARAMS.specs))
            if unknown:
                info.notes.append(f'recorded controller parameters unknown to this version, ignored: {unknown}')
            absent = sorted(set(CONTROLLER_PARAMS.specs) - set(obj))
            if absent:
                info.notes.append(f'controller parameters not in the recording, at their defaults: {absent}')
            info.controller_params = CONTROLLER_PARAMS.validate(obj, allow_unknown=True)
    return info


# ---------------------------------------------------------------------------------------------------------
# Reading a run


def recording_from_bag(reader: BagReader, joint_names: Sequence[str] = (),
                       topics: Iterable[str] = RECORDING_TOPICS, progress: Progress | None = None) -> Recording:
    """A :class:`~dual_space_controller.tools.recording.Recording` of the bag's messages, decoded.

    Messages are taken per topic in log-time order (the order the recorder received them, which for each
    topic is the order it was published: the loop topics are reliable and ordered). Joint states are
    mapped to ``joint_names`` (empty: the names of each message, in its order). ``progress`` counts
    ``1 + DECODE_UNITS`` units per message (read, decoded).
    """
    rec = Recording()
    wanted = set(topics)
    for name in wanted:
        rec.raw[name] = []
    for m in reader.messages(wanted):
        rec.raw[m.topic].append(m.data)
        if progress is not None:
            progress.advance()
    rec.decode(list(joint_names), progress=progress)
    return rec


def publishers_per_topic(reader: BagReader, topics: Iterable[str], progress: Progress | None = None
                         ) -> dict[str, int]:
    """How many publishers each topic had, from the publication sequence numbers the recorder stored.

    Each publisher numbers its messages 1, 2, ...; when a number occurs k times on a topic, k publishers
    wrote to it (e.g. another process on the same ROS_DOMAIN_ID). 0 where the bag has no sequence numbers
    (the writer stored none). Complete files only (a recovered file is not scanned here: 0). ``progress``
    counts one unit per message scanned.
    """
    wanted = list(topics)
    counts: dict[str, Counter[int]] = {t: Counter() for t in wanted}
    if not reader.complete:
        return dict.fromkeys(wanted, 0)
    for path in reader.files:
        with open(path, 'rb') as f:
            for _, channel, message in make_reader(f).iter_messages(topics=wanted):
                if progress is not None:
                    progress.advance()
                if message.sequence:
                    counts[channel.topic][message.sequence] += 1
    return {t: (max(c.values()) if c else 0) for t, c in counts.items()}


def _first_joint_names(reader: BagReader) -> list[str]:
    for m in reader.messages({ros_topics.TOPIC_JOINT_STATES}):
        return list(deserialize_message(m.data, JointState).name)
    return []


def infer_mode(rec: Recording, topics: Mapping[str, Any]) -> str:
    """'lockstep' or 'realtime' from the recorded messages (when the meta does not say).

    The controller_state field ``input_age`` is exactly 0 in lockstep and a measured latency in realtime;
    without it, a recorded ``/clock`` means lockstep (the plant publishes it only then).
    """
    layout = rec.layout
    if layout is not None and 'input_age' in layout and rec.states:
        i = layout.position('input_age')
        return 'lockstep' if all(vec[i] == 0.0 for _, vec in rec.states) else 'realtime'
    return 'lockstep' if topics.get(ros_topics.TOPIC_CLOCK) else 'realtime'


def bag_name(bag: str | os.PathLike[str]) -> str:
    """A run name for a bag: the directory name, or the file stem of a lone .mcap."""
    p = Path(bag).resolve()
    return p.name if p.is_dir() else p.stem


def bag_to_run(bag: str | os.PathLike[str], *, mode: str | None = None, progress: Progress | None = None
               ) -> tuple[dict[str, Array], dict[str, Any]]:
    """The time series (columns of ``timeseries_columns``) and the report's meta of a bag.

    ``bag``: a bag directory or one ``.mcap`` file. ``mode`` overrides the recorded or inferred time mode.
    The meta is the recorded one (custom_data :data:`META_KEY`) or what can be derived, plus ``mode``,
    ``source`` (the bag), ``image_truth`` ('true projection' | 'measured'), ``has_marker``, ``has_true_V``,
    ``notes`` and ``recovery`` (:func:`~dual_space_controller.bag.recover.recovery_notes`: why the bag is not
    the complete recording; also in ``notes``). ``progress`` (its total is set here): the messages read and
    decoded, the steps tabulated. Raises BagFormatError for an unreadable bag (DamagedBagError for a damaged
    chunk) and BagRunError if it lacks
    ``/controller/controller_state`` or ``/joint_states``.
    """
    path = Path(bag)
    with BagReader(path) as reader:
        topics = reader.topics()
        counts = {t: i.message_count for t, i in topics.items()}
        missing = [t for t in (ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_CONTROLLER_STATE) if not counts.get(t)]
        if missing:
            raise BagRunError(f'{path}: no messages on {", ".join(missing)} (needed for a report; the bag has '
                              + (', '.join(f'{t} ({c})' for t, c in counts.items()) or 'no topics') + ')')
        info = read_run_info(reader)
        params = info.controller_params
        joint_names = list(params['joint_names']) if params else _first_joint_names(reader)
        if progress is not None:    # read, decoded, scanned; tabulated (TABLE_UNITS per controller state)
            progress.set_total((2 + DECODE_UNITS) * sum(counts.get(t, 0) for t in RECORDING_TOPICS)
                               + TABLE_UNITS * counts[ros_topics.TOPIC_CONTROLLER_STATE])
        rec = recording_from_bag(reader, joint_names, progress=progress)
        recovery = recovery_notes(reader)       # a recovered bag's mark, a killed recording read up to its end
        notes = list(info.notes) + recovery
        crowded = {t: k for t, k in publishers_per_topic(reader, RECORDING_TOPICS, progress).items() if k > 1}
        if crowded:
            notes.append(f'several publishers per topic {crowded}: another graph on the same ROS_DOMAIN_ID '
                         'was recorded too; the table mixes them')
    stored = dict(info.meta or {})
    run_mode = mode or stored.get('mode') or infer_mode(rec, counts)
    if run_mode not in MODES:
        raise ConfigError('mode', run_mode, f'must be one of {", ".join(MODES)}')
    plant_params = PLANT_PARAMS.validate(stored['plant_params']) if stored.get('plant_params') else None
    camera_params = CAMERA_PARAMS.validate(stored['camera_params']) if stored.get('camera_params') else None
    true_camera = (camera_params or stored.get('true_camera')) if rec.markers else None
    try:
        table, theta_true = build_table(rec, run_mode, controller_params=params, plant_params=plant_params,
                                        true_camera=true_camera, progress=progress)
    except RunTableError as e:
        raise BagRunError(f'{path}: {e}') from e
    meta: dict[str, Any] = dict(stored) if stored else {'scenario': bag_name(path)}
    if camera_params is not None:
        meta = {**world_meta(camera_params), **meta}
    if params is not None:
        meta = {**controller_meta(params), **meta}
    else:
        notes.append('no recorded controller parameters: regions unknown, control period from the stamps')
    meta.setdefault('dt', float(np.median(np.diff(table['t']))) if table['t'].size > 1 else None)
    if (plant_params is not None and params is not None) or 'theta_true' not in meta:
        meta['theta_true'] = [float(x) for x in theta_true]
    truth = 'true projection' if true_camera else 'measured'
    if not rec.markers:
        notes.append('no marker topic: r (ground truth) is NaN')
    if truth == 'measured':
        notes.append('image error from the measured image points (no true camera and marker)')
    if not np.isfinite(table['V']).any():
        notes.append("no plant parameters: the true V (28) is NaN (V_hat is the controller's estimate)")
    meta.update({'mode': run_mode, 'source': str(path), 'image_truth': truth, 'has_marker': bool(rec.markers),
                 'has_true_V': bool(np.isfinite(table['V']).any()), 'notes': notes, 'recovery': recovery})
    return table, meta


def is_bag(path: str | os.PathLike[str]) -> bool:
    """True for a ``.mcap`` file or a directory holding ``metadata.yaml`` or ``.mcap`` files."""
    p = Path(path)
    if p.is_file():
        return p.suffix == '.mcap'
    return p.is_dir() and ((p / 'metadata.yaml').is_file() or any(p.glob('*.mcap')))


def recording_completeness(bag: Path, nodes: Mapping[str, Any]) -> dict[str, Any]:
    """Is every message the nodes published in the bag, in order? (judged by the publishers' own counts).

    ``nodes``: the nodes' stats files (``published``: topic -> count). Returns per-topic published / recorded
    counts, the joint-state stamp gaps beside the plant's skipped periods, how many messages were written with
    a log time before an earlier one (``mcap doctor``'s warning), ``complete`` and a one-line ``summary``.
    """
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    from dual_space_controller.bag.reader import BagReader
    from dual_space_controller.ros import cdr
    from dual_space_controller.ros.topics import TOPIC_JOINT_STATES

    published: dict[str, int] = {}
    for stats in nodes.values():
        for topic, n in (stats.get('published') or {}).items():
            if n:
                published[topic] = published.get(topic, 0) + int(n)
    recorded: dict[str, int] = {}
    backwards = 0
    stamps = array.array('q')          # every joint-state stamp: 8 bytes each (a list of ints: ~36)
    with BagReader(bag) as reader:
        files = reader.files
    for f in files:
        # file order, one chunk at a time (mcap's StreamReader): mcap's iter_messages(log_time_order=False)
        # held 9.9 GB while reading the 16.5 million messages of a one-hour run
        with open(f, 'rb') as fh:
            last = -1
            chan_topic: dict[int, str] = {}
            for record in StreamReader(fh, skip_magic=False).records:
                if isinstance(record, Channel):
                    chan_topic[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = chan_topic[record.channel_id]
                    recorded[topic] = recorded.get(topic, 0) + 1
                    if record.log_time < last:
                        backwards += 1
                    last = max(last, record.log_time)
                    if topic == TOPIC_JOINT_STATES:
                        stamps.append(cdr.read_stamp(record.data))
    per_topic = {t: {'published': n, 'recorded': recorded.get(t, 0)} for t, n in sorted(published.items())}
    missing = {t: v['published'] - v['recorded'] for t, v in per_topic.items() if v['recorded'] < v['published']}
    gaps = 0
    if len(stamps) > 1:
        d = np.diff(np.sort(np.frombuffer(stamps, dtype=np.int64))).astype(np.float64)
        step = float(np.median(d))
        gaps = int(np.sum(np.maximum(np.round(d / step) - 1.0, 0.0))) if step > 0 else 0
    skipped = int((nodes.get('scara_plant') or {}).get('skipped_periods') or 0)
    total_pub = sum(published.values())
    total_missing = sum(missing.values())
    complete = bool(published) and not missing and backwards == 0 and gaps <= skipped
    if not published:
        summary = 'no publisher counts (the nodes wrote no stats files): completeness unknown'
    else:
        summary = (f'recorded {total_pub - total_missing} of {total_pub} published messages'
                   + (f" (missing: {', '.join(f'{t} {n}' for t, n in missing.items())})" if missing else '')
                   + f'; joint-state stamp gaps {gaps} (plant skipped {skipped} periods)'
                   + (f'; {backwards} messages out of log-time order' if backwards else ''))
    return {'complete': complete, 'summary': summary, 'topics': per_topic, 'missing': missing,
            'stamp_gaps': gaps, 'plant_skipped_periods': skipped, 'log_time_backwards': backwards}
