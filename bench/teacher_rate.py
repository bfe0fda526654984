"""BCQ teachers' update rate on a run's own buffers, float32 against bf16, side by side.

Loads RUN's buffers and its teacher settings, builds the K-task BCQ the extract phase builds, and
times ``--updates`` updates (after 10 warm-up updates) at each precision, one after the other in one
process. The extract phase's BCQ teachers take ``config updates / this rate`` seconds.

Run from the repo root, on an idle machine:  python bench/teacher_rate.py RUN [--updates 1000] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import bcq  # noqa: E402
from bmrl.run import Run  # noqa: E402


def updates_per_second(sampler: bcq.BatchSampler, config: bcq.BCQConfig, obs_dim: int, act_dim: int,
                       max_action: float, updates: int) -> float:
    torch.manual_seed(0)
    agent = bcq.BCQ(sampler.k, obs_dim, act_dim, max_action, config)
    step = lambda: agent.update(sampler.sample(config.batch_size, config, agent.generator.latent_dim))  # noqa: E731
    for _ in range(10):
        step()
    start = time.perf_counter()
    for _ in range(updates):
        step()
    return updates / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    run = Run.open(args.run, "cpu")
    config = run.config
    teacher = config["phases"]["extract"]["teacher"]
    if teacher["kind"] != "bcq":
        raise SystemExit(f"{args.run}: its teachers are {teacher['kind']}, not BCQ")
    obs_dim, act_dim, max_action = run.spaces()
    sampler = bcq.BatchSampler(run.buffers())
    settings = bcq.BCQConfig(**teacher["bcq"])
    rates = {precision: updates_per_second(sampler, replace(settings, precision=precision), obs_dim, act_dim,
                                           max_action, args.updates) for precision in bcq.PRECISIONS}
    out = {"date": datetime.datetime.now().isoformat(timespec="minutes"), "run": str(args.run),
           "k": sampler.k, "torch": torch.__version__, "threads": torch.get_num_threads(),
           "timed_updates": args.updates, "updates_per_s": rates,
           "predicted_teachers_s": {p: settings.updates / r for p, r in rates.items()}}
    print(json.dumps(out, indent=2))
    if args.out:
        args.out.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
