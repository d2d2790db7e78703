"""Helpers for the estimator tests: real RLlib checkpoints, real observations, fake steps."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from agents import NetworkConfig, StepOut
from envs import HazardGridEnv
from estimators.base import StepContext

if TYPE_CHECKING:  # the epinet (and JAX) only where its tests run
    from estimators.epinet import EpinetNetworkConfig

# A small PPO-GRU so that checkpoints and rollouts are quick; the default size is used where
# the architecture matters (batched vs sequential members).
TINY_NETWORK = NetworkConfig(conv_channels=(8, 16), gru_hidden=32, head_hidden=16)


def save_checkpoint(path: Path, seed: int, network: NetworkConfig = TINY_NETWORK) -> Path:
    """A real RLlib module checkpoint of an untrained PPO-GRU module initialised from `seed`."""
    from agents.rl_module import ModuleConfig, PPOGRUModule

    env = HazardGridEnv()
    torch.manual_seed(seed)
    module = PPOGRUModule(
        observation_space=env.observation_space,
        action_space=env.action_space,
        model_config=ModuleConfig(network=network).to_model_config(),
    )
    module.save_to_path(path)
    return path


def env_observations(n_envs: int, n_steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Real observations [T, B, 5, 5, 3] under random actions, and starts [T, B] (new episode).

    Episodes are short enough here (random actions hit lava or the ball) that some restart.
    """
    rng = np.random.default_rng(seed)
    env_list = [HazardGridEnv() for _ in range(n_envs)]
    obs = np.empty((n_steps, n_envs, 5, 5, 3), dtype=np.uint8)
    starts = np.zeros((n_steps, n_envs), dtype=bool)
    current = [env.reset(seed=seed * 1000 + i)[0] for i, env in enumerate(env_list)]
    starts[0] = True
    next_seed = seed * 1000 + n_envs
    for t in range(n_steps):
        obs[t] = np.stack(current)
        for i, env in enumerate(env_list):
            o, _, term, trunc, _ = env.step(int(rng.integers(3)))
            if term or trunc:
                o, _ = env.reset(seed=next_seed)
                next_seed += 1
                if t + 1 < n_steps:
                    starts[t + 1, i] = True
            current[i] = o
    return obs, starts


def context(batch: int, t: int = 0, first_seed: int = 100) -> StepContext:
    """Step `t` of episodes `first_seed ..` for a batch of envs (intended actions 0)."""
    seeds = np.arange(first_seed, first_seed + batch, dtype=np.int64)
    return StepContext(seeds, np.full(batch, t, np.int64), np.zeros(batch, np.int64))


def fake_step_out(logits: np.ndarray, features: np.ndarray | None = None) -> StepOut:
    """A StepOut with the given float32 logits [B, A] and features (zeros [B, 32] by default)."""
    logits = np.asarray(logits, dtype=np.float32)
    b = logits.shape[0]
    if features is None:
        features = np.zeros((b, TINY_NETWORK.gru_hidden), dtype=np.float32)
    return StepOut(
        logits=logits,
        value=np.zeros(b, dtype=np.float32),
        features=np.asarray(features, dtype=np.float32),
        state=torch.zeros(b, 2, features.shape[-1]),
    )


def manifold(rng: np.random.Generator, n: int, directions: np.ndarray):
    """Features tanh(u @ A) on a low-dimensional manifold of the cube, and their latents u."""
    u = rng.normal(size=(n, directions.shape[0]))
    return np.tanh(u @ directions).astype(np.float32), u


def entropy_regression(
    rng: np.random.Generator, n: int, features: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features h [n, features] on a 3-dimensional manifold, targets y = ln 3 * sigmoid(u_0)
    (an entropy's range), and the manifold's directions, all drawn from `rng`."""
    directions = rng.normal(size=(3, features))
    h, u = manifold(rng, n, directions)
    y = (math.log(3) / (1 + np.exp(-u[:, 0]))).astype(np.float32)
    return h, y, directions


def relu(x):
    return np.maximum(x, 0.0)


def np_indexed(p: dict, name: str, x: np.ndarray, z: np.ndarray, hiddens) -> np.ndarray:
    """ENN's ProjectedMLP written plainly: MLP(concat(x, z)) . z for one index z [D]."""
    xz = np.concatenate([x, np.broadcast_to(z, (x.shape[0], z.size))], axis=1)
    w = np.concatenate([p[f"{name}/x_in"]["w"], p[f"{name}/z_in"]["w"]], axis=0)
    u = xz @ w + p[f"{name}/x_in"]["b"]
    if not hiddens:
        return u @ z
    for k in range(1, len(hiddens)):
        u = relu(u) @ p[f"{name}/linear_{k}"]["w"] + p[f"{name}/linear_{k}"]["b"]
    out = relu(u) @ p[name]["w_out"] + p[name]["b_out"]
    return out @ z


def np_forward(cfg: EpinetNetworkConfig, params, h: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Outputs [M, B] for indices z [M, D]: mean + train epinet + scale * prior, the train epinet
    reading torso(h), or h itself under `shared_input`."""
    p = {**params.train, **params.prior}
    phi = h
    for k in range(len(cfg.torso_hiddens)):
        phi = relu(phi @ p[f"torso/~/linear_{k}"]["w"] + p[f"torso/~/linear_{k}"]["b"])
    mean = (phi @ p["mean_head"]["w"] + p["mean_head"]["b"])[:, 0]
    epi_in = h if cfg.shared_input else phi
    return np.stack(
        [
            mean
            + np_indexed(p, "train_epinet", epi_in, zm, cfg.train_hiddens)
            + cfg.prior_scale * np_indexed(p, "prior_epinet", h, zm, cfg.prior_hiddens)
            for zm in z
        ]
    )
