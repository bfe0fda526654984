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
xi_S, argmax Q_S); with Batch SAC teachers (the toy) it is random shooting: the argmax of Q_S over
uniformly random actions.

Minibatches are stratified: ``batch_per_task`` transitions from every train MDP, so each batched
teacher evaluates its own slice in one call. That is Algorithm 1's "pick an MDP j at random" with
the MDPs drawn evenly.

A result is only as good as what the distillation keeps of its teachers, so this file also measures
it: ``fidelity`` on transitions held out of training (does Q_S rank G_j's candidates as Q_j does,
is G_S conditioned on the MDP, does the embedding carry the task), and ``PartSwapAgent`` acts with
tiMe's parts swapped for the teachers' one at a time, so that rollouts tell which part loses the
return.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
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
    context_size: int = _doc(1, "transitions in a training context, and by default at test with test_context 'recent'")
    window_context_fraction: float = _doc(0.0, "share of training contexts drawn as a test episode builds "
                                               "them: the up to context_size transitions just before the "
                                               "sampled one in its episode of the batch, none at an episode's "
                                               "first step (not in the paper, which draws every context from "
                                               "anywhere in the MDP's batch; off in every preset: with 8-transition "
                                               "contexts on halfcheetah it did not lift tiMe as tested)")
    varied_context_size: bool = _doc(False, "train on contexts of every size from 1 to context_size, as many of "
                                            "each, as a test episode's context grows over its first steps "
                                            "(not in the paper, whose contexts are of one size; off in every "
                                            "preset: it did not lift tiMe as tested on halfcheetah)")
    test_context: str = _doc("recent", "the context at test: 'recent', the last test_context_size transitions of the "
                                       "episode; or 'episode', every transition of the episode so far, pooled by "
                                       "f's mean as a buffer context of that size would be (the paper says only "
                                       "that the episode's transitions are the context)")
    test_context_size: int = _doc(0, "with test_context 'recent', how many of the episode's last transitions "
                                     "make the context at test (0: context_size, the training contexts' size; "
                                     "0 in every preset: windows of 10-60 were level with the whole episode on "
                                     "halfcheetah and hopper and lost on halfcheetah-mass)")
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
    loss_scale_momentum: float = _doc(0.0, "with rescale_losses, the magnitudes' running mean over minibatches "
                                           "(this momentum, bias-corrected) sets each term's factor; 0: each "
                                           "minibatch's own ratio (the paper says only that the terms are scaled "
                                           "to the super-Q loss's magnitude; 0 in every preset: 0.99 on "
                                           "halfcheetah fitted G_S closer and lost return as tested)")
    ranking_loss: bool = _doc(False, "also fit Q_S's differences between candidate actions at each state "
                                     "to Q_j's (not in the paper: acting ranks candidates whose Q_j differ by "
                                     "a fraction of Q_S's error at the data's actions)")
    ranking_candidates: int = _doc(10, "candidate actions per state in the ranking loss (the teachers' own, "
                                       "drawn as they act: G_j's with BCQ teachers, uniform random ones otherwise)")
    empty_context_fraction: float = _doc(0.0, "share of samples trained with an empty context (the zero "
                                              "embedding that starts every test episode)")
    state_noise: float = _doc(0.0, "Gaussian noise, in the data's standard deviations per observation "
                                   "dimension, added to the states at which G_S and xi_S are fitted to their "
                                   "teachers (not in the paper; off in every preset: 0.3 on halfcheetah lost return)")
    shooting_candidates: int = _doc(100, "random actions per step when acting by random shooting")
    act_candidates: int = _doc(10, "G_S proposals per step when acting BCQ's way")
    phi: float = _doc(0.05, "largest perturbation of xi_S, as a fraction of the action bound max_action "
                            "(distilling from BCQ teachers sets it to theirs)")
    holdout_fraction: float = _doc(0.02, "share of each MDP's transitions kept out of training, on which "
                                         "the fidelity to the teachers is measured")
    precision: str = _doc("fp32", "fp32, or bf16: the heads' hidden layers under bfloat16 autocast, their "
                                  "output layers and Adam in float32")

    @property
    def recent_context_size(self) -> int:
        """How many of the episode's last transitions tiMe acts on with test_context 'recent'."""
        return self.test_context_size or self.context_size

    def __post_init__(self):
        if self.precision not in sac.PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(sac.PRECISIONS)}, got {self.precision!r}")
        if self.ranking_candidates < 2:
            raise ValueError(f"ranking_candidates must be at least 2 (it ranks them), got {self.ranking_candidates}")
        if self.state_noise < 0:
            raise ValueError(f"state_noise must be at least 0, got {self.state_noise}")
        if not 0 <= self.window_context_fraction <= 1:
            raise ValueError(f"window_context_fraction must be in [0, 1], got {self.window_context_fraction}")
        if self.test_context_size < 0:
            raise ValueError(f"test_context_size must be >= 0, got {self.test_context_size}")
        if self.test_context not in TEST_CONTEXTS:
            raise ValueError(f"test_context must be one of {', '.join(TEST_CONTEXTS)}, got {self.test_context!r}")
        if not 0 <= self.loss_scale_momentum < 1:
            raise ValueError(f"loss_scale_momentum must be in [0, 1), got {self.loss_scale_momentum}")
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
                 bcq_heads: bool, latent_dim: int = 0):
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
        self.context_encoder = ContextEncoder(self.transition_dim, c)
        self.state_action_encoder = mlp(obs_dim + act_dim, c.state_action_width, c.state_action_layers,
                                        c.state_action_dim)
        self.predictor = mlp(c.state_action_dim + m, c.model_width, c.model_layers, obs_dim + 1)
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


