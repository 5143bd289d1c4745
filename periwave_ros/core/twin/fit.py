"""
Fit the twin's model parameters to measured results (``twin_fit``).

Targets are rows of measured results, each at one gait setting:

* an ``analyze`` summary.csv (a lab's own trials): one target per setting, the mean speed
  ``speed_mean_bl_per_cycle`` (or ``climbing_probability`` where the trials had outcomes),
  its std as the tolerance. Leading ``#`` comment lines are skipped and columns beyond the
  ones read here (confidence intervals) are ignored, so old and new analyze files both load.
* a targets table such as ``params/twin/paper_targets.csv`` (the paper's numbers): columns
  ``id, quantity, relation, value, std, world, phi, a_vert_deg, delta_l, k, frequency,
  cycles, repeats, settings, source``. ``quantity`` is ``bl_per_cycle``,
  ``climb_probability`` or ``peristalsis_ratio`` ((D_p - D_np) x body length / delta_l, from
  the setting and the same setting at delta_l = 0, as analyze defines it); ``relation`` is
  ``=`` (a measured value), ``>`` or ``<`` (what the text states without a number, strict
  by one tolerance: the error is how far the prediction falls short of value +- tolerance);
  ``settings`` holds further run settings
  as ``key=value`` pairs separated by ``;``.

A candidate set of parameters is scored on the training rows by the mean squared error in
units of each row's tolerance (its std, at least :data:`TOLERANCE` of its quantity). Some rows
are held out (chosen by a seed) and scored only for the best candidate:
``held-out: mean |error| X BL/cyc (Y %)`` over the held-out speed rows (Y: relative to their
mean |measured| speed). Nothing here imports rclpy.
"""

import csv
from dataclasses import dataclass, field
import json
import math
import random
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from periwave_ros.core.twin import sweep
from periwave_ros.core.twin.optimize import Dim, SpaceError

QUANTITIES = ('bl_per_cycle', 'climb_probability', 'peristalsis_ratio')
UNITS = {'bl_per_cycle': 'BL/cyc', 'climb_probability': '', 'peristalsis_ratio': ''}
#: the smallest tolerance of a row (its std when larger): what counts as one unit of error
TOLERANCE = {'bl_per_cycle': 0.02, 'climb_probability': 0.1, 'peristalsis_ratio': 0.5}
RELATIONS = ('=', '>', '<')
TARGET_COLUMNS = ('id', 'quantity', 'relation', 'value', 'std', 'world', 'phi', 'a_vert_deg',
                  'delta_l', 'k', 'frequency', 'cycles', 'repeats', 'settings', 'source')
GAIT_COLUMNS = ('phi', 'a_vert_deg', 'delta_l', 'k', 'frequency', 'l_ext', 'cycles',
                'ramp_time')
#: what each analyze experiment was walked on
EXPERIMENT_WORLDS = {'climbing': 'step', 'traversal': 'rugose'}
#: fitted when --params is not given: the 'assumed' constants that move the speed most
DEFAULT_PARAMS = ('slide_stiffness', 'module_mass', 'tip_friction')
MAX_TARGETS = 1000


class FitError(ValueError):
    """Targets or options that cannot be fitted; the message names the file, row and value."""


@dataclass(frozen=True)
class Target:
    """One measured result at one setting."""

    row_id: str
    quantity: str
    relation: str
    value: float
    std: float
    setting: Tuple[Tuple[str, Any], ...]
    repeats: int = 1
    source: str = ''

    @property
    def settings(self) -> Dict[str, Any]:
        """Return the run setting as a dict."""
        return dict(self.setting)

    @property
    def tolerance(self) -> float:
        """Return one unit of error for this row."""
        return max(self.std if math.isfinite(self.std) else 0.0, TOLERANCE[self.quantity])

    def error(self, predicted: float) -> float:
        """
        Return prediction minus measurement (0 where a stated relation holds).

        A relation is strict by one tolerance: ``> 0`` in probability holds from 0.1 (one
        success in ten trials), ``> 1`` in peristalsis ratio from 1.5 ("substantially
        greater than 1"); below that the error is the shortfall.
        """
        if not math.isfinite(predicted):
            return math.nan
        if self.relation == '>':
            return min(0.0, predicted - (self.value + self.tolerance))
        if self.relation == '<':
            return max(0.0, predicted - (self.value - self.tolerance))
        return predicted - self.value


# -- loading targets ---------------------------------------------------------------------

