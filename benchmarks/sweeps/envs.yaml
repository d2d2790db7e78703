# Learning budgets of the stock MiniGrid envs (issue 24): one regularised agent per env with
# local.yaml's training settings, two trials at once (~340 env steps/s each, 2-core AMD EPYC):
#   .venv/bin/python benchmarks/sweep_training.py benchmarks/sweeps/envs.yaml --env-steps 120000
# Measured (training success with sampled actions; README "Local scale: LavaGap and
# Dynamic-Obstacles"): LavaGapS5 19% at 14k steps, 73% at 27k, then 51-82% to 120k (the rest
# mostly timeouts, lava under 3% from 50k); Dynamic-Obstacles-5x5 27% at 14k, 86% at 27k, 96%
# at 39k, 93-100% to 120k (100% from 87k).
base: tune_configs/local.yaml
seeds: [0]
train: {checkpoint_every: 20, keep_checkpoints: 1}
variants:
  lavagap_s5: {env: HILQ/MiniGrid-LavaGapS5-v0}
  dynobs_5x5: {env: HILQ/MiniGrid-Dynamic-Obstacles-5x5-v0}
