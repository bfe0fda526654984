"""`bmrl run --env-id`: task families from any gymnasium env whose MDPs differ in one keyword."""

import json

import numpy as np
import pytest
from helpers import assert_bad_input, invoke

import sac
from bmrl.config import PHASE_NAMES
from bmrl.families import env_family, quarter_points
from bmrl.presets import PRESETS

DRIFT = ("--env-id", "user_env:Drift-v0", "--task-kwarg", "drift")


@pytest.fixture(scope="module")
def drift_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "drift"
    result = invoke("run", *DRIFT, "--tasks", "-0.1,0,0.1", "--test-tasks", "0.05", "--preset", "smoke", "--out", out)
    assert result.exit_code == 0, result.output
    return out


def test_a_user_env_runs_end_to_end(drift_run):
    config = json.loads((drift_run / "config.json").read_text())
    assert config["family"] == config["env_id"] == "user_env:Drift-v0" and config["parameter"] == "drift"
    assert config["train_tasks"] == [-0.1, 0.0, 0.1] and config["test_tasks"] == [0.05]
    assert config["family_spec"]["episode_length"] == 20
    assert config["family_spec"]["low"] == -0.1 and config["family_spec"]["high"] == 0.1
    smoke = PRESETS["smoke"]["thermostat"]  # the budgets of a family from any env
    assert config["phases"]["collect"]["total_steps"] == smoke["collect"]["total_steps"]
    for k, task in enumerate(config["train_tasks"]):
        batch = sac.load_batch(drift_run / "buffers" / f"task_{k:02d}.npz")
        assert batch["obs"].shape[1] == 2 and batch["actions"].shape[1] == 1
        assert batch["truncations"][19] == 1 and batch["truncations"][:19].sum() == 0  # its own 20-step limit
        # the data are the user's env at this task: the velocity is 0.1 a + drift
        np.testing.assert_allclose(batch["next_obs"][:, 1], 0.1 * batch["actions"][:, 0] + task, atol=1e-6)
    results = json.loads((drift_run / "eval" / "results.json").read_text())
    splits = {record["task"]: record["split"] for record in results if record["method"] == "tiMe"}
    assert splits[0.05] == "test" and splits[-0.1] == "train" and splits[-0.05] == "sweep"
    assert set(json.loads((drift_run / "phases.json").read_text())) == set(PHASE_NAMES)


def test_a_user_env_run_resumes_and_its_folder_opens_as_any_other(drift_run):
    result = invoke("run", *DRIFT, "--tasks", "-0.1,0,0.1", "--test-tasks", "0.05", "--preset", "smoke",
                    "--out", drift_run)
    assert result.exit_code == 0 and "already done" in result.output, result.output
    other = invoke("run", *DRIFT, "--tasks", "-0.1,0,0.2", "--preset", "smoke", "--out", drift_run)
    assert other.exit_code == 2 and "holds another run" in other.output
    result = invoke("evaluate", drift_run, "--task", "0.02", "--episodes", "1")
    assert result.exit_code == 0, result.output
    records = json.loads((drift_run / "eval" / "results.json").read_text())
    assert [r["split"] for r in records if r["method"] == "tiMe" and r["task"] == pytest.approx(0.02)] == ["sweep"]
    assert_bad_input(invoke("evaluate", drift_run, "--task", "0.5"), "outside user_env:Drift-v0's interval")


def test_default_test_tasks_lie_between_train_tasks():
    assert quarter_points([0.0, 1.0, 2.0, 3.0, 4.0]) == (0.25, 2.25, 3.25)
    assert quarter_points([1.0, 0.0]) == (0.25,)
    assert quarter_points([2.0]) == (2.0,)
    fam = env_family("user_env:Drift-v0", "drift", [0.0, 0.2, 0.4, 0.6], None)
    assert fam.test_tasks == pytest.approx((0.05, 0.25, 0.45)) and fam.default_mdps == 4


@pytest.mark.parametrize("args, fragment", [
    (("--env-id", "no_such_module:Drift-v0", "--task-kwarg", "drift", "--tasks", "0,0.1"), "No module named"),
    (("--env-id", "NoSuchEnv-v0", "--task-kwarg", "drift", "--tasks", "0,0.1"), "cannot be made"),
    (("--env-id", "user_env:Drift-v0", "--task-kwarg", "wind", "--tasks", "0,0.1"), "wind"),
    ((*DRIFT, "--tasks", "0,5"), "drift must be in [-1, 1]"),  # a value the env itself rejects
    (DRIFT, "--env-id needs --task-kwarg"),
    (("--env-id", "user_env:Drift-v0", "--tasks", "0,0.1"), "--env-id needs --task-kwarg"),
    ((*DRIFT, "--tasks", "0,x"), "takes numbers"),
    ((*DRIFT, "--tasks", "0,0.1,0"), "gives 0 twice"),
    ((*DRIFT, "--tasks", "0,0.1", "--test-tasks", "0.05,0.1"), "test task 0.1 is also a train task"),
    ((*DRIFT, "--tasks", "0,0.1", "--mdps", "3"), "--mdps 3"),
    (("point", *DRIFT, "--tasks", "0,0.1"), "not both"),
    (("point", "--tasks", "0,0.1"), "go with --env-id"),
    (("--env-id", "user_env:Endless-v0", "--task-kwarg", "drift", "--tasks", "0,0.1"), "no time limit"),
    (("--env-id", "user_env:Skewed-v0", "--task-kwarg", "drift", "--tasks", "0,0.1"), "[-b, b]"),
])
def test_bad_env_specs_give_one_line(args, fragment, tmp_path):
    out = tmp_path / "run"
    assert_bad_input(invoke("run", *args, "--preset", "smoke", "--out", out), fragment)
    assert not out.exists()  # nothing written


def test_collect_needs_a_family_or_an_env(tmp_path):
    assert_bad_input(invoke("collect", "--out", tmp_path / "run"), "name a family")
