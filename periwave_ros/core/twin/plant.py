"""
The twin behind a virtual Protocol 2.0 bus: the servos turn the pulleys, the cords move the body.

Two processes share one block of memory (:class:`PlantLink`):

* the **bus process** serves the virtual bus; its thread calls :meth:`PlantLink.couple` every
  background tick (5 ms, ``VirtualBus.add_tick_listener``), which copies each axis's shaft
  angle and velocity out (the motion model the bridge sees) and each cord's tension back in as
  the axis's external load (percent of the stall torque), so PRESENT_LOAD - and with it
  ``motor_states`` and the bridge's diagnostics - shows what the cords pull; a slack cord
  reads 0 %. No other thread runs Python there: a second one taking the GIL delayed the bus's
  replies by up to 100 ms on a loaded machine.
* the **physics process** (:class:`PhysicsLoop`) pays out
  ``D + l_ref + radius x direction x (angle - angle at start)`` of each cord and steps MuJoCo
  up to the wall clock. The angle is the one the axis had at the simulated instant: the bus
  keeps the last ``HISTORY_S`` of copies (:meth:`PlantLink.angles_at` interpolates them, and
  extrapolates the latest with its velocity for at most ``EXTRAPOLATE_S``), so a physics
  that falls behind the wall clock plays the servo motion late but as it was. (Paying out
  the latest angle instead compressed the motion missed while behind into one jump of up to
  2 mm per 2 ms, and the one-way legs rectified those jerks: the twin walked 40x faster in
  the loop than offline, docs/twin.md.)

The robot starts straight at ``l_ref`` with every axis where it is: that is the reference
pose, as ``bringup`` calibrates the virtual robot. Pure Python (no rclpy).
"""

from dataclasses import dataclass
import math
import os
import threading
import time
from typing import List, Optional, Sequence, Tuple

import numpy as np

from periwave_ros.core import control_table as ct
from periwave_ros.core.twin.model import RobotParams, TerrainParams

PHYSICS_NICENESS = 5   # the bus and the bridge must answer on time; the physics may lag
HISTORY_S = 20.0       # [s] of axis copies kept: how far the physics may lag and stay exact
EXTRAPOLATE_S = 0.05   # [s] longest extrapolation of the latest copy
_COPY_PERIOD_S = 0.005  # the bus's background tick
_MARGIN = 64           # copies the reader leaves alone at the old end (the writer reuses them)
_SIM_T, _WALL_T, _CLIMBED, _BODY = 0, 1, 2, 3   # body: x y z qw qx qy qz


def _layout(modules: int, cords: int, joints: int):
    modules_at = _BODY + 7
    tensions_at = modules_at + 7 * modules
    pitch_at = tensions_at + cords
    length_at = pitch_at + joints
    return modules_at, tensions_at, pitch_at, length_at, length_at + joints


@dataclass(frozen=True)
class PlantSnapshot:
    """What the twin does at one simulated instant (copies, safe to keep)."""

    sim_time: float                 # [s] since the physics started
    wall_time: float                # [s] since the physics started
    body_position: np.ndarray       # mean of the module centres [m]
    head_quaternion: np.ndarray     # (w, x, y, z)
    module_positions: np.ndarray    # modules x 3 [m]
    module_quaternions: np.ndarray  # modules x 4
    tensions: np.ndarray            # [N], cord order
    joint_pitch: np.ndarray         # [rad]
    joint_length: np.ndarray        # [m]
    climbed: bool                   # a pair of legs has been on top of the step

    @property
    def real_time_factor(self) -> float:
        """Return simulated time over wall time since the start."""
        return self.sim_time / self.wall_time if self.wall_time > 0 else 1.0


