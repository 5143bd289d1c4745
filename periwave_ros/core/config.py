"""
Parameter tables of the gait generator and the cable kinematics, and what they build.

Every parameter is described here once; the nodes declare them from these tables. The README
tables and params/*.yaml are rendered from them by :mod:`periwave_ros.core.param_docs`
(``python scripts/regenerate_docs.py``), and test/test_docs.py keeps both in step.
"""

import math
from typing import List, Tuple

from periwave_ros.core import params as P
from periwave_ros.core.cables import CORD_MODELS, JointGeometry, MotorMapping, PAPER_D
from periwave_ros.core.cables import PAPER_L_C, PAPER_MODEL, PAPER_PULLEY_RADIUS
from periwave_ros.core.feasibility import Adapter, check_wave, NO_LOAD_SPEED_11V1
from periwave_ros.core.feasibility import needed_ramp, RAMP_LONGEST_S, RobotLimits
from periwave_ros.core.gait import SlewLimits, WaveParams

# The paper fixes "omega = 1/2pi". Read literally (omega in rad/s) that is
# omega = 1/(2 pi) rad/s, i.e. frequency = omega / (2 pi) = 1/(4 pi^2) Hz (a 39.5 s cycle).
PAPER_FREQUENCY = 1.0 / (4.0 * math.pi ** 2)
NUM_JOINTS = 4
# Not given in the paper. With l_ext = 15 mm and delta_l = 10 mm every gait the paper ran
# (A_vert 10-80 deg at phi = 3pi/2, the phi sweep at 35 deg) stays clear of the fold of Eq. 3.
L_EXT_DEFAULT = 0.015

# how the *_rate_max descriptions end: the slew of a live change is slowed when its way needs it
SLOWER = '; a change whose way needs it slews slower.'

GEOMETRY_SPECS = (
    P.ParamSpec('geometry_d', P.FLOAT, PAPER_D,
                'Dimensional constant D of the cord equation (paper Eq. 3).', 'm',
                minimum=0.001, maximum=1.0, read_only=True),
    P.ParamSpec('geometry_l_c', P.FLOAT, PAPER_L_C,
                'Dimensional constant L_c of the cord equation (paper Eq. 3).', 'm',
                minimum=0.001, maximum=1.0, read_only=True),
    P.ParamSpec('pulley_radius', P.FLOAT, PAPER_PULLEY_RADIUS,
                'Radius the cord spools on (1 cm inner-diameter pulley).', 'm',
                minimum=0.0005, maximum=0.1, read_only=True),
    P.ParamSpec('cord_model', P.STRING, PAPER_MODEL,
                "Cord equation: 'paper' is Eq. 3 as printed, (D - l) in the sine term; "
                "'geometric' has (D + l), the exact straight cord between anchors D behind "
                'the hinge and l ahead of it at +-L_c (twice the moment arm).',
                choices=CORD_MODELS, read_only=True),
)