def _rows(path: str) -> List[Dict[str, str]]:
    try:
        with open(path, encoding='utf-8', newline='') as handle:
            lines = [line for line in handle if not line.startswith('#')]
    except OSError as error:
        raise FitError(f'{path}: {error.strerror or error}') from None
    except UnicodeDecodeError:
        raise FitError(f'{path}: not UTF-8 text') from None
    if not lines:
        raise FitError(f'{path}: no header line')
    rows = list(csv.DictReader(lines))
    if len(rows) > MAX_TARGETS:
        raise FitError(f'{path}: {len(rows)} rows, more than {MAX_TARGETS}')
    return rows


def _number(path: str, row_id: str, column: str, text: Optional[str],
            default: Optional[float] = None) -> Optional[float]:
    if text is None or str(text).strip() == '':
        return default
    try:
        value = float(text)
    except ValueError:
        raise FitError(f'{path}: row {row_id}: {column} = {text!r}: not a number') from None
    if not math.isfinite(value):
        raise FitError(f'{path}: row {row_id}: {column} = {text!r}: must be finite')
    return value


def load_targets(path: str) -> List[Target]:
    """Read targets from an analyze summary.csv or a targets table (told apart by columns)."""
    rows = _rows(path)
    if not rows:
        raise FitError(f'{path}: no rows')
    columns = set(rows[0])
    if {'quantity', 'value'} <= columns:
        targets = [_table_target(path, i, row) for i, row in enumerate(rows)]
    elif 'speed_mean_bl_per_cycle' in columns:
        targets = [t for i, row in enumerate(rows) for t in _summary_targets(path, i, row)]
    else:
        raise FitError(f'{path}: neither an analyze summary.csv (speed_mean_bl_per_cycle) '
                       'nor a targets table (quantity, value)')
    if not targets:
        raise FitError(f'{path}: no row with a measured value')
    ids = [t.row_id for t in targets]
    duplicate = next((i for i in ids if ids.count(i) > 1), None)
    if duplicate is not None:
        raise FitError(f'{path}: row id {duplicate!r} appears twice')
    return targets


def _table_target(path: str, index: int, row: Mapping[str, str]) -> Target:
    row_id = (row.get('id') or '').strip() or f'row{index + 1}'
    quantity = (row.get('quantity') or '').strip()
    if quantity not in QUANTITIES:
        raise FitError(f'{path}: row {row_id}: quantity = {quantity!r}: one of '
                       + ', '.join(QUANTITIES))
    relation = (row.get('relation') or '=').strip()
    if relation not in RELATIONS:
        raise FitError(f'{path}: row {row_id}: relation = {relation!r}: one of '
                       + ', '.join(RELATIONS))
    value = _number(path, row_id, 'value', row.get('value'))
    if value is None:
        raise FitError(f'{path}: row {row_id}: value is empty')
    std = _number(path, row_id, 'std', row.get('std'), 0.0)
    setting: Dict[str, Any] = {}
    world = (row.get('world') or 'flat').strip()
    setting['world'] = world
    for column in GAIT_COLUMNS:
        number = _number(path, row_id, column, row.get(column))
        if number is not None:
            setting[column] = int(number) if column == 'cycles' else number
    for item in (row.get('settings') or '').split(';'):
        if not item.strip():
            continue
        key, sep, text = item.partition('=')
        if not sep or not key.strip():
            raise FitError(f'{path}: row {row_id}: settings {item!r}: expected key=value')
        try:
            setting[key.strip()] = sweep.parse_value(text, key.strip())
        except sweep.ProtocolError as error:
            raise FitError(f'{path}: row {row_id}: {error}') from None
    if quantity == 'peristalsis_ratio' and not setting.get('delta_l'):
        raise FitError(f'{path}: row {row_id}: a peristalsis_ratio needs delta_l > 0')
    repeats = _number(path, row_id, 'repeats', row.get('repeats'), 1.0)
    if repeats != int(repeats) or not 1 <= repeats <= 100:
        raise FitError(f'{path}: row {row_id}: repeats = {row.get("repeats")!r}: an integer '
                       '1-100')
    return Target(row_id, quantity, relation, value, std, tuple(sorted(setting.items())),
                  int(repeats), (row.get('source') or '').strip())


