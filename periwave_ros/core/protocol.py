"""
Trial protocols as files: load a YAML protocol, validate it, expand it into a trial plan.

A protocol says which gait parameters are fixed, which vary over a grid, how many repeats
each setting gets, how many cycles each trial walks and what to ask the operator at the end.
Every gait value of every setting is checked before anything moves: each value against its
parameter spec (:data:`periwave_ros.core.config.GAIT_TABLE`) and each complete wave against
the robot's feasibility check, with the same defaults the gait generator starts with. The
format is described in ``params/protocols/README.md``; an example::

    protocol:
      name: phase_sweep
      experiment: phase_sweep       # how analyze plots it
      body_length: 0.75             # m
      mocap_topic: /mocap/pose      # geometry_msgs/PoseStamped
      cycles: 3
      repeats: 3
      settle_time: 5.0              # s between trials
      order: grouped                # grouped | interleaved | shuffled (with seed)
      seed: 1
      outcome: none                 # none | success_failure
      fixed: {a_vert_deg: 35.0, delta_l: 0.01, k: 1.0, frequency: 1/(4*pi**2)}
      grid:
        phi: {from: 0, to: 7*pi/4, step: pi/4}

Numbers may be written as arithmetic on ``pi`` (``3*pi/2``). A file is bounded before any of
its values is built (size, UTF-8, nesting depth, no YAML aliases), and so is the arithmetic and
the number of grid settings (counted first): a hostile file is refused in milliseconds with one
line naming it. Nothing here imports rclpy.
"""

import ast
from dataclasses import dataclass, field
import hashlib
import itertools
import json
import math
import operator
import os
from pathlib import Path
import random
import re
import sys
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from periwave_ros.core import config
from periwave_ros.core.params import check_value, ParamError
from periwave_ros.core.recording import DEFAULT_MOCAP_TOPIC
import yaml

EXPERIMENTS = ('phase_sweep', 'amplitude_sweep', 'climbing', 'traversal', 'custom')
ORDERS = ('grouped', 'interleaved', 'shuffled')
OUTCOMES = ('none', 'success_failure')
OUTCOME_VALUES = ('success', 'failure')

#: Gait parameters a protocol may set (fixed or grid): every one that can change at run time,
#: except ``cycles`` (the protocol's own ``cycles`` key) and the ones the runner never touches.
GAIT_KEYS = tuple(name for name, spec in config.GAIT_TABLE.specs.items()
                  if not spec.read_only and name not in ('cycles', 'pause_on_bridge_fault'))

#: Top-level keys: (kind, required, default, description). Bounds are checked below.
_KEYS = {
    'name': ('name', True, None, 'protocol name, used in bag names [A-Za-z0-9_-]'),
    'description': (str, False, '', 'free text'),
    'experiment': ('choice', False, 'custom', 'one of ' + ', '.join(EXPERIMENTS)),
    'body_length': (float, False, 0.75, 'robot body length [m], (0, 10]'),
    'mocap_topic': ('topic', False, DEFAULT_MOCAP_TOPIC, 'geometry_msgs/PoseStamped topic'),
    'cycles': (int, True, None, 'gait cycles per trial, [1, 1000]'),
    'repeats': (int, False, 1, 'trials per setting, [1, 1000]'),
    'settle_time': (float, False, 0.0, 'pause between trials [s], [0, 3600]'),
    'order': ('choice', False, 'grouped', 'one of ' + ', '.join(ORDERS)),
    'seed': (int, False, 0, 'seed of the shuffled order (recorded with every trial)'),
    'outcome': ('choice', False, 'none', 'one of ' + ', '.join(OUTCOMES)),
    'outcome_question': (str, False, '', 'what the operator is asked at the end of a trial'),
    'fixed': (dict, False, None, 'gait parameters held for every trial'),
    'grid': (dict, False, None, 'gait parameters varied: a list or {from, to, step} each'),
    'notes': (str, False, '', 'stored with every trial'),
}
_CHOICES = {'experiment': EXPERIMENTS, 'order': ORDERS, 'outcome': OUTCOMES}
_INT_BOUNDS = {'cycles': (1, 1000), 'repeats': (1, 1000), 'seed': (0, 2 ** 32 - 1)}
_FLOAT_BOUNDS = {'body_length': (0.0, 10.0), 'settle_time': (0.0, 3600.0)}
_NAME = re.compile(r'^[A-Za-z0-9_-]{1,64}$')
_MAX_TRIALS = 100000
#: Settings a grid may expand to: each is checked as a whole wave (about 12 ms here), so this
#: bounds ``--check`` to seconds. Counted before any setting is built.
_MAX_SETTINGS = 1000
#: Bounds of the file itself, checked before or while it is parsed (a hostile or broken file
#: is refused in milliseconds, not after it has taken the memory or the stack).
MAX_FILE_BYTES = 256 * 1024
MAX_DEPTH = 8                # nested mappings / lists (a protocol needs 4)
MAX_EXPRESSION_CHARS = 100   # a number written as arithmetic, e.g. 1/(4*pi**2)
MAX_EXPRESSION_NODES = 40    # numbers, names and operators in it
MAX_MAGNITUDE = 1e9          # of every number given, and of every step of an expression
_SHOWN_CHARS = 80            # of a value quoted in an error
_NO_VALUE = object()         # an error about a key, not its value


