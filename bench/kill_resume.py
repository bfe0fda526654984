"""How much of a long phase a kill loses: `bmrl collect` (any family and preset) SIGKILLed after
``--kill-after`` seconds, then the same command again, which goes on from its last checkpoint.

    python bench/kill_resume.py hopper --preset default --kill-after 240 --checkpoint-every 60 \
        [--mdps N] [--watch 60] [--out bench/results/kill_resume_hopper.json]

Lost work is the time between the checkpoint the resumed command goes on from (its file's mtime)
and the kill: that much training is done again. The resumed command is watched for ``--watch``
seconds (its start-up, the load of the checkpoint, and its first progress), then stopped too; pass
``--watch 0`` to let it finish and time the whole phase. The run folder is made fresh in runs/.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def collect(args, run: Path) -> subprocess.Popen:
    command = [sys.executable, str(ROOT / "cli.py"), "collect", args.family, "--preset", args.preset,
               "--out", str(run), "--checkpoint-every", str(args.checkpoint_every)]
    if args.mdps:
        command += ["--mdps", str(args.mdps)]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("family")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--mdps", type=int, default=None)
    parser.add_argument("--kill-after", type=float, default=240)
    parser.add_argument("--checkpoint-every", type=float, default=60)
    parser.add_argument("--watch", type=float, default=60)
    parser.add_argument("--out", default=None, help="write the figures as JSON here")
    args = parser.parse_args()
    run = ROOT / "runs" / f"bench-kill-{args.family}-{args.preset}"
    shutil.rmtree(run, ignore_errors=True)

    first, start = collect(args, run), time.time()
    time.sleep(args.kill_after)
    first.send_signal(signal.SIGKILL)
    first.wait()
    killed_at = time.time()
    checkpoint = run / "checkpoints" / "collect.safetensors"
    if not checkpoint.exists():
        sys.exit(f"no checkpoint after {args.kill_after:.0f} s: kill later or checkpoint more often")
    saved_at, size = checkpoint.stat().st_mtime, checkpoint.stat().st_size

    second, resumed_at = collect(args, run), time.time()
    going_on, first_progress = None, None
    os.set_blocking(second.stdout.fileno(), False)
    lines = []
    while second.poll() is None and (args.watch == 0 or time.time() - resumed_at < args.watch):
        line = second.stdout.readline()
        if not line:
            time.sleep(0.05)
            continue
        lines.append(line.rstrip())
        if "going on from its checkpoint at" in line and going_on is None:
            going_on = time.time() - resumed_at
        elif going_on is not None and first_progress is None and "collect (SAC):" in line:
            first_progress = time.time() - resumed_at
    finished = second.poll() == 0
    if not finished:
        second.send_signal(signal.SIGKILL)
        second.wait()
    note = next((line for line in lines if "going on from its checkpoint at" in line), "")
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "command": " ".join(sys.argv), "date": datetime.now().isoformat(timespec="seconds"),
        "killed_after_s": round(killed_at - start, 1), "checkpoint_every_s": args.checkpoint_every,
        "lost_work_s": round(killed_at - saved_at, 1), "checkpoint_mb": round(size / 2**20, 1),
        "resumed_note": note, "resume_to_note_s": going_on and round(going_on, 1),
        "resume_to_first_progress_s": first_progress and round(first_progress, 1),
        "resumed_finished": finished, "resumed_wall_s": round(time.time() - resumed_at, 1),
    }
    print(json.dumps(result, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
