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
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

import bcq
import envs
import report
import sac
import tiMe

app = typer.Typer(help="Pre-train RL policies from existing data of many MDPs (tiMe).",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
# Piped output (logs, CI) gets a fixed width instead of Rich's 80 columns, so tables stay whole.
console = Console(width=None if sys.stdout.isatty() else 120)
error_console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)


class BadInput(Exception):
    """A user mistake: reported as one line with exit status 2."""


def fail(message: str) -> None:
    error_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


# --------------------------------------------------------------------------- presets

# Budgets per preset and family, as overrides of each algorithm file's config. `smoke` runs in
# seconds (tests); `default` is sized for a 2-core CPU; `paper` keeps the paper's budgets and
# network sizes (appendix B, rlkit SAC, Fujimoto's BCQ) and is meant for a GPU.
SMALL_TIME = dict(embedding_dim=8, encoder_width=32, state_action_width=32, state_action_dim=16,
                  model_width=8, q_width=32, generator_layers=2, generator_width=32,
                  perturbation_layers=2, perturbation_width=32, batch_per_task=16)
SMALL_BCQ = dict(hidden1=32, hidden2=32, vae_hidden=32, batch_size=64)
PAPER_TIME = {
    "point": dict(),  # TiMeConfig's defaults are the toy's sizes
    "hopper": dict(embedding_dim=8, encoder_layers=3, encoder_width=256, state_action_layers=4,
                   state_action_width=16, state_action_dim=8, model_layers=2, model_width=4,
                   q_layers=8, q_width=128, batch_per_task=2),
    "halfcheetah": dict(embedding_dim=64, encoder_layers=7, encoder_width=512, state_action_layers=7,
                        state_action_width=512, state_action_dim=64, model_layers=1, model_width=64,
                        q_layers=8, q_width=512, generator_layers=7, generator_width=750,
                        perturbation_layers=7, perturbation_width=400, batch_per_task=2),
}
# Departures from the paper's toy distillation (lr 3e-4, constant), measured in BENCHMARKS.md: a
# higher, cosine-annealed learning rate fits Q_S to the precision random shooting needs, and a
# tenth of the samples with an empty context teach Q_S the zero embedding that opens each episode.
TOY_DISTILL = dict(lr=1e-3, cosine_decay=True, batch_per_task=128, empty_context_fraction=0.1)
# Departures of the MuJoCo `default` presets from appendix B, all to fit 90 minutes on a 2-core CPU
# (BENCHMARKS.md has the measured wall times): SAC hidden 128 instead of 256 and 0.5 updates per env
# step instead of 1; 40k (hopper) and 30k (halfcheetah) env steps per MDP instead of 1M and 60k; BCQ
# 20k updates at 128-wide networks and VAE instead of 400-300 / 750; tiMe 10k updates instead of
# 200k, 4 transitions per MDP per minibatch instead of 2, and on halfcheetah a 2x128 set encoder and
# 3x128 Q_S instead of 7x512 and 8x512. The oracle always gets the collect phase's budget.
PRESETS: dict[str, dict[str, dict]] = {
    "smoke": {
        "point": dict(
            collect=dict(total_steps=600, learning_starts=200, hidden=32, batch_size=64, eval_every=300),
            teacher=dict(hidden=32, batch_size=64), teacher_updates=300,
            batch_sac=dict(hidden=32, batch_size=64), batch_sac_updates=300,
            distill=dict(SMALL_TIME, updates=300), episodes=1),
        "hopper": dict(
            collect=dict(total_steps=1_000, learning_starts=500, hidden=32, batch_size=64, eval_every=500),
            teacher=dict(SMALL_BCQ, updates=200),
            batch_sac=dict(hidden=32, batch_size=64), batch_sac_updates=200,
            distill=dict(SMALL_TIME, updates=200), episodes=1),
        "halfcheetah": dict(
            collect=dict(total_steps=800, learning_starts=400, hidden=32, batch_size=64, eval_every=400),
            teacher=dict(SMALL_BCQ, updates=200),
            batch_sac=dict(hidden=32, batch_size=64), batch_sac_updates=200,
            distill=dict(SMALL_TIME, updates=200), episodes=1),
    },
    "default": {
        "point": dict(
            collect=dict(total_steps=5_000, learning_starts=1_000, hidden=64, batch_size=128, eval_every=500),
            teacher=dict(hidden=64, batch_size=128), teacher_updates=10_000,
            batch_sac=dict(hidden=64, batch_size=128), batch_sac_updates=10_000,
            distill=dict(TOY_DISTILL, updates=40_000), episodes=5),
        "hopper": dict(
            collect=dict(total_steps=40_000, learning_starts=5_000, hidden=128, update_ratio=0.5,
                         eval_every=5_000),
            teacher=dict(hidden1=128, hidden2=128, vae_hidden=128, updates=20_000),
            batch_sac=dict(hidden=128), batch_sac_updates=10_000,
            distill=dict(PAPER_TIME["hopper"], updates=10_000, batch_per_task=4), episodes=2),
        "halfcheetah": dict(
            collect=dict(total_steps=30_000, learning_starts=2_000, hidden=128, update_ratio=0.5,
                         eval_every=2_000),
            teacher=dict(hidden1=128, hidden2=128, vae_hidden=128, updates=20_000),
            batch_sac=dict(hidden=128), batch_sac_updates=10_000,
            distill=dict(embedding_dim=64, encoder_layers=2, encoder_width=128, q_layers=3, q_width=128,
                         updates=10_000, batch_per_task=4), episodes=2),
    },
    "paper": {
        "point": dict(
            collect=dict(total_steps=10_000, learning_starts=1_000, eval_every=1_000),
            teacher=dict(), teacher_updates=10_000, batch_sac=dict(), batch_sac_updates=10_000,
            distill=dict(TOY_DISTILL, updates=40_000), episodes=5),
        "hopper": dict(
            collect=dict(total_steps=1_000_000, learning_starts=1_000, eval_every=10_000),
            teacher=dict(updates=100_000), batch_sac=dict(), batch_sac_updates=100_000,
            distill=dict(PAPER_TIME["hopper"], updates=200_000), episodes=5),
        "halfcheetah": dict(
            collect=dict(total_steps=60_000, learning_starts=1_000, eval_every=2_000),
            teacher=dict(updates=50_000), batch_sac=dict(), batch_sac_updates=50_000,
            distill=dict(PAPER_TIME["halfcheetah"], updates=200_000), episodes=5),
    },
}


