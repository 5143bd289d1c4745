"""
One gait trial on the twin without ROS: the core gait, the core kinematics, the servo model.

The loop is the stack's, in one process: :class:`GaitGenerator` at ``gait_rate`` gives joint
targets, :func:`cord_lengths` (the controller's cord model) and
:meth:`MotorMapping.cord_to_angle` turn them into pulley goals as ``cable_kinematics`` does
(without its message plumbing: the wave was checked against every bound up front),
:class:`PulleyServos` turn the pulleys at ``servo_rate``, each spool pays out
``reference + radius x angle`` of cord, and MuJoCo moves the body. The result
is a flat dict of plain numbers (one row of trials.csv), so it pickles to any worker.

BL/cyc is the body centre's displacement along +x (the head's heading at the start) from the
start of the gait to its end (after the ramp-out), over the body length at ``l_ext`` and the
number of cycles the generator played (its integrated phase / 2 pi).
"""

from collections import OrderedDict
from dataclasses import dataclass, fields
import math
import time
from typing import Any, Dict, List, Mapping, Optional

import mujoco
from mujoco import rollout
import numpy as np

from periwave_ros.core import config
from periwave_ros.core.cables import cord_lengths, JointGeometry, MotorMapping
from periwave_ros.core.gait import GaitGenerator
from periwave_ros.core.twin.model import RobotParams, TerrainParams
from periwave_ros.core.twin.servo import plan_unloaded, PulleyServos, risky_steps
from periwave_ros.core.twin.servo import unloaded_plan_holds
from periwave_ros.core.twin.sim import TwinSim

GAIT_KEYS = ('phi', 'a_vert_deg', 'delta_l', 'l_ext', 'k', 'frequency')
RUN_DEFAULTS: Dict[str, Any] = {
    'cycles': 1, 'cord_model': 'paper', 'world': 'flat', 'seed': 0, 'ramp_time': 2.0,
    'settle_time': 0.5, 'gait_rate': 100.0, 'servo_rate': 500.0, 'record_rate': 20.0,
}


MEASURED_KEYS = (
    'pitch_amplitude_cmd_deg', 'pitch_amplitude_got_deg', 'pitch_rms_error_deg',
    'length_amplitude_cmd_m', 'length_amplitude_got_m', 'length_mean_got_m',
    'length_rms_error_m', 'bl_per_cycle', 'displacement_m', 'lateral_m', 'cycles_played',
    'body_length_m', 'robot_height_m', 'twin_cords', 'climbed', 'climb_time_s',
    'slack_fraction', 'sim_time_s', 'wall_time_s', 'real_time_factor', 'cycle_boundaries',
    'start_heading', 'servo_path', 'physics_unstable')


class SettingError(ValueError):
    """A setting the twin cannot run; the message names the key and the value."""


def default_setting() -> Dict[str, Any]:
    """Return the default gait (the gait generator's defaults) and run options."""
    gait = config.GAIT_TABLE.defaults()
    setting = {key: gait[key] for key in GAIT_KEYS}
    setting.update(RUN_DEFAULTS)
    return setting


def _split(setting: Mapping[str, Any]):
    robot_names = {f.name for f in fields(RobotParams)}
    terrain_names = {f.name for f in fields(TerrainParams)} - {'kind', 'seed'}
    known = set(default_setting()) | robot_names | {f'terrain_{n}' for n in terrain_names}
    unknown = sorted(set(setting) - known)
    if unknown:
        raise SettingError(f'unknown setting {unknown[0]!r} (= {setting[unknown[0]]!r}); '
                           'known: gait ' + ', '.join(GAIT_KEYS) + ', run '
                           + ', '.join(RUN_DEFAULTS) + ', and RobotParams/terrain_* fields')
    values = default_setting()
    values.update(setting)
    robot = RobotParams(**{k: v for k, v in setting.items() if k in robot_names})
    terrain = TerrainParams(kind=values['world'], seed=int(values['seed']),
                            **{k[len('terrain_'):]: v for k, v in setting.items()
                               if k.startswith('terrain_')})
    changes = {key: float(values[key]) for key in GAIT_KEYS}
    changes['cord_model'] = values['cord_model']
    # k < 0 is the reverse wave (the gait node's k is >= 0). Its poses are those of |k| in the
    # opposite order, so the feasibility checks of |k| hold for it.
    checked = dict(changes, k=abs(changes['k']))
    try:
        config.GAIT_TABLE.candidate(config.GAIT_TABLE.defaults(), checked)
    except ValueError as error:
        raise SettingError(f'gait refused: {error}') from None
    gait_values = config.GAIT_TABLE.defaults().replace(**changes)
    return values, robot, terrain, config.wave_params(gait_values)


