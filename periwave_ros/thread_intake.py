"""
thread_intake: a subscription whose messages a thread of the node takes, not the executor.

Each executor wake-up rebuilds the wait set of every entity of every node it spins (0.1-0.3 ms
here), and a message handed to a callback then waits for the GIL and for whatever the
executor runs before it. A control thread that needs each message at once pays both on every
message. :class:`ThreadIntake` keeps the subscription on its node (``ros2 node info`` and
the graph see it as before) but in a callback group that tells the executor to leave it
alone while a thread has claimed it (:meth:`~ThreadIntake.claim`). That thread then waits on
a wait set of its own (the subscription, its events and a wake-up guard), takes the messages
and runs the event callbacks (matched publishers, incompatible QoS) itself. The events go
with the data: an executor that waited on the events of a subscription another wait set
waits on woke for every message with nothing to do (about 440 times a second for 50
messages a second here, Fast DDS). Released, the executor runs the callbacks as usual.

The wait set of its own and the take are not public rclpy (:mod:`periwave_ros.rclpy_take`).
Without them (``public=True``, the default where :data:`rclpy_take.AVAILABLE` is false) the
executor keeps the subscription and its events; while a thread has claimed it, the callback
queues each message for that thread (:meth:`~ThreadIntake.wait` then waits on the queue), at
the cost of one executor wake-up per message.
"""

import collections
import threading
from typing import List

from periwave_ros import rclpy_take
from rclpy.callback_groups import CallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.guard_condition import GuardCondition

MAX_TAKE = 100  # messages taken per call at most (a queue is 10 deep here)


class _ThreadOwnedGroup(CallbackGroup):
    """Leave the subscription (its messages and events) to the executor unless a thread owns it."""

    def __init__(self):
        super().__init__()
        self.owned = False

    def can_execute(self, entity) -> bool:
        return not self.owned

    def beginning_execution(self, entity) -> bool:
        return self.can_execute(entity)

    def ending_execution(self, entity) -> None:
        pass


class ThreadIntake:
    """A subscription of ``node`` one thread takes from, from :meth:`claim` to :meth:`release`."""

    group_type = _ThreadOwnedGroup

    def __init__(self, node, msg_type, topic: str, callback, qos, *, public=None, **kwargs):
        self._node = node
        self._msg_type = msg_type
        self.public = (not rclpy_take.AVAILABLE) if public is None else public
        self._callback = callback
        self._group = self.group_type()
        self.subscription = node.create_subscription(
            msg_type, topic, self._on_message if self.public else callback, qos,
            callback_group=self._group, **kwargs)
        self._guard = GuardCondition(None, None, context=node.context)
        self._wait_set = None
        self._owner = None
        self._queue = collections.deque()  # public: what the executor got while claimed
        self._ready = threading.Condition()
        self._woken = False

    def claim(self) -> None:
        """Take the subscription from the executor (call from the thread that will wait)."""
        self._owner = threading.current_thread()
        if self.public:
            return  # the executor keeps it; _on_message queues for this thread
        self._wait_set = rclpy_take.SubscriptionWaitSet(self.subscription, self._guard,
                                                        self._node.context)
        self._group.owned = True
        self._wake_executor()  # its wait set still holds the subscription and its events

    def release(self) -> None:
        """Give the subscription back to the executor (from the thread that claimed it)."""
        if self._owner is not threading.current_thread():
            return  # not this thread's (a late release of a thread given up on)
        self._owner = None
        if self.public:
            for msg in self.take():  # queued meanwhile: the callback, as the executor would
                self._callback(msg)
            return
        self._group.owned = False
        wait_set, self._wait_set = self._wait_set, None
        if wait_set is not None:
            wait_set.destroy()
        self._wake_executor()  # its wait set was built without the subscription

    def _wake_executor(self) -> None:
        executor = self._node.executor
        if executor is not None:
            try:
                executor.wake()
            except InvalidHandle:  # shutting down
                pass

    def _on_message(self, msg) -> None:
        """Public: queue the message for the thread that claimed it, or run the callback."""
        if self._owner is None:
            self._callback(msg)
            return
        with self._ready:
            self._queue.append(msg)
            self._ready.notify()

    def wake(self) -> None:
        """End a :meth:`wait` early (from any thread)."""
        if self.public:
            with self._ready:
                self._woken = True
                self._ready.notify_all()
            return
        self._guard.trigger()

    def wait(self, timeout_s: float) -> bool:
        """
        Wait up to ``timeout_s`` for a message or :meth:`wake`; True if a message waits.

        Events that came meanwhile have their callbacks run here, in the caller's thread
        (public: on the executor, as usual).
        """
        if self._owner is not threading.current_thread():
            return False  # one thread at a time on a wait set (another crashed the process)
        if self.public:
            with self._ready:
                if not self._queue and not self._woken:
                    self._ready.wait(timeout_s)
                self._woken = False
                return bool(self._queue)
        wait_set = self._wait_set
        return wait_set is not None and bool(wait_set.wait(timeout_s))

    def take(self) -> List[object]:
        """Return the messages waiting, oldest first (none if the node is being destroyed)."""
        if self.public:
            messages = []
            while self._queue and len(messages) < MAX_TAKE:
                messages.append(self._queue.popleft())
            return messages
        try:
            return [msg for msg, _ in rclpy_take.take(self.subscription, MAX_TAKE)]
        except InvalidHandle:
            return []

    def destroy(self) -> None:
        """Destroy the wake-up guard (the node destroys the subscription)."""
        self._guard.destroy()
