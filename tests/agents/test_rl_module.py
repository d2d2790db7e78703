"""RLlib module: batch layout, rollout-time resets reproduced in the learner, Policy equality."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns

from agents.network import NetworkConfig
from agents.policy import CheckpointError, MemberBatch, Policy
from agents.rl_module import GRU_RESET, ModuleConfig, PPOGRUModule
from envs import HazardGridEnv


def make_module(**kwargs) -> PPOGRUModule:
    env = HazardGridEnv()
    return PPOGRUModule(
        observation_space=env.observation_space,
        action_space=env.action_space,
        model_config=ModuleConfig(**kwargs).to_model_config(),
    )


def rllib_batch(module: PPOGRUModule, b: int, t: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 11, (b, t, 5, 5, 3), dtype=torch.uint8, generator=g)
    h = torch.from_numpy(module.get_initial_state()["h"]).expand(b, -1, -1).clone()
    return {Columns.OBS: obs, Columns.STATE_IN: {"h": h + 0.1 * torch.randn(h.shape, generator=g)}}


def test_module_config_round_trips_and_validates():
    cfg = ModuleConfig(gru_reset_prob=0.05, max_seq_len=8)
    assert ModuleConfig.from_model_config(cfg.to_model_config()) == cfg
    with pytest.raises(ValueError, match="gru_reset_prob"):
        ModuleConfig(gru_reset_prob=1.0)
    assert make_module().is_stateful()
    assert make_module().get_initial_state()["h"].shape == (2, 512)


def test_forward_passes_have_rllib_shapes():
    module = make_module(gru_reset_prob=0.5)
    batch = rllib_batch(module, 4, 1)
    for out in (module.forward_inference(batch), module.forward_exploration(batch)):
        assert out[Columns.ACTION_DIST_INPUTS].shape == (4, 1, 3)
        assert out[Columns.STATE_OUT]["h"].shape == (4, 2, 512)
    train = module.forward_train(rllib_batch(module, 4, 6))
    assert train[Columns.EMBEDDINGS].shape == (4, 6, 512)
    values = module.compute_values(rllib_batch(module, 4, 6), train[Columns.EMBEDDINGS])
    assert values.shape == (4, 6)
    torch.testing.assert_close(values, module.compute_values(rllib_batch(module, 4, 6)))


def test_exploration_draws_resets_at_the_configured_rate_and_applies_them():
    torch.manual_seed(0)
    module = make_module(gru_reset_prob=0.2)
    batch = rllib_batch(module, 4000, 1)
    out = module.forward_exploration(batch)
    flags = out[GRU_RESET]
    assert flags.shape == (4000, 1) and abs(flags.mean().item() - 0.2) < 0.03
    fresh = module.forward_inference({**batch, Columns.STATE_IN: {"h": torch.zeros(4000, 2, 512)}})
    carried = module.forward_inference(batch)
    hit = flags[:, 0].bool()
    logits = out[Columns.ACTION_DIST_INPUTS]
    torch.testing.assert_close(logits[hit], fresh[Columns.ACTION_DIST_INPUTS][hit])
    torch.testing.assert_close(logits[~hit], carried[Columns.ACTION_DIST_INPUTS][~hit])
    assert make_module().forward_exploration(batch)[GRU_RESET].sum() == 0  # off by default


def test_policy_from_checkpoint_matches_the_rllib_module(tmp_path):
    torch.manual_seed(3)
    module = make_module()
    module.save_to_path(tmp_path / "module")
    policy = Policy.from_checkpoint(tmp_path / "module")
    env = HazardGridEnv()
    obs, _ = env.reset(seed=0)
    state = policy.initial_state(1)
    rl_state = {"h": torch.from_numpy(module.get_initial_state()["h"])[None]}
    for action in (0, 2, 2, 1, 2):
        out = policy.step(obs[None], state)
        ref = module.forward_inference(
            {Columns.OBS: torch.from_numpy(obs)[None, None], Columns.STATE_IN: rl_state}
        )
        np.testing.assert_allclose(out.logits, ref[Columns.ACTION_DIST_INPUTS][:, 0].detach())
        state, rl_state = out.state, {"h": ref[Columns.STATE_OUT]["h"]}
        obs, *_ = env.step(action)
    assert out.features.shape == (1, 512) and out.value.shape == (1,)
    np.testing.assert_allclose(out.probs.sum(axis=1), 1.0)


def test_policy_loads_from_a_relative_path(tmp_path, monkeypatch):
    torch.manual_seed(4)
    module = make_module()
    module.save_to_path(tmp_path / "ckpt" / "module")
    monkeypatch.chdir(tmp_path)
    policy = Policy.from_checkpoint(Path("ckpt") / "module")
    for name, value in module.net.state_dict().items():
        torch.testing.assert_close(policy.net.state_dict()[name], value)


def test_loading_a_missing_or_corrupt_checkpoint_names_the_path(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        Policy.from_checkpoint(tmp_path / "nowhere")
    with pytest.raises(CheckpointError, match="no RLModule state"):
        Policy.from_checkpoint(tmp_path)
    bad = tmp_path / "bad"
    make_module().save_to_path(bad)
    (bad / "module_state.pkl").write_bytes(b"not a pickle")
    with pytest.raises(CheckpointError, match=str(bad)):
        Policy.from_checkpoint(bad)


def test_policy_rejects_wrong_shapes_and_resets_rows():
    policy = Policy(make_module().net)
    state = policy.initial_state(3) + 1.0
    with pytest.raises(ValueError, match="obs must have shape"):
        policy.step(np.zeros((2, 5, 5, 3), np.uint8), state)
    reset = policy.reset_state(state, np.array([True, False, True]))
    assert reset[0].abs().sum() == 0 and reset[2].abs().sum() == 0 and (reset[1] == 1).all()


def test_auto_dtype_is_resolved_once_and_saved_with_the_checkpoint(tmp_path, monkeypatch):
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    # The training machine has bf16 units: "auto" resolves to bfloat16 there.
    monkeypatch.setattr("agents.network.cpu_has_bf16", lambda: True)
    small = NetworkConfig(conv_channels=(8, 16), gru_hidden=32, head_hidden=16)
    model_config = ModuleConfig(network=small).to_model_config() | {"compute_dtype": "auto"}
    env = HazardGridEnv()
    spec = RLModuleSpec(
        module_class=PPOGRUModule,
        observation_space=env.observation_space,
        action_space=env.action_space,
        model_config=model_config,
    )
    # The learner's layout: a MultiRLModule whose sub-module checkpoints itself.
    multi = MultiRLModuleSpec(rl_module_specs={"default_policy": spec}).build()
    module = multi["default_policy"]
    assert module.net.config.compute_dtype == "bfloat16"
    assert module.model_config["compute_dtype"] == "bfloat16"
    assert model_config["compute_dtype"] == "auto"  # the caller's dict is left alone
    multi.save_to_path(tmp_path / "rl_module")
    stored = tmp_path / "rl_module" / "default_policy"
    with (stored / "class_and_ctor_args.pkl").open("rb") as f:
        ctor_kwargs = pickle.load(f)["ctor_args_and_kwargs"][1]
    assert ctor_kwargs["model_config"]["compute_dtype"] == "bfloat16"
    # Loaded where "auto" would mean float32: the stored dtype wins, nothing is re-resolved.
    monkeypatch.setattr("agents.network.cpu_has_bf16", lambda: False)
    policy = Policy.from_checkpoint(tmp_path / "rl_module")
    assert policy.config.compute_dtype == "bfloat16"
    assert MemberBatch.from_checkpoints([stored, stored]).config.compute_dtype == "bfloat16"
    obs = np.zeros((2, 5, 5, 3), np.uint8)
    ref = module.forward_inference(
        {
            Columns.OBS: torch.from_numpy(obs)[:, None],
            Columns.STATE_IN: {"h": torch.zeros(2, 2, 32)},
        }
    )
    np.testing.assert_array_equal(
        policy.step(obs, policy.initial_state(2)).logits,
        ref[Columns.ACTION_DIST_INPUTS][:, 0].detach().numpy(),
    )


def learner_batch(module: PPOGRUModule, seed: int = 1) -> tuple[dict, torch.Tensor]:
    """A padded train batch as RLlib's learner connector lays it out, and its real-step mask."""
    b, t = 6, 8
    batch = rllib_batch(module, b, t, seed)
    lens = torch.tensor([8, 3, 8, 5, 1, 6])
    real = torch.arange(t)[None, :] < lens[:, None]
    g = torch.Generator().manual_seed(seed)
    batch[Columns.SEQ_LENS] = lens
    batch[GRU_RESET] = (torch.rand(b, t, generator=g) < 0.2).float() * real
    # AddOneTsToEpisodesAndTruncate: a fragment's last (bootstrap) step is outside the loss.
    mask = real.clone()
    mask[1, 2] = mask[3, 4] = mask[4, 0] = False
    batch[Columns.LOSS_MASK] = mask
    return batch, real


