"""
The bridge's safety state machine, without ROS.

:class:`BridgeCore` decides, cycle by cycle, which goal each servo gets: the latest accepted
``motor_goals`` while they are fresh, otherwise the position each servo had when the bridge
started holding. It never talks to the bus; the node feeds it Sync Read results and writes what
it returns.
"""

import enum
import math
from typing import Dict, Iterable, List, Mapping, NamedTuple, Optional, Sequence, Tuple

from periwave_ros.core import control_table as ct
from periwave_ros.core.goals import check_goals, GoalRefused, GoalSlew, MAX_SLEW_DT_S
from periwave_ros.core.motors import Motor, MotorStatus


class BridgeStartupError(Exception):
    """The bridge cannot start as configured (port, missing or wrong servos, calibration)."""


class TorqueNotOn(Exception):
    """Torque-on was written but TORQUE_ENABLE reads 0 on some servo; the text names them."""


class BridgeState(enum.Enum):
    """What the bridge does; ``bridge_state`` publishes the lowercase value alone."""

    STARTING = 'STARTING'  # start-up not finished
    READY = 'READY'  # connected, torque off
    HOLDING = 'HOLDING'  # torque on, no fresh motor_goals: every motor holds its position
    RUNNING = 'RUNNING'  # torque on, following motor_goals
    FAULT = 'FAULT'  # a hardware error or a lost servo: everything holds, gait must pause
    ESTOP = 'ESTOP'  # emergency stop: torque off until ~/enable_torque
    PORT_LOST = 'PORT_LOST'  # the port vanished: reconnecting (torque state unknown)

    @property
    def gait_may_run(self) -> bool:
        """Return whether a gait may keep sending goals (torque on and no fault)."""
        return self in (BridgeState.HOLDING, BridgeState.RUNNING)


class Event(NamedTuple):
    """Something the node should log (level: 'info', 'warning' or 'error')."""

    level: str
    text: str


MIN_MISSES = 3  # reads in a row a servo must miss before it can be lost


def _pass_through_key(motor_status: MotorStatus) -> tuple:
    """Return what a slew step that passed the target through depends on."""
    s = motor_status
    return (s.target, s.target_stamp, s.target_velocity, s.goal_ticks, s.written_angle,
            s.zero_offset, s.turn_offset)


