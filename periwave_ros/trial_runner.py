"""
trial_runner: run a protocol's trials on the running nodes, one bag per trial.

It talks to the nodes only through their services, parameters and topics, so it works with
nodes started by hand (``ros2 run``) as well as with ``bringup --protocol``. Per trial: bring
the gait to the neutral pose, warn if the pose topic is silent, wait at the operator gate
(Enter, or ``/trial_runner/next``; ``--auto`` skips it), set the trial's gait parameters at
once (``set_parameters_atomically``) and read them back, open a new bag named after the
protocol, trial and setting with the trial's metadata inside, start the gait for N cycles,
wait for ``finished``, ask for the outcome where the protocol has one (the terminal, or
``/trial_runner/outcome``), write the outcome into the bag and close it. A bridge fault,
e-stop, lost port or torque-off mid-trial aborts the trial (its bag is kept and marked
aborted with the reason) and ramps the gait out; ``--on-abort`` decides whether the session
stops or goes on. ``--resume`` skips the trials whose bag closed cleanly as completed.

``trial_runner --check FILE`` only validates the protocol and prints the plan (number of
trials, expected duration); nothing moves and no ROS node is created.
"""

import argparse
from dataclasses import dataclass, replace
import fcntl
import hashlib
import math
import os
from pathlib import Path
import queue
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, Callable, Dict, List, Optional

from geometry_msgs.msg import PoseStamped
from periwave_ros.core import protocol as proto
from periwave_ros.core.bag import BagError, open_bag, TRIAL_METADATA_NAME
from periwave_ros.qos import LATCHED
from periwave_ros.ros_graph import unrecorded
from periwave_ros.ros_main import init_ros, ros_arguments, RosArgumentError, ServiceCalls
from periwave_ros.ros_main import StopSignals
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Bool, String
from std_srvs.srv import SetBool, Trigger

# bridge states that abort a trial; `ready` (torque off) too, once the trial has started
FAULT_STATES = ('fault', 'estop', 'port_lost')
TORQUE_ON_STATES = ('holding', 'running')
EXIT_OK, EXIT_SOME_ABORTED, EXIT_SETUP, EXIT_STOPPED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
# the calls that close a trial's bag (its record, then the close) wait this long for the
# recorder: an abort on a loaded machine must still leave the bag marked, not `running`
CLOSE_CALL_S = 30.0
SPIN_POLL_S = 0.1  # the session's executor thread looks at its stop flag this often


class RunnerError(RuntimeError):
    """A step the runner cannot do (a service missing or refusing); the message says which."""


class TrialAborted(Exception):
    """The current trial ends without a result; the message is the reason stored in its bag."""


_HELD_LOCKS: Dict[str, Any] = {}  # bag directory -> the open, locked file of this process


def bag_dir_lock_path(folder: Path) -> Path:
    """Return the lock file of a (resolved) bag directory: outside it, so it holds only bags."""
    digest = hashlib.sha256(str(folder).encode('utf-8')).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / 'periwave_trial_sessions' / f'{digest}.lock'


def lock_bag_dir(folder) -> Path:
    """
    Take the bag directory for this process's session; raise RunnerError if another has it.

    An exclusive ``flock`` on a lock file of that directory (:func:`bag_dir_lock_path`, under
    the machine's temporary directory), held until the process ends; the file names the
    holder (pid, host, command), so a second session says who. Two sessions in one folder
    would collide on bag names and ``analyze`` would pool them. Taking it again in the same
    process is a no-op. (It guards one machine: a folder shared over the network is not.)
    """
    folder = Path(os.path.expanduser(str(folder))).resolve()
    key = str(folder)
    if key in _HELD_LOCKS:
        return folder
    path = bag_dir_lock_path(folder)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(path, 'a+')
    except OSError as error:
        raise RunnerError(f'--bag-dir {folder}: cannot take its lock {path}: '
                          f'{error.strerror}') from None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.seek(0)
        holder = ' '.join(handle.read().split()) or 'pid unknown'
        handle.close()
        raise RunnerError(f'--bag-dir {folder} is in use by another trial session ({holder}): '
                          'wait for it to end, or give this one a --bag-dir of its own') from None
    handle.seek(0)
    handle.truncate()
    command = ' '.join([Path(sys.argv[0]).name] + sys.argv[1:])[:200]
    handle.write(f'pid {os.getpid()} on {os.uname().nodename}: {command}\n')
    handle.flush()
    _HELD_LOCKS[key] = handle
    return folder


