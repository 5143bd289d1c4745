"""
The gait template (Eq. 1-2), the phase-continuous generator, feasibility and parameter specs.

Pure tests: nothing here imports rclpy.
"""

from dataclasses import replace
import math
from typing import Tuple

import numpy as np
from periwave_ros.core import config
from periwave_ros.core import params as P
from periwave_ros.core.cables import cord_lengths, JointGeometry
from periwave_ros.core.feasibility import Adapter, check_ramp, check_wave, plan_slew
from periwave_ros.core.feasibility import ramp_duration, RobotLimits, shortest_ramp_time
from periwave_ros.core.gait import evaluate, GaitGenerator, slew_time, WaveParams
import pytest

PAPER_WAVE = WaveParams(a_vert=math.radians(35), delta_l=0.01, phi=3 * math.pi / 2, k=1.0,
                        l_ext=config.L_EXT_DEFAULT, frequency=0.25, num_joints=4)
DT = 0.01


@pytest.mark.parametrize('theta', [0.0, 0.3, 1.0, math.pi, 5.5])
def test_eq1_eq2(theta):
    sample = evaluate(PAPER_WAVE, theta)
    for i in range(4):
        spatial = 2 * math.pi * 1.0 * i / 4
        assert sample.alpha[i] == pytest.approx(PAPER_WAVE.a_vert * math.sin(spatial - theta))
        assert sample.length[i] == pytest.approx(
            PAPER_WAVE.l_ext - 0.01 * math.sin(spatial - theta - PAPER_WAVE.phi))


def test_analytic_derivatives_match_finite_differences():
    omega = 2 * math.pi * PAPER_WAVE.frequency
    t, h = 1.3, 1e-6
    s0 = evaluate(PAPER_WAVE, omega * (t - h))
    s1 = evaluate(PAPER_WAVE, omega * (t + h))
    mid = evaluate(PAPER_WAVE, omega * t)
    assert mid.alpha_dot == pytest.approx((s1.alpha - s0.alpha) / (2 * h), rel=1e-6)
    assert mid.length_dot == pytest.approx((s1.length - s0.length) / (2 * h), rel=1e-6)


def make_generator(**kwargs):
    limits = config.slew_limits(config.GAIT_TABLE.defaults())
    return GaitGenerator(target=PAPER_WAVE, limits=limits, **kwargs)


def cords_of(sample):
    upper, lower = cord_lengths(JointGeometry(), sample.alpha, sample.length)
    return np.concatenate([upper, lower])


def run(gen, seconds):
    out = []
    for _ in range(int(round(seconds / DT))):
        out.append(gen.step(DT))
    return out


def max_cord_step(samples):
    cords = np.array([cords_of(s) for s in samples])
    return float(np.max(np.abs(np.diff(cords, axis=0))))


def test_generator_follows_eq1_eq2_in_steady_state():
    gen = make_generator(ramp_time=0.5)
    gen.start()
    run(gen, 1.0)
    sample = gen.step(DT)
    expected = evaluate(PAPER_WAVE, gen.state.theta)
    assert sample.alpha == pytest.approx(expected.alpha, abs=1e-12)
    assert sample.length == pytest.approx(expected.length, abs=1e-12)


def test_stopped_generator_holds_neutral_pose():
    gen = make_generator()
    for sample in run(gen, 0.5):
        assert np.all(sample.alpha == 0.0)
        assert np.all(sample.length == PAPER_WAVE.l_ext)


