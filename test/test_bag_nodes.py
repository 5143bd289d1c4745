"""
bag_recorder and bag_player through real nodes, topics and services.

Bags are read back with two readers that share no code with ours: the ``mcap`` library
(with ``mcap_ros2`` decoding) and ``rosbags``. Every test uses its own rclpy context, and the
DDS domain of the run is isolated by conftest.py.

Timing tolerance of the player (stated here and in msg_docs/recording.md): a message's timing
error is its publish time (the middleware's source timestamp) minus its scheduled time
(recorded log time / ``rate``), less the median of that difference over the run. The median
absolute error must be <= 5 ms and none may exceed 200 ms. The loose maximum is for this
virtual 2-core machine, where even a bare sleep loop sees scheduling stalls of up to ~100 ms;
benchmarks/bench_recorder.py prints the measured p50/p99.
"""

import errno
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from harness import sigkill_now, subprocess_env, wait_for
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from periwave_ros.bag_player import BagPlayer
from periwave_ros.bag_recorder import _Snapshot, BagRecorder
from periwave_ros.core import recording as R
from periwave_ros.core.bag import BagWriteError
from periwave_ros.core.bag.reader import open_bag
from periwave_ros.core.bag.writer import BagWriter
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

REPO = Path(__file__).resolve().parents[1]
TIMING_MEDIAN_S = 0.005
TIMING_MAX_S = 0.200


# -- helpers --------------------------------------------------------------------------------

class Spinner:
    """Spin some nodes in a background thread; stop and join on exit."""

    def __init__(self, context, *nodes):
        self.executor = SingleThreadedExecutor(context=context)
        for node in nodes:
            self.executor.add_node(node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self.errors = []  # exceptions raised by callbacks (they end the spin thread)

    def _spin(self):
        try:
            while not self._stop.is_set():
                self.executor.spin_once(timeout_sec=0.02)
        except Exception as error:
            self.errors.append(error)
            raise

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=1)


def call(node, srv_type, name, request, timeout=10.0):
    client = node.create_client(srv_type, name)
    try:
        wait_for(client.service_is_ready, timeout, f'service {name}')
        future = client.call_async(request)
        wait_for(future.done, timeout, f'answer of {name}')
        return future.result()
    finally:
        node.destroy_client(client)


def mcap_file(bag_dir):
    files = sorted(Path(bag_dir).glob('*.mcap'))
    assert len(files) == 1, files
    return files[0]


def read_with_mcap(path):
    """Return ({topic: [(log_time, publish_time, decoded)]}, {name: metadata}) via mcap."""
    messages, metadata = {}, {}
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            messages.setdefault(channel.topic, []).append(
                (message.log_time, message.publish_time, decoded))
        for record in reader.iter_metadata():
            metadata[record.name] = dict(record.metadata)
    return messages, metadata


