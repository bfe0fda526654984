"""Data makers and checks shared by the test files; importing it puts the project on sys.path."""

import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cli  # noqa: E402
import envs  # noqa: E402

KEYS = ("obs", "actions", "rewards", "next_obs", "terminations", "truncations")
runner = CliRunner()


def invoke(*args):
    """`bmrl ARGS...`, in-process."""
    return runner.invoke(cli.app, [str(a) for a in args])


@contextmanager
def one_thread():
    """One torch thread for a run that the Ray engine's is compared with, and for the Ray run itself (a
    task runs at the driver's count): two tasks of two threads each on two cores slow each other
    down (docs/cluster.md)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def assert_bad_input(result, fragment):
    assert result.exit_code == 2, result.output
    assert fragment in result.output, result.output
    assert "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1, result.output


def random_batches(k, n, obs_dim, act_dim, seed=0):
    """K batches of n random transitions in the buffer-file layout."""
    rng = np.random.default_rng(seed)
    return [{"obs": rng.normal(size=(n, obs_dim)), "actions": rng.uniform(-1, 1, (n, act_dim)),
             "rewards": rng.normal(size=n), "next_obs": rng.normal(size=(n, obs_dim)),
             "terminations": (rng.uniform(size=n) < 0.1).astype(float), "truncations": np.zeros(n)}
            for _ in range(k)]


def random_walks(goal_angle, episodes, seed):
    """A batch of uniformly random 30-step episodes in the toy MDP with this goal."""
    env = envs.FAMILIES["point"].make(goal_angle)
    rng = np.random.default_rng(seed)
    rows = {key: [] for key in KEYS}
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed * 1000 + episode)
        for _ in range(30):
            action = rng.uniform(-1, 1, 2)
            next_obs, reward, term, trunc, _ = env.step(action)
            for key, value in zip(KEYS, (obs, action, reward, next_obs, term, trunc)):
                rows[key].append(value)
            obs = next_obs
    return {key: np.asarray(value, dtype=np.float32) for key, value in rows.items()}


def task_slice(batched: torch.nn.Module, k: int, shared: tuple[str, ...] = ()) -> dict[str, torch.Tensor]:
    """Agent k's weights from a batched model, laid out as a lone (K = 1) agent's; the weights whose
    names start with one of ``shared`` belong to every agent."""
    out = {}
    for name, value in batched.state_dict().items():
        if name.startswith("critic"):  # twin critics: member q*K + k
            out[name] = value.view(2, batched.k, *value.shape[1:])[:, k]
        elif name.startswith(shared):
            out[name] = value
        else:
            out[name] = value[k:k + 1]
    return out


def assert_updates_like_lone_agents(batched, make_lone, sample, steps: int, shared: tuple[str, ...] = ()) -> None:
    """The batched-against-lone check: after ``steps`` updates on the minibatches of ``sample()``, each
    agent k of ``batched`` has the losses and weights of a lone agent (``make_lone()``, K = 1) that
    started from agent k's weights and was updated on slice k of the same minibatches; and every
    trained weight moved (an update that never stepped would leave both sides equal)."""
    start = {name: p.detach().clone() for name, p in batched.named_parameters() if p.requires_grad}
    lones = []
    for j in range(batched.k):
        lone = make_lone()
        lone.load_state_dict(task_slice(batched, j, shared))
        lones.append(lone)
    for _ in range(steps):
        batch = sample()
        losses = batched.update(batch)
        for j, lone in enumerate(lones):
            lone_losses = lone.update({key: value[j:j + 1] for key, value in batch.items()})
            torch.testing.assert_close(lone_losses["q_loss"], losses["q_loss"][j:j + 1])
    for j, lone in enumerate(lones):
        for name, value in task_slice(batched, j, shared).items():
            torch.testing.assert_close(lone.state_dict()[name], value, rtol=1e-5, atol=1e-6, msg=name)
    for name, p in batched.named_parameters():
        if name in start:
            assert not torch.equal(p, start[name]), f"{name} did not move"


def assert_close_to_plain(fast: torch.nn.Module, plain: torch.nn.Module, start: dict[str, torch.Tensor]) -> None:
    """After the same updates from the same ``start`` weights, each weight of ``fast`` lands within a
    quarter of how far ``plain``'s moved, yet the two are not identical (``fast`` did run differently)."""
    for name, value in plain.state_dict().items():
        moved = (value - start[name]).norm()
        if moved > 0:
            assert (fast.state_dict()[name] - value).norm() < 0.25 * moved, name
    assert not torch.equal(fast.state_dict()["critic.net.0.weight"], plain.state_dict()["critic.net.0.weight"])


def run_alone(tmp_path: Path, files: tuple[str, ...], *args: str) -> subprocess.CompletedProcess:
    """``python ARGS...`` in ``tmp_path``, a folder that holds only copies of ``files`` from the project."""
    for name in files:
        (tmp_path / name).write_text((ROOT / name).read_text())
    return subprocess.run([sys.executable, *args], cwd=tmp_path, capture_output=True, text=True, timeout=300)
