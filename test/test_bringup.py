"""
bringup and the node executables as processes: bad options, signals, a shared ROS domain.

Everything runs the real executables (``python -m periwave_ros.X``) on the virtual bus. A test
that may leave a DDS participant behind (a SIGKILLed process stays in the graph until its lease
runs out, about 20 s) or that needs a domain of its own claims a fresh ROS_DOMAIN_ID with
:func:`fresh_domain_env`, so later tests in the session do not see its ghosts.
"""

import os
import signal
import subprocess
import sys
import time
import uuid

from conftest import _claim_domain_id
from periwave_ros import bringup as bringup_module
from periwave_ros import trial_runner
from periwave_ros.core import control_table as ct
from periwave_ros.core.virtual_bus import VirtualBus
import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from sensor_msgs.msg import JointState

sys.path.insert(0, os.path.dirname(__file__))
from harness import package_env, scaled, wait_for  # noqa: E402,I100

_CLAIMED = []  # lock handles of the extra domain ids, held until the session ends


def fresh_domain_env(**extra):
    """Return an environment with a ROS_DOMAIN_ID of its own (and a marker for its processes)."""
    domain_id, handle = _claim_domain_id()
    _CLAIMED.append(handle)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PERIWAVE_TEST_DOMAIN_ID=str(domain_id),
               PERIWAVE_TEST_MARK=uuid.uuid4().hex)
    env.update(extra)
    return env


def start_bringup(tmp_path, *extra, env=None, **popen):
    command = [sys.executable, '-m', 'periwave_ros.bringup', '--bag-dir', str(tmp_path / 'bags'),
               '--cycles', '1'] + list(extra)
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env if env is not None else fresh_domain_env(),
                            **popen)


def read_until(process, prefix, timeout=60.0):
    """
    Read output lines until one holds ``prefix``; return the lines read.

    Holds, not starts with: the virtual bus's stderr shares the pipe, and a print writes its
    text and its newline separately, so another process's line can land between them.
    """
    lines = []
    deadline = time.monotonic() + scaled(timeout)
    for line in process.stdout:
        lines.append(line)
        if prefix in line:
            return lines
        if time.monotonic() > deadline:
            break
    raise AssertionError(f'no line with {prefix!r}:\n' + ''.join(lines)[-3000:])


def marked_processes(mark):
    """Return the PIDs of live processes whose environment holds PERIWAVE_TEST_MARK=mark."""
    needle = f'PERIWAVE_TEST_MARK={mark}'.encode()
    found = []
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/environ', 'rb') as handle:
                environ = handle.read().split(b'\0')
            with open(f'/proc/{entry}/stat') as handle:
                state = handle.read().rsplit(')', 1)[1].split()[0]
        except OSError:
            continue
        if needle in environ and state != 'Z':
            found.append(int(entry))
    return found


def describe(pids):
    """Return pid, state and command line of each process, for a failure message."""
    rows = []
    for pid in pids:
        try:
            with open(f'/proc/{pid}/cmdline', 'rb') as handle:
                command = handle.read().replace(b'\0', b' ').decode(errors='replace')
            with open(f'/proc/{pid}/status') as handle:
                status = [line.strip() for line in handle if line.startswith(('State', 'PPid'))]
        except OSError:
            continue
        rows.append(f'{pid} {status} {command}')
    return rows


def kill_marked(mark):
    for pid in marked_processes(mark):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def wait_gone(mark, timeout):
    deadline = time.monotonic() + scaled(timeout)
    while marked_processes(mark) and time.monotonic() < deadline:
        time.sleep(0.05)
    return marked_processes(mark)


def assert_all_gone(mark, after, timeout=10.0):
    """Assert that every process of ``mark`` ends within ``timeout`` (``after``: what ended)."""
    left = wait_gone(mark, timeout)
    assert left == [], f'left behind after {after}: {describe(left)}'


def reap(process, mark):
    """Kill ``process`` and every process of ``mark`` (first: one would hold the pipe open)."""
    process.kill()
    kill_marked(mark)
    process.communicate(timeout=scaled(10))


# -- bad options: one line naming the value and the bound, status 2, nothing started -----------

