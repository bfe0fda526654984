"""tiMe's train-task return against the number of G_S proposals it ranks per step.

Acting BCQ's way, tiMe draws ``act_candidates`` actions from G_S (then xi_S) and keeps the one Q_S
values most. Where G_S only sometimes proposes the actions that make the cheetah run, more
candidates give Q_S more chances to find one. For each run and candidate count: tiMe as tested
(zero embedding, then its own context) on the run's train tasks, from the evaluate phase's seed,
scored per task against the teachers' mean return and the random policy's from ``eval/results.json``
(``report.failure_split`` gives the share of failed tasks). Only train tasks: nothing here looks at
a test task. Reads the run folders, writes nothing.

    python bench/candidates.py RUN [RUN ...] [--candidates 10 50] [--episodes 2]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402, F401  (registers the bmrl/ envs)
import tiMe  # noqa: E402
from bmrl import evaluation, report  # noqa: E402
from bmrl.run import Run  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--candidates", nargs="+", type=int, default=[10, 50])
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args()
    for path in args.runs:
        run = Run.open(path, "cpu")
        config, tasks, seed = run.config, run.config["train_tasks"], run.seed("evaluate")
        model = run.model()
        means: dict[str, dict[float, float]] = {}
        for row in report.load_results(path):
            if row["split"] == "train":
                means.setdefault(row["method"], {})[row["task"]] = row["return_mean"]
        teacher = [means["teacher"][t] for t in tasks]
        random = [means["random"][t] for t in tasks]
        for n in args.candidates:
            model.config = replace(model.config, act_candidates=n)
            result = evaluation.run_episodes(tiMe.ZeroShotAgent(model, len(tasks), seed), config["env_id"],
                                             [{config["parameter"]: t} for t in tasks], args.episodes, seed)
            returns = result["returns"].mean(1)
            scores = [report.normalized_score(r, low, high) for r, low, high in zip(returns, random, teacher)]
            failed, rest = report.failure_split(list(returns), random, teacher)
            print(f"{path.name}: {n:3d} candidates   train return {returns.mean():7.1f}   vs teachers "
                  f"{np.mean([s for s in scores if s is not None]):.2f}   failed tasks {failed:.2f}   the rest "
                  + ("-" if rest is None else f"{rest:.2f}"), flush=True)


if __name__ == "__main__":
    main()