class PlantLink:
    """Shared memory between the bus and the physics, and the bus side of the coupling."""

    def __init__(self, context, robot: RobotParams, axes: Sequence[Tuple[int, int]]):
        """``axes`` pairs each axis ID with its cord index (TwinSim.cord_names order)."""
        self.robot = robot
        self.axes = list(axes)
        cords = 2 * robot.num_joints
        if sorted(c for _, c in self.axes) != list(range(cords)):
            raise ValueError(f'axes {self.axes}: need one axis per cord, cords 0..{cords - 1}')
        self.layout = _layout(robot.num_modules, cords, robot.num_joints)
        # start angles [rad], drive directions, the number of copies made; then a ring of the
        # copies: monotonic time, angles [rad], velocities [rad/s]
        self.history = int(round(HISTORY_S / _COPY_PERIOD_S)) + _MARGIN
        self.angles = context.Array('d', 2 * cords + 1 + self.history * (1 + 2 * cords),
                                    lock=False)
        self.state = context.Array('d', self.layout[-1], lock=False)
        self._load_scale = 100.0 * robot.pulley_radius / robot.stall_torque
        self._bus_axes = []

    def __getstate__(self):
        """Send the shared memory to the physics process, never the bus's axes."""
        state = dict(self.__dict__)
        state['_bus_axes'] = []
        return state

    def attach(self, bus) -> None:
        """Take the axes' start angles and directions, and couple at every bus tick."""
        count = len(self.axes)
        self._bus_axes = [bus.axis(dxl_id) for dxl_id, _ in self.axes]
        shared = np.frombuffer(self.angles, dtype=float)
        shared[:count] = [a.position * ct.RAD_PER_TICK for a in self._bus_axes]
        shared[count:2 * count] = [-1.0 if a.register('DRIVE_MODE') & 0x01 else 1.0
                                   for a in self._bus_axes]
        shared[2 * count] = 0.0
        self.couple(time.monotonic())
        bus.add_tick_listener(self.couple)

    def couple(self, now: float) -> None:
        """Bus thread, under the bus lock: angles and velocities out, tensions in as load."""
        count = len(self.axes)
        shared = np.frombuffer(self.angles, dtype=float)
        axes = self._bus_axes
        made = int(shared[2 * count])
        self._ring()[made % self.history] = (
            [now] + [a.position * ct.RAD_PER_TICK for a in axes]
            + [a.velocity * ct.RAD_PER_TICK for a in axes])
        shared[2 * count] = made + 1  # after the copy: a reader never sees it half written
        _, tensions_at, _, _, _ = self.layout
        state = np.frombuffer(self.state, dtype=float)
        for axis, (_, cord) in zip(axes, self.axes):
            axis.external_load_percent = float(state[tensions_at + cord] * self._load_scale)

    def _ring(self) -> np.ndarray:
        count = len(self.axes)
        shared = np.frombuffer(self.angles, dtype=float)
        return shared[2 * count + 1:].reshape(self.history, 1 + 2 * count)

    def start_angles(self) -> np.ndarray:
        """Return the axes' angles [rad] at attach (the reference pose), axes order."""
        return np.array(np.frombuffer(self.angles, dtype=float)[:len(self.axes)])

    def directions(self) -> np.ndarray:
        """Return +1 or -1 per axis: -1 where DRIVE_MODE reverses it."""
        count = len(self.axes)
        return np.array(np.frombuffer(self.angles, dtype=float)[count:2 * count])

    def angles_at(self, when: float) -> np.ndarray:
        """
        Return the axes' angles [rad] at monotonic time ``when`` (either process).

        Between two copies, linear between them; after the latest, extrapolated with its
        velocity for at most ``EXTRAPOLATE_S``; before the oldest kept (a physics more than
        ``HISTORY_S`` behind), the oldest.
        """
        count = len(self.axes)
        made = int(np.frombuffer(self.angles, dtype=float)[2 * count])
        ring = self._ring()
        newest = made - 1
        latest = np.array(ring[newest % self.history])
        if when >= latest[0]:
            ahead = min(when - latest[0], EXTRAPOLATE_S)
            return latest[1:1 + count] + latest[1 + count:] * ahead
        low = max(0, made - self.history + _MARGIN)  # the oldest copy the writer leaves be
        if when <= ring[low % self.history, 0]:
            return np.array(ring[low % self.history, 1:1 + count])
        high = newest  # ring[low] time < when < ring[high] time
        while high - low > 1:
            middle = (low + high) // 2
            if ring[middle % self.history, 0] <= when:
                low = middle
            else:
                high = middle
        before, after = np.array(ring[low % self.history]), np.array(ring[high % self.history])
        span = after[0] - before[0]
        share = (when - before[0]) / span if span > 0 else 1.0
        return before[1:1 + count] + share * (after[1:1 + count] - before[1:1 + count])

    def snapshot(self) -> PlantSnapshot:
        """Return the latest state the physics wrote (either process)."""
        modules_at, tensions_at, pitch_at, length_at, _ = self.layout
        n, j = self.robot.num_modules, self.robot.num_joints
        s = np.array(np.frombuffer(self.state, dtype=float))
        modules = s[modules_at:modules_at + 7 * n].reshape(n, 7)
        return PlantSnapshot(
            sim_time=float(s[_SIM_T]), wall_time=float(s[_WALL_T]),
            body_position=s[_BODY:_BODY + 3], head_quaternion=s[_BODY + 3:_BODY + 7],
            module_positions=modules[:, :3], module_quaternions=modules[:, 3:],
            tensions=s[tensions_at:tensions_at + 2 * j], joint_pitch=s[pitch_at:pitch_at + j],
            joint_length=s[length_at:length_at + j], climbed=bool(s[_CLIMBED]))


