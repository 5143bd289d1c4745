"""
The bridge's hardware component, ROS-free: the Dynamixel bus and the servos' state machine.

:class:`DynamixelSystem` follows ros2_control's ``SystemInterface``: :meth:`configure` opens
the port, identifies and checks the servos and aligns the goals (torque off);
:meth:`torque_on` is activate, :meth:`deactivate` holds and turns torque off,
:meth:`shut_down` is cleanup and error processing (torque off, port closed); per control
cycle :meth:`cycle` writes the goals and reads the states. It does the I/O; BridgeCore
decides. The node gives it what it needs of ROS as callables (a logger, the ROS time, where
the states and the state go), so it runs and is tested without rclpy.

Two locks: ``lock`` (one user of the bus at a time: the cycle, services, transitions) and
``core_lock`` (BridgeCore, taken briefly, always after ``lock`` when both are needed; let go
while the cycle and a reconnection wait on the serial port).
"""

import threading
import time
from typing import Callable, Dict, List, Optional

from periwave_ros.core import bridge_logic as bl
from periwave_ros.core import control_table as ct
from periwave_ros.core.bridge import bring_up
from periwave_ros.core.dxl_bus import DxlBus, DxlError, GOAL_RESEND_S, sync_cycle_wire_time
from periwave_ros.core.slow_poll import SlowRead

THROTTLE_S = 2.0
RECONNECT_PERIOD_S = 1.0
RETRIES = 2  # single reads/writes (start-up, services, alerts) repeat a lost reply
PATIENT_MARGIN_S = 0.05  # reply timeout margin outside the control cycle (start-up, services)
# the slow poll's reads (address, length): the bus watchdog; input voltage and temperature
WATCHDOG_READ = (ct.BUS_WATCHDOG.address, ct.BUS_WATCHDOG.size)
SUPPLY_READ = (ct.PRESENT_INPUT_VOLTAGE.address,
               ct.PRESENT_TEMPERATURE.end - ct.PRESENT_INPUT_VOLTAGE.address)


def slew_of(p) -> bl.GoalSlew:
    """Return the goal slew the parameters ``p`` ask for."""
    return bl.GoalSlew(catch_up_speed=p.goal_catch_up_speed,
                       jump_threshold=p.goal_jump_threshold, period=1.0 / p.control_rate)