def _generator(wave, values: Mapping[str, Any]) -> GaitGenerator:
    """Return the gait of a run, started: as the gait node plays it (ramps it stretches too)."""
    gait = config.GAIT_TABLE.defaults()
    generator = GaitGenerator(target=wave, limits=config.slew_limits(gait),
                              ramp_time=float(values['ramp_time']),
                              cycles=int(values['cycles']), adapt=config.adapter(gait))
    generator.start()
    return generator


@dataclass
class _Rates:
    """Step counts: physics steps per servo step, servo steps per gait tick, ticks per row."""

    physics_per_servo: int
    servo_dt: float
    servo_per_gait: int
    gait_dt: float
    record_every: int


def _rates(values: Mapping[str, Any], timestep: float) -> _Rates:
    physics_per_servo = max(1, int(round(1.0 / (values['servo_rate'] * timestep))))
    servo_dt = physics_per_servo * timestep
    servo_per_gait = max(1, int(round(1.0 / (values['gait_rate'] * servo_dt))))
    gait_dt = servo_per_gait * servo_dt
    record_every = max(1, int(round(1.0 / (values['record_rate'] * gait_dt))))
    return _Rates(physics_per_servo, servo_dt, servo_per_gait, gait_dt, record_every)


@dataclass
class _Played:
    """What one run recorded: tracking rows, cycle boundaries, climbing and slack counts."""

    rows: List[tuple]
    boundaries: List[tuple]
    climbed_at: float = math.nan
    slack_samples: int = 0
    samples: int = 0
    theta: float = 0.0          # the generator's integrated phase at the end [rad]
    servo_path: str = 'coupled'


@dataclass
class _Plan:
    """The open-loop gait, computed before the run: per gait tick and per servo step."""

    alpha: np.ndarray       # ticks x joints, the commanded pitch [rad]
    length: np.ndarray      # ticks x joints, the commanded length [m]
    full: np.ndarray        # ticks, the envelope at full amplitude
    cycle: np.ndarray       # ticks, the generator's cycle index after the tick
    at_rest: np.ndarray     # ticks, the generator at rest after the tick
    theta: np.ndarray       # ticks, the integrated phase after the tick [rad]
    spools: Optional[np.ndarray]  # (ticks x servo steps) x cords [m], None: load-dependent
    risky: np.ndarray       # servo steps whose braking speed a load could cut
    braking: np.ndarray     # their braking speeds, risky steps x cords [rad/s]


#: plans of the gaits run lately in this process (a fit runs the same gaits again and again)
_PLANS: 'OrderedDict[tuple, _Plan]' = OrderedDict()
PLAN_CACHE_SIZE = 16


def _plan(servos, mapping, geometry, generator, rates: _Rates, max_time: float,
          key: tuple) -> _Plan:
    """
    Run the generator, the cord equation and the servo law ahead of the physics.

    The gait is open loop: the generator never sees the robot, so its samples and the pulley
    goals are known before the run. The servo angles are too wherever the cord load cannot
    change them (:func:`periwave_ros.core.twin.servo.plan_unloaded`); otherwise ``spools`` is
    None and the run couples servos and physics step by step. Plans are kept (by every input
    that decides them) for the next run of the same gait.
    """
    if key in _PLANS:
        _PLANS.move_to_end(key)
        return _PLANS[key]
    samples, full, cycle, at_rest, theta = [], [], [], [], []
    limit = int(max_time / rates.gait_dt) + 10  # past the loop's own time limit
    while True:
        sample = generator.step(rates.gait_dt)
        samples.append(sample)
        full.append(generator.state.envelope >= 1.0)
        cycle.append(generator.state.cycle_index)
        at_rest.append(generator.at_rest)
        theta.append(generator.state.theta)
        if generator.at_rest or len(samples) > limit:
            break
    alpha = np.array([s.alpha for s in samples])
    length = np.array([s.length for s in samples])
    upper, lower = cord_lengths(geometry, alpha, length)
    goals = np.empty((len(samples), 2 * alpha.shape[1]))
    goals[:, 0::2] = mapping.cord_to_angle(upper)  # cord order: joint1_upper, joint1_lower..
    goals[:, 1::2] = mapping.cord_to_angle(lower)
    planned = plan_unloaded(servos, goals, rates.servo_per_gait, rates.servo_dt)
    spools, risky, braking = None, np.zeros(0, dtype=int), np.zeros((0, goals.shape[1]))
    if planned is not None:
        spools = mapping.angle_to_cord(planned[0])
        risky = risky_steps(servos, planned[1])
        braking = planned[1][risky]
    plan = _Plan(alpha, length, np.array(full), np.array(cycle), np.array(at_rest),
                 np.array(theta), spools, risky, braking)
    _PLANS[key] = plan
    while len(_PLANS) > PLAN_CACHE_SIZE:
        _PLANS.popitem(last=False)
    return plan


