# Paper scale and beyond, for a Ray cluster (`hilq run tune_configs/cluster.yaml --address auto
# --storage /mnt/hilq`): the paper's budgets, more test episodes (5000 per method) and a longer
# validation, with more evaluation actors. Storage must be a shared POSIX path (NFS/EFS).
study: cluster
storage: /mnt/hilq
methods: [random, ensemble, ensemble_logprob, epinet, entropy]
seeds: {epinet_data: 100000, validation: 500000, test: 1000000}
train:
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
  grids:
    # The paper's taus (0.49, 0.23) and the scales measured here on trained agents (top 2% of
    # steps: ensemble ~15-30, entropy ~1.0): wide, log-spaced.
    ensemble: [0.1, 0.25, 0.49, 1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 18.0, 22.0, 27.0, 33.0, 40.0, 50.0]
    ensemble_logprob: [0.1, 0.25, 0.49, 1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 18.0, 22.0, 27.0, 33.0, 40.0, 50.0]
    epinet: [0.005, 0.01, 0.02, 0.03, 0.05, 0.07, 0.1, 0.15, 0.2, 0.23, 0.26, 0.3, 0.35, 0.5, 0.75]
    entropy: [0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 1.0, 1.02, 1.04, 1.06, 1.08]
evaluation: {episodes: 5000, shard_episodes: 250, num_actors: 16}
report: {bootstrap: 2000}