class ProtocolError(ValueError):
    """A protocol that is refused; the message names the file, the key, the value and bound."""

    def __init__(self, key: str, value: Any, problem: str, source: str = ''):
        self.key = key
        self.value = value
        self.problem = problem
        self.source = source
        where = f'{source}: ' if source else ''
        if value is _NO_VALUE:
            super().__init__(f'{where}{key + ": " if key else ""}{problem}')
        else:
            super().__init__(f'{where}{key} = {_shown(value)}: {problem}')


def _shown(value: Any) -> str:
    """Return ``repr(value)`` cut to one short line (an error never quotes a whole file)."""
    try:
        text = repr(value)
    except (RecursionError, ValueError):  # a value nested too deep, an int too long to print
        text = f'<{type(value).__name__}>'
    if len(text) > _SHOWN_CHARS:
        text = text[:_SHOWN_CHARS - 18] + f'... ({len(text)} chars)'
    return text


@dataclass(frozen=True)
class Trial:
    """One trial of a plan: what to set, how long to walk and how to name it."""

    index: int                       # 1-based position in the plan as run
    setting_index: int               # 0-based index of the setting in the grid
    setting: Tuple[Tuple[str, float], ...]  # the grid values of this trial, grid order
    repeat: int                      # 1-based repeat of this setting
    gait: Tuple[Tuple[str, Any], ...]  # every gait parameter to set (fixed + grid + cycles)

    @property
    def gait_values(self) -> Dict[str, Any]:
        """Return the gait parameters to set, as a dict."""
        return dict(self.gait)

    @property
    def setting_text(self) -> str:
        """Human text of the setting, e.g. ``phi=4.712, a_vert_deg=35``."""
        return ', '.join(f'{k}={_short(v)}' for k, v in self.setting) or 'fixed'

    @property
    def setting_slug(self) -> str:
        """Filename-safe form of the setting, e.g. ``phi4.712``."""
        text = '_'.join(f'{_abbrev(k)}{_short(v)}' for k, v in self.setting) or 'fixed'
        return re.sub(r'[^A-Za-z0-9_.-]', '_', text)

    @property
    def params_hash(self) -> str:
        """Return a short hash of what the trial sets: resume matches trials on it."""
        text = json.dumps([list(self.gait), self.index, self.repeat], sort_keys=True)
        return hashlib.sha256(text.encode('utf-8')).hexdigest()[:12]


