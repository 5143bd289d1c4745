"""
Is a wave feasible on the robot? Evaluate a parameter set over a whole cycle.

Checks, for every joint over one steady cycle: pitch within the joint limit (paper: +-90 deg),
peristaltic length within the joint's travel, the pose on the straight pose's side of the fold
of Eq. 3 (past it two poses share one pair of cords and the joint is not controlled), no cord
shorter than its minimum, and the peak pulley speed within the servo's speed limit. Each
broken bound is reported with the value that breaks it, where it happens and the bound itself.

The start, stop and resume ramps are checked too (:func:`check_ramp`): the envelope's raised
cosine adds its own rate to every joint, so a short ramp can ask for more pulley speed than the
wave itself.

The generator sets its own speeds from these checks (:class:`Adapter`): a ramp lasts
``ramp_time`` or the shortest the wave allows, whichever is longer (:func:`ramp_duration`), and
a live change slews at the fastest fraction of the ``*_rate_max`` that keeps every pulley
within its bound along the whole way (:func:`plan_slew`). What no speed can fix (a pose out of
bounds on the way, a wave on the way too fast by itself) is refused.
"""

from dataclasses import dataclass, field, replace
from functools import lru_cache
import math
from typing import List, Optional, Tuple

import numpy as np

from periwave_ros.core import control_table as ct
from periwave_ros.core.cables import cord_jacobian, cord_lengths, fold_determinant
from periwave_ros.core.cables import JointGeometry
from periwave_ros.core.gait import cycle_samples, evaluate, GaitSample, nearest_phase
from periwave_ros.core.gait import scaled_limits, slew_time, SlewLimits, SlewPlan, TWO_PI
from periwave_ros.core.gait import WaveParams

# 2XL430-W250 no-load speed at 11.1 V: 57 rpm (ROBOTIS e-manual), in rad/s
NO_LOAD_SPEED_11V1 = ct.NO_LOAD_SPEED_RAD_S


@dataclass(frozen=True)
class RobotLimits:
    """The physical bounds a gait must respect (SI units)."""

    pitch_limit: float = math.pi / 2        # |alpha| bound [rad]
    length_min: float = 0.005               # joint travel, shortest [m]
    length_max: float = 0.035               # joint travel, longest [m]
    cord_min: float = 0.030                 # shortest allowed cord [m]
    pulley_speed_max: float = 0.8 * NO_LOAD_SPEED_11V1  # [rad/s], margin below no-load
    pulley_radius: float = 0.005            # [m]


@dataclass(frozen=True)
class Violation:
    """One broken bound: which quantity, its worst value, where, and the bound."""

    parameter: str    # the limit's parameter name, e.g. 'max_pulley_speed'
    quantity: str     # what was evaluated, e.g. 'pulley speed'
    value: float
    bound: float
    unit: str
    where: str        # e.g. 'joint 2 upper cord'

    def __str__(self) -> str:
        relation = 'exceeds' if self.value > self.bound else 'is below'
        return (f'{self.quantity} {self.value:.4g} {self.unit} at {self.where} {relation} '
                f'{self.parameter} = {self.bound:.4g} {self.unit}')


def check_wave(params: WaveParams, geometry: JointGeometry, limits: RobotLimits,
               samples: int = 720, rates: Optional[WaveParams] = None) -> List[Violation]:
    """
    Return every bound the wave breaks over a cycle (empty list: feasible).

    ``rates``: the parameters' time derivatives while a live change slews them (the pulley
    speeds then include the slew); ``None`` for the steady wave.
    """
    return _check_samples(cycle_samples(params, samples, rates), geometry, limits)


