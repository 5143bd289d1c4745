"""
bringup: the main job. The whole stack in one process, a trial of N cycles, a summary.

By default it starts a virtual Protocol 2.0 servo bus (8 axes, four 2XL430-W250T units, wire
pacing at 1 Mbps, in a process of its own), or uses a real U2D2 port with ``--port``. It runs
``dynamixel_bridge`` in a process of its own (as ``ros2 run`` would), ``gait_generator`` and
``cable_kinematics`` on one executor of its own process (``--layout`` offers others: see
:func:`spin_stack`) and ``bag_recorder`` in a process of its own (as ``ros2 bag record``
would be), calibrates the virtual robot at its power-up pose, enables torque through the
bridge's own service, walks the gait for ``--cycles`` cycles through
``/gait_generator/start``, waits for the ``finished`` state (neutral pose), turns torque
off, closes the bag and prints: cycles run, per-joint tracking error (``joint_states`` against
``joint_targets``), bridge cycle times, and faults. Exit status 0 only if all of that went
as planned; torque is off on every exit path (Ctrl-C, SIGTERM, SIGHUP, an exception).

Every option is checked before anything starts, against the same parameter specs and the
same feasibility check the nodes use: a bad value is one line naming it and its bound, status
2. bringup refuses (status 2) to start in a ROS domain where another periwave stack runs (its
nodes, or publishers of ``joint_targets`` / ``motor_goals``): each bridge would follow both
gaits. ``--allow-shared-domain`` overrides that. While the trial runs, a second publisher of
those topics, or a second gait_generator, cable_kinematics or dynamixel_bridge, is a fault.

The virtual bus and bridge processes run in sessions of their own, so a terminal's Ctrl-C
reaches bringup alone, which turns torque off through the bridge and then stops the bridge
(whose exit path turns torque off again and confirms it) and then the bus; both also end
when bringup dies (SIGKILL included), the bridge through its own exit path.
"""

import argparse
import math
import os
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Set, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from periwave_ros import foxglove_live
from periwave_ros import trial_runner
from periwave_ros.cable_kinematics import CableKinematicsNode
from periwave_ros.core import config
from periwave_ros.core import control_table as ct
from periwave_ros.core import realtime
from periwave_ros.core.bag import BagError
from periwave_ros.core.bridge_diagnostics import BUS_STATUS_NAME, SERVO_HARDWARE_PREFIX
from periwave_ros.core.bridge_logic import BRIDGE_TABLE
from periwave_ros.core.dxl_bus import DxlBus, DxlError
from periwave_ros.core.params import check_value, ParamError
from periwave_ros.core.recording import DEFAULT_MOCAP_TOPIC
from periwave_ros.core.tracking import TrackingStats
from periwave_ros.dynamixel_bridge import BridgeStartupError, DynamixelBridgeNode
from periwave_ros.gait_generator import DuplicateNodeError, GaitGeneratorNode
from periwave_ros.qos import LATCHED
from periwave_ros.ros_graph import unrecorded
from periwave_ros.ros_main import describe_ros_argument_error, init_ros, ROS_ARGUMENT_ERRORS
from periwave_ros.ros_main import ros_arguments, RosArgumentError, ServiceCalls
from periwave_ros.ros_main import STARTUP_ERRORS, StopSignals
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

# bridge states that end a trial (`ready`, torque off, is also where it starts and ends)
TRIAL_FAULT_STATES = ('fault', 'estop', 'port_lost')
BRISK_FREQUENCY = 0.15  # Hz: a 6.7 s cycle, feasible for every phi at A_vert = 35 deg
# how long a fresh participant listens before it trusts the graph: the other stack's first
# announcements arrived here after 0.02-2.5 s (Fast DDS, localhost, 2 cores under load)
DISCOVERY_WAIT_S = 3.0
DOMAIN_CHECK_PERIOD_S = 1.0
SETTLE_S = 0.5
NAMES_WAIT_S = 1.5
# the topics that drive the motors: one publisher each, ours
MOTOR_PATH_TOPICS = ('joint_targets', 'motor_goals')
# nodes of the motor path: a second one in the domain drives (or follows) our motors
MOTOR_PATH_NODES = ('gait_generator', 'cable_kinematics', 'dynamixel_bridge')
# the part of the motor path that makes goals (bringup runs them in its own process)
GOAL_SOURCES = ('gait_generator', 'cable_kinematics') + MOTOR_PATH_TOPICS
# every node a periwave stack brings up: any of them in the domain before we start is another
# stack (or a replay) that we refuse to share the domain with
STACK_NODES = MOTOR_PATH_NODES + ('bag_recorder', 'bag_player', 'bringup')
VIRTUAL_BUS_START_S = 15.0
TWIN_START_S = 60.0  # the twin builds its MuJoCo model in a spawned process first


class TrialError(RuntimeError):
    """The trial could not run as asked; the message says what happened."""


class ArgError(ValueError):
    """A command-line value that is refused; the message names the option, value and bound."""


class DomainError(RuntimeError):
    """Another periwave stack shares the ROS domain; the message says what was found."""


class BridgeProcessEnded(RuntimeError):
    """The bridge process ended before it came up (its log above says why, unless killed)."""


MONITOR_SERVICES = (
    (Trigger, '/dynamixel_bridge/capture_calibration'),
    (SetBool, '/dynamixel_bridge/enable_torque'),
    (Trigger, '/gait_generator/start'), (Trigger, '/gait_generator/stop'),
    (Trigger, '/bag_recorder/start'), (Trigger, '/bag_recorder/stop'))


