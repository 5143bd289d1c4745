"""
The robot and its terrain as parameters, and the MJCF generated from them.

Nothing here is hand-written XML: :func:`build_mjcf` builds the tree from a
:class:`RobotParams` and a :class:`TerrainParams`, so a geometry change is made in one place.

Layout (x forward, z up; module 1 is the head)::

    module j: the case (a cylinder) with its front face at the body origin, then the legged
              section; the module's rear face is at x = -L (L = case + legged section)
    joint j:  hinge D behind module j's rear face (axis +y), then a slide along the rotated
              module axis: module j+1's front face is l ahead of the hinge
    cords:    site (-L, 0, +-L_c) on module j -> site (0, 0, +-L_c) on module j+1

The paper gives 8.75 cm modules and a 75 cm body. Five cases and four joints of D + l_ext
(62.5 mm at l_ext = 15 mm) make 68.75 cm; the rest is five legged sections of 12.5 mm (the
paper: "the last section of the module consists of the legged section", where the cords are
attached).

so a straight cord between the two sites has exactly the length of ``cord_model='geometric'``
in :mod:`periwave_ros.core.cables`. Positive hinge angle (tail side up) shortens the upper
cord, as in Eq. 3.

Every default says where it comes from: ``paper`` (section II), ``e-Manual`` (ROBOTIS
2XL430-W250 specifications), or ``assumed`` (not given anywhere we could read; change it and
see the sensitivity study in docs/twin_model.md).
"""

from dataclasses import dataclass, field, fields
import math
from typing import Dict, List, Tuple
import xml.etree.ElementTree as ET

import numpy as np

from periwave_ros.core.cables import PAPER_D, PAPER_L_C, PAPER_PULLEY_RADIUS

TERRAINS = ('flat', 'step', 'rugose')
SIDES = ('head', 'tail')
CORD_SIDES = ('upper', 'lower')


LEG_MODELS = ('one_way', 'rigid')
TIP_MASS = 0.0005  # [kg] the hot-glue bead
HOLD_FORCE_MAX = 10.0       # [N m] the hold stop's moment is never limited in practice
FOLD_BACK_LIMIT_DEG = 30.0  # a hard limit far behind the stop (never reached in practice)
CONES = ('pyramidal', 'elliptic')
#: the one-way leg's hinge: fixed at their defaults when leg_model = 'rigid'
HINGE_PARAMS = ('leg_fold_preload', 'leg_fold_stiffness', 'leg_hold_stiffness',
                'leg_fold_range_deg', 'leg_hinge_damping', 'leg_hinge_armature')


class ModelError(ValueError):
    """Parameters that describe no robot or terrain; the message names the value."""


def _spec(default, source: str, unit: str = ''):
    return field(default=default, metadata={'source': source, 'unit': unit})


