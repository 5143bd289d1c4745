"""
launch_shield: keep the virtual bus serving under ``ros2 launch`` until the bridge has stopped.

    python3 -m periwave_ros.launch_shield BRIDGE_PID COMMAND...

On Ctrl-C, launch sends SIGINT to every process it started at the same moment: a virtual
bus that stopped at once would leave the bridge's exit path (torque off on every servo, read
back) talking to a closed pseudo terminal, and the bridge would report torque off not
confirmed. bringup stops its bus after its bridge; under launch this process does it: it
runs COMMAND (the virtual bus or the twin, given ``--parent-pid`` of this process) in a
session of its own, relays its stdout (the device path the launch file waits for), and takes
SIGINT and SIGTERM as a request to stop the bus once BRIDGE_PID has ended (at most
:data:`BRIDGE_STOP_S` later). It also stops when its parent, launch, dies (PR_SET_PDEATHSIG),
the same way; SIGKILLed itself, the bus gets SIGTERM from the kernel. Exits with the bus's
status.
"""

import os
import subprocess
import sys
import threading
import time
from typing import List, Optional

from periwave_ros.virtual_servos import exit_with_parent, SignalStop

BRIDGE_STOP_S = 10.0  # the bridge's exit path confirms torque off within this (bringup's too)
BUS_STOP_S = 5.0
POLL_S = 0.05


def pid_alive(pid: int) -> bool:
    """Tell whether process ``pid`` exists (a zombie counts as ended)."""
    try:
        with open(f'/proc/{pid}/stat', encoding='ascii') as handle:
            return handle.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except (OSError, IndexError):
        return False


def bus_command(command: List[str], parent_pid: int) -> List[str]:
    """Return ``command`` with ``--parent-pid parent_pid`` before its ROS arguments, if any."""
    end = command.index('--ros-args') if '--ros-args' in command else len(command)
    return command[:end] + ['--parent-pid', str(parent_pid)] + command[end:]


def _relay(stream, out) -> None:
    for line in iter(stream.readline, b''):
        out.write(line)
        out.flush()


def run(bridge_pid: int, command: List[str], stop: Optional[SignalStop] = None,
        parent_pid: Optional[int] = None) -> int:
    """Serve ``command`` until a stop and the bridge's end; return its exit status."""
    stop = stop if stop is not None else SignalStop().install()
    if parent_pid is not None and not exit_with_parent(parent_pid):
        return 1  # launch is gone already
    bus = subprocess.Popen(bus_command(command, os.getpid()), stdout=subprocess.PIPE,
                           start_new_session=True)
    relay = threading.Thread(target=_relay, args=(bus.stdout, sys.stdout.buffer), daemon=True)
    relay.start()
    while not stop.wait(0.2):
        if bus.poll() is not None:
            relay.join(timeout=1.0)
            return bus.returncode
    deadline = time.monotonic() + BRIDGE_STOP_S
    while pid_alive(bridge_pid) and time.monotonic() < deadline and bus.poll() is None:
        time.sleep(POLL_S)
    if bus.poll() is None:
        bus.terminate()
    try:
        status = bus.wait(timeout=BUS_STOP_S)
    except subprocess.TimeoutExpired:
        bus.kill()
        status = bus.wait()
    relay.join(timeout=1.0)
    return status


def main(argv: Optional[List[str]] = None) -> int:
    """Run the shield: ``BRIDGE_PID COMMAND...``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if len(argv) < 2 or not argv[0].isdigit():
        print('usage: python3 -m periwave_ros.launch_shield BRIDGE_PID COMMAND...',
              file=sys.stderr)
        return 2
    return run(int(argv[0]), argv[1:], parent_pid=os.getppid())


if __name__ == '__main__':
    sys.exit(main())
