"""
dynamixel_bridge: its pure core, then the node against the virtual Protocol 2.0 bus.

The node tests go through real topics and services and check the servos' registers on the
virtual bus (what a real servo would have received). They wait for states, never for times:
every wait is a bound, so a loaded machine makes them slower, not red.
"""

import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from harness import Harness, interrupt_when, subprocess_env
from lifecycle_msgs.srv import ChangeState, GetState
from periwave_ros import dynamixel_bridge
from periwave_ros import rclpy_take
from periwave_ros.core import bridge_logic as bl
from periwave_ros.core import control_table as ct
from periwave_ros.core import params as P
from periwave_ros.core import realtime
from periwave_ros.core.bridge import loop as bridge_loop
from periwave_ros.core.bridge.system import DynamixelSystem
from periwave_ros.core.dxl_bus import DxlBus, GOAL_RESEND_S, ServoState
from periwave_ros.core.slow_poll import SlowPoll, SlowRead
from periwave_ros.core.virtual_bus import VirtualBus
from periwave_ros.dynamixel_bridge import BridgeStartupError, DynamixelBridgeNode
import pytest
from rcl_interfaces.msg import Log
from rcl_interfaces.srv import GetParameters
import rclpy
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
import yaml

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IDS = tuple(range(1, 9))
NAMES = tuple(f'motor{i}' for i in IDS)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def motors(low=-1.0, high=1.0):
    return {n: bl.Motor(n, i, low, high) for n, i in zip(NAMES, IDS)}


# === the pure core ============================================================================
@pytest.mark.parametrize('names, positions, problem', [
    (NAMES, [0.5] * 8, None),  # a full pose
    (NAMES[::-1], [-0.9] * 8, None),  # in any order
    (('motor3',), [-0.9], 'missing motor(s) motor1, motor2, motor4'),  # a pose is whole
    (NAMES[:7], [0.0] * 7, 'missing motor(s) motor8: every message must name every motor'),
    (NAMES[:7] + ('motor9',), [0.0] * 8, 'unknown motor name(s) motor9'),
    (NAMES, [0.0] * 7, '8 names but 7 positions'),
    (NAMES[:7] + ('motor1',), [0.0] * 8, 'named twice'),
    (NAMES, [float('nan')] + [0.0] * 7, 'not a finite angle'),
    (NAMES, [0.0, -1.5] + [0.0] * 6, 'below position_min -1 rad'),
    (NAMES, [0.0] * 4 + [1.0001] + [0.0] * 3, 'motor5 goal 1.0001 rad is above position_max'),
    ((), [], 'no motor names'),
])
def test_check_goals(names, positions, problem):
    if problem is None:
        assert bl.check_goals(motors(), names, positions) == dict(zip(names, positions))
    else:
        with pytest.raises(bl.GoalRefused, match=problem.replace('(', r'\(').replace(')', r'\)')):
            bl.check_goals(motors(), names, positions)


@pytest.mark.parametrize('servo, reference, offset', [
    (100, 100, 0),  # where it was
    (100, 4096 * 3 + 90, 4096 * 3),  # rebooted three turns up
    (4000, -50, -4096),  # just below zero, read as 4000 after the reboot
    (2047, 0, 0), (2049, 0, -4096),  # half a turn decides
])
def test_restore_turns(servo, reference, offset):
    assert bl.restore_turns(servo, reference) == offset


@pytest.mark.parametrize('servo, zero, offset', [
    (5000, 100, 0),  # outside the first turn: the servo kept counting, trust it
    (-300, 100, 0),
    (3900, 100, -4096),  # within one turn: nearest the calibrated zero
    (1000, 9000, 8192),
])
def test_startup_turn_offset(servo, zero, offset):
    assert bl.startup_turn_offset(servo, zero) == offset


def test_calibration_round_trip(tmp_path):
    path = str(tmp_path / 'sub' / 'cal.yaml')
    offsets = {name: 1000 * i - 3000 for i, name in enumerate(NAMES)}
    assert bl.save_calibration(path, motors().values(), offsets) == path
    assert bl.load_calibration(path, motors().values()) == offsets
    document = yaml.safe_load(open(path))
    assert document['motors']['motor3'] == {'dxl_id': 3, 'zero_offset_ticks': -1000}
    assert bl.load_calibration(str(tmp_path / 'none.yaml'), motors().values()) is None


@pytest.mark.parametrize('edit, problem', [
    (lambda d: d['motors'].pop('motor4'), 'no entry for motor4'),
    (lambda d: d['motors']['motor2'].update(dxl_id=7), 'motor2 was calibrated as ID 7'),
    (lambda d: d.update(version=2), 'not a version-1'),
    (lambda d: d['motors']['motor1'].update(zero_offset_ticks='12'), 'not an integer'),
])
def test_calibration_refusals(tmp_path, edit, problem):
    path = str(tmp_path / 'cal.yaml')
    bl.save_calibration(path, motors().values(), dict.fromkeys(NAMES, 0))
    document = yaml.safe_load(open(path))
    edit(document)
    yaml.safe_dump(document, open(path, 'w'))
    with pytest.raises(bl.CalibrationError, match=problem):
        bl.load_calibration(path, motors().values())


@pytest.mark.parametrize('changes, refused', [
    ({'motor_ids': [1, 2, 3]}, 'motor_names'),  # lists must match in length
    ({'motor_ids': [1, 1, 3, 4, 5, 6, 7, 8]}, 'IDs must be unique'),
    ({'baud_rate': 500_000}, 'must be one of'),  # within the bounds, but no servo code
    ({'position_min': [2.0] * 8, 'position_max': [1.0] * 8}, 'is not below position_max'),
    ({'bus_watchdog': 0.02}, 'below three control periods'),
    ({'torque_policy': 'always'}, "one of 'manual', 'on_start'"),
    ({'profile_velocity': 9.0}, 'above the maximum 6.3 rad/s'),
    ({'goal_catch_up_speed': 0.0}, 'goal_catch_up_speed'),  # would never reach a jumped goal
    ({'goal_catch_up_speed': 7.0}, 'goal_catch_up_speed'),  # faster than any servo
    ({'goal_jump_threshold': -0.1}, 'goal_jump_threshold'),
])
def test_parameter_checks(changes, refused):
    with pytest.raises(P.ParamError, match=refused):
        bl.BRIDGE_TABLE.candidate(bl.BRIDGE_TABLE.defaults(), changes)


def test_default_parameters_are_consistent():
    values = bl.BRIDGE_TABLE.candidate(bl.BRIDGE_TABLE.defaults(), {})
    assert bl.watchdog_units(values.bus_watchdog) == 12  # 240 ms
    assert bl.profile_registers(values) == {'PROFILE_VELOCITY': 208, 'PROFILE_ACCELERATION': 134}


def core_running():
    core = bl.BridgeCore(motors(-2.0, 2.0).values(), command_timeout=0.2,
                         servo_lost_timeout=0.1)
    states = {i: ServoState(1000 + i, 0, 0, False) for i in IDS}
    core.on_states(states, ())
    core.align_goals()
    core.torque_enabled(True)
    return core


def test_core_follows_fresh_goals_and_holds_stale_ones():
    core = core_running()
    assert core.state == bl.BridgeState.HOLDING  # torque on, no goal yet
    near = ct.ticks_to_rad(1001) + 0.1  # within goal_jump_threshold: no catch-up
    pose = [near] + [ct.ticks_to_rad(1000 + i) for i in IDS[1:]]
    core.accept_goals(NAMES, pose, stamp=10.0, now=10.0)
    goals, event = core.goals_for_cycle(10.05)
    assert core.state == bl.BridgeState.RUNNING and 'following' in event.text
    assert goals[1] == ct.rad_to_ticks(near) and goals[2] == 1002
    goals, event = core.goals_for_cycle(10.3)  # 0.3 s > command_timeout
    assert core.state == bl.BridgeState.HOLDING and 'stale' in event.text
    assert goals[1] == 1001  # holds where it is, not where it was going


@pytest.mark.parametrize('stamp, problem', [
    (9.0, 'stale'),  # 1 s old
    (11.0, 'in the future'),  # would never go stale
])
def test_core_refuses_badly_stamped_goals(stamp, problem):
    core = core_running()
    with pytest.raises(bl.GoalRefused, match=problem):
        core.accept_goals(NAMES, [0.1] * 8, stamp=stamp, now=10.0)
    assert core.goals_refused == 1 and problem in core.last_refusal


def test_core_fault_holds_everything_and_refuses_goals():
    core = core_running()
    events = core.hardware_fault(3, 0b100000)
    assert core.state == bl.BridgeState.FAULT and 'overload' in events[0].text
    assert core.goals_for_cycle(10.0)[0] == {i: 1000 + i for i in IDS}
    with pytest.raises(bl.GoalRefused, match='FAULT'):
        core.accept_goals(NAMES, [0.1] * 8, stamp=10.0, now=10.0)


def test_core_keeps_a_fault_latched_under_emergency_stop():
    core = core_running()
    core.hardware_fault(3, 0b100000)
    core.emergency_stop()
    assert core.state == bl.BridgeState.ESTOP and not core.torque_on
    assert 'still faulted: motor3 (ID 3): hardware error: overload' in core.detail
    assert 'motor3 (ID 3)' in core.torque_refusal() and 'reboot_faulted' in core.torque_refusal()
    assert bl.bridge_diagnostic(core, bl.CycleStats(), port='p', baud=1, control_rate=1.0,
                                wire_time_s=0.0).level == bl.ERROR
    core.clear_fault(3)
    core.faults_cleared()
    assert core.state == bl.BridgeState.ESTOP and 'rebooted' in core.detail
    assert core.torque_refusal() is None


@pytest.mark.parametrize('read_times, lost', [
    ([1.00, 1.01, 1.02, 1.03], False),  # four misses in 30 ms: not yet (timeout 0.1 s)
    ([1.00, 1.05, 1.11], True),  # three misses spanning more than 0.1 s
    ([1.00, 5.00], False),  # a stalled bridge: two reads far apart are not three misses
])
def test_core_loses_a_silent_servo_by_time_and_misses(read_times, lost):
    core = core_running()
    core.on_states({i: ServoState(1000 + i, 0, 0, False) for i in IDS}, (), now=1.0)
    events = []
    for now in read_times:
        events += core.on_states({}, [5], now=now)[0]
    assert (core.state == bl.BridgeState.FAULT) == lost
    assert core.faulted_ids == ([5] if lost else [])
    if lost:
        assert 'motor5 (ID 5) lost: no reply for' in events[0].text


# -- the goal slew ------------------------------------------------------------------------------
SLEW = bl.GoalSlew(catch_up_speed=0.5, jump_threshold=0.1, period=0.01)


