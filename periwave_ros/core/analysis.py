"""
Trial bags in, the paper's numbers out: per-trial speed, per-setting statistics, CSV, figures.

Definitions (also written into every report):

* **whole cycles**: cycle k runs from the instant the wave phase theta (``gait_phase``:
  ``cycle_index`` x 2 pi + ``wave_phase``) passes 2 pi k to the instant it passes 2 pi (k + 1);
  cycle 0 starts when the gait starts (theta = 0, extrapolated back from the first moving
  sample at the published phase rate). Only cycles k < the trial's ``cycles`` whose both ends
  lie in the data and in the pose stream are counted; the ramp-out after the last cycle, the
  time before the start and a cycle cut short are not.
* **net displacement along the initial heading** [m]: (p(end) - p(start)) . h, with p the
  rigid body's position at the first and last counted cycle boundary and h the horizontal
  direction of the body's x axis at the first one (the direction of travel at the start), so
  sideways drift and a turn do not count as progress.
* **speed** [BL/cyc]: that displacement / body length / counted cycles.
* **peristalsis ratio** (paper: "speed improvement by peristalsis normalized by the
  peristalsis wave amplitude", unit of delta_l not given): here
  ``(D_p - D_np) x body_length / delta_l``, with D_p, D_np the mean speeds [BL/cyc] with and
  without peristalsis at the same A_vert (and phi, k, frequency) and delta_l in metres: the
  extra distance per cycle in units of the peristaltic amplitude, dimensionless (per cycle).
  ``peristalsis_ratio_per_cm`` is (D_p - D_np) / delta_l[cm] in BL/cyc per cm, for comparison.
* **climbing probability**: successes / trials with an outcome, per setting.
* **traversal**: displacement per counted cycle [m/cyc], and in BL/cyc.

Nothing here imports rclpy; figures use matplotlib's Agg backend.
"""

import csv
from dataclasses import dataclass, field, replace
import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from periwave_ros.core import mocap, quality, stats
from periwave_ros.core.bag import BagError, open_bag, parameter_timeline, to_arrays
from periwave_ros.core.bag import TRIAL_METADATA_NAME
from periwave_ros.core.mocap import heading, MocapError, PoseTrack

TWO_PI = 2.0 * math.pi
GAIT_NODE = '/gait_generator'
#: Gait parameters reported for every point (as read from the bag).
REPORTED = ('a_vert_deg', 'delta_l', 'phi', 'k', 'frequency', 'l_ext', 'cycles', 'ramp_time')
DEFAULT_BODY_LENGTH = 0.75
DEFAULT_MAX_GAP = 0.25  # s: a cycle boundary further than this from a pose sample is not used

RATIO_DEFINITION = (
    'peristalsis_ratio = (D_p - D_np) * body_length / delta_l: D_p and D_np are the mean '
    'speeds [BL/cyc] with and without peristalsis at the same A_vert (and phi, k, frequency), '
    'delta_l the peristaltic amplitude [m]; dimensionless (extra distance per cycle in units '
    'of delta_l). peristalsis_ratio_per_cm = (D_p - D_np) / delta_l[cm], in BL/cyc per cm.')


class AnalysisError(ValueError):
    """A trial that cannot be analysed; the message is the reason it is left out."""


# -- cycles and motion (pure, on arrays) ---------------------------------------------------

def cycle_boundaries(t: np.ndarray, cycle_index: np.ndarray, wave_phase: np.ndarray,
                     envelope: np.ndarray, phase_rate: np.ndarray) -> List[float]:
    """
    Return the times at which the wave passes 2 pi k, k = 0, 1, ... (see module docs).

    The arrays are the ``gait_phase`` samples of one trial. The run analysed is the last one
    that starts in the data (cycle index 0 with the envelope rising from 0).
    """
    t = np.asarray(t, dtype=float)
    cycle_index = np.asarray(cycle_index, dtype=float)
    theta = cycle_index * TWO_PI + np.asarray(wave_phase, dtype=float)
    moving = (cycle_index == 0) & (np.asarray(envelope, dtype=float) > 0.0)
    starts = [i for i in np.flatnonzero(moving) if i == 0 or not moving[i - 1]
              and (cycle_index[i - 1] != 0 or envelope[i - 1] == 0.0)]
    if not starts:
        raise AnalysisError('the gait never started in this bag (gait_phase has no sample '
                            'with cycle_index 0 and envelope > 0)')
    first = int(starts[-1])
    rate = float(phase_rate[first]) if phase_rate[first] > 0 else None
    if rate is None:
        raise AnalysisError('gait_phase has no phase rate at the start')
    boundaries = [float(t[first] - theta[first] / rate)]
    k = 1
    for i in range(first + 1, len(t)):
        if theta[i] < theta[i - 1] - 1e-9:
            break  # a new start: this run ends here
        while theta[i] >= TWO_PI * k:
            span = theta[i] - theta[i - 1]
            share = (TWO_PI * k - theta[i - 1]) / span if span > 0 else 1.0
            boundaries.append(float(t[i - 1] + share * (t[i] - t[i - 1])))
            k += 1
    return boundaries


@dataclass
class Motion:
    """What the pose stream says about one trial's counted cycles."""

    cycles_counted: int
    first_cycle: int
    displacement: float             # m, along the initial heading
    per_cycle: List[float]          # m per counted cycle, along the initial heading
    heading: Tuple[float, float]    # unit vector (x, y)
    start_time: float
    end_time: float
    curve_t: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    curve_d: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)


def trial_motion(boundaries: Sequence[float], cycles: int, track: PoseTrack, *,
                 max_gap: float = DEFAULT_MAX_GAP) -> Motion:
    """
    Measure the net displacement over the whole commanded cycles covered by the pose track.

    ``boundaries``: from :func:`cycle_boundaries`; ``cycles``: the trial's commanded cycles
    (boundaries past it belong to the ramp-out). Raises AnalysisError if not one whole
    cycle is covered.
    """
    usable = list(boundaries[:cycles + 1]) if cycles > 0 else list(boundaries)
    covered = [(k, b, track.position_at(b, max_gap)) for k, b in enumerate(usable)]
    covered = [(k, b, p) for k, b, p in covered if p is not None]
    if len(covered) < 2:
        whole = max(len(usable) - 1, 0)
        raise AnalysisError(f'fewer than one whole cycle covered by the pose stream '
                            f'({whole} whole cycle(s) in gait_phase, {len(track)} pose '
                            'samples)')
    (k0, t0, p0), (k1, t1, p1) = covered[0], covered[-1]
    direction = heading(track.orientation_near(t0))
    by_k = {k: p for k, _, p in covered}
    per_cycle = [float(np.dot(by_k[k + 1][:2] - by_k[k][:2], direction[:2]))
                 for k in range(k0, k1) if k in by_k and k + 1 in by_k]
    inside = track.window(t0, t1)
    curve_t = np.concatenate([[t0], inside.t, [t1]]) - t0
    curve_d = np.concatenate([[0.0], (inside.position[:, :2] - p0[:2]) @ direction[:2],
                              [float(np.dot(p1[:2] - p0[:2], direction[:2]))]])
    return Motion(cycles_counted=k1 - k0, first_cycle=k0,
                  displacement=float(np.dot(p1[:2] - p0[:2], direction[:2])),
                  per_cycle=per_cycle, heading=(float(direction[0]), float(direction[1])),
                  start_time=t0, end_time=t1, curve_t=curve_t, curve_d=curve_d)


# -- one bag --------------------------------------------------------------------------------

