"""
dynamixel_bridge: motor_goals -> Dynamixel servos -> motor_states, /diagnostics, bridge_state.

Topics: subscribes ``motor_goals``; publishes ``motor_states`` (sensor_msgs/JointState: pulley
angle [rad] from the calibrated zero, velocity [rad/s], effort = load in percent of the maximum
torque), ``/diagnostics`` (diagnostic_msgs/DiagnosticArray) and ``bridge_state``
(std_msgs/String, latched: the state name alone, ``msg_docs/bridge_state.md``).
Services: ``~/enable_torque`` (SetBool), ``~/emergency_stop``, ``~/reboot_faulted``,
``~/capture_calibration`` (Trigger). Parameters: ``periwave_ros.core.bridge_logic``.

A managed (lifecycle) node; the constructor does no I/O. configure opens the port, identifies
and checks the servos and aligns the goals (inactive, torque off, the cycle runs); activate
aligns the goals and turns torque on (``~/enable_torque`` true does the same); deactivate holds
and turns torque off; cleanup closes the port; an error goes to error processing (torque off,
port closed). :meth:`DynamixelBridgeNode.start` (run at once when ``autostart`` is true)
configures and, if ``torque_policy`` is ``on_start``, activates, raising BridgeStartupError
with the reason. A thread of its own runs the control cycle (one Sync Write, one Sync Read) at
absolute deadlines, takes ``motor_goals`` itself (``ThreadIntake``) and reads the slow poll
between its cycles; a timer begins each round of that poll and publishes the diagnostics.
:meth:`close` turns torque off and runs on every exit path of ``main``. Safety decisions live
in ``BridgeCore``, among them the goal slew: a goal that jumps (after
torque-on, a HOLDING spell, a restarted gait) is caught up with at ``goal_catch_up_speed``
instead of at the servos' profile velocity.
"""

import functools
import sys
import threading
import time
from typing import Dict, List, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from periwave_ros.core import bridge_logic as bl
from periwave_ros.core import control_table as ct
from periwave_ros.core import realtime
from periwave_ros.core.dxl_bus import DxlBus, DxlError, ftdi_latency_ms, GOAL_RESEND_S
from periwave_ros.core.dxl_bus import sync_cycle_wire_time
from periwave_ros.core.slow_poll import SlowPoll, SlowRead
from periwave_ros.qos import LATCHED
from periwave_ros.ros_main import run_node
from periwave_ros.ros_params import NodeParameters
from periwave_ros.thread_intake import ThreadIntake
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

THROTTLE_S = 2.0
GRAPH_CHECK_PERIOD_S = 0.25  # how often the motor_goals publishers are counted
RECONNECT_PERIOD_S = 1.0
CONTROL_THREAD_JOIN_S = 5.0  # how long stopping the cycle waits for the control thread
STARTUP_ATTEMPTS = 3  # Sync Reads of the start-up and torque-on before giving up
RETRIES = 2  # single reads/writes (start-up, services, alerts) repeat a lost reply
REBOOT_SETTLE_S = 0.1  # after a reboot, wait this long before reading the error status back
PATIENT_MARGIN_S = 0.05  # reply timeout margin outside the control cycle (start-up, services)
# The control thread shares the GIL with the executor (and, in bringup, every other node): a
# thread whose serial reply has come waits up to the interpreter's switch interval (5 ms by
# default) for the GIL, half a 100 Hz period. 0.5 ms bounds that wait.
GIL_SWITCH_INTERVAL_S = 0.0005
SLOW_POLL_GOAL_GUARD_S = 0.0005  # a piece of the slow poll ends this long before a goal is due
# the slow poll's reads (address, length): the bus watchdog; input voltage and temperature
_WATCHDOG_READ = (ct.BUS_WATCHDOG.address, ct.BUS_WATCHDOG.size)
_SUPPLY_READ = (ct.PRESENT_INPUT_VOLTAGE.address,
                ct.PRESENT_TEMPERATURE.end - ct.PRESENT_INPUT_VOLTAGE.address)
BridgeStartupError = bl.BridgeStartupError


class ServoStillFaulted(Exception):
    """A rebooted servo reports a hardware error again; the text names the servo and error."""


def _locked(method):
    """Run a callback under both locks: it may use the bus and BridgeCore (services, timers)."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock, self._core_lock:
            return method(self, *args, **kwargs)
    return wrapper


def _core_locked(method):
    """Run a callback under the BridgeCore lock only (motor_goals: never waits on the bus)."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._core_lock:
            return method(self, *args, **kwargs)
    return wrapper


