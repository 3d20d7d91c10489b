"""A rosbag2-compatible MCAP bag writer for pre-serialized (CDR) messages, without rclpy.

The output is what ``ros2 bag record -s mcap`` writes in Jazzy, so ``ros2 bag``, rosbags, Foxglove and the
``mcap`` tools read it:

* a bag directory ``<dir>/`` with ``metadata.yaml`` (``rosbag2_bagfile_information``, version 9) and one
  MCAP file ``<dir>/<dirname>_0.mcap``;
* MCAP profile ``ros2``; one schema per type, encoding ``ros2msg``, holding the full definition with all
  dependencies (:mod:`~dual_space_controller.bag.msgdefs`); one channel per topic, message encoding ``cdr``,
  metadata ``offered_qos_profiles`` (the YAML string rosbag2 writes) and ``topic_type_hash`` (RIHS01);
* chunked data (zstd by default) with message indexes; a summary with schemas, channels, statistics, chunk
  and metadata indexes and summary offsets; at close a ``rosbag2`` metadata record holding the same metadata
  as ``metadata.yaml`` (as rosbag2_storage_mcap does).

**Crash safety.** A chunk is closed and written to the file when its uncompressed size reaches
``chunk_size`` or when its first message is older than ``max_chunk_duration_s`` (measured on the writer's
monotonic clock, not on the messages' log times), whichever comes first; a background thread closes a chunk
on time even if no further message arrives. Every closed chunk goes straight to the operating system (no
user-space buffer), so a SIGKILL loses at most the open chunk:

    worst-case loss = the messages written during the last ``max_chunk_duration_s`` (plus the flush
    thread's wake-up latency, a few ms), and never more than ``chunk_size`` bytes of records,

plus the summary and ``metadata.yaml``, which only :meth:`BagWriter.close` writes;
:class:`~dual_space_controller.bag.reader.BagReader` recovers everything else from such a file. (The OS
holds written data in its page cache, so this covers a killed process, not a power cut; no fsync is done.)

``compression_format``/``compression_mode`` in ``metadata.yaml`` stay empty: chunk compression is internal to
the MCAP storage (rosbag2's ``compression: Zstd`` storage option); rosbag2's own ``file``/``message``
compression modes are something else, and readers would try to decompress the file or each message.

Example::

    with BagWriter('bags/run1', max_chunk_duration_s=0.5) as bag:
        bag.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        bag.write('/joint_states', serialize_message(msg), log_time_ns=t, publish_time_ns=t)
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, cast

import yaml
from mcap.records import MessageIndex
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from dual_space_controller import __version__
from dual_space_controller.bag.errors import BagWriteError
from dual_space_controller.bag.msgdefs import MessageDefinitions, default_definitions, normalize_type_name
from dual_space_controller.bag.qos import QosProfile, default_offered_qos, dump_channel_qos

LIBRARY = f'dual_space_controller.bag/{__version__}; {LIBRARY_IDENTIFIER}'
ROSBAG2_VERSION = 9
ROS_DISTRO = 'jazzy'
COMPRESSIONS = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4, 'none': CompressionType.NONE}

# Bytes a message record adds to a chunk besides its payload: opcode 1, length 8, channel 2, sequence 4,
# log time 8, publish time 8.
_MESSAGE_RECORD_OVERHEAD = 31
_U64 = 1 << 64
_U32 = 1 << 32


def _reason(e: BaseException) -> str:
    """The OS's words for an error (``No space left on device``), else the exception's text."""
    for x in (e, e.__cause__):
        if isinstance(x, OSError) and x.strerror:
            return x.strerror
    return str(e)


class _Sink:
    """Unbuffered file output for mcap's Writer: every ``write`` reaches the OS before it returns."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, 'O_CLOEXEC', 0), 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing is buffered here."""

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class _MessageAppender:
    """What mcap's ``Writer.add_message`` does for a chunked writer, without its per-message objects.

    mcap 1.6 builds a ``Message`` dataclass per message and writes it field by field (five ``struct.pack`` calls
    and a seek back for the length): 5.9 us a message here, most of the recorder's work (seven messages a control
    step). This appends the same record (opcode, length, channel, sequence, log and publish time, data) with one
    pack into the open chunk, updates the chunk's message index and times and the file's statistics as
    ``add_message`` does, and leaves chunk ends to :class:`BagWriter` (mcap's own size trigger is off). The file
    is byte-identical to mcap's (``test/test_bag_writer.py``). :meth:`attach` returns None for an mcap whose
    writer is not laid out as 1.6's; :class:`BagWriter` then calls ``add_message``.
    """

    _HEAD = struct.Struct('<BQHIQQ')   # opcode, record length, channel id, sequence, log time, publish time
    _OPCODE = 0x05                     # Message
    _FIELDS = 22                       # the record's bytes before the data

    def __init__(self, stats: Any, chunk: Any) -> None:
        self._stats, self._chunk, self._pack = stats, chunk, self._HEAD.pack

    @classmethod
    def attach(cls, writer: Any) -> _MessageAppender | None:
        stats = getattr(writer, '_Writer__statistics', None)
        chunk = getattr(writer, '_Writer__chunk_builder', None)
        needed = ('num_messages', 'message_start_time', 'message_end_time', 'message_indices', 'record_writer')
        if stats is None or chunk is None or not all(hasattr(chunk, a) for a in needed) \
                or not hasattr(chunk.record_writer, '_buffer') or not hasattr(stats, 'channel_message_counts'):
            return None
        return cls(stats, chunk)

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        s, c = self._stats, self._chunk
        if s.message_count == 0 or log_time < s.message_start_time:
            s.message_start_time = log_time
        if log_time > s.message_end_time:
            s.message_end_time = log_time
        s.channel_message_counts[channel_id] += 1
        s.message_count += 1
        if c.num_messages == 0 or log_time < c.message_start_time:
            c.message_start_time = log_time
        if log_time > c.message_end_time:
            c.message_end_time = log_time
        index = c.message_indices.get(channel_id)
        if index is None:
            index = c.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        buf = c.record_writer._buffer
        index.records.append((log_time, buf.tell()))
        c.num_messages += 1
        buf.write(self._pack(self._OPCODE, self._FIELDS + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)


@dataclass
class _Topic:
    name: str
    type_name: str
    channel_id: int
    qos: list[QosProfile]
    qos_string: str
    type_hash: str
    count: int = 0


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a closed bag: what metadata.yaml says about it."""

    name: str
    type_name: str
    message_count: int
    offered_qos_profiles: str
    type_hash: str


@dataclass(frozen=True)
class BagSummary:
    """What a closed :class:`BagWriter` wrote."""

    bag_dir: Path
    mcap_path: Path
    message_count: int
    start_time_ns: int
    duration_ns: int
    chunk_count: int
    topics: dict[str, TopicSummary] = field(default_factory=dict)


class _IndentDumper(yaml.SafeDumper):  # type: ignore[misc]  # PyYAML has no type stubs here
    """Block-style YAML with indented sequences, the layout yaml-cpp gives rosbag2's metadata.yaml."""

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:
        super().increase_indent(flow, False)


def dump_metadata(info: Mapping[str, Any]) -> str:
    """``metadata.yaml`` text for the inner ``rosbag2_bagfile_information`` mapping."""
    return str(yaml.dump({'rosbag2_bagfile_information': dict(info)}, Dumper=_IndentDumper, sort_keys=False,
                         default_flow_style=False, allow_unicode=True, width=1 << 16))


def _check_positive_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise BagWriteError(f'{name} must be an integer >= {minimum}, got {value!r}')
    return value


class BagWriter:
    """Writes one rosbag2 bag directory with a single MCAP file; a context manager.

    Parameters (keyword-only after ``bag_dir``):

    * ``chunk_size``: close a chunk when its uncompressed records reach this many bytes (default 1 MiB).
    * ``max_chunk_duration_s``: close a chunk when its first message is this old, in s (default 1.0); this
      bounds what a SIGKILL can lose (see the module docstring).
    * ``compression``: ``'zstd'`` (default), ``'lz4'`` or ``'none'`` for the chunks.
    * ``overwrite``: replace this writer's files in an existing directory (default: refuse a non-empty one).
    * ``custom_data``: ``metadata.yaml`` ``custom_data`` (strings); also settable via :attr:`custom_data`
      until :meth:`close`.
    * ``auto_flush``: run the thread that closes chunks on time when no messages arrive (default True).
    * ``definitions``: where message definitions come from (default: the ament index of AMENT_PREFIX_PATH).

    Thread-safe: :meth:`write` may be called from any thread.
    """

    def __init__(self, bag_dir: str | os.PathLike[str], *, chunk_size: int = 1 << 20,
                 max_chunk_duration_s: float = 1.0, compression: str = 'zstd', overwrite: bool = False,
                 custom_data: Mapping[str, str] | None = None, auto_flush: bool = True,
                 definitions: MessageDefinitions | None = None) -> None:
        self._chunk_size = _check_positive_int('chunk_size', chunk_size, 1)
        if isinstance(max_chunk_duration_s, bool) or not isinstance(max_chunk_duration_s, int | float) \
                or not math.isfinite(max_chunk_duration_s) or max_chunk_duration_s <= 0:
            raise BagWriteError(
                f'max_chunk_duration_s must be a finite number > 0 s, got {max_chunk_duration_s!r}')
        self._max_chunk_duration = float(max_chunk_duration_s)
        if compression not in COMPRESSIONS:
            raise BagWriteError(f'compression must be one of {", ".join(COMPRESSIONS)}, got {compression!r}')
        self._compression = compression
        self._definitions = definitions or default_definitions()
        self.custom_data: dict[str, str] = {str(k): str(v) for k, v in (custom_data or {}).items()}

        self.bag_dir = Path(bag_dir)
        if not self.bag_dir.name or self.bag_dir.name in ('.', '..'):
            raise BagWriteError(
                f'bag directory {str(bag_dir)!r} needs a name (its MCAP file is <name>_0.mcap)')
        self.mcap_path = self.bag_dir / f'{self.bag_dir.name}_0.mcap'
        self.metadata_path = self.bag_dir / 'metadata.yaml'
        if self.bag_dir.exists():
            if not self.bag_dir.is_dir():
                raise BagWriteError(f'bag path {self.bag_dir} exists and is not a directory')
            if any(self.bag_dir.iterdir()):
                if not overwrite:
                    raise BagWriteError(f'bag directory {self.bag_dir} exists and is not empty '
                                        '(choose another output or pass overwrite=True)')
                for p in (self.metadata_path, self.mcap_path):
                    p.unlink(missing_ok=True)
        try:
            self.bag_dir.mkdir(parents=True, exist_ok=True)
            self._sink = _Sink(self.mcap_path)
        except OSError as e:
            raise BagWriteError(f'cannot create bag {self.mcap_path}: {e.strerror}') from e

        # mcap's own size trigger is disabled (huge chunk_size): this class decides when a chunk ends, so
        # it knows when a chunk is open and how old it is.
        self._mcap: Any = McapWriter(cast(IO[bytes], self._sink), chunk_size=1 << 62,
                                     compression=COMPRESSIONS[compression], index_types=IndexType.ALL,
                                     repeat_channels=True, repeat_schemas=True, use_chunking=True,
                                     use_statistics=True, use_summary_offsets=True, enable_crcs=True)
        try:
            self._mcap.start(profile='ros2', library=LIBRARY)
        except OSError as e:   # e.g. ENOSPC: nothing that looks like a bag is left behind
            self._sink.close()
            self.mcap_path.unlink(missing_ok=True)
            raise BagWriteError(f'cannot write bag {self.mcap_path}: {e.strerror}') from e

        self._append = _MessageAppender.attach(self._mcap)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._count = 0
        self._t_min = 0
        self._t_max = 0
        self._chunk_bytes = 0
        self._chunk_messages = 0
        self._chunk_opened: float | None = None  # time.monotonic() of the open chunk's first message
        self._chunks = 0
        self._closed = False
        self._summary: BagSummary | None = None
        self._flusher: threading.Thread | None = None
        if auto_flush:
            self._flusher = threading.Thread(target=self._flush_loop, name=f'bag-flush:{self.bag_dir.name}',
                                             daemon=True)
            self._flusher.start()

    # -- context manager ---------------------------------------------------------------------------------
    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- properties --------------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._count

    @property
    def chunk_count(self) -> int:
        """Chunks closed so far."""
        return self._chunks

    @property
    def max_chunk_duration_s(self) -> float:
        """The time bound of an open chunk, s."""
        return self._max_chunk_duration

    @property
    def chunk_size(self) -> int:
        """The size bound of an open chunk (uncompressed bytes)."""
        return self._chunk_size

    def topic_counts(self) -> dict[str, int]:
        """Messages written per topic."""
        with self._lock:
            return {name: t.count for name, t in self._topics.items()}

    def has_topic(self, name: str) -> bool:
        """True if ``name`` was added."""
        return name in self._topics

    # -- writing -----------------------------------------------------------------------------------------
    def add_topic(self, name: str, type_name: str, *, qos: QosProfile | Sequence[QosProfile] | None = None,
                  type_hash: str | None = None, message_definition: tuple[str, str] | None = None) -> None:
        """Declare a topic (a channel) before writing to it.

        ``type_name`` is ``pkg/msg/Type`` (``pkg/Type`` is accepted); ``qos`` the profiles its publishers
        offered (default: one profile as the graph reports an rclpy default publisher); ``type_hash`` the
        RIHS01 hash (default: from the installed type description); ``message_definition`` an explicit
        ``(encoding, text)`` instead of the ament-index lookup. Adding a topic again with the same type is a
        no-op; with another type it is an error.
        """
        if not isinstance(name, str) or not name:
            raise BagWriteError(f'topic name must be a non-empty string, got {name!r}')
        full = normalize_type_name(type_name)
        if qos is None:
            profiles = [default_offered_qos()]
        else:
            profiles = [qos] if isinstance(qos, QosProfile) else list(qos)
        if not all(isinstance(p, QosProfile) for p in profiles):
            raise BagWriteError(f'qos of topic {name} must be QosProfile objects, got {qos!r}')
        with self._lock:
            self._check_open()
            existing = self._topics.get(name)
            if existing is not None:
                if existing.type_name != full:
                    raise BagWriteError(f'topic {name} was added with type {existing.type_name}, not {full}')
                return
            schema_id = self._schemas.get(full)
            if schema_id is None:
                encoding, text = message_definition or self._definitions.definition(full)
                schema_id = self._mcap.register_schema(name=full, encoding=encoding,
                                                       data=text.encode('utf-8'))
                self._schemas[full] = schema_id
            digest = self._definitions.type_hash(full) if type_hash is None else type_hash
            qos_string = dump_channel_qos(profiles)
            channel_id = self._mcap.register_channel(
                topic=name, message_encoding='cdr', schema_id=schema_id,
                metadata={'offered_qos_profiles': qos_string, 'topic_type_hash': digest})
            self._topics[name] = _Topic(name, full, channel_id, profiles, qos_string, digest)

    def write(self, topic: str, data: bytes | bytearray | memoryview, log_time_ns: int,
              publish_time_ns: int | None = None, sequence: int = 0) -> None:
        """Append one serialized (CDR) message.

        ``log_time_ns`` is the receive time (ns since the epoch; rosbag2's ``recv_timestamp``),
        ``publish_time_ns`` the sender's time (default: the log time), ``sequence`` an optional publisher
        sequence number (uint32). The bytes go unchanged into the open chunk.
        """
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        # Validate before mcap touches its buffers: a failing struct.pack half-way would corrupt the chunk.
        if type(log_time_ns) is not int or not 0 <= log_time_ns < _U64:
            raise BagWriteError(f'log_time_ns must be an integer in [0, 2^64), got {log_time_ns!r}')
        if type(publish_time_ns) is not int or not 0 <= publish_time_ns < _U64:
            raise BagWriteError(f'publish_time_ns must be an integer in [0, 2^64), got {publish_time_ns!r}')
        if type(sequence) is not int or not 0 <= sequence < _U32:
            raise BagWriteError(f'sequence must be an integer in [0, 2^32), got {sequence!r}')
        if not isinstance(data, bytes | bytearray | memoryview):
            raise BagWriteError(f'data must be bytes (a serialized message), got {type(data).__name__}')
        with self._lock:
            if self._closed:
                raise BagWriteError(f'bag {self.bag_dir} is closed')
            t = self._topics.get(topic)
            if t is None:
                raise BagWriteError(
                    f'topic {topic!r} was not added to bag {self.bag_dir} (call add_topic first)')
            raw = data if isinstance(data, bytes) else bytes(data)
            if self._append is not None:
                self._append.add(t.channel_id, log_time_ns, raw, publish_time_ns, sequence)
            else:
                self._mcap.add_message(t.channel_id, log_time_ns, raw, publish_time_ns, sequence)
            t.count += 1
            if self._count == 0:
                self._t_min = self._t_max = log_time_ns
            elif log_time_ns < self._t_min:
                self._t_min = log_time_ns
            elif log_time_ns > self._t_max:
                self._t_max = log_time_ns
            self._count += 1
            self._chunk_bytes += _MESSAGE_RECORD_OVERHEAD + len(data)
            self._chunk_messages += 1
            if self._chunk_opened is None:
                self._chunk_opened = time.monotonic()
                if self._chunk_bytes >= self._chunk_size:
                    self._flush_chunk()
            elif self._chunk_bytes >= self._chunk_size or \
                    time.monotonic() - self._chunk_opened >= self._max_chunk_duration:
                self._flush_chunk()

    def flush(self) -> None:
        """Close the open chunk now (if it has messages) and hand it to the OS."""
        with self._lock:
            self._check_open()
            self._flush_chunk()

    def _flush_chunk(self) -> None:
        # Caller holds the lock.
        if self._chunk_messages:
            self._chunks += 1
        try:
            self._mcap.flush()
        except OSError as e:
            raise BagWriteError(f'cannot write to {self.mcap_path}: {e.strerror}') from e
        self._chunk_bytes = 0
        self._chunk_messages = 0
        self._chunk_opened = None

    def _flush_loop(self) -> None:
        with self._wake:
            while not self._closed:
                if self._chunk_opened is None:
                    self._wake.wait(self._max_chunk_duration)
                    continue
                remaining = self._chunk_opened + self._max_chunk_duration - time.monotonic()
                if remaining > 0:
                    self._wake.wait(remaining)
                    continue
                try:
                    self._flush_chunk()
                except BagWriteError:
                    # The next write() or close() raises it to the caller; keep the thread alive but quiet.
                    self._chunk_opened = None

    def _check_open(self) -> None:
        if self._closed:
            raise BagWriteError(f'bag {self.bag_dir} is closed')

    # -- closing -----------------------------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` mapping for the messages written so far."""
        with self._lock:
            return self._metadata_locked()

    def _metadata_locked(self) -> dict[str, Any]:
        start = self._t_min if self._count else 0
        duration = self._t_max - self._t_min if self._count else 0
        rel = self.mcap_path.name
        return {
            'version': ROSBAG2_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': self._count,
            'topics_with_message_count': [
                {'topic_metadata': {'name': t.name, 'type': t.type_name, 'serialization_format': 'cdr',
                                    'offered_qos_profiles': [p.as_dict() for p in t.qos],
                                    'type_description_hash': t.type_hash},
                 'message_count': t.count}
                for t in self._topics.values()],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [rel],
            'files': [{'path': rel, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': self._count}],
            'custom_data': dict(self.custom_data) if self.custom_data else None,
            'ros_distro': ROS_DISTRO,
        }

    def close(self) -> BagSummary:
        """Close the last chunk, write the summary and metadata.yaml; idempotent; returns what was written."""
        with self._lock:
            if self._summary is not None:
                return self._summary
            self._closed = True
            self._wake.notify_all()
            info = self._metadata_locked()
            errors: list[tuple[str, str]] = []     # (what failed, the OS's reason)
            try:
                self._flush_chunk()
                self._mcap.add_metadata('rosbag2', {'serialized_metadata': yaml.dump(
                    info, Dumper=_IndentDumper, sort_keys=False, default_flow_style=False, width=1 << 16)})
                self._mcap.finish()
            except (OSError, BagWriteError) as e:
                errors.append((f'the summary of {self.mcap_path.name}', _reason(e)))
            finally:
                try:
                    self._sink.close()
                except OSError as e:
                    errors.append((f'closing {self.mcap_path.name}', _reason(e)))
            tmp = self.metadata_path.with_name('.metadata.yaml.tmp')
            try:
                tmp.write_text(dump_metadata(info), encoding='utf-8')
                os.replace(tmp, self.metadata_path)
            except OSError as e:
                tmp.unlink(missing_ok=True)
                errors.append((self.metadata_path.name, _reason(e)))
            self._summary = BagSummary(
                bag_dir=self.bag_dir, mcap_path=self.mcap_path, message_count=self._count,
                start_time_ns=info['starting_time']['nanoseconds_since_epoch'],
                duration_ns=info['duration']['nanoseconds'], chunk_count=self._chunks,
                topics={t.name: TopicSummary(t.name, t.type_name, t.count, t.qos_string, t.type_hash)
                        for t in self._topics.values()})
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5.0)
        if errors:
            reasons = list(dict.fromkeys(r for _, r in errors))
            raise BagWriteError(f'cannot close bag {self.bag_dir}: {"; ".join(reasons)} (not written: '
                                f'{", ".join(w for w, _ in errors)})')
        return self._summary