def _check_samples(cyc: GaitSample, geometry: JointGeometry, limits: RobotLimits,
                   where: str = '') -> List[Violation]:
    """Check poses and rates shaped (samples, N); ``where`` is added to each place named."""
    found, jacobian = _check_poses(cyc.alpha, cyc.length, geometry, limits, where)
    if found:
        return found
    upper_dot, lower_dot = _cord_rates(jacobian, cyc.alpha_dot, cyc.length_dot)
    return _check_speeds(np.abs(upper_dot), np.abs(lower_dot), limits, where)


def _worst(values: np.ndarray, largest: bool):
    flat = int(np.argmax(values) if largest else np.argmin(values))
    _, joint = np.unravel_index(flat, values.shape)
    return float(values.flat[flat]), int(joint) + 1


def _check_poses(alpha: np.ndarray, length: np.ndarray, geometry: JointGeometry,
                 limits: RobotLimits, where: str):
    """
    Check the poses alone: pitch, joint travel, the fold of Eq. 3, the shortest cord.

    Returns (violations, the cord Jacobian at the poses for the rates; None if violated).
    """
    found: List[Violation] = []
    pitch, joint = _worst(np.abs(alpha), True)
    if pitch > limits.pitch_limit + 1e-12:
        found.append(Violation('pitch_limit_deg', 'pitch', math.degrees(pitch),
                               math.degrees(limits.pitch_limit), 'deg', f'joint {joint}{where}'))
    shortest, joint = _worst(length, False)
    if shortest < limits.length_min - 1e-12:
        found.append(Violation('joint_length_min', 'joint length', shortest,
                               limits.length_min, 'm', f'joint {joint}{where}'))
    longest, joint = _worst(length, True)
    if longest > limits.length_max + 1e-12:
        found.append(Violation('joint_length_max', 'joint length', longest,
                               limits.length_max, 'm', f'joint {joint}{where}'))
    if found:  # the cord formula is only meaningful on feasible poses
        return found, None
    jacobian = cord_jacobian(geometry, alpha, length)
    du_da, du_dl, dl_da, dl_dl = jacobian
    fold = du_da * dl_dl - du_dl * dl_da  # fold_determinant, from the Jacobian at hand
    if np.any(fold >= 0.0):
        flat = int(np.argmax(fold))
        _, joint = np.unravel_index(flat, fold.shape)
        at = float(length.flat[flat])
        found.append(Violation(
            'the fold pitch of Eq. 3 (two poses share one pair of cords past it)', 'pitch',
            math.degrees(abs(alpha.flat[flat])), fold_pitch(geometry, at), 'deg',
            f'joint {joint + 1} (l = {at:.4g} m){where}'))
        return found, None
    for name, cords in zip(('upper', 'lower'), cord_lengths(geometry, alpha, length)):
        cord, joint = _worst(cords, False)
        if cord < limits.cord_min - 1e-12:
            found.append(Violation('cord_length_min', 'cord length', cord, limits.cord_min,
                                   'm', f'joint {joint} {name} cord{where}'))
    return found, jacobian


def _cord_rates(jacobian, alpha_dot, length_dot):
    du_da, du_dl, dl_da, dl_dl = jacobian
    return du_da * alpha_dot + du_dl * length_dot, dl_da * alpha_dot + dl_dl * length_dot


def _check_speeds(upper_speed: np.ndarray, lower_speed: np.ndarray, limits: RobotLimits,
                  where: str) -> List[Violation]:
    """Check cord speeds [m/s, magnitudes] against the pulley speed bound."""
    found: List[Violation] = []
    for name, cord_speed in (('upper', upper_speed), ('lower', lower_speed)):
        speed, joint = _worst(cord_speed / limits.pulley_radius, True)
        if speed > limits.pulley_speed_max + 1e-12:
            found.append(Violation('max_pulley_speed', 'pulley speed', speed,
                                   limits.pulley_speed_max, 'rad/s',
                                   f'joint {joint} {name} cord{where}'))
    return found


