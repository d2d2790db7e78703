"""Study configuration: validated data (pydantic, extra="forbid"), checked before Ray starts.

`StudyConfig` composes each component's own config, defined beside the component: the rollout
loop's (`core.rollout.LoopConfig`, extended here by the evaluate stage), the epinet stage's
(`estimators.epinet.EpinetStageConfig`) and each estimator's (its registry entry); the train
stage's settings are this module's.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from core.rollout import LoopConfig
from envs.spec import EnvSpec
from estimators import EstimatorError, known_methods, make_config
from estimators.epinet import EpinetStageConfig


class _Strict(BaseModel):
    """Base for every config section: unknown keys are errors, values are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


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

    members: int = Field(5, ge=0, description="deep-ensemble members K (the paper's 5)")
    env_steps: int = Field(300_000, ge=1, description="env steps per trained agent")
    seed: int = Field(0, ge=0, description="base seed; each trial gets its own seed from it")
    train_unregularized: bool = Field(
        True, description="also train the unregularised base (the paper's Table 2 ablation)"
    )
    gru_reset_prob: float = Field(
        0.05, ge=0, lt=1, description="share of rollout steps with a GRU reset (regularised)"
    )
    random_start_dir_prob: float = Field(
        0.1, ge=0, le=1, description="share of episodes with a random start direction"
    )
    max_seq_len: int = Field(8, ge=1, description="BPTT chunk length in the learner")
    num_envs_per_env_runner: int = Field(32, ge=1, description="vectorised envs per runner")
    num_env_runners: int = Field(0, ge=0, description="remote env runners per trial (0: local)")
    cpus_per_trial: float = Field(1.0, gt=0, description="CPUs Tune reserves per trial")
    checkpoint_every: int = Field(10, ge=1, description="checkpoint every N iterations")
    keep_checkpoints: int = Field(2, ge=1, description="checkpoints kept per trial (newest)")
    max_failures: int = Field(1, ge=0, description="Tune retries of a crashed trial")
    compute_dtype: str = Field(
        "float32",
        pattern="^(float32|bfloat16|auto)$",
        description="matmul precision of CNN and GRU (auto: bf16 only on CPUs with bf16 units)",
    )
    env_kwargs: dict[str, Any] = Field(
        default_factory=dict, description="extra HazardGridEnv kwargs (e.g. n_balls: 0)"
    )
    ppo: PPOSettings = Field(default_factory=PPOSettings, description="PPO hyperparameters")

    @field_validator("env_kwargs")
    @classmethod
    def _env_kwargs_build(cls, value: dict[str, Any]) -> dict[str, Any]:
        if "random_start_dir_prob" in value:
            raise ValueError("set random_start_dir_prob as train.random_start_dir_prob")
        try:
            EnvSpec.of(value).make()
        except (TypeError, ValueError) as err:
            raise ValueError(f"HazardGridEnv rejects {value}: {err}") from err
        return value


class SeedRanges(_Strict):
    """Disjoint episode-seed ranges, fixed by the config (validation and test never overlap)."""

    epinet_data: int = Field(100_000, ge=0, description="first seed of the epinet's rollouts")
    validation: int = Field(500_000, ge=0, description="first seed of validation episodes")
    test: int = Field(1_000_000, ge=0, description="first seed of test episodes")


class ThresholdStage(_Strict):
    """The thresholds stage: a Tune grid over tau per method on validation episodes."""

    episodes: int = Field(300, ge=1, description="validation episodes per (method, tau)")
    grids: dict[str, list[float] | Literal["auto"]] = Field(
        default_factory=dict,
        description="tau grid per method, or auto: from a pilot's scores (random is calibrated)",
    )
    rule: str = Field(
        "paper", pattern="^(paper|budget)$", description="paper: best accuracy in the band"
    )
    query_band: tuple[float, float] = Field(
        (0.2, 0.4), description="paper rule: allowed queries per episode (paper 3.3)"
    )
    target_queries: float = Field(0.3, gt=0, description="budget rule: target queries per episode")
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
            if not taus:
                raise ValueError(f"the tau grid of {method!r} is empty")
            if any(not math.isfinite(t) for t in taus):
                raise ValueError(f"the tau grid of {method!r} has a non-finite value")
            if len(set(taus)) != len(taus):
                raise ValueError(f"the tau grid of {method!r} repeats a value")
        return grids

    @field_validator("query_band")
    @classmethod
    def _band_ordered(cls, band: tuple[float, float]) -> tuple[float, float]:
        if not 0 <= band[0] < band[1]:
            raise ValueError("query_band must be (low, high) with 0 <= low < high")
        return band


