"""Haiku's default initialisation drawn on the host with numpy (shared by the JAX estimators).

Weights truncated normal at 2 std with std 1 / sqrt(fan_in), zero biases, as `hk.Linear` would
draw them; on the host, because initialising through XLA compiles a random-number kernel per
parameter, which took seconds on a busy 2-core machine. The first layer on concat(x, z) that
`IndexedMLP` splits into `x_in` and `z_in` counts as one layer of fan-in |x| + |z|.
"""

from __future__ import annotations

from collections.abc import Mapping
from itertools import pairwise
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator

MAX_LAYERS = 16
MAX_WIDTH = 8192
# Weights between consecutive hidden layers (float32: 64 MiB), so that no width or depth within
# the bounds above can ask for gigabytes (the paper's epinet has 64-64, the risk net 256-256).
MAX_HIDDEN_WEIGHTS = 1 << 24


def check_layer_sizes(sizes: tuple[int, ...]) -> tuple[int, ...]:
    """A config's hidden-layer sizes, or a ValueError (for pydantic validators)."""
    if len(sizes) > MAX_LAYERS or any(not 1 <= s <= MAX_WIDTH for s in sizes):
        raise ValueError(f"layer sizes must be at most {MAX_LAYERS} ints in 1..{MAX_WIDTH}")
    weights = sum(a * b for a, b in pairwise(sizes))
    if weights > MAX_HIDDEN_WEIGHTS:
        raise ValueError(
            f"layer sizes {sizes} hold {weights:_} weights between them, at most "
            f"{MAX_HIDDEN_WEIGHTS:_} (a network this size does not fit a worker's memory)"
        )
    return sizes


# A config field of hidden-layer sizes, checked by `check_layer_sizes`.
LayerSizes = Annotated[tuple[int, ...], AfterValidator(check_layer_sizes)]


def host_init(
    shapes: Mapping[str, Mapping[str, Any]], seed: int
) -> dict[str, dict[str, np.ndarray]]:
    """float32 numpy parameters for Haiku parameter `shapes` (anything with `.shape`), drawn in
    sorted (module, name) order from numpy's `default_rng(seed)`."""
    rng = np.random.default_rng(seed)
    params: dict[str, dict[str, np.ndarray]] = {}
    for module in sorted(shapes):
        for name in sorted(shapes[module]):
            shape = tuple(shapes[module][name].shape)
            if name.startswith("b"):
                value = np.zeros(shape, np.float32)
            else:
                value = _truncated_normal(rng, shape) / np.sqrt(_fan_in(shapes, module, shape))
            params.setdefault(module, {})[name] = value.astype(np.float32)
    return params


def _fan_in(shapes: Mapping[str, Mapping[str, Any]], module: str, shape: tuple[int, ...]) -> int:
    """The fan-in Haiku's default init uses; the split first layer counts as one on [x, z]."""
    if module.endswith(("/x_in", "/z_in")):
        base = module.rsplit("/", 1)[0]
        return shapes[f"{base}/x_in"]["w"].shape[0] + shapes[f"{base}/z_in"]["w"].shape[0]
    return shape[0]


def _truncated_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal draws redrawn until inside [-2, 2]."""
    x = rng.standard_normal(shape)
    bad = np.abs(x) > 2.0
    while bad.any():
        x[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(x) > 2.0
    return x
