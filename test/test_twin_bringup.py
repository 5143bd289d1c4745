"""bringup --world flat: the whole stack walks the twin; the bag holds its pose; a speed."""

import math
import os
import re
import subprocess
import sys

import numpy as np
from periwave_ros.core import analysis
from periwave_ros.core.bag import open_bag
from periwave_ros.core.twin import offline
import pytest
from rosbags.rosbag2 import Reader
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# the legs of before issue 23 (fixed to the case) with today's converged contacts: a model
# whose speed does not hang on tenths of a millimetre of cord. The one-way legs turn 0.1 mm
# rms of cord noise into several times the speed (docs/twin.md, "Resolved: the twin in the
# loop"), so in the loop and offline they agree on the direction, not within 10 %.
RIGID_LEGS = {'leg_model': 'rigid', 'leg_upper_rake_deg': 0.0, 'leg_lower_rake_deg': 0.0,
              'leg_lower_tilt_deg': 15.0}


def test_bringup_walks_the_twin_and_agrees_with_the_offline_run(tmp_path):
    # the same setting and model in the loop (bringup: gait -> kinematics -> bridge ->
    # Protocol 2.0 -> the twin's axes, in real time; --twin-params) and offline (core gait,
    # kinematics and servo model, no ROS): speed over whole cycles within 10 %
    cycles = 2
    model = tmp_path / 'rigid_legs.yaml'
    model.write_text(yaml.safe_dump({'twin_params': RIGID_LEGS}))
    bags = tmp_path / 'bags'
    done = subprocess.run(
        [sys.executable, '-m', 'periwave_ros.bringup', '--world', 'flat', '--cycles',
         str(cycles), '--twin-params', str(model), '--bag-dir', str(bags)], cwd=ROOT,
        capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    speed = re.search(r'/mocap/pose: the body moved ([-+.0-9]+) m .*: ([-+.0-9]+) BL/cyc',
                      done.stdout)
    assert speed, done.stdout[-2000:]
    bags = [p for p in bags.iterdir() if p.is_dir()]
    assert len(bags) == 1
    with Reader(bags[0]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics.get('/mocap/pose') == 'geometry_msgs/msg/PoseStamped'
        count = sum(1 for c in reader.connections if c.topic == '/mocap/pose'
                    for _ in reader.messages(connections=[c]))
    assert count > 100 * cycles / 0.15  # 100 Hz over the cycles (and the ramps)
    in_loop = analysis.analyze_bag(bags[0])
    assert not in_loop.excluded and in_loop.motion.cycles_counted == cycles
    setting = offline.default_setting()
    setting.update(cycles=cycles, a_vert_deg=35.0, phi=3 * math.pi / 2, delta_l=0.01,
                   frequency=0.15, ramp_time=2.0, **RIGID_LEGS)  # bringup's defaults
    row = offline.run_setting(setting)
    bounds = row['cycle_boundaries'][:cycles + 1]
    heading = np.array([math.cos(row['start_heading']), math.sin(row['start_heading'])])
    along = np.array([[x, y] for _, x, y in bounds]) @ heading
    offline_speed = (along[-1] - along[0]) / cycles / row['body_length_m']
    assert abs(offline_speed) > 0.02  # a gait that moves, or the ratio means nothing
    assert in_loop.speed == pytest.approx(offline_speed, rel=0.10), (in_loop.speed,
                                                                     offline_speed)


def test_a_protocol_on_the_twin_places_the_robot_and_takes_its_outcome_from_twin_climbed(
        tmp_path):
    # two climbing trials on flat ground: nothing to climb, so each outcome is 'failure',
    # read from twin/climbed with stdin closed (a prompt would wait until the timeout); the
    # twin is put back at the start before each trial, so both bags start at the same place
    protocol = tmp_path / 'twin_climb.yaml'
    protocol.write_text(yaml.safe_dump({'protocol': {
        'name': 'twin_climb', 'experiment': 'climbing', 'cycles': 1, 'repeats': 2,
        'outcome': 'success_failure', 'outcome_question': 'Climbed?',
        'fixed': {'a_vert_deg': 35.0, 'delta_l': 0.01, 'phi': '3*pi/2', 'frequency': 0.15,
                  'ramp_time': 2.0}}}))
    done = subprocess.run(
        [sys.executable, '-m', 'periwave_ros.bringup', '--protocol', str(protocol), '--auto',
         '--world', 'flat', '--bag-dir', str(tmp_path / 'bags'), '--ros-args',
         '-p', 'servo_lost_timeout:=2.0', '-p', 'packet_timeout_margin:=0.05'],
        cwd=ROOT, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL,
        env=dict(os.environ, HOME=str(tmp_path)))
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-4000:]
    assert 'session done: 2 completed, 0 aborted' in out, out[-4000:]
    assert out.count('twin: the robot is back at the start') == 2, out[-4000:]
    assert out.count('outcome from twin/climbed: failure') == 2, out[-4000:]
    bags = sorted(p for p in (tmp_path / 'bags').iterdir() if p.is_dir())
    assert len(bags) == 2
    starts = []
    for bag in bags:
        with open_bag(bag) as reader:
            assert reader.metadata()['trial']['outcome'] == 'failure'
        result = analysis.analyze_bag(bag)
        assert not result.excluded, result.excluded
        assert result.speed is not None and math.isfinite(result.speed)
        with open_bag(bag) as reader:
            _, first = next(iter(reader.decoded_messages(['/mocap/pose'])))
        starts.append((first.pose.position.x, first.pose.position.y))
    # the first trial walked the robot away; the reset brought it back for the second
    assert abs(starts[0][0] - starts[1][0]) < 0.01 and abs(starts[0][1] - starts[1][1]) < 0.01


@pytest.mark.parametrize('args, said', [
    (['--twin-params', 'MODEL'], '--twin-params MODEL: only with --world'),
    (['--world', 'flat', '--twin-params', 'MISSING'], '--twin-params: MISSING'),
    (['--world', 'flat', '--twin-params', 'BAD'], 'leg_model = 3: expected a word'),
])
def test_twin_params_are_checked_before_anything_starts(args, said, tmp_path):
    (tmp_path / 'MODEL').write_text(yaml.safe_dump({'twin_params': RIGID_LEGS}))
    (tmp_path / 'BAD').write_text(yaml.safe_dump({'twin_params': {'leg_model': 3}}))
    done = subprocess.run([sys.executable, '-m', 'periwave_ros.bringup', *args,
                           '--bag-dir', str(tmp_path / 'bags')],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, PYTHONPATH=os.pathsep.join(
                              [ROOT] + os.environ.get('PYTHONPATH', '').split(os.pathsep))))
    assert done.returncode == 2, done.stdout[-2000:] + done.stderr[-2000:]
    assert said in done.stderr and 'Traceback' not in done.stderr, done.stderr
    assert not (tmp_path / 'bags').exists()
