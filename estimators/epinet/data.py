"""The epinet's training data: the frozen base policy's GRU features and action entropies.

`collect_rollout` runs the policy (actions sampled from its softmax with a seeded numpy
Generator) in `n_envs` environments stepped in lock step, one batched `Policy.step` per step,
for `n_steps` recorded steps in all. A finished environment starts its next episode, on the next
episode seed, and its GRU state goes back to the initial state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the HazardGrid ids)
from agents import Policy
from agents.policy import sample_actions
from estimators.base import EstimatorError
from estimators.epinet.config import RolloutConfig


@dataclass(frozen=True, eq=False)
class RolloutData:
    """Per recorded step (time-major over the env batch): what the policy saw and computed."""

    features: np.ndarray  # float32 [N, H]: the GRU output h_t (the epinet's input)
    entropy: np.ndarray  # float32 [N]: H(pi_t) in nats (the regression target)
    obs: np.ndarray  # uint8 [N, 5, 5, 3]
    episode_start: np.ndarray  # bool [N]: the first step of an episode (fresh GRU state)
    episode_seeds: range  # the seeds of every episode started

    def __len__(self) -> int:
        return int(self.entropy.shape[0])


def check_disjoint(config: RolloutConfig, exclude_seeds: Sequence[range]) -> None:
    """Raise if the rollout could use an episode seed from any of `exclude_seeds`."""
    used = config.max_episode_seeds()
    for other in exclude_seeds:
        if max(used.start, other.start) < min(used.stop, other.stop):
            raise EstimatorError(
                f"epinet rollout seeds {used} overlap excluded seeds {other}: "
                "training data must not share episodes with validation or test"
            )


def collect_rollout(
    policy: Policy,
    config: RolloutConfig | None = None,
    *,
    exclude_seeds: Sequence[range] = (),
) -> RolloutData:
    """Run the frozen `policy` for `config.n_steps` steps and record features and entropies."""
    config = config or RolloutConfig()
    check_disjoint(config, exclude_seeds)
    n, b = config.n_steps, config.n_envs
    rng = np.random.default_rng(config.action_seed)
    env_list = [gym.make(config.env_id).unwrapped for _ in range(b)]
    next_seed = config.first_episode_seed
    obs = np.empty((b, *policy.config.obs_shape), dtype=np.uint8)
    for i, env in enumerate(env_list):
        obs[i], _ = env.reset(seed=next_seed)
        next_seed += 1
    hidden = policy.config.gru_hidden
    features = np.empty((n, hidden), dtype=np.float32)
    entropy = np.empty(n, dtype=np.float32)
    obs_log = np.empty((n, *policy.config.obs_shape), dtype=np.uint8)
    starts = np.empty(n, dtype=bool)
    fresh = np.ones(b, dtype=bool)
    state = policy.initial_state(b)
    filled = 0
    while filled < n:
        out = policy.step(obs, state)
        take = min(b, n - filled)
        rows = slice(filled, filled + take)
        features[rows] = out.features[:take]
        entropy[rows] = out.entropy[:take]
        obs_log[rows] = obs[:take]
        starts[rows] = fresh[:take]
        filled += take
        if filled == n:
            break
        actions = sample_actions(out.probs, rng.random(out.probs.shape[0]))
        done = np.zeros(b, dtype=bool)
        for i, env in enumerate(env_list):
            o, _, terminated, truncated, _ = env.step(int(actions[i]))
            if terminated or truncated:
                o, _ = env.reset(seed=next_seed)
                next_seed += 1
                done[i] = True
            obs[i] = o
        fresh = done
        state = policy.reset_state(out.state, done)
    return RolloutData(
        features=features,
        entropy=entropy,
        obs=obs_log,
        episode_start=starts,
        episode_seeds=range(config.first_episode_seed, next_seed),
    )
