"""
twin_fit: fit the twin's model parameters to measured results, offline, without ROS.

    twin_fit TARGETS --out DIR [--params a,b=LO:HI,c=LO:HI:log] [--budget N] [--batch B]
             [--holdout F] [--seed S] [--optimizer tpe|cma] [--workers N | --scheduler URL]
             [--set KEY=VALUE ...] [--params-file FILE] [--check]

TARGETS is an ``analyze`` summary.csv (a lab's own trials) or a targets table such as
``params/twin/paper_targets.csv`` (the paper's numbers, each row citing its source). Some
rows are held out (``--holdout``, default a quarter, chosen by ``--seed``); the rest train.
Each evaluation runs the twin at every training row's setting with one candidate set of
parameters; the candidates come ``--batch`` at a time from a seeded optimiser (optuna's TPE,
or CMA-ES), so a pool and a Dask cluster give the same evaluations. One line per evaluation
shows the progress. At the end the best candidate and the model's defaults run on every row,
and the line ``held-out: mean |error| X BL/cyc (Y %)`` says how well the fit predicts rows
it never saw.

Outputs in DIR: ``fitted.yaml`` (``twin_sweep --params-file`` and ``twin --params-file`` load
it), ``fit_trials.csv`` (every evaluation, written as each one ends), ``predictions.csv``,
``report.md`` and ``measured_vs_predicted.png``. Ctrl-C (or SIGTERM) stops the fit and writes
what is done, marked partial (status 130 / 143).
"""

import argparse
import csv
import math
import os
import signal
import sys
import time

from periwave_ros.core.twin import fit, optimize, params_file, sweep

_cell = optimize.csv_cell  # one CSV cell


def build_parser() -> argparse.ArgumentParser:
    """Return the command line."""
    parser = argparse.ArgumentParser(prog='twin_fit', description=__doc__.split('\n')[1])
    parser.add_argument('targets', help='analyze summary.csv or a targets table (CSV)')
    parser.add_argument('--out', required=True, help='output directory')
    parser.add_argument('--params', default=','.join(fit.DEFAULT_PARAMS),
                        help='model parameters to fit, with optional bounds: '
                             'a,b=LO:HI,c=LO:HI:log (default: %(default)s, each from half to '
                             'twice its default)')
    parser.add_argument('--budget', type=int, default=300,
                        help='evaluations (candidate parameter sets; default %(default)s)')
    parser.add_argument('--batch', type=int, default=4,
                        help='candidates asked and run together (default %(default)s)')
    parser.add_argument('--holdout', type=float, default=0.25,
                        help='rows held out: a fraction in [0, 1) or a count (default 0.25)')
    parser.add_argument('--seed', type=int, default=0,
                        help='seed of the held-out rows and of the optimiser')
    parser.add_argument('--optimizer', choices=optimize.OPTIMIZERS, default='tpe',
                        help='tpe (optuna) or cma (CMA-ES, 2+ parameters)')
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1,
                        help='local processes (default: one per core)')
    parser.add_argument('--scheduler', help='Dask scheduler address (instead of the pool)')
    parser.add_argument('--set', action='append', metavar='KEY=VALUE',
                        help='a run setting for every row (e.g. cycles=1 frequency=0.15 for '
                             'short runs); recorded in fitted.yaml')
    parser.add_argument('--params-file', metavar='FILE', default='',
                        help='model parameters to start from (fitted.yaml); --set wins')
    parser.add_argument('--check', action='store_true',
                        help='validate targets and options, print the plan and exit')
    return parser


