"""
twin: a virtual Dynamixel bus with the MuJoCo twin behind it, and the body's pose on ROS.

Serves the same virtual Protocol 2.0 bus as ``virtual_servos`` (its device path alone on the
first line of stdout) and steps the physics in real time behind it: each axis's pulley angle
pays out its cord, the cords move the body, and each cord's tension comes back as the axis's
load. The bus runs in this process, alone (its replies must be prompt); the physics and the
ROS node run in a child process (:mod:`periwave_ros.core.twin.plant`). The node publishes
the body pose on ``pose_topic`` (default ``/mocap/pose``, the recorder's motion-capture topic:
geometry_msgs/PoseStamped, the module centres' mean and the head's orientation),
``twin/module_poses`` (geometry_msgs/PoseArray, head first), ``twin/climbed``
(std_msgs/Bool, latched: a pair of legs on top of the step) and ``twin/real_time_factor``
(std_msgs/Float64, once a second: simulated over wall time in that second; ``analyze``
excludes trials where the physics fell behind). ``~/reset`` (std_srvs/Trigger)
puts the robot back at the start, as a lab places the robot between trials.

    twin [--ids 1-8] [--baud 1000000] [--pace] [--return-delay-us US] [--link PATH]
         [--params-file fitted.yaml] [--ros-args -p world:=step -p step_height:=0.12 ...]

``--params-file`` builds the robot and terrain with a model file's values (``twin_fit``'s
fitted.yaml, :mod:`periwave_ros.core.twin.params_file`).
"""

import argparse
import multiprocessing
import os
import signal
import sys
from typing import List, Optional

from periwave_ros.core import control_table as ct
from periwave_ros.core.twin.model import RobotParams
from periwave_ros.core.twin.plant import default_axes, PlantLink
from periwave_ros.core.virtual_bus import VirtualBus
from periwave_ros.virtual_servos import exit_with_parent, parent_alive, parse_ids
from periwave_ros.virtual_servos import stop_on_signals


def _pose(position, quaternion):
    from geometry_msgs.msg import Pose
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    w, x, y, z = (float(v) for v in quaternion)
    pose.orientation.w, pose.orientation.x = w, x
    pose.orientation.y, pose.orientation.z = y, z
    return pose


