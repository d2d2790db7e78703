"""Deep ensemble: eq. 3 by hand, the log-softmax variant, batched == sequential members.

The batched members are the agents' own K-member forward (`agents.MemberBatch`); its pooling is
the network's pooling matrix, so batched and sequential agree to float32 rounding.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents import MemberBatch, NetworkConfig, Policy, PPOGRUNet
from estimators import (
    EnsembleConfig,
    EnsembleEstimator,
    EstimatorError,
    StageOutputs,
    StepContext,
    build_estimator,
    ensemble_score,
    logit_variance,
)
from tests.estimators.helpers import env_observations, fake_step_out


def first_steps(b: int) -> StepContext:
    """A step context for `b` envs (the ensemble's scores do not read it)."""
    return StepContext.first_steps(np.arange(b))


def make_members(k: int, config: NetworkConfig | None = None, seed: int = 0) -> list[Policy]:
    """K untrained members, initialised from different seeds."""
    members = []
    for i in range(k):
        torch.manual_seed(seed + i)
        members.append(Policy(PPOGRUNet(config)))
    return members


def test_eq3_against_a_hand_computation():
    # Three members, two envs, three actions.
    logits = np.array(
        [
            [[1.0, 0.0, 2.0], [5.0, -1.0, 0.5]],
            [[2.0, 0.0, 4.0], [5.0, -1.0, 0.5]],
            [[3.0, 0.0, 6.0], [5.0, -1.0, 0.5]],
        ]
    )
    # Env 0: action 0 has values 1, 2, 3 (variance 2/3), action 1 is constant (0), action 2
    # has 2, 4, 6 (variance 8/3): mean over actions (2/3 + 0 + 8/3) / 3 = 10/9.
    # Env 1: every member agrees: 0.
    np.testing.assert_allclose(logit_variance(logits), [10 / 9, 0.0], rtol=1e-12, atol=0)
    assert logit_variance(logits).dtype == np.float64


def test_logprob_variant_ignores_per_member_offsets_and_matches_a_hand_computation():
    base = np.array([[0.3, -1.2, 2.0]])
    offsets = np.array([0.0, 1.0, 2.0])
    logits = base[None] + offsets[:, None, None]  # [3, 1, 3]
    # Raw logits: every action has values c + 0, 1, 2: variance 2/3.
    np.testing.assert_allclose(ensemble_score(logits, "logits"), [2 / 3], rtol=1e-12)
    np.testing.assert_allclose(ensemble_score(logits, "logprob"), [0.0], atol=1e-12)
    # Two members: uniform logits, and logits (ln 2, 0, 0), i.e. probabilities (1/2, 1/4, 1/4).
    two = np.array([[[0.0, 0.0, 0.0]], [[math.log(2.0), 0.0, 0.0]]])
    d = [math.log(0.5) - math.log(1 / 3), math.log(0.25) - math.log(1 / 3)]
    # With two members the variance (ddof 0) of (a, b) is ((a - b) / 2)^2.
    expected = ((d[0] / 2) ** 2 + 2 * (d[1] / 2) ** 2) / 3
    np.testing.assert_allclose(ensemble_score(two, "logprob"), [expected], rtol=1e-12)


def test_formula_rejects_a_single_member_and_an_unknown_space():
    with pytest.raises(ValueError, match="K >= 2"):
        logit_variance(np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match="space"):
        ensemble_score(np.zeros((2, 2, 3)), "probs")


def reference_logits(members: list[Policy], obs: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Each member's full-sequence forward with reset flags: logits [T, K, B, A]."""
    obs_bt = torch.from_numpy(obs.transpose(1, 0, 2, 3, 4))  # [B, T, ...]
    reset = torch.from_numpy(starts.T.copy())
    out = []
    for m in members:
        logits, _, _, _ = m.net(obs_bt, m.initial_state(obs.shape[1]), reset)
        out.append(logits.detach().numpy().transpose(1, 0, 2))  # [T, B, A]
    return np.stack(out, axis=1)


@pytest.mark.parametrize("config", [None, NetworkConfig(gru_hidden=64, head_hidden=32)])
def test_batched_members_equal_sequential_and_full_sequence_forwards(config):
    members = make_members(3, config)
    obs, starts = env_observations(n_envs=4, n_steps=12, seed=3)
    assert starts[1:].any(), "want at least one mid-run episode restart"
    batched = EnsembleEstimator(members, EnsembleConfig(batched=True))
    sequential = EnsembleEstimator(members, EnsembleConfig(batched=False))
    reference = reference_logits(members, obs, starts)
    for est in (batched, sequential):
        est.reset(4)
    for t in range(obs.shape[0]):
        if t > 0:
            batched.reset_envs(starts[t])
            sequential.reset_envs(starts[t])
        got_b = batched.member_logits(obs[t])
        got_s = sequential.member_logits(obs[t])
        assert got_b.shape == (3, 4, 3) and got_b.dtype == np.float32
        np.testing.assert_allclose(got_b, got_s, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got_b, reference[t], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batched.state.numpy(), sequential.state.numpy(), atol=1e-6)


def test_one_stacked_member_steps_exactly_like_policy_step():
    # K = 1 of the batched forward is the single agent's forward, bit for bit.
    (member,) = make_members(1, NetworkConfig(gru_hidden=64, head_hidden=32), seed=4)
    batch = MemberBatch([member.net])
    obs, starts = env_observations(n_envs=3, n_steps=6, seed=4)
    state, single = batch.initial_state(3), member.initial_state(3)
    for t in range(obs.shape[0]):
        state = batch.reset_state(state, starts[t])
        single = member.reset_state(single, starts[t])
        logits, state = batch.step(obs[t], state)
        out = member.step(obs[t], single)
        single = out.state
        np.testing.assert_array_equal(logits[0], out.logits)
        assert torch.equal(state[0], single)


def test_members_run_in_their_stored_dtype():
    config = NetworkConfig(gru_hidden=64, head_hidden=32, compute_dtype="bfloat16")
    members = make_members(2, config)
    obs, _ = env_observations(n_envs=3, n_steps=3, seed=5)
    batched = EnsembleEstimator(members, EnsembleConfig(batched=True))
    sequential = EnsembleEstimator(members, EnsembleConfig(batched=False))
    assert batched.batch.config.compute_dtype == "bfloat16"
    float32 = EnsembleEstimator(make_members(2, NetworkConfig(gru_hidden=64, head_hidden=32)))
    for est in (batched, sequential, float32):
        est.reset(3)
    for o in obs:
        got_b, got_s, got_f = (est.member_logits(o) for est in (batched, sequential, float32))
        assert got_b.dtype == np.float32
        np.testing.assert_allclose(got_b, got_s, atol=2e-2)  # bf16 products round per kernel
        assert not np.array_equal(got_b, got_f)  # the bf16 members really ran in bf16


def test_members_disagree_and_scores_follow_eq3():
    members = make_members(3)
    obs, _ = env_observations(n_envs=2, n_steps=3, seed=1)
    est = EnsembleEstimator(members)
    twin = EnsembleEstimator(members)
    est.reset(2)
    twin.reset(2)
    for t in range(3):
        logits = twin.member_logits(obs[t])
        scores = est.score(obs[t], fake_step_out(np.zeros((2, 3))), first_steps(2))
        assert scores.shape == (2,) and scores.dtype == np.float64
        assert (scores > 0).all()
        np.testing.assert_allclose(scores, logit_variance(logits), rtol=1e-12)


def test_reset_envs_restarts_only_the_masked_envs():
    members = make_members(2, NetworkConfig(gru_hidden=16, head_hidden=8))
    obs, _ = env_observations(n_envs=3, n_steps=4, seed=2)
    est = EnsembleEstimator(members)
    est.reset(3)
    for t in range(3):
        est.member_logits(obs[t])
    before = est.state.clone()
    est.reset_envs(np.array([False, True, False]))
    assert torch.count_nonzero(est.state[:, 1]) == 0
    assert torch.equal(est.state[:, [0, 2]], before[:, [0, 2]])
    # The restarted env now matches a fresh run that sees only its new observation.
    fresh = EnsembleEstimator(members)
    fresh.reset(1)
    np.testing.assert_allclose(
        est.member_logits(obs[3])[:, 1], fresh.member_logits(obs[3][1:2])[:, 0], atol=1e-6
    )


def test_deterministic_and_reset_restarts_the_run():
    members = make_members(3, NetworkConfig(gru_hidden=16, head_hidden=8))
    obs, _ = env_observations(n_envs=2, n_steps=5)
    a, b = EnsembleEstimator(members), EnsembleEstimator(members)
    runs = []
    for est in (a, b, a):
        est.reset(2)
        step = fake_step_out(np.zeros((2, 3)))
        runs.append(np.stack([est.score(o, step, first_steps(2)) for o in obs]))
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])


