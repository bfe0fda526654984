import json
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn as nn
from helpers import random_batches, random_walks, run_alone
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import bcq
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


def test_a_test_context_is_f_of_the_episode_s_last_transitions_or_of_every_one_so_far():
    torch.manual_seed(0)
    model = tiMe.TiMe(2, 2, 1.0, replace(SMALL, context_size=1), bcq_heads=False)
    model.transition_std.fill_(0.5)  # standardisation that is not the identity
    agents = {}  # each agent takes its context's shape from the model's config when it is built
    for name, acting in (("last", {}), ("last 3", {"test_context_size": 3}), ("episode", {"test_context": "episode"})):
        model.config = replace(model.config, **{"test_context": "recent", "test_context_size": 0, **acting})
        agents[name] = tiMe.ZeroShotAgent(model, n_envs=2)
    rng = np.random.default_rng(0)
    seen = []
    for step in range(4):
        obs, actions, next_obs = rng.normal(size=(2, 2)), rng.normal(size=(2, 2)), rng.normal(size=(2, 2))
        rewards = rng.normal(size=2)
        for agent in agents.values():
            agent.observe(obs, actions, rewards, next_obs, np.array([False, step == 3]))
        seen.append(np.concatenate([obs, actions, rewards[:, None], next_obs], 1))
    context = torch.as_tensor(np.stack(seen, 1), dtype=torch.float32)  # [envs, 4 transitions, transition]
    # env 0 acts on its last transition, its last three, or all four
    for name, first in (("last", 3), ("last 3", 1), ("episode", 0)):
        torch.testing.assert_close(agents[name].embedding()[0], model.embed(context[:1, first:])[0])
        assert torch.all(agents[name].embedding()[1] == 0)  # env 1's episode ended: its next one starts empty
        assert agents[name].informed().tolist() == [True, False]
    assert not torch.allclose(agents["last 3"].embedding()[0], agents["episode"].embedding()[0])
    with pytest.raises(ValueError, match="test_context"):
        replace(SMALL, test_context="last")
    with pytest.raises(ValueError, match="test_context_size"):
        replace(SMALL, test_context_size=-1)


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
    # the toy's sizes from appendix B (Q_S 2 x 256); RMSE against the context-free one's at 1500 updates
    # 0.43, at 3000 0.39
    distill = replace(tiMe.TiMeConfig(), updates=1500, lr=1e-3, cosine_decay=True, batch_per_task=128)
    model = tiMe.train(train, teachers, 1.0, distill, seed=0)

    # the same regression without any context: one Q(s, a) for the merged data
    sampler = tiMe.ContextSampler(train)
    plain = nn.Sequential(nn.Linear(4, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))
    optimizer = torch.optim.Adam(plain.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, distill.updates)
    for _ in range(distill.updates):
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


def test_act_nearest_proposes_an_equal_share_at_the_train_mdps_nearest_the_inferred_embedding():
    config = replace(SMALL, embedding_dim=2, act_candidates=12, act_nearest=2, act_nearest_after=0, phi=0.0)
    model = tiMe.TiMe(3, 2, 1.0, config, bcq_heads=True, latent_dim=4, train_mdps=5)
    train = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 0.9], [-0.5, 0.0], [0.9, 0.9]])
    model.train_embeddings.copy_(train)
    # G_S proposes the embedding it is given and xi_S moves nothing (phi 0): a candidate says where it was proposed
    model.generate = lambda obs, z, embedding: embedding.clone()
    inferred = torch.tensor([[0.45, 0.05], [-0.1, 0.8]])
    nearest = [[1, 0], [2, 0]]  # by distance: env 0 is 0.07 from MDP 1 and 0.45 from MDP 0; env 1 0.14 from 2
    for n, shares in ((12, (4, 4, 4)), (14, (6, 4, 4))):  # what does not divide evenly goes to the inferred one
        candidates = tiMe.ZeroShotAgent(model, n_envs=2).propose(torch.zeros(2, 3), inferred, n)
        for env in range(2):
            at = [inferred[env], train[nearest[env][0]], train[nearest[env][1]]]
            expected = torch.cat([e.expand(share, 2) for e, share in zip(at, shares)])
            torch.testing.assert_close(candidates[env], expected, rtol=0, atol=0)
    model.config = replace(config, act_nearest=7)  # more than the model holds: all five
    candidates = tiMe.ZeroShotAgent(model, n_envs=2).propose(torch.zeros(2, 3), inferred, 12)
    assert {tuple(c) for c in candidates[0, 2:].tolist()} == {tuple(e) for e in train.tolist()}
    with pytest.raises(ValueError, match="act_nearest 2, but the model holds no train MDPs' embeddings"):
        tiMe.ZeroShotAgent(tiMe.TiMe(3, 2, 1.0, config, bcq_heads=True, latent_dim=4), n_envs=1)
    with pytest.raises(ValueError, match="act_nearest"):
        replace(config, act_nearest=12)


