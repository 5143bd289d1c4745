"""
The one ``main()`` shape every periwave node executable uses (Jazzy style).

``rclpy.init``; build the node; run it (default: spin); ``KeyboardInterrupt`` and
``ExternalShutdownException`` end it quietly; a known error ends it with one line naming what
went wrong and an exit status, not a traceback; ``finally`` runs the node's ``close()`` (if
it has one: torque off, bag closed), destroys it and shuts rclpy down.

Signals: SIGINT, SIGTERM and SIGHUP (unless ``nohup`` ignores it) end a node the way Ctrl-C
does, but at a safe point (:class:`StopSignals`): the handler only notes the signal and wakes
the executor through a guard condition of the node, whose callback raises
``KeyboardInterrupt`` from the executor itself. rclpy's own handlers are not installed: they
shut the context down from another thread while a callback may be publishing, which ended a
node started from a script (SIGINT ignored by inheritance, so only rclpy's handler ran) in an
``RCLError`` traceback ("publisher's context is invalid") now and then; and an interrupt
raised by the handler itself can land inside rclpy's message conversion, where pybind11 turns
it into a ``RuntimeError``. Here the context stays valid until ``close()`` and
``destroy_node()`` are done.
"""

import os
import re
import signal
import sys
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Type

from periwave_ros.core.params import ParamError
import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.logging import LoggingSeverity
from rclpy.signals import SignalHandlerOptions

# a refused start-up parameter: the node cannot start as configured
STARTUP_ERRORS = (ParamError, InvalidParameterValueException, InvalidParameterTypeException)
# what rclpy raises from a callback or a wait once its context was shut down under it
SHUTDOWN_ERRORS = (ExternalShutdownException, _rclpy.RCLError)
# what rcl raises for --ros-args it refuses (rclpy.impl is private: named here, once)
ROS_ARGUMENT_ERRORS = (_rclpy.RCLError, _rclpy.UnknownROSArgsError)

#: Exit status of an executable whose ``--ros-args`` rcl refuses (as for any bad argument).
EXIT_BAD_ROS_ARGS = 2

ErrorRule = Tuple[Tuple[Type[BaseException], ...], int, Callable[[BaseException], str]]


class StopSignals:
    """
    Note SIGINT, SIGTERM and SIGHUP from enter to exit; stop at a safe point.

    The handler records the first signal's name in :attr:`requested` and raises nothing (it
    runs between any two bytecodes of the main thread, inside rclpy's conversions too). A
    thread reads the signal wake-up fd and triggers the guard conditions given to
    :meth:`wake`: the executor wakes (a blocked wait runs no Python handler) and the guard's
    callback, :meth:`check`, raises ``KeyboardInterrupt`` from the executor. Polling loops
    call :meth:`check` themselves. SIGHUP (the terminal closed) keeps ``SIG_IGN`` if it was
    ignored (``nohup``); SIGINT and SIGTERM always stop, even when a script's shell started
    the node with SIGINT ignored. :meth:`hold` ignores the signals for the clean-up (a second
    Ctrl-C must not cut torque off short); exit restores the previous handlers. Outside the
    main thread this does nothing (Python allows signal handlers only there).
    """

    def __init__(self):
        self.active = threading.current_thread() is threading.main_thread()
        self._previous: Dict[int, object] = {}
        self._guards: List[object] = []
        self._lock = threading.Lock()
        self._fds: Optional[Tuple[int, int]] = None
        self._previous_wakeup_fd = -1
        self._thread: Optional[threading.Thread] = None
        self.requested: Optional[str] = None
        self._held = False

    def _on_signal(self, signum, frame) -> None:
        if self.requested is None:
            self.requested = signal.Signals(signum).name

    def check(self) -> None:
        """Raise ``KeyboardInterrupt`` (naming the signal) if a stop came, unless held."""
        if self.requested is not None and not self._held:
            raise KeyboardInterrupt(self.requested)

    def __enter__(self) -> 'StopSignals':
        if not self.active:
            return self
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            previous = signal.getsignal(signum)
            self._previous[signum] = previous
            if signum == signal.SIGHUP and previous == signal.SIG_IGN:
                continue
            signal.signal(signum, self._on_signal)
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        self._fds = (read_fd, write_fd)
        self._previous_wakeup_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        self._thread = threading.Thread(target=self._wake_loop, args=(read_fd,),
                                        name='stop_signals', daemon=True)
        self._thread.start()
        return self

    def wake(self, guard) -> None:
        """Trigger ``guard`` (a GuardCondition of the spinning node) on every stop signal."""
        with self._lock:
            self._guards.append(guard)
        if self.requested is not None:  # came before the guard existed
            guard.trigger()

    def _wake_loop(self, read_fd: int) -> None:
        while True:
            try:
                data = os.read(read_fd, 64)
            except OSError:
                return
            if not data:
                return
            with self._lock:
                for guard in self._guards:
                    try:
                        guard.trigger()
                    except Exception:  # noqa: B902 - a destroyed guard: nothing to wake
                        pass

    def hold(self) -> None:
        """Ignore the stop signals from now on (the clean-up runs to its end)."""
        self._held = True
        if self.active:
            for signum in self._previous:
                if signal.getsignal(signum) == self._on_signal:
                    signal.signal(signum, signal.SIG_IGN)
        self._stop_waking()

    def _stop_waking(self) -> None:
        with self._lock:
            self._guards = []
        if self._fds is None:
            return
        signal.set_wakeup_fd(self._previous_wakeup_fd)
        read_fd, write_fd = self._fds
        self._fds = None
        os.close(write_fd)  # the wake thread reads end-of-file and ends
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        os.close(read_fd)

    def __exit__(self, *exc) -> None:
        self._stop_waking()
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous = {}


