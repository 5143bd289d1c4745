"""
gait_generator: publishes the vertical + peristaltic wave as joint targets.

Topics: ``joint_targets`` (sensor_msgs/JointState), ``gait_phase`` (sensor_msgs/JointState:
wave phase, cycle index, envelope, and the durations of the ramp and slew in use),
``gait_state`` (std_msgs/String, latched).
Services: ``~/start``, ``~/stop``, ``~/pause`` (std_srvs/Trigger). Subscribes ``bridge_state``
and ``motor_states``: it pauses the gait (the commanded pose holds) when the bridge faults or
falls silent, and refuses ``~/start`` until the bridge follows again. It refuses to start
beside a node of its own name, and pauses while ``joint_targets`` has a second publisher.
Parameters: see docs/parameters.md or ``periwave_ros.core.config.GAIT_SPECS``. All wave
logic lives in ``periwave_ros.core.gait``. A live change is slewed slower, and a start or
stop ramp stretched, when the wave needs it (``periwave_ros.core.feasibility.Adapter``); each
is logged once.
"""

import math
import os
import sys
import time
from typing import Optional

from periwave_ros.core import config
from periwave_ros.core.feasibility import RAMP_LONGEST_S, SLEW_LONGEST_S
from periwave_ros.core.gait import GaitGenerator, SlewLimits, SlewPlan
from periwave_ros.core.kinematics import pose_names
from periwave_ros.core.params import ParamError
from periwave_ros.qos import LATCHED
from periwave_ros.ros_graph import node_names, UNKNOWN_NAME
from periwave_ros.ros_main import run_node
from periwave_ros.ros_params import NodeParameters
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

# the first three are read by position (bringup) and by name (analysis): new ones go after them
PHASE_NAMES = ['wave_phase', 'cycle_index', 'envelope', 'ramp_duration', 'slew_duration',
               'slew_fraction']
# how each slewing parameter is named and shown in the log: (snapshot name, unit, factor)
SLEW_SHOWN = (('a_vert', 'a_vert_deg', 'deg/s', 180.0 / math.pi),
              ('delta_l', 'delta_l', 'mm/s', 1000.0), ('phi', 'phi', 'rad/s', 1.0),
              ('k', 'k', '1/s', 1.0), ('l_ext', 'l_ext', 'mm/s', 1000.0),
              ('frequency', 'frequency', 'Hz/s', 1.0))
# bridge states in which the servos do not follow the command (msg_docs/bridge_state.md):
# not up yet (starting), torque off (ready), or holding after a fault, an e-stop or a lost port
BRIDGE_FAULT_STATES = ('starting', 'ready', 'fault', 'estop', 'port_lost')
# the states in which the servos follow joint_targets: ~/start is refused in any other
BRIDGE_FOLLOWING_STATES = ('holding', 'running')
BRIDGE_REMEDY = {
    'starting': 'wait for it to come up, then turn torque on (/dynamixel_bridge/enable_torque)',
    'ready': 'turn torque on first (/dynamixel_bridge/enable_torque)',
    'fault': 'clear the fault (/dynamixel_bridge/reboot_faulted), then turn torque on',
    'estop': 'turn torque on again (/dynamixel_bridge/enable_torque)',
    'port_lost': 'wait for the port to come back, then turn torque on',
}
# how much longer the start-up check waits for the name of a joint_targets publisher it found
NAME_DISCOVERY_S = 1.0


class DuplicateNodeError(RuntimeError):
    """Another node of the same name is already in the domain: this one does not start."""


