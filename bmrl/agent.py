"""The pre-trained agent from Python: a finished run's tiMe model, acting zero-shot in one env of the
caller's loop exactly as ``bmrl evaluate`` acts (the same context rule, the same candidates)::

    agent = bmrl.load_agent("runs/hopper-n16")
    env = bmrl.make_env("hopper", task=0.8)
    obs, _ = env.reset(seed=agent.seed)
    agent.reset()
    ...  action = agent.act(obs); agent.observe(obs, action, reward, next_obs)
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

import envs
import tiMe
from bmrl.errors import BadInput
from bmrl.families import family_of
from bmrl.report import load_json
from bmrl.run import Run


class Agent:
    """tiMe in one env: each action is conditioned on the embedding of this episode's transitions so
    far (none at its first step), as at meta-test. ``reset`` at the start of every episode.

    ``seed`` seeds the candidate actions; ``load_agent``'s default is the seed ``bmrl evaluate``
    rolls out with, so an env reset with it gives ``bmrl evaluate RUN --task V --episodes N``'s
    returns."""

    def __init__(self, model: tiMe.TiMe, seed: int, parameter: str, probe: dict | None):
        self.model, self.seed, self.parameter, self.probe = model, seed, parameter, probe
        self.zero_shot = tiMe.ZeroShotAgent(model, 1, seed)

    def reset(self) -> None:
        """A new episode: the context is emptied."""
        self.zero_shot.reset()

    def act(self, obs) -> np.ndarray:
        """The action [act_dim] for one observation [obs_dim]."""
        return self.zero_shot.act(self.one(obs, self.model.obs_dim, "observation"))[0]

    def observe(self, obs, action, reward: float, next_obs) -> None:
        """Add the transition (s, a, r, s') just made to the episode's context."""
        self.zero_shot.observe(self.one(obs, self.model.obs_dim, "observation"),
                               self.one(action, self.model.act_dim, "action"), np.array([float(reward)]),
                               self.one(next_obs, self.model.obs_dim, "observation"), np.array([False]))

    def task_estimate(self) -> float | None:
        """The task value that the embedding of the context names (the run's linear probe, fitted on
        train MDPs' buffer contexts); None before the episode's first transition, or with no probe."""
        if self.probe is None or not bool(self.zero_shot.informed()[0]):
            return None
        embedding = self.zero_shot.embedding()[0].cpu().double().numpy()
        return float(embedding @ np.asarray(self.probe["weights"]) + self.probe["bias"])

    def check(self, env: gym.Env) -> None:
        """BadInput unless ``env``'s observation and action spaces are the model's."""
        obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
        bound = np.abs(getattr(env.action_space, "high", np.nan))
        if obs_shape != (self.model.obs_dim,) or act_shape != (self.model.act_dim,) or \
                not np.allclose(bound, self.model.max_action):
            raise BadInput(f"the env's spaces (observations {obs_shape}, actions {act_shape} within ±{bound.max():g}) "
                           f"are not the model's (observations ({self.model.obs_dim},), actions "
                           f"({self.model.act_dim},) within ±{self.model.max_action:g})")

    @staticmethod
    def one(x, dim: int, what: str) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        if x.shape != (dim,):
            raise BadInput(f"an {what} of shape {x.shape}, but the model's {what}s have shape ({dim},)")
        return x[None]


def load_agent(run: str | Path, device: str = "cpu", seed: int | None = None) -> Agent:
    """The tiMe agent of a run folder whose distill phase is done, on ``device`` (cpu, cuda or auto)."""
    folder = Run.open(Path(run), device, lock=False)
    folder.require("distill")
    probe = (load_json(folder.path, "model/fidelity.json") or {}).get("probe")
    return Agent(folder.model(), folder.seed("evaluate") if seed is None else seed, folder.config["parameter"], probe)


def make_env(family: str, task: float, **kwargs) -> gym.Env:
    """One MDP of a task family (bmrl families lists them) at task value ``task``; ``kwargs`` go to
    ``gymnasium.make`` (``render_mode="rgb_array"`` for the MuJoCo families)."""
    if family not in envs.FAMILIES:
        raise BadInput(f"unknown family {family!r}; choose one of {', '.join(envs.FAMILIES)}")
    fam = envs.FAMILIES[family]
    return env_of({"family": family, "env_id": fam.env_id, "parameter": fam.parameter}, task, **kwargs)


def env_of(config: dict, task: float, **kwargs) -> gym.Env:
    """The MDP of a run's env at ``task`` (as ``bmrl evaluate`` makes it), checked against the interval."""
    fam = family_of(config)
    if not fam.contains(task):
        raise BadInput(f"task {task:g} is outside {fam.name}'s interval [{fam.low:g}, {fam.high:g}]")
    return gym.make(config["env_id"], **{config["parameter"]: float(task)}, **kwargs)
