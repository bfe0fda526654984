"""Candidate speed-ups of the batched SAC update, each timed against the plain update.

K = 29 agents at the halfcheetah default preset's size (hidden 128, minibatch 256, obs 17, act 6),
on a random fixed buffer of 10k transitions per task; minibatch sampling is timed with the update.

- plain: ``sac.SAC.update`` as the pipeline runs it;
- fused Adam: the actor's and critics' Adam with ``fused=True``;
- bf16 autocast: the update under ``torch.autocast(device, torch.bfloat16)`` (numerics change);
- torch.compile: ``torch.compile(agent.update)`` (default mode; its compile time is reported);
- 1 thread: the plain update with ``torch.set_num_threads(1)``, for scale.

Run from the repo root, on an idle machine:  python bench/update_variants.py [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sac  # noqa: E402

K, OBS_DIM, ACT_DIM, HIDDEN, BATCH, BUFFER_SIZE = 29, 17, 6, 128, 256, 10_000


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


def fresh_agent(device: str) -> sac.SAC:
    torch.manual_seed(0)
    config = sac.SACConfig(hidden=HIDDEN, batch_size=BATCH)
    return sac.SAC(K, OBS_DIM, ACT_DIM, -np.ones(ACT_DIM), np.ones(ACT_DIM), config).to(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    device = args.device
    rng = np.random.default_rng(0)
    batches = [{"obs": rng.standard_normal((BUFFER_SIZE, OBS_DIM), dtype=np.float32),
                "actions": rng.uniform(-1, 1, (BUFFER_SIZE, ACT_DIM)).astype(np.float32),
                "rewards": rng.standard_normal(BUFFER_SIZE, dtype=np.float32),
                "next_obs": rng.standard_normal((BUFFER_SIZE, OBS_DIM), dtype=np.float32),
                "terminations": np.zeros(BUFFER_SIZE, np.float32),
                "truncations": np.zeros(BUFFER_SIZE, np.float32)} for _ in range(K)]
    buffer = sac.ReplayBuffer.from_batches(batches, device)
    results = {}

    agent = fresh_agent(device)
    results["plain"] = per_update_ms(lambda: agent.update(buffer.sample(BATCH)), device)

    agent = fresh_agent(device)
    agent.actor_opt = torch.optim.Adam(agent.actor.parameters(), lr=agent.config.policy_lr, fused=True)
    agent.critic_opt = torch.optim.Adam(agent.critic.parameters(), lr=agent.config.q_lr, fused=True)
    results["fused Adam"] = per_update_ms(lambda: agent.update(buffer.sample(BATCH)), device)

    agent = fresh_agent(device)

    def autocast_step():
        with torch.autocast(device, dtype=torch.bfloat16):
            agent.update(buffer.sample(BATCH))
    results["bf16 autocast"] = per_update_ms(autocast_step, device)

    agent = fresh_agent(device)
    compiled = torch.compile(agent.update)
    start = time.perf_counter()
    compiled(buffer.sample(BATCH))
    results["torch.compile: compile s"] = time.perf_counter() - start
    results["torch.compile"] = per_update_ms(lambda: compiled(buffer.sample(BATCH)), device)

    if device == "cpu":
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        agent = fresh_agent(device)
        results["1 thread"] = per_update_ms(lambda: agent.update(buffer.sample(BATCH)), device)
        torch.set_num_threads(threads)

    out = {"date": datetime.datetime.now().isoformat(timespec="minutes"), "device": device,
           "torch": torch.__version__, "threads": torch.get_num_threads(), "k": K, "hidden": HIDDEN,
           "batch": BATCH, "ms_per_update": results}
    print(json.dumps(out, indent=2))
    if args.out:
        args.out.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
