"""Train stage: rollout resets replayed by the learner, real Tune trials, resume, scheduling."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pandas as pd
import pytest
import torch
from ray.rllib.core.columns import Columns

from agents.policy import Policy
from agents.rl_module import GRU_RESET, PPOGRUModule
from orchestrator.config import PPOSettings, TrainConfig
from orchestrator.paths import CHECKPOINTS_FILE, CURVES_FILE
from orchestrator.training import (
    TRIAL_KEY,
    TrainingError,
    TrialSpec,
    build_ppo_config,
    make_env,
    param_space,
    read_checkpoints,
    run_training,
    trial_specs,
)


def tiny(**kwargs) -> TrainConfig:
    base = dict(
        members=1,
        env_steps=256,
        unregularized=0,
        num_envs_per_env_runner=4,
        checkpoint_every=1,
        ppo=PPOSettings(train_batch_size=128, minibatch_size=64, num_epochs=1),
    )
    return TrainConfig(**{**base, **kwargs})


def resolve(space: dict) -> dict[str, dict]:
    """Tune's own resolution of a param space: trial name -> resolved config."""
    from ray.tune.search.variant_generator import generate_variants

    return {cfg["env_config"][TRIAL_KEY]: cfg for _, cfg in generate_variants(space)}


def test_param_space_resolves_each_study_trial_to_its_own_config():
    cfg = TrainConfig(members=1)
    trials = resolve(param_space(cfg, trial_specs(cfg)))
    assert set(trials) == {"base", "member_0", "base_unregularized"}
    for spec in trial_specs(cfg):
        want = build_ppo_config(cfg, spec).to_dict()
        got = trials[spec.name]
        assert got["seed"] == spec.seed
        assert got["_model_config"] == want["_model_config"]
        assert got["env_config"] == want["env_config"]
    assert trials["base_unregularized"]["_model_config"]["gru_reset_prob"] == 0.0
    assert trials["base"]["_model_config"]["gru_reset_prob"] == cfg.gru_reset_prob


def test_param_space_gives_sweep_variants_their_own_ppo_settings():
    a = TrainConfig(members=0, unregularized=0)
    b = a.model_copy(update={"ppo": a.ppo.model_copy(update={"lambda_": 0.98})})
    specs = [TrialSpec("a", 1, True), TrialSpec("b", 2, True)]
    trials = resolve(param_space(a, specs, {"b": b}))
    assert (trials["a"]["lambda"], trials["b"]["lambda"]) == (0.95, 0.98)
    assert (trials["a"]["seed"], trials["b"]["seed"]) == (1, 2)
    assert trials["a"]["lr"] == trials["b"]["lr"]


def test_the_network_reads_its_sizes_off_the_env_and_the_env_id_reaches_the_trial():
    """A 7-wide view makes a (7, 7, 3) network; an env other than HazardGrid travels in the
    trial's env_config (HazardGrid's env_config stays what studies before env ids had)."""
    wide = TrainConfig(members=0, unregularized=0, env_kwargs={"agent_view_size": 7})
    base = trial_specs(wide)[0]
    network = build_ppo_config(wide, base).to_dict()["_model_config"]  # NetworkConfig's fields
    assert tuple(network["obs_shape"]) == (7, 7, 3) and network["n_actions"] == 3
    env_config = build_ppo_config(wide, base).to_dict()["env_config"]
    assert set(env_config) == {"agent_view_size", "random_start_dir_prob", TRIAL_KEY}
    assert make_env(env_config).observation_space.shape == (7, 7, 3)
    lava = TrainConfig(members=0, unregularized=0, env="HILQ/MiniGrid-LavaGapS5-v0")
    env_config = build_ppo_config(lava, trial_specs(lava)[0]).to_dict()["env_config"]
    env = make_env(env_config)
    assert type(env).__name__ == "LavaGapEnv" and env.width == 5
    assert env.random_start_dir_prob == lava.random_start_dir_prob


def test_trial_specs_follow_the_config():
    names = [s.name for s in trial_specs(TrainConfig(members=3))]
    assert names == ["base", "member_0", "member_1", "member_2", "base_unregularized"]
    specs = trial_specs(TrainConfig(members=2, unregularized=0, seed=4))
    assert len({s.seed for s in specs}) == 3 and all(s.regularized for s in specs)


