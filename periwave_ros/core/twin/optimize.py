"""
Seeded batch optimisation over bounded numbers, for ``twin_fit`` and ``gait_search``.

A search space is a list of :class:`Dim` (name, bounds, log or linear). :func:`minimize`
asks the optimiser for ``batch`` candidates at a time, evaluates the whole batch at once (so
its twin runs spread over a process pool or a Dask cluster) and tells the optimiser the
results, in candidate order. The batch size is an option of its own, never the number of
workers: the same seed gives the same candidates, whatever computes them.

Optimisers: ``tpe`` (optuna's tree-structured Parzen estimator, multivariate, with a constant
liar for the batch) and ``cma`` (pycma's CMA-ES in the unit cube, population = batch; two or
more dimensions). A Ctrl-C or SIGTERM while a batch runs ends it: the candidates told so far
are kept (:class:`Stopped` carries them).
"""

from dataclasses import dataclass
import math
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

OPTIMIZERS = ('tpe', 'cma')


class SpaceError(ValueError):
    """A search space or an option that cannot be searched; the message names the value."""


@dataclass(frozen=True)
class Dim:
    """One searched number: bounds (inclusive), log scale, an integer or not."""

    name: str
    low: float
    high: float
    log: bool = False

    def __post_init__(self):
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise SpaceError(f'{self.name}: bounds {self.low}:{self.high} must be finite')
        if not self.low < self.high:
            raise SpaceError(f'{self.name}: bounds {self.low}:{self.high}: low must be below '
                             'high')
        if self.log and self.low <= 0.0:
            raise SpaceError(f'{self.name}: log bounds {self.low}:{self.high} must be positive')

    def to_unit(self, value: float) -> float:
        """Map a value into [0, 1]."""
        if self.log:
            span = math.log(self.high) - math.log(self.low)
            return (math.log(value) - math.log(self.low)) / span
        return (value - self.low) / (self.high - self.low)

    def from_unit(self, unit: float) -> float:
        """Map [0, 1] back into the bounds (clipped)."""
        unit = min(1.0, max(0.0, float(unit)))
        if self.log:
            return math.exp(math.log(self.low) + unit * (math.log(self.high)
                                                         - math.log(self.low)))
        return self.low + unit * (self.high - self.low)


@dataclass
class Evaluation:
    """One candidate and what it scored (``loss`` None: it could not be evaluated)."""

    index: int
    batch: int
    values: Dict[str, float]
    loss: Optional[float]
    info: Dict[str, Any]


class Stopped(Exception):
    """The search was stopped (Ctrl-C, SIGTERM); ``evaluations`` holds what was told."""

    def __init__(self, evaluations: List[Evaluation], reason: str):
        super().__init__(reason)
        self.evaluations = evaluations
        self.reason = reason


BatchEvaluator = Callable[[List[Dict[str, float]]], List[Tuple[Optional[float], Dict[str, Any]]]]


def minimize(space: Sequence[Dim], evaluate: BatchEvaluator, *, budget: int, batch: int,
             seed: int, optimizer: str = 'tpe', start: Optional[Dict[str, float]] = None,
             on_evaluation: Optional[Callable[[Evaluation], None]] = None,
             interrupted: Tuple[type, ...] = ()) -> List[Evaluation]:
    """
    Minimise ``evaluate`` over ``space`` in ``budget`` evaluations; return them all, in order.

    ``evaluate`` takes a batch of candidates and returns (loss or None, info) for each;
    raising one of ``interrupted`` stops the search with :class:`Stopped`. ``start``: a first
    candidate to try (e.g. the model's defaults), inside the bounds.
    """
    if budget < 1 or batch < 1:
        raise SpaceError(f'budget {budget} and batch {batch} must be >= 1')
    if optimizer not in OPTIMIZERS:
        raise SpaceError(f'optimizer {optimizer!r}: one of ' + ', '.join(OPTIMIZERS))
    ask_tell = (_Tpe if optimizer == 'tpe' else _Cma)(space, seed, batch, start)
    evaluations: List[Evaluation] = []
    batch_index = 0
    while len(evaluations) < budget:
        size = min(batch, budget - len(evaluations))
        handles, candidates = ask_tell.ask(size)
        try:
            results = evaluate(candidates)
        except interrupted as stop:
            raise Stopped(evaluations, str(stop)) from None
        for handle, values, (loss, info) in zip(handles, candidates, results):
            ask_tell.tell(handle, values, loss)
            evaluation = Evaluation(len(evaluations), batch_index, values, loss, info)
            evaluations.append(evaluation)
            if on_evaluation:
                on_evaluation(evaluation)
        batch_index += 1
    return evaluations


