"""
The gait on the twin, offline (no ROS): conventions, direction of travel, the fast path.

Also pitch-only and reproducibility.

These run the package's own gait, kinematics and servo model against MuJoCo; each run is a
full cycle of the paper's 39.5 s wave (a few seconds of wall time).
"""

import math

import mujoco
import numpy as np
from periwave_ros.core import config, gait
from periwave_ros.core.twin.model import RobotParams, TerrainParams
from periwave_ros.core.twin.offline import run_setting, SettingError
from periwave_ros.core.twin.sim import TwinSim
import pytest

TIMING = ('wall_time_s', 'real_time_factor')


#: the rigid, symmetric leg of the twin before issue 23
LEGACY = {'leg_model': 'rigid', 'leg_upper_rake_deg': 0.0, 'leg_lower_rake_deg': 0.0,
          'leg_lower_tilt_deg': 15.0, 'solver_cone': 'pyramidal', 'solver_impratio': 1.0,
          'solver_noslip_iterations': 0, 'contact_timeconst': 0.02}


class JointWatch:
    """Per gait tick: commanded pitch and length, and each joint's hinge height [m]."""

    def __init__(self):
        self.alpha, self.length, self.height = [], [], []

    def __call__(self, sim, alpha, length):
        if not hasattr(self, 'ids'):
            self.ids = [sim.model.joint(f'joint{j}_pitch').id
                        for j in range(1, sim.robot.num_joints + 1)]
        self.alpha.append(np.array(alpha))
        self.length.append(np.array(length))
        self.height.append(np.array([sim.data.xanchor[j][2] for j in self.ids]))

    def extending_while_lifted_and_straight(self, a_vert: float) -> float:
        """Share of (tick, joint) samples, straight and lifted, whose joint lengthens."""
        alpha, length = np.array(self.alpha), np.array(self.length)
        height = np.array(self.height)
        lengthening = np.gradient(length, axis=0) > 0.0
        straight = np.abs(alpha) < 0.3 * a_vert               # within 30 % of the amplitude
        lifted = height - np.median(height, axis=1, keepdims=True) > 0.005  # 5 mm above
        chosen = straight & lifted
        assert chosen.sum() > 300
        return float(np.mean(lengthening[chosen]))


@pytest.fixture(scope='module')
def default_watch():
    watch = JointWatch()
    return run_setting({}, observe=watch), watch


@pytest.fixture(scope='module')
def default_run(default_watch):
    return default_watch[0]


@pytest.fixture(scope='module')
def reverse_run():
    return run_setting({'k': -1.0})


def test_default_gait_walks_and_reports_its_models(default_run):
    assert default_run['cord_model'] == 'paper'
    assert default_run['twin_cords'].startswith('geometric')
    assert default_run['cycles_played'] == pytest.approx(1.0, abs=0.1)
    assert abs(default_run['bl_per_cycle']) > 0.02
    assert abs(default_run['lateral_m']) < 0.01  # a symmetric robot walks straight


def test_joint_1_is_the_head_and_k_plus_1_runs_the_wave_head_to_tail():
    # Conventions (README "Digital twin", Conventions): joint i + 1 counted from the head,
    # Eq. 1 alpha = A sin(2 pi k i / N - theta). With k = +1 the crest (alpha = +A) moves to
    # higher joint numbers as the phase grows: toward the tail.
    params = config.wave_params(config.GAIT_TABLE.defaults())
    assert params.k == 1.0
    crests = [int(np.argmax(gait.evaluate(params, theta).alpha))
              for theta in np.linspace(0.0, 2 * math.pi, 4, endpoint=False)]
    assert crests == [1, 2, 3, 0]


