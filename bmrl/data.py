"""Existing data in and out of bmrl: ``bmrl import`` makes a run folder from batches that bmrl did not
collect (Minari datasets, or bmrl's own buffer files), ``bmrl export --minari`` writes a run's batches
as Minari datasets.

How transitions line up, both ways. Transition t of an episode is (observations[t], actions[t],
rewards[t], observations[t + 1], terminations[t], truncations[t]): Minari keeps one observation more
than actions per episode, so ``next_obs = observations[1:]``. An episode ends at the step whose
termination (a true end: the critics do not bootstrap past it) or truncation (a cut: time limit, or
the end of the data) is set, and nowhere else.

An import is the collect phase done another way: the run's config records where the data came from
(``imported``: each source's path, format and the sha256 of every file read) and the imported task
values become the run's train tasks; ``phases.json`` marks collect done, so extract, distill and
evaluate go on as after a collect. Every source is read and checked before anything is written.

Minari is an optional extra (``pip install -e ".[minari]"``), imported only where it is needed.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import gymnasium as gym
import numpy as np

import envs
import sac
from bmrl.errors import BadInput, checked
from bmrl.families import env_family, family_of, file_name
from bmrl.progress import Progress
from bmrl.run import Run

TASKS_FILE = "tasks.json"  # names the family, the task keyword and each buffer file's task value


def minari_module():
    """Minari, or one line that says how to install it."""
    try:
        import minari
    except ImportError:
        raise BadInput('Minari datasets need the optional extra: pip install -e ".[minari]"') from None
    return minari


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@functools.cache
def family_spaces(family: envs.Family, task: float) -> tuple[gym.spaces.Space, gym.spaces.Space]:
    """The observation and action spaces of a family's env, which imported data must have."""
    env = family.make(task)
    env.close()
    return env.observation_space, env.action_space


@dataclass
class Mdp:
    """One MDP's data as read from a source: its env, task keyword, task value and batch
    (``sac.BUFFER_KEYS``). ``family`` is a built-in family's name, else the env id of any gymnasium
    env, or None for data with no env to roll out in (then ``action_bound`` is its actions' bound)."""

    name: str  # where it came from, for messages and the buffer's .json
    family: str | None
    parameter: str
    task: float
    batch: dict[str, np.ndarray]
    action_bound: float | None = None


# --------------------------------------------------------------------------- bmrl's own buffer files


def read_buffer_folder(folder: Path) -> tuple[list[Mdp], dict]:
    """A folder of ``task_XX.npz`` files (a run's ``buffers/``, or a user's own in that format) with a
    tasks.json: ``{"family": "point", "parameter": "goal_angle", "files": {"task_00.npz": 0.0, ...}}``.
    Instead of a family, ``"env_id"`` names any gymnasium env, or ``"action_bound"`` (the actions lie
    in [-b, b]) says the data has no env. The MDPs come in the order tasks.json lists them."""
    try:
        spec = json.loads((folder / TASKS_FILE).read_text())
    except (OSError, ValueError) as e:  # ValueError: not JSON, or not UTF-8
        raise BadInput(f"{folder / TASKS_FILE}: not readable JSON ({e})") from None
    if not isinstance(spec, dict) or not {"parameter", "files"} <= set(spec) \
            or len({"family", "env_id", "action_bound"} & set(spec)) != 1 \
            or not isinstance(spec["files"], dict) or not spec["files"]:
        raise BadInput(f'{folder / TASKS_FILE} must hold {{"family": ... (or "env_id": ..., or "action_bound": ...), '
                       '"parameter": ..., "files": {"task_00.npz": task value, ...}}')
    family, bound = spec.get("family", spec.get("env_id")), spec.get("action_bound")
    if not isinstance(spec["parameter"], str) or not spec["parameter"]:
        raise BadInput(f"{folder / TASKS_FILE}: parameter must be the task's keyword, a string, "
                       f"got {spec['parameter']!r}")
    if "family" in spec and family not in envs.FAMILIES:
        raise BadInput(f"{folder / TASKS_FILE}: unknown family {family!r}; choose one of {', '.join(envs.FAMILIES)}")
    if "family" in spec and spec["parameter"] != envs.FAMILIES[family].parameter:
        raise BadInput(f"{folder / TASKS_FILE}: {family}'s task keyword is {envs.FAMILIES[family].parameter!r}, "
                       f"not {spec['parameter']!r}")
    if "action_bound" in spec and not (isinstance(bound, (int, float)) and np.isfinite(bound) and bound > 0):
        raise BadInput(f"{folder / TASKS_FILE}: action_bound must be a positive number, got {bound!r}")
    mdps, checksums = [], {TASKS_FILE: sha256(folder / TASKS_FILE)}
    for file, task in spec["files"].items():
        path = folder / file
        if Path(file).name != file or not path.is_file():  # only files of this very folder
            raise BadInput(f"{folder / TASKS_FILE} names {file!r}, which is not a file in {folder}")
        if not isinstance(task, (int, float)) or isinstance(task, bool):
            raise BadInput(f"{folder / TASKS_FILE}: the task value of {file} must be a number, got {task!r}")
        mdps.append(Mdp(str(path), family, spec["parameter"], float(task), checked(sac.load_batch, path),
                        None if bound is None else float(bound)))
        checksums[file] = sha256(path)
    return mdps, {"path": str(folder.resolve()), "format": "bmrl buffer files", "sha256": checksums}