def test_bad_members_are_clear_errors():
    with pytest.raises(ValueError, match="at least 2 members"):
        EnsembleEstimator(make_members(1))
    mixed = [*make_members(1), *make_members(1, NetworkConfig(gru_hidden=16))]
    with pytest.raises(ValueError, match="member 1 has config"):
        EnsembleEstimator(mixed)
    with pytest.raises(EstimatorError, match="member_checkpoints"):
        build_estimator("ensemble", outputs=StageOutputs())


def test_built_by_name_from_real_checkpoints(member_checkpoints):
    outputs = StageOutputs(member_checkpoints=member_checkpoints)
    est = build_estimator("ensemble", {"batched": True}, outputs)
    lp = build_estimator("ensemble_logprob", None, outputs)
    assert (est.name, lp.name) == ("ensemble", "ensemble_logprob")
    loaded = [Policy.from_checkpoint(p) for p in member_checkpoints]
    for got, want in zip(est.members, loaded, strict=True):
        for (n1, p1), (n2, p2) in zip(
            got.net.state_dict().items(), want.net.state_dict().items(), strict=True
        ):
            assert n1 == n2 and torch.equal(p1, p2)
    obs, _ = env_observations(n_envs=2, n_steps=2)
    est.reset(2)
    lp.reset(2)
    twin = EnsembleEstimator(loaded)
    twin.reset(2)
    step = fake_step_out(np.zeros((2, 3)))
    for o in obs:
        logits = twin.member_logits(o)
        context = first_steps(2)
        np.testing.assert_allclose(est.score(o, step, context), logit_variance(logits), rtol=1e-5)
        np.testing.assert_allclose(
            lp.score(o, step, context), ensemble_score(logits, "logprob"), rtol=1e-5
        )
