"""Does tiMe fail to start a task, or fail to keep at it? One policy acts for an episode's first T
steps and another for the rest, on a run's train tasks.

"tiMe, then the teacher": if the teacher still earns its return after T steps of tiMe, tiMe left the
MDP in a state the teacher recovers from. "the teacher, then tiMe": if tiMe earns the teacher's
return once the teacher has started the episode, what tiMe lacks is the start. tiMe keeps building
its context from every transition, the teacher's included. 2 episodes per task from the diagnose
phase's seed (or ``--seed``); the returns of the tasks in ``--band`` are printed one by one. Only train tasks:
nothing here looks at a test task. Reads the run folder, writes nothing.

    python bench/episode_start.py RUN [--model FILE] [--steps 10 30 100] [--band 0.7 0.95] [--seed S]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402, F401  (registers the bmrl/ envs)
import pipeline  # noqa: E402
import tiMe  # noqa: E402


class Handover:
    """``first`` acts for the first ``steps`` steps of every episode, ``then`` after; both see every
    transition."""

    def __init__(self, first, then, steps: int, n_envs: int):
        self.first, self.then, self.steps = first, then, steps
        self.step = np.zeros(n_envs, int)

    def act(self, obs: np.ndarray) -> np.ndarray:
        # only the policies that act are asked: the teacher's candidates draw on torch's global
        # generator, so a policy alone acts exactly as in the diagnosis
        early = self.step < self.steps
        if early.all() or not early.any():
            return (self.first if early.all() else self.then).act(obs)
        return np.where(early[:, None], self.first.act(obs), self.then.act(obs))

    def observe(self, obs, actions, rewards, next_obs, episode_over) -> None:
        self.first.observe(obs, actions, rewards, next_obs, episode_over)
        self.then.observe(obs, actions, rewards, next_obs, episode_over)
        self.step = np.where(np.asarray(episode_over), 0, self.step + 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--model", type=Path, default=None,
                        help="a tiMe model file (default: the run's); it acts as its own file says, "
                        "not as the run's config.json")
    parser.add_argument("--steps", type=int, nargs="+", default=[10, 30, 100])
    parser.add_argument("--band", type=float, nargs=2, default=[0.7, 0.95], help="tasks to show one by one")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=None, help="the rollouts' seed (default: the diagnose phase's)")
    args = parser.parse_args()
    run = pipeline.Run.open(args.run, "cpu")
    model = tiMe.load_model(args.model) if args.model else run.model()
    teachers = run.weights("teachers", "teachers/teachers.safetensors", tiMe.load_teachers, run.config["mdps"])
    config = run.config
    seed = run.seed("diagnose") if args.seed is None else args.seed
    tasks = np.asarray(config["train_tasks"])
    rows, band = list(range(len(tasks))), (tasks > args.band[0]) & (tasks < args.band[1])
    env_kwargs = [{config["parameter"]: t} for t in tasks]
    teacher = lambda: tiMe.MemorylessPolicy(lambda o: teachers.act(o, rows))  # noqa: E731
    agent = lambda: tiMe.ZeroShotAgent(model, len(tasks), seed)  # noqa: E731
    print(f"{args.model or args.run}; band v* = {np.round(tasks[band], 3).tolist()}")
    for name, first, then in (("the teacher alone", teacher, teacher), ("tiMe alone", agent, agent),
                              ("tiMe, then the teacher", agent, teacher), ("the teacher, then tiMe", teacher, agent)):
        for steps in (0,) if first is then else args.steps:
            result = tiMe.run_episodes(Handover(first(), then(), steps, len(tasks)), config["env_id"], env_kwargs,
                                       args.episodes, seed)
            returns = result["returns"].mean(1)
            velocity = result["mean_velocity"].mean(1) if "mean_velocity" in result else np.full(len(tasks), np.nan)
            label = name if first is then else f"{name} after {steps} steps"
            print(f"{label:<40} train return {returns.mean():7.1f}; band {np.round(returns[band], 1).tolist()}, "
                  f"velocity {np.round(velocity[band], 2).tolist()}", flush=True)


if __name__ == "__main__":
    main()
