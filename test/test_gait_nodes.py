"""
gait_generator and cable_kinematics through rclpy: real topics, services, parameters.

The nodes run with ``use_sim_time`` and the test publishes ``/clock`` in exact 10 ms steps,
so every tick is at a known instant and the checks do not depend on machine load.
"""

import math
import signal
import subprocess
import sys
import time

from harness import Harness, SimClock, stamp_s
import numpy as np
from periwave_ros.cable_kinematics import CableKinematicsNode
from periwave_ros.core import config
from periwave_ros.core.cables import cord_lengths, invert, JointGeometry
from periwave_ros.core.feasibility import ramp_duration
from periwave_ros.core.params import ParamError
from periwave_ros.gait_generator import DuplicateNodeError, GaitGeneratorNode
from periwave_ros.qos import LATCHED
import pytest
from rcl_interfaces.msg import Log, ParameterType
from rcl_interfaces.srv import DescribeParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from test_dynamixel_bridge import subprocess_env

TICK = 0.01
FREQ = 0.15  # Hz: brisk, and feasible for every phi at 35 deg with delta_l = 1 cm
# the start/stop ramp: at FREQ and 35 deg a ramp of 1.13 s or less would pass max_pulley_speed
# (the envelope's slope adds to the wave's speed), and phi = pi needs 1.87 s
RAMP = 2.0
PAPER = JointGeometry()


def overrides(**values):
    values.setdefault('use_sim_time', True)
    values.setdefault('duplicate_check_time', 0.0)  # the tests of it set it
    return [Parameter(name, value=value) for name, value in values.items()]


class Rig:
    """gait_generator + cable_kinematics + probe, ticking on a simulated clock."""

    def __init__(self, context, **gait_params):
        gait_params.setdefault('frequency', FREQ)
        gait_params.setdefault('ramp_time', RAMP)
        self.gait = GaitGeneratorNode(context=context,
                                      parameter_overrides=overrides(**gait_params))
        self.kin = CableKinematicsNode(context=context, parameter_overrides=overrides())
        self.h = Harness(context, self.gait, self.kin)
        self.clock = SimClock(self.h)
        self.targets = self.h.collect(JointState, 'joint_targets', depth=1000)
        self.phases = self.h.collect(JointState, 'gait_phase', depth=1000)
        self.cables = self.h.collect(JointState, 'cable_lengths', depth=1000)
        self.goals = self.h.collect(JointState, 'motor_goals', depth=1000)
        self.h.spin_until(lambda: (self.gait.count_publishers('/clock') > 0
                                   and self.kin.count_publishers('joint_targets') > 0
                                   and self.gait.count_subscribers('joint_targets') >= 2),
                          10, 'graph to connect')

    def tick(self, count=1):
        """Advance the clock ``count`` ticks, waiting for each tick's cable lengths."""
        for _ in range(count):
            before = len(self.cables)
            self.clock.advance(TICK)
            self.h.spin_until(lambda: len(self.cables) > before, 5, 'a tick of cable_lengths')

    def advance_until(self, predicate, seconds, what):
        """Advance the clock tick by tick (not waiting for cable_lengths) until predicate()."""
        for _ in range(int(round(seconds / TICK))):
            if predicate():
                return
            self.clock.advance(TICK)
            self.h.spin_for(0.01)
        assert predicate(), f'{what} within {seconds} s'

    def run(self, seconds):
        start = len(self.cables)
        self.tick(int(round(seconds / TICK)))
        return self.cables[start:]

    def close(self):
        self.h.close()


@pytest.fixture
def rig(rclpy_context):
    made = []

    def make(**params):
        made.append(Rig(rclpy_context, **params))
        return made[-1]
    yield make
    for r in made:
        r.close()


def max_step(cable_msgs):
    lengths = np.array([m.position for m in cable_msgs])
    return float(np.max(np.abs(np.diff(lengths, axis=0))))


def test_joint_targets_follow_eq1_eq2_at_their_stamps(rig):
    r = rig(autostart=True)
    r.run(RAMP + 0.1)  # past the ramp
    start = len(r.targets)
    r.run(2.0)
    a_vert = math.radians(35.0)
    phi, l_ext, n = 3 * math.pi / 2, config.L_EXT_DEFAULT, 4
    names = [f'joint{j}_pitch' for j in range(1, 5)] + [f'joint{j}_length' for j in range(1, 5)]
    phases = {stamp_s(p): p for p in r.phases}
    previous = None
    for msg in r.targets[start:]:
        assert list(msg.name) == names
        phase = phases[stamp_s(msg)]
        assert phase.position[2] == 1.0  # full envelope
        theta = phase.position[0]
        for i in range(n):
            arg = 2 * math.pi * 1.0 * i / n - theta
            assert msg.position[i] == pytest.approx(a_vert * math.sin(arg), abs=1e-12)
            assert msg.position[n + i] == pytest.approx(
                l_ext - 0.01 * math.sin(arg - phi), abs=1e-12)
            omega = 2 * math.pi * FREQ
            assert msg.velocity[i] == pytest.approx(-a_vert * omega * math.cos(arg), abs=1e-9)
            assert msg.velocity[n + i] == pytest.approx(0.01 * omega * math.cos(arg - phi),
                                                        abs=1e-9)
        if previous is not None:  # the phase advances by omega * (stamp difference)
            dtheta = math.remainder(theta - previous[1], 2 * math.pi)
            assert dtheta == pytest.approx(2 * math.pi * FREQ * (stamp_s(msg) - previous[0]),
                                           abs=1e-9)
        previous = (stamp_s(msg), theta)


