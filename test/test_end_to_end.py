"""
End to end through the `bringup` executable: gait to servos and back.

gait -> kinematics -> bridge -> virtual servos (paced Protocol 2.0 on a pseudo-terminal, the
real dynamixel_sdk) -> joint_states.

Stated tolerance for the virtual robot (its servos follow the goal at the profile velocity
and acceleration, the bridge reads them at 100 Hz, and this 2-core machine stalls the Python
processes now and then by tens of ms): per joint, pitch RMS < 5 deg and max < 15 deg, length
RMS < 2 mm and max < 5 mm, over the trial at 0.15 Hz, A_vert = 35 deg, delta_l = 1 cm. Typical
runs here give about 1.5-2.5 deg RMS and 0.4-0.6 mm RMS.
"""

import os
import re
import signal
import subprocess
import sys
import time

from harness import scaled
from periwave_ros.core.bag import open_bag
import pytest
from test_bringup import fresh_domain_env

PITCH_RMS_DEG, PITCH_MAX_DEG = 5.0, 15.0
LENGTH_RMS_MM, LENGTH_MAX_MM = 2.0, 5.0
ROW = re.compile(r'^\s+(joint\d_(pitch|length))\s+([\d.]+) (deg|mm)\s+([\d.]+) (deg|mm)\s+(\d+)$',
                 re.MULTILINE)


def bringup(tmp_path, *extra, **popen):
    command = [sys.executable, '-m', 'periwave_ros.bringup', '--bag-dir', str(tmp_path / 'bags'),
               '--cycles', '1'] + list(extra)
    popen.setdefault('env', fresh_domain_env())  # no ghost of an earlier test in the graph
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **popen)


@pytest.fixture(scope='module')
def trial(tmp_path_factory):
    """Run the main job once for the tests below: (exit status, output, bag path)."""
    tmp_path = tmp_path_factory.mktemp('e2e')
    home = tmp_path / 'home'
    home.mkdir()
    process = bringup(tmp_path, env=fresh_domain_env(HOME=str(home)))
    output, _ = process.communicate(timeout=scaled(120))
    match = re.search(r'^bag: (\S+)', output, re.MULTILINE)
    return process.returncode, output, match.group(1) if match else None, home


def test_virtual_calibration_never_touches_the_lab_calibration_file(trial):
    *_, home = trial
    assert not (home / '.ros' / 'periwave_ros' / 'motor_calibration.yaml').exists()


def test_main_job_exits_zero_after_the_cycles(trial):
    status, output, *_ = trial
    assert status == 0, output[-3000:]
    assert 'cycles run: 1 of 1' in output
    assert 'faults: none' in output
    assert 'torque off' in output


def test_the_recorder_is_seen_subscribed_to_the_motor_path_at_once(trial):
    # The recorder's subscriptions live on its intake node (bag_recorder_intake): bringup looked
    # for bag_recorder, waited its full 30 s before every trial, then warned that the start of
    # the trial may be missing from the bag, while the recorder had it all along.
    status, output, *_ = trial
    assert 'has not subscribed' not in output, output[-3000:]


def test_the_summary_gives_the_bridge_processes_own_cycle_figures(trial):
    # the bridge runs in a process of its own: its figures come from its diagnostics, taken
    # after the trial (a 1-cycle trial at 0.15 Hz runs ~11 s: over a thousand cycles at 100 Hz)
    _, output, *_ = trial
    match = re.search(r'^bridge cycles: (\d+), missed (\d+); cycle time median ([\d.]+) ms, '
                      r'p99 ([\d.]+) ms, max ([\d.]+) ms$', output, re.MULTILINE)
    assert match is not None, output[-3000:]
    cycles, missed = int(match.group(1)), int(match.group(2))
    median, p99, peak = (float(match.group(i)) for i in (3, 4, 5))
    assert cycles > 1000 and missed < cycles, match.group(0)
    assert 0.0 < median <= p99 <= peak, match.group(0)


def test_joint_states_track_joint_targets_within_tolerance(trial):
    _, output, *_ = trial
    rows = ROW.findall(output)
    assert len(rows) == 8, output[-3000:]
    for name, kind, rms, _, peak, _, samples in rows:
        assert int(samples) > 400, f'{name}: only {samples} samples compared'
        if kind == 'pitch':
            assert float(rms) < PITCH_RMS_DEG and float(peak) < PITCH_MAX_DEG, name
        else:
            assert float(rms) < LENGTH_RMS_MM and float(peak) < LENGTH_MAX_MM, name


def test_the_trial_is_in_a_complete_bag(trial):
    _, output, bag, _ = trial
    assert bag is not None and os.path.exists(os.path.join(bag, 'metadata.yaml')), output
    with open_bag(bag) as reader:
        topics = reader.topics()
        for topic in ('/joint_targets', '/cable_lengths', '/motor_goals', '/motor_states',
                      '/joint_states', '/gait_phase', '/diagnostics'):
            assert topics[topic].message_count > 0, topic
        assert not reader.truncated
        snapshots = [name for name in reader.metadata() if name.startswith('parameters:')]
        assert '/gait_generator' in ' '.join(snapshots)
        assert '/dynamixel_bridge' in ' '.join(snapshots)


def test_ctrl_c_in_a_terminal_ends_cleanly_with_one_true_line(tmp_path):
    # A terminal's Ctrl-C signals the whole foreground process group: bringup and, before the
    # fix, the virtual bus too, which then died before the bridge could turn torque off
    # ("interrupted: torque off, bag closed" followed by "torque off not confirmed ... port
    # lost"). The bus now runs in a session of its own and stops after the bridge.
    process = bringup(tmp_path, '--cycles', '5', start_new_session=True)
    deadline = time.monotonic() + scaled(60)
    lines = []
    for line in process.stdout:  # wait until the gait walks
        lines.append(line)
        if line.startswith('walking') or time.monotonic() > deadline:
            break
    time.sleep(2.0)
    os.killpg(process.pid, signal.SIGINT)  # what the terminal does
    rest, _ = process.communicate(timeout=scaled(30))
    output = ''.join(lines) + rest
    assert process.returncode == 130, output[-3000:]
    assert 'torque off on every servo' in output  # the bridge's close() ran, and confirmed
    assert 'not confirmed' not in output and '[ERROR]' not in output, output[-3000:]
    interrupted = [line for line in output.splitlines() if line.startswith('interrupted')]
    bags = list((tmp_path / 'bags').iterdir())
    # one line, in the bridge's words (its reply to torque off), and the bag that was closed
    assert len(interrupted) == 1, output[-3000:]
    assert interrupted[0].startswith('interrupted by SIGINT: torque off'), interrupted
    assert interrupted[0].endswith(f'; bag closed: {bags[0]}'), interrupted
    assert len(bags) == 1 and (bags[0] / 'metadata.yaml').exists()
