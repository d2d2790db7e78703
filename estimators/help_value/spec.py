"""The `help_value` method and its fit, declared once (as a plugin declares its own)."""

from __future__ import annotations

from estimators.help_value.config import HelpStageConfig, HelpValueConfig
from estimators.help_value.estimator import HelpValueEstimator
from estimators.help_value.stage import run_help
from estimators.spec import FitSpec, MethodSpec

HELP_FIT = FitSpec(
    "help",
    HelpStageConfig,
    run_help,
    first_seed=250_000,
    reads=("evaluation",),
    summary="the hindsight labels and network of `help_value`",
)
METHODS = (
    MethodSpec(
        "help_value",
        HelpValueConfig,
        HelpValueEstimator.from_stage_outputs,
        label="Learned value of help",
        fit=HELP_FIT,
        reads_intended=True,
        summary="P(help rescues a lost episode) - P(help loses a won one), from hindsight replays",
    ),
)
