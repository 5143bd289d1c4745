"""
The physics: the generated MJCF in MuJoCo, with cords that only pull.

Why a tendon-length position servo with a one-sided force range: MuJoCo's ``position``
actuator on a tendon produces ``kp (ctrl - length)`` (gain ``kp``, bias ``-kp length``), and
``forcerange`` clamps the actuator's force. With ``forcerange = [-F, 0]`` the force is
negative (it shortens the tendon) only while the cord is longer than the spool
(``length > ctrl``) and exactly zero otherwise: a cord that is slack pushes nothing. ``ctrl``
is the cord the spool has paid out (pulley angle x radius, from the reference), ``kp`` the
stiffness of cord and pulley hold, ``F`` the stall torque over the pulley radius. No velocity
gain (``kv = 0``): a damping term would let a slack but lengthening cord pull. The
alternative, a tendon ``range`` moved at run time, needs model edits every step and gives the
tension only through the constraint solver's rows; the actuator's force is the tension.
"""

from typing import Dict, List, Optional

import mujoco
import numpy as np

from periwave_ros.core.twin.model import build_mjcf, CORD_SIDES, module_name, RobotParams
from periwave_ros.core.twin.model import tendon_name, TerrainParams


class TwinSim:
    """One simulated robot on one terrain."""

    def __init__(self, robot: RobotParams, terrain: TerrainParams):
        self.robot = robot
        self.terrain = terrain
        self.xml = build_mjcf(robot, terrain)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        n = robot.num_joints
        self.cord_names: List[str] = [tendon_name(j, side) for j in range(1, n + 1)
                                      for side in CORD_SIDES]
        self._tendon_ids = np.array([self.model.tendon(name).id for name in self.cord_names])
        self._actuator_ids = np.array([self.model.actuator(name).id
                                       for name in self.cord_names])
        self._pitch_adr = np.array([self.model.joint(f'joint{j}_pitch').qposadr[0]
                                    for j in range(1, n + 1)])
        self._length_adr = np.array([self.model.joint(f'joint{j}_length').qposadr[0]
                                     for j in range(1, n + 1)])
        self._module_ids = np.array([self.model.body(module_name(i)).id
                                     for i in range(1, robot.num_modules + 1)])
        self._centre_sites = np.array([self.model.site(f'{module_name(i)}_centre').id
                                       for i in range(1, robot.num_modules + 1)])
        self._tip_ids = np.array([[self.model.geom(f'{module_name(i)}_{side}_tip').id
                                   for side in ('left', 'right')]
                                  for i in range(1, robot.num_modules + 1)])
        # the one-way legs' hinges (none for leg_model = 'rigid'), modules x (left, right)
        self._fold_adr = np.array([[self.model.joint(f'{module_name(i)}_{side}_fold').qposadr[0]
                                    for side in ('left', 'right')]
                                   for i in range(1, robot.num_modules + 1)]
                                  if robot.leg_model == 'one_way' else [], dtype=int)

    # -- set-up ----------------------------------------------------------------------------
    def reset(self, joint_length: float, *, drop: float = 0.002,
              spools: Optional[np.ndarray] = None) -> None:
        """Straight robot, every joint at ``joint_length``, just above the ground."""
        mujoco.mj_resetData(self.model, self.data)
        qpos = self.data.qpos
        qpos[0:3] = (0.0, 0.0, self.robot.axis_height + drop)
        qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
        qpos[self._pitch_adr] = 0.0
        qpos[self._length_adr] = joint_length
        mujoco.mj_forward(self.model, self.data)
        self.set_spools(self.tendon_lengths() if spools is None else spools)

    # -- the loop --------------------------------------------------------------------------
    def set_spools(self, lengths) -> None:
        """Set the cord each spool has paid out [m], in cord_names order."""
        self.data.ctrl[self._actuator_ids] = lengths

    def step(self, count: int = 1) -> None:
        """Advance ``count`` physics steps."""
        mujoco.mj_step(self.model, self.data, nstep=count)

    # -- what the robot does ---------------------------------------------------------------
    @property
    def time(self) -> float:
        """Return the simulated time [s]."""
        return float(self.data.time)

    def tendon_lengths(self) -> np.ndarray:
        """Return the cord lengths MuJoCo measures [m], in cord_names order."""
        return np.array(self.data.ten_length[self._tendon_ids])

    def tensions(self) -> np.ndarray:
        """Return the cord tensions [N] (>= 0: a cord only pulls), in cord_names order."""
        return -np.array(self.data.actuator_force[self._actuator_ids])

    def joint_pose(self):
        """Return the (pitch [rad], length [m]) arrays of the joints, joint 1 first."""
        return (np.array(self.data.qpos[self._pitch_adr]),
                np.array(self.data.qpos[self._length_adr]))

    def module_centres(self) -> np.ndarray:
        """Return the world positions of the module centres, head first (5 x 3) [m]."""
        return np.array(self.data.site_xpos[self._centre_sites])

    def module_poses(self) -> List[Dict[str, np.ndarray]]:
        """Return the position [m] and quaternion (w, x, y, z) of every module body."""
        return [{'position': np.array(self.data.xpos[b]), 'quaternion':
                 np.array(self.data.xquat[b])} for b in self._module_ids]

    def body_pose(self):
        """Return the body pose: (mean of the module centres [m], head quaternion)."""
        return self.module_centres().mean(axis=0), np.array(self.data.xquat[self._module_ids[0]])

    def leg_folds(self) -> np.ndarray:
        """Return the one-way legs' hinge angles (modules x 2) [rad]; empty for rigid legs."""
        return np.array(self.data.qpos[self._fold_adr])

    def tip_positions(self) -> np.ndarray:
        """Return the leg tip centres (modules x 2 x 3) [m]."""
        return np.array(self.data.geom_xpos[self._tip_ids])

    def pair_on_step(self) -> bool:
        """Tell whether both tips of some module are on top of the step (or its blocks)."""
        if self.terrain.kind == 'flat' or self.terrain.step_height <= 0.0:
            return False
        tips = self.tip_positions()
        top = self.terrain.step_height + self.robot.tip_radius
        _, direction = self.terrain.placement(self.robot)
        beyond = direction * (tips[:, :, 0] - self.terrain.step_face_x(self.robot)) > 0.0
        on_top = beyond & (tips[:, :, 2] > top - 0.01)
        return bool(np.any(on_top.all(axis=1)))
