"""Request and response schemas of the REST API (separate from the store's models)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from higoc.config import FREE_TEXT_PATTERN, check_free_text
from service.status import RunStatus

ArtifactKind = Literal["dataset", "goal_model", "policy", "evaluation"]
Scalar = str | int | float | bool | None
AxisValue = Scalar | dict[str, Any] | list[Scalar | dict[str, Any]]


# A config nests 3 levels (a grid entry's group value 4); anything far deeper is refused before
# pydantic's serializer or copy.deepcopy meet their recursion limits.
MAX_NESTING = 16


def check_plain_json(value: Any, max_depth: int = MAX_NESTING) -> None:
    """Raise ValueError when ``value`` holds more than ``max_depth`` levels of objects or arrays, or a
    string in it (a key or a value) holds a lone UTF-16 surrogate, which JSON can carry as
    an escape but UTF-8 cannot encode. Iterative, so any depth is safe to inspect."""
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, str):
            _check_text(v)
        elif isinstance(v, dict | list):
            if depth >= max_depth:
                raise ValueError(f"nests more than {max_depth} levels of objects and arrays")
            items = v.items() if isinstance(v, dict) else enumerate(v)
            for k, item in items:
                if isinstance(k, str):
                    _check_text(k)
                stack.append((item, depth + 1))


def _check_text(text: str) -> None:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("must not contain lone UTF-16 surrogates (\\ud800-\\udfff)") from None


PRIORITY_MIN, PRIORITY_MAX = -1000, 1000  # a sweep's priority (the queue's claim order)


class SweepRequest(BaseModel):
    """A sweep: ``base`` config fields, and a grid (axis -> value or values, or a list of such
    mappings whose union is taken). Dotted axes override inside a group: ``policy.steps``."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(
        min_length=1,
        max_length=200,
        description="free text without control characters (as a config's label)",
        json_schema_extra={"pattern": FREE_TEXT_PATTERN},
    )
    base: dict[str, Any] = Field(default_factory=dict)
    grid: dict[str, AxisValue] | list[dict[str, AxisValue]] = Field(default_factory=dict)
    priority: int = Field(
        default=0,
        ge=PRIORITY_MIN,
        le=PRIORITY_MAX,
        description="claim order: the queue runs a higher priority's runs first, then the oldest; "
        "not part of the request an Idempotency-Key stands for (PATCH /sweeps/{id} changes it)",
    )

    @field_validator("name", "base", "grid", mode="before")
    @classmethod
    def _plain_json(cls, value: Any) -> Any:
        check_plain_json(value)
        return value

    @field_validator("name")
    @classmethod
    def _plain_name(cls, name: str) -> str:
        return check_free_text(name)


class SweepCreated(BaseModel):
    id: int
    run_ids: list[int]
    runs: int


class StatusCounts(BaseModel):
    queued: int
    running: int
    succeeded: int
    failed: int
    cancelled: int


class SweepBrief(BaseModel):
    id: int
    name: str
    created_at: datetime
    priority: int
    runs: int
    counts: StatusCounts


class SweepDetail(SweepBrief):
    idempotency_key: str | None
    request: dict[str, Any]


class SweepPage(BaseModel):
    items: list[SweepBrief]
    total: int
    limit: int
    offset: int


class ProgressOut(BaseModel):
    """The stage a running run is building, from the progress file it writes beside its artifact
    (higoc.artifacts.progress_path, every 10 s while a loop trains)."""

    stage: str = Field(
        description="the stage at work: behaviour (the SAC run behind the data) | dataset | goal_model | policy | evaluation"
    )
    key: str = Field(description="the stage's artifact key")
    loop: int = Field(description="which of the stage's training loops runs (1: the first)")
    step: int = Field(description="steps done in this loop")
    steps: int = Field(description="the loop's steps in all")
    fraction: float = Field(description="step / steps")
    steps_per_s: float | None = Field(description="this attempt's rate; null before it has one")
    eta_s: float | None = Field(description="estimated seconds left in this loop at that rate")
    resumed_at: list[int] | None = Field(description="[loop index, step] of the checkpoint this attempt resumed from")
    updated: datetime = Field(description="when the stage last wrote its progress")
    age_s: float = Field(description="seconds since then; a file older than 300 s is not reported")


