"""
analyze: trial bags in, the paper's numbers and figures out.

``analyze BAGS_OR_DIRS... --out DIR`` reads every trial bag (a bag directory, an .mcap file,
or a directory of bags: ``trial_runner``'s, or any rosbag2 bag with the pose and
``gait_phase``) and writes ``trials.csv`` (one row per trial: displacement along the initial
heading, speed in BL/cyc over whole cycles, what was removed from the pose stream, servo
tracking, why a trial is left out), ``summary.csv`` (per setting: n, mean +- SD and 95 %
interval, Welch's t-test against delta_l = 0, climbing probability with its Wilson interval,
peristalsis ratio with a bootstrap interval), their Frictionless Table Schemas
(``*.schema.json``, ``datapackage.json``), PNG figures in the paper's forms and
``report.md``. Definitions: see :mod:`periwave_ros.core.analysis`; what counts as a
measurement: :mod:`periwave_ros.core.quality`. Labs that record motion capture outside ROS
give a Motive CSV export with ``--motive-csv FILE --time-offset S``.
"""

import argparse
import math
import os
from pathlib import Path
import sys
import tempfile
from typing import Any, Dict, List, Optional

from periwave_ros.core import analysis, mocap, quality


def _setting(text: str):
    """Parse ``key=value`` (value a number where it reads as one)."""
    key, sep, value = text.partition('=')
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f'{text!r}: expected key=value, like a_vert_deg=35')
    try:
        return key.strip(), float(value)
    except ValueError:
        return key.strip(), value.strip()


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(prog='analyze', description=__doc__.split('\n\n')[0])
    parser.add_argument('bags', nargs='+', help='trial bags, .mcap files or directories of bags')
    parser.add_argument('--out', required=True, help='output directory')
    parser.add_argument('--clock', choices=('stamp', 'log'), default='stamp',
                        help='time base: message header stamps (default) or the log times '
                        'the recorder gave them (when the pose source stamps on another clock)')
    parser.add_argument('--max-gap', type=float, default=analysis.DEFAULT_MAX_GAP,
                        help='a cycle boundary further than this from a pose sample is not '
                        'used, and a gap in the pose stream longer than this is a dropout [s] '
                        f'(default {analysis.DEFAULT_MAX_GAP})')
    parser.add_argument('--body-length', type=float, default=None,
                        help='override the body length of the trial records [m]')
    parser.add_argument('--pose-topic', default=None,
                        help='the PoseStamped topic of the rigid body (default: the trial '
                        "record's, else /mocap/pose, else the bag's first PoseStamped topic)")
    parser.add_argument('--setting', type=_setting, action='append', default=[],
                        metavar='KEY=VALUE',
                        help='a parameter of the setting the bag does not record (a bag from '
                        '`ros2 bag record`: a_vert_deg=35, delta_l=0.01, terrain=rugose ...); '
                        'may be given more than once; a value the bag records wins (noted)')
    parser.add_argument('--pool', action='append', default=[], metavar='PARAMETER',
                        help='pool trials that differ in PARAMETER into one row on purpose '
                        '(by default every parameter that differs between bags splits rows)')
    group = parser.add_argument_group(
        'what counts as a measurement', 'the pose stream of the counted cycles is checked '
        'against what the robot can do; see periwave_ros/core/quality.py')
    group.add_argument('--max-speed', type=float, default=None,
                       help='fastest plausible body speed [m/s] (default: the larger of '
                       f'{quality.SPEED_BOUND_BL_PER_CYCLE:g} BL/cyc at the trial frequency and '
                       f'{quality.FALL_SPEED_M_S:g} m/s, above a fall off the 12 cm step)')
    group.add_argument('--max-turn-rate', type=float, default=None,
                       help='fastest plausible turn [rad/s] (default: the larger of '
                       f'{quality.TURN_BOUND_REV_PER_CYCLE:g} turn per cycle and pi rad/s)')
    group.add_argument('--pose-jitter', type=float, default=quality.DEFAULT_JITTER_M,
                       help='position noise allowed on top of the speed bound per step [m] '
                       f'(default {quality.DEFAULT_JITTER_M:g})')
    group.add_argument('--pose-jitter-rad', type=float, default=quality.DEFAULT_JITTER_RAD,
                       help='orientation noise allowed per step [rad] '
                       f'(default {quality.DEFAULT_JITTER_RAD:g})')
    group.add_argument('--max-spike', type=float, default=quality.DEFAULT_MAX_SPIKE_S,
                       help='a jump that comes back within this is a spike and its samples '
                       'are removed; one that does not excludes the trial [s] '
                       f'(default {quality.DEFAULT_MAX_SPIKE_S:g})')
    group.add_argument('--max-removed', type=float, default=quality.DEFAULT_MAX_REMOVED,
                       help='largest fraction of pose samples removed before the trial is '
                       f'excluded (default {quality.DEFAULT_MAX_REMOVED:g})')
    group.add_argument('--max-tracking-error-rad', type=float,
                       default=quality.DEFAULT_MAX_TRACKING_ERROR_RAD,
                       help='largest RMS pitch error of a joint (joint_states vs '
                       'joint_targets) before the servos count as not following [rad] '
                       f'(default {quality.DEFAULT_MAX_TRACKING_ERROR_RAD:g})')
    group.add_argument('--max-tracking-error-m', type=float,
                       default=quality.DEFAULT_MAX_TRACKING_ERROR_M,
                       help='same for the joint length [m] '
                       f'(default {quality.DEFAULT_MAX_TRACKING_ERROR_M:g})')
    group.add_argument('--min-real-time-factor', type=float,
                       default=quality.DEFAULT_MIN_REAL_TIME_FACTOR,
                       help='a twin trial whose mean real-time factor (twin/real_time_factor) '
                       'is below this is excluded (default '
                       f'{quality.DEFAULT_MIN_REAL_TIME_FACTOR:g})')
    parser.add_argument('--motive-csv', action='append', default=[],
                        help='OptiTrack Motive CSV export of the rigid body, for bags without '
                        'a pose topic (may be given more than once)')
    parser.add_argument('--rigid-body', default=None,
                        help='rigid body name in the Motive CSV (default: the first)')
    parser.add_argument('--time-offset', type=float, default=0.0,
                        help='time [s since the epoch, the bag clock] of Motive Time = 0')
    parser.add_argument('--up-axis', choices=('y', 'z'), default='y',
                        help="the Motive take's up axis (default y, Motive's default)")
    parser.add_argument('--no-figures', action='store_true', help='CSV and report only')
    return parser