def test_kinematics_output_matches_eq3(rig):
    r = rig(autostart=True)
    r.run(0.5)
    by_stamp = {stamp_s(t): t for t in r.targets}
    checked = 0
    for cab in r.cables[-50:]:
        target = by_stamp[stamp_s(cab)]
        for j in range(4):
            upper, lower = cord_lengths(PAPER, target.position[j], target.position[4 + j])
            pair = [f'joint{j + 1}_upper', f'joint{j + 1}_lower']
            assert list(cab.name[2 * j:2 * j + 2]) == pair
            assert cab.position[2 * j] == pytest.approx(float(upper), abs=1e-12)
            assert cab.position[2 * j + 1] == pytest.approx(float(lower), abs=1e-12)
        checked += 1
    assert checked == 50
    goal = r.goals[-1]
    cab = {stamp_s(c): c for c in r.cables}[stamp_s(goal)]
    assert list(goal.name) == [f'motor{i}' for i in range(1, 9)]
    reference = PAPER.d + config.L_EXT_DEFAULT
    for i in range(8):  # default mapping: motor i+1 spools cord i, direction +1, no offset
        assert goal.position[i] == pytest.approx((cab.position[i] - reference) / 0.005)
        assert goal.velocity[i] == pytest.approx(cab.velocity[i] / 0.005)


def test_motor_states_become_joint_states_through_the_inverse(rig):
    r = rig()
    states = r.h.collect(JointState, 'joint_states')
    pub = r.h.probe.create_publisher(JointState, 'motor_states', 10)
    r.h.spin_until(lambda: pub.get_subscription_count() > 0, 5, 'kinematics to subscribe')
    alpha = [0.3, -0.2, 0.6, 0.0]
    length = [0.012, 0.02, 0.009, 0.015]
    reference = PAPER.d + config.L_EXT_DEFAULT
    angles = []
    for j in range(4):
        upper, lower = cord_lengths(PAPER, alpha[j], length[j])
        angles += [(float(upper) - reference) / 0.005, (float(lower) - reference) / 0.005]
    msg = JointState(name=[f'motor{i}' for i in range(1, 9)], position=angles)
    pub.publish(msg)
    r.h.spin_until(lambda: states, 5, 'joint_states')
    assert states[-1].position[:4] == pytest.approx(alpha, abs=1e-9)
    assert states[-1].position[4:] == pytest.approx(length, abs=1e-9)


@pytest.mark.parametrize('name,value,expected', [
    ('a_vert_deg', 40, 40.0),         # an integer, as `ros2 param set ... 40` sends it
    ('phi', math.pi, math.pi),
    ('delta_l', 0.0, 0.0),            # the pitch-only robot
    ('frequency', 0.1, 0.1),
    ('cycles', 3, 3),
    ('apply_at_cycle_boundary', True, True),
    ('k', -1.0, -1.0),                # the reverse wave (tail to head)
])
def test_set_parameters_service_accepts_good_values(rig, name, value, expected):
    r = rig()
    result, = r.h.set_params('gait_generator', **{name: value})
    assert result.successful, result.reason
    assert r.h.get_params('gait_generator', name) == [expected]


@pytest.mark.parametrize('name,value,fragments', [
    # out of a descriptor range: rclpy's own range check answers, naming value and bounds
    ('a_vert_deg', 95.0, ['a_vert_deg', '95', 'Max: 90']),
    ('a_vert_deg', -5, ['a_vert_deg', '-5', 'Min: 0']),
    ('phi', 7.0, ['phi', '7', 'Max: 6.28']),
    ('k', -4.5, ['k', '-4.5', 'Min: -4']),
    # infeasible combinations: the on-set check names the bound the wave would break
    ('frequency', 0.5, ['frequency = 0.5', 'max_pulley_speed = 4.775 rad/s']),
    ('delta_l', 0.015, ['delta_l = 0.015', 'joint_length_min = 0.005 m']),
    ('phi', 'half', ["phi = 'half'", 'expected a number']),   # wrong type
    ('cycles', 2.5, ['cycles = 2.5', 'expected an integer']),
    ('publish_rate', 50.0, ['read-only', 'publish_rate']),
    ('num_joints', 5, ['read-only', 'num_joints']),
])
def test_set_parameters_service_refuses_bad_values(rig, name, value, fragments):
    r = rig(autostart=True)
    r.run(RAMP + 0.1)
    before = r.h.get_params('gait_generator', name)
    effective = r.gait.generator.effective
    result, = r.h.set_params('gait_generator', **{name: value})
    assert not result.successful
    for fragment in fragments:
        assert fragment in result.reason, result.reason
    r.run(0.2)
    assert r.h.get_params('gait_generator', name) == before
    assert r.gait.generator.effective == effective  # the running gait is untouched
    assert r.gait.generator.target == effective


