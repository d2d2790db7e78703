"""Session fixtures: real (untrained) RLlib checkpoints of tiny PPO-GRU modules."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.estimators.helpers import save_checkpoint


@pytest.fixture(scope="session")
def member_checkpoints(tmp_path_factory) -> tuple[Path, ...]:
    """Three tiny member checkpoints with different seeds."""
    root = tmp_path_factory.mktemp("members")
    return tuple(save_checkpoint(root / f"member_{k}", seed=100 + k) for k in range(3))


@pytest.fixture(scope="session")
def base_checkpoint(tmp_path_factory) -> Path:
    """A tiny base-policy checkpoint."""
    return save_checkpoint(tmp_path_factory.mktemp("base") / "base", seed=7)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """One intra-op thread: on a shared 2-core machine, two threads contend (~50x slower)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
