"""
trial_runner against nodes started by hand (each its own process, as with ``ros2 run``).

The servo bus is the test's own virtual bus, so a fault can be injected mid-trial: a latched
overload on servo 3. That trial must be aborted (its bag kept, closed and marked aborted with
the reason), the gait ramped out, and, with ``--on-abort continue``, the next trial runs
normally once the operator has rebooted the servo and opened the gate: nothing else is lost.
"""

import json
import os
import subprocess
import sys
import threading
import time

from periwave_ros.core import analysis
from periwave_ros.core.bag import open_bag
from periwave_ros.core.virtual_bus import VirtualBus
from periwave_ros.qos import LATCHED
import pytest
import yaml

sys.path.insert(0, os.path.dirname(__file__))
from harness import Harness, package_env, scaled  # noqa: E402,I100

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = sys.executable
BRISK = {'name': 'brisk', 'experiment': 'phase_sweep', 'cycles': 1, 'repeats': 1,
         'fixed': {'a_vert_deg': 35.0, 'delta_l': 0.01, 'frequency': 0.15, 'ramp_time': 2.0},
         'grid': {'phi': ['pi', '3*pi/2']}}


def node_process(module, *params, log, cwd):
    command = [PY, '-m', f'periwave_ros.{module}']
    if params:
        command += ['--ros-args'] + [item for p in params for item in ('-p', p)]
    return subprocess.Popen(command, cwd=cwd, stdout=log, stderr=subprocess.STDOUT,
                            env=package_env())


class Lines:
    """Collect a process's output lines in a thread; wait for one matching a text."""

    def __init__(self, process):
        self.lines = []
        self.process = process
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.process.stdout:
            self.lines.append(line.rstrip('\n'))

    def wait(self, text, timeout):
        deadline = time.monotonic() + scaled(timeout)
        while time.monotonic() < deadline:
            if any(text in line for line in self.lines):
                return next(line for line in self.lines if text in line)
            time.sleep(0.05)
        raise AssertionError(f'no line with {text!r} within {timeout} s:\n'
                             + '\n'.join(self.lines[-40:]))


@pytest.fixture
def stack(tmp_path, rclpy_context):
    """Virtual bus here; gait, kinematics, bridge, recorder and a pose source as processes."""
    from std_msgs.msg import String
    bus = VirtualBus(list(range(1, 9)), reboot_time=0.05).start()
    log = open(tmp_path / 'nodes.log', 'w')
    processes = [
        node_process('gait_generator', log=log, cwd=tmp_path),
        node_process('cable_kinematics', log=log, cwd=tmp_path),
        node_process('dynamixel_bridge', f'port:={bus.device_path}',
                     f'calibration_file:={tmp_path / "calibration.yaml"}',
                     'packet_timeout_margin:=0.05', log=log, cwd=tmp_path),
        node_process('bag_recorder', 'autostart:=false', log=log, cwd=tmp_path),
        subprocess.Popen([PY, os.path.join(ROOT, 'test', 'pose_publisher.py')], cwd=tmp_path,
                         stdout=log, stderr=subprocess.STDOUT, env=package_env()),
    ]
    harness = Harness(rclpy_context)
    harness.bridge = harness.collect(String, 'bridge_state', qos=LATCHED)
    harness.gait = harness.collect(String, 'gait_state', qos=LATCHED)
    harness.bus = bus
    try:
        harness.spin_until(lambda: harness.bridge and harness.bridge[-1].data == 'ready', 60,
                           'the bridge to come up')
        torque_on(harness, calibrate=True)
        yield harness
    finally:
        harness.close()
        for process in processes:
            process.terminate()
        for process in processes:
            try:
                process.wait(timeout=scaled(10))
            except subprocess.TimeoutExpired:
                process.kill()
        log.close()
        bus.close()


def torque_on(harness, calibrate=False):
    from std_srvs.srv import SetBool, Trigger
    if calibrate:
        reply = harness.call(Trigger, '/dynamixel_bridge/capture_calibration', Trigger.Request())
        assert reply.success, reply.message
    reply = harness.call(SetBool, '/dynamixel_bridge/enable_torque', SetBool.Request(data=True))
    assert reply.success, reply.message
    harness.spin_until(lambda: harness.bridge[-1].data in ('holding', 'running'), 20,
                       'torque on')


