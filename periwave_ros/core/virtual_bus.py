"""
A virtual Dynamixel Protocol 2.0 bus on a pseudo-terminal.

An unmodified ``dynamixel_sdk.PortHandler(bus.device_path)`` talks to it as to a U2D2 with
2XL430-W250 axes behind it: Protocol 2.0 framing, CRC-16, byte stuffing, the instructions Ping,
Read, Write, Reg Write/Action, Factory Reset, Reboot, Clear, Sync Read/Write, Bulk Read/Write
and Fast Sync/Bulk Read, status packets with the error field, the 2XL430 control table with
EEPROM/RAM semantics, the bus watchdog, reboot semantics, a motion model, optional wire pacing
at the baud rate, and fault injection for tests. The instructions are served by a table of
handlers (``_HANDLERS``), one method per instruction.

Usage::

    with VirtualBus(ids=range(1, 9)) as bus:
        port = dynamixel_sdk.PortHandler(bus.device_path)
        ...
        assert bus.axis(3).register('TORQUE_ENABLE') == 0

The bus is served by one background thread. Everything the thread touches is guarded by one
lock, so the test-side accessors (:meth:`VirtualAxis.register`, the injection methods) are
safe to call at any time.

What it models of a 2XL430-W250T, from its e-Manual (emanual.robotis.com/docs/en/dxl/x/
2xl430-w250/, "the e-Manual" below) and the Protocol 2.0 page (.../dxl/protocol2/):

* the 2XL430's own defaults (VELOCITY_LIMIT 250, VELOCITY_I_GAIN 1800, POSITION_D_GAIN 2000),
  STARTUP_CONFIGURATION (60, EEPROM) and BACKUP_READY (147, reads 0);
* units of two axes (IDs in bus order, in pairs): BAUD_RATE and PROTOCOL_TYPE are the unit's
  ("synced all the time as there is only one communication module"); EEPROM is writable only
  while TORQUE_ENABLE is 0 on both axes; an ID equal to the other axis's ID is refused with a
  Data Limit Error (the e-Manual's ID caution);
* an address no item occupies gives an Access Error; SECONDARY_ID 0..252 groups axes as the
  e-Manual's Secondary ID section says (executed by all, answered only by the axis whose own
  ID matches, EEPROM not writable through it);
* Indirect Address 1..56 / Indirect Data 1..56 (168/224 and 578/634): a data byte reads and
  writes the byte its address names, with that item's size, range and access;
* Factory Reset 0xFF / 0x01 / 0x02 (a broadcast 0xFF is not carried out, as the Protocol 2.0
  page says for firmware 42+);
* drive mode bit 2 (time-based profile: PROFILE_VELOCITY is the move time [ms], the
  acceleration time PROFILE_ACCELERATION at most half of it) and bit 3 (torque on by goal
  update); bit 1 and bits 4..7 are unused and refused (Data Range Error);
* Fast Sync Read (0x8A) and Fast Bulk Read (0x9A): one status packet with ID 0xFE, one block
  per device (error, ID, data, CRC of the packet so far), no byte stuffing, as the SDK's
  ``fastSyncRead``/``fastBulkRead`` read it;
* the factory preset (:meth:`VirtualBus.factory`): units at IDs 1 and 2, 57 600 bit/s, and
  :meth:`VirtualBus.connect_units` to plug in one unit at a time;
* duplicate IDs: every axis with the ID executes the instruction, and the status packets sent
  at the same instant garble each other as on a half-duplex line (the client sees a CRC error,
  ``COMM_RX_CORRUPT``).

Choices where the e-Manual is silent (or where we keep it simple):

* After an ID change the status packet of that write still carries the old ID (the one the
  instruction was addressed to); the axis answers to the new ID from the next instruction on.
  ``write1ByteTxRx`` of the SDK waits for a status of the addressed ID, and changing the ID
  with it is how ROBOTIS's own examples and tools do it.
* DRIVE_MODE accepts bits 0, 2 and 3 (0..13): the 2XL430 table still gives the range 0~5,
  which predates firmware V45's bit 3; its Drive Mode section lists bit 3 for the XL430
  family. SECONDARY_ID accepts 0..255 (253..255 switch it off, as its section says; the table
  gives 0~252).
* An ID already used by *another* unit is accepted: a unit cannot see the others, and then
  two servos answer as one ID (``servo_setup assign`` checks the bus before it writes).
* A read of a range that contains at least one item returns the bytes of the gaps as 0 (the
  Wizard reads the whole table in blocks); only a read of undefined addresses alone is an
  Access Error. A write must name items only.
* Factory Reset: the status comes first (from the old ID), then the axis reboots with the
  factory values; it is refused with an Access Error while torque is on in the unit (it
  rewrites the EEPROM); an unknown option is a Data Range Error. Option 0xFF gives each axis
  its factory ID (1 for the unit's first axis, 2 for the second) and resets the unit's baud
  rate for both axes.
* Fast Sync/Bulk Read: the e-Manual's 2XL430 page does not list them; ROBOTIS's own
  ``fast_sync_read.py`` example (DynamixelSDK 3.8.1+) names "X330, X430, X540, 2X430" for its
  X-series settings, its C example "X series (except XL-320)", and users report them on the
  XL430-W250 at current firmware. The virtual axes answer them from FIRMWARE_VERSION
  ``control_table.FAST_READ_MIN_FIRMWARE`` (45, the firmware that brought Startup
  Configuration and Backup Ready) on; the default firmware is 46. The bridge keeps plain Sync
  Read.
* Startup Configuration bit 1 (RAM restore) finds no backup: the Control Table Backup
  instruction (0x20) is not modelled (instruction error), BACKUP_READY stays 0.
* Indirect Address items are RAM, as the 2XL430 table lists them: writable with torque on and
  back to their defaults after a reboot. (ROBOTIS's indirect_address example turns torque off
  first; its comment about EEPROM is written for the PRO series.)
* A unit switched to PROTOCOL_TYPE 1 stops hearing Protocol 2.0 packets (Protocol 1.0 is not
  modelled).
* A tripped bus watchdog stops the axis where it is (goal := present position) and makes goal
  writes fail with a data-range error until 0 is written to BUS_WATCHDOG; torque stays as it
  was, as the e-Manual describes for the X series.
* A hardware error whose bit is in SHUTDOWN turns torque off; torque cannot be turned on again
  (the write is accepted, TORQUE_ENABLE stays 0, the status carries the alert bit) until a
  reboot clears HARDWARE_ERROR_STATUS.
* Torque-on keeps the old goal, so an axis that was turned by hand jumps back to it. A client
  must align GOAL_POSITION with PRESENT_POSITION before enabling torque.
* In a Sync/Bulk Read every listed axis that hears the packet answers in list order, even if
  an earlier one stays silent.
* Velocity and PWM modes are accepted but the axis only holds its position in them.
* The client's baud rate is read from the pseudo-terminal settings: an axis whose BAUD_RATE
  code does not match it does not hear anything (as on a real bus).
"""

