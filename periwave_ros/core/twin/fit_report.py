"""The outputs of a fit: fitted.yaml, predictions.csv, report.md and its figure (pure)."""

import csv
import datetime
import math
import os
from typing import Any, Dict, List, Optional, Sequence

from periwave_ros.core.twin import fit, params_file


def _num(value: Any) -> Any:
    if isinstance(value, float):
        return None if not math.isfinite(value) else float(f'{value:.6g}')
    return value


def write(out_dir: str, *, args, argv, targets, held, dims, overrides, start, evaluations,
          best, final, held_line: str, stopped: str, wall_s: float) -> List[str]:
    """Write every output of a fit; return the paths."""
    written = []
    held_ids = {t.row_id for t in held}
    fitted_pred: Sequence[float] = final[0] if final else [math.nan] * len(targets)
    default_pred: Sequence[float] = final[1] if final else [math.nan] * len(targets)
    train = [t for t in targets if t.row_id not in held_ids]
    train_pred = [p for t, p in zip(targets, fitted_pred) if t.row_id not in held_ids]
    held_pred = [p for t, p in zip(targets, fitted_pred) if t.row_id in held_ids]
    held_default = [p for t, p in zip(targets, default_pred) if t.row_id in held_ids]
    scale = fit.speed_scale(targets)
    h_err, h_pct, h_n = fit.speed_error(held, held_pred, scale)
    d_err, d_pct, _ = fit.speed_error(held, held_default, scale)
    t_err, t_pct, t_n = fit.speed_error(train, train_pred, scale)
    status = 'partial' if stopped else 'complete'
    if best is not None:
        values = dict(overrides_model(overrides))
        values.update(best.values)
        info = {
            'status': status, 'stopped_by': stopped or None,
            'targets': os.path.abspath(args.targets), 'command': 'twin_fit ' + ' '.join(argv),
            'date_utc': datetime.datetime.now(datetime.timezone.utc).strftime(
                '%Y-%m-%dT%H:%M:%SZ'),
            'optimizer': args.optimizer, 'seed': args.seed, 'budget': args.budget,
            'evaluations': len(evaluations), 'best_evaluation': best.index,
            'best_loss': _num(best.loss), 'bounds': fit.describe_space(dims),
            'defaults': {k: _num(v) for k, v in start.items()},
            'run_settings': {k: v for k, v in overrides.items()
                             if k not in params_file.numeric_params()},
            'held_out_rows': sorted(held_ids),
            'held_out_mean_abs_error_bl_per_cycle': _num(h_err),
            'held_out_error_percent': _num(h_pct),
            'held_out_mean_abs_error_defaults_bl_per_cycle': _num(d_err),
            'train_mean_abs_error_bl_per_cycle': _num(t_err),
            'held_out_line': held_line, 'wall_time_s': _num(wall_s)}
        path = os.path.join(out_dir, 'fitted.yaml')
        with open(path, 'w', encoding='utf-8') as handle:
            handle.write(f'# twin_fit ({status}): model parameters fitted to {args.targets}\n'
                         '# load with: twin_sweep PROTOCOL --params-file fitted.yaml, or '
                         'twin --params-file fitted.yaml\n')
            handle.write(params_file.dump(values, {'fit': info}))
        written.append(path)
    path = os.path.join(out_dir, 'predictions.csv')
    with open(path, 'w', newline='', encoding='utf-8') as handle:
        writer = csv.writer(handle)
        writer.writerow(['id', 'quantity', 'relation', 'measured', 'std', 'predicted_fitted',
                         'predicted_defaults', 'error_fitted', 'error_defaults', 'held_out',
                         'fit_status', 'source'])
        for target, fitted_value, default_value in zip(targets, fitted_pred, default_pred):
            writer.writerow([target.row_id, target.quantity, target.relation, target.value,
                             target.std, _cell(fitted_value), _cell(default_value),
                             _cell(target.error(fitted_value)),
                             _cell(target.error(default_value)),
                             int(target.row_id in held_ids), status, target.source])
    written.append(path)
    figure = _figure(out_dir, targets, held_ids, fitted_pred, default_pred) if final else ''
    if figure:
        written.append(figure)
    path = os.path.join(out_dir, 'report.md')
    lines = ['# twin_fit report', '']
    if stopped:
        lines += [f'**PARTIAL: {stopped}.** {len(evaluations)} of {args.budget} evaluations '
                  'ran; fitted.yaml holds the best of them; the held-out rows were not run.', '']
    lines += [f'Targets: `{args.targets}` ({len(targets)} rows, {len(held)} held out, seed '
              f'{args.seed}). Optimiser: {args.optimizer}, {len(evaluations)} evaluations, '
              f'{args.batch} at a time, {wall_s:.0f} s.', '',
              f'**{held_line}**', '']
    if final:
        lines += ['| | held-out mean abs error [BL/cyc] | % | training mean abs error |',
                  '|---|---|---|---|',
                  f'| fitted | {_f(h_err)} | {_f(h_pct, 1)} | {_f(t_err)} ({t_n} rows) |',
                  f'| defaults | {_f(d_err)} | {_f(d_pct, 1)} | |', '']
    lines += ['## Parameters', '', '| parameter | default | low | high | fitted |',
              '|---|---|---|---|---|']
    for dim in dims:
        value = best.values.get(dim.name) if best is not None else None
        lines.append(f'| {dim.name} | {start[dim.name]:.6g} | {dim.low:.6g} | {dim.high:.6g} '
                     f'| {_f(value, 6)} |')
    settings = dict(overrides)
    if settings:
        lines += ['', 'Run settings for every row: '
                  + ', '.join(f'`{k}={v}`' for k, v in settings.items())]
    lines += ['', '## Rows', '', '| id | quantity | relation | measured | fitted | defaults '
              '| held out | source |', '|---|---|---|---|---|---|---|---|']
    for target, fitted_value, default_value in zip(targets, fitted_pred, default_pred):
        lines.append(f'| {target.row_id} | {target.quantity} | {target.relation} | '
                     f'{target.value:.4g} | {_f(fitted_value)} | {_f(default_value)} | '
                     f'{"yes" if target.row_id in held_ids else ""} | {target.source} |')
    if figure:
        lines += ['', f'![measured vs predicted]({os.path.basename(figure)})']
    lines += ['', "Every evaluation: fit_trials.csv. Each row's prediction: predictions.csv."]
    with open(path, 'w', encoding='utf-8') as handle:
        handle.write('\n'.join(lines) + '\n')
    written.append(path)
    return written