class TrialMonitor(Node):
    """Watches the trial: tracking error, node states, diagnostics; calls the services."""

    def __init__(self, context):
        super().__init__('bringup', context=context)
        self.tracking = TrackingStats()
        self.gait_state = None
        self.bridge_state = None
        self.faults: List[str] = []
        self.cycles = 0
        self.last_measured = {}
        # the bridge's own figures (its diagnostics, 1-2 Hz), and when they last came
        self.bridge_figures: Dict[str, str] = {}
        self.bridge_figures_at: Optional[float] = None
        self.servo_ids: Set[int] = set()  # the IDs the bridge reports on (its motor statuses)
        self._processes: List[Tuple[str, subprocess.Popen]] = []
        self.create_subscription(JointState, 'joint_targets', self._on_target, 50)
        self.create_subscription(JointState, 'joint_states', self._on_measured, 50)
        self.create_subscription(JointState, 'gait_phase', self._on_phase, 50)
        self.create_subscription(String, 'gait_state', self._on_gait_state, LATCHED)
        self.create_subscription(String, 'bridge_state', self._on_bridge_state, LATCHED)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)
        self.conflict: Optional[str] = None  # another stack found while ours runs
        self._domain_timer = None
        self._watched: Optional[Tuple[Mapping[str, int], Mapping[str, int]]] = None
        self._calls = ServiceCalls(self, TrialError, check_stop)
        # made before the nodes come up, so discovery has matched both ways long before the
        # first call (these calls are not idempotent and are sent once: ServiceCalls)
        for srv_type, name in MONITOR_SERVICES:
            self._calls.client(srv_type, name)

    def graph(self) -> Tuple[List[str], Dict[str, List[str]]]:
        """Return (fully qualified node names, publisher node names per motor-path topic)."""
        names = [f'{namespace.rstrip("/")}/{name}'
                 for name, namespace in self.get_node_names_and_namespaces()]
        publishers = {}
        for topic in MOTOR_PATH_TOPICS:
            resolved = self.resolve_topic_name(topic)
            publishers[resolved] = [info.node_name for info in
                                    self.get_publishers_info_by_topic(resolved)]
        return names, publishers

    def qualified(self, name: str) -> str:
        """Return ``name`` in this node's namespace (where bringup's nodes live)."""
        return f'{self.get_namespace().rstrip("/")}/{name}'

    def check_domain_now(self) -> None:
        """Raise DomainError if the watch found another stack, or if the graph shows one now."""
        if self.conflict is None and self._watched is not None:
            found = other_stack(*self.graph(), *self._watched)
            if found:
                self.conflict = 'another periwave stack in the domain: ' + '; '.join(found)
        if self.conflict is not None:
            raise DomainError(self.conflict)

    def watch_domain(self, own_nodes: Mapping[str, int],
                     own_publishers: Mapping[str, int]) -> None:
        """Check the graph every second from now on; a second motor path is a fault."""
        self._watched = (own_nodes, own_publishers)
        sightings = [0]

        def check():
            found = other_stack(*self.graph(), own_nodes, own_publishers)
            if not found or self.conflict is not None:
                sightings[0] = 0
                return
            sightings[0] += 1
            text = '; '.join(found)
            if UNKNOWN_TEXT in text and sightings[0] < 2:
                return  # the names follow the endpoints by a moment: name them next time
            self.conflict = 'another periwave stack in the domain: ' + text
            self.faults.append(self.conflict)
        self._domain_timer = self.create_timer(DOMAIN_CHECK_PERIOD_S, check)
        self.poses = []  # (x, y) of the motion-capture pose (or the twin's) during the trial
        self.create_subscription(PoseStamped, DEFAULT_MOCAP_TOPIC, self._on_pose, 10)

    def _on_pose(self, msg):
        if self.gait_state in ('ramping_in', 'running', 'ramping_out', 'paused'):
            self.poses.append((msg.pose.position.x, msg.pose.position.y))

    @staticmethod
    def _stamp(msg) -> float:
        return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9

    def _on_target(self, msg):
        self.tracking.add_target(self._stamp(msg), msg.name, msg.position)

    def _on_measured(self, msg):
        self.tracking.add_measured(self._stamp(msg), msg.name, msg.position)
        self.last_measured = dict(zip(msg.name, msg.position))

    def near_neutral(self, neutral, pitch_tol=math.radians(1.0), length_tol=0.0005) -> bool:
        """Tell whether the last measured pose is within tolerance of the neutral pose."""
        measured = self.last_measured
        if not measured:
            return False
        n = len(neutral.alpha)
        for j in range(n):
            pitch = measured.get(f'joint{j + 1}_pitch')
            length = measured.get(f'joint{j + 1}_length')
            if pitch is None or length is None:
                return False
            if abs(pitch - neutral.alpha[j]) > pitch_tol:
                return False
            if abs(length - neutral.length[j]) > length_tol:
                return False
        return True

    def _on_phase(self, msg):
        self.cycles = max(self.cycles, int(msg.position[1]))

    def _on_gait_state(self, msg):
        self.gait_state = msg.data

    def _on_bridge_state(self, msg):
        self.bridge_state = msg.data
        if msg.data in TRIAL_FAULT_STATES:  # the bare state name (msg_docs/bridge_state.md)
            self.faults.append(f'bridge_state {msg.data}')

    def watch_process(self, what: str, process: subprocess.Popen,
                      period_s: float = 0.2) -> None:
        """Make the end of ``process`` (a part of the stack: ``what``) a fault of the trial."""
        if not self._processes:
            self.create_timer(period_s, self._check_processes)
        self._processes.append((what, process))

    def _check_processes(self) -> None:
        ended = self.ended_process()
        if ended is not None and ended not in self.faults:
            self.faults.append(ended)

    def ended_process(self) -> Optional[str]:
        """Say which watched process has ended (None while all of them run)."""
        for what, process in self._processes:
            status = process.poll()
            if status is not None:
                return f'the {what} process ended (exit status {status})'
        return None

    def _on_diagnostics(self, msg):
        for status in msg.status:
            if status.name == BUS_STATUS_NAME:
                self.bridge_figures = {value.key: value.value for value in status.values}
                self.bridge_figures_at = time.monotonic()
            elif status.hardware_id.startswith(SERVO_HARDWARE_PREFIX):
                self.servo_ids.add(int(status.hardware_id[len(SERVO_HARDWARE_PREFIX):]))
            if status.level >= DiagnosticStatus.ERROR:
                text = f'{status.name}: {status.message}'
                if text not in self.faults:
                    self.faults.append(text)

    def call(self, srv_type, name, request, timeout=5.0):
        """Call a service from the main thread while the executor spins elsewhere (once)."""
        return self._calls.call(srv_type, name, request, timeout)


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog='bringup', description=__doc__.split('\n\n')[0],
        epilog='ROS arguments may follow --ros-args; they apply to every node.')
    parser.add_argument('--cycles', type=int, default=3, help='gait cycles to walk (default 3)')
    parser.add_argument('--frequency', type=float, default=BRISK_FREQUENCY,
                        help=f'wave frequency [Hz] (default {BRISK_FREQUENCY})')
    parser.add_argument('--a-vert-deg', type=float, default=35.0, help='A_vert [deg]')
    parser.add_argument('--phi', type=float, default=3 * math.pi / 2, help='phi [rad]')
    parser.add_argument('--delta-l', type=float, default=0.01, help='delta_l [m]')
    ramp_default = config.GAIT_TABLE.specs['ramp_time'].default  # the node's own default
    parser.add_argument('--ramp-time', type=float, default=ramp_default,
                        help=f'start/stop ramp [s] (default {ramp_default:g}, as the '
                        'gait_generator: the shortest ramp; a wave that needs more ramps longer)')
    parser.add_argument('--port', default=None,
                        help='serial port of a real U2D2 (default: a virtual servo bus)')
    parser.add_argument('--baud', type=int, default=1_000_000, help='bus baud rate')
    parser.add_argument('--world', choices=('flat', 'step', 'rugose'), default=None,
                        help='run on the MuJoCo digital twin on this ground (periwave_ros.twin) '
                             'instead of the bare virtual bus')
    parser.add_argument('--twin-params', metavar='FILE', default='',
                        help="with --world: the twin's model parameters (a twin_fit "
                        'fitted.yaml, or any file of twin_params: e.g. leg_model: rigid)')
    parser.add_argument('--return-delay-us', type=float, default=0.0,
                        help='virtual bus: status return delay [us] (servo default 500; labs '
                        'set 0, as the bridge advises)')
    parser.add_argument('--no-pace', action='store_true',
                        help='virtual bus: do not pace bytes at the baud rate')
    parser.add_argument('--virtual-bus-priority', type=int, default=0, metavar='N',
                        help='virtual bus: serve under SCHED_FIFO at priority N (1-99), as real '
                        'servos answer whatever this machine runs; pair it with a lower '
                        '-p dynamixel_bridge:control_thread_priority:=M (default 0: normal '
                        'scheduling)')
    parser.add_argument('--bag-dir', default='bags',
                        help='record the trial into a new bag under this directory')
    parser.add_argument('--no-record', action='store_true', help='do not record a bag')
    parser.add_argument('--homing-timeout', type=float, default=15.0,
                        help='seconds the servos may take to reach the neutral pose')
    parser.add_argument('--timeout', type=float, default=None,
                        help='give up after this many seconds (default: the trial length + 30 s)')
    parser.add_argument('--layout', choices=LAYOUTS, default='bridge_process',
                        help="where the nodes spin: 'bridge_process' (default: the bridge in a "
                        'process of its own, the other nodes on one EventsExecutor; measured '
                        "best on this 2-core machine), 'single' (every node on one "
                        "executor of this process), 'bridge_alone' (the bridge on a thread of "
                        "its own, its cycle 2.5 ms after the gait's tick) or 'motor_path' "
                        '(gait, kinematics and bridge on one thread, aligned the same way); '
                        'benchmarks/bench_latency.py compares them')
    parser.add_argument('--allow-shared-domain', action='store_true',
                        help='start even if another periwave stack is in this ROS_DOMAIN_ID '
                        '(each bridge then follows every gait: use a domain of its own)')
    parser.add_argument('--protocol', metavar='FILE', default=None,
                        help='run a whole protocol (a file, or a shipped name such as smoke) '
                        'instead of one trial: one bag per trial under --bag-dir; the gait '
                        'options above are refused beside it (the protocol sets them per '
                        'trial)')
    parser.add_argument('--foxglove', metavar='PORT', type=_foxglove_port, nargs='?',
                        const=foxglove_live.DEFAULT_PORT, default=None,
                        help='serve the trial live to the Foxglove app over its WebSocket '
                        f'protocol on PORT (default {foxglove_live.DEFAULT_PORT}; 0: a free '
                        'one) with a robot_markers node for its 3D panel: '
                        'periwave_ros/foxglove_live.py')
    trial_runner.add_session_arguments(parser)
    return parser.parse_args(argv)


