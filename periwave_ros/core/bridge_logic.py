"""
The dynamixel_bridge's logic without ROS, one concern per module; this module names them all.

* :mod:`bridge_params`: the parameters (described once), their cross-checks, register values;
* :mod:`motors`: motors, their frames and whole turns, what is known of each;
* :mod:`goals`: motor_goals checks and the goal slew;
* :mod:`bridge_core`: the safety state machine (:class:`BridgeCore`);
* :mod:`cycle_stats`: control-cycle statistics;
* :mod:`calibration`: the calibration file;
* :mod:`bridge_diagnostics`: what /diagnostics say.

Callers that want one import (the node, the tests, the documentation generator) use this one.
"""

from periwave_ros.core.bridge_core import (  # noqa: F401
    BridgeCore, BridgeStartupError, BridgeState, Event, MIN_MISSES, TorqueNotOn)
from periwave_ros.core.bridge_diagnostics import (  # noqa: F401
    bridge_diagnostic, DiagnosticContent, ERROR, motor_diagnostic, OK, STALE, WARN)
from periwave_ros.core.bridge_params import (  # noqa: F401
    BRIDGE_SPECS, BRIDGE_TABLE, DEFAULT_CALIBRATION_FILE, DEFAULT_LIMIT_RAD, EXPECTED_MODEL,
    NUM_MOTORS, profile_registers, SDK_BAUD_RATES, SLOW_RETURN_DELAY_S, TORQUE_POLICIES,
    watchdog_units)
from periwave_ros.core.calibration import (  # noqa: F401
    calibration_path, CALIBRATION_VERSION, CalibrationError, load_calibration, save_calibration)
from periwave_ros.core.cycle_stats import CycleStats, GoalPhase  # noqa: F401
from periwave_ros.core.goals import (  # noqa: F401
    check_goals, GoalRefused, GoalSlew, MAX_GOAL_GAP_S, MAX_SLEW_DT_S, NORMAL_SPEED_RAD_S)
from periwave_ros.core.motors import (  # noqa: F401
    Motor, motors_from_params, MotorStatus, restore_turns, startup_turn_offset)