@dataclass(frozen=True)
class Protocol:
    """A validated protocol (all values in SI units, as the gait parameters take them)."""

    name: str
    cycles: int
    fixed: Tuple[Tuple[str, Any], ...]
    grid: Tuple[Tuple[str, Tuple[Any, ...]], ...]
    description: str = ''
    experiment: str = 'custom'
    body_length: float = 0.75
    mocap_topic: str = DEFAULT_MOCAP_TOPIC
    repeats: int = 1
    settle_time: float = 0.0
    order: str = 'grouped'
    seed: int = 0
    outcome: str = 'none'
    outcome_question: str = ''
    notes: str = ''
    source: str = ''
    settings: Tuple[Tuple[Tuple[str, Any], ...], ...] = field(default=(), repr=False)

    def trials(self) -> List[Trial]:
        """Expand into the trial plan, in the order the trials run."""
        keys = [k for k, _ in self.grid]
        pairs = [(s, r) for s in range(len(self.settings)) for r in range(1, self.repeats + 1)]
        if self.order == 'interleaved':
            pairs.sort(key=lambda p: (p[1], p[0]))
        elif self.order == 'shuffled':
            random.Random(self.seed).shuffle(pairs)
        plan = []
        for index, (setting_index, repeat) in enumerate(pairs, start=1):
            setting = self.settings[setting_index]
            gait = dict(self.fixed)
            gait.update(setting)
            gait['cycles'] = self.cycles
            plan.append(Trial(index=index, setting_index=setting_index,
                              setting=tuple((k, dict(setting)[k]) for k in keys),
                              repeat=repeat, gait=tuple(sorted(gait.items()))))
        return plan

    def trial_duration(self, trial: Trial) -> float:
        """Return the expected walking time of one trial [s]: its cycles plus the two ramps."""
        gait = dict(config.GAIT_TABLE.defaults())
        gait.update(trial.gait_values)
        if gait['frequency'] <= 0.0:
            return math.inf
        return trial.gait_values['cycles'] / gait['frequency'] + 2.0 * gait['ramp_time']

    def expected_duration(self) -> float:
        """Return the expected length of the session [s] (walking plus settle time; no gate)."""
        return sum(self.trial_duration(t) + self.settle_time for t in self.trials())

    def plan_text(self) -> str:
        """Return the plan as printed by ``trial_runner --check``."""
        trials = self.trials()
        lines = [f'protocol {self.name} ({self.experiment}) from {self.source or "?"}',
                 f'  {len(self.settings)} settings x {self.repeats} repeats = '
                 f'{len(trials)} trials of {self.cycles} cycles, order {self.order}'
                 + (f' (seed {self.seed})' if self.order == 'shuffled' else ''),
                 f'  expected duration {format_duration(self.expected_duration())} '
                 f'(walking + {self.settle_time:g} s settle per trial; operator gate not '
                 'counted)',
                 '  fixed: ' + (', '.join(f'{k}={_short(v)}' for k, v in self.fixed)
                                or 'nothing (node values)'),
                 f'  outcome: {self.outcome}; pose topic {self.mocap_topic}; body length '
                 f'{self.body_length:g} m']
        for trial in trials:
            lines.append(f'  {trial.index:4d}. {trial.setting_text}  (repeat {trial.repeat}, '
                         f'{format_duration(self.trial_duration(trial))})')
        return '\n'.join(lines)

    def trial_id(self, trial: Trial) -> str:
        """Name of the trial's bag suffix: protocol, trial index and setting."""
        return f'{self.name}_t{trial.index:03d}_{trial.setting_slug}'


def format_duration(seconds: float) -> str:
    """Format seconds as ``1 h 02 min``, ``3 min 05 s`` or ``12 s``."""
    if not math.isfinite(seconds):
        return 'unbounded'
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f'{hours} h {minutes:02d} min'
    if minutes:
        return f'{minutes} min {secs:02d} s'
    return f'{secs} s'


_ABBREV = {'a_vert_deg': 'A', 'delta_l': 'dl', 'phi': 'phi', 'frequency': 'f', 'k': 'k',
           'l_ext': 'lext'}


def _abbrev(key: str) -> str:
    return _ABBREV.get(key, key)


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f'{value:.4g}'
    return str(value)


# -- numbers written as arithmetic on pi ----------------------------------------------------

_BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
           ast.Div: operator.truediv, ast.Pow: operator.pow}
_UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos}


