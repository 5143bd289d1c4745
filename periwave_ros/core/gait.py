"""
The gait template of the paper (Eq. 1 and 2) and a phase-continuous generator.

Joint ``i`` (0-based, joint ``i + 1`` counted from the head) at wave phase ``theta``::

    alpha(i) = A_vert * sin(2 pi k i / N - theta)                 (Eq. 1, theta = omega t)
    l(i)     = l_ext - delta_l * sin(2 pi k i / N - theta - phi)   (Eq. 2)

The generator never evaluates ``omega * t`` with the current omega: it integrates the phase,
so a frequency change bends the wave instead of making it jump. Every other live change
(amplitude, delta_l, phi, k, l_ext) moves the effective value toward the requested one at a
bounded rate, and the whole wave is scaled by a smooth start/stop envelope, so no commanded
pitch, length or cord length ever steps.

The generator adapts its own speeds to the robot (an ``adapt`` planner, see
:class:`periwave_ros.core.feasibility.Adapter`): a live change slews at the fastest fraction of
the ``*_rate_max`` that keeps every pulley within its bound along the whole way, and a start or
stop ramp lasts ``ramp_time`` or longer when the wave needs it. A slew waits while a ramp or a
resume is under way (the wave a ramp plays does not change under it), and goes on at rest and
at full amplitude.
"""

from dataclasses import dataclass, field, fields, replace
import math
from typing import Any, Optional, Tuple

import numpy as np

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class WaveParams:
    """The shape of the wave, in SI units (angles in rad)."""

    a_vert: float          # pitch amplitude A_vert [rad]
    delta_l: float         # peristaltic amplitude [m]
    phi: float             # phase offset between the two waves [rad]
    k: float               # spatial frequency [waves per body]
    l_ext: float           # mid-stroke joint length [m]
    frequency: float       # temporal frequency [Hz]; omega = 2 pi frequency
    num_joints: int = 4


@dataclass(frozen=True)
class GaitSample:
    """Joint targets at one instant: arrays of length N, joint 1 (head) first."""

    alpha: np.ndarray       # [rad]
    length: np.ndarray      # [m]
    alpha_dot: np.ndarray   # [rad/s]
    length_dot: np.ndarray  # [m/s]


def evaluate(params: WaveParams, theta: float, *, envelope: float = 1.0,
             theta_dot: Optional[float] = None, rates: Optional['WaveParams'] = None,
             envelope_dot: float = 0.0) -> GaitSample:
    """
    Evaluate Eq. 1-2 at wave phase ``theta`` with analytic time derivatives.

    ``theta_dot`` defaults to omega = 2 pi frequency. ``rates`` holds the time derivatives of
    the slewing parameters (``None``: steady). ``envelope`` in [0, 1] scales both amplitudes
    (start/stop ramps), ``envelope_dot`` is its derivative.
    """
    n = params.num_joints
    if theta_dot is None:
        theta_dot = TWO_PI * params.frequency
    idx = np.arange(n)
    spatial = TWO_PI * params.k * idx / n
    arg_a = spatial - theta
    arg_l = arg_a - params.phi
    amp_a = envelope * params.a_vert
    amp_l = envelope * params.delta_l
    alpha = amp_a * np.sin(arg_a)
    length = params.l_ext - amp_l * np.sin(arg_l)

    # d/dt of the arguments and amplitudes (chain rule, including slewing parameters)
    k_dot = rates.k if rates is not None else 0.0
    arg_a_dot = TWO_PI * k_dot * idx / n - theta_dot
    arg_l_dot = arg_a_dot - (rates.phi if rates is not None else 0.0)
    amp_a_dot = envelope_dot * params.a_vert + envelope * (rates.a_vert if rates else 0.0)
    amp_l_dot = envelope_dot * params.delta_l + envelope * (rates.delta_l if rates else 0.0)
    l_ext_dot = rates.l_ext if rates is not None else 0.0
    alpha_dot = amp_a_dot * np.sin(arg_a) + amp_a * np.cos(arg_a) * arg_a_dot
    length_dot = l_ext_dot - amp_l_dot * np.sin(arg_l) - amp_l * np.cos(arg_l) * arg_l_dot
    return GaitSample(alpha, length, alpha_dot, length_dot)


