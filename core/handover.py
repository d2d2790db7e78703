"""Who acts at each step: the hand-over state machine of one episode (paper 3.3), pure.

Each step of an episode, before the env moves: if the expert holds control and the rule says it
hands back now, the agent has it again; then a score above tau while the agent is in control is
a query (a switch of control to the expert); the expert acts while it holds control, and after
each of its steps the agent's GRU may be reset (`LoopConfig.handover_reset`) and the rule
decides whether it keeps control (`Handover`: `steps` steps, or `until_safe`). Switches
(queries) and expert steps are counted apart. No env, network or array is touched here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

# An episode lasts at most `envs.hazard_grid.MAX_STEPS` steps, so no hand-over needs more (a
# larger value is a typo or a blow-up, not a study).
MAX_HANDOVER_STEPS = 1000


class Handover(BaseModel):
    """How long the expert keeps control after a query (a switch of control).

    `steps`: the expert acts `steps` steps, then hands back (paper: 1). `until_safe`: the expert
    keeps control until, at a later step, the score has fallen to the release level
    (`tau - (1 - release_fraction) * |tau|`, i.e. `release_fraction * tau` for tau > 0), or the
    agent's intended action has matched the expert's for `agree_steps` consecutive expert steps,
    or it has acted `max_steps` steps. The agent keeps stepping (and is scored) meanwhile.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    rule: Literal["steps", "until_safe"] = Field("steps", description="steps | until_safe")
    steps: int = Field(1, ge=1, le=MAX_HANDOVER_STEPS, description="steps: expert steps per query")
    release_fraction: float = Field(
        0.5, ge=0, le=1, description="until_safe: hand back once the score is this far down"
    )
    agree_steps: int = Field(
        2,
        ge=1,
        le=MAX_HANDOVER_STEPS,
        description="until_safe: or once the agent agreed with the expert this often",
    )
    max_steps: int = Field(
        8, ge=1, le=MAX_HANDOVER_STEPS, description="until_safe: the most expert steps per query"
    )

    def release_level(self, tau: float) -> float:
        """The score at or below which `until_safe` hands control back."""
        return tau - (1.0 - self.release_fraction) * abs(tau)

    def cap(self) -> int:
        """The most steps the expert acts per query."""
        return self.steps if self.rule == "steps" else self.max_steps

    def label(self) -> str:
        """A short description for reports."""
        if self.rule == "steps":
            return f"{self.steps} step(s)"
        return (
            f"until safe (score <= {self.release_fraction:g} tau, or {self.agree_steps} "
            f"agreeing steps, at most {self.max_steps})"
        )


@dataclass(frozen=True)
class Control:
    """One episode's hand-over state between two steps (a new episode starts at `Control()`)."""

    expert: bool = False  # the expert holds control going into the next step
    held: int = 0  # the expert's steps so far in the hand-over in progress
    agreed: int = 0  # the agent's current run of intended actions that matched the expert's
    queries: int = 0  # switches of control to the expert this episode
    expert_steps: int = 0  # steps the expert acted this episode


@dataclass(frozen=True)
class Turn:
    """Who acts at one step, as the rule decided it before anyone acted."""

    queried: bool  # this step switches control to the expert (a query)
    expert: bool  # the expert acts this step (a query or a continued hand-over)
    control_step: int  # which step of the hand-over this is (1: the query's own; 0: the agent)


@dataclass(frozen=True)
class HandoverRule:
    """A hand-over rule bound to a threshold: the pure transition of `Control`, step by step."""

    handover: Handover
    tau: float
    reset_memory: bool = True  # reset the agent's GRU after each expert step (paper 4.6)

    def __post_init__(self) -> None:
        """Refuse a NaN tau (no score is above or below it)."""
        if math.isnan(self.tau):
            raise ValueError(f"tau must be a number or +-inf, got {self.tau}")

    @property
    def release(self) -> float:
        """The score at or below which `until_safe` hands back (-inf for an infinite tau)."""
        return self.handover.release_level(self.tau) if math.isfinite(self.tau) else -math.inf

    def hands_back(self, control: Control, score: float) -> bool:
        """Whether the expert, in control since an earlier step, hands back before this one."""
        if not control.expert or self.handover.rule == "steps":
            return False  # the step count alone ends `steps` (after the expert's last step)
        return score <= self.release or control.agreed >= self.handover.agree_steps

    def decide(self, control: Control, score: float) -> tuple[Control, Turn]:
        """Who acts at a step scored `score`: the state once decided, and the turn."""
        if self.hands_back(control, score):
            control = replace(control, expert=False)
        queried = score > self.tau and not control.expert
        if queried:
            control = replace(control, expert=True, held=0, agreed=0, queries=control.queries + 1)
        return control, Turn(queried, control.expert, control.held + 1 if control.expert else 0)

    def acted(self, control: Control, turn: Turn, agent_action: int, executed: int) -> Control:
        """The state after the step's action: the expert's step counted (and whether the agent
        agreed with it), and control handed back once the rule's step cap is reached."""
        if not turn.expert:
            return control
        held = control.held + 1
        return Control(
            expert=held < self.handover.cap(),
            held=held,
            agreed=control.agreed + 1 if agent_action == executed else 0,
            queries=control.queries,
            expert_steps=control.expert_steps + 1,
        )

    def resets_memory(self, turn: Turn) -> bool:
        """Whether the agent's GRU restarts after this step's action."""
        return turn.expert and self.reset_memory
