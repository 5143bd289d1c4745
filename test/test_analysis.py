"""
analyze: a synthetic motion-capture stream of known speed gives the known BL/cyc.

The gait_phase stream comes from the real pure GaitGenerator stepped at 100 Hz; the pose is a
function of the wave phase, so the distance walked over each whole cycle is known exactly:
cycle 0 walks 0.20 m along the initial heading (with a sinusoidal surge that cancels over the
cycle), cycle 1 pauses for half a cycle and then walks 0.10 m, cycle 2 walks 0.05 m and then
turns 90 degrees and walks 0.15 m sideways (nothing along the initial heading). The robot is
also carried 0.5 m before the start and pushed 0.3 m during the ramp-out: neither may count.
Known speed: 0.35 m / 0.75 m / 3 cycles = 0.15556 BL/cyc.
"""

import csv
import json
import math
import os
import subprocess
import sys

import numpy as np
from periwave_ros.core import analysis, mocap, quality, stats
from periwave_ros.core import protocol as proto
from periwave_ros.core.bag import BagWriter, parameter_snapshot
from periwave_ros.core.gait import GaitGenerator, SlewLimits, WaveParams
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
T0 = 1_700_000_000.0
YAW0 = math.radians(30.0)
FREQUENCY = 0.2
CYCLES = 3
KNOWN = 0.35 / 0.75 / 3


