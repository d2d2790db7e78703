"""Every size a config sets is bounded: refused above the bound with the field named (exit 2,
nothing created), accepted at it, and the loop runs at the largest sizes that are cheap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.rollout import MAX_BATCH_SIZE, MAX_HANDOVER_STEPS, MAX_ORACLE_HORIZON, LoopConfig
from envs.hazard_grid import MAX_SIZE, MAX_STEPS, HazardGridEnv
from envs.oracle import MAX_EXACT_CELLS, exact_cells, exact_success_rate
from orchestrator.cli import load_config, main
from orchestrator.config import MAX_ACTORS, MAX_DATA_STEPS, MAX_SHARD_EPISODES
from tests.orchestrator.helpers import smoke_variant

ROOT = Path(__file__).resolve().parents[2]


def evaluation(**values):
    return lambda d: d["evaluation"].update(values)


def handover(**rule):
    return lambda d: d["evaluation"]["handovers"].update(h2={"rule": "until_safe", **rule})


def env(**kwargs):
    return lambda d: d["train"].update(env_kwargs=kwargs)


@pytest.mark.parametrize(
    ("mutate", "where", "why"),
    [
        (evaluation(num_actors=1_000_000), "evaluation.num_actors", f"at most {MAX_ACTORS}"),
        (evaluation(batch_size=10**9), "evaluation.batch_size", str(MAX_BATCH_SIZE)),
        (evaluation(oracle_horizon=10**9), "evaluation.oracle_horizon", str(MAX_ORACLE_HORIZON)),
        (evaluation(handover_steps=10**6), "evaluation.handover_steps", "1000"),
        (evaluation(shard_episodes=10**6), "evaluation.shard_episodes", "at most 10_000"),
        (handover(max_steps=10**12), "evaluation.handovers.h2.max_steps", "1000"),
        (handover(agree_steps=10**6), "evaluation.handovers.h2.agree_steps", "1000"),
        (lambda d: d["risk"].update(network={"hiddens": [10**6]}), "risk", "layer sizes"),
        (
            lambda d: d["epinet"].update(data_steps=MAX_DATA_STEPS + 1),
            "epinet",
            f"at most {MAX_DATA_STEPS:_}",
        ),
        (
            lambda d: d["risk"].update(data_steps=MAX_DATA_STEPS + 1),
            "risk",
            f"at most {MAX_DATA_STEPS:_}",
        ),
        (lambda d: d["risk"].update(network={"hiddens": [8192] * 3}), "risk", "weights"),
        (lambda d: d["epinet"].update(network={"torso_hiddens": [4096] * 4}), "epinet", "weights"),
        (
            lambda d: d.update(replicates={"count": 100, "mode": "independent"}),
            "replicates.count=100",
            "training trials",
        ),
        (
            lambda d: (d["evaluation"].update(episodes=1000), d["report"].update(bootstrap=10**5)),
            "report.bootstrap",
            "bootstrap counts",
        ),
        (
            lambda d: (d["evaluation"].update(episodes=10**5), d["report"].update(bootstrap=2000)),
            "report.bootstrap",
            "at most 67_108_864",
        ),
        (
            lambda d: (
                d["thresholds"]["grids"].update(epinet=list(range(1, 1000))),
                d["replicates"].update(count=3),
            ),
            "thresholds stage would run",
            "at most 50_000",
        ),
        # hand-over rule names that read as another arm
        (lambda d: d["evaluation"].update(handovers={"risk": {"steps": 2}}), "risk", "method"),
        (lambda d: d["evaluation"].update(handovers={"random": {"steps": 2}}), "random", "arm"),
        (lambda d: d["evaluation"].update(handovers={"agent": {"steps": 2}}), "agent", "arm"),
        (lambda d: d["evaluation"].update(handovers={"r1": {"steps": 2}}), "r1", "replicate"),
        (evaluation(handover_methods=[]), "evaluation.handover_methods", "empty"),
        (evaluation(handover_methods=["risk", "risk"]), "handover_methods", "twice"),
        # the environment's own sizes, and what the exact oracle can solve
        (env(size=1000), "train.env_kwargs", f"size must be in 5..{MAX_SIZE}"),
        (env(max_steps=10**6), "train.env_kwargs", f"max_steps must be in 1..{MAX_STEPS}"),
        # an env the registry does not know
        (lambda d: d["train"].update(env="HILQ/Nowhere-v0"), "train.env", "known: HILQ/"),
        (
            lambda d: (env(size=15)(d), d["evaluation"].update(oracle="optimal")),
            "evaluation.oracle=optimal",
            "MAX_EXACT_CELLS",
        ),
    ],
)
def test_sizes_above_their_bound_are_refused_with_the_field(tmp_path, capsys, mutate, where, why):
    path = smoke_variant(tmp_path, mutate)
    before = sorted(tmp_path.rglob("*"))
    for command in ("validate", "run"):
        assert main([command, str(path)]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and where in err and why in err, err
        assert "Traceback" not in err
    assert sorted(tmp_path.rglob("*")) == before


def env_of(env_id, **kwargs):
    return lambda d: d["train"].update(env=env_id, env_kwargs=kwargs)


LAVA_GAP = "HILQ/MiniGrid-LavaGapS7-v0"
OBSTACLES = "HILQ/MiniGrid-Dynamic-Obstacles-6x6-v0"


@pytest.mark.parametrize(
    ("mutate", "why"),
    [
        # values the env would clamp or replace: refused with the kwarg and what is allowed
        (env_of(OBSTACLES, n_obstacles=-3), "n_obstacles must be in 0..4 (in a 6x6 room"),
        (env_of(OBSTACLES, n_obstacles=1_000_000), "n_obstacles must be in 0..4"),
        # a view the agents' network cannot read, refused before the protocol's episode
        (env_of(LAVA_GAP, agent_view_size=1001), "the network reads views of at most 31x31"),
        # reasons that were none: an empty message, Python's comparison error
        (env_of(OBSTACLES, size=-5), "size must be in 4..16 (walls included"),
        (env(n_lava="four"), "n_lava must be an integer in 0..9 (lava is drawn"),
        # a bare MiniGrid assert still says what failed (the size sets the width): its line
        (env(width=9), ("AssertionError (no message) at minigrid_env.py:", "assert width is None")),
    ],
)
def test_env_kwargs_the_env_would_not_honour_are_refused_with_a_reason(
    tmp_path, capsys, mutate, why
):
    path = smoke_variant(tmp_path, mutate)
    for command in ("validate", "run"):
        assert main([command, str(path)]) == 2
        err = capsys.readouterr().err
        whys = (why,) if isinstance(why, str) else why
        assert str(path) in err and "train.env_kwargs" in err, err
        assert all(w in err for w in whys) and "Traceback" not in err, err
    assert not (tmp_path / "store").exists()


def test_the_largest_accepted_sizes_validate(tmp_path):
    def edge(d):
        d["evaluation"].update(
            num_actors=MAX_ACTORS,
            batch_size=MAX_BATCH_SIZE,
            oracle_horizon=MAX_ORACLE_HORIZON,
            shard_episodes=MAX_SHARD_EPISODES,
            handover_steps=MAX_HANDOVER_STEPS,
        )
        d["evaluation"]["handovers"]["safe"].update(
            max_steps=MAX_HANDOVER_STEPS, agree_steps=MAX_HANDOVER_STEPS
        )
        d["train"].update(env_kwargs={"size": MAX_SIZE, "max_steps": MAX_STEPS})
        d["risk"].update(network={"hiddens": [4096, 4096]})  # 16.8M weights: the bound
        d["epinet"].update(data_steps=MAX_DATA_STEPS)
        d["seeds"]["epinet_data"] = 10_000_000  # a data range that long needs seeds of its own

    cfg = load_config(smoke_variant(tmp_path, edge))
    assert cfg.evaluation.num_actors == MAX_ACTORS and cfg.train.env_kwargs["size"] == MAX_SIZE
    assert cfg.epinet.data_steps == MAX_DATA_STEPS


def test_the_loop_runs_at_the_largest_cheap_sizes(tmp_path):
    # The widest A* forecast and the longest hand-over, in a large room: episodes still end.
    from agents.policy import Policy
    from core.rollout import run_episodes
    from envs.spec import EnvSpec
    from tests.orchestrator.conftest import save_module

    loop = LoopConfig(
        oracle_horizon=MAX_ORACLE_HORIZON, handover_steps=MAX_HANDOVER_STEPS, batch_size=2
    )
    policy = Policy.from_checkpoint(save_module(tmp_path / "m", seed=0))
    result = run_episodes(policy, None, [0, 1], -np.inf, loop, EnvSpec.of({"size": 11}))
    assert set(result.steps["expert_acting"].tolist()) == {True}  # the expert held control
    assert len(result.episodes["seed"]) == 2


def test_the_exact_oracle_is_bounded_and_the_ceiling_reads_nan_beyond():
    assert exact_cells(7, True, 100) <= MAX_EXACT_CELLS  # the paper's room
    assert exact_cells(15, True, 100) > MAX_EXACT_CELLS
    assert np.isnan(exact_success_rate(size=15))
    with pytest.raises(ValueError, match="size must be in"):
        HazardGridEnv(size=MAX_SIZE + 1)
    with pytest.raises(ValueError, match="max_steps must be in"):
        HazardGridEnv(max_steps=MAX_STEPS + 1)


def test_loop_configs_are_strict_wherever_they_are_built():
    with pytest.raises(ValueError, match="valid integer"):
        LoopConfig(batch_size=True)
    with pytest.raises(ValueError, match="valid integer"):
        LoopConfig(batch_size="64")
    with pytest.raises(ValueError, match="less than or equal"):
        LoopConfig(batch_size=MAX_BATCH_SIZE + 1)
    with pytest.raises(ValueError, match="sample_seed"):
        LoopConfig(sample_seed=2**40)
