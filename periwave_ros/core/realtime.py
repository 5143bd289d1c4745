"""
Real-time scheduling of the calling thread (Linux ``SCHED_FIFO``), ROS-free.

The bridge's control thread asks for it through ``control_thread_priority``: on a loaded
machine a thread under ``SCHED_FIFO`` is woken for its deadline ahead of every normal thread,
which is what a 200 Hz cycle beside the rest of the stack needs. The OS grants it to root, to a
process with ``CAP_SYS_NICE``, or up to the ``RLIMIT_RTPRIO`` limit (``rtprio`` in
/etc/security/limits.conf); otherwise it is refused and the thread keeps what it had. Whichever
happens is said, never assumed.
"""

import os
from typing import NamedTuple, Optional, Tuple

MAX_PRIORITY = 99  # sched_get_priority_max(SCHED_FIFO) on Linux
_POLICIES = ('SCHED_OTHER', 'SCHED_BATCH', 'SCHED_IDLE', 'SCHED_FIFO', 'SCHED_RR')
_POLICY_NAMES = {getattr(os, name): name for name in _POLICIES if hasattr(os, name)}


class Scheduling(NamedTuple):
    """What a thread runs under, and why a requested priority is not in effect ('' if it is)."""

    text: str
    problem: str = ''


def scheduling_text(tid: int = 0) -> str:
    """Return the scheduling of thread ``tid`` (0: the calling one), e.g. 'SCHED_FIFO 50'."""
    if not hasattr(os, 'sched_getscheduler'):
        return 'the platform default (no sched_getscheduler here)'
    policy = os.sched_getscheduler(tid)
    name = _POLICY_NAMES.get(policy, f'policy {policy}')
    if policy in (getattr(os, 'SCHED_FIFO', None), getattr(os, 'SCHED_RR', None)):
        return f'{name} {os.sched_getparam(tid).sched_priority}'
    return name


def rtprio_limit_text() -> str:
    """Return the soft RLIMIT_RTPRIO of this process as text ('' where it does not exist)."""
    try:
        import resource
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (ImportError, AttributeError, OSError):
        return ''
    return 'unlimited' if soft == resource.RLIM_INFINITY else str(soft)


def thread_scheduling() -> Optional[Tuple[int, int]]:
    """Return the calling thread's (policy, priority), to give back later; None if unknown."""
    if not hasattr(os, 'sched_getscheduler'):
        return None
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def apply_thread_priority(priority: int,
                          started_with: Optional[Tuple[int, int]] = None) -> Scheduling:
    """
    Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1-99).

    0 gives the thread back ``started_with`` (from :func:`thread_scheduling` when it started:
    what the process was started with, e.g. under ``chrt``), or leaves it as it is if None.
    Return what the thread runs under afterwards and, if the priority asked for is not in
    effect, why (the OS's refusal, with the limit that refused it): the caller says so.
    """
    if not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f'priority {priority}: outside [0, {MAX_PRIORITY}]')
    if priority == 0:
        if started_with is not None and started_with != thread_scheduling():
            policy, level = started_with
            try:
                os.sched_setscheduler(0, policy, os.sched_param(level))
            except OSError as error:
                return Scheduling(scheduling_text(), f'cannot go back to the scheduling the '
                                  f'thread started with ({error.strerror})')
        return Scheduling(scheduling_text())
    if not hasattr(os, 'sched_setscheduler'):
        return Scheduling(scheduling_text(), f'SCHED_FIFO {priority} asked for, but this '
                          'platform has no sched_setscheduler')
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as error:
        limit = rtprio_limit_text()
        return Scheduling(scheduling_text(), (
            f'SCHED_FIFO {priority} refused by the OS ({error.strerror}); allow it with an '
            f'rtprio limit of at least {priority} (limits.conf; this process has '
            f'{limit or "none"}) or CAP_SYS_NICE'))
    return Scheduling(scheduling_text())
