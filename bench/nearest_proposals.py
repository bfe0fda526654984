"""tiMe acting with G_S's proposals also drawn at the train MDPs nearest the inferred embedding
(tiMe's ``act_nearest``), at other values than the run's.

On halfcheetah-29's validation MDPs G_S proposes well at the buffer embeddings of the train MDPs
beside a held-out MDP and badly at the MDP's own (bench/validation_proposals.py,
docs/known-limits.md). With ``act_nearest`` N, G_S proposes an equal share of the candidates at the
inferred embedding and at the N train MDPs' embeddings closest to it, all ranked by Q_S at the
inferred one; with ``--after`` A, only once the episode has A transitions (tiMe's
``act_nearest_after``). Each pair of values is rolled out zero-shot on the run's validation and
train tasks as ``bmrl evaluate`` rolls tiMe out and scored against their teachers (bench/validation_scores.py); the
run's own value with the run's candidates reproduces its evaluation. A model saved before tiMe kept
its train MDPs' embeddings gets the diagnosis's buffer embeddings of its distilled MDPs. The run
folder is read, never written.

Run from the repo root, on an idle machine, on an evaluated run with validation MDPs:

    python bench/nearest_proposals.py RUN --nearest 0 2 4 [--after 0 20] [--candidates 100] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from validation_scores import require_validation, validation_scores  # noqa: E402

from bmrl.diagnostics import buffer_embeddings  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.evaluation import method_episodes  # noqa: E402
from bmrl.run import Run  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--nearest", type=int, nargs="+", default=[0, 2], help="train MDPs proposed at (variants)")
    parser.add_argument("--after", type=int, nargs="+", default=None,
                        help="transitions in the episode before proposing at them (variants; the run's)")
    parser.add_argument("--candidates", type=int, default=None, help="candidates per step in all (the run's)")
    parser.add_argument("--out", type=Path, default=None, help="JSON lines file to append each result to")
    args = parser.parse_args()
    try:
        run = Run.open(args.run, "cpu", lock=False)
        require_validation(run)
        model = run.model()
        candidates = args.candidates or model.config.act_candidates
        most = min(candidates - 1, len(run.distilled_rows))
        if not all(0 <= n <= most for n in args.nearest):
            raise BadInput(f"--nearest takes 0 to {most} (below the candidates per step, at most the train MDPs)")
        afters = args.after or [model.config.act_nearest_after]
        if min(afters) < 0:
            raise BadInput("--after takes 0 or more transitions")
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    model.config = replace(model.config, act_candidates=candidates, act_nearest=0)
    if model.train_embeddings is None:  # saved before tiMe kept them
        every = run.batches_as_distilled()
        model.train_embeddings = buffer_embeddings(model, [every[k] for k in run.distilled_rows],
                                                   seed=run.seed("diagnose"))
    episodes = method_episodes("tiMe", None, run.config)
    for nearest, after in [(n, a) for n in args.nearest for a in (afters if n else afters[:1])]:
        model.config = replace(model.config, act_nearest=nearest, act_nearest_after=after)
        start = time.perf_counter()
        scores = validation_scores(run, model, episodes)
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes")
        result = {"run": str(args.run), "date": now, "nearest": nearest, "after": after,
                  "candidates": model.config.act_candidates, "episodes": episodes,
                  "seconds": round(time.perf_counter() - start), **scores}
        print(f"nearest {nearest} after {after} ({result['candidates']} candidates): "
              f"validation {scores['validation']:.3f}, train {scores['train']:.3f}  ({result['seconds']} s)",
              flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
