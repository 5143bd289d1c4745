"""
Which topics the recorder records and the player may publish, by name (no rclpy).

Documented in msg_docs/recording.md.
"""

import importlib
from typing import Iterable

#: Topic names (last name component) that this package's nodes publish; recorded by default
#: in any namespace. Documented in msg_docs/recording.md.
PACKAGE_TOPIC_NAMES = (
    'joint_targets',    # gait_generator: commanded joint pitch/length
    'gait_phase',       # gait_generator: cycle index and wave phase
    'gait_state',       # gait_generator: state (latched)
    'cable_lengths',    # cable_kinematics: commanded cord lengths
    'motor_goals',      # cable_kinematics: pulley angle goals
    'motor_states',     # dynamixel_bridge: measured pulley angles
    'joint_states',     # cable_kinematics: measured pose
    'bridge_state',     # dynamixel_bridge: state and fault reports (latched)
)

#: Nodes of this package: every topic they publish is recorded by default (so a topic added
#: to a node later is recorded without editing the list above), and their parameters are
#: snapshotted.
PACKAGE_NODE_NAMES = ('gait_generator', 'cable_kinematics', 'dynamixel_bridge',
                      'virtual_servos', 'twin', 'robot_markers', 'trial_runner')

#: Nodes whose parameters are snapshotted by default (the recorder adds its own).
DEFAULT_PARAMETER_NODES = PACKAGE_NODE_NAMES + ('bag_player',)

#: Always recorded when present.
ALWAYS_RECORDED = ('/parameter_events', '/diagnostics')

#: Never recorded by default (ask for them explicitly in ``topics``).
NOT_RECORDED_BY_DEFAULT = ('/rosout', '/clock')

#: Topics that move motors; the player refuses them unless told otherwise.
MOTOR_TOPIC_NAMES = ('joint_targets', 'motor_goals')

DEFAULT_MOCAP_TOPIC = '/mocap/pose'

#: Where the player publishes what a live node of ours would act on: a prefix none listens to.
DEFAULT_REPLAY_PREFIX = '/replay'

#: Nodes of this package that act on what they subscribe to (pause a gait, compute goals, drive
#: motors, judge a trial); a replay must not reach them. Viewers (robot_markers) and the
#: recorder are not among them. Matched by plain name, also with a suffix (``<name>_intake``).
ACTING_NODE_NAMES = ('dynamixel_bridge', 'cable_kinematics', 'gait_generator', 'trial_runner',
                     'bringup')

#: ``prefix_topics`` of the player: what goes under ``topic_prefix``.
PREFIX_ACTED_ON = 'acted_on'   # only the topics a live acting node subscribes to
PREFIX_ALL = 'all'             # every played topic
PREFIX_CHOICES = (PREFIX_ACTED_ON, PREFIX_ALL)

#: rmw's name for a node whose name is not discovered yet
UNKNOWN_NODE_NAME = '_NODE_NAME_UNKNOWN_'


def is_acting_node(name: str) -> bool:
    """Return True for a node (plain name) that acts on what it hears, or an undiscovered one."""
    if name.startswith(UNKNOWN_NODE_NAME):
        return True  # cannot tell yet: treated as one that acts
    return any(name == acting or name.startswith(acting + '_') for acting in ACTING_NODE_NAMES)


def is_live_source(name: str) -> bool:
    """Return True for a node of the package (or an undiscovered one) publishing live data."""
    return is_acting_node(name) or any(
        name == ours or name.startswith(ours + '_') for ours in PACKAGE_NODE_NAMES)


def last_name(topic: str) -> str:
    """Return the last component of a topic name: ``/robot/joint_targets`` → ``joint_targets``."""
    return topic.rstrip('/').rsplit('/', 1)[-1]


def is_motor_topic(topic: str) -> bool:
    """Return True for a topic whose messages drive motors (``joint_targets``, ``motor_goals``)."""
    return last_name(topic) in MOTOR_TOPIC_NAMES


def acted_on_by_live_nodes(topic: str, *, mocap_topic: str = DEFAULT_MOCAP_TOPIC) -> bool:
    """
    Return True for a topic that a running stack reads and acts on (besides the motor topics).

    ``bridge_state`` pauses the gait, ``motor_states`` feed the kinematics, ``joint_states``,
    ``gait_state`` and the pose feed trial tools; ``/parameter_events``, ``/diagnostics`` and
    ``/clock`` are read by ROS tools and by nodes using sim time.
    """
    return (last_name(topic) in PACKAGE_TOPIC_NAMES or topic in ALWAYS_RECORDED
            or topic in ('/clock', mocap_topic))


def replay_name(topic: str, prefix: str) -> str:
    """Return the name a replayed topic is published under: ``/replay`` + ``/motor_states``."""
    return prefix + topic if prefix else topic


def check_topic_prefix(prefix: str) -> str:
    """Return '' if ``prefix`` is usable as a topic prefix, otherwise why not."""
    if prefix == '':
        return ''
    if not prefix.startswith('/') or prefix.endswith('/') or '//' in prefix:
        return 'must be empty or start with / and not end with /, like /replay'
    for part in prefix[1:].split('/'):
        if (not part[0].isalpha() and part[0] != '_') or not all(
                c.isalnum() or c == '_' for c in part):
            return f'{part!r} is not a valid topic name component'
    return ''


def is_hidden(topic: str) -> bool:
    """Return True for hidden topics (a name component starting with ``_``), as ROS 2 does."""
    return any(part.startswith('_') for part in topic.split('/') if part)


def is_default_topic(topic: str, publisher_nodes: Iterable[str], *,
                     mocap_topic: str = DEFAULT_MOCAP_TOPIC) -> bool:
    """
    Decide whether ``topic`` is recorded when no topic list is given.

    ``publisher_nodes`` are the (plain) names of the nodes publishing it.
    """
    if topic in ALWAYS_RECORDED or topic == mocap_topic:
        return True
    if topic in NOT_RECORDED_BY_DEFAULT or is_hidden(topic):
        return False
    if last_name(topic) in PACKAGE_TOPIC_NAMES:
        return True
    return any(name in PACKAGE_NODE_NAMES for name in publisher_nodes)


def node_matches(fully_qualified_name: str, wanted: Iterable[str]) -> bool:
    """Match a node against a list of names: ``/ns/name`` exactly, a bare ``name`` anywhere."""
    plain = fully_qualified_name.rsplit('/', 1)[-1]
    for entry in wanted:
        if entry.startswith('/'):
            if entry == fully_qualified_name:
                return True
        elif entry == plain:
            return True
    return False


def fully_qualified(namespace: str, name: str) -> str:
    """Join a node namespace and name the way ROS prints them (``/`` + ``talker``)."""
    return namespace.rstrip('/') + '/' + name


def import_message(type_name: str):
    """Import a message class from ``pkg/msg/Type``; raise ImportError naming the type."""
    parts = type_name.split('/')
    if len(parts) != 3:
        raise ImportError(f'{type_name!r} is not a pkg/msg/Type name')
    package, namespace, name = parts
    try:
        return getattr(importlib.import_module(f'{package}.{namespace}'), name)
    except (ImportError, AttributeError) as error:
        raise ImportError(f'message type {type_name} is not installed ({error})') from None