@pytest.mark.parametrize('name,value,start', [
    ('phi', math.pi, {}),
    ('phi', 0.0, {'a_vert_deg': 25.0}),  # crosses 2pi = 0 the short way
    ('a_vert_deg', 20.0, {}),
    ('a_vert_deg', 45, {}),
    ('delta_l', 0.0, {}),
    ('delta_l', 0.005, {}),
    ('frequency', 0.1, {}),
    ('frequency', 0.2, {}),
])
def test_live_change_never_jumps_a_cord(rig, name, value, start):
    r = rig(autostart=True, **start)
    r.run(RAMP + 0.1)
    steady = max_step(r.run(1.0 / FREQ))  # one whole steady cycle
    result, = r.h.set_params('gait_generator', **{name: value})
    assert result.successful, result.reason
    during = r.run(6.0)
    assert max_step(during) <= 2.0 * steady
    assert max_step(r.cables[-2 - len(during):]) <= 2.0 * steady  # across the change too
    spec_value = config.wave_params(r.gait._params.values)
    assert r.gait.generator.effective == spec_value  # the change fully arrived


def test_start_from_rest_and_stop_return_to_neutral_without_jump(rig):
    r = rig()
    rest = r.run(0.3)
    neutral = [PAPER.d + config.L_EXT_DEFAULT] * 8
    assert rest[-1].position == pytest.approx(neutral, abs=1e-15)  # stopped: neutral pose
    response = r.h.call(Trigger, '/gait_generator/start', Trigger.Request())
    assert response.success
    walk = r.run(1.0 / FREQ + RAMP)
    response = r.h.call(Trigger, '/gait_generator/stop', Trigger.Request())
    assert response.success and 'neutral' in response.message
    stop = r.run(RAMP + 0.2)
    assert stop[-1].position == pytest.approx(neutral, abs=1e-15)
    assert r.gait.generator.at_rest
    steady = max_step(walk[int((RAMP + 0.1) / TICK):])
    assert max_step(rest[-1:] + walk) <= 2.0 * steady
    assert max_step(walk[-1:] + stop) <= 2.0 * steady
    again = r.h.call(Trigger, '/gait_generator/stop', Trigger.Request())
    assert not again.success


def test_cycles_parameter_ends_in_neutral_pose(rig):
    r = rig(autostart=True, cycles=1)
    r.run(1.0 / FREQ + RAMP + 0.2)
    assert r.gait.generator.at_rest
    assert r.phases[-1].position[1] == 1.0  # one cycle counted
    assert r.targets[-1].position[:4] == pytest.approx([0.0] * 4, abs=0.0)


def test_bad_start_up_value_fails_with_reason(rclpy_context):
    with pytest.raises(ParamError) as info:
        GaitGeneratorNode(context=rclpy_context,
                          parameter_overrides=overrides(a_vert_deg=80.0, frequency=0.2))
    assert 'max_pulley_speed' in str(info.value)


def test_integer_on_command_line_is_a_float(rclpy_context):
    node = GaitGeneratorNode(context=rclpy_context, parameter_overrides=overrides(a_vert_deg=40))
    try:
        assert node.get_parameter('a_vert_deg').value == 40.0
        assert node.get_parameter('a_vert_deg').type_ == Parameter.Type.DOUBLE
    finally:
        node.destroy_node()


def test_round_trip_of_measured_pose_matches_inverse():
    # the kinematics node's inverse is the core's: one pose, by hand
    upper, lower = cord_lengths(PAPER, 0.5, 0.01)
    assert invert(PAPER, float(upper), float(lower)) == pytest.approx((0.5, 0.01), abs=1e-9)


def test_a_motor_missing_from_motor_states_leaves_only_its_joint_out(rig):
    r = rig()
    states = r.h.collect(JointState, 'joint_states')
    pub = r.h.probe.create_publisher(JointState, 'motor_states', 10)
    r.h.spin_until(lambda: pub.get_subscription_count() > 0, 5, 'kinematics to subscribe')
    names = [f'motor{i}' for i in range(1, 9) if i != 4]  # motor4 = joint2's lower cord
    pub.publish(JointState(name=names, position=[0.0] * 7))
    r.h.spin_until(lambda: states, 5, 'joint_states')
    assert list(states[-1].name) == ['joint1_pitch', 'joint3_pitch', 'joint4_pitch',
                                     'joint1_length', 'joint3_length', 'joint4_length']
    assert states[-1].position == pytest.approx([0.0] * 3 + [config.L_EXT_DEFAULT] * 3,
                                                abs=1e-9)


