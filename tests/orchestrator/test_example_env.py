"""Issue 40's "done when": a study on the example env named by its id alone (`train: {env: ...}`,
no env_kwargs) builds and runs end to end, and a float-observation variant of it is refused by
`hilq validate` in seconds, before any training."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import yaml

from core import results
from tests.orchestrator.helpers import fake_plugin, hilq_with, install_example
from tests.orchestrator.test_env_plugin import ENV_ID, MAX_STEPS, TERMINATIONS, tiny_study_config

FLOAT_ID = "Plug/FloatTiny-v0"
FLOAT_POINT = "float_tiny:ENTRIES"
# The example env with float32 observations: the agents' estimators read uint8 (issue 40: such
# an env validated "valid" and failed at thresholds after 861 s).
FLOAT_SOURCE = f"""
import numpy as np
from gymnasium import spaces

from envs.registry import EnvEntry
from hilq_tiny_grid import TinyGridEnv, query


class FloatTinyEnv(TinyGridEnv):
    \"\"\"TinyGrid, its view as float32.\"\"\"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        shape = self.observation_space.shape
        self.observation_space = spaces.Box(0.0, 255.0, shape, dtype=np.float32)

    def observe(self):
        return super().observe().astype(np.float32)


ENTRIES = [EnvEntry({FLOAT_ID!r}, FloatTinyEnv, query, summary="TinyGrid, float views")]
"""


@pytest.fixture(scope="module")
def example_site(tmp_path_factory) -> Path:
    """The example installed, and beside it (same folder) the float variant's plugin."""
    site = install_example(tmp_path_factory.mktemp("example_env"), "tiny_grid")
    return fake_plugin(site, "float-tiny", "hilq.envs", f"f = {FLOAT_POINT}", "float_tiny",
                       FLOAT_SOURCE)  # fmt: skip


def id_alone(cfg: dict, env_id: str) -> dict:
    """`cfg` with `train.env` the id and no `train.env_kwargs` (the example README's form)."""
    cfg["train"]["env"] = env_id
    cfg["train"].pop("env_kwargs", None)
    return cfg


@pytest.mark.study  # a tiny study on the example env (a few minutes on two busy cores)
@pytest.mark.timeout(1800)
def test_the_example_env_by_id_alone_runs_and_a_float_variant_is_refused(example_site, tmp_path):
    cfg = id_alone(tiny_study_config(tmp_path), FLOAT_ID)
    bad = tmp_path / "float.yaml"
    bad.write_text(yaml.safe_dump(cfg, sort_keys=False))
    start = time.monotonic()
    refused = hilq_with(example_site, "validate", str(bad), timeout=300)
    refused_s = time.monotonic() - start
    assert refused.returncode == 2, refused.stdout[-2000:] + refused.stderr[-2000:]
    assert f"{FLOAT_ID} (from the hilq.envs entry point of float-tiny ({FLOAT_POINT}))" in (
        refused.stderr
    )
    assert "breaks the env protocol: observations must be a uint8 Box" in refused.stderr
    assert "Traceback" not in refused.stderr
    print(f"hilq validate refused the float-observation env in {refused_s:.1f} s")

    cfg = id_alone(tiny_study_config(tmp_path), ENV_ID)
    assert "env_kwargs" not in cfg["train"]
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    valid = hilq_with(example_site, "validate", str(path), timeout=300)
    assert valid.returncode == 0 and "valid" in valid.stdout, valid.stdout + valid.stderr
    storage = tmp_path / "studies"
    run = hilq_with(example_site, "run", str(path), "--storage", str(storage), timeout=1700)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]

    root = storage / cfg["study"]
    train = json.loads((root / "config.json").read_text())["train"]
    assert train["env"] == ENV_ID and not train.get("env_kwargs")
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    assert set(episodes.termination) <= TERMINATIONS, set(episodes.termination)
    assert 0 < episodes.length.max() <= MAX_STEPS  # the example's episodes, not HazardGrid's
    assert f"Environment: `{ENV_ID}`" in (root / "report" / "report.md").read_text()
