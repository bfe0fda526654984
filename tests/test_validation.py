"""Validation MDPs: train MDPs whose data and teachers are made but that the distillation and the
merged baselines never see, so that tiMe is scored on them against their own teachers."""

import json

import numpy as np
import pytest
import torch
from helpers import assert_bad_input, invoke

import sac
import tiMe
from bmrl import diagnostics, phases, report
from bmrl.config import validation_tasks
from bmrl.errors import BadInput
from bmrl.progress import PrintProgress
from bmrl.run import Run
from bmrl.run import recent as run_recent


def test_validation_tasks_are_evenly_spaced_and_never_the_ends():
    hopper = list(np.linspace(0, 2.35, 16))
    assert validation_tasks(hopper, 3) == pytest.approx([hopper[4], hopper[8], hopper[11]])
    cheetah = list(np.linspace(0, 1.5, 29))
    assert validation_tasks(cheetah, 5) == pytest.approx([cheetah[k] for k in (5, 9, 14, 19, 23)])
    assert validation_tasks([0.0, 1.0, 2.0], 1) == [1.0] and validation_tasks(hopper, 0) == []
    with pytest.raises(BadInput, match=r"in \[0, 1\]"):
        validation_tasks([0.0, 1.0, 2.0], 2)


def test_validation_mdps_are_held_out_of_training_and_scored_against_their_teachers(tmp_path, monkeypatch):
    seen = {}  # the transitions each training got

    def recording(name, train):
        def wrapped(*args, **kwargs):
            batches = next(a for a in args if isinstance(a, list) and a and isinstance(a[0], dict))
            seen.setdefault(name, []).append(sum(len(b["rewards"]) for b in batches))
            return train(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(phases, "train_batch_sac", recording("batch_sac", phases.train_batch_sac))
    monkeypatch.setattr(phases, "train_bcq", recording("bcq", phases.train_bcq))
    monkeypatch.setattr(tiMe, "train", recording("tiMe", tiMe.train))
    out = tmp_path / "run"
    result = invoke("run", "thermostat", "--mdps", "5", "--validation-mdps", "1", "--preset", "smoke", "--no-oracle",
                    "--out", out)
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    assert config["validation_tasks"] == [0.25] and len(config["train_tasks"]) == 5
    fraction = config["phases"]["extract"]["recent_fraction"]
    recent = [len(run_recent(sac.load_batch(out / "buffers" / f"task_{k:02d}.npz"), fraction)["rewards"])
              for k in range(5)]
    others = sum(recent) - recent[2]
    assert seen["bcq"][0] == sum(recent)  # the teachers: every MDP, the validation one too
    assert seen["batch_sac"] == [others] and seen["bcq"][1:] == [others]  # the merged baselines: not MDP 2
    assert seen["tiMe"][0] < others  # the distillation: not MDP 2, and not its held-out share of the others
    fidelity = json.loads((out / "model" / "fidelity.json").read_text())
    assert [row["task"] for row in fidelity["per_task"]] == pytest.approx([0.1, 0.175, 0.325, 0.4])
    diagnosis = json.loads((out / "eval" / "diagnosis.json").read_text())
    assert diagnosis["tasks"] == pytest.approx([0.1, 0.175, 0.325, 0.4])
    # the validation MDP is diagnosed too, against its own teacher, on all of its data
    assert diagnosis["validation"]["tasks"] == [0.25]
    assert [row["policy"] for row in diagnosis["validation"]["rows"]] == [row["policy"] for row in diagnosis["rows"]]
    assert "diagnosis on the 1 validation tasks" in result.output and "diagnosis on the 4 train tasks" in result.output
    given = []
    monkeypatch.setattr(diagnostics, "diagnosis", lambda run, model, teachers, batches, held_out, *a: (
        given.append((teachers, batches, held_out, a)), {})[1])
    phases.diagnose(Run.open(out, "cpu"), PrintProgress(lambda _: None), again=True)
    teachers, batches, held_out, (_, _, mdps) = given[1]
    own = Run.open(out, "cpu").teachers([2]).agent.state_dict()
    assert mdps == [2] and all(torch.equal(value, own[key]) for key, value in teachers.agent.state_dict().items())
    assert len(batches[0]["rewards"]) == len(held_out[0]["rewards"]) == recent[2]
    records = json.loads((out / "eval" / "results.json").read_text())
    at = {r["method"]: r for r in records if np.isclose(r["task"], 0.25)}
    assert at["tiMe"]["split"] == at["teacher"]["split"] == "validation"
    columns = [column.header for column in report.results_table(out, config).columns]
    assert "validation vs teachers" in columns and "train vs teachers" in columns
    # the run goes on with its own validation MDPs, and refuses others
    assert_bad_input(invoke("run", "--validation-mdps", "2", "--out", out), "validation_mdps=1")
    assert_bad_input(invoke("run", "thermostat", "--mdps", "5", "--validation-mdps", "4", "--out", tmp_path / "x"),
                     "--validation-mdps must be in [0, 3]")
