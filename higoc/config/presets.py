"""The presets: the budgets and settings a config's groups are completed from, per (preset, task
kind), and the defaults of the hierarchical knobs (higoc.config's presets).

Plain data: a preset's values enter a config only through ExperimentConfig's resolution
(higoc.config.experiment), which stores the resolved values, so a run is reproduced from its
stored JSON even if a preset changes later. The stage keys (higoc.config.keys) hash the
resolved config and never read this module.
"""

from __future__ import annotations

import functools
from typing import Any

# Defaults of the hierarchical knobs, applied only where the algorithm uses them.
HIERARCHICAL_DEFAULTS: dict[str, Any] = {
    "horizon": 3,
    "goal_period": 4,
    "goal_noise_prob": 0.2,
    "beta": 1.0,
    "prior_weight": 0.1,
    "goal_model": "cvae",
    "future_goal_prob": 0.2,
    # sigma_p (paper 4.B.2): eps ~ N(0, sigma_p^2 I) in latent units. With a prior N(0, I),
    # sigma_p = 1 moves a goal about one prior standard deviation away: far enough to leave the
    # data manifold, near enough to stay a plausible-looking observation.
    "perturb_scale": 1.0,
    "crash_penalty": 0.0,
}


# SAC budgets per preset (data.behaviour "sac" only; missing fields of data.sac come from here).
# smoke: seconds, for CI. standard: what one shared core of the 2-core machine affords in about
# 18 minutes (2x128, 30,000 env steps, ~28 env steps/s with its updates and checkpoints; on
# roundabout its curve had not flattened by then, the best of its last three checkpoints
# returning 76.8 on 50 evaluation episodes against the scripted expert's 92.0). paper: D4RL's
# SAC runs (1M env steps, 2x256).
SAC_PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {
        "env_steps": 600,
        "warmup_steps": 200,
        "hidden_dim": 32,
        "batch_size": 64,
        "checkpoint_every": 200,
        "checkpoint_episodes": 2,
    },
    "standard": {
        "env_steps": 30_000,
        "warmup_steps": 2_000,
        "hidden_dim": 128,
        "checkpoint_every": 1_500,
        "checkpoint_episodes": 10,
    },
    "paper": {"env_steps": 1_000_000, "warmup_steps": 10_000, "checkpoint_every": 20_000, "checkpoint_episodes": 10},
}


# The goal-reaching ant's SAC run behind every antmaze dataset (data.sac of an antmaze config,
# trained on higoc.config.ANT_GOAL_TASK; missing fields of data.sac come from here). smoke:
# seconds, for CI (an ant that has not learnt to walk: the pipeline runs, the data is random
# walking). standard and paper: SAC's usual MuJoCo setting (2x256, batch 256, one update per env
# step, 10,000 uniform warm-up steps) for 1M env steps, the budget SAC needs on Ant; a checkpoint
# every 20,000 env steps, each on 100 episodes: the success bar (reaches within 2 m in 90 % of
# 100 tries, never flips; higoc.envs.ant) is read off every checkpoint. Measured cost:
# docs/antmaze.md.
ANT_SAC_PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {
        "env_steps": 600,
        "warmup_steps": 200,
        "hidden_dim": 32,
        "batch_size": 64,
        "checkpoint_every": 200,
        "checkpoint_episodes": 2,
    },
    "standard": {
        "env_steps": 1_000_000,
        "warmup_steps": 10_000,
        "hidden_dim": 256,
        "checkpoint_every": 20_000,
        "checkpoint_episodes": 100,
    },
}
ANT_SAC_PRESETS["paper"] = ANT_SAC_PRESETS["standard"]
ANT_SAC_PRESETS["cql-published"] = ANT_SAC_PRESETS["standard"]


# IQL's antmaze settings (the official code's configs/antmaze_config.py: expectile 0.9,
# temperature 10), the presets' values on every maze; driving keeps the locomotion defaults.
IQL_MAZE: dict[str, float] = {"iql_expectile": 0.9, "iql_temperature": 10.0}

_COMMON_POLICY: dict[str, Any] = {
    "batch_size": 256,
    "actor_lr": 3e-4,
    "critic_lr": 3e-4,
    "discount": 0.99,
    "tau": 0.005,
    "cql_alpha": 1.0,
    "n_action_samples": 10,
}

# Budgets per (preset, task kind). smoke: seconds, for CI. standard: a real study on a 2-core
# machine, minutes per run. paper: the paper's scale (500K gradient steps for driving, 1M for
# mazes, 100 evaluation episodes) with CQL's published settings where the paper is silent.
# cql-published: CQL's published settings and budget (CQL_PUBLISHED_POLICY below).
PRESETS: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}


