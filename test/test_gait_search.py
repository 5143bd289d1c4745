"""gait_search: feasible candidates only, a protocol trial_runner accepts, pool = Dask."""

import csv
import math
import subprocess
import sys

from periwave_ros.core import config
from periwave_ros.core.params import ParamError
from periwave_ros.core.twin import search
import pytest
import yaml

# a tiny, quick search: 4 candidates of one short cycle each
TINY = ['flat', '--budget', '4', '--batch', '4', '--seed', '3', '--cycles', '1',
        '--frequency', '0.1:0.15']


def _search(out, *extra, timeout=300):
    return subprocess.run([sys.executable, '-m', 'periwave_ros.gait_search', *TINY, '--out',
                           str(out), *extra], capture_output=True, text=True, timeout=timeout)


def _evaluations(out):
    rows = list(csv.DictReader(open(out / 'search_trials.csv')))
    return [{k: v for k, v in row.items() if k != 'wall_time_s'} for row in rows]


@pytest.mark.parametrize('gait,feasible', [
    ({'phi': 4.712, 'a_vert_deg': 35.0, 'delta_l': 0.01, 'k': 1.0, 'frequency': 0.05,
      'ramp_time': 2.0}, True),
    # a 1 s ramp the wave needs longer (1.14 s): the gait node stretches it (issue 21.3)
    ({'phi': 4.712, 'a_vert_deg': 35.0, 'delta_l': 0.01, 'k': 1.0, 'frequency': 0.15,
      'ramp_time': 1.0}, True),
    # pulley speed of the wave itself at 0.5 Hz (about 13 rad/s): no ramp helps, refused
    ({'phi': 4.712, 'a_vert_deg': 35.0, 'delta_l': 0.01, 'k': 1.0, 'frequency': 0.5,
      'ramp_time': 2.0}, False),
    # l = l_ext + delta_l = 45 mm: beyond joint_length_max (35 mm)
    ({'phi': 4.712, 'a_vert_deg': 35.0, 'delta_l': 0.03, 'k': 1.0, 'frequency': 0.02,
      'ramp_time': 2.0}, False),
])
def test_feasibility_is_the_gait_nodes_own_check(gait, feasible):
    reason = search.feasibility(gait)
    try:
        config.GAIT_TABLE.candidate(config.GAIT_TABLE.defaults(), gait)
        node_refuses = ''
    except ParamError as error:
        node_refuses = str(error)
    assert reason == node_refuses
    assert (reason == '') == feasible


def test_tiny_search_gives_a_feasible_gait_and_a_protocol_trial_runner_accepts(tmp_path):
    out = tmp_path / 'pool'
    done = _search(out, '--workers', '2')
    assert done.returncode == 0, done.stderr + done.stdout
    best = yaml.safe_load((out / 'best.yaml').read_text())
    assert best['status'] == 'complete' and best['evaluations'] == 4
    assert search.feasibility(best['gait']) == ''
    assert 0.1 <= best['gait']['frequency'] <= 0.15
    evaluations = _evaluations(out)
    scored = [e for e in evaluations if e['status'] == 'ok']
    assert scored and float(best['score']) == max(float(e['score']) for e in scored)
    protocol = yaml.safe_load((out / 'best_protocol.yaml').read_text())['protocol']
    assert protocol['fixed'] == best['gait']  # the protocol walks the gait that was scored
    check = subprocess.run([sys.executable, '-m', 'periwave_ros.trial_runner',
                            str(out / 'best_protocol.yaml'), '--check'],
                           capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stderr
    assert '3 trials' in check.stdout
    # the same seed on a Dask LocalCluster: the same evaluations, in the same order
    from dask.distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        dask_out = tmp_path / 'dask'
        done = _search(dask_out, '--scheduler', cluster.scheduler_address)
        assert done.returncode == 0, done.stderr + done.stdout
    assert _evaluations(dask_out) == evaluations


def test_candidates_the_gait_refuses_are_not_run(tmp_path):
    out = tmp_path / 'out'
    # 0.2 Hz at 80-90 deg: no gait in these bounds passes the gait's checks
    done = subprocess.run([sys.executable, '-m', 'periwave_ros.gait_search', 'flat', '--out',
                           str(out), '--a-vert-deg', '80:90', '--frequency', '0.2', '--budget',
                           '4', '--workers', '1'], capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and 'no feasible candidate' in done.stderr
    rows = list(csv.DictReader(open(out / 'search_trials.csv')))
    assert len(rows) == 4 and {r['status'] for r in rows} == {'infeasible'}
    assert all(r['reason'] and r['speed_bl_per_cycle'] == '' for r in rows)
    assert not (out / 'best_protocol.yaml').exists()


@pytest.mark.parametrize('args,says', [
    (['--phi', '1:0'], 'low above high'),
    (['--frequency', '5'], 'outside the range of the gait parameter frequency'),
    (['--a-vert-deg', 'x'], 'expected LO:HI'),
    (['--set', 'phi=1'], 'a search option of its own'),
    (['--phi', '1', '--a-vert-deg', '35', '--delta-l', '0.01', '--k', '1', '--frequency',
      '0.1'], 'nothing to search'),
    (['--set', 'tip_friction=nan'], 'must be a finite number'),
])
def test_bad_options_are_one_line_and_status_2(tmp_path, args, says):
    done = subprocess.run([sys.executable, '-m', 'periwave_ros.gait_search', 'step', '--out',
                           str(tmp_path / 'o'), '--check', *args], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and says in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_the_protocol_shape_follows_the_terrain():
    gait = {'phi': 4.71, 'a_vert_deg': 35.0, 'delta_l': 0.01, 'k': 1.0, 'frequency': 0.05,
            'ramp_time': 2.0}
    step = yaml.safe_load(search.protocol_text('step', gait, name='s', description='d',
                                               header='h'))['protocol']
    assert step['outcome'] == 'success_failure' and step['experiment'] == 'climbing'
    assert step['cycles'] == 5 and step['repeats'] == 10  # the paper's climbing trials
    assert math.isclose(step['fixed']['phi'], 4.71)
