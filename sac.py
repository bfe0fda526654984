"""Soft Actor-Critic (Haarnoja et al. 2018) for K MDPs at once, as one batched model.

Every weight has a leading task dimension K: agent k only ever sees MDP k's data, and the loss is
the sum over tasks of each task's mean loss, so one Adam over the stacked weights performs the
same update as K separate SACs (K = 1 is plain SAC). Online, one env per MDP is stepped with the
others, the whole replay buffer of MDP k is its batch B_k (the paper's data) and a deterministic
evaluation every so many steps gives its learning curve (the "SAC from scratch" reference). In batch
mode ("Batch SAC", paper section 5.1) the buffers come from files and no env is touched.

All randomness of an update (minibatch indices, the policy's noise) is drawn with the minibatch, so
an update is a function of (weights, minibatch) alone: a test checks agent k of the batched model
against a lone agent, and the update needs no host synchronisation.

``precision="bf16"`` runs each update's forward passes under bfloat16 autocast, weights and Adam in
float32 and the critics' outputs kept in float32. It pays on hardware with bf16 matrix units and at
large K only (docs/precision.md in the bmrl repository). The default is float32.

This file imports nothing from its project; ``python sac.py --help`` works wherever it is copied.
Env ids of a module that registers them on import work as ``"module:namespace/Id-v0"``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import tempfile
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from safetensors import safe_open
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
BUFFER_KEYS = ("obs", "actions", "rewards", "next_obs", "terminations", "truncations")
PRECISIONS = ("fp32", "bf16")


def _doc(default, help: str):
    return field(default=default, metadata={"help": help})


@dataclass
class SACConfig:
    """Hyperparameters of SAC (rlkit / CleanRL defaults unless a preset says otherwise)."""

    total_steps: int = _doc(100_000, "env steps per MDP in online mode (the size of each batch)")
    learning_starts: int = _doc(5_000, "uniformly random env steps before the first update")
    update_ratio: float = _doc(1.0, "gradient updates per env step once learning has started")
    batch_size: int = _doc(256, "transitions per MDP in each minibatch")
    hidden: int = _doc(256, "width of the two hidden layers of actor and critics")
    gamma: float = _doc(0.99, "discount factor")
    tau: float = _doc(0.005, "Polyak rate of the target critics")
    policy_lr: float = _doc(3e-4, "Adam learning rate of the actor")
    q_lr: float = _doc(3e-4, "Adam learning rate of the twin critics")
    alpha_lr: float = _doc(3e-4, "Adam learning rate of the entropy temperature")
    target_entropy_scale: float = _doc(1.0, "target entropy is -scale * action dimension")
    eval_every: int = _doc(5_000, "env steps between deterministic evaluations (learning curve)")
    eval_episodes: int = _doc(1, "episodes per MDP at each evaluation")
    precision: str = _doc("fp32", "fp32, or bf16: updates under bfloat16 autocast, critic outputs in fp32")

    def __post_init__(self):
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")


# --------------------------------------------------------------------------- networks


class VectorizedLinear(nn.Module):
    """K independent linear layers: [K, B, in] -> [K, B, out] with one batched matmul."""

    def __init__(self, members: int, in_features: int, out_features: int, fp32: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialisation
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)
        self.fp32 = fp32

    def forward(self, x: torch.Tensor, members: int | None = None) -> torch.Tensor:
        """``members``: use only the first that many members (one critic of a twin pair, say)."""
        weight, bias = (self.weight, self.bias) if members is None else (self.weight[:members], self.bias[:members])
        if self.fp32 and x.dtype != torch.float32:  # bf16 hidden activations, an fp32 output
            with torch.autocast(x.device.type, enabled=False):
                return torch.baddbmm(bias, x.float(), weight)
        return torch.baddbmm(bias, x, weight)


def vectorized_mlp(members: int, sizes: list[int], fp32_output: bool = False) -> nn.Sequential:
    """ReLU MLP of K members; ``fp32_output`` keeps its last layer in float32 under bf16 autocast."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        last = i == len(sizes) - 2
        layers.append(VectorizedLinear(members, n_in, n_out, fp32=fp32_output and last))
        if not last:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class TwinCritic(nn.Module):
    """Q1 and Q2 of K agents as one ensemble of 2K members (member q*K + k is Q_q of agent k)."""

    def __init__(self, k: int, obs_dim: int, act_dim: int, hidden: tuple[int, int]):
        super().__init__()
        self.k = k
        # bf16's spacing at |Q| ~ 100 is 0.5, coarser than the TD errors and action gaps Q must resolve
        self.net = vectorized_mlp(2 * k, [obs_dim + act_dim, *hidden, 1], fp32_output=True)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """[K, B, obs], [K, B, act] -> [2, K, B, 1]."""
        x = torch.cat([obs, actions], -1).repeat(2, 1, 1)
        return self.net(x).view(2, self.k, x.shape[1], 1)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy of K agents."""

    def __init__(self, k: int, obs_dim: int, act_dim: int, hidden: int, low, high):
        super().__init__()
        self.net = vectorized_mlp(k, [obs_dim, hidden, hidden, 2 * act_dim])
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs).chunk(2, -1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mean, log_std

    def sample(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action and its log-probability, given standard normal ``noise``."""
        mean, log_std = self(obs)
        pre_tanh = mean + log_std.exp() * noise
        squashed = torch.tanh(pre_tanh)
        log_prob = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_prob = log_prob - torch.log(self.action_scale * (1 - squashed.pow(2)) + 1e-6)
        return squashed * self.action_scale + self.action_bias, log_prob.sum(-1, keepdim=True)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0]) * self.action_scale + self.action_bias


