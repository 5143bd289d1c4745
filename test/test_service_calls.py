"""
Service calls that survive a lost answer (the trial runner's and bringup's calls).

Fast DDS drops a service's answer when the server has not yet matched the client's reply
reader 100 ms after the request came in (``failed to send response (timeout): client will
not receive response``, ros2/rmw_fastrtps#467 and #704); on a loaded machine a client made
just before its call loses an answer that way. CI lost ``/bag_recorder/set_parameters`` so
and the protocol failed. The servers here are real rclpy services that lose their first
answers the same way: they take the request and never answer it.
"""

import threading
import time

from harness import ForgetfulServer, wait_for
from periwave_ros.bag_recorder import BagRecorder
from periwave_ros.core.bag.reader import open_bag
from periwave_ros.trial_runner import RunnerError, RunnerNode
import pytest
from rcl_interfaces.msg import ListParametersResult, ParameterType, ParameterValue
from rcl_interfaces.msg import SetParametersResult
from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger


@pytest.fixture
def server_node(rclpy_context):
    node = Node('forgetful_server', context=rclpy_context, start_parameter_services=False)
    yield node
    node.destroy_node()


@pytest.fixture
def runner(rclpy_context):
    node = RunnerNode(pose_topic='/mocap/pose', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield node
    finally:
        executor.shutdown(timeout_sec=2.0)
        thread.join(timeout=2.0)
        node.destroy_node()


def _all_set(request):
    return SetParameters.Response(
        results=[SetParametersResult(successful=True) for _ in request.parameters])


@pytest.mark.parametrize('lose', [1, 2])
def test_a_parameter_call_whose_answers_are_lost_is_sent_again(server_node, runner, lose):
    """Setting parameters is idempotent: the runner sends it again and takes the answer."""
    with ForgetfulServer(server_node, SetParameters, '/forgetful/set_parameters', _all_set,
                         lose) as server:
        runner.set_parameters_each('/forgetful', {'output_dir': '/tmp/bags', 'trial_id': 'a'})
    assert len(server.requests) == lose + 1
    for request in server.requests:  # each send is the same request
        assert [p.name for p in request.parameters] == ['output_dir', 'trial_id']
        assert request.parameters[0].value.string_value == '/tmp/bags'


def test_a_parameter_call_nobody_answers_still_fails_naming_the_service(server_node, runner):
    with ForgetfulServer(server_node, SetParameters, '/forgetful/set_parameters', _all_set,
                         lose=1000) as server:
        started = time.monotonic()
        with pytest.raises(RunnerError, match='/forgetful/set_parameters did not answer '
                                              'within 2 s'):
            runner.call(SetParameters, '/forgetful/set_parameters', SetParameters.Request(
                parameters=[]), timeout=2.0, resend=True)
        assert time.monotonic() - started >= 2.0  # the whole timeout, resending meanwhile
    assert len(server.requests) >= 2


def test_a_trigger_is_never_sent_twice(server_node, runner):
    """Starting a bag or the gait twice is not the same as once: a lost answer is an error."""
    with ForgetfulServer(server_node, Trigger, '/forgetful/start',
                         lambda request: Trigger.Response(success=True), lose=1) as server:
        with pytest.raises(RunnerError, match='/forgetful/start did not answer within 2 s'):
            runner.trigger('/forgetful/start', timeout=2.0)
    assert len(server.requests) == 1


def test_clients_are_kept_for_the_next_call(server_node, runner):
    """A client made afresh for every call races discovery every time; one is kept per name."""
    with ForgetfulServer(server_node, SetParameters, '/forgetful/set_parameters', _all_set,
                         lose=0) as server:
        for _ in range(3):
            runner.set_parameters_each('/forgetful', {'trial_id': 'b'})
    clients = [c for c in runner.clients if c.srv_name == '/forgetful/set_parameters']
    assert len(clients) == 1
    assert len(server.requests) == 3


def test_a_parameter_snapshot_whose_answers_are_lost_is_still_stored(rclpy_context, tmp_path):
    """The recorder's snapshot of a node (list, then get) is sent again while unanswered."""
    node = Node('forgetful_talker', context=rclpy_context, start_parameter_services=False)
    listing = ForgetfulServer(node, ListParameters, '/forgetful_talker/list_parameters',
                              lambda request: ListParameters.Response(
                                  result=ListParametersResult(names=['gain'])), lose=1)
    getting = ForgetfulServer(node, GetParameters, '/forgetful_talker/get_parameters',
                              lambda request: GetParameters.Response(values=[ParameterValue(
                                  type=ParameterType.PARAMETER_DOUBLE, double_value=1.5)]),
                              lose=2)
    recorder = BagRecorder(context=rclpy_context, parameter_overrides=[
        Parameter('output_dir', value=str(tmp_path)), Parameter('topics', value=['/none']),
        Parameter('discovery_period', value=0.1),
        Parameter('parameter_nodes', value=['forgetful_talker'])])
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(recorder)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        bag_dir = recorder.start_recording()
        wait_for(lambda: getting.requests and not recorder._snapshots, 5.0,
                 'the snapshot of /forgetful_talker')
        recorder.stop_recording()
        assert len(listing.requests) == 2 and len(getting.requests) == 3
    finally:
        executor.shutdown(timeout_sec=2.0)
        thread.join(timeout=2.0)
        listing.close()
        getting.close()
        recorder.destroy_node()
        node.destroy_node()
    with open_bag(bag_dir) as bag:
        snapshots = [r.data for r in bag.metadata_records()
                     if r.name == 'parameters:/forgetful_talker']
    assert len(snapshots) == 1 and snapshots[0]['gain'] == '1.5'
