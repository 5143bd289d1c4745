"""
gait_search: search the gait for the fastest walk (or the surest climb) on the twin.

    gait_search TERRAIN --out DIR [--phi LO:HI] [--a-vert-deg LO:HI] [--delta-l LO:HI]
                [--k LO:HI] [--frequency LO:HI] [--ramp-time S] [--direction head|tail]
                [--cycles N] [--repeats N] [--budget N] [--batch B] [--seed S]
                [--optimizer tpe|cma] [--workers N | --scheduler URL]
                [--set KEY=VALUE ...] [--params-file FILE] [--check]

TERRAIN is flat or rugose (score: speed in BL/cyc toward ``--direction``) or step (score: the
probability of climbing it within the run's cycles). Each candidate is checked by the gait's
own checks (the gait node's parameter table: pitch, joint travel, Eq. 3's fold, cord lengths,
pulley speed over the cycle and the ramps) before it runs; refused ones are recorded with the
reason and not run. Candidates come ``--batch`` at a time from a seeded optimiser, so the
process pool and a Dask cluster give the same evaluations.

Outputs in DIR: ``search_trials.csv`` (every evaluation, as it ends), ``best.yaml`` (the best
gait, its score and the search's settings) and ``best_protocol.yaml``: a trials protocol of the
best gait that ``trial_runner best_protocol.yaml --check`` accepts, to confirm it on the robot.
Ctrl-C (or SIGTERM) stops the search and writes the best so far, marked partial.
"""

import argparse
import csv
import math
import os
import signal
import sys
import time

from periwave_ros.core.twin import optimize, params_file, search, sweep

_cell = optimize.csv_cell  # one CSV cell

DEFAULT_CYCLES = {'flat': 2, 'step': 5, 'rugose': 5}


def build_parser() -> argparse.ArgumentParser:
    """Return the command line."""
    parser = argparse.ArgumentParser(prog='gait_search', description=__doc__.split('\n')[1])
    parser.add_argument('terrain', choices=search.TERRAIN_CHOICES)
    parser.add_argument('--out', required=True, help='output directory')
    for name in search.SEARCHED:
        low, high = search.DEFAULT_BOUNDS[name]
        parser.add_argument(f'--{name.replace("_", "-")}', dest=name, metavar='LO:HI',
                            help=f'bounds of {name} (one value: fixed; default {low:g}:{high:g})')
    parser.add_argument('--ramp-time', type=float, default=2.0,
                        help='start/stop ramp of every candidate [s] (checked with it)')
    parser.add_argument('--direction', choices=search.DIRECTIONS, default='head',
                        help='flat/rugose: the speed counted toward this end (default head)')
    parser.add_argument('--cycles', type=int, default=None,
                        help='cycles per run (default: flat 2, step 5, rugose 5)')
    parser.add_argument('--repeats', type=int, default=None,
                        help='runs per candidate, seeds 0.. (default: rugose 3, else 1)')
    parser.add_argument('--budget', type=int, default=60, help='evaluations (default 60)')
    parser.add_argument('--batch', type=int, default=4,
                        help='candidates asked and run together (default 4)')
    parser.add_argument('--seed', type=int, default=0, help='seed of the optimiser')
    parser.add_argument('--optimizer', choices=optimize.OPTIMIZERS, default='tpe')
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1,
                        help='local processes (default: one per core)')
    parser.add_argument('--scheduler', help='Dask scheduler address (instead of the pool)')
    parser.add_argument('--set', action='append', metavar='KEY=VALUE',
                        help='a run setting for every run (a model parameter, terrain_*)')
    parser.add_argument('--params-file', metavar='FILE', default='',
                        help="model parameters (twin_fit's fitted.yaml); --set wins")
    parser.add_argument('--check', action='store_true',
                        help='validate the options, print the plan and exit')
    return parser


def _setup(args):
    """Check everything before the first run; SearchError / ProtocolError if refused."""
    if args.budget < 1 or args.batch < 1 or args.workers < 1:
        raise search.SearchError(f'--budget {args.budget}, --batch {args.batch}, --workers '
                                 f'{args.workers}: each must be >= 1')
    cycles = DEFAULT_CYCLES[args.terrain] if args.cycles is None else args.cycles
    repeats = (3 if args.terrain == 'rugose' else 1) if args.repeats is None else args.repeats
    if not 1 <= cycles <= 100 or not 1 <= repeats <= 100:
        raise search.SearchError(f'--cycles {cycles}, --repeats {repeats}: each 1-100')
    if not (math.isfinite(args.ramp_time) and args.ramp_time > 0):
        raise search.SearchError(f'--ramp-time {args.ramp_time}: must be positive')
    bounds = {name: search.parse_bounds(name, getattr(args, name)) for name in search.SEARCHED}
    dims, fixed = search.space(bounds)
    overrides = {}
    if args.params_file:
        try:
            overrides.update(params_file.load(args.params_file))
        except params_file.ParamsFileError as error:
            raise search.SearchError(f'--params-file {error}') from None
    for item in args.set or ():
        key, sep, text = item.partition('=')
        if not sep or not key:
            raise search.SearchError(f'--set {item!r}: expected KEY=VALUE')
        if key in search.SEARCHED + ('ramp_time', 'world', 'cycles', 'seed'):
            raise search.SearchError(f'--set {key}: a search option of its own')
        overrides[key] = sweep.parse_value(text, f'--set {key}')
    # the model and terrain the runs will build, with the gait node's default gait (each
    # candidate's own gait is checked before it runs)
    sweep.check(search.plan_candidate({}, args.terrain, cycles, 1, overrides))
    sweep.check_output_dir(args.out, '--out')
    if args.scheduler:
        sweep.check_scheduler(args.scheduler)
    return dims, fixed, overrides, cycles, repeats


