"""Training throughput: two concurrent Tune trials, project config vs RLlib's PPO defaults.

    .venv/bin/python benchmarks/bench_train.py [--steps 20480] [--reference-steps 8000]

Both runs use the same PPO-GRU module and two concurrent trials on the local Ray (two cores).
The reference is RLlib's PPO defaults (train batch 4000, minibatch 128, 30 epochs, one env per
runner, max_seq_len 32). Prints aggregate env steps/s of each, their ratio, the paper-scale
training wall time extrapolated from it (7 agents x 300k steps), and the peak RSS of a trial.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import pandas as pd

from orchestrator.config import PPOSettings, TrainConfig
from orchestrator.paths import CURVES_FILE
from orchestrator.ray_session import ray_session
from orchestrator.training import run_training

PAPER_AGENTS, PAPER_STEPS = 7, 300_000


class PeakRSS:
    """Polls /proc for Ray trial processes (`ray::PPO`) and keeps the largest resident size."""

    def __init__(self) -> None:
        self.peak_kb, self._stop = 0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            for proc in Path("/proc").glob("[0-9]*"):
                try:
                    if b"ray::PPO" not in (proc / "cmdline").read_bytes():
                        continue
                    for line in (proc / "status").read_text().splitlines():
                        if line.startswith("VmRSS:"):
                            self.peak_kb = max(self.peak_kb, int(line.split()[1]))
                except OSError:
                    continue

    def __enter__(self) -> PeakRSS:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def measure(cfg: TrainConfig, label: str) -> dict[str, float]:
    """Train two concurrent trials; aggregate steps/s excludes each trial's first iteration."""
    with tempfile.TemporaryDirectory(prefix="hilq-bench-") as tmp, PeakRSS() as rss:
        t0 = time.perf_counter()
        run_training(cfg, Path(tmp), progress=lambda _: None)
        wall = time.perf_counter() - t0
        curves = pd.read_parquet(Path(tmp) / "train" / CURVES_FILE)
    curves = curves.sort_values(["trial", "iteration"])
    curves["steps"] = curves.groupby("trial")["env_steps"].diff().fillna(curves["env_steps"])
    # Drop each trial's first iteration (start-up), unless it is the trial's only one.
    many = curves.groupby("trial")["iteration"].transform("size") > 1
    steady = curves[(curves["iteration"] > 1) | ~many]
    steady = steady.groupby("trial")[["steps", "iteration_s"]].sum()
    per_trial = steady["steps"] / steady["iteration_s"]
    out = {
        "aggregate": float(per_trial.sum()),
        "wall": wall,
        "end_to_end": float(curves.groupby("trial")["env_steps"].max().sum() / wall),
        "rss_gb": rss.peak_kb / 2**20,
    }
    print(
        f"{label:10s} aggregate {out['aggregate']:7.0f} env steps/s (steady), "
        f"{out['end_to_end']:6.0f} end to end incl. start-up ({wall:.0f} s), "
        f"peak trial RSS {out['rss_gb']:.2f} GiB"
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_480, help="per trial, project config")
    parser.add_argument("--reference-steps", type=int, default=8_000, help="per trial, reference")
    parser.add_argument("--config", default="tune_configs/paper.yaml", help="project config")
    args = parser.parse_args()

    from orchestrator.cli import load_config

    project = load_config(args.config).train.model_copy(
        update={
            "members": 1,
            "train_unregularized": False,
            "env_steps": args.steps,
            "checkpoint_every": 1000,
        }
    )
    defaults = TrainConfig(
        members=1,
        train_unregularized=False,
        env_steps=args.reference_steps,
        checkpoint_every=1000,
        max_seq_len=32,
        num_envs_per_env_runner=1,
        compute_dtype="float32",
        ppo=PPOSettings(
            lr=5e-5,
            lr_final=5e-5,
            entropy_coeff=0.0,
            entropy_coeff_final=0.0,
            num_epochs=30,
            train_batch_size=4000,
            minibatch_size=128,
            lambda_=1.0,
            clip_param=0.3,
            vf_loss_coeff=1.0,
            use_kl_loss=True,
            grad_clip=None,
        ),
    )
    with ray_session(num_cpus=2):
        ours = measure(project, "project")
        ref = measure(defaults, "reference")
    ratio = ours["aggregate"] / ref["aggregate"]
    hours = PAPER_AGENTS * PAPER_STEPS / ours["aggregate"] / 3600
    print(f"ratio project / reference: {ratio:.2f}x (target >= 1.5)")
    print(
        f"paper-scale training ({PAPER_AGENTS} agents x {PAPER_STEPS:,} steps, two at a time): "
        f"~{hours:.2f} h at {ours['aggregate']:.0f} env steps/s (target: 600 steps/s, < 1 h)"
    )


if __name__ == "__main__":
    main()