# --------------------------------------------------------------------------- Minari datasets


def minari_folder(source: str, root: Path | None) -> Path:
    """The ``data`` folder of a Minari dataset given by folder, or by id under the Minari root
    (``--root``, else ``MINARI_DATASETS_PATH``, else Minari's default ~/.minari/datasets)."""
    path = Path(source)
    if path.is_dir():
        folder = path / "data" if (path / "data").is_dir() else path
        if not (folder / "metadata.json").is_file():
            raise BadInput(f"{source}: a folder with neither {TASKS_FILE} (bmrl buffer files) nor a Minari "
                           "dataset's metadata.json")
        return folder
    if root is None:
        minari_module()
        from minari.storage import get_dataset_path
        root = get_dataset_path()
    if not (root / source / "data").is_dir():
        raise BadInput(f"{source}: no such folder, nor a Minari dataset id under {root} "
                       "(give the dataset's folder, or its root with --root or MINARI_DATASETS_PATH)")
    return root / source / "data"


def same_box(space: gym.spaces.Space, reference: gym.spaces.Box) -> bool:
    """A Box of the reference's shape and bounds, whatever its dtype (bmrl keeps float32)."""
    return (isinstance(space, gym.spaces.Box) and space.shape == reference.shape
            and np.array_equal(space.low, reference.low) and np.array_equal(space.high, reference.high))


