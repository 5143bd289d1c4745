"""
Benchmark of bag_recorder and bag_player on this machine; prints the figures.

1. Rate steps: the recorder runs as its own process (as ``ros2 run`` starts it); this
   process publishes sensor_msgs/JointState (8 joints) on one reliable topic per step, each
   step at a higher rate for ``--step-s`` seconds (1 000 ... 15 000 msg/s, the rates of
   issue 12's rosbag2 table). Per step: loss, the recorder's CPU and RSS change, printed
   beside rosbag2's reference figures and the CPU ratio.
2. CPU at the robot's own load: six JointState topics at 100 Hz for ``--cpu-s`` seconds; the
   recorder's CPU time (user + system, from /proc) over wall time, in % of one core.
3. Player timing error: a bag of six topics at 100 Hz is played by ``bag_player`` in its own
   process; the error of every message is its publish time (the middleware's source
   timestamp) minus its scheduled time (its log time), less the median of that difference.
   p50/p99/max of the absolute error, beside the same figures for a bare Python sleep loop
   (what the machine itself allows).
4. Crash loss: the recorder records one JointState topic at 500 Hz and is killed with SIGKILL;
   the loss is the kill time minus the publish time of the last message in the bag (the
   guarantee is <= 100 ms), over ``--crash-runs`` runs.
5. Memory: the recorder's RSS while recording 1 000 msg/s for ``--memory-s`` seconds; the
   growth per message is a linear fit.

Run from the repository root::

    PYTHONPATH=. python benchmarks/bench_recorder.py

It uses its own DDS domain (``ROS_DOMAIN_ID``, default 42 here) and localhost discovery.
"""

import argparse
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault('ROS_DOMAIN_ID', '42')
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import numpy as np  # noqa: E402
from periwave_ros.core.bag import BagWriter, open_bag  # noqa: E402
import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

JOINTS = [f'm{i}' for i in range(1, 9)]
QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def env():
    out = dict(os.environ)
    out['PYTHONPATH'] = os.pathsep.join([str(ROOT)] + [
        p for p in out.get('PYTHONPATH', '').split(os.pathsep) if p])
    return out


def joint_state(index, stamp_ns):
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = str(index)
    msg.name = JOINTS
    msg.position = [0.001 * index] * len(JOINTS)
    msg.velocity = [0.0] * len(JOINTS)
    msg.effort = [0.0] * len(JOINTS)
    return msg


def cpu_seconds(pid):
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def wait(predicate, timeout, executor=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if executor is not None:
            executor.spin_once(timeout_sec=0.01)
        else:
            time.sleep(0.01)
    return False


#: Extra recorder parameters (``--recorder-param name:=value``).
RECORDER_PARAMS = []


def start_recorder(output_dir, topics):
    log = open(Path(output_dir) / 'recorder.log', 'w')
    extra = [arg for param in RECORDER_PARAMS for arg in ('-p', param)]
    process = subprocess.Popen(
        [sys.executable, '-m', 'periwave_ros.bag_recorder', '--ros-args',
         '-p', f'output_dir:={output_dir}', '-p', f'topics:=[{",".join(topics)}]',
         '-p', 'discovery_period:=0.1', '-p', 'parameter_nodes:=[none]', *extra],
        env=env(), stdout=log, stderr=subprocess.STDOUT)
    return process, log


def stop_recorder(node, executor, process, log):
    client = node.create_client(Trigger, '/bag_recorder/stop')
    path = None
    if wait(client.service_is_ready, 10, executor):
        future = client.call_async(Trigger.Request())
        wait(future.done, 30, executor)
        if future.done() and future.result().success:
            path = future.result().message
    process.terminate()
    process.wait(timeout=20)
    log.close()
    return path


def publish_at(publisher, rate_hz, duration_s, topic_index=0):
    """Publish JointState at ``rate_hz`` against absolute deadlines; return (sent, seconds)."""
    period_ns = int(1e9 / rate_hz)
    start = time.monotonic_ns()
    count = int(rate_hz * duration_s)
    for index in range(count):
        due = start + index * period_ns
        now = time.monotonic_ns()
        if due > now + 200_000:
            time.sleep((due - now) * 1e-9)
        publisher.publish(joint_state(index, time.time_ns()))
    return count, (time.monotonic_ns() - start) * 1e-9


#: rosbag2 0.26.5 ``ros2 bag record -s mcap`` (queue depth 10) on this machine, same publisher,
#: JointState of 8 joints: rate -> (loss %, CPU % of one core), ranges over runs (issue 12).
ROSBAG2_REFERENCE = {
    1000: ('0', '11', 11.0),
    3000: ('0.1-0.5', '20-22', 21.0),
    6000: ('0.8-0.9', '18-21', 19.5),
    10000: ('4-8', '23-26', 24.5),
    15000: ('21-23', '29', 29.0),
}


def rss_bytes(pid):
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) * 1024
    return 0