@pytest.mark.parametrize('written, goal, previous, velocity, dt, catching, expected, goal_dt', [
    # normal motion passes through: threshold 0.1 + 6 rad/s * 0.01 s = 0.16 rad
    (0.0, 0.048, 0.0, 0.0, 0.01, False, (0.048, False), 0.01),  # a gait step at 4.8 rad/s
    (0.0, -0.16, 0.0, 0.0, 0.01, False, (-0.16, False), 0.0),  # just at the allowance
    (0.0, 0.21, 0.0, 0.0, 0.02, False, (0.21, False), 0.0),  # a late cycle: 0.1 + 0.12
    (0.0, 0.15, 0.0, 0.0, 0.001, False, (0.15, False), 0.0),  # early: one period at least
    (0.0, 0.2, 0.0, 10.0, 0.03, False, (0.2, False), 0.03),  # a fast goal: 0.1 + 6 * 0.03
    (0.0, -0.2, 0.0, -10.0, 0.03, False, (-0.2, False), 0.03),  # whatever its sign
    (0.0, 0.3, 0.0, 20.0, 0.01, False, (0.005, True), 0.01),  # 20 rad/s counts as 6 rad/s
    (0.0, 0.7, 0.0, 4.0, 0.01, False, (0.7, False), 0.15),  # the sender stalled 150 ms
    (0.0, 0.7, 0.0, 4.0, 0.01, False, (0.005, True), 0.0),  # the same right after a hold
    # a claimed velocity counts for at most 6 rad/s, over at most 0.25 s
    (0.0, 3.0, 0.0, 1000.0, 0.01, False, (0.005, True), 0.01),  # 0.1 + 6 * 0.01, not 10 rad
    (0.0, 1.0, 0.0, float('inf'), 0.01, False, (0.005, True), 0.15),  # 0.1 + 6 * 0.15
    (0.0, 0.95, 0.0, 1000.0, 0.01, False, (0.95, False), 0.15),  # within 0.1 + 0.9
    (0.0, 1.7, 0.0, 6.0, 0.01, False, (0.005, True), 1.0),  # a 1 s gap counts as 0.25 s
    # a jump: the gap closes by catch_up_speed * dt
    (0.0, 0.17, None, 0.0, 0.01, False, (0.005, True), 0.0),
    (1.0, -2.0, 1.0, 0.0, 0.01, False, (0.995, True), 0.01),  # the goal itself jumped
    (1.0, -2.0, -2.0, 0.0, 0.04, True, (0.98, True), 0.04),  # a longer cycle, same speed
    # catching up a moving goal: its own motion is followed, the gap closes on top of it
    (0.0, 1.04, 1.0, 0.0, 0.01, True, (0.045, True), 0.01),
    (0.0, -0.96, -1.0, 0.0, 0.01, True, (0.035, True), 0.01),  # toward the written goal
    (0.0, 3.0, 1.0, 0.0, 0.01, True, (0.005, True), 0.01),  # it jumped again: not followed
    # while catching up only the threshold counts (hysteresis), then goals pass through
    (0.0, 0.15, 0.15, 0.0, 0.01, True, (0.005, True), 0.01),
    (0.0, 0.1, 0.1, 0.0, 0.01, True, (0.1, False), 0.01),
    (0.0, 0.15, 0.1, 0.0, 0.01, True, (0.15, False), 0.01),  # its motion brought it within
])
def test_goal_slew_step(written, goal, previous, velocity, dt, catching, expected, goal_dt):
    angle, catching_up = SLEW.step(written, goal, previous, velocity, dt, catching, goal_dt)
    assert (angle, catching_up) == (pytest.approx(expected[0]), expected[1])


def core_at(angles=(0.0,) * 8, slew=SLEW):
    """Return a core with torque on, the motors at these angles (zero 0), limits +-4 rad."""
    core = bl.BridgeCore(motors(-4.0, 4.0).values(), command_timeout=0.2,
                         servo_lost_timeout=0.1, slew=slew)
    core.on_states({i: ServoState(ct.rad_to_ticks(a), 0, 0, False)
                    for i, a in zip(IDS, angles)}, ())
    core.align_goals()
    core.torque_enabled(True)
    return core


def test_normal_gait_goals_pass_through_unchanged():
    """A 100 Hz sine at 4.8 rad/s peak; late bridge cycles; a sender that stalls 150 ms."""
    amplitude, omega = 1.0, 4.8  # rad, rad/s: peak speed 4.8 rad/s
    core = core_at([amplitude * math.sin(0.3 * i) for i in range(8)])  # where the wave starts
    now, written = 10.0, None
    for k in range(400):
        now += 0.01 if k % 50 else 0.02  # now and then a late cycle that misses one goal
        pose = [amplitude * math.sin(omega * (now - 10.0) + 0.3 * i) for i in range(8)]
        rates = [amplitude * omega * math.cos(omega * (now - 10.0) + 0.3 * i)
                 for i in range(8)]
        if not 200 <= k % 300 < 215:  # the gait stalls for 15 messages: goals go on after it
            core.accept_goals(NAMES, pose, stamp=now, now=now, velocities=rates)
            written = pose
        goals, _ = core.goals_for_cycle(now)
        assert goals == {i: ct.rad_to_ticks(a) for i, a in zip(IDS, written)}, k
        assert core.catching_up == []


@pytest.mark.parametrize('speed, period, jump', [
    (0.5, 0.01, 3.0),  # the defaults at 100 Hz
    (2.0, 0.02, -1.5),  # 50 Hz, downward
    (0.01, 0.01, 0.2),  # the slowest speed still moves (less than a tick per cycle)
])
def test_a_goal_jump_is_caught_up_with_at_the_speed_then_passes_through(speed, period, jump):
    core = core_at(slew=bl.GoalSlew(catch_up_speed=speed, jump_threshold=0.1, period=period))
    now, written = 10.0, []
    expected = (abs(jump) - 0.1) / (speed * period)  # cycles until within the threshold
    while not written or core.catching_up:
        assert len(written) < expected + 3, 'never converged'
        now += period
        core.accept_goals(NAMES, [jump] * 8, stamp=now, now=now)
        goals, _ = core.goals_for_cycle(now)
        written.append(core.status['motor1'].written_goal)
        if core.catching_up:
            assert core.catching_up == list(NAMES)
            assert goals[1] == ct.rad_to_ticks(written[-1])
    assert len(written) >= expected  # no faster than the speed
    steps = [b - a for a, b in zip([0.0] + written, written)]
    assert all(abs(step) <= speed * period + 1e-12 for step in steps[:-1])  # the speed...
    assert all(math.copysign(1, step) == math.copysign(1, jump) for step in steps)  # ...toward
    assert abs(jump - written[-2]) <= 0.1 + speed * period  # converged, then:
    assert written[-1] == jump and core.catching_up == []  # the goal itself
    now += period
    core.accept_goals(NAMES, [jump + 0.05] * 8, stamp=now, now=now)  # and normal motion after
    assert core.goals_for_cycle(now)[0][1] == ct.rad_to_ticks(jump + 0.05)


def test_fresh_goals_after_holding_catch_up_and_are_reported():
    """The gait restarted mid-trial: stale, HOLDING, then fresh goals far from the hold."""
    core = core_at()
    core.accept_goals(NAMES, [0.05] * 8, stamp=10.0, now=10.0)
    core.goals_for_cycle(10.01)
    assert core.state == bl.BridgeState.RUNNING and core.catching_up == []
    core.goals_for_cycle(10.5)  # stale: holds at the present position (tick 0)
    assert core.state == bl.BridgeState.HOLDING
    core.goals_for_cycle(10.99)
    core.accept_goals(NAMES, [2.0, -1.0] + [0.0] * 6, stamp=11.0, now=11.0)  # 2 far away
    goals, event = core.goals_for_cycle(11.0)
    assert core.state == bl.BridgeState.RUNNING
    assert core.catching_up == ['motor1', 'motor2']
    assert goals[1] == ct.rad_to_ticks(0.005) and goals[2] == ct.rad_to_ticks(-0.005)
    assert goals[3] == 0  # at its goal already
    values = dict(bl.bridge_diagnostic(core, bl.CycleStats(), port='p', baud=1,
                                       control_rate=100.0, wire_time_s=0.0).values)
    assert values['catching_up'] == 'motor1 1.995 rad, motor2 0.995 rad behind'
    content = bl.bridge_diagnostic(core, bl.CycleStats(), port='p', baud=1, control_rate=100.0,
                                   wire_time_s=0.0)
    assert 'catching up: motor1, motor2' in content.message and content.level == bl.OK
    core.goals_for_cycle(11.6)  # stale again: holds where it is, the catch-up ends
    assert core.state == bl.BridgeState.HOLDING and core.catching_up == []


@pytest.mark.parametrize('seed', range(6))
def test_reusing_a_passed_through_goal_gives_what_the_full_slew_step_gives(seed):
    """
    The shortcut (a target that passed through last cycle is not stepped again) is exact.

    Two cores get the same goals, cycles, readings and changes: a moving gait, cycles with
    no new goal (as after an early write), repeated messages, jumps, stalls that hold, turn
    offsets and zero offsets that change, slew parameters that change.
    """
    import dataclasses
    import random
    from periwave_ros.core.bridge_core import _pass_through_key
    rng = random.Random(seed)
    cores = [core_at([0.3 * i for i in range(8)]), core_at([0.3 * i for i in range(8)])]
    cores[1].reuse_pass_through = False
    now, stamp, pose, skipped = 10.0, 10.0, [0.3 * i for i in range(8)], 0
    for k in range(1500):
        now += rng.choice((0.01, 0.01, 0.01, 0.0, 0.02, 0.004))
        event = rng.random()
        if event < 0.55:   # the gait moves on
            stamp = now
            pose = [a + rng.uniform(-0.04, 0.04) for a in pose]
        elif event < 0.6:  # a jump
            stamp = now
            pose[rng.randrange(8)] += rng.choice((-1.0, 1.0)) * rng.uniform(0.2, 1.0)
        elif event < 0.62:  # the sender stalls long enough to hold
            now += 0.3
        pose = [min(3.5, max(-3.5, a)) for a in pose]
        change = rng.random()
        for core in cores:
            if change < 0.01:
                core.status[NAMES[k % 8]].turn_offset += 4096
            elif change < 0.02:
                core.status[NAMES[k % 8]].zero_offset += 7
            elif change < 0.025:
                core.slew = bl.GoalSlew(catch_up_speed=random.Random(k).uniform(0.2, 2.0),
                                        jump_threshold=0.1, period=0.01)
            if event < 0.6 or random.Random(k).random() < 0.3:  # new, or the same one again
                try:
                    core.accept_goals(NAMES, pose, stamp=stamp, now=now,
                                      velocities=[0.5] * 8)
                except bl.GoalRefused:
                    pass
            if core.state == bl.BridgeState.HOLDING and k % 7 == 0:
                core.torque_enabled(True)
        if cores[0].state == bl.BridgeState.RUNNING:  # what the shortcut will skip
            skipped += sum(not s.catching_up and s.passed_through == _pass_through_key(s)
                           for s in cores[0].status.values())
        results = [core.goals_for_cycle(now) for core in cores]
        assert results[0][0] == results[1][0], k
        assert str(results[0][1]) == str(results[1][1]), k
        for name in NAMES:
            left, right = (dataclasses.replace(c.status[name], passed_through=None)
                           for c in cores)
            assert left == right, (k, name)
    assert skipped > 100  # the shortcut was taken (350-700 motor-cycles of 12 000)


