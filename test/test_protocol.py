"""Protocols as files: the shipped ones expand to the paper's trials, bad ones are refused."""

import math
import os
import shutil
import subprocess
import sys

from periwave_ros.core import protocol as proto
import pytest
import yaml

sys.path.insert(0, os.path.dirname(__file__))
from harness import Harness, package_env, scaled  # noqa: E402,I100

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED = os.path.join(ROOT, 'params', 'protocols')


# (file, trials, settings, repeats, cycles): the counts of the paper's section III
@pytest.mark.parametrize('name, trials, settings, repeats, cycles', [
    ('phase_sweep', 24, 8, 3, 3),        # phi 0..7pi/4 by pi/4, 3 trials x 3 cycles
    ('amplitude_sweep', 42, 14, 3, 3),   # A_vert 10..70 by 10, delta_l 1 cm and 0
    ('climbing', 100, 10, 10, 5),        # 10 trials per (A_vert, delta_l), within 5 cycles
    ('traversal', 24, 8, 3, 10),         # A_vert 35..80 by 15, delta_l 1 cm and 0, 10 cycles
    ('smoke', 2, 2, 1, 1),
])
def test_shipped_protocol_expands_to_the_paper_trial_count(name, trials, settings, repeats,
                                                           cycles):
    protocol = proto.load(os.path.join(SHIPPED, f'{name}.yaml'))
    plan = protocol.trials()
    assert len(plan) == trials
    assert len(protocol.settings) == settings and protocol.repeats == repeats
    assert all(t.gait_values['cycles'] == cycles for t in plan)
    assert [t.index for t in plan] == list(range(1, trials + 1))
    per_setting = {}
    for trial in plan:
        per_setting.setdefault(trial.setting, []).append(trial.repeat)
    assert all(sorted(r) == list(range(1, repeats + 1)) for r in per_setting.values())
    assert len({protocol.trial_id(t) for t in plan}) == trials  # every bag name differs


def test_phase_sweep_has_the_paper_phases_and_fixed_values():
    protocol = proto.load(os.path.join(SHIPPED, 'phase_sweep.yaml'))
    phis = sorted({dict(t.setting)['phi'] for t in protocol.trials()})
    assert phis == pytest.approx([i * math.pi / 4 for i in range(8)])
    gait = protocol.trials()[0].gait_values
    assert gait['a_vert_deg'] == 35.0 and gait['delta_l'] == 0.01 and gait['k'] == 1.0
    assert gait['frequency'] == pytest.approx(1 / (4 * math.pi ** 2))
    assert protocol.body_length == 0.75


def test_grid_values_and_order():
    protocol = proto.load(os.path.join(SHIPPED, 'traversal.yaml'))
    settings = [dict(s) for s in protocol.settings]
    assert sorted({s['a_vert_deg'] for s in settings}) == [35.0, 50.0, 65.0, 80.0]
    # delta_l is the outer loop: every two-DoF trial before the pitch-only ones
    first_zero = next(t.index for t in protocol.trials() if dict(t.setting)['delta_l'] == 0.0)
    assert first_zero == 13


def write(tmp_path, body):
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump({'protocol': body}))
    return path


BASE = {'name': 'p', 'cycles': 2, 'fixed': {'a_vert_deg': 35.0}, 'grid': {'phi': [0.0, 1.0]}}


# (change to BASE, key named, text in the message)
@pytest.mark.parametrize('change, key, text', [
    ({'colour': 'red'}, 'protocol.colour', 'unknown key'),                   # unknown top key
    ({'fixed': {'a_vert_deg': 95.0}}, 'protocol.fixed.a_vert_deg', 'above the maximum 90 deg'),
    ({'grid': {'phi': [0.0, 7.0]}}, 'protocol.grid.phi[1]', 'above the maximum 6.28319 rad'),
    ({'grid': {'delta_l': {'from': 0, 'to': 0.1, 'step': 0.05}}},
     'protocol.grid.delta_l[2]', 'above the maximum 0.05 m'),
    ({'fixed': {'wobble': 1.0}}, 'protocol.fixed.wobble', 'unknown gait parameter'),
    ({'fixed': {'num_joints': 5}}, 'protocol.fixed.num_joints', 'read-only'),
    ({'fixed': {'cycles': 5}}, 'protocol.fixed.cycles', 'protocol.cycles'),
    ({'cycles': 0}, 'protocol.cycles', 'outside [1, 1000]'),
    ({'body_length': -1.0}, 'protocol.body_length', 'outside (0, 10]'),
    ({'order': 'random'}, 'protocol.order', 'grouped, interleaved, shuffled'),
    ({'outcome': 'maybe'}, 'protocol.outcome', 'none, success_failure'),
    ({'grid': {'phi': []}}, 'protocol.grid.phi', 'empty list'),
    ({'grid': {'phi': 'pie'}}, 'protocol.grid.phi', 'expected a list'),
    ({'fixed': {'phi': 'two pi'}}, 'protocol.fixed.phi', 'arithmetic on pi'),
    ({'fixed': {'phi': 1.0}}, 'protocol.grid.phi', 'also given in protocol.fixed'),
    ({'name': 'bad name!'}, 'protocol.name', 'letters, digits'),
    # the wave itself: 0.5 Hz at 35 deg asks the pulleys for more than the servos give
    ({'fixed': {'a_vert_deg': 35.0, 'frequency': 0.5}}, 'protocol.grid setting phi=0',
     'max_pulley_speed'),
])
def test_bad_protocol_is_refused_naming_key_value_and_bound(tmp_path, change, key, text):
    body = dict(BASE)
    body.update(change)
    with pytest.raises(proto.ProtocolError) as caught:
        proto.load(write(tmp_path, body))
    message = str(caught.value)
    assert key in message and text in message, message
    assert str(tmp_path / 'p.yaml') in message


