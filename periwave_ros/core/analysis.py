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
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from periwave_ros.core import mocap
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
        """Return the requested setting of the trial record."""
        try:
            return json.loads(self.record.get('setting', '{}'))
        except ValueError:
            return {}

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


def analyze_bag(path, *, clock: str = 'stamp', max_gap: float = DEFAULT_MAX_GAP,
                tracks: Sequence[PoseTrack] = (),
                body_length: Optional[float] = None) -> TrialResult:
    """
    Analyse one trial bag; never raises for a bad trial (it comes back ``excluded``).

    ``tracks``: poses from outside the bag (Motive CSV); used when the bag has none.
    """
    path = Path(path)
    try:
        with open_bag(path) as reader:
            empty = reader.empty
            record = dict(reader.metadata().get(TRIAL_METADATA_NAME, {}))
            clean = reader.has_metadata_yaml and not reader.truncated
            topics = reader.topics()
    except BagError as error:
        return TrialResult(str(path), {}, {}, excluded=f'unreadable bag: {error}')
    length = body_length or _float(record.get('body_length'), DEFAULT_BODY_LENGTH)
    result = TrialResult(str(path), record, {}, body_length=length)
    changes = parameter_timeline(path)
    phase_topic = next((name for name, info in topics.items()
                        if name.rstrip('/').endswith('gait_phase')
                        and info.type_name == 'sensor_msgs/msg/JointState'), None)
    if empty:
        result.excluded = 'empty bag (0-byte file: nothing was ever recorded)'
    elif record.get('status') == 'aborted':
        result.excluded = f'aborted: {record.get("abort_reason") or "no reason given"}'
    elif not record:
        result.excluded = 'no trial record (not a trial_runner bag)'
    elif not clean:
        result.excluded = 'the bag did not close cleanly (no metadata.yaml or truncated)'
    elif phase_topic is None:
        result.excluded = 'no gait_phase in the bag'
    if phase_topic is None:
        result.params, _ = parameters_at(changes, GAIT_NODE, 2 ** 62)
        return result
    wanted_pose = record.get('mocap_topic') or '/mocap/pose'
    pose_topic = wanted_pose if wanted_pose in topics else next(
        (n for n, i in topics.items() if i.type_name == 'geometry_msgs/msg/PoseStamped'), None)
    tables = to_arrays(path, [phase_topic] + ([pose_topic] if pose_topic else []))
    phase = tables[phase_topic]
    t = phase['t'] if clock == 'stamp' else phase['log_time'].astype(np.float64) / 1e9
    try:
        boundaries = cycle_boundaries(t, phase['cycle_index.position'],
                                      phase['wave_phase.position'], phase['envelope.position'],
                                      phase['wave_phase.velocity'])
    except (AnalysisError, KeyError) as error:
        result.params, _ = parameters_at(changes, GAIT_NODE, 2 ** 62)
        result.excluded = result.excluded or f'gait_phase: {error}'
        return result
    start_log = _log_time_at(phase, t, boundaries[0])
    result.params, end = parameters_at(changes, GAIT_NODE, start_log)
    end_log = _log_time_at(phase, t, boundaries[-1])
    result.changed = sorted(
        c.name for c in {c.name: c for c in changes if c.node == GAIT_NODE
                         and start_log < c.log_time_ns <= end_log and c.source == 'changed'
                         and c.name in REPORTED}.values())
    cycles = int(result.params.get('cycles') or _float(record.get('cycles'), 0))
    track = None
    if pose_topic is not None:
        track = mocap.from_columns(tables[pose_topic], clock=clock, source=pose_topic)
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
    try:
        result.motion = trial_motion(boundaries, cycles, track, max_gap=max_gap)
    except (AnalysisError, MocapError) as error:
        result.excluded = result.excluded or str(error)
    if result.outcome_required and result.outcome not in ('success', 'failure') \
            and not result.excluded:
        result.excluded = 'no outcome recorded (the protocol asks for success/failure)'
    return result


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

    def _speeds(self) -> np.ndarray:
        return np.array([t.speed for t in self.trials if t.motion is not None])

    @property
    def speed_mean(self) -> float:
        """Return the mean speed [BL/cyc]."""
        values = self._speeds()
        return float(values.mean()) if len(values) else math.nan

    @property
    def speed_std(self) -> float:
        """Return the sample standard deviation of the speed [BL/cyc] (NaN for n < 2)."""
        values = self._speeds()
        return float(values.std(ddof=1)) if len(values) > 1 else math.nan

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

    def value(self, name: str) -> Any:
        """Return one setting value as run (None if not a key)."""
        return dict(self.key).get(name)


