# A local-scale study of stock MiniGrid Dynamic-Obstacles (two balls that move at random each
# step; space-time A* oracle), trained on its 5x5 room and tested there and with a third ball
# (more_obstacles). local.yaml's design (a base, 2 members and 3 unregularised agents; 3
# replicates by rotation; the same fits and test seeds) on a smaller budget, 60k env steps per
# agent, not 300k, with the thresholds and evaluation sized below.
# Measured (benchmarks/sweep_training.py, one regularised agent per env, two trials at once,
# ~340 env steps/s each on a 2-core AMD EPYC; benchmarks/sweeps/envs.yaml): training success
# (sampled actions) is 86% at 27k steps, 96% at 39k, 93-100% to 120k; README "Local scale:
# LavaGap and Dynamic-Obstacles".
study: local_dynamic_obstacles
storage: results
methods: [random, ensemble, epinet, entropy]
# Test seeds: a confirmatory range that no method, rule or config was chosen on (README
# "Development and confirmation"); 1000000-1004999 were looked at while HILQ was developed.
seeds: {epinet_data: 100000, validation: 500000, test: 3000000, test_role: confirmatory}
train:
  members: 2
  unregularized: 3              # Table 2 per replicate (each of the 3 has its own)
  env: HILQ/MiniGrid-Dynamic-Obstacles-5x5-v0
  env_steps: 60000
  max_seq_len: 8
  num_envs_per_env_runner: 32
  checkpoint_every: 20
  compute_dtype: auto           # bf16 matmuls where the CPU has AMX/AVX512-BF16 (~1.5x faster), else fp32
  ppo:
    lr: 5.0e-4
    lr_final: 5.0e-5
    entropy_coeff: 0.12          # decays to 0; measured against 0.03-0.08 in benchmarks/sweeps/learning.yaml
    entropy_coeff_final: 0.0
    num_epochs: 4
    minibatch_size: 256
epinet: {data_steps: 20000, epochs: 50}
thresholds:
  # 100 validation episodes per tau, not 200 (to fit ~45 minutes: a shifted room's episodes run
  # long, LavaGap S7's 83 steps on average against HazardGrid's 13.5), and the budget rule (0.3 queries per episode), not lcb: the agents' policies are nearly
  # deterministic, so the ensemble's disagreement takes few values, and on LavaGap no tau of the
  # ensemble with its actor gave 0.2-0.4 queries per episode (0.50 at tau 3.34, 0.07 at 3.82):
  # lcb refused. The budget rule picks each method's tau by query rate alone (accuracy plays no
  # part), so the claims compare the methods at about the same rate of asking.
  episodes: 100
  rule: budget
  target_queries: 0.3
  random_matches: epinet
  grids: {ensemble: auto, epinet: auto, entropy: auto}
replicates: {count: 3, mode: rotation, ensemble_with_actor: true}
evaluation:
  episodes: 500                 # not 1000, for time (see thresholds)
  conditions:
    more_obstacles: {env_kwargs: {n_obstacles: 3}}
report: {bootstrap: 2000}
