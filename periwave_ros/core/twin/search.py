"""
Search the gait for the best one on a terrain, on the twin (``gait_search``).

The searched numbers are the gait's own parameters (phi, a_vert_deg, delta_l, k, frequency)
within bounds; a bound with low = high fixes that parameter. Every candidate is first put to
the gait's own checks, :data:`periwave_ros.core.config.GAIT_TABLE` (the gait node's parameter
table and cross-check: pitch, joint travel, the fold of Eq. 3, cord lengths, pulley speed over
the cycle and over the ``ramp_time`` ramps, :mod:`periwave_ros.core.feasibility`); a refused
candidate is not run and scores nothing (its reason is kept). The rest run on the twin:

* ``flat`` and ``rugose``: the score is the speed in BL/cyc toward the chosen end (``head``:
  +x, the direction Eq. 1 calls forward; ``tail``: -x), mean over the repeats;
* ``step``: the probability of one pair of legs on top within the run's cycles, ties broken
  by the earlier climb.

The best candidate becomes a trials protocol (``best_protocol.yaml``) that
:func:`periwave_ros.core.protocol.load` (``trial_runner --check``) accepts. Nothing here
imports rclpy.
"""

import math
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from periwave_ros.core import config
from periwave_ros.core.params import ParamError
from periwave_ros.core.twin import sweep
from periwave_ros.core.twin.optimize import Dim

TERRAIN_CHOICES = ('flat', 'step', 'rugose')
DIRECTIONS = ('head', 'tail')
SEARCHED = ('phi', 'a_vert_deg', 'delta_l', 'k', 'frequency')
#: default bounds: the paper's ranges (phi over a cycle, A_vert 10-80 deg, delta_l 0-1 cm,
#: k 0.5-2 waves per body, frequency up to what a 2 s ramp allows at small amplitude)
DEFAULT_BOUNDS = {'phi': (0.0, 2 * math.pi), 'a_vert_deg': (10.0, 80.0),
                  'delta_l': (0.0, 0.01), 'k': (0.5, 2.0), 'frequency': (0.02, 0.2)}
#: trials of the confirming protocol on the robot: (cycles, repeats, experiment, outcome)
PROTOCOL_SHAPE = {'flat': (3, 3, 'custom', 'none'), 'step': (5, 10, 'climbing',
                                                             'success_failure'),
                  'rugose': (10, 3, 'traversal', 'none')}
CLIMB_QUESTION = 'One pair of legs on top of the step within 5 cycles?'


class SearchError(ValueError):
    """Options that cannot be searched; the message names the option and the value."""


def parse_bounds(name: str, text: Optional[str]) -> Tuple[float, float]:
    """Parse ``LO:HI`` (or one number: fixed) for ``name``, within the gait's own bounds."""
    if text is None:
        return DEFAULT_BOUNDS[name]
    parts = str(text).split(':')
    try:
        if len(parts) == 1:
            low = high = float(parts[0])
        elif len(parts) == 2:
            low, high = float(parts[0]), float(parts[1])
        else:
            raise ValueError
    except ValueError:
        raise SearchError(f'--{_option(name)} {text!r}: expected LO:HI or one value') from None
    spec = config.GAIT_TABLE.specs[name]
    for value in (low, high):
        if not math.isfinite(value):
            raise SearchError(f'--{_option(name)} {text}: must be finite')
        if (spec.minimum is not None and value < spec.minimum) or \
                (spec.maximum is not None and value > spec.maximum):
            raise SearchError(f'--{_option(name)} {text}: outside the range of the gait '
                              f'parameter {name}, [{spec.minimum:g}, {spec.maximum:g}] '
                              f'{spec.unit}')
    if low > high:
        raise SearchError(f'--{_option(name)} {text}: low above high')
    return low, high


def _option(name: str) -> str:
    return name.replace('_', '-')


def space(bounds: Mapping[str, Tuple[float, float]]) -> Tuple[List[Dim], Dict[str, float]]:
    """Return (searched dimensions, fixed values) of the bounds."""
    dims, fixed = [], {}
    for name in SEARCHED:
        low, high = bounds[name]
        if low == high:
            fixed[name] = low
        else:
            dims.append(Dim(name, low, high))
    if not dims:
        raise SearchError('every gait parameter is fixed: nothing to search')
    return dims, fixed


