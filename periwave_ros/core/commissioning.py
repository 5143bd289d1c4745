"""
Commissioning new 2XL430-W250 units: scan the bus, give each unit its IDs, check the whole bus.

The logic behind ``servo_setup`` (pure Python over :class:`~periwave_ros.core.dxl_bus.DxlBus`,
no ROS). A unit from the box answers as IDs 1 and 2 at 57 600 bit/s with a 500 us return
delay in position mode; the bridge needs module m at IDs 2m-1 and 2m, the bus baud rate,
return delay 0 and extended position mode. Four such units on one bus answer as the same two
IDs and their replies collide, so units are commissioned one at a time: the operator plugs in
module m alone and runs ``assign`` for it.

Rules every write here keeps:

* EEPROM is written only after TORQUE_ENABLE reads 0 on *both* axes of the unit (the 2XL430
  locks its EEPROM while either axis has torque on);
* every write is read back, and a value that does not read back is an error;
* only values that differ are written, so the same ``assign`` run twice changes nothing the
  second time;
* the ID changes come after the other settings (at the old IDs), the baud rate last (one write:
  the unit shares it), and everything is read back once more at the new IDs and baud rate.
"""

from dataclasses import dataclass, field
import os
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

from dynamixel_sdk import COMM_RX_CORRUPT
from periwave_ros.core import control_table as ct
from periwave_ros.core.dxl_bus import DxlBus, DxlError
import yaml

# Baud rates a 2XL430 can be set to, slowest first (BAUD_RATE codes 0..7).
STANDARD_BAUDS: Tuple[int, ...] = tuple(sorted(ct.BAUD_RATES.values()))
SETUP_MARGIN_S = 0.1  # reply margin outside any control cycle: patience costs nothing here
SETUP_RETRIES = 2  # a lost reply is tried again (every write here may be repeated safely)
BRIDGE_NODE = 'dynamixel_bridge'
MODEL_NAMES = {ct.MODEL_2XL430_W250: '2XL430-W250', ct.MODEL_XL430_W250: 'XL430-W250'}


class CommissioningError(Exception):
    """Commissioning cannot go on; the text says what was found and what to do."""


@dataclass(frozen=True)
class LabSettings:
    """What every commissioned axis gets (besides its ID and the bus baud rate)."""

    baud_rate: int = 1_000_000
    return_delay_time: int = 0  # 2 us units
    operating_mode: int = int(ct.OperatingMode.EXTENDED_POSITION)
    velocity_limit: int = ct.VELOCITY_LIMIT.default  # 0.229 rpm units
    temperature_limit: int = ct.TEMPERATURE_LIMIT.default  # degC
    max_voltage_limit: int = ct.MAX_VOLTAGE_LIMIT.default  # 0.1 V
    min_voltage_limit: int = ct.MIN_VOLTAGE_LIMIT.default  # 0.1 V

    def registers(self) -> Dict[ct.Entry, int]:
        """Return the per-axis EEPROM values (not ID, not baud rate), in write order."""
        return {
            ct.OPERATING_MODE: self.operating_mode,
            ct.RETURN_DELAY_TIME: self.return_delay_time,
            ct.VELOCITY_LIMIT: self.velocity_limit,
            ct.TEMPERATURE_LIMIT: self.temperature_limit,
            ct.MAX_VOLTAGE_LIMIT: self.max_voltage_limit,
            ct.MIN_VOLTAGE_LIMIT: self.min_voltage_limit,
        }

    def problems(self) -> List[Tuple[str, str]]:
        """
        Return ``(field, why)`` for every value the servo would refuse ([] if none).

        Checked before anything is written: each register against the 2XL430's range
        (control table), MIN_VOLTAGE_LIMIT not above MAX_VOLTAGE_LIMIT, and the baud rate.
        """
        found = []
        fields = {ct.OPERATING_MODE: 'operating_mode', ct.RETURN_DELAY_TIME: 'return_delay_time',
                  ct.VELOCITY_LIMIT: 'velocity_limit', ct.TEMPERATURE_LIMIT: 'temperature_limit',
                  ct.MAX_VOLTAGE_LIMIT: 'max_voltage_limit',
                  ct.MIN_VOLTAGE_LIMIT: 'min_voltage_limit'}
        for item, value in self.registers().items():
            low, high = item.minimum, item.maximum
            unit = f' [{item.unit}]' if item.unit else ''
            if (low is not None and value < low) or (high is not None and value > high):
                found.append((fields[item], f'{item.name} {value}{unit} is outside the '
                                            f"servo's range {low}..{high}"))
        if self.min_voltage_limit > self.max_voltage_limit:
            found.append(('min_voltage_limit',
                          f'MIN_VOLTAGE_LIMIT {self.min_voltage_limit} is above '
                          f'MAX_VOLTAGE_LIMIT {self.max_voltage_limit} '
                          f'[{ct.MIN_VOLTAGE_LIMIT.unit}]'))
        if self.baud_rate not in STANDARD_BAUDS:
            found.append(('baud_rate', f'{self.baud_rate} bit/s is not a 2XL430 baud rate '
                                       f'({", ".join(map(str, STANDARD_BAUDS))})'))
        return found

    def validate(self) -> None:
        """Raise ValueError naming every refused value (see :meth:`problems`)."""
        found = self.problems()
        if found:
            raise ValueError('; '.join(why for _, why in found) + ': nothing written')


