"""
The paper's statistics, computed with scipy (nothing here imports rclpy).

* :func:`describe`: n, mean, sample standard deviation (n - 1) and the 95 % confidence
  interval of the mean from Student's t distribution (mean +- t(0.975, n - 1) SD / sqrt(n)).
* :func:`welch`: Welch's unequal-variance t-test of two groups (two-sided; ``scipy.stats.
  ttest_ind(equal_var=False)``), with Hedges' g as the effect size (the difference of the
  means over the pooled standard deviation, times the small-sample correction
  1 - 3 / (4 (n1 + n2) - 9)).
* :func:`wilson`: the Wilson score 95 % interval of a proportion (``scipy.stats.binomtest``).
* :func:`bootstrap_ratio`: a percentile bootstrap 95 % interval of
  (mean(a) - mean(b)) x scale, the groups resampled independently (``scipy.stats.bootstrap``,
  ``BOOTSTRAP_RESAMPLES`` resamples, a fixed seed so a report is reproducible).
"""

from dataclasses import dataclass
import math
from typing import Sequence, Tuple

import numpy as np
from scipy import stats as _scipy

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_SEED = 19
NAN = math.nan


@dataclass(frozen=True)
class Description:
    """n, mean, SD and the t-interval of the mean of one group."""

    n: int
    mean: float
    sd: float
    ci_low: float
    ci_high: float


def describe(values: Sequence[float]) -> Description:
    """Return n, mean, SD and the 95 % t-interval (NaN where n is too small)."""
    x = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    n = len(x)
    if n == 0:
        return Description(0, NAN, NAN, NAN, NAN)
    mean = float(x.mean())
    if n < 2:
        return Description(n, mean, NAN, NAN, NAN)
    sd = float(x.std(ddof=1))
    if sd == 0.0:
        return Description(n, mean, 0.0, mean, mean)
    low, high = _scipy.t.interval(CONFIDENCE, n - 1, loc=mean, scale=sd / math.sqrt(n))
    return Description(n, mean, sd, float(low), float(high))


@dataclass(frozen=True)
class Welch:
    """Welch's t-test of group a against group b."""

    t: float
    df: float
    p: float
    hedges_g: float


def welch(a: Sequence[float], b: Sequence[float]) -> Welch:
    """Return Welch's t-test (two-sided) and Hedges' g of a vs b (NaN if a group has n < 2)."""
    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    if len(x) < 2 or len(y) < 2:
        return Welch(NAN, NAN, NAN, NAN)
    result = _scipy.ttest_ind(x, y, equal_var=False)
    n1, n2 = len(x), len(y)
    pooled = math.sqrt(((n1 - 1) * x.var(ddof=1) + (n2 - 1) * y.var(ddof=1)) / (n1 + n2 - 2))
    diff = float(x.mean() - y.mean())
    if pooled == 0.0:
        g = NAN if diff == 0.0 else math.copysign(math.inf, diff)
    else:
        g = diff / pooled * (1.0 - 3.0 / (4.0 * (n1 + n2) - 9.0))
    return Welch(float(result.statistic), float(result.df), float(result.pvalue), g)


def wilson(successes: int, trials: int) -> Tuple[float, float]:
    """Return the Wilson score 95 % interval of successes / trials (NaN, NaN for none)."""
    if trials <= 0:
        return NAN, NAN
    interval = _scipy.binomtest(successes, trials).proportion_ci(
        confidence_level=CONFIDENCE, method='wilson')
    return float(interval.low), float(interval.high)


def bootstrap_ratio(a: Sequence[float], b: Sequence[float], scale: float) -> Tuple[float, float]:
    """Return the percentile bootstrap 95 % interval of (mean(a) - mean(b)) x scale."""
    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    if len(x) < 2 or len(y) < 2:
        return NAN, NAN
    if x.std() == 0.0 and y.std() == 0.0:
        value = float(x.mean() - y.mean()) * scale
        return value, value

    def statistic(first, second, axis=-1):
        return (np.mean(first, axis=axis) - np.mean(second, axis=axis)) * scale

    result = _scipy.bootstrap((x, y), statistic, n_resamples=BOOTSTRAP_RESAMPLES,
                              confidence_level=CONFIDENCE, method='percentile',
                              rng=np.random.default_rng(BOOTSTRAP_SEED))
    return (float(result.confidence_interval.low), float(result.confidence_interval.high))
