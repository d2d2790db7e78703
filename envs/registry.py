"""Environments by id, so that a study config can name one: `train: {env: HILQ/..., ...}`.

Each environment is declared once, as an `EnvEntry`: its id, its constructor and registered
kwargs, its oracle (the expert the loop asks), and, where one is feasible, its exact success
ceiling. The built-in ones are declared below; other installed packages add theirs through the
`hilq.envs` entry point group (an entry point names an `EnvEntry` or a sequence of them),
loaded by `import envs` in every process, Ray workers included (`envs.plugins`: a broken entry
point does not break the import; the next lookup raises `EnvPluginError` naming it, once, and
it is left out). Every entry is also registered with gymnasium under its id, so
`gymnasium.make(id)` builds it after `import envs`. A plugin module that looks an env up while
it is imported sees the built-ins and the entries registered before it.

An entry whose env breaks the protocol (`envs.protocol`) fails the commands that build it
(`EnvSpec.check_protocol` names its entry point and what it lacks), not the others: the
registry itself reads nothing of it but its declaration, and `all_terminations` leaves it out
with a one-line warning.

Constructors and oracles may be given as `"module:attribute"` strings (as gymnasium's entry
points are): they are imported on first use, so that the registry stays cheap to import.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from gymnasium.envs.registration import register as gym_register
from gymnasium.envs.registration import registry as gym_registry

from envs.plugins import EntryPointGroup
from envs.protocol import HilqEnv, Oracle, ProtocolError

ENTRY_POINT_GROUP = "hilq.envs"
DEFAULT_ENV_ID = "HILQ/HazardGrid-7x7-v0"


class UnknownEnvError(ValueError):
    """An env id that no built-in or plugin declares (the message lists the known ones)."""


class EnvPluginError(RuntimeError):
    """A `hilq.envs` entry point that fails to load or declares something other than entries."""


@dataclass(frozen=True)
class EnvEntry:
    """An environment, declared once: what the registry, the loop and the report derive from it."""

    id: str
    env: str | Callable[..., HilqEnv]  # the constructor (or "module:attribute")
    oracle: str | Oracle  # query(env, kind, *, horizon) -> OracleAnswer (or "module:attribute")
    kwargs: Mapping[str, Any] = field(default_factory=dict)  # this id's constructor kwargs
    # exact_success_rate(**kwargs) -> the best success rate any policy reaches (or None)
    exact_success: str | Callable[..., float | None] | None = None
    summary: str = ""
    # exact_feasible(**kwargs) -> whether the "optimal" oracle can solve these kwargs
    # (None: always)
    exact_feasible: str | Callable[..., bool] | None = None
    oracle_name: str = "oracle"  # what the report calls the expert, e.g. "A* oracle"

    def constructor(self) -> Callable[..., HilqEnv]:
        """The env's constructor (`ProtocolError` where its "module:attribute" fails to load,
        naming the entry point of a plugin's env)."""
        return self._part("env", self.env)

    def make(self, **overrides: Any) -> HilqEnv:
        """A new env of this id, `overrides` applied over its registered kwargs."""
        return self.constructor()(**{**dict(self.kwargs), **overrides})

    def expert(self) -> Oracle:
        """The oracle's query function (`ProtocolError` where it fails to load)."""
        return self._part("oracle", self.oracle)

    def _part(self, what: str, ref: Any) -> Any:
        """`ref` loaded; a "module:attribute" that fails to import is the env's fault."""
        try:
            return _load(ref)
        except (ImportError, AttributeError) as err:
            raise ProtocolError(
                f"{describe(self.id)}: its {what} {ref!r} fails to load: {err}"
            ) from err

    def feasible(self, **overrides: Any) -> bool:
        """Whether the "optimal" oracle solves the env of these kwargs (its tables fit)."""
        if self.exact_feasible is None:
            return True
        return bool(_load(self.exact_feasible)(**{**dict(self.kwargs), **overrides}))

    def exact_success_rate(self, **overrides: Any) -> float | None:
        """The exact success ceiling for these kwargs, or None where no exact solver exists."""
        if self.exact_success is None:
            return None
        return _load(self.exact_success)(**{**dict(self.kwargs), **overrides})


