"""
launch/periwave.launch.py: checked here without launch_ros, and run in full on a ROS install.

``launch`` and ``launch_ros`` are not on PyPI, so here the launch file is checked statically
(it parses and lints, its arguments are the planned ones and documented in the README, its
executables and parameter files exist), its decisions are checked through
``periwave_ros.launch_plan`` (table-driven), and what it asks of the bridge through the
services launch_ros calls (``change_state``, the ``transition_event`` labels it matches, the
``capture_calibration`` answer it reads) on a real bridge and virtual bus. The last test runs
``ros2 launch`` and walks the virtual robot; it skips, saying why, where launch_ros cannot be
imported.
"""

import ast
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

from conftest import _claim_domain_id
from harness import Harness, subprocess_env
from lifecycle_msgs.msg import Transition, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetState
from periwave_ros import launch_plan, launch_shield
from periwave_ros.core.dxl_bus import DxlBus
from periwave_ros.core.twin.model import TERRAINS
from periwave_ros.core.virtual_bus import VirtualBus
from periwave_ros.dynamixel_bridge import DynamixelBridgeNode
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAUNCH_FILE = os.path.join(ROOT, 'launch', 'periwave.launch.py')
# the arguments issue 21 asks for (torque_policy is ours on top)
REQUIRED_ARGUMENTS = ('port', 'baud_rate', 'world', 'record', 'output_dir', 'params_file',
                      'namespace')


def _tree():
    with open(LAUNCH_FILE, encoding='utf-8') as handle:
        return ast.parse(handle.read(), LAUNCH_FILE)


