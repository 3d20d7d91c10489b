"""Reading rosbag2 MCAP bags (ours or ``ros2 bag record``'s), including files whose writer was killed.

:class:`BagReader` accepts a bag directory (``metadata.yaml`` + MCAP files) or one ``.mcap`` file. A complete
file is read through its summary (chunk indexes, statistics) with mcap's seeking reader. A file without a
usable summary -- its writer was SIGKILLed before :meth:`BagWriter.close` -- is scanned linearly: records are
taken in file order while they are complete, a chunk only as a whole (its CRC checked), and the scan stops
cleanly at the first incomplete or corrupt record; :attr:`BagReader.recovery` says how many messages were
recovered and why the scan stopped.

A complete file whose chunk is damaged (bad CRC, undecodable compressed data) has an intact summary, so the
damage shows only when that chunk is read. :meth:`BagReader.messages` then raises
:class:`~dual_space_controller.bag.errors.BagFormatError` naming the chunk (its number, byte range and log
times); ``messages(skip_damaged=True)`` yields every message of the readable chunks instead and lists the
others in :attr:`BagReader.damaged`; :meth:`BagReader.verify` reads every chunk once to find them up front.
:func:`~dual_space_controller.bag.recover.recover_bag` rewrites a killed or damaged bag into a complete one
that says what was recovered.

No rclpy at import time: :meth:`BagReader.decoded` imports ``rclpy.serialization`` when first used.
"""

from __future__ import annotations

import heapq
import importlib
import io
import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, ChunkIndex, Message, Schema
from mcap.stream_reader import breakup_chunk, get_chunk_data_stream

from dual_space_controller.bag.errors import BagFormatError, DamagedBagError, MessageDefinitionError
from dual_space_controller.bag.msgdefs import normalize_type_name

MAGIC = b'\x89MCAP0\r\n'
_RECORD_HEADER = struct.Struct('<BQ')


class TopicInfo(NamedTuple):
    """One topic of a bag."""

    type_name: str
    message_count: int
    offered_qos_profiles: str
    type_hash: str


