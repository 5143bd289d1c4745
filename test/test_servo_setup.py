"""
servo_setup against the virtual bus's factory preset, end to end.

The real executable, the real dynamixel_sdk, and the real dynamixel_bridge started on the
parameter file servo_setup wrote.
"""

import os
import subprocess
import sys

from harness import interrupt_when
from periwave_ros.core import bridge_logic as bl
from periwave_ros.core import commissioning as cm
from periwave_ros.core import control_table as ct
from periwave_ros.core.virtual_bus import VirtualBus
import pytest
import yaml

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_setup(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [REPO] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    return subprocess.run([sys.executable, '-m', 'periwave_ros.servo_setup', *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def factory():
    with VirtualBus.factory(4, reboot_time=0.05) as bus:
        yield bus


@pytest.mark.parametrize('module, ids', [(1, (1, 2)), (4, (7, 8)), (126, (251, 252))])
def test_module_ids(module, ids):
    assert cm.module_ids(module) == ids


@pytest.mark.parametrize('module', [0, 127])
def test_module_ids_out_of_range(module):
    with pytest.raises(ValueError, match='1..126'):
        cm.module_ids(module)


def test_scan_names_the_colliding_factory_units(factory):
    """Four units at factory settings: IDs 1 and 2 collide at 57 600 bit/s, nothing else."""
    result = run_setup('scan', '--port', factory.device_path)
    assert result.returncode == 1, result.stdout + result.stderr
    lines = [line for line in result.stdout.splitlines() if 'DUPLICATE ID' in line]
    assert [line.split()[:2] for line in lines] == [['57600', '1'], ['57600', '2']]
    assert '4500000 bit/s not scanned' in result.stdout  # the SDK has no 4.5 M rate
    # the collision hides the count; one unit plugged in at a time shows every one of them
    for unit in range(1, 5):
        factory.connect_units([unit])
        alone = cm.scan(factory.device_path, [57_600])
        assert [(a.dxl_id, a.model, a.return_delay_us, a.operating_mode) for a in alone.axes] \
            == [(1, 1090, 500.0, 3), (2, 1090, 500.0, 3)] and not alone.collisions


def test_assign_refuses_colliding_units(factory):
    result = run_setup('assign', '--port', factory.device_path, '--module', '1')
    assert result.returncode == 1
    assert 'plug in module 1 alone' in result.stderr


def test_dry_run_writes_nothing(factory):
    factory.connect_units([2])
    result = run_setup('assign', '--port', factory.device_path, '--module', '2', '--dry-run')
    assert result.returncode == 0, result.stderr
    assert 'would write' in result.stdout and 'ID 1: ID 1 -> 3' in result.stdout
    first, second = factory.unit_axes(2)
    assert (first.dxl_id, second.dxl_id) == (1, 2)
    assert first.register(ct.RETURN_DELAY_TIME) == 250


def test_eeprom_written_only_with_torque_off_on_both_axes(factory):
    """A unit left with torque on (axis 2 only) is first turned off, then commissioned."""
    factory.connect_units([1])
    factory.unit_axes(1)[1].set_register(ct.TORQUE_ENABLE, 1)
    order = []
    factory.add_write_listener(lambda wall, dxl_id, address, data: order.append(address))
    result = run_setup('assign', '--port', factory.device_path, '--module', '1')
    assert result.returncode == 0, result.stderr
    first_eeprom = next(i for i, a in enumerate(order) if a < ct.EEPROM_END)
    assert ct.TORQUE_ENABLE.address in order[:first_eeprom]
    assert [axis.register(ct.OPERATING_MODE) for axis in factory.unit_axes(1)] == [4, 4]


def test_commission_four_units_then_check_then_the_bridge_starts(factory, tmp_path):
    """The first day: assign modules 1..4 one at a time, check the bus, start the bridge."""
    params = str(tmp_path / 'bridge.yaml')
    for module in range(1, 5):
        factory.connect_units([module])  # the operator plugs in module m alone
        result = run_setup('assign', '--port', factory.device_path, '--module', str(module),
                           '--params', params)
        assert result.returncode == 0, result.stdout + result.stderr
        assert 'wrote (each read back)' in result.stdout
        assert tuple(axis.dxl_id for axis in factory.unit_axes(module)) == cm.module_ids(module)
    again = run_setup('assign', '--port', factory.device_path, '--module', '4', '--params',
                      params)
    assert again.returncode == 0 and 'nothing to change' in again.stdout, again.stderr
    factory.connect_units(None)  # all four plugged in together
    for unit in range(1, 5):
        for axis in factory.unit_axes(unit):
            assert (axis.register(ct.BAUD_RATE), axis.register(ct.RETURN_DELAY_TIME),
                    axis.register(ct.OPERATING_MODE)) == (3, 0, 4)
    with open(params, encoding='utf-8') as handle:
        written = yaml.safe_load(handle)['dynamixel_bridge']['ros__parameters']
    assert written['motor_ids'] == list(range(1, 9)) and written['baud_rate'] == 1_000_000
    checked = run_setup('check', '--params', params)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert 'all 8 servos as configured' in checked.stdout
    # the bridge starts on what servo_setup wrote
    calibration = str(tmp_path / 'calibration.yaml')
    motors = bl.motors_from_params(bl.BRIDGE_TABLE.candidate(bl.BRIDGE_TABLE.defaults(),
                                                             written))
    bl.save_calibration(calibration, motors, {m.name: factory.axis(m.dxl_id).register(
        ct.PRESENT_POSITION) for m in motors})
    env = dict(os.environ, PYTHONUNBUFFERED='1', PYTHONPATH=os.pathsep.join(
        [REPO] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    process = subprocess.Popen(
        [sys.executable, '-m', 'periwave_ros.dynamixel_bridge', '--ros-args', '--params-file',
         params, '-p', 'torque_policy:=on_start', '-p', f'calibration_file:={calibration}',
         '-p', 'packet_timeout_margin:=0.05', '-p', 'bus_watchdog:=0.0',
         '-p', 'control_rate:=50.0'],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output = interrupt_when(
        process, lambda: all(factory.axis(i).register(ct.TORQUE_ENABLE) for i in range(1, 9)),
        60, 'torque on from the bridge')
    assert process.returncode == 0, output


@pytest.mark.parametrize('edit, problem', [
    (lambda bus: bus.unit_axes(1)[0].set_register(ct.RETURN_DELAY_TIME, 250),
     'ID 1: RETURN_DELAY_TIME is 250, expected 0'),
    (lambda bus: bus.unit_axes(2)[1].set_register(ct.OPERATING_MODE, 3),
     'ID 4: OPERATING_MODE is 3, expected 4'),
    (lambda bus: bus.connect_units([1]), 'ID 3: no answer at 1000000 bit/s'),
    (lambda bus: bus.unit_axes(2)[0].set_register(ct.ID, 1),
     'ID 1: more than one servo answers (duplicate ID)'),
    (lambda bus: bus.set_hardware_error(2, 'overheating'), 'ID 2: hardware error overheating'),
])
def test_check_reports_one_line_per_problem(tmp_path, edit, problem):
    with VirtualBus(range(1, 5), reboot_time=0.05) as bus:
        for dxl_id in bus.ids:
            bus.axis(dxl_id).set_register(ct.RETURN_DELAY_TIME, 0)
            bus.axis(dxl_id).set_register(ct.OPERATING_MODE, 4)
        params = str(tmp_path / 'bridge.yaml')
        cm.update_bridge_params(params, bus.device_path, cm.LabSettings(), [1, 2])
        assert cm.check(cm.load_bridge_params(params)) == []
        edit(bus)
        result = run_setup('check', '--params', params)
    assert result.returncode == 1, result.stdout + result.stderr
    assert problem in result.stdout.splitlines()


def test_update_keeps_the_labs_own_settings(tmp_path):
    params = str(tmp_path / 'bridge.yaml')
    cm.update_bridge_params(params, '/dev/ttyUSB0', cm.LabSettings(), [1])
    with open(params, encoding='utf-8') as handle:
        data = yaml.safe_load(handle)
    data['dynamixel_bridge']['ros__parameters'].update(
        motor_names=['left', 'right'], position_min=[-1.0, -2.0], control_rate=200.0)
    with open(params, 'w', encoding='utf-8') as handle:
        yaml.safe_dump(data, handle)
    updated = cm.update_bridge_params(params, '/dev/ttyUSB0', cm.LabSettings(), [2])
    assert updated['motor_ids'] == [1, 2, 3, 4]
    assert updated['motor_names'] == ['left', 'right', 'motor3', 'motor4']
    assert updated['position_min'] == [-1.0, -2.0, -12.5664, -12.5664]
    assert updated['control_rate'] == 200.0


@pytest.mark.parametrize('text, ids', [('1,2', [1, 2]), ('1-4, 7', [1, 2, 3, 4, 7]), ('5', [5])])
def test_probe_id_lists(text, ids):
    from periwave_ros.servo_setup import parse_id_list
    assert parse_id_list(text) == ids


@pytest.mark.parametrize('text', ['1-x', '300', '4-2'])
def test_bad_probe_id_lists_are_refused(text):
    result = run_setup('scan', '--port', '/nonexistent/tty', '--probe-ids', text)
    assert result.returncode == 2 and repr(text.split(',')[0]) in result.stderr, result.stderr


def test_a_duplicate_beyond_the_factory_ids_is_found_with_probe_ids():
    """Two servos set to ID 5 garble the broadcast ping too; probing ID 5 names them."""
    with VirtualBus((5, 6, 7, 8)) as bus:
        bus.axis(7).set_register(ct.ID, 5)  # a second 5 (another unit)
        plain = cm.scan(bus.device_path, [1_000_000])
        assert [a.dxl_id for a in plain.axes] == [6, 8] and not plain.collisions
        probed = cm.scan(bus.device_path, [1_000_000], probe_ids=range(1, 9))
        assert [c.dxl_id for c in probed.collisions] == [5]


@pytest.mark.parametrize('address', [ct.ID.address, ct.BAUD_RATE.address])
def test_a_lost_status_of_the_id_or_baud_write_is_settled_by_the_read_back(address):
    """
    A lost status of an ID or baud-rate write is settled by the read-back.

    The status may not come back where it was sent; the read-back at the new ID and rate
    decides (a retry would go to the old ID or rate, where nobody listens any more).
    """
    with VirtualBus.factory(1, reboot_time=0.05) as bus:
        first = bus.unit_axes(1)[0]

        def garble(wall, dxl_id, written, data):
            if written == address:
                first.crc_corruptions = 1  # this write's status fails its CRC

        bus.add_write_listener(garble)
        result = cm.assign(bus.device_path, 2, cm.LabSettings())
        assert [w.item.name for w in result.writes if w.item.address == address]
        assert [axis.dxl_id for axis in bus.unit_axes(1)] == [3, 4]
        assert first.register(ct.BAUD_RATE) == ct.baud_code(1_000_000)


# -- refused values, a failure part way, a scan at the wrong rate, a missing file (20.6) -----

@pytest.mark.parametrize('options, said', [
    (['--temperature-limit', '500'],
     "--temperature-limit 500: TEMPERATURE_LIMIT 500 [degC] is outside the servo's range 0..100"),
    (['--velocity-limit', '-5'],
     "--velocity-limit -5: VELOCITY_LIMIT -5 [0.229 rpm] is outside the servo's range 0..1023"),
    (['--min-voltage', '12', '--max-voltage', '10'],
     '--min-voltage 12 V: MIN_VOLTAGE_LIMIT 120 is above MAX_VOLTAGE_LIMIT 100 [0.1 V]'),
    (['--max-voltage', '20'], '--max-voltage 20 V: MAX_VOLTAGE_LIMIT 200 [0.1 V] is outside'),
])
def test_assign_checks_every_value_before_the_first_write(factory, options, said):
    factory.connect_units([1])
    writes = []
    factory.add_write_listener(lambda wall, dxl_id, address, data: writes.append(address))
    result = run_setup('assign', '--port', factory.device_path, '--module', '1', *options)
    assert result.returncode == 2, result.stdout + result.stderr
    assert said in result.stderr and 'nothing was written' in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert writes == []
    assert [axis.register(ct.OPERATING_MODE) for axis in factory.unit_axes(1)] == [3, 3]


def test_a_write_failing_part_way_says_what_was_written(factory):
    """ID 1's TEMPERATURE_LIMIT write gets no readable status: the rest is named, not lost."""
    factory.connect_units([1])
    first = factory.unit_axes(1)[0]

    def garble(wall, dxl_id, address, data):
        if dxl_id == 1 and address == ct.TEMPERATURE_LIMIT.address:
            first.crc_corruptions = 10 ** 6  # every status from now on fails its CRC

    factory.add_write_listener(garble)
    result = run_setup('assign', '--port', factory.device_path, '--module', '2',
                       '--temperature-limit', '70')
    assert result.returncode == 1, result.stdout + result.stderr
    error = result.stderr.strip().splitlines()[-1]
    written, _, rest = error.partition('; failed: ')
    assert 'written (each read back) before it: ID 1: OPERATING_MODE 3 -> 4, ' \
        'ID 1: RETURN_DELAY_TIME 250 -> 0' in written, error
    assert rest.startswith('ID 1: TEMPERATURE_LIMIT 72 -> 70; not written: '
                           'ID 2: OPERATING_MODE 3 -> 4, '), error
    assert 'ID 1: ID 1 -> 3' in rest and 'run assign again' in rest, error
    assert first.register(ct.OPERATING_MODE) == 4 and first.dxl_id == 1


def test_a_scan_at_the_wrong_rate_names_the_rates_and_suggests_all():
    with VirtualBus(range(1, 3), reboot_time=0.05) as bus:   # a 1 Mbit/s bus
        result = run_setup('scan', '--port', bus.device_path, '--baud', '57600')
    assert result.returncode == 1, result.stdout + result.stderr
    last = result.stdout.strip().splitlines()[-1]
    assert last.startswith('nothing answered at 57600 bit/s; the other rates (9600, 115200, '
                           '1000000'), last
    assert last.endswith('scan them all (scan without --baud)'), last


def test_check_with_a_missing_parameter_file_says_so(tmp_path):
    missing = tmp_path / 'lab_bridge.yaml'
    result = run_setup('check', '--params', str(missing))
    assert result.returncode == 2
    assert result.stderr.strip() == (f'servo_setup: --params {missing}: no such file '
                                     '(assign --params writes it)')
