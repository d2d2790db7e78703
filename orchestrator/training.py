"""The train stage: RLlib PPO-GRU agents as parallel Ray Tune trials (paper section 3.2).

One Tune run trains `base`, `member_0..member_{K-1}` and the unregularised agents, each with its own
seed. The trials differ only in `env_config` (grid-searched, carrying the trial name) and in
values derived from it (`seed`, the module's `model_config`), so one PPO config serves all.
A rerun after a killed driver restores the Tune experiment and does not retrain finished trials.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from agents.learner import PPOGRULearner
from agents.network import NetworkConfig, resolve_compute_dtype
from agents.rl_module import ModuleConfig, PPOGRUModule
from core.arms import replicate_arm, unregularized_agent
from core.atomic import atomic_write
from envs.registry import DEFAULT_ENV_ID
from envs.spec import EnvSpec
from orchestrator.callbacks import (
    ENV_ID_KEY,
    HazardMetricsCallback,
    IdleCoreThreads,
    env_id_of,
    env_metric_names,
)
from orchestrator.config import TrainConfig
from orchestrator.files import MAX_RECORD_BYTES, read_json
from orchestrator.interrupts import Interrupted, tune_fit
from orchestrator.paths import CHECKPOINTS_FILE, CURVES_FILE
from orchestrator.progress import meter

# Trials' envs are registered with RLlib under the env's own id (`register_env`); this name,
# which every trial's env had before, stays registered so that an experiment made then resumes.
LEGACY_ENV_NAME = "hilq_hazard_grid"
TRIAL_KEY = "hilq_trial"  # in env_config: which trial this is
STEPS_KEY = "env_runners/num_env_steps_sampled_lifetime"


class TrainingError(RuntimeError):
    """A trial failed, or can never be scheduled on this cluster."""


@dataclass(frozen=True)
class TrialSpec:
    """One trained agent: its name, seed and whether the paper's regularisation is on."""

    name: str
    seed: int
    regularized: bool


def trial_specs(cfg: TrainConfig, replicates: int = 1) -> list[TrialSpec]:
    """`base`, `member_0..member_{K-1}` and the `cfg.unregularized` unregularised agents
    (`base_unregularized`, `base_unregularized_1`, ..., seeds 999, 998, ...); with independent
    `replicates` R, replicate r >= 1 adds the same trials named `<name>.r<r>`, seeded as a
    study with train.seed + r would seed them."""
    specs = []
    for r in range(replicates):
        seed = (cfg.seed + r) * 1000
        specs.append(TrialSpec(replicate_arm("base", r), seed, True))
        specs += [
            TrialSpec(replicate_arm(f"member_{k}", r), seed + 1 + k, True)
            for k in range(cfg.members)
        ]
        specs += [  # seeds count down from 999: never a member's (members <= 100)
            TrialSpec(replicate_arm(unregularized_agent(j), r), seed + 999 - j, False)
            for j in range(cfg.unregularized)
        ]
    return specs


def make_env(env_config: Mapping[str, Any]):
    """RLlib's env creator: the trial's env spec (its id and kwargs, the trial name stripped)."""
    kwargs = {k: v for k, v in dict(env_config).items() if k not in (TRIAL_KEY, ENV_ID_KEY)}
    return EnvSpec.of(kwargs, env_id=env_id_of(env_config)).make()


def register_env(env_id: str) -> str:
    """`make_env` registered with RLlib under `env_id` and the legacy name; returns the id."""
    from ray import tune

    for name in (env_id, LEGACY_ENV_NAME):
        tune.register_env(name, make_env)
    return env_id


def env_config_for(cfg: TrainConfig, spec: TrialSpec) -> dict[str, Any]:
    """The env kwargs of one trial (random start direction only when regularised), its env id
    (when not the paper's HazardGrid: the env_config of studies before ids stays the same)
    and its name."""
    prob = cfg.random_start_dir_prob if spec.regularized else 0.0
    extra = {} if cfg.env == DEFAULT_ENV_ID else {ENV_ID_KEY: cfg.env}
    return {
        **EnvSpec.of(cfg.env_kwargs, random_start_dir_prob=prob).to_dict(),
        **extra,
        TRIAL_KEY: spec.name,
    }


def network_config_for(cfg: TrainConfig) -> NetworkConfig:
    """The network of the study's agents: its input and output sizes are the env's spaces."""
    env = EnvSpec.of(cfg.env_kwargs, env_id=cfg.env).make()
    return NetworkConfig(
        obs_shape=tuple(int(n) for n in env.observation_space.shape),
        n_actions=int(env.action_space.n),
        compute_dtype=cfg.compute_dtype,
    )


