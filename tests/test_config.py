"""The experiment config's knobs of the relabelling, the critic's backup, the learning curve
and the BC baseline: each is validated, hashed into exactly the stage keys it changes, and
refused where it means nothing."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from higoc import config
from higoc.config import ExperimentConfig


def _cfg(**kw: Any) -> ExperimentConfig:
    return ExperimentConfig.model_validate({"task": "roundabout", "preset": "smoke", **kw})


@pytest.mark.parametrize("field,value", [("future_goal_prob", 1.0), ("crash_penalty", 2.0)])
def test_relabelling_fields_are_hashed_into_the_higoc_policy(field: str, value: float) -> None:
    base, changed = _cfg(algo="higoc"), _cfg(algo="higoc", **{field: value})
    assert getattr(base, field) == config.HIERARCHICAL_DEFAULTS[field]
    assert changed.policy_key() != base.policy_key()
    assert changed.evaluation_key() != base.evaluation_key()
    assert changed.dataset_key() == base.dataset_key() and changed.goal_model_key() == base.goal_model_key()
    for algo in ("cql", "iris", "bc", "iql"):
        with pytest.raises(ValidationError, match=f"means nothing for algo '{algo}'"):
            _cfg(algo=algo, **{field: value})


def test_perturb_scale_changes_the_policy_only_with_goal_noise() -> None:
    assert _cfg(perturb_scale=3.0).policy_key() != _cfg().policy_key()
    assert _cfg(goal_noise_prob=0.0, perturb_scale=3.0).policy_key() == _cfg(goal_noise_prob=0.0).policy_key()
    with pytest.raises(ValidationError, match="perturb_scale"):
        _cfg(perturb_scale=-1.0)
    with pytest.raises(ValidationError, match="future_goal_prob"):
        _cfg(future_goal_prob=1.5)


@pytest.mark.parametrize(
    "override",
    [
        {"backup_entropy": True},
        {"initial_temperature": 0.1},
        {"target_entropy": -4.0},
        {"cql_target_gap": 5.0},
        {"reward_scale": 4.0},
        {"reward_shift": 2.0},
        {"eval_every": 100},
        {"eval_episodes": 9},
    ],
)
@pytest.mark.parametrize("algo", ["higoc", "cql", "iris", "bc", "iql"])
def test_policy_settings_are_hashed_for_every_algo(algo: str, override: dict[str, Any]) -> None:
    assert _cfg(algo=algo, policy=override).policy_key() != _cfg(algo=algo).policy_key()


def test_defaults_of_the_backup_and_the_curve() -> None:
    pol = _cfg().policy
    assert pol is not None and pol.backup_entropy is False and pol.initial_temperature == 1.0
    assert pol.eval_every == 0
    with pytest.raises(ValidationError, match="initial_temperature"):
        _cfg(policy={"initial_temperature": 0.0})
    assert pol.target_entropy is None  # SAC's -act_dim
    with pytest.raises(ValidationError, match="target_entropy"):
        _cfg(policy={"target_entropy": 1000.0})
    # the standard and paper presets record learning curves
    for preset in ("standard", "paper", "cql-published"):
        std = ExperimentConfig(task="roundabout", preset=preset).policy
        assert std is not None and std.eval_every > 0


def test_a_learning_curve_makes_the_policy_read_the_goal_model() -> None:
    assert not _cfg(goal_noise_prob=0.0).policy_reads_goal_model
    curve = _cfg(goal_noise_prob=0.0, policy={"eval_every": 10})
    assert curve.policy_reads_goal_model
    # the planner behind the curve is the goal model's: another goal model, another curve
    assert curve.policy_key() != _cfg(goal_noise_prob=0.0, goal_model="vae", policy={"eval_every": 10}).policy_key()
    assert _cfg(algo="iris", policy={"eval_every": 10}).policy_reads_goal_model
    assert not _cfg(algo="cql", policy={"eval_every": 10}).policy_reads_goal_model
    # a curve point past the last step is never evaluated: no goal model to wait for
    late = _cfg(algo="iris", policy={"eval_every": 50, "steps": 40})
    assert not late.policy_reads_goal_model
    vae = {"algo": "iris", "goal_model": "vae"}
    assert late.policy_key() == _cfg(**vae, policy={"eval_every": 50, "steps": 40}).policy_key()
    assert (
        _cfg(algo="iris", policy={"eval_every": 40, "steps": 40}).policy_key()
        != _cfg(**vae, policy={"eval_every": 40, "steps": 40}).policy_key()
    )


def test_bc_has_no_goal_model_planner_or_hierarchical_knobs() -> None:
    bc = _cfg(algo="bc")
    assert bc.label == "bc" and bc.goal_model_key() is None and bc.horizon is None
    assert _cfg(algo="bc", planner={"population": 64}).evaluation_key() == bc.evaluation_key()
    with pytest.raises(ValidationError, match="means nothing for algo 'bc'"):
        _cfg(algo="bc", horizon=3)
    assert bc.policy_key() != _cfg(algo="cql").policy_key()


def test_iql_settings_are_the_iql_paper_s_per_task_kind_and_hashed_for_iql_only() -> None:
    for preset in ("smoke", "standard", "paper"):
        drive = ExperimentConfig(task="roundabout", preset=preset, algo="iql").policy
        maze = ExperimentConfig(task="pointmaze-large", preset=preset, algo="iql").policy
        assert drive is not None and (drive.iql_expectile, drive.iql_temperature) == (0.7, 3.0)  # locomotion
        assert maze is not None and (maze.iql_expectile, maze.iql_temperature) == (0.9, 10.0)  # antmaze
    iql = _cfg(algo="iql")
    assert iql.goal_model_key() is None and iql.horizon is None and iql.stage_inputs()["policy"] == ("dataset",)
    assert iql.policy_key() != _cfg(algo="cql").policy_key()
    for override in ({"iql_expectile": 0.9}, {"iql_temperature": 10.0}):
        assert _cfg(algo="iql", policy=override).policy_key() != iql.policy_key()
        for algo in ("higoc", "cql", "iris", "bc"):  # another algorithm's knob: its keys stay
            assert _cfg(algo=algo, policy=override).stage_keys() == _cfg(algo=algo).stage_keys()
    with pytest.raises(ValidationError, match="iql_expectile"):
        _cfg(algo="iql", policy={"iql_expectile": 1.0})
    with pytest.raises(ValidationError, match="iql_temperature"):
        _cfg(algo="iql", policy={"iql_temperature": -1.0})
    with pytest.raises(ValidationError, match="means nothing for algo 'iql'"):
        _cfg(algo="iql", goal_period=4)


@pytest.mark.parametrize(
    "stage,changed",
    [
        ("dataset", {"dataset", "goal_model", "policy", "evaluation"}),
        ("goal_model", {"goal_model", "policy", "evaluation"}),  # eta > 0: the policy reads it
        ("policy", {"policy", "evaluation"}),
        ("evaluation", {"evaluation"}),
    ],
)
def test_a_stage_version_bump_changes_that_stage_and_what_reads_it(
    stage: str, changed: set[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = _cfg()
    before = cfg.stage_keys()
    monkeypatch.setitem(config.STAGE_VERSIONS, stage, config.STAGE_VERSIONS[stage] + 1)
    after = cfg.stage_keys()
    assert {k for k in before if before[k] != after[k]} == changed


def test_a_task_version_rebuilds_that_task_s_artifacts_only(monkeypatch: pytest.MonkeyPatch) -> None:
    from higoc import config

    inter, rb = _cfg(task="intersection"), _cfg(task="roundabout")
    before = (inter.dataset_key(), inter.policy_key(), rb.dataset_key(), rb.policy_key())
    monkeypatch.setitem(config.TASK_VERSIONS, "intersection", config.TASK_VERSIONS["intersection"] + 1)
    after = (inter.dataset_key(), inter.policy_key(), rb.dataset_key(), rb.policy_key())
    assert after[0] != before[0] and after[1] != before[1]  # the intersection's chain rebuilds
    assert after[2:] == before[2:]  # the roundabout's artifacts stay valid
    monkeypatch.delitem(config.TASK_VERSIONS, "intersection")
    assert inter.dataset_key() not in (before[0], after[0])


def test_every_config_field_is_described() -> None:
    from higoc.config import GROUPS, ExperimentConfig

    for model in (ExperimentConfig, *GROUPS.values()):
        missing = [name for name, f in model.model_fields.items() if not f.description]
        assert not missing, f"{model.__name__}: {missing}"


def test_data_behaviour_is_checked_against_the_task_and_keys_only_new_sources() -> None:
    scripted = ExperimentConfig(task="roundabout", algo="cql")
    assert scripted.data is not None and scripted.data.behaviour == "scripted"
    explicit = ExperimentConfig(task="roundabout", algo="cql", data={"behaviour": "scripted"})
    assert explicit.stage_keys() == scripted.stage_keys()
    sac = ExperimentConfig(task="roundabout", algo="cql", data={"behaviour": "sac"})
    assert sac.dataset_key() != scripted.dataset_key() and sac.policy_key() != scripted.policy_key()
    replay = ExperimentConfig(task="roundabout", algo="cql", quality="medium-replay", data={"behaviour": "sac"})
    assert replay.dataset_key() != sac.dataset_key()
    diverse = ExperimentConfig(task="pointmaze-large", algo="cql", data={"behaviour": "diverse"})
    play = ExperimentConfig(task="pointmaze-large", algo="cql", data={"behaviour": "play"})
    assert diverse.dataset_key() != play.dataset_key()
    with pytest.raises(ValidationError, match=r"data.behaviour: 'sac' is not a behaviour of maze tasks"):
        ExperimentConfig(task="pointmaze-umaze", algo="cql", data={"behaviour": "sac"})
    with pytest.raises(ValidationError, match=r"data.behaviour: 'diverse' is not a behaviour of driving tasks"):
        ExperimentConfig(task="roundabout", algo="cql", data={"behaviour": "diverse"})
    with pytest.raises(ValidationError, match="medium-replay is the SAC replay buffer"):
        ExperimentConfig(task="roundabout", algo="cql", quality="medium-replay")


def test_the_sac_run_has_its_own_key_shared_by_the_qualities_and_hashed_into_the_dataset_key() -> None:
    def sac(quality: str = "expert", **data: Any) -> ExperimentConfig:
        return ExperimentConfig(task="roundabout", algo="cql", quality=quality, data={"behaviour": "sac", **data})

    base = sac()
    assert base.data is not None and base.data.sac is not None
    assert base.data.sac.env_steps == config.SAC_PRESETS["standard"]["env_steps"]  # completed from the preset
    run = base.behaviour_key()
    # one run behind every quality, dataset size and reference budget of the task
    for other in (sac("medium"), sac("medium-replay"), sac(episodes=7), sac(reference_episodes=3)):
        assert other.behaviour_key() == run
    # the checkpoint rules choose within a run: the dataset's key, not the run's
    ruled = sac(sac={"medium_band": 0.3})
    assert ruled.behaviour_key() == run and ruled.dataset_key() != base.dataset_key()
    # the run's own settings, its seed and the task make another run, and so another dataset
    for other in (sac(sac={"env_steps": 40_000}), sac(seed=1), sac(sac={"lr": 1e-3})):
        assert other.behaviour_key() != run and other.dataset_key() != base.dataset_key()
    intersection = ExperimentConfig(task="intersection", algo="cql", data={"behaviour": "sac"})
    assert intersection.behaviour_key() != run
    smoke = ExperimentConfig(task="roundabout", algo="cql", preset="smoke", data={"behaviour": "sac"})
    assert smoke.data is not None and smoke.data.sac is not None
    assert smoke.data.sac.env_steps == config.SAC_PRESETS["smoke"]["env_steps"]


@pytest.mark.parametrize("algo", ["higoc", "cql", "iris", "bc"])
def test_lagrange_and_reward_scaling_at_their_defaults_keep_every_key(algo: str) -> None:
    """The fields of CQL-Lagrange and reward scaling, given at their defaults, hash as before they
    existed; the dual's learning rate is hashed only where there is a dual variable to train."""
    base = _cfg(algo=algo)
    pol = base.policy
    assert pol is not None and pol.cql_target_gap is None and pol.cql_dual_lr is None
    assert (pol.reward_scale, pol.reward_shift) == (1.0, 0.0)
    explicit = _cfg(
        algo=algo, policy={"cql_target_gap": None, "cql_dual_lr": None, "reward_scale": 1, "reward_shift": 0}
    )
    assert explicit.stage_keys() == base.stage_keys()
    # with no target gap, its learning rate changes nothing
    assert _cfg(algo=algo, policy={"cql_dual_lr": 1e-2}).stage_keys() == base.stage_keys()
    lagrange = _cfg(algo=algo, policy={"cql_target_gap": 5.0})
    assert _cfg(algo=algo, policy={"cql_target_gap": 5.0, "cql_dual_lr": 1e-2}).policy_key() != lagrange.policy_key()
    assert lagrange.dataset_key() == base.dataset_key() and lagrange.goal_model_key() == base.goal_model_key()
    assert lagrange.evaluation_key() != base.evaluation_key()


