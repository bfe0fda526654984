"""What a finished run's tiMe kept of its teachers, measured again with today's ``tiMe.fidelity``.

A run's model/fidelity.json holds the measures of the tree that distilled it; this applies the
current ones (e.g. ``generator_spread``) to its saved model, on the same held-out transitions and
with the same seed as the distill phase. Reads the run folders, writes nothing.

    python bench/fidelity.py RUN [RUN ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import pipeline  # noqa: E402
import tiMe  # noqa: E402

COLUMNS = ("generator_error", "generator_teacher_to_average", "generator_spread", "generator_teacher_spread",
           "q_agreement", "q_regret")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+")
    args = parser.parse_args()
    for path in args.runs:
        run = pipeline.Run.open(path, "cpu")
        model = run.model()
        teachers = run.weights("teachers", "teachers/teachers.safetensors", tiMe.load_teachers, run.config["mdps"])
        seed = run.seed("distill")
        train, held_out = tiMe.split_holdout(run.distilled_batches(), model.config.holdout_fraction, seed)
        mean = tiMe.fidelity(model, teachers, held_out, train, run.config["train_tasks"], seed)["mean"]
        print(f"{path}: " + ", ".join(f"{name} {mean[name]:.3g}" for name in COLUMNS if name in mean), flush=True)


if __name__ == "__main__":
    main()
