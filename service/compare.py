"""Comparisons between cells of a sweep that a reader can trust: the paired per-seed
difference of two variants with a hierarchical bootstrap interval, and the standard error of
a cell over its episodes. Pure functions of per-episode scores; no database, no torch.

A seed's score is the mean of its episodes. Two variants are paired by seed (same data, same
initial weights, same evaluation episodes), so the difference is taken seed by seed. The
interval resamples seeds with replacement and, within each drawn seed, its episodes with
replacement (the two levels of noise of an offline-RL result: training and evaluation).

From run-level scores (one metric per run, what the store keeps): the same paired difference
over seeds, the interquartile mean with rliable's stratified bootstrap (Agarwal et al. 2021,
"Deep RL at the edge of the statistical precipice"), and a bootstrap interval of a cell's mean.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

Episodes = Mapping[int, Sequence[float]]  # seed -> that seed's per-episode scores

# The fewest paired seeds a comparison calls "holds" or "does not hold" from. Below it the
# interval is still given, but a percentile bootstrap over 2-4 seeds is little more than the
# range of the per-seed differences, and its coverage falls far short of its level (Agarwal
# et al. 2021, rliable: report intervals, and do not read a verdict off a handful of runs).
MIN_SEEDS_TO_CALL = 5


def too_few_seeds(seeds: int) -> str:
    """The verdict of a comparison over fewer than MIN_SEEDS_TO_CALL paired seeds."""
    return f"n = {seeds}: too few seeds to call"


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
        """'holds' when the interval lies above 0, 'does not hold' below, else 'cannot tell';
        with fewer than MIN_SEEDS_TO_CALL paired seeds, no call: "n = 2: too few seeds to call"."""
        if self.seeds < MIN_SEEDS_TO_CALL:
            return too_few_seeds(self.seeds)
        if self.low > 0:
            return "holds"
        if self.high < 0:
            return "does not hold"
        return "cannot tell"


def paired_difference(
    a: Episodes, b: Episodes, reps: int = 10_000, seed: int = 0, level: float = 0.95
) -> PairedDifference:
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
            total += (
                xa[rng.integers(0, xa.size, size=xa.size)].mean() - xb[rng.integers(0, xb.size, size=xb.size)].mean()
            )
        draws[r] = total / n
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(draws, [tail, 1.0 - tail])
    return PairedDifference(
        mean=float(per_seed.mean()),
        low=float(low),
        high=float(high),
        seeds=n,
        per_seed=tuple(float(d) for d in per_seed),
        prob_improvement=float(np.mean(per_seed > 0)),
    )


def episode_standard_error(cell: Episodes) -> float:
    """Standard error of a cell's mean over seeds that comes from its evaluation episodes alone:
    sqrt(sum_s var_s / n_s) / S, var_s the sample variance of seed s's episodes."""
    seeds = [np.asarray(v, dtype=np.float64) for v in cell.values() if len(v) > 0]
    if not seeds:
        raise ValueError("cell: no episodes")
    var = sum((x.var(ddof=1) if x.size > 1 else 0.0) / x.size for x in seeds)
    return math.sqrt(var) / len(seeds)


# -- run-level statistics (one score per run): what the API, the CLI and the dashboard give --


@dataclass(frozen=True)
class Interval:
    """A point estimate and its percentile bootstrap interval at ``level``."""

    point: float
    low: float | None  # None when there is nothing to resample (a single run)
    high: float | None
    n: int
    level: float


def _percentile(draws: np.ndarray, level: float) -> tuple[float, float]:
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(draws, [tail, 1.0 - tail])
    return float(low), float(high)


def paired_seed_difference(
    a: Mapping[int, float], b: Mapping[int, float], reps: int = 10_000, seed: int = 0, level: float = 0.95
) -> PairedDifference:
    """a - b over the seeds both have, from one score per seed and side (a run's metric):
    the mean of the per-seed differences, a percentile bootstrap interval that resamples
    seeds with replacement, and P(improvement) = share of seeds where a beats b. The same
    as ``paired_difference`` with one episode per seed, vectorised."""
    common = sorted(set(a) & set(b))
    if not common:
        raise ValueError("a and b: no seed in common to pair")
    per_seed = np.array([float(a[s]) - float(b[s]) for s in common])  # (seeds,)
    n = per_seed.size
    draws = _resampled_means(per_seed, reps, np.random.default_rng(seed))  # (reps,)
    low, high = _percentile(draws, level)
    return PairedDifference(
        mean=float(per_seed.mean()),
        low=low,
        high=high,
        seeds=n,
        per_seed=tuple(float(d) for d in per_seed),
        prob_improvement=float(np.mean(per_seed > 0)),
    )