class BagMessage(NamedTuple):
    """One message as stored: serialized CDR bytes and its times (ns since the epoch)."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


class DecodedMessage(NamedTuple):
    """One message deserialized into its rclpy message class."""

    topic: str
    type_name: str
    message: Any
    log_time_ns: int
    publish_time_ns: int


@dataclass(frozen=True)
class Recovery:
    """Outcome of the linear scan of a file without summary."""

    path: Path
    messages: int
    chunks: int
    bytes_used: int
    file_size: int
    reason: str

    def __str__(self) -> str:
        return (f'{self.path.name}: recovered {self.messages} messages from {self.chunks} complete chunks '
                f'({self.bytes_used} of {self.file_size} bytes); scan stopped: {self.reason}')


@dataclass(frozen=True)
class DamagedChunk:
    """A chunk of a complete file (one with a summary) that cannot be read."""

    path: Path
    index: int            #: 0-based, in file order
    chunks: int           #: chunks in the file
    start: int            #: byte offset of the chunk record
    length: int           #: bytes of the chunk record
    start_time_ns: int    #: log time of its first message, as the chunk index says
    end_time_ns: int
    reason: str

    def __str__(self) -> str:
        return (f'{self.path.name}: chunk {self.index + 1} of {self.chunks} (bytes {self.start}-'
                f'{self.start + self.length}, log times {self.start_time_ns}-{self.end_time_ns} ns) is '
                f'unreadable: {self.reason}')


@dataclass
class _Channels:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)

    def type_of(self, channel: Channel) -> str:
        schema = self.schemas.get(channel.schema_id)
        return schema.name if schema is not None else ''


class _McapFile:
    """One MCAP file: through its summary if it has one, else by a linear scan."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._file = path.open('rb')
        except OSError as e:
            raise BagFormatError(f'cannot open {path}: {e.strerror}') from e
        try:
            head = self._file.read(len(MAGIC))
            if head != MAGIC:
                raise BagFormatError(f'{path} is not an MCAP file (it does not start with the MCAP magic)')
            self.size = os.fstat(self._file.fileno()).st_size
            self.meta = _Channels()
            self.counts: dict[int, int] = {}
            self.recovery: Recovery | None = None
            self._scanned: list[Message] | None = None
            self._reader: SeekingReader | None = None
            self._chunk_indexes: list[ChunkIndex] = []
            self.damaged: dict[int, DamagedChunk] = {}     # chunk start offset -> damage found so far
            self.rosbag2_metadata: str | None = None
            if not self._open_summary():
                self._scan()
        except BaseException:
            self._file.close()
            raise

    def close(self) -> None:
        self._file.close()

    # -- complete files ----------------------------------------------------------------------------------
    def _open_summary(self) -> bool:
        self._file.seek(0)
        reader = SeekingReader(self._file, validate_crcs=True)
        try:
            summary = reader.get_summary()
        except Exception:  # any failure to read a footer/summary means: scan instead
            return False
        if summary is None or summary.statistics is None:
            return False
        self._reader = reader
        self._chunk_indexes = sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
        self.meta.schemas = dict(summary.schemas)
        self.meta.channels = dict(summary.channels)
        self.counts = dict(summary.statistics.channel_message_counts)
        self.start_time = summary.statistics.message_start_time
        self.end_time = summary.statistics.message_end_time
        self.message_count = summary.statistics.message_count
        try:
            for record in reader.iter_metadata():
                if record.name == 'rosbag2':
                    self.rosbag2_metadata = record.metadata.get('serialized_metadata')
        except Exception:  # the rosbag2 metadata record is optional
            pass
        return True

    # -- files without summary ---------------------------------------------------------------------------
    def _scan(self) -> None:
        messages: list[Message] = []
        chunks = 0
        reason = 'end of file without footer'
        pos = len(MAGIC)
        with mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            size = len(buf)
            while True:
                if pos == size:
                    break
                if pos + _RECORD_HEADER.size > size:
                    reason = f'incomplete record header at byte {pos}'
                    break
                op, length = _RECORD_HEADER.unpack_from(buf, pos)
                name = _opname(op)
                end = pos + _RECORD_HEADER.size + length
                if op == 0:
                    reason = f'invalid opcode 0 at byte {pos} (zero-filled or corrupt data)'
                    break
                if end > size:
                    reason = (f'incomplete {name} record at byte {pos} '
                              f'({size - pos - _RECORD_HEADER.size} of {length} bytes present)')
                    break
                body = buf[pos + _RECORD_HEADER.size:end]
                try:
                    stream = ReadDataStream(io.BytesIO(body))
                    if op == Opcode.SCHEMA:
                        s = Schema.read(stream)
                        self.meta.schemas[s.id] = s
                    elif op == Opcode.CHANNEL:
                        c = Channel.read(stream)
                        self.meta.channels[c.id] = c
                    elif op == Opcode.MESSAGE:
                        messages.append(Message.read(stream, length))
                    elif op == Opcode.CHUNK:
                        inner: list[Message] = []
                        for record in breakup_chunk(Chunk.read(stream), validate_crc=True):
                            if isinstance(record, Schema):
                                self.meta.schemas[record.id] = record
                            elif isinstance(record, Channel):
                                self.meta.channels[record.id] = record
                            elif isinstance(record, Message):
                                inner.append(record)
                        messages.extend(inner)
                        chunks += 1
                    elif op in (Opcode.DATA_END, Opcode.FOOTER):
                        reason = f'{name} record at byte {pos} (data section complete, summary unusable)'
                        pos = end
                        break
                except Exception as e:  # a record that does not parse ends the recoverable part
                    reason = f'corrupt {name} record at byte {pos}: {type(e).__name__}: {e}'
                    break
                pos = end
        messages = [m for m in messages if m.channel_id in self.meta.channels]
        messages.sort(key=lambda m: m.log_time)
        self._scanned = messages
        self.counts = {}
        for m in messages:
            self.counts[m.channel_id] = self.counts.get(m.channel_id, 0) + 1
        self.message_count = len(messages)
        self.start_time = messages[0].log_time if messages else 0
        self.end_time = messages[-1].log_time if messages else 0
        self.recovery = Recovery(self.path, len(messages), chunks, pos, self.size, reason)

    # -- chunks of complete files ------------------------------------------------------------------------
    def _read_chunk(self, number: int, *, check_only: bool = False) -> list[Message]:
        """The messages of chunk ``number`` (file order); raises DamagedBagError (and records it) if damaged.

        ``check_only``: decompress and check the CRC only (the records are parsed only if the writer stored no
        CRC); returns [].
        """
        ci = self._chunk_indexes[number]
        known = self.damaged.get(ci.chunk_start_offset)
        if known is not None:
            raise DamagedBagError(str(known))
        try:
            self._file.seek(ci.chunk_start_offset)
            head = self._file.read(_RECORD_HEADER.size)
            if len(head) < _RECORD_HEADER.size:
                raise ValueError('the file ends inside the record header')
            op, length = _RECORD_HEADER.unpack(head)
            if op != Opcode.CHUNK:
                raise ValueError(f'no chunk record there ({_opname(op)})')
            body = self._file.read(length)
            if len(body) < length:
                raise ValueError(f'the file ends inside the chunk ({len(body)} of {length} bytes)')
            chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
            if check_only and chunk.uncompressed_crc:
                get_chunk_data_stream(chunk, validate_crc=True)
                return []
            return [r for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)]
        except Exception as e:  # mcap, zstd, struct and CRC errors alike: the chunk is damaged
            damage = DamagedChunk(self.path, number, len(self._chunk_indexes), ci.chunk_start_offset,
                                  ci.chunk_length, ci.message_start_time, ci.message_end_time,
                                  f'{type(e).__name__}: {e}')
            self.damaged[ci.chunk_start_offset] = damage
            raise DamagedBagError(str(damage)) from e

    def verify(self) -> list[DamagedChunk]:
        """Read (decompress, CRC-check) every chunk once; the damaged ones, in file order."""
        for number in range(len(self._chunk_indexes)):
            try:
                self._read_chunk(number, check_only=True)
            except DamagedBagError:
                pass
        return sorted(self.damaged.values(), key=lambda d: d.start)

    def _chunkwise(self, topics: set[str] | None, skip_damaged: bool) -> Iterator[BagMessage]:
        """Messages in log-time order, chunk by chunk (chunks loaded when their first log time is due)."""
        meta = self.meta
        wanted = None if topics is None else {cid for cid, ch in meta.channels.items() if ch.topic in topics}
        # A chunk's index lists the channels it has messages of: skip the chunks without a wanted one.
        order = sorted((i for i, ci in enumerate(self._chunk_indexes)
                        if wanted is None or not ci.message_index_offsets
                        or not wanted.isdisjoint(ci.message_index_offsets)),
                       key=lambda i: (self._chunk_indexes[i].message_start_time, i))
        heap: list[tuple[int, int, int, Message]] = []
        nxt = 0
        while nxt < len(order) or heap:
            while nxt < len(order) and (not heap or self._chunk_indexes[order[nxt]].message_start_time
                                        <= heap[0][0]):
                number = order[nxt]
                nxt += 1
                try:
                    messages = self._read_chunk(number)
                except DamagedBagError:
                    if skip_damaged:
                        continue
                    raise
                for k, m in enumerate(messages):
                    ch = meta.channels.get(m.channel_id)
                    if ch is not None and (topics is None or ch.topic in topics):
                        heapq.heappush(heap, (m.log_time, number, k, m))
            if heap:
                m = heapq.heappop(heap)[3]
                ch = meta.channels[m.channel_id]
                yield BagMessage(ch.topic, meta.type_of(ch), m.data, m.log_time, m.publish_time)

    # -- messages ----------------------------------------------------------------------------------------
    def iter_messages(self, topics: set[str] | None, skip_damaged: bool = False) -> Iterator[BagMessage]:
        meta = self.meta
        if self._scanned is not None:
            for m in self._scanned:
                ch = meta.channels[m.channel_id]
                if topics is None or ch.topic in topics:
                    yield BagMessage(ch.topic, meta.type_of(ch), m.data, m.log_time, m.publish_time)
            return
        if self._chunk_indexes:
            yield from self._chunkwise(topics, skip_damaged)
            return
        assert self._reader is not None   # a file with a summary but no chunks (unchunked messages)
        try:
            for _schema, ch, m in self._reader.iter_messages(topics=topics, log_time_order=True):
                yield BagMessage(ch.topic, meta.type_of(ch), m.data, m.log_time, m.publish_time)
        except Exception as e:  # mcap, zstd, struct and CRC errors alike: the file is damaged
            raise BagFormatError(f'{self.path}: corrupt data: {type(e).__name__}: {e}') from e


