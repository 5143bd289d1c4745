"""
The twin's model: generated MJCF, cords against core.cables, pull-only cords, terrains.

Pure tests (MuJoCo, no rclpy).
"""

import math
import os

import mujoco
import numpy as np
from periwave_ros.core.cables import cord_lengths, JointGeometry
from periwave_ros.core.twin.model import build_mjcf, mean_neighbour_difference, ModelError
from periwave_ros.core.twin.model import RobotParams, rugose_heights, TerrainParams
from periwave_ros.core.twin.sim import TwinSim
import pytest

ROBOT = RobotParams()
#: the rigid, symmetric leg of the twin before issue 23 (its README table)
LEGACY = {'leg_model': 'rigid', 'leg_upper_rake_deg': 0.0, 'leg_lower_rake_deg': 0.0,
          'leg_lower_tilt_deg': 15.0, 'solver_cone': 'pyramidal', 'solver_impratio': 1.0,
          'solver_noslip_iterations': 0, 'contact_timeconst': 0.02}
RIGID = RobotParams(**LEGACY)
GEOMETRIC = JointGeometry(cord_model='geometric')
PAPER = JointGeometry()


def test_paper_dimensions():
    assert ROBOT.num_joints == 4
    assert ROBOT.body_length(0.015) == pytest.approx(0.75, abs=1e-12)
    model = mujoco.MjModel.from_xml_string(build_mjcf(RIGID, TerrainParams()))
    assert (model.nbody, model.ntendon, model.nu) == (6, 8, 8)
    case = model.geom('module3_case')
    assert case.size[0] == pytest.approx(0.0325) and 2 * case.size[1] == pytest.approx(0.0875)
    # a hinge and a slide per joint, in that order, plus the free joint of the head
    hinge, slide = mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE
    types = [int(t) for t in model.jnt_type]
    assert types == [mujoco.mjtJoint.mjJNT_FREE] + [hinge, slide] * 4
    # the one-way legs add a body, a hinge and a hold actuator per leg (the cords stay 0..7)
    model = mujoco.MjModel.from_xml_string(build_mjcf(ROBOT, TerrainParams()))
    assert (model.nbody, model.ntendon, model.nu) == (16, 8, 18)
    types = [int(t) for t in model.jnt_type]
    per_joint = [hinge, slide, hinge, hinge]  # pitch, length, then the next module's legs
    assert types == [mujoco.mjtJoint.mjJNT_FREE, hinge, hinge] + per_joint * 4
    assert [model.actuator(i).name for i in range(8)] == [
        f'joint{j}_{side}' for j in range(1, 5) for side in ('upper', 'lower')]


def test_every_parameter_says_where_it_comes_from():
    for name, _, _, source in ROBOT.describe():
        assert source.split(':')[0].split(' (')[0] in (
            'paper', 'paper Eq. 3', 'e-Manual', 'assumed', 'derived'), name


@pytest.mark.parametrize('robot', [ROBOT, RIGID], ids=['one_way', 'rigid'])
def test_lower_leg_segment_is_tilted_15_deg_from_the_upper(robot):
    root, knee, tip = robot.leg_points(1.0)
    upper, lower = knee - root, tip - knee
    angle = math.degrees(math.acos(upper @ lower / np.linalg.norm(upper) / np.linalg.norm(lower)))
    assert angle == pytest.approx(15.0, abs=1e-9)


def test_the_legs_rake_backward_and_the_rigid_leg_does_not():
    root, knee, tip = ROBOT.leg_points(1.0)
    # toward the tail (-x): 30 deg the upper segment, 30 + 15 deg the lower one
    assert (knee - root)[0] == pytest.approx(-ROBOT.leg_upper_length * math.sin(math.radians(30)))
    assert (tip - knee)[0] == pytest.approx(-ROBOT.leg_lower_length * math.sin(math.radians(45)))
    root, knee, tip = RIGID.leg_points(-1.0)
    assert root[0] == knee[0] == tip[0] and tip[1] < knee[1] < root[1]  # outward only


