"""Where tiMe's proposals at the nearest train MDPs point in an episode's first steps: for each of
some train tasks, the mean task value of the ``act_nearest`` train MDPs nearest the embedding tiMe
acts on at a few steps, and how far the halfcheetah runs from its target velocity there.

On halfcheetah-29 the zero embedding that opens an episode lies nearest fast train MDPs, so on the
slowest MDPs proposals at them from the first step set the cheetah running (docs/presets.md,
"Proposals at the nearest train MDPs"). One episode per task, at the evaluate phase's seed, for
each ``--after`` (tiMe's ``act_nearest_after``); the run folder is read, never written. For the
velocity families (halfcheetah's ``reward_velocity``).

Run from the repo root, on an idle machine, on a run whose model keeps its train MDPs' embeddings:

    python bench/nearest_trace.py RUN --tasks 0 0.054 0.107 0.161 0.214 --after 0 1 [--steps 0 50 150]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sac  # noqa: E402
import tiMe  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.run import Run  # noqa: E402


def trace(run: Run, model: tiMe.TiMe, tasks: list[float], steps: list[int]) -> dict:
    """One episode on each task up to the last of ``steps``: its return so far, and at each step
    the nearest train MDPs' mean task value and the mean |v - v*| over the 50 steps up to it."""
    config = run.config
    train_tasks = np.asarray(config["train_tasks"])[run.distilled_rows]
    agent = tiMe.ZeroShotAgent(model, len(tasks), run.seed("evaluate"))
    envs = sac.make_vector_env(config["env_id"], [{config["parameter"]: t} for t in tasks])
    obs, _ = envs.reset(seed=run.seed("evaluate"))
    returns, errors, nearest = np.zeros(len(tasks)), [], []
    while len(errors) <= max(steps):
        nearest.append(train_tasks[agent.nearest_train_mdps(agent.embedding()).numpy()].mean(1))
        actions = agent.act(obs)
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        over = terminations | truncations
        if over.any():
            raise BadInput(f"an episode ended at step {len(errors)}: give --steps below the episode's length")
        errors.append(-infos["reward_velocity"])
        agent.observe(obs, actions, rewards, next_obs, over)
        returns += rewards
        obs = next_obs
    envs.close()
    errors = np.asarray(errors)
    return {"returns": returns, **{step: (nearest[step], errors[max(0, step - 49):step + 1].mean(0)) for step in steps}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--tasks", type=float, nargs="+", required=True, help="train task values to trace")
    parser.add_argument("--after", type=int, nargs="+", default=[0, 1], help="act_nearest_after values")
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 50, 150], help="steps to report at")
    args = parser.parse_args()
    try:
        run = Run.open(args.run, "cpu", lock=False)
        model = run.model()
        if not model.bcq_heads or not model.config.act_nearest or model.train_embeddings is None:
            raise BadInput(f"{args.run}: its tiMe proposes at no train MDPs (act_nearest 0, or no embeddings kept)")
        if min(args.after) < 0 or min(args.steps) < 0:
            raise BadInput("--after and --steps take 0 or more")
        for after in args.after:
            model.config = replace(model.config, act_nearest_after=after)
            result = trace(run, model, args.tasks, args.steps)
            print(f"act_nearest_after {after}: return over steps 0-{max(args.steps)} "
                  f"{np.round(result['returns'], 1).tolist()}")
            for step in args.steps:
                near, error = result[step]
                print(f"  step {step}: nearest train MDPs' mean v* {np.round(near, 2).tolist()}, "
                      f"|v - v*| {np.round(error, 2).tolist()}")
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
