"""How the BCQ teachers' return grows with their updates: does the extract phase need all of them?

The extract phase checkpoints its teachers every few minutes to RUN/checkpoints/extract-teachers.safetensors
and deletes the file when the phase ends. Copies of it taken while the phase runs (one per update
count: ``python bench/teacher_budget.py RUN --watch DIR`` copies each one as it appears) are teachers
after fewer updates. Each is rolled out on the train tasks as the diagnosis rolls out the teacher
(its seed, its episodes), beside the run's final teachers and random actions, and scored against the
final teachers per task, (R - R_random) / (R_final - R_random), then the mean. Only train tasks.

Run from the repo root, on an idle machine, once the run's extract phase is done:

    python bench/teacher_budget.py RUN DIR/*.safetensors [--episodes 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import bcq  # noqa: E402
import tiMe  # noqa: E402
from bmrl import evaluation  # noqa: E402
from bmrl.machine import machine  # noqa: E402
from bmrl.run import Run  # noqa: E402

CHECKPOINT = "checkpoints/extract-teachers.safetensors"


def checkpoint_info(path: Path) -> dict:
    """The JSON state of a training checkpoint as ``bmrl.run.Checkpoints`` writes it (its update
    count among it), read from the file's header alone."""
    with safe_open(str(path), framework="pt") as f:
        return json.loads(f.metadata()["state"])


def watch(run: Path, out: Path) -> None:
    """Copy every new state of the teachers' checkpoint until the extract phase is marked done."""
    out.mkdir(parents=True, exist_ok=True)
    seen: set[int] = set()
    while "extract" not in json.loads((run / "phases.json").read_text()):
        try:
            update = checkpoint_info(run / CHECKPOINT)["update"]
        except (OSError, SafetensorError):  # not written yet
            update = None
        if update is not None and update not in seen:
            tmp = out / f"teachers-{update:06d}.tmp"
            shutil.copy(run / CHECKPOINT, tmp)
            tmp.replace(out / f"teachers-{update:06d}.safetensors")
            seen.add(update)
            print(f"{time.strftime('%H:%M:%S')} teachers at update {update}", flush=True)
        time.sleep(20)


def checkpoint_teachers(run: Run, path: Path) -> tuple[int, tiMe.Teachers]:
    """The teachers held by a training checkpoint of the run's extract phase, and their update count.
    (Restoring also sets torch's random state; every rollout below seeds its own.)"""
    obs_dim, act_dim, max_action = run.spaces()
    config = bcq.BCQConfig(**run.config["phases"]["extract"]["teacher"]["bcq"])
    agent = bcq.BCQ(run.config["mdps"], obs_dim, act_dim, max_action, config)
    update = bcq.restore_training_state({"agent": agent}, (load_file(str(path)), checkpoint_info(path)))
    agent.requires_grad_(False)
    return update, tiMe.Teachers(agent)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("checkpoints", type=Path, nargs="*")
    parser.add_argument("--watch", type=Path, default=None, help="copy the checkpoints into this folder")
    parser.add_argument("--episodes", type=int, default=None, help="per train task (the run's default)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.watch:
        watch(args.run, args.watch)
        return
    run = Run.open(args.run, "cpu")
    config, seed = run.config, run.seed("diagnose")
    episodes = evaluation.checked_episodes(args.episodes, config)
    env_kwargs = [{config["parameter"]: t} for t in config["train_tasks"]]
    rows = list(range(config["mdps"]))
    _, act_dim, max_action = run.spaces()

    def rollout(policy) -> dict:
        start = time.perf_counter()
        got = evaluation.run_episodes(policy, config["env_id"], env_kwargs, episodes, seed)
        return {"returns": got["returns"].mean(1), "velocity": float(got["mean_velocity"].mean()),
                "rollout_s": time.perf_counter() - start}

    random = rollout(evaluation.random_policy(np.random.default_rng(seed), max_action, act_dim))
    teachers = dict(checkpoint_teachers(run, path) for path in args.checkpoints)
    teachers[config["phases"]["extract"]["teacher"]["bcq"]["updates"]] = run.teachers()
    scored = {update: rollout(evaluation.MemorylessPolicy(lambda o, t=t: t.act(o, rows)))
              for update, t in sorted(teachers.items())}
    final = scored[max(scored)]["returns"]
    gap = np.where(final - random["returns"] > 1e-9, final - random["returns"], np.nan)
    table = []
    for update, got in scored.items():
        share = (got["returns"] - random["returns"]) / gap
        table.append({"updates": update, "return_mean": float(got["returns"].mean()),
                      "vs_final": float(np.nanmean(share)), "below_half": int(np.sum(share < 0.5)),
                      "mean_velocity": got["velocity"], "returns": got["returns"].round(2).tolist()})
        print(f"{update:6d} updates: return {got['returns'].mean():7.1f}  vs final {np.nanmean(share):.2f}  "
              f"below half {np.sum(share < 0.5):2d} of {len(share)}  velocity {got['velocity']:.2f}")
    print(f"random: return {random['returns'].mean():.1f}")
    if args.out:
        result = {"run": str(args.run), "machine": machine("cpu"), "threads": torch.get_num_threads(),
                  "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"),
                  "episodes": episodes, "seed": seed, "random_return": float(random["returns"].mean()),
                  "rows": table}
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
