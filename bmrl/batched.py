"""Batched agents (sac.SAC, bcq.BCQ: K agents in one model, every weight with a leading agent
dimension): a fresh one like another, the groups' agents merged into one, some agents selected.
"""

from __future__ import annotations

import torch

import bcq
import sac


def batched_like(agent: torch.nn.Module, k: int) -> torch.nn.Module:
    """A fresh batched agent of ``agent``'s kind, sizes and config with ``k`` agents."""
    if isinstance(agent, bcq.BCQ):
        return bcq.BCQ(k, agent.obs_dim, agent.act_dim, agent.max_action, agent.config)
    scale, bias = agent.actor.action_scale.cpu().numpy(), agent.actor.action_bias.cpu().numpy()
    return sac.SAC(k, agent.obs_dim, agent.act_dim, bias - scale, bias + scale, agent.config)


def per_agent(tensor: torch.Tensor, k: int) -> torch.Tensor:
    """A batched agent's tensor as [members, k, ...]: one of K rows (agent k at row k) as [1, K, ...],
    one of 2K (the twin critics, member q * K + k) as [2, K, ...]."""
    return tensor.view(-1, k, *tensor.shape[1:])


def merge_agents(parts: list[torch.nn.Module]) -> torch.nn.Module:
    """The groups' batched agents (SAC or BCQ, in group order) as one batched agent of all K; a tensor
    that does not grow with K is shared by all agents."""
    full = batched_like(parts[0], sum(part.k for part in parts))
    merged = {}
    for name, target in full.state_dict().items():
        tensors = [part.state_dict()[name].cpu() for part in parts]
        merged[name] = (tensors[0] if target.shape == tensors[0].shape else
                        torch.cat([per_agent(t, part.k) for t, part in zip(tensors, parts)], 1).view(target.shape))
    full.load_state_dict(merged)
    return full


def select_agents(agent: torch.nn.Module, rows: list[int]) -> torch.nn.Module:
    """Agents ``rows`` of a batched agent, in that order, as a batched agent of their own."""
    chosen = batched_like(agent, len(rows))
    wider = batched_like(agent, agent.k + 1).state_dict()  # the tensors that grow with K are per agent
    state = {}
    for name, tensor in agent.state_dict().items():
        tensor = tensor.cpu()
        state[name] = (tensor if wider[name].shape == tensor.shape else
                       per_agent(tensor, agent.k)[:, rows].reshape(-1, *tensor.shape[1:]))
    chosen.load_state_dict(state)
    return chosen
