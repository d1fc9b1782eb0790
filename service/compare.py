"""Comparisons between cells of a sweep that a reader can trust: the paired per-seed
difference of two variants with a hierarchical bootstrap interval, and the standard error of
a cell over its episodes. Pure functions of per-episode scores; no database, no torch.

A seed's score is the mean of its episodes. Two variants are paired by seed (same data, same
initial weights, same evaluation episodes), so the difference is taken seed by seed. The
interval resamples seeds with replacement and, within each drawn seed, its episodes with
replacement (the two levels of noise of an offline-RL result: training and evaluation).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

Episodes = Mapping[int, Sequence[float]]  # seed -> that seed's per-episode scores


@dataclass(frozen=True)
class PairedDifference:
    """mean over common seeds of (a - b), its 95 % bootstrap interval and P(a > b) per seed."""

    mean: float
    low: float
    high: float
    seeds: int
    per_seed: tuple[float, ...]
    prob_improvement: float  # share of common seeds where a's mean beats b's

    @property
    def verdict(self) -> str:
        """'holds' when the interval lies above 0, 'does not hold' below, else 'cannot tell'."""
        if self.low > 0:
            return "holds"
        if self.high < 0:
            return "does not hold"
        return "cannot tell"


def paired_difference(a: Episodes, b: Episodes, reps: int = 10_000, seed: int = 0,
                      level: float = 0.95) -> PairedDifference:
    """a - b over the seeds both have; raises ValueError when they share none."""
    common = sorted(set(a) & set(b))
    if not common:
        raise ValueError("a and b: no seed in common to pair")
    for name, cell in (("a", a), ("b", b)):
        empty = [s for s in common if len(cell[s]) == 0]
        if empty:
            raise ValueError(f"{name}: seeds {empty} have no episodes")
    rng = np.random.default_rng(seed)
    ea = [np.asarray(a[s], dtype=np.float64) for s in common]
    eb = [np.asarray(b[s], dtype=np.float64) for s in common]
    per_seed = np.array([x.mean() - y.mean() for x, y in zip(ea, eb, strict=True)])
    n = len(common)
    draws = np.empty(reps)
    for r in range(reps):
        idx = rng.integers(0, n, size=n)
        total = 0.0
        for i in idx:
            xa, xb = ea[i], eb[i]
            total += xa[rng.integers(0, xa.size, size=xa.size)].mean() - xb[rng.integers(0, xb.size, size=xb.size)].mean()
        draws[r] = total / n
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(draws, [tail, 1.0 - tail])
    return PairedDifference(
        mean=float(per_seed.mean()), low=float(low), high=float(high), seeds=n,
        per_seed=tuple(float(d) for d in per_seed), prob_improvement=float(np.mean(per_seed > 0)),
    )


def episode_standard_error(cell: Episodes) -> float:
    """Standard error of a cell's mean over seeds that comes from its evaluation episodes alone:
    sqrt(sum_s var_s / n_s) / S, var_s the sample variance of seed s's episodes."""
    seeds = [np.asarray(v, dtype=np.float64) for v in cell.values() if len(v) > 0]
    if not seeds:
        raise ValueError("cell: no episodes")
    var = sum((x.var(ddof=1) if x.size > 1 else 0.0) / x.size for x in seeds)
    return math.sqrt(var) / len(seeds)