@dataclass
class TrialResult:
    """One trial bag, analysed (``excluded`` says why it is left out, if it is)."""

    bag: str
    record: Dict[str, str]
    params: Dict[str, Any]                   # gait parameters at the start, from the bag
    changed: List[str] = field(default_factory=list)  # gait parameters changed mid-trial
    motion: Optional[Motion] = None
    body_length: float = DEFAULT_BODY_LENGTH
    excluded: str = ''
    pose_check: Optional[quality.PoseCheck] = None
    tracking: Optional[quality.TrackingQuality] = None
    real_time_factor: Tuple[float, float] = (math.nan, math.nan)  # twin: mean, lowest
    manual_setting: Dict[str, Any] = field(default_factory=dict)  # --setting key=value
    notes: List[str] = field(default_factory=list)
    flags: List[str] = field(default_factory=list)  # counted, but to be looked at

    @property
    def protocol(self) -> str:
        """Return the protocol name of the trial record ('' if none)."""
        return self.record.get('protocol', '')

    @property
    def experiment(self) -> str:
        """Return the experiment kind of the trial record."""
        return self.record.get('experiment', 'custom') or 'custom'

    @property
    def setting(self) -> Dict[str, Any]:
        """Return the requested setting of the trial record (or the one given by hand)."""
        try:
            setting = json.loads(self.record.get('setting', '{}'))
        except ValueError:
            setting = {}
        return {**self.manual_setting, **setting} if isinstance(setting, dict) else {}

    @property
    def speed(self) -> float:
        """Return the speed [BL/cyc] (NaN without motion)."""
        if self.motion is None:
            return math.nan
        return self.motion.displacement / self.body_length / self.motion.cycles_counted

    @property
    def displacement_per_cycle(self) -> float:
        """Return the displacement per counted cycle [m/cyc] (NaN without motion)."""
        if self.motion is None:
            return math.nan
        return self.motion.displacement / self.motion.cycles_counted

    @property
    def outcome(self) -> str:
        """Return the operator's answer, success or failure ('' if none)."""
        return self.record.get('outcome', '')

    @property
    def outcome_required(self) -> bool:
        """Tell whether the protocol asked for a success/failure outcome."""
        return self.record.get('outcome_kind') == 'success_failure'


def find_bags(paths: Sequence[str]) -> List[Path]:
    """Expand bag directories and directories of bags into bag directories, sorted."""
    found: List[Path] = []
    for entry in paths:
        path = Path(entry)
        if path.is_file() and path.suffix == '.mcap':
            found.append(path)
        elif (path / 'metadata.yaml').exists() or any(path.glob('*.mcap')):
            found.append(path)
        elif path.is_dir():
            found.extend(sorted(p for p in path.iterdir() if p.is_dir() and (
                (p / 'metadata.yaml').exists() or any(p.glob('*.mcap')))))
        else:
            raise AnalysisError(f'{entry}: no such bag or directory')
    return sorted(set(found), key=lambda p: str(p))


def parameters_at(changes, node: str, time_ns: int) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """
    Return (values at ``time_ns``, values at the end) of one node's parameters.

    ``changes``: :func:`periwave_ros.core.bag.parameter_timeline`; times are log times (the
    recorder's clock). A parameter with no change before ``time_ns`` takes its first value.
    """
    at: Dict[str, Any] = {}
    end: Dict[str, Any] = {}
    for change in sorted((c for c in changes if c.node == node), key=lambda c: c.log_time_ns):
        if change.source == 'deleted':
            continue
        if change.log_time_ns <= time_ns or change.name not in at:
            at[change.name] = change.value
        end[change.name] = change.value
    return at, end


@dataclass(frozen=True)
class Limits:
    """What counts as a measurement (see :mod:`periwave_ros.core.quality`)."""

    pose: quality.PoseBounds = quality.PoseBounds()
    max_tracking_error_rad: float = quality.DEFAULT_MAX_TRACKING_ERROR_RAD
    max_tracking_error_m: float = quality.DEFAULT_MAX_TRACKING_ERROR_M
    min_real_time_factor: float = quality.DEFAULT_MIN_REAL_TIME_FACTOR


def _topic(topics, name: str, type_name: str) -> Optional[str]:
    """Return the topic whose last name component is ``name`` (and of that type), or None."""
    exact = '/' + name
    if exact in topics and topics[exact].type_name == type_name:
        return exact
    return next((t for t, info in sorted(topics.items())
                 if t.rstrip('/').rsplit('/', 1)[-1] == name and info.type_name == type_name),
                None)


def _gait_node(changes) -> str:
    """Return the gait_generator's node name in the parameter timeline (any namespace)."""
    nodes = sorted({c.node for c in changes})
    if GAIT_NODE in nodes:
        return GAIT_NODE
    return next((n for n in nodes if n.rstrip('/').rsplit('/', 1)[-1] == 'gait_generator'),
                GAIT_NODE)


def _apply_manual_setting(result: TrialResult, setting: Dict[str, Any]) -> None:
    """Fill in the parameters the bag does not record from ``--setting``; note conflicts."""
    result.manual_setting = dict(setting)
    for name, value in setting.items():
        if name not in REPORTED:
            continue
        recorded = result.params.get(name)
        if recorded is None:
            result.params[name] = value
        elif _round(recorded) != _round(value):
            result.notes.append(f'--setting {name}={_short(value)} not used: the bag records '
                                f'{name}={_short(recorded)}')