def _foxglove_port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f'{text!r}: a TCP port within [0, 65535] (0: a free one)')
    return port


# bringup option -> the gait_generator parameter it sets (checked against that spec)
GAIT_OPTIONS = (('frequency', '--frequency'), ('a_vert_deg', '--a-vert-deg'),
                ('phi', '--phi'), ('delta_l', '--delta-l'), ('ramp_time', '--ramp-time'),
                ('cycles', '--cycles'))


def gait_options_given(argv: Sequence[str]) -> List[str]:
    """Return the gait options written in ``argv`` (bringup's own arguments), as written."""
    probe = argparse.ArgumentParser(add_help=False)
    for _, option in GAIT_OPTIONS:
        probe.add_argument(option, default=argparse.SUPPRESS)
    try:
        given, _ = probe.parse_known_args(list(argv))
    except SystemExit:  # the full parser has accepted argv already; be safe all the same
        return []
    return [option for name, option in GAIT_OPTIONS if hasattr(given, name)]


def no_operator(args, protocol) -> Optional[str]:
    """
    Say why a protocol session cannot run without a terminal to answer it (None if it can).

    Without ``--auto`` each trial waits for Enter; a protocol with an outcome asks y/n after
    each trial (on the twin, ``--world``, twin/climbed answers). With stdin not a terminal
    (``< /dev/null``, a pipe, a service manager) nobody can answer: refused at once.
    """
    try:
        terminal = os.isatty(sys.stdin.fileno())
    except (AttributeError, ValueError, OSError):  # no stdin at all
        terminal = False
    if terminal:
        return None
    if not args.auto:
        return ('--protocol without --auto waits for Enter before each trial, and stdin is not '
                'a terminal: nobody can press it. Pass --auto to start each trial at once')
    if protocol.outcome != 'none' and not args.world:
        return (f'protocol {protocol.name} asks the operator for the outcome of each trial '
                f'({protocol.outcome}), and stdin is not a terminal: nobody can answer. Run '
                'it from a terminal, or on the twin (--world), whose twin/climbed answers')
    return None


def _refused(option: str, error: ParamError) -> ArgError:
    return ArgError(f'{option} = {error.value!r}: {error.problem}')


def check_args(args) -> None:
    """
    Check every option before anything starts; raise ArgError naming option, value and bound.

    The gait options go through the gait_generator's own specs and its feasibility check,
    ``--baud`` through the bridge's, the virtual bus options through its control table: the
    bounds are stated once, where the nodes enforce them.
    """
    changes = {}
    for name, option in GAIT_OPTIONS:
        value = getattr(args, name)
        try:
            changes[name] = check_value(config.GAIT_TABLE.specs[name], value)
        except ParamError as error:
            raise _refused(option, error) from None
    if args.cycles < 1:
        raise ArgError(f'--cycles = {args.cycles}: must be at least 1')
    if not args.frequency > 0.0:
        raise ArgError(f'--frequency = {args.frequency!r} Hz: must be above 0 for a trial of '
                       'cycles')
    try:
        config.GAIT_TABLE.candidate(config.GAIT_TABLE.defaults(), changes)
    except ParamError as error:
        raise ArgError('the gait asked for is not feasible: '
                       + error.problem.removeprefix('refused because ')) from None
    try:
        BRIDGE_TABLE.candidate(BRIDGE_TABLE.defaults(), {'baud_rate': args.baud})
    except ParamError as error:
        raise _refused('--baud', error) from None
    if args.port is None:
        if args.baud not in ct.BAUD_CODES:
            raise ArgError(f'--baud = {args.baud}: the virtual bus offers '
                           + ', '.join(str(b) for b in sorted(ct.BAUD_CODES)) + ' bit/s')
        entry = ct.RETURN_DELAY_TIME  # in steps of 2 us
        low, high = 2.0 * entry.minimum, 2.0 * entry.maximum
        if not low <= args.return_delay_us <= high:  # also refuses nan
            raise ArgError(f'--return-delay-us = {args.return_delay_us!r}: must be within '
                           f'[{low:g}, {high:g}] us (RETURN_DELAY_TIME, 2 us steps)')
    if args.virtual_bus_priority:
        if args.port is not None or args.world:
            raise ArgError(f'--virtual-bus-priority = {args.virtual_bus_priority}: only for the '
                           'bare virtual bus (not with --port or --world)')
        if not 0 <= args.virtual_bus_priority <= realtime.MAX_PRIORITY:
            raise ArgError(f'--virtual-bus-priority = {args.virtual_bus_priority}: must be '
                           f'within [0, {realtime.MAX_PRIORITY}]')
    if args.twin_params:
        if not args.world:
            raise ArgError(f'--twin-params {args.twin_params}: only with --world (the twin)')
        from periwave_ros.core.twin import params_file
        try:  # the twin would refuse it after the stack came up
            params_file.load(args.twin_params)
        except params_file.ParamsFileError as error:
            raise ArgError(f'--twin-params: {error}') from None
    for option, value in (('--homing-timeout', args.homing_timeout),
                          ('--timeout', args.timeout)):
        if value is not None and not 0.0 < value < math.inf:
            raise ArgError(f'{option} = {value!r} s: must be a finite number above 0')