def _setup(args):
    """Everything checked before the first run; FitError / ProtocolError if refused."""
    if args.budget < 1 or args.batch < 1 or args.workers < 1:
        raise fit.FitError(f'--budget {args.budget}, --batch {args.batch}, --workers '
                           f'{args.workers}: each must be >= 1')
    targets = fit.load_targets(args.targets)
    train, held = fit.split_holdout(targets, args.holdout, args.seed)
    dims = fit.parse_params(args.params)
    overrides = {}
    if args.params_file:
        try:
            overrides.update(params_file.load(args.params_file))
        except params_file.ParamsFileError as error:
            raise fit.FitError(f'--params-file {error}') from None
    for item in args.set or ():
        key, sep, text = item.partition('=')
        if not sep or not key:
            raise fit.FitError(f'--set {item!r}: expected KEY=VALUE')
        overrides[key] = sweep.parse_value(text, f'--set {key}')
    fitted_names = {d.name for d in dims}
    clash = sorted(fitted_names & set(overrides))
    if clash:
        raise fit.FitError(f'--params {clash[0]} is fitted; it cannot also be set '
                           '(--set / --params-file)')
    model = {k: v for k, v in overrides.items() if k in params_file.numeric_params()}
    fit.check_bounds(dims, model)
    defaults = params_file.numeric_params()
    start = {d.name: min(d.high, max(d.low, defaults[d.name][1])) for d in dims}
    # every row's runs at both ends of the bounds and at the start: what the fit will build
    for corner in ({d.name: d.low for d in dims}, {d.name: d.high for d in dims}, start):
        sweep.check(fit.plan_runs(targets, corner, overrides).runs)
    sweep.check_output_dir(args.out, '--out')
    if args.scheduler:
        sweep.check_scheduler(args.scheduler)
    return targets, train, held, dims, overrides, start


class _TrialsFile:
    """fit_trials.csv, one row per evaluation, flushed as each one ends."""

    def __init__(self, path, dims):
        self.columns = (['evaluation', 'batch', 'status', 'loss',
                         'train_mean_abs_error_bl_per_cycle', 'train_error_percent']
                        + [d.name for d in dims] + ['runs', 'wall_time_s', 'error'])
        self._handle = open(path, 'w', newline='', encoding='utf-8')
        self._writer = csv.DictWriter(self._handle, fieldnames=self.columns)
        self._writer.writeheader()
        self._handle.flush()

    def add(self, evaluation: optimize.Evaluation) -> None:
        info = evaluation.info
        row = {'evaluation': evaluation.index, 'batch': evaluation.batch,
               'status': 'ok' if evaluation.loss is not None else 'failed',
               'loss': _cell(evaluation.loss), 'runs': info.get('runs', ''),
               'train_mean_abs_error_bl_per_cycle': _cell(info.get('speed_error')),
               'train_error_percent': _cell(info.get('speed_percent')),
               'wall_time_s': _cell(info.get('wall_time_s')), 'error': info.get('error', '')}
        row.update({k: _cell(v) for k, v in evaluation.values.items()})
        self._writer.writerow(row)
        self._handle.flush()

    def close(self) -> None:
        self._handle.close()


def _evaluator(runner, targets, overrides, scale=None):
    """Return the batch evaluator: every candidate's runs in one go on the runner."""
    def evaluate(candidates):
        started = time.monotonic()
        plans = [fit.plan_runs(targets, values, overrides) for values in candidates]
        runs = [run for plan in plans for run in plan.runs]
        rows = runner.run_all(runs, func=fit.run_safe, progress=_run_progress)
        wall = (time.monotonic() - started) / max(1, len(candidates))
        results, at = [], 0
        for plan in plans:
            mine = rows[at:at + len(plan.runs)]
            at += len(plan.runs)
            predicted, failure = fit.predictions(targets, plan, mine)
            value = fit.loss(targets, predicted)
            error, percent, _ = fit.speed_error(targets, predicted, scale)
            results.append((value if math.isfinite(value) else None,
                            {'predicted': predicted, 'speed_error': error,
                             'speed_percent': percent, 'runs': len(plan.runs),
                             'wall_time_s': wall, 'error': failure}))
        return results
    return evaluate


def _run_progress(done: int, total: int) -> None:
    """Show the runs of the batch under way on one stderr line (evaluations: stdout)."""
    print(f'\rtwin_fit: {done}/{total} runs of this batch', end='\n' if done == total else '',
          file=sys.stderr, flush=True)


def _final(runner, train, held, targets, overrides, best, first, start):
    """
    Predict every row with the best candidate and with the defaults.

    The training rows' predictions are those of the evaluations (the first one is the
    defaults, the optimiser's start); only the held-out rows run here.
    """
    by_id = {}
    for which, evaluation in (('best', best), ('start', first)):
        for target, value in zip(train, evaluation.info['predicted']):
            by_id[which, target.row_id] = value
    if held:
        print(f'twin_fit: the best and the defaults on the {len(held)} held-out rows ...',
              flush=True)
        rows = _evaluator(runner, held, overrides)([best.values, start])
        for which, (_, info) in zip(('best', 'start'), rows):
            for target, value in zip(held, info['predicted']):
                by_id[which, target.row_id] = value
    return tuple([by_id[which, t.row_id] for t in targets] for which in ('best', 'start'))