def phase_settings(preset: str, family: str, precision: str = "fp32") -> dict:
    """Every setting of every phase, as stored in a run's config.json. ``precision`` applies to the
    SAC and BCQ updates (collect, extract, oracle); tiMe's distillation, a small share of a run,
    stays float32."""
    p = PRESETS[preset][family]
    sac_config = replace(sac.SACConfig(), precision=precision)
    if family == "point":  # the toy's phase 1 is Batch SAC per MDP (paper section 5.1)
        teacher = {"kind": "batch_sac", "updates": p["teacher_updates"],
                   "sac": asdict(replace(sac_config, **p["teacher"]))}
    else:
        teacher = {"kind": "bcq", "bcq": asdict(replace(bcq.BCQConfig(precision=precision), **p["teacher"]))}
    return {
        "collect": asdict(replace(sac_config, **p["collect"])),
        "extract": {"teacher": teacher, "batch_sac": {
            "updates": p["batch_sac_updates"], "sac": asdict(replace(sac_config, **p["batch_sac"]))}},
        "distill": asdict(replace(tiMe.TiMeConfig(), **p["distill"])),
        "evaluate": {"episodes": p["episodes"]},
    }


# --------------------------------------------------------------------------- run directories


def versions() -> dict[str, str]:
    import mujoco

    return {"python": platform.python_version(), "torch": torch.__version__,
            "gymnasium": gym.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__}


