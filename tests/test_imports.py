"""What importing a layer loads, each in a fresh interpreter: the API process starts without
torch or Ray, and the config schema without torch (import-linter checks the static imports;
these check what actually ends up in sys.modules)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _loaded_after(statement: str, prefixes: tuple[str, ...]) -> list[str]:
    code = (
        f"import sys, json\n{statement}\n"
        f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {list(prefixes)!r}"
        f" or m.startswith({prefixes!r}))))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, capture_output=True, text=True)
    loaded: list[str] = json.loads(out.stdout.strip().splitlines()[-1])
    return loaded


@pytest.mark.parametrize(
    "statement", ["import service.app", "import service.sweeps", "import higoc.config", "import higoc.artifacts"]
)
def test_the_api_and_the_config_load_neither_torch_nor_ray(statement: str) -> None:
    assert _loaded_after(statement, ("torch", "ray")) == []


def test_the_science_runs_without_loading_the_speed_code() -> None:
    statement = (
        "import higoc.algos.cql, higoc.algos.goal_models, higoc.algos.iris, higoc.algos.bc, "
        "higoc.planning.planner, higoc.planning.agents, higoc.data.sampler, higoc.envs.evaluation"
    )
    assert _loaded_after(statement, ("higoc.kernels",)) == []
    # and the pipeline, which builds the learners and planners, is where it plugs in
    assert "higoc.kernels" in _loaded_after("import higoc.pipeline", ("higoc.kernels",))


def test_the_task_interface_loads_no_simulator() -> None:
    # make_task imports a task's simulator when it builds one (higoc.envs.scenes, gymnasium)
    statement = (
        "import higoc.envs.tasks, higoc.envs.driving, higoc.envs.mazes, higoc.envs.behaviour, "
        "higoc.envs.undirected, higoc.envs.evaluation, higoc.data.datasets, higoc.envs.antmaze, "
        "higoc.envs.ant, higoc.envs.antmaze_data"
    )
    assert (
        _loaded_after(statement, ("highway_env", "gymnasium", "gymnasium_robotics", "mujoco", "higoc.envs.scenes"))
        == []
    )