def runner(tmp_path, *args):
    path = tmp_path / 'brisk.yaml'
    path.write_text(yaml.safe_dump({'protocol': BRISK}))
    process = subprocess.Popen(
        [PY, '-m', 'periwave_ros.trial_runner', str(path), '--bag-dir',
         str(tmp_path / 'bags'), *args], cwd=tmp_path, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=package_env())
    return process, Lines(process)


def trial_records(folder):
    records = {}
    for bag in sorted(folder.iterdir()):
        with open_bag(bag) as reader:
            assert reader.has_metadata_yaml, f'{bag} did not close cleanly'
            record = reader.metadata()['trial']
            record['messages'] = reader.message_count
            record['topics'] = sorted(reader.topics())
        records[int(record['trial_index'])] = (bag, record)
    return records


def test_servo_fault_mid_trial_aborts_that_trial_and_loses_nothing_else(stack, tmp_path):
    from std_srvs.srv import Trigger
    process, out = runner(tmp_path, '--on-abort', 'continue')
    try:
        out.wait('to start trial 1', 60)
        assert stack.call(Trigger, '/trial_runner/next', Trigger.Request()).success
        out.wait('recording to', 30)
        stack.spin_until(lambda: stack.gait and stack.gait[-1].data == 'running', 30,
                         'the gait to run')
        stack.spin_for(1.0)
        stack.bus.set_hardware_error(3, 'overload')  # the servo shuts down mid-trial
        line = out.wait('trial 1/2: ABORTED', 30)
        assert 'fault' in line
        # the operator reboots the servo (torque comes back on) and opens the gate
        out.wait('to start trial 2', 30)
        reply = stack.call(Trigger, '/dynamixel_bridge/reboot_faulted', Trigger.Request())
        assert reply.success, reply.message
        stack.spin_until(lambda: stack.bridge[-1].data in ('holding', 'running'), 20,
                         'torque on after the reboot')
        assert stack.call(Trigger, '/trial_runner/next', Trigger.Request()).success
        out.wait('session done: 1 completed, 1 aborted', 60)
        assert process.wait(timeout=scaled(30)) == 1  # some trials aborted
    finally:
        if process.poll() is None:
            process.kill()
    assert 'gait paused' not in ''.join(out.lines)
    # the recorder subscribes on its intake node: seen at once, no false warning
    assert 'has not subscribed' not in ''.join(out.lines)
    records = trial_records(tmp_path / 'bags')
    assert sorted(records) == [1, 2]
    bag1, first = records[1]
    assert first['status'] == 'aborted' and 'fault' in first['abort_reason']
    assert '/gait_phase' in first['topics'] and first['messages'] > 100  # kept, not truncated
    bag2, second = records[2]
    assert second['status'] == 'completed' and second['abort_reason'] == ''
    assert json.loads(second['setting'])['phi'] == pytest.approx(3 * 3.141592653589793 / 2)
    assert 'brisk_t002_phi4.712' in bag2.name
    # the gait came to rest after the fault: the last gait_state of the trial is stopped
    assert 'stopped' in [s.data for s in stack.gait]
    results = [analysis.analyze_bag(bag1), analysis.analyze_bag(bag2)]
    assert results[0].excluded.startswith('aborted: ') and 'fault' in results[0].excluded
    assert not results[1].excluded, results[1].excluded
    assert results[1].params['phi'] == pytest.approx(3 * 3.141592653589793 / 2)


def test_parameters_change_at_rest_without_a_slew_check(rclpy_context):
    """At rest nothing is played, so a change is not refused for the slew to it."""
    import math
    from periwave_ros.gait_generator import GaitGeneratorNode
    from rcl_interfaces.srv import SetParametersAtomically
    from rclpy.parameter import Parameter
    gait = GaitGeneratorNode(context=rclpy_context)
    harness = Harness(rclpy_context, gait)
    try:
        def atomically(**values):
            request = SetParametersAtomically.Request(parameters=[
                Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
            return harness.call(SetParametersAtomically,
                                '/gait_generator/set_parameters_atomically', request).result
        assert atomically(frequency=0.15, phi=math.pi, a_vert_deg=35.0).successful
        # at rest the played wave still slews to the new one (0.05 Hz/s): as after a trial
        harness.spin_for(4.0)
        assert gait.generator.effective.frequency == pytest.approx(0.15)
        # the steady wave at 3pi/2 is feasible; slewing phi there at phi_rate_max while
        # walking is not (pulley speed 4.98 > 4.78 rad/s), but at rest nothing slews
        result = atomically(phi=3 * math.pi / 2)
        assert result.successful, result.reason
    finally:
        harness.close()