@pytest.mark.parametrize('options, expected', [
    (['--frequency', '5'], ['--frequency = 5.0', 'above the maximum 2 Hz']),
    (['--frequency', 'inf'], ['--frequency = inf', 'finite']),
    (['--frequency', 'nan'], ['--frequency = nan', 'finite']),
    (['--frequency', '0'], ['--frequency = 0.0', 'above 0']),
    # within the spec, but the wave then asks the pulleys for more than they can do
    (['--frequency', '2'], ['frequency=2 Hz', 'exceeds max_pulley_speed = 4.775 rad/s']),
    (['--a-vert-deg', '200'], ['--a-vert-deg = 200.0', 'above the maximum 90 deg']),
    (['--phi', 'nan'], ['--phi = nan', 'finite']),
    (['--delta-l', '-1'], ['--delta-l = -1.0', 'below the minimum 0 m']),
    (['--ramp-time', '0'], ['--ramp-time = 0.0', 'below the minimum 0.1 s']),
    (['--cycles', '0'], ['--cycles = 0', 'at least 1']),
    # not a rate the bridge's spec offers
    (['--baud', '12345'], ['--baud = 12345', 'must be one of 9600, 57600']),
    (['--baud', '4500000'], ['--baud = 4500000', 'above the maximum 4e+06 bit/s']),
    # RETURN_DELAY_TIME is 0..254 steps of 2 us
    (['--return-delay-us', '-5'], ['--return-delay-us = -5.0', '[0, 508] us']),
    (['--return-delay-us', '600'], ['--return-delay-us = 600.0', '[0, 508] us']),
    (['--homing-timeout', '0'], ['--homing-timeout = 0.0', 'above 0']),
    # SCHED_FIFO priorities are 1..99
    (['--virtual-bus-priority', '100'], ['--virtual-bus-priority = 100', '[0, 99]']),
    (['--virtual-bus-priority', '-1'], ['--virtual-bus-priority = -1', '[0, 99]']),
    (['--virtual-bus-priority', '50', '--port', '/dev/null'],
     ['--virtual-bus-priority = 50', 'only for the bare virtual bus']),
])
def test_a_bad_option_is_one_line_with_value_and_bound(tmp_path, options, expected):
    env = fresh_domain_env()
    try:
        result = subprocess.run(
            [sys.executable, '-m', 'periwave_ros.bringup', '--no-record'] + options,
            capture_output=True, text=True, env=env, timeout=scaled(120))
        output = result.stdout + result.stderr
        assert result.returncode == 2, output[-3000:]
        lines = [line for line in output.splitlines() if line.strip()]
        assert len(lines) == 1, output[-3000:]
        for text in expected:
            assert text in lines[0], lines[0]
        assert 'Traceback' not in output
    finally:
        kill_marked(env['PERIWAVE_TEST_MARK'])


@pytest.mark.parametrize('ros_args, expected', [
    (['--log-level', 'bogus'], "Couldn't parse log level"),  # rclpy.init would refuse it
    (['-p', 'control_rate:=9999.0'], 'control_rate'),  # the bridge's spec refuses it
])
def test_an_early_error_leaves_no_virtual_bus_behind(tmp_path, ros_args, expected):
    env = fresh_domain_env()
    try:
        result = subprocess.run(
            [sys.executable, '-m', 'periwave_ros.bringup', '--no-record', '--ros-args']
            + ros_args, capture_output=True, text=True, env=env, timeout=scaled(120))
        output = result.stdout + result.stderr
        # checked at once: bringup itself must have stopped the bus before it returned
        left = marked_processes(env['PERIWAVE_TEST_MARK'])
        assert result.returncode == 2, output[-3000:]
        assert 'Traceback' not in output, output[-3000:]
        fatal = [line for line in output.splitlines() if line.startswith('[FATAL]')]
        assert len(fatal) == 1 and expected in fatal[0], output[-3000:]
        assert left == [], f'processes left behind: {left}'
    finally:
        kill_marked(env['PERIWAVE_TEST_MARK'])


def test_option_checks_use_the_specs_of_the_nodes():
    # the bounds come from the gait and bridge specs, not from bringup: a spec change moves them
    args = bringup_module.parse_args(['--a-vert-deg', '90.5'])
    with pytest.raises(bringup_module.ArgError, match='above the maximum 90 deg'):
        bringup_module.check_args(args)
    bringup_module.check_args(bringup_module.parse_args([]))  # the defaults are a valid trial


