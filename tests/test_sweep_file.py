"""The training sweep file (benchmarks/sweeps/learning.yaml) validates and means what it says."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

from orchestrator.cli import load_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sweep_module():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        yield importlib.import_module("sweep_training")
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def test_sweep_variants_validate_and_differ_only_where_they_say(sweep_module, monkeypatch):
    monkeypatch.chdir(ROOT)
    variants, seeds = sweep_module.load_sweep(ROOT / "benchmarks" / "sweeps" / "learning.yaml")
    assert 0 in seeds and len(set(seeds)) == len(seeds)
    shipped = variants["entropy_012"]  # the variant marked "paper.yaml now"
    assert shipped.members == 0 and shipped.unregularized == 0
    assert variants["lambda_098"].ppo.lambda_ == 0.98
    assert variants["entropy_003"].ppo.entropy_coeff == 0.03
    assert shipped.ppo == load_config(ROOT / "tune_configs" / "paper.yaml").train.ppo
    assert variants["entropy_008"].ppo.entropy_coeff == 0.08
    assert variants["entropy_003"].ppo.lr == shipped.ppo.lr
    sweep_module.check_shared(variants)


def test_sweep_file_errors_name_the_variant(sweep_module, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    bad = tmp_path / "bad.yaml"
    bad.write_text("variants:\n  typo: {ppo: {lamda: 0.9}}\n")
    with pytest.raises(SystemExit, match=r"variants\.typo"):
        sweep_module.load_sweep(bad)