def module_ids(module: int) -> Tuple[int, int]:
    """Return the two IDs of module ``module`` (1-based): 2m-1 and 2m."""
    if not 1 <= module <= 126:
        raise ValueError(f'module {module} is not within 1..126')
    return 2 * module - 1, 2 * module


def model_name(number: int) -> str:
    """Return 'name (number)' for a model number."""
    return f'{MODEL_NAMES.get(number, "unknown")} ({number})'


def open_bus(port: str, baud: int) -> DxlBus:
    """Open ``port`` at ``baud`` with a setup-time reply margin (DxlError if it cannot)."""
    bus = DxlBus(port, baud, timeout_margin=SETUP_MARGIN_S, retries=SETUP_RETRIES)
    bus.open_port()
    return bus


# --- scan --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Axis:
    """One servo axis that answered cleanly."""

    baud: int
    dxl_id: int
    model: int
    firmware: int
    return_delay_us: float
    operating_mode: int
    torque: int
    hardware_error: int


@dataclass(frozen=True)
class Collision:
    """An ID at which more than one servo answers: the replies garble each other."""

    baud: int
    dxl_id: int


@dataclass
class ScanResult:
    """What answered, at which baud rate, and what could not be scanned."""

    axes: List[Axis] = field(default_factory=list)
    collisions: List[Collision] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)
    bauds: List[int] = field(default_factory=list)  # the rates scanned (opened)
    requested: List[int] = field(default_factory=list)  # the rates asked for

    @property
    def found_nothing(self) -> bool:
        """Return True when no axis answered at any rate scanned."""
        return not self.axes and not self.collisions

    def table(self) -> str:
        """Return the text for people: one line per axis, then the collisions."""
        lines = [f'{"baud":>9} {"ID":>3}  {"model":<20} {"fw":>3} {"delay":>8} {"mode":<18} '
                 f'{"torque":>6}  hardware error']
        for axis in self.axes:
            try:
                mode = ct.OperatingMode(axis.operating_mode).name.lower()
            except ValueError:
                mode = str(axis.operating_mode)
            errors = ', '.join(ct.decode_hardware_error(axis.hardware_error)) or '-'
            lines.append(f'{axis.baud:>9} {axis.dxl_id:>3}  {model_name(axis.model):<20} '
                         f'{axis.firmware:>3} {axis.return_delay_us:>5.0f} us {mode:<18} '
                         f'{"on" if axis.torque else "off":>6}  {errors}')
        for hit in self.collisions:
            lines.append(f'{hit.baud:>9} {hit.dxl_id:>3}  DUPLICATE ID: more than one servo '
                         'answers (replies collide); plug in one unit at a time')
        for text in self.skipped:
            lines.append(f'note: {text}')
        if self.found_nothing:
            tried = ', '.join(str(b) for b in self.bauds) or 'none'
            rest = [b for b in STANDARD_BAUDS if b not in self.requested]
            if rest:
                lines.append(f'nothing answered at {tried} bit/s; the other rates '
                             f'({", ".join(map(str, rest))}) were not scanned: scan them all '
                             '(scan without --baud)')
            else:
                lines.append(f'nothing answered at any rate ({tried} bit/s): check the '
                             'power, the cable and the port')
        return '\n'.join(lines)