class PhysicsLoop:
    """The physics side: a thread stepping the twin in real time from the shared angles."""

    def __init__(self, link: PlantLink, terrain: TerrainParams, *, l_ref: float = 0.015,
                 servo_period: float = 0.002, niceness: int = PHYSICS_NICENESS):
        from periwave_ros.core.twin.sim import TwinSim
        self.link = link
        self.sim = TwinSim(link.robot, terrain)
        self._l_ref = l_ref
        self._period = servo_period
        self._niceness = niceness
        self._stop = threading.Event()
        self._reset = threading.Event()
        self._reset_done = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def reset(self, timeout: float = 5.0) -> bool:
        """
        Put the robot back at the start (straight, settled, climbed cleared).

        What a lab does by hand between trials. Returns False if the physics did not do it
        within ``timeout``. The cords keep the spool lengths the servos give them: between
        trials the gait is at rest, so the robot settles into the neutral pose.
        """
        self._reset_done.clear()
        self._reset.set()
        return self._reset_done.wait(timeout)

    def start(self) -> 'PhysicsLoop':
        """Place the robot at the reference pose, settle it, start the thread."""
        robot = self.link.robot
        count = len(self.link.axes)
        self._place(np.full(count, robot.geometry_d + self._l_ref))
        if self._niceness:
            os.nice(self._niceness)
        self._write(0.0, False)
        self._thread = threading.Thread(target=self._run, name='twin_physics', daemon=True)
        self._thread.start()
        return self

    def _place(self, spools: np.ndarray) -> None:
        """Place the robot straight at the start, settled on its legs; the clock at 0."""
        robot = self.link.robot
        self.sim.reset(self._l_ref, spools=spools)
        self.sim.step(int(round(0.3 / robot.timestep)))  # settle on its legs
        self.sim.data.time = 0.0

    def close(self) -> None:
        """Stop the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _run(self) -> None:
        spools = np.full(len(self.link.axes), self.link.robot.geometry_d + self._l_ref)
        climbed = False
        started = time.monotonic()
        while not self._stop.is_set():
            if self._reset.is_set():
                self._place(spools.copy())
                climbed, started = False, time.monotonic()
                self._write(0.0, climbed)
                self._reset.clear()
                self._reset_done.set()
            self.advance(started, time.monotonic() - started, spools)
            climbed = climbed or self.sim.pair_on_step()
            self._write(time.monotonic() - started, climbed)
            early = self.sim.time - (time.monotonic() - started)
            if early > 0:
                self._stop.wait(min(early, 0.05))

    def advance(self, started: float, until: float, spools: np.ndarray,
                max_chunks: int = 25) -> None:
        """
        Step the physics toward ``until`` [s of simulated time] from the axes' history.

        ``started`` is the monotonic time of simulated time 0: each servo period pays out the
        cord of the angles the axes had at ``started`` + its simulated end, however far
        behind the wall clock the physics is. ``spools`` (cord order) is updated in place.
        At most ``max_chunks`` servo periods (50 ms) at once, so the state is written between.
        """
        robot, sim, link = self.link.robot, self.sim, self.link
        cords = np.array([c for _, c in link.axes])
        start, direction = link.start_angles(), link.directions()
        reference = robot.geometry_d + self._l_ref
        steps = max(1, int(round(self._period / robot.timestep)))
        chunks = 0
        while sim.time < until and chunks < max_chunks:
            # the angles at the end of the servo period, as the offline loop turns the servos
            # a period before stepping the physics through it
            angles = link.angles_at(started + sim.time + steps * robot.timestep)
            spools[cords] = reference + robot.pulley_radius * direction * (angles - start)
            sim.set_spools(spools)
            sim.step(steps)
            chunks += 1

    def _write(self, wall: float, climbed: bool) -> None:
        sim = self.sim
        modules_at, tensions_at, pitch_at, length_at, end = self.link.layout
        block = np.empty(end)
        centre, quaternion = sim.body_pose()
        block[_SIM_T], block[_WALL_T], block[_CLIMBED] = sim.time, wall, float(climbed)
        block[_BODY:_BODY + 3], block[_BODY + 3:_BODY + 7] = centre, quaternion
        for i, module in enumerate(sim.module_poses()):
            at = modules_at + 7 * i
            block[at:at + 3], block[at + 3:at + 7] = module['position'], module['quaternion']
        pitch, length = sim.joint_pose()
        block[tensions_at:pitch_at] = sim.tensions()
        block[pitch_at:length_at], block[length_at:end] = pitch, length
        np.frombuffer(self.link.state, dtype=float)[:] = block


class TwinPlant:
    """Both sides in one call, for tests and tools: the physics in a child process."""

    def __init__(self, bus, robot: RobotParams, terrain: TerrainParams,
                 axes: Sequence[Tuple[int, int]], *, l_ref: float = 0.015):
        import multiprocessing
        self._context = multiprocessing.get_context('spawn')
        self.link = PlantLink(self._context, robot, axes)
        self._bus = bus
        self._terrain = terrain
        self._l_ref = l_ref
        self._process = None
        self._ready = self._context.Event()
        self._stop = self._context.Event()

    def start(self, timeout: float = 60.0) -> 'TwinPlant':
        """Start the physics process; return once it steps in real time."""
        self.link.attach(self._bus)
        self._process = self._context.Process(
            target=_physics_child, name='twin_physics', daemon=True,
            args=(self.link, self._terrain, self._l_ref, self._ready, self._stop))
        self._process.start()
        if not self._ready.wait(timeout):
            self.close()
            raise RuntimeError(f'the twin physics did not start within {timeout} s')
        return self

    def snapshot(self) -> PlantSnapshot:
        """Return the latest state."""
        return self.link.snapshot()

    def close(self) -> None:
        """Stop the physics process (the bus is the caller's to close)."""
        self._stop.set()
        if self._process is not None:
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(timeout=2.0)
            self._process = None


def _physics_child(link, terrain, l_ref, ready, stop):
    loop = PhysicsLoop(link, terrain, l_ref=l_ref).start()
    ready.set()
    stop.wait()
    loop.close()


def default_axes(num_joints: int = 4) -> List[Tuple[int, int]]:
    """Pair axis IDs 1..2N with cords joint1_upper, joint1_lower, ... (the bridge's order)."""
    return [(i + 1, i) for i in range(2 * num_joints)]


def heading_yaw(quaternion: np.ndarray) -> float:
    """Return the yaw [rad] of a (w, x, y, z) quaternion."""
    w, x, y, z = (float(v) for v in quaternion)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
