"""Study configuration: validated data (pydantic, extra="forbid"), checked before Ray starts.

`StudyConfig` composes each component's own config, defined beside the component: the rollout
loop's (`core.rollout.LoopConfig`, extended here by the evaluate stage), the epinet stage's
(`estimators.epinet.EpinetStageConfig`) and each estimator's (its registry entry); the train
stage's settings are this module's.
"""

from __future__ import annotations

import math
import re
import reprlib
import traceback
from pathlib import Path
from typing import Annotated, Any, Literal

from gymnasium import spaces
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)

from agents.network import NetworkConfig
from core.arms import (
    AGENT_ALONE,
    ENSEMBLE_WITH_ACTOR,
    ORACLE_ALONE,
    UNREG_ALONE,
    UNREG_EPINET,
)
from core.fits import fit_specs, fits_of
from core.results import CONDITION_NAME, RESERVED_CONDITION_NAMES, TRAINING_CONDITION
from core.rollout import Handover, LoopConfig
from core.sequential import look_schedule
from envs.protocol import HilqEnv, ProtocolError
from envs.registry import DEFAULT_ENV_ID, env_entry
from envs.spec import EnvSpec
from estimators import EstimatorError, known_methods, make_config, method_spec

# Strict: a YAML `true` is no 1 and "5" no 5 (ints still pass as floats); floats are finite, so
# config.json (json.dumps) never holds the non-standard `Infinity` or `NaN`.
_STRICT = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

MAX_EPISODES = 10_000_000
MAX_ENV_STEPS = 1_000_000_000
MAX_DATA_STEPS = 2_000_000  # stage 2 holds its rollout data in memory: ~2 KiB a step, 4 GiB
MAX_MEMBERS = 100
MAX_TAUS = 1000
MAX_BOOTSTRAP = 100_000
# Episode seeds stay below 2**31. The hard limit is int64 (gymnasium's reset(seed=...) takes any
# int >= 0; the loop's arrays and the Parquet datasets hold seeds as int64); below 2**31 they also
# suit int32 readers and numpy's legacy seeding (< 2**32), with room for two billion episodes.
SEED_LIMIT = 2**31
# Trial seeds are train.seed * 1000 + k, k <= 999 (`training.trial_specs`), and RLlib seeds
# numpy's global generator, which takes seeds below 2**32 only.
MAX_TRAIN_SEED = (2**32 - 1000) // 1000
MAX_ENV_KWARGS_VALUES = 1000  # a few scalars and cells; more is a mistake or a YAML alias bomb
MAX_ENV_KWARGS_DEPTH = 8

# Test seeds that HILQ's methods, rules and configs were developed on (looked at before choosing
# what to run): [1_000_000, 1_005_000) was the test range of every study up to commit 1d71012.
# A confirmatory test range must not overlap them; a range becomes development once a choice is
# made after seeing its results (add it here and move confirmation to a new range).
DEVELOPMENT_TEST_RANGES: tuple[tuple[int, int], ...] = ((1_000_000, 1_005_000),)
CONFIRMATORY_TEST_START = 3_000_000  # first used at the commit that added `seeds.test_role`

HANDOVER_NAME = re.compile(r"^[a-z0-9_]{1,24}$")  # arm ids `<method>+<name>`
MAX_CONDITIONS = 16  # each one is another full test evaluation of every arm
REPLICATE_LIKE = re.compile(r"^r[0-9]+$")  # reads like the `.r<k>` of a replicate's arm ids
MAX_ACTORS = 512  # evaluation actors: each loads every model (more than a cluster's CPUs queue)
MAX_SHARD_EPISODES = 10_000  # one shard's rows are held in memory (about 20 steps each)
MAX_TRIALS = 300  # trained agents in one Tune run (the paper trains 7)
MAX_GRID_ARMS = 50_000  # threshold arms in one study (replicates x tuned names x taus)
# bootstrap resamples x episodes of one arm: the report's count matrix (8 bytes an entry)
MAX_BOOTSTRAP_CELLS = 2**26

# Arm names every study may hold: a hand-over rule must not be named like one of them.
RESERVED_ARM_NAMES = frozenset(
    {AGENT_ALONE, ORACLE_ALONE, UNREG_ALONE, UNREG_EPINET, ENSEMBLE_WITH_ACTOR, "random"}
)

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother = 3, 60, 60
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8


def short_text(text: str, limit: int = 200) -> str:
    """`text` cut to at most `limit` characters (error messages stay readable and small)."""
    if len(text) <= limit:
        return text
    more = f"... ({len(text):_} chars)"
    return text[: max(limit - len(more), 0)] + more


def error_lines(err: Any, prefix: str, limit: int) -> list[str]:
    """A pydantic ValidationError as at most `limit` lines `<prefix><field>: <reason>` (field
    paths and reasons cut: keys come from the file, other modules' validators quote values)."""
    errors = err.errors(include_url=False, include_input=False)
    lines = []
    for e in errors[:limit]:
        where = ".".join(short_text(str(p), 60) for p in e["loc"]) or "(top level)"
        lines.append(f"{prefix}{where}: {short_text(e['msg'], 500)}")
    if len(errors) > limit:
        lines.append(f"{prefix}... and {len(errors) - limit} more problems")
    return lines


def short_repr(value: Any, limit: int = 200) -> str:
    """A repr of `value` for an error message, cut without expanding it (YAML aliases share
    parts, so a small file can hold a value whose full repr takes gigabytes)."""
    return short_text(_REPR.repr(value), limit)


def _at_most(limit: int, why: str) -> AfterValidator:
    """An upper bound whose error says why it exists (pydantic's `le` message would not)."""

    def check(value: int) -> int:
        if value > limit:
            raise ValueError(f"must be at most {limit:_}: {why}")
        return value

    return AfterValidator(check)


