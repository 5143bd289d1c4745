"""
The bridge's motors and their frames: configuration, whole turns, and what is known of each.

Angles are pulley angles [rad] measured from each motor's calibrated zero::

    true_ticks  = servo_ticks + turn_offset      (turn_offset: whole turns lost at a reboot)
    angle [rad] = (true_ticks - zero_offset) * 2 pi / 4096
"""

from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

from periwave_ros.core import control_table as ct
from periwave_ros.core import params as P


class Motor(NamedTuple):
    """One configured motor."""

    name: str
    dxl_id: int
    position_min: float  # rad
    position_max: float  # rad

    @property
    def label(self) -> str:
        """Return 'motor3 (ID 3)'."""
        return f'{self.name} (ID {self.dxl_id})'


def motors_from_params(values: P.ParamValues) -> Tuple[Motor, ...]:
    """Return the motors in parameter order."""
    return tuple(Motor(name, dxl_id, low, high) for name, dxl_id, low, high in zip(
        values.motor_names, values.motor_ids, values.position_min, values.position_max))


def restore_turns(servo_ticks: int, reference_ticks: float) -> int:
    """
    Return the turn offset [tick, whole turns] that puts a reading nearest a reference.

    After a reboot or power-up the servo only knows its angle within one turn; the whole turns
    are recovered from the last known position (or the calibrated zero).
    """
    turns = round((reference_ticks - servo_ticks) / ct.TICKS_PER_REV)
    return int(turns) * ct.TICKS_PER_REV


def startup_turn_offset(servo_ticks: int, zero_offset: int) -> int:
    """
    Return the turn offset at start-up.

    A reading outside the first turn proves the servo kept counting since it powered up: trust
    it. A reading within 0..4095 may be fresh from power-up: take the turn nearest the
    calibrated zero (so each pulley must be within half a turn of its zero at power-up).
    """
    if not 0 <= servo_ticks < ct.TICKS_PER_REV:
        return 0
    return restore_turns(servo_ticks, zero_offset)


@dataclass
class MotorStatus:
    """What the bridge knows about one motor."""

    motor: Motor
    zero_offset: int = 0  # tick, true frame
    turn_offset: int = 0  # tick, added to the servo reading
    servo_ticks: Optional[int] = None  # last PRESENT_POSITION
    velocity_raw: int = 0
    load_raw: int = 0
    goal_ticks: Optional[int] = None  # what the next Sync Write sends (servo frame)
    target: Optional[float] = None  # latest accepted motor_goals angle [rad], None: hold
    target_velocity: float = 0.0  # its velocity from motor_goals [rad/s] (0 if not given)
    target_stamp: float = 0.0  # header.stamp of the target [s]
    slewed_target: Optional[float] = None  # the target the last slew step went toward [rad]
    slewed_stamp: Optional[float] = None  # its stamp [s]
    slewed_velocity: float = 0.0  # its velocity [rad/s]
    written_angle: Optional[float] = None  # goal_ticks as the unrounded slewed angle [rad]
    catching_up: bool = False  # the written goal is slewing toward a goal that jumped
    # what the last slew step passed through unchanged: (target, its stamp and velocity,
    # goal_ticks, zero and turn offsets); while all are the same, the step would do it again
    passed_through: Optional[tuple] = None
    hardware_error: int = 0
    alert: bool = False
    temperature_c: Optional[int] = None
    voltage_v: Optional[float] = None
    watchdog: Optional[int] = None
    reads: int = 0
    answers: int = 0
    consecutive_misses: int = 0
    last_answer: Optional[float] = None  # monotonic time of the last reply
    lost: bool = False
    last_error: str = ''

    @property
    def true_ticks(self) -> Optional[int]:
        """Return the present position with whole turns restored (None before any reading)."""
        return None if self.servo_ticks is None else self.servo_ticks + self.turn_offset

    @property
    def angle(self) -> Optional[float]:
        """Return the present pulley angle [rad] from the calibrated zero."""
        ticks = self.true_ticks
        return None if ticks is None else ct.ticks_to_rad(ticks, self.zero_offset)

    @property
    def velocity(self) -> float:
        """Return the present velocity [rad/s]."""
        return ct.velocity_raw_to_rad_s(self.velocity_raw)

    @property
    def load_percent(self) -> float:
        """Return the present load [% of maximum torque]."""
        return ct.load_raw_to_percent(self.load_raw)

    @property
    def success_rate(self) -> float:
        """Return the fraction of Sync Reads this motor answered (1.0 before any)."""
        return self.answers / self.reads if self.reads else 1.0

    @property
    def faulted(self) -> bool:
        """Return whether this motor needs ~/reboot_faulted."""
        return self.lost or bool(self.hardware_error) or self.alert

    def angle_to_servo_ticks(self, angle: float) -> int:
        """Return the GOAL_POSITION value for an angle [rad]."""
        return ct.rad_to_ticks(angle, self.zero_offset) - self.turn_offset

    def hold_at(self, servo_ticks: int) -> None:
        """Make the goal a position (servo frame) and forget the motor_goals target."""
        self.goal_ticks = servo_ticks
        self.target = None
        self.slewed_target = self.slewed_stamp = None
        self.slewed_velocity = 0.0
        self.written_angle = None
        self.catching_up = False

    @property
    def written_goal(self) -> Optional[float]:
        """Return the goal last decided for the servo [rad] (None before any)."""
        if self.goal_ticks is None:
            return None
        if (self.written_angle is not None
                and self.angle_to_servo_ticks(self.written_angle) == self.goal_ticks):
            return self.written_angle  # unrounded: slow catch-up speeds still move
        return ct.ticks_to_rad(self.goal_ticks + self.turn_offset, self.zero_offset)
