"""context_bcq, the direct alternative to tiMe's distillation: it reads the MDP from its context,
resumes exactly, and saves and loads."""

from dataclasses import replace

import numpy as np
import pytest
import torch

import bcq
import tiMe
from bmrl import context_bcq

GOALS = (-0.5, 0.5)
SMALL = replace(tiMe.TiMeConfig(), batch_per_task=64, embedding_dim=8, encoder_width=64, state_action_width=64,
                state_action_dim=32, model_width=32, q_width=64, generator_width=64, perturbation_width=64,
                context_size=8, act_candidates=20)


def bandit(goal: float, n: int, seed: int) -> dict[str, np.ndarray]:
    """One-step MDPs (every step ends the episode) whose reward peaks at the action ``goal``, with
    uniformly random actions: only the context's rewards tell the two MDPs apart."""
    rng = np.random.default_rng(seed)
    obs, actions = rng.normal(0, 0.1, (n, 1)), rng.uniform(-1, 1, (n, 1))
    return {"obs": obs, "actions": actions, "rewards": -4 * (actions[:, 0] - goal) ** 2, "next_obs": obs,
            "terminations": np.ones(n), "truncations": np.zeros(n)}


@pytest.mark.slow
def test_it_acts_toward_each_mdp_s_goal_from_its_context():
    batches = [bandit(goal, 500, k) for k, goal in enumerate(GOALS)]
    model = context_bcq.train(batches, 1.0, replace(SMALL, updates=600), replace(bcq.BCQConfig(), lr=1e-3), seed=0)
    mean_action = []
    for k, goal in enumerate(GOALS):
        agent = tiMe.ZeroShotAgent(model, 1, seed=0)
        seen = bandit(goal, 8, 100 + k)
        for i in range(8):
            agent.observe(seen["obs"][i:i + 1], seen["actions"][i:i + 1], seen["rewards"][i:i + 1],
                          seen["next_obs"][i:i + 1], np.array([False]))
        mean_action.append(np.mean([agent.act(np.zeros((1, 1)))[0, 0] for _ in range(20)]))
    assert mean_action[0] < -0.15 and mean_action[1] > 0.15, mean_action  # one policy ignoring M acts alike


def test_a_resumed_training_equals_an_uninterrupted_one(tmp_path):
    batches = [bandit(goal, 60, k) for k, goal in enumerate(GOALS)]
    config, bcq_config = replace(SMALL, updates=12, batch_per_task=8, context_size=3), bcq.BCQConfig()
    whole = context_bcq.train(batches, 1.0, config, bcq_config, seed=3)
    kept = {}

    def checkpoint(update, state):
        if update == 6:
            kept["state"] = state()

    context_bcq.train(batches, 1.0, replace(config, updates=6), bcq_config, seed=3, progress_every=6,
                      checkpoint=checkpoint)
    resumed = context_bcq.train(batches, 1.0, config, bcq_config, seed=3, resume=kept["state"])
    for name, value in whole.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[name], value, rtol=0, atol=0, msg=name)
    # each train MDP's embedding, which acting with act_nearest proposes at, as tiMe's
    assert whole.train_embeddings.shape == (2, 8) and (whole.train_embeddings[0] != whole.train_embeddings[1]).all()
    path = tmp_path / "context_bcq.safetensors"
    context_bcq.save_model(whole, path)
    loaded = context_bcq.load_model(path)
    assert all(torch.equal(loaded.state_dict()[name], value) for name, value in whole.state_dict().items())
    path.write_bytes(b"not safetensors")
    with pytest.raises(ValueError, match="not a readable context_bcq weights file"):
        context_bcq.load_model(path)
