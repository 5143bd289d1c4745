"""What the bridge's /diagnostics say, ROS-free: one status for the bus, one per motor."""

from typing import List, NamedTuple, Tuple

from periwave_ros.core import control_table as ct
from periwave_ros.core.bridge_core import BridgeCore, BridgeState
from periwave_ros.core.cycle_stats import CycleStats
from periwave_ros.core.motors import MotorStatus
from periwave_ros.core.realtime import Scheduling


OK, WARN, ERROR, STALE = 0, 1, 2, 3
TEMPERATURE_WARN_C = 60
VOLTAGE_WARN_RANGE_V = (9.5, 12.6)
SUCCESS_RATE_WARN = 0.99
SERVO_HARDWARE_PREFIX = 'dynamixel:'  # a motor status's hardware_id: this, then its ID
MISSED_CYCLES_WARN = 0.01  # fraction of late cycles that makes the bridge status WARN


class DiagnosticContent(NamedTuple):
    """One diagnostic status, ROS-free: level (OK/WARN/ERROR/STALE), texts and key-values."""

    level: int
    name: str
    message: str
    hardware_id: str
    values: List[Tuple[str, str]]


def motor_diagnostic(motor_status: MotorStatus) -> DiagnosticContent:
    """Return the diagnostic status of one motor."""
    motor = motor_status.motor
    problems: List[Tuple[int, str]] = []
    if motor_status.lost:
        problems.append((ERROR, f'lost: {motor_status.consecutive_misses} reads unanswered'))
    if motor_status.hardware_error or motor_status.alert:
        names = ', '.join(ct.decode_hardware_error(motor_status.hardware_error)) or 'alert'
        problems.append((ERROR, f'hardware error: {names}'))
    if motor_status.temperature_c is not None and motor_status.temperature_c >= \
            TEMPERATURE_WARN_C:
        problems.append((WARN, f'hot: {motor_status.temperature_c} degC'))
    if motor_status.voltage_v is not None and not (
            VOLTAGE_WARN_RANGE_V[0] <= motor_status.voltage_v <= VOLTAGE_WARN_RANGE_V[1]):
        problems.append((WARN, f'supply {motor_status.voltage_v:.1f} V'))
    if motor_status.reads >= 100 and motor_status.success_rate < SUCCESS_RATE_WARN:
        problems.append((WARN, f'{100 * motor_status.success_rate:.1f} % of reads answered'))
    if motor_status.watchdog is not None and motor_status.watchdog < 0:
        problems.append((WARN, 'bus watchdog tripped'))
    level = max((p[0] for p in problems), default=OK)
    message = '; '.join(p[1] for p in problems) or 'OK'
    angle = motor_status.angle

    def text(value, fmt):
        return 'unknown' if value is None else format(value, fmt)

    values = [
        ('dxl_id', str(motor.dxl_id)),
        ('position_rad', text(angle, '.4f')),
        ('velocity_rad_s', f'{motor_status.velocity:.3f}'),
        ('load_percent', f'{motor_status.load_percent:.1f}'),
        ('temperature_degC', text(motor_status.temperature_c, 'd')),
        ('input_voltage_V', text(motor_status.voltage_v, '.1f')),
        ('hardware_error', ', '.join(ct.decode_hardware_error(motor_status.hardware_error))
         or 'none'),
        ('comm_success_rate_percent', f'{100.0 * motor_status.success_rate:.2f}'),
        ('reads', str(motor_status.reads)),
        ('consecutive_missed_reads', str(motor_status.consecutive_misses)),
        ('zero_offset_ticks', str(motor_status.zero_offset)),
        ('turn_offset_ticks', str(motor_status.turn_offset)),
        ('last_error', motor_status.last_error or 'none'),
    ]
    return DiagnosticContent(level, f'dynamixel_bridge: {motor.name}', message,
                             f'{SERVO_HARDWARE_PREFIX}{motor.dxl_id}', values)


BUS_STATUS_NAME = 'dynamixel_bridge: bus'  # the status of the bridge as a whole


def bridge_diagnostic(core: BridgeCore, stats: CycleStats, *, port: str, baud: int,
                      control_rate: float, wire_time_s: float,
                      scheduling: Scheduling = Scheduling('unknown')) -> DiagnosticContent:
    """
    Return the diagnostic status of the bridge as a whole.

    ``scheduling`` is what the control thread runs under; its problem (a real-time priority
    asked for and refused) makes the status WARN.
    """
    state = core.state
    many_missed = stats.cycles > 0 and stats.missed > MISSED_CYCLES_WARN * stats.cycles
    if state in (BridgeState.FAULT, BridgeState.PORT_LOST) or core.faulted_ids:
        level = ERROR  # a fault latched under ESTOP is still an error
    elif state in (BridgeState.ESTOP, BridgeState.STARTING) or many_missed or \
            scheduling.problem:
        level = WARN
    else:
        level = OK
    summary = stats.summary()
    values = [
        ('state', state.value),
        ('detail', core.detail),
        ('port', port),
        ('baud_rate', str(baud)),
        ('control_rate_Hz', f'{control_rate:g}'),
        ('cycle_time_median_ms', f'{summary["cycle_median_ms"]:.3f}'),
        ('cycle_time_p99_ms', f'{summary["cycle_p99_ms"]:.3f}'),
        ('cycle_time_max_ms', f'{summary["cycle_max_ms"]:.3f}'),
        ('wire_time_limit_ms', f'{1e3 * wire_time_s:.3f}'),
        ('cycles', str(summary['cycles'])),
        ('missed_cycles', str(summary['missed_cycles'])),
        ('goals_accepted', str(core.goals_accepted)),
        ('goals_refused', str(core.goals_refused)),
        ('last_refusal', core.last_refusal or 'none'),
        ('stale_holds', str(core.stale_holds)),
        ('faults_seen', str(len(core.faults_seen))),
        ('catching_up', core.catch_up_text() or 'none'),
        ('control_thread_scheduling', scheduling.text),
    ]
    message = core.state_text
    if core.catching_up:
        message += f' (goal jump, catching up: {", ".join(core.catching_up)})'
    if many_missed:
        message += f' ({stats.missed} of {stats.cycles} cycles late)'
    if scheduling.problem:
        message += f' (control thread: {scheduling.problem})'
    return DiagnosticContent(level, BUS_STATUS_NAME, message, port, values)
