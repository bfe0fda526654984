import copy
import os
from dataclasses import replace

import numpy as np
import pytest
import torch
from helpers import assert_close_to_plain, assert_updates_like_lone_agents, random_batches, run_alone

import envs
import sac

POINT = envs.FAMILIES["point"].env_id
SHARED = ("actor.action_",)  # the action bounds are every agent's


def random_buffer(k, n, obs_dim, act_dim, seed=0):
    return sac.ReplayBuffer.from_batches(random_batches(k, n, obs_dim, act_dim, seed))


def test_agent_k_of_the_batched_model_updates_like_a_lone_agent():
    config = replace(sac.SACConfig(), hidden=32, batch_size=16)
    k, obs_dim, act_dim = 3, 5, 2
    batched = sac.SAC(k, obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), config)
    with torch.no_grad():  # distinct temperatures, so a mix-up between tasks would show
        batched.log_alpha.copy_(torch.tensor([-1.0, 0.0, 0.5]).view(3, 1, 1))
    buffer = random_buffer(k, 200, obs_dim, act_dim)
    assert_updates_like_lone_agents(
        batched, lambda: sac.SAC(1, obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), config),
        lambda: buffer.sample(config.batch_size), 5, SHARED)


def test_bf16_updates_stay_close_to_fp32_with_the_critics_output_in_fp32():
    torch.manual_seed(0)
    config = replace(sac.SACConfig(), hidden=64, batch_size=64)
    k, obs_dim, act_dim = 3, 5, 2
    plain = sac.SAC(k, obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), config)
    fast = sac.SAC(k, obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), replace(config, precision="bf16"))
    fast.load_state_dict(plain.state_dict())
    start = {name: value.clone() for name, value in plain.state_dict().items()}
    buffer = random_buffer(k, 500, obs_dim, act_dim)
    obs = buffer.sample(8)["obs"]
    with fast.autocast(obs.device):  # autocast is on: the actor's output is bf16, Q stays fp32
        assert fast.actor(obs)[0].dtype == torch.bfloat16
        assert fast.critic(obs, torch.zeros(k, 8, act_dim)).dtype == torch.float32
    for _ in range(10):
        batch = buffer.sample(config.batch_size)
        plain_losses, fast_losses = plain.update(batch), fast.update(batch)
        torch.testing.assert_close(fast_losses["q_loss"], plain_losses["q_loss"], rtol=0.03, atol=0)
    assert_close_to_plain(fast, plain, start)


def test_terminations_stop_bootstrapping_and_truncations_do_not():
    config = replace(sac.SACConfig(), hidden=16, batch_size=8, gamma=0.5)
    agent = sac.SAC(1, 2, 1, -np.ones(1), np.ones(1), config)
    truncated, unflagged = copy.deepcopy(agent), copy.deepcopy(agent)
    buffer = random_buffer(1, 8, 2, 1)
    batch = buffer.sample(8)
    batch["terminations"] = torch.ones_like(batch["terminations"])
    batch["rewards"] = torch.full_like(batch["rewards"], 3.0)
    q = agent.critic(batch["obs"], batch["actions"])
    expected = (q - 3.0).pow(2).mean(dim=(2, 3)).sum(0)  # no bootstrap at all
    torch.testing.assert_close(agent.update(batch)["q_loss"], expected.detach())
    # a truncation alone bootstraps: the same loss as with no flag at all, not the terminal one
    zeros, ones = torch.zeros_like(batch["terminations"]), torch.ones_like(batch["terminations"])
    truncated_loss = truncated.update({**batch, "terminations": zeros, "truncations": ones})["q_loss"]
    torch.testing.assert_close(truncated_loss, unflagged.update({**batch, "terminations": zeros,
                                                                  "truncations": zeros})["q_loss"])
    assert not torch.allclose(truncated_loss, expected.detach())


def collect_point(k, steps, learning_starts, seed=0, **overrides):
    settings = {"hidden": 32, "batch_size": 64, **overrides}
    config = replace(sac.SACConfig(), total_steps=steps, learning_starts=learning_starts,
                     eval_every=steps, **settings)
    kwargs = [{"goal_angle": a} for a in np.linspace(0, np.pi, k)]
    return sac.train_online(POINT, kwargs, config, seed=seed)


