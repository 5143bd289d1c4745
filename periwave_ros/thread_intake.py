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
"""

import threading
from typing import List

from rclpy.callback_groups import CallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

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

    def __init__(self, node, msg_type, topic: str, callback, qos, **kwargs):
        self._node = node
        self._msg_type = msg_type
        self._group = self.group_type()
        self.subscription = node.create_subscription(msg_type, topic, callback, qos,
                                                     callback_group=self._group, **kwargs)
        self._guard = GuardCondition(None, None, context=node.context)
        self._wait_set = None
        self._handlers = ()
        self._owner = None

    def claim(self) -> None:
        """Take the subscription from the executor (call from the thread that will wait)."""
        self._handlers = tuple(self.subscription.event_handlers)
        self._wait_set = _rclpy.WaitSet(1, 1, 0, 0, 0, len(self._handlers),
                                        self._node.context.handle)
        self._owner = threading.current_thread()
        self._group.owned = True
        self._wake_executor()  # its wait set still holds the subscription and its events

    def release(self) -> None:
        """Give the subscription back to the executor (from the thread that claimed it)."""
        if self._owner is not threading.current_thread():
            return  # not this thread's (a late release of a thread given up on)
        self._owner = None
        self._group.owned = False
        wait_set, self._wait_set = self._wait_set, None
        if wait_set is not None:
            wait_set.destroy_when_not_in_use()
        self._wake_executor()  # its wait set was built without the subscription

    def _wake_executor(self) -> None:
        executor = self._node.executor
        if executor is not None:
            try:
                executor.wake()
            except InvalidHandle:  # shutting down
                pass

    def wake(self) -> None:
        """End a :meth:`wait` early (from any thread)."""
        self._guard.trigger()

    def wait(self, timeout_s: float) -> bool:
        """
        Wait up to ``timeout_s`` for a message or :meth:`wake`; True if a message waits.

        Events that came meanwhile have their callbacks run here, in the caller's thread.
        """
        wait_set = self._wait_set
        if wait_set is None or self._owner is not threading.current_thread():
            return False  # one thread at a time on a wait set (another crashed the process)
        sub, guard, handlers = self.subscription.handle, self._guard.handle, self._handlers
        entered = []
        try:
            for entity in (sub, guard, *handlers):  # in use: not destroyed under the wait
                entity.__enter__()
                entered.append(entity)
            wait_set.clear_entities()
            wait_set.add_subscription(sub)
            wait_set.add_guard_condition(guard)
            for handler in handlers:
                handler.add_to_wait_set(wait_set)
            wait_set.wait(max(0, int(timeout_s * 1e9)))
            for handler in handlers:
                if handler.is_ready(wait_set):
                    data = handler.take_data()
                    if data:
                        handler.callback(data)
            return wait_set.is_ready('subscription', 0)
        except InvalidHandle:  # the node is being destroyed
            return False
        finally:
            for entity in reversed(entered):
                entity.__exit__(None, None, None)

    def take(self) -> List[object]:
        """Return the messages waiting, oldest first (none if the node is being destroyed)."""
        messages = []
        try:
            with self.subscription.handle:
                take = self.subscription.handle.take_message
                for _ in range(MAX_TAKE):
                    taken = take(self._msg_type, False)
                    if taken is None:
                        break
                    messages.append(taken[0])
        except InvalidHandle:
            pass
        return messages

    def destroy(self) -> None:
        """Destroy the wake-up guard (the node destroys the subscription)."""
        self._guard.destroy()
