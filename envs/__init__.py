"""HazardGrid environment, its registration and its oracles (needs only gymnasium, minigrid)."""

from gymnasium.envs.registration import register, registry

from envs.hazard_grid import (
    ACTION_NAMES,
    DIR_TO_VEC,
    FORWARD,
    LEFT,
    RIGHT,
    TERMINATIONS,
    HazardGridEnv,
    HazardState,
    ball_successors,
)
from envs.protocol import HilqEnv, ProtocolError, check_env_protocol

ENV_ID = "HILQ/HazardGrid-7x7-v0"

REGISTERED: dict[str, dict] = {
    ENV_ID: {},
    "HILQ/HazardGrid-7x7-RandomDir-v0": {"random_start_dir_prob": 0.1},
    "HILQ/HazardGrid-7x7-NoBall-v0": {"n_balls": 0},
}

for _env_id, _kwargs in REGISTERED.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point="envs.hazard_grid:HazardGridEnv", kwargs=_kwargs)

__all__ = [
    "ACTION_NAMES",
    "DIR_TO_VEC",
    "ENV_ID",
    "FORWARD",
    "LEFT",
    "REGISTERED",
    "RIGHT",
    "TERMINATIONS",
    "HazardGridEnv",
    "HazardState",
    "HilqEnv",
    "ProtocolError",
    "ball_successors",
    "check_env_protocol",
]