def _preset(
    episodes: int,
    gm_steps: int,
    pol_steps: int,
    hidden: int,
    layers: int,
    latent: int,
    eval_episodes: int,
    population: int,
    elites: int,
    iterations: int,
    metrics_every: int,
    reference_episodes: int,
    batch_size: int = 256,
    eval_every: int = 0,
    curve_episodes: int = 5,
    compute_dtype: str = "float32",
    policy: dict[str, Any] | None = None,
    iql: dict[str, float] | None = None,
) -> dict[str, dict[str, Any]]:
    return {
        "data": {"episodes": episodes, "seed": 0, "reference_episodes": reference_episodes},
        "goal_model_train": {
            "steps": gm_steps,
            "latent_dim": latent,
            "hidden_dim": hidden,
            "batch_size": batch_size,
            "lr": 1e-3,
            "kl_weight": 0.5,
        },
        "policy": {
            **_COMMON_POLICY,
            "batch_size": batch_size,
            "steps": pol_steps,
            "hidden_dim": hidden,
            "hidden_layers": layers,
            "metrics_every": metrics_every,
            "compute_dtype": compute_dtype,
            "eval_every": eval_every,
            "eval_episodes": curve_episodes,
            **(policy or {}),
            **(iql or {}),
        },
        "planner": {
            "population": population,
            "elites": elites,
            "iterations": iterations,
            "init_std": 1.0,
        },
        "evaluation": {"episodes": eval_episodes},
    }


for _kind in ("driving", "maze", "antmaze"):
    PRESETS[("smoke", _kind)] = _preset(
        episodes=4,
        gm_steps=30,
        pol_steps=30,
        hidden=32,
        layers=2,
        latent=4,
        eval_episodes=2,
        population=32,
        elites=4,
        iterations=2,
        metrics_every=10,
        reference_episodes=3,
        batch_size=64,
        iql=IQL_MAZE if _kind != "driving" else None,
    )
# standard: a real study on a 2-core machine. 2x128 networks in fp32 for every method (one
# precision per study: BENCHMARKS.md's learning check found bf16 widens flat CQL's spread over
# seeds about threefold, 55.6 ± 2.1 in fp32 against 55.8 ± 6.5 in bf16, and bf16 is native only
# on CPUs with AMX or AVX512-BF16: elsewhere it is 3.5x (AVX-512F) to 50x (AVX2) slower than
# fp32, or refused; higoc.kernels.check_precision), 10,000 gradient steps (docs/results-scripted.md, "Budgets": the
# curves of every learner flatten by then on roundabout medium data; at 3,000 steps the flat
# critic's Q was a third of its way up), learning curves every 2,000 steps on 10 episodes,
# and 100 evaluation episodes (one episode's normalized score has a std of about 50 on medium
# roundabout data, so a 3-seed cell's standard error over its 300 episodes is about 3).
PRESETS[("standard", "driving")] = _preset(
    episodes=100,
    gm_steps=2000,
    pol_steps=10_000,
    hidden=128,
    layers=2,
    latent=8,
    eval_episodes=100,
    population=256,
    elites=25,
    iterations=5,
    metrics_every=500,
    reference_episodes=50,
    eval_every=2000,
    curve_episodes=10,
)
# the mazes' study budget; antmaze: the same on the ant's 31-d observations (a dataset of 100
# 1,000-step trajectories, 100,000 transitions; the policies 10,000 steps), on D4RL's sparse
# reward, with a wider goal latent
_standard_maze = functools.partial(
    _preset,
    episodes=100,
    gm_steps=2000,
    pol_steps=10_000,
    hidden=128,
    layers=2,
    eval_episodes=100,
    population=256,
    elites=25,
    iterations=5,
    metrics_every=500,
    reference_episodes=50,
    eval_every=2000,
    curve_episodes=10,
    iql=IQL_MAZE,
)
PRESETS[("standard", "maze")] = _standard_maze(latent=4)
PRESETS[("standard", "antmaze")] = _standard_maze(latent=8)
# CQL's published settings, for the policy of every CQL-family learner (CQL, HiGoC's low level,
# IRIS's task value; the temperature's lr and BC/GCBC follow actor_lr). Sources: the CQL authors'
# code (github.com/aviralkumar2907/CQL, d4rl/examples/cql_antmaze_new.py and cql_mujoco_new.py,
# d4rl/rlkit/torch/sac/cql.py, README.md) and CORL (github.com/tinkoff-ai/CORL,
# algorithms/offline/cql.py, configs/offline/cql/{antmaze,hopper,halfcheetah}/*.yaml).
_CQL_PUBLISHED_COMMON: dict[str, Any] = {
    "hidden_dim": 256,  # authors: layer_size 256, hidden_sizes [M, M, M]; CORL locomotion 3 layers
    "hidden_layers": 3,  # (CORL's antmaze configs use 5 for the critic; the authors' 3 here)
    "actor_lr": 1e-4,  # authors: policy_lr 1e-4 (scripts and README); CORL antmaze 1e-4 (locomotion 3e-5)
    "critic_lr": 3e-4,  # authors: qf_lr 3e-4; CORL: qf_lr 3e-4
    "batch_size": 256,  # authors and CORL
    "discount": 0.99,  # authors and CORL
    "tau": 0.005,  # authors: soft_target_tau 5e-3; CORL: soft_target_update_rate 5e-3
    "n_action_samples": 10,  # authors: num_random 10; CORL: cql_n_actions 10
    "backup_entropy": False,  # authors: deterministic_backup True (their eq. 3); CORL: backup_entropy False
}
CQL_PUBLISHED_POLICY: dict[str, dict[str, Any]] = {
    # antmaze: the Lagrange form with tau 5 (authors' cql_antmaze_new.py: with_lagrange, lagrange_thresh
    # 5.0, min_q_weight 1.0, under which their alpha' * (w * gap - tau) is this code's alpha' * w *
    # (gap - tau); their README's command adds min_q_weight 5; CORL: cql_alpha 5, tau 0.8). Reward:
    # the authors centre antmaze's 0/1 success reward as (r - 0.5) * 4; our mazes pay r - 1 (-1 a
    # step, 0 at the goal), so 4 * r_ours + 2 is the same function of success (CORL: 10 r - 5).
    "maze": {
        **_CQL_PUBLISHED_COMMON,
        "cql_alpha": 1.0,
        "cql_target_gap": 5.0,
        "reward_scale": 4.0,
        "reward_shift": 2.0,
    },
    # antmaze proper: D4RL's own 0/1 success reward, so the authors' centring (r - 0.5) * 4 as it is
    "antmaze": {
        **_CQL_PUBLISHED_COMMON,
        "cql_alpha": 1.0,
        "cql_target_gap": 5.0,
        "reward_scale": 4.0,
        "reward_shift": -2.0,
    },
    # gym-mujoco (locomotion-style, dense reward: the driving tasks): a fixed weight (authors' README:
    # lagrange_thresh -1, min_q_weight 5.0 or 10.0; CORL hopper/halfcheetah: cql_alpha 10, no Lagrange);
    # 10, the value both name. No reward scaling (authors: reward_scale 1; CORL: 1, bias 0).
    "driving": {**_CQL_PUBLISHED_COMMON, "cql_alpha": 10.0},
}

