"""
A small rclpy test harness: one executor, a probe node, and the calls `ros2` would make.

``set_params`` goes through the node's real ``set_parameters`` service (what ``ros2 param
set`` calls); ``collect`` is a subscription (what ``ros2 topic echo`` is); ``SimClock``
publishes ``/clock`` so nodes with ``use_sim_time`` tick at exact, repeatable instants.
"""

import os
import signal
import threading
import time

from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

#: Every timeout the tests wait for is multiplied by this (PERIWAVE_TEST_TIMEOUT_SCALE, default
#: 1): on a loaded or slow machine, PERIWAVE_TEST_TIMEOUT_SCALE=3 gives everything three times
#: as long instead of failing at the first slow run. conftest refuses a value that is not a
#: finite number above 0.
TIMEOUT_SCALE_VARIABLE = 'PERIWAVE_TEST_TIMEOUT_SCALE'


def timeout_scale() -> float:
    """Return the timeout factor from the environment; raise ValueError naming a bad one."""
    text = os.environ.get(TIMEOUT_SCALE_VARIABLE, '').strip() or '1'
    try:
        scale = float(text)
    except ValueError:
        scale = float('nan')
    if not 0.0 < scale < float('inf'):
        raise ValueError(f'{TIMEOUT_SCALE_VARIABLE} = {text!r}: must be a finite number above 0 '
                         '(the factor every test timeout is multiplied by; default 1)')
    return scale


def scaled(seconds):
    """Return a test timeout [s] multiplied by the factor (:func:`timeout_scale`)."""
    return None if seconds is None else seconds * timeout_scale()


def _timed_out(timeout, what):
    scale = timeout_scale()
    factor = f' ({timeout:g} s x {TIMEOUT_SCALE_VARIABLE} {scale:g})' if scale != 1.0 else ''
    return AssertionError(f'timed out after {timeout * scale:g} s{factor} waiting for {what}')


class Harness:
    """Spin a set of nodes together with a probe node, from the test's own thread."""

    def __init__(self, context, *nodes):
        self.context = context
        self.probe = Node('test_probe', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.probe)
        self.nodes = []
        for node in nodes:
            self.add(node)

    def add(self, node):
        """Spin ``node`` too; it is destroyed with the harness."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until(self, predicate, timeout=10.0, what='condition'):
        """Spin until ``predicate()`` is true; fail the test with ``what`` on timeout (scaled)."""
        deadline = time.monotonic() + scaled(timeout)
        while not predicate():
            if time.monotonic() > deadline:
                raise _timed_out(timeout, what)
            self.executor.spin_once(timeout_sec=0.01)

    def spin_for(self, seconds):
        """Spin for a wall-clock duration."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def call(self, srv_type, name, request, timeout=10.0):
        """Call a service and return its response."""
        client = self.probe.create_client(srv_type, name)
        try:
            self.spin_until(client.service_is_ready, timeout, f'service {name}')
            # ready means the server's request reader matched this client; its response
            # writer may match this client's reader a moment later, and a response sent before
            # that is lost (a DDS race of new clients, seen once in CI under load)
            self.spin_for(0.2)
            future = client.call_async(request)
            self.spin_until(future.done, timeout, f'response of {name}')
            return future.result()
        finally:
            self.probe.destroy_client(client)

    def set_params(self, node_name, **values):
        """Set parameters through ``/<node>/set_parameters``; return the results."""
        request = SetParameters.Request()
        request.parameters = [Parameter(name, value=value).to_parameter_msg()
                              for name, value in values.items()]
        return self.call(SetParameters, f'/{node_name}/set_parameters', request).results

    def get_params(self, node_name, *names):
        """Read parameter values through ``/<node>/get_parameters``."""
        request = GetParameters.Request(names=list(names))
        response = self.call(GetParameters, f'/{node_name}/get_parameters', request)
        return [Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value
                for n, v in zip(names, response.values)]

    def collect(self, msg_type, topic, depth=100, qos=None):
        """Subscribe and return the list the messages are appended to."""
        received = []
        self.probe.create_subscription(msg_type, topic, received.append,
                                       qos if qos is not None else depth)
        return received

    def close(self):
        """Destroy every node and the executor."""
        for node in self.nodes + [self.probe]:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()


class SimClock:
    """Publish /clock from the probe; ``advance`` steps time by exact amounts."""

    def __init__(self, harness, start_s=1000.0):
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pub = harness.probe.create_publisher(Clock, '/clock', qos)
        self._harness = harness
        self.now_ns = int(start_s * 1e9)

    def publish(self):
        """Publish the current time."""
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(self.now_ns, 1_000_000_000)
        self._pub.publish(msg)

    def advance(self, seconds):
        """Move time forward and publish it."""
        self.now_ns += int(round(seconds * 1e9))
        self.publish()


def stamp_s(msg):
    """Return a message header stamp in seconds."""
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def wait_for(condition, timeout=5.0, what='condition'):
    """Poll ``condition`` (nothing spins) until true; fail with ``what`` on timeout (scaled)."""
    deadline = time.monotonic() + scaled(timeout)
    while not condition():
        if time.monotonic() > deadline:
            raise _timed_out(timeout, what)
        time.sleep(0.01)


def subprocess_env():
    """Return the environment for a node started as ``python -m``: this checkout first."""
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(
        [REPO] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    env['PYTHONUNBUFFERED'] = '1'
    return env


def package_env(**extra):
    """
    Return the environment for ``python -m periwave_ros.X`` run from a temporary directory.

    The package this test imported comes first on PYTHONPATH (every entry absolute), so the
    child runs the same code whatever its working directory, and nothing in the checkout (a
    ``bags/`` or ``smoke/`` left there) is in its way. ``extra``: variables to set.
    """
    import periwave_ros
    root = os.path.dirname(os.path.dirname(os.path.abspath(periwave_ros.__file__)))
    paths = [root] + [os.path.abspath(p) for p in
                      os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(dict.fromkeys(paths)),
               PYTHONUNBUFFERED='1')
    env.update(extra)
    return env


def interrupt_when(process, condition, timeout, what, exit_timeout=30.0):
    """Wait for ``condition``, send SIGINT (Ctrl-C) and return the process's output (scaled)."""
    try:
        wait_for(lambda: condition() or process.poll() is not None, timeout, what)
        assert process.poll() is None, process.communicate()[0]
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=scaled(exit_timeout))
    finally:
        if process.poll() is None:
            process.kill()
    return output


def sigkill_now(process) -> int:
    """SIGKILL ``process`` now and reap it; return when it was killed [ns since the epoch]."""
    kill_ns = time.time_ns()
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=scaled(10))
    return kill_ns


class ForgetfulServer:
    """
    A real service of ``node`` that takes every request and loses the first ``lose`` answers.

    What Fast DDS does to a client it has not matched yet ("client will not receive
    response"). The service is in no executor: a thread of its own takes the requests.
    """

    def __init__(self, node, srv_type, name, answer, lose):
        self.node = node
        self.service = node.create_service(srv_type, name, lambda request, response: response)
        self.srv_type = srv_type
        self.answer = answer
        self.lose = lose
        self.requests = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        while not self._stop.is_set():
            taken = self.service.handle.service_take_request(self.srv_type.Request)
            if not taken or taken[0] is None:
                time.sleep(0.005)
                continue
            request, header = taken
            self.requests.append(request)
            if len(self.requests) > self.lose:
                self.service.send_response(self.answer(request), header)

    def close(self):
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.node.destroy_service(self.service)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()