def _describe(bus: DxlBus, baud: int, dxl_id: int, model: int, firmware: int) -> Axis:
    return Axis(baud, dxl_id, model, firmware,
                bus.read(dxl_id, ct.RETURN_DELAY_TIME) * ct.RETURN_DELAY_UNIT_S * 1e6,
                bus.read(dxl_id, ct.OPERATING_MODE), bus.read(dxl_id, ct.TORQUE_ENABLE),
                bus.read(dxl_id, ct.HARDWARE_ERROR_STATUS))


def collides(bus: DxlBus, dxl_id: int, attempts: int = 2) -> bool:
    """Return whether ``dxl_id`` answers with corrupt replies every time (a duplicate ID)."""
    for _ in range(attempts):
        try:
            bus.ping(dxl_id)
            return False
        except DxlError as error:
            if error.port_lost or error.comm_result != COMM_RX_CORRUPT:
                return False
    return True


def scan(port: str, bauds: Iterable[int] = STANDARD_BAUDS,
         probe_ids: Iterable[int] = ct.FACTORY_IDS,
         progress: Optional[Callable[[str], None]] = None) -> ScanResult:
    """
    Broadcast-ping at every baud rate and describe what answers.

    A clean broadcast-ping reply names an axis; ``probe_ids`` (default: the factory IDs 1
    and 2) are also pinged one by one where the broadcast found nothing, which tells a
    duplicate ID (corrupt replies every time) from an absent one.
    """
    bauds = list(bauds)
    result = ScanResult(requested=bauds)
    for baud in bauds:
        if progress is not None:
            progress(f'scanning at {baud} bit/s')
        try:
            bus = open_bus(port, baud)
        except DxlError as error:
            if error.port_lost:
                raise
            result.skipped.append(f'{baud} bit/s not scanned: {error.detail or error}')
            continue
        result.bauds.append(baud)
        try:
            found = bus.broadcast_ping()
            for dxl_id in sorted(found):
                model, firmware = found[dxl_id]
                result.axes.append(_describe(bus, baud, dxl_id, model, firmware))
            for dxl_id in sorted(set(probe_ids) - set(found)):
                if collides(bus, dxl_id):
                    result.collisions.append(Collision(baud, dxl_id))
        finally:
            bus.close(torque_off=False)
    return result


# --- assign ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Write:
    """One planned register write."""

    dxl_id: int  # the ID the write is sent to
    item: ct.Entry
    old: int
    new: int

    def __str__(self) -> str:
        return f'ID {self.dxl_id}: {self.item.name} {self.old} -> {self.new}'