@pytest.mark.parametrize('change', [
    {'phi': math.pi},                      # the paper's worst phase
    {'phi': 0.0},                          # crosses 2pi == 0 the short way
    {'a_vert': math.radians(60)},
    {'a_vert': 0.0},
    {'delta_l': 0.0},                      # switch to the pitch-only gait mid-trial
    {'frequency': 0.2},
    {'k': 1.5},
    {'l_ext': 0.025},
])
def test_live_change_never_steps_a_cord(change):
    """No tick-to-tick cord change exceeds twice the steady-state largest one."""
    gen = make_generator(ramp_time=0.5)
    gen.start()
    run(gen, 1.0)
    steady = max_cord_step(run(gen, 4.0))  # one full cycle at 0.25 Hz
    gen.set_target(replace(PAPER_WAVE, **change))
    during = run(gen, 8.0)
    assert max_cord_step(during) <= 2 * steady
    for name, value in change.items():  # and the change did arrive
        assert getattr(gen.effective, name) == pytest.approx(value)


def test_frequency_change_keeps_phase_continuous():
    gen = make_generator(ramp_time=0.5)
    gen.start()
    run(gen, 1.0)
    theta_before = gen.state.theta
    gen.set_target(replace(PAPER_WAVE, frequency=0.1))
    gen.step(DT)
    # the phase moved by about omega * dt, not by (omega_new - omega_old) * t
    assert gen.state.theta - theta_before == pytest.approx(2 * math.pi * 0.25 * DT, rel=0.01)


def test_start_ramps_in_and_stop_returns_to_neutral_without_jump():
    gen = make_generator(ramp_time=1.0)
    gen.start()
    first = gen.step(DT)
    assert np.max(np.abs(first.alpha)) < 1e-3  # starts at (almost) the neutral pose
    samples = [first] + run(gen, 3.0)
    gen.stop()
    samples += run(gen, 1.5)
    assert gen.at_rest
    assert np.all(samples[-1].alpha == 0.0)
    assert samples[-1].length == pytest.approx(np.full(4, PAPER_WAVE.l_ext))
    steady = max_cord_step(run(replace_gen_running(), 4.0))
    assert max_cord_step(samples) <= 2 * steady


def replace_gen_running():
    gen = make_generator(ramp_time=0.5)
    gen.start()
    run(gen, 1.0)
    return gen


def test_cycles_parameter_runs_n_cycles_then_stops_at_neutral():
    gen = make_generator(ramp_time=0.5, cycles=2)
    gen.start()
    run(gen, 2 * 4.0 + 0.2)  # two cycles at 0.25 Hz
    assert not gen.state.running and gen.state.finished_cycles
    run(gen, 0.6)
    assert gen.at_rest and gen.state.cycle_index == 2


def test_apply_at_cycle_boundary_holds_change_until_cycle_ends():
    gen = make_generator(ramp_time=0.5, apply_at_cycle_boundary=True)
    gen.start()
    run(gen, 1.0)
    cycle = gen.state.cycle_index
    gen.set_target(replace(PAPER_WAVE, phi=math.pi))
    while gen.state.cycle_index == cycle:
        gen.step(DT)
        if gen.state.cycle_index == cycle:
            assert gen.effective.phi == pytest.approx(PAPER_WAVE.phi)
    run(gen, 5.0)
    assert gen.effective.phi == pytest.approx(math.pi)


LIMITS = RobotLimits()


@pytest.mark.parametrize('change,parameter', [
    ({'a_vert': math.radians(80), 'frequency': 0.25}, 'max_pulley_speed'),
    ({'delta_l': 0.015}, 'joint_length_min'),
    ({'l_ext': 0.03}, 'joint_length_max'),
    ({'a_vert': math.radians(80), 'phi': math.pi, 'frequency': 0.02}, 'fold pitch of Eq. 3'),
    ({'a_vert': math.radians(95)}, 'pitch_limit_deg'),
])
def test_feasibility_names_the_broken_bound(change, parameter):
    violations = check_wave(replace(PAPER_WAVE, **change), JointGeometry(), LIMITS)
    assert any(parameter in v.parameter for v in violations)
    assert parameter in str(violations[0]) or parameter in ' '.join(map(str, violations))


def test_cord_minimum_is_checked():
    tight = replace(LIMITS, cord_min=0.06)
    violations = check_wave(PAPER_WAVE, JointGeometry(), tight)
    assert [v.parameter for v in violations][:1] == ['cord_length_min']
    assert '0.06' in str(violations[0])