class RunnerNode(Node):
    """The runner's ROS side: state subscriptions, the gate and outcome services, calls."""

    def __init__(self, *, pose_topic: str, context: Optional[Context] = None,
                 node_name: str = 'trial_runner'):
        super().__init__(node_name, context=context)
        self._lock = threading.Lock()
        self.gait_states: List[str] = []
        self.bridge_state: Optional[str] = None
        self.pose_count = 0
        self.pose_last: Optional[float] = None
        self.gate = threading.Event()
        self.answers: 'queue.Queue[str]' = queue.Queue()
        self.twin_climbed: Optional[bool] = None  # twin/climbed, where a twin publishes it
        self.create_subscription(String, 'gait_state', self._on_gait_state, LATCHED)
        self.create_subscription(String, 'bridge_state', self._on_bridge_state, LATCHED)
        self.create_subscription(Bool, 'twin/climbed', self._on_climbed, LATCHED)
        self.pose_topic = pose_topic
        # sensor-data QoS (best effort) matches both reliable and best-effort mocap bridges
        self.create_subscription(PoseStamped, pose_topic, self._on_pose,
                                 qos_profile_sensor_data)
        self.create_service(Trigger, '~/next', self._on_next)
        self.create_service(SetBool, '~/outcome', self._on_outcome)
        self._calls = ServiceCalls(self, RunnerError)

    # -- callbacks -------------------------------------------------------------------------
    def _on_gait_state(self, msg: String) -> None:
        with self._lock:
            self.gait_states.append(msg.data)

    def _on_bridge_state(self, msg: String) -> None:
        self.bridge_state = msg.data

    def _on_climbed(self, msg: Bool) -> None:
        self.twin_climbed = bool(msg.data)

    def _on_pose(self, msg: PoseStamped) -> None:
        self.pose_count += 1
        self.pose_last = time.monotonic()

    def _on_next(self, request, response):
        response.success = True
        response.message = 'gate opened' if not self.gate.is_set() else 'gate already open'
        self.gate.set()
        return response

    def _on_outcome(self, request, response):
        self.answers.put('success' if request.data else 'failure')
        response.success = True
        response.message = 'success' if request.data else 'failure'
        return response

    # -- state -------------------------------------------------------------------------------
    @property
    def gait_state(self) -> Optional[str]:
        """Return the last state the gait generator published (None before any)."""
        with self._lock:
            return self.gait_states[-1] if self.gait_states else None

    def gait_states_since(self, count: int) -> List[str]:
        """Return the gait states received after the first ``count``."""
        with self._lock:
            return list(self.gait_states[count:])

    @property
    def bridge_word(self) -> Optional[str]:
        """Return the bridge state's first word (``fault: ...`` gives ``fault``)."""
        if self.bridge_state is None:
            return None
        return self.bridge_state.split(':')[0].strip()

    # -- calls (from the session thread; the executor spins elsewhere) ---------------------
    def call(self, srv_type, name: str, request, timeout: float = 5.0, *,
             resend: bool = False):
        """
        Call a service and wait for the answer; raise RunnerError naming it.

        ``resend``: the call is idempotent and is sent again while its answer is missing
        (:class:`~periwave_ros.ros_main.ServiceCalls`).
        """
        return self._calls.call(srv_type, name, request, timeout, resend=resend)

    def wait_for_service(self, srv_type, name: str, timeout: float) -> bool:
        """Make the kept client of ``name`` and wait for its server (discovery runs early)."""
        return self._calls.wait_for(srv_type, name, timeout)

    def trigger(self, name: str, timeout: float = 5.0) -> Any:
        """Call a Trigger service; return the response."""
        return self.call(Trigger, name, Trigger.Request(), timeout)

    def set_parameters(self, node: str, values: Dict[str, Any]) -> None:
        """Set parameters of ``node`` all at once; raise RunnerError with the node's reason."""
        request = SetParametersAtomically.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        result = self.call(SetParametersAtomically, f'{node}/set_parameters_atomically',
                           request, resend=True).result
        if not result.successful:
            raise RunnerError(f'{node} refused {values}: {result.reason}')

    def set_parameters_each(self, node: str, values: Dict[str, Any],
                            timeout: float = 5.0) -> None:
        """Set parameters one by one (for nodes whose values are independent)."""
        request = SetParameters.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        results = self.call(SetParameters, f'{node}/set_parameters', request, timeout,
                            resend=True).results
        for (name, value), result in zip(values.items(), results):
            if not result.successful:
                raise RunnerError(f'{node} refused {name} = {value!r}: {result.reason}')

    def get_parameters(self, node: str, names: List[str]) -> Dict[str, Any]:
        """Read parameters of ``node``."""
        response = self.call(GetParameters, f'{node}/get_parameters',
                             GetParameters.Request(names=list(names)), resend=True)
        return {n: Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value
                for n, v in zip(names, response.values)}


