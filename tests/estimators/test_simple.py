"""The random and entropy methods."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import (
    EntropyEstimator,
    RandomConfig,
    RandomEstimator,
    StepContext,
    per_step_uniforms,
)
from tests.estimators.helpers import context, fake_step_out

OBS = np.zeros((4, 5, 5, 3), dtype=np.uint8)
STEP = fake_step_out(np.zeros((4, 3)))


def run(est, n_steps: int, batch: int = 4) -> np.ndarray:
    est.reset(batch)
    obs, step = OBS[:batch], fake_step_out(np.zeros((batch, 3)))
    return np.stack([est.score(obs, step, context(batch, t)) for t in range(n_steps)])


def test_random_scores_are_uniform_floats_in_the_unit_interval():
    scores = run(RandomEstimator(RandomConfig(seed=1)), 2500)
    assert scores.shape == (2500, 4) and scores.dtype == np.float64
    assert scores.min() >= 0.0 and scores.max() < 1.0
    # 10,000 uniform draws: mean 0.5 +- 0.003 (1 sd), each decile about 10%.
    assert abs(scores.mean() - 0.5) < 0.015
    counts = np.histogram(scores, bins=10, range=(0, 1))[0]
    assert counts.min() > 850 and counts.max() < 1150


def test_random_is_deterministic_per_seed_and_per_episode_step():
    a = run(RandomEstimator(RandomConfig(seed=3)), 5)
    b = run(RandomEstimator(RandomConfig(seed=3)), 5)
    c = run(RandomEstimator(RandomConfig(seed=4)), 5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # A score is a function of (seed, episode seed, t) alone: any batch, any order, any shard.
    est = RandomEstimator(RandomConfig(seed=3))
    est.reset(1)
    one = StepContext(np.array([102]), np.array([4]), np.array([0]))
    assert est.score(OBS[:1], fake_step_out(np.zeros((1, 3))), one)[0] == a[4, 2]
    alone = [per_step_uniforms(3, context(1, t, first_seed=101)) for t in range(5)]
    np.testing.assert_array_equal(a[:, 1], np.concatenate(alone))
    # Neighbouring episodes and steps are not correlated.
    seeds, steps = np.repeat(np.arange(100), 100), np.tile(np.arange(100), 100)
    many = per_step_uniforms(0, StepContext(seeds, steps, np.zeros(10_000, np.int64)))
    assert abs(np.corrcoef(many[:-1], many[1:])[0, 1]) < 0.05
    assert (
        abs(
            np.corrcoef(many.reshape(100, 100)[:-1].ravel(), many.reshape(100, 100)[1:].ravel())[
                0, 1
            ]
        )
        < 0.05
    )


def test_random_config_rejects_bad_seeds():
    with pytest.raises(ValueError, match="seed"):
        RandomConfig(seed=-1)
    with pytest.raises(ValueError, match="seed"):
        RandomConfig.from_dict({"seed": 1.5})


def test_entropy_matches_a_hand_computation():
    logits = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [1.0, 2.0, 3.0], [-50.0, 0.0, 50.0]])
    est = EntropyEstimator()
    est.reset(4)
    got = est.score(OBS, fake_step_out(logits), context(4))
    expected = []
    for row in logits:
        m = max(row)
        weights = [math.exp(v - m) for v in row]
        total = sum(weights)
        expected.append(-sum(w / total * math.log(w / total) for w in weights))
    assert got.dtype == np.float64 and got.shape == (4,)
    # Uniform: ln 3; near-deterministic rows: near 0.
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-12)
    assert got[0] == pytest.approx(math.log(3), rel=1e-6)
    assert got[3] < 1e-20


def test_entropy_is_deterministic():
    est = EntropyEstimator()
    est.reset(4)
    step = fake_step_out(np.random.default_rng(0).normal(size=(4, 3)))
    np.testing.assert_array_equal(
        est.score(OBS, step, context(4)), est.score(OBS, step, context(4))
    )