def test_missing_required_key_and_wrong_top_level(tmp_path):
    with pytest.raises(proto.ProtocolError, match='protocol.cycles = None: missing'):
        proto.load(write(tmp_path, {'name': 'p'}))
    path = tmp_path / 'q.yaml'
    path.write_text('name: p\ncycles: 1\n')
    with pytest.raises(proto.ProtocolError, match='exactly one key, "protocol"'):
        proto.load(path)


@pytest.mark.parametrize('text, value', [
    ('3*pi/2', 1.5 * math.pi), ('3pi/2', 1.5 * math.pi), ('pi', math.pi), ('-0.5', -0.5),
    ('1/(4*pi**2)', 1 / (4 * math.pi ** 2)), (2, 2)])
def test_numbers_as_arithmetic_on_pi(text, value):
    assert proto.parse_number('x', text) == pytest.approx(value)


@pytest.mark.parametrize('text', ['__import__("os")', 'pi.real', 'x', '[1]', '1/0'])
def test_only_arithmetic_is_evaluated(text):
    with pytest.raises(proto.ProtocolError):
        proto.parse_number('x', text)


def test_shuffled_order_is_repeatable_by_seed(tmp_path):
    body = dict(BASE, repeats=3, order='shuffled', seed=4)
    first = [(t.setting, t.repeat) for t in proto.load(write(tmp_path, body)).trials()]
    again = [(t.setting, t.repeat) for t in proto.load(write(tmp_path, body)).trials()]
    other = [(t.setting, t.repeat) for t in proto.load(write(tmp_path, dict(body, seed=5)))
             .trials()]
    assert first == again and sorted(first) == sorted(other) and first != other


def test_resume_counts_only_clean_completed_trials_of_the_same_plan(tmp_path):
    protocol = proto.load(os.path.join(SHIPPED, 'climbing.yaml'))
    plan = protocol.trials()

    def record(trial, **changes):
        entries = proto.trial_metadata(protocol, trial, status='completed', outcome='success')
        entries.update(changes, bag=f'bag{trial.index}')
        return entries

    records = [record(plan[0]), record(plan[1], status='aborted'),
               record(plan[2], outcome=''), record(plan[3], params_hash='0' * 12),
               record(plan[4], protocol='other'), record(plan[5], outcome='failure')]
    assert proto.completed_trials(records, protocol) == {1: 'bag1', 6: 'bag6'}


def run_check(*args, cwd, env=None):
    """Run ``trial_runner --check ARGS`` from ``cwd`` (a temporary directory)."""
    return subprocess.run([sys.executable, '-m', 'periwave_ros.trial_runner', '--check',
                           *args], capture_output=True, text=True, timeout=scaled(60), cwd=cwd,
                          env=env or package_env())


