"""
What counts as a measurement: checks of the pose stream, servo tracking and the twin's pace.

Before a speed is computed, the pose samples of the analysed window (the counted cycles, and
``max_gap`` on either side) are checked against what the robot can physically do
(:func:`check_pose`):

* a sample whose position or orientation is not a number (NaN, inf, a zero quaternion) is
  removed and counted;
* the stream is cut into *runs* wherever one sample is further from the one before than the
  robot can move in the time between them: ``max_speed`` x dt + ``jitter`` in position, and
  ``max_turn_rate`` x dt + ``jitter_rad`` in orientation (the angle of the rotation between
  the two quaternions, so q and -q are the same orientation);
* a run shorter than ``max_spike`` [s] is a *spike* (a swapped marker, a lost rigid body
  that came back): its samples are removed and counted, if the runs on either side agree with
  each other (the bound again, over the time between them);
* two long runs that do not agree are a *persistent jump* (a re-assigned marker, a body that
  Motive re-fitted upside down, an orientation flip): the trial is excluded, with the size and
  the time of the jump;
* more than ``max_removed`` of the window's samples removed excludes the trial;
* dropouts (no sample for longer than ``max_gap``) are counted and reported; a cycle boundary
  inside one is not used (see :func:`periwave_ros.core.analysis.trial_motion`).

Defaults come from the gait and the body (:meth:`PoseBounds.resolved`): the fastest plausible
body speed is the larger of ``SPEED_BOUND_BL_PER_CYCLE`` body lengths per cycle at the trial's
frequency (the paper's fastest gait does 0.25 BL/cyc) and ``FALL_SPEED_M_S`` (a body falling
off the paper's 12 cm step reaches sqrt(2 g h) = 1.5 m/s); the turn rate bound is the larger of
``TURN_BOUND_REV_PER_CYCLE`` turns per cycle and ``TURN_RATE_FLOOR_RAD_S``.

:func:`tracking_quality` compares ``joint_targets`` with ``joint_states`` (RMS and largest
error per joint over the window); :func:`real_time_factor` reads the twin's
``twin/real_time_factor``. Nothing here imports rclpy.
"""

from dataclasses import dataclass, field, replace
import math
from typing import Dict, List, Optional, Tuple

import numpy as np
from periwave_ros.core.mocap import PoseTrack

SPEED_BOUND_BL_PER_CYCLE = 4.0   # BL/cyc: 16 x the paper's fastest gait
FALL_SPEED_M_S = 2.0             # m/s: above a fall from the 12 cm step (1.5 m/s)
TURN_BOUND_REV_PER_CYCLE = 1.0   # turns per cycle
TURN_RATE_FLOOR_RAD_S = math.pi  # rad/s: half a turn per second
DEFAULT_JITTER_M = 0.02          # m: far above motion-capture noise (< 1 mm), below a swap
DEFAULT_JITTER_RAD = math.pi / 2  # rad: a flip; the twin's head turns up to 56 deg a step
DEFAULT_MAX_SPIKE_S = 0.1        # s: a run of samples shorter than this is a spike
DEFAULT_MAX_REMOVED = 0.05       # fraction of the window's pose samples
DEFAULT_MAX_TRACKING_ERROR_RAD = 0.1   # RMS pitch error [rad] (5.7 degrees)
DEFAULT_MAX_TRACKING_ERROR_M = 0.005   # RMS length error [m]
DEFAULT_MIN_REAL_TIME_FACTOR = 0.95    # the twin's simulated / wall time


@dataclass(frozen=True)
class PoseBounds:
    """Bounds of the pose check; None means 'derive from the gait and the body'."""

    max_speed: Optional[float] = None          # m/s
    max_turn_rate: Optional[float] = None      # rad/s
    jitter: float = DEFAULT_JITTER_M           # m
    jitter_rad: float = DEFAULT_JITTER_RAD     # rad
    max_spike: float = DEFAULT_MAX_SPIKE_S     # s
    max_removed: float = DEFAULT_MAX_REMOVED   # fraction, [0, 1]
    max_gap: float = 0.25                      # s

    def resolved(self, body_length: float, frequency: Optional[float]) -> 'PoseBounds':
        """Return the bounds with the speed and turn-rate defaults filled in for one trial."""
        f = frequency if frequency is not None and frequency > 0 else 0.0
        speed = self.max_speed
        if speed is None:
            speed = max(SPEED_BOUND_BL_PER_CYCLE * body_length * f, FALL_SPEED_M_S)
        turn = self.max_turn_rate
        if turn is None:
            turn = max(TURN_BOUND_REV_PER_CYCLE * 2.0 * math.pi * f, TURN_RATE_FLOOR_RAD_S)
        return replace(self, max_speed=speed, max_turn_rate=turn)


def check_bound(option: str, value: Optional[float], unit: str, *, zero_ok: bool,
                upper: Optional[float] = None) -> str:
    """Return '' if ``value`` is a usable bound, otherwise a one-line reason naming it."""
    if value is None:
        return ''
    unit = f' {unit}' if unit else ''
    if not math.isfinite(value):
        return f'{option} = {value}: must be a finite number'
    if value < 0.0 or (value == 0.0 and not zero_ok):
        return f'{option} = {value:g}: must be {"at least" if zero_ok else "above"} 0{unit}'
    if upper is not None and value > upper:
        return f'{option} = {value:g}: must be at most {upper:g}{unit}'
    return ''


