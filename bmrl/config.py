"""A run's config.json: reading it, the checks that make a mistyped or out-of-range setting one
line before any work, and the settings a command line turns into config (``--baselines``,
``--validation-mdps``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import bcq
import sac
import tiMe
from bmrl.errors import BadInput
from bmrl.report import BASELINES, usable_baselines

# The most episodes per task an evaluation may ask for: a typo fails at once instead of never ending.
MAX_EPISODES = 1000
# The layout of a run folder (config.json's "bmrl_run"); a folder of another is refused, not guessed at.
RUN_FORMAT = 2
PHASE_NAMES = ("collect", "extract", "distill", "oracle", "evaluate", "diagnose")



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
    if "bmrl_run" not in config:
        raise BadInput(f"{path} is not a bmrl run folder (config.json is not a bmrl run's)")
    if config["bmrl_run"] != RUN_FORMAT:
        raise BadInput(f"{path} is a bmrl run folder of format {config['bmrl_run']}, and this bmrl reads format "
                       f"{RUN_FORMAT}: use the bmrl that wrote it, or start the run again in a new folder")
    if "phases" in config:
        check_phase_settings(path, config["phases"])
        if "baselines" in config:
            usable = usable_baselines(config["phases"]["extract"]["teacher"]["kind"])
            if not isinstance(config["baselines"], list) or not set(config["baselines"]) <= set(usable):
                raise BadInput(f"{path}/config.json: baselines must be a list of some of {', '.join(usable)}, "
                               f"got {config['baselines']!r}")
    return config


def whole_number(value) -> bool:
    """An int from JSON, not a bool (which Python counts as an int)."""
    return isinstance(value, int) and not isinstance(value, bool)


COUNTS = ("updates", "batch_size", "batch_per_task", "total_steps", "context_size", "eval_every",
          "eval_episodes", "act_candidates", "shooting_candidates")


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
        if "bcq_merged" in phases["extract"]:  # a run from before equal compute trains it as a teacher
            parts.append(("extract.bcq_merged", bcq.BCQConfig, phases["extract"]["bcq_merged"]))
        evaluate, fraction = phases["evaluate"], phases["extract"]["recent_fraction"]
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
    for key in ("act_nearest", "act_nearest_after"):  # a run from before them has neither
        if not whole_number(phases["distill"].get(key, 0)):
            raise BadInput(f"{path}/config.json: phases.distill.{key} must be a whole number, "
                           f"got {phases['distill'][key]!r}")
    nearest = phases["distill"].get("act_nearest", 0)
    if nearest and teacher["kind"] == "batch_sac":
        raise BadInput(f"{path}/config.json: phases.distill.act_nearest: with Batch SAC teachers tiMe acts by "
                       "random shooting and proposes at no embedding; set it to 0")
    for key in ("episodes", "reference_episodes"):
        episodes = evaluate.get(key, 1)  # a run from before reference episodes has none
        if not whole_number(episodes) or not 1 <= episodes <= MAX_EPISODES:
            raise BadInput(f"{path}/config.json: phases.evaluate.{key} must be in [1, {MAX_EPISODES}], "
                           f"got {episodes!r}")
    if not (whole_number(fraction) or isinstance(fraction, float)) or not 0 < fraction <= 1:
        raise BadInput(f"{path}/config.json: phases.extract.recent_fraction must be in (0, 1], got {fraction!r}")


def parse_baselines(text: str, teacher_kind: str) -> list[str]:
    """``--baselines``: all (those the family's teachers allow), none, or a comma-separated list."""
    usable = usable_baselines(teacher_kind)
    if text.strip() in ("all", "none"):
        return usable if text.strip() == "all" else []
    names = [name.strip() for name in text.split(",")]
    unknown = [name for name in names if name not in BASELINES]
    if unknown:
        raise BadInput(f"--baselines: unknown {', '.join(map(repr, unknown))}; give all, none, or some of "
                       f"{', '.join(BASELINES)}")
    if any(name not in usable for name in names):
        raise BadInput(f"--baselines {text}: bcq_merged and context_bcq need BCQ teachers, and this family's are "
                       "Batch SAC; give batch_sac or none")
    return [name for name in usable if name in names]


def validation_tasks(train: list[float], k: int) -> list[float]:
    """``k`` of the train tasks, evenly spaced and never the ends (so each lies between train MDPs
    the distillation sees)."""
    if k == 0:
        return []
    if not 0 < k <= len(train) - 2:
        raise BadInput(f"--validation-mdps must be in [0, {max(len(train) - 2, 0)}] (the train MDPs but the two "
                       f"ends), got {k}")
    order = np.argsort(train)
    picks = np.round(np.linspace(0, len(train) - 1, k + 2)[1:-1]).astype(int)
    return sorted(float(train[order[i]]) for i in picks)