def find_unit(port: str, module: int, settings: LabSettings,
              bauds: Iterable[int] = STANDARD_BAUDS) -> Tuple[int, Tuple[int, int]]:
    """
    Return ``(baud, (first ID, second ID))`` of the one unit on the bus.

    Looks first where the unit will be once commissioned (its module IDs at the lab baud
    rate), then where a new one is (IDs 1 and 2 at 57 600 bit/s), then scans everything.
    Refuses anything but exactly two axes and no duplicate IDs: one unit must be plugged in.
    """
    targets = module_ids(module)
    for baud, ids in ((settings.baud_rate, targets), (ct.FACTORY_BAUD, ct.FACTORY_IDS)):
        bus = open_bus(port, baud)
        try:
            answering = [dxl_id for dxl_id in ids if _answers(bus, dxl_id)]
            if answering == list(ids) and len(bus.broadcast_ping()) == 2:
                return baud, tuple(ids)
        finally:
            bus.close(torque_off=False)
    found = scan(port, bauds, probe_ids=set(ct.FACTORY_IDS) | set(targets))
    if found.collisions:
        raise CommissioningError(
            'more than one unit answers as ID(s) '
            + ', '.join(f'{c.dxl_id} at {c.baud} bit/s' for c in found.collisions)
            + f': plug in module {module} alone')
    if len(found.axes) != 2 or found.axes[0].baud != found.axes[1].baud:
        seen = ', '.join(f'ID {a.dxl_id} at {a.baud} bit/s' for a in found.axes) or 'nothing'
        raise CommissioningError(f'expected the two axes of one 2XL430 unit, found {seen}: '
                                 f'plug in module {module} alone')
    for axis in found.axes:
        if axis.model != ct.MODEL_2XL430_W250:
            raise CommissioningError(f'ID {axis.dxl_id} is model {model_name(axis.model)}, '
                                     f'not {model_name(ct.MODEL_2XL430_W250)}')
    return found.axes[0].baud, (found.axes[0].dxl_id, found.axes[1].dxl_id)


def _answers(bus: DxlBus, dxl_id: int) -> bool:
    try:
        bus.ping(dxl_id)
        return True
    except DxlError as error:
        if error.port_lost:
            raise
        return False


def _write_unanswered_ok(bus: DxlBus, dxl_id: int, item: ct.Entry, value: int) -> None:
    """Write an item whose status may not come back where it was sent (ID, baud rate)."""
    try:
        bus.write(dxl_id, item, value)
    except DxlError as error:
        if error.port_lost or error.status_error:
            raise
        # no (readable) status: the read-back at the new ID or rate decides


def _write_checked(bus: DxlBus, dxl_id: int, item: ct.Entry, value: int,
                   read_id: Optional[int] = None) -> None:
    if read_id is not None and read_id != dxl_id:
        _write_unanswered_ok(bus, dxl_id, item, value)
    else:
        bus.write(dxl_id, item, value)
    back = bus.read(dxl_id if read_id is None else read_id, item)
    if back != value:
        raise CommissioningError(f'ID {dxl_id}: wrote {item.name} {value}, reads back {back}')


def plan_assign(bus: DxlBus, ids: Tuple[int, int], module: int,
                settings: LabSettings) -> List[Write]:
    """Return the writes that make the unit at ``ids`` module ``module`` (in order)."""
    writes: List[Write] = []
    for dxl_id in ids:
        for item, value in settings.registers().items():
            old = bus.read(dxl_id, item)
            if old != value:
                writes.append(Write(dxl_id, item, old, value))
    targets = module_ids(module)
    moves = [(old, new) for old, new in zip(ids, targets) if old != new]
    # an axis may not take the ID its sibling still has: move that sibling first
    if len(moves) == 2 and moves[0][1] == moves[1][0]:
        moves.reverse()
    writes.extend(Write(old, ct.ID, old, new) for old, new in moves)
    code = ct.baud_code(settings.baud_rate)
    old_code = bus.read(ids[0], ct.BAUD_RATE)
    if old_code != code:
        writes.append(Write(targets[0], ct.BAUD_RATE, old_code, code))
    return writes


@dataclass
class AssignResult:
    """What ``assign`` did (or, with dry_run, would do)."""

    module: int
    found_baud: int
    found_ids: Tuple[int, int]
    writes: List[Write]
    dry_run: bool

    def report(self) -> str:
        """Return the text ``servo_setup assign`` prints."""
        ids = module_ids(self.module)
        head = (f'module {self.module}: unit found as IDs {self.found_ids[0]} and '
                f'{self.found_ids[1]} at {self.found_baud} bit/s')
        if not self.writes:
            return f'{head}; already IDs {ids[0]} and {ids[1]} as configured: nothing to change'
        verb = 'would write' if self.dry_run else 'wrote (each read back)'
        return '\n'.join([f'{head}; {verb}:'] + [f'  {w}' for w in self.writes])