def _drag_a_leg(robot, force_x, steps=1500):
    """Hold module 1 still (weightless), pull its left tip along x; return the fold [rad]."""
    sim = TwinSim(robot, TerrainParams())
    model, data = sim.model, sim.data
    model.opt.gravity[:] = 0.0
    sim.reset(0.015, drop=0.2)  # in the air: only the force acts on the leg
    head = np.array(data.qpos[0:7])
    body, tip = model.body('module1_left_leg').id, model.geom('module1_left_tip').id
    for _ in range(steps):
        data.qpos[0:7], data.qvel[0:6] = head, 0.0
        data.qfrc_applied[:] = 0.0
        mujoco.mj_applyFT(model, data, np.array([force_x, 0.0, 0.0]), np.zeros(3),
                          np.array(data.geom_xpos[tip]), body, data.qfrc_applied)
        mujoco.mj_step(model, data)
    return float(sim.leg_folds()[0, 0])


def test_a_one_way_leg_yields_forward_at_its_preload_and_holds_backward():
    # forward drag: the ground pulls the tip backward (-x) as the body moves forward
    root, _, tip = ROBOT.leg_points(1.0)
    yield_force = ROBOT.leg_fold_preload / (root[2] - tip[2])  # moment arm: the tip's depth
    below, above = _drag_a_leg(ROBOT, -0.8 * yield_force), _drag_a_leg(ROBOT, -1.25 * yield_force)
    assert -0.01 < below <= 0.0   # below the preload the leg stays on its stop ...
    assert above > 0.05           # ... above it folds backward (0.07 rad: 0.1 at a fixed arm)
    # backward drag presses the leg on its stop: it holds, 5 times the yield force deflects it
    # by the stop's stiffness only, (preload + moment) / leg_hold_stiffness
    held = _drag_a_leg(ROBOT, 5.0 * yield_force)
    expected = -(ROBOT.leg_fold_preload + 5.0 * ROBOT.leg_fold_preload) / ROBOT.leg_hold_stiffness
    assert held == pytest.approx(expected, rel=0.1)
    assert abs(held) < 0.06


def test_rigid_legs_have_no_hinge_and_refuse_hinge_settings():
    assert TwinSim(RIGID, TerrainParams()).leg_folds().size == 0
    with pytest.raises(ModelError) as info:
        RobotParams(**dict(LEGACY, leg_fold_preload=0.08))
    assert 'leg_fold_preload = 0.08' in str(info.value) and 'rigid' in str(info.value)


@pytest.mark.parametrize('changes,name', [
    ({'module_mass': 0.0}, 'module_mass'), ({'geometry_l_c': 0.04}, 'geometry_l_c'),
    ({'timestep': 0.01}, 'timestep'), ({'slide_range': (0.0, 0.06)}, 'slide_range'),
    ({'slide_stiffness': -1.0}, 'slide_stiffness'),
    ({'leg_model': 'hairy'}, 'leg_model'), ({'leg_upper_rake_deg': 70.0}, 'leg_upper_rake_deg'),
    ({'leg_fold_stiffness': 0.0}, 'leg_fold_stiffness'),
    ({'leg_fold_preload': -0.01}, 'leg_fold_preload'),
    ({'solver_cone': 'round'}, 'solver_cone'), ({'solver_impratio': 0.5}, 'solver_impratio'),
    ({'solver_noslip_iterations': 2.5}, 'solver_noslip_iterations'),
    ({'contact_timeconst': 0.001}, 'contact_timeconst'),
])
def test_bad_robot_parameters_are_refused_by_name(changes, name):
    with pytest.raises(ModelError) as info:
        RobotParams(**changes)
    assert name in str(info.value)


def test_unknown_world_is_refused():
    with pytest.raises(ModelError) as info:
        TerrainParams(kind='sand')
    assert "'sand'" in str(info.value) and 'rugose' in str(info.value)


