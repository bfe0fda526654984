"""The core formulas, each against an independent computation rather than against the same code:
tiMe's loss targets, the training context, BCQ's critic target and SAC's squashed log-probability."""

import copy
from dataclasses import replace

import numpy as np
import torch
from helpers import random_batches

import bcq
import sac
import tiMe
from bmrl.batched import select_agents

K, OBS, ACT = 3, 3, 2
SMALL_BCQ = replace(bcq.BCQConfig(), hidden1=32, hidden2=32, vae_hidden=32, target_candidates=4, phi=0.5)
SMALL_TIME = replace(tiMe.TiMeConfig(), embedding_dim=8, encoder_width=32, state_action_width=32, state_action_dim=16,
                     model_width=16, q_width=32, generator_width=32, perturbation_width=32, context_size=4,
                     ranking_loss=True, ranking_candidates=5, empty_context_fraction=0.0, phi=0.5)


def distillation_setup():
    """K BCQ teachers with random weights (so each MDP's differ), a model with standardisation that is
    not the identity, and a minibatch from the sampler."""
    torch.manual_seed(0)
    teachers = tiMe.Teachers(bcq.BCQ(K, OBS, ACT, 1.0, SMALL_BCQ).requires_grad_(False))
    batches = random_batches(K, 50, OBS, ACT)
    sampler = tiMe.ContextSampler(batches, teachers=teachers)
    model = tiMe.TiMe(OBS, ACT, 1.0, SMALL_TIME, bcq_heads=True, latent_dim=2 * ACT)
    stats = sampler.sample(40, 1)
    model.fit_normalization(torch.cat([stats[k] for k in ("obs", "actions", "rewards", "next_obs")], -1).flatten(0, 1),
                            stats["teacher_q"].flatten())
    return model, teachers, sampler.sample(6, SMALL_TIME.context_size)


def test_each_loss_term_targets_the_sample_s_own_teacher():
    model, teachers, batch = distillation_setup()
    b, n = batch["obs"].shape[1], SMALL_TIME.ranking_candidates
    torch.manual_seed(1)
    terms = tiMe.loss_terms(model, teachers, batch)
    # the same draws, in loss_terms' order: the context mask, the ranking's candidates' latents, G's latents
    torch.manual_seed(1)
    torch.rand(K * b, 1)
    ranking_z = bcq.sample_latent((K, b * n, 2 * ACT), "cpu")
    z = bcq.sample_latent((K, b, 2 * ACT), "cpu")
    expected = {name: [] for name in terms}
    with torch.no_grad():
        for j in range(K):  # teacher j alone, on MDP j's samples
            lone = tiMe.Teachers(select_agents(teachers.agent, [j]))
            obs, actions = batch["obs"][j:j + 1], batch["actions"][j:j + 1]
            embedding = model.embed(batch["context"][j])  # [b, embedding]: every context entry is seen
            target = (lone.q(obs, actions)[0] - model.q_mean) / model.q_std
            expected["q"].append((model.q_normalized(obs[0], actions[0], embedding) - target).pow(2).squeeze(-1))
            g_j = lone.generate(obs, z[j:j + 1])[0]
            expected["generator"].append((model.generate(obs[0], z[j], embedding) - g_j).pow(2).sum(-1))
            xi_j = lone.perturbation(obs, g_j[None])[0]  # xi's target at a = G_j(s, z), the same z as G_S's
            expected["perturbation"].append((model.perturbation(obs[0], g_j, embedding) - xi_j).pow(2).sum(-1))
            repeated = obs.repeat_interleave(n, dim=1)
            proposed = lone.generate(repeated, ranking_z[j:j + 1])
            candidates = (proposed + lone.perturbation(repeated, proposed)).clamp(-1, 1)
            teacher_values = lone.q(repeated, candidates).view(b, n) / model.q_std
            student = model.q_normalized(repeated[0], candidates[0], embedding.repeat_interleave(n, 0)).view(b, n)
            gaps = lambda v: v - v.mean(1, keepdim=True)  # noqa: E731
            expected["q_ranking"].append((gaps(student) - gaps(teacher_values)).pow(2).mean(1))
            predicted_next, predicted_reward = model.predict_normalized(obs[0], actions[0], embedding)
            next_std = (batch["next_obs"][j] - model.transition_mean[-OBS:]) / model.transition_std[-OBS:]
            expected["next_obs"].append((predicted_next - next_std).pow(2).sum(-1))
            reward_std = (batch["rewards"][j] - model.transition_mean[OBS + ACT]) / model.transition_std[OBS + ACT]
            expected["reward"].append((predicted_reward - reward_std).pow(2).squeeze(-1))
    assert set(terms) == {"q", "next_obs", "reward", "q_ranking", "generator", "perturbation"}
    for name, value in terms.items():
        torch.testing.assert_close(value.detach(), torch.cat(expected[name]).mean(), rtol=1e-5, atol=1e-8, msg=name)


