"""bench.diagnose on a real (tiny) roundabout dataset: a BC policy and the behaviour policy."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# bench/ is scripts beside the packages, not an installed package
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench import diagnose  # noqa: E402
from higoc import pipeline  # noqa: E402
from higoc.config import ExperimentConfig  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("diag") / "ra.npz"
    cfg = ExperimentConfig(task="roundabout", quality="medium", preset="smoke")
    pipeline.build_dataset(cfg, path)
    return path


def test_diagnose_a_trained_policy_and_the_behaviour(dataset: Path) -> None:
    out = diagnose.main(["--dataset", str(dataset), "--algo", "bc", "--steps", "20", "--episodes", "2"])
    assert out["episodes"] == 2 and out["train_s"] > 0
    assert 0.0 <= out["collision_rate"] <= 1.0 and out["length"] >= 1
    assert 0.0 <= out["offroad_steps"] <= out["length"]
    beh = diagnose.main(["--dataset", str(dataset), "--behaviour", "expert", "--episodes", "2"])
    assert beh["what"] == "behaviour expert" and beh["mean_return"] > 0
