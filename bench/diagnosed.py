"""A finished run's tiMe beside its diagnosis, for the bench scripts that roll tiMe out on the train
tasks and score it against the teachers there.

Not a script: ``bench/test_context.py``, ``bench/identification.py`` and ``bench/teachers_against.py``
import it.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402, F401  (registers the bmrl/ envs)
import tiMe  # noqa: E402
from bmrl.run import Run  # noqa: E402


@dataclass
class Diagnosed:
    """A run, the tiMe model to roll out, and each row of its eval/diagnosis.json: returns per train task."""

    run: Run
    model: tiMe.TiMe
    rows: dict[str, np.ndarray]

    @property
    def env_kwargs(self) -> list[dict]:
        """One env's keyword per train task: env i is train task i."""
        return [{self.run.config["parameter"]: t} for t in self.run.config["train_tasks"]]

    def vs_teacher(self, returns: np.ndarray) -> np.ndarray:
        """Per task, (return - random) / (teacher - random); NaN where the teacher is no better than random."""
        teacher, random = self.rows["teacher"], self.rows["random"]
        gap = np.where(teacher - random > 1e-9, teacher - random, np.nan)
        return (returns - random) / gap

    def below_halfway(self, returns: np.ndarray) -> int:
        """Tasks whose return is below halfway from random to the teacher."""
        return int((returns < (self.rows["teacher"] + self.rows["random"]) / 2).sum())

    def score(self, returns: np.ndarray) -> str:
        """The train return, its mean share of the teachers' and the tasks below halfway, as one line."""
        return (f"train return {returns.mean():8.1f}  vs teacher {np.nanmean(self.vs_teacher(returns)):5.2f}  "
                f"below halfway {self.below_halfway(returns)}/{len(returns)}")


def diagnosis_rows(path: Path) -> dict[str, np.ndarray]:
    """Each policy's returns per train task in the run's eval/diagnosis.json."""
    return {row["policy"]: np.asarray(row["returns"])
            for row in json.loads((path / "eval" / "diagnosis.json").read_text())["rows"]}


def open_diagnosed(path: Path, model_file: Path | None = None) -> Diagnosed:
    """The run at ``path`` on the CPU, with its own tiMe or the one in ``model_file``."""
    run = Run.open(path, "cpu")
    model = tiMe.load_model(model_file) if model_file else run.model()
    return Diagnosed(run, model, diagnosis_rows(path))
