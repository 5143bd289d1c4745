"""
ThreadIntake: a subscription one thread takes from while the executor leaves it alone.

Each behaviour is checked on both paths: the raw take on a wait set of the thread's own
(``public=False``, what rclpy_take.AVAILABLE selects today) and public rclpy only (the executor
runs the subscription and queues for the thread).
"""

import threading
import time

from harness import Harness
from periwave_ros.bag_recorder import BagRecorder
from periwave_ros.core.bag.reader import open_bag
from periwave_ros.thread_intake import ThreadIntake
import pytest
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState


@pytest.fixture(params=[False, True], ids=['raw_take', 'public_rclpy'])
def rig(rclpy_context, request):
    node = Node('intake_node', context=rclpy_context)
    talker = Node('intake_talker', context=rclpy_context)
    h = Harness(rclpy_context, node)
    callbacks, matched = [], []  # matched: (count, the thread that ran the callback)
    intake = ThreadIntake(node, JointState, 'goals', callbacks.append, 10, public=request.param,
                          event_callbacks=SubscriptionEventCallbacks(
                              matched=lambda info: matched.append(
                                  (info.current_count, threading.current_thread().name))))
    yield h, node, talker, intake, callbacks, matched
    intake.destroy()
    talker.destroy_node()
    h.close()


def start_taker(intake, taken, stop, name='taker'):
    """Start a thread that claims ``intake`` and takes into ``taken`` until ``stop``."""
    def thread():
        intake.claim()
        try:
            while not stop.is_set():
                if intake.wait(0.05):
                    taken.extend(intake.take())
        finally:
            intake.release()

    worker = threading.Thread(target=thread, name=name)
    worker.start()
    return worker


def test_released_the_executor_runs_the_callback(rig):
    h, node, talker, intake, callbacks, matched = rig
    publisher = talker.create_publisher(JointState, 'goals', 10)
    h.spin_until(lambda: matched, 10, 'matched event on the executor')
    publisher.publish(JointState(name=['m'], position=[1.0]))
    h.spin_until(lambda: callbacks, 10, 'the callback on the executor')
    assert [m.position[0] for m in callbacks] == [1.0]


def test_claimed_the_thread_takes_every_message_and_the_executor_none(rig):
    h, node, talker, intake, callbacks, matched = rig
    taken, stop = [], threading.Event()
    worker = start_taker(intake, taken, stop, name='taker')
    try:
        time.sleep(0.2)
        publisher = talker.create_publisher(JointState, 'goals', 10)
        h.spin_for(0.5)  # matching; the executor must not take the events or the messages
        for i in range(20):
            publisher.publish(JointState(name=['m'], position=[float(i)]))
            h.spin_for(0.01)
        deadline = time.monotonic() + 5.0
        while len(taken) < 20 and time.monotonic() < deadline:
            h.spin_for(0.05)
    finally:
        stop.set()
        intake.wake()
        worker.join(timeout=5.0)
    assert [m.position[0] for m in taken] == [float(i) for i in range(20)]
    assert callbacks == []
    if intake.public:  # the executor (the harness spins it here) ran the event
        assert matched == [(1, threading.current_thread().name)]
    else:
        assert matched == [(1, 'taker')]  # the events go with the data: to the thread
    # released: the executor has the subscription back at once (woken to rebuild)
    publisher.publish(JointState(name=['m'], position=[99.0]))
    h.spin_until(lambda: callbacks, 5, 'the callback after release')
    assert callbacks[-1].position[0] == 99.0


def test_wake_ends_a_wait_at_once(rig):
    h, node, talker, intake, callbacks, matched = rig
    result = {}

    def thread():
        intake.claim()
        try:
            started = time.monotonic()
            result['message'] = intake.wait(10.0)
            result['waited_s'] = time.monotonic() - started
        finally:
            intake.release()

    worker = threading.Thread(target=thread)
    worker.start()
    time.sleep(0.2)
    intake.wake()
    worker.join(timeout=5.0)
    assert result['message'] is False and result['waited_s'] < 2.0


def test_a_claimed_intake_does_not_wake_the_executor_per_message(rclpy_context, monkeypatch):
    # (the raw take only: public rclpy wakes the executor once per message by design)
    # Before the events went with the data, an executor that waited on the subscription's
    # events woke about 440 times a second for 50 messages a second, with nothing to do. Each
    # wake-up rebuilds the wait set, which asks every callback group whether it can execute.
    rebuilds = []
    original = ThreadIntake.group_type.can_execute

    def counting(group, entity):
        rebuilds.append(time.monotonic())
        return original(group, entity)

    monkeypatch.setattr(ThreadIntake.group_type, 'can_execute', counting)
    node = Node('intake_quiet', context=rclpy_context)
    talker = Node('intake_quiet_talker', context=rclpy_context)
    intake = ThreadIntake(node, JointState, 'quiet', lambda msg: None, 10, public=False,
                          event_callbacks=SubscriptionEventCallbacks(matched=lambda i: None))
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    taken, stop = [], threading.Event()
    worker = start_taker(intake, taken, stop)
    publisher = talker.create_publisher(JointState, 'quiet', 10)
    try:
        executor.spin_once(timeout_sec=0.5)  # matched meanwhile
        started = time.monotonic()
        sender = threading.Thread(target=lambda: [
            (publisher.publish(JointState()), time.sleep(0.02)) for _ in range(50)])
        sender.start()
        while time.monotonic() - started < 1.0:
            executor.spin_once(timeout_sec=0.25)  # nothing of the node's is due
        sender.join()
        during = [t for t in rebuilds if t >= started]
    finally:
        stop.set()
        intake.wake()
        worker.join(timeout=5.0)
        intake.destroy()
        executor.shutdown()
        node.destroy_node()
        talker.destroy_node()
    assert len(taken) >= 45
    # a rebuild asks each of the subscription's entities (the subscription, 3 event handlers)
    assert len(during) <= 4 * 10, f'{len(during)} group checks in 1 s, {len(taken)} messages'


@pytest.mark.parametrize('public', [False, True], ids=['raw_take', 'public_rclpy'])
def test_the_recorder_records_every_message_on_either_path(rclpy_context, tmp_path, public):
    # bag_recorder takes its raw subscriptions' messages itself (rclpy_take), or, on public
    # rclpy only, has the callbacks of an executor of its own queue them: the same bag
    recorder = BagRecorder(context=rclpy_context, public=public, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path)), Parameter('topics', value=['/taken']),
        Parameter('discovery_period', value=0.1)])
    talker = Node('taken_talker', context=rclpy_context)
    publisher = talker.create_publisher(JointState, 'taken', 1000)
    h = Harness(rclpy_context, recorder, talker)
    try:
        path = recorder.start_recording()
        h.spin_until(lambda: publisher.get_subscription_count() > 0, 10, 'the subscription')
        h.spin_for(0.2)
        for index in range(300):
            msg = JointState(name=['m'], position=[float(index)])
            msg.header.stamp.sec = 1000 + index
            publisher.publish(msg)
            if index % 50 == 49:
                h.spin_for(0.01)
        h.spin_for(0.3)
        assert recorder.stop_recording() == path
    finally:
        h.close()
    with open_bag(path) as reader:
        assert reader.complete
        stamps = [m.header.stamp.sec for _, m in reader.decoded_messages(topics=['/taken'])]
    assert stamps == [1000 + i for i in range(300)]