def parse_number(key: str, value: Any, source: str = '') -> float:
    """
    Return ``value`` as a number; strings may be arithmetic on ``pi`` (``7*pi/4``, ``3pi/2``).

    Raises ProtocolError naming the key for anything else. The arithmetic is bounded: at most
    MAX_EXPRESSION_CHARS characters and MAX_EXPRESSION_NODES numbers and operators, computed
    in floating point with every step finite and within MAX_MAGNITUDE (``9**9**9`` is refused
    at once, not computed); so is a number given as such.
    """
    if isinstance(value, bool):
        raise ProtocolError(key, value, 'expected a number', source)
    if isinstance(value, (int, float)):
        if not (math.isfinite(value) and abs(value) <= MAX_MAGNITUDE):
            raise ProtocolError(key, value, f'must be a finite number within '
                                f'+-{MAX_MAGNITUDE:g}', source)
        return value
    if not isinstance(value, str):
        raise ProtocolError(key, value, 'expected a number', source)
    if len(value) > MAX_EXPRESSION_CHARS:
        raise ProtocolError(key, value, f'an expression of {len(value)} characters, above the '
                            f'maximum {MAX_EXPRESSION_CHARS}', source)
    text = re.sub(r'(\d)\s*pi', r'\1*pi', value.strip())  # 3pi/2 -> 3*pi/2
    try:
        tree = ast.parse(text, mode='eval')
    except (SyntaxError, ValueError, RecursionError, MemoryError):
        tree = None
    nodes = sum(1 for _ in ast.walk(tree.body)) if tree is not None else 0
    if nodes > MAX_EXPRESSION_NODES:
        raise ProtocolError(key, value, f'an expression of {nodes} terms, above the '
                            f'maximum {MAX_EXPRESSION_NODES}', source)
    try:
        if tree is None:
            raise ValueError('not arithmetic')
        return _evaluate(tree.body)
    except _Bound as bound:
        raise ProtocolError(key, value, f'{bound} (every step of the arithmetic must be a '
                            f'finite number within +-{MAX_MAGNITUDE:g})', source) from None
    except (SyntaxError, ValueError, TypeError, ZeroDivisionError, OverflowError,
            RecursionError, MemoryError):
        raise ProtocolError(key, value, 'expected a number or arithmetic on pi '
                            '(e.g. 3*pi/2)', source) from None


class _Bound(ValueError):
    """A step of an expression outside the bounds (the message says which)."""


def _bounded(number: Any) -> float:
    if not isinstance(number, float) or not math.isfinite(number):
        raise _Bound(f'gives {_shown(number)}')
    if abs(number) > MAX_MAGNITUDE:
        raise _Bound(f'a step gives {number:.3g}')
    return number


def _evaluate(node) -> float:
    # floats only: a float power overflows (OverflowError) or ends at once, whatever the
    # operands; an int power of big ints would run for ever
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
            and not isinstance(node.value, bool):
        if isinstance(node.value, int) and abs(node.value) > MAX_MAGNITUDE:
            raise _Bound(f'the number {_shown(node.value)} is too large')
        return _bounded(float(node.value))
    if isinstance(node, ast.Name) and node.id == 'pi':
        return math.pi
    if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
        left, right = _evaluate(node.left), _evaluate(node.right)
        try:
            return _bounded(_BINARY[type(node.op)](left, right))
        except OverflowError:
            raise _Bound('a step overflows') from None
    if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
        return _bounded(_UNARY[type(node.op)](_evaluate(node.operand)))
    raise ValueError('not arithmetic')


# -- loading and validation --------------------------------------------------------------

def load(path) -> Protocol:
    """
    Read and validate a protocol file; raise ProtocolError (or OSError) naming the problem.

    The file is bounded before it is built into values: at most MAX_FILE_BYTES of UTF-8 text,
    mappings and lists nested at most MAX_DEPTH deep, and no YAML aliases (``*name``: a few
    lines of them expand to gigabytes). Each refusal is one line naming the file.
    """
    path = Path(path)
    where = str(path)
    if path.is_dir():
        raise ProtocolError('', _NO_VALUE, 'is a directory, not a protocol file', where)
    try:
        with open(path, 'rb') as handle:
            raw = handle.read(MAX_FILE_BYTES + 1)
    except OSError as error:
        hint = (f' (the shipped protocol {path.stem} is given by its name alone: {path.stem})'
                if isinstance(error, FileNotFoundError) and path.stem in _shipped_names()
                else '')
        raise ProtocolError('', _NO_VALUE, f'cannot read it: {error.strerror}{hint}',
                            where) from None
    if len(raw) > MAX_FILE_BYTES:
        size = path.stat().st_size
        raise ProtocolError('', _NO_VALUE, f'{size} bytes, above the maximum '
                            f'{MAX_FILE_BYTES} of a protocol file', where)
    try:
        text = raw.decode('utf-8')
    except UnicodeDecodeError as error:
        raise ProtocolError('', _NO_VALUE, f'not UTF-8 text (byte {raw[error.start]:#04x} '
                            f'at offset {error.start})', where) from None
    loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
    try:
        _check_structure(text, loader, where)
        data = yaml.load(text, Loader=loader)
    except yaml.YAMLError as error:
        raise ProtocolError('', _NO_VALUE, f'not valid YAML: {_yaml_text(error)}',
                            where) from None
    except (ValueError, RecursionError, MemoryError) as error:  # an int of 5000 digits
        if isinstance(error, ProtocolError):
            raise
        raise ProtocolError('', _NO_VALUE, f'not a valid value: {_shown(str(error))}',
                            where) from None
    return from_dict(data, source=where)


