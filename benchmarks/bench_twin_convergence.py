"""
Convergence study of the twin's contact physics: BL/cyc against finer solver settings.

For each solver knob (timestep, noslip iterations, friction cone, impratio, contact solref time
constant) the script runs the same gaits with the knob at the base value and at each of the
study's other values, everything else at the base, and prints BL/cyc and its change from the
base, relative to the largest |BL/cyc| of the gaits at the base (a gait that hardly moves has
no relative change worth the name). A base is converged for a knob when no *finer* value
moves any gait by ``--tolerance`` (3 %) of that or more. Runs go to a process pool
(``--workers``, default 1: the machine is shared) and are pure functions of their settings.

Run: ``PYTHONPATH=. python benchmarks/bench_twin_convergence.py [--workers 1] [--cycles 1]
[--base solver_noslip_iterations=10 ...] [--only timestep,solver_cone]``. The table in
docs/twin.md is its output.
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import math
import os
import statistics
import time

#: gaits the study runs (flat, A_vert 35 deg, delta_l 1 cm): the paper's best and worst phase
GAITS = {
    'phi 3pi/2': {'phi': 3 * math.pi / 2},
    'phi pi': {'phi': math.pi},
}
#: every knob: its values, finest last (the direction a finer setting goes)
KNOBS = {
    'timestep': [0.001, 0.0005],
    'solver_noslip_iterations': [0, 10, 30],
    'solver_cone': ['pyramidal', 'elliptic'],
    'solver_impratio': [1.0, 10.0, 30.0],
    'contact_timeconst': [0.04, 0.02, 0.01, 0.005, 0.0025],
}


def parse_value(text: str):
    """Return ``text`` as an int, a float or itself."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def run(setting):
    """Run one setting; return (setting, BL/cyc, wall s)."""
    from periwave_ros.core.twin.offline import run_setting
    start = time.perf_counter()
    result = run_setting(setting)
    return setting, result['bl_per_cycle'], time.perf_counter() - start


def plan(base, cycles, only, base_value, finer_only):
    """Return the settings to run: the base and every other value of each knob, per gait."""
    runs = []
    for knob, values in KNOBS.items():
        if only and knob not in only:
            continue
        at = values.index(base_value[knob]) if base_value[knob] in values else 0
        for value in values[at:] if finer_only else values:
            for gait, changes in GAITS.items():
                setting = dict(base, cycles=cycles, **changes)
                setting[knob] = value
                # keep the contact time constant legal (>= 2 timesteps) at coarse timesteps
                if knob == 'timestep' and setting.get('contact_timeconst', 0.02) < 2 * value:
                    setting['contact_timeconst'] = 2 * value
                runs.append((knob, value, gait, setting))
    return runs


def main() -> None:
    """Run the study and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--workers', type=int, default=1)
    parser.add_argument('--cycles', type=int, default=1)
    parser.add_argument('--tolerance', type=float, default=0.03)
    parser.add_argument('--base', action='append', default=[], metavar='KEY=VALUE',
                        help='the candidate defaults (RobotParams fields)')
    parser.add_argument('--only', default='', help='comma-separated knobs (default: all)')
    parser.add_argument('--finer-only', action='store_true',
                        help='run only the base and the finer values of each knob')
    args = parser.parse_args()
    base = {}
    for item in args.base:
        key, _, value = item.partition('=')
        base[key] = parse_value(value)
    only = [k for k in args.only.split(',') if k]
    from periwave_ros.core.twin.model import RobotParams
    defaults = RobotParams()
    base_value = {knob: base.get(knob, getattr(defaults, knob)) for knob in KNOBS}
    runs = plan(base, args.cycles, only, base_value, args.finer_only)
    print(f'load average before: {os.getloadavg()}; base {base or "defaults"}')
    started = time.perf_counter()

    def key(setting):  # the base appears once per knob: run it once
        full = dict(base_value, **setting)
        return repr(sorted(full.items()))

    unique = {}
    for run_ in runs:
        unique.setdefault(key(run_[3]), run_[3])
    print(f'{len(unique)} distinct settings')
    with ProcessPoolExecutor(args.workers) as pool:
        done = dict(zip(unique, pool.map(run, list(unique.values()))))
    results = [done[key(r[3])] for r in runs]
    speeds = {(knob, value, gait): bl for (knob, value, gait, _), (_, bl, _) in zip(runs, results)}
    walls = [w for _, _, w in done.values()]
    print('| knob | value | ' + ' | '.join(f'BL/cyc {g}' for g in GAITS)
          + ' | largest change from the base | finer than the base |')
    print('|---|---|' + '---|' * len(GAITS) + '---|---|')
    verdict = {}
    for knob, values in KNOBS.items():
        if only and knob not in only:
            continue
        base_index = values.index(base_value[knob]) if base_value[knob] in values else None
        for index, value in enumerate(values):
            if (knob, value, next(iter(GAITS))) not in speeds:
                continue
            row = [speeds[(knob, value, g)] for g in GAITS]
            reference = [speeds[(knob, base_value[knob], g)] for g in GAITS] \
                if base_index is not None else row
            # relative to the base's fastest gait: a gait that hardly moves has no relative
            # change worth the name
            scale = max(max(abs(b) for b in reference), 1e-9)
            change = max(abs(a - b) for a, b in zip(row, reference)) / scale
            finer = base_index is not None and index > base_index
            if finer:
                verdict[knob] = max(verdict.get(knob, 0.0), change)
            mark = '**' if value == base_value[knob] else ''
            print(f'| `{knob}` | {mark}{value}{mark} | '
                  + ' | '.join(f'{x:+.4f}' for x in row)
                  + f' | {100 * change:.1f} % | {"yes" if finer else ""} |')
    print()
    for knob, change in verdict.items():
        state = 'converged' if change < args.tolerance else 'NOT converged'
        print(f'{knob}: a finer value moves BL/cyc by at most {100 * change:.1f} % ({state} at '
              f'{base_value[knob]})')
    print(f'wall {time.perf_counter() - started:.0f} s, median run '
          f'{statistics.median(walls):.1f} s; load average after: {os.getloadavg()}')


if __name__ == '__main__':
    main()
