"""The run folder: its config (read and checked by ``config``), its lock, atomic writes, done marks and
checkpoints, and the bookkeeping every phase shares (``phase``).

Every file is written atomically (``sac.write_atomic``: a temp file of a fresh name in the same
folder, then ``os.replace``), and a phase is marked done in ``phases.json`` only after all its
outputs are in place, so re-running into the same folder continues from the first phase that is not
done. One process at a time writes a run folder (``Run.lock``); a failed write, a damaged file of the
folder's bookkeeping and a network that diverged each stop the command with one line.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from datetime import datetime
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

import envs
import sac
import tiMe
from bmrl import cluster
from bmrl import machine as host
from bmrl.batched import select_agents
from bmrl.config import BASELINES, PHASE_NAMES, RUN_FORMAT, parse_baselines, read_config, read_json, validation_tasks
from bmrl.errors import BadInput, cannot_write, checked
from bmrl.families import MAX_MDPS, env_family, family_of, file_name, parse_tasks, refuse_test_on_train
from bmrl.presets import GROUP_SEED_STRIDE, PRESETS, SEED_OFFSETS, at_equal_compute, phase_settings
from bmrl.progress import Progress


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
# loses the precision the networks need, and their updates diverge (docs/run-folder.md#what-a-run-folder-survives).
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


def json_bytes(data) -> bytes:
    return (json.dumps(data, indent=2) + "\n").encode()


def recent(batch: dict[str, np.ndarray], fraction: float) -> dict[str, np.ndarray]:
    """The last ``fraction`` of a batch's transitions: a collect buffer holds the collecting SAC's
    whole history in the order it was gathered, its later part from the better policy."""
    if fraction >= 1:
        return batch
    n = max(1, round(fraction * len(batch["rewards"])))
    return {key: value[-n:] for key, value in batch.items()}


# What tiMe.TiMeConfig holds for acting, not for training: read from config.json at every evaluation.
ACTING = ("act_candidates", "act_nearest", "act_nearest_after", "shooting_candidates", "test_context",
          "test_context_size")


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
        # What earlier attempts spent on the trainings this process goes on with (their checkpoints and
        # group marks), so that a resumed phase's wall time is not only its last attempt's.
        self.earlier_s = 0.0

    @classmethod
    def prepare(cls, family: str | envs.Family, mdps: int | None, preset: str, seed: int, device: str,
                out: Path | None, precision: str = "auto", train_tasks: list[float] | None = None,
                extra: dict | None = None, groups: int = 1, validation_mdps: int = 0,
                baselines: str = "all") -> Run:
        """Validate the request and create (or reopen, for a resume) the run folder and its config.
        ``groups``: the per-MDP phases in that many groups of MDPs, each a model with a seed of its own.
        ``family`` is a built-in family's name or a family from any env (``env_family``), whose
        description the config keeps. ``train_tasks`` (default: the family's N evenly spaced) and
        ``extra`` keys of the config are for data that comes from elsewhere (``data.py``).
        ``validation_mdps``: that many train MDPs, evenly spaced and never the ends, whose data and
        teachers are made but which the distillation and the merged baselines never see.
        ``baselines``: which of BASELINES to train beside tiMe (``parse_baselines``); the merged ones
        at the distillation's compute (``at_equal_compute``)."""
        if isinstance(family, envs.Family):
            fam = family
            extra = {**(extra or {}), "family_spec": {**asdict(fam), "test_tasks": list(fam.test_tasks)}}
            if mdps is not None and mdps != fam.default_mdps:
                raise BadInput(f"--mdps {mdps}, but --tasks gives {fam.default_mdps} train tasks; leave --mdps out")
            if train_tasks is None:
                raise BadInput(f"a family from {fam.env_id} needs its train tasks")
        elif family not in envs.FAMILIES:
            raise BadInput(f"unknown family {family!r}; choose one of {', '.join(envs.FAMILIES)}, or --env-id")
        else:
            fam = envs.FAMILIES[family]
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
        device = host.resolve_device(device)
        requested, precision = precision, host.resolve_precision(precision, preset, family, device)
        if out is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            out = Path("runs") / f"{file_name(family)}-n{n}-s{seed}-{stamp}"
        config = {
            "bmrl_run": RUN_FORMAT, "family": family, "env_id": fam.env_id, "parameter": fam.parameter,
            "mdps": n, "train_tasks": fam.train_tasks(n) if train_tasks is None else train_tasks,
            "test_tasks": list(fam.test_tasks),
            "preset": preset, "seed": seed, "seed_offsets": SEED_OFFSETS, "precision": precision,
            "groups": groups, "group_seed_stride": GROUP_SEED_STRIDE,
            "device": device, "versions": host.versions(), "phases": phase_settings(preset, family, precision),
            **(extra or {}),
        }
        refuse_test_on_train(fam, config["train_tasks"], config["test_tasks"])
        config["validation_mdps"] = validation_mdps
        config["validation_tasks"] = validation_tasks(config["train_tasks"], validation_mdps)
        config["phases"] = at_equal_compute(config["phases"], n - len(config["validation_tasks"]))
        config["baselines"] = parse_baselines(baselines, config["phases"]["extract"]["teacher"]["kind"])
        if "imported" in config:  # the order of someone else's data says nothing of when it was gathered
            config["phases"]["extract"]["recent_fraction"] = 1.0
        if out.exists() and not out.is_dir():
            raise BadInput(f"--out {out} exists and is not a folder")
        if out.is_dir() and any(p.name != ".lock" for p in out.iterdir()):  # a lock alone: nothing was written
            existing = read_config(out)
            if requested == "auto":  # resuming with the default keeps the run's own precision
                config["precision"] = existing["precision"]
            keys = ("family", "mdps", "preset", "seed", "precision", "family_spec", "groups", "validation_tasks",
                    "baselines")
            existing.setdefault("validation_tasks", [])  # a run made before validation MDPs existed
            # a run from before --baselines has those it made (``Run.baselines``): compared, not written
            compared = {**existing, "baselines": cls(out, existing).baselines}
            if any(compared.get(key) != config.get(key) for key in keys):
                held = ", ".join(f"{key}={compared.get(key)}" for key in keys if key in compared)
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
    def open(cls, path: Path, device: str = "auto", lock: bool = True) -> Run:
        """An existing run folder, on this machine's ``device``; ``lock=False`` for a reader that
        writes nothing (it may read a folder that a running command holds)."""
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
        run = cls(path, {**config, "device": host.resolve_device(device)})
        if lock:
            run.lock()
        run.done()
        return run

    @classmethod
    def open_evaluated(cls, paths: list[Path]) -> list[Run]:
        """Evaluated run folders of one family, for a report over them."""
        runs = [cls.open(path, "cpu") for path in paths]
        for run in runs:
            run.require("evaluate")
        if len(families := {run.config["family"] for run in runs}) > 1:
            raise BadInput(f"the runs mix families ({', '.join(sorted(families))}); report one family at a time")
        return runs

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

    def summary(self) -> str:
        """What a command says of the run it starts on: the folder and its settings, and a warning
        where a bf16 run would crawl on a CPU without bf16 units (asked for here, or begun elsewhere)."""
        c = self.config
        lines = [f"run folder: {self.path}  ({c['mdps']} MDPs, preset {c['preset']}, device {c['device']}, "
                 f"{c['precision']})"]
        if c["precision"] == "bf16" and c["device"] == "cpu" and not host.bf16_matrix_units("cpu"):
            lines.append("warning: this run is bf16, but this CPU has no bf16 units (AMX, AVX-512 BF16): its SAC and "
                         "BCQ updates are emulated here, many times slower than in fp32 (docs/precision.md)")
        return "\n".join(lines)

    @property
    def offline(self) -> bool:
        """The run's data came with no env to roll out in (``bmrl import --no-env``)."""
        return self.config["env_id"] is None

    @property
    def distilled_rows(self) -> list[int]:
        """The train MDPs (their indices) that the distillation and the merged baselines learn from:
        all but the validation MDPs."""
        held = self.config.get("validation_tasks", [])
        return [k for k, t in enumerate(self.config["train_tasks"]) if not np.isclose(t, held).any()]

    @property
    def validation_rows(self) -> list[int]:
        """The validation MDPs (their indices): their data and teachers are made, and nothing that
        learns from several MDPs sees them."""
        distilled = set(self.distilled_rows)
        return [k for k in range(len(self.config["train_tasks"])) if k not in distilled]

    @property
    def baselines(self) -> list[str]:
        """The baselines the run trains and evaluates beside tiMe; for a run from before
        ``--baselines``, those its extract phase made (all, before it ran)."""
        if "baselines" in self.config:
            return self.config["baselines"]
        if "extract" not in self.done():
            return parse_baselines("all", self.config["phases"]["extract"]["teacher"]["kind"])
        return [name for name in BASELINES if (self.path / "baselines" / f"{name}.safetensors").exists()]

    def seed(self, name: str) -> int:
        """The seed of one part of the run: the run's seed plus that part's offset."""
        # a run made before a part existed takes that part's offset from today's table
        return self.config["seed"] + self.config["seed_offsets"].get(name, SEED_OFFSETS[name])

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
                       "machine": host.machine(self.config["device"]),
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
        return self.config["phases"]["extract"]["recent_fraction"]

    def batches_as_distilled(self, progress: Progress | None = None) -> list[dict[str, np.ndarray]]:
        """Every MDP's batch read as the run's model was distilled on the ``distilled_rows``' (their
        held-out share among them): by the share model/fidelity.json records (config.json's may
        have been edited since)."""
        kept = read_json(self.path / "model" / "fidelity.json", "the distill phase's record",
                         "re-run `bmrl distill`")
        if kept is None or "recent_fraction" not in kept:
            raise BadInput(f"{self.path}/model/fidelity.json is missing or damaged: re-run `bmrl distill`")
        return self.teacher_batches(progress, kept["recent_fraction"])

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

    def teachers(self, rows: list[int] | None = None) -> tiMe.Teachers:
        """Phase 1's K teachers, one per train MDP (or those of ``rows``, in that order)."""
        teachers = self.weights("teachers", "teachers/teachers.safetensors", tiMe.load_teachers, self.config["mdps"])
        if rows is None or rows == list(range(teachers.k)):
            return teachers
        return tiMe.Teachers(select_agents(teachers.agent, rows).to(self.config["device"]).requires_grad_(False))

    def model(self, name: str = "model", file: str = "model/time.safetensors", load=tiMe.load_model) -> tiMe.TiMe:
        """tiMe's weights (or context_bcq's, which acts as tiMe does), acting as config.json's distill
        settings say now: how many proposals it ranks and which context it acts on are read at every
        evaluation, not frozen at distillation, so a run re-evaluated after editing them acts on the
        new ones."""
        model = self.weights(name, file, load)
        settings = self.config["phases"]["distill"]  # checked when config.json was read
        model.config = replace(model.config, **{key: settings[key] for key in ACTING if key in settings})
        try:
            model.require_train_embeddings()
        except ValueError as e:
            raise BadInput(f"{self.path}/{file}: {e}; set phases.distill.act_nearest to 0 in config.json, or "
                           f"re-run the phase that wrote {file}") from None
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
    ``extra`` holds lists a phase fills beside the training (curve rows); they are saved with
    the state and filled back in by ``resume``. The phase deletes its checkpoints once it is done."""

    def __init__(self, run: Run, progress: Progress, name: str, total: int, extra: dict[str, list] | None = None):
        self.run, self.progress, self.name, self.total, self.extra = run, progress, name, total, extra or {}
        self.file = f"checkpoints/{name}.safetensors"
        self.last = self.started = time.monotonic()
        self.earlier_s = 0.0  # this training's time in the attempts before this one

    def resume(self) -> sac.TrainingState | None:
        self.started = time.monotonic()
        path = self.run.path / self.file
        if not path.exists():
            return None
        try:
            with safe_open(str(path), framework="pt") as f:
                info = json.loads(f.metadata()["state"])
            tensors = load_file(str(path))
            for key, rows in info.pop("extra").items():
                self.extra[key][:] = rows
            self.earlier_s = float(info.pop("spent_s", 0.0))  # a checkpoint from before it was kept: unknown
        except Exception as e:  # safetensors, json and a wrong layout each raise their own kinds
            raise BadInput(f"{path} is damaged ({str(e).splitlines()[0]}); delete it to redo that training "
                           "from its start") from None
        self.run.earlier_s += self.earlier_s
        self.progress.note(f"{self.name}: going on from its checkpoint at {info['update']} of {self.total} "
                           f"({self.file})")
        return tensors, info

    def __call__(self, update: int, state: Callable[[], sac.TrainingState]) -> None:
        if update < self.total and time.monotonic() - self.last < self.run.checkpoint_every_s:
            return
        tensors, info = state()
        self.run.folder("checkpoints")
        spent_s = round(self.earlier_s + time.monotonic() - self.started, 2)
        metadata = {"state": json.dumps({**info, "extra": self.extra, "spent_s": spent_s})}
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
            start, earlier_s = time.perf_counter(), run.earlier_s
            try:
                extra = body(run, progress, **options)  # what the phase adds to its mark: its parts' times
            except OSError as e:  # what the phase wrote before stays; it is not marked done
                raise BadInput(f"{name}: {cannot_write(e)}") from None
            run.mark_done(name, time.perf_counter() - start + run.earlier_s - earlier_s, **(extra or {}))
            for checkpoint in (run.path / "checkpoints").glob(f"{name}*.safetensors"):
                checkpoint.unlink()
            for part in (run.path / "groups").glob(f"{name}*"):  # the groups' marks and files, now merged
                part.unlink()
            if (run.path / "groups").is_dir() and not any((run.path / "groups").iterdir()):
                (run.path / "groups").rmdir()
        return run_phase
    return wrap


@contextlib.contextmanager
def timed(run: Run, parts_s: dict[str, float], name: str):
    """Adds the block's wall time to ``parts_s[name]``, with what earlier attempts spent on the
    trainings it goes on with."""
    start, earlier_s = time.perf_counter(), run.earlier_s
    yield
    parts_s[name] = round(parts_s.get(name, 0.0) + time.perf_counter() - start + run.earlier_s - earlier_s, 2)


def save(name: str, network: torch.nn.Module, save_file, path: Path) -> None:
    """Save one of the phases' networks, unless it diverged."""
    refuse_diverged(name, network)
    save_file(network, path)


def how_to_run(checkpoint_every: float = CHECKPOINT_EVERY_S, engine: str = "serial",
               ray_address: str | None = None) -> Callable[[Run], Run]:
    """The settings of a command that change how it runs, never what it computes, checked before
    anything is written; ``(run)`` applies them to a run."""
    if engine not in cluster.ENGINES:
        raise BadInput(f"unknown engine {engine!r}; choose one of {', '.join(cluster.ENGINES)}")
    try:
        ray = cluster.RayOptions.from_env(ray_address)
        if engine == "ray":
            cluster.ray_module()
    except cluster.ClusterError as e:
        raise BadInput(str(e)) from None

    def apply(run: Run) -> Run:
        run.checkpoint_every_s, run.engine, run.ray = checkpoint_every, engine, ray
        return run
    return apply


START_OPTIONS = ("family", "env_id", "task_kwarg", "tasks", "test_tasks", "mdps", "preset", "seed", "device", "out",
                 "precision", "groups", "validation_mdps", "baselines")


def start(family: str | None, env_id: str | None, task_kwarg: str | None, tasks: str | None, test_tasks: str | None,
          mdps: int | None, preset: str, seed: int, device: str, out: Path | None, precision: str, groups: int,
          validation_mdps: int = 0, baselines: str = "all", asked: dict | None = None) -> Run:
    """A run of a built-in family, or of the family from ``env_id``; with neither, the run that
    ``out`` holds, on its own settings, or else a new run of ``point``. ``asked``: the settings the
    command line gave, which a resumed run must hold too."""
    if env_id is None:
        if task_kwarg is not None or tasks is not None or test_tasks is not None:
            raise BadInput("--task-kwarg, --tasks and --test-tasks go with --env-id")
        if family is not None or out is None or not (out / "config.json").is_file():
            return Run.prepare(family or "point", mdps, preset, seed, device, out, precision, groups=groups,
                               validation_mdps=validation_mdps, baselines=baselines)
        run = Run.open(out, device)
        if "baselines" in (asked or {}):  # the run keeps a list, the command line gives its text
            kind = run.config["phases"]["extract"]["teacher"]["kind"]
            asked = {**asked, "baselines": parse_baselines(baselines, kind)}
        # a resume goes on with the run's own settings: one asked for on top would be ignored
        differ = {key: value for key, value in (asked or {}).items()
                  if (run.baselines if key == "baselines" else run.config.get(key)) != value}
        if differ:
            held = ", ".join(f"{key}={run.baselines if key == 'baselines' else run.config.get(key)}" for key in differ)
            options = " ".join("--" + key.replace("_", "-") for key in differ)
            raise BadInput(f"--out {out} holds a run with {held}; leave out {options} to resume it, "
                           "or choose another folder")
        return run
    if family is not None:
        raise BadInput(f"give a family ({family}) or --env-id, not both")
    train = None if tasks is None else parse_tasks(tasks, "--tasks")
    test = None if test_tasks is None else parse_tasks(test_tasks, "--test-tasks")
    return Run.prepare(env_family(env_id, task_kwarg, train, test), mdps, preset, seed, device, out, precision,
                       train_tasks=train, groups=groups, validation_mdps=validation_mdps, baselines=baselines)
