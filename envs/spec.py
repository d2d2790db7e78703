"""The one description every env of a study is built from: its registered id and kwargs."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from envs import checks
from envs.protocol import HilqEnv, Oracle, ProtocolError, check_env_protocol
from envs.registry import DEFAULT_ENV_ID, EnvEntry, describe, env_entry


@dataclass(frozen=True)
class EnvSpec:
    """An env id and its kwargs, hashable and JSON-able: training, evaluation and data share it.

    `kwargs` are applied over the id's registered kwargs. A spec without an id is the paper's
    HazardGrid (every study written before environments were registered by id).
    """

    kwargs: tuple[tuple[str, Any], ...] = ()
    env_id: str = DEFAULT_ENV_ID

    @classmethod
    def of(
        cls, kwargs: Mapping[str, Any] | None = None, *, env_id: str = DEFAULT_ENV_ID,
        **overrides: Any,
    ) -> EnvSpec:  # fmt: skip
        """A spec from a kwargs mapping (e.g. a study's `train.env_kwargs`) plus overrides."""
        merged = {**dict(kwargs or {}), **overrides}
        return cls(tuple(sorted((k, _frozen(v)) for k, v in merged.items())), env_id)

    @property
    def entry(self) -> EnvEntry:
        """The registry's declaration of this env (`UnknownEnvError` for an unknown id)."""
        return env_entry(self.env_id)

    def to_dict(self) -> dict[str, Any]:
        """The kwargs as a plain dict (the id's registered kwargs not included)."""
        return dict(self.kwargs)

    def make(self) -> HilqEnv:
        """A new env (unwrapped: the loop and the oracles read its full state)."""
        return self.entry.make(**self.to_dict())

    def asked(self) -> dict[str, Any]:
        """The kwargs the constructor is called with: the id's registered ones, then these."""
        return {**dict(self.entry.kwargs), **self.to_dict()}

    def make_checked(self) -> HilqEnv:
        """A new env, or `EnvKwargsError` where the built env does not keep the kwargs asked of
        it (a value it clamped or replaced): each kwarg whose attribute of the same name holds
        another value is named. The constructor's own refusals propagate."""
        asked = self.asked()
        env = self.entry.make(**self.to_dict())
        wrong = checks.not_honoured(env, asked)
        if wrong:
            raise checks.EnvKwargsError(
                f"the env built does not keep its kwargs ({'; '.join(wrong)}): it changed "
                "them, so it would not be the env the config names"
            )
        return env

    def settings(self) -> dict[str, Any]:
        """What the built env holds of every constructor kwarg (its defaults included): two
        specs with the same constructor and settings build the same env, however spelt."""
        constructor = self.entry.constructor()
        defaults = {
            name: p.default
            for name, p in inspect.signature(constructor).parameters.items()
            if p.default is not inspect.Parameter.empty
        }
        return checks.settings_of(self.make(), {**defaults, **self.asked()})

    def same_env(self, other: EnvSpec) -> bool:
        """Whether `other` builds the env this spec builds (the same constructor and settings:
        a spec that spells out the defaults, or another id of the same kwargs, is the same)."""
        if self == other:
            return True
        same_class = self.entry.constructor() is other.entry.constructor()
        return same_class and self.settings() == other.settings()

    def check_protocol(self, env: HilqEnv | None = None) -> None:
        """Raise `ProtocolError` unless this spec's env keeps HILQ's env protocol
        (`check_env_protocol` on `env`, one built from this spec, or a new one), naming the env
        and, for a plugin's, its entry point. The verdict is kept per spec and process, so a
        config validated again, or naming the spec twice, stays fast."""
        try:
            verdict = _PROTOCOL_VERDICTS.get(self, False)
        except TypeError:  # a kwarg value that is no hashable (a mapping): not kept
            verdict = False
        if verdict is False:
            verdict, env = None, self.make() if env is None else env
            try:
                check_env_protocol(env)
            except ProtocolError as err:
                verdict = str(err)
            except Exception as err:  # a plugin's env that fails while it is checked
                verdict = f"checking it raised {type(err).__name__}: {err}"
            try:
                _PROTOCOL_VERDICTS[self] = verdict
            except TypeError:
                pass
        if verdict is not None:
            raise ProtocolError(f"{describe(self.env_id)} breaks the env protocol: {verdict}")

    def oracle(self) -> Oracle:
        """The env's expert: `query(env, kind, *, horizon) -> OracleAnswer`."""
        return self.entry.expert()

    def describe(self) -> dict[str, Any]:
        """What fit files record of the env: its kwargs, and its id unless it is the default."""
        data = self.to_dict()
        return data if self.env_id == DEFAULT_ENV_ID else {"env_id": self.env_id, **data}


_PROTOCOL_VERDICTS: dict[EnvSpec, str | None] = {}  # spec -> None (keeps it) or the problem


def _frozen(value: Any) -> Any:
    """Lists (from YAML) as tuples, so that the spec stays hashable."""
    return tuple(_frozen(v) for v in value) if isinstance(value, list | tuple) else value