class RunBrief(BaseModel):
    id: int
    sweep_id: int | None
    status: RunStatus
    attempts: int
    max_attempts: int
    config_hash: str
    group_key: str
    cancel_requested: bool
    error: str | None = Field(description="every attempt's error, tracebacks included, without colour codes")
    cause: str | None = Field(description="why the last attempt failed: its exception's line, e.g. 'ValueError: ...'")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    task: str
    quality: str
    algo: str
    label: str
    horizon: int | None
    goal_period: int | None
    goal_noise_prob: float | None
    beta: float | None
    prior_weight: float | None
    goal_model: str | None
    preset: str
    seed: int
    normalized_score: float | None = Field(description="the result's NS; null without a result")
    collision_rate: float | None = Field(description="share of episodes with a crash, leaving the road included")
    off_road_rate: float | None = Field(
        description="share of episodes that left the road (a part of collision_rate); null for results recorded "
        "before evaluations told it apart"
    )
    success_rate: float | None
    progress: ProgressOut | None = Field(description="the stage at work while the run runs; null otherwise")


class RunPage(BaseModel):
    items: list[RunBrief]
    total: int
    limit: int
    offset: int


class ResultOut(BaseModel):
    normalized_score: float
    mean_return: float
    collision_rate: float = Field(description="share of episodes with a crash, leaving the road included")
    off_road_rate: float | None = Field(description="share of episodes that left the road (a part of collision_rate)")
    success_rate: float
    episodes: int
    returns: list[float]
    outcomes: list[Literal["crash", "off_road", "success", "time_up"]] | None = Field(
        description="how each episode ended: off_road, crash (another collision), success or time_up (neither); "
        "null where the result lacks the per-episode lists"
    )
    extra: dict[str, Any]
    created_at: datetime


class ArtifactRef(BaseModel):
    kind: str
    key: str
    built_by_run_id: int | None
    reused: bool = Field(description="built by another run and reused by this one")


class RunDetail(RunBrief):
    config: dict[str, Any]
    lease_owner: str | None
    lease_expires_at: datetime | None
    run_after: datetime
    result: ResultOut | None
    curve: dict[str, list[tuple[int, float]]] = Field(
        description="learning curves: metric name -> [[step, value], ...]"
    )
    artifacts: list[ArtifactRef]


class CancelOut(BaseModel):
    id: int
    status: RunStatus
    cancel_requested: bool


class RetryOut(BaseModel):
    sweep_id: int
    requeued: list[int]


class SweepPatch(BaseModel):
    """What of a sweep may change after it is submitted: its priority."""

    model_config = ConfigDict(extra="forbid")

    priority: int = Field(
        ge=PRIORITY_MIN, le=PRIORITY_MAX, description="claim order: higher first (the sweep's queued runs move)"
    )


class SweepPatched(BaseModel):
    sweep_id: int
    priority: int
    queued: int = Field(description="its queued runs, which now claim at this priority")


class SweepCancelOut(BaseModel):
    sweep_id: int
    cancelled: list[int] = Field(description="queued runs, cancelled at once")
    flagged: list[int] = Field(description="running runs, flagged for their dispatcher to stop")


class CellOut(BaseModel):
    mean: float
    std: float | None = Field(description="sample std (ddof=1); null when n = 1")
    n: int


class ReferenceOut(BaseModel):
    """One dataset's normalized-score references (higoc's DatasetMeta.references)."""

    task: str
    quality: str
    behaviour_source: str = Field(description="where the data's behaviour came from: scripted | sac | diverse | play")
    random_return: float = Field(description="R_random: the mean return of the random policy")
    random: str = Field(description="which random policy")
    expert_return: float = Field(description="R_expert: the mean return of the task's expert, NS 100")
    expert: str = Field(description="which expert")
    reference_episodes: int = Field(description="episodes of each reference policy")
    behaviour_return: float | None = Field(description="the data's own policy's mean return")
    behaviour_ns: float | None = Field(description="the data's own policy's NS on this scale")
    runs: int = Field(description="results of the table computed against these references")
    relative_to: Literal["expert"] = Field(
        description="NS is relative to the expert on every dataset, medium included, not to the data's own policy"
    )


