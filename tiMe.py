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
episode and afterwards is f of the episode's latest ``test_context_size`` transitions, or of all
of them (``test_context``). With BCQ teachers the policy is BCQ's (propose with G_S, perturb with
xi_S, argmax Q_S), and with ``act_nearest`` G_S also proposes at the train MDPs' embeddings
nearest M (kept with the model when the training ends) once the episode has ``act_nearest_after``
transitions (not in the paper); with Batch SAC teachers
(the toy) it is random shooting: the argmax of Q_S over uniformly random actions.

Minibatches are stratified, ``batch_per_task`` transitions from every train MDP, so each batched
teacher evaluates its own slice in one call: Algorithm 1's "pick an MDP j at random", drawn evenly.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from safetensors import safe_open
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

import bcq
import sac


def _doc(default, help: str):
    return field(default=default, metadata={"help": help})


TEST_CONTEXTS = ("recent", "episode")


@dataclass
class TiMeConfig:
    """Hyperparameters of the distillation (the toy's sizes from appendix B by default)."""

    updates: int = _doc(10_000, "gradient steps")
    batch_per_task: int = _doc(32, "transitions from every train MDP in each minibatch")
    lr: float = _doc(3e-4, "Adam learning rate")
    cosine_decay: bool = _doc(False, "anneal the learning rate to zero over the updates (cosine)")
    context_size: int = _doc(1, "transitions in a training context (and at test, with test_context 'recent')")
    test_context: str = _doc("recent", "the context at test: 'recent' (the last test_context_size transitions of "
                                       "the episode) or 'episode' (all of them, pooled by f's mean)")
    test_context_size: int = _doc(0, "with test_context 'recent': how many of the episode's last transitions "
                                     "(0: context_size)")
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
    ranking_loss: bool = _doc(False, "also fit Q_S's differences between candidate actions at a state to Q_j's "
                                     "(not in the paper; docs/presets.md)")
    ranking_candidates: int = _doc(10, "candidate actions per state in the ranking loss, drawn as the teachers act")
    empty_context_fraction: float = _doc(0.0, "share of samples trained with an empty context, the zero "
                                              "embedding that opens a test episode (not in the paper)")
    shooting_candidates: int = _doc(100, "random actions per step when acting by random shooting")
    act_candidates: int = _doc(10, "G_S proposals per step when acting BCQ's way")
    act_nearest: int = _doc(0, "when acting BCQ's way, G_S also proposes at the embeddings of this many train MDPs "
                               "nearest the inferred one (all of them, if fewer), an equal share of act_candidates "
                               "at each, all ranked at the inferred one (not in the paper; docs/presets.md)")
    act_nearest_after: int = _doc(1, "act_nearest proposes at the train MDPs only once the episode has this many "
                                     "transitions (1: not at the zero embedding; not in the paper; docs/presets.md)")
    phi: float = _doc(0.05, "largest perturbation of xi_S, a fraction of max_action (BCQ teachers set theirs)")
    holdout_fraction: float = _doc(0.02, "share of each MDP's transitions the pipeline holds out of training, "
                                         "to measure the fidelity to the teachers on")
    precision: str = _doc("fp32", "fp32, or bf16: the heads' hidden layers under bfloat16 autocast")

    @property
    def recent_context_size(self) -> int:
        """How many of the episode's last transitions tiMe acts on with test_context 'recent'."""
        return self.test_context_size or self.context_size

    def __post_init__(self):
        if self.precision not in sac.PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(sac.PRECISIONS)}, got {self.precision!r}")
        if self.ranking_candidates < 2:
            raise ValueError(f"ranking_candidates must be at least 2 (it ranks them), got {self.ranking_candidates}")
        if not 0 <= self.act_nearest < self.act_candidates:
            raise ValueError(f"act_nearest must be in [0, act_candidates), got {self.act_nearest}")
        if self.act_nearest_after < 0:
            raise ValueError(f"act_nearest_after must be >= 0, got {self.act_nearest_after}")
        if self.test_context_size < 0:
            raise ValueError(f"test_context_size must be >= 0, got {self.test_context_size}")
        if self.test_context not in TEST_CONTEXTS:
            raise ValueError(f"test_context must be one of {', '.join(TEST_CONTEXTS)}, got {self.test_context!r}")
        if not 0 <= self.holdout_fraction < 1:
            raise ValueError(f"holdout_fraction must be in [0, 1), got {self.holdout_fraction}")