def test_the_fast_learner_trains_on_what_the_reference_one_computes():
    fast = make_module(max_seq_len=8)
    reference = make_module(max_seq_len=8, learner="reference")
    reference.set_state(fast.get_state())
    batch, real = learner_batch(fast)
    out_fast, out_ref = fast.forward_train(batch), reference.forward_train(batch)
    for column in (Columns.ACTION_DIST_INPUTS, Columns.EMBEDDINGS):
        torch.testing.assert_close(out_fast[column][real], out_ref[column][real])
        assert not out_fast[column][~real].any()
    with pytest.raises(ValueError, match="learner"):
        ModuleConfig(learner="compiled")


def test_the_fast_learner_takes_rollout_values_and_computes_only_bootstrap_steps():
    fast = make_module(max_seq_len=8)
    reference = make_module(max_seq_len=8, learner="reference")
    reference.set_state(fast.get_state())
    batch, real = learner_batch(fast)
    with torch.no_grad():
        truth = reference.compute_values(batch)
    bootstrap = real & ~batch[Columns.LOSS_MASK]
    rollout = truth.clone()
    rollout[bootstrap] = 1e6  # RLlib repeats the last step's outputs there: never read
    rollout[0, 0] += 5.0  # a rollout value is taken as it is, not recomputed
    with torch.no_grad():
        values = fast.compute_values({**batch, Columns.VF_PREDS: rollout})
        recomputed = fast.compute_values(batch)  # no rollout values: every real step runs
    expected = truth.clone()
    expected[0, 0] += 5.0
    torch.testing.assert_close(values[real], expected[real])
    torch.testing.assert_close(recomputed[real], truth[real])
    assert not values[~real].any() and not recomputed[~real].any()
    # Rollouts hand their values to the fast learner only.
    explore = rllib_batch(fast, 3, 1)
    assert Columns.VF_PREDS in fast.forward_exploration(explore)
    assert Columns.VF_PREDS not in reference.forward_exploration(explore)
