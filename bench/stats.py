"""95% confidence intervals for the benchmarks: Student t for a mean, Welch's t for a difference."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def t95(dof: float) -> float:
    """The two-sided 95% Student t quantile for `dof` degrees of freedom, fractional ones included."""
    return float(stats.t.ppf(0.975, dof)) if dof > 0 else float("nan")


def mean_ci(samples: np.ndarray) -> tuple[float, float]:
    """The mean and its 95% half-width (nan for fewer than two samples)."""
    n = len(samples)
    mean = float(np.mean(samples))
    if n < 2:
        return mean, float("nan")
    return mean, t95(n - 1) * float(np.std(samples, ddof=1)) / math.sqrt(n)


def welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Mean difference a - b and its 95% half-width (Welch's t, with its fractional dof)."""
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    se = math.sqrt(va + vb)
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1)) if se > 0 else len(a) + len(b) - 2
    return float(np.mean(a) - np.mean(b)), t95(dof) * se
