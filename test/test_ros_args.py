"""
``--ros-args`` that rcl refuses: every executable ends with one line and status 2 (issue 20.4).

``-p name:=''`` typed in bash reaches the program as ``-p name:=``, which rcl cannot parse;
the line says how to give an empty string (``-p name:='""'``), and that form is checked to
give one. The README's bag_player commands are run through bash as typed.
"""

from pathlib import Path
import re
import subprocess
import sys

from harness import subprocess_env
import pytest

REPO = Path(__file__).resolve().parents[1]

# one executable of every kind of main: a node spun (gait, kinematics, markers), a node with
# its own run and error rules (player, recorder), start-up errors and no name of its own
# (bridge), a node in a child process (twin)
EXECUTABLES = ['gait_generator', 'robot_markers', 'bag_player', 'bag_recorder',
               'dynamixel_bridge', 'twin']


def run(module, *args, timeout=60):
    return subprocess.run([sys.executable, '-m', f'periwave_ros.{module}', *args],
                          env=subprocess_env(), capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


@pytest.mark.parametrize('executable', EXECUTABLES)
def test_an_empty_parameter_value_is_one_line_and_status_2(executable):
    # what bash passes for: -p trial_id:=''
    result = run(executable, '--ros-args', '-p', 'trial_id:=')
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert result.returncode == 2, lines
    assert len(lines) == 1, lines
    assert lines[0].startswith(f'{executable}: bad --ros-args:'), lines
    assert "'-p trial_id:='" in lines[0] and """-p trial_id:='""'""" in lines[0], lines


@pytest.mark.parametrize('executable, before', [
    ('trial_runner', ['smoke']),   # the plan is printed first: the refusal is the last line
    ('bringup', ['--cycles', '1']),
])
def test_the_trial_executables_refuse_an_empty_value_in_one_line_too(executable, before,
                                                                     tmp_path):
    result = subprocess.run(
        [sys.executable, '-m', f'periwave_ros.{executable}', *before,
         '--ros-args', '-p', 'trial_id:='],
        env=subprocess_env(), capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert result.returncode == 2, result.stdout + result.stderr
    assert 'Traceback' not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert 'bad --ros-args:' in lines[0] and """-p trial_id:='""'""" in lines[0], lines


@pytest.mark.parametrize('args, said', [
    (['-p', 'rate'], "'-p rate'"),
    (['--params-file', '/nonexistent/p.yaml'], 'Error opening YAML file'),
    (['--no-such-flag'], "unknown --ros-args ['--no-such-flag']"),
])
def test_other_refused_ros_args_are_one_line_too(args, said):
    result = run('bag_player', '--ros-args', *args)
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, lines
    assert said in lines[0] and ' at /' not in lines[0], lines  # no rcl source locations


def test_the_suggested_empty_value_is_an_empty_string():
    """In bash -p topic_prefix:='""' reaches rcl as topic_prefix:="", the empty string."""
    code = ('import sys, rclpy\n'
            'from periwave_ros.ros_main import init_ros\n'
            'from rclpy.node import Node\n'
            'init_ros(sys.argv)\n'
            "node = Node('probe', automatically_declare_parameters_from_overrides=True)\n"
            "print(repr(node.get_parameter('topic_prefix').value))\n")
    result = subprocess.run(
        ['bash', '-c', f"{sys.executable} -c \"$0\" --ros-args -p topic_prefix:='\"\"'", code],
        env=subprocess_env(), capture_output=True, text=True, timeout=60, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "''", result.stdout


def test_no_doc_gives_an_empty_value_that_bash_makes_unparsable():
    """No README or msg_docs command has -p name:='' (bash hands rcl -p name:=)."""
    bad = re.compile(r""":=(''|"")(\s|$|`)""")
    found = []
    for path in [REPO / 'README.md', *sorted((REPO / 'msg_docs').glob('*.md'))]:
        for number, line in enumerate(path.read_text(encoding='utf-8').splitlines(), 1):
            if bad.search(line):
                found.append(f'{path.name}:{number}: {line.strip()}')
    assert found == []


def test_the_readme_bag_player_commands_work_as_typed_in_bash(tmp_path):
    """Every `ros2 run periwave_ros bag_player` line of the README, run through bash."""
    from periwave_ros.core.bag.writer import BagWriter
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    bag = tmp_path / 'bag'
    writer = BagWriter(bag)
    writer.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
    for index in range(3):
        writer.write('/joint_states', serialize_message(JointState()), 10**18 + index * 10**7)
    writer.close()
    lines = [line.split('  #')[0] for line in
             (REPO / 'README.md').read_text(encoding='utf-8').splitlines()
             if line.startswith('ros2 run periwave_ros bag_player ')]
    assert len(lines) >= 3, lines
    for line in lines:
        command = line.replace('ros2 run periwave_ros bag_player', '"$PLAYER" -m '
                               'periwave_ros.bag_player').replace('bags/rosbag2_...', str(bag))
        command += ' -p wait_for_subscribers_timeout:=0.0 -p discovery_time:=0.0'
        result = subprocess.run(['bash', '-c', command], capture_output=True, text=True,
                                timeout=60, cwd=REPO,
                                env=dict(subprocess_env(), PLAYER=sys.executable))
        output = result.stdout + result.stderr
        assert result.returncode == 0, (line, output)
        assert 'playback finished (3 messages)' in output, (line, output)
