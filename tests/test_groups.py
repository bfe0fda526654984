"""--groups and --engine: the per-MDP phases in groups of MDPs, run here one after another or as Ray
tasks, with the same bytes either way (bmrl/phases.py, bmrl/cluster.py)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from helpers import ROOT, assert_bad_input, invoke, one_thread

import bcq
import sac
from bmrl import cluster
from bmrl.batched import merge_agents, select_agents
from bmrl.errors import BadInput
from bmrl.phases import group_indices
from bmrl.presets import GROUP_SEED_STRIDE
from bmrl.progress import PrintProgress

OUTPUTS = ["buffers/task_00.npz", "buffers/task_02.npz", "curves/task_02.csv", "teachers/teachers.safetensors",
           "baselines/batch_sac.safetensors", "model/time.safetensors", "eval/results.json"]


def test_groups_are_contiguous_and_differ_in_size_by_one_at_most():
    assert group_indices(5, 2) == [[0, 1, 2], [3, 4]]
    assert group_indices(3, 3) == [[0], [1], [2]]
    assert group_indices(2, 4) == [[0], [1]]  # never an empty group
    assert group_indices(29, 1) == [list(range(29))]


def test_merged_agents_act_as_the_groups_they_came_from():
    torch.manual_seed(0)
    bound = np.full(2, 1.5, dtype=np.float32)
    cfg = sac.SACConfig(hidden=8)
    parts = [sac.SAC(k, 4, 2, -bound, bound, cfg) for k in (2, 1)]
    full = merge_agents(parts)
    obs, actions = torch.randn(3, 5, 4), torch.rand(3, 5, 2)
    np.testing.assert_array_equal(full.critic(obs, actions).detach(),
                                  torch.cat([parts[0].critic(obs[:2], actions[:2]),
                                             parts[1].critic(obs[2:], actions[2:])], 1).detach())
    np.testing.assert_array_equal(full.actor(obs)[0].detach(),
                                  torch.cat([parts[0].actor(obs[:2])[0], parts[1].actor(obs[2:])[0]]).detach())
    np.testing.assert_array_equal(full.actor.action_scale, parts[0].actor.action_scale)  # shared by all agents
    parts = [bcq.BCQ(k, 4, 2, 1.0, bcq.BCQConfig(hidden1=8, hidden2=8, vae_hidden=8)) for k in (1, 2)]
    full = merge_agents(parts)
    np.testing.assert_array_equal(full.critic(obs, actions).detach(),
                                  torch.cat([parts[0].critic(obs[:1], actions[:1]),
                                             parts[1].critic(obs[1:], actions[1:])], 1).detach())
    np.testing.assert_array_equal(full.perturbation(obs, actions).detach(),
                                  torch.cat([parts[0].perturbation(obs[:1], actions[:1]),
                                             parts[1].perturbation(obs[1:], actions[1:])]).detach())


def test_selected_agents_act_as_the_rows_they_came_from():
    torch.manual_seed(0)
    bound = np.full(2, 1.5, dtype=np.float32)
    # as many rows as the agent has, permuted: every per-agent tensor keeps its shape
    agent, rows = sac.SAC(3, 4, 2, -bound, bound, sac.SACConfig(hidden=8)), [2, 0, 1]
    chosen = select_agents(agent, rows)
    obs, actions = torch.randn(3, 5, 4), torch.rand(3, 5, 2)
    np.testing.assert_array_equal(chosen.critic(obs, actions).detach(), agent.critic(obs[[1, 2, 0]], actions[[1, 2, 0]])
                                  [:, rows].detach())
    np.testing.assert_array_equal(chosen.actor(obs)[0].detach(), agent.actor(obs[[1, 2, 0]])[0][rows].detach())
    one = select_agents(agent, [1])
    assert one.k == 1
    np.testing.assert_array_equal(one.critic_target(obs[1:2], actions[1:2]).detach(),
                                  agent.critic_target(obs, actions)[:, 1:2].detach())


@pytest.fixture(scope="module")
def grouped(tmp_path_factory):
    """The toy in 2 groups, serial: 2 MDPs and 1."""
    out = tmp_path_factory.mktemp("groups") / "serial"
    with one_thread():
        result = invoke("run", "point", "--preset", "smoke", "--groups", "2", "--no-oracle", "--out", out)
    assert result.exit_code == 0, result.output
    return out


def test_groups_have_seeds_of_their_own_and_leave_one_batched_file(grouped, tmp_path):
    config = json.loads((grouped / "config.json").read_text())
    assert config["groups"] == 2 and config["group_seed_stride"] == GROUP_SEED_STRIDE
    assert not (grouped / "groups").exists()  # the groups' marks and files are gone once merged
    teachers = sac.load_agent(grouped / "teachers" / "teachers.safetensors")
    assert teachers.k == 3
    # one group is the run without groups, byte for byte
    one, single = tmp_path / "one", tmp_path / "single"
    assert invoke("collect", "point", "--preset", "smoke", "--out", one).exit_code == 0
    assert invoke("collect", "point", "--preset", "smoke", "--groups", "1", "--out", single).exit_code == 0
    for k in range(3):
        name = f"buffers/task_{k:02d}.npz"
        assert (single / name).read_bytes() == (one / name).read_bytes(), name
    # groups of one MDP each: their first actions are uniform draws before learning starts, so only
    # seeds of their own can tell them apart
    apart = tmp_path / "apart"
    assert invoke("collect", "point", "--preset", "smoke", "--groups", "3", "--out", apart).exit_code == 0
    first, second = (sac.load_batch(apart / "buffers" / f"task_{k:02d}.npz") for k in (0, 1))
    assert not np.array_equal(first["actions"][:100], second["actions"][:100])
    assert_bad_input(invoke("collect", "point", "--preset", "smoke", "--groups", "4", "--out", tmp_path / "x"),
                     "--groups must be in [1, 3]")
    assert_bad_input(invoke("run", "point", "--preset", "smoke", "--groups", "3", "--out", grouped),
                     "holds another run")
    # an import takes groups too: they train its teachers
    (tmp_path / "own").mkdir()
    sac.save_batch(tmp_path / "own" / "task_00.npz", first)
    sac.save_batch(tmp_path / "own" / "task_01.npz", second)
    (tmp_path / "own" / "tasks.json").write_text(json.dumps(
        {"family": "point", "parameter": "goal_angle", "files": {"task_00.npz": 0.0, "task_01.npz": 1.0}}))
    assert invoke("import", tmp_path / "own", "--groups", "2", "--out", tmp_path / "imported").exit_code == 0
    assert json.loads((tmp_path / "imported" / "config.json").read_text())["groups"] == 2


def test_a_grouped_collect_killed_between_groups_goes_on_with_the_missing_ones(grouped, tmp_path):
    run = tmp_path / "killed"
    process = subprocess.Popen([sys.executable, str(ROOT / "cli.py"), "collect", "point", "--preset", "smoke",
                                "--groups", "2", "--out", str(run), "--checkpoint-every", "100000"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    mark = run / "groups" / "collect_g00.json"
    while not mark.exists() and process.poll() is None:
        time.sleep(0.002)
    process.send_signal(signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL, "the command ended before its first group did"
    with one_thread():
        result = invoke("collect", "point", "--preset", "smoke", "--groups", "2", "--out", run)
    assert result.exit_code == 0, result.output
    assert "collect (SAC) group 1/2: already done" in result.output
    assert "collect (SAC) group 2/2: already done" not in result.output  # it was the missing one
    for name in OUTPUTS[:3]:
        assert (run / name).read_bytes() == (grouped / name).read_bytes(), name


@pytest.fixture(scope="module")
def ray_started():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_gives_the_bytes_of_the_serial_engine(grouped, ray_started, tmp_path):
    run = tmp_path / "ray"
    with one_thread():
        result = invoke("run", "point", "--preset", "smoke", "--groups", "2", "--no-oracle", "--engine", "ray",
                        "--out", run)
    assert result.exit_code == 0, result.output
    assert "collect (SAC) group 2/2" in result.output  # each group's progress, relayed from its task
    for name in OUTPUTS:
        assert (run / name).read_bytes() == (grouped / name).read_bytes(), name


def test_halfcheetah_groups_on_ray_equal_serial_with_bcq_teachers_and_the_oracle(halfcheetah_smoke, ray_started,
                                                                                  tmp_path):
    runs = {"serial": halfcheetah_smoke[0], "ray": tmp_path / "ray"}  # serial: 2 groups, one thread
    with one_thread():
        result = invoke("run", "halfcheetah", "--mdps", "4", "--preset", "smoke", "--groups", "2", "--engine", "ray",
                        "--out", runs["ray"])
    assert result.exit_code == 0, result.output
    for name in ["buffers/task_03.npz", "teachers/teachers.safetensors", "baselines/bcq_merged.safetensors",
                 "oracle/oracle.safetensors", "curves/oracle.csv", "model/time.safetensors", "eval/results.json"]:
        assert (runs["ray"] / name).read_bytes() == (runs["serial"] / name).read_bytes(), name
    assert bcq.load_agent(runs["ray"] / "teachers" / "teachers.safetensors").k == 4
    assert sac.load_agent(runs["ray"] / "oracle" / "oracle.safetensors").k == 3


def test_a_local_ray_warns_when_its_tasks_ask_for_more_threads_than_there_are_cores():
    class Notes(list):
        def note(self, text):
            self.append(text)

    def notes(jobs, ray_cpus, cpus_per_job, threads, cores):
        said = Notes()
        cluster.warn_if_oversubscribed(jobs, ray_cpus, cpus_per_job, threads, cores, said)
        return said

    [line] = notes(2, 2.0, 1.0, 2, 2)  # two groups at two threads each on two cores
    assert line.startswith("warning: 2 Ray tasks at once with 2 torch threads each on 2 cores")
    assert "OMP_NUM_THREADS=1" in line and "BMRL_RAY_CPUS=2 " in line
    assert "OMP_NUM_THREADS=2" in notes(8, 16.0, 1.0, 4, 16)[0]  # 8 at once of 4 threads on 16 cores
    assert notes(2, 2.0, 1.0, 1, 2) == []  # one thread each
    assert notes(2, 2.0, 2.0, 2, 2) == []  # each task reserves both CPUs: one at a time
    assert notes(1, 2.0, 1.0, 2, 2) == []  # one group
    assert notes(4, 16.0, 1.0, 4, 16) == []  # 16 threads on 16 cores
    assert notes(3, 2.0, 0.0, 1, 2)  # tasks that reserve no CPU all run at once


def test_a_group_that_fails_on_ray_is_one_line_naming_it(ray_started, tmp_path, monkeypatch):
    # the test suite's own env module is not importable in Ray's workers: every try of the task fails
    monkeypatch.setenv("BMRL_RAY_RETRIES", "1")
    result = invoke("collect", "--env-id", "user_env:Drift-v0", "--task-kwarg", "drift", "--tasks", "0,0.1",
                    "--preset", "smoke", "--groups", "2", "--engine", "ray", "--out", tmp_path / "run")
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert result.exit_code == 2 and len(errors) == 1, result.output
    assert "group" in errors[0] and "failed on Ray after 1 retries" in errors[0] and "user_env" in errors[0]
    assert not (tmp_path / "run" / "phases.json").exists()


def test_a_group_that_diverges_on_ray_is_tried_once(ray_started, tmp_path):
    tries, reason = tmp_path / "tries", "collect SAC: q_loss is NaN or inf by update 7"

    def diverging(progress, path):  # a local function: Ray's workers get it by value, as the test defines it
        with open(path, "a") as f:
            f.write("try\n")
        raise BadInput(reason)

    job = cluster.Job("collect group 1/1", diverging, (str(tries),), key="collect_g00")
    with pytest.raises(cluster.ClusterError) as raised:
        cluster.run_on_ray([job], PrintProgress(lambda _: None), lambda *_: None,
                           cluster.RayOptions(max_retries=2))
    assert str(raised.value) == f"collect group 1/1 failed on Ray, not retried: {reason}"
    assert tries.read_text() == "try\n"  # not the three tries a worker's crash would get


def test_without_ray_the_engine_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)
    assert_bad_input(invoke("collect", "point", "--preset", "smoke", "--groups", "2", "--engine", "ray",
                            "--out", tmp_path / "run"), 'pip install -e ".[ray]"')
    assert_bad_input(invoke("collect", "point", "--preset", "smoke", "--engine", "spark", "--out", tmp_path / "r2"),
                     "unknown engine 'spark'")
    assert not (tmp_path / "r2").exists()
    monkeypatch.setenv("BMRL_RAY_GPUS", "half")
    assert_bad_input(invoke("collect", "point", "--preset", "smoke", "--out", tmp_path / "r3"),
                     "BMRL_RAY_GPUS must be a number of at least 0, got 'half'")
    assert not (tmp_path / "r3").exists()


FREED_MEMORY_CHILD = """
import hashlib, json, resource, statistics, sys
import numpy as np, torch
sys.path.insert(0, sys.argv[2])
import sac
from bmrl import cluster
if sys.argv[1] == "kept":
    assert cluster.keep_freed_memory()