class EvaluationStage(LoopConfig):
    """The evaluate stage: the rollout loop's settings (shared with thresholds) and sharding."""

    episodes: int = Field(1000, ge=1, description="test episodes per method (paper: 1000)")
    shard_episodes: int = Field(100, ge=1, description="episodes per result shard")
    num_actors: int = Field(2, ge=1, description="Ray evaluation actors")

    def loop(self) -> LoopConfig:
        """The rollout loop's own settings."""
        return LoopConfig(**self.model_dump(include=set(LoopConfig.model_fields)))


class ReportStage(_Strict):
    """The report stage."""

    bootstrap: int = Field(2000, ge=0, description="bootstrap resamples for 95% CIs")
    seed: int = Field(0, ge=0, description="bootstrap seed")


class StudyConfig(_Strict):
    """One whole study: train -> epinet -> thresholds -> evaluate -> report."""

    study: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", description="study name")
    storage: str = Field("results", description="folder (or shared path) holding studies")
    num_cpus: int | None = Field(None, ge=1, description="CPUs of the local Ray (default: all)")
    methods: list[str] = Field(
        default_factory=lambda: ["random", "ensemble", "epinet", "entropy"],
        description="estimators compared (also: ensemble_logprob)",
    )
    seeds: SeedRanges = Field(default_factory=SeedRanges, description="episode seed ranges")
    train: TrainConfig = Field(default_factory=TrainConfig, description="the train stage")
    epinet: EpinetStageConfig = Field(
        default_factory=EpinetStageConfig, description="the epinet stage"
    )
    thresholds: ThresholdStage = Field(
        default_factory=ThresholdStage, description="the thresholds stage"
    )
    evaluation: EvaluationStage = Field(
        default_factory=EvaluationStage, description="the evaluate stage"
    )
    report: ReportStage = Field(default_factory=ReportStage, description="the report stage")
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
            raise ValueError(f"unknown methods {unknown}; known: {list(known_methods())}")
        if len(set(methods)) != len(methods):
            raise ValueError("methods lists a method twice")
        return methods

    @model_validator(mode="after")
    def _consistent(self) -> StudyConfig:
        tuned = [m for m in self.methods if m != "random"]
        missing = [m for m in tuned if m not in self.thresholds.grids]
        if missing:
            raise ValueError(f"thresholds.grids has no tau grid for {missing}")
        extra = [m for m in self.thresholds.grids if m not in self.methods]
        if extra:
            raise ValueError(f"thresholds.grids names methods not in methods: {extra}")
        if "random" in self.methods and self.thresholds.random_matches not in tuned:
            raise ValueError(
                f"thresholds.random_matches={self.thresholds.random_matches!r} is not a tuned "
                f"method ({tuned})"
            )
        _check_estimator_configs(self.estimators)
        if any(m.startswith("ensemble") for m in self.methods) and self.train.members < 2:
            raise ValueError("the ensemble methods need train.members >= 2")
        s, n = self.seeds, self.evaluation.episodes
        spans = {
            "epinet_data": (s.epinet_data, s.epinet_data + self.epinet.data_steps),
            "validation": (s.validation, s.validation + self.thresholds.episodes),
            "test": (s.test, s.test + n),
        }
        names = list(spans)
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                (a0, a1), (b0, b1) = spans[a], spans[b]
                if a0 < b1 and b0 < a1:
                    raise ValueError(f"seed ranges {a} {spans[a]} and {b} {spans[b]} overlap")
        return self

    @property
    def env_spec(self) -> EnvSpec:
        """The env every stage builds (training adds its regularisation to it)."""
        return EnvSpec.of(self.train.env_kwargs)


def _check_estimator_configs(configs: dict[str, dict[str, Any]]) -> None:
    """Let each method's own config class judge its section (unknown keys, types, ranges)."""
    for method, config in configs.items():
        if method not in known_methods():
            raise ValueError(f"estimators.{method}: unknown method; known: {list(known_methods())}")
        try:
            make_config(method, config)
        except EstimatorError as err:
            raise ValueError(f"estimators.{method}: {err}") from err
