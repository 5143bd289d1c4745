"""
Benchmark the dynamixel_bridge against a paced virtual bus: cycle time, rate, goal latency.

The virtual bus runs in a process of its own (as ``virtual_servos --pace`` does), paces every
byte at 1 Mbit/s and records when each GOAL_POSITION write of motor1 has fully arrived. The
bridge and a ``motor_goals`` publisher share one single-threaded executor, as in ``bringup``.

Figures:

* bridge cycle time (one Sync Write + one Sync Read + publishing), median and p99, against
  the wire time of that cycle at 1 Mbit/s;
* the highest ``control_rate`` held without late cycles (a sweep);
* latency from a ``motor_goals`` header.stamp to the arrival of its goal bytes on the bus,
  p50 and p99, at 100 and 200 Hz.

Run: ``PYTHONPATH=. python benchmarks/bench_bridge.py`` (about a minute).
"""

import argparse
import math
import multiprocessing
import os
import resource
import sys
import tempfile
import threading
import time

IDS = tuple(range(1, 9))
NAMES = tuple(f'motor{i}' for i in IDS)


def process_cpu_s():
    """Return the CPU time [s] of this process, every thread, user + system."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def serve_bus(conn, baud, return_delay_units, pace, ids=IDS):
    """Child process: a paced virtual bus that logs goal arrivals of ID 1."""
    from periwave_ros.core import control_table as ct
    from periwave_ros.core.virtual_bus import VirtualBus
    IDS = tuple(ids)  # noqa: N806 (the module constant, for this bus)
    arrivals = []

    def on_write(wall, dxl_id, address, data):
        if dxl_id == 1 and address == ct.GOAL_POSITION.address and len(data) == 4:
            arrivals.append((wall, int.from_bytes(data, 'little', signed=True)))

    bus = VirtualBus(IDS, baud=baud, pace=pace)
    bus.add_write_listener(on_write)
    bus.start()
    for dxl_id in IDS:
        bus.axis(dxl_id).set_register(ct.RETURN_DELAY_TIME, return_delay_units)
    conn.send((bus.device_path, {i: bus.axis(i).register(ct.PRESENT_POSITION) for i in IDS}))
    while True:
        command = conn.recv()
        if command == 'log':
            conn.send(list(arrivals))
            arrivals.clear()
        elif command == 'counts':
            conn.send(dict(bus.instruction_counts))
        else:
            break
    bus.close()


def bare_sdk_loop(conn, port, baud, ids, rate, seconds):
    """
    Child process: the loop a user might write with plain dynamixel_sdk, for comparison.

    GroupSyncWrite of GOAL_POSITION (a new goal every cycle) + GroupSyncRead of
    PRESENT_LOAD..PRESENT_POSITION (126..135) of every servo, getData of the three values,
    then sleep to the next absolute deadline; readPort waits in select() (at most 1 ms) instead
    of spinning, as the bridge's port does. Sends back cycles, late cycles, CPU and wall time.
    """
    import select as select_module
    from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite
    from dynamixel_sdk import PacketHandler, PortHandler

    class SelectPort(PortHandler):

        def readPort(self, length):  # noqa: N802 (SDK method name)
            data = self.ser.read(length)
            if not data:
                remaining_ms = self.packet_timeout - self.getTimeSinceStart()
                if remaining_ms > 0.0:
                    select_module.select([self.ser.fileno()], [], [],
                                         min(remaining_ms, 1.0) / 1000.0)
                    data = self.ser.read(length)
            return data

    handler = SelectPort(port)
    handler.setBaudRate(baud)
    handler.ser.timeout = 0
    packet = PacketHandler(2.0)
    sync_write = GroupSyncWrite(handler, packet, 116, 4)
    sync_read = GroupSyncRead(handler, packet, 126, 10)
    for dxl_id in ids:
        sync_write.addParam(dxl_id, [0, 0, 0, 0])
        sync_read.addParam(dxl_id)
    period = 1.0 / rate
    cycles = late = failures = 0
    durations = []
    cpu0, start = process_cpu_s(), time.monotonic()
    deadline, previous = start, None
    while deadline - start < seconds:
        began = time.monotonic()
        started_late = previous is not None and began - previous > 1.5 * period
        previous = began
        for dxl_id in ids:
            goal = 2048 + (cycles % 100)
            sync_write.changeParam(dxl_id, list(goal.to_bytes(4, 'little', signed=True)))
        sync_write.txPacket()
        if sync_read.txRxPacket() != COMM_SUCCESS:
            failures += 1
        for dxl_id in ids:
            sync_read.getData(dxl_id, 132, 4)
            sync_read.getData(dxl_id, 128, 4)
            sync_read.getData(dxl_id, 126, 2)
        cycles += 1
        durations.append(time.monotonic() - began)
        late += started_late or durations[-1] > period  # as CycleStats counts a late cycle
        deadline += period
        pause = deadline - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        elif -pause > period:
            deadline = time.monotonic()  # fell behind: restart from now, as the bridge does
    cpu, elapsed = process_cpu_s() - cpu0, time.monotonic() - start
    handler.closePort()
    conn.send({'cycles': cycles, 'late': late, 'cpu': cpu, 'elapsed': elapsed,
               'median': percentile(durations, 0.5), 'failures': failures})


def goal_talker(conn, names):
    """
    Child process: publish numbered motor_goals on command, as the gait's side would.

    motor1 steps one tick per message, so each goal's bytes are recognisable on the bus.
    Commands: ('start', rate), ('mark',) (forget what was sent so far), ('stop',) (sends back
    {index: stamp [s]}), ('quit',).
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('bench_goals', context=context)
    pub = node.create_publisher(JointState, 'motor_goals', 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    sent, index, timer = {}, [0], None

    def publish():
        index[0] = index[0] % 7000 + 1  # within position_max (7000 ticks = 10.7 rad < 12)
        msg = JointState()
        now = node.get_clock().now()
        msg.header.stamp = now.to_msg()
        msg.name = list(names)
        msg.position = [index[0] * 2 * math.pi / 4096] + [0.0] * (len(names) - 1)
        sent[index[0]] = now.nanoseconds * 1e-9
        pub.publish(msg)

    conn.send('ready')
    while True:
        executor.spin_once(timeout_sec=0.002)
        if not conn.poll():
            continue
        command = conn.recv()
        if command[0] == 'start':
            timer = node.create_timer(1.0 / command[1], publish)
        elif command[0] == 'mark':
            sent.clear()
        elif command[0] == 'stop':
            node.destroy_timer(timer)
            conn.send(dict(sent))
        else:
            break
    node.destroy_node()
    rclpy.try_shutdown(context=context)


def run_bare(args, ids, rate, seconds):
    """Run :func:`bare_sdk_loop` against a paced bus process of its own; return its figures."""
    spawn = multiprocessing.get_context('spawn')
    bus_conn, bus_child = spawn.Pipe()
    bus = spawn.Process(target=serve_bus, args=(
        bus_child, args.baud, int(round(args.return_delay_us / 2.0)), not args.no_pace, ids),
        daemon=True)
    bus.start()
    port, _ = bus_conn.recv()
    loop_conn, loop_child = spawn.Pipe()
    loop = spawn.Process(target=bare_sdk_loop,
                         args=(loop_child, port, args.baud, ids, rate, seconds), daemon=True)
    loop.start()
    result = loop_conn.recv()
    loop.join(timeout=5)
    bus_conn.send('stop')
    bus.join(timeout=5)
    return result


def timer_jitter(samples=300, period=0.002):
    """Return (p99, max) [s] of sleep overshoot: what this machine does to any periodic task."""
    overshoot = []
    for _ in range(samples):
        started = time.perf_counter()
        time.sleep(period)
        overshoot.append(time.perf_counter() - started - period)
    return percentile(overshoot, 0.99), max(overshoot)


def percentile(values, fraction):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))] if ordered else math.nan


