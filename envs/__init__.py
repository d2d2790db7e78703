"""The environments, their registry by id and their oracles (needs only gymnasium, minigrid)."""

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
from envs.protocol import HilqEnv, OracleAnswer, ProtocolError, check_env_protocol
from envs.registry import (
    BUILTIN,
    DEFAULT_ENV_ID,
    EnvEntry,
    env_entry,
    environments,
    known_envs,
    load_plugins,
)

ENV_ID = DEFAULT_ENV_ID
# The built-in env ids -> their kwargs.
REGISTERED: dict[str, dict] = {e.id: dict(e.kwargs) for e in BUILTIN}

__all__ = [
    "ACTION_NAMES",
    "DEFAULT_ENV_ID",
    "DIR_TO_VEC",
    "ENV_ID",
    "FORWARD",
    "LEFT",
    "REGISTERED",
    "RIGHT",
    "TERMINATIONS",
    "EnvEntry",
    "HazardGridEnv",
    "HazardState",
    "HilqEnv",
    "OracleAnswer",
    "ProtocolError",
    "ball_successors",
    "check_env_protocol",
    "env_entry",
    "environments",
    "known_envs",
]

# The built-ins and the plugins' envs, registered with gymnasium too, so that
# `gymnasium.make(id)` finds a plugin's id after `import envs`. Last, so that a plugin module
# importing `envs` finds every name; a broken plugin raises at the next lookup, not here.
load_plugins(defer_errors=True)