def gait_of(values: Mapping[str, float], fixed: Mapping[str, float],
            ramp_time: float) -> Dict[str, float]:
    """Return the gait a candidate sets: searched values, fixed ones and the ramp time."""
    gait = dict(fixed)
    gait.update(values)
    gait['ramp_time'] = ramp_time
    return {k: float(gait[k]) for k in SEARCHED + ('ramp_time',)}


def feasibility(gait: Mapping[str, float], cord_model: Optional[str] = None) -> str:
    """Return '' if the gait node would accept ``gait``, else its reason (the node's text)."""
    changes = dict(gait)
    if cord_model is not None:
        changes['cord_model'] = cord_model
    try:
        config.GAIT_TABLE.candidate(config.GAIT_TABLE.defaults(), changes)
    except ParamError as error:
        return str(error)
    return ''


def plan_candidate(gait: Mapping[str, float], terrain: str, cycles: int, repeats: int,
                   overrides: Mapping[str, Any]) -> List[Dict[str, Any]]:
    """Return the twin runs of one candidate (one per repeat, seeds 0..repeats-1)."""
    runs = []
    for repeat in range(repeats):
        setting = dict(overrides)
        setting.update(gait)
        setting.update({'world': terrain, 'cycles': cycles, 'seed': repeat})
        runs.append(setting)
    return runs


def run_safe(setting: Mapping[str, Any], render_root: str = '') -> Dict[str, Any]:
    """Run one setting; a run the twin cannot do comes back as ``{'error': text}``."""
    try:
        row = sweep.run_one(setting, render_root)
    except (sweep.ProtocolError, ValueError, ArithmeticError) as error:
        return {'error': str(error)}
    return {k: row[k] for k in ('bl_per_cycle', 'climbed', 'climb_time_s', 'sim_time_s',
                                'displacement_m', 'slack_fraction') if k in row}


def score(rows: Sequence[Mapping[str, Any]], terrain: str,
          direction: str) -> Tuple[Optional[float], Dict[str, Any]]:
    """Return (score, what it is made of) of one candidate's runs (None: a run failed)."""
    failed = next((r['error'] for r in rows if 'error' in r), '')
    if failed:
        return None, {'error': failed}
    sign = 1.0 if direction == 'head' else -1.0
    speed = sum(sign * float(r['bl_per_cycle']) for r in rows) / len(rows)
    info: Dict[str, Any] = {'speed_bl_per_cycle': speed}
    if terrain != 'step':
        return speed, info
    climbed = [r for r in rows if r['climbed']]
    probability = len(climbed) / len(rows)
    info['climb_probability'] = probability
    if climbed:
        mean_time = sum(float(r['climb_time_s']) for r in climbed) / len(climbed)
        span = max(float(r['sim_time_s']) for r in rows)
        info['climb_time_s'] = mean_time
        return probability + 0.1 * (1.0 - mean_time / span if span > 0 else 0.0), info
    return probability, info


def protocol_text(terrain: str, gait: Mapping[str, float], *, name: str,
                  description: str, header: str) -> str:
    """Return a trials protocol (YAML) that walks ``gait`` as the robot would confirm it."""
    import yaml
    cycles, repeats, experiment, outcome = PROTOCOL_SHAPE[terrain]
    body = {'name': name, 'description': description, 'experiment': experiment,
            'body_length': 0.75, 'cycles': cycles, 'repeats': repeats, 'settle_time': 5.0,
            'order': 'grouped', 'outcome': outcome}
    if outcome == 'success_failure':
        body['outcome_question'] = CLIMB_QUESTION
    body['fixed'] = {k: float(f'{v:.6g}') for k, v in gait.items()}
    text = yaml.safe_dump({'protocol': body}, sort_keys=False, default_flow_style=False)
    return ''.join(f'# {line}\n' for line in header.splitlines()) + text


def round_gait(gait: Mapping[str, float]) -> Dict[str, float]:
    """Round a gait as the protocol writes it (6 significant digits): checks see that gait."""
    return {k: float(f'{v:.6g}') for k, v in gait.items()}
