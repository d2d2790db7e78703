"""Versioned `.npz` parameter files, generic over the format's name, parts and config.

A file holds every parameter array under `<part>|<module>|<name>`, plus `__format__`,
`__version__`, the network config (`__config__`, JSON) and the fit metadata (`__meta__`, JSON).
`NpzFormat.encode_params` gives a params object's file bytes (a fit publishes them with
`FitJob.data.publish`); `NpzFormat.load_params` checks the format, the version, and every
parameter's name, shape and dtype against what the config implies, naming the file on error.
The params object is a dataclass with `config`, `meta` and one field per part (`EpinetParams`,
`RiskParams`): each method declares its format once, as an `NpzFormat` beside its network.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, NamedTuple, TypeVar

import numpy as np

from estimators.base import ArtifactError, EstimatorConfig, EstimatorError

C = TypeVar("C", bound=EstimatorConfig)
P = TypeVar("P")  # the params object: fields `config`, `meta` and one per part
Params = Mapping[str, Mapping[str, Any]]  # module -> name -> array (or anything with .shape)
SEP = "|"


class Decoded(NamedTuple, Generic[C]):
    """A loaded file: its config, its parameter parts (numpy) and its metadata."""

    config: C
    parts: dict[str, dict[str, dict[str, np.ndarray]]]
    meta: dict[str, Any]


@dataclass(frozen=True)
class NpzFormat(Generic[C, P]):
    """One parameter file format: name, version, parts, config type, expected shapes and the
    params object it reads into."""

    name: str  # stored as __format__, e.g. "hilq-risk"
    version: int
    parts: tuple[str, ...]  # e.g. ("classifier", "epinet", "prior")
    config_type: type[C]
    expected_shapes: Callable[[C], Mapping[str, Params]]  # part -> the config's parameters
    label: str  # names the file kind in messages, e.g. "risk"
    params_type: Callable[..., P]  # P(config=..., <part>=..., meta=...)
    error: type[ArtifactError] = ArtifactError

    def encode_params(self, params: P) -> bytes:
        """The `.npz` bytes of a params object (deterministic for the same parameters)."""
        parts = {part: getattr(params, part) for part in self.parts}
        return self.encode(params.config, parts, params.meta)  # type: ignore[attr-defined]

    def load_params(self, path: str | Path) -> P:
        """Read a file of `encode_params` bytes; a clear `self.error` naming it otherwise."""
        config, parts, meta = self.load(path)
        return self.params_type(config=config, **parts, meta=meta)

    def encode(self, config: C, parts: Mapping[str, Params], meta: Mapping[str, Any]) -> bytes:
        """The `.npz` bytes (deterministic for the same parameters and metadata)."""
        if set(parts) != set(self.parts):
            raise EstimatorError(f"{self.label} parameters need parts {self.parts}, got {parts}")
        arrays: dict[str, np.ndarray] = {
            "__format__": np.array(self.name),
            "__version__": np.array(self.version, dtype=np.int64),
            "__config__": np.array(json.dumps(config.to_dict(), sort_keys=True)),
            "__meta__": np.array(json.dumps(dict(meta), sort_keys=True)),
        }
        for part in self.parts:
            for module, leaves in parts[part].items():
                for name, value in leaves.items():
                    arrays[SEP.join((part, module, name))] = np.asarray(value, dtype=np.float32)
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return buffer.getvalue()

    def load(self, path: str | Path) -> Decoded[C]:
        """Read a file of `encode` bytes; a clear `self.error` naming it otherwise."""
        path = Path(path)
        if not path.is_file():
            raise self.error(f"{self.label} parameter file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile) as err:
            raise self.error(f"{path} is not a readable .npz file: {err}") from err
        fmt = self._scalar(arrays, "__format__", path)
        if fmt != self.name:
            raise self.error(f"{path} is not {self._a_label} parameter file (format {fmt!r})")
        version = int(self._scalar(arrays, "__version__", path))
        if version != self.version:
            raise self.error(
                f"{path} has format version {version}; this code reads version {self.version}"
            )
        try:
            config = self.config_type.from_dict(
                json.loads(self._scalar(arrays, "__config__", path))
            )
            meta = json.loads(self._scalar(arrays, "__meta__", path))
        except (EstimatorError, json.JSONDecodeError, TypeError) as err:
            raise self.error(f"{path} holds an invalid {self.label} config: {err}") from err
        parts = self._unflatten(arrays, path)
        self._check_against_config(parts, config, path)
        return Decoded(config, parts, meta)

    @property
    def _a_label(self) -> str:
        """The label with its article, for messages ("a risk", "an epinet")."""
        return f"{'an' if self.label[:1] in 'aeiou' else 'a'} {self.label}"

    def _scalar(self, arrays: dict[str, np.ndarray], key: str, path: Path) -> Any:
        """A 0-d entry as a Python value, or a clear error."""
        if key not in arrays or arrays[key].shape != ():
            raise self.error(f"{path} lacks the {key} entry of {self._a_label} parameter file")
        return arrays[key].item()

    def _unflatten(
        self, arrays: dict[str, np.ndarray], path: Path
    ) -> dict[str, dict[str, dict[str, np.ndarray]]]:
        """The `part|module|name` entries back into one nested dict per part."""
        trees: dict[str, dict[str, dict[str, np.ndarray]]] = {part: {} for part in self.parts}
        for key, value in arrays.items():
            if key.startswith("__"):
                continue
            fields = key.split(SEP)
            if len(fields) != 3 or fields[0] not in trees:
                raise self.error(f"{path} holds an unexpected entry {key!r}")
            part, module, name = fields
            trees[part].setdefault(module, {})[name] = value
        return trees

    def _check_against_config(self, parts: Mapping[str, Params], config: C, path: Path) -> None:
        """Raise unless each part has exactly the float32 parameters the config implies."""
        expected = self.expected_shapes(config)
        for part in self.parts:
            got = {(m, k): v for m, d in parts[part].items() for k, v in d.items()}
            want = {(m, k): tuple(v.shape) for m, d in expected[part].items() for k, v in d.items()}
            missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
            if missing or extra:
                raise self.error(
                    f"{path}: {part} parameters do not match its config "
                    f"(missing {missing or 'none'}, unexpected {extra or 'none'})"
                )
            for key, shape in want.items():
                if got[key].shape != shape:
                    raise self.error(
                        f"{path}: {part} parameter {'/'.join(key)} has shape {got[key].shape}, "
                        f"its config implies {shape}"
                    )
                if got[key].dtype != np.float32:
                    raise self.error(
                        f"{path}: {part} parameter {'/'.join(key)} is {got[key].dtype}"
                    )
