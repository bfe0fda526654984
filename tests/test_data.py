"""bmrl import / export: existing data in and out of a run folder (data.py)."""

import hashlib
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from helpers import KEYS, assert_bad_input, invoke, random_batches, random_walks

import envs
import sac

TASKS = [0.0, 1.2, float(np.pi)]
POINT = envs.FAMILIES["point"]


@pytest.fixture(scope="module")
def walks():
    """Three point MDPs of random 30-step episodes; the last batch stops 7 steps into an episode, as
    a replay buffer does when the step budget runs out mid-episode."""
    batches = [random_walks(task, 5, seed=k) for k, task in enumerate(TASKS)]
    batches[2] = {key: value[:-7] for key, value in batches[2].items()}
    return batches


def write_buffer_folder(folder, batches, tasks, **spec):
    folder.mkdir(parents=True)
    files = {}
    for k, (batch, task) in enumerate(zip(batches, tasks)):
        sac.save_batch(folder / f"task_{k:02d}.npz", batch)
        files[f"task_{k:02d}.npz"] = task
    (folder / "tasks.json").write_text(json.dumps({"family": "point", "parameter": "goal_angle", "files": files,
                                                   **spec}))
    return folder


@pytest.fixture(scope="module")
def own(tmp_path_factory, walks):
    """The walks as bmrl buffer files with a tasks.json, imported into a run folder."""
    base = tmp_path_factory.mktemp("own")
    folder = write_buffer_folder(base / "buffers", walks, TASKS)
    result = invoke("import", folder, "--out", base / "run", "--preset", "smoke", "--seed", "5", "--device", "cpu")
    assert result.exit_code == 0, result.output
    return folder, base / "run"


def run_batches(run, k):
    return [sac.load_batch(run / "buffers" / f"task_{i:02d}.npz") for i in range(k)]