@dataclass
class SessionOptions:
    """How a session runs (see ``trial_runner --help``)."""

    auto: bool = False
    resume: bool = False
    on_abort: str = 'stop'                  # 'stop' or 'continue'
    bag_dir: Optional[str] = None           # sets the recorder's output_dir
    gait_node: str = '/gait_generator'
    recorder_node: str = '/bag_recorder'
    twin_node: str = '/twin'                # a twin there: placed before each trial, and
    #                                         twin/climbed gives the outcome
    interactive: bool = True                # read the gate and outcomes from stdin
    pose_silence: float = 2.0               # s without a pose before a trial: warn
    finish_margin: float = 30.0             # s beyond the expected trial time: give up
    record_lead: float = 1.5                # s from the bag's start to the gait's start


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        try:
            return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
        except (TypeError, ValueError):
            return False
    return a == b


class _Stdin:
    """Lines typed at the terminal, read by a daemon thread (the session polls them)."""

    def __init__(self):
        self.lines: 'queue.Queue[str]' = queue.Queue()
        self.closed = False
        thread = threading.Thread(target=self._read, name='stdin', daemon=True)
        thread.start()

    def _read(self):
        for line in sys.stdin:
            self.lines.put(line.rstrip('\n'))
        self.closed = True

    def get(self) -> Optional[str]:
        try:
            return self.lines.get_nowait()
        except queue.Empty:
            return None