def _apply(bus: DxlBus, ids: Tuple[int, int], writes: List[Write]) -> None:
    """Turn torque off on both axes, then make ``writes``; a failure says what was written."""
    done: List[str] = []
    current = ''
    try:
        for dxl_id in ids:  # EEPROM only with torque off on both axes of the unit
            if bus.read(dxl_id, ct.TORQUE_ENABLE):
                current = f'ID {dxl_id}: TORQUE_ENABLE 1 -> 0'
                _write_checked(bus, dxl_id, ct.TORQUE_ENABLE, 0)
                done.append(current)
        for write in writes:
            current = str(write)
            if write.item is ct.ID:
                _write_checked(bus, write.dxl_id, ct.ID, write.new, read_id=write.new)
            elif write.item is ct.BAUD_RATE:
                _write_unanswered_ok(bus, write.dxl_id, ct.BAUD_RATE, write.new)
            else:
                _write_checked(bus, write.dxl_id, write.item, write.new)
            done.append(current)
    except (DxlError, CommissioningError) as error:
        left = [str(w) for w in writes if str(w) not in done and str(w) != current]
        raise CommissioningError(
            f'{error}; written (each read back) before it: {", ".join(done) or "nothing"}; '
            f'failed: {current}; not written: {", ".join(left) or "nothing"}. The unit is '
            'partly commissioned: fix the cause and run assign again (only what differs '
            'is written)') from error


def assign(port: str, module: int, settings: LabSettings, *, dry_run: bool = False,
           progress: Optional[Callable[[str], None]] = None) -> AssignResult:
    """
    Commission the one unit on the bus as module ``module``; see the module docstring.

    Every value is checked before the first write (ValueError, nothing written). A write
    that fails part way raises CommissioningError saying what was written and what not.
    """
    settings.validate()
    module_ids(module)
    baud, ids = find_unit(port, module, settings)
    if progress is not None:
        progress(f'found the unit as IDs {ids[0]} and {ids[1]} at {baud} bit/s')
    bus = open_bus(port, baud)
    try:
        writes = plan_assign(bus, ids, module, settings)
        if dry_run or not writes:
            return AssignResult(module, baud, ids, writes, dry_run)
        _apply(bus, ids, writes)
    finally:
        bus.close(torque_off=False)
    bus = open_bus(port, settings.baud_rate)  # read everything back where it now is
    try:
        for dxl_id in module_ids(module):
            expected = dict(settings.registers())
            expected[ct.BAUD_RATE] = ct.baud_code(settings.baud_rate)
            expected[ct.ID] = dxl_id
            for item, value in expected.items():
                back = bus.read(dxl_id, item)
                if back != value:
                    raise CommissioningError(f'ID {dxl_id} at {settings.baud_rate} bit/s: '
                                             f'{item.name} reads {back}, expected {value}')
    except DxlError as error:
        raise CommissioningError(f'after the writes the unit does not answer as expected: '
                                 f'{error}') from error
    finally:
        bus.close(torque_off=False)
    return AssignResult(module, baud, ids, writes, dry_run)


# --- the bridge's parameter file ---------------------------------------------------------------
def load_bridge_params(path: str) -> Dict[str, object]:
    """Return the ``dynamixel_bridge`` ros__parameters of a params file ({} if none)."""
    if not os.path.exists(path):
        return {}
    with open(path, encoding='utf-8') as handle:
        data = yaml.safe_load(handle) or {}
    return dict((data.get(BRIDGE_NODE) or {}).get('ros__parameters') or {})


