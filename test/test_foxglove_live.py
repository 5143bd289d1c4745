"""
The live view: a Foxglove WebSocket client subscribes and decodes one message per topic.

The client is a plain WebSocket client (websocket-client) speaking the protocol by hand, as the
Foxglove app does: server info, the advertised channels (CDR, ``ros2msg`` schemas), a
subscription to each, and binary Message Data frames (opcode 1, subscription id, log time,
payload) whose payload is decoded with rclpy's own CDR deserializer.
"""

import json
import re
import struct
import subprocess
import sys
import threading

from conftest import _claim_domain_id
from geometry_msgs.msg import PoseStamped
from harness import Harness, subprocess_env, wait_for
from periwave_ros import foxglove_live
from periwave_ros.core.bag import msgdefs
from periwave_ros.qos import LATCHED
import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray
import websocket

MESSAGE_DATA = 1  # binary opcode of Message Data (server to client)


class Client:
    """A Foxglove WebSocket client on a thread of its own: subscribes to every channel."""

    def __init__(self, port: int, timeout_s: float = 10.0):
        self.ws = websocket.create_connection(
            f'ws://127.0.0.1:{port}', subprotocols=[foxglove_live.SUBPROTOCOL],
            timeout=timeout_s)
        self.server_info = None
        self.channels = {}  # channel id -> advertised channel
        self.received = {}  # topic -> [payload bytes]
        self._subscriptions = {}  # subscription id -> topic
        self._stop = False
        self.error = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        try:
            while not self._stop:
                try:
                    frame = self.ws.recv()
                except websocket.WebSocketTimeoutException:
                    continue
                if isinstance(frame, str):
                    self._on_text(json.loads(frame))
                elif frame and frame[0] == MESSAGE_DATA:
                    subscription, _log_time = struct.unpack_from('<IQ', frame, 1)
                    topic = self._subscriptions[subscription]
                    self.received.setdefault(topic, []).append(bytes(frame[13:]))
        except websocket.WebSocketConnectionClosedException:
            pass
        except Exception as error:  # noqa: B902  (the test reports it)
            self.error = error

    def _on_text(self, message):
        if message['op'] == 'serverInfo':
            self.server_info = message
        elif message['op'] == 'advertise':
            subscriptions = []
            for channel in message['channels']:
                self.channels[channel['id']] = channel
                subscription = len(self._subscriptions) + 1
                self._subscriptions[subscription] = channel['topic']
                subscriptions.append({'id': subscription, 'channelId': channel['id']})
            self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subscriptions}))

    def by_topic(self):
        """Return {topic: advertised channel}."""
        return {channel['topic']: channel for channel in self.channels.values()}

    def close(self):
        self._stop = True
        self.ws.close()
        self._thread.join(timeout=5.0)


def _joint_state(stamp_s: float) -> JointState:
    msg = JointState()
    msg.header.stamp.sec = int(stamp_s)
    msg.header.stamp.nanosec = int((stamp_s % 1.0) * 1e9)
    msg.name = ['joint1_pitch', 'joint1_length']
    msg.position = [0.25, 0.015]
    return msg


def _markers() -> MarkerArray:
    marker = Marker()
    marker.header.frame_id = 'world'
    marker.ns = 'modules'
    marker.type = Marker.CYLINDER
    marker.scale.x = 0.05
    return MarkerArray(markers=[marker])


def _pose() -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.pose.position.x = 0.125
    msg.pose.orientation.w = 1.0
    return msg


