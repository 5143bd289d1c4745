"""
Bringing the servos up, ROS-free: at configure and again after a lost port.

Open the port, ping and check every servo, set each up (return delay, torque off on both axes
before any EEPROM write, operating mode, watchdog, profiles), restore the whole turns and
align the goals, torque off. The functions work on a
:class:`~periwave_ros.core.bridge.system.DynamixelSystem` under its bus lock; BridgeCore is
changed under its core lock only, never through the I/O (a reconnection to silent servos
waits seconds on timeouts).
"""

import time
from typing import Dict

from periwave_ros.core import bridge_logic as bl
from periwave_ros.core import control_table as ct
from periwave_ros.core.dxl_bus import DxlError, ftdi_latency_ms, sync_cycle_wire_time

STARTUP_ATTEMPTS = 3  # Sync Reads of the start-up and torque-on before giving up


def bring_up(system, *, first: bool) -> None:
    """Open the port, identify and configure the servos, align the goals (torque off)."""
    p = system.params
    system.bus.open_port()
    system.baud_in_use = system.bus.baud_in_use
    _warn_ftdi_latency(system, p.port)
    _identify_servos(system)
    hardware_errors = _configure_servos(system)
    states = read_all_states(system)
    core = system.core
    with system.core_lock:
        core.torque_on = False
        for dxl_id, bits in hardware_errors.items():
            status = core.by_id[dxl_id]
            status.hardware_error, status.alert = bits, bool(bits)
        system.byte_time_s = 10.0 / (p.baud_rate if system.baud_in_use is None
                                     else system.baud_in_use)
        if first:
            _load_zero_offsets(system)
        _restore_frames(system, first, states)
        goals = core.align_goals()
    system.bus.sync_write_goal_positions(goals)
    system.watchdog_armed = False
    with system.core_lock:
        _report_state_after_bring_up(system, first)
        system.log.info(
            f'dynamixel_bridge up on {p.port} at {baud_text(system)}: '
            + ', '.join(f'{s.motor.label} {s.angle:+.3f} rad' for s in core.status.values())
            + f'; wire time per cycle {1e3 * system.wire_time:.2f} ms at '
            f'{p.control_rate:g} Hz')
        system.publish_state()


def read_all_states(system) -> Dict[int, object]:
    """Sync Read until every servo answered (a few attempts); raise DxlError if not."""
    states: Dict[int, object] = {}
    ids = [m.dxl_id for m in system.motors]
    for _ in range(STARTUP_ATTEMPTS):
        found, errors = system.bus.read_states(ids)
        states.update(found)
        ids = list(errors)
        if not ids:
            return states
    raise next(iter(errors.values()))


def baud_text(system) -> str:
    """Return the baud rate in use, or the configured one if it could not be read back."""
    in_use = system.baud_in_use
    if in_use is None:
        return f'{system.params.baud_rate} bit/s (configured; not read back)'
    return f'{in_use} bit/s'


def _warn_ftdi_latency(system, port: str) -> None:
    latency = ftdi_latency_ms(port)
    if latency is not None and latency > 1:
        system.log.warning(
            f'{port}: FTDI latency timer is {latency} ms; replies will time out. Set it '
            f'to 1 ms: echo 1 | sudo tee /sys/bus/usb-serial/devices/'
            f'{port.rsplit("/", 1)[-1]}/latency_timer')


def _identify_servos(system) -> None:
    """Ping every ID and check its model; raise BridgeStartupError naming the bad ones."""
    p = system.params
    missing, wrong = [], []
    for motor in system.motors:
        try:
            model = system.bus.ping(motor.dxl_id)  # retried: one lost reply must not abort
        except DxlError:
            missing.append(motor.label)
            continue
        if model != bl.EXPECTED_MODEL:
            wrong.append(f'{motor.label} is model {model}')
    if missing:
        raise bl.BridgeStartupError(
            f'no answer from {", ".join(missing)} on {p.port} at {p.baud_rate} bit/s '
            '(check power, wiring, IDs and the baud rate)')
    if wrong:
        raise bl.BridgeStartupError(f'{"; ".join(wrong)}, expected {bl.EXPECTED_MODEL} '
                                    '(2XL430-W250)')


