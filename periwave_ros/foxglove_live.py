"""
foxglove_live: the stack's topics served live over the Foxglove WebSocket protocol, no ROS install.

The PyPI-only path has neither ``ros2 topic echo`` nor foxglove_bridge. This node subscribes to
the topics the shipped layout (``share/foxglove/periwave_twin.json``) and a lab look at
(:data:`LIVE_TOPICS`) and serves each on a channel of a ``foxglove-sdk`` WebSocket server, as
foxglove_bridge would: the message exactly as it came over DDS (CDR, taken with a raw
subscription, never decoded here) and the full ``ros2msg`` definition of its type as the
schema (:func:`periwave_ros.core.bag.msgdefs.full_definition`, the text rosbag2 stores), so the
Foxglove app decodes it as it decodes a bag. Latched topics (``gait_state``, ``bridge_state``)
are sent again to a client when it subscribes, as a late DDS subscriber gets them.

``bringup --foxglove [PORT]`` runs it (:func:`start`), with a ``robot_markers`` node beside it
so the 3D panel has the robot to draw; then open the Foxglove app, *Open connection*,
``ws://localhost:PORT`` (default 8765) and import the layout.
"""

import threading
import time
from typing import Dict, List, NamedTuple, Optional, Tuple

import foxglove
from geometry_msgs.msg import PoseStamped
from periwave_ros.core.bag import msgdefs
from periwave_ros.core.recording import DEFAULT_MOCAP_TOPIC
from periwave_ros.qos import LATCHED
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

DEFAULT_PORT = 8765  # the Foxglove app's default for a Foxglove WebSocket connection
DEFAULT_HOST = '127.0.0.1'  # this machine only; '0.0.0.0' serves the lab's network
SUBPROTOCOL = 'foxglove.sdk.v1'  # the one foxglove-sdk 0.30 accepts in its handshake


class LiveTopic(NamedTuple):
    """A topic served live: its name (relative names resolve in the node's namespace)."""

    name: str
    msg_type: type
    latched: bool = False


LIVE_TOPICS = (
    LiveTopic('joint_states', JointState),
    LiveTopic('joint_targets', JointState),
    LiveTopic('motor_states', JointState),
    LiveTopic('gait_phase', JointState),
    LiveTopic('robot_markers', MarkerArray),
    LiveTopic(DEFAULT_MOCAP_TOPIC, PoseStamped),
    LiveTopic('gait_state', String, latched=True),
    LiveTopic('bridge_state', String, latched=True),
)


class FoxgloveLiveError(RuntimeError):
    """The live view cannot start (the port is taken, say); the text says why."""


def type_name(msg_type: type) -> str:
    """Return the ROS type name of a message class, e.g. 'sensor_msgs/msg/JointState'."""
    package = msg_type.__module__.split('.')[0]
    return f'{package}/msg/{msg_type.__name__}'


class FoxgloveLiveNode(Node):
    """Raw subscriptions in, Foxglove channels out; the server stops with the node."""

    def __init__(self, *, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST,
                 topics=LIVE_TOPICS, **kwargs):
        super().__init__('foxglove_live', **kwargs)
        self._fox_context = foxglove.Context()  # our channels only, not the SDK's global one
        self._lock = threading.Lock()
        self._latched: Dict[int, Tuple[object, bytes]] = {}  # channel id -> (channel, last)
        self.counts: Dict[str, int] = {}  # messages served per topic (resolved name)
        self._channels = []
        for topic in topics:
            resolved = self.resolve_topic_name(topic.name)
            name = type_name(topic.msg_type)
            schema = foxglove.Schema(name=name, encoding='ros2msg',
                                     data=msgdefs.full_definition(name).encode())
            channel = foxglove.Channel(resolved, message_encoding='cdr', schema=schema,
                                       context=self._fox_context)
            self._channels.append(channel)
            self.counts[resolved] = 0
            self.create_subscription(
                topic.msg_type, resolved,
                lambda data, c=channel, t=resolved, latched=topic.latched:
                    self._serve(c, t, data, latched),
                LATCHED if topic.latched else 10, raw=True)
        try:
            self._server = foxglove.start_server(
                name='periwave_ros', host=host, port=port, context=self._fox_context,
                server_listener=_Listener(self))
        except Exception as error:  # the SDK's own (FoxgloveError today) names the cause
            for channel in self._channels:
                channel.close()
            super().destroy_node()
            raise FoxgloveLiveError(f'cannot serve the Foxglove live view on {host}:{port}: '
                                    f'{error}') from None
        self.port = self._server.port

    def url(self) -> str:
        """Return the address to open in the Foxglove app."""
        return f'ws://localhost:{self.port}'

    def _serve(self, channel, topic: str, data: bytes, latched: bool) -> None:
        if latched:
            with self._lock:
                self._latched[channel.id()] = (channel, data)
        channel.log(data, log_time=time.time_ns())
        self.counts[topic] += 1

    def resend_latched(self, channel_id: int) -> None:
        """Send a latched topic's last message again (a client has just subscribed to it)."""
        with self._lock:
            entry = self._latched.get(channel_id)
        if entry is not None:
            entry[0].log(entry[1], log_time=time.time_ns())

    def destroy_node(self):
        """Stop the server (its clients see the connection close), then destroy the node."""
        server, self._server = getattr(self, '_server', None), None
        if server is not None:
            server.stop()
        for channel in self._channels:
            channel.close()
        self._channels = []
        return super().destroy_node()


class _Listener(foxglove.ServerListener):
    """The server's callbacks: a client that subscribes to a latched topic gets its last."""

    def __init__(self, node: FoxgloveLiveNode):
        self._node = node

    def on_subscribe(self, client, channel) -> None:
        # the server calls this once the subscription is in place (a message logged here
        # reaches the new client: test_foxglove_live); other clients of the channel get the
        # state again too, which a state topic takes without harm
        self._node.resend_latched(channel.id)


def start(context, port: Optional[int], spinners, host: str = DEFAULT_HOST,
          markers: bool = True) -> List[Node]:
    """
    Start the live view in ``context`` on a thread of ``spinners`` (bringup's); return its nodes.

    ``port`` None is :data:`DEFAULT_PORT`; 0 takes a free one. With ``markers``, a
    ``robot_markers`` node runs beside it (the layout's 3D panel draws its MarkerArray).
    Prints the address to open. Raises FoxgloveLiveError if the server cannot start.
    """
    from periwave_ros.robot_markers import RobotMarkersNode
    live = FoxgloveLiveNode(port=DEFAULT_PORT if port is None else port, host=host,
                            context=context)
    nodes: List[Node] = [live]
    if markers:
        nodes.append(RobotMarkersNode(context=context))
    spinners.spin('foxglove', nodes)
    print(f'foxglove: serving {len(live.counts)} topics on {live.url()} (Foxglove app: Open '
          'connection, Foxglove WebSocket; layout share/foxglove/periwave_twin.json)',
          flush=True)
    return nodes
