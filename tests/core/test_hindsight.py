"""Hindsight replays: a replay from step t with the expert in control is the full run that
queries at t, row for row; the help table folds them."""

from __future__ import annotations

import numpy as np
import pytest

from agents import Policy
from core.hindsight import HELP_DTYPES, QUERY_TAU, QueryAt, help_replays, help_table
from core.rollout import EPISODE_DTYPES, STEP_DTYPES, Handover, LoopConfig, run_episodes
from tests.estimators.helpers import save_checkpoint

SEEDS = list(range(70_000, 70_006))
LOOPS = {
    "one step, GRU reset": LoopConfig(batch_size=8, sample_seed=3),
    "three steps, no reset": LoopConfig(
        batch_size=8, sample_seed=3, handover_steps=3, handover_reset=False
    ),
}


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Policy:
    return Policy.from_checkpoint(save_checkpoint(tmp_path_factory.mktemp("base") / "b", seed=7))


def _rows(table: dict[str, np.ndarray], mask: np.ndarray, keys) -> dict[str, np.ndarray]:
    return {k: table[k][mask] for k in keys}


@pytest.mark.parametrize("name", list(LOOPS))
def test_a_replay_from_step_t_is_the_full_run_that_asks_at_t(policy, name):
    loop = LOOPS[name]
    ids = [10 + i for i in range(len(SEEDS))]
    part, stats = help_replays(policy, SEEDS, loop, episode_ids=ids)
    lengths = dict(zip(part.alone.episodes["episode_id"].tolist(),
                       part.alone.episodes["length"].tolist(), strict=True))  # fmt: skip
    assert len(part.asks) == sum(lengths.values())  # one replay per step of every episode
    assert stats["env_steps"] == len(part.alone.steps["t"]) + len(part.replays.steps["t"])
    step_keys = [k for k in STEP_DTYPES if k != "episode_id"]
    episode_keys = [k for k in EPISODE_DTYPES if k != "episode_id"]
    checked = 0
    for k, (episode, t) in enumerate(part.asks):
        if t not in (0, 1, lengths[episode] // 2, lengths[episode] - 1):
            continue
        seed = SEEDS[ids.index(episode)]
        full = run_episodes(policy, QueryAt({seed: t}), [seed], QUERY_TAU, loop,
                            episode_ids=[episode])  # fmt: skip
        assert np.flatnonzero(full.steps["queried"]).tolist() == [t]  # it asks once, at t
        after = full.steps["t"] >= t
        replay = part.replays.steps["episode_id"] == k
        for key in step_keys:
            np.testing.assert_array_equal(
                full.steps[key][after], part.replays.steps[key][replay], err_msg=key
            )
        alone = (part.alone.steps["episode_id"] == episode) & (part.alone.steps["t"] < t)
        for key in STEP_DTYPES:
            np.testing.assert_array_equal(
                full.steps[key][~after], part.alone.steps[key][alone], err_msg=key
            )
        for key in episode_keys:
            assert full.episodes[key][0] == part.replays.episodes[key][k], key
        checked += 1
    assert checked >= 3 * len(SEEDS)


def test_the_help_table_folds_the_replays_and_does_not_depend_on_the_chunk(policy):
    loop = LOOPS["three steps, no reset"]
    table, stats = help_table(policy, SEEDS, loop, chunk=256)
    assert set(table) == set(HELP_DTYPES)
    assert all(table[k].dtype == np.dtype(v) for k, v in HELP_DTYPES.items())
    alone = run_episodes(policy, None, SEEDS, float("inf"), loop)
    assert len(table["t"]) == int(alone.episodes["length"].sum())
    where = np.searchsorted(alone.episodes["episode_id"], table["episode_id"])
    np.testing.assert_array_equal(table["alone_success"], alone.episodes["success"][where])
    np.testing.assert_array_equal(table["alone_return"], alone.episodes["return"][where])
    np.testing.assert_array_equal(table["seed"], np.asarray(SEEDS)[table["episode_id"]])
    # The expert acts 3 steps, fewer only if the episode ends first.
    left = table["help_length"] - table["t"]
    np.testing.assert_array_equal(table["expert_steps"], np.minimum(3, left))
    # A query at the last step of an episode changes only that step.
    assert stats["env_steps"] > len(table["t"])
    pieces = [2, 3]
    for chunk in pieces:
        again, _ = help_table(policy, SEEDS, loop, chunk=chunk)
        for key in HELP_DTYPES:
            np.testing.assert_array_equal(again[key], table[key], err_msg=f"{key} chunk={chunk}")


def test_hindsight_replays_refuse_a_hand_over_that_reads_a_score(policy):
    loop = LoopConfig(batch_size=8, handover=Handover(rule="until_safe"))
    with pytest.raises(ValueError, match="steps` hand-over rule"):
        help_table(policy, SEEDS[:1], loop)
