"""Batch-Constrained deep Q-learning (Fujimoto, Meger & Precup 2018) for K MDPs at once.

Continuous BCQ learns from a fixed batch only. It keeps three networks per MDP:

- a generator G (a conditional VAE) that proposes actions like those in the batch,
- a perturbation model xi that nudges a proposed action by at most ``phi * max_action``,
- twin critics Q1, Q2, whose target mixes their min and max (lambda-soft clipped double Q) over
  ``target_candidates`` perturbed proposals at the next state.

It acts by proposing candidates with G, perturbing them with xi and taking the argmax of Q1.

As in sac.py, every weight has a leading task dimension K, each task's loss is its own mean, and
the total loss is their sum, so agent k of the batched model learns exactly as a lone BCQ would on
MDP k's batch. All noise of an update is drawn with the minibatch.

``precision="bf16"`` runs each update's forward passes under bfloat16 autocast, weights and Adam in
float32 and the critics' outputs kept in float32. It pays on hardware with bf16 matrix units and at
large K only (docs/precision.md in the bmrl repository). The default is float32.

This file imports nothing from its project: ``python bcq.py --help`` works wherever it is copied.
"""

from __future__ import annotations

import argparse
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

BUFFER_KEYS = ("obs", "actions", "rewards", "next_obs", "terminations", "truncations")
PRECISIONS = ("fp32", "bf16")


def _doc(default, help: str):
    return field(default=default, metadata={"help": help})


@dataclass
class BCQConfig:
    """Hyperparameters of BCQ (Fujimoto's continuous_BCQ, with the paper's lr 3e-4; acting proposes
    10 actions, as his first BCQ.py did, where continuous_BCQ proposes 100)."""

    updates: int = _doc(50_000, "gradient steps per MDP")
    batch_size: int = _doc(100, "transitions per MDP in each minibatch")
    hidden1: int = _doc(400, "first hidden layer of the perturbation model and the critics")
    hidden2: int = _doc(300, "second hidden layer of the perturbation model and the critics")
    vae_hidden: int = _doc(750, "width of the VAE's two encoder and two decoder layers")
    lr: float = _doc(3e-4, "Adam learning rate of every network")
    cosine_decay: bool = _doc(False, "anneal every learning rate to zero over the updates (cosine)")
    gamma: float = _doc(0.99, "discount factor")
    tau: float = _doc(0.005, "Polyak rate of the target networks")
    lmbda: float = _doc(0.75, "weight of min(Q1, Q2) against max(Q1, Q2) in the target")
    phi: float = _doc(0.05, "largest perturbation, as a fraction of the action bound max_action")
    target_candidates: int = _doc(10, "actions proposed at the next state for the target")
    act_candidates: int = _doc(10, "actions proposed when acting")
    kl_weight: float = _doc(0.5, "weight of the VAE's KL term")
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