def _check_structure(text: str, loader, where: str) -> None:
    """Refuse aliases and nesting deeper than MAX_DEPTH, from the parser's events alone."""
    depth = 0
    for event in yaml.parse(text, Loader=loader):
        if isinstance(event, yaml.AliasEvent):
            raise ProtocolError('', _NO_VALUE, f'uses the YAML alias *{event.anchor} '
                                f'({_mark(event)}): aliases are not accepted in a protocol; '
                                'write the value out', where)
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                raise ProtocolError('', _NO_VALUE, f'nested deeper than {MAX_DEPTH} levels '
                                    f'({_mark(event)})', where)
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1


def _mark(event) -> str:
    mark = event.start_mark
    return f'line {mark.line + 1}, column {mark.column + 1}' if mark is not None else 'here'


def _yaml_text(error: Exception) -> str:
    """Return a YAML error as one line: what is wrong and where."""
    problem = getattr(error, 'problem', None)
    mark = getattr(error, 'problem_mark', None)
    if problem is None:
        return _shown(' '.join(str(error).split()))
    text = ' '.join(problem.split())
    if mark is not None:
        text += f' (line {mark.line + 1}, column {mark.column + 1})'
    return text


def from_dict(data: Any, source: str = '') -> Protocol:
    """Validate a protocol given as a mapping (the file's content)."""
    if not isinstance(data, Mapping) or set(data) != {'protocol'}:
        shown = sorted(map(str, data)) if isinstance(data, Mapping) else type(data).__name__
        raise ProtocolError('(top level)', shown, 'expected exactly one key, "protocol"',
                            source)
    body = data['protocol']
    if not isinstance(body, Mapping):
        raise ProtocolError('protocol', body, 'expected a mapping of keys', source)
    for key in body:
        if key not in _KEYS:
            raise ProtocolError(f'protocol.{key}', body[key],
                                'unknown key; known keys: ' + ', '.join(_KEYS), source)
    values: Dict[str, Any] = {}
    for key, (kind, required, default, text) in _KEYS.items():
        if key not in body:
            if required:
                raise ProtocolError(f'protocol.{key}', None, f'missing ({text})', source)
            values[key] = default
            continue
        values[key] = _check_top(key, kind, body[key], text, source)
    fixed = _gait_block('fixed', values['fixed'] or {}, source, lists=False)
    both = sorted(set(fixed) & set(map(str, values['grid'] or {})))
    if both:  # the key is the problem: its values (a grid of them) are not quoted
        raise ProtocolError(f'protocol.grid.{both[0]}', _NO_VALUE,
                            f'{both[0]} is also given in protocol.fixed; give it in one place',
                            source)
    grid = _gait_block('grid', values['grid'] or {}, source, lists=True)
    if values['outcome'] == 'success_failure' and not values['outcome_question']:
        values['outcome_question'] = 'Did the trial succeed?'
    # counted before a single setting is built (or checked, ~12 ms each)
    sizes = [len(v) for v in grid.values()]
    count = math.prod(sizes)
    shape = ' x '.join(str(n) for n in sizes) + f' = {count}' if len(sizes) > 1 else str(count)
    if count > _MAX_SETTINGS:
        raise ProtocolError('protocol.grid', _NO_VALUE, f'{shape} settings, above the maximum '
                            f'{_MAX_SETTINGS} (each is checked as a whole wave)', source)
    if count * values['repeats'] > _MAX_TRIALS:
        raise ProtocolError('protocol.grid', _NO_VALUE, f'{shape} settings x '
                            f'{values["repeats"]} repeats = {count * values["repeats"]} '
                            f'trials, above the maximum {_MAX_TRIALS}', source)
    settings = _settings(fixed, grid, source)
    return Protocol(
        name=values['name'], cycles=values['cycles'], fixed=tuple(fixed.items()),
        grid=tuple((k, tuple(v)) for k, v in grid.items()),
        description=values['description'], experiment=values['experiment'],
        body_length=values['body_length'], mocap_topic=values['mocap_topic'],
        repeats=values['repeats'], settle_time=values['settle_time'], order=values['order'],
        seed=values['seed'], outcome=values['outcome'],
        outcome_question=values['outcome_question'], notes=values['notes'], source=source,
        settings=tuple(settings))