class _TrialsFile:
    """search_trials.csv, one row per evaluation, flushed as each one ends."""

    COLUMNS = (('evaluation', 'batch', 'status', 'score') + search.SEARCHED
               + ('ramp_time', 'speed_bl_per_cycle', 'climb_probability', 'climb_time_s',
                  'wall_time_s', 'reason'))

    def __init__(self, path):
        self._handle = open(path, 'w', newline='', encoding='utf-8')
        self._writer = csv.DictWriter(self._handle, fieldnames=self.COLUMNS)
        self._writer.writeheader()
        self._handle.flush()

    def add(self, evaluation: optimize.Evaluation) -> None:
        info = evaluation.info
        row = {'evaluation': evaluation.index, 'batch': evaluation.batch,
               'status': info.get('status', ''), 'reason': info.get('reason', ''),
               'score': _cell(-evaluation.loss if evaluation.loss is not None else None)}
        row.update({k: _cell(v) for k, v in info.get('gait', {}).items()})
        for key in ('speed_bl_per_cycle', 'climb_probability', 'climb_time_s', 'wall_time_s'):
            row[key] = _cell(info.get(key))
        self._writer.writerow(row)
        self._handle.flush()

    def close(self) -> None:
        self._handle.close()


def _run_progress(done: int, total: int) -> None:
    """Show the runs of the batch under way on one stderr line (evaluations: stdout)."""
    print(f'\rgait_search: {done}/{total} runs of this batch',
          end='\n' if done == total else '', file=sys.stderr, flush=True)


def _evaluator(runner, args, fixed, overrides, cycles, repeats):
    cord_model = overrides.get('cord_model')

    def evaluate(candidates):
        started = time.monotonic()
        gaits = [search.round_gait(search.gait_of(c, fixed, args.ramp_time))
                 for c in candidates]
        reasons = [search.feasibility(g, cord_model) for g in gaits]
        runs, spans = [], []
        for gait, reason in zip(gaits, reasons):
            mine = [] if reason else search.plan_candidate(gait, args.terrain, cycles, repeats,
                                                           overrides)
            spans.append((len(runs), len(mine)))
            runs += mine
        rows = runner.run_all(runs, func=search.run_safe, progress=_run_progress) \
            if runs else []
        wall = (time.monotonic() - started) / max(1, len(candidates))
        results = []
        for gait, reason, (at, count) in zip(gaits, reasons, spans):
            if reason:
                results.append((None, {'gait': gait, 'status': 'infeasible', 'reason': reason}))
                continue
            value, info = search.score(rows[at:at + count], args.terrain, args.direction)
            info.update({'gait': gait, 'wall_time_s': wall,
                         'status': 'ok' if value is not None else 'failed',
                         'reason': info.pop('error', '')})
            results.append((-value if value is not None else None, info))
        return results
    return evaluate


