# mypy: allow-untyped-calls
"""A run from a bag: the time series of ``simulate``/``experiment`` and the meta a report needs.

:func:`bag_to_run` reads any rosbag2 MCAP bag with the package's topics (a bag directory or one ``.mcap``
file) -- one recorded from an ``experiment``, or on a real robot -- into the columns of
:func:`~dual_space_controller.tools.offline.timeseries_columns` plus a ``meta`` mapping, so that
:func:`~dual_space_controller.tools.metrics.compute_metrics` and
:func:`~dual_space_controller.tools.report.write_report`
serve it as they serve the offline loop.

What a bag carries (topics of :mod:`~dual_space_controller.ros`)
    ``/controller/controller_state`` (required: x_d, phase, s, τ, θ_hat, V_hat, ... of every step; see the
    index table of :mod:`~dual_space_controller.ros.controller_node`) and ``/joint_states`` (required: q, q_dot,
    and the applied effort); ``/scara_plant/marker_position`` (the simulator's ground truth, optional).
    Row k of the table is controller_state k with the joint state of the same stamp, and the effort of the
    next joint state (the torque applied over [t_k, t_k+1)), exactly as
    :func:`~dual_space_controller.tools.experiment.build_table` does for the experiment's collector.

What the bag's ``metadata.yaml`` ``custom_data`` adds (written by :func:`write_run_meta`)
    ``dual_space_controller.meta``: a JSON object, :func:`~dual_space_controller.tools.metrics.run_meta` of the run
    (regions, field of view, true camera, θ_true, ...) plus, when the run was simulated, ``mode``,
    ``plant_params`` and ``camera_params`` (the simulator's validated flat parameters);
    ``dual_space_controller.core.config``: a JSON object, the controller's validated flat parameters
    (:data:`~dual_space_controller.core.config.CONTROLLER_PARAMS`). Both are compact one-line JSON
    strings; NaN in the meta is written as null (strict JSON), the parameters are finite after validation.

Which columns a bag yields
    * everything (bit-identical to the experiment's own table): controller parameters, plant and camera
      parameters, and the marker topic. Then the table *is* :func:`~dual_space_controller.tools.experiment.build_table`
      of a :class:`~dual_space_controller.tools.experiment.Recording` filled from the bag (one code path).
    * otherwise (a real robot, or a bag without ``custom_data``) :func:`table_from_recording`, build_table
      generalised (the same rows when nothing is missing; tested), with what can be derived: ``r_x``, ``r_y`` are the
      marker if it was recorded, else NaN; ``x_h``, ``x_v`` (the "true" image point) are the projection of
      the marker through the true camera when both are known, else the **measured** image point (the only
      image truth a real robot has; ``meta['image_truth']`` says which); ``V`` (28) needs the true
      plant and is NaN without ``plant_params``; θ_true is NaN unless known. The control period comes from
      the parameters, else from the joint-state stamps; regions and field of view appear in the meta only
      when they are known.

The time of row k: lockstep ``k dt`` (k from the joint state's stamp, as the controller computes it), realtime
the time since the first joint state. A bag in which a topic had several publishers (another graph on the
same ROS_DOMAIN_ID, seen from the recorded sequence numbers: :func:`publishers_per_topic`) is read, with a
note in the meta.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from dual_space_controller.bag.errors import BagError, BagFormatError
from dual_space_controller.bag.reader import BagReader
from dual_space_controller.bag.writer import dump_metadata
from dual_space_controller.core.config import CONTROLLER_PARAMS
from dual_space_controller.core.errors import ConfigError
from dual_space_controller.ros import messages as ros_messages
from dual_space_controller.ros import topics as ros_topics
from dual_space_controller.ros.tables import MODES
from dual_space_controller.tools.experiment import ChildSpec, Recording, _field_slices, _step_output, build_table

Array = NDArray[np.float64]

#: custom_data key of the run's meta (JSON object).
META_KEY = 'dual_space_controller.meta'
#: custom_data key of the controller's validated flat parameters (JSON object).
PARAMS_KEY = 'dual_space_controller.core.config'

#: Every topic of the package's graph (what a run's bag should hold).
PACKAGE_TOPICS = (ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_MARKER, ros_topics.TOPIC_IMAGE_POINTS,
                  ros_topics.TOPIC_COMMANDS,
                  ros_topics.TOPIC_CONTROLLER_STATE, ros_topics.TOPIC_DESIRED_POINTS, ros_topics.TOPIC_CLOCK)

#: The topics :func:`bag_to_run` reads into a :class:`~dual_space_controller.tools.experiment.Recording`.
RECORDING_TOPICS = (ros_topics.TOPIC_JOINT_STATES, ros_topics.TOPIC_MARKER, ros_topics.TOPIC_IMAGE_POINTS,
                    ros_topics.TOPIC_CONTROLLER_STATE,
                    ros_topics.TOPIC_COMMANDS)


class BagRunError(BagError, ValueError):
    """A bag cannot be turned into a run (a required topic is missing or empty, inconsistent content)."""


# ---------------------------------------------------------------------------------------------------------
# Recording a run


def recorder_spec(bag_dir: str | os.PathLike[str], *, topics: Sequence[str] = PACKAGE_TOPICS,
                  discovery_period: float = 0.05, max_chunk_duration: float = 0.5,
                  name: str = 'recorder') -> ChildSpec:
    """The ``recorder`` process of a run: a child for ``run_experiment(extra=...)``.

    ``subscribes=True``: the nodes count it in ``wait_for_subscribers``, so it receives the first messages.
    ``discovery_period`` (s) is short so the recorder subscribes to every topic as soon as it has a publisher.
    """
    argv = [sys.executable, '-m', 'dual_space_controller.bag.recorder_node', '--ros-args',
            '-p', f'output:={Path(bag_dir)}', '-p', f'topics:=[{",".join(topics)}]',
            '-p', f'discovery_period:={float(discovery_period)!r}',
            '-p', f'max_chunk_duration:={float(max_chunk_duration)!r}']
    return ChildSpec(name, argv, subscribes=True)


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
    :func:`~dual_space_controller.bag.reader.recover_bag` it first.
    """
    path = Path(bag_dir)
    meta_path = path / 'metadata.yaml'
    if not meta_path.is_file():
        raise BagFormatError(f'{path}: no metadata.yaml (is the bag closed? a killed recording needs '
                             'dual_space_controller.bag.recover_bag first)')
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
                       topics: Iterable[str] = RECORDING_TOPICS) -> Recording:
    """A :class:`~dual_space_controller.tools.experiment.Recording` of the bag's messages, decoded.

    Messages are taken per topic in log-time order (the order the recorder received them, which for each
    topic is the order it was published: the loop topics are reliable and ordered). Joint states are
    mapped to ``joint_names`` (empty: the names of each message, in its order).
    """
    rec = Recording()
    wanted = set(topics)
    for name in wanted:
        rec.raw[name] = []
    for m in reader.messages(wanted):
        rec.raw[m.topic].append(m.data)
    rec.decode(list(joint_names))
    return rec