def test_a_training_context_never_holds_its_own_transition_and_reaches_every_other():
    batches = random_batches(2, 5, OBS, ACT)
    sampler = tiMe.ContextSampler(batches)
    torch.manual_seed(0)
    seen = {(k, i): set() for k in range(2) for i in range(5)}
    for _ in range(200):
        batch = sampler.sample(8, 3)
        transition = torch.cat([batch[part] for part in ("obs", "actions", "rewards", "next_obs")], -1)
        for k in range(2):
            for s in range(8):
                i = int((sampler.transitions[k, :5] == transition[k, s]).all(-1).nonzero())
                others = [int((sampler.transitions[k, :5] == c).all(-1).nonzero()) for c in batch["context"][k, s]]
                seen[k, i].update(others)
    for (k, i), others in seen.items():
        assert others == set(range(5)) - {i}, (k, i)


def test_the_distillation_standardises_with_its_own_train_batches():
    torch.manual_seed(0)
    teachers = tiMe.Teachers(bcq.BCQ(K, OBS, ACT, 1.0, SMALL_BCQ).requires_grad_(False))
    batches = random_batches(K, 400, OBS, ACT)
    for i, b in enumerate(batches):  # far from zero mean and unit spread, and different per MDP
        b["obs"] = 5.0 + 3.0 * b["obs"] + i
    model = tiMe.train(batches, teachers, 1.0, replace(SMALL_TIME, updates=1), seed=0)
    obs = np.concatenate([b["obs"] for b in batches])
    np.testing.assert_allclose(model.transition_mean[:OBS].numpy(), obs.mean(0), atol=0.25)
    np.testing.assert_allclose(model.transition_std[:OBS].numpy(), obs.std(0), rtol=0.1)


def test_bcq_critic_loss_is_the_soft_clipped_double_q_target_in_closed_form():
    torch.manual_seed(0)
    config = replace(SMALL_BCQ, lmbda=0.6, gamma=0.9)
    agent = bcq.BCQ(2, OBS, ACT, 1.0, config)
    batches = random_batches(2, 30, OBS, ACT)
    batch = bcq.BatchSampler(batches).sample(5, config, 2 * ACT)
    before = copy.deepcopy(agent)
    q_loss = agent.update(batch)["q_loss"]
    n = config.target_candidates
    expected = torch.zeros(2)
    with torch.no_grad():
        for k in range(2):
            lone_before, lone_after = select_agents(before, [k]), select_agents(agent, [k])
            for i in range(5):
                s2 = batch["next_obs"][k, i].expand(n, -1)[None]
                # the critic's step follows the VAE's, so the proposals come from the updated generator
                proposals = lone_after.generator.decode(s2, batch["noise_next"][k, i * n:(i + 1) * n][None])
                actions = (proposals + lone_before.perturbation_target(s2, proposals)).clamp(-1, 1)
                q1, q2 = lone_before.critic_target(s2, actions)[:, 0, :, 0]
                value = (config.lmbda * torch.minimum(q1, q2) + (1 - config.lmbda) * torch.maximum(q1, q2)).max()
                y = batch["rewards"][k, i, 0] + config.gamma * (1 - batch["terminations"][k, i, 0]) * value
                q1_now, q2_now = lone_before.critic(batch["obs"][k, i][None, None], batch["actions"][k, i][None, None])
                expected[k] += ((q1_now - y) ** 2 + (q2_now - y) ** 2).squeeze() / 5
    assert batch["terminations"].sum() > 0  # both kinds of step are in the minibatch
    torch.testing.assert_close(q_loss, expected)


def test_sac_log_probability_is_the_tanh_squashed_gaussian_density():
    torch.manual_seed(0)
    low, high = np.array([-2.0, -1.0]), np.array([2.0, 2.0])  # scales 2 and 1.5
    actor = sac.Actor(1, OBS, ACT, 16, low, high)
    obs, noise = torch.randn(1, 7, OBS), torch.randn(1, 7, ACT)
    actions, log_prob = actor.sample(obs, noise)
    mean, log_std = actor(obs)
    dist = torch.distributions
    density = dist.TransformedDistribution(dist.Normal(mean, log_std.exp()), [
        dist.TanhTransform(), dist.AffineTransform(actor.action_bias, actor.action_scale)])
    torch.testing.assert_close(log_prob, density.log_prob(actions).sum(-1, keepdim=True), rtol=1e-3, atol=1e-3)
    assert (actions >= torch.as_tensor(low)).all() and (actions <= torch.as_tensor(high)).all()