def test_check_prints_the_plan(tmp_path):
    result = run_check('phase_sweep', cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert '8 settings x 3 repeats = 24 trials of 3 cycles' in result.stdout
    assert 'expected duration 50 min 58 s' in result.stdout  # 24 x (3 x 39.48 s + 4 s + 5 s)


def test_check_refuses_a_bad_file_with_status_2(tmp_path):
    result = run_check(str(write(tmp_path, dict(BASE, fixed={'a_vert_deg': 95.0}))),
                       cwd=tmp_path)
    assert result.returncode == 2
    assert 'protocol.fixed.a_vert_deg = 95.0: above the maximum 90 deg' in result.stderr


def test_check_moves_nothing(tmp_path):
    """--check beside a running gait_generator: nothing moves, nothing is written."""
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import String
    from periwave_ros.qos import LATCHED

    # the check runs in a directory and a home of its own: whatever the checkout holds (the
    # bags/ that run_main.sh writes) is neither looked at nor changed
    cwd, home = tmp_path / 'cwd', tmp_path / 'home'
    cwd.mkdir()
    home.mkdir()
    gait = subprocess.Popen([sys.executable, '-m', 'periwave_ros.gait_generator'],
                            cwd=tmp_path, env=package_env(HOME=str(home)))
    context = Context()
    rclpy.init(context=context)
    harness = Harness(context)
    try:
        states = harness.collect(String, 'gait_state', qos=LATCHED)
        harness.spin_until(lambda: states, 30, 'gait_state')
        before = harness.get_params('gait_generator', 'phi', 'a_vert_deg', 'cycles')
        home_before = sorted(p.relative_to(home) for p in home.rglob('*'))
        result = run_check('smoke', cwd=cwd, env=package_env(HOME=str(home)))
        assert result.returncode == 0, result.stderr
        harness.spin_for(1.0)
        assert [s.data for s in states] == ['stopped']
        assert harness.get_params('gait_generator', 'phi', 'a_vert_deg', 'cycles') == before
        assert list(cwd.iterdir()) == []  # no bags/, nothing at all
        # nothing under its home either (the gait_generator's ROS log is there from before)
        assert sorted(p.relative_to(home) for p in home.rglob('*')) == home_before
    finally:
        harness.close()
        rclpy.try_shutdown(context=context)
        gait.terminate()
        gait.wait(timeout=scaled(10))


def test_progress_counts_trials_and_learns_the_eta():
    protocol = proto.load(os.path.join(SHIPPED, 'smoke.yaml'))  # 2 trials, two 2 s ramps each
    plan = protocol.trials()
    now = [100.0]
    lines = []
    progress = proto.Progress(protocol, [t.index for t in plan], lines.append,
                              clock=lambda: now[0], wall=lambda: 0.0)
    assert progress.eta_seconds() == pytest.approx(2 * (1 / 0.15 + 2 * 2.0))
    progress.begin(plan[0])
    assert lines[-1].startswith('[------------------------] 0/2 trials done (0%)')
    now[0] += 2 * (1 / 0.15 + 2 * 2.0)  # the first trial took twice as long as expected
    progress.end(plan[0], 'completed')
    assert progress.eta_seconds() == pytest.approx(2 * (1 / 0.15 + 2 * 2.0))
    progress.begin(plan[1])
    assert '1/2 trials done (50%)' in lines[-1] and 'trial 2/2: phi=4.712' in lines[-1]


def test_resumed_progress_counts_the_skipped_trials_as_done():
    protocol = proto.load(os.path.join(SHIPPED, 'phase_sweep.yaml'))
    plan = protocol.trials()
    lines = []
    progress = proto.Progress(protocol, [t.index for t in plan[16:]], lines.append)
    progress.begin(plan[16])
    assert '16/24 trials done (67%)' in lines[-1]


def test_a_shipped_name_is_found_in_the_source_tree_and_in_an_install(tmp_path, monkeypatch):
    # the shipped folder of the package imported: the source tree's, or an install's share
    found = proto.find_protocol('climbing')
    assert found.parent in proto.protocol_dirs(), found
    assert found.read_text() == open(os.path.join(SHIPPED, 'climbing.yaml')).read()
    installed = tmp_path / 'share' / 'periwave_ros' / 'params' / 'protocols'
    installed.mkdir(parents=True)
    (installed / 'lab_only.yaml').write_text('protocol: {name: lab_only, cycles: 1}\n')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    assert proto.find_protocol('lab_only') == installed / 'lab_only.yaml'
    with pytest.raises(proto.ProtocolError, match='nor a shipped protocol'):
        proto.find_protocol('no_such_protocol')


def test_setup_installs_the_protocols():
    text = open(os.path.join(ROOT, 'setup.py')).read()
    assert "('share/' + PACKAGE + '/params/protocols', glob('params/protocols/*.yaml'))" in text


def test_the_tests_pass_in_a_checkout_that_holds_bags_and_a_smoke_folder(tmp_path):
    """
    What the README's main command (bags/) or a user (a smoke/ folder) leaves in the checkout.

    The checks of this file that run trial_runner run again in a copy of the tests whose root
    holds both: they must pass there as here (they look only under their temporary dirs).
    """
    clone = tmp_path / 'clone'
    shutil.copytree(os.path.dirname(os.path.abspath(__file__)), clone / 'test',
                    ignore=shutil.ignore_patterns('__pycache__'))
    shutil.copytree(SHIPPED, clone / 'params' / 'protocols')
    (clone / 'bags' / 'rosbag2_2026_01_01-00_00_00').mkdir(parents=True)
    (clone / 'smoke').mkdir()
    done = subprocess.run(
        [sys.executable, '-m', 'pytest', '-p', 'no:cacheprovider', '-q', '-x',
         str(clone / 'test' / 'test_protocol.py'), '-k',
         'check_moves_nothing or check_prints_the_plan or check_refuses'],
        capture_output=True, text=True, timeout=scaled(180), cwd=clone, env=package_env())
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert '3 passed' in done.stdout, done.stdout[-2000:]


def _laughs():
    lines = ['protocol:', '  name: p', '  cycles: 1', '  notes: &l0 [lol, lol, lol, lol, lol]']
    lines += [f'  n{i}: &l{i} [*l{i - 1}, *l{i - 1}, *l{i - 1}, *l{i - 1}, *l{i - 1}]'
              for i in range(1, 12)]  # 5**12 strings once expanded
    return '\n'.join(lines) + '\n'


HEAD = 'protocol:\n  name: p\n  cycles: 1\n'
# (file name, content, what the one line must say): each hung, crashed or said 6.8 KB before
HOSTILE = [
    ('power.yaml', HEAD + '  grid:\n    phi: [9**9**9]\n', 'protocol.grid.phi[0]'),
    ('laughs.yaml', _laughs(), 'aliases are not accepted'),
    ('latin1.yaml', HEAD.encode() + b'  description: caf\xe9\n', 'not UTF-8 text'),
    ('deep.yaml', HEAD + '  notes: ' + '[' * 5000 + ']' * 5000 + '\n', 'nest'),
    ('minus.yaml', HEAD + '  fixed: {phi: "' + '-' * 200000 + '1"}\n', 'protocol.fixed.phi'),
    ('grid.yaml', HEAD + '  grid:\n    phi: {from: 0, to: 6.28, step: 0.01}\n'
     '    a_vert_deg: {from: 30, to: 90, step: 0.1}\n', '629 x 601 = 378029 settings'),
    ('both.yaml', HEAD + '  fixed: {phi: 1.0}\n  grid:\n    phi: ['
     + ', '.join(f'{i / 1000:.3f}' for i in range(700)) + ']\n',
     'protocol.grid.phi: phi is also given in protocol.fixed'),
    ('digits.yaml', HEAD + '  fixed: {phi: ' + '9' * 5000 + '}\n', 'not a valid value'),
    ('big.yaml', HEAD + '  notes: "' + 'x' * 300000 + '"\n', 'above the maximum 262144'),
]


# every file through trial_runner; bringup loads with the same loader, so four of them there
THROUGH_BRINGUP = ('power.yaml', 'laughs.yaml', 'deep.yaml', 'grid.yaml')
CASES = [('trial_runner',) + h for h in HOSTILE] + [
    ('bringup',) + h for h in HOSTILE if h[0] in THROUGH_BRINGUP]


@pytest.mark.parametrize('executable, name, content, text', CASES,
                         ids=[f'{c[0]}-{c[1]}' for c in CASES])
def test_a_hostile_protocol_is_one_line_and_status_2(tmp_path, executable, name,
                                                     content, text):
    """``trial_runner FILE --check`` and ``bringup --protocol FILE``: refused at once."""
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    command = ([executable, str(path), '--check'] if executable == 'trial_runner' else
               [executable, '--protocol', str(path), '--auto'])
    # a hang or a 2.8 GB expansion fails here, at the timeout, instead of taking the machine
    result = subprocess.run([sys.executable, '-m', f'periwave_ros.{command[0]}'] + command[1:],
                            capture_output=True, text=True, timeout=scaled(30), cwd=tmp_path,
                            env=package_env())
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and len(lines[0]) < 300, result.stderr[-3000:]
    assert str(path) in lines[0] and text in lines[0], lines[0]
    assert 'Traceback' not in result.stderr and result.stdout == ''


def test_a_shipped_name_and_a_path_are_told_apart(tmp_path):
    """A folder named smoke/ here (bags of a smoke run) is not in the way of the shipped one."""
    (tmp_path / 'smoke').mkdir()
    by_name = run_check('smoke', cwd=tmp_path)
    assert by_name.returncode == 0, by_name.stderr
    shipped = os.path.join('params', 'protocols', 'smoke.yaml')
    assert by_name.stdout.startswith('protocol smoke (phase_sweep) from ') and \
        by_name.stdout.splitlines()[0].endswith(shipped), by_name.stdout
    for given, text in (('./smoke', './smoke: is a directory, not a protocol file (the shipped '
                         'protocol smoke is given by its name alone: smoke)'),
                        ('smoke.yaml', 'smoke.yaml: cannot read it: No such file or directory '
                         '(the shipped protocol smoke is given by its name alone: smoke)')):
        by_path = run_check(given, cwd=tmp_path)
        assert by_path.returncode == 2, by_path.stdout + by_path.stderr
        assert by_path.stderr == f'protocol refused: {text}\n', by_path.stderr
