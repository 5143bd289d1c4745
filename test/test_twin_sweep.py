"""twin_sweep: protocols expand, runs are reproducible, a Dask cluster agrees with the pool."""

import csv
import subprocess
import sys

from periwave_ros.core.twin import sweep
import pytest

# two settings at a brisk (feasible) frequency: one cycle is 10 s simulated
TWO = {'name': 'two', 'fixed': {'frequency': 0.1},
       'grid': {'phi': [3.141592653589793, 4.71238898038469]}, 'repeats': 1, 'cycles': 1}


def test_plan_expands_grid_times_repeats_with_seeds():
    protocol = {'fixed': {'a_vert_deg': 35.0}, 'grid': {'phi': [0.0, 1.0, 2.0],
                                                        'delta_l': [0.0, 0.01]},
                'repeats': 3, 'cycles': 3, 'seed': 10}
    runs = sweep.plan(protocol)
    assert len(runs) == 3 * 2 * 3
    assert {r['seed'] for r in runs} == {10, 11, 12}
    assert all(r['cycles'] == 3 and r['a_vert_deg'] == 35.0 for r in runs)
    assert len({(r['phi'], r['delta_l']) for r in runs}) == 6


@pytest.mark.parametrize('protocol,word', [
    ({'grid': {'phi': 1.0}}, 'grid.phi'),
    ({'repeats': 0}, 'repeats'),
    ({'trials': 3}, "'trials'"),
    ({'grid': {'a_vert_deg': [35.0, 95.0]}}, 'a_vert_deg = 95'),
    ({'fixed': {'frequency': 0.5}}, 'pulley speed'),
])
def test_bad_protocols_are_refused_before_anything_runs(protocol, word):
    with pytest.raises(sweep.ProtocolError) as info:
        sweep.check(sweep.plan(protocol))
    assert word in str(info.value)


@pytest.fixture(scope='module')
def pool_rows():
    return sweep.run_pool(sweep.plan(TWO), workers=2)


def test_dask_local_cluster_gives_the_pools_numbers(pool_rows):
    from dask.distributed import Client, LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        dask_rows = sweep.run_dask(sweep.plan(TWO), client)
    assert [sweep.comparable(r) for r in dask_rows] == [sweep.comparable(r) for r in pool_rows]
    assert pool_rows[0]['bl_per_cycle'] != pool_rows[1]['bl_per_cycle']  # phi matters


def test_one_process_gives_the_pools_numbers(pool_rows):
    serial = sweep.run_pool(sweep.plan(TWO), workers=1)
    assert [sweep.comparable(r) for r in serial] == [sweep.comparable(r) for r in pool_rows]


def test_command_line_writes_trials_and_summary(tmp_path):
    import yaml
    protocol = tmp_path / 'two.yaml'
    protocol.write_text(yaml.safe_dump(dict(TWO, grid={'phi': [4.71238898038469]},
                                            repeats=2)))
    out = tmp_path / 'out'
    done = subprocess.run([sys.executable, '-m', 'periwave_ros.twin_sweep', str(protocol),
                           '--out', str(out), '--workers', '2', '--set',
                           'cord_model=geometric'], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    trials = list(csv.DictReader(open(out / 'trials.csv')))
    summary = list(csv.DictReader(open(out / 'summary.csv')))
    assert len(trials) == 2 and len(summary) == 1
    assert summary[0]['n'] == '2' and summary[0]['cord_model'] == 'geometric'
    # flat ground has no randomness: the repeats agree exactly, std 0
    assert trials[0]['bl_per_cycle'] == trials[1]['bl_per_cycle']
    assert float(summary[0]['bl_per_cycle_std']) == 0.0


def test_command_line_refuses_a_bad_protocol_with_one_line(tmp_path):
    protocol = tmp_path / 'bad.yaml'
    protocol.write_text('grid: {phi: [0.0]}\nrepeat: 3\n')
    done = subprocess.run([sys.executable, '-m', 'periwave_ros.twin_sweep', str(protocol),
                           '--out', str(tmp_path / 'o')], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2
    assert "'repeat'" in done.stderr and 'Traceback' not in done.stderr
    assert not (tmp_path / 'o').exists()


def test_a_trials_protocol_goes_through_analyze_s_outputs(tmp_path):
    # the shipped smoke protocol (params/protocols/smoke.yaml): two settings, one cycle each.
    # On the rigid legs of before: at its brisk 0.15 Hz the one-way legs hardly move the body
    # (0.0004 BL/cyc), and two measures of no speed cannot agree to 25 %
    out = tmp_path / 'smoke'
    rigid = ['leg_model=rigid', 'leg_upper_rake_deg=0', 'leg_lower_rake_deg=0',
             'leg_lower_tilt_deg=15']
    done = subprocess.run([sys.executable, '-m', 'periwave_ros.twin_sweep',
                           'params/protocols/smoke.yaml', '--out', str(out), '--workers', '2']
                          + [arg for item in rigid for arg in ('--set', item)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = [r for r in csv.reader(open(out / 'trials.csv')) if r and not r[0].startswith('#')]
    header, trials = rows[0], [dict(zip(rows[0], r)) for r in rows[1:]]
    assert 'speed_bl_per_cycle' in header and len(trials) == 2
    assert all(t['bag'].startswith('twin:smoke/') and t['status'] == 'complete' for t in trials)
    assert {t['cycles_counted'] for t in trials} == {'1'}
    twin = list(csv.DictReader(open(out / 'twin_runs.csv')))
    # analyze's speed (whole cycles, from the cycle boundaries) is the twin's own measurement
    for trial, run in zip(trials, twin):
        assert float(trial['speed_bl_per_cycle']) == pytest.approx(
            float(run['displacement_m']) / 0.75, rel=0.25)
    assert (out / 'report.md').exists() and list(out.glob('*.png'))


def test_render_writes_frames_or_says_in_one_line_why_not(tmp_path):
    import yaml
    protocol = tmp_path / 'one.yaml'
    protocol.write_text(yaml.safe_dump({'fixed': {'frequency': 0.1}, 'cycles': 1}))
    frames = tmp_path / 'frames'
    done = subprocess.run([sys.executable, '-m', 'periwave_ros.twin_sweep', str(protocol),
                           '--out', str(tmp_path / 'out'), '--workers', '1', '--render',
                           str(frames)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    pngs = sorted(frames.glob('setting0_repeat0/frame_*.png'))
    if pngs:  # offscreen OpenGL here: about 2 frames per simulated second
        assert len(pngs) >= 10
        assert pngs[0].read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    else:
        lines = [x for x in done.stderr.splitlines() if '--render' in x]
        assert len(lines) == 1 and 'running without frames' in lines[0]
