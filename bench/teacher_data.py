"""Which part of a run's data its BCQ teachers learn to act from: the whole buffer, or its later part.

A collect buffer is the collecting SAC's whole history, in order: on halfcheetah's middle targets
its first half stands (the SAC learns to run after 30-40k of its 60k steps). For the chosen train
MDPs, BCQ teachers with the run's settings are trained on the whole batch and on its last
``--recent`` share, from the same seed, and rolled out ``--episodes`` times per task; next to the
collecting SAC's last evaluation and the run's own teachers (``eval/results.json``). Train tasks
only. Reads the run folder, writes nothing but ``--out``.

    python bench/teacher_data.py RUN --tasks 14 15 16 17 [--recent 0.5] [--episodes 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import bcq  # noqa: E402
from bmrl import report  # noqa: E402
from bmrl.run import Run, recent  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--tasks", type=int, nargs="+", required=True, help="train MDP indices")
    parser.add_argument("--recent", type=float, default=0.5, help="share of each buffer, from its end")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="JSON lines file to append the result to")
    args = parser.parse_args()
    run = Run.open(args.run, "cpu")
    config = run.config
    batches = run.buffers()
    _, _, max_action = run.spaces()
    settings = bcq.BCQConfig(**config["phases"]["extract"]["teacher"]["bcq"])
    tasks = [config["train_tasks"][k] for k in args.tasks]
    env_kwargs = [{config["parameter"]: t} for t in tasks]
    seed = run.seed("teachers")
    chosen = [batches[k] for k in args.tasks]
    later = [recent(b, args.recent) for b in chosen]
    result = {"run": str(args.run), "date": datetime.date.today().isoformat(), "threads": torch.get_num_threads(),
              "tasks": tasks, "recent": args.recent, "episodes": args.episodes}
    for name, data in (("whole buffer", chosen), (f"last {args.recent:g}", later)):
        start = time.perf_counter()
        agent = bcq.train(data, max_action, settings, seed)
        returns = bcq.evaluate(agent, config["env_id"], env_kwargs, args.episodes, run.seed("evaluate"))
        result[name] = {"returns": returns.tolist(), "train_s": round(time.perf_counter() - start, 1)}
    sac_last = []  # curves/task_XX.csv: the collecting SAC's evaluations
    for k in args.tasks:
        with open(args.run / "curves" / f"task_{k:02d}.csv") as f:
            sac_last.append(float(list(csv.DictReader(f))[-1]["eval_return"]))
    result["collecting SAC, last evaluation"] = sac_last
    records = {(r["method"], r["task"]): r["return_mean"] for r in report.load_results(args.run)
               if r["split"] == "train"}
    result["run's teachers"] = [records[("teacher", t)] for t in tasks]
    result["random"] = [records[("random", t)] for t in tasks]
    names = ["collecting SAC, last evaluation", "run's teachers", "whole buffer", f"last {args.recent:g}", "random"]
    print("task     " + "".join(f"{n[:22]:>24s}" for n in names))
    for i, t in enumerate(tasks):
        values = [result[n]["returns"][i] if isinstance(result[n], dict) else result[n][i] for n in names]
        print(f"{t:<8.4g} " + "".join(f"{v:24.1f}" for v in values))
    print("mean     " + "".join(f"{np.mean(result[n]['returns'] if isinstance(result[n], dict) else result[n]):24.1f}"
                                for n in names))
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
