"""What a dataset covers: the spread of its actions among nearby states, and the positions it
visits. Read by `higoc data inspect` beside the dataset's header; numpy only, no torch.

- Action spread: for each of a sample of states, the standard deviation of the actions taken
  in its k nearest neighbours (Euclidean, the state itself left out), per action dimension,
  averaged over the states (and, for one figure, over the dimensions). Distances are taken in
  the observations as the task scales them, the space a learner sees (driving: highway-env's
  feature ranges to [-1, 1]; mazes: maze cells); z-scoring each dimension (``standardise``)
  would weigh a maze's goal, which moves only by its +-0.25 cell reset noise, as much as the
  point's position. A behaviour with one action per observed state gives nearly 0; uniform
  random actions in [-1, 1] give about 1/sqrt(3) = 0.577 (RANDOM_ACTION_SPREAD; the std of k
  draws, a little less). It says how much a learner can read from the data about other
  actions than the behaviour's in the same state: near 0, behaviour cloning is the whole
  story. A scripted controller that reads what the observation does not hold (the driving
  expert's gap check reads the other cars' routes) is not one action per *observed* state.
- State coverage: the cells of a square grid over the agent's position that the data visits
  (the ego's x, y in driving, the point's x, y in a maze). An occupied-cell count is
  cheap, does not grow with repeated visits of the same place (a mean nearest-neighbour
  distance shrinks with the dataset's size even when it covers nothing new), and reads as
  an area; in a maze it is also a share of the maze's free area (`position_coverage`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RANDOM_ACTION_SPREAD = 1.0 / np.sqrt(3.0)  # std of uniform actions in [-1, 1]

# Where the agent's position sits in a task's flat observation (higoc.envs.tasks): driving, the
# ego's row (the first) holds x, y normalised by 100 m in columns 1 and 2; a maze's point has
# x, y in maze units (1 = one cell) in columns 0 and 1.
# An antmaze's ant has x, y in metres in columns 0 and 1, a maze cell 4 m (higoc.envs.antmaze):
# read in maze cells, as a PointMaze's.
_POSITION: dict[str, tuple[slice, float]] = {
    "driving": (slice(1, 3), 100.0),
    "maze": (slice(0, 2), 1.0),
    "antmaze": (slice(0, 2), 0.25),
}
# grid cell side: half a lane in driving (lanes are 4 m wide), a quarter cell in a maze (16 per
# cell, aligned with the cells: a maze's cell edges lie on multiples of 0.5)
CELL_SIZE: dict[str, float] = {"driving": 2.0, "maze": 0.25, "antmaze": 0.25}
POSITION_UNIT: dict[str, str] = {"driving": "m", "maze": "maze cells", "antmaze": "maze cells"}


def action_spread(
    observations: np.ndarray,
    actions: np.ndarray,
    rng: np.random.Generator,
    k: int = 10,
    samples: int = 1000,
    standardise: bool = False,
    chunk: int = 128,
) -> np.ndarray:
    """(act_dim,) the mean over ``samples`` states (drawn without replacement) of the std of
    the actions of each state's ``k`` nearest neighbours, per action dimension (module
    docstring); ``.mean()`` is the one-figure spread.

    observations (T, obs_dim), actions (T, act_dim); needs T > k. ``standardise``: distances
    in z-scored observations (dimensions that never vary left out) instead of the task's
    scale. Exact neighbours, by brute force in chunks of ``chunk`` query states:
    O(samples * T * obs_dim).
    """
    obs = np.asarray(observations, dtype=np.float64)
    act = np.asarray(actions, dtype=np.float64)
    n = obs.shape[0]
    if act.shape[0] != n:
        raise ValueError(f"actions: {act.shape[0]} rows, observations {n}")
    if not 1 <= k < n:
        raise ValueError(f"k: need 1 <= k < the number of states ({n}), got {k}")
    z = obs
    if standardise:
        std = obs.std(axis=0)
        varies = std > 1e-8
        z = (obs[:, varies] - obs[:, varies].mean(axis=0)) / std[varies]  # (T, d)
    sq = np.sum(z * z, axis=1)  # (T,)
    queries = rng.choice(n, size=min(samples, n), replace=False)
    spreads = []
    for start in range(0, len(queries), chunk):
        q = queries[start : start + chunk]  # (c,)
        d2 = sq[q, None] + sq[None, :] - 2.0 * z[q] @ z.T  # (c, T)
        d2[np.arange(len(q)), q] = np.inf  # not its own neighbour
        nearest = np.argpartition(d2, k - 1, axis=1)[:, :k]  # (c, k)
        spreads.append(act[nearest].std(axis=1))  # (c, k, act_dim) -> (c, act_dim)
    return np.concatenate(spreads).mean(axis=0)


def positions(observations: np.ndarray, kind: str) -> np.ndarray:
    """The agent's position (T, 2) in POSITION_UNIT[kind] from a task's flat observations."""
    cols, scale = _POSITION[kind]
    return np.asarray(observations, dtype=np.float64)[:, cols] * scale


def occupied_cells(xy: np.ndarray, cell: float) -> int:
    """How many cells of a square grid of side ``cell`` (edges on multiples of it) the
    positions xy (T, 2) fall in."""
    idx = np.floor(np.asarray(xy, dtype=np.float64) / cell).astype(np.int64)  # (T, 2)
    return int(np.unique(idx, axis=0).shape[0])


@dataclass(frozen=True)
class PositionCoverage:
    cells: int  # occupied grid cells
    cell_size: float  # their side, in `unit`
    unit: str
    free_share: float | None  # cells / the free area's cells (mazes), else None

    @property
    def area(self) -> float:
        """The occupied cells' area, in unit^2."""
        return self.cells * self.cell_size**2


def position_coverage(observations: np.ndarray, kind: str, free_cells: int | None = None) -> PositionCoverage:
    """The grid cells over the agent's position that ``observations`` visit (task ``kind``:
    "driving", "maze" or "antmaze"). ``free_cells``: a maze's free (non-wall) cells, to give the share
    of its free area visited."""
    cell = CELL_SIZE[kind]
    n = occupied_cells(positions(observations, kind), cell)
    share = None
    if free_cells is not None:
        share = n / (free_cells * round(1.0 / cell) ** 2)
    return PositionCoverage(cells=n, cell_size=cell, unit=POSITION_UNIT[kind], free_share=share)