def module_config_for(cfg: TrainConfig, spec: TrialSpec) -> ModuleConfig:
    """The module config of one trial (GRU resets only when regularised)."""
    return ModuleConfig(
        network=network_config_for(cfg),
        gru_reset_prob=cfg.gru_reset_prob if spec.regularized else 0.0,
        max_seq_len=cfg.max_seq_len,
        learner=cfg.learner,
    )


def _linear(start: float, end: float, steps: int) -> list[list[float]]:
    """An RLlib piecewise-linear schedule from `start` at step 0 to `end` at `steps`."""
    return [[0, start], [steps, end]]


def build_ppo_config(cfg: TrainConfig, spec: TrialSpec):
    """The RLlib PPOConfig of one trial (the same for all trials but for seed and switches)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    ppo = cfg.ppo
    return (
        PPOConfig()
        .environment(register_env(cfg.env), env_config=env_config_for(cfg, spec))
        .env_runners(
            num_env_runners=cfg.num_env_runners,
            num_envs_per_env_runner=cfg.num_envs_per_env_runner,
        )
        .resources(num_cpus_for_main_process=cfg.cpus_per_trial)
        .learners(num_learners=0, learner_class=PPOGRULearner)
        .framework(torch_skip_nan_gradients=True)  # PPOGRULearner checks gradients itself
        .training(
            lr=_linear(ppo.lr, ppo.lr_final, cfg.env_steps),
            entropy_coeff=_linear(ppo.entropy_coeff, ppo.entropy_coeff_final, cfg.env_steps),
            num_epochs=ppo.num_epochs,
            train_batch_size_per_learner=ppo.train_batch_size,
            minibatch_size=ppo.minibatch_size,
            gamma=ppo.gamma,
            lambda_=ppo.lambda_,
            clip_param=ppo.clip_param,
            vf_clip_param=ppo.vf_clip_param,
            vf_loss_coeff=ppo.vf_loss_coeff,
            use_kl_loss=ppo.use_kl_loss,
            grad_clip=ppo.grad_clip,
            grad_clip_by="global_norm",
        )
        .rl_module(
            rl_module_spec=RLModuleSpec(module_class=PPOGRUModule),
            model_config=module_config_for(cfg, spec).to_model_config(),
        )
        .callbacks([HazardMetricsCallback, *([IdleCoreThreads] if cfg.idle_cpu_threads else [])])
        .debugging(seed=spec.seed, log_level="WARN")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )


def _same(a: Any, b: Any) -> bool:
    """Config values equal (identity first: some values are classes or functions)."""
    if a is b:
        return True
    try:
        return type(a) is type(b) and bool(a == b)
    except (TypeError, ValueError):
        return False


def param_space(
    cfg: TrainConfig,
    specs: list[TrialSpec],
    configs: Mapping[str, TrainConfig] | None = None,
) -> dict[str, Any]:
    """Tune's param space: one grid axis over the trials; every differing key follows it.

    Each trial's PPO config is built in full (`configs[name]`, default `cfg`); the grid runs
    over `env_config`, which carries the trial name, and every other key whose value differs
    between trials (the seed, the module config, in a sweep the PPO settings) is a
    `sample_from` looked up by that name, so each trial resolves to exactly its own config.
    """
    from ray import tune

    configs = configs or {}
    full = {s.name: build_ppo_config(configs.get(s.name, cfg), s).to_dict() for s in specs}
    first = full[specs[0].name]
    space = dict(first)
    space["env_config"] = tune.grid_search([full[s.name]["env_config"] for s in specs])
    for key in sorted(k for k in first if k != "env_config"):
        if all(_same(first[key], f[key]) for f in full.values()):
            continue
        space[key] = tune.sample_from(
            lambda spec, key=key: full[spec.config.env_config[TRIAL_KEY]][key]
        )
    return space


def trial_name(trial: Any) -> str:
    """Tune trial (and folder) name: the HILQ trial name."""
    return str(trial.config["env_config"][TRIAL_KEY])


def check_resources(cfg: TrainConfig, specs: list[TrialSpec]) -> None:
    """Fail fast, with a clear message, if a trial can never be scheduled here."""
    import ray
    from ray.rllib.algorithms.ppo import PPO

    pgf = PPO.default_resource_request(build_ppo_config(cfg, specs[0]))
    need = pgf.required_resources
    have = ray.cluster_resources()
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    head_cpus = max((n.get("CPU", 0.0) for n in nodes), default=0.0)
    first = pgf.bundles[0].get("CPU", 0.0)
    if need.get("CPU", 0.0) > have.get("CPU", 0.0) + 1e-9 or first > head_cpus + 1e-9:
        raise TrainingError(
            f"a training trial needs {need} (its main bundle {pgf.bundles[0]}), but this Ray "
            f"cluster has {dict(have)} (largest node {head_cpus} CPUs): lower "
            "train.cpus_per_trial / train.num_env_runners, or add nodes"
        )


def progress_table():
    """Tune's status table with the columns that matter here (success, return, steps)."""
    from ray import tune

    return tune.CLIReporter(
        metric_columns={
            STEPS_KEY: "env steps",
            "env_runners/hilq_success": "success",
            "env_runners/episode_return_mean": "return",
            "env_runners/episode_len_mean": "ep len",
            "time_total_s": "wall s",
        },
        parameter_columns={f"env_config/{TRIAL_KEY}": "trial"},
        max_report_frequency=60,
        sort_by_metric=False,
    )


