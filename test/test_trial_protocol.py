"""
``bringup --protocol``: a whole protocol on the full stack (virtual bus), one bag per trial.

A real, short protocol (two or three phases x one trial x one cycle at 0.15 Hz) runs through
the gait, the kinematics, the bridge and the paced virtual servos, with a test pose publisher
walking at 0.05 m/s. Each trial's bag must hold its metadata and the gait parameters, and
``analyze`` must read back the parameters the gait actually ran. A SIGINT in the middle of
the second trial, then ``--resume``, must repeat only that trial.
"""

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

from periwave_ros.core import analysis
from periwave_ros.core.bag import open_bag, parameter_timeline
import pytest
import yaml

sys.path.insert(0, os.path.dirname(__file__))
from harness import package_env, scaled  # noqa: E402,I100

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPEED = 0.05  # m/s, the test pose publisher
FREQUENCY = 0.15


def protocol_file(tmp_path, phis):
    body = {'name': 'brisk', 'experiment': 'phase_sweep', 'cycles': 1, 'repeats': 1,
            'fixed': {'a_vert_deg': 35.0, 'delta_l': 0.01, 'frequency': FREQUENCY,
                      'ramp_time': 2.0},
            'grid': {'phi': phis}}
    path = tmp_path / 'brisk.yaml'
    path.write_text(yaml.safe_dump({'protocol': body}))
    return path


@pytest.fixture
def pose_source(tmp_path):
    process = subprocess.Popen([sys.executable, os.path.join(ROOT, 'test', 'pose_publisher.py'),
                                str(SPEED)], cwd=tmp_path, env=package_env())
    yield process
    process.terminate()
    process.wait(timeout=scaled(10))


def bringup(tmp_path, protocol, *extra):
    home = tmp_path / 'home'
    home.mkdir(exist_ok=True)
    command = [sys.executable, '-m', 'periwave_ros.bringup', '--protocol', str(protocol),
               '--auto', '--bag-dir', str(tmp_path / 'bags')] + list(extra) + [
               # patient, as test_dynamixel_bridge's rig: on this shared 2-core machine (load
               # 10-12 with the other test runs) the bridge's process is starved for 0.3-0.5 s
               # now and then, which the default servo_lost_timeout (0.3 s) reports as lost
               # servos. This test is about the protocol's bags, not the bridge's timing.
               '--ros-args', '-p', 'servo_lost_timeout:=2.0', '-p', 'packet_timeout_margin:=0.05']
    return subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=package_env(HOME=str(home)))


class Output:
    """Collect the output lines of a process in a thread."""

    def __init__(self, process):
        self.lines = []
        self.thread = threading.Thread(target=self._read, args=(process,), daemon=True)
        self.thread.start()

    def _read(self, process):
        for line in process.stdout:
            self.lines.append(line.rstrip('\n'))

    def wait(self, text, timeout):
        deadline = time.monotonic() + scaled(timeout)
        while time.monotonic() < deadline:
            if any(text in line for line in self.lines):
                return
            time.sleep(0.05)
        raise AssertionError(f'no {text!r} within {timeout} s:\n' + self.text[-4000:])

    @property
    def text(self):
        return '\n'.join(self.lines)


def records(folder):
    out = []
    for bag in sorted(folder.iterdir()):
        with open_bag(bag) as reader:
            out.append((bag, reader.has_metadata_yaml, reader.metadata().get('trial', {})))
    return out


def run_to_end(process, timeout=240.0):
    """Read a bringup to its end; fail unless it exits 0; return its Output."""
    out = Output(process)
    status = process.wait(timeout=scaled(timeout))
    out.thread.join(timeout=5)
    assert status == 0, out.text[-4000:]
    return out


def test_bringup_protocol_one_bag_per_trial_and_analyze_reads_what_ran(tmp_path, pose_source):
    out = run_to_end(bringup(tmp_path, protocol_file(tmp_path, ['pi', '3*pi/2'])))
    assert 'session done: 2 completed, 0 aborted' in out.text
    bags = records(tmp_path / 'bags')
    assert len(bags) == 2
    for (bag, clean, record), phi in zip(bags, (math.pi, 3 * math.pi / 2)):
        assert clean, f'{bag} did not close cleanly'
        assert record['protocol'] == 'brisk' and record['status'] == 'completed'
        assert json.loads(record['setting']) == {'phi': pytest.approx(phi)}
        gait = {c.name: c.value for c in parameter_timeline(bag)
                if c.node == '/gait_generator' and c.source == 'snapshot'}
        assert gait['phi'] == pytest.approx(phi) and gait['frequency'] == FREQUENCY
    results = [analysis.analyze_bag(bag) for bag, _, _ in bags]
    for result, phi in zip(results, (math.pi, 3 * math.pi / 2)):
        assert not result.excluded, result.excluded
        assert result.params['phi'] == pytest.approx(phi)
        assert result.params['a_vert_deg'] == 35.0 and result.params['cycles'] == 1
        assert result.motion.cycles_counted == 1
        # the pose walks SPEED m/s: one cycle of 1/FREQUENCY s is SPEED/FREQUENCY m
        assert result.speed == pytest.approx(SPEED / FREQUENCY / 0.75, rel=0.05)
    out_dir = tmp_path / 'out'
    command = [sys.executable, '-m', 'periwave_ros.analyze', str(tmp_path / 'bags'), '--out',
               str(out_dir)]
    done = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True,
                          timeout=scaled(120), env=package_env())
    assert done.returncode == 0, done.stderr
    report = (out_dir / 'report.md').read_text()
    assert 'phi=3.142' in report and 'phi=4.712' in report and 'frequency=0.15' in report


