"""
Write MCAP bags in rosbag2's directory layout, crash-safe and in log-time order.

A bag is a directory: ``metadata.yaml`` (rosbag2 bag information, version 9, as Jazzy
writes it) and ``<bag_name>_0.mcap``, ``_1.mcap`` ... (one more per :meth:`BagWriter.split`):
profile ``ros2``, ``ros2msg`` schemas, ``cdr``. The records are the ``mcap`` library's
(``mcap.records`` and its ``RecordBuilder``); :class:`McapFileWriter` keeps its own chunk
index, serialized as each chunk closes and spilled to a temporary file past 64 kB, so memory
stays flat over hours (mcap's ``Writer`` keeps ~630 bytes a chunk until ``finish``, with no
public way not to). On top, see ``msg_docs/bag_format.md``:

* **Crash safety.** Messages wait in memory at most ``flush_period_s`` (50 ms). Every flush
  sorts them by log time, closes them into one chunk and hands the bytes to the OS in one
  ``write`` (no fsync: a killed process loses nothing the kernel has); the recorder calls
  :meth:`BagWriter.flush` from a timer. A schema or channel goes into the chunk that holds its
  first message, so a file cut anywhere says what its messages are. Chunks are small
  (≈ 20 a second, ~5 % of indexes) and, compressing little, not compressed.
* **Ordering.** File order is log-time order. A message older than what is on disk is
  *clamped* to the newest written log time (publish time kept), counted in ``clamped_count``.
* **Disk full.** An ``OSError`` becomes :class:`BagWriteError` naming file and offset; the
  file is cut back to its last complete flush, so all before stays readable; ``close`` then
  ends it with a footer if there is room and writes metadata.yaml only if every file has one.
"""

from collections.abc import Callable, Iterable, Mapping, Sequence
import io
import logging
from operator import itemgetter
from pathlib import Path
import re
import struct
import tempfile
import threading
import time
from typing import Any, BinaryIO
import zlib

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message
from mcap.records import MessageIndex, Metadata, MetadataIndex, Schema, Statistics
from mcap.records import SummaryOffset
from mcap.writer import __version__ as _mcap_version
from mcap.writer import MCAP0_MAGIC
import yaml

from .errors import BagWriteError
from .metadata import bag_metadata, dump_metadata_yaml, FileSummary, METADATA_FILE
from .metadata import ROSBAG2_METADATA_NAME, TopicSummary, TRIAL_METADATA_NAME
from .metadata import write_metadata_yaml
from .msgdefs import message_definition, MsgDefinitionError
from .qos import parse_offers, QosOffer, serialize_offers

_LOG = logging.getLogger(__name__)

PROFILE = 'ros2'
LIBRARY = f'periwave_ros.core.bag/0.3.0; mcap-python/{_mcap_version}'
PARAMETER_SNAPSHOT_PREFIX = 'parameters:'
SNAPSHOT_TIME_KEY = '__time_ns'
#: A flush is due at this many queued bytes even before its period.
CHUNK_BYTES = 1 << 20

Opener = Callable[[Path], BinaryIO]


# --- parameter snapshots and trial metadata -------------------------------------------------

def format_parameter_value(value: Any) -> str:
    """Return ``value`` as a one-line YAML string (the form stored in snapshot records)."""
    if isinstance(value, (bytes, bytearray)):
        value = list(value)
    elif hasattr(value, 'tolist'):
        value = value.tolist()
    elif isinstance(value, tuple):
        value = list(value)
    text = yaml.safe_dump(value, default_flow_style=True, width=1 << 30)
    if text.endswith('\n...\n'):
        text = text[:-5]
    return text.strip()


def parse_parameter_value(text: str) -> Any:
    """Inverse of :func:`format_parameter_value`."""
    return yaml.safe_load(text)


def parameter_snapshot(node_name: str, parameters: Mapping[str, Any], *,
                       time_ns: int) -> tuple[str, dict[str, str]]:
    """
    Return (record name, data) of a parameter snapshot for :meth:`BagWriter.write_metadata`.

    ``node_name`` is the node's fully qualified name ('/gait_generator'); the time is stored
    under the reserved key ``__time_ns`` (ns since the epoch, the bag's log-time clock).
    """
    data = {str(name): format_parameter_value(value) for name, value in parameters.items()}
    data[SNAPSHOT_TIME_KEY] = str(int(time_ns))
    return f'{PARAMETER_SNAPSHOT_PREFIX}{node_name}', data


