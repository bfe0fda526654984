"""context_bcq: the direct alternative to tiMe's distillation, what context-based offline meta-RL
does. tiMe's own network (the set encoder f and its context rule, E and P, Q, G and xi, each
conditioned on the embedding M), with BCQ's second critic, VAE encoder and target networks added,
trained end to end on the merged batches by BCQ's losses instead of being fitted to teachers. f
learns from the critic's loss and from P's prediction loss (scaled to the critic's, as tiMe scales
its terms). It has the distillation's budget (updates, transitions per MDP in a minibatch, widths)
and BCQ's own settings (the teachers': learning rate, discount, target mixing, KL weight, phi), and
acts as tiMe does (``tiMe.ZeroShotAgent``: the same candidates, the same context at test). One
forward pass gives the three losses, then the three networks step (BCQ steps its VAE first).
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

import bcq
import sac
import tiMe


class ContextBCQ(tiMe.TiMe):
    """tiMe's network plus Q2 and the VAE's encoder, whose values are BCQ's (raw returns: Q_S's
    standardisation is left at the identity)."""

    def __init__(self, obs_dim: int, act_dim: int, max_action: float, config: tiMe.TiMeConfig,
                 bcq_config: bcq.BCQConfig, train_mdps: int = 0):
        super().__init__(obs_dim, act_dim, max_action, replace(config, phi=bcq_config.phi), True, 2 * act_dim,
                         train_mdps)
        c, m = self.config, config.embedding_dim
        self.bcq_config = bcq_config
        self.super_q2 = tiMe.mlp(obs_dim + act_dim + m, c.q_width, c.q_layers, 1)
        self.vae_encoder = tiMe.mlp(obs_dim + act_dim + m, c.generator_width, c.generator_layers, 2 * self.latent_dim)

    def q2(self, obs, actions, embedding):
        return tiMe.head(self.super_q2, torch.cat([self.normalize_obs(obs), actions, embedding], -1))

    def encode(self, obs, actions, embedding):
        """The VAE's posterior over z given (s, a, M): mean and log std, as BCQ clamps it."""
        x = torch.cat([self.normalize_obs(obs), actions, embedding], -1)
        mean, log_std = tiMe.head(self.vae_encoder, x).chunk(2, -1)
        return mean, log_std.clamp(-4, 15)

    def proposals(self, obs, embedding, target: ContextBCQ | None = None) -> torch.Tensor:
        """BCQ's perturbed proposals at ``obs`` (the target network's perturbation given ``target``);
        the generator's part carries no gradient."""
        with torch.no_grad():
            actions = self.generate(obs, bcq.sample_latent((*obs.shape[:-1], self.latent_dim), obs.device), embedding)
        perturbing = self if target is None else target
        return (actions + perturbing.perturbation(obs, actions, embedding)).clamp(-self.max_action, self.max_action)