def test_cycle_stats_count_late_cycles():
    stats = bl.CycleStats()
    assert not stats.record(0.00, 0.002, 0.01)
    assert not stats.record(0.01, 0.002, 0.01)
    assert stats.record(0.04, 0.002, 0.01)  # started two periods late
    assert stats.record(0.05, 0.02, 0.01)  # overran
    assert stats.missed == 2 and stats.summary()['cycle_max_ms'] == pytest.approx(20.0)


@pytest.mark.parametrize('goal_at, busy, expected', [
    # period 10 ms; the target is the middle of the idle part: (busy + period) / 2 after start
    (0.0070, 0.004, 0.0),        # already there
    (0.0050, 0.004, -0.0005),    # 2 ms early in the cycle: move the next deadline 0.5 ms earlier
    (0.0010, 0.004, +0.0005),    # 6 ms early is 4 ms late: the shorter way, at most 5 %
    (0.0080, 0.004, +0.00025),   # 1 ms late: a quarter of it
    (0.0115, 0.004, +0.0005),    # after the period: wraps (4.5 ms late), at most 5 %
    (None, 0.004, 0.0),          # no goal in the cycle (a stopped or slower publisher)
])
def test_goal_phase_steers_goals_into_the_idle_part_of_the_period(goal_at, busy, expected):
    phase = bl.GoalPhase()
    assert phase.shift(0.0, 0.01, busy) == 0.0  # the first cycle: nothing seen yet
    phase.goal_arrived(-0.001)  # before the cycle started: not this cycle's goal
    if goal_at is not None:
        phase.goal_arrived(goal_at)
    assert phase.shift(0.01, 0.01, busy) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize('arrivals', [[(0.002, 1), (0.006, 1)], [(0.002, 2)], [(0.001, 4)]])
def test_goal_phase_leaves_a_publisher_faster_than_the_rate_alone(arrivals):
    # several goals a cycle: no phase puts them all in the idle part; steering on the first
    # moved every deadline by the full 5 % and the rate ran 5 % off (47.7 Hz of 50)
    phase = bl.GoalPhase()
    phase.shift(0.0, 0.01, 0.004)
    for when, count in arrivals:
        phase.goal_arrived(when, count)
    assert phase.shift(0.01, 0.01, 0.004) == 0.0
    phase.goal_arrived(0.012)  # one goal in the next cycle: steered again
    assert phase.shift(0.02, 0.01, 0.004) != 0.0


VOLTAGE_READ = (ct.PRESENT_INPUT_VOLTAGE.address,
                ct.PRESENT_TEMPERATURE.end - ct.PRESENT_INPUT_VOLTAGE.address)  # 3 bytes
WATCHDOG_READ = (ct.BUS_WATCHDOG.address, ct.BUS_WATCHDOG.size)  # 1 byte


@pytest.mark.parametrize('time_left_ms, waited_s, servos', [
    # 1 Mbit/s (10 us a byte), 0.5 ms overhead, 0.3 ms margin: a piece of n servos of the
    # 3-byte read takes (14 + 15 n) * 10 us + 0.5 ms
    (5.0, 0.0, 8),    # 1.84 ms for all eight: a 100 Hz idle part holds the whole read
    (1.3, 0.0, 2),    # 200 Hz, 3.7 ms cycle: 0.94 ms for two fits in 1.0 ms, three do not
    (0.9, 0.0, 0),    # not even one (0.79 ms in 0.6 ms): wait for a longer idle part
    (0.9, 0.6, 1),    # ... but not longer than max_wait_s (0.5 s): one servo regardless
])
def test_slow_poll_gives_the_largest_piece_that_fits(time_left_ms, waited_s, servos):
    poll = SlowPoll(10e-6, max_wait_s=0.5)
    poll.start([VOLTAGE_READ], IDS, now=0.0)
    piece = poll.take(time_left_ms * 1e-3, now=waited_s)
    if servos == 0:
        assert piece is None and poll.pending
        return
    assert piece == SlowRead(*VOLTAGE_READ, tuple(IDS[:servos]))
    assert poll.forced == (1 if waited_s > 0.5 else 0)


def test_slow_poll_reads_every_servo_of_every_read_once_in_order():
    poll = SlowPoll(10e-6)
    assert poll.start([VOLTAGE_READ, WATCHDOG_READ], IDS, now=0.0)
    pieces = [poll.take(1.3e-3, now=0.0)]
    assert not poll.start([WATCHDOG_READ], IDS, now=0.1)  # under way: it goes on, unchanged
    while poll.pending:
        piece = poll.take(1.3e-3, now=0.0)
        poll.done(piece, 0.9e-3)
        pieces.append(piece)
    assert [(p.address, i) for p in pieces for i in p.ids] == \
        [(VOLTAGE_READ[0], i) for i in IDS] + [(WATCHDOG_READ[0], i) for i in IDS]
    assert max(len(p.ids) for p in pieces) < len(IDS)  # cut to fit 1.3 ms
    assert poll.start([VOLTAGE_READ], IDS, now=1.0)
    poll.cancel()
    assert not poll.pending and poll.take(1.0, now=9.0) is None
    assert not poll.start([VOLTAGE_READ], (), now=2.0)  # no servo: no round
    assert not poll.pending


@pytest.mark.parametrize('arrivals, now, expected', [
    ([], 0.0, None),                          # nothing seen
    ([0.000], 0.001, None),                   # one goal: no interval yet
    ([0.000, 0.010], 0.013, 0.020),           # every 10 ms: the next at 20 ms
    ([0.000, 0.010], 0.025, 0.030),           # one missed: the one after
    ([0.000, 0.010], 0.045, None),            # none for three intervals: the stream stopped
])
def test_goal_phase_says_when_the_next_goal_is_due(arrivals, now, expected):
    phase = bl.GoalPhase()
    for when in arrivals:
        phase.goal_arrived(when)
    due = phase.next_goal(now)
    assert due == expected if expected is None else due == pytest.approx(expected)


@pytest.mark.parametrize('duration_ms, expected_ms', [
    (0.79, 0.5),     # as estimated: the overhead stays
    (1.29, 0.625),   # 0.5 ms slower: a quarter of it learned
    (50.0, 0.875),   # a VM stall counts as 2 ms at most
    (0.0, 0.4),      # faster than the wire: 0.1 ms at least
])
def test_slow_poll_learns_the_overhead_of_its_pieces(duration_ms, expected_ms):
    poll = SlowPoll(10e-6)
    piece = SlowRead(*VOLTAGE_READ, (1,))
    poll.done(piece, duration_ms * 1e-3)
    assert poll.overhead_s == pytest.approx(expected_ms * 1e-3)


def in_a_thread(function):
    """Run ``function`` in a new thread (its scheduling is the thread's own); return its result."""
    result = []
    worker = threading.Thread(target=lambda: result.append(function()))
    worker.start()
    worker.join(10.0)
    return result[0]


def fifo_granted(priority):
    """Return True if this process may put a thread under SCHED_FIFO at ``priority``."""
    return not in_a_thread(lambda: realtime.apply_thread_priority(priority).problem)


@pytest.mark.parametrize('priority', [1, 50, 99])
def test_a_thread_priority_is_what_the_os_then_reports_and_zero_gives_it_back(priority):
    def run():
        started = realtime.thread_scheduling()
        asked = realtime.apply_thread_priority(priority, started)
        during = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        back = realtime.apply_thread_priority(0, started)
        return started, asked, during, back, realtime.thread_scheduling()

    started, asked, during, back, after = in_a_thread(run)
    if asked.problem:  # refused: the thread kept what it had, and the text says why
        assert during == started
        assert f'SCHED_FIFO {priority} refused' in asked.problem and 'rtprio' in asked.problem
    else:
        assert during == (os.SCHED_FIFO, priority)
        assert asked.text == f'SCHED_FIFO {priority}'
    assert back.problem == '' and after == started  # 0: the scheduling it started with
    assert back.text == 'SCHED_OTHER'


def test_a_refused_priority_names_the_priority_and_the_limit():
    # a child without the right: RLIMIT_RTPRIO 0, and no longer root (which may ignore it)
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report and leave at once
        try:
            import resource
            resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
            if os.geteuid() == 0:
                os.setgid(65534)
                os.setuid(65534)
            result = realtime.apply_thread_priority(40)
            policy = os.sched_getscheduler(0)
            os.write(write_fd, repr((result.text, result.problem, policy)).encode())
        finally:
            os._exit(0)
    os.close(write_fd)
    with os.fdopen(read_fd) as reader:
        text, problem, policy = eval(reader.read())  # noqa: S307 (our own child's repr)
    os.waitpid(pid, 0)
    assert policy == os.SCHED_OTHER and text == 'SCHED_OTHER'
    assert problem.startswith('SCHED_FIFO 40 refused by the OS (Operation not permitted)')
    assert 'rtprio limit of at least 40' in problem and 'this process has 0' in problem


@pytest.mark.parametrize('priority', [-1, 100])
def test_a_priority_outside_the_fifo_range_is_refused(priority):
    with pytest.raises(ValueError, match=rf'priority {priority}: outside \[0, 99\]'):
        realtime.apply_thread_priority(priority)


def test_a_refused_priority_makes_the_bus_diagnostic_warn():
    core = core_running()
    args = {'port': 'p', 'baud': 1, 'control_rate': 100.0, 'wire_time_s': 0.0}
    granted = bl.bridge_diagnostic(core, bl.CycleStats(), **args,
                                   scheduling=realtime.Scheduling('SCHED_FIFO 50'))
    refused = bl.bridge_diagnostic(core, bl.CycleStats(), **args, scheduling=realtime.Scheduling(
        'SCHED_OTHER', 'SCHED_FIFO 50 refused by the OS (Operation not permitted)'))
    assert granted.level == bl.OK
    assert dict(granted.values)['control_thread_scheduling'] == 'SCHED_FIFO 50'
    assert refused.level == bl.WARN
    assert 'control thread: SCHED_FIFO 50 refused' in refused.message
    assert dict(refused.values)['control_thread_scheduling'] == 'SCHED_OTHER'


