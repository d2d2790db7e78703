"""Inference wrappers: K members stepped as one forward equal K single-agent Policy steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from agents.network import NetworkConfig
from agents.policy import MemberBatch, Policy
from agents.rl_module import ModuleConfig, PPOGRUModule
from envs import HazardGridEnv

SMALL = NetworkConfig(conv_channels=(8, 16), gru_hidden=32, head_hidden=16)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> list[Path]:
    """Three saved (untrained) small modules from different seeds."""
    root = tmp_path_factory.mktemp("members")
    env = HazardGridEnv()
    paths = []
    for k in range(3):
        torch.manual_seed(10 + k)
        module = PPOGRUModule(
            observation_space=env.observation_space,
            action_space=env.action_space,
            model_config=ModuleConfig(network=SMALL).to_model_config(),
        )
        paths.append(Path(module.save_to_path(root / f"member_{k}")))
    return paths


def observations(b: int, t: int, seed: int = 0) -> np.ndarray:
    """Random uint8 observations [T, B, 5, 5, 3] in MiniGrid's code range."""
    return np.random.default_rng(seed).integers(0, 11, (t, b, 5, 5, 3), dtype=np.uint8)


def test_members_step_like_each_policy(checkpoints):
    batch = MemberBatch.from_checkpoints(checkpoints)
    policies = [Policy.from_checkpoint(p) for p in checkpoints]
    assert batch.members == 3 and batch.config == SMALL
    state = batch.initial_state(4)
    states = [p.initial_state(4) for p in policies]
    assert state.shape == (3, 4, 2, 32) and not state.any()
    for obs in observations(4, 5):
        logits, state = batch.step(obs, state)
        outs = [p.step(obs, s) for p, s in zip(policies, states, strict=True)]
        states = [o.state for o in outs]
        assert logits.shape == (3, 4, 3) and logits.dtype == np.float32
        np.testing.assert_allclose(logits, np.stack([o.logits for o in outs]), atol=1e-6)
        torch.testing.assert_close(state, torch.stack(states), atol=1e-6, rtol=1e-5)


def test_one_member_steps_bit_for_bit_like_its_policy(checkpoints):
    batch = MemberBatch.from_checkpoints(checkpoints[:1])
    policy = Policy.from_checkpoint(checkpoints[0])
    state, single = batch.initial_state(3), policy.initial_state(3)
    for obs in observations(3, 4, seed=1):
        logits, state = batch.step(obs, state)
        out = policy.step(obs, single)
        single = out.state
        np.testing.assert_array_equal(logits[0], out.logits)
        assert torch.equal(state[0], single)


def test_reset_state_zeroes_the_masked_envs_of_every_member(checkpoints):
    batch = MemberBatch.from_checkpoints(checkpoints[:2])
    state = batch.initial_state(3) + 1.0
    reset = batch.reset_state(state, np.array([False, True, False]))
    assert not reset[:, 1].any() and (reset[:, [0, 2]] == 1).all() and (state == 1).all()
    with pytest.raises(ValueError, match="does not match batch"):
        batch.reset_state(state, np.array([True, False]))


def test_member_batch_rejects_wrong_shapes(checkpoints):
    batch = MemberBatch.from_checkpoints(checkpoints[:2])
    with pytest.raises(ValueError, match="obs must have shape"):
        batch.step(np.zeros((2, 5, 5, 3), np.uint8), batch.initial_state(3))
    with pytest.raises(ValueError, match="state must have shape"):
        batch.step(np.zeros((3, 5, 5, 3), np.uint8), torch.zeros(3, 3, 2, 32))
