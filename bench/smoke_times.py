"""Wall time of the `smoke` preset, the one the tests run: `bmrl run FAMILY --preset smoke` for the
toy, halfcheetah with 4 MDPs and the thermostat, each in a fresh temporary folder, timed from the
command's start (Python and torch start-up included) and as the sum of its phases (phases.json).

    python bench/smoke_times.py [--out bench/results/smoke_times.json]

Run it on an idle machine: it measures the CPU, and two torch processes on two cores slow each
other down many times over.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import tempfile
import time
from datetime import datetime
from pathlib import Path

RUNS = {"point": ["point"], "halfcheetah --mdps 4": ["halfcheetah", "--mdps", "4"], "thermostat": ["thermostat"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="write the figures as JSON here")
    args = parser.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as scratch:
        for name, family in RUNS.items():
            out = Path(scratch) / name.split()[0]
            start = time.perf_counter()
            subprocess.run(["bmrl", "run", *family, "--preset", "smoke", "--out", str(out)], check=True,
                           stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - start
            phases = json.loads((out / "phases.json").read_text())
            rows[name] = {"wall_s": round(wall, 1), "phases_s": round(sum(p["wall_s"] for p in phases.values()), 1)}
    print(f"smoke preset, {platform.processor() or platform.machine()}, {datetime.now():%Y-%m-%d %H:%M}")
    print("| run | wall (s, with start-up) | phases (s) |\n|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {row['wall_s']} | {row['phases_s']} |")
    if args.out:
        Path(args.out).write_text(json.dumps({"date": f"{datetime.now():%Y-%m-%dT%H:%M}", "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