def read_with_rosbags(bag_dir):
    """Return {topic: [decoded]} via rosbags' rosbag2 reader (it needs metadata.yaml)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import get_typestore, Stores
    typestore = get_typestore(Stores.ROS2_JAZZY)
    out = {}
    with Reader(bag_dir) as reader:
        for connection, _, data in reader.messages():
            out.setdefault(connection.topic, []).append(
                typestore.deserialize_cdr(data, connection.msgtype))
    return out


def joint_state(index):
    msg = JointState()
    msg.header.stamp.sec = 1000 + index
    msg.header.stamp.nanosec = index * 1000
    msg.header.frame_id = 'base'
    msg.name = ['joint1_pitch', 'joint1_length']
    msg.position = [0.01 * index, 0.02]
    msg.velocity = [0.0, 0.0]
    return msg


# -- the pure helpers (core/recording.py) -------------------------------------------------

RELIABLE = R.QosOffer(reliability='reliable', durability='volatile')
BEST_EFFORT = R.QosOffer(reliability='best_effort', durability='volatile')
LATCHED = R.QosOffer(reliability='reliable', durability='transient_local')


@pytest.mark.parametrize('offers, reliability, durability, warnings', [
    ([], 'reliable', 'volatile', 0),                      # no publisher: rosbag2's default
    ([RELIABLE, RELIABLE], 'reliable', 'volatile', 0),
    ([RELIABLE, BEST_EFFORT], 'best_effort', 'volatile', 1),  # weakest offer wins, said so
    ([LATCHED], 'reliable', 'transient_local', 0),        # latched messages are recorded
    ([LATCHED, RELIABLE], 'reliable', 'volatile', 1),
    ([BEST_EFFORT, LATCHED], 'best_effort', 'volatile', 2),
])
def test_request_matches_every_publisher(offers, reliability, durability, warnings):
    request = R.adapt_request_to_offers('/t', offers)
    assert (request.reliability, request.durability) == (reliability, durability)
    assert len(request.warnings) == warnings
    assert all(R.request_is_compatible(request, offer) for offer in offers)


def test_offers_round_trip_through_rosbag2_yaml():
    offers = [R.QosOffer(history='unknown', depth=0, deadline_ns=R.DURATION_INFINITE_NS,
                         liveliness='automatic'), LATCHED]
    text = R.serialize_offers(offers)
    assert text.startswith('- history: unknown\n  depth: 0\n  reliability: reliable')
    assert '    sec: 9223372036\n    nsec: 854775807' in text
    assert R.parse_offers(text) == offers
    assert R.serialize_offers([]) == '' and R.parse_offers('') == []
    # metadata version <= 8 wrote enum codes; Foxy's Fast DDS "infinite" means infinite
    old = R.parse_offers('- {history: 1, depth: 5, reliability: 2, durability: 1, '
                         'liveliness: 1, deadline: {sec: 2147483647, nsec: 4294967295}}')
    assert old[0].reliability == 'best_effort' and old[0].durability == 'transient_local'
    assert old[0].deadline_ns == R.DURATION_INFINITE_NS


@pytest.mark.parametrize('offers, reliability, durability, warned', [
    ([], 'reliable', 'volatile', False),
    ([BEST_EFFORT, BEST_EFFORT], 'best_effort', 'volatile', False),
    ([LATCHED], 'reliable', 'transient_local', False),
    ([RELIABLE, BEST_EFFORT], 'reliable', 'volatile', True),  # mixed: rosbag2's default
])
def test_player_offers_the_recorded_profile(offers, reliability, durability, warned):
    offer, warning = R.adapt_offer_to_recorded_offers(offers)
    assert (offer.reliability, offer.durability, bool(warning)) == \
        (reliability, durability, warned)
    assert offer.history == 'keep_last' and offer.depth > 0


@pytest.mark.parametrize('topic, publishers, recorded', [
    ('/joint_targets', ['anyone'], True),             # a package topic, in any namespace
    ('/robot2/motor_states', ['anyone'], True),
    ('/parameter_events', [], True),
    ('/diagnostics', ['someone'], True),
    ('/mocap/pose', ['vicon'], True),
    ('/gait_state', ['anyone'], True),
    ('/gait_debug', ['gait_generator'], True),        # any topic of a package node
    ('/camera/image', ['camera'], False),
    ('/rosout', ['gait_generator'], False),           # logs only when asked for
    ('/_hidden', ['gait_generator'], False),
])
def test_default_topic_selection(topic, publishers, recorded):
    assert R.is_default_topic(topic, publishers) is recorded


def test_motor_topics_and_trial_metadata():
    assert R.is_motor_topic('/joint_targets') and R.is_motor_topic('/ns/motor_goals')
    assert not R.is_motor_topic('/joint_states')
    assert R.parse_trial_metadata(['a=1', 'note=x=y']) == {'a': '1', 'note': 'x=y'}
    for bad in (['novalue'], ['=1'], ['a=1', 'a=2']):
        with pytest.raises(ValueError, match='|'.join(bad)):
            R.parse_trial_metadata(bad)


def test_msg_docs_show_the_parameter_descriptions():
    page = (REPO / 'msg_docs' / 'recording.md').read_text(encoding='utf-8')
    assert R.RECORDER_TABLE.markdown_rows() in page
    assert R.PLAYER_TABLE.markdown_rows() in page
    for name in R.PACKAGE_TOPIC_NAMES + R.PACKAGE_NODE_NAMES + R.MOTOR_TOPIC_NAMES:
        assert f'`{name}`' in page, name


def test_playback_clock_has_no_drift_and_pauses():
    clock = R.PlaybackClock(first_log_ns=1000, start_monotonic_ns=50, rate=2.0)
    assert clock.deadline_ns(1000 + 2_000_000_000) == 50 + 1_000_000_000  # from the anchor
    clock.pause(100)
    clock.resume(600)
    assert clock.deadline_ns(1000 + 2_000_000_000) == 550 + 1_000_000_000
    with pytest.raises(ValueError, match='rate'):
        R.PlaybackClock(0, 0, 0.0)


def test_receive_clock_stamps_a_batch_as_one_by_one():
    clock = R.ReceiveClock(wall_ns=10_000, monotonic_ns=100, max_lag_ns=1000)
    received = [None, 0, 10_150, 10_200, 10_250, 9_100, 9_000, 8_000]  # lags: -50 .. 2200
    assert clock.stamp_many(300, 10_200, received) == \
        [clock.stamp(300, 10_200, r) for r in received]


def test_receive_clock_uses_the_middleware_lag_and_ignores_clock_steps():
    clock = R.ReceiveClock(wall_ns=10_000, monotonic_ns=100)
    assert clock.stamp(200, 10_100) == 10_100
    assert clock.stamp(300, 10_200, received_wall_ns=10_150) == 10_150   # 50 ns in queue
    assert clock.stamp(400, 5_000) == 10_300     # wall clock stepped back: not followed


# -- recorder ---------------------------------------------------------------------------

def test_round_trip_with_live_parameter_change(rclpy_context, tmp_path):
    """Everything published is in the bag, in order, with stamps; so is a parameter change."""
    recorder = BagRecorder(context=rclpy_context, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path)),
        Parameter('discovery_period', value=0.1),
        Parameter('parameter_nodes', value=['bag_test_talker']),
        Parameter('trial_id', value='T07'),
        Parameter('trial_metadata', value=['surface=sand', 'operator=ana']),
    ])
    talker = rclpy.create_node('bag_test_talker', context=rclpy_context)
    talker.declare_parameter('gain', 1.0)
    operator = rclpy.create_node('bag_test_operator', context=rclpy_context)
    publishers = {
        '/joint_states': talker.create_publisher(JointState, 'joint_states', 100),
        '/motor_states': talker.create_publisher(JointState, 'motor_states', 100),
        '/diagnostics': talker.create_publisher(DiagnosticArray, '/diagnostics', 100),
        '/mocap/pose': talker.create_publisher(PoseStamped, '/mocap/pose', 100),
    }
    unrelated = talker.create_publisher(String, 'unrelated_chatter', 10)
    count = 40
    try:
        with Spinner(rclpy_context, recorder, talker, operator):
            started = call(operator, Trigger, '/bag_recorder/start', Trigger.Request())
            assert started.success, started.message
            bag_dir = Path(started.message)
            assert bag_dir.parent == tmp_path and 'T07' in bag_dir.name
            wait_for(lambda: all(p.get_subscription_count() for p in publishers.values()),
                     10, 'the recorder to subscribe to every default topic')
            for index in range(count):
                publishers['/joint_states'].publish(joint_state(index))
                publishers['/motor_states'].publish(joint_state(index + 500))
                diag = DiagnosticArray()
                diag.header.stamp.sec = 1000 + index
                diag.status = [DiagnosticStatus(name='bus', message=f'tick {index}')]
                publishers['/diagnostics'].publish(diag)
                pose = PoseStamped()
                pose.header.stamp.sec = 1000 + index
                pose.pose.position.x = 0.001 * index
                publishers['/mocap/pose'].publish(pose)
                unrelated.publish(String(data='not recorded'))
                time.sleep(0.002)
            # the live change goes through the talker's real set_parameters service
            before_ns = time.time_ns()
            result = call(operator, SetParameters, '/bag_test_talker/set_parameters',
                          SetParameters.Request(parameters=[ParameterMsg(
                              name='gain', value=ParameterValue(
                                  type=ParameterType.PARAMETER_DOUBLE, double_value=2.5))]))
            after_ns = time.time_ns()
            assert result.results[0].successful
            for index in range(count, count + 10):
                publishers['/joint_states'].publish(joint_state(index))
                time.sleep(0.002)
            time.sleep(0.2)
            stopped = call(operator, Trigger, '/bag_recorder/stop', Trigger.Request())
            assert stopped.success and Path(stopped.message) == bag_dir
            again = call(operator, Trigger, '/bag_recorder/stop', Trigger.Request())
            assert not again.success  # not recording any more
    finally:
        for node in (recorder, talker, operator):
            node.destroy_node()

    assert (bag_dir / 'metadata.yaml').is_file()
    with open_bag(bag_dir) as reader:
        info = reader.topics()['/joint_states']
        assert info.type_description_hash.startswith('RIHS01_')  # as rosbag2 Jazzy stores
        assert R.parse_offers(info.offered_qos_profiles)[0].reliability == 'reliable'
    messages, metadata = read_with_mcap(mcap_file(bag_dir))
    assert '/unrelated_chatter' not in messages
    expected = [joint_state(i) for i in range(count + 10)]
    got = [m for _, _, m in messages['/joint_states']]
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in got] == \
        [(m.header.stamp.sec, m.header.stamp.nanosec) for m in expected]
    assert [list(m.position) for m in got] == [list(m.position) for m in expected]
    assert list(got[0].name) == ['joint1_pitch', 'joint1_length']
    assert [m.header.stamp.sec for _, _, m in messages['/motor_states']] == \
        [1500 + i for i in range(count)]
    assert [m.status[0].message for _, _, m in messages['/diagnostics']] == \
        [f'tick {i}' for i in range(count)]
    assert [m.header.stamp.sec for _, _, m in messages['/mocap/pose']] == \
        [1000 + i for i in range(count)]
    for topic in messages.values():  # per topic, log time never goes back
        assert [log for log, _, _ in topic] == sorted(log for log, _, _ in topic)
        assert all(publish > 0 for _, publish, _ in topic)

    # the same through rosbags
    via_rosbags = read_with_rosbags(bag_dir)
    assert [m.header.stamp.sec for m in via_rosbags['/joint_states']] == \
        [m.header.stamp.sec for m in expected]
    assert len(via_rosbags['/mocap/pose']) == count

    # parameters: the snapshot at the start, and the change with its time
    assert metadata['parameters:/bag_test_talker']['gain'] == '1.0'
    assert metadata['trial'] == {'trial_id': 'T07', 'surface': 'sand', 'operator': 'ana'}
    changes = [(log, event) for log, _, event in messages['/parameter_events']
               if event.node == '/bag_test_talker'
               and any(p.name == 'gain' for p in event.changed_parameters)]
    assert len(changes) == 1
    log_ns, event = changes[0]
    assert event.changed_parameters[0].value.double_value == 2.5
    stamp_ns = event.stamp.sec * 1_000_000_000 + event.stamp.nanosec
    assert before_ns <= stamp_ns <= after_ns
    assert before_ns <= log_ns <= after_ns + 500_000_000


def recorder_and_talker(context, tmp_path, topic, depth, **recorder_kwargs):
    """Return a recorder of ``topic`` only (into ``tmp_path``), a talker node, its publisher."""
    recorder = BagRecorder(context=context, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path)), Parameter('topics', value=[topic]),
        Parameter('discovery_period', value=0.1)], **recorder_kwargs)
    talker = rclpy.create_node(topic.replace('_test', '_talker'), context=context)
    return recorder, talker, talker.create_publisher(JointState, topic, depth)


def test_split_and_refusals(rclpy_context, tmp_path):
    """Split closes one bag and continues in a new one; a second start is refused."""
    recorder, talker, pub = recorder_and_talker(rclpy_context, tmp_path, 'split_test', 100)
    try:
        with Spinner(rclpy_context, recorder, talker):
            first = recorder.start_recording()
            wait_for(lambda: pub.get_subscription_count() > 0, 10, 'subscription')
            started = call(talker, Trigger, '/bag_recorder/start', Trigger.Request())
            assert not started.success and 'already recording' in started.message
            for index in range(10):
                pub.publish(joint_state(index))
                time.sleep(0.002)
            time.sleep(0.1)
            split = call(talker, Trigger, '/bag_recorder/split', Trigger.Request())
            assert split.success
            second = Path(split.message)
            for index in range(10, 20):
                pub.publish(joint_state(index))
                time.sleep(0.002)
            time.sleep(0.1)
            assert recorder.stop_recording() == second
    finally:
        recorder.destroy_node()
        talker.destroy_node()
    assert first != second
    stamps = []
    for bag_dir in (first, second):
        assert (bag_dir / 'metadata.yaml').is_file()
        with open_bag(bag_dir) as reader:
            assert reader.complete
            stamps.append([m.header.stamp.sec for _, m in reader.decoded_messages(
                topics=['/split_test'])])
    assert stamps == [[1000 + i for i in range(10)], [1000 + i for i in range(10, 20)]]


def test_disk_full_stops_recording_and_keeps_the_bag_readable(rclpy_context, tmp_path):
    """ENOSPC: recording stops with a clear error; what reached the disk stays readable."""
    limit = 64 * 1024

    class FullDisk:
        """A raw file that refuses to grow past ``limit`` bytes, like a full disk."""

        def __init__(self, path):
            self._file = open(path, 'xb', buffering=0)
            self.size = 0

        def write(self, data):
            if self.size + len(data) > limit:
                raise OSError(errno.ENOSPC, 'No space left on device')
            self.size += len(data)
            return self._file.write(data)

        def __getattr__(self, name):
            return getattr(self._file, name)

    def writer_factory(path, **kwargs):
        return BagWriter(path, opener=FullDisk, **kwargs)

    recorder, talker, pub = recorder_and_talker(rclpy_context, tmp_path, 'full_test', 1000,
                                                writer_factory=writer_factory)
    try:
        with Spinner(rclpy_context, recorder, talker):
            bag_dir = recorder.start_recording()
            wait_for(lambda: pub.get_subscription_count() > 0, 10, 'subscription')
            index = 0
            deadline = time.monotonic() + 10
            while recorder.recording and time.monotonic() < deadline:
                msg = joint_state(index)
                msg.name = [f'padding_{k:04d}' for k in range(20)]
                pub.publish(msg)
                index += 1
                time.sleep(0.001)
            assert not recorder.recording, 'recording should stop when the disk is full'
            assert 'No space left' in recorder.last_error
    finally:
        recorder.destroy_node()
        talker.destroy_node()
    with open_bag(bag_dir) as reader:
        stamps = [m.header.stamp.sec for _, m in reader.decoded_messages()]
    assert stamps and stamps == list(range(1000, 1000 + len(stamps)))


def test_failed_open_closes_the_writer(rclpy_context, tmp_path):
    """A write_metadata failure while opening closes the new writer and is raised."""
    writers = []

    class FailingMetadata(BagWriter):

        def write_metadata(self, name, data):
            if name == 'trial':
                raise BagWriteError('injected metadata failure', path=self.path)
            super().write_metadata(name, data)

    def writer_factory(path, **kwargs):
        writers.append(FailingMetadata(path, **kwargs))
        return writers[-1]

    recorder = BagRecorder(context=rclpy_context, writer_factory=writer_factory,
                           parameter_overrides=[Parameter('output_dir', value=str(tmp_path))])
    try:
        with pytest.raises(BagWriteError, match='injected'):
            recorder.start_recording()
        assert len(writers) == 1 and writers[0].closed
        assert not recorder.recording and recorder.bag_path is None
        response = recorder._on_start(Trigger.Request(), Trigger.Response())
        assert not response.success and 'injected' in response.message
        assert len(writers) == 2 and writers[1].closed and not recorder.recording
    finally:
        recorder.destroy_node()


class _Answered:
    """A done future with ``exception()`` and ``result()`` like rclpy's."""

    def __init__(self, result):
        self._result = result

    def exception(self):
        return None

    def result(self):
        return self._result


