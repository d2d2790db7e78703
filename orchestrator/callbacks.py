"""RLlib callbacks: episode outcomes per termination; a lone trial's use of idle CPUs."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from functools import lru_cache
from typing import Any

from ray.rllib.callbacks.callbacks import RLlibCallback

from envs.registry import DEFAULT_ENV_ID, env_entry

ENV_ID_KEY = "hilq_env"  # in env_config: the env's registered id


def metric_names(terminations: Iterable[str]) -> dict[str, str]:
    """The metric of each termination: hilq_success (a goal), hilq_lava, hilq_timeout, ..."""
    return {t: "hilq_success" if t == "goal" else f"hilq_{t}" for t in terminations}


@lru_cache(maxsize=64)
def env_metric_names(env_id: str) -> dict[str, str]:
    """`metric_names` of a registered env's terminations."""
    return metric_names(env_entry(env_id).constructor().terminations)


def env_id_of(env_config: Mapping[str, Any] | None) -> str:
    """The env id a trial's `env_config` names (the paper's HazardGrid when it names none)."""
    return str((env_config or {}).get(ENV_ID_KEY, DEFAULT_ENV_ID))


class HazardMetricsCallback(RLlibCallback):
    """Logs the share of episodes ending in each way, smoothed like RLlib's episode returns."""

    def on_episode_end(
        self, *, episode: Any, metrics_logger: Any = None, env_runner: Any = None, **kwargs: Any
    ) -> None:
        if metrics_logger is None:
            return
        config = getattr(getattr(env_runner, "config", None), "env_config", None)
        cause = episode.get_infos(-1).get("termination")
        for outcome, metric in env_metric_names(env_id_of(config)).items():
            metrics_logger.log_value(metric, float(cause == outcome), window=100)


TORCH_THREADS = "hilq_torch_threads"  # result key: the trial's torch threads this iteration


def idle_threads(own_cpus: float) -> int:
    """Torch threads for a trial: its own CPUs, plus the CPUs no Ray task holds on a one-node
    cluster (a lone trial at the end of a Tune run, e.g. paper.yaml's 7th agent on 2 cores).

    Tune starts a pending trial as soon as a CPU frees, so a free CPU means none waits for it.
    On a multi-node cluster free CPUs may be on other nodes: the trial keeps its own.
    """
    import ray

    own = max(1, int(own_cpus))
    if not ray.is_initialized() or sum(1 for n in ray.nodes() if n.get("Alive")) != 1:
        return own
    return own + int(ray.available_resources().get("CPU", 0.0))


class IdleCoreThreads(RLlibCallback):
    """Each iteration, sets the trial's torch threads to `idle_threads` (same arithmetic: more
    threads only split the matrix products) and reports them as `hilq_torch_threads`."""

    def on_train_result(self, *, algorithm: Any, result: dict, **kwargs: Any) -> None:
        import torch

        threads = idle_threads(algorithm.config.num_cpus_for_main_process)
        if threads != torch.get_num_threads():
            torch.set_num_threads(threads)
        result[TORCH_THREADS] = threads
