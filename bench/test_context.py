"""Which context tiMe acts on at test: the episode's last transitions, or all of them.

f pools a context by the mean of its transitions' features, so "tiMe, buffer embedding" in the
diagnosis is tiMe on a context of 512 buffer transitions. Acting on the whole episode so far
(``test_context`` "episode") gives it a context that grows the same way, from its own transitions;
the last ``--sizes`` transitions (``test_context_size``) forget how the episode began. The same
saved model acts each way on a run's train tasks (2 episodes each, the diagnose phase's seed or
``--seeds``), first on its own context size (``context_size``); ``vs teacher`` is normalised per
task against the teacher and random rows of the run's eval/diagnosis.json, then the mean. Only train
tasks: nothing here looks at a test task. Reads the run folders, writes nothing.

With ``--held``, one more row acts on the whole episode but holds each embedding until the episode's
transitions have doubled (renewed after 1, 2, 4, 8, ... of them). On halfcheetah-29 a fixed
neighbour's embedding costs tiMe nothing, but one that moves to a neighbour's and back at every step
costs it (``bench/embedding_curve.py --moving`` of commit eae6090, a script deleted since; archive:
"Does an embedding that moves cost by moving?"), so fewer, better-founded moves may keep more of the
episode's start.

    python bench/test_context.py RUN... [--model FILE] [--seeds S...] [--sizes N...] [--episodes 2] [--no-recent]
        [--held]
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch
from diagnosed import open_diagnosed  # first: it puts the repo root on sys.path

import tiMe
from bmrl import evaluation


class HeldAgent(tiMe.ZeroShotAgent):
    """tiMe on the whole episode so far, each env's embedding renewed only when its episode's
    transitions number a power of two, and held in between."""

    def __init__(self, model: tiMe.TiMe, n_envs: int, seed: int):
        super().__init__(model, n_envs, seed)
        self.held = torch.zeros(n_envs, model.config.embedding_dim)

    def embedding(self) -> torch.Tensor:
        seen = self.seen[:, 0].long()
        renew = (seen & (seen - 1)) == 0  # 0 (the zero embedding), 1, 2, 4, ...
        self.held = torch.where(renew[:, None], super().embedding(), self.held)
        return self.held


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--model", type=Path, default=None,
                        help="a tiMe model file (default: each run's); it acts as its own file says, "
                        "not as the run's config.json")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="rollout seeds (default: the diagnose phase's)")
    parser.add_argument("--sizes", type=int, nargs="*", default=[],
                        help="also act on the episode's last N transitions, for each N")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--no-recent", action="store_true",
                        help="act on the whole episode only, not also on the model's own context size")
    parser.add_argument("--held", action="store_true",
                        help="also on the whole episode, each embedding held until the transitions double")
    args = parser.parse_args()
    for path in args.runs:
        diagnosed = open_diagnosed(path, args.model)
        run, model, config, env_kwargs = diagnosed.run, diagnosed.model, diagnosed.run.config, diagnosed.env_kwargs
        for seed in args.seeds or [run.seed("diagnose")]:
            contexts = [*([] if args.no_recent else [("recent", 0)]), *(("recent", n) for n in args.sizes),
                        ("episode", 0), *([("held", 0)] if args.held else [])]
            for context, size in contexts:
                model.config = replace(model.config, test_context="episode" if context == "held" else context,
                                       test_context_size=size)
                name = f"last {model.config.recent_context_size}" if context == "recent" else context
                agent = (HeldAgent if context == "held" else tiMe.ZeroShotAgent)(model, len(env_kwargs), seed)
                returns = evaluation.run_episodes(agent, config["env_id"], env_kwargs, args.episodes, seed)["returns"]
                returns = returns.mean(1)
                print(f"{args.model or path} seed {seed} context {name:<8} {diagnosed.score(returns)}", flush=True)


if __name__ == "__main__":
    main()
