"""
twin_sweep: run a protocol's grid on the digital twin, offline, without ROS.

    twin_sweep PROTOCOL --out DIR [--workers N | --scheduler tcp://HOST:8786]
               [--world flat|step|rugose] [--set KEY=VALUE ...] [--params-file FILE]
               [--render DIR] [--resume] [--check]

PROTOCOL is a trials protocol (``params/protocols/*.yaml``: the outputs are ``analyze``'s
trials.csv, summary.csv, figures and report.md, plus twin_runs.csv/twin_summary.csv) or a
twin grid (``params/twin/*.yaml``: trials.csv and summary.csv of the twin's rows). Every run
is seeded and reproducible: the same protocol gives the same numbers on one core, on a pool or
on a Dask cluster (wall-clock columns aside).

Everything is checked before the first run: the settings (as the run will build its model),
``--out`` and ``--render`` (writable directories), ``--scheduler`` (an address where a
scheduler listens). Each finished run is journalled in ``DIR/sweep_runs.jsonl`` as it
finishes; a Ctrl-C or SIGTERM ends every worker, writes the outputs of the finished runs
marked partial (``sweep_status`` column, report.md, ``DIR/sweep_state.json``) and exits with
130 / 143; ``--resume`` runs the rest.
"""

import argparse
import os
import shlex
import signal
import sys
import time

from periwave_ros.core.twin import sweep
from periwave_ros.core.twin.model import TERRAINS


def _parse_set(items):
    out = {}
    for item in items or ():
        key, sep, text = item.partition('=')
        if not sep or not key:
            raise sweep.ProtocolError(f'--set {item!r}: expected KEY=VALUE')
        out[key] = sweep.parse_value(text, f'--set {key}')
    return out


def _progress(done: int, total: int, started: float) -> None:
    elapsed = time.monotonic() - started
    eta = elapsed / done * (total - done) if done else 0.0
    print(f'\rtwin_sweep: {done}/{total} runs, {elapsed:.0f} s, ETA {eta:.0f} s',
          end='' if done < total else '\n', file=sys.stderr, flush=True)


def _overrides(args):
    """--params-file values, then --set (which wins)."""
    overrides = {}
    if args.params_file:
        from periwave_ros.core.twin import params_file
        try:
            overrides.update(params_file.load(args.params_file))
        except params_file.ParamsFileError as error:
            raise sweep.ProtocolError(f'--params-file {error}') from None
    overrides.update(_parse_set(args.set))
    return overrides


def _plan(args):
    """Return (runs, the trials protocol or None); ProtocolError if refused."""
    trials_protocol = None
    overrides = _overrides(args)
    data = sweep.load_protocol(args.protocol)
    if 'protocol' in data:  # a trials protocol (params/protocols/): the runner's format
        from periwave_ros.core import protocol as trials
        try:
            trials_protocol = trials.load(args.protocol)
        except trials.ProtocolError as error:
            raise sweep.ProtocolError(str(error)) from None
        runs = sweep.plan_trials(trials_protocol, world=args.world, overrides=overrides)
    else:
        runs = sweep.plan(data, world=args.world, overrides=overrides)
    sweep.check(runs)
    return runs, trials_protocol


def _resume_command(argv) -> str:
    words = ['twin_sweep'] + [a for a in argv if a != '--resume'] + ['--resume']
    return ' '.join(shlex.quote(w) for w in words)