def analyze_bag(path, *, clock: str = 'stamp', max_gap: float = DEFAULT_MAX_GAP,
                tracks: Sequence[PoseTrack] = (),
                body_length: Optional[float] = None, limits: Optional[Limits] = None,
                setting: Optional[Dict[str, Any]] = None,
                pose_topic: Optional[str] = None) -> TrialResult:
    """
    Analyse one bag; never raises for a bad trial (it comes back ``excluded``).

    A bag of ``trial_runner`` carries a trial record; any other rosbag2 bag with the pose and
    ``gait_phase`` is analysed too, its setting taken from the gait_generator's parameters in
    the bag (``/parameter_events``) and from ``setting`` (``--setting key=value``) for what
    the bag does not record. ``tracks``: poses from outside the bag (Motive CSV); used when the
    bag has none. ``limits``: what counts as a measurement; its ``max_gap`` is ``max_gap``.
    """
    path = Path(path)
    limits = limits or Limits()
    bounds = replace(limits.pose, max_gap=max_gap)
    try:
        with open_bag(path) as reader:
            empty = reader.empty
            record = dict(reader.metadata().get(TRIAL_METADATA_NAME, {}))
            clean = (reader.has_metadata_yaml or path.is_file()) and not reader.truncated
            topics = reader.topics()
    except BagError as error:
        return TrialResult(str(path), {}, {}, excluded=f'unreadable bag: {error}')
    length = body_length or _float(record.get('body_length'), DEFAULT_BODY_LENGTH)
    result = TrialResult(str(path), record, {}, body_length=length)
    changes = parameter_timeline(path)
    gait_node = _gait_node(changes)
    phase_topic = _topic(topics, 'gait_phase', 'sensor_msgs/msg/JointState')
    targets_topic = _topic(topics, 'joint_targets', 'sensor_msgs/msg/JointState')
    if empty:
        result.excluded = 'empty bag (0-byte file: nothing was ever recorded)'
    elif record.get('status') == 'aborted':
        result.excluded = f'aborted: {record.get("abort_reason") or "no reason given"}'
    elif not clean:
        result.excluded = 'the bag did not close cleanly (no metadata.yaml or truncated)'
    elif phase_topic is None and targets_topic is None:
        result.excluded = 'no gait_phase (nor joint_targets) in the bag'
    if phase_topic is None and targets_topic is None:
        result.params, _ = parameters_at(changes, gait_node, 2 ** 62)
        _apply_manual_setting(result, setting or {})
        return result
    wanted_pose = pose_topic or record.get('mocap_topic') or '/mocap/pose'
    if pose_topic is None and wanted_pose not in topics:
        wanted_pose = next((n for n, i in sorted(topics.items())
                            if i.type_name == 'geometry_msgs/msg/PoseStamped'), wanted_pose)
    found_pose = wanted_pose if wanted_pose in topics else None
    extra = [targets_topic, _topic(topics, 'joint_states', 'sensor_msgs/msg/JointState'),
             _topic(topics, 'real_time_factor', 'std_msgs/msg/Float64')]
    tables = to_arrays(path, [t for t in [phase_topic, found_pose] + extra if t])
    try:
        if phase_topic is None:
            provisional, _ = parameters_at(changes, gait_node, 2 ** 62)
            provisional.update({k: v for k, v in (setting or {}).items() if k in REPORTED})
            phase_topic = '(phase from joint_targets)'
            tables[phase_topic] = phase_from_targets(tables[targets_topic], provisional)
            result.notes.append('no gait_phase: the wave phase is fitted to joint_targets '
                                '(Eq. 1)')
        phase = tables[phase_topic]
        t = phase['t'] if clock == 'stamp' else phase['log_time'].astype(np.float64) / 1e9
        boundaries = cycle_boundaries(t, phase['cycle_index.position'],
                                      phase['wave_phase.position'], phase['envelope.position'],
                                      phase['wave_phase.velocity'])
    except (AnalysisError, KeyError) as error:
        result.params, _ = parameters_at(changes, gait_node, 2 ** 62)
        _apply_manual_setting(result, setting or {})
        result.excluded = result.excluded or f'gait_phase: {error}'
        return result
    start_log = _log_time_at(phase, t, boundaries[0])
    result.params, end = parameters_at(changes, gait_node, start_log)
    _apply_manual_setting(result, setting or {})
    if not record and not result.params and not setting:
        result.excluded = result.excluded or (
            'no setting: no trial record, no gait_generator parameters in the bag '
            '(/parameter_events) and no --setting key=value')
    end_log = _log_time_at(phase, t, boundaries[-1])
    result.changed = sorted(
        c.name for c in {c.name: c for c in changes if c.node == gait_node
                         and start_log < c.log_time_ns <= end_log and c.source == 'changed'
                         and c.name in REPORTED}.values())
    cycles = int(_float(result.params.get('cycles'), 0) or _float(record.get('cycles'), 0))
    if cycles <= 0:
        result.notes.append('the number of commanded cycles is not in the bag: every whole '
                            'cycle in gait_phase counted (the ramp-out included)')
    track = None
    if found_pose is not None:
        track = mocap.from_columns(tables[found_pose], clock=clock, source=found_pose)
    else:
        for candidate in tracks:
            window = candidate.window(boundaries[0] - 1.0, boundaries[-1] + 1.0)
            if len(window):
                track = candidate
                break
    if track is None or not len(track):
        result.excluded = result.excluded or (
            f'no pose on {wanted_pose} (geometry_msgs/msg/PoseStamped) and no external track '
            'covering the trial')
        return result
    usable = boundaries[:cycles + 1] if cycles > 0 else boundaries
    frequency = _float(result.params.get('frequency'), math.nan)
    resolved = bounds.resolved(length, frequency if math.isfinite(frequency) else None)
    result.pose_check = quality.check_pose(track, usable[0], usable[-1], resolved)
    if result.pose_check.excluded:
        result.excluded = result.excluded or f'pose: {result.pose_check.excluded}'
        return result
    try:
        result.motion = trial_motion(boundaries, cycles, result.pose_check.track,
                                     max_gap=max_gap)
    except (AnalysisError, MocapError) as error:
        result.excluded = result.excluded or str(error)
        return result
    _check_tracking(result, tables, extra, limits, clock)
    if result.outcome_required and result.outcome not in ('success', 'failure') \
            and not result.excluded:
        result.excluded = 'no outcome recorded (the protocol asks for success/failure)'
    return result


def _check_tracking(result: TrialResult, tables, extra, limits: Limits, clock: str) -> None:
    """Servo tracking (flagged) and the twin's pace (excluded) over the counted cycles."""
    targets, states, factor = extra
    start, end = result.motion.start_time, result.motion.end_time
    if targets and states:
        result.tracking = quality.tracking_quality(
            tables[targets], tables[states], start, end,
            max_pitch_rad=limits.max_tracking_error_rad,
            max_length_m=limits.max_tracking_error_m, clock=clock)
        if result.tracking.not_following:
            result.flags.append(
                'servos did not follow (joint_states vs joint_targets, --max-tracking-error-'
                'rad/-m): ' + ', '.join(result.tracking.not_following))
    if factor:
        # Float64 has no stamp: its times are log times, so compare on the log clock
        log_start, log_end = start, end
        if clock == 'stamp':
            log_start, log_end = _stamp_to_log(tables, start), _stamp_to_log(tables, end)
        result.real_time_factor = quality.real_time_factor(tables[factor], log_start, log_end,
                                                           clock='log')
        mean, lowest = result.real_time_factor
        if math.isfinite(mean) and mean < limits.min_real_time_factor:
            result.excluded = result.excluded or (
                f'the twin fell behind real time: real-time factor {mean:.3f} (lowest '
                f'{lowest:.3f}) over the counted cycles, below --min-real-time-factor '
                f'{limits.min_real_time_factor:g}')


def _stamp_to_log(tables, time: float) -> float:
    """Map a header-stamp time to the recorder's log time via the gait_phase table."""
    for table in tables.values():
        if 'wave_phase.position' in table and len(table['t']):
            index = int(np.clip(np.searchsorted(table['t'], time), 0, len(table['t']) - 1))
            return float(table['log_time'][index]) / 1e9 + (time - float(table['t'][index]))
    return time


def phase_from_targets(targets: Dict[str, np.ndarray],
                       params: Dict[str, Any]) -> Dict[str, np.ndarray]:
    """
    Return a gait_phase table fitted to a joint_targets table (for bags without gait_phase).

    Eq. 1: alpha_i = E A sin(2 pi k i / N - theta), i = 0 .. N - 1, so at each sample
    (E A cos theta, E A sin theta) is the least-squares solution of the N pitches: theta and the
    envelope E follow. A run starts where the amplitude rises above 2 % of its largest value
    (theta from 0 there, as a start from rest resets it) and theta is unwrapped along it.
    ``params``: ``k`` (default 1) and ``frequency`` (the phase rate; default: fitted).
    """
    pitch = sorted((c for c in targets if c.endswith('_pitch.position')),
                   key=lambda c: int(''.join(ch for ch in c.split('_')[0] if ch.isdigit()) or 0))
    if len(pitch) < 2:
        raise AnalysisError('joint_targets has fewer than two *_pitch joints: no wave phase')
    n = len(pitch)
    k = _float(params.get('k'), 1.0)
    spatial = TWO_PI * k * np.arange(n) / n
    design = np.column_stack([np.sin(spatial), -np.cos(spatial)])
    if np.linalg.matrix_rank(design) < 2:
        raise AnalysisError(f'k = {k:g} with {n} joints: every joint in phase, the wave phase '
                            'cannot be fitted to joint_targets')
    alpha = np.column_stack([targets[c] for c in pitch])
    alpha = np.where(np.isfinite(alpha), alpha, 0.0)
    x, y = np.linalg.lstsq(design, alpha.T, rcond=None)[0]
    amplitude = np.hypot(x, y)
    top = float(amplitude.max()) if len(amplitude) else 0.0
    moving = amplitude > 0.02 * top if top > 0 else np.zeros(len(amplitude), dtype=bool)
    theta = np.zeros(len(amplitude))
    wrapped = np.mod(np.arctan2(y, x), TWO_PI)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], moving.astype(int), [0]])))
    for begin, end in zip(edges[::2], edges[1::2]):
        theta[begin:end] = np.unwrap(wrapped[begin:end])
        theta[begin:end] -= TWO_PI * np.floor(theta[begin] / TWO_PI)
    t = targets['t']
    rate = _float(params.get('frequency'), math.nan) * TWO_PI
    if not math.isfinite(rate) or rate <= 0:
        steps = np.diff(theta)[moving[1:] & moving[:-1]]
        spans = np.diff(t)[moving[1:] & moving[:-1]]
        rate = float(np.median(steps / spans)) if len(steps) else 0.0
    cycle_index = np.where(moving, np.floor(theta / TWO_PI), 0.0)
    return {'t': t, 'log_time': targets['log_time'],
            'cycle_index.position': cycle_index,
            'wave_phase.position': np.where(moving, theta - TWO_PI * cycle_index, 0.0),
            'envelope.position': np.where(moving, amplitude / top if top else 0.0, 0.0),
            'wave_phase.velocity': np.full(len(t), rate)}


