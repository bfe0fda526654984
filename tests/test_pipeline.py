"""End to end through the command line: `bmrl run`, resuming, and bad input at every phase."""

import json
import shutil

import numpy as np
import pytest
from helpers import assert_bad_input, invoke

import bcq
import bmrl
import envs
import tiMe
from bmrl import diagnostics, phases
from bmrl.config import RUN_FORMAT
from bmrl.errors import BadInput
from bmrl.evaluation import evaluate_tasks, method_episodes, sweep_tasks
from bmrl.presets import SEED_OFFSETS
from bmrl.progress import PrintProgress
from bmrl.run import Run, recent


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e") / "point"
    result = invoke("run", "point", "--preset", "smoke", "--out", out)
    assert result.exit_code == 0, result.output
    return out


def test_run_point_smoke_writes_every_output(smoke_run):
    records = json.loads((smoke_run / "eval" / "results.json").read_text())
    config = json.loads((smoke_run / "config.json").read_text())
    methods = {r["method"] for r in records}
    assert methods == {"tiMe", "teacher", "oracle", "batch_sac", "random"}  # the toy has no BCQ
    for record in records:
        assert set(record) >= {"method", "task", "split", "episodes", "return_mean", "return_std", "returns"}
        assert len(record["returns"]) == record["episodes"] == method_episodes(record["method"], None, config)
        assert np.isclose(record["return_mean"], np.mean(record["returns"]))
    # train tasks (the toy's test tasks too) and the unseen midpoints between them
    assert sorted({r["task"] for r in records if r["method"] == "tiMe"}) == pytest.approx(
        [0, np.pi / 4, np.pi / 2, 3 * np.pi / 4, np.pi])
    assert {r["split"] for r in records if r["task"] in (np.pi / 4, 3 * np.pi / 4)} == {"sweep"}
    assert sorted(r["task"] for r in records if r["method"] == "oracle") == pytest.approx([0, np.pi / 2, np.pi])
    # the toy's test tasks are its train tasks: the collect phase's SAC on them is the oracle
    assert (smoke_run / "oracle" / "oracle.safetensors").read_bytes() == (
        smoke_run / "collect" / "sac.safetensors").read_bytes()
    collect_curve = (smoke_run / "curves" / "task_02.csv").read_text().splitlines()[1:]
    assert [line for line in (smoke_run / "curves" / "oracle.csv").read_text().splitlines()[1:]
            if line.split(",")[1] == f"{np.pi:.6g}"] == [f"{step},{np.pi:.6g},{value}" for step, value in
                                                          (line.split(",") for line in collect_curve)]
    assert all("value_estimate" in r for r in records if r["method"] == "batch_sac")
    for name in ("returns", "trajectories", "batch_sac_value", "sac_curves", "oracle_curves", "embedding",
                 "identification", "distill_losses"):
        png = smoke_run / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    done = json.loads((smoke_run / "phases.json").read_text())
    assert list(done) == ["collect", "extract", "distill", "oracle", "evaluate", "diagnose"]
    assert not list(smoke_run.rglob("*.tmp"))


def test_interrupted_and_resumed_run_equals_an_uninterrupted_one(smoke_run, tmp_path):
    out = tmp_path / "resumed"
    assert invoke("collect", "point", "--preset", "smoke", "--out", out).exit_code == 0
    assert invoke("extract", out).exit_code == 0
    # the distill phase died half-way: a partial file and no done mark
    (out / "model").mkdir()
    (out / "model" / "time.safetensors").write_bytes(b"half a file")
    result = invoke("run", "point", "--preset", "smoke", "--out", out)
    assert result.exit_code == 0, result.output
    assert "collect: already done" in result.output and "extract: already done" in result.output
    for name in ("buffers/task_01.npz", "teachers/teachers.safetensors", "baselines/batch_sac.safetensors",
                 "model/time.safetensors", "eval/results.json"):
        assert (out / name).read_bytes() == (smoke_run / name).read_bytes(), name