Episodes = Annotated[int, _at_most(MAX_EPISODES, "the paper runs 1000 episodes per method")]
EpisodeSeed = Annotated[
    int, _at_most(SEED_LIMIT - 1, "episode seeds stay below 2**31 (int32-safe everywhere)")
]
# The grid checks its own taus (one message for inf or nan, not one per union member).
Tau = Annotated[float, Field(allow_inf_nan=True)]


class _Strict(BaseModel):
    """Base for every config section: unknown keys are errors, values are immutable."""

    model_config = _STRICT


class PPOSettings(_Strict):
    """RLlib PPO hyperparameters (new API stack) shared by every trained agent."""

    lr: float = Field(3e-4, gt=0, description="initial learning rate")
    lr_final: float = Field(
        1e-4, ge=0, description="learning rate reached linearly at the end of training"
    )
    entropy_coeff: float = Field(
        0.12,
        ge=0,
        description="initial entropy bonus coefficient (benchmarks/sweeps/learning.yaml)",
    )
    entropy_coeff_final: float = Field(
        0.0, ge=0, description="entropy coefficient reached linearly at the end of training"
    )
    num_epochs: int = Field(4, ge=1, description="SGD passes over each train batch")
    train_batch_size: int = Field(2048, ge=64, description="env steps per training iteration")
    minibatch_size: int = Field(512, ge=16, description="env steps per SGD minibatch")
    gamma: float = Field(0.99, gt=0, le=1, description="discount factor (the paper's 0.99)")
    lambda_: float = Field(0.95, ge=0, le=1, description="GAE lambda")
    clip_param: float = Field(0.2, gt=0, description="PPO surrogate clip")
    vf_clip_param: float = Field(10.0, gt=0, description="value-loss clip")
    vf_loss_coeff: float = Field(0.5, ge=0, description="value-loss weight")
    use_kl_loss: bool = Field(False, description="add RLlib's adaptive KL penalty")
    grad_clip: float | None = Field(0.5, gt=0, description="global gradient-norm clip")

    @model_validator(mode="after")
    def _minibatch_fits(self) -> PPOSettings:
        if self.minibatch_size > self.train_batch_size:
            raise ValueError("minibatch_size must not exceed train_batch_size")
        return self


