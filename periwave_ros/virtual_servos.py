"""
virtual_servos: serve a virtual Dynamixel bus on a pseudo-terminal until Ctrl-C.

Prints the device path alone on the first line of stdout (details go to stderr). With
``--link /tmp/u2d2`` the path is stable across runs: point the bridge's ``port`` at it.
No ROS needed. With ``--parent-pid`` (what ``bringup`` passes) the bus also stops when that
process ends, even by SIGKILL: a bus left behind holds its pseudo-terminal for nobody.

``--factory --units 4`` serves four 2XL430 units as they come from the box (IDs 1 and 2 each,
57 600 bit/s), so ``servo_setup`` can be rehearsed. ``--control FILE`` names a file that says
which units are plugged in: unit numbers (``2``, ``1 3``), ``all`` or ``none``; it is read
twice a second, so ``echo 2 > FILE`` plugs in unit 2 alone.
"""

import argparse
import ctypes
import ctypes.util
import os
import select
import signal
import sys
from typing import List, Optional

from periwave_ros.core import control_table as ct
from periwave_ros.core import realtime
from periwave_ros.core import virtual_bus as vb
from periwave_ros.core.virtual_bus import VirtualBus


def parse_ids(text: str) -> List[int]:
    """Parse '1-8', '1,2,5' or '1-4,7' into a list of IDs."""
    ids: List[int] = []
    for part in text.split(','):
        part = part.strip()
        if not part:
            continue
        if '-' in part:
            first, last = (int(value) for value in part.split('-', 1))
            ids.extend(range(first, last + 1))
        else:
            ids.append(int(part))
    return ids


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='virtual_servos',
        description='Serve virtual 2XL430-W250 axes (Dynamixel Protocol 2.0) on a '
                    'pseudo-terminal that dynamixel_sdk opens like a U2D2.')
    parser.add_argument('--ids', default='1-8',
                        help="axis IDs, two per 2XL430 unit (default: '1-8', four units)")
    parser.add_argument('--baud', type=int, default=1_000_000,
                        help=f'baud rate the axes are set to, one of {sorted(ct.BAUD_CODES)} '
                             '(default: 1000000)')
    parser.add_argument('--pace', action='store_true',
                        help='pace every byte at the baud rate and add the return delay')
    parser.add_argument('--return-delay-us', type=float, default=None,
                        help='set RETURN_DELAY_TIME of every axis [us, 2 us steps] '
                             '(default: the factory 500 us)')
    parser.add_argument('--link', metavar='PATH', default=None,
                        help='also make PATH a symlink to the device')
    parser.add_argument('--model', type=int, default=ct.MODEL_2XL430_W250,
                        help='model number the axes report (default: 1090, 2XL430-W250)')
    parser.add_argument('--firmware', type=int, default=vb.FIRMWARE_VERSION,
                        help='firmware version the axes report (default: '
                             f'{vb.FIRMWARE_VERSION}; below {ct.FAST_READ_MIN_FIRMWARE} no Fast '
                             'Sync/Bulk Read)')
    parser.add_argument('--factory', action='store_true',
                        help='units as delivered: IDs 1 and 2 each, 57600 bit/s (ignores '
                             '--ids and --baud)')
    parser.add_argument('--units', type=int, default=4,
                        help='number of 2XL430 units with --factory (default: 4)')
    parser.add_argument('--connected', default='all',
                        help="units plugged in at start: numbers ('1', '1,3'), 'all' or "
                             "'none' (default: all)")
    parser.add_argument('--control', metavar='FILE', default=None,
                        help='file naming the units plugged in (see above); created with the '
                             'start state if missing')
    parser.add_argument('--parent-pid', type=int, default=None, metavar='PID',
                        help='stop when process PID ends (bringup passes its own PID)')
    parser.add_argument('--priority', type=int, default=0, metavar='N',
                        help='serve under SCHED_FIFO at priority N (1-99), as servos with '
                             'processors of their own answer whatever else this machine runs; '
                             '0 (default): normal scheduling')
    return parser


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def exit_with_parent(parent_pid: int) -> bool:
    """
    Ask the kernel to send SIGTERM when the parent dies; True while ``parent_pid`` is alive.

    PR_SET_PDEATHSIG (Linux) covers a SIGKILLed parent at once; where prctl is missing the
    caller's poll of :func:`parent_alive` still ends the bus within its poll period. The
    check after prctl closes the race of a parent that died before prctl was called.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6', use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    return parent_alive(parent_pid)


class SignalStop:
    """
    A stop flag that SIGINT and SIGTERM raise; ``wait`` and ``is_set`` as on an Event.

    Not a ``threading.Event``: Python runs a handler in the main thread between two bytecodes,
    and ``Event.set`` takes the lock that ``Event.wait`` holds around its check, so a signal
    handled there deadlocks the process (a bus orphaned by a SIGKILLed bringup once slept
    on it for good). The handler here only stores a flag and writes a byte to a pipe, which
    also is the signal wake-up fd: a signal that lands on another thread wakes ``wait`` too.
    """

    def __init__(self):
        self._read_fd, self._write_fd = os.pipe()
        for fd in (self._read_fd, self._write_fd):
            os.set_blocking(fd, False)
        self._raised = False

    def install(self) -> 'SignalStop':
        """Handle SIGINT and SIGTERM from now on (main thread only); return self."""
        signal.signal(signal.SIGINT, self.raise_stop)
        signal.signal(signal.SIGTERM, self.raise_stop)
        signal.set_wakeup_fd(self._write_fd, warn_on_full_buffer=False)
        return self

    def raise_stop(self, signum=None, frame=None) -> None:
        """Raise the flag (safe in a signal handler: no lock)."""
        self._raised = True
        try:
            os.write(self._write_fd, b'\0')
        except OSError:  # the pipe is full: a wake-up is pending already
            pass

    def is_set(self) -> bool:
        """Tell whether a stop was raised."""
        return self._raised

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a stop; return :meth:`is_set`."""
        if not self._raised:
            select.select([self._read_fd], [], [], timeout_s)
            try:
                os.read(self._read_fd, 64)
            except OSError:  # nothing there: the timeout passed
                pass
        return self._raised