def split_holdout(batches: list[dict[str, np.ndarray]], fraction: float, seed: int
                  ) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
    """Each MDP's batch cut at random into the transitions the distillation learns from and a
    held-out share on which its fidelity to the teachers is measured: ``fraction`` of the batch, at
    least one transition and never the last two (the distillation needs one to learn from and one
    as context). A batch with none to spare (``fraction`` 0, or 2 transitions) is measured on the
    transitions it learns from."""
    rng = np.random.default_rng(seed)
    train, held_out = [], []
    for batch in batches:
        n = len(batch["rewards"])
        held = min(max(1, round(fraction * n)), n - 2) if fraction > 0 else 0
        order = rng.permutation(n)
        for out, rows in ((train, order[held:]), (held_out, order[:held] if held else order)):
            out.append({key: value[np.sort(rows)] for key, value in batch.items()})
    return train, held_out


class ContextSampler:
    """The K train batches on the device; draws transitions with a context from the same MDP.

    Given the teachers, it also holds Q_j at every transition's own (s, a): that target never
    changes during the distillation, so it is computed once instead of at every minibatch."""

    def __init__(self, batches: list[dict[str, np.ndarray]], device="cpu", teachers: Teachers | None = None):
        buffers = bcq.BatchSampler(batches, device)
        self.k, self.device, self.sizes = buffers.k, device, buffers.sizes
        data = buffers.data
        self.obs_dim, self.act_dim = data["obs"].shape[-1], data["actions"].shape[-1]
        self.layout = transition_layout(self.obs_dim, self.act_dim)
        self.transitions = torch.cat([data["obs"], data["actions"], data["rewards"], data["next_obs"]], -1)
        self.teacher_q = None if teachers is None else self.teacher_values(teachers)
        # how many transitions of its own episode precede each one in its batch (the data's order)
        ended = (data["terminations"] + data["truncations"]).squeeze(-1) > 0
        starts = torch.ones_like(ended)
        starts[:, 1:] = ended[:, :-1]
        steps = torch.arange(ended.shape[1], device=device).expand_as(ended)
        self.steps_into_episode = steps - torch.where(starts, steps, 0).cummax(1).values

    @torch.no_grad()
    def teacher_values(self, teachers: Teachers, chunk: int = 8192) -> torch.Tensor:
        obs, actions = self.transitions[..., self.layout["obs"]], self.transitions[..., self.layout["actions"]]
        return torch.cat([teachers.q(obs[:, i:i + chunk], actions[:, i:i + chunk])
                          for i in range(0, obs.shape[1], chunk)], 1)

    def sample(self, batch_per_task: int, context_size: int, window_fraction: float = 0.0) -> dict[str, torch.Tensor]:
        """``batch_per_task`` transitions of every MDP, each with a context of ``context_size`` others
        from the same batch, drawn anywhere in it; or, for a ``window_fraction`` share of them, the
        ones just before it in its episode, newest first, as at test, with ``context_mask`` marking
        those that exist."""
        k, b, c = self.k, batch_per_task, context_size
        rows = torch.arange(k, device=self.device)
        idx = (torch.rand(k, b, device=self.device) * self.sizes[:, None]).long()
        picked = self.transitions[rows[:, None], idx]
        batch = {part: picked[..., where] for part, where in self.layout.items()}
        # The context excludes the transition itself: draw among the other size-1 and skip it.
        ctx = (torch.rand(k, b, c, device=self.device) * (self.sizes[:, None, None] - 1)).long()
        ctx = ctx + (ctx >= idx[..., None]).long()
        if window_fraction > 0:
            back = torch.arange(1, c + 1, device=self.device)
            window = (torch.rand(k, b, 1, device=self.device) < window_fraction)
            ctx = torch.where(window, (idx[..., None] - back).clamp(min=0), ctx)
            exists = back <= self.steps_into_episode[rows[:, None], idx][..., None]
            batch["context_mask"] = (exists | ~window).float()
        batch["context"] = self.transitions[rows[:, None, None], ctx]
        if self.teacher_q is not None:
            batch["teacher_q"] = self.teacher_q[rows[:, None], idx]
        return batch


