"""docs/plugins/methods.md's code blocks are one working plugin: installed, fitted, scored."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

from tests.orchestrator.helpers import fake_plugin

ROOT = Path(__file__).resolve().parents[2]
GUIDE = ROOT / "docs" / "plugins" / "methods.md"

# Run in a fresh interpreter with the plugin's folder on the path, as a study's processes are:
# the method arrives through its entry point, fits on a tiny real policy and scores a step.
CHECK = """
import json, sys
from pathlib import Path
import numpy as np
from agents import Policy
from core.fits import fit_job, fit_specs, fits_of
from core.rollout import LoopConfig
from envs.spec import EnvSpec
from estimators import StageOutputs, StepContext, build_estimator, method_spec
from estimators.registry import ORIGINS
from tests.estimators.helpers import env_observations, save_checkpoint

out = Path(sys.argv[1])
spec = method_spec("mean_distance")
fit = fit_specs()["mean_distance_fit"]
policy = Policy.from_checkpoint(save_checkpoint(out / "ckpt", seed=3))
path = out / f"base{fit.suffix}"
cfg = fit.config_type(data_steps=40)
job = fit_job("base", policy, path, cfg, fit.first_seed, LoopConfig(batch_size=4), EnvSpec())
summary = fit.run(job)
est = build_estimator("mean_distance", None, StageOutputs(params={fit.name: path}))
obs, _ = env_observations(3, 1)
est.reset(3)
step = policy.step(obs[0], policy.initial_state(3))
scores = est.score(obs[0], step, StepContext.first_steps(np.arange(3)))
print(json.dumps({"origin": ORIGINS["mean_distance"], "fits": fits_of(["mean_distance"]),
                  "seeds": fit.seeds, "label": spec.title, "summary": summary,
                  "scores": scores.tolist(), "mean_len": len(np.load(path)["mean"])}))
"""


def guide_code() -> str:
    """The guide's python code blocks, in order, as one module."""
    blocks = re.findall(r"```python\n(.*?)```", GUIDE.read_text(), flags=re.S)
    assert len(blocks) >= 5
    return "\n\n".join(blocks)


def test_the_guide_documents_every_field_a_plugin_uses():
    text = GUIDE.read_text()
    for name in ("FitJob", "FitSpec", "MethodSpec", "StageOutputs", "param_file", "hilq.methods",
                 "_reset", "_score", "agent_alone", "in_loop", "hindsight", "publish", "hazards",
                 "feature_dim", "message", "reads_intended", "uses_members"):  # fmt: skip
        assert name in text, name
    for field in ("agent", "policy", "out_path", "config", "first_seed", "loop", "env_spec"):
        assert f"`job.{field}`" in text, field


def test_the_guide_s_plugin_installs_fits_and_scores(tmp_path):
    code = guide_code()
    assert "import core" not in code and "from core" not in code
    site = fake_plugin(tmp_path / "site", "hilq-mean-distance", "hilq.methods",
                       "mean_distance = hilq_mean_distance:METHOD", "hilq_mean_distance",
                       code)  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    run = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(CHECK), str(tmp_path)],
        capture_output=True, text=True, timeout=600, cwd=ROOT, env=env,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["origin"].startswith("hilq-mean-distance")
    assert got["fits"] == ["mean_distance_fit"] and got["seeds"] == "mean_distance_fit_data"
    assert got["label"] == "Feature distance"
    assert got["summary"]["points"] == 40 and got["summary"]["message"].startswith("40 points")
    scores = got["scores"]
    assert len(scores) == 3 and all(s > 0 for s in scores)
    assert got["mean_len"] > 0