def test_every_key_of_the_diagnostics_is_documented():
    text = open(os.path.join(REPO, 'msg_docs', 'diagnostics.md')).read()
    core = core_running()
    bus = bl.bridge_diagnostic(core, bl.CycleStats(), port='p', baud=1, control_rate=1.0,
                               wire_time_s=0.0)
    motor = bl.motor_diagnostic(next(iter(core.status.values())))
    missing = [key for key, _ in bus.values + motor.values if f'`{key}`' not in text]
    assert not missing, f'keys not in msg_docs/diagnostics.md: {missing}'


def test_motor_diagnostic_decodes_errors():
    status = bl.MotorStatus(bl.Motor('motor2', 2, -1, 1), servo_ticks=2048,
                            hardware_error=0b100100, temperature_c=65, voltage_v=11.0)
    content = bl.motor_diagnostic(status)
    values = dict(content.values)
    assert content.level == bl.ERROR
    assert 'overheating, overload' in content.message and 'hot: 65 degC' in content.message
    assert values['hardware_error'] == 'overheating, overload'
    assert values['position_rad'] == f'{ct.ticks_to_rad(2048):.4f}'


@pytest.mark.parametrize('packet', [
    [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x02, 0x84, 0x00, 0x04, 0x00],  # e-Manual read
    list(range(256)) * 3,  # every byte value, a long packet
    [],
])
def test_the_cached_crc_table_gives_the_sdks_crc(packet):
    from dynamixel_sdk import PacketHandler
    from periwave_ros.core import dxl_bus
    fast = dxl_bus._PacketHandler()
    for start in (0, 0x1234):
        assert fast.updateCRC(start, packet, len(packet)) == PacketHandler(2.0).updateCRC(
            start, packet, len(packet))


def test_the_cached_crc_matches_the_e_manual_example():
    from periwave_ros.core import dxl_bus
    read = [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x02, 0x84, 0x00, 0x04, 0x00]
    assert dxl_bus._PacketHandler().updateCRC(0, read, len(read)) == 0x151D  # CRC_L 1D, H 15


# === the node on the virtual bus ==============================================================
def write_calibration(path, bus, ids=IDS):
    """Calibrate at the axes' present positions: every motor starts at angle 0."""
    offsets = {f'motor{i}': bus.axis(i).register(ct.PRESENT_POSITION) for i in ids}
    bl.save_calibration(path, [bl.Motor(f'motor{i}', i, -1, 1) for i in ids], offsets)
    return offsets