def other_stack(node_names: Sequence[str], publishers: Mapping[str, Sequence[str]],
                own_nodes: Mapping[str, int], own_publishers: Mapping[str, int]) -> List[str]:
    """
    Say what in the graph belongs to another stack; empty if nothing does.

    ``node_names``: every fully qualified node name the graph shows (duplicates kept);
    ``publishers``: the publishing node names per topic. ``own_nodes`` / ``own_publishers``
    map the names and topics to watch to how many of them are ours.
    """
    found = []
    for name, ours in own_nodes.items():
        seen = sum(1 for n in node_names if n == name)
        if seen > ours:
            found.append(f'node {name}' + (f' ({seen} of that name, {ours} ours)'
                                           if ours else ''))
    for topic, ours in own_publishers.items():
        names = list(publishers.get(topic, ()))
        if len(names) > ours:
            others = len(names) - ours
            found.append(f'{others} other publisher{"s" if others > 1 else ""} of {topic} '
                         f'(nodes: {", ".join(sorted(_shown(n) for n in names))})')
    return found


UNKNOWN_TEXT = 'name not yet known'


def _shown(node_name: str) -> str:
    return UNKNOWN_TEXT if node_name == '_NODE_NAME_UNKNOWN_' else node_name


def check_domain(monitor: TrialMonitor, *, allow: bool,
                 wait_s: float = DISCOVERY_WAIT_S) -> None:
    """
    Before any node of ours exists: raise DomainError if another stack is in the domain.

    Listens for ``wait_s`` (the executor spins the monitor meanwhile) and refuses as soon as
    something is found; with ``allow`` it only warns.
    """
    watched = {monitor.qualified(name): 0 for name in STACK_NODES}
    watched[monitor.get_fully_qualified_name()] = 1  # the monitor itself
    topics = {monitor.resolve_topic_name(topic): 0 for topic in MOTOR_PATH_TOPICS}
    domain = monitor.context.get_domain_id()
    deadline = time.monotonic() + wait_s
    first_seen = motor_seen = None
    while True:
        found = other_stack(*monitor.graph(), watched, topics)
        now = time.monotonic()
        text = '; '.join(found)
        if found and first_seen is None:
            first_seen = now
        if motor_seen is None and any(n in text for n in GOAL_SOURCES):
            motor_seen = now
        # the rest of the other stack, and the node names, follow its first endpoint by a
        # moment: listen a little longer, to say all that is there. A recorder, a player or a
        # bridge alone may be the first seen of a stack whose gait is another participant
        # (bringup runs the bridge and the recorder in processes of their own): then listen
        # on, and count the moment from the first endpoint of the goals' source
        since = now - (motor_seen if motor_seen is not None else first_seen or now)
        settled = bool(found) and (motor_seen is not None or now >= deadline) \
            and since > SETTLE_S
        if settled and (UNKNOWN_TEXT not in text or since > NAMES_WAIT_S):
            text = f'another periwave stack is in ROS_DOMAIN_ID {domain}: ' + '; '.join(found)
            if not allow:
                raise DomainError(
                    text + '. Each bridge would follow both gaits. Stop it, give this trial '
                    'a ROS_DOMAIN_ID of its own, or pass --allow-shared-domain (a stack that '
                    'was killed stays listed until its DDS lease runs out, about 20 s).')
            print(f'[WARN] {text} (--allow-shared-domain: starting anyway)', file=sys.stderr)
            return
        if not found and now >= deadline:
            return
        check_stop()
        time.sleep(0.05)


_STOP: List[Optional[StopSignals]] = [None]  # the running trial's signals (main sets it)


def check_stop() -> None:
    """Raise KeyboardInterrupt here if a stop signal came (the handler itself raises nothing)."""
    if _STOP[0] is not None:
        _STOP[0].check()


def wait_for(predicate, timeout, what, *, monitor: Optional['TrialMonitor'] = None,
             quiet: bool = False):
    """
    Poll ``predicate`` (the executor spins in its own thread) or raise TrialError.

    With ``monitor``, another stack found in the domain meanwhile raises DomainError, and a
    process of the stack that ended (:meth:`TrialMonitor.watch_process`) TrialError; with
    ``quiet``, a timeout just returns.
    """
    deadline = time.monotonic() + timeout
    while not predicate():
        check_stop()
        if monitor is not None and monitor.conflict is not None:
            raise DomainError(monitor.conflict)
        ended = None if monitor is None else monitor.ended_process()
        if ended is not None:
            raise TrialError(ended)
        if time.monotonic() > deadline:
            if quiet:
                return
            raise TrialError(f'timed out after {timeout:.0f} s waiting for {what}')
        time.sleep(0.02)


LAYOUTS = ('single', 'bridge_alone', 'motor_path', 'bridge_process')
BRIDGE_CHILD = '--bridge-child'  # python -m periwave_ros.bringup --bridge-child PID --ros-args ..
BRIDGE_PROCESS_START_S = 30.0  # imports, DDS and the bridge's start-up (ping, profiles), loaded
BRIDGE_PROCESS_STOP_S = 10.0  # its exit path: torque off confirmed by every servo, port closed
PORT_TORQUE_OFF_MARGIN_S = 0.05  # patient replies when bringup turns torque off on the port itself
# the gait ticks this long before the bridge's control cycle: time for the targets to pass the
# kinematics and reach the bridge (about 1 ms here), so the cycle writes goals stamped
# GAIT_LEAD_S before, not up to a period before
GAIT_LEAD_S = 0.0025
SWITCH_INTERVAL_S = 0.001  # GIL hand-over between the executor threads (Python's default 5 ms)
SPIN_POLL_S = 0.1  # an idle executor thread looks at its stop flag this often
RECORDER_CALL_S = 30.0  # the recorder process starts (imports, DDS) within this, loaded
SPINNERS_STOP_S = 30.0  # an executor thread ends its callback within this, however loaded


