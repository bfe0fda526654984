"""Throughput of the batched SAC update: one K-task model against a Python loop over K lone agents.

For each network width (hidden 64, 128 and 256) and K = 1, 16, 29 tasks (obs_dim 17, act_dim 6: the
HalfCheetah sizes; minibatch 256 per task; a random fixed buffer of 10k transitions per task) it
reports agent-updates per second, i.e. K gradient steps per second of ``sac.SAC(K, ...)``, against K
separate ``sac.SAC(1, ...)`` models updated one after the other, each on its own minibatch. The
minibatch sampling is timed with the update, as in ``sac.train_batch``. It also reports the GFLOP/s of
a 2048x2048 float32 matmul and an estimate of the FLOPs of one update, to compare the two.
``--precision bf16`` runs both sides with ``SACConfig(precision="bf16")``, the pipeline's
``--precision bf16``.

Run from the repo root:
  python bench/sac_throughput.py [--device cpu|cuda] [--precision fp32|bf16] [--widths 128] [--quick] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from random_data import random_batches  # noqa: E402

import sac  # noqa: E402
from bmrl.machine import machine  # noqa: E402

OBS_DIM, ACT_DIM, BATCH, BUFFER_SIZE = 17, 6, 256, 10_000
WIDTHS, KS = (256, 128, 64), (1, 16, 29)


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed(step, device: str, min_time: float, warmup: int) -> float:
    """Calls of ``step`` per second: ``warmup`` calls, then as many as fit in ``min_time`` seconds."""
    for _ in range(warmup):
        step()
    sync(device)
    calls, start = 0, time.perf_counter()
    while True:
        step()
        calls += 1
        if calls % 4 == 0 or device == "cpu":  # on a GPU, check the clock (and sync) less often
            sync(device)
            elapsed = time.perf_counter() - start
            if elapsed >= min_time:
                return calls / elapsed


def update_flops(hidden: int) -> float:
    """FLOPs of one agent's update: a linear layer costs 2*B*in*out forward and 4*B*in*out backward.
    Target: actor fwd + 2 target critics fwd; critic loss: 2 critics fwd+bwd; actor loss: actor
    fwd+bwd and 2 critics fwd+bwd (the critics' weight gradients are computed there too)."""
    critic = (OBS_DIM + ACT_DIM) * hidden + hidden * hidden + hidden
    actor = OBS_DIM * hidden + hidden * hidden + hidden * 2 * ACT_DIM
    return BATCH * (2 * actor + 2 * 2 * critic + 2 * 6 * critic + 6 * actor + 2 * 6 * critic)


def matmul_gflops(device: str, min_time: float) -> float:
    a, b = (torch.randn(2048, 2048, device=device) for _ in range(2))
    return timed(lambda: a @ b, device, min_time, warmup=3) * 2 * 2048**3 / 1e9


def bench_cell(device: str, hidden: int, k: int, min_time: float, warmup: int, precision: str) -> dict:
    config = sac.SACConfig(hidden=hidden, batch_size=BATCH, precision=precision)
    low, high = -np.ones(ACT_DIM), np.ones(ACT_DIM)
    batches = random_batches(k, BUFFER_SIZE, OBS_DIM, ACT_DIM, termination_rate=0.01)
    torch.manual_seed(0)

    agent = sac.SAC(k, OBS_DIM, ACT_DIM, low, high, config).to(device)
    buffer = sac.ReplayBuffer.from_batches(batches, device)
    batched = k * timed(lambda: agent.update(buffer.sample(BATCH)), device, min_time, warmup)

    lone = [(sac.SAC(1, OBS_DIM, ACT_DIM, low, high, config).to(device),
             sac.ReplayBuffer.from_batches([b], device)) for b in batches]

    def loop_step():
        for lone_agent, lone_buffer in lone:
            lone_agent.update(lone_buffer.sample(BATCH))

    # A round of the loop is K updates; at large K a shorter clock still times several rounds.
    loop_time = min_time if k * hidden < 16 * 256 else min_time / 2
    loop = k * timed(loop_step, device, loop_time, max(1, warmup // 2))
    flops = update_flops(hidden)
    return {"device": device, "precision": precision, "hidden": hidden, "k": k,
            "batched_ups": batched, "loop_ups": loop,
            "speedup": batched / loop, "gflop_per_update": flops / 1e9,
            "batched_gflops": batched * flops / 1e9}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--precision", default="fp32", choices=sac.PRECISIONS)
    parser.add_argument("--widths", type=int, nargs="+", default=list(WIDTHS), help="hidden sizes to time")
    parser.add_argument("--quick", action="store_true", help="short timings (about 0.3 s a cell)")
    parser.add_argument("--out", default=None, help="also write the results as JSON to this file")
    args = parser.parse_args()
    min_time, warmup = (0.3, 2) if args.quick else (3.0, 5)

    info = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "torch": torch.__version__, "threads": torch.get_num_threads(), "machine": machine("cpu"),
            "device_name": torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu",
            "batch": BATCH, "obs_dim": OBS_DIM, "act_dim": ACT_DIM, "min_time_s": min_time,
            "loadavg_1min_start": os.getloadavg()[0]}  # another busy process spoils CPU timings
    print(", ".join(f"{key} {value}" for key, value in info.items()), flush=True)
    info["matmul_2048_gflops"] = matmul_gflops(args.device, min(min_time, 2.0))
    print(f"matmul 2048x2048 float32: {info['matmul_2048_gflops']:.1f} GFLOP/s", flush=True)

    header = ("device", "precision", "hidden", "K", "batched agent-upd/s", "loop agent-upd/s", "speed-up",
              "batched GFLOP/s (est.)")
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header), flush=True)
    rows = []
    for hidden in args.widths:
        for k in KS:
            r = bench_cell(args.device, hidden, k, min_time, warmup, args.precision)
            rows.append(r)
            print(f"| {r['device']} | {args.precision} | {hidden} | {k} | {r['batched_ups']:.0f} | "
                  f"{r['loop_ups']:.0f} | {r['speedup']:.2f}x | {r['batched_gflops']:.1f} |", flush=True)
    info["loadavg_1min_end"] = os.getloadavg()[0]
    print(f"load average (1 min): {info['loadavg_1min_start']:.2f} at start, "
          f"{info['loadavg_1min_end']:.2f} at end")
    if args.out:
        Path(args.out).write_text(json.dumps({**info, "results": rows}, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