class ServiceCalls:
    """
    Service calls from a thread other than the one spinning ``node``, one client kept per name.

    A client made just before its call races discovery: Fast DDS drops the answer when the
    server has not matched the client's reply reader 100 ms after the request came in
    ("failed to send response (timeout): client will not receive response",
    ros2/rmw_fastrtps#467 and #704), so on a loaded machine such a call never returns. Two
    cures: a client is made once per service and kept, so only its first call can race;
    and a call marked ``resend`` (an idempotent one, setting or reading parameters) is sent
    again after 0.5 s, then 1 s, 2 s... while its answer is missing; the first answer wins.
    A call that changes state when repeated (a Trigger that starts a bag, enabling torque)
    is sent once: a lost answer is an error naming the service.

    ``error`` is the caller's exception type; ``while_waiting`` is called between polls
    (bringup checks for a stop request there).
    """

    RESEND_FIRST_S = 0.5
    POLL_S = 0.01

    def __init__(self, node, error: type, while_waiting: Optional[Callable[[], None]] = None):
        self._node = node
        self._error = error
        self._while_waiting = while_waiting
        self._clients: Dict[Tuple[str, type], object] = {}
        self._lock = threading.Lock()

    def client(self, srv_type, name: str):
        """Return the kept client of ``name``; make it on the first use."""
        with self._lock:
            client = self._clients.get((name, srv_type))
            if client is None:
                client = self._node.create_client(srv_type, name)
                self._clients[(name, srv_type)] = client
            return client

    def wait_for(self, srv_type, name: str, timeout: float) -> bool:
        """Make the client of ``name`` now and wait up to ``timeout`` s for its server."""
        return self.client(srv_type, name).wait_for_service(timeout_sec=timeout)

    def call(self, srv_type, name: str, request, timeout: float, *, resend: bool = False):
        """
        Call ``name`` and return the response; raise the caller's error naming the service.

        The error says whether the service is not there within ``timeout`` s, did not
        answer within ``timeout`` s after the request, or failed.
        """
        client = self.client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise self._error(f'service {name} is not available (is its node running?)')
        now = time.monotonic()
        deadline = now + timeout
        gap = self.RESEND_FIRST_S
        resend_at = now + gap if resend else float('inf')
        futures = [client.call_async(request)]
        try:
            while True:
                answered = next((f for f in futures if f.done()), None)
                if answered is not None:
                    break
                if self._while_waiting is not None:
                    self._while_waiting()
                now = time.monotonic()
                if now > deadline:
                    raise self._error(f'service {name} did not answer within {timeout:g} s')
                if now >= resend_at:
                    futures.append(client.call_async(request))
                    gap *= 2
                    resend_at = now + gap
                time.sleep(self.POLL_S)
        finally:
            for future in futures:
                if not future.done():
                    client.remove_pending_request(future)
        if answered.exception() is not None:
            raise self._error(f'service {name} failed: {answered.exception()}')
        return answered.result()


class RosArgumentError(ValueError):
    """rcl refused the ``--ros-args`` of a command line; the text says which and how to fix."""


# rcl's text ends in where it failed in its own sources: not for the user
_RCL_SOURCE = re.compile(r'(, at /\S+:\d+)+\s*$')
_EMPTY_RULE = re.compile(r"'(?:-p|--param) ([^:=\s]+):='")


