"""
Read MCAP bags (a rosbag2 bag directory or one .mcap), also ones cut short by a crash.

The records are parsed by the ``mcap`` library: a file with a valid summary is opened
through it (``make_reader``: chunk indexes, statistics); one without -- the writer was
killed, the disk filled up -- is walked by one ``StreamReader`` up to the last complete
record, and the cut is reported in :attr:`BagReader.truncations`, not raised. What is not a
clean prefix of an MCAP file (bad magic, unknown opcodes, a chunk whose checksum fails,
records that contradict themselves) raises :class:`BagFormatError` naming file and offset.
On top: the directory, ``metadata.yaml`` (checked against the files), files merged in
log-time order, the time window, and CDR decoding with ``mcap_ros2`` and the stored schemas.
"""

from collections.abc import Iterable, Iterator
import heapq
import os
from pathlib import Path
import re
import struct
from typing import Any, NamedTuple

from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk, CRCValidationError, StreamReader
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC
from rosbags.rosbag2.metadata import Metadata as BagInformation
import yaml

from .errors import BagError, BagFormatError
from .metadata import bag_metadata, FileSummary, METADATA_FILE, read_metadata_yaml
from .metadata import ROS_DISTRO, TopicSummary, TRIAL_METADATA_NAME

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


class _McapFile:
    """Index of one MCAP file: schemas, channels, message sources, metadata, counts, cut."""

    def __init__(self, path: Path):
        self.path, self.size, self.profile, self.library = path, 0, '', ''
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.sources: list[_Source] = []
        self.metadata: list[MetadataRecord] = []
        self.channel_counts: dict[int, int] = {}
        self.message_count = 0
        self.start_time: int | None = None
        self.end_time: int | None = None
        self.truncation: Truncation | None = None
        self.has_summary = False
        try:
            self._handle = open(self.path, 'rb')
        except OSError as err:
            raise BagError(f'cannot open {self.path}: {err.strerror or err}') from err
        try:
            self.size = os.fstat(self._handle.fileno()).st_size
            head = self._read(0, 8)
            if head == MCAP_MAGIC:
                if not self._read_summary():
                    self._scan()
            elif not head:
                self._truncate(0, EMPTY_FILE_REASON)
            elif len(head) < 8 and MCAP_MAGIC.startswith(head):
                self._truncate(0, 'file ends inside the MCAP magic')
            else:
                raise BagFormatError(self.path, 0, 'not an MCAP file (bad magic bytes)')
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._handle.close()

    def _read(self, offset: int, size: int) -> bytes:
        self._handle.seek(offset)
        return self._handle.read(size)

    def _records(self, offset: int) -> Iterator:
        """Return the mcap library's StreamReader over the records from ``offset`` on."""
        self._handle.seek(offset)
        return StreamReader(self._handle, skip_magic=True, emit_chunks=True,
                            record_size_limit=None).records

    def record_at(self, offset: int, expect: tuple = ()):
        """Parse the one record at ``offset`` (of the types ``expect``); errors name it."""
        try:
            record = next(self._records(offset))
        except (EndOfFile, StopIteration):
            raise BagFormatError(self.path, offset, 'record is cut off') from None
        except _PARSE_ERRORS as err:
            raise BagFormatError(self.path, offset, f'malformed record: {err}') from None
        if expect and not isinstance(record, expect):
            raise BagFormatError(self.path, offset, f'expected {expect[0].__name__} here, '
                                 f'found {type(record).__name__}')
        return record

    def _read_summary(self) -> bool:
        """Use the summary if it is there and complete; False means walk the file instead."""
        if self.size < 8 + 9 + 37 or self._read(self.size - 8, 8) != MCAP_MAGIC:
            return False
        self._handle.seek(0)
        try:
            reader = make_reader(self._handle)
            summary, header = reader.get_summary(), reader.get_header()
        except _PARSE_ERRORS + (EndOfFile,):
            return False   # a footer that is no footer, or a cut summary: walk instead
        if summary is None or summary.statistics is None:
            return False
        stats = summary.statistics
        if stats.message_count and stats.chunk_count != len(summary.chunk_indexes):
            return False   # messages outside chunks or an incomplete index: walk instead
        self.profile, self.library = header.profile, header.library
        self.schemas, self.channels = dict(summary.schemas), dict(summary.channels)
        for index in summary.chunk_indexes:
            if index.chunk_start_offset + index.chunk_length > self.size:
                raise BagFormatError(self.path, index.chunk_start_offset,
                                     'chunk index points past the end of the file')
            self.sources.append(_Source(index.chunk_start_offset, index.message_start_time,
                                        index.message_end_time))
        for index in summary.metadata_indexes:
            self._take(self.record_at(index.offset, (Metadata,)), index.offset)
        self.message_count = stats.message_count
        self.channel_counts = dict(stats.channel_message_counts)
        if stats.message_count:
            self.start_time, self.end_time = stats.message_start_time, stats.message_end_time
        self.has_summary = True
        return True

    def _scan(self) -> None:
        """
        Walk the records with the mcap library's StreamReader up to the first incomplete one.

        Each record's opcode and length are looked at first: an unknown opcode is an error,
        a record that runs past the end of the file is where the file was cut.
        """
        records, pos = self._records(8), 8
        while True:
            head = self._read(pos, 9)
            if not head:
                return self._truncate(pos, 'file ends after the MCAP magic' if pos == 8
                                      else 'file ends without a footer')
            if len(head) < 9:
                return self._truncate(pos, 'file ends inside a record header')
            op, end = head[0], pos + 9 + int.from_bytes(head[1:], 'little')
            if op == 0 and self._zeros(pos):
                return self._truncate(pos, 'file ends in zero bytes (never written)')
            if op == 0 or 0x10 <= op < 0x80:
                raise BagFormatError(self.path, pos, f'unknown record opcode 0x{op:02x}')
            if end > self.size:
                return self._truncate(pos, f'record 0x{op:02x} of {end - pos - 9} bytes is '
                                      'cut off')
            if (pos == 8) != (op == Opcode.HEADER):
                raise BagFormatError(self.path, pos, 'second MCAP header' if pos > 8
                                     else 'first record is not an MCAP header')
            if op < 0x80:     # 0x80 and up: records of other writers' own, skipped
                self._handle.seek(pos)
                try:
                    record = next(records)
                except (EndOfFile, *_PARSE_ERRORS) as err:
                    raise BagFormatError(self.path, pos, f'malformed record: {err!r}') from None
                if isinstance(record, Footer):
                    tail = self._read(end, 8)
                    if tail == MCAP_MAGIC:
                        return None
                    if len(tail) < 8 and MCAP_MAGIC.startswith(tail):
                        return self._truncate(end, 'file ends inside the closing magic')
                    raise BagFormatError(self.path, end,
                                         'footer is not followed by the MCAP magic')
                self._take(record, pos)
            pos = end

    def _zeros(self, pos: int) -> bool:
        self._handle.seek(pos)
        while block := self._handle.read(1 << 16):
            if block.strip(b'\x00'):
                return False
        return True

    def _truncate(self, offset: int, reason: str) -> None:
        self.truncation = Truncation(self.path, offset, self.size, reason)

    def _take(self, record, pos: int) -> None:
        """Add one record found at ``pos`` to the index."""
        if isinstance(record, Header):
            self.profile, self.library = record.profile, record.library
        elif isinstance(record, Chunk):
            for inner in self.chunk_records(record, pos):
                if isinstance(inner, Message) and not (
                        record.message_start_time <= inner.log_time <= record.message_end_time):
                    raise BagFormatError(self.path, pos,
                                         "message log time outside its chunk's time range")
                self._take(inner, pos)
            self.sources.append(_Source(pos, record.message_start_time,
                                        record.message_end_time))
        elif isinstance(record, Message):
            if record.channel_id not in self.channels:
                raise BagFormatError(self.path, pos, f'message on channel {record.channel_id} '
                                     'before its channel record')
            self.message_count += 1
            channel_id, log_time = record.channel_id, record.log_time
            self.channel_counts[channel_id] = self.channel_counts.get(channel_id, 0) + 1
            self.start_time = log_time if self.start_time is None else \
                min(self.start_time, log_time)
            self.end_time = log_time if self.end_time is None else max(self.end_time, log_time)
        elif isinstance(record, Metadata):
            self.metadata.append(MetadataRecord(record.name, dict(record.metadata), self.path,
                                                pos))
        elif isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.schema_id and record.schema_id not in self.schemas:
                raise BagFormatError(self.path, pos, f'channel {record.topic} refers to '
                                     f'unknown schema {record.schema_id}')
            self.channels[record.id] = record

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

    def messages_of(self, source: _Source, channel_ids: set[int] | None, start: int,
                    stop: int) -> Iterator[tuple[int, int, Message]]:
        """Yield (log_time, offset, message) of one source within [start, stop)."""
        record = self.record_at(source.offset, (Chunk, Message))
        inner = (self.chunk_records(record, source.offset) if isinstance(record, Chunk)
                 else [record])
        for index, message in enumerate(inner):
            if isinstance(message, Message) and start <= message.log_time < stop and (
                    channel_ids is None or message.channel_id in channel_ids):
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