# --- bag directories -------------------------------------------------------------------

def new_bag_dir(output_dir: str | Path, *, trial_id: str = '',
                time_ns: int | None = None) -> Path:
    """
    Return a not yet existing bag directory under ``output_dir``, named like rosbag2's.

    ``rosbag2_2024_05_17-14_03_59`` (local time), then ``_<trial_id>`` if given (characters
    other than letters, digits, ``-_.`` become ``_``), with ``_1``, ``_2`` ... appended if that
    exists. The one naming rule of the package: the recorder uses it for every bag.
    """
    stamp = time.strftime('%Y_%m_%d-%H_%M_%S', time.localtime(
        None if time_ns is None else time_ns / 1e9))
    safe_trial = ''.join(c if c.isalnum() or c in '-_.' else '_' for c in trial_id.strip())
    name = f'rosbag2_{stamp}' + (f'_{safe_trial}' if safe_trial else '')
    base = Path(output_dir) / name
    candidate, n = base, 0
    while candidate.exists():
        n += 1
        candidate = base.with_name(f'{name}_{n}')
    return candidate


# --- one MCAP file --------------------------------------------------------------------------

def _serialized(*records) -> bytes:
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    return builder.end()


#: DataEnd, a footer that points at no summary, and the closing magic (50 bytes).
_BARE_ENDING = _serialized(DataEnd(0), Footer(0, 0, 0)) + MCAP0_MAGIC


