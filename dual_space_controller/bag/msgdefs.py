r"""Message definitions and type hashes from the ament index, as rosbag2 stores them in MCAP schemas.

No rclpy.

**Definitions.** A schema of encoding ``ros2msg`` holds the type's ``.msg`` text followed by the text of every
type it depends on, recursively, each introduced by a delimiter line of 80 ``=`` and a ``MSG: pkg/Type``
line. This module reproduces ``rosbag2_storage_mcap``'s ``MessageDefinitionCache::get_full_text``
(rosbag2_storage_mcap/src/message_definition_cache.cpp) exactly, so that our schemas are byte-identical to
those ``ros2 bag record`` writes:

* dependencies of a text are the field types matched by
  ``(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+`` that are not primitive, with ``Type`` (no
  package) read as ``<same package>/Type``; they are visited in sorted order (a ``std::set``), depth
  first, each type once;
* each is appended as ``"\n" + "=" * 80 + "\nMSG: " + dep + "\n" + text(dep)``, ``dep`` spelt as in the
  field (``std_msgs/Header``);
* when a type has no ``.msg`` file (types defined in IDL only) the same is done with ``.idl`` files
  (``#include <pkg/msg/Type.idl>`` lines), encoding ``ros2idl``, and the root also gets a delimiter.

**Type hashes.** ``topic_type_hash`` is the type's RIHS01 hash (REP 2011). rosidl generates it at build time
into ``share/<pkg>/msg/<Type>.json`` (``type_hashes``), the same file the type support compiles in, which is
what rclpy reports in ``TopicEndpointInfo.topic_type_hash``; :func:`compute_type_hash` recomputes it from
that file's ``type_description_msg`` per REP 2011 (defaults removed, JSON with ``', '``/``': '``
separators, SHA-256).

Packages are found as ``ament_index`` does: the first prefix in ``AMENT_PREFIX_PATH`` whose
``share/ament_index/resource_index/packages/<pkg>`` marker exists owns ``<prefix>/share/<pkg>``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dual_space_controller.bag.errors import MessageDefinitionError

DELIMITER = '=' * 80

#: ``pkg/Type``, ``pkg/msg/Type`` or ``pkg/srv/Type`` (rosbag2's PACKAGE_TYPENAME_REGEX).
_PACKAGE_TYPENAME = re.compile(r'^([a-zA-Z][a-zA-Z0-9_]*)/((?:msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$')
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_IDL_FIELD_TYPE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_PRIMITIVE_TYPES = frozenset({'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
                              'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'})
_MAX_DEPTH = 50


@dataclass(frozen=True)
class TypeName:
    """A message type name split into package, interface namespace (msg/srv) and type."""

    package: str
    namespace: str
    name: str

    @property
    def full(self) -> str:
        """``pkg/msg/Type``: the spelling rosbag2 uses for schema names and metadata."""
        return f'{self.package}/{self.namespace}/{self.name}'

    @classmethod
    def parse(cls, type_name: str) -> TypeName:
        """Parse ``pkg/Type`` or ``pkg/msg/Type``; raise MessageDefinitionError for anything else."""
        m = _PACKAGE_TYPENAME.match(type_name)
        if m is None:
            raise MessageDefinitionError(
                f'message type name {type_name!r} is not of the form pkg/msg/Type or pkg/Type')
        return cls(m.group(1), (m.group(2) or 'msg/').rstrip('/'), m.group(3))


def normalize_type_name(type_name: str) -> str:
    """``sensor_msgs/JointState`` -> ``sensor_msgs/msg/JointState`` (unchanged if already full)."""
    return TypeName.parse(type_name).full


def _prefixes(env: str | None) -> list[Path]:
    raw = os.environ.get('AMENT_PREFIX_PATH', '') if env is None else env
    out = [Path(p) for p in raw.split(os.pathsep) if p]
    # A pip-installed ROS 2 (these wheels) keeps its ament index under the interpreter's prefix: search it
    # last when AMENT_PREFIX_PATH is not set, so the tools work from a plain venv too.
    if env is None and not out and (Path(sys.prefix) / 'share' / 'ament_index').is_dir():
        out.append(Path(sys.prefix))
    return out


def compute_type_hash(type_description_msg: dict[str, Any]) -> str:
    """RIHS01 hash of a full type description (REP 2011), as rosidl_generator_type_description computes it.

    ``type_description_msg`` is ``{'type_description': {...}, 'referenced_type_descriptions': [...]}`` as in
    the ``.json`` files rosidl installs. Default values are not part of the hash.
    """
    hashable = copy.deepcopy(type_description_msg)
    for field in hashable['type_description']['fields']:
        field.pop('default_value', None)
    for ref in hashable['referenced_type_descriptions']:
        for field in ref['fields']:
            field.pop('default_value', None)
    text = json.dumps(hashable, skipkeys=False, ensure_ascii=True, check_circular=True, allow_nan=False,
                      indent=None, separators=(', ', ': '), sort_keys=False)
    return 'RIHS01_' + hashlib.sha256(text.encode('utf-8')).hexdigest()


class MessageDefinitions:
    """Resolves full message definitions and type hashes through the ament index, with a cache.

    ``ament_prefix_path`` overrides the environment's ``AMENT_PREFIX_PATH`` (os.pathsep-separated).
    Thread-safe; results are cached per type for the life of the object.
    """

    def __init__(self, ament_prefix_path: str | None = None) -> None:
        self._env = ament_prefix_path
        self._lock = threading.Lock()
        self._share: dict[str, Path] = {}
        self._texts: dict[tuple[str, str], str] = {}
        self._full: dict[str, tuple[str, str]] = {}
        self._hashes: dict[str, str] = {}

    # -- package lookup ----------------------------------------------------------------------------------
    def share_dir(self, package: str) -> Path:
        """``<prefix>/share/<package>`` of the first prefix that has the package's ament index marker."""
        cached = self._share.get(package)
        if cached is not None:
            return cached
        prefixes = _prefixes(self._env)
        if not prefixes:
            raise MessageDefinitionError(
                f'cannot look up package {package!r}: AMENT_PREFIX_PATH is empty (set it to the install '
                'prefix that holds share/<pkg>/msg, e.g. the venv)')
        for prefix in prefixes:
            if (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / package).is_file():
                share = prefix / 'share' / package
                self._share[package] = share
                return share
        raise MessageDefinitionError(
            f'package {package!r} is not in the ament index of AMENT_PREFIX_PATH='
            f'{os.pathsep.join(map(str, prefixes))}')

    def _load_text(self, ident: str, ext: str) -> str | None:
        """The text of ``ident``'s .msg/.idl file, or None if the package has no such file."""
        key = (ident, ext)
        if key in self._texts:
            return self._texts[key]
        tn = TypeName.parse(ident)
        path = self.share_dir(tn.package) / tn.namespace / f'{tn.name}.{ext}'
        try:
            text = path.read_text(encoding='utf-8')
        except FileNotFoundError:
            return None
        except OSError as e:
            raise MessageDefinitionError(f'cannot read {path}: {e.strerror}') from e
        self._texts[key] = text
        return text

    @staticmethod
    def _dependencies(ext: str, text: str, package: str) -> list[str]:
        deps: set[str] = set()
        if ext == 'msg':
            for m in _MSG_FIELD_TYPE.finditer(text):
                t = m.group(1)
                if t in _PRIMITIVE_TYPES:
                    continue
                deps.add(t if '/' in t else f'{package}/{t}')
        else:
            deps.update(m.group(1) for m in _IDL_FIELD_TYPE.finditer(text))
        return sorted(deps)

    def _full_text(self, root: str, ext: str) -> str:
        seen: set[str] = set()

        def append(ident: str, depth: int) -> str:
            if depth <= 0:
                raise MessageDefinitionError(f'dependencies of {root} nest deeper than {_MAX_DEPTH} levels')
            text = self._load_text(ident, ext)
            if text is None:
                raise _NotFoundError(ident)
            out = text
            for dep in self._dependencies(ext, text, TypeName.parse(ident).package):
                if dep not in seen:
                    seen.add(dep)
                    out += f'\n{DELIMITER}\n{ext.upper()}: {dep}\n' + append(dep, depth - 1)
            return out

        body = append(root, _MAX_DEPTH)
        if ext == 'idl':
            body = f'{DELIMITER}\nIDL: {root}\n' + body
        return body

    # -- public ------------------------------------------------------------------------------------------
    def definition(self, type_name: str) -> tuple[str, str]:
        """``(schema_encoding, full_text)`` for a type: ``('ros2msg', ...)`` or ``('ros2idl', ...)``.

        Raises MessageDefinitionError naming the type (and the missing dependency) if it cannot be resolved.
        """
        full = normalize_type_name(type_name)
        with self._lock:
            hit = self._full.get(full)
            if hit is not None:
                return hit
            try:
                result = ('ros2msg', self._full_text(full, 'msg'))
            except _NotFoundError as e_msg:
                try:
                    result = ('ros2idl', self._full_text(full, 'idl'))
                except _NotFoundError:
                    raise MessageDefinitionError(
                        f'no definition for {full}: {e_msg.ident} has no .msg or .idl file in its share '
                        'directory') from None
            self._full[full] = result
            return result

    def type_hash(self, type_name: str) -> str:
        """The type's RIHS01 hash from rosidl's ``share/<pkg>/<ns>/<Type>.json`` (``''`` if absent)."""
        full = normalize_type_name(type_name)
        with self._lock:
            if full in self._hashes:
                return self._hashes[full]
            value = ''
            doc = self._type_description_file(full)
            if doc is not None:
                for entry in doc.get('type_hashes', []):
                    if entry.get('type_name') == full:
                        value = str(entry.get('hash_string', ''))
                        break
                if not value and 'type_description_msg' in doc:
                    value = compute_type_hash(doc['type_description_msg'])
            self._hashes[full] = value
            return value

    def type_description(self, type_name: str) -> dict[str, Any] | None:
        """The parsed ``.json`` type description rosidl installed for the type (None if absent)."""
        full = normalize_type_name(type_name)
        with self._lock:
            return self._type_description_file(full)

    def _type_description_file(self, full: str) -> dict[str, Any] | None:
        tn = TypeName.parse(full)
        path = self.share_dir(tn.package) / tn.namespace / f'{tn.name}.json'
        try:
            doc = json.loads(path.read_text(encoding='utf-8'))
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:
            raise MessageDefinitionError(f'cannot read type description {path}: {e}') from e
        return doc if isinstance(doc, dict) else None


class _NotFoundError(Exception):
    def __init__(self, ident: str) -> None:
        super().__init__(ident)
        self.ident = ident


_default: MessageDefinitions | None = None
_default_env: str | None = None
_default_lock = threading.Lock()


def default_definitions() -> MessageDefinitions:
    """A process-wide cache bound to the current ``AMENT_PREFIX_PATH`` (renewed if the variable changes)."""
    global _default, _default_env
    env = os.environ.get('AMENT_PREFIX_PATH', '')
    with _default_lock:
        if _default is None or env != _default_env:
            _default = MessageDefinitions(env)
            _default_env = env
        return _default


def message_definition(type_name: str) -> tuple[str, str]:
    """``(encoding, text)`` of a type's full definition (see :meth:`MessageDefinitions.definition`)."""
    return default_definitions().definition(type_name)


def type_hash(type_name: str) -> str:
    """A type's RIHS01 hash (see :meth:`MessageDefinitions.type_hash`)."""
    return default_definitions().type_hash(type_name)