def write_json(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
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
    """Phases whose outputs are complete; an unreadable phases.json means none is."""
    try:
        done = json.loads((run / "phases.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return done if isinstance(done, dict) else {}


def mark_done(run: Path, config: dict, phase: str, wall_s: float, **extra) -> None:
    done = phases_done(run)
    done[phase] = {"wall_s": round(wall_s, 2), "device": config["device"],
                   "finished": datetime.now().isoformat(timespec="seconds"), **extra}
    write_json(run / "phases.json", done)


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise BadInput("--device cuda asked for, but torch sees no CUDA device")
    if device not in ("cpu", "cuda"):
        raise BadInput(f"unknown device {device!r}; choose auto, cpu or cuda")
    return device


def announce(run: Path, config: dict) -> None:
    console.print(f"run folder: [bold]{escape(str(run))}[/]  ({config['mdps']} MDPs, preset {config['preset']}, "
                  f"device {config['device']}, {config.get('precision', 'fp32')})")


def prepare_run(family: str, mdps: int | None, preset: str, seed: int, device: str,
                out: Path | None, precision: str = "fp32") -> tuple[Path, dict]:
    """Validate the request and create (or reopen, for a resume) the run folder and its config."""
    if family not in envs.FAMILIES:
        raise BadInput(f"unknown family {family!r}; choose one of {', '.join(envs.FAMILIES)}")
    if preset not in PRESETS:
        raise BadInput(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    fam = envs.FAMILIES[family]
    n = fam.default_mdps if mdps is None else mdps
    if n < 1:
        raise BadInput(f"--mdps must be at least 1, got {n}")
    if not 0 <= seed < 2**31:  # phases add offsets to the seed; numpy takes 0 .. 2**32 - 1
        raise BadInput(f"--seed must be in [0, 2**31), got {seed}")
    device = resolve_device(device)
    if precision not in sac.PRECISIONS:
        raise BadInput(f"unknown precision {precision!r}; choose one of {', '.join(sac.PRECISIONS)}")
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{family}-n{n}-s{seed}-{stamp}"
    config = {
        "bmrl_run": 1, "family": family, "env_id": fam.env_id, "parameter": fam.parameter,
        "mdps": n, "train_tasks": fam.train_tasks(n), "test_tasks": list(fam.test_tasks),
        "preset": preset, "seed": seed, "precision": precision, "device": device, "versions": versions(),
        "phases": phase_settings(preset, family, precision),
    }
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        existing = {"precision": "fp32", **read_run(out)}  # runs from before --precision are fp32
        keys = ("family", "mdps", "preset", "seed", "precision")
        if any(existing.get(key) != config[key] for key in keys):
            held = ", ".join(f"{key}={existing.get(key)}" for key in keys)
            raise BadInput(f"--out {out} holds another run ({held}); choose another folder")
        existing = {**existing, "device": device}  # a resumed run uses this machine's device
        announce(out, existing)
        return out, existing
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "config.json", config)
    except OSError as e:
        raise BadInput(f"cannot write the run folder {out}: {e.strerror or e}") from None
    announce(out, config)
    return out, config


class LoggedProgress(Progress):
    """Rich progress bars; where the output is no terminal (a log file, CI), which Rich leaves blank
    until the end, it also prints a plain line at every tenth of each bar."""

    def update(self, task_id, **kwargs) -> None:
        super().update(task_id, **kwargs)
        if self.console.is_terminal:
            return
        task = next(t for t in self.tasks if t.id == task_id)
        tenth = int(10 * task.completed / task.total) if task.total else 0
        if tenth > task.fields.get("logged_tenth", 0):
            task.fields["logged_tenth"] = tenth
            self.console.print(f"{task.description}: {task.completed:.0f}/{task.total:.0f} "
                               f"{task.fields.get('status', '')} ({task.elapsed or 0:.0f} s)", highlight=False)


def progress_display() -> Progress:
    return LoggedProgress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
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
    mark_done(run, config, "collect", time.perf_counter() - start)


def env_spaces(config: dict) -> tuple[int, int, float]:
    env = gym.make(config["env_id"])
    env.close()
    return env.observation_space.shape[0], env.action_space.shape[0], float(env.action_space.high[0])


def load_buffers(run: Path, config: dict) -> list[dict[str, np.ndarray]]:
    """The run's K batches, checked against the family's env: BadInput if anything is off."""
    if "collect" not in phases_done(run):
        raise BadInput(f"{run} has no complete buffers: run `bmrl collect` first")
    obs_dim, act_dim, _ = env_spaces(config)
    batches = []
    for k in range(config["mdps"]):
        path = run / "buffers" / f"task_{k:02d}.npz"
        try:
            batch = sac.load_batch(path)
        except ValueError as e:
            raise BadInput(str(e)) from None
        if len(batch["rewards"]) < 2:
            raise BadInput(f"{path}: a batch needs at least 2 transitions (one to learn from, one as context)")
        for key, dim in (("obs", obs_dim), ("next_obs", obs_dim), ("actions", act_dim)):
            if batch[key].ndim != 2 or batch[key].shape[1] != dim:
                raise BadInput(f"{path}: {key} has shape {batch[key].shape}, but {config['env_id']} "
                               f"needs {dim} columns")
        batches.append(batch)
    return batches


def require(run: Path, phase: str, command: str) -> None:
    if phase not in phases_done(run):
        raise BadInput(f"{run} has no {phase} phase yet: run `bmrl {command} {run}` first")


def checked(read, *args):
    """Read a run's file with ``read``; a damaged file becomes BadInput (its first line)."""
    try:
        return read(*args)
    except (OSError, ValueError) as e:
        raise BadInput(str(e).splitlines()[0]) from None


NORMALIZED = "normalized = (R - R_random) / (R_reference - R_random)"


def results_table(run: Path) -> Table:
    """Per method: return (normalized) on each test task, the mean normalized score over them, and
    the mean return over the train tasks and over the unseen sweep."""
    rows = checked(report.score_rows, run)
    config = read_run(run)
    references = {row["reference"] for row in rows if row["split"] != "sweep" and row["reference"]}
    table = Table(title=f"zero-shot returns: {run.name}", box=box.SIMPLE_HEAD,
                  caption=f"return (normalized); {NORMALIZED}, reference: "
                          f"{' or '.join(sorted(references)) or 'none yet'}")
    table.add_column("method")
    for task in config["test_tasks"]:
        table.add_column(f"test {task:.4g}", justify="right")
    for column in ("test normalized", "train return", "sweep return"):
        table.add_column(column, justify="right")
    for method in dict.fromkeys(r["method"] for r in rows):  # score_rows gives the report's order
        mine = [r for r in rows if r["method"] == method]
        cells, scores = [], []
        for task in config["test_tasks"]:
            row = next((r for r in mine if np.isclose(r["task"], task)), None)
            if row is None:
                cells.append("")
            elif row["normalized"] is None:
                cells.append(f"{row['return_mean']:.1f}")
            else:
                scores.append(row["normalized"])
                cells.append(f"{row['return_mean']:.1f} ({row['normalized']:.2f})")
        means = [np.mean([r["return_mean"] for r in mine if r["split"] == split]) if
                 any(r["split"] == split for r in mine) else None for split in ("train", "sweep")]
        table.add_row(method, *cells, f"{np.mean(scores):.2f}" if scores else "",
                      *("" if m is None else f"{m:.1f}" for m in means))
    return table


def seed_table(runs: list[Path]) -> Table:
    """Normalized score per method and test task, mean ± std over the given runs (seeds)."""
    config = read_run(runs[0])
    tasks = config["test_tasks"]
    scores = checked(report.seed_scores, runs, tasks)
    table = Table(title=f"normalized zero-shot score over {len(runs)} runs ({config['family']})",
                  box=box.SIMPLE_HEAD, caption=f"mean ± std over runs; {NORMALIZED}")
    table.add_column("method")
    for task in tasks:
        table.add_column(f"test {task:.4g}", justify="right")
    table.add_column("runs", justify="right")
    for method, per_task in scores.items():
        cells = [f"{np.mean(v):.2f} ± {np.std(v):.2f}" if (v := per_task.get(t)) else "" for t in tasks]
        table.add_row(method, *cells, str(max(len(v) for v in per_task.values())))
    return table


def bar_updater(progress: Progress, bar, unit: str = "updates/s"):
    def on_progress(step: int, info: dict) -> None:
        progress.update(bar, completed=step, status=f"{info['ups']:.0f} {unit}")
    return on_progress


def batch_sac(batches, settings: dict, max_action: float, seed: int, device: str, progress, bar,
              on_chunk=None, chunks: int = 1) -> sac.SAC:
    """Batch SAC (paper section 5.1): one agent per given batch, trained with no env at all."""
    torch.manual_seed(seed)
    cfg = sac.SACConfig(**settings["sac"])
    buffer = sac.ReplayBuffer.from_batches(batches, device)
    agent = sac.SAC(buffer.k, batches[0]["obs"].shape[1], buffer.act_dim, -max_action, max_action, cfg).to(device)
    tick, done = bar_updater(progress, bar), 0
    for chunk in range(1, chunks + 1):
        n = settings["updates"] * chunk // chunks - done
        sac.train_batch(agent, buffer, n, lambda u, info, base=done: tick(base + u, info))
        done += n
        if on_chunk:
            on_chunk(done, agent)
    return agent


def extract_phase(run: Path, config: dict, progress: Progress) -> None:
    """Phase 1: a teacher per MDP (BCQ; Batch SAC for the toy) and the Batch SAC baseline."""
    if "extract" in phases_done(run):
        console.print("extract: already done")
        return
    start = time.perf_counter()
    batches = load_buffers(run, config)
    _, _, max_action = env_spaces(config)
    settings, seed, device = config["phases"]["extract"], config["seed"], config["device"]
    for folder in ("teachers", "baselines", "curves"):
        (run / folder).mkdir(exist_ok=True)
    teacher = settings["teacher"]
    if teacher["kind"] == "bcq":
        cfg = bcq.BCQConfig(**teacher["bcq"])
        bar = progress.add_task("extract: BCQ teachers", total=cfg.updates, status="")
        agent = bcq.train(batches, max_action, cfg, seed + 1, device, bar_updater(progress, bar))
        bcq.save_agent(agent, run / "teachers" / "teachers.safetensors")
    else:
        bar = progress.add_task("extract: Batch SAC teachers", total=teacher["updates"], status="")
        agent = batch_sac(batches, teacher, max_action, seed + 1, device, progress, bar)
        sac.save_agent(agent, run / "teachers" / "teachers.safetensors")

    # The baseline that shows MDP mis-identification: Batch SAC on all batches merged, no task
    # information. Every tenth of training, its value estimate at each train task's first state
    # is set against the discounted return it actually gets there.
    merged = {key: np.concatenate([b[key] for b in batches]) for key in sac.BUFFER_KEYS}
    env_kwargs = [{config["parameter"]: task} for task in config["train_tasks"]]
    rows = ["updates,task,value_estimate,discounted_return,return"]

    def value_check(updates: int, agent: sac.SAC) -> None:
        result = tiMe.run_episodes(tiMe.MemorylessPolicy(lambda o: agent.act(o, deterministic=True)),
                                   config["env_id"], env_kwargs, 1, seed + 30_000, agent.config.gamma)
        first_states = np.stack([t[0] for t in result["trajectories"]])
        for task, value, disc, ret in zip(config["train_tasks"], agent.value(first_states),
                                          result["discounted_returns"][:, 0], result["returns"][:, 0]):
            rows.append(f"{updates},{task:.6g},{value:.6g},{disc:.6g},{ret:.6g}")

    bar = progress.add_task("extract: Batch SAC (merged)", total=settings["batch_sac"]["updates"], status="")
    baseline = batch_sac([merged], settings["batch_sac"], max_action, seed + 2, device, progress, bar,
                         value_check, chunks=10)
    sac.save_agent(baseline, run / "baselines" / "batch_sac.safetensors")
    write_text(run / "curves" / "batch_sac_value.csv", "\n".join(rows) + "\n")
    if teacher["kind"] == "bcq":
        # The second context-free baseline: one BCQ, with the teachers' settings, on all batches merged.
        bar = progress.add_task("extract: BCQ (merged)", total=cfg.updates, status="")
        merged_bcq = bcq.train([merged], max_action, cfg, seed + 4, device, bar_updater(progress, bar))
        bcq.save_agent(merged_bcq, run / "baselines" / "bcq_merged.safetensors")
    mark_done(run, config, "extract", time.perf_counter() - start)


def distill_phase(run: Path, config: dict, progress: Progress) -> None:
    """Phase 2: tiMe distils the teachers into Q_S (G_S, xi_S) with the set encoder f and E, P."""
    if "distill" in phases_done(run):
        console.print("distill: already done")
        return
    require(run, "extract", "extract")
    start = time.perf_counter()
    batches = load_buffers(run, config)
    _, _, max_action = env_spaces(config)
    teachers = checked(tiMe.load_teachers, run / "teachers" / "teachers.safetensors", config["device"])
    if teachers.k != len(batches):
        raise BadInput(f"{run}: {teachers.k} teachers for {len(batches)} buffers; re-run `bmrl extract`")
    cfg = tiMe.TiMeConfig(**config["phases"]["distill"])
    bar = progress.add_task("distill: tiMe", total=cfg.updates, status="")
    model = tiMe.train(batches, teachers, max_action, cfg, config["seed"] + 3, config["device"],
                       bar_updater(progress, bar))
    (run / "model").mkdir(exist_ok=True)
    tiMe.save_model(model, run / "model" / "time.safetensors")
    mark_done(run, config, "distill", time.perf_counter() - start)


def oracle_phase(run: Path, config: dict, progress: Progress) -> None:
    """The paper's comparison: SAC trained online from scratch on each test task, with the per-MDP
    budget of the collect phase. It is the normalized score's reference and never trains tiMe."""
    if "oracle" in phases_done(run):
        console.print("oracle: already done")
        return
    start = time.perf_counter()
    sac_cfg = sac.SACConfig(**config["phases"]["collect"])
    env_kwargs = [{config["parameter"]: task} for task in config["test_tasks"]]
    bar = progress.add_task("oracle: SAC on the test tasks", total=sac_cfg.total_steps, status="")

    def on_progress(step: int, info: dict) -> None:
        progress.update(bar, completed=step, status=f"{info['sps'] * len(env_kwargs):.0f} env steps/s")

    agent, _, curve = sac.train_online(config["env_id"], env_kwargs, sac_cfg, config["seed"] + 50_000,
                                       config["device"], on_progress)
    (run / "oracle").mkdir(exist_ok=True)
    (run / "curves").mkdir(exist_ok=True)
    sac.save_agent(agent, run / "oracle" / "oracle.safetensors")
    rows = "".join(f"{int(row[0])},{task:.6g},{row[1 + k]:.6g}\n"
                   for k, task in enumerate(config["test_tasks"]) for row in curve)
    write_text(run / "curves" / "oracle.csv", "env_steps,task,eval_return\n" + rows)
    mark_done(run, config, "oracle", time.perf_counter() - start)


def sweep_tasks(config: dict) -> list[float]:
    """Unseen tasks across the whole interval: the midpoints between neighbouring train tasks."""
    train = np.sort(np.asarray(config["train_tasks"], dtype=np.float64))
    return ((train[:-1] + train[1:]) / 2).tolist()


def evaluation_tasks(config: dict, tasks: list[float] | None) -> list[float]:
    fam = envs.FAMILIES[config["family"]]
    if tasks:
        outside = [t for t in tasks if not fam.contains(t)]
        if outside:
            raise BadInput(f"task {outside[0]:g} is outside {fam.name}'s interval [{fam.low:g}, {fam.high:g}]")
    else:
        tasks = config["train_tasks"] + config["test_tasks"] + sweep_tasks(config)
    unique: list[float] = []
    for task in sorted(tasks):
        if not unique or not np.isclose(task, unique[-1]):
            unique.append(float(task))
    return unique


class EmbeddingLog:
    """tiMe's zero-shot agent, keeping every embedding it acts on (not the zero vector that opens
    an episode), for the embedding-against-task figure."""

    def __init__(self, agent: tiMe.ZeroShotAgent):
        self.agent, self.env_index, self.embeddings = agent, [], []

    def act(self, obs: np.ndarray) -> np.ndarray:
        informed = (self.agent.mask.sum(1) > 0).cpu().numpy()
        actions = self.agent.act(obs)
        self.env_index.append(np.flatnonzero(informed))
        self.embeddings.append(self.agent.last_embedding.cpu().numpy()[informed])
        return actions

    def observe(self, *args) -> None:
        self.agent.observe(*args)


def split_of(task: float, config: dict) -> str:
    if any(np.isclose(task, config["train_tasks"])):
        return "train"
    return "test" if any(np.isclose(task, config["test_tasks"])) else "sweep"


def rows_of(tasks: list[float], among: list[float]) -> list[int]:
    """For each task, the index of the same task in ``among`` (one agent per task there)."""
    return [int(np.argmin(np.abs(np.asarray(among) - t))) for t in tasks]


def load_checked(run: Path, config: dict, name: str, path: Path, load, k: int | None):
    """A weights file of the run, checked against the run's env and its number of agents."""
    obs_dim, act_dim, _ = env_spaces(config)
    agent = checked(load, path, config["device"])
    inner = getattr(agent, "agent", agent)  # tiMe.Teachers wraps its agent
    if (inner.obs_dim, inner.act_dim) != (obs_dim, act_dim) or k not in (None, getattr(inner, "k", None)):
        raise BadInput(f"{run}: the {name} weights do not fit this run's {config['mdps']} MDPs of "
                       f"{config['env_id']}; re-run the phase that wrote {path.relative_to(run)}")
    return agent


def evaluation_methods(run: Path, config: dict, tasks: list[float], seed: int) -> tuple[dict, sac.SAC]:
    """Each method's policy and the tasks it is evaluated on (the teachers and the oracle only on
    the tasks they were trained on; tiMe and the context-free baselines everywhere), and the Batch
    SAC baseline itself, whose value estimates are recorded too."""
    _, act_dim, max_action = env_spaces(config)
    model = load_checked(run, config, "model", run / "model" / "time.safetensors", tiMe.load_model, None)
    teachers = load_checked(run, config, "teachers", run / "teachers" / "teachers.safetensors",
                            tiMe.load_teachers, config["mdps"])
    batch_sac_agent = load_checked(run, config, "Batch SAC baseline", run / "baselines" / "batch_sac.safetensors",
                                   sac.load_agent, 1)
    seen = [t for t in tasks if split_of(t, config) == "train"]
    seen_rows = rows_of(seen, config["train_tasks"])
    rng = np.random.default_rng(seed)
    methods = {
        "tiMe": (EmbeddingLog(tiMe.ZeroShotAgent(model, len(tasks), seed)), tasks),
        "teacher": (tiMe.MemorylessPolicy(lambda o: teachers.act(o, seen_rows)), seen),
        "batch_sac": (tiMe.MemorylessPolicy(lambda o: batch_sac_agent.act(o, deterministic=True)), tasks),
    }
    if config["phases"]["extract"]["teacher"]["kind"] == "bcq":
        bcq_merged = load_checked(run, config, "merged BCQ baseline", run / "baselines" / "bcq_merged.safetensors",
                                  bcq.load_agent, 1)
        methods["bcq_merged"] = (tiMe.MemorylessPolicy(bcq_merged.act), tasks)
    if "oracle" in phases_done(run):
        oracle = load_checked(run, config, "oracle", run / "oracle" / "oracle.safetensors",
                              tiMe.load_teachers, len(config["test_tasks"]))
        tested = [t for t in tasks if any(np.isclose(t, config["test_tasks"]))]
        tested_rows = rows_of(tested, config["test_tasks"])
        methods["oracle"] = (tiMe.MemorylessPolicy(lambda o: oracle.act(o, tested_rows)), tested)
    methods["random"] = (tiMe.MemorylessPolicy(lambda o: rng.uniform(-max_action, max_action, (len(o), act_dim))),
                         tasks)
    return methods, batch_sac_agent


def evaluate_phase(run: Path, config: dict, progress: Progress, tasks: list[float] | None = None,
                   episodes: int | None = None) -> list[dict]:
    """Zero-shot evaluation of tiMe and the baselines; merges its records into eval/results.json."""
    require(run, "distill", "distill")
    start = time.perf_counter()
    default_tasks = not tasks
    tasks = evaluation_tasks(config, tasks)
    episodes = episodes or config["phases"]["evaluate"]["episodes"]
    seed = config["seed"] + 40_000
    methods, batch_sac_agent = evaluation_methods(run, config, tasks, seed)
    obs_dim = env_spaces(config)[0]
    bar = progress.add_task("evaluate", total=len(methods), status="")
    records, trajectories = [], {}
    for method, (policy, method_tasks) in methods.items():
        progress.update(bar, status=method)
        if not method_tasks:
            progress.advance(bar)
            continue
        env_kwargs = [{config["parameter"]: t} for t in method_tasks]
        result = tiMe.run_episodes(policy, config["env_id"], env_kwargs, episodes, seed)
        for i, task in enumerate(method_tasks):
            returns = result["returns"][i]
            record = {"method": method, "task": float(task), "split": split_of(task, config),
                      "episodes": episodes, "return_mean": float(returns.mean()),
                      "return_std": float(returns.std()), "returns": returns.tolist(),
                      "discounted_return_mean": float(result["discounted_returns"][i].mean())}
            if "mean_velocity" in result:
                record["mean_velocity"] = float(result["mean_velocity"][i].mean())
            if method == "batch_sac":
                record["value_estimate"] = float(batch_sac_agent.value(result["trajectories"][i][:1])[0])
            records.append(record)
            if obs_dim == 2:  # the toy's trajectories are positions, worth a picture
                trajectories[f"{method}/{task:.6g}"] = result["trajectories"][i]
        progress.advance(bar)
    (run / "eval").mkdir(exist_ok=True)
    old = checked(report.load_results, run)
    fresh = {(r["method"], round(r["task"], 9)) for r in records}
    merged = [r for r in old if (r["method"], round(r["task"], 9)) not in fresh] + records
    write_json(run / "eval" / "results.json", sorted(merged, key=lambda r: (r["method"], r["task"])))
    if trajectories:
        old_trajectories = checked(report.load_eval_arrays, run, "trajectories")
        write_npz(run / "eval" / "trajectories.npz", {**old_trajectories, **trajectories})
    log = methods["tiMe"][0]
    if default_tasks and log.embeddings:
        write_npz(run / "eval" / "embeddings.npz", {
            "tasks": np.asarray(tasks), "task_index": np.concatenate(log.env_index),
            "embeddings": np.concatenate(log.embeddings)})
    if default_tasks:  # `evaluate --task ...` adds records but does not stand in for the phase
        mark_done(run, config, "evaluate", time.perf_counter() - start)
    return merged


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


PRECISION = typer.Option("fp32", help="fp32, or bf16: SAC and BCQ updates under bfloat16 autocast, critic "
                         "outputs in fp32; about 1.65x faster K = 29 updates on a CPU with AMX (BENCHMARKS.md)")


@app.command()
def collect(
    family: str = typer.Argument(..., help="task family: point, hopper or halfcheetah"),
    mdps: int = typer.Option(None, "--mdps", help="number of train MDPs (default: the family's)"),
    preset: str = typer.Option("default", help="budget preset: smoke, default or paper"),
    seed: int = typer.Option(0, help="random seed of every phase"),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    precision: str = PRECISION,
    out: Path = typer.Option(None, help="run folder (default: runs/<family>-n<N>-s<seed>-<time>)"),
) -> None:
    """Phase 0: train SAC online on each train MDP and keep its replay buffer as the data."""
    try:
        run, config = prepare_run(family, mdps, preset, seed, device, out, precision)
        with progress_display() as progress:
            collect_phase(run, config, progress)
    except BadInput as e:
        fail(str(e))
    console.print(f"buffers in {run / 'buffers'}")


def open_run(run: Path, device: str = "auto") -> dict:
    if not run.is_dir():
        raise BadInput(f"{run} is not a folder")
    config = read_run(run)
    missing = [key for key in ("family", "env_id", "parameter", "mdps", "train_tasks", "test_tasks", "seed",
                               "device", "phases") if key not in config]
    if missing:
        raise BadInput(f"{run}/config.json lacks {', '.join(missing)}")
    if config["family"] not in envs.FAMILIES:
        raise BadInput(f"{run}: unknown family {config['family']!r} in config.json")
    return {**config, "device": resolve_device(device)}


DEVICE = typer.Option("auto", help="auto, cpu or cuda (a run may move between machines)")


def run_phase(run: Path, phase, device: str) -> None:
    """One phase on an existing run folder, as its own command."""
    try:
        config = open_run(run, device)
        with progress_display() as progress:
            phase(run, config, progress)
    except BadInput as e:
        fail(str(e))


@app.command()
def extract(run: Path = typer.Argument(..., help="a run folder with buffers"), device: str = DEVICE) -> None:
    """Phase 1: teachers per MDP (BCQ, or Batch SAC for the toy) and the Batch SAC baseline."""
    run_phase(run, extract_phase, device)
    console.print(f"teachers in {run / 'teachers'}")


@app.command()
def distill(run: Path = typer.Argument(..., help="a run folder with teachers"), device: str = DEVICE) -> None:
    """Phase 2: distil the teachers into one tiMe model conditioned on an inferred MDP embedding."""
    run_phase(run, distill_phase, device)
    console.print(f"model in {run / 'model'}")


@app.command()
def evaluate(
    run: Path = typer.Argument(..., help="a run folder with a distilled model"),
    task: list[float] = typer.Option(None, "--task", help="task value(s) to test (default: train and test tasks)"),
    episodes: int = typer.Option(None, help="episodes per task (default: the preset's)"),
    oracle: bool = typer.Option(False, "--oracle", help="first train the oracle (SAC from scratch on each "
                                "test task, the collect budget) if the run has none"),
    device: str = DEVICE,
) -> None:
    """Zero-shot evaluation: tiMe, each MDP's teacher, the oracle, the context-free baselines, random."""
    try:
        config = open_run(run, device)
        if episodes is not None and episodes < 1:
            raise BadInput(f"--episodes must be at least 1, got {episodes}")
        with progress_display() as progress:
            if oracle:
                oracle_phase(run, config, progress)
            evaluate_phase(run, config, progress, task, episodes)
        console.print(results_table(run))
    except BadInput as e:
        fail(str(e))


@app.command("report")
def report_command(runs: list[Path] = typer.Argument(..., help="run folder(s) with eval/results.json; "
                                                      "several runs of one family get a table over seeds")) -> None:
    """Results table and figures (PNG in RUN/plots) from a run's files."""
    try:
        families = set()
        for run in runs:
            families.add(open_run(run, "cpu")["family"])
            require(run, "evaluate", "evaluate")
        if len(families) > 1:
            raise BadInput(f"the runs mix families ({', '.join(sorted(families))}); report one family at a time")
        paths = [path for run in runs for path in checked(report.make_plots, run)]
        for run in runs:
            console.print(results_table(run))
        if len(runs) > 1:
            console.print(seed_table(runs))
    except BadInput as e:
        fail(str(e))
    for path in paths:
        console.print(f"wrote {path}")


@app.command()
def run(
    family: str = typer.Argument("point", help="task family: point, hopper or halfcheetah"),
    mdps: int = typer.Option(None, "--mdps", help="number of train MDPs (default: the family's)"),
    preset: str = typer.Option("default", help="budget preset: smoke, default or paper"),
    seed: int = typer.Option(0, help="random seed of every phase"),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    precision: str = PRECISION,
    out: Path = typer.Option(None, help="run folder (default: runs/<family>-n<N>-s<seed>-<time>); "
                                        "an unfinished run there is resumed"),
    oracle: bool = typer.Option(True, help="train the oracle (SAC from scratch on each test task) that "
                                "normalized scores are measured against"),
) -> None:
    """The whole pipeline: collect -> extract -> distill -> oracle -> evaluate -> report."""
    try:
        folder, config = prepare_run(family, mdps, preset, seed, device, out, precision)
        with progress_display() as progress:
            collect_phase(folder, config, progress)
            extract_phase(folder, config, progress)
            distill_phase(folder, config, progress)
            if oracle:
                oracle_phase(folder, config, progress)
            if "evaluate" not in phases_done(folder):
                evaluate_phase(folder, config, progress)
        paths = checked(report.make_plots, folder)
        console.print(results_table(folder))
    except BadInput as e:
        fail(str(e))
    walls = phases_done(folder)
    console.print("wall time: " + ", ".join(f"{p} {v['wall_s']:.0f} s" for p, v in walls.items()))
    for path in paths:
        console.print(f"wrote {path}")


if __name__ == "__main__":
    app()
