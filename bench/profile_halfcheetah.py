"""Where the time of ``bmrl run halfcheetah --mdps 29`` (default preset) goes, per part of an update.

Times, on random data of HalfCheetah's sizes (obs 17, act 6) and K = 29 tasks:

- one batched SAC update (phase 0 and the Batch SAC baseline) and one batched BCQ update (phase 1),
  each split by torch.profiler into minibatch sampling, forward (losses included), backward, optimizer
  (Adam steps and zero_grad) and target-network update;
- one step of the 29 environments with the policy's action (``agent.act`` plus ``envs.step``);
- one evaluation of all 29 policies (``sac.evaluate``, the collect phase's ``eval_episodes``).

Wall times come from plain timed loops; the split comes from a separate profiled loop (the profiler
adds overhead to every op, so only its fractions are used). Run from the repo root:

    python bench/profile_halfcheetah.py [--out bench/results/profile_halfcheetah.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile, record_function

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from random_data import random_batches  # noqa: E402

import bcq  # noqa: E402
import envs  # noqa: E402
import sac  # noqa: E402
from bmrl.machine import machine  # noqa: E402
from bmrl.presets import phase_settings  # noqa: E402

K, OBS_DIM, ACT_DIM, BUFFER_SIZE = 29, 17, 6, 10_000


def category(name: str) -> str:
    if name == "sampling":
        return "sampling"
    if name.startswith("autograd::engine::evaluate_function") or name == "aten::backward" or "Backward" in name:
        return "backward"
    if name.startswith("Optimizer."):
        return "optimizer"
    if name.startswith("aten::_foreach_lerp"):
        return "target update"
    return "forward"


def split(step, updates: int) -> dict[str, float]:
    """Fraction of profiled CPU time per category, over the top-level ops of ``updates`` calls."""
    for _ in range(5):
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            step()
    totals = defaultdict(float)
    for event in prof.events():
        if event.cpu_parent is None:
            totals[category(event.name)] += event.cpu_time_total
    total = sum(totals.values())
    return {key: value / total for key, value in sorted(totals.items())}


def wall_per_call(step, calls: int) -> float:
    for _ in range(5):
        step()
    start = time.perf_counter()
    for _ in range(calls):
        step()
    return (time.perf_counter() - start) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "profile_halfcheetah.json")
    parser.add_argument("--calls", type=int, default=100)
    args = parser.parse_args()
    torch.manual_seed(0)
    settings = phase_settings("default", "halfcheetah")
    sac_config = sac.SACConfig(**settings["collect"])
    bcq_config = bcq.BCQConfig(**settings["extract"]["teacher"]["bcq"])
    batches = random_batches(K, BUFFER_SIZE, OBS_DIM, ACT_DIM)

    agent = sac.SAC(K, OBS_DIM, ACT_DIM, -np.ones(ACT_DIM), np.ones(ACT_DIM), sac_config)
    buffer = sac.ReplayBuffer.from_batches(batches)

    def sac_step():
        with record_function("sampling"):
            batch = buffer.sample(sac_config.batch_size)
        agent.update(batch)

    teacher = bcq.BCQ(K, OBS_DIM, ACT_DIM, 1.0, bcq_config)
    sampler = bcq.BatchSampler(batches)

    def bcq_step():
        with record_function("sampling"):
            batch = sampler.sample(bcq_config.batch_size, bcq_config, teacher.generator.latent_dim)
        teacher.update(batch)

    family = envs.FAMILIES["halfcheetah"]
    env_kwargs = [{family.parameter: task} for task in family.train_tasks(K)]
    vector_env = sac.make_vector_env(family.env_id, env_kwargs)
    obs = [vector_env.reset(seed=0)[0]]

    def env_step():
        obs[0] = vector_env.step(agent.act(obs[0]))[0]

    eval_env = sac.make_vector_env(family.env_id, env_kwargs)
    start = time.perf_counter()
    sac.evaluate(agent, eval_env, sac_config.eval_episodes, seed=0)
    evaluation_s = time.perf_counter() - start

    updates_per_run = int((sac_config.total_steps - sac_config.learning_starts) * sac_config.update_ratio)
    result = {
        "date": datetime.date.today().isoformat(), "machine": machine("cpu"),
        "threads": torch.get_num_threads(), "torch": torch.__version__, "k": K,
        "sac": {"hidden": sac_config.hidden, "batch": sac_config.batch_size,
                "update_s": wall_per_call(sac_step, args.calls), "split": split(sac_step, args.calls // 2)},
        "bcq": {"hidden": bcq_config.hidden1, "batch": bcq_config.batch_size,
                "update_s": wall_per_call(bcq_step, args.calls), "split": split(bcq_step, args.calls // 2)},
        "env_step_s": wall_per_call(env_step, 10 * args.calls),
        "evaluation_s": evaluation_s,
        "collect_counts": {"env_steps": sac_config.total_steps, "updates": updates_per_run,
                           "evaluations": sac_config.total_steps // sac_config.eval_every},
        "extract_counts": {"bcq_updates": bcq_config.updates,
                           "batch_sac_updates": settings["extract"]["batch_sac"]["updates"]},
    }
    c, e = result["collect_counts"], result["extract_counts"]
    result["predicted_s"] = {
        "collect_updates": c["updates"] * result["sac"]["update_s"],
        "collect_env_steps": c["env_steps"] * result["env_step_s"],
        "collect_evaluations": c["evaluations"] * evaluation_s,
        "extract_bcq": e["bcq_updates"] * result["bcq"]["update_s"],
        "extract_batch_sac": e["batch_sac_updates"] * result["sac"]["update_s"],
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