_HAZARD_GRID = "envs.hazard_grid:HazardGridEnv"
_HAZARD_ORACLE = "envs.oracle:query"
_HAZARD_EXACT = "envs.oracle:exact_success_rate"
_HAZARD_FEASIBLE = "envs.oracle:exact_feasible"
_DYNAMIC = "envs.dynamic_obstacles"
_ASTAR = "A* oracle"  # HazardGrid's and Dynamic-Obstacles' expert: A* with the balls forecast
BUILTIN: tuple[EnvEntry, ...] = (
    EnvEntry(
        DEFAULT_ENV_ID, _HAZARD_GRID, _HAZARD_ORACLE, {}, _HAZARD_EXACT, "the paper's room",
        _HAZARD_FEASIBLE, _ASTAR,
    ),
    EnvEntry(
        "HILQ/HazardGrid-7x7-RandomDir-v0", _HAZARD_GRID, _HAZARD_ORACLE,
        {"random_start_dir_prob": 0.1}, _HAZARD_EXACT,
        "random start direction in 10% of episodes (the paper's training regularisation)",
        _HAZARD_FEASIBLE, _ASTAR,
    ),
    EnvEntry(
        "HILQ/HazardGrid-7x7-NoBall-v0", _HAZARD_GRID, _HAZARD_ORACLE, {"n_balls": 0},
        _HAZARD_EXACT, "lava only, an easier variant for learning checks", _HAZARD_FEASIBLE,
        _ASTAR,
    ),
    *(
        EnvEntry(
            f"HILQ/MiniGrid-LavaGapS{size}-v0", "envs.lavagap:LavaGapEnv", "envs.lavagap:query",
            {"size": size}, "envs.lavagap:exact_success_rate",
            f"stock MiniGrid LavaGapS{size}: a lava wall with one gap (static; exact oracle)",
            oracle_name="shortest-path oracle",
        )
        for size in (5, 6, 7)
    ),
    *(
        EnvEntry(
            f"HILQ/MiniGrid-Dynamic-Obstacles-{name}-v0", f"{_DYNAMIC}:DynamicObstaclesEnv",
            f"{_DYNAMIC}:query", kwargs, f"{_DYNAMIC}:exact_success_rate",
            f"stock MiniGrid Dynamic-Obstacles-{name}: balls that move at random (A* forecast)",
            f"{_DYNAMIC}:exact_feasible", _ASTAR,
        )
        for name, kwargs in (
            ("5x5", {"size": 5, "n_obstacles": 2}),
            ("Random-5x5", {"size": 5, "n_obstacles": 2, "agent_start_pos": None}),
            ("6x6", {"size": 6, "n_obstacles": 3}),
            ("8x8", {"size": 8, "n_obstacles": 4}),
        )
    ),
)  # fmt: skip

REGISTRY: dict[str, EnvEntry] = {}
ORIGINS: dict[str, str] = {}  # a plugin env's id -> "<distribution> (<entry point>)"
_PLUGINS = EntryPointGroup(ENTRY_POINT_GROUP, EnvEntry, EnvPluginError)
_lock = _PLUGINS.lock  # one re-entrant lock for the registry and its plugins
_log = logging.getLogger(__name__)


def _load(ref: Any) -> Any:
    """`ref` itself, or the attribute a `"module:attribute"` string names."""
    if not isinstance(ref, str):
        return ref
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