def cycle_samples(params: WaveParams, samples: int = 720,
                  rates: Optional[WaveParams] = None) -> GaitSample:
    """
    Evaluate one full cycle at full amplitude: arrays shaped (samples, N).

    ``rates`` are the parameters' time derivatives (a live change in progress): the
    velocities then include the slew, as the generator commands them.
    """
    theta = np.linspace(0.0, TWO_PI, samples, endpoint=False)[:, None]
    return evaluate(params, theta, rates=rates)


@dataclass(frozen=True)
class SlewLimits:
    """Largest rates at which each live parameter may move [unit/s]."""

    a_vert: float      # [rad/s]
    delta_l: float     # [m/s]
    phi: float         # [rad/s]
    k: float           # [1/s]
    l_ext: float       # [m/s]
    frequency: float   # [Hz/s]


def scaled_limits(limits: SlewLimits, fraction: float) -> SlewLimits:
    """Return every rate of ``limits`` times ``fraction``."""
    return SlewLimits(**{f.name: getattr(limits, f.name) * fraction for f in fields(limits)})


@dataclass(frozen=True)
class SlewPlan:
    """How a live change is played: the rates it slews at and how long it takes."""

    rates: SlewLimits       # each parameter's rate [unit/s], at most its *_rate_max
    duration: float         # from where the gait is to the wave asked for, at these rates [s]
    fastest: float          # the same at the *_rate_max themselves [s]

    @property
    def fraction(self) -> float:
        """Return the fraction of the ``*_rate_max`` the slew runs at (1: not slowed)."""
        return self.fastest / self.duration if self.duration > 0.0 else 1.0


def slew_time(current: WaveParams, target: WaveParams, limits: SlewLimits) -> float:
    """Return how long the slowest parameter of a live change takes to arrive [s]."""
    phi = abs(nearest_phase(current.phi, target.phi) - current.phi)
    return max(abs(target.a_vert - current.a_vert) / limits.a_vert,
               abs(target.delta_l - current.delta_l) / limits.delta_l, phi / limits.phi,
               abs(target.k - current.k) / limits.k,
               abs(target.l_ext - current.l_ext) / limits.l_ext,
               abs(target.frequency - current.frequency) / limits.frequency)


def _step_toward(current: float, target: float, max_step: float) -> float:
    if abs(target - current) <= max_step:
        return target
    return current + math.copysign(max_step, target - current)


def nearest_phase(current: float, target: float) -> float:
    """Return ``target`` shifted by whole turns to lie within pi of ``current``."""
    return current + math.remainder(target - current, TWO_PI)


def slew_step(current: WaveParams, target: WaveParams, limits: SlewLimits,
              dt: float) -> Tuple[WaveParams, Optional[WaveParams]]:
    """
    Move every live parameter toward ``target`` by at most its limit times ``dt``.

    Returns the new parameters and their rates over the step (``None`` for ``dt`` = 0). phi
    goes the short way round; once reached it takes the requested value itself.
    """
    eff, tgt, lim = current, target, limits
    phi_goal = nearest_phase(eff.phi, tgt.phi)
    phi_next = _step_toward(eff.phi, phi_goal, lim.phi * dt)
    new = replace(
        eff,
        a_vert=_step_toward(eff.a_vert, tgt.a_vert, lim.a_vert * dt),
        delta_l=_step_toward(eff.delta_l, tgt.delta_l, lim.delta_l * dt),
        phi=phi_next,
        k=_step_toward(eff.k, tgt.k, lim.k * dt),
        l_ext=_step_toward(eff.l_ext, tgt.l_ext, lim.l_ext * dt),
        frequency=_step_toward(eff.frequency, tgt.frequency, lim.frequency * dt),
    )
    rates = None
    if dt > 0.0:
        rates = WaveParams(
            a_vert=(new.a_vert - eff.a_vert) / dt, delta_l=(new.delta_l - eff.delta_l) / dt,
            phi=(new.phi - eff.phi) / dt, k=(new.k - eff.k) / dt,
            l_ext=(new.l_ext - eff.l_ext) / dt,
            frequency=(new.frequency - eff.frequency) / dt, num_joints=eff.num_joints)
    if phi_next == phi_goal:
        # reached: keep the requested value itself (a whole-turn shift changes no sine)
        new = replace(new, phi=tgt.phi)
    return new, rates