def fold_pitch(geometry: JointGeometry, length: float) -> float:
    """Return the smallest |pitch| [deg] at which Eq. 3 folds for joint length ``length``."""
    pitches = np.radians(np.linspace(0.0, 90.0, 9001))
    fold = fold_determinant(geometry, pitches, np.full_like(pitches, length))
    past = np.flatnonzero(fold >= 0.0)
    return float(np.degrees(pitches[past[0]])) if past.size else 90.0


# envelope progress samples over one ramp (the raised cosine is smooth: 33 resolve the peak
# speed to 0.1 %, 17 to 0.5 %)
RAMP_PROGRESS_SAMPLES = 33
# along a live change's path every step is checked, so coarser: (phase, progress) samples
# that resolve the peak speed to 0.5 % and keep a parameter check well under the bridge's
# command_timeout (the check runs in the gait's executor, between two ticks)
RAMP_PATH_SAMPLES = (36, 17)


def _ramp_parts(params: WaveParams, samples: int, rates: Optional[WaveParams],
                progress_samples: int = RAMP_PROGRESS_SAMPLES):
    """
    Split what a ramp commands into the wave's part and the envelope's part per 1/ramp_time.

    Over a grid of envelope progress and wave phase: returns the poses, the velocities
    without the envelope's slope (the phase at full speed, and at zero speed as well while a
    live change slews: a resume speeds the phase up from zero with the slews running) and the
    velocities of the envelope's slope for ``ramp_time`` = 1 s. Everything is linear in the
    slope, so a ramp of ``ramp_time`` T commands ``wave + sign * slope / T`` (sign + ramping
    in or resuming, - ramping out).
    """
    progress = np.linspace(0.0, 1.0, progress_samples)
    theta = np.linspace(0.0, TWO_PI, samples, endpoint=False)
    grid_s, grid_theta = (a.reshape(-1, 1) for a in np.meshgrid(progress, theta))
    envelope = 0.5 - 0.5 * np.cos(np.pi * grid_s)
    slope = 0.5 * np.pi * np.sin(np.pi * grid_s)  # d envelope / dt at ramp_time = 1 s
    speeds = [TWO_PI * params.frequency] + ([0.0] if rates is not None else [])
    waves = [evaluate(params, grid_theta, envelope=envelope, theta_dot=speed, rates=rates)
             for speed in speeds]
    ramp = evaluate(params, grid_theta, envelope=envelope, theta_dot=0.0,
                    envelope_dot=slope)
    return waves, ramp


def check_ramp(params: WaveParams, ramp_time: float, geometry: JointGeometry,
               limits: RobotLimits, *, rates: Optional[WaveParams] = None,
               samples: int = 180,
               progress_samples: int = RAMP_PROGRESS_SAMPLES) -> List[Violation]:
    """
    Return every bound a start, stop or resume ramp of ``ramp_time`` breaks on this wave.

    The envelope rises (or falls) along a raised cosine over ``ramp_time``; every envelope
    value is checked at every wave phase, with the envelope's slope added in both
    directions. ``rates``: the slews of a live change in progress (see :func:`check_wave`).
    """
    if ramp_time <= 0.0:
        raise ValueError(f'ramp_time = {ramp_time} s: must be positive')
    where = f' during a {ramp_time:g} s start/stop ramp'
    waves, ramp = _ramp_parts(params, samples, rates, progress_samples)
    found, jacobian = _check_poses(waves[0].alpha, waves[0].length, geometry, limits, where)
    if found:
        return found
    # the envelope's slope adds to the wave's cord rates with either sign: the worst case of
    # |wave +- slope / T| is |wave| + |slope| / T
    slope_upper, slope_lower = _cord_rates(jacobian, ramp.alpha_dot, ramp.length_dot)
    worst_upper, worst_lower = 0.0, 0.0
    for wave in waves:
        upper, lower = _cord_rates(jacobian, wave.alpha_dot, wave.length_dot)
        worst_upper = np.maximum(worst_upper, np.abs(upper))
        worst_lower = np.maximum(worst_lower, np.abs(lower))
    return _check_speeds(worst_upper + np.abs(slope_upper) / ramp_time,
                         worst_lower + np.abs(slope_lower) / ramp_time, limits, where)


