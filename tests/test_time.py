import json
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn as nn
from helpers import random_batches, random_walks, run_alone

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


def test_window_contexts_are_the_episode_s_transitions_just_before_as_at_test():
    """With window contexts, a context holds what a test episode's context would hold at that step:
    the transitions just before the sampled one in its own episode, newest first, and none at an
    episode's first step. Here the observation is the transition's index in its batch and episodes
    end at index 3 (a termination) and 7 (a truncation)."""
    n = 12
    terminations, truncations = np.zeros(n), np.zeros(n)
    terminations[3], truncations[7] = 1, 1
    batch = {"obs": np.arange(n, dtype=float)[:, None], "actions": np.zeros((n, 1)), "rewards": np.zeros(n),
             "next_obs": np.arange(1, n + 1, dtype=float)[:, None], "terminations": terminations,
             "truncations": truncations}
    torch.manual_seed(0)
    sample = tiMe.ContextSampler([batch]).sample(200, 3, window_fraction=1.0)
    for i, context, mask in zip(sample["obs"][0, :, 0].long().tolist(), sample["context"][0, :, :, 0],
                                sample["context_mask"][0]):
        step = i % 4  # episodes start at 0, 4 and 8
        assert mask.tolist() == [1.0] * min(step, 3) + [0.0] * (3 - min(step, 3))
        assert context[: min(step, 3)].tolist() == [float(i - 1 - back) for back in range(min(step, 3))]
    assert set(sample["obs"][0, :, 0].long().tolist()) == set(range(n))
    # an episode's first transition has the empty context, whose embedding is zero
    model = tiMe.TiMe(1, 1, 1.0, SMALL, bcq_heads=False)
    first = sample["obs"][0, :, 0] % 4 == 0
    embedding = model.embed(sample["context"][0, first], sample["context_mask"][0, first])
    assert first.any() and torch.count_nonzero(embedding) == 0