class TrainConfig(_Strict):
    """The train stage: the base agent, K ensemble members and the unregularised ablation."""

    members: Annotated[
        int, _at_most(MAX_MEMBERS, "each member is a whole training run (the paper trains 5)")
    ] = Field(5, ge=0, description="deep-ensemble members K (the paper's 5)")
    env_steps: Annotated[
        int, _at_most(MAX_ENV_STEPS, "the paper trains each agent for 300_000 steps")
    ] = Field(300_000, ge=1, description="env steps per trained agent")
    seed: Annotated[
        int,
        _at_most(
            MAX_TRAIN_SEED,
            "trial seeds are seed * 1000 + k (k up to 999) and RLlib takes seeds below 2**32",
        ),
    ] = Field(0, ge=0, description="base seed; trial seeds are seed * 1000 + k, below 2**32")
    unregularized: Annotated[
        int, _at_most(MAX_MEMBERS, "each unregularised agent is a whole training run")
    ] = Field(
        1,
        ge=0,
        description=(
            "unregularised agents for the paper's Table 2 ablation: by rotation, replicate r < n "
            "acts with its own (n <= replicates.count); independent replicates train one each "
            "when n is 1 (0: none)"
        ),
    )
    gru_reset_prob: float = Field(
        0.05, ge=0, lt=1, description="share of rollout steps with a GRU reset (regularised)"
    )
    random_start_dir_prob: float = Field(
        0.1, ge=0, le=1, description="share of episodes with a random start direction"
    )
    max_seq_len: int = Field(8, ge=1, description="BPTT chunk length in the learner")
    learner: Literal["fast", "reference"] = Field(
        "fast",
        description=(
            "learner implementation: fast (real steps only, hand-written GRU backward, fused "
            "Adam) or reference (RLlib's padded chunks, autograd, per-tensor Adam)"
        ),
    )
    num_envs_per_env_runner: int = Field(32, ge=1, description="vectorised envs per runner")
    num_env_runners: int = Field(0, ge=0, description="remote env runners per trial (0: local)")
    cpus_per_trial: float = Field(1.0, gt=0, description="CPUs Tune reserves per trial")
    idle_cpu_threads: bool = Field(
        True,
        description=(
            "on a one-node cluster a trial also runs torch threads on the CPUs no Ray task "
            "holds (the lone last trial of a run)"
        ),
    )
    checkpoint_every: int = Field(10, ge=1, description="checkpoint every N iterations")
    keep_checkpoints: int = Field(2, ge=1, description="checkpoints kept per trial (newest)")
    max_failures: int = Field(1, ge=0, description="Tune retries of a crashed trial")
    compute_dtype: str = Field(
        "float32",
        pattern="^(float32|bfloat16|auto)$",
        description="matmul precision of CNN and GRU (auto: bf16 only on CPUs with bf16 units)",
    )
    env: str = Field(
        DEFAULT_ENV_ID,
        max_length=200,
        validate_default=True,  # the lookup loads the env plugins: a broken one fails here
        description="the environment's registered id (`hilq envs` lists them; plugins add more)",
    )
    env_kwargs: dict[str, Any] = Field(
        default_factory=dict,
        validate_default=True,  # the env of an id alone is built and checked too
        description="constructor kwargs over the env id's own (e.g. n_balls: 0)",
    )
    ppo: PPOSettings = Field(default_factory=PPOSettings, description="PPO hyperparameters")

    @model_validator(mode="before")
    @classmethod
    def _legacy_unregularized(cls, data: Any) -> Any:
        """Studies saved before `unregularized` counted agents said `train_unregularized`."""
        if isinstance(data, dict) and "train_unregularized" in data:
            data = dict(data)
            flag = data.pop("train_unregularized")
            if "unregularized" in data:
                raise ValueError("set unregularized (a count), not also train_unregularized")
            if not isinstance(flag, bool):
                raise ValueError("train_unregularized must be true or false")
            data["unregularized"] = int(flag)
        return data

    @field_validator("env")
    @classmethod
    def _env_known(cls, value: str) -> str:
        env_entry(value)  # UnknownEnvError (a ValueError) lists the known ids
        return value

    @field_validator("env_kwargs")
    @classmethod
    def _env_kwargs_build(cls, value: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        if "random_start_dir_prob" in value:
            raise ValueError("set random_start_dir_prob as train.random_start_dir_prob")
        _check_plain_values(value)  # before EnvSpec copies (expands) every nested list
        env_id = info.data.get("env")
        if env_id is None:  # the id failed its own check
            return value
        spec = EnvSpec.of(value, env_id=env_id)
        checked_env(spec, f"{env_id} with {short_repr(value)}")
        return value


class _SeedRangesBase(_Strict):
    """Disjoint episode-seed ranges, fixed by the config (validation and test never overlap);
    each fit's field (`epinet_data`, `risk_data`, ...) comes from its declaration."""

    validation: EpisodeSeed = Field(500_000, ge=0, description="first seed of validation episodes")
    test: EpisodeSeed = Field(
        CONFIRMATORY_TEST_START, ge=0, description="first seed of test episodes"
    )
    test_role: Literal["confirmatory", "development"] = Field(
        "confirmatory",
        description=(
            "confirmatory: no method, rule or config was chosen after seeing these test seeds "
            "(refused where they overlap a range HILQ was developed on); development: they may "
            "have been (the report says so)"
        ),
    )


def _fit_seed_fields() -> dict[str, Any]:
    """One `seeds.<field>` per fit seed field (fits may share one), from the declarations."""
    fields: dict[str, Any] = {}
    for fit in fit_specs().values():
        users = [f.name for f in fit_specs().values() if f.seeds == fit.seeds]
        description = f"first seed of the rollouts of the {' and '.join(users)} fit"
        fields.setdefault(
            fit.seeds, (EpisodeSeed, Field(fit.first_seed, ge=0, description=description))
        )
    return fields


SeedRanges = create_model(
    "SeedRanges", __base__=_SeedRangesBase, __module__=__name__, **_fit_seed_fields()
)


class ThresholdStage(_Strict):
    """The thresholds stage: a Tune grid over tau per method on validation episodes."""

    episodes: Episodes = Field(300, ge=1, description="validation episodes per (method, tau)")
    grids: dict[str, list[Tau] | Literal["auto"]] = Field(
        default_factory=dict,
        description="tau grid per method, or auto: from a pilot's scores (random is calibrated)",
    )
    rule: str = Field(
        "paper",
        pattern="^(paper|lcb|success|budget|cost)$",
        description="paper: best accuracy in the band; lcb: best lower 95% bound of it; "
        "success: best validation success in the band; budget: the tau whose queries per "
        "episode match target_queries; cost: the best net return at cost_alpha (no band)",
    )
    query_band: tuple[float, float] = Field(
        (0.2, 0.4),
        description="allowed queries per episode (paper 3.3): the band of paper, lcb and success, "
        "auto grids and the report's payoff goals",
    )
    target_queries: float = Field(0.3, gt=0, description="budget rule: target queries per episode")
    cost_alpha: float = Field(
        0.5,
        ge=0,
        le=1,
        description="cost rule: an expert step costs cost_alpha x the expert's own return per "
        "step (YRC-Bench's alpha)",
    )
    random_matches: str = Field(
        "epinet", description="random gets the query rate of this method's chosen tau"
    )

    @field_validator("grids")
    @classmethod
    def _grids_are_finite(
        cls, grids: dict[str, list[float] | Literal["auto"]]
    ) -> dict[str, list[float] | Literal["auto"]]:
        for method, taus in grids.items():
            if taus == "auto":
                continue
            name = short_repr(method, 80)
            if not taus:
                raise ValueError(f"the tau grid of {name} is empty")
            if len(taus) > MAX_TAUS:
                raise ValueError(
                    f"the tau grid of {name} has {len(taus)} taus, at most {MAX_TAUS} (each one "
                    "is a Tune trial over thresholds.episodes)"
                )
            if any(not math.isfinite(t) for t in taus):
                raise ValueError(f"the tau grid of {name} has a non-finite value")
            if len(set(taus)) != len(taus):
                raise ValueError(f"the tau grid of {name} repeats a value")
        return grids

    @field_validator("query_band", mode="before")
    @classmethod
    def _band_from_list(cls, band: Any) -> Any:
        """YAML and config.json give a list; strict mode takes only a tuple for a tuple."""
        return tuple(band) if isinstance(band, list) else band

    @field_validator("query_band")
    @classmethod
    def _band_ordered(cls, band: tuple[float, float]) -> tuple[float, float]:
        if not 0 <= band[0] < band[1]:
            raise ValueError("query_band must be (low, high) with 0 <= low < high")
        return band


class UntilDecided(_Strict):
    """Sequential replicates: start with `start`, then add `step` at a time (new training
    trials, stages 2-6 for the new replicates only) until every claim is decided, `max` is
    reached or the agents' training time passes `max_agent_hours`. Every look spends part of
    the family's error (`core.sequential`: alpha spending with Holm over the claims)."""

    start: int = Field(3, ge=2, description="replicates of the first round")
    step: int = Field(2, ge=1, description="replicates added per round")
    max: int = Field(12, ge=2, le=MAX_MEMBERS, description="the most replicates (the last look)")
    max_agent_hours: float | None = Field(
        None, gt=0, description="stop adding rounds once the agents' training took this long"
    )
    spending: Literal["obrien_fleming", "pocock"] = Field(
        "obrien_fleming", description="the alpha-spending function over the looks"
    )

    @model_validator(mode="after")
    def _ordered(self) -> UntilDecided:
        if self.max < self.start:
            raise ValueError(f"until_decided: max={self.max} is below start={self.start}")
        return self

    def looks(self) -> tuple[int, ...]:
        """The replicates at each planned look: start, start + step, ..., max."""
        return look_schedule(self.start, self.step, self.max)


class ReplicateConfig(_Strict):
    """Replicates: the study's question answered R times, each with its own acting agent.

    `rotation`: the regularised agents the train stage trains (base, member_0..K-1: N = K + 1
    independent PPO-GRU runs) take turns; replicate r acts with agent r and its ensemble is the
    other N - 1, so R <= N replicates cost no extra training. `independent`: replicate r trains
    its own base, members (and unregularised agent), exactly as a study with train.seed + r.
    With `until_decided`, `count` is the first round's (`start`); by rotation a later
    replicate r >= N acts with a newly trained regularised agent (`member_<r-1>`) and its
    ensemble is the K agents trained just before it (fixed once chosen, so no earlier
    replicate changes when the pool grows).
    """

    count: int = Field(1, ge=1, le=MAX_MEMBERS, description="replicates R (1: one acting agent)")
    mode: str = Field(
        "rotation",
        pattern="^(rotation|independent)$",
        description="rotation: agents take turns; independent: fresh training per replicate",
    )
    ensemble_with_actor: bool = Field(
        False,
        description="also run `ensemble_with_actor`: the ensemble with the acting agent in it",
    )
    until_decided: UntilDecided | None = Field(
        None, description="add replicates in rounds until the claims are decided (sequential)"
    )

    @model_validator(mode="before")
    @classmethod
    def _count_from_start(cls, data: Any) -> Any:
        """With `until_decided`, `count` defaults to its `start` (and must equal it)."""
        if isinstance(data, dict) and isinstance(data.get("until_decided"), dict):
            start = data["until_decided"].get("start", UntilDecided.model_fields["start"].default)
            data = {"count": start, **data}
        return data

    @model_validator(mode="after")
    def _start_is_count(self) -> ReplicateConfig:
        if self.until_decided is not None and self.count != self.until_decided.start:
            raise ValueError(
                f"replicates.count={self.count} with until_decided: the first round has "
                f"until_decided.start={self.until_decided.start} replicates (drop count)"
            )
        return self

    @property
    def most(self) -> int:
        """The most replicates the study can have (`max` when sequential)."""
        return self.until_decided.max if self.until_decided else self.count


def _names_match(names: list[str], pattern: re.Pattern[str], what: str) -> None:
    """Names that become parts of arm ids or split folders: 1-24 of [a-z0-9_]."""
    bad = [n for n in names if not pattern.match(n)]
    if bad:
        raise ValueError(
            f"{what} names {short_repr(bad)} must be 1-24 lower-case letters, digits or _"
        )


class ShiftCondition(_Strict):
    """A test condition: the test episodes in another env than training's (a shift)."""

    env: str | None = Field(
        None,
        max_length=200,
        description="another registered env id (its own kwargs, then env_kwargs; default: "
        "train.env, with train.env_kwargs under env_kwargs)",
    )
    env_kwargs: dict[str, Any] = Field(
        default_factory=dict, description="constructor kwargs of the condition (e.g. n_balls: 2)"
    )

    @field_validator("env")
    @classmethod
    def _env_known(cls, value: str | None) -> str | None:
        if value is not None:
            env_entry(value)  # UnknownEnvError (a ValueError) lists the known ids
        return value

    @field_validator("env_kwargs")
    @classmethod
    def _plain(cls, value: dict[str, Any]) -> dict[str, Any]:
        if "random_start_dir_prob" in value:
            raise ValueError("random_start_dir_prob is training's regularisation, not a shift")
        _check_plain_values(value)
        return value

    def spec(self, train: TrainConfig) -> EnvSpec:
        """The condition's env: its own id and kwargs, or training's with these over them."""
        if self.env is not None:
            return EnvSpec.of(self.env_kwargs, env_id=self.env)
        return EnvSpec.of({**train.env_kwargs, **self.env_kwargs}, env_id=train.env)


class EvaluationStage(LoopConfig):
    """The evaluate stage: the rollout loop's settings (shared with thresholds) and sharding."""

    model_config = _STRICT  # LoopConfig's own fields too: strict, finite

    episodes: Episodes = Field(1000, ge=1, description="test episodes per method (paper: 1000)")
    shard_episodes: Annotated[
        int, _at_most(MAX_SHARD_EPISODES, "a shard's rows are held in memory while it runs")
    ] = Field(100, ge=1, description="episodes per result shard")
    num_actors: Annotated[
        int, _at_most(MAX_ACTORS, "each actor loads every model; more than the CPUs just wait")
    ] = Field(2, ge=1, description="Ray evaluation actors")
    handovers: dict[str, Handover] = Field(
        default_factory=dict,
        description="more hand-over rules by name: each method also runs as `<method>+<name>`",
    )
    handover_methods: list[str] | None = Field(
        None, description="the methods run under `handovers` (default: every tuned one)"
    )
    share_prefixes: bool = Field(
        True,
        description="play the agent alone once per seed and only each arm's suffix after its "
        "first query (the rows are identical; false: every arm's whole episodes)",
    )
    conditions: dict[str, ShiftCondition] = Field(
        default_factory=dict,
        description="test conditions by name (not train, validation, test or console): every "
        "test arm also runs on the test seeds in each condition's env (split `test@<name>`), "
        "with the taus chosen on training's",
    )

    @field_validator("handovers")
    @classmethod
    def _handover_names(cls, rules: dict[str, Handover]) -> dict[str, Handover]:
        _names_match(list(rules), HANDOVER_NAME, "hand-over")
        clash = [n for n in rules if n in known_methods() or n in RESERVED_ARM_NAMES]
        if clash:
            raise ValueError(
                f"hand-over names {short_repr(clash)} are method or arm names: an arm "
                "`<method>+<rule>` must not read as another method"
            )
        like = [n for n in rules if REPLICATE_LIKE.match(n)]
        if like:
            raise ValueError(
                f"hand-over names {short_repr(like)} read like a replicate suffix (r<k>)"
            )
        return rules

    @field_validator("conditions")
    @classmethod
    def _condition_names(cls, conditions: dict[str, ShiftCondition]) -> dict[str, ShiftCondition]:
        _names_match(list(conditions), CONDITION_NAME, "condition")
        reserved = sorted(set(conditions) & RESERVED_CONDITION_NAMES)
        if reserved:
            raise ValueError(
                f"condition names {reserved} are reserved: the reports show training's own env "
                f"as `{TRAINING_CONDITION}` beside the conditions, and "
                f"{sorted(RESERVED_CONDITION_NAMES - {TRAINING_CONDITION})} name splits; "
                "name the shift by what it changes (e.g. more_lava)"
            )
        if len(conditions) > MAX_CONDITIONS:
            raise ValueError(f"{len(conditions)} conditions, at most {MAX_CONDITIONS}")
        # By name: `hilq report` reads the saved config.json (keys sorted) and must give the
        # report `hilq run` wrote, whatever order the YAML listed them in.
        return dict(sorted(conditions.items()))

    @field_validator("handover_methods")
    @classmethod
    def _handover_methods_listed_once(cls, methods: list[str] | None) -> list[str] | None:
        if methods is not None and not methods:
            raise ValueError("handover_methods is empty: leave it out for every tuned method")
        if methods is not None and len(set(methods)) != len(methods):
            raise ValueError("handover_methods lists a method twice")
        return methods

    def loop(self) -> LoopConfig:
        """The rollout loop's own settings."""
        fields = {k: getattr(self, k) for k in LoopConfig.model_fields}
        return LoopConfig(**fields)


class HindsightStage(_Strict):
    """The hindsight stage: each acting agent's test episodes replayed from every step with the
    expert in control (the ceiling of asking, `core.ceiling`)."""

    episodes: int = Field(
        0,
        ge=0,
        description="test episodes per acting agent replayed from every step with help (0: off; "
        "at most evaluation.episodes: they are the agent-alone arm's first ones)",
    )


# The keys of the paper's claims that `core.claims.paper_claims` tests (the `key` column
# of claims.parquet; `report.equivalence.claims` names claims by them), in the table's order.
CLAIM_KEYS: tuple[str, ...] = (
    *(
        f"{metric}_{a}_{b}"
        for metric in ("accuracy", "avoidance")
        for a, b in (("epinet", "ensemble"), ("ensemble", "random"), ("epinet", "random"))
    ),
    "success_highest",
    "success_over_alone",
    "table2_unregularised_hurt",
    "table2_regularised_not_hurt",
)


# An equivalence margin, a fraction: a metric's and a named claim's alike.
Margin = Annotated[float, Field(gt=0, le=1)]


class EquivalenceMargins(_Strict):
    """Each claim's equivalence margin m, as a fraction (0.01 = 1 point): a claim whose
    directional test leaves it inconclusive reads **equivalent** when two one-sided tests put
    its effect inside (-m, +m) (the 90% interval inside the margins, Holm over the claims).
    A claim's margin is its metric's, unless `claims` names the claim."""

    success_rate: Margin = Field(0.01, description="margin of the success claims (0.01: 1 point)")
    querying_accuracy: Margin = Field(
        0.05, description="margin of the querying-accuracy claims (0.05: 5 points)"
    )
    terminal_avoidance: Margin = Field(
        0.01, description="margin of the terminal-state avoidance claims (1 point)"
    )
    claims: dict[str, Margin] = Field(
        default_factory=dict,
        description="per-claim margins by claim key (the `key` column of claims.parquet, e.g. "
        "success_over_alone: 0.02), over their metric's",
    )

    @field_validator("claims")
    @classmethod
    def _claim_keys_known(cls, claims: dict[str, float]) -> dict[str, float]:
        unknown = [k for k in claims if k not in CLAIM_KEYS]
        if unknown:
            raise ValueError(
                f"unknown claim keys {short_repr(unknown)}; the claims are {list(CLAIM_KEYS)}"
            )
        return dict(sorted(claims.items()))

    def margin(self, key: str, metric: str) -> float:
        """The equivalence margin of claim `key` about `metric`."""
        if key in self.claims:
            return self.claims[key]
        return float(getattr(self, metric))


class ReportStage(_Strict):
    """The report stage."""

    bootstrap: Annotated[
        int,
        _at_most(MAX_BOOTSTRAP, "the bootstrap holds a resamples x episodes matrix (paper: 2000)"),
    ] = Field(2000, ge=0, description="bootstrap resamples for 95% CIs")
    seed: Annotated[int, _at_most(SEED_LIMIT - 1, "seeds stay below 2**31")] = Field(
        0, ge=0, description="bootstrap seed"
    )
    equivalence: EquivalenceMargins = Field(
        default_factory=EquivalenceMargins,
        description="the claims' equivalence margins (the fourth verdict, `equivalent`)",
    )


class _StudyConfigBase(_Strict):
    """One whole study: train -> fit -> thresholds -> evaluate -> report (each fit's section,
    `epinet`, `epinet_ref`, `risk` and those of plugins, comes from its declaration)."""

    study: str = Field(
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
        max_length=64,  # it names the study's folder and fills a column of every result row
        description="study name (a folder name: letters, digits, _ . -; at most 64)",
    )
    storage: str = Field("results", description="folder (or shared path) holding studies")
    num_cpus: int | None = Field(None, ge=1, description="CPUs of the local Ray (default: all)")
    methods: list[str] = Field(
        default_factory=lambda: ["random", "ensemble", "epinet", "entropy"],
        description="estimators compared (`hilq methods` lists the installed ones)",
    )
    seeds: SeedRanges = Field(default_factory=SeedRanges, description="episode seed ranges")
    train: TrainConfig = Field(default_factory=TrainConfig, description="the train stage")
    thresholds: ThresholdStage = Field(
        default_factory=ThresholdStage, description="the thresholds stage"
    )
    evaluation: EvaluationStage = Field(
        default_factory=EvaluationStage, description="the evaluate stage"
    )
    hindsight: HindsightStage = Field(
        default_factory=HindsightStage, description="the hindsight stage (the ceiling of asking)"
    )
    report: ReportStage = Field(default_factory=ReportStage, description="the report stage")
    replicates: ReplicateConfig = Field(
        default_factory=ReplicateConfig, description="replicates of the whole comparison"
    )
    estimators: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="per-method estimator configs (e.g. epinet: {...})"
    )

    @field_validator("methods")
    @classmethod
    def _methods_known(cls, methods: list[str]) -> list[str]:
        if not methods:
            raise ValueError("methods is empty")
        unknown = [m for m in methods if m not in known_methods()]
        if unknown:
            raise ValueError(
                f"unknown methods {short_repr(unknown)}; known: {list(known_methods())}"
            )
        if len(set(methods)) != len(methods):
            raise ValueError("methods lists a method twice")
        return methods

    def fit_config(self, fit: str) -> Any:
        """The config section of fit `fit`."""
        return getattr(self, fit)

    @model_validator(mode="after")
    def _consistent(self) -> _StudyConfigBase:
        """The checks across sections, in the order a reader fixes them (the first fails)."""
        self._fits_bounded()
        self._methods_consistent()
        self._replicates_consistent()
        self._evaluation_consistent()
        self._sizes_bounded()
        for name in self.evaluation.conditions:
            self._check_condition(name)
        self._seeds_consistent()
        return self

    def _tuned(self) -> list[str]:
        """The methods with a tuned threshold: every one but random."""
        return [m for m in self.methods if m != "random"]

    def _fits_bounded(self) -> None:
        """Each fit's rollout data fits in memory."""
        for fit in fit_specs():
            if self.fit_config(fit).data_steps > MAX_DATA_STEPS:
                raise ValueError(
                    f"{fit}.data_steps must be at most {MAX_DATA_STEPS:_}: the rollout data is "
                    "held in memory, about 2 KiB a step, 4 GiB at the bound (the paper uses "
                    "50_000)"
                )

    def _methods_consistent(self) -> None:
        """Every tuned method has a grid, random matches one, and the ensembles have members."""
        tuned = self._tuned()
        missing = [m for m in tuned if m not in self.thresholds.grids]
        if missing:
            raise ValueError(f"thresholds.grids has no tau grid for {missing}")
        extra = [m for m in self.thresholds.grids if m not in self.methods]
        if extra:
            raise ValueError(f"thresholds.grids names methods not in methods: {short_repr(extra)}")
        if "random" in self.methods and self.thresholds.random_matches not in tuned:
            raise ValueError(
                f"thresholds.random_matches={short_repr(self.thresholds.random_matches)} is not "
                f"a tuned method ({tuned})"
            )
        _check_estimator_configs(self.estimators)
        if any(method_spec(m).uses_members for m in self.methods) and self.train.members < 2:
            raise ValueError("the ensemble methods need train.members >= 2")

    def _replicates_consistent(self) -> None:
        """The replicates' agents are ones the study trains, their seeds within bounds."""
        rep = self.replicates
        if rep.mode == "rotation" and rep.count > self.train.members + 1 and not rep.until_decided:
            raise ValueError(
                f"replicates.count={rep.count} by rotation needs as many regularised agents: the "
                f"study trains {self.train.members + 1} (base + train.members); raise "
                "train.members or use replicates.mode: independent"
            )
        unreg = self.train.unregularized
        if rep.mode == "rotation" and unreg > rep.count:
            raise ValueError(
                f"train.unregularized={unreg} by rotation gives one unregularised agent to each "
                f"of the first n replicates: at most replicates.count={rep.count}"
            )
        if rep.mode == "independent" and unreg > 1:
            raise ValueError(
                f"train.unregularized={unreg}: independent replicates train one each (0 or 1)"
            )
        if rep.mode == "independent" and (self.train.seed + rep.most - 1) > MAX_TRAIN_SEED:
            raise ValueError("independent replicates use train.seed + r: past the seed limit")
        if rep.ensemble_with_actor and "ensemble" not in self.methods:
            raise ValueError("replicates.ensemble_with_actor needs `ensemble` in methods")

    def _evaluation_consistent(self) -> None:
        """The hand-over arms name tuned methods; hindsight replays episodes evaluate plays."""
        chosen = self.evaluation.handover_methods
        if chosen is not None:
            extra = [ENSEMBLE_WITH_ACTOR] if self.replicates.ensemble_with_actor else []
            allowed = self._tuned() + extra
            stray = [m for m in chosen if m not in allowed]
            if stray:
                raise ValueError(
                    f"evaluation.handover_methods {short_repr(stray)} are not tuned methods "
                    f"({allowed})"
                )
            if not self.evaluation.handovers:
                raise ValueError("evaluation.handover_methods is set but handovers is empty")
        hindsight = self.hindsight.episodes
        if hindsight > self.evaluation.episodes:
            raise ValueError(
                f"hindsight.episodes={hindsight} replays the agent-alone arm's test episodes: at "
                f"most evaluation.episodes={self.evaluation.episodes}"
            )
        if hindsight and self.evaluation.loop().handover_rule().rule != "steps":
            raise ValueError(
                "hindsight replays hand over for a fixed number of steps: evaluation.handover "
                "must be a `steps` rule (until_safe reads a method's score)"
            )

    def _seeds_consistent(self) -> None:
        """Confirmatory test seeds are fresh, and the seed ranges are bounded and disjoint."""
        spans = self.seed_spans()
        t0, t1 = spans["test"]
        if self.seeds.test_role == "confirmatory":
            for d0, d1 in DEVELOPMENT_TEST_RANGES:
                if t0 < d1 and d0 < t1:
                    raise ValueError(
                        f"seeds.test_role is confirmatory but the test seeds [{t0}, {t1}) overlap "
                        f"[{d0}, {d1}), a range HILQ's methods were developed on: use fresh seeds "
                        f"(e.g. seeds.test: {CONFIRMATORY_TEST_START}) or test_role: development"
                    )
        for name, (a0, a1) in spans.items():
            if a1 > SEED_LIMIT:
                raise ValueError(
                    f"seed range {name} [{a0}, {a1}) ends past 2**31: episode seeds stay below "
                    f"{SEED_LIMIT} (lower seeds.{name} or its episode count)"
                )
        names = list(spans)
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                (a0, a1), (b0, b1) = spans[a], spans[b]
                if a0 < b1 and b0 < a1:
                    raise ValueError(f"seed ranges {a} {spans[a]} and {b} {spans[b]} overlap")

    def _sizes_bounded(self) -> None:
        """Products of sizes that the sections bound one by one (memory and Tune grids)."""
        rep, train = self.replicates, self.train
        per = 1 + train.members + train.unregularized
        if rep.mode == "independent":
            trials = per * rep.most
        else:  # by rotation each replicate past the first N trains its agent (and unregularised)
            trials = per + (rep.most - rep.count) * (2 if train.unregularized == rep.count else 1)
        field = "replicates.until_decided.max" if rep.until_decided else "replicates.count"
        if trials > MAX_TRIALS:
            raise ValueError(
                f"{field}={rep.most} {rep.mode} replicates need {trials} training trials, at "
                f"most {MAX_TRIALS}: use rotation or fewer replicates"
            )
        widest = max(
            (len(t) if isinstance(t, list) else 10 for t in self.thresholds.grids.values()),
            default=1,
        )  # an auto grid spans about 10 taus (and refines once)
        names = len(self.methods) + 2  # the ensemble with its actor, the unregularised epinet
        names *= 1 + len(self.evaluation.handovers)
        arms = rep.most * names * widest
        if arms > MAX_GRID_ARMS:
            raise ValueError(
                f"the thresholds stage would run about {arms:_} arms ({rep.most} replicates x "
                f"{names} tuned names x {widest} taus), at most {MAX_GRID_ARMS:_}"
            )
        cells = self.report.bootstrap * max(self.evaluation.episodes, self.thresholds.episodes)
        if cells > MAX_BOOTSTRAP_CELLS:
            raise ValueError(
                f"report.bootstrap={self.report.bootstrap} resamples of "
                f"{self.evaluation.episodes} episodes are {cells:_} bootstrap counts per arm, "
                f"at most {MAX_BOOTSTRAP_CELLS:_} (held in memory): lower report.bootstrap"
            )
        if self.evaluation.oracle == "optimal" and not self.env_spec.entry.feasible(
            **self.train.env_kwargs
        ):
            raise ValueError(
                f"evaluation.oracle=optimal solves the env exactly, and {self.train.env}'s "
                "tables exceed its solver's bound (HazardGrid's: envs.oracle.MAX_EXACT_CELLS): "
                "use astar or a smaller size/max_steps"
            )

    def _check_condition(self, name: str) -> None:
        """A condition's env builds as asked, keeps the protocol, and its observations and
        actions are the ones the agents were trained on; it is not training's env itself (the
        same constructor and settings: spelling out training's defaults is no shift)."""
        spec, train = self.condition_spec(name), self.env_spec
        where = f"evaluation.conditions.{name} ({spec.env_id}, {short_repr(spec.to_dict())})"
        env = checked_env(spec, where)
        if spec.same_env(train):
            raise ValueError(
                f"{where} is the training env itself ({train.env_id}, "
                f"{short_repr(train.to_dict())}, the same settings): a condition is a shift"
            )
        trained = train.make()
        for what in ("observation_space", "action_space"):
            if getattr(env, what) != getattr(trained, what):
                raise ValueError(
                    f"{where}: its {what} {getattr(env, what)} is not the agents' "
                    f"{getattr(trained, what)} (same view size and actions as training)"
                )
        if self.evaluation.oracle == "optimal" and not spec.entry.feasible(**spec.to_dict()):
            raise ValueError(f"{where}: too large for evaluation.oracle=optimal; use astar")

    def condition_spec(self, name: str) -> EnvSpec:
        """The env of test condition `name` (`evaluation.conditions`)."""
        return self.evaluation.conditions[name].spec(self.train)

    def seed_spans(self) -> dict[str, tuple[int, int]]:
        """The episode seeds each stage uses, as half-open ranges [first, end) (of the fits,
        those the methods read)."""
        s, n = self.seeds, self.evaluation.episodes
        spans: dict[str, tuple[int, int]] = {}
        used = set(fits_of(self.methods))
        for fit in fit_specs().values():  # fits sharing a field: the longest data counts
            if fit.name not in used:
                continue
            first = getattr(s, fit.seeds)
            end = first + self.fit_config(fit.name).data_steps
            spans[fit.seeds] = (first, max(end, spans.get(fit.seeds, (0, 0))[1]))
        return {
            **spans,
            "validation": (s.validation, s.validation + self.thresholds.episodes),
            "test": (s.test, s.test + n),
        }

    @property
    def env_spec(self) -> EnvSpec:
        """The env every stage builds (training adds its regularisation to it)."""
        return EnvSpec.of(self.train.env_kwargs, env_id=self.train.env)