@pytest.mark.parametrize("learner", ["fast", "reference"])
def test_the_learner_replays_exactly_the_resets_drawn_at_rollout(ray_local, learner):
    cfg = tiny(gru_reset_prob=0.3, max_seq_len=8, learner=learner)
    algo = build_ppo_config(cfg, trial_specs(cfg)[0]).build_algo()
    try:
        episodes = algo.env_runner.sample(num_timesteps=256, random_actions=False)
        local = algo.learner_group._learner
        module = local.module["default_policy"]
        module.set_state(algo.env_runner.module.get_state())
        batch = local._learner_connector(
            rl_module=local.module,
            batch={},
            episodes=episodes,
            shared_data={},
            metrics=local.metrics,
        )["default_policy"]
        mask = batch[Columns.LOSS_MASK].bool()
        rollout_logits = batch[Columns.ACTION_DIST_INPUTS][mask]
        assert batch[GRU_RESET][mask].sum() > 20  # resets happened mid-sequence
        with torch.no_grad():
            replayed = module.forward_train(batch)[Columns.ACTION_DIST_INPUTS][mask]
            without = {k: v for k, v in batch.items() if k != GRU_RESET}
            ignored = module.forward_train(without)[Columns.ACTION_DIST_INPUTS][mask]
        torch.testing.assert_close(replayed, rollout_logits, atol=1e-5, rtol=1e-5)
        assert (ignored - rollout_logits).abs().max() > 1e-3  # the flags are what makes it agree
        if learner == "fast":  # GAE's values: the rollout's, the bootstrap steps recomputed
            reference = PPOGRUModule(
                observation_space=module.observation_space,
                action_space=module.action_space,
                model_config={**module.model_config, "learner": "reference"},
            )
            reference.set_state(module.get_state())
            real = torch.arange(8)[None, :] < batch[Columns.SEQ_LENS][:, None]
            assert (real & ~mask).any() and Columns.VF_PREDS in batch
            with torch.no_grad():
                values, truth = module.compute_values(batch), reference.compute_values(batch)
            torch.testing.assert_close(values[real], truth[real], atol=1e-5, rtol=1e-5)
        # The fast learner steps one fused Adam kernel over all parameters, the reference
        # RLlib's per-tensor Adam.
        optimizer = next(iter(local._named_optimizers.values()))
        assert bool(optimizer.defaults.get("fused")) == (learner == "fast")
        result = algo.train()
        share = result["learners"]["default_policy"]["padded_share"]
        assert 0 <= share < 1
    finally:
        algo.stop()


def test_tune_trains_trials_with_loadable_checkpoints_and_resumes(ray_local, tmp_path):
    cfg = tiny()
    checkpoints = run_training(cfg, tmp_path, progress=lambda _: None)
    assert list(checkpoints) == ["base", "member_0"]
    for path in checkpoints.values():
        out = Policy.from_checkpoint(path).step(
            make_env({}).reset(seed=0)[0][None], Policy.from_checkpoint(path).initial_state(1)
        )
        assert out.logits.shape == (1, 3)
    manifest = json.loads((tmp_path / "train" / CHECKPOINTS_FILE).read_text())
    assert set(manifest) == {"base", "member_0"}
    # relative to the experiment folder, so the study folder can move
    assert not any(Path(p).is_absolute() for p in manifest.values())
    assert read_checkpoints(tmp_path / "train") == {k: Path(v) for k, v in checkpoints.items()}
    curves = pd.read_parquet(tmp_path / "train" / CURVES_FILE)
    assert set(curves["trial"]) == {"base", "member_0"}
    assert (curves.groupby("trial")["env_steps"].max() >= cfg.env_steps).all()
    assert curves["env_steps_per_s"].gt(0).all() and curves["success_rate"].notna().all()
    assert curves["padded_share"].between(0, 1).all()  # the learner's padding, per iteration
    assert curves["torch_threads"].isin([1, 2]).all()  # idle-core threads, reported per iteration

    # A rerun restores the finished experiment instead of training again.
    messages: list[str] = []
    progress_csv = tmp_path / "train" / "base" / "progress.csv"
    before = pd.read_csv(progress_csv)
    saved = sorted(p.name for p in (tmp_path / "train" / "base").glob("checkpoint_*"))
    again = run_training(cfg, tmp_path, progress=messages.append)
    assert any("resuming" in m for m in messages)
    assert again == checkpoints
    rows = pd.read_csv(progress_csv)
    assert rows["training_iteration"].is_unique  # no iteration was trained twice
    assert len(rows) == len(before)  # and none was added
    assert sorted(p.name for p in (tmp_path / "train" / "base").glob("checkpoint_*")) == saved


