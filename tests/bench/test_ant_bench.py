"""bench.ant_bench: the hours docs/antmaze.md gives for the ant's SAC run and for D4RL-sized
datasets follow from the measured rates and the example config's budget."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# bench/ is scripts beside the packages, not an installed package
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench import ant_bench  # noqa: E402


def test_the_estimates_are_the_configs_budget_over_the_measured_rates() -> None:
    res = {
        "tasks": {"ant-goal": {"task_steps_per_s": 1000.0, "task_steps_per_cpu_s": 2000.0}},
        "actor_forward": {"per_s": 4000.0, "per_cpu_s": 8000.0},
        "collect": {"steps_per_s": 500.0, "steps_per_cpu_s": 1000.0},
        "sac": {"steps_per_s": 25.0, "steps_per_cpu_s": 50.0},
    }
    wall = ant_bench.estimates(res, "steps_per_s")
    # examples/behaviour/ant-goal-sac.json: 1M env steps, 10,000 of them warm-up, a checkpoint of
    # 100 episodes (at most 300 steps) every 20,000
    assert wall["sac_run_hours"] == pytest.approx((10_000 / 1000 + 990_000 / 25) / 3600)
    assert wall["sac_checkpoint_evals_hours_at_most"] == pytest.approx(51 * 100 * 300 * (1 / 1000 + 1 / 4000) / 3600)
    assert wall["d4rl_dataset_hours"] == pytest.approx(1_000_000 / 500 / 3600)
    assert wall["table3_datasets_hours"] == pytest.approx(6 * wall["d4rl_dataset_hours"])
    cpu = ant_bench.estimates(res, "steps_per_cpu_s")
    assert cpu["sac_run_hours"] == pytest.approx(wall["sac_run_hours"] / 2)
    assert cpu["d4rl_dataset_hours"] == pytest.approx(wall["d4rl_dataset_hours"] / 2)


def test_the_machine_is_named() -> None:
    m = ant_bench.machine()
    assert m["cpu"] and m["cores"] >= 1 and m["load_avg_1min"] >= 0
