"""95 % intervals over training seeds, and the verdicts bench/comparison.py gives the paper's claims.

A claim that compares two networks is judged on a 95 % interval of the difference of their seed means
(each seed's test mean is one observation: the seeds, not the episodes of one trained network, are the
independent repeats), by Welch's t, which allows the two networks different spreads and needs no
equal seed counts. With 3 seeds a bootstrap over seeds has only 10 distinct resamples, too few for an
interval, so Welch's t it is. A point claim (28.5 m/s) is consistent when it lies in the t interval
of the seed mean.

A claim read off one run's training curve (the step at which it gets somewhere) has no seeds to go on;
its interval is over the curve's evaluation noise: every evaluation's mean drawn again from its
episodes' mean and std (redrawn_curves), the step read off each redrawn curve, and the central 95 % of
those steps (draws_interval). It says how far the evaluations' noise moves the step, not the seeds.

No SciPy: Student's t quantile is a bisection on Simpson's rule of its density.
"""

from __future__ import annotations

import math

import numpy as np

LEVEL = 0.95
DRAWS = 4000  # redrawn curves per run (redrawn_curves)


def _t_cdf(x: float, df: float) -> float:
    """Student's t distribution function at x >= 0: 1/2 plus the density's integral from 0 to x, by
    Simpson's rule on 4,000 intervals (no SciPy)."""
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    t = np.linspace(0.0, x, 4001)
    density = np.exp(log_norm - (df + 1) / 2 * np.log1p(t * t / df))
    h = x / 4000
    return 0.5 + h / 3 * (density[0] + density[-1] + 4 * density[1:-1:2].sum() + 2 * density[2:-1:2].sum())


def t_quantile(p: float, df: float) -> float:
    """The p-quantile (0.5 < p < 1) of Student's t with df degrees of freedom (any real df > 0), by
    bisection on _t_cdf to 1e-10."""
    low, high = 0.0, 1.0
    while _t_cdf(high, df) < p:
        high *= 2
    while high - low > 1e-10:
        middle = (low + high) / 2
        low, high = (middle, high) if _t_cdf(middle, df) < p else (low, middle)
    return (low + high) / 2


def mean_interval(values) -> tuple[float, float, float]:
    """(mean, low, high): the LEVEL t interval of the mean of `values` (sample std, ddof 1)."""
    values = np.asarray(values, dtype=float)
    mean = float(values.mean())
    if len(values) < 2:
        return mean, -math.inf, math.inf
    half = t_quantile((1 + LEVEL) / 2, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))
    return mean, mean - half, mean + half


def welch_interval(a, b) -> tuple[float, float, float]:
    """(difference, low, high): mean(a) - mean(b) and its LEVEL interval by Welch's t (each sample's own
    variance, ddof 1; Welch-Satterthwaite degrees of freedom). Samples without spread give the point."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    difference = float(a.mean() - b.mean())
    if len(a) < 2 or len(b) < 2:
        return difference, -math.inf, math.inf
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    if va + vb == 0:
        return difference, difference, difference
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    half = t_quantile((1 + LEVEL) / 2, df) * math.sqrt(va + vb)
    return difference, difference - half, difference + half


def direction_verdict(low: float, high: float) -> str:
    """A difference the paper says is positive: confirmed when its interval lies above 0, contradicted when
    below, inconclusive when it holds 0."""
    return "confirmed" if low > 0 else "contradicted" if high < 0 else "inconclusive"


def combined_verdict(verdicts: list[str]) -> str:
    """A claim of several parts: confirmed when every part is, contradicted when any part is, else inconclusive."""
    if all(v == "confirmed" for v in verdicts):
        return "confirmed"
    return "contradicted" if "contradicted" in verdicts else "inconclusive"


def redrawn_curves(means, stds, episodes, rng: np.random.Generator, draws: int = DRAWS) -> np.ndarray:
    """(draws, evaluations): a training curve drawn again, each evaluation's mean from N(mean, std /
    sqrt(episodes)), the normal approximation of resampling its episodes (eval.csv keeps their mean and
    std, not the episodes themselves)."""
    means, stds, episodes = (np.asarray(x, dtype=float) for x in (means, stds, episodes))
    return means + rng.standard_normal((draws, len(means))) * (stds / np.sqrt(episodes))


def draws_interval(draws) -> tuple[float, float]:
    """The central LEVEL interval of `draws` as two of the draws themselves (no interpolation: they may be
    discrete steps, or inf for a curve that never got there)."""
    draws = np.asarray(draws, dtype=float)
    return (float(np.quantile(draws, (1 - LEVEL) / 2, method="lower")),
            float(np.quantile(draws, (1 + LEVEL) / 2, method="higher")))