def bench_max_rate(node, executor, rates, step_s):
    topics = [f'/bench_rate_{rate}' for rate in rates]
    workdir = tempfile.mkdtemp(prefix='bench_rec_')
    process, log = start_recorder(workdir, topics)
    publishers = [node.create_publisher(JointState, t, QOS) for t in topics]
    ok = wait(lambda: all(p.get_subscription_count() for p in publishers), 30, executor)
    if not ok:
        print('recorder did not subscribe; see', Path(workdir) / 'recorder.log')
        return None
    time.sleep(0.5)
    results = []
    for rate, publisher in zip(rates, publishers):
        cpu0, wall0, rss0 = cpu_seconds(process.pid), time.monotonic(), rss_bytes(process.pid)
        sent, seconds = publish_at(publisher, rate, step_s)
        time.sleep(0.3)   # what the recorder still takes after the step counts to it
        cpu = (cpu_seconds(process.pid) - cpu0) / (time.monotonic() - wall0)
        results.append((rate, sent, sent / seconds, cpu, rss_bytes(process.pid) - rss0))
    time.sleep(0.5)
    path = stop_recorder(node, executor, process, log)
    counts = {}
    with open_bag(path) as reader:
        for name, info in reader.topics().items():
            counts[name] = info.message_count
    print('\n1. JointState rate steps (one topic each, recorder in its own process), beside '
          'rosbag2 0.26.5 (issue 12)')
    print(f'   {"target":>7} {"achieved":>9} {"sent":>7} {"in bag":>7} {"loss %":>7} '
          f'{"CPU %":>6} {"RSS +kB":>8} | {"rosbag2 loss %":>14} {"CPU %":>6} '
          f'{"CPU ours/rosbag2":>17}')
    best = None
    for (rate, sent, achieved, cpu, rss), topic in zip(results, topics):
        got = counts.get(topic, 0)
        loss = 100.0 * (sent - got) / sent
        ref = ROSBAG2_REFERENCE.get(rate)
        ref_text = (f'{ref[0]:>14} {ref[1]:>6} {cpu * 100 / ref[2]:>16.2f}x' if ref
                    else f'{"-":>14} {"-":>6} {"-":>17}')
        print(f'   {rate:>7} {achieved:>9.0f} {sent:>7} {got:>7} {loss:>7.2f} {cpu * 100:>6.1f} '
              f'{rss / 1024:>8.0f} | {ref_text}')
        if got == sent and (best is None or achieved > best):
            best = achieved
    print(f'   => highest rate recorded with zero loss: {best:.0f} msg/s' if best else
          '   => no step without loss')
    print('   (CPU: the recorder process, user + system, over the step and 0.3 s after it; '
          'the publisher is this Python process on the same 2 cores)')
    return best


def bench_memory(node, executor, seconds, rate=1000):
    """RSS of the recorder while it records ``rate`` msg/s: the growth per message."""
    workdir = tempfile.mkdtemp(prefix='bench_mem_')
    process, log = start_recorder(workdir, ['/bench_mem'])
    publisher = node.create_publisher(JointState, '/bench_mem', QOS)
    if not wait(lambda: publisher.get_subscription_count() > 0, 30, executor):
        print('recorder did not subscribe')
        return None
    time.sleep(0.5)
    publish_at(publisher, rate, 5.0)   # warm-up: allocator pools, first chunks
    samples = []
    period_ns = int(1e9 / rate)
    start = time.monotonic_ns()
    for index in range(int(seconds * rate)):
        due = start + index * period_ns
        now = time.monotonic_ns()
        if due > now + 200_000:
            time.sleep((due - now) * 1e-9)
        publisher.publish(joint_state(index, time.time_ns()))
        if index % rate == 0:
            samples.append((index, rss_bytes(process.pid)))
    stop_recorder(node, executor, process, log)
    counts = np.array([c for c, _ in samples], dtype=float)
    rss = np.array([r for _, r in samples], dtype=float)
    slope = np.polyfit(counts, rss, 1)[0] if len(samples) > 2 else float('nan')
    print(f'\n5. recorder memory at {rate} msg/s for {seconds:g} s after a 5 s warm-up')
    print(f'   RSS {rss[0] / 2**20:.1f} -> {rss[-1] / 2**20:.1f} MiB; growth {slope:.2f} bytes '
          f'per message (fit), {slope * rate * 3600 / 2**20:.1f} MiB per hour at this rate')
    tenths = [rss[min(len(rss) - 1, round(k * (len(rss) - 1) / 10))] for k in range(11)]
    print('   RSS at each tenth of the run [MiB]: '
          + ' '.join(f'{r / 2**20:.1f}' for r in tenths))
    return slope