def test_resume_after_sigint_repeats_only_the_interrupted_trial(tmp_path, pose_source):
    protocol = protocol_file(tmp_path, ['pi', '5*pi/4', '3*pi/2'])
    process = bringup(tmp_path, protocol)
    out = Output(process)
    try:
        out.wait('trial 1/3: completed', 180)
        out.wait('recording to', 60)  # trial 2's bag ...
        while sum('recording to' in line for line in out.lines) < 2:
            time.sleep(0.05)
        time.sleep(3.0)  # ... and the middle of its cycle
        process.send_signal(signal.SIGINT)
        status = process.wait(timeout=scaled(60))
    finally:
        if process.poll() is None:
            process.kill()
    out.thread.join(timeout=5)
    assert status == 130, out.text[-4000:]
    first = records(tmp_path / 'bags')
    assert [r['status'] for _, _, r in first] == ['completed', 'aborted'], out.text[-6000:]
    assert all(clean for _, clean, _ in first)
    assert 'interrupted' in first[1][2]['abort_reason']
    first_bag = first[0][0]
    mtime = (first_bag / 'metadata.yaml').stat().st_mtime

    out = run_to_end(bringup(tmp_path, protocol, '--resume'))
    assert 'resume: 1 of 3 trials already completed (1); 2 to run' in out.text
    final = records(tmp_path / 'bags')
    by_trial = {}
    for bag, clean, record in final:
        assert clean
        by_trial.setdefault(int(record['trial_index']), []).append(record['status'])
    assert by_trial == {1: ['completed'], 2: ['aborted', 'completed'], 3: ['completed']}
    assert (first_bag / 'metadata.yaml').stat().st_mtime == mtime  # trial 1 untouched
    results = [analysis.analyze_bag(bag) for bag, _, _ in final]
    assert sum(1 for r in results if not r.excluded) == 3
    assert [r.excluded for r in results if r.excluded] == [
        'aborted: interrupted (SIGINT/SIGTERM)']


def recorder_of(process):
    """Return the pid of the bag_recorder process that ``process`` (a bringup) started."""
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/cmdline', 'rb') as handle:
                argv = handle.read().decode(errors='replace').split('\0')
        except OSError:
            continue
        if '--recorder-child' in argv and str(process.pid) in argv:
            return int(entry)
    raise AssertionError(f'no recorder process of bringup {process.pid}')


def test_sigint_with_a_stalled_recorder_still_leaves_the_bag_aborted(tmp_path):
    """
    What a loaded machine does to the recorder, made certain: it answers nothing for 14 s.

    Ctrl-C in the middle of a trial: the session brings the gait to rest, then marks the bag
    aborted and closes it through the recorder, however late it answers (it gave up after 5 s
    and left the bag `running`); the shutdown after it is ordered (no InvalidHandle).
    """
    process = bringup(tmp_path, protocol_file(tmp_path, ['pi', '3*pi/2']))
    out = Output(process)
    try:
        out.wait('recording to', 180)
        out.wait('parameters set and read back', 30)
        time.sleep(1.0)
        recorder = recorder_of(process)
        os.kill(recorder, signal.SIGSTOP)
        try:
            process.send_signal(signal.SIGINT)
            time.sleep(14.0)
        finally:
            os.kill(recorder, signal.SIGCONT)
        status = process.wait(timeout=scaled(90))
    finally:
        if process.poll() is None:
            process.kill()
    out.thread.join(timeout=5)
    assert status == 130, out.text[-4000:]
    assert 'Traceback' not in out.text and 'InvalidHandle' not in out.text, out.text[-4000:]
    assert 'could not' not in out.text, out.text[-4000:]
    assert 'the bag of trial 1 is closed and marked aborted' in out.text, out.text[-4000:]
    bags = records(tmp_path / 'bags')
    assert [(clean, r['status'], r['trial_index']) for _, clean, r in bags] == [
        (True, 'aborted', '1')], out.text[-4000:]
    assert 'interrupted' in bags[0][2]['abort_reason']