def publishers_per_topic(reader: BagReader, topics: Iterable[str]) -> dict[str, int]:
    """How many publishers each topic had, from the publication sequence numbers the recorder stored.

    Each publisher numbers its messages 1, 2, ...; when a number occurs k times on a topic, k publishers
    wrote to it (e.g. another process on the same ROS_DOMAIN_ID). 0 where the bag has no sequence numbers
    (the writer stored none). Complete files only (a recovered file is not scanned here: 0).
    """
    from collections import Counter

    from mcap.reader import make_reader

    wanted = list(topics)
    counts: dict[str, Counter[int]] = {t: Counter() for t in wanted}
    if not reader.complete:
        return dict.fromkeys(wanted, 0)
    for path in reader.files:
        with open(path, 'rb') as f:
            for _, channel, message in make_reader(f).iter_messages(topics=wanted):
                if message.sequence:
                    counts[channel.topic][message.sequence] += 1
    return {t: (max(c.values()) if c else 0) for t, c in counts.items()}


def _first_joint_names(reader: BagReader) -> list[str]:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    for m in reader.messages({ros_topics.TOPIC_JOINT_STATES}):
        return list(deserialize_message(m.data, JointState).name)
    return []


def infer_mode(rec: Recording, topics: Mapping[str, Any]) -> str:
    """'lockstep' or 'realtime' from the recorded messages (when the meta does not say).

    The controller_state field ``input_age`` is exactly 0 in lockstep and a measured latency in realtime;
    without it, a recorded ``/clock`` means lockstep (the plant publishes it only then).
    """
    names = rec.state_names or []
    if 'input_age' in names and rec.states:
        i = names.index('input_age')
        return 'lockstep' if all(vec[i] == 0.0 for _, vec in rec.states) else 'realtime'
    return 'lockstep' if topics.get(ros_topics.TOPIC_CLOCK) else 'realtime'


def _dt_from_stamps(stamps: Sequence[int]) -> float:
    """The control period (s) as the median spacing of the joint-state stamps, rounded to whole ns."""
    if len(stamps) < 2:
        raise BagRunError('cannot derive the control period: fewer than two joint states')
    d = np.diff(np.asarray(sorted(stamps), dtype=np.int64))
    d = d[d > 0]
    if d.size == 0:
        raise BagRunError('cannot derive the control period: every joint state has the same stamp')
    return float(round(float(np.median(d)))) * 1e-9


