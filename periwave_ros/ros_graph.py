"""What the ROS graph says about a topic's endpoints, in words for a log line or a refusal."""

from typing import Iterable, List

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