def test_late_snapshot_answers_are_ignored(rclpy_context, tmp_path):
    """A parameter answer that arrives after its snapshot was cancelled does nothing."""
    recorder = BagRecorder(context=rclpy_context, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path))])
    try:
        bag_dir = recorder.start_recording()
        snap = _Snapshot('/gone', recorder._generation, time.monotonic_ns())
        snap.names = ['gain']
        recorder._snapshots['/gone'] = snap
        recorder._request_list(snap)  # creates the list client; nothing answers
        assert snap.list_client is not None
        recorder.stop_recording()  # cancels the snapshot and destroys its client
        assert not recorder._snapshots and snap.list_client is None
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=1.0)
        recorder._on_list_done(snap, _Answered(None))
        recorder._on_get_done(snap, _Answered(SimpleNamespace(values=[value])))
        assert snap.get_client is None and not recorder._snapshots
    finally:
        recorder.destroy_node()
    with open_bag(bag_dir) as reader:
        assert 'parameters:/gone' not in reader.metadata()


def test_snapshot_answer_waits_for_a_concurrent_stop(rclpy_context, tmp_path):
    """An answer that arrives during stop_recording (another thread) waits, then is dropped."""
    recorder = BagRecorder(context=rclpy_context, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path))])
    try:
        recorder.start_recording()
        snap = _Snapshot('/racing', recorder._generation, time.monotonic_ns())
        recorder._snapshots['/racing'] = snap
        answer = _Answered(SimpleNamespace(result=SimpleNamespace(names=['gain'])))
        with recorder._lock:  # as stop_recording holds it, called from bringup's thread
            thread = threading.Thread(target=recorder._on_list_done, args=(snap, answer))
            thread.start()
            thread.join(timeout=0.2)
            assert thread.is_alive(), 'the answer must wait for the lock'
            recorder.stop_recording()
        thread.join(timeout=5)
        assert not thread.is_alive()
        assert snap.get_client is None and not list(recorder.clients)
    finally:
        recorder.destroy_node()


