"""Random transitions of a family's sizes, for the benchmarks that time or compare updates: a timing
depends on the shapes, not the values, and a comparison only needs both sides to see the same ones."""

from __future__ import annotations

import numpy as np


def random_batches(k: int, size: int, obs_dim: int, act_dim: int, seed: int = 0,
                   termination_rate: float = 0.0) -> list[dict[str, np.ndarray]]:
    """``k`` batches of ``size`` transitions in the pipeline's buffer format; ``termination_rate`` of
    them end an episode, for the updates whose targets branch on it."""
    rng = np.random.default_rng(seed)
    return [{"obs": rng.standard_normal((size, obs_dim), dtype=np.float32),
             "actions": rng.uniform(-1, 1, (size, act_dim)).astype(np.float32),
             "rewards": rng.standard_normal(size, dtype=np.float32),
             "next_obs": rng.standard_normal((size, obs_dim), dtype=np.float32),
             "terminations": (rng.random(size) < termination_rate).astype(np.float32),
             "truncations": np.zeros(size, np.float32)} for _ in range(k)]