def mlp(n_in: int, width: int, layers: int, n_out: int) -> nn.Sequential:
    sizes = [n_in] + [width] * layers + [n_out]
    modules: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        modules.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            modules.append(nn.ReLU())
    return nn.Sequential(*modules)


def head(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """An MLP whose output layer runs in float32 under bf16 autocast: Q_S's standardised values are
    O(1) and the gaps between candidate actions that acting ranks are O(0.01), finer than bf16's
    spacing of 0.008 near 1."""
    for layer in net[:-1]:
        x = layer(x)
    with torch.autocast(x.device.type, enabled=False):
        return net[-1](x.float())


class ContextEncoder(nn.Module):
    """f: a set of transitions -> MDP embedding. Mean pooling of per-transition features makes it
    invariant to the order of the context and defined for any context size."""

    def __init__(self, transition_dim: int, config: TiMeConfig):
        super().__init__()
        self.net = mlp(transition_dim, config.encoder_width, config.encoder_layers, config.embedding_dim)

    def forward(self, context: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """[N, C, transition] (+ mask [N, C], 1 for real entries) -> [N, embedding]; an empty
        context (all mask zero) gives the zero embedding."""
        features = head(self.net, context)
        if mask is None:
            return features.mean(1)
        mask = mask.unsqueeze(-1)
        return (features * mask).sum(1) / mask.sum(1).clamp(min=1)


def transition_layout(obs_dim: int, act_dim: int) -> dict[str, slice]:
    """Where s, a, r and s' sit in a transition vector (s, a, r, s')."""
    return {"obs": slice(0, obs_dim), "actions": slice(obs_dim, obs_dim + act_dim),
            "rewards": slice(obs_dim + act_dim, obs_dim + act_dim + 1),
            "next_obs": slice(obs_dim + act_dim + 1, 2 * obs_dim + act_dim + 1)}


class TiMe(nn.Module):
    """f, E, P, Q_S and, for BCQ teachers, G_S and xi_S.

    Inputs are standardised with the train data's statistics and Q_S predicts standardised
    values: teacher values are O(100) while the differences between actions that acting relies
    on are O(1), and a regression on raw targets blurs exactly those differences."""

    def __init__(self, obs_dim: int, act_dim: int, max_action: float, config: TiMeConfig,
                 bcq_heads: bool, latent_dim: int = 0, train_mdps: int = 0):
        super().__init__()
        c = config
        self.obs_dim, self.act_dim, self.max_action, self.config = obs_dim, act_dim, float(max_action), c
        self.bcq_heads, self.latent_dim = bcq_heads, latent_dim
        self.layout = transition_layout(obs_dim, act_dim)
        self.transition_dim = 2 * obs_dim + act_dim + 1
        m = c.embedding_dim
        self.register_buffer("transition_mean", torch.zeros(self.transition_dim))
        self.register_buffer("transition_std", torch.ones(self.transition_dim))
        self.register_buffer("q_mean", torch.zeros(()))
        self.register_buffer("q_std", torch.ones(()))
        # each train MDP's mean embedding, set when the training ends (act_nearest proposes there): None,
        # and not saved, before then (so a checkpoint holds none) and in models saved before it existed
        self.register_buffer("train_embeddings", torch.zeros(train_mdps, m) if train_mdps else None)
        self.context_encoder = ContextEncoder(self.transition_dim, c)
        self.state_action_encoder = mlp(obs_dim + act_dim, c.state_action_width, c.state_action_layers,
                                        c.state_action_dim)
        self.predictor = mlp(c.state_action_dim + m, c.model_width, c.model_layers, obs_dim + 1)
        self.super_q = mlp(obs_dim + act_dim + m, c.q_width, c.q_layers, 1)
        if bcq_heads:
            self.super_generator = mlp(obs_dim + latent_dim + m, c.generator_width, c.generator_layers, act_dim)
            self.super_perturbation = mlp(obs_dim + act_dim + m, c.perturbation_width, c.perturbation_layers, act_dim)

    def fit_normalization(self, transitions: torch.Tensor, teacher_q: torch.Tensor | None = None) -> None:
        """The train data's statistics; Q_S's too given the teachers' values (else it predicts raw values)."""
        self.transition_mean.copy_(transitions.mean(0))
        self.transition_std.copy_(transitions.std(0).clamp(min=1e-3))
        if teacher_q is not None:
            self.q_mean.copy_(teacher_q.mean())
            self.q_std.copy_(teacher_q.std().clamp(min=1e-3))

    def standardize(self, x: torch.Tensor, part: str) -> torch.Tensor:
        """One part of the (s, a, r, s') layout in the train data's standard units."""
        where = self.layout[part]
        return (x - self.transition_mean[where]) / self.transition_std[where]

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return self.standardize(obs, "obs")

    def embed(self, context: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """M = f(context): [N, C, transition] (+ mask [N, C]) -> [N, embedding]."""
        return self.context_encoder((context - self.transition_mean) / self.transition_std, mask)

    def q_normalized(self, obs, actions, embedding):
        return head(self.super_q, torch.cat([self.normalize_obs(obs), actions, embedding], -1))

    def q(self, obs, actions, embedding):
        return self.q_mean + self.q_std * self.q_normalized(obs, actions, embedding)

    def generate(self, obs, z, embedding):
        x = torch.cat([self.normalize_obs(obs), z, embedding], -1)
        return self.max_action * torch.tanh(head(self.super_generator, x))

    def perturbation(self, obs, actions, embedding):
        limit = self.config.phi * self.max_action
        x = torch.cat([self.normalize_obs(obs), actions, embedding], -1)
        return limit * torch.tanh(head(self.super_perturbation, x))

    def predict_normalized(self, obs, actions, embedding):
        """P(E(s, a), M) -> standardised (s', r)."""
        features = self.state_action_encoder(torch.cat([self.normalize_obs(obs), actions], -1))
        out = head(self.predictor, torch.cat([features, embedding], -1))
        return out[..., :-1], out[..., -1:]

    @property
    def train_mdps(self) -> int:
        """How many train MDPs' embeddings the model holds (0 before its training ends)."""
        return 0 if self.train_embeddings is None else len(self.train_embeddings)

    def require_train_embeddings(self) -> None:
        """Acting with act_nearest needs the train MDPs' embeddings; a ValueError if the model has none."""
        if self.bcq_heads and self.config.act_nearest and not self.train_mdps:
            raise ValueError(f"act_nearest {self.config.act_nearest}, but the model holds no train MDPs' "
                             "embeddings (it was saved before it kept them)")

    def autocast(self):
        return torch.autocast(self.transition_mean.device.type, torch.bfloat16,
                              enabled=self.config.precision == "bf16")


# --------------------------------------------------------------------------- teachers


class Teachers:
    """The K phase-1 agents behind one interface: BCQ (Q1, G, xi) or Batch SAC (min of twin Q).
    Every call takes [K, B, ...] inputs, row k for teacher k."""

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
    """The K train batches on the device; draws transitions with a context from the same MDP. Given
    the teachers, it also holds Q_j at every transition's (s, a), a target that never changes."""

    def __init__(self, batches: list[dict[str, np.ndarray]], device="cpu", teachers: Teachers | None = None):
        buffers = bcq.BatchSampler(batches, device)
        self.k, self.device, self.sizes = buffers.k, device, buffers.sizes
        data = buffers.data
        self.obs_dim, self.act_dim = data["obs"].shape[-1], data["actions"].shape[-1]
        self.layout = transition_layout(self.obs_dim, self.act_dim)
        self.transitions = torch.cat([data["obs"], data["actions"], data["rewards"], data["next_obs"]], -1)
        self.terminations = data["terminations"]
        self.teacher_q = None if teachers is None else self.teacher_values(teachers)

    @torch.no_grad()
    def teacher_values(self, teachers: Teachers, chunk: int = 8192) -> torch.Tensor:
        obs, actions = self.transitions[..., self.layout["obs"]], self.transitions[..., self.layout["actions"]]
        return torch.cat([teachers.q(obs[:, i:i + chunk], actions[:, i:i + chunk])
                          for i in range(0, obs.shape[1], chunk)], 1)

    def sample(self, batch_per_task: int, context_size: int) -> dict[str, torch.Tensor]:
        """``batch_per_task`` transitions of every MDP (and whether each ended its episode), each with a
        context of ``context_size`` others drawn anywhere in the same batch."""
        k, b, c = self.k, batch_per_task, context_size
        rows = torch.arange(k, device=self.device)
        idx = (torch.rand(k, b, device=self.device) * self.sizes[:, None]).long()
        picked = self.transitions[rows[:, None], idx]
        batch = {part: picked[..., where] for part, where in self.layout.items()}
        batch["terminations"] = self.terminations[rows[:, None], idx]
        # The context excludes the transition itself: draw among the other size-1 and skip it.
        ctx = (torch.rand(k, b, c, device=self.device) * (self.sizes[:, None, None] - 1)).long()
        ctx = ctx + (ctx >= idx[..., None]).long()
        batch["context"] = self.transitions[rows[:, None, None], ctx]
        if self.teacher_q is not None:
            batch["teacher_q"] = self.teacher_q[rows[:, None], idx]
        return batch


def centred(values: torch.Tensor) -> torch.Tensor:
    """Values of candidate actions [N, n] less their mean at each state: what an argmax sees."""
    return values - values.mean(-1, keepdim=True)


def teacher_candidates(teachers: Teachers, obs: torch.Tensor, max_action: float,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """The actions each teacher's policy chooses among at ``obs`` [K, B, obs]: BCQ's proposals (G_j,
    then xi_j), or uniform random ones for random shooting."""
    shape = obs.shape[:2]
    if not teachers.is_bcq:
        return max_action * (2 * torch.rand(*shape, teachers.agent.act_dim, generator=generator,
                                            device=obs.device) - 1)
    z = bcq.sample_latent((*shape, teachers.agent.generator.latent_dim), obs.device, generator)
    candidates = teachers.generate(obs, z)
    return (candidates + teachers.perturbation(obs, candidates)).clamp(-max_action, max_action)


def context_mask(config: TiMeConfig, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Which entries of each training context f sees: [K * B, C], 1 for seen. A test episode starts
    from the zero embedding of an empty context and its context grows by one transition a step;
    optionally train on empty contexts too (``empty_context_fraction``), so that Q_S learns what the
    zero embedding means (the value averaged over the train MDPs)."""
    k, b, c = batch["context"].shape[:3]
    device = batch["context"].device
    return (torch.rand(k * b, 1, device=device) >= config.empty_context_fraction).float().expand(-1, c)


def loss_terms(model: TiMe, teachers: Teachers, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The terms of L in Algorithm 1, each a mean over the minibatch (values and predictions of
    s', r in standardised units). Q_j(s, a) comes from ``batch["teacher_q"]`` where the sampler
    precomputed it."""
    k, b = batch["obs"].shape[:2]
    flat = lambda x: x.reshape(k * b, -1)  # noqa: E731
    obs, actions = flat(batch["obs"]), flat(batch["actions"])
    context = batch["context"].reshape(k * b, *batch["context"].shape[2:])
    with model.autocast():
        embedding = model.embed(context, context_mask(model.config, batch))
        next_obs_hat, reward_hat = model.predict_normalized(obs, actions, embedding)
        with torch.no_grad():
            teacher_q = batch["teacher_q"] if "teacher_q" in batch else teachers.q(batch["obs"], batch["actions"])
            teacher_q = (flat(teacher_q) - model.q_mean) / model.q_std
        terms = {
            "q": (model.q_normalized(obs, actions, embedding) - teacher_q).pow(2).mean(),
            "next_obs": (next_obs_hat - model.standardize(flat(batch["next_obs"]), "next_obs")).pow(2).sum(-1).mean(),
            "reward": (reward_hat - model.standardize(flat(batch["rewards"]), "rewards")).pow(2).mean(),
        }
        if model.config.ranking_loss:
            n = model.config.ranking_candidates
            repeated = batch["obs"].repeat_interleave(n, dim=1)  # [K, B * n, obs]
            with torch.no_grad(), torch.autocast(obs.device.type, enabled=False):
                candidates = teacher_candidates(teachers, repeated, model.max_action)
                gaps = centred(teachers.q(repeated, candidates).view(k * b, n)) / model.q_std
            student = model.q_normalized(repeated.flatten(0, 1), candidates.flatten(0, 1),
                                         embedding.repeat_interleave(n, dim=0)).view(k * b, n)
            terms["q_ranking"] = (centred(student) - gaps).pow(2).mean()
        if model.bcq_heads:
            z = bcq.sample_latent((k, b, model.latent_dim), obs.device)
            with torch.no_grad(), torch.autocast(obs.device.type, enabled=False):
                teacher_action = teachers.generate(batch["obs"], z)
                teacher_perturbation = flat(teachers.perturbation(batch["obs"], teacher_action))
            terms["generator"] = (model.generate(obs, flat(z), embedding) - flat(teacher_action)).pow(2).sum(-1).mean()
            terms["perturbation"] = (model.perturbation(obs, flat(teacher_action), embedding)
                                     - teacher_perturbation).pow(2).sum(-1).mean()
    return terms


def scale_to_q_loss(values: torch.Tensor) -> torch.Tensor:
    """[terms] detached loss values, the super-Q loss's first -> the factor that scales each term to
    the super-Q loss's magnitude (appendix B)."""
    return values[0] / values.clamp(min=1e-8)


@torch.no_grad()
def mdp_embeddings(model: TiMe, sampler: ContextSampler, per_task: int = 512) -> torch.Tensor:
    """Each of the sampler's MDPs' mean embedding over ``per_task`` contexts from its batch: [K, embedding]."""
    context = sampler.sample(per_task, model.config.context_size)["context"]
    return model.embed(context.flatten(0, 1)).view(sampler.k, per_task, -1).mean(1)


def train(batches: list[dict[str, np.ndarray]], teachers: Teachers, max_action: float,
          config: TiMeConfig, seed: int = 0, device: str = "cpu", progress: sac.ProgressFn | None = None,
          progress_every: int = 500, checkpoint: sac.CheckpointFn | None = None,
          resume: sac.TrainingState | None = None) -> TiMe:
    """Distil the K teachers into one TiMe model (Algorithm 1, lines 2-13). Every ``progress_every``
    updates and at the last, ``progress(update, info)`` gets each loss term's mean since its last call,
    the learning rate and the updates/s, and ``checkpoint`` the training's state: from a ``resume``
    state the training goes on to the very model an uninterrupted one gives."""
    torch.manual_seed(seed)
    if len(batches) != teachers.k:
        raise ValueError(f"{len(batches)} batches but {teachers.k} teachers")
    sampler = ContextSampler(batches, device, teachers)
    obs_dim, act_dim = batches[0]["obs"].shape[1], batches[0]["actions"].shape[1]
    latent_dim = teachers.agent.generator.latent_dim if teachers.is_bcq else 0
    if teachers.is_bcq:  # xi_S must be able to reach every correction xi_j makes
        config = replace(config, phi=teachers.agent.config.phi)
    model = TiMe(obs_dim, act_dim, max_action, config, teachers.is_bcq, latent_dim).to(device)
    with torch.no_grad():
        stats = sampler.sample(max(1, 20_000 // sampler.k), 1)
        transitions = torch.cat([stats[key] for key in ("obs", "actions", "rewards", "next_obs")], -1)
        model.fit_normalization(transitions.flatten(0, 1), stats["teacher_q"].flatten())
    # fused: one Adam kernel for all the heads' tensors (the step is a tenth of a toy-size update)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, fused=True)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.updates) if config.cosine_decay else None
    parts = {"model": model, "optimizer": optimizer, **({"schedule": schedule} if schedule else {})}
    first = 1 if resume is None else sac.restore_training_state(parts, resume) + 1
    start, sums, since = time.perf_counter(), None, 0
    for update in range(first, config.updates + 1):
        terms = loss_terms(model, teachers, sampler.sample(config.batch_per_task, config.context_size))
        # summed on the device for the curves, read only when reported: no host sync in the loop
        values = torch.stack([term.detach() for term in terms.values()])
        factors = scale_to_q_loss(values) if config.rescale_losses else torch.ones_like(values)
        loss = terms["q"]
        for factor, (name, term) in zip(factors, terms.items()):
            if name != "q":
                loss = loss + factor * term
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if schedule:
            schedule.step()
        sums, since = (values if sums is None else sums + values), since + 1
        if update % progress_every == 0 or update == config.updates:
            if progress:
                means = (sums / since).tolist()
                progress(update, {"ups": (update - first + 1) / (time.perf_counter() - start),
                                  "lr": optimizer.param_groups[0]["lr"], **dict(zip(terms, means))})
            sums, since = None, 0  # so a checkpoint here needs no running sums
            if checkpoint:
                checkpoint(update, lambda: sac.training_state(parts, update))  # noqa: B023 (called at once)
    model.train_embeddings = mdp_embeddings(model, sampler)
    return model


# --------------------------------------------------------------------------- zero-shot acting


class ZeroShotAgent:
    """tiMe at meta-test on N envs at once: weights frozen, one context per env, emptied at the
    start of every episode (so the first action of an episode uses the zero embedding). The context
    is the episode's last ``test_context_size`` (by default ``context_size``) transitions, or with
    ``test_context`` "episode" all of them: f pools by a mean, so a running mean of each
    transition's features is f of them all."""

    def __init__(self, model: TiMe, n_envs: int, seed: int = 0):
        model.require_train_embeddings()
        self.model, self.n = model, n_envs
        self.device = next(model.parameters()).device
        c = model.config.recent_context_size
        self.context = torch.zeros(n_envs, c, model.transition_dim, device=self.device)
        self.mask = torch.zeros(n_envs, c, device=self.device)
        self.whole_episode = model.config.test_context == "episode"
        self.feature_sum = torch.zeros(n_envs, model.config.embedding_dim, device=self.device)
        self.seen = torch.zeros(n_envs, 1, device=self.device)  # transitions in each env's episode so far
        self.generator = torch.Generator(device=self.device).manual_seed(seed)  # candidate actions
        self.last_embedding: torch.Tensor | None = None

    def reset(self) -> None:
        """Empty every env's context: a new episode everywhere."""
        self.context.zero_(), self.mask.zero_(), self.feature_sum.zero_(), self.seen.zero_()

    @torch.no_grad()
    def embedding(self) -> torch.Tensor:
        if self.whole_episode:
            return self.feature_sum / self.seen.clamp(min=1)
        return self.model.embed(self.context, self.mask)

    def informed(self) -> torch.Tensor:
        """[N] bool: which envs' contexts hold a transition yet (the others act on the zero embedding)."""
        return self.seen[:, 0] > 0

    def candidate_count(self) -> int:
        return self.model.config.act_candidates if self.model.bcq_heads else self.model.config.shooting_candidates

    def propose(self, obs: torch.Tensor, embedding: torch.Tensor, n: int) -> torch.Tensor:
        """[N, obs], [N, embedding] -> [N, n, act]: BCQ's proposals (G_S, then xi_S) at the embedding
        and, with act_nearest, an equal share at each of the train MDPs' embeddings nearest it (at the
        inferred one again in an env whose episode has fewer than act_nearest_after transitions); or
        uniform random actions for random shooting."""
        model = self.model
        if not model.bcq_heads:
            uniform = torch.rand(self.n, n, model.act_dim, generator=self.generator, device=self.device)
            return model.max_action * (2 * uniform - 1)
        at = [embedding, *self.nearest_train_embeddings(embedding)]
        shares = [n // len(at)] * len(at)
        shares[0] += n % len(at)  # the inferred embedding takes what does not divide evenly
        return torch.cat([self.proposals_at(obs, e, share) for e, share in zip(at, shares)], 1)

    def nearest_train_mdps(self, embedding: torch.Tensor) -> torch.Tensor:
        """[N, embedding] -> [N, nearest]: the rows of the act_nearest train MDPs nearest each env's, nearest first."""
        nearest = min(self.model.config.act_nearest, self.model.train_mdps)
        return torch.cdist(embedding, self.model.train_embeddings).topk(nearest, largest=False).indices

    def nearest_train_embeddings(self, embedding: torch.Tensor) -> list[torch.Tensor]:
        """[N, embedding] -> the act_nearest train MDPs' embeddings nearest each env's, nearest first."""
        if not self.model.config.act_nearest:
            return []
        anchors = self.model.train_embeddings
        closest = self.nearest_train_mdps(embedding)
        # the zero embedding that opens an episode names no MDP: proposals at its nearest train MDPs can
        # start the episode the wrong way (docs/presets.md#proposals-at-the-nearest-train-mdps)
        early = (self.seen < self.model.config.act_nearest_after)[:, :, None]  # [N, 1, 1]
        return list(torch.where(early, embedding[:, None], anchors[closest]).unbind(1))

    def proposals_at(self, obs: torch.Tensor, embedding: torch.Tensor, n: int) -> torch.Tensor:
        """[N, obs], [N, embedding] -> n of G_S's proposals perturbed by xi_S, both at the embedding: [N, n, act]."""
        model = self.model
        obs, embedding = obs[:, None].expand(-1, n, -1), embedding[:, None].expand(-1, n, -1)
        z = bcq.sample_latent((self.n, n, model.latent_dim), self.device, self.generator)
        candidates = model.generate(obs, z, embedding)
        return (candidates + model.perturbation(obs, candidates, embedding)).clamp(-model.max_action, model.max_action)

    def rank(self, obs: torch.Tensor, candidates: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """[N, obs], [N, n, act], [N, embedding] -> the value of each candidate [N, n]."""
        n = candidates.shape[1]
        return self.model.q(obs[:, None].expand(-1, n, -1), candidates,
                            embedding[:, None].expand(-1, n, -1)).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        embedding = self.embedding()
        self.last_embedding = embedding  # what this action was conditioned on, for the report's figure
        candidates = self.propose(obs_t, embedding, self.candidate_count())
        values = self.rank(obs_t, candidates, embedding)
        return candidates[torch.arange(self.n), values.argmax(1)].cpu().numpy()

    def observe(self, obs, actions, rewards, next_obs, episode_over) -> None:
        """Push each env's newest transition into its context; forget it when the episode ended."""
        transition = np.concatenate([obs, actions, np.asarray(rewards)[:, None], next_obs], 1)
        transition = torch.as_tensor(transition, dtype=torch.float32, device=self.device)
        over = torch.as_tensor(np.asarray(episode_over), device=self.device)
        self.seen += 1
        self.seen[over] = 0.0
        if self.whole_episode:
            with torch.no_grad():
                self.feature_sum += self.model.embed(transition[:, None])
            self.feature_sum[over] = 0.0
            return
        self.context = torch.roll(self.context, 1, dims=1)
        self.mask = torch.roll(self.mask, 1, dims=1)
        self.context[:, 0] = transition
        self.mask[:, 0] = 1.0
        self.mask[over] = 0.0


def zero_shot_returns(model: TiMe, env_id: str, env_kwargs: list[dict], episodes: int, seed: int) -> np.ndarray:
    """tiMe's mean return on each of N MDPs over ``episodes`` episodes, acting zero-shot on all N at once."""
    envs, agent = sac.make_vector_env(env_id, env_kwargs), ZeroShotAgent(model, len(env_kwargs), seed)
    obs, _ = envs.reset(seed=seed)
    returns, running = [[] for _ in env_kwargs], np.zeros(len(env_kwargs))
    while min(map(len, returns)) < episodes:
        actions = agent.act(obs)
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        over, last = terminations | truncations, next_obs.copy()
        for i in np.flatnonzero(infos.get("_final_obs", [])):  # SAME_STEP autoreset: the last obs is kept here
            last[i] = infos["final_obs"][i]
        agent.observe(obs, actions, rewards, last, over)
        running += rewards
        for i in np.flatnonzero(over):
            returns[i].append(running[i])
        running[over], obs = 0.0, next_obs
    envs.close()
    return np.array([np.mean(r[:episodes]) for r in returns])


# --------------------------------------------------------------------------- saving


def save_model(model: TiMe, path: str | Path) -> None:
    """Weights as safetensors (atomic); config and shapes in the file's metadata."""
    path = Path(path)
    info = {"obs_dim": model.obs_dim, "act_dim": model.act_dim, "max_action": model.max_action,
            "bcq_heads": model.bcq_heads, "latent_dim": model.latent_dim, "train_mdps": model.train_mdps,
            "config": asdict(model.config)}
    tensors = {name: t.detach().cpu().contiguous() for name, t in model.state_dict().items()}
    sac.write_atomic(path, safetensors_bytes(tensors, metadata={"time": json.dumps(info)}))


def load_model(path: str | Path, device: str = "cpu") -> TiMe:
    """Rebuild a model saved by ``save_model``; a damaged file raises ValueError."""
    try:
        with safe_open(str(path), framework="pt") as f:
            info = json.loads(f.metadata()["time"])
            held = {name: tuple(f.get_slice(name).get_shape()) for name in f.keys()}
        build = lambda: TiMe(info["obs_dim"], info["act_dim"], info["max_action"],  # noqa: E731
                             TiMeConfig(**info["config"]), info["bcq_heads"], info["latent_dim"],
                             info.get("train_mdps", 0))
        sac.refuse_other_shapes(build, held)
        model = build()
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
    choices = {"precision": sac.PRECISIONS, "test_context": TEST_CONTEXTS}
    for f in fields(TiMeConfig):
        kind = (lambda v: v.lower() in ("1", "true", "yes")) if isinstance(f.default, bool) else type(f.default)
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default,
                            choices=choices.get(f.name), help=f.metadata["help"])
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
        returns = zero_shot_returns(model, args.env_id, env_kwargs, args.episodes, args.seed + 20_000)
        print("zero-shot return per MDP:", returns)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