class GaitGeneratorNode(Node):
    """Drives a pure GaitGenerator from a timer and the parameter services."""

    def __init__(self, **kwargs):
        super().__init__('gait_generator', **kwargs)
        self._params = NodeParameters(self, config.GAIT_TABLE, on_applied=self._on_params)
        self._refuse_a_second_gait()
        self._params.extra_check = self._check_transition
        p = self._params.values
        self._gen = GaitGenerator(
            target=config.wave_params(p), limits=config.slew_limits(p), ramp_time=p.ramp_time,
            cycles=p.cycles, apply_at_cycle_boundary=p.apply_at_cycle_boundary,
            adapt=config.adapter(p))
        self._logged_slew: Optional[SlewPlan] = None  # the adaptations already logged
        self._logged_ramp = (None, None)
        pitch_names, length_names = pose_names(p.num_joints)
        self._names = pitch_names + length_names  # head first, pitches then lengths
        self._targets_pub = self.create_publisher(JointState, 'joint_targets', 10)
        self._phase_pub = self.create_publisher(JointState, 'gait_phase', 10)
        self._state_pub = self.create_publisher(String, 'gait_state', LATCHED)
        self.create_service(Trigger, '~/start', self._on_start)
        self.create_service(Trigger, '~/stop', self._on_stop)
        self.create_service(Trigger, '~/pause', self._on_pause)
        self.create_subscription(String, 'bridge_state', self._on_bridge_state, LATCHED)
        # motor_states only tells that the bridge is alive: taken raw, never deserialized
        self.create_subscription(JointState, 'motor_states', self._on_motor_states, 10,
                                 raw=True)
        self._bridge_state: Optional[str] = None  # None: no bridge heard yet
        self._bridge_heard = None                  # when it was last heard (node clock)
        self._bridge_silent = False
        self._bridge_back_since = None             # speaking again since, after a silence
        self._conflict: Optional[str] = None       # a second joint_targets publisher
        self._last_time = None
        self._state_text = None
        self._timer = self.create_timer(1.0 / p.publish_rate, self._tick)
        if p.autostart:
            self._gen.start()
        self._publish_state()
        self.get_logger().info(
            f'gait_generator up: {p.num_joints} joints at {p.publish_rate:g} Hz, '
            f'{"walking" if p.autostart else "holding the neutral pose (call ~/start)"}')

    def _refuse_a_second_gait(self) -> None:
        """
        Raise DuplicateNodeError if a node of this name, or a joint_targets publisher, is up.

        Runs before this node has publishers. Discovery takes time (0.05 to over 1 s on a
        loaded machine), so it looks for ``duplicate_check_time``; a gait found later still
        shows as a second publisher of joint_targets, which pauses every gait.
        """
        if self._params.values.duplicate_check_time <= 0.0:
            return
        me = (self.get_name(), self.get_namespace())
        deadline = time.monotonic() + self._params.values.duplicate_check_time
        while True:
            namesakes = self.get_node_names_and_namespaces().count(me) - 1
            publishers = self.get_publishers_info_by_topic('joint_targets')
            if namesakes or time.monotonic() >= deadline:
                break
            if publishers:  # a publisher's node name is discovered a little after it
                if UNKNOWN_NAME not in node_names(publishers):
                    break
                deadline = min(deadline, time.monotonic() + NAME_DISCOVERY_S)
            time.sleep(0.02)
        if not (namesakes or publishers):
            return
        domain = os.environ.get('ROS_DOMAIN_ID', '0')
        found = (f'another node named {self.get_fully_qualified_name()} is already running'
                 if namesakes else
                 f'joint_targets is already published by {node_names(publishers)}')
        self.destroy_node()
        raise DuplicateNodeError(
            f'{found} in ROS_DOMAIN_ID {domain}: a second gait would drive the same motors; '
            'stop that one, or start this one in another domain or namespace')

    # -- parameters ------------------------------------------------------------------------
    def _check_transition(self, candidate) -> None:
        """
        Refuse a change whose way from the wave now played breaks a bound at any speed.

        The end is checked by the table (a wave that breaks a bound, or needs a ramp longer
        than ramp_time may be, is refused there). On the way, the generator slows the slew
        until every pulley keeps within its bound, and the slew waits while a ramp is under
        way (the ramp is as long as the wave then played needs). What is left to refuse: a
        pose out of bounds on the way, a wave on the way too fast by itself or too close to
        the bound for a ramp, a slew that would last longer than ``SLEW_LONGEST_S``. At rest
        nothing is played: ``~/start`` ramps the asked-for wave in directly.
        """
        if self._gen.at_rest:
            return
        plan = config.adapter(candidate).plan(self._gen.effective, config.wave_params(candidate),
                                              config.slew_limits(candidate))
        if plan.violations:
            raise ParamError('the slew', 'from the wave now played to the one asked for',
                             f'would break a bound on the way: {plan.violations[0]}')
        if plan.ramp_too_long:
            raise ParamError('the slew', 'from the wave now played to the one asked for',
                             f'passes a wave too close to max_pulley_speed = '
                             f'{candidate.max_pulley_speed:.4g} rad/s: a stop there would '
                             f'need a ramp over {RAMP_LONGEST_S:g} s')
        if plan.too_long:
            raise ParamError('the slew', 'from the wave now played to the one asked for',
                             f'would have to last {plan.slew.duration:.4g} s to keep every '
                             f'pulley within max_pulley_speed = '
                             f'{candidate.max_pulley_speed:.4g} rad/s, longer than '
                             f'{SLEW_LONGEST_S:g} s; ask for a nearer wave first')
        # the ramp of the wave asked for, worked out now rather than when a stop comes
        config.adapter(candidate).ramp(config.wave_params(candidate), candidate.ramp_time)

    def _on_params(self, old, new, changed) -> None:
        gen = self._gen
        gen.limits = config.slew_limits(new)
        gen.ramp_time = new.ramp_time
        gen.cycles = new.cycles
        gen.apply_at_cycle_boundary = new.apply_at_cycle_boundary
        gen.set_target(config.wave_params(new))
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{name}: {old[name]!r} -> {new[name]!r}' for name in sorted(changed)))
        self._log_adaptations()

    def _log_adaptations(self) -> None:
        """Log, once each, a slew slowed and a ramp stretched beyond ramp_time."""
        gen, bound = self._gen, self._params.values.max_pulley_speed
        plan = gen.slew
        if plan is not None and plan is not self._logged_slew and plan.fraction < 1.0:
            self.get_logger().info(
                f'live change slowed to keep every pulley within max_pulley_speed = '
                f'{bound:.4g} rad/s: the slew takes {plan.duration:.3g} s instead of '
                f'{plan.fastest:.3g} s, at {100.0 * plan.fraction:.3g} % of the rate limits '
                f'({slew_rates_text(plan.rates, gen.effective, gen.target)})')
        self._logged_slew = plan
        state = gen.state
        ramp = (state.ramp_duration, state.running)
        if (state.ramp_duration > gen.ramp_time and gen.ramping
                and ramp != self._logged_ramp):
            self.get_logger().info(
                f'{"ramping in" if state.running else "ramping out"} over '
                f'{state.ramp_duration:.3g} s, longer than ramp_time = {gen.ramp_time:g} s: '
                f'this wave needs it to keep every pulley within max_pulley_speed = '
                f'{bound:.4g} rad/s')
            self._logged_ramp = ramp
        elif not gen.ramping:
            self._logged_ramp = (None, None)

    # -- services --------------------------------------------------------------------------
    def _on_start(self, request, response):
        refusal = self._start_refusal()
        if refusal is not None:
            response.success = False
            response.message = f'refused: {refusal}'
            self.get_logger().warning(f'~/start {response.message}')
            return response
        was_paused = self._gen.state.paused
        response.success = self._gen.start()
        response.message = ('resuming the paused wave' if was_paused
                            else 'ramping in' if response.success else 'already running')
        if response.success and not was_paused:
            response.message += f' over {self._gen.state.ramp_duration:.3g} s'
        self.get_logger().info(f'~/start: {response.message}')
        self._log_adaptations()
        self._publish_state()
        return response

    def _start_refusal(self) -> Optional[str]:
        """Say why the wave may not (re)start now, or None: servos following, no conflict."""
        if self._conflict is not None:
            return self._conflict
        if not self._params.values.pause_on_bridge_fault or self._bridge_heard is None:
            return None  # the bridge is ignored, or there is none (the gait on its own)
        if self._bridge_silent:
            return (f'the bridge is silent (no bridge_state or motor_states for more than '
                    f'bridge_timeout = {self._params.values.bridge_timeout:g} s, last state '
                    f'{self._bridge_state!r}); start a bridge and turn torque on first')
        if self._bridge_state is not None and self._bridge_state not in BRIDGE_FOLLOWING_STATES:
            remedy = BRIDGE_REMEDY.get(self._bridge_state, 'wait for holding or running')
            return (f'bridge_state is {self._bridge_state!r}: the servos do not follow the '
                    f'command; {remedy}')
        return None

    def _on_pause(self, request, response):
        response.success = self._gen.pause()
        response.message = ('paused: the pose holds; ~/start resumes, ~/stop ramps out'
                            if response.success else 'nothing to pause (at rest or paused)')
        self.get_logger().info(f'~/pause: {response.message}')
        self._publish_state()
        return response

    def _on_bridge_state(self, msg: String) -> None:
        self._bridge_state = msg.data  # the bare state name (msg_docs/bridge_state.md)
        self._heard_the_bridge()
        if self._bridge_state in BRIDGE_FAULT_STATES:
            self._pause_for(f'bridge_state is {msg.data!r}')

    def _on_motor_states(self, _raw: bytes) -> None:
        self._heard_the_bridge()

    def _heard_the_bridge(self) -> None:
        """
        Note that the bridge spoke.

        After a silence it counts as back once it has kept speaking for bridge_timeout: a dead
        bridge's last messages, taken late from the queue by a busy executor, do not bring it
        back.
        """
        now = self.get_clock().now()
        if self._bridge_silent:
            timeout = self._params.values.bridge_timeout
            if (self._bridge_back_since is None or self._bridge_heard is None
                    or (now - self._bridge_heard).nanoseconds * 1e-9 > timeout):
                self._bridge_back_since = now
            elif (now - self._bridge_back_since).nanoseconds * 1e-9 >= timeout:
                self._bridge_silent = False
                self._bridge_back_since = None
                self.get_logger().info(f'the bridge is heard again (bridge_state '
                                       f'{self._bridge_state!r})')
        self._bridge_heard = now

    def _pause_for(self, why: str) -> None:
        """Pause the gait because of the bridge (if pause_on_bridge_fault), and say so."""
        if self._params.values.pause_on_bridge_fault and self._gen.pause():
            self.get_logger().warning(
                f'{why}: gait paused, the commanded pose holds (once the bridge follows '
                'again, ~/start resumes; ~/stop ramps out)')
            self._publish_state()

    def _watch(self, now) -> None:
        """Pause on a silent bridge or on a second publisher of joint_targets."""
        timeout = self._params.values.bridge_timeout
        if (self._bridge_heard is not None and timeout > 0.0 and not self._bridge_silent
                and (now - self._bridge_heard).nanoseconds * 1e-9 > timeout):
            self._bridge_silent = True
            self._pause_for(f'no bridge_state or motor_states for {timeout:g} s '
                            '(bridge_timeout): the bridge is gone or stalled')
        publishers = self.count_publishers('joint_targets')
        if publishers > 1 and self._conflict is None:
            others = node_names(self.get_publishers_info_by_topic('joint_targets'))
            self._conflict = (f'joint_targets has {publishers} publishers ({others}): a '
                              'second gait drives the same motors; stop the other one')
            self.get_logger().error(self._conflict)
            if self._gen.pause():
                self.get_logger().error('gait paused, the commanded pose holds')
                self._publish_state()
        elif publishers <= 1 and self._conflict is not None:
            self._conflict = None
            self.get_logger().info('joint_targets has one publisher again: ~/start resumes')

    def _on_stop(self, request, response):
        response.success = self._gen.stop()
        response.message = (f'ramping out to the neutral pose over '
                            f'{self._gen.state.ramp_duration:.3g} s' if response.success
                            else 'already stopping or stopped')
        self.get_logger().info(f'~/stop: {response.message}')
        self._log_adaptations()
        self._publish_state()
        return response

    # -- the loop ----------------------------------------------------------------------------
    def _tick(self) -> None:
        now = self.get_clock().now()
        self._watch(now)
        dt = 0.0 if self._last_time is None else (now - self._last_time).nanoseconds * 1e-9
        self._last_time = now
        sample = self._gen.step(max(dt, 0.0))
        stamp = now.to_msg()
        msg = JointState()
        msg.header.stamp = stamp
        msg.name = self._names
        msg.position = sample.alpha.tolist() + sample.length.tolist()
        msg.velocity = sample.alpha_dot.tolist() + sample.length_dot.tolist()
        self._targets_pub.publish(msg)
        state = self._gen.state
        phase = JointState()
        phase.header.stamp = stamp
        phase.name = PHASE_NAMES
        phase.position = [math.fmod(state.theta, 2 * math.pi), float(state.cycle_index),
                          state.envelope, state.ramp_duration, state.slew_duration,
                          state.slew_fraction]
        phase.velocity = [2 * math.pi * self._gen.effective.frequency] + [0.0] * 5
        self._phase_pub.publish(phase)
        self._log_adaptations()
        self._publish_state()

    def _publish_state(self) -> None:
        state = self._gen.state
        if state.paused:
            text = 'paused'
        elif state.running:
            text = 'running' if state.envelope >= 1.0 else 'ramping_in'
        else:
            text = 'stopped' if state.envelope == 0.0 else 'ramping_out'
        if state.finished_cycles and text == 'stopped':
            text = 'finished'
        if text != self._state_text:
            self._state_text = text
            self._state_pub.publish(String(data=text))
            self.get_logger().info(f'gait state: {text} (cycle {state.cycle_index})')

    @property
    def generator(self) -> GaitGenerator:
        """Give in-process tools such as bringup the pure generator."""
        return self._gen


def slew_rates_text(rates: SlewLimits, current, target) -> str:
    """Name the rate each moving parameter slews at, for the log."""
    parts = []
    for field, name, unit, factor in SLEW_SHOWN:
        if getattr(current, field) != getattr(target, field):
            parts.append(f'{name} at {getattr(rates, field) * factor:.3g} {unit}')
    return ', '.join(parts) or 'no parameter left to move'


def main(args=None):
    """Run the gait_generator node until Ctrl-C or shutdown."""
    sys.exit(run_node(GaitGeneratorNode, args, name='gait_generator',
                      startup_errors=(DuplicateNodeError,)))


if __name__ == '__main__':
    main()