def transitions(dataset, source: str, spaces: tuple[gym.spaces.Box, gym.spaces.Box]) -> dict[str, np.ndarray]:
    """A Minari dataset's episodes as one batch of transitions (``sac.BUFFER_KEYS``, float32)."""
    # bmrl's export cut the buffer's last episode short and marked it truncated, as Minari needs
    # every episode to end; the buffer itself had no flag there, and gets none back.
    mark = dataset.storage.metadata.get("bmrl")
    bmrl_cut = isinstance(mark, dict) and mark.get("unfinished_last_episode") is True
    parts = {key: [] for key in sac.BUFFER_KEYS}
    for i, episode in enumerate(dataset.iterate_episodes()):
        observations, actions = (np.asarray(x, dtype=np.float32) for x in (episode.observations, episode.actions))
        steps = len(actions)
        if len(observations) != steps + 1:
            raise BadInput(f"{source}: episode {episode.id} has {len(observations)} observations for "
                           f"{steps} actions; Minari episodes hold one observation more than actions")
        if observations.shape[1:] != spaces[0].shape or actions.shape[1:] != spaces[1].shape:
            raise BadInput(f"{source}: episode {episode.id} holds observations {observations.shape} and actions "
                           f"{actions.shape}, not of its spaces' shapes")
        if any(len(getattr(episode, key)) != steps for key in ("rewards", "terminations", "truncations")):
            raise BadInput(f"{source}: episode {episode.id} has not one reward, termination and truncation per action")
        if steps == 0:
            continue
        truncations = np.asarray(episode.truncations, dtype=np.float32)
        if not (episode.terminations[-1] or episode.truncations[-1]):
            truncations[-1] = 1.0  # the episode stops here without a flag: a cut, as Minari's collector marks it
        if bmrl_cut and i == dataset.total_episodes - 1:
            truncations[-1] = 0.0
        for key, value in (("obs", observations[:-1]), ("next_obs", observations[1:]), ("actions", actions),
                           ("rewards", episode.rewards), ("terminations", episode.terminations),
                           ("truncations", truncations)):
            parts[key].append(np.asarray(value, dtype=np.float32))
    if not parts["rewards"]:
        raise BadInput(f"{source}: the dataset holds no transitions")
    return {key: np.concatenate(value) for key, value in parts.items()}


