"""How a run's train-task return splits between episodes that fail outright and the rest.

On halfcheetah an episode either runs or stalls (the cheetah stands, or lies, near velocity 0 and
earns about what a random policy earns), so a mean over two episodes per task hides which of the
two a policy's loss is. For each run and method, over the train tasks of ``eval/results.json``: the
share of episodes below halfway from the random policy's to the task's teacher's mean return, and
the teacher-normalized score of the other episodes (``report.failure_split``, which `bmrl report`
applies to the diagnosis's per-task means). Reads the run folders, writes nothing.

    python bench/stalls.py RUN [RUN ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import report  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    args = parser.parse_args()
    for run in args.runs:
        episodes: dict[str, dict[float, list[float]]] = {}
        for row in report.load_results(run):
            if row["split"] == "train":
                episodes.setdefault(row["method"], {})[row["task"]] = row["returns"]
        tasks = sorted(episodes["teacher"])
        print(f"{run}: {len(tasks)} train tasks")
        for method, per_task in episodes.items():
            returns, random, teacher = [], [], []
            for task in tasks:
                returns += per_task[task]
                random += [float(np.mean(episodes["random"][task]))] * len(per_task[task])
                teacher += [float(np.mean(episodes["teacher"][task]))] * len(per_task[task])
            failed, rest = report.failure_split(returns, random, teacher)
            print(f"   {method:<12} failed episodes {failed:.2f}   the others vs teacher "
                  + ("-" if rest is None else f"{rest:.2f}"))


if __name__ == "__main__":
    main()
