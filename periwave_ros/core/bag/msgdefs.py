"""
Full ROS 2 message definitions, as rosbag2 stores them in an MCAP ``ros2msg`` schema.

The schema text is the type's own ``.msg`` file, unchanged, followed by one section per
nested (non-primitive) type, depth first, each dependency once, dependencies of one type in
sorted order::

    <text of sensor_msgs/msg/JointState.msg>
    ================================================================================
    MSG: std_msgs/Header
    <text of std_msgs/msg/Header.msg>
    ================================================================================
    MSG: builtin_interfaces/Time
    <text of builtin_interfaces/msg/Time.msg>

This mirrors rosbag2_cpp's ``LocalMessageDefinitionSource`` (Jazzy), so our schemas are byte
for byte the ones ``ros2 bag record`` writes (and, like it, ``ros2idl`` from ``.idl`` files
for a type without a ``.msg``). The files are found in the ``share/`` directory of every
prefix on ``AMENT_PREFIX_PATH`` and of this Python environment; no ROS package is imported.
"""

import functools
import os
from pathlib import Path
import re
import sys
from typing import NamedTuple

from .errors import BagError

SECTION_RULE = '=' * 80

# Same pattern as rosbag2's MSG_FIELD_TYPE_REGEX: the type at the start of a field line.
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_IDL_INCLUDE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_PRIMITIVES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string'})
_ROS_NAME = r'[a-zA-Z][a-zA-Z0-9_]*'
_TYPE_NAME = re.compile(rf'^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$')
_MAX_DEPTH = 50


class MsgDefinitionError(BagError):
    """A message definition could not be found or understood."""


class MessageDefinition(NamedTuple):
    """A schema as stored in MCAP: ``encoding`` is ``ros2msg`` or ``ros2idl``."""

    encoding: str
    text: str


def share_directories() -> list[Path]:
    """Return the ``share/`` directories searched, in order (AMENT_PREFIX_PATH first)."""
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return list(dict.fromkeys(Path(prefix) / 'share' for prefix in prefixes + [sys.prefix]))


def _split_type(type_name: str) -> tuple[str, str, str]:
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise MsgDefinitionError(
            f'message type {type_name!r} is not of the form pkg/msg/Type or pkg/Type')
    package, namespace, name = match.groups()
    return package, namespace or 'msg', name


def _dependencies(text: str, package: str, extension: str) -> list[str]:
    if extension == '.idl':
        return sorted({m.group(1) for m in _IDL_INCLUDE.finditer(text)})
    found = {m.group(1) for m in _MSG_FIELD_TYPE.finditer(text)} - _PRIMITIVES
    return sorted(t if '/' in t else f'{package}/{t}' for t in found)


@functools.lru_cache(maxsize=None)
def _full_text(root: str, extension: str, shares: tuple[str, ...]) -> str:
    label = 'MSG: ' if extension == '.msg' else 'IDL: '
    seen: set[str] = set()

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise MsgDefinitionError(f'definition of {root} nests deeper than {_MAX_DEPTH}')
        package, namespace, name = _split_type(type_name)
        path = next((p for p in (Path(s) / package / namespace / f'{name}{extension}'
                                 for s in shares) if p.is_file()), None)
        if path is None:
            raise MsgDefinitionError(
                f'no {extension} file for {type_name} (needed by {root}) under '
                f'{", ".join(shares) or "no share directory"}; set AMENT_PREFIX_PATH')
        text = path.read_text(encoding='utf-8')
        parts = [text]
        for dep in _dependencies(text, package, extension):
            if dep not in seen:
                seen.add(dep)
                parts += [f'\n{SECTION_RULE}\n{label}{dep}\n', append(dep, depth - 1)]
        return ''.join(parts)

    text = append(root, _MAX_DEPTH)
    return f'{SECTION_RULE}\nIDL: {root}\n{text}' if extension == '.idl' else text


def _cached(type_name: str, extension: str, search_paths) -> str:
    return _full_text(type_name, extension,
                      tuple(str(p) for p in (search_paths or share_directories())))


def full_definition(type_name: str, *, search_paths=None) -> str:
    """
    Return the ``ros2msg`` schema text of ``type_name`` (e.g. 'sensor_msgs/msg/JointState').

    ``search_paths`` overrides the ``share/`` directories searched. Results are cached.
    Raises MsgDefinitionError if the type or one of its nested types has no ``.msg`` file.
    """
    return _cached(type_name, '.msg', search_paths)


def message_definition(type_name: str, *, search_paths=None) -> MessageDefinition:
    """Return the schema rosbag2 would store: ``ros2msg`` if a .msg exists, else ``ros2idl``."""
    try:
        return MessageDefinition('ros2msg', full_definition(type_name, search_paths=search_paths))
    except MsgDefinitionError as msg_error:
        try:
            return MessageDefinition('ros2idl', _cached(type_name, '.idl', search_paths))
        except MsgDefinitionError:
            raise msg_error from None