class TableOut(BaseModel):
    metric: str
    rows: list[str]
    cols: list[str]
    row_values: list[list[Scalar]]
    col_values: list[list[Scalar]]
    cells: list[list[CellOut | None]]
    std: str
    interval: Literal["std", "ci"] = "std"
    intervals: list[list[tuple[float, float] | None]] | None = Field(
        None,
        description="with interval=ci: [low, high], the 95 % percentile bootstrap interval of "
        "each cell's mean over seeds (null for n = 1 and for missing cells)",
    )
    references: list[ReferenceOut] = Field(
        default_factory=list,
        description="metric normalized_score: the random and expert returns each dataset's NS is relative to",
    )
    references_missing: int = Field(0, description="results whose references were not recorded")
    references_note: str | None = Field(None, description="what NS is relative to, in words (normalized_score)")
    where: list[str] = Field(default_factory=list, description="the filters the runs passed (field=value)")


class CurveGroup(BaseModel):
    key: list[Scalar]
    label: str
    runs: int
    seeds: int = Field(description="distinct seeds among the group's runs: the n of its legend")
    steps: list[int]
    mean: list[float]
    std: list[float | None] = Field(description="sample std over seeds (ddof=1) at each step; null when n = 1")
    n: list[int]


class CurvesOut(BaseModel):
    metric: str | None = Field(description="the curve shown; null when the sweep logged none")
    group_by: list[str]
    names: list[str] = Field(description="every curve the sweep's runs logged")
    groups: list[CurveGroup]
    where: list[str] = Field(description="the filters the runs passed (field=value)")
    note: str | None = Field(None, description="how the steps of this metric are placed (eval/*: see service.analysis)")


class IqmOut(BaseModel):
    value: str
    iqm: float = Field(description="interquartile mean over the side's runs (rliable)")
    low: float | None = Field(description="stratified bootstrap interval; null with one run per stratum")
    high: float | None
    runs: int
    strata: int = Field(description="cells (runs that differ only by seed) resampled within")
    mean: float


class SeedDifference(BaseModel):
    seed: int
    difference: float


class DifferenceOut(BaseModel):
    mean: float = Field(description="mean over common seeds of a - b")
    low: float
    high: float
    seeds: int
    per_seed: list[SeedDifference]
    prob_improvement: float = Field(description="share of common seeds where a beats b")
    verdict: str = Field(
        description="'holds' (interval above 0), 'does not hold' (below), 'cannot tell'; with fewer than "
        "min_seeds paired seeds no call: 'n = 2: too few seeds to call'"
    )
    min_seeds: int = Field(description="the fewest paired seeds a verdict is called from (service.compare)")
    cells: int = Field(description="pairs of cells (otherwise equal configs) the per-seed differences average over")
    labels: list[str] = Field(description="the labels of the paired cells (more than one only with pool)")
    differs_with: list[str] = Field(
        description="config fields with one value on each side, different between them: they change with field "
        "(a label's own settings), so the difference is theirs too"
    )


class CompareOut(BaseModel):
    field: str
    where: list[str] = Field(description="the filters the runs passed (field=value)")
    pool: bool = Field(description="pairs across labels and algos allowed")
    metric: str
    level: float
    reps: int
    a: IqmOut
    b: IqmOut
    difference: DifferenceOut


class IqmPage(BaseModel):
    field: str
    where: list[str] = Field(description="the filters the runs passed (field=value)")
    metric: str
    level: float
    reps: int
    items: list[IqmOut]


class ArtifactOut(BaseModel):
    id: int
    kind: str
    key: str
    path: str
    size_bytes: int
    built_by_run_id: int | None
    created_at: datetime
    used_by: list[int]


class MediaOut(BaseModel):
    name: str = Field(description="episode-<k>.gif|mp4 (higoc render), value-map.*, subgoals.* (higoc plot)")
    media_type: str
    size_bytes: int
    url: str = Field(description="where the file is served (GET)")


class MediaPage(BaseModel):
    items: list[MediaOut]
    evaluation_key: str | None = Field(description="the run's evaluation artifact, whose media folder is listed")
    how: str = Field(description="how pictures are made: on request, from the CLI")


class ArtifactPage(BaseModel):
    items: list[ArtifactOut]
    total: int
    limit: int
    offset: int


class LeaseOut(BaseModel):
    run_id: int
    sweep_id: int | None
    owner: str | None
    expires_at: datetime | None
    attempts: int
    cancel_requested: bool


class QueueOut(BaseModel):
    counts: StatusCounts
    oldest_queued_age_s: float | None
    oldest_queued_run_id: int | None
    leases_held: int
    leases: list[LeaseOut] = Field(description="running runs' leases, soonest expiry first (100 at most)")


class Health(BaseModel):
    status: Literal["ok"]
    database: str
    revision: str | None