def _round(value: Any) -> Any:
    return float(f'{value:.6g}') if isinstance(value, float) else value


def summarize(results: Sequence[TrialResult]) -> List[SettingSummary]:
    """Group the trials that are not left out by experiment and setting (values as run)."""
    groups: Dict[Tuple[str, Tuple], List[TrialResult]] = {}
    for result in results:
        if result.excluded:
            continue
        keys = sorted(result.setting) or ['a_vert_deg', 'delta_l', 'phi']
        key = tuple((k, _round(result.params.get(k, result.setting.get(k)))) for k in keys)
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
    """The peristalsis ratio at one A_vert (and the other shared parameters)."""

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


def peristalsis_ratios(summaries: Sequence[SettingSummary]) -> List[Ratio]:
    """Pair settings with delta_l > 0 and delta_l = 0 that share every other grid value."""
    ratios = []
    for with_p in summaries:
        delta_l = with_p.value('delta_l')
        if not delta_l or with_p.value('a_vert_deg') is None:
            continue
        others = tuple((k, v) for k, v in with_p.key if k != 'delta_l')
        for without in summaries:
            if without.experiment == with_p.experiment and without.value('delta_l') == 0.0 \
                    and tuple((k, v) for k, v in without.key if k != 'delta_l') == others:
                ratios.append(Ratio(with_p.experiment, with_p.value('a_vert_deg'), delta_l,
                                    with_p, without))
    return ratios


# -- outputs --------------------------------------------------------------------------------

TRIAL_COLUMNS = ('bag', 'protocol', 'experiment', 'trial_index', 'repeat', 'setting', 'status',
                 'outcome', 'a_vert_deg', 'delta_l', 'phi', 'k', 'frequency', 'l_ext', 'cycles',
                 'cycles_counted', 'first_cycle', 'displacement_m', 'speed_bl_per_cycle',
                 'displacement_per_cycle_m', 'per_cycle_displacement_m', 'heading_x',
                 'heading_y', 'changed_mid_trial', 'excluded')


def trial_rows(results: Sequence[TrialResult]) -> List[Dict[str, Any]]:
    """Return one row per trial (trials.csv)."""
    rows = []
    for r in results:
        m = r.motion
        rows.append({
            'bag': r.bag, 'protocol': r.protocol, 'experiment': r.experiment,
            'trial_index': r.record.get('trial_index', ''), 'repeat': r.record.get('repeat', ''),
            'setting': r.record.get('setting', ''), 'status': r.record.get('status', ''),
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
            'changed_mid_trial': ' '.join(r.changed), 'excluded': r.excluded})
    return rows


SUMMARY_COLUMNS = ('experiment', 'a_vert_deg', 'delta_l', 'phi', 'setting', 'n',
                   'speed_mean_bl_per_cycle', 'speed_std_bl_per_cycle',
                   'displacement_per_cycle_mean_m', 'displacement_per_cycle_std_m',
                   'successes', 'outcomes', 'climbing_probability', 'peristalsis_ratio',
                   'peristalsis_ratio_se', 'peristalsis_ratio_per_cm', 'parameters_as_run')


