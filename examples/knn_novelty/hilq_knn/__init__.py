"""k-nearest-neighbour novelty: a HILQ method (and its stage-2 fit) from another package.

The score of a step is the mean Euclidean distance from the agent's standardised GRU features to
their k nearest neighbours among features the frozen agent visited alone on its own seeds: high
where the agent is somewhere it has not been, a field standard for "ask when the state is novel"
(e.g. Lee et al.'s Mahalanobis / k-NN out-of-distribution scores). Everything HILQ needs is the
`METHOD` below, named by the `hilq.methods` entry point in `pyproject.toml`.
"""

from __future__ import annotations

import io
import json
import time
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from estimators import (
    ArtifactError,
    BaseEstimator,
    EstimatorConfig,
    FitJob,
    FitSpec,
    MethodSpec,
    StageOutputs,
    StepContext,
)

FORMAT = "hilq-knn-novelty"
VERSION = 1


class KnnFitConfig(BaseModel):
    """The fit's config section (`knn:` in a study YAML)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    data_steps: int = Field(2000, ge=10, description="agent-alone steps whose features are kept")
    seed: int = Field(0, ge=0, lt=2**31, description="the agent's action sampling")


class KnnConfig(EstimatorConfig):
    """The score's settings (`estimators: {knn_novelty: {...}}`)."""

    k: int = Field(10, ge=1, le=1000, description="neighbours averaged")


def fit_bank(job: FitJob) -> dict[str, Any]:
    """Record the agent alone on the fit's seeds and publish its standardised features."""
    t0, cfg = time.perf_counter(), job.config
    data = job.data.agent_alone(cfg.data_steps, sample_seed=cfg.seed)
    features = np.asarray(data.features, dtype=np.float32)
    mean = features.mean(axis=0)
    std = features.std(axis=0) + 1e-6
    buffer = io.BytesIO()
    meta = {"data_steps": cfg.data_steps, "env": job.env_spec.to_dict(), "agent": job.agent}
    np.savez(
        buffer,
        __format__=np.array(FORMAT),
        __version__=np.array(VERSION),
        __meta__=np.array(json.dumps(meta, sort_keys=True)),
        mean=mean,
        std=std,
        bank=(features - mean) / std,
    )
    job.data.publish(buffer.getvalue())
    wall = time.perf_counter() - t0
    return {
        "points": len(features),
        "wall_s": wall,
        "message": f"{len(features)} points ({wall:.0f} s)",
    }


class KnnNoveltyEstimator(BaseEstimator):
    """Mean distance to the k nearest stored feature vectors (standardised); stateless."""

    name = "knn_novelty"

    def __init__(self, bank: np.ndarray, mean: np.ndarray, std: np.ndarray, config: KnnConfig):
        super().__init__()
        if config.k > len(bank):
            raise ArtifactError(f"knn_novelty: k={config.k} but the bank holds {len(bank)} points")
        self.bank, self.mean, self.std, self.config = bank, mean, std, config
        self.feature_dim = bank.shape[1]
        self._bank_sq = (bank.astype(np.float64) ** 2).sum(axis=1)

    @classmethod
    def from_stage_outputs(cls, config: KnnConfig, outputs: StageOutputs) -> KnnNoveltyEstimator:
        """Load the fit's file (`outputs.params["knn"]`)."""
        path = outputs.param_file("knn")
        try:
            with np.load(path) as f:
                if str(f["__format__"]) != FORMAT or int(f["__version__"]) != VERSION:
                    raise ArtifactError(f"{path} is not a {FORMAT} v{VERSION} file")
                return cls(f["bank"], f["mean"], f["std"], config)
        except (OSError, KeyError, ValueError) as err:
            raise ArtifactError(f"{path}: unreadable k-NN bank ({err})") from None

    def _reset(self, batch_size: int) -> None:
        """Stateless."""

    def _score(self, obs: np.ndarray, step_out: Any, context: StepContext) -> np.ndarray:
        """Squared distances by one matrix product, then the k smallest (exact, deterministic)."""
        x = ((step_out.features - self.mean) / self.std).astype(np.float64)
        d2 = (x**2).sum(axis=1)[:, None] + self._bank_sq[None, :] - 2.0 * x @ self.bank.T
        k = self.config.k
        nearest = np.partition(np.maximum(d2, 0.0), k - 1, axis=1)[:, :k]
        return np.sqrt(nearest).mean(axis=1)


FIT = FitSpec(
    "knn",
    KnnFitConfig,
    fit_bank,
    seeds="knn_data",
    first_seed=300_000,
    summary="the k-NN novelty score's feature bank (plugin hilq-knn-novelty)",
)
METHOD = MethodSpec(
    "knn_novelty",
    KnnConfig,
    KnnNoveltyEstimator.from_stage_outputs,
    label="k-NN novelty",
    fit=FIT,
    summary="mean distance of the GRU features to their k nearest agent-alone neighbours",
)
