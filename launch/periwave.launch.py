"""
The periwave stack under ``ros2 launch``: bringup's nodes, composable with a lab's launch files.

    ros2 launch periwave_ros periwave.launch.py                     # the virtual robot
    ros2 launch periwave_ros periwave.launch.py port:=/dev/ttyUSB0  # the robot, on its U2D2
    ros2 launch periwave_ros periwave.launch.py world:=step record:=false  # the twin
    ros2 service call /gait_generator/start std_srvs/srv/Trigger

Starts gait_generator, cable_kinematics, dynamixel_bridge (a lifecycle node: launch takes it
to ``inactive``, port open and torque off, and on to ``active``, torque on, when
``torque_policy`` says so), bag_recorder (``record``) and robot_markers, each with the shipped
parameter files bringup's nodes start with (``share/periwave_ros/params``), then
``params_file``. With an empty ``port`` it also starts the virtual servo bus (``world``
none) or the digital twin (``world`` flat, step, rugose), which makes a symlink to its pseudo
terminal at a fixed path of this launch: that path is the bridge's ``port``, and the bridge
is configured once the bus has printed its device path (it is serving then). The bus runs
behind ``periwave_ros.launch_shield``, which keeps it serving after a Ctrl-C until the bridge
process has turned torque off and ended (launch signals every process at once). On the virtual
robot the bridge's calibration is taken at its power-up pose into a file of this launch (never
the lab's calibration file), as bringup does, before torque goes on. The arguments and what
each may be: ``periwave_ros/launch_plan.py`` (ARGUMENTS), where they are checked.
"""

import os
import shutil
import sys
import tempfile

from ament_index_python.packages import get_package_prefix, get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, ExecuteProcess, LogInfo
from launch.actions import OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit, OnProcessIO, OnProcessStart, OnShutdown
from launch.events import matches_action, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition
from periwave_ros import launch_plan

PACKAGE = 'periwave_ros'
BRIDGE = launch_plan.BRIDGE


def generate_launch_description():
    """Declare the arguments; the stack is planned once they are resolved."""
    arguments = [DeclareLaunchArgument(name, default_value=default, description=text)
                 for name, (default, text) in launch_plan.ARGUMENTS.items()]
    return LaunchDescription(arguments + [OpaqueFunction(function=_stack)])


def _transition(bridge, transition_id):
    return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(bridge),
                                       transition_id=transition_id))