def _log_time_at(phase: Dict[str, np.ndarray], t: np.ndarray, time: float) -> int:
    index = int(np.clip(np.searchsorted(t, time), 0, len(t) - 1))
    return int(phase['log_time'][index])


def _float(text: Any, default: float) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return default


# -- per setting ----------------------------------------------------------------------------

@dataclass
class SettingSummary:
    """The trials of one setting: what ran, and the statistics."""

    experiment: str
    key: Tuple[Tuple[str, Any], ...]          # the setting, as run (grid keys)
    params: Dict[str, List[Any]]              # every reported parameter: its distinct values
    trials: List[TrialResult]
    body_length: float

    @property
    def n(self) -> int:
        """Return the number of trials with a speed."""
        return sum(1 for t in self.trials if t.motion is not None)

    def speeds(self) -> np.ndarray:
        """Return the speeds [BL/cyc] of the trials with a speed."""
        return np.array([t.speed for t in self.trials if t.motion is not None])

    @property
    def description(self) -> stats.Description:
        """Return n, mean, SD and the 95 % t-interval of the speed [BL/cyc]."""
        return stats.describe(self.speeds())

    @property
    def speed_mean(self) -> float:
        """Return the mean speed [BL/cyc]."""
        return self.description.mean

    @property
    def speed_std(self) -> float:
        """Return the sample standard deviation of the speed [BL/cyc] (NaN for n < 2)."""
        return self.description.sd

    @property
    def displacement_per_cycle_mean(self) -> float:
        """Return the mean displacement per cycle [m/cyc]."""
        return self.speed_mean * self.body_length

    @property
    def displacement_per_cycle_std(self) -> float:
        """Return its sample standard deviation [m/cyc]."""
        return self.speed_std * self.body_length

    @property
    def outcomes(self) -> Tuple[int, int]:
        """Return (successes, trials with an outcome)."""
        answers = [t.outcome for t in self.trials if t.outcome in ('success', 'failure')]
        return sum(1 for a in answers if a == 'success'), len(answers)

    @property
    def probability(self) -> float:
        """Return the climbing probability: successes / outcomes (NaN without any)."""
        success, count = self.outcomes
        return success / count if count else math.nan

    @property
    def probability_interval(self) -> Tuple[float, float]:
        """Return the Wilson 95 % interval of the climbing probability."""
        return stats.wilson(*self.outcomes)

    def value(self, name: str) -> Any:
        """Return one setting value as run (None if not a key)."""
        return dict(self.key).get(name)

    def as_run(self, name: str) -> Any:
        """Return the value of a key, or of a parameter all trials ran with (else None)."""
        if name in dict(self.key):
            return self.value(name)
        values = self.params.get(name, [])
        return values[0] if len(values) == 1 else None


def _round(value: Any) -> Any:
    return float(f'{value:.6g}') if isinstance(value, float) else value


def _as_run(result: TrialResult, name: str) -> Any:
    return _round(result.params.get(name, result.setting.get(name)))


def differing(results: Sequence[TrialResult]) -> Dict[str, List[Any]]:
    """Return {parameter: its distinct values} for the parameters that differ between trials."""
    out: Dict[str, List[Any]] = {}
    used = [r for r in results if not r.excluded]
    names = list(REPORTED) + sorted({k for r in used for k in r.setting} - set(REPORTED))
    for name in names:
        values: List[Any] = []
        for result in used:
            value = _as_run(result, name)
            if value not in values:
                values.append(value)
        if len(values) > 1:
            out[name] = values
    return out


def summarize(results: Sequence[TrialResult], *,
              pool: Sequence[str] = ()) -> List[SettingSummary]:
    """
    Group the trials that are not left out by experiment and setting (values as run).

    A setting is one value of every parameter that differs between the trials given (and of
    every key of their requested settings), so sessions with different fixed settings are
    never pooled; the parameters in ``pool`` are left out of the key on purpose (their values
    are then listed as a/b in ``parameters_as_run``).
    """
    split = differing(results)
    groups: Dict[Tuple[str, Tuple], List[TrialResult]] = {}
    for result in results:
        if result.excluded:
            continue
        keys = sorted((set(result.setting) | set(split)) - set(pool))
        if not keys and not result.setting:
            keys = [k for k in ('a_vert_deg', 'delta_l', 'phi') if k not in pool]
        key = tuple((k, _as_run(result, k)) for k in keys)
        groups.setdefault((result.experiment, key), []).append(result)
    summaries = []
    for (experiment, key), trials in sorted(groups.items(), key=lambda item: (
            item[0][0], [(k, v if v is not None else -1) for k, v in item[0][1]])):
        params: Dict[str, List[Any]] = {}
        for name in REPORTED:
            values = []
            for trial in trials:
                value = _round(trial.params.get(name))
                if value not in values:
                    values.append(value)
            params[name] = values
        summaries.append(SettingSummary(experiment, key, params, trials,
                                        trials[0].body_length))
    return summaries


@dataclass
class Ratio:
    """Peristalsis against none at one A_vert (and the other shared parameters)."""

    experiment: str
    a_vert_deg: float
    delta_l: float
    with_peristalsis: SettingSummary
    without: SettingSummary

    @property
    def speed_gain(self) -> float:
        """Return D_p - D_np [BL/cyc]."""
        return self.with_peristalsis.speed_mean - self.without.speed_mean

    @property
    def ratio(self) -> float:
        """Return (D_p - D_np) x body length / delta_l (dimensionless)."""
        return self.speed_gain * self.with_peristalsis.body_length / self.delta_l

    @property
    def ratio_per_cm(self) -> float:
        """Return (D_p - D_np) / delta_l[cm] [BL/cyc per cm]."""
        return self.speed_gain / (self.delta_l * 100.0)

    @property
    def ratio_se(self) -> float:
        """Return the standard error of the ratio (from the two means' standard errors)."""
        parts = []
        for group in (self.with_peristalsis, self.without):
            if group.n < 2:
                return math.nan
            parts.append(group.speed_std ** 2 / group.n)
        return math.sqrt(sum(parts)) * self.with_peristalsis.body_length / self.delta_l

    @property
    def ratio_interval(self) -> Tuple[float, float]:
        """Return the percentile bootstrap 95 % interval of the ratio."""
        return stats.bootstrap_ratio(self.with_peristalsis.speeds(), self.without.speeds(),
                                     self.with_peristalsis.body_length / self.delta_l)

    @property
    def welch(self) -> stats.Welch:
        """Return Welch's t-test of the speeds with against without peristalsis."""
        return stats.welch(self.with_peristalsis.speeds(), self.without.speeds())