@pytest.mark.parametrize('bridge_state, remedy', [
    ('starting', 'wait for it to come up'),
    ('ready', 'turn torque on first'),
    ('fault', 'reboot_faulted'),
    ('estop', 'turn torque on again'),
    ('port_lost', 'wait for the port to come back'),
])
def test_bridge_fault_pauses_the_gait_and_start_resumes_without_jump(rig, bridge_state, remedy):
    # the probe plays the bridge: its bridge_state alone, so silence is not watched here
    r = rig(autostart=True, bridge_timeout=0.0)
    walk = r.run(RAMP + 1.0 / FREQ)
    pub = r.h.probe.create_publisher(String, 'bridge_state', LATCHED)
    r.h.spin_until(lambda: pub.get_subscription_count() > 0, 5, 'gait to subscribe')
    pub.publish(String(data=bridge_state))
    r.h.spin_until(lambda: r.gait.generator.state.paused, 5, 'the gait to pause')
    held = r.run(0.5)
    # the servos do not follow: ~/start is refused, with the reason, and the pose holds
    refused = r.h.call(Trigger, '/gait_generator/start', Trigger.Request())
    assert not refused.success
    assert f"bridge_state is '{bridge_state}'" in refused.message and remedy in refused.message
    held += r.run(0.5)
    assert all(m.position == held[0].position for m in held)  # the command holds
    pub.publish(String(data='holding'))  # torque on again: the servos follow
    r.h.spin_for(0.2)  # holding arrives
    assert r.h.call(Trigger, '/gait_generator/start', Trigger.Request()).message == \
        'resuming the paused wave'
    resumed = r.run(2.0)
    steady = max_step(walk[int(RAMP / TICK):])  # one whole steady cycle
    assert max_step(walk[-1:] + held + resumed) <= 2.0 * steady
    assert not r.gait.generator.state.paused


# -- issue 10, item 2: a short ramp_time made the motors jump ------------------------------------


@pytest.mark.parametrize('when, ramp_time, stretched', [
    ('walking', 0.1, True),     # the report: accepted, then ~/stop stepped 1.4 rad per 20 ms
    ('ramping_in', 0.1, True),  # a change during the ramp-in
    ('paused', 0.3, False),     # the resume's speed-up asks no more than the wave itself
    ('at_rest', 0.5, True),     # the next start ramps in with it
    ('walking', 1.1, True),     # just under the 1.13 s this wave needs
    ('walking', 1.2, False),
    ('walking', 3.0, False),
])
def test_a_ramp_time_too_short_for_the_wave_is_a_minimum_the_ramps_stretch_beyond(
        rig, when, ramp_time, stretched):
    # issue 10 refused these (the motors jumped); issue 21: ramp_time is a minimum, and a
    # ramp lasts as long as the wave needs (1.14 s here: 1.12 s + 2 %)
    r = rig(autostart=when != 'at_rest')
    r.run({'at_rest': 0.1, 'ramping_in': 0.5}.get(when, RAMP + 0.1))
    if when == 'paused':
        assert r.h.call(Trigger, '/gait_generator/pause', Trigger.Request()).success
    result, = r.h.set_params('gait_generator', ramp_time=ramp_time)
    assert result.successful, result.reason
    assert r.h.get_params('gait_generator', 'ramp_time') == [ramp_time]
    # the stop (or the start) now keeps every pulley within its bound
    service = 'start' if when in ('at_rest', 'paused') else 'stop'
    first = len(r.goals)
    reply = r.h.call(Trigger, f'/gait_generator/{service}', Trigger.Request())
    assert reply.success
    duration = max(ramp_time, 1.14) if stretched else ramp_time
    if when != 'paused':
        assert reply.message.endswith(f'over {duration:g} s'), reply.message
        assert r.gait.generator.state.ramp_duration == pytest.approx(duration)
    r.run(max(ramp_time, RAMP) + 0.2)
    assert pulley_speeds(r.goals[first - 1:]).max() <= BOUND


def test_a_wave_change_the_ramp_time_cannot_follow_stretches_the_next_ramp(rig):
    r = rig(autostart=True)
    r.run(RAMP + 0.1)
    result, = r.h.set_params('gait_generator', ramp_time=1.2)
    assert result.successful, result.reason
    result, = r.h.set_params('gait_generator', a_vert_deg=45.0)  # needs 1.37 s of ramp
    assert result.successful, result.reason
    r.run(1.0)  # the slew of 5 deg arrives
    first = len(r.goals)
    reply = r.h.call(Trigger, '/gait_generator/stop', Trigger.Request())
    assert reply.message == 'ramping out to the neutral pose over 1.4 s', reply.message
    r.run(1.6)
    assert r.gait.generator.at_rest
    assert pulley_speeds(r.goals[first - 1:]).max() <= BOUND


def test_a_start_up_ramp_time_too_short_is_stretched(rig):
    r = rig(ramp_time=0.5)
    r.run(0.1)  # the neutral pose
    reply = r.h.call(Trigger, '/gait_generator/start', Trigger.Request())
    assert reply.message == 'ramping in over 1.14 s', reply.message
    first = len(r.goals)
    r.run(1.3)
    assert r.phases[-1].position[2] == 1.0  # full wave after 1.14 s, not 0.5 s
    assert r.phases[-1].position[3] == pytest.approx(1.14)  # ramp_duration on gait_phase
    assert pulley_speeds(r.goals[first - 1:]).max() <= BOUND