def assert_same_batches(got, want):
    assert len(got) == len(want)
    for a, b in zip(got, want):
        for key in KEYS:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_own_buffers_import_then_the_pipeline_goes_on(own, walks):
    folder, run = own
    config = json.loads((run / "config.json").read_text())
    assert config["family"] == "point" and config["mdps"] == 3 and config["train_tasks"] == TASKS
    assert config["test_tasks"] == list(POINT.test_tasks) and config["preset"] == "smoke"
    (source,) = config["imported"]["sources"]
    assert source["format"] == "bmrl buffer files" and source["path"] == str(folder.resolve())
    assert set(source["sha256"]) == {"tasks.json", "task_00.npz", "task_01.npz", "task_02.npz"}
    for name, digest in source["sha256"].items():
        assert digest == hashlib.sha256((folder / name).read_bytes()).hexdigest()
    assert json.loads((run / "phases.json").read_text())["collect"]["imported"] is True
    assert json.loads((run / "buffers" / "task_01.json").read_text())["task"] == 1.2
    assert_same_batches(run_batches(run, 3), walks)
    # the next phase goes on from the imported batches, as from collected ones
    result = invoke("extract", run, "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert "extract" in json.loads((run / "phases.json").read_text())
    assert (run / "teachers" / "teachers.safetensors").is_file()


# --------------------------------------------------------------------------- Minari


@pytest.fixture
def minari(monkeypatch, tmp_path):
    """Minari, with its root in a fresh folder."""
    module = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return module


def minari_episodes(batch):
    """A batch of whole episodes as Minari's episode buffers (observations one longer than actions)."""
    from minari.data_collector import EpisodeBuffer

    ends = np.flatnonzero(batch["truncations"] + batch["terminations"]) + 1
    return [EpisodeBuffer(observations=np.concatenate([batch["obs"][a:b], batch["next_obs"][b - 1:b]]),
                          actions=batch["actions"][a:b], rewards=batch["rewards"][a:b],
                          terminations=batch["terminations"][a:b] > 0, truncations=batch["truncations"][a:b] > 0)
            for a, b in zip(np.r_[0, ends[:-1]], ends)]


def make_dataset(minari, dataset_id, episodes, env=None, **spaces):
    """A dataset written by Minari's own API; ``env`` a gymnasium env (its spec holds the task) or id."""
    with pytest.warns(UserWarning):  # Minari asks for an author and a code permalink
        minari.create_dataset_from_buffers(dataset_id, episodes, env=env, **spaces)
    return str(minari.storage.get_dataset_path(dataset_id))


def test_export_then_import_gives_identical_arrays(own, walks, minari, tmp_path, monkeypatch):
    _, run = own
    monkeypatch.chdir(tmp_path)  # a relative --root, which Minari alone gets wrong
    root = tmp_path / "exported"
    result = invoke("export", run, "--minari", "--root", "exported")
    assert result.exit_code == 0, result.output
    ids = [f"bmrl/point/task_{k:02d}-v0" for k in range(3)]
    namespace = json.loads((root / "bmrl" / "point" / "namespace_metadata.json").read_text())
    assert namespace["interval"] == [POINT.low, POINT.high] and namespace["test_tasks"] == list(POINT.test_tasks)
    for k, dataset_id in enumerate(ids):
        dataset = minari.MinariDataset(root / dataset_id / "data")
        assert dataset.env_spec.id == POINT.env_id and dataset.env_spec.kwargs["goal_angle"] == TASKS[k]
        episodes = list(dataset.iterate_episodes())
        assert [len(e) for e in episodes] == ([30] * 4 + [23] if k == 2 else [30] * 5)
        assert all(e.truncations[-1] for e in episodes)  # the cut last episode of batch 2 too
    assert not list(root.glob(".bmrl-export-*"))
    # the same datasets again: refused, and the ones there are kept
    before = (root / ids[0] / "data" / "main_data.hdf5").stat().st_mtime_ns
    assert_bad_input(invoke("export", run, "--minari", "--root", root), "already exists")
    assert (root / ids[0] / "data" / "main_data.hdf5").stat().st_mtime_ns == before
    # by id under --root: the very arrays of the buffers, truncation flags included
    result = invoke("import", *ids, "--root", root, "--out", tmp_path / "back", "--preset", "smoke")
    assert result.exit_code == 0, result.output
    assert_same_batches(run_batches(tmp_path / "back", 3), walks)
    config = json.loads((tmp_path / "back" / "config.json").read_text())
    assert config["train_tasks"] == TASKS and [s["id"] for s in config["imported"]["sources"]] == ids
    assert set(config["imported"]["sources"][0]["sha256"]) == {"metadata.json", "main_data.hdf5"}


def test_a_run_exported_and_imported_again_gives_the_same_results(minari, tmp_path):
    """The issue's round trip: a finished point run, exported as Minari datasets and imported into a
    fresh folder with the same seed, trains the same teachers and model and evaluates the same."""
    original, again = tmp_path / "original", tmp_path / "again"
    result = invoke("run", "point", "--preset", "smoke", "--seed", "4", "--no-oracle", "--out", original)
    assert result.exit_code == 0, result.output
    assert invoke("export", original, "--minari", "--root", tmp_path / "m").exit_code == 0
    ids = [f"bmrl/point/task_{k:02d}-v0" for k in range(3)]
    result = invoke("import", *ids, "--root", tmp_path / "m", "--out", again, "--preset", "smoke", "--seed", "4")
    assert result.exit_code == 0, result.output
    assert invoke("run", "--out", again, "--no-oracle").exit_code == 0
    for name in ("teachers/teachers.safetensors", "baselines/batch_sac.safetensors", "model/time.safetensors",
                 "eval/results.json", "model/fidelity.json"):
        assert (original / name).read_bytes() == (again / name).read_bytes(), name


def test_datasets_written_by_minari_itself_import(walks, minari, tmp_path):
    """Minari's own API, by folder: next_obs is observations[1:], and an episode that stops without a
    flag is marked truncated there (as Minari's collector marks it)."""
    episodes = minari_episodes(walks[0])
    episodes[0].truncations[-1] = False
    sources = [make_dataset(minari, f"walks/goal_{k}-v0", episodes if k == 0 else minari_episodes(walks[k]),
                            env=POINT.make(task)) for k, task in enumerate(TASKS[:2])]
    result = invoke("import", *sources, "--out", tmp_path / "run", "--preset", "smoke")
    assert result.exit_code == 0, result.output
    assert_same_batches(run_batches(tmp_path / "run", 2), walks[:2])
    assert json.loads((tmp_path / "run" / "config.json").read_text())["imported"]["sources"][0]["format"] == "minari"


def one_observation_short(batch):
    """The first episode without its first observation: as many observations as actions."""
    episodes = minari_episodes(batch)
    episodes[0] = type(episodes[0])(observations=episodes[0].observations[1:], actions=episodes[0].actions,
                                    rewards=episodes[0].rewards, terminations=episodes[0].terminations,
                                    truncations=episodes[0].truncations)
    return episodes


def damaged(folder):
    (Path(folder) / "data" / "main_data.hdf5").write_bytes(b"not HDF5")
    return folder


def with_nan(batch):
    return minari_episodes({**batch, "rewards": np.where(np.arange(len(batch["rewards"])) == 3, np.nan,
                                                         batch["rewards"])})


REFUSED_MINARI = {
    "one observation more than actions": lambda m, w: [
        make_dataset(m, "a-v0", one_observation_short(w[0]), env=POINT.make(0.0))],
    "differ from the first dataset's": lambda m, w: [
        make_dataset(m, "a-v0", minari_episodes(w[0]), env=POINT.make(0.0)),
        make_dataset(m, "b-v0", minari_episodes(w[1]), env=POINT.make(1.2),
                     observation_space=gym.spaces.Box(-20, 20, (2,), np.float32))],
    "are not bmrl/PointGoal-v0's": lambda m, w: [make_dataset(
        m, "a-v0", minari_episodes({**w[0], "obs": np.c_[w[0]["obs"], w[0]["obs"][:, :1]],
                                    "next_obs": np.c_[w[0]["next_obs"], w[0]["next_obs"][:, :1]]}),
        env=POINT.make(0.0), observation_space=gym.spaces.Box(-np.inf, np.inf, (3,)))],
    "NaN or inf in rewards": lambda m, w: [make_dataset(m, "a-v0", with_nan(w[0]), env=POINT.make(0.0))],
    "holds no transitions": lambda m, w: [make_dataset(m, "a-v0", [], env=POINT.make(0.0))],
    "Pendulum-v1 is no bmrl family's": lambda m, w: [make_dataset(m, "a-v0", [], env="Pendulum-v1")],
    "has no env spec": lambda m, w: [make_dataset(
        m, "a-v0", minari_episodes(w[0]), observation_space=POINT.make(0.0).observation_space,
        action_space=POINT.make(0.0).action_space)],
    "outside point's interval": lambda m, w: [make_dataset(m, "a-v0", minari_episodes(w[0]), env=POINT.make(4.0))],
    "hold the same task": lambda m, w: 2 * [make_dataset(m, "a-v0", minari_episodes(w[0]), env=POINT.make(0.0))],
    "nor a Minari dataset id": lambda m, w: ["nowhere/none-v0"],
    "the sources mix families (halfcheetah, point)": lambda m, w: [
        make_dataset(m, "a-v0", minari_episodes(w[0]), env=POINT.make(0.0)),
        make_dataset(m, "b-v0", [m.data_collector.EpisodeBuffer(
            observations=np.zeros((3, 17)), actions=np.zeros((2, 6)), rewards=np.zeros(2),
            terminations=[False, False], truncations=[False, True])],
                     env=envs.FAMILIES["halfcheetah"].make(0.5))],
    "not a readable Minari dataset": lambda m, w: [damaged(make_dataset(m, "a-v0", minari_episodes(w[0]),
                                                                        env=POINT.make(0.0)))],
}


@pytest.mark.parametrize("fragment", REFUSED_MINARI)
def test_refused_minari_datasets(fragment, walks, minari, tmp_path):
    sources = REFUSED_MINARI[fragment](minari, walks)
    assert_bad_input(invoke("import", *sources, "--out", tmp_path / "run", "--preset", "smoke"), fragment)
    assert not (tmp_path / "run").exists()  # nothing written


def test_refused_buffer_folders(walks, tmp_path):
    def refused(fragment, batches=walks, tasks=TASKS, **spec):
        folder = write_buffer_folder(tmp_path / f"case{len(list(tmp_path.iterdir()))}", batches, tasks, **spec)
        assert_bad_input(invoke("import", folder, "--out", tmp_path / "run", "--preset", "smoke"), fragment)
        assert not (tmp_path / "run").exists()
        return folder

    refused("unknown family 'walker'", family="walker")
    refused("task keyword is 'goal_angle'", parameter="target_velocity")
    refused("outside point's interval", tasks=[0.0, 1.2, 5.0])
    refused("needs (150, 2)", batches=[{**w, "obs": np.c_[w["obs"], w["obs"]]} for w in walks])
    hopper = random_batches(2, 50, 11, 3)  # MDPs at target velocities 0.2 (a test task of hopper's) and 1.0
    refused("test task 0.2 is also a train task", batches=hopper, tasks=[0.2, 1.0], family="hopper",
            parameter="target_velocity")
    folder = refused("names 'task_09.npz'", files={"task_00.npz": 0.0, "task_09.npz": 1.0})
    (folder / "task_00.npz").write_bytes(b"not a zip")
    assert_bad_input(invoke("import", folder, "--out", tmp_path / "run"), "task_00.npz: not a readable batch")
    np.savez(folder / "task_01.npz", **{**walks[1], "rewards": np.full(150, np.inf)})
    (folder / "tasks.json").write_text(json.dumps({"family": "point", "parameter": "goal_angle",
                                                   "files": {"task_01.npz": 1.0}}))
    assert_bad_input(invoke("import", folder, "--out", tmp_path / "run"), "NaN or inf in ['rewards']")
    assert not (tmp_path / "run").exists()
    # the options as in `bmrl run`, checked before anything is written
    good = write_buffer_folder(tmp_path / "good", walks, TASKS)
    assert_bad_input(invoke("import", good, "--out", tmp_path / "run", "--preset", "huge"), "unknown preset")
    assert_bad_input(invoke("import", good, "--out", tmp_path / "run", "--baselines", "context_bcq"),
                     "context_bcq")  # the toy's teachers are Batch SAC
    assert not (tmp_path / "run").exists()
    # which baselines the imported run trains is kept as `bmrl run` keeps it
    assert invoke("import", good, "--out", tmp_path / "lean", "--baselines", "none").exit_code == 0
    assert json.loads((tmp_path / "lean" / "config.json").read_text())["baselines"] == []
    # a folder that already holds files is left alone
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    assert_bad_input(invoke("import", good, "--out", tmp_path / "full"), "already holds files")
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["notes.txt"]


def test_refused_exports(own, walks, minari, tmp_path):
    _, run = own
    assert_bad_input(invoke("export", run), "--minari")
    assert_bad_input(invoke("export", tmp_path, "--minari"), "not a bmrl run folder")
    # shuffled transitions are no sequence of episodes
    order = np.random.default_rng(0).permutation(150)
    folder = write_buffer_folder(tmp_path / "shuffled", [{k: v[order] for k, v in walks[0].items()}], [0.0])
    assert invoke("import", folder, "--out", tmp_path / "run", "--preset", "smoke").exit_code == 0
    assert_bad_input(invoke("export", tmp_path / "run", "--minari", "--root", tmp_path / "m"), "is not obs[")
    assert not (tmp_path / "m").exists()


def test_without_minari_the_commands_say_how_to_install_it(own, monkeypatch, tmp_path):
    _, run = own
    monkeypatch.setitem(sys.modules, "minari", None)  # `import minari` raises ImportError
    assert_bad_input(invoke("export", run, "--minari", "--root", tmp_path), 'pip install -e ".[minari]"')
    assert_bad_input(invoke("import", "bmrl/point/task_00-v0", "--out", tmp_path / "run"),
                     'pip install -e ".[minari]"')


# --------------------------------------------------------------------------- data of any env, or of none


def pendulum_batch(g, seed):
    """Two episodes of random actions in gymnasium's Pendulum at gravity ``g`` (its actions in [-2, 2])."""
    env = gym.make("Pendulum-v1", g=g)
    rng = np.random.default_rng(seed)
    rows = {key: [] for key in KEYS}
    for episode in range(2):
        obs, _ = env.reset(seed=seed * 10 + episode)
        done = False
        while not done:
            action = rng.uniform(-2, 2, 1)
            next_obs, reward, term, trunc, _ = env.step(action)
            for key, value in zip(KEYS, (obs, action, reward, next_obs, term, trunc)):
                rows[key].append(value)
            obs, done = next_obs, term or trunc
    return {key: np.asarray(value, dtype=np.float32) for key, value in rows.items()}


GRAVITIES = [8.0, 10.0, 12.0]


@pytest.fixture
def pendulums(minari):
    """Minari datasets of an env that is no bmrl family's, written by Minari's own API."""
    return [make_dataset(minari, f"pendulum/g{g:.0f}-v0", minari_episodes(pendulum_batch(g, k)),
                         env=gym.make("Pendulum-v1", g=g)) for k, g in enumerate(GRAVITIES)]


def test_datasets_of_any_env_import_and_run_end_to_end(pendulums, tmp_path):
    assert_bad_input(invoke("import", *pendulums, "--out", tmp_path / "run"), "give --task-kwarg")
    result = invoke("import", *pendulums, "--task-kwarg", "g", "--out", tmp_path / "run", "--preset", "smoke")
    assert result.exit_code == 0, result.output
    assert "go on with: bmrl run --out" in result.output
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["env_id"] == "Pendulum-v1" and config["parameter"] == "g" and config["train_tasks"] == GRAVITIES
    assert config["family_spec"]["test_tasks"] == [8.5, 10.5]  # a quarter of the way from one to the next
    assert_same_batches(run_batches(tmp_path / "run", 3), [pendulum_batch(g, k) for k, g in enumerate(GRAVITIES)])
    result = invoke("run", "--out", tmp_path / "run")  # the run's own settings
    assert result.exit_code == 0, result.output
    records = json.loads((tmp_path / "run" / "eval" / "results.json").read_text())
    assert {r["task"] for r in records if r["method"] == "tiMe" and r["split"] == "test"} == {8.5, 10.5}


def test_data_with_no_env_is_measured_offline(pendulums, minari, tmp_path):
    run = tmp_path / "run"
    result = invoke("import", *pendulums, "--task-kwarg", "g", "--no-env", "--out", run, "--preset", "smoke")
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    assert config["env_id"] is None and config["spaces"] == {"obs_dim": 3, "act_dim": 1, "action_bound": 2.0}
    result = invoke("run", "--out", run)
    assert result.exit_code == 0, result.output
    assert "evaluate: the data came with no env to roll out in" in result.output
    assert "what tiMe kept of its teachers" in result.output  # the offline figures
    kept = json.loads((run / "model" / "fidelity.json").read_text())
    assert [row["task"] for row in kept["per_task"]] == GRAVITIES and "r2_buffer" in kept["probe"]
    assert not (run / "eval" / "results.json").exists() and not (run / "oracle").exists()
    result = invoke("evaluate", run)
    assert result.exit_code == 0 and "no env to roll out in" in result.output, result.output
    assert_bad_input(invoke("evaluate", run, "--task", "9"), "no env to roll out in")
    assert_bad_input(invoke("export", run, "--minari", "--root", tmp_path / "m"), "came with no env")
    assert_bad_input(invoke("import", *pendulums, "--task-kwarg", "g", "--no-env", "--env-id", "Pendulum-v1",
                            "--out", tmp_path / "other"), "not both")


def test_buffer_folders_of_any_env_or_of_none(tmp_path):
    folder = write_buffer_folder(tmp_path / "pendulums", [pendulum_batch(g, k) for k, g in enumerate(GRAVITIES)],
                                 GRAVITIES)
    files = {f"task_{k:02d}.npz": g for k, g in enumerate(GRAVITIES)}
    (folder / "tasks.json").write_text(json.dumps({"env_id": "Pendulum-v1", "parameter": "g", "files": files}))
    result = invoke("import", folder, "--out", tmp_path / "run", "--preset", "smoke")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "run" / "config.json").read_text())["env_id"] == "Pendulum-v1"
    assert_bad_input(invoke("import", folder, "--no-env", "--out", tmp_path / "o1"), "not by --env-id")
    spec = {"parameter": "g", "action_bound": 2.0, "files": files}
    (folder / "tasks.json").write_text(json.dumps(spec))
    result = invoke("import", folder, "--out", tmp_path / "offline", "--preset", "smoke")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "offline" / "config.json").read_text())["spaces"]["action_bound"] == 2.0
    (folder / "tasks.json").write_text(json.dumps({**spec, "action_bound": 1.0}))
    assert_bad_input(invoke("import", folder, "--out", tmp_path / "o2"), "actions beyond the bound 1")
    (folder / "tasks.json").write_text(json.dumps({**spec, "env_id": "Pendulum-v1"}))
    assert_bad_input(invoke("import", folder, "--out", tmp_path / "o3"), "must hold")
    (folder / "tasks.json").write_text(json.dumps({**spec, "parameter": ["g"]}))
    assert_bad_input(invoke("import", folder, "--out", tmp_path / "o4"), "parameter must be the task's keyword")