def peristalsis_ratios(summaries: Sequence[SettingSummary]) -> List[Ratio]:
    """Pair settings with delta_l > 0 and delta_l = 0 that share every other grid value."""
    ratios = []
    for with_p in summaries:
        delta_l = with_p.value('delta_l')
        if not delta_l or with_p.as_run('a_vert_deg') is None:
            continue
        others = tuple((k, v) for k, v in with_p.key if k != 'delta_l')
        for without in summaries:
            if without.experiment == with_p.experiment and without.value('delta_l') == 0.0 \
                    and tuple((k, v) for k, v in without.key if k != 'delta_l') == others:
                ratios.append(Ratio(with_p.experiment, with_p.as_run('a_vert_deg'), delta_l,
                                    with_p, without))
    return ratios


# -- outputs --------------------------------------------------------------------------------

#: trials.csv: (name, Table Schema type, unit, description); the sidecar trials.schema.json.
TRIAL_FIELDS = (
    ('bag', 'string', '', 'the bag directory or .mcap file'),
    ('protocol', 'string', '', 'protocol name of the trial record (empty: not a trial_runner '
     'bag)'),
    ('experiment', 'string', '', 'experiment kind: phase_sweep, amplitude_sweep, traversal, '
     'climbing or custom'),
    ('trial_index', 'integer', '', 'trial number in the protocol'),
    ('repeat', 'integer', '', 'repeat number of the setting'),
    ('setting', 'string', '', 'the requested setting, JSON (protocol grid values, or '
     '--setting key=value)'),
    ('status', 'string', '', 'trial status of the record: completed or aborted'),
    ('outcome', 'string', '', "the operator's answer: success, failure or empty"),
    ('a_vert_deg', 'number', 'deg', 'vertical wave amplitude as run'),
    ('delta_l', 'number', 'm', 'peristaltic wave amplitude as run'),
    ('phi', 'number', 'rad', 'phase offset between the waves as run'),
    ('k', 'number', '1', 'spatial frequency as run'),
    ('frequency', 'number', 'Hz', 'temporal frequency as run'),
    ('l_ext', 'number', 'm', 'mean joint length as run'),
    ('cycles', 'integer', 'cycle', 'commanded cycles'),
    ('cycles_counted', 'integer', 'cycle', 'whole cycles counted'),
    ('first_cycle', 'integer', '', 'index of the first counted cycle'),
    ('displacement_m', 'number', 'm', 'net displacement along the initial heading'),
    ('speed_bl_per_cycle', 'number', 'BL/cyc', 'displacement / body length / counted cycles'),
    ('displacement_per_cycle_m', 'number', 'm/cyc', 'displacement per counted cycle'),
    ('per_cycle_displacement_m', 'string', 'm', 'displacement of each counted cycle, '
     'space-separated'),
    ('heading_x', 'number', '1', 'initial heading, x component'),
    ('heading_y', 'number', '1', 'initial heading, y component'),
    ('pose_samples', 'integer', '', 'pose samples in the analysed window (the counted cycles '
     '+- max_gap)'),
    ('pose_samples_removed', 'integer', '', 'of those, removed: spikes and not-a-number'),
    ('pose_removed', 'string', '', 'what was removed from the pose stream and why'),
    ('pose_dropouts', 'integer', '', 'gaps in the pose stream longer than --max-gap'),
    ('tracking_rms_pitch_rad', 'number', 'rad', 'largest per-joint RMS of joint_states - '
     'joint_targets, pitch, over the counted cycles'),
    ('tracking_rms_length_m', 'number', 'm', 'same, joint length'),
    ('real_time_factor', 'number', '1', 'twin only: mean real-time factor over the counted '
     'cycles'),
    ('changed_mid_trial', 'string', '', 'gait parameters changed during the counted cycles'),
    ('flags', 'string', '', 'counted, but to be looked at: servos that did not follow the '
     'commands (--max-tracking-error-rad/-m)'),
    ('notes', 'string', '', 'remarks on how the trial was read'),
    ('excluded', 'string', '', 'why the trial is left out (empty: it counts)'),
)
TRIAL_COLUMNS = tuple(f[0] for f in TRIAL_FIELDS)


def trial_rows(results: Sequence[TrialResult]) -> List[Dict[str, Any]]:
    """Return one row per trial (trials.csv)."""
    rows = []
    for r in results:
        m = r.motion
        check = r.pose_check
        track = r.tracking
        rows.append({
            'bag': r.bag, 'protocol': r.protocol, 'experiment': r.experiment,
            'trial_index': r.record.get('trial_index', ''), 'repeat': r.record.get('repeat', ''),
            'setting': r.record.get('setting', '') or (
                json.dumps(r.manual_setting, sort_keys=True) if r.manual_setting else ''),
            'status': r.record.get('status', ''),
            'outcome': r.outcome,
            **{name: _cell(r.params.get(name)) for name in REPORTED if name != 'ramp_time'},
            'cycles_counted': m.cycles_counted if m else '',
            'first_cycle': m.first_cycle if m else '',
            'displacement_m': _cell(m.displacement if m else None),
            'speed_bl_per_cycle': _cell(r.speed if m else None),
            'displacement_per_cycle_m': _cell(r.displacement_per_cycle if m else None),
            'per_cycle_displacement_m': ' '.join(f'{d:.6g}' for d in m.per_cycle) if m else '',
            'heading_x': _cell(m.heading[0] if m else None),
            'heading_y': _cell(m.heading[1] if m else None),
            'pose_samples': check.samples if check else '',
            'pose_samples_removed': check.removed if check else '',
            'pose_removed': check.summary(m.start_time if m else 0.0) if check else '',
            'pose_dropouts': len(check.dropouts) if check else '',
            'tracking_rms_pitch_rad': _cell(track.worst_pitch_rad if track else None),
            'tracking_rms_length_m': _cell(track.worst_length_m if track else None),
            'real_time_factor': _cell(r.real_time_factor[0]),
            'changed_mid_trial': ' '.join(r.changed), 'flags': '; '.join(r.flags),
            'notes': '; '.join(r.notes),
            'excluded': r.excluded})
    return rows


#: summary.csv: (name, type, unit, description); the sidecar summary.schema.json.
SUMMARY_FIELDS = (
    ('experiment', 'string', '', 'experiment kind'),
    ('a_vert_deg', 'number', 'deg', 'vertical wave amplitude of the setting (empty: its '
     'trials ran different values, see parameters_as_run)'),
    ('delta_l', 'number', 'm', 'peristaltic wave amplitude of the setting (same)'),
    ('phi', 'number', 'rad', 'phase offset of the setting (same)'),
    ('setting', 'string', '', 'the setting, JSON: a value of every parameter that differs '
     'between the bags given (and of the requested setting keys)'),
    ('n', 'integer', '', 'trials with a speed'),
    ('flagged', 'integer', '', 'of those, trials with a flag (see trials.csv flags)'),
    ('speed_mean_bl_per_cycle', 'number', 'BL/cyc', 'mean speed'),
    ('speed_std_bl_per_cycle', 'number', 'BL/cyc', 'sample standard deviation (n - 1)'),
    ('speed_ci95_low_bl_per_cycle', 'number', 'BL/cyc', '95 % confidence interval of the '
     'mean, Student t, lower end'),
    ('speed_ci95_high_bl_per_cycle', 'number', 'BL/cyc', 'same, upper end'),
    ('displacement_per_cycle_mean_m', 'number', 'm/cyc', 'mean displacement per cycle'),
    ('displacement_per_cycle_std_m', 'number', 'm/cyc', 'its sample standard deviation'),
    ('successes', 'integer', '', 'trials with outcome success'),
    ('outcomes', 'integer', '', 'trials with an outcome'),
    ('climbing_probability', 'number', '1', 'successes / outcomes'),
    ('climbing_probability_ci95_low', 'number', '1', 'Wilson 95 % interval, lower end'),
    ('climbing_probability_ci95_high', 'number', '1', 'Wilson 95 % interval, upper end'),
    ('peristalsis_ratio', 'number', '1', '(D_p - D_np) x body_length / delta_l, on the '
     'delta_l > 0 row'),
    ('peristalsis_ratio_se', 'number', '1', 'its standard error from the two means'),
    ('peristalsis_ratio_ci95_low', 'number', '1', 'percentile bootstrap 95 % interval, lower '
     'end'),
    ('peristalsis_ratio_ci95_high', 'number', '1', 'same, upper end'),
    ('peristalsis_ratio_per_cm', 'number', 'BL/cyc/cm', '(D_p - D_np) / delta_l[cm]'),
    ('welch_t', 'number', '1', "Welch's t-test of the speeds, this delta_l against "
     'delta_l = 0 at the same other values: t'),
    ('welch_df', 'number', '1', 'its degrees of freedom (Welch-Satterthwaite)'),
    ('welch_p', 'number', '1', 'its two-sided p value'),
    ('hedges_g', 'number', '1', "effect size: Hedges' g (pooled SD, small-sample corrected)"),
    ('parameters_as_run', 'string', '', 'every reported parameter of the trials, a/b where '
     'trials of the row differ'),
)
SUMMARY_COLUMNS = tuple(f[0] for f in SUMMARY_FIELDS)


