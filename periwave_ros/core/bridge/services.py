"""
The bridge's services on a :class:`~periwave_ros.core.bridge.system.DynamixelSystem`, ROS-free.

Each returns ``(success, message)`` as the node answers it; the caller holds both locks.
"""

import time
from typing import List, Tuple

from periwave_ros.core import bridge_logic as bl
from periwave_ros.core import control_table as ct
from periwave_ros.core.bridge.system import PATIENT_MARGIN_S
from periwave_ros.core.dxl_bus import DxlError

REBOOT_SETTLE_S = 0.1  # after a reboot, wait this long before reading the error status back


class ServoStillFaulted(Exception):
    """A rebooted servo reports a hardware error again; the text names the servo and error."""


def emergency_stop(system) -> Tuple[bool, str]:
    """Torque off on every servo now; with the port lost, at its return (and ESTOP)."""
    if not system.bus.is_open:
        system.estop_pending = True
        message = (
            f'port {system.params.port} is not open ({system.core.state_text}): '
            f'nothing was written, torque state unknown; {watchdog_text(system)}; torque '
            'is written off when the port comes back, and the bridge stays estop')
        system.log.error(f'emergency_stop: {message}')
        return False, message
    errors = system.bus.torque_off_all()
    system.report(system.core.emergency_stop())  # a fault stays latched, and named
    return not errors, torque_off_report(system, errors)


def watchdog_text(system) -> str:
    """Return what stops the servos without the bridge: their bus watchdog, or nothing."""
    seconds = system.params.bus_watchdog
    if seconds <= 0.0:
        return 'the bus watchdog is off (bus_watchdog 0): the servos keep their last goal'
    return (f'the servos stop by their bus watchdog {seconds:g} s after the last '
            'instruction, if it was armed')


def torque_off_report(system, errors: List[DxlError]) -> str:
    """Return what a torque-off achieved: confirmed, not confirmed, or unknown per servo."""
    if not errors:
        return 'torque off, confirmed by every servo'
    failed = {e.dxl_id for e in errors if e.dxl_id is not None}
    if any(e.port_lost for e in errors):
        return ('port lost during the torque-off: torque state unknown '
                f'({"; ".join(str(e) for e in errors)}); {watchdog_text(system)}')
    confirmed = [m.label for m in system.motors if m.dxl_id not in failed]
    unconfirmed = [m.label for m in system.motors if m.dxl_id in failed]
    return (f'torque off broadcast; confirmed by {", ".join(confirmed) or "no servo"}; '
            f'NOT confirmed by {", ".join(unconfirmed) or "-"}: '
            + '; '.join(str(e) for e in errors))


def reboot_faulted(system) -> Tuple[bool, str]:
    """Reboot every faulted servo and restore its turns and settings; report each."""
    core = system.core
    if not system.connected():
        return False, f'bridge is {core.state_text}'
    ids = core.faulted_ids
    if not ids:
        return True, 'no faulted motor'
    done, failed = [], []
    with system.bus.patient(PATIENT_MARGIN_S):
        for dxl_id in ids:
            try:
                done.append(_reboot_one(system, dxl_id))
            except DxlError as error:
                failed.append(f'{core.by_id[dxl_id].motor.label}: {error}')
            except ServoStillFaulted as error:
                failed.append(str(error))
    if not core.faulted_ids:
        system.report(core.faults_cleared())  # ESTOP stays ESTOP
    message = '; '.join(done + failed)
    system.log.info(f'reboot_faulted: {message}')
    return not failed, message


def _reboot_one(system, dxl_id: int) -> str:
    """Reboot one servo, restore its whole turns and its settings; return a report."""
    bus, core = system.bus, system.core
    status = core.by_id[dxl_id]
    reference = status.true_ticks if status.true_ticks is not None else status.zero_offset
    bus.reboot(dxl_id)
    time.sleep(REBOOT_SETTLE_S)  # a cause still present (a low supply) re-latches by then
    servo_ticks = bus.read(dxl_id, ct.PRESENT_POSITION)
    status.turn_offset = bl.restore_turns(servo_ticks, reference)
    status.servo_ticks = servo_ticks
    status.hold_at(servo_ticks)
    bits = bus.read(dxl_id, ct.HARDWARE_ERROR_STATUS)
    if bits:
        for event in core.hardware_fault(dxl_id, bits):
            system.report(event)
        names = ', '.join(ct.decode_hardware_error(bits))
        raise ServoStillFaulted(
            f'{status.motor.label} rebooted but faulted again within '
            f'{1e3 * REBOOT_SETTLE_S:.0f} ms: hardware error {names} (its cause is still '
            'there: check supply, temperature, load); torque stays off on it')
    for name, value in bl.profile_registers(system.params).items():
        bus.write(dxl_id, name, value)
    bus.write(dxl_id, ct.GOAL_POSITION, servo_ticks)
    system.arm_watchdog([dxl_id])
    if core.torque_on:
        bus.write(dxl_id, ct.TORQUE_ENABLE, 1)
    core.clear_fault(dxl_id)
    return (f'{status.motor.label} rebooted at {status.angle:+.3f} rad (turn offset '
            f'{status.turn_offset // ct.TICKS_PER_REV:+d})')


def capture_calibration(system) -> Tuple[bool, str]:
    """Write every motor's present position as its zero offset to the calibration file."""
    core = system.core
    if not system.connected() or core.state == bl.BridgeState.RUNNING:
        return False, (f'bridge is {core.state_text}: capture at rest (no fresh motor_goals), '
                       'connected')
    if any(s.true_ticks is None for s in core.status.values()):
        return False, 'no present position of every motor'
    offsets = {name: s.true_ticks for name, s in core.status.items()}
    try:
        path = bl.save_calibration(system.params.calibration_file, system.motors, offsets)
    except OSError as error:
        return False, f'cannot write calibration: {error}'
    for name, status in core.status.items():
        status.zero_offset = offsets[name]
    message = f'zero offsets written to {path}: ' + ', '.join(
        f'{name} {value}' for name, value in offsets.items())
    system.log.info(message)
    return True, message
