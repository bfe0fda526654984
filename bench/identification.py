"""How well tiMe names its MDP as tested, and what a wrong name costs it.

The diagnosis separates "tiMe, buffer embedding" (the MDP given) from "tiMe as tested" (the MDP
inferred from the episode's own transitions). Where the two differ, either the inference is off or
the heads are sensitive to a small error in it. Three measures on a run's train tasks tell which:

1. **Identification over an episode.** tiMe acts as tested (zero embedding, then every transition
   of the episode so far); at some steps of each train task's first episode, its embedding is read
   as the train MDP whose buffer embedding (mean over 512 buffer contexts, as the diagnosis's) lies
   nearest. Reported: the mean and largest distance of that MDP from the true one, in train-task
   spacings, and the share of tasks read exactly; and how far the embedding lies from that nearest
   buffer embedding, in units of the mean distance between neighbouring MDPs' buffer embeddings
   (off the buffer embeddings' curve, the heads act on an embedding they were not fitted near).
2. **A neighbour's embedding.** tiMe acting on the buffer embedding of the train MDP one spacing
   above (the top one: below) instead of its own. Its return against its own embedding's says how
   much one spacing of error costs.
3. **The start.** tiMe acting as tested for an episode's first T steps, then on its own buffer
   embedding (``--handover``): if it earns what the buffer embedding earns, the episode is not lost
   to what the first T steps' contexts said. Where it is lost, two more rows tell whether the first
   T steps left the cheetah in a state no policy recovers from (tiMe as tested for T steps, then the
   MDP's own teacher) or whether tiMe's own first actions lose it (the teacher for T steps, then
   tiMe as tested, its context holding the teacher's transitions).

With ``--per-task``, measure 1 is also printed task by task, beside what tiMe as tested and on its
buffer embedding earn there in the run's diagnosis: whether the tasks whose early readings are
furthest off are the ones that lose.

``vs teacher`` is normalised per task against the teacher and random rows of the run's
eval/diagnosis.json, then the mean, at the diagnose phase's seed. Only train tasks. Reads the run
folders, writes nothing.

    python bench/identification.py RUN... [--model FILE] [--episodes 2] [--handover 10 30] [--per-task]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from diagnosed import open_diagnosed  # first: it puts the repo root on sys.path

import tiMe
from bmrl import diagnostics, evaluation

STEPS = (1, 3, 10, 30, 100, 199)


class RecordingAgent(tiMe.ZeroShotAgent):
    """tiMe as tested, keeping the embedding each env's first episode acted on at ``STEPS`` (NaN
    where that episode ended before)."""

    def __init__(self, model: tiMe.TiMe, n_envs: int, seed: int):
        super().__init__(model, n_envs, seed)
        self.steps, self.first_over = np.zeros(n_envs, dtype=int), np.zeros(n_envs, dtype=bool)
        self.recorded = {step: torch.full((n_envs, model.config.embedding_dim), float("nan")) for step in STEPS}

    def act(self, obs: np.ndarray) -> np.ndarray:
        actions = super().act(obs)
        for step, kept in self.recorded.items():
            now = torch.as_tensor((self.steps == step) & ~self.first_over)
            kept[now] = self.last_embedding[now]
        return actions

    def observe(self, obs, actions, rewards, next_obs, episode_over) -> None:
        super().observe(obs, actions, rewards, next_obs, episode_over)
        self.steps += 1
        self.first_over |= np.asarray(episode_over)


class GivenAfter(diagnostics.PartSwapAgent):
    """For the first ``steps`` steps of every episode one way of acting, then another: ``first`` and
    ``then`` each "tested" (tiMe on the episode's context), "given" (tiMe on the given embedding) or
    "teacher" (the MDP's own teacher). The context grows from every step's transition either way."""

    def __init__(self, model: tiMe.TiMe, teachers: tiMe.Teachers, embedding: torch.Tensor, steps: int, seed: int,
                 first: str = "tested", then: str = "given"):
        super().__init__(model, teachers, list(range(len(embedding))), embedding=embedding, seed=seed)
        self.handover, self.steps = steps, torch.zeros(len(embedding), dtype=torch.long)
        self.first, self.then = first, then

    def phase(self) -> list[str]:
        return [self.first if step < self.handover else self.then for step in self.steps.tolist()]

    def embedding(self) -> torch.Tensor:
        given = torch.tensor([way == "given" for way in self.phase()])
        return torch.where(given[:, None], self.fixed_embedding, tiMe.ZeroShotAgent.embedding(self))

    def act(self, obs: np.ndarray) -> np.ndarray:
        actions = super().act(obs)
        taught = [i for i, way in enumerate(self.phase()) if way == "teacher"]
        if taught:
            actions[taught] = self.teachers.act(obs[taught], taught)
        return actions

    def observe(self, obs, actions, rewards, next_obs, episode_over) -> None:
        super().observe(obs, actions, rewards, next_obs, episode_over)
        self.steps = torch.where(torch.as_tensor(np.asarray(episode_over)), 0, self.steps + 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--model", type=Path, default=None, help="a tiMe model file (default: each run's)")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--handover", type=int, nargs="*", default=[10, 30],
                        help="also act as tested for this many steps, then on the MDP's buffer embedding")
    parser.add_argument("--per-task", action="store_true",
                        help="also each task's readings beside its diagnosis rows")
    args = parser.parse_args()
    for path in args.runs:
        diagnosed = open_diagnosed(path, args.model)
        run, model = diagnosed.run, diagnosed.model
        teachers = run.weights("teachers", "teachers/teachers.safetensors", tiMe.load_teachers, run.config["mdps"])
        train, _ = diagnostics.split_holdout(run.teacher_batches(), model.config.holdout_fraction, run.seed("distill"))
        seed, config = run.seed("diagnose"), run.config
        own = diagnostics.buffer_embeddings(model, train, seed=seed)
        k = len(own)
        env_kwargs = diagnosed.env_kwargs
        name = args.model or path

        recording = RecordingAgent(model, k, seed)
        returns = evaluation.run_episodes(recording, config["env_id"], env_kwargs, args.episodes, seed)["returns"]
        returns = returns.mean(1)
        print(f"{name}: tiMe as tested, train return {returns.mean():.1f}, "
              f"vs teacher {np.nanmean(diagnosed.vs_teacher(returns)):.2f}", flush=True)
        spacing = (own[1:] - own[:-1]).norm(dim=1).mean()
        readings = {}
        for step, embedding in recording.recorded.items():
            reached = ~torch.isnan(embedding[:, 0])
            if not reached.any():  # every first episode ended before this step
                continue
            distances = torch.cdist(embedding[reached], own)
            nearest, read = distances.min(1)
            error = np.abs(read.numpy() - np.arange(k)[reached.numpy()])
            readings[step] = np.full(k, np.nan)
            readings[step][reached.numpy()] = error
            print(f"   step {step:4d}: read {error.mean():5.2f} spacings off (at most {error.max()}), "
                  f"exact on {np.mean(error == 0):.2f}, {(nearest / spacing).mean():5.2f} neighbour "
                  f"distances from the nearest buffer embedding ({int(reached.sum())} tasks)")
        if args.per_task:
            print("   task  as tested  buffer embedding  spacings off at step " + " / ".join(map(str, readings)))
            tested, given = (diagnosed.vs_teacher(diagnosed.rows[policy])
                             for policy in ("tiMe as tested", "tiMe, buffer embedding"))
            for i, task in enumerate(config["train_tasks"]):
                print(f"   {task:5.3f}  {tested[i]:9.2f}  {given[i]:16.2f}  "
                      + " / ".join(f"{readings[step][i]:.0f}" for step in readings))

        neighbour = [i + 1 if i + 1 < k else i - 1 for i in range(k)]
        handovers = {"its own buffer embedding": (own, 0, "tested", "given"),
                     "a neighbour's": (own[neighbour], 0, "tested", "given")}
        for t in args.handover:
            handovers |= {f"as tested, its own after {t}": (own, t, "tested", "given"),
                          f"as tested, the teacher after {t}": (own, t, "tested", "teacher"),
                          f"the teacher, as tested after {t}": (own, t, "teacher", "tested")}
        for label, (embedding, steps, first, then) in handovers.items():
            agent = GivenAfter(model, teachers, embedding, steps, seed, first, then)
            returns = evaluation.run_episodes(agent, config["env_id"], env_kwargs, args.episodes, seed)["returns"]
            returns = returns.mean(1)
            print(f"   {label:<34} train return {returns.mean():8.1f}  "
                  f"vs teacher {np.nanmean(diagnosed.vs_teacher(returns)):5.2f}", flush=True)


if __name__ == "__main__":
    main()
