"""Bags that are not what they should be: recovering them, saying so, and why a recorder failed.

* :func:`recover_bag` copies every readable message of a bag -- a SIGKILLed recording (no summary, no
  metadata.yaml) or a complete file with damaged chunks -- into a new complete bag, **atomically**: it writes
  into a temporary directory beside the target and renames it into place only when the new bag is closed,
  so a failure leaves nothing complete-looking behind. The new bag is *marked*: its ``custom_data`` says
  what was recovered, how many messages, from which file (:data:`RECOVERY_KEYS`).
* :func:`recovery_notes` gives the one-line notes a tool prints for a bag that is not a complete recording:
  a recovered bag's mark, a scanned (killed) file, damaged chunks found while reading. ``report`` and
  ``rerun`` put them on their console line and into their summary.
* :func:`recorder_failure` names why a recorder did not leave a complete bag (e.g. "No space left on
  device"), from the recorder's log and the bag directory, for a runner that started it as a process.

Command line: ``recover_bag SRC DST`` (also ``python -m dual_space_controller.bag.recover``).
No rclpy here.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dual_space_controller.bag.errors import BagError, BagFormatError, BagWriteError
from dual_space_controller.bag.qos import QosProfile, load_qos
from dual_space_controller.bag.reader import BagReader
from dual_space_controller.bag.writer import BagSummary, BagWriter

#: custom_data of a recovered bag: the one-line note, and its parts.
RECOVERY_KEY = 'recovery'
RECOVERY_KEYS = {
    RECOVERY_KEY: 'one line: what was recovered from where, and what was lost',
    'recovery.source': 'the bag (directory or .mcap file) recovered from, absolute path',
    'recovery.files': 'the MCAP file(s) read, comma-separated',
    'recovery.messages': 'messages copied into this bag',
    'recovery.source_messages': "messages the source's summary counts ('unknown' for a file without summary)",
    'recovery.lost': "what could not be read ('' when nothing): damaged chunks, where a scan stopped",
}
#: The key earlier versions wrote (the source path); still written, read as a recovery mark.
LEGACY_SOURCE_KEY = 'recovered_from'


def _losses(reader: BagReader) -> list[str]:
    return [str(r) for r in reader.recovery] + [str(d) for d in reader.damaged]


def recover_bag(src: str | os.PathLike[str], dst: str | os.PathLike[str], **writer_options: Any) -> BagSummary:
    """Copy every readable message of bag ``src`` into a new complete bag ``dst``; return its summary.

    Topics keep their type, stored definition, offered QoS and type hash; ``custom_data`` keeps the
    source's and gets the recovery mark (:data:`RECOVERY_KEYS`). Damaged chunks of a complete file are
    skipped (and named in ``recovery.lost``); a file without summary is read up to its last complete chunk.
    ``dst`` must not exist (or be an empty directory). The bag is written into a temporary directory
    beside ``dst`` (``.<name>.recovering-<pid>``) and renamed to ``dst`` once closed; on any failure the
    temporary directory is removed and the error raised. ``writer_options`` go to :class:`BagWriter`.
    Raises BagFormatError (unreadable source) or BagWriteError (target exists, cannot write).
    """
    source = Path(src)
    target = Path(dst)
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise BagWriteError(f'target {target} exists and is not an empty directory')
    if source.exists() and target.exists() and source.resolve() == target.resolve():
        raise BagWriteError(f'target {target} is the source')
    work = target.parent / f'.{target.name}.recovering-{os.getpid()}'
    try:
        work.mkdir(parents=True, exist_ok=False)
    except OSError as e:
        raise BagWriteError(f'cannot create {work}: {e.strerror}') from e
    try:
        with BagReader(source) as reader:
            custom = dict(reader.custom_data)
            with BagWriter(work / target.name, custom_data=custom, **writer_options) as writer:
                for name, info in reader.topics().items():
                    try:
                        qos: list[QosProfile] | None = load_qos(info.offered_qos_profiles) or None
                    except BagFormatError:
                        qos = None
                    writer.add_topic(name, info.type_name, qos=qos, type_hash=info.type_hash,
                                     message_definition=reader.schema(info.type_name))
                copied = 0
                for m in reader.messages(skip_damaged=True):
                    writer.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
                    copied += 1
                claimed = None if reader.recovery else reader.message_count
                files = ', '.join(p.name for p in reader.files)
                losses = _losses(reader)
                writer.custom_data.update({
                    'recovery.source': str(source.resolve()),
                    'recovery.files': files,
                    'recovery.messages': str(copied),
                    'recovery.source_messages': 'unknown' if claimed is None else str(claimed),
                    'recovery.lost': '; '.join(losses),
                    LEGACY_SOURCE_KEY: str(source.resolve()),
                    RECOVERY_KEY: _note(copied, claimed, files, losses),
                })
                summary = writer.close()
        if target.exists():
            target.rmdir()      # empty (checked above)
        os.rename(work / target.name, target)
        work.rmdir()
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return BagSummary(bag_dir=target, mcap_path=target / summary.mcap_path.name,
                      message_count=summary.message_count, start_time_ns=summary.start_time_ns,
                      duration_ns=summary.duration_ns, chunk_count=summary.chunk_count, topics=summary.topics)


def _note(copied: int, claimed: int | None, files: str, losses: list[str]) -> str:
    of = f' of {claimed}' if claimed is not None else ''
    what = f'recovered {copied}{of} messages from {files}'
    if not losses:
        return f'{what} (nothing was lost)'
    if claimed is None:
        return f'{what} (no summary: the messages after the last complete chunk are lost)'
    return f'{what} ({claimed - copied} lost in {len(losses)} damaged chunk(s))'


def recovery_notes(reader: BagReader) -> list[str]:
    """One line per way the bag is not a complete recording (empty for an intact, unrecovered bag).

    A recovered bag (``custom_data`` :data:`RECOVERY_KEY`, or the older ``recovered_from``): ``recovered
    bag: <note>`` first (one short line, for a console), then ``recovered bag, lost: <what>`` per loss; a file
    read by scanning: ``incomplete bag: <Recovery>``; chunks found damaged so far (:attr:`BagReader.damaged`):
    ``damaged bag: <chunk>``.
    """
    notes: list[str] = []
    custom = reader.custom_data
    if RECOVERY_KEY in custom or LEGACY_SOURCE_KEY in custom:
        notes.append(f"recovered bag: {custom.get(RECOVERY_KEY) or 'recovered from ' + custom[LEGACY_SOURCE_KEY]}")
        notes += [f'recovered bag, lost: {lost}' for lost in (custom.get('recovery.lost') or '').split('; ') if lost]
    notes += [f'incomplete bag: {r}' for r in reader.recovery]
    notes += [f'damaged bag: {d}' for d in reader.damaged]
    return notes


# ---------------------------------------------------------------------------------------------------------
# Why a recorder left no complete bag

#: What the recorder process prints on stderr when it fails (see ``recorder_node.Recorder.run``).
RECORDER_ERROR_PREFIX = 'recorder: error: '
_ERRNO_TEXT = re.compile(r'(No space left on device|Disk quota exceeded|File too large|Read-only file system|'
                         r'Input/output error|Permission denied)')


def recorder_failure(bag_dir: str | os.PathLike[str], log: str | os.PathLike[str] | None = None) -> str | None:
    """Why the recorder that wrote ``bag_dir`` left no complete bag, in one line; None if the bag is complete.

    ``log``: the recorder's captured stdout/stderr (e.g. an experiment's ``recorder.log``). The cause is,
    in this order: the recorder's own error line (``recorder: error: ...``, e.g. "cannot close bag
    bags/x: No space left on device"); an OS error text in the log; the state of the directory (missing,
    no metadata.yaml, a full filesystem). For the experiment runner::

        cause = recorder_failure(bag_dir, out_dir / 'recorder.log')
        if cause: print(f'experiment: recorder: {cause}')
    """
    path = Path(bag_dir)
    complete = (path / 'metadata.yaml').is_file()
    text = ''
    if log is not None:
        try:
            text = Path(log).read_text(errors='replace')
        except OSError:
            text = ''
    lines = [ln.strip() for ln in text.splitlines()]
    own = [ln[ln.index(RECORDER_ERROR_PREFIX) + len(RECORDER_ERROR_PREFIX):] for ln in lines
           if RECORDER_ERROR_PREFIX in ln]
    if own:
        return own[-1]
    errno_lines = [ln for ln in lines if _ERRNO_TEXT.search(ln)]
    if errno_lines:
        m = _ERRNO_TEXT.search(errno_lines[-1])
        assert m is not None
        return f'{m.group(1)} ({errno_lines[-1][-200:]})'
    if complete:
        return None
    if not path.exists():
        return f'{path} does not exist (the recorder did not start, or could not create it)'
    try:
        st = os.statvfs(path)
        if st.f_bavail * st.f_frsize < 64 * 1024:
            return f'No space left on device ({path}: {st.f_bavail * st.f_frsize} bytes free)'
    except OSError:
        pass
    return f'{path} has no metadata.yaml: the recorder did not close the bag (killed?); recover_bag recovers it'


# ---------------------------------------------------------------------------------------------------------
# Command line


def main(argv: Sequence[str] | None = None) -> int:
    """``recover_bag SRC DST``: exit status 0 (the note on stdout) or 1 (one line on stderr)."""
    ap = argparse.ArgumentParser(prog='recover_bag', description='Copy every readable message of a killed or '
                                 'damaged bag into a new complete bag that says what was recovered.')
    ap.add_argument('source', help='bag directory or .mcap file')
    ap.add_argument('target', help='new bag directory (must not exist)')
    args = ap.parse_args(argv)
    try:
        summary = recover_bag(args.source, args.target)
        with BagReader(summary.bag_dir) as r:
            note = r.custom_data.get(RECOVERY_KEY, '')
    except (BagError, OSError) as e:
        print(f'recover_bag: error: {e}', file=sys.stderr)
        return 1
    print(f'recover_bag: {summary.bag_dir}: {note}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