def read_minari(source: str, root: Path | None, first, env_id: str | None, task_kwarg: str | None,
                no_env: bool) -> tuple[Mdp, dict, tuple]:
    """One Minari dataset as one MDP: its env is the bmrl family whose env id the dataset's env spec
    names, else that env (``env_id`` instead, where given), else none (``no_env``); the task value is
    that spec's keyword, the family's own or ``task_kwarg``. ``first`` is the first dataset's env and
    (observation, action) spaces, which every other of that env must equal; it returns this one's."""
    folder = minari_folder(source, root)
    minari = minari_module()
    try:
        dataset = minari.MinariDataset(folder)
    except (OSError, ValueError, KeyError, AssertionError, json.JSONDecodeError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__  # Minari checks some things by assert
        raise BadInput(f"{source}: not a readable Minari dataset ({reason})") from None
    spec = dataset.env_spec
    if spec is None:
        raise BadInput(f"{source}: the dataset has no env spec, so its task value is not known")
    family = next((f.name for f in envs.FAMILIES.values() if f.env_id == spec.id), None)
    if family is not None and env_id is None and not no_env:
        parameter = envs.FAMILIES[family].parameter
    elif task_kwarg is None:
        raise BadInput(f"{source}: its env {spec.id} is no bmrl family's "
                       f"({', '.join(f.env_id for f in envs.FAMILIES.values())}): give --task-kwarg, the keyword "
                       "of its env spec that the MDPs differ in")
    else:
        family, parameter = None if no_env else (env_id or spec.id), task_kwarg
    try:
        task = float(spec.kwargs[parameter])
    except (KeyError, TypeError, ValueError):
        raise BadInput(f"{source}: its env spec's kwargs hold no number {parameter!r} (the task value)") from None
    spaces = (dataset.observation_space, dataset.action_space)
    if first is not None and first[0] == family and spaces != first[1]:  # another env: check() says so
        raise BadInput(f"{source}: its spaces {spaces[0]}, {spaces[1]} differ from the first dataset's "
                       f"{first[1][0]}, {first[1][1]}")
    if family in envs.FAMILIES:
        wanted = family_spaces(envs.FAMILIES[family], task)
        if not all(same_box(space, want) for space, want in zip(spaces, wanted)):
            raise BadInput(f"{source}: its spaces {spaces[0]}, {spaces[1]} are not {spec.id}'s {wanted[0]}, "
                           f"{wanted[1]}")
    elif not all(isinstance(space, gym.spaces.Box) and len(space.shape) == 1 for space in spaces):
        raise BadInput(f"{source}: bmrl needs flat Box spaces, not {spaces[0]}, {spaces[1]}")
    try:
        batch = transitions(dataset, source, spaces)
    except (OSError, KeyError) as e:  # a damaged data file
        raise BadInput(f"{source}: not a readable Minari dataset ({e})") from None
    checksums = {str(p.relative_to(folder)): sha256(p) for p in sorted(folder.rglob("*")) if p.is_file()}
    bound = float(spaces[1].high[0]) if (spaces[1].high == spaces[1].high[0]).all() \
        and (spaces[1].low == -spaces[1].high[0]).all() else None
    return (Mdp(source, family, parameter, task, batch, bound),
            {"path": str(folder.resolve()), "format": "minari", "id": dataset.id, "sha256": checksums}, spaces)


# --------------------------------------------------------------------------- import


def offline_family(mdps: list[Mdp]) -> tuple[envs.Family, dict]:
    """The family of data with no env to roll out in, and the spaces its config must record."""
    bounds = {m.action_bound for m in mdps}
    if None in bounds or len(bounds) > 1:
        raise BadInput("data with no env needs one action bound b, its actions in [-b, b] in every MDP; got "
                       + ", ".join(f"{m.name}: {m.action_bound}" for m in mdps[:3]))
    bound = bounds.pop()
    beyond = next((m for m in mdps if np.abs(m.batch["actions"]).max() > bound * (1 + 1e-5)), None)
    if beyond is not None:
        raise BadInput(f"{beyond.name}: actions beyond the bound {bound:g} given for the data")
    tasks = [m.task for m in mdps]
    family = envs.Family("offline", None, mdps[0].parameter, min(tasks), max(tasks), len(mdps), 0, ())
    spaces = {"obs_dim": mdps[0].batch["obs"].shape[1], "act_dim": mdps[0].batch["actions"].shape[1],
              "action_bound": bound}
    return family, {"spaces": spaces}


def check(mdps: list[Mdp]) -> tuple[str | envs.Family, dict]:
    """What every run needs of its MDPs, whatever the source: one env, distinct task values inside
    its family's interval, batches of at least 2 finite transitions with the env's dimensions. Returns
    the family (a built-in one's name) and what the run's config must add for it."""
    envs_named = sorted({str(m.family) for m in mdps})
    if len(envs_named) > 1:
        raise BadInput(f"the sources mix families ({', '.join(envs_named)}); a run holds one")
    if len({m.parameter for m in mdps}) > 1:
        raise BadInput(f"the sources differ in their task keyword ({', '.join(sorted({m.parameter for m in mdps}))})")
    first, tasks = mdps[0], [m.task for m in mdps]
    for k, m in enumerate(mdps):
        twin = next((o for o in mdps[:k] if np.isclose(o.task, m.task)), None)
        if twin is not None:
            raise BadInput(f"{m.name} and {twin.name} hold the same task {m.task:g}; each MDP needs its own")
    extra = {}
    if first.family in envs.FAMILIES:
        fam = envs.FAMILIES[first.family]
    elif first.family is not None:
        fam = env_family(first.family, first.parameter, tasks, None)
    else:
        fam, extra = offline_family(mdps)
    obs_dim, act_dim = (first.batch["obs"].shape[1], first.batch["actions"].shape[1]) if fam.env_id is None else \
        (space.shape[0] for space in family_spaces(fam, tasks[0]))
    for m in mdps:
        if not fam.contains(m.task):
            raise BadInput(f"{m.name}: task {m.task:g} is outside {fam.name}'s interval [{fam.low:g}, {fam.high:g}]")
        n = len(m.batch["rewards"])
        if n < 2:
            raise BadInput(f"{m.name}: {n} transitions; a batch needs at least 2 (one to learn from, one as context)")
        for key, dim in (("obs", obs_dim), ("next_obs", obs_dim), ("actions", act_dim)):
            if m.batch[key].shape != (n, dim):
                raise BadInput(f"{m.name}: {key} has shape {m.batch[key].shape}, but {fam.name} needs ({n}, {dim})")
        bad = [key for key, value in m.batch.items() if not np.isfinite(value).all()]
        if bad:
            raise BadInput(f"{m.name}: NaN or inf in {', '.join(bad)}")
    return (fam.name if fam.name in envs.FAMILIES else fam), extra


def import_run(sources: list[str], out: Path, preset: str, seed: int, device: str, precision: str,
               root: Path | None, progress: Progress, env_id: str | None = None,
               task_kwarg: str | None = None, no_env: bool = False, groups: int = 1, baselines: str = "all") -> Run:
    """A new run folder at ``out`` whose collect phase is the imported data: each source is a folder with
    a tasks.json (bmrl buffer files, any number of MDPs) or a Minari dataset (one MDP). ``env_id``,
    ``task_kwarg`` and ``no_env`` say what Minari datasets of an env that is no bmrl family's are;
    ``baselines`` which comparisons extract trains beside the teachers (``Run.prepare``)."""
    start = time.perf_counter()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BadInput(f"--out {out} already holds files; import into a new folder")
    if env_id is not None and no_env:
        raise BadInput("give --env-id (the env to evaluate in) or --no-env (there is none), not both")
    mdps, provenance, first = [], [], None
    for source in sources:
        if (Path(source) / TASKS_FILE).is_file():
            if env_id is not None or task_kwarg is not None or no_env:
                raise BadInput(f"{source}: a folder of buffer files names its env and task keyword in its "
                               f"{TASKS_FILE}, not by --env-id, --task-kwarg or --no-env")
            read, origin = read_buffer_folder(Path(source))
            mdps += read
        else:
            mdp, origin, spaces = read_minari(source, root, first, env_id, task_kwarg, no_env)
            mdps.append(mdp)
            first = first or (mdp.family, spaces)
        provenance.append(origin)
    family, extra = check(mdps)
    # Nothing is written before here: a refused import leaves --out as it was.
    run = Run.prepare(family, len(mdps), preset, seed, device, out, precision,
                      train_tasks=[m.task for m in mdps], groups=groups, baselines=baselines,
                      extra={**extra, "imported": {"sources": provenance,
                                                   "time": datetime.now().isoformat(timespec="seconds")}})
    bar = progress.bar("import: buffers", len(mdps))
    for k, m in enumerate(mdps):
        sac.save_batch(run.folder("buffers") / f"task_{k:02d}.npz", m.batch)
        run.write(f"buffers/task_{k:02d}.json", {
            "env_id": run.config["env_id"], "parameter": run.config["parameter"], "task": m.task,
            "steps": len(m.batch["rewards"]), "seed": seed, "source": f"imported from {m.name}"})
        progress.update(bar, k + 1)
    run.mark_done("collect", time.perf_counter() - start, imported=True)
    return run


# --------------------------------------------------------------------------- export


def episodes(batch: dict[str, np.ndarray], name: str) -> tuple[list[dict], bool]:
    """A batch split into its episodes, each as Minari's arrays (observations one longer than actions),
    and whether the last one was unfinished (then it is marked truncated). Inside an episode every
    next_obs must be the next step's obs, else the batch is no sequence of episodes."""
    ends = (batch["terminations"] > 0) | (batch["truncations"] > 0)
    n = len(ends)
    unfinished = not ends[-1]
    stops = list(np.flatnonzero(ends) + 1) + ([n] if unfinished else [])
    out, start = [], 0
    for stop in stops:
        obs, next_obs = batch["obs"][start:stop], batch["next_obs"][start:stop]
        broken = np.flatnonzero((next_obs[:-1] != obs[1:]).any(axis=1))
        if len(broken):
            t = start + int(broken[0])
            raise BadInput(f"{name}: next_obs[{t}] is not obs[{t + 1}], yet neither termination nor truncation "
                           "ends an episode there: the batch is no sequence of episodes, as Minari stores them")
        truncations = batch["truncations"][start:stop] > 0
        if stop == n and unfinished:
            truncations[-1] = True
        out.append({"observations": np.concatenate([obs, next_obs[-1:]]), "actions": batch["actions"][start:stop],
                    "rewards": batch["rewards"][start:stop], "terminations": batch["terminations"][start:stop] > 0,
                    "truncations": truncations})
        start = stop
    return out, unfinished


@contextlib.contextmanager
def minari_root(root: Path):
    """Minari finds its root in MINARI_DATASETS_PATH at every call: point it at ``root`` for a while."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if before is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def export_minari(run_path: Path, root: Path | None, progress: Progress) -> list[str]:
    """Each MDP's batch of a run as the Minari dataset ``bmrl/<family>/task_XX-v0`` under ``root``, its
    task value in the env spec's kwargs (ids allow no dots); the family's interval and test tasks go
    into the namespace ``bmrl/<family>``'s metadata. Returns the ids."""
    minari = minari_module()
    from minari.data_collector import EpisodeBuffer
    from minari.namespace import create_namespace, list_local_namespaces, update_namespace_metadata
    from minari.storage import get_dataset_path

    run = Run.open(run_path, "cpu")
    config, batches = run.config, run.buffers()
    fam = family_of(config)
    if fam.env_id is None:
        raise BadInput(f"{run_path}: its data came with no env, and a Minari dataset holds its env's spec")
    namespace = f"bmrl/{file_name(fam.name)}"
    ids = [f"{namespace}/task_{k:02d}-v0" for k in range(len(batches))]
    # absolute: Minari builds some of its paths twice over from a relative root
    root = (Path(root) if root is not None else get_dataset_path()).resolve()
    taken = [i for i in ids if (root / i).exists()]
    if taken:
        raise BadInput(f"{root / taken[0]} already exists; delete it or export under another --root")
    split = [episodes(batch, f"{run.path}/buffers/task_{k:02d}.npz") for k, batch in enumerate(batches)]
    source = "imported: " + ", ".join(s["path"] for s in config["imported"]["sources"]) \
        if "imported" in config else "online SAC replay buffer (bmrl collect)"
    bar = progress.bar("export: Minari datasets", len(ids))
    # Minari writes a dataset file by file; they are made in a hidden folder of the root (Minari
    # lists no hidden folder) and moved into place whole, so a failed export leaves no half dataset.
    root.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".bmrl-export-", dir=root))
    try:
        with minari_root(stage), warnings.catch_warnings():
            # a local export has no author or code permalink to give; the eval env is the data's own env
            warnings.filterwarnings("ignore", r"`(author|author_email|code_permalink|eval_env)` is set to None")
            for k, (dataset_id, task, (parts, unfinished)) in enumerate(zip(ids, config["train_tasks"], split)):
                env = fam.make(task)
                dataset = minari.create_dataset_from_buffers(
                    dataset_id, [EpisodeBuffer(**episode) for episode in parts], env=env, algorithm_name=source,
                    description=f"{fam.env_id} with {fam.parameter}={task!r}: MDP {k} of the bmrl run "
                                f"{run.path.resolve()}", data_format="hdf5")
                env.close()
                dataset.storage.update_metadata({"bmrl": {
                    "family": fam.name, "parameter": fam.parameter, "task": task, "run": str(run.path.resolve()),
                    "unfinished_last_episode": bool(unfinished)}})
                progress.update(bar, k + 1, dataset_id)
        with minari_root(root):
            metadata = dict(family=fam.name, env_id=fam.env_id, parameter=fam.parameter, interval=[fam.low, fam.high],
                            test_tasks=list(fam.test_tasks), train_tasks=config["train_tasks"])
            description = (f"bmrl's {fam.name} family ({fam.env_id}): one dataset per MDP, its task value in the "
                           f"env spec's kwargs[{fam.parameter!r}]")
            if namespace in list_local_namespaces():
                update_namespace_metadata(namespace, description, **metadata)
            else:
                create_namespace(namespace, description, **metadata)
        for dataset_id in ids:
            os.replace(stage / dataset_id, root / dataset_id)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return ids