torch.manual_seed(0)
rng = np.random.default_rng(0)
k, n, obs, act = 29, 2000, 17, 6  # halfcheetah's sizes and K
batches = [{"obs": rng.normal(size=(n, obs)), "actions": rng.uniform(-1, 1, (n, act)), "rewards": rng.normal(size=n),
            "next_obs": rng.normal(size=(n, obs)), "terminations": np.zeros(n), "truncations": np.zeros(n)}
           for _ in range(k)]
buffer = sac.ReplayBuffer.from_batches(batches)
agent = sac.SAC(k, obs, act, -np.ones(act), np.ones(act), sac.SACConfig(hidden=128, batch_size=256))
for _ in range(5):  # the heap grows to its peak
    agent.update(buffer.sample(256))
windows = []  # faults per update over pairs of updates: the kept heap still grows now and then
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(2):
        agent.update(buffer.sample(256))
    windows.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 2)
print(json.dumps({"faults": statistics.median(windows), "windows": windows,
                  "sha256": hashlib.sha256(sac.agent_bytes(agent)).hexdigest()}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_kept_freed_memory_spares_the_page_faults_of_an_update_and_changes_no_byte():
    env = {name: value for name, value in os.environ.items()
           if not name.startswith("MALLOC_") and name != "GLIBC_TUNABLES"}
    env["OMP_NUM_THREADS"] = "1"
    sides = {}
    for side in ("default", "kept"):
        done = subprocess.run([sys.executable, "-c", FREED_MEMORY_CHILD, side, str(ROOT)], env=env,
                              capture_output=True, text=True, check=True)
        sides[side] = json.loads(done.stdout.splitlines()[-1])
    assert sides["kept"]["sha256"] == sides["default"]["sha256"]
    assert sides["kept"]["faults"] < sides["default"]["faults"] / 10, sides


def test_freed_memory_is_left_to_the_user_who_set_mallocs_own_variables(monkeypatch):
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert not cluster.keep_freed_memory()