# paper: the HiGoC paper where it says something (its "Experiment Settings": 500K gradient steps
# on driving, 1M on antmaze, 100 evaluation episodes), CQL's published settings above where it is
# silent (networks, learning rates, batch, discount, target update, conservative weight, reward
# scaling: its low level is "trained through Conservative Q-Learning (CQL)", no value given).
# Dataset, goal model and planner sizes are ours (the paper gives none).
PRESETS[("paper", "driving")] = _preset(
    episodes=1000,
    gm_steps=50_000,
    pol_steps=500_000,
    hidden=256,
    layers=3,
    latent=16,
    eval_episodes=100,
    population=512,
    elites=50,
    iterations=5,
    metrics_every=5000,
    reference_episodes=100,
    eval_every=50_000,
    curve_episodes=10,
    policy=CQL_PUBLISHED_POLICY["driving"],
)
_paper_maze = functools.partial(
    _preset,
    episodes=1000,
    gm_steps=50_000,
    pol_steps=1_000_000,
    hidden=256,
    layers=3,
    latent=8,
    eval_episodes=100,
    population=512,
    elites=50,
    iterations=5,
    metrics_every=5000,
    reference_episodes=100,
    eval_every=50_000,
    curve_episodes=10,
    iql=IQL_MAZE,
)
PRESETS[("paper", "maze")] = _paper_maze(policy=CQL_PUBLISHED_POLICY["maze"])
PRESETS[("paper", "antmaze")] = _paper_maze(policy=CQL_PUBLISHED_POLICY["antmaze"])
# cql-published: CQL's published settings above at CQL's budget, 1M gradient steps on every task
# (CORL: max_timesteps 1e6; the authors' scripts: 3,000 epochs of 1,000 steps), with the paper
# preset's data, goal model, planner and evaluation, so HiGoC and IRIS run beside it unchanged.
for _kind in ("driving", "maze", "antmaze"):
    _paper = PRESETS[("paper", _kind)]
    PRESETS[("cql-published", _kind)] = {
        **_paper,
        "policy": {**_paper["policy"], "steps": 1_000_000},
    }
# antmaze has no scripted behaviour: its datasets are D4RL's kinds, "diverse" unless a config says
for _preset_name in ("smoke", "standard", "paper", "cql-published"):
    PRESETS[(_preset_name, "antmaze")]["data"]["behaviour"] = "diverse"