def _opname(op: int) -> str:
    try:
        return Opcode(op).name
    except ValueError:
        return f'opcode 0x{op:02x}'


class BagReader:
    """Reads a rosbag2 MCAP bag: a bag directory or one ``.mcap`` file; a context manager.

    ``complete`` is False when a file had no usable summary and was scanned (see :attr:`recovery`).
    Raises :class:`BagFormatError` (naming the path and the problem) for anything that is not a readable bag.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.metadata: dict[str, Any] | None = None
        if self.path.is_dir():
            self.bag_dir: Path | None = self.path
            paths = self._files_of_dir(self.path)
        elif self.path.is_file():
            self.bag_dir = None
            paths = [self.path]
            self._load_metadata_beside(self.path)
        else:
            raise BagFormatError(f'bag {self.path} does not exist')
        self._files: list[_McapFile] = []
        try:
            for p in paths:
                self._files.append(_McapFile(p))
        except BaseException:
            self.close()
            raise

    def _files_of_dir(self, d: Path) -> list[Path]:
        meta_path = d / 'metadata.yaml'
        if meta_path.is_file():
            self.metadata = _read_metadata(meta_path)
            rel = self.metadata.get('relative_file_paths')
            if not isinstance(rel, list) or not rel or not all(isinstance(r, str) for r in rel):
                raise BagFormatError(
                    f'{meta_path}: relative_file_paths must be a non-empty list of file names')
            paths = [d / Path(r).name for r in rel]
            missing = [str(p) for p in paths if not p.is_file()]
            if missing:
                raise BagFormatError(f'{meta_path} lists files that do not exist: {", ".join(missing)}')
            if self.metadata.get('storage_identifier', 'mcap') != 'mcap':
                raise BagFormatError(f'{meta_path}: storage {self.metadata.get("storage_identifier")!r} '
                                     'is not mcap (only MCAP bags are supported)')
            return paths
        found = sorted(d.glob('*.mcap'))
        if not found:
            raise BagFormatError(f'{d} is not a bag: it has neither metadata.yaml nor an .mcap file')
        return found

    def _load_metadata_beside(self, mcap_path: Path) -> None:
        meta_path = mcap_path.parent / 'metadata.yaml'
        if meta_path.is_file():
            try:
                meta = _read_metadata(meta_path)
            except BagFormatError:
                return
            if mcap_path.name in [Path(str(r)).name for r in meta.get('relative_file_paths') or []]:
                self.metadata = meta

    # -- context manager ---------------------------------------------------------------------------------
    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Close the files."""
        for f in getattr(self, '_files', []):
            f.close()

    # -- information -------------------------------------------------------------------------------------
    @property
    def files(self) -> list[Path]:
        """The MCAP files read."""
        return [f.path for f in self._files]

    @property
    def complete(self) -> bool:
        """True if every file had a summary (nothing had to be recovered by scanning)."""
        return all(f.recovery is None for f in self._files)

    @property
    def recovery(self) -> list[Recovery]:
        """How each scanned file was recovered (empty when :attr:`complete`)."""
        return [f.recovery for f in self._files if f.recovery is not None]

    @property
    def damaged(self) -> list[DamagedChunk]:
        """Chunks of complete files found unreadable so far (by :meth:`verify` or while reading)."""
        return [d for f in self._files for d in sorted(f.damaged.values(), key=lambda d: d.start)]

    def verify(self) -> list[DamagedChunk]:
        """Read every chunk of the complete files once (decompress, check CRCs); the damaged ones.

        Scanned files (:attr:`recovery`) need no check: their scan took only chunks that read intact.
        """
        return [d for f in self._files for d in f.verify()]

    @property
    def message_count(self) -> int:
        """Messages in the bag (recovered ones for scanned files)."""
        return sum(f.message_count for f in self._files)

    @property
    def start_time_ns(self) -> int:
        """Earliest log time, ns (0 for an empty bag)."""
        times = [f.start_time for f in self._files if f.message_count]
        return min(times) if times else 0

    @property
    def end_time_ns(self) -> int:
        """Latest log time, ns (0 for an empty bag)."""
        times = [f.end_time for f in self._files if f.message_count]
        return max(times) if times else 0

    @property
    def custom_data(self) -> dict[str, str]:
        """``custom_data`` of metadata.yaml (empty if absent)."""
        if not self.metadata:
            return {}
        cd = self.metadata.get('custom_data')
        return {str(k): str(v) for k, v in cd.items()} if isinstance(cd, dict) else {}

    def topics(self) -> dict[str, TopicInfo]:
        """Topic name -> (type, message count, offered QoS string, type hash), in channel order."""
        out: dict[str, TopicInfo] = {}
        for f in self._files:
            for cid, ch in f.meta.channels.items():
                n = f.counts.get(cid, 0)
                prev = out.get(ch.topic)
                if prev is not None:
                    out[ch.topic] = prev._replace(message_count=prev.message_count + n)
                else:
                    out[ch.topic] = TopicInfo(f.meta.type_of(ch), n,
                                              ch.metadata.get('offered_qos_profiles', ''),
                                              ch.metadata.get('topic_type_hash', ''))
        return out

    def schema(self, type_name: str) -> tuple[str, str] | None:
        """``(encoding, text)`` of the stored definition of a type, or None."""
        full = normalize_type_name(type_name)
        for f in self._files:
            for s in f.meta.schemas.values():
                if s.name == full:
                    return s.encoding, s.data.decode('utf-8', errors='replace')
        return None

    # -- messages ----------------------------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None, *, skip_damaged: bool = False) -> Iterator[BagMessage]:
        """Yield ``(topic, type_name, data, log_time_ns, publish_time_ns)`` in log-time order.

        A damaged chunk raises DamagedBagError naming it, when it is reached; with ``skip_damaged`` its
        messages are left out instead and it is listed in :attr:`damaged`.
        """
        wanted = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
        its = [f.iter_messages(wanted, skip_damaged) for f in self._files]
        if len(its) == 1:
            yield from its[0]
        else:
            yield from heapq.merge(*its, key=lambda m: m.log_time_ns)

    def decoded(self, topics: Iterable[str] | None = None, *,
                skip_damaged: bool = False) -> Iterator[DecodedMessage]:
        """Like :meth:`messages` but deserialized with rclpy into the installed message classes."""
        from rclpy.serialization import deserialize_message

        classes: dict[str, Any] = {}
        for m in self.messages(topics, skip_damaged=skip_damaged):
            cls = classes.get(m.type_name)
            if cls is None:
                cls = classes[m.type_name] = get_message_class(m.type_name)
            yield DecodedMessage(m.topic, m.type_name, deserialize_message(m.data, cls), m.log_time_ns,
                                 m.publish_time_ns)