# -- issue 21, item 3: live changes between two feasible waves were refused ---------------------
BOUND = config.GAIT_TABLE.specs['max_pulley_speed'].default  # rad/s
PI_40 = {'phi': math.pi, 'a_vert_deg': 40.0}


def pulley_speeds(goals):
    """Pulley speeds [rad/s] between consecutive motor_goals, by their stamps."""
    angles = np.array([m.position for m in goals])
    stamps = np.array([stamp_s(m) for m in goals])
    return np.abs(np.diff(angles, axis=0)) / np.diff(stamps)[:, None]


def phase_column(phases, name):
    """One entry of gait_phase, by its name, over the messages."""
    return np.array([m.position[list(m.name).index(name)] for m in phases])


@pytest.mark.parametrize('start, changes, slowed, restart', [
    # the three: at phi = pi and 40 deg with ramp_time 3 s, the pitch-only robot
    # (refused: "pulley speed 4.91 rad/s ... during a 3 s start/stop ramp"), then a change
    # made while that one still slews, taken from where the gait is
    ({**PI_40, 'ramp_time': 3.0}, [{'delta_l': 0.0}, {'a_vert_deg': 30.0}], False, None),
    # 35 -> 40 deg at phi = pi with the default 2 s ramp_time (refused: a stop could come
    # during the slew); the next start needs 2.17 s of ramp
    ({'phi': math.pi}, [{'a_vert_deg': 40.0}], False, 2.17),
    # 3pi/2 -> 0 (refused: the slew itself passes the bound at the full phi_rate_max)
    ({}, [{'phi': 0.0}], True, None),
])
def test_a_live_change_between_feasible_waves_is_accepted_and_adapted(
        rig, start, changes, slowed, restart):
    r = rig(autostart=True, **start)
    logs = r.h.collect(Log, '/rosout', depth=1000)
    ramp_time = start.get('ramp_time', RAMP)
    r.run(ramp_time + 0.1)
    first, first_phase = len(r.goals), len(r.phases)
    for change in changes:  # through the parameter service, as `ros2 param set` does
        result, = r.h.set_params('gait_generator', **change)
        assert result.successful, result.reason
        r.run(0.2)
    gen = r.gait.generator
    assert gen.slew is not None  # a stop comes while the slew is under way
    frozen = gen.effective
    reply = r.h.call(Trigger, '/gait_generator/stop', Trigger.Request())
    assert reply.success
    stop = gen.state.ramp_duration  # on the wave now played, which holds while it ramps out
    assert stop == ramp_duration(frozen, ramp_time, PAPER, config.robot_limits(
        r.gait._params.values)), reply.message
    r.advance_until(lambda: gen.at_rest and gen.slew is None, stop + 10.0,
                    'the ramp-out, then the slew at rest')
    r.run(0.1)  # gait_phase of the last instants too
    if restart is not None:  # the next start, on the wave asked for
        reply = r.h.call(Trigger, '/gait_generator/start', Trigger.Request())
        assert reply.message == f'ramping in over {restart:g} s', reply.message
        r.run(restart + 0.2)
    # the motor targets kept within max_pulley_speed along the whole way
    speeds = pulley_speeds(r.goals[first - 1:])
    assert speeds.max() <= BOUND, f'{speeds.max():.4f} rad/s'
    assert gen.effective == config.wave_params(r.gait._params.values)
    # each adaptation logged once, with the durations used, and shown on gait_phase
    said = [m.msg for m in logs if m.name == 'gait_generator']
    slowed_said = [m for m in said if m.startswith('live change slowed')]
    stretched = [m for m in said if m.startswith(('ramping out over', 'ramping in over'))]
    fractions = phase_column(r.phases[first_phase:], 'slew_fraction')
    slews = phase_column(r.phases[first_phase:], 'slew_duration')
    ramps = phase_column(r.phases[first_phase:], 'ramp_duration')
    assert np.any(slews > 0.0) and slews[-1] == 0.0  # a bag shows the slew, then its end
    assert ramps[-1] == (stop if restart is None else restart)
    if slowed:
        assert len(slowed_said) == 1, said
        fraction = fractions.min()
        assert 0.7 < fraction < 0.9
        assert f'at {100 * fraction:.3g} % of the rate limits (phi at ' in slowed_said[0]
        assert 'the slew takes 4.0' in slowed_said[0] and 'instead of 3.14 s' in slowed_said[0]
    else:
        assert not slowed_said and np.all(fractions == 1.0), said
    expected = [f'ramping {way} over {d:g} s, longer than ramp_time = {ramp_time:g} s: this '
                'wave needs it to keep every pulley within max_pulley_speed = 4.775 rad/s'
                for way, d in (('out', stop), ('in', restart)) if d and d > ramp_time]
    assert stretched == expected, said