class Rig:
    """A virtual bus, a bridge on it, and a probe that talks to the bridge like the system."""

    def __init__(self, context, tmp_path, *, bus=None, start=True, calibrate=True, **params):
        self.bus = bus if bus is not None else VirtualBus(IDS, reboot_time=0.05).start()
        self.calibration = str(tmp_path / 'calibration.yaml')
        self.zero = write_calibration(self.calibration, self.bus) if calibrate else None
        values = {'port': self.bus.device_path, 'calibration_file': self.calibration,
                  'control_rate': 50.0, 'bus_watchdog': 0.5, 'command_timeout': 1.0,
                  'diagnostics_period': 0.2,
                  'packet_timeout_margin': 0.05}  # patient: a shared machine stalls threads
        values.update(params)
        self.node = DynamixelBridgeNode(
            context=context,
            parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
        self.h = Harness(context, self.node)
        self.states = self.h.collect(JointState, 'motor_states')
        self.bridge_state = self.h.collect(String, 'bridge_state', qos=LATCHED)
        self.diagnostics = self.h.collect(DiagnosticArray, '/diagnostics')
        self.goals_pub = self.h.probe.create_publisher(JointState, 'motor_goals', 10)
        if start:
            self.node.start()

    def register(self, dxl_id, item):
        return self.bus.axis(dxl_id).register(item)

    def registers(self, item, ids=IDS):
        return [self.register(i, item) for i in ids]

    def wait_state(self, name, timeout=10.0):
        self.h.spin_until(lambda: self.bridge_state and self.bridge_state[-1].data == name,
                          timeout, f'bridge_state {name!r} (now {self.node._core.state_text})')

    def send(self, angles, names=NAMES, stamp=None, velocities=None, publisher=None):
        msg = JointState()
        msg.header.stamp = stamp or self.h.probe.get_clock().now().to_msg()
        msg.name = list(names)
        msg.position = [float(a) for a in angles]
        if velocities is not None:
            msg.velocity = [float(v) for v in velocities]
        (publisher or self.goals_pub).publish(msg)

    def stream(self, angles, seconds, names=NAMES, velocities=None):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.send(angles, names, velocities=velocities)
            self.h.spin_for(0.02)

    @contextlib.contextmanager
    def sending(self, angles, period_s):
        """Publish ``angles`` every ``period_s`` from a thread of its own while inside."""
        stop = threading.Event()

        def keep_sending():
            while not stop.is_set():
                self.send(angles)
                time.sleep(period_s)

        sender = threading.Thread(target=keep_sending)
        sender.start()
        try:
            yield
        finally:
            stop.set()
            sender.join()

    def call(self, srv, name, **fields):
        return self.h.call(srv, f'/dynamixel_bridge/{name}', srv.Request(**fields))

    def diagnostic(self, name):
        self.h.spin_until(lambda: self.diagnostics, 10, '/diagnostics')
        before = len(self.diagnostics)
        self.h.spin_until(lambda: len(self.diagnostics) > before, 10, 'fresh /diagnostics')
        status = next(s for s in self.diagnostics[-1].status if s.name.endswith(name))
        return status, {kv.key: kv.value for kv in status.values}

    def close(self, close_bus=True):
        if self.h is not None:
            self.h.close()
            self.h = None
        if close_bus:
            self.bus.close()


@pytest.fixture
def rclpy_context(private_rclpy_context):
    """Return this file's context: its in-process bridges keep to a domain of their own."""
    return private_rclpy_context


@pytest.fixture
def rig(rclpy_context, tmp_path):
    made = []

    def make(**kwargs):
        made.append(Rig(rclpy_context, tmp_path, **kwargs))
        return made[-1]

    yield make
    for each in made:
        each.close()


def ticks(rig, name, angle):
    return ct.rad_to_ticks(angle, rig.zero[name])


# -- start-up ----------------------------------------------------------------------------------
@pytest.mark.parametrize('bus_kwargs, problem', [
    ({'ids': range(1, 8)}, r'no answer from motor8 \(ID 8\) on .* at 1000000 bit/s'),
    ({'ids': IDS, 'model_number': {3: ct.MODEL_XL430_W250}},
     r'motor3 \(ID 3\) is model 1060, expected 1090'),
])
def test_startup_refuses_missing_or_wrong_servos(rig, bus_kwargs, problem):
    bus = VirtualBus(**bus_kwargs).start()
    made = rig(bus=bus, start=False, calibrate=False)
    with pytest.raises(BridgeStartupError, match=problem):
        made.node.start()
    with DxlBus(bus.device_path, 1_000_000):  # the port was released
        pass
    assert all(bus.axis(i).register(ct.TORQUE_ENABLE) == 0 for i in bus.ids)


def test_startup_refuses_a_busy_port(rig):
    made = rig(start=False)
    with DxlBus(made.bus.device_path, 1_000_000):
        with pytest.raises(BridgeStartupError, match=f'{made.bus.device_path}.*busy'):
            made.node.start()


def test_startup_names_a_missing_port(rig):
    made = rig(start=False, port='/dev/ttyUSB_not_here')
    with pytest.raises(BridgeStartupError, match='/dev/ttyUSB_not_here'):
        made.node.start()


def test_startup_refuses_a_calibration_for_other_ids(rig, tmp_path):
    made = rig(start=False)
    document = yaml.safe_load(open(made.calibration))
    document['motors']['motor6']['dxl_id'] = 16
    yaml.safe_dump(document, open(made.calibration, 'w'))
    with pytest.raises(BridgeStartupError, match='motor6 was calibrated as ID 16'):
        made.node.start()


# every rate the virtual bus offers; 4.5 Mbit/s has no termios speed and no SDK support
@pytest.mark.parametrize('baud', sorted(ct.BAUD_RATES.values()))
def test_the_port_runs_at_the_configured_baud_rate(rig, baud):
    if baud not in bl.SDK_BAUD_RATES:
        with pytest.raises(P.ParamError, match='baud_rate'):
            bl.BRIDGE_TABLE.candidate(bl.BRIDGE_TABLE.defaults(), {'baud_rate': baud})
        return
    bus = VirtualBus(IDS, baud=baud).start()  # the axes hear only a client at their rate
    made = rig(bus=bus, baud_rate=baud)
    made.wait_state('ready')
    assert made.node._bus.baud_in_use == baud  # read back from the port's termios settings
    _, values = made.diagnostic('bus')
    assert values['baud_rate'] == str(baud)


def test_a_bus_at_another_rate_is_named_in_the_refusal(rig):
    bus = VirtualBus(IDS, baud=57_600).start()  # factory servos
    made = rig(bus=bus, start=False, baud_rate=1_000_000)
    with pytest.raises(BridgeStartupError, match='no answer from motor1 .* at 1000000 bit/s'):
        made.node.start()


def test_startup_configures_and_aligns_without_torque(rig):
    bus = VirtualBus(IDS).start()
    bus.move_shaft(2, 300)  # turned by hand: the old goal is 300 ticks away
    made = rig(bus=bus)
    made.wait_state('ready')
    assert made.registers(ct.OPERATING_MODE) == [4] * 8
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8
    made.h.spin_until(lambda: made.registers(ct.GOAL_POSITION) == made.registers(
        ct.PRESENT_POSITION), 5, 'goals aligned')  # a Sync Write has no reply: wait for it
    assert made.registers(ct.PROFILE_VELOCITY) == [208] * 8
    made.h.spin_until(lambda: made.registers(ct.BUS_WATCHDOG) == [25] * 8, 5, 'watchdog armed')


def test_startup_turns_torque_off_on_both_axes_before_any_eeprom_write(rig):
    # e-Manual 2XL430-W250, Control Table: the EEPROM of a unit is locked while torque is on
    # in either of its axes. Servos left in position mode with torque on (a Wizard session,
    # another program): motor1's mode cannot change while motor2 still holds torque.
    bus = VirtualBus(IDS).start()
    for dxl_id in IDS:
        bus.axis(dxl_id).set_register(ct.OPERATING_MODE, ct.OperatingMode.POSITION)
        bus.axis(dxl_id).set_register(ct.TORQUE_ENABLE, 1)
    made = rig(bus=bus)
    made.wait_state('ready')
    assert made.registers(ct.OPERATING_MODE) == [4] * 8
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8


def test_on_start_policy_turns_torque_on_without_a_jump(rig):
    bus = VirtualBus(IDS).start()
    bus.move_shaft(5, -700)
    before = [bus.axis(i).register(ct.PRESENT_POSITION) for i in IDS]
    made = rig(bus=bus, torque_policy='on_start')
    made.wait_state('holding')
    assert made.registers(ct.TORQUE_ENABLE) == [1] * 8
    made.h.spin_for(0.3)
    assert made.registers(ct.PRESENT_POSITION) == before


# -- the lifecycle (ros2 lifecycle set ... goes through these services) ----------------------
def lifecycle(made, transition):
    """Trigger a transition through /dynamixel_bridge/change_state; return (success, state)."""
    request = ChangeState.Request()
    request.transition.label = transition  # by label, as `ros2 lifecycle set` names them
    success = made.h.call(ChangeState, '/dynamixel_bridge/change_state', request).success
    state = made.h.call(GetState, '/dynamixel_bridge/get_state', GetState.Request())
    return success, state.current_state.label


def test_lifecycle_transitions_drive_the_port_and_the_torque(rig):
    made = rig(start=False, autostart=False)
    made.h.spin_for(0.3)
    assert made.bridge_state[-1].data == 'starting' and not made.node._bus.is_open
    with DxlBus(made.bus.device_path, 1_000_000):  # unconfigured: the port is free
        pass
    assert lifecycle(made, 'configure') == (True, 'inactive')
    made.wait_state('ready')  # port open, servos identified, goals aligned, torque off
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8
    made.h.spin_until(lambda: made.states, 5, 'motor_states while inactive')
    assert lifecycle(made, 'activate') == (True, 'active')
    made.wait_state('holding')
    assert made.registers(ct.TORQUE_ENABLE) == [1] * 8
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    assert lifecycle(made, 'deactivate') == (True, 'inactive')
    made.wait_state('ready')
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8
    assert made.call(SetBool, 'enable_torque', data=True).success  # the same as activate
    assert made.node.lifecycle_state == 'active'
    assert made.call(Trigger, 'emergency_stop').success  # ... and an e-stop deactivates
    made.wait_state('estop')
    assert made.node.lifecycle_state == 'inactive'
    assert lifecycle(made, 'cleanup') == (True, 'unconfigured')
    made.wait_state('starting')
    with DxlBus(made.bus.device_path, 1_000_000):  # the port was released
        pass
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8
    assert lifecycle(made, 'configure') == (True, 'inactive')
    made.wait_state('ready')


def test_transitions_are_not_held_up_by_goals_coming_in(rig):
    # A transition holds both locks while it stops the control thread, and joins it for up
    # to 5 s. The thread took the BridgeCore lock for an arriving goal without the node lock,
    # so it could wait for the transition (found in review; these runs did not catch it
    # stalling before the fix: a guard on the transitions' time with goals coming in).
    made = rig(torque_policy='on_start')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    with made.sending([0.1] * 8, 0.002):
        made.h.spin_for(0.2)
        for transition in ('deactivate', 'cleanup'):
            started = time.monotonic()
            success, _ = lifecycle(made, transition)
            took = time.monotonic() - started
            assert success, transition
            # the call itself waits 0.2 s for the new client (harness) and reads the state
            assert took < 2.5, f'{transition} took {took:.2f} s with goals coming in'
    assert made.node.lifecycle_state == 'unconfigured'


def test_a_publisher_faster_than_the_control_rate_leaves_the_rate_alone(rig):
    # Goals taken at a cycle's start were counted as the next cycle's first arrival, at
    # phase 0: with a publisher faster than the control rate the phase steering then moved
    # every deadline by its full 5 % (the rate ran about 5 % off control_rate).
    made = rig(torque_policy='on_start', control_rate=50.0)
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    with made.sending([0.1] * 8, 0.004):  # about 200 Hz, four goals a cycle
        made.h.spin_for(0.5)
        cycles, started = made.node.stats.cycles, time.monotonic()
        made.h.spin_for(4.0)
        rate = (made.node.stats.cycles - cycles) / (time.monotonic() - started)
    assert rate == pytest.approx(50.0, rel=0.02)


def test_a_configure_error_goes_to_error_processing_with_torque_off(rig):
    bus = VirtualBus(range(1, 8)).start()  # motor8 missing
    made = rig(bus=bus, start=False, autostart=False, calibrate=False)
    assert lifecycle(made, 'configure') == (False, 'unconfigured')
    assert 'no answer from motor8 (ID 8)' in made.node._configure_error
    assert not made.node._bus.is_open
    with DxlBus(bus.device_path, 1_000_000):
        pass
    assert all(bus.axis(i).register(ct.TORQUE_ENABLE) == 0 for i in bus.ids)
    made.h.spin_until(lambda: made.bridge_state[-1].data == 'starting', 5, 'starting')
    assert lifecycle(made, 'activate')[0] is False  # not configured


def test_activate_is_refused_while_a_motor_is_faulted(rig):
    made = rig(start=False, autostart=False)
    made.bus.set_hardware_error(5, 'overload')  # latched before configure
    assert lifecycle(made, 'configure') == (True, 'inactive')
    made.wait_state('fault')
    assert lifecycle(made, 'activate') == (False, 'inactive')
    assert 'motor5 (ID 5)' in made.node._activate_error
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8


# -- goals and states --------------------------------------------------------------------------
# the control thread takes motor_goals on a wait set of its own (rclpy_take), or on public rclpy
# only (the executor's callback queues for it): both paths
INTAKE_PATHS = pytest.mark.parametrize('public', [False, True], ids=['raw_take', 'public_rclpy'])


@INTAKE_PATHS
def test_goals_reach_the_goal_registers_and_states_come_back(rig, monkeypatch, public):
    monkeypatch.setattr(rclpy_take, 'AVAILABLE', not public)
    made = rig(torque_policy='on_start')
    assert made.node._goal_intake.public == public
    angles = [0.05 * i for i in range(1, 9)]
    made.stream(angles, 0.3)
    made.wait_state('running')
    made.h.spin_until(lambda: made.registers(ct.GOAL_POSITION) == [
        ticks(made, n, a) for n, a in zip(NAMES, angles)], 5, 'goal registers')
    made.stream(angles, 0.8)
    last = made.states[-1]
    assert list(last.name) == list(NAMES)
    assert last.position == pytest.approx(angles, abs=2 * ct.RAD_PER_TICK)
    assert len(last.velocity) == len(last.effort) == 8
    status, values = made.diagnostic('bus')
    assert values['state'] == 'RUNNING' and float(values['cycle_time_median_ms']) > 0.0


@INTAKE_PATHS
def test_a_goal_is_written_when_it_arrives_not_at_the_next_cycle(rig, monkeypatch, public):
    # one cycle a second: a goal sent just after a cycle used to wait ~1 s for the next one
    monkeypatch.setattr(rclpy_take, 'AVAILABLE', not public)
    made = rig(torque_policy='on_start', control_rate=1.0, bus_watchdog=0.0,
               command_timeout=5.0)
    made.stream([0.0] * 8, 0.3)
    made.wait_state('running')
    for step, angle in enumerate((0.1, 0.2, 0.3), start=1):
        count = len(made.states)
        made.h.spin_until(lambda: len(made.states) > count, 5, 'a control cycle')
        sent = time.monotonic()
        made.send([angle] * 8)
        made.h.spin_until(lambda: made.registers(ct.GOAL_POSITION, ids=[1]) == [
            ticks(made, 'motor1', angle)], 5, f'goal {step} on the bus')
        waited = time.monotonic() - sent
        assert waited < 0.5, f'goal {step} reached the bus {waited:.3f} s after it was sent'
    assert made.node.stats.cycles <= 8  # still one cycle a second


def test_a_new_profile_reaches_the_servos_before_a_goal_written_on_arrival(rig):
    made = rig(torque_policy='on_start', control_rate=1.0, bus_watchdog=0.0,
               command_timeout=5.0)
    made.stream([0.0] * 8, 0.3)
    made.wait_state('running')
    count = len(made.states)
    made.h.spin_until(lambda: len(made.states) > count, 5, 'a control cycle')
    written = []
    made.bus.add_write_listener(lambda wall, dxl_id, address, data: written.append(address))
    results = made.h.set_params('dynamixel_bridge', profile_velocity=2.0)
    assert results[0].successful, results[0].reason
    made.send([0.2] * 8)
    made.h.spin_until(lambda: made.registers(ct.GOAL_POSITION, ids=[1]) == [
        ticks(made, 'motor1', 0.2)], 5, 'the goal on the bus')
    assert ct.PROFILE_VELOCITY.address in written, written
    # the cycle writes the new profile first; the goal does not jump ahead of it
    assert written.index(ct.PROFILE_VELOCITY.address) < written.index(
        ct.GOAL_POSITION.address), written


def test_one_sync_read_per_cycle_and_unchanged_goals_sent_every_goal_resend_s(rig):
    made = rig(torque_policy='on_start', diagnostics_period=60.0)
    made.stream([0.1] * 8, 0.3)
    bus = made.bus
    before = dict(bus.instruction_counts)
    cycles_before = made.node.stats.cycles
    started = time.monotonic()
    made.stream([0.1] * 8, 0.5)
    elapsed = time.monotonic() - started
    cycles = made.node.stats.cycles - cycles_before
    counts = {k: bus.instruction_counts[k] - before.get(k, 0) for k in bus.instruction_counts}
    assert cycles > 5
    assert abs(counts.get('sync_read', 0) - cycles) <= 1
    # the same goals: sent again at the first cycle GOAL_RESEND_S after the last packet (a
    # cycle every 20 ms), not every cycle; nothing else written
    period = 1.0 / 50.0
    assert elapsed / (GOAL_RESEND_S + period) - 2 <= counts.get('sync_write', 0) <= \
        elapsed / GOAL_RESEND_S + 2 < cycles
    assert counts.get('read', 0) == counts.get('write', 0) == 0
    written = counts.get('sync_write', 0)
    for step in range(1, 11):  # goals that change: every one written
        made.send([0.1 + 0.01 * step] * 8)
        made.h.spin_until(lambda: made.registers(ct.GOAL_POSITION, ids=[1]) == [
            ticks(made, 'motor1', 0.1 + 0.01 * step)], 5, f'goal {step} on the bus')
    assert bus.instruction_counts['sync_write'] - before.get('sync_write', 0) >= written + 10


def test_the_slow_poll_still_reads_every_servo_at_200_hz(rig):
    # 200 Hz leaves about 1.3 ms of a 5 ms period: the voltage and temperature of eight
    # servos (1.34 ms of wire) and their watchdogs (1.18 ms) no longer fit in one read; the
    # control thread reads them a few servos at a time between its cycles (how many fit:
    # test_slow_poll_gives_the_largest_piece_that_fits)
    made = rig(torque_policy='on_start', control_rate=200.0)
    made.bus.set_supply_voltage(11.3, 3)
    made.stream([0.1] * 8, 1.0)
    readings = {name: made.diagnostic(name)[1] for name in NAMES}
    assert readings['motor3']['input_voltage_V'] == '11.3'
    assert {r['input_voltage_V'] for n, r in readings.items() if n != 'motor3'} == {'11.1'}
    assert 'unknown' not in {r['temperature_degC'] for r in readings.values()}
    assert all(made.node._core.by_id[i].watchdog == bl.watchdog_units(0.5) for i in IDS)


def test_out_of_limit_goal_is_refused_and_never_written(rig):
    made = rig(torque_policy='on_start', position_max=[0.5] * 8)
    made.stream([0.2] * 8, 0.3)
    made.h.spin_until(lambda: made.registers(ct.GOAL_POSITION) == [
        ticks(made, n, 0.2) for n in NAMES], 5, 'the good goal')
    written = []
    made.bus.add_write_listener(
        lambda wall, dxl_id, address, data: written.append((dxl_id, address, bytes(data))))
    bad = [0.2] * 7 + [0.6]  # motor8 beyond position_max: the whole pose is refused
    made.stream(bad, 0.3)
    assert made.node._core.goals_refused >= 1
    assert 'motor8 goal 0.6000 rad is above position_max 0.5 rad' in made.node._core.last_refusal
    forbidden = ct.encode(ct.GOAL_POSITION, ticks(made, 'motor8', 0.6))
    assert (8, ct.GOAL_POSITION.address, forbidden) not in written
    assert made.register(8, ct.GOAL_POSITION) == ticks(made, 'motor8', 0.2)
    _, values = made.diagnostic('bus')
    assert 'above position_max' in values['last_refusal']


# a velocity that claims the goal moves that fast must not widen the jump allowance
@pytest.mark.parametrize('claimed_velocity', [None, 1000.0, -1000.0, float('inf')])
def test_goals_far_from_the_present_position_are_caught_up_with(rig, claimed_velocity):
    speed, period = 1.5, 0.02  # rad/s; control_rate 50 Hz
    velocities = None if claimed_velocity is None else [claimed_velocity] * 8
    made = rig(torque_policy='on_start', goal_catch_up_speed=speed, profile_velocity=6.0)
    made.wait_state('holding')  # torque on at the present positions (angle 0)
    start = made.registers(ct.GOAL_POSITION)
    made.stream([0.0] * 8, 0.3)  # following goals at the present position: no catch-up
    made.wait_state('running')
    assert made.node._core.catching_up == []
    writes = []  # (wall time, ID, GOAL_POSITION) as the servos received them

    def on_write(wall, dxl_id, address, data):
        if address == ct.GOAL_POSITION.address:
            writes.append((wall, dxl_id, ct.decode(ct.GOAL_POSITION, bytes(data[:4]))))

    made.bus.add_write_listener(on_write)
    logs = made.h.collect(Log, '/rosout')
    goal = [3.0 - 0.1 * i for i in range(8)]  # about 3 rad away: a jump
    target = [ticks(made, n, a) for n, a in zip(NAMES, goal)]
    deadline = time.monotonic() + 20.0
    while made.registers(ct.GOAL_POSITION) != target and time.monotonic() < deadline:
        made.send(goal, velocities=velocities)
        made.h.spin_for(0.02)
    assert made.registers(ct.GOAL_POSITION) == target, 'never reached the goal'
    _, values = made.diagnostic('bus')
    assert values['catching_up'] == 'none'
    # one 'caught up' line, at the end (a throttled 'catching up' fell through to it before)
    caught = [m.msg for m in logs if m.name == 'dynamixel_bridge' and 'caught up' in m.msg]
    assert len(caught) <= 1, caught
    first = {}
    for wall, dxl_id, value in writes:
        if value == start[dxl_id - 1]:
            continue  # still holding: no goal yet
        first.setdefault(dxl_id, (wall, start[dxl_id - 1]))
        if value == target[dxl_id - 1]:
            continue  # caught up: the goal itself (from within goal_jump_threshold)
        t0, v0 = first[dxl_id]
        moved = abs(value - v0) * ct.RAD_PER_TICK
        assert moved <= speed * (wall - t0 + 2 * period) + 2 * ct.RAD_PER_TICK, (
            f'ID {dxl_id}: {moved:.3f} rad in {wall - t0:.3f} s')
    assert set(first) == set(IDS)
    took = max(w for w, _, v in writes if v != start[0]) - first[1][0]
    assert took >= (3.0 - 0.1 - 0.1) / speed - 0.1  # no jump: it took the time the speed asks


def test_a_partial_pose_is_refused_and_left_out_motors_do_not_stay_fresh(rig):
    made = rig(torque_policy='on_start', command_timeout=0.3)
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    full = made.registers(ct.GOAL_POSITION)
    refused = made.node._core.goals_refused
    made.stream([0.2] * 7, 0.8, names=NAMES[:7])  # motor8 left out: not a pose
    assert made.node._core.goals_refused > refused
    assert 'missing motor(s) motor8' in made.node._core.last_refusal
    made.wait_state('holding')  # the whole pose went stale, motor8 with it
    assert made.registers(ct.GOAL_POSITION)[:7] != [ticks(made, n, 0.2) for n in NAMES[:7]]
    assert made.registers(ct.GOAL_POSITION) == made.registers(ct.PRESENT_POSITION)
    assert full == [ticks(made, n, 0.1) for n in NAMES]


def test_a_second_motor_goals_publisher_faults_and_names_both_nodes(rig, rclpy_context):
    made = rig(torque_policy='on_start')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    held = [ticks(made, n, 0.1) for n in NAMES]
    other = Node('second_gait', context=rclpy_context)  # another stack's kinematics
    try:
        other_pub = other.create_publisher(JointState, 'motor_goals', 10)
        deadline = time.monotonic() + 10.0
        while made.node._core.state != bl.BridgeState.FAULT and time.monotonic() < deadline:
            made.send([0.1] * 8)
            made.send([-0.4] * 8, publisher=other_pub)
            made.h.spin_for(0.02)
        made.wait_state('fault')
        detail = made.node._core.detail
        assert '2 publishers of motor_goals' in detail, detail
        assert '/second_gait' in detail and '/test_probe' in detail, detail
        for _ in range(20):  # both go on: neither is followed
            made.send([0.1] * 8)
            made.send([-0.4] * 8, publisher=other_pub)
            made.h.spin_for(0.02)
        assert made.registers(ct.GOAL_POSITION) == made.registers(ct.PRESENT_POSITION)
        assert made.registers(ct.GOAL_POSITION) != [ticks(made, n, -0.4) for n in NAMES]
        response = made.call(SetBool, 'enable_torque', data=True)
        assert not response.success and 'publishers of motor_goals' in response.message
        other.destroy_publisher(other_pub)
        made.wait_state('holding')  # one publisher left: follows fresh goals again
        made.stream([0.1] * 8, 0.5)
        made.wait_state('running')
        made.h.spin_until(lambda: made.registers(ct.GOAL_POSITION) == held, 5, 'goals again')
    finally:
        other.destroy_node()


def test_stale_goals_hold_position(rig):
    made = rig(torque_policy='on_start', command_timeout=0.2, profile_velocity=0.5)
    made.stream([0.8] * 8, 0.2)  # 1.6 s away at 0.5 rad/s: still moving when goals stop
    made.wait_state('running')
    made.wait_state('holding')  # no more goals: stale after 0.2 s
    assert 'stale' in made.node._core.detail
    made.h.spin_for(0.2)
    held = made.registers(ct.GOAL_POSITION)
    assert held == made.registers(ct.PRESENT_POSITION)  # stopped where it was
    assert held != [ticks(made, n, 0.8) for n in NAMES]
    made.stream([0.1] * 8, 0.3)  # fresh goals again: follows again
    made.wait_state('running')


# -- faults ------------------------------------------------------------------------------------
def test_hardware_error_holds_everything_until_reboot_restores_the_turns(rig):
    bus = VirtualBus(IDS, reboot_time=0.05).start()
    bus.move_shaft(3, 2 * ct.TICKS_PER_REV)  # servo 3 two turns up since power-on
    made = rig(bus=bus, torque_policy='on_start')
    made.stream([0.1] * 8, 0.5)
    made.wait_state('running')
    angle_before = made.node._core.status['motor3'].angle
    bus.set_hardware_error(3, 'overload')  # torque off on servo 3 (SHUTDOWN)
    made.wait_state('fault')
    assert 'motor3 (ID 3) hardware error: overload' in made.node._core.detail
    held = made.registers(ct.GOAL_POSITION)
    made.stream([0.3] * 8, 0.3)  # the gait goes on: nothing moves
    assert made.registers(ct.GOAL_POSITION) == held
    assert made.registers(ct.TORQUE_ENABLE) == [1, 1, 0, 1, 1, 1, 1, 1]
    status, values = made.diagnostic('motor3')
    assert status.level == bytes((bl.ERROR,)) and values['hardware_error'] == 'overload'
    response = made.call(Trigger, 'reboot_faulted')
    assert response.success, response.message
    made.wait_state('holding')
    assert made.register(3, ct.HARDWARE_ERROR_STATUS) == 0
    assert made.registers(ct.TORQUE_ENABLE) == [1] * 8
    assert 0 <= made.register(3, ct.PRESENT_POSITION) < ct.TICKS_PER_REV  # the servo forgot...
    assert made.node._core.status['motor3'].turn_offset == 2 * ct.TICKS_PER_REV  # ...we did not
    assert made.node._core.status['motor3'].angle == pytest.approx(angle_before, abs=0.01)


def test_reboot_faulted_reports_a_servo_that_faults_again(rig):
    made = rig(torque_policy='on_start')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    made.bus.set_supply_voltage(5.0, 3)  # below MIN_VOLTAGE_LIMIT (6.0 V): input voltage error
    made.wait_state('fault')
    assert 'motor3 (ID 3) hardware error: input voltage' in made.node._core.detail
    angle = made.node._core.status['motor3'].angle
    response = made.call(Trigger, 'reboot_faulted')  # the supply is still low
    assert not response.success, response.message
    assert 'motor3 (ID 3) rebooted but faulted again' in response.message
    assert 'input voltage' in response.message
    assert made.node._core.faulted_ids == [3] and made.node._core.state == bl.BridgeState.FAULT
    made.h.spin_for(0.2)
    assert made.node._core.state == bl.BridgeState.FAULT
    assert made.node._core.status['motor3'].angle == pytest.approx(angle, abs=0.01)
    made.bus.set_supply_voltage(12.0, 3)  # supply fixed: the next reboot clears it
    response = made.call(Trigger, 'reboot_faulted')
    assert response.success, response.message
    made.wait_state('holding')
    assert made.registers(ct.TORQUE_ENABLE) == [1] * 8
    assert made.node._core.status['motor3'].angle == pytest.approx(angle, abs=0.01)


@pytest.mark.parametrize('inject, expected, recover', [
    # a servo that stops answering: lost after servo_lost_timeout, everything holds
    (lambda bus: bus.set_silent(5), 'fault', lambda bus: bus.set_silent(5, False)),
    # one corrupt reply costs one cycle of that servo, nothing else
    (lambda bus: bus.corrupt_crc(2, count=1), 'running', None),
    # a slow reply within the packet timeout only makes the cycle longer
    (lambda bus: bus.set_latency(0.01, dxl_id=4), 'running', None),
    # replies later than the packet timeout: the servos count as silent, everything holds
    (lambda bus: bus.set_latency(0.2, dxl_id=4), 'fault', lambda bus: bus.clear_faults()),
    # the supply sags below MIN_VOLTAGE_LIMIT: input-voltage alert, everything holds
    (lambda bus: bus.set_supply_voltage(5.5), 'fault', lambda bus: bus.set_supply_voltage(11.1)),
])
def test_injected_faults_end_in_their_documented_state(rig, inject, expected, recover):
    made = rig(torque_policy='on_start', servo_lost_timeout=0.1)
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    inject(made.bus)
    made.stream([0.1] * 8, 0.5)
    made.wait_state(expected)
    if expected == 'fault':
        recover(made.bus)
        response = made.call(Trigger, 'reboot_faulted')
        assert response.success, response.message
        made.wait_state('holding')
        made.stream([0.1] * 8, 0.3)
        made.wait_state('running')


def test_crc_errors_show_in_the_success_rate(rig):
    made = rig(torque_policy='on_start')
    made.bus.corrupt_crc(2, count=3)
    made.stream([0.1] * 8, 0.5)
    _, values = made.diagnostic('motor2')
    assert float(values['comm_success_rate_percent']) < 100.0
    assert made.node._core.state == bl.BridgeState.RUNNING


def test_port_vanishes_and_comes_back_with_torque_off(rig, tmp_path):
    bus = VirtualBus(IDS, link_path=str(tmp_path / 'u2d2')).start()
    made = rig(bus=bus, torque_policy='on_start')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    bus.vanish_port()
    made.wait_state('port_lost')
    status, _ = made.diagnostic('bus')
    assert status.level == bytes((bl.ERROR,))
    bus.restore_port()
    made.wait_state('ready')  # reconnected: torque off until asked again
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8
    assert made.call(SetBool, 'enable_torque', data=True).success
    made.wait_state('holding')


def test_emergency_stop_while_the_port_is_lost_says_what_is_known(rig, tmp_path):
    bus = VirtualBus(IDS, link_path=str(tmp_path / 'u2d2')).start()
    made = rig(bus=bus, torque_policy='on_start')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    made.bus.vanish_port()
    made.wait_state('port_lost')
    response = made.call(Trigger, 'emergency_stop')
    assert not response.success, response.message  # nothing was written or confirmed
    assert 'nothing was written, torque state unknown' in response.message
    assert 'bus watchdog 0.5 s' in response.message
    assert not response.message.startswith('torque off')
    made.bus.restore_port()
    made.wait_state('estop')  # the e-stop holds once the port is back, torque off
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8
    response = made.call(Trigger, 'emergency_stop')
    assert response.success and response.message == 'torque off, confirmed by every servo'


def test_a_stalled_bridge_recovers_from_tripped_watchdogs(rig):
    made = rig(torque_policy='on_start', bus_watchdog=0.1)
    made.stream([0.1] * 8, 0.3)
    made.h.spin_until(lambda: made.registers(ct.BUS_WATCHDOG) == [5] * 8, 5, 'armed')
    deadline = time.monotonic() + 5.0
    with made.node._lock:  # the bridge stalls (as behind a long service call): servos trip
        while made.registers(ct.BUS_WATCHDOG) != [-1] * 8 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert made.registers(ct.BUS_WATCHDOG) == [-1] * 8
    made.stream([0.2] * 8, 0.5)
    made.h.spin_until(lambda: made.registers(ct.BUS_WATCHDOG) == [5] * 8, 5, 're-armed')
    made.stream([0.2] * 8, 0.3)
    made.h.spin_until(lambda: made.registers(ct.GOAL_POSITION) == [
        ticks(made, n, 0.2) for n in NAMES], 5, 'goals accepted again')


def test_executor_calls_answer_promptly_while_reconnecting_to_silent_servos(rig, tmp_path):
    # The port is back but the servos are silent (their supply off): each reconnection pings
    # every servo to its timeouts (about 2.4 s here). The control thread did that under the
    # BridgeCore lock, which the executor's slow timer takes, so parameter services and
    # /diagnostics waited seconds behind it (issue 22: 4.9 s for a get_parameters).
    bus = VirtualBus(IDS, link_path=str(tmp_path / 'u2d2')).start()
    made = rig(bus=bus, torque_policy='on_start')
    made.wait_state('holding')
    client = made.h.probe.create_client(GetParameters, '/dynamixel_bridge/get_parameters')
    made.h.spin_until(client.service_is_ready, 10, 'get_parameters')
    made.h.spin_for(0.2)
    bus.vanish_port()
    made.wait_state('port_lost')
    for dxl_id in IDS:
        bus.set_silent(dxl_id)
    bus.restore_port()
    diagnostics, began_s = len(made.diagnostics), time.monotonic()
    worst = 0.0
    while 'no answer from motor1 (ID 1)' not in made.node._core.detail:  # one whole attempt
        assert time.monotonic() < began_s + 15.0, 'no reconnection to the silent servos'
        began = time.monotonic()
        future = client.call_async(GetParameters.Request(names=['control_rate']))
        made.h.spin_until(future.done, 10, 'get_parameters')
        worst = max(worst, time.monotonic() - began)
    assert worst < 0.5, f'get_parameters took {worst:.2f} s while reconnecting'
    took = time.monotonic() - began_s
    # diagnostics_period 0.2 s: /diagnostics go on through the reconnection
    assert len(made.diagnostics) - diagnostics >= took / 0.2 / 2, f'{took:.1f} s'


def test_a_deactivate_request_during_a_reconnection_leaves_the_node_running(rig, tmp_path):
    # Back from a lost port with torque off, the control thread deactivated the node itself.
    # A ~/change_state deactivate that came during the reconnection was in transition then:
    # the second transition raised in the control thread, which ended the node (issue 22).
    bus = VirtualBus(IDS, link_path=str(tmp_path / 'u2d2')).start()
    made = rig(bus=bus, torque_policy='on_start')
    made.wait_state('holding')
    client = made.h.probe.create_client(ChangeState, '/dynamixel_bridge/change_state')
    made.h.spin_until(client.service_is_ready, 10, 'change_state')
    made.h.spin_for(0.2)
    bus.vanish_port()
    made.wait_state('port_lost')
    request = ChangeState.Request()
    request.transition.label = 'deactivate'
    futures = []

    def on_write(wall, dxl_id, address, data):
        if address == ct.TORQUE_ENABLE.address and not futures:  # the reconnection's torque off
            futures.append(client.call_async(request))

    bus.add_write_listener(on_write)
    bus.set_latency(0.003)  # a slower bring-up: the request is in transition before it ends
    bus.restore_port()
    made.h.spin_until(lambda: futures and futures[0].done(), 10, 'the deactivate response')
    assert futures[0].result().success
    made.wait_state('ready')
    made.h.spin_for(0.5)  # an error of the control thread would be raised here
    assert made.node.lifecycle_state == 'inactive'
    state = made.h.call(GetState, '/dynamixel_bridge/get_state', GetState.Request())
    assert state.current_state.label == 'inactive'
    cycles = made.node.stats.cycles
    made.h.spin_for(0.3)
    assert made.node.stats.cycles > cycles  # the control cycle runs on


def test_a_control_thread_given_up_on_ends_without_running_beside_the_next(rig, monkeypatch):
    # Stopping the cycle waits CONTROL_THREAD_JOIN_S for the control thread. One still running
    # then (stalled) waited for its next deadline on the stop event of the thread started after
    # it, not on its own: two control threads ran (issue 22).
    monkeypatch.setattr(bridge_loop, 'CONTROL_THREAD_JOIN_S', 0.05)
    made = rig(control_rate=1.0, bus_watchdog=0.0)  # a period of 1 s: the old thread's wait
    made.wait_state('ready')
    old = made.node.control_loop.thread
    stalled, release = threading.Event(), threading.Event()
    apply = realtime.apply_thread_priority

    def stalling(priority, started_with=None):
        if threading.current_thread() is old:
            stalled.set()
            release.wait(10.0)
        return apply(priority, started_with)

    monkeypatch.setattr(realtime, 'apply_thread_priority', stalling)
    assert made.h.set_params('dynamixel_bridge', control_thread_priority=1)[0].successful
    made.h.spin_until(stalled.is_set, 5, 'the control thread stalled')
    try:
        assert made.node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS  # gives up on it
        assert made.node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert made.node.control_loop.thread is not old
    finally:
        release.set()
    old.join(timeout=0.5)
    assert not old.is_alive(), 'the old control thread runs beside the new one'
    made.wait_state('ready')
    cycles = made.node.stats.cycles
    made.h.spin_for(1.5)
    assert made.node.stats.cycles > cycles  # the new one runs


# -- services ----------------------------------------------------------------------------------
def test_emergency_stop_and_enable_torque(rig):
    made = rig(torque_policy='on_start')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    response = made.call(Trigger, 'emergency_stop')
    assert response.success, response.message
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8  # off before the response came back
    made.wait_state('estop')
    made.stream([0.4] * 8, 0.3)  # refused while stopped
    assert 'ESTOP' in made.node._core.last_refusal
    made.bus.move_shaft(1, 400)  # someone moves a spool while torque is off
    response = made.call(SetBool, 'enable_torque', data=True)
    assert response.success, response.message
    assert made.registers(ct.TORQUE_ENABLE) == [1] * 8
    assert made.register(1, ct.GOAL_POSITION) == made.register(1, ct.PRESENT_POSITION)
    made.wait_state('holding')
    response = made.call(SetBool, 'enable_torque', data=False)
    assert response.success and made.registers(ct.TORQUE_ENABLE) == [0] * 8
    made.wait_state('ready')


def test_enable_torque_is_refused_while_faulted(rig):
    made = rig()
    made.bus.set_hardware_error(2, 'overheating')
    made.h.spin_until(lambda: made.node._core.faulted_ids == [2], 5, 'the alert seen')
    response = made.call(SetBool, 'enable_torque', data=True)
    assert not response.success and 'reboot_faulted' in response.message
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8


def test_emergency_stop_during_a_fault_keeps_torque_refused_until_reboot(rig):
    made = rig(torque_policy='on_start')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    made.bus.set_hardware_error(3, 'overload')
    made.wait_state('fault')
    response = made.call(Trigger, 'emergency_stop')
    assert response.success, response.message
    made.wait_state('estop')
    assert 'motor3 (ID 3)' in made.node._core.detail  # the fault is not hidden
    status, _ = made.diagnostic('bus')
    assert status.level == bytes((bl.ERROR,))
    response = made.call(SetBool, 'enable_torque', data=True)
    assert not response.success
    assert 'motor3 (ID 3)' in response.message and '~/reboot_faulted' in response.message
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8
    assert made.node._core.state == bl.BridgeState.ESTOP
    assert made.node._core.faulted_ids == [3]
    made.stream([0.3] * 8, 0.3)  # the gait goes on: refused, nothing follows
    assert made.node._core.state == bl.BridgeState.ESTOP and 'ESTOP' in \
        made.node._core.last_refusal
    response = made.call(Trigger, 'reboot_faulted')
    assert response.success, response.message
    assert made.node._core.faulted_ids == []
    assert made.node._core.state == bl.BridgeState.ESTOP  # the e-stop stays in force
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8
    response = made.call(SetBool, 'enable_torque', data=True)
    assert response.success, response.message
    assert made.registers(ct.TORQUE_ENABLE) == [1] * 8
    made.wait_state('holding')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')


@pytest.mark.parametrize('inject, final', [
    # the servo takes the write but its torque stays off, without any alert (a brown-out)
    (lambda bus: bus.axis(4).set_register(ct.TORQUE_ENABLE, 0), 'ready'),
    # a hardware error latches just as torque goes on (SHUTDOWN keeps TORQUE_ENABLE at 0)
    (lambda bus: bus.set_hardware_error(4, 'overload'), 'fault'),
])
def test_enable_torque_reads_torque_back_and_refuses_a_servo_without_it(rig, inject, final):
    made = rig()
    made.wait_state('ready')

    def on_write(wall, dxl_id, address, data):
        if dxl_id == 4 and address == ct.TORQUE_ENABLE.address and data[0] == 1:
            inject(made.bus)

    made.bus.add_write_listener(on_write)
    response = made.call(SetBool, 'enable_torque', data=True)
    assert not response.success
    assert 'motor4 (ID 4)' in response.message and 'TORQUE_ENABLE reads 0' in response.message
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8  # the others went off again
    assert made.node._core.state not in (bl.BridgeState.HOLDING, bl.BridgeState.RUNNING)
    assert not made.node._core.torque_on
    made.stream([0.3] * 8, 0.3)
    made.wait_state(final)
    assert made.registers(ct.TORQUE_ENABLE) == [0] * 8


def test_capture_calibration_is_read_at_the_next_start(rig, rclpy_context, tmp_path):
    bus = VirtualBus(IDS).start()
    first = rig(bus=bus, calibrate=False)  # no file yet: angles from tick 0
    first.wait_state('ready')
    bus.move_shaft(4, 1000)
    first.h.spin_for(0.2)
    response = first.call(Trigger, 'capture_calibration')
    assert response.success, response.message
    saved = bl.load_calibration(first.calibration, bl.motors_from_params(
        bl.BRIDGE_TABLE.defaults()))
    turns = {name: s.turn_offset for name, s in first.node._core.status.items()}
    assert saved == {f'motor{i}': bus.axis(i).register(ct.PRESENT_POSITION)
                     + turns[f'motor{i}'] for i in IDS}
    first.h.spin_for(0.2)
    assert first.states[-1].position == pytest.approx([0.0] * 8, abs=1e-9)
    first.close(close_bus=False)  # torque off, port released; the bus serves the next one
    second = rig(bus=bus, calibrate=False)
    second.h.spin_until(lambda: second.states, 5, 'motor_states')
    assert second.states[-1].position == pytest.approx([0.0] * 8, abs=1e-9)


def test_capture_calibration_is_refused_while_running(rig):
    made = rig(torque_policy='on_start')
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    response = made.call(Trigger, 'capture_calibration')
    assert not response.success and 'RUNNING' in response.message


def documented_bridge_states():
    """Return the first-column words of the state table in msg_docs/bridge_state.md."""
    text = open(os.path.join(REPO, 'msg_docs', 'bridge_state.md')).read()
    return [w for w in re.findall(r'^\| `([a-z_]+)` \|', text, re.MULTILINE) if w != 'data']


def test_bridge_state_is_the_bare_name_documented_in_one_place(rig):
    assert sorted(documented_bridge_states()) == sorted(s.value.lower() for s in bl.BridgeState)
    for name in ('README.md', 'msg_docs/diagnostics.md'):  # they link, they do not re-list
        text = open(os.path.join(REPO, name)).read()
        assert '`starting`, `ready`' not in text and 'starting / ready' not in text, name
        assert 'bridge_state.md' in text, name
    made = rig(torque_policy='on_start')  # ready, holding, running, fault, estop, ready
    made.wait_state('holding')  # latched, depth 1: seen before the goals make it running
    made.stream([0.1] * 8, 0.3)
    made.wait_state('running')
    made.bus.set_hardware_error(2, 'overload')
    made.wait_state('fault')
    assert made.call(Trigger, 'emergency_stop').success
    made.wait_state('estop')
    assert made.call(Trigger, 'reboot_faulted').success
    published = [m.data for m in made.bridge_state]
    assert set(published) >= {'holding', 'running', 'fault', 'estop'}
    assert set(published) <= set(documented_bridge_states()), published


def test_parameters_through_the_parameter_service(rig):
    made = rig()
    results = made.h.set_params('dynamixel_bridge', control_rate=25)  # an int for a float
    assert results[0].successful, results[0].reason
    results = made.h.set_params('dynamixel_bridge', port='/dev/other')
    assert not results[0].successful  # read-only hardware identity
    results = made.h.set_params('dynamixel_bridge', position_min=[20.0] * 8)  # above max
    assert not results[0].successful and 'position_min' in results[0].reason
    results = made.h.set_params('dynamixel_bridge', profile_velocity=2.0)
    assert results[0].successful
    made.h.spin_until(lambda: made.registers(ct.PROFILE_VELOCITY) == [
        ct.rad_s_to_velocity_raw(2.0)] * 8, 5, 'the new profile on the servos')


def test_control_thread_priority_is_applied_live_and_said_in_the_diagnostics(rig):
    # ros2 param set /dynamixel_bridge control_thread_priority 30, then 0, then out of range
    made = rig(torque_policy='on_start')
    made.wait_state('holding')

    def control_thread():
        tid = made.node.control_loop.thread.native_id
        return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority

    def diagnosed(text):
        made.h.spin_until(lambda: made.diagnostic('bus')[1]['control_thread_scheduling']
                          == text, 10, f'control_thread_scheduling {text!r}')
        return made.diagnostic('bus')[0].level[0]  # DiagnosticStatus.level is a byte

    assert control_thread()[0] == os.SCHED_OTHER
    assert diagnosed('SCHED_OTHER') == bl.OK
    granted = fifo_granted(30)
    results = made.h.set_params('dynamixel_bridge', control_thread_priority=30)
    assert results[0].successful, results[0].reason
    if granted:
        assert diagnosed('SCHED_FIFO 30') == bl.OK
        assert control_thread() == (os.SCHED_FIFO, 30)
    else:  # this machine refuses it: the bus WARNs and says why, the cycle runs on
        made.h.spin_until(lambda: made.diagnostic('bus')[0].level[0] == bl.WARN, 10, 'WARN')
        status = made.diagnostic('bus')[0]
        assert 'SCHED_FIFO 30 refused' in status.message and control_thread()[0] == \
            os.SCHED_OTHER
    results = made.h.set_params('dynamixel_bridge', control_thread_priority=0)
    assert results[0].successful, results[0].reason
    assert diagnosed('SCHED_OTHER') == bl.OK and control_thread()[0] == os.SCHED_OTHER
    results = made.h.set_params('dynamixel_bridge', control_thread_priority=100)
    assert not results[0].successful
    reason = results[0].reason  # rclpy's own range check, from the descriptor
    assert 'control_thread_priority' in reason and 'Max: 99' in reason and '100' in reason
    cycles = made.node.stats.cycles
    made.h.spin_for(0.3)
    assert made.node.stats.cycles > cycles  # the cycle ran on through all of it


# -- exit paths --------------------------------------------------------------------------------


def bridge_args(bus, tmp_path):
    write_calibration(str(tmp_path / 'cal.yaml'), bus, bus.ids)
    return ['--ros-args', '-p', f'port:={bus.device_path}', '-p', 'torque_policy:=on_start',
            '-p', f'calibration_file:={tmp_path / "cal.yaml"}', '-p', 'control_rate:=50.0',
            '-p', 'packet_timeout_margin:=0.05', '-p', 'bus_watchdog:=0.0']


def test_torque_off_after_ctrl_c(tmp_path):
    with VirtualBus(IDS) as bus:
        process = subprocess.Popen(
            [sys.executable, '-m', 'periwave_ros.dynamixel_bridge'] + bridge_args(bus, tmp_path),
            env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        output = interrupt_when(
            process, lambda: all(bus.axis(i).register(ct.TORQUE_ENABLE) for i in IDS), 30,
            'torque on in the bridge process')
        assert process.returncode == 0, output
        assert [bus.axis(i).register(ct.TORQUE_ENABLE) for i in IDS] == [0] * 8, output
        assert 'torque off on every servo' in output


def test_autostart_false_waits_unconfigured_with_the_port_free(tmp_path):
    with VirtualBus(IDS) as bus:
        process = subprocess.Popen(
            [sys.executable, '-m', 'periwave_ros.dynamixel_bridge']
            + bridge_args(bus, tmp_path) + ['-p', 'autostart:=false'],
            env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            time.sleep(3.0)  # a bridge that started would have turned torque on by now
            assert process.poll() is None, process.communicate()[0]
            with DxlBus(bus.device_path, 1_000_000):  # nobody holds the port
                pass
            assert [bus.axis(i).register(ct.TORQUE_ENABLE) for i in IDS] == [0] * 8
            process.send_signal(signal.SIGINT)
            output, _ = process.communicate(timeout=20)
        finally:
            if process.poll() is None:
                process.kill()
        assert process.returncode == 0, output
        assert 'autostart false: unconfigured' in output


def test_startup_refusal_exits_with_status_2(tmp_path):
    with VirtualBus(range(1, 8)) as bus:  # motor8 is missing
        result = subprocess.run(
            [sys.executable, '-m', 'periwave_ros.dynamixel_bridge'] + bridge_args(bus, tmp_path),
            env=subprocess_env(), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert 'no answer from motor8 (ID 8)' in result.stderr


def test_torque_off_after_an_exception(tmp_path, monkeypatch):
    with VirtualBus(IDS) as bus:
        original = DynamixelSystem.cycle

        def failing_cycle(system, early):
            original(system, early)
            if all(bus.axis(i).register(ct.TORQUE_ENABLE) for i in IDS):
                raise RuntimeError('a bug in a callback')

        monkeypatch.setattr(DynamixelSystem, 'cycle', failing_cycle)
        with pytest.raises(RuntimeError, match='a bug in a callback'):
            dynamixel_bridge.main(bridge_args(bus, tmp_path))
        assert not rclpy.ok()
        assert [bus.axis(i).register(ct.TORQUE_ENABLE) for i in IDS] == [0] * 8
