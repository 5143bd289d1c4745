"""
Benchmark the gait's own speed planning (issue 21, item 3): what it costs, what it plays.

The plans run in the gait_generator's executor, between two ticks (a parameter check, a
``~/stop``, a cycle boundary with ``apply_at_cycle_boundary``), so their time is what delays a
tick; the bridge holds after ``command_timeout`` (0.25 s) without a fresh goal.

Figures, for the issue's live changes at 0.15 Hz:

* ``plan_slew`` (the slew's fraction of the rate limits, its duration) and ``ramp_duration``
  (the shortest ramp the wave allows, on check_wave's phase grid): median wall time of
  ``--repeat`` uncached calls;
* the fastest pulley [rad/s] the pure generator then commands at 100 Hz, through a stop that
  comes half-way through the slew, the ramp-out and the slew's end at rest, against
  max_pulley_speed; and the same played without the adaptation (full rates, ramp_time).

Run: ``PYTHONPATH=. python benchmarks/bench_gait_adapt.py`` (about ten seconds).
"""

import argparse
import math
import statistics
import time

import numpy as np
from periwave_ros.core import config
from periwave_ros.core.cables import cord_lengths
from periwave_ros.core.feasibility import needed_ramp, plan_slew, ramp_duration
from periwave_ros.core.gait import GaitGenerator

DT = 0.01


def median_ms(call, repeat):
    """Median wall time [ms] of ``repeat`` calls."""
    times = []
    for _ in range(repeat):
        begin = time.perf_counter()
        call()
        times.append(time.perf_counter() - begin)
    return 1000.0 * statistics.median(times)


def fastest_pulley(start, target, values, adapt):
    """Walk, change, stop half-way through the slew, rest: the fastest pulley [rad/s]."""
    gen = GaitGenerator(target=start, limits=config.slew_limits(values),
                        ramp_time=values.ramp_time, adapt=adapt)
    gen.start()
    samples = [gen.step(DT) for _ in range(int(round((gen.state.ramp_duration + 1.0) / DT)))]
    gen.set_target(target)
    half = gen.slew.duration / 2.0 if gen.slew else 0.0
    samples += [gen.step(DT) for _ in range(int(round(half / DT)))]
    gen.stop()
    while not (gen.at_rest and gen.slew is None):
        samples.append(gen.step(DT))
    geometry = config.geometry(values)
    cords = np.array([np.concatenate(cord_lengths(geometry, s.alpha, s.length))
                      for s in samples])
    return float(np.max(np.abs(np.diff(cords, axis=0)))) / DT / values.pulley_radius


def main():
    """Print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--repeat', type=int, default=9, help='calls per timing (default 9)')
    args = parser.parse_args()
    base = config.GAIT_TABLE.defaults().replace(frequency=0.15)
    cases = [
        ('phi pi, 40 deg, ramp 3 s: delta_l -> 0',
         {'phi': math.pi, 'a_vert_deg': 40.0, 'ramp_time': 3.0}, {'delta_l': 0.0}),
        ('phi pi, ramp 2 s: a_vert 35 -> 40 deg', {'phi': math.pi}, {'a_vert_deg': 40.0}),
        ('35 deg, ramp 2 s: phi 3pi/2 -> 0', {}, {'phi': 0.0}),
        ('35 deg, ramp 2 s: a_vert 35 -> 60 deg', {}, {'a_vert_deg': 60.0}),
    ]
    print(f'{"change":42s} {"fraction":>8s} {"slew s":>7s} {"plan ms":>8s} {"ramp s":>7s} '
          f'{"ramp ms":>8s} {"peak":>6s} {"unadapted":>9s}   bound')
    for name, before, after in cases:
        values = base.replace(**before)
        start = config.wave_params(values)
        target = config.wave_params(values.replace(**after))
        geometry, limits = config.geometry(values), config.robot_limits(values)
        slew_limits = config.slew_limits(values)
        plan = plan_slew(start, target, slew_limits, geometry, limits)
        plan_ms = median_ms(lambda: plan_slew(start, target, slew_limits, geometry, limits),
                            args.repeat)
        ramp = ramp_duration(target, values.ramp_time, geometry, limits)
        ramp_ms = median_ms(lambda: needed_ramp.__wrapped__(target, geometry, limits),
                            args.repeat)
        adapted = fastest_pulley(start, target, values, config.adapter(values))
        unadapted = fastest_pulley(start, target, values, None)
        print(f'{name:42s} {plan.slew.fraction:8.3f} {plan.slew.duration:7.2f} '
              f'{plan_ms:8.1f} {ramp:7.2f} {ramp_ms:8.1f} {adapted:6.3f} {unadapted:9.3f}   '
              f'{values.max_pulley_speed:.4f}')
    print('fraction: of every *_rate_max; peak: fastest pulley [rad/s] with the adaptation; '
          'unadapted: at the full rates and ramp_time (the slew still waits for the ramp; one '
          'run meets one phase of the wave, the plan covers every phase)')


if __name__ == '__main__':
    main()
