"""
``bag_tool``: inspect, repair and export bags without ROS (thin verbs over core.bag).

    bag_tool info <bag>              like ``ros2 bag info``, plus truncation and records
    bag_tool repair <bag_dir>        complete a crashed bag (summary, metadata.yaml)
    bag_tool csv <bag> <out_dir>     one CSV per topic plus parameters.csv
    bag_tool params <bag>            the parameter timeline

A bag is a bag directory or a single .mcap file. Errors print one line to stderr and exit 2.
``info`` checks metadata.yaml against the files (message counts, duration, starting time) and
tells an empty (0-byte) file from one cut short.
"""

import argparse
from datetime import datetime, timezone
import sys

from periwave_ros.core.bag import (
    BagError,
    open_bag,
    parameter_timeline,
    repair_bag,
    to_csv,
)
from periwave_ros.core.bag.writer import format_parameter_value, PARAMETER_SNAPSHOT_PREFIX


def _size(n: int) -> str:
    for unit in ('B', 'KiB', 'MiB', 'GiB'):
        if n < 1024 or unit == 'GiB':
            return f'{n:.1f} {unit}' if unit != 'B' else f'{n} B'
        n /= 1024
    return f'{n} B'


def _when(ns: int | None) -> str:
    if ns is None:
        return '-'
    stamp = datetime.fromtimestamp(ns // 1_000_000_000, tz=timezone.utc)
    return f'{stamp:%b %d %Y %H:%M:%S}.{ns % 1_000_000_000:09d} UTC ({ns / 1e9:.9f})'


def _info(args) -> int:
    with open_bag(args.bag) as bag:
        sizes = sum(p.stat().st_size for p in bag.files)
        out = [
            f'Files:             {", ".join(p.name for p in bag.files)}',
            f'Bag size:          {_size(sizes)}',
            'Storage id:        mcap',
            f'ROS Distro:        {bag.ros_distro or "-"}',
            f'Duration:          {bag.duration_ns / 1e9:.9f}s',
            f'Start:             {_when(bag.start_time_ns)}',
            f'End:               {_when(bag.end_time_ns)}',
            f'Messages:          {bag.message_count}',
        ]
        topics = list(bag.topics().values())
        for i, topic in enumerate(topics):
            label = 'Topic information: ' if i == 0 else '                   '
            out.append(f'{label}Topic: {topic.name} | Type: {topic.type_name} | '
                       f'Count: {topic.message_count} | Serialization Format: '
                       f'{topic.serialization_format}')
        if not topics:
            out.append('Topic information: (none)')
        empty = set(bag.empty_files)
        cuts = [cut for cut in bag.truncations if cut.path not in empty]
        for path in sorted(empty):
            out.append(f'Empty:             yes: {path.name} has 0 bytes (nothing was ever '
                       'written to it)')
        if cuts:
            for cut in cuts:
                out.append(f'Truncated:         yes: {cut.path.name} stops at byte {cut.offset} '
                           f'of {cut.file_size} ({cut.reason})')
            where = bag.path if bag.path.is_dir() else bag.path.parent
            out.append(f'                   run: bag_tool repair {where}')
        elif not empty:
            out.append('Truncated:         no')
        if bag.path.is_dir():
            problems = bag.metadata_problems()
            if problems:
                out.append('metadata.yaml:     present, but it DISAGREES with the files (the '
                           'figures above are what the files hold):')
                out.extend(f'                   - {problem}' for problem in problems)
                out.append(f'                   run: bag_tool repair {bag.path} (rewrites it '
                           'from the files)')
            else:
                out.append('metadata.yaml:     ' + (
                    'present' if bag.has_metadata_yaml else 'missing (not closed cleanly)'))
        records = bag.metadata_records()
        names = []
        for record in records:
            if record.name.startswith(PARAMETER_SNAPSHOT_PREFIX):
                names.append(f'{record.name} ({len(record.data)} keys)')
            elif record.name != 'rosbag2':
                names.append(record.name)
        out.append(f'Metadata records:  {", ".join(names) if names else "(none)"}')
        trial = bag.metadata().get('trial')
        if trial:
            out.append('Trial:             ' + ', '.join(f'{k}={v}' for k, v in trial.items()))
    print('\n'.join(out))
    return 0


def _repair(args) -> int:
    report = repair_bag(args.bag_dir, keep_original=args.keep_original)
    print(report.summary())
    return 0


def _csv(args) -> int:
    for path in to_csv(args.bag, args.out_dir):
        print(path)
    return 0


def _params(args) -> int:
    for change in parameter_timeline(args.bag):
        value = '<deleted>' if change.value is None else format_parameter_value(change.value)
        print(f'{change.time_ns / 1e9:.9f}  {change.source:8s}  {change.node}  '
              f'{change.name} = {value}')
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='bag_tool', description=__doc__.strip().splitlines()[0])
    verbs = parser.add_subparsers(dest='verb', required=True)
    info = verbs.add_parser('info', help='summarize a bag')
    info.add_argument('bag')
    info.set_defaults(func=_info)
    repair = verbs.add_parser('repair', help='complete a crashed bag directory')
    repair.add_argument('bag_dir')
    repair.add_argument('--keep-original', action='store_true',
                        help='keep each rewritten file as <file>.orig')
    repair.set_defaults(func=_repair)
    to_csv_verb = verbs.add_parser('csv', help='export one CSV per topic')
    to_csv_verb.add_argument('bag')
    to_csv_verb.add_argument('out_dir')
    to_csv_verb.set_defaults(func=_csv)
    params = verbs.add_parser('params', help='print the parameter timeline')
    params.add_argument('bag')
    params.set_defaults(func=_params)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BagError as err:
        print(f'bag_tool {args.verb}: {err}', file=sys.stderr)
        return 2
    except OSError as err:
        print(f'bag_tool {args.verb}: {err}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