def register(entry: EnvEntry) -> EnvEntry:
    """Add an environment (and register it with gymnasium); an id already taken raises."""
    with _lock:
        if entry.id in REGISTRY:
            raise ValueError(f"environment {entry.id!r} is already registered")
        REGISTRY[entry.id] = entry
        if entry.id not in gym_registry:
            gym_register(id=entry.id, entry_point=entry.env, kwargs=dict(entry.kwargs))
    return entry


def register_builtins() -> None:
    """Register the built-in environments (with gymnasium too)."""
    with _lock:
        for entry in BUILTIN:
            if entry.id not in REGISTRY:
                register(entry)


def _add_plugin(entry: EnvEntry, origin: str) -> None:
    """Register one entry of a `hilq.envs` entry point."""
    if entry.id in REGISTRY:
        raise EnvPluginError(f"declares {entry.id!r}, an id already taken")
    register(entry)
    ORIGINS[entry.id] = origin


def load_plugins(*, defer_errors: bool = False) -> None:
    """Register the built-ins and the entries of the `hilq.envs` entry points (once per
    process; `import envs` calls it with `defer_errors`, so that a broken plugin fails the
    next lookup, not the import). See `envs.plugins` for what a failure or a re-entrant
    lookup does."""
    with _lock:
        register_builtins()
        _PLUGINS.load(_add_plugin, defer_errors=defer_errors)


def environments() -> dict[str, EnvEntry]:
    """Every environment (built-in and from plugins) by id."""
    load_plugins()
    return REGISTRY


def known_envs() -> tuple[str, ...]:
    """The registered ids, sorted."""
    return tuple(sorted(environments()))


def env_entry(env_id: str) -> EnvEntry:
    """The entry of `env_id`, or `UnknownEnvError` listing the known ids."""
    try:
        return environments()[env_id]
    except (KeyError, TypeError):
        known = ", ".join(known_envs())
        loading = " (the hilq.envs plugins are still loading)" if _PLUGINS.loading else ""
        raise UnknownEnvError(f"unknown environment {env_id!r}{loading}; known: {known}") from None


def describe(env_id: str) -> str:
    """`env_id`, and for a plugin's env the entry point that declares it (for messages)."""
    origin = ORIGINS.get(env_id)
    if origin is None:
        return env_id
    return f"{env_id} (from the {ENTRY_POINT_GROUP} entry point of {origin})"


def terminations_of(entry: EnvEntry) -> tuple[str, ...]:
    """The terminations `entry`'s env declares: its class's, else (a factory, or terminations
    set per instance) those of one env built from it. Raises what building or reading raises."""
    names = getattr(entry.constructor(), "terminations", None)
    if not isinstance(names, tuple | list | set | frozenset):  # none, or a property
        names = entry.make().terminations
    names = tuple(names)
    if not all(isinstance(n, str) for n in names):
        raise TypeError(f"terminations must be strings, got {names!r}")
    return names


def all_terminations() -> tuple[str, ...]:
    """Every termination any registered env declares, sorted (what a results row may hold).

    An env whose terminations cannot be read (it breaks the protocol) is left out, with a
    one-line warning naming its entry point: it fails the commands that use it, not these."""
    with _lock:
        if _TERMINATIONS:
            return _TERMINATIONS[0]
        names = set()
        for env_id, entry in environments().items():
            try:
                names.update(terminations_of(entry))
            except ProtocolError as err:  # its message names the env
                _log.warning("hilq: warning: %s; left out of the known terminations", err)
            except Exception as err:
                _log.warning(
                    "hilq: warning: %s is left out of the known terminations: %s",
                    describe(env_id),
                    _lacks(err),
                )
        known = tuple(sorted(names))
        if not _PLUGINS.loading:  # a lookup while plugins load sees part of them: not cached
            _TERMINATIONS.append(known)
        return known


def _lacks(err: Exception) -> str:
    """An env's failure, in one line."""
    return f"{type(err).__name__}: {err}".splitlines()[0]


_TERMINATIONS: list[tuple[str, ...]] = []  # the cached `all_terminations` (one entry)