class SAC(nn.Module):
    """K SAC agents: actor, twin critics, target critics and per-task entropy temperatures."""

    def __init__(self, k: int, obs_dim: int, act_dim: int, low, high, config: SACConfig):
        super().__init__()
        self.k, self.obs_dim, self.act_dim, self.config = k, obs_dim, act_dim, config
        self.actor = Actor(k, obs_dim, act_dim, config.hidden, low, high)
        self.critic = TwinCritic(k, obs_dim, act_dim, (config.hidden, config.hidden))
        self.critic_target = TwinCritic(k, obs_dim, act_dim, (config.hidden, config.hidden))
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros(k, 1, 1))
        self.target_entropy = -config.target_entropy_scale * act_dim
        # fused: Adam in one kernel per optimizer, not one per tensor
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.policy_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.q_lr, fused=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr, fused=True)

    def autocast(self, device: torch.device):
        """bf16 precision: the forward passes' matmuls in bfloat16 (AMX on CPUs, tensor cores on
        GPUs) while weights, gradients and Adam stay float32. Backward follows the forward's dtypes."""
        return torch.autocast(device.type, torch.bfloat16, enabled=self.config.precision == "bf16")

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step of every agent on its own minibatch; returns per-task losses [K]."""
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad(), self.autocast(alpha.device):
            next_actions, next_log_prob = self.actor.sample(batch["next_obs"], batch["noise_next"])
            next_q = self.critic_target(batch["next_obs"], next_actions).min(0).values
            soft_next_value = next_q - alpha * next_log_prob
            # Bootstrap through time-limit truncations: only a true termination ends the return.
            target_q = batch["rewards"] + self.config.gamma * (1 - batch["terminations"]) * soft_next_value
        with self.autocast(alpha.device):
            q = self.critic(batch["obs"], batch["actions"])
            q_loss_per_task = (q - target_q).pow(2).mean(dim=(2, 3)).sum(0)
        self.critic_opt.zero_grad(set_to_none=True)
        q_loss_per_task.sum().backward()
        self.critic_opt.step()

        self.critic.requires_grad_(False)  # the actor step needs dQ/da only, not critic weight grads
        with self.autocast(alpha.device):
            actions, log_prob = self.actor.sample(batch["obs"], batch["noise_pi"])
            q_pi = self.critic(batch["obs"], actions).min(0).values
            actor_loss_per_task = (alpha * log_prob - q_pi).mean(dim=(1, 2))
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss_per_task.sum().backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)

        alpha_loss_per_task = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean(dim=(1, 2))
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss_per_task.sum().backward()
        self.alpha_opt.step()

        with torch.no_grad():
            torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.config.tau)
        return {"q_loss": q_loss_per_task.detach(), "actor_loss": actor_loss_per_task.detach(),
                "alpha": alpha.view(-1)}

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """[K * M, obs] observations, M consecutive rows per agent -> [K * M, act] actions."""
        device = self.log_alpha.device
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device).view(self.k, -1, self.obs_dim)
        if deterministic:
            actions = self.actor.deterministic(obs_t)
        else:
            actions, _ = self.actor.sample(obs_t, torch.randn(*obs_t.shape[:2], self.act_dim, device=device))
        return actions.reshape(-1, self.act_dim).cpu().numpy()

    @torch.no_grad()
    def value(self, obs: np.ndarray) -> np.ndarray:
        """The critics' estimate min(Q1, Q2)(s, pi(s)) of the deterministic policy, laid out as ``act``.
        It is a soft value: it includes the entropy bonus alpha * H of future steps."""
        device = self.log_alpha.device
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device).view(self.k, -1, self.obs_dim)
        q = self.critic(obs_t, self.actor.deterministic(obs_t)).min(0).values
        return q.reshape(-1).cpu().numpy()


# --------------------------------------------------------------------------- replay buffer


class ReplayBuffer:
    """K preallocated replay buffers on the training device, one per MDP, sampled independently."""

    def __init__(self, k: int, capacity: int, obs_dim: int, act_dim: int, device="cpu"):
        shapes = {"obs": obs_dim, "actions": act_dim, "rewards": 1, "next_obs": obs_dim,
                  "terminations": 1, "truncations": 1}
        self.data = {key: torch.zeros(k, capacity, dim, device=device) for key, dim in shapes.items()}
        self.k, self.capacity, self.act_dim, self.device = k, capacity, act_dim, device
        self.sizes = torch.zeros(k, dtype=torch.long, device=device)
        self.position = 0  # online mode fills all K buffers in lockstep

    def add(self, transition: dict[str, np.ndarray]) -> None:
        """One transition for each of the K MDPs; each value is [K, dim] or [K]."""
        for key, value in transition.items():
            value = torch.as_tensor(np.asarray(value, dtype=np.float32), device=self.device)
            self.data[key][:, self.position] = value.view(self.k, -1)
        self.position += 1
        self.sizes.fill_(self.position)

    @classmethod
    def from_batches(cls, batches: list[dict[str, np.ndarray]], device="cpu") -> ReplayBuffer:
        """Fill K buffers from K batches (dicts of arrays with ``BUFFER_KEYS``), sizes may differ."""
        sizes = [len(b["rewards"]) for b in batches]
        buffer = cls(len(batches), max(sizes), batches[0]["obs"].shape[1], batches[0]["actions"].shape[1], device)
        for k, batch in enumerate(batches):
            for key in BUFFER_KEYS:
                value = torch.as_tensor(np.asarray(batch[key], dtype=np.float32), device=device)
                buffer.data[key][k, : sizes[k]] = value.view(sizes[k], -1)
        buffer.sizes = torch.as_tensor(sizes, device=device)
        buffer.position = max(sizes)
        return buffer

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """A minibatch per MDP, [K, B, dim], plus the policy noise the update will use."""
        idx = (torch.rand(self.k, batch_size, device=self.device) * self.sizes[:, None]).long()
        batch = {key: value[torch.arange(self.k, device=self.device)[:, None], idx] for key, value in self.data.items()}
        batch["noise_next"] = torch.randn(self.k, batch_size, self.act_dim, device=self.device)
        batch["noise_pi"] = torch.randn(self.k, batch_size, self.act_dim, device=self.device)
        return batch

    def to_numpy(self, k: int) -> dict[str, np.ndarray]:
        """MDP k's batch in the file format: float32 arrays, rewards and flags flat."""
        size = int(self.sizes[k])
        out = {key: self.data[key][k, :size].cpu().numpy() for key in BUFFER_KEYS}
        for key in ("rewards", "terminations", "truncations"):
            out[key] = out[key][:, 0]
        return out


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the new one, never a part: a
    temp file of a fresh name in the same folder (created exclusively, so no existing file or link
    there is ever followed), then ``os.replace``. If the write fails (disk full, read-only), the
    temp file is removed and the OSError names ``path``. The file gets the permissions of any new
    file (mkstemp's are owner-only) and is on disk before it replaces the old one (fsync), so a
    power cut cannot leave an empty file either."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            umask = os.umask(0o022)  # the only way to read it is to set it
            os.umask(umask)
            os.fchmod(f.fileno(), 0o666 & ~umask)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise OSError(e.errno, e.strerror, str(path)) from None
        raise


def batch_bytes(batch: dict[str, np.ndarray]) -> bytes:
    """One MDP's batch as the bytes of an .npz file."""
    out = io.BytesIO()
    np.savez(out, **{key: batch[key] for key in BUFFER_KEYS})
    return out.getvalue()


def save_batch(path: str | Path, batch: dict[str, np.ndarray]) -> None:
    """Write one MDP's batch as .npz, atomically."""
    write_atomic(path, batch_bytes(batch))


def load_batch(path: str | Path) -> dict[str, np.ndarray]:
    """Read one MDP's batch; refuses pickled objects, missing keys, ragged or non-finite data, and
    arrays whose header claims more data than the file holds (before any of it is allocated)."""
    try:
        with zipfile.ZipFile(path) as archive:
            missing = [key for key in BUFFER_KEYS if f"{key}.npy" not in archive.namelist()]
            if missing:
                raise ValueError(f"missing arrays {missing}")
            for key in BUFFER_KEYS:
                info = archive.getinfo(f"{key}.npy")
                with archive.open(info) as member:
                    version = np.lib.format.read_magic(member)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = read_header(member)
                    if math.prod(shape) * dtype.itemsize != info.file_size - member.tell():
                        raise ValueError(f"{key} claims shape {shape} of {dtype}, which is not what the file holds")
        with np.load(path, allow_pickle=False) as data:
            batch = {key: np.asarray(data[key], dtype=np.float32) for key in BUFFER_KEYS}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a readable batch ({e})") from None
    wrong = [key for key, value in batch.items()
             if value.ndim != (2 if key in ("obs", "actions", "next_obs") else 1)]
    if wrong:
        raise ValueError(f"{path}: {wrong} have the wrong number of dimensions (obs, actions, next_obs: "
                         "[n, dim]; rewards and flags: [n])")
    n = len(batch["rewards"])
    if n == 0 or any(len(v) != n for v in batch.values()):
        raise ValueError(f"{path}: arrays are empty or of different lengths")
    bad = [key for key, value in batch.items() if not np.isfinite(value).all()]
    if bad:
        raise ValueError(f"{path}: NaN or inf in {bad}")
    return batch


# --------------------------------------------------------------------------- envs and evaluation


def make_vector_env(env_id: str, env_kwargs: list[dict]) -> gym.vector.SyncVectorEnv:
    """One env per MDP, stepped together. SAME_STEP autoreset hands back the true last observation
    in ``info["final_obs"]``, so no reset step is ever mistaken for a transition."""
    def thunk(kwargs):
        return lambda: gym.make(env_id, **kwargs)
    return gym.vector.SyncVectorEnv([thunk(kw) for kw in env_kwargs],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def evaluate(agent: SAC, envs: gym.vector.VectorEnv, episodes: int, seed: int) -> np.ndarray:
    """Mean undiscounted return of each agent's deterministic policy on its own MDP: [K]."""
    obs, _ = envs.reset(seed=seed)
    returns = np.zeros((envs.num_envs, episodes))
    finished = np.zeros(envs.num_envs, dtype=int)
    running = np.zeros(envs.num_envs)
    while (finished < episodes).any():
        obs, rewards, terminations, truncations, _ = envs.step(agent.act(obs, deterministic=True))
        running += rewards
        for k in np.flatnonzero(terminations | truncations):
            if finished[k] < episodes:
                returns[k, finished[k]] = running[k]
                finished[k] += 1
            running[k] = 0.0
    return returns.mean(1)


ProgressFn = Callable[[int, dict], None]
# ``checkpoint(update, state)`` is offered the training's state at every progress report and at the
# end; it calls ``state()`` (tensors, info) only when it keeps one. ``resume`` hands such a state back.
TrainingState = tuple[dict[str, torch.Tensor], dict]
CheckpointFn = Callable[[int, Callable[[], TrainingState]], None]


def training_state(parts: dict, update: int) -> TrainingState:
    """All that a training loop needs to go on exactly where it stopped, as flat tensors and JSON:
    each network's weights and buffers, each Adam's moments and step counts, each learning-rate
    schedule, and torch's random state (every minibatch index and noise sample comes from it)."""
    tensors = {"rng": torch.get_rng_state()}
    if torch.cuda.is_available():
        tensors["cuda_rng"] = torch.cuda.get_rng_state()
    info = {"update": update}
    for name, part in parts.items():
        if isinstance(part, nn.Module):
            tensors.update({f"{name}.{key}": t for key, t in part.state_dict().items()})
        elif isinstance(part, torch.optim.Optimizer):
            state = part.state_dict()
            tensors.update({f"{name}.{i}.{key}": torch.as_tensor(t) for i, moments in state["state"].items()
                            for key, t in moments.items()})
            info[name] = state["param_groups"]
        else:  # a learning-rate schedule
            info[name] = part.state_dict()
    return {key: t.detach().to("cpu", copy=True).contiguous() for key, t in tensors.items()}, info  # a snapshot


def restore_training_state(parts: dict, state: TrainingState) -> int:
    """Put ``training_state``'s state back into ``parts``; returns the update it was taken after."""
    tensors, info = state
    for name, part in parts.items():
        own = {key[len(name) + 1:]: t for key, t in tensors.items() if key.startswith(name + ".")}
        if isinstance(part, nn.Module):
            part.load_state_dict(own)
        elif isinstance(part, torch.optim.Optimizer):
            moments: dict[int, dict] = {}
            for key, t in own.items():
                i, field_name = key.split(".")
                moments.setdefault(int(i), {})[field_name] = t
            part.load_state_dict({"state": moments, "param_groups": info[name]})
        else:
            part.load_state_dict(info[name])
    torch.set_rng_state(tensors["rng"])
    if "cuda_rng" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["cuda_rng"])
    return info["update"]


def train_online(env_id: str, env_kwargs: list[dict], config: SACConfig, seed: int = 0,
                 device: str = "cpu", progress: ProgressFn | None = None, checkpoint: CheckpointFn | None = None,
                 resume: TrainingState | None = None):
    """Train one SAC per MDP online, all at once: (agent, buffer, curve), ``curve`` [evaluations, 1 + K]
    the env steps, then each MDP's mean eval return. ``checkpoint`` is offered the whole state at every
    progress report; a ``resume`` goes on from one at an episode boundary: the envs' own states are not
    kept, so each MDP's running episode is cut there (its last transition truncated)."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    envs = make_vector_env(env_id, env_kwargs)
    eval_envs = make_vector_env(env_id, env_kwargs)
    k = envs.num_envs
    space = envs.single_action_space
    obs_dim, act_dim = envs.single_observation_space.shape[0], space.shape[0]
    agent = SAC(k, obs_dim, act_dim, space.low, space.high, config).to(device)
    parts = {"agent": agent, "actor_opt": agent.actor_opt, "critic_opt": agent.critic_opt,
             "alpha_opt": agent.alpha_opt}
    buffer = ReplayBuffer(k, config.total_steps, obs_dim, act_dim, device)
    envs.action_space.seed(seed)
    obs, _ = envs.reset(seed=seed)
    curve, updates_done, first, losses = [], 0, 1, {}
    if resume is not None:
        tensors, info = resume
        first = restore_training_state(parts, resume) + 1
        for key, value in buffer.data.items():
            value[:, :first - 1] = tensors[f"buffer.{key}"].to(device)
        buffer.position, last = first - 1, first - 2
        buffer.sizes.fill_(buffer.position)
        # the episode running at the checkpoint ends there (truncated), unless it just terminated
        cut = buffer.data["truncations"][:, last]
        cut.copy_(torch.maximum(cut, 1 - buffer.data["terminations"][:, last]))
        curve, updates_done = info["curve"], info["updates_done"]
        np.random.set_state(("MT19937", tensors["numpy_rng"].numpy().astype(np.uint32), *info["numpy_rng"]))
        envs.action_space.np_random.bit_generator.state = info["action_rng"]
        obs, _ = envs.reset(seed=seed + first)

    def state(step: int) -> TrainingState:
        tensors, info = training_state(parts, step)
        _, keys, *rest = np.random.get_state()
        tensors["numpy_rng"] = torch.as_tensor(keys.astype(np.int64))
        tensors.update({f"buffer.{key}": value[:, :step].to("cpu", copy=True) for key, value in buffer.data.items()})
        info.update(curve=curve, updates_done=updates_done, numpy_rng=rest,
                    action_rng=envs.action_space.np_random.bit_generator.state)
        return tensors, info

    start = time.perf_counter()
    for step in range(first, config.total_steps + 1):
        if step <= config.learning_starts:
            actions = envs.action_space.sample()
        else:
            actions = agent.act(obs)
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        stored_next_obs = next_obs.copy()
        for j in np.flatnonzero(infos.get("_final_obs", [])):
            stored_next_obs[j] = infos["final_obs"][j]
        buffer.add({"obs": obs, "actions": actions, "rewards": rewards, "next_obs": stored_next_obs,
                    "terminations": terminations, "truncations": truncations})
        obs = next_obs
        if step > config.learning_starts:
            due = int((step - config.learning_starts) * config.update_ratio)
            while updates_done < due:
                losses = agent.update(buffer.sample(config.batch_size))
                updates_done += 1
        evaluating = step % config.eval_every == 0 or step == config.total_steps
        if evaluating:
            returns = evaluate(agent, eval_envs, config.eval_episodes, seed + 10_000)
            curve.append([step, *returns.tolist()])
        if progress and (evaluating or step % 100 == 0):
            # the latest update's losses go with each report (a host sync every 100 env steps), so
            # the caller can stop a training that diverged before its checkpoint keeps it
            report = {"sps": (step - first + 1) / (time.perf_counter() - start), "updates": updates_done,
                      **{key: value.cpu().numpy() for key, value in losses.items()}}
            progress(step, {**report, "eval_return": returns} if evaluating else report)
        if checkpoint and (step % 100 == 0 or step == config.total_steps):
            checkpoint(step, lambda: state(step))  # noqa: B023 (called at once)
    envs.close()
    eval_envs.close()
    return agent, buffer, np.asarray(curve, dtype=np.float64)


def train_batch(agent: SAC, buffer: ReplayBuffer, updates: int, progress: ProgressFn | None = None,
                progress_every: int = 500, first: int = 1, after: Callable[[int], None] | None = None) -> SAC:
    """Batch SAC: gradient steps ``first`` .. ``updates`` of every agent on its fixed buffer, no env
    at all; ``after(update)`` runs after each."""
    start = time.perf_counter()
    for update in range(first, updates + 1):
        losses = agent.update(buffer.sample(agent.config.batch_size))
        if progress and (update % progress_every == 0 or update == updates):
            # the only host sync, once every `progress_every` updates
            progress(update, {"ups": (update - first + 1) / (time.perf_counter() - start),
                              **{key: value.cpu().numpy() for key, value in losses.items()}})
        if after:
            after(update)
    return agent


def train_batch_agents(batches: list[dict[str, np.ndarray]], low, high, config: SACConfig, updates: int,
                       seed: int = 0, device: str = "cpu", progress: ProgressFn | None = None,
                       on_chunk: Callable[[int, SAC], None] | None = None, chunks: int = 1,
                       progress_every: int = 500, checkpoint: CheckpointFn | None = None,
                       resume: TrainingState | None = None) -> SAC:
    """Batch SAC (paper section 5.1): one agent per batch (dicts of arrays with ``BUFFER_KEYS``), each
    trained for ``updates`` gradient steps on its batch alone, with no env at all. ``on_chunk(updates
    done, agent)`` runs after each of ``chunks`` equal shares of the updates. From a ``resume`` state
    the training goes on to the very agent an uninterrupted one gives."""
    torch.manual_seed(seed)
    buffer = ReplayBuffer.from_batches(batches, device)
    agent = SAC(buffer.k, batches[0]["obs"].shape[1], buffer.act_dim, low, high, config).to(device)
    parts = {"agent": agent, "actor_opt": agent.actor_opt, "critic_opt": agent.critic_opt,
             "alpha_opt": agent.alpha_opt}
    first = 1 if resume is None else restore_training_state(parts, resume) + 1
    chunk_ends = {updates * chunk // chunks for chunk in range(1, chunks + 1)}

    def after(update: int) -> None:
        if on_chunk and update in chunk_ends:
            on_chunk(update, agent)
        if checkpoint and (update % progress_every == 0 or update == updates):
            checkpoint(update, lambda: training_state(parts, update))

    return train_batch(agent, buffer, updates, progress, progress_every, first, after)


# --------------------------------------------------------------------------- saving


def agent_bytes(agent: SAC) -> bytes:
    """Weights as a safetensors file's bytes; the config and shapes travel in its metadata."""
    info = {"k": agent.k, "obs_dim": agent.obs_dim, "act_dim": agent.act_dim,
            "config": asdict(agent.config)}
    tensors = {name: t.detach().cpu().contiguous() for name, t in agent.state_dict().items()}
    return safetensors_bytes(tensors, metadata={"sac": json.dumps(info)})


def save_agent(agent: SAC, path: str | Path) -> None:
    write_atomic(Path(path), agent_bytes(agent))


def refuse_other_shapes(build: Callable[[], nn.Module], held: dict[str, tuple[int, ...]]) -> None:
    """Build the networks that a weights file's metadata describes on torch's meta device, which
    allocates nothing, and refuse the file unless they are exactly the tensors it holds: metadata
    that asks for huge layers is refused before anything of that size exists."""
    with torch.device("meta"):
        wanted = {name: tuple(t.shape) for name, t in build().state_dict().items()}
    if wanted != held:
        raise ValueError("its metadata describes other networks than the tensors it holds")


def load_agent(path: str | Path, device: str = "cpu") -> SAC:
    """Rebuild the agents saved by ``save_agent``; a damaged file raises ValueError."""
    try:
        with safe_open(str(path), framework="pt") as f:
            info = json.loads(f.metadata()["sac"])
            held = {name: tuple(f.get_slice(name).get_shape()) for name in f.keys()}
        config = SACConfig(**info["config"])
        bound = np.ones(held["actor.action_scale"], dtype=np.float32)  # the bounds' shape; the tensors hold them
        refuse_other_shapes(lambda: SAC(info["k"], info["obs_dim"], info["act_dim"], -bound, bound, config), held)
        tensors = load_file(str(path))
        scale, bias = tensors["actor.action_scale"], tensors["actor.action_bias"]
        agent = SAC(info["k"], info["obs_dim"], info["act_dim"], bias - scale, bias + scale, config)
        agent.load_state_dict(tensors)
    except Exception as e:  # safetensors, json and torch each raise their own kinds
        raise ValueError(f"{path}: not a readable SAC weights file ({e})") from e
    return agent.to(device)


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Batched SAC: online on K MDPs (writes each MDP's replay "
                                                 "buffer), or in batch mode from buffer files.")
    parser.add_argument("--env-id", default="Pendulum-v1", help="gymnasium id ('module:id' ok)")
    parser.add_argument("--env-kwargs", default="[{}]", help="JSON list of keywords, one dict per MDP (K MDPs)")
    parser.add_argument("--buffers", nargs="*", default=None,
                        help="batch mode: train on these .npz batches instead of interacting")
    parser.add_argument("--updates", type=int, default=10_000, help="batch mode: gradient steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default="sac_out", help="folder for buffers, curve and weights")
    for f in fields(SACConfig):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                            choices=PRECISIONS if f.name == "precision" else None, help=f.metadata["help"])
    args = parser.parse_args(argv)
    config = SACConfig(**{f.name: getattr(args, f.name) for f in fields(SACConfig)})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs = json.loads(args.env_kwargs)

    def report(step, info):
        if "eval_return" in info or "ups" in info:
            print(f"step {step}: " + ", ".join(f"{key} {np.round(value, 2)}" for key, value in info.items()))

    if args.buffers:
        space = gym.make(args.env_id, **env_kwargs[0]).action_space
        agent = train_batch_agents([load_batch(p) for p in args.buffers], space.low, space.high, config,
                                   args.updates, args.seed, args.device, report)
        if len(env_kwargs) == agent.k:
            print("eval return per MDP:", evaluate(agent, make_vector_env(args.env_id, env_kwargs),
                                                    config.eval_episodes, args.seed + 10_000))
    else:
        agent, buffer, curve = train_online(args.env_id, env_kwargs, config, args.seed, args.device,
                                            report)
        for k in range(agent.k):
            save_batch(out / f"task_{k:02d}.npz", buffer.to_numpy(k))
        text = io.StringIO()
        np.savetxt(text, curve, delimiter=",", comments="",
                   header="env_steps," + ",".join(f"task_{k:02d}" for k in range(agent.k)))
        write_atomic(out / "curve.csv", text.getvalue().encode())
    save_agent(agent, out / "sac.safetensors")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
