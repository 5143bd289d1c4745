"""
The bridge's control loop, ROS-free: a thread of its own runs the cycle at absolute deadlines.

:class:`ControlLoop` calls :meth:`DynamixelSystem.cycle
<periwave_ros.core.bridge.system.DynamixelSystem.cycle>` once a period, takes ``motor_goals``
itself from an intake (the node's :class:`~periwave_ros.thread_intake.ThreadIntake`: no
executor wake-up per goal), writes goals that arrive between two cycles at once, and reads the
slow poll (:mod:`periwave_ros.core.slow_poll`) in the idle part of its periods. An exception
ends the loop and is handed to ``on_error`` (the node raises it again on its executor, whose
exit path turns torque off).
"""

import sys
import threading
import time
from typing import Callable, Dict, Optional

from periwave_ros.core import bridge_logic as bl
from periwave_ros.core import realtime
from periwave_ros.core.bridge.system import SUPPLY_READ, THROTTLE_S, WATCHDOG_READ
from periwave_ros.core.dxl_bus import DxlError
from periwave_ros.core.slow_poll import SlowPoll

CONTROL_THREAD_JOIN_S = 5.0  # how long stopping the cycle waits for the control thread
# The control thread shares the GIL with the executor (and, in bringup, every other node): a
# thread whose serial reply has come waits up to the interpreter's switch interval (5 ms by
# default) for the GIL, half a 100 Hz period. 0.5 ms bounds that wait.
GIL_SWITCH_INTERVAL_S = 0.0005
SLOW_POLL_GOAL_GUARD_S = 0.0005  # a piece of the slow poll ends this long before a goal is due