def gait_run(frequency=FREQUENCY, cycles=CYCLES, rest_before=1.0, rest_after=1.0):
    """Step the pure generator: times, cycle index, phase, envelope, phase rate, theta."""
    wave = WaveParams(a_vert=math.radians(35), delta_l=0.01, phi=3 * math.pi / 2, k=1.0,
                      l_ext=0.015, frequency=frequency, num_joints=4)
    limits = SlewLimits(1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    gen = GaitGenerator(target=wave, limits=limits, ramp_time=1.0, cycles=cycles)
    gen.state.cycle_index = 3  # what the previous trial left on gait_phase
    rows, t, dt, started, stopped_at = [], T0, 0.01, False, None
    while True:
        if not started and t >= T0 + rest_before:
            gen.start()
            started = True
        gen.step(dt)
        t += dt
        s = gen.state
        rows.append((t, float(s.cycle_index), math.fmod(s.theta, 2 * math.pi), s.envelope,
                     2 * math.pi * gen.effective.frequency, s.theta if started else 0.0))
        if started and gen.at_rest and stopped_at is None:
            stopped_at = t
        if stopped_at is not None and t > stopped_at + rest_after:
            break
    return [np.array(c) for c in zip(*rows)]


def local_path(theta):
    """(forward, sideways) along the initial heading [m] and yaw offset, for a wave phase."""
    c = theta / (2 * math.pi)
    if c <= 0:
        return 0.0, 0.0, 0.0
    if c < 1:
        return 0.2 * c + 0.02 * math.sin(theta), 0.0, 0.0
    if c < 2:
        part = max(0.0, (c - 1.5) / 0.5)  # half a cycle standing still, then 0.10 m
        return 0.2 + 0.1 * part, 0.0, 0.0
    if c < 3:
        u = c - 2
        if u < 0.5:
            return 0.3 + 0.1 * u, 0.0, math.radians(90) * u / 0.5  # 0.05 m while turning
        return 0.35, 0.15 * (u - 0.5) / 0.5, math.radians(90)
    return 0.35 + 0.3 * min(1.0, c - 3), 0.15, math.radians(90)  # pushed in the ramp-out


def pose_stream(gait, rate=120.0, start_offset=0.003, until=None):
    t_g, theta_g = gait[0], gait[5]
    end = t_g[-1] if until is None else until
    times = np.arange(t_g[0] + start_offset, end, 1.0 / rate)
    origin = np.array([2.0, -1.0, 0.1])
    h = np.array([math.cos(YAW0), math.sin(YAW0), 0.0])
    side = np.array([-math.sin(YAW0), math.cos(YAW0), 0.0])
    positions, quats = [], []
    for t in times:
        theta = float(np.interp(t, t_g, theta_g))
        forward, sideways, yaw = local_path(theta)
        carried = 0.0 if t >= T0 + 0.5 else -0.5  # placed by hand before the start
        positions.append(origin + (forward + carried) * h + sideways * side)
        quats.append(mocap.yaw_quaternion(YAW0 + yaw))
    return times, np.array(positions), np.array(quats)


SNAPSHOT = {'a_vert_deg': 35.0, 'delta_l': 0.01, 'phi': 3 * math.pi / 2, 'k': 1.0,
            'frequency': FREQUENCY, 'l_ext': 0.015, 'cycles': CYCLES, 'ramp_time': 1.0}


def write_bag(path, gait, poses=None, *, record=None, snapshot=None, extra=(),
              with_phase=True):
    """Write a trial_runner-style bag; ``extra``: (topic, type, [(t, message)]) to add."""
    from geometry_msgs.msg import PoseStamped
    from rclpy import serialization
    from sensor_msgs.msg import JointState
    t_g, cycle, phase, envelope, rate, _ = gait
    with BagWriter(path) as writer:
        if record != {}:
            writer.write_metadata('trial', record or {})
        snapshot = SNAPSHOT if snapshot is None else snapshot
        if snapshot:
            writer.write_metadata(*parameter_snapshot('/gait_generator', snapshot,
                                                      time_ns=int(T0 * 1e9)))
        messages = []
        for topic, type_name, stream in extra:
            writer.add_topic(topic, type_name)
            messages += [(t, topic, serialization.serialize_message(m)) for t, m in stream]
        if with_phase:
            writer.add_topic('/gait_phase', 'sensor_msgs/msg/JointState')
        for i in range(len(t_g) if with_phase else 0):
            msg = JointState(name=['wave_phase', 'cycle_index', 'envelope'],
                             position=[phase[i], cycle[i], envelope[i]],
                             velocity=[rate[i], 0.0, 0.0])
            msg.header.stamp.sec, ns = divmod(int(round(t_g[i] * 1e9)), 1_000_000_000)
            msg.header.stamp.nanosec = ns
            messages.append((t_g[i], '/gait_phase', serialization.serialize_message(msg)))
        if poses is not None:
            writer.add_topic('/mocap/pose', 'geometry_msgs/msg/PoseStamped')
            for t, p, q in zip(*poses):
                msg = PoseStamped()
                msg.header.frame_id = 'world'
                msg.header.stamp.sec, ns = divmod(int(round(t * 1e9)), 1_000_000_000)
                msg.header.stamp.nanosec = ns
                msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = p
                (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
                 msg.pose.orientation.w) = q
                messages.append((t, '/mocap/pose', serialization.serialize_message(msg)))
        for t, topic, data in sorted(messages, key=lambda m: m[0]):
            writer.write(topic, bytes(data), int(round(t * 1e9)))
    return path


def record_for(index=1, phi=3 * math.pi / 2, **changes):
    protocol = proto.load(os.path.join(ROOT, 'params', 'protocols', 'phase_sweep.yaml'))
    trial = next(t for t in protocol.trials() if abs(dict(t.setting)['phi'] - phi) < 1e-9)
    entries = proto.trial_metadata(protocol, trial, status='completed')
    entries['trial_index'] = str(index)
    entries.update(changes)
    return entries


@pytest.fixture(scope='module')
def gait():
    return gait_run()


@pytest.fixture(scope='module')
def one_bag(gait, tmp_path_factory):
    """Write one trial bag of known speed, shared by the tests that do not change it."""
    return write_bag(tmp_path_factory.mktemp('one') / 'b', gait, pose_stream(gait),
                     record=record_for())


def test_cycle_boundaries_are_the_whole_cycles_of_the_last_start(gait):
    boundaries = analysis.cycle_boundaries(*gait[:5])
    start = T0 + 1.0
    # the wave runs at FREQUENCY once the ramp is over: boundaries 5 s apart after cycle 0
    assert boundaries[0] == pytest.approx(start, abs=0.011)
    assert np.diff(boundaries[1:CYCLES + 1]) == pytest.approx([1 / FREQUENCY] * (CYCLES - 1),
                                                              abs=0.011)
    assert len(boundaries) >= CYCLES + 1  # the ramp-out adds more, which are not counted


def test_known_speed_with_a_turn_and_a_pause_within_one_percent(tmp_path, gait):
    bag = write_bag(tmp_path / 'b', gait, pose_stream(gait), record=record_for())
    result = analysis.analyze_bag(bag)
    assert not result.excluded, result.excluded
    assert result.motion.cycles_counted == CYCLES
    assert result.speed == pytest.approx(KNOWN, rel=0.01)
    assert result.motion.per_cycle == pytest.approx([0.2, 0.1, 0.05], abs=0.003)
    assert result.motion.heading == pytest.approx((math.cos(YAW0), math.sin(YAW0)), abs=1e-6)


def test_only_whole_cycles_count_when_the_pose_stream_stops_mid_cycle(tmp_path, gait):
    boundaries = analysis.cycle_boundaries(*gait[:5])
    until = boundaries[2] + 0.6 / FREQUENCY  # tracking lost in the middle of cycle 2
    bag = write_bag(tmp_path / 'b', gait, pose_stream(gait, until=until), record=record_for())
    result = analysis.analyze_bag(bag)
    assert result.motion.cycles_counted == 2
    assert result.speed == pytest.approx(0.30 / 0.75 / 2, rel=0.01)


def test_motive_csv_round_trip_and_time_offset(tmp_path, gait):
    times, positions, quats = pose_stream(gait)
    track = mocap.PoseTrack(times, positions, quats)
    offset = T0 - 5.0
    mocap.write_motive_csv(tmp_path / 'take.csv', track, time_offset_s=offset)
    back = mocap.read_motive_csv(tmp_path / 'take.csv', time_offset_s=offset)
    assert back.t == pytest.approx(times, abs=2e-6)
    assert back.position == pytest.approx(positions, abs=1e-6)
    assert back.orientation == pytest.approx(quats, abs=1e-6)
    bag = write_bag(tmp_path / 'b', gait, None, record=record_for())
    result = analysis.analyze_bag(bag, tracks=[back])
    assert result.speed == pytest.approx(KNOWN, rel=0.01)
    with pytest.raises(mocap.MocapError, match="no rigid body 'other'"):
        mocap.read_motive_csv(tmp_path / 'take.csv', rigid_body='other')


def test_motive_csv_skips_untracked_frames_and_converts_units(tmp_path):
    path = tmp_path / 'take.csv'
    path.write_text(
        'Format Version,1.23,Rotation Type,Quaternion,Length Units,Millimeters\n\n'
        ',Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body\n'
        ',Name,rb,rb,rb,rb,rb,rb,rb\n,ID,1,1,1,1,1,1,1\n'
        ',,Rotation,Rotation,Rotation,Rotation,Position,Position,Position\n'
        'Frame,Time (Seconds),X,Y,Z,W,X,Y,Z\n'
        '0,0.0,0,0,0,1,1000,50,2000\n1,0.01,,,,,,,\n2,0.02,0,0,0,1,1010,50,2000\n')
    track = mocap.read_motive_csv(path, time_offset_s=10.0)
    assert track.t == pytest.approx([10.0, 10.02])
    # y up -> z up: (x, y, z) -> (x, -z, y), in metres
    assert track.position[0] == pytest.approx([1.0, -2.0, 0.05])


def test_parameters_are_read_from_the_bag_not_the_protocol(tmp_path, gait):
    # the trial record asks for A_vert 35; the gait ran 40 (the snapshot says so)
    snapshot = {'a_vert_deg': 40.0, 'delta_l': 0.01, 'phi': 3 * math.pi / 2, 'k': 1.0,
                'frequency': FREQUENCY, 'l_ext': 0.015, 'cycles': CYCLES, 'ramp_time': 1.0}
    bag = write_bag(tmp_path / 'b', gait, pose_stream(gait), record=record_for(),
                    snapshot=snapshot)
    result = analysis.analyze_bag(bag)
    assert result.params['a_vert_deg'] == 40.0
    summary = analysis.summarize([result])[0]
    assert summary.params['a_vert_deg'] == [40.0]


def test_exclusions_name_the_reason(tmp_path, gait):
    poses = pose_stream(gait)
    cases = {
        'aborted': (record_for(status='aborted', abort_reason='bridge_state fault'), poses,
                    'aborted: bridge_state fault'),
        'nopose': (record_for(), None, 'no pose on /mocap/pose'),
        'norecord': ({}, poses, 'no setting: no trial record'),
        'nooutcome': (record_for(outcome_kind='success_failure'), poses, 'no outcome'),
    }
    for name, (record, stream, reason) in cases.items():
        result = analysis.analyze_bag(write_bag(tmp_path / name, gait, stream, record=record,
                                                snapshot={} if not record else None))
        assert reason in result.excluded, (name, result.excluded)


def summary_of(experiment, a_vert, delta_l, speeds):
    trials = []
    for speed in speeds:
        motion = analysis.Motion(1, 0, speed * 0.75, [speed * 0.75], (1.0, 0.0), 0.0, 1.0)
        setting = {'a_vert_deg': a_vert, 'delta_l': delta_l}
        record = {'experiment': experiment, 'setting': json.dumps(setting)}
        trials.append(analysis.TrialResult('b', record, dict(setting), motion=motion))
    return trials


def test_mean_std_n_and_the_peristalsis_ratio():
    trials = (summary_of('amplitude_sweep', 35.0, 0.01, [0.10, 0.12, 0.14])
              + summary_of('amplitude_sweep', 35.0, 0.0, [0.05, 0.05, 0.08]))
    summaries = analysis.summarize(trials)
    with_p = next(s for s in summaries if s.value('delta_l') == 0.01)
    assert (with_p.n, with_p.speed_mean, with_p.speed_std) == pytest.approx((3, 0.12, 0.02))
    [ratio] = analysis.peristalsis_ratios(summaries)
    # (0.12 - 0.06) BL/cyc x 0.75 m / 0.01 m = 4.5; per cm: 0.06 BL/cyc / 1 cm
    assert ratio.ratio == pytest.approx(4.5)
    assert ratio.ratio_per_cm == pytest.approx(0.06)


def test_climbing_probability():
    trials = summary_of('climbing', 35.0, 0.01, [0.1] * 4)
    for trial, answer in zip(trials, ['success', 'failure', 'success', 'success']):
        trial.record['outcome'] = answer
    [summary] = analysis.summarize(trials)
    assert summary.outcomes == (3, 4) and summary.probability == 0.75


def test_analyze_command_writes_csvs_figures_and_report(tmp_path, gait):
    bags = tmp_path / 'bags'
    poses = pose_stream(gait)
    snapshot = {'a_vert_deg': 35.0, 'delta_l': 0.01, 'phi': math.pi, 'k': 1.0,
                'frequency': FREQUENCY, 'l_ext': 0.015, 'cycles': CYCLES, 'ramp_time': 1.0}
    write_bag(bags / 'b1', gait, poses, record=record_for(1, phi=math.pi), snapshot=snapshot)
    write_bag(bags / 'b2', gait, poses, record=record_for(2))
    write_bag(bags / 'b3', gait, poses, record=record_for(3, status='aborted',
                                                          abort_reason='estop'))
    out = tmp_path / 'out'
    result = subprocess.run([sys.executable, '-m', 'periwave_ros.analyze', str(bags), '--out',
                             str(out)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert '2 of 3 trial(s) analysed' in result.stdout
    with open(out / 'trials.csv') as handle:
        rows = list(csv.DictReader(handle))  # the header is the first line
    assert len(rows) == 3
    assert float(rows[0]['speed_bl_per_cycle']) == pytest.approx(KNOWN, rel=0.01)
    assert rows[2]['excluded'] == 'aborted: estop'
    with open(out / 'summary.csv') as handle:
        summary = list(csv.DictReader(handle))
    assert [row['n'] for row in summary] == ['1', '1']
    assert (out / 'phase_sweep_speed_vs_phi.png').stat().st_size > 1000
    report = (out / 'report.md').read_text()
    assert 'aborted: estop' in report and 'peristalsis_ratio = (D_p - D_np)' in report
    assert 'a_vert_deg=35' in report


def test_figures_in_the_paper_forms(tmp_path):
    trials = []
    for a_vert in (35.0, 50.0):
        for delta_l, base in ((0.01, 0.1), (0.0, 0.05)):
            for experiment in ('amplitude_sweep', 'traversal', 'climbing'):
                group = summary_of(experiment, a_vert, delta_l, [base, base + 0.01])
                for trial, answer in zip(group, ('success', 'failure')):
                    if experiment == 'climbing':
                        trial.record['outcome'] = answer
                trials += group
    written = analysis.write_outputs(trials, tmp_path)
    names = sorted(p.name for p in written['figures'])
    assert names == sorted([
        'amplitude_sweep_speed_vs_amplitude.png',
        'amplitude_sweep_peristalsis_ratio_vs_amplitude.png',
        'traversal_speed_vs_amplitude.png',
        'traversal_peristalsis_ratio_vs_amplitude.png',
        'climbing_probability_vs_amplitude.png', 'displacement_vs_time.png'])
    assert all((tmp_path / n).stat().st_size > 1000 for n in names)
    # the ratio: (0.105 - 0.055) BL/cyc x 0.75 m / 0.01 m = 3.75 at both amplitudes
    assert [r.ratio for r in written['ratios'] if r.experiment == 'amplitude_sweep'] == \
        pytest.approx([3.75, 3.75])


# -- only measurements count (issue 19) ----------------------------------------------------

def _index_after(times, time):
    return int(np.searchsorted(times, time))


def test_a_5_m_single_sample_spike_is_removed_and_counted(tmp_path, gait):
    # one pose 5 m off, right after the last counted boundary (a swapped marker): it used to
    # be interpolated into the end position
    times, positions, quats = pose_stream(gait)
    boundaries = analysis.cycle_boundaries(*gait[:5])
    spike = _index_after(times, boundaries[CYCLES])
    positions = positions.copy()
    positions[spike] += [5.0, 0.0, 0.0]
    bag = write_bag(tmp_path / 'b', gait, (times, positions, quats), record=record_for())
    result = analysis.analyze_bag(bag)
    assert not result.excluded, result.excluded
    assert result.speed == pytest.approx(KNOWN, rel=0.03)
    assert result.pose_check.removed == 1
    assert 'spike of 1 sample(s), 5 m off' in result.pose_check.summary()


def test_a_persistent_0_5_m_jump_excludes_the_trial_with_the_reason(tmp_path, gait):
    # from the middle of cycle 1 on, every pose is 0.5 m to the side (a re-assigned marker)
    times, positions, quats = pose_stream(gait)
    boundaries = analysis.cycle_boundaries(*gait[:5])
    jump = _index_after(times, boundaries[1] + 0.5 / FREQUENCY)
    positions = positions.copy()
    positions[jump:] += [0.0, 0.5, 0.0]
    bag = write_bag(tmp_path / 'b', gait, (times, positions, quats), record=record_for())
    result = analysis.analyze_bag(bag)
    assert result.excluded.startswith('pose: persistent pose jump'), result.excluded
    assert '0.5 m' in result.excluded and result.motion is None


def _flip(quats, index, end=None):
    out = quats.copy()
    for i in range(index, end if end is not None else len(out)):
        out[i] = mocap.yaw_quaternion(math.atan2(2 * out[i][3] * out[i][2],
                                                 1 - 2 * out[i][2] ** 2) + math.pi)
    return out


@pytest.mark.parametrize('case, removed, reason', [
    # an orientation flipped by 180 degrees for one sample: a spike
    ('flip_once', 1, ''),
    # the rigid body re-fitted upside down for good: a persistent jump
    ('flip_for_good', None, 'persistent pose jump'),
    # samples that are not a number (a lost rigid body sends NaN): removed, counted
    ('nan', 3, ''),
    # a spike on every 10th sample: 10 % removed, above the 5 % bound
    ('many_spikes', None, 'above --max-removed 5 %'),
    # the sign of a quaternion is not a flip (q and -q are the same orientation)
    ('negated_quaternion', 0, ''),
    # the head pitching 50 degrees in one step and staying (the twin's head does): no flip
    ('fast_head_pitch', 0, ''),
])
def test_pose_checks(tmp_path, gait, case, removed, reason):
    times, positions, quats = pose_stream(gait)
    positions, quats = positions.copy(), quats.copy()
    boundaries = analysis.cycle_boundaries(*gait[:5])
    middle = _index_after(times, boundaries[1] + 0.3 / FREQUENCY)
    if case == 'flip_once':
        quats = _flip(quats, middle, middle + 1)
    elif case == 'flip_for_good':
        quats = _flip(quats, middle)
    elif case == 'nan':
        positions[middle:middle + 3] = math.nan
    elif case == 'many_spikes':
        first = _index_after(times, boundaries[0])
        positions[first:_index_after(times, boundaries[CYCLES]):10] += [0.0, 0.0, 1.0]
    elif case == 'negated_quaternion':
        quats[middle:] *= -1.0
    elif case == 'fast_head_pitch':
        pitch = np.array([0.0, math.sin(math.radians(25.0)), 0.0, math.cos(math.radians(25.0))])
        for i in range(middle, len(quats)):  # q_yaw * q_pitch: the heading stays
            x, y, z, w = quats[i]
            px, py, pz, pw = pitch
            quats[i] = [w * px + x * pw + y * pz - z * py, w * py - x * pz + y * pw + z * px,
                        w * pz + x * py - y * px + z * pw, w * pw - x * px - y * py - z * pz]
    bag = write_bag(tmp_path / 'b', gait, (times, positions, quats), record=record_for())
    result = analysis.analyze_bag(bag)
    if reason:
        assert reason in result.excluded, result.excluded
    else:
        assert not result.excluded, result.excluded
        assert result.pose_check.removed == removed
        assert result.speed == pytest.approx(KNOWN, rel=0.01)


@pytest.mark.parametrize('spiked, removed', [
    ([100, 104], 2),        # two spikes 4 samples apart: the 3 good samples between are kept
    ([0], 1),               # the very first sample
    ([599], 1),             # the very last sample
    ([200, 201, 202], 3),   # a spike of three samples
])
def test_check_pose_removes_exactly_the_spiked_samples(spiked, removed):
    t = np.arange(600) / 120.0
    position = np.column_stack([0.05 * t, np.zeros(600), np.full(600, 0.1)])
    position[spiked] += [5.0, 0.0, 0.0]
    track = mocap.PoseTrack(t, position, np.tile([0.0, 0.0, 0.0, 1.0], (600, 1)))
    check = quality.check_pose(track, 0.0, t[-1], quality.PoseBounds().resolved(0.75, 0.2))
    assert not check.excluded and check.removed == removed
    assert sorted(set(np.round(t, 9)) - set(np.round(check.track.t, 9))) == \
        pytest.approx(sorted(t[spiked]))


def test_pose_bounds_derive_from_the_gait_and_the_body():
    bounds = quality.PoseBounds().resolved(0.75, 1.0)
    assert bounds.max_speed == pytest.approx(quality.SPEED_BOUND_BL_PER_CYCLE * 0.75)
    assert bounds.max_turn_rate == pytest.approx(2 * math.pi)
    slow = quality.PoseBounds().resolved(0.75, 0.025)  # the paper's 1/(2 pi) rad/s ... floors
    assert (slow.max_speed, slow.max_turn_rate) == (quality.FALL_SPEED_M_S, math.pi)
    assert quality.PoseBounds(max_speed=0.3).resolved(0.75, 1.0).max_speed == 0.3


def _joint_states(times, values, names):
    from sensor_msgs.msg import JointState
    out = []
    for t, row in zip(times, values):
        msg = JointState(name=list(names), position=[float(v) for v in row])
        msg.header.stamp.sec, ns = divmod(int(round(t * 1e9)), 1_000_000_000)
        msg.header.stamp.nanosec = ns
        out.append((t, msg))
    return out


@pytest.mark.parametrize('offset_rad, flagged', [
    (0.02, ''),                                   # servos follow: reported, counted
    (0.3, 'servos did not follow'),              # joint2 0.3 rad off: flagged
])
def test_tracking_quality_flags_servos_that_did_not_follow(tmp_path, gait, offset_rad,
                                                           flagged):
    t_g = gait[0]
    names = ['joint1_pitch', 'joint2_pitch', 'joint1_length', 'joint2_length']
    targets = np.column_stack([0.5 * np.sin(gait[5]), 0.5 * np.sin(gait[5] - 1.0),
                               0.015 + 0.01 * np.sin(gait[5]), np.full(len(t_g), 0.015)])
    t_m = t_g[::2] + 0.001
    measured = np.column_stack([np.interp(t_m, t_g, targets[:, i]) for i in range(4)])
    measured[:, 1] += offset_rad
    extra = [('/joint_targets', 'sensor_msgs/msg/JointState',
              _joint_states(t_g, targets, names)),
             ('/joint_states', 'sensor_msgs/msg/JointState', _joint_states(t_m, measured, names))]
    bag = write_bag(tmp_path / 'b', gait, pose_stream(gait), record=record_for(), extra=extra)
    result = analysis.analyze_bag(bag)
    assert result.tracking.rms['joint2_pitch'] == pytest.approx(offset_rad, rel=0.05)
    assert result.tracking.rms['joint1_length'] < 1e-4
    assert not result.excluded, result.excluded  # counted, as the issue asks: flagged
    if flagged:
        [flag] = result.flags
        assert flagged in flag and 'joint2_pitch RMS 0.3 rad' in flag
        assert analysis.trial_rows([result])[0]['flags'] == flag
    else:
        assert not result.flags


@pytest.mark.parametrize('factor, excluded', [(1.0, False), (0.6, True)])
def test_a_twin_trial_that_fell_behind_real_time_is_excluded_with_the_factor(
        tmp_path, gait, factor, excluded):
    from std_msgs.msg import Float64
    stream = [(t, Float64(data=factor)) for t in np.arange(gait[0][0], gait[0][-1], 1.0)]
    extra = [('/twin/real_time_factor', 'std_msgs/msg/Float64', stream)]
    bag = write_bag(tmp_path / 'b', gait, pose_stream(gait), record=record_for(), extra=extra)
    result = analysis.analyze_bag(bag)
    assert result.real_time_factor[0] == pytest.approx(factor)
    if excluded:
        assert 'the twin fell behind real time: real-time factor 0.600' in result.excluded
    else:
        assert not result.excluded, result.excluded


# -- tables every tool reads, settings never pooled silently -------------------------------

def test_both_csvs_read_by_pandas_with_the_header_as_columns(tmp_path, gait):
    pandas = pytest.importorskip('pandas')  # a test dependency (requirements.txt)
    bags = tmp_path / 'bags'
    poses = pose_stream(gait)
    write_bag(bags / 'b1', gait, poses, record=record_for(1))
    write_bag(bags / 'b2', gait, poses, record=record_for(2))
    write_bag(bags / 'b3', gait, poses, record=record_for(3, status='aborted',
                                                          abort_reason='estop'))
    out = tmp_path / 'out'
    assert analyze_main([str(bags), '--out', str(out), '--no-figures']) == 0
    for name, rows, first in (('trials', 3, 'bag'), ('summary', 1, 'experiment')):
        frame = pandas.read_csv(out / f'{name}.csv')
        assert frame.columns[0] == first and frame.shape[0] == rows  # the header, not a '#'
        schema = json.loads((out / f'{name}.schema.json').read_text())
        fields = {f['name']: f['type'] for f in schema['fields']}
        assert list(frame.columns) == list(fields)
        assert frame.shape == (rows, len(fields))
        for column, kind in fields.items():
            if kind in ('number', 'integer') and frame[column].notna().any():
                assert pandas.api.types.is_numeric_dtype(frame[column]), (name, column)
    trials = pandas.read_csv(out / 'trials.csv')
    assert trials['speed_bl_per_cycle'].dtype == np.float64
    assert trials['speed_bl_per_cycle'].iloc[0] == pytest.approx(KNOWN, rel=0.01)
    assert trials['excluded'].iloc[2] == 'aborted: estop'
    summary = pandas.read_csv(out / 'summary.csv')
    assert summary['n'].dtype == np.int64 and summary['n'].tolist() == [2]
    package = json.loads((out / 'datapackage.json').read_text())
    assert [r['path'] for r in package['resources']] == ['trials.csv', 'summary.csv']


def test_two_sessions_with_a_vert_35_and_30_give_two_rows(tmp_path, gait):
    # the same protocol name and grid value, fixed A_vert 35 in one session and 30 in the other
    bags = tmp_path / 'bags'
    poses = pose_stream(gait)
    for index, a_vert in enumerate((35.0, 35.0, 30.0), start=1):
        write_bag(bags / f'b{index}', gait, poses, record=record_for(index),
                  snapshot=dict(SNAPSHOT, a_vert_deg=a_vert))
    results = [analysis.analyze_bag(b) for b in analysis.find_bags([str(bags)])]
    rows = analysis.summary_rows(analysis.summarize(results), [])
    assert sorted((float(r['a_vert_deg']), r['n']) for r in rows) == [(30.0, 1), (35.0, 2)]
    pooled = analysis.summarize(results, pool=['a_vert_deg'])
    assert len(pooled) == 1 and pooled[0].params['a_vert_deg'] == [35.0, 30.0]
    out = tmp_path / 'out'
    assert analyze_main([str(bags), '--out', str(out), '--no-figures']) == 0
    summary = list(csv.DictReader(open(out / 'summary.csv')))
    assert sorted(json.loads(r['setting'])['a_vert_deg'] for r in summary) == [30.0, 35.0]
    assert 'split by every parameter that differs between the bags: a_vert_deg (35/30)' in \
        (out / 'report.md').read_text()


# -- the paper's statistics --------------------------------------------------------------

def test_statistics_interval_welch_wilson_and_bootstrap():
    trials = (summary_of('amplitude_sweep', 35.0, 0.01, [0.10, 0.12, 0.14])
              + summary_of('amplitude_sweep', 35.0, 0.0, [0.05, 0.05, 0.08]))
    summaries = analysis.summarize(trials)
    with_p = next(s for s in summaries if s.value('delta_l') == 0.01)
    d = with_p.description
    # mean +- t(0.975, 2) x 0.02 / sqrt(3), t(0.975, 2) = 4.302653
    assert (d.ci_low, d.ci_high) == pytest.approx((0.12 - 0.0496827, 0.12 + 0.0496827),
                                                  abs=1e-6)
    [ratio] = analysis.peristalsis_ratios(summaries)
    test = ratio.welch
    # Welch by hand: s1^2 = 4e-4, s2^2 = 3e-4, se = sqrt((4e-4 + 3e-4) / 3)
    se = math.sqrt(7e-4 / 3)
    assert test.t == pytest.approx(0.06 / se)
    assert test.df == pytest.approx((7e-4 / 3) ** 2 / ((4e-4 / 3) ** 2 / 2 + (3e-4 / 3) ** 2 / 2))
    assert 0.01 < test.p < 0.05
    assert test.hedges_g == pytest.approx(0.06 / math.sqrt(3.5e-4) * (1 - 3 / (4 * 6 - 9)))
    low, high = ratio.ratio_interval
    assert low < ratio.ratio < high and low > 0  # with peristalsis faster in every resample
    assert stats.wilson(3, 4) == pytest.approx((0.3006418, 0.9544127), abs=1e-6)
    row = next(r for r in analysis.summary_rows(summaries, [ratio]) if r['delta_l'] == '0.01')
    assert float(row['welch_p']) == pytest.approx(test.p, rel=1e-5)
    assert float(row['peristalsis_ratio_ci95_low']) == pytest.approx(low, rel=1e-5)


# -- any rosbag2 bag ---------------------------------------------------------------------

def write_rosbags_bag(path, gait, poses, parameters):
    """Write a rosbag2-layout bag with rosbags' own writer (not ours): pose, phase, events."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    time_msg = types['builtin_interfaces/msg/Time']

    def stamp(t):
        sec, ns = divmod(int(round(t * 1e9)), 1_000_000_000)
        return time_msg(sec=sec, nanosec=ns)

    messages = []
    t_g, cycle, phase, envelope, rate, _ = gait
    for i in range(len(t_g)):
        msg = types['sensor_msgs/msg/JointState'](
            header=types['std_msgs/msg/Header'](stamp=stamp(t_g[i]), frame_id=''),
            name=['wave_phase', 'cycle_index', 'envelope'],
            position=np.array([phase[i], cycle[i], envelope[i]]),
            velocity=np.array([rate[i], 0.0, 0.0]), effort=np.zeros(0))
        messages.append((t_g[i], '/robot/gait_phase', msg))
    for t, p, q in zip(*poses):
        msg = types['geometry_msgs/msg/PoseStamped'](
            header=types['std_msgs/msg/Header'](stamp=stamp(t), frame_id='world'),
            pose=types['geometry_msgs/msg/Pose'](
                position=types['geometry_msgs/msg/Point'](x=p[0], y=p[1], z=p[2]),
                orientation=types['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2],
                                                                  w=q[3])))
        messages.append((t, '/vrpn/robot/pose', msg))
    value_type = types['rcl_interfaces/msg/ParameterValue']

    def value(v):
        empty = {'bool_value': False, 'integer_value': 0, 'double_value': 0.0,
                 'string_value': '', 'byte_array_value': np.zeros(0, np.uint8),
                 'bool_array_value': np.zeros(0, bool),
                 'integer_array_value': np.zeros(0, np.int64),
                 'double_array_value': np.zeros(0), 'string_array_value': []}
        if isinstance(v, int):
            return value_type(type=2, **dict(empty, integer_value=v))
        return value_type(type=3, **dict(empty, double_value=float(v)))

    event = types['rcl_interfaces/msg/ParameterEvent'](
        stamp=stamp(T0), node='/robot/gait_generator',
        new_parameters=[types['rcl_interfaces/msg/Parameter'](name=k, value=value(v))
                        for k, v in parameters.items()],
        changed_parameters=[], deleted_parameters=[])
    messages.append((T0, '/parameter_events', event))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for topic, type_name in (('/robot/gait_phase', 'sensor_msgs/msg/JointState'),
                                 ('/vrpn/robot/pose', 'geometry_msgs/msg/PoseStamped'),
                                 ('/parameter_events', 'rcl_interfaces/msg/ParameterEvent')):
            connections[topic] = writer.add_connection(topic, type_name, typestore=store)
        for t, topic, msg in sorted(messages, key=lambda m: m[0]):
            writer.write(connections[topic], int(round(t * 1e9)),
                         store.serialize_cdr(msg, msg.__msgtype__))
    return path


def test_a_rosbag2_bag_written_by_rosbags_is_analysed_to_its_known_speed(tmp_path, gait):
    parameters = dict(SNAPSHOT, cycles=CYCLES)
    bag = write_rosbags_bag(tmp_path / 'rosbag2_2026_01_01-00_00_00', gait, pose_stream(gait),
                            parameters)
    result = analysis.analyze_bag(bag)
    assert not result.excluded, result.excluded
    assert result.params['a_vert_deg'] == 35.0 and result.params['cycles'] == CYCLES
    assert result.motion.cycles_counted == CYCLES
    assert result.speed == pytest.approx(KNOWN, rel=0.01)
    # a bag without the gait parameters: the setting by hand
    bare = write_rosbags_bag(tmp_path / 'bare', gait, pose_stream(gait), {})
    assert analysis.analyze_bag(bare).excluded.startswith('no setting')
    out = tmp_path / 'out'
    assert analyze_main([str(bare), '--out', str(out), '--no-figures', '--setting',
                         'a_vert_deg=30', '--setting', f'cycles={CYCLES}',
                         '--setting', 'terrain=flat']) == 0
    [row] = list(csv.DictReader(open(out / 'trials.csv')))
    assert float(row['a_vert_deg']) == 30.0 and row['cycles_counted'] == str(CYCLES)
    assert float(row['speed_bl_per_cycle']) == pytest.approx(KNOWN, rel=0.01)
    assert json.loads(row['setting'])['terrain'] == 'flat'


def test_a_bag_with_joint_targets_and_no_gait_phase_is_cut_into_cycles_by_eq_1(tmp_path, gait):
    # a lab's bag without gait_phase: the wave phase is fitted to the commanded pitches
    t_g, _, _, envelope, _, theta = gait
    names = [f'joint{i + 1}_pitch' for i in range(4)]
    a_vert = math.radians(35.0)
    pitches = np.column_stack([envelope * a_vert * np.sin(2 * math.pi * i / 4 - theta)
                               for i in range(4)])
    extra = [('/joint_targets', 'sensor_msgs/msg/JointState',
              _joint_states(t_g, pitches, names))]
    bag = write_bag(tmp_path / 'b', gait, pose_stream(gait), record=record_for(), extra=extra,
                    with_phase=False)
    result = analysis.analyze_bag(bag)
    assert not result.excluded, result.excluded
    assert result.motion.cycles_counted == CYCLES
    assert result.speed == pytest.approx(KNOWN, rel=0.01)
    assert result.motion.start_time == pytest.approx(analysis.cycle_boundaries(*gait[:5])[0],
                                                     abs=0.02)
    assert 'fitted to joint_targets' in result.notes[0]


# -- bad arguments fail before the work; no matplotlib, no figures -----------------------

def analyze_main(argv):
    from periwave_ros import analyze
    return analyze.main(argv)


@pytest.mark.parametrize('case, option', [
    ('out_is_a_file', '--out'),
    ('out_under_a_file', '--out'),
    ('out_read_only', '--out'),
    ('--max-gap=-1', '--max-gap = -1: must be above 0 s'),
    ('--max-gap=nan', '--max-gap = nan: must be a finite number'),
    ('--max-speed=0', '--max-speed = 0: must be above 0 m/s'),
    ('--max-removed=2', '--max-removed = 2: must be at most 1'),
    ('--min-real-time-factor=-0.5', '--min-real-time-factor'),
    ('--pose-jitter=inf', '--pose-jitter = inf'),
    ('--pool=a_vert', '--pool a_vert: not a parameter of a setting'),  # a typo, not ignored
])
def test_bad_arguments_fail_before_the_work_with_one_line_and_status_2(
        tmp_path, one_bag, capsys, case, option):
    bag = one_bag
    out = tmp_path / 'out'
    extra = []
    if case == 'out_is_a_file':
        out.write_text('x')
    elif case == 'out_under_a_file':
        (tmp_path / 'file').write_text('x')
        out = tmp_path / 'file' / 'out'
    elif case == 'out_read_only':
        if os.geteuid() == 0:  # root writes into a mode 0555 directory: use a read-only fs
            out = '/proc/periwave_analyze_out'
        else:
            (tmp_path / 'ro').mkdir(mode=0o555)
            out = tmp_path / 'ro' / 'out'
    else:
        extra = [case]
    capsys.readouterr()
    assert analyze_main([str(bag), '--out', str(out)] + extra) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and option in lines[0], captured.err
    assert '[1/1]' not in captured.out  # refused before any bag was read


def test_without_matplotlib_the_csvs_are_written_and_one_line_says_how_to_install(
        tmp_path, one_bag):
    bag = one_bag
    hidden = tmp_path / 'hidden' / 'matplotlib'
    hidden.mkdir(parents=True)
    (hidden / '__init__.py').write_text("raise ImportError('matplotlib hidden by the test')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(tmp_path / 'hidden'), ROOT, os.environ.get('PYTHONPATH', '')]))
    out = tmp_path / 'out'
    done = subprocess.run([sys.executable, '-m', 'periwave_ros.analyze', str(bag), '--out',
                           str(out)], capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env=env)
    assert done.returncode == 0, done.stderr
    assert 'Traceback' not in done.stderr
    notes = [line for line in done.stderr.splitlines() if 'matplotlib' in line]
    assert len(notes) == 1 and 'pip install matplotlib' in notes[0], done.stderr
    assert (out / 'trials.csv').exists() and (out / 'summary.csv').exists()
    assert not list(out.glob('*.png'))
    assert 'figures skipped' in (out / 'report.md').read_text()
