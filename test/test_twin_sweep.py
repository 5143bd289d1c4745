"""twin_sweep: protocols expand, runs are reproducible, a Dask cluster agrees with the pool."""

import csv
import json
import signal
import subprocess
import sys
import time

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


# -- issue 20.2: inputs are checked before anything runs ----------------------------------

def _sweep(*args, timeout=120):
    return subprocess.run([sys.executable, '-m', 'periwave_ros.twin_sweep', *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def one_run(tmp_path):
    protocol = tmp_path / 'one.yaml'
    protocol.write_text('fixed: {frequency: 0.15}\ncycles: 1\n')
    return protocol


@pytest.mark.parametrize('value,refused', [
    ('nan', True),     # was a TypeError traceback: 'nan' stayed a string
    ('inf', True),
    ('-inf', True),
    ('1e-5', False),   # YAML 1.1 reads 1e-5 as a string; a number here
    ('1e-9', False),
    ('0.7', False),
])
def test_set_values_are_numbers_and_non_finite_ones_are_refused(one_run, tmp_path, value,
                                                                refused):
    done = _sweep(str(one_run), '--out', str(tmp_path / 'o'), '--check',
                  '--set', f'tip_friction={value}')
    assert 'Traceback' not in done.stderr
    if refused:
        assert done.returncode == 2
        assert done.stderr.strip().splitlines() == [
            f'twin_sweep: --set tip_friction = {value}: must be a finite number']
    else:
        assert done.returncode == 0, done.stderr
        assert '1 runs' in done.stdout


def test_check_refuses_what_the_run_cannot_build(one_run, tmp_path):
    # num_modules=50 passed --check and then crashed in the run (could not broadcast (4,)
    # into (49,)): the gait drives 4 joints
    done = _sweep(str(one_run), '--out', str(tmp_path / 'o'), '--check',
                  '--set', 'num_modules=50')
    assert done.returncode == 2 and 'Traceback' not in done.stderr
    assert 'num_modules = 50' in done.stderr and len(done.stderr.strip().splitlines()) == 1
    done = _sweep(str(one_run), '--out', str(tmp_path / 'o'), '--check',
                  '--set', 'num_modules=4.5')
    assert done.returncode == 2 and 'num_modules = 4.5: expected an integer' in done.stderr


@pytest.mark.parametrize('address,says', [
    ('tcp://127.0.0.1:1', 'cannot connect'),   # was an OSError traceback after 30 s
    ('notaurl', 'expected tcp://HOST:PORT'),   # was a ValueError traceback
    ('tcp://127.0.0.1:notaport', 'port number'),
])
def test_a_bad_scheduler_is_one_line_and_quick(one_run, tmp_path, address, says):
    started = time.monotonic()
    done = _sweep(str(one_run), '--out', str(tmp_path / 'o'), '--scheduler', address)
    assert time.monotonic() - started < 20.0
    assert done.returncode == 2 and 'Traceback' not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0] and address in lines[0]
    assert not (tmp_path / 'o').exists()


@pytest.mark.parametrize('option,path,says', [
    ('--out', 'afile/sub', 'is a file, not a directory'),
    ('--out', 'afile', 'exists and is not a directory'),
    ('--render', 'afile/frames', 'is a file, not a directory'),
    ('--out', '/proc/periwave_twin_sweep_out', 'cannot write there'),  # read-only, even root
])
def test_unwritable_outputs_are_refused_before_any_run(one_run, tmp_path, option, path,
                                                       says):
    (tmp_path / 'afile').write_text('x')
    target = path if path.startswith('/') else str(tmp_path / path)
    args = [str(one_run), '--workers', '1']
    if option == '--out':
        args += ['--out', target]
    else:
        args += ['--out', str(tmp_path / 'o'), '--render', target]
    started = time.monotonic()
    done = _sweep(*args)
    assert done.returncode == 2 and 'Traceback' not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and says in lines[0]
    assert time.monotonic() - started < 15.0  # refused before the run (about 2 s of physics)
    assert not (tmp_path / 'o' / 'trials.csv').exists()


# -- issue 20.3: stopping a sweep keeps what is done; every worker ends with it ------------

MANY = {'fixed': {'frequency': 0.15, 'ramp_time': 1.0}, 'cycles': 1,
        'grid': {'phi': [0.5 * i for i in range(12)]}}


def _start(tmp_path, out):
    import yaml
    protocol = tmp_path / 'many.yaml'
    protocol.write_text(yaml.safe_dump(MANY))
    args = [sys.executable, '-m', 'periwave_ros.twin_sweep', str(protocol), '--out', str(out),
            '--workers', '2']
    return args, subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, start_new_session=True)


