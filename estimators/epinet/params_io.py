"""Save and load fitted epinet parameters as a versioned `.npz` file.

Every parameter lies under `train|<module>|<name>` or `prior|<module>|<name>`, next to the
format ("hilq-epinet"), its version, the network config and the fit metadata (JSON); see
`estimators.params_npz`. Loading checks every parameter's shape against the config.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from estimators.base import ArtifactError
from estimators.epinet.config import EpinetNetworkConfig
from estimators.epinet.network import EpinetParams, param_shapes, split_params
from estimators.params_npz import NpzFormat, Params

FORMAT = "hilq-epinet"
FORMAT_VERSION = 1
PARTS = ("train", "prior")


class ParamsFileError(ArtifactError):
    """An epinet parameter file is missing, of another format or version, or does not fit."""


def expected_shapes(config: EpinetNetworkConfig) -> Mapping[str, Params]:
    """Per part, the parameter shapes that `config` implies (nothing is computed)."""
    return dict(zip(PARTS, split_params(param_shapes(config)), strict=True))


EPINET_NPZ = NpzFormat(
    name=FORMAT,
    version=FORMAT_VERSION,
    parts=PARTS,
    config_type=EpinetNetworkConfig,
    expected_shapes=expected_shapes,
    label="epinet",
    error=ParamsFileError,
)


def encode_params(params: EpinetParams) -> bytes:
    """The `.npz` bytes of `params` (deterministic for the same parameters and metadata)."""
    return EPINET_NPZ.encode(
        params.config, {"train": params.train, "prior": params.prior}, params.meta
    )


def load_params(path: str | Path) -> EpinetParams:
    """Read a file of `encode_params` bytes; a clear `ParamsFileError` naming it otherwise."""
    config, parts, meta = EPINET_NPZ.load(path)
    return EpinetParams(config=config, train=parts["train"], prior=parts["prior"], meta=meta)