def shortest_ramp_time(params: WaveParams, geometry: JointGeometry, limits: RobotLimits, *,
                       rates: Optional[WaveParams] = None, samples: int = 180,
                       progress_samples: int = RAMP_PROGRESS_SAMPLES) -> float:
    """
    Return the shortest ``ramp_time`` [s] whose ramps keep every pulley within its speed bound.

    ``inf`` when the wave alone already reaches the bound somewhere; 0 for a wave at rest.
    """
    waves, ramp = _ramp_parts(params, samples, rates, progress_samples)
    bound = limits.pulley_speed_max * limits.pulley_radius  # the fastest cord [m/s]
    jacobian = cord_jacobian(geometry, waves[0].alpha, waves[0].length)
    ramp_rates = _cord_rates(jacobian, ramp.alpha_dot, ramp.length_dot)
    needed = 0.0
    for wave in waves:
        wave_rates = _cord_rates(jacobian, wave.alpha_dot, wave.length_dot)
        for steady, slope in zip(wave_rates, ramp_rates):
            slope, room = np.abs(slope), bound - np.abs(steady)
            if np.any((room <= 0.0) & (slope > 0.0)):
                return math.inf
            ratio = np.divide(slope, room, out=np.zeros_like(slope), where=slope > 0.0)
            needed = max(needed, float(np.max(ratio)))
    return needed


# -- the generator's own speeds (issue 21, item 3) ---------------------------------------------
#: the longest start/stop ramp a wave may need (the maximum of ramp_time): a wave that needs a
#: longer one is refused, and no ramp is ever longer
RAMP_LONGEST_S = 60.0
#: the longest a slowed live change may take: one that would need longer is refused
SLEW_LONGEST_S = 600.0
#: a ramp lasts this much longer than the shortest the sampled wave allows, rounded up to 10 ms
RAMP_MARGIN = 1.02
#: a slew runs at this fraction of the fastest the sampled way allows (between the samples of
#: the way and of the phase the speed can be a little higher than on them)
SLEW_MARGIN = 0.97
#: phase samples per cycle of the shortest ramp a wave needs: as many as check_wave takes, so a
#: wave check_wave finds within the bound by a hair needs a ramp as long as it really does (its
#: envelope is sampled at RAMP_PATH_SAMPLES[1] points: the peak to 0.5 %, within RAMP_MARGIN)
RAMP_PHASE_SAMPLES = 720
#: instants sampled along a live change's way (plus each parameter's arrival)
PATH_STEPS = 32
#: phase samples per cycle where the slew's speeds are checked
PATH_PHASE_SAMPLES = 120
#: the waves of the way that limit the slew most are checked again on this many phases
PATH_REFINED = 3
PATH_FINE_PHASE_SAMPLES = 1440
#: a ramp is checked on every this many sampled waves of the way (the need varies smoothly)
RAMP_PATH_STRIDE = 4


def ramp_duration(wave: WaveParams, ramp_time: float, geometry: JointGeometry,
                  limits: RobotLimits) -> float:
    """
    Return the duration [s] of a start or stop ramp on ``wave``: ``ramp_time`` or longer.

    Longer when the wave needs it: the shortest ramp that keeps every pulley within its bound
    (:func:`shortest_ramp_time`) plus ``RAMP_MARGIN``, rounded up to 10 ms; never beyond
    ``RAMP_LONGEST_S`` (a wave that needs more is refused before it is played).
    """
    need = needed_ramp(wave, geometry, limits)
    if not math.isfinite(need):
        return max(ramp_time, RAMP_LONGEST_S)
    return max(ramp_time, min(RAMP_LONGEST_S, math.ceil(RAMP_MARGIN * need * 100.0) / 100.0))