def _configure_servos(system) -> Dict[int, int]:
    """Return delay, torque off, operating mode, watchdog, profiles; hardware errors by ID."""
    bus, motors = system.bus, system.motors
    delays = {m.dxl_id: bus.read(m.dxl_id, ct.RETURN_DELAY_TIME) for m in motors}
    slowest = max(delays.values()) * ct.RETURN_DELAY_UNIT_S
    bus.return_delay = slowest
    if slowest > bl.SLOW_RETURN_DELAY_S:
        system.log.warning(
            f'return delay up to {1e6 * slowest:.0f} us (RETURN_DELAY_TIME '
            f'{max(delays.values())}): adds {1e3 * len(delays) * slowest:.1f} ms to every '
            'Sync Read; set RETURN_DELAY_TIME to 0 (e.g. in Dynamixel Wizard)')
    system.wire_time = sync_cycle_wire_time(len(motors), system.params.baud_rate, slowest)
    # torque off everywhere first: a 2XL430 locks its EEPROM (OPERATING_MODE) while
    # either of its two axes holds torque
    for motor in motors:
        bus.write(motor.dxl_id, ct.TORQUE_ENABLE, 0)
    hardware_errors = {}
    for motor in motors:
        hardware_errors[motor.dxl_id] = bus.read(motor.dxl_id, ct.HARDWARE_ERROR_STATUS)
        if bus.read(motor.dxl_id, ct.OPERATING_MODE) != ct.OperatingMode.EXTENDED_POSITION:
            bus.write(motor.dxl_id, ct.OPERATING_MODE, ct.OperatingMode.EXTENDED_POSITION)
        bus.write(motor.dxl_id, ct.BUS_WATCHDOG, 0)  # clears a tripped watchdog too
    system.write_profiles()
    return hardware_errors


def _load_zero_offsets(system) -> None:
    p = system.params
    offsets = bl.load_calibration(p.calibration_file, system.motors)
    if offsets is None:
        system.log.warning(
            f'no calibration file {bl.calibration_path(p.calibration_file)}: angles '
            'are measured from tick 0 of each servo; call ~/capture_calibration at '
            'the reference pose')
    for name, status in system.core.status.items():
        status.zero_offset = 0 if offsets is None else offsets[name]


def _restore_frames(system, first: bool, states: Dict[int, object]) -> None:
    """Restore the whole turns from every present position (``states``, by ID)."""
    core = system.core
    for dxl_id, state in states.items():
        status = core.by_id[dxl_id]
        last_true = status.true_ticks
        if first or last_true is None:
            status.turn_offset = bl.startup_turn_offset(state.position, status.zero_offset)
        else:  # reconnected: keep the turn nearest the last known position
            status.turn_offset = bl.restore_turns(state.position, last_true)
    core.on_states(states, (), time.monotonic())
    for status in core.status.values():
        if not status.motor.position_min <= status.angle <= status.motor.position_max:
            system.log.warning(
                f'{status.motor.label} starts at {status.angle:.3f} rad, outside '
                f'[{status.motor.position_min:g}, {status.motor.position_max:g}] rad')


def _report_state_after_bring_up(system, first: bool) -> None:
    """Latched hardware errors, a pending e-stop, or torque off: the state says which."""
    core, report = system.core, system.report
    faulted = [s.motor.label for s in core.status.values() if s.hardware_error]
    for dxl_id in core.faulted_ids if faulted else ():
        for event in core.hardware_fault(dxl_id, core.by_id[dxl_id].hardware_error):
            report(event)
    if system.estop_pending:  # torque went off above: now the e-stop is confirmed
        system.estop_pending = False
        report(core.emergency_stop())
    elif not faulted:
        report(core.torque_enabled(
            False, 'torque off; call ~/enable_torque' if first else
            'reconnected, torque off; call ~/enable_torque'))
