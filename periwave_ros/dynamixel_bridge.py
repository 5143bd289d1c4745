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
with the reason. :meth:`close` turns torque off and runs on every exit path of ``main``.

This module only maps ROS onto the ROS-free bridge (:mod:`periwave_ros.core.bridge`), split as
ros2_control splits a hardware component: ``DynamixelSystem`` owns the bus and the servos'
state machine (configure, activate, deactivate, cleanup, error; the cycle's write and read),
``ControlLoop`` the control thread (absolute deadlines, ``motor_goals`` taken by the thread
itself through ``ThreadIntake``, the slow poll between cycles; a timer here begins each round
and publishes /diagnostics), ``BridgeCore`` the safety decisions, among them the goal slew: a
goal that jumps (after torque-on, a HOLDING spell, a restarted gait) is caught up with at
``goal_catch_up_speed`` instead of at the servos' profile velocity.
"""

import functools
import sys
import time
from typing import Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from periwave_ros.core import bridge_logic as bl
from periwave_ros.core.bridge import services
from periwave_ros.core.bridge.loop import ControlLoop
from periwave_ros.core.bridge.services import ServoStillFaulted  # noqa: F401
from periwave_ros.core.bridge.system import DynamixelSystem
from periwave_ros.core.dxl_bus import DxlError
from periwave_ros.qos import LATCHED
from periwave_ros.ros_main import run_node
from periwave_ros.ros_params import NodeParameters
from periwave_ros.thread_intake import ThreadIntake
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

GRAPH_CHECK_PERIOD_S = 0.25  # how often the motor_goals publishers are counted
BridgeStartupError = bl.BridgeStartupError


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
    """Map ROS onto the bridge: DynamixelSystem (bus, servos) and ControlLoop (the thread)."""

    def __init__(self, **kwargs):
        super().__init__('dynamixel_bridge', **kwargs)
        self._lifecycle = 'unconfigured'
        self._configure_error = ''
        self._activate_error = ''
        self._deactivate_errors = []
        self._params = NodeParameters(self, bl.BRIDGE_TABLE, on_applied=self._on_params)
        self._states_pub = self.create_publisher(JointState, 'motor_states', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._state_pub = self.create_publisher(String, 'bridge_state', LATCHED)
        self._published_state: Optional[str] = None
        self._matched_goal_publishers = 0
        self._next_graph_check = 0.0
        self._cycle_error: Optional[BaseException] = None
        self._cycle_failed = self.create_guard_condition(self._raise_cycle_error)
        # the control thread finished a round of the slow poll: /diagnostics with its readings
        self._slow_round_done = self.create_guard_condition(self._publish_diagnostics_now)
        # the control thread reconnected (torque off): the executor deactivates, in turn with
        # ~/change_state (two transitions at once raise, which would end the node)
        self._torque_went_off = self.create_guard_condition(self._sync_lifecycle)
        self.hardware = DynamixelSystem(
            self._params.values, log=self.get_logger(), report=self._log_event,
            publish_state=self._publish_state, publish_states=self._publish_states,
            now=lambda: self.get_clock().now().nanoseconds * 1e-9,
            on_reconnected=self._torque_went_off.trigger)
        # BridgeCore, the bus and the locks, as the callbacks (and the tests) use them
        self._core, self._bus, self._motors = (self.hardware.core, self.hardware.bus,
                                               self.hardware.motors)
        self._lock, self._core_lock = self.hardware.lock, self.hardware.core_lock
        self._states_msg = JointState(name=[m.name for m in self._motors])
        # taken by the control thread while it runs (no executor wake-up per goal), by the
        # executor's callback otherwise
        self._goal_intake = ThreadIntake(
            self, JointState, 'motor_goals', self._accept_goals, 10,
            event_callbacks=SubscriptionEventCallbacks(matched=self._on_goal_publishers_matched))
        self.control_loop = ControlLoop(self.hardware, self._goal_intake,
                                        accept=self._accept_goals, on_error=self._hand_over,
                                        on_round_done=self._slow_round_done.trigger)
        self._slow_timer = None
        self.create_service(SetBool, '~/enable_torque', self._on_enable_torque)
        self.create_service(Trigger, '~/emergency_stop', self._on_emergency_stop)
        for name, service in (('reboot_faulted', services.reboot_faulted),
                              ('capture_calibration', services.capture_calibration)):
            self.create_service(Trigger, f'~/{name}',
                                functools.partial(self._on_trigger, service))
        self._publish_state()

    @property
    def stats(self) -> bl.CycleStats:
        """Return the control-cycle statistics (``hardware.stats``)."""
        return self.hardware.stats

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
            self.hardware.configure()
        except (DxlError, bl.CalibrationError, BridgeStartupError) as error:
            self._configure_error = str(error)
            self._log_event(self._core.set_state(bl.BridgeState.STARTING,
                                                 f'start-up failed: {error}'))
            return TransitionCallbackReturn.ERROR  # on_error: torque off, port closed
        except Exception as error:  # a bug: rclpy would swallow it; say what it was
            self._configure_error = f'{type(error).__name__}: {error}'
            self.get_logger().error(f'configure: {self._configure_error}')
            return TransitionCallbackReturn.ERROR
        self._stop_cycle()
        self._slow_timer = self.create_timer(self._params.values.diagnostics_period,
                                             self._on_slow)
        self.control_loop.start()
        self._lifecycle = 'inactive'
        return TransitionCallbackReturn.SUCCESS

    @_locked
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._activate_error = self.hardware.torque_on()
        if self._activate_error:
            return TransitionCallbackReturn.FAILURE  # stays inactive, torque off
        self._lifecycle = 'active'
        return TransitionCallbackReturn.SUCCESS

    @_locked
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate_errors = self.hardware.deactivate()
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
        """Stop the cycle, turn torque off, close the port; the state says why."""
        self._stop_cycle()
        self._lifecycle = 'unconfigured'
        return self.hardware.shut_down(why)

    def _stop_cycle(self) -> None:
        if self._slow_timer is not None:
            self.destroy_timer(self._slow_timer)
            self._slow_timer = None
        self.control_loop.stop()

    @_locked
    def _sync_lifecycle(self) -> None:
        """
        Deactivate if torque went off by other means (e-stop, reconnection, a failed re-on).

        Executor only (the control thread triggers ``_torque_went_off``): a lifecycle
        transition must not run beside one that ~/change_state runs.
        """
        if self._lifecycle == 'active' and not self._core.torque_on:
            self.trigger_deactivate()

    def _hand_over(self, error: BaseException) -> None:
        """Raise a control thread's exception again on the executor (its exit path)."""
        if self.context.ok():
            self._cycle_error = error
            self._cycle_failed.trigger()

    def _raise_cycle_error(self) -> None:
        if self._cycle_error is not None:
            error, self._cycle_error = self._cycle_error, None
            raise error

    # -- topics: motor_goals in; motor_states, bridge_state, /diagnostics out ----------------
    @_core_locked
    def _accept_goals(self, msg: JointState) -> bool:
        """Take motor_goals: the control thread's intake, or the executor while none runs."""
        self._check_goal_publishers()
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        return self.hardware.accept_goals(msg.name, msg.position, stamp, msg.velocity)

    @_core_locked
    def _on_goal_publishers_matched(self, info) -> None:
        """Note the count (control thread or executor); the next check uses it."""
        self._matched_goal_publishers = info.current_count
        self._next_graph_check = 0.0  # the next goal or slow timer checks the graph at once

    def _check_goal_publishers(self) -> None:
        """Fault while more than one node publishes motor_goals (two stacks in one domain)."""
        monotonic = time.monotonic()
        if monotonic < self._next_graph_check:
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

    def _publish_states(self, states) -> None:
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
            status = by_id[motor.dxl_id]
            msg.name.append(motor.name)
            msg.position.append(status.angle)
            msg.velocity.append(status.velocity)
            msg.effort.append(status.load_percent)  # percent of maximum torque, not N m
        self._states_pub.publish(msg)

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

    def _on_slow(self) -> None:
        """
        Begin a round of the slow poll, or publish /diagnostics now (executor).

        No bus I/O here: the control thread reads the round between its cycles
        (:meth:`ControlLoop.poll_slowly`) and has /diagnostics published once the round is
        in. While the port is lost (no round), or a round is still under way, /diagnostics
        go out now with what there is.
        """
        with self._core_lock:
            self._check_goal_publishers()  # also when no goal arrives (the other stack stopped)
            began = self.control_loop.begin_slow_round()
        if not began:
            self._publish_diagnostics_now()

    def _publish_diagnostics_now(self) -> None:
        with self._core_lock:
            contents = self.hardware.diagnostic_contents(self.control_loop.scheduling)
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        for content in contents:
            array.status.append(DiagnosticStatus(
                level=bytes((content.level,)), name=content.name, message=content.message,
                hardware_id=content.hardware_id,
                values=[KeyValue(key=k, value=v) for k, v in content.values]))
        self._diag_pub.publish(array)

    # -- services ---------------------------------------------------------------------------
    @_locked
    def _on_enable_torque(self, request, response):
        system = self.hardware
        if not system.connected():
            response.success, response.message = False, f'bridge is {self._core.state_text}'
            return response
        if not request.data:  # the deactivate transition (or, inactive, the same by hand)
            if self._lifecycle == 'active':
                self.trigger_deactivate()
                errors = self._deactivate_errors
            else:
                errors = system.torque_off()
            response.success = not errors
            response.message = services.torque_off_report(system, errors)
            return response
        if self._lifecycle == 'active':  # torque on again: re-align, no torque-off between
            why = system.torque_on()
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
        was_open = self._bus.is_open
        response.success, response.message = services.emergency_stop(self.hardware)
        if was_open:
            self._sync_lifecycle()  # active -> inactive: the e-stop is a deactivation too
        return response

    @_locked
    def _on_trigger(self, service, request, response):
        """Answer ~/reboot_faulted or ~/capture_calibration with ``service(hardware)``."""
        response.success, response.message = service(self.hardware)
        return response

    # -- parameters -------------------------------------------------------------------------
    @_locked
    def _on_params(self, old, new, changed) -> None:
        self.control_loop.period = 1.0 / new.control_rate  # the control thread's next deadline
        if 'control_thread_priority' in changed:
            self.control_loop.priority_pending = True  # applied by the thread before a cycle
        self.hardware.apply_params(new, changed)
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{name}={new[name]!r}' for name in sorted(changed)))

    # -- shutdown ---------------------------------------------------------------------------
    def close(self) -> bool:
        """
        Stop the cycle, turn torque off on every servo and close the port (idempotent).

        Return False if the port was open and torque off was not confirmed by every servo
        (``run_node`` then exits with status 1: a parent, such as bringup, learns it).
        """
        if not self.hardware.closed:
            self._stop_cycle()
        return self.hardware.close()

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
