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
  ``D + l_ref + radius x direction x (angle - angle at start)`` of each cord (extrapolating
  the copied angles with their velocities) and steps MuJoCo up to the wall clock.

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
        # angles [rad], velocities [rad/s], monotonic time of the copy; then start angles and
        # drive directions
        self.angles = context.Array('d', 4 * cords + 1, lock=False)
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
        shared[2 * count:3 * count] = [a.position * ct.RAD_PER_TICK for a in self._bus_axes]
        shared[3 * count:4 * count] = [-1.0 if a.register('DRIVE_MODE') & 0x01 else 1.0
                                       for a in self._bus_axes]
        self.couple(time.monotonic())
        bus.add_tick_listener(self.couple)

    def couple(self, now: float) -> None:
        """Bus thread, under the bus lock: angles and velocities out, tensions in as load."""
        count = len(self.axes)
        shared = np.frombuffer(self.angles, dtype=float)
        axes = self._bus_axes
        shared[:count] = [a.position * ct.RAD_PER_TICK for a in axes]
        shared[count:2 * count] = [a.velocity * ct.RAD_PER_TICK for a in axes]
        shared[4 * count] = now
        _, tensions_at, _, _, _ = self.layout
        state = np.frombuffer(self.state, dtype=float)
        for axis, (_, cord) in zip(axes, self.axes):
            axis.external_load_percent = float(state[tensions_at + cord] * self._load_scale)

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
        Step the physics toward ``until`` [s of simulated time] from the shared axis angles.

        ``started`` is the monotonic time of simulated time 0; ``spools`` (cord order) is
        updated in place with the cord paid out. At most ``max_chunks`` servo periods (50 ms)
        at once, so the state is written between them.
        """
        robot, sim = self.link.robot, self.sim
        count = len(self.link.axes)
        cords = np.array([c for _, c in self.link.axes])
        shared = np.frombuffer(self.link.angles, dtype=float)
        start = np.array(shared[2 * count:3 * count])
        direction = np.array(shared[3 * count:4 * count])
        reference = robot.geometry_d + self._l_ref
        steps = max(1, int(round(self._period / robot.timestep)))
        copied = np.array(shared)  # a torn copy mixes two consecutive 5 ms ticks at most
        base, rate, copied_at = copied[:count], copied[count:2 * count], copied[-1]
        chunks = 0
        while sim.time < until and chunks < max_chunks:
            ahead = min(max(0.0, started + sim.time - copied_at), 0.05)
            spools[cords] = reference + robot.pulley_radius * direction * (
                base + rate * ahead - start)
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