def describe_ros_argument_error(error: BaseException) -> str:
    """
    Return the one line a user sees for ``--ros-args`` that rcl refuses.

    rcl's own text, without its source locations, and for an empty value (``-p name:=``,
    which is what bash makes of ``-p name:=''``) how to give an empty string: rcl reads the
    value as YAML, so ``-p name:='""'`` is the empty string.
    """
    text = str(error).strip()
    if isinstance(error, _rclpy.UnknownROSArgsError):
        text = f'unknown --ros-args {text}'
    text = text.replace('failed to initialize rcl: ', '')
    text = _RCL_SOURCE.sub('', text).replace('. Error: error not set', '')
    empty = _EMPTY_RULE.search(text)
    if empty:
        name = empty.group(1)
        text += (f' (the value of {name} is empty: rcl refuses that; for an empty string '
                 f"type -p {name}:=\'\"\"\' in bash, i.e. the value \"\" as rcl receives it)")
    return f'bad --ros-args: {text}'


def init_ros(args=None, *, context=None, signal_handler_options=None) -> None:
    """
    ``rclpy.init`` that raises :class:`RosArgumentError` (one line) for refused ``--ros-args``.

    rcl logs its own "Failed to parse global arguments" as well: that line is held back
    during the call (the error says more), and the ``rcl`` logger is left as it was.
    """
    argv = [str(a) for a in (args or [])]
    quiet = not any('rcl:=' in a or a == 'rcl' for a in argv)  # --log-level rcl:=... kept
    if quiet:
        rclpy.logging.set_logger_level('rcl', LoggingSeverity.FATAL)
    try:
        rclpy.init(args=args, context=context, signal_handler_options=signal_handler_options)
    except ROS_ARGUMENT_ERRORS as error:
        raise RosArgumentError(describe_ros_argument_error(error)) from None
    finally:
        if quiet:
            rclpy.logging.set_logger_level('rcl', LoggingSeverity.UNSET)


def ros_arguments(argv: Optional[Sequence[str]]) -> List[str]:
    """Return ``argv`` from its first ``--ros-args`` on, for a child process (empty if none)."""
    argv = list(argv or [])
    return argv[argv.index('--ros-args'):] if '--ros-args' in argv else []


def _executable_name(name: str) -> str:
    """Return ``name``, or for the default one the executable's (``dynamixel_bridge``)."""
    if name != 'periwave_ros' or not sys.argv or not sys.argv[0]:
        return name
    return os.path.splitext(os.path.basename(sys.argv[0]))[0] or name


def run_node(node_factory, args=None, *, name: str = 'periwave_ros',
             run: Optional[Callable[[object], Optional[int]]] = None,
             errors: Sequence[ErrorRule] = (),
             startup_errors: Tuple[Type[BaseException], ...] = ()) -> int:
    """
    Create the node with ``node_factory()``, run it until shutdown, return the exit status.

    ``run(node)`` replaces ``rclpy.spin(node)`` and may return a status. ``errors`` are
    ``(exception types, exit status, message)`` rules tried in order before the default
    rule (start-up parameter errors: status 2, the error's own text). ``startup_errors`` are
    further types that mean "cannot start as configured" (a missing servo, a busy port):
    status 2 as well. ``name`` names the logger used before the node exists. On the way out
    the node's ``close()`` runs (if it has one); one that returns False (the bridge: torque
    off not confirmed by every servo) makes a status 0 into 1. ``--ros-args`` that rcl
    refuses end it before any node with one line (:func:`init_ros`) and status 2.
    """
    rules = list(errors) + [(STARTUP_ERRORS + tuple(startup_errors), 2, str)]
    handled = tuple(t for types, _, _ in rules for t in types)
    with StopSignals() as stop:
        try:
            init_ros(args, signal_handler_options=(
                SignalHandlerOptions.NO if stop.active else None))
        except RosArgumentError as error:
            print(f'{_executable_name(name)}: {error}', file=sys.stderr, flush=True)
            return EXIT_BAD_ROS_ARGS
        logger = rclpy.logging.get_logger(name)
        node = None
        status = 0
        try:
            node = node_factory()
            logger = node.get_logger()
            stop.wake(node.create_guard_condition(stop.check))
            if run is None:
                rclpy.spin(node)
            else:
                status = run(node) or 0
        except KeyboardInterrupt:
            pass
        except SHUTDOWN_ERRORS:
            if rclpy.ok():  # a real error, not the context shut down by someone else
                raise
        except handled as error:
            for types, code, message in rules:
                if isinstance(error, types):
                    logger.fatal(message(error))
                    status = code
                    break
        finally:
            stop.hold()
            if node is not None:
                close = getattr(node, 'close', None)
                # a close() that says False (the bridge: torque off not confirmed) fails the exit
                if close is not None and close() is False and status == 0:
                    status = 1
                node.destroy_node()
            rclpy.try_shutdown()
    return status