class TrialSession:
    """Runs a protocol's plan through a :class:`RunnerNode` (spun in another thread)."""

    def __init__(self, node: RunnerNode, protocol: proto.Protocol, options: SessionOptions,
                 *, out: Callable[[str], None] = print,
                 ok: Callable[[], bool] = lambda: True):
        self.node = node
        self.protocol = protocol
        self.options = options
        self.out = out
        self.ok = ok
        self.stdin = _Stdin() if options.interactive and not options.auto or (
            options.interactive and protocol.outcome != 'none') else None
        self.bags: Dict[int, str] = {}
        self.aborted: Dict[int, str] = {}
        self._bag_open = False
        self._current: Optional[proto.Trial] = None
        self._twin = False
        self._marked = True  # the last abort marked its bag

    # -- the session ---------------------------------------------------------------------
    def run(self) -> int:
        """Run every trial of the plan not done yet; return the exit status."""
        plan = self.protocol.trials()
        try:
            self._prepare()
            done = self._already_done() if self.options.resume else {}
        except RunnerError as error:
            self.out(f'[ERROR] {error}')
            return EXIT_SETUP
        todo = [t for t in plan if t.index not in done]
        if done:
            self.out(f'resume: {len(done)} of {len(plan)} trials already completed '
                     f'({", ".join(str(i) for i in sorted(done))}); {len(todo)} to run')
        progress = proto.Progress(self.protocol, [t.index for t in todo], self.out)
        first = True
        try:
            for trial in todo:
                if not first and self.protocol.settle_time > 0:
                    self._sleep(self.protocol.settle_time, 'settling between trials')
                first = False
                progress.begin(trial)
                try:
                    self._run_trial(trial)
                    progress.end(trial, 'completed')
                except TrialAborted as reason:
                    self.aborted[trial.index] = str(reason)
                    progress.end(trial, f'ABORTED: {reason}')
                    if self.options.on_abort == 'stop':
                        self.out(f'session stopped after trial {trial.index} was aborted '
                                 '(--on-abort stop); fix the cause and run again with --resume')
                        return EXIT_STOPPED
        except KeyboardInterrupt:
            self.out(self._interrupted())
            return EXIT_INTERRUPTED
        except RunnerError as error:
            self._abort_current(str(error))
            self.out(f'[ERROR] {error}')
            return EXIT_SETUP
        self.out(f'session done: {len(todo) - len(self.aborted)} completed, '
                 f'{len(self.aborted)} aborted, {len(done)} skipped (done before)')
        return EXIT_SOME_ABORTED if self.aborted else EXIT_OK

    def _interrupted(self) -> str:
        """End the trial under way after a stop signal; say what became of it (only that)."""
        trial, had_bag = self._current, self._bag_open
        if trial is None:
            return ('interrupted between trials: no bag was open; --resume runs the trials '
                    'not completed')
        marked = self._abort_current('interrupted (SIGINT/SIGTERM)')
        if not had_bag:
            return (f'interrupted before trial {trial.index} recorded anything: no bag was '
                    'opened for it; --resume runs it')
        if not marked:
            return (f'interrupted: trial {trial.index} could not be marked aborted (see the '
                    'error above); its bag does not count as completed for --resume')
        return (f'interrupted: the gait is at rest, the bag of trial {trial.index} is closed '
                'and marked aborted; --resume repeats only that trial')

    def _prepare(self) -> None:
        o = self.options
        for service in (f'{o.gait_node}/start', f'{o.gait_node}/stop',
                        f'{o.recorder_node}/start', f'{o.recorder_node}/stop'):
            if not self.node.wait_for_service(Trigger, service, 10.0):
                raise RunnerError(f'service {service} is not available: start the '
                                  'gait_generator and bag_recorder (or use bringup '
                                  '--protocol)')
        values = {'mocap_topic': self.node.resolve_topic_name(self.protocol.mocap_topic)}
        if o.bag_dir is not None:
            values['output_dir'] = str(Path(o.bag_dir).resolve())
        self.node.set_parameters_each(o.recorder_node, values)
        lock_bag_dir(self.bag_dir())  # a no-op where main took it (--bag-dir given)
        reset = f'{o.twin_node}/reset'
        self._twin = any(name == reset for name, _ in self.node.get_service_names_and_types())
        if self._twin:
            # made now, so its first call does not race discovery (a reset is sent once:
            # a second one could land after the gait started)
            self.node.wait_for_service(Trigger, reset, 10.0)
            self.out(f'twin found ({o.twin_node}): each trial starts with the robot placed at '
                     'the start' + (', its outcome is twin/climbed'
                                    if self.protocol.outcome == 'success_failure' else ''))
        topics = self.node.get_parameters(o.recorder_node, ['topics'])['topics']
        if topics and values['mocap_topic'] not in topics:
            self.out(f'[WARN] the recorder records only {list(topics)}: '
                     f'{values["mocap_topic"]} is not among them, so the pose is not recorded')

    def bag_dir(self) -> Path:
        """Return the directory the recorder writes bags into (resolved here)."""
        if self.options.bag_dir is not None:
            return Path(self.options.bag_dir).resolve()
        folder = self.node.get_parameters(self.options.recorder_node,
                                          ['output_dir'])['output_dir']
        return Path(os.path.expanduser(folder)).resolve()

    def _already_done(self) -> Dict[int, str]:
        folder = self.bag_dir()
        records = []
        if folder.is_dir():
            for bag in sorted(p for p in folder.iterdir() if p.is_dir()):
                try:
                    with open_bag(bag) as reader:
                        if not reader.has_metadata_yaml or reader.truncated:
                            continue
                        record = dict(reader.metadata().get(TRIAL_METADATA_NAME, {}))
                except BagError:
                    continue
                record['bag'] = str(bag)
                records.append(record)
        return proto.completed_trials(records, self.protocol)

    # -- one trial -----------------------------------------------------------------------
    def _run_trial(self, trial: proto.Trial) -> None:
        node, o, protocol = self.node, self.options, self.protocol
        self._current = trial
        while not node.answers.empty():  # an answer left from an earlier trial is stale
            node.answers.get_nowait()
        self._to_neutral()
        if self._twin:
            self._place_twin(trial)
        self._check_pose()
        self._gate(trial)
        word = node.bridge_word
        if word is None:
            self.out('[WARN] no bridge_state heard: is dynamixel_bridge running? (going on)')
        elif word not in TORQUE_ON_STATES:
            self._open_bag(trial)
            raise self._abort(f'bridge is {node.bridge_state!r} before the start (torque must '
                              'be on: holding or running)')
        wanted = trial.gait_values
        try:
            node.set_parameters(o.gait_node, wanted)
        except RunnerError as error:
            self._open_bag(trial)
            raise self._abort(f'gait parameters refused: {error}')
        got = node.get_parameters(o.gait_node, sorted(wanted))
        wrong = {k: (wanted[k], got[k]) for k in wanted if not _same(wanted[k], got[k])}
        self._open_bag(trial)
        if wrong:
            raise self._abort('gait parameters read back differ: ' + ', '.join(
                f'{k} asked {a!r}, got {b!r}' for k, (a, b) in wrong.items()))
        self.out('  parameters set and read back: ' + ', '.join(
            f'{k}={proto._short(got[k])}' for k in sorted(got)))
        # the recorder subscribes anew for each bag, and a subscription takes a moment to be
        # matched (the pose came 0.5-1.7 s late under load): start walking once all record
        self._wait_pose_recorded()
        deadline = time.monotonic() + o.record_lead
        while time.monotonic() < deadline:
            self._tick(0.02)
        seen = len(node.gait_states)
        start_word = node.bridge_word
        reply = node.trigger(f'{o.gait_node}/start')
        if not reply.success:
            raise self._abort(f'gait start refused: {reply.message}')
        expected = protocol.trial_duration(trial)
        deadline = time.monotonic() + expected + o.finish_margin
        started = False
        while True:
            states = node.gait_states_since(seen)
            if not started and any(s in ('ramping_in', 'running') for s in states):
                started = True
            if started and 'finished' in states:
                break
            if started and states and states[-1] == 'stopped':
                raise self._abort('the gait was stopped before its cycles were done')
            word = node.bridge_word
            if word in FAULT_STATES or (word == 'ready' and start_word in TORQUE_ON_STATES):
                raise self._abort(f'bridge_state {node.bridge_state!r} during the trial')
            if started and states and states[-1] == 'paused':
                # a pause (bridge fault, torque off, a silent bridge, ~/pause) breaks the
                # cycles: the trial's speed would not be the gait's
                raise self._abort(f'the gait paused mid-trial (bridge_state '
                                  f'{node.bridge_state!r})')
            if time.monotonic() > deadline:
                raise self._abort(f'the gait did not finish within {expected:.0f} s + '
                                  f'{o.finish_margin:.0f} s (state {node.gait_state})')
            self._tick(0.02)
        outcome = ''
        if protocol.outcome == 'success_failure':
            outcome = self._twin_outcome() if self._twin else self._ask_outcome(trial)
        self._close_bag(trial, proto.STATUS_COMPLETED, outcome=outcome)
        self._current = None

    def _to_neutral(self) -> None:
        node, o = self.node, self.options
        state = node.gait_state
        if state in (None, 'stopped', 'finished'):
            return
        self.out(f'  gait is {state}: ramping it out to the neutral pose')
        node.trigger(f'{o.gait_node}/stop')
        self._wait(lambda: node.gait_state in ('stopped', 'finished'), 60.0,
                   'the gait to reach the neutral pose')

    def _place_twin(self, trial: proto.Trial) -> None:
        """Put the twin's robot at the start (what a lab does by hand before a trial)."""
        reply = self.node.trigger(f'{self.options.twin_node}/reset', timeout=10.0)
        if not reply.success:
            self._open_bag(trial)
            raise self._abort(f'the twin could not place the robot: {reply.message}')
        self.node.twin_climbed = False  # the latched false follows; nothing climbed yet
        self.out(f'  twin: {reply.message}')

    def _twin_outcome(self) -> str:
        """Return the trial's outcome from twin/climbed (the twin's own measure)."""
        outcome = 'success' if self.node.twin_climbed else 'failure'
        self.out(f'  outcome from twin/climbed: {outcome}')
        return outcome

    def _wait_pose_recorded(self, timeout: float = 10.0) -> None:
        """Wait until the recorder subscribes to the pose topic (if anything publishes it)."""
        node = self.node
        topic = node.resolve_topic_name(node.pose_topic)
        recorder = self.options.recorder_node.rstrip('/').rsplit('/', 1)[-1]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not unrecorded(node, [topic], recorder):
                return  # recorded, or nothing to record (warned before the gate)
            self._tick(0.05)
        self.out(f'[WARN] {self.options.recorder_node} has not subscribed to {topic} within '
                 f'{timeout:g} s: the start of this trial may lack poses')

    def _check_pose(self) -> None:
        node = self.node
        last = node.pose_last
        if last is None or time.monotonic() - last > self.options.pose_silence:
            since = 'never heard' if last is None else \
                f'silent for {time.monotonic() - last:.1f} s'
            self.out(f'[WARN] pose topic {node.pose_topic} (geometry_msgs/PoseStamped) is '
                     f'{since}: the motion of this trial will not be measurable')

    def _gate(self, trial: proto.Trial) -> None:
        if self.options.auto:
            return
        self.node.gate.clear()
        self.out(f'  place the robot; press Enter (or call /{self.node.get_name()}/next) to '
                 f'start trial {trial.index}')
        told = False
        while not self.node.gate.is_set():
            if self.stdin is not None and self.stdin.get() is not None:
                break
            if not told and (self.stdin is None or self.stdin.closed):
                told = True  # Enter can never come: say how the gate opens
                self.out(f'  (stdin is closed: only /{self.node.get_name()}/next opens the gate; '
                         '--auto starts each trial at once)')
            self._tick(0.05)

    def _ask_outcome(self, trial: proto.Trial) -> str:
        self.out(f'  {self.protocol.outcome_question} [y/n] (or call '
                 f'/{self.node.get_name()}/outcome with true/false)')
        while True:
            try:
                return self.node.answers.get_nowait()
            except queue.Empty:
                pass
            line = self.stdin.get() if self.stdin is not None else None
            if line is not None:
                answer = proto.parse_outcome(line)
                if answer is not None:
                    return answer
                self.out(f'  {line!r}: answer y (success) or n (failure)')
            self._tick(0.05)

    # -- the bag -------------------------------------------------------------------------
    def _open_bag(self, trial: proto.Trial) -> None:
        node, o = self.node, self.options
        if self._bag_open:
            return
        recording = node.trigger(f'{o.recorder_node}/stop')  # a bag left open is closed first
        if recording.success:
            self.out(f'  closed the bag that was open: {recording.message}')
        entries = proto.trial_metadata(self.protocol, trial, status=proto.STATUS_RUNNING)
        node.set_parameters_each(o.recorder_node, {
            'trial_id': self.protocol.trial_id(trial),
            'trial_metadata': proto.metadata_entries(entries)})
        reply = node.trigger(f'{o.recorder_node}/start')
        if not reply.success:
            raise RunnerError(f'the recorder cannot start a bag: {reply.message}')
        self.bags[trial.index] = reply.message
        self._bag_open = True
        self.out(f'  recording to {reply.message}')

    def _close_bag(self, trial: proto.Trial, status: str, *, outcome: str = '',
                   reason: str = '') -> None:
        node, o = self.node, self.options
        if not self._bag_open:
            return
        entries = proto.trial_metadata(self.protocol, trial, status=status, outcome=outcome,
                                       reason=reason)
        try:
            node.set_parameters_each(o.recorder_node,
                                     {'trial_metadata': proto.metadata_entries(entries)},
                                     timeout=CLOSE_CALL_S)
        finally:
            reply = node.trigger(f'{o.recorder_node}/stop', timeout=CLOSE_CALL_S)
            self._bag_open = False
        self.out(f'  bag closed ({status}{", " + outcome if outcome else ""}): {reply.message}')

    # -- aborting ------------------------------------------------------------------------
    def _abort(self, reason: str) -> TrialAborted:
        """Bring the gait to rest, keep the bag marked aborted; return the exception."""
        trial = self._current
        self._rest()
        if trial is not None:
            try:
                self._close_bag(trial, proto.STATUS_ABORTED, reason=reason)
            except RunnerError as error:
                self.out(f'[ERROR] could not mark the bag aborted: {error}')
                self._marked = False
        self._current = None
        return TrialAborted(reason)

    def _abort_current(self, reason: str) -> bool:
        """Abort the trial under way, if any; return whether its bag was marked aborted."""
        if self._current is None:
            return True
        self._marked = True
        try:
            self._abort(reason)
        except (RunnerError, KeyboardInterrupt) as error:
            self.out(f'[ERROR] clean-up after {reason}: {error}')
            self._marked = False
        return self._marked

    def _rest(self) -> None:
        node = self.node
        try:
            node.trigger(f'{self.options.gait_node}/stop')
            self._wait(lambda: node.gait_state in ('stopped', 'finished'), 30.0,
                       'the gait to come to rest', interruptible=False)
        except RunnerError as error:
            self.out(f'[ERROR] could not bring the gait to rest: {error}')

    # -- waiting -------------------------------------------------------------------------
    def _tick(self, seconds: float) -> None:
        if not self.ok():
            raise KeyboardInterrupt
        time.sleep(seconds)

    def _sleep(self, seconds: float, what: str) -> None:
        self.out(f'  {what}: {seconds:g} s')
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self._tick(0.05)

    def _wait(self, predicate, timeout: float, what: str, *, interruptible: bool = True):
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise RunnerError(f'timed out after {timeout:.0f} s waiting for {what}')
            if interruptible:
                self._tick(0.02)
            else:
                time.sleep(0.02)