def _wait_for_runs(out, count, process, timeout=120.0):
    journal = out / sweep.JOURNAL
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if journal.exists() and len(journal.read_text().splitlines()) >= count:
            return
        assert process.poll() is None, process.communicate()
        time.sleep(0.1)
    raise AssertionError(f'fewer than {count} runs finished in {timeout} s')


def _workers(pid):
    """Pool workers of process ``pid`` (spawned interpreters), alive and not zombies."""
    found = []
    for child in subprocess.run(['pgrep', '-P', str(pid)], capture_output=True,
                                text=True).stdout.split():
        try:
            cmdline = open(f'/proc/{child}/cmdline').read()
        except OSError:
            continue
        if 'spawn_main' in cmdline:
            found.append(int(child))
    return found


def _alive(pid):
    try:
        with open(f'/proc/{pid}/stat') as handle:
            return handle.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return False


def test_ctrl_c_keeps_the_finished_runs_and_resume_finishes_the_rest(tmp_path):
    out = tmp_path / 'out'
    args, process = _start(tmp_path, out)
    _wait_for_runs(out, 2, process)
    workers = _workers(process.pid)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    # before: a KeyboardInterrupt traceback and no output directory at all
    assert process.returncode == 130, stderr
    assert 'Traceback' not in stderr and 'PARTIAL' in stderr and '--resume' in stderr
    trials = list(csv.DictReader(open(out / 'trials.csv')))
    assert 2 <= len(trials) < 12
    assert {t['sweep_status'] for t in trials} == {'partial'}
    state = json.loads((out / sweep.STATE).read_text())
    assert state['status'] == 'partial' and state['runs_done'] == len(trials)
    time.sleep(1.0)
    assert workers and not [w for w in workers if _alive(w)]
    # without --resume the partial sweep is not overwritten
    again = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and '--resume' in again.stderr
    resumed = subprocess.run(args + ['--resume'], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f'{len(trials)} of 12 runs already finished' in resumed.stdout
    final = list(csv.DictReader(open(out / 'trials.csv')))
    assert len(final) == 12 and {t['sweep_status'] for t in final} == {'complete'}
    assert [float(t['phi']) for t in final] == MANY['grid']['phi']  # the plan's order
    kept = {t['phi']: t for t in trials}  # the finished runs are kept as they were
    assert [dict(t, sweep_status='partial') for t in final if t['phi'] in kept] == trials
    assert json.loads((out / sweep.STATE).read_text())['status'] == 'complete'


def test_sigterm_ends_every_worker_with_the_sweep(tmp_path):
    out = tmp_path / 'out'
    _, process = _start(tmp_path, out)
    deadline = time.monotonic() + 60.0
    while len(_workers(process.pid)) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    workers = _workers(process.pid)
    assert len(workers) == 2
    time.sleep(3.0)  # the workers are computing
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert 'Traceback' not in stderr
    deadline = time.monotonic() + 5.0
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    # before: both workers kept computing (76 s later, until killed by hand)
    assert not [w for w in workers if _alive(w)]
    assert process.returncode == 143
    assert json.loads((out / sweep.STATE).read_text())['status'] == 'partial'
