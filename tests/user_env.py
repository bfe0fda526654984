"""Envs defined outside bmrl, as a user's own package would: ``bmrl run --env-id user_env:Drift-v0``
imports this module, which registers them.

``Drift``: a cart on a line, pushed by the action and by a constant drift, the task (keyword
``drift``), which only the transitions show; reward -|x| after the move, 20 steps. Its bad siblings
are what bmrl must refuse: one with no time limit, one whose actions are not in [-b, b]."""

import gymnasium as gym
import numpy as np


class Drift(gym.Env):
    def __init__(self, drift: float = 0.0):
        if abs(drift) > 1:
            raise ValueError(f"drift must be in [-1, 1], got {drift}")
        self.drift = drift
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.velocity = float(self.np_random.uniform(-1, 1)), 0.0
        return self.observe(), {}

    def observe(self):
        return np.array([self.x, self.velocity], dtype=np.float32)

    def step(self, action):
        self.velocity = 0.1 * float(np.clip(action[0], -1, 1)) + self.drift
        self.x += self.velocity
        return self.observe(), -abs(self.x), False, False, {}


class Skewed(Drift):
    def __init__(self, drift: float = 0.0):
        super().__init__(drift)
        self.action_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)


for name, entry_point, steps in (("Drift-v0", Drift, 20), ("Endless-v0", Drift, None), ("Skewed-v0", Skewed, 20)):
    if name not in gym.registry:
        gym.register(name, entry_point=entry_point, max_episode_steps=steps)