ProgressFn = Callable[[int, dict], None]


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
    zero embedding means (the value averaged over the train MDPs), and on contexts of every size
    (``varied_context_size``). The sampler's ``context_mask`` leaves out what a window lacks."""
    k, b, c = batch["context"].shape[:3]
    device = batch["context"].device
    mask = (torch.rand(k * b, 1, device=device) >= config.empty_context_fraction).float().expand(-1, c)
    if "context_mask" in batch:
        mask = mask * batch["context_mask"].reshape(k * b, c)
    if config.varied_context_size:
        size = torch.randint(1, c + 1, (k * b, 1), device=device)
        mask = mask * (torch.arange(c, device=device) < size).float()
    return mask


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
            states = batch["obs"]
            if model.config.state_noise > 0:  # the teachers can be asked anywhere, not only at the data's states
                spread = model.config.state_noise * model.transition_std[model.layout["obs"]]
                states = states + spread * torch.randn_like(states)
            with torch.no_grad(), torch.autocast(obs.device.type, enabled=False):
                teacher_action = teachers.generate(states, z)
                teacher_perturbation = flat(teachers.perturbation(states, teacher_action))
            terms["generator"] = (model.generate(flat(states), flat(z), embedding)
                                  - flat(teacher_action)).pow(2).sum(-1).mean()
            terms["perturbation"] = (model.perturbation(flat(states), flat(teacher_action), embedding)
                                     - teacher_perturbation).pow(2).sum(-1).mean()
    return terms


class LossScales(nn.Module):
    """The factors that scale every loss term to the super-Q loss's magnitude (appendix B). With a
    momentum, a magnitude is a running mean over minibatches, so that a term's factor does not swing
    with each minibatch's draw; its state is a buffer, so a resumed distillation goes on with the
    same factors."""

    def __init__(self, terms: int, momentum: float):
        super().__init__()
        self.momentum = momentum
        self.register_buffer("magnitudes", torch.zeros(terms))
        self.register_buffer("steps", torch.zeros(()))

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        """[terms] detached loss values, the super-Q loss's first -> each term's factor [terms]."""
        if self.momentum:
            self.magnitudes.mul_(self.momentum).add_((1 - self.momentum) * values)
            self.steps += 1
            values = self.magnitudes / (1 - self.momentum ** self.steps)  # bias-corrected, as Adam's moments
        return values[0] / values.clamp(min=1e-8)


def train(batches: list[dict[str, np.ndarray]], teachers: Teachers, max_action: float,
          config: TiMeConfig, seed: int = 0, device: str = "cpu", progress: ProgressFn | None = None,
          progress_every: int = 500, checkpoint: sac.CheckpointFn | None = None,
          resume: sac.TrainingState | None = None) -> TiMe:
    """Distil the K teachers into one TiMe model (Algorithm 1, lines 2-13).

    ``progress(update, info)`` is called every ``progress_every`` updates and at the last one;
    ``info`` holds each loss term averaged over the updates since the previous call, the learning
    rate and the updates/s so far. ``checkpoint`` is offered the training's state at the same
    points, and from a ``resume`` state the training goes on to the very model an uninterrupted
    one gives."""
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
    # q, next_obs, reward, q_ranking (ranking_loss), generator and perturbation (BCQ teachers)
    loss_scales = LossScales(3 + config.ranking_loss + 2 * teachers.is_bcq, config.loss_scale_momentum).to(device)
    parts = {"model": model, "optimizer": optimizer, **({"schedule": schedule} if schedule else {}),
             **({"loss_scales": loss_scales} if config.loss_scale_momentum else {})}
    first = 1 if resume is None else sac.restore_training_state(parts, resume) + 1
    start, sums, since = time.perf_counter(), None, 0
    for update in range(first, config.updates + 1):
        terms = loss_terms(model, teachers, sampler.sample(config.batch_per_task, config.context_size,
                                                                 config.window_context_fraction))
        # summed on the device for the curves, read only when reported: no host sync in the loop
        values = torch.stack([term.detach() for term in terms.values()])
        factors = loss_scales(values) if config.rescale_losses else torch.ones_like(values)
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
    return model


