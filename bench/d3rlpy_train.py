"""Train one d3rlpy 2.8.1 learner on an exported dataset and save its greedy policy as TorchScript:
the d3rlpy side of bench/d3rlpy_anchor.py.

Runs INSIDE var/d3rlpy-venv (built by bench/setup_d3rlpy.sh), never in the project's .venv,
so it imports nothing from higoc. The dataset is a Minari dataset, the one our own learners of
the anchor train on (bench.d3rlpy_anchor.export_for_d3rlpy writes it with `higoc data export
--minari`'s writer), read by minari's own reader in that venv (`minari_arrays`): one file
format for the outside check and ours. The policy file is ``save_policy``'s TorchScript (the
observation scaler traced into it), which the project side loads with torch.jit.load (the same
torch, 2.13.0) and evaluates in our tasks.

Every setting is d3rlpy's default for the learner except those given as flags: the network
sizes (every encoder of the learner: actor, critics, IQL's value), the batch size, the number
of gradient steps, the seed and the observation scaler (standard: the mean and std of the
dataset's observations, as our learners' Normalizer). Training is d3rlpy's own ``fit`` loop,
one epoch of ``--steps`` steps, with no logging. Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

LEARNERS = ("cql", "iql", "td3bc", "bc")


def minari_arrays(root: str, dataset_id: str) -> dict[str, Any]:
    """The arrays d3rlpy's MDPDataset takes (observations, actions, rewards, terminals, timeouts:
    one row a step, episodes in order, float32) from the Minari dataset ``dataset_id`` under the
    Minari root ``root``, read as d3rlpy's own ``get_minari`` reads a Box dataset: each episode's
    observations but its last (Minari keeps T + 1, the final one is only a next observation),
    terminals its terminations, timeouts its truncations, plus a timeout on a last step that is
    neither (d3rlpy would run that episode into the next). Unlike ``get_minari`` it neither
    downloads nor recovers an environment: higoc's tasks are no gymnasium ids, so its exports carry
    no env spec. Its own helper, no d3rlpy needed (the project's tests call it)."""
    from pathlib import Path

    import minari
    import numpy as np

    data = minari.MinariDataset(Path(root) / dataset_id / "data")
    cols: dict[str, list[Any]] = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    for ep in data.iterate_episodes():
        obs = np.asarray(ep.observations, dtype=np.float32)
        if obs.ndim != 2:
            raise ValueError(f"{dataset_id}: episode {ep.id} has observations of shape {obs.shape}, not flat vectors")
        terminals = np.asarray(ep.terminations, dtype=np.float32)
        timeouts = np.asarray(ep.truncations, dtype=np.float32)
        if terminals[-1] == 0 and timeouts[-1] == 0:
            timeouts[-1] = 1.0
        cols["observations"].append(obs[:-1])
        cols["actions"].append(np.asarray(ep.actions, dtype=np.float32))
        cols["rewards"].append(np.asarray(ep.rewards, dtype=np.float32))
        cols["terminals"].append(terminals)
        cols["timeouts"].append(timeouts)
    return {k: np.concatenate(v) for k, v in cols.items()}


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minari-root", required=True, help="the Minari root the dataset lies in")
    parser.add_argument("--dataset-id", required=True, help="the Minari dataset id (export_for_d3rlpy's)")
    parser.add_argument("--learner", required=True, choices=LEARNERS)
    parser.add_argument("--out", required=True, help="where the TorchScript policy goes (.pt)")
    parser.add_argument("--steps", type=int, default=5000, help="gradient steps")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--hidden", default="128,128", help="hidden units of every encoder, comma-separated")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--observation-scaler", choices=("standard", "none"), default="standard")
    args = parser.parse_args(argv)

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    import d3rlpy
    from d3rlpy.logging import NoopAdapterFactory
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.preprocessing import StandardObservationScaler

    arrays = minari_arrays(args.minari_root, args.dataset_id)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"].astype(np.float32),
        actions=arrays["actions"].astype(np.float32),
        rewards=arrays["rewards"].astype(np.float32),
        terminals=arrays["terminals"].astype(np.float32),
        timeouts=arrays["timeouts"].astype(np.float32),
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS,
    )
    d3rlpy.seed(args.seed)
    hidden = [int(h) for h in args.hidden.split(",") if h]
    enc = VectorEncoderFactory(hidden_units=hidden)
    scaler = StandardObservationScaler() if args.observation_scaler == "standard" else None
    common: dict[str, object] = {"batch_size": args.batch_size, "observation_scaler": scaler}
    config: d3rlpy.base.LearnableConfig
    if args.learner == "cql":
        config = d3rlpy.algos.CQLConfig(actor_encoder_factory=enc, critic_encoder_factory=enc, **common)
    elif args.learner == "iql":
        config = d3rlpy.algos.IQLConfig(
            actor_encoder_factory=enc, critic_encoder_factory=enc, value_encoder_factory=enc, **common
        )
    elif args.learner == "td3bc":
        config = d3rlpy.algos.TD3PlusBCConfig(actor_encoder_factory=enc, critic_encoder_factory=enc, **common)
    else:
        config = d3rlpy.algos.BCConfig(encoder_factory=enc, **common)
    algo = config.create(device="cpu:0")
    start, cpu_start = time.perf_counter(), time.process_time()
    algo.fit(
        dataset,
        n_steps=args.steps,
        n_steps_per_epoch=args.steps,
        show_progress=False,
        logger_adapter=NoopAdapterFactory(),
        save_interval=args.steps + 1,
    )
    seconds = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    algo.save_policy(args.out)
    # the learner's scalar settings (learning rates, weights, expectile, ...), d3rlpy's defaults but the flags
    settings = {
        k: v
        for k, v in json.loads(config.serialize()).items()
        if isinstance(v, int | float | str | bool) and k != "compile_graph"
    }
    result: dict[str, object] = {
        "learner": args.learner,
        "d3rlpy_version": d3rlpy.__version__,
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "steps": args.steps,
        "hidden_units": hidden,
        "observation_scaler": args.observation_scaler,
        "seed": args.seed,
        "dataset": args.dataset_id,
        "transitions": int(dataset.transition_count),
        "episodes": len(dataset.episodes),
        "settings": settings,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "steps_per_s": args.steps / seconds,
        "policy": args.out,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
    sys.exit(0)