def overrides_model(overrides: Dict[str, Any]) -> Dict[str, Any]:
    """Return the model parameters among the run overrides (they go into fitted.yaml)."""
    known = params_file.numeric_params()
    return {k: v for k, v in overrides.items() if k in known}


def _cell(value: Optional[float]) -> str:
    if value is None or not math.isfinite(value):
        return ''
    return f'{value:.6g}'


def _f(value: Optional[float], digits: int = 4) -> str:
    """Format for the report: 4 decimals, ``digits`` decimals below 4, significant above."""
    if value is None or not math.isfinite(value):
        return '-'
    if digits > 4:
        return f'{value:.{digits}g}'
    return f'{value:.{digits}f}'


def _figure(out_dir, targets, held_ids, fitted_pred, default_pred) -> str:
    """Measured vs predicted, one panel per quantity; fitted and defaults; held out ringed."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot
    quantities = [q for q in fit.QUANTITIES if any(t.quantity == q for t in targets)]
    fig, axes = pyplot.subplots(1, len(quantities), figsize=(5 * len(quantities), 4.5),
                                squeeze=False)
    for axis, quantity in zip(axes[0], quantities):
        rows = [(t, f, d) for t, f, d in zip(targets, fitted_pred, default_pred)
                if t.quantity == quantity]
        values = [t.value for t, _, _ in rows] + [v for _, f, d in rows for v in (f, d)
                                                  if math.isfinite(v)]
        low, high = min(values), max(values)
        pad = 0.1 * (high - low or 1.0)
        axis.plot([low - pad, high + pad], [low - pad, high + pad], color='0.6', lw=1)
        for held in (False, True):
            suffix = ' (held out)' if held else ''
            pick = [r for r in rows if (r[0].row_id in held_ids) == held]
            shown = [(t.value, d) for t, _, d in pick if math.isfinite(d)]
            if shown:
                axis.scatter(*zip(*shown), marker='x', color='tab:gray',
                             label='defaults' + suffix)
            shown = [(t.value, f) for t, f, _ in pick if math.isfinite(f)]
            if shown:
                axis.scatter(*zip(*shown), marker='o', edgecolors='tab:blue',
                             facecolors='none' if held else 'tab:blue', label='fitted' + suffix)
        for t, f, _ in rows:
            if t.relation != '=' and math.isfinite(f):
                axis.annotate(t.relation, (t.value, f), textcoords='offset points',
                              xytext=(4, 4), fontsize=8)
        unit = fit.UNITS[quantity]
        axis.set_xlabel(f'measured {quantity}' + (f' [{unit}]' if unit else ''))
        axis.set_ylabel(f'predicted {quantity}' + (f' [{unit}]' if unit else ''))
        axis.legend(fontsize=8)
        axis.grid(alpha=0.3)
    fig.tight_layout()
    path = os.path.join(out_dir, 'measured_vs_predicted.png')
    fig.savefig(path, dpi=100)
    pyplot.close(fig)
    return path
