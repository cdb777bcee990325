"""Is the filter's covariance honest? NEES and the k-σ bound of the horizontal position error.

For a consistent filter the error e (true minus estimated, 2-D here) is zero-mean with the
covariance P the filter reports, so the normalized estimation error squared

    ε = eᵀ P⁻¹ e  ~  χ²(2),   E[ε] = 2,

and the mean of M independent samples lies in [χ²_{2M}(2.5 %), χ²_{2M}(97.5 %)] / M with 95 %
probability (Bar-Shalom, Li, Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, §5.4). Samples of one run are strongly correlated in time (the error is a slow
drift), so the band is taken over runs: one ε per run and time, averaged over the runs at each
time, or pooled over runs with M the number of runs. The margin δ of the planner relies on
the disc bound ‖e‖ ≤ k √λ_max(P) (`margins`), so that is reported too: the fraction of samples
inside it (≥ 1 − e^{−k²/2}, 98.9 % at k = 3, for a consistent filter).
"""

from __future__ import annotations

import numpy as np
from scipy import stats


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """ε = eᵀ P⁻¹ e for errors (…, 2) [m] and covariances (…, 2, 2) [m²]."""
    a, b, c = covariances[..., 0, 0], covariances[..., 0, 1], covariances[..., 1, 1]
    det = a * c - b * b
    x, y = errors[..., 0], errors[..., 1]
    return (c * x * x - 2 * b * x * y + a * y * y) / det


def within_bound(errors: np.ndarray, covariances: np.ndarray, k: float) -> np.ndarray:
    """‖e‖ ≤ k √λ_max(P), per sample (the disc the planner's margin assumes)."""
    a, b, c = covariances[..., 0, 0], covariances[..., 0, 1], covariances[..., 1, 1]
    lam = 0.5 * (a + c) + np.hypot(0.5 * (a - c), b)
    return np.hypot(errors[..., 0], errors[..., 1]) <= k * np.sqrt(lam)


def nees_band(samples: int, dof: int = 2, probability: float = 0.95) -> tuple[float, float]:
    """The two-sided `probability` band of the mean of `samples` independent χ²(dof) values."""
    tail = 0.5 * (1.0 - probability)
    n = samples * dof
    return float(stats.chi2.ppf(tail, n) / samples), float(stats.chi2.ppf(1.0 - tail, n) / samples)
