"""
servo_setup: commission new 2XL430-W250 units for the bridge (no ROS needed).

    servo_setup scan   --port /dev/ttyUSB0
    servo_setup assign --port /dev/ttyUSB0 --module 3 --params params/lab_bridge.yaml
    servo_setup check  --params params/lab_bridge.yaml

``scan`` lists what answers at every standard baud rate and names duplicate IDs; ``assign``
commissions the one unit plugged in as module m (IDs 2m-1 and 2m, the bus baud rate, return
delay 0, extended position mode, the lab's limits) and updates the bridge's parameter file;
``check`` compares the whole bus with that file, one line per problem. Every value is checked
before the first write. Exit status: 0 fine, 1 problems found (nothing answered a scan, or
commissioning refused or failed part way: the error says what was written), 2 bad arguments,
a missing parameter file or no port.
"""

import argparse
import os
import sys
from typing import List, Optional

from periwave_ros.core import commissioning as cm
from periwave_ros.core import control_table as ct
from periwave_ros.core.dxl_bus import DxlError


def parse_id_list(text: str) -> List[int]:
    """Parse '1,2', '1-8' or '1-4,7' into IDs; ValueError names a bad part."""
    ids: List[int] = []
    for part in (p.strip() for p in text.split(',')):
        if not part:
            continue
        first, _, last = part.partition('-')
        try:
            low, high = int(first), int(last or first)
        except ValueError:
            raise ValueError(f'not an ID or a range of IDs: {part!r}') from None
        if not 0 <= low <= high <= 252:
            raise ValueError(f'IDs must be within 0..252: {part!r}')
        ids.extend(range(low, high + 1))
    return ids


#: The option that sets each LabSettings field, and how it is shown (value as typed).
_OPTIONS = {'velocity_limit': ('--velocity-limit', lambda a: f'{a.velocity_limit}'),
            'temperature_limit': ('--temperature-limit', lambda a: f'{a.temperature_limit}'),
            'max_voltage_limit': ('--max-voltage', lambda a: f'{a.max_voltage:g} V'),
            'min_voltage_limit': ('--min-voltage', lambda a: f'{a.min_voltage:g} V'),
            'baud_rate': ('--baud', lambda a: f'{a.baud}')}


def _settings(args: argparse.Namespace) -> cm.LabSettings:
    """Return the lab settings of the command line; ValueError names every refused option."""
    settings = cm.LabSettings(
        baud_rate=args.baud, velocity_limit=args.velocity_limit,
        temperature_limit=args.temperature_limit,
        max_voltage_limit=int(round(args.max_voltage / ct.VOLTAGE_UNIT_V)),
        min_voltage_limit=int(round(args.min_voltage / ct.VOLTAGE_UNIT_V)))
    refused = []
    for name, why in settings.problems():
        option, shown = _OPTIONS.get(name, (name, lambda a: ''))
        refused.append(f'{option} {shown(args)}: {why}')
    if refused:
        raise ValueError('; '.join(refused) + ' (nothing was written)')
    return settings


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(prog='servo_setup', description=__doc__.split('\n')[1])
    commands = parser.add_subparsers(dest='command', required=True)
    scan = commands.add_parser('scan', help='list what answers at every baud rate')
    scan.add_argument('--port', required=True, help='serial device (U2D2 or virtual_servos)')
    scan.add_argument('--baud', type=int, action='append', default=None,
                      help='scan only this baud rate (repeatable; default: all standard ones)')
    scan.add_argument('--probe-ids', default='1,2',
                      help="IDs pinged one by one to find duplicates, e.g. '1-20' (default: "
                           "'1,2', the factory IDs; a broadcast ping cannot show a duplicate)")
    defaults = cm.LabSettings()
    for name, text in (('assign', 'commission the one unit plugged in as module M'),
                       ('check', 'check the bus against the bridge parameter file')):
        sub = commands.add_parser(name, help=text)
        sub.add_argument('--port', default=None,
                         help="serial device (check: default the file's port)")
        sub.add_argument('--params', default=None,
                         help='the bridge parameter file (assign: written or updated)')
        sub.add_argument('--baud', type=int, default=None,
                         help=f"bus baud rate (default: the file's, else {defaults.baud_rate})")
        sub.add_argument('--velocity-limit', type=int, default=defaults.velocity_limit,
                         help='VELOCITY_LIMIT [0.229 rpm] (default: the 2XL430 default '
                              f'{defaults.velocity_limit})')
        sub.add_argument('--temperature-limit', type=int, default=defaults.temperature_limit,
                         help=f'TEMPERATURE_LIMIT [degC] (default: {defaults.temperature_limit})')
        sub.add_argument('--max-voltage', type=float,
                         default=defaults.max_voltage_limit * ct.VOLTAGE_UNIT_V,
                         help='MAX_VOLTAGE_LIMIT [V] (default: 14.0)')
        sub.add_argument('--min-voltage', type=float,
                         default=defaults.min_voltage_limit * ct.VOLTAGE_UNIT_V,
                         help='MIN_VOLTAGE_LIMIT [V] (default: 6.0)')
        if name == 'assign':
            sub.add_argument('--module', type=int, required=True,
                             help='module number m: the unit becomes IDs 2m-1 and 2m')
            sub.add_argument('--dry-run', action='store_true',
                             help='print the writes, write nothing')
    return parser


