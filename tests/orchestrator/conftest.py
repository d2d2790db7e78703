"""Shared fixtures: one embedded Ray per test session, and real (untrained) study artefacts."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from envs import HazardGridEnv
from tests.orchestrator.helpers import hilq


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by marker
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test that reads the session's smoke study is a `study` test: the default suite stays a
    few minutes, and CI (which runs both) builds the smoke study once, not once per run."""
    for item in items:
        if "smoke_run" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.study)


@pytest.fixture(scope="session")
def ray_local():
    """An embedded private Ray for the whole session (start-up costs ~5 s)."""
    from orchestrator.ray_session import ray_session

    with ray_session(num_cpus=2):
        yield


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """The shipped smoke config, run once per session: (study folder, the `hilq run` result).

    Tests that change the folder (e.g. add console rows) work on a copy of it.
    """
    storage = tmp_path_factory.mktemp("studies")
    run = hilq("run", "tune_configs/smoke.yaml", "--storage", str(storage))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return storage / "smoke", run


@pytest.fixture(scope="session")
def smoke_study(smoke_run) -> Path:
    """The folder of the session's smoke study (copy it before changing anything in it)."""
    return smoke_run[0]


def save_module(path: Path, seed: int) -> str:
    """A real RLlib PPO-GRU module checkpoint (untrained, seeded)."""
    from agents.rl_module import ModuleConfig, PPOGRUModule

    torch.manual_seed(seed)
    env = HazardGridEnv()
    module = PPOGRUModule(
        observation_space=env.observation_space,
        action_space=env.action_space,
        model_config=ModuleConfig().to_model_config(),
    )
    module.save_to_path(path)
    return str(path)


@pytest.fixture(scope="session")
def artifacts(tmp_path_factory):
    """Agents, two ensemble members and a (briefly fitted) epinet, as the stages write them."""
    from agents.policy import Policy
    from core.estimator_data import fit_epinet
    from core.rollout import LoopConfig
    from envs.spec import EnvSpec
    from estimators.epinet import EpinetStageConfig
    from orchestrator.evaluation import Artifacts

    root = tmp_path_factory.mktemp("artifacts")
    base = save_module(root / "base", 0)
    members = [save_module(root / f"member_{k}", 1 + k) for k in range(2)]
    epinet = root / "epinet.npz"
    fit_epinet(
        Policy.from_checkpoint(base),
        epinet,
        EpinetStageConfig(data_steps=300, epochs=2),
        100_000,
        LoopConfig(batch_size=8),
        EnvSpec(),
    )
    return Artifacts(
        agents={"base": base, "base_unregularized": members[0]},
        members=members,
        params={"epinet": {"base": str(epinet)}},
    )
