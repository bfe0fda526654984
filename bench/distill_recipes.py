"""Distillation recipes compared on one run's buffers and teachers: what each keeps of its teachers.

For each recipe (overrides of the run's ``distill`` settings), from the same seed: the distillation
on the train part of what the run's teachers learnt from (``Run.teacher_batches``), the fidelity on
the held-out part (``diagnostics.fidelity``) and the diagnosis on the train tasks (``diagnostics.diagnosis``:
the teacher, tiMe with parts swapped for the teacher's, tiMe as tested). Nothing here looks at a test
task: recipes are chosen on the train tasks. The run folder is read, never written.

Run from the repo root, on an idle machine:

    python bench/distill_recipes.py RUN --recipe NAME '{"updates": 30000}' [--recipe ...] [--out FILE]

A recipe named ``run`` with ``{}`` is the run's own settings.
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
import sac  # noqa: E402
import tiMe  # noqa: E402
from bmrl import diagnostics  # noqa: E402
from bmrl.progress import PrintProgress  # noqa: E402
from bmrl.run import Run  # noqa: E402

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
    run = Run.open(args.run, "cpu")
    batches = run.teacher_batches()
    _, _, max_action = run.spaces()
    teachers = run.weights("teachers", "teachers/teachers.safetensors", tiMe.load_teachers, run.config["mdps"])
    base = tiMe.TiMeConfig(**run.config["phases"]["distill"])
    for name, overrides in args.recipe:
        config = replace(base, **json.loads(overrides))
        seed = run.seed("distill")
        train, held_out = diagnostics.split_holdout(batches, config.holdout_fraction, seed)
        start = time.perf_counter()
        curve: list[dict] = []
        model = tiMe.train(train, teachers, max_action, config, seed, "cpu",
                           lambda update, info, curve=curve: curve.append({"update": update, **info}))
        wall = time.perf_counter() - start
        kept = diagnostics.fidelity(model, teachers, held_out, train, run.config["train_tasks"], seed)
        diagnosis = diagnostics.diagnosis(run, model, teachers, train, held_out, PrintProgress(lambda _: None),
                                          args.episodes)
        result = {"recipe": name, "overrides": json.loads(overrides), "run": str(args.run),
                  "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"),
                  "threads": torch.get_num_threads(), "distill_s": round(wall, 1),
                  "final_losses": curve[-1], "fidelity": kept["mean"], "probe_r2": kept["probe"]["r2_buffer"],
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
        if args.save:
            args.save.mkdir(parents=True, exist_ok=True)
            tiMe.save_model(model, args.save / f"{name}.safetensors")
            sac.write_atomic(args.save / f"{name}.json", json.dumps(diagnosis).encode())
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