def _stack(context):
    values = {name: LaunchConfiguration(name).perform(context)
              for name in launch_plan.ARGUMENTS}
    # a refused argument raises LaunchArgError: launch prints its one line and exits 1
    plan = launch_plan.plan(values, get_package_share_directory(PACKAGE))
    files = plan.params_files
    actions = []
    bridge_params = {'autostart': False, 'baud_rate': plan.baud_rate,
                     'torque_policy': 'on_start' if plan.activate else 'manual'}
    if plan.virtual:
        scratch = tempfile.mkdtemp(prefix='periwave_launch_')
        link = os.path.join(scratch, 'virtual_u2d2')
        bridge_params.update(port=link, calibration_file=os.path.join(scratch, 'calibration.yaml'))
        executables = os.path.join(get_package_prefix(PACKAGE), 'lib', PACKAGE)
        bus_name = 'virtual_servos' if plan.world == 'none' else 'twin'
        bus_command = launch_plan.virtual_bus_command(plan, executables, link)
        actions.append(RegisterEventHandler(OnShutdown(on_shutdown=[OpaqueFunction(
            function=lambda _: shutil.rmtree(scratch, ignore_errors=True))])))
    else:
        bridge_params['port'] = plan.port
    bridge = LifecycleNode(package=PACKAGE, executable=BRIDGE, name=BRIDGE,
                           namespace=plan.namespace, output='screen',
                           parameters=files[BRIDGE] + [bridge_params])
    bridge_name = plan.node_name(BRIDGE)
    torque_hint = (f'torque off: ros2 lifecycle set {bridge_name} activate (or ros2 service '
                   f"call {plan.service(BRIDGE, 'enable_torque')} std_srvs/srv/SetBool "
                   "'{data: true}')")
    if plan.virtual:
        # the virtual robot powers up at its reference pose, wherever its encoders are: take
        # that as the calibration (as bringup does), then torque on if asked
        calibrate = ExecuteProcess(
            cmd=['ros2', 'service', 'call', plan.service(BRIDGE, 'capture_calibration'),
                 'std_srvs/srv/Trigger'], name='capture_calibration', output='screen')
        answer = []  # the stdout of `ros2 service call`, as it comes, then the verdict

        def on_calibration_output(event):
            if answer[-1:] == [None]:
                return None  # answered already
            answer.append(event.text.decode(errors='replace'))
            success = launch_plan.calibration_answer(''.join(answer))
            if success is None:
                return None  # the response is not complete yet
            text = ''.join(answer).strip()
            answer.append(None)
            if not success:
                return [LogInfo(msg=f'calibration refused ({text}): torque stays off')]
            if plan.activate:
                return [_transition(bridge, Transition.TRANSITION_ACTIVATE)]
            return [LogInfo(msg=torque_hint)]
        actions.append(RegisterEventHandler(OnProcessIO(
            target_action=calibrate, on_stdout=on_calibration_output)))
        after_configure = [calibrate]
    elif plan.activate:
        after_configure = [_transition(bridge, Transition.TRANSITION_ACTIVATE)]
    else:
        after_configure = [LogInfo(msg=torque_hint)]
    actions.append(RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=bridge, start_state='configuring', goal_state='inactive',
        entities=after_configure, handle_once=True)))
    actions.append(RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=bridge, goal_state='errorprocessing', entities=[
            LogInfo(msg=f'{bridge_name} could not start (its log says why): port closed, '
                    f'torque off; ros2 lifecycle set {bridge_name} configure to try again')])))
    if plan.virtual:
        def start_bus(event, _context):
            # once the bridge process runs: the shield keeps the bus serving after launch's
            # Ctrl-C until the bridge has turned torque off and ended (launch_shield.py)
            bus = ExecuteProcess(
                cmd=[sys.executable, '-m', 'periwave_ros.launch_shield', str(event.pid)]
                + bus_command, name=bus_name, output='screen')
            printed = []  # the bus's stdout as it comes, then True once it serves

            def on_bus_output(io_event):
                if printed[-1:] == [True]:
                    return None
                printed.append(io_event.text.decode(errors='replace'))
                if not launch_plan.device_path_printed(''.join(printed), link):
                    return None
                printed.append(True)  # serving now: the bridge may open the link
                return [_transition(bridge, Transition.TRANSITION_CONFIGURE)]
            return [
                RegisterEventHandler(OnProcessIO(target_action=bus, on_stdout=on_bus_output)),
                RegisterEventHandler(OnProcessExit(target_action=bus, on_exit=[
                    LogInfo(msg=f'{bus_name} ended: stopping the launch'),
                    EmitEvent(event=Shutdown(reason=f'{bus_name} ended'))])),
                bus]
        actions.append(RegisterEventHandler(OnProcessStart(target_action=bridge,
                                                           on_start=start_bus)))
    actions.append(bridge)
    if not plan.virtual:
        actions.append(_transition(bridge, Transition.TRANSITION_CONFIGURE))
    for node in ('gait_generator', 'cable_kinematics', 'robot_markers'):
        actions.append(Node(package=PACKAGE, executable=node, name=node,
                            namespace=plan.namespace, parameters=files[node], output='screen'))
    if plan.record:
        actions.append(Node(package=PACKAGE, executable='bag_recorder', name='bag_recorder',
                            namespace=plan.namespace, output='screen',
                            parameters=files['bag_recorder'] + [{'output_dir': plan.output_dir}]))
    return actions