def test_online_buffer_holds_no_reset_step_and_marks_episode_ends():
    _, buffer, curve = collect_point(k=2, steps=95, learning_starts=95)
    assert curve.shape == (1, 3)
    for k in range(2):
        batch = buffer.to_numpy(k)
        assert batch["obs"].shape == (95, 2) and batch["rewards"].shape == (95,)
        ends = np.flatnonzero(batch["truncations"])
        np.testing.assert_array_equal(ends, [29, 59, 89])  # 30-step episodes
        assert batch["terminations"].sum() == 0
        for t in range(94):
            if t in ends:  # the next row starts a new episode at the origin ...
                np.testing.assert_array_equal(batch["obs"][t + 1], [0, 0])
                # ... and the stored next_obs is the true last position, not the reset one
                assert np.linalg.norm(batch["next_obs"][t]) > 0
            else:
                np.testing.assert_array_equal(batch["obs"][t + 1], batch["next_obs"][t])
        # rewards are those of the stored transitions
        goal = 10 * np.array([np.cos(np.pi * k), np.sin(np.pi * k)])
        np.testing.assert_allclose(batch["rewards"], -np.linalg.norm(batch["next_obs"] - goal, axis=1),
                                   rtol=1e-5)


def test_terminal_steps_of_hopper_are_stored_as_terminations():
    config = replace(sac.SACConfig(), total_steps=300, learning_starts=300, eval_every=300, hidden=16)
    _, buffer, _ = sac.train_online(envs.FAMILIES["hopper"].env_id, [{"target_velocity": 1.0}], config)
    batch = buffer.to_numpy(0)
    ends = np.flatnonzero(batch["terminations"])
    assert len(ends) >= 3 and batch["truncations"].sum() == 0  # a random hopper falls within 300 steps
    for t in ends[ends < 299]:
        assert not np.allclose(batch["obs"][t + 1], batch["next_obs"][t])


@pytest.mark.slow
def test_sac_beats_random_on_the_toy():
    agent, _, curve = collect_point(k=1, steps=2500, learning_starts=300, hidden=64, batch_size=128)
    env = envs.FAMILIES["point"].make(0.0)
    rng = np.random.default_rng(0)
    random_returns = []
    for episode in range(10):
        env.reset(seed=episode)
        random_returns.append(sum(env.step(rng.uniform(-1, 1, 2))[1] for _ in range(30)))
    # optimal is about -45 (move 1 straight to the goal), random about -290
    assert np.mean(random_returns) < -250
    assert curve[-1, 1] > -120, curve


def test_batch_file_roundtrip_and_rejections(tmp_path):
    buffer = random_buffer(1, 50, 3, 2)
    batch = buffer.to_numpy(0)
    sac.save_batch(tmp_path / "b.npz", batch)
    loaded = sac.load_batch(tmp_path / "b.npz")
    assert set(loaded) == set(sac.BUFFER_KEYS)
    for key in sac.BUFFER_KEYS:
        np.testing.assert_array_equal(loaded[key], batch[key])
        assert loaded[key].dtype == np.float32
    batch["rewards"][3] = np.nan
    sac.save_batch(tmp_path / "nan.npz", batch)
    with pytest.raises(ValueError, match="NaN"):
        sac.load_batch(tmp_path / "nan.npz")
    np.savez(tmp_path / "short.npz", obs=batch["obs"])
    with pytest.raises(ValueError, match="missing"):
        sac.load_batch(tmp_path / "short.npz")


def test_agent_weights_roundtrip_and_damaged_file(tmp_path):
    config = replace(sac.SACConfig(), hidden=16)
    agent = sac.SAC(2, 3, 1, -2 * np.ones(1), 2 * np.ones(1), config)
    sac.save_agent(agent, tmp_path / "a.safetensors")
    loaded = sac.load_agent(tmp_path / "a.safetensors")
    obs = np.random.default_rng(0).normal(size=(2, 3))
    np.testing.assert_allclose(loaded.act(obs, deterministic=True), agent.act(obs, deterministic=True))
    data = (tmp_path / "a.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable"):
        sac.load_agent(tmp_path / "cut.safetensors")


def test_sac_runs_copied_alone(tmp_path):
    run = lambda *args: run_alone(tmp_path, ("sac.py",), "sac.py", *args)  # noqa: E731
    result = run("--help")
    assert result.returncode == 0 and "--update-ratio" in result.stdout
    result = run("--env-id", "Pendulum-v1", "--total-steps", "300", "--learning-starts", "200",
                 "--eval-every", "300", "--hidden", "16", "--batch-size", "32", "--out", "o")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "o" / "task_00.npz").exists() and (tmp_path / "o" / "curve.csv").exists()
    result = run("--env-id", "Pendulum-v1", "--buffers", "o/task_00.npz", "--updates", "50",
                 "--hidden", "16", "--batch-size", "32", "--out", "b")
    assert result.returncode == 0, result.stderr
    assert "eval return per MDP" in result.stdout


def test_a_written_file_has_the_usual_permissions_and_no_temp_file_is_left(tmp_path):
    before = os.umask(0o027)
    try:
        sac.write_atomic(tmp_path / "a.json", b"old")
        sac.write_atomic(tmp_path / "a.json", b"new")
    finally:
        os.umask(before)
    assert (tmp_path / "a.json").read_bytes() == b"new"
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640  # mkstemp alone would give 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
