"""The tiMe pipeline over a run folder: presets, the folder itself, the phases and evaluation.

No Typer and no Rich here: phases report through ``Progress`` (bars and lines of note), so a script
or a notebook drives them as ``cli.py`` does, for instance with plain printed lines::

    run = pipeline.Run.prepare("point", None, "smoke", 0, "cpu", Path("runs/try"))
    for phase in pipeline.PHASES:
        phase(run, pipeline.PrintProgress())

Every file is written atomically (``sac.write_atomic``: a temp file of a fresh name in the same
folder, then ``os.replace``), and a phase is marked done in ``phases.json`` only after all its
outputs are in place, so re-running into the same folder continues from the first phase that is not
done. One process at a time writes a run folder (``Run.lock``); a failed write, a damaged file of the
folder's bookkeeping and a network that diverged each stop the command with one line.
"""

from __future__ import annotations

import fcntl
import functools
import io
import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

import bcq
import cluster
import envs
import report
import sac
import tiMe

FAMILIES = envs.FAMILIES


class BadInput(cluster.FinalError):
    """A user mistake, or a failure the user must act on: reported as one line with exit status 2 (and
    not retried on Ray, where the same input fails the same way)."""


# Sizes a user cannot reach by accident, so that a typo fails at once instead of hanging on a
# config of millions of tasks or a rollout that never ends.
MAX_MDPS = 1024
MAX_EPISODES = 1000
MAX_TASKS = 1024


# --------------------------------------------------------------------------- presets

# Budgets per preset and family, as overrides of each algorithm file's config. `smoke` runs in
# seconds (tests); `default` is sized for a 2-core CPU; `paper` keeps the paper's budgets and
# network sizes (appendix B, rlkit SAC, Fujimoto's BCQ) and is meant for a GPU.
SMALL_TIME = dict(embedding_dim=8, encoder_width=32, state_action_width=32, state_action_dim=16,
                  model_width=8, q_width=32, generator_layers=2, generator_width=32,
                  perturbation_layers=2, perturbation_width=32, batch_per_task=16)
SMALL_BCQ = dict(hidden1=32, hidden2=32, vae_hidden=32, batch_size=64)
SMOKE_MUJOCO = dict(teacher=dict(SMALL_BCQ, updates=200), batch_sac=dict(hidden=32, batch_size=64),
                    batch_sac_updates=200, distill=dict(SMALL_TIME, updates=200), episodes=1)