from collections import Counter
import os
import select
import termios
import threading
import time
import tty
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Tuple, Union

from periwave_ros.core import control_table as ct
# Re-exported: the framing and the axis are part of this module's public API.
from periwave_ros.core.vbus_axis import FIRMWARE_VERSION, VirtualAxis  # noqa: F401
from periwave_ros.core.vbus_framing import (  # noqa: F401
    ACTION, BROADCAST_ID, build_packet, BULK_READ, BULK_WRITE, CLEAR, crc16, FACTORY_RESET,
    FAST_BULK_READ, FAST_SYNC_READ, HEADER, INSTRUCTION_NAMES, MAX_ID, MAX_PACKET_LENGTH,
    Packet, PacketParser, parse_status, PING, READ, REBOOT, REG_WRITE, STATUS, stuff,
    SYNC_READ, SYNC_WRITE, unstuff, WRITE)

_CLEAR_MULTI_TURN = bytes((0x01, 0x44, 0x58, 0x4C, 0x22))  # option 1 + 'DXL"'
_TICK_S = 0.005  # background update period (watchdog, motion) without traffic
_PACE_SLACK_S = 0.002  # a paced reply this far behind its wire time starts from now


# --- The bus -------------------------------------------------------------------------------
def _speed_constants() -> Dict[int, int]:
    speeds = {}
    for name in dir(termios):
        if name.startswith('B') and name[1:].isdigit():
            speeds[getattr(termios, name)] = int(name[1:])
    return speeds


_SPEEDS = _speed_constants()

WriteListener = Callable[[float, int, int, bytes], None]