class Spinners:
    """
    Executor threads of one context: each group of nodes spins on a thread of its own.

    ``events``: rclpy's EventsExecutor instead of the SingleThreadedExecutor. The latter
    rebuilds the wait set of every entity of its nodes on each wake-up (0.3-0.7 ms here for
    bringup's nodes, at about a thousand wake-ups a second with the bridge at 200 Hz); the
    former waits on events from the middleware and costs a third of the CPU for the same
    nodes. It is rclpy's experimental executor and it does not consult callback groups, so
    it spins only nodes without a :class:`~periwave_ros.thread_intake.ThreadIntake` (not the
    bridge): ``--layout bridge_process``.
    """

    def __init__(self, context: Context, events: bool = False):
        self._context = context
        self._events = events
        self._executors: Dict[str, Executor] = {}
        self._threads: List[threading.Thread] = []
        self._stop = threading.Event()

    def spin(self, name: str, nodes: Sequence[Node]) -> None:
        """
        Add ``nodes`` to the executor ``name``, starting its thread if it is new.

        An EventsExecutor takes its nodes before its thread starts (whether it may be given
        a node while it spins is not documented): one call per name.
        """
        executor = self._executors.get(name)
        if executor is not None:
            if self._events:
                raise ValueError(f'executor {name!r} spins already: an EventsExecutor takes '
                                 'its nodes before it starts')
            for node in nodes:
                executor.add_node(node)
            return
        kind = EventsExecutor if self._events else SingleThreadedExecutor
        executor = kind(context=self._context)
        self._executors[name] = executor
        for node in nodes:
            executor.add_node(node)
        thread = threading.Thread(target=self._spin, args=(executor,), name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _spin(self, executor: Executor) -> None:
        # not executor.spin(): shutdown() would destroy the executor under a running callback
        while not self._stop.is_set() and self._context.ok():
            executor.spin_once(timeout_sec=SPIN_POLL_S)

    def alive(self) -> bool:
        """Tell whether every executor thread still spins."""
        return bool(self._threads) and all(t.is_alive() for t in self._threads)

    def shutdown(self, timeout_s: float) -> bool:
        """
        Let every thread finish its callback and stop, then shut the executors down.

        Ordered: an executor is shut down only once its thread has ended (each gets
        ``timeout_s``, however loaded the machine). Return whether every thread ended: if one
        has not, nothing is shut down and the caller must not destroy the nodes it spins
        (that thread would use them: InvalidHandle).
        """
        self._stop.set()
        for executor in self._executors.values():
            executor.wake()
        for thread in self._threads:
            thread.join(timeout=timeout_s)
        if any(thread.is_alive() for thread in self._threads):
            return False
        for executor in self._executors.values():
            executor.shutdown(timeout_sec=timeout_s)
        return True


def spin_stack(spinners: Spinners, *, gait: Node, kinematics: Node, bridge: Node,
               recorder: Optional[Node], layout: str) -> None:
    """
    Spin the stack's nodes on the threads of ``layout`` (the monitor spins on 'watch').

    'single': one executor thread for every node. 'bridge_alone': the bridge on a thread of
    its own (its ~3 ms wait on the port then holds up no gait tick), gait and kinematics on
    one, monitor and recorder on another; 'motor_path': gait, kinematics and bridge on one
    thread. Both are meant to be used with :func:`align_gait_to_bridge` (the cycle then
    writes the goals ~2.5 ms after their stamp instead of 0-10 ms). Measured on this loaded
    2-core machine (benchmarks/bench_latency.py, load 5-8) they were worse than 'single':
    the threads share one GIL, the bridge's cycle grows from ~5.5 to ~8 ms and goals queue
    behind it. Hence 'single' was the default of the three; the others are there to measure
    on a quieter machine. 'bridge_process' (the default now, measured best): the bridge
    is not in this process (:func:`start_bridge_process`), its control thread shares a GIL
    with none of these; gait and kinematics spin on a thread of their own (an EventsExecutor
    when ``spinners`` has them: :class:`Spinners`).
    """
    others = [recorder] if recorder is not None else []
    if layout == 'bridge_process':  # the bridge runs elsewhere: start_bridge_process
        spinners.spin('motor_path', [gait, kinematics] + others)
        return
    if layout == 'single':
        spinners.spin('watch', [gait, kinematics, bridge] + others)
        return
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if layout == 'bridge_alone':
        spinners.spin('motor_path', [gait, kinematics])
        spinners.spin('bridge', [bridge])
    else:
        spinners.spin('motor_path', [gait, kinematics, bridge])
    spinners.spin('watch', others)


def start_bridge_process(port: str, baud: int, calibration_file: Optional[str],
                         ros_args: Optional[List[str]] = None,
                         child: Optional[List[str]] = None) -> subprocess.Popen:
    """
    Start ``dynamixel_bridge`` in a process of its own (``--layout bridge_process``).

    The node is the one ``ros2 run periwave_ros dynamixel_bridge`` starts (autostart: it opens
    the port and pings before it spins), with bringup's ``--ros-args`` (remappings, a
    control_rate) and then the port, baud rate and calibration file bringup chose. Its own
    session, as the virtual bus: a terminal's Ctrl-C reaches bringup alone, which turns torque
    off through the bridge's service and then stops it (:func:`stop_bridge_process`); it also
    ends when bringup dies (SIGTERM from the kernel, SIGKILL of bringup included), and its own
    exit path turns torque off then (Linux's PR_SET_PDEATHSIG: the kernel sends SIGTERM; the
    bridge has no poll of its parent). ``child``: the command before the ROS arguments (a
    benchmark's instrumented bridge); by default this module's ``--bridge-child``.
    """
    params = ['--ros-args', '-p', f'port:={port}', '-p', f'baud_rate:={int(baud)}',
              '-p', 'autostart:=true']  # it must come up: bringup waits for it
    if calibration_file is not None:
        params += ['-p', f'calibration_file:={calibration_file}']
    if child is None:
        child = [sys.executable, '-m', 'periwave_ros.bringup', BRIDGE_CHILD, str(os.getpid())]
    command = list(child) + ros_arguments(ros_args) + params
    return subprocess.Popen(command, start_new_session=True)


def stop_bridge_process(process: subprocess.Popen,
                        timeout_s: float = BRIDGE_PROCESS_STOP_S) -> Optional[str]:
    """
    Stop the bridge process (SIGTERM: its exit path turns torque off); None if it ended well.

    Otherwise the problem, for the caller to print: a non-zero exit status (the bridge exits 1
    when its exit path could not confirm torque off on every servo), or a process that had to
    be killed after ``timeout_s``.
    """
    if process.poll() is None:
        process.terminate()
    try:
        status = process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        return (f'the bridge process did not stop within {timeout_s:g} s and was killed: '
                'torque off not confirmed')
    if status != 0:
        return (f'the bridge process ended with exit status {status}: torque off on its exit '
                'not confirmed (its log above says why)')
    return None


def run_bridge_child(argv: List[str]) -> int:
    """Run the bridge process of :func:`start_bridge_process` (``PARENT_PID --ros-args ...``)."""
    from periwave_ros import dynamixel_bridge
    from periwave_ros.virtual_servos import exit_with_parent
    if not exit_with_parent(int(argv[0])):
        return 0
    try:
        dynamixel_bridge.main(['dynamixel_bridge'] + argv[1:])
    except SystemExit as done:
        return done.code or 0
    return 0


def _timer_with_period(node: Node, period_s: float):
    period_ns = int(float(period_s) * 1e9)  # as rclpy's create_timer computes it
    for timer in node.timers:
        if abs(timer.timer_period_ns - period_ns) <= 1:
            return timer
    return None


def align_gait_to_bridge(gait: Node, bridge: Node, lead_s: float = GAIT_LEAD_S,
                         attempts: int = 5) -> Optional[float]:
    """
    Restart the gait's timer so that it ticks ``lead_s`` before each bridge control cycle.

    Both are periodic timers on one clock with the same period, so the phase set here holds
    for the trial. Returns the lead reached [s], or None when the rates differ (or either
    timer is not found): then nothing is changed.
    """
    rate = gait.get_parameter('publish_rate').value
    if rate != bridge.get_parameter('control_rate').value:
        return None
    period_ns = int(1e9 / rate)
    gait_timer = _timer_with_period(gait, 1.0 / rate)
    bridge_timer = _timer_with_period(bridge, 1.0 / rate)
    if gait_timer is None or bridge_timer is None:
        return None
    lead_ns = int(lead_s * 1e9)
    lead = None
    for _ in range(attempts):
        # reset() makes the next tick one period from now: reset one period (plus the lead)
        # before a bridge cycle
        wait_ns = (bridge_timer.time_until_next_call() - lead_ns) % period_ns
        time.sleep(wait_ns * 1e-9)
        gait_timer.reset()
        lead = ((bridge_timer.time_until_next_call() - gait_timer.time_until_next_call())
                % period_ns) * 1e-9
        if abs(lead - lead_s) < 0.0005:
            break
    return lead


def run_trial(args, ros_args, stop: StopSignals, protocol=None) -> int:
    """Run one trial (or, with ``protocol``, its whole plan); return the exit status."""
    context = Context()
    init_ros(ros_args, context=context, signal_handler_options=SignalHandlerOptions.NO)
    bus = None
    nodes = []
    spinners = Spinners(context, events=args.layout == 'bridge_process')
    bridge = None
    bridge_process = None
    bridge_came_up = False
    bag_path = None
    scratch = None
    status = 1
    interrupted = None
    torque_text = 'torque was never on'
    recorder_process = None
    try:
        monitor = TrialMonitor(context)
        nodes.append(monitor)
        spinners.spin('watch', [monitor])
        # before any node of ours publishes: a second stack would drive these motors, and
        # our gait would drive its motors
        check_domain(monitor, allow=args.allow_shared_domain)
        if args.foxglove is not None:  # the live view, on an executor thread of its own
            try:
                nodes += foxglove_live.start(context, args.foxglove, spinners)
            except foxglove_live.FoxgloveLiveError as error:
                raise TrialError(str(error)) from None
        port = args.port
        if port is None:
            bus, port = start_virtual_servos(args)
            print(f'virtual servo bus: 8 axes (IDs 1-8, four 2XL430-W250T) on {port}'
                  + ('' if args.no_pace else f', paced at {args.baud} bit/s')
                  + f' (pid {bus.pid})')
        gait = GaitGeneratorNode(context=context, parameter_overrides=[
            Parameter('frequency', value=args.frequency),
            Parameter('a_vert_deg', value=args.a_vert_deg),
            Parameter('phi', value=args.phi), Parameter('delta_l', value=args.delta_l),
            Parameter('ramp_time', value=args.ramp_time), Parameter('cycles', value=args.cycles)])
        nodes.append(gait)
        kinematics = CableKinematicsNode(context=context)
        nodes.append(kinematics)
        bridge_params = [Parameter('port', value=port), Parameter('baud_rate', value=args.baud)]
        calibration = None
        if bus is not None:
            # the virtual robot's calibration lives and dies with it: never in the lab's
            # calibration file, which the real robot's next start-up reads
            scratch = tempfile.mkdtemp(prefix='periwave_virtual_')
            calibration = os.path.join(scratch, 'calibration.yaml')
            bridge_params.append(Parameter('calibration_file', value=calibration))
        if args.layout == 'bridge_process':
            bridge_process = start_bridge_process(port, args.baud, calibration, ros_args)
            monitor.watch_process('dynamixel_bridge', bridge_process)
        else:
            bridge = DynamixelBridgeNode(context=context, parameter_overrides=bridge_params)
            nodes.append(bridge)
        if protocol is not None or not args.no_record:
            # the recorder runs in a process of its own, as rosbag2 would: its start (a
            # subscription per topic) and every message it records (the pose at the mocap
            # rate, the twin's topics) then cost this process's threads, the bridge's control
            # thread among them, nothing
            recorder_process = trial_runner.start_recorder_process(args.bag_dir, ros_args)
        if bridge is not None:
            bridge.start()  # opens the port, pings, aligns goals; raises BridgeStartupError
        spin_stack(spinners, gait=gait, kinematics=kinematics, bridge=bridge,
                   recorder=None, layout=args.layout)  # it records in its own process
        if not args.allow_shared_domain:
            monitor.watch_domain({monitor.qualified(name): 1 for name in MOTOR_PATH_NODES},
                                 {monitor.resolve_topic_name(t): 1 for t in MOTOR_PATH_TOPICS})
        if recorder_process is not None and protocol is None:
            bag_path = recorder_call(monitor, 'start')
            print(f'recording to {bag_path}')
            wait_recorded(monitor)

        try:
            wait_for(lambda: monitor.bridge_state not in (None, 'starting'),
                     10 if bridge_process is None else BRIDGE_PROCESS_START_S,
                     'the bridge to come up', monitor=monitor)
        except TrialError:
            if bridge_process is not None and bridge_process.poll() is not None:
                raise BridgeProcessEnded(
                    f'the bridge process ended with exit status {bridge_process.returncode} '
                    'before it came up: torque was never on') from None
            raise
        bridge_came_up = True
        if bus is not None:
            # the virtual robot powers up at its reference pose, wherever its encoders are:
            # take that as the calibration, as a lab does once with the robot held straight
            reply = monitor.call(Trigger, '/dynamixel_bridge/capture_calibration',
                                 Trigger.Request())
            if not reply.success:
                raise TrialError(f'calibration refused: {reply.message}')
            print(f'calibration: {reply.message}')
        monitor.check_domain_now()  # the last look before torque on
        torque_text = 'torque off not confirmed'
        reply = monitor.call(SetBool, '/dynamixel_bridge/enable_torque',
                             SetBool.Request(data=True))
        if not reply.success:
            raise TrialError(f'torque on refused: {reply.message}')
        print(f'torque on: {reply.message}')
        # homing: the servos move to the neutral pose first (the bridge slews a goal that far
        # from the held position at goal_catch_up_speed)
        wait_for(lambda: monitor.near_neutral(gait.generator.neutral()), args.homing_timeout,
                 'the servos to reach the neutral pose', monitor=monitor)
        if bridge is not None and args.layout != 'single':
            lead = align_gait_to_bridge(gait, bridge)
            if lead is not None:
                print(f'goal path: the gait ticks {lead * 1e3:.1f} ms before each bridge cycle')
        if protocol is not None:
            # trial_runner drives the nodes through their services, as with nodes run by hand
            status = trial_runner.run_session(context, protocol,
                                              trial_runner.session_options(args), stop=stop)
            confirmed, torque_text = torque_off(monitor)
            print(f'torque off: {torque_text}')
            status = status if confirmed or status else 1
        else:
            monitor.tracking = TrackingStats()  # the trial's error starts with the wave
            reply = monitor.call(Trigger, '/gait_generator/start', Trigger.Request())
            if not reply.success:
                raise TrialError(f'gait start refused: {reply.message}')
            trial_s = args.cycles / args.frequency + 2 * args.ramp_time
            print(f'walking {args.cycles} cycles at {args.frequency:g} Hz '
                  f'(A_vert {args.a_vert_deg:g} deg, phi {args.phi:.4g} rad, '
                  f'delta_l {args.delta_l:g} m): about {trial_s:.0f} s')
            timeout = args.timeout if args.timeout is not None else trial_s + 30.0
            wait_for(lambda: monitor.gait_state == 'finished' or monitor.faults, timeout,
                     'the gait to finish')
            if monitor.faults:
                monitor.call(Trigger, '/gait_generator/stop', Trigger.Request())
                raise TrialError('fault during the trial: ' + '; '.join(monitor.faults))
            wait_for(lambda: False, 0.3, '', quiet=True)  # the last samples, at the neutral pose
            confirmed, torque_text = torque_off(monitor)
            print(f'torque off: {torque_text}')
            if recorder_process is not None:
                bag_path = recorder_call(monitor, 'stop')
            status = 0 if confirmed else 1
            print_summary(monitor, bridge, bag_path, args)
            if monitor.cycles < args.cycles:
                print(f'only {monitor.cycles} of {args.cycles} cycles ran', file=sys.stderr)
                status = 1
    except TrialError as error:
        print(f'[ERROR] {error}', file=sys.stderr)
    except DomainError as error:
        print(f'[FATAL] {error}', file=sys.stderr)
        status = 2
    except BridgeStartupError as error:
        print(f'[FATAL] the bridge cannot start: {error}', file=sys.stderr)
        status = 2
    except BridgeProcessEnded as error:
        print(f'bringup: {error}', file=sys.stderr)  # one [FATAL] line: the bridge's own
        status = 2
    except STARTUP_ERRORS + (DuplicateNodeError,) as error:
        print(f'[FATAL] {error}', file=sys.stderr)
        status = 2
    except (BagError, OSError) as error:
        print(f'[FATAL] cannot record the trial: {error}', file=sys.stderr)
        status = 2
    except KeyboardInterrupt as error:
        stop.hold()  # a second Ctrl-C must not cut the torque-off below short
        interrupted = str(error) or 'Ctrl-C'
        status = 130
        if spinners.alive() and (bridge is not None or (
                bridge_came_up and bridge_process.poll() is None)):
            # through the bridge's service, so the line printed below says what it confirmed
            _, torque_text = torque_off(monitor)
    finally:
        # a second Ctrl-C or SIGTERM must not cut the clean-up short
        stop.hold()
        # stop the executors first, so no bridge cycle runs while the port closes
        stopped = spinners.shutdown(timeout_s=SPINNERS_STOP_S)
        if bridge is not None:
            bridge.close()  # torque off first, port released (idempotent)
        if bridge_process is not None:  # before the bus stops: its exit path turns torque off
            ended = bridge_process.poll() is not None  # not stopped by us
            problem = stop_bridge_process(bridge_process)
            if ended and bridge_came_up:
                problem = f'{problem or "the bridge process ended"} during the trial'
            if problem is not None and bridge_came_up:  # a start-up failure is said above
                # nobody holds the port now: the servos would keep their torque and last goal
                confirmed, text = torque_off_on_port(port, args.baud, monitor.servo_ids)
                problem += '; ' + (
                    f'bringup turned torque off through the port itself: {text}' if confirmed
                    else f'torque off not confirmed ({text}; the servos hold their last goal: '
                    'turn torque off by hand or power them down)')
                print(f'[ERROR] {problem}', file=sys.stderr)
                status = status or 1
        if recorder_process is not None:
            trial_runner.stop_recorder_process(recorder_process)  # closes its bag cleanly
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
        if stopped:  # else a thread still spins them: left to the process's exit
            for node in nodes:
                node.destroy_node()
        rclpy.try_shutdown(context=context)
        if bus is not None:
            stop_virtual_servos(bus)
    if interrupted is not None:
        bags = bag_text(bag_path) if protocol is None else (
            f'the trial bags are under {os.path.abspath(args.bag_dir)} (the lines above say '
            'what became of each)')
        print(f'interrupted by {interrupted}: {torque_text}; {bags}', file=sys.stderr)
    return status


def torque_off_on_port(port: str, baud: int, expected: Iterable[int] = ()) -> Tuple[bool, str]:
    """
    Turn torque off on the port itself, once the bridge process has ended and let it go.

    The last resort of a trial whose bridge died: a broadcast write of TORQUE_ENABLE 0, a
    broadcast ping to find who is on the bus, then a confirmed write of 0 and a read back for
    each servo found or ``expected`` (those the bridge reported on). Return (confirmed, what was
    done): confirmed only if there was a servo to turn off and every one reads torque off.
    """
    bus = DxlBus(port, baud, timeout_margin=PORT_TORQUE_OFF_MARGIN_S, retries=2)
    try:
        bus.open_port()
    except DxlError as error:
        return False, f'cannot open the port: {error}'
    try:
        errors = bus.torque_off_all(ids=())  # the broadcast first: no servo waits for a ping
        found = sorted(set(bus.broadcast_ping()) | set(expected))
        errors += bus.torque_off_all(found)
        still_on = []
        for dxl_id in found:
            try:
                if bus.read(dxl_id, ct.TORQUE_ENABLE) != 0:
                    still_on.append(str(dxl_id))
            except DxlError as error:
                errors.append(error)
                still_on.append(f'{dxl_id} (no answer)')
    except DxlError as error:
        return False, f'{port}: {error}'
    finally:
        bus.close(torque_off=False)
    if not found:
        return False, 'no servo answered a broadcast ping' + (f' ({errors[0]})' if errors else '')
    if still_on:
        return False, ('torque off broadcast, but not read back from ID ' + ', '.join(still_on))
    return True, 'torque off, read back from IDs ' + ', '.join(str(i) for i in found)


def torque_off(monitor: TrialMonitor) -> Tuple[bool, str]:
    """Turn torque off through the bridge's service; return (confirmed, what it answered)."""
    try:
        reply = monitor.call(SetBool, '/dynamixel_bridge/enable_torque',
                             SetBool.Request(data=False), timeout=3.0)
    except TrialError as error:
        return False, f'torque off not confirmed: {error}'
    if reply.success:
        return True, reply.message
    return False, f'torque off not confirmed: {reply.message}'


def wait_recorded(monitor: TrialMonitor, timeout: float = RECORDER_CALL_S) -> None:
    """Wait until the recorder subscribes to the motor path and the pose; warn if it does not."""
    topics = [monitor.resolve_topic_name(t) for t in MOTOR_PATH_TOPICS + (DEFAULT_MOCAP_TOPIC,)]
    wait_for(lambda: not unrecorded(monitor, topics), timeout, '', quiet=True)
    missing = unrecorded(monitor, topics)
    if missing:
        print(f'[WARN] the recorder has not subscribed to {", ".join(missing)} within '
              f'{timeout:g} s: the start of the trial may be missing from the bag',
              file=sys.stderr)


def recorder_call(monitor: TrialMonitor, what: str) -> str:
    """Start or stop the recorder process's bag; return the bag's path."""
    reply = monitor.call(Trigger, f'/bag_recorder/{what}', Trigger.Request(),
                         timeout=RECORDER_CALL_S)
    if not reply.success:
        raise TrialError(f'the recorder cannot {what} a bag: {reply.message}')
    return reply.message


def bag_text(bag_path) -> str:
    """Say whether the trial's bag was closed with its metadata."""
    if bag_path is None:
        return 'no bag'
    if os.path.exists(os.path.join(str(bag_path), 'metadata.yaml')):
        return f'bag closed: {bag_path}'
    return f'bag not closed cleanly: bag_tool repair {bag_path}'


def start_virtual_servos(args) -> Tuple[subprocess.Popen, str]:
    """
    Start ``virtual_servos`` in a process of its own; return (process, device path).

    Its own process, not a thread: the servos must answer within the bridge's short packet
    timeout, which a thread sharing this interpreter's GIL with the executor cannot promise.
    Its own session, so a terminal's Ctrl-C reaches bringup alone (which stops it after the
    bridge has turned torque off); ``--parent-pid`` makes it end with bringup, however
    bringup ends.
    """
    module = 'periwave_ros.twin' if args.world else 'periwave_ros.virtual_servos'
    command = [sys.executable, '-m', module, '--ids', '1-8',
               '--baud', str(args.baud), '--return-delay-us', str(args.return_delay_us),
               '--parent-pid', str(os.getpid())] + ([] if args.no_pace else ['--pace']) + (
        ['--priority', str(args.virtual_bus_priority)] if args.virtual_bus_priority else []) + (
        ['--params-file', args.twin_params] if args.world and args.twin_params else []) + (
        ['--ros-args', '-p', f'world:={args.world}'] if args.world else [])
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True,
                               start_new_session=True)
    try:
        start_s = TWIN_START_S if args.world else VIRTUAL_BUS_START_S
        ready, _, _ = select.select([process.stdout], [], [], start_s)
        line = process.stdout.readline().strip() if ready else ''
        if not line.startswith('/dev/'):
            raise TrialError(f'{module.split(".")[-1]} did not start within {start_s:g} s '
                             f'(printed {line!r})')
    except BaseException:
        stop_virtual_servos(process)
        raise
    return process, line


