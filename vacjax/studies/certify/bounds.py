"""Exact binomial bounds on a failure probability and the zero-failure sample size.

With k failures among n independent instances, the one-sided Clopper–Pearson (1934) upper
bound at confidence 1 − β is the p_U that solves P(Bin(n, p_U) ≤ k) = β, i.e. the (1 − β)
quantile of Beta(k + 1, n − k) (1 when k = n): P(failure) ≤ p_U with confidence 1 − β. It is
the upper end of ``scipy.stats.binomtest(k, n, alternative="less").proportion_ci(1 − β)`` and of
the two-sided interval at confidence 1 − 2β. With k = 0 it is 1 − β^(1/n), so a certificate
"P(failure) ≤ ε with confidence 1 − β" needs at least n₀ = ⌈ln β / ln(1 − ε)⌉ failure-free
instances (2 995 for ε = 10⁻³, β = 0.05: the "rule of three", 3/ε, for β = 0.05).
"""

from __future__ import annotations

import math

import scipy.stats


def upper_bound(k: int, n: int, beta: float) -> float:
    """One-sided Clopper–Pearson upper bound on p at confidence 1 − β (k failures in n)."""
    if n <= 0:
        return 1.0
    if k >= n:
        return 1.0
    return float(scipy.stats.beta.ppf(1.0 - beta, k + 1, n - k))


def lower_bound(k: int, n: int, beta: float) -> float:
    """One-sided Clopper–Pearson lower bound on p at confidence 1 − β (0 when k = 0)."""
    if n <= 0 or k <= 0:
        return 0.0
    return float(scipy.stats.beta.ppf(beta, k, n - k + 1))


def zero_failure_n(epsilon: float, beta: float) -> int:
    """The least n with 1 − β^(1/n) ≤ ε: n ≥ ln β / ln(1 − ε)."""
    n = math.ceil(math.log(beta) / math.log1p(-epsilon))
    # guard the float rounding of the ratio at an exact integer
    while n > 1 and upper_bound(0, n - 1, beta) <= epsilon:
        n -= 1
    while upper_bound(0, n, beta) > epsilon:
        n += 1
    return n


def max_failures(n: int, epsilon: float, beta: float) -> int:
    """The most failures among n that still certify (−1: none would)."""
    k = -1
    while k + 1 <= n and upper_bound(k + 1, n, beta) <= epsilon:
        k += 1
    return k