class Perturbation(nn.Module):
    """xi(s, a): a correction of at most phi * max_action per dimension."""

    def __init__(self, k, obs_dim, act_dim, config: BCQConfig, max_action: float):
        super().__init__()
        self.net = vectorized_mlp(k, [obs_dim + act_dim, config.hidden1, config.hidden2, act_dim])
        self.limit = config.phi * max_action

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.limit * torch.tanh(self.net(torch.cat([obs, actions], -1)))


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

    def q1(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q1 alone, [K, B, 1]: BCQ acts and trains its perturbation model on Q1."""
        x = torch.cat([obs, actions], -1)
        for layer in self.net:  # the first K members are the Q1s
            x = layer(x, self.k) if isinstance(layer, VectorizedLinear) else layer(x)
        return x


class Generator(nn.Module):
    """G: a conditional VAE over the batch's actions, decoder G(s, z)."""

    def __init__(self, k, obs_dim, act_dim, config: BCQConfig, max_action: float):
        super().__init__()
        self.latent_dim = 2 * act_dim
        h = config.vae_hidden
        self.encoder = vectorized_mlp(k, [obs_dim + act_dim, h, h, 2 * self.latent_dim])
        self.decoder = vectorized_mlp(k, [obs_dim + self.latent_dim, h, h, act_dim])
        self.max_action = max_action

    def forward(self, obs, actions, noise):
        mean, log_std = self.encoder(torch.cat([obs, actions], -1)).chunk(2, -1)
        log_std = log_std.clamp(-4, 15)
        z = mean + log_std.exp() * noise
        return self.decode(obs, z), mean, log_std

    def decode(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.decoder(torch.cat([obs, z], -1)))


def sample_latent(shape, device, generator: torch.Generator | None = None) -> torch.Tensor:
    """Decoder latents for proposing actions: N(0, 1) clipped to +-0.5, as BCQ does."""
    return torch.randn(shape, device=device, generator=generator).clamp(-0.5, 0.5)


class BCQ(nn.Module):
    """K BCQ agents: generator G, perturbation xi, twin critics and their targets."""

    def __init__(self, k: int, obs_dim: int, act_dim: int, max_action: float, config: BCQConfig):
        super().__init__()
        self.k, self.obs_dim, self.act_dim, self.config = k, obs_dim, act_dim, config
        self.max_action = float(max_action)
        self.generator = Generator(k, obs_dim, act_dim, config, max_action)
        self.perturbation = Perturbation(k, obs_dim, act_dim, config, max_action)
        self.perturbation_target = Perturbation(k, obs_dim, act_dim, config, max_action)
        self.critic = TwinCritic(k, obs_dim, act_dim, (config.hidden1, config.hidden2))
        self.critic_target = TwinCritic(k, obs_dim, act_dim, (config.hidden1, config.hidden2))
        self.perturbation_target.load_state_dict(self.perturbation.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.perturbation_target.requires_grad_(False)
        self.critic_target.requires_grad_(False)
        # fused: Adam in one kernel per optimizer, not one per tensor
        self.generator_opt = torch.optim.Adam(self.generator.parameters(), lr=config.lr, fused=True)
        self.perturbation_opt = torch.optim.Adam(self.perturbation.parameters(), lr=config.lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.lr, fused=True)

    def perturb(self, obs, actions, target: bool = False) -> torch.Tensor:
        model = self.perturbation_target if target else self.perturbation
        return (actions + model(obs, actions)).clamp(-self.max_action, self.max_action)

    def autocast(self, device: torch.device):
        """bf16 precision: the forward passes' matmuls in bfloat16 (AMX on CPUs, tensor cores on
        GPUs) while weights, gradients and Adam stay float32. Backward follows the forward's dtypes."""
        return torch.autocast(device.type, torch.bfloat16, enabled=self.config.precision == "bf16")

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step of every agent on its own minibatch; returns per-task losses [K]."""
        cfg = self.config
        obs, actions = batch["obs"], batch["actions"]

        with self.autocast(obs.device):
            recon, mean, log_std = self.generator(obs, actions, batch["noise_vae"])
            kl = -0.5 * (1 + 2 * log_std - mean.pow(2) - (2 * log_std).exp())
            vae_loss_per_task = (recon - actions).pow(2).mean(dim=(1, 2)) + cfg.kl_weight * kl.mean(dim=(1, 2))
        self.generator_opt.zero_grad(set_to_none=True)
        vae_loss_per_task.sum().backward()
        self.generator_opt.step()

        with torch.no_grad(), self.autocast(obs.device):
            n, batch_size = cfg.target_candidates, obs.shape[1]
            next_obs = batch["next_obs"].repeat_interleave(n, dim=1)
            candidates = self.generator.decode(next_obs, batch["noise_next"])
            q = self.critic_target(next_obs, self.perturb(next_obs, candidates, target=True))
            soft_clipped = cfg.lmbda * q.min(0).values + (1 - cfg.lmbda) * q.max(0).values
            next_value = soft_clipped.view(self.k, batch_size, n).max(-1, keepdim=True).values
            target_q = batch["rewards"] + cfg.gamma * (1 - batch["terminations"]) * next_value
        with self.autocast(obs.device):
            q_loss_per_task = (self.critic(obs, actions) - target_q).pow(2).mean(dim=(2, 3)).sum(0)
        self.critic_opt.zero_grad(set_to_none=True)
        q_loss_per_task.sum().backward()
        self.critic_opt.step()

        self.critic.requires_grad_(False)  # xi's step needs dQ1/da only, not critic weight grads
        with self.autocast(obs.device):
            with torch.no_grad():
                proposals = self.generator.decode(obs, batch["noise_actor"])
            perturbation_loss_per_task = -self.critic.q1(obs, self.perturb(obs, proposals)).mean(dim=(1, 2))
        self.perturbation_opt.zero_grad(set_to_none=True)
        perturbation_loss_per_task.sum().backward()
        self.perturbation_opt.step()
        self.critic.requires_grad_(True)

        with torch.no_grad():
            for target, online in ((self.critic_target, self.critic),
                                   (self.perturbation_target, self.perturbation)):
                torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), cfg.tau)
        return {"vae_loss": vae_loss_per_task.detach(), "q_loss": q_loss_per_task.detach(),
                "perturbation_loss": perturbation_loss_per_task.detach()}

    @torch.no_grad()
    def select_action(self, obs: torch.Tensor) -> torch.Tensor:
        """BCQ's policy for a batch of states per agent: [K, B, obs] -> [K, B, act]."""
        k, batch_size, n = obs.shape[0], obs.shape[1], self.config.act_candidates
        repeated = obs.repeat_interleave(n, dim=1)
        candidates = self.generator.decode(repeated, sample_latent(
            (k, batch_size * n, self.generator.latent_dim), obs.device))
        candidates = self.perturb(repeated, candidates)
        best = self.critic.q1(repeated, candidates).view(k, batch_size, n).argmax(-1)
        candidates = candidates.view(k, batch_size, n, self.act_dim)
        return candidates.gather(2, best[..., None, None].expand(-1, -1, 1, self.act_dim)).squeeze(2)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """[K * M, obs] observations, M consecutive rows per agent -> [K * M, act] actions."""
        device = next(self.critic.parameters()).device
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device).view(self.k, -1, self.obs_dim)
        return self.select_action(obs_t).reshape(-1, self.act_dim).cpu().numpy()


# --------------------------------------------------------------------------- data


class BatchSampler:
    """K fixed batches as preallocated tensors on the device, sampled independently per MDP."""

    def __init__(self, batches: list[dict[str, np.ndarray]], device="cpu"):
        sizes = [len(b["rewards"]) for b in batches]
        self.k, self.device = len(batches), device
        self.sizes = torch.as_tensor(sizes, device=device)
        self.data = {}
        for key in BUFFER_KEYS:
            width = 1 if batches[0][key].ndim == 1 else batches[0][key].shape[1]
            self.data[key] = torch.zeros(self.k, max(sizes), width, device=device)
            for k, batch in enumerate(batches):
                value = torch.as_tensor(np.asarray(batch[key], dtype=np.float32), device=device)
                self.data[key][k, : sizes[k]] = value.view(sizes[k], width)

    def sample(self, batch_size: int, config: BCQConfig, latent_dim: int) -> dict[str, torch.Tensor]:
        idx = (torch.rand(self.k, batch_size, device=self.device) * self.sizes[:, None]).long()
        batch = {key: value[torch.arange(self.k, device=self.device)[:, None], idx]
                 for key, value in self.data.items()}
        batch["noise_vae"] = torch.randn(self.k, batch_size, latent_dim, device=self.device)
        batch["noise_next"] = sample_latent(
            (self.k, batch_size * config.target_candidates, latent_dim), self.device)
        batch["noise_actor"] = sample_latent((self.k, batch_size, latent_dim), self.device)
        return batch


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


def train(batches: list[dict[str, np.ndarray]], max_action: float, config: BCQConfig, seed: int = 0,
          device: str = "cpu", progress: ProgressFn | None = None, progress_every: int = 500,
          checkpoint: CheckpointFn | None = None, resume: TrainingState | None = None) -> BCQ:
    """Train one BCQ per batch, all at once, for ``config.updates`` gradient steps each. From a
    ``resume`` state the training goes on to the very agents an uninterrupted one gives."""
    torch.manual_seed(seed)
    sampler = BatchSampler(batches, device)
    agent = BCQ(sampler.k, batches[0]["obs"].shape[1], batches[0]["actions"].shape[1], max_action,
                config).to(device)
    optimizers = {"generator_opt": agent.generator_opt, "perturbation_opt": agent.perturbation_opt,
                  "critic_opt": agent.critic_opt}
    schedules = {f"{name}_schedule": torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.updates)
                 for name, opt in optimizers.items()} if config.cosine_decay else {}
    parts = {"agent": agent, **optimizers, **schedules}
    first = 1 if resume is None else restore_training_state(parts, resume) + 1
    start = time.perf_counter()
    for update in range(first, config.updates + 1):
        losses = agent.update(sampler.sample(config.batch_size, config, agent.generator.latent_dim))
        for schedule in schedules.values():
            schedule.step()
        if update % progress_every == 0 or update == config.updates:
            if progress:  # the only host sync, once every `progress_every` updates
                progress(update, {"ups": (update - first + 1) / (time.perf_counter() - start),
                                  **{key: value.cpu().numpy() for key, value in losses.items()}})
            if checkpoint:
                checkpoint(update, lambda: training_state(parts, update))  # noqa: B023 (called at once)
    return agent