class Bench:
    """The bridge on the bus process, plus a publisher of numbered motor goals."""

    def __init__(self, args, ids=IDS):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        from periwave_ros.core import bridge_logic as bl
        from periwave_ros.dynamixel_bridge import DynamixelBridgeNode
        from rclpy.task import Future
        self._future_type = Future
        self._parameter = Parameter
        self._bl = bl
        spawn = multiprocessing.get_context('spawn')
        self.conn, child = spawn.Pipe()
        self.ids = tuple(ids)
        self.names = tuple(f'motor{i}' for i in self.ids)
        self.process = spawn.Process(target=serve_bus, args=(
            child, args.baud, int(round(args.return_delay_us / 2.0)), not args.no_pace,
            self.ids), daemon=True)
        self.process.start()
        port, positions = self.conn.recv()
        self.zero = positions[1]
        self.tmp = tempfile.TemporaryDirectory()
        calibration = os.path.join(self.tmp.name, 'calibration.yaml')
        bl.save_calibration(calibration,
                            [bl.Motor(n, i, -1, 1) for n, i in zip(self.names, self.ids)],
                            {n: positions[i] for n, i in zip(self.names, self.ids)})
        count = len(self.ids)
        self.context = Context()
        rclpy.init(context=self.context)
        self.bridge = DynamixelBridgeNode(context=self.context, parameter_overrides=[
            Parameter('port', value=port), Parameter('baud_rate', value=args.baud),
            Parameter('calibration_file', value=calibration),
            Parameter('torque_policy', value='on_start'),
            Parameter('control_rate', value=100.0), Parameter('command_timeout', value=0.5),
            Parameter('diagnostics_period', value=1.0),
            Parameter('motor_ids', value=list(self.ids)),
            Parameter('motor_names', value=list(self.names)),
            Parameter('position_min', value=[-12.0] * count),
            Parameter('position_max', value=[12.0] * count)])
        self.bridge.start()
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.bridge)
        self.talker, talker_child = spawn.Pipe()  # the gait's side: a process of its own
        self.talker_process = spawn.Process(target=goal_talker, args=(talker_child, self.names),
                                            daemon=True)
        self.talker_process.start()
        self.talker.recv()  # ready
        self.sent = {}
        self.rclpy = rclpy

    def spin(self, seconds):
        """
        Spin the bridge's executor as a node's main() does, for ``seconds``.

        No timeout is passed to the executor: rclpy 7.1 builds a timeout timer on every
        spin_once(timeout_sec), which would be the benchmark's cost, not the bridge's; a
        Future completed from a thread ends the spin (the goals wake the executor often).
        """
        future = self._future_type()
        stopper = threading.Timer(seconds, future.set_result, (True,))
        stopper.start()
        self.executor.spin_until_future_complete(future)
        stopper.join()

    def run(self, rate, seconds, goal_rate=None):
        """Run at ``rate`` Hz for ``seconds``; return cycle stats and goal latencies [s]."""
        results = self.bridge.set_parameters([self._parameter('control_rate', value=rate)])
        assert results[0].successful, results[0].reason
        self.talker.send(('start', goal_rate or rate))
        self.spin(0.5)
        self.conn.send('log')
        self.conn.recv()
        self.talker.send(('mark',))
        self.bridge.hardware.stats = self._bl.CycleStats(window=100000)
        reads_before = sum(s.reads - s.answers for s in self.bridge._core.status.values())
        cpu0 = process_cpu_s()
        thread_cpu0 = self.bridge.control_loop.cpu_s
        started = time.monotonic()
        self.spin(seconds)
        elapsed = time.monotonic() - started
        cpu = process_cpu_s() - cpu0
        thread_cpu = self.bridge.control_loop.cpu_s - thread_cpu0
        self.talker.send(('stop',))
        self.sent = self.talker.recv()
        stats = self.bridge.stats
        self.conn.send('log')
        arrivals = self.conn.recv()
        latencies, seen = [], set()
        for wall, value in arrivals:
            index = value - self.zero
            if index in self.sent and index not in seen:
                seen.add(index)
                latencies.append(wall - self.sent[index])
        misses = sum(s.reads - s.answers for s in self.bridge._core.status.values())
        return {'rate': rate, 'cycles': stats.cycles, 'elapsed': elapsed,
                'missed': stats.missed, 'median': stats.median,
                'p99': stats.percentile(0.99), 'max': stats.maximum,
                'latencies': latencies, 'sent': len(self.sent),
                'comm_misses': misses - reads_before, 'state': self.bridge._core.state.value,
                'cpu': cpu, 'thread_cpu': thread_cpu}

    def close(self):
        self.executor.shutdown(timeout_sec=1.0)
        self.bridge.close()
        self.bridge.destroy_node()
        self.talker.send(('quit',))
        self.talker_process.join(timeout=5)
        self.rclpy.try_shutdown(context=self.context)
        self.conn.send('stop')
        self.process.join(timeout=5)
        self.tmp.cleanup()


