"""tiMe, phase 2: distil the per-MDP networks into one network conditioned on an MDP embedding.

Algorithm 1 of "Pre-training as Batch Meta Reinforcement Learning with tiMe", one minibatch at a
time. For each sampled transition (s_j, a_j, r_j, s'_j) of MDP j:

- a context of ``context_size`` other transitions of the same batch B_j goes through the set
  encoder f (permutation invariant, any context size) to give the MDP embedding M;
- the low-capacity model P(E(s_j, a_j), M) predicts s'_j and r_j (so M must carry the MDP);
- the super Q_S(s_j, a_j, M) regresses onto the teacher Q_j(s_j, a_j);
- with BCQ teachers, G_S(s_j, z, M) regresses onto G_j(s_j, z) for the same z, and
  xi_S(s_j, a, M) onto xi_j(s_j, a) with a = G_j(s_j, z).

Each loss term but the super-Q loss is rescaled to the super-Q loss's magnitude (appendix B).
Acting is zero-shot: no parameter update at test time; the embedding is zero at the start of an
episode and afterwards is f of the episode's latest ``context_size`` transitions. With BCQ
teachers the policy is BCQ's (propose with G_S, perturb with xi_S, argmax Q_S); with Batch SAC
teachers (the toy) it is random shooting: the argmax of Q_S over uniformly random actions.

Minibatches are stratified: ``batch_per_task`` transitions from every train MDP, so each batched
teacher evaluates its own slice in one call. That is Algorithm 1's "pick an MDP j at random" with
the MDPs drawn evenly.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from safetensors.torch import load_file, save_file

import bcq
import sac


def _doc(default, help: str):
    return field(default=default, metadata={"help": help})


@dataclass
class TiMeConfig:
    """Hyperparameters of the distillation (the toy's sizes from appendix B by default)."""

    updates: int = _doc(10_000, "gradient steps")
    batch_per_task: int = _doc(32, "transitions from every train MDP in each minibatch")
    lr: float = _doc(3e-4, "Adam learning rate")
    cosine_decay: bool = _doc(False, "anneal the learning rate to zero over the updates (cosine)")
    context_size: int = _doc(1, "transitions in a context, for training and at test time")
    embedding_dim: int = _doc(32, "size of the inferred MDP embedding M")
    encoder_layers: int = _doc(1, "hidden layers of the set encoder f")
    encoder_width: int = _doc(256, "width of f's hidden layers")
    state_action_layers: int = _doc(1, "hidden layers of E(s, a)")
    state_action_width: int = _doc(256, "width of E's hidden layers")
    state_action_dim: int = _doc(256, "size of E's output")
    model_layers: int = _doc(1, "hidden layers of the low-capacity predictor P")
    model_width: int = _doc(256, "width of P's hidden layers")
    q_layers: int = _doc(2, "hidden layers of the super Q_S")
    q_width: int = _doc(256, "width of Q_S's hidden layers")
    generator_layers: int = _doc(3, "hidden layers of the super generator G_S (BCQ teachers)")
    generator_width: int = _doc(256, "width of G_S's hidden layers")
    perturbation_layers: int = _doc(3, "hidden layers of the super perturbation xi_S (BCQ teachers)")
    perturbation_width: int = _doc(256, "width of xi_S's hidden layers")
    rescale_losses: bool = _doc(True, "scale every loss term to the super-Q loss's magnitude")
    empty_context_fraction: float = _doc(0.0, "share of samples trained with an empty context (the zero "
                                              "embedding that starts every test episode)")
    shooting_candidates: int = _doc(100, "random actions per step when acting by random shooting")
    act_candidates: int = _doc(10, "G_S proposals per step when acting BCQ's way")
    phi: float = _doc(0.05, "largest perturbation of xi_S, as a fraction of the action range")


def mlp(n_in: int, width: int, layers: int, n_out: int) -> nn.Sequential:
    sizes = [n_in] + [width] * layers + [n_out]
    modules: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        modules.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            modules.append(nn.ReLU())
    return nn.Sequential(*modules)


class ContextEncoder(nn.Module):
    """f: a set of transitions -> MDP embedding. Mean pooling of per-transition features makes it
    invariant to the order of the context and defined for any context size."""

    def __init__(self, transition_dim: int, config: TiMeConfig):
        super().__init__()
        self.net = mlp(transition_dim, config.encoder_width, config.encoder_layers, config.embedding_dim)

    def forward(self, context: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """[N, C, transition] (+ mask [N, C], 1 for real entries) -> [N, embedding]; an empty
        context (all mask zero) gives the zero embedding."""
        features = self.net(context)
        if mask is None:
            return features.mean(1)
        mask = mask.unsqueeze(-1)
        return (features * mask).sum(1) / mask.sum(1).clamp(min=1)


class TiMe(nn.Module):
    """f, E, P, Q_S and, for BCQ teachers, G_S and xi_S.

    Inputs are standardised with the train data's statistics and Q_S predicts standardised
    values: teacher values are O(100) while the differences between actions that acting relies
    on are O(1), and a regression on raw targets blurs exactly those differences."""

    def __init__(self, obs_dim: int, act_dim: int, max_action: float, config: TiMeConfig,
                 bcq_heads: bool, latent_dim: int = 0):
        super().__init__()
        c = config
        self.obs_dim, self.act_dim, self.max_action, self.config = obs_dim, act_dim, float(max_action), c
        self.bcq_heads, self.latent_dim = bcq_heads, latent_dim
        self.transition_dim = 2 * obs_dim + act_dim + 1  # (s, a, r, s')
        m = c.embedding_dim
        self.register_buffer("transition_mean", torch.zeros(self.transition_dim))
        self.register_buffer("transition_std", torch.ones(self.transition_dim))
        self.register_buffer("q_mean", torch.zeros(()))
        self.register_buffer("q_std", torch.ones(()))
        self.context_encoder = ContextEncoder(self.transition_dim, c)
        self.state_action_encoder = mlp(obs_dim + act_dim, c.state_action_width, c.state_action_layers,
                                        c.state_action_dim)
        self.model = mlp(c.state_action_dim + m, c.model_width, c.model_layers, obs_dim + 1)
        self.super_q = mlp(obs_dim + act_dim + m, c.q_width, c.q_layers, 1)
        if bcq_heads:
            self.super_generator = mlp(obs_dim + latent_dim + m, c.generator_width, c.generator_layers,
                                       act_dim)
            self.super_perturbation = mlp(obs_dim + act_dim + m, c.perturbation_width,
                                          c.perturbation_layers, act_dim)

    def fit_normalization(self, transitions: torch.Tensor, teacher_q: torch.Tensor) -> None:
        self.transition_mean.copy_(transitions.mean(0))
        self.transition_std.copy_(transitions.std(0).clamp(min=1e-3))
        self.q_mean.copy_(teacher_q.mean())
        self.q_std.copy_(teacher_q.std().clamp(min=1e-3))

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.transition_mean[: self.obs_dim]) / self.transition_std[: self.obs_dim]

    def embed(self, context: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """M = f(context): [N, C, transition] (+ mask [N, C]) -> [N, embedding]."""
        return self.context_encoder((context - self.transition_mean) / self.transition_std, mask)

    def q_normalized(self, obs, actions, embedding):
        return self.super_q(torch.cat([self.normalize_obs(obs), actions, embedding], -1))

    def q(self, obs, actions, embedding):
        return self.q_mean + self.q_std * self.q_normalized(obs, actions, embedding)

    def generate(self, obs, z, embedding):
        x = torch.cat([self.normalize_obs(obs), z, embedding], -1)
        return self.max_action * torch.tanh(self.super_generator(x))

    def perturbation(self, obs, actions, embedding):
        limit = self.config.phi * self.max_action
        x = torch.cat([self.normalize_obs(obs), actions, embedding], -1)
        return limit * torch.tanh(self.super_perturbation(x))

    def predict_normalized(self, obs, actions, embedding):
        """P(E(s, a), M) -> standardised (s', r)."""
        features = self.state_action_encoder(torch.cat([self.normalize_obs(obs), actions], -1))
        out = self.model(torch.cat([features, embedding], -1))
        return out[..., :-1], out[..., -1:]


# --------------------------------------------------------------------------- teachers


class Teachers:
    """The K phase-1 agents behind one interface: BCQ (Q1, G, xi) or Batch SAC (min of twin Q)."""

    def __init__(self, agent: bcq.BCQ | sac.SAC):
        self.agent = agent
        self.is_bcq = isinstance(agent, bcq.BCQ)
        self.k = agent.k

    def q(self, obs, actions):
        if self.is_bcq:
            return self.agent.critic.q1(obs, actions)
        return self.agent.critic(obs, actions).min(0).values

    def generate(self, obs, z):
        return self.agent.generator.decode(obs, z)

    def perturbation(self, obs, actions):
        return self.agent.perturbation(obs, actions)

    def act(self, obs: np.ndarray, rows: list[int]) -> np.ndarray:
        """Teacher ``rows[i]`` acts on ``obs[i]`` (each teacher in its own MDP's env)."""
        full = np.zeros((self.k, self.agent.obs_dim), dtype=np.float32)
        full[rows] = obs
        actions = self.agent.act(full, deterministic=True) if not self.is_bcq else self.agent.act(full)
        return actions[rows]


def load_teachers(path: str | Path, device: str = "cpu") -> Teachers:
    """Teachers from a bcq.py or sac.py weights file (safetensors), whichever it is."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            kind = "bcq" if "bcq" in (f.metadata() or {}) else "sac"
    except Exception as e:
        raise ValueError(f"{path}: not a readable weights file ({e})") from e
    agent = bcq.load_agent(path, device) if kind == "bcq" else sac.load_agent(path, device)
    agent.requires_grad_(False)
    return Teachers(agent)


# --------------------------------------------------------------------------- training


class ContextSampler:
    """The K train batches on the device; draws transitions with a context from the same MDP."""

    def __init__(self, batches: list[dict[str, np.ndarray]], device="cpu"):
        self.buffers = bcq.BatchSampler(batches, device)
        self.k, self.device = self.buffers.k, device
        self.sizes = self.buffers.sizes
        data = self.buffers.data
        self.transitions = torch.cat([data["obs"], data["actions"], data["rewards"], data["next_obs"]], -1)

    def sample(self, batch_per_task: int, context_size: int) -> dict[str, torch.Tensor]:
        k, b, c = self.k, batch_per_task, context_size
        rows = torch.arange(k, device=self.device)
        idx = (torch.rand(k, b, device=self.device) * self.sizes[:, None]).long()
        # The context excludes the transition itself: draw among the other size-1 and skip it.
        ctx = (torch.rand(k, b, c, device=self.device) * (self.sizes[:, None, None] - 1)).long()
        ctx = ctx + (ctx >= idx[..., None]).long()
        data = self.buffers.data
        batch = {key: data[key][rows[:, None], idx] for key in ("obs", "actions", "rewards", "next_obs")}
        batch["context"] = self.transitions[rows[:, None, None], ctx]
        return batch


ProgressFn = Callable[[int, dict], None]


def loss_terms(model: TiMe, teachers: Teachers, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The terms of L in Algorithm 1, each a mean over the minibatch (values and predictions of
    s', r in standardised units)."""
    k, b = batch["obs"].shape[:2]
    flat = lambda x: x.reshape(k * b, -1)  # noqa: E731
    obs, actions = flat(batch["obs"]), flat(batch["actions"])
    context = batch["context"].reshape(k * b, *batch["context"].shape[2:])
    # Test episodes start from the zero embedding of an empty context; optionally train on it
    # too, so that Q_S learns what it means (the value averaged over the train MDPs).
    keep = (torch.rand(k * b, 1, device=obs.device) >= model.config.empty_context_fraction).float()
    embedding = model.embed(context, keep.expand(-1, context.shape[1]))
    next_obs_hat, reward_hat = model.predict_normalized(obs, actions, embedding)
    mean, std, d = model.transition_mean, model.transition_std, model.obs_dim
    with torch.no_grad():
        teacher_q = (flat(teachers.q(batch["obs"], batch["actions"])) - model.q_mean) / model.q_std
    terms = {
        "q": (model.q_normalized(obs, actions, embedding) - teacher_q).pow(2).mean(),
        "next_obs": (next_obs_hat - (flat(batch["next_obs"]) - mean[-d:]) / std[-d:]).pow(2).sum(-1).mean(),
        "reward": (reward_hat - (flat(batch["rewards"]) - mean[-d - 1]) / std[-d - 1]).pow(2).mean(),
    }
    if model.bcq_heads:
        z = bcq.sample_latent((k, b, model.latent_dim), obs.device)
        with torch.no_grad():
            teacher_action = teachers.generate(batch["obs"], z)
            teacher_perturbation = flat(teachers.perturbation(batch["obs"], teacher_action))
        terms["generator"] = (model.generate(obs, flat(z), embedding) - flat(teacher_action)).pow(2).sum(-1).mean()
        terms["perturbation"] = (model.perturbation(obs, flat(teacher_action), embedding)
                                 - teacher_perturbation).pow(2).sum(-1).mean()
    return terms


def train(batches: list[dict[str, np.ndarray]], teachers: Teachers, max_action: float,
          config: TiMeConfig, seed: int = 0, device: str = "cpu", progress: ProgressFn | None = None,
          progress_every: int = 500) -> TiMe:
    """Distil the K teachers into one TiMe model (Algorithm 1, lines 2-13)."""
    torch.manual_seed(seed)
    if len(batches) != teachers.k:
        raise ValueError(f"{len(batches)} batches but {teachers.k} teachers")
    sampler = ContextSampler(batches, device)
    obs_dim, act_dim = batches[0]["obs"].shape[1], batches[0]["actions"].shape[1]
    latent_dim = teachers.agent.generator.latent_dim if teachers.is_bcq else 0
    if teachers.is_bcq:  # xi_S must be able to reach every correction xi_j makes
        config = replace(config, phi=teachers.agent.config.phi)
    model = TiMe(obs_dim, act_dim, max_action, config, teachers.is_bcq, latent_dim).to(device)
    with torch.no_grad():
        stats = sampler.sample(max(1, 20_000 // sampler.k), 1)
        transitions = torch.cat([stats[key] for key in ("obs", "actions", "rewards", "next_obs")], -1)
        model.fit_normalization(transitions.flatten(0, 1), teachers.q(stats["obs"], stats["actions"]).flatten())
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.updates) if config.cosine_decay else None
    start = time.perf_counter()
    for update in range(1, config.updates + 1):
        terms = loss_terms(model, teachers, sampler.sample(config.batch_per_task, config.context_size))
        loss = terms["q"]
        for name, term in terms.items():
            if name != "q":
                scale = (terms["q"] / term.clamp(min=1e-8)).detach() if config.rescale_losses else 1.0
                loss = loss + scale * term
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if schedule:
            schedule.step()
        if progress and (update % progress_every == 0 or update == config.updates):
            progress(update, {"ups": update / (time.perf_counter() - start),
                              **{name: float(term.detach()) for name, term in terms.items()}})
    return model


# --------------------------------------------------------------------------- zero-shot acting


class ZeroShotAgent:
    """tiMe at meta-test on N envs at once: weights frozen, one context per env, emptied at the
    start of every episode (so the first action of an episode uses the zero embedding)."""

    def __init__(self, model: TiMe, n_envs: int, seed: int = 0):
        self.model, self.n = model, n_envs
        self.device = next(model.parameters()).device
        c = model.config.context_size
        self.context = torch.zeros(n_envs, c, model.transition_dim, device=self.device)
        self.mask = torch.zeros(n_envs, c, device=self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)  # candidate actions
        self.last_embedding: torch.Tensor | None = None

    @torch.no_grad()
    def embedding(self) -> torch.Tensor:
        return self.model.embed(self.context, self.mask)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        model, cfg = self.model, self.model.config
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        embedding = self.embedding()
        self.last_embedding = embedding  # what this action was conditioned on, for the report's figure
        n = cfg.act_candidates if model.bcq_heads else cfg.shooting_candidates
        repeat = lambda x: x[:, None].expand(-1, n, -1)  # noqa: E731
        if model.bcq_heads:
            z = torch.randn(self.n, n, model.latent_dim, generator=self.generator,
                            device=self.device).clamp(-0.5, 0.5)
            candidates = model.generate(repeat(obs_t), z, repeat(embedding))
            candidates = (candidates + model.perturbation(repeat(obs_t), candidates, repeat(embedding))
                          ).clamp(-model.max_action, model.max_action)
        else:
            uniform = torch.rand(self.n, n, model.act_dim, generator=self.generator, device=self.device)
            candidates = model.max_action * (2 * uniform - 1)
        values = model.q(repeat(obs_t), candidates, repeat(embedding)).squeeze(-1)
        return candidates[torch.arange(self.n), values.argmax(1)].cpu().numpy()

    def observe(self, obs, actions, rewards, next_obs, episode_over) -> None:
        """Push each env's newest transition into its context; forget it when the episode ended."""
        transition = np.concatenate([obs, actions, np.asarray(rewards)[:, None], next_obs], 1)
        self.context = torch.roll(self.context, 1, dims=1)
        self.mask = torch.roll(self.mask, 1, dims=1)
        self.context[:, 0] = torch.as_tensor(transition, dtype=torch.float32, device=self.device)
        self.mask[:, 0] = 1.0
        over = torch.as_tensor(np.asarray(episode_over), device=self.device)
        self.mask[over] = 0.0


class FixedPolicy:
    """A memoryless policy (teachers, baselines, random) in the same interface."""

    def __init__(self, act: Callable[[np.ndarray], np.ndarray]):
        self.act = act

    def observe(self, *args) -> None:
        pass


def run_episodes(policy, env_id: str, env_kwargs: list[dict], episodes: int, seed: int,
                 gamma: float = 0.99) -> dict:
    """Roll ``policy`` out on N MDPs stepped together, ``episodes`` episodes each. Returns
    undiscounted and discounted returns [N, episodes], each env's first-episode trajectory of
    observations and, where the env reports it, the mean forward velocity [N, episodes]."""
    envs = gym.vector.SyncVectorEnv([(lambda kw=kw: gym.make(env_id, **kw)) for kw in env_kwargs],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    n = len(env_kwargs)
    obs, _ = envs.reset(seed=seed)
    returns, discounted, velocities = (np.zeros((n, episodes)) for _ in range(3))
    running, running_discounted, speed, steps = (np.zeros(n) for _ in range(4))
    finished = np.zeros(n, dtype=int)
    trajectories = [[obs[i].copy()] for i in range(n)]
    has_velocity = False
    while (finished < episodes).any():
        actions = policy.act(obs)
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        over = terminations | truncations
        true_next = next_obs.copy()
        if "_final_obs" in infos:
            for i in np.flatnonzero(infos["_final_obs"]):
                true_next[i] = infos["final_obs"][i]
        policy.observe(obs, actions, rewards, true_next, over)
        running += rewards
        running_discounted += gamma ** steps * rewards
        steps += 1
        # An env that just ended reports its last step in final_info (SAME_STEP autoreset).
        velocity = np.asarray(infos.get("x_velocity", np.zeros(n)), dtype=np.float64)
        final = infos.get("final_info", {})
        if "x_velocity" in final:
            velocity = np.where(final["_x_velocity"], final["x_velocity"], velocity)
            has_velocity = True
        has_velocity = has_velocity or "x_velocity" in infos
        speed += velocity
        for i in range(n):
            if finished[i] == 0:
                trajectories[i].append(true_next[i].copy())
            if over[i]:
                if finished[i] < episodes:
                    e = finished[i]
                    returns[i, e], discounted[i, e] = running[i], running_discounted[i]
                    velocities[i, e] = speed[i] / steps[i]
                    finished[i] += 1
                running[i] = running_discounted[i] = speed[i] = steps[i] = 0.0
        obs = next_obs
    envs.close()
    out = {"returns": returns, "discounted_returns": discounted,
           "trajectories": [np.asarray(t) for t in trajectories]}
    if has_velocity:
        out["mean_velocity"] = velocities
    return out


# --------------------------------------------------------------------------- saving


def save_model(model: TiMe, path: str | Path, metadata: dict | None = None) -> None:
    """Weights as safetensors (atomic); config and shapes in the file's metadata."""
    path = Path(path)
    info = {"obs_dim": model.obs_dim, "act_dim": model.act_dim, "max_action": model.max_action,
            "bcq_heads": model.bcq_heads, "latent_dim": model.latent_dim, "config": asdict(model.config),
            **(metadata or {})}
    tensors = {name: t.detach().cpu().contiguous() for name, t in model.state_dict().items()}
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata={"time": json.dumps(info)})
    os.replace(tmp, path)


def load_model(path: str | Path, device: str = "cpu") -> TiMe:
    """Rebuild a model saved by ``save_model``; a damaged file raises ValueError."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            info = json.loads(f.metadata()["time"])
        model = TiMe(info["obs_dim"], info["act_dim"], info["max_action"], TiMeConfig(**info["config"]),
                     info["bcq_heads"], info["latent_dim"])
        model.load_state_dict(load_file(str(path)))
    except Exception as e:  # safetensors, json and torch each raise their own kinds
        raise ValueError(f"{path}: not a readable tiMe weights file ({e})") from e
    return model.to(device).eval()


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="tiMe: distil per-MDP teachers (bcq.py or sac.py "
                                                 "weights) into one MDP-conditioned network.")
    parser.add_argument("buffers", nargs="+", help="the K train batches (.npz), in the teachers' order")
    parser.add_argument("--teachers", required=True, help="K-task weights file from bcq.py or sac.py")
    parser.add_argument("--max-action", type=float, default=1.0, help="action bound (|a| <= it)")
    parser.add_argument("--env-id", default=None, help="gymnasium id for a zero-shot test ('module:id' ok)")
    parser.add_argument("--env-kwargs", default="[{}]", help="JSON list of test MDPs' keywords")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default="time.safetensors", help="weights file to write")
    for f in fields(TiMeConfig):
        kind = (lambda v: v.lower() in ("1", "true", "yes")) if isinstance(f.default, bool) else type(f.default)
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default,
                            help=f.metadata["help"])
    args = parser.parse_args(argv)
    config = TiMeConfig(**{f.name: getattr(args, f.name) for f in fields(TiMeConfig)})
    batches = [bcq.load_batch(p) for p in args.buffers]
    teachers = load_teachers(args.teachers, args.device)

    def report(update, info):
        print(f"update {update}: " + ", ".join(f"{k} {v:.4g}" for k, v in info.items()))

    model = train(batches, teachers, args.max_action, config, args.seed, args.device, report)
    save_model(model, args.out)
    if args.env_id:
        env_kwargs = json.loads(args.env_kwargs)
        result = run_episodes(ZeroShotAgent(model, len(env_kwargs)), args.env_id, env_kwargs,
                              args.episodes, args.seed + 20_000)
        print("zero-shot return per MDP:", result["returns"].mean(1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
