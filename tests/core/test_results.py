"""Result datasets: schema checks, atomic deterministic shards, strict per-file reading."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from core import results
from core.results import (
    EPISODES_SCHEMA,
    PARTITION_KEY,
    SCHEMA_KEY,
    STEPS_SCHEMA,
    ResultsError,
    check_episodes_match_steps,
    list_shards,
    read_dataset,
    shard_name,
    write_shard,
)


def key_columns(
    method: str, split: str, tau: float, episode_id: int, seed: int | None = None
) -> dict:
    """The columns that name an episode (its arm id is the method's name; seed = id)."""
    return {
        "study": "unit",
        "arm": method,
        "method": method,
        "agent": "base",
        "expert": "oracle",
        "split": split,
        "tau": tau,
        "episode_id": episode_id,
        "seed": episode_id if seed is None else seed,
    }


def step_rows(
    episode_id: int,
    length: int,
    *,
    method: str = "epinet",
    split: str = "test",
    tau: float = 0.5,
    seed: int | None = None,
    queried: tuple[int, ...] = (),
    would: tuple[int, ...] = (),
    timeout: bool = False,
    reward: float = 0.25,
) -> list[dict]:
    """One complete episode as step dicts; the last step ends it (truncated on timeout)."""
    rows = []
    for t in range(length):
        last = t == length - 1
        rows.append(
            {
                **key_columns(method, split, tau, episode_id, seed),
                "t": t,
                "score": 0.1 * t,
                "queried": t in queried,
                "agent_action": t % 3,
                "oracle_action": (t + 1) % 3,
                "agent_action_optimal": t % 2 == 0,
                "agent_would_terminate": t in would,
                "executed_action": (t + 1) % 3 if t in queried else t % 3,
                "expert_acting": t in queried,
                "answer_latency_s": None,
                "reward": reward * (t + 1),
                "raw_reward": (-1.0 if timeout else 1.0) if last else 0.0,  # ends at the goal
                "terminated": last and not timeout,
                "truncated": last and timeout,
            }
        )
    return rows


def steps_table(rows: list[dict]) -> pa.Table:
    return pa.Table.from_pylist(rows, schema=STEPS_SCHEMA)


def episode_row(
    episode_id: int,
    length: int,
    ret: float,
    n_queries: int,
    avoided: bool,
    termination: str,
    *,
    method: str = "epinet",
    split: str = "test",
    tau: float = 0.5,
) -> dict:
    return {
        **key_columns(method, split, tau, episode_id),
        "length": length,
        "return": ret,
        "success": termination == "goal",
        "n_queries": n_queries,
        "terminal_avoided": avoided,
        "termination": termination,
    }


def write_raw(path: Path, table: pa.Table, metadata: dict[bytes, bytes] | None) -> None:
    """A file written without the module's checks, to fake foreign or damaged shards."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata(metadata), path)


def body_without_partition(table: pa.Table) -> pa.Table:
    return table.drop_columns(["arm", "split"])


GOOD_META = {SCHEMA_KEY: b"steps/4", PARTITION_KEY: b"arm=epinet/split=test"}


@pytest.fixture
def two_episodes() -> list[dict]:
    # Out of order on purpose: the writer sorts, the reader must give key order back.
    return step_rows(1, 2, queried=(0,), would=(0,)) + step_rows(0, 3, queried=(1, 2))


def expected_order(rows: list[dict]) -> list[dict]:
    return sorted(rows, key=lambda r: (r["episode_id"], r["t"]))


# ---------------------------------------------------------------------------------------------
# Names and schemas


def test_shard_name_is_zero_padded_and_inclusive():
    assert shard_name(0, 99) == "seeds-000000-000099"
    with pytest.raises(ResultsError):
        shard_name(10, 9)


def test_schemas_carry_their_version_and_exact_types():
    assert STEPS_SCHEMA.metadata[SCHEMA_KEY] == b"steps/4"
    assert STEPS_SCHEMA.field("raw_reward").type == pa.float64()
    assert EPISODES_SCHEMA.metadata[SCHEMA_KEY] == b"episodes/3"
    assert STEPS_SCHEMA.field("t").type == pa.int32()
    assert STEPS_SCHEMA.field("agent_action").type == pa.int8()
    assert EPISODES_SCHEMA.field("n_queries").type == pa.int32()
    assert "arm" not in results.file_schema("steps").names


# ---------------------------------------------------------------------------------------------
# Writing and reading back


def test_round_trip_equals_input(tmp_path, two_episodes):
    path = write_shard(tmp_path, "steps", steps_table(two_episodes), shard_name(0, 1))
    assert path == tmp_path / "steps/arm=epinet/split=test/seeds-000000-000001.parquet"
    back = read_dataset(tmp_path, "steps")
    assert back.schema.equals(STEPS_SCHEMA, check_metadata=True)
    assert back.to_pylist() == expected_order(two_episodes)


def test_identical_write_is_byte_identical_and_not_duplicated(tmp_path, two_episodes):
    path = write_shard(tmp_path, "steps", steps_table(two_episodes), shard_name(0, 1))
    first = path.read_bytes()
    # Same rows in another order: still the same bytes.
    write_shard(tmp_path, "steps", steps_table(two_episodes[::-1]), shard_name(0, 1))
    assert path.read_bytes() == first
    assert list_shards(tmp_path, "steps") == [path]
    assert read_dataset(tmp_path, "steps").num_rows == len(two_episodes)
    # No temp files are left behind.
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]


def test_retried_shard_overwrites(tmp_path, two_episodes):
    write_shard(tmp_path, "steps", steps_table(two_episodes), shard_name(0, 1))
    retry = step_rows(0, 2, reward=-1.0) + step_rows(1, 1, reward=-1.0)
    write_shard(tmp_path, "steps", steps_table(retry), shard_name(0, 1))
    back = read_dataset(tmp_path, "steps")
    assert back.to_pylist() == expected_order(retry)


def test_episodes_round_trip(tmp_path):
    rows = [episode_row(0, 3, 1.5, 2, False, "goal"), episode_row(1, 2, 0.75, 1, True, "lava")]
    write_shard(tmp_path, "episodes", pa.Table.from_pylist(rows, EPISODES_SCHEMA), "seeds-0-1")
    assert read_dataset(tmp_path, "episodes").to_pylist() == rows


def test_partition_filtering(tmp_path):
    parts = [("epinet", "test"), ("epinet", "validation"), ("ensemble", "test")]
    for i, (method, split) in enumerate(parts):
        rows = step_rows(i, 2, method=method, split=split)
        write_shard(tmp_path, "steps", steps_table(rows), shard_name(i, i))

    def combos(table: pa.Table) -> set[tuple[str, str]]:
        return set(zip(table["method"].to_pylist(), table["split"].to_pylist(), strict=True))

    assert combos(read_dataset(tmp_path, "steps")) == set(parts)
    assert combos(read_dataset(tmp_path, "steps", arm="epinet")) == set(parts[:2])
    assert combos(read_dataset(tmp_path, "steps", split="test")) == {parts[0], parts[2]}
    assert combos(read_dataset(tmp_path, "steps", arm="epinet", split="validation")) == {parts[1]}
    assert read_dataset(tmp_path, "steps", arm="random").num_rows == 0
    assert len(list_shards(tmp_path, "steps", arm=["epinet", "ensemble"])) == 3


def test_reader_sorts_across_shards(tmp_path):
    write_shard(tmp_path, "steps", steps_table(step_rows(5, 2)), shard_name(5, 5))
    write_shard(tmp_path, "steps", steps_table(step_rows(2, 3)), shard_name(2, 2))
    back = read_dataset(tmp_path, "steps")
    assert list(zip(back["episode_id"].to_pylist(), back["t"].to_pylist(), strict=True)) == [
        (2, 0),
        (2, 1),
        (2, 2),
        (5, 0),
        (5, 1),
    ]


def test_plain_pandas_reads_the_hive_layout(tmp_path, two_episodes):
    write_shard(tmp_path, "steps", steps_table(two_episodes), shard_name(0, 1))
    frame = pd.read_parquet(tmp_path / "steps")
    assert len(frame) == len(two_episodes)
    assert set(frame["method"].astype(str)) == {"epinet"}


# ---------------------------------------------------------------------------------------------
# Input checks at write time


def test_write_accepts_typed_numpy_columns_and_python_lists(tmp_path):
    n = 2
    cols = {
        "study": ["unit"] * n,
        "arm": np.array(["epinet"] * n),
        "method": np.array(["epinet"] * n),
        "agent": np.array(["base"] * n),
        "expert": np.array(["oracle"] * n),
        "split": ["test"] * n,
        "tau": np.full(n, 0.5),
        "episode_id": np.zeros(n, dtype=np.int64),
        "seed": np.zeros(n, dtype=np.int64),
        "t": np.arange(n, dtype=np.int32),
        "score": np.array([0.2, 0.9]),
        "queried": np.array([False, True]),
        "agent_action": np.array([0, 2], dtype=np.int8),
        "oracle_action": [1, 2],  # Python ints: typed from the schema, overflow-checked
        "agent_action_optimal": np.array([True, True]),
        "agent_would_terminate": np.array([False, False]),
        "executed_action": np.array([0, 2], dtype=np.int8),
        "expert_acting": np.array([False, True]),
        "answer_latency_s": np.full(n, np.nan),
        "reward": np.array([0.0, 2.0]),
        "raw_reward": np.array([0.0, 1.0]),
        "terminated": np.array([False, True]),
        "truncated": np.array([False, False]),
    }
    write_shard(tmp_path, "steps", cols, shard_name(0, 0))
    back = read_dataset(tmp_path, "steps")
    assert back["oracle_action"].to_pylist() == [1, 2]
    assert back["score"].to_pylist() == [0.2, 0.9]


def test_write_accepts_a_dataframe_with_exact_dtypes(tmp_path, two_episodes):
    frame = pd.DataFrame(two_episodes).astype(
        {
            "t": "int32",
            "agent_action": "int8",
            "oracle_action": "int8",
            "executed_action": "int8",
        }
    )
    write_shard(tmp_path, "steps", frame, shard_name(0, 1))
    assert read_dataset(tmp_path, "steps").to_pylist() == expected_order(two_episodes)


def test_write_refuses_int64_where_int32_is_required(tmp_path, two_episodes):
    frame = pd.DataFrame(two_episodes).astype(
        {"agent_action": "int8", "oracle_action": "int8", "executed_action": "int8"}
    )  # "t" stays int64, as pandas makes it
    with pytest.raises(ResultsError, match=r"'t'.*int64.*int32"):
        write_shard(tmp_path, "steps", frame, shard_name(0, 1))
    assert not (tmp_path / "steps").exists() or not list_shards(tmp_path, "steps")


def test_write_refuses_floats_in_an_integer_column(tmp_path):
    rows = steps_table(step_rows(0, 2)).to_pydict()
    rows["oracle_action"] = [1.5, 2.0]
    with pytest.raises(ResultsError, match="oracle_action"):
        write_shard(tmp_path, "steps", rows, shard_name(0, 0))


def test_write_refuses_overflow_in_python_lists(tmp_path):
    rows = steps_table(step_rows(0, 2)).to_pydict()
    rows["agent_action"] = [0, 300]
    with pytest.raises(ResultsError, match="agent_action"):
        write_shard(tmp_path, "steps", rows, shard_name(0, 0))


def test_write_names_missing_and_extra_columns(tmp_path, two_episodes):
    table = steps_table(two_episodes)
    with pytest.raises(ResultsError, match=r"missing.*'reward'"):
        write_shard(tmp_path, "steps", table.drop_columns(["reward"]), shard_name(0, 1))
    extra = table.append_column("note", pa.array(["x"] * table.num_rows))
    with pytest.raises(ResultsError, match=r"unexpected.*'note'"):
        write_shard(tmp_path, "steps", extra, shard_name(0, 1))


def test_write_refuses_nulls(tmp_path, two_episodes):
    table = steps_table(two_episodes)
    scores = pa.array([None] + [0.5] * (table.num_rows - 1), pa.float64())
    table = table.set_column(table.schema.get_field_index("score"), "score", scores)
    with pytest.raises(ResultsError, match=r"'score'.*null"):
        write_shard(tmp_path, "steps", table, shard_name(0, 1))


def test_write_refuses_mixed_partitions_and_bad_values(tmp_path):
    mixed = step_rows(0, 1, method="epinet") + step_rows(1, 1, method="ensemble")
    with pytest.raises(ResultsError, match="one arm"):
        write_shard(tmp_path, "steps", steps_table(mixed), shard_name(0, 1))
    with pytest.raises(ResultsError, match="split"):
        write_shard(tmp_path, "steps", steps_table(step_rows(0, 1, split="train")), "s0")
    with pytest.raises(ResultsError, match="bad arm name"):
        write_shard(tmp_path, "steps", steps_table(step_rows(0, 1, method="a=b")), "s0")
    one_arm_two_taus = step_rows(0, 1) + step_rows(1, 1, tau=0.25)
    with pytest.raises(ResultsError, match="arm 'epinet' has several taus"):
        write_shard(tmp_path, "steps", steps_table(one_arm_two_taus), shard_name(0, 1))
    with pytest.raises(ResultsError, match="empty"):
        write_shard(tmp_path, "steps", STEPS_SCHEMA.empty_table(), "s0")
    bad_cause = [episode_row(0, 1, 0.0, 0, False, "fell")]
    with pytest.raises(ResultsError, match="termination"):
        write_shard(tmp_path, "episodes", pa.Table.from_pylist(bad_cause, EPISODES_SCHEMA), "s0")


def test_write_refuses_seeds_outside_the_named_range(tmp_path):
    rows = step_rows(0, 1, seed=100)
    with pytest.raises(ResultsError, match=r"seeds 0\.\.99"):
        write_shard(tmp_path, "steps", steps_table(rows), shard_name(0, 99))


def test_write_refuses_incomplete_or_duplicated_episodes(tmp_path):
    gap = [r for r in step_rows(0, 3) if r["t"] != 1]
    with pytest.raises(ResultsError, match=r"t = 0..length-1"):
        write_shard(tmp_path, "steps", steps_table(gap), "s0")
    unfinished = step_rows(0, 3)[:2]
    with pytest.raises(ResultsError, match="last step"):
        write_shard(tmp_path, "steps", steps_table(unfinished), "s0")
    early = step_rows(0, 3)
    early[0]["terminated"] = True
    with pytest.raises(ResultsError, match="before the last step"):
        write_shard(tmp_path, "steps", steps_table(early), "s0")
    dup = step_rows(0, 2) + step_rows(0, 2)
    with pytest.raises(ResultsError, match="duplicate"):
        write_shard(tmp_path, "steps", steps_table(dup), "s0")


# ---------------------------------------------------------------------------------------------
# Damaged or foreign files: each is an error that names the file


@pytest.mark.parametrize("keep", [0.5, 0.9, 12])
def test_truncated_shard_is_named(tmp_path, keep):
    write_shard(tmp_path, "steps", steps_table(step_rows(0, 3)), shard_name(0, 0))
    bad = write_shard(tmp_path, "steps", steps_table(step_rows(1, 3)), shard_name(1, 1))
    data = bad.read_bytes()
    cut = int(len(data) * keep) if isinstance(keep, float) else keep
    bad.write_bytes(data[:cut])
    with pytest.raises(ResultsError) as err:
        read_dataset(tmp_path, "steps")
    assert str(bad) in str(err.value)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda b: b.append_column("note", pa.array(["x"] * b.num_rows)), "note"),  # extra
        (lambda b: b.drop_columns(["queried"]), "queried"),  # missing
        (  # a wider integer type than the schema's
            lambda b: b.set_column(b.schema.get_field_index("t"), "t", b["t"].cast(pa.int64())),
            r"'t'.*int64",
        ),
    ],
)
def test_a_file_off_the_schema_is_named(tmp_path, two_episodes, change, match):
    body = change(body_without_partition(steps_table(two_episodes)))
    path = tmp_path / "steps/arm=epinet/split=test/x.parquet"
    write_raw(path, body, GOOD_META)
    with pytest.raises(ResultsError, match=match) as err:
        read_dataset(tmp_path, "steps")
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    ("meta", "match"),
    [
        ({SCHEMA_KEY: b"steps/2", PARTITION_KEY: b"arm=epinet/split=test"}, "steps/2"),
        ({SCHEMA_KEY: b"episodes/3", PARTITION_KEY: b"arm=epinet/split=test"}, "episodes"),
        (None, "foreign"),
    ],
)
def test_wrong_version_or_foreign_schema_is_named(tmp_path, two_episodes, meta, match):
    body = body_without_partition(steps_table(two_episodes))
    path = tmp_path / "steps/arm=epinet/split=test/x.parquet"
    write_raw(path, body, meta)
    with pytest.raises(ResultsError, match=match) as err:
        read_dataset(tmp_path, "steps")
    assert str(path) in str(err.value)


def test_a_previous_version_file_reads_as_the_oracle_s_rows(tmp_path, two_episodes):
    # steps/3 and episodes/2 (before `expert` and `answer_latency_s`): every expert was the oracle.
    body = body_without_partition(steps_table(two_episodes))
    old = body.drop_columns(["expert", "answer_latency_s"])
    path = tmp_path / "steps/arm=epinet/split=test/x.parquet"
    write_raw(path, old, {**GOOD_META, SCHEMA_KEY: b"steps/3"})
    back = read_dataset(tmp_path, "steps")
    assert set(back["expert"].to_pylist()) == {"oracle"}
    assert np.isnan(back["answer_latency_s"].to_numpy()).all()
    assert back.drop_columns(["expert", "answer_latency_s"]).equals(
        read_dataset_like(steps_table(two_episodes)).drop_columns(["expert", "answer_latency_s"])
    )
    write_raw(path, old, {**GOOD_META, SCHEMA_KEY: b"episodes/2"})  # the other kind's tag
    with pytest.raises(ResultsError, match="episodes/2"):
        read_dataset(tmp_path, "steps")


def read_dataset_like(table: pa.Table) -> pa.Table:
    """A table as `read_dataset` returns it (validated, sorted)."""
    return results.validate_table("steps", table)


@pytest.mark.parametrize(
    ("expert", "latency", "match"),
    [
        ("human", [np.nan, np.nan, np.nan], "no answer latency"),  # a person acted at t = 1
        ("human", [np.nan, -1.0, np.nan], "no answer latency"),
        ("oracle", [np.nan, 0.5, np.nan], "no person acted"),
        ("human", [0.3, 0.5, np.nan], "no person acted"),  # t = 0 was the agent's
        ("robot", [np.nan, np.nan, np.nan], "expert"),
    ],
)
def test_answer_latencies_sit_exactly_on_a_person_s_steps(expert, latency, match):
    rows = step_rows(0, 3, queried=(1,))
    for row, value in zip(rows, latency, strict=True):
        row["expert"], row["answer_latency_s"] = expert, value
    with pytest.raises(ResultsError, match=match):
        results.validate_table("steps", steps_table(rows))
    for row in rows:
        row["expert"], row["answer_latency_s"] = "human", np.nan
    rows[1]["answer_latency_s"] = 0.5
    assert results.validate_table("steps", steps_table(rows)).num_rows == 3


def test_misplaced_shard_is_named(tmp_path, two_episodes):
    path = write_shard(tmp_path, "steps", steps_table(two_episodes), shard_name(0, 1))
    moved = tmp_path / "steps/arm=ensemble/split=test" / path.name
    moved.parent.mkdir(parents=True)
    shutil.copy(path, moved)
    with pytest.raises(ResultsError, match="partition") as err:
        read_dataset(tmp_path, "steps", arm="ensemble")
    assert str(moved) in str(err.value)


def test_stray_files_are_errors_but_temp_files_are_ignored(tmp_path, two_episodes):
    path = write_shard(tmp_path, "steps", steps_table(two_episodes), shard_name(0, 1))
    (path.parent / ".seeds-000002-000003.parquet.123.abc.tmp").write_bytes(b"half")
    assert list_shards(tmp_path, "steps") == [path]
    stray = path.parent / "notes.txt"
    stray.write_text("hi")
    with pytest.raises(ResultsError, match=r"notes\.txt"):
        list_shards(tmp_path, "steps")


def test_overlapping_shards_name_both_files(tmp_path):
    a = write_shard(tmp_path, "steps", steps_table(step_rows(0, 2)), shard_name(0, 0))
    b = write_shard(tmp_path, "steps", steps_table(step_rows(0, 2)), shard_name(0, 1))
    with pytest.raises(ResultsError, match="several shards") as err:
        read_dataset(tmp_path, "steps")
    assert str(a) in str(err.value) and str(b) in str(err.value)


def test_missing_dataset_is_an_error(tmp_path):
    with pytest.raises(ResultsError, match="no steps dataset"):
        read_dataset(tmp_path, "steps")


# ---------------------------------------------------------------------------------------------
# Episodes against steps


@pytest.fixture
def consistent() -> tuple[pa.Table, list[dict]]:
    # Episode 0: 3 steps, rewards .25+.5+.75, queries at t=1,2 (t=2 would have terminated).
    # Episode 1: 2 steps, rewards .25+.5, no query, times out.
    steps = steps_table(step_rows(0, 3, queried=(1, 2), would=(2,)) + step_rows(1, 2, timeout=True))
    episodes = [
        episode_row(0, 3, 1.5, 2, True, "goal"),
        episode_row(1, 2, 0.75, 0, False, "timeout"),
    ]
    return steps, episodes


def test_check_accepts_consistent_tables(consistent):
    steps, episodes = consistent
    check_episodes_match_steps(steps, pa.Table.from_pylist(episodes, EPISODES_SCHEMA))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"length": 4}, "length: 4 in episodes, 3 from steps"),
        ({"return": 1.25}, "return: 1.25 in episodes, 1.5 from steps"),
        ({"n_queries": 1}, "n_queries: 1 in episodes, 2 from steps"),
        ({"terminal_avoided": False}, "terminal_avoided: False in episodes, True from steps"),
        ({"seed": 7}, "seed: 7 in episodes, 0 from steps"),
        # A timeout must end with truncation alone; episode 0's last step is terminated.
        ({"termination": "timeout", "success": False}, "termination.*terminated"),
        # Inside the episode table itself.
        ({"success": False}, "success must be termination == 'goal'"),
        # The steps' raw reward says the goal was reached; the episode row says lava.
        ({"termination": "lava", "success": False}, "success: False in episodes, True from"),
    ],
)
def test_check_names_the_first_mismatching_episode(consistent, change, match):
    steps, episodes = consistent
    episodes[0].update(change)
    with pytest.raises(ResultsError, match=match) as err:
        check_episodes_match_steps(steps, pa.Table.from_pylist(episodes, EPISODES_SCHEMA))
    assert "arm='epinet', split='test', episode_id=0" in str(err.value)


def test_check_tolerates_only_rounding_in_the_return(consistent):
    steps, episodes = consistent
    episodes[0]["return"] = 1.5 + 1e-12  # another summation order could give this
    check_episodes_match_steps(steps, pa.Table.from_pylist(episodes, EPISODES_SCHEMA))
    episodes[0]["return"] = 1.5 + 1e-6
    with pytest.raises(ResultsError, match="return"):
        check_episodes_match_steps(steps, pa.Table.from_pylist(episodes, EPISODES_SCHEMA))


def test_check_catches_missing_episode_rows(consistent):
    steps, episodes = consistent
    with pytest.raises(ResultsError, match="no episode row"):
        check_episodes_match_steps(steps, pa.Table.from_pylist(episodes[:1], EPISODES_SCHEMA))