def table_from_recording(rec: Recording, mode: str, *, controller_params: Mapping[str, Any] | None = None,
                         plant_params: Mapping[str, Any] | None = None,
                         true_camera: Mapping[str, Any] | None = None) -> tuple[dict[str, Array], Array]:
    """The time series of a recording with whatever truth is known; returns (table, θ_true).

    :func:`~dual_space_controller.tools.experiment.build_table` generalised to a recording without the
    simulator's truth (see the module docstring for what each missing piece does). With the controller
    and plant parameters, the true camera and the markers it yields the same rows as ``build_table``
    (tested); sizes come from the controller_state layout (n from ``tau[..]``, m from ``x[..]``, n_theta
    from ``theta_hat[..]``), so no controller is needed to read a bag.
    """
    from dual_space_controller.core.controller import lyapunov
    from dual_space_controller.tools.offline import row_from_step, timeseries_columns

    state_names = rec.state_names
    if state_names is None or not rec.states:
        raise BagRunError('the bag has no controller_state messages: nothing to report')
    f = _field_slices(state_names)

    def size(name: str) -> int:
        s = f.get(name)
        if not isinstance(s, slice):
            raise BagRunError(f'controller_state has no {name}[..] entries (it has {len(state_names)} fields '
                              f'from {state_names[0]!r})')
        return int(s.stop) - int(s.start)

    n, m, n_theta = size('tau'), size('x') // 2, size('theta_hat')
    js = {s: (q, v, e) for s, q, v, e in rec.joint_states}
    if not js:
        raise BagRunError('the bag has no joint states with the controller\'s joints')
    js_stamps = sorted(js)
    next_stamp = dict(itertools.pairwise(js_stamps))
    t0 = js_stamps[0]
    dt = float(controller_params['control_period']) if controller_params else _dt_from_stamps(js_stamps)
    dt_ns = ros_messages.period_ns(dt)

    model = data = None
    theta_true = np.full(n_theta, math.nan)
    L_d = np.full(n_theta, math.nan)
    if controller_params is not None and plant_params is not None:
        from dual_space_controller.core.config import build_config
        from dual_space_controller.core.controller import DualSpaceController
        from sim_plant.plant import ScaraPlant

        plant = ScaraPlant.from_params(plant_params)
        ctrl = DualSpaceController(build_config(controller_params))
        try:
            theta_true = ctrl.reg.base_from_inertial(plant.true_inertial_parameters())
        except ValueError:
            pass
        L_d = ctrl.cfg.adaptation.L_d
        model, data = plant.model, plant.model.createData()
    cams = None
    if true_camera:
        from dual_space_controller.core.camera_model import camera_from_params

        cams = camera_from_params(dict(true_camera), '')
    have_markers = bool(rec.markers)
    nan_r = np.full(2, math.nan)
    cols = timeseries_columns(n, m, n_theta)
    rows: list[list[float]] = []
    for stamp, vec in rec.states:
        nxt = next_stamp.get(stamp)
        if stamp not in js or nxt is None or (have_markers and stamp not in rec.markers):
            continue
        q, v, _ = js[stamp]
        effort = js[nxt][2]

        def g(name: str, vec: Array = vec) -> Array:
            return np.asarray(vec[f[name]], dtype=np.float64)

        out = _step_output(f, vec)
        theta_hat = g('theta_hat')
        x_meas = g('x')
        r_true = rec.markers[stamp] if have_markers else nan_r
        x_true = cams.project(r_true) if cams is not None and have_markers else x_meas
        V = math.nan
        if model is not None:
            import pinocchio as pin

            kinetic = pin.computeKineticEnergy(model, data, q, out.s)
            V = lyapunov(kinetic, out.P_c, out.P_r, theta_hat - theta_true, L_d)
        t = round(stamp / dt_ns) * dt if mode == 'lockstep' else (stamp - t0) * 1e-9
        rows.append(row_from_step(t, q, v, x_true, x_meas, r_true, effort, theta_hat, out, V))
    if not rows:
        raise BagRunError('no complete control step in the bag (a controller_state with its joint state and '
                          'the next joint state' + (' and the marker' if have_markers else '') + ')')
    arr = np.array(rows, dtype=np.float64)
    return {c: arr[:, j] for j, c in enumerate(cols)}, np.asarray(theta_true, dtype=np.float64)