@pytest.mark.parametrize('a_vert_deg', [10, 35, 70, 80])
@pytest.mark.parametrize('delta_l', [0.0, 0.01])
def test_paper_amplitude_sweep_feasible_at_paper_frequency(a_vert_deg, delta_l):
    wave = replace(PAPER_WAVE, a_vert=math.radians(a_vert_deg), delta_l=delta_l,
                   frequency=config.PAPER_FREQUENCY)
    assert check_wave(wave, JointGeometry(), LIMITS) == []


@pytest.mark.parametrize('phi_eighths', range(8))
def test_paper_phase_sweep_feasible(phi_eighths):
    wave = replace(PAPER_WAVE, phi=phi_eighths * math.pi / 4, frequency=config.PAPER_FREQUENCY)
    assert check_wave(wave, JointGeometry(), LIMITS) == []


# -- the start/stop ramp (issue 10, item 2) ----------------------------------------------------
BRISK = replace(PAPER_WAVE, frequency=0.15)


def peak_pulley_speed_of_stops(wave, ramp_time, adapt=None, stops=12):
    """Play the generator, stop it at ``stops`` phases of a cycle: fastest pulley [rad/s]."""
    fastest = 0.0
    for index in range(stops):
        gen = GaitGenerator(target=wave, limits=config.slew_limits(config.GAIT_TABLE.defaults()),
                            ramp_time=ramp_time, adapt=adapt)
        gen.start()
        walk = run(gen, gen.state.ramp_duration + index / stops / wave.frequency)
        gen.stop()
        out = run(gen, gen.state.ramp_duration + DT)
        cords = np.array([cords_of(s) for s in walk + out])
        fastest = max(fastest, float(np.max(np.abs(np.diff(cords, axis=0)))) / DT
                      / LIMITS.pulley_radius)
    return fastest


@pytest.mark.parametrize('wave, shortest', [
    (BRISK, 1.12),                                        # 35 deg at 0.15 Hz
    (replace(BRISK, frequency=config.PAPER_FREQUENCY), 1.04),
    (replace(BRISK, a_vert=math.radians(80), frequency=config.PAPER_FREQUENCY), 1.64),
    (replace(BRISK, a_vert=0.0, delta_l=0.0), 0.0),       # nothing moves: any ramp
    (replace(BRISK, a_vert=math.radians(80)), math.inf),  # the wave alone is too fast
])
def test_shortest_ramp_time(wave, shortest):
    assert shortest_ramp_time(wave, JointGeometry(), LIMITS) == pytest.approx(shortest, abs=0.01)


@pytest.mark.parametrize('factor, feasible', [
    (0.5, False), (0.9, False), (1.01, True), (2.0, True),
])
def test_check_ramp_around_the_shortest_ramp_time(factor, feasible):
    shortest = shortest_ramp_time(BRISK, JointGeometry(), LIMITS)
    found = check_ramp(BRISK, factor * shortest, JointGeometry(), LIMITS)
    assert (found == []) == feasible, [str(v) for v in found]
    if not feasible:
        assert found[0].parameter == 'max_pulley_speed'
        assert 'start/stop ramp' in str(found[0])


def test_the_ramp_check_matches_what_the_generator_plays():
    # a stop with the shortest ramp stays within the bound; one a fifth shorter passes it
    shortest = shortest_ramp_time(BRISK, JointGeometry(), LIMITS)
    assert peak_pulley_speed_of_stops(BRISK, 1.01 * shortest) <= LIMITS.pulley_speed_max
    assert peak_pulley_speed_of_stops(BRISK, 0.8 * shortest) > 1.05 * LIMITS.pulley_speed_max