def summary_rows(summaries: Sequence[SettingSummary],
                 ratios: Sequence[Ratio]) -> List[Dict[str, Any]]:
    """Return one row per setting (summary.csv); the ratio sits on the delta_l > 0 row."""
    by_setting = {id(r.with_peristalsis): r for r in ratios}
    rows = []
    for s in summaries:
        success, count = s.outcomes
        ratio = by_setting.get(id(s))
        rows.append({
            'experiment': s.experiment,
            'a_vert_deg': _cell(s.value('a_vert_deg')), 'delta_l': _cell(s.value('delta_l')),
            'phi': _cell(s.value('phi')),
            'setting': json.dumps(dict(s.key), sort_keys=True), 'n': s.n,
            'speed_mean_bl_per_cycle': _cell(s.speed_mean),
            'speed_std_bl_per_cycle': _cell(s.speed_std),
            'displacement_per_cycle_mean_m': _cell(s.displacement_per_cycle_mean),
            'displacement_per_cycle_std_m': _cell(s.displacement_per_cycle_std),
            'successes': success if count else '', 'outcomes': count if count else '',
            'climbing_probability': _cell(s.probability if count else None),
            'peristalsis_ratio': _cell(ratio.ratio if ratio else None),
            'peristalsis_ratio_se': _cell(ratio.ratio_se if ratio else None),
            'peristalsis_ratio_per_cm': _cell(ratio.ratio_per_cm if ratio else None),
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


def write_csv(path: Path, columns: Sequence[str], rows: Sequence[Dict[str, Any]],
              comment: str = '') -> None:
    """Write rows with a header (and ``# comment`` lines before it)."""
    with open(path, 'w', newline='', encoding='utf-8') as handle:
        for line in comment.splitlines():
            handle.write(f'# {line}\n')
        writer = csv.DictWriter(handle, fieldnames=list(columns))
        writer.writeheader()
        for row in rows:
            writer.writerow(row)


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


def _std_or_zero(value: float) -> float:
    return 0.0 if math.isnan(value) else value


def _phase_figure(figures: _Figures, phased: List[SettingSummary], prefix: str) -> None:
    phased.sort(key=lambda s: s.value('phi'))
    fig, ax = figures.axes()
    ax.errorbar([s.value('phi') / math.pi for s in phased], [s.speed_mean for s in phased],
                yerr=[_std_or_zero(s.speed_std) for s in phased], fmt='o-', capsize=3)
    ax.set_xlabel('phi [pi rad]')
    ax.set_ylabel('speed [BL/cyc]')
    _from_zero(ax)
    figures.save(fig, ax, prefix + 'speed_vs_phi.png', 'Speed vs phase offset (Fig. 4A form)')


def _climbing_figure(figures: _Figures, series, prefix: str) -> None:
    fig, ax = figures.axes()
    for label, items in series:
        items = [s for s in items if s.outcomes[1]]
        ax.plot([s.value('a_vert_deg') for s in items], [s.probability for s in items], 'o-',
                label=label)
    ax.set_xlabel('A_vert [deg]')
    ax.set_ylabel('climbing probability')
    ax.set_ylim(-0.05, 1.05)
    figures.save(fig, ax, prefix + 'probability_vs_amplitude.png',
                 'Climbing probability (Fig. 6C form)', legend=True)


def _amplitude_figures(figures: _Figures, series, ratios: Sequence[Ratio], experiment: str,
                       prefix: str) -> None:
    traversal = experiment == 'traversal'
    fig, ax = figures.axes()
    for label, items in series:
        items = [s for s in items if s.n]
        ax.errorbar([s.value('a_vert_deg') for s in items], [s.speed_mean for s in items],
                    yerr=[_std_or_zero(s.speed_std) for s in items], fmt='o-', capsize=3,
                    label=label)
    ax.set_xlabel('A_vert [deg]')
    ax.set_ylabel('speed [BL/cyc]')
    _from_zero(ax)
    figures.save(fig, ax, prefix + 'speed_vs_amplitude.png',
                 'Traversal speed on rugose terrain (Fig. 7A.1 form)' if traversal
                 else 'Speed vs A_vert (Fig. 5A.1 form)', legend=True)
    mine = sorted((r for r in ratios if r.experiment == experiment), key=lambda r: r.a_vert_deg)
    if not mine:
        return
    fig, ax = figures.axes()
    ax.errorbar([r.a_vert_deg for r in mine], [r.ratio for r in mine],
                yerr=[_std_or_zero(r.ratio_se) for r in mine], fmt='s-', capsize=3)
    ax.axhline(1.0, color='grey', lw=0.8, ls='--')
    ax.set_xlabel('A_vert [deg]')
    ax.set_ylabel('peristalsis ratio [-]')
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


def report_text(results: Sequence[TrialResult], summaries: Sequence[SettingSummary],
                ratios: Sequence[Ratio], figures: Sequence[Path]) -> str:
    """Return the Markdown report: definitions, each point with its parameters, left-out trials."""
    used = [r for r in results if not r.excluded]
    left = [r for r in results if r.excluded]
    protocols = sorted({r.protocol for r in results if r.protocol})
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
             '* mean +- sample standard deviation (n - 1) over the trials of a setting; n = '
             'number of trials.', '',
             '## Points', '',
             'Parameters are read from each bag (the gait_generator parameter snapshot and '
             '/parameter_events at the start of the first counted cycle), not from the '
             'protocol file; a/b means trials of the point ran with different values.', '',
             '| experiment | setting (as run) | n | speed [BL/cyc] | m/cyc | climbing | '
             'parameters as run |', '|---|---|---|---|---|---|---|']
    for s in summaries:
        success, count = s.outcomes
        climbing = f'{success}/{count} = {s.probability:.2f}' if count else ''
        speed = (f'{s.speed_mean:.4f} +- {s.speed_std:.4f}' if s.n > 1 else
                 f'{s.speed_mean:.4f}' if s.n else '')
        per_cycle = f'{s.displacement_per_cycle_mean:.4f}' if s.n else ''
        setting = ', '.join(f'{k}={_short(v)}' for k, v in s.key)
        lines.append(f'| {s.experiment} | {setting} | {s.n} | {speed} | {per_cycle} | '
                     f'{climbing} | {_params_text(s.params)} |')
    if ratios:
        lines += ['', '## Peristalsis ratio', '', RATIO_DEFINITION, '',
                  '| experiment | A_vert [deg] | delta_l [m] | D_p [BL/cyc] | D_np [BL/cyc] | '
                  'ratio [-] | standard error | BL/cyc per cm |',
                  '|---|---|---|---|---|---|---|---|']
        for r in ratios:
            lines.append(f'| {r.experiment} | {r.a_vert_deg:g} | {r.delta_l:g} | '
                         f'{r.with_peristalsis.speed_mean:.4f} | {r.without.speed_mean:.4f} | '
                         f'{r.ratio:.3f} | {r.ratio_se:.3f} | {r.ratio_per_cm:.4f} |')
    changed = [r for r in used if r.changed]
    if changed:
        lines += ['', '## Parameters changed during a trial', '']
        lines += [f'* {r.bag}: {", ".join(r.changed)}' for r in changed]
    lines += ['', '## Trials left out', '']
    if left:
        lines += ['| bag | trial | reason |', '|---|---|---|']
        lines += [f'| {r.bag} | {r.record.get("trial_index", "?")} | {r.excluded} |'
                  for r in left]
    else:
        lines.append('None.')
    if figures:
        lines += ['', '## Figures', '']
        lines += [f'![{p.stem}]({p.name})' for p in figures]
    return '\n'.join(lines) + '\n'


def write_outputs(results: Sequence[TrialResult], out_dir, *,
                  figures: bool = True) -> Dict[str, Any]:
    """Write trials.csv, summary.csv, the figures and report.md; return what was written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries = summarize(results)
    ratios = peristalsis_ratios(summaries)
    write_csv(out_dir / 'trials.csv', TRIAL_COLUMNS, trial_rows(results),
              'one row per trial bag; speed in body lengths per whole cycle (BL/cyc), '
              'displacement along the initial heading [m]')
    write_csv(out_dir / 'summary.csv', SUMMARY_COLUMNS, summary_rows(summaries, ratios),
              'one row per setting: mean and sample std over n trials\n' + RATIO_DEFINITION)
    pngs = make_figures(summaries, ratios, results, out_dir) if figures else []
    (out_dir / 'report.md').write_text(report_text(results, summaries, ratios, pngs),
                                       encoding='utf-8')
    return {'summaries': summaries, 'ratios': ratios, 'figures': pngs}