# --------------------------------------------------------------------------- fidelity


@torch.no_grad()
def fidelity(model: TiMe, teachers: Teachers, held_out: list[dict[str, np.ndarray]],
             contexts: list[dict[str, np.ndarray]], tasks: list[float], seed: int = 0,
             states_per_task: int = 256) -> dict:
    """What the distillation kept of each teacher, on ``states_per_task`` held-out transitions of
    every train MDP, each with a context drawn from that MDP's ``contexts`` batch:

    - ``q_error``: RMSE of Q_S against Q_j over the candidate actions at a state (G_j's with BCQ
      teachers, uniform random ones for random shooting; as many as tiMe weighs when it acts, so
      ``act_candidates`` or ``shooting_candidates``), relative to ``q_spread``, the spread (std)
      of Q_j over those candidates; ``q_ranking_error`` the same after removing each state's mean
      (what an argmax sees); ``q_agreement`` the share of states where Q_S and Q_j pick the same
      candidate, ``q_regret`` what Q_S's pick loses in Q_j against Q_j's own pick, in spreads;
      ``q_agreement_empty_context`` the agreement with the zero embedding that opens an episode;
      ``q_buffer_rmse`` RMSE at the data's own actions, in Q_j's units;
    - with BCQ teachers: ``generator_error`` the mean squared distance of G_S(s, z, M) to
      G_j(s, z) for the same z, ``generator_error_to_average`` its distance to the average of all
      teachers' G_i(s, z) and ``generator_teacher_to_average`` that of G_j itself (a G_S that ignored
      M would match the average: its error to its teacher would be the last figure);
      ``perturbation_error`` of xi_S(s, a, M) against xi_j(s, a) at a = G_j(s, z), against
      ``perturbation_size``, the mean squared size of xi_j; ``generator_spread`` the variance of
      G_S(s, z, M) over the candidates' z at a state (summed over action dimensions), against
      ``generator_teacher_spread``, that of G_j(s, z): a G_S that ignores z proposes one action
      however many candidates acting draws;
    - ``probe``: a least-squares line from the embedding M to the task value, its R² on these
      buffer contexts and its weights (``report`` applies them to the evaluation's embeddings).
    """
    device = model.transition_mean.device
    generator = np.random.default_rng(seed)
    torch.manual_seed(seed)
    k, s, c = teachers.k, states_per_task, model.config.context_size
    picks = [generator.choice(len(b["rewards"]), s, replace=len(b["rewards"]) < s) for b in held_out]
    stack = lambda key: torch.as_tensor(np.stack([b[key][i] for b, i in zip(held_out, picks)]),  # noqa: E731
                                        dtype=torch.float32, device=device)
    obs, actions = stack("obs"), stack("actions")
    sampler = ContextSampler(contexts, device)
    ctx = (torch.rand(k, s, c, device=device) * sampler.sizes[:, None, None]).long()
    context = sampler.transitions[torch.arange(k, device=device)[:, None, None], ctx]
    embedding = model.embed(context.flatten(0, 1)).view(k, s, -1)

    n = model.config.act_candidates if teachers.is_bcq else model.config.shooting_candidates
    repeat = lambda x: x.repeat_interleave(n, dim=1)  # noqa: E731  [K, S, .] -> [K, S * n, .]
    obs_n, embedding_n = repeat(obs), repeat(embedding)
    candidates = teacher_candidates(teachers, obs_n, model.max_action)
    teacher_values = teachers.q(obs_n, candidates).view(k, s, n)
    student_values = model.q(obs_n, candidates, embedding_n).view(k, s, n)
    empty_values = model.q(obs_n, candidates, torch.zeros_like(embedding_n)).view(k, s, n)
    spread = teacher_values.std(-1).mean(-1)  # [K]
    best, picked = teacher_values.argmax(-1), student_values.argmax(-1)
    regret = teacher_values.max(-1).values - teacher_values.gather(-1, picked[..., None]).squeeze(-1)
    per_task = {
        "q_spread": spread,
        "q_error": (student_values - teacher_values).pow(2).mean((1, 2)).sqrt() / spread,
        "q_ranking_error": (centred(student_values) - centred(teacher_values)).pow(2).mean((1, 2)).sqrt() / spread,
        "q_agreement": (picked == best).float().mean(-1),
        "q_regret": regret.mean(-1) / spread,
        "q_agreement_empty_context": (empty_values.argmax(-1) == best).float().mean(-1),
        "q_buffer_rmse": (model.q(obs, actions, embedding) - teachers.q(obs, actions)).pow(2).mean((1, 2)).sqrt(),
    }
    if teachers.is_bcq:
        z = bcq.sample_latent((k, s, model.latent_dim), device)
        own = teachers.generate(obs, z)
        # every teacher on every MDP's states: row i of [K, K * S, .] is teacher i
        everyone = teachers.generate(obs.reshape(1, k * s, -1).expand(k, -1, -1),
                                     z.reshape(1, k * s, -1).expand(k, -1, -1))
        average = everyone.mean(0).view(k, s, -1)
        student = model.generate(obs, z, embedding)
        distance = lambda x, y: (x - y).pow(2).sum(-1).mean(-1)  # noqa: E731
        teacher_perturbation = teachers.perturbation(obs, own)
        latents = bcq.sample_latent((k, s * n, model.latent_dim), device)
        spread_over_z = lambda x: x.view(k, s, n, -1).var(2).sum(-1).mean(-1)  # noqa: E731
        per_task.update({
            "generator_error": distance(student, own),
            "generator_error_to_average": distance(student, average),
            "generator_teacher_to_average": distance(own, average),
            "generator_spread": spread_over_z(model.generate(obs_n, latents, embedding_n)),
            "generator_teacher_spread": spread_over_z(teachers.generate(obs_n, latents)),
            "perturbation_error": distance(model.perturbation(obs, own, embedding), teacher_perturbation),
            "perturbation_size": teacher_perturbation.pow(2).sum(-1).mean(-1),
        })
    per_task = {name: value.cpu().numpy() for name, value in per_task.items()}
    probe = linear_probe(embedding.flatten(0, 1).cpu().numpy(), np.repeat(np.asarray(tasks, dtype=np.float64), s))
    return {
        "states_per_task": s, "candidates": n, "context_size": c,
        "held_out_transitions": [int(len(b["rewards"])) for b in held_out],
        "mean": {name: float(value.mean()) for name, value in per_task.items()},
        "per_task": [{"task": float(task), **{name: float(value[i]) for name, value in per_task.items()}}
                     for i, task in enumerate(tasks)],
        "probe": probe,
    }


