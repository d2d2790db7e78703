"""The PPO-GRU agent: its network (one agent or K members), its RLlib module, inference."""

from agents.network import (
    NetParams,
    NetworkConfig,
    PPOGRUNet,
    forward_actor,
    forward_members,
    gru_unroll,
    stack_members,
)
from agents.policy import CheckpointError, MemberBatch, Policy, StepOut, sample_actions

__all__ = [
    "CheckpointError",
    "MemberBatch",
    "NetParams",
    "NetworkConfig",
    "PPOGRUNet",
    "Policy",
    "StepOut",
    "forward_actor",
    "forward_members",
    "gru_unroll",
    "sample_actions",
    "stack_members",
]