@dataclass
class PoseCheck:
    """What the pose check found in one trial's window, and the track that is left."""

    track: PoseTrack
    samples: int = 0                     # pose samples in the window (before removal)
    not_a_number: int = 0                # removed: NaN/inf position or orientation
    spikes: List[Tuple[float, int, float]] = field(default_factory=list)  # t, samples, m
    dropouts: List[Tuple[float, float]] = field(default_factory=list)     # t, duration [s]
    excluded: str = ''
    bounds: Optional[PoseBounds] = None

    @property
    def removed(self) -> int:
        """Count the samples removed: spikes and not-a-number."""
        return self.not_a_number + sum(n for _, n, _ in self.spikes)

    def summary(self, t0: float = 0.0) -> str:
        """Return a one-line account of what was removed and found (times from ``t0``)."""
        parts = []
        if self.not_a_number:
            parts.append(f'{self.not_a_number} not-a-number sample(s) removed')
        for t, n, size in self.spikes:
            parts.append(f'spike of {n} sample(s), {size:.3g} m off, at {t - t0:+.2f} s removed')
        if self.dropouts:
            longest = max(d for _, d in self.dropouts)
            parts.append(f'{len(self.dropouts)} dropout(s) longer than '
                         f'{self.bounds.max_gap:g} s (longest {longest:.2f} s)')
        return '; '.join(parts)


