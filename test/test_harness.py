"""The test harness itself: its timeouts scale with PERIWAVE_TEST_TIMEOUT_SCALE."""

import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))

# each harness wait times out once, 0.2 s unscaled; the child prints how long each took
CHILD = """
import signal, subprocess, sys, time
sys.path.insert(0, sys.argv[1])
import harness
import rclpy
from rclpy.context import Context


def timed(call):
    start = time.monotonic()
    try:
        call()
    except (AssertionError, subprocess.TimeoutExpired) as error:
        print(f'{time.monotonic() - start:.3f} {error}', flush=True)


timed(lambda: harness.wait_for(lambda: False, 0.2, 'nothing'))
context = Context()
rclpy.init(context=context)
rig = harness.Harness(context)
timed(lambda: rig.spin_until(lambda: False, 0.2, 'nothing'))
rig.close()
rclpy.try_shutdown(context=context)
# a child that ignores Ctrl-C: interrupt_when waits exit_timeout for it to end
deaf = subprocess.Popen([sys.executable, '-c', 'import signal, time; '
                         'signal.signal(signal.SIGINT, signal.SIG_IGN); print(1, flush=True); '
                         'time.sleep(30)'], stdout=subprocess.PIPE, text=True)
deaf.stdout.readline()
timed(lambda: harness.interrupt_when(deaf, lambda: True, 5.0, 'start', exit_timeout=0.2))
"""


def run_child(scale):
    env = dict(os.environ, PERIWAVE_TEST_TIMEOUT_SCALE=scale)
    return subprocess.run([sys.executable, '-c', CHILD, HERE], capture_output=True, text=True,
                          env=env, timeout=60)


def test_every_harness_timeout_is_multiplied_by_the_documented_factor():
    done = run_child('4')
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert len(lines) == 3, done.stdout + done.stderr
    waited = [float(line.split()[0]) for line in lines]
    # wait_for, spin_until and interrupt_when's exit wait each gave 0.2 s x 4, not 0.2 s
    assert all(w >= 0.8 for w in waited), lines
    assert 'timed out after 0.8 s (0.2 s x PERIWAVE_TEST_TIMEOUT_SCALE 4)' in lines[0]
    assert 'timed out after 0.8 s (0.2 s x PERIWAVE_TEST_TIMEOUT_SCALE 4)' in lines[1]
    assert 'timed out after 0.8 seconds' in lines[2]


def test_a_bad_factor_stops_the_run_with_one_line(tmp_path):
    env = dict(os.environ, PERIWAVE_TEST_TIMEOUT_SCALE='fast')
    done = subprocess.run([sys.executable, '-m', 'pytest', '-p', 'no:cacheprovider', '--co',
                           '-q', os.path.join(HERE, 'test_harness.py')], capture_output=True,
                          text=True, env=env, timeout=120, cwd=tmp_path)
    assert done.returncode == 4, done.stdout + done.stderr  # pytest's usage error
    assert "PERIWAVE_TEST_TIMEOUT_SCALE = 'fast': must be a finite number above 0" in \
        done.stderr, done.stderr