def _as_run(path: str, row_id: str, text: str) -> Dict[str, float]:
    """Read analyze's parameters_as_run: ``k=1, frequency=0.15, ...`` (a/b: varied)."""
    out: Dict[str, float] = {}
    for item in (text or '').split(','):
        key, sep, value = item.strip().partition('=')
        if not sep or key not in GAIT_COLUMNS:
            continue
        if '/' in value:
            raise FitError(f'{path}: row {row_id}: {key} took several values ({value}) '
                           'within one setting: the twin cannot play it as one run')
        if value in ('', '?'):
            continue
        out[key] = float(value)
    return out


def _summary_targets(path: str, index: int, row: Mapping[str, str]) -> List[Target]:
    row_id = f'setting{index + 1}'
    setting: Dict[str, Any] = dict(_as_run(path, row_id, row.get('parameters_as_run', '')))
    try:
        exact = json.loads(row.get('setting') or '{}')
    except ValueError:
        exact = {}
    for column in ('phi', 'a_vert_deg', 'delta_l'):
        number = _number(path, row_id, column, row.get(column))
        if number is not None:
            setting[column] = number
    for key, value in (exact.items() if isinstance(exact, dict) else ()):
        if key in GAIT_COLUMNS and isinstance(value, (int, float)):
            setting[key] = value
    if 'cycles' in setting:
        setting['cycles'] = int(setting['cycles'])
    experiment = (row.get('experiment') or '').strip()
    setting['world'] = EXPERIMENT_WORLDS.get(experiment, 'flat')
    label = f'{experiment or "custom"}:' + ','.join(
        f'{k}={_short(setting[k])}' for k in ('phi', 'a_vert_deg', 'delta_l') if k in setting)
    n = int(_number(path, row_id, 'n', row.get('n'), 1.0) or 1)
    repeats = min(n, 3) if setting['world'] == 'rugose' else 1
    targets = []
    probability = _number(path, row_id, 'climbing_probability', row.get('climbing_probability'))
    if probability is not None:
        targets.append(Target(label + ':climb', 'climb_probability', '=', probability, 0.0,
                              tuple(sorted(setting.items())), repeats, f'{path} ({n} trials)'))
    speed = _number(path, row_id, 'speed_mean_bl_per_cycle', row.get('speed_mean_bl_per_cycle'))
    if speed is not None and probability is None:
        std = _number(path, row_id, 'speed_std_bl_per_cycle', row.get('speed_std_bl_per_cycle'),
                      0.0)
        targets.append(Target(label, 'bl_per_cycle', '=', speed, std,
                              tuple(sorted(setting.items())), repeats, f'{path} ({n} trials)'))
    return targets


def _short(value: Any) -> str:
    return f'{value:.4g}' if isinstance(value, float) else str(value)


# -- held-out rows -----------------------------------------------------------------------

def split_holdout(targets: Sequence[Target], holdout: float,
                  seed: int) -> Tuple[List[Target], List[Target]]:
    """
    Return (training, held-out) rows: ``holdout`` a fraction in [0, 1) or a count >= 1.

    Chosen by ``seed``; at least one row trains. Where two or more rows are measured speeds,
    at least one of them is held out (the held-out line is in BL/cyc) and one trains.
    """
    total = len(targets)
    if holdout < 0 or not math.isfinite(holdout):
        raise FitError(f'--holdout {holdout}: a fraction in [0, 1) or a count >= 1')
    if holdout >= 1:
        if holdout != int(holdout):
            raise FitError(f'--holdout {holdout}: a count must be an integer')
        count = int(holdout)
    else:
        count = int(round(holdout * total))
        if holdout > 0 and total >= 2:
            count = max(count, 1)
    if count >= total:
        raise FitError(f'--holdout {holdout}: holds out {count} of {total} rows; at least one '
                       'must train')
    rng = random.Random(seed)
    order = list(range(total))
    rng.shuffle(order)
    speeds = [i for i in order if targets[i].quantity == 'bl_per_cycle'
              and targets[i].relation == '=']
    held: List[int] = []
    if count and len(speeds) >= 2:
        held.append(speeds[0])
    for i in order:
        if len(held) >= count:
            break
        if i in held:
            continue
        if i in speeds and len([s for s in speeds if s not in held]) <= 1 and len(speeds) >= 2:
            continue  # keep one measured speed in training
        held.append(i)
    held_set = set(held)
    return ([t for i, t in enumerate(targets) if i not in held_set],
            [t for i, t in enumerate(targets) if i in held_set])


# -- parameters --------------------------------------------------------------------------