def test_start_and_stop_from_another_thread_while_snapshotting(rclpy_context, tmp_path):
    """start/stop from a second thread race the snapshot callbacks without any error."""
    recorder = BagRecorder(context=rclpy_context, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path)),
        Parameter('topics', value=['race_test']),
        Parameter('discovery_period', value=0.05),
        Parameter('parameter_nodes', value=['race_talker_0', 'race_talker_1', 'race_talker_2'])])
    talkers = [rclpy.create_node(f'race_talker_{i}', context=rclpy_context) for i in range(3)]
    for talker in talkers:
        talker.declare_parameter('gain', 1.0)
    bags = []
    errors = []

    def start_stop():
        try:
            for index in range(8):
                bags.append(recorder.start_recording())
                time.sleep(0.005 * (index % 4))
                if index == 7:  # the last bag must still get its snapshots
                    wait_for(lambda: not recorder._snapshots, 10, 'the snapshots')
                recorder.stop_recording()
        except Exception as error:
            errors.append(error)

    try:
        with Spinner(rclpy_context, recorder, *talkers) as spinner:
            thread = threading.Thread(target=start_stop)
            thread.start()
            thread.join(timeout=30)
            assert not thread.is_alive()
            time.sleep(0.1)  # late answers for the cancelled snapshots
            leaked = [client.srv_name for client in recorder.clients]
        assert not errors and not spinner.errors, (errors, spinner.errors)
    finally:
        recorder.destroy_node()
        for talker in talkers:
            talker.destroy_node()
    assert len(bags) == 8 and not recorder._snapshots
    assert not leaked, leaked  # every snapshot client was destroyed
    for bag_dir in bags:
        assert (bag_dir / 'metadata.yaml').is_file()
    with open_bag(bags[-1]) as reader:
        stored = {name for name in reader.metadata() if name.startswith('parameters:/race')}
    assert len(stored) == 3, stored


def test_sigkill_loses_at_most_the_last_100_ms(rclpy_context, tmp_path):
    """A recorder killed with SIGKILL leaves a bag that opens, missing <= 100 ms at the end."""
    log = open(tmp_path / 'recorder.log', 'w')
    process = subprocess.Popen(
        [sys.executable, '-m', 'periwave_ros.bag_recorder', '--ros-args',
         '-p', f'output_dir:={tmp_path / "bags"}', '-p', 'topics:=[/kill_test]',
         '-p', 'discovery_period:=0.1', '-p', 'parameter_nodes:=[none]'],
        env=subprocess_env(), stdout=log, stderr=subprocess.STDOUT)
    talker = rclpy.create_node('kill_talker', context=rclpy_context)
    pub = talker.create_publisher(JointState, '/kill_test', 1000)
    sent = []  # (index, wall time of publish)
    try:
        wait_for(lambda: pub.get_subscription_count() > 0, 30,
                 'the recorder subprocess to subscribe')
        start = time.monotonic()
        index = 0
        while time.monotonic() - start < 1.0:
            sent.append((index, time.time_ns()))
            pub.publish(joint_state(index))
            index += 1
            time.sleep(0.002)
        kill_ns = sigkill_now(process)
    finally:
        if process.poll() is None:
            process.kill()
        talker.destroy_node()
        log.close()
    bags = list((tmp_path / 'bags').iterdir())
    assert len(bags) == 1, (tmp_path / 'recorder.log').read_text()
    assert not (bags[0] / 'metadata.yaml').exists()  # it really was not closed
    with open_bag(bags[0]) as reader:
        recorded = [m.header.stamp.sec - 1000 for _, m in reader.decoded_messages(
            topics=['/kill_test'])]
    must_have = [i for i, sent_ns in sent if sent_ns < kill_ns - 100_000_000]
    assert len(must_have) > 100
    missing = sorted(set(must_have) - set(recorded))
    assert not missing, f'{len(missing)} messages older than 100 ms lost: {missing[:10]}'
    assert recorded == sorted(recorded)