def bench_cpu(node, executor, cpu_s):
    topics = [f'/bench_cpu_{i}' for i in range(6)]
    workdir = tempfile.mkdtemp(prefix='bench_cpu_')
    process, log = start_recorder(workdir, topics)
    publishers = [node.create_publisher(JointState, t, QOS) for t in topics]
    if not wait(lambda: all(p.get_subscription_count() for p in publishers), 30, executor):
        print('recorder did not subscribe')
        return None
    time.sleep(1.0)
    idle_start, idle_wall = cpu_seconds(process.pid), time.monotonic()
    time.sleep(2.0)
    idle = (cpu_seconds(process.pid) - idle_start) / (time.monotonic() - idle_wall)
    cpu_start, wall_start = cpu_seconds(process.pid), time.monotonic()
    period_ns = 10_000_000
    start = time.monotonic_ns()
    count = int(cpu_s * 100)
    for index in range(count):
        due = start + index * period_ns
        now = time.monotonic_ns()
        if due > now:
            time.sleep((due - now) * 1e-9)
        stamp = time.time_ns()
        for publisher in publishers:
            publisher.publish(joint_state(index, stamp))
    busy = (cpu_seconds(process.pid) - cpu_start) / (time.monotonic() - wall_start)
    time.sleep(0.5)
    path = stop_recorder(node, executor, process, log)
    with open_bag(path) as reader:
        got = sum(reader.topics()[t].message_count for t in topics)
    print('\n2. recorder CPU at the robot load (6 JointState topics x 100 Hz)')
    print(f'   idle (recording, no traffic): {idle * 100:5.1f} % of one core')
    print(f'   at 600 msg/s:                 {busy * 100:5.1f} % of one core '
          f'({got}/{count * 6} messages recorded)')
    return busy


