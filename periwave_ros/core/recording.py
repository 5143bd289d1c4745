"""
Pure helpers of the bag recorder and player, gathered for the two nodes (no rclpy here).

By concern: topic selection in :mod:`periwave_ros.core.topic_selection`, the QoS model in
:mod:`periwave_ros.core.bag.qos`, log times and playback deadlines in
:mod:`periwave_ros.core.clocks`; this module adds trial metadata and the two parameter tables,
and re-exports the rest under one name (``R``) for the nodes.
"""

from typing import Dict, Iterable

from periwave_ros.core import params as P
from periwave_ros.core.bag.qos import (  # noqa: F401 - re-exported for the nodes
    adapt_offer_to_recorded_offers,
    adapt_request_to_offers,
    DURATION_INFINITE_NS,
    parse_offers,
    PLAYER_DEPTH_LATCHED,
    PLAYER_DEPTH_VOLATILE,
    QosOffer,
    request_is_compatible,
    RequestedQos,
    ROSBAG2_DEFAULT,
    serialize_offers,
)
from periwave_ros.core.clocks import PlaybackClock, ReceiveClock  # noqa: F401
from periwave_ros.core.topic_selection import (  # noqa: F401 - re-exported for the nodes
    acted_on_by_live_nodes,
    ALWAYS_RECORDED,
    check_topic_prefix,
    DEFAULT_MOCAP_TOPIC,
    DEFAULT_PARAMETER_NODES,
    DEFAULT_REPLAY_PREFIX,
    fully_qualified,
    import_message,
    is_default_topic,
    is_hidden,
    is_motor_topic,
    last_name,
    MOTOR_TOPIC_NAMES,
    node_matches,
    NOT_RECORDED_BY_DEFAULT,
    PACKAGE_NODE_NAMES,
    PACKAGE_TOPIC_NAMES,
    PREFIX_ACTED_ON,
    PREFIX_CHOICES,
    replay_name,
)


def parse_trial_metadata(entries: Iterable[str]) -> Dict[str, str]:
    """
    Turn ``['operator=ana', 'surface=sand']`` into a dict; raise ValueError naming a bad entry.

    Keys are stripped; values are kept as given (after the first ``=``).
    """
    result: Dict[str, str] = {}
    for entry in entries:
        key, sep, value = entry.partition('=')
        key = key.strip()
        if not sep or not key:
            raise ValueError(f'{entry!r} is not key=value')
        if key in result:
            raise ValueError(f'{entry!r}: key {key!r} given twice')
        result[key] = value
    return result


# -- parameter tables --------------------------------------------------------------------

def _check_trial_metadata(values: P.ParamValues) -> None:
    try:
        parse_trial_metadata(values.trial_metadata)
    except ValueError as error:
        raise P.ParamError('trial_metadata', list(values.trial_metadata), str(error))


RECORDER_TABLE = P.ParamTable((
    P.ParamSpec('autostart', P.BOOL, True,
                'Start recording as soon as the executable runs (otherwise call ~/start).',
                read_only=True),
    P.ParamSpec('output_dir', P.STRING, 'bags',
                'Directory under which each recording gets its own bag directory '
                '(rosbag2_<date>-<time>[_<trial_id>]); ~ is expanded, relative paths are from '
                'the working directory. Used at the next start or split.'),
    P.ParamSpec('topics', P.STRING_LIST, (),
                'Topics to record; empty = the package topics, /parameter_events, '
                '/diagnostics and mocap_topic. Relative names resolve in the node namespace.'),
    P.ParamSpec('mocap_topic', P.STRING, DEFAULT_MOCAP_TOPIC,
                'Motion-capture pose topic (geometry_msgs/PoseStamped), recorded by default '
                'when present.'),
    P.ParamSpec('parameter_nodes', P.STRING_LIST, DEFAULT_PARAMETER_NODES,
                'Nodes whose parameters are snapshotted into the bag when they are first seen '
                'during a recording; a bare name matches in any namespace.'),
    P.ParamSpec('trial_id', P.STRING, '',
                'Trial identifier: stored in the bag metadata record "trial" and appended to '
                'the next bag directory name.'),
    P.ParamSpec('trial_metadata', P.STRING_LIST, (),
                'Free per-trial key=value entries, stored in the bag metadata record "trial".'),
    P.ParamSpec('flush_period', P.FLOAT, 0.05,
                'Period of the flush to disk; after a crash every message older than twice '
                'this is readable.', 's', minimum=0.005, maximum=0.05, read_only=True),
    P.ParamSpec('discovery_period', P.FLOAT, 0.5,
                'Period of the graph poll that picks up new topics and nodes.', 's',
                minimum=0.05, maximum=10.0, read_only=True),
    P.ParamSpec('snapshot_timeout', P.FLOAT, 5.0,
                'How long a node may take to answer the parameter snapshot before it is '
                'given up (with a warning).', 's', minimum=0.1, maximum=60.0),
    P.ParamSpec('queue_depth', P.INT, 10000,
                'History depth of each recording subscription (keep last): what the middleware '
                'holds while the recorder process is stalled (0.67 s of a 15 000 msg/s topic).',
                '',
                minimum=1, maximum=100000, read_only=True),
), cross_check=_check_trial_metadata)