def test_ctrl_c_closes_the_bag_cleanly(rclpy_context, tmp_path):
    """The executable records at once; SIGINT ends it with status 0 and a complete bag."""
    process = subprocess.Popen(
        [sys.executable, '-m', 'periwave_ros.bag_recorder', '--ros-args',
         '-p', f'output_dir:={tmp_path}', '-p', 'discovery_period:=0.1'],
        env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    talker = rclpy.create_node('sigint_talker', context=rclpy_context)
    pub = talker.create_publisher(JointState, 'joint_targets', 100)  # a default topic
    try:
        wait_for(lambda: pub.get_subscription_count() > 0, 30, 'the recorder to subscribe')
        for index in range(20):
            pub.publish(joint_state(index))
            time.sleep(0.002)
        time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
        talker.destroy_node()
    assert process.returncode == 0, output
    bag_dir = next(tmp_path.iterdir())
    assert f'recording to {bag_dir}' in output and f'bag written: {bag_dir}' in output
    assert (bag_dir / 'metadata.yaml').is_file()
    with open_bag(bag_dir) as reader:
        assert reader.complete
        assert reader.topics()['/joint_targets'].message_count == 20


# -- player -------------------------------------------------------------------------------

def write_test_bag(bag_dir, *, spacing_ns=15_000_000, count=30):
    """Write a bag with a played topic, a topic nobody listens to, and two motor topics."""
    writer = BagWriter(bag_dir)
    reliable = ('- history: keep_last\n  depth: 10\n  reliability: reliable\n'
                '  durability: volatile\n  deadline:\n    sec: 0\n    nsec: 0\n'
                '  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: automatic\n'
                '  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n'
                '  avoid_ros_namespace_conventions: false')
    for topic, type_name in (('/play_js', 'sensor_msgs/msg/JointState'),
                             ('/play_pose', 'geometry_msgs/msg/PoseStamped'),
                             ('/joint_targets', 'sensor_msgs/msg/JointState'),
                             ('/robot/motor_goals', 'sensor_msgs/msg/JointState')):
        writer.add_topic(topic, type_name, offered_qos_profiles=reliable)
    start = 1_700_000_000_000_000_000
    recorded = []
    for index in range(count):
        log_ns = start + index * spacing_ns
        data = serialize_message(joint_state(index))
        writer.write('/play_js', data, log_ns)
        recorded.append((log_ns, data))
        writer.write('/joint_targets', data, log_ns + 1)
        writer.write('/robot/motor_goals', data, log_ns + 2)
        if index % 3 == 0:
            writer.write('/play_pose', serialize_message(PoseStamped()), log_ns + 3)
    writer.close()
    return recorded


@pytest.mark.parametrize('rate', [1.0, 2.0])
def test_player_replays_with_timing_and_refuses_motor_topics(rclpy_context, tmp_path, rate):
    recorded = write_test_bag(tmp_path / 'bag')
    listener = rclpy.create_node('play_listener', context=rclpy_context)
    received = []
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    listener.create_subscription(JointState, '/replay/play_js',   # under topic_prefix
                                 lambda data, info: received.append((data, info)), qos,
                                 raw=True)
    motor = []
    for topic in ('/joint_targets', '/robot/motor_goals'):
        listener.create_subscription(JointState, topic, motor.append, qos)
    player = BagPlayer(context=rclpy_context, parameter_overrides=[
        Parameter('bag', value=str(tmp_path / 'bag')),
        Parameter('rate', value=rate), Parameter('prefix_topics', value='all'),
        Parameter('wait_for_subscribers_timeout', value=1.0)])
    try:
        assert player.load() == ['/play_js', '/play_pose']
        with Spinner(rclpy_context, player, listener):
            started = time.monotonic()
            player.start()
            wait_for(player.done.done, 15, 'the end of playback')
            elapsed = time.monotonic() - started
            wait_for(lambda: len(received) >= len(recorded), 2, 'the last messages')
            # nobody listens to /play_pose: the player waited its bounded 1 s, then started
            assert 1.0 <= elapsed < 8.0
            assert listener.get_publishers_info_by_topic('/joint_targets') == []
            assert listener.get_publishers_info_by_topic('/robot/motor_goals') == []
    finally:
        player.close()
        player.destroy_node()
        listener.destroy_node()
    assert player.done.result() == 0
    assert motor == []
    assert [data for data, _ in received] == [data for _, data in recorded]
    offsets = sorted(info['source_timestamp'] - log / rate
                     for (_, info), (log, _) in zip(received, recorded))
    median = offsets[len(offsets) // 2]
    errors = sorted(abs(offset - median) * 1e-9 for offset in offsets)
    assert errors[len(errors) // 2] <= TIMING_MEDIAN_S, errors
    assert errors[-1] <= TIMING_MAX_S, errors


def run_player(bag, *extra):
    return subprocess.run(
        [sys.executable, '-m', 'periwave_ros.bag_player', '--ros-args', '-p', f'bag:={bag}',
         '-p', 'wait_for_subscribers_timeout:=0.0', *extra],
        env=subprocess_env(), capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize('damage', [
    'truncated',   # cut in the middle of a chunk, as a crash or a copy gone wrong leaves it
    'garbage',     # a chunk's bytes overwritten: the CRC check fails
])
def test_player_reports_a_broken_bag_clearly(tmp_path, damage):
    write_test_bag(tmp_path / 'bag', count=200)
    path = mcap_file(tmp_path / 'bag')
    data = bytearray(path.read_bytes())
    if damage == 'truncated':
        data = data[:len(data) * 2 // 3]
    else:
        middle = len(data) // 2
        data[middle:middle + 64] = b'\xff' * 64
    broken = tmp_path / f'{damage}.mcap'
    broken.write_bytes(bytes(data))
    result = run_player(broken)
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert str(broken) in output and 'offset' in output, output
    assert 'Traceback' not in output, output


# -- hard stops, replays into a live domain, playback errors (issue 10) ---------------------

def test_start_on_a_full_disk_leaves_no_empty_bag(rclpy_context, tmp_path):
    """~/start on a full disk answers why, and leaves no directory with a 0-byte .mcap."""

    class NoSpace:

        def __init__(self, path):
            self._file = open(path, 'xb', buffering=0)

        def write(self, data):
            raise OSError(errno.ENOSPC, 'No space left on device')

        def __getattr__(self, name):
            return getattr(self._file, name)

    recorder = BagRecorder(
        context=rclpy_context,
        writer_factory=lambda path, **kwargs: BagWriter(path, opener=NoSpace, **kwargs),
        parameter_overrides=[Parameter('output_dir', value=str(tmp_path / 'bags'))])
    operator = rclpy.create_node('full_start_operator', context=rclpy_context)
    try:
        with Spinner(rclpy_context, recorder, operator):
            answer = call(operator, Trigger, '/bag_recorder/start', Trigger.Request())
    finally:
        recorder.destroy_node()
        operator.destroy_node()
    assert not answer.success and 'No space left' in answer.message, answer.message
    assert list((tmp_path / 'bags').iterdir()) == []


def write_live_state_bag(bag_dir, count=20):
    """Write what a stopped robot publishes: bridge_state ready, old motor_states."""
    writer = BagWriter(bag_dir)
    latched = ('- history: keep_last\n  depth: 1\n  reliability: reliable\n'
               '  durability: transient_local\n  deadline:\n    sec: 0\n    nsec: 0\n'
               '  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: automatic\n'
               '  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n'
               '  avoid_ros_namespace_conventions: false')
    writer.add_topic('/bridge_state', 'std_msgs/msg/String', offered_qos_profiles=latched)
    writer.add_topic('/motor_states', 'sensor_msgs/msg/JointState')
    writer.add_topic('/motor_goals', 'sensor_msgs/msg/JointState')
    start = 1_700_000_000_000_000_000
    writer.write('/bridge_state', serialize_message(String(data='ready')), start)
    for index in range(count):
        writer.write('/motor_states', serialize_message(joint_state(index)),
                     start + (index + 1) * 10_000_000)
    writer.close()


def test_replay_reaches_no_live_node_by_default(rclpy_context, tmp_path):
    """A replayed bridge_state 'ready' does not pause a live gait; old motor_states stay out."""
    from periwave_ros.gait_generator import GaitGeneratorNode
    write_live_state_bag(tmp_path / 'bag')
    gait = GaitGeneratorNode(context=rclpy_context,
                             parameter_overrides=[Parameter('autostart', value=True)])
    listener = rclpy.create_node('live_listener', context=rclpy_context)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    live, replayed, gait_states = [], [], []
    listener.create_subscription(String, '/bridge_state', live.append, latched)
    listener.create_subscription(JointState, '/motor_states', live.append, 10)
    listener.create_subscription(String, '/replay/bridge_state', replayed.append, latched)
    listener.create_subscription(JointState, '/replay/motor_states', replayed.append, 100)
    listener.create_subscription(String, '/gait_state', lambda m: gait_states.append(m.data),
                                 latched)
    player = BagPlayer(context=rclpy_context, parameter_overrides=[
        Parameter('bag', value=str(tmp_path / 'bag')),
        Parameter('wait_for_subscribers_timeout', value=5.0)])
    try:
        assert player.load() == ['/bridge_state', '/motor_states']   # motor_goals refused
        with Spinner(rclpy_context, player, gait, listener):
            wait_for(lambda: gait_states and gait_states[-1] in ('ramping_in', 'running'), 10,
                     'the live gait to walk')
            player.start()
            wait_for(player.done.done, 15, 'the end of playback')
            time.sleep(0.5)
            assert live == []                  # nothing reached the live topics
            assert 'paused' not in gait_states, gait_states
            wait_for(lambda: len(replayed) == 21, 5, 'the replay under /replay')
    finally:
        player.close()
        for node in (player, gait, listener):
            node.destroy_node()
    assert player.done.result() == 0
    assert replayed[0].data == 'ready'


def test_allowed_motor_goals_are_restamped_and_followed_through_the_slew(
        rclpy_context, tmp_path):
    """allow_motor_topics: a live bridge on the virtual bus follows the replayed goals."""
    from periwave_ros.core import bridge_logic as bl
    from periwave_ros.core import control_table as ct
    from periwave_ros.core.virtual_bus import VirtualBus
    from periwave_ros.dynamixel_bridge import DynamixelBridgeNode
    ids = tuple(range(1, 9))
    names = [f'motor{i}' for i in ids]
    target = 0.3    # rad, from 0: a jump the bridge must slew, not rush
    writer = BagWriter(tmp_path / 'bag')
    writer.add_topic('/motor_goals', 'sensor_msgs/msg/JointState')
    start = 1_700_000_000_000_000_000
    for index in range(150):   # 1.5 s of goals at 100 Hz, stamped in 2023
        msg = JointState(name=names, position=[target] * 8)
        msg.header.stamp.sec = start // 10**9 + index // 100
        msg.header.stamp.nanosec = (index % 100) * 10_000_000
        writer.write('/motor_goals', serialize_message(msg), start + index * 10_000_000)
    writer.close()
    bus = VirtualBus(ids, reboot_time=0.05).start()
    calibration = str(tmp_path / 'calibration.yaml')
    zero = {f'motor{i}': bus.axis(i).register(ct.PRESENT_POSITION) for i in ids}
    bl.save_calibration(calibration, [bl.Motor(f'motor{i}', i, -1, 1) for i in ids], zero)
    bridge = DynamixelBridgeNode(context=rclpy_context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {
            'port': bus.device_path, 'calibration_file': calibration,
            'torque_policy': 'on_start', 'control_rate': 50.0, 'command_timeout': 0.5,
            'goal_catch_up_speed': 0.5, 'packet_timeout_margin': 0.05}.items()])
    states = []
    listener = rclpy.create_node('goal_listener', context=rclpy_context)
    listener.create_subscription(JointState, '/motor_states', states.append, 100)
    player = BagPlayer(context=rclpy_context, parameter_overrides=[
        Parameter('bag', value=str(tmp_path / 'bag')),
        Parameter('allow_motor_topics', value=True),
        Parameter('wait_for_subscribers_timeout', value=5.0)])
    try:
        bridge.start()
        assert player.load() == ['/motor_goals']
        with Spinner(rclpy_context, bridge, player, listener):
            wait_for(lambda: states, 10, 'motor_states of the live bridge')
            player.start()
            wait_for(player.done.done, 15, 'the end of playback')
            time.sleep(0.2)
            samples = [(s.header.stamp.sec + s.header.stamp.nanosec * 1e-9, s.position[0])
                       for s in states]
    finally:
        player.close()
        for node in (player, bridge, listener):
            node.destroy_node()
        bus.close()
    assert player.done.result() == 0
    final = samples[-1][1]
    assert final == pytest.approx(target, abs=0.05), samples[-20:]
    # through the slew: 0.5 rad/s until the gap is under goal_jump_threshold (0.1 rad), so
    # 0.2 rad take >= 0.4 s (>= 0.3 s allowed here); rushed at the profile velocity, 0.04 s
    moved = next(t for t, angle in samples if angle > 0.005)
    near = next(t for t, angle in samples if angle > target - 0.1)
    assert near - moved >= 0.3, samples


def test_player_on_a_bag_without_messages_exits_with_a_message(tmp_path):
    writer = BagWriter(tmp_path / 'empty')
    writer.add_topic('/play_js', 'sensor_msgs/msg/JointState')
    writer.close()
    result = subprocess.run(
        [sys.executable, '-m', 'periwave_ros.bag_player', '--ros-args',
         '-p', f'bag:={tmp_path / "empty"}', '-p', 'wait_for_subscribers_timeout:=0.0'],
        env=subprocess_env(), capture_output=True, text=True, timeout=30)
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    assert 'holds no messages' in output and 'Traceback' not in output, output


def test_an_error_in_the_playback_thread_ends_the_player(rclpy_context, tmp_path):
    """A failure while playing (here: its publisher destroyed) ends playback with status 3."""
    write_test_bag(tmp_path / 'bag', count=200)
    player = BagPlayer(context=rclpy_context, parameter_overrides=[
        Parameter('bag', value=str(tmp_path / 'bag')), Parameter('topics', value=['/play_js']),
        Parameter('wait_for_subscribers_timeout', value=0.0)])
    try:
        player.load()
        with Spinner(rclpy_context, player):
            player.start()
            wait_for(lambda: player.published_count > 5, 10, 'playback to run')
            player.destroy_publisher(player._topic_publishers['/play_js'])
            wait_for(player.done.done, 10, 'the player to end')
    finally:
        player.close()
        player.destroy_node()
    assert player.done.result() == 3
    assert player.error is not None


@pytest.mark.parametrize('prefix, ok', [
    ('/replay', True), ('', True), ('/lab/replay_2', True),
    ('replay', False), ('/replay/', False), ('//x', False), ('/2x', False), ('/a b', False),
])
def test_topic_prefix_is_checked(prefix, ok):
    assert (R.check_topic_prefix(prefix) == '') is ok
    assert R.replay_name('/motor_states', prefix if ok else '') in (
        '/motor_states', prefix + '/motor_states')


@pytest.mark.parametrize('offset, played', [('1.0e+6', False), ('0.435', True)])
def test_a_start_offset_past_the_end_is_refused_with_the_duration(tmp_path, offset, played):
    """30 messages 15 ms apart last 0.435 s (+3 ns): an offset beyond plays nothing."""
    write_test_bag(tmp_path / 'bag')
    result = run_player(tmp_path / 'bag', '-p', f'start_offset:={offset}',
                        '-p', 'topics:=[/play_js]')
    output = result.stdout + result.stderr
    if played:   # the last message is at the offset: it is played
        assert result.returncode == 0 and 'playback finished (1 messages)' in output, output
    else:
        assert result.returncode == 1, output
        assert (f'start_offset 1e+06 s is past the end of {tmp_path / "bag"}, which lasts '
                '0.435 s') in output, output
        assert 'Traceback' not in output


def test_a_0_byte_mcap_is_empty_to_the_player(tmp_path):
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    result = run_player(empty)
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    assert f'nothing to play: {empty} is empty (empty.mcap has 0 bytes' in output, output
    assert 'truncated' not in output


# -- replays a lab can look at (issue 21.2) ------------------------------------------------

LAYOUT = REPO / 'share' / 'foxglove' / 'periwave_twin.json'
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)


def layout_topics():
    """Return the topics the shipped Foxglove layout shows (3D panel and plot paths)."""
    import json
    import re
    config = json.loads(LAYOUT.read_text())['configById']
    topics = set(config['3D!periwave']['topics'])
    for panel in config.values():
        for path in panel.get('paths', []):
            topics.add(re.match(r'(/[a-z_/]+)\.', path['value']).group(1))
    return topics


def write_robot_bag(bag_dir, seconds=1.0, rate_hz=50):
    """Write what a walking robot's recording holds: its joints, targets, pose and states."""
    writer = BagWriter(bag_dir)
    latched = ('- history: keep_last\n  depth: 1\n  reliability: reliable\n'
               '  durability: transient_local\n  deadline:\n    sec: 0\n    nsec: 0\n'
               '  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: automatic\n'
               '  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n'
               '  avoid_ros_namespace_conventions: false')
    for topic, type_name in (('/joint_states', 'sensor_msgs/msg/JointState'),
                             ('/joint_targets', 'sensor_msgs/msg/JointState'),
                             ('/motor_states', 'sensor_msgs/msg/JointState'),
                             ('/mocap/pose', 'geometry_msgs/msg/PoseStamped')):
        writer.add_topic(topic, type_name)
    writer.add_topic('/bridge_state', 'std_msgs/msg/String', offered_qos_profiles=latched)
    start = 1_700_000_000_000_000_000
    writer.write('/bridge_state', serialize_message(String(data='ready')), start)
    names = [f'joint{j}_{dof}' for j in range(1, 5) for dof in ('pitch', 'length')]
    for index in range(int(seconds * rate_hz)):
        log_ns = start + 1 + index * (10**9 // rate_hz)
        joints = JointState(name=names, position=[0.01 * index, 0.005] * 4)
        joints.header.stamp.sec = 1000 + index
        for offset, topic in enumerate(('/joint_states', '/joint_targets', '/motor_states')):
            writer.write(topic, serialize_message(joints), log_ns + offset)
        pose = PoseStamped()
        pose.header.frame_id = 'world'
        pose.pose.orientation.w = 1.0
        writer.write('/mocap/pose', serialize_message(pose), log_ns + 3)
    writer.close()


def start_player(bag, *extra):
    return subprocess.Popen(
        [sys.executable, '-m', 'periwave_ros.bag_player', '--ros-args', '-p', f'bag:={bag}',
         '-p', 'wait_for_subscribers_timeout:=3.0', *extra],
        env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def count_on(node, received, topics, msg_type_of):
    for topic in topics:
        received[topic] = []
        qos = LATCHED_QOS if topic.endswith('bridge_state') else 100
        node.create_subscription(msg_type_of(topic), topic, received[topic].append, qos)


def _type_of(topic):
    from visualization_msgs.msg import MarkerArray
    if topic.endswith('bridge_state'):
        return String
    return {'/mocap/pose': PoseStamped, '/robot_markers': MarkerArray}.get(topic, JointState)


def test_replay_into_a_domain_without_a_robot_uses_the_recorded_names(rclpy_context, tmp_path):
    """No acting node of ours: every topic keeps its name; live robot_markers draws the replay."""
    from periwave_ros.robot_markers import RobotMarkersNode
    write_robot_bag(tmp_path / 'bag')
    markers = RobotMarkersNode(context=rclpy_context)   # a viewer: it acts on nothing
    viewer = rclpy.create_node('foxglove_like_viewer', context=rclpy_context)
    received = {}
    shown = layout_topics()
    assert shown == {'/joint_states', '/joint_targets', '/mocap/pose', '/robot_markers'}
    count_on(viewer, received, sorted(shown | {'/bridge_state', '/motor_states'}), _type_of)
    with Spinner(rclpy_context, markers, viewer):
        player = start_player(tmp_path / 'bag')
        output, _ = player.communicate(timeout=60)
        wait_for(lambda: received['/robot_markers'], 10, 'the live markers')
    for node in (markers, viewer):
        node.destroy_node()
    assert player.returncode == 0, output
    assert 'replaying under the recorded names (no live node of ours uses them' in output
    assert '/replay' not in output and 'refusing' not in output, output
    for topic in ('/joint_states', '/joint_targets', '/motor_states', '/mocap/pose'):
        assert len(received[topic]) == 50, (topic, output)
    assert [m.data for m in received['/bridge_state']] == ['ready']


def test_replay_beside_a_live_stack_keeps_its_topics_away(rclpy_context, tmp_path):
    """A live gait and kinematics: what they use goes under /replay, motor topics refused."""
    from periwave_ros.cable_kinematics import CableKinematicsNode
    from periwave_ros.gait_generator import GaitGeneratorNode
    write_robot_bag(tmp_path / 'bag')
    gait = GaitGeneratorNode(context=rclpy_context)
    kinematics = CableKinematicsNode(context=rclpy_context)
    viewer = rclpy.create_node('replay_viewer', context=rclpy_context)
    received = {}
    count_on(viewer, received, ['/replay/bridge_state', '/replay/motor_states',
                                '/replay/joint_states', '/mocap/pose'], _type_of)
    with Spinner(rclpy_context, gait, kinematics, viewer):
        player = start_player(tmp_path / 'bag')
        wait_for(lambda: received['/mocap/pose'], 30, 'the replay')
        endpoints = {topic: sorted(i.node_name for i in viewer.get_publishers_info_by_topic(
            topic)) for topic in ('/bridge_state', '/motor_states', '/joint_states',
                                  '/joint_targets', '/mocap/pose')}
        output, _ = player.communicate(timeout=60)
    for node in (gait, kinematics, viewer):
        node.destroy_node()
    assert player.returncode == 0, output
    # only the live nodes publish what they use; the pose nobody of ours uses keeps its name
    assert endpoints == {'/bridge_state': [], '/motor_states': [],
                         '/joint_states': ['cable_kinematics'],
                         '/joint_targets': ['gait_generator'], '/mocap/pose': ['bag_player']}
    assert ('refusing to publish /joint_targets: these topics drive the motors (live nodes of '
            'ours are in the domain: /cable_kinematics, /gait_generator)') in output, output
    assert 'replaying under /replay (topic_prefix)' in output
    assert '/motor_states by /cable_kinematics, /gait_generator subscribed' in output
    assert '/joint_states by /cable_kinematics publishing' in output, output
    for topic in ('/replay/motor_states', '/replay/joint_states', '/mocap/pose'):
        assert len(received[topic]) == 50, (topic, output)
    assert [m.data for m in received['/replay/bridge_state']] == ['ready']


def test_a_topic_a_live_node_takes_up_later_is_no_longer_played(rclpy_context, tmp_path):
    """A kinematics started during the replay: motor_states stops reaching it within 0.5 s."""
    from periwave_ros.cable_kinematics import CableKinematicsNode
    write_robot_bag(tmp_path / 'bag', seconds=3.0)
    viewer = rclpy.create_node('late_viewer', context=rclpy_context)
    received = {}
    count_on(viewer, received, ['/motor_states', '/joint_states'], _type_of)
    with Spinner(rclpy_context, viewer) as spinner:
        player = start_player(tmp_path / 'bag', '-p', 'topics:=[/motor_states]')
        wait_for(lambda: len(received['/motor_states']) >= 10, 30, 'the replay')
        kinematics = CableKinematicsNode(context=rclpy_context)
        spinner.executor.add_node(kinematics)
        joined = len(received['/motor_states'])
        output, _ = player.communicate(timeout=60)
    for node in (kinematics, viewer):
        node.destroy_node()
    assert player.returncode == 0, output
    assert ('no longer replaying /motor_states: a live node of ours uses it now '
            '(/cable_kinematics subscribed)') in output, output
    # at 50 Hz: the watch runs every 0.25 s, discovery of the new node takes a moment more
    assert joined <= len(received['/motor_states']) <= joined + 50, output
    assert len(received['/motor_states']) < 150


@pytest.mark.parametrize('name, acting, source', [
    ('dynamixel_bridge', True, True), ('cable_kinematics', True, True),
    ('gait_generator', True, True), ('trial_runner', True, True), ('bringup', True, True),
    ('dynamixel_bridge_intake', True, True), ('_NODE_NAME_UNKNOWN_42', True, True),
    ('twin', False, True), ('robot_markers', False, True), ('virtual_servos', False, True),
    ('bag_player', False, False), ('bag_recorder_intake', False, False),
    ('foxglove_bridge', False, False), ('gait_generator2', False, False),
])
def test_which_live_nodes_keep_a_replay_away(name, acting, source):
    from periwave_ros.core.topic_selection import is_acting_node, is_live_source
    assert is_acting_node(name) is acting
    assert is_live_source(name) is source
