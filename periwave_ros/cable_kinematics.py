"""
cable_kinematics: joint targets -> cord lengths -> motor goals; motor states -> pose.

Subscribes ``joint_targets`` and ``motor_states``; publishes ``cable_lengths``,
``motor_goals`` and ``joint_states`` (all sensor_msgs/JointState). The geometry lives in
``periwave_ros.core.cables``; this node converts messages and reports bad input. While
``joint_targets`` has more than one publisher (two gaits, two stacks in one domain) it sends
no motor goal at all, and says which nodes publish.
"""

import sys
import time
from typing import Optional

from periwave_ros.core import config
from periwave_ros.core.cables import InversionError
from periwave_ros.core.kinematics import cords_to_motors, motors_to_pose
from periwave_ros.core.kinematics import TargetError, targets_to_cords
from periwave_ros.ros_graph import node_names
from periwave_ros.ros_main import run_node
from periwave_ros.ros_params import NodeParameters
from rclpy.node import Node
from sensor_msgs.msg import JointState

THROTTLE_S = 2.0
# A servo whose reply misses one cycle's short timeout is left out of that motor_states (the
# bridge never repeats a stale value): a pose gap shorter than this is counted, not warned.
POSE_GAP_S = 0.5


class CableKinematicsNode(Node):
    """Thin wrapper around the pure kinematics functions."""

    def __init__(self, **kwargs):
        super().__init__('cable_kinematics', **kwargs)
        self._params = NodeParameters(self, config.KINEMATICS_TABLE)
        p = self._params.values  # every parameter here is read-only: one snapshot for life
        self._geometry = config.geometry(p)
        self._motors = config.motor_mappings(p)
        self._num_joints = p.num_joints
        self._cables_pub = self.create_publisher(JointState, 'cable_lengths', 10)
        self._goals_pub = self.create_publisher(JointState, 'motor_goals', 10)
        self._states_pub = self.create_publisher(JointState, 'joint_states', 10)
        self.create_subscription(JointState, 'joint_targets', self._on_targets, 10)
        self.create_subscription(JointState, 'motor_states', self._on_motor_states, 10)
        self._last_pose = {}  # joint number -> (alpha, l): the inverse tracks from it
        self.refused_targets = 0
        self.failed_inversions = 0
        self._conflict = False                 # joint_targets has several publishers
        self._pose_problem: Optional[str] = None  # the problem warned about, if any
        self._problem_since: Optional[float] = None  # monotonic start of the current gap
        self.get_logger().info(
            f'cable_kinematics up (cord_model {self._geometry.cord_model!r}): '
            + ', '.join(f'{m}<-{c}' for m, c, _ in self._motors))

    def _on_targets(self, msg: JointState) -> None:
        if self._several_publishers():
            self.refused_targets += 1
            return
        try:
            cords = targets_to_cords(self._geometry, self._num_joints, msg.name, msg.position,
                                     msg.velocity)
        except (TargetError, ValueError) as error:
            self.refused_targets += 1
            self.get_logger().error(f'joint_targets refused, no motor goal sent: {error}',
                                    throttle_duration_sec=THROTTLE_S)
            return
        goals = JointState()  # first: the bridge waits for it, nobody waits for cable_lengths
        goals.header.stamp = msg.header.stamp
        goals.name, goals.position, goals.velocity = cords_to_motors(cords, self._motors)
        self._goals_pub.publish(goals)
        # Let go of the GIL for a moment: a bridge in this process (bringup) has its control
        # thread woken by this message and takes it now, not after the interpreter's switch
        # interval (stamp -> bus p50 2.1 -> 1.4 ms in bench_latency). Costs ~2 us otherwise.
        time.sleep(0)
        cables = JointState()
        cables.header.stamp = msg.header.stamp
        cables.name = cords.names
        cables.position = cords.lengths
        cables.velocity = cords.rates
        self._cables_pub.publish(cables)

    def _on_motor_states(self, msg: JointState) -> None:
        try:
            pose = motors_to_pose(self._geometry, self._num_joints, self._motors, msg.name,
                                  msg.position, msg.velocity, self._last_pose)
        except (InversionError, TargetError) as error:
            self.failed_inversions += 1
            self._on_pose_gap(error)
            return
        self._problem_since = None
        if self._pose_problem is not None:
            self._pose_problem = None
            self.get_logger().info('motor_states give a joint pose again')
        self._last_pose.update({j: (p[0], p[1]) for j, p in pose.items()})
        joints = sorted(pose)
        state = JointState()
        state.header.stamp = msg.header.stamp
        state.name = ([f'joint{j}_pitch' for j in joints]
                      + [f'joint{j}_length' for j in joints])
        state.position = [pose[j][0] for j in joints] + [pose[j][1] for j in joints]
        state.velocity = [pose[j][2] for j in joints] + [pose[j][3] for j in joints]
        self._states_pub.publish(state)

    def _on_pose_gap(self, error: Exception) -> None:
        """Warn once per kind of problem, only after it has lasted POSE_GAP_S."""
        now = time.monotonic()
        if self._problem_since is None:
            self._problem_since = now
        problem = _problem_kind(error)
        if now - self._problem_since < POSE_GAP_S or problem == self._pose_problem:
            self.get_logger().debug(f'motor_states give no joint pose: {error}')
            return
        self._pose_problem = problem
        self.get_logger().warning(
            f'motor_states give no joint pose for {POSE_GAP_S:g} s or more: {error} (said '
            'once until it changes)')

    def _several_publishers(self) -> bool:
        """Tell whether joint_targets has more than one publisher; log each change."""
        count = self.count_publishers('joint_targets')
        if count > 1 and not self._conflict:
            self._conflict = True
            nodes = node_names(self.get_publishers_info_by_topic('joint_targets'))
            self.get_logger().error(
                f'joint_targets has {count} publishers ({nodes}): two gaits would '
                'drive the same motors; no motor goal is sent until one is left')
        elif count <= 1 and self._conflict:
            self._conflict = False
            self.get_logger().info('joint_targets has one publisher again: motor goals resume')
        return self._conflict


def _problem_kind(error: Exception) -> str:
    """Return the kind of a motor_states problem: its type and text up to the first colon."""
    text = str(error)
    return f'{type(error).__name__}: {text.split(":")[0]}' if ':' in text else text


def main(args=None):
    """Run the cable_kinematics node until Ctrl-C or shutdown."""
    sys.exit(run_node(CableKinematicsNode, args, name='cable_kinematics'))


if __name__ == '__main__':
    main()
