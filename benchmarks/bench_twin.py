"""
Benchmark the offline twin: real-time factor of one run on one core, and sweep throughput.

Figures:

* real-time factor (simulated s per wall s, and per CPU s of the process: the figure a
  core of its own would give, whatever the load) of one default run (one cycle of the paper's
  39.5 s wave on flat ground, the whole loop: gait, cords, servo model, physics), in this
  process, on one core, beside MuJoCo's physics alone on the same trajectory (the run's own
  controls through ``mujoco.rollout``, no Python) in the same run, as a ratio (goal >= 0.9
  on flat ground; also the robot standing under mj_step): the precomputed path with its plan
  kept from a previous run of the gait (a fit), with the plan made in the run (cold), and
  the coupled loop of before. Also step and rugose ground;
* sweep throughput with a 2-process pool (runs/h and simulated s per wall s) on an
  8-setting phi sweep;
* with ``--in-loop SECONDS``: the twin in the loop. ``bringup --world flat`` walks the whole
  stack (gait, kinematics, bridge, recorder, the twin's bus and physics) for about SECONDS
  of gait cycles, then ``bringup`` alone on the bare virtual bus for as long; prints the
  twin's real-time factor over the trial (goal >= 0.99) and the bridge's cycle statistics of
  both runs side by side (goal: within 20 % of the bare bus).

Run: ``PYTHONPATH=. python benchmarks/bench_twin.py [--repeats 3] [--worlds flat]
[--no-sweep] [--in-loop 60]``. Print
the load average with the figures: on a shared machine they fall with the load.
"""

import argparse
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

BRIDGE_LINE = re.compile(r'bridge cycles: (\d+), missed (\d+); cycle time median ([.0-9]+) ms, '
                         r'p99 ([.0-9]+) ms, max ([.0-9]+) ms')
TWIN_LINE = re.compile(r'twin: real-time factor ([.0-9]+) over ([.0-9]+) s')


def one_run(setting, fast=True, cold=True):
    """
    Return (wall-clock, CPU-time) real-time factors of one run, the whole loop.

    ``fast``: the precomputed gait (the default path); ``cold``: its plan computed in this run
    (the first run of a gait in a process), else kept from the previous run of the same gait
    (every later evaluation of that gait in a fit).
    """
    from periwave_ros.core.twin import offline
    if cold:
        offline._PLANS.clear()
    cpu = time.process_time()
    result = offline.run_setting(setting, fast=fast)
    cpu = time.process_time() - cpu
    return result['real_time_factor'], result['sim_time_s'] / cpu


def physics_only(world: str, seconds: float = 20.0):
    """Return the (wall, CPU) real-time factors of mj_step alone, the robot standing."""
    from periwave_ros.core.twin.model import RobotParams, TerrainParams
    from periwave_ros.core.twin.sim import TwinSim
    robot = RobotParams()
    sim = TwinSim(robot, TerrainParams(kind=world))
    sim.reset(0.015)
    steps = int(seconds / robot.timestep)
    start, cpu = time.perf_counter(), time.process_time()
    sim.step(steps)
    return seconds / (time.perf_counter() - start), seconds / (time.process_time() - cpu)


def physics_of_the_run(world: str):
    """
    Return (wall, CPU) real-time factors of MuJoCo alone on one run's own trajectory.

    The run's precomputed spools (the plan one_run left), stepped from the settled start by
    ``mujoco.rollout`` in one native call: the physics of the walking robot, no Python.
    """
    import mujoco
    from mujoco import rollout
    import numpy as np
    from periwave_ros.core.twin import offline
    from periwave_ros.core.twin.sim import TwinSim
    plan = next(reversed(offline._PLANS.values()))
    values, robot, terrain, wave = offline._split({'world': world})
    sim = TwinSim(robot, terrain)
    sim.reset(wave.l_ext, spools=np.full(2 * robot.num_joints, robot.geometry_d + wave.l_ext))
    sim.step(int(round(values['settle_time'] / robot.timestep)))
    per_servo = offline._rates(values, robot.timestep).physics_per_servo
    control = np.zeros((len(plan.spools) * per_servo, sim.model.nu))
    control[:, sim._actuator_ids] = np.repeat(plan.spools, per_servo, axis=0)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(sim.model, spec))
    mujoco.mj_getState(sim.model, sim.data, state, spec)
    start, cpu = time.perf_counter(), time.process_time()
    rollout.rollout(sim.model, sim.data, state, control[None],
                    initial_warmstart=np.array(sim.data.qacc_warmstart)[None])
    seconds = len(control) * robot.timestep
    return seconds / (time.perf_counter() - start), seconds / (time.process_time() - cpu)


def sweep_throughput(workers: int):
    """Return (runs per hour, simulated s per wall s) of an 8-setting phi sweep."""
    import math
    from periwave_ros.core.twin import sweep
    protocol = {'grid': {'phi': [i * math.pi / 4 for i in range(8)]}, 'cycles': 1}
    runs = sweep.plan(protocol)
    start = time.perf_counter()
    rows = sweep.run_pool(runs, workers)
    wall = time.perf_counter() - start
    return len(rows) / wall * 3600, sum(r['sim_time_s'] for r in rows) / wall