def _check_top(key: str, kind, value: Any, text: str, source: str) -> Any:
    name = f'protocol.{key}'
    if kind == 'name':
        if not isinstance(value, str) or not _NAME.match(value):
            raise ProtocolError(name, value, 'must be 1-64 letters, digits, _ or -', source)
        return value
    if kind == 'topic':
        if not isinstance(value, str) or not re.match(r'^/?[A-Za-z_][A-Za-z0-9_/]*$', value) \
                or '//' in value or value.endswith('/'):
            raise ProtocolError(name, value, 'must be a ROS topic name such as /mocap/pose',
                                source)
        return value
    if kind == 'choice':
        if value not in _CHOICES[key]:
            raise ProtocolError(name, value, f'must be {text}', source)
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ProtocolError(name, value, 'expected a string', source)
        return value
    if kind is dict:
        if not isinstance(value, Mapping):
            raise ProtocolError(name, value, f'expected a mapping ({text})', source)
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError(name, value, 'expected an integer', source)
        low, high = _INT_BOUNDS[key]
        if not low <= value <= high:
            raise ProtocolError(name, value, f'outside [{low}, {high}]', source)
        return value
    number = parse_number(name, value, source)
    low, high = _FLOAT_BOUNDS[key]
    if not math.isfinite(number) or not (low <= number <= high) or \
            (key == 'body_length' and number <= low):
        bound = f'({low:g}, {high:g}]' if key == 'body_length' else f'[{low:g}, {high:g}]'
        raise ProtocolError(name, value, f'outside {bound}', source)
    return float(number)


def _gait_block(block: str, raw: Mapping, source: str, *, lists: bool) -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for key, value in raw.items():
        name = f'protocol.{block}.{key}'
        spec = config.GAIT_TABLE.specs.get(key)
        if spec is None or key not in GAIT_KEYS:
            reason = ('is set by protocol.cycles' if key == 'cycles' else
                      'cannot be changed at run time (read-only)' if spec is not None else
                      'unknown gait parameter')
            raise ProtocolError(name, value, reason + '; allowed: ' + ', '.join(GAIT_KEYS),
                                source)
        if lists:
            items = _grid_values(name, value, source)
            out[key] = [_gait_value(f'{name}[{i}]', spec, item, source)
                        for i, item in enumerate(items)]
            if len(set(out[key])) != len(out[key]):
                raise ProtocolError(name, value, 'lists a value twice', source)
        else:
            out[key] = _gait_value(name, spec, value, source)
    return out


def _grid_values(name: str, value: Any, source: str) -> List[Any]:
    if isinstance(value, Mapping):
        if set(value) != {'from', 'to', 'step'}:
            raise ProtocolError(name, dict(value), 'a range needs exactly from, to and step',
                                source)
        start = parse_number(f'{name}.from', value['from'], source)
        stop = parse_number(f'{name}.to', value['to'], source)
        step = parse_number(f'{name}.step', value['step'], source)
        if not step > 0.0 or stop < start:
            raise ProtocolError(f'{name}.step', value['step'],
                                'must be above 0, with to >= from', source)
        span = (stop - start) / step + 1e-9  # finite: both bounded, step above 0
        if not span < _MAX_SETTINGS:
            raise ProtocolError(name, dict(value), f'gives {span + 1:.6g} values, '
                                f'above the maximum {_MAX_SETTINGS}', source)
        count = int(math.floor(span)) + 1
        return [start + i * step for i in range(count)]
    if isinstance(value, (list, tuple)):
        if not value:
            raise ProtocolError(name, value, 'an empty list gives no trials', source)
        if len(value) > _MAX_SETTINGS:
            raise ProtocolError(name, _NO_VALUE, f'lists {len(value)} values, above the maximum '
                                f'{_MAX_SETTINGS}', source)
        return list(value)
    raise ProtocolError(name, value, 'expected a list of values or {from, to, step}', source)


