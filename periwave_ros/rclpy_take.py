"""
rclpy_take: the one module that reaches below rclpy's public API, and the switch to do without.

Two hot paths take their messages themselves instead of having an executor call back once per
message: the bridge's control thread (:class:`~periwave_ros.thread_intake.ThreadIntake`, on a
wait set of its own) and the bag recorder (a timer takes every waiting message of its raw
subscriptions every 5 ms). Both need ``Subscription.handle.take_message`` and rclpy's C wait set
(``rclpy.impl``), which rclpy does not promise to keep; only this module touches them.

:data:`AVAILABLE` is false where this rclpy lacks them (checked at import, by name) or where the
environment sets ``PERIWAVE_PUBLIC_RCLPY=1``; the callers then use public rclpy only
(subscription callbacks run by an executor, with their ``MessageInfo``), at the cost measured in
docs/bridge.md ("Public rclpy only").
"""

import os
from typing import List, Optional, Tuple

from rclpy.exceptions import InvalidHandle

try:  # not a public API: rclpy may move or drop it
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    _WAIT_SET = _rclpy.WaitSet
except (ImportError, AttributeError):  # pragma: no cover (the rclpy of today has it)
    _WAIT_SET = None

PUBLIC_ENV = 'PERIWAVE_PUBLIC_RCLPY'


def _available() -> bool:
    if os.environ.get(PUBLIC_ENV, '').strip().lower() in ('1', 'true', 'yes'):
        return False
    if _WAIT_SET is None:
        return False
    from rclpy.subscription import Subscription
    return isinstance(getattr(Subscription, 'handle', None), property)


#: Whether the raw take (and the wait set of a thread's own) is used: see the module.
AVAILABLE = _available()


def take(subscription, limit: int) -> List[Tuple[object, dict]]:
    """
    Take up to ``limit`` waiting messages of ``subscription``: ``(message, info)``, oldest first.

    A raw subscription gives the serialized bytes. ``info`` holds ``source_timestamp`` and
    ``received_timestamp`` [ns]. Raises InvalidHandle if the subscription is being destroyed.
    """
    taken = []
    with subscription.handle:
        take_message = subscription.handle.take_message
        msg_type, raw = subscription.msg_type, subscription.raw
        for _ in range(limit):
            one = take_message(msg_type, raw)
            if one is None:
                break
            taken.append(one)
    return taken


class SubscriptionWaitSet:
    """A wait set of one subscription, its event handlers and one guard condition (one thread)."""

    def __init__(self, subscription, guard, context):
        self._subscription = subscription
        self._guard = guard
        self._handlers = tuple(subscription.event_handlers)
        self._wait_set = _WAIT_SET(1, 1, 0, 0, 0, len(self._handlers), context.handle)

    def wait(self, timeout_s: float) -> Optional[bool]:
        """
        Wait up to ``timeout_s`` for a message or the guard; True if a message waits.

        Events that came meanwhile have their callbacks run here, in the caller's thread.
        None if the subscription is being destroyed.
        """
        wait_set = self._wait_set
        sub, guard, handlers = self._subscription.handle, self._guard.handle, self._handlers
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
            return None
        finally:
            for entity in reversed(entered):
                entity.__exit__(None, None, None)

    def destroy(self) -> None:
        """Destroy the wait set once no wait uses it."""
        self._wait_set.destroy_when_not_in_use()