def stop_virtual_servos(process: subprocess.Popen) -> None:
    """Stop the virtual bus process and wait for it (kill it if it does not stop)."""
    process.terminate()
    try:
        process.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    if process.stdout is not None:
        process.stdout.close()


def print_summary(monitor: TrialMonitor, bridge: Optional[DynamixelBridgeNode], bag_path,
                  args) -> None:
    """Print the trial summary: cycles, tracking error, bridge timing, faults, bag."""
    print('\n== trial summary')
    print(f'cycles run: {monitor.cycles} of {args.cycles}')
    print('tracking error, joint_states vs joint_targets at the same stamp:')
    print(f'  {"joint":<16} {"rms":>9} {"max":>9}  samples')
    for name, unit, rms, peak, count in monitor.tracking.rows():
        print(f'  {name:<16} {rms:>7.3f} {unit:<3} {peak:>7.3f} {unit:<3} {count}')
    if bridge is not None:
        figures, age = bridge.stats.summary(), ''
    else:
        figures, age = bridge_process_figures(monitor)
    if figures is None:
        print('bridge cycles: unknown (no diagnostics from the bridge process)')
    else:
        print(f'bridge cycles: {figures["cycles"]}, missed {figures["missed_cycles"]}; cycle '
              f'time median {float(figures["cycle_median_ms"]):.2f} ms, p99 '
              f'{float(figures["cycle_p99_ms"]):.2f} ms, max '
              f'{float(figures["cycle_max_ms"]):.2f} ms{age}')
    print('faults: ' + ('; '.join(monitor.faults) if monitor.faults else 'none'))
    if len(monitor.poses) > 1 and monitor.cycles:
        dx = monitor.poses[-1][0] - monitor.poses[0][0]
        print(f'{DEFAULT_MOCAP_TOPIC}: the body moved {dx:+.3f} m along x over '
              f'{monitor.cycles} cycles: {dx / 0.75 / monitor.cycles:+.3f} BL/cyc '
              '(body length 0.75 m)')
    if bag_path is not None:
        print(f'bag: {bag_path}  (bag_tool info {bag_path})')