def test_evaluate_accepts_any_task_in_the_interval_and_keeps_other_records(smoke_run, tmp_path):
    run = tmp_path / "copy"
    shutil.copytree(smoke_run, run)
    result = invoke("evaluate", run, "--task", "0.5", "--task", "2.0", "--episodes", "1")
    assert result.exit_code == 0, result.output
    records = json.loads((run / "eval" / "results.json").read_text())
    tiMe_tasks = sorted(r["task"] for r in records if r["method"] == "tiMe")
    assert tiMe_tasks == pytest.approx(sorted([0, np.pi / 4, 0.5, np.pi / 2, 2.0, 3 * np.pi / 4, np.pi]))
    assert all(r["split"] == "sweep" for r in records if r["task"] in (0.5, 2.0))
    assert_bad_input(invoke("evaluate", run, "--task", "4.0"), "outside point's interval")


def test_bad_input_per_phase(smoke_run, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_bad_input(invoke("extract", empty), "not a bmrl run")
    assert_bad_input(invoke("evaluate", tmp_path / "missing"), "is not a folder")

    fresh = tmp_path / "fresh"
    shutil.copytree(smoke_run, fresh)
    (fresh / "phases.json").write_text(json.dumps({"collect": {"wall_s": 1}}))
    assert_bad_input(invoke("distill", fresh), "run `bmrl extract")
    assert_bad_input(invoke("evaluate", fresh), "run `bmrl distill")

    def with_buffer(name, **arrays):
        run = tmp_path / name
        shutil.copytree(smoke_run, run)
        (run / "phases.json").write_text(json.dumps({"collect": {"wall_s": 1}}))
        batch = dict(np.load(run / "buffers" / "task_00.npz"))
        batch.update(arrays)
        with open(run / "buffers" / "task_00.npz", "wb") as f:
            np.savez(f, **batch)
        return run

    nan_rewards = np.zeros(600, dtype=np.float32)
    nan_rewards[10] = np.nan
    assert_bad_input(invoke("extract", with_buffer("nan", rewards=nan_rewards)), "NaN or inf")
    assert_bad_input(invoke("extract", with_buffer("flat", rewards=np.zeros((600, 2), dtype=np.float32))),
                     "wrong number of dimensions")
    assert_bad_input(invoke("extract", with_buffer("one", **{key: value[:1] for key, value in
                                                            np.load(smoke_run / "buffers" / "task_00.npz").items()})),
                     "at least 2 transitions")
    wide = with_buffer("wide", obs=np.zeros((600, 3), dtype=np.float32))
    before = {p: p.read_bytes() for p in wide.rglob("*") if p.is_file() and p.name != "task_00.npz"}
    assert_bad_input(invoke("extract", wide), "needs 2 columns")
    after = {p: p.read_bytes() for p in wide.rglob("*") if p.is_file() and p.name != "task_00.npz"}
    assert after == before  # a failing command lost or changed nothing

    damaged = tmp_path / "damaged"
    shutil.copytree(smoke_run, damaged)
    weights = damaged / "model" / "time.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    assert_bad_input(invoke("evaluate", damaged), "not a readable tiMe weights file")
    (damaged / "eval" / "results.json").write_text("[{\"method\": 1}]")
    assert_bad_input(invoke("report", damaged), "not a bmrl results file")
    truncated = damaged / "buffers" / "task_02.npz"
    truncated.write_bytes(truncated.read_bytes()[:300])
    (damaged / "phases.json").write_text(json.dumps({"collect": {"wall_s": 1}}))
    assert_bad_input(invoke("extract", damaged), "task_02.npz: not a readable batch")


def test_run_halfcheetah_smoke_with_bcq_teachers(halfcheetah_smoke):
    out, _ = halfcheetah_smoke
    records = json.loads((out / "eval" / "results.json").read_text())
    test_tasks = {r["task"] for r in records if r["split"] == "test"}
    assert sorted(test_tasks) == pytest.approx([0.475, 1.075, 1.475])
    assert all("mean_velocity" in r for r in records)
    assert {r["method"] for r in records} == {"tiMe", "teacher", "oracle", "batch_sac", "bcq_merged", "context_bcq",
                                              "random"}
    assert {r["split"] for r in records if r["method"] == "bcq_merged"} == {"train", "test", "sweep"}
    assert bcq.load_agent(out / "teachers" / "teachers.safetensors").k == 4
    assert (out / "plots" / "velocity_sweep.png").read_bytes()[:4] == b"\x89PNG"


def test_oracle_curve_format_and_evaluate_oracle_on_a_run_without_one(point_without_oracle, tmp_path):
    out = tmp_path / "no-oracle"
    shutil.copytree(point_without_oracle[0], out)
    assert "collect (SAC): 600/600" in point_without_oracle[1]  # no terminal: progress comes as plain lines
    records = json.loads((out / "eval" / "results.json").read_text())
    assert "oracle" not in {r["method"] for r in records} and not (out / "curves" / "oracle.csv").exists()
    result = invoke("evaluate", out, "--oracle")
    assert result.exit_code == 0, result.output
    lines = (out / "curves" / "oracle.csv").read_text().splitlines()
    assert lines[0] == "env_steps,task,eval_return"
    curve = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    config = json.loads((out / "config.json").read_text())
    collect = config["phases"]["collect"]
    for task in config["test_tasks"]:  # one curve per test task, on the collect phase's budget
        steps = curve[np.isclose(curve[:, 1], task), 0]
        assert steps.tolist() == list(range(collect["eval_every"], collect["total_steps"] + 1, collect["eval_every"]))
    assert np.isfinite(curve[:, 2]).all()
    records = json.loads((out / "eval" / "results.json").read_text())
    assert sorted(r["task"] for r in records if r["method"] == "oracle") == pytest.approx(config["test_tasks"])
    assert "oracle" in json.loads((out / "phases.json").read_text())


def test_a_run_folder_of_another_format_is_one_line_and_stays_as_it_was(smoke_run, tmp_path):
    config = json.loads((smoke_run / "config.json").read_text())
    assert config["seed_offsets"] == SEED_OFFSETS and config["bmrl_run"] == RUN_FORMAT  # a new run records both
    old = tmp_path / "old"
    shutil.copytree(smoke_run, old)
    (old / "config.json").write_text(json.dumps({**config, "bmrl_run": RUN_FORMAT - 1}))
    before = {p: p.read_bytes() for p in old.rglob("*") if p.is_file() and p.name != ".lock"}
    for command in (("run", "--out", old), ("evaluate", old), ("report", old)):
        assert_bad_input(invoke(*command), f"is a bmrl run folder of format {RUN_FORMAT - 1}, and this bmrl reads")
    assert {p: p.read_bytes() for p in old.rglob("*") if p.is_file() and p.name != ".lock"} == before


def test_a_script_drives_a_phase_with_plain_progress_lines(tmp_path):
    lines = []
    run = Run.prepare("point", None, "smoke", 0, "cpu", tmp_path / "script")
    phases.collect(run, PrintProgress(lines.append))
    assert any(line.startswith("collect (SAC): 600/600 ") for line in lines), lines
    assert "collect" in run.done() and (run.path / "buffers" / "task_02.npz").exists()
    phases.collect(run, PrintProgress(lines.append))
    assert lines[-1] == f"collect: already done in {run.path}"


def test_phase_1_and_the_distillation_learn_from_the_later_part_of_each_buffer(smoke_run, tmp_path, monkeypatch):
    batch = {"rewards": np.arange(10.0), "obs": np.arange(20.0).reshape(10, 2)}
    later = recent(batch, 0.5)
    assert later["rewards"].tolist() == [5, 6, 7, 8, 9] and later["obs"][0].tolist() == [10, 11]
    assert recent(batch, 1.0) is batch and len(recent(batch, 0.01)["rewards"]) == 1
    # extract hands the teachers and the merged baseline the later half of every batch
    run_path = tmp_path / "recent"
    shutil.copytree(smoke_run, run_path)
    config = json.loads((run_path / "config.json").read_text())
    config["phases"]["extract"]["recent_fraction"] = 0.5
    (run_path / "config.json").write_text(json.dumps(config))
    (run_path / "phases.json").write_text(json.dumps({"collect": {"wall_s": 1}}))
    trained_on = []  # the batch sizes of every Batch SAC trained: the toy's teachers, then the merged baseline
    original = phases.train_batch_sac
    monkeypatch.setattr(phases, "train_batch_sac", lambda progress, description, batches, *a, **kw: (
        trained_on.append([len(b["rewards"]) for b in batches]), original(progress, description, batches, *a, **kw))[1])
    phases.extract(Run.open(run_path, "cpu"), PrintProgress(lambda _: None))
    sizes = [len(np.load(run_path / "buffers" / f"task_{k:02d}.npz")["rewards"]) for k in range(config["mdps"])]
    assert trained_on == [[round(n / 2) for n in sizes], [sum(round(n / 2) for n in sizes)]]
    # and tiMe is distilled on those same transitions, 2% of them held out to measure its fidelity
    phases.distill(Run.open(run_path, "cpu"), PrintProgress(lambda _: None))
    kept = json.loads((run_path / "model" / "fidelity.json").read_text())
    assert kept["held_out_transitions"] == [round(0.02 * round(n / 2)) for n in sizes]
    assert kept["recent_fraction"] == 0.5
    # diagnose splits them as distill did, by distill's record, whatever config.json says since
    held_out_sizes = []
    monkeypatch.setattr(diagnostics, "diagnosis", lambda run, model, teachers, train, held_out, *a: (
        held_out_sizes.append([len(b["rewards"]) for b in held_out]), {})[1])
    phases.diagnose(Run.open(run_path, "cpu"), PrintProgress(lambda _: None))
    config["phases"]["extract"]["recent_fraction"] = 1.0
    (run_path / "config.json").write_text(json.dumps(config))
    phases.diagnose(Run.open(run_path, "cpu"), PrintProgress(lambda _: None), again=True)
    assert held_out_sizes == [kept["held_out_transitions"]] * 2
    del kept["recent_fraction"]  # a record that lacks it is refused, not guessed at
    (run_path / "model" / "fidelity.json").write_text(json.dumps(kept))
    with pytest.raises(BadInput, match="fidelity.json is missing or damaged"):
        phases.diagnose(Run.open(run_path, "cpu"), PrintProgress(lambda _: None), again=True)


def test_acting_settings_are_read_from_the_run_s_config_at_every_evaluation(smoke_run, tmp_path):
    run_path = tmp_path / "acting"
    shutil.copytree(smoke_run, run_path)
    assert Run.open(run_path, "cpu").model().config.test_context == "recent"
    config = json.loads((run_path / "config.json").read_text())
    config["phases"]["distill"].update(test_context="episode", shooting_candidates=7, test_context_size=5)
    (run_path / "config.json").write_text(json.dumps(config))
    acting = Run.open(run_path, "cpu").model().config
    assert (acting.test_context, acting.shooting_candidates, acting.test_context_size) == ("episode", 7, 5)
    # a config from before a setting existed leaves the model's own
    del config["phases"]["distill"]["shooting_candidates"]
    (run_path / "config.json").write_text(json.dumps(config))
    stored = tiMe.load_model(run_path / "model" / "time.safetensors").config.shooting_candidates
    assert stored != 7 and Run.open(run_path, "cpu").model().config.shooting_candidates == stored
    # the same model, evaluated again, acts on the new context alone: with contexts of one transition,
    # the embeddings after the first step (one row per env, logged first) are the same either way and
    # the later ones differ
    evaluate_tasks(Run.open(run_path, "cpu"), PrintProgress(lambda _: None))
    before, after = (np.load(path / "eval" / "embeddings.npz", allow_pickle=False)
                     for path in (smoke_run, run_path))
    assert np.array_equal(before["task_index"], after["task_index"])
    first = np.arange(len(before["tasks"]))
    assert sorted(before["task_index"][first]) == first.tolist()
    np.testing.assert_allclose(after["embeddings"][first], before["embeddings"][first], rtol=1e-5, atol=1e-6)
    assert np.abs(np.delete(after["embeddings"] - before["embeddings"], first, 0)).max() > 1e-4
    records = json.loads((run_path / "eval" / "results.json").read_text())
    assert {r["acting"]["test_context"] for r in records if r["method"] == "tiMe"} == {"episode"}
    config["phases"]["distill"]["test_context"] = "last"
    (run_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(BadInput, match="config.json: phases.distill: test_context must be one of recent"):
        Run.open(run_path, "cpu")  # refused as the run is opened, before any rollout


def test_act_nearest_is_read_from_the_run_s_config_and_the_python_agent_acts_on_it(halfcheetah_smoke, tmp_path):
    run_path = tmp_path / "nearest"
    shutil.copytree(halfcheetah_smoke[0], run_path)
    config = json.loads((run_path / "config.json").read_text())
    actions = {}
    for nearest, after in ((0, 0), (3, 0), (3, 2)):
        config["phases"]["distill"].update(act_nearest=nearest, act_nearest_after=after)
        (run_path / "config.json").write_text(json.dumps(config))
        model = Run.open(run_path, "cpu").model()
        assert (model.config.act_nearest, model.config.act_nearest_after) == (nearest, after)
        assert model.train_embeddings.shape == (4, model.config.embedding_dim)
        agent, env = bmrl.load_agent(run_path), bmrl.make_env("halfcheetah", task=0.8)
        obs, _ = env.reset(seed=0)
        agent.reset()
        actions[nearest, after] = []
        for _ in range(3):
            action = agent.act(obs)
            next_obs, reward, *_ = env.step(action)
            agent.observe(obs, action, reward, next_obs)
            actions[nearest, after].append(action)
            obs = next_obs
    # the same model, seed and env: the actions differ only because act_nearest and act_nearest_after do
    assert not np.allclose(actions[0, 0], actions[3, 0])
    assert not np.allclose(actions[3, 0][:2], actions[3, 2][:2])


def test_distill_writes_each_loss_curve_and_what_it_kept_of_the_teachers(smoke_run, halfcheetah_smoke):
    for run, heads in ((smoke_run, []), (halfcheetah_smoke[0], ["generator", "perturbation"])):
        config = json.loads((run / "config.json").read_text())
        lines = (run / "curves" / "distill.csv").read_text().splitlines()
        assert lines[0].split(",") == ["update", "ups", "lr", "q", "next_obs", "reward", *heads]
        curve = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
        updates = config["phases"]["distill"]["updates"]
        assert curve[:, 0].tolist() == list(range(updates // 20, updates + 1, updates // 20))
        assert np.isfinite(curve).all() and (curve[:, 3:] >= 0).all()
        kept = json.loads((run / "model" / "fidelity.json").read_text())
        assert [row["task"] for row in kept["per_task"]] == pytest.approx(config["train_tasks"])
        keys = {"q_agreement", "q_regret", "q_error", "q_ranking_error", "q_spread", "q_agreement_empty_context",
                "q_buffer_rmse"} | ({"generator_error", "generator_error_to_average", "generator_teacher_to_average",
                                     "generator_spread", "generator_teacher_spread",
                                     "perturbation_error", "perturbation_size"} if heads else set())
        assert set(kept["mean"]) == keys
        assert 0 <= kept["mean"]["q_agreement"] <= 1 and kept["mean"]["q_spread"] > 0
        # 2% of each batch was held out of training, and the fidelity was measured there
        sizes = [len(np.load(run / "buffers" / f"task_{k:02d}.npz")["rewards"]) for k in range(config["mdps"])]
        assert kept["held_out_transitions"] == [round(0.02 * n) for n in sizes]
        assert len(kept["probe"]["weights"]) == config["phases"]["distill"]["embedding_dim"]


def test_diagnose_swaps_tiMe_s_parts_for_the_teachers(halfcheetah_smoke, tmp_path):
    out, output = halfcheetah_smoke
    assert "diagnosis on the 4 train tasks" in output and "what tiMe kept of its teachers" in output
    diagnosis = json.loads((out / "eval" / "diagnosis.json").read_text())
    policies = [row["policy"] for row in diagnosis["rows"]]
    assert policies == ["teacher", "teacher's candidates, Q_S", "tiMe's candidates, Q_j", "tiMe, buffer embedding",
                        "tiMe as tested", "random"]
    rows = {row["policy"]: row for row in diagnosis["rows"]}
    assert rows["teacher"]["vs_teacher"] == pytest.approx(1.0) and rows["random"]["vs_teacher"] == pytest.approx(0.0)
    assert all(len(row["returns"]) == 4 and "mean_velocity" in row for row in diagnosis["rows"])
    # the fidelity also where the policies go: the teacher's and tiMe's states, by the same measure
    visits = {row["states"]: row for row in diagnosis["fidelity_at_visits"]}
    assert list(visits)[:3] == ["held-out transitions", "teacher's visits", "tiMe's visits"]
    assert all(row["tasks"] == 4 for row in list(visits.values())[:3])
    split = [row["tasks"] for name, row in visits.items() if name.startswith("tiMe's visits, ")]
    assert sum(split) == 4
    assert all(row["distance_to_data"] >= 0 and 0 <= row["q_agreement"] <= 1 for row in visits.values())
    assert "where the policies go" in output
    fresh = tmp_path / "fresh"  # the run is shared with other tests: diagnose a copy of it again
    shutil.copytree(out, fresh)
    again = invoke("diagnose", fresh, "--episodes", "1")
    assert again.exit_code == 0, again.output
    assert "tiMe's candidates, Q_j" in again.output
    (fresh / "phases.json").write_text(json.dumps({"collect": {"wall_s": 1}, "extract": {"wall_s": 1}}))
    assert_bad_input(invoke("diagnose", fresh), "run `bmrl distill")
    assert_bad_input(invoke("diagnose", out, "--episodes", "0"), "--episodes must be in [1, 1000]")


# --------------------------------------------------------------------------- families whose dynamics vary


@pytest.mark.parametrize("family, mdps, outside", [("thermostat", None, 0.5), ("halfcheetah-mass", 2, 2.5)])
def test_dynamics_families_run_end_to_end_on_the_smoke_preset(tmp_path, family, mdps, outside):
    out = tmp_path / family
    result = invoke("run", family, *(["--mdps", mdps] if mdps else []), "--preset", "smoke", "--out", out)
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    fam = envs.FAMILIES[family]
    assert config["parameter"] == fam.parameter and config["mdps"] == (mdps or fam.default_mdps)
    assert config["phases"]["extract"]["teacher"]["kind"] == "bcq"
    records = json.loads((out / "eval" / "results.json").read_text())
    assert {r["method"] for r in records} == {"tiMe", "teacher", "oracle", "batch_sac", "bcq_merged", "context_bcq",
                                              "random"}
    assert sorted(r["task"] for r in records if r["method"] == "oracle") == pytest.approx(fam.test_tasks)
    # train, test and the midpoints between train tasks
    tiMe_tasks = sorted(r["task"] for r in records if r["method"] == "tiMe")
    assert tiMe_tasks == pytest.approx(sorted({*config["train_tasks"], *fam.test_tasks, *sweep_tasks(config)}))
    # the thermostat reports no velocity; halfcheetah-mass does, but has no target to sweep it against
    assert all(("mean_velocity" in r) == (family == "halfcheetah-mass") for r in records)
    plots = {p.stem for p in (out / "plots").glob("*.png")}
    assert {"parameter_sweep", "embedding", "returns", "oracle_curves"} <= plots and "velocity_sweep" not in plots
    embeddings = np.load(out / "eval" / "embeddings.npz")
    assert len(embeddings["tasks"]) == len({r["task"] for r in records if r["method"] == "tiMe"})
    assert_bad_input(invoke("evaluate", out, "--task", outside), f"outside {family}'s interval")
    assert_bad_input(invoke("evaluate", out, "--task", "nan"), f"outside {family}'s interval")