GAIT_SPECS = (
    P.ParamSpec('phi', P.FLOAT, 3 * math.pi / 2,
                'Phase offset between the peristaltic and the vertical wave (Eq. 2); '
                'the paper found 3pi/2 best.', 'rad', minimum=0.0, maximum=2 * math.pi),
    P.ParamSpec('a_vert_deg', P.FLOAT, 35.0,
                'Vertical wave amplitude A_vert (Eq. 1); the paper used 10 to 80 deg.', 'deg',
                minimum=0.0, maximum=90.0),
    P.ParamSpec('delta_l', P.FLOAT, 0.01,
                'Peristaltic amplitude (Eq. 2); 0 for the pitch-only robot.', 'm',
                minimum=0.0, maximum=0.05),
    P.ParamSpec('l_ext', P.FLOAT, L_EXT_DEFAULT,
                'Joint length l_ext of Eq. 2: the length l swings about (l = l_ext +- delta_l).',
                'm', minimum=0.0, maximum=0.1),
    P.ParamSpec('k', P.FLOAT, 1.0,
                'Spatial frequency k of both waves (waves per body). Eq. 1 as printed (k > 0) '
                'runs the waves from head to tail; k < 0 runs them from tail to head (the '
                'reverse wave; the twin walks toward the head with it).', '',
                minimum=-4.0, maximum=4.0),
    P.ParamSpec('frequency', P.FLOAT, PAPER_FREQUENCY,
                "Temporal frequency; omega = 2 pi frequency. Default: the paper's omega = "
                '1/(2 pi) rad/s read literally, 1/(4 pi^2) = 0.0253 Hz.', 'Hz',
                minimum=0.0, maximum=2.0),
    P.ParamSpec('cycles', P.INT, 0,
                'Cycles to run after start, then ramp out to the neutral pose; 0 = until '
                'stopped.', '', minimum=0, maximum=1000000),
    P.ParamSpec('autostart', P.BOOL, False,
                'Start walking as soon as the node is up (otherwise call ~/start).',
                read_only=True),
    P.ParamSpec('pause_on_bridge_fault', P.BOOL, True,
                'Pause the gait (hold the commanded pose) when bridge_state reports starting, '
                'ready (torque off), fault, estop or port_lost, or the bridge falls silent '
                '(bridge_timeout), so nothing jumps when the servos come back; ~/start is '
                'then refused until bridge_state is holding or running again.'),
    P.ParamSpec('bridge_timeout', P.FLOAT, 0.5,
                'Silence after which a bridge once heard counts as gone (killed, stopped or '
                'stalled): no bridge_state and no motor_states for this long pauses the gait '
                'as a fault does; 0 = never.', 's', minimum=0.0, maximum=60.0),
    P.ParamSpec('apply_at_cycle_boundary', P.BOOL, False,
                'Hold live wave changes until the current cycle completes, then slew to them.'),
    P.ParamSpec('ramp_time', P.FLOAT, 2.0,
                'Shortest duration of the smooth start (neutral to full wave) and stop ramps, '
                'and of the speed-up after a pause. A start or stop ramp lasts longer when the '
                'wave needs it to keep every pulley within max_pulley_speed (logged once, and '
                'ramp_duration on gait_phase).', 's', minimum=0.1, maximum=RAMP_LONGEST_S),
    P.ParamSpec('phi_rate_max', P.FLOAT, 0.5, 'Fastest live change of phi' + SLOWER, 'rad/s',
                minimum=1e-3, maximum=10.0),
    P.ParamSpec('a_vert_rate_max_deg', P.FLOAT, 10.0,
                'Fastest live change of a_vert_deg' + SLOWER, 'deg/s',
                minimum=1e-3, maximum=180.0),
    P.ParamSpec('delta_l_rate_max', P.FLOAT, 0.005, 'Fastest live change of delta_l' + SLOWER,
                'm/s', minimum=1e-5, maximum=0.1),
    P.ParamSpec('l_ext_rate_max', P.FLOAT, 0.005, 'Fastest live change of l_ext' + SLOWER,
                'm/s', minimum=1e-5, maximum=0.1),
    P.ParamSpec('k_rate_max', P.FLOAT, 0.1, 'Fastest live change of k' + SLOWER, '1/s',
                minimum=1e-4, maximum=10.0),
    P.ParamSpec('frequency_rate_max', P.FLOAT, 0.05,
                'Fastest live change of frequency' + SLOWER, 'Hz/s',
                minimum=1e-4, maximum=10.0),
    P.ParamSpec('duplicate_check_time', P.FLOAT, 1.0,
                'At start-up, how long to look for another gait (a node of the same name, or a '
                'joint_targets publisher) before publishing; one found refuses the start-up. '
                '0 = do not look. Later, a second joint_targets publisher pauses the gait.',
                's',
                minimum=0.0, maximum=10.0, read_only=True),
    P.ParamSpec('num_joints', P.INT, NUM_JOINTS, 'Number of two-DoF joints N.', '',
                minimum=1, maximum=16, read_only=True),
    P.ParamSpec('publish_rate', P.FLOAT, 100.0, 'Rate of joint_targets and gait_phase.', 'Hz',
                minimum=1.0, maximum=1000.0, read_only=True),
    P.ParamSpec('pitch_limit_deg', P.FLOAT, 90.0, 'Joint pitch limit |alpha| (paper: 90 deg).',
                'deg', minimum=0.0, maximum=90.0, read_only=True),
    P.ParamSpec('joint_length_min', P.FLOAT, 0.005,
                'Shortest peristaltic length l the joint can reach.', 'm',
                minimum=0.0, maximum=0.1, read_only=True),
    P.ParamSpec('joint_length_max', P.FLOAT, 0.035,
                'Longest peristaltic length l the joint can reach.', 'm',
                minimum=0.0, maximum=0.1, read_only=True),
    P.ParamSpec('cord_length_min', P.FLOAT, 0.030, 'Shortest allowed cord length.', 'm',
                minimum=0.0, maximum=1.0, read_only=True),
    P.ParamSpec('max_pulley_speed', P.FLOAT, round(0.8 * NO_LOAD_SPEED_11V1, 4),
                'Peak pulley speed a wave may ask for (80 % of the 2XL430 no-load speed, '
                '57 rpm at 11.1 V).', 'rad/s', minimum=0.01, maximum=50.0, read_only=True),
) + GEOMETRY_SPECS