@pytest.mark.parametrize('changes, fragment', [
    ({'ramp_time': 0.1}, None),            # ramp_time is a minimum: the ramps stretch
    ({'ramp_time': 1.0}, None),
    ({'a_vert_deg': 80.0, 'ramp_time': 0.1}, None),
    ({'a_vert_deg': 80.0}, None),
    # a wave within max_pulley_speed by a hair would need a ramp of minutes: refused
    ({'a_vert_deg': 50.0, 'frequency': 0.15, 'phi': 'at the bound'},
     'phi=0.114 rad, a_vert_deg=50, delta_l=0.01 m, l_ext=0.015 m, k=1, frequency=0.15 Hz) '
     'is too close to max_pulley_speed = 4.775 rad/s: a start/stop ramp on it would have to '
     'last '),
])
def test_ramp_time_is_a_minimum_and_only_a_wave_at_the_bound_is_refused(changes, fragment):
    table = config.GAIT_TABLE
    if changes.get('phi') == 'at the bound':
        changes = dict(changes, phi=phi_at_the_bound(changes))
    if fragment is None:
        table.candidate(table.defaults(), changes)
        return
    with pytest.raises(P.ParamError) as info:
        table.candidate(table.defaults(), changes)
    assert fragment in str(info.value)
    assert 'longer than the longest ramp_time 60 s' in str(info.value)


def phi_at_the_bound(changes):
    """Return the largest phi in [0, pi/16] whose wave check_wave still finds feasible."""
    values = config.GAIT_TABLE.defaults().replace(**dict(changes, phi=0.0))
    wave, limits = config.wave_params(values), config.robot_limits(values)
    low, high = 0.0, math.pi / 16  # 0 is feasible at 50 deg and 0.15 Hz, pi/16 is not
    for _ in range(60):
        mid = 0.5 * (low + high)
        if check_wave(replace(wave, phi=mid), JointGeometry(), limits):
            high = mid
        else:
            low = mid
    return low


# -- the generator sets its own speeds (issue 21, item 3) ---------------------------------------
ADAPTER = Adapter(JointGeometry(), LIMITS)


@pytest.mark.parametrize('wave, ramp_time, duration', [
    (BRISK, 0.5, 1.14),                    # needs 1.12 s: + 2 %, rounded up to 10 ms
    (BRISK, 1.0, 1.14),
    (BRISK, 1.2, 1.2),                     # long enough: ramp_time itself
    (BRISK, 3.0, 3.0),
    (replace(BRISK, phi=math.pi), 1.5, 1.91),
    (replace(BRISK, phi=math.pi), 2.0, 2.0),
    (replace(BRISK, phi=math.pi, a_vert=math.radians(40)), 2.0, 2.17),
    (replace(BRISK, a_vert=0.0, delta_l=0.0), 0.1, 0.1),   # nothing moves
    (replace(BRISK, a_vert=math.radians(80)), 2.0, 60.0),  # too fast by itself: the longest
])
def test_a_ramp_lasts_ramp_time_or_what_the_wave_needs(wave, ramp_time, duration):
    assert ramp_duration(wave, ramp_time, JointGeometry(), LIMITS) == pytest.approx(duration)


@pytest.mark.parametrize('wave, ramp_time', [
    (BRISK, 0.3),
    (replace(BRISK, phi=math.pi, a_vert=math.radians(40)), 2.0),
])
def test_a_stretched_ramp_keeps_every_pulley_within_its_bound(wave, ramp_time):
    # the same stops with the ramp_time asked for pass the bound: the check can fail
    assert peak_pulley_speed_of_stops(wave, ramp_time) > LIMITS.pulley_speed_max
    assert peak_pulley_speed_of_stops(wave, ramp_time, ADAPTER) <= LIMITS.pulley_speed_max


def play(gen, seconds, every=None):
    """Step ``gen``; return the samples (calling ``every(gen, index)`` before each step)."""
    out = []
    for index in range(int(round(seconds / DT))):
        if every is not None:
            every(gen, index)
        out.append(gen.step(DT))
    return out


