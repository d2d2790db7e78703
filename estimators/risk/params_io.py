"""Save and load fitted risk network parameters as a versioned `.npz` file.

Every parameter lies under `classifier|<module>|<name>`, `epinet|...` or `prior|...`, next to
the format ("hilq-risk"), its version, the network config and the fit metadata (JSON); see
`estimators.params_npz`. Loading checks every parameter's shape against the config.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from estimators.base import ArtifactError
from estimators.params_npz import NpzFormat, Params
from estimators.risk.config import RiskNetworkConfig
from estimators.risk.network import RiskParams, param_shapes

FORMAT = "hilq-risk"
FORMAT_VERSION = 1
PARTS = ("classifier", "epinet", "prior")


class RiskParamsFileError(ArtifactError):
    """A risk parameter file is missing, of another format or version, or does not fit."""


def expected_shapes(config: RiskNetworkConfig) -> Mapping[str, Params]:
    """Per part, the parameter shapes that `config` implies (nothing is computed)."""
    return dict(zip(PARTS, param_shapes(config), strict=True))


RISK_NPZ = NpzFormat(
    name=FORMAT,
    version=FORMAT_VERSION,
    parts=PARTS,
    config_type=RiskNetworkConfig,
    expected_shapes=expected_shapes,
    label="risk",
    error=RiskParamsFileError,
)


def encode_risk_params(params: RiskParams) -> bytes:
    """The `.npz` bytes of `params` (deterministic for the same parameters and metadata)."""
    parts = {"classifier": params.classifier, "epinet": params.epinet, "prior": params.prior}
    return RISK_NPZ.encode(params.config, parts, params.meta)


def load_risk_params(path: str | Path) -> RiskParams:
    """Read a file of `encode_risk_params` bytes; a clear `RiskParamsFileError` otherwise."""
    config, parts, meta = RISK_NPZ.load(path)
    return RiskParams(config, parts["classifier"], parts["epinet"], parts["prior"], meta)