def parse_params(text: str) -> List[Dim]:
    """
    Parse ``--params a,b=LO:HI,c=LO:HI:log`` into search dimensions.

    Without bounds a parameter is searched from half to twice its default, on a log scale.
    Every name must be a numeric model parameter (:mod:`params_file`); integers (the number
    of modules) are refused: they change the robot, not a constant of it.
    """
    from periwave_ros.core.twin.params_file import numeric_params
    known = numeric_params()
    dims: List[Dim] = []
    for item in [i.strip() for i in (text or '').split(',') if i.strip()]:
        name, sep, bounds = item.partition('=')
        name = name.strip()
        if name not in known:
            raise FitError(f'--params {name!r}: not a numeric model parameter; known: '
                           + ', '.join(sorted(known)))
        kind, default = known[name]
        if kind is int:
            raise FitError(f'--params {name}: an integer ({default}); only continuous '
                           'parameters are fitted')
        if any(d.name == name for d in dims):
            raise FitError(f'--params {name}: named twice')
        try:
            if not sep:
                if default <= 0:
                    raise FitError(f'--params {name}: default {default}; give bounds '
                                   f'{name}=LO:HI')
                dims.append(Dim(name, default / 2.0, default * 2.0, log=True))
                continue
            parts = bounds.split(':')
            if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != 'log'):
                raise FitError(f'--params {item!r}: bounds as {name}=LO:HI or {name}=LO:HI:log')
            low, high = (float(p) for p in parts[:2])
            dims.append(Dim(name, low, high, log=len(parts) == 3))
        except ValueError as error:
            if isinstance(error, FitError):
                raise
            raise FitError(f'--params {item!r}: {error}') from None
    if not dims:
        raise FitError('--params: name at least one parameter')
    return dims


def check_bounds(dims: Sequence[Dim], base: Mapping[str, Any]) -> None:
    """Refuse bounds the model refuses: each dimension's two ends are built as parameters."""
    from periwave_ros.core.twin.model import ModelError, RobotParams, TerrainParams
    from periwave_ros.core.twin.params_file import split
    for dim in dims:
        for value in (dim.low, dim.high):
            robot, terrain = split(dict(base, **{dim.name: value}))
            try:
                RobotParams(**robot)
                TerrainParams(**terrain)
            except (ModelError, TypeError, ValueError) as error:
                raise FitError(f'--params {dim.name}={dim.low}:{dim.high}: the model refuses '
                               f'{dim.name} = {value} ({error})') from None


# -- evaluation --------------------------------------------------------------------------

def run_safe(setting: Mapping[str, Any], render_root: str = '') -> Dict[str, Any]:
    """Run one setting; a run the twin cannot do comes back as ``{'error': text}``."""
    try:
        row = sweep.run_one(setting, render_root)
    except (sweep.ProtocolError, ValueError, ArithmeticError) as error:
        return {'error': str(error)}
    return {k: row[k] for k in ('bl_per_cycle', 'climbed', 'climb_time_s', 'body_length_m',
                                'displacement_m', 'sim_time_s') if k in row}


@dataclass
class Plan:
    """The runs of one candidate: each target's run indices (with its delta_l = 0 partner)."""

    runs: List[Dict[str, Any]] = field(default_factory=list)
    index: Dict[str, int] = field(default_factory=dict)
    uses: List[Tuple[List[int], List[int]]] = field(default_factory=list)

    def add(self, setting: Dict[str, Any]) -> int:
        """Add a run (once per distinct setting); return its index."""
        key = json.dumps(setting, sort_keys=True, default=str)
        if key not in self.index:
            self.index[key] = len(self.runs)
            self.runs.append(setting)
        return self.index[key]


def plan_runs(targets: Sequence[Target], values: Mapping[str, Any],
              overrides: Mapping[str, Any]) -> Plan:
    """Return the runs that predict ``targets`` with model ``values`` (and ``overrides``)."""
    plan = Plan()
    for target in targets:
        base = dict(target.settings)
        base.update(overrides)
        base.update(values)
        own, partner = [], []
        for repeat in range(target.repeats):
            setting = dict(base, seed=int(base.get('seed', 0)) + repeat)
            own.append(plan.add(setting))
            if target.quantity == 'peristalsis_ratio':
                partner.append(plan.add(dict(setting, delta_l=0.0)))
        plan.uses.append((own, partner))
    return plan