def _controller_meta(params: Mapping[str, Any]) -> dict[str, Any]:
    """The controller's part of :func:`~dual_space_controller.tools.metrics.run_meta` (no world, no files)."""
    c = params
    return {
        'controller_type': c['controller_type'],
        'trajectory': c['trajectory.type'],
        'dt': c['control_period'],
        'parameterization': c['adaptation.parameterization'],
        'image_region': {k: list(c[f'image_region.{k}']) for k in ('x_hL', 'x_hR', 'x_vB', 'x_vT')},
        'cartesian_region': {'center': list(c['cartesian_region.center']),
                             'half_width': list(c['cartesian_region.half_width'])},
        'theta_hat0': list(c['adaptation.theta_hat0']),
    }


def bag_name(bag: str | os.PathLike[str]) -> str:
    """A run name for a bag: the directory name, or the file stem of a lone .mcap."""
    p = Path(bag).resolve()
    return p.name if p.is_dir() else p.stem


def bag_to_run(bag: str | os.PathLike[str], *, mode: str | None = None) -> tuple[dict[str, Array], dict[str, Any]]:
    """The time series (columns of ``timeseries_columns``) and the report's meta of a bag.

    ``bag``: a bag directory or one ``.mcap`` file. ``mode`` overrides the recorded or inferred time mode.
    The meta is the recorded one (custom_data :data:`META_KEY`) or what can be derived, plus ``mode``,
    ``source`` (the bag), ``image_truth`` ('true projection' | 'measured'), ``has_marker``, ``has_true_V``
    and ``notes``. Raises BagFormatError for an unreadable bag and BagRunError if it lacks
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
        rec = recording_from_bag(reader, joint_names)
        notes = list(info.notes) + ([f'incomplete bag: {r}' for r in reader.recovery] if not reader.complete
                                    else [])
        crowded = {t: k for t, k in publishers_per_topic(reader, RECORDING_TOPICS).items() if k > 1}
        if crowded:
            notes.append(f'several publishers per topic {crowded}: another graph on the same ROS_DOMAIN_ID '
                         'was recorded too; the table mixes them')
    stored = dict(info.meta or {})
    run_mode = mode or stored.get('mode') or infer_mode(rec, counts)
    if run_mode not in MODES:
        raise ConfigError('mode', run_mode, f'must be one of {", ".join(MODES)}')
    plant_params, camera_params = stored.get('plant_params'), stored.get('camera_params')
    if params is not None and plant_params and camera_params and rec.markers:
        from dual_space_controller.tools.scenario import EXPERIMENT_PARAMS, Scenario
        from sim_plant.params import CAMERA_PARAMS, PLANT_PARAMS

        scn = Scenario(name=str(stored.get('scenario') or bag_name(path)),
                       files=tuple(Path(p) for p in stored.get('files', [])),
                       plant=PLANT_PARAMS.validate(plant_params), camera=CAMERA_PARAMS.validate(camera_params),
                       controller=params, experiment=EXPERIMENT_PARAMS.validate({}))
        table, meta = build_table(rec, scn, run_mode)          # the experiment's own code path
        meta = {**stored, **meta}
        truth = 'true projection'
    else:
        true_camera = stored.get('true_camera') if rec.markers else None
        table, theta_true = table_from_recording(rec, run_mode, controller_params=params,
                                                 plant_params=plant_params or None, true_camera=true_camera)
        meta = dict(stored) if stored else {'scenario': bag_name(path)}
        if params is not None:
            meta = {**_controller_meta(params), **meta}
        else:
            notes.append('no recorded controller parameters: regions unknown, control period from the stamps')
        meta.setdefault('dt', float(np.median(np.diff(table['t']))) if table['t'].size > 1 else None)
        if 'theta_true' not in meta:
            meta['theta_true'] = [float(x) for x in theta_true]
        truth = 'true projection' if true_camera else 'measured'
        if not rec.markers:
            notes.append('no marker topic: r (ground truth) is NaN')
        if truth == 'measured':
            notes.append('image error from the measured image points (no true camera and marker)')
        if not np.isfinite(table['V']).any():
            notes.append("no plant parameters: the true V (28) is NaN (V_hat is the controller's estimate)")
    meta.update({'mode': run_mode, 'source': str(path), 'image_truth': truth, 'has_marker': bool(rec.markers),
                 'has_true_V': bool(np.isfinite(table['V']).any()), 'notes': notes})
    return table, meta


def is_bag(path: str | os.PathLike[str]) -> bool:
    """True for a ``.mcap`` file or a directory holding ``metadata.yaml`` or ``.mcap`` files."""
    p = Path(path)
    if p.is_file():
        return p.suffix == '.mcap'
    return p.is_dir() and ((p / 'metadata.yaml').is_file() or any(p.glob('*.mcap')))

