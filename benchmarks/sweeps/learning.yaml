# Training settings swept for the learning target (issue 3): a regularised base per seed, at the
# paper's 300k env steps, scored on 1000 test episodes with sampled actions. Seeds are RLlib
# seeds: 0 is the study's `base` (train.seed 0). Two trials run at once on two cores, about
# 21 minutes a pair here:
#   .venv/bin/python benchmarks/sweep_training.py benchmarks/sweeps/learning.yaml \
#       --variants entropy_008 --seeds 7936,15855
# Measured (success with sampled actions on test seeds 1,000,000-1,000,999; blocked layouts in
# brackets; the best blind route scores 66.2% [54.1%], the shortest lava-free path 72.4% [64.5%]):
#   entropy_003  seed 0: 67.3% [bf16; float32: 69.5%]
#   lambda_098   seed 0: 61.6% [43.7%]
#   entropy_005  seed 0: 77.4% [69.4%]; 7936: 71.2% [59.0%]; 15855: 65.5% [49.6%]
#   entropy_008  7936: 82.5% [77.1%]; 15855: 79.9% [74.1%]; 0 / 1 / 2 (the local study's base,
#                member_0, member_1): 68.6% [55.0%] / 80.0% [72.8%] / 73.7% [62.9%]
#   entropy_012  seed 0: 77.7% [70.8%]
base: tune_configs/paper.yaml
seeds: [0, 7936, 15855]
train:
  checkpoint_every: 50
  keep_checkpoints: 1
variants:
  entropy_003: {ppo: {entropy_coeff: 0.03}}                   # paper.yaml before this sweep
  lambda_098: {ppo: {entropy_coeff: 0.03, lambda_: 0.98}}
  entropy_005: {ppo: {entropy_coeff: 0.05}}
  entropy_008: {ppo: {entropy_coeff: 0.08}}
  entropy_012: {ppo: {entropy_coeff: 0.12}}                   # paper.yaml now
  vf_025: {ppo: {entropy_coeff: 0.08, vf_loss_coeff: 0.25}}
  clip_01: {ppo: {entropy_coeff: 0.08, clip_param: 0.1}}
  batch_4096: {ppo: {entropy_coeff: 0.08, train_batch_size: 4096, minibatch_size: 512}}