def _play_planned(sim, plan: _Plan, rates: _Rates, max_time: float, frames,
                  frame_rate: float, observe=None) -> _Played:
    """Step the physics through a plan's spools: the loop of :func:`_play`, minus Python."""
    start_time = sim.time
    start_centre, _ = sim.body_pose()
    played = _Played([], [(0.0, float(start_centre[0]), float(start_centre[1]))],
                     servo_path='precomputed')
    model, data = sim.model, sim.data
    cords = sim._actuator_ids
    ctrl = (data.ctrl[:len(cords)] if np.array_equal(cords, np.arange(len(cords)))
            else None)
    per_servo = rates.physics_per_servo
    per_tick = rates.servo_per_gait
    check_climb = sim.terrain.kind != 'flat' and sim.terrain.step_height > 0.0
    spools = plan.spools
    last_cycle, next_frame = 0, 0.0
    step = mujoco.mj_step
    # the ticks with a step whose servo motion a high cord load could have changed: the
    # tensions there are kept and checked at the end
    risky_ticks = np.zeros(len(plan.theta), dtype=bool)
    risky_ticks[plan.risky // per_tick] = True
    risky = set(plan.risky.tolist())
    tensions = {}
    # quiet ticks: nothing to record, check or watch after them; runs of them go to MuJoCo's
    # rollout in one call (no Python between the steps)
    ticks = len(plan.theta)
    numbers = np.arange(1, ticks + 1)
    quiet = ~risky_ticks & (numbers % rates.record_every != 0) & ~plan.at_rest
    quiet &= np.concatenate([[plan.cycle[0] == 0], plan.cycle[1:] == plan.cycle[:-1]])
    quiet &= numbers * rates.gait_dt < max_time - 1.0  # the time limit is checked per tick
    if observe is not None or frames is not None or check_climb:
        quiet[:] = False
    quiet_end = np.empty(ticks, dtype=int)  # the first loud tick at or after each tick
    following = ticks
    for at in range(ticks - 1, -1, -1):
        following = following if quiet[at] else at
        quiet_end[at] = following
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    index = 0
    while index < ticks:
        if quiet[index]:
            end = int(quiet_end[index])
            rows = np.repeat(spools[index * per_tick:end * per_tick], per_servo, axis=0)
            control = np.tile(np.array(data.ctrl), (len(rows), 1))
            control[:, cords] = rows
            mujoco.mj_getState(model, data, state, spec)
            rollout.rollout(model, data, state, control[None],
                            initial_warmstart=np.array(data.qacc_warmstart)[None])
            index = end
            continue
        first = index * per_tick
        if risky_ticks[index]:
            for at in range(first, first + per_tick):
                if at in risky:
                    tensions[at] = sim.tensions()
                data.ctrl[cords] = spools[at]
                step(model, data, per_servo)
        else:
            for row in spools[first:first + per_tick]:
                if ctrl is not None:
                    ctrl[:] = row
                else:
                    data.ctrl[cords] = row
                step(model, data, per_servo)
        tick = index + 1
        if observe is not None:
            observe(sim, plan.alpha[index], plan.length[index])
        if tick % rates.record_every == 0:
            alpha, length = sim.joint_pose()
            played.rows.append((sim.time, *sim.body_pose()[0], bool(plan.full[index]),
                                *plan.alpha[index], *plan.length[index], *alpha, *length))
            played.samples += 1
            played.slack_samples += int(np.any(sim.tensions() <= 0.0))
        if frames is not None and sim.time - start_time >= next_frame:
            frames.write(data, sim.body_pose()[0])
            next_frame += 1.0 / frame_rate
        if plan.cycle[index] > last_cycle:
            last_cycle = int(plan.cycle[index])
            centre, _ = sim.body_pose()
            played.boundaries.append((sim.time - start_time, float(centre[0]),
                                      float(centre[1])))
        if check_climb and math.isnan(played.climbed_at) and sim.pair_on_step():
            played.climbed_at = sim.time - start_time
        if plan.at_rest[index] or sim.time - start_time > max_time:
            played.theta = float(plan.theta[index])
            met = [at for at in plan.risky if at in tensions]
            braking = plan.braking[:len(met)]
            if met and not unloaded_plan_holds(_servos_of(sim), braking,
                                               np.array([tensions[at] for at in met])):
                played.servo_path = 'load decided'
            return played
        index += 1
    raise RuntimeError('the gait plan ended before the gait came to rest')  # never: see _plan


def _servos_of(sim) -> PulleyServos:
    robot = sim.robot
    return PulleyServos(2 * robot.num_joints, no_load_speed=robot.no_load_speed,
                        stall_torque=robot.stall_torque, pulley_radius=robot.pulley_radius)


def _play(sim, servos, mapping, geometry, generator, rates: _Rates, max_time: float,
          frames, frame_rate: float, observe=None) -> _Played:
    """Play the gait through the servos and the cords until it is at rest (or max_time)."""
    n = len(servos.angle) // 2
    start_time = sim.time
    start_centre, _ = sim.body_pose()
    # (time, x, y) of the body centre at each whole-cycle boundary of the wave phase: what a
    # motion-capture analysis cuts the trial by
    played = _Played([], [(0.0, float(start_centre[0]), float(start_centre[1]))])
    last_cycle, tick, next_frame = 0, 0, 0.0
    goals = np.zeros(2 * n)
    while True:
        sample = generator.step(rates.gait_dt)
        upper, lower = cord_lengths(geometry, sample.alpha, sample.length)
        goals[0::2] = mapping.cord_to_angle(upper)  # cord order: joint1_upper, joint1_lower..
        goals[1::2] = mapping.cord_to_angle(lower)
        for _ in range(rates.servo_per_gait):
            servos.step(goals, sim.tensions(), rates.servo_dt)
            sim.set_spools(mapping.angle_to_cord(servos.angle))
            sim.step(rates.physics_per_servo)
        tick += 1
        if observe is not None:
            observe(sim, sample.alpha, sample.length)
        if tick % rates.record_every == 0:
            alpha, length = sim.joint_pose()
            full = generator.state.envelope >= 1.0
            played.rows.append((sim.time, *sim.body_pose()[0], full, *sample.alpha,
                                *sample.length, *alpha, *length))
            played.samples += 1
            played.slack_samples += int(np.any(sim.tensions() <= 0.0))
        if frames is not None and sim.time - start_time >= next_frame:
            frames.write(sim.data, sim.body_pose()[0])
            next_frame += 1.0 / frame_rate
        if generator.state.cycle_index > last_cycle:
            last_cycle = generator.state.cycle_index
            centre, _ = sim.body_pose()
            played.boundaries.append((sim.time - start_time, float(centre[0]),
                                      float(centre[1])))
        if math.isnan(played.climbed_at) and sim.pair_on_step():
            played.climbed_at = sim.time - start_time
        if generator.at_rest or sim.time - start_time > max_time:
            played.theta = generator.state.theta
            return played


def run_setting(setting: Mapping[str, Any], *, render_dir: str = '',
                frame_rate: float = 2.0, fast: bool = True, observe=None) -> Dict[str, Any]:
    """
    Run one trial; return its result row (the setting, the model's numbers, timing).

    With ``render_dir``, PNG frames of the run (``frame_rate`` per simulated second) go there.
    ``fast`` (default) computes the open-loop gait, the cords and the servo angles before the
    run and steps MuJoCo through them (``servo_path`` 'precomputed' in the result): the same
    trajectory bit for bit as the step-by-step loop (``fast=False``, or whenever the cord
    load could change the servos' motion: ``servo_path`` 'coupled'). ``observe(sim, alpha,
    length)``, if given, is called after every gait tick with the commanded pose.
    """
    values, robot, terrain, wave = _split(setting)
    wall_start = time.perf_counter()
    geometry = JointGeometry(d=robot.geometry_d, l_c=robot.geometry_l_c,
                             cord_model=values['cord_model'])
    sim = TwinSim(robot, terrain)
    n = robot.num_joints
    reference = robot.geometry_d + wave.l_ext
    mapping = MotorMapping(pulley_radius=robot.pulley_radius, reference_length=reference)
    servos = PulleyServos(2 * n, no_load_speed=robot.no_load_speed,
                          stall_torque=robot.stall_torque, pulley_radius=robot.pulley_radius)
    sim.reset(wave.l_ext, spools=np.full(2 * n, reference))
    servos.reset(np.zeros(2 * n))
    rates = _rates(values, robot.timestep)
    frames = None
    if render_dir:
        from periwave_ros.core.twin.render import FrameWriter
        frames = FrameWriter(sim.model, render_dir)
    sim.step(int(round(values['settle_time'] / robot.timestep)))
    generator = _generator(wave, values)
    start_centre, start_quaternion = sim.body_pose()
    start_time = sim.time
    max_time = (values['cycles'] / max(wave.frequency, 1e-9) + 4 * values['ramp_time'] + 5.0)
    plan = None
    if fast:
        key = (repr(wave), repr(generator.limits), float(values['ramp_time']),
               int(values['cycles']), repr(rates), repr(geometry), mapping.pulley_radius,
               mapping.reference_length, mapping.direction, robot.no_load_speed,
               robot.stall_torque, robot.pulley_radius, max_time)
        plan = _plan(servos, mapping, geometry, generator, rates, max_time, key)
        if plan.spools is None:  # the load decides: the coupled loop from the start
            generator = _generator(wave, values)
            plan = None
    if plan is not None:
        played = _play_planned(sim, plan, rates, max_time, frames, frame_rate, observe)
        if played.servo_path == 'load decided':  # a cord load would have slowed a servo
            if frames is not None:
                frames.close()
            return run_setting(setting, render_dir=render_dir, frame_rate=frame_rate,
                               fast=False, observe=observe)
    else:
        played = _play(sim, servos, mapping, geometry, generator, rates, max_time, frames,
                       frame_rate, observe)
    wall = time.perf_counter() - wall_start
    if frames is not None:
        frames.close()
    end_centre, _ = sim.body_pose()
    played_cycles = played.theta / (2 * math.pi)
    body_length = robot.body_length(wave.l_ext)
    displacement = float(end_centre[0] - start_centre[0])
    result = dict(values)
    result.update(_tracking(np.array(played.rows, dtype=float), n))
    result.update({
        'bl_per_cycle': displacement / body_length / played_cycles if played_cycles else 0.0,
        'displacement_m': displacement,
        'lateral_m': float(end_centre[1] - start_centre[1]),
        'cycles_played': played_cycles,
        'body_length_m': body_length,
        'robot_height_m': robot.robot_height,
        'twin_cords': 'geometric (straight tendons between sites)',
        'climbed': bool(not math.isnan(played.climbed_at)),
        'climb_time_s': played.climbed_at,
        'slack_fraction': played.slack_samples / played.samples if played.samples else 0.0,
        'sim_time_s': sim.time - start_time,
        'wall_time_s': wall,
        'real_time_factor': (sim.time) / wall if wall > 0 else math.inf,
        'cycle_boundaries': played.boundaries,
        'start_heading': _yaw(start_quaternion),
        'servo_path': played.servo_path,
        'physics_unstable': bool(sim.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number),
    })
    return result


def _yaw(quaternion) -> float:
    w, x, y, z = (float(v) for v in quaternion)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _tracking(rows: np.ndarray, n: int) -> Dict[str, float]:
    """Commanded vs achieved pitch and length over the full-amplitude part of the run."""
    if rows.size == 0:
        return {}
    full = rows[:, 4] > 0.5
    if not np.any(full):
        full = np.ones(len(rows), dtype=bool)
    block = rows[full]
    cmd_a, cmd_l = block[:, 5:5 + n], block[:, 5 + n:5 + 2 * n]
    got_a, got_l = block[:, 5 + 2 * n:5 + 3 * n], block[:, 5 + 3 * n:5 + 4 * n]

    def half_range(x):
        return float(np.mean((x.max(axis=0) - x.min(axis=0)) / 2))

    return {
        'pitch_amplitude_cmd_deg': math.degrees(half_range(cmd_a)),
        'pitch_amplitude_got_deg': math.degrees(half_range(got_a)),
        'pitch_rms_error_deg': math.degrees(float(np.sqrt(np.mean((got_a - cmd_a) ** 2)))),
        'length_amplitude_cmd_m': half_range(cmd_l),
        'length_amplitude_got_m': half_range(got_l),
        'length_mean_got_m': float(np.mean(got_l)),
        'length_rms_error_m': float(np.sqrt(np.mean((got_l - cmd_l) ** 2))),
    }


def with_overrides(setting: Mapping[str, Any], **changes: Any) -> Dict[str, Any]:
    """Return a copy of ``setting`` with ``changes`` (a convenience for sweeps and tests)."""
    out = dict(setting)
    out.update(changes)
    return out
