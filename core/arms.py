"""Arms: what one evaluated configuration is, and the names of the study's fixed arms.

An arm is (id, method, params, tau) plus the trained agent that acts. The id is the key that
rows, shard folders, Tune trials and selections are stored under; tau is a value it carries,
never a key or a file name, so two arms may share a tau and a float never has to round-trip.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from core.results import EXPERTS, NAME_RE, NO_METHOD

# The arms every study evaluates beside its methods (their ids, also their rows' `arm`).
AGENT_ALONE = "agent"
ORACLE_ALONE = "oracle"
UNREG_ALONE = "agent_unregularized"
UNREG_EPINET = "epinet_unregularized"
BASE_AGENT = "base"
UNREG_AGENT = "base_unregularized"
HUMAN_PREFIX = "human-"  # `hilq console` arms: "human-<method>" (a person is the expert)
ENSEMBLE_WITH_ACTOR = "ensemble_with_actor"  # the ensemble with the acting agent among members
HANDOVER_SEP = "+"  # `<name>+<rule>`: arm `name` under the study's hand-over rule `rule`
_REPLICATE = re.compile(r"^(?P<name>.+)\.r(?P<r>[1-9][0-9]*)$")


def replicate_arm(name: str, replicate: int) -> str:
    """The id of arm `name` in replicate r: the name itself in replicate 0, `<name>.r<r>` after
    (so a study with one replicate has the ids it always had)."""
    if replicate < 0:
        raise ValueError(f"replicate must be >= 0, got {replicate}")
    return name if replicate == 0 else f"{name}.r{replicate}"


def unregularized_agent(index: int) -> str:
    """The name of the `index`-th unregularised agent of a rotation study (`base_unregularized`
    first, as a study with one always named it; then `base_unregularized_<index>`)."""
    if index < 0:
        raise ValueError(f"index must be >= 0, got {index}")
    return UNREG_AGENT if index == 0 else f"{UNREG_AGENT}_{index}"


def split_replicate(arm_id: str) -> tuple[str, int]:
    """(name, replicate) of an arm id written by `replicate_arm`."""
    match = _REPLICATE.match(arm_id)
    return (match["name"], int(match["r"])) if match else (arm_id, 0)


@dataclass(frozen=True)
class Arm:
    """One evaluated configuration: `method` scores `agent`'s steps, the expert acts above `tau`.

    `method` None means no estimator (score 0): tau +inf is the agent alone, -inf the expert
    alone. `params` are the estimator's config (the study's `estimators.<method>` section).
    `expert` is who acts above tau: the study's oracle, or a person (`hilq console`).
    `members` names the agents whose checkpoints form an ensemble method's members (empty: the
    study's default members). `handover` is the arm's hand-over rule (`core.rollout.Handover`
    fields; empty: the loop's own).
    """

    id: str
    method: str | None = None
    agent: str = BASE_AGENT
    tau: float = math.inf
    params: Mapping[str, Any] = field(default_factory=dict, hash=False, compare=False)
    expert: str = "oracle"
    members: tuple[str, ...] = ()
    handover: Mapping[str, Any] = field(default_factory=dict, hash=False, compare=False)

    def __post_init__(self) -> None:
        if not NAME_RE.match(self.id):
            raise ValueError(f"arm id {self.id!r} must be letters, digits, _ . + - (a folder name)")
        if self.expert not in EXPERTS:
            raise ValueError(f"arm {self.id}: expert {self.expert!r} not in {EXPERTS}")
        object.__setattr__(self, "tau", float(self.tau))
        if math.isnan(self.tau):
            raise ValueError(f"arm {self.id}: tau must be a number or +-inf, not nan")
        object.__setattr__(self, "params", dict(self.params))
        object.__setattr__(self, "members", tuple(self.members))
        object.__setattr__(self, "handover", dict(self.handover))

    @property
    def method_name(self) -> str:
        """The `method` column of this arm's rows (`"none"` without an estimator)."""
        return self.method or NO_METHOD

    def at(self, arm_id: str, tau: float) -> Arm:
        """The same method, agent and params under another id and tau (a grid point)."""
        return Arm(
            arm_id, self.method, self.agent, tau, self.params, self.expert, self.members,
            self.handover,
        )  # fmt: skip


def grid_arms(template: Arm, phase: str, taus: list[float], start: int = 0) -> list[Arm]:
    """The arms of one tau grid: ids `<template>-<phase><k>`, k counting from `start`."""
    return [template.at(f"{template.id}-{phase}{start + k:02d}", t) for k, t in enumerate(taus)]
