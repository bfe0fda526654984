"""Milliseconds per K = 29 update of the batched SAC and BCQ at the halfcheetah default sizes, and
with the budget cuts measured against them: SAC's minibatch 256 -> 128, BCQ's target proposals
10 -> 5 and BCQ's minibatch 100 -> 50.

``bench/update_variants.py``'s models and random buffers, fp32, freed memory kept as every phase keeps
it (``cluster.keep_freed_memory``), 40 timed updates after 5 untimed ones.

Run from the repo root, on an idle machine:  python bench/budget_cuts.py
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import update_variants  # noqa: E402

import cluster  # noqa: E402


def main() -> None:
    cluster.keep_freed_memory()
    for label, batch_size in (("SAC, minibatch 256 (default)", 256), ("SAC, minibatch 128", 128)):
        config = replace(update_variants.SAC_CONFIG, batch_size=batch_size)
        step = update_variants.sac_step(29, "cpu", config=config)[2]
        print(f"{label:<36} {update_variants.per_update_ms(step, 'cpu', 40):6.1f} ms", flush=True)
    for label, candidates, batch_size in (("BCQ, 10 target proposals (default)", 10, 100),
                                          ("BCQ, 5 target proposals", 5, 100), ("BCQ, minibatch 50", 10, 50)):
        config = replace(update_variants.BCQ_CONFIG, target_candidates=candidates, batch_size=batch_size)
        step = update_variants.bcq_step(29, "cpu", config=config)
        print(f"{label:<36} {update_variants.per_update_ms(step, 'cpu', 40):6.1f} ms", flush=True)


if __name__ == "__main__":
    main()
