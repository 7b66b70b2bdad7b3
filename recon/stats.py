"""Summary statistics for per-frame metrics: t-distribution 95% CIs and paired tests.

The paper reports each metric as the mean over frames with a 95% confidence interval and
paired p-values between methods on the same frames; these are those computations (scipy.stats).
``paired_by_key`` pairs two sets of per-item values by a key (frame, or seed and frame).
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping

import numpy as np


def ci95(values) -> tuple[float, float]:
    """95% confidence interval of the mean: ``mean -/+ t_{0.975, n-1} * std(ddof=1) / sqrt(n)``.

    values: (n,) finite. With n < 2 (no spread estimate) or zero spread the interval is
    ``(mean, mean)``.
    """
    from scipy import stats

    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        raise ValueError("ci95: no values")
    m = float(x.mean())
    if x.size < 2:
        return m, m
    sem = float(x.std(ddof=1)) / math.sqrt(x.size)
    if sem == 0.0:
        return m, m
    h = float(stats.t.ppf(0.975, x.size - 1)) * sem
    return m - h, m + h


def summarize(values) -> dict:
    """``{"mean", "std", "ci95": [lo, hi]}`` of (n,) values (std with ddof=1, 0 for n = 1)."""
    x = np.asarray(values, dtype=np.float64).ravel()
    lo, hi = ci95(x)
    return {"mean": float(x.mean()), "std": float(x.std(ddof=1)) if x.size > 1 else 0.0, "ci95": [lo, hi]}


def paired_tests(a, b) -> dict[str, float]:
    """Two-sided paired t-test and Wilcoxon signed-rank test of a vs b (same frames, (n,) each).

    Returns ``{"t_test_p", "wilcoxon_p", "mean_diff"}`` (mean of a - b). When every difference
    is zero there is no evidence of a difference and both p-values are 1.0 (scipy would return
    NaN or raise). With n < 2 the t-test is undefined: p = 1.0 as well.
    """
    from scipy import stats

    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"paired_tests: need equal non-empty arrays, got {a.shape} and {b.shape}")
    d = a - b
    out = {"t_test_p": 1.0, "wilcoxon_p": 1.0, "mean_diff": float(d.mean())}
    if np.all(d == 0) or a.size < 2:
        return out
    if np.std(d) > 0:
        out["t_test_p"] = float(stats.ttest_rel(a, b).pvalue)
    else:  # constant non-zero difference: infinitely significant for the t-test
        out["t_test_p"] = 0.0
    # zero_method="zsplit" keeps zero differences (split between ranks) instead of dropping them
    out["wilcoxon_p"] = float(stats.wilcoxon(a, b, zero_method="zsplit").pvalue)
    return out


def paired_by_key(a: Mapping[Hashable, float], b: Mapping[Hashable, float]) -> dict:
    """``paired_tests`` of ``a[k]`` vs ``b[k]`` over the keys both hold, in sorted key order.

    a, b: key -> value, the key naming what is paired (e.g. ``(seed, sequence, frame)``: the same
    training seed and the same held-out frame). Returns ``paired_tests``' entries plus ``n_pairs``,
    ``mean_a``, ``mean_b`` and ``rel_change`` = (mean_a - mean_b) / mean_b over the paired values.
    ValueError when no key is shared.
    """
    keys = sorted(set(a) & set(b))
    if not keys:
        raise ValueError("paired_by_key: the two sets share no key")
    x = np.array([a[k] for k in keys], dtype=np.float64)
    y = np.array([b[k] for k in keys], dtype=np.float64)
    mean_b = float(y.mean())
    return {**paired_tests(x, y), "n_pairs": len(keys), "mean_a": float(x.mean()), "mean_b": mean_b,
            "rel_change": (float(x.mean()) - mean_b) / mean_b if mean_b else float("nan")}
