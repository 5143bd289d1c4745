"""
Tests of the pure bag core: round trips checked by independent readers, crashes, repair.

Messages are serialized with mcap_ros2's encoder (zeroed padding, so rosbags' strict size
check holds); one test also records rclpy's own serialization byte for byte. The core itself
never imports rclpy.
"""

import errno
import os
from pathlib import Path
import struct
import subprocess
import sys
import textwrap
import time

from harness import sigkill_now
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2._dynamic import serialize_dynamic
from periwave_ros.bag_tool import main as bag_tool
from periwave_ros.core.bag import (
    BagFormatError,
    BagWriteError,
    BagWriter,
    full_definition,
    MsgDefinitionError,
    open_bag,
    parameter_snapshot,
    parameter_timeline,
    parse_offers,
    QosOffer,
    repair_bag,
    to_arrays,
    to_csv,
)
from periwave_ros.core.bag.msgdefs import SECTION_RULE
import pytest
from rosbags.rosbag2 import Reader as RosbagsReader
from rosbags.typesys import get_typestore, Stores
import yaml

REPO = Path(__file__).resolve().parents[1]
JOINT_STATE = 'sensor_msgs/msg/JointState'
T0 = 1_700_000_000_000_000_000
JOINTS = ['m1', 'm2', 'm3']


def _encoder(type_name):
    return serialize_dynamic(type_name, full_definition(type_name))[type_name]