PAPER_TIME = {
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
# step instead of 1; 40k env steps per MDP on hopper instead of 1M (halfcheetah keeps the paper's
# 60k: at 30k no agent in the data runs); BCQ 20k updates at 128-wide networks and VAE instead of
# 400-300 / 750 (halfcheetah: 10k at lr 6e-4, below); on hopper tiMe 20k updates instead of 200k
# (HOPPER_DISTILL below); on halfcheetah a 2x128 set encoder and 3x128 Q_S instead of 7x512 and
# 8x512. BCQ's targets keep Fujimoto's 10 perturbed proposals at the next state: with 5 the
# teachers train 1.4x faster and earn the same on seeds 1 and 2 (1.01 and 1.02 of the 10's, 10
# episodes per train task), but tiMe distilled from them, as tested over 4 rollout seeds, kept 0.96
# instead of 0.92 of the old teachers on seed 2 and 0.83 instead of 0.87 on seed 1, which the rule
# set before that run counts as a loss (BENCHMARKS.md "five target proposals"). A SAC minibatch of
# 128 instead of 256 made collect 1.5x faster but its data worse (the later half's return -82
# against -68 per 200 steps), so collect keeps 256.
# The halfcheetah distillation departs further, from what its diagnosis showed (BENCHMARKS.md,
# "Where the distillation loses"): Q_j differs between BCQ's candidate actions at a state by 0.1,
# forty times less than Q_S's error at the data's actions, so Q_S learns those differences
# directly (the ranking loss), and G_S needs 20k updates of 16 transitions per MDP at a cosine-
# annealed 1e-3 to match its teachers (|G_S - G_j|² 0.26 -> 0.09). On all 29 MDPs the same G_S
# (3x256) fit its teachers to only 0.26 and its candidates, even ranked by the teachers' own Q_j,
# lost a quarter of their return (diagnosis 0.74), so G_S is 512 wide (0.21; diagnosis 0.86, tiMe as
# tested 0.75 -> 0.88; BENCHMARKS.md, "halfcheetah-29 under the new default"); on the later-half data
# below, 4x768 (|G_S - G_j|² 0.12 -> 0.09 over seeds 0-2; tiMe as tested on the train tasks, 4 rollout
# seeds each, -72.2 -> -65.6, tasks below halfway 28 -> 24 of 348; BENCHMARKS.md "a 4x768 G_S, adopted").
# The paper's G_S is 7x750; 4x512 would save a third of the distillation but fit its teachers to 0.113
# instead of 0.091 and, given its MDP, kept 0.91 of them instead of 0.95 (seed 1; BENCHMARKS.md "seed 2
# from nothing on the AMD EPYC"). Distill takes about 12 minutes instead of 10. Its SAC and BCQ updates
# run in bf16 where the hardware has bf16 matrix units (``--precision auto``): in fp32 the 20k teachers
# did not fit the 90 minutes (on an AVX2-only AMD EPYC, fp32, seed 0 from nothing: 144 min, collect 47
# and extract 54 of them; seed 1 with freed memory kept, 109 min. Half the teachers' updates keep 0.91 of their return,
# half the distillation's 0.88 instead of 0.96 given the MDP, so neither cut is taken; BENCHMARKS.md
# "Can a smaller budget fit 90 minutes"). Half the teachers' updates at twice the lr, 6e-4, is
# taken: those teachers kept 0.998 and 0.990 of the 20k teachers at 3e-4 on seeds 1 and 2 (annealed
# to zero, ``cosine_decay``, 0.80), and tiMe distilled from them, as tested over 4 rollout seeds,
# kept 0.865 and 0.90 of the old teachers against the old tiMe's 0.869 and 0.92, inside the 0.97x
# set before the runs; the extract phase took 23-24 min instead of 35-43 (BENCHMARKS.md "BCQ at
# half its updates and twice the rate, distilled"). From nothing, in fp32 on 2-core AMD EPYCs, seeds
# 0, 1 and 2 then took 90.8, 99.95 (a slower day) and 89.9 min; in bf16 on a 2-core Xeon with AMX,
# 55.1, 54.1 and 56.2 min (BENCHMARKS.md "from nothing on the Xeon in bf16", "a third seed"). The
# distillation's 20k updates stay: 10k at 2e-3 fit G_S to 0.12 instead of 0.09 and, given its MDP,
# kept 0.96 of the teachers instead of 1.01 on seed 2 (BENCHMARKS.md "seed 0 from nothing on the AMD
# EPYC under BCQ at 10k").
# The oracle always gets the collect phase's budget.
# Phase 1 and the distillation read only the later half of each buffer (``recent_fraction`` 0.5):
# the collecting SAC learns to run after 30-40k of its 60k steps, and BCQ on the whole buffer stands
# at targets where the SAC ran. On seed 1's buffers (train tasks, diagnose seed) the teachers' return
# went from -74.6 to -48.4. Distilled on the whole buffers, at states those teachers never learnt
# from, tiMe kept 0.83 of them even told its MDP (the buffer embedding); distilled on their own half,
# 0.96, and the middle band runs. Acting, it then infers its MDP from every transition of the episode
# so far (``test_context`` "episode") rather than the last: over 4 rollout seeds tiMe as tested earns
# -65.8 against -70.6 on the last transition, and -82.1 under the old default (BENCHMARKS.md,
# "halfcheetah-29: the teachers' data, and acting on the whole episode").
# Acting, tiMe ranks 100 of G_S's proposals per step instead of BCQ's 10: in the middle of the
# velocity interval G_S only sometimes proposes actions that run, and with 10 the cheetah stood on
# 0.17 / 0.17 / 0.10 of the train tasks of seeds 0-2, with 100 on 0.10 / 0.07 / 0.10 (tiMe vs its
# teachers on the train tasks 0.90 -> 0.94; `bench/candidates.py`, BENCHMARKS.md). That choice was
# made on runs distilled with 10 candidates per state in the ranking loss, which keeps them
# (``ranking_candidates``): drawing the acting count there too made distill 3.7x slower
# (halfcheetah-mass, 12 against 45 updates/s) in a recipe no measurement had chosen.
HALFCHEETAH_DISTILL = dict(ranking_loss=True, updates=20_000, batch_per_task=16, lr=1e-3, cosine_decay=True,
                           generator_layers=4, generator_width=768, act_candidates=100)
# hopper keeps the paper's network sizes but takes halfcheetah's optimisation (ranking loss, 20k
# updates of 16 transitions per MDP, cosine-annealed 1e-3) and the toy's 10% of empty contexts. With
# the paper's loss and 10k updates of 4 transitions at 3e-4, G_S fit its teachers to 0.145 (their
# spread from their average: 0.27) and its candidates, even ranked by the teachers' own Q_j, lost
# a quarter of the return (diagnosis 0.77; tiMe as tested 0.74). With this recipe: 0.026, 0.99 and
# 0.96 (seed 0, train tasks only; bench/distill_recipes.py, BENCHMARKS.md "hopper: the distillation
# its diagnosis asked for"). The distill takes about 11 minutes instead of 1.5. At test tiMe acts
# on every transition of the episode so far (``test_context`` "episode"), not on the last one: f
# pools by a mean, so this is the many-transition context of the diagnosis's "tiMe, buffer
# embedding", grown from its own transitions. On the three seeds' train tasks (3 rollout seeds
# each; bench/test_context.py, BENCHMARKS.md "halfcheetah-29: the teachers' data, and acting on the
# whole episode") tiMe vs its teachers went
# from 0.99 / 0.93 / 0.99 to 1.07 / 1.08 / 1.05, and tasks below halfway from random to the teacher
# from 13 of 144 to none.
HOPPER_DISTILL = dict(ranking_loss=True, updates=20_000, batch_per_task=16, lr=1e-3, cosine_decay=True,
                      empty_context_fraction=0.1, test_context="episode")
# The thermostat (4 observations, 1 action, 96-step days) under 10 minutes on a 2-core CPU: SAC 64
# wide, 8k env steps per building (83 days: its episodes are short and its optimum is almost a
# function of the current observation), half an update per step; BCQ teachers 64 wide (VAE 64)
# with 6k updates (BCQ, as on MuJoCo, rather than the toy's Batch SAC: it also gives the merged-BCQ
# baseline); tiMe at 64-wide sizes, 8k updates at a cosine-annealed 1e-3 (what the toy and
# halfcheetah needed to fit Q_S finely; BENCHMARKS.md).
THERMOSTAT_DEFAULT = dict(
    collect=dict(total_steps=8_000, learning_starts=1_000, hidden=64, update_ratio=0.5, batch_size=128,
                 eval_every=1_000),
    teacher=dict(hidden1=64, hidden2=64, vae_hidden=64, updates=6_000),
    batch_sac=dict(hidden=64, batch_size=128), batch_sac_updates=6_000,
    distill=dict(embedding_dim=8, encoder_layers=2, encoder_width=64, state_action_width=64, state_action_dim=16,
                 model_width=16, q_width=64, generator_layers=2, generator_width=64, perturbation_layers=2,
                 perturbation_width=64, batch_per_task=32, updates=8_000, lr=1e-3, cosine_decay=True),
    episodes=5)
PRESETS: dict[str, dict[str, dict]] = {
    "smoke": {
        "point": dict(
            collect=dict(total_steps=600, learning_starts=200, hidden=32, batch_size=64, eval_every=300),
            teacher_kind="batch_sac", teacher=dict(hidden=32, batch_size=64), teacher_updates=300,
            batch_sac=dict(hidden=32, batch_size=64), batch_sac_updates=300,
            distill=dict(SMALL_TIME, updates=300), episodes=1),
        "hopper": dict(
            SMOKE_MUJOCO,
            collect=dict(total_steps=1_000, learning_starts=500, hidden=32, batch_size=64, eval_every=500)),
        "halfcheetah": dict(
            SMOKE_MUJOCO,
            collect=dict(total_steps=800, learning_starts=400, hidden=32, batch_size=64, eval_every=400)),
        "thermostat": dict(
            SMOKE_MUJOCO,
            collect=dict(total_steps=480, learning_starts=192, hidden=32, batch_size=64, eval_every=240)),
    },
    "default": {
        "point": dict(
            collect=dict(total_steps=5_000, learning_starts=1_000, hidden=64, batch_size=128, eval_every=500),
            teacher_kind="batch_sac", teacher=dict(hidden=64, batch_size=128), teacher_updates=10_000,
            batch_sac=dict(hidden=64, batch_size=128), batch_sac_updates=10_000,
            distill=dict(TOY_DISTILL, updates=40_000), episodes=5),
        "hopper": dict(
            collect=dict(total_steps=40_000, learning_starts=5_000, hidden=128, update_ratio=0.5,
                         eval_every=5_000),
            teacher=dict(hidden1=128, hidden2=128, vae_hidden=128, updates=20_000),
            batch_sac=dict(hidden=128), batch_sac_updates=10_000,
            distill=dict(PAPER_TIME["hopper"], **HOPPER_DISTILL), episodes=2),
        "halfcheetah": dict(
            collect=dict(total_steps=60_000, learning_starts=2_000, hidden=128, update_ratio=0.5,
                         eval_every=2_000),
            teacher=dict(hidden1=128, hidden2=128, vae_hidden=128, updates=10_000, lr=6e-4),
            batch_sac=dict(hidden=128), batch_sac_updates=10_000,
            distill=dict(HALFCHEETAH_DISTILL, embedding_dim=64, encoder_layers=2, encoder_width=128, q_layers=3,
                         q_width=128, test_context="episode"), episodes=2, precision="bf16", recent_fraction=0.5),
        "thermostat": THERMOSTAT_DEFAULT,
    },
    "paper": {
        "point": dict(
            collect=dict(total_steps=10_000, learning_starts=1_000, eval_every=1_000),
            teacher_kind="batch_sac", teacher=dict(), teacher_updates=10_000,
            batch_sac=dict(), batch_sac_updates=10_000,
            distill=dict(TOY_DISTILL, updates=40_000), episodes=5),
        "hopper": dict(
            collect=dict(total_steps=1_000_000, learning_starts=1_000, eval_every=10_000),
            teacher=dict(updates=100_000), batch_sac=dict(), batch_sac_updates=100_000,
            distill=dict(PAPER_TIME["hopper"], updates=200_000), episodes=5),
        "halfcheetah": dict(
            collect=dict(total_steps=60_000, learning_starts=1_000, eval_every=2_000),
            teacher=dict(updates=50_000), batch_sac=dict(), batch_sac_updates=50_000,
            distill=dict(PAPER_TIME["halfcheetah"], updates=200_000), episodes=5),
        # No paper budget exists for this family (the paper varies rewards only): the paper's
        # appendix-B sizes (SAC and BCQ defaults, tiMe's hopper sizes for 4 observations and 1 action)
        # with larger budgets than `default`: SAC's 20k steps per building are ~200 days.
        "thermostat": dict(
            collect=dict(total_steps=20_000, learning_starts=1_000, eval_every=1_000),
            teacher=dict(updates=50_000), batch_sac=dict(), batch_sac_updates=50_000,
            distill=dict(PAPER_TIME["hopper"], updates=200_000), episodes=5),
    },
}
# halfcheetah-mass is halfcheetah's robot with one reward for every MDP: it takes halfcheetah's
# budgets and recipe at every preset, for the same reasons (the comments above). Its distillation
# recipe (ranking loss, 20k updates) was chosen on the velocity family and is not re-tuned here;
# at `default` it keeps the whole buffers (the later half was not measured on this family) and the
# last transition as its context at test: acting on the whole episode lowered tiMe vs its teachers
# on its train tasks from 1.04 / 1.01 / 1.11 to 0.94 / 1.00 / 1.07 on its three seeds (3 rollout
# seeds each), and raised the tasks below halfway from random to the teacher from 3 of 144 to 14.
# Its G_S stays 3x512 and its teachers BCQ's 20k updates at 3e-4, what its three seeds were measured
# with (4x768 and 10k updates at 6e-4 were chosen on the velocity family and not measured here).
for _preset in PRESETS:
    PRESETS[_preset]["halfcheetah-mass"] = PRESETS[_preset]["halfcheetah"]
PRESETS["default"]["halfcheetah-mass"] = dict(
    PRESETS["default"]["halfcheetah"], recent_fraction=1.0,
    teacher=dict(PRESETS["default"]["halfcheetah"]["teacher"], updates=20_000, lr=3e-4),
    distill=dict(PRESETS["default"]["halfcheetah"]["distill"], test_context="recent", generator_layers=3,
                 generator_width=512))
# A family from any gymnasium env (``bmrl run --env-id``) gets budgets nobody measured on that env:
# the thermostat's, the smallest measured ones that learn a control task (64-wide networks, 8k env
# steps per MDP; 10 minutes for 8 MDPs of 96-step episodes on a 2-core CPU), and at `paper` the
# paper's appendix-B sizes. A user tunes them in the run's config.json.
ANY_ENV = "any gymnasium env"
for _preset in PRESETS:
    PRESETS[_preset][ANY_ENV] = PRESETS[_preset]["thermostat"]


def preset_row(preset: str, family: str) -> dict:
    return PRESETS[preset][family if family in FAMILIES else ANY_ENV]


def phase_settings(preset: str, family: str, precision: str = "fp32") -> dict:
    """Every setting of every phase, as stored in a run's config.json. ``precision`` applies to the
    SAC and BCQ updates (collect, extract, oracle) and to tiMe's heads (their output layers stay
    float32: see ``tiMe.head``)."""
    p = preset_row(preset, family)
    sac_config = replace(sac.SACConfig(), precision=precision)
    # The toy's phase 1 is Batch SAC per MDP (paper section 5.1); every other family's is BCQ.
    if p.get("teacher_kind", "bcq") == "batch_sac":
        teacher = {"kind": "batch_sac", "updates": p["teacher_updates"],
                   "sac": asdict(replace(sac_config, **p["teacher"]))}
    else:
        teacher = {"kind": "bcq", "bcq": asdict(replace(bcq.BCQConfig(precision=precision), **p["teacher"]))}
    return {
        "collect": asdict(replace(sac_config, **p["collect"])),
        "extract": {"teacher": teacher, "batch_sac": {
            "updates": p["batch_sac_updates"], "sac": asdict(replace(sac_config, **p["batch_sac"]))},
            "recent_fraction": p.get("recent_fraction", 1.0)},
        "distill": asdict(replace(tiMe.TiMeConfig(precision=precision), **p["distill"])),
        "evaluate": {"episodes": p["episodes"]},
    }


# What each phase adds to the run's seed, so that no two phases draw the same random numbers; one pair
# does: the oracle's SAC evaluates at its seed + 10_000, the diagnose seed, but on the test tasks, and
# diagnose on the train tasks (where a test task is a train task, the oracle is not trained). A run
# records the table in config.json ("seed_offsets"); runs from before the table use these values,
# which are the ones those runs had. (sac.py and bcq.py add 10_000 for their own evaluations, and
# tiMe.py's command line 20_000 for its test: those stay each file's own business.) Group g of a
# per-MDP phase adds g times GROUP_SEED_STRIDE, which is above every offset (``group_seed``).
GROUP_SEED_STRIDE = 100_000
SEED_OFFSETS = {"collect": 0, "teachers": 1, "batch_sac": 2, "distill": 3, "bcq_merged": 4,
                "value_check": 30_000, "evaluate": 40_000, "oracle": 50_000, "diagnose": 60_000}


# --------------------------------------------------------------------------- progress


class Progress(Protocol):
    """How a phase reports: bars it starts, updates and advances, and lines of note."""

    def bar(self, description: str, total: float) -> Any: ...

    def update(self, bar: Any, completed: float | None = None, status: str | None = None) -> None: ...

    def advance(self, bar: Any) -> None: ...

    def note(self, text: str) -> None: ...


@dataclass
class _Bar:
    description: str
    total: float
    completed: float = 0
    status: str = ""
    tenth: int = 0
    start: float = field(default_factory=time.perf_counter)


class PrintProgress:
    """Progress as plain lines (scripts, notebooks, log files): a bar's line at every tenth of it,
    written on ``update``, and every note."""

    def __init__(self, write: Callable[[str], None] = print):
        self.write, self.bars = write, []

    def bar(self, description: str, total: float) -> int:
        self.bars.append(_Bar(description, total))
        return len(self.bars) - 1

    def update(self, bar: int, completed: float | None = None, status: str | None = None) -> None:
        b = self.bars[bar]
        b.completed = b.completed if completed is None else completed
        b.status = b.status if status is None else status
        tenth = int(10 * b.completed / b.total) if b.total else 0
        if tenth > b.tenth:
            b.tenth = tenth
            self.write(f"{b.description}: {b.completed:.0f}/{b.total:.0f} {b.status} "
                       f"({time.perf_counter() - b.start:.0f} s)")

    def advance(self, bar: int) -> None:
        self.bars[bar].completed += 1

    def note(self, text: str) -> None:
        self.write(text)


def rate(progress: Progress, bar, description: str) -> Callable[[int, dict], None]:
    """An algorithm file's progress callback that moves ``bar``, shows the updates/s and stops the
    training at the first loss that is not finite."""
    def on_progress(step: int, info: dict) -> None:
        refuse_diverged_losses(description, step, info)
        progress.update(bar, step, f"{info['ups']:.0f} updates/s")
    return on_progress


# --------------------------------------------------------------------------- the run folder


def versions() -> dict[str, str]:
    import mujoco

    return {"python": platform.python_version(), "torch": torch.__version__,
            "gymnasium": gym.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__}


def machine(device: str) -> str:
    """The processor a phase ran on, for phases.json: a run resumed in another session may finish on
    another kind of CPU, and its phases' wall times are only comparable on the same one. With
    ``--engine ray`` it is the driver's; the groups ran wherever Ray placed them."""
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(device)
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or platform.machine()
    return f"{model}, {os.cpu_count()} logical CPUs"


def bf16_matrix_units(device: str) -> bool:
    """CUDA, or a CPU whose flags list bfloat16 matrix or dot-product units (AMX, AVX-512 BF16):
    where bf16 autocast pays (on other CPUs it is emulated and slower)."""
    if device == "cuda":
        return True
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, preset: str, family: str, device: str) -> str:
    """``auto``: the preset's precision (bf16 only where a preset says it was measured to keep the
    scores and is needed for the time budget) if the hardware has bf16 units, else fp32."""
    if precision == "auto":
        wanted = preset_row(preset, family).get("precision", "fp32")
        return "bf16" if wanted == "bf16" and bf16_matrix_units(device) else "fp32"
    if precision not in sac.PRECISIONS:
        raise BadInput(f"unknown precision {precision!r}; choose auto or one of {', '.join(sac.PRECISIONS)}")
    return precision


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise BadInput("--device cuda asked for, but torch sees no CUDA device")
    if device not in ("cpu", "cuda"):
        raise BadInput(f"unknown device {device!r}; choose auto, cpu or cuda")
    return device


