"""
Benchmark analyze's measurement checks and statistics on trials of the paper's length.

Figures (median of ``--repeat`` runs):

* :func:`periwave_ros.core.quality.check_pose` on the pose stream of one paper trial at
  120 Hz: phase sweep (3 cycles of 39.5 s, 14 220 samples) and traversal (10 cycles,
  47 400 samples), with 0.1 % single-sample spikes;
* :func:`periwave_ros.core.quality.tracking_quality` on 8 joints at 100 Hz commanded and
  measured over the traversal trial;
* the statistics of one summary row pair (Welch's t-test, t interval, Wilson, the bootstrap
  interval of the peristalsis ratio with 9999 resamples), n = 3 and n = 10 per group.

Run: ``PYTHONPATH=. python benchmarks/bench_analysis.py`` (a few seconds).
"""

import argparse
import math
import statistics
import time

import numpy as np
from periwave_ros.core import mocap, quality, stats

CYCLE_S = 4.0 * math.pi ** 2  # the paper's omega read literally: a 39.5 s cycle


def _track(cycles: int, rate_hz: float = 120.0, seed: int = 0) -> mocap.PoseTrack:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, cycles * CYCLE_S, 1.0 / rate_hz)
    forward = 0.25 * 0.75 * t / CYCLE_S
    position = np.column_stack([forward, 0.01 * np.sin(t), 0.1 + 0.02 * np.sin(2 * t)])
    position += rng.normal(0.0, 2e-4, position.shape)
    spikes = rng.choice(len(t), size=len(t) // 1000, replace=False)
    position[spikes] += [5.0, 0.0, 0.0]
    orientation = np.array([mocap.yaw_quaternion(0.05 * math.sin(x)) for x in t / CYCLE_S])
    return mocap.PoseTrack(t, position, orientation)


def _timed(function, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    """Print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--repeat', type=int, default=5)
    args = parser.parse_args()
    bounds = quality.PoseBounds().resolved(0.75, 1.0 / CYCLE_S)
    for name, cycles in (('phase sweep', 3), ('traversal', 10)):
        track = _track(cycles)
        check = quality.check_pose(track, 0.0, track.t[-1], bounds)
        seconds = _timed(lambda: quality.check_pose(track, 0.0, track.t[-1], bounds),
                         args.repeat)
        print(f'check_pose, {name} trial ({len(track)} samples, {check.removed} spikes '
              f'removed, excluded: {check.excluded or "no"}): {seconds * 1e3:.1f} ms')
    t = np.arange(0.0, 10 * CYCLE_S, 0.01)
    joints = [f'joint{i}_{kind}' for kind in ('pitch', 'length') for i in range(1, 5)]
    targets = {'t': t, 'log_time': (t * 1e9).astype(np.int64)}
    states = {'t': t + 0.003, 'log_time': ((t + 0.003) * 1e9).astype(np.int64)}
    for i, joint in enumerate(joints):
        targets[f'{joint}.position'] = 0.6 * np.sin(2 * math.pi * t / CYCLE_S - i)
        states[f'{joint}.position'] = 0.6 * np.sin(2 * math.pi * (t - 0.02) / CYCLE_S - i)
    seconds = _timed(lambda: quality.tracking_quality(targets, states, 0.0, t[-1]), args.repeat)
    print(f'tracking_quality, 8 joints x {len(t)} samples: {seconds * 1e3:.1f} ms')
    rng = np.random.default_rng(1)
    for n in (3, 10):
        a, b = rng.normal(0.25, 0.02, n), rng.normal(0.15, 0.02, n)

        def row():
            stats.describe(a)
            stats.welch(a, b)
            stats.wilson(int(n * 0.7), n)
            stats.bootstrap_ratio(a, b, 75.0)

        seconds = _timed(row, args.repeat)
        print(f'statistics of one row pair, n = {n} per group: {seconds * 1e3:.1f} ms')


if __name__ == '__main__':
    main()