def bench_player(node, executor, play_s):
    workdir = Path(tempfile.mkdtemp(prefix='bench_play_'))
    topics = [f'/bench_play_{i}' for i in range(6)]
    writer = BagWriter(workdir / 'bag')
    for topic in topics:
        writer.add_topic(topic, 'sensor_msgs/msg/JointState')
    start = 1_700_000_000_000_000_000
    schedule = {}
    for index in range(int(play_s * 100)):
        for k, topic in enumerate(topics):
            log_ns = start + index * 10_000_000 + k * 1_000_000
            msg = joint_state(index, log_ns)
            msg.header.frame_id = f'{k}:{index}'
            writer.write(topic, serialize_message(msg), log_ns)
            schedule[(k, index)] = log_ns
    writer.close()
    received = []
    for k, topic in enumerate(topics):
        node.create_subscription(
            JointState, topic,
            lambda data, info, k=k: received.append((data, info['source_timestamp'])),
            QOS, raw=True)
    process = subprocess.Popen(
        [sys.executable, '-m', 'periwave_ros.bag_player', '--ros-args',
         '-p', f'bag:={workdir / "bag"}', '-p', 'wait_for_subscribers_timeout:=20.0',
         '-p', "topic_prefix:=''"],
        env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait(lambda: process.poll() is not None, play_s + 40, executor)
    wait(lambda: len(received) >= len(schedule), 2, executor)
    from rclpy.serialization import deserialize_message
    points = []
    for data, sent_ns in received:
        k, index = map(int, deserialize_message(data, JointState).header.frame_id.split(':'))
        points.append((schedule[(k, index)], sent_ns))
    offsets = np.array([sent - log for log, sent in points], dtype=np.float64)
    errors = np.abs(offsets - np.median(offsets)) * 1e-6
    print(f'\n3. player timing error (6 topics x 100 Hz, {play_s:g} s, exit code '
          f'{process.returncode})')
    print(f'   received {len(received)}/{len(schedule)} messages; |error| p50 '
          f'{np.percentile(errors, 50):.3f} ms, p99 {np.percentile(errors, 99):.3f} ms, '
          f'max {errors.max():.3f} ms')
    return errors


def bench_crash_loss(node, executor, runs):
    import signal
    losses = []
    start_misses = 0
    for run in range(runs):
        workdir = tempfile.mkdtemp(prefix='bench_crash_')
        topic = f'/bench_crash_{run}'
        process, log = start_recorder(workdir, [topic])
        publisher = node.create_publisher(JointState, topic, QOS)
        if not wait(lambda: publisher.get_subscription_count() > 0, 30, executor):
            print('recorder did not subscribe')
            return None
        time.sleep(0.5)  # the subscriber's side of the match, so the first message arrives
        start = time.monotonic()
        sent = []
        while time.monotonic() - start < 1.0:
            sent.append(time.time_ns())
            publisher.publish(joint_state(len(sent) - 1, sent[-1]))
            time.sleep(0.002)
        kill_ns = time.time_ns()
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)
        log.close()
        node.destroy_publisher(publisher)
        (bag,) = [p for p in Path(workdir).iterdir() if p.is_dir()]
        with open_bag(bag) as reader:
            kept = {m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                    for _, m in reader.decoded_messages()}
        # by header.stamp; a message before the first one recorded is a start race of
        # discovery (the publisher saw the match first), not a crash loss: counted apart
        first = min((i for i, stamp in enumerate(sent) if stamp in kept), default=len(sent))
        start_misses += first
        lost = [stamp for stamp in sent[first:] if stamp not in kept]
        # the age at the kill of the oldest message not in the bag (0: nothing lost)
        losses.append((kill_ns - min(lost)) * 1e-6 if lost else 0.0)
    losses = np.array(losses)
    print(f'\n4. crash loss (SIGKILL while recording 500 msg/s, {runs} runs; bound 100 ms)')
    print(f'   oldest message lost, age at the kill: median {np.median(losses):.1f} ms, max '
          f'{losses.max():.1f} ms; runs over 100 ms: {int((losses > 100).sum())}; messages '
          f'missed before the first recorded one (discovery): {start_misses}')
    return losses


def bench_sleep_baseline(seconds):
    """Lateness of a bare 1 kHz sleep loop: the scheduling noise of the machine itself."""
    late = []
    start = time.monotonic_ns()
    for index in range(int(seconds * 1000)):
        due = start + index * 1_000_000
        remaining = due - time.monotonic_ns()
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        late.append((time.monotonic_ns() - due) * 1e-6)
    late = np.array(late)
    print(f'   bare sleep loop, {seconds:g} s at 1 kHz: lateness p50 '
          f'{np.percentile(late, 50):.3f} ms, p99 {np.percentile(late, 99):.3f} ms, '
          f'max {late.max():.3f} ms')


def main():
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--rates', type=int, nargs='+',
                        default=[1000, 3000, 6000, 10000, 15000])
    parser.add_argument('--step-s', type=float, default=3.0)
    parser.add_argument('--memory-s', type=float, default=30.0)
    parser.add_argument('--cpu-s', type=float, default=10.0)
    parser.add_argument('--play-s', type=float, default=5.0)
    parser.add_argument('--crash-runs', type=int, default=5)
    parser.add_argument('--only', nargs='+', choices=['rate', 'cpu', 'player', 'crash', 'memory'],
                        help='run only these sections')
    parser.add_argument('--recorder-param', action='append', default=[],
                        help='extra recorder parameter, e.g. queue_depth:=10000')
    args = parser.parse_args()
    RECORDER_PARAMS.extend(args.recorder_param)
    print(f'machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} '
          f'at start; ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]}')
    rclpy.init()
    node = rclpy.create_node('bench_recorder_driver')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        sections = set(args.only or ['rate', 'cpu', 'player', 'crash', 'memory'])
        if 'rate' in sections:
            bench_max_rate(node, executor, args.rates, args.step_s)
        if 'cpu' in sections:
            bench_cpu(node, executor, args.cpu_s)
        if 'player' in sections:
            bench_player(node, executor, args.play_s)
            bench_sleep_baseline(args.play_s)
        if 'crash' in sections:
            bench_crash_loss(node, executor, args.crash_runs)
        if 'memory' in sections:
            bench_memory(node, executor, args.memory_s)
    finally:
        print(f'\nload average at the end: {os.getloadavg()[0]:.2f}')
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