class DynamixelBridgeNode(LifecycleNode):
    """Thin managed-node wrapper: DxlBus for the I/O, BridgeCore for the decisions."""

    def __init__(self, **kwargs):
        super().__init__('dynamixel_bridge', **kwargs)
        self._lifecycle = 'unconfigured'
        self._configure_error = ''
        self._activate_error = ''
        self._deactivate_errors: List[DxlError] = []
        self._params = NodeParameters(self, bl.BRIDGE_TABLE, on_applied=self._on_params)
        p = self._params.values
        self._motors = bl.motors_from_params(p)
        self._core = bl.BridgeCore(self._motors, command_timeout=p.command_timeout,
                                   servo_lost_timeout=p.servo_lost_timeout,
                                   slew=self._slew(p))
        self._bus = DxlBus(p.port, p.baud_rate, [m.dxl_id for m in self._motors],
                           timeout_margin=p.packet_timeout_margin, retries=RETRIES)
        self.stats = bl.CycleStats()
        self._wire_time = sync_cycle_wire_time(len(self._motors), p.baud_rate)
        self._states_pub = self.create_publisher(JointState, 'motor_states', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._state_pub = self.create_publisher(String, 'bridge_state', LATCHED)
        self._matched_goal_publishers = 0
        # taken by the control thread while it runs (no executor wake-up per goal), by the
        # executor's callback otherwise
        self._goal_intake = ThreadIntake(
            self, JointState, 'motor_goals', self._on_goals, 10,
            event_callbacks=SubscriptionEventCallbacks(matched=self._on_goal_publishers_matched))
        self.create_service(SetBool, '~/enable_torque', self._on_enable_torque)
        self.create_service(Trigger, '~/emergency_stop', self._on_emergency_stop)
        self.create_service(Trigger, '~/reboot_faulted', self._on_reboot_faulted)
        self.create_service(Trigger, '~/capture_calibration', self._on_capture_calibration)
        # _lock: one user of the bus at a time (the cycle, services, timers, transitions);
        # _core_lock: BridgeCore, taken briefly (always after _lock when both are needed)
        self._lock = threading.RLock()
        self._core_lock = threading.RLock()
        self._cycle_thread: Optional[threading.Thread] = None
        self._cycle_stop = threading.Event()
        # the goals the control thread wrote on arrival since the last cycle (at most one
        # write between two cycles: see _wait_for_deadline)
        self._early_goals: Optional[Dict[int, int]] = None
        self._phase = bl.GoalPhase()  # steers the cycle so that goals meet an idle bus
        self._cycle_error: Optional[BaseException] = None
        self._cycle_failed = self.create_guard_condition(self._raise_cycle_error)
        # the control thread finished a round of the slow poll: /diagnostics with its readings
        self._slow_round_done = self.create_guard_condition(self._publish_diagnostics_now)
        # the control thread reconnected (torque off): the executor deactivates, in turn with
        # ~/change_state (two transitions at once raise, which would end the node)
        self._torque_went_off = self.create_guard_condition(self._on_torque_went_off)
        self._baud_in_use: Optional[int] = None  # read back at bring-up (no bus lock later)
        self._period = 1.0 / self._params.values.control_rate
        self._next_log: Dict[str, float] = {}
        self.control_thread_cpu_s = 0.0  # CPU time the control cycles took (benchmarks)
        self._states_msg = JointState(name=[m.name for m in self._motors])
        self._scheduling = realtime.Scheduling('no control thread yet')
        self._priority_pending = True  # the control thread applies control_thread_priority
        self._slow_timer = None
        # the slow poll's reads, done by the control thread in the idle part of its periods
        self._slow = SlowPoll(10.0 / p.baud_rate, max_wait_s=0.5 * p.diagnostics_period)
        self._watchdog_armed = False
        self._profile_pending = True
        self._last_cycle_start: Optional[float] = None
        self._next_reconnect = 0.0
        self._published_state: Optional[str] = None
        self._warned_zero_stamp = False
        self._catching_up: List[str] = []
        self._next_graph_check = 0.0
        self._estop_pending = False  # ~/emergency_stop while the port was lost
        self._closed = False
        self._closed_cleanly = True  # close() confirmed torque off on every servo (or no port)
        self._publish_state()

    # -- the lifecycle ----------------------------------------------------------------------
    # unconfigured: port closed. configure: open the port, identify and check the servos,
    # align the goals (torque off), start the cycle: inactive (bridge_state ready). activate:
    # align the goals and turn torque on: active (holding / running). deactivate: hold, torque
    # off. cleanup: close the port. An error in a transition goes to error processing, which
    # turns torque off and closes the port (back to unconfigured).
    def start(self) -> None:
        """
        Configure, then activate if ``torque_policy`` is ``on_start`` (what ``autostart`` does).

        Raises BridgeStartupError naming what is wrong (the port, the missing IDs, a wrong
        model, a bad calibration file); the port is then closed with torque off. A torque-on
        that fails leaves the bridge configured, torque off, and is logged.
        """
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise BridgeStartupError(self._configure_error or 'configure failed')
        if self._params.values.torque_policy == 'on_start':
            self.trigger_activate()

    @property
    def autostart(self) -> bool:
        """Return the ``autostart`` parameter (configure, and activate per torque_policy)."""
        return self._params.values.autostart

    @property
    def lifecycle_state(self) -> str:
        """Return 'unconfigured', 'inactive', 'active' or 'finalized'."""
        return self._lifecycle

    @_locked
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._configure_error = ''
        try:
            with self._bus.patient(PATIENT_MARGIN_S):
                self._bring_up(first=True)
        except (DxlError, bl.CalibrationError, BridgeStartupError) as error:
            self._configure_error = str(error)
            self._log_event(self._core.set_state(bl.BridgeState.STARTING,
                                                 f'start-up failed: {error}'))
            return TransitionCallbackReturn.ERROR  # on_error: torque off, port closed
        except Exception as error:  # a bug: rclpy would swallow it; say what it was
            self._configure_error = f'{type(error).__name__}: {error}'
            self.get_logger().error(f'configure: {self._configure_error}')
            return TransitionCallbackReturn.ERROR
        self._start_timers()
        self._lifecycle = 'inactive'
        return TransitionCallbackReturn.SUCCESS

    @_locked
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._activate_error = self._torque_on()
        if self._activate_error:
            return TransitionCallbackReturn.FAILURE  # stays inactive, torque off
        self._lifecycle = 'active'
        return TransitionCallbackReturn.SUCCESS

    def _torque_on(self) -> str:
        """Align the goals and turn torque on; return '' or why torque stays off (on all)."""
        refusal = self._core.torque_refusal()  # any faulted motor, in any state (ESTOP too)
        if refusal:
            self.get_logger().warning(f'torque stays off: {refusal}')
            return f'torque stays off: {refusal}'
        try:
            with self._bus.patient(PATIENT_MARGIN_S):
                self._enable_torque()
        except (DxlError, bl.TorqueNotOn) as error:
            with self._bus.patient(PATIENT_MARGIN_S):
                self._bus.torque_off_all()
            self._log_event(self._core.torque_enabled(
                False, f'torque-on failed: {error}; torque off on every servo; call '
                '~/enable_torque'))
            if isinstance(error, DxlError) and error.port_lost:
                self._lose_port(error)
            return f'torque stays off on every servo: {error}'
        return ''

    @_locked
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        was_on = self._core.torque_on
        self._core.hold_here()
        self._deactivate_errors = []
        if self._bus.is_open:
            with self._bus.patient(PATIENT_MARGIN_S):
                self._deactivate_errors = self._bus.torque_off_all()
        if was_on and self._core.state not in (bl.BridgeState.ESTOP, bl.BridgeState.PORT_LOST):
            self._log_event(self._core.torque_enabled(False, 'torque off on request'))
        self._core.torque_on = False
        self._lifecycle = 'inactive'
        return TransitionCallbackReturn.SUCCESS

    @_locked
    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._shut_down('cleanup: port closed; configure to start again')
        return TransitionCallbackReturn.SUCCESS

    @_locked
    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._shut_down('shut down')
        self._lifecycle = 'finalized'
        return TransitionCallbackReturn.SUCCESS

    @_locked
    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        errors = self._shut_down(f'error processing: {self._configure_error or "an error"}; '
                                 'torque off, port closed; configure to start again')
        if errors:
            self.get_logger().error('error processing: torque off not confirmed: '
                                    + '; '.join(str(e) for e in errors))
        return TransitionCallbackReturn.SUCCESS  # back to unconfigured

    def _shut_down(self, why: str) -> list:
        """Stop the timers, turn torque off, close the port; the state says why."""
        self._stop_timers()
        with self._bus.patient(PATIENT_MARGIN_S):
            errors = self._bus.close(torque_off=True)
        self._core.torque_on = False
        self._lifecycle = 'unconfigured'
        self._log_event(self._core.set_state(bl.BridgeState.STARTING, why))
        return errors

    def _start_timers(self) -> None:
        """Start the control thread (absolute deadlines) and the slow timer (diagnostics)."""
        p = self._params.values
        self._stop_timers()
        self._last_cycle_start = None
        self._period = 1.0 / p.control_rate
        self._slow_timer = self.create_timer(p.diagnostics_period, self._on_slow)
        self._cycle_stop = threading.Event()
        self._early_goals = None
        self._phase = bl.GoalPhase()
        self._priority_pending = True  # a new thread has the executor's scheduling
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
        self._cycle_thread = threading.Thread(target=self._control_loop, name='dxl_control',
                                              daemon=True)
        self._cycle_thread.start()

    def _stop_timers(self) -> None:
        if self._slow_timer is not None:
            self.destroy_timer(self._slow_timer)
            self._slow_timer = None
        thread, self._cycle_thread = self._cycle_thread, None
        self._cycle_stop.set()
        self._goal_intake.wake()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=CONTROL_THREAD_JOIN_S)
            if thread.is_alive():
                self.get_logger().error(
                    f'the control thread did not end within {CONTROL_THREAD_JOIN_S:g} s; it '
                    'ends at its next step (its stop is set)')
        self._slow.cancel()

    def _control_loop(self) -> None:
        """
        Run the control cycle at absolute deadlines in a thread of its own.

        The thread takes ``motor_goals`` itself (:class:`ThreadIntake`): the executor only
        wakes for services, parameters and the slow timer, and a cycle never waits behind
        them (nor they behind its serial I/O, beyond the shared lock). Goals that arrive
        between two cycles are written at once (:meth:`_wait_for_deadline`), so they reach the
        wire within about a millisecond of their arrival, not up to a period later.
        A cycle that falls more than a period behind restarts the schedule from now: no burst
        of catch-up cycles. An exception ends the loop and is raised again on the executor (the
        node's exit path then turns torque off).
        """
        try:
            self._goal_intake.claim()
        except Exception as error:  # noqa: B902 (handed to the executor, not swallowed)
            self._hand_over(error)
            return
        try:
            self._run_cycles(self._cycle_stop)
        finally:
            self._goal_intake.release()

    def _hand_over(self, error: BaseException) -> None:
        """Raise a control thread's exception again on the executor (its exit path)."""
        if self.context.ok():
            self._cycle_error = error
            self._cycle_failed.trigger()

    def _run_cycles(self, stop: threading.Event) -> None:
        deadline = time.monotonic()
        busy = 0.0
        cpu_base, cpu_start = self.control_thread_cpu_s, time.thread_time()
        started_with = realtime.thread_scheduling()
        while not stop.is_set():
            if self._priority_pending:
                self._apply_priority(started_with)
            period = self._period
            deadline += period
            try:
                delay = self._wait_for_deadline(deadline, stop)
                if delay < -period:
                    deadline = time.monotonic()
                if stop.is_set() or not self._lock.acquire(timeout=period):
                    continue
                try:
                    if stop.is_set():  # stopped while this thread waited for the lock
                        continue
                    # those that came after the wait (the cycle uses them); before the phase
                    # shift, which starts the next cycle's count of first arrivals
                    self._take_goals()
                    started = time.monotonic()
                    deadline += self._phase.shift(started, period, busy)
                    self._on_cycle()
                finally:
                    self._lock.release()
                busy = time.monotonic() - started
                self._poll_slowly(deadline + self._period)
                self.control_thread_cpu_s = cpu_base + time.thread_time() - cpu_start
            except Exception as error:  # noqa: B902 (handed to the executor, not swallowed)
                self._hand_over(error)
                return

    def _apply_priority(self, started_with) -> None:
        """Give the control thread (the caller) the scheduling control_thread_priority asks."""
        self._priority_pending = False
        priority = self._params.values.control_thread_priority
        scheduling = realtime.apply_thread_priority(priority, started_with)
        self._scheduling = scheduling
        if scheduling.problem:
            self.get_logger().warning(
                f'control_thread_priority {priority}: {scheduling.problem}; the control thread '
                f'runs under {scheduling.text}')
        else:
            self.get_logger().info(f'control thread: {scheduling.text}')

    def _wait_for_deadline(self, deadline: float, stop: threading.Event) -> float:
        """
        Wait for ``deadline``; write goals that arrive meanwhile, once. Return the delay left.

        One early write at most between two cycles: a publisher faster than the control rate
        then costs no more bus time than one at the rate (the cycle writes the rest). ``stop``
        is the calling thread's own: a thread given up on (its join timed out) ends at once,
        not on the next thread's event.
        """
        intake = self._goal_intake
        while True:
            delay = deadline - time.monotonic()
            if delay <= 0.0 or stop.is_set():
                return delay
            if self._early_goals is not None:  # written since the last cycle: the cycle
                self._poll_slowly(deadline)       # takes what comes meanwhile
                stop.wait(max(0.0, deadline - time.monotonic()))
                continue
            if not intake.wait(delay):
                continue
            # the BridgeCore lock only after the node lock, with a timeout: a transition that
            # holds both and stops this thread must not wait for it
            delay = deadline - time.monotonic()
            if stop.is_set() or not self._lock.acquire(timeout=max(delay, 0.0)):
                continue
            try:
                if self._take_goals() and self._early_goals is None:
                    self._write_arrived_goals()
            finally:
                self._lock.release()

    def _take_goals(self) -> bool:
        """Accept the motor_goals waiting (control thread); True if any was accepted."""
        messages = self._goal_intake.take()
        if not messages:
            return False
        self._phase.goal_arrived(time.monotonic(), len(messages))
        accepted = False
        for msg in messages:
            accepted = self._accept_goals(msg) or accepted
        return accepted

    def _write_arrived_goals(self) -> None:
        """Write the goals that just arrived (between cycles, under the node lock)."""
        if self._profile_pending or not self._watchdog_armed:
            return  # the next cycle writes the profiles and arms the watchdog first
        with self._core_lock:
            if self._core.state not in (bl.BridgeState.RUNNING, bl.BridgeState.HOLDING):
                return
            goals, event = self._core.goals_for_cycle(self._now())
            self._log_event(event)
            if self._core.state != bl.BridgeState.RUNNING or not goals:
                return
        try:
            self._bus.sync_write_goal_positions(goals, resend_after=GOAL_RESEND_S)
        except DxlError as error:
            self._on_bus_error(error)
            return
        self._early_goals = goals

    def _raise_cycle_error(self) -> None:
        if self._cycle_error is not None:
            error, self._cycle_error = self._cycle_error, None
            raise error

    def _every(self, key: str, seconds: float) -> bool:
        """Return True at most once per ``seconds`` per key (a throttle that costs nothing)."""
        now = time.monotonic()
        if now < self._next_log.get(key, 0.0):
            return False
        self._next_log[key] = now + seconds
        return True

    @_locked
    def _on_torque_went_off(self) -> None:
        """Deactivate after a reconnection, on the executor (never from the control thread)."""
        self._sync_lifecycle()

    def _sync_lifecycle(self) -> None:
        """
        Deactivate if torque went off by other means (e-stop, reconnection, a failed re-on).

        Executor only: a lifecycle transition must not run beside one ~/change_state runs.
        """
        if self._lifecycle == 'active' and not self._core.torque_on:
            self.trigger_deactivate()

    # -- bringing the servos up (configure, and again after a lost port) ---------------------
    def _bring_up(self, *, first: bool) -> None:
        """
        Open the port, identify and configure the servos, align the goals (torque off).

        Under the node lock; the BridgeCore lock only while BridgeCore is changed, never
        through the bus I/O (a reconnection to silent servos waits seconds on timeouts).
        """
        p = self._params.values
        self._bus.open_port()
        self._baud_in_use = self._bus.baud_in_use
        self._warn_ftdi_latency(p.port)
        self._identify_servos()
        hardware_errors = self._configure_servos()
        states = self._read_all_states()
        with self._core_lock:
            self._core.torque_on = False
            for dxl_id, bits in hardware_errors.items():
                status = self._core.by_id[dxl_id]
                status.hardware_error, status.alert = bits, bool(bits)
            self._slow.byte_time_s = 10.0 / (p.baud_rate if self._baud_in_use is None
                                             else self._baud_in_use)
            self._slow.return_delay_s = self._bus.return_delay
            if first:
                self._load_zero_offsets()
            self._restore_frames(first, states)
            goals = self._core.align_goals()
        self._bus.sync_write_goal_positions(goals)
        self._watchdog_armed = False
        with self._core_lock:
            self._report_state_after_bring_up(first)
            self.get_logger().info(
                f'dynamixel_bridge up on {p.port} at {self._baud_text()}: '
                + ', '.join(f'{s.motor.label} {s.angle:+.3f} rad'
                            for s in self._core.status.values())
                + f'; wire time per cycle {1e3 * self._wire_time:.2f} ms at '
                f'{p.control_rate:g} Hz')
            self._publish_state()

    def _warn_ftdi_latency(self, port: str) -> None:
        latency = ftdi_latency_ms(port)
        if latency is not None and latency > 1:
            self.get_logger().warning(
                f'{port}: FTDI latency timer is {latency} ms; replies will time out. Set it '
                f'to 1 ms: echo 1 | sudo tee /sys/bus/usb-serial/devices/'
                f'{port.rsplit("/", 1)[-1]}/latency_timer')

    def _identify_servos(self) -> None:
        """Ping every ID and check its model; raise BridgeStartupError naming the bad ones."""
        p = self._params.values
        missing, wrong = [], []
        for motor in self._motors:
            try:
                model = self._bus.ping(motor.dxl_id)  # retried: one lost reply must not abort
            except DxlError:
                missing.append(motor.label)
                continue
            if model != bl.EXPECTED_MODEL:
                wrong.append(f'{motor.label} is model {model}')
        if missing:
            raise BridgeStartupError(
                f'no answer from {", ".join(missing)} on {p.port} at {p.baud_rate} bit/s '
                '(check power, wiring, IDs and the baud rate)')
        if wrong:
            raise BridgeStartupError(f'{"; ".join(wrong)}, expected {bl.EXPECTED_MODEL} '
                                     '(2XL430-W250)')

    def _configure_servos(self) -> Dict[int, int]:
        """Return delay, torque off, operating mode, watchdog, profiles; hardware errors by ID."""
        bus = self._bus
        delays = {m.dxl_id: bus.read(m.dxl_id, ct.RETURN_DELAY_TIME) for m in self._motors}
        slowest = max(delays.values()) * ct.RETURN_DELAY_UNIT_S
        bus.return_delay = slowest
        if slowest > bl.SLOW_RETURN_DELAY_S:
            self.get_logger().warning(
                f'return delay up to {1e6 * slowest:.0f} us (RETURN_DELAY_TIME '
                f'{max(delays.values())}): adds {1e3 * len(delays) * slowest:.1f} ms to every '
                'Sync Read; set RETURN_DELAY_TIME to 0 (e.g. in Dynamixel Wizard)')
        self._wire_time = sync_cycle_wire_time(len(self._motors),
                                               self._params.values.baud_rate, slowest)
        # torque off everywhere first: a 2XL430 locks its EEPROM (OPERATING_MODE) while
        # either of its two axes holds torque
        for motor in self._motors:
            bus.write(motor.dxl_id, ct.TORQUE_ENABLE, 0)
        hardware_errors = {}
        for motor in self._motors:
            hardware_errors[motor.dxl_id] = bus.read(motor.dxl_id, ct.HARDWARE_ERROR_STATUS)
            if bus.read(motor.dxl_id, ct.OPERATING_MODE) != ct.OperatingMode.EXTENDED_POSITION:
                bus.write(motor.dxl_id, ct.OPERATING_MODE, ct.OperatingMode.EXTENDED_POSITION)
            bus.write(motor.dxl_id, ct.BUS_WATCHDOG, 0)  # clears a tripped watchdog too
        self._write_profiles()
        return hardware_errors

    def _load_zero_offsets(self) -> None:
        p = self._params.values
        offsets = bl.load_calibration(p.calibration_file, self._motors)
        if offsets is None:
            self.get_logger().warning(
                f'no calibration file {bl.calibration_path(p.calibration_file)}: angles '
                'are measured from tick 0 of each servo; call ~/capture_calibration at '
                'the reference pose')
        for name, status in self._core.status.items():
            status.zero_offset = 0 if offsets is None else offsets[name]

    def _restore_frames(self, first: bool, states: Dict[int, object]) -> None:
        """Restore the whole turns from every present position (``states``, by ID)."""
        for dxl_id, state in states.items():
            status = self._core.by_id[dxl_id]
            last_true = status.true_ticks
            if first or last_true is None:
                status.turn_offset = bl.startup_turn_offset(state.position, status.zero_offset)
            else:  # reconnected: keep the turn nearest the last known position
                status.turn_offset = bl.restore_turns(state.position, last_true)
        self._core.on_states(states, (), time.monotonic())
        for status in self._core.status.values():
            if not status.motor.position_min <= status.angle <= status.motor.position_max:
                self.get_logger().warning(
                    f'{status.motor.label} starts at {status.angle:.3f} rad, outside '
                    f'[{status.motor.position_min:g}, {status.motor.position_max:g}] rad')

    def _report_state_after_bring_up(self, first: bool) -> None:
        """Latched hardware errors, a pending e-stop, or torque off: the state says which."""
        faulted = [s.motor.label for s in self._core.status.values() if s.hardware_error]
        for dxl_id in self._core.faulted_ids if faulted else ():
            for event in self._core.hardware_fault(
                    dxl_id, self._core.by_id[dxl_id].hardware_error):
                self._log_event(event)
        if self._estop_pending:  # torque went off above: now the e-stop is confirmed
            self._estop_pending = False
            self._log_event(self._core.emergency_stop())
        elif not faulted:
            self._log_event(self._core.torque_enabled(
                False, 'torque off; call ~/enable_torque' if first else
                'reconnected, torque off; call ~/enable_torque'))

    def _baud_text(self) -> str:
        in_use = self._baud_in_use
        if in_use is None:
            return f'{self._params.values.baud_rate} bit/s (configured; not read back)'
        return f'{in_use} bit/s'

    def _write_profiles(self) -> None:
        registers = bl.profile_registers(self._params.values)
        ids = [m.dxl_id for m in self._motors]
        for name, value in registers.items():
            self._bus.sync_write(name, dict.fromkeys(ids, value))
        self._profile_pending = False

    def _arm_watchdog(self, ids: Optional[List[int]] = None) -> None:
        ids = [m.dxl_id for m in self._motors] if ids is None else ids
        units = bl.watchdog_units(self._params.values.bus_watchdog)
        self._bus.sync_write(ct.BUS_WATCHDOG, dict.fromkeys(ids, 0))
        if units:
            self._bus.sync_write(ct.BUS_WATCHDOG, dict.fromkeys(ids, units))
        self._watchdog_armed = True

    def _read_all_states(self) -> Dict[int, object]:
        """Sync Read until every servo answered (a few attempts); raise DxlError if not."""
        states: Dict[int, object] = {}
        ids = [m.dxl_id for m in self._motors]
        for _ in range(STARTUP_ATTEMPTS):
            found, errors = self._bus.read_states(ids)
            states.update(found)
            ids = list(errors)
            if not ids:
                return states
        raise next(iter(errors.values()))

    def _enable_torque(self) -> None:
        """
        Align every goal with the present position, turn torque on and read it back.

        Raises DxlError, or bl.TorqueNotOn naming the servos whose TORQUE_ENABLE reads 0 (a
        latched shutdown, a brown-out): the caller turns torque off on all of them.
        """
        states = self._read_all_states()
        self._core.on_states(states, (), time.monotonic())
        self._bus.sync_write_goal_positions(self._core.align_goals())
        for motor in self._motors:
            self._bus.write(motor.dxl_id, ct.TORQUE_ENABLE, 1)
        off = [m.label for m in self._motors
               if self._bus.read(m.dxl_id, ct.TORQUE_ENABLE) != 1]
        if off:
            raise bl.TorqueNotOn(f'TORQUE_ENABLE reads 0 on {", ".join(off)} after torque-on')
        self._log_event(self._core.torque_enabled(True))

    # -- the control cycle ------------------------------------------------------------------
    def _on_cycle(self) -> None:
        """
        One control cycle: goals decided, one Sync Write (unless unchanged), one Sync Read.

        Runs in the control thread under the node lock; the BridgeCore lock is let go while
        the cycle waits on the serial port, so a motor_goals callback never waits for the bus.
        """
        started = time.monotonic()
        try:
            with self._core_lock:
                lost = self._core.state == bl.BridgeState.PORT_LOST
                if not lost:
                    goals = self._decide_goals(started)
            if lost:  # its I/O (seconds, with silent servos) without the BridgeCore lock
                self._try_reconnect()
                return
            early, self._early_goals = self._early_goals, None
            if goals and goals != early:  # unchanged since the early write: not sent twice
                # nor goals unchanged since the last cycle's: the Sync Read feeds the watchdog
                self._bus.sync_write_goal_positions(goals, resend_after=GOAL_RESEND_S)
            states, errors = self._bus.read_states()
            with self._core_lock:
                events = self._take_states(states, errors)
        except DxlError as error:
            self._on_bus_error(error)
            return
        with self._core_lock:
            for event in events:
                self._log_event(event)
            self._publish_states(states)
            self._publish_state()
            duration = time.monotonic() - started
            period = self._period
            late = self.stats.record(started, duration, period)
        if late and self._every('late', THROTTLE_S * 5):
            self.get_logger().warning(
                f'control cycle late or overran: {1e3 * duration:.2f} ms (period '
                f'{1e3 * period:.2f} ms, {self.stats.missed} so far)')

    def _on_bus_error(self, error: DxlError) -> None:
        with self._core_lock:
            if error.port_lost:
                self._lose_port(error)
            elif self._every('cycle error', THROTTLE_S):
                self.get_logger().error(f'control cycle: {error}')

    def _poll_slowly(self, deadline: float) -> None:
        """
        Read pieces of the slow poll while they fit before ``deadline`` (control thread).

        Between cycles, under the node lock (not waited for: a service that holds it has the
        bus), and not into the time a goal is due (``GoalPhase.next_goal``, less
        ``SLOW_POLL_GOAL_GUARD_S``): the poll delays neither a cycle nor a goal, see
        :mod:`periwave_ros.core.slow_poll`. The last piece of a round has /diagnostics
        published with its readings.
        """
        if not self._slow.pending or not self._lock.acquire(blocking=False):
            return
        try:
            while True:
                with self._core_lock:
                    if not self._connected():
                        self._slow.cancel()
                        return
                    now = time.monotonic()
                    end = deadline
                    due = self._phase.next_goal(now)
                    if due is not None and now < due < deadline:
                        end = due - SLOW_POLL_GOAL_GUARD_S
                    forced = self._slow.forced
                    piece = self._slow.take(end - now, now)
                if piece is None:
                    return
                try:
                    result = self._bus.sync_read(piece.address, piece.length, piece.ids)
                    duration = time.monotonic() - now
                    with self._core_lock:
                        self._slow.done(piece, duration)
                        self._take_slow_reading(piece, result.data)
                        finished = not self._slow.pending
                except DxlError as error:  # a lost port, or the re-arming of a watchdog
                    with self._core_lock:
                        if error.port_lost:
                            self._lose_port(error)
                        elif self._every('slow poll', THROTTLE_S):
                            self.get_logger().warning(f'slow poll: {error}')
                    return
                if finished:
                    self._slow_round_done.trigger()
                    return
                if self._slow.forced != forced:
                    return  # one piece that did not fit is enough for this period
        finally:
            self._lock.release()

    def _take_slow_reading(self, piece: SlowRead, data: Dict[int, bytes]) -> None:
        """Keep what a piece of the slow poll read (under both locks)."""
        if (piece.address, piece.length) == _WATCHDOG_READ:
            self._handle_watchdogs({dxl_id: ct.decode(ct.BUS_WATCHDOG, payload)
                                    for dxl_id, payload in data.items()},
                                   'no instruction within the watchdog time')
            return
        for dxl_id, payload in data.items():
            status = self._core.by_id[dxl_id]
            status.voltage_v = ct.voltage_raw_to_volt(
                ct.decode(ct.PRESENT_INPUT_VOLTAGE, payload[:2]))
            status.temperature_c = payload[2]

    def _decide_goals(self, started: float) -> Dict[int, int]:
        """Keep the watchdog and profiles up to date; return this cycle's goals."""
        p = self._params.values
        gap = None if self._last_cycle_start is None else started - self._last_cycle_start
        self._last_cycle_start = started
        if not self._watchdog_armed:
            self._arm_watchdog()
        elif gap is not None and 0.0 < p.bus_watchdog < gap:
            self._check_watchdogs(f'the bridge stalled for {gap:.3f} s')
        if self._profile_pending:
            self._write_profiles()
        goals, event = self._core.goals_for_cycle(self._now())
        self._log_event(event)
        self._log_catch_up()
        return goals

    def _take_states(self, states, errors) -> List[bl.Event]:
        """Feed one Sync Read to BridgeCore; read the error status of new alerts."""
        events, alerts = self._core.on_states(states, errors, time.monotonic())
        for dxl_id, error in errors.items():
            self._core.by_id[dxl_id].last_error = error.detail
        for dxl_id in alerts:
            try:
                bits = self._bus.read(dxl_id, ct.HARDWARE_ERROR_STATUS)
            except DxlError as error:
                if error.port_lost:
                    raise
                bits = 0  # the alert bit alone: still a fault
            events.extend(self._core.hardware_fault(dxl_id, bits))
        return events

    @staticmethod
    def _slew(p) -> bl.GoalSlew:
        return bl.GoalSlew(catch_up_speed=p.goal_catch_up_speed,
                           jump_threshold=p.goal_jump_threshold, period=1.0 / p.control_rate)

    def _log_catch_up(self) -> None:
        catching = self._core.catching_up
        log = self.get_logger()
        if catching and not self._catching_up:
            log.warning(f'goal jump: {self._core.catch_up_text()}; the written goals catch up '
                        f'at goal_catch_up_speed {self._params.values.goal_catch_up_speed:g} '
                        'rad/s')
        elif catching:
            if self._every('catching up', THROTTLE_S):
                log.info(f'catching up: {self._core.catch_up_text()}')
        elif self._catching_up:
            log.info('caught up: goals pass through unchanged')
        self._catching_up = catching

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _publish_states(self, states: Dict[int, object]) -> None:
        if not states:
            return  # nobody answered this cycle: no message rather than an empty one
        by_id = self._core.by_id
        if len(states) == len(self._motors):  # the usual case: one message, refilled
            msg = self._states_msg
            msg.header.stamp = self.get_clock().now().to_msg()
            motors = [by_id[m.dxl_id] for m in self._motors]
            msg.position = [s.angle for s in motors]
            msg.velocity = [s.velocity for s in motors]
            msg.effort = [s.load_percent for s in motors]  # percent of maximum torque, not N m
            self._states_pub.publish(msg)
            return
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        for motor in self._motors:
            if motor.dxl_id not in states:
                continue  # a silent servo is left out, never repeated stale
            status = self._core.by_id[motor.dxl_id]
            msg.name.append(motor.name)
            msg.position.append(status.angle)
            msg.velocity.append(status.velocity)
            msg.effort.append(status.load_percent)  # percent of maximum torque, not N m
        self._states_pub.publish(msg)

    def _check_watchdogs(self, why: str) -> None:
        values, _ = self._bus.read_entry_all(ct.BUS_WATCHDOG)
        self._handle_watchdogs(values, why)

    def _handle_watchdogs(self, values: Dict[int, int], why: str) -> None:
        """Keep the BUS_WATCHDOG values read; re-arm and hold those that tripped."""
        tripped = [dxl_id for dxl_id, value in values.items() if value < 0]
        for dxl_id, value in values.items():
            self._core.by_id[dxl_id].watchdog = value
        if tripped:
            labels = ', '.join(self._core.by_id[i].motor.label for i in tripped)
            self.get_logger().warning(f'bus watchdog tripped on {labels} ({why}): the servos '
                                      'stopped; re-arming and holding position')
            self._core.hold_here()
            self._arm_watchdog(tripped)

    def _lose_port(self, error: DxlError) -> None:
        self._bus.close(torque_off=False)
        self._core.torque_on = False
        self._watchdog_armed = False
        self._next_reconnect = time.monotonic() + RECONNECT_PERIOD_S
        self._log_event(self._core.set_state(
            bl.BridgeState.PORT_LOST, f'{error}; the servo watchdogs stop the motors; '
            'reconnecting'))
        self._publish_state()

    def _try_reconnect(self) -> None:
        if time.monotonic() < self._next_reconnect:
            return
        self._next_reconnect = time.monotonic() + RECONNECT_PERIOD_S
        try:
            with self._bus.patient(PATIENT_MARGIN_S):
                self._bring_up(first=False)
        except (DxlError, BridgeStartupError) as error:
            self._bus.close()
            if self._every('reconnect', THROTTLE_S * 5):
                self.get_logger().warning(f'reconnect failed: {error}')
            with self._core_lock:
                self._core.set_state(bl.BridgeState.PORT_LOST, f'reconnecting: {error}')
            return
        self._last_cycle_start = None
        self._torque_went_off.trigger()  # back with torque off: active -> inactive

    # -- slow poll and diagnostics ----------------------------------------------------------
    def _on_slow(self) -> None:
        """
        Begin a round of the slow poll, or publish /diagnostics now (executor).

        No bus I/O here: the control thread reads the round between its cycles
        (:meth:`_poll_slowly`) and has /diagnostics published once the round is in. Read here
        in one go, under the node lock, the poll held the bus for 2.5 ms of wire (8 servos at
        1 Mbit/s) and the cycle due meanwhile started a period late, once a diagnostics period.
        While the port is lost (no round), or a round is still under way, /diagnostics goes
        out now with what there is.
        """
        p = self._params.values
        with self._core_lock:
            self._check_goal_publishers()  # also when no goal arrives (the other stack stopped)
            began = False
            if not self._slow.pending and self._connected():
                # the watchdog first: a tripped one matters most
                reads = ([_WATCHDOG_READ] if p.bus_watchdog > 0.0 else []) + [_SUPPLY_READ]
                ids = [i for i in self._bus.ids if not self._core.by_id[i].lost]
                began = self._slow.start(reads, ids, time.monotonic())
        if not began:
            self._publish_diagnostics_now()

    def _publish_diagnostics_now(self) -> None:
        with self._core_lock:
            contents = self._diagnostic_contents()
        self._publish_diagnostics(contents)

    def _diagnostic_contents(self) -> list:
        """Return the bridge's and every motor's diagnostic content (under the core lock)."""
        p = self._params.values
        in_use = self._baud_in_use
        contents = [bl.bridge_diagnostic(self._core, self.stats, port=p.port,
                                         baud=p.baud_rate if in_use is None else in_use,
                                         control_rate=p.control_rate,
                                         wire_time_s=self._wire_time,
                                         scheduling=self._scheduling)]
        return contents + [bl.motor_diagnostic(s) for s in self._core.status.values()]

    def _publish_diagnostics(self, contents: list) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        for content in contents:
            array.status.append(DiagnosticStatus(
                level=bytes((content.level,)), name=content.name, message=content.message,
                hardware_id=content.hardware_id,
                values=[KeyValue(key=k, value=v) for k, v in content.values]))
        self._diag_pub.publish(array)

    def _publish_state(self) -> None:
        text = self._core.state.value.lower()
        if text != self._published_state:
            self._published_state = text
            self._state_pub.publish(String(data=text))

    def _log_event(self, event: Optional[bl.Event]) -> None:
        if event is None:
            return
        log = self.get_logger()  # one call site per severity: rclpy caches it per site
        if event.level == 'error':
            log.error(event.text)
        elif event.level == 'warning':
            log.warning(event.text)
        else:
            log.info(event.text)
        self._publish_state()

    # -- goals ------------------------------------------------------------------------------
    @_core_locked
    def _on_goal_publishers_matched(self, info) -> None:
        """Note the count (control thread or executor, no lock); the next check uses it."""
        self._matched_goal_publishers = info.current_count
        self._next_graph_check = 0.0  # the next goal or slow timer checks the graph at once

    def _check_goal_publishers(self, *, now: bool = False) -> None:
        """Fault while more than one node publishes motor_goals (two stacks in one domain)."""
        monotonic = time.monotonic()
        if monotonic < self._next_graph_check and not now:
            return
        self._next_graph_check = monotonic + GRAPH_CHECK_PERIOD_S
        infos = self.get_publishers_info_by_topic('motor_goals')
        count = max(len(infos), self._matched_goal_publishers)
        text = ''
        if count > 1:
            nodes = sorted(f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in infos)
            text = (f'{count} publishers of motor_goals: '
                    f'{", ".join(nodes) if len(nodes) == count else "not all named yet"} '
                    '(two stacks in one ROS domain?)')
        self._log_event(self._core.publisher_conflict(text))

    def _on_goals(self, msg: JointState) -> None:
        """Accept goals on the executor: only while no control thread runs (unconfigured)."""
        self._accept_goals(msg)

    @_core_locked
    def _accept_goals(self, msg: JointState) -> bool:
        self._check_goal_publishers()
        now = self._now()
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if stamp == 0.0:
            if not self._warned_zero_stamp:
                self._warned_zero_stamp = True
                self.get_logger().warning('motor_goals without header.stamp: using the '
                                          'arrival time (staleness cannot see upstream delay)')
            stamp = now
        try:
            self._core.accept_goals(msg.name, msg.position, stamp, now, msg.velocity)
        except bl.GoalRefused as refusal:
            if refusal.by_state:  # bridge_state already says why; a waiting gait is normal
                if self._every('not followed', THROTTLE_S * 5):
                    self.get_logger().info(f'motor_goals not followed: {refusal}')
            elif self._every('refused', THROTTLE_S):
                self.get_logger().warning(f'motor_goals refused, nothing written: {refusal}')
            return False
        return True

    # -- services ---------------------------------------------------------------------------
    def _connected(self) -> bool:
        return self._core.state not in (bl.BridgeState.STARTING, bl.BridgeState.PORT_LOST)

    @_locked
    def _on_enable_torque(self, request, response):
        if not self._connected():
            response.success, response.message = False, f'bridge is {self._core.state_text}'
            return response
        if not request.data:  # the deactivate transition (or, inactive, the same by hand)
            if self._lifecycle == 'active':
                self.trigger_deactivate()
                errors = self._deactivate_errors
            else:
                with self._bus.patient(PATIENT_MARGIN_S):
                    errors = self._bus.torque_off_all()
                self._log_event(self._core.torque_enabled(False, 'torque off on request'))
            response.success = not errors
            response.message = self._torque_off_report(errors)
            return response
        if self._lifecycle == 'active':  # torque on again: re-align, no torque-off between
            why = self._torque_on()
            self._sync_lifecycle()
        else:  # the activate transition
            self._activate_error = ''
            self.trigger_activate()
            why = self._activate_error
        response.success = not why
        response.message = why or 'goals aligned with the present positions, torque on'
        return response

    @_locked
    def _on_emergency_stop(self, request, response):
        if not self._bus.is_open:
            self._estop_pending = True
            response.success = False
            response.message = (
                f'port {self._params.values.port} is not open ({self._core.state_text}): '
                f'nothing was written, torque state unknown; {self._watchdog_text()}; torque '
                'is written off when the port comes back, and the bridge stays estop')
            self.get_logger().error(f'emergency_stop: {response.message}')
            return response
        errors = self._bus.torque_off_all()
        self._log_event(self._core.emergency_stop())  # a fault stays latched, and named
        self._sync_lifecycle()  # active -> inactive: the e-stop is a deactivation too
        response.success = not errors
        response.message = self._torque_off_report(errors)
        return response

    def _watchdog_text(self) -> str:
        seconds = self._params.values.bus_watchdog
        if seconds <= 0.0:
            return 'the bus watchdog is off (bus_watchdog 0): the servos keep their last goal'
        return (f'the servos stop by their bus watchdog {seconds:g} s after the last '
                'instruction, if it was armed')

    def _torque_off_report(self, errors: List[DxlError]) -> str:
        """Return what a torque-off achieved: confirmed, not confirmed, or unknown per servo."""
        if not errors:
            return 'torque off, confirmed by every servo'
        failed = {e.dxl_id for e in errors if e.dxl_id is not None}
        if any(e.port_lost for e in errors):
            return ('port lost during the torque-off: torque state unknown '
                    f'({"; ".join(str(e) for e in errors)}); {self._watchdog_text()}')
        confirmed = [m.label for m in self._motors if m.dxl_id not in failed]
        unconfirmed = [m.label for m in self._motors if m.dxl_id in failed]
        return (f'torque off broadcast; confirmed by {", ".join(confirmed) or "no servo"}; '
                f'NOT confirmed by {", ".join(unconfirmed) or "-"}: '
                + '; '.join(str(e) for e in errors))

    @_locked
    def _on_reboot_faulted(self, request, response):
        if not self._connected():
            response.success, response.message = False, f'bridge is {self._core.state_text}'
            return response
        ids = self._core.faulted_ids
        if not ids:
            response.success, response.message = True, 'no faulted motor'
            return response
        done, failed = [], []
        with self._bus.patient(PATIENT_MARGIN_S):
            for dxl_id in ids:
                try:
                    done.append(self._reboot_one(dxl_id))
                except DxlError as error:
                    failed.append(f'{self._core.by_id[dxl_id].motor.label}: {error}')
                except ServoStillFaulted as error:
                    failed.append(str(error))
        if not self._core.faulted_ids:
            self._log_event(self._core.faults_cleared())  # ESTOP stays ESTOP
        response.success = not failed
        response.message = '; '.join(done + failed)
        self.get_logger().info(f'reboot_faulted: {response.message}')
        return response

    def _reboot_one(self, dxl_id: int) -> str:
        """Reboot one servo, restore its whole turns and its settings; return a report."""
        status = self._core.by_id[dxl_id]
        reference = status.true_ticks if status.true_ticks is not None else status.zero_offset
        self._bus.reboot(dxl_id)
        time.sleep(REBOOT_SETTLE_S)  # a cause still present (a low supply) re-latches by then
        servo_ticks = self._bus.read(dxl_id, ct.PRESENT_POSITION)
        status.turn_offset = bl.restore_turns(servo_ticks, reference)
        status.servo_ticks = servo_ticks
        status.hold_at(servo_ticks)
        bits = self._bus.read(dxl_id, ct.HARDWARE_ERROR_STATUS)
        if bits:
            for event in self._core.hardware_fault(dxl_id, bits):
                self._log_event(event)
            names = ', '.join(ct.decode_hardware_error(bits))
            raise ServoStillFaulted(
                f'{status.motor.label} rebooted but faulted again within '
                f'{1e3 * REBOOT_SETTLE_S:.0f} ms: hardware error {names} (its cause is still '
                'there: check supply, temperature, load); torque stays off on it')
        for name, value in bl.profile_registers(self._params.values).items():
            self._bus.write(dxl_id, name, value)
        self._bus.write(dxl_id, ct.GOAL_POSITION, servo_ticks)
        self._arm_watchdog([dxl_id])
        if self._core.torque_on:
            self._bus.write(dxl_id, ct.TORQUE_ENABLE, 1)
        self._core.clear_fault(dxl_id)
        return (f'{status.motor.label} rebooted at {status.angle:+.3f} rad (turn offset '
                f'{status.turn_offset // ct.TICKS_PER_REV:+d})')

    @_locked
    def _on_capture_calibration(self, request, response):
        state = self._core.state
        if not self._connected() or state == bl.BridgeState.RUNNING:
            response.success = False
            response.message = (f'bridge is {self._core.state_text}: capture at rest (no '
                                'fresh motor_goals), connected')
            return response
        if any(s.true_ticks is None for s in self._core.status.values()):
            response.success, response.message = False, 'no present position of every motor'
            return response
        offsets = {name: s.true_ticks for name, s in self._core.status.items()}
        try:
            path = bl.save_calibration(self._params.values.calibration_file, self._motors,
                                       offsets)
        except OSError as error:
            response.success, response.message = False, f'cannot write calibration: {error}'
            return response
        for name, status in self._core.status.items():
            status.zero_offset = offsets[name]
        response.success = True
        response.message = f'zero offsets written to {path}: ' + ', '.join(
            f'{name} {value}' for name, value in offsets.items())
        self.get_logger().info(response.message)
        return response

    # -- parameters -------------------------------------------------------------------------
    @_locked
    def _on_params(self, old, new, changed) -> None:
        self._period = 1.0 / new.control_rate  # the control thread's next deadline uses it
        if changed & {'profile_velocity', 'profile_acceleration'}:
            self._profile_pending = True
        if 'bus_watchdog' in changed:
            self._watchdog_armed = False
        if 'control_thread_priority' in changed:
            self._priority_pending = True  # applied by the control thread before its next cycle
        if changed & {'position_min', 'position_max'}:
            self._core.set_limits(bl.motors_from_params(new))
        self._core.slew = self._slew(new)  # one immutable snapshot, like the parameters
        self._core.command_timeout = new.command_timeout
        self._core.servo_lost_timeout = new.servo_lost_timeout
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{name}={new[name]!r}' for name in sorted(changed)))

    # -- shutdown ---------------------------------------------------------------------------
    def close(self) -> bool:
        """
        Stop the timers, turn torque off on every servo and close the port (idempotent).

        Return False if the port was open and torque off was not confirmed by every servo
        (``run_node`` then exits with status 1: a parent, such as bringup, learns it).
        """
        if self._closed:
            return self._closed_cleanly
        self._closed = True
        self._stop_timers()
        was_open = self._bus.is_open
        with self._bus.patient(PATIENT_MARGIN_S):  # the broadcast went first: now confirm
            errors = self._bus.close(torque_off=True)
        self._core.torque_on = False
        self._closed_cleanly = not (was_open and errors)
        if was_open:
            if errors:
                self.get_logger().error('closing: torque off not confirmed: '
                                        + '; '.join(str(e) for e in errors))
            else:
                self.get_logger().info('closed: torque off on every servo, port released')
        return self._closed_cleanly

    def destroy_node(self):
        """Turn torque off (if not done yet), then destroy the node."""
        self.close()
        self._goal_intake.destroy()
        return super().destroy_node()


def _started_bridge() -> DynamixelBridgeNode:
    node = DynamixelBridgeNode()
    try:
        if node.autostart:
            node.start()
        else:
            node.get_logger().info('autostart false: unconfigured; ros2 lifecycle set '
                                   '/dynamixel_bridge configure (then activate)')
    except BaseException:
        node.destroy_node()
        raise
    return node


def main(args=None):
    """Run the dynamixel_bridge until Ctrl-C or shutdown; torque goes off on every exit."""
    sys.exit(run_node(_started_bridge, args, startup_errors=(BridgeStartupError,)))


if __name__ == '__main__':
    main()
