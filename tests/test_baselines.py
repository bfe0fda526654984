"""The comparisons beside tiMe: the merged baselines at the distillation's compute, `--baselines` to
leave some out (and a report that says so), and the references rolled out more often than the methods."""

import json

import numpy as np
import pytest
from helpers import assert_bad_input, invoke

import envs
from bmrl import phases, report
from bmrl.run import Run, release_locks


@pytest.mark.parametrize("preset", ["smoke", "default"])
@pytest.mark.parametrize("family", list(envs.FAMILIES))
def test_merged_baselines_see_at_least_the_distillations_transitions_at_the_teachers_widths(tmp_path, preset,
                                                                                             family):
    mdps = envs.FAMILIES[family].default_mdps
    validation = 1 if family != "point" else 0
    try:
        config = Run.prepare(family, mdps, preset, 0, "cpu", tmp_path / "run", validation_mdps=validation).config
    finally:
        release_locks()
    extract, distill = config["phases"]["extract"], config["phases"]["distill"]
    distilled = distill["updates"] * distill["batch_per_task"] * (mdps - validation)
    batch_sac = extract["batch_sac"]
    assert batch_sac["updates"] >= distill["updates"]
    assert batch_sac["updates"] * batch_sac["sac"]["batch_size"] >= distilled
    teacher = extract["teacher"]
    if teacher["kind"] == "bcq":
        merged = extract["bcq_merged"]
        assert merged["updates"] * merged["batch_size"] >= distilled
        assert batch_sac["sac"]["hidden"] == teacher["bcq"]["hidden1"] == teacher["bcq"]["hidden2"]
        # the teachers' settings in all else
        assert {k: v for k, v in merged.items() if k not in ("updates", "batch_size")} == {
            k: v for k, v in teacher["bcq"].items() if k not in ("updates", "batch_size")}
        assert report.budgets(config)["bcq_merged"][1] >= report.budgets(config)["tiMe"][1]
    else:
        assert batch_sac["sac"]["hidden"] == teacher["sac"]["hidden"]
    assert report.budgets(config)["batch_sac"][1] >= report.budgets(config)["tiMe"][1]


def test_a_run_trains_evaluates_and_reports_only_the_baselines_it_asks_for(tmp_path, monkeypatch):
    trained = []  # the settings each BCQ training got

    def recording(progress, description, batches, settings, *args, **kwargs):
        trained.append((description, dict(settings)))
        return train_bcq(progress, description, batches, settings, *args, **kwargs)

    train_bcq = phases.train_bcq
    monkeypatch.setattr(phases, "train_bcq", recording)
    out = tmp_path / "run"
    result = invoke("run", "hopper", "--mdps", "5", "--preset", "smoke", "--no-oracle", "--baselines", "bcq_merged",
                    "--out", out)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (out / "baselines").iterdir()) == ["bcq_merged.safetensors"]
    merged = dict(trained)["extract: BCQ (merged)"]
    distill = json.loads((out / "config.json").read_text())["phases"]["distill"]
    assert merged["updates"] * merged["batch_size"] >= distill["updates"] * distill["batch_per_task"] * 5
    assert merged["batch_size"] > dict(trained)["extract: BCQ teachers"]["batch_size"]  # 16 x 5 = 80 > 64
    records = json.loads((out / "eval" / "results.json").read_text())
    assert {r["method"] for r in records} == {"tiMe", "teacher", "bcq_merged", "random"}
    done = json.loads((out / "phases.json").read_text())
    assert set(done["extract"]["parts_s"]) == {"teachers", "bcq_merged"}
    assert set(done["evaluate"]["parts_s"]) == {"tiMe", "teacher", "bcq_merged", "random"}
    config = json.loads((out / "config.json").read_text())
    assert "no comparison with batch_sac, context_bcq" in report.results_table(out, config).caption
    assert_bad_input(invoke("play", out, "--task", "1.0", "--compare", "context_bcq"), "left out by --baselines")
    # a resume keeps the run's own baselines
    assert_bad_input(invoke("run", "--out", out, "--baselines", "all"), "baselines=['bcq_merged']")
    assert_bad_input(invoke("run", "point", "--baselines", "context_bcq", "--out", tmp_path / "p"), "need BCQ teachers")
    assert_bad_input(invoke("run", "hopper", "--baselines", "bcq", "--out", tmp_path / "p"), "unknown 'bcq'")
    assert not (tmp_path / "p").exists()

    # a run from before --baselines goes on with the baselines it made
    del config["baselines"]
    (out / "config.json").write_text(json.dumps(config))
    assert invoke("run", "--no-oracle", "--out", out).exit_code == 0
    assert Run.open(out, lock=False).baselines == ["bcq_merged"]
    held = "baselines=['bcq_merged']"  # what it made, against the command line's all
    assert_bad_input(invoke("run", "hopper", "--mdps", "5", "--preset", "smoke", "--out", out), held)

    # the references (teacher, oracle, random) on more episodes than the methods where the preset says so
    config["phases"]["evaluate"]["reference_episodes"] = 2
    (out / "config.json").write_text(json.dumps(config))
    assert invoke("evaluate", out).exit_code == 0
    episodes = {r["method"]: len(r["returns"]) for r in json.loads((out / "eval" / "results.json").read_text())}
    assert episodes == {"tiMe": 1, "bcq_merged": 1, "teacher": 2, "random": 2}
    assert invoke("evaluate", out, "--episodes", "3").exit_code == 0  # --episodes: every method's
    records = json.loads((out / "eval" / "results.json").read_text())
    assert {len(r["returns"]) for r in records} == {3}
    assert all(np.isclose(r["return_mean"], np.mean(r["returns"])) for r in records)
    config["phases"]["evaluate"]["reference_episodes"] = 0
    (out / "config.json").write_text(json.dumps(config))
    assert_bad_input(invoke("evaluate", out), "phases.evaluate.reference_episodes must be in [1, ")
    config["phases"]["evaluate"]["reference_episodes"], config["baselines"] = 2, "bcq_merged"  # not a list
    (out / "config.json").write_text(json.dumps(config))
    assert_bad_input(invoke("evaluate", out), "baselines must be a list of some of batch_sac, bcq_merged")


def test_no_baselines_leaves_tiMe_its_teachers_and_the_references(tmp_path):
    out = tmp_path / "run"
    result = invoke("run", "thermostat", "--mdps", "3", "--preset", "smoke", "--no-oracle", "--baselines", "none",
                    "--out", out)
    assert result.exit_code == 0, result.output
    assert not (out / "baselines").exists()
    assert {r["method"] for r in json.loads((out / "eval" / "results.json").read_text())} == {"tiMe", "teacher",
                                                                                              "random"}
    assert "no comparison with batch_sac, bcq_merged, context_bcq" in " ".join(result.output.split())