def test_positive_pitch_shortens_the_upper_cord_and_turns_the_tail_side_up():
    # Eq. 3: -2 (D - l) L_c sin(alpha) in the upper cord. On the twin, whose cords are the
    # straight ones, the upper cord is the shorter one, and the modules behind joint 2 turn
    # up (the body is concave up there: with both ends on the ground, joint 2 is a trough)
    sim = TwinSim(RobotParams(), TerrainParams())
    sim.reset(0.015)
    sim.data.qpos[sim._pitch_adr[1]] = math.radians(30.0)
    mujoco.mj_forward(sim.model, sim.data)
    upper, lower = sim.tendon_lengths()[2:4]
    assert upper < lower
    hinge = [sim.data.xanchor[sim.model.joint(f'joint{j}_pitch').id][2] for j in (1, 2, 3)]
    assert hinge[0] == pytest.approx(hinge[1], abs=1e-12) and hinge[2] > hinge[1] + 0.005


def test_fig4_the_best_phase_extends_a_lifted_straight_joint_the_worst_contracts_it(
        default_watch):
    # Paper, Fig. 4: "Beneficial synchronization happens when joint extends while being
    # lifted and straight" (phi = 3 pi / 2), "detrimental ... contracts while being lifted
    # and straight" (phi = pi). On the twin (one-way legs, k = +1): a joint within 30 % of
    # A_vert of straight and 5 mm above the median joint lengthens in 83 % of those samples
    # at 3 pi / 2 and in 47 % at pi (the lowered straight ones do the opposite: 15 % / 54 %).
    best = default_watch[1].extending_while_lifted_and_straight(math.radians(35.0))
    watch = JointWatch()
    run_setting({'phi': math.pi}, observe=watch)
    worst = watch.extending_while_lifted_and_straight(math.radians(35.0))
    assert best > 0.6 and worst < 0.5 and best - worst > 0.2


def test_k_plus_1_walks_head_first_on_one_way_legs_and_tailward_on_rigid_ones(
        default_run, reverse_run):
    # The one-way legs grip against backward drag: the body travels toward the head (+x,
    # positive BL/cyc) with k = +1, against the wave (a retrograde wave), and does not go
    # back with the reverse wave. On the rigid, symmetric legs the troughs stick to the
    # ground and the body travels with the wave: toward its tail, and headward with k = -1.
    assert default_run['bl_per_cycle'] > 0.02
    assert reverse_run['bl_per_cycle'] > -0.01
    rigid, rigid_reverse = run_setting(LEGACY), run_setting(dict(LEGACY, k=-1.0))
    assert rigid['bl_per_cycle'] < -0.02 and rigid_reverse['bl_per_cycle'] > 0.02
    assert abs(rigid['bl_per_cycle'] + rigid_reverse['bl_per_cycle']) < 0.5 * abs(
        rigid['bl_per_cycle'])


def test_paper_cord_model_reaches_about_half_the_commanded_pitch(default_run):
    # the printed Eq. 3 pays in (D - l) L_c / (D + l) of cord per radian where the straight
    # cord needs L_c: the twin's joints bend about half as far as commanded
    assert default_run['pitch_amplitude_cmd_deg'] == pytest.approx(35.0, abs=0.1)
    assert 0.35 < default_run['pitch_amplitude_got_deg'] / 35.0 < 0.7


def test_geometric_cord_model_reaches_the_commanded_pitch():
    run = run_setting({'cord_model': 'geometric', 'frequency': 0.1})
    assert run['pitch_amplitude_got_deg'] == pytest.approx(35.0, rel=0.1)


def test_delta_l_zero_is_the_pitch_only_robot():
    run = run_setting({'delta_l': 0.0})
    assert run['length_amplitude_cmd_m'] == 0.0
    assert run['length_amplitude_got_m'] < 5e-4  # the joints keep their length ...
    assert abs(run['bl_per_cycle']) > 0.02       # ... and the vertical wave alone moves it


