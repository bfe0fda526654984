"""Does tiMe act better as tested when its embedding is moved onto the curve of buffer embeddings?

On halfcheetah-29 seed 1 (AMD EPYC) tiMe given its MDP's buffer embedding keeps 0.96 of its teachers
and as tested 0.85. ``bench/identification.py`` put the loss at the episode's first 10-30 steps,
whose embeddings (of 1-30 of tiMe's own transitions) each name a nearby MDP but lie 0.6-0.7
neighbour distances off the curve through the train MDPs' buffer embeddings, where the heads were
fitted; a neighbour's buffer embedding itself costs nothing. If lying off the curve is what loses,
acting on the nearest point of that curve should win the start back.

The curve is the polyline through the train MDPs' buffer embeddings (mean over 512 buffer contexts,
as the diagnosis's), in the order of their task. Rows, on the run's train tasks (2 episodes each, the
diagnose phase's seed or ``--seeds``):

- tiMe as tested (the zero embedding at the first step, then its own transitions);
- the same, each embedding moved onto the curve through every train MDP's buffer embedding;
- the same, onto the curve with the task's own MDP left out (its neighbours joined directly), so
  that the right answer is not on the curve, as for a task no MDP was trained on.

The last row is the fair one: on a train task the full curve holds the exact answer. With
``--moving``, two other rows instead ask whether an embedding that moves along the curve costs by
moving:

- tiMe on its own MDP's buffer embedding all episode (the diagnosis's "tiMe, buffer embedding");
- tiMe on its own MDP's or a neighbour's buffer embedding, drawn anew at every step (own with
  probability 1/2, else the one above or below; a neighbour's embedding fixed all episode costs
  nothing, so what this row loses is the moving).

``vs teacher`` is normalised per task against the teacher and random rows of the run's
eval/diagnosis.json, then the mean. Only train tasks: nothing here looks at a test task. Reads the
run folders, writes nothing.

    python bench/embedding_curve.py RUN... [--model FILE] [--seeds S...] [--episodes 2] [--moving]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from diagnosed import open_diagnosed  # first: it puts the repo root on sys.path

import tiMe


def onto_curve(embedding: torch.Tensor, curve: torch.Tensor) -> torch.Tensor:
    """The nearest point to each embedding [N, E] on the polyline through ``curve`` ([K, E], or one
    polyline per embedding [N, K, E]), K >= 2."""
    start = curve[..., :-1, :]
    step = curve[..., 1:, :] - start
    offset = embedding[:, None] - start
    along = ((offset * step).sum(-1) / (step * step).sum(-1).clamp(min=1e-12)).clamp(0, 1)
    points = start + along[..., None] * step
    nearest = (embedding[:, None] - points).norm(dim=-1).argmin(1)
    return points[torch.arange(len(embedding)), nearest]


class OnCurveAgent(tiMe.ZeroShotAgent):
    """tiMe as tested, each informed env's embedding moved onto ``curve`` (the zero embedding of an
    episode's first step is left as it is)."""

    def __init__(self, model: tiMe.TiMe, n_envs: int, seed: int, curve: torch.Tensor):
        super().__init__(model, n_envs, seed)
        self.curve = curve

    def embedding(self) -> torch.Tensor:
        inferred = super().embedding()
        return torch.where(self.informed()[:, None], onto_curve(inferred, self.curve), inferred)


class MovingAgent(tiMe.ZeroShotAgent):
    """tiMe on a buffer embedding drawn anew at every step for env i (train MDP ``position[i]`` on the
    curve): its own with probability 1 - ``move``, else a neighbour's on the curve, either side
    where it has two."""

    def __init__(self, model: tiMe.TiMe, n_envs: int, seed: int, curve: torch.Tensor, position: np.ndarray,
                 move: float):
        super().__init__(model, n_envs, seed)
        self.curve, self.position, self.move = curve, torch.as_tensor(position), move
        self.draws = torch.Generator().manual_seed(seed)

    def embedding(self) -> torch.Tensor:
        moves = torch.rand(self.n, generator=self.draws) < self.move
        side = torch.where(torch.rand(self.n, generator=self.draws) < 0.5, -1, 1)
        at = self.position + moves * side
        at = torch.where((at < 0) | (at >= len(self.curve)), self.position - moves * side, at)
        return self.curve[at]


def ways_to_act(model: tiMe.TiMe, curve: torch.Tensor, left_out: torch.Tensor, position: np.ndarray,
                moving: bool) -> dict:
    """Each row's agent for a rollout seed; ``position[i]`` is where train task i lies on ``curve``."""
    k = len(curve)
    if moving:
        return {"its own buffer embedding": lambda seed: MovingAgent(model, k, seed, curve, position, 0.0),
                "own or a neighbour's, each step": lambda seed: MovingAgent(model, k, seed, curve, position, 0.5)}
    return {"as tested": lambda seed: tiMe.ZeroShotAgent(model, k, seed),
            "onto the curve": lambda seed: OnCurveAgent(model, k, seed, curve),
            "onto the curve, own MDP left out": lambda seed: OnCurveAgent(model, k, seed, left_out)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--model", type=Path, default=None, help="a tiMe model file (default: each run's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="rollout seeds (default: the diagnose phase's)")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--moving", action="store_true",
                        help="instead, tiMe on its own buffer embedding, fixed and moving to a neighbour's")
    args = parser.parse_args()
    for path in args.runs:
        diagnosed = open_diagnosed(path, args.model)
        run, model, config = diagnosed.run, diagnosed.model, diagnosed.run.config
        train, _ = tiMe.split_holdout(run.teacher_batches(), model.config.holdout_fraction, run.seed("distill"))
        order = np.argsort(config["train_tasks"])
        own = tiMe.buffer_embeddings(model, train, seed=run.seed("diagnose"))
        curve = own[order]
        k = len(own)
        # env i is train task i; its curve without its own MDP
        left_out = torch.stack([curve[order != i] for i in range(k)])
        ways = ways_to_act(model, curve, left_out, np.argsort(order), args.moving)
        for seed in args.seeds or [run.seed("diagnose")]:
            for label, agent_at in ways.items():
                agent = agent_at(seed)
                returns = tiMe.run_episodes(agent, config["env_id"], diagnosed.env_kwargs, args.episodes,
                                            seed)["returns"].mean(1)
                print(f"{args.model or path} seed {seed} {label:<33} {diagnosed.score(returns)}", flush=True)


if __name__ == "__main__":
    main()
