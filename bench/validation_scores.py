"""The score a recipe is chosen by: a model's zero-shot returns on one run's validation and train
tasks, each split's ratio of sums against the run's own teacher and random records.

The model is rolled out as ``bmrl evaluate`` rolls tiMe out (its tasks, seed and episodes), so the
run's own model gets the run's own returns; the test and sweep tasks' returns are dropped unread.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import tiMe  # noqa: E402
from bmrl import report  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.evaluation import evaluation_tasks, run_episodes, split_of  # noqa: E402
from bmrl.run import Run  # noqa: E402


def parsed_recipes(recipes: list[list[str]]) -> list[tuple[str, dict]]:
    """``--recipe NAME JSON`` pairs as (name, overrides); overrides that are not a JSON object: BadInput."""
    parsed = []
    for name, text in recipes:
        try:
            overrides = json.loads(text)
        except json.JSONDecodeError as e:
            raise BadInput(f"--recipe {name}: its overrides are not JSON ({e})") from None
        if not isinstance(overrides, dict):
            raise BadInput(f"--recipe {name}: its overrides must be a JSON object")
        parsed.append((name, overrides))
    return parsed


def require_validation(run: Run) -> None:
    """A run a recipe can be chosen on: evaluated, with validation MDPs."""
    run.require("evaluate")
    if not run.config.get("validation_tasks"):
        raise BadInput(f"{run.path} has no validation MDPs: make it with --validation-mdps K")


def validation_scores(run: Run, model: tiMe.TiMe, episodes: int) -> dict:
    """``{"validation": ..., "train": ..., "returns": {task: mean return}}`` of ``model`` acting zero-shot."""
    config = run.config
    tasks = evaluation_tasks(config)
    result = run_episodes(tiMe.ZeroShotAgent(model, len(tasks), run.seed("evaluate")), config["env_id"],
                          [{config["parameter"]: t} for t in tasks], episodes, run.seed("evaluate"))
    records = report.load_results(run.path)

    def reference(method: str, task: float) -> float:
        found = [r["return_mean"] for r in records if r["method"] == method and np.isclose(r["task"], task)]
        if not found:
            raise BadInput(f"{run.path}/eval/results.json has no {method} record at {task:g}: evaluate the run again")
        return found[0]

    scored = [(t, r) for t, r in zip(tasks, result["returns"]) if split_of(t, config) in ("validation", "train")]
    out = {"returns": {f"{t:.6g}": float(r.mean()) for t, r in scored}}
    for split in ("validation", "train"):
        chosen = [(t, r.mean()) for t, r in scored if split_of(t, config) == split]
        gains = sum(ret - reference("random", t) for t, ret in chosen)
        margin = sum(reference("teacher", t) - reference("random", t) for t, _ in chosen)
        out[split] = float(gains / margin)
    return out