def test_an_unschedulable_trial_fails_fast(ray_local, tmp_path):
    with pytest.raises(TrainingError, match="cpus_per_trial"):
        run_training(tiny(cpus_per_trial=64), tmp_path, progress=lambda _: None)
    assert not (tmp_path / "train").exists()


RESUME_SCRIPT = """
import sys
from pathlib import Path
from orchestrator.config import TrainConfig
from orchestrator.ray_session import ray_session
from orchestrator.training import run_training
cfg = TrainConfig.model_validate_json(sys.argv[2])
with ray_session(num_cpus=2):
    run_training(cfg, Path(sys.argv[1]))
"""


@pytest.mark.slow
def test_killing_the_driver_mid_training_then_rerunning_resumes(ray_local, tmp_path):
    import signal
    import subprocess
    import sys

    cfg = tiny(env_steps=2048, checkpoint_every=2)
    log = (tmp_path / "driver.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-c", RESUME_SCRIPT, str(tmp_path), cfg.model_dump_json()],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    deadline = time.time() + 240
    while not list((tmp_path / "train").glob("*/checkpoint_*")) and time.time() < deadline:
        time.sleep(1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    log.close()
    tail = (tmp_path / "driver.log").read_text()[-2000:]
    assert list((tmp_path / "train").glob("*/checkpoint_*")), (
        f"no checkpoint before the kill:\n{tail}"
    )
    checkpoints = run_training(cfg, tmp_path, progress=lambda _: None)
    assert set(checkpoints) == {"base", "member_0"}
    for name in checkpoints:
        rows = pd.read_csv(tmp_path / "train" / name / "progress.csv")
        assert rows["env_runners/num_env_steps_sampled_lifetime"].max() >= cfg.env_steps
        # resumed from a checkpoint: at most the iterations since the last one are repeated
        assert rows["training_iteration"].max() <= cfg.env_steps // 128 + 2


@pytest.mark.slow
@pytest.mark.timeout(1200)  # 60k env steps: ~4 min with bf16 units, ~6-8 without
def test_the_agent_learns_the_easy_variant(ray_local, tmp_path):
    """Lava but no ball: a short run must clearly beat the untrained network."""
    import numpy as np

    from agents.network import PPOGRUNet
    from core.rollout import LoopConfig, run_episodes
    from envs.spec import EnvSpec
    from orchestrator.cli import load_config

    # The shipped schedule (local.yaml's PPO settings: entropy 0.12 decaying to 0 over the
    # budget); with a fixed 0.03 the agent went from 0.14 to only 0.21 in 60k steps.
    shipped = load_config(Path(__file__).resolve().parents[2] / "tune_configs" / "local.yaml")
    cfg = TrainConfig(
        members=0,
        unregularized=0,
        env_steps=60_000,
        env_kwargs={"n_balls": 0},
        compute_dtype="auto",
        max_seq_len=shipped.train.max_seq_len,
        num_envs_per_env_runner=shipped.train.num_envs_per_env_runner,
        ppo=shipped.train.ppo,
        checkpoint_every=100,
    )
    trained = Policy.from_checkpoint(run_training(cfg, tmp_path, progress=lambda _: None)["base"])
    torch.manual_seed(0)
    untrained = Policy(PPOGRUNet())
    seeds = list(range(1_000_000, 1_000_200))
    no_ball = EnvSpec.of({"n_balls": 0})
    rates = [
        np.mean(run_episodes(p, None, seeds, np.inf, LoopConfig(), no_ball).episodes["success"])
        for p in (untrained, trained)
    ]
    assert rates[1] > rates[0] + 0.25, rates


def test_a_trial_takes_only_the_cpus_no_ray_task_holds(ray_local):
    import ray

    from orchestrator.callbacks import idle_threads

    @ray.remote(num_cpus=1)
    class Trial:
        def threads(self) -> int:
            return idle_threads(1)

    deadline = time.monotonic() + 30  # earlier tests' actors release their CPUs asynchronously
    while ray.available_resources().get("CPU", 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    first = Trial.remote()
    assert ray.get(first.threads.remote()) == 2  # alone on 2 CPUs: its own and the idle one
    second = Trial.remote()
    try:
        assert ray.get(second.threads.remote()) == 1  # once it answers, it holds its CPU
        assert ray.get(first.threads.remote()) == 1
    finally:
        ray.kill(second)
    ray.kill(first)