def _read_metadata(path: Path) -> dict[str, Any]:
    try:
        doc = yaml.safe_load(path.read_text(encoding='utf-8'))
    except OSError as e:
        raise BagFormatError(f'cannot read {path}: {e.strerror}') from e
    except yaml.YAMLError as e:
        raise BagFormatError(f'{path} is not valid YAML: {e}') from e
    if not isinstance(doc, dict) or not isinstance(doc.get('rosbag2_bagfile_information'), dict):
        raise BagFormatError(f'{path} has no rosbag2_bagfile_information mapping')
    info: dict[str, Any] = doc['rosbag2_bagfile_information']
    return info


def get_message_class(type_name: str) -> Any:
    """The installed Python message class of ``pkg/msg/Type`` (rosidl_runtime_py's get_message if present)."""
    full = normalize_type_name(type_name)
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        pkg, ns, name = full.split('/')
        try:
            module = importlib.import_module(f'{pkg}.{ns}')
        except ImportError as e:
            raise MessageDefinitionError(f'message type {full} is not importable: {e}') from e
        cls = getattr(module, name, None)
        if cls is None:
            raise MessageDefinitionError(
                f'message type {full} is not importable: {pkg}.{ns} has no {name}') from None
        return cls
    try:
        return get_message(full)
    except (AttributeError, ModuleNotFoundError, ValueError) as e:
        raise MessageDefinitionError(f'message type {full} is not importable: {e}') from e