def _make_node(link: PlantLink, ready, terrain_extra=None):
    """Build the twin node (child process): parameters, physics, publishers."""
    from geometry_msgs.msg import PoseArray, PoseStamped
    from periwave_ros.core.twin.model import TerrainParams
    from periwave_ros.core.twin.node_config import TWIN_TABLE
    from periwave_ros.core.twin.plant import PhysicsLoop
    from periwave_ros.qos import LATCHED
    from periwave_ros.ros_params import NodeParameters
    from rclpy.node import Node
    from std_msgs.msg import Bool, Float64
    from std_srvs.srv import Trigger

    class TwinNode(Node):
        """Steps the physics; publishes what the simulated robot does."""

        def __init__(self):
            super().__init__('twin')
            self._params = NodeParameters(self, TWIN_TABLE)
            p = self._params.values
            self._loop = None
            terrain = TerrainParams(kind=p.world, seed=p.seed, step_height=p.step_height,
                                    step_distance=p.step_distance, side=p.terrain_side,
                                    **(terrain_extra or {}))
            self._loop = PhysicsLoop(link, terrain, l_ref=p.l_ref).start()
            self._frame = p.frame_id
            self._pose_pub = self.create_publisher(PoseStamped, p.pose_topic, 10)
            self._modules_pub = self.create_publisher(PoseArray, 'twin/module_poses', 10)
            self._climbed_pub = self.create_publisher(Bool, 'twin/climbed', LATCHED)
            self._climbed = False
            self._climbed_pub.publish(Bool(data=False))
            self._factor_pub = self.create_publisher(Float64, 'twin/real_time_factor', 10)
            self._last = link.snapshot()
            self.create_service(Trigger, '~/reset', self._on_reset)
            self.create_timer(1.0 / p.pose_rate, self._publish)
            self.create_timer(1.0, self._publish_factor)
            self.create_timer(10.0, self._report)
            robot = link.robot
            self.get_logger().info(
                f'twin up: {p.world} world, robot {robot.body_length(p.l_ref):.3f} m long, '
                f'{robot.robot_height:.3f} m high; pose on {p.pose_topic}')
            ready.set()

        def _publish(self) -> None:
            snap = link.snapshot()
            msg = PoseStamped()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id = self._frame
            msg.pose = _pose(snap.body_position, snap.head_quaternion)
            self._pose_pub.publish(msg)
            modules = PoseArray()
            modules.header = msg.header
            modules.poses = [_pose(pos, quat) for pos, quat in zip(snap.module_positions,
                                                                   snap.module_quaternions)]
            self._modules_pub.publish(modules)
            if snap.climbed and not self._climbed:
                self._climbed = True
                self._climbed_pub.publish(Bool(data=True))
                self.get_logger().info(f'climbed: a pair of legs on top at t = '
                                       f'{snap.sim_time:.1f} s')

        def _publish_factor(self) -> None:
            """twin/real_time_factor: simulated / wall time since the last one."""
            snap = link.snapshot()
            self._factor_pub.publish(Float64(data=window_factor(self._last, snap)))
            self._last = snap

        def _on_reset(self, request, response):
            """~/reset: the robot back at the start, climbed cleared (between trials)."""
            response.success = self._loop is not None and self._loop.reset()
            if response.success:
                self._climbed = False
                self._climbed_pub.publish(Bool(data=False))
                response.message = 'the robot is back at the start, straight and settled'
            else:
                response.message = 'the physics did not place the robot within 5 s'
            self.get_logger().info(f'~/reset: {response.message}')
            return response

        def _report(self) -> None:
            snap = link.snapshot()
            slack = int((snap.tensions <= 0.0).sum())
            log = self.get_logger()
            level = log.warning if snap.real_time_factor < 0.99 else log.debug
            level(f'real-time factor {snap.real_time_factor:.3f} over {snap.wall_time:.0f} s, '
                  f'{slack} slack cords, max tension {snap.tensions.max():.1f} N')

        def close(self) -> None:
            """Stop the physics (idempotent); print its real-time factor since the start."""
            if self._loop is not None:
                snap = link.snapshot()
                self._loop.close()
                self._loop = None
                print(f'twin: real-time factor {snap.real_time_factor:.3f} over '
                      f'{snap.wall_time:.1f} s since the start (or the last ~/reset)',
                      file=sys.stderr, flush=True)

    return TwinNode()


def window_factor(before, after) -> float:
    """Return simulated over wall time between two snapshots (since the start after a reset)."""
    wall = after.wall_time - before.wall_time
    sim = after.sim_time - before.sim_time
    if wall <= 0.0 or sim < 0.0:  # a ~/reset restarted both clocks
        return after.real_time_factor
    return sim / wall


def _child(link: PlantLink, ros_args, ready, terrain_extra=None) -> None:
    """Child process: the ROS node and the physics until SIGINT."""
    from periwave_ros.core.twin.model import ModelError
    from periwave_ros.ros_main import run_node
    signal.signal(signal.SIGTERM, _interrupt)
    exit_with_parent(os.getppid())  # SIGTERM (a clean close) if the bus process is killed
    sys.exit(run_node(lambda: _make_node(link, ready, terrain_extra), ros_args, name='twin',
                      startup_errors=(ModelError, ValueError)))


def build_parser() -> argparse.ArgumentParser:
    """Return the bus options (those of virtual_servos)."""
    parser = argparse.ArgumentParser(prog='twin', description=__doc__.split('\n')[1])
    parser.add_argument('--ids', default='1-8', help='axis IDs, one per cord (default 1-8)')
    parser.add_argument('--baud', type=int, default=1_000_000, help='baud rate of the axes')
    parser.add_argument('--pace', action='store_true', help='pace bytes at the baud rate')
    parser.add_argument('--return-delay-us', type=float, default=None,
                        help='RETURN_DELAY_TIME of every axis [us]')
    parser.add_argument('--link', metavar='PATH', default=None,
                        help='also make PATH a symlink to the device')
    parser.add_argument('--parent-pid', type=int, default=None, metavar='PID',
                        help='stop when process PID ends (bringup passes its own PID)')
    parser.add_argument('--params-file', metavar='FILE', default='',
                        help="model parameters of the robot and terrain (twin_fit's "
                             'fitted.yaml; not a ROS parameter file)')
    return parser


