"""Localisation metrics over per-fix errors in metres: the LPC curve, its AUC, and a run's summary.

A leaf (numpy only): export's calibration scores a bundle with the same functions a report uses.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["DEFAULT_T_MAX_M", "Summary", "lpc_auc", "lpc_curve", "summarise"]

DEFAULT_T_MAX_M = 20.0


def lpc_curve(errors_m: np.ndarray, t_max_m: float = DEFAULT_T_MAX_M, n: int = 201) -> tuple[np.ndarray, np.ndarray]:
    """Localisation-precision curve: share of fixes within each threshold in [0, t_max]."""
    thresholds = np.linspace(0.0, t_max_m, n)
    errors = np.sort(np.asarray(errors_m, dtype=np.float64))
    if len(errors) == 0:
        return thresholds, np.zeros_like(thresholds)
    share = np.searchsorted(errors, thresholds, side="right") / len(errors)
    return thresholds, share


def lpc_auc(errors_m: np.ndarray, t_max_m: float = DEFAULT_T_MAX_M) -> float:
    """Area under the LPC curve over [0, t_max], divided by t_max (1.0 = every fix exact).

    Exact for the step function: the mean over fixes of (t_max - min(e, t_max)) / t_max.
    """
    errors = np.asarray(errors_m, dtype=np.float64)
    if len(errors) == 0:
        return float("nan")
    return float(np.mean(1.0 - np.minimum(errors, t_max_m) / t_max_m))


class Summary(NamedTuple):
    n: int
    median_m: float
    mean_m: float
    p90_m: float
    median_pct_diagonal: float
    auc: float
    auc_t_max_m: float
    within_1x_accuracy: float | None  # share of fixes whose error <= the reported radius
    within_2x_accuracy: float | None


def summarise(errors_m: np.ndarray, diagonal_m: float, t_max_m: float = DEFAULT_T_MAX_M,
              reported_m: np.ndarray | None = None) -> Summary:
    e = np.asarray(errors_m, dtype=np.float64)
    e = e[np.isfinite(e)]
    if len(e) == 0:
        nan = float("nan")
        return Summary(0, nan, nan, nan, nan, nan, t_max_m, None, None)
    within1 = within2 = None
    if reported_m is not None:
        r = np.asarray(reported_m, dtype=np.float64)
        ok = np.isfinite(np.asarray(errors_m)) & np.isfinite(r)
        if ok.any():
            within1 = float(np.mean(np.asarray(errors_m)[ok] <= r[ok]))
            within2 = float(np.mean(np.asarray(errors_m)[ok] <= 2 * r[ok]))
    median = float(np.median(e))
    return Summary(len(e), median, float(np.mean(e)), float(np.percentile(e, 90)),
                   100.0 * median / diagonal_m, lpc_auc(e, t_max_m), t_max_m, within1, within2)
