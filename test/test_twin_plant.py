"""
The twin behind the virtual bus: pulleys drive cords, tensions come back as load; the node.

The plant tests talk to the bus through the unmodified SDK, as the bridge does.
"""

import os
import select
import signal
import subprocess
import sys
import time

from dynamixel_sdk import PacketHandler
from geometry_msgs.msg import PoseArray, PoseStamped
from harness import Harness, wait_for
import numpy as np
from periwave_ros.core import control_table as ct
from periwave_ros.core.twin.model import RobotParams, TerrainParams
from periwave_ros.core.twin.plant import default_axes, TwinPlant
from periwave_ros.core.virtual_bus import VirtualBus
from periwave_ros.qos import LATCHED
import pytest
from std_msgs.msg import Bool
from test_virtual_bus import PatientPort

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IDS = tuple(range(1, 9))
TICKS_PER_RAD = 1.0 / ct.RAD_PER_TICK


@pytest.fixture
def plant():
    with VirtualBus(IDS) as bus:
        twin = TwinPlant(bus, RobotParams(), TerrainParams(), default_axes()).start()
        port = PatientPort(bus.device_path)
        assert port.openPort()
        try:
            yield bus, twin, port, PacketHandler(2.0)
        finally:
            port.closePort()
            twin.close()


def _write(port, packet, dxl_id, item, value):
    result, error = {1: packet.write1ByteTxRx, 4: packet.write4ByteTxRx}[item.size](
        port, dxl_id, item.address, value)
    assert (result, error) == (0, 0), (dxl_id, item.name, result, error)


def _read(port, packet, dxl_id, item):
    value, result, error = {2: packet.read2ByteTxRx, 4: packet.read4ByteTxRx}[item.size](
        port, dxl_id, item.address)
    assert (result, error) == (0, 0)
    return ct.to_signed(value, item.size)


def test_cord_tension_is_the_axis_load_and_pulleys_move_the_joint(plant):
    bus, twin, port, packet = plant
    for dxl_id in IDS:  # multi-turn, as the bridge runs the pulleys (EEPROM: torque off)
        _write(port, packet, dxl_id, ct.OPERATING_MODE, int(ct.OperatingMode.EXTENDED_POSITION))
    for dxl_id in IDS:
        _write(port, packet, dxl_id, ct.TORQUE_ENABLE, 1)
    # the leaf springs hold every cord taut: every axis carries a load
    wait_for(lambda: all(_read(port, packet, i, ct.PRESENT_LOAD) > 0 for i in IDS),
             what='a load on every axis')
    start = _read(port, packet, 1, ct.PRESENT_POSITION)
    # axis 1 winds joint 1's upper cord in by 0.5 rad (2.5 mm): joint 1 pitches up
    _write(port, packet, 1, ct.GOAL_POSITION, start - int(0.5 * TICKS_PER_RAD))
    wait_for(lambda: twin.snapshot().joint_pitch[0] > 0.04, what='joint 1 to pitch')
    assert abs(twin.snapshot().joint_pitch[1]) < 0.03  # joint 2 is not driven
    # paying both cords of joint 1 out by 6 rad (30 mm): the leaf springs extend the joint to
    # their free length (20 mm more) and the cords go slack: zero tension, zero load
    lower = _read(port, packet, 2, ct.PRESENT_POSITION)
    _write(port, packet, 1, ct.GOAL_POSITION, start + int(6.0 * TICKS_PER_RAD))
    _write(port, packet, 2, ct.GOAL_POSITION, lower + int(6.0 * TICKS_PER_RAD))
    relaxed = RobotParams().slide_free_length
    wait_for(lambda: twin.snapshot().joint_length[0] > relaxed - 1e-3, 10.0,
             'joint 1 to relax')
    wait_for(lambda: twin.snapshot().tensions[:2].max() == 0.0, 10.0, 'the cords to go slack')
    wait_for(lambda: _read(port, packet, 1, ct.PRESENT_LOAD) == 0
             and _read(port, packet, 2, ct.PRESENT_LOAD) == 0, what='zero load')
    assert all(_read(port, packet, i, ct.PRESENT_LOAD) > 0 for i in IDS[2:])


def test_torque_off_axes_read_no_load(plant):
    bus, twin, port, packet = plant
    time.sleep(0.2)
    assert twin.snapshot().tensions.min() > 0.0  # the cords do pull ...
    assert all(_read(port, packet, i, ct.PRESENT_LOAD) == 0 for i in IDS)  # ... torque off


def test_plant_keeps_the_wall_clock(plant):
    _, twin, _, _ = plant
    time.sleep(1.0)
    snap = twin.snapshot()
    # simulated time follows the wall clock (a bound on drift, not a timing measurement)
    assert abs(snap.sim_time - snap.wall_time) < 0.2


