import inspect
from dataclasses import replace

import numpy as np
import pytest
import torch
from helpers import assert_close_to_plain, assert_updates_like_lone_agents, random_batches, random_walks, run_alone

import bcq
import envs
import sac


def test_agent_k_of_the_batched_model_updates_like_a_lone_agent():
    config = replace(bcq.BCQConfig(), hidden1=24, hidden2=16, vae_hidden=20, batch_size=8, target_candidates=4)
    k, obs_dim, act_dim = 3, 4, 2
    batched = bcq.BCQ(k, obs_dim, act_dim, 1.0, config)
    sampler = bcq.BatchSampler(random_batches(k, 100, obs_dim, act_dim))
    assert_updates_like_lone_agents(batched, lambda: bcq.BCQ(1, obs_dim, act_dim, 1.0, config),
                                    lambda: sampler.sample(config.batch_size, config, batched.generator.latent_dim), 4)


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
    obs = np.random.default_rng(0).normal(size=(6, 3))  # 3 states per agent
    torch.manual_seed(1)
    actions = agent.act(obs)
    assert actions.shape == (6, 2) and np.abs(actions).max() <= 0.5 + 1e-6
    # the same latents again: each action is one of G's proposals, moved by at most phi * max_action
    torch.manual_seed(1)
    n = config.act_candidates
    repeated = torch.as_tensor(obs, dtype=torch.float32).view(2, 3, 3).repeat_interleave(n, dim=1)
    with torch.no_grad():
        proposals = agent.generator.decode(repeated, bcq.sample_latent((2, 3 * n, agent.generator.latent_dim), "cpu"))
    gaps = (torch.as_tensor(actions).view(2, 3, 1, 2) - proposals.view(2, 3, n, 2)).abs().amax(-1).amin(-1)
    assert (gaps <= config.phi * 0.5 + 1e-6).all(), gaps


@pytest.mark.slow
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
    batch = random_walks(0.0, episodes=5, seed=0)
    with open(tmp_path / "b.npz", "wb") as f:
        np.savez(f, **batch)
    run = lambda *args: run_alone(tmp_path, ("bcq.py",), "bcq.py", *args)  # noqa: E731
    assert run("--help").returncode == 0
    result = run("b.npz", "--updates", "20", "--hidden1", "16", "--hidden2", "16", "--vae-hidden", "16",
                 "--out", "w.safetensors")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "w.safetensors").exists()


def test_bcq_command_line_reads_a_false_flag_as_false(tmp_path, monkeypatch):
    """argparse's type=bool would take "False" for True: the flag must switch annealing off."""
    with open(tmp_path / "b.npz", "wb") as f:
        np.savez(f, **random_walks(0.0, episodes=2, seed=0))
    seen = []

    class Parsed(Exception):
        """Raised in place of training, once the command line is parsed."""

    def train(batches, max_action, config, *args):
        seen.append(config)
        raise Parsed

    monkeypatch.setattr(bcq, "train", train)
    for flag, expected in (("False", False), ("true", True), ("0", False)):
        with pytest.raises(Parsed):
            bcq.main([str(tmp_path / "b.npz"), "--cosine-decay", flag])
        assert seen[-1].cosine_decay is expected, flag


def test_the_parts_bcq_copies_from_sac_are_still_the_same_source():
    """bcq.py and sac.py each run alone, so each holds its own copy of these; they must not drift apart."""
    same = lambda name: inspect.getsource(getattr(sac, name)) == inspect.getsource(getattr(bcq, name))  # noqa: E731
    for name in ("_doc", "VectorizedLinear", "vectorized_mlp", "load_batch", "write_atomic", "refuse_other_shapes",
                 "training_state", "restore_training_state"):
        assert same(name), name
    assert inspect.getsource(sac.SAC.autocast) == inspect.getsource(bcq.BCQ.autocast)
    assert sac.BUFFER_KEYS == bcq.BUFFER_KEYS and sac.PRECISIONS == bcq.PRECISIONS
    # BCQ's twin critic also answers Q1 alone (BCQ acts on Q1); apart from that, it is SAC's
    bcq_critic = inspect.getsource(bcq.TwinCritic).replace(inspect.getsource(bcq.TwinCritic.q1), "")
    assert inspect.getsource(sac.TwinCritic).rstrip() == bcq_critic.rstrip()


@pytest.mark.parametrize("cosine_decay", [False, True])
def test_training_resumed_from_a_checkpoint_equals_an_uninterrupted_one(cosine_decay):
    config = replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16, batch_size=16, updates=40,
                     cosine_decay=cosine_decay)
    batches = random_batches(2, 200, 3, 2)
    whole = bcq.train(batches, 1.0, config, seed=5, progress_every=10)
    final_lrs = [opt.param_groups[0]["lr"] for opt in (whole.generator_opt, whole.perturbation_opt, whole.critic_opt)]
    assert final_lrs == pytest.approx([0.0] * 3 if cosine_decay else [config.lr] * 3, abs=1e-12)
    states = {}
    bcq.train(batches, 1.0, config, seed=5, progress_every=10,
              checkpoint=lambda update, state: states.setdefault(update, state()))
    assert sorted(states) == [10, 20, 30, 40]
    torch.manual_seed(123)  # the resumed training must not depend on the random state it starts in
    resumed = bcq.train(batches, 1.0, config, seed=5, progress_every=10, resume=states[20])
    for name, value in whole.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[name]), name
    # and it did go on from update 20 rather than redo the start: from update 30 it is the same again
    again = bcq.train(batches, 1.0, config, seed=5, progress_every=10, resume=states[30],
                      checkpoint=lambda update, state: states.setdefault(("again", update), state()))
    assert [key for key in states if isinstance(key, tuple)] == [("again", 40)]
    assert all(torch.equal(value, again.state_dict()[name]) for name, value in whole.state_dict().items())