@lru_cache(maxsize=64)
def needed_ramp(wave: WaveParams, geometry: JointGeometry, limits: RobotLimits) -> float:
    """Return the shortest ramp [s] ``wave`` allows, on check_wave's phase grid (cached)."""
    return shortest_ramp_time(wave, geometry, limits, samples=RAMP_PHASE_SAMPLES,
                              progress_samples=RAMP_PATH_SAMPLES[1])


@dataclass(frozen=True)
class ChangePlan:
    """A live change as the generator will play it, and what no slower speed can fix."""

    slew: SlewPlan
    violations: List[Violation] = field(default_factory=list)  # on the way, at any speed
    ramp_needed: float = 0.0  # the longest of the shortest ramps on the way [s]

    @property
    def too_long(self) -> bool:
        """Tell whether the slowed slew would take longer than ``SLEW_LONGEST_S``."""
        return self.slew.duration > SLEW_LONGEST_S

    @property
    def ramp_too_long(self) -> bool:
        """Tell whether a wave on the way needs a ramp longer than ``RAMP_LONGEST_S``."""
        return self.ramp_needed > RAMP_LONGEST_S


def _path(current: WaveParams, target: WaveParams, slew: SlewLimits, steps: int):
    """
    Sample a live change's way as :func:`slew_step` plays it at the full ``slew`` rates.

    Returns (the waves, their rates), WaveParams of arrays shaped (instants, 1, 1): each
    parameter moves at its own rate until it arrives; an instant of arrival counts it as still
    moving. At a fraction of the rates the way is the same, its rates that fraction.
    """
    goal = replace(target, phi=nearest_phase(current.phi, target.phi))
    names = ('a_vert', 'delta_l', 'phi', 'k', 'l_ext', 'frequency')
    start = np.array([getattr(current, n) for n in names])
    delta = np.array([getattr(goal, n) for n in names]) - start
    rate = np.array([getattr(slew, n) for n in names])
    arrival = np.abs(delta) / rate
    times = np.unique(np.concatenate([np.linspace(0.0, arrival.max(), steps + 1), arrival]))
    t = times[:, None]
    values = start + np.sign(delta) * np.minimum(rate * t, np.abs(delta))
    moving = (t <= arrival) & (delta != 0.0)
    rates = np.where(moving, np.sign(delta) * rate, 0.0)
    shape = (len(times), 1, 1)
    waves = WaveParams(**{n: values[:, i].reshape(shape) for i, n in enumerate(names)},
                       num_joints=current.num_joints)
    rate_params = WaveParams(**{n: rates[:, i].reshape(shape) for i, n in enumerate(names)},
                             num_joints=current.num_joints)
    return waves, rate_params


def _flat(sample: GaitSample) -> GaitSample:
    """Reshape a sample shaped (..., N) to (samples, N)."""
    n = sample.alpha.shape[-1]
    return GaitSample(*(np.broadcast_to(a, sample.alpha.shape).reshape(-1, n)
                        for a in (sample.alpha, sample.length, sample.alpha_dot,
                                  sample.length_dot)))