def default_cords(num_joints: int = NUM_JOINTS) -> Tuple[str, ...]:
    """Cord names in motor order: joint1_upper, joint1_lower, ..., jointN_lower."""
    return tuple(f'joint{j}_{side}' for j in range(1, num_joints + 1)
                 for side in ('upper', 'lower'))


KINEMATICS_SPECS = (
    P.ParamSpec('num_joints', P.INT, NUM_JOINTS, 'Number of two-DoF joints N.', '',
                minimum=1, maximum=16, read_only=True),
    P.ParamSpec('motor_names', P.STRING_LIST, tuple(f'motor{i}' for i in range(1, 9)),
                'Motor names in motor_goals, one per cord.', read_only=True),
    P.ParamSpec('motor_cords', P.STRING_LIST, default_cords(),
                'The cord each motor of motor_names spools (same order).', read_only=True),
    P.ParamSpec('motor_directions', P.INT_LIST, (1,) * 8,
                '+1 if the pulley angle grows as its cord pays out, -1 if it shrinks.', '',
                minimum=-1, maximum=1, read_only=True),
    P.ParamSpec('motor_zero_offsets', P.FLOAT_LIST, (0.0,) * 8,
                'Pulley angle of each motor at the reference pose.', 'rad',
                minimum=-1000.0, maximum=1000.0, read_only=True),
    P.ParamSpec('l_ref', P.FLOAT, L_EXT_DEFAULT,
                'Joint length of the reference pose (alpha = 0), where every pulley angle is '
                'its zero offset.', 'm', minimum=0.0, maximum=0.1, read_only=True),
) + GEOMETRY_SPECS


def _gait_cross_check(values: P.ParamValues) -> None:
    if values.joint_length_min >= values.joint_length_max:
        raise P.ParamError('joint_length_min', values.joint_length_min,
                           f'must be below joint_length_max = {values.joint_length_max} m')
    violations = check_wave(wave_params(values), geometry(values), robot_limits(values))
    if violations:
        raise P.ParamError('the wave', _wave_text(values),
                           'would break a bound: ' + '; '.join(str(v) for v in violations[:3]))
    check_ramp_need(values, wave_params(values))


def check_ramp_need(values: P.ParamValues, wave: WaveParams) -> None:
    """
    Refuse a wave whose start or stop ramp would have to last longer than ramp_time may.

    A ramp shorter than the wave needs is stretched (``ramp_time`` is a minimum); only a wave
    so close to max_pulley_speed that it needs a ramp over ``RAMP_LONGEST_S`` is refused.
    """
    shortest = needed_ramp(wave, geometry(values), robot_limits(values))
    if shortest <= RAMP_LONGEST_S:
        return
    need = (f'{math.ceil(shortest * 100.0) / 100.0:g} s' if math.isfinite(shortest)
            else 'forever')
    raise P.ParamError('the wave', _wave_text(values),
                       f'is too close to max_pulley_speed = {values.max_pulley_speed:.4g} rad/s: '
                       f'a start/stop ramp on it would have to last {need}, longer than the '
                       f'longest ramp_time {RAMP_LONGEST_S:g} s')