def _fit_sections() -> dict[str, Any]:
    """One top-level section per fit, from the declarations."""
    return {
        fit.name: (fit.config_type, Field(default_factory=fit.config_type, description=fit.summary))
        for fit in fit_specs().values()
    }


StudyConfig = create_model(
    "StudyConfig", __base__=_StudyConfigBase, __module__=__name__, **_fit_sections()
)


def _check_estimator_configs(configs: dict[str, dict[str, Any]]) -> None:
    """Let each method's own config class judge its section (unknown keys, types, ranges)."""
    for method, config in configs.items():
        if method not in known_methods():
            raise ValueError(
                f"estimators.{short_text(method, 80)}: unknown method; known: "
                f"{list(known_methods())}"
            )
        try:
            make_config(method, config)
        except EstimatorError as err:
            raise ValueError(f"estimators.{method}: {short_text(str(err))}") from err


def _check_plain_values(kwargs: dict[str, Any]) -> None:
    """Env kwargs are a few plain values: finite floats, bounded in number and depth (walked
    without expanding what YAML aliases share)."""
    todo = [(key, value, 0) for key, value in kwargs.items()]
    seen = 0
    while todo:
        key, value, depth = todo.pop()
        seen += 1
        where = f"env_kwargs.{short_text(str(key), 60)}"
        if seen > MAX_ENV_KWARGS_VALUES:
            raise ValueError(
                f"env_kwargs holds more than {MAX_ENV_KWARGS_VALUES} values (a YAML alias bomb?)"
            )
        if depth > MAX_ENV_KWARGS_DEPTH:
            raise ValueError(f"{where} is nested more than {MAX_ENV_KWARGS_DEPTH} deep")
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{where} is not finite ({value})")
        if isinstance(value, dict):
            todo += [(key, v, depth + 1) for v in value.values()]
        elif isinstance(value, list | tuple):
            todo += [(key, v, depth + 1) for v in value]


