"""The per-MDP phases in one group against G groups on Ray: wall time of collect, extract and the
oracle, and Ray's own start-up, on a fixed short budget.

    python bench/groups.py [--family halfcheetah] [--mdps 8] [--groups 2] [--steps 3000] [--updates 1000] \
        [--oversubscribed] [--out bench/results/groups_cpu.json]

Two fresh run folders (runs/bench-groups-*) of the default preset with the collect (and oracle)
budget cut to ``--steps`` env steps per MDP and the teachers and merged baselines to ``--updates``.
One group runs serially at all the machine's threads (``torch.get_num_threads()``); G groups run as
Ray tasks of one CPU each, at threads / G each, so that neither side oversubscribes the cores (the
driver's own work, the merged baselines of extract, keeps all threads on both sides). The two sides
therefore differ in thread count, and their bytes are not compared here (a test compares the
engines at equal threads). Ray's start-up is timed first, on its own: ``ray.init`` and a first
task that imports the project. ``--oversubscribed`` adds the G groups on Ray once more at the
driver's thread count each, as a plain ``--engine ray`` runs them: what asking for more threads than
there are cores costs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import datetime
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import short_run  # noqa: E402

from bmrl import cluster, phases  # noqa: E402
from bmrl.machine import machine  # noqa: E402
from bmrl.progress import PrintProgress  # noqa: E402
from bmrl.run import Run  # noqa: E402


def ray_start_up() -> dict:
    start = time.perf_counter()
    ray = cluster.ray_module()
    ray.init(include_dashboard=False, log_to_driver=False)
    started = time.perf_counter()

    @ray.remote(num_cpus=1)
    def first_task() -> int:
        import bmrl.phases  # noqa: F401  (torch, gymnasium, MuJoCo and the project, as a group's task needs)
        return 1

    ray.get(first_task.remote())
    return {"ray_init_s": round(started - start, 2), "first_task_s": round(time.perf_counter() - started, 2)}


def prepared(args, groups: int, name: str = "") -> Run:
    return short_run.prepare(args.family, args.mdps, f"bench-groups-{args.family}-g{groups}{name}", args.steps,
                             args.updates, 1000, groups=groups)


def timed(run: Run) -> dict:
    progress = PrintProgress(lambda line: None)
    for phase in (phases.collect, phases.extract, phases.oracle):
        phase(run, progress)
    return {name: mark["wall_s"] for name, mark in run.done().items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", default="halfcheetah")
    parser.add_argument("--mdps", type=int, default=8)
    parser.add_argument("--groups", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--oversubscribed", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "groups_cpu.json")
    args = parser.parse_args()
    threads = torch.get_num_threads()
    result = {"machine": f"{machine('cpu')}, {threads} threads",
              "date": datetime.now().isoformat(timespec="seconds"), "command": " ".join(sys.argv),
              "family": args.family, "mdps": args.mdps, "steps": args.steps, "updates": args.updates}
    one = prepared(args, 1)  # before Ray starts: its daemons take some CPU
    result["serial_g1"] = {"threads": threads, "wall_s": timed(one)}
    print("1 group, serial", result["serial_g1"], flush=True)
    result["ray_start_up"] = ray_start_up()
    print("Ray start-up", result["ray_start_up"], flush=True)

    grouped = prepared(args, args.groups)
    grouped.engine = "ray"
    grouped.ray.threads = max(1, threads // args.groups)  # the driver keeps all threads for its own work
    result[f"ray_g{args.groups}"] = {"threads_per_task": grouped.ray.threads, "wall_s": timed(grouped)}
    print(f"{args.groups} groups, Ray", result[f"ray_g{args.groups}"], flush=True)
    if args.oversubscribed:
        crowded = prepared(args, args.groups, "-crowded")
        crowded.engine = "ray"  # each task at the driver's threads
        result[f"ray_g{args.groups}_driver_threads"] = {"threads_per_task": threads, "wall_s": timed(crowded)}
        print(f"{args.groups} groups, Ray, {threads} threads each", result[f"ray_g{args.groups}_driver_threads"],
              flush=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