# static poses (pitch [deg], length [m]) for the four joints at once
POSES = [((0, 0, 0, 0), (0.015,) * 4), ((35, -35, 20, -10), (0.005, 0.025, 0.015, 0.03)),
         ((80, -80, 60, 5), (0.02, 0.035, 0.01, 0.0)), ((-45, 10, -60, 89), (0.03,) * 4)]


@pytest.mark.parametrize('pitch_deg,length', POSES)
def test_eq3_cross_check_mujoco_tendons_are_the_geometric_cords(pitch_deg, length):
    sim = TwinSim(ROBOT, TerrainParams())
    sim.reset(0.015)
    qpos = sim.data.qpos
    alpha = np.radians(pitch_deg)
    qpos[sim._pitch_adr] = alpha
    qpos[sim._length_adr] = length
    mujoco.mj_forward(sim.model, sim.data)
    upper, lower = cord_lengths(GEOMETRIC, alpha, np.array(length))
    measured = sim.tendon_lengths()
    # MuJoCo's straight tendon between the sites is the geometric Eq. 3 to rounding: 1e-12 m
    assert measured[0::2] == pytest.approx(upper, abs=1e-12)
    assert measured[1::2] == pytest.approx(lower, abs=1e-12)
    if any(pitch_deg) and any(x > 0 for x in length):
        # ... and not the printed Eq. 3, which is off by millimetres
        paper_upper, _ = cord_lengths(PAPER, alpha, np.array(length))
        assert np.max(np.abs(measured[0::2] - paper_upper)) > 1e-3


def test_held_pose_through_the_cords_reaches_the_geometric_pose():
    # the cords (not the joints) hold a pose: weightless, spools at the geometric cords
    sim = TwinSim(ROBOT, TerrainParams())
    sim.model.opt.gravity[:] = 0.0
    alpha, length = np.radians([30.0, -20.0, 10.0, -40.0]), np.array([0.01, 0.02, 0.015, 0.025])
    upper, lower = cord_lengths(GEOMETRIC, alpha, length)
    sim.reset(0.015)
    sim.set_spools(np.ravel(np.column_stack([upper, lower])))
    sim.step(3000)
    got_alpha, got_length = sim.joint_pose()
    # cord stretch under the leaf-spring preload: tension / cord_stiffness (< 0.6 mm here)
    stretch = sim.tensions().max() / ROBOT.cord_stiffness
    assert 0.0 < stretch < 6e-4
    assert np.degrees(got_alpha) == pytest.approx(np.degrees(alpha), abs=1.5)
    assert got_length == pytest.approx(length, abs=2 * stretch)


@pytest.mark.parametrize('robot', [ROBOT, RIGID], ids=['one_way', 'rigid'])
def test_a_slack_cord_pulls_nothing(robot):
    sim = TwinSim(robot, TerrainParams())
    sim.model.opt.gravity[:] = 0.0
    sim.reset(0.015)
    sim.step(500)
    assert np.all(sim.tensions() > 0.0)  # the leaf springs pull every cord taut
    spools = sim.tendon_lengths()
    spools[2] += 0.005                   # joint 2's upper cord: 5 mm more than it needs
    sim.set_spools(spools)
    sim.step(2)
    assert sim.tendon_lengths()[2] < spools[2]  # slack: shorter than its spool ...
    assert sim.tensions()[2] == 0.0             # ... and exactly no force
    assert sim.data.actuator_force[2] == 0.0


@pytest.mark.parametrize('slack', [0.002, 0.02])
def test_a_cord_never_pushes(slack):
    # spools paid out past the cords: the leaf springs extend the joints until the cords
    # catch again. At every step a cord shorter than its spool has exactly zero tension, and
    # no cord ever has a negative one.
    sim = TwinSim(ROBOT, TerrainParams())
    sim.reset(0.015)
    sim.set_spools(sim.tendon_lengths() + slack)
    slack_seen = 0
    for _ in range(300):
        sim.step(2)
        tension = sim.tensions()
        slack_cords = sim.tendon_lengths() < sim.data.ctrl[sim._actuator_ids]
        assert np.all(tension >= 0.0)
        assert np.all(tension[slack_cords] == 0.0)
        slack_seen += int(slack_cords.sum())
    assert slack_seen > 0