class DynamixelSystem:
    """
    The servos on one bus: their bring-up, torque, control cycle and faults (see the module).

    ``params`` is the parameter snapshot (:meth:`apply_params` swaps it). Callables:
    ``log`` (an object with ``info``, ``warning``, ``error``), ``report(event)`` logs a
    BridgeCore event and publishes the state, ``publish_state()`` publishes it if it changed,
    ``publish_states(states)`` the servos read this cycle, ``now()`` the ROS time [s],
    ``on_reconnected()`` is told (from the control thread) that the port is back, torque off.
    """

    def __init__(self, params, *, log, report: Callable, publish_state: Callable,
                 publish_states: Callable, now: Callable[[], float],
                 on_reconnected: Callable[[], None]):
        self.params = params
        self.log = log
        self.report = report
        self.publish_state = publish_state
        self._publish_states = publish_states
        self._now = now
        self._on_reconnected = on_reconnected
        self.motors = bl.motors_from_params(params)
        self.core = bl.BridgeCore(self.motors, command_timeout=params.command_timeout,
                                  servo_lost_timeout=params.servo_lost_timeout,
                                  slew=slew_of(params))
        self.bus = DxlBus(params.port, params.baud_rate, [m.dxl_id for m in self.motors],
                          timeout_margin=params.packet_timeout_margin, retries=RETRIES)
        self.stats = bl.CycleStats()
        self.wire_time = sync_cycle_wire_time(len(self.motors), params.baud_rate)
        self.lock = threading.RLock()
        self.core_lock = threading.RLock()
        self.baud_in_use: Optional[int] = None  # read back at bring-up (no bus lock later)
        self.byte_time_s = 10.0 / params.baud_rate  # of the baud rate in use, at bring-up
        self.watchdog_armed = False
        self.profile_pending = True
        self.estop_pending = False  # ~/emergency_stop while the port was lost
        self.last_cycle_start: Optional[float] = None
        self._next_reconnect = 0.0
        self._warned_zero_stamp = False
        self._catching_up: List[str] = []
        self._next_log: Dict[str, float] = {}
        self.closed = False  # close() ran (torque off, port released)
        self._closed_cleanly = True  # close() confirmed torque off on every servo (or no port)

    # -- the lifecycle (under ``lock`` and ``core_lock``) -----------------------------------
    def configure(self) -> None:
        """Bring the servos up, torque off; raise DxlError, CalibrationError or a startup error."""
        with self.bus.patient(PATIENT_MARGIN_S):
            bring_up.bring_up(self, first=True)

    def torque_on(self) -> str:
        """Align the goals and turn torque on; return '' or why torque stays off (on all)."""
        refusal = self.core.torque_refusal()  # any faulted motor, in any state (ESTOP too)
        if refusal:
            self.log.warning(f'torque stays off: {refusal}')
            return f'torque stays off: {refusal}'
        try:
            with self.bus.patient(PATIENT_MARGIN_S):
                self._enable_torque()
        except (DxlError, bl.TorqueNotOn) as error:
            with self.bus.patient(PATIENT_MARGIN_S):
                self.bus.torque_off_all()
            self.report(self.core.torque_enabled(
                False, f'torque-on failed: {error}; torque off on every servo; call '
                '~/enable_torque'))
            if isinstance(error, DxlError) and error.port_lost:
                self.lose_port(error)
            return f'torque stays off on every servo: {error}'
        return ''

    def _enable_torque(self) -> None:
        """
        Align every goal with the present position, turn torque on and read it back.

        Raises DxlError, or bl.TorqueNotOn naming the servos whose TORQUE_ENABLE reads 0 (a
        latched shutdown, a brown-out): the caller turns torque off on all of them.
        """
        states = bring_up.read_all_states(self)
        self.core.on_states(states, (), time.monotonic())
        self.bus.sync_write_goal_positions(self.core.align_goals())
        for motor in self.motors:
            self.bus.write(motor.dxl_id, ct.TORQUE_ENABLE, 1)
        off = [m.label for m in self.motors
               if self.bus.read(m.dxl_id, ct.TORQUE_ENABLE) != 1]
        if off:
            raise bl.TorqueNotOn(f'TORQUE_ENABLE reads 0 on {", ".join(off)} after torque-on')
        self.report(self.core.torque_enabled(True))

    def deactivate(self) -> List[DxlError]:
        """Hold and turn torque off; return the servos' errors on the way."""
        was_on = self.core.torque_on
        self.core.hold_here()
        errors: List[DxlError] = []
        if self.bus.is_open:
            with self.bus.patient(PATIENT_MARGIN_S):
                errors = self.bus.torque_off_all()
        if was_on and self.core.state not in (bl.BridgeState.ESTOP, bl.BridgeState.PORT_LOST):
            self.report(self.core.torque_enabled(False, 'torque off on request'))
        self.core.torque_on = False
        return errors

    def torque_off(self) -> List[DxlError]:
        """Turn torque off on every servo (inactive, by hand); return the errors met."""
        with self.bus.patient(PATIENT_MARGIN_S):
            errors = self.bus.torque_off_all()
        self.report(self.core.torque_enabled(False, 'torque off on request'))
        return errors

    def shut_down(self, why: str) -> List[DxlError]:
        """Turn torque off and close the port (cleanup, error processing); the state says why."""
        with self.bus.patient(PATIENT_MARGIN_S):
            errors = self.bus.close(torque_off=True)
        self.core.torque_on = False
        self.report(self.core.set_state(bl.BridgeState.STARTING, why))
        return errors

    def close(self) -> bool:
        """
        Turn torque off on every servo and close the port (idempotent; the cycle stopped).

        Return False if the port was open and torque off was not confirmed by every servo.
        """
        if self.closed:
            return self._closed_cleanly
        self.closed = True
        was_open = self.bus.is_open
        with self.bus.patient(PATIENT_MARGIN_S):  # the broadcast went first: now confirm
            errors = self.bus.close(torque_off=True)
        self.core.torque_on = False
        self._closed_cleanly = not (was_open and errors)
        if was_open:
            if errors:
                self.log.error('closing: torque off not confirmed: '
                               + '; '.join(str(e) for e in errors))
            else:
                self.log.info('closed: torque off on every servo, port released')
        return self._closed_cleanly

    def connected(self) -> bool:
        """Return whether the servos are up (not starting, port not lost)."""
        return self.core.state not in (bl.BridgeState.STARTING, bl.BridgeState.PORT_LOST)

    # -- the control cycle (control thread, under ``lock``) ---------------------------------
    def cycle(self, early: Optional[Dict[int, int]]) -> None:
        """
        One control cycle: goals decided, one Sync Write (unless unchanged), one Sync Read.

        ``early`` are the goals written on arrival since the last cycle (not sent twice). The
        BridgeCore lock is let go while the cycle waits on the serial port, so a motor_goals
        callback never waits for the bus; while the port is lost, a reconnection instead.
        """
        started = time.monotonic()
        try:
            with self.core_lock:
                lost = self.core.state == bl.BridgeState.PORT_LOST
                if not lost:
                    goals = self._decide_goals(started)
            if lost:  # its I/O (seconds, with silent servos) without the BridgeCore lock
                self._try_reconnect()
                return
            if goals and goals != early:  # unchanged since the early write: not sent twice
                # nor goals unchanged since the last cycle's: the Sync Read feeds the watchdog
                self.bus.sync_write_goal_positions(goals, resend_after=GOAL_RESEND_S)
            states, errors = self.bus.read_states()
            with self.core_lock:
                events = self._take_states(states, errors)
        except DxlError as error:
            self.on_bus_error(error)
            return
        with self.core_lock:
            for event in events:
                self.report(event)
            self._publish_states(states)
            self.publish_state()
            duration = time.monotonic() - started
            period = 1.0 / self.params.control_rate
            late = self.stats.record(started, duration, period)
        if late and self.every('late', THROTTLE_S * 5):
            self.log.warning(
                f'control cycle late or overran: {1e3 * duration:.2f} ms (period '
                f'{1e3 * period:.2f} ms, {self.stats.missed} so far)')

    def write_arrived_goals(self) -> Optional[Dict[int, int]]:
        """Write the goals that just arrived (between cycles); return them if written."""
        if self.profile_pending or not self.watchdog_armed:
            return None  # the next cycle writes the profiles and arms the watchdog first
        with self.core_lock:
            if self.core.state not in (bl.BridgeState.RUNNING, bl.BridgeState.HOLDING):
                return None
            goals, event = self.core.goals_for_cycle(self._now())
            self.report(event)
            if self.core.state != bl.BridgeState.RUNNING or not goals:
                return None
        try:
            self.bus.sync_write_goal_positions(goals, resend_after=GOAL_RESEND_S)
        except DxlError as error:
            self.on_bus_error(error)
            return None
        return goals

    def _decide_goals(self, started: float) -> Dict[int, int]:
        """Keep the watchdog and profiles up to date; return this cycle's goals."""
        p = self.params
        gap = None if self.last_cycle_start is None else started - self.last_cycle_start
        self.last_cycle_start = started
        if not self.watchdog_armed:
            self.arm_watchdog()
        elif gap is not None and 0.0 < p.bus_watchdog < gap:
            values, _ = self.bus.read_entry_all(ct.BUS_WATCHDOG)
            self.handle_watchdogs(values, f'the bridge stalled for {gap:.3f} s')
        if self.profile_pending:
            self.write_profiles()
        goals, event = self.core.goals_for_cycle(self._now())
        self.report(event)
        self._log_catch_up()
        return goals

    def _take_states(self, states, errors) -> List[bl.Event]:
        """Feed one Sync Read to BridgeCore; read the error status of new alerts."""
        events, alerts = self.core.on_states(states, errors, time.monotonic())
        for dxl_id, error in errors.items():
            self.core.by_id[dxl_id].last_error = error.detail
        for dxl_id in alerts:
            try:
                bits = self.bus.read(dxl_id, ct.HARDWARE_ERROR_STATUS)
            except DxlError as error:
                if error.port_lost:
                    raise
                bits = 0  # the alert bit alone: still a fault
            events.extend(self.core.hardware_fault(dxl_id, bits))
        return events

    def _log_catch_up(self) -> None:
        catching = self.core.catching_up
        if catching and not self._catching_up:
            self.log.warning(f'goal jump: {self.core.catch_up_text()}; the written goals catch '
                             'up at goal_catch_up_speed '
                             f'{self.params.goal_catch_up_speed:g} rad/s')
        elif catching:
            if self.every('catching up', THROTTLE_S):
                self.log.info(f'catching up: {self.core.catch_up_text()}')
        elif self._catching_up:
            self.log.info('caught up: goals pass through unchanged')
        self._catching_up = catching

    # -- the bus: profiles, watchdog, faults, a lost port -----------------------------------
    def write_profiles(self) -> None:
        """Write the profile registers the parameters ask for to every servo."""
        registers = bl.profile_registers(self.params)
        ids = [m.dxl_id for m in self.motors]
        for name, value in registers.items():
            self.bus.sync_write(name, dict.fromkeys(ids, value))
        self.profile_pending = False

    def arm_watchdog(self, ids: Optional[List[int]] = None) -> None:
        """(Re-)arm the bus watchdog of ``ids`` (None: every servo) at ``bus_watchdog``."""
        ids = [m.dxl_id for m in self.motors] if ids is None else ids
        units = bl.watchdog_units(self.params.bus_watchdog)
        self.bus.sync_write(ct.BUS_WATCHDOG, dict.fromkeys(ids, 0))
        if units:
            self.bus.sync_write(ct.BUS_WATCHDOG, dict.fromkeys(ids, units))
        self.watchdog_armed = True

    def handle_watchdogs(self, values: Dict[int, int], why: str) -> None:
        """Keep the BUS_WATCHDOG values read; re-arm and hold those that tripped."""
        tripped = [dxl_id for dxl_id, value in values.items() if value < 0]
        for dxl_id, value in values.items():
            self.core.by_id[dxl_id].watchdog = value
        if tripped:
            labels = ', '.join(self.core.by_id[i].motor.label for i in tripped)
            self.log.warning(f'bus watchdog tripped on {labels} ({why}): the servos '
                             'stopped; re-arming and holding position')
            self.core.hold_here()
            self.arm_watchdog(tripped)

    def take_slow_reading(self, piece: SlowRead, data: Dict[int, bytes]) -> None:
        """Keep what a piece of the slow poll read (under both locks)."""
        if (piece.address, piece.length) == WATCHDOG_READ:
            self.handle_watchdogs({dxl_id: ct.decode(ct.BUS_WATCHDOG, payload)
                                   for dxl_id, payload in data.items()},
                                  'no instruction within the watchdog time')
            return
        for dxl_id, payload in data.items():
            status = self.core.by_id[dxl_id]
            status.voltage_v = ct.voltage_raw_to_volt(
                ct.decode(ct.PRESENT_INPUT_VOLTAGE, payload[:2]))
            status.temperature_c = payload[2]

    def on_bus_error(self, error: DxlError) -> None:
        """Lose the port on a lost port; log (throttled) any other bus error of the cycle."""
        with self.core_lock:
            if error.port_lost:
                self.lose_port(error)
            elif self.every('cycle error', THROTTLE_S):
                self.log.error(f'control cycle: {error}')

    def lose_port(self, error: DxlError) -> None:
        """Close the port (no torque-off: it is gone) and reconnect from the cycle (PORT_LOST)."""
        self.bus.close(torque_off=False)
        self.core.torque_on = False
        self.watchdog_armed = False
        self._next_reconnect = time.monotonic() + RECONNECT_PERIOD_S
        self.report(self.core.set_state(
            bl.BridgeState.PORT_LOST, f'{error}; the servo watchdogs stop the motors; '
            'reconnecting'))
        self.publish_state()

    def _try_reconnect(self) -> None:
        if time.monotonic() < self._next_reconnect:
            return
        self._next_reconnect = time.monotonic() + RECONNECT_PERIOD_S
        try:
            with self.bus.patient(PATIENT_MARGIN_S):
                bring_up.bring_up(self, first=False)
        except (DxlError, bl.BridgeStartupError) as error:
            self.bus.close()
            if self.every('reconnect', THROTTLE_S * 5):
                self.log.warning(f'reconnect failed: {error}')
            with self.core_lock:
                self.core.set_state(bl.BridgeState.PORT_LOST, f'reconnecting: {error}')
            return
        self.last_cycle_start = None
        self._on_reconnected()  # back with torque off: active -> inactive, on the executor

    # -- goals and parameters (under ``core_lock``; parameters under both) -----------------
    def accept_goals(self, names, positions, stamp: float, velocities) -> bool:
        """Take a motor_goals message (``stamp`` [s], 0: none); log a refusal (throttled)."""
        now = self._now()
        if stamp == 0.0:
            if not self._warned_zero_stamp:
                self._warned_zero_stamp = True
                self.log.warning('motor_goals without header.stamp: using the arrival time '
                                 '(staleness cannot see upstream delay)')
            stamp = now
        try:
            self.core.accept_goals(names, positions, stamp, now, velocities)
        except bl.GoalRefused as refusal:
            if refusal.by_state:  # bridge_state already says why; a waiting gait is normal
                if self.every('not followed', THROTTLE_S * 5):
                    self.log.info(f'motor_goals not followed: {refusal}')
            elif self.every('refused', THROTTLE_S):
                self.log.warning(f'motor_goals refused, nothing written: {refusal}')
            return False
        return True

    def apply_params(self, new, changed) -> None:
        """Take a new parameter snapshot; what changed reaches the servos at the next cycle."""
        self.params = new
        if changed & {'profile_velocity', 'profile_acceleration'}:
            self.profile_pending = True
        if 'bus_watchdog' in changed:
            self.watchdog_armed = False
        if changed & {'position_min', 'position_max'}:
            self.core.set_limits(bl.motors_from_params(new))
        self.core.slew = slew_of(new)  # one immutable snapshot, like the parameters
        self.core.command_timeout = new.command_timeout
        self.core.servo_lost_timeout = new.servo_lost_timeout

    def diagnostic_contents(self, scheduling) -> list:
        """Return the bridge's and every motor's diagnostic content (under the core lock)."""
        p = self.params
        in_use = self.baud_in_use
        contents = [bl.bridge_diagnostic(self.core, self.stats, port=p.port,
                                         baud=p.baud_rate if in_use is None else in_use,
                                         control_rate=p.control_rate,
                                         wire_time_s=self.wire_time,
                                         scheduling=scheduling)]
        return contents + [bl.motor_diagnostic(s) for s in self.core.status.values()]

    def every(self, key: str, seconds: float) -> bool:
        """Return True at most once per ``seconds`` per key (a throttle that costs nothing)."""
        now = time.monotonic()
        if now < self._next_log.get(key, 0.0):
            return False
        self._next_log[key] = now + seconds
        return True
