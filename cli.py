"""`bmrl`: the command line that chains the phases of tiMe over a run directory.

A thin front-end: it parses arguments, lays out run folders, shows progress and calls into the
algorithm files. Every file is written atomically, and a phase is marked done in ``phases.json``
only after all its outputs are in place, so re-running into the same ``--out`` continues from the
first phase that is not done.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import asdict, replace
from datetime import datetime
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import typer
from rich import box
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

import envs
import sac

app = typer.Typer(help="Pre-train RL policies from existing data of many MDPs (tiMe).",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
# Piped output (logs, CI) gets a fixed width instead of Rich's 80 columns, so tables stay whole.
console = Console(width=None if sys.stdout.isatty() else 120)
error_console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)


class BadInput(Exception):
    """A user mistake: reported as one line with exit status 2."""


def fail(message: str) -> None:
    error_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


# --------------------------------------------------------------------------- presets

# Budgets per preset and family. `smoke` runs in seconds (tests); `default` is sized for a 2-core
# CPU; `paper` keeps the paper's budgets (appendix B, rlkit SAC) and is meant for a GPU.
PRESETS: dict[str, dict[str, dict]] = {
    "smoke": {
        "point": {"sac": dict(total_steps=600, learning_starts=200, hidden=32, batch_size=64,
                              eval_every=300)},
        "hopper": {"sac": dict(total_steps=1_000, learning_starts=500, hidden=32, batch_size=64,
                               eval_every=500)},
        "halfcheetah": {"sac": dict(total_steps=800, learning_starts=400, hidden=32,
                                    batch_size=64, eval_every=400)},
    },
    "default": {
        "point": {"sac": dict(total_steps=3_000, learning_starts=300, hidden=64, batch_size=128,
                              eval_every=500)},
        "hopper": {"sac": dict(total_steps=40_000, learning_starts=5_000, hidden=128,
                               update_ratio=0.5, eval_every=5_000)},
        "halfcheetah": {"sac": dict(total_steps=30_000, learning_starts=2_000, hidden=128,
                                    update_ratio=0.5, eval_every=2_000)},
    },
    "paper": {
        "point": {"sac": dict(total_steps=10_000, learning_starts=1_000, eval_every=1_000)},
        "hopper": {"sac": dict(total_steps=1_000_000, learning_starts=1_000, eval_every=10_000)},
        "halfcheetah": {"sac": dict(total_steps=60_000, learning_starts=1_000, eval_every=2_000)},
    },
}


def sac_config(preset: str, family: str) -> sac.SACConfig:
    return replace(sac.SACConfig(), **PRESETS[preset][family]["sac"])


# --------------------------------------------------------------------------- run directories


def versions() -> dict[str, str]:
    import mujoco

    return {"python": platform.python_version(), "torch": torch.__version__,
            "gymnasium": gym.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__}


def write_json(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_run(run: Path) -> dict:
    """The config of an existing run folder, or BadInput if the folder is not a bmrl run."""
    try:
        config = json.loads((run / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        raise BadInput(f"{run} is not a bmrl run folder (no readable config.json)") from None
    if not isinstance(config, dict) or config.get("bmrl_run") != 1:
        raise BadInput(f"{run} is not a bmrl run folder (config.json is not a bmrl run's)")
    return config


def phases_done(run: Path) -> dict:
    try:
        return json.loads((run / "phases.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def mark_done(run: Path, phase: str, wall_s: float) -> None:
    done = phases_done(run)
    done[phase] = {"wall_s": round(wall_s, 2), "finished": datetime.now().isoformat(timespec="seconds")}
    write_json(run / "phases.json", done)


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise BadInput("--device cuda asked for, but torch sees no CUDA device")
    if device not in ("cpu", "cuda"):
        raise BadInput(f"unknown device {device!r}; choose auto, cpu or cuda")
    return device


def prepare_run(family: str, mdps: int | None, preset: str, seed: int, device: str,
                out: Path | None) -> tuple[Path, dict]:
    """Validate the request and create (or reopen, for a resume) the run folder and its config."""
    if family not in envs.FAMILIES:
        raise BadInput(f"unknown family {family!r}; choose one of {', '.join(envs.FAMILIES)}")
    if preset not in PRESETS:
        raise BadInput(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    fam = envs.FAMILIES[family]
    n = fam.default_mdps if mdps is None else mdps
    if n < 1:
        raise BadInput(f"--mdps must be at least 1, got {n}")
    device = resolve_device(device)
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{family}-n{n}-s{seed}-{stamp}"
    config = {
        "bmrl_run": 1, "family": family, "env_id": fam.env_id, "parameter": fam.parameter,
        "mdps": n, "train_tasks": fam.train_tasks(n), "test_tasks": list(fam.test_tasks),
        "preset": preset, "seed": seed, "device": device, "versions": versions(),
        "phases": {"collect": asdict(sac_config(preset, family))},
    }
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        existing = read_run(out)
        keys = ("family", "mdps", "preset", "seed")
        if any(existing.get(key) != config[key] for key in keys):
            held = ", ".join(f"{key}={existing.get(key)}" for key in keys)
            raise BadInput(f"--out {out} holds another run ({held}); choose another folder")
        return out, existing
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "config.json", config)
    except OSError as e:
        raise BadInput(f"cannot write the run folder {out}: {e.strerror or e}") from None
    return out, config


def progress_display() -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                    console=console)


# --------------------------------------------------------------------------- phases


def collect_phase(run: Path, config: dict, progress: Progress) -> None:
    """Phase 0: online SAC on every train MDP; each replay buffer becomes that MDP's batch."""
    if "collect" in phases_done(run):
        console.print(f"collect: already done in {run}")
        return
    sac_cfg = sac.SACConfig(**config["phases"]["collect"])
    env_kwargs = [{config["parameter"]: task} for task in config["train_tasks"]]
    bar = progress.add_task("collect (SAC)", total=sac_cfg.total_steps, status="")
    last_eval = ""

    def on_progress(step: int, info: dict) -> None:
        nonlocal last_eval
        if "eval_return" in info:
            last_eval = f"eval return {np.mean(info['eval_return']):.1f}"
        progress.update(bar, completed=step,
                        status=f"{info['sps'] * config['mdps']:.0f} env steps/s  {last_eval}")

    start = time.perf_counter()
    _, buffer, curve = sac.train_online(config["env_id"], env_kwargs, sac_cfg, config["seed"],
                                        config["device"], on_progress)
    for folder in ("buffers", "curves"):
        (run / folder).mkdir(exist_ok=True)
    for k, task in enumerate(config["train_tasks"]):
        batch = buffer.to_numpy(k)
        sac.save_batch(run / "buffers" / f"task_{k:02d}.npz", batch)
        write_json(run / "buffers" / f"task_{k:02d}.json", {
            "env_id": config["env_id"], "parameter": config["parameter"], "task": task,
            "steps": int(len(batch["rewards"])), "seed": config["seed"], "source": "sac online"})
        rows = "".join(f"{int(row[0])},{row[1 + k]:.6g}\n" for row in curve)
        write_text(run / "curves" / f"task_{k:02d}.csv", "env_steps,eval_return\n" + rows)
    mark_done(run, "collect", time.perf_counter() - start)