def test_same_seed_same_result_on_rugose_ground():
    # the reverse wave walks the head into a field (here without its step) right ahead of it
    setting = {'world': 'rugose', 'seed': 4, 'frequency': 0.1, 'k': -1.0, 'cycles': 2,
               'terrain_step_distance': 0.0, 'terrain_step_height': 0.0}
    first, second = run_setting(setting), run_setting(setting)
    other = run_setting(dict(setting, seed=5))
    for key in first:
        if key not in TIMING:
            same = first[key] == second[key]
            both_nan = first[key] != first[key] and second[key] != second[key]
            assert same or both_nan, key
    assert other['displacement_m'] != first['displacement_m']


@pytest.mark.parametrize('setting,word', [
    ({'a_vert_deg': 120.0}, 'a_vert_deg'),
    ({'wobble': 1.0}, 'wobble'),
    ({'world': 'ice'}, 'ice'),
    ({'module_mass': -1.0}, 'module_mass'),
])
def test_bad_settings_are_refused_by_name(setting, word):
    with pytest.raises(ValueError) as info:
        run_setting(setting)
    assert word in str(info.value)
    assert isinstance(info.value, (SettingError, ValueError))


def _same_rows(first, second):
    for key in first:
        if key not in TIMING + ('servo_path',):
            same = first[key] == second[key]
            both_nan = first[key] != first[key] and second[key] != second[key]
            assert same or both_nan, key


@pytest.mark.parametrize('setting', [
    {'frequency': 0.05},
    {'frequency': 0.05, 'world': 'step'},
], ids=['flat', 'step'])
def test_the_precomputed_gait_gives_the_step_by_step_trajectory(setting):
    # the open-loop gait, cords and servo angles computed before the run, MuJoCo stepped
    # through them: bit for bit the loop that couples servos and physics every 2 ms
    fast = run_setting(dict(setting))
    again = run_setting(dict(setting))  # the plan kept from the first run
    slow = run_setting(dict(setting), fast=False)
    assert (fast['servo_path'], again['servo_path'], slow['servo_path']) == (
        'precomputed', 'precomputed', 'coupled')
    _same_rows(slow, fast)
    _same_rows(slow, again)
    assert fast['cycle_boundaries'] == slow['cycle_boundaries']


def test_a_gait_the_speed_limit_shapes_runs_coupled():
    # at 0.15 Hz the pulleys would need more than the no-load speed: the load decides
    run = run_setting({'frequency': 0.15})
    assert run['servo_path'] == 'coupled'


def test_the_converged_solver_defaults_hold_at_a_finer_setting(default_run):
    # benchmarks/bench_twin_convergence.py (docs/twin.md): at the defaults, 30 noslip
    # iterations instead of 10 moved BL/cyc by 1.2 % (0 iterations changed the sign at phi = pi)
    finer = run_setting({'solver_noslip_iterations': 30})
    assert default_run['servo_path'] == finer['servo_path'] == 'precomputed'
    assert abs(finer['bl_per_cycle'] - default_run['bl_per_cycle']) < 0.03 * abs(
        default_run['bl_per_cycle'])


@pytest.mark.parametrize('changes', [
    {'a_vert_deg': 40.0, 'phi': math.pi, 'frequency': 0.15},  # needs 2.17 s > ramp_time 2 s
    {'a_vert_deg': 35.0, 'phi': 3 * math.pi / 2, 'frequency': 0.15},  # 2 s is enough
])
def test_an_offline_run_ramps_as_the_gait_node_does(changes):
    # the node stretches a start ramp the wave needs longer than ramp_time (issue 21.3); an
    # offline run that played the bare ramp_time drove the pulleys past max_pulley_speed
    from periwave_ros.core.twin import offline
    values = config.GAIT_TABLE.defaults().replace(**changes)
    node = gait.GaitGenerator(target=config.wave_params(values),
                              limits=config.slew_limits(values), ramp_time=values.ramp_time,
                              cycles=1, adapt=config.adapter(values))
    node.start()
    run = offline._generator(config.wave_params(values),
                             {'ramp_time': values.ramp_time, 'cycles': 1})
    assert run.state.ramp_duration == pytest.approx(node.state.ramp_duration)
    assert run.state.ramp_duration >= values.ramp_time
