"""The device session's script: is the GPU path correct, and how fast is it?

1. Correctness: batched SAC and BCQ (K = 4, HalfCheetah sizes) start from the same weights on the
   CPU and on ``--device``, take 50 updates on the very same minibatches and noise (drawn on the CPU,
   then copied), and their weights are compared: close, not identical (different kernels).
2. Throughput: ``bench/sac_throughput.py`` (fp32, and bf16 at hidden 128) and ``bench/update_variants.py``
   on ``--device``.
3. End to end: ``bmrl run halfcheetah --mdps 4 --preset smoke`` on ``--device``.

Run from the repo root on a GPU machine:  python bench/gpu_check.py --device cuda --out-dir $OUT
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from random_data import random_batches  # noqa: E402

import bcq  # noqa: E402
import sac  # noqa: E402

K, OBS_DIM, ACT_DIM, SIZE, UPDATES = 4, 17, 6, 5_000, 50


def max_relative_difference(a: torch.nn.Module, b: torch.nn.Module) -> float:
    worst = 0.0
    for x, y in zip(a.state_dict().values(), b.state_dict().values()):
        worst = max(worst, float((x - y.cpu()).abs().max() / x.abs().max().clamp(min=1e-8)))
    return worst


def same_updates(cpu_agent: torch.nn.Module, device: str, sample) -> float:
    """Run UPDATES identical updates on the CPU agent and a copy on ``device``; weight difference."""
    device_agent = copy.deepcopy(cpu_agent).to(device)
    for _ in range(UPDATES):
        batch = sample()
        cpu_agent.update(batch)
        device_agent.update({key: value.to(device) for key, value in batch.items()})
    return max_relative_difference(cpu_agent, device_agent)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--out-dir", type=Path, default=Path("."))
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    batches = random_batches(K, SIZE, OBS_DIM, ACT_DIM, termination_rate=0.05)
    buffer = sac.ReplayBuffer.from_batches(batches)
    agent = sac.SAC(K, OBS_DIM, ACT_DIM, -np.ones(ACT_DIM), np.ones(ACT_DIM), sac.SACConfig(hidden=128))
    result = {"device": args.device, "torch": torch.__version__,
              "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None,
              "sac_max_relative_weight_difference": same_updates(agent, args.device, lambda: buffer.sample(256))}
    config = bcq.BCQConfig(hidden1=128, hidden2=128, vae_hidden=128)
    teacher = bcq.BCQ(K, OBS_DIM, ACT_DIM, 1.0, config)
    sampler = bcq.BatchSampler(batches)
    result["bcq_max_relative_weight_difference"] = same_updates(
        teacher, args.device, lambda: sampler.sample(config.batch_size, config, teacher.generator.latent_dim))
    print(json.dumps(result, indent=2), flush=True)
    (args.out_dir / "gpu_correctness.json").write_text(json.dumps(result, indent=2) + "\n")
    bf16 = ["--precision", "bf16", "--widths", "128"]
    for script, name, extra in (("sac_throughput.py", "sac_throughput", []),
                                ("sac_throughput.py", "sac_throughput_bf16", bf16),
                                ("update_variants.py", "update_variants", [])):
        subprocess.run([sys.executable, str(ROOT / "bench" / script), "--device", args.device, *extra,
                        "--out", str(args.out_dir / f"{name}_{args.device}.json")], check=True)
    subprocess.run(["bmrl", "run", "halfcheetah", "--mdps", "4", "--preset", "smoke", "--device", args.device,
                    "--out", str(args.out_dir / "smoke-run")], check=True)


if __name__ == "__main__":
    main()
