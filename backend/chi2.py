"""Chi-square quantiles for the gates, computed as ``scipy.stats.chi2.ppf`` computes them
(``2 P^-1(dof / 2, p)``, the regularised lower incomplete gamma function inverted) from
scipy.special alone: importing scipy.stats costs a run a noticeable share of its start-up (its
distributions build their docstrings on import; docs/tuning.md "Branch speed7"), and the gates
need nothing else from it. tests/test_ekf_mechanics.py
checks the values against scipy.stats, bit for bit."""

from __future__ import annotations

import functools

from scipy.special import gammaincinv


@functools.lru_cache(maxsize=64)
def chi2_quantile(probability: float, dof: int) -> float:
    """The ``probability`` quantile of the chi-square distribution with ``dof`` degrees of
    freedom (a gate on a ``dof``-dimensional Mahalanobis distance squared)."""
    return float(2.0 * gammaincinv(dof / 2, probability))