@dataclass(frozen=True)
class RobotParams:
    """Everything the twin's robot is made of. ``describe()`` lists value, unit and source."""

    num_modules: int = _spec(5, 'paper: 5 modules, 4 joints')
    module_diameter: float = _spec(0.065, 'paper: 6.5 cm diameter', 'm')
    module_length: float = _spec(0.0875, 'paper: 8.75 cm length (the case)', 'm')
    legged_section_length: float = _spec(0.0125, 'derived: (0.75 m body (paper) - 5 cases '
                                         '- 4 (D + 15 mm)) / 5', 'm')
    geometry_d: float = _spec(PAPER_D, 'paper Eq. 3: D = 47.5 mm', 'm')
    geometry_l_c: float = _spec(PAPER_L_C, 'paper Eq. 3: L_c = 28.5 mm', 'm')
    pulley_radius: float = _spec(PAPER_PULLEY_RADIUS, 'paper: 1 cm inner-diameter pulley',
                                 'm')
    module_mass: float = _spec(0.16, 'assumed: 2XL430 98.2 g (e-Manual) + PLA case, cords',
                               'kg')
    leg_mass: float = _spec(0.005, 'assumed: small PLA leg', 'kg')
    leg_upper_length: float = _spec(0.035, 'assumed (paper gives no leg length)', 'm')
    leg_lower_length: float = _spec(0.030, 'assumed (paper gives no leg length)', 'm')
    leg_model: str = _spec('one_way', "paper: static PLA legs, hot-glue tips 'to increase "
                           "the thrust resulting from their passive motion'; one_way: a "
                           'passive hinge at the root that folds backward under forward drag '
                           'and holds against backward drag; rigid: the leg fixed to the case '
                           '(the twin before issue 23)')
    leg_lower_tilt_deg: float = _spec(0.0, 'assumed: lower segment outward from the upper one '
                                      "(the rigid leg of before put the paper's 15 deg here: "
                                      'leg_lower_tilt_deg 15, both rakes 0)', 'deg')
    leg_lower_rake_deg: float = _spec(15.0, 'paper: lower segment tilted 15 deg from the upper '
                                      'one (here backward, toward the tail)', 'deg')
    leg_upper_rake_deg: float = _spec(30.0, 'assumed: upper segment raked backward (toward '
                                      'the tail) from vertical; the paper shows no number',
                                      'deg')
    leg_fold_preload: float = _spec(0.04, 'assumed: moment [N m] at which forward drag starts '
                                    'to fold the leg (hinge spring preloaded against its '
                                    'stop); the sign of the speed flips between 0.04 and 0.08: '
                                    'fit it', 'N m')
    leg_fold_stiffness: float = _spec(0.1, 'assumed: hinge spring once the leg folds '
                                      '(forward drag)', 'N m/rad')
    leg_hold_stiffness: float = _spec(5.0, 'assumed: the stop that holds the leg against '
                                      'backward drag', 'N m/rad')
    leg_fold_range_deg: float = _spec(60.0, 'assumed: how far the leg can fold backward',
                                      'deg')
    leg_hinge_damping: float = _spec(5e-4, 'assumed: hinge damping', 'N m s/rad')
    leg_hinge_armature: float = _spec(2e-5, 'assumed: added hinge inertia that keeps the '
                                      'stiff stop stable at a 1 ms step (the leg itself has '
                                      '~1e-5)', 'kg m^2')
    leg_upper_splay_deg: float = _spec(20.0, 'assumed: upper segment outward from vertical',
                                       'deg')
    leg_root_angle_deg: float = _spec(60.0, 'assumed: where the leg leaves the case, from '
                                      'the bottom', 'deg')
    leg_radius: float = _spec(0.003, 'assumed', 'm')
    tip_radius: float = _spec(0.004, 'assumed: hot-glue bead', 'm')
    tip_friction: float = _spec(1.0, 'assumed: hot glue on the ground (tacky, mu ~ 1)')
    body_friction: float = _spec(0.3, 'assumed: PLA on the ground')
    slide_stiffness: float = _spec(1500.0, 'assumed: leaf springs restoring extension; '
                                   'stiff enough that their preload (30 N at l = 15 mm) '
                                   'keeps both cords taut against the gravity moment of two '
                                   'lifted modules (~0.65 N m / 28.5 mm = 23 N)', 'N/m')
    slide_free_length: float = _spec(0.035, 'assumed: leaf springs relaxed at full '
                                     'extension (the gait limit joint_length_max)', 'm')
    slide_range: Tuple[float, float] = _spec((0.0, 0.04), 'assumed: slot length', 'm')
    pitch_stiffness: float = _spec(0.05, 'assumed: leaf springs in bending', 'N m/rad')
    pitch_range_deg: float = _spec(90.0, 'paper: pitch limit +-90 deg', 'deg')
    joint_damping_pitch: float = _spec(0.01, 'assumed', 'N m s/rad')
    joint_damping_slide: float = _spec(2.0, 'assumed', 'N s/m')
    cord_stiffness: float = _spec(50000.0, 'assumed: cord + pulley hold (non-elastic cord: '
                                  '0.3 mm under the 15 N preload)', 'N/m')
    stall_torque: float = _spec(1.4, 'e-Manual: 2XL430-W250 1.4 N m at 11.1 V', 'N m')
    no_load_speed: float = _spec(57.0 * 2 * math.pi / 60, 'e-Manual: 57 rpm at 11.1 V',
                                 'rad/s')
    timestep: float = _spec(0.001, 'derived: convergence study (docs/twin.md): 0.5 ms '
                            'moves BL/cyc by 7 %; 1 ms: stiffest cord mode ~ 130 Hz, 8 steps '
                            'a period', 's')
    solver_cone: str = _spec('elliptic', 'derived: convergence study (docs/twin.md): MuJoCo '
                             'friction cone, pyramidal or elliptic (the finer)')
    solver_impratio: float = _spec(10.0, 'derived: convergence study (docs/twin.md): MuJoCo '
                                   'impratio; 30 moves BL/cyc by 1.2 %, 1 by 8 %')
    solver_noslip_iterations: int = _spec(10, 'derived: convergence study (docs/twin.md): '
                                          'MuJoCo noslip_iterations; 30 moves BL/cyc by '
                                          '1.2 %, 0 (off) changes its sign at phi = pi')
    contact_timeconst: float = _spec(0.005, 'derived: convergence study (docs/twin.md): '
                                     'contact solref time constant, a contact compliance '
                                     'that does not converge (0.01 / 0.005 / 0.0025 s: '
                                     '+0.057 / +0.041 / +0.058 BL/cyc): fit it', 's')
    contact_dampratio: float = _spec(1.0, "assumed: contact solref damping ratio (MuJoCo's "
                                     'default)')

    def __post_init__(self):
        positive = ('module_diameter', 'module_length', 'legged_section_length',
                    'geometry_d', 'geometry_l_c',
                    'pulley_radius', 'module_mass', 'leg_mass', 'leg_upper_length',
                    'leg_lower_length', 'leg_radius', 'tip_radius', 'tip_friction',
                    'body_friction', 'cord_stiffness', 'stall_torque', 'no_load_speed',
                    'timestep')
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ModelError(f'{name} = {value!r}: must be positive and finite')
        for name in ('slide_stiffness', 'pitch_stiffness', 'joint_damping_pitch',
                     'joint_damping_slide'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ModelError(f'{name} = {value!r}: must be >= 0')
        if self.num_modules < 2:
            raise ModelError(f'num_modules = {self.num_modules}: needs at least 2')
        if not self.geometry_l_c < self.module_diameter / 2:
            raise ModelError(f'geometry_l_c = {self.geometry_l_c} m: the anchors must lie '
                             f'inside the case (radius {self.module_diameter / 2} m)')
        low, high = self.slide_range
        if not 0.0 <= low < high < self.geometry_d:
            raise ModelError(f'slide_range = {self.slide_range}: needs 0 <= low < high < D')
        if self.timestep > 0.005:
            raise ModelError(f'timestep = {self.timestep} s: above 5 ms the stiff cords '
                             'are unstable')
        self._check_legs()
        self._check_solver()

    def _check_legs(self):
        if self.leg_model not in LEG_MODELS:
            raise ModelError(f'leg_model = {self.leg_model!r}: must be one of '
                             + ', '.join(LEG_MODELS))
        for name in ('leg_lower_tilt_deg', 'leg_lower_rake_deg', 'leg_upper_rake_deg'):
            value = getattr(self, name)
            if not (math.isfinite(value) and -60.0 <= value <= 60.0):
                raise ModelError(f'{name} = {value!r}: must lie in [-60, 60] deg')
        if not abs(self.leg_upper_rake_deg + self.leg_lower_rake_deg) <= 75.0:
            raise ModelError(f'leg_upper_rake_deg + leg_lower_rake_deg = '
                             f'{self.leg_upper_rake_deg + self.leg_lower_rake_deg!r}: the '
                             'lower segment must point down (|sum| <= 75 deg)')
        for name in ('leg_fold_stiffness', 'leg_hold_stiffness'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ModelError(f'{name} = {value!r}: must be positive and finite')
        for name in ('leg_fold_preload', 'leg_hinge_damping', 'leg_hinge_armature'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ModelError(f'{name} = {value!r}: must be >= 0 and finite')
        if not 0.0 < self.leg_fold_range_deg <= 90.0:
            raise ModelError(f'leg_fold_range_deg = {self.leg_fold_range_deg!r}: must lie in '
                             '(0, 90] deg')
        if self.leg_model == 'rigid':
            defaults = {f.name: f.default for f in fields(self)}
            for name in HINGE_PARAMS:
                if getattr(self, name) != defaults[name]:
                    raise ModelError(f'{name} = {getattr(self, name)!r} has no effect with '
                                     "leg_model = 'rigid' (a rigid leg has no hinge)")

    def _check_solver(self):
        if self.solver_cone not in CONES:
            raise ModelError(f'solver_cone = {self.solver_cone!r}: must be one of '
                             + ', '.join(CONES))
        if not (math.isfinite(self.solver_impratio) and self.solver_impratio >= 1.0):
            raise ModelError(f'solver_impratio = {self.solver_impratio!r}: must be >= 1')
        noslip = self.solver_noslip_iterations
        if isinstance(noslip, bool) or int(noslip) != noslip or not 0 <= noslip <= 1000:
            raise ModelError(f'solver_noslip_iterations = {noslip!r}: must be an integer in '
                             '[0, 1000]')
        if not (math.isfinite(self.contact_timeconst)
                and self.contact_timeconst >= 2 * self.timestep):
            raise ModelError(f'contact_timeconst = {self.contact_timeconst!r} s: must be >= 2 '
                             f'x timestep ({2 * self.timestep} s; MuJoCo would clamp it)')
        if not (math.isfinite(self.contact_dampratio) and self.contact_dampratio > 0):
            raise ModelError(f'contact_dampratio = {self.contact_dampratio!r}: must be '
                             'positive and finite')

    @property
    def num_joints(self) -> int:
        """Return the number of two-DoF joints."""
        return self.num_modules - 1

    @property
    def rigid_length(self) -> float:
        """Return the module's own length, case and legged section [m]."""
        return self.module_length + self.legged_section_length

    def body_length(self, joint_length: float) -> float:
        """Head front face to tail rear face [m] with every joint straight at ``l``."""
        return (self.num_modules * self.rigid_length
                + self.num_joints * (self.geometry_d + joint_length))

    def leg_points(self, side: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        (root, knee, tip centre) of a leg in its module's frame; side +1 left, -1 right.

        A segment leaves outward by its outward angle and toward the tail by its rake (both
        from vertical); the lower segment's angles add to the upper one's. At rest (hinge at
        its stop) for ``leg_model = 'one_way'``.
        """
        radius = self.module_diameter / 2
        root_angle = math.radians(self.leg_root_angle_deg)
        x = -self.module_length - self.legged_section_length / 2
        root = np.array([x, side * radius * math.sin(root_angle),
                         -radius * math.cos(root_angle)])
        upper = math.radians(self.leg_upper_splay_deg)
        lower = upper + math.radians(self.leg_lower_tilt_deg)
        rake_upper = math.radians(self.leg_upper_rake_deg)
        rake_lower = rake_upper + math.radians(self.leg_lower_rake_deg)
        knee = root + self.leg_upper_length * _segment(side, upper, rake_upper)
        tip = knee + self.leg_lower_length * _segment(side, lower, rake_lower)
        return root, knee, tip

    @property
    def axis_height(self) -> float:
        """Height of the module axis above flat ground when standing on the tips [m]."""
        return -float(self.leg_points(1.0)[2][2]) + self.tip_radius

    @property
    def robot_height(self) -> float:
        """Ground to the top of the case when standing [m]."""
        return self.axis_height + self.module_diameter / 2

    def describe(self) -> List[Tuple[str, object, str, str]]:
        """(name, value, unit, source) of every parameter, for docs/twin_model.md and results."""
        return [(f.name, getattr(self, f.name), f.metadata['unit'], f.metadata['source'])
                for f in fields(self)]


@dataclass(frozen=True)
class TerrainParams:
    """Ground the twin walks on. Distances are from the end of the robot facing it."""

    kind: str = _spec('flat', 'one of flat, step, rugose')
    side: str = _spec('head', "which end faces the step and the rugose field: 'head' "
                      "(ahead of it) or 'tail' (behind the tail, at l = 15 mm)")
    step_height: float = _spec(0.10, 'paper: 10-15 cm steps', 'm')
    step_distance: float = _spec(0.10, 'assumed: step this far ahead of the head', 'm')
    step_depth: float = _spec(1.0, 'assumed: length of the top surface', 'm')
    rugose_length: float = _spec(0.6, 'assumed: length of the rugose field on top of the step '
                                 '(paper: the edge of the rugose terrain is the step)', 'm')
    rugose_block: float = _spec(0.05, 'assumed: block side', 'm')
    rugose_height_fraction: float = _spec(0.6, 'paper (after Chong et al. 2023): mean '
                                          'height difference / robot height')
    width: float = _spec(0.6, 'assumed: width of the step and the rugose field', 'm')
    friction: float = _spec(0.3, 'assumed: ground (the higher geom friction wins)')
    seed: int = _spec(0, 'rugose block heights')

    def __post_init__(self):
        if self.kind not in TERRAINS:
            raise ModelError(f'world = {self.kind!r}: must be one of ' + ', '.join(TERRAINS))
        if self.side not in SIDES:
            raise ModelError(f'terrain side = {self.side!r}: must be one of '
                             + ', '.join(SIDES))
        for name in ('step_depth', 'rugose_length', 'rugose_block', 'width', 'friction'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ModelError(f'{name} = {value!r}: must be positive and finite')
        for name in ('step_height', 'step_distance', 'rugose_height_fraction'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ModelError(f'{name} = {value!r}: must be >= 0 and finite')

    @property
    def step_along(self) -> float:
        """Return the distance from the facing end to the step's face [m] (inf: flat)."""
        if self.kind == 'flat':
            return math.inf
        return self.step_distance

    def placement(self, robot: 'RobotParams') -> Tuple[float, float]:
        """Return (x of the facing end, direction +1 / -1) of the terrain features."""
        if self.side == 'head':
            return 0.0, 1.0
        return -robot.body_length(0.015), -1.0

    def step_face_x(self, robot: 'RobotParams') -> float:
        """Return the world x of the step's face [m]."""
        origin, direction = self.placement(robot)
        return origin + direction * self.step_along


def rugose_heights(terrain: TerrainParams, robot_height: float) -> np.ndarray:
    """
    Block heights [m] (rows along x, columns along y), seeded.

    Uniform random heights, scaled so that the mean absolute height difference between
    neighbouring blocks (along x and y) is ``rugose_height_fraction`` x ``robot_height``.
    """
    rows = max(1, int(round(terrain.rugose_length / terrain.rugose_block)))
    cols = max(1, int(round(terrain.width / terrain.rugose_block)))
    rng = np.random.default_rng(terrain.seed)
    raw = rng.uniform(0.0, 1.0, size=(rows, cols))
    diffs = np.concatenate([np.abs(np.diff(raw, axis=0)).ravel(),
                            np.abs(np.diff(raw, axis=1)).ravel()])
    target = terrain.rugose_height_fraction * robot_height
    if diffs.size == 0 or diffs.mean() == 0.0 or target == 0.0:
        return np.zeros_like(raw)
    return raw * (target / diffs.mean())


def mean_neighbour_difference(heights: np.ndarray) -> float:
    """Return the mean absolute height difference between neighbouring blocks [m]."""
    diffs = np.concatenate([np.abs(np.diff(heights, axis=0)).ravel(),
                            np.abs(np.diff(heights, axis=1)).ravel()])
    return float(diffs.mean()) if diffs.size else 0.0


def _segment(side: float, outward: float, rake: float) -> np.ndarray:
    """Return the unit vector of a leg segment: down, ``outward`` and ``rake`` [rad] from it."""
    if rake == 0.0:  # exactly the rigid leg of before (no rounding in x)
        return np.array([0.0, side * math.sin(outward), -math.cos(outward)])
    return np.array([-math.sin(rake), side * math.cos(rake) * math.sin(outward),
                     -math.cos(rake) * math.cos(outward)])


def _vec(values) -> str:
    return ' '.join(f'{float(v):.9g}' for v in values)


def module_name(index: int) -> str:
    """Return the body name of module ``index`` (1 = head)."""
    return f'module{index}'


def tendon_name(joint: int, side: str) -> str:
    """Return the cord name of joint ``joint``: the names cable_kinematics uses."""
    return f'joint{joint}_{side}'


def build_mjcf(robot: RobotParams, terrain: TerrainParams) -> str:
    """Return the MJCF text of the robot on the terrain."""
    root = ET.Element('mujoco', model='periwave_twin')
    ET.SubElement(root, 'compiler', angle='radian', autolimits='true')
    ET.SubElement(root, 'option', timestep=f'{robot.timestep:.9g}', integrator='implicitfast',
                  cone=robot.solver_cone, impratio=f'{robot.solver_impratio:.9g}',
                  noslip_iterations=str(int(robot.solver_noslip_iterations)))
    visual = ET.SubElement(root, 'visual')
    ET.SubElement(visual, 'global', offwidth='1280', offheight='720')
    default = ET.SubElement(root, 'default')
    # robot geoms (contype 2) touch the ground (conaffinity 2) but never each other
    ET.SubElement(default, 'geom', contype='2', conaffinity='1', condim='3',
                  friction=f'{robot.body_friction:.9g} 0.005 0.0001',
                  solref=_vec((robot.contact_timeconst, robot.contact_dampratio)))
    world = ET.SubElement(root, 'worldbody')
    ET.SubElement(world, 'light', pos='0 0 2', dir='0 0 -1', directional='true')
    _add_terrain(world, terrain, robot)
    _add_robot(world, robot)
    tendon = ET.SubElement(root, 'tendon')
    actuator = ET.SubElement(root, 'actuator')
    force_max = robot.stall_torque / robot.pulley_radius
    for joint in range(1, robot.num_joints + 1):
        for side in CORD_SIDES:
            name = tendon_name(joint, side)
            spatial = ET.SubElement(tendon, 'spatial', name=name, width='0.0015',
                                    rgba='0.9 0.3 0.2 1')
            ET.SubElement(spatial, 'site', site=f'm{joint}_rear_{side}')
            ET.SubElement(spatial, 'site', site=f'm{joint + 1}_front_{side}')
            # the spool: a position servo on the cord length whose force may only pull
            ET.SubElement(actuator, 'position', name=name, tendon=name,
                          kp=f'{robot.cord_stiffness:.9g}',
                          forcerange=f'{-force_max:.9g} 0')
    if robot.leg_model == 'one_way':
        # the stop that holds a leg against backward drag: a pure stiffness that only pushes
        # the leg back (forward) while it is behind its stop (fold < 0); zero once it folds
        for index in range(1, robot.num_modules + 1):
            for side_name in ('left', 'right'):
                prefix = f'{module_name(index)}_{side_name}'
                ET.SubElement(actuator, 'general', name=f'{prefix}_hold', joint=f'{prefix}_fold',
                              gainprm='0', biastype='affine',
                              biasprm=f'0 {-robot.leg_hold_stiffness:.9g} 0',
                              forcerange=f'0 {HOLD_FORCE_MAX:.9g}')
    return ET.tostring(root, encoding='unicode')


def _add_terrain(world: ET.Element, terrain: TerrainParams, robot: RobotParams) -> None:
    ground = {'contype': '1', 'conaffinity': '2',
              'friction': f'{terrain.friction:.9g} 0.005 0.0001', 'rgba': '0.55 0.55 0.5 1'}
    ET.SubElement(world, 'geom', name='floor', type='plane', size='5 5 0.1', **ground)
    origin, direction = terrain.placement(robot)
    h = terrain.step_height
    depth = terrain.step_depth + (terrain.rugose_length if terrain.kind == 'rugose' else 0.0)
    if terrain.kind in ('step', 'rugose') and h > 0:
        along = terrain.step_along + depth / 2
        centre = (origin + direction * along, 0.0, h / 2)
        ET.SubElement(world, 'geom', name='step', type='box', pos=_vec(centre),
                      size=_vec((depth / 2, terrain.width / 2, h / 2)), **ground)
    if terrain.kind == 'rugose':
        # the rugose field lies on top of the step: its edge is the step (paper, Fig. 6B)
        heights = rugose_heights(terrain, robot.robot_height)
        size = terrain.rugose_block
        for i, row in enumerate(heights):
            for j, height in enumerate(row):
                if height <= 1e-6:
                    continue
                along = terrain.step_along + (i + 0.5) * size
                centre = (origin + direction * along, -terrain.width / 2 + (j + 0.5) * size,
                          h + height / 2)
                ET.SubElement(world, 'geom', name=f'block_{i}_{j}', type='box',
                              pos=_vec(centre), size=_vec((size / 2, size / 2, height / 2)),
                              **ground)


def _add_robot(world: ET.Element, robot: RobotParams) -> None:
    radius = robot.module_diameter / 2
    length = robot.module_length
    rigid = robot.rigid_length
    section = robot.legged_section_length
    lc = robot.geometry_l_c
    parent = world
    for index in range(1, robot.num_modules + 1):
        if index == 1:
            body = ET.SubElement(parent, 'body', name=module_name(1), pos='0 0 0.2')
            ET.SubElement(body, 'freejoint', name='root')
        else:
            hinge_x = -rigid - robot.geometry_d
            body = ET.SubElement(parent, 'body', name=module_name(index),
                                 pos=_vec((hinge_x, 0, 0)))
            joint = index - 1
            span = math.radians(robot.pitch_range_deg)
            # order matters: the hinge turns the frame, then the slide runs along it
            ET.SubElement(body, 'joint', name=f'joint{joint}_pitch', type='hinge',
                          axis='0 1 0', range=_vec((-span, span)),
                          stiffness=f'{robot.pitch_stiffness:.9g}',
                          damping=f'{robot.joint_damping_pitch:.9g}')
            ET.SubElement(body, 'joint', name=f'joint{joint}_length', type='slide',
                          axis='-1 0 0', range=_vec(robot.slide_range),
                          stiffness=f'{robot.slide_stiffness:.9g}',
                          springref=f'{robot.slide_free_length:.9g}',
                          damping=f'{robot.joint_damping_slide:.9g}')
        ET.SubElement(body, 'geom', name=f'{module_name(index)}_case', type='cylinder',
                      size=_vec((radius, length / 2)), pos=_vec((-length / 2, 0, 0)),
                      zaxis='1 0 0', mass=f'{robot.module_mass:.9g}',
                      rgba='0.85 0.85 0.9 1')
        ET.SubElement(body, 'geom', name=f'{module_name(index)}_legged', type='cylinder',
                      size=_vec((0.8 * radius, section / 2)),
                      pos=_vec((-length - section / 2, 0, 0)), zaxis='1 0 0', mass='0.005',
                      rgba='0.6 0.6 0.65 1')
        ET.SubElement(body, 'site', name=f'{module_name(index)}_centre',
                      pos=_vec((-rigid / 2, 0, 0)), size='0.004')
        for side, z in (('upper', lc), ('lower', -lc)):
            ET.SubElement(body, 'site', name=f'm{index}_front_{side}', pos=_vec((0, 0, z)),
                          size='0.003')
            ET.SubElement(body, 'site', name=f'm{index}_rear_{side}',
                          pos=_vec((-rigid, 0, z)), size='0.003')
        for side_name, side in (('left', 1.0), ('right', -1.0)):
            leg_root, knee, tip = robot.leg_points(side)
            prefix = f'{module_name(index)}_{side_name}'
            leg = body
            if robot.leg_model == 'one_way':
                leg = _leg_hinge(body, robot, prefix, leg_root, knee, tip)
                leg_root, knee, tip = leg_root - leg_root, knee - leg_root, tip - leg_root
            _add_leg_geoms(leg, robot, prefix, leg_root, knee, tip)
        parent = body


def _leg_hinge(body: ET.Element, robot: RobotParams, prefix: str, leg_root, knee, tip):
    """
    Add the one-way leg's body and hinge at the leg root; return the body.

    The hinge turns about the module's y axis; positive folds the tip backward (toward the
    tail). Its spring (``leg_fold_stiffness``, reference ``-preload / stiffness``) presses
    the leg with ``leg_fold_preload`` against its stop at 0: forward drag folds the leg once
    its moment exceeds the preload. The stop is the ``*_hold`` actuator (see build_mjcf): a
    stiffness ``leg_hold_stiffness`` that only pushes while the leg is behind it, so
    backward drag presses the leg on it and it holds.
    """
    leg = ET.SubElement(body, 'body', name=f'{prefix}_leg', pos=_vec(leg_root))
    ET.SubElement(leg, 'joint', name=f'{prefix}_fold', type='hinge', axis='0 1 0',
                  range=_vec((-math.radians(FOLD_BACK_LIMIT_DEG),
                              math.radians(robot.leg_fold_range_deg))),
                  stiffness=f'{robot.leg_fold_stiffness:.9g}',
                  springref=f'{-robot.leg_fold_preload / robot.leg_fold_stiffness:.9g}',
                  damping=f'{robot.leg_hinge_damping:.9g}',
                  armature=f'{robot.leg_hinge_armature:.9g}')
    return leg


def _add_leg_geoms(leg: ET.Element, robot: RobotParams, prefix: str, leg_root, knee, tip):
    ET.SubElement(leg, 'geom', name=f'{prefix}_upper', type='capsule',
                  fromto=_vec(np.concatenate([leg_root, knee])),
                  size=f'{robot.leg_radius:.9g}', mass=f'{robot.leg_mass / 2:.9g}',
                  rgba='0.3 0.3 0.35 1')
    ET.SubElement(leg, 'geom', name=f'{prefix}_lower', type='capsule',
                  fromto=_vec(np.concatenate([knee, tip])),
                  size=f'{robot.leg_radius:.9g}', mass=f'{robot.leg_mass / 2:.9g}',
                  rgba='0.3 0.3 0.35 1')
    ET.SubElement(leg, 'geom', name=f'{prefix}_tip', type='sphere', pos=_vec(tip),
                  size=f'{robot.tip_radius:.9g}', mass=f'{TIP_MASS:.9g}',
                  friction=f'{robot.tip_friction:.9g} 0.005 0.0001',
                  rgba='0.95 0.8 0.2 1')


def describe_terrain(terrain: TerrainParams) -> Dict[str, object]:
    """Return the terrain parameters as a flat dict (for results)."""
    return {f'terrain_{f.name}': getattr(terrain, f.name) for f in fields(terrain)}