@dataclass
class GaitState:
    """What the generator publishes about itself with each sample."""

    theta: float = 0.0          # integrated wave phase since the start [rad]
    cycle_index: int = 0        # completed cycles since the start
    envelope: float = 0.0       # 0 = neutral pose, 1 = full wave
    running: bool = False       # wave requested (ramping in or at full amplitude)
    finished_cycles: bool = False
    paused: bool = False        # frozen where it is: phase, envelope and slews all hold
    ramp_duration: float = 0.0  # the start/stop ramp under way or last begun [s]; 0: none yet
    slew_duration: float = 0.0  # the live change under way, start to arrival [s]; 0: none
    slew_fraction: float = 1.0  # fraction of the *_rate_max that change slews at


@dataclass
class GaitGenerator:
    """
    Phase-continuous, rate-limited gait generator (pure; the node only drives it).

    ``target`` is what the parameters ask for; ``effective`` is what is being played, moved
    toward ``target`` by at most ``limits`` per second (slower when ``adapt`` finds the way
    needs it). With ``apply_at_cycle_boundary``, a new target is taken over only when the wave
    completes a cycle. ``ramp_time`` is the shortest start/stop ramp; ``adapt`` stretches one
    when the wave needs longer. ``adapt`` (``slew(current, target, limits)`` -> SlewPlan,
    ``ramp(wave, ramp_time)`` -> seconds; :class:`periwave_ros.core.feasibility.Adapter`, as
    the node passes it) plans both for the robot's bounds; without one every slew runs at
    ``limits`` and every ramp lasts ``ramp_time``.
    """

    target: WaveParams
    limits: SlewLimits
    ramp_time: float = 2.0          # shortest start/stop ramp [s]
    cycles: int = 0                 # cycles to run after start; 0 = until stopped
    apply_at_cycle_boundary: bool = False
    effective: WaveParams = None
    adapt: Any = None
    state: GaitState = field(default_factory=GaitState)
    _pending: Optional[WaveParams] = None
    _ramp_s: float = 0.0            # envelope progress in [0, 1] (linear; envelope is smooth)
    _speed_s: float = 1.0           # phase-speed progress after a pause, in [0, 1]
    _slew: Optional[SlewPlan] = None
    _ramp_duration: float = 0.0     # the ramp under way [s]

    def __post_init__(self):
        if self.effective is None:
            self.effective = self.target
        self._ramp_duration = self.ramp_time
        self._plan_slew()

    # -- commands ------------------------------------------------------------------------
    def set_target(self, params: WaveParams) -> None:
        """Request a new wave shape; it is reached smoothly (or at the next cycle)."""
        if params.num_joints != self.effective.num_joints:
            raise ValueError('num_joints is structural and cannot change while running')
        if self.apply_at_cycle_boundary and self.state.running and self.state.envelope > 0:
            self._pending = params
        else:
            self.target = params
            self._pending = None
            self._plan_slew()

    def start(self) -> bool:
        """Ramp in from the neutral pose (or reverse a ramp-out); False if already running."""
        if self.state.paused:  # resume: same wave, the phase speeds up smoothly
            self.state.paused = False
            self._speed_s = 0.0
            return True
        if self.state.running:
            return False
        if self.state.envelope == 0.0:  # at rest: a fresh trial starts at phase 0
            self.state = GaitState()
            if self._pending is not None:
                self.target, self._pending = self._pending, None
            self.effective = self.target
            self._plan_slew()
        self.state.running = True
        self.state.finished_cycles = False
        self._begin_ramp()
        return True

    def stop(self) -> bool:
        """Ramp out to the neutral pose; False if already stopping or stopped."""
        if self.state.paused:  # ramp out from where it was frozen
            self.state.paused = False
            self._speed_s = 0.0
        elif not self.state.running:
            return False
        self.state.running = False
        self._begin_ramp()
        return True

    def pause(self) -> bool:
        """
        Freeze the commanded pose where it is (phase, envelope and slews hold).

        For a fault downstream: the servos hold, and so does the command, so nothing jumps
        when they come back. ``start()`` resumes, the phase speeding up smoothly over
        ``ramp_time``; ``stop()`` ramps out to the neutral pose. False if at rest or paused.
        """
        if self.state.paused or self.at_rest:
            return False
        self.state.paused = True
        return True

    @property
    def at_rest(self) -> bool:
        """Tell whether the pose is neutral and nothing is running."""
        return not self.state.running and self.state.envelope == 0.0

    @property
    def slew(self) -> Optional[SlewPlan]:
        """Return the plan of the live change under way (None: none)."""
        return self._slew

    @property
    def ramping(self) -> bool:
        """Tell whether the envelope is ramping in or out (or about to, this step)."""
        return ((self.state.running and self._ramp_s < 1.0)
                or (not self.state.running and self._ramp_s > 0.0))

    # -- adaptation ----------------------------------------------------------------------
    def _plan_slew(self) -> None:
        """Plan the slew from where the gait is to ``target`` (the way the adapter allows)."""
        if self.effective == self.target:
            self._slew = None
        elif self.adapt is None:
            fastest = slew_time(self.effective, self.target, self.limits)
            self._slew = SlewPlan(self.limits, fastest, fastest)
        else:
            self._slew = self.adapt.slew(self.effective, self.target, self.limits)
        self.state.slew_duration = self._slew.duration if self._slew else 0.0
        self.state.slew_fraction = self._slew.fraction if self._slew else 1.0

    def _begin_ramp(self) -> None:
        """Fix the duration of the ramp that begins now, on the wave now played."""
        if self.ramp_time <= 0.0:
            self._ramp_duration = 0.0
        elif self.adapt is None:
            self._ramp_duration = self.ramp_time
        else:
            self._ramp_duration = self.adapt.ramp(self.effective, self.ramp_time)
        self.state.ramp_duration = self._ramp_duration

    # -- time step -----------------------------------------------------------------------
    def step(self, dt: float) -> GaitSample:
        """Advance by ``dt`` seconds and return the sample for the new instant."""
        if dt < 0.0:
            raise ValueError(f'time went backwards by {-dt} s')
        if self.state.paused:  # hold the frozen pose, at rest
            return evaluate(self.effective, self.state.theta, envelope=self.state.envelope,
                            theta_dot=0.0)
        eff = self.effective
        # a slew waits while the envelope ramps or the phase speeds up after a pause: the
        # ramp's duration was chosen for the wave it began on
        if self._slew is None or self.ramping or self._speed_s < 1.0:
            new, rates = eff, None
        else:
            new, rates = slew_step(eff, self.target, self._slew.rates, dt)

        # the phase integrates omega with the trapezoid rule over the slewing frequency; after
        # a pause its speed comes back along a raised cosine over ramp_time
        speed = 1.0
        if self._speed_s < 1.0:
            self._speed_s = (min(1.0, self._speed_s + dt / self.ramp_time)
                             if self.ramp_time > 0.0 else 1.0)
            speed = 0.5 - 0.5 * math.cos(math.pi * self._speed_s)
        theta_dot = TWO_PI * new.frequency * speed
        state = self.state
        if state.envelope > 0.0 or state.running:
            state.theta += math.pi * (eff.frequency + new.frequency) * dt * speed
        self.effective = new
        if self._slew is not None and new == self.target:
            self._slew = None  # arrived
            state.slew_duration, state.slew_fraction = 0.0, 1.0

        cycle = int(state.theta // TWO_PI)
        if cycle > state.cycle_index:
            state.cycle_index = cycle
            if self._pending is not None:
                self.target, self._pending = self._pending, None
                self._plan_slew()
            if self.cycles and state.running and cycle >= self.cycles:
                state.running = False
                state.finished_cycles = True
                self._begin_ramp()

        # the envelope: a raised cosine of linear progress, so it starts and ends smoothly
        envelope_dot = 0.0
        if self._ramp_duration <= 0.0:
            self._ramp_s = 1.0 if state.running else 0.0
        else:
            direction = 1.0 if state.running else -1.0
            before = self._ramp_s
            self._ramp_s = min(1.0, max(0.0, before + direction * dt / self._ramp_duration))
            if self._ramp_s != before and dt > 0.0:
                envelope_dot = (0.5 * math.pi * math.sin(math.pi * self._ramp_s)
                                * (self._ramp_s - before) / dt)
        state.envelope = 0.5 - 0.5 * math.cos(math.pi * self._ramp_s)
        if state.envelope < 1e-15:
            state.envelope = 0.0
        if state.envelope == 0.0 and not state.running:
            theta_dot = 0.0
        return evaluate(new, state.theta, envelope=state.envelope, theta_dot=theta_dot,
                        rates=rates, envelope_dot=envelope_dot)

    def neutral(self) -> GaitSample:
        """Return the neutral pose: alpha = 0, l = l_ext for every joint, at rest."""
        n = self.effective.num_joints
        zeros = np.zeros(n)
        return GaitSample(zeros, np.full(n, self.effective.l_ext), zeros.copy(), zeros.copy())