def _say(text: str) -> None:
    print(f'servo_setup: {text}', file=sys.stderr, flush=True)


def main(argv: Optional[List[str]] = None) -> int:
    """Run one command; return the exit status."""
    args = build_parser().parse_args(argv)
    try:
        if args.command == 'scan':
            bauds = args.baud or list(cm.STANDARD_BAUDS)
            for baud in bauds:
                ct.baud_code(baud)
            probe = parse_id_list(args.probe_ids)
            result = cm.scan(args.port, bauds, probe, progress=_say)
            print(result.table())
            return 1 if result.collisions or result.found_nothing else 0
        if args.command == 'check' and args.params and not os.path.isfile(args.params):
            print(f'servo_setup: --params {args.params}: no such file (assign --params writes '
                  'it)', file=sys.stderr)
            return 2
        params = cm.load_bridge_params(args.params) if args.params else {}
        if args.baud is None:
            args.baud = int(params.get('baud_rate', cm.LabSettings().baud_rate))
        ct.baud_code(args.baud)
        settings = _settings(args)
        port = args.port or params.get('port')
        if not port:
            print('servo_setup: --port is needed (the parameter file names none)',
                  file=sys.stderr)
            return 2
        if args.command == 'assign':
            result = cm.assign(str(port), args.module, settings, dry_run=args.dry_run,
                               progress=_say)
            print(result.report())
            if args.params and not args.dry_run:
                cm.update_bridge_params(args.params, str(port), settings, [args.module])
                print(f'{args.params}: motor_ids now '
                      f'{cm.load_bridge_params(args.params)["motor_ids"]}')
            return 0
        if not args.params:
            print('servo_setup: check needs --params (the bridge parameter file)',
                  file=sys.stderr)
            return 2
        problems = cm.check(params, settings, str(port))
        for line in problems:
            print(line)
        if not problems:
            print(f'{args.params}: all {len(params.get("motor_ids") or [])} servos as '
                  'configured')
        return 1 if problems else 0
    except ValueError as error:
        print(f'servo_setup: {error}', file=sys.stderr)
        return 2
    except cm.CommissioningError as error:
        print(f'servo_setup: {error}', file=sys.stderr)
        return 1
    except DxlError as error:
        print(f'servo_setup: {error}', file=sys.stderr)
        return 2 if error.port_lost else 1


if __name__ == '__main__':
    sys.exit(main())