def test_a_physics_that_lags_plays_the_pulleys_as_they_turned_at_its_own_time():
    # the physics fell 1 s behind the bus (a loaded machine): catching up, it must pay out the
    # cord each pulley had paid out at the simulated instant, not the latest angle (which
    # compressed the servo motion into jerks the one-way legs rectified: the twin walked
    # 40x faster in the loop than offline, docs/twin.md)
    import multiprocessing
    from periwave_ros.core.twin.plant import PhysicsLoop, PlantLink
    robot = RobotParams()
    bus = VirtualBus(IDS)  # not served: the test makes the bus ticks itself
    try:
        link = PlantLink(multiprocessing.get_context('spawn'), robot, default_axes())
        link.attach(bus)
        loop = PhysicsLoop(link, TerrainParams(), niceness=0)
        reference = robot.geometry_d + 0.015
        spools = np.full(8, reference)
        loop._place(spools.copy())
        started = time.monotonic()
        rate = 1.0  # [rad/s] axis 1 (joint 1's upper cord) turns for a second
        for tick in range(1, 201):
            bus.move_shaft(1, rate * 0.005 * TICKS_PER_RAD)
            link.couple(started + 0.005 * tick)
        paid_out = {}
        while loop.sim.time < 1.0 - 1e-9:
            loop.advance(started, 1.0, spools, max_chunks=1)
            paid_out[round(loop.sim.time, 3)] = spools[0] - reference
        for at in (0.25, 0.5, 0.75, 1.0):  # [m] the pulley's angle then times its radius
            assert paid_out[at] == pytest.approx(robot.pulley_radius * rate * at, abs=2e-5), at
    finally:
        bus.close()


def _start_twin(*ros_params):
    command = [sys.executable, '-m', 'periwave_ros.twin']
    if ros_params:
        command += ['--ros-args'] + [x for p in ros_params for x in ('-p', p)]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    ready, _, _ = select.select([process.stdout], [], [], 30.0)
    line = process.stdout.readline().strip() if ready else ''
    return process, line


def test_twin_node_serves_a_bus_and_publishes_the_pose(rclpy_context):
    process, line = _start_twin('world:=step', 'pose_rate:=50.0')
    harness = Harness(rclpy_context)
    try:
        assert line.startswith('/dev/'), (line, process.stderr.read() if process.poll()
                                          is not None else '')
        port = PatientPort(line)
        assert port.openPort()
        value, result, error = PacketHandler(2.0).read2ByteTxRx(port, 1,
                                                                ct.MODEL_NUMBER.address)
        port.closePort()
        assert (result, error, value) == (0, 0, ct.MODEL_2XL430_W250)
        poses = harness.collect(PoseStamped, '/mocap/pose')
        modules = harness.collect(PoseArray, 'twin/module_poses')
        climbed = harness.collect(Bool, 'twin/climbed', qos=LATCHED)
        harness.spin_until(lambda: len(poses) >= 25 and modules and climbed, 20.0,
                           'poses from the twin')
        pose = poses[-1]
        assert pose.header.frame_id == 'world'
        height = RobotParams().axis_height
        assert pose.pose.position.z == pytest.approx(height, abs=0.01)  # standing
        assert len(modules[-1].poses) == 5
        assert climbed[-1].data is False
    finally:
        harness.close()
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=15) == 0


def test_twin_refuses_a_bad_world_with_one_line():
    process, line = _start_twin('world:=sand')
    status = process.wait(timeout=30)
    err = process.stderr.read()
    assert status == 2 and 'sand' in err and 'Traceback' not in err


def _coupled(servos, goals, per_goal, dt, tension):
    out = []
    for goal in goals:
        for _ in range(per_goal):
            servos.step(goal, tension, dt)
            out.append(servos.angle.copy())
    return np.array(out)


@pytest.mark.parametrize('jump', [0.0, 0.0296, 0.2], ids=['slow', 'short ticks', 'fast'])
def test_servo_plan_is_the_step_law_bit_for_bit(jump):
    # goals [rad] a 10 ms tick apart that the axes reach within the tick; at tick 100 a jump
    # they miss for a few ticks (just inside the no-load speed: the plan runs tick by tick,
    # then vectorised again), or one that needs more than the no-load speed (refused: the
    # load decides)
    from periwave_ros.core.twin.servo import plan_unloaded, PulleyServos
    robot = RobotParams()
    rng = np.random.default_rng(1)
    steps = rng.uniform(-0.004, 0.004, size=(300, 8))
    steps[100] = jump
    goals = np.cumsum(steps, axis=0)

    def servos():
        return PulleyServos(8, no_load_speed=robot.no_load_speed,
                            stall_torque=robot.stall_torque, pulley_radius=robot.pulley_radius)

    planned = plan_unloaded(servos(), goals, 5, 0.002)
    if jump == 0.2:
        assert planned is None
        return
    # at no load the coupled law is the plan exactly (under any load too, where the braking
    # speed stays below the fully derated limit: test_servo_plan_is_checked_...)
    assert np.array_equal(planned[0], _coupled(servos(), goals, 5, 0.002, np.zeros(8)))


def test_servo_plan_is_checked_against_the_tensions_it_met():
    from periwave_ros.core.twin.servo import LOAD_DERATING, PulleyServos, unloaded_plan_holds
    robot = RobotParams()
    servos = PulleyServos(8, no_load_speed=robot.no_load_speed, stall_torque=robot.stall_torque,
                          pulley_radius=robot.pulley_radius)
    # a braking speed above the fully derated limit holds at a light load, not at a heavy one
    braking = np.full((1, 8), robot.no_load_speed * (1.0 - 0.5 * LOAD_DERATING))
    light, heavy = np.full((1, 8), 10.0), np.full((1, 8), 200.0)
    assert unloaded_plan_holds(servos, braking, light)
    assert not unloaded_plan_holds(servos, braking, heavy)