def test_a_client_decodes_one_message_of_every_topic(rclpy_context):
    live = foxglove_live.FoxgloveLiveNode(port=0, context=rclpy_context)
    harness = Harness(rclpy_context, live)
    client = None
    try:
        probe = harness.probe
        streams = {}
        for topic in foxglove_live.LIVE_TOPICS:
            if not topic.latched:
                streams[topic.name] = probe.create_publisher(topic.msg_type, topic.name, 10)
        # latched topics: published once, before any client connects; a client that
        # subscribes later must still get them, as a late DDS subscriber does
        gait_state = probe.create_publisher(String, 'gait_state', LATCHED)
        bridge_state = probe.create_publisher(String, 'bridge_state', LATCHED)
        harness.spin_until(lambda: all(
            probe.count_subscribers(name) >= 1 for name in list(streams)
            + ['gait_state', 'bridge_state']), 10.0, 'the live view to subscribe')
        gait_state.publish(String(data='running'))
        bridge_state.publish(String(data='ready'))
        harness.spin_until(lambda: live.counts['/gait_state'] and live.counts['/bridge_state'],
                           5.0, 'the latched topics to reach the live view')

        client = Client(live.port)
        samples = {'joint_states': _joint_state(12.5), 'joint_targets': _joint_state(12.5),
                   'motor_states': _joint_state(12.5), 'gait_phase': _joint_state(12.5),
                   'robot_markers': _markers(), '/mocap/pose': _pose()}
        wanted = {probe.resolve_topic_name(t.name) for t in foxglove_live.LIVE_TOPICS}

        def publish_all():
            for name, publisher in streams.items():
                publisher.publish(samples[name])
            harness.spin_for(0.05)
            return wanted <= set(client.received) or client.error is not None
        harness.spin_until(publish_all, 15.0, 'one message of every topic at the client')
        assert client.error is None, client.error

        assert client.server_info['name'] == 'periwave_ros'
        channels = client.by_topic()
        for topic in foxglove_live.LIVE_TOPICS:
            resolved = probe.resolve_topic_name(topic.name)
            channel = channels[resolved]
            name = foxglove_live.type_name(topic.msg_type)
            assert (channel['encoding'], channel['schemaEncoding'], channel['schemaName']) == (
                'cdr', 'ros2msg', name)
            assert channel['schema'] == msgdefs.full_definition(name)
            decoded = deserialize_message(client.received[resolved][0], topic.msg_type)
            if topic.msg_type is JointState:
                assert list(decoded.name) == ['joint1_pitch', 'joint1_length']
                assert list(decoded.position) == [0.25, 0.015]
                assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == (
                    12, 500000000)
            elif topic.msg_type is MarkerArray:
                assert [(m.ns, m.type, m.scale.x) for m in decoded.markers] == [
                    ('modules', Marker.CYLINDER, 0.05)]
            elif topic.msg_type is PoseStamped:
                assert (decoded.header.frame_id, decoded.pose.position.x) == ('world', 0.125)
        assert deserialize_message(client.received['/gait_state'][0], String).data == 'running'
        assert deserialize_message(client.received['/bridge_state'][0], String).data == 'ready'
    finally:
        if client is not None:
            client.close()
        harness.close()


def test_a_taken_port_is_one_clear_error(rclpy_context):
    first = foxglove_live.FoxgloveLiveNode(port=0, context=rclpy_context)
    try:
        taken = rf'cannot serve the Foxglove live view on 127.0.0.1:{first.port}: '
        with pytest.raises(foxglove_live.FoxgloveLiveError, match=taken):
            foxglove_live.FoxgloveLiveNode(port=first.port, context=rclpy_context)
    finally:
        first.destroy_node()


def test_bringup_foxglove_serves_the_trial_live(tmp_path):
    # the whole path: bringup's own stack on the virtual bus, a client connected mid-trial
    domain_id, handle = _claim_domain_id()  # a domain of its own: bringup refuses a shared one
    env = dict(subprocess_env(), ROS_DOMAIN_ID=str(domain_id),
               PERIWAVE_TEST_DOMAIN_ID=str(domain_id))
    command = [sys.executable, '-m', 'periwave_ros.bringup', '--cycles', '1', '--frequency',
               '0.25', '--a-vert-deg', '20', '--ramp-time', '1.0', '--no-record',
               '--foxglove', '0']
    process = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True)
    reader.start()
    client = None
    try:
        def port():
            for line in list(lines):
                found = re.search(r'foxglove: serving \d+ topics on ws://localhost:(\d+)', line)
                if found:
                    return int(found.group(1))
            return None
        wait_for(lambda: port() is not None or process.poll() is not None, 60.0,
                 'bringup to serve the live view')
        assert port() is not None, ''.join(lines)
        client = Client(port())
        wanted = {'/joint_states', '/joint_targets', '/motor_states', '/gait_phase',
                  '/robot_markers', '/gait_state', '/bridge_state'}
        wait_for(lambda: wanted <= set(client.received) or process.poll() is not None, 60.0,
                 'a message of every topic')
        assert wanted <= set(client.received), (
            f'received {sorted(client.received)}; bringup printed:\n' + ''.join(lines))
        states = deserialize_message(client.received['/joint_states'][-1], JointState)
        assert 'joint1_pitch' in states.name
        markers = deserialize_message(client.received['/robot_markers'][-1], MarkerArray)
        assert markers.markers
        assert process.wait(timeout=90.0) == 0, ''.join(lines)
    finally:
        if client is not None:
            client.close()
        if process.poll() is None:
            process.kill()
            process.wait()
        reader.join(timeout=5.0)
        handle.close()


@pytest.mark.parametrize('value', ['70000', '-1', 'ws'])
def test_bringup_refuses_a_port_out_of_range(value, capsys):
    from periwave_ros import bringup
    with pytest.raises(SystemExit) as done:
        bringup.parse_args(['--foxglove', value])
    assert done.value.code == 2
    assert f"--foxglove: '{value}': a TCP port within [0, 65535]" in capsys.readouterr().err


def test_bringup_foxglove_without_a_port_takes_the_default():
    from periwave_ros import bringup
    assert bringup.parse_args(['--foxglove']).foxglove == foxglove_live.DEFAULT_PORT == 8765
    assert bringup.parse_args([]).foxglove is None