def test_act_nearest_after_proposes_at_the_inferred_embedding_alone_until_the_episode_has_that_many_transitions():
    config = replace(SMALL, embedding_dim=2, act_candidates=3, act_nearest=2, act_nearest_after=2, phi=0.0)
    model = tiMe.TiMe(3, 2, 1.0, config, bcq_heads=True, latent_dim=4, train_mdps=3)
    model.train_embeddings.copy_(torch.tensor([[0.5, 0.0], [0.0, 0.5], [0.9, 0.9]]))
    model.generate = lambda obs, z, embedding: embedding.clone()  # a candidate says where it was proposed
    agent = tiMe.ZeroShotAgent(model, n_envs=2)
    inferred = torch.tensor([[0.4, 0.0], [0.0, 0.4]])
    own = inferred[:, None].expand(-1, 3, -1)
    at_nearest = torch.tensor([[[0.4, 0.0], [0.5, 0.0], [0.0, 0.5]], [[0.0, 0.4], [0.0, 0.5], [0.5, 0.0]]])
    transition = [np.zeros((2, 3)), np.zeros((2, 2)), np.zeros(2), np.zeros((2, 3))]
    for step, expected in enumerate((own, own, at_nearest)):
        torch.testing.assert_close(agent.propose(torch.zeros(2, 3), inferred, 3), expected, rtol=0, atol=0)
        agent.observe(*transition, np.array([False, step == 2]))  # env 1's episode ends after three steps
    proposed = agent.propose(torch.zeros(2, 3), inferred, 3)
    torch.testing.assert_close(proposed, torch.stack([at_nearest[0], own[1]]), rtol=0, atol=0)
    with pytest.raises(ValueError, match="act_nearest_after"):
        replace(config, act_nearest_after=-1)


