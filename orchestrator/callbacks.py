"""RLlib callbacks that log HazardGrid outcomes (success, lava, ball, timeout) per episode."""

from __future__ import annotations

from typing import Any

from ray.rllib.callbacks.callbacks import RLlibCallback

OUTCOMES = ("goal", "lava", "ball", "timeout")
METRIC_NAMES = {
    "goal": "hilq_success",
    "lava": "hilq_lava",
    "ball": "hilq_ball",
    "timeout": "hilq_timeout",
}


class HazardMetricsCallback(RLlibCallback):
    """Logs the share of episodes ending in each way, smoothed like RLlib's episode returns."""

    def on_episode_end(self, *, episode: Any, metrics_logger: Any = None, **kwargs: Any) -> None:
        if metrics_logger is None:
            return
        cause = episode.get_infos(-1).get("termination")
        for outcome, metric in METRIC_NAMES.items():
            metrics_logger.log_value(metric, float(cause == outcome), window=100)