def peak_pulley_speed(samples):
    """Fastest pulley [rad/s] over consecutive samples (finite differences of the cords)."""
    cords = np.array([cords_of(s) for s in samples])
    return float(np.max(np.abs(np.diff(cords, axis=0)))) / DT / LIMITS.pulley_radius


BRISK_PI = replace(BRISK, phi=math.pi, a_vert=math.radians(40))


@pytest.mark.parametrize('start, change, slowed, full_rate_passes', [
    # ends feasible; at full rate the slew of phi adds speed on the way: slowed to ~0.78
    (BRISK, {'phi': 0.0}, True, True),
    # slowed near the end, close to the bound (at full rate only some phases pass it there)
    (BRISK, {'a_vert': math.radians(60)}, True, False),
    (replace(BRISK, phi=math.pi), {'k': -1.0}, True, True),
    (replace(BRISK, phi=math.pi), {'l_ext': 0.02}, True, True),
    (BRISK, {'phi': math.pi}, False, False),
    (BRISK, {'a_vert': math.radians(20)}, False, False),
    (BRISK, {'frequency': 0.17}, False, False),
    (BRISK_PI, {'delta_l': 0.0}, False, False),     # the pitch-only change
])
def test_a_slew_is_slowed_until_its_way_keeps_every_pulley_within_its_bound(
        start, change, slowed, full_rate_passes):
    limits = config.slew_limits(config.GAIT_TABLE.defaults())
    target = replace(start, **change)
    plan = plan_slew(start, target, limits, JointGeometry(), LIMITS)
    assert plan.violations == [] and not plan.too_long
    assert (plan.slew.fraction < 1.0) == slowed
    assert plan.slew.duration == pytest.approx(plan.slew.fastest / plan.slew.fraction)
    for name in ('a_vert', 'delta_l', 'phi', 'k', 'l_ext', 'frequency'):  # never faster
        assert getattr(plan.slew.rates, name) <= getattr(limits, name)
    # played by the generator at steady state, the pulleys keep within their bound; played at
    # the full rates instead they pass it (the plan covers every phase the change may come at,
    # one run meets only some)
    speeds = []
    for adapt in (ADAPTER, None):
        gen = GaitGenerator(target=start, limits=limits, ramp_time=3.0, adapt=adapt)
        gen.start()
        play(gen, 3.0)
        steady = play(gen, 1.0)[-1:]
        gen.set_target(target)
        speeds.append(peak_pulley_speed(steady + play(gen, plan.slew.duration + 0.5)))
        assert gen.effective == target  # it arrived
    assert speeds[0] <= LIMITS.pulley_speed_max
    assert (speeds[1] > LIMITS.pulley_speed_max) == full_rate_passes, speeds


@pytest.mark.parametrize('start, target, slew, fragment', [
    # a length out of the joint's travel while delta_l arrives before l_ext: at any speed
    (replace(BRISK, l_ext=0.03, delta_l=0.0), replace(BRISK, l_ext=0.02, delta_l=0.015),
     {'delta_l': 0.015}, 'joint length 0.04 m at joint 3 on the way exceeds joint_length_max'),
    # phi 0 and pi/4 are feasible at 50 deg, the phases between are too fast by themselves
    (replace(BRISK, a_vert=math.radians(50), phi=0.0),
     replace(BRISK, a_vert=math.radians(50), phi=math.pi / 4), {},
     'pulley speed 4.808 rad/s at joint 2 upper cord on the way exceeds max_pulley_speed'),
])
def test_what_no_slower_slew_can_fix_is_a_violation(start, target, slew, fragment):
    limits = replace(config.slew_limits(config.GAIT_TABLE.defaults()), **slew)
    assert check_wave(start, JointGeometry(), LIMITS) == []
    assert check_wave(target, JointGeometry(), LIMITS) == []
    plan = plan_slew(start, target, limits, JointGeometry(), LIMITS)
    assert fragment in str(plan.violations[0]), [str(v) for v in plan.violations]