def update_bridge_params(path: str, port: str, settings: LabSettings,
                         modules: Iterable[int]) -> Dict[str, object]:
    """
    Write (or update) the bridge's params file for the commissioned ``modules``.

    Sets ``port`` and ``baud_rate``, adds the modules' IDs to ``motor_ids`` (sorted), and
    gives new motors a name and the default limits; every other parameter is kept.
    """
    from periwave_ros.core import bridge_logic as bl  # the bridge's parameter specs
    params = load_bridge_params(path)
    defaults = bl.BRIDGE_TABLE.defaults()
    old_ids = list(params.get('motor_ids') or [])
    old = {name: list(params.get(name) or []) for name in
           ('motor_names', 'position_min', 'position_max')}
    ids = sorted(set(old_ids) | {i for m in modules for i in module_ids(m)})
    by_id = {}
    for index, dxl_id in enumerate(old_ids):
        by_id[dxl_id] = {name: values[index] for name, values in old.items()
                         if index < len(values)}
    params['port'] = port
    params['baud_rate'] = settings.baud_rate
    params['motor_ids'] = ids
    params['motor_names'] = [by_id.get(i, {}).get('motor_names', f'motor{i}') for i in ids]
    for name, default in (('position_min', defaults.position_min[0]),
                          ('position_max', defaults.position_max[0])):
        params[name] = [float(by_id.get(i, {}).get(name, default)) for i in ids]
    bl.BRIDGE_TABLE.candidate(defaults, params)  # a file the bridge would refuse is not written
    with open(path, 'w', encoding='utf-8') as handle:
        handle.write('# dynamixel_bridge parameters, updated by servo_setup assign\n')
        yaml.safe_dump({BRIDGE_NODE: {'ros__parameters': params}}, handle,
                       default_flow_style=None, sort_keys=False)
    return params


# --- check -------------------------------------------------------------------------------------
def check(params: Mapping[str, object], settings: Optional[LabSettings] = None,
          port: Optional[str] = None) -> List[str]:
    """
    Check the bus against the bridge's parameters; return one line per problem ([] if none).

    Checks every ``motor_ids`` entry for an answer, duplicate IDs, the model, the baud rate,
    the operating mode, the return delay, the lab's limits, a latched hardware error, and
    that the bridge's profile_velocity fits under VELOCITY_LIMIT.
    """
    port = port or str(params.get('port', ''))
    baud = int(params.get('baud_rate', 0))
    ids: Sequence[int] = list(params.get('motor_ids') or [])
    settings = settings or LabSettings(baud_rate=baud)
    settings.validate()
    problems: List[str] = []
    if not ids:
        return ['the parameter file lists no motor_ids']
    try:
        bus = open_bus(port, baud)
    except DxlError as error:
        return [f'{port}: {error}']
    expected = dict(settings.registers())
    expected[ct.BAUD_RATE] = ct.baud_code(baud)
    profile = float(params.get('profile_velocity', 0.0))
    try:
        for dxl_id in ids:
            try:
                model = bus.ping(dxl_id)
            except DxlError as error:
                if error.port_lost:
                    raise
                if collides(bus, dxl_id):
                    problems.append(f'ID {dxl_id}: more than one servo answers (duplicate ID)')
                else:
                    problems.append(f'ID {dxl_id}: no answer at {baud} bit/s')
                continue
            if model != ct.MODEL_2XL430_W250:
                problems.append(f'ID {dxl_id}: model {model_name(model)}, expected '
                                f'{model_name(ct.MODEL_2XL430_W250)}')
            for item, value in expected.items():
                actual = bus.read(dxl_id, item)
                if actual != value:
                    problems.append(f'ID {dxl_id}: {item.name} is {actual}, expected {value}')
            hardware = bus.read(dxl_id, ct.HARDWARE_ERROR_STATUS)
            if hardware:
                problems.append(f'ID {dxl_id}: hardware error '
                                f'{", ".join(ct.decode_hardware_error(hardware))}')
            limit = bus.read(dxl_id, ct.VELOCITY_LIMIT)
            if ct.rad_s_to_velocity_raw(profile) > limit:
                problems.append(f'ID {dxl_id}: profile_velocity {profile:g} rad/s is above '
                                f'VELOCITY_LIMIT {limit} ({limit * ct.VELOCITY_UNIT_RAD_S:.2f} '
                                'rad/s)')
    except DxlError as error:
        problems.append(f'{port}: {error}')
    finally:
        bus.close(torque_off=False)
    return problems
