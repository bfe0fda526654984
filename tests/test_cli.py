import ast
import json
import os
import subprocess

import numpy as np
import pytest
from helpers import ROOT, assert_bad_input, invoke

import bmrl.machine
import envs
import sac
from bmrl.machine import resolve_precision
from bmrl.run import Run


def test_families_table_lists_every_family():
    result = invoke("families")
    assert result.exit_code == 0
    rows = {line.split()[0]: line for line in result.output.splitlines() if line.strip()}
    for fam in envs.FAMILIES.values():
        assert fam.env_id in rows[fam.name], result.output


@pytest.fixture(scope="module")
def point_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "point"
    result = invoke("collect", "point", "--preset", "smoke", "--seed", "3", "--out", out)
    assert result.exit_code == 0, result.output
    return out


def test_collect_writes_a_complete_run_folder(point_run):
    config = json.loads((point_run / "config.json").read_text())
    assert config["seed"] == 3 and config["mdps"] == 3 and config["device"] == "cpu"
    assert config["precision"] == "fp32" and config["phases"]["collect"]["precision"] == "fp32"
    assert set(config["versions"]) == {"bmrl", "python", "torch", "gymnasium", "mujoco", "numpy"}
    assert config["versions"]["bmrl"].split("+")[0] == subprocess.run(  # the commit of the code that ran
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert config["phases"]["collect"]["total_steps"] == 600
    for k, task in enumerate([0.0, np.pi / 2, np.pi]):
        batch = sac.load_batch(point_run / "buffers" / f"task_{k:02d}.npz")
        assert batch["obs"].shape == (600, 2) and batch["actions"].shape == (600, 2)
        meta = json.loads((point_run / "buffers" / f"task_{k:02d}.json").read_text())
        assert meta["task"] == pytest.approx(task) and meta["steps"] == 600 and meta["seed"] == 3
        assert meta["env_id"] == "bmrl/PointGoal-v0"
        curve = np.loadtxt(point_run / "curves" / f"task_{k:02d}.csv", delimiter=",", skiprows=1)
        np.testing.assert_array_equal(curve[:, 0], [300, 600])
    collect = json.loads((point_run / "phases.json").read_text())["collect"]
    assert collect["device"] == "cpu" and collect["machine"].endswith(f", {os.cpu_count()} logical CPUs")
    assert not list(point_run.rglob("*.tmp"))


def test_collect_again_into_the_same_run_resumes_without_rewriting(point_run):
    before = {p: p.stat().st_mtime_ns for p in point_run.rglob("*.npz")}
    result = invoke("collect", "point", "--preset", "smoke", "--seed", "3", "--out", point_run)
    assert result.exit_code == 0 and "already done" in result.output
    assert {p: p.stat().st_mtime_ns for p in point_run.rglob("*.npz")} == before


def test_collect_halfcheetah_smoke(tmp_path):
    result = invoke("collect", "halfcheetah", "--mdps", "4", "--preset", "smoke", "--out", tmp_path / "hc")
    assert result.exit_code == 0, result.output
    config = json.loads((tmp_path / "hc" / "config.json").read_text())
    np.testing.assert_allclose(config["train_tasks"], [0, 0.5, 1.0, 1.5])
    batch = sac.load_batch(tmp_path / "hc" / "buffers" / "task_03.npz")
    assert batch["obs"].shape == (800, 17) and batch["actions"].shape == (800, 6)
    assert batch["truncations"].sum() == 4  # 200-step episodes


def test_bad_input_is_one_line_and_exit_2(tmp_path, point_run):
    assert_bad_input(invoke("collect", "walker"), "unknown family")
    assert_bad_input(invoke("collect", "point", "--mdps", "0"), "--mdps must be in [1, 1024]")
    assert_bad_input(invoke("collect", "point", "--preset", "huge"), "unknown preset")
    assert_bad_input(invoke("collect", "point", "--seed", "-1"), "--seed must be in")
    assert_bad_input(invoke("collect", "point", "--precision", "fp16"), "unknown precision")
    # 48 MDPs 0.05 apart put every test task of hopper's (0.2, 1.1, 2.0) on a train task
    assert_bad_input(invoke("collect", "hopper", "--mdps", "48", "--out", tmp_path / "h48"),
                     "test task 0.2 is also a train task (MDP 4 of 48)")
    assert not (tmp_path / "h48").exists()
    # a folder that holds something else is left alone
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert_bad_input(invoke("collect", "point", "--out", other), "not a bmrl run")
    assert (other / "notes.txt").read_text() == "mine" and len(list(other.iterdir())) == 1
    # a run of another family is not overwritten
    before = (point_run / "config.json").read_text()
    assert_bad_input(invoke("collect", "hopper", "--out", point_run), "holds another run")
    # nor resumed at another precision: its phases would mix fp32 and bf16 updates
    assert_bad_input(invoke("collect", "point", "--preset", "smoke", "--seed", "3", "--precision", "bf16",
                            "--out", point_run), "precision=fp32")
    # a resume goes on with the run's own settings, so one asked for on top of them is refused
    assert_bad_input(invoke("run", "--seed", "0", "--preset", "smoke", "--out", point_run),
                     "holds a run with seed=3; leave out --seed to resume it")
    # the option named as typed (the config's key has an underscore)
    assert_bad_input(invoke("run", "--validation-mdps", "1", "--out", point_run),
                     "holds a run with validation_mdps=0; leave out --validation-mdps to resume it")
    assert (point_run / "config.json").read_text() == before
    # a folder that cannot be created
    assert_bad_input(invoke("collect", "point", "--out", other / "notes.txt" / "run"), "cannot write")


def test_imports_run_one_way():
    """cli -> bmrl -> tiMe -> bcq, sac: the top level holds the user's five files and bmrl/ nothing
    they import; inside bmrl, the report and the cluster engine know nothing of the rest, and no
    module draws (Typer and Rich are cli.py's)."""
    assert {path.stem for path in ROOT.glob("*.py")} == {"envs", "sac", "bcq", "tiMe", "cli"}
    package = {f"bmrl.{path.stem}" for path in (ROOT / "bmrl").glob("*.py")} - {"bmrl.__init__"}

    def imported(path, of_project=True):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module == "bmrl":
                names |= {f"bmrl.{alias.name}" for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
        tops = {name.split(".")[0] if not name.startswith("bmrl.") else name for name in names}
        return tops & ({"envs", "sac", "bcq", "tiMe", "cli", "bmrl"} | package) if of_project else tops

    algorithms = {"envs", "sac", "bcq", "tiMe"}
    allowed = {"envs": set(), "sac": set(), "bcq": set(), "tiMe": {"bcq", "sac"}, "cli": {"envs"} | package}
    for name, may in allowed.items():
        assert imported(ROOT / f"{name}.py") <= may, name
    for module in package:
        assert imported(ROOT / "bmrl" / f"{module[5:]}.py") <= algorithms | package, module
    assert imported(ROOT / "bmrl" / "report.py") == set()
    for path in (ROOT / "bmrl").glob("*.py"):
        assert not imported(path, of_project=False) & {"rich", "typer"}, path.name
    assert imported(ROOT / "bmrl" / "cluster.py") == set()
    for script in (ROOT / "bench").glob("*.py"):
        assert "cli" not in imported(script), script.name


def test_auto_precision_is_bf16_only_where_a_preset_asks_and_the_hardware_has_bf16_units(monkeypatch):
    for units, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(bmrl.machine, "bf16_matrix_units", lambda device, units=units: units)
        assert resolve_precision("auto", "default", "halfcheetah", "cpu") == expected
        assert resolve_precision("auto", "default", "point", "cpu") == "fp32"
        assert resolve_precision("bf16", "default", "point", "cpu") == "bf16"  # asked for, it is taken
    # a bf16 run on a CPU without the units (begun elsewhere, or asked for) says what it will cost
    run = Run(ROOT / "runs" / "x", {"mdps": 4, "preset": "default", "device": "cpu", "precision": "bf16"})
    assert "warning: this run is bf16, but this CPU has no bf16 units" in run.summary()
    monkeypatch.setattr(bmrl.machine, "bf16_matrix_units", lambda device: True)
    assert "warning" not in run.summary()