class ControlLoop:
    """
    The control thread of a :class:`DynamixelSystem`, from :meth:`start` to :meth:`stop`.

    ``intake`` has ``claim``, ``release``, ``wait(timeout_s)``, ``take()`` and ``wake()``;
    ``accept(msg)`` takes one message of it (under the core lock) and says if it was accepted.
    ``on_error(error)`` gets the exception that ended the thread, ``on_round_done()`` is told
    that a round of the slow poll is in (the node publishes /diagnostics).
    """

    def __init__(self, system, intake, *, accept: Callable[[object], bool],
                 on_error: Callable[[BaseException], None], on_round_done: Callable[[], None]):
        p = system.params
        self.system = system
        self.intake = intake
        self._accept = accept
        self._on_error = on_error
        self._on_round_done = on_round_done
        self.period = 1.0 / p.control_rate  # the control thread's next deadline uses it
        self.thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        # the goals the control thread wrote on arrival since the last cycle (at most one
        # write between two cycles: see _wait_for_deadline)
        self._early_goals: Optional[Dict[int, int]] = None
        self._phase = bl.GoalPhase()  # steers the cycle so that goals meet an idle bus
        self.cpu_s = 0.0  # CPU time the control cycles took (benchmarks)
        self.scheduling = realtime.Scheduling('no control thread yet')
        self.priority_pending = True  # the control thread applies control_thread_priority
        # the slow poll's reads, done by the control thread in the idle part of its periods
        self.slow = SlowPoll(10.0 / p.baud_rate, max_wait_s=0.5 * p.diagnostics_period)

    def start(self) -> None:
        """Start the control thread (after :meth:`stop`, if one runs)."""
        self.stop()
        self.system.last_cycle_start = None
        self.period = 1.0 / self.system.params.control_rate
        self._stop = threading.Event()
        self._early_goals = None
        self._phase = bl.GoalPhase()
        self.priority_pending = True  # a new thread has the executor's scheduling
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
        self.thread = threading.Thread(target=self._run, name='dxl_control', daemon=True)
        self.thread.start()

    def stop(self) -> None:
        """Stop the control thread and wait for it (up to CONTROL_THREAD_JOIN_S)."""
        thread, self.thread = self.thread, None
        self._stop.set()
        self.intake.wake()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=CONTROL_THREAD_JOIN_S)
            if thread.is_alive():
                self.system.log.error(
                    f'the control thread did not end within {CONTROL_THREAD_JOIN_S:g} s; it '
                    'ends at its next step (its stop is set)')
        self.slow.cancel()

    def begin_slow_round(self) -> bool:
        """Begin a round of the slow poll (under the core lock); False if none began."""
        system = self.system
        if self.slow.pending or not system.connected():
            return False
        # the watchdog first: a tripped one matters most
        reads = ([WATCHDOG_READ] if system.params.bus_watchdog > 0.0 else []) + [SUPPLY_READ]
        ids = [i for i in system.bus.ids if not system.core.by_id[i].lost]
        self.slow.byte_time_s = system.byte_time_s
        self.slow.return_delay_s = system.bus.return_delay
        return self.slow.start(reads, ids, time.monotonic())

    def _run(self) -> None:
        """
        Run the control cycle at absolute deadlines (the control thread).

        The executor only wakes for services, parameters and the slow timer, and a cycle
        never waits behind them (nor they behind its serial I/O, beyond the shared lock).
        Goals that arrive between two cycles are written at once (:meth:`_wait_for_deadline`),
        so they reach the wire within about a millisecond of their arrival, not up to a
        period later. A cycle that falls more than a period behind restarts the schedule from
        now: no burst of catch-up cycles.
        """
        try:
            self.intake.claim()
        except Exception as error:  # noqa: B902 (handed to the executor, not swallowed)
            self._on_error(error)
            return
        try:
            self._run_cycles(self._stop)
        finally:
            self.intake.release()

    def _run_cycles(self, stop: threading.Event) -> None:
        lock = self.system.lock
        deadline = time.monotonic()
        busy = 0.0
        cpu_base, cpu_start = self.cpu_s, time.thread_time()
        started_with = realtime.thread_scheduling()
        while not stop.is_set():
            if self.priority_pending:
                self._apply_priority(started_with)
            period = self.period
            deadline += period
            try:
                delay = self._wait_for_deadline(deadline, stop)
                if delay < -period:
                    deadline = time.monotonic()
                if stop.is_set() or not lock.acquire(timeout=period):
                    continue
                try:
                    if stop.is_set():  # stopped while this thread waited for the lock
                        continue
                    # those that came after the wait (the cycle uses them); before the phase
                    # shift, which starts the next cycle's count of first arrivals
                    self._take_goals()
                    started = time.monotonic()
                    deadline += self._phase.shift(started, period, busy)
                    early, self._early_goals = self._early_goals, None
                    self.system.cycle(early)
                finally:
                    lock.release()
                busy = time.monotonic() - started
                self.poll_slowly(deadline + self.period)
                self.cpu_s = cpu_base + time.thread_time() - cpu_start
            except Exception as error:  # noqa: B902 (handed to the executor, not swallowed)
                self._on_error(error)
                return

    def _apply_priority(self, started_with) -> None:
        """Give the control thread (the caller) the scheduling control_thread_priority asks."""
        self.priority_pending = False
        priority = self.system.params.control_thread_priority
        scheduling = realtime.apply_thread_priority(priority, started_with)
        self.scheduling = scheduling
        log = self.system.log
        if scheduling.problem:
            log.warning(f'control_thread_priority {priority}: {scheduling.problem}; the '
                        f'control thread runs under {scheduling.text}')
        else:
            log.info(f'control thread: {scheduling.text}')

    def _wait_for_deadline(self, deadline: float, stop: threading.Event) -> float:
        """
        Wait for ``deadline``; write goals that arrive meanwhile, once. Return the delay left.

        One early write at most between two cycles: a publisher faster than the control rate
        then costs no more bus time than one at the rate (the cycle writes the rest). ``stop``
        is the calling thread's own: a thread given up on (its join timed out) ends at once,
        not on the next thread's event.
        """
        intake, lock = self.intake, self.system.lock
        while True:
            delay = deadline - time.monotonic()
            if delay <= 0.0 or stop.is_set():
                return delay
            if self._early_goals is not None:  # written since the last cycle: the cycle
                self.poll_slowly(deadline)        # takes what comes meanwhile
                stop.wait(max(0.0, deadline - time.monotonic()))
                continue
            if not intake.wait(delay):
                continue
            # the BridgeCore lock only after the node lock, with a timeout: a transition that
            # holds both and stops this thread must not wait for it
            delay = deadline - time.monotonic()
            if stop.is_set() or not lock.acquire(timeout=max(delay, 0.0)):
                continue
            try:
                if self._take_goals() and self._early_goals is None:
                    self._early_goals = self.system.write_arrived_goals()
            finally:
                lock.release()

    def _take_goals(self) -> bool:
        """Accept the motor_goals waiting (control thread); True if any was accepted."""
        messages = self.intake.take()
        if not messages:
            return False
        self._phase.goal_arrived(time.monotonic(), len(messages))
        accepted = False
        for msg in messages:
            accepted = self._accept(msg) or accepted
        return accepted

    def poll_slowly(self, deadline: float) -> None:
        """
        Read pieces of the slow poll while they fit before ``deadline`` (control thread).

        Between cycles, under the node lock (not waited for: a service that holds it has the
        bus), and not into the time a goal is due (``GoalPhase.next_goal``, less
        ``SLOW_POLL_GOAL_GUARD_S``): the poll delays neither a cycle nor a goal, see
        :mod:`periwave_ros.core.slow_poll`. The last piece of a round has /diagnostics
        published with its readings.
        """
        system, slow = self.system, self.slow
        if not slow.pending or not system.lock.acquire(blocking=False):
            return
        try:
            while True:
                with system.core_lock:
                    if not system.connected():
                        slow.cancel()
                        return
                    now = time.monotonic()
                    end = deadline
                    due = self._phase.next_goal(now)
                    if due is not None and now < due < deadline:
                        end = due - SLOW_POLL_GOAL_GUARD_S
                    forced = slow.forced
                    piece = slow.take(end - now, now)
                if piece is None:
                    return
                try:
                    result = system.bus.sync_read(piece.address, piece.length, piece.ids)
                    duration = time.monotonic() - now
                    with system.core_lock:
                        slow.done(piece, duration)
                        system.take_slow_reading(piece, result.data)
                        finished = not slow.pending
                except DxlError as error:  # a lost port, or the re-arming of a watchdog
                    with system.core_lock:
                        if error.port_lost:
                            system.lose_port(error)
                        elif system.every('slow poll', THROTTLE_S):
                            system.log.warning(f'slow poll: {error}')
                    return
                if finished:
                    self._on_round_done()
                    return
                if slow.forced != forced:
                    return  # one piece that did not fit is enough for this period
        finally:
            system.lock.release()