# -- the virtual bus process dies with bringup ------------------------------------------------

def test_sigkill_of_bringup_takes_the_virtual_bus_and_the_bridge_with_it(tmp_path):
    env = fresh_domain_env()
    mark = env['PERIWAVE_TEST_MARK']
    process = start_bringup(tmp_path, '--no-record', env=env)
    try:
        read_until(process, 'torque on:')
        children = [describe([pid])[0] for pid in marked_processes(mark) if pid != process.pid]
        assert len(children) == 2, f'expected the virtual bus and the bridge: {children}'
        assert any('virtual_servos' in row for row in children), children
        assert any(bringup_module.BRIDGE_CHILD in row for row in children), children
        process.kill()
        process.wait(timeout=scaled(10))
        assert_all_gone(mark, 'SIGKILL of bringup')
    finally:
        reap(process, mark)


def test_sigkill_of_bringup_mid_trial_leaves_every_servo_with_torque_off(tmp_path):
    # a real robot's bus outlives bringup: here a virtual bus of the test's own, on --port.
    # The bridge runs in a process of its own; the kernel ends it with bringup (SIGTERM) and
    # its exit path turns torque off. (A bridge inside bringup's process died with it and
    # left every servo holding with torque on.)
    bus = VirtualBus(list(range(1, 9))).start()
    env = fresh_domain_env(HOME=str(tmp_path))  # no lab calibration file of this machine
    mark = env['PERIWAVE_TEST_MARK']
    process = start_bringup(tmp_path, '--no-record', '--cycles', '5', '--port',
                            bus.device_path, env=env)
    try:
        read_until(process, 'walking')
        assert [bus.axis(i).register(ct.TORQUE_ENABLE) for i in bus.ids] == [1] * 8
        process.kill()
        process.wait(timeout=scaled(10))
        deadline = time.monotonic() + scaled(15.0)
        torque = None
        while time.monotonic() < deadline:
            torque = [bus.axis(i).register(ct.TORQUE_ENABLE) for i in bus.ids]
            if torque == [0] * 8:
                break
            time.sleep(0.05)
        assert torque == [0] * 8, f'torque after SIGKILL of bringup: {torque}'
        assert_all_gone(mark, 'SIGKILL of bringup')
    finally:
        reap(process, mark)
        bus.close()


@pytest.mark.parametrize('silent', [(), (3,)])
def test_a_bridge_process_that_dies_mid_trial_ends_the_trial_with_torque_off(tmp_path, silent):
    # A SIGKILLed bridge cannot turn torque off, and nobody held the port after it: the servos
    # kept their torque and last goal. bringup now opens the port and turns torque off itself,
    # and says it confirmed only what it read back. A virtual bus of the test's own (--port),
    # read after bringup is gone, as a real robot's bus outlives it.
    bus = VirtualBus(list(range(1, 9))).start()
    env = fresh_domain_env(HOME=str(tmp_path))
    mark = env['PERIWAVE_TEST_MARK']
    process = start_bringup(tmp_path, '--no-record', '--cycles', '5', '--port',
                            bus.device_path, env=env)
    try:
        lines = read_until(process, 'walking')
        assert [bus.axis(i).register(ct.TORQUE_ENABLE) for i in bus.ids] == [1] * 8
        bridge = [pid for pid in marked_processes(mark)
                  if bringup_module.BRIDGE_CHILD in describe([pid])[0]]
        assert len(bridge) == 1, describe(marked_processes(mark))
        for dxl_id in silent:
            bus.set_silent(dxl_id)  # stops answering: it cannot be confirmed, nor reached
        os.kill(bridge[0], signal.SIGKILL)
        rest, _ = process.communicate(timeout=scaled(60))
        output = ''.join(lines) + rest
        assert process.returncode == 1, output[-3000:]
        assert ('fault during the trial: the dynamixel_bridge process ended (exit status -9)'
                in output), output[-3000:]
        assert 'Traceback' not in output, output[-3000:]
        answering = [i for i in bus.ids if i not in silent]
        assert [bus.axis(i).register(ct.TORQUE_ENABLE) for i in answering] == [0] * len(
            answering), output[-3000:]
        if silent:  # the broadcast reached it too, but nothing read that back: not confirmed
            assert ('torque off not confirmed (torque off broadcast, but not read back from ID '
                    '3 (no answer)') in output, output[-3000:]
            assert 'bringup turned torque off' not in output, output[-3000:]
        else:
            assert ('bringup turned torque off through the port itself: torque off, read back '
                    'from IDs 1, 2, 3, 4, 5, 6, 7, 8') in output, output[-3000:]
        assert_all_gone(mark, 'the trial ended')
    finally:
        reap(process, mark)
        bus.close()