def test_a_slew_to_a_wave_at_the_bound_would_take_too_long():
    values = config.GAIT_TABLE.defaults().replace(a_vert_deg=50.0, frequency=0.15, phi=0.0)
    wave = config.wave_params(values)
    target = replace(wave, phi=phi_at_the_bound({'a_vert_deg': 50.0, 'frequency': 0.15}))
    plan = plan_slew(wave, target, config.slew_limits(values), JointGeometry(),
                     config.robot_limits(values))
    assert plan.too_long and plan.violations == []


def test_a_stop_during_a_slew_holds_the_wave_while_it_ramps_out():
    # the case: phi = pi, 40 deg, ramp_time 3 s; delta_l -> 0, then a stop mid-slew
    limits = config.slew_limits(config.GAIT_TABLE.defaults())
    gen = GaitGenerator(target=BRISK_PI, limits=limits, ramp_time=3.0, adapt=ADAPTER)
    gen.start()
    walk = play(gen, 4.0)
    gen.set_target(replace(BRISK_PI, delta_l=0.0))
    walk += play(gen, 0.5)
    frozen = gen.effective
    assert 0.0 < frozen.delta_l < 0.01
    gen.stop()
    assert gen.state.ramp_duration == 3.0
    out = []
    for _ in range(int(round(3.0 / DT))):
        out.append(gen.step(DT))
        if gen.state.envelope > 0.0:
            assert gen.effective == frozen  # the slew waits for the ramp
    rest = play(gen, 2.0)
    assert gen.at_rest and gen.effective.delta_l == 0.0  # and goes on at rest
    assert peak_pulley_speed(walk + out + rest) <= LIMITS.pulley_speed_max


def test_a_change_during_a_slew_is_taken_from_where_the_gait_is():
    limits = config.slew_limits(config.GAIT_TABLE.defaults())
    gen = GaitGenerator(target=BRISK_PI, limits=limits, ramp_time=3.0, adapt=ADAPTER)
    gen.start()
    walk = play(gen, 4.0)
    gen.set_target(replace(BRISK_PI, delta_l=0.0))
    walk += play(gen, 0.5)
    here = gen.effective
    second = replace(BRISK_PI, delta_l=0.0, a_vert=math.radians(30))
    gen.set_target(second)
    assert gen.slew == ADAPTER.slew(here, second, limits)
    assert gen.slew.fastest == pytest.approx(slew_time(here, second, limits))
    assert gen.state.slew_duration == gen.slew.duration
    walk += play(gen, gen.slew.duration + 0.1)
    assert gen.effective == second and gen.slew is None and gen.state.slew_duration == 0.0
    gen.stop()
    walk += play(gen, 3.5)
    assert peak_pulley_speed(walk) <= LIMITS.pulley_speed_max


# -- parameter specs -------------------------------------------------------------------------

@pytest.mark.parametrize('changes,fragment', [
    ({'a_vert_deg': 95.0}, 'a_vert_deg = 95.0: above the maximum 90 deg'),
    ({'a_vert_deg': -1}, 'a_vert_deg = -1.0: below the minimum 0 deg'),
    ({'phi': 'pi'}, "phi = 'pi': expected a number"),
    ({'frequency': float('nan')}, 'must be a finite number'),
    ({'cycles': 1.5}, 'cycles = 1.5: expected an integer'),
    ({'a_vert_deg': 80.0, 'frequency': 0.25}, 'max_pulley_speed = 4.775 rad/s'),
    ({'a_vert_deg': 80}, None),  # feasible at the paper frequency
    ({'no_such': 1}, 'no_such = 1: no such parameter'),
])
def test_gait_parameter_checks(changes, fragment):
    current = config.GAIT_TABLE.defaults()
    if fragment is None:
        config.GAIT_TABLE.candidate(current, changes)
        return
    with pytest.raises(P.ParamError) as info:
        config.GAIT_TABLE.candidate(current, changes)
    assert fragment in str(info.value)


