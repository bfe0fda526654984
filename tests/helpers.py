"""Data makers shared by the test files."""

import numpy as np
import torch

import envs

KEYS = ("obs", "actions", "rewards", "next_obs", "terminations", "truncations")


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


def assert_close_to_plain(fast: torch.nn.Module, plain: torch.nn.Module, start: dict[str, torch.Tensor]) -> None:
    """After the same updates from the same ``start`` weights, each weight of ``fast`` lands within a
    quarter of how far ``plain``'s moved, yet the two are not identical (``fast`` did run differently)."""
    for name, value in plain.state_dict().items():
        moved = (value - start[name]).norm()
        if moved > 0:
            assert (fast.state_dict()[name] - value).norm() < 0.25 * moved, name
    assert not torch.equal(fast.state_dict()["critic.net.0.weight"], plain.state_dict()["critic.net.0.weight"])
