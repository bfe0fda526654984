import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import assert_close_to_plain, random_batches, random_walks

import bcq
import envs

ROOT = Path(__file__).resolve().parents[1]


def task_slice(batched: bcq.BCQ, k: int) -> dict[str, torch.Tensor]:
    """Agent k's weights from the batched model, laid out as a lone (K = 1) agent's."""
    out = {}
    for name, value in batched.state_dict().items():
        if name.startswith("critic"):  # twin critics: member q*K + k
            out[name] = value.view(2, batched.k, *value.shape[1:])[:, k]
        else:
            out[name] = value[k:k + 1]
    return out


def test_agent_k_of_the_batched_model_updates_like_a_lone_agent():
    config = replace(bcq.BCQConfig(), hidden1=24, hidden2=16, vae_hidden=20, batch_size=8, target_candidates=4)
    k, obs_dim, act_dim = 3, 4, 2
    batched = bcq.BCQ(k, obs_dim, act_dim, 1.0, config)
    lones = []
    for j in range(k):
        lone = bcq.BCQ(1, obs_dim, act_dim, 1.0, config)
        lone.load_state_dict(task_slice(batched, j))
        lones.append(lone)
    sampler = bcq.BatchSampler(random_batches(k, 100, obs_dim, act_dim))
    for _ in range(4):
        batch = sampler.sample(config.batch_size, config, batched.generator.latent_dim)
        losses = batched.update(batch)
        for j, lone in enumerate(lones):
            lone_losses = lone.update({key: value[j:j + 1] for key, value in batch.items()})
            torch.testing.assert_close(lone_losses["q_loss"], losses["q_loss"][j:j + 1])
    for j, lone in enumerate(lones):
        for name, value in task_slice(batched, j).items():
            torch.testing.assert_close(lone.state_dict()[name], value, rtol=1e-5, atol=1e-6, msg=name)


def test_bf16_updates_stay_close_to_fp32_with_the_critics_output_in_fp32():
    torch.manual_seed(0)
    config = replace(bcq.BCQConfig(), hidden1=64, hidden2=64, vae_hidden=64, batch_size=64)
    k, obs_dim, act_dim = 3, 5, 2
    plain = bcq.BCQ(k, obs_dim, act_dim, 1.0, config)
    fast = bcq.BCQ(k, obs_dim, act_dim, 1.0, replace(config, precision="bf16"))
    fast.load_state_dict(plain.state_dict())
    start = {name: value.clone() for name, value in plain.state_dict().items()}
    sampler = bcq.BatchSampler(random_batches(k, 500, obs_dim, act_dim))
    batch = sampler.sample(8, config, plain.generator.latent_dim)
    with fast.autocast(batch["obs"].device):  # Q and Q1 stay fp32, the generator's output is bf16
        assert fast.critic(batch["obs"], batch["actions"]).dtype == torch.float32
        assert fast.critic.q1(batch["obs"], batch["actions"]).dtype == torch.float32
        assert fast.generator.decoder(torch.zeros(k, 8, obs_dim + 2 * act_dim)).dtype == torch.bfloat16
    for _ in range(10):
        batch = sampler.sample(config.batch_size, config, plain.generator.latent_dim)
        plain_losses, fast_losses = plain.update(batch), fast.update(batch)
        torch.testing.assert_close(fast_losses["q_loss"], plain_losses["q_loss"], rtol=0.03, atol=0)
    assert_close_to_plain(fast, plain, start)


def test_actions_stay_within_a_perturbation_of_the_generator_and_the_bounds():
    config = replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16)
    agent = bcq.BCQ(2, 3, 2, 0.5, config)
    actions = agent.act(np.random.default_rng(0).normal(size=(6, 3)))  # 3 states per agent
    assert actions.shape == (6, 2) and np.abs(actions).max() <= 0.5 + 1e-6


def test_bcq_beats_the_random_behaviour_policy_of_its_data():
    batch = random_walks(np.pi / 2, episodes=100, seed=0)
    behaviour_return = batch["rewards"].reshape(100, 30).sum(1).mean()
    config = replace(bcq.BCQConfig(), updates=1500, hidden1=64, hidden2=64, vae_hidden=64, batch_size=128)
    agent = bcq.train([batch], 1.0, config, seed=0)
    returns = bcq.evaluate(agent, envs.FAMILIES["point"].env_id, [{"goal_angle": np.pi / 2}], 3, seed=1)
    # random walks earn about -290; heading for the goal, even at the data's step sizes, earns far more
    assert behaviour_return < -250
    assert returns[0] > behaviour_return + 100, (returns, behaviour_return)


def test_weights_roundtrip_and_damaged_file(tmp_path):
    config = replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16)
    agent = bcq.BCQ(2, 3, 2, 1.0, config)
    bcq.save_agent(agent, tmp_path / "t.safetensors")
    loaded = bcq.load_agent(tmp_path / "t.safetensors")
    for name, value in agent.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value)
    (tmp_path / "bad.safetensors").write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="not a readable"):
        bcq.load_agent(tmp_path / "bad.safetensors")


def test_bcq_runs_copied_alone(tmp_path):
    (tmp_path / "bcq.py").write_text((ROOT / "bcq.py").read_text())
    batch = random_walks(0.0, episodes=5, seed=0)
    with open(tmp_path / "b.npz", "wb") as f:
        np.savez(f, **batch)
    run = lambda *args: subprocess.run([sys.executable, "bcq.py", *args], cwd=tmp_path,  # noqa: E731
                                       capture_output=True, text=True, timeout=300)
    assert run("--help").returncode == 0
    result = run("b.npz", "--updates", "20", "--hidden1", "16", "--hidden2", "16", "--vae-hidden", "16",
                 "--out", "w.safetensors")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "w.safetensors").exists()