@pytest.mark.parametrize("algo", ["higoc", "cql", "iris", "bc"])
def test_policy_fields_at_their_defaults_are_not_hashed(algo: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """What the policy key hashes at the defaults holds none of the fields added since policies
    were first trained (target_entropy, CQL-Lagrange, reward scaling): the same dict, so the same
    key, as before each existed, and the artifacts of earlier studies stay valid."""
    hashed: list[Any] = []
    real = config.stable_hash
    # the keys are computed in higoc.config.keys, which hashes with its own stable_hash
    monkeypatch.setattr(config.keys, "stable_hash", lambda value: hashed.append(value) or real(value))
    _cfg(algo=algo).policy_key()
    policy_fields = [v["policy"] for v in hashed if isinstance(v, dict) and v.get("stage") == "policy"]
    assert len(policy_fields) == 1
    assert not set(config.POLICY_FIELDS_KEYED_WHEN_SET) & set(policy_fields[0])


@pytest.mark.parametrize("task", sorted(config.TASKS))
@pytest.mark.parametrize("algo", ["higoc", "cql", "iris", "bc"])
def test_the_cql_published_preset_resolves_for_every_task(task: str, algo: str) -> None:
    cfg = ExperimentConfig(task=task, algo=algo, preset="cql-published")
    pol = cfg.policy
    assert pol is not None
    assert (pol.hidden_dim, pol.hidden_layers, pol.batch_size, pol.steps) == (256, 3, 256, 1_000_000)
    assert (pol.actor_lr, pol.critic_lr, pol.discount, pol.tau, pol.n_action_samples) == (1e-4, 3e-4, 0.99, 0.005, 10)
    if config.TASKS[task] == "maze":  # antmaze's: the Lagrange form, tau 5, success reward centred
        assert (pol.cql_alpha, pol.cql_target_gap, pol.reward_scale, pol.reward_shift) == (1.0, 5.0, 4.0, 2.0)
    elif config.TASKS[task] == "antmaze":  # the same on D4RL's own 0/1 reward: (r - 0.5) * 4
        assert (pol.cql_alpha, pol.cql_target_gap, pol.reward_scale, pol.reward_shift) == (1.0, 5.0, 4.0, -2.0)
    else:  # gym-mujoco's: a fixed weight, the env reward
        assert (pol.cql_alpha, pol.cql_target_gap, pol.reward_scale, pol.reward_shift) == (10.0, None, 1.0, 0.0)
    # the paper preset: the same settings at the HiGoC paper's budget (500K driving, 1M mazes)
    paper = ExperimentConfig(task=task, algo=algo, preset="paper")
    assert paper.policy is not None
    assert paper.policy.steps == (500_000 if config.TASKS[task] == "driving" else 1_000_000)
    assert paper.policy.model_dump(exclude={"steps"}) == pol.model_dump(exclude={"steps"})
    assert paper.data == cfg.data and paper.planner == cfg.planner and paper.evaluation == cfg.evaluation


def test_low_level_at_its_default_keeps_every_key_and_iql_moves_higoc_s_policy_and_evaluation_only() -> None:
    """HiGoC's low-level learner: "cql" (the default, given or not) hashes as before the field
    existed; "iql" trains another policy and brings IQL's two knobs into its key (as algo iql's,
    at the same per-task-kind defaults); other algos refuse it."""
    from higoc.registry import ALGORITHM_SETTINGS, LOW_LEVEL_SETTINGS

    base = _cfg(algo="higoc")
    assert base.policy is not None and base.policy.low_level == "cql"
    assert _cfg(algo="higoc", policy={"low_level": "cql"}).stage_keys() == base.stage_keys()
    assert set(LOW_LEVEL_SETTINGS["iql"]) <= set(ALGORITHM_SETTINGS) and LOW_LEVEL_SETTINGS["cql"] == ()
    knobs = {"iql_expectile": 0.8, "iql_temperature": 5.0}
    for name, value in knobs.items():  # IQL's knobs mean nothing to the CQL low level
        assert _cfg(algo="higoc", policy={name: value}).stage_keys() == base.stage_keys(), name
    iql = _cfg(algo="higoc", policy={"low_level": "iql"})
    assert iql.dataset_key() == base.dataset_key() and iql.goal_model_key() == base.goal_model_key()
    assert iql.policy_key() != base.policy_key() and iql.evaluation_key() != base.evaluation_key()
    for name, value in knobs.items():
        moved = _cfg(algo="higoc", policy={"low_level": "iql", name: value})
        assert moved.policy_key() != iql.policy_key() and moved.goal_model_key() == iql.goal_model_key(), name
    # HiGoC-IQL is not flat IQL: another algorithm, another policy
    assert iql.policy_key() != _cfg(algo="iql").policy_key()
    maze = ExperimentConfig(task="pointmaze-umaze", preset="standard", algo="higoc", policy={"low_level": "iql"})
    assert maze.policy is not None and (maze.policy.iql_expectile, maze.policy.iql_temperature) == (0.9, 10.0)
    for algo in ("cql", "iris", "bc", "iql"):
        assert _cfg(algo=algo, policy={"low_level": "cql"}).stage_keys() == _cfg(algo=algo).stage_keys()
        with pytest.raises(ValidationError, match=rf"policy.low_level: 'iql' .*algo '{algo}' \(algo higoc only\)"):
            _cfg(algo=algo, policy={"low_level": "iql"})
    with pytest.raises(ValidationError, match="low_level"):
        _cfg(algo="higoc", policy={"low_level": "bc"})


def test_iris_value_at_its_default_keeps_every_key_and_bcq_moves_the_policy_and_evaluation_only() -> None:
    """IRIS's task value: "cql" (the default, given or not) hashes as before the field existed;
    "bcq" trains another policy (its knobs hashed then and only then); other algos refuse it."""
    base = _cfg(algo="iris")
    assert base.policy is not None and base.policy.iris_value == "cql"
    assert _cfg(algo="iris", policy={"iris_value": "cql"}).stage_keys() == base.stage_keys()
    other = {"bcq_lr": 3e-4, "bcq_perturbation": 0.1, "bcq_lambda": 1.0, "bcq_samples": 20}
    assert set(other) == set(config.BCQ_SETTINGS)
    # the BCQ knobs mean nothing without the BCQ value
    for name, value in other.items():
        assert _cfg(algo="iris", policy={name: value}).stage_keys() == base.stage_keys(), name
    bcq = _cfg(algo="iris", policy={"iris_value": "bcq"})
    assert bcq.dataset_key() == base.dataset_key() and bcq.goal_model_key() == base.goal_model_key()
    assert bcq.policy_key() != base.policy_key() and bcq.evaluation_key() != base.evaluation_key()
    for name, value in other.items():
        assert _cfg(algo="iris", policy={"iris_value": "bcq", name: value}).policy_key() != bcq.policy_key(), name
    for algo in ("higoc", "cql", "bc", "iql"):
        assert _cfg(algo=algo, policy={"iris_value": "cql"}).stage_keys() == _cfg(algo=algo).stage_keys()
        # a BCQ knob is IRIS-BCQ's alone: another algorithm's keys stay
        assert _cfg(algo=algo, policy={"bcq_perturbation": 0.1}).stage_keys() == _cfg(algo=algo).stage_keys()
        with pytest.raises(ValidationError, match=rf"policy.iris_value: 'bcq' .*algo '{algo}' \(algo iris only\)"):
            _cfg(algo=algo, policy={"iris_value": "bcq"})
    with pytest.raises(ValidationError, match="iris_value"):
        _cfg(algo="iris", policy={"iris_value": "iql"})
    with pytest.raises(ValidationError, match="bcq_lambda"):
        _cfg(algo="iris", policy={"iris_value": "bcq", "bcq_lambda": 1.5})


# -- planner.terminal_value: HiGoC's terminal value w * V_task(g_H) on its last sub-goal --------


def test_terminal_value_at_its_default_keeps_every_key_and_is_off() -> None:
    for algo in ("higoc", "iris", "cql", "bc", "iql"):
        base = _cfg(algo=algo)
        assert base.planner is not None and base.planner.terminal_value == 0.0
        assert _cfg(algo=algo, planner={"terminal_value": 0.0}).stage_keys() == base.stage_keys()
        assert not base.reads_task_critic and base.task_critic_config() is None and base.task_critic_key() is None
        assert "task_critic" not in base.stage_inputs()


@pytest.mark.parametrize("algo", ["cql", "iris", "bc", "iql"])
def test_terminal_value_is_refused_for_every_algorithm_but_higoc(algo: str) -> None:
    with pytest.raises(ValidationError, match=rf"planner.terminal_value: 1.0 .*algo '{algo}' \(algo higoc only\)"):
        _cfg(algo=algo, planner={"terminal_value": 1.0})
    # a sweep's base knob is dropped for the cells of an algorithm that does not read it
    stripped = config.strip_irrelevant({"task": "roundabout", "algo": algo, "planner": {"terminal_value": 1.0}})
    assert ExperimentConfig.model_validate(stripped).stage_keys() == _cfg(algo=algo, preset="standard").stage_keys()
    kept = config.strip_irrelevant({"task": "roundabout", "algo": "higoc", "planner": {"terminal_value": 1.0}})
    assert kept["planner"] == {"terminal_value": 1.0}


@pytest.mark.parametrize("value", [-1.0, -1e-9, float("nan"), float("inf"), "nan"])
def test_terminal_value_must_be_a_finite_weight_at_least_zero(value: object) -> None:
    with pytest.raises(ValidationError, match=r"planner.terminal_value: must be a finite number >= 0"):
        _cfg(planner={"terminal_value": value})


def test_terminal_value_moves_the_evaluation_key_only() -> None:
    base = _cfg(goal_period=4, horizon=3)
    on = _cfg(goal_period=4, horizon=3, planner={"terminal_value": 1.0})
    heavier = _cfg(goal_period=4, horizon=3, planner={"terminal_value": 2.5})
    for name in ("dataset", "goal_model", "policy"):
        assert on.stage_keys()[name] == base.stage_keys()[name] == heavier.stage_keys()[name], name
    assert len({base.evaluation_key(), on.evaluation_key(), heavier.evaluation_key()}) == 3
    assert on.policy_batch_key() == base.policy_batch_key()  # HiGoC's seeds train as before
    # the task critic: flat CQL on the same data, policy settings and seed, the `cql` run's policy
    critic = on.task_critic_config()
    cql = _cfg(algo="cql")
    assert critic is not None and critic.algo == "cql"
    assert on.task_critic_key() == critic.policy_key() == cql.policy_key() == heavier.task_critic_key()
    assert critic.dataset_key() == on.dataset_key()
    # whatever HiGoC's goal period, look-ahead or low-level learner, one critic per data and seed
    other = _cfg(goal_period=10, horizon=5, planner={"terminal_value": 1.0}, policy={"low_level": "iql"})
    assert other.task_critic_key() == cql.policy_key()
    assert _cfg(planner={"terminal_value": 1.0}, seed=1).task_critic_key() == _cfg(algo="cql", seed=1).policy_key()
    # the evaluation key hashes the critic's key: other critic settings, another evaluation
    steps = {"policy": {"steps": 7}}
    a = _cfg(planner={"terminal_value": 1.0}, **steps)
    assert a.task_critic_key() == _cfg(algo="cql", **steps).policy_key() != cql.policy_key()
    assert on.stage_inputs() == {
        "dataset": (),
        "goal_model": ("dataset",),
        "policy": ("dataset", "goal_model"),
        "task_critic": ("dataset",),
        "evaluation": ("dataset", "goal_model", "policy", "task_critic"),
    }
    assert on.stage_artifacts()["task_critic"][:2] == ("policy", cql.policy_key())


def test_the_evaluation_key_hashes_the_task_critic_key(monkeypatch: pytest.MonkeyPatch) -> None:
    on = _cfg(planner={"terminal_value": 1.0})
    before = on.evaluation_key()
    monkeypatch.setattr(ExperimentConfig, "task_critic_key", lambda self: "another critic")
    assert on.evaluation_key() != before
