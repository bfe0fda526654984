"""tiMe acting with G_S's proposals also drawn at the train MDPs nearest the inferred embedding.

On halfcheetah-29's validation MDPs G_S proposes well at the buffer embeddings of the train MDPs
beside a held-out MDP and badly at the MDP's own (bench/validation_proposals.py,
docs/known-limits.md). An agent can use that at test without knowing the MDP: the train MDPs'
buffer embeddings are known, so it can let G_S propose at the ``nearest`` of them closest (in
embedding distance) to the embedding it inferred from its context, beside the inferred one, and
rank every candidate by Q_S at the inferred embedding. Each variant is rolled out zero-shot on the
run's validation and train tasks as ``bmrl evaluate`` rolls tiMe out and scored against their
teachers (bench/validation_scores.py); ``--nearest 0`` with the run's candidates is the run's own
agent and reproduces its evaluation. The run folder is read, never written.

Run from the repo root, on an idle machine, on an evaluated run with validation MDPs:

    python bench/nearest_proposals.py RUN --nearest 0 2 4 [--candidates 100] [--no-own] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from validation_scores import require_validation, validation_scores  # noqa: E402

import tiMe  # noqa: E402
from bmrl.diagnostics import buffer_embeddings  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.evaluation import method_episodes  # noqa: E402
from bmrl.run import Run  # noqa: E402


class NearestTrainProposals(tiMe.ZeroShotAgent):
    """The zero-shot agent with an equal share of its candidates proposed at each of the ``nearest``
    ``anchors`` [K, embedding] closest to the inferred embedding (and, with ``own``, at the inferred
    one), every candidate ranked by Q_S at the inferred embedding."""

    def __init__(self, model: tiMe.TiMe, n_envs: int, seed: int, anchors: torch.Tensor, nearest: int, own: bool):
        super().__init__(model, n_envs, seed)
        self.anchors, self.nearest, self.own = anchors, nearest, own

    def propose(self, obs, embedding, n):
        closest = torch.cdist(embedding, self.anchors).topk(self.nearest, largest=False).indices  # [N, nearest]
        at = ([embedding] if self.own else []) + [self.anchors[closest[:, i]] for i in range(self.nearest)]
        propose = super().propose
        return torch.cat([propose(obs, e, n // len(at)) for e in at], 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--nearest", type=int, nargs="+", default=[0, 2], help="train MDPs proposed at (variants)")
    parser.add_argument("--candidates", type=int, default=None, help="candidates per step in all (the run's)")
    parser.add_argument("--no-own", action="store_true", help="propose at the nearest train MDPs only")
    parser.add_argument("--out", type=Path, default=None, help="JSON lines file to append each result to")
    args = parser.parse_args()
    try:
        run = Run.open(args.run, "cpu", lock=False)
        require_validation(run)
        if args.no_own and 0 in args.nearest:
            raise BadInput("--no-own with --nearest 0 proposes nowhere")
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    model = run.model()
    if args.candidates:
        model.config = replace(model.config, act_candidates=args.candidates)
    every = run.batches_as_distilled()
    anchors = buffer_embeddings(model, [every[k] for k in run.distilled_rows], seed=run.seed("diagnose"))
    episodes = method_episodes("tiMe", None, run.config)
    for nearest in args.nearest:
        agent = partial(NearestTrainProposals, anchors=anchors, nearest=nearest, own=not args.no_own)
        start = time.perf_counter()
        scores = validation_scores(run, model, episodes, agent)
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes")
        result = {"run": str(args.run), "date": now,
                  "nearest": nearest, "own": not args.no_own, "candidates": model.config.act_candidates,
                  "episodes": episodes, "seconds": round(time.perf_counter() - start), **scores}
        print(f"nearest {nearest} (own {'yes' if result['own'] else 'no'}, {result['candidates']} candidates): "
              f"validation {scores['validation']:.3f}, train {scores['train']:.3f}  ({result['seconds']} s)")
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
