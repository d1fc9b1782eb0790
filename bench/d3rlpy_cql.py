"""d3rlpy 2.8.1's CQL gradient steps/s at its defaults: the reference side of bench/cql_compare.py.

Runs INSIDE var/d3rlpy-venv (built by bench/setup_d3rlpy.sh), never in the project's .venv,
so it imports nothing from higoc. Random data of the given dims stands in for a dataset:
speed does not depend on the values. Prints one JSON object on its last line.

d3rlpy's defaults measured here: critic and actor encoders 256x256 (VectorEncoderFactory),
2 critics, batch 256, n_action_samples 10, Adam, fp32, compile_graph off.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--obs-dim", type=int, default=25)
    parser.add_argument("--act-dim", type=int, default=2)
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--warmup", type=int, default=10, help="untimed steps first")
    parser.add_argument("--steps", type=int, default=100, help="timed gradient steps (at most)")
    parser.add_argument(
        "--seconds", type=float, default=0.0, help="stop timing after this long (0: no limit), after at least 3 steps"
    )
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    import d3rlpy

    rng = np.random.default_rng(args.seed)
    n = args.transitions
    observations = rng.standard_normal((n, args.obs_dim)).astype(np.float32)
    actions = rng.uniform(-1.0, 1.0, (n, args.act_dim)).astype(np.float32)
    rewards = rng.standard_normal(n).astype(np.float32)
    # episodes of ~110 steps, as roundabout's
    terminals = np.zeros(n, dtype=np.float32)
    timeouts = np.zeros(n, dtype=np.float32)
    timeouts[109::110] = 1.0
    timeouts[-1] = 1.0
    dataset = d3rlpy.dataset.MDPDataset(
        observations=observations,
        actions=actions,
        rewards=rewards,
        terminals=terminals,
        timeouts=timeouts,
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS,
    )
    d3rlpy.seed(args.seed)
    config = d3rlpy.algos.CQLConfig()
    cql = config.create(device="cpu:0")
    cql.build_with_dataset(dataset)

    def step() -> None:
        # what d3rlpy's fit loop does per step, without its logger
        batch = dataset.sample_transition_batch(config.batch_size)
        cql.update(batch)

    for _ in range(args.warmup):
        step()
    start, cpu_start = time.perf_counter(), time.process_time()
    steps = 0
    while steps < args.steps:
        step()
        steps += 1
        if args.seconds and steps >= 3 and time.perf_counter() - start >= args.seconds:
            break
    elapsed = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    result: dict[str, object] = {
        "d3rlpy_version": d3rlpy.__version__,
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "obs_dim": args.obs_dim,
        "act_dim": args.act_dim,
        "hidden_units": [256, 256],
        "n_critics": config.n_critics,
        "batch_size": config.batch_size,
        "n_action_samples": config.n_action_samples,
        "steps": steps,
        "seconds": elapsed,
        "steps_per_s": steps / elapsed,
        # CPU seconds of all threads: with one thread, a rate that load on other cores barely moves
        "cpu_seconds": cpu,
        "steps_per_cpu_s": steps / cpu,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
    sys.exit(0)