def _angles(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Return the rotation angle [rad] between quaternions, row by row (xyzw, any norm)."""
    a = q_a / np.linalg.norm(q_a, axis=-1, keepdims=True)
    b = q_b / np.linalg.norm(q_b, axis=-1, keepdims=True)
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return 2.0 * np.arccos(dot)


def _agree(track: PoseTrack, i: int, j: int, bounds: PoseBounds) -> Tuple[bool, float, float]:
    """Tell whether samples i and j are a motion the robot can make; return the sizes too."""
    dt = abs(track.t[j] - track.t[i])
    distance = float(np.linalg.norm(track.position[j] - track.position[i]))
    angle = float(_angles(track.orientation[i], track.orientation[j]))
    ok = (distance <= bounds.max_speed * dt + bounds.jitter
          and angle <= bounds.max_turn_rate * dt + bounds.jitter_rad)
    return ok, distance, angle


def check_pose(track: PoseTrack, start: float, end: float, bounds: PoseBounds) -> PoseCheck:
    """
    Check the samples of ``track`` in [start - max_gap, end + max_gap] (see module docs).

    ``bounds`` must be resolved (:meth:`PoseBounds.resolved`). Returns the track with the
    removed samples taken out (samples outside the window are kept as they are).
    """
    low, high = start - bounds.max_gap, end + bounds.max_gap
    inside = (track.t >= low) & (track.t <= high)
    bad_times = track.invalid_t
    not_a_number = int(np.count_nonzero((bad_times >= low) & (bad_times <= high)))
    index = np.flatnonzero(inside)
    check = PoseCheck(track, samples=len(index) + not_a_number, not_a_number=not_a_number,
                      bounds=bounds)
    if len(index) == 0:
        return check
    t = track.t[index]
    for k in np.flatnonzero(np.diff(t) > bounds.max_gap):
        check.dropouts.append((float(t[k]), float(t[k + 1] - t[k])))
    # runs of samples that agree with the one before (vectorised: one pass over the pairs)
    dt = np.diff(t)
    step = np.linalg.norm(np.diff(track.position[index], axis=0), axis=1)
    turn = _angles(track.orientation[index[:-1]], track.orientation[index[1:]])
    breaks = np.flatnonzero((step > bounds.max_speed * dt + bounds.jitter)
                            | (turn > bounds.max_turn_rate * dt + bounds.jitter_rad)) + 1
    runs = [[int(i) for i in part] for part in np.split(index, breaks)]
    long_runs = [r for r in runs if track.t[r[-1]] - track.t[r[0]] >= bounds.max_spike]
    if not long_runs:
        check.excluded = (f'the pose stream never holds still for {bounds.max_spike:g} s '
                          f'(--max-spike) between jumps: {len(runs)} runs in '
                          f'{t[-1] - t[0]:.1f} s')
        return check
    # walk the runs: a run that agrees with the last sample kept is kept (a short run of good
    # samples between two spikes too); a short one that does not is a spike; a long one that
    # does not is a persistent jump. Before the first long run, its first sample is the
    # reference.
    removed: List[int] = []
    last: Optional[int] = None
    for run in runs:
        is_long = track.t[run[-1]] - track.t[run[0]] >= bounds.max_spike
        if last is None and is_long:
            last = run[-1]
            continue
        if last is None:
            ref, ok = long_runs[0][0], _agree(track, run[-1], long_runs[0][0], bounds)[0]
        else:
            ref = last
            ok, distance, angle = _agree(track, last, run[0], bounds)
            if not ok and is_long:
                check.excluded = (
                    f'persistent pose jump at {track.t[run[0]] - start:+.2f} s from the first '
                    f'cycle: {distance:.3g} m and {math.degrees(angle):.0f} deg in '
                    f'{track.t[run[0]] - track.t[last]:.3g} s, beyond '
                    f'{bounds.max_speed:.3g} m/s, {bounds.max_turn_rate:.3g} rad/s '
                    f'(--max-speed, --max-turn-rate) and not back within '
                    f'{bounds.max_spike:g} s (a re-assigned marker or rigid body?)')
                return check
        if ok:
            last = run[-1]
            continue
        size = max(float(np.linalg.norm(track.position[i] - track.position[ref])) for i in run)
        check.spikes.append((float(track.t[run[0]]), len(run), size))
        removed += run
    if check.samples and check.removed / check.samples > bounds.max_removed:
        check.excluded = (f'{check.removed} of {check.samples} pose samples '
                          f'({100.0 * check.removed / check.samples:.1f} %) removed as '
                          f'spikes or not-a-number, above --max-removed '
                          f'{100.0 * bounds.max_removed:g} %')
    if removed:
        keep = np.ones(len(track), dtype=bool)
        keep[removed] = False
        check.track = PoseTrack(track.t[keep], track.position[keep], track.orientation[keep],
                                track.source, track.invalid_t)
    return check


# -- servo tracking ---------------------------------------------------------------------------

@dataclass
class TrackingQuality:
    """joint_targets vs joint_states over a window: per joint RMS and largest error."""

    rms: Dict[str, float] = field(default_factory=dict)     # joint -> rad or m
    peak: Dict[str, float] = field(default_factory=dict)
    samples: int = 0
    not_following: List[str] = field(default_factory=list)  # 'joint2_pitch 0.21 rad > 0.1'

    @property
    def worst_pitch_rad(self) -> float:
        """Return the largest RMS pitch error [rad] (NaN if none)."""
        values = [v for k, v in self.rms.items() if k.endswith('_pitch')]
        return max(values) if values else math.nan

    @property
    def worst_length_m(self) -> float:
        """Return the largest RMS length error [m] (NaN if none)."""
        values = [v for k, v in self.rms.items() if k.endswith('_length')]
        return max(values) if values else math.nan


def tracking_quality(targets: Dict[str, np.ndarray], states: Dict[str, np.ndarray],
                     start: float, end: float, *,
                     max_pitch_rad: float = DEFAULT_MAX_TRACKING_ERROR_RAD,
                     max_length_m: float = DEFAULT_MAX_TRACKING_ERROR_M,
                     clock: str = 'stamp') -> TrackingQuality:
    """
    Compare measured with commanded joints in [start, end] (tables of ``to_arrays``).

    The commanded value is interpolated at each measured sample's time. A joint whose RMS error
    is above ``max_pitch_rad`` (``*_pitch``) or ``max_length_m`` (``*_length``) did not follow.
    """
    def times(table):
        return table['t'] if clock == 'stamp' else table['log_time'].astype(np.float64) / 1e9

    quality = TrackingQuality()
    t_cmd, t_meas = times(targets), times(states)
    window = (t_meas >= start) & (t_meas <= end)
    quality.samples = int(np.count_nonzero(window))
    if quality.samples == 0 or len(t_cmd) < 2:
        return quality
    order = np.argsort(t_cmd, kind='stable')
    for column in states:
        if not column.endswith('.position') or column not in targets:
            continue
        joint = column[:-len('.position')]
        measured = states[column][window]
        commanded = np.interp(t_meas[window], t_cmd[order], targets[column][order])
        error = measured - commanded
        error = error[np.isfinite(error)]
        if not len(error):
            continue
        quality.rms[joint] = float(np.sqrt(np.mean(error ** 2)))
        quality.peak[joint] = float(np.max(np.abs(error)))
        bound, unit = ((max_pitch_rad, 'rad') if joint.endswith('_pitch') else
                       (max_length_m, 'm') if joint.endswith('_length') else (None, ''))
        if bound is not None and quality.rms[joint] > bound:
            quality.not_following.append(f'{joint} RMS {quality.rms[joint]:.3g} {unit} > '
                                         f'{bound:g} {unit}')
    return quality


# -- the twin's pace ---------------------------------------------------------------------------

def real_time_factor(table: Dict[str, np.ndarray], start: float, end: float, *,
                     clock: str = 'stamp') -> Tuple[float, float]:
    """
    Return (mean, lowest) of the twin's real-time factor in [start, end] (NaN if no sample).

    ``table``: ``twin/real_time_factor`` (std_msgs/Float64, no header: its ``t`` is the log
    time either way).
    """
    t = table['t'] if clock == 'stamp' else table['log_time'].astype(np.float64) / 1e9
    values = table['data'][(t >= start) & (t <= end)]
    values = values[np.isfinite(values)]
    if not len(values):
        return math.nan, math.nan
    return float(values.mean()), float(values.min())