def _setup_executables():
    with open(os.path.join(ROOT, 'setup.py'), encoding='utf-8') as handle:
        tree = ast.parse(handle.read())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(
                getattr(t, 'id', None) == 'EXECUTABLES' for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError('setup.py has no EXECUTABLES')


def _readme_section():
    with open(os.path.join(ROOT, 'README.md'), encoding='utf-8') as handle:
        readme = handle.read()
    start = readme.index('## On a real ROS 2 Jazzy install')
    end = readme.index('\n## ', start + 1)
    return readme[start:end]


# ---------------------------------------------------------------- static checks, no launch_ros

def test_launch_file_parses_and_declares_generate_launch_description():
    tree = _tree()
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    calls = {getattr(n.func, 'id', getattr(n.func, 'attr', None))
             for n in ast.walk(tree) if isinstance(n, ast.Call)}
    # launch_ros's documented lifecycle API, as in its lifecycle_pub_sub example
    assert {'DeclareLaunchArgument', 'LifecycleNode', 'EmitEvent', 'ChangeState',
            'RegisterEventHandler', 'OnStateTransition', 'OnProcessIO', 'Node'} <= calls


def test_launch_file_lints():
    result = subprocess.run([sys.executable, '-m', 'ament_flake8.main', LAUNCH_FILE],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout[-5000:] + result.stderr


def test_launch_arguments_are_the_planned_ones_and_documented():
    assert set(REQUIRED_ARGUMENTS) <= set(launch_plan.ARGUMENTS)
    section = _readme_section()
    for name, (default, _) in launch_plan.ARGUMENTS.items():
        assert f'| `{name}` |' in section, f'README lacks launch argument {name}'
        assert f'| `{name}` | `{default}` |' in section or (
            default == '' and f'| `{name}` | (empty) |' in section), f'{name} default'
    assert 'ros2 launch periwave_ros periwave.launch.py' in section
    # the file declares exactly those (from the table, so nothing is declared twice)
    source = ast.unparse(_tree())
    assert 'DeclareLaunchArgument(name, default_value=default, description=text)' in source
    assert 'launch_plan.ARGUMENTS.items()' in source


def test_launch_executables_exist_in_setup_py():
    executables = _setup_executables()
    named = set()
    for node in ast.walk(_tree()):
        if isinstance(node, ast.keyword) and node.arg == 'executable':
            if isinstance(node.value, ast.Constant):
                named.add(node.value.value)
        if isinstance(node, ast.For) and isinstance(node.iter, ast.Tuple):
            named.update(e.value for e in node.iter.elts if isinstance(e, ast.Constant))
    named.update({'bag_recorder', launch_plan.BRIDGE})  # given by name constants
    assert {'gait_generator', 'cable_kinematics', 'robot_markers'} <= named
    for world in launch_plan.WORLDS:
        plan = launch_plan.plan({'world': world}, ROOT)
        named.add(os.path.basename(launch_plan.virtual_bus_command(plan, '/x', '/l')[0]))
    missing = named - set(executables)
    assert not missing, f'the launch file starts executables setup.py lacks: {missing}'


def test_launch_parameter_files_exist_and_are_installed():
    plan = launch_plan.plan({}, ROOT)  # the checkout has the share/ layout of params/
    for node, files in plan.params_files.items():
        for path in files:
            assert os.path.isfile(path), f'{node}: {path}'
    assert plan.params_files['gait_generator'][-1].endswith('robot_geometry.yaml')
    assert plan.params_files['cable_kinematics'][-1].endswith('robot_geometry.yaml')
    with open(os.path.join(ROOT, 'setup.py'), encoding='utf-8') as handle:
        setup = handle.read()
    assert "('share/' + PACKAGE + '/launch', glob('launch/*.launch.py'))" in setup
    assert "('share/' + PACKAGE + '/params', glob('params/*.yaml'))" in setup


def test_worlds_are_the_twins_terrains():
    assert launch_plan.WORLDS == ('none',) + tuple(TERRAINS)


# ------------------------------------------------------------ the plan: what the file starts

@pytest.mark.parametrize('values, refusal', [
    ({'baud_rate': 'fast'}, "baud_rate:='fast': one of 9600, 57600"),
    ({'baud_rate': '12345'}, "baud_rate:='12345': one of"),
    ({'world': 'moon'}, "world:='moon': one of none, flat, step, rugose"),
    ({'world': 'step', 'port': '/dev/ttyUSB0'}, "world:='step': the twin stands in"),
    ({'record': 'maybe'}, "record:='maybe': must be true or false"),
    ({'params_file': '/nonexistent/lab.yaml'}, "params_file:='/nonexistent/lab.yaml': no such"),
    ({'namespace': '1robot'}, "namespace:='1robot': each part must be"),
    ({'torque_policy': 'always'}, "torque_policy:='always': one of manual, on_start"),
])
def test_a_bad_argument_is_one_line_naming_it(values, refusal):
    with pytest.raises(launch_plan.LaunchArgError) as error:
        launch_plan.plan(values, ROOT)
    assert str(error.value).startswith(refusal)
    assert '\n' not in str(error.value)


def _lab_file(tmp_path, content):
    path = tmp_path / 'lab.yaml'
    path.write_text(yaml.safe_dump(content))
    return str(path)


@pytest.mark.parametrize('port, lab, namespace, policy, activate', [
    ('', None, '', '', True),  # the virtual robot walks, as bringup's does
    ('', None, '', 'manual', False),
    ('/dev/ttyUSB0', None, '', '', False),  # the shipped file: manual
    ('/dev/ttyUSB0', {'dynamixel_bridge': {'ros__parameters': {'torque_policy': 'on_start'}}},
     '', '', True),
    ('/dev/ttyUSB0', {'/**': {'ros__parameters': {'torque_policy': 'on_start'}}}, '', '', True),
    ('/dev/ttyUSB0', {'/lab/dynamixel_bridge': {'ros__parameters': {
        'torque_policy': 'on_start'}}}, 'lab', '', True),
    ('/dev/ttyUSB0', {'/other/dynamixel_bridge': {'ros__parameters': {
        'torque_policy': 'on_start'}}}, 'lab', '', False),  # another node's entry
    ('/dev/ttyUSB0', {'dynamixel_bridge': {'ros__parameters': {'torque_policy': 'on_start'}}},
     'lab', '', False),  # /dynamixel_bridge, not /lab/dynamixel_bridge (as rcl reads it)
    ('/dev/ttyUSB0', {'/lab/**': {'ros__parameters': {'torque_policy': 'on_start'}}},
     'lab', '', True),
    ('/dev/ttyUSB0', {'/**': {'ros__parameters': {'torque_policy': 'on_start'}},
                      '/dynamixel_bridge': {'ros__parameters': {'torque_policy': 'manual'}}},
     '', '', False),  # the node's own entry wins over the wildcard
    ('/dev/ttyUSB0', {'dynamixel_bridge': {'ros__parameters': {'torque_policy': 'on_start'}}},
     '', 'manual', False),  # the argument wins
])
def test_the_bridge_goes_active_when_torque_policy_says_so(tmp_path, port, lab, namespace,
                                                           policy, activate):
    values = {'port': port, 'namespace': namespace, 'torque_policy': policy}
    if lab is not None:
        values['params_file'] = _lab_file(tmp_path, lab)
    assert launch_plan.plan(values, ROOT).activate is activate


def test_parameter_files_load_shipped_then_lab(tmp_path):
    lab = _lab_file(tmp_path, {'/**': {'ros__parameters': {}}})
    plan = launch_plan.plan({'params_file': lab, 'namespace': '/a/b/'}, ROOT)
    assert plan.namespace == '/a/b'
    assert [os.path.basename(p) for p in plan.params_files['gait_generator']] == [
        'gait_generator.yaml', 'robot_geometry.yaml', 'lab.yaml']
    assert [os.path.basename(p) for p in plan.params_files['dynamixel_bridge']] == [
        'dynamixel_bridge.yaml', 'lab.yaml']
    assert [os.path.basename(p) for p in plan.params_files['robot_markers']] == ['lab.yaml']
    assert plan.service('dynamixel_bridge', 'capture_calibration') == (
        '/a/b/dynamixel_bridge/capture_calibration')


@pytest.mark.parametrize('world, parent, expected', [
    ('none', None, ['/lib/virtual_servos', '--ids', '1-8', '--baud', '57600', '--pace',
                    '--link', '/tmp/l']),
    ('none', 42, ['/lib/virtual_servos', '--ids', '1-8', '--baud', '57600', '--pace',
                  '--link', '/tmp/l', '--parent-pid', '42']),
    ('step', None, ['/lib/twin', '--ids', '1-8', '--baud', '57600', '--pace', '--link',
                    '/tmp/l', '--ros-args', '-p', 'world:=step', '-r', '__ns:=/lab']),
])
def test_virtual_bus_command(world, parent, expected):
    plan = launch_plan.plan({'world': world, 'baud_rate': '57600', 'namespace': 'lab'}, ROOT)
    assert launch_plan.virtual_bus_command(plan, '/lib', '/tmp/l', parent) == expected


def test_the_bus_parsers_take_the_command():
    # the options the launch file passes (and the shield adds) are the buses' own
    from periwave_ros import twin, virtual_servos
    plan = launch_plan.plan({}, ROOT)
    command = launch_shield.bus_command(
        launch_plan.virtual_bus_command(plan, '/lib', '/tmp/l'), 42)
    args = virtual_servos.build_parser().parse_args(command[1:])
    assert (args.link, args.baud, args.pace, args.parent_pid) == ('/tmp/l', 1000000, True, 42)
    args = twin.build_parser().parse_args(command[1:])
    assert (args.link, args.baud, args.pace, args.parent_pid) == ('/tmp/l', 1000000, True, 42)
    # the twin reads its own options before --ros-args
    assert launch_shield.bus_command(['/lib/twin', '--pace', '--ros-args', '-p', 'w:=step'],
                                     7) == ['/lib/twin', '--pace', '--parent-pid', '7',
                                            '--ros-args', '-p', 'w:=step']


def test_device_path_line_is_recognised():
    assert launch_plan.device_path_printed('/tmp/x/virtual_u2d2\n', '/tmp/x/virtual_u2d2')
    assert launch_plan.device_path_printed('/dev/pts/7\n', '/tmp/x/virtual_u2d2')
    assert not launch_plan.device_path_printed('virtual_servos: 8 axes on /dev/pts/7 (linked '
                                               'at /tmp/x/virtual_u2d2)\n', '/tmp/x/virtual_u2d2')


def _bus_pings(link: str) -> list:
    bus = DxlBus(link, 1_000_000, timeout_margin=0.05, retries=2)
    bus.open_port()
    try:
        return sorted(bus.broadcast_ping())
    finally:
        bus.close(torque_off=False)


def test_the_shielded_bus_serves_until_the_bridge_has_ended(tmp_path):
    # the launch file's own command, through the shield, for real (the bus executable as a
    # module: it is not installed here). A stand-in bridge process: launch's Ctrl-C reaches
    # the shield at once, the bus must serve on until the bridge has ended
    plan = launch_plan.plan({}, ROOT)
    link = str(tmp_path / 'virtual_u2d2')
    command = launch_plan.virtual_bus_command(plan, '/lib', link)
    bridge = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])
    shield = subprocess.Popen(
        [sys.executable, '-m', 'periwave_ros.launch_shield', str(bridge.pid),
         sys.executable, '-m', 'periwave_ros.virtual_servos'] + command[1:],
        stdout=subprocess.PIPE, text=True, env=subprocess_env())
    try:
        first = shield.stdout.readline()  # relayed from the bus
        assert launch_plan.device_path_printed(first, link), first
        assert os.path.islink(link)  # made before the line: the bridge may open it now
        shield.send_signal(signal.SIGINT)  # launch's Ctrl-C
        time.sleep(0.5)
        assert shield.poll() is None
        assert _bus_pings(link) == list(range(1, 9))  # still serving: torque off can go out
        bridge.terminate()
        bridge.wait(timeout=10.0)
        assert shield.wait(timeout=10.0) == 0
        assert not os.path.lexists(link)  # the bus closed cleanly
    finally:
        for process in (shield, bridge):
            if process.poll() is None:
                process.kill()
                process.wait()
        shield.stdout.close()


