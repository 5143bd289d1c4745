"""What the ROS graph says about a topic's endpoints, in words for a log line or a refusal."""

from typing import Dict, Iterable, List

from periwave_ros.core.topic_selection import is_acting_node, is_live_source

UNKNOWN_NAME = '_NODE_NAME_UNKNOWN_'  # rmw's name for a node whose name is not discovered yet
INTAKE_SUFFIX = '_intake'  # bag_recorder's subscriptions live on a node '<its name>_intake'


def node_names(endpoints: Iterable) -> str:
    """Name the nodes of ``get_publishers_info_by_topic`` results, sorted, comma-separated."""
    names = []
    for info in endpoints:
        if info.node_name.startswith(UNKNOWN_NAME):
            names.append(f'a node not yet fully discovered ({UNKNOWN_NAME})')
        else:
            names.append(f'{info.node_namespace.rstrip("/")}/{info.node_name}')
    return ', '.join(sorted(names))


def unrecorded(node, topics: Iterable[str], recorder: str = 'bag_recorder') -> List[str]:
    """
    Return those of ``topics`` that something publishes but ``recorder`` does not subscribe.

    A recorder in another process subscribes to a topic once discovery shows it, and the
    subscription is matched a moment later: what is published meanwhile is not recorded.
    """
    names = (recorder, recorder + INTAKE_SUFFIX)  # the recorder subscribes on its intake node
    missing = []
    for topic in topics:
        if not node.get_publishers_info_by_topic(topic):
            continue
        if not any(info.node_name in names
                   for info in node.get_subscriptions_info_by_topic(topic)):
            missing.append(topic)
    return missing


def acting_nodes(node) -> List[str]:
    """Return the live nodes of the domain that act on what they hear (``/ns/name``), sorted."""
    return sorted(f'{ns.rstrip("/")}/{name}'
                  for name, ns in node.get_node_names_and_namespaces()
                  if is_acting_node(name))


def acting_subscribers(node, topics: Iterable[str]) -> Dict[str, str]:
    """
    Return ``{topic: who}`` for those of ``topics`` that a live acting node uses.

    ``who`` names the acting nodes (:data:`~periwave_ros.core.topic_selection.ACTING_NODE_NAMES`,
    and any whose name is not discovered yet) subscribed to the topic, which would act on a
    replay there, and the nodes of the package (these, the twin, robot_markers, ...) that
    publish it live, whose messages a replay there would be mixed with.
    """
    found = {}
    for topic in topics:
        parts = []
        for verb, endpoints, counts in (
                ('subscribed', node.get_subscriptions_info_by_topic(topic), is_acting_node),
                ('publishing', node.get_publishers_info_by_topic(topic), is_live_source)):
            acting = [info for info in endpoints if counts(info.node_name)]
            if acting:
                parts.append(f'{node_names(acting)} {verb}')
        if parts:
            found[topic] = ', '.join(parts)
    return found
