"""report.py on fabricated run folders: the normalized-score arithmetic and every figure."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import invoke

import tiMe
from bmrl import diagnostics, plots, report
from bmrl.config import RUN_FORMAT
from bmrl.presets import phase_settings
from bmrl.run import ACTING, Run

TRAIN, TEST = [0.0, 1.0, 2.0], [0.5, 1.5]


def record(method, task, ret, split, **extra):
    return {"method": method, "task": task, "split": split, "episodes": 2, "return_mean": ret,
            "return_std": 1.0, "returns": [ret - 1, ret + 1], **extra}


def fabricated_run(path, tiMe_test_returns=(-100.0, -100.0)):
    """A halfcheetah-like run folder with hand-made results, curves and embeddings."""
    (path / "eval").mkdir(parents=True)
    (path / "curves").mkdir()
    (path / "config.json").write_text(json.dumps({
        "bmrl_run": RUN_FORMAT, "family": "halfcheetah", "env_id": "bmrl/HalfCheetahVel-v0",
        "parameter": "target_velocity",
        "mdps": 3, "train_tasks": TRAIN, "test_tasks": TEST, "preset": "smoke", "seed": 0, "device": "cpu",
        "phases": phase_settings("smoke", "halfcheetah")}))
    (path / "phases.json").write_text(json.dumps({p: {"wall_s": 1.0} for p in
                                                  ("collect", "extract", "distill", "oracle", "evaluate")}))
    records = []
    for task in TRAIN:
        records += [record("tiMe", task, -60.0, "train", mean_velocity=task * 0.9),
                    record("teacher", task, -40.0, "train", mean_velocity=task),
                    record("random", task, -240.0, "train", mean_velocity=0.0)]
    for task, tiMe_return in zip(TEST, tiMe_test_returns):
        records += [record("tiMe", task, tiMe_return, "test", mean_velocity=task * 0.9),
                    record("oracle", task, -50.0, "test", mean_velocity=task),
                    record("batch_sac", task, -150.0, "test", mean_velocity=0.1),
                    record("random", task, -200.0, "test", mean_velocity=0.0)]
    records += [record("tiMe", 0.25, -70.0, "sweep", mean_velocity=0.2),
                record("random", 0.25, -210.0, "sweep", mean_velocity=0.0)]
    (path / "eval" / "results.json").write_text(json.dumps(records))
    rows = [f"{step},{task},{-200 + step / 10}" for task in TEST for step in (100, 200, 300)]
    (path / "curves" / "oracle.csv").write_text("env_steps,task,eval_return\n" + "\n".join(rows) + "\n")
    for k in range(3):
        (path / "curves" / f"task_{k:02d}.csv").write_text("env_steps,eval_return\n100,-90\n200,-60\n")
    tasks = np.asarray(TRAIN + TEST + [0.25])
    index = np.repeat(np.arange(len(tasks)), 5)
    embeddings = np.random.default_rng(0).normal(size=(len(index), 4)) * 0.01
    embeddings[:, 0] += tasks[index]  # the embedding's main direction tracks the task
    np.savez(path / "eval" / "embeddings.npz", tasks=tasks, task_index=index, embeddings=embeddings)
    return path


def test_normalized_score_arithmetic():
    assert report.normalized_score(-100.0, -200.0, -50.0) == pytest.approx(100 / 150)
    assert report.normalized_score(-50.0, -200.0, -50.0) == pytest.approx(1.0)
    assert report.normalized_score(-200.0, -200.0, -50.0) == pytest.approx(0.0)
    assert report.normalized_score(-300.0, -200.0, -50.0) == pytest.approx(-100 / 150)
    assert report.normalized_score(-100.0, -50.0, -50.0) is None  # a reference no better than random


def test_score_rows_use_the_oracle_on_test_tasks_and_the_teacher_on_train_tasks(tmp_path):
    rows = report.score_rows(fabricated_run(tmp_path / "run"))
    get = {(r["method"], r["task"]): r for r in rows}
    assert get[("tiMe", 0.5)]["normalized"] == pytest.approx(100 / 150)
    assert get[("tiMe", 0.5)]["reference"] == "oracle"
    assert get[("batch_sac", 1.5)]["normalized"] == pytest.approx(50 / 150)
    assert get[("tiMe", 1.0)]["normalized"] == pytest.approx(180 / 200)  # (-60 + 240) / (-40 + 240)
    assert get[("tiMe", 1.0)]["reference"] == "teacher"
    assert get[("tiMe", 0.25)]["normalized"] is None  # a sweep task has no reference
    assert [r["method"] for r in rows][:3] == ["tiMe"] * 3  # report order: tiMe first


def test_seed_scores_over_runs(tmp_path):
    runs = [fabricated_run(tmp_path / "a", (-100.0, -50.0)), fabricated_run(tmp_path / "b", (-150.0, -50.0))]
    scores = report.seed_scores(runs, TEST)
    assert scores["tiMe"][0.5] == pytest.approx([100 / 150, 50 / 150])
    assert scores["tiMe"][1.5] == pytest.approx([1.0, 1.0])
    assert list(scores)[0] == "tiMe"


def test_a_task_whose_teacher_is_no_better_than_random_gets_no_score_against_it(tmp_path):
    run = fabricated_run(tmp_path / "run")
    records = json.loads((run / "eval" / "results.json").read_text())
    for r in records:  # the middle train task's teacher falls over: 5 above random, the others 200
        if r["method"] in ("teacher", "tiMe") and r["task"] == TRAIN[1]:
            r["return_mean"] = {"teacher": -235.0, "tiMe": -40.0}[r["method"]]
    (run / "eval" / "results.json").write_text(json.dumps(records))
    get = {(r["method"], r["task"]): r for r in report.score_rows(run)}
    assert get[("tiMe", TRAIN[1])]["vs_teachers"] is None  # 200 / 5 = 40 would swamp the mean
    assert get[("tiMe", TRAIN[0])]["vs_teachers"] == pytest.approx(180 / 200)
    score = report.split_score([get[("tiMe", t)] for t in TRAIN], "train")
    assert score.mean == pytest.approx(0.9)  # the other two tasks
    assert score.ratio == pytest.approx((180 + 200 + 180) / (200 + 5 + 200))  # the ratio of sums drops nothing
    assert score.n == 3 and [task for task, _ in score.left_out] == [TRAIN[1]]  # and the mean's drop is counted
    assert "median margin" in score.left_out[0][1]
    result = invoke("report", run)
    assert result.exit_code == 0, result.output
    assert "1.38 / 0.90" in result.output and "train: 1 task(s) left out of the mean (1;" in result.output


def test_report_draws_every_figure_from_the_files_alone(tmp_path):
    run = fabricated_run(tmp_path / "run")
    paths = plots.make_plots(run)
    names = {p.name for p in paths}
    assert names == {"returns.png", "oracle_curves.png", "velocity_sweep.png", "embedding.png", "sac_curves.png"}
    for path in paths:
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5_000
    assert not list(run.rglob("*.tmp"))


def test_report_command_tables_one_run_and_several(tmp_path):
    runs = [fabricated_run(tmp_path / "a", (-100.0, -50.0)), fabricated_run(tmp_path / "b", (-150.0, -50.0))]
    result = invoke("report", *runs)
    assert result.exit_code == 0, result.output
    assert "-100.0 (0.67)" in result.output  # one run: return (normalized) per test task
    assert "0.50 ± 0.24 (2)" in result.output  # over runs: tiMe at 0.5 is 0.67 and 0.33 (sample std, n)
    (tmp_path / "a" / "eval" / "embeddings.npz").write_bytes(b"not an npz")
    result = invoke("report", tmp_path / "a")
    assert result.exit_code == 2 and "not a readable embeddings file" in result.output


def test_every_task_in_the_train_span_is_scored_against_the_interpolated_teachers(tmp_path):
    rows = report.score_rows(fabricated_run(tmp_path / "run"))
    get = {(r["method"], r["task"]): r for r in rows}
    assert get[("tiMe", 1.0)]["vs_teachers"] == pytest.approx(180 / 200)  # a train task: its own teacher
    assert get[("tiMe", 0.25)]["vs_teachers"] == pytest.approx(140 / 170)  # teachers -40 at 0 and 1, random -210
    assert get[("batch_sac", 1.5)]["vs_teachers"] == pytest.approx(50 / 160)
    assert report.split_score([get[("tiMe", t)] for t in TRAIN], "train").ratio == pytest.approx(540 / 600)
    # and the interpolated teachers themselves against the oracle: the ceiling the data gives tiMe
    assert get[("teacher", 0.5)]["interpolated"] and not get[("teacher", 1.0)].get("interpolated")
    assert get[("teacher", 0.5)]["normalized"] == pytest.approx(160 / 150)  # teacher -40, oracle -50, random -200
    assert ("teacher", 0.25) not in get  # a sweep task has no oracle to score it against


def test_the_sweep_s_reference_follows_teachers_whose_returns_differ_by_task(tmp_path):
    run = fabricated_run(tmp_path / "run")
    records = json.loads((run / "eval" / "results.json").read_text())
    for r in records:
        if r["method"] == "teacher":
            r["return_mean"] = {0.0: -40.0, 1.0: -100.0, 2.0: -10.0}[r["task"]]
    (run / "eval" / "results.json").write_text(json.dumps(records))
    get = {(r["method"], r["task"]): r for r in report.score_rows(run)}
    # 0.25 lies a quarter of the way from task 0 (-40) to task 1 (-100): -55; random -210, tiMe -70
    assert get[("tiMe", 0.25)]["teachers_return"] == pytest.approx(-55.0)
    assert get[("tiMe", 0.25)]["vs_teachers"] == pytest.approx(140 / 155)
    # test 1.5, halfway from task 1 (-100) to task 2 (-10): -55; random -200, batch_sac -150
    assert get[("batch_sac", 1.5)]["vs_teachers"] == pytest.approx(50 / 145)


def test_failure_split_separates_stalled_tasks_from_the_rest(tmp_path):
    # teacher -40, random -240 on each task: halfway is -140
    failed, rest = report.failure_split([-60.0, -200.0, -40.0, -141.0], [-240.0] * 4, [-40.0] * 4)
    assert failed == 0.5 and rest == pytest.approx((0.9 + 1.0) / 2)
    assert report.failure_split([-200.0], [-240.0], [-40.0]) == (1.0, None)
    run = fabricated_run(tmp_path / "run")
    rows = [{"policy": policy, "proposer": "", "ranker": "", "embedding": "", "return_mean": float(np.mean(r)),
             "vs_teacher": 0.0, "returns": r}
            for policy, r in (("teacher", [-40.0, -40.0, -40.0]), ("tiMe as tested", [-200.0, -60.0, -40.0]),
                              ("random", [-240.0, -240.0, -240.0]))]
    (run / "eval" / "diagnosis.json").write_text(json.dumps({"tasks": TRAIN, "episodes": 2, "rows": rows}))
    result = invoke("report", run)
    assert result.exit_code == 0, result.output
    tested = next(line for line in result.output.splitlines() if line.strip().startswith("tiMe as tested"))
    assert tested.split()[-2:] == ["0.33", "0.95"]


def test_visits_table_gives_a_row_per_source_of_states_with_every_measure(tmp_path):
    run = fabricated_run(tmp_path / "run")
    row = {"states": "tiMe's visits", "tasks": 3, "distance_to_data": 0.3, "generator_error": 0.5,
           "generator_teacher_to_average": 0.6, "generator_spread": 0.03, "generator_teacher_spread": 0.12,
           "perturbation_error": 0.004, "perturbation_size": 0.01, "q_agreement": 0.13, "q_regret": 0.8}
    diagnosis = {"tasks": TRAIN, "episodes": 2, "rows": [], "fidelity_at_visits": [row, {**row, "states": "held-out"}]}
    (run / "eval" / "diagnosis.json").write_text(json.dumps(diagnosis))
    table = report.visits_table(run)
    titles = [column.header for column in table.columns]
    assert {"|G_S - G_j|²", "G_S spread over z", "G_j spread over z"} <= set(titles) and len(table.rows) == 2
    assert table.cells("distance to data (stds)") == ["0.30", "0.30"]


def test_embedding_pc1_is_monotone_only_where_the_embedding_follows_the_task(tmp_path):
    run = fabricated_run(tmp_path / "a")
    pc1 = report.embedding_pc1(run)
    in_order = sorted(TRAIN + TEST + [0.25])
    np.testing.assert_array_equal(pc1["tasks"], in_order)
    assert list(pc1["seen"]) == [task in TRAIN for task in in_order]
    assert pc1["monotone"] and pc1["explained"] > 0.99 and pc1["rank_correlation"] == pytest.approx(1.0)
    assert pc1["against_trend"] == 0
    with np.load(run / "eval" / "embeddings.npz") as saved:
        data = dict(saved)
    data["embeddings"][data["task_index"] == 2, 0] = 0.6  # task 2.0 embedded between 0.5 and 1.0: it folds back
    np.savez(run / "eval" / "embeddings.npz", **data)
    folded = report.embedding_pc1(run)
    # ranks 0 1 2 4 5 3: Spearman's rho = 1 - 6 * (1 + 1 + 4) / (6 * 35)
    assert not folded["monotone"] and abs(folded["rank_correlation"]) == pytest.approx(1 - 36 / 210)
    assert folded["against_trend"] == 1  # the one step into 2.0, from the task below it
    (run / "model").mkdir()
    (run / "model" / "fidelity.json").write_text(json.dumps({
        "states_per_task": 4, "candidates": 10, "mean": {"q_agreement": 0.5},
        "per_task": [{"task": task, "q_agreement": 0.5} for task in TRAIN],
        "probe": {"r2_buffer": 0.9, "weights": [1.0, 0.0, 0.0, 0.0], "bias": 0.0}}))
    result = invoke("report", run)
    assert result.exit_code == 0, result.output
    shown = " ".join(result.output.split())
    assert ("principal component is not monotone in the task over the 6 evaluated tasks, 1 of 5 steps between "
            "neighbouring tasks against its trend") in shown


def test_the_probe_r2_of_the_report_is_the_fidelity_file_s():
    """The evaluation's probe R² and the buffer contexts' (model/fidelity.json) are one measure."""
    assert diagnostics.r_squared is report.r_squared
    targets = np.array([0.0, 1.0, 2.0, 3.0])
    assert report.r_squared(targets, targets) == 1.0
    assert report.r_squared(np.full(4, targets.mean()), targets) == 0.0


def test_the_budgets_side_by_side_are_the_presets_updates_times_minibatches():
    config = {"mdps": 16, "phases": phase_settings("default", "hopper"), "validation_tasks": [0.627, 1.253, 1.723]}
    budget = report.budgets(config)
    assert budget["tiMe"][:2] == budget["context_bcq"][:2] == (20_000, 20_000 * 16 * 13)  # 13 MDPs distilled
    assert budget["bcq_merged"][:2] == (20_000, 20_000 * 100) and budget["teacher"][2] == " per MDP"
    assert budget["batch_sac"][:2] == (10_000, 10_000 * 256)
    assert "context_bcq" not in report.budgets({"mdps": 3, "phases": phase_settings("default", "point")})


def bench_results():
    """bench/results.py, the script that writes RESULTS.md, as a module."""
    path = Path(__file__).resolve().parents[1] / "bench" / "results.py"
    spec = importlib.util.spec_from_file_location("bench_results", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_results_md_refuses_a_run_evaluated_acting_otherwise_than_its_model_acts_today(tmp_path):
    results, path = bench_results(), fabricated_run(tmp_path / "run")
    config = json.loads((path / "config.json").read_text())
    config["phases"]["distill"]["act_nearest"] = 2
    (path / "config.json").write_text(json.dumps(config))
    today = {key: getattr(tiMe.TiMeConfig(**config["phases"]["distill"]), key) for key in ACTING}
    records = json.loads((path / "eval" / "results.json").read_text())

    def stale_with(acting):
        for r in records:
            if r["method"] == "tiMe":
                r["acting"] = acting
        (path / "eval" / "results.json").write_text(json.dumps(records))
        return results.stale_acting(Run.open(path, "cpu", lock=False))

    assert stale_with(today) == []
    before_it_existed = {key: value for key, value in today.items() if key != "act_nearest_after"}
    assert stale_with(before_it_existed) == ["act_nearest_after"]  # it acted from the first step
    assert stale_with({**today, "act_candidates": 7}) == ["act_candidates"]
    (path / "eval" / "diagnosis.json").write_text(json.dumps({"acting": before_it_existed}))
    assert stale_with(today) == ["act_nearest_after"]  # the diagnosis acted otherwise
    (path / "eval" / "diagnosis.json").unlink()
    config["phases"]["distill"]["act_nearest"] = 0  # no proposals to hold back: any act_nearest_after
    (path / "config.json").write_text(json.dumps(config))
    assert stale_with({**before_it_existed, "act_nearest": 0}) == []


def test_results_md_keeps_each_kept_section_s_own_date():
    results = bench_results()
    old = ("Written by `python bench/results.py` on 2026-12-25 from 1 run folder(s) or their records; the "
           "sections of point, hopper are kept from the RESULTS.md it wrote on 2026-12-20, whose run folders "
           "are gone; nothing here is typed by hand.")
    clause = results.kept_dates(old, ["point", "thermostat"])
    assert clause == ("the section of point is kept from the RESULTS.md it wrote on 2026-12-20; the section "
                      "of thermostat is kept from the RESULTS.md it wrote on 2026-12-25")
    again = f"Written by `python bench/results.py` on 2026-12-26 from 1 run folder(s); {clause}, whose run folders"
    assert results.kept_dates(again + " are gone", ["point", "thermostat"]) == clause


def test_results_md_gives_a_total_wall_time_only_over_the_runs_timed_whole():
    results = bench_results()

    def run(wall_min):
        return {"phase_min": {"collect": 20.0, "extract": 40.0}, "baselines_min": {"collect": 0.0, "extract": 30.0},
                "wall_min": wall_min, "baselines": ["context_bcq"]}

    assert results.wall_line([run(60.0), run(None)]) == (
        "- wall time per run, minutes (mean over runs): collect 20.0, extract 40.0 (baselines 30.0); all phases "
        "(over the 1 of 2 runs timed whole) 60.0, of which the baselines (context_bcq) 30.0 (trained in extract, "
        "rolled out in evaluate)")
    assert results.wall_line([run(None), run(None)]) == (
        "- wall time per run, minutes (mean over runs): collect 20.0, extract 40.0 (baselines 30.0); no run timed "
        "whole, so no total")


def test_results_md_gives_wall_times_per_cpu_without_averaging_two_cpus():
    results = bench_results()

    def run(seed, cpu, collect_min):
        return {"phase_min": {"collect": collect_min}, "baselines_min": {"collect": 0.0}, "wall_min": collect_min,
                "baselines": [], "machines": [cpu], "seed": seed}

    lines = results.wall_lines([run(0, "slow", 40.0), run(1, "fast", 10.0), run(2, "slow", 20.0)])
    assert lines == [
        "- wall time per run, minutes (mean over runs): collect 10.0; all phases 10.0, of which the baselines "
        "(none) 0.0 (trained in extract, rolled out in evaluate)", "  - CPU: fast (seed 1)",
        "- wall time per run, minutes (mean over runs): collect 30.0; all phases 30.0, of which the baselines "
        "(none) 0.0 (trained in extract, rolled out in evaluate)", "  - CPU: slow (seeds 0, 2)"]


def test_results_md_times_a_run_whole_only_once_every_phase_is_done(tmp_path):
    results, path = bench_results(), fabricated_run(tmp_path / "run")  # done up to evaluate: no diagnosis yet
    assert results.run_figures(Run.open(path, "cpu", lock=False))["wall_min"] is None
    marks = json.loads((path / "phases.json").read_text())
    (path / "phases.json").write_text(json.dumps({**marks, "diagnose": {"wall_s": 1.0}}))
    assert results.run_figures(Run.open(path, "cpu", lock=False))["wall_min"] == pytest.approx(6 / 60)