@contextlib.contextmanager
def legacy_tune_output() -> Iterator[None]:
    """Tune's classic reporter: a compact status table (the new one dumps every PPO key)."""
    before = os.environ.get("RAY_AIR_NEW_OUTPUT")
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("RAY_AIR_NEW_OUTPUT", None)
        else:
            os.environ["RAY_AIR_NEW_OUTPUT"] = before


def checkpoints_json(experiment: Path, checkpoints: Mapping[str, Path]) -> str:
    """The checkpoints file: paths relative to the experiment folder, so that a study folder
    can be moved or copied (to another machine) and still resume and report."""
    rel = {
        k: os.path.relpath(Path(v).resolve(), experiment.resolve()) for k, v in checkpoints.items()
    }
    return json.dumps(rel, indent=2)


def read_checkpoints(experiment: Path) -> dict[str, Path]:
    """The checkpoints file, as absolute paths under the experiment folder wherever it is now."""
    data = read_json(experiment / CHECKPOINTS_FILE, MAX_RECORD_BYTES, "checkpoints file")
    return {k: (experiment / v).resolve() for k, v in data.items()}


def _trial_of(result: Any) -> str:
    """A Tune result's trial name ("not started" when the trial never ran)."""
    return str(result.config["env_config"][TRIAL_KEY]) if result.config else "(not started)"


def _steps_of(result: Any) -> int:
    """The env steps a trial reached by its last report (0 when it never reported)."""
    return steps_in(result.metrics or {})


def steps_in(metrics: Mapping[str, Any]) -> int:
    """The env steps in one reported result (0 in none)."""
    section, key = STEPS_KEY.split("/")  # Tune hands results back nested
    return int((metrics.get(section) or {}).get(key, metrics.get(STEPS_KEY, 0)) or 0)


def _trial_note(trial: Any, result: Mapping[str, Any]) -> str:
    """A log line per trial result: its name, steps and success so far."""
    runners = result.get("env_runners") or {}
    success = runners.get("hilq_success", math.nan)
    name = trial.config.get("env_config", {}).get(TRIAL_KEY, "?") if trial.config else "?"
    return f"train: {name} at {steps_in(result)} env steps, success {success:.3f}"


def _resolve_trainable():
    from ray.rllib.algorithms.ppo import PPO

    return PPO


def run_training(
    cfg: TrainConfig,
    storage: Path,
    name: str = "train",
    progress: Callable[[str], None] = print,
    specs: list[TrialSpec] | None = None,
    space: dict[str, Any] | None = None,
    replicates: int = 1,
) -> dict[str, Path]:
    """Train every trial (or resume an interrupted run); returns trial name -> checkpoint.

    `specs` and `space` default to the study's trials; a sweep (`benchmarks/sweep_training.py`)
    passes its own, built the same way with more keys following the trial name. `replicates`
    is the number of independent replicates (each trains its own agents).
    """

    storage = Path(storage).resolve()
    specs = specs if specs is not None else trial_specs(cfg, replicates)
    check_resources(cfg, specs)
    if cfg.compute_dtype == "auto":
        dtype = resolve_compute_dtype("auto")
        progress(f"train: compute_dtype auto -> {dtype} on this CPU (each trial resolves its own)")
    register_env(cfg.env)
    experiment = storage / name
    space = space if space is not None else param_space(cfg, specs)
    tuner = _tuner(cfg, storage, name, space, progress)
    from orchestrator.tune_progress import bind

    total = cfg.env_steps * len(specs)
    with (
        meter(progress, "train", total, "env steps") as steps,
        bind(name, steps, lambda r: min(steps_in(r), cfg.env_steps), _trial_note),
        legacy_tune_output(),
    ):
        results = tune_fit(tuner)
    _check_finished(cfg, results, experiment)
    return _save_checkpoints(specs, results, experiment)