def evaluate(agent: BCQ, env_id: str, env_kwargs: list[dict], episodes: int, seed: int) -> np.ndarray:
    """Mean undiscounted return of agent k on MDP k: [K]."""
    envs = gym.vector.SyncVectorEnv([(lambda kw=kw: gym.make(env_id, **kw)) for kw in env_kwargs],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = envs.reset(seed=seed)
    returns, running = np.zeros((agent.k, episodes)), np.zeros(agent.k)
    finished = np.zeros(agent.k, dtype=int)
    while (finished < episodes).any():
        obs, rewards, terminations, truncations, _ = envs.step(agent.act(obs))
        running += rewards
        for k in np.flatnonzero(terminations | truncations):
            if finished[k] < episodes:
                returns[k, finished[k]] = running[k]
                finished[k] += 1
            running[k] = 0.0
    envs.close()
    return returns.mean(1)


# --------------------------------------------------------------------------- saving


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


def agent_bytes(agent: BCQ) -> bytes:
    """Weights as a safetensors file's bytes; the config and shapes travel in its metadata."""
    info = {"k": agent.k, "obs_dim": agent.obs_dim, "act_dim": agent.act_dim,
            "max_action": agent.max_action, "config": asdict(agent.config)}
    tensors = {name: t.detach().cpu().contiguous() for name, t in agent.state_dict().items()}
    return safetensors_bytes(tensors, metadata={"bcq": json.dumps(info)})


def save_agent(agent: BCQ, path: str | Path) -> None:
    write_atomic(Path(path), agent_bytes(agent))


def refuse_other_shapes(build: Callable[[], nn.Module], held: dict[str, tuple[int, ...]]) -> None:
    """Build the networks that a weights file's metadata describes on torch's meta device, which
    allocates nothing, and refuse the file unless they are exactly the tensors it holds: metadata
    that asks for huge layers is refused before anything of that size exists."""
    with torch.device("meta"):
        wanted = {name: tuple(t.shape) for name, t in build().state_dict().items()}
    if wanted != held:
        raise ValueError("its metadata describes other networks than the tensors it holds")


def load_agent(path: str | Path, device: str = "cpu") -> BCQ:
    """Rebuild the agents saved by ``save_agent``; a damaged file raises ValueError."""
    try:
        with safe_open(str(path), framework="pt") as f:
            info = json.loads(f.metadata()["bcq"])
            held = {name: tuple(f.get_slice(name).get_shape()) for name in f.keys()}
        build = lambda: BCQ(info["k"], info["obs_dim"], info["act_dim"], info["max_action"],  # noqa: E731
                            BCQConfig(**info["config"]))
        refuse_other_shapes(build, held)
        agent = build()
        agent.load_state_dict(load_file(str(path)))
    except Exception as e:  # safetensors, json and torch each raise their own kinds
        raise ValueError(f"{path}: not a readable BCQ weights file ({e})") from e
    return agent.to(device)


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Batched continuous BCQ on K batch files (.npz).")
    parser.add_argument("buffers", nargs="+", help=".npz batches with " + ", ".join(BUFFER_KEYS))
    parser.add_argument("--env-id", default=None, help="gymnasium id to evaluate on ('module:id' ok)")
    parser.add_argument("--env-kwargs", default=None,
                        help="JSON list of constructor keywords, one dict per batch, for evaluation")
    parser.add_argument("--max-action", type=float, default=1.0, help="action bound (|a| <= it)")
    parser.add_argument("--episodes", type=int, default=1, help="evaluation episodes per MDP")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default="bcq.safetensors", help="weights file to write")
    for f in fields(BCQConfig):
        # type=bool would read "False" as True
        kind = (lambda v: v.lower() in ("1", "true", "yes")) if isinstance(f.default, bool) else type(f.default)
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default,
                            choices=PRECISIONS if f.name == "precision" else None, help=f.metadata["help"])
    args = parser.parse_args(argv)
    config = BCQConfig(**{f.name: getattr(args, f.name) for f in fields(BCQConfig)})
    batches = [load_batch(p) for p in args.buffers]

    def report(update, info):
        print(f"update {update}: " + ", ".join(f"{k} {np.round(v, 3)}" for k, v in info.items()))

    agent = train(batches, args.max_action, config, args.seed, args.device, report)
    save_agent(agent, args.out)
    if args.env_id:
        env_kwargs = json.loads(args.env_kwargs) if args.env_kwargs else [{}] * agent.k
        print("eval return per MDP:", evaluate(agent, args.env_id, env_kwargs, args.episodes,
                                                args.seed + 10_000))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