def test_training_contexts_come_in_the_sizes_a_test_episode_meets():
    """empty_context_fraction empties that share of the contexts, varied_context_size keeps the
    first 1 to C entries of each, as many of every size, and a window's missing entries stay out."""
    torch.manual_seed(0)
    c, n = 4, 40_000
    batch = {"context": torch.zeros(1, n, c, 3)}
    sizes = lambda **change: tiMe.context_mask(replace(SMALL, **change), batch).sum(1)  # noqa: E731
    assert (sizes() == c).all()
    assert (sizes(empty_context_fraction=0.1) == 0).float().mean().item() == pytest.approx(0.1, abs=0.01)
    counts = torch.bincount(sizes(varied_context_size=True).long(), minlength=c + 1) / n
    assert counts[0] == 0 and counts[1:].tolist() == pytest.approx([1 / c] * c, abs=0.01)
    mask = tiMe.context_mask(replace(SMALL, varied_context_size=True), batch)
    assert (mask[:, 1:] <= mask[:, :-1]).all()  # the newest entries first, as a test context holds them
    window = torch.ones(1, n, c)
    window[0, : n // 2, 2:] = 0  # the first half's episodes began two steps ago
    batch["context_mask"] = window
    assert (sizes()[: n // 2] == 2).all() and (sizes()[n // 2:] == c).all()
    # with half the contexts drawn as windows, the others are drawn anywhere and full
    episode = {"obs": np.zeros((100, 1)), "actions": np.zeros((100, 1)), "rewards": np.zeros(100),
               "next_obs": np.zeros((100, 1)), "terminations": np.zeros(100), "truncations": np.zeros(100)}
    episode["truncations"][[49, 99]] = 1
    half = tiMe.ContextSampler([episode]).sample(n // 10, c, window_fraction=0.5)["context_mask"]
    # a window lacks entries at the first c steps of each 50-step episode
    assert (half.sum(-1) < c).float().mean().item() == pytest.approx(0.5 * c / 50, abs=0.01)
    with pytest.raises(ValueError, match="window_context_fraction"):
        replace(SMALL, window_context_fraction=1.5)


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


def test_loss_terms_are_scaled_to_the_super_q_loss_by_each_minibatch_or_by_running_means():
    terms = [torch.tensor([2.0, 4.0]), torch.tensor([1.0, 0.5])]  # (super-Q loss, generator loss)
    each = tiMe.LossScales(2, 0.0)
    assert [each(t)[1].item() for t in terms] == [0.5, 2.0]
    running = tiMe.LossScales(2, 0.5)
    assert running(terms[0])[1].item() == 0.5  # bias-corrected: the first minibatch's own ratio
    second = running(terms[1])  # magnitudes (0.25 * 2 + 0.5 * 1, 0.25 * 4 + 0.5 * 0.5) / (1 - 0.5²)
    assert second[1].item() == pytest.approx(1.0 / 1.25) and second[0].item() == 1.0
    with pytest.raises(ValueError, match="loss_scale_momentum"):
        replace(SMALL, loss_scale_momentum=1.0)


def test_a_distillation_resumed_with_running_loss_scales_equals_an_uninterrupted_one():
    batches = random_batches(2, 200, 3, 2)
    teacher_agent = bcq.BCQ(2, 3, 2, 1.0, replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    config = replace(SMALL, updates=40, batch_per_task=16, generator_width=32, perturbation_width=32,
                     loss_scale_momentum=0.9, cosine_decay=True)
    states = {}
    whole = tiMe.train(batches, teachers, 1.0, config, seed=3, progress_every=10,
                       checkpoint=lambda update, state: states.setdefault(update, state()))
    assert "loss_scales.magnitudes" in states[20][0]
    torch.manual_seed(123)  # the resumed training must not depend on the random state it starts in
    resumed = tiMe.train(batches, teachers, 1.0, config, seed=3, progress_every=10, resume=states[20])
    for name, value in whole.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[name]), name
    per_minibatch = tiMe.train(batches, teachers, 1.0, replace(config, loss_scale_momentum=0.0), seed=3)
    assert not torch.equal(per_minibatch.state_dict()["super_generator.0.weight"],
                           whole.state_dict()["super_generator.0.weight"])


def test_holdout_split_is_disjoint_complete_and_never_empty():
    """Held out: a share, at least one transition, never the last two; a batch with none to spare
    is measured on the transitions it learns from rather than on nothing."""
    batches = random_batches(2, 100, 3, 1)
    train, held_out = tiMe.split_holdout(batches, 0.05, seed=0)
    for whole, kept, held in zip(batches, train, held_out):
        assert len(held["rewards"]) == 5 and len(kept["rewards"]) == 95
        joined = np.sort(np.concatenate([kept["rewards"], held["rewards"]]))
        np.testing.assert_array_equal(joined, np.sort(whole["rewards"]))
    tiny = tiMe.split_holdout(random_batches(1, 3, 3, 1), 0.01, seed=0)
    assert len(tiny[1][0]["rewards"]) == 1 and len(tiny[0][0]["rewards"]) == 2
    pair = random_batches(1, 2, 3, 1)
    for fraction in (0.0, 0.5):
        train, measured = tiMe.split_holdout(pair, fraction, seed=0)
        np.testing.assert_array_equal(train[0]["rewards"], pair[0]["rewards"])
        np.testing.assert_array_equal(measured[0]["rewards"], pair[0]["rewards"])


def test_fidelity_sees_a_generator_conditioned_on_the_mdp():
    """Teachers that differ only by task (three random BCQ members) on the toy's random walks, whose
    rewards give the goal away: G_S must match its own teacher far better than the task-averaged one,
    keep the spread of its proposals over z, and the embedding must carry the task. An untrained
    G_S lies further from its teacher than the teachers lie from their average."""
    goals = [0.0, np.pi / 2, np.pi]
    batches = [random_walks(g, 40, seed=0) for g in goals]
    teacher_agent = bcq.BCQ(3, 2, 2, 1.0, replace(bcq.BCQConfig(), hidden1=32, hidden2=32, vae_hidden=32))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    train, held_out = tiMe.split_holdout(batches, 0.1, seed=0)
    config = replace(SMALL, updates=1500, batch_per_task=64, generator_layers=2, generator_width=64,
                     perturbation_layers=2, perturbation_width=64, embedding_dim=8)
    model = tiMe.train(train, teachers, 1.0, config, seed=0)
    kept = tiMe.fidelity(model, teachers, held_out, train, goals, seed=0)
    mean = kept["mean"]
    print(json.dumps(mean, indent=1), kept["probe"]["r2_buffer"])
    assert mean["generator_error"] < 0.3 * mean["generator_teacher_to_average"]
    assert mean["generator_error_to_average"] > 0.5 * mean["generator_teacher_to_average"]
    assert kept["probe"]["r2_buffer"] > 0.3  # one random-walk step near the start says little of the goal
    assert len(kept["per_task"]) == 3 and kept["held_out_transitions"] == [120, 120, 120]
    untrained = tiMe.TiMe(2, 2, 1.0, model.config, bcq_heads=True, latent_dim=model.latent_dim)
    untrained.load_state_dict({**untrained.state_dict(), **{k: v for k, v in model.state_dict().items()
                                                            if "mean" in k or "std" in k}})
    baseline = tiMe.fidelity(untrained, teachers, held_out, train, goals, seed=0)["mean"]
    assert baseline["generator_error"] > mean["generator_teacher_to_average"]
    # G_S keeps its teachers' spread over the latent z, and one blind to z proposes a single action
    assert 0.5 * mean["generator_teacher_spread"] < mean["generator_spread"] < 2 * mean["generator_teacher_spread"]
    with torch.no_grad():
        model.super_generator[0].weight[:, 2:2 + model.latent_dim] = 0  # its inputs are (s, z, M)
    blind = tiMe.fidelity(model, teachers, held_out, train, goals, seed=0)["mean"]
    assert blind["generator_spread"] < 1e-10 < mean["generator_teacher_spread"] == blind["generator_teacher_spread"]


def test_state_noise_fits_the_proposers_beyond_the_data_s_states():
    """Teachers can be asked anywhere: with state_noise, G_S also matches them at states wider than
    the data's (here 3 times its spread), where a G_S fitted at the data's states alone guesses."""
    torch.manual_seed(0)
    batches = random_batches(2, 400, 3, 2)
    teacher_agent = bcq.BCQ(2, 3, 2, 1.0, replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    config = replace(SMALL, updates=1200, batch_per_task=64, generator_layers=2, generator_width=64,
                     perturbation_layers=2, perturbation_width=64)
    rng = np.random.default_rng(1)
    wider = [{**b, "obs": 3.0 * rng.normal(size=b["obs"].shape)} for b in batches]
    error = lambda noise: tiMe.fidelity(tiMe.train(batches, teachers, 1.0, replace(config, state_noise=noise)),  # noqa: E731
                                        teachers, wider, batches, [0.0, 1.0])["mean"]["generator_error"]
    exact, noisy = error(0.0), error(1.0)
    print(exact, noisy)
    assert noisy < 0.6 * exact
    with pytest.raises(ValueError, match="state_noise"):
        replace(config, state_noise=-0.1)


def test_distance_to_data_counts_in_the_data_s_standard_deviations():
    model = tiMe.TiMe(3, 1, 1.0, SMALL, bcq_heads=False)
    model.transition_std[model.layout["obs"]] = torch.tensor([2.0, 2.0, 4.0])
    data = 100.0 * np.arange(50)[:, None] * np.ones(3)  # states far apart: each one's nearest is itself
    assert tiMe.distance_to_data(model, data[:5], data) == pytest.approx(0.0, abs=1e-5)
    # one standard deviation off in every dimension
    assert tiMe.distance_to_data(model, data[:5] + [2.0, -2.0, 4.0], data) == pytest.approx(1.0, rel=1e-5)


def test_part_swap_agent_ranks_each_env_with_its_own_teacher():
    teacher_agent = bcq.BCQ(3, 2, 2, 1.0, replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    model = tiMe.TiMe(2, 2, 1.0, SMALL, bcq_heads=True, latent_dim=teacher_agent.generator.latent_dim)
    rows = [2, 0]  # env 0 is train MDP 2, env 1 is train MDP 0
    agent = tiMe.PartSwapAgent(model, teachers, rows, proposer="teacher", ranker="teacher",
                               embedding=torch.zeros(2, 8))
    obs = torch.randn(2, 2)
    candidates = agent.propose(obs, agent.embedding(), 10)
    values = agent.rank(obs, candidates, agent.embedding())
    for env, row in enumerate(rows):
        with torch.no_grad():
            own = teacher_agent.critic.q1(obs[env].expand(10, -1)[None].expand(3, -1, -1),
                                          candidates[env][None].expand(3, -1, -1))[row, :, 0]
        torch.testing.assert_close(values[env], own)
    assert agent.act(obs.numpy()).shape == (2, 2)
    with pytest.raises(ValueError):
        tiMe.PartSwapAgent(model, teachers, [0, 0])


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