def cpu_comparison(args):
    """Print process CPU per cycle: the bare SDK loop and the bridge, side by side."""
    from periwave_ros.core.dxl_bus import sync_cycle_wire_time
    print('\n== process CPU per cycle: bare dynamixel_sdk loop vs the bridge (same paced bus, '
          'same rate, one after the other; the bridge follows goals published at the rate by '
          'another process)')
    for count in (int(c) for c in args.servos.split(',')):
        ids = tuple(range(1, count + 1))
        wire = sync_cycle_wire_time(count, args.baud, args.return_delay_us * 1e-6)
        bench = Bench(args, ids)
        try:
            for rate in (float(r) for r in args.cpu_rates.split(',')):
                bare = run_bare(args, ids, rate, args.cpu_seconds)
                bridge = bench.run(rate, args.cpu_seconds, goal_rate=args.goal_rate or None)
                bare_cpu = bare['cpu'] / max(1, bare['cycles'])
                bridge_cpu = bridge['cpu'] / max(1, bridge['cycles'])
                load = ' '.join(f'{x:.2f}' for x in os.getloadavg())
                print(f'{count:2d} servos {rate:4.0f} Hz (wire {1e3 * wire:.2f} ms, load {load}):'
                      f' bare CPU {1e3 * bare_cpu:.3f} ms/cycle, cycle median '
                      f'{1e3 * bare["median"]:.2f} ms, '
                      f'{100 * bare["late"] / max(1, bare["cycles"]):.1f} % late; bridge CPU '
                      f'{1e3 * bridge_cpu:.3f} ms/cycle, cycle median '
                      f'{1e3 * bridge["median"]:.2f} ms, '
                      f'{100 * bridge["missed"] / max(1, bridge["cycles"]):.1f} % late, '
                      f'{bridge["cycles"] / bridge["elapsed"]:.1f} Hz achieved, of which '
                      f'the control thread {1e3 * bridge["thread_cpu"] / bridge["cycles"]:.3f} '
                      'ms/cycle; '
                      f'ratio bridge/bare {bridge_cpu / bare_cpu:.2f}')
        finally:
            bench.close()