@torch.no_grad()
def distance_to_data(model: TiMe, states: np.ndarray, data: np.ndarray, reference: int = 20_000,
                     seed: int = 0) -> float:
    """How far ``states`` [S, obs] lie from the observations ``data`` [N, obs] an MDP's heads were
    fitted on: the mean over ``states`` of the distance to the nearest of ``reference`` of them, in
    the data's standard deviations per observation dimension (the root mean square over dimensions)."""
    pick = np.random.default_rng(seed).choice(len(data), min(reference, len(data)), replace=False)
    scaled = lambda x: model.normalize_obs(torch.as_tensor(x, dtype=torch.float32,  # noqa: E731
                                                           device=model.transition_mean.device))
    nearest = torch.cdist(scaled(states), scaled(data[pick])).min(1).values
    return float(nearest.mean() / np.sqrt(model.obs_dim))


def linear_probe(embeddings: np.ndarray, targets: np.ndarray) -> dict:
    """Least-squares fit targets ~ embeddings @ w + b: its R² on the same points and (w, b)."""
    design = np.concatenate([embeddings, np.ones((len(embeddings), 1))], 1)
    coef, *_ = np.linalg.lstsq(design, targets, rcond=None)
    return {"r2_buffer": r_squared(design @ coef, targets), "weights": coef[:-1].tolist(), "bias": float(coef[-1])}