class McapFileWriter:
    """
    One ``ros2``-profile MCAP file, written in steps: each :meth:`commit` is one OS write.

    Records are staged in memory; what was committed is a valid (if unfinished) MCAP prefix.
    After a write failure the file is cut back to its last commit: :meth:`finish` then ends it
    with a bare footer if there is room. Not thread-safe: :class:`BagWriter` serializes calls.
    """

    #: What a write failure means for the caller, added to its message ({count}: the messages
    #: of the file that are readable).
    RECORDING_NOTE = 'recording stopped, the {count} messages written before remain readable'
    #: Serialized chunk indexes beyond this many bytes wait in a temporary file.
    SPILL_BYTES = 64 * 1024

    def __init__(self, path: str | Path, *, opener: Opener | None = None,
                 library: str = LIBRARY, failure_note: str = RECORDING_NOTE):
        self.path = Path(path)
        self._failure_note = failure_note
        try:
            self._file = opener(self.path) if opener else open(self.path, 'xb', buffering=0)
        except FileExistsError as err:
            raise BagWriteError(f'{self.path} already exists; refusing to overwrite it',
                                path=self.path) from err
        except OSError as err:
            raise BagWriteError(f'cannot create {self.path}: {err.strerror or err}',
                                path=self.path) from err
        self._staged = bytearray(MCAP0_MAGIC + _serialized(Header(PROFILE, library)))
        self._base = 0                # file offset of _staged[0]
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._unchunked: list = []    # schemas and channels for the next chunk
        self._chunk_indexes = tempfile.SpooledTemporaryFile(max_size=self.SPILL_BYTES)
        self._chunk_count = 0
        self._metadata_indexes: list[MetadataIndex] = []
        self._uncommitted: list[tuple[int, int, int, dict[int, int]]] = []
        #: What reached the OS: messages, first and last log time, and counts per channel.
        self.stats = FileSummary(self.path.name)
        self.channel_counts: dict[int, int] = {}
        self.failed: BagWriteError | None = None
        self.finished = False
        #: How :meth:`finish` ended the file: 'summary' (complete), 'footer' (a footer with no
        #: summary after a write failure: every reader accepts it, by scanning) or '' (none).
        self.ending = ''

    def add_definition(self, record: Schema | Channel) -> None:
        """Register a schema or channel: written in the next chunk and in the summary."""
        (self._schemas if isinstance(record, Schema) else self._channels)[record.id] = record
        self._unchunked.append(record)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        record = _serialized(Metadata(name, {str(k): str(v) for k, v in data.items()}))
        self._metadata_indexes.append(MetadataIndex(self._base + len(self._staged),
                                                    len(record), name))
        self._staged += record

    def add_chunk(self, messages: Sequence[tuple]) -> None:
        """Close one chunk of (log_time, publish_time, channel_id, sequence, data), sorted."""
        if not messages:
            return
        inner = RecordBuilder()
        for record in self._unchunked:
            record.write(inner)
        self._unchunked.clear()
        indexes: dict[int, list[tuple[int, int]]] = {}
        for log_time, publish_time, channel_id, sequence, data in messages:
            indexes.setdefault(channel_id, []).append((log_time, inner.count))
            Message(channel_id, log_time, data, publish_time, sequence & 0xFFFFFFFF).write(inner)
        data = inner.end()
        start, end = messages[0][0], max(m[0] for m in messages)
        offset = self._base + len(self._staged)
        out = RecordBuilder()
        Chunk('', data, end, start, zlib.crc32(data), len(data)).write(out)
        length, offsets = out.count, {}
        for channel_id, records in indexes.items():
            offsets[channel_id] = offset + out.count
            MessageIndex(channel_id, records).write(out)
        self._chunk_indexes.write(_serialized(ChunkIndex(
            length, offset, '', len(data), end, out.count - length, offsets, start, len(data))))
        self._chunk_count += 1
        self._staged += out.end()
        self._uncommitted.append((len(messages), start, end,
                                  {c: len(r) for c, r in indexes.items()}))

    def commit(self) -> int:
        """Hand everything staged so far to the OS; return the bytes written."""
        if self.failed:
            raise self.failed
        if not self._staged:
            return 0
        data = bytes(self._staged)  # immutable: a failed write's traceback may still hold a view
        try:
            view, done = memoryview(data), 0
            while done < len(data):
                done += self._file.write(view[done:]) or 0
            self._file.flush()
        except OSError as err:
            self._fail(err)
        self._base += len(data)
        self._staged.clear()
        stats = self.stats
        for count, start, end, counts in self._uncommitted:
            first = not stats.message_count
            stats.start_time_ns = start if first else min(stats.start_time_ns, start)
            stats.end_time_ns = end if first else max(stats.end_time_ns, end)
            stats.message_count += count
            for channel_id, n in counts.items():
                self.channel_counts[channel_id] = self.channel_counts.get(channel_id, 0) + n
        self._uncommitted.clear()
        return len(data)

    def _fail(self, err: OSError) -> None:
        """Cut the file back to the last commit and remember the failure."""
        note = self._failure_note.format(count=self.stats.message_count)
        error = BagWriteError(
            f'writing {self.path} failed at byte {self._base}: {err.strerror or err}'
            + (f'; {note}' if note else ''), path=self.path)
        error.__cause__ = err
        self.failed = error
        self._staged.clear()
        self._uncommitted.clear()
        try:
            self._file.seek(self._base)
            self._file.truncate(self._base)
        except (OSError, ValueError, io.UnsupportedOperation):
            pass
        raise error

    def _summary(self) -> bytes:
        """DataEnd, the summary (with its offsets), the footer and the closing magic."""
        data_end = _serialized(DataEnd(0))
        start = self._base + len(self._staged) + len(data_end)
        builder, groups = RecordBuilder(), []

        def group(opcode: int, records=(), raw: bytes = b'') -> None:
            begin = builder.count
            for record in records:
                record.write(builder)
            builder.write(raw)
            groups.append(SummaryOffset(opcode, start + begin, builder.count - begin))
        stats = self.stats
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [Statistics(
            0, len(self._channels), dict(self.channel_counts), self._chunk_count,
            stats.message_count, stats.end_time_ns, stats.start_time_ns,
            len(self._metadata_indexes), len(self._schemas))])
        self._chunk_indexes.seek(0)
        group(Opcode.CHUNK_INDEX, raw=self._chunk_indexes.read())
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offsets = start + builder.count
        for offset in groups:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 20, start, offsets),
                         zlib.crc32(summary))
        return data_end + summary + _serialized(Footer(start, offsets, crc)) + MCAP0_MAGIC

    def finish(self) -> None:
        """
        Write the summary and footer and close the file; never raises.

        After a write failure it ends the file with a bare footer if that fits; how the file
        ended is in :attr:`ending`, whether it failed in :attr:`failed`.
        """
        if self.finished:
            return
        self.finished = True
        try:
            if self.failed is None:
                try:
                    self.commit()
                    self._staged += self._summary()
                    self.commit()
                    self.ending = 'summary'
                except BagWriteError:
                    self._end_after_failure()
            else:
                self._end_after_failure()
        finally:
            self.abandon()

    def _end_after_failure(self) -> None:
        # The indexes now point past the cut: a summary cannot be trusted. A bare footer
        # still makes the file one that rosbags and the mcap library read, by scanning.
        self.failed, failure = None, self.failed
        try:
            self._staged[:] = _BARE_ENDING
            self.commit()
            self.ending = 'footer'
        except BagWriteError:
            pass
        finally:
            self.failed = failure

    def abandon(self) -> None:
        """Close the file without a summary (what a crash leaves, for tests and repair)."""
        self.finished = True
        self._chunk_indexes.close()
        try:
            self._file.close()
        except OSError:
            pass