# CycleStats.summary() key -> the bridge's diagnostics key of the same figure
_SUMMARY_KEYS = {'cycles': 'cycles', 'missed_cycles': 'missed_cycles',
                 'cycle_median_ms': 'cycle_time_median_ms', 'cycle_p99_ms': 'cycle_time_p99_ms',
                 'cycle_max_ms': 'cycle_time_max_ms'}


def bridge_process_figures(monitor: TrialMonitor,
                           fresh_s: float = 2.5) -> Tuple[Optional[Dict[str, str]], str]:
    """
    Return a bridge process's cycle figures (CycleStats.summary()'s keys) and their age text.

    From its next diagnostics: waits up to ``fresh_s`` for some newer than the call (the
    bridge publishes them at 1-2 Hz), so the figures cover the trial to its end; else the
    text says how old the last ones are. (None, '') if none came, or some figure is missing.
    """
    asked = time.monotonic()
    wait_for(lambda: (monitor.bridge_figures_at or 0.0) > asked, fresh_s, '', quiet=True)
    values = monitor.bridge_figures
    if not all(key in values for key in _SUMMARY_KEYS.values()):
        return None, ''
    age = '' if monitor.bridge_figures_at > asked else (
        f' (its diagnostics of {time.monotonic() - monitor.bridge_figures_at:.1f} s ago)')
    return {ours: values[theirs] for ours, theirs in _SUMMARY_KEYS.items()}, age


