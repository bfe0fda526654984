"""Task families of bmrl: families of related MDPs that differ only in their reward.

Each family is a gymnasium env whose task parameter is a constructor keyword:

- ``bmrl/PointGoal-v0`` (``goal_angle``): the toy of the paper's section 5.1. A point mass starts
  at the origin and moves by (dx, dy) each step; the goal lies on the upper half circle of
  radius 10 and is not observed. Reward: minus the distance to the goal after the move.
- ``bmrl/HopperVel-v0`` (``target_velocity``): gymnasium's Hopper-v5 with the paper's reward
  1.0 - |v - v*| - 0.001 * ||a||^2, healthy termination, 1000 steps.
- ``bmrl/HalfCheetahVel-v0`` (``target_velocity``): HalfCheetah-v5 with the reward
  -|v - v*| - 0.05 * ||a||^2, no termination, 200 steps.

v is the forward velocity that gymnasium reports as ``info["x_velocity"]``. ``FAMILIES`` describes
each family (interval, default number of train MDPs, unseen test tasks) for the rest of bmrl.

This file imports nothing from the project: copy it anywhere, ``import envs`` registers the ids.
"""

from __future__ import annotations

import argparse
import warnings
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv


def _mujoco_warning(message: str) -> None:
    # gymnasium's half_cheetah.xml uses `settotalmass`, which MuJoCo 4 calls deprecated (it still
    # applies it) each time the model compiles, on stdout and into MUJOCO_LOG.TXT in the working
    # folder. Drop that one; every other MuJoCo warning becomes a Python warning.
    if "settotalmass" not in message:
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


mujoco.set_mju_user_warning(_mujoco_warning)


class PointGoal(gym.Env):
    """A point mass on the plane that must reach an unobserved goal on the upper half circle."""

    metadata = {"render_modes": []}

    def __init__(self, goal_angle: float = 0.0, radius: float = 10.0, max_step: float = 1.0):
        self.goal_angle = float(goal_angle)
        self.goal = radius * np.array([np.cos(self.goal_angle), np.sin(self.goal_angle)])
        self.max_step = float(max_step)
        self.action_space = gym.spaces.Box(-max_step, max_step, shape=(2,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.position = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.position = np.zeros(2)
        return self.position.astype(np.float32), {"goal_angle": self.goal_angle}

    def step(self, action):
        move = np.clip(np.asarray(action, dtype=np.float64), -self.max_step, self.max_step)
        self.position = self.position + move
        distance = float(np.linalg.norm(self.position - self.goal))
        info = {"goal_angle": self.goal_angle, "distance": distance}
        return self.position.astype(np.float32), -distance, False, False, info


class HopperVel(HopperEnv):
    """Hopper-v5 rewarded for moving forward at ``target_velocity``."""

    def __init__(self, target_velocity: float = 1.0, alive_bonus: float = 1.0, **kwargs):
        kwargs.setdefault("ctrl_cost_weight", 1e-3)
        super().__init__(**kwargs)
        self.target_velocity = float(target_velocity)
        self.alive_bonus = float(alive_bonus)

    def _get_rew(self, x_velocity: float, action):
        # Hopper-v5 pays its healthy reward only while healthy; the paper pays a constant alive
        # bonus every step and replaces the forward term with the velocity error.
        velocity_error = abs(x_velocity - self.target_velocity)
        ctrl_cost = self._ctrl_cost_weight * float(np.square(action).sum())
        reward = self.alive_bonus - velocity_error - ctrl_cost
        return reward, {
            "target_velocity": self.target_velocity,
            "reward_velocity": -velocity_error,
            "reward_ctrl": -ctrl_cost,
            "reward_survive": self.alive_bonus,
        }


class HalfCheetahVel(HalfCheetahEnv):
    """HalfCheetah-v5 rewarded for moving forward at ``target_velocity``."""

    def __init__(self, target_velocity: float = 1.0, **kwargs):
        kwargs.setdefault("ctrl_cost_weight", 0.05)
        super().__init__(**kwargs)
        self.target_velocity = float(target_velocity)

    def _get_rew(self, x_velocity: float, action):
        velocity_error = abs(x_velocity - self.target_velocity)
        ctrl_cost = self._ctrl_cost_weight * float(np.square(action).sum())
        reward = -velocity_error - ctrl_cost
        return reward, {
            "target_velocity": self.target_velocity,
            "reward_velocity": -velocity_error,
            "reward_ctrl": -ctrl_cost,
        }


@dataclass(frozen=True)
class Family:
    """What bmrl needs to know about a task family."""

    name: str
    env_id: str
    parameter: str
    low: float
    high: float
    default_mdps: int
    episode_length: int
    test_tasks: tuple[float, ...]

    def train_tasks(self, n: int | None = None) -> list[float]:
        """``n`` train tasks spaced evenly over the interval, ends included (one task: the middle)."""
        n = self.default_mdps if n is None else n
        if n < 1:
            raise ValueError(f"need at least one MDP, got {n}")
        if n == 1:
            return [(self.low + self.high) / 2]
        return [float(v) for v in np.linspace(self.low, self.high, n)]

    def contains(self, task: float) -> bool:
        return bool(np.isfinite(task)) and self.low - 1e-9 <= task <= self.high + 1e-9

    def make(self, task: float, **kwargs) -> gym.Env:
        return gym.make(self.env_id, **{self.parameter: float(task)}, **kwargs)


FAMILIES: dict[str, Family] = {
    "point": Family(
        "point", "bmrl/PointGoal-v0", "goal_angle", 0.0, float(np.pi), 3, 30,
        # The paper's toy tests on its three train goals: identification, not interpolation.
        (0.0, float(np.pi / 2), float(np.pi)),
    ),
    "hopper": Family(
        "hopper", "bmrl/HopperVel-v0", "target_velocity", 0.0, 2.35, 16, 1000, (0.2, 1.1, 2.0)
    ),
    "halfcheetah": Family(
        "halfcheetah", "bmrl/HalfCheetahVel-v0", "target_velocity", 0.0, 1.5, 29, 200,
        (0.475, 1.075, 1.475),
    ),
}

# Explicit "envs:" entry points: an unrelated PyPI package is also called `envs`, and gymnasium
# must build these classes from this very file.
for _family, _entry_point in zip(FAMILIES.values(), ["PointGoal", "HopperVel", "HalfCheetahVel"]):
    if _family.env_id not in gym.registry:
        gym.register(
            _family.env_id,
            entry_point=f"{__name__}:{_entry_point}",
            max_episode_steps=_family.episode_length,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description="Roll out a random policy in a bmrl task family.")
    parser.add_argument("family", choices=sorted(FAMILIES))
    parser.add_argument("--task", type=float, default=None, help="task parameter (default: mid)")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    family = FAMILIES[args.family]
    task = (family.low + family.high) / 2 if args.task is None else args.task
    env = family.make(task)
    env.action_space.seed(args.seed)
    for episode in range(args.episodes):
        env.reset(seed=args.seed + episode)
        total, steps, done = 0.0, 0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total, steps, done = total + float(reward), steps + 1, terminated or truncated
        print(f"{family.env_id} {family.parameter}={task:g} episode {episode}: "
              f"return {total:.2f} over {steps} steps")


if __name__ == "__main__":
    main()
