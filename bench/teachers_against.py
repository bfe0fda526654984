"""Two runs' BCQ teachers on the same train tasks: is a cheaper extract phase's as good?

Each run's teachers/teachers.safetensors is rolled out on the first run's train tasks (``--episodes``
each, env and proposal seed ``--seed``). Printed: each run's return per task and its mean, and the second run's
teachers against the first's, (R_2 - R_random) / (R_1 - R_random) per task, then the mean, with
R_random the random row of the first run's eval/diagnosis.json. Only train tasks; writes nothing.

    python bench/teachers_against.py RUN_1 RUN_2 [--episodes 10] [--seed 888]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from diagnosed import diagnosis_rows  # first: it puts the repo root on sys.path and registers the envs

import bcq
from bmrl import cluster


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs=2)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=888)
    args = parser.parse_args()
    cluster.keep_freed_memory()
    config = json.loads((args.runs[0] / "config.json").read_text())
    env_kwargs = [{config["parameter"]: t} for t in config["train_tasks"]]
    returns = []
    for run in args.runs:
        agent = bcq.load_agent(run / "teachers" / "teachers.safetensors")
        torch.manual_seed(args.seed)  # BCQ's proposals come from torch's global generator
        returns.append(np.asarray(bcq.evaluate(agent, config["env_id"], env_kwargs, args.episodes, args.seed)))
        print(f"{run}: train return {returns[-1].mean():.1f}, per task {np.round(returns[-1], 1).tolist()}", flush=True)
    random = diagnosis_rows(args.runs[0])["random"]
    share = (returns[1] - random) / (returns[0] - random)
    print(f"second against first, per task vs random, mean: {share.mean():.3f}")


if __name__ == "__main__":
    main()
