"""
The pulley servos of the offline twin: the motion law of the virtual bus, vectorised.

Each axis tracks its goal angle with a speed limit and an acceleration limit (a trapezoid
profile), as :class:`periwave_ros.core.virtual_bus.VirtualAxis` does: the speed limit is the
no-load speed derated by up to 30 % with the load, the acceleration limit 600 rad/s^2 (the
bus's limit with PROFILE_ACCELERATION = 0). The load is the cord tension times the pulley
radius as a share of the stall torque. Beyond the stall torque the cord itself gives (the
cord actuator saturates, see :mod:`periwave_ros.core.twin.sim`), so a stalled axis shows as a
cord longer than its spool.
"""

import numpy as np

MAX_ACCELERATION = 600.0  # [rad/s^2], as the virtual bus
LOAD_DERATING = 0.3       # speed lost at 100 % load, as the virtual bus


class PulleyServos:
    """Angles [rad] and velocities [rad/s] of ``count`` pulley axes."""

    def __init__(self, count: int, *, no_load_speed: float, stall_torque: float,
                 pulley_radius: float, acceleration_max: float = MAX_ACCELERATION):
        self.angle = np.zeros(count)
        self.velocity = np.zeros(count)
        self.load_percent = np.zeros(count)
        self._no_load_speed = no_load_speed
        self._stall_torque = stall_torque
        self._radius = pulley_radius
        self._amax = acceleration_max
        self._two_amax = 2.0 * acceleration_max
        self._load_scale = pulley_radius / stall_torque

    def reset(self, angles) -> None:
        """Place every axis at ``angles`` at rest."""
        self.angle = np.array(angles, dtype=float)
        self.velocity = np.zeros_like(self.angle)
        self.load_percent = np.zeros_like(self.angle)

    def step(self, goal, tension, dt: float) -> None:
        """Advance every axis toward ``goal`` [rad] for ``dt`` [s] under cord ``tension`` [N]."""
        load = self._load_scale * tension               # share of the stall torque
        self.load_percent = 100.0 * load
        vmax = self._no_load_speed * (1.0 - LOAD_DERATING * np.minimum(1.0, np.abs(load)))
        error = goal - self.angle
        stopping = np.sqrt(self._two_amax * np.abs(error))
        desired = np.copysign(np.minimum(vmax, stopping), error)
        step = self._amax * dt
        velocity = self.velocity + np.minimum(step, np.maximum(-step, desired - self.velocity))
        moved = self.angle + velocity * dt
        arrived = (goal - moved) * error <= 0.0
        self.angle = np.where(arrived, goal, moved)
        self.velocity = np.where(arrived, 0.0, velocity)


def _unloaded_step(servos, goal, angle, velocity, step, dt):
    """One step of :meth:`PulleyServos.step` taking the braking speed; also return it."""
    error = goal - angle
    stopping = np.sqrt(servos._two_amax * np.abs(error))
    desired = np.copysign(stopping, error)
    velocity = velocity + np.minimum(step, np.maximum(-step, desired - velocity))
    moved = angle + velocity * dt
    arrived = (goal - moved) * error <= 0.0
    return np.where(arrived, goal, moved), np.where(arrived, 0.0, velocity), stopping


def plan_unloaded(servos: PulleyServos, goals: np.ndarray, steps_per_goal: int, dt: float):
    """
    Precompute the axes' angles for goals held ``steps_per_goal`` steps each.

    ``goals`` is (ticks x axes). Returns (angles, braking speeds), both
    (ticks * steps_per_goal) x axes, or ``None`` when some step needs more than the no-load
    speed (the speed limit binds whatever the load: run the servos with the physics).

    Why this can be done before the run: the load only derates the speed limit. Wherever
    the trapezoid's braking speed ``sqrt(2 a |error|)`` is at or below the derated limit,
    :meth:`PulleyServos.step` picks the braking speed whatever the load, and these angles are
    bit for bit the ones the coupled loop computes (the same operations in the same order,
    vectorised over the ticks). Below ``(1 - LOAD_DERATING)`` x the no-load speed that holds
    for any load; above it, :func:`unloaded_plan_holds` checks it afterwards against the
    tensions the run met. Each tick starts from the previous goal at rest when the axes
    arrived there; after a tick that ends short of its goal the plan runs tick by tick until
    one arrives again.
    """
    goals = np.asarray(goals, dtype=float)
    ticks, count = goals.shape
    step = servos._amax * dt
    out = np.empty((ticks, steps_per_goal, count))
    braking = np.empty((ticks, steps_per_goal, count))
    angle0, velocity0 = np.array(servos.angle, dtype=float), np.array(servos.velocity, float)
    first = 0
    while first < ticks:
        # from tick ``first`` on, assume every tick starts at the previous goal at rest
        block = goals[first:]
        angle = np.vstack([angle0[None, :], block[:-1]])
        velocity = np.zeros_like(angle)
        velocity[0] = velocity0
        for j in range(steps_per_goal):
            angle, velocity, braking[first:, j] = _unloaded_step(servos, block, angle,
                                                                 velocity, step, dt)
            out[first:, j] = angle
        short = np.flatnonzero(np.any((angle != block) | (velocity != 0.0), axis=1))
        if short.size == 0:
            break
        # that tick ended short of its goal: the ticks after it started from the wrong state
        first += int(short[0])
        angle0, velocity0 = angle[short[0]], velocity[short[0]]
        first += 1
        while first < ticks:
            a, v = angle0, velocity0
            for j in range(steps_per_goal):
                a, v, braking[first, j] = _unloaded_step(servos, goals[first], a, v, step, dt)
                out[first, j] = a
            angle0, velocity0 = a, v
            first += 1
            if np.all(a == goals[first - 1]) and np.all(v == 0.0):
                break
    braking = braking.reshape(ticks * steps_per_goal, count)
    if np.any(braking > servos._no_load_speed):
        return None
    return out.reshape(ticks * steps_per_goal, count), braking


def risky_steps(servos: PulleyServos, braking: np.ndarray) -> np.ndarray:
    """Return the steps whose braking speed some load could cut (above the fully derated limit)."""
    vmin = servos._no_load_speed * (1.0 - LOAD_DERATING * 1.0)
    return np.flatnonzero(np.any(braking > vmin, axis=1))


def unloaded_plan_holds(servos: PulleyServos, braking: np.ndarray, tension: np.ndarray) -> bool:
    """
    Tell whether a plan's risky steps took the braking speed under the tensions met there.

    ``braking`` and ``tension`` [N] are (risky steps x axes); the speed limit is the one
    :meth:`PulleyServos.step` computes from the same tension.
    """
    load = servos._load_scale * tension
    vmax = servos._no_load_speed * (1.0 - LOAD_DERATING * np.minimum(1.0, np.abs(load)))
    return bool(np.all(np.minimum(vmax, braking) == braking))