def _gait_value(name: str, spec, value: Any, source: str) -> Any:
    if spec.kind == 'float':
        value = float(parse_number(name, value, source))
    try:
        return check_value(spec, value)
    except ParamError as error:
        raise ProtocolError(name, value, error.problem, source) from None


def _settings(fixed: Dict[str, Any], grid: Dict[str, List[Any]], source: str):
    """Return every grid setting as ((key, value), ...), each checked as a whole wave."""
    keys = list(grid)
    defaults = config.GAIT_TABLE.defaults()
    settings = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        setting = tuple(zip(keys, combo))
        changes = dict(fixed)
        changes.update(setting)
        try:
            config.GAIT_TABLE.candidate(defaults, changes)
        except ParamError as error:
            where = ('protocol.grid setting ' + ', '.join(f'{k}={_short(v)}' for k, v in setting)
                     if setting else 'protocol.fixed')
            raise ProtocolError(where, error.value, f'infeasible: {error.problem}',
                                source) from None
        settings.append(setting)
    return settings


# -- the trial's record in the bag ---------------------------------------------------------

#: Keys of the bag's ``trial`` record that the runner writes (msg_docs/robot_pose.md).
STATUS_COMPLETED = 'completed'
STATUS_ABORTED = 'aborted'
STATUS_RUNNING = 'running'


def trial_metadata(protocol: Protocol, trial: Trial, *, status: str, outcome: str = '',
                   reason: str = '', notes: str = '') -> Dict[str, str]:
    """Return the ``key=value`` entries of a trial's bag record (strings, as stored)."""
    entries = {
        'protocol': protocol.name,
        'protocol_file': protocol.source,
        'experiment': protocol.experiment,
        'trial_index': str(trial.index),
        'trial_count': str(len(protocol.settings) * protocol.repeats),
        'setting': json.dumps(dict(trial.setting), sort_keys=True),
        'setting_index': str(trial.setting_index),
        'repeat': str(trial.repeat),
        'seed': str(protocol.seed),
        'order': protocol.order,
        'cycles': str(protocol.cycles),
        'body_length': repr(protocol.body_length),
        'mocap_topic': protocol.mocap_topic,
        'requested': json.dumps(trial.gait_values, sort_keys=True),
        'params_hash': trial.params_hash,
        'outcome_kind': protocol.outcome,
        'outcome': outcome,
        'status': status,
        'abort_reason': reason,
        'notes': '; '.join(n for n in (protocol.notes, notes) if n),
    }
    return entries


def metadata_entries(entries: Mapping[str, str]) -> List[str]:
    """Turn a metadata dict into the recorder's ``trial_metadata`` list (``key=value``)."""
    return [f'{k}={v}' for k, v in entries.items()]


def completed_trials(records: Sequence[Mapping[str, str]], protocol: Protocol) -> Dict[int, str]:
    """
    Return {trial index: bag} of trials that need not run again (for ``--resume``).

    ``records`` are the ``trial`` records of bags that closed cleanly, each with a ``bag``
    key. A trial counts if its protocol, index and parameter hash match the plan, its status
    is completed and, where the protocol asks for one, it has an outcome.
    """
    plan = {t.index: t for t in protocol.trials()}
    done: Dict[int, str] = {}
    for record in records:
        try:
            index = int(record.get('trial_index', ''))
        except ValueError:
            continue
        trial = plan.get(index)
        if trial is None or record.get('protocol') != protocol.name:
            continue
        if record.get('params_hash') != trial.params_hash:
            continue
        if record.get('status') != STATUS_COMPLETED:
            continue
        if protocol.outcome != 'none' and record.get('outcome') not in OUTCOME_VALUES:
            continue
        done[index] = record.get('bag', '')
    return done


def parse_outcome(text: str) -> Optional[str]:
    """Map an operator's answer (y/n, s/f, success/failure, 1/0) to success/failure or None."""
    answer = text.strip().lower()
    if answer in ('y', 'yes', 's', 'success', '1', 'true'):
        return 'success'
    if answer in ('n', 'no', 'f', 'failure', 'fail', '0', 'false'):
        return 'failure'
    return None


# -- finding shipped protocols ---------------------------------------------------------------

