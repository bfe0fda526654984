"""The pre-trained agent in use: the README's Python snippet, `bmrl play` and its videos."""

import json
import re
import shutil

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from helpers import ROOT, assert_bad_input, invoke
from PIL import Image

import bmrl
from bmrl.errors import BadInput


@pytest.fixture(scope="module")
def hopper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("play") / "hopper"
    result = invoke("run", "hopper", "--mdps", "2", "--preset", "smoke", "--no-oracle", "--out", out)
    assert result.exit_code == 0, result.output
    return out


def readme_snippet() -> str:
    text = (ROOT / "README.md").read_text()
    return next(block for block in re.findall(r"```python\n(.*?)```", text, re.S) if "bmrl.load_agent" in block)


def evaluated_return(run, task: float) -> float:
    """tiMe's return in `bmrl evaluate RUN --task V --episodes 1`."""
    result = invoke("evaluate", run, "--task", task, "--episodes", "1")
    assert result.exit_code == 0, result.output
    records = json.loads((run / "eval" / "results.json").read_text())
    return next(r["returns"][0] for r in records if r["method"] == "tiMe" and np.isclose(r["task"], task))


@pytest.mark.parametrize("family, task", [("hopper", 0.8), ("point", 1.2)])
def test_the_readme_snippet_acts_as_evaluate_does(family, task, hopper_run, point_without_oracle, tmp_path, capsys):
    run = tmp_path / family
    shutil.copytree(hopper_run if family == "hopper" else point_without_oracle[0], run)
    code = readme_snippet()
    assert '"runs/hopper-n16"' in code and 'make_env("hopper", task=0.8)' in code
    code = code.replace('"runs/hopper-n16"', repr(str(run))).replace('"hopper", task=0.8', f'"{family}", task={task}')
    scope = {}
    exec(code, scope)
    assert "the embedding names task" in capsys.readouterr().out
    assert scope["episode_return"] == evaluated_return(run, task)


def test_the_task_estimate_is_the_probe_on_the_context_s_embedding(point_without_oracle):
    run = point_without_oracle[0]
    agent = bmrl.load_agent(run)
    env = bmrl.make_env("point", task=2.0)
    obs, _ = env.reset(seed=0)
    agent.reset()
    assert agent.task_estimate() is None  # no transition yet: the zero embedding names nothing
    transitions = []
    for _ in range(3):
        action = agent.act(obs)
        next_obs, reward, *_ = env.step(action)
        agent.observe(obs, action, reward, next_obs)
        transitions.append(np.concatenate([obs, action, [reward], next_obs]))
        obs = next_obs
    probe = json.loads((run / "model" / "fidelity.json").read_text())["probe"]
    assert agent.model.config.test_context == "recent"  # the toy's context: its last transitions
    context = np.array(transitions[-agent.model.config.recent_context_size:])
    with torch.no_grad():
        embedding = agent.model.embed(torch.as_tensor(context, dtype=torch.float32)[None])[0]
    assert agent.task_estimate() == pytest.approx(float(embedding.double().numpy() @ probe["weights"]) + probe["bias"],
                                                  rel=1e-5)
    agent.reset()
    assert agent.task_estimate() is None


def test_an_env_of_other_spaces_is_one_clear_error(point_without_oracle):
    agent = bmrl.load_agent(point_without_oracle[0])
    with pytest.raises(BadInput, match=r"observation of shape \(4,\), but the model's observations have shape \(2,\)"):
        agent.act(np.zeros(4))
    with pytest.raises(BadInput, match="not the model's"):
        agent.check(bmrl.make_env("thermostat", task=0.2))
    with pytest.raises(BadInput, match="outside point's interval"):
        bmrl.make_env("point", task=4.0)


def test_play_writes_a_frame_every_nth_step_of_hopper(hopper_run, tmp_path):
    video = tmp_path / "hopper.gif"
    result = invoke("play", hopper_run, "--task", "0.8", "--video", video, "--every", "4")
    assert result.exit_code == 0, result.output
    steps = int(re.search(r"tiMe episode 0: return -?[\d.]+ over (\d+) steps, mean velocity", result.output)[1])
    with Image.open(video) as gif:
        assert gif.n_frames == -(-steps // 4) and gif.size == (320, 272)  # steps 1, 5, 9, ...
    assert not list(tmp_path.glob(".*part*"))


def test_play_puts_context_bcq_beside_tiMe_acting_from_its_own_context(hopper_run):
    result = invoke("play", hopper_run, "--task", "0.8", "--compare", "context_bcq")
    assert result.exit_code == 0, result.output
    assert re.search(r"context_bcq episode 0: return -?[\d.]+ over \d+ steps, mean velocity", result.output)


def test_play_draws_the_toy_beside_a_teacher_as_mp4(point_without_oracle, tmp_path):
    video = tmp_path / "toy.mp4"
    result = invoke("play", point_without_oracle[0], "--task", "1.2", "--compare", "teacher", "--video", video)
    assert result.exit_code == 0, result.output
    assert "teacher of 1.571 episode 0: return" in result.output  # the toy's nearest train task is pi/2
    frames = iio.imread(video)
    assert frames.shape == (30, 272, 640, 3)  # 30 steps, tiMe and the teacher side by side


def test_play_refuses_bad_input_in_one_line(hopper_run, tmp_path, monkeypatch):
    assert_bad_input(invoke("play", hopper_run, "--task", "3.0"), "outside hopper's interval [0, 2.35]")
    assert_bad_input(invoke("play", tmp_path / "nothing", "--task", "1.0"), "is not a folder")
    assert_bad_input(invoke("play", hopper_run, "--task", "1.0", "--video", tmp_path / "x.avi"), ".gif or .mp4")
    assert_bad_input(invoke("play", hopper_run, "--task", "1.0", "--compare", "oracle"), "test tasks only")
    assert_bad_input(invoke("play", hopper_run, "--task", "1.0", "--compare", "sac"), "choose one of teacher")
    monkeypatch.setenv("MUJOCO_GL", "glfw")  # no display here: glfw cannot make a context
    monkeypatch.delenv("DISPLAY", raising=False)
    assert_bad_input(invoke("play", hopper_run, "--task", "1.0", "--video", tmp_path / "x.gif"), "install Mesa's EGL")
    assert not (tmp_path / "x.gif").exists()


def test_every_run_draws_the_identification(hopper_run):
    png = hopper_run / "plots" / "identification.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
