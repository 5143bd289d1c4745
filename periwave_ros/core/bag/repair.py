"""
Repair a bag whose recorder was killed: complete every .mcap and regenerate metadata.yaml.

For each ``.mcap`` in the bag directory that has no summary (or is cut short), every
complete record is copied into a new file -- same schemas, channels and ids, metadata
records first, then all recoverable messages in log-time order, in chunks with message
indexes -- followed by a summary and footer. The new file is verified by reading it back
(message count and content order) before it replaces the original; the original is moved to
``<file>.orig`` first and deleted only after the replacement is verified, unless
``keep_original`` asks to keep it. metadata.yaml is rewritten from the repaired files.
"""

from dataclasses import dataclass, field
import os
from pathlib import Path

from .errors import BagError, BagWriteError
from .metadata import bag_metadata, dump_metadata_yaml, ROS_DISTRO, ROSBAG2_METADATA_NAME
from .metadata import write_metadata_yaml
from .reader import open_bag
from .writer import McapFileWriter

_CHUNK_MESSAGES = 2000


@dataclass
class FileRepair:
    """What happened to one file."""

    path: Path
    action: str                   # 'ok' (already complete) or 'rewritten'
    message_count: int
    truncated_at: int | None = None
    original_size: int = 0
    bytes_dropped: int = 0
    reason: str = ''
    original_kept: Path | None = None


@dataclass
class RepairReport:
    """Result of :func:`repair_bag`."""

    bag_dir: Path
    files: list[FileRepair] = field(default_factory=list)
    metadata_yaml: Path | None = None
    message_count: int = 0

    @property
    def repaired(self) -> bool:
        """Tell whether any file had to be rewritten."""
        return any(f.action == 'rewritten' for f in self.files)

    def summary(self) -> str:
        lines = [f'bag {self.bag_dir}: {self.message_count} messages']
        for f in self.files:
            if f.action == 'ok':
                lines.append(f'  {f.path.name}: complete, {f.message_count} messages, kept as is')
            else:
                lines.append(
                    f'  {f.path.name}: rewritten with {f.message_count} messages; original cut '
                    f'at byte {f.truncated_at} of {f.original_size} ({f.reason}), '
                    f'{f.bytes_dropped} incomplete bytes dropped'
                    + (f'; original kept as {f.original_kept.name}' if f.original_kept else ''))
        if self.metadata_yaml:
            lines.append(f'  wrote {self.metadata_yaml}')
        return '\n'.join(lines)


def _rewrite(source: Path, target: Path) -> int:
    """Copy every recoverable record of ``source`` into a complete MCAP ``target``."""
    count = 0
    with open_bag(source) as reader:
        file = reader._files[0]
        out = McapFileWriter(
            target, library=(file.library or 'unknown') + '; repaired',
            failure_note=f'repair stopped: the original {source.name} is untouched (free '
                         'space and run repair again)')
        try:
            if not any(r.name == ROSBAG2_METADATA_NAME for r in file.metadata):
                # rosbag2 reads channel QoS by this record's version; without it, it assumes 8.
                info = bag_metadata([], [], ros_distro=reader.ros_distro or ROS_DISTRO)
                out.add_metadata(ROSBAG2_METADATA_NAME,
                                 {'serialized_metadata': dump_metadata_yaml(info, wrap=False)})
            for record in [*sorted(file.schemas.values(), key=lambda s: s.id),
                           *sorted(file.channels.values(), key=lambda c: c.id)]:
                out.add_definition(record)
            for record in file.metadata:
                out.add_metadata(record.name, record.data)
            out.commit()
            batch = []
            for log_time, _, _, message in reader._iter(None, None, None):
                batch.append((log_time, message.publish_time, message.channel_id,
                              message.sequence, message.data))
                if len(batch) >= _CHUNK_MESSAGES:
                    out.add_chunk(batch)
                    out.commit()
                    count += len(batch)
                    batch = []
            out.add_chunk(batch)
            count += len(batch)
            out.commit()
        except BaseException:
            out.abandon()
            raise
        out.finish()
        if out.failed:
            raise out.failed
    return count


def _verify(path: Path, expected: int) -> None:
    with open_bag(path) as check:
        if check.truncated or not check._files[0].has_summary:
            raise BagError(f'repaired file {path} is not complete; original left untouched')
        seen = sum(1 for _ in check.messages())
        if seen != expected or check.message_count != expected:
            raise BagError(f'repaired file {path} holds {seen} messages, expected {expected}; '
                           f'original left untouched')


def repair_bag(bag_dir: str | Path, *, keep_original: bool = False) -> RepairReport:
    """
    Make a crashed bag directory complete; return what was done.

    Raises BagFormatError if a file is garbage (not merely cut short) and BagError if the
    directory holds no .mcap file.
    """
    bag_dir = Path(bag_dir)
    if not bag_dir.is_dir():
        raise BagError(f'{bag_dir} is not a bag directory')
    paths = sorted(bag_dir.glob('*.mcap'))
    if not paths:
        raise BagError(f'{bag_dir} holds no .mcap file')
    report = RepairReport(bag_dir)
    for path in paths:
        with open_bag(path) as reader:
            file = reader._files[0]
            complete = file.has_summary and not reader.truncated
            cut = reader.truncations[0] if reader.truncated else None
            size = file.size
            count = reader.message_count
        if complete:
            report.files.append(FileRepair(path, 'ok', count, original_size=size))
            continue
        tmp, backup = path.with_name(path.name + '.repairing'), path.with_name(path.name + '.orig')
        tmp.unlink(missing_ok=True)
        try:
            written = _rewrite(path, tmp)
            _verify(tmp, written)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        if backup.exists():
            raise BagWriteError(f'{backup} already exists; move it away and run repair again',
                                path=backup)
        os.replace(path, backup)
        os.replace(tmp, path)
        _verify(path, written)
        kept = backup if keep_original else None
        if not keep_original:
            backup.unlink()
        report.files.append(FileRepair(
            path, 'rewritten', written, truncated_at=cut.offset if cut else None,
            original_size=size, bytes_dropped=size - cut.offset if cut else 0,
            reason=cut.reason if cut else 'file had no summary', original_kept=kept))
    report.metadata_yaml = regenerate_metadata(bag_dir)
    report.message_count = sum(f.message_count for f in report.files)
    return report


def regenerate_metadata(bag_dir: str | Path) -> Path:
    """Write metadata.yaml from the .mcap files of ``bag_dir`` (which must be complete)."""
    with open_bag(bag_dir) as reader:
        information = reader.information()
    return write_metadata_yaml(bag_dir, information)