# --- the bag --------------------------------------------------------------------------------

class _Topic:
    __slots__ = ('channel', 'type_name', 'sequence')

    def __init__(self, channel: Channel, type_name: str):
        self.channel, self.type_name, self.sequence = channel, type_name, 0


_VALID_NAME = re.compile(r'^[A-Za-z0-9_.\-]+$')


class BagWriter:
    """
    Record raw CDR messages into a rosbag2-layout MCAP bag directory.

    ``bag_dir`` is created (an existing non-empty directory is refused); its files are named
    ``<directory name>_<n>.mcap``. Thread-safe: ``write`` may be called from several callback
    threads and ``flush`` from a timer. Per-trial bags: close this writer and open a new one
    on :func:`new_bag_dir`; :meth:`split` instead continues the *same* bag in a new file.
    """

    def __init__(self, bag_dir: str | Path, *, flush_period_s: float = 0.05,
                 opener: Opener | None = None):
        self._dir = Path(bag_dir)
        self._name = self._dir.name
        if not _VALID_NAME.match(self._name):
            raise BagWriteError(f'bag name {self._name!r} is not a plain file name',
                                path=self._dir)
        if flush_period_s <= 0:
            raise BagWriteError(f'flush_period_s must be > 0, got {flush_period_s}')
        self._flush_period = float(flush_period_s)
        self._opener = opener
        self._lock = threading.RLock()
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, Schema] = {}
        self._pending: list[tuple[int, int, int, int, bytes]] = []
        self._pending_bytes = 0
        self._floor = 0             # newest log time written to a chunk
        self._next_flush = time.monotonic() + self._flush_period
        self._files: list[FileSummary] = []
        self._endings: list[str] = []
        self._done_counts: dict[int, int] = {}
        self._custom_data: dict[str, str] = {}
        self._message_count = 0
        self.clamped_count = 0
        self._closed = False
        #: After close: why the bag is not complete (BagWriteError), None if it is.
        self.close_problem: BagWriteError | None = None
        created = self._make_dir()
        try:
            self._file = self._open_file(0)
        except BagWriteError:
            if created:    # a bag that could not even start (a full disk) leaves no directory
                try:
                    self._dir.rmdir()
                except OSError:
                    pass
            raise

    @property
    def path(self) -> Path:
        """Return the bag directory."""
        return self._dir

    @property
    def message_count(self) -> int:
        """Messages accepted by :meth:`write` (on disk within one flush period)."""
        return self._message_count

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def failed(self) -> BagWriteError | None:
        """Return the write error that stopped this writer, if any."""
        return self._file.failed

    def _make_dir(self) -> bool:
        """Create the bag directory; return True if it did not exist before."""
        try:
            if self._dir.exists():
                if not self._dir.is_dir() or any(self._dir.iterdir()):
                    raise BagWriteError(
                        f'{self._dir} already exists and is not an empty directory; refusing '
                        f'to overwrite a bag', path=self._dir)
                return False
            self._dir.mkdir(parents=True)
            return True
        except OSError as err:
            raise BagWriteError(f'cannot create bag directory {self._dir}: '
                                f'{err.strerror or err}', path=self._dir) from err

    def _open_file(self, index: int) -> McapFileWriter:
        writer = McapFileWriter(self._dir / f'{self._name}_{index}.mcap', opener=self._opener)
        # An early rosbag2 record tells rosbag2's reader the metadata version (9), so it parses
        # our string QoS policies even before close() writes the final one.
        writer.add_metadata(ROSBAG2_METADATA_NAME, {
            'serialized_metadata': dump_metadata_yaml(bag_metadata([], []), wrap=False)})
        for record in [*self._schemas.values(), *(t.channel for t in self._topics.values())]:
            writer.add_definition(record)       # the same ids in every file of the bag
        try:
            writer.commit()
        except BagWriteError:
            writer.abandon()      # nothing reached the disk (a full disk): no 0-byte .mcap
            try:
                writer.path.unlink(missing_ok=True)
            except OSError:
                pass
            raise
        return writer

    def _check_open(self) -> None:
        if self._closed:
            raise BagWriteError(f'bag {self._dir} is closed', path=self._dir)
        if self._file.failed:
            raise self._file.failed

    def add_topic(self, topic: str, type_name: str, *,
                  offered_qos_profiles: str | Sequence[QosOffer] = '',
                  type_description_hash: str = '') -> int:
        """
        Register a topic; return its channel id (the same id again for a known topic).

        ``offered_qos_profiles`` is the YAML string rosbag2 stores or a list of
        :class:`~periwave_ros.core.bag.qos.QosOffer`. The schema is the full definition found
        on AMENT_PREFIX_PATH (:func:`~.msgdefs.message_definition`), else empty.
        """
        if not isinstance(offered_qos_profiles, str):
            offered_qos_profiles = serialize_offers(offered_qos_profiles)
        try:
            parse_offers(offered_qos_profiles)
        except (ValueError, TypeError, yaml.YAMLError) as err:
            raise BagWriteError(f'offered_qos_profiles of {topic} is not rosbag2 QoS YAML: '
                                f'{err}', path=self._dir) from err
        with self._lock:
            self._check_open()
            known = self._topics.get(topic)
            if known is not None:
                if known.type_name != type_name:
                    raise BagWriteError(f'topic {topic} is recorded as {known.type_name}, not '
                                        f'{type_name}', path=self._dir)
                return known.channel.id
            schema = self._schemas.get(type_name)
            if schema is None:
                try:
                    encoding, definition = message_definition(type_name)
                except MsgDefinitionError as err:
                    _LOG.warning('no message definition for %s: %s', type_name, err)
                    encoding, definition = 'ros2msg', ''
                schema = Schema(len(self._schemas) + 1, definition.encode(), encoding, type_name)
                self._schemas[type_name] = schema
                self._file.add_definition(schema)
            channel = Channel(len(self._topics) + 1, topic, 'cdr', {
                'offered_qos_profiles': offered_qos_profiles,
                'topic_type_hash': type_description_hash}, schema.id)
            self._topics[topic] = _Topic(channel, type_name)
            self._file.add_definition(channel)
            return channel.id

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """
        Queue one serialized message; it reaches the OS within ``flush_period_s``.

        A log time older than what is already written is clamped (see module docs).
        """
        self.write_many(topic, ((data, log_time_ns, publish_time_ns),))

    def write_many(self, topic: str,
                   messages: Iterable[tuple[bytes, int, int | None]]) -> None:
        """
        Queue messages of one topic, each (data, log time, publish time or None), at once.

        As :meth:`write` per message, with the lock and the checks taken once (the
        recorder's hot path: every message a subscription has waiting).
        """
        now = time.monotonic()
        with self._lock:
            self._check_open()
            info = self._topics.get(topic)
            if info is None:
                raise BagWriteError(f'topic {topic} was not added to bag {self._dir}',
                                    path=self._dir)
            append = self._pending.append
            floor, channel_id, sequence = self._floor, info.channel.id, info.sequence
            size = clamped = 0
            for data, log_ns, publish_ns in messages:
                if log_ns < floor:
                    log_ns = floor
                    clamped += 1
                append((log_ns, log_ns if publish_ns is None else publish_ns, channel_id,
                        sequence, data if type(data) is bytes else bytes(data)))
                sequence += 1
                size += len(data) + 31
            self._message_count += sequence - info.sequence
            info.sequence = sequence
            self.clamped_count += clamped
            self._pending_bytes += size
            if now >= self._next_flush or self._pending_bytes >= CHUNK_BYTES:
                self._flush_locked(now)

    def write_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """
        Write an MCAP Metadata record now (after the messages queued so far).

        Used for parameter snapshots (:func:`parameter_snapshot`) and per-trial metadata
        (name ``trial``; its keys also go to metadata.yaml's ``custom_data``).
        """
        with self._lock:
            self._check_open()
            self._flush_locked(time.monotonic())
            clean = {str(k): str(v) for k, v in data.items()}
            self._file.add_metadata(name, clean)
            if name == TRIAL_METADATA_NAME:
                self._custom_data.update(clean)
            self._file.commit()

    def flush(self) -> None:
        """Write every queued message to the OS now (call from a timer every flush period)."""
        with self._lock:
            if not self._closed:
                self._check_open()
                self._flush_locked(time.monotonic())

    def _flush_locked(self, now: float) -> None:
        self._next_flush = now + self._flush_period
        if self._pending:
            ready, self._pending, self._pending_bytes = self._pending, [], 0
            ready.sort(key=itemgetter(0))
            self._file.add_chunk(ready)
            self._floor = max(self._floor, ready[-1][0])
        self._file.commit()

    def split(self) -> Path:
        """Finish the current file and continue the bag in ``<bag_name>_<n+1>.mcap``."""
        with self._lock:
            self._check_open()
            self._finish_file()
            self._file = self._open_file(len(self._files))
            return self._file.path

    def _finish_file(self) -> None:
        file = self._file
        if file.failed is None:
            try:
                self._flush_locked(time.monotonic())
            except BagWriteError:
                pass
        if file.failed is None:
            info = self._information(self._files + [file.stats])
            try:
                file.add_metadata(ROSBAG2_METADATA_NAME,
                                  {'serialized_metadata': dump_metadata_yaml(info, wrap=False)})
            except BagWriteError:
                pass
        file.finish()
        self._endings.append(file.ending)
        self._files.append(file.stats)
        for channel_id, count in file.channel_counts.items():
            self._done_counts[channel_id] = self._done_counts.get(channel_id, 0) + count

    def _information(self, files: Sequence[FileSummary]) -> dict[str, Any]:
        current = {} if self._file.finished else self._file.channel_counts
        topics = [TopicSummary(t.channel.topic, t.type_name,
                               t.channel.metadata['offered_qos_profiles'],
                               t.channel.metadata['topic_type_hash'],
                               message_count=self._done_counts.get(t.channel.id, 0)
                               + current.get(t.channel.id, 0))
                  for t in self._topics.values()]
        return bag_metadata(files, topics, custom_data=self._custom_data)

    def close(self) -> None:
        """
        Flush, finish the file (summary, footer) and write metadata.yaml. Idempotent.

        Raises BagWriteError if finishing fails and no earlier write error was raised.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            earlier = self._file.failed
            self._finish_file()
            unfinished = [f.path for f, ending in zip(self._files, self._endings) if not ending]
            problem = None
            if unfinished:
                # metadata.yaml must not describe a file without a footer: readers that trust
                # it (rosbags, ros2 bag) would refuse the bag. Leave none; repair writes it.
                problem = BagWriteError(
                    f'{", ".join(unfinished)} in {self._dir} could not be finished (no room '
                    f'for a footer), so no metadata.yaml was written; what was flushed is '
                    f'readable: run `bag_tool repair {self._dir}` once there is space',
                    path=self._dir)
            else:
                try:
                    write_metadata_yaml(self._dir, self._information(self._files),
                                        opener=self._opener)
                except BagWriteError as err:
                    problem = BagWriteError(
                        f'{err}; the .mcap files are complete: run `bag_tool repair '
                        f'{self._dir}` to write it once there is space', path=self._dir)
            self.close_problem = problem
            later = self._file.failed
            if earlier is None:
                if later is not None:
                    raise later
                if problem is not None:
                    raise problem

    def abandon(self) -> None:
        """Stop without finishing anything (as a crash would); for tests and emergencies."""
        with self._lock:
            self._closed = True
            self._file.abandon()

    def discard(self) -> None:
        """
        Close and delete this bag, which must hold no message yet (a start that failed).

        Raises BagWriteError if a message was written: a recording is never deleted.
        """
        with self._lock:
            if self._message_count:
                raise BagWriteError(f'{self._dir} holds {self._message_count} messages; '
                                    'refusing to delete it', path=self._dir)
            self._closed = True
            self._file.abandon()
            ours = {f'{self._name}_{i}.mcap' for i in range(len(self._files) + 1)}
            ours |= {METADATA_FILE, METADATA_FILE + '.tmp'}
            try:
                for path in self._dir.iterdir():
                    if path.name in ours:
                        path.unlink()
                self._dir.rmdir()
            except OSError as err:
                raise BagWriteError(f'cannot remove {self._dir}: {err.strerror or err}',
                                    path=self._dir) from err

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