def test_the_speed_check_on_motor_goals_fails_without_the_adaptation(rig):
    # the check above is one that can fail: the same phi change played at the full rate
    r = rig(autostart=True)
    r.run(RAMP + 0.1)
    r.gait.generator.adapt = None  # slews at *_rate_max, as before issue 21
    first = len(r.goals)
    result, = r.h.set_params('gait_generator', phi=0.0)
    assert result.successful, result.reason
    r.run(3.3)
    assert r.gait.generator.effective.phi == 0.0
    assert pulley_speeds(r.goals[first - 1:]).max() > BOUND


def test_a_change_whose_way_breaks_a_bound_at_any_speed_is_refused(rig):
    # phi 0 and pi/4 are feasible at 50 deg and 0.15 Hz; the phases between are too fast
    r = rig(autostart=True, a_vert_deg=50.0, phi=0.0, ramp_time=3.0)
    r.run(0.5)
    effective = r.gait.generator.effective
    result, = r.h.set_params('gait_generator', phi=math.pi / 4)
    assert not result.successful
    assert 'phi = 0.785' in result.reason and 'would break a bound on the way' in result.reason
    assert 'exceeds max_pulley_speed = 4.775 rad/s' in result.reason, result.reason
    assert r.gait.generator.effective == effective and r.gait.generator.slew is None


# -- issue 10, item 6: the gait walked on while the bridge was gone -------------------------------
class BridgeRig:
    """
    A real bridge process on a virtual-servo process, with gait and kinematics on the wall clock.

    The servos run in a process of their own, as in bringup: a servo thread in this busy
    interpreter would answer late on a loaded machine and the bridge would lose it.
    """

    def __init__(self, context, tmp_path, **gait_params):
        self.tmp_path = tmp_path
        self.process = None
        self.servos = subprocess.Popen(
            [sys.executable, '-m', 'periwave_ros.virtual_servos', '--ids', '1-8'],
            env=subprocess_env(), stdout=subprocess.PIPE, text=True)
        self.port = self.servos.stdout.readline().strip()
        params = {'frequency': FREQ, 'use_sim_time': False}
        params.update(gait_params)
        self.gait = GaitGeneratorNode(context=context, parameter_overrides=overrides(**params))
        self.kin = CableKinematicsNode(context=context, parameter_overrides=overrides(
            use_sim_time=False))
        self.h = Harness(context, self.gait, self.kin)
        self.gait_state = self.h.collect(String, 'gait_state', qos=LATCHED)
        self.bridge_state = self.h.collect(String, 'bridge_state', qos=LATCHED)
        try:
            assert self.port.startswith('/dev/'), f'virtual_servos printed {self.port!r}'
            self.start_bridge()
            # as bringup does: the gait starts once the bridge holds with torque on
            reply = self.h.call(Trigger, '/gait_generator/start', Trigger.Request())
            assert reply.success, reply.message
        except BaseException:
            self.close()  # never leave a process behind
            raise

    def start_bridge(self):
        # no calibration file yet: the bridge takes the servos' positions as zero, as
        # bringup's virtual robot does; servo_lost_timeout is generous for a shared machine
        args = ['--ros-args', '-p', f'port:={self.port}', '-p', 'torque_policy:=on_start',
                '-p', f'calibration_file:={self.tmp_path / "calibration.yaml"}',
                '-p', 'control_rate:=50.0', '-p', 'packet_timeout_margin:=0.05',
                '-p', 'bus_watchdog:=0.0', '-p', 'servo_lost_timeout:=2.0']
        for attempt in range(3):  # a start-up ping can miss on a loaded machine: try again
            self.log_path = self.tmp_path / f'bridge{time.monotonic_ns()}.log'
            with open(self.log_path, 'w') as log:
                self.process = subprocess.Popen(
                    [sys.executable, '-m', 'periwave_ros.dynamixel_bridge'] + args,
                    env=subprocess_env(), stdout=log, stderr=subprocess.STDOUT, text=True)
            first = len(self.bridge_state)
            try:
                self.wait(lambda: any(m.data in ('holding', 'running')
                                      for m in self.bridge_state[first:]), 60,
                          'the bridge process to turn torque on')
                break
            except AssertionError:
                if attempt == 2 or self.process.poll() != 2:
                    raise
        self.h.spin_for(0.2)  # the gait, in the same executor, has it too

    def wait(self, condition, timeout, what):
        def check():
            if self.process is not None and self.process.poll() is not None:
                raise AssertionError(f'the bridge exited: {self.log_path.read_text()}')
            return condition()
        try:
            self.h.spin_until(check, timeout, what)
        except AssertionError as error:
            raise AssertionError(f'{error}; the bridge said: {self.log_path.read_text()}')

    def stop_bridge(self, sig):
        process, self.process = self.process, None
        process.send_signal(sig)
        try:
            process.communicate(timeout=30)
        finally:
            if process.poll() is None:
                process.kill()
                process.communicate()

    def close(self):
        for process in (self.process, self.servos):
            if process is not None and process.poll() is None:
                process.kill()
                process.communicate()
        self.h.close()