class _Tpe:
    """optuna's TPE through its ask-and-tell interface (no storage, no logging)."""

    def __init__(self, space, seed, batch, start):
        import optuna
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        self._optuna = optuna
        self._space = list(space)
        self._dists = {d.name: optuna.distributions.FloatDistribution(d.low, d.high, log=d.log)
                       for d in space}
        sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True,
                                             constant_liar=batch > 1,
                                             n_startup_trials=max(4, 2 * len(self._space)))
        self._study = optuna.create_study(direction='minimize', sampler=sampler)
        if start:
            self._study.enqueue_trial(dict(start))

    def ask(self, size):
        trials = [self._study.ask(self._dists) for _ in range(size)]
        return trials, [dict(t.params) for t in trials]

    def tell(self, trial, values, loss):
        if loss is None or not math.isfinite(loss):
            self._study.tell(trial, state=self._optuna.trial.TrialState.FAIL)
        else:
            self._study.tell(trial, loss)


class _Cma:
    """pycma's CMA-ES on the unit cube (each dimension mapped through its bounds)."""

    FAILED_LOSS = 1e12

    def __init__(self, space, seed, batch, start):
        import cma
        self._space = list(space)
        if len(self._space) < 2:
            raise SpaceError('optimizer cma needs two or more parameters (use tpe for one)')
        x0 = [d.to_unit(start[d.name]) if start and d.name in start else 0.5
              for d in self._space]
        if batch < 2:
            raise SpaceError('optimizer cma needs --batch 2 or more (its population)')
        # population = batch: every batch is one generation, told before the next is asked
        options = {'bounds': [0.0, 1.0], 'seed': seed + 1, 'popsize': batch, 'verbose': -9}
        self._es = cma.CMAEvolutionStrategy(x0, 0.25, options)
        if start:
            self._es.inject([x0], force=True)  # the start itself is the first candidate
        self._pending: List[Tuple[List[float], Optional[float]]] = []
        self._queue: List[List[float]] = []

    def ask(self, size):
        handles, candidates = [], []
        for _ in range(size):
            if not self._queue:
                self._queue = [list(x) for x in self._es.ask()]
            x = self._queue.pop(0)
            handles.append(x)
            candidates.append({d.name: d.from_unit(u) for d, u in zip(self._space, x)})
        return handles, candidates

    def tell(self, x, values, loss):
        value = loss if loss is not None and math.isfinite(loss) else self.FAILED_LOSS
        self._pending.append((x, value))
        if len(self._pending) == self._es.popsize:
            xs, losses = zip(*self._pending)
            self._es.tell(list(xs), list(losses))
            self._pending = []


def csv_cell(value):
    """Return ``value`` for a CSV cell: '' for None or a non-finite float, 6 digits for a float."""
    if value is None:
        return ''
    if isinstance(value, float):
        return '' if not math.isfinite(value) else f'{value:.6g}'
    return value


def best(evaluations: Sequence[Evaluation]) -> Optional[Evaluation]:
    """Return the evaluation of lowest loss (the first of equals), None if none scored."""
    scored = [e for e in evaluations if e.loss is not None and math.isfinite(e.loss)]
    return min(scored, key=lambda e: (e.loss, e.index)) if scored else None