# --------------------------------------------------------------------------- families from any env


def parse_tasks(text: str, option: str) -> list[float]:
    """Task values as given on the command line, comma- or space-separated: ``--tasks 8,9.5,11``."""
    values = [v for v in text.replace(",", " ").split()]
    try:
        tasks = [float(v) for v in values]
    except ValueError:
        raise BadInput(f"{option} takes numbers separated by commas, got {text!r}") from None
    if not tasks or not np.isfinite(tasks).all():
        raise BadInput(f"{option} takes finite numbers separated by commas, got {text!r}")
    return tasks


def quarter_points(train: list[float]) -> tuple[float, ...]:
    """Unseen tasks near both ends and the middle of the train tasks, a quarter of the way from one
    train task to the next: neither train tasks nor the sweep's midpoints."""
    train = sorted(train)
    if len(train) == 1:
        return (train[0],)
    gaps = sorted({0, (len(train) - 1) // 2, len(train) - 2})
    return tuple(train[i] + (train[i + 1] - train[i]) / 4 for i in gaps)


def env_family(env_id: str, parameter: str | None, train: list[float] | None,
               test: list[float] | None) -> envs.Family:
    """A family from any gymnasium env whose MDPs differ in one constructor keyword ``parameter``:
    ``env_id`` is a registered id, or ``module:Id`` whose module registers ``Id`` when imported
    (gymnasium's rule). The env is built at every task value now, so that a bad spec fails in one line
    here rather than inside a phase, and must have what bmrl's networks assume: flat Box spaces, the
    same at every task, actions in [-b, b] with one bound b, and a time limit."""
    if parameter is None or not train:
        raise BadInput("--env-id needs --task-kwarg NAME (the keyword the MDPs differ in) and --tasks V1,V2,... "
                       "(its train values)")
    test = list(quarter_points(train)) if not test else test
    if len(train) > MAX_MDPS or len(test) > MAX_TASKS:
        raise BadInput(f"at most {MAX_MDPS} train tasks and {MAX_TASKS} test tasks, got {len(train)} and {len(test)}")
    twins = [t for i, t in enumerate(train) if any(np.isclose(t, u) for u in train[:i])]
    if twins:
        raise BadInput(f"--tasks gives {twins[0]:g} twice; each MDP needs its own value")
    spaces, length = None, None
    for task in sorted(set(train) | set(test)):
        try:
            env = gym.make(env_id, **{parameter: task})
        except Exception as e:  # noqa: BLE001 (anything a user's env raises is this spec's fault)
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise BadInput(f"--env-id {env_id} with {parameter}={task:g} cannot be made: {reason}") from None
        env.close()
        here = (env.observation_space, env.action_space)
        if spaces is None:
            spaces, length = here, env.spec.max_episode_steps if env.spec is not None else None
        elif here != spaces:
            raise BadInput(f"--env-id {env_id}: its spaces at {parameter}={task:g} ({here[0]}, {here[1]}) differ from "
                           f"those at {parameter}={min(train + test):g} ({spaces[0]}, {spaces[1]})")
    obs_space, act_space = spaces
    if not all(isinstance(s, gym.spaces.Box) and len(s.shape) == 1 for s in spaces):
        raise BadInput(f"--env-id {env_id}: bmrl needs flat Box observation and action spaces, got {obs_space} and "
                       f"{act_space} (gymnasium.wrappers.FlattenObservation flattens observations)")
    bound = act_space.high[0]
    if not (np.isfinite(bound) and bound > 0 and (act_space.high == bound).all() and (act_space.low == -bound).all()):
        raise BadInput(f"--env-id {env_id}: bmrl needs actions in [-b, b] with one bound b for every dimension, got "
                       f"{act_space} (gymnasium.wrappers.RescaleAction rescales them to [-1, 1])")
    if length is None:
        raise BadInput(f"--env-id {env_id} has no time limit, so an evaluation episode might never end: register it "
                       "with max_episode_steps")
    every = train + test
    return envs.Family(env_id, env_id, parameter, min(every), max(every), len(train), int(length), tuple(test))


def file_name(family: str) -> str:
    """A family's name as part of a file or dataset name: an env id may hold ``/`` and ``:``."""
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in family)


def family_of(config: dict) -> envs.Family:
    """A run's family: a built-in one by name, or the one from any env that its config describes."""
    spec = config.get("family_spec")
    if spec is None:
        if config["family"] not in FAMILIES:
            raise BadInput(f"unknown family {config['family']!r} in config.json")
        return FAMILIES[config["family"]]
    try:
        return envs.Family(**{**spec, "test_tasks": tuple(spec["test_tasks"])})
    except (TypeError, KeyError):
        raise BadInput("config.json's family_spec is damaged: restore it, or start the run again") from None


def read_json(path: Path, what: str, recover: str):
    """A JSON object of the run's bookkeeping; a missing one is None, a damaged one BadInput that says
    how to recover (never silently read as empty)."""
    try:
        found = json.loads(path.read_bytes().decode())
    except FileNotFoundError:
        return None
    except OSError as e:
        raise BadInput(f"cannot read {path}: {e.strerror}") from None
    except ValueError as e:  # not UTF-8, or not JSON
        raise BadInput(f"{path} is damaged ({str(e).splitlines()[0]}): {what}; {recover}") from None
    if not isinstance(found, dict):
        raise BadInput(f"{path} is damaged (not a JSON object): {what}; {recover}")
    return found


def read_config(path: Path) -> dict:
    """The config of an existing run folder, or BadInput if the folder is not a bmrl run."""
    config = read_json(path / "config.json", "it holds the run's settings",
                       "restore it, or start the run again in a new folder")
    if config is None:
        raise BadInput(f"{path} is not a bmrl run folder (no config.json)")
    if config.get("bmrl_run") != 1:
        raise BadInput(f"{path} is not a bmrl run folder (config.json is not a bmrl run's)")
    if "phases" in config:
        check_phase_settings(path, config["phases"])
    return config


def whole_number(value) -> bool:
    """An int from JSON, not a bool (which Python counts as an int)."""
    return isinstance(value, int) and not isinstance(value, bool)


COUNTS = ("updates", "batch_size", "batch_per_task", "total_steps", "context_size", "eval_every",
          "eval_episodes")


def check_phase_settings(path: Path, phases: dict) -> None:
    """Build every phase's settings as the phase will, so that a setting a user mistyped or set out
    of range in config.json is one line before any work, not a traceback an hour into the run."""
    try:
        teacher = phases["extract"]["teacher"]
        parts = [("collect", sac.SACConfig, phases["collect"]),
                 ("extract.batch_sac.sac", sac.SACConfig, phases["extract"]["batch_sac"]["sac"]),
                 ("distill", tiMe.TiMeConfig, phases["distill"])]
        parts.append(("extract.teacher.bcq", bcq.BCQConfig, teacher["bcq"]) if teacher["kind"] == "bcq" else
                     ("extract.teacher.sac", sac.SACConfig, teacher["sac"]))
        episodes, fraction = phases["evaluate"]["episodes"], phases["extract"].get("recent_fraction", 1.0)
    except (KeyError, TypeError) as e:
        why = f"no {e}" if isinstance(e, KeyError) else e
        raise BadInput(f"{path}/config.json: its phase settings are damaged ({why}): restore them, "
                       "or start the run again in a new folder") from None
    for name, settings_class, settings in parts:
        try:
            settings_class(**settings)
        except (TypeError, ValueError) as e:
            raise BadInput(f"{path}/config.json: phases.{name}: {e}") from None
    # counts the dataclasses take as they come but no phase can run with: none at all is a traceback later
    counts = {f"{name}.{key}": settings[key] for name, _, settings in parts for key in COUNTS if key in settings}
    counts["extract.batch_sac.updates"] = phases["extract"]["batch_sac"].get("updates")
    if teacher["kind"] == "batch_sac":
        counts["extract.teacher.updates"] = teacher.get("updates")
    for name, value in counts.items():
        if not whole_number(value) or value < 1:
            raise BadInput(f"{path}/config.json: phases.{name} must be a whole number of at least 1, got {value!r}")
    if not whole_number(episodes) or not 1 <= episodes <= MAX_EPISODES:
        raise BadInput(f"{path}/config.json: phases.evaluate.episodes must be in [1, {MAX_EPISODES}], got {episodes!r}")
    if not (whole_number(fraction) or isinstance(fraction, float)) or not 0 < fraction <= 1:
        raise BadInput(f"{path}/config.json: phases.extract.recent_fraction must be in (0, 1], got {fraction!r}")


def refuse_diverged(name: str, network: torch.nn.Module) -> None:
    """A network with NaN or inf weights is never saved, marked done or evaluated."""
    state = network.state_dict()
    bad = [key for key, t in state.items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise BadInput(f"the {name} diverged: {len(bad)} of {len(state)} tensors hold NaN or inf ({bad[0]}, ...), "
                       "so it is neither saved nor used. Check the batches for values far out of range")


def refuse_diverged_losses(description: str, step: int, info: dict) -> None:
    """The same refusal while training, at the first report of a non-finite loss."""
    for key, value in info.items():
        if not np.isfinite(value).all():
            raise BadInput(f"{description}: {key} is NaN or inf by update {step}: the networks diverged, and "
                           "nothing of this phase was saved. Check the batches for values far out of range")


# A file under this bound in absolute value is within any env's sane range; past it, float32 data
# loses the precision the networks need, and their updates diverge (a probe: 18 of 22 tensors).
FAR_OUT_OF_RANGE = 1e6


def out_of_range(batch: dict[str, np.ndarray], max_action: float) -> list[str]:
    """What in one batch lies outside the env's action bound or far out of any sane range."""
    found = []
    if np.abs(batch["actions"]).max() > max_action * (1 + 1e-5):
        found.append(f"actions beyond the env's bound {max_action:g}")
    for key in ("obs", "next_obs", "rewards"):
        if np.abs(batch[key]).max() > FAR_OUT_OF_RANGE:
            found.append(f"{key} beyond ±{FAR_OUT_OF_RANGE:g}")
    return found


# The run folders this process holds the lock of: each its lock file's descriptor. A lock is taken
# once per process and given back by ``release_locks`` or when the process ends.
_LOCKS: dict[Path, int] = {}


def release_locks() -> None:
    while _LOCKS:
        os.close(_LOCKS.popitem()[1])


def checked(read, *args):
    """Read a run's file with ``read``; a damaged file becomes BadInput (its first line)."""
    try:
        return read(*args)
    except (OSError, ValueError) as e:
        raise BadInput(str(e).splitlines()[0]) from None


# What tiMe.TiMeConfig holds for acting, not for training: read from config.json at every evaluation.
ACTING = ("act_candidates", "shooting_candidates", "test_context", "test_context_size")


def acting(model: tiMe.TiMe) -> dict:
    """How ``model`` acts, for the records its rollouts write."""
    return {key: getattr(model.config, key) for key in ACTING}


class Run:
    """A run folder: its config, its done marks (``phases.json``) and the files the phases share.
    ``checkpoint_every_s`` is how often a long training inside a phase saves its state."""

    def __init__(self, path: Path, config: dict):
        self.path, self.config = path, config
        self.checkpoint_every_s = CHECKPOINT_EVERY_S
        self.engine, self.ray = "serial", cluster.RayOptions()  # where the groups run: never changes a result

    @classmethod
    def prepare(cls, family: str | envs.Family, mdps: int | None, preset: str, seed: int, device: str,
                out: Path | None, precision: str = "auto", train_tasks: list[float] | None = None,
                extra: dict | None = None, groups: int = 1) -> Run:
        """Validate the request and create (or reopen, for a resume) the run folder and its config.
        ``groups``: the per-MDP phases in that many groups of MDPs, each a model with a seed of its own.
        ``family`` is a built-in family's name or a family from any env (``env_family``), whose
        description the config keeps. ``train_tasks`` (default: the family's N evenly spaced) and
        ``extra`` keys of the config are for data that comes from elsewhere (``data.py``)."""
        if isinstance(family, envs.Family):
            fam = family
            extra = {**(extra or {}), "family_spec": {**asdict(fam), "test_tasks": list(fam.test_tasks)}}
            if mdps is not None and mdps != fam.default_mdps:
                raise BadInput(f"--mdps {mdps}, but --tasks gives {fam.default_mdps} train tasks; leave --mdps out")
            if train_tasks is None:
                raise BadInput(f"a family from {fam.env_id} needs its train tasks")
        elif family not in FAMILIES:
            raise BadInput(f"unknown family {family!r}; choose one of {', '.join(FAMILIES)}, or --env-id")
        else:
            fam = FAMILIES[family]
        family = fam.name
        if preset not in PRESETS:
            raise BadInput(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        n = fam.default_mdps if mdps is None else mdps
        if not 1 <= n <= MAX_MDPS:
            raise BadInput(f"--mdps must be in [1, {MAX_MDPS}], got {n}")
        if not 0 <= seed < 2**31:  # phases add offsets to the seed; numpy takes 0 .. 2**32 - 1
            raise BadInput(f"--seed must be in [0, 2**31), got {seed}")
        if not 1 <= groups <= n:
            raise BadInput(f"--groups must be in [1, {n}] (the number of MDPs), got {groups}")
        device = resolve_device(device)
        requested, precision = precision, resolve_precision(precision, preset, family, device)
        if out is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            out = Path("runs") / f"{file_name(family)}-n{n}-s{seed}-{stamp}"
        config = {
            "bmrl_run": 1, "family": family, "env_id": fam.env_id, "parameter": fam.parameter,
            "mdps": n, "train_tasks": fam.train_tasks(n) if train_tasks is None else train_tasks,
            "test_tasks": list(fam.test_tasks),
            "preset": preset, "seed": seed, "seed_offsets": SEED_OFFSETS, "precision": precision,
            "groups": groups, "group_seed_stride": GROUP_SEED_STRIDE,
            "device": device, "versions": versions(), "phases": phase_settings(preset, family, precision),
            **(extra or {}),
        }
        if "imported" in config:  # the order of someone else's data says nothing of when it was gathered
            config["phases"]["extract"]["recent_fraction"] = 1.0
        if out.exists() and not out.is_dir():
            raise BadInput(f"--out {out} exists and is not a folder")
        if out.is_dir() and any(p.name != ".lock" for p in out.iterdir()):  # a lock alone: nothing was written
            existing = {"precision": "fp32", "groups": 1, **read_config(out)}  # as runs from before these were
            if requested == "auto":  # resuming with the default keeps the run's own precision
                config["precision"] = existing["precision"]
            keys = ("family", "mdps", "preset", "seed", "precision", "family_spec", "groups")
            if any(existing.get(key) != config.get(key) for key in keys):
                held = ", ".join(f"{key}={existing.get(key)}" for key in keys if key in existing)
                raise BadInput(f"--out {out} holds another run ({held}); choose another folder")
            run = cls(out, {**existing, "device": device})  # a resumed run uses this machine's device
            run.lock()
            run.done()  # a damaged phases.json stops the resume here, before anything is redone
            return run
        run = cls(out, config)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise BadInput(f"cannot write the run folder {out}: {e.strerror or e}") from None
        run.lock()
        run.write("config.json", config)
        return run

    @classmethod
    def open(cls, path: Path, device: str = "auto") -> Run:
        """An existing run folder, on this machine's ``device``."""
        if not path.is_dir():
            raise BadInput(f"{path} is not a folder")
        config = read_config(path)
        missing = [key for key in ("family", "env_id", "parameter", "mdps", "train_tasks", "test_tasks", "seed",
                                   "device", "phases") if key not in config]
        if missing:
            raise BadInput(f"{path}/config.json lacks {', '.join(missing)}")
        try:
            family_of(config)
        except BadInput as e:
            raise BadInput(f"{path}: {e}") from None
        run = cls(path, {**config, "device": resolve_device(device)})
        run.lock()
        run.done()
        return run

    def lock(self) -> None:
        """Make this process the folder's one writer: an exclusive ``flock`` on RUN/.lock, which holds
        the holder's PID. The kernel drops the lock when its process dies, so a killed run's folder
        is taken over by the next command with no stale lock to clear."""
        key = self.path.resolve()
        if key in _LOCKS:
            return
        try:
            fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as e:
            raise BadInput(f"cannot write the run folder {self.path}: {e.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise BadInput(f"{self.path} is in use by another bmrl process (pid {holder}); wait for it to end "
                           "or stop it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _LOCKS[key] = fd

    @property
    def offline(self) -> bool:
        """The run's data came with no env to roll out in (``bmrl import --no-env``)."""
        return self.config["env_id"] is None

    def seed(self, name: str) -> int:
        """The seed of one part of the run: the run's seed plus that part's offset."""
        return self.config["seed"] + {**SEED_OFFSETS, **self.config.get("seed_offsets", {})}[name]

    def folder(self, name: str) -> Path:
        (self.path / name).mkdir(exist_ok=True)
        return self.path / name

    def write(self, name: str, data) -> None:
        """Write a file of the run atomically: a dict of arrays as .npz, bytes as they are, a str as
        text, else JSON. A write that fails is one line naming the file (BadInput)."""
        if name.endswith(".npz") and not isinstance(data, bytes):
            out = io.BytesIO()
            np.savez(out, **data)
            data = out.getvalue()
        elif isinstance(data, str):
            data = data.encode()
        elif not isinstance(data, bytes):
            data = json_bytes(data)
        try:
            sac.write_atomic(self.path / name, data)
        except OSError as e:
            raise BadInput(cannot_write(e)) from None

    def done(self) -> dict:
        """Phases whose outputs are complete (none before phases.json exists); BadInput if it is
        damaged, since reading it as empty would silently redo every finished phase."""
        path = self.path / "phases.json"
        recover = (f"delete it to redo every phase (the other files stay), or restore it from {path.name}'s "
                   "backup if you keep one")
        done = read_json(path, "it records which phases are finished", recover)
        if done is None:
            return {}
        if not all(name in PHASE_NAMES and isinstance(mark, dict) for name, mark in done.items()):
            raise BadInput(f"{path} is damaged (not a record of finished phases); {recover}")
        return done

    def mark_done(self, phase: str, wall_s: float, **extra) -> None:
        done = self.done()
        done[phase] = {"wall_s": round(wall_s, 2), "device": self.config["device"],
                       "machine": machine(self.config["device"]),
                       "finished": datetime.now().isoformat(timespec="seconds"), **extra}
        self.write("phases.json", done)

    def require(self, phase: str) -> None:
        if phase not in self.done():
            raise BadInput(f"{self.path} has no {phase} phase yet: run `bmrl {phase} {self.path}` first")

    def spaces(self) -> tuple[int, int, float]:
        """obs_dim, act_dim and the action bound of the run's env (or, with none, of its data)."""
        if self.offline:
            spaces = self.config["spaces"]
            return spaces["obs_dim"], spaces["act_dim"], spaces["action_bound"]
        env = family_of(self.config).make(self.config["train_tasks"][0])
        env.close()
        return env.observation_space.shape[0], env.action_space.shape[0], float(env.action_space.high[0])

    def buffers(self, progress: Progress | None = None) -> list[dict[str, np.ndarray]]:
        """The run's K batches, checked against the family's env: BadInput if anything is off, and a
        line of warning on ``progress`` for values out of the env's range."""
        if "collect" not in self.done():
            raise BadInput(f"{self.path} has no complete buffers: `bmrl run --out {self.path}` collects them")
        obs_dim, act_dim, max_action = self.spaces()
        batches = []
        for k in range(self.config["mdps"]):
            path = self.path / "buffers" / f"task_{k:02d}.npz"
            batch = checked(sac.load_batch, path)
            if len(batch["rewards"]) < 2:
                raise BadInput(f"{path}: a batch needs at least 2 transitions (one to learn from, one as context)")
            for key, dim in (("obs", obs_dim), ("next_obs", obs_dim), ("actions", act_dim)):
                if batch[key].ndim != 2 or batch[key].shape[1] != dim:
                    raise BadInput(f"{path}: {key} has shape {batch[key].shape}, but {self.config['env_id']} "
                                   f"needs {dim} columns")
            if progress and (found := out_of_range(batch, max_action)):
                progress.note(f"warning: {path.name} holds {', '.join(found)}; training may diverge")
            batches.append(batch)
        return batches

    def teacher_batches(self, progress: Progress | None = None,
                        fraction: float | None = None) -> list[dict[str, np.ndarray]]:
        """What the teachers learn from and tiMe distils them on: the last ``recent_fraction`` of
        every batch (phase 1's setting, unless ``fraction`` is given). The distillation reads the
        same transitions as its teachers: elsewhere their values and proposals are guesses it would
        be fitted to."""
        fraction = self.recent_fraction if fraction is None else fraction
        return [recent(batch, fraction) for batch in self.buffers(progress)]

    @property
    def recent_fraction(self) -> float:
        return self.config["phases"]["extract"].get("recent_fraction", 1.0)

    def distilled_batches(self, progress: Progress | None = None) -> list[dict[str, np.ndarray]]:
        """The batches the run's model was distilled on, its held-out share among them, as
        model/fidelity.json records; whole ones for a model distilled before that record, when the
        distillation read every batch whole whatever phase 1 read."""
        kept = read_json(self.path / "model" / "fidelity.json", "the distill phase's record",
                         "re-run `bmrl distill`") or {}
        return self.teacher_batches(progress, kept.get("recent_fraction", 1.0))

    def weights(self, name: str, file: str, load, k: int | None = None):
        """A weights file of the run, checked against the run's env and (given ``k``) its number of agents."""
        obs_dim, act_dim, _ = self.spaces()
        agent = checked(load, self.path / file, self.config["device"])
        inner = getattr(agent, "agent", agent)  # tiMe.Teachers wraps its agent
        refuse_diverged(f"{name} in {file}", inner)
        if (inner.obs_dim, inner.act_dim) != (obs_dim, act_dim) or k not in (None, getattr(inner, "k", None)):
            raise BadInput(f"{self.path}: the {name} weights do not fit this run's {self.config['mdps']} MDPs of "
                           f"{self.config['env_id']}; re-run the phase that wrote {file}")
        return agent

    def teachers(self) -> tiMe.Teachers:
        """Phase 1's K teachers, one per train MDP."""
        return self.weights("teachers", "teachers/teachers.safetensors", tiMe.load_teachers, self.config["mdps"])

    def model(self) -> tiMe.TiMe:
        """tiMe's weights, acting as config.json's distill settings say now: how many proposals it
        ranks and which context it acts on are read at every evaluation, not frozen at distillation,
        so a run re-evaluated after editing them acts on the new ones."""
        model = self.weights("model", "model/time.safetensors", tiMe.load_model)
        settings = self.config["phases"]["distill"]  # checked when config.json was read
        model.config = replace(model.config, **{key: settings[key] for key in ACTING if key in settings})
        return model


# --------------------------------------------------------------------------- checkpoints

# A phase killed halfway loses at most about this much of its training (a setting: --checkpoint-every).
CHECKPOINT_EVERY_S = 300.0


def report_every(updates: int) -> int:
    """Updates between progress reports (and checkpoint chances): about 20 per training, at most 500."""
    return max(1, min(500, updates // 20))


class Checkpoints:
    """One training's state inside a phase, RUN/checkpoints/<name>.safetensors: written at the
    training's progress reports once ``run.checkpoint_every_s`` has passed since the last, and at its
    end, so that a phase killed halfway goes on from there to the same bytes as an uninterrupted
    run, and a training already finished is not redone when a later one of its phase is killed.
    ``extra`` holds lists the pipeline fills beside the training (curve rows); they are saved with
    the state and filled back in by ``resume``. The phase deletes its checkpoints once it is done."""

    def __init__(self, run: Run, progress: Progress, name: str, total: int, extra: dict[str, list] | None = None):
        self.run, self.progress, self.name, self.total, self.extra = run, progress, name, total, extra or {}
        self.file = f"checkpoints/{name}.safetensors"
        self.last = time.monotonic()

    def resume(self) -> sac.TrainingState | None:
        path = self.run.path / self.file
        if not path.exists():
            return None
        try:
            with safe_open(str(path), framework="pt") as f:
                info = json.loads(f.metadata()["state"])
            tensors = load_file(str(path))
            for key, rows in info.pop("extra").items():
                self.extra[key][:] = rows
        except Exception as e:  # safetensors, json and a wrong layout each raise their own kinds
            raise BadInput(f"{path} is damaged ({str(e).splitlines()[0]}); delete it to redo that training "
                           "from its start") from None
        self.progress.note(f"{self.name}: going on from its checkpoint at {info['update']} of {self.total} "
                           f"({self.file})")
        return tensors, info

    def __call__(self, update: int, state: Callable[[], sac.TrainingState]) -> None:
        if update < self.total and time.monotonic() - self.last < self.run.checkpoint_every_s:
            return
        tensors, info = state()
        self.run.folder("checkpoints")
        metadata = {"state": json.dumps({**info, "extra": self.extra})}
        self.run.write(self.file, safetensors_bytes(tensors, metadata=metadata))
        self.last = time.monotonic()


# --------------------------------------------------------------------------- phases


def phase(name: str, needs: str | None = None, note: str = "{name}: already done"):
    """The bookkeeping of every phase, written once: a phase that phases.json says is done is skipped
    (unless ``again``), the phase it needs must be done, the process keeps freed memory
    (``cluster.keep_freed_memory``), and the phase is timed and marked done once all its outputs are
    in place."""
    def wrap(body):
        @functools.wraps(body)
        def run_phase(run: Run, progress: Progress, again: bool = False, **options) -> None:
            if name in run.done() and not again:
                progress.note(note.format(name=name, run=run.path))
                return
            if needs:
                run.require(needs)
            cluster.keep_freed_memory()
            start = time.perf_counter()
            try:
                body(run, progress, **options)
            except OSError as e:  # what the phase wrote before stays; it is not marked done
                raise BadInput(f"{name}: {cannot_write(e)}") from None
            run.mark_done(name, time.perf_counter() - start)
            for checkpoint in (run.path / "checkpoints").glob(f"{name}*.safetensors"):
                checkpoint.unlink()
            for part in (run.path / "groups").glob(f"{name}*"):  # the groups' marks and files, now merged
                part.unlink()
            if (run.path / "groups").is_dir() and not any((run.path / "groups").iterdir()):
                (run.path / "groups").rmdir()
        return run_phase
    return wrap


def cannot_write(e: OSError) -> str:
    return (f"cannot write {e.filename or 'a file'}: {e.strerror or e} "
            "(that file is as it was; finished phases stay done)")


def save(name: str, network: torch.nn.Module, save_file, path: Path) -> None:
    """Save one of the phases' networks, unless it diverged."""
    refuse_diverged(name, network)
    save_file(network, path)


# --------------------------------------------------------------------------- groups of MDPs
#
# Collect, the teachers and the oracle train one model per MDP. ``--groups G`` splits the MDPs into G
# contiguous groups, each one batched model with a seed of its own, run by ``--engine`` (cluster.py).
# A group's work reads no file of the run folder and returns the files it made, which ``run_groups``
# writes with the group's mark (RUN/groups/<phase>_gXX.json) as it finishes: a run killed halfway
# redoes only the groups that are missing. Several groups' weights are then merged into the one
# batched file of all K that the later phases read.


# The collect phase's SAC agents, all K in one batched file.
COLLECTED_SAC = "collect/sac.safetensors"


def group_indices(n: int, groups: int) -> list[list[int]]:
    """``n`` MDPs (or test tasks) in ``groups`` contiguous groups whose sizes differ by at most one;
    fewer groups where ``n`` is smaller."""
    return [part.tolist() for part in np.array_split(np.arange(n), min(groups, n))]


def group_jobs(run: Run, progress: Progress, key: str, description: str, n: int, total: int,
               make_args: Callable[[int, list[int], str], tuple], work) -> list[cluster.Job]:
    """One job per group of ``n`` items: ``work(progress, *make_args(g, indices, shown))``, where
    ``shown`` is the group's description. In-process, a group also keeps checkpoints of its training
    (``total`` steps) in the run folder, named ``key`` (one group: as runs without groups had them)
    or ``key-gXX``."""
    parts = group_indices(n, run.config.get("groups", 1))
    jobs = []
    for g, indices in enumerate(parts):
        one = len(parts) == 1
        shown = description if one else f"{description} group {g + 1}/{len(parts)}"
        checkpoints = Checkpoints(run, progress, key if one else f"{key}-g{g:02d}", total)
        jobs.append(cluster.Job(shown, work, make_args(g, indices, shown), key=f"{key}_g{g:02d}",
                                local=lambda c=checkpoints: {"checkpoint": c, "resume": c.resume()}))
    return jobs


def run_groups(run: Run, progress: Progress, jobs: list[cluster.Job]) -> None:
    """Run the jobs that have no mark yet on the run's engine, writing each one's files as it ends."""
    todo = []
    for job in jobs:
        if (run.path / "groups" / f"{job.key}.json").exists():
            progress.note(f"{job.name}: already done")
        else:
            todo.append(job)

    def on_done(job: cluster.Job, files: dict[str, bytes]) -> None:
        for name, data in files.items():  # an OSError here is the phase's one line (``phase``)
            run.folder(str(Path(name).parent))
            sac.write_atomic(run.path / name, data)
        run.folder("groups")
        run.write(f"groups/{job.key}.json", {"files": sorted(files),
                                             "finished": datetime.now().isoformat(timespec="seconds")})

    try:
        cluster.run_jobs(todo, run.engine, progress, on_done, run.ray)
    except cluster.ClusterError as e:
        raise BadInput(str(e)) from None


def group_seed(run: Run, name: str, group: int) -> int:
    """Group g's seed: its phase's plus g strides. Group 0's is the phase's own, so one group is the
    run without groups, seed for seed."""
    return run.seed(name) + run.config.get("group_seed_stride", GROUP_SEED_STRIDE) * group


def batched_like(agent: torch.nn.Module, k: int) -> torch.nn.Module:
    """A fresh batched agent of ``agent``'s kind, sizes and config with ``k`` agents."""
    if isinstance(agent, bcq.BCQ):
        return bcq.BCQ(k, agent.obs_dim, agent.act_dim, agent.max_action, agent.config)
    scale, bias = agent.actor.action_scale.cpu().numpy(), agent.actor.action_bias.cpu().numpy()
    return sac.SAC(k, agent.obs_dim, agent.act_dim, bias - scale, bias + scale, agent.config)


def per_agent(tensor: torch.Tensor, k: int) -> torch.Tensor:
    """A batched agent's tensor as [members, k, ...]: one of K rows (agent k at row k) as [1, K, ...],
    one of 2K (the twin critics, member q * K + k) as [2, K, ...]."""
    return tensor.view(-1, k, *tensor.shape[1:])


def merge_agents(parts: list[torch.nn.Module]) -> torch.nn.Module:
    """The groups' batched agents (SAC or BCQ, in group order) as one batched agent of all K; a tensor
    that does not grow with K is shared by all agents."""
    full = batched_like(parts[0], sum(part.k for part in parts))
    merged = {}
    for name, target in full.state_dict().items():
        tensors = [part.state_dict()[name].cpu() for part in parts]
        merged[name] = (tensors[0] if target.shape == tensors[0].shape else
                        torch.cat([per_agent(t, part.k) for t, part in zip(tensors, parts)], 1).view(target.shape))
    full.load_state_dict(merged)
    return full


def select_agents(agent: torch.nn.Module, rows: list[int]) -> torch.nn.Module:
    """Agents ``rows`` of a batched agent, in that order, as a batched agent of their own."""
    chosen = batched_like(agent, len(rows))
    wider = batched_like(agent, agent.k + 1).state_dict()  # the tensors that grow with K are per agent
    state = {}
    for name, tensor in agent.state_dict().items():
        tensor = tensor.cpu()
        state[name] = (tensor if wider[name].shape == tensor.shape else
                       per_agent(tensor, agent.k)[:, rows].reshape(-1, *tensor.shape[1:]))
    chosen.load_state_dict(state)
    return chosen


def merge_group_files(run: Run, paths: list[str], load, save_file, out: str) -> None:
    """Several groups' weights files as the one file ``out`` of all K (one group's file is ``out``)."""
    if len(paths) > 1:
        parts = [checked(load, run.path / path) for path in paths]
        save_file(merge_agents(parts), run.folder(str(Path(out).parent)) / Path(out).name)


def online_sac(progress: Progress, description: str, env_id: str, parameter: str, tasks: list[float],
               settings: dict, seed: int, device: str, show_eval: bool = False, checkpoint=None, resume=None):
    """SAC from scratch on each of ``tasks`` with the collect phase's settings: (agent, buffer, curve)."""
    sac_cfg = sac.SACConfig(**settings)
    bar = progress.bar(description, sac_cfg.total_steps)
    last_eval = ""

    def on_progress(step: int, info: dict) -> None:
        nonlocal last_eval
        refuse_diverged_losses(description, info["updates"], info)
        if "eval_return" in info:
            last_eval = f"eval return {np.mean(info['eval_return']):.1f}"
        status = f"{info['sps'] * len(tasks):.0f} env steps/s"
        progress.update(bar, step, f"{status}  {last_eval}" if show_eval else status)

    env_kwargs = [{parameter: task} for task in tasks]
    return sac.train_online(env_id, env_kwargs, sac_cfg, seed, device, on_progress, checkpoint, resume)


def json_bytes(data) -> bytes:
    return (json.dumps(data, indent=2) + "\n").encode()


def collect_work(progress: Progress, description: str, env_id: str, parameter: str, tasks: list[float],
                 indices: list[int], settings: dict, seed: int, device: str, run_seed: int, out: str,
                 checkpoint=None, resume=None) -> dict[str, bytes]:
    """One group of the collect phase: its MDPs' batches, their records, SAC's eval curves and its
    agents' weights (``out``)."""
    agent, buffer, curve = online_sac(progress, description, env_id, parameter, tasks, settings, seed, device,
                                      True, checkpoint, resume)
    # NaN weights would also have acted NaN into the buffers, so neither is written
    refuse_diverged("collect SAC", agent)
    files = {out: sac.agent_bytes(agent)}
    for j, (k, task) in enumerate(zip(indices, tasks)):
        batch = buffer.to_numpy(j)
        files[f"buffers/task_{k:02d}.npz"] = sac.batch_bytes(batch)
        files[f"buffers/task_{k:02d}.json"] = json_bytes({
            "env_id": env_id, "parameter": parameter, "task": task, "steps": int(len(batch["rewards"])),
            "seed": run_seed, "source": "sac online"})
        rows = "".join(f"{int(row[0])},{row[1 + j]:.6g}\n" for row in curve)
        files[f"curves/task_{k:02d}.csv"] = ("env_steps,eval_return\n" + rows).encode()
    return files


@phase("collect", note="collect: already done in {run}")
def collect(run: Run, progress: Progress) -> None:
    """Phase 0: online SAC on every train MDP; each replay buffer becomes that MDP's batch. The SAC
    agents are kept too (collect/sac.safetensors): where a test task is a train task, they are its
    oracle."""
    config = run.config
    tasks = config["train_tasks"]
    whole = len(group_indices(len(tasks), config.get("groups", 1))) == 1
    out = lambda g: COLLECTED_SAC if whole else f"groups/collect_g{g:02d}.safetensors"  # noqa: E731
    jobs = group_jobs(
        run, progress, "collect", "collect (SAC)", len(tasks), config["phases"]["collect"]["total_steps"],
        lambda g, indices, shown: (shown, config["env_id"], config["parameter"], [tasks[k] for k in indices], indices,
                                   config["phases"]["collect"], group_seed(run, "collect", g), config["device"],
                                   config["seed"], out(g)),
        collect_work)
    run_groups(run, progress, jobs)
    if not whole:
        merge_group_files(run, [out(g) for g in range(len(jobs))], sac.load_agent, sac.save_agent, COLLECTED_SAC)


def train_batch_sac(progress: Progress, description: str, batches, settings: dict, max_action: float, seed: int,
                    device: str, on_chunk=None, chunks: int = 1, checkpoint=None, resume=None) -> sac.SAC:
    """Batch SAC (paper section 5.1) with a bar: one agent per given batch, trained with no env at all."""
    updates = settings["updates"]
    bar = progress.bar(description, updates)
    return sac.train_batch_agents(batches, -max_action, max_action, sac.SACConfig(**settings["sac"]), updates,
                                  seed, device, rate(progress, bar, description), on_chunk, chunks,
                                  report_every(updates), checkpoint, resume)


def train_bcq(progress: Progress, description: str, batches, settings: dict, max_action: float, seed: int,
              device: str, checkpoint=None, resume=None) -> bcq.BCQ:
    cfg = bcq.BCQConfig(**settings)
    bar = progress.bar(description, cfg.updates)
    return bcq.train(batches, max_action, cfg, seed, device, rate(progress, bar, description),
                     report_every(cfg.updates), checkpoint, resume)


def teachers_work(progress: Progress, description: str, teacher: dict, batches, max_action: float, seed: int,
                  device: str, out: str, checkpoint=None, resume=None) -> dict[str, bytes]:
    """One group of teachers (BCQ, or Batch SAC for the toy), one per MDP of the group: its weights file."""
    if teacher["kind"] == "bcq":
        agent = train_bcq(progress, description, batches, teacher["bcq"], max_action, seed, device, checkpoint,
                          resume)
        refuse_diverged("BCQ teachers", agent)
        return {out: bcq.agent_bytes(agent)}
    agent = train_batch_sac(progress, description, batches, teacher, max_action, seed, device,
                            checkpoint=checkpoint, resume=resume)
    refuse_diverged("Batch SAC teachers", agent)
    return {out: sac.agent_bytes(agent)}


def recent(batch: dict[str, np.ndarray], fraction: float) -> dict[str, np.ndarray]:
    """The last ``fraction`` of a batch's transitions: a collect buffer holds the collecting SAC's
    whole history in the order it was gathered, its later part from the better policy."""
    if fraction >= 1:
        return batch
    n = max(1, round(fraction * len(batch["rewards"])))
    return {key: value[-n:] for key, value in batch.items()}


@phase("extract")
def extract(run: Run, progress: Progress) -> None:
    """Phase 1: a teacher per MDP (BCQ; Batch SAC for the toy) and the Batch SAC baseline, on the
    last ``recent_fraction`` of every batch (the teachers and both merged baselines alike)."""
    config = run.config
    settings = config["phases"]["extract"]
    batches = run.teacher_batches(progress)
    _, _, max_action = run.spaces()
    teacher = settings["teacher"]
    description = f"extract: {'BCQ' if teacher['kind'] == 'bcq' else 'Batch SAC'} teachers"
    updates = teacher["bcq"]["updates"] if teacher["kind"] == "bcq" else teacher["updates"]
    out = lambda g, indices: ("teachers/teachers.safetensors" if len(indices) == len(batches)  # noqa: E731
                              else f"groups/extract_teachers_g{g:02d}.safetensors")
    jobs = group_jobs(run, progress, "extract-teachers", description, len(batches), updates,
                      lambda g, indices, shown: (shown, teacher, [batches[k] for k in indices], max_action,
                                                 group_seed(run, "teachers", g), config["device"], out(g, indices)),
                      teachers_work)
    run_groups(run, progress, jobs)
    merge_group_files(run, [job.args[-1] for job in jobs],
                      bcq.load_agent if teacher["kind"] == "bcq" else sac.load_agent,
                      bcq.save_agent if teacher["kind"] == "bcq" else sac.save_agent, "teachers/teachers.safetensors")

    # The baseline that shows MDP mis-identification: Batch SAC on all batches merged, no task
    # information. Every tenth of training, its value estimate at each train task's first state
    # is set against the discounted return it actually gets there.
    merged = {key: np.concatenate([b[key] for b in batches]) for key in sac.BUFFER_KEYS}
    env_kwargs = [{config["parameter"]: task} for task in config["train_tasks"]]
    rows: list[str] = []

    def value_check(updates: int, agent: sac.SAC) -> None:
        result = tiMe.run_episodes(tiMe.MemorylessPolicy(lambda o: agent.act(o, deterministic=True)),
                                   config["env_id"], env_kwargs, 1, run.seed("value_check"), agent.config.gamma)
        first_states = np.stack([t[0] for t in result["trajectories"]])
        for task, value, disc, ret in zip(config["train_tasks"], agent.value(first_states),
                                          result["discounted_returns"][:, 0], result["returns"][:, 0]):
            rows.append(f"{updates},{task:.6g},{value:.6g},{disc:.6g},{ret:.6g}")

    checkpoints = Checkpoints(run, progress, "extract-batch_sac", settings["batch_sac"]["updates"], {"rows": rows})
    baseline = train_batch_sac(progress, "extract: Batch SAC (merged)", [merged], settings["batch_sac"], max_action,
                               run.seed("batch_sac"), config["device"], None if run.offline else value_check, 10,
                               checkpoints, checkpoints.resume())
    save("Batch SAC baseline", baseline, sac.save_agent, run.folder("baselines") / "batch_sac.safetensors")
    if rows:  # none where the data came with no env
        run.folder("curves")
        run.write("curves/batch_sac_value.csv", "\n".join(["updates,task,value_estimate,discounted_return,return",
                                                           *rows]) + "\n")
    if teacher["kind"] == "bcq":
        # The second context-free baseline: one BCQ, with the teachers' settings, on all batches merged.
        checkpoints = Checkpoints(run, progress, "extract-bcq_merged", teacher["bcq"]["updates"])
        merged_bcq = train_bcq(progress, "extract: BCQ (merged)", [merged], teacher["bcq"], max_action,
                               run.seed("bcq_merged"), config["device"], checkpoints, checkpoints.resume())
        save("merged BCQ baseline", merged_bcq, bcq.save_agent, run.folder("baselines") / "bcq_merged.safetensors")


@phase("distill", needs="extract")
def distill(run: Run, progress: Progress) -> None:
    """Phase 2: tiMe distils the teachers into Q_S (G_S, xi_S) with the set encoder f and E, P, on all
    but a held-out share of each MDP's batch. Each loss term's curve goes to curves/distill.csv, and
    what the model kept of its teachers on the held-out share to model/fidelity.json."""
    batches = run.teacher_batches(progress)
    _, _, max_action = run.spaces()
    teachers = run.teachers()
    cfg = tiMe.TiMeConfig(**run.config["phases"]["distill"])
    seed = run.seed("distill")
    train, held_out = tiMe.split_holdout(batches, cfg.holdout_fraction, seed)
    bar = progress.bar("distill: tiMe", cfg.updates)
    curve: list[dict] = []

    def on_progress(update: int, info: dict) -> None:
        refuse_diverged_losses("distill", update, info)
        curve.append({"update": update, **info})
        progress.update(bar, update, f"{info['ups']:.0f} updates/s, Q_S loss {info['q']:.3g}")

    checkpoints = Checkpoints(run, progress, "distill", cfg.updates, {"curve": curve})
    model = tiMe.train(train, teachers, max_action, cfg, seed, run.config["device"], on_progress,
                       report_every(cfg.updates), checkpoints, checkpoints.resume())
    save("tiMe model", model, tiMe.save_model, run.folder("model") / "time.safetensors")
    columns = list(curve[0])
    run.folder("curves")
    run.write("curves/distill.csv", ",".join(columns) + "\n" + "".join(
        ",".join(f"{row[c]:.6g}" for c in columns) + "\n" for row in curve))
    kept = tiMe.fidelity(model, teachers, held_out, train, run.config["train_tasks"], seed)
    # which part of each batch it was distilled on: what diagnose must split the same way
    kept["recent_fraction"] = run.recent_fraction
    run.write("model/fidelity.json", kept)
    mean = kept["mean"]
    progress.note(f"distill: on held-out transitions Q_S picks Q_j's action at {mean['q_agreement']:.0%} of states "
                  f"(regret {mean['q_regret']:.2f} spreads); embedding -> task R² {kept['probe']['r2_buffer']:.2f}")


NO_ENV = ("{phase}: the data came with no env to roll out in, so nothing to do; what can be measured offline, "
          "what the distillation kept of its teachers on held-out transitions and the embedding probe, is in "
          "model/fidelity.json (bmrl report)")


def oracle_work(progress: Progress, description: str, env_id: str, parameter: str, tasks: list[float],
                settings: dict, seed: int, device: str, out: str, curve_out: str, checkpoint=None,
                resume=None) -> dict[str, bytes]:
    """One group of the oracle: its SAC agents' weights and eval curves."""
    agent, _, curve = online_sac(progress, description, env_id, parameter, tasks, settings, seed, device,
                                 checkpoint=checkpoint, resume=resume)
    refuse_diverged("oracle", agent)
    rows = "".join(f"{int(row[0])},{task:.6g},{row[1 + k]:.6g}\n" for k, task in enumerate(tasks) for row in curve)
    return {out: sac.agent_bytes(agent), curve_out: ("env_steps,task,eval_return\n" + rows).encode()}


@phase("oracle")
def oracle(run: Run, progress: Progress) -> None:
    """The paper's comparison: SAC trained online from scratch on each test task, with the per-MDP
    budget of the collect phase. It is the normalized score's reference and never trains tiMe. Where
    every test task is a train task (the toy), the collect phase already did exactly that training:
    its agents are the oracle."""
    if run.offline:
        progress.note(NO_ENV.format(phase="oracle"))
        return
    config = run.config
    tasks = config["test_tasks"]
    rows = [next((j for j, train in enumerate(config["train_tasks"]) if np.isclose(task, train)), None)
            for task in tasks]
    if None not in rows and (run.path / COLLECTED_SAC).exists():
        save("oracle", select_agents(checked(sac.load_agent, run.path / COLLECTED_SAC), rows), sac.save_agent,
             run.folder("oracle") / "oracle.safetensors")
        curve = lambda j: np.loadtxt(run.path / f"curves/task_{j:02d}.csv", delimiter=",", skiprows=1, ndmin=2)  # noqa: E731
        run.write("curves/oracle.csv", "env_steps,task,eval_return\n" + "".join(
            f"{int(step)},{task:.6g},{value:.6g}\n" for task, j in zip(tasks, rows)
            for step, value in checked(curve, j)))
        progress.note("oracle: every test task is a train task, so the oracle is the collect phase's SAC on it")
        return
    whole = len(group_indices(len(tasks), config.get("groups", 1))) == 1
    files = lambda g: (("oracle/oracle.safetensors", "curves/oracle.csv") if whole  # noqa: E731
                       else (f"groups/oracle_g{g:02d}.safetensors", f"groups/oracle_g{g:02d}.csv"))
    jobs = group_jobs(
        run, progress, "oracle", "oracle: SAC on the test tasks", len(tasks),
        config["phases"]["collect"]["total_steps"],
        lambda g, indices, shown: (shown, config["env_id"], config["parameter"], [tasks[k] for k in indices],
                                   config["phases"]["collect"], group_seed(run, "oracle", g), config["device"],
                                   *files(g)),
        oracle_work)
    run_groups(run, progress, jobs)
    if not whole:
        merge_group_files(run, [files(g)[0] for g in range(len(jobs))], sac.load_agent, sac.save_agent,
                          "oracle/oracle.safetensors")
        rows = [row for g in range(len(jobs)) for row in (run.path / files(g)[1]).read_text().splitlines()[1:]]
        run.write("curves/oracle.csv", "env_steps,task,eval_return\n" + "".join(f"{row}\n" for row in rows))


# --------------------------------------------------------------------------- evaluation


def checked_episodes(episodes: int | None, config: dict) -> int:
    """Episodes per task: the preset's unless given, within [1, MAX_EPISODES]."""
    if episodes is None:
        return config["phases"]["evaluate"]["episodes"]
    if not 1 <= episodes <= MAX_EPISODES:
        raise BadInput(f"--episodes must be in [1, {MAX_EPISODES}], got {episodes}")
    return episodes


def sweep_tasks(config: dict) -> list[float]:
    """Unseen tasks across the whole interval: the midpoints between neighbouring train tasks."""
    train = np.sort(np.asarray(config["train_tasks"], dtype=np.float64))
    return ((train[:-1] + train[1:]) / 2).tolist()


def evaluation_tasks(config: dict, tasks: list[float] | None = None) -> list[float]:
    """``tasks``, checked against the family's interval (default: train, test and sweep tasks), sorted
    and without repeats."""
    fam = family_of(config)
    if tasks:
        if len(tasks) > MAX_TASKS:
            raise BadInput(f"at most {MAX_TASKS} tasks per evaluation, got {len(tasks)}")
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
        informed = self.agent.informed().cpu().numpy()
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


def random_policy(rng: np.random.Generator, max_action: float, act_dim: int) -> tiMe.MemorylessPolicy:
    """Uniform random actions: the floor every normalized score starts from."""
    return tiMe.MemorylessPolicy(lambda o: rng.uniform(-max_action, max_action, (len(o), act_dim)))


def evaluation_methods(run: Run, tasks: list[float], seed: int) -> tuple[dict, sac.SAC]:
    """Each method's policy and the tasks it is evaluated on (the teachers and the oracle only on
    the tasks they were trained on; tiMe and the context-free baselines everywhere), and the Batch
    SAC baseline itself, whose value estimates are recorded too."""
    config = run.config
    _, act_dim, max_action = run.spaces()
    model = run.model()
    teachers = run.teachers()
    batch_sac_agent = run.weights("Batch SAC baseline", "baselines/batch_sac.safetensors", sac.load_agent, 1)
    seen = [t for t in tasks if split_of(t, config) == "train"]
    seen_rows = rows_of(seen, config["train_tasks"])
    rng = np.random.default_rng(seed)
    methods = {
        "tiMe": (EmbeddingLog(tiMe.ZeroShotAgent(model, len(tasks), seed)), tasks),
        "teacher": (tiMe.MemorylessPolicy(lambda o: teachers.act(o, seen_rows)), seen),
        "batch_sac": (tiMe.MemorylessPolicy(lambda o: batch_sac_agent.act(o, deterministic=True)), tasks),
    }
    if config["phases"]["extract"]["teacher"]["kind"] == "bcq":
        bcq_merged = run.weights("merged BCQ baseline", "baselines/bcq_merged.safetensors", bcq.load_agent, 1)
        methods["bcq_merged"] = (tiMe.MemorylessPolicy(bcq_merged.act), tasks)
    if "oracle" in run.done():
        oracle = run.weights("oracle", "oracle/oracle.safetensors", tiMe.load_teachers, len(config["test_tasks"]))
        tested = [t for t in tasks if any(np.isclose(t, config["test_tasks"]))]
        tested_rows = rows_of(tested, config["test_tasks"])
        methods["oracle"] = (tiMe.MemorylessPolicy(lambda o: oracle.act(o, tested_rows)), tested)
    methods["random"] = (random_policy(rng, max_action, act_dim), tasks)
    return methods, batch_sac_agent


def evaluate_tasks(run: Run, progress: Progress, tasks: list[float] | None = None,
                   episodes: int | None = None) -> list[dict]:
    """Zero-shot evaluation of tiMe and the baselines on ``tasks`` (default: train, test and sweep
    tasks, with tiMe's embeddings logged too); merges its records into eval/results.json."""
    if run.offline:
        raise BadInput(NO_ENV.format(phase="evaluate").replace("so nothing to do", "so no task to roll out in"))
    run.require("distill")
    config = run.config
    default_tasks = not tasks
    tasks = evaluation_tasks(config, tasks)
    episodes = checked_episodes(episodes, config)
    seed = run.seed("evaluate")
    methods, batch_sac_agent = evaluation_methods(run, tasks, seed)
    # the files this merges into, read before anything is rolled out: a damaged one stops it here
    old = checked(report.load_results, run.path)
    # the toy's trajectories are positions on its plane, worth a picture
    positions = config["family"] == "point"
    old_trajectories = checked(report.load_eval_arrays, run.path, "trajectories") if positions else {}
    bar = progress.bar("evaluate", len(methods))
    records, trajectories = [], {}
    # how tiMe acted, in each of its records: config.json's acting settings may change between evaluations
    acted = acting(methods["tiMe"][0].agent.model)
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
            if method == "tiMe":
                record["acting"] = acted
            if method == "batch_sac":
                record["value_estimate"] = float(batch_sac_agent.value(result["trajectories"][i][:1])[0])
            records.append(record)
            if positions:
                trajectories[f"{method}/{task:.6g}"] = result["trajectories"][i]
        progress.advance(bar)
    run.folder("eval")
    fresh = {(r["method"], round(r["task"], 9)) for r in records}
    merged = [r for r in old if (r["method"], round(r["task"], 9)) not in fresh] + records
    run.write("eval/results.json", sorted(merged, key=lambda r: (r["method"], r["task"])))
    if trajectories:
        run.write("eval/trajectories.npz", {**old_trajectories, **trajectories})
    log = methods["tiMe"][0]
    if default_tasks and log.embeddings:
        run.write("eval/embeddings.npz", {"tasks": np.asarray(tasks), "task_index": np.concatenate(log.env_index),
                                          "embeddings": np.concatenate(log.embeddings)})
    return merged


@phase("evaluate", needs="distill")
def evaluate(run: Run, progress: Progress, episodes: int | None = None) -> None:
    """The evaluate phase: ``evaluate_tasks`` on the default tasks (records for other tasks, from
    ``evaluate_tasks`` alone, do not stand in for it)."""
    if run.offline:
        progress.note(NO_ENV.format(phase="evaluate"))
        return
    evaluate_tasks(run, progress, None, episodes)


# --------------------------------------------------------------------------- diagnosis


def diagnosis(run: Run, model: tiMe.TiMe, teachers: tiMe.Teachers, batches: list[dict[str, np.ndarray]],
              held_out: list[dict[str, np.ndarray]], progress: Progress, episodes: int) -> dict:
    """Which part of tiMe loses the return, by rollouts on every train task: the teacher; tiMe with
    one part swapped for the teacher's (its candidates ranked by Q_S, tiMe's candidates ranked by
    Q_j: both with the embedding fixed to the MDP's mean over buffer contexts, so that identifying
    the MDP is not in question); tiMe with that fixed embedding; tiMe as tested (zero embedding,
    then its own transitions); random. ``vs_teacher`` is (R - R_random) / (R_teacher - R_random) per
    task, then the mean. With BCQ teachers, also what tiMe kept of them where the teacher and tiMe
    go (``fidelity_at_visits``)."""
    config, seed = run.config, run.seed("diagnose")
    rows = list(range(teachers.k))
    fixed = tiMe.buffer_embeddings(model, batches, seed=seed)
    swap = lambda **parts: tiMe.PartSwapAgent(model, teachers, rows, embedding=fixed, seed=seed, **parts)  # noqa: E731
    _, act_dim, max_action = run.spaces()
    rng = np.random.default_rng(seed)
    own = "G_S, xi_S" if model.bcq_heads else "uniform"
    policies = {"teacher": ("teacher's policy", "", "", tiMe.MemorylessPolicy(lambda o: teachers.act(o, rows)))}
    if teachers.is_bcq:
        policies["teacher's candidates, Q_S"] = ("G_j, xi_j", "Q_S", "buffer mean", swap(proposer="teacher"))
    policies["tiMe's candidates, Q_j"] = (own, "Q_j", "buffer mean", swap(ranker="teacher"))
    policies["tiMe, buffer embedding"] = (own, "Q_S", "buffer mean", swap())
    context = ("its whole episode" if model.config.test_context == "episode"
               else f"its last {model.config.recent_context_size}")
    policies["tiMe as tested"] = (own, "Q_S", f"zero, then {context}", tiMe.ZeroShotAgent(model, teachers.k, seed))
    policies["random"] = ("uniform", "", "", random_policy(rng, max_action, act_dim))
    env_kwargs = [{config["parameter"]: t} for t in config["train_tasks"]]
    bar = progress.bar("diagnose", len(policies))
    results = {}
    for name, (*_, policy) in policies.items():
        progress.update(bar, status=name)
        results[name] = tiMe.run_episodes(policy, config["env_id"], env_kwargs, episodes, seed)
        progress.advance(bar)
    teacher, random = (results[name]["returns"].mean(1) for name in ("teacher", "random"))
    gap = np.where(teacher - random > 1e-9, teacher - random, np.nan)  # a task whose teacher is no better: no score
    table = []
    for name, (proposer, ranker, embedding, _) in policies.items():
        returns = results[name]["returns"].mean(1)
        row = {"policy": name, "proposer": proposer, "ranker": ranker, "embedding": embedding,
               "return_mean": float(returns.mean()), "vs_teacher": float(np.nanmean((returns - random) / gap)),
               "returns": returns.tolist()}
        if "mean_velocity" in results[name]:
            row["mean_velocity"] = float(results[name]["mean_velocity"].mean())
        table.append(row)
    result = {"tasks": config["train_tasks"], "episodes": episodes, "rows": table,
              "acting": acting(model)}
    if teachers.is_bcq:
        first = {name: results[name]["returns"][:, 0] for name in ("teacher", "tiMe as tested", "random")}
        failed = first["tiMe as tested"] < (first["teacher"] + first["random"]) / 2
        result["fidelity_at_visits"] = fidelity_at_visits(
            model, teachers, batches, held_out, {name: results[name]["trajectories"] for name in first},
            failed, config["train_tasks"], seed)
    return result


def fidelity_at_visits(model: tiMe.TiMe, teachers: tiMe.Teachers, batches: list[dict[str, np.ndarray]],
                       held_out: list[dict[str, np.ndarray]], trajectories: dict[str, list[np.ndarray]],
                       failed: np.ndarray, tasks: list[float], seed: int, states: int = 256) -> list[dict]:
    """``tiMe.fidelity`` where the policies go: model/fidelity.json measures G_S, xi_S and Q_S on
    held-out transitions of the data, but a policy that drifts off the data's states meets states
    that measurement never saw. Rows: the held-out transitions, then ``states`` evenly spaced states
    of each policy's first episode on every train task (``trajectories``), tiMe's split into the
    tasks whose episode ``failed`` and the rest; each with ``tiMe.distance_to_data``."""
    def visited(trajectory: np.ndarray) -> dict[str, np.ndarray]:
        picks = np.linspace(0, len(trajectory) - 2, states).round().astype(int)  # the states it acted in
        return {"obs": trajectory[picks].astype(np.float32), "actions": np.zeros((states, model.act_dim), np.float32),
                "rewards": np.zeros(states, np.float32)}

    sources = {"held-out transitions": held_out, "teacher's visits": [visited(t) for t in trajectories["teacher"]],
               "tiMe's visits": [visited(t) for t in trajectories["tiMe as tested"]]}
    per_task = {}
    for name, where in sources.items():
        kept = tiMe.fidelity(model, teachers, where, batches, tasks, seed, states)["per_task"]
        per_task[name] = [{**row, "distance_to_data": tiMe.distance_to_data(model, at["obs"], data["obs"], seed=seed)}
                          for row, at, data in zip(kept, where, batches)]
    everywhere = np.ones(len(tasks), bool)
    groups = [(name, name, everywhere) for name in sources] + [
        ("tiMe's visits, tasks it failed", "tiMe's visits", failed),
        ("tiMe's visits, the rest", "tiMe's visits", ~failed)]
    rows = []
    for name, source, keep in groups:
        picked = [row for row, k in zip(per_task[source], keep) if k]
        if picked:
            rows.append({"states": name, "tasks": len(picked),
                         **{c: float(np.mean([row[c] for row in picked]))
                            for c in ("distance_to_data", *report.VISIT_MEASURES)}})
    return rows


@phase("diagnose", needs="distill")
def diagnose(run: Run, progress: Progress, episodes: int | None = None) -> None:
    """Writes ``diagnosis`` to eval/diagnosis.json."""
    if run.offline:
        progress.note(NO_ENV.format(phase="diagnose"))
        return
    batches = run.distilled_batches(progress)
    model = run.model()
    teachers = run.teachers()
    train, held_out = tiMe.split_holdout(batches, model.config.holdout_fraction, run.seed("distill"))
    result = diagnosis(run, model, teachers, train, held_out, progress, checked_episodes(episodes, run.config))
    run.folder("eval")
    run.write("eval/diagnosis.json", result)


PHASES = (collect, extract, distill, oracle, evaluate, diagnose)
PHASE_NAMES = tuple(p.__name__ for p in PHASES)
