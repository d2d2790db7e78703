"""Methods by name, the Estimator protocol, configs from dicts, and clear input errors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agents import Policy
from core.atomic import atomic_write
from estimators import (
    ArtifactError,
    EnsembleConfig,
    Estimator,
    EstimatorError,
    RandomConfig,
    StageOutputs,
    UnknownMethodError,
    build_estimator,
    known_methods,
    make_config,
)
from estimators.epinet import EpinetNetworkConfig, encode_params, initial_params
from estimators.help_value import HELP_TARGETS
from estimators.risk import RiskNetworkConfig, encode_risk_params
from estimators.risk import initial_params as initial_risk_params
from tests.estimators.helpers import TINY_NETWORK, context, env_observations, fake_step_out

ALL = (
    "ensemble",
    "ensemble_logprob",
    "entropy",
    "epinet",
    "epinet_mean",
    "epinet_ref",
    "help_value",
    "random",
    "risk",
    "risk_epinet",
    "risk_hazard",
)
RISK = ("risk", "risk_epinet")


@pytest.fixture(scope="module")
def outputs(member_checkpoints, tmp_path_factory) -> StageOutputs:
    """Every artefact: member checkpoints and (untrained) epinet and risk files for 32-d
    features."""
    root = tmp_path_factory.mktemp("params")
    path, risk_path = root / "epinet.npz", root / "risk.npz"
    params = initial_params(EpinetNetworkConfig(feature_dim=TINY_NETWORK.gru_hidden))
    atomic_write(path, encode_params(params))
    risk = initial_risk_params(RiskNetworkConfig(feature_dim=TINY_NETWORK.gru_hidden))
    atomic_write(risk_path, encode_risk_params(risk))
    help_path = root / "help.npz"
    network = RiskNetworkConfig(feature_dim=TINY_NETWORK.gru_hidden, targets=HELP_TARGETS)
    atomic_write(help_path, encode_risk_params(initial_risk_params(network)))
    return StageOutputs(
        member_checkpoints=member_checkpoints,
        params={"help": help_path},
        epinet_params=path,
        epinet_ref_params=path,
        risk_params=risk_path,
    )


def test_the_methods_are_registered():
    assert known_methods() == ALL


def test_an_unknown_name_lists_the_known_ones():
    with pytest.raises(UnknownMethodError) as info:
        build_estimator("mc_dropout")
    message = str(info.value)
    assert "'mc_dropout'" in message
    for name in ALL:
        assert name in message


@pytest.mark.parametrize("name", ALL)
def test_every_method_builds_by_name_and_scores_a_real_rollout(name, outputs, base_checkpoint):
    est = build_estimator(name, None, outputs)
    assert isinstance(est, Estimator)
    assert est.name == name
    policy = Policy.from_checkpoint(base_checkpoint)
    obs, starts = env_observations(n_envs=3, n_steps=4)
    est.reset(3)
    state = policy.initial_state(3)
    for t in range(obs.shape[0]):
        state = policy.reset_state(state, starts[t])
        est.reset_envs(starts[t])
        out = policy.step(obs[t], state)
        scores = est.score(obs[t], out, context(3, t))
        assert scores.shape == (3,) and scores.dtype == np.float64
        assert np.isfinite(scores).all()
        # help_value: an expected change in success, P(rescue) - P(harm), may be negative
        assert (scores >= (-1 if name == "help_value" else 0)).all()
        state = out.state


def test_configs_come_from_dicts_with_strict_keys_and_types():
    assert make_config("random", {"seed": 5}) == RandomConfig(seed=5)
    assert make_config("ensemble", None) == EnsembleConfig()
    cfg = make_config("epinet", {"n_index_samples": 4})
    assert cfg.n_index_samples == 4 and cfg.index_bank_size == 1024
    with pytest.raises(EstimatorError, match=r"RandomConfig: sede: Extra inputs"):
        make_config("random", {"sede": 1})
    with pytest.raises(EstimatorError, match="batched: Input should be a valid boolean"):
        make_config("ensemble", {"batched": "yes"})
    with pytest.raises(EstimatorError, match="n_index_samples: Input should be greater than"):
        make_config("epinet", {"n_index_samples": 1})
    with pytest.raises(EstimatorError, match="must be a RandomConfig or a mapping"):
        make_config("random", EnsembleConfig())
    assert RandomConfig.from_dict(RandomConfig(seed=2).to_dict()) == RandomConfig(seed=2)


def test_missing_artefacts_name_the_field():
    with pytest.raises(ArtifactError, match="member_checkpoints"):
        build_estimator("ensemble_logprob")
    with pytest.raises(ArtifactError, match="epinet_params"):
        build_estimator("epinet", outputs=StageOutputs(member_checkpoints=("a", "b")))
    for name in RISK:
        with pytest.raises(ArtifactError, match="risk_params"):
            build_estimator(name, outputs=StageOutputs(epinet_params="e.npz"))


def test_help_value_refuses_a_risk_file_and_risk_a_help_file(outputs):
    risk_file, help_file = outputs.risk_params, outputs.param_file("help")
    with pytest.raises(ArtifactError, match="help fit's file"):
        build_estimator("help_value", outputs=StageOutputs(params={"help": risk_file}))
    with pytest.raises(ArtifactError, match="not 'not_optimal'"):
        build_estimator("risk", outputs=StageOutputs(risk_params=help_file))


@pytest.mark.parametrize("name", ALL)
def test_shape_and_dtype_errors_are_clear(name, outputs):
    est = build_estimator(name, None, outputs)
    obs = np.zeros((2, 5, 5, 3), dtype=np.uint8)
    step = fake_step_out(np.zeros((2, 3)))
    ctx = context(2)
    with pytest.raises(EstimatorError, match=r"call reset\(batch_size\)"):
        est.score(obs, step, ctx)
    for bad in (0, -1, True, 2.0):
        with pytest.raises(EstimatorError, match="int >= 1"):
            est.reset(bad)
    est.reset(2)
    cases = [
        (obs.astype(np.float32), step, "obs must be uint8"),
        (obs.tolist(), step, "obs must be a numpy array"),
        (obs[:1], step, r"obs must have shape \(2, (5, 5|view, view), 3\)"),
        (obs[..., :2], step, r"obs must have shape \(2, (5, 5|view, view), 3\)"),
        (obs, "logits", "step_out must be an agents.StepOut"),
        (obs, fake_step_out(np.zeros((3, 3))), r"step_out.logits must have shape \(2, ...\)"),
        (obs, replace(step, features=np.zeros((2, 32))), "features must be a float32"),
        (obs, replace(step, logits=np.zeros((2, 3), np.float16)), "logits must be a float32"),
    ]
    if name in ("epinet", *RISK):
        cases.append((obs, fake_step_out(np.zeros((2, 3)), np.zeros((2, 8))), r"\(2, 32\)"))
    for bad_obs, bad_step, message in cases:
        with pytest.raises(EstimatorError, match=message):
            est.score(bad_obs, bad_step, ctx)
    with pytest.raises(EstimatorError, match="context must be a StepContext"):
        est.score(obs, step, None)
    with pytest.raises(EstimatorError, match=r"context.t must be int64 \[2\]"):
        est.score(obs, step, replace(ctx, t=np.zeros(2, np.int32)))
    with pytest.raises(EstimatorError, match="numpy bool array"):
        est.reset_envs(np.array([1, 0]))
    with pytest.raises(EstimatorError, match=r"shape \(2,\)"):
        est.reset_envs(np.array([True, False, True]))
    assert est.score(obs, step, ctx).shape == (2,)