def _check_player(values: P.ParamValues) -> None:
    problem = check_topic_prefix(values.topic_prefix)
    if problem:
        raise P.ParamError('topic_prefix', values.topic_prefix, problem)


#: Upper bound of ``wait_for_subscribers_timeout`` [s].
MAX_SUBSCRIBER_WAIT_S = 60.0

PLAYER_TABLE = P.ParamTable((
    P.ParamSpec('bag', P.STRING, '', 'Bag to play: a bag directory or a single .mcap file.',
                read_only=True),
    P.ParamSpec('topics', P.STRING_LIST, (),
                'Topics to play; empty = all topics in the bag.', read_only=True),
    P.ParamSpec('rate', P.FLOAT, 1.0, 'Playback speed (2 = twice as fast).', 'factor',
                minimum=0.01, maximum=100.0, read_only=True),
    P.ParamSpec('loop', P.BOOL, False, 'Start again at the end instead of exiting.',
                read_only=True),
    P.ParamSpec('start_offset', P.FLOAT, 0.0,
                'Skip this much of the bag from its first message (beyond its last: '
                'refused, naming the duration).', 's',
                minimum=0.0, maximum=1e9, read_only=True),
    P.ParamSpec('publish_clock', P.BOOL, False,
                'Publish the bag time on /clock (rosgraph_msgs/Clock) before each message.',
                read_only=True),
    P.ParamSpec('topic_prefix', P.STRING, DEFAULT_REPLAY_PREFIX,
                'Prefix of the topics a live node would act on (/replay/motor_states; which '
                'ones: prefix_topics), so a replay into a domain with a running robot reaches '
                'none of its nodes; empty = the recorded names for those too (the live nodes '
                'then act on bridge_state, motor_states, ...: the player warns; in bash write '
                "-p topic_prefix:='\"\"'). Allowed motor topics are never prefixed.",
                read_only=True),
    P.ParamSpec('prefix_topics', P.STRING, PREFIX_ACTED_ON,
                'Which played topics go under topic_prefix. acted_on: after discovery_time, '
                'those a live node of ours that acts on topics (bridge, kinematics, gait, '
                'trial runner, bringup) subscribes to, or a node of ours publishes live '
                '(the twin its pose, ...); the rest keep their '
                'recorded names, as ros2 bag play does, so Foxglove and RViz show a replay '
                'into a domain without a robot, and one that such a node uses later is no '
                'longer played (logged). all: every played topic.', choices=PREFIX_CHOICES,
                read_only=True),
    P.ParamSpec('discovery_time', P.FLOAT, 1.0,
                'With prefix_topics acted_on: how long the player watches the ROS graph for '
                'live nodes before it chooses the names.', 's', minimum=0.0, maximum=10.0,
                read_only=True),
    P.ParamSpec('allow_motor_topics', P.BOOL, False,
                'Publish topics that drive motors (joint_targets, motor_goals in any '
                'namespace) under their recorded names with header.stamp re-stamped to now, '
                'so a running bridge takes them through its goal slew. Otherwise they are '
                'refused while any live node of ours that acts on topics is in the domain, '
                'and played as recorded (old stamps, which a bridge refuses as stale) into a '
                'domain without one (prefix_topics acted_on).',
                read_only=True),
    P.ParamSpec('wait_for_subscribers_timeout', P.FLOAT, 5.0,
                'Before the first message, wait until every played topic has a matched '
                'subscriber or this time has passed (0 = do not wait); topics without one '
                'are logged.', 's', minimum=0.0, maximum=MAX_SUBSCRIBER_WAIT_S,
                read_only=True),
), cross_check=_check_player)