def _wave_text(values: P.ParamValues) -> str:
    return (f'phi={values.phi:.4g} rad, a_vert_deg={values.a_vert_deg:.4g}, '
            f'delta_l={values.delta_l:.4g} m, l_ext={values.l_ext:.4g} m, k={values.k:.4g}, '
            f'frequency={values.frequency:.4g} Hz')


def _kinematics_cross_check(values: P.ParamValues) -> None:
    count = 2 * values.num_joints
    for name in ('motor_names', 'motor_cords', 'motor_directions', 'motor_zero_offsets'):
        if len(values[name]) != count:
            raise P.ParamError(name, list(values[name]),
                               f'needs {count} entries (2 cords x num_joints = '
                               f'{values.num_joints}), got {len(values[name])}')
    if sorted(values.motor_cords) != sorted(default_cords(values.num_joints)):
        raise P.ParamError('motor_cords', list(values.motor_cords),
                           'must name every cord jointJ_upper/jointJ_lower exactly once, '
                           f'J = 1..{values.num_joints}')
    if len(set(values.motor_names)) != count:
        raise P.ParamError('motor_names', list(values.motor_names), 'names must be unique')
    if any(d not in (1, -1) for d in values.motor_directions):
        raise P.ParamError('motor_directions', list(values.motor_directions),
                           'each entry must be 1 or -1')
    if values.geometry_l_c >= values.geometry_d:
        raise P.ParamError('geometry_l_c', values.geometry_l_c,
                           f'must be below geometry_d = {values.geometry_d} m')
    if values.l_ref >= values.geometry_d:
        raise P.ParamError('l_ref', values.l_ref,
                           f'must be below geometry_d = {values.geometry_d} m')


GAIT_TABLE = P.ParamTable(GAIT_SPECS, _gait_cross_check, name='GaitParams')
KINEMATICS_TABLE = P.ParamTable(KINEMATICS_SPECS, _kinematics_cross_check,
                                name='KinematicsParams')


def geometry(values: P.ParamValues) -> JointGeometry:
    """Build the joint geometry from a snapshot."""
    return JointGeometry(d=values.geometry_d, l_c=values.geometry_l_c,
                         cord_model=values.cord_model)


def wave_params(values: P.ParamValues) -> WaveParams:
    """Build the SI wave description from a gait snapshot."""
    return WaveParams(a_vert=math.radians(values.a_vert_deg), delta_l=values.delta_l,
                      phi=values.phi, k=values.k, l_ext=values.l_ext,
                      frequency=values.frequency, num_joints=values.num_joints)


def slew_limits(values: P.ParamValues) -> SlewLimits:
    """Build the live-change rate limits from a gait snapshot."""
    return SlewLimits(a_vert=math.radians(values.a_vert_rate_max_deg),
                      delta_l=values.delta_l_rate_max, phi=values.phi_rate_max,
                      k=values.k_rate_max, l_ext=values.l_ext_rate_max,
                      frequency=values.frequency_rate_max)


def adapter(values: P.ParamValues) -> Adapter:
    """Build the generator's planner of its own slew and ramp speeds from a snapshot."""
    return Adapter(geometry(values), robot_limits(values))


def robot_limits(values: P.ParamValues) -> RobotLimits:
    """Build the feasibility bounds from a gait snapshot."""
    return RobotLimits(pitch_limit=math.radians(values.pitch_limit_deg),
                       length_min=values.joint_length_min, length_max=values.joint_length_max,
                       cord_min=values.cord_length_min,
                       pulley_speed_max=values.max_pulley_speed,
                       pulley_radius=values.pulley_radius)


def motor_mappings(values: P.ParamValues) -> List[Tuple[str, str, MotorMapping]]:
    """(motor name, cord name, mapping) for every motor of a kinematics snapshot."""
    reference = values.geometry_d + values.l_ref
    return [(name, cord, MotorMapping(pulley_radius=values.pulley_radius, direction=direction,
                                      zero_offset=offset, reference_length=reference))
            for name, cord, direction, offset in zip(values.motor_names, values.motor_cords,
                                                     values.motor_directions,
                                                     values.motor_zero_offsets)]


GEOMETRY_TABLE = P.ParamTable(GEOMETRY_SPECS, name='GeometryParams')  # both nodes share it