def r_squared(predicted: np.ndarray, targets: np.ndarray) -> float:
    total = ((targets - targets.mean()) ** 2).sum()
    return float(1 - ((targets - predicted) ** 2).sum() / total) if total > 0 else float("nan")


@torch.no_grad()
def buffer_embeddings(model: TiMe, batches: list[dict[str, np.ndarray]], per_task: int = 512,
                      seed: int = 0) -> torch.Tensor:
    """Each MDP's mean embedding over ``per_task`` contexts drawn from its batch: [K, embedding]."""
    torch.manual_seed(seed)
    sampler = ContextSampler(batches, model.transition_mean.device)
    context = sampler.sample(per_task, model.config.context_size)["context"]
    return model.embed(context.flatten(0, 1)).view(sampler.k, per_task, -1).mean(1)


# --------------------------------------------------------------------------- zero-shot acting


class ZeroShotAgent:
    """tiMe at meta-test on N envs at once: weights frozen, one context per env, emptied at the
    start of every episode (so the first action of an episode uses the zero embedding). The context
    is the episode's last ``test_context_size`` (by default ``context_size``) transitions, or with
    ``test_context`` "episode" all of them: f pools by a mean, so a running mean of each
    transition's features is f of them all."""

    def __init__(self, model: TiMe, n_envs: int, seed: int = 0):
        self.model, self.n = model, n_envs
        self.device = next(model.parameters()).device
        c = model.config.recent_context_size
        self.context = torch.zeros(n_envs, c, model.transition_dim, device=self.device)
        self.mask = torch.zeros(n_envs, c, device=self.device)
        self.whole_episode = model.config.test_context == "episode"
        self.feature_sum = torch.zeros(n_envs, model.config.embedding_dim, device=self.device)
        self.seen = torch.zeros(n_envs, 1, device=self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)  # candidate actions
        self.last_embedding: torch.Tensor | None = None

    @torch.no_grad()
    def embedding(self) -> torch.Tensor:
        if self.whole_episode:
            return self.feature_sum / self.seen.clamp(min=1)
        return self.model.embed(self.context, self.mask)

    def informed(self) -> torch.Tensor:
        """[N] bool: which envs' contexts hold a transition yet (the others act on the zero embedding)."""
        return self.seen[:, 0] > 0 if self.whole_episode else self.mask.sum(1) > 0

    def candidate_count(self) -> int:
        return self.model.config.act_candidates if self.model.bcq_heads else self.model.config.shooting_candidates

    def propose(self, obs: torch.Tensor, embedding: torch.Tensor, n: int) -> torch.Tensor:
        """[N, obs], [N, embedding] -> [N, n, act]: BCQ's proposals (G_S, then xi_S), or uniform
        random actions for random shooting."""
        model = self.model
        if not model.bcq_heads:
            uniform = torch.rand(self.n, n, model.act_dim, generator=self.generator, device=self.device)
            return model.max_action * (2 * uniform - 1)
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
        if self.whole_episode:
            with torch.no_grad():
                self.feature_sum += self.model.embed(transition[:, None])
            self.seen += 1
            self.feature_sum[over], self.seen[over] = 0.0, 0.0
            return
        self.context = torch.roll(self.context, 1, dims=1)
        self.mask = torch.roll(self.mask, 1, dims=1)
        self.context[:, 0] = transition
        self.mask[:, 0] = 1.0
        self.mask[over] = 0.0


