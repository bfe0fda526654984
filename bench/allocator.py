"""Freed memory kept by glibc's malloc (``cluster.keep_freed_memory``) against malloc's defaults: the
time and the minor page faults of one update, and a short halfcheetah run end to end with its bytes.

1. One update, at the halfcheetah default preset's sizes (``bench/update_variants.py``'s SAC and BCQ
   at K = 29 and K = 1; tiMe's distillation at K = 29 on random teachers, ``bench/distill_throughput.py``):
   each side in a fresh process, alternated ``--rounds`` times; the median ms per update and the
   minor page faults per update (``getrusage``) over the timed updates alone.
2. End to end: collect, extract and distill of halfcheetah at ``--mdps`` MDPs, the default preset with
   the budget cut to ``--steps`` env steps per MDP, ``--updates`` teacher and baseline updates and
   ``--distill-updates`` distillation updates; once per side, each in a fresh process and a fresh run
   folder (runs/bench-allocator-*). The phases' wall times, and whether the two runs' buffers,
   teachers and model are the same bytes.

Run from the repo root, on an idle machine:

    python bench/allocator.py [--rounds 3] [--mdps 29] [--steps 6000] [--updates 1000] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
import distill_throughput  # noqa: E402
import short_run  # noqa: E402
import update_variants  # noqa: E402

import tiMe  # noqa: E402
from bmrl import cluster, phases  # noqa: E402
from bmrl.machine import machine  # noqa: E402
from bmrl.progress import PrintProgress  # noqa: E402

SIDES = ("default", "kept")
UPDATES = ("sac_k29", "bcq_k29", "sac_k1", "bcq_k1", "distill_k29")


def choose_side(side: str) -> None:
    """In a child process: keep freed memory, or leave malloc as it is (also in the phases)."""
    if side == "kept":
        assert cluster.keep_freed_memory(), "keep_freed_memory did not take effect here"
    cluster.keep_freed_memory = lambda: False


def faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def one_update(name: str, calls: int = 30) -> dict:
    """ms and faults per SAC or BCQ update (``sac_k29``, ``bcq_k1``, ...) after 5 of warm-up."""
    kind, k = name.split("_k")
    step = update_variants.sac_step(int(k), "cpu")[2] if kind == "sac" else update_variants.bcq_step(int(k), "cpu")
    for _ in range(5):
        step()
    before, start = faults(), time.perf_counter()
    for _ in range(calls):
        step()
    return {"ms": 1000 * (time.perf_counter() - start) / calls, "faults": (faults() - before) / calls}


def distill_update(updates: int = 400, every: int = 100) -> dict:
    """ms and faults per distillation update between the first progress report and the last."""
    batches = distill_throughput.random_batches(distill_throughput.SIZES["halfcheetah"])
    teachers, config = distill_throughput.teachers_and_config("halfcheetah", tiMe, "fp32", comparable=False)
    marks = []
    tiMe.train(batches, teachers, 1.0, replace(config, updates=updates), seed=0, progress_every=every,
               progress=lambda u, info: marks.append((u, time.perf_counter(), faults())))
    (u0, t0, f0), (u1, t1, f1) = marks[0], marks[-1]
    return {"ms": 1000 * (t1 - t0) / (u1 - u0), "faults": (f1 - f0) / (u1 - u0)}


def end_to_end(side: str, mdps: int, steps: int, updates: int, distill_updates: int) -> dict:
    run = short_run.prepare("halfcheetah", mdps, f"bench-allocator-{side}", steps, updates, 2000, distill_updates)
    out = run.path
    progress = PrintProgress(lambda line: None)
    for phase in (phases.collect, phases.extract, phases.distill):
        phase(run, progress)
    files = sorted(p for p in out.rglob("*.safetensors") if "checkpoints" not in p.parts)
    files += sorted(out.glob("buffers/*.npz"))
    return {"wall_s": {name: mark["wall_s"] for name, mark in run.done().items()},
            "sha256": {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}}


def child(args) -> None:
    choose_side(args.side)
    if args.what == "end_to_end":
        result = end_to_end(args.side, args.mdps, args.steps, args.updates, args.distill_updates)
    elif args.what == "distill_k29":
        result = distill_update()
    else:
        result = one_update(args.what)
    print("RESULT " + json.dumps(result))


def in_child(side: str, what: str, args) -> dict:
    command = [sys.executable, __file__, "--child", side, what, "--mdps", str(args.mdps), "--steps", str(args.steps),
               "--updates", str(args.updates), "--distill-updates", str(args.distill_updates)]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=True)
    line = [row for row in done.stdout.splitlines() if row.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--mdps", type=int, default=29)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--distill-updates", type=int, default=500)
    parser.add_argument("--skip-end-to-end", action="store_true")
    parser.add_argument("--child", nargs=2, metavar=("SIDE", "WHAT"), default=None, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.child:
        args.side, args.what = args.child
        return child(args)

    per_update: dict[str, dict[str, list]] = {name: {side: [] for side in SIDES} for name in UPDATES}
    for round_ in range(args.rounds):
        for name in UPDATES:
            for side in SIDES:
                per_update[name][side].append(in_child(side, name, args))
                got = per_update[name][side][-1]
                print(f"round {round_ + 1} {name:12s} {side:8s} {got['ms']:7.1f} ms  "
                      f"{got['faults']:8.1f} faults/update", flush=True)
    summary = {name: {side: {"ms_median": round(statistics.median(r["ms"] for r in rows), 1),
                             "faults_median": round(statistics.median(r["faults"] for r in rows), 1),
                             "ms": [round(r["ms"], 1) for r in rows]}
                      for side, rows in sides.items()}
               for name, sides in per_update.items()}
    for name, sides in summary.items():
        plain, kept = sides["default"]["ms_median"], sides["kept"]["ms_median"]
        print(f"{name:12s} default {plain:7.1f} ms  kept {kept:7.1f} ms  ({plain / kept:.2f}x)")
    result = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": machine("cpu"),
              "cpu_threads": torch.get_num_threads(), "torch": torch.__version__, "per_update": summary}
    if not args.skip_end_to_end:
        runs = {side: in_child(side, "end_to_end", args) for side in SIDES}
        result["end_to_end"] = {"settings": {k: getattr(args, k) for k in ("mdps", "steps", "updates",
                                                                             "distill_updates")},
                                "wall_s": {side: runs[side]["wall_s"] for side in SIDES},
                                "same_bytes": runs["default"]["sha256"] == runs["kept"]["sha256"],
                                "files_compared": len(runs["default"]["sha256"])}
        print(json.dumps(result["end_to_end"], indent=1))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