def _trimmed_mean(x: np.ndarray) -> np.ndarray:
    """IQM along the last axis: drop int(n/4) from each end of the ordered values, as
    scipy.stats.trim_mean(x, 0.25) (rliable's IQM). A partition around the two cut ranks
    finds the middle values in linear time; their order inside does not matter to a mean."""
    n = x.shape[-1]
    k = int(0.25 * n)
    if k == 0:
        return np.asarray(x.mean(axis=-1))
    part = np.partition(x, [k, n - k - 1], axis=-1)
    return np.asarray(part[..., k : n - k].mean(axis=-1))


def iqm(scores: Sequence[float]) -> float:
    """Interquartile mean (Agarwal et al. 2021, rliable): the mean of the middle 50 % of the
    scores, int(n/4) dropped from each end of the sorted scores (all kept below 4)."""
    x = np.asarray(scores, dtype=np.float64)
    if x.size == 0:
        raise ValueError("scores: empty")
    return float(_trimmed_mean(x))


_DRAW_ELEMENTS = 1 << 21  # bootstrap values held at once (16 MiB of float64)


def _resampled_means(x: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``reps`` means of ``x`` resampled with replacement, (reps,), drawn in blocks of about
    ``_DRAW_ELEMENTS`` indices so memory stays bounded whatever reps x n (a 2,500-seed
    comparison at 100,000 reps held 4 GB at once). Each block but the last draws an even
    number of indices, so the generator's stream, and every draw, is that of one
    (reps, n) call."""
    n = x.size
    chunk = max(2, (_DRAW_ELEMENTS // n) & ~1)  # draws per block, even
    out = np.empty(reps)
    for start in range(0, reps, chunk):
        m = min(chunk, reps - start)
        out[start : start + m] = x[rng.integers(0, n, size=(m, n))].mean(axis=1)  # (m,)
    return out


def stratified_bootstrap_iqm(
    strata: Sequence[Sequence[float]], reps: int = 10_000, seed: int = 0, level: float = 0.95
) -> Interval:
    """IQM over all runs of all strata (tasks, or cells: runs that differ only by seed) with
    rliable's stratified bootstrap: each draw resamples the runs of every stratum with
    replacement, within that stratum, so each stratum keeps its size; the interval is the
    percentile interval of the draws' IQMs."""
    groups = [np.asarray(s, dtype=np.float64) for s in strata if len(s) > 0]
    if not groups:
        raise ValueError("strata: no scores")
    point = iqm(np.concatenate(groups).tolist())
    total = sum(g.size for g in groups)
    if all(g.size == 1 for g in groups):
        return Interval(point, None, None, total, level)
    rng = np.random.default_rng(seed)
    iqms = np.empty(reps)
    chunk = max(1, _DRAW_ELEMENTS // total)  # draws per block: memory stays bounded for big sweeps
    for start in range(0, reps, chunk):
        m = min(chunk, reps - start)
        draws = np.concatenate(
            [g[rng.integers(0, g.size, size=(m, g.size))] for g in groups], axis=1
        )  # (m, total runs): each stratum resampled within itself
        iqms[start : start + m] = _trimmed_mean(draws)
    low, high = _percentile(iqms, level)
    return Interval(point, low, high, total, level)


def bootstrap_mean(values: Sequence[float], reps: int = 2_000, seed: int = 0, level: float = 0.95) -> Interval:
    """The mean over seeds and its percentile bootstrap interval (seeds resampled with
    replacement); no interval for a single seed."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("values: empty")
    if x.size == 1:
        return Interval(float(x[0]), None, None, 1, level)
    draws = _resampled_means(x, reps, np.random.default_rng(seed))  # (reps,)
    low, high = _percentile(draws, level)
    return Interval(float(x.mean()), low, high, int(x.size), level)