def summary_rows(summaries: Sequence[SettingSummary],
                 ratios: Sequence[Ratio]) -> List[Dict[str, Any]]:
    """Return one row per setting (summary.csv); ratio and test sit on the delta_l > 0 row."""
    by_setting = {id(r.with_peristalsis): r for r in ratios}
    rows = []
    for s in summaries:
        success, count = s.outcomes
        ratio = by_setting.get(id(s))
        d = s.description
        low, high = s.probability_interval
        r_low, r_high = ratio.ratio_interval if ratio else (None, None)
        test = ratio.welch if ratio else None
        rows.append({
            'experiment': s.experiment,
            'a_vert_deg': _cell(s.as_run('a_vert_deg')),
            'delta_l': _cell(s.as_run('delta_l')), 'phi': _cell(s.as_run('phi')),
            'setting': json.dumps(dict(s.key), sort_keys=True), 'n': s.n,
            'flagged': sum(1 for t in s.trials if t.flags),
            'speed_mean_bl_per_cycle': _cell(d.mean),
            'speed_std_bl_per_cycle': _cell(d.sd),
            'speed_ci95_low_bl_per_cycle': _cell(d.ci_low),
            'speed_ci95_high_bl_per_cycle': _cell(d.ci_high),
            'displacement_per_cycle_mean_m': _cell(s.displacement_per_cycle_mean),
            'displacement_per_cycle_std_m': _cell(s.displacement_per_cycle_std),
            'successes': success if count else '', 'outcomes': count if count else '',
            'climbing_probability': _cell(s.probability if count else None),
            'climbing_probability_ci95_low': _cell(low if count else None),
            'climbing_probability_ci95_high': _cell(high if count else None),
            'peristalsis_ratio': _cell(ratio.ratio if ratio else None),
            'peristalsis_ratio_se': _cell(ratio.ratio_se if ratio else None),
            'peristalsis_ratio_ci95_low': _cell(r_low),
            'peristalsis_ratio_ci95_high': _cell(r_high),
            'peristalsis_ratio_per_cm': _cell(ratio.ratio_per_cm if ratio else None),
            'welch_t': _cell(test.t if test else None),
            'welch_df': _cell(test.df if test else None),
            'welch_p': _cell(test.p if test else None),
            'hedges_g': _cell(test.hedges_g if test else None),
            'parameters_as_run': _params_text(s.params)})
    return rows


def _params_text(params: Dict[str, List[Any]]) -> str:
    return ', '.join(f'{k}=' + '/'.join(_short(v) for v in values)
                     for k, values in params.items() if values and values != [None])


def _short(value: Any) -> str:
    if value is None:
        return '?'
    if isinstance(value, float):
        return f'{value:.4g}'
    return str(value)


def _cell(value: Any) -> Any:
    if value is None:
        return ''
    if isinstance(value, float):
        return '' if math.isnan(value) else f'{value:.6g}'
    return value


def write_csv(path: Path, columns: Sequence[str], rows: Sequence[Dict[str, Any]]) -> None:
    """Write rows under a header line (the first line: every tool reads it as the columns)."""
    with open(path, 'w', newline='', encoding='utf-8') as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns))
        writer.writeheader()
        for row in rows:
            writer.writerow(row)


def table_schema(fields, description: str) -> Dict[str, Any]:
    """Return a Frictionless Table Schema of (name, type, unit, description) fields."""
    return {
        'description': description,
        'fields': [dict({'name': name, 'type': kind, 'description': text},
                        **({'unit': unit} if unit else {}))
                   for name, kind, unit, text in fields],
        'missingValues': [''],
    }


def write_schemas(out_dir: Path) -> List[Path]:
    """Write trials.schema.json, summary.schema.json and datapackage.json beside the CSVs."""
    tables = (
        ('trials', TRIAL_FIELDS, 'one row per trial bag; speed in body lengths per whole '
         'cycle (BL/cyc), displacement along the initial heading [m]'),
        ('summary', SUMMARY_FIELDS, 'one row per setting: n, mean, SD and 95 % interval; '
         + RATIO_DEFINITION),
    )
    written = []
    resources = []
    for name, fields, description in tables:
        path = out_dir / f'{name}.schema.json'
        path.write_text(json.dumps(table_schema(fields, description), indent=1) + '\n',
                        encoding='utf-8')
        written.append(path)
        resources.append({'name': name, 'path': f'{name}.csv', 'profile': 'tabular-data-resource',
                          'format': 'csv', 'mediatype': 'text/csv', 'encoding': 'utf-8',
                          'schema': path.name, 'description': description})
    package = out_dir / 'datapackage.json'
    package.write_text(json.dumps({'name': 'periwave-trial-analysis', 'profile':
                                   'tabular-data-package', 'resources': resources}, indent=1)
                       + '\n', encoding='utf-8')
    return written + [package]


class _Figures:
    """Make and save figures of one analysis into ``out_dir``; remember the PNG paths."""

    def __init__(self, out_dir: Path):
        import matplotlib
        matplotlib.use('Agg')
        from matplotlib import pyplot
        self.plt = pyplot
        self.out_dir = out_dir
        self.written: List[Path] = []

    def axes(self):
        return self.plt.subplots(figsize=(5, 3.5))

    def save(self, fig, ax, name: str, title: str, legend: bool = False) -> None:
        ax.set_title(title)
        ax.grid(alpha=0.3)
        if legend:
            ax.legend()
        path = self.out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        self.plt.close(fig)
        self.written.append(path)


def _interval(values, lows, highs) -> np.ndarray:
    """Return asymmetric error bars [2, N] from intervals (0 where an interval is missing)."""
    below = [v - lo if math.isfinite(lo) else 0.0 for v, lo in zip(values, lows)]
    above = [hi - v if math.isfinite(hi) else 0.0 for v, hi in zip(values, highs)]
    return np.array([below, above])


def _speed_bars(items: Sequence[SettingSummary]):
    means = [s.speed_mean for s in items]
    return means, _interval(means, [s.description.ci_low for s in items],
                            [s.description.ci_high for s in items])


def _phase_figure(figures: _Figures, phased: List[SettingSummary], prefix: str) -> None:
    phased.sort(key=lambda s: s.value('phi'))
    fig, ax = figures.axes()
    means, bars = _speed_bars(phased)
    ax.errorbar([s.value('phi') / math.pi for s in phased], means, yerr=bars, fmt='o-',
                capsize=3)
    ax.set_xlabel('phi [pi rad]')
    ax.set_ylabel('speed [BL/cyc], mean and 95 % CI')
    _from_zero(ax)
    figures.save(fig, ax, prefix + 'speed_vs_phi.png', 'Speed vs phase offset (Fig. 4A form)')


