"""
Read MCAP bags (a rosbag2 bag directory or one .mcap), also ones cut short by a crash.

The records are parsed by the ``mcap`` library. A file with a valid footer and summary is
opened through its summary (``mcap.reader.make_reader``: chunk indexes, statistics). A file
without one -- the writer was killed, the disk filled up -- is walked record by record with
``mcap.stream_reader.StreamReader`` up to the last complete record; the cut is reported in
:attr:`BagReader.truncations` instead of raised. Anything that is not a clean prefix of an
MCAP file (bad magic, unknown opcodes, a chunk whose checksum fails, records that contradict
themselves) raises :class:`BagFormatError` with the file and byte offset: this module keeps
the record framing checks that name the offset, and what a bag adds on top (the directory,
``metadata.yaml``, files merged in log-time order, the time window).
:meth:`BagReader.decoded_messages` decodes CDR with ``mcap_ros2`` and the schemas stored in
the file, so no ROS installation is needed.
"""

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
import heapq
from pathlib import Path
import re
import struct
from typing import Any, NamedTuple

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk, CRCValidationError, StreamReader
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC
import yaml

from .errors import BagError, BagFormatError
from .metadata import METADATA_FILE, read_metadata_yaml

_OP_HEADER, _OP_FOOTER, _OP_CHUNK = 0x01, 0x02, 0x06
_REC_HEAD = struct.Struct('<BQ')
_TIME_MAX = (1 << 64) - 1
#: The truncation reason of a 0-byte file: the recorder created it and never wrote to it.
EMPTY_FILE_REASON = 'the file is empty (0 bytes): nothing was ever written to it'
#: What a malformed record makes the mcap library raise while parsing it.
_PARSE_ERRORS = (McapError, struct.error, ValueError, UnicodeDecodeError, KeyError)


class TopicInfo(NamedTuple):
    """One topic of a bag."""

    name: str
    type_name: str
    offered_qos_profiles: str
    message_count: int
    type_description_hash: str = ''
    serialization_format: str = 'cdr'


