"""context_bcq recipes compared on one run's validation MDPs: the recipe is chosen where no method
trained, never on a test task.

For each recipe (overrides of the teachers' BCQ settings that context_bcq trains with, and under
"distill" of the distillation's settings it shares), from the run's own seed: context_bcq trained on
the run's distilled MDPs as the extract phase trains it, then rolled out zero-shot as ``bmrl
evaluate`` rolls it out (its tasks, seed and episodes), of which the validation and train tasks are
scored: each split's ratio of sums against the run's own teacher and random records
(eval/results.json), as the report scores it; the test and sweep tasks' returns are dropped unread.
A recipe whose overrides are empty is the run's own model, read, not trained again.
The run folder is read, never written.

Run from the repo root, on an idle machine, on an evaluated run with validation MDPs:

    python bench/context_bcq_recipes.py RUN --recipe run '{}' --recipe lr1e-3 '{"lr": 0.001}' [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from validation_scores import parsed_recipes, require_validation, validation_scores  # noqa: E402

import bcq  # noqa: E402
import tiMe  # noqa: E402
from bmrl import context_bcq  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.evaluation import method_episodes  # noqa: E402
from bmrl.run import Run  # noqa: E402


def trained(run: Run, overrides: dict) -> context_bcq.ContextBCQ:
    """context_bcq with ``overrides``, trained as the extract phase trains it."""
    if not overrides:
        return run.model("context_bcq baseline", "baselines/context_bcq.safetensors", context_bcq.load_model)
    overrides = dict(overrides)
    distill = replace(tiMe.TiMeConfig(**run.config["phases"]["distill"]), **overrides.pop("distill", {}))
    teacher = replace(bcq.BCQConfig(**run.config["phases"]["extract"]["teacher"]["bcq"]), **overrides)
    batches = run.teacher_batches()
    _, _, max_action = run.spaces()
    return context_bcq.train([batches[k] for k in run.distilled_rows], max_action, distill, teacher,
                             run.seed("context_bcq"), "cpu")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--recipe", nargs=2, action="append", metavar=("NAME", "JSON"), required=True)
    parser.add_argument("--out", type=Path, default=None, help="JSON lines file to append each result to")
    args = parser.parse_args()
    try:
        run = Run.open(args.run, "cpu", lock=False)
        require_validation(run)
        if "context_bcq" not in run.baselines:
            raise BadInput(f"{args.run} has no context_bcq (its teachers are not BCQ, or --baselines left it out)")
        recipes = parsed_recipes(args.recipe)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    episodes = method_episodes("context_bcq", None, run.config)
    for name, overrides in recipes:
        start = time.perf_counter()
        try:
            model = trained(run, overrides)
            train_s = time.perf_counter() - start
            got = validation_scores(run, model, episodes)
        except (TypeError, BadInput) as e:  # an override no settings class takes; a record missing
            print(f"error: --recipe {name}: {e}", file=sys.stderr)
            sys.exit(2)
        print(f"{name}: validation vs teachers {got['validation']:.3f}, train {got['train']:.3f} "
              f"({train_s:.0f} s training, {episodes} episodes per task)")
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps({"recipe": name, "overrides": overrides, "run": str(args.run),
                                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"),
                                    "threads": torch.get_num_threads(), "train_s": round(train_s, 1), **got}) + "\n")


if __name__ == "__main__":
    main()