def protocol_dirs() -> List[Path]:
    """
    Directories searched for a protocol given by name: the source tree, then the install.

    The install is ``<prefix>/share/periwave_ros/params/protocols`` for each prefix of
    ``AMENT_PREFIX_PATH``, the prefix this module is installed under
    (``<prefix>/lib/python3.X/site-packages/periwave_ros``) and the interpreter's.
    """
    here = Path(__file__).resolve()
    tail = Path('share') / 'periwave_ros' / 'params' / 'protocols'
    dirs = [here.parents[2] / 'params' / 'protocols']
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes += [str(here.parents[5]) if len(here.parents) > 5 else '', sys.prefix]
    for prefix in prefixes:
        if prefix and Path(prefix) / tail not in dirs:
            dirs.append(Path(prefix) / tail)
    return dirs


def find_protocol(name_or_path: str) -> Path:
    """
    Return the file of a protocol given as a path or as a shipped name (``smoke``).

    A bare name (no ``/``, no ``.yaml``) that is not a file here is a shipped protocol: a
    folder of that name in the working directory (``smoke/``, bags of an earlier run) is not
    in its way. Anything else is a path. The error says which of the two was tried.
    """
    path = Path(name_or_path)
    bare = '/' not in name_or_path and path.suffix not in ('.yaml', '.yml')
    if path.is_file() or not bare:
        if path.is_dir():
            shipped = _shipped_names()
            hint = (f' (the shipped protocol {path.name} is given by its name alone: '
                    f'{path.name})' if path.name in shipped else '')
            raise ProtocolError('', _NO_VALUE, 'is a directory, not a protocol file' + hint,
                                name_or_path)
        return path
    for folder in protocol_dirs():
        candidate = folder / f'{name_or_path}.yaml'
        if candidate.is_file():
            return candidate
    local = ' (the folder of that name here is not a protocol file)' if path.is_dir() else ''
    raise ProtocolError('protocol', name_or_path,
                        'no such file, nor a shipped protocol (' + ', '.join(_shipped_names())
                        + ')' + local)


def _shipped_names() -> List[str]:
    return sorted({p.stem for d in protocol_dirs() if d.is_dir() for p in d.glob('*.yaml')})


# -- progress --------------------------------------------------------------------------------

class Progress:
    """
    A text progress bar with the trial count and an ETA, one line per trial start and end.

    The ETA scales the expected time still to go by how long the trials so far really took
    against their expected time (operator gate and settling included), so it learns the lab.
    """

    def __init__(self, protocol: Protocol, indices: Sequence[int], out, *, clock=None,
                 wall=None, width: int = 24):
        self._clock = clock or time.monotonic
        self._wall = wall or time.time
        self._out = out
        self._width = width
        plan = {t.index: t for t in protocol.trials()}
        self._total = len(plan)
        self._expected = {i: protocol.trial_duration(plan[i]) + protocol.settle_time
                          for i in indices}
        self._skipped = self._total - len(indices)
        self._done: List[int] = []
        self._start = self._clock()

    def eta_seconds(self) -> float:
        """Return the estimated time left [s]."""
        remaining = sum(v for k, v in self._expected.items() if k not in self._done)
        spent = sum(self._expected[k] for k in self._done)
        elapsed = self._clock() - self._start
        scale = elapsed / spent if spent > 0 and self._done else 1.0
        return remaining * max(scale, 1e-3)

    def line(self, trial: Trial) -> str:
        """Return the bar line printed when ``trial`` starts."""
        finished = self._skipped + len(self._done)
        share = finished / self._total if self._total else 1.0
        filled = int(round(share * self._width))
        left = self.eta_seconds()
        eta = time.strftime('%H:%M', time.localtime(self._wall() + left))
        return (f'[{"#" * filled}{"-" * (self._width - filled)}] {finished}/{self._total} '
                f'trials done ({share:.0%}); ETA {eta} ({format_duration(left)} left) | '
                f'trial {trial.index}/{self._total}: {trial.setting_text}, repeat '
                f'{trial.repeat}')

    def begin(self, trial: Trial) -> None:
        """Print the bar for a trial that starts."""
        self._out(self.line(trial))

    def end(self, trial: Trial, status: str) -> None:
        """Count a finished trial (completed or aborted) and print how it ended."""
        self._done.append(trial.index)
        self._out(f'  trial {trial.index}/{self._total}: {status}')
