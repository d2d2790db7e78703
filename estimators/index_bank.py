"""The bank of epinet indices that `epinet*` and `risk_epinet` score with, and its per-step sets.

A bank of `index_bank_size` sets of M standard normal indices is drawn once from the config's
seed; each env's step uses set `hash(seed, episode seed, t) % index_bank_size`, so a score
depends only on its episode and step, not on the batch or the shard.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from estimators.base import EstimatorError, StepContext, per_step_hash


class IndexedConfig(Protocol):
    """The scoring config fields a bank is drawn from."""

    @property
    def n_index_samples(self) -> int: ...

    @property
    def index_bank_size(self) -> int: ...

    @property
    def seed(self) -> int: ...


def draw_index_bank(config: IndexedConfig, index_dim: int) -> np.ndarray:
    """float32 [bank, M, index_dim] standard normal indices from numpy's `default_rng(seed)`."""
    shape = (config.index_bank_size, config.n_index_samples, index_dim)
    return np.random.default_rng(config.seed).standard_normal(shape, dtype=np.float32)


class IndexBank:
    """A drawn bank: which set each step uses, and the indices of a batch's sets."""

    def __init__(self, config: IndexedConfig, index_dim: int):
        self.seed = config.seed
        self.bank = draw_index_bank(config, index_dim)

    def index_sets(self, context: StepContext) -> np.ndarray:
        """int64 [B]: the bank set each env's step uses."""
        n = np.uint64(self.bank.shape[0])
        return (per_step_hash(self.seed, context) % n).astype(np.int64)

    def indices(self, batch: int, index_sets: np.ndarray | None = None) -> np.ndarray:
        """float32 [M, B | 1, D]: row b's set `index_sets[b]` (default 0) of the bank."""
        sets = np.zeros(batch, np.int64) if index_sets is None else np.asarray(index_sets)
        if sets.shape != (batch,):
            raise EstimatorError(f"index_sets must be [{batch}], got {sets.shape}")
        if self.bank.shape[0] == 1:  # one fixed set: shared by the batch (a faster product)
            return self.bank[0][:, None, :]
        return np.swapaxes(self.bank[sets % self.bank.shape[0]], 0, 1)  # [M, B, D]
