"""
``metadata.yaml``: the rosbag2 bag information (version 9, as Jazzy writes it).

The mapping is ``rosbags.rosbag2``'s ``Metadata`` (its QoS lists by ``dump_qos_v9``); this
module counts it from the files and writes it atomically. One module for the writer (at
close), repair (regenerated from the files) and the reader. Its counts describe complete
files only: a file that could not be finished is never described (see ``BagWriter.close``).
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
import os
from pathlib import Path
from typing import Any, BinaryIO, Callable

from rosbags.rosbag2.metadata import Metadata
import yaml

from .errors import BagWriteError
from .qos import offers_as_v9, parse_offers

METADATA_FILE = 'metadata.yaml'
METADATA_VERSION = 9
ROS_DISTRO = 'jazzy'
#: Name of the MCAP Metadata record that carries the same information inside each file.
ROSBAG2_METADATA_NAME = 'rosbag2'
#: Name of the Metadata record of per-trial metadata (also metadata.yaml's ``custom_data``).
TRIAL_METADATA_NAME = 'trial'

Opener = Callable[[Path], BinaryIO]


@dataclass
class TopicSummary:
    """What metadata.yaml says of one topic."""

    name: str
    type_name: str
    offered_qos_profiles: str = ''
    type_description_hash: str = ''
    serialization_format: str = 'cdr'
    message_count: int = 0


@dataclass
class FileSummary:
    """What metadata.yaml says of one .mcap file."""

    path: str
    start_time_ns: int = 0
    end_time_ns: int = 0
    message_count: int = 0


def _qos_list(text: str) -> list:
    try:
        return offers_as_v9(parse_offers(text))
    except ValueError:
        return []


def bag_metadata(files: Sequence[FileSummary], topics: Sequence[TopicSummary], *,
                 custom_data: Mapping[str, str] | None = None,
                 ros_distro: str = ROS_DISTRO) -> Metadata:
    """Return the ``rosbag2_bagfile_information`` mapping (version 9) for a bag."""
    counted = [f for f in files if f.message_count]
    start = min((f.start_time_ns for f in counted), default=0)
    end = max((f.end_time_ns for f in counted), default=0)
    return Metadata(
        version=METADATA_VERSION, storage_identifier='mcap',
        duration={'nanoseconds': int(end - start)},
        starting_time={'nanoseconds_since_epoch': int(start)},
        message_count=int(sum(f.message_count for f in files)),
        topics_with_message_count=[{
            'topic_metadata': {
                'name': t.name, 'type': t.type_name,
                'serialization_format': t.serialization_format,
                'offered_qos_profiles': _qos_list(t.offered_qos_profiles),
                'type_description_hash': t.type_description_hash},
            'message_count': int(t.message_count)} for t in topics],
        compression_format='', compression_mode='',
        relative_file_paths=[f.path for f in files],
        files=[{'path': f.path,
                'starting_time': {'nanoseconds_since_epoch': int(f.start_time_ns)},
                'duration': {'nanoseconds': int(f.end_time_ns - f.start_time_ns)},
                'message_count': int(f.message_count)} for f in files],
        custom_data={str(k): str(v) for k, v in custom_data.items()} if custom_data else None,
        ros_distro=ros_distro)


def dump_metadata_yaml(information: Mapping[str, Any], *, wrap: bool = True) -> str:
    """Serialize bag information; ``wrap`` adds the ``rosbag2_bagfile_information`` key."""
    document = {'rosbag2_bagfile_information': dict(information)} if wrap else dict(information)
    return yaml.safe_dump(document, sort_keys=False, default_flow_style=False, width=1 << 30)


def write_metadata_yaml(bag_dir: str | Path, information: Mapping[str, Any], *,
                        opener: Opener | None = None) -> Path:
    """
    Write ``metadata.yaml`` atomically (temporary file + rename); return its path.

    On failure the temporary file is removed and any earlier metadata.yaml is left as it was.
    """
    target = Path(bag_dir) / METADATA_FILE
    tmp = target.with_name(METADATA_FILE + '.tmp')
    data = dump_metadata_yaml(information).encode('utf-8')
    try:
        tmp.unlink(missing_ok=True)  # left by a crash during an earlier write
        handle = opener(tmp) if opener else open(tmp, 'xb')
        try:
            view, done = memoryview(data), 0
            while done < len(data):
                done += handle.write(view[done:]) or 0
        finally:
            handle.close()
        os.replace(tmp, target)
    except OSError as err:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise BagWriteError(f'cannot write {target}: {err.strerror or err}', path=target) from err
    return target


def read_metadata_yaml(bag_dir: str | Path) -> tuple[dict[str, Any] | None, str]:
    """Return (``rosbag2_bagfile_information``, '') or (None, why it is unreadable); absent: ''."""
    path = Path(bag_dir) / METADATA_FILE
    if not path.is_file():
        return None, ''
    try:
        info = yaml.safe_load(path.read_text(encoding='utf-8'))['rosbag2_bagfile_information']
        if not isinstance(info, dict):
            raise TypeError('rosbag2_bagfile_information is not a mapping')
        return info, ''
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError) as err:
        return None, f'{type(err).__name__}: {err}'