def _climbing_figure(figures: _Figures, series, prefix: str) -> None:
    fig, ax = figures.axes()
    for label, items in series:
        items = [s for s in items if s.outcomes[1]]
        values = [s.probability for s in items]
        bars = _interval(values, [s.probability_interval[0] for s in items],
                         [s.probability_interval[1] for s in items])
        ax.errorbar([s.value('a_vert_deg') for s in items], values, yerr=bars, fmt='o-',
                    capsize=3, label=label)
    ax.set_xlabel('A_vert [deg]')
    ax.set_ylabel('climbing probability, Wilson 95 % CI')
    ax.set_ylim(-0.05, 1.05)
    figures.save(fig, ax, prefix + 'probability_vs_amplitude.png',
                 'Climbing probability (Fig. 6C form)', legend=True)


def _amplitude_figures(figures: _Figures, series, ratios: Sequence[Ratio], experiment: str,
                       prefix: str) -> None:
    traversal = experiment == 'traversal'
    fig, ax = figures.axes()
    for label, items in series:
        items = [s for s in items if s.n]
        means, bars = _speed_bars(items)
        ax.errorbar([s.value('a_vert_deg') for s in items], means, yerr=bars, fmt='o-',
                    capsize=3, label=label)
    ax.set_xlabel('A_vert [deg]')
    ax.set_ylabel('speed [BL/cyc], mean and 95 % CI')
    _from_zero(ax)
    figures.save(fig, ax, prefix + 'speed_vs_amplitude.png',
                 'Traversal speed on rugose terrain (Fig. 7A.1 form)' if traversal
                 else 'Speed vs A_vert (Fig. 5A.1 form)', legend=True)
    mine = sorted((r for r in ratios if r.experiment == experiment), key=lambda r: r.a_vert_deg)
    if not mine:
        return
    fig, ax = figures.axes()
    values = [r.ratio for r in mine]
    intervals = [r.ratio_interval for r in mine]
    ax.errorbar([r.a_vert_deg for r in mine], values,
                yerr=_interval(values, [i[0] for i in intervals], [i[1] for i in intervals]),
                fmt='s-', capsize=3)
    ax.axhline(1.0, color='grey', lw=0.8, ls='--')
    ax.set_xlabel('A_vert [deg]')
    ax.set_ylabel('peristalsis ratio [-], bootstrap 95 % CI')
    figures.save(fig, ax, prefix + 'peristalsis_ratio_vs_amplitude.png',
                 '(D_p - D_np) BL / delta_l (Fig. %s.2 form)' % ('7A' if traversal else '5A'))


def _displacement_figure(figures: _Figures, moving: List[TrialResult]) -> None:
    fig, ax = figures.axes()
    for r in moving:
        cycle_s = (r.motion.end_time - r.motion.start_time) / r.motion.cycles_counted
        ax.plot(r.motion.curve_t / cycle_s, r.motion.curve_d / r.body_length, lw=1,
                label=f'#{r.record.get("trial_index", "?")} {_setting_label(r)}')
    ax.set_xlabel('time [cycles]')
    ax.set_ylabel('displacement along the initial heading [BL]')
    if len(moving) <= 10:
        ax.legend(fontsize=7)
    figures.save(fig, ax, 'displacement_vs_time.png', 'Displacement vs time (Fig. 4B form)')


def make_figures(summaries: Sequence[SettingSummary], ratios: Sequence[Ratio],
                 results: Sequence[TrialResult], out_dir: Path) -> List[Path]:
    """Draw the paper's figure forms that the data supports; return the PNG paths."""
    figures = _Figures(out_dir)
    by_experiment: Dict[str, List[SettingSummary]] = {}
    for s in summaries:
        by_experiment.setdefault(s.experiment, []).append(s)
    for experiment, group in by_experiment.items():
        prefix = f'{experiment}_'
        phased = [s for s in group if s.value('phi') is not None and s.n]
        if experiment == 'phase_sweep' or (phased and all(s.value('a_vert_deg') is None
                                                          for s in group)):
            _phase_figure(figures, phased, prefix)
            continue
        amplitude = [s for s in group if s.value('a_vert_deg') is not None]
        if not amplitude:
            continue
        series = _series_by_delta_l(amplitude)
        if experiment == 'climbing':
            _climbing_figure(figures, series, prefix)
        else:
            _amplitude_figures(figures, series, ratios, experiment, prefix)
    moving = [r for r in results if r.motion is not None and not r.excluded]
    if moving:
        _displacement_figure(figures, moving)
    return figures.written


def _from_zero(ax) -> None:
    """Show a speed axis from 0 (or below, for a robot that went backwards), no offset."""
    ax.ticklabel_format(axis='y', useOffset=False)
    low, high = ax.get_ylim()
    ax.set_ylim(min(0.0, low), max(high, 0.0) * 1.05 if high > 0 else high)


def _series_by_delta_l(group: Sequence[SettingSummary]):
    values = sorted({s.value('delta_l') for s in group}, key=lambda v: -(v or 0.0))
    series = []
    for value in values:
        items = sorted((s for s in group if s.value('delta_l') == value),
                       key=lambda s: s.value('a_vert_deg'))
        label = ('delta_l = ?' if value is None else
                 'without peristalsis (delta_l = 0)' if value == 0.0 else
                 f'with peristalsis (delta_l = {value * 100:g} cm)')
        series.append((label, items))
    return series


def _setting_label(result: TrialResult) -> str:
    return ', '.join(f'{k}={_short(v)}' for k, v in sorted(result.setting.items()))


STATISTICS_DEFINITION = (
    'mean +- sample standard deviation (n - 1) over the trials of a setting, n = number of '
    "trials; 95 % CI: Student's t interval of the mean; delta_l > 0 against delta_l = 0 at "
    "the same other values: Welch's unequal-variance t-test (two-sided), effect size Hedges' "
    'g (pooled SD, small-sample corrected); climbing probability: Wilson score 95 % interval; '
    f'peristalsis ratio: percentile bootstrap 95 % interval ({stats.BOOTSTRAP_RESAMPLES} '
    'resamples of each group, fixed seed). All computed with scipy.stats.')


def _fmt(value: float, digits: str = '.4f') -> str:
    return '' if value is None or not math.isfinite(value) else format(value, digits)


def _p_text(p: float) -> str:
    if not math.isfinite(p):
        return ''
    return '< 0.001' if p < 0.001 else f'{p:.3f}'


