"""
Goal latency in bringup: from a ``joint_targets`` stamp to the goal bytes on the bus.

Builds the stack as ``bringup`` does (its nodes, its executor threads, the paced virtual bus in
a process of its own, the recorder and the trial monitor), walks the gait at 100 Hz and times
every goal along its way, keyed by the stamp the gait gave it:

* gait: the tick has published (the stamp is taken at the start of the tick);
* kinematics: its ``joint_targets`` callback starts, and ends (``motor_goals`` published);
* bridge: its control thread takes the ``motor_goals`` message (``_accept_goals``);
* bus: the Sync Write of GOAL_POSITION that first carries that goal is handed to the port
  (``PortHandler.writePort``; its 26 bytes then take 0.26 ms on a 1 Mbit/s wire).

Each executor layout of bringup (``--layout``; the threaded ones with the gait's tick aligned
2.5 ms before the bridge's cycle, as bringup does; ``bridge_process``, bringup's default, with
the bridge in a process of its own, this script's ``--bridge-child``, which marks its points
and its cycles and hands them back when it ends) runs in turn in one run, side by side, and
prints p50 / p99 / p99.9 / max of each point from the stamp, the share of goals that missed
the bridge cycle after them (a goal that arrives during a cycle waits for the next one), and
the load average before and after, the bridge's late cycles and the CPU of the processes.
Figures, not a test: run it twice, report medians, and
say that the machine was shared.

Run: ``PYTHONPATH=. python benchmarks/bench_latency.py`` (about 30 s per layout), or
``--layouts motor_path --seconds 60``.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from types import SimpleNamespace

from bench_recorder import cpu_seconds  # a process's CPU time from /proc
from dynamixel_sdk import PortHandler
from periwave_ros import bringup, trial_runner
from periwave_ros.bag_recorder import BagRecorder
from periwave_ros.cable_kinematics import CableKinematicsNode
from periwave_ros.core import control_table as ct
from periwave_ros.core.cycle_stats import CycleStats
from periwave_ros.dynamixel_bridge import DynamixelBridgeNode
from periwave_ros.gait_generator import GaitGeneratorNode
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from std_srvs.srv import SetBool, Trigger

INST_SYNC_WRITE = 0x83
POINTS = ('gait', 'kin_in', 'kin_out', 'bridge_in', 'bus')
LABELS = {'gait': 'gait published', 'kin_in': 'kinematics callback', 'kin_out':
          'motor_goals published', 'bridge_in': 'bridge takes it', 'bus': 'goal bytes to port'}


class Probe:
    """Wall-clock times [s] of each goal at each point, keyed by its stamp [ns]."""

    def __init__(self):
        self.times = {point: {} for point in POINTS}
        self.latest_goal_stamp = None
        self.recording = False

    def mark(self, point, stamp_ns, when=None):
        if self.recording and stamp_ns not in self.times[point]:
            self.times[point][stamp_ns] = time.time() if when is None else when


PROBE = Probe()


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def instrument() -> None:
    """Wrap the callbacks (before the nodes exist, so the wrappers are what they bind)."""
    tick = GaitGeneratorNode._tick

    def timed_tick(node):
        tick(node)
        last = getattr(node, '_last_time', None)  # the stamp the tick just published
        if last is not None:
            PROBE.mark('gait', last.nanoseconds)

    on_targets = CableKinematicsNode._on_targets

    def timed_targets(node, msg):
        stamp = _stamp_ns(msg)
        PROBE.mark('kin_in', stamp)
        on_targets(node, msg)
        PROBE.mark('kin_out', stamp)

    accept_goals = DynamixelBridgeNode._accept_goals

    def timed_goals(node, msg):
        stamp = _stamp_ns(msg)
        PROBE.mark('bridge_in', stamp)
        PROBE.latest_goal_stamp = stamp  # before: the goal may be written right after
        return accept_goals(node, msg)

    write_port = PortHandler.writePort

    def timed_write(port, packet):
        when = time.time()
        result = write_port(port, packet)
        if (len(packet) > 9 and packet[7] == INST_SYNC_WRITE
                and packet[8] | (packet[9] << 8) == ct.GOAL_POSITION.address
                and PROBE.latest_goal_stamp is not None):
            PROBE.mark('bus', PROBE.latest_goal_stamp, when)
        return result

    GaitGeneratorNode._tick = timed_tick
    CableKinematicsNode._on_targets = timed_targets
    DynamixelBridgeNode._accept_goals = timed_goals
    PortHandler.writePort = timed_write


BRIDGE_CHILD = '--bridge-child'  # bench_latency.py --bridge-child OUT PARENT_PID --ros-args ..


def bridge_child(argv) -> int:
    """
    Run the instrumented bridge of layout 'bridge_process' (bringup's bridge process, timed).

    Marks 'bridge in' and 'bus' as :func:`instrument` does, and every control cycle (wall
    time, duration, late); writes them to ``OUT`` (JSON) when it ends (SIGTERM), for the
    parent to keep those of its measured window.
    """
    out, rest = argv[0], argv[1:]
    instrument()
    PROBE.recording = True
    cycles = []
    record = CycleStats.record

    def timed_record(stats, start, duration, period):
        late = record(stats, start, duration, period)
        cycles.append((time.time(), duration, late))
        return late

    CycleStats.record = timed_record
    try:
        return bringup.run_bridge_child(rest)
    finally:
        with open(out, 'w') as handle:
            json.dump({'bridge_in': PROBE.times['bridge_in'], 'bus': PROBE.times['bus'],
                       'cycles': cycles}, handle)


def percentile(ordered, fraction):
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


def start_recorder_process(bags: str, domain_id: int):
    """Start a recording bag_recorder in a process of its own (``--recorder process``)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    return subprocess.Popen([sys.executable, '-m', 'periwave_ros.bag_recorder', '--ros-args',
                             '-p', f'output_dir:={bags}'], env=env, start_new_session=True)


def run_layout(layout: str, seconds: float, domain_id: int, lead_s: float,
               recorder_in: str = 'process', control_rate: float = 100.0,
               priority: int = 0, bus_priority: int = 0) -> dict:
    """Run the stack with one layout; return the latency figures [ms]."""
    PROBE.__init__()
    args = SimpleNamespace(baud=1_000_000, return_delay_us=0.0, no_pace=False, world=None,
                           virtual_bus_priority=bus_priority)
    bus, port = bringup.start_virtual_servos(args)
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    in_process = layout != 'bridge_process'
    spinners = bringup.Spinners(context, events=not in_process)  # as bringup does
    scratch = tempfile.mkdtemp(prefix='bench_latency_')
    nodes = []
    bridge = recorder = recorder_process = bridge_process = None
    try:
        monitor = bringup.TrialMonitor(context)
        nodes.append(monitor)
        spinners.spin('watch', [monitor])
        gait = GaitGeneratorNode(context=context, parameter_overrides=[
            Parameter('frequency', value=bringup.BRISK_FREQUENCY),
            Parameter('cycles', value=0)])
        kinematics = CableKinematicsNode(context=context)
        calibration = os.path.join(scratch, 'calibration.yaml')
        child_out = os.path.join(scratch, 'bridge_child.json')
        if in_process:
            bridge = DynamixelBridgeNode(context=context, parameter_overrides=[
                Parameter('port', value=port), Parameter('control_rate', value=control_rate),
                Parameter('calibration_file', value=calibration),
                Parameter('control_thread_priority', value=priority)])
        else:
            bridge_process = bringup.start_bridge_process(
                port, args.baud, calibration,
                ['--ros-args', '-p', f'control_rate:={float(control_rate)!r}',
                 '-p', f'control_thread_priority:={priority}'],
                child=[sys.executable, os.path.abspath(__file__), BRIDGE_CHILD, child_out,
                       str(os.getpid())])
        bags = os.path.join(scratch, 'bags')
        if recorder_in == 'inline':
            recorder = BagRecorder(context=context, parameter_overrides=[
                Parameter('output_dir', value=bags)])
        else:
            recorder_process = start_recorder_process(bags, domain_id)
        nodes += [gait, kinematics] + [n for n in (bridge, recorder) if n is not None]
        if bridge is not None:
            bridge.start()
        bringup.spin_stack(spinners, gait=gait, kinematics=kinematics, bridge=bridge,
                           recorder=recorder, layout=layout)
        if recorder is not None:
            recorder.start_recording()

        def bridge_up():
            if bridge_process is not None and bridge_process.poll() is not None:
                raise RuntimeError(f'the bridge process ended ({bridge_process.returncode})')
            return monitor.bridge_state not in (None, 'starting')

        bringup.wait_for(bridge_up, bringup.BRIDGE_PROCESS_START_S, 'the bridge')
        for srv, name, request in (
                (Trigger, '/dynamixel_bridge/capture_calibration', Trigger.Request()),
                (SetBool, '/dynamixel_bridge/enable_torque', SetBool.Request(data=True))):
            reply = monitor.call(srv, name, request)
            if not reply.success:
                raise RuntimeError(f'{name}: {reply.message}')
        bringup.wait_for(lambda: monitor.near_neutral(gait.generator.neutral()), 20,
                         'the neutral pose')
        lead = None
        if lead_s > 0.0 and layout not in ('single', 'bridge_process'):  # as bringup does
            lead = bringup.align_gait_to_bridge(gait, bridge, lead_s)
        reply = monitor.call(Trigger, '/gait_generator/start', Trigger.Request())
        time.sleep(2.5)  # the ramp-in, then measure the walking gait
        load_before = os.getloadavg()
        if bridge is not None:
            # the walking gait's cycles only
            bridge.hardware.stats = type(bridge.stats)(window=100000)
        pids = [os.getpid()] + ([bridge_process.pid] if bridge_process is not None else [])
        cpu_before = [cpu_seconds(pid) for pid in pids]
        window = (time.time(), None)
        PROBE.recording = True
        time.sleep(seconds)
        PROBE.recording = False
        window = (window[0], time.time())
        cpu = [(cpu_seconds(pid) - before) / seconds for pid, before in zip(pids, cpu_before)]
        load_after = os.getloadavg()
        if bridge is not None:
            cycles = bridge.stats
            late, durations = cycles.missed, sorted(cycles.durations)
    finally:
        spinners.shutdown(timeout_s=2.0)
        if bridge is not None:
            bridge.close()
        if bridge_process is not None:
            problem = bringup.stop_bridge_process(bridge_process)
            if problem is not None:
                print(f'[ERROR] {problem}', file=sys.stderr)
        if recorder is not None:
            recorder.close()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        bringup.stop_virtual_servos(bus)
        if recorder_process is not None:
            trial_runner.stop_recorder_process(recorder_process)
    if bridge_process is not None:  # the child's marks and cycles, of the measured window
        with open(child_out) as handle:
            child = json.load(handle)
        for point in ('bridge_in', 'bus'):
            PROBE.times[point] = {int(stamp): when for stamp, when in child[point].items()}
        inside = [(duration, was_late) for when, duration, was_late in child['cycles']
                  if window[0] <= when <= window[1]]
        late, durations = sum(1 for _, was_late in inside if was_late), sorted(
            duration for duration, _ in inside)
    count = len(durations)
    bridge_text = (f'bridge at {control_rate:g} Hz: cycles {count}, late {late} '
                   f'({100 * late / max(1, count):.2f} %), cycle median '
                   f'{1e3 * percentile(durations, 0.5) if durations else 0.0:.2f} ms; CPU '
                   + ('of the process' if in_process else 'of the stack, of the bridge')
                   + ' ' + ', '.join(f'{100 * share:.0f} %' for share in cpu))
    return summarize(layout, lead, load_before, load_after, bridge_text)


def summarize(layout, lead, load_before, load_after, bridge_text) -> dict:
    times = PROBE.times
    stamps = sorted(s for s in times['gait'] if s in times['bus'])
    rows = {}
    for point in POINTS:
        values = sorted((times[point][s] - s * 1e-9) * 1e3 for s in stamps if s in times[point])
        if values:
            rows[point] = [percentile(values, 0.5), percentile(values, 0.99),
                           percentile(values, 0.999), values[-1]]
    bus = [(times['bus'][s] - s * 1e-9) * 1e3 for s in stamps]
    # a goal the cycle after its stamp did not carry waits a whole period for the next one
    missed = sum(1 for value in bus if value > 10.0)
    lost = len(times['gait']) - len(stamps)
    return {'layout': layout, 'lead': lead, 'rows': rows, 'samples': len(stamps),
            'missed': missed, 'lost': lost, 'load': (load_before, load_after),
            'bridge': bridge_text}


def print_result(result: dict, priority: int = 0) -> None:
    lead = result['lead']
    print(f'\n== layout {result["layout"]}'
          + (f', control_thread_priority {priority} (SCHED_FIFO)' if priority else '')
          + (f' (gait leads the bridge cycle by {lead * 1e3:.2f} ms)' if lead else ''))
    print(f'load average before {result["load"][0][0]:.2f}, after {result["load"][1][0]:.2f} '
          f'(1 min); {result["samples"]} goals; {result["bridge"]}')
    print(f'  {"from the joint_targets stamp to":<28} {"p50":>7} {"p99":>7} {"p99.9":>7} '
          f'{"max":>7}  [ms]')
    for point in POINTS:
        if point in result['rows']:
            row = result['rows'][point]
            print(f'  {LABELS[point]:<28} ' + ' '.join(f'{v:7.2f}' for v in row))
    print(f'  goals that waited for a later cycle (> 10 ms): {result["missed"]} of '
          f'{result["samples"]}; goals never written: {result["lost"]} (superseded by the '
          'next one before a cycle, or not yet written at the end)')


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--layouts', nargs='+', default=list(bringup.LAYOUTS),
                        choices=bringup.LAYOUTS)
    parser.add_argument('--seconds', type=float, default=20.0, help='measured per layout')
    parser.add_argument('--recorder', choices=('process', 'inline'), default='process',
                        help="where the bag recorder runs: a process of its own (bringup's "
                        "default) or bringup's process (--recorder-inline)")
    parser.add_argument('--domain-id', type=int, default=int(os.environ.get(
        'ROS_DOMAIN_ID', '142')), help='ROS domain (default: ROS_DOMAIN_ID or 142)')
    parser.add_argument('--lead-ms', type=float, default=bringup.GAIT_LEAD_S * 1e3,
                        help='how long the gait ticks before the bridge cycle (default: '
                        "bringup's; 0: not aligned)")
    parser.add_argument('--control-rate', type=float, default=100.0,
                        help="the bridge's control_rate [Hz] (the gait stays at 100 Hz)")
    parser.add_argument('--priorities', type=int, nargs='+', default=[0], metavar='N',
                        help="the bridge's control_thread_priority (0: normal scheduling; "
                        '1-99: SCHED_FIFO); each layout runs once per value, in turn')
    parser.add_argument('--bus-priority', type=int, default=0, metavar='N',
                        help='the virtual bus under SCHED_FIFO at N (1-99), as servos with '
                        'processors of their own (0: normal scheduling, it competes for the '
                        'CPUs with the stack)')
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == [BRIDGE_CHILD]:
        return bridge_child(argv[1:])
    args = parser.parse_args(argv)
    os.environ['ROS_DOMAIN_ID'] = str(args.domain_id)  # for the bridge process too
    instrument()
    print(f'bench_latency: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} '
          f'(1 min) at the start; gait 100 Hz, bridge {args.control_rate:g} Hz, paced '
          '1 Mbit/s virtual bus'
          + (f' under SCHED_FIFO {args.bus_priority}' if args.bus_priority else ''))
    for layout in args.layouts:
        for priority in args.priorities:
            result = run_layout(layout, args.seconds, args.domain_id, args.lead_ms * 1e-3,
                                args.recorder, args.control_rate, priority,
                                args.bus_priority)
            print_result(result, priority)
    return 0


if __name__ == '__main__':
    sys.exit(main())