def main(argv=None) -> int:
    """Parse, check, run and write; return the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog='twin_sweep', description=__doc__.split('\n')[1])
    parser.add_argument('protocol', help='protocol YAML file')
    parser.add_argument('--out', required=True, help='output directory')
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1,
                        help='local processes (default: one per core)')
    parser.add_argument('--scheduler', help='Dask scheduler address (instead of the pool)')
    parser.add_argument('--world', choices=TERRAINS, help='terrain (overrides the protocol)')
    parser.add_argument('--set', action='append', metavar='KEY=VALUE',
                        help='override a setting for every run (e.g. cord_model=geometric)')
    parser.add_argument('--params-file', metavar='FILE', default='',
                        help="model parameters for every run (twin_fit's fitted.yaml); --set "
                             'wins over it')
    parser.add_argument('--render', metavar='DIR', default='',
                        help='write PNG frames of every run under DIR (offscreen OpenGL: '
                             'MUJOCO_GL=egl by default)')
    parser.add_argument('--resume', action='store_true',
                        help='keep the runs an earlier, stopped sweep into --out finished and '
                             'run the rest')
    parser.add_argument('--check', action='store_true', help='validate and print the plan')
    args = parser.parse_args(argv)
    if args.workers < 1:
        print(f'twin_sweep: --workers {args.workers}: must be >= 1', file=sys.stderr)
        return 2
    try:
        runs, trials_protocol = _plan(args)
        sweep.check_output_dir(args.out, '--out')
        if args.render:
            sweep.check_output_dir(args.render, '--render')
        if args.scheduler:
            sweep.check_scheduler(args.scheduler)
    except sweep.ProtocolError as error:
        print(f'twin_sweep: {error}', file=sys.stderr)
        return 2
    settings = len({r['setting_index'] for r in runs})
    print(f'twin_sweep: {len(runs)} runs ({settings} settings)')
    if args.check:
        return 0
    journal = sweep.Journal(args.out)
    keys = [sweep.run_key(r) for r in runs]
    state = sweep.read_state(args.out)
    kept = {}
    if args.resume:
        earlier = journal.read()
        kept = {k: earlier[k] for k in keys if k in earlier}
        print(f'twin_sweep: --resume: {len(kept)} of {len(runs)} runs already finished in '
              f'{args.out}' + (f' ({len(earlier) - len(kept)} other runs there do not belong '
                               'to this plan: left out)' if len(earlier) > len(kept) else ''))
    elif state is not None and state.get('status') == 'partial':
        print(f'twin_sweep: --out {args.out} holds a partial sweep ({state.get("runs_done")} '
              f'of {state.get("runs_planned")} runs): add --resume to finish it, or choose '
              'another --out', file=sys.stderr)
        return 2
    render_root = ''
    if args.render:
        from periwave_ros.core.twin.render import available
        reason = available()
        if reason:
            print(f'twin_sweep: --render: {reason}; running without frames', file=sys.stderr)
        else:
            render_root = args.render
    client = None
    try:
        sweep.check_output_dir(args.out, '--out', create=True)
        if render_root:
            sweep.check_output_dir(render_root, '--render', create=True)
        if args.scheduler:
            client = sweep.connect(args.scheduler)
    except sweep.ProtocolError as error:
        print(f'twin_sweep: {error}', file=sys.stderr)
        return 2
    todo = [i for i, k in enumerate(keys) if k not in kept]
    started = time.monotonic()
    journal.start(kept)
    sweep.write_state(args.out, done=len(kept), total=len(runs), reason='running',
                      resume_command=_resume_command(argv))
    previous = signal.signal(signal.SIGTERM, sweep.raise_term_stop)
    stopped = None
    try:
        with sweep.Runner(args.workers, client=client, render_root=render_root) as runner:
            runner.run_all([runs[i] for i in todo],
                           progress=lambda d, t: _progress(d, t, started),
                           on_result=lambda j, row: journal.add(keys[todo[j]], row))
    except sweep.Interrupted as stop:
        stopped = stop
    finally:
        signal.signal(signal.SIGTERM, previous)
        journal.close()
        if client is not None:
            client.close()
    finished = journal.read()
    rows = [finished[k] for k in keys if k in finished]
    partial = ''
    if stopped is not None:
        print('', file=sys.stderr)
        partial = f'{len(rows)} of {len(runs)} runs ({stopped.reason})'
    for path in sweep.write_outputs(rows, args.out, trials_protocol, partial=partial) \
            if rows else []:
        print(f'twin_sweep: wrote {path}')
    sweep.write_state(args.out, done=len(rows), total=len(runs),
                      reason=stopped.reason if stopped else '',
                      resume_command=_resume_command(argv))
    if stopped is not None:
        print(f'twin_sweep: {stopped.reason}: PARTIAL, {len(rows)} of {len(runs)} runs kept in '
              f'{args.out}; finish with: {_resume_command(argv)}', file=sys.stderr)
        return sweep.SIGNAL_STATUS[signal.SIGTERM if 'SIGTERM' in stopped.reason
                                   else signal.SIGINT]
    if render_root:
        print(f'twin_sweep: frames under {render_root}/setting*_repeat*/')
    wall = time.monotonic() - started
    computed = [finished[keys[i]] for i in todo]
    simulated = sum(r['sim_time_s'] for r in computed)
    print(f'twin_sweep: {len(computed)} runs in {wall:.1f} s '
          f'({len(computed) / wall * 3600:.0f} runs/h, {simulated / wall:.1f} s simulated per s)'
          + (f'; {len(kept)} kept from the earlier sweep' if kept else ''))
    return 0


if __name__ == '__main__':
    sys.exit(main())