def report_text(results: Sequence[TrialResult], summaries: Sequence[SettingSummary],
                ratios: Sequence[Ratio], figures: Sequence[Path], *,
                pool: Sequence[str] = (), figures_note: str = '') -> str:
    """Return the Markdown report: definitions, statistics, what was rejected and why."""
    used = [r for r in results if not r.excluded]
    left = [r for r in results if r.excluded]
    protocols = sorted({r.protocol for r in results if r.protocol})
    split = differing(results)
    lines = ['# Trial analysis', '',
             f'{len(results)} bag(s) read, {len(used)} trial(s) analysed, {len(left)} left out. '
             f'Protocol(s): {", ".join(protocols) or "none recorded"}.', '',
             '## Definitions', '',
             '* speed [BL/cyc]: net displacement of the rigid body along the initial heading '
             '(horizontal direction of its x axis at the start of the first counted cycle), '
             'divided by the body length and by the number of whole cycles counted.',
             '* whole cycles: cut by the wave phase on gait_phase (cycle_index x 2 pi + '
             'wave_phase passing 2 pi k); only commanded cycles whose both ends are in the '
             'data and the pose stream count (no ramp-out, no partial cycle).',
             '* ' + RATIO_DEFINITION,
             '* climbing probability: successes / trials with an outcome.',
             '* statistics: ' + STATISTICS_DEFINITION,
             '* only measurements count: pose samples that are not a number, or that jump '
             'further than the robot can move (a spike), are removed and counted; a jump that '
             'persists, too many removed samples and a twin that fell behind real time exclude '
             'the trial; servos that did not follow the commands flag it (see "What was '
             'rejected").',
             '', '## Points', '',
             'Parameters are read from each bag (the gait_generator parameter snapshot and '
             '/parameter_events at the start of the first counted cycle), not from the '
             'protocol file; a/b means trials of the point ran with different values.', '']
    if split:
        pooled = [k for k in split if k in pool]
        lines.append('Settings are split by every parameter that differs between the bags: '
                     + ', '.join(f'{k} ({"/".join(_short(v) for v in values)})'
                                 for k, values in split.items() if k not in pool) + '.'
                     + (f' Pooled on purpose (--pool): {", ".join(pooled)}.' if pooled else ''))
        lines.append('')
    lines += ['| experiment | setting (as run) | n | speed [BL/cyc] mean +- SD | 95 % CI | '
              'm/cyc | climbing (Wilson 95 % CI) | parameters as run |',
              '|---|---|---|---|---|---|---|---|']
    for s in summaries:
        success, count = s.outcomes
        low, high = s.probability_interval
        climbing = (f'{success}/{count} = {s.probability:.2f} [{low:.2f}, {high:.2f}]'
                    if count else '')
        d = s.description
        speed = (f'{d.mean:.4f} +- {d.sd:.4f}' if s.n > 1 else f'{d.mean:.4f}' if s.n else '')
        interval = f'[{d.ci_low:.4f}, {d.ci_high:.4f}]' if math.isfinite(d.ci_low) else ''
        per_cycle = f'{s.displacement_per_cycle_mean:.4f}' if s.n else ''
        setting = ', '.join(f'{k}={_short(v)}' for k, v in s.key)
        lines.append(f'| {s.experiment} | {setting} | {s.n} | {speed} | {interval} | '
                     f'{per_cycle} | {climbing} | {_params_text(s.params)} |')
    if ratios:
        lines += ['', '## Peristalsis against none', '', RATIO_DEFINITION,
                  "Test: Welch's unequal-variance t-test of the speeds (two-sided), effect "
                  "size Hedges' g.", '',
                  '| experiment | A_vert [deg] | delta_l [m] | D_p [BL/cyc] | D_np [BL/cyc] | '
                  'ratio [-] | bootstrap 95 % CI | BL/cyc per cm | Welch t (df) | p | '
                  "Hedges' g |", '|---|---|---|---|---|---|---|---|---|---|---|']
        for r in ratios:
            low, high = r.ratio_interval
            test = r.welch
            interval = f'[{low:.3f}, {high:.3f}]' if math.isfinite(low) else ''
            t_text = f'{test.t:.2f} ({test.df:.1f})' if math.isfinite(test.t) else ''
            lines.append(f'| {r.experiment} | {r.a_vert_deg:g} | {r.delta_l:g} | '
                         f'{r.with_peristalsis.speed_mean:.4f} | {r.without.speed_mean:.4f} | '
                         f'{r.ratio:.3f} | {interval} | {r.ratio_per_cm:.4f} | {t_text} | '
                         f'{_p_text(test.p)} | {_fmt(test.hedges_g, ".2f")} |')
    changed = [r for r in used if r.changed]
    if changed:
        lines += ['', '## Parameters changed during a trial', '']
        lines += [f'* {r.bag}: {", ".join(r.changed)}' for r in changed]
    lines += _rejected_lines(results)
    noted = [r for r in results if r.notes]
    if noted:
        lines += ['', '## Notes', '']
        lines += [f'* {r.bag}: {"; ".join(r.notes)}' for r in noted]
    if figures or figures_note:
        lines += ['', '## Figures', '']
        lines += [figures_note] if figures_note else []
        lines += [f'![{p.stem}]({p.name})' for p in figures]
        if figures:
            lines += ['', 'Error bars: 95 % intervals (t for speeds, Wilson for climbing '
                      'probabilities, bootstrap for the ratio).']
    return '\n'.join(lines) + '\n'


def _rejected_lines(results: Sequence[TrialResult]) -> List[str]:
    """Return the report section on what was removed from the data and what was left out."""
    lines = ['', '## What was rejected and why', '']
    cleaned = [r for r in results if r.pose_check is not None and (
        r.pose_check.removed or r.pose_check.dropouts)]
    if cleaned:
        lines += ['Pose samples removed (the rest of the trial counts unless it is left out '
                  'below):', '']
        for r in cleaned:
            start = r.motion.start_time if r.motion else 0.0
            lines.append(f'* {r.bag}: {r.pose_check.removed} of {r.pose_check.samples} '
                         f'samples: {r.pose_check.summary(start)}')
        lines.append('')
    tracked = [r for r in results if r.tracking is not None and r.tracking.rms]
    if tracked:
        lines += ['Servo tracking over the counted cycles (RMS of joint_states - '
                  'joint_targets, the worst joint):', '',
                  '| bag | pitch [rad] | length [m] | samples | followed |',
                  '|---|---|---|---|---|']
        for r in tracked:
            lines.append(f'| {r.bag} | {_fmt(r.tracking.worst_pitch_rad)} | '
                         f'{_fmt(r.tracking.worst_length_m, ".5f")} | {r.tracking.samples} | '
                         f'{"no" if r.tracking.not_following else "yes"} |')
        lines.append('')
    flagged = [r for r in results if r.flags and not r.excluded]
    if flagged:
        lines += ['Flagged (counted, but look at them):', '']
        lines += [f'* {r.bag}: {"; ".join(r.flags)}' for r in flagged]
        lines.append('')
    paced = [r for r in results if math.isfinite(r.real_time_factor[0])]
    if paced:
        lines += ["Twin's real-time factor over the counted cycles: "
                  + ', '.join(f'{Path(r.bag).name} {r.real_time_factor[0]:.3f}' for r in paced),
                  '']
    left = [r for r in results if r.excluded]
    lines.append('Trials left out:')
    lines.append('')
    if left:
        lines += ['| bag | trial | reason |', '|---|---|---|']
        lines += [f'| {r.bag} | {r.record.get("trial_index", "?")} | {r.excluded} |'
                  for r in left]
    else:
        lines.append('None.')
    return lines


FIGURES_MISSING = ('figures skipped: matplotlib is not installed (pip install matplotlib, or '
                   'sudo apt install python3-matplotlib)')


def matplotlib_available() -> bool:
    """Tell whether matplotlib can be imported (figures need it; the rest does not)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def write_outputs(results: Sequence[TrialResult], out_dir, *, figures: bool = True,
                  pool: Sequence[str] = ()) -> Dict[str, Any]:
    """
    Write trials.csv, summary.csv, their Table Schemas, the figures and report.md.

    Returns what was written; ``figures_note`` says why there are no figures if matplotlib
    is missing (the rest is written all the same).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries = summarize(results, pool=pool)
    ratios = peristalsis_ratios(summaries)
    write_csv(out_dir / 'trials.csv', TRIAL_COLUMNS, trial_rows(results))
    write_csv(out_dir / 'summary.csv', SUMMARY_COLUMNS, summary_rows(summaries, ratios))
    schemas = write_schemas(out_dir)
    note = ''
    pngs: List[Path] = []
    if figures and not matplotlib_available():
        note = FIGURES_MISSING
    elif figures:
        pngs = make_figures(summaries, ratios, results, out_dir)
    (out_dir / 'report.md').write_text(
        report_text(results, summaries, ratios, pngs, pool=pool, figures_note=note),
        encoding='utf-8')
    return {'summaries': summaries, 'ratios': ratios, 'figures': pngs, 'schemas': schemas,
            'figures_note': note}
