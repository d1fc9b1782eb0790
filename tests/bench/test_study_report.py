"""bench.study_report's pure parts on hand-made runs: learning-curve means, stage times."""

from __future__ import annotations

import sys
from pathlib import Path

# bench/ is scripts beside the packages, not an installed package
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.study_report import curve_table, stage_times  # noqa: E402


def _run(run_id: int, seed: int, horizon: int | None, curve: list[list[float]]) -> dict[str, object]:
    return {
        "id": run_id,
        "seed": seed,
        "task": "roundabout",
        "quality": "medium",
        "label": "HiGoC",
        "algo": "higoc",
        "horizon": horizon,
        "curve": {"curve/normalized_score": curve},
        "config": {"policy": {"steps": 4}},
    }


def test_curve_means_count_a_shared_policy_once_per_seed() -> None:
    runs = [
        _run(1, 0, 1, [[2, 10.0], [4, 20.0]]),
        _run(2, 0, 3, [[2, 10.0], [4, 20.0]]),
        _run(3, 1, 1, [[2, 30.0], [4, 40.0]]),
    ]
    table = curve_table(runs)
    assert table == {
        "roundabout medium HiGoC": {
            2: (20.0, table["roundabout medium HiGoC"][2][1], 2),
            4: (30.0, table["roundabout medium HiGoC"][4][1], 2),
        }
    }
    assert abs(table["roundabout medium HiGoC"][2][1] - 14.142) < 1e-3  # std over the two seeds


def test_stage_times_from_a_serve_log(tmp_path: Path) -> None:
    log = tmp_path / "serve.log"
    log.write_text(
        "2026-12-15 08:21:23,778 INFO higoc.dispatcher: built dataset abc in 89.2 s for run(s) 1,2\n"
        "2026-12-15 08:24:12,260 INFO higoc.dispatcher: built policy def in 161.4 s for run(s) 1\n"
        "2026-12-15 08:24:20,516 INFO higoc.dispatcher: built policy fed in 165.6 s for run(s) 2\n"
        "2026-12-15 08:25:13,345 INFO higoc.dispatcher: run 2 (attempt 1/3) claimed\n"
    )
    times = stage_times(log, [_run(1, 0, 1, []), _run(2, 1, 3, [])])
    assert times["dataset (roundabout)"]["n"] == 1
    pol = times["policy higoc 4 steps (roundabout)"]
    assert pol["n"] == 2 and pol["min"] == 161.4 and pol["max"] == 165.6 and abs(pol["mean"] - 163.5) < 1e-9