def bringup_run(seconds: float, world=None) -> dict:
    """Run bringup for about ``seconds`` of gait cycles; return its bridge and twin figures."""
    frequency = 0.15  # bringup's brisk default
    cycles = max(1, math.ceil(seconds * frequency))
    with tempfile.TemporaryDirectory(prefix='bench_twin_') as bags:
        command = [sys.executable, '-m', 'periwave_ros.bringup', '--cycles', str(cycles),
                   '--bag-dir', bags] + (['--world', world] if world else [])
        load = os.getloadavg()[0]
        done = subprocess.run(command, capture_output=True, text=True,
                              timeout=seconds * 3 + 180)
    text = done.stdout + done.stderr
    bridge = BRIDGE_LINE.search(text)
    twin = TWIN_LINE.search(text)
    if done.returncode != 0 or bridge is None:
        raise RuntimeError(f'bringup {"--world " + world if world else ""} failed '
                           f'(status {done.returncode}):\n{text[-3000:]}')
    cycles_run, missed, median, p99, peak = bridge.groups()
    return {'cycles': int(cycles_run), 'missed': int(missed), 'median_ms': float(median),
            'p99_ms': float(p99), 'max_ms': float(peak), 'load': load,
            'rtf': float(twin.group(1)) if twin else None,
            'rtf_over_s': float(twin.group(2)) if twin else None,
            'trial_s': cycles / frequency}


def in_loop(seconds: float) -> None:
    """Print the twin's real-time factor in the loop and the bridge beside the bare bus."""
    twin = bringup_run(seconds, 'flat')
    bare = bringup_run(seconds)
    print(f'in the loop, {twin["trial_s"]:.0f} s of gait cycles at 0.15 Hz (load '
          f'{twin["load"]:.2f} / {bare["load"]:.2f} at the starts):')
    print(f'  twin real-time factor {twin["rtf"]:.3f} over {twin["rtf_over_s"]:.0f} s '
          '(goal >= 0.99)')
    for name, run in (('twin (--world flat)', twin), ('bare virtual bus', bare)):
        print(f'  bridge on the {name:<20}: cycle median {run["median_ms"]:.2f} ms, p99 '
              f'{run["p99_ms"]:.2f} ms, max {run["max_ms"]:.2f} ms, missed {run["missed"]} '
              f'of {run["cycles"]}')
    print(f'  ratio twin/bare: cycle median {twin["median_ms"] / bare["median_ms"]:.2f}, p99 '
          f'{twin["p99_ms"] / bare["p99_ms"]:.2f} (goal: within 1.20)')


def main() -> None:
    """Run each figure ``--repeats`` times and print medians with the load."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--in-loop', type=float, default=0.0, metavar='SECONDS',
                        help='only the in-the-loop figures, a trial of about SECONDS')
    parser.add_argument('--worlds', default='flat,step,rugose')
    parser.add_argument('--no-sweep', action='store_true', help='skip the 2-worker sweep')
    args = parser.parse_args()
    print(f'load average before: {os.getloadavg()}')
    if args.in_loop > 0.0:
        in_loop(args.in_loop)
        print(f'load average after: {os.getloadavg()}')
        return
    for world in args.worlds.split(','):
        physics, standing, cold, warm, coupled = [], [], [], [], []
        one_run({'world': world})  # load the modules once
        for _ in range(args.repeats):  # interleaved: the load moves all of them alike
            standing.append(physics_only(world))
            cold.append(one_run({'world': world}))
            physics.append(physics_of_the_run(world))
            warm.append(one_run({'world': world}, cold=False))
            coupled.append(one_run({'world': world}, fast=False))
        alone = statistics.median(p[0] for p in physics)
        alone_cpu = statistics.median(p[1] for p in physics)

        def line(name, runs):
            wall = statistics.median(r[0] for r in runs)
            cpu = statistics.median(r[1] for r in runs)
            ratios = ', '.join(f'{r[1] / p[1]:.2f}' for r, p in zip(runs, physics))
            return (f'  {name:<34}: {wall:6.1f}x real time, {cpu:6.1f}x per CPU s: '
                    f'{cpu / alone_cpu:.2f} x physics alone per CPU s ({wall / alone:.2f} by '
                    f'the wall clock; per repeat, CPU: {ratios})')

        print(f'{world}: physics alone (a rollout of the run controls) {alone:6.1f}x real '
              f'time, {alone_cpu:6.1f}x per CPU s (runs, wall/CPU: '
              f'{", ".join(f"{p[0]:.1f}/{p[1]:.1f}" for p in physics)}); the robot standing '
              f'(mj_step): {statistics.median(p[1] for p in standing):.1f}x per CPU s')
        print(line('whole loop, precomputed, warm plan', warm))
        print(line('whole loop, precomputed, cold plan', cold))
        print(line('whole loop, coupled (before)', coupled))
    if args.no_sweep:
        print(f'load average after: {os.getloadavg()}')
        return
    sweeps = [sweep_throughput(2) for _ in range(args.repeats)]
    rate = statistics.median(s[0] for s in sweeps)
    simulated = statistics.median(s[1] for s in sweeps)
    print(f'sweep, 2 workers: {rate:.0f} runs/h of one 39.5 s cycle '
          f'({simulated:.1f} simulated s per wall s)')
    print(f'load average after: {os.getloadavg()}')


if __name__ == '__main__':
    main()