@pytest.fixture
def bridge_rig(rclpy_context, tmp_path):
    made = []

    def make(**params):
        made.append(BridgeRig(rclpy_context, tmp_path, **params))
        return made[-1]
    yield make
    for r in made:
        r.close()


@pytest.mark.parametrize('sig', [signal.SIGKILL, signal.SIGTERM, signal.SIGINT],
                         ids=['SIGKILL', 'SIGTERM', 'SIGINT'])
def test_a_bridge_that_goes_silent_pauses_the_gait_until_a_bridge_follows_again(
        bridge_rig, sig):
    r = bridge_rig()
    r.wait(lambda: r.gait_state and r.gait_state[-1].data == 'running', 30, 'the gait to walk')
    r.stop_bridge(sig)
    gone = time.monotonic()
    r.wait(lambda: r.gait_state[-1].data == 'paused', 10, 'gait_state paused')
    assert time.monotonic() - gone < 5.0
    refused = r.h.call(Trigger, '/gait_generator/start', Trigger.Request())
    assert not refused.success
    assert 'the bridge is silent' in refused.message and 'bridge_timeout = 0.5 s' in \
        refused.message
    r.start_bridge()  # a new bridge: starting, then holding (torque_policy on_start)
    replies = []  # it counts as back once it has spoken for bridge_timeout
    r.wait(lambda: replies.append(r.h.call(Trigger, '/gait_generator/start',
                                           Trigger.Request())) or replies[-1].success, 10,
           'the gait to accept ~/start')
    assert replies[-1].message == 'resuming the paused wave', [m.message for m in replies]
    r.wait(lambda: r.gait_state[-1].data == 'running', 10, 'the gait to walk again')


def test_start_after_an_emergency_stop_is_refused_until_torque_is_back(bridge_rig):
    r = bridge_rig()
    r.wait(lambda: r.gait_state and r.gait_state[-1].data == 'running', 30, 'the gait to walk')
    assert r.h.call(Trigger, '/dynamixel_bridge/emergency_stop', Trigger.Request()).success
    r.wait(lambda: r.gait.generator.state.paused, 10, 'the gait to pause')
    refused = r.h.call(Trigger, '/gait_generator/start', Trigger.Request())
    assert not refused.success and "bridge_state is 'estop'" in refused.message
    r.h.spin_for(1.0)  # the bridge lives on in estop: that is no silence
    again = r.h.call(Trigger, '/gait_generator/start', Trigger.Request())
    assert "bridge_state is 'estop'" in again.message
    seen = len(r.bridge_state)
    reply = r.h.call(SetBool, '/dynamixel_bridge/enable_torque', SetBool.Request(data=True))
    assert reply.success, reply.message
    # holding, then running at once: the paused gait's goals are fresh, and written on arrival
    r.wait(lambda: {'holding', 'running'} & {m.data for m in r.bridge_state[seen:]}, 10,
           'holding')
    r.h.spin_for(0.2)
    assert r.h.call(Trigger, '/gait_generator/start', Trigger.Request()).success