def _write_best(args, argv, best, evaluations, stopped):
    """best.yaml and best_protocol.yaml of the best feasible evaluation."""
    import yaml
    from periwave_ros.core.twin.search import protocol_text
    status = 'partial' if stopped else 'complete'
    gait = best.info['gait']
    summary = {'terrain': args.terrain, 'direction': args.direction, 'status': status,
               'stopped_by': stopped or None, 'score': float(f'{-best.loss:.6g}'),
               'evaluation': best.index, 'evaluations': len(evaluations),
               'infeasible': sum(1 for e in evaluations if e.info.get('status') == 'infeasible'),
               'gait': gait, 'command': 'gait_search ' + ' '.join(argv), 'seed': args.seed,
               'optimizer': args.optimizer}
    for key in ('speed_bl_per_cycle', 'climb_probability', 'climb_time_s'):
        if key in best.info:
            summary[key] = float(f'{best.info[key]:.6g}')
    paths = []
    path = os.path.join(args.out, 'best.yaml')
    with open(path, 'w', encoding='utf-8') as handle:
        yaml.safe_dump(summary, handle, sort_keys=False)
    paths.append(path)
    what = (f'climb probability {best.info.get("climb_probability", 0):.2f}'
            if args.terrain == 'step' else
            f'{best.info["speed_bl_per_cycle"]:.4f} BL/cyc toward the {args.direction}')
    header = (f'gait_search {args.terrain} ({status}): the best of {len(evaluations)} '
              f'evaluations on the twin ({what}).\n'
              f'Confirm it on the robot: trial_runner best_protocol.yaml --check, then run it.')
    text = protocol_text(args.terrain, gait, name=f'gait_search_{args.terrain}',
                         description=f'Best gait of a twin search on {args.terrain} ground '
                                     f'({what} on the twin).', header=header)
    path = os.path.join(args.out, 'best_protocol.yaml')
    with open(path, 'w', encoding='utf-8') as handle:
        handle.write(text)
    paths.append(path)
    return paths, what


def main(argv=None) -> int:
    """Parse, check, search and write; return the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    try:
        dims, fixed, overrides, cycles, repeats = _setup(args)
    except (search.SearchError, sweep.ProtocolError, optimize.SpaceError) as error:
        print(f'gait_search: {error}', file=sys.stderr)
        return 2
    print(f'gait_search: {args.terrain}: searching '
          + ', '.join(f'{d.name} in [{d.low:g}, {d.high:g}]' for d in dims)
          + (('; fixed ' + ', '.join(f'{k}={v:g}' for k, v in fixed.items())) if fixed else '')
          + f'; {args.budget} evaluations of {repeats} run(s) x {cycles} cycles, '
          f'{args.batch} at a time')
    if args.check:
        return 0
    client = None
    try:
        sweep.check_output_dir(args.out, '--out', create=True)
        if args.scheduler:
            client = sweep.connect(args.scheduler)
    except sweep.ProtocolError as error:
        print(f'gait_search: {error}', file=sys.stderr)
        return 2
    trials = _TrialsFile(os.path.join(args.out, 'search_trials.csv'))
    evaluations, stopped, started = [], '', time.monotonic()
    previous = signal.signal(signal.SIGTERM, sweep.raise_term_stop)

    def told(evaluation):
        evaluations.append(evaluation)
        trials.add(evaluation)
        best = optimize.best(evaluations)
        info = evaluation.info
        shown = ', '.join(f'{k}={info["gait"][k]:.4g}' for k in search.SEARCHED)
        score = (f'score {-evaluation.loss:.4f}' if evaluation.loss is not None
                 else info.get('status', 'failed'))
        print(f'gait_search: {evaluation.index + 1}/{args.budget} {score} (best '
              + (f'{-best.loss:.4f}' if best else '-') + f'); {shown}; '
              f'{time.monotonic() - started:.0f} s', flush=True)

    try:
        with sweep.Runner(args.workers, client=client) as runner:
            try:
                optimize.minimize(dims, _evaluator(runner, args, fixed, overrides, cycles,
                                                   repeats),
                                  budget=args.budget, batch=args.batch, seed=args.seed,
                                  optimizer=args.optimizer, on_evaluation=told,
                                  interrupted=(sweep.Interrupted, KeyboardInterrupt))
            except optimize.Stopped as stop:
                stopped = stop.reason or 'interrupted (Ctrl-C)'
            except (sweep.Interrupted, KeyboardInterrupt) as stop:
                stopped = str(stop) or 'interrupted (Ctrl-C)'
    except optimize.SpaceError as error:
        print(f'gait_search: {error}', file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)
        trials.close()
        if client is not None:
            client.close()
    print(f'gait_search: wrote {os.path.join(args.out, "search_trials.csv")}')
    best = optimize.best(evaluations)
    status = 0
    if best is None:
        infeasible = sum(1 for e in evaluations if e.info.get('status') == 'infeasible')
        print(f'gait_search: no feasible candidate ran ({infeasible} of {len(evaluations)} '
              'refused by the gait checks): widen or move the bounds', file=sys.stderr)
        status = 1
    else:
        paths, what = _write_best(args, argv, best, evaluations, stopped)
        for path in paths:
            print(f'gait_search: wrote {path}')
        gait = ', '.join(f'{k}={v:.4g}' for k, v in best.info['gait'].items())
        print(f'gait_search: best: {what}; {gait}', flush=True)
    if stopped:
        print(f'gait_search: {stopped}: PARTIAL, {len(evaluations)} of {args.budget} '
              f'evaluations kept in {args.out}', file=sys.stderr)
        return sweep.SIGNAL_STATUS[signal.SIGTERM if 'SIGTERM' in stopped else signal.SIGINT]
    return status


if __name__ == '__main__':
    sys.exit(main())