#: terrain values the node takes as ROS parameters: a model file may not set them as well
NODE_TERRAIN_PARAMS = {'terrain_step_height': 'step_height',
                       'terrain_step_distance': 'step_distance'}


def _model(path: str):
    """Return (RobotParams, TerrainParams keywords) of a model file ('' : the defaults)."""
    from periwave_ros.core.twin import params_file
    if not path:
        return RobotParams(), {}
    values = params_file.load(path)
    for key, name in NODE_TERRAIN_PARAMS.items():
        if key in values:
            raise ValueError(f'--params-file {path}: {key} is the node parameter {name}: set '
                             f'it with --ros-args -p {name}:=VALUE')
    robot, terrain = params_file.split(values)
    return RobotParams(**robot), terrain


def main(argv: Optional[List[str]] = None) -> int:
    """Serve the bus with the twin behind it until SIGINT/SIGTERM; return the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    ros_args = ['twin']
    if '--ros-args' in argv:
        split = argv.index('--ros-args')
        argv, ros_args = argv[:split], ['twin'] + argv[split:]
    args = build_parser().parse_args(argv)
    try:
        robot, terrain_extra = _model(args.params_file)
        if terrain_extra:
            from periwave_ros.core.twin.model import TerrainParams
            TerrainParams(**terrain_extra)  # refused here, not in the child
        ids = parse_ids(args.ids)
        if len(ids) != 2 * robot.num_joints:
            raise ValueError(f'--ids {args.ids}: the twin needs {2 * robot.num_joints} axes, '
                             'one per cord')
        bus = VirtualBus(ids, baud=args.baud, pace=args.pace, link_path=args.link)
    except ValueError as error:
        print(f'twin: {error}', file=sys.stderr)
        return 2
    stop = stop_on_signals('twin', args.parent_pid)  # raised by SIGINT and SIGTERM
    if stop is None:
        return 1
    context = multiprocessing.get_context('spawn')  # the child runs rclpy: no fork
    link = PlantLink(context, robot, [(dxl_id, cord) for dxl_id, (_, cord)
                                      in zip(ids, default_axes(robot.num_joints))])
    if args.return_delay_us is not None:
        for dxl_id in ids:
            bus.axis(dxl_id).set_register(ct.RETURN_DELAY_TIME,
                                          int(round(args.return_delay_us / 2.0)))
    link.attach(bus)  # start angles and directions, before the physics reads them
    ready = context.Event()
    child = context.Process(target=_child, args=(link, ros_args, ready, terrain_extra),
                            name='twin_node')
    child.start()
    while not ready.wait(0.1):
        if not child.is_alive() or stop.is_set():
            child.join(timeout=5.0)
            return child.exitcode if child.exitcode not in (None, 0) else 1
    try:
        bus.start()
    except OSError as error:
        print(f'twin: cannot create the device: {error}', file=sys.stderr)
        child.terminate()
        return 1
    try:
        print(bus.device_path, flush=True)
        print(f'twin: {len(ids)} axes {ids} on {bus.pty_path}'
              + (f' (linked at {args.link})' if args.link else '') + '; Ctrl-C to stop',
              file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            if args.parent_pid is not None and not parent_alive(args.parent_pid):
                print(f'twin: parent {args.parent_pid} is gone', file=sys.stderr)
                return 1
            if not child.is_alive():
                print(f'twin: the physics process ended (status {child.exitcode})',
                      file=sys.stderr)
                return 1
    finally:
        bus.close()
        if child.is_alive():
            child.terminate()  # SIGTERM: the node closes as on Ctrl-C
            child.join(timeout=10.0)
            if child.is_alive():
                child.kill()
    return 0


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f'signal {signum}')


if __name__ == '__main__':
    sys.exit(main())