def test_the_distilled_model_keeps_each_train_mdp_s_mean_embedding(tmp_path):
    batches = random_batches(3, 300, 3, 2)
    for k, batch in enumerate(batches):
        batch["rewards"] = batch["rewards"] + 3 * k  # MDPs that f tells apart
    teacher_agent = bcq.BCQ(3, 3, 2, 1.0, replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    model = tiMe.train(batches, teachers, 1.0, replace(SMALL, updates=20, batch_per_task=16), seed=0)
    with torch.no_grad():  # f of every transition of each MDP, averaged
        means = torch.stack([model.embed(torch.as_tensor(np.concatenate(
            [b["obs"], b["actions"], b["rewards"][:, None], b["next_obs"]], 1), dtype=torch.float32)[:, None]).mean(0)
            for b in batches])
    apart = torch.cdist(means, means)[~torch.eye(3, dtype=torch.bool)].min()
    assert model.train_embeddings.shape == (3, 8)
    assert (model.train_embeddings - means).norm(dim=1).max() < 0.2 * apart  # 512 contexts drawn, not all 300
    tiMe.save_model(model, tmp_path / "m.safetensors")
    torch.testing.assert_close(tiMe.load_model(tmp_path / "m.safetensors").train_embeddings, model.train_embeddings)


def test_model_file_roundtrip_and_damaged_file(tmp_path):
    model = tiMe.TiMe(3, 2, 1.0, SMALL, bcq_heads=True, latent_dim=4, train_mdps=3)
    model.train_embeddings.normal_()
    tiMe.save_model(model, tmp_path / "m.safetensors")
    loaded = tiMe.load_model(tmp_path / "m.safetensors")
    obs, actions, embedding = torch.randn(5, 3), torch.rand(5, 2), torch.randn(5, 8)
    torch.testing.assert_close(loaded.q(obs, actions, embedding), model.q(obs, actions, embedding))
    torch.testing.assert_close(loaded.train_embeddings, model.train_embeddings)
    # a file from before the model kept its train MDPs' embeddings: none in its tensors or its metadata
    with safe_open(str(tmp_path / "m.safetensors"), framework="pt") as f:
        info = json.loads(f.metadata()["time"])
    del info["train_mdps"]
    tensors = {name: t for name, t in load_file(str(tmp_path / "m.safetensors")).items() if name != "train_embeddings"}
    save_file(tensors, str(tmp_path / "old.safetensors"), metadata={"time": json.dumps(info)})
    old = tiMe.load_model(tmp_path / "old.safetensors")
    assert old.train_embeddings is None and old.train_mdps == 0
    torch.testing.assert_close(old.q(obs, actions, embedding), model.q(obs, actions, embedding))
    data = (tmp_path / "m.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[:-50])
    try:
        tiMe.load_model(tmp_path / "cut.safetensors")
    except ValueError as e:
        assert "not a readable" in str(e)
    else:
        raise AssertionError("a truncated file was accepted")


def test_precomputed_teacher_values_equal_the_ones_computed_on_the_fly():
    batches = random_batches(3, 500, 5, 2)
    teacher_agent = bcq.BCQ(3, 5, 2, 1.0, replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    batch = tiMe.ContextSampler(batches, teachers=teachers).sample(64, 2)
    with torch.no_grad():
        on_the_fly = teachers.q(batch["obs"], batch["actions"])
    assert batch["teacher_q"].shape == on_the_fly.shape == (3, 64, 1)
    torch.testing.assert_close(batch["teacher_q"], on_the_fly)
    # the transition's parts come out of the (s, a, r, s') layout where the buffers had them
    row = np.flatnonzero(np.all(np.isclose(batches[1]["obs"], batch["obs"][1, 0].numpy()), 1))[0]
    np.testing.assert_allclose(batch["next_obs"][1, 0].numpy(), batches[1]["next_obs"][row], rtol=1e-6)
    np.testing.assert_allclose(batch["rewards"][1, 0, 0].item(), batches[1]["rewards"][row], rtol=1e-6)


def test_empty_context_fraction_empties_that_share_of_the_training_contexts():
    torch.manual_seed(0)
    c, n = 4, 40_000
    batch = {"context": torch.zeros(1, n, c, 3)}
    sizes = lambda **change: tiMe.context_mask(replace(SMALL, **change), batch).sum(1)  # noqa: E731
    assert (sizes() == c).all()
    emptied = sizes(empty_context_fraction=0.1)
    assert set(emptied.tolist()) == {0.0, float(c)}  # a context is kept whole or emptied whole
    assert (emptied == 0).float().mean().item() == pytest.approx(0.1, abs=0.01)


def test_acting_settings_leave_the_distillation_unchanged():
    """The ranking loss draws its own number of the teachers' candidates: how many proposals tiMe
    ranks when it acts (a setting chosen after distilling) must not change what it learns."""
    batches = random_batches(2, 200, 3, 2)
    teacher_agent = bcq.BCQ(2, 3, 2, 1.0, replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    config = replace(SMALL, updates=30, batch_per_task=16, ranking_loss=True, ranking_candidates=4,
                     generator_width=32, perturbation_width=32)
    weights = lambda **change: tiMe.train(batches, teachers, 1.0, replace(config, **change), seed=0).state_dict()  # noqa: E731
    ten, hundred, more_ranked = weights(act_candidates=10), weights(act_candidates=100), weights(ranking_candidates=8)
    for name in ten:
        torch.testing.assert_close(ten[name], hundred[name], rtol=0, atol=0)
    assert any(not torch.equal(ten[name], more_ranked[name]) for name in ten if name.startswith("super_q"))
    with pytest.raises(ValueError, match="ranking_candidates"):
        replace(config, ranking_candidates=1)


def test_loss_terms_are_scaled_to_the_super_q_loss_s_magnitude():
    factors = tiMe.scale_to_q_loss(torch.tensor([2.0, 4.0, 0.5, 0.0]))  # (super-Q loss, three other terms)
    assert factors.tolist() == [1.0, 0.5, 4.0, 2.0 / 1e-8]


def test_a_resumed_distillation_equals_an_uninterrupted_one():
    batches = random_batches(2, 200, 3, 2)
    teacher_agent = bcq.BCQ(2, 3, 2, 1.0, replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    config = replace(SMALL, updates=40, batch_per_task=16, generator_width=32, perturbation_width=32,
                     cosine_decay=True)
    states = {}
    whole = tiMe.train(batches, teachers, 1.0, config, seed=3, progress_every=10,
                       checkpoint=lambda update, state: states.setdefault(update, state()))
    torch.manual_seed(123)  # the resumed training must not depend on the random state it starts in
    resumed = tiMe.train(batches, teachers, 1.0, config, seed=3, progress_every=10, resume=states[20])
    for name, value in whole.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[name]), name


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
                       "--max-action", "2", "--out", "m.safetensors", "--env-id", "Pendulum-v1", "--episodes", "2")
    assert result.returncode == 0 and (tmp_path / "m.safetensors").exists(), result.stderr
    returns = result.stdout.split("zero-shot return per MDP: [")[1].split("]")[0].split()
    assert len(returns) == 1 and -2000 < float(returns[0]) < 0  # a Pendulum return: 200 steps of costs in [-16.3, 0]