# -- issue 10, item 4: a second gait took over silently -------------------------------------------
def test_a_second_gait_generator_of_the_same_name_refuses_to_start(rig):
    r = rig(autostart=True)
    r.run(0.5)
    # discovery of the first can take over a second on a loaded machine: look for 10 s
    result = subprocess.run([sys.executable, '-m', 'periwave_ros.gait_generator', '--ros-args',
                             '-p', 'duplicate_check_time:=10.0'],
                            env=subprocess_env(), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert ('another node named /gait_generator is already running' in result.stderr
            or 'joint_targets is already published by /gait_generator' in result.stderr)
    assert 'a second gait would drive the same motors' in result.stderr
    r.run(0.2)
    assert not r.gait.generator.state.paused  # the first one walks on


def test_a_second_gait_generator_in_process_is_refused_too(rig, rclpy_context):
    r = rig()
    with pytest.raises(DuplicateNodeError, match='another node named /gait_generator'):
        GaitGeneratorNode(context=rclpy_context,
                          parameter_overrides=overrides(duplicate_check_time=1.0))
    # (the namesake just destroyed took the first one's name out of the local graph cache:
    # only the publisher is left to find it by)
    with pytest.raises(DuplicateNodeError, match='joint_targets is already published by '):
        GaitGeneratorNode(context=rclpy_context,
                          parameter_overrides=overrides(duplicate_check_time=1.0),
                          cli_args=['--ros-args', '-r', '__node:=gait_generator_b'])
    assert r.gait.count_publishers('joint_targets') == 1


def test_a_second_publisher_of_joint_targets_stops_the_motor_goals_and_pauses(
        rig, rclpy_context):
    r = rig(autostart=True)
    r.run(RAMP + 0.1)
    logs = r.h.collect(Log, '/rosout', depth=1000)
    # a second gait that did not see the first at its start-up (discovery came too late)
    other = GaitGeneratorNode(context=rclpy_context, cli_args=[
        '--ros-args', '-r', '__node:=gait_generator_b'],
        parameter_overrides=overrides(duplicate_check_time=0.0))
    r.h.add(other)
    r.advance_until(lambda: r.gait.generator.state.paused, 5.0, 'the gait to pause')
    before = len(r.goals)
    with pytest.raises(AssertionError):  # the kinematics sends no goal while two gaits publish
        r.advance_until(lambda: len(r.goals) > before, 0.3, 'a motor goal')
    assert len(r.goals) == before
    refused = r.h.call(Trigger, '/gait_generator/start', Trigger.Request())
    assert not refused.success
    assert 'joint_targets has 2 publishers (/gait_generator, /gait_generator_b)' in \
        refused.message
    r.h.spin_until(lambda: any('no motor goal is sent' in m.msg for m in logs), 5, 'the log')
    r.h.executor.remove_node(other)
    r.h.nodes.remove(other)
    other.destroy_node()
    r.h.spin_until(lambda: r.gait.count_publishers('joint_targets') == 1, 10, 'one publisher')
    r.advance_until(lambda: 'resum' in r.h.call(Trigger, '/gait_generator/start',
                                                Trigger.Request()).message, 2.0,
                    'the gait to resume')
    before = len(r.goals)
    r.run(0.3)
    assert len(r.goals) > before


# -- issue 10, item 7: a repeated problem is logged once per change -------------------------------
def test_motor_states_without_a_joint_are_logged_once_per_change(rig):
    r = rig()
    logs = r.h.collect(Log, '/rosout', depth=1000)
    pub = r.h.probe.create_publisher(JointState, 'motor_states', 10)
    r.h.spin_until(lambda: pub.get_subscription_count() > 0, 5, 'kinematics to subscribe')
    lonely = JointState(name=['motor1'], position=[0.0])  # joint1 lacks its lower cord
    whole = JointState(name=[f'motor{i}' for i in range(1, 9)], position=[0.0] * 8)
    for msg in [lonely] * 6 + [whole] + [lonely] * 6:  # over 6.5 s: the old throttle was 2 s
        pub.publish(msg)
        r.h.spin_for(0.5)
    said = [m.msg for m in logs if m.name == 'cable_kinematics']
    assert sum('no complete joint' in m for m in said) == 2, said
    assert sum('give a joint pose again' in m for m in said) == 1, said
    assert r.kin.failed_inversions == 12


def test_a_pose_gap_shorter_than_half_a_second_is_counted_not_warned(rig):
    # A servo whose reply misses one cycle's timeout is left out of that motor_states: in a
    # loaded bringup, no complete joint alternates with whole poses every few cycles.
    r = rig()
    logs = r.h.collect(Log, '/rosout', depth=1000)
    pub = r.h.probe.create_publisher(JointState, 'motor_states', 10)
    r.h.spin_until(lambda: pub.get_subscription_count() > 0, 5, 'kinematics to subscribe')
    lonely = JointState(name=['motor1'], position=[0.0])
    whole = JointState(name=[f'motor{i}' for i in range(1, 9)], position=[0.0] * 8)
    for msg in [lonely, whole] * 10:  # gaps of about 0.05 s each
        pub.publish(msg)
        r.h.spin_for(0.05)
    r.h.spin_for(0.3)
    said = [m.msg for m in logs if m.name == 'cable_kinematics']
    assert not any('no joint pose' in m or 'joint pose again' in m for m in said), said
    assert r.kin.failed_inversions == 10


# -- issue 11: the parameter adapter uses rclpy's public API; what `ros2 param describe` shows --
@pytest.mark.parametrize('name, value, refusal, ros_type', [
    ('phi', 'half', "phi = 'half': expected a number (rad)", ParameterType.PARAMETER_DOUBLE),
    ('cycles', 2.5, 'cycles = 2.5: expected an integer', ParameterType.PARAMETER_INTEGER),
    ('apply_at_cycle_boundary', 1, 'apply_at_cycle_boundary = 1: expected true or false',
     ParameterType.PARAMETER_BOOL),
    ('publish_rate', 50.0, 'read-only', ParameterType.PARAMETER_DOUBLE),
])
def test_a_refused_value_leaves_the_descriptor_as_described(rig, name, value, refusal,
                                                            ros_type):
    r = rig(a_vert_deg=40, publish_rate=100)  # integers given at start-up for floats
    result, = r.h.set_params('gait_generator', **{name: value})
    assert not result.successful and refusal in result.reason, result.reason
    request = DescribeParameters.Request(names=[name, 'a_vert_deg', 'publish_rate'])
    described = r.h.call(DescribeParameters, '/gait_generator/describe_parameters',
                         request).descriptors
    assert [d.type for d in described] == [ros_type, ParameterType.PARAMETER_DOUBLE,
                                           ParameterType.PARAMETER_DOUBLE]
    assert described[2].read_only and not described[1].read_only
    assert described[1].floating_point_range[0].to_value == 90.0
    assert r.h.get_params('gait_generator', 'a_vert_deg', 'publish_rate') == [40.0, 100.0]
