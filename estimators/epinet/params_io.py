"""Save and load fitted epinet parameters as a versioned `.npz` file.

The file holds every parameter array under `train|<module>|<name>` or `prior|<module>|<name>`,
plus `__format__`, `__version__`, the network config (`__config__`, JSON) and the fit metadata
(`__meta__`, JSON). `encode_params` gives the file's bytes (the study publishes them with
`core.atomic.atomic_write`). Loading checks the format, the version, and every parameter's
shape against the config, naming the file on error.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import haiku as hk
import numpy as np

from estimators.base import ArtifactError, EstimatorError
from estimators.epinet.config import EpinetNetworkConfig
from estimators.epinet.network import EpinetParams, param_shapes, split_params

FORMAT = "hilq-epinet"
FORMAT_VERSION = 1
_SEP = "|"


class ParamsFileError(ArtifactError):
    """An epinet parameter file is missing, of another format or version, or does not fit."""


def encode_params(params: EpinetParams) -> bytes:
    """The `.npz` bytes of `params` (deterministic for the same parameters and metadata)."""
    arrays: dict[str, np.ndarray] = {
        "__format__": np.array(FORMAT),
        "__version__": np.array(FORMAT_VERSION, dtype=np.int64),
        "__config__": np.array(json.dumps(params.config.to_dict(), sort_keys=True)),
        "__meta__": np.array(json.dumps(params.meta, sort_keys=True)),
    }
    for part, tree in (("train", params.train), ("prior", params.prior)):
        for module, leaves in tree.items():
            for name, value in leaves.items():
                arrays[_SEP.join((part, module, name))] = np.asarray(value, dtype=np.float32)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def load_params(path: str | Path) -> EpinetParams:
    """Read a file of `encode_params` bytes; a clear `ParamsFileError` naming it otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ParamsFileError(f"epinet parameter file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise ParamsFileError(f"{path} is not a readable .npz file: {err}") from err
    fmt = _scalar(arrays, "__format__", path)
    if fmt != FORMAT:
        raise ParamsFileError(f"{path} is not an epinet parameter file (format {fmt!r})")
    version = int(_scalar(arrays, "__version__", path))
    if version != FORMAT_VERSION:
        raise ParamsFileError(
            f"{path} has format version {version}; this code reads version {FORMAT_VERSION}"
        )
    try:
        config = EpinetNetworkConfig.from_dict(json.loads(_scalar(arrays, "__config__", path)))
        meta = json.loads(_scalar(arrays, "__meta__", path))
    except (EstimatorError, json.JSONDecodeError, TypeError) as err:
        raise ParamsFileError(f"{path} holds an invalid epinet config: {err}") from err
    train, prior = _unflatten(arrays, path)
    _check_against_config(train, prior, config, path)
    return EpinetParams(config=config, train=train, prior=prior, meta=meta)


def expected_shapes(config: EpinetNetworkConfig) -> tuple[hk.Params, hk.Params]:
    """The (trainable, prior) parameter shapes that `config` implies (nothing is computed)."""
    return split_params(param_shapes(config))


def _scalar(arrays: dict[str, np.ndarray], key: str, path: Path) -> Any:
    """A 0-d entry as a Python value, or a clear error."""
    if key not in arrays or arrays[key].shape != ():
        raise ParamsFileError(f"{path} lacks the {key} entry of an epinet parameter file")
    return arrays[key].item()


def _unflatten(arrays: dict[str, np.ndarray], path: Path) -> tuple[hk.Params, hk.Params]:
    """The `train|module|name` entries back into two nested dicts."""
    trees: dict[str, dict[str, dict[str, np.ndarray]]] = {"train": {}, "prior": {}}
    for key, value in arrays.items():
        if key.startswith("__"):
            continue
        parts = key.split(_SEP)
        if len(parts) != 3 or parts[0] not in trees:
            raise ParamsFileError(f"{path} holds an unexpected entry {key!r}")
        part, module, name = parts
        trees[part].setdefault(module, {})[name] = value
    return trees["train"], trees["prior"]


def _check_against_config(
    train: hk.Params, prior: hk.Params, config: EpinetNetworkConfig, path: Path
) -> None:
    """Raise unless the parameters have exactly the names and shapes the config implies."""
    for part, got, want in zip(
        ("train", "prior"), (train, prior), expected_shapes(config), strict=True
    ):
        got_shapes = {(m, k): v.shape for m, d in got.items() for k, v in d.items()}
        want_shapes = {(m, k): v.shape for m, d in want.items() for k, v in d.items()}
        missing = sorted(set(want_shapes) - set(got_shapes))
        extra = sorted(set(got_shapes) - set(want_shapes))
        if missing or extra:
            raise ParamsFileError(
                f"{path}: {part} parameters do not match its config "
                f"(missing {missing or 'none'}, unexpected {extra or 'none'})"
            )
        for key, shape in want_shapes.items():
            if got_shapes[key] != shape:
                raise ParamsFileError(
                    f"{path}: {part} parameter {'/'.join(key)} has shape {got_shapes[key]}, "
                    f"its config implies {shape}"
                )
        for m, d in got.items():
            for k, v in d.items():
                if v.dtype != np.float32:
                    raise ParamsFileError(f"{path}: {part} parameter {m}/{k} is {v.dtype}")