class BridgeCore:
    """Safety state and goal selection of the bridge (pure; the node does the I/O)."""

    def __init__(self, motors: Iterable[Motor], *, command_timeout: float,
                 servo_lost_timeout: float, slew: GoalSlew = GoalSlew()):
        self.motors: Dict[str, Motor] = {m.name: m for m in motors}
        self.status: Dict[str, MotorStatus] = {n: MotorStatus(m) for n, m in self.motors.items()}
        self.by_id: Dict[int, MotorStatus] = {s.motor.dxl_id: s for s in self.status.values()}
        self.command_timeout = command_timeout
        self.servo_lost_timeout = servo_lost_timeout
        self.state = BridgeState.STARTING
        self.detail = 'starting up'
        self.torque_on = False
        self.last_goal_stamp: Optional[float] = None
        self.goals_accepted = 0
        self.goals_refused = 0
        self.last_refusal = ''
        self.stale_holds = 0
        self.faults_seen: List[str] = []
        self.conflict = ''  # why goals are refused: another stack publishes motor_goals too
        self.slew = slew
        self._last_cycle: Optional[float] = None  # `now` of the last goals_for_cycle
        # skip the slew step of a motor whose target passed through unchanged last time
        # (False: every step computed, as the test of that shortcut compares)
        self.reuse_pass_through = True

    # -- configuration ----------------------------------------------------------------------
    def set_limits(self, motors: Iterable[Motor]) -> None:
        """Take new software limits (same names and IDs)."""
        for motor in motors:
            self.motors[motor.name] = motor
            self.status[motor.name].motor = motor

    def set_state(self, state: BridgeState, detail: str) -> Optional[Event]:
        """Change state; return an Event if it changed (state changes are logged at INFO)."""
        changed = state != self.state or detail != self.detail
        old = self.state
        self.state, self.detail = state, detail
        if not changed:
            return None
        level = 'error' if state in (BridgeState.FAULT, BridgeState.PORT_LOST) else 'info'
        if state == old:
            return Event(level, f'{state.value}: {detail}')
        return Event(level, f'{old.value} -> {state.value}: {detail}')

    @property
    def state_text(self) -> str:
        """Return 'STATE: detail' (log lines, service answers; /diagnostics message)."""
        return f'{self.state.value}: {self.detail}'

    # -- readings ---------------------------------------------------------------------------
    def align_goals(self) -> Dict[int, int]:
        """Set every goal to the present position; return them (servo frame) by ID."""
        self.hold_here()
        return self.goals_by_id()

    def goals_by_id(self) -> Dict[int, int]:
        """Return the goal of every motor that has one (servo frame)."""
        return {s.motor.dxl_id: s.goal_ticks for s in self.status.values()
                if s.goal_ticks is not None}

    def on_states(self, states: Mapping[int, object], missing: Iterable[int],
                  now: float = 0.0) -> Tuple[List[Event], List[int]]:
        """
        Take one Sync Read: ``states`` by ID (ServoState-like), ``missing`` IDs, ``now`` [s].

        A servo is lost when it missed at least MIN_MISSES reads in a row and has not answered
        for ``servo_lost_timeout`` (time, not cycles: a stalled machine must not lose servos).

        Returns ``(events, new_alert_ids)``: the node reads HARDWARE_ERROR_STATUS of the new
        alert IDs and calls :meth:`hardware_fault`.
        """
        events: List[Event] = []
        new_alerts: List[int] = []
        for dxl_id, state in states.items():
            motor_status = self.by_id[dxl_id]
            motor_status.reads += 1
            motor_status.answers += 1
            motor_status.consecutive_misses = 0
            motor_status.last_answer = now
            motor_status.servo_ticks = state.position
            motor_status.velocity_raw = state.velocity
            motor_status.load_raw = state.load
            if state.hardware_alert and not motor_status.alert:
                new_alerts.append(dxl_id)
            motor_status.alert = state.hardware_alert
        for dxl_id in missing:
            motor_status = self.by_id[dxl_id]
            motor_status.reads += 1
            motor_status.consecutive_misses += 1
            if motor_status.last_answer is None:
                motor_status.last_answer = now
            silent_for = now - motor_status.last_answer
            if (motor_status.consecutive_misses >= MIN_MISSES and not motor_status.lost
                    and silent_for >= self.servo_lost_timeout):
                motor_status.lost = True
                text = (f'{motor_status.motor.label} lost: no reply for {silent_for:.2f} s '
                        f'({motor_status.consecutive_misses} reads)')
                self.faults_seen.append(text)
                events.append(Event('error', text))
                event = self._enter_fault(text)
                if event:
                    events.append(event)
        return events, new_alerts

    def hardware_fault(self, dxl_id: int, bits: int) -> List[Event]:
        """Record a hardware error read from HARDWARE_ERROR_STATUS; everything holds."""
        motor_status = self.by_id[dxl_id]
        motor_status.hardware_error = bits
        motor_status.alert = True
        names = ', '.join(ct.decode_hardware_error(bits)) or 'alert bit without error bits'
        text = f'{motor_status.motor.label} hardware error: {names}'
        self.faults_seen.append(text)
        events = [Event('error', text)]
        event = self._enter_fault(text)
        if event:
            events.append(event)
        return events

    def _enter_fault(self, text: str) -> Optional[Event]:
        self.hold_here()
        faulted = [s.motor.name for s in self.status.values() if s.faulted]
        return self.set_state(BridgeState.FAULT,
                              f'{text}; holding all motors ({", ".join(faulted)} faulted); '
                              'call ~/reboot_faulted')

    def hold_here(self) -> None:
        """Make every motor hold where it is now (and forget the motor_goals targets)."""
        for motor_status in self.status.values():
            if motor_status.servo_ticks is not None:
                motor_status.hold_at(motor_status.servo_ticks)
            else:
                motor_status.target = motor_status.slewed_target = None
                motor_status.slewed_stamp = None
                motor_status.slewed_velocity = 0.0
                motor_status.catching_up = False

    def clear_fault(self, dxl_id: int) -> None:
        """Forget the fault of a rebooted servo."""
        motor_status = self.by_id[dxl_id]
        motor_status.hardware_error = 0
        motor_status.alert = False
        motor_status.lost = False
        motor_status.consecutive_misses = 0
        motor_status.last_answer = None

    @property
    def faulted_ids(self) -> List[int]:
        """Return the IDs of faulted motors."""
        return [s.motor.dxl_id for s in self.status.values() if s.faulted]

    def fault_summary(self) -> str:
        """Return 'motor3 (ID 3): hardware error: overload; ...' for the faulted motors."""
        parts = []
        for motor_status in self.status.values():
            if not motor_status.faulted:
                continue
            why = []
            if motor_status.lost:
                why.append('lost')
            if motor_status.hardware_error or motor_status.alert:
                why.append('hardware error: ' + (', '.join(
                    ct.decode_hardware_error(motor_status.hardware_error)) or 'alert'))
            parts.append(f'{motor_status.motor.label}: {", ".join(why)}')
        return '; '.join(parts)

    def torque_refusal(self) -> Optional[str]:
        """
        Return why torque must not go on, or None.

        Any faulted motor refuses it, whatever the state: a fault stays latched under ESTOP
        (and everywhere else) until ~/reboot_faulted clears it.
        """
        if self.faulted_ids:
            return f'{self.fault_summary()}: call ~/reboot_faulted first'
        if self.conflict:
            return f'{self.conflict}: stop the other publisher first'
        if self.state == BridgeState.FAULT:
            return f'{self.detail}: call ~/reboot_faulted first'
        return None

    def emergency_stop(self) -> Optional[Event]:
        """Note an emergency stop (torque already off); a latched fault stays in the detail."""
        self.torque_on = False
        if self.faulted_ids:
            detail = (f'emergency stop: torque off; still faulted: {self.fault_summary()}; '
                      'call ~/reboot_faulted, then ~/enable_torque')
        else:
            detail = 'emergency stop: torque off; ~/enable_torque to resume'
        return self.set_state(BridgeState.ESTOP, detail)

    def publisher_conflict(self, text: str) -> Optional[Event]:
        """
        Note that motor_goals has more than one publisher (``text`` names them), or no longer.

        While it lasts every motor holds and every goal is refused (two stacks would drive each
        other's motors): FAULT, which pauses a gait. Once one publisher is left the bridge goes
        back to HOLDING (or READY) and follows only goals sent from then on, through the slew.
        """
        if text == self.conflict:
            return None
        self.conflict = text
        if text:
            self.hold_here()
            self.last_goal_stamp = None
            self.faults_seen.append(text)
            if self.state in (BridgeState.STARTING, BridgeState.PORT_LOST, BridgeState.ESTOP):
                return Event('error', f'{text}: motor_goals refused')
            return self.set_state(BridgeState.FAULT, f'{text}; holding all motors, motor_goals '
                                  'refused until one publisher is left')
        if self.state != BridgeState.FAULT or self.faulted_ids:
            return Event('info', 'one motor_goals publisher again')
        self.last_goal_stamp = None
        if self.torque_on:
            return self.set_state(BridgeState.HOLDING, 'one motor_goals publisher again: '
                                  'holding, waiting for fresh motor_goals')
        return self.set_state(BridgeState.READY, 'one motor_goals publisher again, torque off')

    def faults_cleared(self) -> Optional[Event]:
        """Note that every faulted motor was rebooted; an emergency stop stays in force."""
        self.last_goal_stamp = None  # follow only goals sent after the recovery
        if self.conflict:
            return self.set_state(BridgeState.FAULT, f'{self.conflict}; faulted motors '
                                  'rebooted, holding all motors, motor_goals refused')
        if self.state == BridgeState.ESTOP:
            return self.set_state(BridgeState.ESTOP, 'emergency stop: torque off; faulted '
                                  'motors rebooted; ~/enable_torque to resume')
        if self.torque_on:
            return self.set_state(BridgeState.HOLDING, 'faulted motors rebooted, holding')
        return self.set_state(BridgeState.READY, 'faulted motors rebooted, torque off')

    # -- goals ------------------------------------------------------------------------------
    def accept_goals(self, names: Sequence[str], positions: Sequence[float],
                     stamp: float, now: float,
                     velocities: Sequence[float] = ()) -> Dict[str, float]:
        """
        Check and take a motor_goals message (``stamp`` and ``now`` in seconds).

        ``velocities`` [rad/s] (optional, one per name) only widen what counts as normal
        motion for the goal slew; missing or non-finite ones count as 0. The goals are written
        by :meth:`goals_for_cycle`, through the slew.

        Raises GoalRefused (and counts it) if the message is bad, if the bridge is not in a
        state that follows goals, or if it is already stale.
        """
        try:
            if self.conflict:
                raise GoalRefused(self.conflict)
            if not self.state.gait_may_run:
                raise GoalRefused(f'bridge is {self.state.value} ({self.detail})',
                                  by_state=True)
            age = now - stamp
            if age > self.command_timeout:
                raise GoalRefused(f'stale: header.stamp is {age:.3f} s old, more than '
                                  f'command_timeout {self.command_timeout:g} s')
            if -age > self.command_timeout:  # would stay "fresh" long after its sender died
                raise GoalRefused(f'header.stamp is {-age:.3f} s in the future, more than '
                                  f'command_timeout {self.command_timeout:g} s (clocks?)')
            goals = check_goals(self.motors, names, positions)
            ticks = {}
            for name, angle in goals.items():
                value = self.status[name].angle_to_servo_ticks(angle)
                if abs(value) > ct.EXTENDED_POSITION_LIMIT:
                    raise GoalRefused(f'{name} goal {angle:.4f} rad is {value} ticks, beyond '
                                      f'the servo range +-{ct.EXTENDED_POSITION_LIMIT}')
                ticks[name] = value
        except GoalRefused as refusal:
            self.goals_refused += 1
            self.last_refusal = str(refusal)
            raise
        if len(velocities) != len(names):
            velocities = (0.0,) * len(names)
        for name, velocity in zip(names, velocities):
            motor_status = self.status[name]
            motor_status.target = goals[name]
            motor_status.target_velocity = velocity if math.isfinite(velocity) else 0.0
            motor_status.target_stamp = stamp
        self.last_goal_stamp = stamp if self.last_goal_stamp is None else max(
            stamp, self.last_goal_stamp)
        self.goals_accepted += 1
        return goals

    def goals_for_cycle(self, now: float) -> Tuple[Dict[int, int], Optional[Event]]:
        """
        Return the goals to write this cycle (servo frame, by ID) and a state event.

        While RUNNING each motor's goal goes through the goal slew (:class:`GoalSlew`), its time
        step the time since the last cycle (one period at first, at most MAX_SLEW_DT_S);
        :attr:`catching_up` names the motors whose goal jumped.
        """
        dt = self.slew.period if self._last_cycle is None else now - self._last_cycle
        dt = min(max(dt, 0.0), MAX_SLEW_DT_S)
        self._last_cycle = now
        event = None
        if self.state in (BridgeState.RUNNING, BridgeState.HOLDING):
            fresh = (self.last_goal_stamp is not None
                     and now - self.last_goal_stamp <= self.command_timeout)
            if fresh and self.state == BridgeState.HOLDING:
                event = self.set_state(BridgeState.RUNNING, 'following motor_goals')
            elif not fresh and self.state == BridgeState.RUNNING:
                self.hold_here()
                self.stale_holds += 1
                age = now - self.last_goal_stamp
                event = self.set_state(
                    BridgeState.HOLDING, f'motor_goals stale ({age:.2f} s old > '
                    f'command_timeout {self.command_timeout:g} s): holding position')
            if self.state == BridgeState.RUNNING:
                self._slew_goals(dt)
        elif not self.torque_on:
            self.align_goals()  # torque off: keep the goal on the present position
        return self.goals_by_id(), event

    def _slew_goals(self, dt: float) -> None:
        for motor_status in self.status.values():
            if self.reuse_pass_through and not motor_status.catching_up and (
                    motor_status.passed_through == _pass_through_key(motor_status)):
                # the same target as the last step, which passed it through, and nothing
                # moved goal_ticks since: the step would pass it through to the same ticks
                # (the cycle after an early write of the same goals, every cycle)
                continue
            written = motor_status.written_goal
            if motor_status.target is None or written is None:
                continue
            goal_dt = 0.0 if motor_status.slewed_stamp is None else min(
                max(motor_status.target_stamp - motor_status.slewed_stamp, 0.0),
                self.command_timeout)
            velocity = max(abs(motor_status.target_velocity), abs(motor_status.slewed_velocity))
            angle, motor_status.catching_up = self.slew.step(
                written, motor_status.target, motor_status.slewed_target, velocity, dt,
                motor_status.catching_up, goal_dt)
            motor_status.slewed_target = motor_status.target
            motor_status.slewed_stamp = motor_status.target_stamp
            motor_status.slewed_velocity = motor_status.target_velocity
            motor_status.goal_ticks = motor_status.angle_to_servo_ticks(angle)
            motor_status.written_angle = angle
            # not catching up means the step returned the target itself: passed through
            motor_status.passed_through = (
                None if motor_status.catching_up else _pass_through_key(motor_status))

    @property
    def catching_up(self) -> List[str]:
        """Return the names of the motors whose written goal is catching up with a jump."""
        return [name for name, s in self.status.items() if s.catching_up]

    def catch_up_text(self) -> str:
        """Return 'motor1 2.950 rad, motor2 ... behind' for the catching-up motors, or ''."""
        parts = [f'{name} {abs(s.target - s.written_goal):.3f} rad'
                 for name, s in self.status.items()
                 if s.catching_up and s.target is not None and s.written_goal is not None]
        return ', '.join(parts) + ' behind' if parts else ''

    def torque_enabled(self, enabled: bool, detail: str = '') -> Optional[Event]:
        """Note that torque was turned on (goals aligned) or off."""
        self.torque_on = enabled
        if enabled:
            self.last_goal_stamp = None  # only goals that arrive from now on are followed
            return self.set_state(BridgeState.HOLDING, detail or 'torque on, waiting for '
                                  'motor_goals')
        return self.set_state(BridgeState.READY, detail or 'torque off')
