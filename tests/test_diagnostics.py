"""bmrl/diagnostics.py: what the distillation kept of its teachers, and the part-swap agent."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from helpers import random_batches, random_walks

import bcq
import tiMe
from bmrl.diagnostics import PartSwapAgent, distance_to_data, fidelity, split_holdout

SMALL = replace(tiMe.TiMeConfig(), embedding_dim=8, encoder_width=32, state_action_width=32,
                state_action_dim=16, model_width=16, q_width=64, batch_per_task=64, lr=1e-3)


def test_fidelity_sees_a_generator_conditioned_on_the_mdp():
    """Teachers that differ only by task (three random BCQ members) on the toy's random walks, whose
    rewards give the goal away: G_S must match its own teacher far better than the task-averaged one,
    keep the spread of its proposals over z, and the embedding must carry the task. An untrained
    G_S lies further from its teacher than the teachers lie from their average."""
    goals = [0.0, np.pi / 2, np.pi]
    batches = [random_walks(g, 40, seed=0) for g in goals]
    teacher_agent = bcq.BCQ(3, 2, 2, 1.0, replace(bcq.BCQConfig(), hidden1=32, hidden2=32, vae_hidden=32))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    train, held_out = split_holdout(batches, 0.1, seed=0)
    config = replace(SMALL, updates=1500, batch_per_task=64, generator_layers=2, generator_width=64,
                     perturbation_layers=2, perturbation_width=64, embedding_dim=8)
    model = tiMe.train(train, teachers, 1.0, config, seed=0)
    kept = fidelity(model, teachers, held_out, train, goals, seed=0)
    mean = kept["mean"]
    print(json.dumps(mean, indent=1), kept["probe"]["r2_buffer"])
    assert mean["generator_error"] < 0.3 * mean["generator_teacher_to_average"]
    assert mean["generator_error_to_average"] > 0.5 * mean["generator_teacher_to_average"]
    assert kept["probe"]["r2_buffer"] > 0.3  # one random-walk step near the start says little of the goal
    assert len(kept["per_task"]) == 3 and kept["held_out_transitions"] == [120, 120, 120]
    untrained = tiMe.TiMe(2, 2, 1.0, model.config, bcq_heads=True, latent_dim=model.latent_dim)
    untrained.load_state_dict({**untrained.state_dict(), **{k: v for k, v in model.state_dict().items()
                                                            if "mean" in k or "std" in k}})
    baseline = fidelity(untrained, teachers, held_out, train, goals, seed=0)["mean"]
    assert baseline["generator_error"] > mean["generator_teacher_to_average"]
    # G_S keeps its teachers' spread over the latent z, and one blind to z proposes a single action
    assert 0.5 * mean["generator_teacher_spread"] < mean["generator_spread"] < 2 * mean["generator_teacher_spread"]
    with torch.no_grad():
        model.super_generator[0].weight[:, 2:2 + model.latent_dim] = 0  # its inputs are (s, z, M)
    blind = fidelity(model, teachers, held_out, train, goals, seed=0)["mean"]
    assert blind["generator_spread"] < 1e-10 < mean["generator_teacher_spread"] == blind["generator_teacher_spread"]



def test_distance_to_data_counts_in_the_data_s_standard_deviations():
    model = tiMe.TiMe(3, 1, 1.0, SMALL, bcq_heads=False)
    model.transition_std[model.layout["obs"]] = torch.tensor([2.0, 2.0, 4.0])
    data = 100.0 * np.arange(50)[:, None] * np.ones(3)  # states far apart: each one's nearest is itself
    assert distance_to_data(model, data[:5], data) == pytest.approx(0.0, abs=1e-5)
    # one standard deviation off in every dimension
    assert distance_to_data(model, data[:5] + [2.0, -2.0, 4.0], data) == pytest.approx(1.0, rel=1e-5)



def test_part_swap_agent_ranks_each_env_with_its_own_teacher():
    teacher_agent = bcq.BCQ(3, 2, 2, 1.0, replace(bcq.BCQConfig(), hidden1=16, hidden2=16, vae_hidden=16))
    teachers = tiMe.Teachers(teacher_agent.requires_grad_(False))
    model = tiMe.TiMe(2, 2, 1.0, SMALL, bcq_heads=True, latent_dim=teacher_agent.generator.latent_dim)
    rows = [2, 0]  # env 0 is train MDP 2, env 1 is train MDP 0
    agent = PartSwapAgent(model, teachers, rows, proposer="teacher", ranker="teacher",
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
        PartSwapAgent(model, teachers, [0, 0])


def test_holdout_split_is_disjoint_complete_and_never_empty():
    """Held out: a share, at least one transition, never the last two; a batch with none to spare
    is measured on the transitions it learns from rather than on nothing."""
    batches = random_batches(2, 100, 3, 1)
    train, held_out = split_holdout(batches, 0.05, seed=0)
    for whole, kept, held in zip(batches, train, held_out):
        assert len(held["rewards"]) == 5 and len(kept["rewards"]) == 95
        joined = np.sort(np.concatenate([kept["rewards"], held["rewards"]]))
        np.testing.assert_array_equal(joined, np.sort(whole["rewards"]))
    tiny = split_holdout(random_batches(1, 3, 3, 1), 0.01, seed=0)
    assert len(tiny[1][0]["rewards"]) == 1 and len(tiny[0][0]["rewards"]) == 2
    pair = random_batches(1, 2, 3, 1)
    for fraction in (0.0, 0.5):
        train, measured = split_holdout(pair, fraction, seed=0)
        np.testing.assert_array_equal(train[0]["rewards"], pair[0]["rewards"])
        np.testing.assert_array_equal(measured[0]["rewards"], pair[0]["rewards"])
