"""Distillation recipes compared on one run's buffers and teachers: what each keeps of its teachers.

For each recipe (overrides of the run's ``distill`` settings), from the same seed: the distillation
on the train part of what the run's distilled MDPs' teachers learnt from (``Run.teacher_batches``),
the fidelity on the held-out part (``diagnostics.fidelity``) and the diagnosis on those MDPs
(``diagnostics.diagnosis``: the teacher, tiMe with parts swapped for the teacher's, tiMe as tested).
On a run with validation MDPs, the recipe is then rolled out zero-shot on the validation and train
tasks as ``bmrl evaluate`` rolls tiMe out, and scored against their teachers (``validation_scores``):
recipes are chosen on the validation MDPs, never on a test task. A recipe with no overrides, or
with acting settings alone (``run.ACTING``: no new distillation), is the run's own model.
The run folder is read, never written.

Run from the repo root, on an idle machine:

    python bench/distill_recipes.py RUN --recipe NAME '{"updates": 30000}' [--recipe ...] [--out FILE]

A recipe named ``run`` with ``{}`` is the run's own model.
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

import sac  # noqa: E402
import tiMe  # noqa: E402
from bmrl import diagnostics  # noqa: E402
from bmrl.errors import BadInput  # noqa: E402
from bmrl.evaluation import method_episodes  # noqa: E402
from bmrl.progress import PrintProgress  # noqa: E402
from bmrl.run import ACTING, Run  # noqa: E402

HEADLINE = ("q_agreement", "q_regret", "q_ranking_error", "generator_error", "generator_teacher_to_average",
            "generator_spread", "generator_teacher_spread", "perturbation_error", "perturbation_size")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--recipe", nargs=2, action="append", metavar=("NAME", "JSON"), required=True)
    parser.add_argument("--episodes", type=int, default=1, help="episodes per train task in the diagnosis")
    parser.add_argument("--out", type=Path, default=None, help="JSON lines file to append each result to")
    parser.add_argument("--save", type=Path, default=None,
                        help="folder to keep each recipe's model and diagnosis in (NAME.safetensors, NAME.json)")
    args = parser.parse_args()
    try:
        run = Run.open(args.run, "cpu", lock=False)
        recipes = parsed_recipes(args.recipe)
        base = tiMe.TiMeConfig(**run.config["phases"]["distill"])
        configs = {name: replace(base, **overrides) for name, overrides in recipes}
        validated = bool(run.config.get("validation_tasks"))
        if validated:
            require_validation(run)
    except (TypeError, ValueError) as e:  # an override TiMeConfig does not take, or a bad value
        print(f"error: a --recipe's overrides: {e}", file=sys.stderr)
        sys.exit(2)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    rows = run.distilled_rows  # not the validation MDPs
    every = run.teacher_batches()
    batches = [every[k] for k in rows]
    _, _, max_action = run.spaces()
    teachers = run.teachers(rows)
    seed = run.seed("distill")
    for name, overrides in recipes:
        config = configs[name]
        train, held_out = diagnostics.split_holdout(batches, config.holdout_fraction, seed)
        start = time.perf_counter()
        curve: list[dict] = []
        if set(overrides) <= set(ACTING):
            model = run.model()
            model.config = replace(model.config, **overrides)
        else:
            model = tiMe.train(train, teachers, max_action, config, seed, "cpu",
                               lambda update, info, curve=curve: curve.append({"update": update, **info}))
        wall = time.perf_counter() - start
        kept = diagnostics.fidelity(model, teachers, held_out, train, [run.config["train_tasks"][k] for k in rows],
                                    seed)
        diagnosis = diagnostics.diagnosis(run, model, teachers, train, held_out, PrintProgress(lambda _: None),
                                          args.episodes)
        result = {"recipe": name, "overrides": overrides, "run": str(args.run),
                  "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"),
                  "threads": torch.get_num_threads(), "distill_s": round(wall, 1),
                  "final_losses": curve[-1] if curve else None, "fidelity": kept["mean"],
                  "probe_r2": kept["probe"]["r2_buffer"],
                  "diagnosis": {row["policy"]: {k: row[k] for k in ("return_mean", "vs_teacher", "mean_velocity")
                                                if k in row} for row in diagnosis["rows"]},
                  "fidelity_at_visits": diagnosis.get("fidelity_at_visits", [])}
        line = ", ".join(f"{k} {kept['mean'][k]:.3g}" for k in HEADLINE if k in kept["mean"])
        print(f"{name}: {wall:.0f} s; {line}; probe R² {kept['probe']['r2_buffer']:.3f}")
        for row in diagnosis["rows"]:
            print(f"   {row['policy']:<32} return {row['return_mean']:8.1f}  vs teacher {row['vs_teacher']:.2f}")
        for row in result["fidelity_at_visits"]:
            print(f"   {row['states']:<32} {row['tasks']:3d} tasks: distance to data {row['distance_to_data']:.2f}, "
                  f"|G_S - G_j|² {row['generator_error']:.3g}, Q_S picks Q_j's action {row['q_agreement']:.2f}")
        if validated:
            episodes = method_episodes("tiMe", None, run.config)
            result["zero_shot"] = validation_scores(run, model, episodes)
            print(f"   zero-shot vs teachers: validation {result['zero_shot']['validation']:.3f}, "
                  f"train {result['zero_shot']['train']:.3f} ({episodes} episodes per task)")
        if args.save:
            args.save.mkdir(parents=True, exist_ok=True)
            tiMe.save_model(model, args.save / f"{name}.safetensors")
            sac.write_atomic(args.save / f"{name}.json", json.dumps(diagnosis).encode())
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