class PartSwapAgent(ZeroShotAgent):
    """tiMe with some of its parts swapped for the teachers', to tell which part loses the return:
    env i is train MDP ``rows[i]`` and its teacher is j = rows[i]. ``proposer`` "teacher" takes the
    candidates from G_j and xi_j (BCQ teachers only), ``ranker`` "teacher" ranks them with Q_j, and
    a given ``embedding`` [N, embedding] replaces the one inferred from the episode's context."""

    def __init__(self, model: TiMe, teachers: Teachers, rows: list[int], proposer: str = "tiMe",
                 ranker: str = "tiMe", embedding: torch.Tensor | None = None, seed: int = 0):
        super().__init__(model, len(rows), seed)
        if proposer == "teacher" and not teachers.is_bcq:
            raise ValueError("Batch SAC teachers propose no candidates (tiMe acts by random shooting)")
        if len(set(rows)) != len(rows):
            raise ValueError("each train MDP at most once")
        self.teachers, self.rows, self.proposer, self.ranker = teachers, list(rows), proposer, ranker
        self.fixed_embedding = embedding

    @torch.no_grad()
    def embedding(self) -> torch.Tensor:
        return super().embedding() if self.fixed_embedding is None else self.fixed_embedding

    def as_teacher_input(self, x: torch.Tensor) -> torch.Tensor:
        """[N, n, .] -> [K, n, .] with env i's rows at teacher rows[i] (the others zero)."""
        full = torch.zeros(self.teachers.k, *x.shape[1:], device=x.device)
        full[self.rows] = x
        return full

    def propose(self, obs, embedding, n):
        if self.proposer != "teacher":
            return super().propose(obs, embedding, n)
        obs = self.as_teacher_input(obs[:, None].expand(-1, n, -1))
        return teacher_candidates(self.teachers, obs, self.model.max_action, self.generator)[self.rows]

    def rank(self, obs, candidates, embedding):
        if self.ranker != "teacher":
            return super().rank(obs, candidates, embedding)
        n = candidates.shape[1]
        values = self.teachers.q(self.as_teacher_input(obs[:, None].expand(-1, n, -1)),
                                 self.as_teacher_input(candidates))
        return values[self.rows].squeeze(-1)


class MemorylessPolicy:
    """A policy with no context (teachers, baselines, random) in the same interface."""

    def __init__(self, act: Callable[[np.ndarray], np.ndarray]):
        self.act = act

    def observe(self, *args) -> None:
        pass


def run_episodes(policy, env_id: str, env_kwargs: list[dict], episodes: int, seed: int,
                 gamma: float = 0.99) -> dict:
    """Roll ``policy`` out on N MDPs stepped together, ``episodes`` episodes each. Returns
    undiscounted and discounted returns [N, episodes], each env's first-episode trajectory of
    observations and, where the env reports it, the mean forward velocity [N, episodes]."""
    envs = sac.make_vector_env(env_id, env_kwargs)
    n = len(env_kwargs)
    obs, _ = envs.reset(seed=seed)
    # A policy that samples from torch's global generator (BCQ's candidates) acts the same whatever
    # ran before in this process: an evaluation is a function of its seed alone.
    torch.manual_seed(seed)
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


def save_model(model: TiMe, path: str | Path) -> None:
    """Weights as safetensors (atomic); config and shapes in the file's metadata."""
    path = Path(path)
    info = {"obs_dim": model.obs_dim, "act_dim": model.act_dim, "max_action": model.max_action,
            "bcq_heads": model.bcq_heads, "latent_dim": model.latent_dim, "config": asdict(model.config)}
    tensors = {name: t.detach().cpu().contiguous() for name, t in model.state_dict().items()}
    sac.write_atomic(path, safetensors_bytes(tensors, metadata={"time": json.dumps(info)}))


def load_model(path: str | Path, device: str = "cpu") -> TiMe:
    """Rebuild a model saved by ``save_model``; a damaged file raises ValueError."""
    renamed = lambda name: "predictor." + name[6:] if name.startswith("model.") else name  # noqa: E731
    try:
        with safe_open(str(path), framework="pt") as f:
            info = json.loads(f.metadata()["time"])
            # files from before P was named `predictor` call it `model`
            held = {renamed(name): tuple(f.get_slice(name).get_shape()) for name in f.keys()}
        build = lambda: TiMe(info["obs_dim"], info["act_dim"], info["max_action"],  # noqa: E731
                             TiMeConfig(**info["config"]), info["bcq_heads"], info["latent_dim"])
        sac.refuse_other_shapes(build, held)
        model = build()
        model.load_state_dict({renamed(name): t for name, t in load_file(str(path)).items()})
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

    train_batches, held_out = split_holdout(batches, config.holdout_fraction, args.seed)
    model = train(train_batches, teachers, args.max_action, config, args.seed, args.device, report)
    save_model(model, args.out)
    if config.holdout_fraction > 0:
        kept = fidelity(model, teachers, held_out, train_batches, list(range(len(batches))), args.seed)
        print("fidelity on held-out transitions:", json.dumps(kept["mean"], indent=1))
    if args.env_id:
        env_kwargs = json.loads(args.env_kwargs)
        result = run_episodes(ZeroShotAgent(model, len(env_kwargs)), args.env_id, env_kwargs,
                              args.episodes, args.seed + 20_000)
        print("zero-shot return per MDP:", result["returns"].mean(1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