def predictions(targets: Sequence[Target], plan: Plan,
                rows: Sequence[Mapping[str, Any]]) -> Tuple[List[float], str]:
    """Return each target's prediction (nan where a run failed) and the first failure."""
    failure = next((r['error'] for r in rows if 'error' in r), '')
    out = []
    for target, (own, partner) in zip(targets, plan.uses):
        mine = [rows[i] for i in own]
        if any('error' in r for r in mine + [rows[i] for i in partner]):
            out.append(math.nan)
            continue
        if target.quantity == 'climb_probability':
            out.append(sum(1.0 for r in mine if r['climbed']) / len(mine))
        elif target.quantity == 'bl_per_cycle':
            out.append(sum(float(r['bl_per_cycle']) for r in mine) / len(mine))
        else:
            with_p = sum(float(r['bl_per_cycle']) for r in mine) / len(mine)
            without = sum(float(rows[i]['bl_per_cycle']) for i in partner) / len(partner)
            body = float(mine[0]['body_length_m'])
            out.append((with_p - without) * body / float(target.settings['delta_l']))
    return out, failure


def loss(targets: Sequence[Target], predicted: Sequence[float]) -> float:
    """Mean squared error in units of each row's tolerance (inf if a prediction failed)."""
    if not targets:
        return 0.0
    total = 0.0
    for target, value in zip(targets, predicted):
        error = target.error(value)
        if not math.isfinite(error):
            return math.inf
        total += (error / target.tolerance) ** 2
    return total / len(targets)


def speed_scale(targets: Sequence[Target]) -> float:
    """Return the mean |measured speed| of all measured-speed rows: what % is relative to."""
    speeds = [abs(t.value) for t in targets if t.quantity == 'bl_per_cycle'
              and t.relation == '=']
    return sum(speeds) / len(speeds) if speeds else math.nan


def speed_error(targets: Sequence[Target], predicted: Sequence[float],
                scale: Optional[float] = None) -> Tuple[float, float, int]:
    """
    Return (mean |error| BL/cyc, that in %, rows) over the measured-speed rows.

    The % is relative to ``scale`` (default: these rows' mean |measured| speed); the fit's
    lines use :func:`speed_scale` of all rows, so a held-out row that happens to be near
    standstill does not make the figure meaningless.
    """
    pairs = [(t, p) for t, p in zip(targets, predicted)
             if t.quantity == 'bl_per_cycle' and t.relation == '=']
    if not pairs:
        return math.nan, math.nan, 0
    errors = [abs(t.error(p)) for t, p in pairs]
    mean_error = sum(errors) / len(errors)
    if scale is None:
        scale = sum(abs(t.value) for t, _ in pairs) / len(pairs)
    percent = 100.0 * mean_error / scale if scale > 0 else math.nan
    return mean_error, percent, len(pairs)


def held_out_line(targets: Sequence[Target], predicted: Sequence[float],
                  scale: Optional[float] = None) -> str:
    """
    Return the line twin_fit prints: ``held-out: mean |error| X BL/cyc (Y %)`` and more.

    Y is X over ``scale`` (:func:`speed_scale` of every row, train and held out).
    """
    if not targets:
        return 'held-out: none (--holdout 0)'
    error, percent, count = speed_error(targets, predicted, scale)
    parts = []
    if count:
        parts.append(f'mean |error| {error:.4f} BL/cyc ({percent:.1f} %) over {count} '
                     f'measured speed{"s" if count > 1 else ""}')
    others = [(t, p) for t, p in zip(targets, predicted)
              if not (t.quantity == 'bl_per_cycle' and t.relation == '=')]
    if others:
        held = sum(1 for t, p in others if t.error(p) == 0.0)
        parts.append(f'{held} of {len(others)} other rows within their relation or exact')
    if not any(math.isfinite(p) for p in predicted):
        parts.append('(the runs failed)')
    return 'held-out: ' + '; '.join(parts)


def describe_space(dims: Sequence[Dim]) -> List[Dict[str, Any]]:
    """Return the bounds as plain data (for fitted.yaml)."""
    return [{'name': d.name, 'low': d.low, 'high': d.high, 'scale': 'log' if d.log else 'linear'}
            for d in dims]


def check_space(dims: Sequence[Dim]) -> None:
    """Refuse an empty or duplicated space (SpaceError from optimize, as a FitError)."""
    names = [d.name for d in dims]
    if len(set(names)) != len(names) or not names:
        raise FitError('--params: each parameter once, at least one')
    for dim in dims:
        try:
            Dim(dim.name, dim.low, dim.high, dim.log)
        except SpaceError as error:
            raise FitError(f'--params {error}') from None