class RawMessage(NamedTuple):
    """One recorded message, still serialized."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int = 0


class MetadataRecord(NamedTuple):
    """One MCAP Metadata record, with where it is."""

    name: str
    data: dict[str, str]
    path: Path
    offset: int


class Truncation(NamedTuple):
    """Where a file stops being complete MCAP."""

    path: Path
    offset: int          # first byte not part of a complete record
    file_size: int
    reason: str


class _Source(NamedTuple):
    """A record that holds messages: a chunk, or a message outside chunks."""

    offset: int
    start_time: int
    end_time: int


@dataclass
class _McapFile:
    """Index of one MCAP file: schemas, channels, message sources, metadata, counts, cut."""

    path: Path
    size: int = 0
    profile: str = ''
    library: str = ''
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    sources: list[_Source] = field(default_factory=list)
    metadata: list[MetadataRecord] = field(default_factory=list)
    channel_counts: dict[int, int] = field(default_factory=dict)
    message_count: int = 0
    start_time: int | None = None
    end_time: int | None = None
    truncation: Truncation | None = None
    has_summary: bool = False
    _handle: Any = None

    # -- opening
    def load(self) -> None:
        try:
            self._handle = open(self.path, 'rb')
        except OSError as err:
            raise BagError(f'cannot open {self.path}: {err.strerror or err}') from err
        try:
            self._index()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None

    def _read(self, offset: int, size: int) -> bytes:
        self._handle.seek(offset)
        return self._handle.read(size)

    def _index(self) -> None:
        self._handle.seek(0, 2)
        self.size = self._handle.tell()
        head = self._read(0, 8)
        if head != MCAP_MAGIC:
            if not head:
                self._truncate(0, EMPTY_FILE_REASON)
                return
            if len(head) < 8 and MCAP_MAGIC.startswith(head):
                self._truncate(0, 'file ends inside the MCAP magic')
                return
            raise BagFormatError(self.path, 0, 'not an MCAP file (bad magic bytes)')
        if not self._read_summary():
            self._scan()

    def record_at(self, offset: int, expect: tuple = ()):
        """
        Parse the one record at ``offset`` with the mcap library; errors name the offset.

        ``expect``: the record types allowed there (any if empty).
        """
        head = self._read(offset, 9)
        if len(head) < 9:
            raise BagFormatError(self.path, offset, 'record is cut off')
        if not 0 < head[0] < 0x10:  # the mcap library would skip it and read the next one
            raise BagFormatError(self.path, offset, f'unknown record opcode 0x{head[0]:02x}')
        self._handle.seek(offset)
        try:
            record = next(StreamReader(self._handle, skip_magic=True, emit_chunks=True,
                                       record_size_limit=None).records)
        except EndOfFile:
            raise BagFormatError(self.path, offset, 'record is cut off') from None
        except _PARSE_ERRORS as err:
            raise BagFormatError(self.path, offset, f'malformed record: {err}') from None
        if expect and not isinstance(record, expect):
            raise BagFormatError(self.path, offset, f'expected {expect[0].__name__} here, '
                                 f'found {type(record).__name__}')
        return record

    def _read_summary(self) -> bool:
        """Use the summary if it is there and complete; False means walk the file instead."""
        tail = self._read(self.size - 8, 8) if self.size >= 8 + 9 + 37 else b''
        if tail != MCAP_MAGIC:
            return False
        self._handle.seek(0)
        try:
            reader = make_reader(self._handle)
            summary = reader.get_summary()
            header = reader.get_header()
        except _PARSE_ERRORS + (EndOfFile,):
            return False   # a footer that is no footer, or a cut summary: walk instead
        if summary is None or summary.statistics is None:
            return False
        stats = summary.statistics
        if stats.message_count and stats.chunk_count != len(summary.chunk_indexes):
            return False   # messages outside chunks or an incomplete index: walk instead
        self.profile, self.library = header.profile, header.library
        self.schemas = dict(summary.schemas)
        self.channels = dict(summary.channels)
        for index in summary.chunk_indexes:
            if index.chunk_start_offset + index.chunk_length > self.size:
                raise BagFormatError(self.path, index.chunk_start_offset,
                                     'chunk index points past the end of the file')
            self.sources.append(_Source(index.chunk_start_offset, index.message_start_time,
                                        index.message_end_time))
        for index in summary.metadata_indexes:
            self._add_metadata(self.record_at(index.offset, (Metadata,)), index.offset)
        self.message_count = stats.message_count
        self.channel_counts = dict(stats.channel_message_counts)
        if stats.message_count:
            self.start_time, self.end_time = stats.message_start_time, stats.message_end_time
        self.has_summary = True
        return True

    def _scan(self) -> None:
        """Walk the records from the start; stop at the first incomplete one."""
        pos, size, first = 8, self.size, True
        while pos < size:
            head = self._read(pos, 9)
            if len(head) < 9:
                self._truncate(pos, 'file ends inside a record header')
                return
            op, length = _REC_HEAD.unpack(head)
            if op == 0 and self._zeros_from(pos):
                self._truncate(pos, 'file ends in zero bytes (never written)')
                return
            if op == 0 or 0x10 <= op < 0x80:
                raise BagFormatError(self.path, pos, f'unknown record opcode 0x{op:02x}')
            end = pos + 9 + length
            if end > size:
                self._truncate(pos, f'record 0x{op:02x} of {length} bytes is cut off')
                return
            if first and op != _OP_HEADER:
                raise BagFormatError(self.path, pos, 'first record is not an MCAP header')
            if op < 0x80:     # 0x80 and up: records of other writers' own, skipped
                record = self.record_at(pos)
                if isinstance(record, Footer):
                    tail = self._read(end, 8)
                    if tail == MCAP_MAGIC:
                        return
                    if len(tail) < 8 and MCAP_MAGIC.startswith(tail):
                        self._truncate(end, 'file ends inside the closing magic')
                        return
                    raise BagFormatError(self.path, end,
                                         'footer is not followed by the MCAP magic')
                self._take(record, pos, first)
            first = False
            pos = end
        self._truncate(pos, 'file ends after the MCAP magic' if first
                       else 'file ends without a footer')

    def _take(self, record, pos: int, first: bool) -> None:
        if isinstance(record, Header):
            if not first:
                raise BagFormatError(self.path, pos, 'second MCAP header')
            self.profile, self.library = record.profile, record.library
        elif isinstance(record, Chunk):
            for inner in self.chunk_records(record, pos):
                if isinstance(inner, Message):
                    if not record.message_start_time <= inner.log_time <= \
                            record.message_end_time:
                        raise BagFormatError(self.path, pos,
                                             "message log time outside its chunk's time range")
                    self._count(inner, pos)
                else:
                    self._add_definition(inner, pos)
            self.sources.append(_Source(pos, record.message_start_time,
                                        record.message_end_time))
        elif isinstance(record, Message):
            self._count(record, pos)
            self.sources.append(_Source(pos, record.log_time, record.log_time))
        elif isinstance(record, Metadata):
            self._add_metadata(record, pos)
        else:
            self._add_definition(record, pos)

    def _zeros_from(self, pos: int) -> bool:
        self._handle.seek(pos)
        while True:
            block = self._handle.read(1 << 16)
            if not block:
                return True
            if block.strip(b'\x00'):
                return False

    def _truncate(self, offset: int, reason: str) -> None:
        self.truncation = Truncation(self.path, offset, self.size, reason)

    def _count(self, message: Message, offset: int) -> None:
        if message.channel_id not in self.channels:
            raise BagFormatError(self.path, offset, f'message on channel {message.channel_id} '
                                 'before its channel record')
        self.message_count += 1
        channel_id, log_time = message.channel_id, message.log_time
        self.channel_counts[channel_id] = self.channel_counts.get(channel_id, 0) + 1
        if self.start_time is None or log_time < self.start_time:
            self.start_time = log_time
        if self.end_time is None or log_time > self.end_time:
            self.end_time = log_time

    def chunk_records(self, chunk: Chunk, offset: int) -> list:
        """Return the records of a chunk (decompressed, CRC checked); errors name the chunk."""
        try:
            return breakup_chunk(chunk, validate_crc=True)
        except CRCValidationError:
            raise BagFormatError(self.path, offset,
                                 'chunk CRC mismatch (corrupt data)') from None
        except EndOfFile:
            raise BagFormatError(self.path, offset, 'a record overruns its chunk') from None
        except Exception as err:  # noqa: B902 - any codec or parse failure: a corrupt chunk
            raise BagFormatError(self.path, offset,
                                 f'chunk does not decompress or parse: {err}') from None

    def _add_definition(self, record, offset: int) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.schema_id and record.schema_id not in self.schemas:
                raise BagFormatError(self.path, offset, f'channel {record.topic} refers to '
                                     f'unknown schema {record.schema_id}')
            self.channels[record.id] = record

    def _add_metadata(self, record: Metadata, offset: int) -> None:
        self.metadata.append(MetadataRecord(record.name, dict(record.metadata), self.path,
                                            offset))

    # -- messages
    def messages_of(self, source: _Source, channel_ids: set[int] | None, start: int,
                    stop: int) -> Iterator[tuple[int, int, Message]]:
        """Yield (log_time, offset, message) of one source within [start, stop)."""
        record = self.record_at(source.offset, (Chunk, Message))
        inner = (self.chunk_records(record, source.offset) if isinstance(record, Chunk)
                 else [record])
        for index, message in enumerate(inner):
            if not isinstance(message, Message):
                continue
            if channel_ids is not None and message.channel_id not in channel_ids:
                continue
            if start <= message.log_time < stop:
                yield message.log_time, source.offset + index, message


_FILE_INDEX = re.compile(r'_(\d+)\.mcap$')


def _bag_files(bag_dir: Path, listed: list[str] | None) -> list[Path]:
    if listed:
        paths = [bag_dir / Path(name).name for name in listed]
        if all(p.is_file() for p in paths):
            extra = sorted(set(bag_dir.glob('*.mcap')) - set(paths))
            return paths + extra

    def key(p: Path):
        match = _FILE_INDEX.search(p.name)
        return (p.name[:match.start()] if match else p.stem, int(match.group(1)) if match else -1)
    return sorted(bag_dir.glob('*.mcap'), key=key)


def _int_or_none(value) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


class BagReader:
    """Reader of a bag directory or a single .mcap file. Use :func:`open_bag`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.bag_info: dict[str, Any] | None = None
        #: Why metadata.yaml cannot be read, if it exists but cannot ('' otherwise).
        self.metadata_yaml_error = ''
        self._listed: list[str] = []
        if self.path.is_dir():
            self.bag_info, self.metadata_yaml_error = read_metadata_yaml(self.path)
            if self.bag_info is not None:
                self._listed = [str(name) for name in
                                (self.bag_info.get('relative_file_paths') or [])]
            paths = _bag_files(self.path, self._listed or None)
            if not paths:
                raise BagError(f'{self.path} holds no .mcap file')
        elif self.path.is_file():
            paths = [self.path]
        else:
            raise BagError(f'{self.path} does not exist')
        self._files = [_McapFile(p) for p in paths]
        try:
            for file in self._files:
                file.load()
        except BaseException:
            self.close()
            raise
        self._decoders: dict[tuple[int, int], Any] = {}

    # -- what is in the bag
    @property
    def files(self) -> list[Path]:
        return [f.path for f in self._files]

    @property
    def has_metadata_yaml(self) -> bool:
        return self.bag_info is not None

    @property
    def truncations(self) -> list[Truncation]:
        """One entry per file that ends without its summary and footer."""
        return [f.truncation for f in self._files if f.truncation is not None]

    @property
    def truncated_at(self) -> int | None:
        """Byte offset where the first truncated file stops being complete, else None."""
        cuts = self.truncations
        return cuts[0].offset if cuts else None

    @property
    def truncated(self) -> bool:
        return bool(self.truncations)

    @property
    def empty_files(self) -> list[Path]:
        """Return the files of 0 bytes (also in :attr:`truncations`, as cut at byte 0)."""
        return [f.path for f in self._files if f.size == 0]

    @property
    def empty(self) -> bool:
        """Return True when every file has 0 bytes: nothing was recorded, nor even begun."""
        return bool(self._files) and all(f.size == 0 for f in self._files)

    @property
    def complete(self) -> bool:
        """Every file has its summary and metadata.yaml exists (for a directory)."""
        return all(f.has_summary for f in self._files) and (
            self.bag_info is not None or not self.path.is_dir())

    @property
    def message_count(self) -> int:
        return sum(f.message_count for f in self._files)

    def metadata_problems(self) -> list[str]:
        """
        Where metadata.yaml disagrees with the .mcap files (empty if it agrees or is absent).

        Checked: the storage id, that every listed file exists and every file is listed, and
        (for complete files) the message counts of the bag, of each file and of each topic.
        The files are the truth: every reader of this package reports what they hold.
        """
        if self.metadata_yaml_error:
            return [f'{METADATA_FILE} is not rosbag2 bag information '
                    f'({self.metadata_yaml_error})']
        info = self.bag_info
        if info is None:
            return []
        problems = []
        storage = info.get('storage_identifier')
        if storage != 'mcap':
            problems.append(f'storage_identifier is {storage!r}, but the files are MCAP')
        names = {f.path.name: f for f in self._files}
        listed = [Path(name).name for name in self._listed]
        problems += [f'it lists {name}, which does not exist' for name in listed
                     if name not in names]
        problems += [f'{name} is not listed in relative_file_paths' for name in names
                     if name not in listed]
        if self.truncations or not all(f.has_summary for f in self._files):
            return problems  # the counts of a cut file are not final: repair rewrites both
        return problems + self._count_problems(info, names)

    def _count_problems(self, info: dict[str, Any], names: dict[str, _McapFile]) -> list[str]:
        problems = self._time_problems(info, names)
        if _int_or_none(info.get('message_count')) != self.message_count:
            problems.append(f'message_count is {info.get("message_count")!r}, the files hold '
                            f'{self.message_count}')
        for entry in info.get('files') or []:
            file = names.get(Path(str(entry.get('path', ''))).name) \
                if isinstance(entry, dict) else None
            if file is not None and _int_or_none(entry.get('message_count')) != \
                    file.message_count:
                problems.append(f'{file.path.name}: message_count is '
                                f'{entry.get("message_count")!r}, the file holds '
                                f'{file.message_count}')
        topics = self.topics()
        described = {}
        for entry in info.get('topics_with_message_count') or []:
            try:
                described[str(entry['topic_metadata']['name'])] = entry.get('message_count')
            except (KeyError, TypeError):
                problems.append(f'a topic entry is malformed: {entry!r}')
        for name, count in described.items():
            if name not in topics:
                problems.append(f'it lists topic {name}, which is in no file')
            elif _int_or_none(count) != topics[name].message_count:
                problems.append(f'{name}: message_count is {count!r}, the files hold '
                                f'{topics[name].message_count}')
        problems += [f'topic {name} is not listed' for name in topics if name not in described]
        return problems

    def _time_problems(self, info: dict[str, Any], names: dict[str, _McapFile]) -> list[str]:
        """Where ``duration`` and ``starting_time`` (of the bag, of each file) disagree."""
        problems = []

        def compare(where: str, entry: dict[str, Any], start: int | None, end: int | None):
            if start is None:  # no message: rosbag2 writes 0 for both
                start = end = 0
            for key, inner, actual in (('duration', 'nanoseconds', end - start),
                                       ('starting_time', 'nanoseconds_since_epoch', start)):
                value = entry.get(key)
                stated = _int_or_none(value.get(inner)) if isinstance(value, dict) else None
                if stated != actual:
                    shown = f'{stated / 1e9:.9f} s' if stated is not None else repr(value)
                    problems.append(f'{where}{key} is {shown}, the files hold '
                                    f'{actual / 1e9:.9f} s')

        compare('', info, self.start_time_ns, self.end_time_ns)
        for entry in info.get('files') or []:
            file = names.get(Path(str(entry.get('path', ''))).name) \
                if isinstance(entry, dict) else None
            if file is not None:
                compare(f'{file.path.name}: ', entry, file.start_time, file.end_time)
        return problems

    @property
    def start_time_ns(self) -> int | None:
        times = [f.start_time for f in self._files if f.start_time is not None]
        return min(times) if times else None

    @property
    def end_time_ns(self) -> int | None:
        times = [f.end_time for f in self._files if f.end_time is not None]
        return max(times) if times else None

    @property
    def duration_ns(self) -> int:
        if self.start_time_ns is None:
            return 0
        return self.end_time_ns - self.start_time_ns

    @property
    def ros_distro(self) -> str | None:
        if self.bag_info and self.bag_info.get('ros_distro'):
            return str(self.bag_info['ros_distro'])
        for record in reversed(self.metadata_records()):
            if record.name == 'rosbag2' and 'serialized_metadata' in record.data:
                try:
                    return yaml.safe_load(record.data['serialized_metadata']).get('ros_distro')
                except (yaml.YAMLError, AttributeError):
                    return None
        return None

    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name, in first-appearance order, with message counts over all files."""
        out: dict[str, TopicInfo] = {}
        for file in self._files:
            for channel in file.channels.values():
                schema = file.schemas.get(channel.schema_id)
                count = file.channel_counts.get(channel.id, 0)
                known = out.get(channel.topic)
                if known is not None:
                    out[channel.topic] = known._replace(message_count=known.message_count + count)
                    continue
                out[channel.topic] = TopicInfo(
                    name=channel.topic, type_name=schema.name if schema else '',
                    offered_qos_profiles=channel.metadata.get('offered_qos_profiles', ''),
                    message_count=count,
                    type_description_hash=channel.metadata.get('topic_type_hash', ''),
                    serialization_format=channel.message_encoding)
        return out

    def metadata_records(self) -> list[MetadataRecord]:
        """Every Metadata record, in file order."""
        return [record for file in self._files for record in file.metadata]

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name; of records sharing a name the later one wins."""
        out: dict[str, dict[str, str]] = {}
        for record in self.metadata_records():
            out[record.name] = dict(record.data)
        return out

    # -- messages
    def _iter(self, topics: Iterable[str] | None, start_time_ns: int | None,
              end_time_ns: int | None) -> Iterator[tuple[int, int, int, Message]]:
        """Yield (log_time, file index, position, Message) in log-time order, merged."""
        start = 0 if start_time_ns is None else int(start_time_ns)
        stop = _TIME_MAX if end_time_ns is None else int(end_time_ns)
        wanted = None if topics is None else set([topics] if isinstance(topics, str) else topics)
        sources = []
        filters = []
        for index, file in enumerate(self._files):
            ids = None if wanted is None else {
                c.id for c in file.channels.values() if c.topic in wanted}
            filters.append(ids)
            if ids is not None and not ids:
                continue
            sources += [(s.start_time, index, s.offset, s) for s in file.sources
                        if s.end_time >= start and s.start_time < stop]
        sources.sort(key=lambda s: s[:3])
        heap: list = []
        next_source = 0
        while next_source < len(sources) or heap:
            # open every source that may hold a message due before the heap's first
            while next_source < len(sources) and (
                    not heap or sources[next_source][0] <= heap[0][0]):
                _, index, _, source = sources[next_source]
                next_source += 1
                for log_time, position, message in self._files[index].messages_of(
                        source, filters[index], start, stop):
                    heapq.heappush(heap, (log_time, index, position, message))
            if heap:
                yield heapq.heappop(heap)

    def _raw(self, index: int, position: int, message: Message) -> RawMessage:
        file = self._files[index]
        channel = file.channels.get(message.channel_id)
        if channel is None:
            raise BagFormatError(file.path, position,
                                 f'message on unknown channel {message.channel_id}')
        schema = file.schemas.get(channel.schema_id)
        return RawMessage(channel.topic, schema.name if schema else '', message.data,
                          message.log_time, message.publish_time, message.sequence)

    def messages(self, topics: Iterable[str] | None = None, start_time_ns: int | None = None,
                 end_time_ns: int | None = None) -> Iterator[RawMessage]:
        """Yield messages in log-time order; start inclusive, end exclusive."""
        for _, index, position, message in self._iter(topics, start_time_ns, end_time_ns):
            yield self._raw(index, position, message)

    def decoded_messages(self, topics: Iterable[str] | None = None,
                         start_time_ns: int | None = None,
                         end_time_ns: int | None = None) -> Iterator[tuple[RawMessage, Any]]:
        """Yield (RawMessage, decoded message) using the schemas stored in the bag."""
        for _, index, position, message in self._iter(topics, start_time_ns, end_time_ns):
            raw = self._raw(index, position, message)
            decoder = self._decoder(index, message.channel_id)
            try:
                decoded = decoder(raw.data)
            except Exception as err:  # noqa: B902 - any CDR failure means a corrupt message
                raise BagFormatError(self._files[index].path, position,
                                     f'message on {raw.topic} does not decode as '
                                     f'{raw.type_name}: {err}') from None
            yield raw, decoded

    def _decoder(self, index: int, channel_id: int):
        key = (index, channel_id)
        decoder = self._decoders.get(key)
        if decoder is not None:
            return decoder
        from mcap_ros2.decoder import DecoderFactory
        file = self._files[index]
        channel = file.channels[channel_id]
        schema = file.schemas.get(channel.schema_id)
        if schema is None or schema.encoding != 'ros2msg' or not schema.data:
            raise BagError(f'{file.path}: topic {channel.topic} has no ros2msg schema '
                           f'to decode with')
        try:
            decoder = DecoderFactory().decoder_for(channel.message_encoding, schema)
        except Exception as err:  # noqa: B902 - the schema text could not be parsed
            raise BagError(f'{file.path}: schema of {schema.name} is not usable: {err}') from None
        if decoder is None:
            raise BagError(f'{file.path}: cannot decode {channel.message_encoding} messages '
                           f'of topic {channel.topic}')
        self._decoders[key] = decoder
        return decoder

    # -- lifetime
    def close(self) -> None:
        for file in self._files:
            file.close()

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def __iter__(self) -> Iterator[RawMessage]:
        return self.messages()


def open_bag(path: str | Path) -> BagReader:
    """Open a bag directory (with or without metadata.yaml) or one .mcap file."""
    return BagReader(path)