def check_arguments(args) -> str:
    """Return '' if the bounds are usable, otherwise a one-line reason naming the option."""
    checks = [
        ('--max-gap', args.max_gap, 's', False, None),
        ('--body-length', args.body_length, 'm', False, None),
        ('--max-speed', args.max_speed, 'm/s', False, None),
        ('--max-turn-rate', args.max_turn_rate, 'rad/s', False, None),
        ('--pose-jitter', args.pose_jitter, 'm', True, None),
        ('--pose-jitter-rad', args.pose_jitter_rad, 'rad', True, None),
        ('--max-spike', args.max_spike, 's', True, None),
        ('--max-removed', args.max_removed, '', True, 1.0),
        ('--max-tracking-error-rad', args.max_tracking_error_rad, 'rad', False, None),
        ('--max-tracking-error-m', args.max_tracking_error_m, 'm', False, None),
        ('--min-real-time-factor', args.min_real_time_factor, '', True, None),
    ]
    for option, value, unit, zero_ok, upper in checks:
        problem = quality.check_bound(option, value, unit, zero_ok=zero_ok, upper=upper)
        if problem:
            return problem
    if not math.isfinite(args.time_offset):
        return f'--time-offset = {args.time_offset}: must be a finite number'
    for key, value in args.setting:
        if isinstance(value, float) and not math.isfinite(value):
            return f'--setting {key}={value}: must be a finite number'
    known = list(analysis.REPORTED) + [key for key, _ in args.setting]
    for name in args.pool:
        if name not in known:
            return f'--pool {name}: not a parameter of a setting (one of {", ".join(known)})'
    return ''


def check_out_dir(out: str) -> str:
    """Return '' if ``out`` is (or can be made) a writable directory, otherwise why not."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        return f'--out {out}: exists and is not a directory'
    parent = path
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        return f'--out {out}: {parent} is a file, not a directory'
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix='.analyze-probe-'):
            pass
    except OSError as error:
        return f'--out {out}: cannot write there ({error.strerror or error})'
    if not os.access(path, os.W_OK | os.X_OK):
        return f'--out {out}: not writable'
    return ''


def main(argv: Optional[List[str]] = None) -> int:
    """Analyse the bags; exit 0 if at least one trial was analysed, 1 if none, 2 on bad input."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    problem = check_arguments(args)
    if problem:
        print(f'analyze: {problem}', file=sys.stderr)
        return 2
    try:
        tracks = [mocap.read_motive_csv(path, rigid_body=args.rigid_body,
                                        time_offset_s=args.time_offset, up_axis=args.up_axis)
                  for path in args.motive_csv]
        bags = analysis.find_bags(args.bags)
    except (mocap.MocapError, analysis.AnalysisError, OSError) as error:
        print(f'analyze: {error}', file=sys.stderr)
        return 2
    if not bags:
        print(f'analyze: no bags found in {" ".join(args.bags)}', file=sys.stderr)
        return 2
    problem = check_out_dir(args.out)
    if problem:
        print(f'analyze: {problem}', file=sys.stderr)
        return 2
    figures = not args.no_figures
    if figures and not analysis.matplotlib_available():
        print(f'analyze: {analysis.FIGURES_MISSING}', file=sys.stderr)
    limits = analysis.Limits(
        pose=quality.PoseBounds(max_speed=args.max_speed, max_turn_rate=args.max_turn_rate,
                                jitter=args.pose_jitter, jitter_rad=args.pose_jitter_rad,
                                max_spike=args.max_spike, max_removed=args.max_removed,
                                max_gap=args.max_gap),
        max_tracking_error_rad=args.max_tracking_error_rad,
        max_tracking_error_m=args.max_tracking_error_m,
        min_real_time_factor=args.min_real_time_factor)
    setting: Dict[str, Any] = dict(args.setting)
    results = []
    for index, bag in enumerate(bags, start=1):
        result = analysis.analyze_bag(bag, clock=args.clock, max_gap=args.max_gap,
                                      tracks=tracks, body_length=args.body_length,
                                      limits=limits, setting=setting,
                                      pose_topic=args.pose_topic)
        results.append(result)
        state = (f'left out: {result.excluded}' if result.excluded else
                 f'{result.speed:.4f} BL/cyc over {result.motion.cycles_counted} cycle(s)')
        if result.pose_check is not None and result.pose_check.removed and not result.excluded:
            state += f' ({result.pose_check.removed} pose sample(s) removed)'
        print(f'[{index}/{len(bags)}] {bag.name}: {state}')
    written = analysis.write_outputs(results, args.out, figures=figures, pool=args.pool)
    used = sum(1 for r in results if not r.excluded)
    print(f'{used} of {len(results)} trial(s) analysed; {len(written["summaries"])} setting(s); '
          f'wrote {args.out}/trials.csv, summary.csv (+ .schema.json, datapackage.json), '
          f'report.md and {len(written["figures"])} figure(s)')
    return 0 if used else 1


if __name__ == '__main__':
    sys.exit(main())
