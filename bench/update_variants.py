"""Candidate speed-ups of the batched SAC and BCQ updates, each timed against the plain update.

The halfcheetah default preset's sizes (obs 17, act 6; SAC hidden 128, minibatch 256; BCQ hidden
128/128, VAE 128, minibatch 100) on a random fixed buffer of 10k transitions per task, with minibatch
sampling timed along with the update. K = 29 is the teachers' and the collecting SAC's batch; K = 1 is
the merged baselines'.

- plain: the update as the pipeline runs it by default (``precision="fp32"``, fused Adam);
- bf16: ``precision="bf16"``, what ``bmrl run --precision bf16`` runs: the forward passes under
  bfloat16 autocast, the critics' output layers in float32;
- bf16, every layer: bf16 with the critics' output layers in bf16 as well, Q-values rounded to
  bf16 (SAC, K = 29 only: the price of keeping Q in fp32);
- fused against foreach Adam (the optimizer before fused Adam), SAC at K = 29 and K = 1, alternated;
- ``torch.compile(agent.update)`` and 1 thread (SAC, K = 29 only).

Run from the repo root, on an idle machine:  python bench/update_variants.py [--device cpu|cuda] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from profile_halfcheetah import ACT_DIM, BUFFER_SIZE, OBS_DIM  # noqa: E402
from random_data import random_batches  # noqa: E402

import bcq  # noqa: E402
import sac  # noqa: E402

SAC_CONFIG = sac.SACConfig(hidden=128, batch_size=256)
BCQ_CONFIG = bcq.BCQConfig(hidden1=128, hidden2=128, vae_hidden=128, batch_size=100)


def per_update_ms(step, device: str, calls: int = 60) -> float:
    for _ in range(5):
        step()
    if device == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(calls):
        step()
    if device == "cuda":
        torch.cuda.synchronize()
    return 1000 * (time.perf_counter() - start) / calls


def sac_step(k: int, device: str, precision: str = "fp32", config: sac.SACConfig = SAC_CONFIG):
    """A fresh K-task SAC and the function that samples and applies one update."""
    torch.manual_seed(0)
    config = replace(config, precision=precision)
    agent = sac.SAC(k, OBS_DIM, ACT_DIM, -np.ones(ACT_DIM), np.ones(ACT_DIM), config).to(device)
    buffer = sac.ReplayBuffer.from_batches(random_batches(k, BUFFER_SIZE, OBS_DIM, ACT_DIM), device)
    return agent, buffer, lambda: agent.update(buffer.sample(config.batch_size))


def bcq_step(k: int, device: str, precision: str = "fp32", config: bcq.BCQConfig = BCQ_CONFIG):
    torch.manual_seed(0)
    config = replace(config, precision=precision)
    agent = bcq.BCQ(k, OBS_DIM, ACT_DIM, 1.0, config).to(device)
    sampler = bcq.BatchSampler(random_batches(k, BUFFER_SIZE, OBS_DIM, ACT_DIM), device)
    return lambda: agent.update(sampler.sample(config.batch_size, config, agent.generator.latent_dim))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    device = args.device
    results = {}
    for k in (29, 1):
        for precision in sac.PRECISIONS:
            results[f"SAC K={k} {precision}"] = per_update_ms(sac_step(k, device, precision)[2], device)
            results[f"BCQ K={k} {precision}"] = per_update_ms(bcq_step(k, device, precision), device)

    agent, _, step = sac_step(29, device, "bf16")
    for layer in agent.modules():
        if isinstance(layer, sac.VectorizedLinear):
            layer.fp32 = False
    results["SAC K=29 bf16, every layer"] = per_update_ms(step, device)

    for k in (29, 1):  # a 5-10% difference: alternate the two, 4 rounds each, and take medians
        rounds = {"fused": [], "foreach": []}
        for _ in range(4):
            for adam in rounds:
                agent, _, step = sac_step(k, device)
                if adam == "foreach":
                    agent.actor_opt = torch.optim.Adam(agent.actor.parameters(), lr=agent.config.policy_lr,
                                                       foreach=True)
                    agent.critic_opt = torch.optim.Adam(agent.critic.parameters(), lr=agent.config.q_lr,
                                                        foreach=True)
                    agent.alpha_opt = torch.optim.Adam([agent.log_alpha], lr=agent.config.alpha_lr, foreach=True)
                rounds[adam].append(per_update_ms(step, device, calls=60 if k > 1 else 400))
        for adam, times in rounds.items():
            results[f"SAC K={k} {adam} Adam, median of 4 alternating"] = float(np.median(times))

    agent, buffer, _ = sac_step(29, device)
    compiled = torch.compile(agent.update)
    start = time.perf_counter()
    compiled(buffer.sample(256))
    results["SAC K=29 torch.compile: compile s"] = time.perf_counter() - start
    results["SAC K=29 torch.compile"] = per_update_ms(lambda: compiled(buffer.sample(256)), device)

    if device == "cpu":
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        results["SAC K=29 1 thread"] = per_update_ms(sac_step(29, device)[2], device)
        torch.set_num_threads(threads)

    out = {"date": datetime.datetime.now().isoformat(timespec="minutes"), "device": device,
           "torch": torch.__version__, "threads": torch.get_num_threads(), "ms_per_update": results}
    print(json.dumps(out, indent=2))
    if args.out:
        args.out.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
