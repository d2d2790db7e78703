"""The PPO-GRU agent: its torch network, its RLlib module and a batched inference wrapper."""

from agents.network import NetworkConfig, PPOGRUNet, gru_unroll
from agents.policy import CheckpointError, Policy, StepOut, sample_actions

__all__ = [
    "CheckpointError",
    "NetworkConfig",
    "PPOGRUNet",
    "Policy",
    "StepOut",
    "gru_unroll",
    "sample_actions",
]