def plan_slew(current: WaveParams, target: WaveParams, slew: SlewLimits,
              geometry: JointGeometry, limits: RobotLimits, *, steps: int = PATH_STEPS,
              samples: int = PATH_PHASE_SAMPLES) -> ChangePlan:
    """
    Plan a live change from where the gait is: the fastest feasible slew, at most ``slew``.

    Every parameter slews at the same fraction of its own ``*_rate_max`` (so the way is the
    one :func:`periwave_ros.core.gait.slew_step` plays at the full rates, only slower). The
    cord speeds are linear in that fraction: on every sampled wave of the way, over a whole
    cycle at full amplitude and at the neutral pose, the wave's own speed plus the fraction
    times the slew's speed must stay within ``max_pulley_speed``; the largest fraction that
    does (times ``SLEW_MARGIN``, at most 1) is the plan. A slew waits while a ramp is under
    way, so each wave on the way is checked for a start/stop ramp of its own too (poses, and
    the shortest ramp it needs, ``ramp_needed``). Poses out of bounds on the way, or a wave on
    the way too fast by itself, are ``violations``: no speed fixes them.
    """
    fastest = slew_time(current, target, slew)
    if fastest == 0.0:
        return ChangePlan(SlewPlan(slew, 0.0, 0.0))
    waves, rates = _path(current, target, slew, steps)
    found, fractions = _slew_fractions(waves, rates, geometry, limits, samples)
    if found:
        return ChangePlan(SlewPlan(slew, fastest, fastest), found)
    # the waves that limit the slew most, again with a fine phase grid (near the bound a
    # small error in the wave's own speed is a large one in the room left for the slew)
    worst = np.argsort(fractions)[:PATH_REFINED]
    found, refined = _slew_fractions(_take(waves, worst), _take(rates, worst), geometry,
                                     limits, PATH_FINE_PHASE_SAMPLES)
    if found:
        return ChangePlan(SlewPlan(slew, fastest, fastest), found)
    fraction = min(1.0, SLEW_MARGIN * min(float(np.min(fractions)), float(np.min(refined))))
    plan = (SlewPlan(slew, fastest, fastest) if fraction >= 1.0 else
            SlewPlan(scaled_limits(slew, fraction), fastest / fraction if fraction > 0.0
                     else math.inf, fastest))
    found, needed = _ramps_on_the_way(_every(waves, RAMP_PATH_STRIDE), geometry, limits)
    return ChangePlan(plan, found, needed)


def _every(waves: WaveParams, stride: int) -> WaveParams:
    """Keep every ``stride``-th instant of a sampled way, and its last."""
    count = waves.a_vert.shape[0]
    return _take(waves, np.unique(np.append(np.arange(0, count, stride), count - 1)))


def _slew_fractions(waves: WaveParams, rates: WaveParams, geometry: JointGeometry,
                    limits: RobotLimits, samples: int) -> Tuple[List[Violation], np.ndarray]:
    """
    Return (violations, the largest fraction of the rates each wave of the way allows).

    Over a whole cycle at full amplitude and at the neutral pose: the cord speeds are the
    wave's own plus the fraction times the slew's, and must stay within the bound.
    """
    theta = np.concatenate([np.linspace(0.0, TWO_PI, samples, endpoint=False), [0.0]])
    theta = theta.reshape(1, -1, 1)
    envelope = np.concatenate([np.ones(samples), [0.0]]).reshape(1, -1, 1)
    instants = waves.a_vert.shape[0]
    wave = _flat(evaluate(waves, theta, envelope=envelope,
                          theta_dot=TWO_PI * waves.frequency))
    moved = _flat(evaluate(waves, theta, envelope=envelope, theta_dot=0.0, rates=rates))
    where = ' on the way'
    found, jacobian = _check_poses(wave.alpha, wave.length, geometry, limits, where)
    if found:
        return found, np.zeros(instants)
    bound = limits.pulley_speed_max * limits.pulley_radius  # the fastest cord [m/s]
    own = _cord_rates(jacobian, wave.alpha_dot, wave.length_dot)
    found = _check_speeds(np.abs(own[0]), np.abs(own[1]), limits, where)
    if found:
        return found, np.zeros(instants)
    fractions = np.full(instants, np.inf)
    for steady, added in zip(own, _cord_rates(jacobian, moved.alpha_dot, moved.length_dot)):
        # |steady + f added| <= bound for f in [0, fraction]: f <= (bound - sgn(added) steady)
        # / |added| wherever the slew adds speed
        size = np.abs(added)
        room = np.maximum(bound - np.sign(added) * steady, 0.0)
        allowed = np.divide(room, size, out=np.full_like(size, np.inf),
                            where=size > 1e-12 * bound)
        fractions = np.minimum(fractions, allowed.reshape(instants, -1).min(axis=1))
    return [], fractions


