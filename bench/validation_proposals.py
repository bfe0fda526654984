"""Where G_S's proposals go wrong on the validation MDPs: at the MDP's own embedding, or between MDPs.

The diagnosis's validation part ranks tiMe's candidates by each held-out MDP's own Q_j. Here the
same candidates come from G_S and xi_S conditioned on other embeddings: the buffer embeddings of the
two train MDPs beside the held-out one (half of the candidates at each), or their midpoint. Each set
is ranked by the held-out MDP's own Q_j, and the neighbours' also by Q_S at the MDP's own buffer
embedding (what an agent could do that proposes at the nearest train MDPs). If G_S proposes well at
its neighbours' embeddings but not at the held-out MDP's own, G_S does not interpolate between the
embeddings it was fitted on; if it proposes badly there too, the neighbours' teachers are the cause.
Each policy is scored per split as the diagnosis scores it: Σ(R - R_random) / Σ(R_teacher - R_random).
Also printed: how far each held-out MDP's buffer embedding lies from its neighbours' midpoint,
against their distance to each other. The run folder is read, never written.

Run from the repo root, on an idle machine, on a run with validation MDPs that is distilled:

    python bench/validation_proposals.py RUN [--episodes 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bmrl.diagnostics import PartSwapAgent, buffer_embeddings  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.evaluation import MemorylessPolicy, random_policy, run_episodes  # noqa: E402
from bmrl.run import Run  # noqa: E402


class ProposingElsewhere(PartSwapAgent):
    """The part-swap agent with G_S and xi_S proposing at ``at`` [N, P, embedding]: an equal share of
    the candidates at each of the P embeddings, whatever embedding ranks them."""

    def __init__(self, *args, at: torch.Tensor, **kwargs):
        super().__init__(*args, **kwargs)
        self.at = at

    def propose(self, obs, embedding, n):
        shares = self.at.unbind(1)
        return torch.cat([self.proposals_at(obs, e, n // len(shares)) for e in shares], 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None, help="JSON lines file to append the result to")
    args = parser.parse_args()
    try:
        run = Run.open(args.run, "cpu", lock=False)
        run.require("distill")
        held = run.validation_rows
        if not held:
            raise BadInput(f"{run.path} has no validation MDPs: make it with --validation-mdps K")
        if set(held) & {k + step for k in held for step in (-1, 1)}:
            raise BadInput(f"{run.path}: two validation MDPs are neighbours, so one has no train MDP beside it")
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    config, seed = run.config, run.seed("diagnose")
    every, model, teachers = run.batches_as_distilled(), run.model(), run.teachers(held)
    beside = [(k - 1, k + 1) for k in held]  # validation MDPs are never the ends
    own = buffer_embeddings(model, [every[k] for k in held], seed=seed)
    neighbours = torch.stack([buffer_embeddings(model, [every[a], every[b]], seed=seed) for a, b in beside])
    midpoint = neighbours.mean(1, keepdim=True)
    rows = list(range(len(held)))
    swap = lambda at, ranker: ProposingElsewhere(model, teachers, rows, ranker=ranker, embedding=own,  # noqa: E731
                                                 seed=seed, at=at)
    _, act_dim, max_action = run.spaces()
    policies = {
        "teacher": MemorylessPolicy(lambda o: teachers.act(o, rows)),
        "G_S at its own M, Q_j": swap(own[:, None], "teacher"),
        "G_S at the neighbours' M, Q_j": swap(neighbours, "teacher"),
        "G_S at the neighbours' midpoint, Q_j": swap(midpoint, "teacher"),
        "G_S at the neighbours' M, Q_S": swap(neighbours, "tiMe"),
        "random": random_policy(np.random.default_rng(seed), max_action, act_dim),
    }
    tasks = [config["train_tasks"][k] for k in held]
    env_kwargs = [{config["parameter"]: t} for t in tasks]
    returns = {}
    for name, policy in policies.items():
        returns[name] = run_episodes(policy, config["env_id"], env_kwargs, args.episodes, seed)["returns"].mean(1)
    margin = returns["teacher"] - returns["random"]
    off = (own - midpoint[:, 0]).norm(dim=-1) / (neighbours[:, 0] - neighbours[:, 1]).norm(dim=-1)
    result = {"run": str(args.run), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"),
              "tasks": tasks, "episodes": args.episodes, "own_embedding_off_midpoint": off.tolist(),
              "policies": {name: {"returns": r.tolist(),
                                  "vs_teacher": float((r - returns["random"]).sum() / margin.sum())}
                           for name, r in returns.items()}}
    print("own buffer embedding's distance to the neighbours' midpoint, in neighbour distances:",
          " ".join(f"{t:.3g}: {d:.2f}" for t, d in zip(tasks, off.tolist())))
    for name, row in result["policies"].items():
        print(f"{name:<40} vs teacher {row['vs_teacher']:5.2f}   per task {np.round(row['returns'], 1).tolist()}")
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
