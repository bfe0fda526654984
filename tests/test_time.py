from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn as nn
from helpers import random_batches, random_walks, run_alone

import sac
import tiMe

SMALL = replace(tiMe.TiMeConfig(), embedding_dim=8, encoder_width=32, state_action_width=32,
                state_action_dim=16, model_width=16, q_width=64, batch_per_task=64, lr=1e-3)


def test_set_encoder_is_permutation_invariant_and_takes_any_size():
    encoder = tiMe.ContextEncoder(7, SMALL)
    context = torch.randn(5, 6, 7)
    out = encoder(context)
    torch.testing.assert_close(encoder(context[:, torch.randperm(6)]), out)
    assert encoder(context[:, :1]).shape == encoder(context[:, :3]).shape == (5, 8)
    # padding with masked garbage changes nothing; an all-masked context is the zero embedding
    padded = torch.cat([context, 100 * torch.randn(5, 2, 7)], 1)
    mask = torch.cat([torch.ones(5, 6), torch.zeros(5, 2)], 1)
    torch.testing.assert_close(encoder(padded, mask), out)
    assert torch.all(encoder(padded, torch.zeros(5, 8)) == 0)


def test_embedding_is_zero_at_the_start_of_each_episode():
    model = tiMe.TiMe(2, 2, 1.0, replace(SMALL, context_size=2), bcq_heads=False)
    agent = tiMe.ZeroShotAgent(model, n_envs=3)
    assert torch.all(agent.embedding() == 0)
    obs = np.ones((3, 2))
    agent.observe(obs, np.zeros((3, 2)), np.array([-1.0, -2.0, -3.0]), obs, np.array([False, False, False]))
    assert torch.all(agent.embedding().abs().sum(1) > 0)
    agent.observe(obs, np.zeros((3, 2)), np.array([-1.0, -2.0, -3.0]), obs, np.array([False, True, False]))
    embedding = agent.embedding()
    assert torch.all(embedding[1] == 0) and torch.all(embedding[[0, 2]].abs().sum(1) > 0)
    assert agent.act(obs).shape == (3, 2)


@pytest.mark.slow
def test_super_q_uses_the_context_to_match_each_teacher():
    torch.manual_seed(0)
    goals = [0.0, np.pi / 2, np.pi]
    train = [random_walks(g, 40, seed=0) for g in goals]
    held_out = [random_walks(g, 10, seed=1) for g in goals]
    config = replace(sac.SACConfig(), hidden=32, batch_size=128, gamma=0.9)
    teacher_agent = sac.SAC(3, 2, 2, -np.ones(2), np.ones(2), config)
    sac.train_batch(teacher_agent, sac.ReplayBuffer.from_batches(train), 1000)
    teacher_agent.requires_grad_(False)
    teachers = tiMe.Teachers(teacher_agent)
    # the toy's sizes from appendix B (Q_S 2 x 256)
    distill = replace(tiMe.TiMeConfig(), updates=3000, lr=1e-3, cosine_decay=True, batch_per_task=128)
    model = tiMe.train(train, teachers, 1.0, distill, seed=0)

    # the same regression without any context: one Q(s, a) for the merged data
    sampler = tiMe.ContextSampler(train)
    plain = nn.Sequential(nn.Linear(4, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))
    optimizer = torch.optim.Adam(plain.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, 3000)
    for _ in range(3000):
        batch = sampler.sample(128, 1)
        target = (teachers.q(batch["obs"], batch["actions"]) - model.q_mean) / model.q_std
        loss = (plain(torch.cat([model.normalize_obs(batch["obs"]), batch["actions"]], -1)) - target).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()

    test = tiMe.ContextSampler(held_out).sample(300, 1)  # contexts from each MDP's own held-out data
    with torch.no_grad():
        truth = teachers.q(test["obs"], test["actions"])
        spread = truth.mean(1).std()  # the teachers must disagree for the test to mean anything
        k, b = test["obs"].shape[:2]
        embedding = model.embed(test["context"].reshape(k * b, 1, -1)).view(k, b, -1)
        time_error = (model.q(test["obs"], test["actions"], embedding) - truth).pow(2).mean().sqrt()
        plain_q = model.q_mean + model.q_std * plain(torch.cat([model.normalize_obs(test["obs"]), test["actions"]], -1))
        plain_error = (plain_q - truth).pow(2).mean().sqrt()
    print(f"teacher spread {spread:.2f}, tiMe RMSE {time_error:.2f}, context-free RMSE {plain_error:.2f}")
    assert spread > 1.0
    assert time_error < 0.6 * plain_error, (time_error, plain_error)


def test_model_file_roundtrip_and_damaged_file(tmp_path):
    model = tiMe.TiMe(3, 2, 1.0, SMALL, bcq_heads=True, latent_dim=4)
    tiMe.save_model(model, tmp_path / "m.safetensors")
    loaded = tiMe.load_model(tmp_path / "m.safetensors")
    obs, actions, embedding = torch.randn(5, 3), torch.rand(5, 2), torch.randn(5, 8)
    torch.testing.assert_close(loaded.q(obs, actions, embedding), model.q(obs, actions, embedding))
    data = (tmp_path / "m.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[:-50])
    try:
        tiMe.load_model(tmp_path / "cut.safetensors")
    except ValueError as e:
        assert "not a readable" in str(e)
    else:
        raise AssertionError("a truncated file was accepted")


def test_time_runs_copied_alone_with_sac_and_bcq(tmp_path):
    files = ("tiMe.py", "sac.py", "bcq.py")
    result = run_alone(tmp_path, files, "-c", "import tiMe; print(tiMe.__file__)")
    assert result.returncode == 0 and result.stdout.strip() == str(tmp_path / "tiMe.py"), result.stderr
    result = run_alone(tmp_path, files, "tiMe.py", "--help")
    assert result.returncode == 0 and "--teachers" in result.stdout, result.stderr
    with open(tmp_path / "b.npz", "wb") as f:  # Pendulum-sized: obs 3, act 1
        np.savez(f, **random_batches(1, 100, 3, 1)[0])
    result = run_alone(tmp_path, files, "sac.py", "--buffers", "b.npz", "--updates", "20", "--hidden", "16",
                       "--batch-size", "32", "--out", "t")
    assert result.returncode == 0, result.stderr
    result = run_alone(tmp_path, files, "tiMe.py", "b.npz", "--teachers", "t/sac.safetensors", "--updates", "20",
                       "--max-action", "2", "--out", "m.safetensors")
    assert result.returncode == 0 and (tmp_path / "m.safetensors").exists(), result.stderr