def stop_on_signals(prog: str, parent_pid: Optional[int]) -> Optional[SignalStop]:
    """
    Return a stop flag that SIGINT and SIGTERM raise (the bus then closes cleanly).

    With ``parent_pid``, the process also gets SIGTERM when that parent dies; None (said on
    stderr) if it is gone already.
    """
    stop = SignalStop().install()
    if parent_pid is not None and not exit_with_parent(parent_pid):
        print(f'{prog}: parent {parent_pid} is gone', file=sys.stderr)
        return None
    return stop


def parent_alive(parent_pid: int) -> bool:
    """Tell whether this process is still the child of ``parent_pid``."""
    return os.getppid() == parent_pid


def parse_units(text: str, count: int) -> List[int]:
    """Parse '2', '1 3', '1,3', 'all' or 'none' into unit numbers within 1..count."""
    text = text.strip().lower()
    if text == 'all':
        return list(range(1, count + 1))
    if text in ('none', ''):
        return []
    units = sorted({int(part) for part in text.replace(',', ' ').split()})
    for unit in units:
        if not 1 <= unit <= count:
            raise ValueError(f'unit {unit} is not within 1..{count}')
    return units


def _read_control(path: str, count: int, said: List[str]) -> Optional[List[int]]:
    """Return the units the control file names (None if unreadable: said once, not each poll)."""
    try:
        with open(path, encoding='utf-8') as handle:
            units = parse_units(handle.read(), count)
        said.clear()
        return units
    except (OSError, ValueError) as error:
        text = f'virtual_servos: {path}: {error}'
        if said != [text]:
            print(text, file=sys.stderr, flush=True)
            said[:] = [text]
        return None


def main(argv: Optional[List[str]] = None) -> int:
    """Run the virtual bus until SIGINT or SIGTERM; return the exit status."""
    args = build_parser().parse_args(argv)
    try:
        if args.factory:
            bus = VirtualBus.factory(args.units, model_number=args.model, pace=args.pace,
                                     link_path=args.link, firmware=args.firmware)
            ids, baud = bus.ids, ct.FACTORY_BAUD
        else:
            ids, baud = parse_ids(args.ids), args.baud
            bus = VirtualBus(ids, model_number=args.model, baud=baud, pace=args.pace,
                             link_path=args.link, firmware=args.firmware)
        bus.connect_units(parse_units(args.connected, bus.unit_count))
    except (ValueError, KeyError) as error:
        print(f'virtual_servos: {error}', file=sys.stderr)
        return 2
    if not 0 <= args.priority <= realtime.MAX_PRIORITY:
        print(f'virtual_servos: --priority = {args.priority}: must be within '
              f'[0, {realtime.MAX_PRIORITY}]', file=sys.stderr)
        return 2
    scheduling = realtime.apply_thread_priority(args.priority)  # the bus's threads inherit it
    if scheduling.problem:
        print(f'virtual_servos: --priority {args.priority}: {scheduling.problem}; serving '
              f'under {scheduling.text}', file=sys.stderr, flush=True)
    stop = stop_on_signals('virtual_servos', args.parent_pid)
    if stop is None:
        return 1
    try:
        bus.start()
    except OSError as error:
        print(f'virtual_servos: cannot create the device: {error}', file=sys.stderr)
        return 1
    try:
        if args.return_delay_us is not None:
            for unit in range(1, bus.unit_count + 1):
                for axis in bus.unit_axes(unit):
                    axis.set_register(ct.RETURN_DELAY_TIME, int(round(args.return_delay_us / 2)))
        if args.control and not os.path.exists(args.control):
            with open(args.control, 'w', encoding='utf-8') as handle:
                handle.write(' '.join(str(u) for u in bus.connected_units) + '\n')
        print(bus.device_path, flush=True)
        print(f'virtual_servos: {len(ids)} axes {ids} (2XL430 units {bus.units}) at '
              f'{baud} bit/s on {bus.pty_path}'
              + (f' (linked at {args.link})' if args.link else '')
              + (', paced' if args.pace else '')
              + (f', {scheduling.text}' if args.priority and not scheduling.problem else '')
              + f'; units plugged in: {bus.connected_units or "none"}; Ctrl-C to stop',
              file=sys.stderr, flush=True)
        said: List[str] = []
        while not stop.wait(0.2 if args.control else 0.5):
            if args.parent_pid is not None and not parent_alive(args.parent_pid):
                print(f'virtual_servos: parent {args.parent_pid} is gone: stopping',
                      file=sys.stderr, flush=True)
                break
            if args.control:
                wanted = _read_control(args.control, bus.unit_count, said)
                if wanted is not None and wanted != bus.connected_units:
                    bus.connect_units(wanted)
                    print(f'virtual_servos: units plugged in: {wanted or "none"}',
                          file=sys.stderr, flush=True)
    finally:
        bus.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
