"""A statistical estimate of the violation inside the volume the verifier left unknown.

The formal metric brackets the violated share of the input box between the proven part
(violated leaves) and the part not proven safe (violated plus unknown leaves). On wide,
high-dimensional boxes the unknown part can dominate. This module samples it: points
drawn uniformly from the unknown leaves (each leaf chosen with probability proportional
to its volume) are run through the network, and the violated share of the unknown
volume is estimated with an exact (Clopper-Pearson) binomial confidence interval. The
estimate is

    violation ~= proven + unknown_share * p,        p = violating samples / samples

It is a stratified Monte Carlo figure, not a proof: it is reported beside the formal
bounds, never instead of them, and it always lies between them.
"""

from __future__ import annotations

import math

import numpy as np

from aquashield.core.index import Label
from aquashield.shield.bab import Estimate, Result
from aquashield.shield.network import Network
from aquashield.shield.spec import Spec


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p), summed in log space (pmf ratios, no overflow)."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    j = np.arange(k, dtype=np.float64)
    logs = n * math.log1p(-p) + np.concatenate(
        ([0.0], np.cumsum(np.log((n - j) / (j + 1)) + math.log(p / (1.0 - p)))))
    m = logs.max()
    return float(min(1.0, math.exp(m) * np.exp(logs - m).sum()))


def clopper_pearson(hits: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided binomial confidence interval for a proportion ``hits / n``."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= hits <= n:
        raise ValueError(f"hits {hits} must lie in 0..{n}")
    alpha = 1.0 - confidence

    def solve(f, target: float) -> float:  # f is decreasing in p on [0, 1]
        a, b = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (a + b)
            if f(mid) > target:
                a = mid
            else:
                b = mid
        return 0.5 * (a + b)

    # upper end: P(X <= hits) = alpha/2; lower end: the upper end of the complement's share
    low = 0.0 if hits == 0 else 1.0 - solve(lambda q: _binom_cdf(n - hits, n, q), alpha / 2)
    high = 1.0 if hits == n else solve(lambda p: _binom_cdf(hits, n, p), alpha / 2)
    return low, high


def estimate_violation(net: Network, spec: Spec, res: Result, samples: int = 20000, seed: int = 0,
                       confidence: float = 0.95, chunk: int = 8192) -> Estimate:
    """Samples the unknown leaves of ``res.tree``; see the module docstring."""
    if samples < 0:
        raise ValueError(f"samples {samples} must be >= 0")
    unknown_share = res.violation_upper - res.violation_lower
    los, his, weights = [], [], []
    for _, lo, hi, lab in res.tree.leaves():
        if lab is Label.UNKNOWN:
            w = hi - lo
            los.append(lo)
            his.append(hi)
            weights.append(float(np.prod(w[w > 0])) if (w > 0).any() else 0.0)
    total = sum(weights)
    if samples == 0 or not los or total <= 0.0 or unknown_share <= 0.0:
        v = res.violation_lower
        return Estimate(v, v, res.violation_upper if samples == 0 else v, confidence, 0, 0)
    rng = np.random.default_rng(seed)
    lo_all, hi_all = np.stack(los), np.stack(his)
    p = np.asarray(weights) / total
    hits = 0
    done = 0
    while done < samples:
        m = min(chunk, samples - done)
        leaf = rng.choice(len(p), size=m, p=p)
        lo, hi = lo_all[leaf], hi_all[leaf]
        x = lo + (hi - lo) * rng.random(lo.shape)
        hits += int(spec.is_counterexample(net.evaluate(x)).sum())
        done += m
    ql, qh = clopper_pearson(hits, samples, confidence)
    low, high = res.violation_lower, res.violation_upper
    value = low + unknown_share * hits / samples
    return Estimate(value, max(low, low + unknown_share * ql), min(high, low + unknown_share * qh), confidence,
                    samples, hits)