# -- the executable ------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='trial_runner', description=__doc__.split('\n\n')[0],
        epilog='ROS arguments may follow --ros-args.')
    parser.add_argument('protocol', help='protocol YAML file, or the name of a shipped one '
                        '(phase_sweep, amplitude_sweep, climbing, traversal, smoke)')
    add_session_arguments(parser)
    parser.add_argument('--bag-dir', default=None,
                        help="directory of the trial bags (sets the recorder's output_dir; "
                        'default: whatever the recorder has)')
    return parser


def add_session_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options a session takes (shared with ``bringup --protocol``)."""
    parser.add_argument('--check', action='store_true',
                        help='only validate and print the plan; nothing moves')
    parser.add_argument('--auto', action='store_true',
                        help='no operator gate: start each trial at once')
    parser.add_argument('--resume', action='store_true',
                        help='skip trials whose bag closed cleanly as completed')
    parser.add_argument('--on-abort', choices=('stop', 'continue'), default='stop',
                        help='after an aborted trial: stop the session (default) or go on')
    parser.add_argument('--pose-topic', default=None,
                        help="pose topic (geometry_msgs/PoseStamped); default: the protocol's")


def session_options(args, *, interactive: bool = True) -> SessionOptions:
    """Build SessionOptions from parsed arguments (``args.bag_dir``: the trial bags)."""
    return SessionOptions(auto=args.auto, resume=args.resume, on_abort=args.on_abort,
                          bag_dir=args.bag_dir, interactive=interactive)


def load_protocol(name: str, pose_topic: Optional[str] = None) -> proto.Protocol:
    """Load a protocol by file or shipped name; ``pose_topic`` overrides its topic."""
    protocol = proto.load(proto.find_protocol(name))
    if pose_topic:
        protocol = replace(protocol, mocap_topic=pose_topic)
    return protocol


def run_session(context: Context, protocol: proto.Protocol, options: SessionOptions, *,
                stop: Optional[StopSignals] = None) -> int:
    """
    Create the runner node in ``context`` and run the session; return the exit status.

    An executor of its own spins the node in a thread for the session. ``stop``: the
    caller's signal holder; a signal it records ends the session at its next wait (the
    trial is marked aborted, the gait brought to rest).
    """
    node = RunnerNode(pose_topic=protocol.mocap_topic, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = _SpinThread(executor, context)
    spinner.start()
    try:
        time.sleep(0.5)  # latched states and the first poses arrive
        session = TrialSession(node, protocol, options,
                               out=lambda text: print(text, flush=True),
                               ok=lambda: rclpy.ok(context=context) and (
                                   stop is None or stop.requested is None))
        return session.run()
    finally:
        # ordered, whatever the load: the executor thread ends its callback and stops, and
        # only then are the executor and the node destroyed (executor.shutdown() beside a
        # thread still in spin() destroys what that thread uses: InvalidHandle)
        if spinner.stop():
            executor.shutdown()
            node.destroy_node()
        # else: left to the process's exit; destroying them now would pull them from under
        # the thread


class _SpinThread:
    """Spin an executor on a thread of its own until :meth:`stop`; stop waits for the end."""

    JOIN_S = 30.0  # a callback under way finishes within this, however loaded the machine

    def __init__(self, executor, context: Context):
        self._executor = executor
        self._context = context
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name='executor', daemon=True)

    def start(self) -> None:
        """Start spinning."""
        self._thread.start()

    def _spin(self) -> None:
        # not executor.spin(): its shutdown() does not wait for the thread to leave the wait
        while not self._stop.is_set() and self._context.ok():
            self._executor.spin_once(timeout_sec=SPIN_POLL_S)

    def stop(self) -> bool:
        """Stop the thread and wait for it; return whether it ended (then it holds nothing)."""
        self._stop.set()
        self._executor.wake()
        self._thread.join(timeout=self.JOIN_S)
        return not self._thread.is_alive()


def start_recorder_process(bag_dir: str, ros_args: Optional[List[str]] = None):
    """
    Start a ``bag_recorder`` (not recording yet) in a process of its own; return the process.

    For ``bringup --protocol``: each trial opens a bag with torque on, and subscribing to
    every topic in the bridge's process would stall its control cycle. The recorder ends
    with its parent (SIGTERM, as virtual_servos does) and in a session of its own, so a
    terminal's Ctrl-C reaches only the parent, which closes the trial first.
    """
    extra = ros_arguments(ros_args) or ['--ros-args']
    command = [sys.executable, '-m', 'periwave_ros.trial_runner', RECORDER_CHILD,
               str(os.getpid())] + extra + ['-p', 'autostart:=false',
                                            '-p', f'output_dir:={Path(bag_dir).resolve()}']
    return subprocess.Popen(command, start_new_session=True)


def stop_recorder_process(process, timeout: float = 10.0) -> None:
    """Stop the recorder process (SIGTERM closes its bag cleanly); kill it if it hangs."""
    if process.poll() is None:
        process.terminate()
    try:
        process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


RECORDER_CHILD = '--recorder-child'


def _recorder_child(argv: List[str]) -> int:
    from periwave_ros import bag_recorder
    from periwave_ros.virtual_servos import exit_with_parent
    if not exit_with_parent(int(argv[0])):
        return 0
    return bag_recorder.main(argv[1:])


def main(argv: Optional[List[str]] = None) -> int:
    """Validate the protocol, then run it (or, with --check, print the plan and exit)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == [RECORDER_CHILD]:  # bringup's recorder process (start_recorder_process)
        return _recorder_child(argv[1:])
    ros_args = None
    if '--ros-args' in argv:
        split = argv.index('--ros-args')
        argv, ros_args = argv[:split], ['trial_runner'] + argv[split:]
    args = build_parser().parse_args(argv)
    try:
        protocol = load_protocol(args.protocol, args.pose_topic)
    except (proto.ProtocolError, OSError) as error:
        print(f'protocol refused: {error}', file=sys.stderr)
        return EXIT_SETUP
    print(protocol.plan_text(), flush=True)
    if args.check:
        return EXIT_OK
    if args.bag_dir is not None:  # before anything else: one session per bag directory
        try:
            lock_bag_dir(args.bag_dir)
        except RunnerError as error:
            print(f'[ERROR] {error}', file=sys.stderr)
            return EXIT_SETUP
    context = Context()
    try:
        init_ros(ros_args, context=context, signal_handler_options=SignalHandlerOptions.NO)
    except RosArgumentError as error:
        print(f'trial_runner: {error}', file=sys.stderr)
        return EXIT_SETUP
    # SIGINT, SIGTERM and SIGHUP are recorded (the context stays valid); the session sees
    # them at its next wait, ramps the gait out and closes the bag through services
    with StopSignals() as stop:
        try:
            return run_session(context, protocol, session_options(args), stop=stop)
        except KeyboardInterrupt:
            return EXIT_INTERRUPTED
        finally:
            rclpy.try_shutdown(context=context)


if __name__ == '__main__':
    sys.exit(main())
