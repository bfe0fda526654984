"""Faults a run folder must survive: a second writer, a write that fails, damaged bookkeeping, a
network that diverges, sizes no one means. Each ends in one line and exit status 2 with nothing
already written changed, or recovers."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile

import pytest
from helpers import ROOT, assert_bad_input, invoke
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import sac


@pytest.fixture(scope="module")
def smoke_run(point_without_oracle):
    return point_without_oracle[0]


def snapshot(folder):
    """Every file of a run folder and its bytes (the lock file aside, which only holds a PID)."""
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
            and p.name != ".lock"}


def copy_of(smoke_run, tmp_path, name="copy"):
    run = tmp_path / name
    shutil.copytree(smoke_run, run)
    return run


def assert_error_line(result, fragment):
    """Exit 2 and one error line with ``fragment``; progress lines before it are allowed."""
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and fragment in errors[0], result.output


def test_a_second_writer_is_refused_and_a_killed_writer_s_lock_is_taken_over(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from pathlib import Path; sys.path.insert(0, sys.argv[1]); "
         "from bmrl.run import Run; Run.open(Path(sys.argv[2]), 'cpu'); print('locked', flush=True); sys.stdin.read()",
         str(ROOT), str(run)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # holds it until killed
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = snapshot(run)
        assert_bad_input(invoke("evaluate", run), f"in use by another bmrl process (pid {holder.pid})")
        assert_bad_input(invoke("run", "point", "--preset", "smoke", "--out", run), "in use by another")
        assert snapshot(run) == before
    finally:
        holder.kill()
        holder.wait()
    # the kernel dropped the killed holder's lock: the next command just goes on
    assert invoke("diagnose", run, "--episodes", "1").exit_code == 0


def killed_when(run, args, checkpoint):
    """`bmrl ARGS` in its own process, SIGKILLed as soon as RUN/checkpoints/<checkpoint> is written."""
    process = subprocess.Popen([sys.executable, str(ROOT / "cli.py"), *map(str, args), "--checkpoint-every", "0"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    target = run / "checkpoints" / f"{checkpoint}.safetensors"
    while not target.exists() and process.poll() is None:
        time.sleep(0.002)
    process.send_signal(signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL, "the command ended before its checkpoint"


def test_extract_and_distill_killed_inside_a_training_resume_to_the_same_bytes(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    done = json.loads((run / "phases.json").read_text())
    (run / "phases.json").write_text(json.dumps({"collect": done["collect"]}))
    outputs = ["teachers/teachers.safetensors", "baselines/batch_sac.safetensors", "curves/batch_sac_value.csv",
               "model/time.safetensors", "model/fidelity.json"]
    for name in outputs:
        (run / name).unlink()
    # extract: killed inside the teachers' training, then inside the merged Batch SAC (the teachers done)
    killed_when(run, ["extract", run], "extract-teachers")
    killed_when(run, ["extract", run], "extract-batch_sac")
    assert list(json.loads((run / "phases.json").read_text())) == ["collect"]
    result = invoke("extract", run)
    assert result.exit_code == 0
    assert "extract: Batch SAC teachers: already done" in result.output  # finished and marked: not redone
    assert "extract-batch_sac: going on from its checkpoint at" in result.output
    killed_when(run, ["distill", run], "distill")
    assert "distill" not in json.loads((run / "phases.json").read_text())
    result = invoke("distill", run)
    assert result.exit_code == 0 and "distill: going on from its checkpoint at" in result.output
    for name in outputs:
        assert (run / name).read_bytes() == (smoke_run / name).read_bytes(), name
    assert not list((run / "checkpoints").iterdir())  # a finished phase deletes its checkpoints


def checkpoint_state(path):
    with safe_open(str(path), framework="pt") as f:
        return f.metadata(), json.loads(f.metadata()["state"])


def test_a_resumed_phase_s_wall_time_counts_what_its_killed_attempt_spent(smoke_run, tmp_path):
    """phases.json's times of a phase killed and resumed add what the earlier attempts' group marks
    and checkpoints record, per part too; here they are set to hours that no smoke run takes."""
    run = copy_of(smoke_run, tmp_path)
    done = json.loads((run / "phases.json").read_text())
    (run / "phases.json").write_text(json.dumps({"collect": done["collect"]}))

    def spent(checkpoint, seconds):
        metadata, state = checkpoint_state(checkpoint)
        assert state["spent_s"] > 0
        save_file(load_file(str(checkpoint)), str(checkpoint),
                  metadata={**metadata, "state": json.dumps({**state, "spent_s": seconds})})

    killed_when(run, ["extract", run], "extract-teachers")  # inside the teachers' training
    spent(run / "checkpoints" / "extract-teachers.safetensors", 3000.0)
    killed_when(run, ["extract", run], "extract-batch_sac")  # the teachers resumed and done, Batch SAC begun
    mark = run / "groups" / "extract-teachers_g00.json"
    assert 3000 <= json.loads(mark.read_text())["spent_s"] < 3100  # the group's mark holds its checkpoint's time
    mark.write_text(json.dumps({**json.loads(mark.read_text()), "spent_s": 5000.0}))
    spent(run / "checkpoints" / "extract-batch_sac.safetensors", 7000.0)
    assert invoke("extract", run).exit_code == 0
    extract = json.loads((run / "phases.json").read_text())["extract"]
    assert 5000 <= extract["parts_s"]["teachers"] < 5100 and 7000 <= extract["parts_s"]["batch_sac"] < 7100
    assert 12000 <= extract["wall_s"] < 12100


def test_a_collect_killed_halfway_goes_on_from_its_checkpoint_at_an_episode_boundary(tmp_path):
    run = tmp_path / "collect"
    killed_when(run, ["collect", "point", "--preset", "smoke", "--out", run], "collect")
    result = invoke("collect", "point", "--preset", "smoke", "--out", run)
    assert result.exit_code == 0, result.output
    resumed_at = int(result.output.split("collect: going on from its checkpoint at ")[1].split()[0])
    assert 0 < resumed_at < 600
    for k in range(3):
        batch = sac.load_batch(run / "buffers" / f"task_{k:02d}.npz")
        assert len(batch["rewards"]) == 600
        assert batch["truncations"][resumed_at - 1] == 1  # the episode running at the kill was cut there
        assert batch["obs"][resumed_at][0] == 0 and batch["obs"][resumed_at][1] == 0  # a new one starts at the origin
    curve = (run / "curves" / "task_00.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in curve[1:]] == ["300", "600"]
    assert not list((run / "checkpoints").iterdir())


def test_a_failed_write_is_one_line_and_leaves_no_temp_file(smoke_run, tmp_path, monkeypatch):
    run = copy_of(smoke_run, tmp_path)
    before = snapshot(run)
    replace, full = os.replace, []

    def disk_full_for(name):
        def replace_unless_full(src, dst):
            if name in str(dst):
                full.append(dst)
                raise OSError(errno.ENOSPC, "No space left on device")
            replace(src, dst)
        monkeypatch.setattr(os, "replace", replace_unless_full)

    disk_full_for("results.json")
    result = invoke("evaluate", run)
    assert_error_line(result, "No space left on device")
    assert f"cannot write {run / 'eval' / 'results.json'}" in result.output
    assert snapshot(run) == before and not list(run.rglob("*.tmp"))
    # a figure: the old PNG stays, and no temp file beside it
    disk_full_for("returns.png")
    assert_error_line(invoke("report", run), "No space left on device")
    assert snapshot(run) == before and not list(run.rglob("*.tmp"))
    # inside a phase, through an algorithm file's own save: the phase is not marked done
    disk_full_for("task_01.npz")
    fresh = tmp_path / "fresh"
    result = invoke("collect", "point", "--preset", "smoke", "--out", fresh)
    assert_error_line(result, "collect: cannot write")
    assert "task_01.npz: No space left on device" in result.output and full
    assert not list(fresh.rglob("*.tmp")) and not (fresh / "phases.json").exists()
    assert (fresh / "buffers" / "task_00.npz").exists()  # what was written before the fault stays


def test_damaged_bookkeeping_stops_the_command_and_says_how_to_recover(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    phases = run / "phases.json"
    text = phases.read_bytes()
    for damage in (b"", text[:len(text) // 2], bytes(range(256)), b"[1, 2]"):  # empty, truncated, noise, no record
        phases.write_bytes(damage)
        before = snapshot(run)
        for args in (("run", "point", "--preset", "smoke", "--out", run), ("evaluate", run), ("report", run)):
            result = invoke(*args)
            assert "phases.json is damaged" in result.output and "delete it to redo every phase" in result.output
            assert result.exit_code == 2 and "Traceback" not in result.output
        assert snapshot(run) == before
    # the recovery it names: without phases.json the run starts over, and every phase is redone
    phases.unlink()
    assert invoke("run", "point", "--preset", "smoke", "--no-oracle", "--out", run).exit_code == 0
    assert "evaluate" in json.loads(phases.read_text())


def test_a_damaged_config_is_one_line(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    (run / "config.json").write_bytes(bytes(range(256)))
    before = snapshot(run)
    assert_bad_input(invoke("evaluate", run), "config.json is damaged")
    assert_bad_input(invoke("run", "point", "--preset", "smoke", "--out", run), "config.json is damaged")
    assert snapshot(run) == before


def test_a_mistyped_or_out_of_range_setting_in_config_is_one_line(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    original = json.loads((run / "config.json").read_text())
    edits = [(("distill", "holdout_fraction"), 1.0, "phases.distill: holdout_fraction must be in [0, 1)"),
             (("collect", "polcy_lr"), 1e-3,
              "phases.collect: SACConfig.__init__() got an unexpected keyword argument 'polcy_lr'"),
             (("distill", "updates"), 0, "phases.distill.updates must be a whole number of at least 1, got 0"),
             (("evaluate", "episodes"), "2", "phases.evaluate.episodes must be in [1, 1000], got '2'"),
             (("extract", "recent_fraction"), 0, "phases.extract.recent_fraction must be in (0, 1], got 0"),
             (("distill", "act_candidates"), 2.5, "phases.distill.act_candidates must be a whole number of at least 1"),
             (("distill", "act_nearest"), 2.0, "phases.distill.act_nearest must be a whole number, got 2.0"),
             (("distill", "act_nearest_after"), 2.0,
              "phases.distill.act_nearest_after must be a whole number, got 2.0"),
             (("distill", "act_nearest_after"), -1, "phases.distill: act_nearest_after must be >= 0, got -1"),
             (("distill", "act_nearest"), 1, "act_nearest: with Batch SAC teachers tiMe acts by random shooting")]
    for (phase, key), value, message in edits:
        config = json.loads(json.dumps(original))
        config["phases"][phase][key] = value
        (run / "config.json").write_text(json.dumps(config))
        before = snapshot(run)
        for args in (("evaluate", run), ("distill", run), ("run", "point", "--preset", "smoke", "--out", run)):
            assert_bad_input(invoke(*args), message)
        assert snapshot(run) == before
    del original["phases"]["extract"]["teacher"]
    (run / "config.json").write_text(json.dumps(original))
    assert_bad_input(invoke("report", run), "phase settings are damaged (no 'teacher')")


def test_a_record_that_parses_but_is_not_the_phase_s_is_one_line(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    shutil.rmtree(run / "plots")
    (run / "model" / "fidelity.json").write_text("[1, 2]")
    assert_bad_input(invoke("report", run), "fidelity.json is damaged (not a JSON object)")
    assert not (run / "plots").exists()  # the records are read before anything is drawn
    assert_bad_input(invoke("diagnose", run), "fidelity.json is damaged (not a JSON object)")
    run = copy_of(smoke_run, tmp_path, "second")
    (run / "eval" / "diagnosis.json").write_text(json.dumps({"tasks": [0.0]}))
    assert_bad_input(invoke("report", run), "diagnosis.json is damaged (it lacks rows)")
    diagnosis = json.loads((smoke_run / "eval" / "diagnosis.json").read_text())
    for rows, why in (([{"policy": "x"}], "a row lacks embedding, proposer, ranker, return_mean, returns, vs_teacher"),
                      ([row for row in diagnosis["rows"] if row["policy"] != "random"], "it has no random row"),
                      ([1, 2], "its rows are not records")):
        (run / "eval" / "diagnosis.json").write_text(json.dumps({**diagnosis, "rows": rows}))
        assert_bad_input(invoke("report", run), f"diagnosis.json is damaged ({why})")
        validation = {"tasks": diagnosis["tasks"], "rows": rows}
        (run / "eval" / "diagnosis.json").write_text(json.dumps({**diagnosis, "validation": validation}))
        assert_bad_input(invoke("report", run), f"diagnosis.json is damaged ({why})")
    (run / "eval" / "diagnosis.json").write_text(json.dumps({**diagnosis, "validation": {"tasks": [0.5]}}))
    assert_bad_input(invoke("report", run), "diagnosis.json is damaged (its validation part lacks tasks or rows)")
    (run / "eval" / "diagnosis.json").write_text(json.dumps(diagnosis))
    fidelity = json.loads((smoke_run / "model" / "fidelity.json").read_text())
    (run / "model" / "fidelity.json").write_text(json.dumps({**fidelity, "probe": {}}))
    assert_bad_input(invoke("report", run), "fidelity.json is damaged (its probe lacks r2_buffer)")


def test_evaluate_with_the_oracle_refuses_a_run_with_no_model_before_training_the_oracle(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    done = json.loads((run / "phases.json").read_text())
    (run / "phases.json").write_text(json.dumps({key: done[key] for key in ("collect", "extract")}))
    before = snapshot(run)  # a run made with --no-oracle: the oracle would be the collect phase's SAC
    assert_bad_input(invoke("evaluate", run, "--oracle"), "has no distill phase yet")
    assert snapshot(run) == before and not (run / "oracle").exists()


def test_evaluate_reads_what_it_merges_into_before_it_writes(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    (run / "eval" / "trajectories.npz").write_bytes(b"not a zip")
    before = snapshot(run)
    assert_bad_input(invoke("evaluate", run, "--episodes", "1"), "trajectories")
    assert snapshot(run) == before  # results.json did not get this evaluation's records


def test_a_network_that_diverges_is_not_saved_or_marked_done(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    (run / "phases.json").write_text(json.dumps({"collect": {"wall_s": 1}}))
    for path in (run / "teachers").iterdir():
        path.unlink()
    for path in (run / "buffers").glob("*.npz"):
        batch = sac.load_batch(path)
        sac.save_batch(path, {**batch, "obs": batch["obs"] * 1e30, "next_obs": batch["next_obs"] * 1e30})
    result = invoke("extract", run)
    assert_error_line(result, "NaN or inf by update")
    assert "warning: task_00.npz holds obs beyond ±1e+06" in result.output
    assert list(json.loads((run / "phases.json").read_text())) == ["collect"]
    assert not list((run / "teachers").iterdir())


def test_a_collect_that_diverges_writes_no_buffers_and_no_checkpoint(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    config = json.loads((run / "config.json").read_text())
    config["phases"]["collect"].update(policy_lr=1e30, q_lr=1e30)  # Adam steps that overflow float32
    (run / "config.json").write_text(json.dumps(config))
    (run / "phases.json").write_text("{}")
    before = snapshot(run)
    assert_error_line(invoke("run", "--out", run), "NaN or inf by update")
    assert snapshot(run) == before


def test_weights_that_diverged_on_disk_are_refused(smoke_run, tmp_path):
    run = copy_of(smoke_run, tmp_path)
    path = run / "model" / "time.safetensors"
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    tensors = load_file(str(path))
    name = next(iter(tensors))
    tensors[name][...] = float("nan")
    save_file(tensors, str(path), metadata=metadata)
    assert_bad_input(invoke("evaluate", run), "the model in model/time.safetensors diverged")


def test_sizes_no_one_means_are_refused_before_anything_is_allocated(smoke_run, tmp_path):
    assert_bad_input(invoke("run", "point", "--mdps", "1000000", "--out", tmp_path / "huge"), "--mdps must be in")
    assert not (tmp_path / "huge").exists()
    run = copy_of(smoke_run, tmp_path)
    assert_bad_input(invoke("evaluate", run, "--episodes", "10000000"), "--episodes must be in")

    # weights whose metadata asks for layers of 10^7 units, with the same tensors
    teachers = run / "teachers" / "teachers.safetensors"
    with safe_open(str(teachers), framework="pt") as f:
        info = json.loads(f.metadata()["sac"])
    info["config"]["hidden"] = 10**7
    save_file(load_file(str(teachers)), str(teachers), metadata={"sac": json.dumps(info)})
    (run / "phases.json").write_text(json.dumps({"collect": {"wall_s": 1}, "extract": {"wall_s": 1}}))
    assert_bad_input(invoke("distill", run), "metadata describes other networks")

    # an array header that claims 10^12 rows, in an otherwise intact file
    path = run / "buffers" / "task_00.npz"
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    obs = members["obs.npy"]
    header_end = obs.index(b"\n") + 1
    claimed = obs[:header_end].replace(b"(600, 2)", b"(1000000000000, 2)")
    members["obs.npy"] = claimed[:header_end - 1].ljust(header_end - 1) + b"\n" + obs[header_end:]
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    (run / "phases.json").write_text(json.dumps({"collect": {"wall_s": 1}}))
    assert_bad_input(invoke("extract", run), "obs claims shape (1000000000000, 2)")


INTERRUPTED = ("interrupted: finished phases and each training's last checkpoint are kept; the same command goes "
               "on from there")


@pytest.mark.parametrize("presses", ["once", "twice at once", "again while it stops"])
def test_ctrl_c_is_one_line_that_says_how_to_go_on(tmp_path, presses):
    # A job started in the background by a non-interactive shell (as CI may start the suite) inherits
    # SIGINT ignored, so the child is given the terminal's default. The default collect trains for
    # many seconds after its first checkpoint, so the presses land inside its training; a further
    # press while the command stops must not change how it ends.
    process = subprocess.Popen([sys.executable, str(ROOT / "cli.py"), "collect", "point", "--preset", "default",
                                "--out", str(tmp_path / "run"), "--checkpoint-every", "0"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    while not (tmp_path / "run" / "checkpoints").exists():
        assert process.poll() is None, "the command ended before its first checkpoint"
        time.sleep(0.002)
    process.send_signal(signal.SIGINT)
    if presses == "twice at once":
        process.send_signal(signal.SIGINT)
    lines = [process.stderr.readline()]  # waits for the line the first press prints
    if presses == "again while it stops":
        process.send_signal(signal.SIGINT)
    lines += process.stderr.readlines()
    assert process.wait(timeout=120) == 130, lines
    assert [line.strip() for line in lines if line.strip()] == [INTERRUPTED]
    assert not list((tmp_path / "run").rglob("*.tmp"))  # nothing half-written left behind