@pytest.mark.parametrize('silent, status', [((), 0), ((3,), 1)])
def test_the_bridges_exit_status_says_whether_torque_off_was_confirmed(tmp_path, silent,
                                                                       status):
    # bringup learns from this status what the bridge process's exit path confirmed
    bus = VirtualBus(list(range(1, 9))).start()
    env = fresh_domain_env(HOME=str(tmp_path))
    process = subprocess.Popen(
        [sys.executable, '-m', 'periwave_ros.dynamixel_bridge', '--ros-args', '-p',
         f'port:={bus.device_path}', '-p', f'calibration_file:={tmp_path / "cal.yaml"}'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        lines = read_until(process, 'dynamixel_bridge up on')
        for dxl_id in silent:
            bus.set_silent(dxl_id)  # a servo that no longer answers: its torque off unconfirmed
        process.send_signal(signal.SIGTERM)
        rest, _ = process.communicate(timeout=scaled(30))
        output = ''.join(lines) + rest
        assert process.returncode == status, output[-3000:]
        expected = 'torque off not confirmed' if silent else 'torque off on every servo'
        assert expected in output, output[-3000:]
    finally:
        reap(process, env['PERIWAVE_TEST_MARK'])
        bus.close()


# -- SIGINT and SIGTERM end every node executable cleanly ---------------------------------------

def test_signals_end_nodes_started_from_a_script_cleanly(tmp_path):
    # A script's shell starts background jobs with SIGINT ignored; rclpy's own handler then
    # shut the context down under a running callback: an RCLError traceback now and then
    # (about 4 in 10 gait_generators at 1 kHz here). Several at once make a pass by luck
    # before the fix unlikely (~2 %).
    env = fresh_domain_env()
    commands = [(['periwave_ros.gait_generator', '--ros-args', '-r', f'__ns:=/stack{i}', '-p',
                  'autostart:=true', '-p', 'publish_rate:=1000.0'], signal.SIGINT)
                for i in range(6)]
    commands += [
        (['periwave_ros.gait_generator', '--ros-args', '-r', '__ns:=/stack_term', '-p',
          'autostart:=true', '-p', 'publish_rate:=1000.0'], signal.SIGTERM),
        # no timer: only a message or the signal wakes it
        (['periwave_ros.cable_kinematics'], signal.SIGINT),
        (['periwave_ros.bag_recorder', '--ros-args', '-p', 'autostart:=true', '-p',
          f'output_dir:={tmp_path / "bags"}'], signal.SIGINT),
    ]
    processes = []
    try:
        for args, signum in commands:
            process = subprocess.Popen(
                [sys.executable, '-m'] + args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                text=True, env=env,
                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
            processes.append((process, signum, ' '.join(args)))
        for process, _, what in processes:
            read_until(process, '[INFO]', timeout=60)
        time.sleep(1.0)
        for process, signum, _ in processes:
            process.send_signal(signum)
        for process, signum, what in processes:
            output, _ = process.communicate(timeout=scaled(30))
            assert process.returncode == 0, f'{what} ({signum.name}): {output[-2000:]}'
            assert 'Traceback' not in output and 'RCLError' not in output, f'{what}: {output}'
    finally:
        for process, _, _ in processes:
            process.kill()
            process.communicate(timeout=scaled(10))


# -- two stacks in one domain -----------------------------------------------------------------

def test_a_second_bringup_in_the_domain_is_refused_and_the_first_walks_on(tmp_path):
    env = fresh_domain_env()
    first = start_bringup(tmp_path / 'a', env=env)
    try:
        lines = read_until(first, 'walking')
        second = subprocess.run(
            [sys.executable, '-m', 'periwave_ros.bringup', '--no-record', '--cycles', '1'],
            capture_output=True, text=True, env=env, timeout=scaled(60))
        refusal = second.stdout + second.stderr
        assert second.returncode == 2, refusal[-6000:]
        assert 'another periwave stack is in ROS_DOMAIN_ID' in refusal, refusal[-3000:]
        assert '--allow-shared-domain' in refusal
        # what discovery showed within the wait: most of the other stack, named
        named = [what for what in ('node /gait_generator', 'node /cable_kinematics',
                                   'node /dynamixel_bridge', 'node /bringup',
                                   'publisher of /joint_targets (nodes: gait_generator)',
                                   'publisher of /motor_goals (nodes: cable_kinematics)')
                 if what in refusal]
        assert len(named) >= 3, refusal[-3000:]
        assert 'virtual servo bus' not in refusal  # refused before anything started
        rest, _ = first.communicate(timeout=scaled(90))
        output = ''.join(lines) + rest
        assert first.returncode == 0, output[-3000:]
        assert 'faults: none' in output
    finally:
        first.kill()
        first.communicate(timeout=scaled(10))
        kill_marked(env['PERIWAVE_TEST_MARK'])


def test_a_standalone_gait_generator_is_found_and_the_opt_in_starts_anyway(tmp_path):
    env = fresh_domain_env()
    gait = subprocess.Popen([sys.executable, '-m', 'periwave_ros.gait_generator'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        read_until(gait, '[INFO]')
        refused = subprocess.run(
            [sys.executable, '-m', 'periwave_ros.bringup', '--no-record', '--cycles', '1'],
            capture_output=True, text=True, env=env, timeout=scaled(60))
        text = refused.stdout + refused.stderr
        assert refused.returncode == 2, text[-3000:]
        assert 'node /gait_generator' in text and '/joint_targets' in text, text[-3000:]

        shared = start_bringup(tmp_path, '--no-record', '--allow-shared-domain', env=env)
        lines = read_until(shared, 'virtual servo bus')
        assert any('--allow-shared-domain: starting anyway' in line for line in lines), lines
        # bringup's own gait then refuses to run beside the other one: one line, no traceback
        rest, _ = shared.communicate(timeout=scaled(60))
        assert shared.returncode == 2, ''.join(lines) + rest
        assert 'Traceback' not in rest, rest[-3000:]
        assert '[FATAL] another node named /gait_generator is already running' in rest, rest
    finally:
        for process in (gait,) + ((shared,) if 'shared' in locals() else ()):
            process.send_signal(signal.SIGINT)
            try:
                process.communicate(timeout=scaled(20))
            except subprocess.TimeoutExpired:
                process.kill()
                process.communicate()
        kill_marked(env['PERIWAVE_TEST_MARK'])


@pytest.mark.parametrize('topic, expected', [
    # only bringup watches joint_targets publishers: its own check must end the trial
    ('joint_targets', ['another periwave stack in the domain',
                       'other publisher of /joint_targets (nodes: gait_generator, intruder)']),
    # the bridge watches motor_goals too and may fault first (its log names them)
    ('motor_goals', ['publishers of motor_goals', 'other publisher of /motor_goals']),
])
def test_a_second_motor_path_publisher_mid_trial_ends_the_trial(tmp_path, topic, expected):
    env = fresh_domain_env()
    first = start_bringup(tmp_path, '--cycles', '3', env=env)
    context = Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    intruder = None
    try:
        lines = read_until(first, 'walking')
        intruder = Node('intruder', context=context)
        intruder.create_publisher(JointState, topic, 10)  # it need not even publish
        rest, _ = first.communicate(timeout=scaled(60))
        output = ''.join(lines) + rest
        assert first.returncode == 1, output[-3000:]
        fault = [line for line in output.splitlines()
                 if line.startswith('[ERROR] fault during the trial')]
        assert len(fault) == 1, output[-3000:]
        if topic == 'joint_targets':
            assert all(text in fault[0] for text in expected), fault[0]
        else:
            assert any(text in output for text in expected), output[-3000:]
        assert 'torque off on every servo' in output  # the trial ended with torque off
    finally:
        if intruder is not None:
            intruder.destroy_node()
        rclpy.try_shutdown(context=context)
        first.kill()
        first.communicate(timeout=scaled(10))
        kill_marked(env['PERIWAVE_TEST_MARK'])


# -- bringup --protocol: what cannot work is refused at once, before anything starts -----------

def protocol_env():
    """Return a domain of its own, and the package this test imported (for a child in tmp)."""
    env = fresh_domain_env()
    env['PYTHONPATH'] = package_env()['PYTHONPATH']
    return env


def run_bringup(tmp_path, *options, **run):
    env = protocol_env()
    try:
        result = subprocess.run([sys.executable, '-m', 'periwave_ros.bringup', *options],
                                capture_output=True, text=True, env=env, cwd=tmp_path,
                                timeout=scaled(60), **run)
        # checked at once: nothing may have been started (no bus, no bridge, no recorder)
        left = marked_processes(env['PERIWAVE_TEST_MARK'])
    finally:
        kill_marked(env['PERIWAVE_TEST_MARK'])
    assert left == [], f'processes started: {describe(left)}'
    return result


@pytest.mark.parametrize('options, expected', [
    (['--a-vert-deg', '200'], '--a-vert-deg beside --protocol'),
    (['--phi=1.0', '--cycles', '2'], '--phi, --cycles beside --protocol'),
    (['--freq', '0.1'], '--frequency beside --protocol'),  # argparse takes the abbreviation
])
def test_gait_options_beside_a_protocol_are_refused_not_ignored(tmp_path, options, expected):
    result = run_bringup(tmp_path, '--protocol', 'smoke', '--check', *options)
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    assert result.stdout == '' and 'Traceback' not in result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and expected in lines[0] and 'protocol file' in lines[0], lines


@pytest.mark.parametrize('protocol, options, expected', [
    ('smoke', [], 'Pass --auto'),  # the gate waits for Enter
    ('climbing', ['--auto'], 'asks the operator for the outcome'),  # y/n after each trial
])
def test_a_protocol_with_nobody_at_the_terminal_is_refused_at_once(tmp_path, protocol, options,
                                                                   expected):
    result = run_bringup(tmp_path, '--protocol', protocol, '--bag-dir', str(tmp_path / 'bags'),
                         *options, stdin=subprocess.DEVNULL)
    output = result.stdout + result.stderr
    assert result.returncode == 2, output[-3000:]
    fatal = [line for line in output.splitlines() if line.startswith('[FATAL]')]
    assert len(fatal) == 1 and expected in fatal[0] and 'stdin is not a terminal' in fatal[0], \
        output[-3000:]
    # only what happened: no bag was made, so none is said to be aborted
    assert 'abort' not in output and 'Traceback' not in output, output[-3000:]
    assert not (tmp_path / 'bags').exists()


def test_a_second_session_on_the_same_bag_dir_is_refused_naming_the_first(tmp_path):
    bags = tmp_path / 'bags'
    env = protocol_env()
    # the first session: no stack in its domain, so it waits (10 s) for the services
    first = subprocess.Popen([sys.executable, '-m', 'periwave_ros.trial_runner', 'smoke',
                              '--auto', '--bag-dir', str(bags)], cwd=tmp_path, env=env,
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=subprocess.STDOUT)
    try:
        lock = trial_runner.bag_dir_lock_path(bags.resolve())
        wait_for(lambda: lock.exists() and f'pid {first.pid} ' in lock.read_text(), 30,
                 'the first session to take the bag directory')
        second = subprocess.run([sys.executable, '-m', 'periwave_ros.trial_runner', 'smoke',
                                 '--auto', '--bag-dir', str(bags)], capture_output=True,
                                text=True, cwd=tmp_path, env=env, timeout=scaled(60))
        assert first.poll() is None, 'the first session ended before the check'
        beside = run_bringup(tmp_path, '--protocol', 'smoke', '--auto', '--bag-dir', str(bags))
        assert first.poll() is None, 'the first session ended before the check'
    finally:
        first.kill()
        first.wait(timeout=scaled(10))
    for result, tag in ((second, '[ERROR]'), (beside, '[FATAL]')):
        assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
        lines = result.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith(tag), result.stderr[-2000:]
        assert f'{bags} is in use by another trial session (pid {first.pid} ' in lines[0], lines
    assert not bags.exists() or list(bags.iterdir()) == []  # no bag of either