def joint_state_bytes(i: int) -> bytes:
    """Serialize JointState number ``i`` (stamp T0 + i ms, positions i*0.1 + joint index)."""
    stamp_ns = T0 + i * 1_000_000
    return _encoder(JOINT_STATE)({
        'header': {'stamp': {'sec': stamp_ns // 10**9, 'nanosec': stamp_ns % 10**9},
                   'frame_id': ''},
        'name': JOINTS, 'position': [i * 0.1 + j for j in range(len(JOINTS))],
        'velocity': [0.5] * 3, 'effort': []})


def write_joint_bag(bag_dir: Path, n: int, **kwargs) -> Path:
    qos = [QosOffer(depth=50)]
    with BagWriter(bag_dir, **kwargs) as writer:
        writer.add_topic('/joint_states', JOINT_STATE, offered_qos_profiles=qos)
        for i in range(n):
            writer.write('/joint_states', joint_state_bytes(i), T0 + i * 1_000_000 + 7,
                         T0 + i * 1_000_000)
            if i % 37 == 0:
                writer.flush()
        writer.write_metadata('trial', {'trial_id': 'T-42', 'operator': 'ci'})
    return bag_dir


# --- message definitions -----------------------------------------------------------------

def test_full_definition_has_nested_sections_like_rosbag2():
    text = full_definition(JOINT_STATE)
    own = (Path(sys.prefix) / 'share/sensor_msgs/msg/JointState.msg')
    if own.is_file():
        assert text.startswith(own.read_text())
    sections = [line[len('MSG: '):] for line in text.splitlines() if line.startswith('MSG: ')]
    assert sections == ['std_msgs/Header', 'builtin_interfaces/Time']
    assert f'\n{SECTION_RULE}\nMSG: std_msgs/Header\n' in text
    assert len(SECTION_RULE) == 80 and set(SECTION_RULE) == {'='}
    assert full_definition(JOINT_STATE) is text  # cached


def test_unknown_type_raises_msg_definition_error():
    with pytest.raises(MsgDefinitionError, match='no_such_pkg'):
        full_definition('no_such_pkg/msg/Nothing')


# --- round trip -----------------------------------------------------------------------------

def test_round_trip_with_mcap_and_rosbags_readers(tmp_path):
    n = 300
    bag = write_joint_bag(tmp_path / 'trial', n)
    mcap_file = bag / 'trial_0.mcap'
    assert sorted(p.name for p in bag.iterdir()) == ['metadata.yaml', 'trial_0.mcap']

    # 1. the mcap library, through the summary
    with open(mcap_file, 'rb') as handle:
        reader = make_reader(handle)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert summary.statistics.message_count == n
        (channel,) = summary.channels.values()
        assert channel.message_encoding == 'cdr'
        assert parse_offers(channel.metadata['offered_qos_profiles'])[0].depth == 50
        assert 'topic_type_hash' in channel.metadata
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == 'ros2msg' and schema.name == JOINT_STATE
        assert b'MSG: std_msgs/Header' in schema.data
        assert b'MSG: builtin_interfaces/Time' in schema.data
        log_times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
        assert log_times == [T0 + i * 1_000_000 + 7 for i in range(n)]  # file order = time
        names = [m.name for m in reader.iter_metadata()]
        assert 'trial' in names and 'rosbag2' in names

    # 2. the mcap library, streaming with CRC checks (what `mcap doctor` walks)
    with open(mcap_file, 'rb') as handle:
        stream_times = [r.log_time for r in StreamReader(handle, validate_crcs=True).records
                        if type(r).__name__ == 'Message']
    assert stream_times == sorted(stream_times) and len(stream_times) == n

    # 3. rosbags, through metadata.yaml, and its own CDR deserializer
    store = get_typestore(Stores.ROS2_JAZZY)
    with RosbagsReader(bag) as rb:
        assert rb.message_count == n
        (conn,) = rb.connections
        assert conn.msgtype == JOINT_STATE and conn.msgcount == n
        assert conn.ext.offered_qos_profiles[0].depth == 50
        stamps = []
        for i, (_, timestamp, raw) in enumerate(rb.messages()):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            assert timestamp == T0 + i * 1_000_000 + 7
            assert list(msg.name) == JOINTS
            assert msg.position[0] == pytest.approx(i * 0.1)
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    assert stamps == [T0 + i * 1_000_000 for i in range(n)]

    # 4. our reader, decoding with the schema stored in the file
    with open_bag(bag) as ours:
        assert ours.complete and not ours.truncated
        assert ours.topics()['/joint_states'].message_count == n
        assert ours.start_time_ns == T0 + 7 and ours.end_time_ns == T0 + (n - 1) * 10**6 + 7
        decoded = list(ours.decoded_messages())
        assert [raw.publish_time_ns for raw, _ in decoded] == [T0 + i * 10**6 for i in range(n)]
        assert decoded[5][1].header.stamp.nanosec == 5_000_000
        assert ours.metadata()['trial'] == {'trial_id': 'T-42', 'operator': 'ci'}


def test_rclpy_serialized_bytes_round_trip_exactly(tmp_path):
    # rclpy is a test requirement (the core itself never imports it): no skip here
    from rclpy import serialization
    import sensor_msgs.msg as sensor_msgs
    sent = []
    with BagWriter(tmp_path / 'r') as writer:
        writer.add_topic('/joint_states', JOINT_STATE)
        for i in range(20):
            msg = sensor_msgs.JointState(name=JOINTS, position=[i * 1.0, 2.0, 3.0])
            msg.header.stamp.sec = i
            data = bytes(serialization.serialize_message(msg))
            sent.append(data)
            writer.write('/joint_states', data, T0 + i)
    with open_bag(tmp_path / 'r') as reader:
        got = [m.data for m in reader.messages()]
        decoded = [d for _, d in reader.decoded_messages()]
    assert got == sent
    back = serialization.deserialize_message(got[7], sensor_msgs.JointState)
    assert back.header.stamp.sec == 7 and list(back.position) == [7.0, 2.0, 3.0]
    assert decoded[7].position == [7.0, 2.0, 3.0]


def test_metadata_yaml_is_rosbag2_version_9(tmp_path):
    bag = write_joint_bag(tmp_path / 'b', 10)
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['message_count'] == 10
    assert info['relative_file_paths'] == ['b_0.mcap']
    assert info['starting_time']['nanoseconds_since_epoch'] == T0 + 7
    assert info['duration']['nanoseconds'] == 9 * 1_000_000
    (topic,) = info['topics_with_message_count']
    assert topic['message_count'] == 10
    # version 9: QoS as a YAML list with policy names, not a string
    assert topic['topic_metadata']['offered_qos_profiles'][0]['reliability'] == 'reliable'
    assert info['custom_data'] == {'trial_id': 'T-42', 'operator': 'ci'}
    assert info['files'][0]['message_count'] == 10 and info['ros_distro'] == 'jazzy'


def test_split_continues_the_bag_in_a_new_file(tmp_path):
    with BagWriter(tmp_path / 's') as writer:
        writer.add_topic('/joint_states', JOINT_STATE)
        for i in range(10):
            writer.write('/joint_states', joint_state_bytes(i), T0 + i)
        assert writer.split().name == 's_1.mcap'
        for i in range(10, 25):
            writer.write('/joint_states', joint_state_bytes(i), T0 + i)
    with RosbagsReader(tmp_path / 's') as rb:
        assert rb.message_count == 25
        assert [t for _, t, _ in rb.messages()] == [T0 + i for i in range(25)]
    with open_bag(tmp_path / 's') as ours:
        assert [p.name for p in ours.files] == ['s_0.mcap', 's_1.mcap']
        assert ours.topics()['/joint_states'].message_count == 25


def test_late_messages_are_sorted_or_clamped(tmp_path):
    with BagWriter(tmp_path / 'o', flush_period_s=10.0) as writer:
        writer.add_topic('/joint_states', JOINT_STATE)
        for t in (T0 + 30, T0 + 10, T0 + 20):       # out of order within one flush: sorted
            writer.write('/joint_states', joint_state_bytes(0), t)
        writer.flush()
        writer.write('/joint_states', joint_state_bytes(1), T0 + 5)   # older than disk: clamped
        assert writer.clamped_count == 1
    with open(tmp_path / 'o' / 'o_0.mcap', 'rb') as handle:
        times = [m.log_time for _, _, m in make_reader(handle).iter_messages(
            log_time_order=False)]
    assert times == [T0 + 10, T0 + 20, T0 + 30, T0 + 30]


def test_refuses_to_overwrite_a_bag(tmp_path):
    write_joint_bag(tmp_path / 'x', 3)
    with pytest.raises(BagWriteError, match='refusing'):
        BagWriter(tmp_path / 'x')


def test_unknown_topic_and_closed_writer_raise(tmp_path):
    writer = BagWriter(tmp_path / 'u')
    with pytest.raises(BagWriteError, match='/nope'):
        writer.write('/nope', b'', T0)
    writer.close()
    with pytest.raises(BagWriteError, match='closed'):
        writer.add_topic('/a', JOINT_STATE)


def test_core_never_imports_rclpy():
    code = ('import sys, periwave_ros.core.bag, periwave_ros.bag_tool; '
            "sys.exit('rclpy' in sys.modules)")
    result = subprocess.run([sys.executable, '-c', code], cwd=REPO, capture_output=True,
                            env={**os.environ, 'PYTHONPATH': str(REPO)}, timeout=60)
    assert result.returncode == 0, result.stderr.decode()


def test_core_touches_no_private_name_of_mcap():
    """Only mcap's public API: no name-mangled attribute, no ``mcap._module`` (issue 22)."""
    import ast
    import re
    for path in sorted((REPO / 'periwave_ros' / 'core' / 'bag').glob('*.py')):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                assert not re.search(r'(^|\.)_', node.module), f'{path.name}: {node.module}'
            names = [node.attr] if isinstance(node, ast.Attribute) else \
                [node.value] if isinstance(node, ast.Constant) and isinstance(
                    node.value, str) else []
            for name in names:
                assert not re.fullmatch(r'_[A-Za-z]\w*__\w+', name), f'{path.name}: {name}'


# --- crash safety ---------------------------------------------------------------------------

CHILD = textwrap.dedent("""
    import sys, time
    from periwave_ros.core.bag import BagWriter
    writer = BagWriter(sys.argv[1], flush_period_s=0.05)
    writer.add_topic('/counter', 'std_msgs/msg/UInt32')
    i = 0
    while True:
        now = time.time_ns()
        writer.write('/counter', bytes([0, 1, 0, 0]) + i.to_bytes(4, 'little'), now)
        i += 1
        if i == 100:
            print('running', flush=True)
        time.sleep(0.002)
""")


def test_sigkill_loses_at_most_the_last_100_ms_and_repair_completes_the_bag(tmp_path):
    bag = tmp_path / 'killed'
    child = subprocess.Popen([sys.executable, '-c', CHILD, str(bag)], cwd=REPO,
                             env={**os.environ, 'PYTHONPATH': str(REPO)},
                             stdout=subprocess.PIPE)
    try:
        assert child.stdout.readline().strip() == b'running'
        time.sleep(0.7)
        kill_ns = sigkill_now(child)
    finally:
        if child.poll() is None:
            child.kill()
    assert not (bag / 'metadata.yaml').exists()
    with open_bag(bag) as reader:
        assert reader.truncated
        messages = list(reader.messages())
    counters = [int.from_bytes(m.data[4:8], 'little') for m in messages]
    assert counters == list(range(len(counters)))          # a gapless prefix, in order
    assert messages[-1].log_time_ns >= kill_ns - 100_000_000, (
        f'lost {(kill_ns - messages[-1].log_time_ns) / 1e6:.1f} ms before the kill')

    report = repair_bag(bag)
    assert report.repaired and report.message_count == len(messages)
    assert not list(bag.glob('*.orig'))
    with RosbagsReader(bag) as rb:
        assert rb.message_count == len(messages)
        assert [t for _, t, _ in rb.messages()] == [m.log_time_ns for m in messages]
    with open(bag / 'killed_0.mcap', 'rb') as handle:
        summary = make_reader(handle).get_summary()
        assert summary.statistics.message_count == len(messages)
    with open_bag(bag) as reader:
        assert reader.complete and reader.message_count == len(messages)


class _FillingDisk:
    """A file that takes ``capacity`` bytes, then fails like a full disk (ENOSPC)."""

    def __init__(self, path: Path, capacity: int):
        self._file = open(path, 'xb', buffering=0)
        self.capacity = capacity

    def write(self, data):
        room = self.capacity - self._file.tell()
        if len(data) > room:
            self._file.write(bytes(data[:max(room, 0)]))
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._file.write(data)

    def __getattr__(self, name):
        return getattr(self._file, name)


def test_disk_full_raises_bag_write_error_and_keeps_what_was_written(tmp_path):
    writer = BagWriter(tmp_path / 'full', opener=lambda p: _FillingDisk(p, 20_000))
    writer.add_topic('/joint_states', JOINT_STATE)
    flushed = 0
    with pytest.raises(BagWriteError) as caught:
        for i in range(10_000):
            writer.write('/joint_states', joint_state_bytes(i), T0 + i)
            writer.flush()
            flushed = i + 1
    assert 'full_0.mcap' in str(caught.value) and 'No space left' in str(caught.value)
    with pytest.raises(BagWriteError):
        writer.write('/joint_states', joint_state_bytes(0), T0)
    writer.close()                       # the error was already raised: close is quiet
    assert flushed > 10
    with open_bag(tmp_path / 'full' / 'full_0.mcap') as reader:
        counts = [m.log_time_ns - T0 for m in reader.messages()]
    assert counts == list(range(flushed))


# --- truncated and malformed files ---------------------------------------------------------

def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of the top-level records, walked independently of the core."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from('<BQ', data, pos)
        out.append((op, pos, pos + 9 + length))
        if op == 0x02:
            break
        pos += 9 + length
    return out


@pytest.fixture(scope='module')
def sample_file(tmp_path_factory):
    bag = write_joint_bag(tmp_path_factory.mktemp('sample') / 'sample', 120,
                          flush_period_s=0.05)
    data = (bag / 'sample_0.mcap').read_bytes()
    records = _records(data)
    chunks = [r for r in records if r[0] == 0x06]
    assert len(chunks) >= 3
    return data, records, chunks


def _cut(name, data, records, chunks):
    """Return the cut offset of one named case."""
    data_end = next(r for r in records if r[0] == 0x0F)
    footer = next(r for r in records if r[0] == 0x02)
    return {
        'empty file': 0,
        'inside the magic': 5,
        'right after the magic': 8,
        'inside the header': 15,
        'inside the first chunk': chunks[0][1] + 40,
        'right after the first chunk': chunks[0][2],
        'inside a message index': chunks[1][2] + 5,
        'between two chunks': chunks[2][1],
        'one byte short of the last chunk': chunks[-1][2] - 1,
        'inside the summary': data_end[2] + 30,
        'inside the footer': footer[1] + 10,
        'inside the closing magic': len(data) - 3,
    }[name]


@pytest.mark.parametrize('case, survives', [
    ('empty file', 'none'),               # killed before the first write reached the OS
    ('inside the magic', 'none'),
    ('right after the magic', 'none'),
    ('inside the header', 'none'),
    ('inside the first chunk', 'none'),   # the chunk being written is lost, nothing else
    ('right after the first chunk', 'some'),
    ('inside a message index', 'some'),   # the index is lost, but its chunk is complete
    ('between two chunks', 'some'),
    ('one byte short of the last chunk', 'some'),
    ('inside the summary', 'all'),        # every message is already in the data section
    ('inside the footer', 'all'),
    ('inside the closing magic', 'all'),
])
def test_truncated_file_reads_its_complete_prefix(
        tmp_path, sample_file, case, survives, capsys):
    data, records, chunks = sample_file
    cut = _cut(case, data, records, chunks)
    path = tmp_path / 'cut.mcap'
    path.write_bytes(data[:cut])
    with open_bag(path) as reader:
        assert reader.truncated and reader.truncated_at <= cut
        got = [m.log_time_ns - T0 - 7 for m in reader.messages()]
    expected = _messages_in_chunks(data, [c for c in chunks if c[2] <= cut])
    assert got == [i * 1_000_000 for i in range(expected)]
    assert {'none': expected == 0, 'some': 0 < expected < 120, 'all': expected == 120}[survives]
    assert bag_tool(['info', str(path)]) == 0
    said = 'Empty:             yes' if cut == 0 else 'Truncated:         yes'  # 0 bytes: empty
    assert said in capsys.readouterr().out


def _messages_in_chunks(data: bytes, chunks) -> int:
    """Count the message records inside the given (uncompressed) chunks."""
    total = 0
    for _, start, _ in chunks:
        body_start = start + 9 + 28
        (comp_len,) = struct.unpack_from('<I', data, body_start)
        (size,) = struct.unpack_from('<Q', data, body_start + 4 + comp_len)
        body = data[body_start + 4 + comp_len + 8:body_start + 4 + comp_len + 8 + size]
        total += sum(1 for op, _, _ in _records(b'\x00' * 8 + body) if op == 0x05)
    return total


@pytest.mark.parametrize('case', [
    'bad magic',            # not an MCAP file at all
    'flipped chunk byte',   # chunk data corrupted: CRC mismatch
    'unknown opcode',       # a record header that is no MCAP record
])
def test_garbage_raises_bag_format_error_with_offset(tmp_path, sample_file, case, capsys):
    data, records, chunks = sample_file
    broken = bytearray(data)
    if case == 'bad magic':
        broken[:8], where = b'GARBAGE!', 0
    elif case == 'flipped chunk byte':
        broken[chunks[1][2] - 20] ^= 0xFF
        where = chunks[1][1]
        broken = broken[:chunks[-1][2]]          # no summary: the scan must notice
    else:
        broken[chunks[1][1]] = 0x42
        where = chunks[1][1]
        broken = broken[:chunks[-1][2]]
    path = tmp_path / 'bad.mcap'
    path.write_bytes(bytes(broken))
    with pytest.raises(BagFormatError) as caught:
        with open_bag(path) as reader:
            list(reader.messages())
    assert caught.value.offset == where and caught.value.path == path
    assert f'byte offset {where}' in str(caught.value)
    assert bag_tool(['info', str(path)]) == 2
    err = capsys.readouterr().err
    assert 'bad.mcap' in err and 'Traceback' not in err


def test_directory_without_metadata_yaml_opens(tmp_path):
    bag = write_joint_bag(tmp_path / 'nometa', 20)
    (bag / 'metadata.yaml').unlink()
    with open_bag(bag) as reader:
        assert not reader.has_metadata_yaml and reader.message_count == 20


# --- offline export -------------------------------------------------------------------------

def _param_event(stamp_ns: int, node: str, name: str, value: float) -> bytes:
    return _encoder('rcl_interfaces/msg/ParameterEvent')({
        'stamp': {'sec': stamp_ns // 10**9, 'nanosec': stamp_ns % 10**9},
        'node': node, 'new_parameters': [], 'deleted_parameters': [],
        'changed_parameters': [{'name': name, 'value': {
            'type': 3, 'bool_value': False, 'integer_value': 0, 'double_value': value,
            'string_value': '', 'byte_array_value': [], 'bool_array_value': [],
            'integer_array_value': [], 'double_array_value': [], 'string_array_value': []}}]})


@pytest.fixture
def analysis_bag(tmp_path):
    bag = tmp_path / 'analysis'
    diag = _encoder('diagnostic_msgs/msg/DiagnosticArray')
    with BagWriter(bag) as writer:
        for topic, type_name in (('/joint_states', JOINT_STATE),
                                 ('/wave_speed', 'std_msgs/msg/Float64'),
                                 ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'),
                                 ('/parameter_events', 'rcl_interfaces/msg/ParameterEvent'),
                                 ('/pose', 'geometry_msgs/msg/PoseStamped')):
            writer.add_topic(topic, type_name)
        name, data = parameter_snapshot('/gait_generator',
                                        {'amplitude_deg': 30.0, 'modules': [1, 2, 3]},
                                        time_ns=T0)
        writer.write_metadata(name, data)
        pose = _encoder('geometry_msgs/msg/PoseStamped')
        for i in range(5):
            t = T0 + i * 10**7
            writer.write('/joint_states', joint_state_bytes(i), t)
            writer.write('/wave_speed', _encoder('std_msgs/msg/Float64')({'data': i / 2}), t)
            writer.write('/diagnostics', diag({
                'header': {'stamp': {'sec': 1, 'nanosec': i}, 'frame_id': ''},
                'status': [{'level': 0, 'name': 'bus', 'message': 'ok', 'hardware_id': 'u2d2',
                            'values': [{'key': 'latency_ms', 'value': str(1.5 + i)},
                                       {'key': 'port', 'value': '/dev/ttyUSB0'}]}]}), t)
            writer.write('/pose', pose({
                'header': {'stamp': {'sec': 2, 'nanosec': i}, 'frame_id': 'world'},
                'pose': {'position': {'x': float(i), 'y': 0.0, 'z': 0.0},
                         'orientation': {'x': 0.0, 'y': 0.0, 'z': 0.0, 'w': 1.0}}}), t)
        writer.write('/parameter_events',
                     _param_event(T0 + 3 * 10**7, '/gait_generator', 'amplitude_deg', 25.0),
                     T0 + 3 * 10**7 + 5)
    return bag


def test_to_arrays_per_type(analysis_bag):
    arrays = to_arrays(analysis_bag)
    joints = arrays['/joint_states']
    assert joints['m2.position'].tolist() == pytest.approx([1.0 + i * 0.1 for i in range(5)])
    assert joints['t'].tolist() == pytest.approx([(T0 + i * 10**6) / 1e9 for i in range(5)])
    assert joints['log_time'].dtype.kind == 'i' and len(joints['m1.velocity']) == 5
    assert arrays['/wave_speed']['data'].tolist() == [0.0, 0.5, 1.0, 1.5, 2.0]
    diag = arrays['/diagnostics']
    assert diag['bus/latency_ms'].tolist() == [1.5, 2.5, 3.5, 4.5, 5.5]
    assert diag['bus/port'][0] == '/dev/ttyUSB0' and diag['bus/level'][0] == 0
    pose = arrays['/pose']
    assert pose['pose.position.x'].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert pose['header.frame_id'][0] == 'world' and pose['t'][0] == pytest.approx(2.0)


def test_parameter_timeline_joins_snapshot_and_events(analysis_bag):
    timeline = parameter_timeline(analysis_bag)
    assert [(c.node, c.name, c.value, c.source) for c in timeline] == [
        ('/gait_generator', 'amplitude_deg', 30.0, 'snapshot'),
        ('/gait_generator', 'modules', [1, 2, 3], 'snapshot'),
        ('/gait_generator', 'amplitude_deg', 25.0, 'changed'),
    ]
    assert timeline[0].time_ns == T0 and timeline[2].time_ns == T0 + 3 * 10**7
    assert timeline[2].log_time_ns == T0 + 3 * 10**7 + 5


def test_to_csv_and_cli(analysis_bag, tmp_path, capsys):
    out = tmp_path / 'csv'
    written = to_csv(analysis_bag, out)
    assert {p.name for p in written} == {'joint_states.csv', 'wave_speed.csv', 'diagnostics.csv',
                                         'parameter_events.csv', 'pose.csv', 'parameters.csv'}
    header = (out / 'joint_states.csv').read_text().splitlines()[0].split(',')
    assert header[:2] == ['log_time', 't'] and 'm3.position' in header
    params = (out / 'parameters.csv').read_text().splitlines()
    assert params[0] == 'time_ns,node,name,value,source,log_time_ns' and len(params) == 4
    assert bag_tool(['params', str(analysis_bag)]) == 0
    assert 'amplitude_deg = 25.0' in capsys.readouterr().out
    assert bag_tool(['csv', str(analysis_bag), str(tmp_path / 'csv2')]) == 0
    assert bag_tool(['info', str(analysis_bag)]) == 0
    assert 'Topic: /joint_states | Type: sensor_msgs/msg/JointState | Count: 5' in \
        capsys.readouterr().out
    assert bag_tool(['info', str(tmp_path / 'missing')]) == 2


# --- bags after a hard stop (issue 10 item 9) ------------------------------------------------

class _Disk:
    """
    A small simulated file system shared by every file of a bag (the .mcap and metadata.yaml).

    A write that does not fit writes what fits and fails with ENOSPC, as a full disk does;
    truncate gives the space back. ``capacity`` may be changed at any time (another process
    filling the disk, or space freed).
    """

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.sizes: dict[Path, int] = {}

    @property
    def used(self) -> int:
        return sum(self.sizes.values())

    def opener(self, path: Path):
        return _DiskFile(self, Path(path))


class _DiskFile:

    def __init__(self, disk: _Disk, path: Path):
        self._disk, self._path = disk, path
        self._file = open(path, 'xb', buffering=0)
        disk.sizes[path] = 0

    def write(self, data):
        room = max(self._disk.capacity - self._disk.used, 0)
        if len(data) > room:
            self._file.write(bytes(data[:room]))
            self._disk.sizes[self._path] = self._file.tell()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written = self._file.write(data)
        self._disk.sizes[self._path] = self._file.tell()
        return written

    def truncate(self, size):
        result = self._file.truncate(size)
        self._disk.sizes[self._path] = size
        return result

    def __getattr__(self, name):
        return getattr(self._file, name)


def _fill(writer: BagWriter) -> int:
    """Write one JointState per flush until the disk is full; return how many were flushed."""
    writer.add_topic('/joint_states', JOINT_STATE)
    flushed = 0
    with pytest.raises(BagWriteError, match='No space left'):
        for i in range(100_000):
            writer.write('/joint_states', joint_state_bytes(i), T0 + i)
            writer.flush()
            flushed = i + 1
    return flushed


@pytest.mark.parametrize('room_after_failure, expect', [
    (0, 'no footer'),             # the disk stays full: nothing more fits
    (60, 'footer only'),          # room for a bare footer, not for the summary
    (10**6, 'complete'),          # space freed meanwhile: the summary fits
])
def test_full_disk_leaves_metadata_readers_accept_or_none(tmp_path, room_after_failure, expect):
    """metadata.yaml never describes an MCAP without a footer; no metadata.yaml.tmp is left."""
    disk = _Disk(30_000)
    bag = tmp_path / 'full'
    writer = BagWriter(bag, opener=disk.opener)
    flushed = _fill(writer)
    disk.capacity = disk.used + room_after_failure
    writer.close()                                     # quiet: the error was raised before
    assert not (bag / 'metadata.yaml.tmp').exists()
    assert (writer.close_problem is None) == (expect == 'complete')
    if expect == 'complete':
        assert writer.close_problem is None
        with RosbagsReader(bag) as rb:               # a reader that trusts metadata.yaml
            assert rb.message_count == flushed
            assert [t - T0 for _, t, _ in rb.messages()] == list(range(flushed))
    else:
        assert not (bag / 'metadata.yaml').exists()
        assert f'bag_tool repair {bag}' in str(writer.close_problem)
    if expect == 'no footer':
        with open_bag(bag) as reader:                 # ours reads up to the cut
            times = [m.log_time_ns - T0 for m in reader.messages()]
    else:
        with open(bag / 'full_0.mcap', 'rb') as handle:   # so does the mcap library
            times = [m.log_time - T0 for _, _, m in make_reader(handle).iter_messages()]
    assert times == list(range(flushed))
    disk.capacity = 10**9                             # space freed: repair completes the bag
    assert repair_bag(bag).message_count == flushed
    with RosbagsReader(bag) as rb:
        assert rb.message_count == flushed


RLIMIT_CHILD = textwrap.dedent("""
    import resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)     # EFBIG instead of being killed
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), int(sys.argv[2])))
    if sys.argv[1] == 'record':
        from periwave_ros.core.bag import BagWriteError, BagWriter
        writer = BagWriter(sys.argv[3])
        writer.add_topic('/counter', 'std_msgs/msg/UInt32')
        try:
            for i in range(1_000_000):
                writer.write('/counter', bytes([0, 1, 0, 0]) + i.to_bytes(4, 'little'), i + 1)
                if i % 10 == 0:
                    writer.flush()
        except BagWriteError as error:
            print('stopped:', error, flush=True)
        writer.close()
        print('problem:', writer.close_problem, flush=True)
    else:
        from periwave_ros.bag_tool import main
        sys.exit(main(['repair', sys.argv[3]]))
""")


def _limited(verb: str, limit: int, target: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-c', RLIMIT_CHILD, verb, str(limit), str(target)],
                          cwd=REPO, env={**os.environ, 'PYTHONPATH': str(REPO)},
                          capture_output=True, text=True, timeout=120)


def test_file_size_limit_leaves_a_bag_rosbags_opens(tmp_path):
    """A real RLIMIT_FSIZE (EFBIG): the bag is readable as it is, or says 'run repair'."""
    bag = tmp_path / 'limited'
    result = _limited('record', 40_000, bag)
    assert 'stopped:' in result.stdout and 'File too large' in result.stdout, result
    assert not (bag / 'metadata.yaml.tmp').exists()
    with open_bag(bag / 'limited_0.mcap') as reader:
        counters = [int.from_bytes(m.data[4:8], 'little') for m in reader.messages()]
    assert len(counters) > 100 and counters == list(range(len(counters)))
    if (bag / 'metadata.yaml').exists():
        with RosbagsReader(bag) as rb:
            assert rb.message_count == len(counters)
            assert len(list(rb.messages())) == len(counters)
    else:
        assert f'run `bag_tool repair {bag}`' in result.stdout


def test_repair_on_a_full_disk_says_the_original_is_untouched(tmp_path):
    bag = tmp_path / 'crashed'
    writer = BagWriter(bag)
    writer.add_topic('/joint_states', JOINT_STATE)
    for i in range(3000):
        writer.write('/joint_states', joint_state_bytes(i), T0 + i)
    writer.flush()
    writer.abandon()                                  # as SIGKILL leaves it
    original = (bag / 'crashed_0.mcap').read_bytes()
    result = _limited('repair', len(original) // 2, bag)
    assert result.returncode == 2, result
    assert 'File too large' in result.stderr
    assert 'the original crashed_0.mcap is untouched' in result.stderr
    assert 'messages written before remain readable' not in result.stderr
    assert sorted(p.name for p in bag.iterdir()) == ['crashed_0.mcap']   # no leftovers
    assert (bag / 'crashed_0.mcap').read_bytes() == original


def _lie(bag: Path, lie: str) -> str:
    meta = bag / 'metadata.yaml'
    document = yaml.safe_load(meta.read_text())
    info = document['rosbag2_bagfile_information']
    if lie == 'message count':
        info['message_count'] = 999
        info['topics_with_message_count'][0]['message_count'] = 999
        expected = 'message_count is 999, the files hold 20'
    elif lie == 'duration':   # 20 messages 1 ms apart: 19 ms, not an hour
        info['duration'] = {'nanoseconds': 3600 * 10**9}
        expected = 'duration is 3600.000000000 s, the files hold 0.019000000 s'
    elif lie == 'file duration':
        info['files'][0]['duration'] = {'nanoseconds': 0}
        expected = 'lying_0.mcap: duration is 0.000000000 s, the files hold 0.019000000 s'
    elif lie == 'starting time':
        info['starting_time'] = {'nanoseconds_since_epoch': T0 - 10**9}
        expected = (f'starting_time is {(T0 - 10**9) / 1e9:.9f} s, the files hold '
                    f'{(T0 + 7) / 1e9:.9f} s')
    elif lie == 'missing file':
        info['relative_file_paths'].append('lying_1.mcap')
        expected = 'it lists lying_1.mcap, which does not exist'
    else:
        info['storage_identifier'] = 'sqlite3'
        expected = "storage_identifier is 'sqlite3', but the files are MCAP"
    meta.write_text(yaml.safe_dump(document))
    return expected


@pytest.mark.parametrize('lie', ['message count', 'duration', 'file duration',
                                 'starting time', 'missing file', 'storage id'])
def test_a_lying_metadata_yaml_is_reported_and_repaired(tmp_path, lie, capsys):
    bag = write_joint_bag(tmp_path / 'lying', 20)
    expected = _lie(bag, lie)
    with open_bag(bag) as reader:
        assert expected in reader.metadata_problems()
        assert reader.message_count == 20                 # the files are the truth
    assert bag_tool(['info', str(bag)]) == 0
    out = capsys.readouterr().out
    assert 'DISAGREES with the files' in out and expected in out
    assert f'run: bag_tool repair {bag}' in out and 'Messages:          20' in out
    repair_bag(bag)
    with open_bag(bag) as reader:
        assert reader.metadata_problems() == []
    with RosbagsReader(bag) as rb:
        assert rb.message_count == 20


def test_memory_per_chunk_stays_small(tmp_path):
    """A chunk every 50 ms for hours: past ~40 s the chunk indexes wait on disk, not in RAM."""
    import gc
    import tracemalloc
    writer = BagWriter(tmp_path / 'long', flush_period_s=1000.0)
    writer.add_topic('/joint_states', JOINT_STATE)
    data = joint_state_bytes(0)

    def chunks(first, n):
        for c in range(first, first + n):
            for i in range(5):
                writer.write('/joint_states', data, T0 + c * 10 + i)
            writer.flush()
    chunks(0, 100)
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        chunks(100, 2000)
        gc.collect()
        after = tracemalloc.take_snapshot()
        grown = sum(s.size_diff for s in after.compare_to(before, 'filename'))
    finally:
        tracemalloc.stop()
    writer.close()
    # 2000 chunks of ~90-byte indexes: 180 kB, far past the 64 kB kept in memory (~90 bytes a
    # chunk when they all stayed in memory, ~630 as the Writer's own objects)
    assert grown / 2000 < 20, f'{grown / 2000:.0f} bytes per chunk'
    with RosbagsReader(tmp_path / 'long') as rb:      # the packed indexes make a valid summary
        assert rb.message_count == 2100 * 5
    with open(tmp_path / 'long' / 'long_0.mcap', 'rb') as handle:
        assert len(make_reader(handle).get_summary().chunk_indexes) == 2100


@pytest.mark.parametrize('layout', ['directory', 'file'])
def test_a_0_byte_mcap_is_called_empty_not_cut_nor_foreign(tmp_path, layout, capsys):
    """A recorder stopped before its first write leaves a 0-byte file: say "empty"."""
    from periwave_ros.core.analysis import analyze_bag
    bag = tmp_path / 'trial'
    bag.mkdir()
    path = bag / 'trial_0.mcap'
    path.write_bytes(b'')
    target = bag if layout == 'directory' else path
    with open_bag(target) as reader:
        assert reader.empty and reader.empty_files == [path]
    assert bag_tool(['info', str(target)]) == 0
    out = capsys.readouterr().out
    assert 'Empty:             yes: trial_0.mcap has 0 bytes' in out, out
    assert 'Truncated' not in out and 'MCAP magic' not in out, out
    result = analyze_bag(target)
    assert result.excluded == 'empty bag (0-byte file: nothing was ever recorded)'
    # a file cut inside its magic is not empty: it says where it stops
    path.write_bytes(b'\x89MC')
    with open_bag(target) as reader:
        assert not reader.empty and reader.truncations[0].reason == \
            'file ends inside the MCAP magic'
