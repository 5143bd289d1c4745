"""
MCAP bags in rosbag2's layout, written and read without ROS (no rclpy import here).

Writing: :class:`BagWriter` (crash-safe, log-time ordered, metadata.yaml version 9).
Reading: :func:`open_bag` -> :class:`BagReader` (also truncated files).
Repair: :func:`repair_bag`. Offline analysis: :func:`to_arrays`, :func:`to_csv`,
:func:`parameter_timeline`. MCAP records are the ``mcap`` library's, metadata.yaml and the QoS
YAML ``rosbags.rosbag2``'s; the on-disk format is described in ``msg_docs/bag_format.md``.
"""

from .errors import BagError, BagFormatError, BagWriteError
from .export import parameter_timeline, ParameterChange, to_arrays, to_csv
from .msgdefs import full_definition, message_definition, MsgDefinitionError
from .qos import parse_offers, QosOffer, serialize_offers
from .reader import BagReader, MetadataRecord, open_bag, RawMessage, TopicInfo, Truncation
from .repair import FileRepair, regenerate_metadata, repair_bag, RepairReport
from .writer import BagWriter, format_parameter_value, new_bag_dir, parameter_snapshot
from .writer import PARAMETER_SNAPSHOT_PREFIX, parse_parameter_value, SNAPSHOT_TIME_KEY
from .writer import TRIAL_METADATA_NAME

__all__ = [
    'BagError', 'BagFormatError', 'BagReader', 'BagWriteError', 'BagWriter', 'FileRepair',
    'format_parameter_value', 'full_definition', 'message_definition', 'MetadataRecord',
    'MsgDefinitionError', 'new_bag_dir', 'open_bag', 'PARAMETER_SNAPSHOT_PREFIX',
    'parameter_snapshot', 'parameter_timeline', 'ParameterChange', 'parse_offers',
    'parse_parameter_value', 'QosOffer', 'RawMessage', 'regenerate_metadata', 'repair_bag',
    'RepairReport', 'serialize_offers', 'SNAPSHOT_TIME_KEY', 'to_arrays', 'to_csv',
    'TopicInfo', 'TRIAL_METADATA_NAME', 'Truncation',
]