def test_the_shield_stops_the_bus_if_the_bridge_never_ends(tmp_path, monkeypatch):
    from periwave_ros.virtual_servos import SignalStop
    monkeypatch.setattr(launch_shield, 'BRIDGE_STOP_S', 0.5)
    stop = SignalStop()
    stop.raise_stop()  # as if Ctrl-C came at once
    bridge = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])
    try:
        started = time.monotonic()
        status = launch_shield.run(bridge.pid, [sys.executable, '-c', 'import time, sys; '
                                                'time.sleep(30)'], stop=stop)
        assert time.monotonic() - started < 8.0
        assert status != 0  # terminated
    finally:
        bridge.kill()
        bridge.wait()


# -------------------------------------------- what launch_ros asks of the bridge, for real

def test_the_bridge_answers_what_the_launch_file_relies_on(rclpy_context, tmp_path):
    bus = VirtualBus(range(1, 9), link_path=str(tmp_path / 'virtual_u2d2')).start()
    bridge = DynamixelBridgeNode(context=rclpy_context, parameter_overrides=[
        Parameter('port', value=str(tmp_path / 'virtual_u2d2')),  # the link, as launched
        Parameter('autostart', value=False),
        Parameter('calibration_file', value=str(tmp_path / 'calibration.yaml')),
        Parameter('packet_timeout_margin', value=0.05)])
    harness = Harness(rclpy_context, bridge)
    try:
        events = harness.collect(TransitionEvent, '/dynamixel_bridge/transition_event')

        def change(transition_id):
            reply = harness.call(ChangeState, '/dynamixel_bridge/change_state',
                                 ChangeState.Request(transition=Transition(id=transition_id)))
            assert reply.success
        change(Transition.TRANSITION_CONFIGURE)  # what EmitEvent(ChangeState(...)) calls
        harness.spin_until(lambda: len(events) >= 2, 5.0, 'two transition_events')
        # the labels OnStateTransition(start_state=..., goal_state=...) compares
        assert [(e.start_state.label, e.goal_state.label) for e in events][-2:] == [
            ('unconfigured', 'configuring'), ('configuring', 'inactive')]
        reply = harness.call(Trigger, '/dynamixel_bridge/capture_calibration',
                             Trigger.Request())
        # `ros2 service call` prints the response's repr; the launch file reads it
        printed = f'requester: making request: {Trigger.Request()!r}\n\nresponse:\n{reply!r}\n'
        assert launch_plan.calibration_answer(printed) is True, printed
        assert launch_plan.calibration_answer(printed[:-12]) is None  # not complete yet
        refused = Trigger.Response(success=False, message='refused while running')
        assert launch_plan.calibration_answer(f'response:\n{refused!r}\n') is False
        assert os.path.isfile(tmp_path / 'calibration.yaml')
        change(Transition.TRANSITION_ACTIVATE)
        state = harness.call(GetState, '/dynamixel_bridge/get_state', GetState.Request())
        assert state.current_state.label == 'active'
        assert all(bus.axis(i).register('TORQUE_ENABLE') == 1 for i in range(1, 9))
        off = harness.call(SetBool, '/dynamixel_bridge/enable_torque',
                           SetBool.Request(data=False))
        assert off.success  # torque off again before the bus closes
    finally:
        harness.close()
        bus.close()


