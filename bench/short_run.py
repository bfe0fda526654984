"""A run folder of the ``default`` preset on a short budget, for the bench scripts that time phases.

Not a script: ``bench/groups.py`` and ``bench/allocator.py`` import it.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bmrl.run import Run  # noqa: E402


def prepare(family: str, mdps: int, name: str, steps: int, updates: int, learning_starts: int,
            distill_updates: int | None = None, groups: int = 1) -> Run:
    """A fresh runs/NAME of ``family``'s default preset at seed 0: ``steps`` env steps per MDP in
    collect (and the oracle), the first ``min(learning_starts, steps // 2)`` of them random, one
    evaluation at the end; ``updates`` for the teachers and the merged baselines (at their
    equal-compute minibatches); ``distill_updates`` for tiMe (and context_bcq, which has its budget)
    where given."""
    out = ROOT / "runs" / name
    shutil.rmtree(out, ignore_errors=True)
    run = Run.prepare(family, mdps, "default", 0, "cpu", out, groups=groups)
    phases = run.config["phases"]
    phases["collect"].update(total_steps=steps, learning_starts=min(learning_starts, steps // 2), eval_every=steps)
    teacher = phases["extract"]["teacher"]
    (teacher["bcq"] if teacher["kind"] == "bcq" else teacher)["updates"] = updates
    phases["extract"]["batch_sac"]["updates"] = updates
    if "bcq_merged" in phases["extract"]:
        phases["extract"]["bcq_merged"]["updates"] = updates
    if distill_updates is not None:
        phases["distill"]["updates"] = distill_updates
    run.write("config.json", run.config)
    return run