def main(argv=None) -> int:
    """Run the main job; exit status 0 when the trial ran as asked."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == [BRIDGE_CHILD]:  # the bridge of --layout bridge_process
        return run_bridge_child(argv[1:])
    # progress lines in time and whole, between the nodes' log lines, also through a pipe
    # (``bringup | tee trial.log``): a block-buffered stdout split them mid-line
    if hasattr(sys.stdout, 'reconfigure'):
        sys.stdout.reconfigure(line_buffering=True)
    full = ['bringup'] + argv
    try:
        own = remove_ros_args(full)[1:]
    except ROS_ARGUMENT_ERRORS as error:
        print(f'[FATAL] {describe_ros_argument_error(error)}', file=sys.stderr)
        return 2
    args = parse_args(own)
    protocol = None
    if args.protocol is not None:  # refused before anything starts, like the options
        try:
            protocol = trial_runner.load_protocol(args.protocol, args.pose_topic)
        except (trial_runner.proto.ProtocolError, OSError) as error:
            print(f'[FATAL] protocol refused: {error}', file=sys.stderr)
            return 2
        given = gait_options_given(own)
        if given:  # the protocol sets the gait of every trial: these would be ignored
            print(f'[FATAL] {", ".join(given)} beside --protocol: the protocol sets the gait '
                  'of each trial (its fixed and grid values); change them in the protocol '
                  'file, or run one trial without --protocol', file=sys.stderr)
            return 2
        print(protocol.plan_text(), flush=True)
        if args.check:
            return 0
        if args.no_record:
            print('[FATAL] --no-record: a protocol records one bag per trial', file=sys.stderr)
            return 2
        refusal = no_operator(args, protocol)
        if refusal is not None:
            print(f'[FATAL] {refusal}', file=sys.stderr)
            return 2
        try:  # one session per bag directory, taken before anything starts
            trial_runner.lock_bag_dir(args.bag_dir)
        except trial_runner.RunnerError as error:
            print(f'[FATAL] {error}', file=sys.stderr)
            return 2
        # the gait starts with the first trial's wave (the single-trial options do not apply)
        first = protocol.trials()[0].gait_values
        for name, _ in GAIT_OPTIONS:
            if name in first:
                setattr(args, name, first[name])
    try:
        check_args(args)
    except ArgError as error:
        print(f'[FATAL] {error}', file=sys.stderr)
        return 2
    with StopSignals() as stop:
        _STOP[0] = stop
        try:
            return run_trial(args, full if own != argv else None, stop, protocol)
        except RosArgumentError as error:  # rcl refused them at init (e.g. a params file)
            print(f'[FATAL] {error}', file=sys.stderr)
            return 2
        finally:
            _STOP[0] = None


if __name__ == '__main__':
    sys.exit(main())