class VirtualBus:
    """
    N virtual 2XL430-W250 axes behind one virtual U2D2 on a pseudo-terminal.

    ``ids`` are the axis IDs (two per 2XL430 unit, in order); ``model_number`` is one number
    for all or a mapping ID -> number; ``baud`` is the rate the axes are configured for;
    ``pace`` paces every byte at that rate and adds each axis's return delay; ``link_path``
    makes a symlink to the device (kept up to date across :meth:`restore_port`);
    ``positions`` gives start angles in ticks (default: a spread within one turn).

    ``axis_class`` is the class the axes are made of: a subclass of :class:`VirtualAxis` can
    replace the motion model (e.g. drive it from a simulation) and keep everything else.
    """

    axis_class = VirtualAxis

    def __init__(self, ids: Iterable[int] = range(1, 9), *,
                 model_number: Union[int, Mapping[int, int]] = ct.MODEL_2XL430_W250,
                 baud: int = 1_000_000, pace: bool = False, link_path: Optional[str] = None,
                 positions: Optional[Mapping[int, float]] = None, reboot_time: float = 0.15,
                 firmware: int = FIRMWARE_VERSION):
        ids = list(ids)
        if len(set(ids)) != len(ids) or any(not 0 <= i <= MAX_ID for i in ids):
            raise ValueError(f'axis IDs must be unique and within 0..{MAX_ID}: {ids}')
        ct.baud_code(baud)
        self.baud = baud
        self.pace = pace
        self.link_path = link_path
        self._lock = threading.RLock()
        now = time.monotonic()
        positions = dict(positions or {})
        self._axes: List[VirtualAxis] = []
        for index, dxl_id in enumerate(ids):
            model = (model_number.get(dxl_id, ct.MODEL_2XL430_W250)
                     if isinstance(model_number, Mapping) else model_number)
            start = positions.get(dxl_id, (dxl_id * 613) % ct.TICKS_PER_REV)
            self._axes.append(self.axis_class(
                dxl_id, model, baud, self._lock, position_ticks=start, reboot_time=reboot_time,
                now=now, firmware=firmware, factory_id=ct.FACTORY_IDS[index % 2]))
        self._pair_units()
        self._master_fd: Optional[int] = None
        self._slave_fd: Optional[int] = None
        self._device_path: Optional[str] = None
        self._pts_path: Optional[str] = None
        self._parser = PacketParser()
        self._line_free_at = 0.0
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = -1, -1
        self._listeners: List[WriteListener] = []
        self._tick_listeners: List[Callable[[float], None]] = []
        self.bus_latency_s = 0.0
        self.instruction_counts: Counter = Counter()
        self.crc_errors_seen = 0
        self.bytes_dropped = 0

    @classmethod
    def factory(cls, units: int = 4, **kwargs) -> 'VirtualBus':
        """
        Return a bus of ``units`` 2XL430 units straight from the box.

        Every unit answers as
        IDs 1 and 2 at 57 600 bit/s, so the units collide until they are commissioned one at a
        time (:meth:`connect_units`). ``kwargs`` as for the constructor (not ``ids``/``baud``).
        """
        if units < 1:
            raise ValueError(f'units must be at least 1: {units}')
        bus = cls((), baud=ct.FACTORY_BAUD, **kwargs)
        now = time.monotonic()
        for unit in range(units):
            for axis_index, dxl_id in enumerate(ct.FACTORY_IDS):
                start = (unit * 2 + axis_index + 1) * 613 % ct.TICKS_PER_REV
                bus._axes.append(bus.axis_class(
                    dxl_id, ct.MODEL_2XL430_W250, ct.FACTORY_BAUD, bus._lock,
                    position_ticks=start, reboot_time=kwargs.get('reboot_time', 0.15),
                    now=now, firmware=kwargs.get('firmware', FIRMWARE_VERSION)))
        bus._pair_units()
        return bus

    def _pair_units(self) -> None:
        for start in range(0, len(self._axes), 2):
            unit = self._axes[start:start + 2]
            for axis in unit:
                axis.unit = unit

    @property
    def unit_count(self) -> int:
        """Return the number of 2XL430 units (two axes each)."""
        return (len(self._axes) + 1) // 2

    def unit_axes(self, unit: int) -> Tuple[VirtualAxis, ...]:
        """Return the axes of unit ``unit`` (1-based, in bus order)."""
        if not 1 <= unit <= self.unit_count:
            raise KeyError(f'no unit {unit}: the bus has units 1..{self.unit_count}')
        return tuple(self._axes[2 * (unit - 1):2 * unit])

    def connect_units(self, units: Optional[Iterable[int]]) -> None:
        """Plug in exactly ``units`` (1-based numbers; None: all); unplug the others."""
        with self._lock:
            wanted = set(range(1, self.unit_count + 1)) if units is None else set(units)
            for number in wanted:
                self.unit_axes(number)  # KeyError for a unit that does not exist
            for index, axis in enumerate(self._axes):
                axis.connected = index // 2 + 1 in wanted

    @property
    def connected_units(self) -> List[int]:
        """Return the numbers of the units plugged in."""
        with self._lock:
            return sorted({index // 2 + 1 for index, axis in enumerate(self._axes)
                           if axis.connected})

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> 'VirtualBus':
        """Create the pseudo-terminal and start serving it; return self."""
        if self._thread is not None:
            return self
        self._open_pty()
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name='virtual_dxl_bus', daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and remove the device (and its link)."""
        self._stop.set()
        if self._wake_w >= 0:
            os.write(self._wake_w, b'x')
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r, self._wake_w = -1, -1

    def __enter__(self) -> 'VirtualBus':
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.close()

    @property
    def device_path(self) -> str:
        """Return the pseudo-terminal path a PortHandler opens (the link, if one was given)."""
        if self._device_path is None:
            raise RuntimeError('the virtual bus is not started (or its port has vanished)')
        return self._device_path

    @property
    def pty_path(self) -> Optional[str]:
        """Return the /dev/pts/N path itself (None while the port has vanished)."""
        return self._pts_path

    @property
    def ids(self) -> List[int]:
        """Return the axis IDs in bus order."""
        with self._lock:
            return [axis.dxl_id for axis in self._axes]

    @property
    def units(self) -> List[Tuple[int, ...]]:
        """Return the axis IDs grouped by 2XL430 unit, two axes each."""
        ids = self.ids
        return [tuple(ids[i:i + 2]) for i in range(0, len(ids), 2)]

    def axis(self, dxl_id: int) -> VirtualAxis:
        """Return the axis answering ``dxl_id`` (KeyError if none)."""
        with self._lock:
            for axis in self._axes:
                if axis.dxl_id == dxl_id:
                    return axis
        raise KeyError(f'no virtual axis with ID {dxl_id}')

    def add_tick_listener(self, listener: Callable[[float], None]) -> None:
        """Call ``listener(now)`` every background tick (5 ms), in the bus thread, locked."""
        self._tick_listeners.append(listener)

    def add_write_listener(self, listener: WriteListener) -> None:
        """Call ``listener(wall_time, dxl_id, address, data)`` after every applied write."""
        self._listeners.append(listener)

    # -- fault injection --------------------------------------------------------------------
    def set_silent(self, dxl_id: int, silent: bool = True) -> None:
        """Make an axis stop (or resume) hearing and answering anything, as if unplugged."""
        with self._lock:
            self.axis(dxl_id).silent = silent

    def corrupt_crc(self, dxl_id: Optional[int] = None, count: int = 1) -> None:
        """Corrupt the CRC of the next ``count`` status packets (-1: all; None ID: all axes)."""
        with self._lock:
            for axis in self._targets(dxl_id):
                axis.crc_corruptions = count

    def set_hardware_error(self, dxl_id: int, bit: Union[int, str]) -> None:
        """Latch a hardware error bit (number or name, e.g. 'overload') on one axis."""
        if isinstance(bit, str):
            names = {name: number for number, name in ct.HARDWARE_ERROR_BITS.items()}
            bit = names[bit]
        with self._lock:
            self.axis(dxl_id).set_hardware_error(int(bit))

    def set_latency(self, seconds: float, dxl_id: Optional[int] = None) -> None:
        """Delay every status packet of one axis (None: of the whole bus) by ``seconds``."""
        with self._lock:
            if dxl_id is None:
                self.bus_latency_s = seconds
            else:
                self.axis(dxl_id).latency_s = seconds

    def set_supply_voltage(self, volts: float, dxl_id: Optional[int] = None) -> None:
        """Set the supply voltage of one axis or of all."""
        with self._lock:
            for axis in self._targets(dxl_id):
                axis.supply_voltage = volts

    def set_external_load(self, dxl_id: int, percent: float) -> None:
        """Add an external load (e.g. cord tension) in percent of the maximum torque."""
        with self._lock:
            self.axis(dxl_id).external_load_percent = percent

    def move_shaft(self, dxl_id: int, delta_ticks: float) -> None:
        """Turn an axis by hand by ``delta_ticks``."""
        with self._lock:
            axis = self.axis(dxl_id)
            axis.touch(time.monotonic())
            axis.position += delta_ticks

    def clear_faults(self) -> None:
        """Undo silence, CRC corruption and latency (latched hardware errors need a reboot)."""
        with self._lock:
            self.bus_latency_s = 0.0
            for axis in self._axes:
                axis.silent = False
                axis.crc_corruptions = 0
                axis.latency_s = 0.0

    def vanish_port(self) -> None:
        """Make the device disappear, as an unplugged U2D2 (the axes keep running)."""
        with self._lock:
            self._close_pty()

    def restore_port(self) -> str:
        """Bring the device back (a new /dev/pts path, the link re-pointed); return the path."""
        with self._lock:
            if self._master_fd is None:
                self._open_pty()
                self._parser = PacketParser()
        if self._wake_w >= 0:
            os.write(self._wake_w, b'x')
        return self.device_path

    # -- pseudo-terminal --------------------------------------------------------------------
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master_fd, self._slave_fd = master, slave
        path = self._pts_path = os.ttyname(slave)
        if self.link_path:
            if os.path.lexists(self.link_path) and not os.path.islink(self.link_path):
                os.close(master)
                os.close(slave)
                self._master_fd = self._slave_fd = None
                raise FileExistsError(f'{self.link_path} exists and is not a symlink')
            temporary = f'{self.link_path}.{os.getpid()}.tmp'
            if os.path.lexists(temporary):
                os.unlink(temporary)
            os.symlink(path, temporary)
            os.replace(temporary, self.link_path)
            path = self.link_path
        self._device_path = path

    def _close_pty(self) -> None:
        for fd in (self._master_fd, self._slave_fd):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master_fd = self._slave_fd = None
        self._device_path = self._pts_path = None
        if self.link_path and os.path.islink(self.link_path):
            os.unlink(self.link_path)

    def _client_baud(self) -> Optional[int]:
        if self._slave_fd is None:
            return None
        try:
            return _SPEEDS.get(termios.tcgetattr(self._slave_fd)[5])
        except termios.error:
            return None

    # -- serving ----------------------------------------------------------------------------
    def _targets(self, dxl_id: Optional[int]) -> List[VirtualAxis]:
        return list(self._axes) if dxl_id is None else [self.axis(dxl_id)]

    def _serve(self) -> None:
        last_tick = 0.0
        while not self._stop.is_set():
            master = self._master_fd
            watch = [self._wake_r] + ([master] if master is not None else [])
            try:
                ready, _, _ = select.select(watch, [], [], _TICK_S)
            except (OSError, ValueError):  # the fd was closed under us (vanish_port)
                ready = []
            if self._wake_r in ready:
                os.read(self._wake_r, 64)
            now = time.monotonic()
            if master is not None and master in ready:
                try:
                    chunk = os.read(master, 4096)
                except OSError:  # closed by vanish_port, or no data after all
                    chunk = b''
                if chunk:
                    self._receive(chunk, now)
            now = time.monotonic()
            if now - last_tick >= _TICK_S:
                last_tick = now
                with self._lock:
                    for axis in self._axes:
                        axis._advance(now)
                    for listener in self._tick_listeners:  # e.g. the twin's plant
                        listener(now)

    def _byte_time(self, baud: Optional[int]) -> float:
        return 10.0 / (baud or self.baud)

    def _receive(self, chunk: bytes, now: float) -> None:
        client_baud = self._client_baud()
        byte_time = self._byte_time(client_baud)
        start = max(now, self._line_free_at) if self.pace else now
        for packet, end in self._parser.feed(chunk, now):
            if self.pace:
                self._sleep_until(start + end * byte_time)
            replies = self._handle(packet, time.monotonic(), client_baud)
            line = None  # paced: where the last status packet ends on the wire's timeline
            for delay, data in replies:  # delay: return delay (if paced) + injected latency
                if self.pace:
                    line = self._send(data, byte_time, delay, line)
                    continue
                if delay > 0.0:
                    time.sleep(delay)
                self._write(data)
        if self.pace:
            self._line_free_at = max(self._line_free_at, start + len(chunk) * byte_time)

    @staticmethod
    def _sleep_until(deadline: float) -> None:
        remaining = deadline - time.monotonic()
        if remaining > 0.0:
            time.sleep(remaining)

    def _send(self, data: bytes, byte_time: float, delay: float,
              line: Optional[float]) -> float:
        """
        Write a status packet paced at ``byte_time``; return where it ends on the wire.

        It starts ``delay`` after the packet before it ends (``line``), or after now for the
        first: the packets of one instruction follow each other on the wire's own timeline,
        so the overshoot of a sleep delays a byte but is not added to every packet (8 replies
        of a Sync Read took their wire time plus 8 overshoots). No byte is written before the
        wire could have carried it. More than ``_PACE_SLACK_S`` behind (a stalled process),
        the packet starts from now instead of in a burst.
        """
        now = time.monotonic()
        begin = now + delay if line is None else line + delay
        if begin < now - _PACE_SLACK_S:
            begin = now
        sent = 0
        while sent < len(data):
            elapsed = time.monotonic() - begin
            due = min(len(data), int(elapsed / byte_time))  # bytes wholly on the wire by now
            if due > sent:
                self._write(data[sent:due])
                sent = due
            if sent < len(data):
                time.sleep(max(0.0, (sent + 1) * byte_time - elapsed))
        end = begin + len(data) * byte_time
        self._line_free_at = max(self._line_free_at, end)
        return end

    def _write(self, data: bytes) -> None:
        master = self._master_fd
        if master is None:
            self.bytes_dropped += len(data)
            return
        view = memoryview(data)
        while view:
            try:
                written = os.write(master, view)
            except BlockingIOError:  # nobody reads the other end: the bytes are lost
                self.bytes_dropped += len(view)
                return
            except OSError:
                self.bytes_dropped += len(view)
                return
            view = view[written:]

    def _notify(self, dxl_id: int, address: int, data: bytes) -> None:
        wall = time.time()
        for listener in self._listeners:
            listener(wall, dxl_id, address, data)

    def _handle(self, packet: Packet, now: float,
                client_baud: Optional[int]) -> List[Tuple[float, bytes]]:
        """Execute one instruction; return ``(delay, status packet)`` pairs to send in order."""
        with self._lock:
            exchange = _Exchange(self, packet, now, client_baud)
            if not packet.crc_ok:
                self.crc_errors_seen += 1
                for axis in exchange.by_id.get(packet.dxl_id, ()):
                    if axis.replies_to(packet.instruction):
                        exchange.reply(axis, ct.StatusError.CRC)
                return exchange.collided()
            name = INSTRUCTION_NAMES.get(packet.instruction, hex(packet.instruction))
            self.instruction_counts[name] += 1
            if not exchange.broadcast and not exchange.targets and not exchange.secondary:
                return []
            if packet.instruction not in _GROUP_INSTRUCTIONS:
                for axis in exchange.targets + exchange.secondary:
                    axis.touch(now)
            handler = _HANDLERS.get(packet.instruction)
            if handler is not None:
                handler(self, exchange)
            elif not exchange.broadcast:
                for axis in exchange.targets:  # an instruction the 2XL430 does not know
                    exchange.reply(axis, ct.StatusError.INSTRUCTION)
            return exchange.collided()

    # -- one handler per instruction ----------------------------------------------------------
    def _on_ping(self, ex: '_Exchange') -> None:
        for axis in ex.targets:
            ex.reply(axis, 0, axis.ping_params())

    def _on_read(self, ex: '_Exchange') -> None:
        if ex.broadcast:
            return
        params = ex.packet.params
        for axis in ex.targets:
            if len(params) != 4:
                ex.reply(axis, ct.StatusError.DATA_LENGTH)
                continue
            error, data = axis.read_block(_word(params, 0), _word(params, 2), ex.now)
            if axis.replies_to(READ):
                ex.reply(axis, error, data)

    def _on_write(self, ex: '_Exchange') -> None:
        params = ex.packet.params
        registered = ex.packet.instruction == REG_WRITE
        for axis, answers in ex.members():
            if len(params) < 3:
                error = ct.StatusError.DATA_LENGTH
            elif registered:
                error = axis.register_write(_word(params, 0), params[2:])
            else:
                error = self._apply(axis, _word(params, 0), params[2:], ex.now,
                                    via_secondary=not answers)
            if answers and not ex.broadcast and axis.replies_to(ex.packet.instruction):
                ex.reply(axis, error)

    def _on_action(self, ex: '_Exchange') -> None:
        for axis, answers in ex.members():
            registered = axis._registered
            error = axis.action(ex.now)
            if not error and registered is not None:
                self._notify(axis.dxl_id, *registered)
            if answers and not ex.broadcast and axis.replies_to(ACTION):
                ex.reply(axis, error)

    def _on_reboot(self, ex: '_Exchange') -> None:
        for axis, answers in ex.members():
            if answers and not ex.broadcast and axis.replies_to(REBOOT):
                ex.reply(axis, 0)
            axis.reboot(ex.now)

    def _on_clear(self, ex: '_Exchange') -> None:
        if ex.broadcast:
            return
        for axis in ex.targets:
            if ex.packet.params == _CLEAR_MULTI_TURN:
                error = axis.clear_multi_turn(ex.now)
            else:
                error = ct.StatusError.DATA_RANGE
            if axis.replies_to(CLEAR):
                ex.reply(axis, error)

    def _on_factory_reset(self, ex: '_Exchange') -> None:
        params = ex.packet.params
        if len(params) != 1:
            for axis in ex.targets if not ex.broadcast else ():
                ex.reply(axis, ct.StatusError.DATA_LENGTH)
            return
        if ex.broadcast and params[0] == ct.RESET_ALL:
            return  # the e-Manual: a broadcast Reset All is not carried out
        for axis in ex.targets:
            error = axis.factory_reset(params[0], ex.now)
            if not ex.broadcast and axis.replies_to(FACTORY_RESET):
                ex.reply(axis, error)
            if not error:
                axis.reboot(ex.now)

    def _on_sync_read(self, ex: '_Exchange') -> None:
        params = ex.packet.params
        if not ex.broadcast or len(params) < 5:
            return
        address, length = _word(params, 0), _word(params, 2)
        for dxl_id in params[4:]:
            for axis in ex.by_id.get(dxl_id, ()):
                axis.touch(ex.now)
                error, data = axis.read_block(address, length, ex.now)
                if axis.replies_to(SYNC_READ):
                    ex.reply(axis, error, data)

    def _on_bulk_read(self, ex: '_Exchange') -> None:
        params = ex.packet.params
        if not ex.broadcast or len(params) % 5:
            return
        for offset in range(0, len(params), 5):
            for axis in ex.by_id.get(params[offset], ()):
                axis.touch(ex.now)
                error, data = axis.read_block(_word(params, offset + 1),
                                              _word(params, offset + 3), ex.now)
                if axis.replies_to(BULK_READ):
                    ex.reply(axis, error, data)

    def _on_fast_sync_read(self, ex: '_Exchange') -> None:
        params = ex.packet.params
        if not ex.broadcast or len(params) < 5:
            return
        address, length = _word(params, 0), _word(params, 2)
        ex.fast_read([(dxl_id, address, length) for dxl_id in params[4:]])

    def _on_fast_bulk_read(self, ex: '_Exchange') -> None:
        params = ex.packet.params
        if not ex.broadcast or len(params) % 5:
            return
        ex.fast_read([(params[offset], _word(params, offset + 1), _word(params, offset + 3))
                      for offset in range(0, len(params), 5)])

    def _on_sync_write(self, ex: '_Exchange') -> None:
        params = ex.packet.params
        if not ex.broadcast or len(params) < 4:
            return
        address, length = _word(params, 0), _word(params, 2)
        body = params[4:]
        if not length or len(body) % (length + 1):
            return
        for offset in range(0, len(body), length + 1):
            data = body[offset + 1:offset + 1 + length]
            for axis in ex.by_id.get(body[offset], ()):
                axis.touch(ex.now)
                self._apply(axis, address, data, ex.now)

    def _on_bulk_write(self, ex: '_Exchange') -> None:
        params = ex.packet.params
        if not ex.broadcast:
            return
        offset = 0
        while offset + 5 <= len(params):
            dxl_id, address, length = params[offset], _word(params, offset + 1), _word(
                params, offset + 3)
            data = params[offset + 5:offset + 5 + length]
            offset += 5 + length
            if len(data) != length:
                continue
            for axis in ex.by_id.get(dxl_id, ()):
                axis.touch(ex.now)
                self._apply(axis, address, data, ex.now)

    def _apply(self, axis: VirtualAxis, address: int, data: bytes, now: float, *,
               via_secondary: bool = False) -> int:
        dxl_id = axis.dxl_id
        error, changes = axis.check_write(address, data, via_secondary=via_secondary)
        if not error:
            axis.apply_write(changes, now)
            self._notify(dxl_id, address, data)
        return error


def _word(params: bytes, offset: int) -> int:
    return params[offset] | params[offset + 1] << 8


_GROUP_INSTRUCTIONS = (SYNC_READ, SYNC_WRITE, BULK_READ, BULK_WRITE, FAST_SYNC_READ,
                       FAST_BULK_READ)
_HANDLERS: Dict[int, Callable[[VirtualBus, '_Exchange'], None]] = {
    PING: VirtualBus._on_ping,
    READ: VirtualBus._on_read,
    WRITE: VirtualBus._on_write,
    REG_WRITE: VirtualBus._on_write,
    ACTION: VirtualBus._on_action,
    FACTORY_RESET: VirtualBus._on_factory_reset,
    REBOOT: VirtualBus._on_reboot,
    CLEAR: VirtualBus._on_clear,
    SYNC_READ: VirtualBus._on_sync_read,
    SYNC_WRITE: VirtualBus._on_sync_write,
    FAST_SYNC_READ: VirtualBus._on_fast_sync_read,
    BULK_READ: VirtualBus._on_bulk_read,
    BULK_WRITE: VirtualBus._on_bulk_write,
    FAST_BULK_READ: VirtualBus._on_fast_bulk_read,
}


class _Exchange:
    """One instruction on the line: who hears it, and the status packets that go back."""

    def __init__(self, bus: VirtualBus, packet: Packet, now: float,
                 client_baud: Optional[int]):
        self.bus = bus
        self.packet = packet
        self.now = now
        self.broadcast = packet.dxl_id == BROADCAST_ID
        hearing = [axis for axis in bus._axes if axis.hears(now, client_baud)]
        self.by_id: Dict[int, List[VirtualAxis]] = {}
        for axis in hearing:
            self.by_id.setdefault(axis.dxl_id, []).append(axis)
        if self.broadcast:
            self.targets = sorted(hearing, key=lambda axis: axis.dxl_id)
            self.secondary: List[VirtualAxis] = []
        else:
            self.targets = list(self.by_id.get(packet.dxl_id, ()))
            # Secondary ID: executed, never answered, and the primary ID has priority
            self.secondary = [axis for axis in hearing if packet.dxl_id <= MAX_ID
                              and axis.secondary_id == packet.dxl_id
                              and axis.dxl_id != packet.dxl_id]
        self._replies: List[Tuple[float, int, bytes]] = []

    def members(self) -> List[Tuple[VirtualAxis, bool]]:
        """Return ``(axis, answers)`` for the primary targets and the secondary-ID group."""
        return [(axis, True) for axis in self.targets] + [(axis, False)
                                                          for axis in self.secondary]

    def _delay(self, axis: VirtualAxis) -> float:
        delay = axis.latency_s + self.bus.bus_latency_s
        if self.bus.pace:
            delay += axis.return_delay_s()
        return delay

    def reply(self, axis: VirtualAxis, error: int, params: bytes = b'') -> None:
        """Queue a status packet; it carries the ID the instruction was addressed to."""
        dxl_id = self.packet.dxl_id if not self.broadcast else axis.dxl_id
        self._replies.append((self._delay(axis), dxl_id, axis.status_packet(
            error, params, dxl_id)))

    def fast_read(self, requests: List[Tuple[int, int, int]]) -> None:
        """
        Answer a Fast Sync/Bulk Read.

        One packet (ID 0xFE), one block per device, no stuffing, each block ending with the
        CRC of the packet up to it.
        """
        blocks, delay, colliding = [], 0.0, False
        for dxl_id, address, length in requests:
            answering = [axis for axis in self.by_id.get(dxl_id, ())
                         if axis.firmware >= ct.FAST_READ_MIN_FIRMWARE]
            colliding = colliding or len(answering) > 1
            for axis in answering:
                axis.touch(self.now)
                error, data = axis.read_block(address, length, self.now)
                if not axis.replies_to(FAST_SYNC_READ):
                    continue
                if error:
                    data = bytes(length)
                blocks.append((axis.status_error(error), dxl_id, data))
                delay = max(delay, self._delay(axis))
        if not blocks:
            return
        total = 1 + sum(len(data) + 4 for _, _, data in blocks)
        packet = bytearray(HEADER + bytes((0x00, BROADCAST_ID, total & 0xFF, total >> 8,
                                           STATUS)))
        for error, dxl_id, data in blocks:
            packet += bytes((error, dxl_id)) + data
            crc = crc16(packet)
            packet += bytes((crc & 0xFF, crc >> 8))
        if colliding:
            packet[-1] ^= 0xFF
        self._replies.append((delay, BROADCAST_ID, bytes(packet)))

    def collided(self) -> List[Tuple[float, bytes]]:
        """
        Return the replies to send, merging those of one ID sent at the same instant.

        Half-duplex TTL: the line is low while any transmitter sends a 0, so overlapping
        packets AND together bit by bit; the transmitters are never bit-aligned, so what the
        client receives fails its CRC even where the packets were equal.
        """
        out: List[Tuple[float, bytes]] = []
        seen: Dict[int, int] = {}
        for delay, dxl_id, data in self._replies:
            if dxl_id in seen and dxl_id != BROADCAST_ID:
                index = seen[dxl_id]
                old_delay, old = out[index]
                merged = bytearray(max(len(old), len(data)))
                for position in range(len(merged)):
                    a = old[position] if position < len(old) else 0xFF
                    b = data[position] if position < len(data) else 0xFF
                    merged[position] = a & b
                merged[-1] ^= 0x5A
                out[index] = (max(old_delay, delay), bytes(merged))
                continue
            seen[dxl_id] = len(out)
            out.append((delay, data))
        return out