def main(argv=None):
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--baud', type=int, default=1_000_000)
    parser.add_argument('--return-delay-us', type=float, default=0.0,
                        help='RETURN_DELAY_TIME of the virtual servos [us] (factory: 500)')
    parser.add_argument('--seconds', type=float, default=6.0, help='per latency run')
    parser.add_argument('--sweep-seconds', type=float, default=3.0, help='per sweep rate')
    parser.add_argument('--rates', default='100,150,200,250,300,350,400,500',
                        help='control rates of the sweep [Hz]')
    parser.add_argument('--no-pace', action='store_true', help='do not pace the virtual bus')
    parser.add_argument('--servos', default='8,16,24',
                        help='servo counts of the CPU comparison with the bare SDK loop')
    parser.add_argument('--cpu-rates', default='100,200',
                        help='control rates of the CPU comparison [Hz]')
    parser.add_argument('--cpu-seconds', type=float, default=5.0, help='per CPU run')
    parser.add_argument('--goal-rate', type=float, default=0.0,
                        help='motor_goals rate of the CPU comparison [Hz] (0: the control rate)')
    parser.add_argument('--skip-sweep', action='store_true',
                        help='only the CPU comparison (no latency runs, no rate sweep)')
    args = parser.parse_args(argv)

    from periwave_ros.core.dxl_bus import sync_cycle_bytes, sync_cycle_wire_time
    wire = sync_cycle_wire_time(len(IDS), args.baud, args.return_delay_us * 1e-6)
    jitter_p99, jitter_max = timer_jitter()
    print(f'machine: {os.cpu_count()} CPUs, load average '
          + ' '.join(f'{x:.2f}' for x in os.getloadavg()) + f'; Python {sys.version.split()[0]}; '
          f'sleep overshoot p99 {1e3 * jitter_p99:.2f} ms, max {1e3 * jitter_max:.2f} ms')
    print(f'bus: {len(IDS)} virtual 2XL430 axes at {args.baud} bit/s, '
          f'{"paced" if not args.no_pace else "NOT paced"}, return delay '
          f'{args.return_delay_us:g} us, in its own process')
    print(f'wire-time limit of one cycle: {sync_cycle_bytes(len(IDS))} bytes (Sync Write 54 + '
          f'Sync Read 22 + 8 status x 21) + return delays = {1e3 * wire:.2f} ms')
    cpu_comparison(args)
    if args.skip_sweep:
        return
    bench = Bench(args)
    try:
        print('\n== cycle time and goal latency (goals published at the control rate)')
        for rate in (100.0, 200.0):
            result = bench.run(rate, args.seconds)
            lat = result['latencies']
            print(f'{rate:5.0f} Hz: cycle median {1e3 * result["median"]:.2f} ms, '
                  f'p99 {1e3 * result["p99"]:.2f} ms, max {1e3 * result["max"]:.2f} ms '
                  f'(wire limit {1e3 * wire:.2f} ms); {result["cycles"]} cycles in '
                  f'{result["elapsed"]:.1f} s, {result["missed"]} late; '
                  f'{result["comm_misses"]} unanswered reads')
            print(f'       stamp -> goal bytes on the bus: p50 {1e3 * percentile(lat, 0.5):.2f} '
                  f'ms, p99 {1e3 * percentile(lat, 0.99):.2f} ms, max '
                  f'{1e3 * (max(lat) if lat else math.nan):.2f} ms ({len(lat)} of '
                  f'{result["sent"]} goals seen on the bus; the rest were superseded '
                  'before a cycle wrote them)')
        print('\n== control_rate sweep (goals at 100 Hz)')
        held = held_loosely = None
        for rate in (float(r) for r in args.rates.split(',')):
            result = bench.run(rate, args.sweep_seconds, goal_rate=100.0)
            achieved = result['cycles'] / result['elapsed']
            fraction = result['missed'] / max(1, result['cycles'])
            print(f'{rate:5.0f} Hz: achieved {achieved:6.1f} Hz, {result["missed"]:4d} of '
                  f'{result["cycles"]} cycles late ({100 * fraction:.2f} %), cycle median '
                  f'{1e3 * result["median"]:.2f} ms, p99 {1e3 * result["p99"]:.2f} ms, '
                  f'state {result["state"]}')
            if result['missed'] == 0 and achieved > 0.98 * rate:
                held = rate
            if fraction <= 0.05 and achieved > 0.97 * rate:
                held_loosely = rate
        print('\nhighest control_rate held without a late cycle: '
              + (f'{held:g} Hz' if held else 'none of the sweep (see the sleep overshoot '
                 'above: this machine stalls any periodic task now and then)'))
        print('highest control_rate held with <= 5 % late cycles and >= 97 % of the rate: '
              + (f'{held_loosely:g} Hz' if held_loosely else 'none of the sweep'))
    finally:
        bench.close()


if __name__ == '__main__':
    main()