def _progress(evaluation, budget, best, started):
    values = ', '.join(f'{k}={v:.4g}' for k, v in evaluation.values.items())
    loss = f'{evaluation.loss:.4g}' if evaluation.loss is not None else 'failed'
    best_text = f'{best.loss:.4g}' if best is not None else '-'
    error = evaluation.info.get('speed_error', math.nan)
    speed = f', train |error| {error:.4f} BL/cyc' if math.isfinite(error) else ''
    print(f'twin_fit: {evaluation.index + 1}/{budget} loss {loss} (best {best_text}){speed}; '
          f'{values}; {time.monotonic() - started:.0f} s', flush=True)


def main(argv=None) -> int:
    """Parse, check, fit and write; return the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    try:
        targets, train, held, dims, overrides, start = _setup(args)
    except (fit.FitError, sweep.ProtocolError) as error:
        print(f'twin_fit: {error}', file=sys.stderr)
        return 2
    runs_per_eval = len(fit.plan_runs(train, start, overrides).runs)
    print(f'twin_fit: {len(targets)} rows ({len(train)} train, {len(held)} held out: '
          + (', '.join(t.row_id for t in held) or 'none') + '); fitting '
          + ', '.join(f'{d.name} in [{d.low:g}, {d.high:g}]' for d in dims)
          + f'; {args.budget} evaluations of {runs_per_eval} runs, {args.batch} at a time')
    if args.check:
        return 0
    client = None
    try:
        sweep.check_output_dir(args.out, '--out', create=True)
        if args.scheduler:
            client = sweep.connect(args.scheduler)
    except sweep.ProtocolError as error:
        print(f'twin_fit: {error}', file=sys.stderr)
        return 2
    from periwave_ros.core.twin import fit_report
    trials = _TrialsFile(os.path.join(args.out, 'fit_trials.csv'), dims)
    started = time.monotonic()
    previous = signal.signal(signal.SIGTERM, sweep.raise_term_stop)
    evaluations, stopped, final = [], '', None
    state = {'best': None}

    def told(evaluation):
        evaluations.append(evaluation)
        trials.add(evaluation)
        if evaluation.loss is not None and (state['best'] is None
                                            or evaluation.loss < state['best'].loss):
            state['best'] = evaluation
        _progress(evaluation, args.budget, state['best'], started)

    try:
        with sweep.Runner(args.workers, client=client) as runner:
            try:
                optimize.minimize(dims, _evaluator(runner, train, overrides,
                                                   fit.speed_scale(targets)),
                                  budget=args.budget, batch=args.batch, seed=args.seed,
                                  optimizer=args.optimizer, start=start, on_evaluation=told,
                                  interrupted=(sweep.Interrupted, KeyboardInterrupt))
                best = optimize.best(evaluations)
                if best is not None:
                    final = _final(runner, train, held, targets, overrides, best,
                                   evaluations[0], start)
            except optimize.Stopped as stop:
                stopped = stop.reason or 'interrupted (Ctrl-C)'
            except (sweep.Interrupted, KeyboardInterrupt) as stop:
                stopped = str(stop) or 'interrupted (Ctrl-C)'
    except optimize.SpaceError as error:
        print(f'twin_fit: {error}', file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)
        trials.close()
        if client is not None:
            client.close()
    best = optimize.best(evaluations)
    scale = fit.speed_scale(targets)
    line = fit.held_out_line(held, [final[0][targets.index(t)] for t in held], scale) \
        if final else 'held-out: not evaluated (the fit was stopped)'
    written = fit_report.write(args.out, args=args, argv=argv, targets=targets, held=held,
                               dims=dims, overrides=overrides, start=start,
                               evaluations=evaluations, best=best, final=final,
                               held_line=line, stopped=stopped,
                               wall_s=time.monotonic() - started)
    for path in written:
        print(f'twin_fit: wrote {path}')
    if best is None:
        print('twin_fit: no evaluation scored (every run failed)', file=sys.stderr)
    print(line, flush=True)
    if stopped:
        print(f'twin_fit: {stopped}: PARTIAL, {len(evaluations)} of {args.budget} evaluations '
              f'kept in {args.out}', file=sys.stderr)
        return sweep.SIGNAL_STATUS[signal.SIGTERM if 'SIGTERM' in stopped else signal.SIGINT]
    return 0 if best is not None else 1


if __name__ == '__main__':
    sys.exit(main())