def _tuner(
    cfg: TrainConfig,
    storage: Path,
    name: str,
    space: dict[str, Any],
    progress: Callable[[str], None],
) -> Any:
    """The Tune experiment `storage/name`: restored where an interrupted run left it, else new."""
    from ray import tune

    from orchestrator.tune_progress import MeterCallback

    experiment = storage / name
    trainable = _resolve_trainable()
    if tune.Tuner.can_restore(str(experiment)):
        progress(f"train: resuming the Tune experiment in {experiment}")
        return tune.Tuner.restore(
            str(experiment), trainable=trainable, param_space=space, resume_errored=True
        )
    return tune.Tuner(
        trainable,
        param_space=space,
        tune_config=tune.TuneConfig(
            num_samples=1,
            trial_name_creator=trial_name,
            trial_dirname_creator=trial_name,
        ),
        run_config=tune.RunConfig(
            name=name,
            storage_path=str(storage),
            stop={STEPS_KEY: cfg.env_steps},
            checkpoint_config=tune.CheckpointConfig(
                checkpoint_frequency=cfg.checkpoint_every,
                checkpoint_at_end=True,
                num_to_keep=cfg.keep_checkpoints,
            ),
            failure_config=tune.FailureConfig(max_failures=cfg.max_failures),
            progress_reporter=progress_table(),
            callbacks=[MeterCallback(name)],
            verbose=1,
        ),
    )


def _check_finished(cfg: TrainConfig, results: Any, experiment: Path) -> None:
    """Refuse failed trials, and trials short of their budget (an interrupted run)."""
    failed = [_trial_of(r) for r in results if r.error is not None]
    if failed:
        raise TrainingError(
            f"training trials failed: {', '.join(sorted(failed))} (see {experiment})"
        )
    short = [f"{_trial_of(r)} at {_steps_of(r)}" for r in results if _steps_of(r) < cfg.env_steps]
    if short:  # Tune returns normally after its first SIGINT: never take that for done
        raise Interrupted(
            f"training stopped before its budget of {cfg.env_steps} env steps "
            f"({', '.join(sorted(short))}); the Tune experiment in {experiment} resumes"
        )


def _save_checkpoints(specs: list[TrialSpec], results: Any, experiment: Path) -> dict[str, Path]:
    """Write the trials' checkpoints (in `specs`' order) and learning curves; return the former."""
    checkpoints: dict[str, Path] = {}
    curves = []
    for result in results:
        trial = str(result.config["env_config"][TRIAL_KEY])
        if result.checkpoint is None:
            raise TrainingError(f"trial {trial} finished without a checkpoint ({experiment})")
        checkpoints[trial] = Path(result.checkpoint.path)
        env_id = env_id_of(result.config["env_config"])  # a sweep's trials may differ
        curves.append(learning_curve(trial, result.metrics_dataframe, env_id))
    order = [s.name for s in specs]
    checkpoints = {k: checkpoints[k] for k in order}
    atomic_write(experiment / CHECKPOINTS_FILE, checkpoints_json(experiment, checkpoints))
    table = pd.concat(curves, ignore_index=True)
    atomic_write(experiment / CURVES_FILE, lambda f: table.to_parquet(f, index=False))
    return checkpoints


TERMINATION_RATES = "<termination rates>"  # where `learning_curve` puts them
CURVE_COLUMNS = {
    "training_iteration": "iteration",
    STEPS_KEY: "env_steps",
    "env_runners/episode_return_mean": "return_mean",
    "env_runners/episode_len_mean": "episode_len_mean",
    TERMINATION_RATES: "",  # hilq_success -> success_rate, ... (one per env termination)
    "learners/default_policy/padded_share": "padded_share",
    "hilq_torch_threads": "torch_threads",
    "time_this_iter_s": "iteration_s",
    "time_total_s": "total_s",
}


def curve_columns(env_id: str = DEFAULT_ENV_ID) -> dict[str, str]:
    """`CURVE_COLUMNS` with the env's termination rates in their place (HazardGrid's:
    success_rate, lava_rate, ball_rate, timeout_rate)."""
    columns: dict[str, str] = {}
    for src, dst in CURVE_COLUMNS.items():
        if src != TERMINATION_RATES:
            columns[src] = dst
            continue
        for metric in env_metric_names(env_id).values():
            columns[f"env_runners/{metric}"] = f"{metric.removeprefix('hilq_')}_rate"
    return columns


def learning_curve(
    trial: str, frame: pd.DataFrame | None, env_id: str = DEFAULT_ENV_ID
) -> pd.DataFrame:
    """A trial's per-iteration metrics, with env steps/s, in a fixed set of columns."""
    frame = frame if frame is not None else pd.DataFrame()
    out = pd.DataFrame({"trial": trial}, index=range(len(frame)))
    for src, dst in curve_columns(env_id).items():
        out[dst] = frame[src].to_numpy(dtype=float) if src in frame else math.nan
    steps = np.diff(np.concatenate([[0.0], out["env_steps"].to_numpy()]))
    out["env_steps_per_s"] = steps / out["iteration_s"].to_numpy()
    return out