def losses(model: ContextBCQ, target: ContextBCQ, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """BCQ's three losses on the merged minibatch, each state with an embedding of a context from its
    own MDP, and P's prediction loss; the critic's target is soft-clipped double Q over
    ``target_candidates`` proposals at s', with the same embedding."""
    cfg, k, b = model.bcq_config, *batch["obs"].shape[:2]
    flat = lambda x: x.reshape(k * b, -1)  # noqa: E731
    obs, actions, next_obs = flat(batch["obs"]), flat(batch["actions"]), flat(batch["next_obs"])
    rewards, terminations = flat(batch["rewards"]), flat(batch["terminations"])
    context = batch["context"].reshape(k * b, *batch["context"].shape[2:])
    embedding = model.embed(context, tiMe.context_mask(model.config, batch))
    fixed = embedding.detach()  # f learns from the critic and from P, not from the VAE or the actor
    next_hat, reward_hat = model.predict_normalized(obs, actions, embedding)
    mean, log_std = model.encode(obs, actions, fixed)
    recon = model.generate(obs, mean + log_std.exp() * torch.randn_like(mean), fixed)
    kl = -0.5 * (1 + 2 * log_std - mean.pow(2) - (2 * log_std).exp())
    with torch.no_grad():
        n = cfg.target_candidates
        repeated, repeated_embedding = next_obs.repeat_interleave(n, 0), fixed.repeat_interleave(n, 0)
        candidates = model.proposals(repeated, repeated_embedding, target)
        q1, q2 = target.q(repeated, candidates, repeated_embedding), target.q2(repeated, candidates, repeated_embedding)
        soft_clipped = cfg.lmbda * torch.minimum(q1, q2) + (1 - cfg.lmbda) * torch.maximum(q1, q2)
        value = soft_clipped.view(k * b, n).max(1, keepdim=True).values
        target_q = rewards + cfg.gamma * (1 - terminations) * value
    return {
        "critic": (model.q(obs, actions, embedding) - target_q).pow(2).mean()
        + (model.q2(obs, actions, embedding) - target_q).pow(2).mean(),
        "next_obs": (next_hat - model.standardize(next_obs, "next_obs")).pow(2).sum(-1).mean(),
        "reward": (reward_hat - model.standardize(rewards, "rewards")).pow(2).mean(),
        "vae": (recon - actions).pow(2).mean() + cfg.kl_weight * kl.mean(),
        "actor": -model.q(obs, model.proposals(obs, fixed), fixed).mean(),
    }


def train(batches: list[dict[str, np.ndarray]], max_action: float, config: tiMe.TiMeConfig,
          bcq_config: bcq.BCQConfig, seed: int = 0, device: str = "cpu", progress: sac.ProgressFn | None = None,
          progress_every: int = 500, checkpoint: sac.CheckpointFn | None = None,
          resume: sac.TrainingState | None = None) -> ContextBCQ:
    """``config.updates`` steps of BCQ on the K batches merged, each minibatch ``batch_per_task``
    transitions of every MDP with their contexts (tiMe's sampler), from a ``resume`` state to the
    very model an uninterrupted training gives."""
    torch.manual_seed(seed)
    sampler = tiMe.ContextSampler(batches, device)
    obs_dim, act_dim = batches[0]["obs"].shape[1], batches[0]["actions"].shape[1]
    model = ContextBCQ(obs_dim, act_dim, max_action, config, bcq_config).to(device)
    with torch.no_grad():
        stats = sampler.sample(max(1, 20_000 // sampler.k), 1)
        model.fit_normalization(torch.cat([stats[key] for key in ("obs", "actions", "rewards", "next_obs")],
                                          -1).flatten(0, 1))
    target = copy.deepcopy(model).requires_grad_(False)
    critic_part = [*model.super_q.parameters(), *model.super_q2.parameters(), *model.context_encoder.parameters(),
                   *model.state_action_encoder.parameters(), *model.predictor.parameters()]
    optimizers = {
        "critic_opt": torch.optim.Adam(critic_part, lr=bcq_config.lr),
        "vae_opt": torch.optim.Adam([*model.vae_encoder.parameters(), *model.super_generator.parameters()],
                                    lr=bcq_config.lr),
        "actor_opt": torch.optim.Adam(model.super_perturbation.parameters(), lr=bcq_config.lr),
    }
    parts = {"model": model, "target": target, **optimizers}
    first = 1 if resume is None else sac.restore_training_state(parts, resume) + 1
    polyak = [(target.super_q, model.super_q), (target.super_q2, model.super_q2),
              (target.super_perturbation, model.super_perturbation)]
    sums, since = None, 0
    for update in range(first, config.updates + 1):
        terms = losses(model, target, sampler.sample(config.batch_per_task, config.context_size))
        values = torch.stack([term.detach() for term in terms.values()])
        # P's terms at the critic's magnitude, as tiMe scales its terms to its Q loss's
        factors = tiMe.scale_to_q_loss(values[:3]) if config.rescale_losses else torch.ones(3)
        for opt in optimizers.values():
            opt.zero_grad(set_to_none=True)
        (terms["critic"] + factors[1] * terms["next_obs"] + factors[2] * terms["reward"]).backward(
            inputs=critic_part)
        terms["vae"].backward(inputs=list(optimizers["vae_opt"].param_groups[0]["params"]))
        terms["actor"].backward(inputs=list(model.super_perturbation.parameters()))
        for opt in optimizers.values():
            opt.step()
        with torch.no_grad():
            for slow, fast in polyak:
                torch._foreach_lerp_(list(slow.parameters()), list(fast.parameters()), bcq_config.tau)
        sums, since = (values if sums is None else sums + values), since + 1
        if update % progress_every == 0 or update == config.updates:
            if progress:
                progress(update, dict(zip(terms, (sums / since).tolist())))
            sums, since = None, 0
            if checkpoint:
                checkpoint(update, lambda: sac.training_state(parts, update))  # noqa: B023 (called at once)
    model.train_embeddings = tiMe.mdp_embeddings(model, sampler)
    return model.eval()


def save_model(model: ContextBCQ, path: str | Path) -> None:
    """Weights as safetensors (atomic); both configs in the file's metadata."""
    info = {"obs_dim": model.obs_dim, "act_dim": model.act_dim, "max_action": model.max_action,
            "train_mdps": model.train_mdps, "config": asdict(model.config), "bcq_config": asdict(model.bcq_config)}
    tensors = {name: t.detach().cpu().contiguous() for name, t in model.state_dict().items()}
    sac.write_atomic(Path(path), safetensors_bytes(tensors, metadata={"context_bcq": json.dumps(info)}))


def load_model(path: str | Path, device: str = "cpu") -> ContextBCQ:
    """Rebuild a model saved by ``save_model``; a damaged file raises ValueError."""
    try:
        with safe_open(str(path), framework="pt") as f:
            info = json.loads(f.metadata()["context_bcq"])
        model = ContextBCQ(info["obs_dim"], info["act_dim"], info["max_action"], tiMe.TiMeConfig(**info["config"]),
                           bcq.BCQConfig(**info["bcq_config"]), info.get("train_mdps", 0))
        model.load_state_dict(load_file(str(path)))
    except Exception as e:  # safetensors, json and torch each raise their own kinds
        raise ValueError(f"{path}: not a readable context_bcq weights file ({e})") from e
    return model.to(device).eval()