# --------------------------------------------------------------------------- commands


@app.command()
def families() -> None:
    """List the task families: env id, task parameter, interval, default N, test tasks."""
    table = Table(title="bmrl task families", box=box.SIMPLE_HEAD)
    for column in ("family", "env id", "parameter", "interval", "train N", "steps", "test tasks"):
        table.add_column(column)
    for fam in envs.FAMILIES.values():
        table.add_row(fam.name, fam.env_id, fam.parameter, f"[{fam.low:g}, {fam.high:.4g}]",
                      str(fam.default_mdps), str(fam.episode_length),
                      ", ".join(f"{t:.4g}" for t in fam.test_tasks))
    console.print(table)


@app.command()
def collect(
    family: str = typer.Argument(..., help="task family: point, hopper or halfcheetah"),
    mdps: int = typer.Option(None, "--mdps", help="number of train MDPs (default: the family's)"),
    preset: str = typer.Option("default", help="budget preset: smoke, default or paper"),
    seed: int = typer.Option(0, help="random seed of every phase"),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    out: Path = typer.Option(None, help="run folder (default: runs/<family>-n<N>-s<seed>-<time>)"),
) -> None:
    """Phase 0: train SAC online on each train MDP and keep its replay buffer as the data."""
    try:
        run, config = prepare_run(family, mdps, preset, seed, device, out)
        console.print(f"run folder: [bold]{run}[/]  ({config['mdps']} MDPs, preset {preset}, "
                      f"device {config['device']})")
        with progress_display() as progress:
            collect_phase(run, config, progress)
    except BadInput as e:
        fail(str(e))
    console.print(f"buffers in {run / 'buffers'}")


if __name__ == "__main__":
    app()