def _differences(where: str, stated: dict[str, Any], actual: dict[str, Any]) -> list[str]:
    """Where the message count, duration and starting time of ``stated`` are not ``actual``."""
    out = []
    for key, inner in (('message_count', ''), ('duration', 'nanoseconds'),
                       ('starting_time', 'nanoseconds_since_epoch')):
        value = stated.get(key)
        number = _int_or_none(value.get(inner) if inner and isinstance(value, dict) else
                              None if inner else value)
        real = actual[key][inner] if inner else actual[key]
        if number == real:
            continue
        if not inner:
            out.append(f'{where}{key} is {value!r}, the files hold {real}')
        else:
            shown = f'{number / 1e9:.9f} s' if number is not None else repr(value)
            out.append(f'{where}{key} is {shown}, the files hold {real / 1e9:.9f} s')
    return out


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
        self._files: list[_McapFile] = []
        try:
            for p in paths:
                self._files.append(_McapFile(p))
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

    def information(self) -> BagInformation:
        """Return the bag information the files hold (what repair writes to metadata.yaml)."""
        files = [FileSummary(f.path.name, f.start_time or 0, f.end_time or 0, f.message_count)
                 for f in self._files]
        topics = [TopicSummary(t.name, t.type_name, t.offered_qos_profiles,
                               t.type_description_hash, t.serialization_format, t.message_count)
                  for t in self.topics().values()]
        custom: dict[str, str] = {}
        for record in self.metadata_records():
            if record.name == TRIAL_METADATA_NAME:
                custom.update(record.data)
        return bag_metadata(files, topics, custom_data=custom,
                            ros_distro=self.ros_distro or ROS_DISTRO)

    def metadata_problems(self) -> list[str]:
        """
        Where metadata.yaml disagrees with the .mcap files (empty if it agrees or is absent).

        Checked: the storage id, that every listed file exists and every file is listed, and
        (for complete files) the message counts, durations and starting times of the bag and
        of each file, and each topic's count. The files are the truth: every reader of this
        package reports what they hold.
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
        names = {f.path.name for f in self._files}
        listed = [Path(name).name for name in self._listed]
        problems += [f'it lists {name}, which does not exist' for name in listed
                     if name not in names]
        problems += [f'{name} is not listed in relative_file_paths' for name in names
                     if name not in listed]
        if self.truncations or not all(f.has_summary for f in self._files):
            return problems  # the counts of a cut file are not final: repair rewrites both
        actual = self.information()
        problems += _differences('', info, actual)
        stated = {Path(str(e.get('path', ''))).name: e for e in info.get('files') or []
                  if isinstance(e, dict)}
        for entry in actual['files']:
            if entry['path'] in stated:
                problems += _differences(f'{entry["path"]}: ', stated[entry['path']], entry)
        topics = self.topics()
        described = {}
        for entry in info.get('topics_with_message_count') or []:
            try:
                described[str(entry['topic_metadata']['name'])] = entry.get('message_count')
            except (KeyError, TypeError, AttributeError):
                problems.append(f'a topic entry is malformed: {entry!r}')
        for name, count in described.items():
            if name not in topics:
                problems.append(f'it lists topic {name}, which is in no file')
            elif _int_or_none(count) != topics[name].message_count:
                problems.append(f'{name}: message_count is {count!r}, the files hold '
                                f'{topics[name].message_count}')
        return problems + [f'topic {name} is not listed' for name in topics
                           if name not in described]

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
