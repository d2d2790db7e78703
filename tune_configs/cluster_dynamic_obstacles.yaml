# The paper-scale Dynamic-Obstacles study, for a Ray cluster (suites/cluster.yaml):
# cluster.yaml's design and budgets (the paper's 300k env steps per agent, six independent
# replicates of a base, 5 members and an unregularised agent each, 5000 test episodes per arm)
# on its 5x5 room, tested also under local_dynamic_obstacles.yaml's two shifts.
study: cluster_dynamic_obstacles
storage: /mnt/hilq
methods: [random, ensemble, ensemble_logprob, epinet, entropy]
# Test seeds: a confirmatory range that no method, rule or config was chosen on (README
# "Development and confirmation"); 1000000-1004999 were looked at while HILQ was developed.
seeds: {epinet_data: 100000, validation: 500000, test: 3000000, test_role: confirmatory}
train:
  env: HILQ/MiniGrid-Dynamic-Obstacles-5x5-v0
  members: 5
  env_steps: 300000
  max_seq_len: 8
  num_envs_per_env_runner: 32
  checkpoint_every: 20
  max_failures: 3
  ppo:
    lr: 5.0e-4
    lr_final: 5.0e-5
    entropy_coeff: 0.12          # decays to 0; measured against 0.03-0.08 in benchmarks/sweeps/learning.yaml
    entropy_coeff_final: 0.0
    num_epochs: 4
    minibatch_size: 256
epinet: {data_steps: 50000, epochs: 100}
thresholds:
  episodes: 1000
  rule: paper
  random_matches: epinet
  grids: {ensemble: auto, ensemble_logprob: auto, epinet: auto, entropy: auto}
replicates: {count: 6, mode: independent, ensemble_with_actor: true}
evaluation:
  episodes: 5000
  shard_episodes: 250
  num_actors: 16
  conditions:
    more_obstacles: {env_kwargs: {n_obstacles: 3}}
    room_6x6: {env: HILQ/MiniGrid-Dynamic-Obstacles-6x6-v0}
report: {bootstrap: 2000}