# ------------------------------------------------------------------ on a ROS 2 Jazzy install

def test_ros2_launch_walks_the_virtual_robot(tmp_path):
    pytest.importorskip('launch_ros', reason='launch_ros is not installable from PyPI: the '
                        'launch file runs only on a ROS 2 install (source /opt/ros/jazzy)')
    if shutil.which('ros2') is None:
        pytest.skip('no ros2 command on PATH (source the ROS 2 install and the workspace)')
    from ament_index_python.packages import get_package_share_directory, PackageNotFoundError
    try:
        share = get_package_share_directory('periwave_ros')
    except PackageNotFoundError:
        pytest.skip('periwave_ros is not installed in the sourced workspace (colcon build)')
    assert os.path.isfile(os.path.join(share, 'launch', 'periwave.launch.py'))
    import rclpy
    from rclpy.context import Context
    domain_id, handle = _claim_domain_id()  # a domain of its own: nothing else hears it
    env = dict(subprocess_env(), ROS_DOMAIN_ID=str(domain_id))
    process = subprocess.Popen(
        ['ros2', 'launch', 'periwave_ros', 'periwave.launch.py', 'record:=true',
         f'output_dir:={tmp_path / "bags"}'], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True)
    reader.start()
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    harness = Harness(context)
    try:
        states = harness.collect(JointState, 'joint_states')

        def bridge_state():
            try:
                reply = harness.call(GetState, '/dynamixel_bridge/get_state',
                                     GetState.Request(), timeout=2.0)
            except AssertionError:  # not up yet
                return None
            return reply.current_state.label
        harness.spin_until(lambda: process.poll() is not None or bridge_state() == 'active',
                           120.0, 'the bridge to go active (the virtual robot: on_start)')
        assert process.poll() is None, ''.join(lines)
        reply = harness.call(Trigger, '/gait_generator/start', Trigger.Request())
        assert reply.success, reply.message
        harness.spin_for(5.0)  # past the 2 s start ramp
        walked = [dict(zip(m.name, m.position))['joint1_pitch'] for m in states[-200:]]
        assert len(walked) == 200, f'{len(states)} joint_states'
        assert max(walked) - min(walked) > 0.01, 'the robot did not move'
    finally:
        harness.close()
        rclpy.try_shutdown(context=context)
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C in its terminal sends
            try:
                process.wait(timeout=40.0)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
        reader.join(timeout=5.0)
        handle.close()
    output = ''.join(lines)
    # the bridge's exit path reached the servos: the shield kept the bus serving for it
    assert 'closed: torque off on every servo, port released' in output, output[-5000:]
    assert any((tmp_path / 'bags').iterdir()), 'no bag recorded'