# What env constructors raise for kwargs they refuse (MiniGrid asserts some types; an absurd size
# fails to allocate).
ENV_BUILD_ERRORS = (TypeError, ValueError, AssertionError, OverflowError, MemoryError)


def reason_of(err: BaseException) -> str:
    """An exception's message, cut; for one without a message (MiniGrid's bare asserts), its
    type and the line that raised it, so that a refusal never reads as an empty reason."""
    text = str(err).strip()
    if text:
        return short_text(text)
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return f"{type(err).__name__} (no message)"
    last = frames[-1]
    line = f": {short_text(last.line, 120)}" if last.line else ""
    return f"{type(err).__name__} (no message) at {Path(last.filename).name}:{last.lineno}{line}"


def checked_env(spec: EnvSpec, where: str) -> HilqEnv:
    """The env of `spec`, checked as a study uses it, or a ValueError beginning with `where`:
    it builds with its kwargs as asked (the env's own checks, then that the built env kept
    every kwarg: nothing clamped or replaced), the agents' network reads its observations
    (MiniGrid's three channels, a view it can read), and it keeps the protocol (a seeded
    episode, last: it is the one slow part, and a view too wide is refused before it)."""
    try:
        env = spec.make_checked()
    except ENV_BUILD_ERRORS as err:
        registered = dict(spec.entry.kwargs)
        over = f" (over the id's own {short_repr(registered)})" if registered else ""
        raise ValueError(f"{where}{over} does not build: {reason_of(err)}") from err
    space = env.observation_space
    if isinstance(space, spaces.Box) and len(space.shape) == 3:
        # The network reads its input and output sizes off the env's spaces; its input
        # scaling is MiniGrid's three (object, colour, state) channels.
        channels, scale = space.shape[-1], NetworkConfig().obs_scale
        if channels != len(scale):
            raise ValueError(
                f"{where} gives {channels}-channel observations; the agent's network scales "
                f"MiniGrid's {len(scale)} (object, colour, state) channels"
            )
        try:
            NetworkConfig(obs_shape=tuple(int(n) for n in space.shape))
        except ValueError as err:
            raise ValueError(f"{where}: the agents' network cannot read it: {err}") from err
    try:
        spec.check_protocol(env)  # kept per (id, kwargs); names a plugin's entry point
    except ProtocolError as err:
        raise ValueError(f"{where}: {err}") from err
    return env
