"""docs/plugins/envs.md: the plugin its code blocks describe is built as written, keeps HILQ's
env protocol and gymnasium's checks, is found through its entry point, and its oracle answers."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from envs.protocol import check_env_protocol
from tests.envs.helpers import assert_pickle_round_trip, assert_traces_equal, check_env_quietly
from tests.envs.helpers import rollout as seeded_rollout

ROOT = Path(__file__).resolve().parents[2]
GUIDE = ROOT / "docs" / "plugins" / "envs.md"


def blocks(language: str) -> list[str]:
    """The guide's fenced code blocks of `language`, in order."""
    return re.findall(rf"```{language}\n(.*?)```", GUIDE.read_text(), flags=re.S)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The guide's package and its dist-info (entry points from its pyproject) in a folder."""
    site = tmp_path_factory.mktemp("guide_site")
    (package,) = blocks("python")
    (site / "hilq_lava_line").mkdir()
    (site / "hilq_lava_line" / "__init__.py").write_text(package)
    project = tomllib.loads(blocks("toml")[0])["project"]
    info = site / "hilq_lava_line-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\n"
                                   f"Version: {project['version']}\n")  # fmt: skip
    points = project["entry-points"]["hilq.envs"]
    lines = "".join(f"{k} = {v}\n" for k, v in points.items())
    (info / "entry_points.txt").write_text(f"[hilq.envs]\n{lines}")
    return site


@pytest.fixture(scope="module")
def plugin(site):
    """The guide's module, imported."""
    sys.path.insert(0, str(site))
    try:
        import hilq_lava_line

        yield hilq_lava_line
    finally:
        sys.path.remove(str(site))


def test_the_guides_env_keeps_the_protocol_and_gymnasiums_checks(plugin):
    (entry,) = plugin.ENTRIES
    env = entry.make()
    check_env_quietly(env)
    for seed in range(10):
        check_env_protocol(env, seed=seed)
    actions = [2, 2, 1, 2, 0, 2, 2, 2, 0, 2]
    assert_traces_equal(seeded_rollout(env, 4, actions), seeded_rollout(entry.make(), 4, actions))
    env.reset(seed=1)
    env.step(1)
    assert_pickle_round_trip(env, [0.3, 0.3, 0.4])
    assert entry.exact_success_rate() == 1.0


def test_the_guides_oracle_leads_to_the_goal_on_every_layout(plugin):
    (entry,) = plugin.ENTRIES
    query = entry.expert()
    for seed in range(12):
        env = entry.make()
        env.reset(seed=seed)
        for _ in range(env.max_steps):
            answer = query(env, "astar")
            assert answer.safe and not env.would_terminate(answer.action)
            assert query(env, "optimal").action in query(env, "optimal").optimal_actions
            *_, terminated, truncated, info = env.step(answer.action)
            if terminated or truncated:
                break
        assert info["termination"] == "goal"
    with pytest.raises(ValueError, match="unknown oracle kind"):
        query(env, "bfs")


def test_the_guides_entry_point_registers_the_id_with_gymnasium(site):
    """After `import envs`, `gymnasium.make` builds the guide's id and the registry knows it."""
    script = (
        "import gymnasium, envs\n"
        "env = gymnasium.make('LavaLine/Lava-7x5-v0').unwrapped\n"
        "print(type(env).__name__, 'LavaLine/Lava-7x5-v0' in envs.known_envs())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["LavaLineEnv", "True"]