def test_integers_are_accepted_for_floats():
    snapshot = config.GAIT_TABLE.candidate(config.GAIT_TABLE.defaults(), {'a_vert_deg': 40})
    assert snapshot.a_vert_deg == 40.0 and isinstance(snapshot.a_vert_deg, float)


def test_snapshot_is_immutable():
    snapshot = config.GAIT_TABLE.defaults()
    with pytest.raises(AttributeError):
        snapshot.phi = 0.0


@pytest.mark.parametrize('changes,fragment', [
    ({'motor_names': ['a'] * 8}, 'names must be unique'),
    ({'motor_names': ['a', 'b']}, 'needs 8 entries'),
    ({'motor_directions': [1, 0, 1, 1, 1, 1, 1, 1]}, 'each entry must be 1 or -1'),
    ({'motor_cords': ['joint1_upper'] * 8}, 'must name every cord'),
    ({'geometry_l_c': 0.05}, 'must be below geometry_d'),
])
def test_kinematics_parameter_checks(changes, fragment):
    with pytest.raises(P.ParamError) as info:
        config.KINEMATICS_TABLE.candidate(config.KINEMATICS_TABLE.defaults(), changes)
    assert fragment in str(info.value)


def test_defaults_of_both_tables_are_valid():
    config.GAIT_TABLE.candidate(config.GAIT_TABLE.defaults(), {})
    config.KINEMATICS_TABLE.candidate(config.KINEMATICS_TABLE.defaults(), {})


def test_paper_defaults():
    p = config.GAIT_TABLE.defaults()
    assert p.phi == pytest.approx(3 * math.pi / 2)
    assert p.k == 1.0 and p.delta_l == 0.01 and p.num_joints == 4
    assert 2 * math.pi * p.frequency == pytest.approx(1 / (2 * math.pi))


def test_pause_freezes_the_pose_and_resume_continues_without_jump():
    gen = make_generator(ramp_time=0.5)
    gen.start()
    walk = run(gen, 2.0)
    assert gen.pause() and not gen.pause()
    held = run(gen, 1.0)
    for sample in held:  # frozen exactly where it was, at rest
        assert sample.alpha == pytest.approx(walk[-1].alpha, abs=1e-12)
        assert np.all(sample.alpha_dot == 0.0)
    assert gen.start()  # resume
    resumed = run(gen, 3.0)
    steady = max_cord_step(run(replace_gen_running(), 4.0))
    assert max_cord_step(walk[-1:] + held + resumed) <= 2 * steady
    assert gen.state.running and not gen.state.paused


def test_stop_from_pause_ramps_out_to_neutral():
    gen = make_generator(ramp_time=0.5)
    gen.start()
    run(gen, 2.0)
    gen.pause()
    held = run(gen, 0.2)
    assert gen.stop()
    out = run(gen, 1.0)
    assert gen.at_rest
    steady = max_cord_step(run(replace_gen_running(), 4.0))
    assert max_cord_step(held[-1:] + out) <= 2 * steady


def test_pause_at_rest_is_refused():
    assert not make_generator().pause()


def test_snapshot_is_a_typed_dataclass_with_a_field_per_spec():
    import dataclasses
    snapshot = config.GAIT_TABLE.defaults()
    fields = {f.name: f.type for f in dataclasses.fields(snapshot)}
    assert list(fields) == list(config.GAIT_TABLE.specs)
    assert fields['a_vert_deg'] is float and fields['cycles'] is int
    assert fields['autostart'] is bool
    kinematics = {f.name: f.type for f in dataclasses.fields(config.KINEMATICS_TABLE.defaults())}
    assert kinematics['motor_names'] == Tuple[str, ...]
    with pytest.raises(AttributeError):
        snapshot.no_such_parameter
    assert snapshot['phi'] == snapshot.phi and dict(snapshot)['cycles'] == 0
    assert snapshot.replace(phi=1.0).phi == 1.0 and snapshot.phi != 1.0