def _take(waves: WaveParams, keep) -> WaveParams:
    """Keep the instants ``keep`` of a sampled way."""
    return WaveParams(a_vert=waves.a_vert[keep], delta_l=waves.delta_l[keep],
                      phi=waves.phi[keep], k=waves.k[keep], l_ext=waves.l_ext[keep],
                      frequency=waves.frequency[keep], num_joints=waves.num_joints)


def _ramps_on_the_way(waves: WaveParams, geometry: JointGeometry,
                      limits: RobotLimits) -> Tuple[List[Violation], float]:
    """Check a ramp on every wave of the way (frozen, as the generator plays it)."""
    phases, progress_samples = RAMP_PATH_SAMPLES
    progress = np.linspace(0.0, 1.0, progress_samples)
    theta = np.linspace(0.0, TWO_PI, phases, endpoint=False)
    grid_s, grid_theta = (a.reshape(1, -1, 1) for a in np.meshgrid(progress, theta))
    envelope = 0.5 - 0.5 * np.cos(np.pi * grid_s)
    slope = 0.5 * np.pi * np.sin(np.pi * grid_s)
    wave = _flat(evaluate(waves, grid_theta, envelope=envelope,
                          theta_dot=TWO_PI * waves.frequency))
    ramp = _flat(evaluate(waves, grid_theta, envelope=envelope, theta_dot=0.0,
                          envelope_dot=slope))
    found, jacobian = _check_poses(wave.alpha, wave.length, geometry, limits,
                                   ' during a start/stop ramp on the way')
    if found:
        return found, math.inf
    bound = limits.pulley_speed_max * limits.pulley_radius
    needed = 0.0
    for steady, slope_rate in zip(_cord_rates(jacobian, wave.alpha_dot, wave.length_dot),
                                  _cord_rates(jacobian, ramp.alpha_dot, ramp.length_dot)):
        slope_rate, room = np.abs(slope_rate), bound - np.abs(steady)
        if np.any((room <= 0.0) & (slope_rate > 0.0)):
            return [], math.inf
        ratio = np.divide(slope_rate, room, out=np.zeros_like(slope_rate),
                          where=slope_rate > 0.0)
        needed = max(needed, float(np.max(ratio)))
    return [], needed


@lru_cache(maxsize=64)
def _plan_cached(current, target, slew, geometry, limits) -> ChangePlan:
    return plan_slew(current, target, slew, geometry, limits)


@lru_cache(maxsize=64)
def _ramp_cached(wave, ramp_time, geometry, limits) -> float:
    return ramp_duration(wave, ramp_time, geometry, limits)


@dataclass(frozen=True)
class Adapter:
    """The generator's planner of its own speeds, for one robot (pure; results cached)."""

    geometry: JointGeometry = JointGeometry()
    limits: RobotLimits = RobotLimits()

    def plan(self, current: WaveParams, target: WaveParams, slew: SlewLimits) -> ChangePlan:
        """Plan a live change (see :func:`plan_slew`)."""
        return _plan_cached(current, target, slew, self.geometry, self.limits)

    def slew(self, current: WaveParams, target: WaveParams, slew: SlewLimits) -> SlewPlan:
        """Return how the generator slews this change (at full rate if nothing fits)."""
        plan = self.plan(current, target, slew)
        if plan.violations or not math.isfinite(plan.slew.duration):
            return SlewPlan(slew, plan.slew.fastest, plan.slew.fastest)
        return plan.slew

    def ramp(self, wave: WaveParams, ramp_time: float) -> float:
        """Return the duration of a start/stop ramp on ``wave`` (see :func:`ramp_duration`)."""
        return _ramp_cached(wave, ramp_time, self.geometry, self.limits)
