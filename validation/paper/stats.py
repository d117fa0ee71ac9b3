"""Statistics of the paper's comparison: means over seeds with standard errors, and verdicts.

A mean over seeds comes with its standard error s.e. = s / sqrt(n) (s the
sample standard deviation, ddof = 1); a difference of two modes has s.e.
sqrt(s.e._a^2 + s.e._b^2).  A difference under two standard errors is
reported as not shown by the data.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["mean_se", "difference_se", "verdict", "log_taps", "dex", "geometric_ratio", "loglog_slope"]


def mean_se(values) -> tuple[float, float]:
    """Mean and standard error of the mean, s / sqrt(n) with s the ddof = 1 standard deviation.

    Parameters
    ----------
    values : array-like
        Per-seed values (NaNs are dropped).

    Returns
    -------
    (mean, se) : tuple of float
        NaN mean for no value; NaN s.e. for fewer than two values.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size))


def difference_se(a, b) -> tuple[float, float]:
    """Difference of the means of ``a`` and ``b`` and its standard error sqrt(se_a^2 + se_b^2)."""
    ma, sa = mean_se(a)
    mb, sb = mean_se(b)
    return ma - mb, math.hypot(sa, sb) if (math.isfinite(sa) and math.isfinite(sb)) else math.nan


def verdict(diff: float, se: float, expected_sign: int) -> str:
    """How a measured difference compares with the paper's claimed sign.

    Returns ``"agrees"`` or ``"contradicts"`` when |diff| >= 2 se, ``"the data do not
    show it"`` when |diff| < 2 se, and ``"cannot tell"`` without a standard error.
    """
    if not (math.isfinite(diff) and math.isfinite(se)):
        return "cannot tell (needs at least 2 finished seeds per mode)"
    if abs(diff) < 2.0 * se:
        return "the data do not show it"
    return "agrees" if math.copysign(1, diff) == math.copysign(1, expected_sign) else "contradicts"


def log_taps(T: int, n: int = 40, start: int = 1) -> np.ndarray:
    """About ``n`` distinct integer taps spaced evenly in log from ``start`` to ``T``."""
    return np.unique(np.round(np.logspace(math.log10(start), math.log10(max(T, start)), n)).astype(int))


def dex(a, b) -> float:
    """Mean |log10(a / b)| over the entries where both are positive (NaN if none)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = (a > 0) & (b > 0)
    return float(np.mean(np.abs(np.log10(a[ok] / b[ok])))) if ok.any() else math.nan


def geometric_ratio(a, b) -> float:
    """Geometric mean of a / b over the entries where both are positive (NaN if none)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = (a > 0) & (b > 0)
    return float(np.exp(np.mean(np.log(a[ok] / b[ok])))) if ok.any() else math.nan


def loglog_slope(t, y) -> float:
    """Least-squares slope of log y against log t over the positive entries (NaN under two)."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    ok = (t > 0) & (y > 0)
    return float(np.polyfit(np.log(t[ok]), np.log(y[ok]), 1)[0]) if ok.sum() >= 2 else math.nan