def test_flat_step_and_rugose_worlds_build():
    for kind in ('flat', 'step', 'rugose'):
        model = mujoco.MjModel.from_xml_string(build_mjcf(ROBOT, TerrainParams(kind=kind)))
        names = {model.geom(i).name for i in range(model.ngeom)}
        assert ('step' in names) == (kind != 'flat')
        assert any(n.startswith('block_') for n in names) == (kind == 'rugose')


def test_step_height_is_configurable():
    model = mujoco.MjModel.from_xml_string(
        build_mjcf(ROBOT, TerrainParams(kind='step', step_height=0.15)))
    step = model.geom('step')
    assert step.pos[2] + step.size[2] == pytest.approx(0.15)


@pytest.mark.parametrize('fraction', [0.6, 0.3])
def test_rugose_mean_height_difference_is_the_fraction_of_robot_height(fraction):
    terrain = TerrainParams(kind='rugose', rugose_height_fraction=fraction, seed=3)
    heights = rugose_heights(terrain, ROBOT.robot_height)
    assert mean_neighbour_difference(heights) == pytest.approx(fraction * ROBOT.robot_height,
                                                               rel=1e-12)
    assert heights.min() >= 0.0


def test_rugose_terrain_is_seeded():
    one = build_mjcf(ROBOT, TerrainParams(kind='rugose', seed=7))
    assert one == build_mjcf(ROBOT, TerrainParams(kind='rugose', seed=7))
    assert one != build_mjcf(ROBOT, TerrainParams(kind='rugose', seed=8))


def test_rugose_field_lies_on_the_step():
    terrain = TerrainParams(kind='rugose', step_height=0.12)
    model = mujoco.MjModel.from_xml_string(build_mjcf(ROBOT, terrain))
    blocks = [model.geom(i) for i in range(model.ngeom) if model.geom(i).name.startswith('block')]
    step = model.geom('step')
    face = step.pos[0] - step.size[0]
    assert face == pytest.approx(terrain.step_distance)
    assert min(b.pos[0] - b.size[0] for b in blocks) == pytest.approx(face, abs=1e-9)
    assert all(b.pos[2] - b.size[2] == pytest.approx(0.12) for b in blocks)


def test_terrain_can_face_the_tail():
    head = mujoco.MjModel.from_xml_string(build_mjcf(ROBOT, TerrainParams(kind='step')))
    tail = mujoco.MjModel.from_xml_string(build_mjcf(ROBOT, TerrainParams(kind='step',
                                                                          side='tail')))
    face_head = head.geom('step').pos[0] - head.geom('step').size[0]
    face_tail = tail.geom('step').pos[0] + tail.geom('step').size[0]
    assert face_head == pytest.approx(0.10)
    assert face_tail == pytest.approx(-ROBOT.body_length(0.015) - 0.10)


@pytest.mark.parametrize('side', ['head', 'tail'])
def test_a_pair_of_legs_on_top_of_the_step_is_a_climb(side):
    terrain = TerrainParams(kind='step', side=side, step_height=0.1)
    sim = TwinSim(ROBOT, terrain)
    sim.reset(0.015)
    assert not sim.pair_on_step()
    # put the robot on top of the step, beyond its face
    shift = 0.85 if side == 'head' else -0.15
    sim.data.qpos[0] += shift
    sim.data.qpos[2] += 0.1
    mujoco.mj_forward(sim.model, sim.data)
    assert sim.pair_on_step()


def test_the_docs_list_every_twin_parameter_with_its_source():
    from periwave_ros.core.twin.node_config import TWIN_TABLE
    with open(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                           'docs', 'twin_model.md'), encoding='utf-8') as handle:
        readme = handle.read()
    assert TWIN_TABLE.markdown_rows() in readme
    for name, _, _, source in ROBOT.describe():
        assert f'| `{name}` |' in readme and source in readme, name
