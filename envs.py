"""Task families of bmrl: families of related MDPs that differ in their reward or in their dynamics.

Each family is a gymnasium env whose task parameter is a constructor keyword. Three families vary
the reward only:

- ``bmrl/PointGoal-v0`` (``goal_angle``): the toy of the paper's section 5.1. A point mass starts
  at the origin and moves by (dx, dy) each step; the goal lies on the upper half circle of
  radius 10 and is not observed. Reward: minus the distance to the goal after the move.
- ``bmrl/HopperVel-v0`` (``target_velocity``): gymnasium's Hopper-v5 with the paper's reward
  1.0 - |v - v*| - 0.001 * ||a||^2, healthy termination, 1000 steps.
- ``bmrl/HalfCheetahVel-v0`` (``target_velocity``): HalfCheetah-v5 with the reward
  -|v - v*| - 0.05 * ||a||^2, no termination, 200 steps.

v is the forward velocity that gymnasium reports as ``info["x_velocity"]``. Two families vary the
dynamics and keep one reward function, so the MDP must be read from (s, a, s') alone:

- ``bmrl/Thermostat-v0`` (``heat_loss``, UA in kW/K): a small, light greenhouse heated by an air
  heater over one day, 96 steps of dt = 0.25 h from midnight. First-order thermal model, solved
  exactly over each step with the outdoor temperature and the heater power held::

      T' = T_out + (T - T_out) * rho + (P / UA) * (1 - rho),    rho = exp(-UA * dt / C)

  T indoor and T_out outdoor temperature (°C), C = 0.01 kWh/K the thermal mass (about the air's:
  the indoor temperature settles within a step), UA the heat-loss coefficient of the building's
  cover (the task: 0.1 kW/K for a double skin with a thermal screen, 0.4 for a single film), P the
  heater power (kW) = 12 * (a + 1) / 2 for the action a in [-1, 1]. Outdoors follows a daily cycle,
  T_out(h) = T_mean + 4 cos(2 pi (h - 15) / 24) at hour h (coldest at 03:00), with T_mean drawn
  from U[-5, 8] and the initial T from U[12, 22] at each reset. Observation (T, T_out,
  sin(2 pi h / 24), cos(2 pi h / 24)); reward -|T' - 20| - 0.05 * P (°C off the setpoint after the
  step, and the energy at 0.05 per kW), the same in every building. The heat that holds the
  setpoint, UA * (20 - T_out), differs fourfold across the interval at the same observation, and a
  memoryless controller cannot correct it by feedback: gains high enough to matter make the lightly
  damped buildings oscillate: the best context-free linear controller keeps 0.63 of the buildings'
  own on average, normalized against random (``tests/test_envs.py``; docs/any-env.md#thermostat).
- ``bmrl/HalfCheetahMass-v0`` (``mass_scale``): HalfCheetah-v5 with every body's mass multiplied by
  ``mass_scale`` (in the compiled MuJoCo model at construction; gymnasium's XML is not touched, and
  the inertias keep their defaults), its own forward reward x_velocity - 0.1 * ||a||^2, 200 steps.

``FAMILIES`` describes each family (interval, default number of train MDPs, unseen test tasks) for
the rest of bmrl.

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


class HalfCheetahMass(HalfCheetahEnv):
    """HalfCheetah-v5 with every body's mass scaled by ``mass_scale``; reward and spaces unchanged."""

    def __init__(self, mass_scale: float = 1.0, **kwargs):
        if not mass_scale > 0:
            raise ValueError(f"mass_scale must be positive, got {mass_scale}")
        super().__init__(**kwargs)
        self.mass_scale = float(mass_scale)
        self.model.body_mass[:] *= self.mass_scale


class Thermostat(gym.Env):
    """One day of a heated greenhouse whose cover loses ``heat_loss`` kW per kelvin (module docstring)."""

    metadata = {"render_modes": []}
    setpoint = 20.0  # °C
    dt = 0.25  # h per step: 96 steps make the day
    thermal_mass = 0.01  # kWh/K
    max_power = 12.0  # kW: holds the setpoint at the coldest hour in the leakiest building
    energy_price = 0.05  # reward per kW of heater power, per step
    daily_swing = 4.0  # K, the outdoor cycle's amplitude

    def __init__(self, heat_loss: float = 0.25):
        if not heat_loss > 0:
            raise ValueError(f"heat_loss must be positive, got {heat_loss}")
        self.heat_loss = float(heat_loss)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.indoor, self.outdoor_mean, self.step_index = self.setpoint, 0.0, 0

    def outdoor(self, hour: float) -> float:
        return float(self.outdoor_mean + self.daily_swing * np.cos(2 * np.pi * (hour - 15.0) / 24.0))

    @staticmethod
    def power(action) -> float:
        """Heater power in kW for an action in [-1, 1] (clipped)."""
        level = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        return Thermostat.max_power * (level + 1) / 2

    @staticmethod
    def next_indoor(indoor, outdoor, power, heat_loss):
        """The first-order model solved over one step: relaxation toward T_out + P / UA (numbers or
        arrays of them)."""
        rho = np.exp(-heat_loss * Thermostat.dt / Thermostat.thermal_mass)
        return outdoor + (indoor - outdoor) * rho + power / heat_loss * (1 - rho)

    def observe(self) -> np.ndarray:
        hour = self.step_index * self.dt
        phase = 2 * np.pi * hour / 24.0
        return np.array([self.indoor, self.outdoor(hour), np.sin(phase), np.cos(phase)], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.outdoor_mean = float(self.np_random.uniform(-5.0, 8.0))
        self.indoor = float(self.np_random.uniform(12.0, 22.0))
        self.step_index = 0
        return self.observe(), {"heat_loss": self.heat_loss}

    def step(self, action):
        power = self.power(action)
        outdoor = self.outdoor(self.step_index * self.dt)
        self.indoor = float(self.next_indoor(self.indoor, outdoor, power, self.heat_loss))
        self.step_index += 1
        error = abs(self.indoor - self.setpoint)
        reward = -error - self.energy_price * power
        info = {"heat_loss": self.heat_loss, "power_kw": power, "indoor_c": self.indoor, "outdoor_c": outdoor,
                "reward_comfort": -error, "reward_energy": -self.energy_price * power}
        return self.observe(), reward, False, False, info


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

    def make(self, task: float) -> gym.Env:
        return gym.make(self.env_id, **{self.parameter: float(task)})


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
    # Test buildings near both ends and the middle, a quarter of the way between two of the 8 train
    # ones (0.1 + k * 0.3 / 7), so they are neither train tasks nor the sweep's midpoints.
    "thermostat": Family(
        "thermostat", "bmrl/Thermostat-v0", "heat_loss", 0.1, 0.4, 8, 96, (0.11, 0.26, 0.39)
    ),
    # 16 train scales 0.1 apart; the test scales lie a quarter of the way between two of them, so
    # they are neither train tasks nor the sweep's midpoints.
    "halfcheetah-mass": Family(
        "halfcheetah-mass", "bmrl/HalfCheetahMass-v0", "mass_scale", 0.5, 2.0, 16, 200, (0.675, 1.275, 1.875)
    ),
}

# Explicit "envs:" entry points: an unrelated PyPI package is also called `envs`, and gymnasium
# must build these classes from this very file.
for _family, _entry_point in zip(FAMILIES.values(), ["PointGoal", "HopperVel", "HalfCheetahVel", "Thermostat",
                                                       "HalfCheetahMass"]):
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
