"""Proposition 1 of the paper, numerically: Q-learning on the merged batch of several MDPs
converges to the optimal Q of the empirical MDP (T^, R^) built from the batch's relative
frequencies, not to the optimal Q of any MDP in the family."""

import numpy as np

GAMMA = 0.9


def optimal_q(transition, reward, iterations=500):
    """Value iteration; transition [S, A, S'], reward [S, A, S']."""
    q = np.zeros(transition.shape[:2])
    for _ in range(iterations):
        q = (transition * (reward + GAMMA * q.max(1)[None, None, :])).sum(-1)
    return q


def test_q_learning_on_merged_batch_converges_to_the_empirical_mdp():
    rng = np.random.default_rng(0)
    n_states, n_actions = 3, 2
    # two MDPs of one family: the same dynamics, opposite rewards for action 1
    transition = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    rewards = [np.zeros((n_states, n_actions, n_states)) for _ in range(2)]
    rewards[0][:, 1, :], rewards[1][:, 1, :] = 1.0, -1.0
    rewards[0][:, 0, 2] = rewards[1][:, 0, 2] = 0.5
    batch = []
    for mdp, size in ((0, 3000), (1, 1000)):  # unequal amounts of data per MDP
        for _ in range(size):
            s, a = rng.integers(n_states), rng.integers(n_actions)
            s_next = rng.choice(n_states, p=transition[s, a])
            batch.append((s, a, s_next, rewards[mdp][s, a, s_next]))
    batch = np.array(batch)

    counts = np.zeros((n_states, n_actions, n_states))
    reward_sums = np.zeros_like(counts)
    for s, a, s_next, r in batch:
        counts[int(s), int(a), int(s_next)] += 1
        reward_sums[int(s), int(a), int(s_next)] += r
    assert (counts.sum(-1) > 0).all()  # every (s, a) is in the batch
    empirical_t = counts / counts.sum(-1, keepdims=True)
    empirical_r = np.divide(reward_sums, counts, out=np.zeros_like(counts), where=counts > 0)
    q_hat = optimal_q(empirical_t, empirical_r)

    q = np.zeros((n_states, n_actions))
    visits = np.zeros((n_states, n_actions))
    for i in rng.integers(len(batch), size=400_000):  # uniform sampling from the merged batch
        s, a, s_next, r = batch[i]
        s, a, s_next = int(s), int(a), int(s_next)
        visits[s, a] += 1
        alpha = visits[s, a] ** -0.7  # sum alpha = inf, sum alpha^2 < inf
        q[s, a] += alpha * (r + GAMMA * q[s_next].max() - q[s, a])

    np.testing.assert_allclose(q, q_hat, atol=0.1)
    for member in range(2):  # ... and it is the optimal Q of neither MDP
        assert np.abs(q - optimal_q(transition, rewards[member])).max() > 1.0
