"""The paper's toy experiment (section 5.1) over several seeds: `bmrl run point` per seed, then a
table of tiMe's and Batch SAC's normalized scores (reference: the oracle, SAC trained from scratch
on that MDP with the collect budget), Batch SAC's value estimate against its actual discounted
return, and the wall time of every phase.

    python bench/toy_seeds.py --seeds 0 1 2 [--preset default] [--out bench/results/toy_seeds.json]

Runs go to runs/bench-point-<preset>-s<seed>/ and are resumed if already there; a run evaluated
before the oracle existed gets it with `bmrl evaluate RUN --oracle`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bmrl import report  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--out", default=None, help="write the summary as JSON here")
    args = parser.parse_args()
    per_seed = []
    for seed in args.seeds:
        run = ROOT / "runs" / f"bench-point-{args.preset}-s{seed}"
        subprocess.run(["bmrl", "run", "point", "--preset", args.preset, "--seed", str(seed), "--out", str(run)],
                       check=True, stdout=subprocess.DEVNULL)
        if not any(r["method"] == "oracle" for r in report.load_results(run)):
            subprocess.run(["bmrl", "evaluate", str(run), "--oracle"], check=True, stdout=subprocess.DEVNULL)
        rows = report.score_rows(run)
        walls = json.loads((run / "phases.json").read_text())
        per_seed.append({"seed": seed, "rows": rows, "wall_s": {k: v["wall_s"] for k, v in walls.items()},
                         "machine": walls["collect"].get("machine", "machine not recorded")})

    tasks = sorted({r["task"] for r in per_seed[0]["rows"]})
    machines = ", ".join(sorted({s["machine"] for s in per_seed}))  # phases.json's, where a phase ran
    print(f"point, preset {args.preset}, seeds {args.seeds}, {machines}, "
          f"{datetime.now():%Y-%m-%d}")
    print("| task | tiMe return | tiMe normalized | Batch SAC return | Batch SAC normalized | teacher return "
          "| oracle return | random return | Batch SAC value estimate at s0 | Batch SAC discounted return |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    summary = {"preset": args.preset, "seeds": args.seeds, "machine": machines, "tasks": {}}

    def stat(method, task, key):
        values = [r[key] for s in per_seed for r in s["rows"]
                  if r["method"] == method and np.isclose(r["task"], task) and r.get(key) is not None]
        return (float(np.mean(values)), float(np.std(values))) if values else None  # e.g. no oracle on a sweep task

    for task in tasks:
        cells = {f"{m}_{k}": stat(m, task, k) for m in ("tiMe", "batch_sac", "teacher", "oracle", "random")
                 for k in ("return_mean", "normalized")}
        cells["value"] = stat("batch_sac", task, "value_estimate")
        cells["discounted"] = stat("batch_sac", task, "discounted_return_mean")
        summary["tasks"][f"{task:.4f}"] = cells
        fmt = lambda c: "–" if c is None else f"{c[0]:.2f} ± {c[1]:.2f}"  # noqa: E731
        print(f"| {task:.3f} | {fmt(cells['tiMe_return_mean'])} | {fmt(cells['tiMe_normalized'])} | "
              f"{fmt(cells['batch_sac_return_mean'])} | {fmt(cells['batch_sac_normalized'])} | "
              f"{fmt(cells['teacher_return_mean'])} | {fmt(cells['oracle_return_mean'])} | "
              f"{fmt(cells['random_return_mean'])} | "
              f"{fmt(cells['value'])} | {fmt(cells['discounted'])} |")
    phases = per_seed[0]["wall_s"].keys()
    walls = {p: (float(np.mean([s["wall_s"][p] for s in per_seed])), float(np.std([s["wall_s"][p] for s in per_seed])))
             for p in phases}
    summary["wall_s"] = walls
    print("wall time per phase (s, mean ± std over seeds): "
          + ", ".join(f"{p} {m:.0f} ± {sd:.0f}" for p, (m, sd) in walls.items())
          + f"; total {sum(m for m, _ in walls.values()):.0f}")
    if args.out:
        Path(args.out).write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
